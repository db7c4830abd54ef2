"""Observer: estimation error contracts by Lambda per step on a matched constant disturbance."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.fuzzy import fuzzy_model, model_at
from jaxquad.observer import estimate, observer_gain, observer_init, observer_update

pytestmark = pytest.mark.quick

J = jnp.asarray([0.029, 0.029, 0.055])


@pytest.mark.parametrize("lam", [(0.5, 0.5, 0.5), (0.1, 0.6, -0.3)])
def test_error_contracts_by_lambda(rng, lam):
    lam = jnp.asarray(lam)
    model = fuzzy_model(J, 0.2)
    x = jnp.asarray([0.2, 0.1, -0.3, 0.0, 0.1, -0.2])
    d = jnp.asarray([0.05, -0.08, 0.02])
    K = observer_gain(model_at(model, x).B, lam)
    state = observer_init(K, x)
    err = d - estimate(state, K, x)
    np.testing.assert_allclose(estimate(state, K, x), 0.0, atol=1e-15)  # z0 = K x0
    for _ in range(8):
        lin = model_at(model, x)
        K = observer_gain(lin.B, lam)
        d_hat = estimate(state, K, x)
        u = jnp.asarray(rng.uniform(-0.5, 0.5, 3))
        x_next = lin.A @ x + lin.B @ u + lin.R + lin.B @ d  # the matched model itself
        state = observer_update(state, K, lin, x, u, d_hat)
        new_err = d - estimate(state, K, x_next)
        np.testing.assert_allclose(new_err, lam * err, rtol=1e-9, atol=1e-14)
        x, err = x_next, new_err


def test_gain_is_left_inverse_scaled(rng):
    B = jnp.asarray(rng.normal(size=(6, 3)))
    K = observer_gain(B, jnp.asarray([0.5, 0.2, 0.9]))
    np.testing.assert_allclose(K @ B, np.diag([0.5, 0.8, 0.1]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.pinv(np.asarray(B)) * np.array([[0.5], [0.8], [0.1]]), K, atol=1e-12)
