"""A finished run folder, read back and verified: :func:`load_run` gives a :class:`Run`.

What a sweep wrote is trusted only once it checks out (:mod:`jaxquad.sweep.storage` says how each
record is made): the manifest's seal, ``study.toml`` against its record, the journal against the
manifest, every consolidated file and chunk against its sha256, one row per (controller, sample),
and the results' parameter values against what the study draws with the manifest's settings.
``jaxquad report``, ``jaxquad readings`` and :func:`jaxquad.sweep.run_sweep` (which returns the
same :class:`Run`) read run folders through it; a folder that does not check out is a
:class:`~jaxquad.errors.RunFolderError` naming the file at fault.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np
import pandas as pd

from jaxquad.errors import RunFolderError, StudyError
from jaxquad.study.design import draw_design
from jaxquad.study.parse import study_from_text
from jaxquad.study.spec import Study
from jaxquad.sweep.storage import (
    CHUNKS,
    JOURNAL,
    LEGACY_SETTINGS,
    MANIFEST,
    PYTHON_OBJECT_STUDY,
    STUDY,
    changed_code,
    check_rows,
    check_study_file,
    chunk_key,
    file_sha256,
    read_json,
    read_manifest,
    read_stored_study,
    run_folder,
    stored_study_name,
    study_folder,
)

REQUIRED = (MANIFEST, STUDY, "results.parquet")
#: The readings' index under ``readings/`` (written by ``jaxquad readings``).
READINGS_INDEX = "index.json"
#: What a message about a damaged folder suggests.
_RESUME = "resume the sweep: it recomputes what is wrong and rewrites the results"


@dataclasses.dataclass(frozen=True)
class Readings:
    """A run's ``jaxquad readings``: the readings' ``samples`` (the study's first ones), ``base``, the
    results under the default readings on those samples, and ``runs``, each reading's results (for the
    controllers it changes), every one from a verified run folder."""

    samples: int
    base: pd.DataFrame
    runs: dict[str, pd.DataFrame]
    index: dict


@dataclasses.dataclass(frozen=True, eq=False)
class Run:
    """A finished sweep.

    Attributes:
        path: its run folder.
        manifest: ``manifest.json`` (settings, sessions, records).
        results: ``results.parquet``: one row per (controller, sample), sorted by both.
        study: the study as it ran (the study file with the run's samples, seed and controllers), or
            None where it cannot be read again (given as a Python object, or its file or code no longer
            validates: ``note`` says which).
        study_text: ``study.toml`` as it is stored.
        note: what could not be checked, or "".
    """

    path: Path
    manifest: dict
    results: pd.DataFrame
    study: Study | None
    study_text: str
    note: str = ""

    @property
    def settings(self) -> dict:
        """What the results depend on: study hash, samples, seed, chunk size, controllers, precision,
        block width."""
        return {**LEGACY_SETTINGS, **self.manifest.get("settings", {})}

    @property
    def controllers(self) -> tuple[str, ...]:
        return tuple(self.settings.get("controllers") or self.results["controller"].unique())

    @functools.cached_property
    def summary(self) -> pd.DataFrame:
        """``summary.csv``: per (controller, metric), over the samples that did not diverge."""
        return pd.read_csv(self.path / "summary.csv")

    @functools.cached_property
    def traces(self) -> pd.DataFrame | None:
        """``traces.parquet`` (``save_traces``: the worst samples' time series), or None."""
        return read_traces(self.path)

    @functools.cached_property
    def timing(self) -> pd.DataFrame | None:
        """``timing.csv`` (``[timing]`` studies: compute time per control step), or None."""
        path = self.path / "timing.csv"
        return pd.read_csv(path) if path.is_file() else None

    @functools.cached_property
    def readings(self) -> Readings | None:
        """The run's readings (``jaxquad readings``), each from its own verified run folder, or None."""
        return read_readings(self.path)


def read_traces(out: Path) -> pd.DataFrame | None:
    """The saved time series of the finished run in ``out`` (verified by the caller), or None."""
    path = out / "traces.parquet"
    return pd.read_parquet(path) if path.is_file() else None


def read_readings(out: Path) -> Readings | None:
    """The readings of the finished run in ``out`` (whose own files the caller has verified), each
    reading's run folder verified by :func:`load_run`; None where it has none."""
    path = out / "readings" / READINGS_INDEX
    if not path.is_file():
        return None
    index = read_json(path, "readings index", "run_dir")
    n = index["samples"]
    here = index["base"] == "."  # the run's own results (a prefix-stable design), else a run of its own
    base = pd.read_parquet(out / "results.parquet") if here else load_run(out / index["base"]).results
    base = base[base["sample"] < n].reset_index(drop=True)
    runs = {r["reading"]: load_run(out / r["folder"]).results for r in index["runs"]}
    runs.pop("default", None)
    return Readings(n, base, runs, index)


def load_run(path: str | Path, *, key: str = "run_dir") -> Run:
    """The finished sweep in ``path``, verified (the module docstring says what is checked).

    Raises:
        RunFolderError: naming ``key`` and the file that is missing, unfinished, unreadable, changed
            or not as recorded.
    """
    out = run_folder(Path(path))
    if not out.is_dir():
        raise RunFolderError(key, f"{str(out)!r} is not a folder (give a run folder written by a sweep)")
    missing = [f for f in REQUIRED if not (out / f).is_file()]
    if missing:
        raise RunFolderError(
            key,
            f"{str(out)!r} is not a finished run folder: missing {', '.join(missing)} (written by a sweep)",
        )
    manifest = read_manifest(out, key)
    status = manifest.get("status")
    if status != "complete":
        raise RunFolderError(
            key, f"the sweep in {str(out)!r} is not finished (manifest status {status!r}); resume it first"
        )
    check_records(out, manifest, key)
    check_files(out, manifest, key)
    try:
        results = pd.read_parquet(out / "results.parquet")
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise RunFolderError(
            key, f"results.parquet in {str(out)!r} is unreadable ({type(e).__name__}); {_RESUME}"
        ) from None
    settings = manifest.get("settings", {})
    names = settings.get("controllers") or list(results["controller"].unique())
    samples = int(settings.get("samples", results["sample"].max() + 1))
    try:
        check_rows(results, names, samples, where="results.parquet")
    except RunFolderError as e:
        raise RunFolderError(key, f"{e.message}; {_RESUME}") from None
    text = read_stored_study(out)
    study, note = _study(out, manifest, text)
    if study is not None:
        note = _check_results_design(out, manifest, study, results, key)
    return Run(out, manifest, results, study, text, note)


def check_files(out: Path, manifest: dict, key: str) -> None:
    """Every consolidated file and chunk the manifest records hashes to its record."""
    for name, rec in manifest.get("outputs", {}).items():
        if not (out / name).is_file() or file_sha256(out / name) != rec["sha256"]:
            raise RunFolderError(
                key,
                f"{name} in {str(out)!r} is not the file the sweep wrote (missing, or its sha256 differs); "
                f"{_RESUME}",
            )
    bad = [
        k
        for k, rec in manifest.get("chunks", {}).items()
        if not (out / CHUNKS / f"{k}.parquet").is_file()
        or file_sha256(out / CHUNKS / f"{k}.parquet") != rec["sha256"]
    ]
    if bad:
        raise RunFolderError(
            key,
            f"chunk(s) {', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''} of {str(out)!r} are missing "
            f"or not as recorded; {_RESUME}",
        )


def _study(out: Path, manifest: dict, text: str) -> tuple[Study | None, str]:
    """The study as it ran: ``study.toml`` with the manifest's samples, seed and controllers; or None
    and why it cannot be read again."""
    if text.startswith(PYTHON_OBJECT_STUDY):
        return None, "the study was given as a Python object; study.toml holds its validated form"
    name = stored_study_name(out, manifest)
    settings = manifest.get("settings", {})
    try:
        study = study_from_text(text, name=name, base=study_folder(manifest))
        return study.with_overrides(
            samples=settings.get("samples"),
            seed=settings.get("seed"),
            controllers=settings.get("controllers"),
        ), ""
    except StudyError as e:
        return None, f"the study could not be checked against the results: {STUDY} no longer validates ({e})"


def check_records(out: Path, manifest: dict, key: str = "run_dir") -> None:
    """A finished run folder's own records agree: ``study.toml`` as the sweep started it, and the
    journal (empty, or the manifest's records: a kill between the two writes leaves them in both);
    RunFolderError naming the file that does not."""
    check_study_file(out, manifest, key)
    path = out / JOURNAL
    recorded = manifest.get("chunks", {})
    lines = path.read_text(errors="replace").splitlines() if path.is_file() else []
    for n, line in enumerate(lines, 1):
        try:
            rec = json.loads(line)
            same = recorded.get(chunk_key(rec["controller"], rec["index"])) == rec
        except (json.JSONDecodeError, TypeError, KeyError):
            same = False
        if not same:
            raise RunFolderError(
                key,
                f"line {n} of {str(path)!r} is not a record of this finished sweep's manifest (the journal "
                "was changed after the sweep ended); resume the sweep: it verifies every chunk again",
            )


def _check_results_design(
    out: Path, manifest: dict, study: Study, results: pd.DataFrame, key: str = "run_dir"
) -> str:
    """The results are what the run folder's study produces: ``study`` (its ``study.toml`` with the
    manifest's settings) hashes to the recorded ``study_sha256`` and draws, sample by sample, the
    parameter values the results hold (a seed, sample count or study changed in the records would
    not). RunFolderError naming what does not agree; returns a note ("" for none) where the user code
    the study names has changed since the sweep (the results are then the code's as it was)."""
    settings = manifest.get("settings", {})
    if settings.get("study_sha256") not in (None, study.digest()):
        changed = changed_code(manifest.get("code", {}), study.code())
        if changed:  # the study file is as it ran (its bytes, where recorded): the results are its own
            return f"{changed} has changed since the sweep ran: the results are those of the code as it was"
        raise RunFolderError(
            key,
            f"{STUDY} in {str(out)!r} is not the study this sweep ran (its hash with the manifest's "
            "settings differs from the recorded study_sha256); restore it, or run the changed study as a "
            "new sweep in another folder",
        )
    design = draw_design(study)
    controller = results["controller"].to_numpy()
    order = np.lexsort((results["sample"].to_numpy(), controller))
    for c in study.controller_names:
        rows = order[controller[order] == c]
        for param, values in design.items():
            got = results[param].to_numpy(np.float64)[rows] if param in results else None
            if got is None or not np.array_equal(got, values, equal_nan=True):
                raise RunFolderError(
                    key,
                    f"the results in {str(out)!r} do not hold the {param} values that its study and settings "
                    f"draw (controller {c}): they were computed for another seed, sample count or study; "
                    "resume the sweep, which recomputes every chunk that does not fit",
                )
    return ""
