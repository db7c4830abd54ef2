"""The closed-loop metrics of a control engineer (jaxquad.metrics): chatter, saturation time, overshoot,
rise time and whether the reference settles, and how the summary table prints them.

References: a second-order step response, whose overshoot exp(-zeta pi / sqrt(1 - zeta^2)) is known
in closed form and whose 10% and 90% times scipy's root finder gives from the same formula; plain
Python loops over the samples for the definitions of the module docstring; numpy sums for the
inputs' chatter and time at the limit; jit against no jit.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy.optimize import brentq

from jaxquad._pytree import replace
from jaxquad.analysis.summary import NO_SETTLING, mean_over, summarise, table
from jaxquad.controllers import make_controller
from jaxquad.controllers.base import no_qp_output
from jaxquad.metrics import AT_LIMIT_RTOL, MIN_STEP, REFERENCE_TOL, SETTLE_WINDOW, compute_metrics
from jaxquad.params import InputLimits
from jaxquad.scenario import constant, paper_reference, paper_scenario, step_reference
from jaxquad.simulate import plant, simulate
from jaxquad.study.columns import PER_AXIS, SUMMARY_METRICS, axis_columns
from jaxquad.trajectory import Trajectory

#: Jitted once: op by op, the metrics of a trajectory take seconds (the jit-versus-eager test has both).
metrics_of = jax.jit(compute_metrics)
LIMITS = InputLimits(u_max=jnp.array([1.0, 1.0, 0.2]), du_max=jnp.array([0.5, 0.5, 0.5]))


def trajectory(t, y, r, u=None, valid=None) -> Trajectory:
    """A Trajectory with outputs ``y`` (N+1, 3), reference ``r`` (N+1, 3) and inputs ``u`` (N, 3)."""
    t, y, r = (np.asarray(v, np.float64) for v in (t, y, r))
    n = len(t) - 1
    x = np.zeros((n + 1, 6))
    x[:, [0, 2, 4]] = y
    u = jnp.zeros((n, 3)) if u is None else jnp.asarray(u, jnp.float64)
    valid = np.ones(n + 1, bool) if valid is None else np.asarray(valid)
    return Trajectory(
        t=jnp.asarray(t),
        x=jnp.asarray(x),
        reference=jnp.asarray(r),
        d=jnp.zeros((n, 3)),
        valid=jnp.asarray(valid),
        control=jax.vmap(no_qp_output)(u, u),
    )


def second_order(tau, zeta, wn):
    """The unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), 0 before the step (tau < 0)."""
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    y = 1 - np.exp(-zeta * wn * tau) / math.sqrt(1 - zeta**2) * np.sin(wd * tau + phi)
    return np.where(tau >= 0, y, 0.0)


def step_by_hand(t, y, r, valid):
    """Overshoot and rise time per axis by the module docstring's words, one sample at a time."""
    n = len(t) - 1
    tail = n - math.floor(n * SETTLE_WINDOW)
    overshoot, rise = [], []
    for i in range(3):
        ri, yi = r[:, i], y[:, i]
        delta = ri[-1] - ri[0]
        sign = -1.0 if delta < 0 else 1.0
        held = all(abs(ri[k] - ri[-1]) <= REFERENCE_TOL for k in range(tail, n + 1))
        between = all(
            (ri[k] - ri[0]) * sign >= -REFERENCE_TOL and (ri[k] - ri[-1]) * sign <= REFERENCE_TOL
            for k in range(n + 1)
        )
        if not (held and between and abs(delta) >= MIN_STEP):
            overshoot.append(np.nan)
            rise.append(np.nan)
            continue
        size = abs(delta)
        k0 = next(k for k in range(n + 1) if abs(ri[k] - ri[0]) > REFERENCE_TOL)
        s = (yi - ri[0]) * sign
        after = [k for k in range(k0, n + 1) if valid[k]]
        overshoot.append(max(0.0, max(s[k] for k in after) - size) / size if after else np.nan)

        def crossing(level, j, s=s):
            return t[j] + (t[j + 1] - t[j]) * (level - s[j]) / (s[j + 1] - s[j])

        k90 = next((k for k in after if s[k] >= 0.9 * size), None)
        j90 = None if k90 is None else next((j for j in range(k90 - 1, -1, -1) if s[j] < 0.9 * size), None)
        j10 = None if j90 is None else next((j for j in range(j90, -1, -1) if s[j] < 0.1 * size), None)
        rise.append(np.nan if j10 is None else crossing(0.9 * size, j90) - crossing(0.1 * size, j10))
    return np.array(overshoot), np.array(rise)


