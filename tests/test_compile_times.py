"""``pytest --compile-times PATH`` (tests/compile_times.py): a test that compiles two programs is
recorded with both, by name, a test that compiles nothing with none, in one process and under xdist."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.quick

HERE = Path(__file__).resolve().parent

TESTS = """
import jax
import jax.numpy as jnp


def test_two_programs():
    jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.arange(3.0)).block_until_ready()

    def second(x):
        return jnp.cumsum(x) + 1.0

    jax.jit(second)(jnp.arange(5.0)).block_until_ready()


def test_nothing_compiled():
    pass  # runs no JAX operation: its row has no program
"""


@pytest.mark.parametrize("workers", [None, 2])
def test_each_tests_compiles_are_recorded_by_program(tmp_path, workers):
    (tmp_path / "test_toy.py").write_text(TESTS)
    out = tmp_path / "ct.jsonl"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "compile_times", "-p", "no:cacheprovider"]
    cmd += ["--compile-times", str(out), "test_toy.py"]
    cmd += ["-n", str(workers)] if workers else ["-p", "no:xdist"]
    # A pytest of its own: not one of this run's xdist workers, whose variables it would inherit.
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env.update(PYTHONPATH=str(HERE), JAX_COMPILATION_CACHE_DIR="")
    run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    files = sorted(tmp_path.glob("ct.jsonl*"))
    assert [f.name for f in files] == (["ct.jsonl"] if not workers else ["ct.jsonl.gw0", "ct.jsonl.gw1"])
    rows = {r["test"]: r for f in files for r in map(json.loads, f.read_text().splitlines())}
    assert sorted(rows) == ["test_toy.py::test_nothing_compiled", "test_toy.py::test_two_programs"]
    two = rows["test_toy.py::test_two_programs"]
    assert {"jit(<lambda>)", "jit(second)"} <= set(two["programs"])
    assert two["compile_s"] == pytest.approx(sum(two["programs"].values()), abs=1e-2) and two["compile_s"] > 0
    assert 0 < two["compile_s"] <= two["wall_s"]
    assert rows["test_toy.py::test_nothing_compiled"]["programs"] == {}
    assert "XLA compile:" in run.stdout and "test_toy.py::test_two_programs" in run.stdout
