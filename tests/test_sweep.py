"""The sweep engine: loop equivalence, determinism, chunk-size invariance, resume after kill -9,
the parquet schema, divergence accounting, and the CLI's exit codes."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import traced
from typer.testing import CliRunner

from jaxquad import sweep as sw
from jaxquad.certificate import mpc_certificate
from jaxquad.cli import app
from jaxquad.controllers import linear_mpc, pid
from jaxquad.dynamics import AXES
from jaxquad.errors import StudyWarning
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate
from jaxquad.study import StudyError, draw_design, load_study
from jaxquad.sweep.single import run_single

STUDY = """
name = "tiny"
precision = "{precision}"
[sampler]
method = "random"
samples = {samples}
seed = 11
[scenario]
reference = "tracking"
steps = 25
[scenario.disturbance]
amplitude = 0.05
[controllers.do-afmpc]
type = "do-afmpc"
[controllers.pid]
type = "pid"
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[uncertain.inertia_z]
dist = "{inertia_z_dist}"
{inertia_z_args}
relative = true
[uncertain.x0_roll]
dist = "normal"
mean = 0.0
std = 0.05
[uncertain.noise_angle_std]
dist = "uniform"
low = 0.0
high = 0.002
"""


def write_study(
    tmp_path,
    *,
    samples=40,
    precision="float32",
    inertia_z=("uniform", "low = 0.9\nhigh = 1.1"),
    name="study.toml",
):
    path = tmp_path / name
    path.write_text(
        STUDY.format(
            samples=samples, precision=precision, inertia_z_dist=inertia_z[0], inertia_z_args=inertia_z[1]
        )
    )
    return path


def sweep(path, out, **kw):
    kw.setdefault("devices", 1)
    return sw.run_sweep(path, out=out, progress=False, **kw).results


@pytest.mark.slow
def test_determinism_and_chunk_size_invariance_bit_for_bit(tmp_path):
    path = write_study(tmp_path, samples=150)
    kw = {"controllers": ["do-afmpc"]}
    a = sweep(path, tmp_path / "a", chunk_size=64, **kw)  # 3 chunks of one 64-lane block, the last padded
    b = sweep(path, tmp_path / "b", chunk_size=64, **kw)
    c = sweep(path, tmp_path / "c", chunk_size=150, **kw)  # one chunk of 3 blocks (padded to 192)
    pd.testing.assert_frame_equal(a, b, check_exact=True)
    pd.testing.assert_frame_equal(a, c, check_exact=True)
    on_disk = pd.read_parquet(tmp_path / "c" / "results.parquet")
    pd.testing.assert_frame_equal(c, on_disk, check_exact=True)
    assert len(a) == 150 and a["sample"].tolist() == list(range(150))


def test_a_sample_runs_in_the_same_lane_whatever_the_chunk_size(tmp_path):
    # Chunks of 100 and of 16 start inside 64-lane blocks (at samples 100, 16, 48, ...): each runs its
    # samples in the lanes they have in chunks of 64 (i % 64), since a block's lanes do not all
    # round alike. Were every chunk to begin at lane 0, samples 127, 163 and 191 of these 200
    # PID loops would change with chunks of 100, 127 and 191 with chunks of 16.
    path = write_study(tmp_path, samples=200)
    kw = {"controllers": ["pid"]}
    a = sweep(path, tmp_path / "a", chunk_size=64, **kw)
    for size in (100, 16):
        pd.testing.assert_frame_equal(
            a, sweep(path, tmp_path / f"{size}", chunk_size=size, **kw), check_exact=True
        )


def test_a_chunk_builds_its_inputs_once_and_each_step_takes_its_slice(tmp_path, monkeypatch):
    # A chunk of 200 DO-AFMPC samples starting at sample 30 runs 4 steps of one 64-lane block (30
    # lanes of padding in front, 26 at the end). Its inputs are built in one call for the whole
    # chunk, not one per step (that host call per step was most of a chunk's host time), and each
    # step runs exactly the inputs its own samples get when built alone, leaf for leaf, bit for bit.
    from jaxquad.sweep import chunk
    from jaxquad.sweep.inputs import design_rows, loop_inputs
    from jaxquad.sweep.runtime import precision

    study = load_study(write_study(tmp_path, samples=230))
    design = draw_design(study)
    samples = np.arange(30, 230)
    calls, steps = [], []
    monkeypatch.setattr(chunk, "loop_inputs", lambda *a: calls.append(a) or loop_inputs(*a))
    monkeypatch.setattr(chunk, "chunk_program", lambda inputs, **kw: steps.append(inputs) or (None, None))
    task = chunk.ChunkTask(study, "do-afmpc", 0, samples, design_rows(design, samples), 200)
    chunk.start_chunk(task)
    assert len(calls) == 1 and len(steps) == 4
    pad = chunk.padded(samples, 256, 30)
    for i, part in enumerate(steps):
        own = samples[pad[i * 64 : (i + 1) * 64]]
        with precision(study.precision):
            alone = chunk._on_host(loop_inputs(study, "do-afmpc", design_rows(design, own), own))
        got, want = jax.tree_util.tree_leaves(part), jax.tree_util.tree_leaves(alone)
        assert len(got) == len(want) > 30
        for g, w in zip(got, want, strict=True):
            assert np.asarray(g).dtype == np.asarray(w).dtype
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w), strict=True)


def test_a_saved_trace_is_its_rows_own_run(tmp_path):
    # The 100 worst of 200 PID loops rerun for traces.parquet, each in its lane of the sweep: the
    # largest |error| per axis recomputed from the trace in numpy (float32, as the loop computes it;
    # a subtraction and a maximum, exact) is the row's, bit for bit. Rerun in lanes 0..99, as before,
    # sample 191 (lane 63 in the sweep, 31 there) had another pitch error in the 7th digit.
    path = write_study(tmp_path, samples=200)
    res = sweep(path, tmp_path / "r", chunk_size=64, save_traces=100, controllers=["pid"]).set_index("sample")
    traces = pd.read_parquet(tmp_path / "r" / "traces.parquet")
    assert traces["sample"].nunique() == 100
    for s, g in traces.groupby("sample"):
        g = g.sort_values("k")
        keep = (g["k"] >= 1) & g["valid"]
        for a in ("roll", "pitch", "yaw"):
            e = g[f"{a}_rad"].to_numpy(np.float32) - g[f"ref_{a}_rad"].to_numpy(np.float32)
            worst = max(float(np.max(np.abs(e[keep.to_numpy()]), initial=0)), 0.0)
            assert worst == res.loc[s, f"max_abs_error_{a}_rad"], (s, a)


def test_one_compilation_per_controller(tmp_path):
    path = write_study(tmp_path, samples=50)
    kw = {"chunk_size": 24, "lanes": 24, "controllers": ["pid"]}  # (a width no other test uses)
    with traced() as traces:
        sweep(path, tmp_path / "r", **kw)  # 3 chunks, the last one padded
    assert traces["chunk_program"] == 1  # once, whatever the chunk count
    with traced() as traces:  # other samples, seed and chunk count: the same program
        sweep(path, tmp_path / "again", samples=70, seed=3, **kw)
    assert traces["chunk_program"] == 0


def test_the_next_chunk_is_dispatched_before_the_current_one_is_awaited(tmp_path, monkeypatch):
    # The local executor keeps the devices fed: chunk i + 1's steps are queued before chunk i's
    # are awaited (and stored), the next controller's first chunk before the last one of the
    # controller before it (that call compiles PID's program while DO-AFMPC's chunk runs). The
    # rows are those of a sweep of one chunk at a time, bit for bit.
    from jaxquad.sweep import chunk, executors

    path = write_study(tmp_path)
    events = []
    start, rows = executors.start_chunk, chunk.StartedChunk.rows
    monkeypatch.setattr(
        executors, "start_chunk", lambda t, d: events.append(f"start {t.controller} {t.index}") or start(t, d)
    )
    monkeypatch.setattr(
        chunk.StartedChunk,
        "rows",
        lambda self, on_block=None: (
            events.append(f"rows {self.task.controller} {self.task.index}") or rows(self, on_block)
        ),
    )
    fed = sweep(path, tmp_path / "fed", chunk_size=20)
    assert events == [  # the study's order: do-afmpc, then pid
        "start do-afmpc 0",
        "start do-afmpc 1",
        "rows do-afmpc 0",
        "start pid 0",
        "rows do-afmpc 1",
        "start pid 1",
        "rows pid 0",
        "rows pid 1",
    ]
    one_at_a_time = lambda self, tasks, report=None: ((t, chunk.run_chunk(t, self.devices)) for t in tasks)  # noqa: E731
    monkeypatch.setattr(executors.LocalExecutor, "run", one_at_a_time)
    alone = sweep(path, tmp_path / "alone", chunk_size=20)
    pd.testing.assert_frame_equal(fed, alone, check_exact=True)


def test_a_chunk_that_fails_to_start_stops_the_sweep_after_the_one_before_is_stored(tmp_path, monkeypatch):
    # Chunk 2 cannot start (here: its program fails): chunks 0 and 1 are stored before the error
    # ends the sweep, and a resume computes chunk 2 only, to the rows of an uninterrupted run.
    from jaxquad.sweep import executors

    path = write_study(tmp_path)
    kw = {"chunk_size": 16, "controllers": ["pid"]}
    full = sweep(path, tmp_path / "full", **kw)
    start = executors.start_chunk

    def fails_at_2(task, devices):
        if task.index == 2:
            raise RuntimeError("chunk 2 cannot start")
        return start(task, devices)

    monkeypatch.setattr(executors, "start_chunk", fails_at_2)
    with pytest.raises(RuntimeError, match="chunk 2 cannot start"):
        sweep(path, tmp_path / "r", **kw)
    assert sorted(f.name for f in (tmp_path / "r" / "chunks").iterdir()) == [
        "pid-000000.parquet",
        "pid-000001.parquet",
    ]
    started = []
    monkeypatch.setattr(executors, "start_chunk", lambda t, d: started.append(t.index) or start(t, d))
    resumed = sweep(path, tmp_path / "r", resume=True, **kw)
    assert started == [2]
    pd.testing.assert_frame_equal(resumed, full, check_exact=True)


@pytest.mark.slow
def test_sweep_equals_a_loop_of_single_simulations(tmp_path):
    # 64 samples in chunks of 16 (each chunk one padded block of 64 lanes): 4 chunks per controller.
    path = write_study(tmp_path, samples=64, precision="float64")
    res = sweep(path, tmp_path / "r", chunk_size=16)
    study = load_study(path)
    design = draw_design(study)
    assert np.array_equal(res[res.controller == "pid"]["inertia_x"], design["inertia_x"])
    step = jax.jit(simulate)
    for controller in ("do-afmpc", "pid"):
        rows = res[res.controller == controller].set_index("sample")
        for i in range(0, 64, 1 if controller == "pid" else 4):
            with sw.precision(study.precision):
                one = sw.loop_inputs(study, controller, {k: v[[i]] for k, v in design.items()}, np.array([i]))
                one = jax.tree_util.tree_map(lambda v: v[0], one)
                m = step(one.controller, one.scenario, one.plant).metrics
            np.testing.assert_allclose(
                rows.loc[i, ["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
                np.asarray(m.rmse_rad),
                rtol=1e-6,
            )
            np.testing.assert_allclose(rows.loc[i, "control_effort"], float(m.control_effort), rtol=1e-6)
            assert rows.loc[i, "diverged"] == bool(m.diverged)
            if controller == "do-afmpc":  # its certificate too, which the chunk works out per block
                with sw.precision(study.precision):
                    cert = jax.jit(mpc_certificate)(one.controller, one.plant.inertia)
                # 1e-9: the float64 certificate's own accuracy (tests/test_certificate.py)
                for col in ("spectral_radius", "lyapunov_min_eig", "observer_contraction"):
                    np.testing.assert_allclose(
                        rows.loc[i, f"cert_{col}"], float(getattr(cert, col)), rtol=1e-9
                    )


@pytest.mark.slow
def test_parquet_schema_summary_and_manifest(tmp_path):
    path = write_study(tmp_path, samples=20)
    sweep(path, tmp_path / "r", chunk_size=16, save_traces=2)
    df = pd.read_parquet(tmp_path / "r" / "results.parquet")
    expected = {
        "controller": object,
        "controller_type": object,
        "sample": np.int64,
        "inertia_x": np.float64,
        "inertia_z": np.float64,
        "x0_roll": np.float64,
        "noise_angle_std": np.float64,
        "diverged": bool,
        "diverged_step": np.int32,
        "cert_lyapunov_ok": bool,
    }
    for col, dtype in expected.items():
        assert col in df, col
        if dtype is not object:
            assert df[col].dtype == dtype, (col, df[col].dtype)
    for stem in ("rmse", "rmse_steady", "max_abs_error"):
        for a in ("roll", "pitch", "yaw"):
            assert f"{stem}_{a}_rad" in df
    for col in (
        "settling_time_s",
        "control_effort",
        "qp_max_primal_residual",
        "qp_max_dual_residual",
        "qp_nonconverged_fraction",
        "mean_horizon",
        "time_at_limit_roll_fraction",
        "cert_spectral_radius",
        "cert_lyapunov_min_eig",
        "cert_observer_contraction",
    ):
        assert col in df and df[col].dtype.kind == "f", col
    assert list(df[["controller", "sample"]].itertuples(index=False)) == sorted(
        df[["controller", "sample"]].itertuples(index=False)
    )
    summary = pd.read_csv(tmp_path / "r" / "summary.csv")
    assert {
        "controller",
        "metric",
        "n_samples",
        "n_failed",
        "n_used",
        "mean",
        "std",
        "median",
        "p95",
        "max",
    } <= set(summary.columns)
    m = json.loads((tmp_path / "r" / "manifest.json").read_text())
    assert m["status"] == "complete" and m["settings"]["seed"] == 11
    assert len(m["settings"]["study_sha256"]) == 64
    assert {"jax", "numpy", "pandas"} <= set(m["versions"]) and m["wall_s"] > 0
    assert (tmp_path / "r" / "study.toml").read_bytes() == path.read_bytes()
    traces = pd.read_parquet(tmp_path / "r" / "traces.parquet")
    assert traces.groupby("controller")["sample"].nunique().tolist() == [2, 2]


def test_a_diverging_sample_is_counted_and_the_others_are_unaffected(tmp_path):
    grid = ("grid", "values = [1.0, 0.001]")  # every other sample: Jzz 1000x too small
    with pytest.warns(StudyWarning, match="differs from the controller's model by more than 2x"):
        bad = sweep(write_study(tmp_path, samples=16, inertia_z=grid), tmp_path / "bad", chunk_size=16)
    ok = sweep(
        write_study(tmp_path, samples=16, inertia_z=("grid", "values = [1.0, 1.0]"), name="ok.toml"),
        tmp_path / "ok",
        chunk_size=16,
    )
    absurd = bad["inertia_z"] < 0.01
    assert bad.loc[absurd, "diverged"].all() and not bad.loc[~absurd, "diverged"].any()
    metrics = [c for c in bad.columns if c.startswith(("rmse", "control_effort", "qp_", "cert_"))]
    pd.testing.assert_frame_equal(bad.loc[~absurd, metrics], ok.loc[~absurd, metrics], check_exact=True)
    summary = pd.read_csv(tmp_path / "bad" / "summary.csv")
    assert (summary["n_failed"] == 8).all() and (summary["n_used"] <= 8).all()
    rmse = summary[(summary.controller == "pid") & (summary.metric == "rmse_roll_rad")].iloc[0]
    assert rmse["mean"] == pytest.approx(bad.loc[~absurd & (bad.controller == "pid"), "rmse_roll_rad"].mean())


@pytest.mark.slow
def test_resume_after_kill_9_equals_an_uninterrupted_run(tmp_path):
    path = write_study(tmp_path, samples=96)
    out = tmp_path / "killed"
    code = textwrap.dedent(f"""
        from jaxquad.sweep import run_sweep
        run_sweep({str(path)!r}, out={str(out)!r}, chunk_size=16, devices=1, progress=False,
                  controllers=["do-afmpc"])
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "chunks").glob("*.parquet")):
        time.sleep(0.05)
    # While it runs, a second sweep on the folder is refused, naming the process that holds it.
    with pytest.raises(StudyError, match=rf"is in use by another sweep \(pid {proc.pid} on "):
        sw.resume_sweep(out, devices=1, progress=False)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = list((out / "chunks").glob("*.parquet"))
    assert 1 <= len(done) < 6 and not (out / "results.parquet").exists()
    # Each chunk stored before the kill has its record in the journal (one line each, appended).
    lines = (out / "chunks.jsonl").read_text().splitlines()
    records = {f"{r['controller']}-{r['index']:06d}": r for r in map(json.loads, lines)}
    for f in done:
        if f.stem in records:  # (the kill may fall between a chunk's file and its record)
            assert records[f.stem]["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert len(records) >= len(done) - 1
    # The killed process's lock is gone with it: the resume takes the folder.
    resumed = sweep(path, out, chunk_size=16, resume=True, controllers=["do-afmpc"])
    full = sweep(path, tmp_path / "full", chunk_size=16, controllers=["do-afmpc"])
    pd.testing.assert_frame_equal(resumed, full, check_exact=True)
    # The killed session, which nothing ended, is marked so by the resume.
    sessions = json.loads((out / "manifest.json").read_text())["sessions"]
    assert [s["status"] for s in sessions] == ["interrupted", "complete"]


@pytest.mark.slow
def test_two_cpu_devices_give_the_results_of_one_bit_for_bit(tmp_path):
    # A fresh process: the CPU device count is fixed at JAX's first operation.
    # 70 samples in one chunk: two blocks of 64 lanes, one per device when there are two.
    path = write_study(tmp_path, samples=70)
    # This process's single-device sweep first: the subprocess's takes the program from the cache.
    here = sweep(path, tmp_path / "here", chunk_size=70)
    # The inputs go to the devices from the host: no program of JAX's compiled to split them.
    code = textwrap.dedent(f"""
        import jax
        from jaxquad.sweep import run_sweep, use_cpu_devices
        assert use_cpu_devices() == 2
        compiled = []
        jax.monitoring.register_event_duration_secs_listener(
            lambda event, s, **kw: compiled.append(kw.get("fun_name", ""))
            if event == "/jax/core/compile/backend_compile_duration" else None)
        for devices, out in ((2, "two"), (1, "one")):
            run_sweep({str(path)!r}, out={str(tmp_path)!r} + "/" + out, chunk_size=70,
                      devices=devices, progress=False)
        assert not [n for n in compiled if "slice" in n], compiled
    """)
    env = {**os.environ, "JAX_NUM_CPU_DEVICES": "2"}  # two devices whatever the machine's cores
    subprocess.run([sys.executable, "-c", code], check=True, timeout=600, env=env)
    one = pd.read_parquet(tmp_path / "one" / "results.parquet")
    two = pd.read_parquet(tmp_path / "two" / "results.parquet")
    pd.testing.assert_frame_equal(one, two, check_exact=True)
    manifest = json.loads((tmp_path / "two" / "manifest.json").read_text())
    assert manifest["sessions"][-1]["devices"] == 2
    # And both equal this process's single-device sweep: the device count is not part of the result.
    pd.testing.assert_frame_equal(here, one, check_exact=True)


def test_timing_csv_holds_a_measured_time_per_step_per_controller(tmp_path):
    text = write_study(tmp_path, samples=4).read_text() + "[timing]\nenabled = true\nrepeats = 3\n"
    path = tmp_path / "timed.toml"
    path.write_text(text)
    sweep(path, tmp_path / "r")
    timing = pd.read_csv(tmp_path / "r" / "timing.csv")
    assert timing["controller"].tolist() == ["do-afmpc", "pid"]
    assert (timing["steps"] == 25).all() and (timing["repeats"] == 3).all()
    assert np.all(np.isfinite(timing["us_per_step"])) and (timing["us_per_step"] > 0).all()
    np.testing.assert_allclose(timing["us_per_step"], timing["median_run_s"] / 25 * 1e6, rtol=1e-12)
    assert (timing["compile_s"] > 0).all()
    # A study without [timing] writes none.
    sweep(write_study(tmp_path, samples=4), tmp_path / "untimed", controllers=["pid"])
    assert not (tmp_path / "untimed" / "timing.csv").exists()


runner = CliRunner()


def test_cli_bad_study_exits_2_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        '[controllers.a]\ntype = "do-afmpc"\n[uncertain.inertia_x]\ndist = "uniform"\n'
        "low = 1.2\nhigh = 1.1\nrelative = true\n"
    )
    out = tmp_path / "out"
    res = runner.invoke(app, ["sweep", str(bad), "--out", str(out)])
    assert res.exit_code == 2 and "uncertain.inertia_x.low: must be <= high" in res.output
    assert not out.exists()
    res = runner.invoke(app, ["sweep", str(tmp_path / "missing.toml"), "--out", str(out)])
    assert res.exit_code == 2 and "does not exist" in res.output and not out.exists()


