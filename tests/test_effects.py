"""Actuator lag, input delay and sensor bias in the closed loop, against an independent numpy loop.

The reference loop (:func:`numpy_loop`) is written here from the equations, not from jaxquad: the
rigid-body form J w' = -w x Jw + u with the Euler-angle kinematics, the paper's tracking references
as functions of time, a sine disturbance, a PD law on the measured state, a queue of commands for
the delay and, for the lag, the actuator's torques as three more ODE states integrated by scipy's
solve_ivp. jaxquad runs the same PD law as a user-style controller (:class:`PD`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import traced
from jax import Array
from scipy.integrate import solve_ivp

from jaxquad._pytree import pytree_dataclass, replace
from jaxquad.controllers.base import no_qp_output
from jaxquad.params import PRESETS, paper_limits
from jaxquad.scenario import paper_scenario, sine_disturbance
from jaxquad.simulate import Plant, plant, simulate
from jaxquad.study.parameters import PLANT_AND_SCENARIO, LoopInputs
from jaxquad.study.spec import ScenarioSpec

pytestmark = pytest.mark.quick

J = np.array([0.029, 0.029, 0.055])
DT, STEPS, SUBSTEPS = 0.1, 40, 10
WN = 1.5  # rad/s: slow enough for a 0.3 s delay to leave the PD loop stable
KP, KD = J * WN**2, 2 * J * WN
DIST_AMPLITUDE, DIST_HZ = 0.02, 0.3
BIAS = np.array([0.03, -0.02, -0.04, 0.01, 0.05, -0.015])
TAU = np.array([0.08, 0.15, 0.0])  # s; yaw unlagged: the tau = 0 branch in the same loop
#: Tolerances (rad, N m) against the numpy loop: RK4's truncation error where scipy integrates the lag,
#: rounding where numpy runs the same RK4 (each justified where it is first used).
LAG_TOL, ROUNDING_TOL = 5e-8, 1e-12


@pytree_dataclass
class PD:
    """u = Kp (r - y) - Kd w on the measured angles y and rates w: a user's controller, stateless."""

    kp: Array
    kd: Array
    limits: object
    dt: Array

    @property
    def preview(self) -> int:
        return 0

    def validate(self) -> None:
        pass

    def init(self, x0):
        return jnp.zeros((), x0.dtype)

    def step(self, state, x, reference_preview):
        u = self.kp * (reference_preview[0] - x[jnp.array([0, 2, 4])]) - self.kd * x[jnp.array([1, 3, 5])]
        return state, no_qp_output(u, u)


def pd() -> PD:
    return PD(kp=jnp.asarray(KP), kd=jnp.asarray(KD), limits=paper_limits(np.float64), dt=jnp.asarray(DT))


def scenario(**changes):
    base = paper_scenario("tracking", steps=STEPS, dt=DT)
    return replace(base, disturbance=sine_disturbance(DIST_AMPLITUDE, DIST_HZ), **changes)


# -- the independent loop -------------------------------------------------------------------------


def reference(t):
    """The paper's tracking references (note 15) in seconds: cos(t - 0.1), sin(pi t / 4), cos(t - 0.1)."""
    return np.array([np.cos(t - 0.1), np.sin(0.25 * np.pi * t), np.cos(t - 0.1)])


def disturbance(t):
    return DIST_AMPLITUDE * np.sin(2 * np.pi * DIST_HZ * t) * np.ones(3)


def rhs(x, torque):
    """Rigid-body attitude dynamics: Euler-angle kinematics and J w' = -w x Jw + torque."""
    phi, theta, w = x[0], x[2], x[1::2]
    kin = np.array(
        [
            [1, np.sin(phi) * np.tan(theta), np.cos(phi) * np.tan(theta)],
            [0, np.cos(phi), -np.sin(phi)],
            [0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)],
        ]
    )
    out = np.empty(6)
    out[0::2], out[1::2] = kin @ w, (torque - np.cross(w, J * w)) / J
    return out


