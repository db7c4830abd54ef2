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
  three cost about a tenth of a 150-step closed loop in a float32 sweep,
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
from jaxquad._pytree import batched_like, pytree_dataclass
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


# Batched LAPACK calls (solve, eig) under vmap deadlocked intermittently on
# jaxlib 0.10.2's CPU runtime (see jaxquad/qp.py), so the certificate uses only
# matrix products and the QP module's rolled Cholesky. The products of the
# squarings and doublings are linalg.matmul's broadcast form, in rolled loops:
# they cut the certificate from 1,916 to 251 us per sample and its compile
# time from 7.5 to 4.0 s (benchmarks/bench_certificate.py: DO-AFMPC, float32,
# 64-lane blocks, one core; the unrolled broadcast form compiled twice as long).
#
# Squarings: the Gelfand estimate ||A^k||_F^(1/k), k = 2^j, is an upper bound on
# rho(A) with relative bias at most (cond(V) sqrt(n))^(1/k) - 1 (V the
# eigenvectors). j = 40 makes it ~1e-11 in float64; float32 cannot resolve
# better than ~1e-7 anyway, and j = 24 (bias ~ 6e-8 ln(cond sqrt n); measured:
# the same float32 certificates as j = 40 to 1e-7) with 20 doublings cuts a
# float32 chunk's time by 15% (256 DO-AFMPC loops of paper-inertia: 1.44 -> 1.23 s).
# Doublings: 2^j terms of the Lyapunov series; the tail is rho^(2^(j+1)),
# negligible in float32 for rho < 1 - 1e-5 with j = 20 (rho ~ 0.3-0.5 here).
_SQUARINGS = {"float64": 40, "float32": 24}
_DOUBLINGS = {"float64": 30, "float32": 20}


def spectral_radius(A: Array) -> Array:
    """rho(A) = lim ||A^k||^(1/k) (Gelfand), with k = 2^_SQUARINGS[dtype] by repeated squaring.

    The matrix is renormalised after each squaring, so nothing over- or
    underflows: with B_0 = A / c_0 and B_j = B_{j-1}^2 / c_j (c_j Frobenius
    norms), log rho ~ log c_0 + sum_j 2^-j log c_j.
    """
    tiny = jnp.finfo(A.dtype).tiny
    c0 = jnp.sqrt(jnp.sum(A * A))

    def square(j, carry):
        b, log_rho = carry
        b = linalg.matmul(b, b)
        c = jnp.sqrt(jnp.sum(b * b))
        # 2^-j exactly (ldexp), so the rolled loop adds what the unrolled one did.
        log_rho = log_rho + jnp.log(jnp.maximum(c, tiny)) * jnp.ldexp(jnp.ones((), A.dtype), -j)
        return b / jnp.maximum(c, tiny), log_rho

    squarings = _SQUARINGS.get(jnp.dtype(A.dtype).name, 40)
    carry = (A / jnp.maximum(c0, tiny), jnp.log(jnp.maximum(c0, tiny)))
    _, log_rho = lax.fori_loop(1, squarings + 1, square, carry)
    return jnp.where(c0 > 0, jnp.exp(log_rho), 0.0)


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

    def double(_, carry):
        P, A = carry
        return P + linalg.matmul(A.T, linalg.matmul(P, A)), linalg.matmul(A, A)

    doublings = _DOUBLINGS.get(jnp.dtype(A.dtype).name, 30)
    P, _ = lax.fori_loop(0, doublings, double, batched_like((jnp.eye(A.shape[0], dtype=A.dtype), A), A))
    return P


def min_eigenvalue_psd(P: Array) -> Array:
    """lambda_min of a symmetric P: s - lambda_max(s I - P) with s >= lambda_max(P)."""
    s = jnp.max(jnp.sum(jnp.abs(P), axis=1))  # Gershgorin bound on lambda_max(P)
    return s - spectral_radius(s * jnp.eye(P.shape[0], dtype=P.dtype) - P)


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

    def at_point(x_op, horizon):
        model = model_at(rules, x_op)
        K = mpc_feedback(controller, model, horizon)
        true = linearise(x_op, plant_inertia, dt)
        A_cl = true.A + true.B @ K
        rho = spectral_radius(A_cl)
        P = lyapunov(A_cl)
        min_eig = min_eigenvalue_psd(0.5 * (P + P.T))
        ok = (rho < 1) & jnp.all(jnp.isfinite(P)) & (min_eig > 0)
        return rho, jnp.where(jnp.isfinite(min_eig), min_eig, -jnp.inf), ok

    over_h = jax.vmap(at_point, in_axes=(None, 0))
    rho, min_eig, ok = jax.vmap(over_h, in_axes=(0, None))(points, horizons)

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
