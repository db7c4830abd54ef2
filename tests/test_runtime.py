"""The process-wide choices of jaxquad.sweep.runtime that live outside JAX's config: XLA's flags."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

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
    import hashlib, os, sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from jaxquad.sweep import runtime
    out, call, dtype, steps = sys.argv[1], sys.argv[2], np.dtype(sys.argv[3]).type, int(sys.argv[4])
    if call == "default":
        assert "XLA_FLAGS" not in os.environ  # XLA's defaults
    else:
        assert getattr(runtime, call)()
    from jaxquad.controllers import do_afmpc
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant, simulate
    args = (do_afmpc(dtype=dtype), paper_scenario("tracking", steps=steps, dtype=dtype), plant(dtype=dtype))
    program = jax.jit(simulate).lower(*args).compile()
    text = program.as_text()
    result = program(*args)
    leaves = {f"leaf_{i}": np.asarray(v) for i, v in enumerate(jax.tree_util.tree_leaves(result))}
    np.savez(out, digest=hashlib.sha256(text.encode()).hexdigest(), ynn=text.count("__ynn_fusion"),
             hoisted=text.count("xla_cpu_small_call"), rmse=np.asarray(result.metrics.rmse_rad), **leaves)
"""


def compiled_loop(folder: Path, call: str, dtype: str, steps: int):
    """A DO-AFMPC tracking loop compiled and run in a new process, after ``jaxquad.sweep.runtime``'s
    ``call`` ("default": none, XLA's default flags): its program's hash and counts, and its results."""
    out = folder / f"{call}-{dtype}-{steps}.npz"
    python(LOOP, str(out), call, dtype, str(steps))
    return np.load(out)


def leaves(run) -> list[str]:
    return sorted((k for k in run.files if k.startswith("leaf_")), key=lambda k: int(k[5:]))


@pytest.mark.slow
def test_the_sequential_schedule_changes_the_program_and_no_number(tmp_path):
    # A DO-AFMPC loop in float32 (rounding shows there first), compiled with XLA's default schedule
    # and with the sequential one: another program, the same numbers.
    a = compiled_loop(tmp_path, "default", "float32", 30)
    b = compiled_loop(tmp_path, "use_sequential_schedule", "float32", 30)
    assert SCHEDULE_FLAG not in os.environ.get("XLA_FLAGS", "")  # this process: XLA's default
    assert str(a["digest"]) != str(b["digest"])
    assert len(leaves(a)) == len(leaves(b)) > 10
    for k in leaves(a):
        np.testing.assert_array_equal(b[k], a[k])


@pytest.mark.slow
def test_the_single_loop_compiler_builds_another_program_that_rounds_differently_only(tmp_path):
    # A float64 DO-AFMPC loop of 60 steps, compiled with XLA's default flags and with the single-loop
    # compiler. The second program has no YNNPACK fusion left and more loops hoisted into one
    # function each, and computes the same numbers up to rounding. (float32 RMSEs are checked
    # against XLA's default by docs/simulate.md's snippet, tests/test_docs_site.py.)
    a = compiled_loop(tmp_path, "default", "float64", 60)
    b = compiled_loop(tmp_path, "use_single_loop_compiler", "float64", 60)
    assert a["ynn"] > 0 and b["ynn"] == 0
    assert b["hoisted"] > a["hoisted"]
    assert len(leaves(a)) > 10 and leaves(b) == leaves(a)
    for k in leaves(a):
        # Rounding of order 1e-16 per operation, amplified by 60 closed-loop steps; measured up to
        # 1.3e-10 over 150 steps (docs/performance.md). Integer leaves (counters, the step of
        # divergence) equal.
        if a[k].dtype.kind == "f":
            np.testing.assert_allclose(b[k], a[k], rtol=1e-8, atol=1e-9, err_msg=k)
        else:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
    np.testing.assert_allclose(b["rmse"], a["rmse"], rtol=0, atol=1e-12)  # measured 3.4e-13 rad


# A loop of elementwise operations only (no library call, which keeps a loop from being hoisted):
# XLA builds it as one function when its memory traffic is under the small-loop threshold, as a
# call tagged xla_cpu_small_call in the compiled program's text.
def _small_loop(x):
    import jax

    return jax.lax.fori_loop(0, 50, lambda i, c: c * 1.01 + jax.numpy.cos(c), x)


def _hoisted(compiler_options) -> bool:
    import jax
    import jax.numpy as jnp

    program = jax.jit(_small_loop, compiler_options=compiler_options).lower(jnp.ones((64, 64), jnp.float32))
    return "xla_cpu_small_call" in program.compile().as_text()


def test_backend_options_reach_the_one_program_that_names_them():
    # 64 x 64 float32 (16 KiB a trip): over XLA's default threshold of 1 KiB, under 1 GiB.
    from jaxquad.sweep.backend_options import KEY
    from jaxquad.sweep.runtime import SMALL_LOOPS

    assert not _hoisted({})
    assert _hoisted({KEY: SMALL_LOOPS})
    assert not _hoisted({KEY: "xla_cpu_small_while_loop_byte_threshold=0"})  # (0: XLA's pass off)
    assert not _hoisted({})  # the process's other programs as they were


def test_compile_options_without_backend_options_are_jaxs_own_byte_for_byte_and_the_cache_key_sees_them():
    import hashlib

    from jax._src import cache_key, compiler

    from jaxquad.sweep import backend_options

    own = compiler.get_compile_options.__wrapped__  # JAX's function, under jaxquad's wrapper
    for overrides in (None, {}, {"xla_cpu_use_fusion_emitters": False}):
        ours = compiler.get_compile_options(1, 1, env_options_overrides=overrides)
        assert ours.SerializeAsString() == own(1, 1, env_options_overrides=overrides).SerializeAsString()
    base = own(1, 1)
    extra = backend_options.with_extra_options(base, {"xla_cpu_small_while_loop_byte_threshold": "7"})
    assert b"xla_cpu_small_while_loop_byte_threshold\x12\x017" in extra.SerializeAsString()

    def key(options) -> str:  # the persistent compilation cache's hash of a program's options
        h = hashlib.sha256()
        cache_key._hash_serialized_compile_options(h, options)
        return h.hexdigest()

    assert key(extra) != key(base) == key(own(1, 1))
    with pytest.raises(ValueError, match="xla_backend_extra_options: expected key=value"):
        backend_options.parse("threshold")


def test_without_jaxquads_wrapper_xla_refuses_backend_options_rather_than_ignoring_them(monkeypatch):
    # So a process that lacked the wrapper could not run jaxquad's programs with other settings.
    import jax
    from jax._src import compiler

    from jaxquad.sweep.runtime import COMPILER_OPTIONS

    monkeypatch.setattr(compiler, "get_compile_options", compiler.get_compile_options.__wrapped__)
    jax.clear_caches()  # (no compiled program of an earlier test stands in)
    with pytest.raises(Exception, match="xla_backend_extra_options.*not a valid message value"):
        _hoisted(COMPILER_OPTIONS)
