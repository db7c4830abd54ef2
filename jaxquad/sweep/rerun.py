"""One sample of a finished run folder, run again as one closed loop: ``jaxquad simulate --run DIR
--sample N``.

The sample's parameters are the run's own, drawn again from its verified study and settings (what
:func:`jaxquad.sweep.load_run` checks the results against), its sensor-noise key the sweep's
(``fold_in(PRNGKey(seed), N)``), in the study's precision, so a listed sample (a failure, a worst
case, a design point's neighbour) can be looked at, printed or plotted. The loop is the single
program ``jaxquad simulate`` compiles, not the sweep's batched one: its metrics are the results' to
the last bits of the precision (a batch and a single loop order a few sums differently).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.study.controllers import add_named_controller
from jaxquad.study.design import draw_design
from jaxquad.study.errors import OptionError
from jaxquad.study.failure import study_limit_state
from jaxquad.study.plant import describe_scenario
from jaxquad.study.standard_normal import standard_normal_map
from jaxquad.sweep.failure_folder import load_failure_run, u_columns
from jaxquad.sweep.inputs import design_rows, loop_inputs, nominal_inputs, standard_normal_inputs
from jaxquad.sweep.run_folder import load_run
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.single import SingleRun, metrics_summary, single_loop
from jaxquad.sweep.storage import is_failure_run


def rerun_sample(run_dir: str | Path, sample: int, controller: str | None = None) -> SingleRun:
    """Sample ``sample`` of ``controller`` (default: the run's first) in the run folder ``run_dir``: a
    sweep's, or a failure run's (:func:`rerun_failure_sample`).

    Raises:
        RunFolderError: ``run_dir`` is not a finished, intact run folder (naming ``run``).
        OptionError: ``sample`` or ``controller`` is not one of the run's.
    """
    if is_failure_run(run_dir):
        return rerun_failure_sample(run_dir, sample, controller)
    run = load_run(run_dir, key="run")
    study = run.study
    if study is None:
        raise OptionError("run", f"the study of {str(run.path)!r} cannot be read again: {run.note}")
    names = study.controller_names
    controller = names[0] if controller is None else controller
    if controller not in names:
        raise OptionError(
            "controller", f"must be one of the run's controllers {', '.join(names)}; got {controller!r}"
        )
    n = study.sampler.samples
    if isinstance(sample, bool) or not isinstance(sample, int | np.integer) or not 0 <= sample < n:
        raise OptionError("sample", f"must be a sample of the run, 0..{n - 1}; got {sample!r}")
    rows = design_rows(draw_design(study), np.array([sample]))
    with precision(study.precision):
        inputs = loop_inputs(study, controller, rows, np.array([sample]))
        one = jax.tree_util.tree_map(lambda v: v[0], inputs)
        result = single_loop(one.controller, one.scenario, one.plant)
    values = {k: float(v[0]) for k, v in rows.items()}
    head = {"run": str(run.path), "sample": int(sample), "controller": controller, "parameters": values}
    given = ", ".join(f"{k} = {v:.6g}" for k, v in values.items()) or "the nominal loop"
    return _single_run(study, result, one, head, f"{controller}, sample {sample} of {run.path}: {given}")


def rerun_failure_sample(run_dir: str | Path, sample: int, controller: str | None = None) -> SingleRun:
    """Closed loop ``sample`` (a row of evaluations.parquet: a design point's, a failing one's) of the
    failure run in ``run_dir``, at its exact point of the standard normal space mapped as the run mapped
    it; its summary has the ``g`` the run recorded beside the metrics (the failure event's margin is the
    run's program's, batched, so a rerun's metrics agree to the last bits of the precision)."""
    folder = load_failure_run(run_dir, key="run")
    if folder.study is None:
        raise OptionError("run", f"the study of {str(folder.path)!r} cannot be read again")
    settings = folder.manifest["settings"]
    if controller is not None and controller != folder.record["controller"]:
        raise OptionError(
            "controller", f"the failure run is of {folder.record['controller']!r} alone; got {controller!r}"
        )
    study, _ = add_named_controller(folder.study, settings["controller"])
    name = folder.record["controller"]
    ev = folder.evaluations
    if isinstance(sample, bool) or not isinstance(sample, int | np.integer) or not 0 <= sample < len(ev):
        raise OptionError("sample", f"must be a closed loop of the run, 0..{len(ev) - 1}; got {sample!r}")
    row = ev.iloc[int(sample)]
    smap = standard_normal_map(study)
    cell = smap.cells[int(row["cell"])]
    u = row[u_columns(smap.d)].to_numpy(np.float64)[None, :]
    with precision(study.precision):
        base = nominal_inputs(study, name, np.arange(1))
        point = jnp.asarray(u, base.plant.inertia.dtype)
        inputs = standard_normal_inputs(base, study, name, smap, cell, point)
        one = jax.tree_util.tree_map(lambda v: v[0], inputs)
        result = single_loop(one.controller, one.scenario, one.plant)
        batch = jax.tree_util.tree_map(lambda v: jnp.asarray(v)[None], result.metrics)
        rerun_g = float(study_limit_state(study, batch)[0])
    physical = {k: float(v[0]) for k, v in smap.to_physical(u, cell=cell).items()}
    g = float(row["g"])
    head = {
        "run": str(folder.path),
        "sample": int(sample),
        "controller": name,
        "parameters": physical,
        "u": u[0].tolist(),
        "limit_state": rerun_g if np.isfinite(rerun_g) else None,
        "limit_state_recorded": g if np.isfinite(g) else None,
        "failed": bool(row["failed"]),
    }
    given = ", ".join(f"{k} = {v:.6g}" for k, v in physical.items())
    verdict = "failed" if row["failed"] else "did not fail"
    title = f"{name}, closed loop {sample} of the failure run {folder.path} ({verdict}, g = {g:.6g}): {given}"
    return _single_run(study, result, one, head, title)


def _single_run(study, result, one, head: dict, title: str) -> SingleRun:
    """The rerun loop ``result`` of ``one`` (its inputs) as ``jaxquad simulate`` shows it: ``head``, then
    the loop's length and precision and its metrics; ``title``, then its length and plant."""
    summary = {
        **head,
        "steps": study.scenario.steps,
        "dt": study.scenario.dt,
        "precision": study.precision,
        **metrics_summary(result.metrics),
    }
    title = (
        f"{title}; {study.scenario.steps} samples of {study.scenario.dt:g} s\n"
        f"plant: {describe_scenario(study.scenario)}"
    )
    return SingleRun(trajectory=result.trajectory, limits=one.controller.limits, summary=summary, title=title)
