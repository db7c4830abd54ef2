"""Condensed MPC prediction and cost (paper Section 4.1, notes 9-11).

Over the horizon the model is frozen at time k (note 10):
x(k+j+1) = A x(k+j) + B u(k+j) + R, with the decision U = [u(k), ...,
u(k+Nc-1)] and u(k+j) = u(k+Nc-1) for j >= Nc (inputs beyond Nc held).
The cost (note 9) is

    J = sum_{j=1..Np} ||y(k+j) - r(k+j)||^2_Q + sum_{j=0..Nc-1} ||u(k+j)||^2_W
      = 1/2 U' H U + g' U + const.

Predictions run over the static Np_max; steps beyond the (traced, per-sample)
horizon Np get zero weight, so every sample of a batch has the same shapes
(note 11).

The prediction matrices are built by a recursion over the horizon,
x_j = A x_{j-1} + B u_{j-1} + R and dx_j/dU = A dx_{j-1}/dU + B E_{j-1}, one
(6x6)(6x(1+3Nc)) product of [x_j | dx_j/dU] per step, instead of gathering powers
of A into block-Toeplitz matrices.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.dynamics import OUTPUT_INDEX
from jaxquad.fuzzy import LinearModel


@pytree_dataclass
class QPCost:
    """1/2 U'HU + g'U. Attributes: H (3Nc, 3Nc), g (3Nc,)."""

    H: Array
    g: Array


def horizon_weights(horizon: Array, np_max: int, dtype) -> Array:
    """(np_max,) mask: 1 for prediction steps j = 1..Np, 0 beyond."""
    return (jnp.arange(1, np_max + 1) <= horizon).astype(dtype)


def condense(
    model: LinearModel,
    x: Array,
    r_future: Array,
    q: Array,
    w: Array,
    horizon: Array,
    *,
    n_c: int,
) -> QPCost:
    """Build the QP cost of the tracking MPC.

    Args:
        model: prediction model (A (6,6), B (6,3), R (6,)).
        x: (6,) current state.
        r_future: (Np_max, 3) references r(k+1), ..., r(k+Np_max), rad.
        q: (3,) output weights (diagonal of Q), 1/rad^2.
        w: (3,) input weights (diagonal of W), 1/(N m)^2.
        horizon: prediction horizon Np <= Np_max (traced int).
        n_c: static control horizon Nc.

    Returns:
        QPCost for U in R^{3 Nc}.
    """
    np_max = r_future.shape[0]
    n_u = model.B.shape[1]
    dtype = x.dtype
    out = jnp.array(OUTPUT_INDEX)
    # The free response and its derivative side by side, [x_j | dx_j/dU] (6, 1 + 3Nc), so each
    # step is one product: under vmap two tiny dots per step cost more than one (measured, 64-lane
    # blocks: 5.2 against 3.6 us per condensing, bit for bit the same numbers).
    offset = jnp.concatenate([model.R[:, None], jnp.tile(model.B, (1, n_c))], axis=1)
    # Step j adds R and B E[j], B in the block of the move applied at step j (held after Nc).
    move = jax.nn.one_hot(jnp.minimum(jnp.arange(np_max), n_c - 1), n_c, dtype=dtype)  # (np_max, n_c)
    masks = jnp.concatenate([jnp.ones((np_max, 1), dtype), jnp.repeat(move, n_u, axis=1)], axis=1)

    def step(xg, mask):
        xg = model.A @ xg + offset * mask[None, :]
        return xg, xg[out]

    xg0 = jnp.concatenate([x[:, None], jnp.zeros((x.shape[0], n_u * n_c), dtype)], axis=1)
    _, outputs = jax.lax.scan(step, xg0, masks)  # (np_max, 3, 1 + 3Nc)
    y_free, dy_dU = outputs[..., 0], outputs[..., 1:]
    weights = horizon_weights(horizon, np_max, dtype)[:, None] * q  # (np_max, 3)
    err = y_free - r_future
    wdy = weights[..., None] * dy_dU  # (np_max, 3, 3Nc)
    H = 2.0 * (jnp.einsum("joa,job->ab", dy_dU, wdy) + jnp.diag(jnp.tile(w, n_c)))
    g = 2.0 * jnp.einsum("joa,jo->a", wdy, err)
    return QPCost(H=0.5 * (H + H.T), g=g)
