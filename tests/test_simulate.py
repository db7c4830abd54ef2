"""The closed loop: divergence handling, metrics against direct computations."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._pytree import replace
from jaxquad.controllers import do_afmpc, pid
from jaxquad.metrics import SETTLE_TOL, STEADY_START
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate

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
