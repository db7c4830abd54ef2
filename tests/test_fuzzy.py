"""T-S model: memberships, local models against jacfwd linearisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.dynamics import attitude_rhs
from jaxquad.fuzzy import (
    PAPER_OPERATING_POINTS_DEG,
    blend,
    fuzzy_model,
    linearise,
    memberships,
    model_at,
)

pytestmark = pytest.mark.quick

J = jnp.asarray([0.029, 0.029, 0.055])
DT = 0.2


def test_memberships_sum_to_one_and_match_gaussians(rng):
    model = fuzzy_model(J, DT)
    centers = np.deg2rad(PAPER_OPERATING_POINTS_DEG)
    sigma = np.deg2rad(22.5)
    for z in rng.uniform(-1.5, 1.5, (200, 2)):
        mu = np.asarray(memberships(model, z[0], z[1]))
        w = np.exp(-np.sum((z - centers) ** 2, axis=1) / (2 * sigma**2))
        assert abs(mu.sum() - 1) < 1e-12 and np.all(mu >= 0)
        np.testing.assert_allclose(mu, w / w.sum(), rtol=1e-10)


def test_memberships_finite_far_outside_the_grid():
    model = fuzzy_model(J, DT)
    mu = memberships(model, jnp.asarray(30.0), jnp.asarray(-30.0))
    assert np.all(np.isfinite(mu)) and abs(float(mu.sum()) - 1) < 1e-12


def test_local_models_equal_linearisation_at_operating_points():
    model = fuzzy_model(J, DT)
    for i, (roll, pitch) in enumerate(np.deg2rad(PAPER_OPERATING_POINTS_DEG)):
        x_i = jnp.asarray([roll, 0, pitch, 0, 0, 0.0])
        u0 = jnp.zeros(3)
        a = jax.jacfwd(attitude_rhs, argnums=0)(x_i, u0, J)
        b = jax.jacfwd(attitude_rhs, argnums=1)(x_i, u0, J)
        np.testing.assert_allclose(model.local.A[i], np.eye(6) + a * DT, atol=1e-12)
        np.testing.assert_allclose(model.local.B[i], b * DT, atol=1e-12)
        np.testing.assert_allclose(model.local.R[i], 0.0, atol=1e-12)  # note 4: f(x_i,0)=0, Abar x_i=0


def test_affine_term_general_formula(rng):
    # Away from an equilibrium R = (f(x0,0) - Abar x0) dt is non-zero; check it
    # makes the model exact to first order: f(x0 + dx) dt ~ (A-I)(x0+dx) + R.
    x0 = jnp.asarray([0.3, 0.5, -0.2, -0.4, 0.1, 0.7])
    lin = linearise(x0, J, DT)
    assert float(jnp.max(jnp.abs(lin.R))) > 1e-3
    for dx in rng.normal(0, 1e-4, (10, 6)):
        x = x0 + dx
        pred = (lin.A - jnp.eye(6)) @ x + lin.R
        np.testing.assert_allclose(pred, attitude_rhs(x, jnp.zeros(3), J) * DT, atol=1e-7)


def test_blend_is_the_membership_weighted_sum_of_the_rules():
    model = fuzzy_model(J, DT)
    # Any weights: the blend is the weighted sum of the local matrices (computed here by hand).
    mu = np.random.default_rng(0).dirichlet(np.ones(9))
    lin = blend(model, jnp.asarray(mu))
    for name in ("A", "B", "R"):
        local = np.asarray(getattr(model.local, name))
        np.testing.assert_allclose(getattr(lin, name), np.tensordot(mu, local, 1), rtol=1e-12, atol=1e-15)
    # At hover the Gaussian neighbours 45 deg away carry exp(-2) relative weight.
    mid = model_at(model, jnp.zeros(6))
    w = np.exp(-np.sum(np.deg2rad(PAPER_OPERATING_POINTS_DEG) ** 2, 1) / (2 * np.deg2rad(22.5) ** 2))
    np.testing.assert_allclose(mid.A, np.tensordot(w / w.sum(), np.asarray(model.local.A), 1), atol=1e-12)


def test_local_models_follow_the_inertia():
    m1 = fuzzy_model(J, DT)
    m2 = fuzzy_model(J * 1.1, DT)
    np.testing.assert_allclose(m2.local.B[:, 1, 0], m1.local.B[:, 1, 0] / 1.1, rtol=1e-12)


def test_inactive_rules_have_zero_membership():
    """An inactive rule's membership is exactly 0 and the others renormalise; one active rule is
    that rule's model, bit for bit."""
    model = fuzzy_model(J, DT, active=np.arange(9) == 4)
    mu = np.asarray(memberships(model, jnp.asarray(0.3), jnp.asarray(-0.2)))
    assert mu[4] == 1.0 and np.all(np.delete(mu, 4) == 0.0)
    one = model_at(model, jnp.asarray([0.3, 0.0, -0.2, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(one.A), np.asarray(model.local.A[4]))
    pair = fuzzy_model(J, DT, active=np.isin(np.arange(9), [3, 4]))
    full = fuzzy_model(J, DT, centers_deg=PAPER_OPERATING_POINTS_DEG[[3, 4]])
    np.testing.assert_allclose(
        np.asarray(memberships(pair, jnp.asarray(0.3), jnp.asarray(-0.2)))[[3, 4]],
        np.asarray(memberships(full, jnp.asarray(0.3), jnp.asarray(-0.2))),
        rtol=1e-12,
    )
