"""The airframe a study describes ([plant]) and the built-in controllers designed from it.

Independent checks: the PID's design against the eigenvalues of its discretised linear loop (numpy,
written here from the control law), the paper preset against the factories' own defaults (the
bits of every paper study), and each preset's nominal loops against what any working attitude loop
must do on a step and against a disturbance.
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest
from typer.testing import CliRunner

from jaxquad.cli import app
from jaxquad.controllers import make_controller
from jaxquad.controllers.design import default_wn, design, weight_scale
from jaxquad.errors import StudyError, StudyWarning
from jaxquad.metrics import SETTLE_TOL
from jaxquad.params import PRESETS
from jaxquad.simulate import simulate
from jaxquad.study import parse_study
from jaxquad.study.mismatch import all_failed, model_mismatch
from jaxquad.study.plant import describe_scenario, parse_plant
from jaxquad.sweep.inputs import nominal_inputs

runner = CliRunner()
BUILT_INS = ("pid", "mpc", "afmpc", "do-afmpc")
#: Each preset's loop rate in these tests: the paper's 0.2 s, and a nano attitude loop's 250 Hz.
RATES = {"paper": 0.2, "nano": 0.004}


def _leaves(tree):
    return [np.asarray(v) for v in jax.tree_util.tree_leaves(tree)]


@pytest.mark.quick
@pytest.mark.parametrize("name", BUILT_INS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_paper_preset_designs_the_paper_controllers_bit_for_bit(name, dtype):
    """On Table 1's airframe at 0.2 s every built-in is what its factory's defaults give: the same
    leaves, bit for bit (normalised W times exactly 1.0, wn = 3 exactly)."""
    with jax.enable_x64(dtype == np.float64):
        old = make_controller(name, dtype=dtype)
        new = design(name, PRESETS["paper"], dt=0.2, dtype=dtype)
        assert jax.tree_util.tree_structure(old) == jax.tree_util.tree_structure(new)
        for a, b in zip(_leaves(old), _leaves(new), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
    assert np.array_equal(weight_scale(PRESETS["paper"]), np.ones(3)) and default_wn(0.2) == 3.0


def _pid_spectral_radius(kp, ki, kd, inertia, dt):
    """Largest |eigenvalue| of one axis of the PID (jaxquad.controllers.pid's law: the integral
    updated before use, derivative on the measured rate) on the zero-order-hold double integrator."""
    a = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    b = np.array([dt**2 / (2 * inertia), dt / inertia, 0.0])
    # state [theta, omega, I]; e = -theta; I' = I + e dt; u = kp e + ki I' + kd (-omega)
    gain = np.array([-kp - ki * dt, -kd, ki])
    m = a + np.outer(b, gain)
    m[2] = [-dt, 0.0, 1.0]
    return max(abs(np.linalg.eigvals(m)))


@pytest.mark.quick
@pytest.mark.parametrize("preset", ["paper", "nano"])
@pytest.mark.parametrize("dt", [0.2, 0.05, 0.01, 0.004, 0.001])
def test_the_designed_pid_is_stable_at_any_sample_time(preset, dt):
    """The nominal discretised loop, limits lifted: spectral radius < 1 at every dt, the same at
    every dt (it depends on wn dt alone), and 0.82 at the paper's design point."""
    with jax.enable_x64(True):
        ctrl = design("pid", PRESETS[preset], dt=dt, dtype=np.float64)
    for i, j in enumerate(PRESETS[preset].inertia):
        rho = _pid_spectral_radius(float(ctrl.kp[i]), float(ctrl.ki[i]), float(ctrl.kd[i]), j, dt)
        assert rho == pytest.approx(0.8216, abs=1e-3)


NANO = """
name = "nano-check"
precision = "float64"
[plant]
preset = "{preset}"
[scenario]
steps = {steps}
dt = {dt}
{scenario}
[controllers.c]
type = "{controller}"
"""


def _loop(preset, controller, scenario, steps, dt):
    study = parse_study(
        __import__("tomllib").loads(
            NANO.format(preset=preset, controller=controller, scenario=scenario, steps=steps, dt=dt)
        )
    )
    inputs = nominal_inputs(study, "c", np.arange(1))
    one = jax.tree_util.tree_map(lambda v: v[0], inputs)
    return study, jax.jit(simulate)(one.controller, one.scenario, one.plant), one.controller.limits


