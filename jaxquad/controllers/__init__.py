"""Controllers with one interface (see :mod:`jaxquad.controllers.base`).

``REGISTRY`` maps the CLI names to constructors; a new controller is one file, one line here
and its name in :data:`jaxquad.choices.CONTROLLER_NAMES` (which the command line reads without
importing JAX), and every controller test is parametrised over it.
"""

from __future__ import annotations

from collections.abc import Callable

from jaxquad.choices import CONTROLLER_NAMES
from jaxquad.controllers.base import Controller, ControlOutput
from jaxquad.controllers.mpc import MPC, MPCState, afmpc, do_afmpc, linear_mpc
from jaxquad.controllers.pid import PID, PIDState, pid

REGISTRY: dict[str, Callable[..., Controller]] = {
    "pid": pid,
    "mpc": linear_mpc,
    "afmpc": afmpc,
    "do-afmpc": do_afmpc,
}


def make_controller(name: str, **options) -> Controller:
    """Build a registered controller with the paper's defaults, overridden by ``options``."""
    if name not in REGISTRY:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLER_NAMES)}; got {name!r}")
    controller = REGISTRY[name](**options)
    controller.validate()
    return controller


__all__ = [
    "CONTROLLER_NAMES",
    "REGISTRY",
    "ControlOutput",
    "Controller",
    "MPC",
    "MPCState",
    "PID",
    "PIDState",
    "afmpc",
    "do_afmpc",
    "linear_mpc",
    "make_controller",
    "pid",
]
