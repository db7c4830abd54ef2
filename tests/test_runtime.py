"""The process-wide choices of jaxquad.sweep.runtime that live outside JAX's config: XLA's flags."""

import hashlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxquad.controllers import do_afmpc
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate
from jaxquad.sweep.runtime import SCHEDULE_FLAG, SINGLE_LOOP_FLAGS


def python(code: str, *args: str, flags: str | None = None) -> str:
    """What ``code`` prints, run with ``args`` in a new Python with ``XLA_FLAGS`` set to ``flags``
    (None: unset)."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags is not None:
        env["XLA_FLAGS"] = flags
    cmd = [sys.executable, "-c", textwrap.dedent(code), *args]
    return subprocess.run(cmd, env=env, text=True, capture_output=True, check=True).stdout.strip()


CASE = """
    import os, sys
    import jaxquad.cli  # all that the command line imports: none of it starts JAX's backends
    from jaxquad.sweep import runtime
    if sys.argv[1] == "started":
        import jax.numpy as jnp
        jnp.zeros(1).block_until_ready()
    print(getattr(runtime, sys.argv[2])(), repr(os.environ.get("XLA_FLAGS")))
"""


@pytest.mark.parametrize(
    ("flags", "when", "expected"),
    [
        # Asked for before JAX's first operation: the flag joins the caller's other flags.
        (None, "before", f"True '--{SCHEDULE_FLAG}=false'"),
        ("--xla_cpu_use_thunk_runtime=true", "before",
         f"True '--xla_cpu_use_thunk_runtime=true --{SCHEDULE_FLAG}=false'"),
        # The caller's own choice stands.
        (f"--{SCHEDULE_FLAG}=true", "before", f"False '--{SCHEDULE_FLAG}=true'"),
        # Too late: XLA has read its flags.
        (None, "started", "False None"),
    ],
)  # fmt: skip
def test_the_sequential_schedule_is_asked_of_xla_before_jax_starts_and_leaves_a_callers_flag(
    flags, when, expected
):
    assert python(CASE, when, "use_sequential_schedule", flags=flags) == expected


SINGLE = " ".join(f"--{k}={v}" for k, v in SINGLE_LOOP_FLAGS.items())
YNN = "xla_cpu_experimental_ynn_fusion_type"


@pytest.mark.parametrize(
    ("flags", "when", "expected"),
    [
        (None, "before", f"True '{SINGLE}'"),
        # A flag the caller names stays theirs (and then not every setting is in force); the
        # others are added.
        (f"--{YNN}=LIBRARY_FUSION_TYPE_DOT", "before",
         f"False '--{YNN}=LIBRARY_FUSION_TYPE_DOT "
         + " ".join(f"--{k}={v}" for k, v in SINGLE_LOOP_FLAGS.items() if k != YNN) + "'"),
        (SINGLE, "before", f"True '{SINGLE}'"),  # already in force: nothing added twice
        (None, "started", "False None"),
    ],
)  # fmt: skip
def test_the_single_loop_compiler_is_asked_of_xla_before_jax_starts_and_leaves_a_callers_flags(
    flags, when, expected
):
    assert python(CASE, when, "use_single_loop_compiler", flags=flags) == expected


def test_jaxquad_simulate_asks_for_the_sequential_schedule_and_a_sweep_does_not(tmp_path):
    study = Path(__file__).resolve().parents[1] / "studies" / "paper-inertia.toml"
    sweep = ["sweep", str(study), "--samples", "4", "--controllers", "pid"]
    sweep += ["--out", str(tmp_path / "run"), "--no-readings", "--no-report"]
    code = """
        import os, sys
        from typer.testing import CliRunner
        from jaxquad.cli import app
        assert CliRunner().invoke(app, sys.argv[1:]).exit_code == 0
        print(os.environ.get("XLA_FLAGS"))
    """
    assert python(code, *sweep) == "None"
    assert python(code, "simulate", "--controller", "pid", "--steps", "2") == f"--{SCHEDULE_FLAG}=false"


LOOP = """
    import hashlib, sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from jaxquad.sweep.runtime import use_sequential_schedule
    assert use_sequential_schedule()
    from jaxquad.controllers import do_afmpc
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant, simulate
    f32 = np.float32
    args = (do_afmpc(dtype=f32), paper_scenario("tracking", steps=30, dtype=f32), plant(dtype=f32))
    program = jax.jit(simulate).lower(*args).compile()
    leaves = jax.tree_util.tree_leaves(program(*args))
    np.savez(sys.argv[1], *[np.asarray(v) for v in leaves])
    print(hashlib.sha256(program.as_text().encode()).hexdigest())