@pytest.mark.parametrize("preset", ["paper", "nano"])
@pytest.mark.parametrize("controller", BUILT_INS)
def test_each_preset_s_nominal_loops_track_a_step_and_reject_a_disturbance(preset, controller):
    """A 0.2 rad step on every axis at 0.1 of the run, and hover against Section 6.2's sine scaled to
    the airframe's roll limit (the paper's 8.5%), on each preset's nominal plant at its loop rate.

    Bounds: finite, within the limits (the loop projects onto them: to rounding); settled (||e|| <
    0.05 rad for good) by 60% of the run; RMSE below half a loop that never moves (a 0.2 rad error
    from the step on: 0.2 sqrt(0.9)), and the final error under the settling band. Hover: never out
    of the band on a step; against the disturbance, within 0.2 rad (11.5 deg) of level, where the
    small-angle hover model every built-in is designed on holds (sin x within 0.7% of x): the
    controllers without an observer do not settle into the 0.05 rad band against the paper's own
    disturbance (that is the paper's point)."""
    dt = RATES[preset]
    steps = 150 if preset == "paper" else 250
    run = steps * dt
    step = f'reference = "step"\n[scenario.step]\namplitude = 0.2\nstart = {0.1 * run}'
    _, res, limits = _loop(preset, controller, step, steps, dt)
    x, u = np.asarray(res.trajectory.x), np.asarray(res.trajectory.control.u)
    m = res.metrics
    assert np.all(np.isfinite(x)) and not bool(m.diverged)
    assert np.all(np.abs(u) <= np.asarray(limits.u_max) * (1 + 1e-12))
    assert np.all(np.abs(np.diff(u, axis=0)) <= np.asarray(limits.du_max) * (1 + 1e-12))
    assert float(m.settling_time_s) <= 0.6 * run
    assert np.all(np.asarray(m.rmse_rad) < 0.5 * 0.2 * math.sqrt(0.9))
    assert np.linalg.norm(x[-1, [0, 2, 4]] - 0.2) < SETTLE_TOL

    amplitude = 0.1 * PRESETS[preset].torque_limits("paper")[0][0] / 1.182
    hover = f'reference = "hover"\n[scenario.disturbance]\namplitude = {float(amplitude)}'
    _, res, _ = _loop(preset, controller, hover, steps, dt)
    u = np.asarray(res.trajectory.control.u)
    assert not bool(res.metrics.diverged) and np.all(np.abs(u) <= np.asarray(limits.u_max) * (1 + 1e-12))
    assert np.all(np.asarray(res.metrics.max_abs_error_rad) < 0.2)


@pytest.mark.quick
def test_a_plant_table_gives_the_airframe_and_its_limits():
    nano = parse_plant({"preset": "nano"})
    assert nano == PRESETS["nano"] and nano.preset == "nano"
    with jax.enable_x64(True):
        lim = nano.input_limits("paper", np.float64)
        # From the rotors (X frame): 2 (k l / sqrt 2)(w_max^2 - w_min^2), 2 k_d (w_max^2 - w_min^2).
        c = 2.88e-8 * 0.046 / math.sqrt(2)
        assert np.allclose(lim.u_max, [2 * c * 2300**2, 2 * c * 2300**2, 2 * 1.72e-10 * 2300**2], rtol=1e-12)
    custom = parse_plant({"inertia": [0.02, 0.02, 0.035], "u_max": [2.0, 2.0, 0.5], "actuator_lag": 0.02})
    assert custom.preset == "custom" and custom.du_max == (4.0, 4.0, 1.0)  # no rate limit: 2 u_max
    assert custom.actuator_lag == (0.02, 0.02, 0.02)
    effects = parse_plant({"preset": "nano", "input_delay": 2})
    assert effects.preset == "nano" and effects.input_delay == 2  # effects keep the airframe's name
    # The paper preset as it is: the study without [plant], the same hash.
    base = {"controllers": {"p": {"type": "pid"}}}
    assert parse_study({**base, "plant": {"preset": "paper"}}).digest() == parse_study(base).digest()
    assert parse_study({**base, "plant": {"preset": "nano"}}).digest() != parse_study(base).digest()
    study = parse_study({**base, "plant": {"u_max": [2.0, 2.0, 0.5], "inertia": [0.02, 0.02, 0.035]}})
    line = describe_scenario(study.scenario)
    assert "custom airframe (J = 0.02, 0.02, 0.035 kg m^2)" in line and "|u| <= 2, 2, 0.5 N m" in line


