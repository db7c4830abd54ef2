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
import numpy as np

from jaxquad.study.design import draw_design
from jaxquad.study.errors import OptionError
from jaxquad.study.plant import describe_scenario
from jaxquad.sweep.inputs import design_rows, loop_inputs
from jaxquad.sweep.run_folder import load_run
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.single import SingleRun, metrics_summary, single_loop


def rerun_sample(run_dir: str | Path, sample: int, controller: str | None = None) -> SingleRun:
    """Sample ``sample`` of ``controller`` (default: the run's first) in the run folder ``run_dir``.

    Raises:
        RunFolderError: ``run_dir`` is not a finished, intact run folder (naming ``run``).
        OptionError: ``sample`` or ``controller`` is not one of the run's.
    """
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
    summary = {
        "run": str(run.path),
        "sample": int(sample),
        "controller": controller,
        "parameters": values,
        "steps": study.scenario.steps,
        "dt": study.scenario.dt,
        "precision": study.precision,
        **metrics_summary(result.metrics),
    }
    given = ", ".join(f"{k} = {v:.6g}" for k, v in values.items()) or "the nominal loop"
    title = (
        f"{controller}, sample {sample} of {run.path}: {given}; {study.scenario.steps} samples of "
        f"{study.scenario.dt:g} s\nplant: {describe_scenario(study.scenario)}"
    )
    return SingleRun(trajectory=result.trajectory, limits=one.controller.limits, summary=summary, title=title)
