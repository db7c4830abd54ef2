"""The nominal value of a sampled parameter in a study: what it is when not sampled, and the base of
a ``relative`` distribution. The registry entry says where it comes from (Table 1, the study's
scenario, or the controller the study builds); this resolves it for one study.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxquad.study.controllers import build_controller
from jaxquad.study.parameters import lookup
from jaxquad.study.spec import ControllerSpec, ScenarioSpec


def nominal_value(name: str, scenario: ScenarioSpec, controllers: dict[str, ControllerSpec]) -> float | None:
    """A sampled name's nominal value in a study with this scenario and these controllers (None: it
    has none)."""
    entry = lookup(f"uncertain.{name}", name, controllers)
    spec = controllers[name.split(".", 1)[0]] if "." in name else None
    if spec is None:
        return entry.nominal(scenario, None, None)
    # Read off the controller built in float64: the number the study or the factory gives (0.01, not
    # its float32 rounding), whatever the process's precision.
    with jax.enable_x64(True):
        return entry.nominal(
            scenario,
            spec,
            build_controller(spec, dt=scenario.dt, dtype=np.float64, airframe=scenario.airframe),
        )
