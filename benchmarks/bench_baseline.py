"""jaxquad against a plain Python/numpy closed loop with an established QP solver.

The baseline (``benchmarks/baseline_numpy.py``) is the same DO-AFMPC closed loop, one plant at a
time, with OSQP (set up once, ``update`` + warm start per sample) and, for comparison, DAQP
(``Model`` set up once, ``update`` per sample); ``tests/test_baseline.py`` checks that it computes
the same trajectory as ``jaxquad.simulate``. Its time per step includes the solver setup of each
loop (once per loop, as a user pays it), amortised over the loop's steps.

In the same run: jaxquad's unbatched jitted loop and its vmapped batch (float32 and float64, one
device and sharded over all), compile time excluded; and the unbatched loop again in processes of
their own, with XLA's sequential schedule as ``jaxquad simulate`` runs it
(:func:`jaxquad.sweep.runtime.use_sequential_schedule`) and with the single-loop compiler
(:func:`jaxquad.sweep.runtime.use_single_loop_compiler`): XLA's flags are per process. And
``jaxquad sweep`` itself (:func:`sweep_case`): the marginal cost per step of ``paper-inertia``'s
DO-AFMPC loops through ``run_sweep`` on all devices (the sweep of the larger of ``--sweep-samples``
less that of the smaller, per step between them, the certificate and storage included), compiled
first, in this process. The ratios ``baseline us/step / jaxquad us/step`` go to
reports/bench-baseline.json, against each solver and against the faster one.

    python benchmarks/bench_baseline.py [--steps 150] [--repeats 5] [--batch 10000] [--devices 1 2]
        [--sweep-samples 1000 11000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX: x64 available, one CPU device per core)
import jax  # noqa: E402
import numpy as np  # noqa: E402
from baseline_numpy import run_baseline  # noqa: E402

from jaxquad.sweep.storage import write_atomic  # noqa: E402


def bench_baseline(solver: str, steps: int, repeats: int, controller: str = "do-afmpc") -> dict:
    ctrl, scen, pl = cl.closed_loop_inputs(controller, np.float64, None, steps)
    run_baseline(ctrl, scen, pl, solver=solver)  # warm-up: imports, first allocations
    times, iters = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = run_baseline(ctrl, scen, pl, solver=solver)
        times.append(time.perf_counter() - t0)
        iters = traj.qp_iterations  # (the numpy baseline's own trajectory)
    median = statistics.median(times)
    return {
        "solver": solver,
        "controller": controller,
        "dtype": "float64",
        "steps": steps,
        "median_run_s": median,
        "runs_s": times,
        "us_per_step": median / steps * 1e6,
        "qp_iterations_mean": float(np.mean(iters)),
        "qp_iterations_max": int(np.max(iters)),
    }


#: XLA's flags of a case (``xla_flags`` in the JSON) -> the jaxquad.sweep.runtime call that sets them.
FLAG_SETS = {"sequential": "use_sequential_schedule", "single-loop": "use_single_loop_compiler"}

UNBATCHED = """
import json, sys
sys.path.insert(0, {here!r})
from jaxquad.sweep import runtime
in_force = getattr(runtime, {call!r})()  # before JAX's first operation
import numpy as np
import bench_closed_loop as cl
cases = [cl.bench_case("do-afmpc", dtype, None, {steps}, {repeats}) for dtype in (np.float32, np.float64)]
print(json.dumps([dict(c, xla_flags={name!r} if in_force else "default") for c in cases]))
"""


def unbatched_cases(name: str, steps: int, repeats: int) -> list[dict]:
    """The unbatched loops in a new process with the XLA flags ``name`` of :data:`FLAG_SETS`."""
    here = str(Path(__file__).resolve().parent)
    code = UNBATCHED.format(here=here, call=FLAG_SETS[name], name=name, steps=steps, repeats=repeats)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def sweep_case(samples: tuple[int, int], repeats: int) -> dict:
    """``jaxquad sweep studies/paper-inertia.toml --controllers do-afmpc`` in this process on all its
    devices, at two sample counts: the marginal cost per simulated step, (T(large) - T(small)) /
    ((large - small) x steps), each T the median of ``repeats`` runs after one that compiles. The
    study's own steps (150), whatever ``--steps`` says: compare it with baselines of 150 steps."""
    import tempfile

    from jaxquad import sweep
    from jaxquad.study import load_study

    study = Path(__file__).resolve().parents[1] / "studies" / "paper-inertia.toml"
    spec = load_study(study)
    steps = spec.scenario.steps
    walls = {}
    with tempfile.TemporaryDirectory() as tmp:

        def run(n: int, name: str) -> float:
            t0 = time.perf_counter()
            sweep.run_sweep(study, out=Path(tmp) / name, samples=n, controllers=["do-afmpc"], progress=False)
            return time.perf_counter() - t0

        for n in samples:  # each size's programs compiled first (a small chunk may run on one device)
            run(n, f"compile-{n}")
        for n in samples:
            walls[n] = [run(n, f"{n}-{i}") for i in range(repeats)]
    small, large = (statistics.median(walls[n]) for n in samples)
    return {
        "controller": "do-afmpc",
        "dtype": spec.precision,
        "batch": samples[1] - samples[0],
        "batched": True,
        "sweep": True,
        "devices": jax.local_device_count(),
        "steps": steps,
        "samples": list(samples),
        "runs_s": {str(n): walls[n] for n in samples},
        "us_per_step": (large - small) / ((samples[1] - samples[0]) * steps) * 1e6,
        "xla_flags": "default",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=10_000)
    ap.add_argument("--devices", type=int, nargs="+", default=sorted({1, jax.local_device_count()}))
    ap.add_argument("--solvers", nargs="+", default=["osqp", "daqp"])
    ap.add_argument("--sweep-samples", type=int, nargs=2, default=[1000, 11000], metavar=("SMALL", "LARGE"))
    ap.add_argument("--out", type=Path, default=Path("reports/bench-baseline.json"))
    args = ap.parse_args()

    baselines = []
    for solver in args.solvers:
        b = bench_baseline(solver, args.steps, args.repeats)
        baselines.append(b)
        print(
            f"baseline numpy + {solver:<5} float64 1 loop   {b['us_per_step']:10.1f} us/step   "
            f"QP iterations mean {b['qp_iterations_mean']:.1f}, max {b['qp_iterations_max']}",
            flush=True,
        )
    best = min(baselines, key=lambda b: b["us_per_step"])
    cases = []
    for dtype in (np.float32, np.float64):
        cases.append(cl.bench_case("do-afmpc", dtype, None, args.steps, args.repeats))
        for devices in args.devices:
            if args.batch % devices == 0:
                cases.append(
                    cl.bench_case("do-afmpc", dtype, args.batch, args.steps, args.repeats, devices=devices)
                )
    cases = [dict(c, xla_flags="default") for c in cases]
    for name in FLAG_SETS:
        cases += unbatched_cases(name, args.steps, args.repeats)
    cases.append(sweep_case(tuple(args.sweep_samples), args.repeats))
    for c in cases:
        c["speedup"] = {b["solver"]: b["us_per_step"] / c["us_per_step"] for b in baselines}
        c["speedup_vs_fastest_baseline"] = best["us_per_step"] / c["us_per_step"]
        kind = "1 loop, unbatched" if not c["batched"] else f"vmap x{c['batch']}, {c['devices']} dev"
        if c.get("sweep"):
            kind = f"jaxquad sweep, marginal, {c['devices']} dev"
        kind += "" if c["xla_flags"] == "default" else f", {c['xla_flags']}"
        ratios = "  ".join(f"x{v:9.1f} vs {k}" for k, v in c["speedup"].items())
        print(
            f"jaxquad do-afmpc {c['dtype']:<8} {kind:<30} {c['us_per_step']:9.3f} us/step   {ratios}",
            flush=True,
        )
    record = {
        **cl.machine_record(),
        "repeats": args.repeats,
        "baselines": baselines,
        "fastest_baseline": best["solver"],
        "jaxquad_cases": cases,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
