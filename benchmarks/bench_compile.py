"""Compile time of the programs a user meets first: the QP and one closed loop, unbatched, and the QP
as the sweep batches it.

Each program is compiled in a fresh process with JAX's compilation cache off, so every figure is
XLA's whole compile (tracing and lowering are not counted: they are timed apart in
``bench_first_run``'s timelines). The wall time is what a user waits; the CPU time is what the
test suite, which runs two processes on two cores, pays. ``--compare DIR`` also runs another
source tree of jaxquad (e.g. a ``git worktree`` of an earlier commit), through ``PYTHONPATH``,
alternating with this one run by run, so that both see the same machine; medians of
``--repeats`` runs each.

- ``qp``: ``jit(solve_qp)`` of one MPC-shaped QP (9 variables, 18 rows) with a warm start, float64;
- ``qp-batched``: the same under ``vmap``, 64 lanes, float32 (the sweep's batched rule);
- ``simulate``: ``jit(simulate)`` of one DO-AFMPC loop, the tracking scenario, 150 steps, float32;
- ``single-loop``: the same loop as ``jaxquad simulate`` compiles it (``jaxquad.sweep.single``'s
  program, with the chunk program's compiler options; in a tree whose ``jaxquad.sweep.single``
  has no ``single_loop``, its plain ``jit(simulate)``).

    python benchmarks/bench_compile.py [--repeats 3] [--compare ../old-tree]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROGRAMS = ("qp", "qp-batched", "simulate", "single-loop")


def lowered(name: str):
    """The lowered program ``name``, ready to compile."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxquad.controllers import do_afmpc
    from jaxquad.qp import box_and_rate_constraints, solve_qp
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant, simulate

    if name in ("simulate", "single-loop"):
        from jaxquad.sweep import single

        dt = jnp.float32
        args = (
            do_afmpc(dtype=dt),
            paper_scenario("tracking", steps=150, disturbance_amplitude=0.05, dtype=dt),
            plant(np.array([0.029, 0.029, 0.055]), dtype=dt),
        )
        loop = (
            jax.jit(simulate)
            if name == "simulate"
            else getattr(single, "single_loop", None) or single._simulate
        )
        return loop.lower(*args)
    jax.config.update("jax_enable_x64", True)
    dt, lanes = (jnp.float64, ()) if name == "qp" else (jnp.float32, (64,))
    rng = np.random.default_rng(0)
    a = rng.normal(size=(*lanes, 9, 9))
    data = (
        a @ np.swapaxes(a, -1, -2) + 9 * np.eye(9),
        rng.normal(size=(*lanes, 9)),
        np.broadcast_to(np.asarray(box_and_rate_constraints(3, 3)), (*lanes, 18, 9)),
        -np.ones((*lanes, 18)),
        np.ones((*lanes, 18)),
        np.zeros((*lanes, 18)),
    )
    fn = lambda H, g, C, lo, up, w: solve_qp(H, g, C, lo, up, warm_start=w)  # noqa: E731
    return jax.jit(jax.vmap(fn) if lanes else fn).lower(*(jnp.asarray(v, dt) for v in data))


def child(name: str) -> None:
    """Compile ``name`` once and print its wall and CPU seconds (run in a fresh process)."""
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    program = lowered(name)
    cpu, t0 = time.process_time(), time.perf_counter()
    program.compile()
    print(json.dumps({"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - cpu}))


def compile_once(name: str, tree: Path | None) -> dict:
    from bench_first_run import tree_env

    out = subprocess.run(
        [sys.executable, __file__, "--child", name],
        env=tree_env(tree),
        cwd=tree or ROOT,
        capture_output=True,
        text=True,
    )
    if out.returncode:
        sys.exit(f"compiling {name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="compiles per program and tree; medians")
    ap.add_argument("--compare", type=Path, help="another jaxquad source tree, run alternately")
    ap.add_argument("--programs", nargs="+", choices=PROGRAMS, default=list(PROGRAMS))
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-compile.json")
    ap.add_argument("--child", choices=PROGRAMS, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child)
        return
    from bench_first_run import medians

    from jaxquad.sweep.storage import write_atomic

    trees = {"this": None} | ({"compare": args.compare.resolve()} if args.compare else {})
    runs = {(p, t): [] for p in args.programs for t in trees}
    for i in range(args.repeats):
        for program in args.programs:
            for name, tree in trees.items():
                r = compile_once(program, tree)
                runs[program, name].append(r)
                line = f"run {i + 1} {program} {name}: {r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU"
                print(line, flush=True)
    results: dict = {}
    for (program, name), rs in runs.items():
        m = results.setdefault(program, {})[name] = medians(trees[name], rs)
        print(f"{program} {name}: median {m['wall_s']:.2f} s wall, {m['cpu_s']:.2f} s CPU")
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": "python benchmarks/bench_compile.py (a fresh process per compile, no compilation cache)",
        "cpu_count": os.cpu_count(),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
