"""A sweep's run folder: atomic files, a manifest that records every chunk, verification, a lock.

One module for the run folder's format: what each record holds is written and checked here, so that
the two cannot drift apart (reading a finished folder back is :mod:`jaxquad.sweep.run_folder`).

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
ends. A chunk is used only when its bytes hash to its record's sha256 (where it has one: a chunk
stored just before a kill, or a folder older than these records, has none) and, recorded or not,
its content holds exactly its samples, for its controller, with this run's design values. Any other
chunk (truncated, corrupt, copied over another, from another seed or run) is recomputed on resume,
with a :class:`RunFolderWarning` that says so, and a report refuses the folder, naming it. The
merge checks that the results hold exactly one row per (controller, sample).

The run's own records are checked too. The manifest carries the sha256 of its own content
(``manifest_sha256``) and of ``study.toml`` as the sweep started it (``inputs``): a manifest or study
file changed since is refused, by resume and report alike, naming the file. What this cannot catch
is someone who rewrites the data and every checksum consistently; a manifest without a seal (a
folder that records neither) is read as it is, and then its chunks' content and the results' design
values, drawn again from the study, are what is checked.

The lock (the ``filelock`` package: an ``flock`` on ``.lock``) refuses a second live sweep on the
same folder; the operating system releases it when its process ends, however it ends, so a lock
left by a killed process is never in the way.
"""

from __future__ import annotations

import contextlib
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

from jaxquad.errors import OptionError, RunFolderError, StudyError
from jaxquad.study.parse import study_from_text
from jaxquad.study.spec import Study

MANIFEST = "manifest.json"
STUDY = "study.toml"
#: The manifest's sha256 of its own content (every other key), which the sweep writes with it.
SEAL = "manifest_sha256"
CHUNKS = "chunks"
JOURNAL = "chunks.jsonl"
LOCK = ".lock"
#: How ``study.toml`` starts where the study was given as a Python object (:func:`study_bytes`): it
#: holds the validated form, which no study file reads back.
PYTHON_OBJECT_STUDY = "# study given as a Python object"
#: Where a sweep writes by default: ``RUNS / <study name>`` (:func:`default_out`).
RUNS = Path("runs")
#: What a message about a folder that holds a sweep suggests.
_ELSEWHERE = "resume it, or choose another folder"
#: The manifest's ``run`` entry of a failure run's folder (jaxquad failure; a sweep's has none).
FAILURE_RUN = "failure"
#: Settings a run folder that does not record them implicitly had (such folders ran 64-lane blocks).
LEGACY_SETTINGS = {"lanes": 64}
#: Versions whose change can change results in the last bits: a resume across them is said so.
RESULT_VERSIONS = ("jaxquad", "jax", "jaxlib", "numpy")


class RunFolderWarning(UserWarning):
    """Something in a run folder was not as recorded and is being redone (the message says what)."""