def test_cli_runs_prints_a_summary_and_refuses_a_changed_study_on_resume(tmp_path):
    path = write_study(tmp_path, samples=16)
    out = tmp_path / "r"
    base = ["sweep", str(path), "--out", str(out), "--no-progress", "--no-report", "--controllers", "pid"]
    res = runner.invoke(app, [*base, "--chunk-size", "16"])
    assert res.exit_code == 0, res.output
    assert "pid" in res.output and "rmse roll" in res.output
    again = runner.invoke(app, base)
    assert again.exit_code == 2 and "--out" in again.output and "already holds a sweep" in again.output
    changed = runner.invoke(app, [*base, "--seed", "5", "--resume"])
    assert (
        changed.exit_code == 2 and "--seed: " in changed.output and "seed (was 11, now 5)" in changed.output
    )
    fresh = tmp_path / "devices"
    bad = runner.invoke(app, ["sweep", str(path), "--out", str(fresh), "--devices", "0", "--no-progress"])
    assert bad.exit_code == 2 and "--devices: must be >= 1" in bad.output and not fresh.exists()
    many = runner.invoke(app, ["sweep", str(path), "--out", str(fresh), "--devices", "500", "--no-progress"])
    assert many.exit_code == 2 and "--devices: must be <=" in many.output and not fresh.exists()


