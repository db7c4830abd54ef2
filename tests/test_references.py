"""References in seconds: note 15's tracking manoeuvre at any dt, and the step and doublet references of
a study file (jaxquad/scenario.py, jaxquad/study/parse.py), each checked against plain numpy."""

from pathlib import Path

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from jaxquad import sweep as sw
from jaxquad.cli import app
from jaxquad.scenario import PAPER_DT, paper_reference, paper_scenario, step_reference
from jaxquad.simulate import simulate
from jaxquad.study import StudyError, parse_study
from jaxquad.sweep.inputs import nominal_inputs

pytestmark = [pytest.mark.quick]

DTYPES = (np.float32, np.float64)


def leaves(tree):
    return [np.asarray(v) for v in jax.tree_util.tree_leaves(tree)]


def first(tree):
    """Sample 0 of a batched pytree."""
    return jax.tree_util.tree_map(lambda v: v[0], tree)


def study(scenario: dict, controller: str = "pid", precision: str = "float64"):
    return parse_study(
        {"precision": precision, "scenario": scenario, "controllers": {"c": {"type": controller}}}
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_the_tracking_reference_at_the_paper_dt_is_todays_bit_for_bit(dtype):
    # The formula as it stood when the frequencies were 0.2/dt and 0.05 pi/dt, at dt = 0.2.
    dt = 0.2
    w1, w2 = 0.2 / dt, 0.05 * np.pi / dt
    today = [
        np.asarray(np.zeros(3), dtype),
        np.asarray(np.ones(3), dtype),
        np.asarray([w1, w2, w1], dtype),
        np.asarray([np.pi / 2 - 0.1, 0.0, np.pi / 2 - 0.1], dtype),
    ]
    ref = paper_reference(dtype)
    got = [ref.offset, ref.amplitude, ref.omega, ref.phase]
    for a, b in zip(got, today, strict=True):
        assert np.asarray(a).dtype == b.dtype and np.array_equal(np.asarray(a), b)
    for a, b in zip(leaves(paper_scenario("tracking", dtype=dtype).reference), today, strict=True):
        assert np.array_equal(a, b)
    # A study at the paper's dt builds the same reference.
    precision = "float64" if dtype == np.float64 else "float32"
    inputs = nominal_inputs(study({"reference": "tracking"}, precision=precision), "c", np.arange(2))
    for a, b in zip(leaves(first(inputs.scenario.reference)), today, strict=True):
        assert np.array_equal(a, b)


@pytest.mark.parametrize("dt", [0.1, 0.05])
def test_the_tracking_reference_is_the_paper_manoeuvre_in_seconds_at_any_dt(dt):
    steps = round(30.0 / dt)
    inputs = nominal_inputs(study({"reference": "tracking", "dt": dt, "steps": steps}), "c", np.arange(1))
    ref = first(inputs.scenario.reference)
    paper = paper_reference(np.float64)
    for a, b in zip(leaves(ref), leaves(paper), strict=True):  # the same signal, bit for bit
        assert np.array_equal(a, b)
    t = np.arange(steps + 1) * dt
    # Note 15 at dt = 0.2 s: r1 = r3 = cos(0.2 k - 0.1), r2 = sin(0.05 pi k), k = t / 0.2.
    k = t / PAPER_DT
    expected = np.stack([np.cos(0.2 * k - 0.1), np.sin(0.05 * np.pi * k), np.cos(0.2 * k - 0.1)], axis=-1)
    np.testing.assert_allclose(np.asarray(ref(t)), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref(t))[:, 0], np.cos(1.0 * t - 0.1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ref(t))[:, 1], np.sin(0.25 * np.pi * t), rtol=0, atol=1e-12)
    # The simulate command's scenario too.
    scen = paper_scenario("tracking", dt=dt, steps=steps, dtype=np.float64)
    for a, b in zip(leaves(scen.reference), leaves(paper), strict=True):
        assert np.array_equal(a, b)


