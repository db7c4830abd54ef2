"""A sweep's run folder: atomic files, a manifest that records every chunk, verification, a lock.

Layout of ``OUT/``::

    study.toml        the study file as given (copied byte for byte)
    manifest.json     settings, study hash, every session (start, end, devices, workers, hosts),
                      status, and a record of every chunk and output file: sample range, rows, sha256
    chunks/<controller>-<chunk:06d>.parquet   one per finished chunk
    chunks.jsonl      records of the chunks stored since the manifest was last written
    results.parquet   one row per (controller, sample), sorted by both
    summary.csv       per-controller aggregates (jaxquad.analysis.summary)
    timing.csv        compute time per control step, when the study asks
    traces.parquet    time series of the saved samples
    .lock             held by the process running the sweep

Every file is written to a temporary name in the same folder and moved into place with
``os.replace``, so a file that exists is complete: an interrupted sweep (Ctrl-C, kill -9) leaves
finished chunks intact and at most a stray ``*.tmp`` file, which resume ignores and overwrites.

A chunk's record goes to the journal (one appended line, fsync'ed) right after its file, so the
manifest is not rewritten per chunk; the journal's records move into the manifest when a session
ends. A chunk file is trusted only when its bytes hash to its record's sha256; without a record
(a chunk stored just before a kill, or a folder older than these records) its content must hold
exactly its samples, for its controller. Any other chunk (truncated, corrupt, copied over another,
from another run) is recomputed on resume, with a :class:`RunFolderWarning` that says so, and a
report refuses the folder, naming it. The merge checks that the results hold exactly one row per
(controller, sample).

The lock (the ``filelock`` package: an ``flock`` on ``.lock``) refuses a second live sweep on the
same folder; the operating system releases it when its process ends, however it ends, so a lock
left by a killed process is never in the way.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import platform
import shutil
import socket
import sys
import time
import warnings
from importlib import metadata
from pathlib import Path

import filelock
import numpy as np
import pandas as pd

from jaxquad.study.errors import OptionError, StudyError
from jaxquad.study.parse import study_from_text
from jaxquad.study.spec import Study

MANIFEST = "manifest.json"
CHUNKS = "chunks"
JOURNAL = "chunks.jsonl"
LOCK = ".lock"
#: Settings a run folder written before they existed implicitly had (the block width was fixed at 64).
LEGACY_SETTINGS = {"lanes": 64}
#: Versions whose change can change results in the last bits: a resume across them is said so.
RESULT_VERSIONS = ("jaxquad", "jax", "jaxlib", "numpy")


class ResumeError(OptionError):
    """A run folder that cannot be resumed, reported on, or would be overwritten; ``key`` is the
    keyword that named the folder (``out`` or ``run_dir``) or the setting in conflict."""


class RunFolderWarning(UserWarning):
    """Something in a run folder was not as recorded and is being redone (the message says what)."""


# ---------------------------------------------------------------------------
# Atomic files.


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_atomic(path: Path, data: bytes) -> None:
    tmp = _tmp(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def write_parquet_atomic(df: pd.DataFrame, path: Path) -> str:
    """Write ``df`` to ``path`` atomically; returns the file's sha256."""
    data = parquet_bytes(df)
    write_atomic(path, data)
    return sha256(data)


def write_csv_atomic(df: pd.DataFrame, path: Path) -> str:
    data = df.to_csv(index=False).encode()
    write_atomic(path, data)
    return sha256(data)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------
# What a session records.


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


# ---------------------------------------------------------------------------
# Chunk records.


@dataclasses.dataclass(frozen=True)
class ChunkRecord:
    """A stored chunk: samples ``start .. stop - 1`` of ``controller``, ``rows`` rows, the file's sha256."""

    controller: str
    index: int
    start: int
    stop: int
    rows: int
    sha256: str

    @property
    def key(self) -> str:
        return chunk_key(self.controller, self.index)


def chunk_key(controller: str, index: int) -> str:
    return f"{controller}-{index:06d}"