@pytest.mark.slow
def test_block_width_is_a_setting_results_agree_to_rounding_and_resume_keeps_it(tmp_path):
    path = write_study(tmp_path, samples=40)
    narrow = sweep(path, tmp_path / "16", chunk_size=40, lanes=16)  # 3 blocks of 16 per controller
    again = sweep(path, tmp_path / "16b", chunk_size=16, lanes=16)  # 3 chunks of one block
    pd.testing.assert_frame_equal(narrow, again, check_exact=True)
    wide = sweep(path, tmp_path / "64", chunk_size=40)
    rmse = [f"rmse_{a}_rad" for a in AXES]
    rel = lambda c: np.abs(
        narrow.loc[narrow.controller == c, rmse].to_numpy() / wide.loc[wide.controller == c, rmse].to_numpy()
        - 1
    )
    # Another width rounds differently in float32 (a few ulps per operation). PID is a smooth map
    # of its inputs: 25 steps stay within 1e-6. DO-AFMPC's horizon switches and QP active sets can
    # turn an ulp into a different discrete choice (measured on 200 samples: median 3e-7, max 1%
    # on one sample), so most samples agree to 1e-4 and the study's mean to 1e-3.
    assert rel("pid").max() < 1e-6
    assert np.median(rel("do-afmpc")) < 1e-4
    np.testing.assert_allclose(
        narrow.loc[narrow.controller == "do-afmpc", rmse].mean(),
        wide.loc[wide.controller == "do-afmpc", rmse].mean(),
        rtol=1e-3,
    )
    manifest = json.loads((tmp_path / "16" / "manifest.json").read_text())
    assert manifest["settings"]["lanes"] == 16
    with pytest.raises(StudyError, match="lanes"):
        sweep(path, tmp_path / "16", chunk_size=40, lanes=64, resume=True)  # resumed with other lanes
    result = CliRunner().invoke(app, ["sweep", str(path), "--out", str(tmp_path / "x"), "--lanes", "0"])
    assert result.exit_code == 2 and "--lanes" in result.output and not (tmp_path / "x").exists()