def piecewise(t, amplitude, start, duration, dtype):
    """The step (duration None) or doublet at times ``t``, as plain numpy in ``dtype``."""
    a = np.broadcast_to(np.asarray(amplitude, dtype), (3,))
    start_ = np.asarray(start, dtype)
    on = (t >= start_)[..., None]
    if duration is None:
        return np.where(on, a, np.zeros_like(a))
    mid, end = np.asarray(start + duration, dtype), np.asarray(start + 2 * duration, dtype)
    first_half = on & (t < mid)[..., None]
    second_half = (t >= mid)[..., None] & (t < end)[..., None]
    return np.where(first_half, a, np.where(second_half, -a, np.zeros_like(a)))


CASES = [
    ("step", {"amplitude": [0.2, 0.0, -0.1], "start": 1.0}),
    ("step", {"amplitude": 0.3, "start": 0.0}),
    ("doublet", {"amplitude": [0.0, 0.25, 0.0], "start": 0.6, "duration": 1.0}),
    ("doublet", {"amplitude": [0.1, -0.2, 0.3], "start": 2.0, "duration": 0.3}),
]


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("dt", [0.2, 0.1])
@pytest.mark.parametrize(("kind", "table"), CASES)
def test_step_and_doublet_at_every_sample_and_in_the_preview(kind, table, dt, precision):
    dtype = np.float64 if precision == "float64" else np.float32
    steps = 40
    s = study({"reference": kind, "dt": dt, "steps": steps, kind: table}, precision=precision)
    inputs = nominal_inputs(s, "c", np.arange(1))
    ctrl, scen, plant = (first(v) for v in (inputs.controller, inputs.scenario, inputs.plant))
    amplitude, start, duration = table["amplitude"], table["start"], table.get("duration")
    res = jax.jit(lambda c, s_, p: simulate(c, s_, p, probe=lambda st, x, r: r))(ctrl, scen, plant)
    ddt = np.asarray(dt, dtype)
    t = np.arange(steps + 1).astype(dtype) * ddt
    np.testing.assert_array_equal(
        np.asarray(res.trajectory.reference), piecewise(t, amplitude, start, duration, dtype)
    )
    # What the PID read at each sample: r(k), r(k + 1) (its one-sample preview).
    k = np.arange(steps)[:, None] + np.arange(ctrl.preview + 1)
    preview = piecewise(k.astype(dtype) * ddt, amplitude, start, duration, dtype)
    np.testing.assert_array_equal(np.asarray(res.probe), preview)
    # An MPC previews np_max samples, past the run's end: the same signal over those times.
    mpc = nominal_inputs(
        study({"reference": kind, "dt": dt, "steps": steps, kind: table}, "mpc", precision), "c", np.arange(1)
    )
    np_max = first(mpc.controller).preview
    k = np.arange(steps)[:, None] + np.arange(np_max + 1)
    times = k.astype(dtype) * ddt
    ref = first(mpc.scenario.reference)
    np.testing.assert_array_equal(np.asarray(ref(times)), piecewise(times, amplitude, start, duration, dtype))


def test_step_reference_is_a_held_table_of_its_breakpoints():
    ref = step_reference([0.1, 0.2, 0.3], 1.0, duration=0.5, dtype=np.float64)
    assert ref.hold
    t = np.array([-5.0, 0.0, 0.999, 1.0, 1.2, 1.5, 1.99, 2.0, 100.0])
    a = np.array([0.1, 0.2, 0.3])
    expected = np.array([0 * a, 0 * a, 0 * a, a, a, -a, -a, 0 * a, 0 * a])
    np.testing.assert_array_equal(np.asarray(ref(t)), expected)


STEP_STUDY = """
name = "step"
precision = "float32"
[sampler]
samples = 4
seed = 3
[scenario]
reference = "{kind}"
steps = 25
[scenario.{kind}]
{table}
[controllers.pid]
type = "pid"
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
"""


