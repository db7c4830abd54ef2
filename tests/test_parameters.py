"""The parameter registry: each entry's ``apply`` puts its values on the right leaves (checked against
the leaves the core's own factories build), is differentiable, and is what the design, the sweep, the
worst-case search and the report use."""

from operator import attrgetter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.controllers import do_afmpc, pid
from jaxquad.search.worstcase import SEARCHABLE
from jaxquad.study import CONTROLLER_OPTIONS, PLANT_AND_SCENARIO, draw_design, parse_study
from jaxquad.study.parameters import apply_values, controller_varies, unit_of
from jaxquad.sweep import nominal_inputs, precision

pytestmark = pytest.mark.quick

V = np.array([0.031, 0.027])
STUDY = {
    "precision": "float64",
    "sampler": {"samples": 2},
    "scenario": {"reference": "hover", "steps": 10, "disturbance": {"amplitude": 0.1, "frequency_hz": 0.05}},
    "controllers": {
        "d": {"type": "do-afmpc"},
        "p": {"type": "pid"},
        "ps": {"type": "pid", "model": "sampled"},
        "ds": {"type": "do-afmpc", "model": "sampled"},
    },
}


def applied(values: dict, controller: str = "d"):
    study = parse_study(STUDY)
    with precision("float64"):
        base = nominal_inputs(study, controller, np.arange(2))
        return base, apply_values(base, values, controller=controller, study=study)


SIGNALS = ("reference_scale", "reference_shift_s", "disturbance_scale", "disturbance_shift_s")
#: The actuator and sensor effects add leaves the nominal loop does not have: tests/test_effects.py.
EFFECTS = tuple(n for n in PLANT_AND_SCENARIO if n.startswith(("actuator_lag", "input_delay", "sensor_bias")))


@pytest.mark.parametrize("name", [n for n in PLANT_AND_SCENARIO if n not in SIGNALS + EFFECTS])
def test_plant_and_scenario_entries_set_their_leaf_and_nothing_else(name):
    base, new = applied({name: V})
    where = {
        "inertia_x": ("plant.inertia", [0]),
        "inertia_y": ("plant.inertia", [1]),
        "inertia_z": ("plant.inertia", [2]),
        "disturbance_amplitude": ("scenario.disturbance.amplitude", [0, 1, 2]),
        "disturbance_frequency_hz": ("scenario.disturbance.omega", [0, 1, 2]),
        "disturbance_phase": ("scenario.disturbance.phase", [0, 1, 2]),
        "x0_roll": ("scenario.x0", [0]),
        "x0_pitch": ("scenario.x0", [2]),
        "x0_yaw": ("scenario.x0", [4]),
        "noise_angle_std": ("scenario.noise_std", [0, 2, 4]),
        "noise_rate_std": ("scenario.noise_std", [1, 3, 5]),
    }[name]
    scale = 2 * np.pi if name == "disturbance_frequency_hz" else 1.0  # omega = 2 pi f
    leaf = lambda inputs: np.asarray(attrgetter(where[0])(inputs))  # noqa: E731
    expected = leaf(base).copy()
    expected[:, where[1]] = (V * scale)[:, None]
    np.testing.assert_array_equal(leaf(new), expected)
    changed = [a is not b for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(new), strict=True)]
    assert sum(changed) == 1  # no other leaf touched


@pytest.mark.parametrize("name", SIGNALS)
def test_signal_entries_set_their_leaf_of_a_user_signal_and_nothing_else(name, tmp_path):
    (tmp_path / "s.csv").write_text("t,roll,pitch,yaw\n-5,0,0,0\n10,0.1,0.2,0.3\n")
    data = {
        **STUDY,
        "scenario": {"reference": {"csv": "s.csv"}, "steps": 10, "disturbance": {"csv": "s.csv"}},
    }
    study = parse_study(data, base=tmp_path)
    with precision("float64"):
        base = nominal_inputs(study, "d", np.arange(2))
        new = apply_values(base, {name: V}, controller="d", study=study)
    which, field = name.split("_", 1)[0], "scale" if name.endswith("scale") else "shift"
    np.testing.assert_array_equal(np.asarray(getattr(getattr(new.scenario, which), field)), V)
    changed = [a is not b for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(new), strict=True)]
    assert sum(changed) == 1


def test_pid_options_re_place_the_poles_as_the_factory_does():
    wn, zeta, kd_scale = np.array([2.0, 4.5]), np.array([0.7, 1.3]), np.array([0.5, 2.0])
    _, new = applied({"p.wn": wn, "p.zeta": zeta, "p.kd_scale": kd_scale}, "p")
    # The gains are the nominal ones times the pole placement's factor for the new wn and zeta: equal to
    # the factory's placement at them up to the rounding of those factors (a few ulps).
    for i in range(2):
        ref = pid(wn=float(wn[i]), zeta=float(zeta[i]), dtype=jnp.float64)
        np.testing.assert_allclose(new.controller.kp[i], ref.kp, rtol=1e-14)
        np.testing.assert_allclose(new.controller.ki[i], ref.ki, rtol=1e-14)
        np.testing.assert_allclose(new.controller.kd[i], ref.kd * kd_scale[i], rtol=1e-14)
    # model = "sampled": the poles placed for each sample's true inertia.
    _, new = applied({"inertia_x": V, "ps.wn": wn}, "ps")
    for i in range(2):
        ref = pid(inertia=(V[i], 0.029, 0.055), wn=float(wn[i]), dtype=jnp.float64)
        np.testing.assert_allclose(new.controller.kp[i], ref.kp, rtol=1e-14)
        np.testing.assert_allclose(new.controller.kd[i], ref.kd, rtol=1e-14)


