"""jaxquad: JAX-vectorised Monte Carlo robustness studies for quadrotor attitude control.

The core, one direction of data (one module per stage), pure JAX (arrays in, arrays out, jit- and
vmap-able), re-exported here:

    params -> dynamics -> fuzzy -> observer | prediction | qp -> controllers | scenario
           -> trajectory -> metrics -> simulate (lax.scan closed loop) -> certificate | objective

The host side imports it, never the reverse: ``jaxquad.study`` (study files, the parameter
registry, the design) -> ``jaxquad.analysis`` (statistics) -> ``jaxquad.sweep`` (running a study,
run folders) -> ``jaxquad.report`` -> ``jaxquad.search`` (tuning, worst case) -> ``jaxquad.cli``
(docs/layout.md). Its entry points are re-exported here too: ``load_study``, ``run_sweep``,
``resume_sweep``, ``load_run`` and ``Run``, and the errors (``jaxquad.errors``), so that
``from jaxquad import run_sweep, load_run, simulate`` is the way in (docs/notebook.md).
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import TYPE_CHECKING

#: Each public name and the module that defines it. They load on first use (PEP 562): importing
#: ``jaxquad`` alone, as ``jaxquad --help`` and every submodule's import do, costs no JAX.
_EXPORTS = {
    "CONTROLLER_NAMES": "jaxquad.choices",
    "make_controller": "jaxquad.controllers",
    "afmpc": "jaxquad.controllers.mpc",
    "do_afmpc": "jaxquad.controllers.mpc",
    "linear_mpc": "jaxquad.controllers.mpc",
    "pid": "jaxquad.controllers.pid",
    "Metrics": "jaxquad.metrics",
    "InputLimits": "jaxquad.params",
    "QuadParams": "jaxquad.params",
    "motor_limits": "jaxquad.params",
    "nominal_params": "jaxquad.params",
    "paper_limits": "jaxquad.params",
    "Airframe": "jaxquad.params",
    "PRESETS": "jaxquad.params",
    "QPSolution": "jaxquad.qp",
    "solve_qp": "jaxquad.qp",
    "Scenario": "jaxquad.scenario",
    "paper_scenario": "jaxquad.scenario",
    "Plant": "jaxquad.simulate",
    "SimResult": "jaxquad.simulate",
    "plant": "jaxquad.simulate",
    "simulate": "jaxquad.simulate",
    "Trajectory": "jaxquad.trajectory",
    "load_study": "jaxquad.study.parse",
    "run_sweep": "jaxquad.sweep.engine",
    "resume_sweep": "jaxquad.sweep.engine",
    "load_run": "jaxquad.sweep.run_folder",
    "Run": "jaxquad.sweep.run_folder",
    "run_failure": "jaxquad.search.failure",
    "resume_failure": "jaxquad.search.failure",
    "load_failure_run": "jaxquad.sweep.failure_folder",
    "JaxquadError": "jaxquad.errors",
    "StudyError": "jaxquad.errors",
    "OptionError": "jaxquad.errors",
    "RunFolderError": "jaxquad.errors",
    "ClusterError": "jaxquad.errors",
    "TuningError": "jaxquad.errors",
}

if TYPE_CHECKING:  # what type checkers and documentation tools read
    from jaxquad.choices import CONTROLLER_NAMES
    from jaxquad.controllers import make_controller
    from jaxquad.controllers.mpc import afmpc, do_afmpc, linear_mpc
    from jaxquad.controllers.pid import pid
    from jaxquad.errors import (
        ClusterError,
        JaxquadError,
        OptionError,
        RunFolderError,
        StudyError,
        TuningError,
    )
    from jaxquad.metrics import Metrics
    from jaxquad.params import (
        PRESETS,
        Airframe,
        InputLimits,
        QuadParams,
        motor_limits,
        nominal_params,
        paper_limits,
    )
    from jaxquad.qp import QPSolution, solve_qp
    from jaxquad.scenario import Scenario, paper_scenario
    from jaxquad.search.failure import resume_failure, run_failure
    from jaxquad.simulate import Plant, SimResult, plant, simulate
    from jaxquad.study.parse import load_study
    from jaxquad.sweep.engine import resume_sweep, run_sweep
    from jaxquad.sweep.failure_folder import load_failure_run
    from jaxquad.sweep.run_folder import Run, load_run
    from jaxquad.trajectory import Trajectory


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxquad' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # the next lookup is an ordinary one
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


class _Package(types.ModuleType):
    """The import system binds each submodule to an attribute of its package as it loads it; the
    function ``jaxquad.simulate`` must not become the module ``jaxquad.simulate`` that way."""

    def __setattr__(self, name: str, value) -> None:
        if name in _EXPORTS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


__version__ = "0.1.0"

__all__ = [
    "CONTROLLER_NAMES",
    "PRESETS",
    "Airframe",
    "ClusterError",
    "InputLimits",
    "JaxquadError",
    "Metrics",
    "OptionError",
    "Plant",
    "QPSolution",
    "QuadParams",
    "Run",
    "RunFolderError",
    "Scenario",
    "SimResult",
    "StudyError",
    "Trajectory",
    "TuningError",
    "__version__",
    "afmpc",
    "do_afmpc",
    "linear_mpc",
    "load_failure_run",
    "load_run",
    "load_study",
    "make_controller",
    "motor_limits",
    "nominal_params",
    "paper_limits",
    "paper_scenario",
    "pid",
    "plant",
    "resume_failure",
    "resume_sweep",
    "run_failure",
    "run_sweep",
    "simulate",
    "solve_qp",
]
