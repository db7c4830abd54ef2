"""A study's ``[plant]``: the airframe every loop flies, a preset or its own numbers, checked key by key.

``preset`` (default ``paper``, Table 1 exactly) gives every field; the table's other keys override
them. Any physical field given makes the airframe ``custom`` (its numbers, not the preset's, are
what the report names); the actuator and sensor keys (``actuator_lag``, ``input_delay``,
``sensor_bias``) describe effects on top of the airframe and keep its name. docs/airframe.md
documents each key.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from jaxquad.choices import FRAMES, PLANT_PRESETS
from jaxquad.params import PRESETS, Airframe
from jaxquad.study.errors import StudyError, check_keys, choice, integer, number, table, vector

#: The largest input delay a study may give or sample, in control samples: the loop carries a
#: buffer of this many commands (a static size).
MAX_INPUT_DELAY = 100
#: The fields that describe the airframe itself (giving one makes it ``custom``).
PHYSICAL = (
    "inertia",
    "mass",
    "arm_length",
    "k_thrust",
    "k_drag",
    "omega_min",
    "omega_max",
    "frame",
    "u_max",
    "du_max",
)
EFFECTS = ("actuator_lag", "input_delay", "sensor_bias")
KEYS = ("preset", *PHYSICAL, *EFFECTS)


def _positive(key: str, v) -> float:
    x = number(key, v)
    if x <= 0:
        raise StudyError(key, f"must be > 0, got {v!r}")
    return x


def _positive_vector(key: str, v, n: int = 3) -> tuple[float, ...]:
    values = vector(key, v, n)
    if any(x <= 0 for x in values):
        raise StudyError(key, f"must be > 0 on every axis, got {list(values)}")
    return values


def parse_plant(t: dict, key: str = "plant") -> Airframe:
    """The airframe of a ``[plant]`` table (module docstring); StudyError naming the key at fault."""
    t = table(key, t)
    check_keys(key, t, KEYS)
    preset = choice(f"{key}.preset", t.get("preset", "paper"), PLANT_PRESETS)
    base = PRESETS[preset]
    given: dict = {}
    if "inertia" in t:
        given["inertia"] = _positive_vector(f"{key}.inertia", t["inertia"])
    for name in ("mass", "arm_length", "k_thrust", "k_drag", "omega_max"):
        if name in t:
            given[name] = _positive(f"{key}.{name}", t[name])
    if "omega_min" in t:
        given["omega_min"] = number(f"{key}.omega_min", t["omega_min"])
        if given["omega_min"] < 0:
            raise StudyError(f"{key}.omega_min", f"must be >= 0 rad/s, got {t['omega_min']!r}")
    if "frame" in t:
        given["frame"] = choice(f"{key}.frame", t["frame"], FRAMES)
    if "u_max" in t:
        given["u_max"] = _positive_vector(f"{key}.u_max", t["u_max"])
    if "du_max" in t:
        given["du_max"] = _positive_vector(f"{key}.du_max", t["du_max"])
    elif "u_max" in t:
        # A rate limit of twice the amplitude never binds: a study that gives its own torque limits and
        # no rate limit has none (the rotors' dynamics are the actuator lag's to model).
        given["du_max"] = tuple(2 * u for u in given["u_max"])
    if "actuator_lag" in t:
        lag = vector(f"{key}.actuator_lag", t["actuator_lag"], 3)
        if any(x < 0 for x in lag):
            raise StudyError(
                f"{key}.actuator_lag", f"must be >= 0 s on every axis (0: no lag), got {list(lag)}"
            )
        given["actuator_lag"] = lag
    if "input_delay" in t:
        given["input_delay"] = integer(f"{key}.input_delay", t["input_delay"], 0, MAX_INPUT_DELAY)
    if "sensor_bias" in t:
        given["sensor_bias"] = vector(f"{key}.sensor_bias", t["sensor_bias"], 6)
    custom = any(k in given for k in PHYSICAL)
    airframe = dataclasses.replace(
        base, **given, preset="custom" if custom else preset, source=base.source if not custom else ""
    )
    _check_consistent(key, airframe, t)
    return airframe


def _check_consistent(key: str, a: Airframe, t: dict) -> None:
    """What no real airframe can be: a rotor range that is empty, principal inertias that break the
    triangle inequality (J_i <= J_j + J_k for a rigid body), rotors that cannot give the stated limits."""
    if not a.omega_min < a.omega_max:
        where = "omega_min" if "omega_min" in t else "omega_max"
        raise StudyError(
            f"{key}.{where}",
            f"must satisfy omega_min < omega_max, got {a.omega_min:g} >= {a.omega_max:g} rad/s",
        )
    j = a.inertia
    for i, axis in enumerate("xyz"):
        others = j[(i + 1) % 3] + j[(i + 2) % 3]
        if j[i] > others * (1 + 1e-9):
            raise StudyError(
                f"{key}.inertia",
                f"J{axis}{axis} = {j[i]:g} exceeds the sum of the other two ({others:g} kg m^2), which no "
                "rigid body can (principal inertias obey the triangle inequality)",
            )
    for name in ("mass", "arm_length", "k_thrust", "k_drag", "omega_max"):
        if not math.isfinite(getattr(a, name)):
            raise StudyError(f"{key}.{name}", f"must be finite, got {getattr(a, name)!r}")


def describe(a: Airframe, limits) -> str:
    """One line naming the airframe and the limits in force (the report's provenance, simulate's
    header): ``paper preset (J = 0.029, 0.029, 0.055 kg m^2); |u| <= 1.182, 1.182, 0.131 N m; ...``."""
    name = f"{a.preset} preset" if a.preset != "custom" else "custom airframe"
    j = ", ".join(f"{v:.4g}" for v in a.inertia)
    u = ", ".join(f"{v:.4g}" for v in np.asarray(limits.u_max, float))
    du = ", ".join(f"{v:.4g}" for v in np.asarray(limits.du_max, float))
    parts = [f"{name} (J = {j} kg m^2)", f"|u| <= {u} N m", f"|du| <= {du} N m per sample"]
    if any(a.actuator_lag):
        parts.append("actuator lag " + ", ".join(f"{v:g}" for v in a.actuator_lag) + " s")
    if a.input_delay:
        parts.append(f"input delay {a.input_delay} samples")
    if any(a.sensor_bias):
        parts.append("sensor bias " + ", ".join(f"{v:g}" for v in a.sensor_bias))
    return "; ".join(parts)


def describe_scenario(scenario) -> str:
    """:func:`describe` of a study's airframe with the limits its ``[scenario] limits`` reading puts
    in force (formed in float64: the numbers, not their float32 rounding)."""
    a = scenario.airframe
    with jax.enable_x64(True):
        limits = a.input_limits(scenario.limits, np.float64)  # the paper preset's through make_limits
    return describe(a, limits) + ("" if scenario.limits == "paper" else f" ({scenario.limits} limits)")