@pytest.mark.quick
@pytest.mark.parametrize(
    ("plant", "needle"),
    [
        ({"preset": "huge"}, "plant.preset: must be one of paper, nano"),
        ({"inertia": [0.01, -1, 0.02]}, "plant.inertia: must be > 0 on every axis"),
        ({"inertia": [0.01, 0.01, 0.05]}, "plant.inertia: Jzz = 0.05 exceeds the sum of the other two"),
        ({"mass": 0}, "plant.mass: must be > 0"),
        ({"mass": "1 kg"}, "plant.mass: must be a number"),
        ({"omega_min": 1200.0}, "plant.omega_min: must satisfy omega_min < omega_max"),
        ({"omega_min": -1.0}, "plant.omega_min: must be >= 0 rad/s"),
        ({"frame": "h"}, "plant.frame: must be one of x, plus"),
        ({"u_max": [1, 1]}, "plant.u_max: must be a number or a list of 3 numbers"),
        ({"du_max": 0}, "plant.du_max: must be > 0 on every axis"),
        ({"actuator_lag": -0.01}, "plant.actuator_lag: must be >= 0 s"),
        ({"input_delay": 1.5}, "plant.input_delay: must be an integer"),
        ({"input_delay": 101}, "plant.input_delay: must be <= 100"),
        ({"sensor_bias": [0, 0, 0]}, "plant.sensor_bias: must be a number or a list of 6 numbers"),
        ({"k_thrust": math.inf}, "plant.k_thrust: must be finite"),
        ({"wings": 2}, "plant.wings: unknown key"),
        ("nano", "plant: must be a table"),
    ],
)
def test_every_plant_value_is_checked(plant, needle, tmp_path):
    with pytest.raises(StudyError, match=None) as e:
        parse_study({"controllers": {"p": {"type": "pid"}}, "plant": plant})
    assert needle in str(e.value)
    # The command line says the same, exit 2, nothing written.
    study = tmp_path / "s.toml"
    if isinstance(plant, dict):
        value = lambda v: "inf" if v == math.inf else json.dumps(v)  # noqa: E731 (TOML's inline values)
        table = "[plant]\n" + "".join(f"{k} = {value(v)}\n" for k, v in plant.items())
    else:
        table = f'plant = "{plant}"\n'
    study.write_text(f'name = "s"\n{table}[controllers.p]\ntype = "pid"\n')
    res = runner.invoke(app, ["sweep", str(study), "--out", str(tmp_path / "r"), "--no-report"])
    assert res.exit_code == 2 and needle in res.output and not (tmp_path / "r").exists()


@pytest.mark.quick
def test_a_float32_study_refuses_a_plant_value_it_cannot_hold():
    with pytest.raises(StudyError, match=r"plant.k_drag: 1e-50 is not representable in float32"):
        parse_study({"controllers": {"p": {"type": "pid"}}, "plant": {"preset": "nano", "k_drag": 1e-50}})


@pytest.mark.quick
def test_model_inertia_gives_a_deliberately_wrong_model():
    base = {"plant": {"preset": "nano"}, "scenario": {"dt": 0.004}}
    study = parse_study(
        {**base, "controllers": {"m": {"type": "do-afmpc", "model_inertia": [3e-5, 3e-5, 6e-5]}}}
    )
    ctrl = nominal_inputs(study, "m", np.arange(2)).controller
    assert np.allclose(ctrl.model_inertia, [3e-5, 3e-5, 6e-5], rtol=1e-6)
    with pytest.raises(StudyError, match="controllers.m.model_inertia: gives the controller a fixed model"):
        parse_study(
            {**base, "controllers": {"m": {"type": "pid", "model": "sampled", "model_inertia": [1e-5] * 3}}}
        )
    with pytest.raises(StudyError, match=r"controllers.m.model_inertia\[1\]: must be a number"):
        parse_study({**base, "controllers": {"m": {"type": "mpc", "model_inertia": [1e-5, "x", 1e-5]}}})