def read_json(path: Path, what: str, key: str = "out") -> dict:
    """A JSON file of the run folder; ResumeError naming it if it is unreadable or not JSON."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResumeError(
            key,
            f"{what} {str(path)!r} is unreadable or corrupt ({type(e).__name__}: {e}); the folder cannot be "
            "verified: start the sweep again in another folder",
        ) from None
    if not isinstance(data, dict):
        raise ResumeError(key, f"{what} {str(path)!r} is not a jaxquad manifest (not a JSON object)")
    return data


class RunDir:
    """The run folder of one sweep (created only once the study and settings are valid).

    Args:
        out: the folder.
        settings: what the results depend on (study hash, samples, seed, chunk size, controllers,
            precision, block width); a resumed sweep must have the same.
        key: the keyword that named the folder, for errors (``out``; ``run_dir`` for a resume).
    """

    def __init__(self, out: Path, settings: dict, key: str = "out"):
        self.out = Path(out)
        self.settings = settings
        self.key = key
        self.manifest: dict = {}
        self._lock: filelock.BaseFileLock | None = None
        self.opened = False
        self._t0 = time.perf_counter()

    # -- paths -------------------------------------------------------------------------------

    @property
    def chunks(self) -> Path:
        return self.out / CHUNKS

    def chunk_path(self, controller: str, index: int) -> Path:
        return self.chunks / f"{chunk_key(controller, index)}.parquet"

    # -- opening and closing -------------------------------------------------------------------

    def open(self, study_text: bytes, *, session: dict, info: dict) -> None:
        """Create the folder, or check that this sweep continues the one in it; take the lock and
        start a session. ``session``: this session's record (devices, executor, ...); ``info``:
        top-level entries of the manifest (study name, options). The folder must have passed
        :func:`check_out`."""
        created = [
            p for p in (self.out, self.out / LOCK, self.chunks, self.out / "study.toml") if not p.exists()
        ]
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = filelock.FileLock(self.out / LOCK, timeout=0)
        try:
            self._lock.acquire()
        except filelock.Timeout:
            self._lock = None
            raise ResumeError(
                self.key, f"{str(self.out)!r} is in use by another sweep{_holder(self.out)}"
            ) from None
        try:
            self.manifest = self._continued() if (self.out / MANIFEST).exists() else self._new()
            self.chunks.mkdir(exist_ok=True)
            if not (self.out / "study.toml").exists():
                write_atomic(self.out / "study.toml", study_text)
            self.manifest["chunks"].update({r.key: dataclasses.asdict(r) for r in self._journal()})
            here = versions()
            self.manifest.update(versions=here, machine=machine(), status="running", **info)
            self.manifest["sessions"].append(
                {
                    "start": _now(),
                    "end": None,
                    "wall_s": None,
                    "status": "running",
                    "pid": os.getpid(),
                    "host": socket.gethostname(),
                    "versions": here,
                    **session,
                }
            )
            self._write_manifest()
            self.opened = True
        except BaseException:
            self.release()
            if not (self.out / MANIFEST).exists():  # a start that failed leaves no half-made folder
                for path in reversed(created):
                    shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
            raise

    def _new(self) -> dict:
        return {"settings": self.settings, "sessions": [], "chunks": {}}

    def _continued(self) -> dict:
        """The manifest of the sweep this one continues: same settings, or ResumeError naming the first
        that differs; a RunFolderWarning if the earlier session ran other versions."""
        old = read_json(self.out / MANIFEST, "manifest", self.key)
        settings = {**LEGACY_SETTINGS, **old.get("settings", {})}
        settings.pop("save_traces", None)  # an option, not a setting, since it changes no result
        diff = [k for k, v in self.settings.items() if settings.get(k) != v]
        if diff:
            what = ", ".join(f"{k} (was {settings.get(k)!r}, now {self.settings[k]!r})" for k in diff)
            # Named by the first option in conflict (the study's hash follows samples, seed and
            # controllers too); a changed study file or precision is the study's.
            named = [k for k in diff if k not in ("study_sha256", "precision")]
            raise ResumeError(
                named[0] if named else "study",
                f"the sweep in {str(self.out)!r} was started with other settings: {what}; resume it with the "
                "same ones (or none: they are taken from the run folder), or choose another folder",
            )
        before = old.get("versions", {})
        changed = {
            k: (before.get(k), v)
            for k, v in versions().items()
            if k in RESULT_VERSIONS and before.get(k) != v
        }
        if before and changed:
            what = ", ".join(f"{k} {a} then, {b} now" for k, (a, b) in changed.items())
            warnings.warn(
                RunFolderWarning(
                    f"the sweep in {str(self.out)!r} was started with other versions ({what}): the chunks "
                    "computed now may differ from the earlier ones in the last bits"
                ),
                stacklevel=3,
            )
        old["settings"] = settings
        old.setdefault("chunks", {})
        return old

    def finish(self, status: str) -> None:
        """End the session: move the journal into the manifest, record the status; release the lock."""
        self.opened = False
        try:
            session = self.manifest["sessions"][-1]
            session.update(end=_now(), wall_s=time.perf_counter() - self._t0, status=status)
            self.manifest["status"] = status
            self.manifest["wall_s"] = sum(s.get("wall_s") or 0.0 for s in self.manifest["sessions"])
            self.manifest["chunks"].update({r.key: dataclasses.asdict(r) for r in self._journal()})
            self._write_manifest()
            # The manifest now holds every record: an empty journal (a record in both is harmless).
            write_atomic(self.out / JOURNAL, b"")
        finally:
            self.release()

    def release(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def _write_manifest(self) -> None:
        write_atomic(self.out / MANIFEST, json.dumps(self.manifest, indent=2, default=str).encode())

    def update_session(self, **info) -> None:
        """Add to this session's record (e.g. the hardware a cluster's chunks ran on)."""
        self.manifest["sessions"][-1].update(info)

    # -- chunks ----------------------------------------------------------------------------------

    def _journal(self) -> list[ChunkRecord]:
        path = self.out / JOURNAL
        if not path.is_file():
            return []
        out = []
        for line in path.read_text(errors="replace").splitlines():
            try:  # a line cut short by a kill is no record
                out.append(ChunkRecord(**json.loads(line)))
            except (json.JSONDecodeError, TypeError):
                continue
        return out

    def record(self, controller: str, index: int) -> ChunkRecord | None:
        r = self.manifest.get("chunks", {}).get(chunk_key(controller, index))
        return ChunkRecord(**r) if r else None

    def write_chunk(self, controller: str, index: int, df: pd.DataFrame) -> ChunkRecord:
        """Store a chunk's rows and append its record to the journal."""
        samples = df["sample"].to_numpy()
        data = parquet_bytes(df)
        write_atomic(self.chunk_path(controller, index), data)
        rec = ChunkRecord(controller, index, int(samples[0]), int(samples[-1]) + 1, len(df), sha256(data))
        with open(self.out / JOURNAL, "a+b") as f:
            # A line cut short by a kill ends without a newline: this record starts on a line of its own.
            cut = f.tell() > 0 and (f.seek(-1, os.SEEK_END), f.read(1))[1] != b"\n"
            f.write((b"\n" if cut else b"") + json.dumps(dataclasses.asdict(rec)).encode() + b"\n")
            f.flush()
            os.fsync(f.fileno())
        self.manifest["chunks"][rec.key] = dataclasses.asdict(rec)
        return rec

    def check_chunk(self, controller: str, index: int, indices, rows: dict) -> str | None:
        """Why the stored chunk ``index`` of ``controller`` (samples ``indices``, design ``rows``)
        cannot be used, or None if it can (module docstring); a missing file is "missing"."""
        path = self.chunk_path(controller, index)
        if not path.is_file():
            return "missing"
        start, stop = int(indices[0]), int(indices[-1]) + 1
        rec = self.record(controller, index)
        if rec is not None:
            if (rec.start, rec.stop, rec.rows) != (start, stop, len(indices)):
                return f"recorded for samples {rec.start}..{rec.stop - 1}, expected {start}..{stop - 1}"
            if file_sha256(path) != rec.sha256:
                return "its bytes do not match the recorded sha256 (truncated, corrupt or replaced)"
            return None
        return _content_problem(path, controller, start, stop, rows)

    def verified_chunks(self, names, chunks, design: dict) -> list[tuple[str, int]]:
        """The (controller, index) pairs that must be computed: missing, or stored but unusable (each
        of those is reported with a :class:`RunFolderWarning`, and its record dropped)."""
        todo = []
        for c in names:
            for i, idx in enumerate(chunks):
                why = self.check_chunk(c, i, idx, {k: v[idx] for k, v in design.items()})
                if why is None:
                    if self.record(c, i) is None:  # verified by its content: recorded from now on
                        rec = ChunkRecord(
                            c, i, int(idx[0]), int(idx[-1]) + 1, len(idx), file_sha256(self.chunk_path(c, i))
                        )
                        self.manifest["chunks"][rec.key] = dataclasses.asdict(rec)
                    continue
                if why != "missing":
                    warnings.warn(
                        RunFolderWarning(
                            f"chunk {chunk_key(c, i)} of {str(self.out)!r}: {why}; recomputing it"
                        ),
                        stacklevel=2,
                    )
                self.manifest["chunks"].pop(chunk_key(c, i), None)
                todo.append((c, i))
        return todo

    def read_chunks(self, names, chunks) -> pd.DataFrame:
        """Every chunk's rows, merged; exactly one row per (controller, sample) or ResumeError."""
        frames = []
        for c in names:
            for i in range(len(chunks)):
                try:
                    frames.append(pd.read_parquet(self.chunk_path(c, i)))
                except Exception as e:  # noqa: BLE001 - changed since it was verified
                    why = f"is unreadable ({type(e).__name__}); resume the sweep to recompute it"
                    raise ResumeError(
                        self.key, f"chunk {chunk_key(c, i)} of {str(self.out)!r} {why}"
                    ) from None
        results = pd.concat(frames, ignore_index=True)
        check_rows(results, names, sum(len(c) for c in chunks), where=str(self.chunks))
        return results.sort_values(["controller", "sample"], kind="stable").reset_index(drop=True)

    def has_output(self, name: str) -> bool:
        """Whether the consolidated file ``name`` is there as recorded (its sha256)."""
        rec, path = self.manifest.get("outputs", {}).get(name), self.out / name
        return rec is not None and path.is_file() and file_sha256(path) == rec["sha256"]

    def write_output(self, name: str, df: pd.DataFrame) -> None:
        """A consolidated file (results.parquet, summary.csv, ...) with its sha256 in the manifest."""
        path = self.out / name
        digest = write_parquet_atomic(df, path) if name.endswith(".parquet") else write_csv_atomic(df, path)
        self.manifest.setdefault("outputs", {})[name] = {"rows": len(df), "sha256": digest}