@pytest.mark.slow
def test_a_second_run_takes_its_programs_from_the_compilation_cache(tmp_path):
    path = write_study(tmp_path, samples=8)
    code = textwrap.dedent("""
        import json, sys, jax
        hits, compiled = [], []
        jax.monitoring.register_event_listener(
            lambda name, **kw: hits.append(name) if name == "/jax/compilation_cache/cache_hits" else None
        )
        jax.monitoring.register_event_duration_secs_listener(
            lambda name, s, **kw: compiled.append(kw.get("fun_name"))
            if name == "/jax/core/compile/backend_compile_duration" else None
        )
        from jaxquad.cli import app
        try:
            app(sys.argv[1:], standalone_mode=False)
        finally:
            print("RUN", json.dumps({"hits": len(hits), "compiled": compiled}))
    """)
    # Every compile cached, however short: PID's program is then enough to show the cache at work
    # (JAX keeps only compiles over 1 s by default; DO-AFMPC's, ~20 s on 2 busy cores, was needed).
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "JAXQUAD_COMPILE_CACHE": "1"}
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    runs = []
    for name in ("first", "second"):
        args = [
            "sweep",
            str(path),
            "--out",
            str(tmp_path / name),
            "--no-progress",
            "--no-report",
            "--devices",
            "1",
            "--controllers",
            "pid",
        ]
        run = subprocess.run(
            [sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, timeout=600
        )
        assert run.returncode == 0, run.stderr
        runs.append(json.loads(run.stdout.rsplit("RUN", 1)[1]))
    # The first run compiled its programs, the chunk program among them; the second took every one of
    # them from the cache (JAX's compile event marks a program's compile or its load from the cache).
    assert runs[0]["hits"] == 0 and "jit(chunk_program)" in runs[0]["compiled"]
    assert runs[1]["compiled"] == runs[0]["compiled"] and runs[1]["hits"] == len(runs[0]["compiled"])
    assert any((tmp_path / "cache" / "jaxquad" / "xla").iterdir())
    first, second = (pd.read_parquet(tmp_path / n / "results.parquet") for n in ("first", "second"))
    pd.testing.assert_frame_equal(first, second, check_exact=True)


def test_default_chunk_is_one_block_and_run_folders_from_before_lanes_resume(tmp_path):
    wide = write_study(tmp_path, samples=1300, name="wide.toml")
    sweep(wide, tmp_path / "wide", lanes=1280, controllers=["pid"])
    manifest = json.loads((tmp_path / "wide" / "manifest.json").read_text())
    assert manifest["settings"]["chunk_size"] == 1280  # min(max(1024, lanes), samples): one block
    path = write_study(tmp_path, samples=300)
    # A folder written before `lanes` was a setting ran 64-lane blocks: resuming it with the default works.
    old = tmp_path / "old"
    full = sweep(path, old, chunk_size=100, controllers=["pid"])
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["settings"]["lanes"]
    for key in ("inputs", "manifest_sha256"):  # nor the records that came later
        del manifest[key]
    (old / "manifest.json").write_text(json.dumps(manifest))
    (old / "chunks" / "pid-000001.parquet").unlink()
    (old / "results.parquet").unlink()
    resumed = sweep(path, old, chunk_size=100, controllers=["pid"], resume=True)
    pd.testing.assert_frame_equal(resumed, full, check_exact=True)


@pytest.mark.slow
def test_sampled_controller_options_equal_single_runs_built_by_the_factory(tmp_path):
    # Sampling w_scale crashed before the parameter registry (KeyError in the per-sample build).
    path = tmp_path / "options.toml"
    path.write_text("""
precision = "float64"
[sampler]
samples = 6
seed = 2
[scenario]
steps = 15
[controllers.mpc]
type = "mpc"
[controllers.pid]
type = "pid"
[uncertain."mpc.w_scale"]
dist = "uniform"
low = 0.5
high = 2.0
[uncertain."pid.wn"]
dist = "uniform"
low = 2.0
high = 4.0
""")
    df = sweep(path, tmp_path / "r", lanes=8).set_index(["controller", "sample"])
    step = jax.jit(simulate)
    scen, pl = paper_scenario("tracking", steps=15, dtype=np.float64), plant(dtype=np.float64)
    with sw.precision("float64"):
        for i in range(6):
            s, wn = df.loc[("mpc", i), "mpc.w_scale"], df.loc[("pid", i), "pid.wn"]
            for c, ctrl in (("mpc", linear_mpc(w=(0.075 * s, 0.075 * s, 0.045 * s))), ("pid", pid(wn=wn))):
                m = step(ctrl, scen, pl).metrics
                np.testing.assert_allclose(
                    df.loc[(c, i), ["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
                    np.asarray(m.rmse_rad),
                    rtol=1e-6,  # the QP's tolerance: batched and unbatched kernels may round differently
                )
                if c == "mpc":  # each sample's certificate is its own controller's (w_scale varies)
                    cert = jax.jit(mpc_certificate)(ctrl, pl.inertia)
                    np.testing.assert_allclose(
                        df.loc[(c, i), "cert_spectral_radius"], float(cert.spectral_radius), rtol=1e-9
                    )


def test_a_sweep_leaves_the_process_precision_as_it_found_it(tmp_path):
    path = tmp_path / "timed.toml"
    timed = write_study(tmp_path, samples=4, precision="float64").read_text()
    path.write_text(timed + "[timing]\nenabled = true\nrepeats = 1\n")
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", False)
    try:
        sweep(path, tmp_path / "r", controllers=["pid"], save_traces=1)  # chunks, timing, traces
        assert jax.config.jax_enable_x64 is False
        assert run_single(controller="pid", steps=5, precision="float64").summary["precision"] == "float64"
        assert jax.config.jax_enable_x64 is False
    finally:
        jax.config.update("jax_enable_x64", before)


def assert_equal_but_the_last_bits(a, b):
    """Two programs' output leaves: floats equal to float64's last bits (rtol 1e-9), the rest exactly."""
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12, equal_nan=True)
        else:
            assert np.array_equal(x, y)


def test_the_chunk_program_compiles_with_its_options_which_round_float64_in_the_last_bits(tmp_path):
    """chunk_program compiles with COMPILER_OPTIONS (XLA's CPU loop emitters and every small loop
    as one function, per program): its compiled program is not the one XLA's defaults give, more of
    its loops are hoisted, and the float64 numbers are those of the defaults' program but for the
    last bits, which 25 steps of closed loop amplify to at most ~5e-13 rad of RMSE (measured,
    DO-AFMPC; docs/performance.md). PID, one 8-lane block: a cheap program that has the plant's
    kernels, whose float32 rounding the options change."""
    from jaxquad.sweep.chunk import chunk_program
    from jaxquad.sweep.inputs import design_rows
    from jaxquad.sweep.runtime import COMPILER_OPTIONS

    assert COMPILER_OPTIONS == {
        "xla_cpu_use_fusion_emitters": False,
        "xla_backend_extra_options": "xla_cpu_small_while_loop_byte_threshold=1073741824",
    }
    study = load_study(write_study(tmp_path, samples=8, precision="float64"))
    design = draw_design(study)
    samples = np.arange(8)
    statics = ("with_trajectory", "devices", "lanes", "shared_controller")
    defaults = jax.jit(chunk_program.__wrapped__, static_argnames=statics)
    with sw.precision("float64"):
        inputs = sw.loop_inputs(study, "pid", design_rows(design, samples), samples)
        ours = chunk_program.trace(inputs, lanes=8).lower().compile()
        theirs = defaults.trace(inputs, lanes=8).lower().compile()
        assert ours.as_text() != theirs.as_text()
        assert ours.as_text().count("xla_cpu_small_call") > theirs.as_text().count("xla_cpu_small_call")
        a, b = jax.tree_util.tree_leaves(ours(inputs)), jax.tree_util.tree_leaves(theirs(inputs))
    assert_equal_but_the_last_bits(a, b)


def test_a_single_run_and_timing_compile_with_the_chunks_options(tmp_path):
    """The one loop of ``jaxquad simulate`` and of ``[timing]`` is ``simulate`` compiled with
    COMPILER_OPTIONS (loop emitters, small loops hoisted), as the chunk program is: not the program
    XLA's defaults give, more of its loops hoisted, float64 numbers those of the defaults' program
    but for the last bits (PID, 15 steps: a cheap loop that has the plant's kernels); ``[timing]``
    times that program."""
    from jaxquad.sweep import single, timing
    from jaxquad.sweep.inputs import nominal_inputs

    study = load_study(write_study(tmp_path, samples=4, precision="float64"))
    with sw.precision("float64"):
        one = jax.tree_util.tree_map(lambda v: v[0], nominal_inputs(study, "pid", np.zeros(1, np.int64)))
        args = (one.controller, paper_scenario("tracking", steps=15, dtype=np.float64), one.plant)
        ours = single.single_loop.trace(*args).lower().compile()
        theirs = jax.jit(simulate).trace(*args).lower().compile()
        assert ours.as_text() != theirs.as_text()
        assert ours.as_text().count("xla_cpu_small_call") > theirs.as_text().count("xla_cpu_small_call")
        a, b = jax.tree_util.tree_leaves(ours(*args)), jax.tree_util.tree_leaves(theirs(*args))
    assert_equal_but_the_last_bits(a, b)
    assert timing.single_loop is single.single_loop


def test_a_chunk_reports_each_block_and_equals_the_chunk_in_one_call(tmp_path):
    """run_chunk runs a chunk a block at a time (what the progress bar counts): the blocks' samples
    are reported as each finishes, and the rows equal one call of the whole padded chunk (lax.map
    over its blocks), bit for bit. PID, 25 steps: a cheap program."""
    from jaxquad.study.columns import flatten
    from jaxquad.sweep.chunk import ChunkTask, chunk_program, padded, run_chunk
    from jaxquad.sweep.inputs import design_rows

    study = load_study(write_study(tmp_path, samples=100))
    design = draw_design(study)
    samples = np.arange(100)
    task = ChunkTask(study, "pid", 0, samples, design_rows(design, samples), chunk_size=256, lanes=32)
    blocks = []
    rows = run_chunk(task, on_block=blocks.append)
    assert blocks == [32, 32, 32, 4]  # the padding of the chunk to 256 is never run
    pad = padded(samples, 128)
    with sw.precision(study.precision):
        inputs = sw.loop_inputs(study, "pid", {k: v[pad] for k, v in task.rows.items()}, pad)
        whole = flatten(*chunk_program(inputs, lanes=32)[:2])
    for name, col in whole.items():
        assert np.array_equal(rows[name].to_numpy(), col[:100], equal_nan=True), name
