"""``jaxquad simulate --run DIR --sample N``: one sample of a run folder run again, against the row the
sweep wrote for it (the same parameters, noise and precision; a single program instead of the batched
one, so equal to the last bits of float64)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from jaxquad.cli import app

runner = CliRunner()
STUDY = """
name = "rerun"
precision = "float64"
[sampler]
method = "sobol"
samples = 8
seed = 4
[scenario]
reference = "hover"
steps = 20
noise_std = [0.001, 0.0, 0.001, 0.0, 0.0, 0.0]
[scenario.disturbance]
amplitude = 0.1
[controllers.pid]
type = "pid"
[controllers.do-afmpc]
type = "do-afmpc"
[uncertain.inertia_x]
dist = "uniform"
low = 0.8
high = 1.2
relative = true
[uncertain.disturbance_phase]
dist = "uniform"
low = 0.0
high = 3.0
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("rerun")
    (root / "s.toml").write_text(STUDY)
    res = runner.invoke(
        app, ["sweep", str(root / "s.toml"), "--out", str(root / "r"), "--no-report", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    return root / "r"


@pytest.mark.parametrize(("controller", "sample"), [("pid", 5), ("do-afmpc", 2)])
def test_a_rerun_sample_is_the_sweep_s_row(run, controller, sample):
    import pandas as pd

    row = (
        pd.read_parquet(run / "results.parquet").set_index(["controller", "sample"]).loc[(controller, sample)]
    )
    args = ["simulate", "--run", str(run), "--sample", str(sample), "--controller", controller, "--json"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["parameters"] == {"disturbance_phase": row["disturbance_phase"], "inertia_x": row["inertia_x"]}
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        assert out["rmse_rad"][i] == pytest.approx(row[f"rmse_{axis}_rad"], rel=1e-9)
        assert out["max_abs_error_rad"][i] == pytest.approx(row[f"max_abs_error_{axis}_rad"], rel=1e-9)
    assert out["diverged"] == bool(row["diverged"])
    table = runner.invoke(
        app, ["simulate", "--run", str(run), "--sample", str(sample), "--controller", controller]
    )
    assert f"{controller}, sample {sample} of " in table.output and "plant: paper preset" in table.output


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--sample", "8"], "--sample: must be a sample of the run, 0..7; got 8"),
        (
            ["--sample", "1", "--controller", "mpc"],
            "--controller: must be one of the run's controllers pid, do-afmpc",
        ),
        (["--sample", "1", "--steps", "5"], "--steps"),
        ([], "--run DIR and --sample N go together"),
    ],
)
def test_a_rerun_refuses_what_the_run_does_not_have(run, args, needle, tmp_path):
    res = runner.invoke(app, ["simulate", "--run", str(run), *args, "--plot", str(tmp_path / "p.png")])
    assert res.exit_code == 2 and needle in " ".join(res.output.split()), res.output
    assert not (tmp_path / "p.png").exists()


def test_a_rerun_needs_a_finished_run_folder(tmp_path):
    res = runner.invoke(app, ["simulate", "--run", str(tmp_path), "--sample", "0"])
    assert res.exit_code == 2 and "--run: " in res.output and "not a finished run folder" in res.output