def check_rows(results: pd.DataFrame, names, samples: int, *, where: str) -> None:
    """Exactly one row per (controller, sample) for every controller of ``names`` and sample 0..n-1
    (counted with numpy: a million rows cost a few MB, not a pandas index)."""
    controller = results["controller"].to_numpy()
    sample = results["sample"].to_numpy()
    problems = []
    for name in names:
        s = sample[controller == name]
        inside = (s >= 0) & (s < samples)
        counts = np.bincount(s[inside], minlength=samples)
        for label, found in (
            ("duplicated", np.flatnonzero(counts > 1)),
            ("missing", np.flatnonzero(counts == 0)),
            ("unexpected", s[~inside]),
        ):
            if len(found):
                shown = ", ".join(f"{name}/{i}" for i in found[:5])
                problems.append(
                    f"{len(found)} {label} (controller/sample: {shown}{' ...' if len(found) > 5 else ''})"
                )
    others = sorted(set(np.unique(controller)) - set(names))
    if others:
        problems.append(f"rows of controllers not in this sweep: {', '.join(map(str, others))}")
    if problems:
        raise ResumeError(
            "out", f"the rows in {where} are not one per controller and sample: {'; '.join(problems)}"
        )


def _content_problem(path: Path, controller: str, start: int, stop: int, rows: dict) -> str | None:
    """Why a chunk without a record is not this chunk: it must read, and hold exactly these samples of
    this controller with this run's design values (a chunk of another seed or study has others)."""
    try:
        df = pd.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a corrupt chunk
        return f"unreadable ({type(e).__name__})"
    samples = df["sample"].to_numpy() if "sample" in df else None
    if samples is None or len(df) != stop - start or not (samples == range(start, stop)).all():
        return f"does not hold exactly samples {start}..{stop - 1}"
    if "controller" not in df or not (df["controller"] == controller).all():
        return f"holds rows of another controller than {controller!r}"
    for name, values in rows.items():
        if name not in df or not np.array_equal(df[name].to_numpy(np.float64), values, equal_nan=True):
            return f"its {name} values are not this run's design (another seed or study)"
    return None


