"""A refactor never changes a result: small sweeps of every study, recorded before and compared after.

    python benchmarks/compare_studies.py record DIR      # every studies/*.toml through `jaxquad sweep`
    python benchmarks/compare_studies.py compare OLD NEW  # results.parquet and summary.csv, bit for bit

Each study runs through the command line (which a refactor keeps), 64 samples (a Saltelli study the
nearest valid count), all its controllers, no report; a record takes a few minutes on 2 cores.

A comparison holds what the OLD record has to its bits: every column of its ``results.parquet``
(the same rows, in the same order, the same values and dtypes) and every (controller, metric) row of
its ``summary.csv`` (the same text in each of its columns, the rows in the same order). What NEW has
besides (a new metric's columns, its summary rows) is listed as added, not a difference: a new
metric must leave every old one as it was.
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


def _added(what: str, names) -> str:
    return f"; added {len(names)} {what}: {', '.join(names)}" if names else ""


def _compare_results(name: str, a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """``results.parquet``: NEW ``b`` on OLD ``a``'s columns equals ``a``, bit for bit."""
    missing = [k for k in a.columns if k not in b.columns]
    added = [k for k in b.columns if k not in a.columns]
    if missing:
        print(f"{name}: results.parquet lacks {len(missing)} old column(s): {', '.join(missing)}")
        return False
    b = b[list(a.columns)]
    try:
        pd.testing.assert_frame_equal(b, a, check_exact=True)
    except AssertionError:
        pass
    else:
        print(
            f"{name}: results.parquet identical on its {len(a)} rows x {a.shape[1]} columns"
            + _added("column(s)", added)
        )
        return True
    for c in a["controller"].unique():
        ga, gb = a[a.controller == c], b[b.controller == c]
        if len(ga) != len(gb) or not np.array_equal(ga["sample"].to_numpy(), gb["sample"].to_numpy()):
            print(f"{name}: {c}: the rows differ")
            continue
        for k in ga.columns:
            x, y = ga[k].to_numpy(), gb[k].to_numpy()
            if ga[k].dtype != gb[k].dtype:
                print(f"{name}: {c}: {k} is {gb[k].dtype}, was {ga[k].dtype}")
            elif ga[k].dtype.kind != "f":
                if not np.array_equal(x, y):
                    print(f"{name}: {c}: {k} differs in {int(np.sum(x != y))} of {len(x)} rows")
            elif not np.array_equal(x, y, equal_nan=True):
                rel = np.abs(x - y) / np.maximum(np.abs(x), np.finfo(float).tiny)
                print(
                    f"{name}: {c}: {k} differs in {int(np.sum(x != y))} of {len(x)} rows, "
                    f"max abs {np.nanmax(np.abs(x - y)):.3g}, max rel {np.nanmax(rel):.3g}"
                )
    return False


def _compare_summary(name: str, old: Path, new: Path) -> bool:
    """``summary.csv``: OLD's rows, by (controller, metric), have the same text in OLD's columns in NEW,
    in the same order (the text is what was written: the same text, the same bits)."""
    a, b = (pd.read_csv(p, dtype=str, keep_default_na=False) for p in (old, new))
    missing = [k for k in a.columns if k not in b.columns]
    if missing:
        print(f"{name}: summary.csv lacks {len(missing)} old column(s): {', '.join(missing)}")
        return False
    key = ["controller", "metric"]
    old_keys = list(a[key].itertuples(index=False, name=None))
    new_keys = list(b[key].itertuples(index=False, name=None))
    kept = set(old_keys)
    lost = [k for k in old_keys if k not in set(new_keys)]
    if lost:
        print(f"{name}: summary.csv lacks {len(lost)} old row(s): {', '.join(map(str, lost))}")
        return False
    rows = b[[k in kept for k in new_keys]].reset_index(drop=True)[list(a.columns)]
    added_columns = [k for k in b.columns if k not in a.columns]
    added_metrics = list(dict.fromkeys(m for c, m in new_keys if (c, m) not in kept))
    if len(rows) != len(a):
        print(f"{name}: summary.csv has {len(rows)} rows for OLD's {len(a)} (controller, metric) rows")
        return False
    if not rows.equals(a):
        diff = (rows != a).any(axis=1)
        first = a[diff].iloc[0]
        print(
            f"{name}: summary.csv DIFFERS in {int(diff.sum())} of {len(a)} old rows "
            f"(the first: {first['controller']}, {first['metric']})"
        )
        return False
    print(
        f"{name}: summary.csv identical on its {len(a)} rows x {a.shape[1]} columns"
        + _added("column(s)", added_columns)
        + _added("metric(s)", added_metrics)
    )
    return True


def compare(old: Path, new: Path) -> bool:
    """Every study of the OLD record against NEW (module docstring); True where all hold."""
    same = True
    for folder in sorted(p for p in old.iterdir() if p.is_dir()):
        there = new / folder.name
        if not (there / "results.parquet").is_file():
            print(f"{folder.name}: not in {new}")
            same = False
            continue
        a, b = pd.read_parquet(folder / "results.parquet"), pd.read_parquet(there / "results.parquet")
        same &= _compare_results(folder.name, a, b)
        same &= _compare_summary(folder.name, folder / "summary.csv", there / "summary.csv")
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
