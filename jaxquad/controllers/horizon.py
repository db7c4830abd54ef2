"""Adaptive prediction horizon (paper Section 4.3, note 11).

e(k) = ||y(k) - r(k)||: above the threshold the horizon shrinks by alpha
(never below Np_min), otherwise it grows by alpha (never above Np_max).
The paper's text writes the lower bound as 1 and no upper bound; Section 6.4
states the 6..20 range the defaults use.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array


def adapt_horizon(
    horizon: Array, error_norm: Array, *, threshold: Array, alpha: Array, np_min: Array, np_max: int
) -> Array:
    """The next Np (int32)."""
    shrunk = jnp.maximum(horizon - alpha, np_min)
    grown = jnp.minimum(horizon + alpha, np_max)
    return jnp.where(error_norm > threshold, shrunk, grown).astype(jnp.int32)
