"""How much the paper's open readings move a finished sweep's results (``jaxquad readings DIR``).

For each reading of :mod:`jaxquad.study.readings` that can change one of the study's controllers,
the study's first N samples run again with that one reading changed, for the controllers it
changes, into ``DIR/readings/<reading>/`` (a run folder of its own: resumable, verified). The
comparison base is the sweep's own results on those samples when its design is prefix-stable
(``random``, ``sobol``); otherwise (``lhs``, ``saltelli``: the first N samples of a larger design are
not the N-sample design) a sweep of N samples under the default readings, ``DIR/readings/default/``.
Every reading is a leaf of the controller or plant, so these sweeps reuse the compiled programs.
``DIR/readings/index.json`` lists what ran; the report reads it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from jaxquad.errors import OptionError, RunFolderError
from jaxquad.study.errors import integer, options
from jaxquad.study.readings import READINGS, affected, variant
from jaxquad.study.spec import Study
from jaxquad.sweep.engine import run_sweep
from jaxquad.sweep.run_folder import READINGS_INDEX, load_run
from jaxquad.sweep.storage import read_json, stored_study, write_atomic

#: Samplers whose first N samples are the N-sample design.
PREFIX_STABLE = ("random", "sobol")


@dataclasses.dataclass(frozen=True)
class ReadingRun:
    """One reading's sweep: its folder (under ``readings/``), the controllers it changed, the samples."""

    reading: str
    folder: str
    controllers: tuple[str, ...]
    samples: int


def run_readings(
    run_dir: str | Path,
    *,
    samples: int | None = None,
    names: tuple[str, ...] | None = None,
    devices: int | None = None,
    progress: bool = True,
) -> list[ReadingRun]:
    """Run (or resume) the readings of the finished sweep in ``run_dir``; see the module docstring.

    Args:
        samples, names: the first ``samples`` samples and the readings ``names``; default the
            study's ``[readings]`` (256 samples, every reading).
        devices: local devices each chunk is sharded over (as :func:`jaxquad.sweep.run_sweep`).

    Raises:
        RunFolderError: naming ``run_dir`` (not a finished, intact sweep, or one whose study cannot be
            read again).
        OptionError: naming ``samples`` or ``names``.
    """
    run = load_run(run_dir)
    out, study, settings = run.path, run.study, run.settings
    if study is None:
        raise RunFolderError(
            "run_dir", f"the study of the sweep in {str(out)!r} cannot be run again: {run.note}"
        )
    with options():
        wanted = samples if samples is not None else min(study.readings.samples, study.sampler.samples)
        n = integer("samples", wanted, 1, study.sampler.samples)
        chosen = (
            tuple(names) if names is not None else (study.readings.names or tuple(r.key for r in READINGS))
        )
        unknown = [x for x in chosen if x not in {r.key for r in READINGS}]
        if unknown:
            raise OptionError(
                "names", f"unknown {', '.join(unknown)}; allowed: {', '.join(r.key for r in READINGS)}"
            )
    base = study.with_overrides(samples=n)
    lanes, chunk = settings["lanes"], min(settings["chunk_size"], n)
    runs = []
    if study.sampler.method not in PREFIX_STABLE:
        runs.append(_run(base, out, "default", base.controller_names, lanes, chunk, devices, progress))
    for r in READINGS:
        names_changed = affected(base, r) if r.key in chosen else ()
        if names_changed:
            alt = variant(base, r).with_overrides(controllers=names_changed)
            runs.append(_run(alt, out, r.key, names_changed, lanes, chunk, devices, progress))
    base_folder = "." if study.sampler.method in PREFIX_STABLE else "readings/default"
    index = {"samples": n, "base": base_folder, "runs": [dataclasses.asdict(x) for x in runs]}
    write_atomic(out / "readings" / READINGS_INDEX, json.dumps(index, indent=2).encode())
    return runs


def _run(study: Study, out: Path, name: str, controllers, lanes, chunk, devices, progress) -> ReadingRun:
    folder = out / "readings" / name
    run_sweep(
        study, out=folder, resume=True, lanes=lanes, chunk_size=chunk, devices=devices, progress=progress
    )
    return ReadingRun(name, f"readings/{name}", tuple(controllers), study.sampler.samples)


def enabled(run_dir: Path) -> bool:
    """Whether the study of the sweep in ``run_dir`` asks for its readings (``[readings] enabled``)."""
    return stored_study(Path(run_dir), key="run_dir")[1].readings.enabled


def read_readings(run_dir: Path) -> tuple[dict, pd.DataFrame, dict[str, pd.DataFrame]] | None:
    """(index, base results on the readings' samples, each reading's results) of ``run_dir``, or None
    when it has no readings."""
    path = run_dir / "readings" / READINGS_INDEX
    if not path.is_file():
        return None
    index = read_json(path, "readings index", "run_dir")
    base = pd.read_parquet(run_dir / index["base"] / "results.parquet")
    base = base[base["sample"] < index["samples"]].reset_index(drop=True)
    runs = {r["reading"]: pd.read_parquet(run_dir / r["folder"] / "results.parquet") for r in index["runs"]}
    runs.pop("default", None)
    return index, base, runs
