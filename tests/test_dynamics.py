"""Dynamics against independent references: solve_ivp, jacfwd, rigid-body Euler equations."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from jaxquad.dynamics import attitude_jacobian, attitude_rhs, rk4_step
from jaxquad.params import (
    mixer_matrix,
    motor_limits,
    nominal_params,
    paper_limits,
    saturate,
    torques_from_rotor_speeds,
)
from jaxquad.scenario import sine_disturbance

pytestmark = pytest.mark.quick

J = np.array([0.029, 0.029, 0.055])


def random_states(rng, n):
    # Pitch within +-0.7 rad keeps a 0.2 s trajectory clear of the Euler
    # singularity at 90 deg, where tan(theta) makes any integrator's error blow up.
    angles = rng.uniform(-1.0, 1.0, (n, 3)) * np.array([1.0, 0.7, 1.0])
    rates = rng.uniform(-2.0, 2.0, (n, 3))
    x = np.empty((n, 6))
    x[:, 0::2], x[:, 1::2] = angles, rates
    return x


def euler_rhs_reference(x, u, inertia):
    """Independent formulation: Euler-angle kinematics W(eta) and J w' = -w x Jw + u."""
    phi, theta = x[0], x[2]
    w = x[1::2]
    kin = np.array(
        [
            [1, np.sin(phi) * np.tan(theta), np.cos(phi) * np.tan(theta)],
            [0, np.cos(phi), -np.sin(phi)],
            [0, np.sin(phi) / np.cos(theta), np.cos(phi) / np.cos(theta)],
        ]
    )
    wdot = (u - np.cross(w, inertia * w)) / inertia
    out = np.empty(6)
    out[0::2], out[1::2] = kin @ w, wdot
    return out


def test_rhs_matches_rigid_body_euler_equations(rng):
    for x in random_states(rng, 50):
        u = rng.uniform(-1, 1, 3)
        np.testing.assert_allclose(
            attitude_rhs(jnp.asarray(x), jnp.asarray(u), jnp.asarray(J)),
            euler_rhs_reference(x, u, J),
            rtol=1e-12,
            atol=1e-12,
        )


def test_rk4_step_matches_solve_ivp(rng):
    dist = sine_disturbance(0.1, 0.0318, phase=0.3)
    step = jax.jit(
        lambda x, u, t0, n: rk4_step(x, u, jnp.asarray(J), t0, 0.2, dist, substeps=n), static_argnums=3
    )
    for x in random_states(rng, 20):
        u = rng.uniform(-0.5, 0.5, 3)
        t0 = rng.uniform(0, 30)
        ref = solve_ivp(
            lambda t, s: euler_rhs_reference(s, u + np.asarray(dist(t)), J),  # noqa: B023 (used at once)
            (t0, t0 + 0.2),
            x,
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        ).y[:, -1]
        # The plant's RK4 (h = 0.02 s) is fourth order: its error at rates up to
        # 2 rad/s and pitch up to 1 rad is ~1e-7..1e-5 and falls 16x per halving
        # of h, so at h = 0.005 s it must match DOP853 (rtol 1e-12) to ~1e-8.
        got10 = np.asarray(step(jnp.asarray(x), jnp.asarray(u), t0, 10))
        got40 = np.asarray(step(jnp.asarray(x), jnp.asarray(u), t0, 40))
        np.testing.assert_allclose(got10, ref, atol=2e-5)
        np.testing.assert_allclose(got40, ref, atol=1e-7)


def test_rk4_is_fourth_order(rng):
    x = jnp.asarray(random_states(rng, 1)[0])
    u = jnp.asarray([0.3, -0.2, 0.05])
    dist = sine_disturbance(0.0)
    ref = solve_ivp(
        lambda t, s: euler_rhs_reference(s, np.asarray(u), J),
        (0, 0.2),
        np.asarray(x),
        method="DOP853",
        rtol=1e-13,
        atol=1e-13,
    ).y[:, -1]
    errs = [
        np.max(np.abs(np.asarray(rk4_step(x, u, jnp.asarray(J), 0.0, 0.2, dist, substeps=n)) - ref))
        for n in (2, 4)
    ]
    assert 10 < errs[0] / errs[1] < 24  # 2^4 = 16 for a fourth-order method


def test_analytic_jacobian_matches_jacfwd(rng):
    for x in random_states(rng, 100):
        x = jnp.asarray(x)
        u = jnp.asarray(rng.uniform(-1, 1, 3))
        abar, bbar = attitude_jacobian(x, jnp.asarray(J))
        ad = jax.jacfwd(attitude_rhs, argnums=0)(x, u, jnp.asarray(J))
        bd = jax.jacfwd(attitude_rhs, argnums=1)(x, u, jnp.asarray(J))
        np.testing.assert_allclose(abar, ad, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(bbar, bd, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("frame", ["x", "plus"])
def test_motor_limits_equal_corner_enumeration(frame):
    p = nominal_params()
    lim = motor_limits(p, frame)
    lo, hi = float(p.omega_min), float(p.omega_max)
    corners = np.array(list(itertools.product([lo, hi], repeat=4)))
    torques = np.array([np.asarray(torques_from_rotor_speeds(p, jnp.asarray(c), frame)) for c in corners])
    np.testing.assert_allclose(lim.u_max, torques.max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(-lim.u_max, torques.min(axis=0), rtol=1e-12)


def test_motor_limits_reproduce_the_papers_numbers():
    p = nominal_params()
    # Note 7: X frame gives Section 6's 1.1835 / 0.1313, plus frame Section 2's 0.837.
    np.testing.assert_allclose(motor_limits(p, "x").u_max, [1.1835, 1.1835, 0.1313], atol=1e-4)
    np.testing.assert_allclose(motor_limits(p, "plus").u_max, [0.8369, 0.8369, 0.1313], atol=1e-4)
    np.testing.assert_allclose(paper_limits().u_max, [1.182, 1.182, 0.131])
    assert mixer_matrix(p, "x").shape == (3, 4)


def test_saturate_is_the_projection_onto_both_limits(rng):
    # The projection of u onto {v : |v| <= u_max, |v - u_prev| <= du_max}, min ||v - u||^2, solved as a
    # QP by DAQP (an independent active-set solver); with no previous input (NaN) the rate rows go.
    daqp = pytest.importorskip("daqp")
    lim = paper_limits()
    u_max, du_max = np.asarray(lim.u_max), np.asarray(lim.du_max)
    for trial in range(200):
        u_prev = rng.uniform(-1, 1, 3) * u_max if trial % 4 else np.full(3, np.nan)
        u = rng.normal(0, 2, 3)
        s = np.asarray(saturate(jnp.asarray(u), jnp.asarray(u_prev), lim))
        rows = [np.eye(3)] + ([np.eye(3)] if trial % 4 else [])
        upper = np.concatenate([u_max] + ([u_prev + du_max] if trial % 4 else []))
        lower = np.concatenate([-u_max] + ([u_prev - du_max] if trial % 4 else []))
        A = np.vstack(rows)
        v, _, exitflag, _ = daqp.solve(np.eye(3), -u, A, upper, lower, np.zeros(len(upper), dtype=np.int32))
        assert exitflag >= 1
        np.testing.assert_allclose(s, v, atol=1e-12)
        assert np.all(np.abs(s) <= u_max)
