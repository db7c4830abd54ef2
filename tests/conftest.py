"""Shared fixtures: float64 on for numerical tests, no compilation cache, a PRNG key."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

# The CLI keeps compiled programs in ~/.cache/jaxquad/xla; tests compile afresh and write nothing
# outside their temporary folders (tests/test_sweep.py checks the cache in its own folder).
os.environ["JAXQUAD_COMPILE_CACHE"] = "0"

# Numerical tests compare against scipy / daqp in float64; tests that exercise
# float32 ask for it explicitly with dtype arguments.
jax.config.update("jax_enable_x64", True)


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
