"""Implicit differentiation of solve_qp against central finite differences (float64).

The reference is independent of the VJP rule: the solver is re-run on perturbed data. Tolerances: the
solves are exact on their active set (polish; tol 1e-12), so with h = 1e-6 the central difference error
is O(h^2 |x'''|) + O(1e-12 / h) ~ 1e-6 relative at worst; 1e-5 relative leaves a margin of 10 while
a wrong sign, a missing term or a wrong active set gives O(1) errors.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.qp import box_and_rate_constraints, solve_qp

# One worker runs the module: the cases share their programs, compiled once, not on both workers at once.
pytestmark = [pytest.mark.quick, pytest.mark.xdist_group("qp-grad")]

N_C = 3
N = 3 * N_C
OPTS = {"tol": 1e-12, "max_iter": 3000}


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def instance(seed, scale):
    """An MPC-shaped QP; ``scale`` sets how many amplitude and rate rows are active."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(N, N))
    H = a @ a.T + N * np.eye(N)
    g = rng.normal(size=N) * scale
    C = np.asarray(box_and_rate_constraints(3, N_C, dtype=jnp.float64))
    lower = -rng.uniform(0.5, 1.5, 2 * N)
    upper = rng.uniform(0.5, 1.5, 2 * N)
    return [jnp.asarray(v, jnp.float64) for v in (H, g, C, lower, upper)]


def objective(weights):
    def f(H, g, C, lower, upper):
        x = solve_qp(H, g, C, lower, upper, **OPTS).x
        return jnp.dot(weights, x) + 0.5 * jnp.sum(x**3)

    return f


def active_set(args):
    y = np.asarray(solve_qp(*args, **OPTS).multipliers)
    return np.sign(y) * (np.abs(y) > 1e-9)


@pytest.mark.parametrize("seed,scale", [(0, 0.5), (0, 8.0), (1, 20.0), (2, 40.0), (3, 80.0)])
def test_gradients_match_central_differences(seed, scale):
    args = instance(seed, scale)
    weights = jnp.asarray(np.random.default_rng(100 + seed).normal(size=N))
    f = objective(weights)
    grads = jax.grad(f, argnums=(0, 1, 2, 3, 4))(*args)
    base = active_set(args)
    h = 1e-6
    n_active = int(np.count_nonzero(base))
    checked = 0
    for k, (a, grad) in enumerate(zip(args, grads, strict=True)):
        flat = np.asarray(a).ravel()
        for i in range(flat.size):
            if k == 2 and flat[i] == 0:
                continue  # C's structural zeros: still a valid check, but 324 entries are slow
            plus, minus = flat.copy(), flat.copy()
            plus[i] += h
            minus[i] -= h
            moved = [list(args), list(args)]
            moved[0][k] = jnp.asarray(plus.reshape(a.shape))
            moved[1][k] = jnp.asarray(minus.reshape(a.shape))
            assert np.array_equal(active_set(moved[0]), base) and np.array_equal(active_set(moved[1]), base)
            fd = (float(f(*moved[0])) - float(f(*moved[1]))) / (2 * h)
            g_i = float(np.asarray(grad).ravel()[i])
            assert abs(g_i - fd) <= 1e-5 * (1 + abs(fd)), (k, i, g_i, fd)
            checked += 1
    assert checked > 100
    if scale >= 8:
        assert n_active >= 2  # the cases exercise active amplitude and rate rows


def test_unconstrained_gradient_is_the_linear_solve():
    args = instance(0, 0.01)  # nothing active: x = -H^{-1} g
    H = args[0]
    assert np.count_nonzero(active_set(args)) == 0
    v = jnp.arange(1.0, N + 1)
    grad_g = jax.grad(lambda g: jnp.dot(v, solve_qp(H, g, *args[2:], **OPTS).x))(args[1])
    np.testing.assert_allclose(grad_g, -np.linalg.solve(np.asarray(H), np.asarray(v)), rtol=1e-10)


def test_vmapped_gradient_equals_a_loop():
    batch = [instance(s, 20.0) for s in range(4)]
    stacked = [jnp.stack(c) for c in zip(*batch, strict=True)]
    f = objective(jnp.ones(N))
    vg = jax.vmap(jax.grad(f, argnums=1))(*stacked)
    for j, args in enumerate(batch):
        np.testing.assert_allclose(vg[j], jax.grad(f, argnums=1)(*args), rtol=1e-12, atol=1e-14)
