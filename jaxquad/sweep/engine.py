"""The sweep: a study's samples through every controller, in chunks, stored as they finish, resumable.

For each controller, samples 0..n-1 run in chunks of ``chunk_size`` (:mod:`jaxquad.sweep.chunk`),
here or on a dask cluster (:mod:`jaxquad.sweep.executors`); each chunk is stored in the run folder
the moment it is done (:mod:`jaxquad.sweep.storage`), and the consolidated files are written at
the end. A resumed sweep takes its settings from the run folder's manifest, verifies every stored
chunk, recomputes the missing and the unusable ones, and ends with the results an uninterrupted
run gives, bit for bit.

Reproducibility: the design is drawn up front from the seed (:func:`jaxquad.study.draw_design`),
sample i's sensor-noise key is ``fold_in(PRNGKey(seed), i)``, and every chunk is a pure function
of its samples, so results do not depend on the order chunks run in, on resuming, on the number
of devices, or on the cluster.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pandas as pd

from jaxquad import _stop
from jaxquad.analysis.summary import summarise
from jaxquad.errors import RunFolderError, StudyError, StudyWarning
from jaxquad.study.design import draw_design
from jaxquad.study.errors import integer, options
from jaxquad.study.failure import judge_results
from jaxquad.study.mismatch import all_failed, model_mismatch
from jaxquad.study.parse import load_study
from jaxquad.study.spec import Study
from jaxquad.sweep import cluster
from jaxquad.sweep.chunk import DEFAULT_CHUNK_SIZE, LANES, ChunkTask
from jaxquad.sweep.executors import Executor, LocalExecutor
from jaxquad.sweep.inputs import design_rows
from jaxquad.sweep.progress import ProgressBar
from jaxquad.sweep.run_folder import Run
from jaxquad.sweep.runtime import usable_cores
from jaxquad.sweep.storage import (
    LEGACY_SETTINGS,
    MANIFEST,
    RunDir,
    check_out,
    default_out,
    manifest_bytes,
    read_manifest,
    run_folder,
    stored_study,
    study_bytes,
)
from jaxquad.sweep.timing import time_per_step
from jaxquad.sweep.traces import traces

MAX_LANES = 65536
MAX_CHUNK_SIZE = 1_000_000
#: What a caller may give (None: the default, or on resume the run folder's).
SETTINGS_GIVEN = ("samples", "seed", "controllers", "chunk_size", "lanes", "save_traces")


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated sweep: the study with its overrides, where it is stored, how it is cut."""

    study: Study
    study_text: bytes
    out: Path
    chunk_size: int
    lanes: int
    save_traces: int
    resume: bool
    key: str = "out"

    @property
    def chunks(self) -> list[np.ndarray]:
        n = self.study.sampler.samples
        return [np.arange(s, min(s + self.chunk_size, n)) for s in range(0, n, self.chunk_size)]

    @property
    def settings(self) -> dict:
        """What the results depend on; a resumed sweep must have the same."""
        s = self.study
        return {
            "study_sha256": s.digest(),
            "samples": s.sampler.samples,
            "seed": s.sampler.seed,
            "chunk_size": self.chunk_size,
            "controllers": list(s.controller_names),
            "precision": s.precision,
            "lanes": self.lanes,
        }


