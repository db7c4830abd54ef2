"""A study's controllers: the fixed options each type accepts, and the controller a spec builds.

The option tables say each option's kind and allowed values, so a study file's mistakes are named
by key before anything is built (``controllers.np6.qp_tol: must be > 0, got -1.0``); the names are
the factories' keywords (tests/test_study.py checks that they stay in step). Options that a study
may also sample (``sigma_deg``, ``wn``, ...) take their bounds from the parameter registry.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from jaxquad._pytree import replace
from jaxquad.controllers import CONTROLLER_NAMES, make_controller
from jaxquad.controllers.base import PREVIOUS_INPUTS
from jaxquad.controllers.mpc import CONSTRAINTS, HORIZON_UPDATES, INPUT_WEIGHTS
from jaxquad.study.errors import StudyError, boolean, choice, integer, number, vector
from jaxquad.study.parameters import CONTROLLER_OPTIONS, Bounds, family
from jaxquad.study.spec import ControllerSpec

#: Horizons, iteration counts: a static size, so bounded to what compiles in reasonable time.
MAX_STATIC = 1000


@dataclasses.dataclass(frozen=True)
class Option:
    """A fixed controller option: ``kind`` one of ``bool``, ``int``, ``float``, ``vector3``, ``choice``
    (one of ``values``: a reading of the paper, the first the default)."""

    kind: str
    bounds: Bounds = Bounds()
    values: tuple[str, ...] = ()


def _sampled(fam: str, name: str, kind: str = "float") -> Option:
    return Option(kind, CONTROLLER_OPTIONS[fam][name].bounds)


_INT = Option("int", Bounds(1, MAX_STATIC))
_PREVIOUS_INPUT = Option("choice", values=PREVIOUS_INPUTS)
_MPC_OPTIONS = {
    "q": Option("vector3", Bounds(low=0.0)),
    "w": Option("vector3", Bounds(low=0.0, strict_low=True)),
    "sigma_deg": _sampled("mpc", "sigma_deg"),
    "observer_lambda": _sampled("mpc", "observer_lambda", "vector3"),
    "threshold": _sampled("mpc", "threshold"),
    "np_init": _INT,
    "np_min": _INT,
    "np_max": _INT,
    "alpha": Option("int", Bounds(0, MAX_STATIC)),
    "n_c": _INT,
    "adaptive": Option("bool"),
    "qp_max_iter": Option("int", Bounds(1, 100_000)),
    "qp_tol": Option("float", Bounds(low=0.0, strict_low=True)),
    "qp_polish": Option("bool"),
    "horizon_update": Option("choice", values=HORIZON_UPDATES),
    "input_weight": Option("choice", values=INPUT_WEIGHTS),
    "constraints": Option("choice", values=CONSTRAINTS),
    "previous_input": _PREVIOUS_INPUT,
}
#: Fixed options per controller type.
OPTIONS: dict[str, dict[str, Option]] = {
    "pid": {
        "wn": _sampled("pid", "wn"),
        "zeta": _sampled("pid", "zeta"),
        "kp": Option("vector3", Bounds(low=0.0)),
        "ki": Option("vector3", Bounds(low=0.0)),
        "kd": Option("vector3", Bounds(low=0.0)),
        "previous_input": _PREVIOUS_INPUT,
    },
    "mpc": {**_MPC_OPTIONS, "np_horizon": _INT},
    "afmpc": _MPC_OPTIONS,
    "do-afmpc": _MPC_OPTIONS,
}
#: Options that are not keywords of the factory: set on the built controller.
_AFTER_BUILD = ("adaptive", "kp", "ki", "kd")


def parse_option(key: str, option: Option, v: Any):
    """A fixed option's value from a study file, checked against its kind and bounds."""
    if option.kind == "bool":
        return boolean(key, v)
    if option.kind == "choice":
        return choice(key, v, option.values)
    if option.kind == "int":
        return integer(key, v, option.bounds.low, option.bounds.high)
    value = vector(key, v, 3) if option.kind == "vector3" else number(key, v)
    option.bounds.check(key, value)
    return value


def build_controller(spec: ControllerSpec, *, dtype=None, limits=None, dt: float = 0.2):
    """The controller of ``spec`` with its fixed options (unbatched); sampled options are applied to
    a batch of it by the parameter registry (:func:`jaxquad.study.parameters.apply_values`).

    Raises:
        ValueError: the controller's own checks failed (e.g. ``np_min > np_max``).
    """
    opts = spec.option_dict
    after = {k: opts.pop(k) for k in _AFTER_BUILD if k in opts}
    if limits is not None:
        opts["limits"] = limits
    ctrl = make_controller(spec.type, dt=dt, dtype=dtype, **opts)
    if "adaptive" in after:
        ctrl = replace(ctrl, adaptive=after.pop("adaptive"))
    if after:  # fixed PID gains replace the pole-placement ones
        ctrl = replace(ctrl, **{k: jnp.asarray(v, ctrl.kp.dtype) for k, v in after.items()})
    ctrl.validate()
    return ctrl


def parse_controller(name: str, t: dict) -> ControllerSpec:
    """Validate ``[controllers.NAME]``; the controller's own checks run on its nominal build."""
    key = f"controllers.{name}"
    if "type" not in t:
        raise StudyError(f"{key}.type", f"missing; must be one of {', '.join(CONTROLLER_NAMES)}")
    ctype = t["type"]
    if ctype not in CONTROLLER_NAMES:
        raise StudyError(f"{key}.type", f"must be one of {', '.join(CONTROLLER_NAMES)}; got {ctype!r}")
    allowed = OPTIONS[ctype]
    options = {}
    for k, v in t.items():
        if k in ("type", "model"):
            continue
        if k not in allowed:
            raise StudyError(
                f"{key}.{k}", f"unknown key; allowed: {', '.join(sorted(('type', 'model', *allowed)))}"
            )
        options[k] = parse_option(f"{key}.{k}", allowed[k], v)
    model = t.get("model", "nominal")
    if model not in ("nominal", "sampled"):
        raise StudyError(f"{key}.model", f"must be one of nominal, sampled; got {model!r}")
    np_min, np_max = options.get("np_min"), options.get("np_max")
    if np_min is not None and np_max is not None and np_min > np_max:
        raise StudyError(f"{key}.np_min", f"must be <= np_max (got {np_min} > {np_max})")
    fixed_gains = [g for g in ("kp", "ki", "kd") if g in options]
    if model == "sampled" and fixed_gains:
        raise StudyError(
            f"{key}.model",
            f"'sampled' places a PID's poles for each sample's inertia; it cannot be combined with fixed "
            f"{', '.join(fixed_gains)}",
        )
    spec = ControllerSpec(name=name, type=ctype, model=model, options=tuple(sorted(options.items())))
    try:
        build_controller(spec)
    except (ValueError, TypeError) as e:
        raise StudyError(key, str(e)) from None
    return spec


def check_sampled_option(key: str, spec: ControllerSpec, option: str) -> None:
    """A sampled option that its controller's fixed options would override is refused."""
    entry = CONTROLLER_OPTIONS[family(spec.type)][option]
    clash = [k for k in entry.conflicts if k in spec.option_dict]
    if clash:
        raise StudyError(
            key,
            f"{option} places the poles, but controllers.{spec.name} fixes {', '.join(clash)}; sample "
            f"{', '.join(f'{k}_scale' for k in clash)} instead",
        )
