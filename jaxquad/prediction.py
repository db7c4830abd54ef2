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

Under ``vmap`` (a sweep's 64-lane blocks) the recursion has a batching rule of its own
(:func:`_predict_lanes_last`): the lanes go last, so each step's product is six broadcast
multiply-adds over (6, 1+3Nc, lanes) arrays, one elementwise kernel, where a ``vmap``-ed ``@`` is a
batched dot of 6 x 6 matrices (measured in 64-lane blocks, float32, one core: 4.5 against 6.4 us
per condensing, the H and g products included). Its numbers are the per-sample recursion's but
for rounding (the product's sum runs in another order). Derivatives (the certificate's Jacobian,
tuning's gradients) go through the per-sample recursion, batched or not.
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
    dtype = x.dtype
    outputs = jnp.swapaxes(_predict(model.A, model.B, model.R, x, np_max, n_c), 0, 1)  # (np_max, 3, 1 + 3Nc)
    y_free, dy_dU = outputs[..., 0], outputs[..., 1:]
    weights = horizon_weights(horizon, np_max, dtype)[:, None] * q  # (np_max, 3)
    err = y_free - r_future
    wdy = weights[..., None] * dy_dU  # (np_max, 3, 3Nc)
    H = 2.0 * (jnp.einsum("joa,job->ab", dy_dU, wdy) + jnp.diag(jnp.tile(w, n_c)))
    g = 2.0 * jnp.einsum("joa,jo->a", wdy, err)
    return QPCost(H=0.5 * (H + H.T), g=g)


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
    """The outputs [y_j | dy_j/dU] of the prediction over np_max steps, (3, np_max, 1 + 3Nc): output
    first, so that under a plain ``vmap`` the lanes come first, as in the batching rule's result
    (a scan stacks its outputs ahead of the lanes; a transpose puts them first). The two must agree:
    JAX records a batched call's output axes from one and may take its values from the other.

    The free response and its derivative side by side, [x_j | dx_j/dU] (6, 1 + 3Nc), so each step
    is one product: under a plain vmap two tiny dots per step cost more than one (measured, 64-lane
    blocks: 5.2 against 3.6 us per condensing, bit for bit the same numbers)."""
    offset, masks, start = _recursion_inputs(B, R, x, np_max, n_c)
    out = jnp.array(OUTPUT_INDEX)

    def step(xg, mask):
        xg = A @ xg + offset * mask[None, :]
        return xg, xg[out]

    return jnp.swapaxes(jax.lax.scan(step, start, masks)[1], 0, 1)


def _predict_lanes_last(axis_size, in_batched, A, B, R, x, *, np_max: int, n_c: int):
    """The batching rule of :func:`_predict`: the same recursion with the lanes last (module
    docstring). Each step's product is ``sum_k A[:, k] xg[k]`` in order of k, one broadcast
    multiply-add per k over (6, 1 + 3Nc, L): XLA fuses them into one elementwise kernel."""
    A, B, R, x = (jnp.moveaxis(a, 0, -1) for a in all_batched(axis_size, in_batched, A, B, R, x))
    offset, masks, start = _recursion_inputs(B, R, x, np_max, n_c, lane_axes=(axis_size,))

    def step(xg, mask):
        prod = A[:, 0, None, :] * xg[0][None]
        for k in range(1, A.shape[1]):
            prod = prod + A[:, k, None, :] * xg[k][None]
        xg = prod + offset * mask[None, :, None]
        return xg, jnp.stack([xg[i] for i in OUTPUT_INDEX])

    outputs = jax.lax.scan(step, start, masks)[1]  # (np_max, 3, 1 + 3Nc, L)
    return jnp.transpose(outputs, (3, 1, 0, 2)), True  # (L, 3, np_max, 1 + 3Nc)


@functools.cache
def _batched_recursion(np_max: int, n_c: int):
    """:func:`_predict_one` for static sizes, with :func:`_predict_lanes_last` as its vmap."""

    @jax.custom_batching.custom_vmap
    def predict(A, B, R, x):
        return _predict_one(A, B, R, x, np_max, n_c)

    predict.def_vmap(functools.partial(_predict_lanes_last, np_max=np_max, n_c=n_c))
    return predict


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _predict(A: Array, B: Array, R: Array, x: Array, np_max: int, n_c: int) -> Array:
    """:func:`_predict_one`, with :func:`_predict_lanes_last` as its batching rule."""
    return _batched_recursion(np_max, n_c)(A, B, R, x)


@_predict.defjvp
def _predict_jvp(np_max, n_c, primals, tangents):
    # The per-sample recursion's own derivative (batched by plain vmap where it is batched): the
    # batching rule is for the forward pass of sweeps, which differentiate nothing.
    return jax.jvp(lambda *a: _predict_one(*a, np_max, n_c), primals, tangents)