@pytest.mark.quick
def test_a_second_order_step_has_its_analytic_overshoot_and_rise_time():
    # Finely sampled: a step of +0.3 rad on roll and of -0.3 rad (0.1 to -0.2) on pitch at 1 s; yaw
    # holds 0.05 rad while its output wobbles (no step: NaN).
    dt, t0 = 1e-3, 1.0
    t = np.arange(8001) * dt
    cases = ((0.5, 4.0), (0.3, 3.0))
    r = np.stack([np.where(t >= t0, 0.3, 0.0), np.where(t >= t0, -0.2, 0.1), np.full_like(t, 0.05)], -1)
    y = np.stack(
        [
            0.3 * second_order(t - t0, *cases[0]),
            0.1 - 0.3 * second_order(t - t0, *cases[1]),
            0.05 + 0.01 * np.sin(3 * t),
        ],
        axis=-1,
    )
    m = metrics_of(trajectory(t, y, r), LIMITS)
    for i, (zeta, wn) in enumerate(cases):
        expected = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
        assert float(m.overshoot_fraction[i]) == pytest.approx(expected, abs=1e-5)
        peak = math.pi / (wn * math.sqrt(1 - zeta**2))  # the response rises monotonically up to it
        t10, t90 = (
            brentq(lambda s, *a: second_order(s, *a[:2]) - a[2], 0.0, peak, (zeta, wn, lv))
            for lv in (0.1, 0.9)
        )
        assert float(m.rise_time_s[i]) == pytest.approx(t90 - t10, abs=1e-5)
    assert np.isnan(m.overshoot_fraction[2]) and np.isnan(m.rise_time_s[2])
    assert bool(m.reference_settles)


@pytest.mark.quick
def test_step_metrics_follow_their_definition_sample_by_sample():
    # Coarse samples, a response that starts before the step (a controller's preview), overshoots,
    # rings through the 90% level and back, and a run that diverges after its peak.
    rng = np.random.default_rng(4)
    dt, n = 0.2, 60
    t = np.arange(n + 1) * dt
    k0 = 10
    step = np.where(np.arange(n + 1) >= k0, 1.0, 0.0)
    r = np.stack([0.4 * step, -0.25 * step + 0.05, np.zeros(n + 1)], -1)
    shape = second_order(t - t[k0 - 2], 0.25, 3.0)  # starts two samples early
    y = np.stack([0.4 * shape, 0.05 - 0.25 * shape, 0.0 * shape], -1) + 0.003 * rng.standard_normal(
        (n + 1, 3)
    )
    for valid in (np.ones(n + 1, bool), np.arange(n + 1) < 30, np.arange(n + 1) < k0):
        m = metrics_of(trajectory(t, y, r, valid=valid), LIMITS)
        overshoot, rise = step_by_hand(t, y, r, valid)
        np.testing.assert_allclose(m.overshoot_fraction, overshoot, rtol=1e-12)
        np.testing.assert_allclose(m.rise_time_s, rise, rtol=1e-12)
        assert np.isfinite(overshoot[:2]).all() == valid[k0]  # a run that diverged before the step: NaN
    # A response that never reaches 90% has no rise time, but an overshoot of 0.
    slow = trajectory(t, 0.5 * r, r)
    m = metrics_of(slow, LIMITS)
    np.testing.assert_array_equal(m.overshoot_fraction[:2], [0.0, 0.0])
    assert np.isnan(m.rise_time_s).all()


@pytest.mark.quick
@pytest.mark.parametrize(
    "name,reference,settles",
    [
        ("tracking sinusoids", paper_reference(jnp.float64), False),
        ("hover", constant(0.0, jnp.float64), True),
        ("doublet, back where it began", step_reference(0.2, 1.0, duration=2.0, dtype=jnp.float64), True),
        ("step at t = 0: r(0) is already its value", step_reference(0.2, 0.0, dtype=jnp.float64), True),
        ("step too late to hold over the end", step_reference(0.2, 25.0, dtype=jnp.float64), False),
    ],
)
def test_a_reference_without_a_step_has_no_overshoot_or_rise_time(name, reference, settles):
    t = np.arange(151) * 0.2
    r = np.asarray(reference(jnp.asarray(t)))
    m = metrics_of(trajectory(t, np.zeros_like(r), r), LIMITS)
    assert np.isnan(m.overshoot_fraction).all() and np.isnan(m.rise_time_s).all(), name
    assert bool(m.reference_settles) is settles, name


@pytest.mark.quick
def test_chatter_and_saturation_time_are_the_sums_of_their_definitions():
    dt, n = 0.5, 10
    t = np.arange(n + 1) * dt
    u = np.zeros((n, 3))
    u[:, 0] = [0, 1, -1, 1, 1, 1, 0.5, 0, 0, 0]  # at the limit 1 on samples 1..5
    u[:, 1] = np.linspace(-0.3, 0.6, n)
    u[:, 2] = 0.2 * np.cos(np.arange(n))  # |u| = u_max at samples 0 only
    zeros = np.zeros((n + 1, 3))
    m = metrics_of(trajectory(t, zeros, zeros, u), LIMITS)
    np.testing.assert_allclose(m.chatter_nmps[0], 6.0 / (n * dt), rtol=1e-15)  # 1 + 2 + 2 + 0.5 + 0.5
    np.testing.assert_allclose(m.saturation_time_s, [5 * dt, 0.0, dt], rtol=1e-15)
    for valid in (np.ones(n + 1, bool), np.arange(n + 1) < 7):
        m = metrics_of(trajectory(t, zeros, zeros, u, valid=valid), LIMITS)
        used = valid[1:]  # u(k) counts where x(k + 1) is valid
        moves = np.abs(np.diff(u, axis=0, prepend=u[:1]))  # u(-1) = u(0)
        np.testing.assert_allclose(m.chatter_nmps, moves[used].sum(0) / (used.sum() * dt), rtol=1e-14)
        at = np.abs(u) >= np.asarray(LIMITS.u_max) * (1 - AT_LIMIT_RTOL)
        np.testing.assert_allclose(m.saturation_time_s, at[used].sum(0) * dt, rtol=1e-15)


