"""Tests of jaxquad.qp (GPAD dense QP solver) against DAQP, an independent solver.

DAQP's multipliers ``info["lam"]`` use the same convention as ours, checked
empirically (min 1/2 x^2 - 2x, x <= 1 gives lam = +1 at the upper bound;
x >= -1 with +2x gives lam = -1): ``H x + g + C' lam = 0``, ``lam_i > 0`` at
the upper bound, ``< 0`` at the lower one. ``qp_reference.daqp_solve`` maps
infinite bounds to +-1e30 for DAQP.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_instances import BATCH, N, conditioned_instances, mpc_instances, saturated_instances
from qp_reference import daqp_solve

from jaxquad.qp import QPSolution, box_and_rate_constraints, solve_qp

ATOL_COND = {jnp.float64: 1e-5, jnp.float32: 1e-4}

# One worker runs the module: its module fixtures and programs are built once, not once per worker.
pytestmark = pytest.mark.xdist_group("qp")

# One compiled program per dtype, calling convention and lane count, shared by the tests: a test
# whose lane count is incidental solves the module's whole families (2,000 or 1,000 lanes).
batched = jax.jit(jax.vmap(solve_qp))
batched_warm = jax.jit(jax.vmap(lambda H, g, C, lo, up, w: solve_qp(H, g, C, lo, up, warm_start=w)))


# --------------------------------------------------------------------------
# Instances and the reusable DAQP comparison
# --------------------------------------------------------------------------


def assert_matches_daqp(H, g, C, lower, upper, sol, atol, *, y_atol=None):
    """Assert that ``sol`` (one QP or a batch) is DAQP's solution; return statistics.

    Checks, per instance, with ``s_x = 1 + ||x_daqp||_inf``:

    * ``||x - x_daqp||_inf <= atol * s_x`` (x is unique: H is positive definite);
    * our multipliers are a valid KKT certificate on their own: stationarity
      ``||H x + g + C'y||_inf <= y_atol * (1 + ||g||_inf + ||C'y||_inf)``,
      feasibility ``<= atol * (1 + ||Cx||_inf)`` and, row by row,
      ``|y_i| * slack_i <= y_atol * s_y * s_x`` (slack at the bound of y's sign);
    * where the multipliers are unique (the rows active at DAQP's x, slack <=
      1e-7, are linearly independent), ``||y - y_daqp||_inf <= y_atol * s_y``,
      ``s_y = 1 + ||y_daqp||_inf``. Where they are not (e.g. u_0 and u_2 at
      the same amplitude limit with u_1 one rate step away: four active rows
      on three variables) any valid certificate is accepted.

    Args:
        H, g, C, lower, upper: the problem(s), shapes as for ``solve_qp``,
            optionally with one leading batch axis.
        sol: the :class:`QPSolution` (batched like the problem).
        atol: tolerance on x (and feasibility), relative to ``s_x``.
        y_atol: tolerance on the multipliers, default ``10 * atol``.

    Returns:
        dict with ``x_errs`` (per instance) and ``x_err`` (max) relative x errors, ``y_err`` (max relative
        multiplier error where unique), ``active_agreement`` (fraction of
        instances whose active sets, |y| > 1e-6 s_y with sign, agree with
        DAQP's; over the instances with unique multipliers),
        ``frac_active`` (fraction of instances with an active constraint in
        DAQP's solution), ``n_degenerate`` and ``n``.
    """
    y_atol = 10 * atol if y_atol is None else y_atol
    H, g, C, lower, upper = (np.asarray(a, np.float64) for a in (H, g, C, lower, upper))
    x, y = np.asarray(sol.x, np.float64), np.asarray(sol.multipliers, np.float64)
    if H.ndim == 2:
        H, g, C, lower, upper, x, y = (a[None] for a in (H, g, C, lower, upper, x, y))
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(y)), "non-finite solution"
    x_err, y_err, agree, active, degenerate = [], [], [], [], []
    for b in range(H.shape[0]):
        x_ref, y_ref = daqp_solve(H[b], g[b], C[b], lower[b], upper[b])
        s_x, s_y = 1 + np.abs(x_ref).max(), 1 + np.abs(y_ref).max()
        ex = np.abs(x[b] - x_ref).max() / s_x
        assert ex <= atol, f"instance {b}: x error {ex:.3g} > {atol:.3g}"
        x_err.append(ex)

        cx = C[b] @ x[b]
        viol = max(0.0, np.max(cx - upper[b]), np.max(lower[b] - cx))
        assert viol <= atol * (1 + np.abs(cx).max()), f"instance {b}: infeasible by {viol:.3g}"
        cty = C[b].T @ y[b]
        stat = np.abs(H[b] @ x[b] + g[b] + cty).max()
        assert stat <= y_atol * (1 + np.abs(g[b]).max() + np.abs(cty).max()), (
            f"instance {b}: stationarity {stat:.3g}"
        )
        with np.errstate(invalid="ignore"):
            slack = np.where(y[b] > 0, upper[b] - cx, np.where(y[b] < 0, cx - lower[b], 0.0))
        comp = np.abs(y[b]) * np.abs(np.nan_to_num(slack, posinf=0.0))
        assert np.all(np.isfinite(slack[y[b] != 0])), f"instance {b}: multiplier on an infinite bound"
        assert comp.max() <= y_atol * s_y * s_x, f"instance {b}: complementarity {comp.max():.3g}"

        cx_ref = C[b] @ x_ref
        tight = (np.abs(upper[b] - cx_ref) <= 1e-7) | (np.abs(cx_ref - lower[b]) <= 1e-7)
        unique = np.linalg.matrix_rank(C[b][tight], tol=1e-9) == tight.sum() if tight.any() else True
        degenerate.append(not unique)
        active.append(bool(np.any(np.abs(y_ref) > 1e-9)))
        if unique:
            ey = np.abs(y[b] - y_ref).max() / s_y
            assert ey <= y_atol, f"instance {b}: multiplier error {ey:.3g} > {y_atol:.3g}"
            y_err.append(ey)
            thr = 1e-6 * s_y
            agree.append(
                np.array_equal(np.sign(y[b]) * (np.abs(y[b]) > thr), np.sign(y_ref) * (np.abs(y_ref) > thr))
            )
    return {
        "x_errs": np.asarray(x_err),
        "x_err": float(np.max(x_err)),
        "y_err": float(np.max(y_err)) if y_err else 0.0,
        "active_agreement": float(np.mean(agree)) if agree else 1.0,
        "frac_active": float(np.mean(active)),
        "n_degenerate": int(np.sum(degenerate)),
        "n": int(H.shape[0]),
    }


@pytest.fixture(scope="module")
def instances():
    return mpc_instances(seed=0)


@pytest.fixture(scope="module", params=[jnp.float64, jnp.float32], ids=["f64", "f32"])
def solved(request, instances):
    dtype = request.param
    sol = batched(*(jnp.asarray(a, dtype) for a in instances))
    return dtype, sol


# --------------------------------------------------------------------------
# Accuracy against DAQP
# --------------------------------------------------------------------------


@pytest.mark.quick
def test_box_and_rate_constraints():
    C = box_and_rate_constraints(3, 3, dtype=jnp.float32)
    assert C.shape == (18, 9) and C.dtype == jnp.float32
    u = np.arange(9.0) ** 2
    cu = np.asarray(box_and_rate_constraints(3, 3, dtype=jnp.float64)) @ u
    np.testing.assert_array_equal(cu[:9], u)
    np.testing.assert_array_equal(cu[9:12], u[:3])  # first move, vs u_prev outside
    np.testing.assert_array_equal(cu[12:], u[3:] - u[:-3])
    assert box_and_rate_constraints(2, 4).shape == (16, 8)


@pytest.mark.quick
def test_matches_daqp(solved, instances):
    """Thousands of MPC-shaped QPs, vmapped, against DAQP one by one.

    float64: the polish makes the answer exact up to round-off of a 9x9
    system with cond(H) < 10 (~1e-15, measured); an unpolished lane would
    still meet the GPAD stopping rule, tol = 1e-6 relative, which bounds its
    error at a few 1e-6: assert 1e-5 for all and ~round-off for 99.5%.
    float32: eps 6e-8 x cond(H) < 10 x |x| ~ 1 gives ~1e-6 (measured max
    4.4e-7 relative); assert 1e-5. Multipliers are 10x looser by default.
    """
    dtype, sol = solved
    assert sol.x.dtype == dtype and sol.multipliers.dtype == dtype
    assert sol.iterations.dtype == jnp.int32 and sol.converged.dtype == jnp.bool_
    stats = assert_matches_daqp(*instances, sol, atol=1e-5)
    # The test means something only if many instances hit their limits.
    assert stats["frac_active"] >= 0.3, stats
    assert stats["active_agreement"] >= 0.995, stats
    assert bool(np.all(sol.converged))
    exact = 1e-12 if dtype == jnp.float64 else 2e-6
    assert np.mean(stats["x_errs"] <= exact) >= 0.995, np.quantile(stats["x_errs"], [0.5, 0.99, 1])
    it = np.asarray(sol.iterations)
    print(
        f"\n{dtype.__name__}: x_err {stats['x_err']:.2g} y_err {stats['y_err']:.2g} "
        f"active agreement {stats['active_agreement']:.4f} frac active {stats['frac_active']:.3f} "
        f"degenerate {stats['n_degenerate']}/{stats['n']}; iterations median {np.median(it)} max {it.max()}"
    )


@pytest.mark.quick
def test_reported_residuals(solved, instances):
    """primal_residual, dual_residual and gap are what their docstrings say."""
    dtype, sol = solved
    H, g, C, lo, up = instances
    x, y = np.asarray(sol.x, np.float64), np.asarray(sol.multipliers, np.float64)
    cx = np.einsum("bij,bj->bi", C, x)
    prim = np.maximum(np.maximum(cx - up, lo - cx).max(1), 0)
    dual = np.abs(np.einsum("bij,bj->bi", H, x) + g + np.einsum("bji,bj->bi", C, y)).max(1)
    gap = np.abs(np.sum(y * cx - up * np.maximum(y, 0) - lo * np.minimum(y, 0), axis=1))
    rtol = 1e-9 if dtype == jnp.float64 else 1e-3
    scale = 1 + np.abs(g).max(1)
    np.testing.assert_allclose(np.asarray(sol.primal_residual), prim, atol=rtol)
    np.testing.assert_allclose(np.asarray(sol.dual_residual), dual, atol=rtol * scale.max())
    np.testing.assert_allclose(np.asarray(sol.gap), gap, atol=rtol * scale.max())


@pytest.fixture(scope="module")
def conditioned():
    return conditioned_instances(seed=12, count=1000)


@pytest.mark.quick
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["f64", "f32"])
def test_default_settings_converge_on_conditioned_family(conditioned, dtype):
    """cond(H) 30-500, no warm start, every option at its default: every lane converges and is
    DAQP's solution. With the former default ``max_iter=200``, 0.1-0.4% of such QPs stopped
    unconverged, depending on the draw (here 1 of the 1,000 in float64); the slowest of these
    needs 580 iterations, and the default is now 2000.

    Tolerances (relative x error): float64 1e-5, the GPAD rule at tol 1e-6 with cond(H) up to
    500, for a lane the polish did not make exact (measured max 8.3e-7); float32 1e-4, about
    eps x cond(H) = 3e-5 (measured max 7.1e-6).
    """
    H, g, C, lo, up = conditioned
    sol = batched(*(jnp.asarray(a, dtype) for a in conditioned))
    assert bool(np.all(sol.converged)), np.flatnonzero(~np.asarray(sol.converged))
    stats = assert_matches_daqp(H, g, C, lo, up, sol, atol=ATOL_COND[dtype])
    assert stats["frac_active"] >= 0.5, stats


@pytest.mark.quick
def test_float32_converges_where_the_unconstrained_minimiser_lies_far_outside_the_bounds():
    """The stopping rule's round-off floor ``64 eps (1 + max |C x0|)`` (docs/qp.md, "Stopping
    rule"): ``z = C x`` is computed as ``C x0 - C H^-1 C' y``, so where ``|C x0|`` is large its
    rounding error is about ``eps |C x0|``, and a tolerance relative to ``|C x|`` alone cannot be met
    in float32. On :func:`saturated_instances`, float32, default settings, warm-started at DAQP's
    multipliers (as a closed loop's next QP nearly is): every lane converges and is DAQP's
    solution. Without the floor, 82 of these 1,000 stopped unconverged at ``max_iter`` (2000),
    their polished points on the floor (measured). (Cold, the iterations converge too, but on
    near-degenerate active sets a float32 GPAD point's multipliers are not DAQP's, so that case
    is not asserted here.)

    Tolerance on x, relative: eps x cond(H) x (1 + |x0|) = 6e-8 x 3000 x 9, about 1.6e-3
    (measured max 1.5e-4).
    """
    H, g, C, lo, up = saturated_instances(seed=7, count=1000)
    y_ref = np.stack([daqp_solve(*(a[b] for a in (H, g, C, lo, up)))[1] for b in range(len(H))])
    sol = batched_warm(*(jnp.asarray(a, jnp.float32) for a in (H, g, C, lo, up, y_ref)))
    assert bool(np.all(sol.converged)), np.flatnonzero(~np.asarray(sol.converged))
    stats = assert_matches_daqp(H, g, C, lo, up, sol, atol=2e-3)
    assert stats["frac_active"] >= 0.9, stats


@pytest.mark.quick
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["f64", "f32"])
def test_ill_conditioned_family(dtype):
    """Step-response H, cond ~1e3 - 2e4, default settings: GPAD needs up to ~800 iterations
    (float64), and in float32 a lane may stop at max_iter on its round-off floor. What must hold:
    a lane that says converged is accurate, and nearly all lanes converge (measured: float64
    100%, float32 99.95%; with the former max_iter=200, 99.5% and 99.25%).

    Tolerances: float64, the GPAD rule at tol 1e-6 (measured max error of a
    converged lane 3e-14, the polish makes them exact); float32, eps x cond ~ 1e-3 at worst
    (measured 4e-5).
    """
    H, g, C, lo, up = mpc_instances(seed=1, family="dynamic")
    sol = batched(*(jnp.asarray(a, dtype) for a in (H, g, C, lo, up)))
    conv = np.asarray(sol.converged)
    assert conv.mean() >= (1.0 if dtype == jnp.float64 else 0.998), conv.mean()
    atol = 1e-5 if dtype == jnp.float64 else 1e-3
    idx = np.flatnonzero(conv)[:500]
    part = QPSolution(
        *(
            np.asarray(f)[idx]
            for f in (
                sol.x,
                sol.multipliers,
                sol.primal_residual,
                sol.dual_residual,
                sol.gap,
                sol.iterations,
                sol.converged,
            )
        )
    )
    stats = assert_matches_daqp(H[idx], g[idx], C[idx], lo[idx], up[idx], part, atol=atol, y_atol=10 * atol)
    assert stats["frac_active"] >= 0.3, stats


@pytest.mark.quick
def test_infinite_bounds():
    """Rows with one or both bounds infinite: no NaN anywhere, DAQP's answer."""
    H, g, C, lo, up = mpc_instances(seed=2)
    rng = np.random.default_rng(3)
    lo = np.where(rng.random(lo.shape) < 0.3, -np.inf, lo)
    up = np.where(rng.random(up.shape) < 0.3, np.inf, up)
    lo[:, 4], up[:, 4] = -np.inf, np.inf  # a row that is free on both sides
    sol = batched(*(jnp.asarray(a) for a in (H, g, C, lo, up)))
    for field in (sol.x, sol.multipliers, sol.primal_residual, sol.dual_residual, sol.gap):
        assert np.all(np.isfinite(np.asarray(field)))
    assert np.all(np.asarray(sol.multipliers)[:, 4] == 0)
    stats = assert_matches_daqp(
        H[:500], g[:500], C[:500], lo[:500], up[:500], jax.tree.map(lambda a: a[:500], sol), atol=1e-5
    )
    assert stats["frac_active"] >= 0.3, stats


@pytest.mark.quick
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32], ids=["f64", "f32"])
def test_unconstrained(dtype, instances):
    """All bounds infinite: x = -H^{-1} g, zero multipliers, no iteration."""
    H, g, C, lo, _ = instances
    inf = np.full_like(lo, np.inf)
    sol = batched(*(jnp.asarray(a, dtype) for a in (H, g, C, -inf, inf)))
    x_ref = -np.linalg.solve(H, g[..., None])[..., 0]
    rtol = 1e-12 if dtype == jnp.float64 else 1e-5
    np.testing.assert_allclose(np.asarray(sol.x, np.float64), x_ref, rtol=rtol, atol=rtol)
    assert np.all(np.asarray(sol.multipliers) == 0)
    assert int(sol.iterations.max()) == 0 and bool(np.all(sol.converged))
    assert float(sol.gap.max()) == 0 and float(sol.primal_residual.max()) == 0


@pytest.mark.quick
def test_zero_and_duplicate_rows():
    """A zero row (bounds around 0) and a duplicated row do not break the
    scaling, the Lipschitz bound or the polish."""
    H, g, C, lo, up = (a[0] for a in mpc_instances(seed=5, count=1))
    g = g * 20  # push the solution into the limits
    C2 = np.vstack([C, np.zeros((1, N)), C[:1]])
    lo2, up2 = np.append(lo, [-1.0, lo[0]]), np.append(up, [1.0, up[0]])
    sol = solve_qp(*(jnp.asarray(a) for a in (H, g, C2, lo2, up2)))
    stats = assert_matches_daqp(H, g, C2, lo2, up2, sol, atol=1e-5)
    assert stats["frac_active"] == 1.0
    assert float(sol.multipliers[18]) == 0


@pytest.mark.quick
def test_honest_when_not_converged():
    """With one iteration and no polish, constrained lanes report converged=False."""
    H, g, C, lo, up = mpc_instances(seed=6, count=64)
    sol = jax.vmap(functools.partial(solve_qp, max_iter=1, polish=False, check_every=1))(
        *(jnp.asarray(a) for a in (H, g, C, lo, up))
    )
    unconstrained = np.array(
        [np.all(np.abs(daqp_solve(*(a[b] for a in (H, g, C, lo, up)))[1]) < 1e-9) for b in range(64)]
    )
    conv = np.asarray(sol.converged)
    assert not conv[~unconstrained].any()
    assert conv[unconstrained].all()


# --------------------------------------------------------------------------
# Transformations: vmap, jit, recompilation, warm start
# --------------------------------------------------------------------------


@pytest.mark.quick
def test_vmap_equals_loop(instances):
    data = [jnp.asarray(a) for a in instances]
    vm = batched(*data)
    for b in range(8):
        one = solve_qp(*(a[b] for a in data))
        np.testing.assert_allclose(np.asarray(one.x), np.asarray(vm.x[b]), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(
            np.asarray(one.multipliers), np.asarray(vm.multipliers[b]), rtol=1e-9, atol=1e-10
        )
        assert int(one.iterations) == int(vm.iterations[b])


def test_jit_equals_no_jit(instances):
    """Op-by-op execution (Python loops) gives the jitted answer, on a
    constrained instance (most of the time is eager per-op compilation)."""
    b = next(b for b in range(BATCH) if np.any(np.abs(daqp_solve(*(a[b] for a in instances))[1]) > 1e-6))
    data = [jnp.asarray(a[b]) for a in instances]
    jitted = solve_qp(*data)
    with jax.disable_jit():
        eager = solve_qp(*data)
    np.testing.assert_allclose(np.asarray(jitted.x), np.asarray(eager.x), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(jitted.multipliers), np.asarray(eager.multipliers), rtol=1e-9, atol=1e-10
    )
    assert int(jitted.iterations) == int(eager.iterations)
    assert bool(jitted.converged) == bool(eager.converged)


@pytest.mark.quick
def test_no_recompile_on_new_values(instances):
    """New values of the same shapes reuse the compiled programs (vmapped and
    single-instance; the single one is traced with a new float tol too)."""
    first = [jnp.asarray(a) for a in instances]
    other = [jnp.asarray(np.roll(a, 1, axis=0)) for a in instances]
    batched(*first)
    n = batched._cache_size()
    batched(*other)
    assert batched._cache_size() == n
    solve_qp(*(a[0] for a in first), tol=1e-6)
    n = solve_qp._cache_size()
    solve_qp(*(a[0] for a in other), tol=1e-7)  # tol is traced, not static
    assert solve_qp._cache_size() == n


@pytest.mark.quick
def test_each_solve_traces_as_few_copies_of_the_polish_pass_as_it_needs(instances, monkeypatch):
    """Compile time follows the copies of the code. The unbatched solve with a warm start runs
    round 0's polish with the rounds' own polish code, so it traces ``_polish`` once (three times
    before: round 0's first pass, its other passes, the rounds' polish); the batched rule twice
    (round 0 for every lane, the rounds in groups), and ``custom_vmap`` traces the unbatched solve
    once more for its signature; without a warm start once. (Each ``max_iter`` is one no other
    test uses, so each call traces.)"""
    import jaxquad.qp as qp

    calls = []
    polish = qp._polish
    monkeypatch.setattr(qp, "_polish", lambda *a, **k: calls.append(1) or polish(*a, **k))
    H, g, C, lo, up = (jnp.asarray(a[0]) for a in instances)
    warm = jnp.zeros(C.shape[0])
    jax.make_jaxpr(lambda: solve_qp(H, g, C, lo, up, warm_start=warm, max_iter=1237))()
    assert len(calls) == 1
    calls.clear()
    data = [jnp.asarray(a) for a in instances]
    jax.make_jaxpr(
        jax.vmap(lambda H, g, C, lo, up, w: solve_qp(H, g, C, lo, up, warm_start=w, max_iter=1238))
    )(*data, jnp.zeros(data[4].shape))
    assert len(calls) == 1 + 2
    calls.clear()
    jax.make_jaxpr(lambda: solve_qp(H, g, C, lo, up, max_iter=1239))()
    assert len(calls) == 1


@pytest.mark.quick
def test_warm_start_from_solution(instances):
    """The solution's own multipliers: polish accepted before any iteration."""
    data = [jnp.asarray(a) for a in instances]
    cold = batched(*data)
    warm = batched_warm(*data, cold.multipliers)
    assert int(warm.iterations.max()) == 0
    assert bool(np.all(warm.converged))
    np.testing.assert_allclose(np.asarray(warm.x), np.asarray(cold.x), atol=1e-9)


@pytest.mark.quick
def test_a_warm_start_naming_more_rows_than_variables_still_solves(instances):
    """The polish gathers at most n active rows (an n x n system, not m x m: a solution's active
    set has at most n independent rows). A warm start naming every row active (2n rows, signs at
    random) is a dependent guess: the rows after the n-th get no multiplier, the stopping rule
    rejects what does not solve the QP, and the answer is still DAQP's (1e-5, as for the cold
    solves above: an unpolished lane meets the GPAD rule at tol 1e-6)."""
    H, g, C, lo, up = instances
    rng = np.random.default_rng(3)
    warm = rng.choice([-1.0, 1.0], size=lo.shape) * (1 + rng.random(lo.shape))
    sol = batched_warm(*(jnp.asarray(a) for a in instances), jnp.asarray(warm))
    assert bool(np.all(sol.converged))
    assert_matches_daqp(H, g, C, lo, up, sol, atol=1e-5)


@pytest.mark.quick
def test_warm_start_after_perturbation(instances):
    """A closed-loop-like next problem (g and the previous input moved a
    little), warm-started from the last multipliers: most lanes need no
    iteration (measured 99.9%), the rest far fewer than cold."""
    H, g, C, lo, up = instances
    rng = np.random.default_rng(7)
    g2 = g + 0.1 * np.abs(g).mean(1, keepdims=True) * rng.normal(size=g.shape)
    shift = rng.normal(size=(g.shape[0], 1)) * 0.02
    lo2, up2 = lo.copy(), up.copy()
    lo2[:, 9:12] += shift
    up2[:, 9:12] += shift
    first = batched(*(jnp.asarray(a) for a in instances))
    nxt = [jnp.asarray(a) for a in (H, g2, C, lo2, up2)]
    cold, warm = batched(*nxt), batched_warm(*nxt, first.multipliers)
    it_cold, it_warm = np.asarray(cold.iterations), np.asarray(warm.iterations)
    assert np.mean(it_warm == 0) >= 0.95
    assert it_warm.mean() < 0.2 * it_cold.mean()
    assert bool(np.all(warm.converged))
    np.testing.assert_allclose(np.asarray(warm.x), np.asarray(cold.x), atol=1e-5)


def _next_problems(instances, count, seed=11, size=0.6):
    """Warm-started next problems far enough from the last ones that the lanes split into every
    path of the batched solve: first polish pass, second pass, iterations in the tail."""
    H, g, C, lo, up = (np.asarray(a[:count]) for a in instances)
    rng = np.random.default_rng(seed)
    g2 = g + size * np.abs(g).mean(1, keepdims=True) * rng.normal(size=g.shape)
    first = batched(*(jnp.asarray(a) for a in instances)).multipliers[:count]  # (the family's program)
    return [jnp.asarray(a) for a in (H, g2, C, lo, up)], first


def test_batched_tail_is_each_lanes_own_solve(instances):
    """Under vmap the lanes the polish passes leave are solved a few at a time
    (``batch_tail``). A lane's answer does not depend on the other lanes (bit for bit, when they
    change and with them the groups it falls in), and is its unbatched solve's and the plain
    vmap's (``batch_tail=0``): the same iterations, x within 1e-12 (XLA rounds differently for
    different batch widths, so not bit for bit across widths)."""
    data, warm = _next_problems(instances, 40, size=1.5)
    solve = jax.jit(
        jax.vmap(
            lambda H, g, C, lo, up, w, tail: solve_qp(H, g, C, lo, up, warm_start=w, batch_tail=tail),
            in_axes=(0, 0, 0, 0, 0, 0, None),
        ),
        static_argnums=6,
    )
    plain, grouped = solve(*data, warm, 0), solve(*data, warm, 3)
    # Groups of 5 (an eighth of 40): the lanes the polish passes leave (those that iterate) fill
    # more than one.
    assert np.sum(np.asarray(plain.iterations) > 0) > 5
    for field in ("iterations", "converged"):
        np.testing.assert_array_equal(np.asarray(getattr(grouped, field)), np.asarray(getattr(plain, field)))
    np.testing.assert_allclose(np.asarray(grouped.x), np.asarray(plain.x), rtol=1e-12, atol=1e-14)
    # The even lanes now start from their solution: they leave the tail, the odd lanes regroup.
    even = np.arange(40) % 2 == 0
    warm2 = jnp.where(even[:, None], grouped.multipliers, warm)
    regrouped = solve(*data, warm2, 3)
    assert np.asarray(regrouped.iterations)[even].max() == 0
    for field in ("x", "multipliers", "primal_residual", "dual_residual", "gap", "iterations"):
        np.testing.assert_array_equal(
            np.asarray(getattr(regrouped, field))[~even], np.asarray(getattr(grouped, field))[~even]
        )
    for b in range(40):
        one = solve_qp(*(a[b] for a in data), warm_start=warm[b])
        np.testing.assert_allclose(np.asarray(one.x), np.asarray(grouped.x[b]), rtol=1e-10, atol=1e-12)
        assert int(one.iterations) == int(grouped.iterations[b])


def test_cold_tail_is_each_lanes_own_solve(conditioned):
    """Without a warm start, under vmap every lane runs the first 100 iterations and the lanes
    still running finish in groups. A lane's answer is the plain vmap's (``batch_tail=0``) and its
    unbatched solve's, and does not change when the other lanes do (bit for bit)."""
    data = [jnp.asarray(a[:40]) for a in conditioned]
    plain = jax.jit(jax.vmap(functools.partial(solve_qp, batch_tail=0)))(*data)
    grouped = jax.jit(jax.vmap(functools.partial(solve_qp, batch_tail=3)))(*data)
    slow = np.asarray(plain.iterations) > 100
    assert 3 <= slow.sum() < 40, slow.sum()  # groups of 5 (an eighth of 40), more than one
    for field in ("x", "multipliers", "iterations", "converged"):
        np.testing.assert_array_equal(np.asarray(getattr(grouped, field)), np.asarray(getattr(plain, field)))
    # The fast lanes become unconstrained problems (infinite bounds: solved at entry, no
    # iteration); the slow ones regroup and keep their answers.
    H, g, C, lo, up = data
    fast = jnp.asarray(~slow)[:, None]
    lo, up = jnp.where(fast, -jnp.inf, lo), jnp.where(fast, jnp.inf, up)
    regrouped = jax.jit(jax.vmap(functools.partial(solve_qp, batch_tail=3)))(H, g, C, lo, up)
    assert np.asarray(regrouped.iterations)[~slow].max() == 0
    for field in ("x", "multipliers", "primal_residual", "dual_residual", "gap", "iterations"):
        np.testing.assert_array_equal(
            np.asarray(getattr(regrouped, field))[slow], np.asarray(getattr(grouped, field))[slow]
        )
    for b in np.flatnonzero(slow)[:4]:
        one = solve_qp(*(a[b] for a in data))
        np.testing.assert_allclose(np.asarray(one.x), np.asarray(grouped.x[b]), rtol=1e-10, atol=1e-12)
        assert int(one.iterations) == int(grouped.iterations[b])


@pytest.mark.parametrize("start", ["warm", "cold"])
def test_batched_tail_gradients_are_the_plain_vmaps(instances, conditioned, start):
    """Implicit differentiation under vmap goes through the batched rule's forward pass (with a
    warm start, and without one on QPs some of which need more than the shared 100 iterations)."""
    if start == "warm":
        data, warm = _next_problems(instances, 16)
    else:
        data, warm = [jnp.asarray(a[:16]) for a in conditioned], None
        # The tail has lanes to do (a lane's iterations are its own: the family's program says).
        assert np.any(np.asarray(batched(*(jnp.asarray(a) for a in conditioned)).iterations[:16]) > 100)

    def loss(g, H, C, lo, up, w, tail):
        return jnp.sum(solve_qp(H, g, C, lo, up, warm_start=w, batch_tail=tail).x ** 2)

    grads = [
        jax.jit(
            jax.vmap(
                jax.grad(functools.partial(loss, tail=t)),
                in_axes=(0, 0, 0, 0, 0, None if warm is None else 0),
            )
        )(data[1], data[0], *data[2:], warm)
        for t in (0, 8)
    ]
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(grads[0]), rtol=1e-10, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize(
    "option",
    [
        dict(polish=False),
        dict(restart=False, max_iter=400),
        dict(scaling=False),
        dict(lipschitz="gershgorin"),
        dict(polish_every=10),
        dict(check_every=1),
    ],
    ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()),
)
def test_options_still_solve(option):
    """The ablation switches change speed, not the answer."""
    H, g, C, lo, up = mpc_instances(seed=8, count=200)
    sol = jax.jit(jax.vmap(functools.partial(solve_qp, **option)))(
        *(jnp.asarray(a) for a in (H, g, C, lo, up))
    )
    assert bool(np.all(sol.converged))
    # Without polish, only the GPAD rule (tol 1e-6 relative) bounds the error.
    assert_matches_daqp(H, g, C, lo, up, sol, atol=1e-5)