# ---------------------------------------------------------------------------
# Atomic files.


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` through a temporary file, moved into place once complete. Whatever
    stops it (a full disk, Ctrl-C) removes the temporary file; an OSError names ``path``, which a
    failed write to an open file (ENOSPC) would not."""
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise naming(e, path) from None
        raise


def naming(e: OSError, path: Path) -> OSError:
    """``e`` as the error of ``path`` (the file the caller was writing, not its temporary name)."""
    return OSError(e.errno, e.strerror, str(path)) if e.errno is not None else e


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
    """A JSON file of the run folder; RunFolderError naming it if it is unreadable or not JSON."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunFolderError(
            key,
            f"{what} {str(path)!r} is unreadable or corrupt ({type(e).__name__}: {e}); the folder cannot be "
            "verified: start the sweep again in another folder",
        ) from None
    if not isinstance(data, dict):
        raise RunFolderError(key, f"{what} {str(path)!r} is not a jaxquad manifest (not a JSON object)")
    return data


def _seal(manifest: dict) -> str:
    body = {k: v for k, v in manifest.items() if k != SEAL}
    return sha256(json.dumps(body, sort_keys=True, default=str).encode())


def manifest_bytes(manifest: dict) -> bytes:
    """The manifest file's content: the JSON of ``manifest``, sealed."""
    manifest = json.loads(json.dumps(manifest, default=str))  # the seal is of what reads back
    manifest[SEAL] = _seal(manifest)
    return json.dumps(manifest, indent=2).encode()


def read_manifest(out: Path, key: str = "out") -> dict:
    """A run folder's manifest, verified against its seal; RunFolderError naming it if it is unreadable
    or was changed after the sweep wrote it (a manifest with neither a seal nor a study record is one
    whose sweep wrote neither)."""
    path = out / MANIFEST
    manifest = read_json(path, "manifest", key)
    # A sweep that seals its manifest also records its study file: a record without a seal was edited.
    if (SEAL in manifest or "inputs" in manifest) and manifest.get(SEAL) != _seal(manifest):
        raise RunFolderError(
            key,
            f"manifest {str(path)!r} was changed after the sweep wrote it (its content does not match "
            f"its {SEAL}); the folder's records cannot be trusted: restore the file, or start the sweep "
            "again in another folder",
        )
    return manifest


def check_study_file(out: Path, manifest: dict, key: str = "out") -> None:
    """``study.toml`` is the file the sweep started with (the sha256 its manifest records, where it
    records one); RunFolderError naming it otherwise."""
    rec = manifest.get("inputs", {}).get(STUDY)
    path = out / STUDY
    if rec is None:
        return
    if not path.is_file() or file_sha256(path) != rec["sha256"]:
        raise RunFolderError(
            key,
            f"{STUDY} in {str(out)!r} is not the study file this sweep started with (missing, or its "
            "sha256 differs from the manifest's record); restore it, or run the changed study as a "
            "new sweep in another folder",
        )


def run_folder(out: Path) -> Path:
    """The folder ``out`` names. With a ``..`` in it, resolved as the operating system will (so
    ``missing/..`` is the current folder, not a new one), so that every check is of the folder that
    would be written."""
    out = Path(out)
    return Path(os.path.realpath(out)) if ".." in out.parts else out


class RunDir:
    """The run folder of one sweep (created only once the study and settings are valid).

    Args:
        out: the folder.
        settings: what the results depend on (study hash, samples, seed, chunk size, controllers,
            precision, block width); a resumed sweep must have the same.
        key: the keyword that named the folder, for errors (``out``; ``run_dir`` for a resume).
    """

    def __init__(self, out: Path, settings: dict, key: str = "out", what: str = "sweep"):
        self.out = Path(out)
        self.settings = settings
        self.key = key
        self.what = what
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

    def open(self, study_text: bytes, *, session: dict, info: dict, resume: bool) -> None:
        """Create the folder, or (``resume``) check that this sweep continues the one in it; take the
        lock and start a session. ``session``: this session's record (devices, executor, ...);
        ``info``: top-level entries of the manifest (study name, options, ``code``: the study's user
        code). The folder must have passed :func:`check_out`."""
        created = [p for p in (self.out, self.out / LOCK, self.chunks, self.out / STUDY) if not p.exists()]
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = filelock.FileLock(self.out / LOCK, timeout=0)
        try:
            self._lock.acquire()
        except filelock.Timeout:
            self._lock = None
            raise RunFolderError(
                self.key, f"{str(self.out)!r} is in use by another {self.what}{_holder(self.out)}"
            ) from None
        try:
            if (self.out / MANIFEST).exists():
                if not resume:  # another sweep began here since check_out looked
                    raise RunFolderError(
                        self.key, f"{str(self.out)!r} already holds a {held_run(self.out)}: {_ELSEWHERE}"
                    )
                self.manifest = self._continued(info.get("code", {}))
            else:
                self.manifest = self._new()
                write_atomic(self.out / STUDY, study_text)
                self.manifest["inputs"] = {STUDY: {"sha256": sha256(study_text)}}
            self.chunks.mkdir(exist_ok=True)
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

    def _continued(self, code: dict) -> dict:
        """The manifest of the sweep this one continues: same settings, or RunFolderError naming the first
        that differs (and, for the study's hash, the user code that changed: ``code`` is this study's);
        a RunFolderWarning if the earlier session ran other versions. A session still marked running
        ended without saying so (killed): it is marked interrupted."""
        old = read_manifest(self.out, self.key)
        check_study_file(self.out, old, self.key)
        for s in old.get("sessions", []):
            if s.get("status") == "running":  # this process holds the lock: that one has ended
                s["status"] = "interrupted"
        settings = {**LEGACY_SETTINGS, **old.get("settings", {})}
        settings.pop("save_traces", None)  # an option, not a setting, since it changes no result
        diff = [k for k, v in self.settings.items() if settings.get(k) != v]
        if diff:
            what = ", ".join(f"{k} (was {settings.get(k)!r}, now {self.settings[k]!r})" for k in diff)
            # Named by the first option in conflict (the study's hash follows samples, seed and
            # controllers too); a changed study file or precision is the study's.
            named = [k for k in diff if k not in ("study_sha256", "precision")]
            changed = changed_code(old.get("code", {}), code) if "study_sha256" in diff else ""
            if changed:
                changed = f"; the code or data it runs has changed since: {changed}"
            raise RunFolderError(
                named[0] if named else "study",
                f"the {self.what} in {str(self.out)!r} was started with other settings: {what}{changed}; "
                "resume it with the same ones (or none: they are taken from the run folder), or choose "
                "another folder",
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
                    f"the {self.what} in {str(self.out)!r} was started with other versions ({what}): the "
                    "chunks computed now may differ from the earlier ones in the last bits"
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
        write_atomic(self.out / MANIFEST, manifest_bytes(self.manifest))

    def update_session(self, **info) -> None:
        """Add to this session's record (e.g. the hardware a cluster's chunks ran on)."""
        self.manifest["sessions"][-1].update(info)

    # -- chunks ----------------------------------------------------------------------------------

    def _journal(self) -> list[ChunkRecord]:
        path = self.out / JOURNAL
        if not path.is_file():
            return []
        out = []
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            try:
                out.append(ChunkRecord(**json.loads(line)))
            except (json.JSONDecodeError, TypeError):
                # A kill can cut the last line short; any other such line was edited. Either way the
                # chunk it meant is verified by its content.
                warnings.warn(
                    RunFolderWarning(
                        f"line {n} of {str(path)!r} is not a chunk record (cut short by a kill, or edited); "
                        "ignored: the chunk it meant is verified by its content"
                    ),
                    stacklevel=3,
                )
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
        # Recorded or not: a record vouches for the bytes, not for the run they came from.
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
        """Every chunk's rows, merged; exactly one row per (controller, sample) or RunFolderError."""
        frames = []
        for c in names:
            for i in range(len(chunks)):
                try:
                    frames.append(pd.read_parquet(self.chunk_path(c, i)))
                except Exception as e:  # noqa: BLE001 - changed since it was verified
                    why = f"is unreadable ({type(e).__name__}); resume the sweep to recompute it"
                    raise RunFolderError(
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
        raise RunFolderError(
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
        return " (one that is starting: it has not written its manifest yet)"
    return f" (pid {s['pid']} on {s['host']}, started {s['start']})" if s.get("status") == "running" else ""


def _source_file(source: str, folder: str) -> str:
    """The file behind a study's ``module:function`` (its module as this process imported it) or
    CSV file, for a message."""
    if ":" in source:
        file = getattr(sys.modules.get(source.split(":")[0]), "__file__", None)
        return f"source file {file!r} ({source})" if file else f"module ({source})"
    return f"file {str(Path(folder) / source) if folder else source!r}"


def changed_code(before: dict, now: dict) -> str:
    """The user code or data whose digest is not the one recorded (``before``), for a message; ""
    for none."""
    return ", ".join(
        f"{key}'s {_source_file(rec.get('source', ''), rec.get('folder', ''))}"
        for key, rec in now.items()
        if key in before and before[key].get("sha256") != rec.get("sha256")
    )


def check_out(out: Path, *, resume: bool, key: str = "out", what: str = "sweep") -> None:
    """``out`` (as :func:`run_folder` gives it) can hold this ``what`` (a sweep, a failure run): a new or
    empty folder, or (``resume``) a run folder; not in use by a live run; writable."""
    if _in_use(out):
        raise RunFolderError(key, f"{str(out)!r} is in use by another {what}{_holder(out)}")
    if (out / MANIFEST).exists():
        if not resume:
            raise RunFolderError(key, f"{str(out)!r} already holds a {held_run(out)}: {_ELSEWHERE}")
    elif out.is_dir() and any(out.iterdir()):
        raise RunFolderError(
            key,
            f"{str(out)!r} exists and is not a jaxquad run folder (it holds other files, and a sweep "
            "writes only into a new or empty folder): choose another folder",
        )
    check_writable(out, key)


def is_failure_run(path: str | Path) -> bool:
    """Whether ``path`` holds a failure run's manifest (its ``run`` is :data:`FAILURE_RUN`), finished or
    not: which reader a folder goes to (each verifies the manifest's seal)."""
    try:
        return json.loads((Path(path) / MANIFEST).read_text()).get("run") == FAILURE_RUN
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        return False


def held_run(out: Path) -> str:
    """What the run folder ``out`` holds, in words."""
    return "failure run" if is_failure_run(out) else "sweep"


def _in_use(out: Path) -> bool:
    """Whether a live sweep holds ``out``'s lock (a lock file alone is no sweep: its process may
    have ended)."""
    if not (out / LOCK).is_file():
        return False
    lock = filelock.FileLock(out / LOCK, timeout=0)
    try:
        lock.acquire()
    except filelock.Timeout:
        return True
    except OSError:  # cannot even open it: the writability check says why
        return False
    lock.release()
    return False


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


def default_out(study_name: str) -> Path:
    """The run folder of a sweep given no ``out``."""
    return RUNS / study_name


def study_bytes(study, path: Path | None) -> bytes:
    """What goes into ``study.toml``: the file itself, or the validated study for a Study object."""
    if path is not None:
        return Path(path).read_bytes()
    return (f"{PYTHON_OBJECT_STUDY}; validated form:\n# " + json.dumps(study.to_json(), default=str)).encode()


def stored_study_name(out: Path, manifest: dict) -> str:
    """The name the run's study had (a file's stem when it sets none), which a study file read again
    takes by default; some folders record it in ``settings_info``."""
    return manifest.get("study_name") or manifest.get("settings_info", {}).get("study_name") or out.name


def study_folder(manifest: dict) -> Path | None:
    """The folder the run's study found its files and modules in (None: a folder that does not record it)."""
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
    says), for resuming it; RunFolderError naming ``key`` if the folder holds none that validates."""
    if not (out / MANIFEST).is_file():
        raise RunFolderError(
            key,
            f"{str(out)!r} " + ("does not exist" if not out.exists() else f"holds no sweep (no {MANIFEST})"),
        )
    manifest = read_manifest(out, key)
    check_study_file(out, manifest, key)
    text = read_stored_study(out)
    if text.startswith(PYTHON_OBJECT_STUDY):
        raise RunFolderError(
            key,
            f"the sweep in {str(out)!r} was given its study as a Python object; resume it with "
            "run_sweep(study, out=..., resume=True)",
        )
    if not text:
        raise RunFolderError(key, f"{str(out)!r} has no readable study.toml; the sweep cannot be resumed")
    name = stored_study_name(out, manifest)
    try:
        study = study_from_text(text, name=name, base=study_folder(manifest))
    except StudyError as e:
        raise RunFolderError(key, f"its study.toml no longer validates ({e})") from None
    return (out / "study.toml").read_bytes(), study
