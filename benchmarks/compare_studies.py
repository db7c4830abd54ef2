"""A refactor never changes a result: small sweeps of every study, recorded before and compared after.

    python benchmarks/compare_studies.py record DIR      # every studies/*.toml through `jaxquad sweep`
    python benchmarks/compare_studies.py compare OLD NEW  # results.parquet and summary.csv, bit for bit

Each study runs through the command line (which a refactor keeps), 64 samples (a Saltelli study the
nearest valid count), all its controllers, no report; a record takes a few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parent.parent


def samples_for(study: Path, wanted: int = 64) -> int:
    data = tomllib.loads(study.read_text())
    if data.get("sampler", {}).get("method") != "saltelli":
        return wanted
    block = len(data.get("uncertain", {})) + 2  # N (d + 2) with N a power of 2
    return block * 2 ** max(0, (wanted // block).bit_length() - 1)


def record(out: Path, studies: list[Path]) -> None:
    env = {**os.environ, "JAXQUAD_COMPILE_CACHE": "0"}
    for study in studies:
        cmd = [
            sys.executable,
            "-m",
            "jaxquad.cli",
            "sweep",
            str(study),
            "--samples",
            str(samples_for(study)),
            "--out",
            str(out / study.stem),
            "--no-report",
            "--no-progress",
        ]
        subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
        print(f"{study.stem}: recorded")


def compare(old: Path, new: Path) -> bool:
    same = True
    for folder in sorted(p for p in old.iterdir() if p.is_dir()):
        if not (new / folder.name / "results.parquet").is_file():
            print(f"{folder.name}: not in {new}")
            same = False
            continue
        a, b = (
            pd.read_parquet(folder / "results.parquet"),
            pd.read_parquet(new / folder.name / "results.parquet"),
        )
        summary = (folder / "summary.csv").read_bytes() == (new / folder.name / "summary.csv").read_bytes()
        try:
            pd.testing.assert_frame_equal(b, a, check_exact=True)
            print(
                f"{folder.name}: identical, {len(a)} rows x {a.shape[1]} columns; summary.csv "
                f"{'identical' if summary else 'DIFFERS'}"
            )
            same &= summary
        except AssertionError:
            same = False
            for c in a["controller"].unique():
                ga, gb = a[a.controller == c], b[b.controller == c]
                if list(ga.columns) != list(gb.columns) or len(ga) != len(gb):
                    print(f"{folder.name}: {c}: the columns or the rows differ")
                    continue
                for k in ga.columns:
                    x, y = ga[k].to_numpy(), gb[k].to_numpy()
                    if ga[k].dtype.kind != "f":
                        if not np.array_equal(x, y):
                            print(
                                f"{folder.name}: {c}: {k} differs in {int(np.sum(x != y))} of {len(x)} rows"
                            )
                    elif not np.array_equal(x, y, equal_nan=True):
                        rel = np.abs(x - y) / np.maximum(np.abs(x), np.finfo(float).tiny)
                        print(
                            f"{folder.name}: {c}: {k} differs in {int(np.sum(x != y))} of {len(x)} rows, "
                            f"max abs {np.nanmax(np.abs(x - y)):.3g}, max rel {np.nanmax(rel):.3g}"
                        )
    return same


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("record")
    r.add_argument("out", type=Path)
    r.add_argument("studies", type=Path, nargs="*", default=sorted((ROOT / "studies").glob("*.toml")))
    c = sub.add_parser("compare")
    c.add_argument("old", type=Path)
    c.add_argument("new", type=Path)
    args = ap.parse_args()
    if args.command == "record":
        record(args.out, args.studies)
    else:
        sys.exit(0 if compare(args.old, args.new) else 1)


if __name__ == "__main__":
    main()
