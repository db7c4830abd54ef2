"""Per-sample numerical stability certificate (note 21; paper Section 5).

The paper's proof mixes symbols, so jaxquad reports numbers instead. At each
of the 9 operating points x_i of Table 2 (rates 0, yaw 0):

- the controller's prediction model there, ``model_at(rule_base, x_i)`` (what
  the controller itself would use at that state, built from its *model*
  inertia), gives the unconstrained MPC feedback: with r = 0 the condensed
  cost is 1/2 U'HU + g(x)'U, U* = -H^-1 g(x), and the applied first move is
  u = K x with K = -[H^-1 dg/dx]_(first 3 rows);
- the sample's *true* plant there is the Euler-discretised linearisation
  x+ = A_p x + B_p u built from the plant's inertia;
- the local closed loop is A_cl = A_p + B_p K, for Np in {Np_min, Np_init,
  Np_max} with the adaptive horizon and Np = Np_init without it, so a
  fixed-horizon controller's frozen loop is certified exactly. For the
  adaptive horizon these are the loops it starts in and saturates at;
  intermediate horizons are not checked (each costs as much again; the
  three are a small share of a 150-step closed loop in a float32 sweep,
  whose chunks work out a shared controller's gains once per block),
  and stable frozen loops would not prove the switched loop stable in any
  case, so this is a diagnostic, not a proof.

Reported per sample: ``spectral_radius`` = max rho(A_cl) over points and
horizons; ``lyapunov_min_eig`` = min over them of lambda_min(P) for P solving
the discrete Lyapunov equation A_cl' P A_cl - P = -I (a P > 0 exists iff
rho(A_cl) < 1); ``lyapunov_ok`` = every P is finite and > 0;
``observer_contraction`` = rho(I - K_obs B_p) at hover, the factor by which
the disturbance-estimate error shrinks per sample with the compensation in
the loop (K_obs = (I - Lambda) pinv(B_model); it equals max|lambda| when the
model inertia is the plant's), NaN without an observer. Input limits are
ignored: this certifies the local, unconstrained loops only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

from jaxquad import linalg
from jaxquad._pytree import all_batched, pytree_dataclass
from jaxquad.controllers.mpc import MPC
from jaxquad.fuzzy import PAPER_OPERATING_POINTS_DEG, linearise, model_at, operating_state
from jaxquad.observer import observer_gain
from jaxquad.prediction import condense


@pytree_dataclass
class Certificate:
    """Attributes (scalars per sample): spectral_radius, lyapunov_min_eig,
    lyapunov_ok (bool), observer_contraction (NaN without an observer)."""

    spectral_radius: Array
    lyapunov_min_eig: Array
    lyapunov_ok: Array
    observer_contraction: Array


# Batched LAPACK calls (solve, eig) under vmap deadlock intermittently on
# jaxlib 0.10.2's CPU runtime (see jaxquad/qp.py), so the certificate uses only
# matrix products and the QP module's rolled Cholesky. The 27 local loops of a
# sample are analysed side by side with the loops in the last axis (and under
# vmap every sample's, in groups of _GROUP): each 6 x 6 product is linalg.matmul's six
# broadcast multiply-adds over all of them, in rolled loops, so each multiply-add is one
# vector operation over every loop; with the loops in the first axis each loop's products
# are separate small operations, several times slower in the sweep's chunk program
# (docs/performance.md).
#
# Squarings: the Gelfand estimate ||A^k||_F^(1/k), k = 2^j, is an upper bound on
# rho(A) with relative bias at most (cond(V) sqrt(n))^(1/k) - 1 (V the
# eigenvectors). j = 40 makes it ~1e-11 in float64; float32 cannot resolve
# better than ~1e-7 anyway, and j = 24 (bias ~ 6e-8 ln(cond sqrt n), below float32's
# resolution; tests/test_certificate.py checks float32 certificates against a float64
# reference) with 20 doublings is the least work float32 can resolve: the squarings are a
# large share of a float32 chunk's time (docs/performance.md).
# Doublings: 2^j terms of the Lyapunov series; the tail is rho^(2^(j+1)),
# negligible in float32 for rho < 1 - 1e-5 with j = 20 (rho ~ 0.3-0.5 here).
_SQUARINGS = {"float64": 40, "float32": 24}
_DOUBLINGS = {"float64": 30, "float32": 20}
#: Local loops analysed at once under vmap: a group's arrays stay in the core's first-level
#: cache. 64 is the fastest of the sizes from 16 to 192 under benchmarks/bench_certificate.py,
#: and all of a block's 1,728 loops at once are several times slower (docs/performance.md).
_GROUP = 64


def _sum_of_squares(a: Array) -> Array:
    """``||a||_F^2`` per lane, the entries in order, for ``(n, n, L)`` (one multiply-add per entry
    over the lanes, the form of :func:`jaxquad.linalg.matmul`)."""
    e = list(a.reshape(-1, a.shape[-1]))
    out = e[0] * e[0]
    for v in e[1:]:
        out = out + v * v
    return out


def _spectral_radius(A: Array) -> Array:
    """rho(A) per lane for ``(n, n, L)`` (see :func:`spectral_radius`)."""
    tiny = jnp.finfo(A.dtype).tiny
    c0 = jnp.sqrt(_sum_of_squares(A))

    def square(j, carry):
        b, log_rho = carry
        b = linalg.matmul(b, b)
        c = jnp.maximum(jnp.sqrt(_sum_of_squares(b)), tiny)
        # 2^-j exactly (ldexp), so the rolled loop adds what the unrolled one did.
        log_rho = log_rho + jnp.log(c) * jnp.ldexp(jnp.ones((), A.dtype), -j)
        return b / c, log_rho

    squarings = _SQUARINGS.get(jnp.dtype(A.dtype).name, 40)
    carry = (A / jnp.maximum(c0, tiny), jnp.log(jnp.maximum(c0, tiny)))
    _, log_rho = lax.fori_loop(1, squarings + 1, square, carry)
    return jnp.where(c0 > 0, jnp.exp(log_rho), 0.0)


def _lyapunov(A: Array) -> Array:
    """P per lane for ``(n, n, L)`` (see :func:`lyapunov`)."""

    def double(carry):
        j, P, A = carry
        return j + 1, P + linalg.matmul(jnp.swapaxes(A, 0, 1), linalg.matmul(P, A)), linalg.matmul(A, A)

    doublings = _DOUBLINGS.get(jnp.dtype(A.dtype).name, 30)
    eye = jnp.broadcast_to(jnp.eye(A.shape[0], dtype=A.dtype)[:, :, None], A.shape)
    # Once every lane's power A_j is exactly zero, the doublings left add exactly zero to P (a
    # finite P; an unstable lane's powers grow instead and run to the cap): stopping there gives
    # the same P, bit for bit, in fewer doublings (the paper's loops at the nominal plant, rho up
    # to 0.36: 7 of 20 in float32, 10 of 30 in float64).
    cond = lambda c: (c[0] < doublings) & jnp.any(c[2] != 0)  # noqa: E731
    return lax.while_loop(cond, double, (jnp.zeros((), jnp.int32), eye, A))[1]


def _min_eigenvalue_psd(P: Array) -> Array:
    """lambda_min per lane of symmetric ``(n, n, L)``: s - lambda_max(s I - P) with s >= lambda_max(P)."""
    n = P.shape[0]
    rows = []
    for i in range(n):  # Gershgorin bound on lambda_max(P)
        row = jnp.abs(P[i, 0])
        for j in range(1, n):
            row = row + jnp.abs(P[i, j])
        rows.append(row)
    s = rows[0]
    for row in rows[1:]:
        s = jnp.maximum(s, row)
    return s - _spectral_radius(s * jnp.eye(n, dtype=P.dtype)[:, :, None] - P)


def _figures_lanes_last(A_cl: Array) -> tuple[Array, Array, Array]:
    """rho, lambda_min(P) (-inf where not finite) and the Lyapunov test, per lane of ``(n, n, L)``
    closed loops: every operation an elementwise one over the lanes."""
    rho = _spectral_radius(A_cl)
    P = _lyapunov(A_cl)
    min_eig = _min_eigenvalue_psd(0.5 * (P + jnp.swapaxes(P, 0, 1)))
    ok = (rho < 1) & jnp.all(jnp.isfinite(P), axis=(0, 1)) & (min_eig > 0)
    return rho, jnp.where(jnp.isfinite(min_eig), min_eig, -jnp.inf), ok


def _local_figures_batched(axis_size, in_batched, A_cl):
    """The batching rule of :func:`local_figures`: every sample's loops side by side, lanes last."""
    (A_cl,) = all_batched(axis_size, in_batched, A_cl)
    b, k, n = A_cl.shape[:3]
    flat = A_cl.reshape(b * k, n, n)
    # Zero matrices pad the last group (their figures are dropped; a lane's figures do not
    # depend on the others in its group, nor on when the group's doublings stop).
    pad = -(b * k) % _GROUP
    flat = jnp.concatenate([flat, jnp.zeros((pad, n, n), flat.dtype)]) if pad else flat
    groups = jnp.moveaxis(flat.reshape(-1, _GROUP, n, n), 1, -1)  # (groups, n, n, _GROUP)
    out = lax.map(_figures_lanes_last, groups)
    return tuple(v.reshape(-1)[: b * k].reshape(b, k) for v in out), (True, True, True)


