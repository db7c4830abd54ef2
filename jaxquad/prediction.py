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

Under ``vmap`` (a sweep's 64-lane blocks) the cost has a batching rule of its own
(:func:`_cost_lanes_last`): the lanes go last, so each step's product is six broadcast
multiply-adds over (6, 1+3Nc, lanes) arrays, one elementwise kernel, where a ``vmap``-ed ``@`` is a
slower batched dot of 6 x 6 matrices. The same steps add their terms of H and g, ``dy_j' Q_j dy_j``
and ``dy_j' Q_j e_j``, as broadcast multiply-adds over the lanes, so the outputs of the horizon are
never stored and only H and g are put back lanes first: stored outputs, put lanes first for
batched dots of H and g, would cost more than the recursion, their transposes alone a large share
of a DO-AFMPC chunk step (docs/performance.md). Its numbers are the per-sample cost's but for
rounding (the sums run in another order). Derivatives (the certificate's Jacobian, tuning's
gradients) go through the per-sample cost, batched or not.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import all_batched, pytree_dataclass
from jaxquad.dynamics import OUTPUT_INDEX
from jaxquad.fuzzy import LinearModel


@pytree_dataclass
class QPCost:
    """1/2 U'HU + g'U. Attributes: H (3Nc, 3Nc), g (3Nc,)."""

    H: Array
    g: Array


def horizon_weights(horizon: Array, np_max: int, dtype) -> Array:
    """(np_max,) mask: 1 for prediction steps j = 1..Np, 0 beyond."""
    return (jnp.arange(1, np_max + 1, dtype=jnp.asarray(horizon).dtype) <= horizon).astype(dtype)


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
    weights = horizon_weights(horizon, r_future.shape[0], x.dtype)[:, None] * q  # (np_max, 3)
    H, g = _cost(model.A, model.B, model.R, x, r_future, weights, w, n_c)
    return QPCost(H=H, g=g)


def _cost_one(A, B, R, x, r_future, weights, w, n_c: int) -> tuple[Array, Array]:
    """(H, g) of one sample: the prediction's outputs [y_j | dy_j/dU] and their weighted sums."""
    np_max = r_future.shape[0]
    outputs = _predict_one(A, B, R, x, np_max, n_c)  # (np_max, 3, 1 + 3Nc)
    y_free, dy_dU = outputs[..., 0], outputs[..., 1:]
    err = y_free - r_future
    wdy = weights[..., None] * dy_dU  # (np_max, 3, 3Nc)
    H = 2.0 * (jnp.einsum("joa,job->ab", dy_dU, wdy) + jnp.diag(jnp.tile(w, n_c)))
    g = 2.0 * jnp.einsum("joa,jo->a", wdy, err)
    return 0.5 * (H + H.T), g


# --------------------------------------------------------------------------
# The prediction recursion, and its batching rule
# --------------------------------------------------------------------------


def _recursion_inputs(B: Array, R: Array, x: Array, np_max: int, n_c: int, lane_axes: tuple = ()):
    """The recursion's constant offset [R | B ... B], its per-step masks and its start [x | 0].

    Step j adds R and B E[j], B in the block of the move applied at step j (held after Nc).
    ``lane_axes``: () for one sample, (L,) for lanes last (``B`` (6, 3, L), ``R`` and ``x`` (6, L)).
    """
    n_u = B.shape[1]
    dtype = x.dtype
    offset = jnp.concatenate([R[:, None], jnp.tile(B, (1, n_c) + (1,) * len(lane_axes))], axis=1)
    move = jax.nn.one_hot(jnp.minimum(jnp.arange(np_max), n_c - 1), n_c, dtype=dtype)  # (np_max, n_c)
    masks = jnp.concatenate([jnp.ones((np_max, 1), dtype), jnp.repeat(move, n_u, axis=1)], axis=1)
    start = jnp.concatenate([x[:, None], jnp.zeros((x.shape[0], n_u * n_c, *lane_axes), dtype)], axis=1)
    return offset, masks, start


def _predict_one(A: Array, B: Array, R: Array, x: Array, np_max: int, n_c: int) -> Array:
    """The outputs [y_j | dy_j/dU] of the prediction over np_max steps, (np_max, 3, 1 + 3Nc).

    The free response and its derivative side by side, [x_j | dx_j/dU] (6, 1 + 3Nc), so each step
    is one product: under a plain vmap two tiny dots per step cost more than one, and give the same
    numbers bit for bit."""
    offset, masks, start = _recursion_inputs(B, R, x, np_max, n_c)
    out = jnp.array(OUTPUT_INDEX)

    def step(xg, mask):
        xg = A @ xg + offset * mask[None, :]
        return xg, xg[out]

    return jax.lax.scan(step, start, masks)[1]


def _cost_lanes_last(axis_size, in_batched, A, B, R, x, r_future, weights, w, *, n_c: int):
    """The batching rule of :func:`_cost`: the recursion with the lanes last (module docstring).
    Each step's product is ``sum_k A[:, k] xg[k]`` in order of k, one broadcast multiply-add per k
    over (6, 1 + 3Nc, L), and the step's terms of H and g, output by output, are added to the sums
    it carries: XLA fuses each into one elementwise kernel."""
    args = all_batched(axis_size, in_batched, A, B, R, x, r_future, weights, w)
    A, B, R, x, r_future, weights, w = (jnp.moveaxis(a, 0, -1) for a in args)
    np_max = r_future.shape[0]
    offset, masks, start = _recursion_inputs(B, R, x, np_max, n_c, lane_axes=(axis_size,))
    n_dec = start.shape[1] - 1

    def step(carry, inputs):
        xg, hs, gs = carry
        mask, weight, ref = inputs  # (1 + 3Nc,), (3, L), (3, L)
        prod = A[:, 0, None, :] * xg[0][None]
        for k in range(1, A.shape[1]):
            prod = prod + A[:, k, None, :] * xg[k][None]
        xg = prod + offset * mask[None, :, None]
        for o, i in enumerate(OUTPUT_INDEX):  # y_j's rows: [free response | dy/dU] (1 + 3Nc, L)
            dy = xg[i, 1:]
            wdy = weight[o] * dy
            hs = hs + dy[:, None] * wdy[None]
            gs = gs + wdy * (xg[i, 0] - ref[o])
        return (xg, hs, gs), None

    zero = jnp.zeros((n_dec, n_dec, axis_size), x.dtype), jnp.zeros((n_dec, axis_size), x.dtype)
    hs, gs = jax.lax.scan(step, (start, *zero), (masks, weights, r_future))[0][1:]
    eye = jnp.eye(n_dec, dtype=hs.dtype)[:, :, None]
    H = 2.0 * (hs + eye * jnp.tile(w, (n_c, 1))[None])
    H = 0.5 * (H + jnp.swapaxes(H, 0, 1))
    return (jnp.moveaxis(H, -1, 0), jnp.moveaxis(2.0 * gs, -1, 0)), (True, True)


@functools.cache
def _batched_cost(n_c: int):
    """:func:`_cost_one` for a static Nc, with :func:`_cost_lanes_last` as its vmap."""

    @jax.custom_batching.custom_vmap
    def cost(A, B, R, x, r_future, weights, w):
        return _cost_one(A, B, R, x, r_future, weights, w, n_c)

    cost.def_vmap(functools.partial(_cost_lanes_last, n_c=n_c))
    return cost


@functools.partial(jax.custom_jvp, nondiff_argnums=(7,))
def _cost(A, B, R, x, r_future, weights, w, n_c: int) -> tuple[Array, Array]:
    """:func:`_cost_one`, with :func:`_cost_lanes_last` as its batching rule."""
    return _batched_cost(n_c)(A, B, R, x, r_future, weights, w)


@_cost.defjvp
def _cost_jvp(n_c, primals, tangents):
    # The per-sample cost's own derivative (batched by plain vmap where it is batched): the
    # batching rule is for the forward pass of sweeps, which differentiate nothing.
    return jax.jvp(lambda *a: _cost_one(*a, n_c), primals, tangents)
