"""A sweep's run folder: manifest, atomic chunk files, consolidation, resume.

Layout of ``OUT/``::

    study.toml        the study file as given (copied byte for byte)
    manifest.json     versions, seed, samples, chunk size, study hash, machine,
                      start / end / wall time of every session, status
    chunks/<controller>-<chunk:06d>.parquet   one per finished chunk
    results.parquet   one row per (controller, sample), sorted by both
    summary.csv       per-controller aggregates (see jaxquad.summary)
    timing.csv        compute time per control step, when the study asks
    traces.parquet    time series of the saved samples (--save-traces)

Every file is written to a temporary name in the same folder and moved into
place with ``os.replace``, so a file that exists is complete: an interrupted
sweep (Ctrl-C, kill -9) leaves finished chunks intact and at most a stray
``*.tmp`` file, which resume ignores and overwrites.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import sys
import time
from importlib import metadata
from pathlib import Path

import pandas as pd

from jaxquad.study import Study, StudyError

MANIFEST = "manifest.json"
#: Settings a run folder written before they existed implicitly had.
LEGACY_SETTINGS = {"lanes": 64}
CHUNKS = "chunks"


class ResumeError(StudyError):
    """A run folder that cannot be resumed (or would be overwritten)."""


def write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_parquet_atomic(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def write_csv_atomic(df: pd.DataFrame, path: Path) -> None:
    write_atomic(path, df.to_csv(index=False).encode())


def versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for pkg in ("jaxquad", "jax", "jaxlib", "numpy", "scipy", "pandas", "pyarrow"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def machine() -> dict:
    return {
        "host": socket.gethostname(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
    }


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class RunDir:
    """The run folder of one sweep (created only once the study is valid)."""

    def __init__(self, out: Path, settings: dict):
        self.out = Path(out)
        self.settings = settings
        self.manifest: dict = {}
        self._t0 = time.perf_counter()

    @property
    def chunks(self) -> Path:
        return self.out / CHUNKS

    def chunk_path(self, controller: str, index: int) -> Path:
        return self.chunks / f"{controller}-{index:06d}.parquet"

    def open(self, study_text: bytes, *, resume: bool) -> None:
        """Create the folder, or check that ``--resume`` continues the same sweep."""
        manifest_path = self.out / MANIFEST
        if manifest_path.exists():
            if not resume:
                raise ResumeError(
                    f"--out: {str(self.out)!r} already holds a sweep; pass --resume to "
                    "continue it, or choose another --out"
                )
            old = json.loads(manifest_path.read_text())
            # Settings added later have the value every earlier run used.
            before = {**LEGACY_SETTINGS, **old.get("settings", {})}
            old["settings"] = before
            diff = [k for k, v in self.settings.items() if before.get(k) != v]
            if diff:
                what = ", ".join(
                    f"{k} (was {old.get('settings', {}).get(k)!r}, now {self.settings[k]!r})" for k in diff
                )
                raise ResumeError(
                    f"--resume: the sweep in {str(self.out)!r} was started with other "
                    f"settings: {what}; rerun with the same ones or choose another --out"
                )
            self.manifest = old
        elif self.out.exists() and any(self.out.iterdir()):
            raise ResumeError(f"--out: {str(self.out)!r} exists and is not a jaxquad run folder")
        else:
            self.manifest = {"settings": self.settings, "sessions": []}
        self.chunks.mkdir(parents=True, exist_ok=True)
        if not (self.out / "study.toml").exists():
            write_atomic(self.out / "study.toml", study_text)
        self.manifest.update(versions=versions(), machine=machine(), status="running")
        self.manifest["sessions"].append({"start": _now(), "end": None, "wall_s": None})
        self._write_manifest()

    def _write_manifest(self) -> None:
        write_atomic(self.out / MANIFEST, json.dumps(self.manifest, indent=2, default=str).encode())

    def done(self, controller: str, index: int) -> bool:
        return self.chunk_path(controller, index).exists()

    def write_chunk(self, controller: str, index: int, df: pd.DataFrame) -> None:
        write_parquet_atomic(df, self.chunk_path(controller, index))

    def read_chunks(self, controllers: list[str], n_chunks: int) -> pd.DataFrame:
        frames = [pd.read_parquet(self.chunk_path(c, i)) for c in controllers for i in range(n_chunks)]
        return pd.concat(frames, ignore_index=True)

    def finish(self, status: str = "complete") -> None:
        session = self.manifest["sessions"][-1]
        session["end"] = _now()
        session["wall_s"] = time.perf_counter() - self._t0
        self.manifest["status"] = status
        self.manifest["wall_s"] = sum(s["wall_s"] or 0.0 for s in self.manifest["sessions"])
        self._write_manifest()


def study_bytes(study: Study, path: Path | None) -> bytes:
    """What goes into ``study.toml``: the file itself, or the validated study for a Study object."""
    if path is not None:
        return Path(path).read_bytes()
    return (
        "# study given as a Python object; validated form:\n# " + json.dumps(study.to_json(), default=str)
    ).encode()