def rk4(x, u, t0, substeps=SUBSTEPS):
    h = DT / substeps
    for i in range(substeps):
        t = t0 + i * h
        k1 = rhs(x, u + disturbance(t))
        k2 = rhs(x + h / 2 * k1, u + disturbance(t + h / 2))
        k3 = rhs(x + h / 2 * k2, u + disturbance(t + h / 2))
        k4 = rhs(x + h * k3, u + disturbance(t + h))
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def lagged_sample(x, u_a, u_c, t0, tau):
    """One sample with the actuator as ODE states: u_a' = (u_c - u_a)/tau where tau > 0, u_a = u_c
    elsewhere; DOP853 at 1e-12, far below the RK4 error it is compared with."""
    on = tau > 0

    def f(t, s):
        applied = np.where(on, s[6:], u_c)
        lag_rate = np.where(on, (u_c - s[6:]) / np.where(on, tau, 1.0), 0.0)
        return np.concatenate([rhs(s[:6], applied + disturbance(t)), lag_rate])

    s = solve_ivp(f, (t0, t0 + DT), np.concatenate([x, u_a]), method="DOP853", rtol=1e-12, atol=1e-12)
    end = s.y[:, -1]
    return end[:6], np.where(on, end[6:], u_c)


def numpy_loop(*, delay=0, bias=None, tau=None):
    """States x(0..N) and commands u(0..N-1) of the PD loop: the command of sample k reaches the
    actuator at sample k + delay (zeros before), through the lag ``tau`` (None: no actuator model)."""
    x, u_a = np.zeros(6), np.zeros(3)
    queue = [np.zeros(3)] * delay
    xs, us = [x], []
    for k in range(STEPS):
        t = k * DT
        y = x if bias is None else x + bias
        u = KP * (reference(t) - y[[0, 2, 4]]) - KD * y[[1, 3, 5]]
        queue.append(u)
        due = queue.pop(0)
        if tau is None:
            x = rk4(x, due, t)
        else:
            x, u_a = lagged_sample(x, u_a, due, t, tau)
        xs.append(x)
        us.append(u)
    return np.array(xs), np.array(us)


run = jax.jit(simulate)


def states(result):
    return np.asarray(result.trajectory.x)


# -- (a) lag, (b) delay, (c) bias against the numpy loop ----------------------------------------


def test_actuator_lag_matches_the_lag_integrated_as_ode_states():
    xs, us = numpy_loop(tau=TAU)
    res = run(pd(), scenario(), plant(J, actuator_lag=TAU))
    err = np.max(np.abs(states(res) - xs))
    # RK4 at h = 0.01 s against a converged solution (DOP853 at 1e-12): the lag's transient is
    # integrated exactly (jaxquad.dynamics.rk4_step), so what is left is RK4's truncation error on x,
    # O(h^4): 1.3e-9 rad here, 1.7e-9 with all three effects; LAG_TOL = 5e-8. The lag itself moves
    # the states by 0.13 rad: a torque held over the sample or a lost carry would be off by far more.
    assert err < LAG_TOL, err
    assert np.max(np.abs(xs - numpy_loop()[0])) > 5e-2
    np.testing.assert_allclose(np.asarray(res.trajectory.control.u), us, rtol=0, atol=LAG_TOL)
    # The remaining error is the integrator's: twice the substeps, 16 times smaller (4th order).
    finer = states(run(pd(), scenario(), plant(J, actuator_lag=TAU, substeps=2 * SUBSTEPS)))
    assert np.max(np.abs(finer - xs)) < err / 8


def test_a_lag_faster_than_a_substep_is_as_accurate():
    # tau = 2 and 4 ms under 10 ms substeps: RK4 could not follow exp(-s/tau) itself (at each sample's
    # first stage u_a is still the previous torque, an error of about h/6 of its change, of the order
    # of the lag's own effect, 4.5e-3 rad here), but only the transient's integral E(s), bounded by
    # |du| tau, reaches the stages: an error of about 1e-6 rad; 2e-5.
    fast = np.array([0.002, 0.004, 0.0])
    xs, _ = numpy_loop(tau=fast)
    assert np.max(np.abs(xs - numpy_loop()[0])) > 2e-3
    res = run(pd(), scenario(), plant(J, actuator_lag=fast))
    assert np.max(np.abs(states(res) - xs)) < 2e-5


