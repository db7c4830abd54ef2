"""Takagi-Sugeno fuzzy model of the attitude dynamics (paper Section 3).

Rule i: x(k+1) = A_i x(k) + B_i u(k) + R_i, with the local models the Euler
discretisation of the linearisation at operating point x_i (note 4):

    A_i = I + Abar_i dt,   B_i = Bbar_i dt,   R_i = (f(x_i, 0) - Abar_i x_i) dt.

Premise z = (phi, theta); rule i's weight is the Gaussian
w_i = exp(-|z - z_i|^2 / (2 sigma^2)), normalised to mu_i (note 5). The
global model blends the local ones: A_Z = sum_i mu_i A_i, likewise B_Z, R_Z.

Local models are computed from the inertia passed in, so a study can give the
controller the nominal model (the default) or a sampled one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.dynamics import N_STATE, attitude_jacobian, attitude_rhs

#: Table 2: (roll, pitch) of the nine operating points, degrees; yaw 0, rates 0.
PAPER_OPERATING_POINTS_DEG = np.array([(r, p) for r in (-45.0, 0.0, 45.0) for p in (-45.0, 0.0, 45.0)])
#: Table 2's operating point 5 (hover), the linear MPC's single model.
HOVER_OPERATING_POINT_DEG = np.array([[0.0, 0.0]])
#: Default membership width, note 5.
DEFAULT_SIGMA_DEG = 22.5


@pytree_dataclass
class LinearModel:
    """x(k+1) = A x(k) + B u(k) + R.

    Attributes:
        A: (..., 6, 6).
        B: (..., 6, 3).
        R: (..., 6).
    """

    A: Array
    B: Array
    R: Array


@pytree_dataclass
class FuzzyModel:
    """The rule base: local models and their premise centres.

    Attributes:
        local: LinearModel with a leading rule axis (N_rules, ...).
        centers: (N_rules, 2) premise centres (phi_i, theta_i), rad.
        sigma: membership width, rad.
        active: (N_rules,) bool, the rules that take part; an inactive rule's membership is
            exactly 0 (a rule base of one active rule is that rule's linear model, bit for bit,
            in the shapes of a larger one: the linear MPC shares AFMPC's compiled program).
    """

    local: LinearModel
    centers: Array
    sigma: Array
    active: Array


def operating_state(center: Array) -> Array:
    """The state (6,) of an operating point (phi, theta): yaw and rates 0."""
    z = jnp.zeros((), center.dtype)
    return jnp.stack([center[0], z, center[1], z, z, z])


def linearise(x_op: Array, inertia: Array, dt: Array) -> LinearModel:
    """Euler-discretised linearisation at ``x_op`` with u = 0 (note 4)."""
    abar, bbar = attitude_jacobian(x_op, inertia)
    u0 = jnp.zeros(bbar.shape[1], x_op.dtype)
    rbar = attitude_rhs(x_op, u0, inertia) - abar @ x_op
    eye = jnp.eye(N_STATE, dtype=x_op.dtype)
    return LinearModel(A=eye + abar * dt, B=bbar * dt, R=rbar * dt)


def fuzzy_model(
    inertia: Array,
    dt,
    *,
    centers_deg=PAPER_OPERATING_POINTS_DEG,
    sigma_deg=DEFAULT_SIGMA_DEG,
    active=None,
) -> FuzzyModel:
    """Build the rule base for the given model inertia.

    Args:
        inertia: (3,) inertias the controller believes, kg m^2.
        dt: sample time, s.
        centers_deg: (N_rules, 2) operating points (roll, pitch), degrees.
        sigma_deg: membership width, degrees (scalar, may be traced).
        active: (N_rules,) bool, the rules that take part (default: all).
    """
    dtype = inertia.dtype
    centers = jnp.deg2rad(jnp.asarray(centers_deg, dtype))
    dt = jnp.asarray(dt, dtype)
    local = jax.vmap(lambda c: linearise(operating_state(c), inertia, dt))(centers)
    active = jnp.ones(centers.shape[0], bool) if active is None else jnp.asarray(active, bool)
    sigma = jnp.deg2rad(jnp.asarray(sigma_deg, dtype))
    return FuzzyModel(local=local, centers=centers, sigma=sigma, active=active)


def memberships(model: FuzzyModel, phi: Array, theta: Array) -> Array:
    """Normalised memberships mu (N_rules,) at premise (phi, theta).

    Computed as a softmax of the log-weights: the same value as w_i / sum w,
    but it cannot underflow to 0/0 far outside the rule grid. Inactive rules get 0.
    """
    z = jnp.stack([phi, theta])
    logw = -jnp.sum((z - model.centers) ** 2, axis=-1) / (2 * model.sigma**2)
    return jax.nn.softmax(jnp.where(model.active, logw, -jnp.inf))


def blend(model: FuzzyModel, mu: Array) -> LinearModel:
    """A_Z, B_Z, R_Z: the membership-weighted sum of the local models."""
    return jax.tree_util.tree_map(lambda m: jnp.tensordot(mu, m, axes=1), model.local)


def model_at(model: FuzzyModel, x: Array) -> LinearModel:
    """The blended model at state ``x`` (premise phi = x[0], theta = x[2])."""
    return blend(model, memberships(model, x[0], x[2]))
