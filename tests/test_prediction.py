"""The condensed MPC cost (jaxquad.prediction): against block-Toeplitz prediction matrices built from
powers of A in numpy, and its batching rule (the recursion with the lanes last) against a loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend import core as jcore

from jaxquad.dynamics import OUTPUT_INDEX
from jaxquad.fuzzy import LinearModel
from jaxquad.prediction import condense

pytestmark = pytest.mark.quick

NP_MAX, N_C, LANES = 20, 3, 8


def problems(rng, lanes=LANES):
    """Random prediction models near a discretised double integrator, states, references, horizons."""
    A = np.eye(6) + 0.05 * rng.standard_normal((lanes, 6, 6))
    B = 0.1 * rng.standard_normal((lanes, 6, 3))
    R = 0.01 * rng.standard_normal((lanes, 6))
    x = 0.1 * rng.standard_normal((lanes, 6))
    r = 0.1 * rng.standard_normal((lanes, NP_MAX, 3))
    horizon = rng.integers(6, NP_MAX + 1, lanes)
    return A, B, R, x, r, horizon


Q = np.array([1.0, 2.0, 0.5])
W = np.array([0.075, 0.075, 0.045])


def cost(A, B, R, x, r, horizon, dtype=jnp.float64):
    c = condense(
        LinearModel(A=A, B=B, R=R), x, r, jnp.asarray(Q, dtype), jnp.asarray(W, dtype), horizon, n_c=N_C
    )
    return c.H, c.g


def toeplitz_cost(A, B, R, x, r, horizon):
    """H and g from the prediction y = Phi U + free, Phi's blocks sums of powers of A (numpy)."""
    out = list(OUTPUT_INDEX)
    powers = [np.linalg.matrix_power(A, k) for k in range(NP_MAX + 1)]
    phi = np.zeros((NP_MAX, 3, 3 * N_C))
    free = np.zeros((NP_MAX, 3))
    for j in range(1, NP_MAX + 1):
        free[j - 1] = (powers[j] @ x + sum(powers[j - 1 - i] @ R for i in range(j)))[out]
        for i in range(j):  # the move applied at step i: u_min(i, Nc-1), held after Nc
            b = min(i, N_C - 1)
            phi[j - 1, :, 3 * b : 3 * b + 3] += (powers[j - 1 - i] @ B)[out]
    weights = (np.arange(1, NP_MAX + 1) <= horizon)[:, None] * Q  # (Np_max, 3)
    H = 2 * (np.einsum("joa,jo,job->ab", phi, weights, phi) + np.diag(np.tile(W, N_C)))
    g = 2 * np.einsum("joa,jo,jo->a", phi, weights, free - r)
    return H, g


def test_condense_equals_block_toeplitz_prediction_matrices(rng):
    # The recursion and the powers of A sum the same terms in other orders: float64 rounding, on
    # entries of H of order 1-10.
    one = jax.jit(cost)
    for lane in zip(*problems(rng, 4), strict=True):
        H, g = one(*(jnp.asarray(a) for a in lane))
        H_ref, g_ref = toeplitz_cost(*lane)
        np.testing.assert_allclose(H, H_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12)


def _primitives(jaxpr, found):
    for eqn in jaxpr.eqns:
        found.append(eqn.primitive.name)
        for sub in jcore.jaxprs_in_params(eqn.params):
            _primitives(sub, found)
    return found


def _scan_bodies(jaxpr, bodies):
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            bodies.append(eqn.params["jaxpr"].jaxpr)
        for sub in jcore.jaxprs_in_params(eqn.params):
            _scan_bodies(sub, bodies)
    return bodies


