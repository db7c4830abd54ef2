"""Closed-loop throughput baseline: time per simulated control step.

Measures, for float32 and float64:
- one DO-AFMPC closed loop, unbatched and jitted (latency per control step);
- a vmapped batch of DO-AFMPC closed loops (amortised time per simulated step);
with compile time reported separately (lower + compile of the same function).
Timings are medians of several runs on whatever machine runs this; compare
only figures from the same run.

    python benchmarks/bench_closed_loop.py [--batch 1000] [--steps 150] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # float64 available; each case sets its dtype explicitly

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxquad  # noqa: E402
from jaxquad.controllers import make_controller  # noqa: E402
from jaxquad.scenario import paper_scenario  # noqa: E402
from jaxquad.simulate import plant, simulate  # noqa: E402
from jaxquad.storage import write_atomic  # noqa: E402


def _time(fn, args, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def bench_case(controller: str, dtype, batch: int | None, steps: int, repeats: int, seed: int = 0) -> dict:
    ctrl = make_controller(controller, dtype=dtype)
    scen = paper_scenario("tracking", disturbance_amplitude=0.05, steps=steps, dtype=dtype)
    nominal = np.array([0.029, 0.029, 0.055])
    if batch is None:
        plants = plant(nominal, dtype=dtype)
        fn = simulate
    else:
        rng = np.random.default_rng(seed)
        inertias = jnp.asarray(nominal * rng.uniform(0.9, 1.1, (batch, 3)), dtype)
        plants = jax.vmap(lambda j: plant(j, dtype=dtype))(inertias)
        fn = jax.vmap(simulate, in_axes=(None, None, 0))
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(ctrl, scen, plants).compile()
    compile_s = time.perf_counter() - t0
    metrics_fn = lambda *a: compiled(*a).metrics.rmse_rad  # noqa: E731
    median, runs = _time(metrics_fn, (ctrl, scen, plants), repeats)
    n_loops = 1 if batch is None else batch
    return {
        "controller": controller,
        "dtype": np.dtype(dtype).name,
        "batch": n_loops,
        "steps": steps,
        "compile_s": compile_s,
        "median_run_s": median,
        "runs_s": runs,
        "us_per_step": median / (n_loops * steps) * 1e6,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--controller", default="do-afmpc")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-closed-loop.json"))
    args = ap.parse_args()

    results = []
    for dtype in (np.float32, np.float64):
        for batch in (None, args.batch):
            r = bench_case(args.controller, dtype, batch, args.steps, args.repeats)
            results.append(r)
            kind = "1 loop, unbatched" if batch is None else f"vmap x{batch}"
            print(
                f"{r['controller']:<9} {r['dtype']:<8} {kind:<18} compile {r['compile_s']:6.2f} s   "
                f"run {r['median_run_s'] * 1e3:9.2f} ms   {r['us_per_step']:9.3f} us/step "
                f"(median of {args.repeats})",
                flush=True,
            )
    record = {
        "jaxquad": jaxquad.__version__,
        "jax": jax.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