def run_sweep(
    study: Study | str | Path,
    *,
    samples: int | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
    chunk_size: int | None = None,
    resume: bool = False,
    controllers: list[str] | None = None,
    save_traces: int | None = None,
    devices: int | None = None,
    scheduler: str | None = None,
    lanes: int | None = None,
    progress: bool = True,
) -> Run:
    """Run a study; return the finished run (its ``results``: one row per (controller, sample)), as
    :func:`jaxquad.sweep.load_run` reads it back.

    Args:
        study: a study file, or a validated :class:`~jaxquad.study.Study`.
        samples, seed: override the study's sampler.samples / sampler.seed.
        out: run folder; default ``runs/<study name>``.
        chunk_size: samples per compiled batch (bounds memory; results do not depend on it); default
            1024, or ``lanes`` if that is more. Each chunk is padded to whole blocks of ``lanes``.
        resume: continue the sweep already in ``out``. Settings left as None (samples, seed,
            controllers, chunk_size, lanes, save_traces) are the run folder's; a given one must
            equal it.
        controllers: run only these of the study's controllers (a list of names; a string is one
            name, or several separated by commas).
        save_traces: keep the time series of this many samples per controller (the worst by RMSE norm,
            diverged first) in ``traces.parquet``; default 0.
        devices: local JAX devices each chunk is sharded over (default all; results do not depend
            on it). On CPU there is one device unless :func:`jaxquad.sweep.use_cpu_devices` ran first,
            which the command line does. Not used with ``scheduler``: each worker shards over its own.
        scheduler: address of a ``dask.distributed`` scheduler (``tcp://HOST:PORT``); the chunks run
            as tasks on its workers and are stored here as they finish (:mod:`jaxquad.sweep.cluster`).
        lanes: samples per vmapped block (default 64, right for CPUs; thousands on a GPU). Results
            do not depend on the chunk size or device count, but do, in the last bits, on this.
        progress: show a progress bar (on standard error).

    Raises:
        StudyError (RunFolderError for the run folder): a bad study, option or folder, named by its
            key or keyword; nothing is written.
        ClusterError: chunks failed on the cluster (the others are stored).
    """
    path = None
    if not isinstance(study, Study):
        path = Path(study)
        study = load_study(path)
    out = run_folder(Path(out) if out is not None else default_out(study.name))
    given = {
        "samples": samples,
        "seed": seed,
        "controllers": controllers,
        "chunk_size": chunk_size,
        "lanes": lanes,
        "save_traces": save_traces,
    }
    plan = _plan(study, study_bytes(study, path), out, resume=resume, given=given, key="out")
    return _run(plan, devices=devices, scheduler=scheduler, progress=progress)


def resume_sweep(
    run_dir: str | Path, *, devices: int | None = None, scheduler: str | None = None, progress: bool = True
) -> Run:
    """Continue the sweep in ``run_dir`` with the study and settings it was started with (from its
    ``study.toml`` and manifest); ``devices`` and ``scheduler`` say where it runs now (results do
    not depend on them). Raises RunFolderError naming what is wrong with the folder (key ``run_dir``)."""
    out = run_folder(Path(run_dir))
    text, study = stored_study(out, key="run_dir")
    plan = _plan(study, text, out, resume=True, given=dict.fromkeys(SETTINGS_GIVEN), key="run_dir")
    return _run(plan, devices=devices, scheduler=scheduler, progress=progress)


def _plan(study: Study, text: bytes, out: Path, *, resume: bool, given: dict, key: str) -> Plan:
    """Validate the caller's settings (``given``: :data:`SETTINGS_GIVEN`, None for the default; on
    resume, the run folder's) and check the folder; nothing is written."""
    stored = _stored(out, key) if resume and (out / MANIFEST).is_file() else {}
    from_folder = {k for k, v in given.items() if v is None and k in stored}
    given = {k: stored.get(k) if v is None else v for k, v in given.items()}
    try:
        study = study.with_overrides(
            samples=given["samples"], seed=given["seed"], controllers=given["controllers"]
        )
    except StudyError as e:
        if e.key not in from_folder:
            raise
        # A value the run folder gave, not the caller: the folder is another study's.
        raise RunFolderError(
            key,
            f"the sweep in {str(out)!r} was started by another study: its {e.key} {stored[e.key]!r} do "
            f"not fit study {study.name!r} ({e.message}); resume it with its own study (jaxquad resume "
            f"{out}), or choose another folder",
        ) from None
    with options():
        lanes = LANES if given["lanes"] is None else integer("lanes", given["lanes"], 1, MAX_LANES)
        # Chunks are padded to whole blocks: by default a chunk is at least one block.
        chunk_size = max(DEFAULT_CHUNK_SIZE, lanes) if given["chunk_size"] is None else given["chunk_size"]
        chunk_size = min(integer("chunk_size", chunk_size, 1, MAX_CHUNK_SIZE), study.sampler.samples)
        traces_ = 0 if given["save_traces"] is None else given["save_traces"]
        save_traces = integer("save_traces", traces_, 0, study.sampler.samples)
    check_out(out, resume=resume, key=key)
    return Plan(study, text, out, chunk_size, lanes, save_traces, resume, key)


def _stored(out: Path, key: str) -> dict:
    """The run folder's value of every setting a caller may give (:data:`SETTINGS_GIVEN`)."""
    manifest = read_manifest(out, key)
    stored = {**LEGACY_SETTINGS, **manifest.get("settings", {}), **manifest.get("options", {})}
    if "save_traces" not in stored:  # a folder that does not record it: what its traces file holds
        traces_file = out / "traces.parquet"
        stored["save_traces"] = (
            int(pd.read_parquet(traces_file).groupby("controller")["sample"].nunique().max())
            if traces_file.is_file()
            else 0
        )
    return stored


