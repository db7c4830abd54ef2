"""Discrete disturbance observer (paper Section 4.2, notes 13-14).

With the disturbance matched to the input (G_Z = B_Z):

    d_hat(k)  = K x(k) - z(k)
    z(k+1)    = z(k) + K [(A_Z - I) x(k) + B_Z u(k) + R_Z + G_Z d_hat(k)]
    K         = (I - Lambda) pinv(G_Z),   z(0) = K x(0)  (so d_hat(0) = 0)

where u is the applied input. If the plant follows the model with a constant
disturbance d, the estimation error obeys e(k+1) = Lambda e(k). The
compensation is u = u_c + K_d d_hat with K_d = -I (note 14).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.fuzzy import LinearModel


@pytree_dataclass
class ObserverState:
    """Attributes: z: (3,) the observer's internal state."""

    z: Array


def observer_gain(G: Array, lam: Array) -> Array:
    """K = (I - Lambda) pinv(G) (3, 6) for G (6, 3) of full column rank, Lambda (3,) diag."""
    # pinv(G) = (G'G)^-1 G' for full column rank. The 3x3 inverse is written
    # out (adjugate / determinant) rather than calling LAPACK: batched LAPACK
    # calls under vmap deadlocked intermittently on jaxlib 0.10.2's CPU
    # runtime (see jaxquad/qp.py), and an SVD-based pinv is far costlier.
    pinv = _inv3(G.T @ G) @ G.T
    return (1.0 - lam)[:, None] * pinv


def _inv3(m: Array) -> Array:
    """Inverse of a 3x3 matrix by its adjugate (cofactors transposed)."""
    a, b, c = m[0]
    d, e, f = m[1]
    g, h, i = m[2]
    adj = jnp.stack(
        [
            jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e]),
            jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f]),
            jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d]),
        ]
    )
    det = a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0]
    return adj / det


def observer_init(K: Array, x0: Array) -> ObserverState:
    return ObserverState(z=K @ x0)


def estimate(state: ObserverState, K: Array, x: Array) -> Array:
    """d_hat (3,) N m."""
    return K @ x - state.z


def observer_update(
    state: ObserverState, K: Array, model: LinearModel, x: Array, u: Array, d_hat: Array
) -> ObserverState:
    """One step of z, with ``u`` the input actually applied at step k."""
    innovation = model.A @ x - x + model.B @ u + model.R + model.B @ d_hat
    return ObserverState(z=state.z + K @ innovation)


#: K_d for matched disturbances (note 14): u_d = -d_hat.
def compensation(d_hat: Array) -> Array:
    return -d_hat