@pytest.mark.parametrize("dtype, rtol", [(jnp.float64, 1e-13), (jnp.float32, 2e-6)])
def test_vmap_uses_the_lanes_last_recursion_and_equals_a_loop(rng, dtype, rtol):
    args = [jnp.asarray(a, dtype) for a in problems(rng)[:5]] + [jnp.asarray(problems(rng)[5])]
    batched = jax.jit(jax.vmap(lambda *a: cost(*a, dtype=dtype)))(*args)
    one = jax.jit(lambda *a: cost(*a, dtype=dtype))
    looped = [one(*(a[i] for a in args)) for i in range(LANES)]
    # Only the order of the sums differs, each step's six terms and H's and g's 60 (float32: a few
    # ulps of H's entries).
    scale = max(float(jnp.max(jnp.abs(h))) for h, _ in looped)
    for i, (H, g) in enumerate(looped):
        np.testing.assert_allclose(batched[0][i], H, rtol=rtol, atol=rtol * scale)
        np.testing.assert_allclose(batched[1][i], g, rtol=rtol, atol=rtol * scale)
    # The batching rule is the one at work: one scan, the recursion that also sums H and g, and no
    # dot left (a plain vmap has batched dots there), while the per-sample recursion keeps its
    # product and the sums their einsums.
    vmapped = jax.make_jaxpr(jax.vmap(lambda *a: cost(*a, dtype=dtype)))(*args).jaxpr
    single = jax.make_jaxpr(lambda *a: cost(*a, dtype=dtype))(*(a[0] for a in args)).jaxpr
    assert _primitives(vmapped, []).count("dot_general") == 0
    assert len(_scan_bodies(vmapped, [])) == 1
    assert [_primitives(b, []).count("dot_general") for b in _scan_bodies(single, [])] == [1]
    assert _primitives(single, []).count("dot_general") == 3


def test_vmap_with_a_shared_model_equals_a_loop(rng):
    # A controller's model shared by every lane (in_axes None), the states batched.
    A, B, R, x, r, horizon = (jnp.asarray(a) for a in problems(rng))
    batched = jax.jit(jax.vmap(cost, in_axes=(None, None, None, 0, 0, 0)))(A[0], B[0], R[0], x, r, horizon)
    one = jax.jit(cost)
    for i in range(LANES):
        H, g = one(A[0], B[0], R[0], x[i], r[i], horizon[i])
        np.testing.assert_allclose(batched[0][i], H, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(batched[1][i], g, rtol=1e-13, atol=1e-13)


def test_derivatives_under_vmap_are_the_per_sample_recursions(rng):
    # Derivatives go through the per-sample recursion, batched by the plain vmap: the loop's but for
    # the batched kernels' rounding (a few ulps).
    A, B, R, x, r, horizon = (jnp.asarray(a) for a in problems(rng))

    def g_of(x, A):  # the certificate's Jacobian: g is affine in x
        return cost(A, B[0], R[0], x, r[0], horizon[0])[1]

    def h_sum(A, x):  # tuning's gradients
        return jnp.sum(cost(A, B[0], R[0], x, r[0], horizon[0])[0])

    def loop_sum(A, x):  # the worst-case search's shape: a gradient of vmapped loops (outside the vmap)
        def body(x, _):
            return 0.9 * x, h_sum(A, x)

        return jnp.sum(jax.lax.scan(body, x, None, length=3)[1])

    jac = jax.jit(jax.vmap(jax.jacfwd(g_of)))(x, A)
    grad = jax.jit(jax.vmap(jax.grad(h_sum)))(A, x)
    grad_of_vmap = jax.jit(jax.grad(lambda A: jnp.sum(jax.vmap(loop_sum)(A, x))))(A)
    # The loop's references, each compiled once (eager, every lane would dispatch its operations one
    # by one).
    jac_one, grad_one, loop_grad_one = (
        jax.jit(f) for f in (jax.jacfwd(g_of), jax.grad(h_sum), jax.grad(loop_sum))
    )
    for i in range(LANES):
        np.testing.assert_allclose(jac[i], jac_one(x[i], A[i]), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(grad[i], grad_one(A[i], x[i]), rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(grad_of_vmap[i], loop_grad_one(A[i], x[i]), rtol=1e-13, atol=1e-11)
    # ... and they are right: central differences of g along one state, which g is affine in.
    e = jnp.zeros(6).at[2].set(1e-3)
    fd = (g_of(x[0] + e, A[0]) - g_of(x[0] - e, A[0])) / 2e-3
    np.testing.assert_allclose(jac[0][:, 2], fd, rtol=1e-8, atol=1e-10)
