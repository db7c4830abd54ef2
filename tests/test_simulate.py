"""The closed loop: divergence handling, metrics against direct computations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad._pytree import replace
from jaxquad.controllers import do_afmpc, pid
from jaxquad.metrics import SETTLE_TOL, STEADY_START
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate

pytestmark = pytest.mark.quick

NOMINAL = np.array([0.029, 0.029, 0.055])


def test_a_diverging_sample_is_flagged_and_does_not_poison_the_batch():
    ctrl = do_afmpc()
    scenario = paper_scenario("tracking", steps=60)
    # Inertia 1000x too small: the nominal-model MPC's torques spin it out.
    inertias = np.stack([NOMINAL, NOMINAL * 1e-3, NOMINAL * 1.1])
    plants = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[plant(j) for j in inertias])
    batch = jax.jit(jax.vmap(simulate, in_axes=(None, None, 0)))(ctrl, scenario, plants)
    div = np.asarray(batch.metrics.diverged)
    assert div.tolist() == [False, True, False]
    assert 0 < int(batch.metrics.diverged_step[1]) < 60
    assert np.all(np.isfinite(np.asarray(batch.trajectory.x)))
    for i in (0, 2):
        single = jax.jit(simulate)(ctrl, scenario, plant(inertias[i]))
        np.testing.assert_allclose(batch.metrics.rmse_rad[i], single.metrics.rmse_rad, rtol=1e-10)
    valid = np.asarray(batch.trajectory.valid[1])
    k = int(batch.metrics.diverged_step[1])
    assert valid[:k].all() and not valid[k:].any()
    assert np.all(np.asarray(batch.trajectory.control.u[1, k:]) == 0)


def test_metrics_match_a_direct_numpy_computation():
    res = jax.jit(simulate)(pid(), paper_scenario("tracking", steps=150), plant(NOMINAL))
    tr, m = res.trajectory, res.metrics
    y = np.asarray(tr.x)[:, [0, 2, 4]]
    e = y - np.asarray(tr.reference)
    np.testing.assert_allclose(m.rmse_rad, np.sqrt(np.mean(e[1:] ** 2, axis=0)), rtol=1e-12)
    np.testing.assert_allclose(
        m.rmse_steady_rad, np.sqrt(np.mean(e[STEADY_START + 1 :] ** 2, axis=0)), rtol=1e-12
    )
    np.testing.assert_allclose(m.max_abs_error_rad, np.max(np.abs(e[1:]), axis=0), rtol=1e-12)
    norm = np.linalg.norm(e, axis=1)
    outside = np.nonzero(norm >= SETTLE_TOL)[0]
    expected = np.nan if outside[-1] == len(norm) - 1 else (outside[-1] + 1) * 0.2
    np.testing.assert_allclose(m.settling_time_s, expected)
    np.testing.assert_allclose(m.control_effort, np.sum(np.asarray(tr.control.u) ** 2) * 0.2, rtol=1e-12)
    assert not bool(m.diverged) and int(m.diverged_step) == -1


def test_each_step_previews_the_reference_at_its_own_sample_times():
    """At step k a controller sees r(k dt), ..., r((k + preview) dt), to the last step and past the
    run's end, whatever its preview (a reference read from a precomputed table would have to reach
    that far: a dynamic slice past a table's end is shifted, not cut). Against numpy's sinusoid in
    float64: neighbouring samples differ by ~0.1 rad, rounding by ~1e-16."""
    base = pid()

    class LongPreview:  # PID, asking for seven samples of preview
        preview = 7
        limits = base.limits

        def init(self, x):
            return base.init(x)

        def step(self, state, x, preview):
            return base.step(state, x, preview[:2])

    steps = 12
    scenario = paper_scenario("tracking", steps=steps)
    run = jax.jit(lambda s, p: simulate(LongPreview(), s, p, probe=lambda c, x, r: r))
    seen = np.asarray(run(scenario, plant(NOMINAL)).probe)
    t = (np.arange(steps)[:, None] + np.arange(8)[None, :]) * float(scenario.dt)
    r = jax.tree_util.tree_map(np.asarray, scenario.reference)
    expected = r.offset + r.amplitude * np.sin(r.omega * t[..., None] + r.phase)
    assert seen.shape == (steps, 8, 3)
    np.testing.assert_allclose(seen, expected, rtol=0, atol=1e-14)


def test_settling_time_on_hover_from_an_offset():
    scenario = paper_scenario("hover-disturbance", disturbance_amplitude=0.0, steps=100)
    x0 = jnp.asarray([0.3, 0, -0.2, 0, 0.1, 0])
    res = jax.jit(simulate)(do_afmpc(), replace(scenario, x0=x0), plant(NOMINAL))
    t = float(res.metrics.settling_time_s)
    norm = np.linalg.norm(np.asarray(res.trajectory.x)[:, [0, 2, 4]], axis=1)
    k = int(round(t / 0.2))
    assert 0 < t < 10 and np.all(norm[k:] < SETTLE_TOL) and norm[k - 1] >= SETTLE_TOL


def test_sensor_noise_depends_on_the_key_only_and_is_off_by_default():
    base = paper_scenario("hover-disturbance", steps=30)
    noisy = replace(base, noise_std=jnp.full(6, 0.01), noisy=True)
    sim = jax.jit(simulate)
    p = plant(NOMINAL)
    a = sim(do_afmpc(), noisy, p).metrics.rmse_rad
    b = sim(do_afmpc(), noisy, p).metrics.rmse_rad
    c = sim(do_afmpc(), replace(noisy, noise_key=jax.random.PRNGKey(7)), p).metrics.rmse_rad
    clean = sim(do_afmpc(), base, p).metrics.rmse_rad
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, clean)
    # The noise is drawn per sample index from the key: the measured state is
    # x + std * N(0, 1) from fold_in(key, k), checked directly.
    x = jnp.ones(6)
    k = jax.random.fold_in(noisy.noise_key, 3)
    np.testing.assert_allclose(noisy.measure(x, 3), x + 0.01 * jax.random.normal(k, (6,)), rtol=1e-12)


def _batch_rule_calls(fn, *args) -> int:
    """How often tracing ``fn(*args)`` batches the QP (its batched rule, qp._solve_batch, is called
    while vmap batches the closed loop's body). The solver is built anew, and the caller's QP options
    must be ones no other test traces: JAX would otherwise reuse ``solve_qp``'s traced program, which
    holds the rule it was built with."""
    from jaxquad import qp

    calls = []
    original = qp._solve_batch

    def counted(*a, **k):
        calls.append(1)
        return original(*a, **k)

    qp._solver.cache_clear()  # the rule is bound when a solver is built
    try:
        qp._solve_batch = counted
        jax.make_jaxpr(fn)(*args)
    finally:
        qp._solve_batch = original
        qp._solver.cache_clear()
    return len(calls)


def test_vmap_of_the_closed_loop_batches_its_body_once():
    """A loop carry that starts as a constant (the controller's initial warm start, a counter) makes
    vmap's rule for the loop batch its body twice, the first time in vain: seconds of tracing for
    DO-AFMPC's loop, inside which every QP loop did the same. simulate and the QP start their carries
    batched (_pytree.batched_like), so the body is batched once; the numbers are the same (the
    chunk tests and benchmarks/compare_studies.py check them bit for bit)."""
    ctrl = do_afmpc(dtype=jnp.float32, qp_max_iter=1237)  # options of this test only
    scen = paper_scenario("tracking", steps=3, dtype=jnp.float32)
    batch = jax.tree_util.tree_map(lambda v: jnp.stack([v, v]), (ctrl, scen, plant(dtype=jnp.float32)))
    assert _batch_rule_calls(jax.vmap(simulate), *batch) == 1


def test_batched_like_changes_no_value_and_batches_a_loop_body_once():
    """The helper itself: the tree it returns equals its input, leaf by leaf and dtype by dtype, and
    under vmap a fori_loop started from it batches its body once (a custom_vmap rule in the body
    counts), where one started from the constant batches it twice."""
    from jaxquad._pytree import batched_like

    tree = (jnp.zeros((3, 2)), jnp.ones((), jnp.int32), jnp.zeros((), bool))
    out = batched_like(tree, jnp.arange(4.0))
    for a, b in zip(tree, out, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)

    calls = []

    @jax.custom_batching.custom_vmap
    def double(v):
        return 2 * v

    def rule(axis_size, in_batched, v):
        calls.append(1)
        return 2 * v, in_batched[0]

    double.def_vmap(rule)

    def loop(x, start):
        return jax.lax.fori_loop(0, 3, lambda i, c: c + double(x), start(x))

    for start, expected in (
        (lambda x: jnp.zeros_like(x), 2),
        (lambda x: batched_like(jnp.zeros_like(x), x), 1),
    ):
        calls.clear()
        jax.make_jaxpr(jax.vmap(lambda x, start=start: loop(x, start)))(jnp.ones((5, 2)))
        assert len(calls) == expected
    x = jnp.arange(10.0).reshape(5, 2)
    np.testing.assert_array_equal(
        jax.vmap(lambda x: loop(x, lambda v: batched_like(jnp.zeros_like(v), v)))(x), 6 * x
    )