def _holder(out: Path) -> str:
    """Who holds the lock: the manifest's running session, if it has one (for the message)."""
    try:
        s = json.loads((out / MANIFEST).read_text())["sessions"][-1]
    except Exception:  # noqa: BLE001 - the message is complete without it
        return ""
    return f" (pid {s['pid']} on {s['host']}, started {s['start']})" if s.get("status") == "running" else ""


def check_out(out: Path, *, resume: bool, key: str = "out") -> None:
    """``out`` can hold this sweep: a new or empty folder, or (``resume``) a run folder; writable."""
    if (out / MANIFEST).exists():
        if not resume:
            raise ResumeError(key, f"{str(out)!r} already holds a sweep: resume it, or choose another folder")
    elif out.is_dir() and any(out.iterdir()):
        raise ResumeError(key, f"{str(out)!r} exists and is not a jaxquad run folder")
    check_writable(out, key)


def check_writable(out: Path, key: str = "out") -> None:
    """``out`` is a folder, or can be made one, that this process can write in; OptionError naming ``key``."""
    parent = out if out.exists() else next(p for p in out.parents if p.exists())
    if not parent.is_dir():
        raise OptionError(key, f"{str(parent)!r} is a file, not a folder")
    # Try it: os.access says yes to root on a read-only file system.
    probe = parent / f".jaxquad-write-test-{os.getpid()}"
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as e:
        raise OptionError(key, f"cannot write in {str(parent)!r} ({e.strerror})") from None