@pytest.mark.quick
def test_a_plant_far_from_a_controller_s_model_is_warned_of():
    """The issue's case: the nano airframe's absolute inertias sampled while the controllers keep
    Table 1's model (1,750x) — and within 2x, no warning."""
    study = parse_study(
        {
            "plant": {"preset": "nano"},
            "controllers": {
                "p": {"type": "pid", "model_inertia": [0.029, 0.029, 0.055]},
                "s": {"type": "mpc", "model": "sampled"},
            },
            "uncertain": {"inertia_x": {"dist": "uniform", "low": 0.8, "high": 1.2, "relative": True}},
        }
    )
    (message,) = model_mismatch(study)
    assert message.startswith(
        "controllers.p: the plant's inertia differs from the controller's model by more than 2x"
    )
    assert "roll 1.33e-05..1.99e-05 against the model's 0.029 kg m^2" in message
    ok = parse_study(
        {
            "plant": {"preset": "nano"},
            "controllers": {"p": {"type": "pid"}},
            "uncertain": {"inertia_x": {"dist": "uniform", "low": 0.6, "high": 1.9, "relative": True}},
        }
    )
    assert model_mismatch(ok) == []
    import pandas as pd

    res = pd.DataFrame({"controller": ["a", "a", "b"], "diverged": [True, True, False]})
    assert all_failed(res) == [
        "controllers.a: every one of its 2 loops diverged; its statistics describe no surviving loop "
        "(check its design against the [plant], docs/airframe.md)"
    ]