def test_mpc_options_set_the_leaves_the_factory_would():
    values = {
        "d.sigma_deg": np.array([15.0, 30.0]),
        "d.observer_lambda": np.array([0.2, 0.8]),
        "d.threshold": np.array([0.0, 0.05]),
        "d.w_scale": np.array([0.5, 2.0]),
        "d.q_scale": np.array([0.0, 3.0]),
    }
    _, new = applied(values)
    for i in range(2):
        s, q = values["d.w_scale"][i], values["d.q_scale"][i]
        ref = do_afmpc(
            sigma_deg=values["d.sigma_deg"][i],
            observer_lambda=(values["d.observer_lambda"][i],) * 3,
            threshold=values["d.threshold"][i],
            w=(0.075 * s, 0.075 * s, 0.045 * s),
            q=(q, q, q),
            dtype=jnp.float64,
        )
        for field in ("sigma_deg", "observer_lambda", "threshold", "w", "q"):
            np.testing.assert_allclose(getattr(new.controller, field)[i], getattr(ref, field), rtol=1e-15)
    _, new = applied({"inertia_z": V}, "ds")
    np.testing.assert_array_equal(new.controller.model_inertia, new.plant.inertia)


def test_apply_is_differentiable():
    study = parse_study(STUDY)
    with precision("float64"):
        base = nominal_inputs(study, "d", np.arange(2))

        def f(v):
            new = apply_values(
                base, {"disturbance_frequency_hz": v, "inertia_y": 2 * v}, controller="d", study=study
            )
            return jnp.sum(new.scenario.disturbance.omega) + jnp.sum(new.plant.inertia)

        np.testing.assert_allclose(jax.grad(f)(jnp.asarray(V)), 3 * 2 * np.pi + 2, rtol=1e-14)


def test_a_relative_option_is_the_same_design_in_float32_and_float64():
    # The nominal is the study's number (0.01), not its float32 rounding, in any process precision.
    study = parse_study({**STUDY, "uncertain": {"d.threshold": {"dist": "uniform", "low": 0.5, "high": 1.5,
                                                                 "relative": True}}})  # fmt: skip
    with jax.enable_x64(False):
        single = draw_design(study)["d.threshold"]
    with jax.enable_x64(True):
        double = draw_design(study)["d.threshold"]
    np.testing.assert_array_equal(single, double)
    u = draw_design(study.with_overrides(samples=2))["d.threshold"] / 0.01  # factors in [0.5, 1.5]
    assert np.all((u >= 0.5) & (u <= 1.5))


def test_one_registry_serves_design_search_and_report():
    study = parse_study(
        {
            **STUDY,
            "uncertain": {"d.sigma_deg": {"dist": "uniform", "low": 0.5, "high": 1.5, "relative": True}},
        }
    )
    d = draw_design(study)["d.sigma_deg"]  # relative: factors on the controller's own 22.5 deg
    assert d.min() >= 0.5 * 22.5 and d.max() <= 1.5 * 22.5 and np.ptp(d) > 0
    assert set(SEARCHABLE) == {k for k, p in PLANT_AND_SCENARIO.items() if p.smooth}
    controllers = {c.name: c for c in study.controllers}
    assert unit_of("inertia_x", controllers) == "kg m^2" and unit_of("d.sigma_deg", controllers) == "deg"
    assert unit_of("p.wn", controllers) == "rad/s"
    names = [*PLANT_AND_SCENARIO, *CONTROLLER_OPTIONS["mpc"], *CONTROLLER_OPTIONS["pid"]]
    page = (Path(__file__).parent.parent / "docs" / "sweeps.md").read_text()  # the study file format
    assert [n for n in names if f"`{n}`" not in page] == []  # every parameter documented


