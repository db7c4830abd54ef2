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

Outputs in ``out`` (default ``runs/<study>/failure-<controller>``): ``failure.json`` (the estimate,
its interval and CoV, the method, the closed-loop evaluations and the wall time, per cell the
estimator's own record, and the design points in physical units) and ``study.json`` (the validated
study it ran).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from jaxquad.analysis import rare_events
from jaxquad.analysis.rare_events import FailureEstimate, lognormal_interval
from jaxquad.choices import FAILURE_METHODS
from jaxquad.search.tune import add_named_controller, pick_controller
from jaxquad.simulate import simulate
from jaxquad.study.errors import StudyError, choice, integer, options, positive
from jaxquad.study.failure import study_limit_state
from jaxquad.study.parameters import apply_values
from jaxquad.study.parse import load_study
from jaxquad.study.spec import Study
from jaxquad.study.standard_normal import Cell, StandardNormalMap, standard_normal_map
from jaxquad.sweep.chunk import LANES
from jaxquad.sweep.inputs import noisy, nominal_inputs
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.storage import check_new_output, write_atomic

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
        self.width = LANES * BLOCKS * devices

        def block_g(u):
            values = smap.to_physical_jax(u, cell=cell)
            inputs = apply_values(base, values, controller=controller, study=study)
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
    out: str | Path | None = None,
    progress: bool = False,
) -> FailureRun:
    """The probability of the study's ``[failure]`` event for ``controller`` by ``method`` (one of
    :data:`jaxquad.choices.FAILURE_METHODS`), to ``target_cov`` or ``max_evaluations`` closed loops;
    ``samples``: subset simulation's samples per level, importance sampling's draws, Monte Carlo's
    batch; ``progress``: each level of subset simulation, or each estimate, on stderr as it is done.
    See the module docstring.

    Raises:
        StudyError: a bad study or option (named by its keyword), before anything is written.
    """
    if not isinstance(study, Study):
        study = load_study(Path(study))
    study, added = add_named_controller(study, controller)
    controller = added.name if added is not None else controller
    with options():
        name = pick_controller(study, controller)
        choice("method", method, FAILURE_METHODS)
        if target_cov is not None:
            positive("target_cov", target_cov)
        integer("max_evaluations", max_evaluations, 1, 10**10)
        integer("samples", samples, 10, 10**7)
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
        out = Path(out) if out is not None else Path("runs") / study.name / f"failure-{name}"
        check_new_output(out, "failure.json", "failure")
    t0 = time.perf_counter()
    results = []
    with precision(study.precision):
        for i, cell in enumerate(smap.cells):
            g = ClosedLoopLimitState(study, name, smap, cell)
            where = f" ({', '.join(f'{k} = {v:g}' for k, v in cell.values)})" if cell.values else ""
            report = _progress(f"{name}{where}") if progress else None
            estimate = _estimate(method, g, smap.d, target_cov, max_evaluations, samples, seed + i, report)
            results.append((cell, estimate))
            if progress:
                print(
                    f"{name}{where}: P = {estimate.probability:.4g}, {estimate.evaluations} closed loops",
                    file=sys.stderr,
                    flush=True,
                )
    wall = time.perf_counter() - t0
    return _write(study, name, method, smap, results, wall, out)


def _progress(label: str):
    """One line on stderr per subset level: its threshold, conditional probability and the loops so far."""

    spent = [0]

    def report(level) -> None:
        spent[0] += level.evaluations
        print(
            f"{label}: run {level.run}, level threshold {level.threshold:.4g}, P(level | previous) "
            f"{level.conditional_probability:.3g}, {spent[0]} closed loops so far",
            file=sys.stderr,
            flush=True,
        )

    return report


def _estimate(method, g, d, target_cov, max_evaluations, samples, seed, progress=None) -> FailureEstimate:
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
        g.gradient,
        d,
        samples=samples,
        batch=g.width,
        target_cov=target_cov,
        fallback_options={"max_evaluations": max_evaluations},
        seed=seed,
    )


def _write(study, controller, method, smap, results, wall, out: Path) -> FailureRun:
    """Combine the cells (module docstring) and write ``failure.json`` and ``study.json``."""
    p = sum(c.weight * r.probability for c, r in results)
    var = sum((c.weight * r.probability * (r.cov if math.isfinite(r.cov) else 0.0)) ** 2 for c, r in results)
    cov = math.sqrt(var) / p if p > 0 else math.inf
    if len(results) == 1:
        low, high = results[0][1].ci_low, results[0][1].ci_high
    else:
        low, high = lognormal_interval(p, cov) if p > 0 else (0.0, max(r.ci_high for _, r in results))
    evaluations = sum(r.evaluations for _, r in results)
    record = {
        "study": study.name,
        "controller": controller,
        "method": method,
        "failure": [dataclasses.asdict(c) for c in study.failure.any],
        "probability": p,
        "ci_low": low,
        "ci_high": high,
        "cov": cov if math.isfinite(cov) else None,
        "evaluations": evaluations,
        "wall_s": wall,
        "parameters": list(smap.names),
        "cells": [
            {
                "values": dict(c.values),
                "weight": c.weight,
                "estimate": r.to_json(),
                "design_points": _design_points(smap, c, r),
            }
            for c, r in results
        ],
    }
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "study.json", _study_text(study))
    write_atomic(out / "failure.json", (json.dumps(_finite(record), indent=2) + "\n").encode())
    return FailureRun(controller, method, p, low, high, cov, evaluations, wall, tuple(results), out, record)


def _design_points(smap: StandardNormalMap, cell: Cell, r: FailureEstimate) -> list[dict]:
    """The design points in physical units with their g and reliability index (importance only)."""
    dp = r.design_points
    if dp is None or len(dp.u) == 0:
        return []
    values = smap.to_physical(np.asarray(dp.u), cell=cell if smap.discrete else None)
    return [
        {
            "beta": float(dp.beta[i]),
            "g": float(dp.g[i]),
            "parameters": {k: float(v[i]) for k, v in values.items()},
        }
        for i in range(len(dp.u))
    ]


def _study_text(study: Study) -> bytes:
    return json.dumps(study.to_json(), indent=2, default=str).encode()


def _finite(v):
    """JSON without NaN or inf (null instead): what every reader of JSON reads."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    return v
