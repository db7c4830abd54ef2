"""Note 21's certificate against numpy / scipy computed from scratch (powers of A, eigvals,
solve_discrete_lyapunov) and the observer contraction against its closed form."""

import jax
import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

from jaxquad.certificate import mpc_certificate
from jaxquad.controllers import afmpc, do_afmpc, linear_mpc
from jaxquad.fuzzy import PAPER_OPERATING_POINTS_DEG, fuzzy_model, linearise, model_at, operating_state

# One worker runs the module: the cases of a precision share one program, compiled once, not on
# both workers at once.
pytestmark = pytest.mark.xdist_group("certificate")

NOMINAL = np.array([0.029, 0.029, 0.055])


def _gain_by_powers(A, B, q, w, n_p, n_c):
    """Unconstrained first move of the tracking MPC with r = 0, from explicit prediction matrices."""
    C = np.zeros((3, 6))
    C[0, 0] = C[1, 2] = C[2, 4] = 1
    Phi = np.vstack([C @ np.linalg.matrix_power(A, j) for j in range(1, n_p + 1)])
    Gam = np.zeros((3 * n_p, 3 * n_c))
    for j in range(1, n_p + 1):
        for i in range(j):  # input applied at step i affects y(j)
            blk = min(i, n_c - 1)
            Gam[3 * (j - 1) : 3 * j, 3 * blk : 3 * blk + 3] += C @ np.linalg.matrix_power(A, j - 1 - i) @ B
    Q = np.kron(np.eye(n_p), np.diag(q))
    W = np.kron(np.eye(n_c), np.diag(w))
    H = 2 * (Gam.T @ Q @ Gam + W)
    F = 2 * Gam.T @ Q @ Phi
    return -np.linalg.solve(H, F)[:3]


def _reference(ctrl, inertia):
    rules = fuzzy_model(
        ctrl.model_inertia,
        ctrl.dt,
        centers_deg=ctrl.centers_deg,
        sigma_deg=ctrl.sigma_deg,
        active=ctrl.rules_active,
    )
    rhos, mins = [], []
    # Without the adaptive horizon Np stays np_init (the linear MPC's np_max is AFMPC's 20).
    horizons = (
        {int(ctrl.np_min), int(ctrl.np_init), ctrl.np_max} if bool(ctrl.adaptive) else {int(ctrl.np_init)}
    )
    for n_p in sorted(horizons):
        for c in np.deg2rad(PAPER_OPERATING_POINTS_DEG):
            x = operating_state(jax.numpy.asarray(c))
            m = model_at(rules, x)
            K = _gain_by_powers(
                np.asarray(m.A), np.asarray(m.B), np.asarray(ctrl.q), np.asarray(ctrl.w), n_p, ctrl.n_c
            )
            p = linearise(x, jax.numpy.asarray(inertia), ctrl.dt)
            A_cl = np.asarray(p.A) + np.asarray(p.B) @ K
            rhos.append(np.max(np.abs(np.linalg.eigvals(A_cl))))
            P = solve_discrete_lyapunov(A_cl.T, np.eye(6))
            mins.append(np.linalg.eigvalsh(P).min())
    return max(rhos), min(mins)


@pytest.mark.quick
@pytest.mark.parametrize("make", [do_afmpc, afmpc, linear_mpc])
@pytest.mark.parametrize("scale", [1.0, 1.1, 0.9])
def test_certificate_matches_numpy_and_scipy(make, scale):
    ctrl = make()
    inertia = NOMINAL * np.array([scale, 1.0, 1.0 / scale])
    cert = jax.jit(mpc_certificate)(ctrl, jax.numpy.asarray(inertia))
    rho, min_eig = _reference(ctrl, inertia)
    np.testing.assert_allclose(cert.spectral_radius, rho, rtol=1e-9)
    np.testing.assert_allclose(cert.lyapunov_min_eig, min_eig, rtol=1e-8)
    assert bool(cert.lyapunov_ok) == (rho < 1)
    if bool(ctrl.observer):
        lam = np.asarray(ctrl.observer_lambda)
        expected = np.max(np.abs(1 - (1 - lam) * NOMINAL / inertia))
        np.testing.assert_allclose(cert.observer_contraction, expected, rtol=1e-9)
    else:
        assert np.isnan(cert.observer_contraction)


