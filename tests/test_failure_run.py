"""``jaxquad failure``: the estimators on the closed loop (jaxquad.search.failure), against brute-force
Monte Carlo over the same loops, and its options' bad input.

The study: PID at hover against a sine disturbance whose amplitude is N(0.1, 0.013) N m with the roll
inertia +-20%; a loop fails when it diverges or an angle leaves 0.16 rad. The yaw limit is 0.131 N m,
so a disturbance above it, 2.4 std out, cannot be held: p is about 1e-2, which 1e5 brute-force loops
resolve to a CoV of 3%.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from jaxquad.cli import app

runner = CliRunner()
STUDY = """
name = "hover-rare"
precision = "float64"
[sampler]
samples = 64
seed = 1
[scenario]
reference = "hover"
steps = 60
[scenario.disturbance]
amplitude = 0.1
[controllers.pid]
type = "pid"
[uncertain.disturbance_amplitude]
dist = "normal"
mean = 0.1
std = 0.013
[uncertain.inertia_x]
dist = "uniform"
low = 0.8
high = 1.2
relative = true
[failure]
any = ["diverged", "max_abs_error_rad > 0.16"]
"""


@pytest.fixture
def study_file(tmp_path):
    path = tmp_path / "hover.toml"
    path.write_text(STUDY)
    return path


@pytest.mark.slow
def test_subset_simulation_on_the_closed_loop_agrees_with_brute_force(study_file, tmp_path):
    """1e5 brute-force loops (the estimators' own mc, exact interval) against subset simulation to
    CoV 0.2 with at least 10x fewer loops: the intervals overlap."""
    from jaxquad.search.failure import run_failure

    brute = run_failure(
        study_file,
        controller="pid",
        method="mc",
        target_cov=None,
        max_evaluations=100_000,
        samples=10_000,
        out=tmp_path / "mc",
    )
    assert brute.evaluations == 100_000 and 3e-3 < brute.probability < 3e-2
    fast = run_failure(
        study_file,
        controller="pid",
        method="subset",
        target_cov=0.2,
        max_evaluations=10_000,
        samples=1000,
        out=tmp_path / "subset",
    )
    assert fast.cov <= 0.2 and fast.evaluations <= brute.evaluations / 10
    assert fast.ci_low <= brute.ci_high and brute.ci_low <= fast.ci_high
    record = json.loads((tmp_path / "subset" / "failure.json").read_text())
    assert record["probability"] == fast.probability and record["evaluations"] == fast.evaluations
    assert record["cells"][0]["estimate"]["levels"]


def test_the_failure_command_prints_and_writes_its_estimate(study_file, tmp_path):
    out = tmp_path / "f"
    args = ["failure", str(study_file), "--controller", "pid", "--method", "importance", "--samples", "500"]
    res = runner.invoke(app, [*args, "--target-cov", "0.3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("pid: P(failure) = ") and "(importance, " in res.stdout
    assert f"report: {out / 'report.html'}" in res.stdout and (out / "report.html").is_file()
    record = json.loads((out / "failure.json").read_text())
    (point,) = record["cells"][0]["design_points"][:1]
    # The design point in physical units: a disturbance near the yaw limit, its g on the boundary.
    assert 0.12 < point["parameters"]["disturbance_amplitude"] < 0.15 and abs(point["g"]) < 1e-2


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--method", "best"], "--method"),
        (["--target-cov", "0"], "--target-cov: must be a positive number"),
        (["--max-evaluations", "0"], "--max-evaluations: must be >= 1"),
        (["--samples", "5"], "--samples: must be >= 10"),
        (["--controller", "lqr"], "--controller"),
        (["--seed", "-1"], "--seed: must be >= 0"),
        (["--starts", "0"], "--starts: must be >= 1"),
        (["--max-iterations", "0"], "--max-iterations: must be >= 1"),
    ],
)
def test_bad_failure_options_exit_2_and_write_nothing(study_file, tmp_path, extra, needle):
    out = tmp_path / "f"
    res = runner.invoke(app, ["failure", str(study_file), "--out", str(out), *extra])
    assert res.exit_code == 2 and needle in " ".join(res.output.split()), res.output
    assert not out.exists()


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda s: s.split("[failure]")[0], "STUDY: has no [failure] table"),
        (lambda s: s.replace("steps = 60", "steps = 60\nnoise_std = 0.001"), "STUDY: has sensor noise"),
        (lambda s: s.replace('"max_abs_error_rad > 0.16"', '"max_abs_error_rad > -1"'), "failure.any[1]"),
    ],
)
def test_a_study_the_estimators_cannot_run_exits_2(study_file, tmp_path, edit, needle):
    study_file.write_text(edit(STUDY))
    out = tmp_path / "f"
    res = runner.invoke(app, ["failure", str(study_file), "--out", str(out)])
    assert res.exit_code == 2 and needle in res.output, res.output
    assert not out.exists()


def test_subset_simulation_reports_each_level_on_stderr(study_file, tmp_path):
    args = ["failure", str(study_file), "--controller", "pid", "--samples", "500", "--target-cov", "0.5"]
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "f"), "--no-report"])
    assert res.exit_code == 0, res.output
    levels = [line for line in res.stderr.splitlines() if "level threshold" in line]
    record = json.loads((tmp_path / "f" / "failure.json").read_text())
    assert len(levels) == len(record["cells"][0]["estimate"]["levels"]) >= 2
    assert levels[-1].startswith("pid: run ") and "level threshold 0," in levels[-1]
    quiet = runner.invoke(app, [*args, "--out", str(tmp_path / "g"), "--no-progress", "--no-report"])
    assert quiet.exit_code == 0 and "level threshold" not in quiet.stderr


SHIPPED = Path(__file__).resolve().parent.parent / "studies"


@pytest.mark.parametrize("name", ["rare-hover", "rare-hover-pid"])
def test_the_shipped_rare_studies_parse_with_a_failure_event(name):
    from jaxquad.study.parse import load_study
    from jaxquad.study.standard_normal import standard_normal_map

    study = load_study(SHIPPED / f"{name}.toml")
    assert study.name == name and study.precision == "float64" and study.failure is not None
    assert "disturbance_amplitude" in standard_normal_map(study).names


def test_a_tiny_failure_run_of_the_shipped_rare_study_exits_0(tmp_path):
    out = tmp_path / "f"
    args = ["failure", str(SHIPPED / "rare-hover.toml"), "--controller", "do-afmpc", "--method", "subset"]
    res = runner.invoke(
        app, [*args, "--samples", "100", "--max-evaluations", "300", "--out", str(out), "--no-report"]
    )
    assert res.exit_code == 0, res.output
    record = json.loads((out / "failure.json").read_text())
    assert record["study"] == "rare-hover" and 0 < record["evaluations"] <= 300


def test_the_closed_loop_limit_state_compiles_once_for_any_batch(study_file):
    """The estimators ask for batches of every size: one program serves them all, and a row's g does
    not depend on the batch it came in."""
    from conftest import traced

    from jaxquad.search.failure import ClosedLoopLimitState
    from jaxquad.study import load_study
    from jaxquad.study.standard_normal import standard_normal_map

    study = load_study(study_file)
    smap = standard_normal_map(study)
    g = ClosedLoopLimitState(study, "pid", smap, smap.cells[0])
    u = __import__("numpy").random.default_rng(0).standard_normal((300, smap.d))
    with traced() as counts:
        few, many = g(u[:7]), g(u)
    assert counts["limit_state_program"] == 1 and few.shape == (7,) and many.shape == (300,)
    assert (few == many[:7]).all()


def test_the_limit_state_is_the_same_on_one_device_or_two(study_file, tmp_path):
    """Rows run in 64-lane blocks whatever the device count (the sweep's rule), so g is the same bit
    for bit: here on this process's one device, and in a process with two CPU devices (sharded); its
    gradient to rounding."""
    import subprocess
    import sys

    import numpy as np

    code = f"""
import os, sys
os.environ["JAX_NUM_CPU_DEVICES"] = sys.argv[1]
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxquad.search.failure import ClosedLoopLimitState
from jaxquad.study import load_study
from jaxquad.study.standard_normal import standard_normal_map
study = load_study({str(study_file)!r}); smap = standard_normal_map(study)
g = ClosedLoopLimitState(study, "pid", smap, smap.cells[0])
assert jax.local_device_count() == int(sys.argv[1])
u = np.random.default_rng(0).standard_normal((300, smap.d))
np.save(sys.argv[2], np.stack([g(u), g.gradient(u[:40])[1][:, 0].tolist() + [0.0] * 260]))
"""
    for n in (1, 2):
        r = subprocess.run(
            [sys.executable, "-c", code, str(n), str(tmp_path / f"g{n}.npy")], capture_output=True
        )
        assert r.returncode == 0, r.stderr.decode()[-2000:]
    one, two = np.load(tmp_path / "g1.npy"), np.load(tmp_path / "g2.npy")
    assert np.array_equal(one[0], two[0])
    # The backward pass is fused differently around shard_map: the gradient agrees to rounding.
    assert np.allclose(one[1], two[1], rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------------
# The run folder: resumed by replaying what it stored, verified, every loop rerunnable.

OPTIONS = dict(controller="pid", samples=500, target_cov=0.3)


class Interrupt:
    """The closed-loop limit state, stopped by a KeyboardInterrupt at call ``at`` (None: never), and
    counting the closed loops it runs."""

    def __init__(self, monkeypatch, at=None):
        from jaxquad.search.failure import ClosedLoopLimitState

        self.calls = self.loops = 0
        original = ClosedLoopLimitState.__call__

        def call(g, u):
            self.calls += 1
            if self.calls == at:
                raise KeyboardInterrupt
            self.loops += len(u)
            return original(g, u)

        monkeypatch.setattr(ClosedLoopLimitState, "__call__", call)


def _without_wall(path):
    record = json.loads(path.read_text())
    record.pop("wall_s")
    return record


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    from jaxquad.search.failure import run_failure

    folder = tmp_path_factory.mktemp("failure")
    (folder / "hover.toml").write_text(STUDY)
    return run_failure(folder / "hover.toml", out=folder / "run", **OPTIONS)


def test_an_interrupted_failure_run_resumes_to_the_uninterrupted_estimate(
    study_file, tmp_path, monkeypatch, uninterrupted
):
    """Stopped at its twelfth call (after two levels' checkpoints), then `jaxquad resume`: the stored
    loops are replayed, not run again, and failure.json and evaluations.parquet are the uninterrupted
    run's, bit for bit."""
    import pandas as pd

    from jaxquad.search.failure import run_failure

    out = tmp_path / "f"
    with pytest.raises(KeyboardInterrupt):
        Interrupt(monkeypatch, at=12)
        run_failure(study_file, out=out, **OPTIONS)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["run"] == "failure"
    stored = len(pd.concat([pd.read_parquet(p) for p in (out / "chunks").glob("*.parquet")]))
    assert 0 < stored < uninterrupted.evaluations
    count = Interrupt(monkeypatch)
    res = runner.invoke(app, ["resume", str(out), "--no-report"])
    assert res.exit_code == 0, res.output
    assert res.stdout.startswith("pid: P(failure) = ")
    assert count.loops == uninterrupted.evaluations - stored
    assert _without_wall(out / "failure.json") == _without_wall(uninterrupted.out / "failure.json")
    before = pd.read_parquet(uninterrupted.out / "evaluations.parquet")
    assert pd.read_parquet(out / "evaluations.parquet").equals(before)
    assert len(before) == uninterrupted.evaluations and before["sample"].tolist() == list(range(len(before)))


def test_a_damaged_chunk_runs_again_and_other_settings_are_refused(
    study_file, tmp_path, monkeypatch, uninterrupted
):
    from jaxquad.errors import RunFolderError
    from jaxquad.search.failure import resume_failure, run_failure
    from jaxquad.sweep.storage import RunFolderWarning

    out = tmp_path / "f"
    with pytest.raises(KeyboardInterrupt):
        Interrupt(monkeypatch, at=12)
        run_failure(study_file, out=out, **OPTIONS)
    first = sorted((out / "chunks").glob("*.parquet"))[0]
    first.write_bytes(first.read_bytes()[:100])
    with pytest.raises(RunFolderError, match="other settings: samples"):
        run_failure(study_file, out=out, resume=True, **{**OPTIONS, "samples": 1000})
    res = runner.invoke(app, ["failure", str(study_file), "--out", str(out), "--controller", "pid"])
    assert res.exit_code == 2 and "already holds a failure run" in res.output
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "manifest.json").write_text("{}")
    res = runner.invoke(app, ["failure", str(study_file), "--out", str(sweep), "--controller", "pid"])
    assert res.exit_code == 2 and "already holds a sweep" in res.output
    count = Interrupt(monkeypatch)
    with pytest.warns(RunFolderWarning, match="its closed loops run again"):
        r = resume_failure(out)
    assert r.probability == uninterrupted.probability and r.evaluations == uninterrupted.evaluations
    assert 500 <= count.loops < uninterrupted.evaluations  # the first level's 500 again, not the rest


def test_simulate_reruns_any_closed_loop_of_a_failure_run(uninterrupted):
    """A failing loop and a design point of an importance run: the rerun's g is the run's (float64
    study: a single loop and the batch agree to rounding)."""
    import pandas as pd

    ev = pd.read_parquet(uninterrupted.out / "evaluations.parquet")
    failing = int(ev.loc[ev["failed"], "sample"].iloc[0])
    res = runner.invoke(
        app, ["simulate", "--run", str(uninterrupted.out), "--sample", str(failing), "--json"]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["failed"] and summary["limit_state"] <= 0
    assert summary["limit_state"] == pytest.approx(summary["limit_state_recorded"], abs=1e-9)
    assert summary["parameters"]["disturbance_amplitude"] == pytest.approx(
        ev.loc[failing, "disturbance_amplitude"], rel=1e-12
    )
    bad = runner.invoke(app, ["simulate", "--run", str(uninterrupted.out), "--sample", str(len(ev))])
    assert bad.exit_code == 2 and f"0..{len(ev) - 1}" in bad.output


def test_where_failure_lies_in_failure_json(uninterrupted):
    """Failure needs a disturbance above the yaw limit (2.4 std out): all of P(F) lies in the
    amplitude's top quartile, which the map's x axis is; the rates times 1/4 sum to P(F)."""
    r = uninterrupted.record
    rates = r["quartile_rates"]
    assert rates["disturbance_amplitude"][:3] == [0.0, 0.0, 0.0]
    for name in r["parameters"]:
        assert sum(rates[name]) / 4 == pytest.approx(r["probability"], rel=1e-9)
    assert r["map"] == {"x": "disturbance_amplitude", "y": "inertia_x"}
    edges = r["quartile_edges"]["disturbance_amplitude"]
    assert edges[2] == pytest.approx(0.1) and edges[1] == pytest.approx(0.1 - 0.6745 * 0.013, rel=1e-4)


def test_design_points_name_the_closed_loop_that_reruns_them(study_file, tmp_path):
    from jaxquad.search.failure import run_failure

    r = run_failure(
        study_file, controller="pid", method="importance", samples=200, target_cov=0.5, out=tmp_path / "i"
    )
    points = r.record["cells"][0]["design_points"]
    assert points and all(p["sample"] is not None for p in points)
    res = runner.invoke(
        app, ["simulate", "--run", str(r.out), "--sample", str(points[0]["sample"]), "--json"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["limit_state"] == pytest.approx(points[0]["g"], abs=1e-9)
    assert points[0]["command"] == f"jaxquad simulate --run {r.out} --sample {points[0]['sample']}"


def test_a_failure_folder_that_is_unfinished_or_damaged_is_refused_naming_it(
    study_file, tmp_path, monkeypatch, uninterrupted
):
    """The report and the rerun read a failure run through its verified reader: an interrupted run
    says to resume it, a changed evaluations.parquet is named; resume takes no sweep option."""
    import shutil

    from jaxquad.search.failure import run_failure

    out = tmp_path / "f"
    with pytest.raises(KeyboardInterrupt):
        Interrupt(monkeypatch, at=3)
        run_failure(study_file, out=out, **OPTIONS)
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 2 and "not finished" in res.output and f"jaxquad resume {out}" in res.output
    res = runner.invoke(app, ["resume", str(out), "--devices", "1"])
    assert res.exit_code == 2 and "--devices" in res.output
    damaged = tmp_path / "d"
    shutil.copytree(uninterrupted.out, damaged)
    (damaged / "evaluations.parquet").write_bytes(b"not parquet")
    res = runner.invoke(app, ["simulate", "--run", str(damaged), "--sample", "0"])
    assert res.exit_code == 2 and "evaluations.parquet" in res.output, res.output


def test_the_report_of_a_failure_run_folder(uninterrupted):
    """build_report (what `jaxquad report DIR` and the end of `jaxquad failure` call) on a failure run's
    folder: the page, its PDF and figures, with the run's estimate as the report writes numbers."""
    import html
    import re

    from jaxquad.report import build_report
    from jaxquad.report.document import fmt

    run, out = uninterrupted, uninterrupted.out
    paths = build_report(out)
    assert paths["html"] == out / "report.html" and paths["pdf"] == out / "report.pdf"
    assert {"figure:subset-levels", "figure:failure-map"} <= set(paths)
    for key, p in paths.items():
        assert p.read_bytes()[:4] in (b"\x89PNG", b"%PDF", b"<!DO"), key
    assert not list(out.rglob("*.tmp"))
    text = " ".join(html.unescape(re.sub(r"<[^>]+>", " ", paths["html"].read_text())).split())
    assert f"P(failure) = {fmt(run.probability)}, 95% [{fmt(run.ci_low)}, {fmt(run.ci_high)}]" in text
    assert f"{run.evaluations} closed loops" in text and "Intermediate levels" in text


def test_ctrl_c_says_how_to_continue_in_the_default_folder(study_file, tmp_path, monkeypatch):
    """No --out and no --controller: the message names the folder the run chose (the study's only
    controller) and the command that continues it."""
    monkeypatch.chdir(tmp_path)
    Interrupt(monkeypatch, at=3)
    res = runner.invoke(app, ["failure", str(study_file), "--samples", "500", "--no-report"])
    assert res.exit_code == 130, res.output
    assert "continue with jaxquad resume runs/hover-rare/failure-pid" in res.output
    assert (
        json.loads(Path("runs/hover-rare/failure-pid/manifest.json").read_text())["status"] == "interrupted"
    )
