"""The process-wide choices of jaxquad.sweep.runtime that live outside JAX's config: XLA's schedule."""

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
from jaxquad.sweep.runtime import SCHEDULE_FLAG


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
    from jaxquad.sweep.runtime import use_sequential_schedule
    if sys.argv[1] == "started":
        import jax.numpy as jnp
        jnp.zeros(1).block_until_ready()
    print(use_sequential_schedule(), repr(os.environ.get("XLA_FLAGS")))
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
    assert python(CASE, when, flags=flags) == expected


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
