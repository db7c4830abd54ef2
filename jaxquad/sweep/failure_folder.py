"""The run folder of ``jaxquad failure``: its evaluations stored as they are made, replayed on resume,
and the finished folder read back, verified.

A failure estimator (:mod:`jaxquad.analysis.rare_events`) is a deterministic program of its seed and
of the limit-state values it is handed: the points it asks for next follow from the values it got.
So a run is resumed by replaying it: :class:`EvaluationJournal` stands between the estimator and the
closed loop, answers each call from the folder where the folder holds it (after checking that the
call asks for exactly the stored points, bit for bit, of the same kind and cell), and runs the closed
loop only for the calls it does not hold. The estimate of a resumed run is then that of an
uninterrupted one, bit for bit, and the closed loops already run are not run again; an interrupted
run loses at most the calls since its last checkpoint (each subset level, and every few seconds).

The folder is a sweep's (:mod:`jaxquad.sweep.storage`: a sealed manifest with the run's settings and
sessions, ``study.toml`` against its record, chunks with their sha256 in a journal, the lock), with
these files of its own::

    chunks/<controller>-<chunk:06d>.parquet   the calls stored at one checkpoint
    evaluations.parquet   every closed loop the estimator ran, in order (:data:`EVALUATION_COLUMNS`,
                          then u_0 .. u_{d-1}, the parameters in physical units, g, failed)
    failure.json          the estimate (jaxquad.search.failure)

A stored call that is not what the replay asks for means the estimators' code (or the folder) has
changed since it was stored: the run cannot continue there, and :class:`~jaxquad.errors.RunFolderError`
says so. A chunk whose bytes do not match its record is dropped, with a
:class:`~jaxquad.sweep.storage.RunFolderWarning`, and its calls are run again.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from jaxquad.errors import RunFolderError, StudyError
from jaxquad.study.parse import study_from_text
from jaxquad.study.spec import Study
from jaxquad.sweep.run_folder import check_files, check_records
from jaxquad.sweep.storage import (
    FAILURE_RUN,
    MANIFEST,
    STUDY,
    RunDir,
    RunFolderWarning,
    file_sha256,
    read_manifest,
    read_stored_study,
    run_folder,
    stored_study_name,
    study_folder,
)

FAILURE_JSON = "failure.json"
EVALUATIONS = "evaluations.parquet"
#: evaluations.parquet's first columns: the row (the closed loop's number in the run), the estimator's
#: call it was part of, the cell of the discrete parameters, and ``g`` or ``gradient`` (a loop
#: differentiated for a design-point search).
EVALUATION_COLUMNS = ("sample", "call", "cell", "kind")
#: Seconds between checkpoints within a stage that has no levels (Monte Carlo batches, a design-point
#: search): what an interruption can lose.
CHECKPOINT_S = 10.0

#: The command that reruns one closed loop of a run folder (``jaxquad simulate``'s), which failure.json
#: prints beside each design point: the one place outside the command line that spells its flags
#: (tests/test_layers.py checks them against the command).
RERUN_COMMAND = "jaxquad simulate --run {run} --sample {sample}"

Physical = Callable[[np.ndarray, int], dict[str, np.ndarray]]


def u_columns(d: int) -> list[str]:
    return [f"u_{j}" for j in range(d)]


class EvaluationJournal:
    """The calls of one failure run, stored in ``run``'s chunks and replayed from them (module docstring).

    Args:
        run: the opened run folder.
        controller: names the chunks.
        d: the dimension of the standard normal space.
        physical: ``physical(u, cell)``, the parameters in physical units of the points ``u`` of a cell,
            for evaluations.parquet.
    """

    def __init__(self, run: RunDir, controller: str, d: int, physical: Physical):
        self.run, self.controller, self.d, self.physical = run, controller, d, physical
        self.stored: dict[int, pd.DataFrame] = {}
        self.calls: list[pd.DataFrame] = []
        self._pending: list[pd.DataFrame] = []
        self._next_chunk = 0
        self._last = time.monotonic()
        self._load()

    # -- the folder's calls -----------------------------------------------------------------------

    def _load(self) -> None:
        """The calls of every stored chunk that checks out against its record."""
        chunks = self.run.manifest.get("chunks", {})
        for path in sorted(self.run.chunks.glob(f"{self.controller}-*.parquet")):
            key = path.stem
            self._next_chunk = max(self._next_chunk, int(key.rsplit("-", 1)[1]) + 1)
            rec = chunks.get(key)
            why = None
            if rec is not None and file_sha256(path) != rec["sha256"]:
                why = "its bytes do not match the recorded sha256 (truncated, corrupt or replaced)"
            else:
                try:
                    frame = pd.read_parquet(path)
                except Exception as e:  # noqa: BLE001 - any unreadable file
                    why = f"it is unreadable ({type(e).__name__})"
            if why is not None:
                warnings.warn(
                    RunFolderWarning(
                        f"chunk {key} of {str(self.run.out)!r}: {why}; its closed loops run again"
                    ),
                    stacklevel=3,
                )
                chunks.pop(key, None)
                continue
            for call, rows in frame.groupby("call", sort=True):
                self.stored[int(call)] = rows.reset_index(drop=True)

    # -- the oracle the estimators call ---------------------------------------------------------------

    def limit_state(self, cell: int, make: Callable[[], object]):
        """``(g, gradient)`` of cell ``cell`` as the estimators call them, answered from the folder where
        it holds the call; ``make()`` builds the closed-loop limit state (with ``__call__`` and
        ``gradient``), the first time a call is not stored (a finished run replays without compiling)."""
        built = []

        def closed_loop():
            if not built:
                built.append(make())
            return built[0]

        def g(u):
            return self._call(cell, "g", u, lambda x: (closed_loop()(x), None))[0]

        def gradient(u):
            return self._call(cell, "gradient", u, lambda x: closed_loop().gradient(x))

        return g, gradient

    def _call(self, cell: int, kind: str, u, evaluate):
        u = np.asarray(u, np.float64)
        k = len(self.calls)
        stored = self.stored.get(k)
        if stored is not None:
            self._check(k, stored, cell, kind, u)
            self.calls.append(stored)
            value = stored["g"].to_numpy()
            grad = stored[[f"dg_{c}" for c in u_columns(self.d)]].to_numpy() if kind == "gradient" else None
            return value, grad
        value, grad = evaluate(u)
        value = np.asarray(value, np.float64)
        frame = self._frame(k, cell, kind, u, value, grad)
        self.calls.append(frame)
        if self._pending and int(self._pending[-1]["call"].iloc[0]) != k - 1:
            self.checkpoint()  # a chunk holds consecutive calls
        self._pending.append(frame)
        if time.monotonic() - self._last > CHECKPOINT_S:
            self.checkpoint()
        return value, None if grad is None else np.asarray(grad, np.float64)

    def _check(self, k: int, stored: pd.DataFrame, cell: int, kind: str, u: np.ndarray) -> None:
        held = stored[u_columns(self.d)].to_numpy()
        if (
            stored["kind"].iloc[0] != kind
            or int(stored["cell"].iloc[0]) != cell
            or held.shape != u.shape
            or not np.array_equal(held, u)
        ):
            raise RunFolderError(
                "run_dir",
                f"call {k} stored in {str(self.run.out)!r} is not the one this run asks for (other points, "
                "kind or cell): the estimators' code, or the folder, has changed since it was stored; "
                "resume it with the version that started it, or start the run again in a new folder",
            )

    def _frame(self, k, cell, kind, u, value, grad) -> pd.DataFrame:
        n = len(u)
        start = sum(len(c) for c in self.calls)
        cols = {
            "sample": np.arange(start, start + n, dtype=np.int64),
            "call": np.full(n, k, np.int64),
            "cell": np.full(n, cell, np.int64),
            "kind": [kind] * n,
        }
        cols.update({c: u[:, j] for j, c in enumerate(u_columns(self.d))})
        cols.update(self.physical(u, cell))
        cols["g"] = value
        cols["failed"] = ~(value > 0)  # NaN, a loop that broke down, is a failure
        if grad is not None:
            grad = np.asarray(grad, np.float64)
            cols.update({f"dg_{c}": grad[:, j] for j, c in enumerate(u_columns(self.d))})
        return pd.DataFrame(cols)

    def checkpoint(self) -> None:
        """Store the calls run since the last checkpoint as one chunk."""
        self._last = time.monotonic()
        if not self._pending:
            return
        frame = pd.concat(self._pending, ignore_index=True)
        self._pending = []
        self.run.write_chunk(self.controller, self._next_chunk, frame)
        self._next_chunk += 1

    def evaluations(self) -> pd.DataFrame:
        """Every closed loop of the run so far, in order (evaluations.parquet: the gradients left out)."""
        if not self.calls:
            return pd.DataFrame(columns=[*EVALUATION_COLUMNS, *u_columns(self.d), "g", "failed"])
        frame = pd.concat(self.calls, ignore_index=True)
        return frame.drop(columns=[c for c in frame.columns if c.startswith("dg_")])


# ---------------------------------------------------------------------------
# A finished failure run, read back.


@dataclasses.dataclass(frozen=True)
class FailureFolder:
    """A finished ``jaxquad failure`` run folder, verified: its ``manifest``, ``record`` (failure.json),
    ``evaluations`` (evaluations.parquet), the ``study`` it ran (None where study.toml no longer
    validates) and ``study_text``."""

    path: Path
    manifest: dict
    record: dict
    evaluations: pd.DataFrame
    study: Study | None
    study_text: str


def load_failure_run(path: str | Path, *, key: str = "run_dir") -> FailureFolder:
    """The finished failure run in ``path``, verified as a sweep's folder is (the seal, study.toml, the
    journal, every chunk and output against its sha256).

    Raises:
        RunFolderError: naming ``key`` and the file that is missing, unfinished, changed or not as recorded.
    """
    out = run_folder(Path(path))
    if not (out / MANIFEST).is_file():
        raise RunFolderError(key, f"{str(out)!r} holds no run folder (no {MANIFEST})")
    manifest = read_manifest(out, key)
    if manifest.get("run") != FAILURE_RUN:
        raise RunFolderError(key, f"{str(out)!r} holds a sweep, not a failure run (jaxquad failure)")
    if manifest.get("status") != "complete":
        raise RunFolderError(
            key,
            f"the failure run in {str(out)!r} is not finished (manifest status {manifest.get('status')!r}); "
            f"resume it first: jaxquad resume {out}",
        )
    missing = [f for f in (STUDY, FAILURE_JSON, EVALUATIONS) if not (out / f).is_file()]
    if missing:
        raise RunFolderError(key, f"{str(out)!r} is not a finished failure run: missing {', '.join(missing)}")
    check_records(out, manifest, key)
    check_files(out, manifest, key)
    record = json.loads((out / FAILURE_JSON).read_text())
    evaluations = pd.read_parquet(out / EVALUATIONS)
    text = read_stored_study(out)
    try:
        study = study_from_text(text, name=stored_study_name(out, manifest), base=study_folder(manifest))
    except StudyError:  # a study that no longer validates: the records still read
        study = None
    return FailureFolder(out, manifest, record, evaluations, study, text)
