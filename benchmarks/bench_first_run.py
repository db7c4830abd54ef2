"""The main job's first run: `jaxquad sweep studies/paper-inertia.toml` with nothing compiled yet.

Each run is a fresh process with the compilation cache off (``JAXQUAD_COMPILE_CACHE=0``), into a new
run folder, report included: what a user's first run of the README's main job costs (the target:
at most 30 s). ``--compare DIR`` also runs another source tree of jaxquad (e.g. a
``git worktree`` of an earlier commit), through ``PYTHONPATH``, alternating with this one run by
run, so that both see the same machine; medians of ``--repeats`` runs each.

    python benchmarks/bench_first_run.py [--repeats 3] [--compare ../old-tree]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxquad.sweep.storage import write_atomic

ROOT = Path(__file__).resolve().parent.parent


def tree_env(tree: Path | None) -> dict:
    """The environment of a fresh process that imports jaxquad from ``tree`` (None: this one), with
    the compilation cache off."""
    env = {**os.environ, "JAXQUAD_COMPILE_CACHE": "0"}
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def medians(tree: Path | None, runs: list[dict]) -> dict:
    """The medians of one tree's runs (each ``{"wall_s", "cpu_s"}``), with the runs themselves."""
    return {
        "tree": str(tree or ROOT),
        "wall_s": statistics.median(r["wall_s"] for r in runs),
        "cpu_s": statistics.median(r["cpu_s"] for r in runs),
        "wall_s_runs": [r["wall_s"] for r in runs],
        "cpu_s_runs": [r["cpu_s"] for r in runs],
    }


def first_run(tree: Path | None) -> dict:
    """Wall and CPU seconds of one first run (``tree``: the source tree to import jaxquad from)."""
    env = tree_env(tree)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "jaxquad.cli", "sweep", str(ROOT / "studies" / "paper-inertia.toml")]
        cmd += ["--out", str(Path(tmp) / "run"), "--no-progress"]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        out = subprocess.run(cmd, env=env, cwd=tmp, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if out.returncode:
            sys.exit(f"the first run failed:\n{out.stderr[-3000:]}")
        if not (Path(tmp) / "run" / "report.html").is_file():  # the job includes its report
            sys.exit(f"the first run wrote no report:\n{out.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="runs per tree; medians are reported")
    ap.add_argument("--compare", type=Path, help="another jaxquad source tree, run alternately")
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-first-run.json")
    args = ap.parse_args()
    trees = {"this": None} | ({"compare": args.compare.resolve()} if args.compare else {})
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for i in range(args.repeats):
        for name, tree in trees.items():
            r = first_run(tree)
            runs[name].append(r)
            print(f"run {i + 1} {name}: {r['wall_s']:.1f} s wall, {r['cpu_s']:.1f} s CPU", flush=True)
    results = {}
    for name, rs in runs.items():
        results[name] = medians(trees[name], rs)
        print(
            f"{name}: median {results[name]['wall_s']:.1f} s wall, {results[name]['cpu_s']:.1f} s CPU "
            f"(of {args.repeats}; target <= 30 s)"
        )
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "command": "jaxquad sweep studies/paper-inertia.toml (JAXQUAD_COMPILE_CACHE=0, report included)",
        "cpu_count": os.cpu_count(),
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