def write_study(tmp_path: Path, kind: str, table: str) -> Path:
    path = tmp_path / "step.toml"
    path.write_text(STEP_STUDY.format(kind=kind, table=table))
    return path


def test_a_pid_sweep_of_a_roll_step_shows_its_error_in_roll_only(tmp_path):
    path = write_study(tmp_path, "step", "amplitude = [0.2, 0.0, 0.0]\nstart = 1.0")
    res = sw.run_sweep(path, out=tmp_path / "out", progress=False, devices=1).results
    assert len(res) == 4
    roll = res["rmse_roll_rad"].to_numpy(float)
    assert np.all(roll > 0.005) and np.all(roll < 0.2), roll  # a 0.2 rad step at 1 s of a 5 s run
    for axis in ("pitch", "yaw"):
        assert np.all(np.abs(res[f"rmse_{axis}_rad"].to_numpy(float)) < 1e-6), res[f"rmse_{axis}_rad"]


runner = CliRunner()


@pytest.mark.parametrize(
    ("kind", "table", "needle"),
    [
        ("step", "amplitude = 0.1\nstart = 1.0\nwidth = 2", "scenario.step.width: unknown key"),
        ("step", "start = 1.0", "scenario.step.amplitude: is required"),
        ("step", "amplitude = 0.1", "scenario.step.start: is required"),
        (
            "step",
            "amplitude = [0.1, 0.2]\nstart = 1.0",
            "scenario.step.amplitude: must be a number or a list of 3",
        ),
        ("step", "amplitude = nan\nstart = 1.0", "scenario.step.amplitude: must be finite"),
        (
            "step",
            "amplitude = [0.1, 2.0, 0.0]\nstart = 1.0",
            "scenario.step.amplitude: must be within the attitude bound",
        ),
        ("step", "amplitude = 0.1\nstart = -1.0", "scenario.step.start: must be in [0, 5) s"),
        ("step", "amplitude = 0.1\nstart = 5.0", "scenario.step.start: must be in [0, 5) s"),
        ("step", "amplitude = 0.1\nstart = 1.0\nduration = 1.0", "scenario.step.duration: unknown key"),
        ("doublet", "amplitude = 0.1\nstart = 1.0", "scenario.doublet.duration: is required"),
        (
            "doublet",
            "amplitude = 0.1\nstart = 1.0\nduration = 0.0",
            "scenario.doublet.duration: must be > 0 s",
        ),
        (
            "doublet",
            "amplitude = 0.1\nstart = 1.0\nduration = -2",
            "scenario.doublet.duration: must be > 0 s",
        ),
    ],
)
def test_bad_step_and_doublet_tables_exit_2_naming_the_key(tmp_path, kind, table, needle):
    path = write_study(tmp_path, kind, table)
    res = runner.invoke(
        app, ["sweep", str(path), "--out", str(tmp_path / "out"), "--no-progress", "--no-report"]
    )
    assert res.exit_code == 2, res.output
    assert res.output.startswith("Error: ") and needle in res.output, res.output
    assert "Traceback" not in res.output and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("scenario", "needle"),
    [
        ({"reference": "step"}, "scenario.step: reference = 'step' needs a [scenario.step] table"),
        ({"reference": "doublet", "doublet": 1.0}, "scenario.doublet: must be a table"),
        (
            {"reference": "tracking", "step": {"amplitude": 0.1, "start": 1.0}},
            "scenario.step: belongs to reference = 'step'; got reference = 'tracking'",
        ),
        (
            {"reference": "step", "step": {"amplitude": 0.1, "start": 1.0}, "doublet": {}},
            "scenario.doublet: belongs to reference = 'doublet'",
        ),
    ],
)
def test_a_step_table_and_its_reference_go_together(scenario, needle):
    with pytest.raises(StudyError) as e:
        study(scenario)
    assert needle in str(e.value)
