"""Closed-loop throughput, latency and compile time.

Measures:
- throughput: a vmapped batch of DO-AFMPC closed loops (default 10,000 loops of 150 steps),
  float32 and float64, amortised microseconds per simulated control step; on one CPU device and
  sharded over all of them (one per core, ``jax.shard_map`` over the batch, as the sweep does);
- latency: one closed loop, unbatched and jitted, microseconds per control step;
- compile time: lower and compile, separately, of the unbatched and of the batched closed loop of
  every controller (float32), excluded from the throughput figures.

On a GPU machine (``pip install -e ".[gpu,bench]"``) the same command runs on the GPU, JAX's default
backend; the JSON records the backend and device kind.

Timings are medians of ``--repeats`` runs after one warm-up run; compare only figures from the
same run on the same, otherwise idle machine.

    python benchmarks/bench_closed_loop.py [--batch 10000] [--steps 150] [--repeats 5]
        [--devices 1 2] [--controllers pid mpc afmpc do-afmpc] [--skip-compile]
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
# One CPU device per core, so the batch can be sharded over both cores; must precede any JAX op.
jax.config.update("jax_num_cpu_devices", os.cpu_count() or 1)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, PartitionSpec  # noqa: E402

import jaxquad  # noqa: E402
from jaxquad.controllers import CONTROLLER_NAMES, make_controller  # noqa: E402
from jaxquad.scenario import paper_scenario  # noqa: E402
from jaxquad.simulate import plant, simulate  # noqa: E402
from jaxquad.sweep.storage import write_atomic  # noqa: E402

NOMINAL = np.array([0.029, 0.029, 0.055])


def time_runs(fn, args, repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``fn(*args)`` over ``repeats`` runs, after one untimed warm-up run."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times


def closed_loop_inputs(controller: str, dtype, batch: int | None, steps: int, seed: int = 0):
    """(controller, scenario, plant): the tracking scenario with a 0.05 N m disturbance; a batch of
    plants with inertias drawn within +-10% of nominal (None: one nominal plant)."""
    ctrl = make_controller(controller, dtype=dtype)
    scen = paper_scenario("tracking", disturbance_amplitude=0.05, steps=steps, dtype=dtype)
    if batch is None:
        return ctrl, scen, plant(NOMINAL, dtype=dtype)
    rng = np.random.default_rng(seed)
    inertias = jnp.asarray(NOMINAL * rng.uniform(0.9, 1.1, (batch, 3)), dtype)
    return ctrl, scen, jax.vmap(lambda j: plant(j, dtype=dtype))(inertias)


def closed_loop_function(batched: bool, devices: int = 1):
    """The function timed: simulate (unbatched) or vmap(simulate) over the plants, optionally
    sharded over the first ``devices`` CPU devices. Returns the RMSE only, so that the time is
    the loop's and not the transfer of trajectories."""

    def one(ctrl, scen, pl):
        return simulate(ctrl, scen, pl).metrics.rmse_rad

    if not batched:
        return one
    fn = jax.vmap(one, in_axes=(None, None, 0))
    if devices > 1:
        mesh = Mesh(np.array(jax.local_devices()[:devices]), ("b",))
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec("b")),
            out_specs=PartitionSpec("b"),
            check_vma=False,  # a scan's initial carry is device-invariant
        )
    return fn


def lower_and_compile(fn, args) -> tuple[object, float, float]:
    """(compiled, lower_s, compile_s)."""
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, t1 - t0, time.perf_counter() - t1


def bench_case(
    controller: str, dtype, batch: int | None, steps: int, repeats: int, *, devices: int = 1, seed: int = 0
) -> dict:
    """One throughput (batch) or latency (batch None) case."""
    args = closed_loop_inputs(controller, dtype, batch, steps, seed)
    fn = closed_loop_function(batch is not None, devices)
    compiled, lower_s, compile_s = lower_and_compile(fn, args)
    median, runs = time_runs(compiled, args, repeats)
    n_loops = 1 if batch is None else batch
    return {
        "controller": controller,
        "dtype": np.dtype(dtype).name,
        "batch": n_loops,
        "batched": batch is not None,
        "devices": devices,
        "steps": steps,
        "lower_s": lower_s,
        "compile_s": compile_s,
        "median_run_s": median,
        "runs_s": runs,
        "us_per_step": median / (n_loops * steps) * 1e6,
    }


def compile_case(controller: str, dtype, batch: int | None, steps: int) -> dict:
    """Lower and compile time of one controller's closed loop (no run)."""
    args = closed_loop_inputs(controller, dtype, batch, steps)
    _, lower_s, compile_s = lower_and_compile(closed_loop_function(batch is not None), args)
    return {
        "controller": controller,
        "dtype": np.dtype(dtype).name,
        "batch": 1 if batch is None else batch,
        "batched": batch is not None,
        "steps": steps,
        "lower_s": lower_s,
        "compile_s": compile_s,
        "total_s": lower_s + compile_s,
    }


def machine_record() -> dict:
    return {
        "jaxquad": jaxquad.__version__,
        "jax": jax.__version__,
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--controller", default="do-afmpc", help="controller of the throughput cases")
    ap.add_argument("--devices", type=int, nargs="+", default=sorted({1, jax.local_device_count()}))
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLER_NAMES), help="compile-time cases")
    ap.add_argument("--skip-compile", action="store_true", help="no per-controller compile-time cases")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-closed-loop.json"))
    args = ap.parse_args()

    results = []
    for dtype in (np.float32, np.float64):
        r = bench_case(args.controller, dtype, None, args.steps, args.repeats)
        results.append(r)
        print(
            f"{r['controller']:<9} {r['dtype']:<8} 1 loop, unbatched        "
            f"compile {r['compile_s']:6.2f} s   run {r['median_run_s'] * 1e3:9.2f} ms   "
            f"{r['us_per_step']:9.3f} us/step",
            flush=True,
        )
        for devices in args.devices:
            if args.batch % devices:
                print(f"skip {devices} devices: --batch {args.batch} is not a multiple", flush=True)
                continue
            r = bench_case(args.controller, dtype, args.batch, args.steps, args.repeats, devices=devices)
            results.append(r)
            print(
                f"{r['controller']:<9} {r['dtype']:<8} vmap x{args.batch:<7} {devices} device(s) "
                f"compile {r['compile_s']:6.2f} s   run {r['median_run_s'] * 1e3:9.2f} ms   "
                f"{r['us_per_step']:9.3f} us/step",
                flush=True,
            )
    compile_results = []
    if not args.skip_compile:
        for name in args.controllers:
            for batch in (None, args.batch):
                r = compile_case(name, np.float32, batch, args.steps)
                compile_results.append(r)
                kind = "unbatched" if batch is None else f"vmap x{batch}"
                print(
                    f"compile {name:<9} float32 {kind:<12} lower {r['lower_s']:6.2f} s  "
                    f"compile {r['compile_s']:6.2f} s  total {r['total_s']:6.2f} s",
                    flush=True,
                )
    record = {**machine_record(), "repeats": args.repeats, "results": results, "compile": compile_results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