@pytest.mark.quick
def test_simulate_names_the_plant_and_takes_a_plant_file(tmp_path):
    res = runner.invoke(
        app, ["simulate", "--plant", "nano", "--dt", "0.004", "--steps", "20", "--controller", "pid"]
    )
    assert res.exit_code == 0, res.output
    assert "20 samples of 0.004 s" in res.output
    assert "plant: nano preset (J = 1.66e-05, 1.66e-05, 2.93e-05 kg m^2); |u| <= 0.009911" in res.output
    plant = tmp_path / "camera.toml"
    plant.write_text("[plant]\ninertia = [0.02, 0.02, 0.035]\nu_max = [2.0, 2.0, 0.5]\n")
    res = runner.invoke(
        app, ["simulate", "--plant", str(plant), "--steps", "5", "--controller", "mpc", "--json"]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert (
        out["plant"] == "custom"
        and out["u_max"] == [2.0, 2.0, 0.5]
        and out["airframe"]["inertia"] == [0.02, 0.02, 0.035]
    )
    for given, needle in [
        ("big", "--plant: must be one of paper, nano or a TOML file with a [plant] table; got 'big'"),
        (str(tmp_path / "none.toml"), "--plant: "),
    ]:
        res = runner.invoke(app, ["simulate", "--plant", given])
        assert res.exit_code == 2 and needle in res.output
    plant.write_text("[plant]\nmass = -1\n")
    res = runner.invoke(app, ["simulate", "--plant", str(plant)])
    assert (
        res.exit_code == 2
        and "plant.mass: must be > 0" in res.output
        and res.output.startswith("Error: --plant")
    )
    res = runner.invoke(app, ["simulate", "--dt", "0"])
    assert res.exit_code == 2 and "--dt: must be a finite number of seconds > 0" in res.output


@pytest.mark.slow
def test_the_nano_preset_flies_inertia_pm20_percent_with_every_mpc(tmp_path):
    """Done-when of issue 44: on the nano preset with inertia +-20% no built-in MPC-family controller
    fails on more than 1% of 256 samples (a 0.2 rad step at 250 Hz)."""
    from jaxquad import run_sweep

    uncertain = {
        f"inertia_{a}": {"dist": "uniform", "low": 0.8, "high": 1.2, "relative": True} for a in "xyz"
    }
    study = {
        "name": "nano-pm20",
        "plant": {"preset": "nano"},
        "sampler": {"method": "sobol", "samples": 256, "seed": 3},
        "scenario": {
            "reference": "step",
            "steps": 250,
            "dt": 0.004,
            "step": {"amplitude": 0.2, "start": 0.1},
        },
        "controllers": {c: {"type": c} for c in ("mpc", "afmpc", "do-afmpc")},
        "uncertain": uncertain,
    }
    results = run_sweep(parse_study(study), out=tmp_path / "r", progress=False).results
    failed = results.groupby("controller")["diverged"].sum()
    assert (failed <= 0.01 * 256).all(), failed
    assert (results.groupby("controller")["settling_time_s"].count() >= 0.99 * 256).all()


@pytest.mark.quick
def test_a_sweep_warns_of_a_mismatch_on_stderr(tmp_path):
    study = tmp_path / "s.toml"
    study.write_text(
        'name = "mm"\n[plant]\npreset = "nano"\n[scenario]\nsteps = 3\ndt = 0.004\n[sampler]\nsamples = 2\n'
        '[controllers.p]\ntype = "pid"\nmodel_inertia = [0.029, 0.029, 0.055]\n'
    )
    res = runner.invoke(
        app, ["sweep", str(study), "--out", str(tmp_path / "r"), "--no-report", "--no-progress"]
    )
    assert res.exit_code == 0, res.output
    assert "Warning: controllers.p: the plant's inertia differs from the controller's model" in res.stderr
    from jaxquad import load_run

    # The report says it too (a provenance row).
    with pytest.warns(StudyWarning, match="controllers.p"):
        from jaxquad.sweep import run_sweep

        run_sweep(study, out=tmp_path / "api", progress=False)
    from jaxquad.report.content import collect

    rows = dict((k, v) for k, v in reversed(collect(tmp_path / "api").provenance))
    assert rows["warning"].startswith("controllers.p: the plant's inertia differs")
    assert load_run(tmp_path / "r").study.scenario.airframe == PRESETS["nano"]


EFFECTS_STUDY = {
    "name": "effects",
    "precision": "float64",
    "plant": {"preset": "nano", "sensor_bias": [0.0, 0.0, 0.0, 0.0, 0.0, 0.001]},
    "sampler": {"method": "sobol", "samples": 24, "seed": 5},
    "scenario": {"reference": "step", "steps": 40, "dt": 0.004, "step": {"amplitude": 0.1, "start": 0.02}},
    "controllers": {"pid": {"type": "pid"}},
    "uncertain": {
        "actuator_lag_s": {"dist": "uniform", "low": 0.0, "high": 0.01},
        "input_delay_samples": {"dist": "choice", "values": [0, 1, 2]},
        "sensor_bias_roll": {"dist": "uniform", "low": -0.01, "high": 0.01},
    },
}


def test_a_sweep_samples_lag_delay_and_bias_in_one_program(tmp_path):
    """Three chunks of 8, each delay in them: one trace of the chunk program; each row is the single
    loop built here with its sample's lag, delay and bias (jaxquad.simulate.plant, no registry)."""
    from conftest import traced

    from jaxquad import run_sweep
    from jaxquad.simulate import plant

    study = parse_study(EFFECTS_STUDY)
    with traced() as counts:
        res = run_sweep(study, out=tmp_path / "r", chunk_size=8, lanes=8, progress=False).results
    assert counts["chunk_program"] == 1
    assert set(res["input_delay_samples"]) == {0.0, 1.0, 2.0}
    inputs = nominal_inputs(study, "pid", np.arange(1))
    one = jax.tree_util.tree_map(lambda v: v[0], inputs)
    for _, row in res.iloc[[0, 5, 13]].iterrows():
        true = plant(
            PRESETS["nano"].inertia,
            actuator_lag=row["actuator_lag_s"],
            input_delay=int(row["input_delay_samples"]),
            max_delay=2,
            dtype=np.float64,
        )
        bias = np.array([row["sensor_bias_roll"], 0, 0, 0, 0, 0.001])
        scenario = dataclasses.replace(one.scenario, sensor_bias=jax.numpy.asarray(bias), biased=True)
        m = jax.jit(simulate)(one.controller, scenario, true).metrics
        assert np.allclose(
            np.asarray(m.rmse_rad),
            row[["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
            rtol=1e-9,
        )


@pytest.mark.quick
@pytest.mark.parametrize(
    ("dist", "needle"),
    [
        ({"dist": "uniform", "low": 0, "high": 2}, "uncertain.input_delay_samples.dist: takes whole numbers"),
        (
            {"dist": "choice", "values": [0, 1.5]},
            "uncertain.input_delay_samples.values[1]: must be a whole number",
        ),
        (
            {"dist": "grid", "values": [0, 101]},
            "uncertain.input_delay_samples.values[1]: must be a whole number of samples in 0..100",
        ),
        ({"dist": "uniform", "low": -0.01, "high": 0.01}, "uncertain.actuator_lag_s.low: must be >= 0"),
    ],
)
def test_an_effect_sampled_out_of_its_range_is_refused(dist, needle):
    name = "input_delay_samples" if "input_delay" in needle else "actuator_lag_s"
    with pytest.raises(StudyError) as e:
        parse_study({"controllers": {"p": {"type": "pid"}}, "uncertain": {name: dist}})
    assert needle in str(e.value)


def test_the_paper_pid_with_its_limits_lifted_is_stable_where_the_loop_is_linear():
    """What docs/airframe.md says of the paper preset's PID: limits lifted, it holds hover against the
    disturbance and tracks the references scaled to 0.1 rad; the full 1 rad manoeuvre diverges (at
    step 11), the large-angle kinematics, not the discrete design."""
    import dataclasses as dc

    from jaxquad.params import InputLimits
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant

    with jax.enable_x64(True):
        lifted = InputLimits(u_max=jax.numpy.full(3, 1e6), du_max=jax.numpy.full(3, 1e6))
        ctrl = design("pid", PRESETS["paper"], dt=0.2, limits=lifted, dtype=np.float64)
        loop = jax.jit(simulate)
        tracking = paper_scenario("tracking", dtype=np.float64)
        small = dc.replace(
            tracking, reference=dc.replace(tracking.reference, amplitude=tracking.reference.amplitude * 0.1)
        )
        for scenario in (small, paper_scenario("hover-disturbance", dtype=np.float64)):
            m = loop(ctrl, scenario, plant(dtype=np.float64)).metrics
            assert not bool(m.diverged) and np.all(np.asarray(m.rmse_rad) < 0.1)
        m = loop(ctrl, tracking, plant(dtype=np.float64)).metrics
        assert bool(m.diverged) and int(m.diverged_step) == 11


def test_simulate_flies_the_plant_files_actuator_lag_delay_and_bias(tmp_path):
    """`jaxquad simulate --plant FILE` with an actuator lag, an input delay and a sensor bias flies the
    loop a study with that [plant] sweeps (the sweep's inputs, tested against numpy in test_effects.py),
    not the loop without them that its header would misname."""
    from jaxquad.study.parse import study_from_text
    from jaxquad.sweep.single import metrics_summary, run_single, single_loop

    effects = "actuator_lag = 0.05\ninput_delay = 1\nsensor_bias = [0.01, 0, -0.01, 0, 0.02, 0]\n"
    plant = tmp_path / "lagged.toml"
    plant.write_text('[plant]\npreset = "paper"\n' + effects)
    one = run_single(controller="pid", steps=20, plant=str(plant))
    plain = run_single(controller="pid", steps=20)
    study = study_from_text(
        'precision = "float64"\n[sampler]\nsamples = 1\n[scenario]\nreference = "tracking"\nsteps = 20\n'
        '[controllers.pid]\ntype = "pid"\n[plant]\npreset = "paper"\n' + effects,
        name="lagged",
    )
    inputs = jax.tree_util.tree_map(lambda v: v[0], nominal_inputs(study, "pid", np.arange(1)))
    swept = single_loop(inputs.controller, inputs.scenario, inputs.plant)
    rmse = np.asarray(metrics_summary(swept.metrics)["rmse_rad"])
    np.testing.assert_allclose(one.summary["rmse_rad"], rmse, rtol=1e-9)
    assert not np.allclose(plain.summary["rmse_rad"], rmse, rtol=1e-3)
