r"""Dense QP solver in pure JAX: accelerated projected gradient on the dual.

One module for one solver: its setup, iterations, polish and the batching rule that runs them in
lanes share private state and invariants that a split would spread over several files (its length
is the solver, not several concepts).

Problem and notation
--------------------
For ``H`` (n x n) symmetric positive definite, ``g`` (n,), ``C`` (m x n) and
bounds ``lower``, ``upper`` (m,) whose entries may be ``-inf`` / ``+inf``::

    minimise    1/2 x' H x + g' x
    subject to  lower <= C x <= upper.

The multipliers ``y`` (m,) use one signed number per two-sided row:
``y_i > 0`` means the upper bound of row ``i`` is active, ``y_i < 0`` the
lower one, and the KKT conditions read ``H x + g + C' y = 0``, ``lower <= C x
<= upper``, ``y_i (C x - upper)_i = 0`` for ``y_i > 0`` and ``y_i (C x -
lower)_i = 0`` for ``y_i < 0``. This is the convention of DAQP's ``lam``.

Method
------
GPAD (Patrinos & Bemporad, "An accelerated dual gradient-projection algorithm
for embedded linear model predictive control", IEEE TAC 59(1), 2014), i.e.
FISTA (Beck & Teboulle, SIAM J. Imaging Sci. 2009) applied to the dual. With
``x(y) = -H^{-1}(g + C' y)`` the negated dual function is::

    phi(y) = 1/2 (g + C'y)' H^{-1} (g + C'y) + sigma(y),
    sigma(y) = sum_i upper_i max(y_i, 0) + lower_i min(y_i, 0),

a smooth part with gradient ``-C x(y)`` and Lipschitz constant
``L = lambda_max(M)``, ``M = C H^{-1} C'``, plus the support function of the box
``[lower, upper]``, whose prox is a clip (Moreau). One step from the
extrapolated point ``w`` is::

    y+ = (L w + C x(w) - clip(L w + C x(w), lower, upper)) / L.

Why the dual: the rate rows of the MPC's ``C`` make the primal feasible set a
general polytope, not a box, so clipping the primal is not a projection and
projected gradient on the primal would need an inner QP per step. The dual
feasible set is the whole space here (two-sided rows, signed ``y``; an
orthant for one-sided multipliers), so its "projection" is a closed-form clip
and each iteration costs one ``m x m`` matrix-vector product.

Ingredients (``docs/qp.md`` shows what each one contributes):

1. Jacobi scaling of the dual: row ``i`` of ``C`` and its bounds are scaled by
   ``1 / sqrt(M_ii)`` so the scaled ``M`` has a unit diagonal. The primal
   problem is unchanged; multipliers are unscaled at the end. Zero (or
   numerically zero) rows keep scale 1.
2. A safe upper bound on ``L``: the minimum of the Gershgorin row-sum bound and
   ``||N^p||_F^(1/p)`` for ``N = H^{-1/2} C' C H^{-1/2}`` (same non-zero
   spectrum as ``M``), ``p = 2**k`` by repeated squaring. For PSD ``N`` this is
   ``(sum_i lambda_i^(2p))^(1/(2p)) >= lambda_max``: a guaranteed upper bound
   (never an underestimate, unlike a few power iterations) that is within a
   factor ``rank^(1/(2p))`` of ``lambda_max``.
3. Adaptive restart of the momentum on the gradient criterion of O'Donoghue &
   Candes ("Adaptive restart for accelerated gradient schemes", Found. Comput.
   Math. 2015): restart when ``(w - y+)' (y+ - y) > 0``.
4. Stopping on the fixed-point (prox-gradient) residual at the current
   iterate, see :func:`solve_qp`.
5. Active-set polishing (as in OSQP, Stellato et al., Math. Prog. Comp. 2020):
   the rows with non-zero final multipliers are taken as active at the side
   given by the sign, the equality-constrained QP is solved exactly through the
   dual Schur complement ``M_AA`` of the active rows, gathered into ``n`` slots
   (an ``n x n`` factorisation, not ``m x m``), and the result is accepted only if it meets
   the same stopping criterion as the iterations. A second pass corrects the
   guess once, primal-dual active-set style (Hintermueller, Ito & Kunisch,
   SIAM J. Optim. 2002). With a warm start the polish is also tried before
   any iteration: the previous active set is usually still right.
6. Under ``vmap``, a tail in groups (``batch_tail``): every lane gets the
   setup and the polish passes of its warm start; the lanes they do not
   solve (about 5% of DO-AFMPC's closed-loop QPs, those that need
   iterations) are gathered a few at a time and finish there, so
   the batch does not run the iterations of its slowest lane in every lane.
   Each lane's operations are those of the unbatched solve, whichever group
   it falls in: its answer does not depend on the other lanes. Without a warm
   start the same holds for the GPAD iterations: every lane runs the first
   100, the lanes still running finish in groups, so a generous ``max_iter``
   (2000 by default) costs only the lanes that need it.

Derivatives
-----------
``solve_qp`` is reverse-mode differentiable (``jax.grad``, ``jax.vjp``) in
``H``, ``g``, ``C``, ``lower`` and ``upper`` by implicit differentiation of
the KKT conditions at the returned solution, not by differentiating the
iterations (see :func:`_solve_bwd`). Only ``x`` carries a derivative:
``multipliers``, residuals and counters are treated as constants, and the
warm start and ``tol`` get zero cotangents (the solution does not depend on
them). The active set is frozen at the solution's, so the derivative is the
one of the QP on that active set: exact wherever the active set is locally
constant (strict complementarity), a one-sided derivative at a switch.

Everything has fixed shapes and uses ``jnp.where`` / ``lax.while_loop``, so the
solver is jit- and vmap-compatible and never raises inside traced code; the
dtype (float32 or float64) follows the inputs. The small factorisations are
written in plain jnp (no LAPACK custom calls), see :mod:`jaxquad.linalg`.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxquad import linalg
from jaxquad._pytree import all_batched, batched_like, pytree_dataclass

Array = jax.Array

__all__ = ["QPSolution", "box_and_rate_constraints", "solve_qp"]


@pytree_dataclass
class QPSolution:
    """Result of :func:`solve_qp` (all fields are arrays, batched under vmap).

    Attributes:
        x: ``(n,)`` primal solution.
        multipliers: ``(m,)`` signed multipliers ``y``: ``y_i > 0`` upper bound
            of row ``i`` active, ``y_i < 0`` lower bound active; the KKT
            stationarity condition is ``H x + g + C' y = 0``.
        primal_residual: scalar ``max_i max((C x - upper)_i, (lower - C x)_i, 0)``.
        dual_residual: scalar ``||H x + g + C' y||_inf``.
        gap: scalar ``|sum_i y_i (C x)_i - upper_i max(y_i, 0) - lower_i
            min(y_i, 0)|``, the duality gap (rows with ``y_i = 0`` contribute 0
            even where their bound is infinite).
        iterations: int32 scalar, GPAD iterations used.
        converged: bool scalar, the stopping criterion was met (by the
            iterations or by an accepted polish).
    """

    x: Array
    multipliers: Array
    primal_residual: Array
    dual_residual: Array
    gap: Array
    iterations: Array
    converged: Array


def box_and_rate_constraints(n_inputs: int, n_moves: int, dtype: Any = None) -> Array:
    """Constraint matrix of amplitude and rate limits on a stacked input sequence.

    The decision vector is ``x = [u_0, u_1, ..., u_{n_moves-1}]`` (each ``u_k``
    of length ``n_inputs``, stacked move by move). The rows are, in order:

    * ``n_inputs * n_moves`` amplitude rows: the identity (``u_k``);
    * ``n_inputs * n_moves`` rate rows: ``u_0`` (to be compared by the caller
      against the previous applied input, i.e. bounds ``u_prev +- du_max``),
      then ``u_1 - u_0``, ``u_2 - u_1``, ...

    Args:
        n_inputs: number of inputs per move.
        n_moves: number of moves (control horizon).
        dtype: floating dtype; default is JAX's default float (float64 when
            x64 is enabled, else float32).

    Returns:
        ``C`` of shape ``(2 * n_inputs * n_moves, n_inputs * n_moves)``.
    """
    dtype = jnp.result_type(float) if dtype is None else dtype
    nu = n_inputs * n_moves
    eye_in = jnp.eye(n_inputs, dtype=dtype)
    diff = jnp.eye(n_moves, dtype=dtype) - jnp.eye(n_moves, k=-1, dtype=dtype)
    return jnp.concatenate([jnp.eye(nu, dtype=dtype), jnp.kron(diff, eye_in)], axis=0)


# --------------------------------------------------------------------------
# Solver internals
# --------------------------------------------------------------------------


#: The stopping rule's round-off floor, in units of the dtype's eps (see :func:`_start` and
#: :func:`_criterion`).
_TOL_FLOOR = 64


def _lipschitz_bound(ms: Array, n_mat: Array, method: str, squarings: int) -> Array:
    """Guaranteed upper bound on ``lambda_max(ms)`` (``ms``, ``n_mat`` PSD).

    ``ms`` (m x m) and ``n_mat`` (n x n) share their non-zero spectrum.
    ``method`` is ``"gershgorin"``, ``"frobenius"``, ``"power"`` (the
    Frobenius norm of a power, see module docstring), ``"safe"`` (minimum of all
    of these) or ``"exact"`` (eigvalsh: a LAPACK call, for measurements only).
    """
    dtype = ms.dtype
    gersh = jnp.minimum(jnp.max(jnp.sum(jnp.abs(ms), axis=1)), jnp.max(jnp.sum(jnp.abs(n_mat), axis=1)))
    if method == "gershgorin":
        return gersh
    if method == "exact":
        return jnp.linalg.eigvalsh(n_mat)[-1]
    frob = jnp.sqrt(jnp.sum(n_mat * n_mat))
    if method == "frobenius":
        return frob
    # lambda_max(N) <= ||N^(2^k)||_F^(1 / 2^k). Renormalise after each squaring
    # so nothing under- or overflows in float32: with B_0 = N / c_0 and
    # B_j = B_{j-1}^2 / c_j (c_j the Frobenius norm of the square),
    # lambda(B_{j-1}) = sqrt(c_j lambda(B_j)) and lambda(B_k) <= ||B_k||_F = 1.
    tiny = jnp.finfo(dtype).tiny
    b = n_mat / jnp.maximum(frob, tiny)
    cs = []
    for _ in range(squarings):
        b2 = b @ b
        c = jnp.sqrt(jnp.sum(b2 * b2))
        cs.append(c)
        b = b2 / jnp.maximum(c, tiny)
    bound = jnp.ones((), dtype)
    for c in reversed(cs):
        bound = jnp.sqrt(c * bound)
    # Rounding in the squarings is relative to the largest eigenvalue (the
    # matrix is symmetric PSD), so a small relative margin keeps it an upper
    # bound in float32 too.
    power = frob * bound * (1 + 64 * jnp.finfo(dtype).eps)
    if method == "power":
        return power
    return jnp.minimum(jnp.minimum(gersh, frob), power)


def _fixed_point_residual(y, z, lo, up, lip, inv_d):
    """Unscaled ``||clip(z + L y, lo, up) - z||_inf`` (prox-gradient residual).

    For ``y_i = 0`` it is the violation of row ``i``; for ``y_i != 0`` it is
    ``|bound_i - z_i|`` (the active bound is met) or ``L |y_i|`` (the
    multiplier is small), whichever applies; it bounds the primal residual.
    """
    r = jnp.clip(z + lip * y, lo, up) - z
    return jnp.max(jnp.abs(r) * inv_d)


class _Scaled(NamedTuple):
    """Per-QP data in the scaled dual space (rows of C scaled by ``dscale``)."""

    ms: Array  # (m, m) scaled M = C_s H^{-1} C_s'
    q: Array  # (m,) C_s x(0)
    lo: Array  # (m,) scaled lower bounds
    up: Array  # (m,) scaled upper bounds
    lip: Array  # scalar, upper bound on lambda_max(ms)
    dscale: Array  # (m,) row scaling
    inv_d: Array  # (m,) 1 / dscale
    inv_d_bounded: Array  # (m,) 1 / dscale on rows with a finite bound, else 0
    floor: Array  # scalar, the stopping rule's round-off floor (see _criterion)
    x0: Array  # (n,) unconstrained minimiser
    hinv_ct: Array  # (n, m) H^{-1} C_s'


class _State(NamedTuple):
    rounds: Array  # outer rounds (GPAD chunk + polish attempt) done
    k: Array  # GPAD iterations done
    y: Array  # scaled multipliers
    y_prev: Array
    z: Array  # C_s x(y), while the lane iterates (a done lane does not read it)
    z_prev: Array
    t: Array  # FISTA momentum parameter
    done: Array
    polished: Array


def _prepare(H, g, C, lower, upper, *, scaling: bool, lipschitz: str, squarings: int) -> _Scaled:
    m, n = C.shape
    dtype = H.dtype
    eps = jnp.finfo(dtype).eps
    H = 0.5 * (H + H.T)
    rinv = linalg.solve_lower(linalg.cholesky(H), jnp.eye(n, dtype=dtype))  # R^{-1}, H = R R'
    x0 = -(rinv.T @ (rinv @ g))
    # B = C R^{-T} gives M = B B' (PSD by construction, better conditioned
    # than forming H^{-1} and then C H^{-1} C'). The products with 9 terms per entry are
    # linalg.matmul's broadcast multiply-adds; the rest stay dots, faster there (linalg's docstring).
    bt = linalg.matmul(rinv, C.T)  # (n, m) = B'
    dm = jnp.sum(bt * bt, axis=0)  # diag(M)
    if scaling:
        ok = dm > eps * jnp.max(dm)
        dscale = jnp.where(ok, lax.rsqrt(jnp.where(ok, dm, 1)), 1)
    else:
        dscale = jnp.ones((m,), dtype)
    bt = bt * dscale[None, :]
    ms = linalg.matmul(bt.T, bt)
    n_mat = bt @ bt.T  # (n x n), same non-zero spectrum as ms
    lip = _lipschitz_bound(ms, n_mat, lipschitz, squarings)
    lip = jnp.maximum(lip, jnp.sqrt(jnp.finfo(dtype).tiny))  # C = 0
    q = dscale * (C @ x0)
    inv_d_bounded = jnp.where(jnp.isfinite(lower) | jnp.isfinite(upper), 1 / dscale, 0)
    return _Scaled(
        ms=ms,
        q=q,
        lo=dscale * lower,  # +-inf stay +-inf: dscale is positive and finite
        up=dscale * upper,
        lip=lip,
        dscale=dscale,
        inv_d=1 / dscale,
        inv_d_bounded=inv_d_bounded,
        floor=_TOL_FLOOR * eps * (1 + jnp.max(jnp.abs(q) * inv_d_bounded)),
        x0=x0,
        hinv_ct=linalg.matmul(rinv.T, bt),
    )


def _criterion(d: _Scaled, y, z, tol):
    """The stopping rule (see :func:`solve_qp`), on scaled quantities."""
    res = _fixed_point_residual(y, z, d.lo, d.up, d.lip, d.inv_d)
    # Rows without any finite bound do not constrain anything; their |Cx|
    # must not inflate the scale. The floor: z = C x(y) = q - M y is a difference, so it carries
    # a rounding error of about eps (|q| + |M y|), not eps |z|. Where the unconstrained minimiser
    # lies far outside the bounds (|q| >> |z|, large multipliers) a float32 residual cannot get
    # below that: on paper-disturbance's saturated steps the exact active set's point has
    # residuals of 1.05-2.5 times tol (1 + max |z|), and 20,000 iterations get no lower.
    return res <= jnp.maximum(tol * (1 + jnp.max(jnp.abs(z) * d.inv_d_bounded)), d.floor)


class _PolishCarry(NamedTuple):
    """The polish between passes: the active-set guess and the first accepted point."""

    act_up: Array  # (m,) rows guessed active at their upper bound
    act_lo: Array  # (m,) ... at their lower bound
    best: Array  # (m,) the accepted scaled multipliers (the starting point until one is)
    accepted: Array  # bool scalar


def _polish_start(d: _Scaled, y) -> _PolishCarry:
    """The active-set guess of ``y``: rows with non-zero multipliers, side from the sign."""
    accepted = batched_like(jnp.zeros((), bool), y)  # (a constant carry: see _pytree.batched_like)
    return _PolishCarry((y > 0) & jnp.isfinite(d.up), (y < 0) & jnp.isfinite(d.lo), y, accepted)


def _first_active(act: Array, n: int) -> tuple[Array, Array, Array]:
    """The first ``k = min(n, m)`` of the ``m`` rows that ``act`` marks: ``rows`` (k,), the index
    of the ``i``-th active row in slot ``i``; ``valid`` (k,), the slots that hold one; ``pos``
    (m,), each row's place among the active rows.

    An equality-constrained QP in ``n`` variables has at most ``n`` independent active rows, so
    ``k`` slots hold every active set that can be a solution's; a guess with more rows than that
    is dependent, the rows after the ``k``-th get no multiplier, and the criterion judges the
    result like any other guess. The system is gathered by index, so it is exactly ``M_AA``
    (selection products ``S M S'`` give the same numbers, bit for bit, at ten times the
    arithmetic).
    """
    pos = jnp.cumsum(act.astype(jnp.int32)) - 1
    slots = jnp.arange(min(n, act.shape[0]), dtype=pos.dtype)
    hit = act[None, :] & (pos[None, :] == slots[:, None])
    rows = jnp.sum(jnp.where(hit, jnp.arange(act.shape[0])[None, :], 0), axis=1)
    return rows, slots <= pos[-1], pos


def _polish(d: _Scaled, carry: _PolishCarry, tol, passes: int, until_accepted: bool = False) -> _PolishCarry:
    """Active-set polish: ``passes`` more passes from ``carry`` (``until_accepted``: none after
    the first accepted one, which the passes after it would not change).

    Each pass solves the equality-constrained QP on the current guess of the
    active set A (rows at their bound, side from the sign), then, as in a
    primal-dual active-set step, drops rows of A whose multiplier came out
    with the wrong sign and adds inactive rows that came out violated. The
    first pass whose result meets the stopping criterion is kept.
    """
    dtype = carry.best.dtype
    # Dependent active rows (e.g. an amplitude row and the first rate row of
    # the same input, both e_j) make M_AA singular; a pivot floor keeps the
    # Cholesky finite (ms has a unit diagonal when scaled, so the floor is
    # relative). It only acts on (near-)dependent rows, so there is no
    # refinement step: one step changes nothing in float64 and solves
    # only 0.2% more ill-conditioned instances in float32.
    floor = 1e-10 if dtype == jnp.float64 else 16 * jnp.finfo(dtype).eps

    def one_pass(_, carry: _PolishCarry) -> _PolishCarry:
        act_up, act_lo, best, accepted = carry
        act = act_up | act_lo
        bnd = jnp.where(act_up, d.up, jnp.where(act_lo, d.lo, 0))
        # M_AA y_A = q_A - b_A and y = 0 off A, on the first n active rows gathered into fixed
        # shape (n, not m: 9 of the MPC's 18 rows) as K = M[rows, rows] + diag(empty slots).
        rows, valid, pos = _first_active(act, d.x0.shape[0])
        k = rows.shape[0]
        both = valid[:, None] & valid[None, :]
        kmat = jnp.where(both, d.ms[rows[:, None], rows], 0) + jnp.diag((~valid).astype(dtype))
        r = linalg.cholesky(kmat, floor)
        y_slots = linalg.solve_upper_t(r, linalg.solve_lower(r, jnp.where(valid, (d.q - bnd)[rows], 0)))
        yp = jnp.where(act & (pos < k), y_slots[jnp.clip(pos, 0, k - 1)], 0)
        zp = d.q - d.ms @ yp
        # Wrong-signed multipliers are zeroed; if they were significant the
        # criterion below rejects the result.
        yc = jnp.where(act_up, jnp.maximum(yp, 0), jnp.where(act_lo, jnp.minimum(yp, 0), 0))
        zc = d.q - d.ms @ yc
        ok = jnp.all(jnp.isfinite(yc)) & _criterion(d, yc, zc, tol) & ~accepted
        free = ~act
        return _PolishCarry(
            (act_up & (yp > 0)) | (free & (zp > d.up)),
            (act_lo & (yp < 0)) | (free & (zp < d.lo)),
            jnp.where(ok, yc, best),
            accepted | ok,
        )

    if not until_accepted:
        return lax.fori_loop(0, passes, one_pass, carry)
    i0 = batched_like(jnp.zeros((), jnp.int32), carry.best)
    return lax.while_loop(
        lambda c: (c[0] < passes) & ~c[1].accepted, lambda c: (c[0] + 1, one_pass(c[0], c[1])), (i0, carry)
    )[1]


class _Options(NamedTuple):
    """The static options of :func:`solve_qp` (hashable: one compiled solver per value)."""

    max_iter: int
    polish: bool
    polish_passes: int
    polish_every: int
    check_every: int
    scaling: bool
    restart: bool
    lipschitz: str
    squarings: int
    batch_tail: int


def _start(H, g, C, lower, upper, warm_start, tol, o: _Options):
    """Scaled data, the effective tolerance and the state before any polish or iteration."""
    dtype = H.dtype
    m = C.shape[0]
    # Below ~64 eps the fixed-point residual of ill-conditioned instances sits
    # on its round-off floor (in float32 it stagnates at 2e-6 to 3e-5
    # relative), so a smaller tolerance would only burn max_iter.
    tol = jnp.maximum(jnp.asarray(tol, dtype), _TOL_FLOOR * jnp.finfo(dtype).eps)
    d = _prepare(H, g, C, lower, upper, scaling=o.scaling, lipschitz=o.lipschitz, squarings=o.squarings)
    if warm_start is None:
        y0 = jnp.zeros((m,), dtype)
    else:
        y0 = jnp.asarray(warm_start, dtype) * d.inv_d
        y0 = jnp.where(jnp.isfinite(y0), y0, 0)
    z0 = d.q - d.ms @ y0
    zero_i = jnp.zeros((), jnp.int32)
    done0 = _criterion(d, y0, z0, tol)
    state0 = _State(zero_i, zero_i, y0, y0, z0, z0, jnp.ones((), dtype), done0, jnp.zeros((), bool))
    state0 = batched_like(state0, y0)  # the loops' counters batched from the start (_pytree)
    return d, tol, state0


def _accept(d: _Scaled, s: _State, polish: _PolishCarry) -> _State:
    """The state with the polish's point taken where it was accepted. Its ``z`` is left as it
    was: only the GPAD iterations read ``z``, and a lane the polish solved is done, so it runs
    none (an 18 x 18 product per lane less, and the same numbers)."""
    acc = polish.accepted & ~s.polished
    return s._replace(
        y=jnp.where(acc, polish.best, s.y),
        done=s.done | acc,
        polished=s.polished | acc,
    )


def _iterate(d: _Scaled, s: _State, tol, o: _Options, stop) -> _State:
    """GPAD iterations from ``s`` until the stopping rule holds or ``stop`` iterations are done.

    The stopping rule is tested every ``o.check_every`` iterations counted from 0, so a run
    split at a multiple of ``check_every`` (as the batched cold start does) is the same run.
    """
    inv_l = 1 / d.lip
    lo_l, up_l = d.lo * inv_l, d.up * inv_l
    check_every = o.check_every

    # z tracks C_s x(y) = q - M_s y; by linearity C_s x(w) is the same
    # extrapolation of z, so one matrix-vector product per iteration gives
    # both the gradient at w (next step) and the residual at y+ (stopping).
    def substep(s: _State, check: bool) -> _State:
        t_next = 0.5 * (1 + jnp.sqrt(1 + 4 * s.t * s.t))
        beta = (s.t - 1) / t_next
        w = s.y + beta * (s.y - s.y_prev)
        zw = s.z + beta * (s.z - s.z_prev)
        v = w + zw * inv_l
        y_new = v - jnp.clip(v, lo_l, up_l)
        z_new = d.q - d.ms @ y_new
        if o.restart:
            t_next = jnp.where(jnp.dot(w - y_new, y_new - s.y) > 0, jnp.ones_like(t_next), t_next)
        done = _criterion(d, y_new, z_new, tol) if check else s.done
        return s._replace(k=s.k + 1, y=y_new, y_prev=s.y, z=z_new, z_prev=s.z, t=t_next, done=done)

    def block(s: _State) -> _State:
        # The stopping test runs every check_every iterations only: under vmap
        # each loop trip also pays a select per carried array. The unchecked
        # iterations as a loop, not unrolled: one copy of their code, which
        # compiles in less time and runs as fast (docs/performance.md).
        s = lax.fori_loop(0, check_every - 1, lambda i, s: substep(s, check=False), s)
        return substep(s, check=True)

    s = lax.while_loop(lambda s: (s.k + check_every <= stop) & ~s.done, block, s)
    if check_every > 1:
        s = lax.while_loop(lambda s: (s.k < stop) & ~s.done, lambda s: substep(s, True), s)
    return s


def _final_polish(d: _Scaled, s: _State, tol, o: _Options, until_accepted: bool = False) -> _State:
    """The polish that ends a round: also of lanes that met the GPAD criterion, whose polished
    point is exact where the active set is right. (The cond only saves work unbatched; under
    vmap both branches run.)"""
    carry = lax.cond(
        s.polished,
        lambda y: _PolishCarry(y > 0, y < 0, y, jnp.zeros((), bool)),
        lambda y: _polish(d, _polish_start(d, y), tol, o.polish_passes, until_accepted),
        s.y,
    )
    return _accept(d, s, carry)


def _rounds(
    d: _Scaled, s: _State, tol, o: _Options, first: int | None = None, until_accepted: bool = False
) -> _State:
    """GPAD iterations in rounds, each ended by a polish attempt, until converged or max_iter.
    Round 0 runs ``first`` iterations (0: a polish of the starting point alone), the others
    ``polish_every`` (or all up to ``max_iter``)."""
    chunk = o.polish_every if (o.polish and 0 < o.polish_every < o.max_iter) else o.max_iter
    first = chunk if first is None else first

    def outer_cond(s: _State):
        # Round 0 always runs, so that lanes done at entry are polished too.
        return ((s.k < o.max_iter) & ~s.done) | (s.rounds == 0)

    def outer_body(s: _State) -> _State:
        # Where round 0 is like the others (the batched rule's rounds, a cold start) the budget is
        # a constant, not a select: those programs need no per-round choice.
        budget = first if first == chunk else jnp.where(s.rounds == 0, first, chunk)
        s = _iterate(d, s, tol, o, jnp.minimum(s.k + budget, o.max_iter))
        if o.polish:
            s = _final_polish(d, s, tol, o, until_accepted)
        return s._replace(rounds=s.rounds + 1)

    return lax.while_loop(outer_cond, outer_body, s)


def _later_rounds(d: _Scaled, s: _State, tol, o: _Options) -> _State:
    """The GPAD rounds after round 0."""
    return _rounds(d, s._replace(rounds=batched_like(jnp.ones((), jnp.int32), s.y)), tol, o)


def _result(H, g, C, lower, upper, d: _Scaled, s: _State) -> QPSolution:
    x = d.x0 - d.hinv_ct @ s.y
    y = d.dscale * s.y
    dtype = x.dtype
    # Reported residuals, on the unscaled data.
    cx = C @ x
    prim = jnp.maximum(jnp.maximum(jnp.max(cx - upper), jnp.max(lower - cx)), jnp.zeros((), dtype))
    dual = jnp.max(jnp.abs(H @ x + g + C.T @ y))
    # Rows with y_i = 0 contribute 0 whatever their bound (0 * inf is NaN).
    gap_terms = jnp.where(y > 0, y * (cx - jnp.where(y > 0, upper, 0)), 0) + jnp.where(
        y < 0, y * (cx - jnp.where(y < 0, lower, 0)), 0
    )
    return QPSolution(
        x=x,
        multipliers=y,
        primal_residual=prim,
        dual_residual=dual,
        gap=jnp.abs(jnp.sum(gap_terms)),
        iterations=s.k,
        converged=s.done,
    )


# Without a warm start, the iterations every lane of a batch runs before the tail takes over. On
# random MPC-shaped QPs with cond(H) 30-500 a lane needs 77 iterations on average and at most 530
# (float64); 50, 100 and 200 cost the same within the machine's noise, all well below the plain
# vmap at max_iter 2000 (benchmarks/bench_qp_cold.py); after 100 about a quarter of the lanes are
# still running, after 200 3%. 100 is the middle of that range.
_COLD_SHARED_ITERATIONS = 100


def _solve_one(H, g, C, lower, upper, warm_start, tol, o: _Options) -> QPSolution:
    """One QP. With a warm start and the polish, round 0 is a polish of the warm start alone (no
    iterations), which usually solves the QP: its passes stop at the first accepted one, and the
    later rounds do not run (unbatched: under vmap every lane would run as long as the slowest,
    which is why the batched rule below exists). Round 0 is the rounds' own polish code, not a
    copy of it: one copy less to compile."""
    d, tol, s = _start(H, g, C, lower, upper, warm_start, tol, o)
    s = _rounds(d, s, tol, o, first=0 if o.polish and warm_start is not None else None, until_accepted=True)
    return _result(H, g, C, lower, upper, d, s)


def _batched_result(H, g, C, lower, upper, d: _Scaled, s: _State):
    """A ``custom_vmap`` rule's return: every lane's :class:`QPSolution`, all of it batched."""
    sol = jax.vmap(_result)(H, g, C, lower, upper, d, s)
    return sol, jax.tree_util.tree_map(lambda _: True, sol)


def _solve_batch(axis_size, in_batched, H, g, C, lower, upper, warm_start, tol, o: _Options):
    """The batched solve: every lane's setup and the polish passes of its warm start, then the
    lanes those passes did not solve, in groups of at least ``o.batch_tail`` (see
    :func:`_in_groups`).

    Under a plain vmap the GPAD iterations and the final polish would run for every lane as long
    as the slowest lane needs them: on DO-AFMPC's closed-loop QPs the first pass solves about 75%
    of them and the second most of the rest (5% need iterations), so most of that work would be
    discarded. The second pass runs for every lane (wasted where the first one is accepted)
    because in groups it costs more on the recorded closed-loop QPs of benchmarks/bench_qp.py.
    Each lane's numbers come from the same per-lane operations as :func:`_solve_one`, whichever
    group it falls in, so they do not depend on the other lanes of the batch.
    """
    H, g, C, lower, upper, warm_start, tol = all_batched(
        axis_size, in_batched, H, g, C, lower, upper, warm_start, tol
    )
    d, tol, s = jax.vmap(lambda *a: _start(*a, o))(H, g, C, lower, upper, warm_start, tol)
    # All of round 0's passes for every lane: per lane the same operations as round 0 of the
    # unbatched solve, which stops after the first accepted pass (a pass after it changes nothing
    # that _accept takes); a fixed count of passes in one loop, since under vmap a loop would run
    # until the last lane's acceptance anyway, and one copy of the pass code, which compiles in
    # less time than a first pass and then the others (benchmarks/bench_compile.py, qp-batched).
    polish = jax.vmap(lambda d, y, t: _polish(d, _polish_start(d, y), t, o.polish_passes))(d, s.y, tol)
    s = jax.vmap(_accept)(d, s, polish)
    rest = jax.vmap(lambda d, s, t: _later_rounds(d, s, t, o))
    s = _in_groups(rest, (d, s, tol), ~s.polished, s, o.batch_tail)
    return _batched_result(H, g, C, lower, upper, d, s)


def _cold_shared(o: _Options) -> int:
    """Iterations every lane of a batched cold start runs before the tail takes over: a multiple
    of ``check_every`` (so the split run is the same run), at most ``max_iter``."""
    return min(o.max_iter, -(-_COLD_SHARED_ITERATIONS // o.check_every) * o.check_every)


def _solve_cold_batch(axis_size, in_batched, H, g, C, lower, upper, tol, o: _Options):
    """The batched cold start: every lane's setup and first ``_cold_shared(o)`` GPAD
    iterations, then the lanes still running, in groups, up to ``max_iter``; then every lane's
    polish. The same per-lane operations as :func:`_solve_one` without a warm start."""
    H, g, C, lower, upper, tol = all_batched(axis_size, in_batched, H, g, C, lower, upper, tol)
    d, tol, s = jax.vmap(lambda *a: _start(*a[:5], None, a[5], o))(H, g, C, lower, upper, tol)
    s = jax.vmap(lambda d, s, t: _iterate(d, s, t, o, _cold_shared(o)))(d, s, tol)
    rest = jax.vmap(lambda d, s, t: _iterate(d, s, t, o, o.max_iter))
    s = _in_groups(rest, (d, s, tol), ~s.done & (s.k < o.max_iter), s, o.batch_tail)
    if o.polish:
        s = jax.vmap(lambda d, s, t: _final_polish(d, s, t, o))(d, s, tol)
    return _batched_result(H, g, C, lower, upper, d, s)


def _in_groups(fn, operands, todo: Array, out, width: int):
    """``out`` with ``fn(operands)`` written at the lanes where ``todo``, computed ``width`` lanes
    at a time (fixed shapes: gather ``width`` lanes, solve, scatter back)."""
    n = todo.shape[0]
    # At least an eighth of the batch per group: on wide batches (thousands of lanes) groups of a
    # few lanes would make the loop's trips, not the lanes, the cost.
    width = min(n, max(width, -(-n // 8)))
    n_todo = jnp.sum(todo, dtype=jnp.int32)
    order = jnp.argsort(~todo, stable=True)  # the lanes to do first, in lane order

    def group(carry):
        i, out = carry
        # The last group may overlap the one before; its lanes are written once, by the group
        # that owns their position.
        start = jnp.minimum(i * width, n - width)
        pos = start + jnp.arange(width, dtype=jnp.int32)
        lanes = lax.dynamic_slice(order, (start,), (width,))
        new = fn(*jax.tree_util.tree_map(lambda a: a[lanes], operands))
        write = (pos >= i * width) & (pos < n_todo)

        def scatter(a, b):
            keep = write.reshape((width,) + (1,) * (b.ndim - 1))
            return a.at[lanes].set(jnp.where(keep, b, a[lanes]))

        return i + 1, jax.tree_util.tree_map(scatter, out, new)

    _, out = lax.while_loop(lambda c: c[0] * width < n_todo, group, (jnp.zeros((), jnp.int32), out))
    return out


@functools.cache
def _solver(o: _Options):
    """The solver for one set of options; with a warm start, the polish and ``batch_tail > 0``
    its vmap is :func:`_solve_batch`."""
    if not (o.polish and o.batch_tail > 0):
        return lambda *a: _solve_one(*a, o)

    @jax.custom_batching.custom_vmap
    def solve(H, g, C, lower, upper, warm_start, tol):
        return _solve_one(H, g, C, lower, upper, warm_start, tol, o)

    solve.def_vmap(functools.partial(_solve_batch, o=o))
    return solve


@functools.cache
def _cold_solver(o: _Options):
    """The solver without a warm start; with ``batch_tail > 0`` and rounds that end only at
    ``max_iter`` (``polish_every`` off), its vmap is :func:`_solve_cold_batch`."""
    if not (o.batch_tail > 0 and _cold_shared(o) < o.max_iter) or (
        o.polish and 0 < o.polish_every < o.max_iter
    ):
        return lambda *a: _solve_one(*a[:5], None, a[5], o)

    @jax.custom_batching.custom_vmap
    def solve(H, g, C, lower, upper, tol):
        return _solve_one(H, g, C, lower, upper, None, tol, o)

    solve.def_vmap(functools.partial(_solve_cold_batch, o=o))
    return solve


def _solve(H, g, C, lower, upper, warm_start, tol, o: _Options) -> QPSolution:
    if warm_start is None:
        return _cold_solver(o)(H, g, C, lower, upper, tol)
    return _solver(o)(H, g, C, lower, upper, warm_start, tol)


# --------------------------------------------------------------------------
# Implicit differentiation
# --------------------------------------------------------------------------


@functools.partial(jax.custom_vjp, nondiff_argnums=(7,))
def _solve_diff(H, g, C, lower, upper, warm_start, tol, options: _Options) -> QPSolution:
    return _solve(H, g, C, lower, upper, warm_start, tol, options)


def _solve_fwd(H, g, C, lower, upper, warm_start, tol, options):
    sol = _solve(H, g, C, lower, upper, warm_start, tol, options)
    return sol, (H, C, lower, upper, sol.x, sol.multipliers, warm_start, tol)


def _solve_bwd(options, res, ct: QPSolution):
    """VJP of x* from the KKT system on the solution's active set A.

    With b_A the active bounds (upper where y > 0, lower where y < 0), the
    solution satisfies H x + g + C' y = 0 and C_A x = b_A. Differentiating,
    the adjoint (v, w) of a cotangent xbar solves

        H v + C_A' w = xbar,   C_A v = 0,

    and then gbar = -v, Hbar = -sym(v x'), Cbar = -(y v' + w x'),
    bbar_A = w. It is solved range-space style, like the polish:
    S w = C_A H^{-1} xbar with S = C_A H^{-1} C_A' (masked to fixed shape,
    Jacobi-scaled, pivots floored for dependent active rows), then
    v = H^{-1} (xbar - C_A' w).
    """
    H, C, lower, upper, x, y, warm_start, tol = res
    xbar = ct.x
    dtype = x.dtype
    m, n = C.shape
    Hs = 0.5 * (H + H.T)
    rinv = linalg.solve_lower(linalg.cholesky(Hs), jnp.eye(n, dtype=dtype))  # R^{-1}, H = R R'
    bt = rinv @ C.T  # (n, m): M = bt' bt = C H^{-1} C'
    act_up = (y > 0) & jnp.isfinite(upper)
    act_lo = (y < 0) & jnp.isfinite(lower)
    af = (act_up | act_lo).astype(dtype)
    dm = jnp.sum(bt * bt, axis=0)
    eps = jnp.finfo(dtype).eps
    ok = dm > eps * jnp.maximum(jnp.max(dm), jnp.finfo(dtype).tiny)
    dscale = jnp.where(ok, lax.rsqrt(jnp.where(ok, dm, 1)), 1)
    bts = bt * dscale[None, :]
    ms = bts.T @ bts
    kmat = af[:, None] * ms * af[None, :] + jnp.diag(1 - af)
    floor = 1e-10 if dtype == jnp.float64 else 16 * eps
    r = linalg.cholesky(kmat, floor)
    hinv_xbar = rinv.T @ (rinv @ xbar)
    rhs = af * dscale * (C @ hinv_xbar)
    w = af * dscale * linalg.solve_upper_t(r, linalg.solve_lower(r, rhs))
    v = hinv_xbar - rinv.T @ (rinv @ (C.T @ w))
    gbar = -v
    hbar = -0.5 * (jnp.outer(v, x) + jnp.outer(x, v))
    cbar = -(jnp.outer(y, v) + jnp.outer(w, x))
    ubar = jnp.where(act_up, w, 0)
    lbar = jnp.where(act_lo, w, 0)
    ws_bar = None if warm_start is None else jnp.zeros_like(warm_start)
    return hbar, gbar, cbar, lbar, ubar, ws_bar, jnp.zeros_like(tol)


_solve_diff.defvjp(_solve_fwd, _solve_bwd)


@functools.partial(
    jax.jit,
    static_argnames=(
        "max_iter",
        "polish",
        "polish_passes",
        "polish_every",
        "check_every",
        "scaling",
        "restart",
        "lipschitz",
        "squarings",
        "batch_tail",
    ),
)
def solve_qp(
    H: Array,
    g: Array,
    C: Array,
    lower: Array,
    upper: Array,
    *,
    warm_start: Array | None = None,
    max_iter: int = 2000,
    tol: float | Array = 1e-6,
    polish: bool = True,
    polish_passes: int = 2,
    polish_every: int = 0,
    check_every: int = 5,
    scaling: bool = True,
    restart: bool = True,
    lipschitz: str = "safe",
    squarings: int = 3,
    batch_tail: int = 8,
) -> QPSolution:
    """Solve ``min 1/2 x'Hx + g'x  s.t.  lower <= C x <= upper`` by GPAD.

    Jit-compiled (all options but ``warm_start`` and ``tol`` are static);
    traceable inside ``jit``/``vmap``/``scan``. To vmap, bind the options
    first, e.g. ``jax.vmap(functools.partial(solve_qp, max_iter=100))``; to
    vmap a warm start, wrap it in a lambda that passes it by keyword.

    Stopping rule: at each check the iterate ``y`` (with ``z = C x(y)``) has
    the fixed-point residual ``r = clip(z + L y, lower, upper) - z`` (computed
    on scaled rows, measured in constraint units), and the loop stops when
    ``||r||_inf <= max(tol * (1 + max |C x|), 64 eps (1 + max |C x0|))``,
    the maxima over rows with a finite bound, ``x0 = -H^{-1} g`` the
    unconstrained minimiser and ``eps`` the dtype's. ``||r||_inf`` bounds the
    primal residual, and a row with ``y_i != 0`` has either ``C x`` within
    ``||r||_inf`` of its active bound or a multiplier below ``||r||_inf / L``
    (epsilon-complementarity); stationarity holds by construction
    (``x = x(y)``). It stops at ``max_iter`` otherwise. ``tol`` is floored at
    ``64 eps``. The second term is the round-off floor of ``C x``, which is
    computed as ``C x0 - C H^{-1} C' y``: where the unconstrained minimiser lies
    far outside the bounds the two terms are large and nearly cancel, and a
    float32 residual cannot get much below ``eps |C x0|`` (in float64 the term
    is some 1e-14 and never decides).

    Args:
        H: ``(n, n)`` symmetric positive definite Hessian (its symmetric part
            is used).
        g: ``(n,)`` linear term.
        C: ``(m, n)`` constraint matrix.
        lower: ``(m,)`` lower bounds, ``-inf`` allowed.
        upper: ``(m,)`` upper bounds, ``+inf`` allowed.
        warm_start: ``(m,)`` initial multipliers (e.g. the previous solution's
            ``multipliers``, shifted), or None for zeros. With ``polish``, the
            active set it implies is tried first.
        max_iter: iteration cap. The default 2000 solves every one of the random MPC-shaped QPs
            with cond(H) up to 500 of the tests (the slowest about 600 iterations; 0.1-0.4% of
            them stop unconverged at 200); under ``vmap`` only the lanes that need it pay.
        tol: relative tolerance of the stopping rule (may be traced).
        polish: polish with the active set of the final iterate; accepted
            only if it meets the stopping rule.
        polish_passes: equality solves per polish (the second corrects the
            active-set guess once).
        polish_every: if > 0, also try the polish every that many iterations
            and stop when it is accepted (fewer iterations, but each attempt
            costs a factorisation; under vmap it did not pay off).
        check_every: iterations between two evaluations of the stopping rule.
        scaling: Jacobi scaling of the dual (for ablations).
        restart: adaptive momentum restart (for ablations).
        lipschitz: bound on ``L``: ``"safe"`` (default: min of the others),
            ``"gershgorin"``, ``"frobenius"``, ``"power"``, or ``"exact"``
            (LAPACK eigvalsh, for measurements only).
        squarings: squarings in the ``"power"`` bound.
        batch_tail: under ``vmap``, with a warm start and the polish, the lanes that the
            polish passes of the warm start do not solve are solved in groups of this many lanes
            (or an eighth of the batch, if more), so the rest of the batch does not wait for them;
            without a warm start (and ``polish_every=0``), the lanes still running after 100
            iterations (0: every lane runs the whole solve for as long as the slowest one, the
            plain ``vmap``). It changes the cost, not the answer.

    Returns:
        :class:`QPSolution`, dtype following the inputs; ``iterations`` counts
        GPAD iterations (in steps of ``check_every``), ``converged`` says the
        stopping rule was met by the iterations or by an accepted polish.
    """
    # Static options only: these checks run once at trace time.
    if lipschitz not in ("safe", "gershgorin", "frobenius", "power", "exact"):
        raise ValueError(f"unknown lipschitz bound {lipschitz!r}")
    if min(max_iter, polish_every, squarings, batch_tail) < 0 or check_every < 1 or polish_passes < 1:
        raise ValueError(
            "need max_iter, polish_every, squarings, batch_tail >= 0, check_every >= 1 and polish_passes >= 1"
        )
    dtype = jnp.result_type(H, g, C, lower, upper, 1.0)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    H, g, C, lower, upper = (jnp.asarray(a, dtype) for a in (H, g, C, lower, upper))
    options = _Options(
        max_iter,
        polish,
        polish_passes,
        polish_every,
        check_every,
        scaling,
        restart,
        lipschitz,
        squarings,
        batch_tail,
    )
    return _solve_diff(H, g, C, lower, upper, warm_start, jnp.asarray(tol, dtype), options)