"""


@pytest.mark.slow
def test_the_sequential_schedule_changes_the_program_and_no_number(tmp_path):
    # A DO-AFMPC loop in float32 (rounding shows there first), compiled here with XLA's default
    # schedule and in a new process with the sequential one: another program, the same numbers.
    out = tmp_path / "sequential.npz"
    digest = python(LOOP, str(out))
    assert SCHEDULE_FLAG not in os.environ.get("XLA_FLAGS", "")  # this process: XLA's default
    f32 = np.float32
    args = (do_afmpc(dtype=f32), paper_scenario("tracking", steps=30, dtype=f32), plant(dtype=f32))
    program = jax.jit(simulate).lower(*args).compile()
    assert hashlib.sha256(program.as_text().encode()).hexdigest() != digest
    here = [np.asarray(v) for v in jax.tree_util.tree_leaves(program(*args))]
    there = np.load(out)
    assert len(here) == len(there.files) > 10
    for i, v in enumerate(here):
        np.testing.assert_array_equal(there[f"arr_{i}"], v)


SINGLE_LOOP = """
    import sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from jaxquad.sweep.runtime import use_single_loop_compiler
    if sys.argv[2] == "single":
        assert use_single_loop_compiler()
    from jaxquad.controllers import do_afmpc
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant, simulate
    f64 = np.float64
    args = (do_afmpc(dtype=f64), paper_scenario("tracking", steps=60, dtype=f64), plant(dtype=f64))
    program = jax.jit(simulate).lower(*args).compile()
    text = program.as_text()
    result = program(*args)
    leaves = {f"leaf_{i}": np.asarray(v) for i, v in enumerate(jax.tree_util.tree_leaves(result))}
    np.savez(sys.argv[1], ynn=text.count("__ynn_fusion"), hoisted=text.count("xla_cpu_small_call"),
             rmse=np.asarray(result.metrics.rmse_rad), **leaves)
"""


@pytest.mark.slow
def test_the_single_loop_compiler_builds_another_program_that_rounds_differently_only(tmp_path):
    # A float64 DO-AFMPC loop of 60 steps, compiled in two new processes: with XLA's default flags and
    # with the single-loop compiler. The second program has no YNNPACK fusion left and more loops
    # hoisted into one function each, and computes the same numbers up to rounding. (float32 RMSEs
    # are checked against XLA's default by docs/simulate.md's snippet, tests/test_docs_site.py.)
    default, single = tmp_path / "default.npz", tmp_path / "single.npz"
    python(SINGLE_LOOP, str(default), "default")
    python(SINGLE_LOOP, str(single), "single")
    a, b = np.load(default), np.load(single)
    assert a["ynn"] > 0 and b["ynn"] == 0
    assert b["hoisted"] > a["hoisted"]
    leaves = sorted(k for k in a.files if k.startswith("leaf_"))
    assert len(leaves) > 10 and sorted(k for k in b.files if k.startswith("leaf_")) == leaves
    for k in leaves:
        # Rounding of order 1e-16 per operation, amplified by 60 closed-loop steps; measured up to
        # 1.3e-10 over 150 steps (docs/performance.md). Integer leaves (counters, the step of
        # divergence) equal.
        if a[k].dtype.kind == "f":
            np.testing.assert_allclose(b[k], a[k], rtol=1e-8, atol=1e-9, err_msg=k)
        else:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    np.testing.assert_allclose(b["rmse"], a["rmse"], rtol=0, atol=1e-12)  # measured 3.4e-13 rad
