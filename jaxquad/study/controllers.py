"""A study's controllers: the fixed options each type accepts, and the controller a spec builds.

The option tables say each option's kind and allowed values, so a study file's mistakes are named
by key before anything is built (``controllers.np6.qp_tol: must be > 0, got -1.0``); the names are
the factories' keywords (tests/test_study.py checks that they stay in step). Options that a study
may also sample (``sigma_deg``, ``wn``, ...) take their bounds from the parameter registry.
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._arrays import device_array
from jaxquad._pytree import replace
from jaxquad.controllers import CONTROLLER_NAMES
from jaxquad.controllers.base import PREVIOUS_INPUTS
from jaxquad.controllers.design import MODEL_INERTIA, design
from jaxquad.controllers.mpc import CONSTRAINTS, HORIZON_UPDATES, INPUT_WEIGHTS
from jaxquad.controllers.user import check_controller, float_leaves, wrap
from jaxquad.params import PRESETS, Airframe, default_dtype
from jaxquad.study.errors import (
    OptionError,
    StudyError,
    boolean,
    choice,
    integer,
    number,
    options,
    table,
    text,
    vector,
)
from jaxquad.study.parameters import CONTROLLER_OPTIONS, Bounds, family, user_field
from jaxquad.study.spec import ControllerSpec, Study
from jaxquad.study.user import entry_points, resolve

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
#: A deliberately wrong model: the inertia the controller is designed for, instead of the airframe's.
_MODEL_INERTIA = Option("vector3", Bounds(low=0.0, strict_low=True))
_MPC_OPTIONS = {
    MODEL_INERTIA: _MODEL_INERTIA,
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
        MODEL_INERTIA: _MODEL_INERTIA,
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


def build_controller(
    spec: ControllerSpec,
    *,
    dtype=None,
    limits=None,
    dt: float = 0.2,
    check: bool = True,
    airframe: Airframe | None = None,
):
    """The controller of ``spec`` with its fixed options (unbatched), designed for ``airframe`` (the
    paper preset by default; :func:`jaxquad.controllers.design.design`) with the ``limits`` in force
    (default: the airframe's own); sampled options are applied to a batch of it by the parameter
    registry (:func:`jaxquad.study.parameters.apply_values`). A user controller is checked
    (:func:`jaxquad.controllers.user.check_controller`) unless ``check`` is False (a validated
    study's, built again for each chunk).

    Raises:
        ValueError: the controller's own checks failed (e.g. ``np_min > np_max``).
    """
    airframe = airframe if airframe is not None else PRESETS["paper"]
    if spec.user:
        return build_user_controller(spec, dtype=dtype, limits=limits, dt=dt, check=check, airframe=airframe)
    opts = spec.option_dict
    after = {k: opts.pop(k) for k in _AFTER_BUILD if k in opts}
    ctrl = design(spec.type, airframe, dt=dt, limits=limits, dtype=dtype, **opts)
    if "adaptive" in after:
        ctrl = replace(ctrl, adaptive=device_array(after.pop("adaptive"), bool))
    if after:  # fixed PID gains replace the pole-placement ones
        ctrl = replace(ctrl, **{k: device_array(v, ctrl.kp.dtype) for k, v in after.items()})
    ctrl.validate()
    return ctrl


#: Keywords every user factory receives from jaxquad (the study's own options come on top), and
#: the one a factory receives if it names it: the study's :class:`jaxquad.params.Airframe`.
USER_KEYWORDS = ("dt", "dtype", "limits")
AIRFRAME_KEYWORD = "airframe"


def build_user_controller(
    spec: ControllerSpec,
    *,
    dtype=None,
    limits=None,
    dt: float = 0.2,
    check: bool = True,
    airframe: Airframe | None = None,
):
    """A user controller: ``factory(dt=, dtype=, limits=, **options)`` imported from where the study
    found it (and ``airframe=`` too if the factory has that keyword), its ``leaves`` set, wrapped so
    that the loop saturates its input (:class:`jaxquad.controllers.user.UserController`). ValueError
    saying what failed."""
    dtype = dtype or default_dtype()
    airframe = airframe if airframe is not None else PRESETS["paper"]
    found = resolve(spec.factory, path=spec.path)
    if spec.sha256 and found.sha256 != spec.sha256:
        raise ValueError(f"{spec.factory}: its source file changed since the study was validated")
    kwargs = {
        "dt": dt,
        "dtype": dtype,
        "limits": limits if limits is not None else airframe.input_limits("paper", dtype),
    }
    if _takes(found.obj, AIRFRAME_KEYWORD):
        kwargs[AIRFRAME_KEYWORD] = airframe
    try:
        ctrl = found.obj(**kwargs, **spec.option_dict)
    except Exception as e:  # noqa: BLE001 - the factory's own error, shown as it is
        raise ValueError(f"the factory {spec.factory} failed: {type(e).__name__}: {e}") from None
    except SystemExit as e:  # would end jaxquad in silence, with the factory's exit code
        raise ValueError(
            f"the factory {spec.factory} called sys.exit({e.code!r}); a factory returns a controller, "
            "or raises an exception saying what is wrong"
        ) from None
    if check:
        check_controller(ctrl, dtype)
    if spec.leaves:
        fields = float_leaves(ctrl)
        unknown = [k for k, _ in spec.leaves if k not in fields]
        if unknown:
            raise ValueError(
                f"leaves: no float field {', '.join(unknown)}; the controller has "
                f"{', '.join(fields) or 'none'}"
            )
        ctrl = replace(
            ctrl, **{k: jnp.asarray(v, fields[k].dtype).reshape(fields[k].shape) for k, v in spec.leaves}
        )
        if check:
            check_controller(ctrl, dtype)
    return wrap(ctrl)


def _takes(factory, keyword: str) -> bool:
    """Whether ``factory`` has a parameter named ``keyword`` (not merely ``**kwargs``)."""
    try:
        return keyword in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # a builtin or C callable without a signature
        return False


def _frozen(v):
    """A TOML value with its arrays as tuples, as a study's own options hold them."""
    if isinstance(v, list):
        return tuple(_frozen(x) for x in v)
    if isinstance(v, dict):
        return {k: _frozen(x) for k, x in v.items()}
    return v


def _parse_user(
    name: str, t: dict, ctype: str, base, key: str | None = None, dt: float = 0.2, airframe=None
) -> ControllerSpec:
    """``[controllers.NAME]`` of ``type = "python"`` (``factory``, ``options``) or of an installed
    entry point (its options as keys), checked by building it (:func:`check_controller`); errors
    name ``key`` (default the table's)."""
    table_key = f"controllers.{name}"
    key = key or table_key
    if ctype == "python":
        allowed = ("type", "factory", "options", "leaves")
        for k in t:
            if k not in allowed:
                raise StudyError(
                    f"{key}.{k}",
                    f"unknown key; allowed: {', '.join(allowed)} (the factory's keywords go in options)",
                )
        if "factory" not in t:
            raise StudyError(f"{key}.factory", "missing; 'module:function', e.g. 'my_controller:make'")
        factory = text(f"{key}.factory", t["factory"])
        opts = table(f"{key}.options", t.get("options", {}))
    else:
        factory = entry_points()[ctype]
        opts = {k: v for k, v in t.items() if k not in ("type", "leaves")}
    clash = [k for k in opts if k in (*USER_KEYWORDS, AIRFRAME_KEYWORD)]
    if clash:
        raise StudyError(
            f"{key}.options.{clash[0]}" if ctype == "python" else f"{key}.{clash[0]}",
            f"is given by jaxquad ({', '.join((*USER_KEYWORDS, AIRFRAME_KEYWORD))}: the scenario's dt and "
            "limits, the study's precision and [plant])",
        )
    leaves = table(f"{key}.leaves", t.get("leaves", {}))
    try:
        found = resolve(factory, base)
    except ValueError as e:
        where = key if key != table_key else f"{key}.factory" if ctype == "python" else f"{key}.type"
        raise StudyError(where, str(e)) from None
    spec = ControllerSpec(
        name=name,
        type=ctype,
        options=tuple(sorted((k, _frozen(v)) for k, v in opts.items())),
        factory=factory,
        path=found.path,
        sha256=found.sha256,
        leaves=tuple(sorted((k, _frozen(v)) for k, v in leaves.items())),
    )
    for dtype in (np.float32, np.float64):  # both precisions trace: a study may run either
        try:
            with jax.enable_x64(dtype == np.float64):
                build_controller(spec, dtype=dtype, dt=dt, airframe=airframe)
        except ValueError as e:
            raise StudyError(key, str(e)) from None
    return spec


def controller_types() -> tuple[str, ...]:
    """What a controller's ``type`` may be: a built-in, ``python``, or an installed entry point."""
    return (*CONTROLLER_NAMES, "python", *sorted(set(entry_points()) - set(CONTROLLER_NAMES)))


def named_controller(key: str, given: str, base=None) -> ControllerSpec:
    """The user controller a command names (``module:function``, found in ``base``, the current
    folder, then ``sys.path``; or an installed entry point), with its factory's defaults, named after
    its module (or entry). StudyError naming ``key`` if it is neither or fails its checks."""
    if given in entry_points() and given not in CONTROLLER_NAMES:
        return _parse_user(given, {"type": given}, given, base, key=key)
    if ":" not in given:
        named = [t for t in controller_types() if t != "python"]
        raise StudyError(key, f"must be one of {', '.join(named)} or 'module:function'; got {given!r}")
    name = given.split(":", 1)[0].rsplit(".", 1)[-1]
    return _parse_user(name, {"type": "python", "factory": given}, "python", base, key=key)


def parse_controller(name: str, t: dict, base=None, dt: float = 0.2, airframe=None) -> ControllerSpec:
    """Validate ``[controllers.NAME]``; the controller's own checks run on its nominal build (a user
    controller's module is looked for in ``base``, the study file's folder, first)."""
    key = f"controllers.{name}"
    types = controller_types()
    if "type" not in t:
        raise StudyError(f"{key}.type", f"missing; must be one of {', '.join(types)}")
    ctype = t["type"]
    if ctype not in types:
        raise StudyError(f"{key}.type", f"must be one of {', '.join(types)}; got {ctype!r}")
    if ctype not in CONTROLLER_NAMES:
        return _parse_user(name, t, ctype, base, dt=dt, airframe=airframe)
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
    if model == "sampled" and MODEL_INERTIA in options:
        raise StudyError(
            f"{key}.{MODEL_INERTIA}",
            "gives the controller a fixed model; it cannot be combined with model = 'sampled' (the model is "
            "each sample's true plant)",
        )
    fixed_gains = [g for g in ("kp", "ki", "kd") if g in options]
    if model == "sampled" and fixed_gains:
        raise StudyError(
            f"{key}.model",
            f"'sampled' places a PID's poles for each sample's inertia; it cannot be combined with fixed "
            f"{', '.join(fixed_gains)}",
        )
    spec = ControllerSpec(name=name, type=ctype, model=model, options=tuple(sorted(options.items())))
    try:
        build_controller(spec, dt=dt, airframe=airframe)
    except (ValueError, TypeError) as e:
        raise StudyError(key, str(e)) from None
    return spec


def check_sampled_option(key: str, spec: ControllerSpec, option: str) -> None:
    """A sampled option that its controller's fixed options would override is refused; a user
    controller's must be one of its float fields (or ``FIELD_scale``)."""
    if spec.user:
        with jax.enable_x64(True):
            leaves = float_leaves(build_controller(spec, dtype=np.float64))
        leaves.pop("dt", None)  # the scenario's sample time, not a parameter of the controller
        field, _ = user_field(option, leaves)
        if field not in leaves:
            raise StudyError(
                key,
                f"controllers.{spec.name} has no float field {field!r}; it may sample "
                f"{', '.join(f'{f}, {f}_scale' for f in leaves) or 'none'}",
            )
        return
    entry = CONTROLLER_OPTIONS[family(spec.type)][option]
    clash = [k for k in entry.conflicts if k in spec.option_dict]
    if clash:
        raise StudyError(
            key,
            f"{option} places the poles, but controllers.{spec.name} fixes {', '.join(clash)}; sample "
            f"{', '.join(f'{k}_scale' for k in clash)} instead",
        )


def add_named_controller(study: Study, controller: str | None) -> tuple[Study, ControllerSpec | None]:
    """The study with the user controller a command names (``module:function`` or an installed
    entry point, :func:`jaxquad.study.controllers.named_controller`) added, and its spec; the study
    as it is when ``controller`` is None or one of its own."""
    if controller is None or controller in study.controller_names:
        return study, None
    if ":" not in controller and controller not in entry_points():
        return study, None  # pick_controller names the study's controllers
    with options():
        spec = named_controller("controller", controller, Path.cwd())
    if spec.name in study.controller_names:
        raise OptionError("controller", f"the study already has a controller named {spec.name!r}")
    return dataclasses.replace(study, controllers=(*study.controllers, spec)), spec