@jax.custom_batching.custom_vmap
def local_figures(A_cl: Array) -> tuple[Array, Array, Array]:
    """``(rho, lambda_min(P), ok)`` of each of the ``(k, n, n)`` local closed loops ``A_cl``: the
    spectral radius, the smallest eigenvalue of the Lyapunov solution P of ``A' P A - P = -I``
    (-inf where P is not finite) and whether P certifies the loop (rho < 1, P finite and > 0).

    The matrices are tiny (6 x 6) and many (27 per sample), so each loop runs with the loops
    side by side in the last axis, every product a broadcast multiply-add over all of them; under
    ``vmap`` the batching rule puts every sample's loops there too. Each loop's operations are the
    same either way, so a sample's figures do not depend on the others. (A diagnostic, not
    differentiable: a ``custom_vmap`` function has no derivative rule, and nothing differentiates it.)"""
    return _figures_lanes_last(jnp.moveaxis(A_cl, 0, -1))


local_figures.def_vmap(_local_figures_batched)


def spectral_radius(A: Array) -> Array:
    """rho(A) = lim ||A^k||^(1/k) (Gelfand), with k = 2^_SQUARINGS[dtype] by repeated squaring.

    The matrix is renormalised after each squaring, so nothing over- or
    underflows: with B_0 = A / c_0 and B_j = B_{j-1}^2 / c_j (c_j Frobenius
    norms), log rho ~ log c_0 + sum_j 2^-j log c_j.
    """
    return _spectral_radius(A[:, :, None])[0]