def check_new_output(out: Path, marker: str, what: str) -> None:
    """``out`` can take a new ``what`` run (tuning, worst-case search): it holds none (no ``marker``
    file) and can be written; OptionError naming ``out``."""
    if (out / marker).exists():
        raise OptionError(
            "out", f"{str(out)!r} already holds a {what} run; choose another folder or remove it"
        )
    check_writable(out)


def study_bytes(study, path: Path | None) -> bytes:
    """What goes into ``study.toml``: the file itself, or the validated study for a Study object."""
    if path is not None:
        return Path(path).read_bytes()
    return (
        "# study given as a Python object; validated form:\n# " + json.dumps(study.to_json(), default=str)
    ).encode()


def study_folder(manifest: dict) -> Path | None:
    """The folder the run's study found its files and modules in (None: folders from before)."""
    folder = manifest.get("study_folder")
    return Path(folder) if folder else None


def read_stored_study(out: Path) -> str:
    """The text of a run folder's ``study.toml`` (UTF-8, a byte-order mark allowed, as the sweep read
    it), or "" if it is missing or unreadable."""
    try:
        return (out / "study.toml").read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError):
        return ""


def stored_study(out: Path, key: str = "run_dir") -> tuple[bytes, Study]:
    """The study a run folder's sweep was started with (its ``study.toml``, named as its manifest
    says), for resuming it; ResumeError naming ``key`` if the folder holds none that validates."""
    if not (out / MANIFEST).is_file():
        raise ResumeError(
            key,
            f"{str(out)!r} " + ("does not exist" if not out.exists() else f"holds no sweep (no {MANIFEST})"),
        )
    manifest = read_json(out / MANIFEST, "manifest", key)
    text = read_stored_study(out)
    if text.startswith("# study given as a Python object"):  # study_bytes
        raise ResumeError(
            key,
            f"the sweep in {str(out)!r} was given its study as a Python object; resume it with "
            "run_sweep(study, out=..., resume=True)",
        )
    if not text:
        raise ResumeError(key, f"{str(out)!r} has no readable study.toml; the sweep cannot be resumed")
    # The name the study had (a file's stem when it sets none); folders from before recorded it elsewhere.
    name = manifest.get("study_name") or manifest.get("settings_info", {}).get("study_name") or out.name
    try:
        study = study_from_text(text, name=name, base=study_folder(manifest))
    except StudyError as e:
        raise ResumeError(key, f"its study.toml no longer validates ({e})") from None
    return (out / "study.toml").read_bytes(), study
