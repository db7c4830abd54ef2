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
from pathlib import Path

import pandas as pd

from jaxquad.errors import RunFolderError, StudyError
from jaxquad.study.parse import study_from_text
from jaxquad.study.spec import Study
from jaxquad.sweep.storage import (
    CHUNKS,
    LEGACY_SETTINGS,
    MANIFEST,
    STUDY,
    check_records,
    check_results_design,
    check_rows,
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
    base_dir = out / index["base"]
    base = pd.read_parquet(out / "results.parquet") if index["base"] == "." else load_run(base_dir).results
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
    _check_files(out, manifest, key)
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
        note = check_results_design(out, manifest, study, results, key)
    return Run(out, manifest, results, study, text, note)


def _check_files(out: Path, manifest: dict, key: str) -> None:
    """Every consolidated file and chunk the manifest records hashes to its record."""
    for name, rec in manifest.get("outputs", {}).items():
        if (out / name).is_file() and file_sha256(out / name) != rec["sha256"]:
            raise RunFolderError(
                key, f"{name} in {str(out)!r} is not the file the sweep wrote (sha256 differs); {_RESUME}"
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
    if text.startswith("# study given as a Python object"):  # storage.study_bytes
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