def _solve_spd(H: Array, B: Array) -> Array:
    """H^-1 B for symmetric positive definite H, B (n, k)."""
    r = linalg.cholesky(H)
    w = linalg.solve_lower(r, B)
    return jax.vmap(lambda col: linalg.solve_upper_t(r, col), in_axes=1, out_axes=1)(w)


def mpc_feedback(controller: MPC, lin, horizon: Array) -> Array:
    """K (3, 6): the unconstrained MPC's first move u = K x for the model ``lin``, r = 0."""
    n_x = lin.A.shape[0]
    r0 = jnp.zeros((controller.np_max, 3), lin.A.dtype)

    def g_of(x):
        return condense(lin, x, r0, controller.q, controller.w, horizon, n_c=controller.n_c).g

    x0 = jnp.zeros(n_x, lin.A.dtype)
    H = condense(lin, x0, r0, controller.q, controller.w, horizon, n_c=controller.n_c).H
    dg_dx = jax.jacfwd(g_of)(x0)  # g is affine in x
    return -_solve_spd(H, dg_dx)[:3]


def lyapunov(A: Array) -> Array:
    """P solving A' P A - P = -I, as the series sum_k (A')^k A^k by doubling.

    P_{j+1} = P_j + A_j' P_j A_j, A_{j+1} = A_j^2 sums 2^j terms after j steps
    (Smith's method). It converges iff rho(A) < 1; otherwise P grows without
    bound (inf in float32; callers also check rho < 1).
    """
    return _lyapunov(A[:, :, None])[:, :, 0]


def mpc_certificate(controller: MPC, plant_inertia: Array) -> Certificate:
    """The certificate of one sample (see the module docstring)."""
    dtype = plant_inertia.dtype
    dt = controller.dt
    rules = controller.rule_base()
    points = jax.vmap(operating_state)(jnp.deg2rad(jnp.asarray(PAPER_OPERATING_POINTS_DEG, dtype)))
    # Without the adaptive horizon Np stays np_init.
    horizons = jnp.stack(
        [controller.np_min, controller.np_init, jnp.asarray(controller.np_max, jnp.int32)]
    ).astype(jnp.int32)
    horizons = jnp.where(controller.adaptive, horizons, controller.np_init.astype(jnp.int32))

    def closed_loop(x_op, horizon):
        K = mpc_feedback(controller, model_at(rules, x_op), horizon)
        true = linearise(x_op, plant_inertia, dt)
        return true.A + true.B @ K

    over_h = jax.vmap(closed_loop, in_axes=(None, 0))
    A_cl = jax.vmap(over_h, in_axes=(0, None))(points, horizons)
    rho, min_eig, ok = local_figures(A_cl.reshape(-1, *A_cl.shape[-2:]))

    hover = operating_state(jnp.zeros(2, dtype))
    K_obs = observer_gain(model_at(rules, hover).B, controller.observer_lambda)
    B_p = linearise(hover, plant_inertia, dt).B
    contraction = spectral_radius(jnp.eye(3, dtype=dtype) - K_obs @ B_p)
    contraction = jnp.where(controller.observer, contraction, jnp.nan)
    return Certificate(
        spectral_radius=jnp.max(rho).astype(dtype),
        lyapunov_min_eig=jnp.min(min_eig).astype(dtype),
        lyapunov_ok=jnp.all(ok),
        observer_contraction=contraction.astype(dtype),
    )


def no_certificate(dtype) -> Certificate:
    """For controllers without an MPC feedback (PID): NaN, and lyapunov_ok False."""
    nan = jnp.full((), jnp.nan, dtype)
    return Certificate(
        spectral_radius=nan, lyapunov_min_eig=nan, lyapunov_ok=jnp.zeros((), bool), observer_contraction=nan
    )
