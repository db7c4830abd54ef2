"""jaxquad: JAX-vectorised Monte Carlo robustness studies for quadrotor attitude control.

The core, one direction of data (one module per stage), pure JAX (arrays in, arrays out, jit- and
vmap-able), re-exported here:

    params -> dynamics -> fuzzy -> observer | prediction | qp -> controllers | scenario
           -> trajectory -> metrics -> simulate (lax.scan closed loop) -> certificate | objective

The host side imports it, never the reverse: ``jaxquad.study`` (study files, the parameter
registry, the design) -> ``jaxquad.analysis`` (statistics) -> ``jaxquad.sweep`` (running a study,
run folders) -> ``jaxquad.report`` -> ``jaxquad.search`` (tuning, worst case) -> ``jaxquad.cli``
(docs/layout.md).
"""

from jaxquad.controllers import CONTROLLER_NAMES, make_controller
from jaxquad.controllers.mpc import afmpc, do_afmpc, linear_mpc
from jaxquad.controllers.pid import pid
from jaxquad.metrics import Metrics
from jaxquad.params import InputLimits, QuadParams, motor_limits, nominal_params, paper_limits
from jaxquad.qp import QPSolution, solve_qp
from jaxquad.scenario import Scenario, paper_scenario
from jaxquad.simulate import Plant, SimResult, plant, simulate
from jaxquad.trajectory import Trajectory

__version__ = "0.1.0"

__all__ = [
    "CONTROLLER_NAMES",
    "InputLimits",
    "Metrics",
    "Plant",
    "QPSolution",
    "QuadParams",
    "Scenario",
    "SimResult",
    "Trajectory",
    "__version__",
    "afmpc",
    "do_afmpc",
    "linear_mpc",
    "make_controller",
    "motor_limits",
    "nominal_params",
    "paper_limits",
    "paper_scenario",
    "pid",
    "plant",
    "simulate",
    "solve_qp",
]