@pytest.mark.quick
def test_the_metrics_are_the_same_with_and_without_jit():
    t = np.arange(41) * 0.2
    r = np.asarray(step_reference([0.3, -0.2, 0.0], 1.0, dtype=jnp.float64)(jnp.asarray(t)))
    y = r * second_order(t[:, None] - 1.2, 0.4, 4.0)
    u = np.random.default_rng(1).uniform(-1.2, 1.2, (40, 3))
    traj = trajectory(t, y, r, u, valid=np.arange(41) < 35)
    jitted = metrics_of(traj, LIMITS)
    with jax.disable_jit():
        eager = compute_metrics(traj, LIMITS)
    for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(eager), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.quick
def test_a_closed_loop_step_response_has_the_metrics_of_its_trajectory():
    scen = replace(
        paper_scenario("hover-disturbance", steps=40, disturbance_amplitude=0.0, dtype=jnp.float64),
        reference=step_reference([0.3, -0.2, 0.0], 1.0, dtype=jnp.float64),
    )
    ctrl = make_controller("pid")
    run = jax.jit(simulate)(ctrl, scen, plant([0.029, 0.029, 0.055]))
    traj, m = run.trajectory, run.metrics
    y = np.asarray(traj.x)[:, [0, 2, 4]]
    overshoot, rise = step_by_hand(np.asarray(traj.t), y, np.asarray(traj.reference), np.asarray(traj.valid))
    np.testing.assert_allclose(m.overshoot_fraction, overshoot, rtol=1e-12)
    np.testing.assert_allclose(m.rise_time_s, rise, rtol=1e-12)
    assert np.isfinite(overshoot[:2]).all() and np.isnan(overshoot[2])
    assert bool(m.reference_settles) and np.isfinite(m.settling_time_s)
    u = np.asarray(traj.control.u)
    np.testing.assert_allclose(m.chatter_nmps, np.abs(np.diff(u, axis=0)).sum(0) / (40 * 0.2), rtol=1e-12)


@pytest.mark.quick
def test_every_new_metric_has_its_columns_and_summary_rows():
    for field, unit in (
        ("chatter_nmps", "nmps"),
        ("saturation_time_s", "s"),
        ("overshoot_fraction", "fraction"),
        ("rise_time_s", "s"),
    ):
        assert field in PER_AXIS
        assert all(c.endswith(f"_{unit}") and c in SUMMARY_METRICS for c in axis_columns(field))
    assert "reference_settles" in SUMMARY_METRICS


def results_frame(*, settles: bool, diverged: int, n: int = 8) -> pd.DataFrame:
    """A results frame of two controllers, ``diverged`` samples of the first diverged."""
    rng = np.random.default_rng(0)
    rows = []
    for c in ("pid", "mpc"):
        for k in range(n):
            bad = c == "pid" and k < diverged
            row = {"controller": c, "sample": k, "diverged": bad, "reference_settles": settles}
            row.update({col: rng.uniform(0.01, 0.1) for col in SUMMARY_METRICS if col != "reference_settles"})
            row["settling_time_s"] = rng.uniform(1, 3) if settles and k % 2 else np.nan
            row["cert_spectral_radius"] = row["cert_observer_contraction"] = np.nan
            rows.append(row)
    return pd.DataFrame(rows)


@pytest.mark.quick
def test_the_table_of_a_tracking_run_has_no_settling_time_and_counts_the_failures_beside_the_means():
    lines = table(summarise(results_frame(settles=False, diverged=2))).splitlines()
    pid, mpc = lines[2], lines[3]
    assert pid.startswith("pid") and "6 of 8 (2 diverged)" in pid and "8 of 8 (0 diverged)" in mpc
    assert pid.endswith(NO_SETTLING) and mpc.endswith(NO_SETTLING)
    assert NO_SETTLING == "n/a (reference does not settle)"
    assert "0%" not in pid and "not settled" not in "\n".join(lines) and len(lines) == 4
    # A reference that settles: the share that does (every other sample here) and their median.
    lines = table(summarise(results_frame(settles=True, diverged=0))).splitlines()
    assert lines[2].split()[-2] == "50%" and float(lines[2].split()[-1]) > 1


@pytest.mark.quick
def test_mean_over_names_the_survivors_and_the_rest():
    assert mean_over(250, 256, 6) == "250 of 256 (6 diverged)"
    assert mean_over(248, 256, 6) == "248 of 256 (6 diverged, 2 non-finite)"
    assert NO_SETTLING == "n/a (reference does not settle)"
