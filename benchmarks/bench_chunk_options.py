"""The chunk step under XLA's options: ``COMPILER_OPTIONS`` against the same without one entry.

One DO-AFMPC chunk of ``paper-inertia`` (float32, 64-lane blocks), compiled once with jaxquad's
``COMPILER_OPTIONS`` and once without the option ``--without`` names (default: the small-loop
hoisting), both in this process; then the two programs are called alternately, ``--repeats`` times
each, so that both see the same machine (on a shared host run times move by up to 2x within
minutes). It reports the compile time of each, the median and the fastest call per sample-step, and
whether the two programs' metrics are the same bit for bit (they are not where an option changes
rounding). One core, as the sweep's per-device figure: ``taskset -c 1``.

    taskset -c 1 python benchmarks/bench_chunk_options.py [--samples 64] [--repeats 9]
        [--controller do-afmpc] [--without xla_backend_extra_options]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from jaxquad.study.design import draw_design
from jaxquad.study.parameters import controller_varies
from jaxquad.study.parse import load_study
from jaxquad.sweep.chunk import LANES, chunk_program
from jaxquad.sweep.inputs import design_rows, loop_inputs
from jaxquad.sweep.runtime import COMPILER_OPTIONS, precision, usable_cores
from jaxquad.sweep.storage import write_atomic

ROOT = Path(__file__).resolve().parent.parent
STATICS = ("with_trajectory", "devices", "lanes", "shared_controller")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=LANES, help="a multiple of 64 (whole blocks)")
    ap.add_argument("--repeats", type=int, default=9, help="calls of each program, alternated")
    ap.add_argument("--controller", default="do-afmpc")
    ap.add_argument("--without", default="xla_backend_extra_options", choices=sorted(COMPILER_OPTIONS))
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-chunk-options.json")
    args = ap.parse_args()
    study = load_study(ROOT / "studies" / "paper-inertia.toml")
    idx = np.arange(args.samples)
    variants = {
        "COMPILER_OPTIONS": dict(COMPILER_OPTIONS),
        f"without {args.without}": {k: v for k, v in COMPILER_OPTIONS.items() if k != args.without},
    }
    devices = jax.local_device_count()
    with precision(study.precision), jax.default_matmul_precision("highest"):
        inputs = loop_inputs(study, args.controller, design_rows(draw_design(study), idx), idx)
        shared = not controller_varies(study, args.controller)
        kw = {"devices": devices, "lanes": LANES, "shared_controller": shared}
        programs, compile_s, metrics = {}, {}, {}
        for name, options in variants.items():
            # chunk_program's own function, jitted with each set of options (its decorator's are one).
            jitted = jax.jit(chunk_program.__wrapped__, static_argnames=STATICS, compiler_options=options)
            t0 = time.perf_counter()
            programs[name] = jitted.lower(inputs, **kw).compile()
            compile_s[name] = time.perf_counter() - t0
            leaves = jax.tree_util.tree_leaves(programs[name](inputs)[:2])
            metrics[name] = np.concatenate([np.ravel(np.asarray(v, float)) for v in leaves])
            print(f"{name}: compile {compile_s[name]:.2f} s", flush=True)
        per_step = {name: [] for name in programs}
        steps = study.scenario.steps
        for _ in range(args.repeats):
            for name, program in programs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(program(inputs)[:2])
                per_step[name].append((time.perf_counter() - t0) / args.samples / steps * 1e6)
    a, b = metrics.values()
    same = bool(np.array_equal(a, b, equal_nan=True))
    results = {}
    for name, runs in per_step.items():
        results[name] = {
            "options": json.dumps(variants[name], sort_keys=True),
            "compile_s": compile_s[name],
            "us_per_sample_step_median": statistics.median(runs),
            "us_per_sample_step_min": min(runs),
            "us_per_sample_step_runs": runs,
        }
        print(f"{name}: median {statistics.median(runs):.2f}, fastest {min(runs):.2f} us per sample-step")
    print(f"metrics the same bit for bit: {same}")
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": "python benchmarks/bench_chunk_options.py",
        "controller": args.controller,
        "samples": args.samples,
        "devices": devices,
        "usable_cores": usable_cores(),
        "metrics_bit_for_bit": same,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