def _executor(devices: int | None, scheduler: str | None) -> Executor:
    with options():
        if scheduler is not None:
            if devices is not None:
                raise StudyError(
                    "devices",
                    "applies to a local sweep; with a scheduler each worker uses all of its own devices "
                    "(set JAX_NUM_CPU_DEVICES when starting a worker to choose)",
                )
            return cluster.ClusterExecutor(cluster.connect(scheduler))
        available = jax.local_device_count()
        if devices is not None and devices > available:
            raise StudyError(
                "devices",
                f"must be <= {available}, got {devices} (the JAX devices of this process, on "
                f"{usable_cores()} usable core(s); JAX_NUM_CPU_DEVICES sets the count of CPU devices)",
            )
        return LocalExecutor(available if devices is None else integer("devices", devices, 1, available))


def _run(plan: Plan, *, devices: int | None, scheduler: str | None, progress: bool) -> Run:
    executor = _executor(devices, scheduler)  # before anything is written: a bad address exits 2
    for message in model_mismatch(plan.study):
        warnings.warn(StudyWarning(message), stacklevel=3)
    run = RunDir(plan.out, plan.settings, plan.key)
    status = "interrupted"
    try:
        info = {
            "study_name": plan.study.name,
            "study_folder": plan.study.folder,
            "options": {"save_traces": plan.save_traces},
            "code": plan.study.code(),
        }
        run.open(plan.study_text, session=executor.describe(), info=info, resume=plan.resume)
        results = _execute(plan, run, executor, progress)
        status = "complete"
    finally:
        try:
            if run.opened:
                run.update_session(**executor.describe())
                run.finish(status)
        finally:
            executor.close()
    for message in all_failed(results):
        warnings.warn(StudyWarning(message), stacklevel=3)
    # The manifest as the file holds it: what load_run reads back.
    manifest = json.loads(manifest_bytes(run.manifest))
    return Run(plan.out, manifest, results, plan.study, plan.study_text.decode("utf-8-sig"))


def with_failure_event(study: Study, results: pd.DataFrame) -> pd.DataFrame:
    """The results with the study's ``[failure]`` judged on every row: ``failed`` (the event holds)
    and ``limit_state`` (its continuous g, <= 0 on failure); unchanged without the table."""
    if study.failure is None:
        return results
    judged = judge_results(study, results)
    return results.assign(failed=judged.failed, limit_state=judged.limit_state)


def _execute(plan: Plan, run: RunDir, executor: Executor, progress: bool) -> pd.DataFrame:
    """The chunks still to compute, then the consolidated files."""
    study, chunks, names = plan.study, plan.chunks, list(plan.study.controller_names)
    design = draw_design(study)
    todo = run.verified_chunks(names, chunks, design)
    tasks = [
        ChunkTask(study, c, i, chunks[i], design_rows(design, chunks[i]), plan.chunk_size, plan.lanes)
        for c, i in todo
    ]
    n = study.sampler.samples
    # One bar per controller, counting its samples as their blocks finish; a controller's first
    # block compiles its programs.
    parts = {c: (n, n - sum(len(t.samples) for t in tasks if t.controller == c)) for c in names}
    with ProgressBar(progress, label=study.name, unit="samples", parts=parts) as bar:
        started = set()

        def report(task: ChunkTask, k: int) -> None:
            _stop.check()  # a stop raised where Python swallowed it (jaxquad._stop)
            if k:
                bar.advance(k, part=task.controller)
            elif task.controller not in started:
                started.add(task.controller)
                bar.status("compiling", part=task.controller)

        for task, rows in executor.run(tasks, report):
            run.write_chunk(task.controller, task.index, rows)
            _stop.check()
    results = with_failure_event(study, run.read_chunks(names, chunks))
    run.write_output("results.parquet", results)
    run.write_output("summary.csv", summarise(results))
    # Times are measurements: a resumed sweep keeps those it made (traces are recomputed, the same).
    if study.timing.enabled and not run.has_output("timing.csv"):
        run.write_output("timing.csv", time_per_step(study))
    if plan.save_traces:
        run.write_output("traces.parquet", traces(study, design, results, plan.save_traces, plan.lanes))
    return results
