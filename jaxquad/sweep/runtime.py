"""Where and how a sweep runs on this machine: precision, devices, XLA's settings, the compilation cache.

Library code never changes JAX's configuration for the process behind the caller's back: a study's
precision is the context :func:`precision`, restored on exit. The process-wide choices,
:func:`use_cpu_devices`, :func:`use_sequential_schedule` and :func:`use_single_loop_compiler` (both
for one closed loop at a time) and :func:`use_compilation_cache`, are opt-in calls that the command
line makes (and a Python caller may make) before JAX's first operation. :data:`COMPILER_OPTIONS`
are XLA's options for the programs jaxquad compiles itself, given per program; one of them is a
backend option, which this module's import lets a jit pass on (:mod:`jaxquad.sweep.backend_options`
wraps one JAX function, and leaves the options of every program that names none as they were).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from jaxquad.sweep import backend_options

# COMPILER_OPTIONS name a backend option, which only the wrapper passes on (a program that names
# one does not compile without it): in place before any of jaxquad's programs compiles.
backend_options.install()


def precision(name: str):
    """A context with ``jax_enable_x64`` on for ``"float64"``, off for ``"float32"``: JAX's own
    scoped setting (``jax.enable_x64``), for this thread, restored on exit."""
    return jax.enable_x64(name == "float64")


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. a container's or taskset's share)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def use_cpu_devices() -> int:
    """Ask XLA for one CPU device per usable core, so a sweep keeps every core busy.

    A chunk's blocks are sharded over the devices; XLA runs one closed loop's small kernels on
    about one core, so more devices than cores would only queue. ``JAX_NUM_CPU_DEVICES``, when set,
    is left to decide. Only possible before JAX runs its first operation in this process (a JAX
    rule); afterwards the devices stay as they are. Returns the number of local devices now in use.
    """
    if "JAX_NUM_CPU_DEVICES" not in os.environ:
        try:
            jax.config.update("jax_num_cpu_devices", usable_cores())
        except RuntimeError:  # backends already initialised: keep what there is
            pass
    return jax.local_device_count()


#: XLA's CPU setting (a backend option) of the memory traffic per loop under which a loop without a
#: library call is compiled as one function instead of one runtime task per operation and iteration;
#: the default, 1 KiB, leaves out a 20-step condensing. 1 GiB leaves out no loop of a closed loop.
SMALL_LOOPS = "xla_cpu_small_while_loop_byte_threshold=1073741824"

#: XLA's options for the programs jaxquad compiles itself: the sweep's chunk program and the single
#: loop of ``jaxquad simulate`` and of a study's ``[timing]``. Given per program
#: (``jax.jit(..., compiler_options=...)``), not per process, so that every process that runs them
#: (this one, a cluster worker, a caller of the Python API) compiles the same program and gets the
#: same numbers, and JAX's compilation cache keys on them. Each changes how XLA builds the program,
#: not what it computes; some kernels round differently in the last bit (the plant's, in float32),
#: which a closed loop amplifies as it does any rounding change (another ``lanes`` too): float64
#: metrics move in their last digits, float32 mean RMSEs by a fraction of their standard errors,
#: the paper's verdicts stay the same (docs/performance.md).
COMPILER_OPTIONS = {
    # XLA's CPU loop emitters instead of its MLIR fusion emitters: the MPC family's chunk program
    # and DO-AFMPC's single loop compile in less time, and run as fast (benchmarks/bench_compile.py,
    # benchmarks/bench_chunk_options.py).
    "xla_cpu_use_fusion_emitters": False,
    # Small loops as one function each (SMALL_LOOPS): a faster one-core chunk step, and the chunk
    # program compiles no slower (benchmarks/bench_chunk_options.py, whose default ``--without``
    # leaves this out). A map entry of XLA's debug
    # options, which a jit's compiler_options reach only through backend_options.
    backend_options.KEY: SMALL_LOOPS,
}

#: The XLA flag of :func:`use_sequential_schedule`.
SCHEDULE_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"

#: XLA's CPU settings of :func:`use_single_loop_compiler`, flag -> value (docs/performance.md).
SINGLE_LOOP_FLAGS = {
    # The sequential schedule (use_sequential_schedule).
    SCHEDULE_FLAG: "false",
    # No YNNPACK library fusions: XLA hands small dots and reductions to that library, whose fixed
    # cost per call is large next to a 6 x 6 product, and a library call keeps its loop from
    # becoming one function (the next flag).
    "xla_cpu_experimental_ynn_fusion_type": "",
    # Small loops as one function each (SMALL_LOOPS), for every program of the process: what
    # COMPILER_OPTIONS gives jaxquad's own programs, here for a caller's jax.jit(simulate) too.
    backend_options.KEY: SMALL_LOOPS,
}


def _ask_xla(wanted: dict[str, str]) -> bool:
    """Add the flags ``wanted`` to the process's ``XLA_FLAGS`` where it does not name them already,
    if JAX's backends have not started (XLA reads its flags once, when they start). Returns whether
    every flag is in force with the wanted value for programs compiled from now on."""
    flags = os.environ.get("XLA_FLAGS", "").split()
    named = {f.lstrip("-").split("=", 1)[0] for f in flags}
    missing = [f"--{k}={v}" for k, v in wanted.items() if k not in named]
    from jax._src import xla_bridge  # (no public test of whether the backends have started)

    if missing and not xla_bridge.backends_are_initialized():
        flags += missing
        os.environ["XLA_FLAGS"] = " ".join(flags)
    return all(f"--{k}={v}" in flags for k, v in wanted.items())


def use_sequential_schedule() -> bool:
    """Ask XLA's CPU compiler for its sequential, memory-ordered instruction schedule rather than
    its default, which orders a program to expose concurrency. For one closed loop at a time.

    XLA's CPU runtime runs the independent kernels of a concurrency-ordered program on several
    threads; a single closed loop's kernels are tiny, and handing them between threads costs more
    than it saves. One unbatched DO-AFMPC loop runs markedly faster with it and a batch on one
    device a little faster, but a batch sharded over two devices gains nothing in float32 and
    loses in float64 (``benchmarks/bench_baseline.py``; docs/performance.md). So ``jaxquad
    simulate`` asks for it and the sweep does not. Results are the same bit for bit
    (tests/test_runtime.py): the schedule orders the same operations and changes none of them. For
    single loops in a long-running program, :func:`use_single_loop_compiler` goes further.

    It is the process's ``XLA_FLAGS``, which XLA reads when JAX's backends start: so only before
    JAX's first operation, and an ``XLA_FLAGS`` that already names the flag is left to decide.
    Returns whether the sequential schedule is in force for programs compiled from now on.
    """
    return _ask_xla({SCHEDULE_FLAG: "false"})


def use_single_loop_compiler() -> bool:
    """Ask XLA's CPU compiler to build each loop of a program as one function
    (:data:`SINGLE_LOOP_FLAGS`): the sequential schedule, no YNNPACK library fusions, and every
    loop hoisted into one compiled function instead of one runtime task per operation and
    iteration. For a program that runs one closed loop at a time, many times.

    An unbatched DO-AFMPC loop is then one function of the whole simulation, several times faster
    per simulated step than with the sequential schedule alone, in float32 and float64, for a
    little more compile time per program (``benchmarks/bench_baseline.py``; docs/performance.md).
    The numbers round differently, not differently computed: float64 results agree with
    XLA's default to 1e-9 (tests/test_runtime.py) and float32 RMSEs to about 2e-5 rad (the snippet
    of docs/simulate.md, tests/test_docs_site.py). jaxquad's own programs hoist their small loops
    anyway, per program (:data:`COMPILER_OPTIONS`); what this adds, YNNPACK off (so the loops with
    its fusions are hoisted too) and the sequential schedule, the batched sweep does not gain from
    (its kernels are large, and without YNNPACK its chunk step is slower), so only a caller who
    asks gets it; ``jaxquad simulate``, whose one short run is mostly compile time, asks for the
    sequential schedule alone.

    Like :func:`use_sequential_schedule`: only before JAX's first operation; a flag that the
    process's ``XLA_FLAGS`` already names is left as it is. Returns whether every one of these
    settings is in force for programs compiled from now on.
    """
    return _ask_xla(SINGLE_LOOP_FLAGS)


def use_compilation_cache() -> Path | None:
    """Keep compiled programs on disk (JAX's persistent compilation cache), so that running a study
    again, or another with the same controllers and sizes, skips XLA compilation (seconds per MPC
    controller's chunk function on CPU). Same program, same results: only compile time changes.

    The folder is ``$JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxquad/xla``
    (default ``~/.cache/jaxquad/xla``); ``JAXQUAD_COMPILE_CACHE=0`` turns it off. JAX keys entries
    by program, compile options, JAX version and device, so a stale entry is never used. Returns
    the folder, or None when off or not writable (then everything compiles as usual).
    """
    if os.environ.get("JAXQUAD_COMPILE_CACHE", "1").strip().lower() in ("0", "off", "false", "no"):
        return None  # (a JAX_COMPILATION_CACHE_DIR set by the user stays in force: JAX reads it)
    if jax.config.jax_compilation_cache_dir:  # JAX_COMPILATION_CACHE_DIR, or the caller's choice
        return Path(jax.config.jax_compilation_cache_dir)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = base / "jaxquad" / "xla"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def device_kind() -> str:
    return jax.local_devices()[0].device_kind
