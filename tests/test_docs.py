"""The commands of docs/controllers.md, run as a user runs them (one test per block, from a folder
holding the examples), and what they produce checked: the example sweep's rows against single runs
of its factory and signals put straight into ``simulate``, the paired comparison in its report, the
tuned controller's held-out objective, and the single run of a factory."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import import_file

from jaxquad.controllers.user import wrap
from jaxquad.params import paper_limits
from jaxquad.report.content import collect
from jaxquad.scenario import paper_scenario
from jaxquad.signals import Function, Table
from jaxquad.simulate import plant, simulate
from jaxquad.study.design import draw_design
from jaxquad.study.parse import load_study

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
PAGE = ROOT / "docs" / "controllers.md"
BLOCKS = re.findall(r"```bash\n(.*?)```", PAGE.read_text(), re.S)


def run_block(block: str, folder: Path) -> str:
    (folder / "examples").symlink_to(EXAMPLES)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    r = subprocess.run(
        ["bash", "-euo", "pipefail", "-c", block], cwd=folder, env=env, capture_output=True, text=True
    )
    assert r.returncode == 0, (block, r.stderr[-2000:])
    return r.stdout


@pytest.mark.quick
def test_the_page_has_the_three_commands_checked_here():
    assert [b.split()[1] for b in BLOCKS] == ["sweep", "tune", "examples"]


def check_sweep(folder: Path, stdout: str) -> None:
    # Its report compares the LQR with DO-AFMPC, paired, with CIs.
    run = folder / "runs" / "lqr-vs-do-afmpc"
    assert (run / "report.html").is_file() and (run / "report.pdf").is_file()
    paired = next(s for s in collect(run).sections if s.id == "paired")
    rows = paired.blocks[0].rows
    assert {row[0] for row in rows} == {"lqr"} and "[" in rows[0][3]
    # The LQR's rows equal single closed loops built here from the factory, the CSV rows (numpy) and
    # the gust function, with the sample's inertias and gust size from the design.
    res = pd.read_parquet(run / "results.parquet")
    design = draw_design(load_study(EXAMPLES / "lqr-vs-do-afmpc.toml").with_overrides(samples=16))
    gust, lqr = import_file(EXAMPLES / "gust.py"), import_file(EXAMPLES / "lqr_integral.py")
    rows = np.loadtxt(EXAMPLES / "steps.csv", delimiter=",", skiprows=1)
    f32 = lambda v: jnp.asarray(v, np.float32)  # noqa: E731
    reference = Table(f32(rows[:, 0]), f32(rows[:, 1:]), f32(1.0), f32(0.0), hold=True)
    base = paper_scenario("tracking", steps=150, dtype=np.float32)
    options = dict(q_angle=1.0, q_rate=0.05, q_int=0.2, r=1.0)
    ctrl = wrap(lqr.make_controller(dt=0.2, dtype=np.float32, limits=paper_limits(np.float32), **options))
    step = jax.jit(simulate)
    got = res[res.controller == "lqr"].set_index("sample")
    assert len(got) == 16 and not got["diverged"].any()
    for i in range(0, 16, 4):
        disturbance = Function(f32(design["disturbance_scale"][i]), f32(0.0), fn=gust.gust)
        scen = dataclasses.replace(base, reference=reference, disturbance=disturbance)
        inertia = [design[f"inertia_{a}"][i] for a in "xyz"]
        m = step(ctrl, scen, plant(inertia, dtype=np.float32)).metrics
        # float32: the sweep's 64-lane batch and one loop round differently in the last bits; over 150
        # samples of this stable loop that stays below 1e-5 relative.
        np.testing.assert_allclose(
            got.loc[i, ["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
            np.asarray(m.rmse_rad),
            rtol=1e-5,
        )


def check_tune(folder: Path, stdout: str) -> None:
    summary = json.loads((folder / "runs" / "lqr-tuning" / "summary.json").read_text())
    assert summary["heldout_objective_after"] < summary["heldout_objective_before"]
    tuned = load_study(folder / "runs" / "lqr-tuning" / "tuned-study.toml").controller("lqr-tuned")
    assert tuned.factory == "lqr_integral:make_controller"
    np.testing.assert_allclose(tuned.leaves_dict["k_angle"], summary["after"]["k_angle"])


def check_simulate(folder: Path, stdout: str) -> None:
    assert stdout.startswith("lqr_integral:make_controller on tracking")
    assert re.search(r"^diverged\s+no$", stdout, re.M)


@pytest.mark.parametrize("index", range(3), ids=["sweep", "tune", "simulate"])
def test_a_command_of_the_page_runs_and_gives_what_it_says(index, tmp_path):
    (check_sweep, check_tune, check_simulate)[index](tmp_path, run_block(BLOCKS[index], tmp_path))
