"""Small dense linear algebra in plain jnp: Cholesky factorisation, triangular solves, products.

The matrices are tiny (9 x 9 and 18 x 18 in the MPC) and always batched. LAPACK custom calls
(jnp.linalg.cholesky, jax.scipy.linalg.solve_triangular) deadlock intermittently under vmap:
jaxlib 0.10.2's batched LAPACK kernels park XLA:CPU's intra-op pool threads waiting for sub-tasks
queued on that same pool (gdb on 2 cores shows both pool threads in ParallelBatchMap ->
BlockingCounter::Wait inside two concurrent dtrsm thunks). Nothing here is a custom call.

The loops are rolled (``fori_loop``) on purpose. Unrolled forms run faster under ``vmap`` but cost
seconds of XLA compile time per call site, which a sweep of 10,000 samples does not earn back: a
Python-unrolled 18 x 18 Cholesky and solves, and the same algorithm "lanes last" (``(n, n, L)``
arrays, unrolled, every operation a vector operation over the ``L`` lanes) for the QP's polish
(docs/performance.md).

:func:`matmul` is the exception that pays: a 6 x 6 product written as six broadcast multiply-adds
is one elementwise fusion, where a ``vmap``-ed ``@`` is a batched dot of tiny matrices. It is
several times faster on the certificate's squarings (64-lane blocks, float32) and faster in the
QP's setup (``jaxquad.qp._prepare``) for the three products with 9 terms per entry
(docs/performance.md). It does not pay everywhere: where each entry sums 18 terms or more (the
setup's 9 x 9 ``B' B``, the condensed H's 60) or for the 9 x 9 squarings of the Lipschitz bound,
the dot is faster. For matrix-vector products (the Cholesky's ``r @ r[j]``) the dot stays: the
broadcast and the multiply-and-sum forms are slower there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxquad._pytree import batched_like

Array = jax.Array


def cholesky(a: Array, floor: Array | float = 0.0) -> Array:
    """Lower Cholesky factor ``R`` of ``a = R R'`` (left-looking, rolled).

    Each pivot is clamped to ``>= floor``; with ``floor = 0`` a matrix that is
    not positive definite gives inf/NaN, which the callers detect.
    """
    n = a.shape[-1]
    idx = jnp.arange(n)

    def column(j, r):
        v = a[:, j] - r @ r[j]  # r's columns >= j are still zero
        d = jnp.sqrt(jnp.maximum(v[j], floor))
        return r.at[:, j].set(jnp.where(idx >= j, v / d, 0))

    return lax.fori_loop(0, n, column, batched_like(jnp.zeros_like(a), a))


def solve_lower(r: Array, b: Array) -> Array:
    """Solve ``R w = b`` for lower triangular ``R``; ``b`` is (n,) or (n, k)."""
    n = r.shape[-1]
    w0 = batched_like(jnp.zeros_like(b), (r, b))
    return lax.fori_loop(0, n, lambda j, w: w.at[j].set((b[j] - r[j] @ w) / r[j, j]), w0)


def solve_upper_t(r: Array, w: Array) -> Array:
    """Solve ``R' x = w`` for lower triangular ``R``; ``w`` is (n,)."""
    n = r.shape[-1]

    def row(i, x):
        j = n - 1 - i
        return x.at[j].set((w[j] - r[:, j] @ x) / r[j, j])

    return lax.fori_loop(0, n, row, batched_like(jnp.zeros_like(w), (r, w)))


def matmul(a: Array, b: Array) -> Array:
    """``a @ b`` for small matrices, as ``sum_k a[:, k] b[k, :]`` in broadcast multiply-adds (in
    order of ``k``; see the module docstring for why). Axes after the first two are lanes: for
    ``(n, k, L)`` and ``(k, m, L)`` stacks it is each lane's product (the certificate's loops)."""
    out = a[:, 0, None] * b[None, 0, :]
    for k in range(1, a.shape[1]):
        out = out + a[:, k, None] * b[None, k, :]
    return out