@pytest.mark.quick
@pytest.mark.parametrize("make", [do_afmpc, linear_mpc])
@pytest.mark.parametrize("scale", [1.1, 0.9])
def test_float32_certificate_matches_the_float64_reference(make, scale):
    # Sweeps default to float32, where the certificate uses fewer squarings and doublings (24, 20).
    # float32 rounding of the model and gains moves rho and lambda_min(P) by up to 4e-5
    # relative, with 24 squarings as with 40; 1e-4 leaves a factor 2.
    inertia = NOMINAL * np.array([scale, 1.0, 1.0 / scale])
    f32 = jax.numpy.float32
    cert = jax.jit(mpc_certificate)(make(dtype=f32), jax.numpy.asarray(inertia, f32))
    assert cert.spectral_radius.dtype == f32
    rho, min_eig = _reference(make(), inertia)
    np.testing.assert_allclose(cert.spectral_radius, rho, rtol=1e-4)
    np.testing.assert_allclose(cert.lyapunov_min_eig, min_eig, rtol=1e-4)
    assert bool(cert.lyapunov_ok) == (rho < 1)


@pytest.mark.quick
def test_an_unstable_local_loop_is_not_certified():
    # A plant 50x lighter than the model: the nominal gains overshoot wildly.
    cert = jax.jit(mpc_certificate)(do_afmpc(), jax.numpy.asarray(NOMINAL / 50))
    assert float(cert.spectral_radius) > 1 and not bool(cert.lyapunov_ok)
    assert float(cert.observer_contraction) > 1


def _closed_loops(n, dtype, seed=0):
    """``n`` random 6 x 6 local loops, most of them stable, number 3 scaled far outside."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, 6, 6)) * 0.12 + np.eye(6) * rng.uniform(0.2, 0.6, (n, 1, 1))
    A[3] *= 40.0
    return jax.numpy.asarray(A, dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_loops_figures_under_vmap_are_each_samples_own_bit_for_bit(dtype):
    # The batching rule analyses every sample's loops side by side, in groups of 64 padded with
    # zero matrices, and a group's doublings stop when all its powers are zero; none of it may
    # change a sample's figures. 7 samples x 27 loops: 189, not a multiple of the group.
    from jaxquad.certificate import local_figures

    A = _closed_loops(7 * 27, dtype).reshape(7, 27, 6, 6)
    batched = jax.jit(jax.vmap(local_figures))(A)
    one = jax.jit(local_figures)
    for i in range(7):
        for got, want in zip(batched, one(A[i]), strict=True):
            np.testing.assert_array_equal(np.asarray(got)[i], np.asarray(want))
    rho, min_eig, ok = (np.asarray(v) for v in batched)
    assert rho[0, 3] > 1 and min_eig[0, 3] == -np.inf  # its P overflowed (inf in float32)
    np.testing.assert_array_equal(ok, rho < 1)


@pytest.mark.quick
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_lyapunov_doublings_stop_at_zero_powers_with_the_same_p(dtype):
    # Against every doubling of the series (20 in float32, 30 in float64) in float64 numpy, and
    # against scipy's solver: stopping once all powers are zero leaves out only terms that are
    # exactly zero (the batched test above checks the bits; here the numbers).
    from jaxquad.certificate import _DOUBLINGS, lyapunov

    A = np.asarray(_closed_loops(5, dtype, seed=1), np.float64)[[0, 1, 2, 4]]  # (3 is unstable)
    rtol = 1e-12 if dtype == np.float64 else 2e-6  # float32: a few eps per doubling
    for a in A:
        P, Ak = np.eye(6), a.copy()
        for _ in range(_DOUBLINGS[np.dtype(dtype).name]):
            P, Ak = P + Ak.T @ P @ Ak, Ak @ Ak
        got = np.asarray(jax.jit(lyapunov)(jax.numpy.asarray(a, dtype)))
        for want in (P, solve_discrete_lyapunov(a.T, np.eye(6))):
            np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * np.abs(want).max())
