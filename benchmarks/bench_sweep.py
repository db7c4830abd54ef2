"""Sweep throughput: samples per second of `paper-inertia` with DO-AFMPC, and peak memory.

Each case runs in a fresh process (so peak RSS, from ``resource.getrusage``, is that case's own and
compile time is included as a user sees it), at 1,000 and 10,000 samples, on 1 and on 2 CPU devices
(one per core; a chunk's 64-lane blocks are sharded over them).

    python benchmarks/bench_sweep.py [--samples 1000 10000] [--devices 1 2] [--chunk-size 256]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxquad.storage import write_atomic

ROOT = Path(__file__).resolve().parent.parent
CASE = """
import json, resource, sys, time
from jaxquad.sweep import run_sweep, use_cpu_devices
assert use_cpu_devices({devices}) == {devices}
t0 = time.perf_counter()
df = run_sweep({study!r}, samples={samples}, out={out!r}, chunk_size={chunk}, devices={devices},
               controllers=["do-afmpc"], progress=False)
wall = time.perf_counter() - t0
self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"wall_s": wall, "rows": len(df), "diverged": int(df["diverged"].sum()),
                   "peak_rss_mib": self_kb / 1024}}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--chunk-size", type=int, default=256)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-sweep.json")
    args = ap.parse_args()
    study = str(ROOT / "studies" / "paper-inertia.toml")
    results = []
    for n in args.samples:
        for w in args.devices:
            with tempfile.TemporaryDirectory() as tmp:
                code = CASE.format(
                    study=study, samples=n, out=str(Path(tmp) / "run"), chunk=args.chunk_size, devices=w
                )
                out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            r.update(samples=n, devices=w, chunk_size=args.chunk_size, samples_per_s=n / r["wall_s"])
            results.append(r)
            print(
                f"paper-inertia do-afmpc  {n:>6} samples  {w} device(s)  {r['wall_s']:7.1f} s  "
                f"{r['samples_per_s']:7.1f} samples/s (compile included)  peak RSS "
                f"{r['peak_rss_mib']:.0f} MiB",
                flush=True,
            )
    record = {"date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "cpu_count": os.cpu_count(), "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
