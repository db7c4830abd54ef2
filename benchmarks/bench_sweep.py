"""Sweep throughput: samples per second of `paper-inertia` with DO-AFMPC, and peak memory.

Each case runs in a fresh process (so peak RSS, from ``resource.getrusage``, is that case's own),
at 1,000 and 10,000 samples, on 1 and on 2 CPU devices (one per core; a chunk's 64-lane blocks are
sharded over them), and optionally on a dask ``LocalCluster`` of N single-threaded worker processes
with one CPU device each (``--cluster N``: the overhead of ``--scheduler`` against the local sweep,
same machine, same run, compile time included). A local case first sweeps one block per device,
which compiles the program every step of its sweep runs (``warmup_s``), then times its sweep: the
marginal cost per simulated step, the largest sweep's time less the smallest's over the samples
between them, then holds no compile time, whose noise (a second or more on a busy host) would
swamp it (``marginal_us_per_step``, per device count).

On a GPU machine (``pip install -e ".[gpu,bench]"``) the local cases run on the GPU(s), the
devices JAX finds first; give wide blocks and large chunks, e.g.
``--devices 1 --lanes 4096 --chunk-size 8192``. The JSON records the device kind.

    python benchmarks/bench_sweep.py [--samples 1000 10000] [--devices 1 2] [--chunk-size N]
        [--lanes 64] [--cluster 2 | --cluster] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxquad.study import load_study
from jaxquad.sweep.storage import write_atomic

ROOT = Path(__file__).resolve().parent.parent
CASE = """
import json, os, resource, sys, time
os.environ["JAX_NUM_CPU_DEVICES"] = "{devices}"  # before JAX is imported; CPU devices only, GPUs are as found
import jax
from jaxquad.sweep import run_sweep, use_cpu_devices
use_cpu_devices()
assert jax.local_device_count() >= {devices}
# A sweep of one block per device first: it traces and compiles the program every step of the
# measured sweep runs (one block per device, whatever the sample count), so wall_s is run time alone.
t0 = time.perf_counter()
run_sweep({study!r}, samples={lanes} * {devices}, out={out!r} + "-warmup", devices={devices},
          lanes={lanes}, controllers=["do-afmpc"], progress=False)
warmup = time.perf_counter() - t0
t0 = time.perf_counter()
df = run_sweep({study!r}, samples={samples}, out={out!r}, chunk_size={chunk}, devices={devices},
               lanes={lanes}, controllers=["do-afmpc"], progress=False).results
wall = time.perf_counter() - t0
self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"wall_s": wall, "warmup_s": warmup, "rows": len(df), "diverged": int(df["diverged"].sum()),
                   "peak_rss_mib": self_kb / 1024, "device_kind": jax.devices()[0].device_kind}}))
"""
CLUSTER_CASE = """
import json, time
from distributed import LocalCluster
from jaxquad.sweep import run_sweep
if __name__ == "__main__":
    # Started (and its workers' imports done) before the clock starts, as a running cluster would be.
    with LocalCluster(n_workers={workers}, threads_per_worker=1, processes=True, dashboard_address=None,
                      env={{"JAX_NUM_CPU_DEVICES": "1"}}) as cl:
        cl.wait_for_workers({workers})
        t0 = time.perf_counter()
        df = run_sweep({study!r}, samples={samples}, out={out!r}, chunk_size={chunk}, lanes={lanes},
                       scheduler=cl.scheduler_address, controllers=["do-afmpc"], progress=False).results
        wall = time.perf_counter() - t0
    print(json.dumps({{"wall_s": wall, "rows": len(df), "diverged": int(df["diverged"].sum()),
                       "device_kind": "cpu"}}))
"""


def run_case(kind: str, w: int, study: str, n: int, args) -> dict:
    """One case in a fresh process; its JSON line."""
    with tempfile.TemporaryDirectory() as tmp:
        fields = dict(
            study=study, samples=n, out=str(Path(tmp) / "run"), chunk=args.chunk_size, lanes=args.lanes
        )
        # A file, not -c: a cluster's worker processes are spawned and re-import __main__.
        script = Path(tmp) / "case.py"
        if kind == "local":
            script.write_text(CASE.format(devices=w, **fields))
        else:
            script.write_text(CLUSTER_CASE.format(workers=w, **fields))
        out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
        if out.returncode:
            sys.exit(f"{kind} case with {w} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def marginal_cost(results: list[dict], steps: int) -> dict[str, float]:
    """Per local device count: the cost of the samples the largest sweep has over the smallest, in
    us per simulated step (both compiled beforehand: what a sweep's size adds, the fixed costs out)."""
    out = {}
    local = [r for r in results if r["mode"] == "local"]
    for w in sorted({r["devices"] for r in local}):
        runs = sorted((r["samples"], r["wall_s"]) for r in local if r["devices"] == w)
        (n0, t0), (n1, t1) = runs[0], runs[-1]
        if n1 > n0:
            out[str(w)] = (t1 - t0) / ((n1 - n0) * steps) * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--chunk-size", type=int, default=None, help="default: the sweep's")
    ap.add_argument("--lanes", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3, help="runs per case; the median run is kept")
    ap.add_argument(
        "--cluster", type=int, nargs="*", default=[2], help="LocalCluster worker counts (none: skip)"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-sweep.json")
    args = ap.parse_args()
    study = str(ROOT / "studies" / "paper-inertia.toml")
    results = []
    cases = [("local", w) for w in args.devices] + [("cluster", w) for w in args.cluster]
    for n in args.samples:
        for kind, w in cases:
            runs = [run_case(kind, w, study, n, args) for _ in range(args.repeats)]
            r = min(runs, key=lambda r: abs(r["wall_s"] - statistics.median(x["wall_s"] for x in runs)))
            r["wall_s_runs"] = [x["wall_s"] for x in runs]
            r.update(samples=n, mode=kind, chunk_size=args.chunk_size, lanes=args.lanes)
            r.update({"devices" if kind == "local" else "workers": w, "samples_per_s": n / r["wall_s"]})
            results.append(r)
            what = f"{w} device(s)" if kind == "local" else f"cluster of {w} worker(s)"
            rss = f"  peak RSS {r['peak_rss_mib']:.0f} MiB" if "peak_rss_mib" in r else ""
            compiled = "compiled beforehand" if kind == "local" else "compile included"
            print(
                f"paper-inertia do-afmpc  {n:>6} samples  {what}  {r['wall_s']:7.1f} s  "
                f"{r['samples_per_s']:7.1f} samples/s (median of {args.repeats}, {compiled})  "
                f"{r['device_kind']}{rss}",
                flush=True,
            )
    marginal = marginal_cost(results, load_study(Path(study)).scenario.steps)
    for w, us in marginal.items():
        print(f"marginal cost on {w} device(s): {us:.2f} us per simulated step")
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpu_count": os.cpu_count(),
        "results": results,
        "marginal_us_per_step": marginal,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