@pytest.mark.parametrize("delay", [2])
def test_input_delay_matches_a_queue_of_commands(delay):
    xs, us = numpy_loop(delay=delay)
    res = run(pd(), scenario(), plant(J, input_delay=delay))
    # The same RK4 (10 substeps) in numpy: only rounding differs (numpy's and XLA's sin, cos and tan
    # within an ulp or two), carried through 40 samples of the loop: about 1e-15, under ROUNDING_TOL =
    # 1e-12. A delay off by one sample differs by 0.2 rad or more.
    np.testing.assert_allclose(states(res), xs, rtol=0, atol=ROUNDING_TOL)
    np.testing.assert_allclose(np.asarray(res.trajectory.control.u), us, rtol=0, atol=ROUNDING_TOL)
    assert np.max(np.abs(xs - numpy_loop(delay=delay - 1)[0])) > 1e-1
    # Nothing applied before the first command arrives: the first samples see the disturbance alone.
    coast = [np.zeros(6)]
    for k in range(delay):
        coast.append(rk4(coast[-1], np.zeros(3), k * DT))
    np.testing.assert_allclose(states(res)[: delay + 1], coast, rtol=0, atol=ROUNDING_TOL)


def test_sensor_bias_matches_a_biased_measurement():
    xs, us = numpy_loop(bias=BIAS)
    res = run(pd(), scenario(sensor_bias=jnp.asarray(BIAS), biased=True), plant(J))
    # The same RK4 as for the delay: rounding only. Without the bias the states differ by 0.05 rad.
    np.testing.assert_allclose(states(res), xs, rtol=0, atol=ROUNDING_TOL)
    np.testing.assert_allclose(np.asarray(res.trajectory.control.u), us, rtol=0, atol=ROUNDING_TOL)
    assert np.max(np.abs(xs - numpy_loop()[0])) > 1e-2


def test_all_three_effects_together_match_the_numpy_loop():
    xs, _ = numpy_loop(delay=1, bias=BIAS, tau=TAU)
    res = run(
        pd(), scenario(sensor_bias=jnp.asarray(BIAS), biased=True), plant(J, actuator_lag=TAU, input_delay=1)
    )
    assert np.max(np.abs(states(res) - xs)) < LAG_TOL  # RK4's error, as for the lag alone


