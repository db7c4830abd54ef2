"""The QP as the sweep solves it: DO-AFMPC's closed-loop QPs in 64-lane blocks.

1. Record the QPs of ``--plants`` closed loops of ``--steps`` steps (the tracking scenario with a
   0.05 N m disturbance, inertias within +-10%; ``bench_profile.record``), with their warm starts.
2. Arrange them as a sweep meets them: a 64-lane block is 64 plants at one time step (the slow
   steps come together, as at a reference step), and solve every block with ``solve_qp`` under
   ``vmap``, the blocks in a ``lax.map``, as ``jaxquad.sweep.chunk`` does.
3. Time that for each ``--batch-tail`` (0: the plain vmap, every lane runs the whole solve for as
   long as the slowest; 8, the default: the lanes the first polish pass leaves are finished in
   groups), in the same run, and check that they give the same answers.

Run it pinned to one core for stable figures (the machine is shared): the blocks run one after the
other on one device, as each device of a sweep runs its own.

    taskset -c 1 python benchmarks/bench_qp.py [--plants 128] [--steps 150] [--repeats 15]
        [--batch-tail 0 8] [--dtype float32]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX)
import bench_profile as bp  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxquad.qp import solve_qp  # noqa: E402
from jaxquad.sweep.storage import write_atomic  # noqa: E402

LANES = 64
FIELDS = ("H", "g", "C", "lower", "upper", "warm_start")


def blocks(problem, plants: int, steps: int):
    """(blocks, 64, ...) arrays: each block 64 plants at one time step."""
    out = []
    for name in FIELDS:
        v = np.asarray(getattr(problem, name))
        v = v.reshape(plants, steps, *v.shape[1:]).swapaxes(0, 1).reshape(plants * steps, *v.shape[1:])
        out.append(jax.numpy.asarray(v.reshape(-1, LANES, *v.shape[1:])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plants", type=int, default=128, help="closed loops recorded (a multiple of 64)")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--batch-tail", type=int, nargs="+", default=[0, 8])
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-qp.json"))
    args = ap.parse_args()
    if args.plants % LANES:
        ap.error(f"--plants must be a multiple of {LANES}")
    dtype = np.dtype(args.dtype).type
    n = args.plants * args.steps
    ctrl, _, _, rec, closed_loop = bp.record(dtype, n, args.steps)
    data = blocks(rec["problem"], args.plants, args.steps)
    cases, answers = [], {}
    for tail in args.batch_tail:

        def one(H, g, C, lo, up, ws, tail=tail):
            return solve_qp(
                H, g, C, lo, up, warm_start=ws, max_iter=ctrl.qp_max_iter, tol=ctrl.qp_tol, batch_tail=tail
            )

        fn = jax.jit(lambda *a, one=one: jax.lax.map(lambda b: jax.vmap(one)(*b), a))
        t0 = time.perf_counter()
        compiled = fn.lower(*data).compile()
        compile_s = time.perf_counter() - t0
        median, runs = cl.time_runs(compiled, data, args.repeats)
        sol = compiled(*data)
        answers[tail] = np.asarray(sol.x)
        iters = np.asarray(sol.iterations)
        case = {
            "batch_tail": tail,
            "us_per_qp": median / n * 1e6,
            "runs_us_per_qp": [t / n * 1e6 for t in runs],
            "compile_s": compile_s,
            "converged_fraction": float(np.mean(np.asarray(sol.converged))),
            "iterations_mean": float(iters.mean()),
            "iterations_block_max_mean": float(iters.max(axis=1).mean()),
        }
        cases.append(case)
        print(
            f"batch_tail={tail:<3} {case['us_per_qp']:6.2f} us/QP (median of {args.repeats})  compile "
            f"{compile_s:4.1f} s  converged {case['converged_fraction']:.4f}  iterations: mean "
            f"{case['iterations_mean']:.2f}, slowest lane of a block {case['iterations_block_max_mean']:.1f}",
            flush=True,
        )
    first = answers[args.batch_tail[0]]
    same = {str(t): float(np.max(np.abs(a - first))) for t, a in answers.items()}
    print(f"max |x - x(batch_tail={args.batch_tail[0]})|: {same}")
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": cl.machine_record(),
        "dtype": args.dtype,
        "qps": n,
        "lanes": LANES,
        "closed_loop": closed_loop,
        "cases": cases,
        "max_abs_x_difference": same,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
