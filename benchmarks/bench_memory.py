"""Peak resident memory of a large sweep (the target: 1,000,000 samples of one controller in <= 2 GiB).

Two measurements, each in a fresh process (peak RSS from ``resource.getrusage``, so it is that
process's own, JAX and the compiled program included):

- ``stream``: ``jaxquad.sweep.run_sweep`` of ``paper-inertia`` with one controller and
  ``--samples`` samples (default 1,000,000), end to end: chunks computed and written one by one,
  then consolidated into results.parquet and summary.csv.
- ``consolidate``: only what ``run_sweep`` does after the chunks (``RunDir.read_chunks``, which
  concatenates every chunk in memory, the sort, results.parquet, summary.csv) at
  ``--consolidate`` sizes (default 10k, 100k, 1M), from chunk files made by replicating the chunks
  of one small real sweep. It takes seconds instead of hours, and shows how the consolidation's
  memory grows with the number of samples; a straight-line fit extrapolates it.

    python benchmarks/bench_memory.py [--samples 1000000] [--consolidate 10000 100000 1000000]
        [--controller do-afmpc] [--chunk-size 4096] [--skip-stream]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxquad.sweep.storage import write_atomic

ROOT = Path(__file__).resolve().parent.parent
STUDY = ROOT / "studies" / "paper-inertia.toml"

STREAM = """
import json, resource, time
from jaxquad.sweep import run_sweep, use_cpu_devices
use_cpu_devices()
t0 = time.perf_counter()
df = run_sweep({study!r}, samples={samples}, out={out!r}, chunk_size={chunk}, controllers=[{controller!r}],
               progress=False).results
wall = time.perf_counter() - t0
print(json.dumps({{"wall_s": wall, "rows": len(df), "peak_rss_mib":
                   resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""

# The tail of a sweep, verbatim in effect (jaxquad/sweep/engine.py): read and check, sort, write, summarise.
CONSOLIDATE = """
import json, resource, time
from pathlib import Path
import numpy as np
import jaxquad.sweep  # the same imports as a sweep (JAX included), so the baseline RSS matches
from jaxquad.analysis.summary import summarise
from jaxquad.sweep.storage import RunDir
out = Path({out!r})
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t0 = time.perf_counter()
run = RunDir(out, {{}})
chunks = [np.arange(s, min(s + {chunk}, {samples})) for s in range(0, {samples}, {chunk})]
results = run.read_chunks([{controller!r}], chunks)
run.write_output("results.parquet", results)
run.write_output("summary.csv", summarise(results))
print(json.dumps({{"wall_s": time.perf_counter() - t0, "rows": len(results),
                   "frame_mib": results.memory_usage(deep=True).sum() / 2**20,
                   "rss_before_mib": rss0,
                   "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def _run(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def stream(samples: int, controller: str, chunk: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        code = STREAM.format(
            study=str(STUDY), samples=samples, out=str(Path(tmp) / "run"), chunk=chunk, controller=controller
        )
        r = _run(code)
    r.update(case="stream", samples=samples, controller=controller, chunk_size=chunk)
    return r


def consolidate(sizes: list[int], controller: str, chunk: int) -> list[dict]:
    """Consolidation alone, at each size, from replicated chunks of one small real sweep."""
    import pandas as pd

    results = []
    with tempfile.TemporaryDirectory() as tmp:
        seed_run = Path(tmp) / "seed"
        _run(
            STREAM.format(
                study=str(STUDY), samples=chunk, out=str(seed_run), chunk=chunk, controller=controller
            )
        )
        template = pd.read_parquet(seed_run / "chunks" / f"{controller}-000000.parquet")
        for n in sizes:
            out = Path(tmp) / f"n{n}"
            (out / "chunks").mkdir(parents=True)
            n_chunks = -(-n // chunk)
            for i in range(n_chunks):
                part = template.iloc[: min(chunk, n - i * chunk)].copy()
                part["sample"] = part["sample"] + i * chunk
                part.to_parquet(out / "chunks" / f"{controller}-{i:06d}.parquet", index=False)
            r = _run(CONSOLIDATE.format(out=str(out), controller=controller, chunk=chunk, samples=n))
            r.update(
                case="consolidate",
                samples=n,
                controller=controller,
                chunk_size=chunk,
                columns=len(template.columns),
            )
            results.append(r)
            shutil.rmtree(out)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1_000_000, help="samples of the end-to-end stream case")
    ap.add_argument("--consolidate", type=int, nargs="*", default=[10_000, 100_000, 1_000_000])
    ap.add_argument("--controller", default="do-afmpc")
    ap.add_argument("--chunk-size", type=int, default=4096)
    ap.add_argument("--skip-stream", action="store_true")
    ap.add_argument("--limit-mib", type=float, default=2048.0, help="the target, for the verdict")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-memory.json")
    args = ap.parse_args()

    results = []
    if args.consolidate:
        for r in consolidate(args.consolidate, args.controller, args.chunk_size):
            results.append(r)
            print(
                f"consolidate {r['samples']:>9} rows  frame {r['frame_mib']:8.1f} MiB  peak RSS "
                f"{r['peak_rss_mib']:8.1f} MiB (process before: {r['rss_before_mib']:.0f} MiB)  "
                f"{r['wall_s']:6.1f} s",
                flush=True,
            )
    fit = None
    cons = [r for r in results if r["case"] == "consolidate"]
    if len(cons) >= 2:
        a, b = cons[-2], cons[-1]
        per_row = (b["peak_rss_mib"] - a["peak_rss_mib"]) / (b["samples"] - a["samples"])
        fit = {
            "mib_per_million_rows": per_row * 1e6,
            "intercept_mib": b["peak_rss_mib"] - per_row * b["samples"],
        }
        est = fit["intercept_mib"] + per_row * args.samples
        fit["estimate_mib_at_samples"] = est
        print(
            f"consolidation: {fit['mib_per_million_rows']:.0f} MiB per million rows; at {args.samples} "
            f"samples about {est:.0f} MiB peak (target {args.limit_mib:.0f} MiB)"
        )
    if not args.skip_stream:
        t0 = time.perf_counter()
        r = stream(args.samples, args.controller, args.chunk_size)
        results.append(r)
        verdict = "within" if r["peak_rss_mib"] <= args.limit_mib else "OVER"
        print(
            f"stream {args.samples} samples of {args.controller}: peak RSS {r['peak_rss_mib']:.0f} MiB "
            f"({verdict} {args.limit_mib:.0f} MiB), {r['wall_s']:.1f} s "
            f"({time.perf_counter() - t0:.1f} s with start-up)",
            flush=True,
        )
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "cpu_count": os.cpu_count(),
        "limit_mib": args.limit_mib,
        "fit": fit,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
