"""The QP without a warm start: random MPC-shaped QPs with cond(H) 30-500, vmapped.

Cases, in the same run, on the same instances (``tests/qp_instances.conditioned_instances``):

- ``max_iter=200, batch_tail=0``: a tenth of the default budget, a plain vmap (every lane runs as
  long as the slowest one); some lanes stop unconverged;
- ``max_iter=2000, batch_tail=0``: the default budget, plain vmap;
- ``max_iter=2000`` (defaults): every lane runs the first ``--shared`` iterations (the solver's
  constant ``_COLD_SHARED_ITERATIONS``, set here for the measurement) and the lanes still running
  finish in groups.

It checks that the grouped cases give the plain vmap's answers bit for bit.

    taskset -c 1 python benchmarks/bench_qp_cold.py [--count 2000] [--repeats 5]
        [--shared 50 100 200] [--dtype float64]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX)
import jax  # noqa: E402
import numpy as np  # noqa: E402
from qp_instances import conditioned_instances  # noqa: E402

from jaxquad import qp  # noqa: E402
from jaxquad.sweep.storage import write_atomic  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=2000, help="QPs, solved as one vmapped batch")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--shared", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float64")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-qp-cold.json"))
    args = ap.parse_args()
    dtype = np.dtype(args.dtype).type
    data = [jax.numpy.asarray(a, dtype) for a in conditioned_instances(seed=0, count=args.count)]
    default_shared = qp._COLD_SHARED_ITERATIONS
    cases, reference = [], None
    plan = [(200, 0, None), (2000, 0, None)] + [(2000, 8, s) for s in args.shared]
    for max_iter, tail, shared in plan:
        qp._COLD_SHARED_ITERATIONS = default_shared if shared is None else shared
        qp._cold_solver.cache_clear()
        fn = jax.jit(jax.vmap(functools.partial(qp.solve_qp, max_iter=max_iter, batch_tail=tail)))
        t0 = time.perf_counter()
        compiled = fn.lower(*data).compile()
        compile_s = time.perf_counter() - t0
        median, runs = cl.time_runs(compiled, data, args.repeats)
        sol = compiled(*data)
        iters = np.asarray(sol.iterations)
        same = None
        if max_iter == 2000 and tail == 0:
            reference = sol
        elif reference is not None:
            same = all(
                np.array_equal(np.asarray(a), np.asarray(b))
                for a, b in zip(jax.tree.leaves(sol), jax.tree.leaves(reference), strict=True)
            )
        case = {
            "max_iter": max_iter,
            "batch_tail": tail,
            "shared_iterations": shared,
            "us_per_qp": median / args.count * 1e6,
            "runs_us_per_qp": [t / args.count * 1e6 for t in runs],
            "compile_s": compile_s,
            "converged_fraction": float(np.mean(np.asarray(sol.converged))),
            "iterations_mean": float(iters.mean()),
            "iterations_max": int(iters.max()),
            "bitwise_equal_to_plain": same,
        }
        cases.append(case)
        print(
            f"max_iter={max_iter:<5} batch_tail={tail} shared={shared}  {case['us_per_qp']:7.1f} us/QP "
            f"(median of {args.repeats})  compile {compile_s:4.1f} s  converged "
            f"{case['converged_fraction']:.4f}  iterations mean {case['iterations_mean']:.1f}, max "
            f"{case['iterations_max']}  same as plain: {same}",
            flush=True,
        )
    qp._COLD_SHARED_ITERATIONS = default_shared
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": cl.machine_record(),
        "dtype": args.dtype,
        "qps": args.count,
        "cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
