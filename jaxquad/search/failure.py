"""How rare is failure: a study's ``[failure]`` event estimated for one controller (``jaxquad failure``).

The estimators of :mod:`jaxquad.analysis.rare_events` take a limit state on the standard normal
space; this module is the program between them and the closed loop. A batch of points u (n, d) is
mapped to the study's uncertain parameters (:mod:`jaxquad.study.standard_normal`: each ``dist``
through its CDF), put on the study's nominal loops by the parameter registry, run as one jitted,
vmapped program of fixed width (padded, so the estimators' varying batch sizes never recompile), and
judged by the study's ``[failure]`` (:func:`jaxquad.study.failure.study_limit_state`). Its gradient
in u, for the design points of ``importance``, is the same program's: the registry, the map and the
loop are differentiable.

``choice`` and ``grid`` parameters are conditioned on: the estimate is run once per combination of
their values (a cell of the map) and combined, P(F) = sum_c w_c P(F | c), the variance sum_c w_c^2
var_c. Sensor noise is refused (it is no coordinate of the standard normal space, and the loop's
noise would be the same draw at every evaluation). The study's precision is the loop's: a float32
study's g carries float32's rounding, which matters only where g is within ~1e-6 of 0.

Outputs in ``out`` (default ``runs/<study>/failure-<controller>``), a run folder as a sweep's
(:mod:`jaxquad.sweep.failure_folder`): every closed loop stored as it is run, so that ``jaxquad resume``
continues an interrupted run by replaying them; ``evaluations.parquet`` (each closed loop: its point,
parameters, g) and ``failure.json`` (the estimate, its interval and CoV, the method, the closed-loop
evaluations and the wall time, where failure lies, per cell the estimator's own record and the design
points in physical units with the command that reruns each).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec
from scipy.special import ndtri as special_ndtri

from jaxquad.analysis import rare_events
from jaxquad.analysis.rare_events import FailureEstimate, lognormal_interval
from jaxquad.choices import FAILURE_METHODS
from jaxquad.errors import RunFolderError
from jaxquad.search.tune import pick_controller
from jaxquad.simulate import simulate
from jaxquad.study.controllers import add_named_controller
from jaxquad.study.errors import StudyError, choice, integer, options, positive
from jaxquad.study.failure import study_limit_state
from jaxquad.study.parse import load_study
from jaxquad.study.spec import Study
from jaxquad.study.standard_normal import Cell, StandardNormalMap, standard_normal_map
from jaxquad.sweep.chunk import LANES
from jaxquad.sweep.failure_folder import (
    EVALUATIONS,
    FAILURE_JSON,
    RERUN_COMMAND,
    EvaluationJournal,
    u_columns,
)
from jaxquad.sweep.inputs import noisy, nominal_inputs, standard_normal_inputs
from jaxquad.sweep.runtime import device_kind, precision
from jaxquad.sweep.storage import (
    FAILURE_RUN,
    RunDir,
    check_out,
    default_out,
    is_failure_run,
    read_manifest,
    run_folder,
    sha256,
    stored_study,
    study_bytes,
    write_atomic,
)

#: Blocks of LANES loops per device per call of the jitted program (the estimators' batches are padded
#: to a multiple): 128 loops a device, wide enough to amortise a call, narrow enough to pad little.
BLOCKS = 2


@dataclasses.dataclass(frozen=True)
class FailureRun:
    """What :func:`run_failure` found: the combined ``probability``, its 95% interval and CoV, the
    ``evaluations`` (closed loops) and ``wall_s`` it took, one estimator result per cell, and the
    folder ``out`` holding ``failure.json``."""

    controller: str
    method: str
    probability: float
    ci_low: float
    ci_high: float
    cov: float
    evaluations: int
    wall_s: float
    cells: tuple[tuple[Cell, FailureEstimate], ...]
    out: Path
    record: dict


def call_width() -> int:
    """Closed loops per call of the jitted program: :data:`BLOCKS` blocks of lanes per local device."""
    return LANES * BLOCKS * jax.local_device_count()


class ClosedLoopLimitState:
    """g(u) of one controller of a study, on one cell: numpy in, numpy out, any number of rows
    (module docstring). Rows run in blocks of :data:`jaxquad.sweep.chunk.LANES` lanes, as a sweep's
    samples do, :data:`BLOCKS` blocks per local device per call, sharded over the devices; the last
    call is padded and its spare lanes dropped, so the estimators count only real rows. A row's lane
    is its index modulo the block width whatever the device count, so its g is the same, bit for bit,
    on one device or several (its gradient to rounding). :meth:`gradient` gives (g, dg/du)."""

    def __init__(self, study: Study, controller: str, smap: StandardNormalMap, cell: Cell):
        self.study, self.controller, self.smap, self.cell = study, controller, smap, cell
        base = nominal_inputs(study, controller, np.arange(LANES))
        self.dtype = base.plant.inertia.dtype
        devices = jax.local_device_count()
        self.width = call_width()

        def block_g(u):
            inputs = standard_normal_inputs(base, study, controller, smap, cell, u)
            metrics = jax.vmap(simulate)(inputs.controller, inputs.scenario, inputs.plant).metrics
            return study_limit_state(study, metrics)

        def total(u):
            g = block_g(u)
            return jnp.sum(g), g

        def block_value_and_grad(u):
            # The lanes are independent loops: the gradient of their sum is each lane's own.
            (_, g), grad = jax.value_and_grad(total, has_aux=True)(u)
            return g, grad

        def blocks(fn):
            def limit_state_program(u):
                shaped = u.reshape((-1, LANES, u.shape[-1]))
                out = jax.lax.map(fn, shaped)
                return jax.tree_util.tree_map(lambda v: v.reshape((-1, *v.shape[2:])), out)

            if devices == 1:
                return limit_state_program
            mesh = Mesh(np.array(jax.local_devices()), ("samples",))
            spec = PartitionSpec("samples")
            sharded = jax.shard_map(
                limit_state_program, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False
            )
            return functools.wraps(limit_state_program)(sharded)

        self._g = jax.jit(blocks(block_g))
        self._value_and_grad = jax.jit(blocks(block_value_and_grad))

    def _padded(self, fn, u: np.ndarray):
        u = np.asarray(u, np.float64)
        outs = []
        for start in range(0, u.shape[0], self.width):
            block = u[start : start + self.width]
            k = block.shape[0]
            if k < self.width:  # spare lanes repeat the call's first row: one program, counted once
                block = np.concatenate([block, np.repeat(block[:1], self.width - k, axis=0)])
            outs.append((fn(jnp.asarray(block, self.dtype)), k))
        return outs

    def __call__(self, u) -> np.ndarray:
        outs = self._padded(self._g, u)
        return np.concatenate([np.asarray(g, np.float64)[:k] for g, k in outs]) if outs else np.zeros(0)

    def gradient(self, u) -> tuple[np.ndarray, np.ndarray]:
        outs = self._padded(self._value_and_grad, u)
        g = np.concatenate([np.asarray(gv, np.float64)[:k] for (gv, _), k in outs])
        grad = np.concatenate([np.asarray(gr, np.float64)[:k] for (_, gr), k in outs])
        return g, grad


def run_failure(
    study: Study | str | Path,
    *,
    controller: str | None = None,
    method: str = "subset",
    target_cov: float | None = 0.1,
    max_evaluations: int = 100_000,
    samples: int = 2000,
    seed: int | None = None,
    starts: int = 16,
    max_iterations: int = 100,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = False,
) -> FailureRun:
    """The probability of the study's ``[failure]`` event for ``controller`` by ``method`` (one of
    :data:`jaxquad.choices.FAILURE_METHODS`), to ``target_cov`` or ``max_evaluations`` closed loops;
    ``samples``: subset simulation's samples per level, importance sampling's draws, Monte Carlo's
    batch; ``starts`` and ``max_iterations``: importance's design-point searches and their HL-RF
    iterations; ``resume``: continue the run in ``out`` (its settings must be these; see also
    :func:`resume_failure`); ``progress``: each level of subset simulation, or each estimate, on
    stderr as it is done. See the module docstring.

    Raises:
        StudyError: a bad study or option (named by its keyword), before anything is written;
            RunFolderError for the run folder.
    """
    path = None
    if not isinstance(study, Study):
        path = Path(study)
        study = load_study(path)
    text = study_bytes(study, path)
    given = controller
    study, added = add_named_controller(study, controller)
    controller = added.name if added is not None else controller
    with options():
        name = pick_controller(study, controller)
        choice("method", method, FAILURE_METHODS)
        if target_cov is not None:
            positive("target_cov", target_cov)
        integer("max_evaluations", max_evaluations, 1, 10**10)
        integer("samples", samples, 10, 10**7)
        integer("starts", starts, 1, 10**4)
        integer("max_iterations", max_iterations, 1, 10**4)
        seed = study.sampler.seed if seed is None else integer("seed", seed, 0, 2**32 - 1)
        if study.failure is None:
            raise StudyError(
                "study",
                "has no [failure] table: say what counts as failure (docs/failure.md), e.g. "
                '[failure] any = ["diverged"]',
            )
        if noisy(study):
            raise StudyError(
                "study",
                "has sensor noise, which the failure estimators cannot sample (it is no coordinate of the "
                "standard normal space); set noise_std to 0 and leave out noise_*_std",
            )
        smap = standard_normal_map(study)
        if smap.d == 0:
            raise StudyError(
                "uncertain", "no continuous uncertain parameter: there is nothing to estimate over"
            )
    out = run_folder(Path(out) if out is not None else _default_folder(study, name))
    check_out(out, resume=resume, what="failure run")
    settings = {
        "study_sha256": study.digest(),
        "controller": given if given is not None else name,
        "method": method,
        "target_cov": target_cov,
        "max_evaluations": max_evaluations,
        "samples": samples,
        "seed": seed,
        "starts": starts,
        "max_iterations": max_iterations,
        "precision": study.precision,
    }
    run = RunDir(out, settings, what="failure run")
    info = {
        "run": FAILURE_RUN,
        "study_name": study.name,
        "study_folder": study.folder,
        "code": study.code(),
    }
    session = {"executor": "local", "devices": jax.local_device_count(), "device_kind": device_kind()}
    run.open(text, session=session, info=info, resume=resume)
    status, journal = "interrupted", None
    t0 = time.perf_counter()
    try:
        journal = EvaluationJournal(run, name, smap.d, _physical(smap))
        results = _estimate_cells(journal, study, name, smap, settings, progress)
        wall = time.perf_counter() - t0
        record = _record(study, name, method, smap, results, journal, wall + _earlier_wall(run), out)
        _write_outputs(run, journal, record)
        status = "complete"
    finally:
        if run.opened:
            if status != "complete" and journal is not None:
                journal.checkpoint()  # the calls that finished are kept for the resume
            run.finish(status)
    p, low, high, cov = (record[k] for k in ("probability", "ci_low", "ci_high", "cov"))
    cov = math.inf if cov is None else cov
    return FailureRun(
        name, method, p, low, high, cov, record["evaluations"], record["wall_s"], tuple(results), out, record
    )


def default_failure_folder(study: Study | str | Path, controller: str | None = None) -> Path:
    """The run folder of a failure run given no ``out``: ``runs/<study>/failure-<controller>``, the
    controller as :func:`run_failure` picks it (a user factory's by its name)."""
    if not isinstance(study, Study):
        study = load_study(Path(study))
    study, added = add_named_controller(study, controller)
    return _default_folder(study, added.name if added is not None else pick_controller(study, controller))


def _default_folder(study: Study, controller: str) -> Path:
    return default_out(study.name) / f"failure-{controller}"


def resume_failure(run_dir: str | Path, *, progress: bool = False) -> FailureRun:
    """Continue the failure run in ``run_dir`` with the study and settings it was started with (its
    ``study.toml`` and manifest): the stored closed loops are replayed, not run again, and the estimate
    is an uninterrupted run's, bit for bit. RunFolderError naming ``run_dir`` if it holds none."""
    out = run_folder(Path(run_dir))
    if not is_failure_run(out):
        raise RunFolderError("run_dir", f"{str(out)!r} holds no failure run (jaxquad failure)")
    _, study = stored_study(out, key="run_dir")
    settings = read_manifest(out, "run_dir")["settings"]
    return run_failure(
        study,
        controller=settings["controller"],
        method=settings["method"],
        target_cov=settings["target_cov"],
        max_evaluations=settings["max_evaluations"],
        samples=settings["samples"],
        seed=settings["seed"],
        starts=settings["starts"],
        max_iterations=settings["max_iterations"],
        out=out,
        resume=True,
        progress=progress,
    )


def _estimate_cells(journal, study, name, smap, settings, progress):
    """One estimate per cell, each cell's closed loops through the journal, a checkpoint per level."""
    results = []
    with precision(study.precision):
        for i, cell in enumerate(smap.cells):
            g, gradient = journal.limit_state(
                i, functools.partial(ClosedLoopLimitState, study, name, smap, cell)
            )
            where = f" ({', '.join(f'{k} = {v:g}' for k, v in cell.values)})" if cell.values else ""
            report = _progress(f"{name}{where}", journal, progress)
            estimate = _estimate(g, gradient, smap.d, settings, settings["seed"] + i, report)
            journal.checkpoint()
            results.append((cell, estimate))
            if progress:
                print(
                    f"{name}{where}: P = {estimate.probability:.4g}, {estimate.evaluations} closed loops",
                    file=sys.stderr,
                    flush=True,
                )
    return results


def _progress(label: str, journal: EvaluationJournal, show: bool):
    """At each subset level: a checkpoint, and (``show``) one line on stderr with its threshold,
    conditional probability and the loops so far."""

    spent = [0]

    def report(level) -> None:
        journal.checkpoint()
        spent[0] += level.evaluations
        if show:
            print(
                f"{label}: run {level.run}, level threshold {level.threshold:.4g}, P(level | previous) "
                f"{level.conditional_probability:.3g}, {spent[0]} closed loops so far",
                file=sys.stderr,
                flush=True,
            )

    return report


def _estimate(g, gradient, d, settings, seed, progress=None) -> FailureEstimate:
    method, target_cov = settings["method"], settings["target_cov"]
    max_evaluations, samples = settings["max_evaluations"], settings["samples"]
    if method == "mc":
        return rare_events.mc(
            g, d, max_evaluations=max_evaluations, batch=samples, target_cov=target_cov, seed=seed
        )
    if method == "subset":
        return rare_events.subset(
            g,
            d,
            samples=samples,
            target_cov=target_cov,
            max_evaluations=max_evaluations,
            seed=seed,
            progress=progress,
        )
    return rare_events.importance(
        g,
        gradient,
        d,
        samples=samples,
        batch=call_width(),
        target_cov=target_cov,
        starts=settings["starts"],
        max_iterations=settings["max_iterations"],
        fallback_options={"max_evaluations": max_evaluations, "progress": progress},
        seed=seed,
    )


def _physical(smap: StandardNormalMap):
    return lambda u, cell: smap.to_physical(u, cell=smap.cells[cell])


def _earlier_wall(run: RunDir) -> float:
    """The wall time of the sessions before this one (a resumed run's total is theirs and this one's)."""
    return sum(s.get("wall_s") or 0.0 for s in run.manifest["sessions"][:-1])


def _record(study, controller, method, smap, results, journal, wall, out: Path) -> dict:
    """failure.json: the cells combined (module docstring), where failure lies, the design points."""
    p = sum(c.weight * r.probability for c, r in results)
    var = sum((c.weight * r.probability * (r.cov if math.isfinite(r.cov) else 0.0)) ** 2 for c, r in results)
    cov = math.sqrt(var) / p if p > 0 else math.inf
    if len(results) == 1:
        low, high = results[0][1].ci_low, results[0][1].ci_high
    else:
        low, high = lognormal_interval(p, cov) if p > 0 else (0.0, max(r.ci_high for _, r in results))
    evaluations = sum(r.evaluations for _, r in results)
    frame = journal.evaluations()
    return _finite(
        {
            "study": study.name,
            "controller": controller,
            "method": method,
            "failure": [dataclasses.asdict(c) for c in study.failure.any],
            "probability": p,
            "ci_low": low,
            "ci_high": high,
            "cov": cov if math.isfinite(cov) else None,
            "evaluations": evaluations,
            "closed_loops_run": int(len(frame)),
            "wall_s": wall,
            "parameters": list(smap.names),
            **_where_failure_lies(smap, results),
            "cells": [
                {
                    "values": dict(c.values),
                    "weight": c.weight,
                    "estimate": r.to_json(),
                    "design_points": _design_points(smap, i, c, r, frame, out),
                }
                for i, (c, r) in enumerate(results)
            ],
        }
    )


def _where_failure_lies(smap: StandardNormalMap, results) -> dict:
    """Per parameter, P(F | the parameter in each quartile of its prior) (the estimators'
    ``quartile_probabilities``, combined over the cells as P(F) is, times 4), the quartiles' edges in
    physical units, and the two parameters whose rates differ most between quartiles (the report's map)."""
    parts = [(c.weight, r.quartile_probabilities) for c, r in results]
    if any(q is None for _, q in parts):
        return {"quartile_rates": None, "quartile_edges": None, "map": None}
    rates = 4 * sum(w * np.asarray(q) for w, q in parts)
    # The edges are the continuous parameters': any cell's values will do for the discrete ones.
    probabilities = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    u = np.repeat(special_ndtri(probabilities)[:, None], smap.d, axis=1)
    edges = smap.to_physical(u, cell=smap.cells[0])
    order = np.argsort(-(rates.max(axis=1) - rates.min(axis=1)), kind="stable")
    return {
        "quartile_rates": {name: rates[j].tolist() for j, name in enumerate(smap.names)},
        "quartile_edges": {name: edges[name].tolist() for name in smap.names},
        "map": {"x": smap.names[order[0]], "y": smap.names[order[1]]} if smap.d >= 2 else None,
    }


def _write_outputs(run: RunDir, journal: EvaluationJournal, record: dict) -> None:
    """evaluations.parquet and failure.json, each with its sha256 in the manifest."""
    run.write_output(EVALUATIONS, journal.evaluations())
    data = (json.dumps(record, indent=2) + "\n").encode()
    write_atomic(run.out / FAILURE_JSON, data)
    run.manifest.setdefault("outputs", {})[FAILURE_JSON] = {"sha256": sha256(data)}


def _design_points(smap: StandardNormalMap, index: int, cell: Cell, r: FailureEstimate, frame, out) -> list:
    """The design points in physical units with their g and reliability index (importance only), each
    with the closed loop of evaluations.parquet that ran it and the command that reruns it."""
    dp = r.design_points
    if dp is None or len(dp.u) == 0:
        return []
    values = smap.to_physical(np.asarray(dp.u), cell=cell)
    rows = frame[frame["cell"] == index]
    held = rows[u_columns(smap.d)].to_numpy()
    points = []
    for i in range(len(dp.u)):
        at = np.flatnonzero((held == np.asarray(dp.u[i])).all(axis=1))
        sample = int(rows["sample"].iloc[at[0]]) if len(at) else None
        points.append(
            {
                "beta": float(dp.beta[i]),
                "g": float(dp.g[i]),
                "parameters": {k: float(v[i]) for k, v in values.items()},
                "sample": sample,
                "command": None if sample is None else rerun_command(out, sample),
            }
        )
    return points


def rerun_command(out: Path, sample: int) -> str:
    """The command that reruns closed loop ``sample`` of the failure run in ``out``."""
    return RERUN_COMMAND.format(run=shlex.quote(str(out)), sample=sample)


def _finite(v):
    """JSON without NaN or inf (null instead): what every reader of JSON reads."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v
