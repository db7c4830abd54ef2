"""Shared fixtures: float64 on for numerical tests, strict dtype promotion, one compilation cache per
test run (or one kept across runs: ``JAXQUAD_TEST_CACHE``), a PRNG key, JAX's trace counter."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

# ``--compile-times PATH``: each test's XLA compile seconds (tests/compile_times.py), whose JAX event
# listener ``traced`` shares.
from compile_times import (  # noqa: F401 (pytest's hooks, found by name)
    events_by_function,
    pytest_addoption,
    pytest_configure,
    pytest_terminal_summary,
)

# The CLI keeps compiled programs in ~/.cache/jaxquad/xla; tests write nothing outside their temporary
# folders: the CLI's default is off, and the run shares one cache of its own (``compilation_cache``).
os.environ["JAXQUAD_COMPILE_CACHE"] = "0"
# A report's helper process costs a few seconds of imports, which the suite's reports, small and
# run two at a time, would pay dozens of times; tests/test_report.py turns it on where it checks it.
os.environ["JAXQUAD_REPORT_HELPER"] = "0"

# Numerical tests compare against scipy / daqp in float64; tests that exercise
# float32 ask for it explicitly with dtype arguments.
jax.config.update("jax_enable_x64", True)
# No implicit promotion between two dtypes (float32 with float64, int32 with int64, an int with a
# float): each mix of precisions in jaxquad is an explicit cast, so none changes a result unseen.
# A test that mixes them on purpose says so (``with jax.numpy_dtype_promotion("standard")``).
jax.config.update("jax_numpy_dtype_promotion", "strict")


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(tmp_path_factory):
    """One JAX compilation cache for the whole test run, in pytest's folder for it (shared by both
    xdist workers, the subprocesses and the dask workers the tests start, which read the variable):
    the same programs compile once per run instead of once per process. Same program, same results
    (tests/test_sweep.py checks that bit for bit in a cache of its own). Pytest removes old runs'.

    ``JAXQUAD_TEST_CACHE=DIR`` keeps the cache in DIR instead, across runs, for a developer's
    repeated runs; CI never sets it, so every CI run compiles what a user's first run compiles."""
    if os.environ.get("JAXQUAD_TEST_CACHE"):
        path = Path(os.environ["JAXQUAD_TEST_CACHE"]).expanduser().resolve()
        path.mkdir(parents=True, exist_ok=True)
    else:
        base = tmp_path_factory.getbasetemp()
        root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
        path = root / "xla-cache"
        path.mkdir(exist_ok=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(path)
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


@pytest.fixture
def key():
    return jax.random.PRNGKey(0)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


#: JAX records this event once each time it traces a jitted function (jax/_src/dispatch.py).
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"


def traced():
    """Count JAX's traces of jitted functions while the block runs, by function name:
    ``with traced() as counts: ...; counts["chunk_program"]``. JAX's own compile events, not
    counters in the library, so it counts exactly what recompiles."""
    return events_by_function(TRACE_EVENT)


def import_file(path: Path):
    """The module of one Python file (a user's controller or signal), imported under a name of its own
    (``_test_<stem>``), apart from the module jaxquad imports for a study."""
    spec = importlib.util.spec_from_file_location(f"_test_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file runs
    spec.loader.exec_module(module)
    return module