def test_bias_adds_to_the_noise_in_the_measurement(key):
    base = scenario(noise_std=jnp.full(6, 0.01), noise_key=key, noisy=True)
    x = jnp.linspace(-0.5, 0.5, 6)
    noise = jax.random.normal(jax.random.fold_in(key, 7), (6,), jnp.float64)
    biased = replace(base, sensor_bias=jnp.asarray(BIAS), biased=True)
    np.testing.assert_allclose(biased.measure(x, 7), x + 0.01 * noise + BIAS, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(base.measure(x, 7), x + 0.01 * noise)


def test_a_zero_lag_has_finite_gradients_and_a_positive_one_matches_finite_differences():
    # tau = 0 on yaw: the untaken branches of the lag divide by a safe 1, so no NaN reaches the
    # gradient through jnp.where (0 * inf would). Checked against central differences on roll's tau.
    short = scenario(steps=15)

    def cost(tau):
        p = replace(plant(J, actuator_lag=TAU), actuator_lag=tau)
        return jnp.sum(simulate(pd(), short, p).trajectory.x[:, [0, 2, 4]] ** 2)

    g = jax.jit(jax.grad(cost))(jnp.asarray(TAU))
    assert np.all(np.isfinite(g))
    eps, cost = 1e-6, jax.jit(cost)
    step = np.array([eps, 0.0, 0.0])
    fd = (cost(jnp.asarray(TAU + step)) - cost(jnp.asarray(TAU - step))) / (2 * eps)
    # Central differences: O(eps^2) truncation and ~1e-16 |cost| / eps rounding, ~1e-10 relative.
    np.testing.assert_allclose(g[0], fd, rtol=1e-8)


# -- (d) off is today's program, bit for bit ------------------------------------------------------


def test_effects_off_are_the_loop_without_them_bit_for_bit():
    # Plant as the factory built it before these fields existed, positionally (its leaves in float64).
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    old_plant = Plant(f64(J), f64(1.5), f64(np.pi), jnp.asarray(False), SUBSTEPS)
    new_plant = plant(J, actuator_lag=0.0, input_delay=0)
    assert (new_plant.lagged, new_plant.max_delay, new_plant.actuator_lag, new_plant.input_delay) == (
        False, 0, None, None,
    )  # fmt: skip
    scen = scenario()
    off = replace(scen, sensor_bias=None, biased=False)
    a = run(pd(), scen, old_plant)
    b = run(pd(), off, new_plant)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    # The same program, not only the same numbers: the traced jaxprs are equal.
    assert str(jax.make_jaxpr(simulate)(pd(), scen, old_plant)) == str(
        jax.make_jaxpr(simulate)(pd(), off, new_plant)
    )
    # Switched on at zero, each effect changes no value (the queue's d = 0, tau = 0, bias 0).
    on = run(
        pd(),
        replace(scen, sensor_bias=jnp.zeros(6), biased=True),
        plant(J, actuator_lag=0.0, lagged=True, input_delay=0, max_delay=2),
    )
    np.testing.assert_array_equal(states(on), states(a))


# -- (e) one program for a batch of delays --------------------------------------------------------


def test_a_batch_of_delays_traces_once_and_each_lane_is_its_single_loop():
    def run_batch(plants):
        return jax.vmap(simulate, in_axes=(None, None, 0))(pd(), scenario(), plants)

    run_batch = jax.jit(run_batch)

    def batch(delays):
        plants = [plant(J, input_delay=0, max_delay=3) for _ in delays]
        stacked = jax.tree.map(lambda *a: jnp.stack(a), *plants)
        return replace(stacked, input_delay=jnp.asarray(delays, jnp.int32))

    with traced() as counts:
        first = states(run_batch(batch([0, 1, 2, 3])))
        second = states(run_batch(batch([3, 2, 1, 5])))  # 5 > max_delay: clipped to 3
    assert counts["run_batch"] == 1
    for lane, d in enumerate([0, 1, 2, 3]):
        single = states(run(pd(), scenario(), plant(J, input_delay=d, max_delay=3)))
        # vmap and the single loop may fuse differently: rounding only, as against numpy.
        np.testing.assert_allclose(first[lane], single, rtol=0, atol=1e-13)
        np.testing.assert_allclose(first[lane], numpy_loop(delay=d)[0], rtol=0, atol=ROUNDING_TOL)
    np.testing.assert_array_equal(second[0], second[3])  # the clipped lane is the largest delay's
    np.testing.assert_array_equal(second[1], first[2])
    np.testing.assert_array_equal(second[2], first[1])


# -- (f) the registry entries -----------------------------------------------------------------------

N = 4


def batch_inputs(p: Plant | None = None) -> LoopInputs:
    """A batch of N nominal loops (no effect on), as the sweep's inputs are shaped."""
    stack = lambda tree: jax.tree.map(lambda v: jnp.stack([v] * N), tree)  # noqa: E731
    return LoopInputs(controller=stack(pd()), scenario=stack(scenario()), plant=stack(p or plant(J)))


def test_actuator_lag_entry_sets_all_three_axes_and_switches_the_lag_on():
    entry = PLANT_AND_SCENARIO["actuator_lag_s"]
    assert (entry.kind, entry.unit, entry.smooth, entry.integer) == ("plant", "s", True, False)
    assert entry.bounds.contains(0.0) and not entry.bounds.contains(-1e-3)
    v = np.array([0.0, 0.01, 0.05, 0.2])
    new = entry.apply(batch_inputs(), v, None)
    assert new.plant.lagged and new.plant.actuator_lag.shape == (N, 3)
    np.testing.assert_array_equal(new.plant.actuator_lag, np.repeat(v[:, None], 3, axis=1))
    assert new.plant.actuator_lag.dtype == new.plant.inertia.dtype
    # Traced (the worst-case search): the same leaf, and differentiable.
    traced_leaf = jax.jit(lambda v: entry.apply(batch_inputs(), v, None).plant.actuator_lag)(jnp.asarray(v))
    np.testing.assert_array_equal(traced_leaf, new.plant.actuator_lag)
    g = jax.grad(lambda v: jnp.sum(entry.apply(batch_inputs(), v, None).plant.actuator_lag))(jnp.asarray(v))
    np.testing.assert_array_equal(g, np.full(N, 3.0))
    # Each lane is the loop of the factory's plant with that lag.
    lanes = states(jax.jit(jax.vmap(simulate))(new.controller, new.scenario, new.plant))
    np.testing.assert_allclose(
        lanes[2], states(run(pd(), scenario(), plant(J, actuator_lag=0.05))), rtol=0, atol=1e-13
    )
    airframe = dataclasses.replace(PRESETS["paper"], actuator_lag=(0.02, 0.02, 0.02))
    assert entry.nominal(ScenarioSpec(plant=airframe), None, None) == 0.02
    uneven = dataclasses.replace(airframe, actuator_lag=(0.02, 0.02, 0.03))
    assert entry.nominal(ScenarioSpec(plant=uneven), None, None) is None
    assert entry.nominal(ScenarioSpec(), None, None) == 0.0


def test_input_delay_entry_rounds_to_whole_samples_and_refuses_more_than_max_delay():
    entry = PLANT_AND_SCENARIO["input_delay_samples"]
    assert (entry.kind, entry.unit, entry.smooth, entry.integer) == ("plant", "samples", False, True)
    assert entry.bounds.contains(0.0) and not entry.bounds.contains(-1.0)
    inputs = batch_inputs(plant(J, max_delay=3))
    new = entry.apply(inputs, np.array([0.0, 1.0, 2.0, 3.0]), None)
    assert new.plant.input_delay.dtype == jnp.int32
    np.testing.assert_array_equal(new.plant.input_delay, [0, 1, 2, 3])
    np.testing.assert_array_equal(entry.apply(inputs, np.array([0.4, 1.6, 2.5, 3.0]), None).plant.input_delay,
                                  [0, 2, 2, 3])  # fmt: skip
    traced_leaf = jax.jit(lambda v: entry.apply(inputs, v, None).plant.input_delay)(
        jnp.asarray([0.4, 1.6, 2.0, 3.0])
    )
    np.testing.assert_array_equal(traced_leaf, [0, 2, 2, 3])
    with pytest.raises(ValueError, match="max_delay"):
        entry.apply(inputs, np.array([0.0, 1.0, 2.0, 4.0]), None)
    with pytest.raises(ValueError, match="max_delay"):
        entry.apply(batch_inputs(), np.array([0.0, 1.0, 0.0, 0.0]), None)  # a plant without a queue
    lanes = states(jax.jit(jax.vmap(simulate))(new.controller, new.scenario, new.plant))
    np.testing.assert_allclose(lanes[2], numpy_loop(delay=2)[0], rtol=0, atol=ROUNDING_TOL)
    airframe = dataclasses.replace(PRESETS["paper"], input_delay=2)
    assert entry.nominal(ScenarioSpec(plant=airframe), None, None) == 2


@pytest.mark.parametrize(
    "name, column, unit",
    [("roll", 0, "rad"), ("p", 1, "rad/s"), ("pitch", 2, "rad"), ("q", 3, "rad/s"), ("yaw", 4, "rad"),
     ("r", 5, "rad/s")],
)  # fmt: skip
def test_sensor_bias_entries_set_their_column_only(name, column, unit):
    entry = PLANT_AND_SCENARIO[f"sensor_bias_{name}"]
    assert (entry.kind, entry.unit, entry.smooth, entry.integer) == ("plant", unit, True, False)
    assert not entry.bounds.bounded
    v = np.array([-0.02, 0.0, 0.01, 0.03])
    new = entry.apply(batch_inputs(), v, None)
    expected = np.zeros((N, 6))
    expected[:, column] = v
    assert new.scenario.biased
    np.testing.assert_array_equal(new.scenario.sensor_bias, expected)
    # Two entries together: each its own column.
    other = PLANT_AND_SCENARIO["sensor_bias_yaw" if name != "yaw" else "sensor_bias_roll"]
    both = other.apply(new, -v, None).scenario.sensor_bias
    np.testing.assert_array_equal(both[:, column], v)
    airframe = dataclasses.replace(PRESETS["paper"], sensor_bias=tuple(BIAS))
    assert entry.nominal(ScenarioSpec(plant=airframe), None, None) == BIAS[column]