@pytest.mark.parametrize(
    "uncertain",
    [
        {"inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}},
        {"d.sigma_deg": {"dist": "uniform", "low": 10.0, "high": 20.0}},
        {
            "p.wn": {"dist": "uniform", "low": 2.0, "high": 4.0},
            "x0_roll": {"dist": "normal", "mean": 0.0, "std": 0.05},
        },
    ],
    ids=["plant", "mpc-option", "pid-option"],
)
def test_controller_varies_matches_what_apply_values_does_to_its_leaves(uncertain):
    # The chunk works out a shared controller's certificate once per block: wrong here, every
    # sample would get the first sample's certificate. So this is checked against what apply_values
    # actually does to each controller's leaves. A model = "sampled" controller counts as varying
    # even when no plant parameter is sampled (its PID gains are recomputed: equal up to rounding).
    study = parse_study({**STUDY, "sampler": {"samples": 4}, "uncertain": uncertain})
    design = draw_design(study)
    for controller in STUDY["controllers"]:
        with precision("float64"):
            base = nominal_inputs(study, controller, np.arange(4))
            new = apply_values(base, design, controller=controller, study=study)
        pairs = zip(jax.tree.leaves(base.controller), jax.tree.leaves(new.controller), strict=True)
        changed = any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in pairs)
        if changed:
            assert controller_varies(study, controller), controller
        if STUDY["controllers"][controller].get("model") != "sampled":  # exact: the fast path is used
            assert controller_varies(study, controller) == changed, controller


HOST_STUDY = {
    "sampler": {"samples": 13},
    "scenario": {"reference": "tracking", "steps": 10, "disturbance": {"amplitude": 0.05}},
    "controllers": {
        "d": {"type": "do-afmpc"},
        "ds": {"type": "do-afmpc", "model": "sampled"},
        "p": {"type": "pid", "zeta": 0.8},
        "ps": {"type": "pid", "model": "sampled"},
    },
    "uncertain": {
        "inertia_x": {"dist": "uniform", "low": 0.8, "high": 1.2, "relative": True},
        "disturbance_frequency_hz": {"dist": "uniform", "low": 0.01, "high": 0.5},
        "x0_pitch": {"dist": "uniform", "low": -0.3, "high": 0.3},
        "d.sigma_deg": {"dist": "uniform", "low": 10.0, "high": 30.0},
        "d.q_scale": {"dist": "uniform", "low": 0.5, "high": 2.0},
        "p.wn": {"dist": "uniform", "low": 2.0, "high": 6.0},
        "p.kd_scale": {"dist": "uniform", "low": 0.5, "high": 2.0},
    },
}


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_under_host_arrays_loop_inputs_are_numpy_with_the_device_arrays_types_and_values(dtype):
    # A sweep's chunk builds its inputs as numpy arrays (jaxquad._arrays.host_arrays): every leaf
    # has the type jit sees of the device array built without it (shape, dtype, weak type: the same
    # program) and its value, bit for bit; most leaves are numpy, not copied to a device.
    from jaxquad._arrays import device_array, host_arrays
    from jaxquad.sweep import loop_inputs

    study = parse_study({**HOST_STUDY, "precision": dtype})
    design, samples = draw_design(study), np.arange(13)
    with precision(dtype):
        for c in ("d", "ds", "p", "ps"):
            device = loop_inputs(study, c, design, samples)
            with host_arrays():
                host = loop_inputs(study, c, design, samples)
            assert jax.tree.structure(host) == jax.tree.structure(device)
            paths, leaves = zip(*jax.tree_util.tree_leaves_with_path(device), strict=True)
            pairs = list(zip(paths, leaves, jax.tree.leaves(host), strict=True))
            for path, a, b in pairs:
                assert jax.typeof(b) == jax.typeof(a), (c, path)
                np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=f"{c} {path}")
            on_host = sum(isinstance(b, np.ndarray) for _, _, b in pairs)
            assert on_host > len(pairs) // 2, (c, on_host, len(pairs))
    assert isinstance(device_array(np.ones(2), np.float32), jax.Array)  # off again after the block


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_loop_inputs_are_built_on_the_host_bit_for_bit_as_jax_numpy_would(dtype, monkeypatch):
    # jaxquad._arrays: concrete values are formed with numpy, so that a chunk's inputs compile
    # nothing. 13 samples: a shape no other test builds, so jax.numpy would have to compile here.
    import jaxquad._arrays
    import jaxquad.study.parameters
    from jaxquad.sweep import loop_inputs

    study = parse_study({**HOST_STUDY, "precision": dtype})
    design, samples = draw_design(study), np.arange(13)
    compiles = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    def build(controllers=("d", "ds", "p", "ps")):
        with precision(dtype):
            return {c: loop_inputs(study, c, design, samples) for c in controllers}

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        host = build(("d", "ds", "p"))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []
    # (A PID whose model follows the plant divides in jax.numpy: XLA's float32 division is not numpy's.)
    host |= build(("ps",))
    # The same inputs through jax.numpy, as under a trace:
    monkeypatch.setattr(jaxquad._arrays, "concrete", lambda *values: False)
    monkeypatch.setattr(jaxquad.study.parameters, "concrete", lambda *values: False)
    for c, inputs in build().items():
        for path, a, b in zip(
            *zip(*jax.tree_util.tree_leaves_with_path(host[c]), strict=True),
            jax.tree.leaves(inputs),
            strict=True,
        ):
            assert isinstance(a, jax.Array) and a.dtype == b.dtype, (c, path)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"{c} {path}")
