"""The sweep's chunk step in this source tree and, with ``--compare DIR``, in another.

One chunk of ``paper-inertia`` (float32, 64-lane blocks, the tree's own ``chunk_program`` with its
own compiler options) is compiled in a fresh process per tree and round, with JAX's compilation
cache off, and called ``--repeats`` times; the trees take turns, ``--rounds`` rounds each, so that
both see the same machine (on a shared host run times move by up to 2x within minutes). It reports
per tree the compile times, the median and the fastest call per sample-step over all rounds, and
whether the trees' metrics are the same bit for bit. For a change of code, where
``bench_chunk_options`` compares options of one tree in one process; the other tree is e.g. a
``git worktree`` of an earlier commit. One core, as the sweep's per-device figure: ``taskset -c 1``
(the children inherit it); ``JAX_NUM_CPU_DEVICES=2`` with ``--samples 256`` for two devices.

    taskset -c 1 python benchmarks/bench_chunk_step.py [--compare ../old] [--samples 64]
        [--repeats 9] [--rounds 2] [--controller do-afmpc]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def child(controller: str, samples: int, repeats: int) -> None:
    """Compile and time one chunk in this process; print a JSON line."""
    import jax
    import numpy as np

    from jaxquad.study.design import draw_design
    from jaxquad.study.parameters import controller_varies
    from jaxquad.study.parse import load_study
    from jaxquad.sweep.chunk import LANES, chunk_program
    from jaxquad.sweep.inputs import design_rows, loop_inputs
    from jaxquad.sweep.runtime import precision

    jax.config.update("jax_enable_compilation_cache", False)
    study = load_study(ROOT / "studies" / "paper-inertia.toml")
    idx = np.arange(samples)
    with precision(study.precision), jax.default_matmul_precision("highest"):
        inputs = loop_inputs(study, controller, design_rows(draw_design(study), idx), idx)
        kw = {
            "devices": jax.local_device_count(),
            "lanes": LANES,
            "shared_controller": not controller_varies(study, controller),
        }
        t0 = time.perf_counter()
        program = chunk_program.lower(inputs, **kw).compile()
        compile_s = time.perf_counter() - t0
        leaves = jax.tree_util.tree_leaves(program(inputs)[:2])
        metrics = np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in leaves])
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(program(inputs)[:2])
            runs.append((time.perf_counter() - t0) / samples / study.scenario.steps * 1e6)
    digest = hashlib.sha256(metrics.tobytes()).hexdigest()
    record = {"compile_s": compile_s, "us_per_sample_step_runs": runs, "metrics_sha256": digest}
    print(json.dumps(record | {"devices": kw["devices"]}))


def run_child(tree: Path | None, args) -> dict:
    from bench_first_run import tree_env

    cmd = [sys.executable, __file__, "--child", "--controller", args.controller]
    cmd += ["--samples", str(args.samples), "--repeats", str(args.repeats)]
    out = subprocess.run(cmd, env=tree_env(tree), cwd=tree or ROOT, capture_output=True, text=True)
    if out.returncode:
        sys.exit(f"the chunk step in {tree or ROOT} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare", type=Path, help="another jaxquad source tree, run alternately")
    ap.add_argument("--samples", type=int, default=64, help="a multiple of 64 (whole blocks)")
    ap.add_argument("--repeats", type=int, default=9, help="calls per process")
    ap.add_argument("--rounds", type=int, default=2, help="processes per tree, alternated")
    ap.add_argument("--controller", default="do-afmpc")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-chunk-step.json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.controller, args.samples, args.repeats)
        return
    from bench_closed_loop import machine_record

    from jaxquad.sweep.runtime import usable_cores
    from jaxquad.sweep.storage import write_atomic

    trees = {"this": None} | ({"compare": args.compare.resolve()} if args.compare else {})
    rounds = {name: [] for name in trees}
    for i in range(args.rounds):
        # The trees' order alternates too: a process's place in a round is no advantage.
        for name in list(trees)[:: 1 if i % 2 == 0 else -1]:
            r = run_child(trees[name], args)
            rounds[name].append(r)
            print(
                f"round {i + 1} {name}: compile {r['compile_s']:.2f} s, median "
                f"{statistics.median(r['us_per_sample_step_runs']):.2f}, fastest "
                f"{min(r['us_per_sample_step_runs']):.2f} us per sample-step",
                flush=True,
            )
    results = {}
    for name, rs in rounds.items():
        runs = [t for r in rs for t in r["us_per_sample_step_runs"]]
        results[name] = {
            "tree": str(trees[name] or ROOT),
            "compile_s_runs": [r["compile_s"] for r in rs],
            "us_per_sample_step_median": statistics.median(runs),
            "us_per_sample_step_min": min(runs),
            "us_per_sample_step_runs": runs,
            "metrics_sha256": sorted({r["metrics_sha256"] for r in rs}),
        }
        print(f"{name}: median {statistics.median(runs):.2f}, fastest {min(runs):.2f} us per sample-step")
    same = len({d for r in results.values() for d in r["metrics_sha256"]}) == 1
    if args.compare:
        print(f"metrics the same bit for bit in both trees: {same}")
    # Which machine and how many of its cores the children could use (taskset -c 1 is the one-core
    # figure: the children inherit it), with the date.
    record = {
        **machine_record(),
        "usable_cores": usable_cores(),
        "command": "python benchmarks/bench_chunk_step.py",
        "controller": args.controller,
        "samples": args.samples,
        "devices": rounds["this"][0]["devices"],
        "metrics_bit_for_bit": same,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
