"""The uncertain parameters a study may sample: one registry, one entry per parameter.

An entry is everything jaxquad knows about a parameter: its name, unit and meaning, where its
values are allowed (:class:`Bounds`), its nominal value (the value when it is not sampled, and the
base of a ``relative`` distribution), and ``apply(inputs, values)``, the pure function that puts a
batch of values onto the closed loop's pytrees. Study validation, the design, the sweep's inputs,
gain tuning, the worst-case search and the report's units all read this registry, so adding a
parameter is adding one entry.

``apply(inputs, values, nominal)`` takes :class:`LoopInputs` with a leading batch axis of n, values
of shape (n,) and the parameter's nominal value in the study, and returns new inputs. It uses only
array arithmetic and ``.at[].set``, so the same function serves the sweep, which passes float64
numpy values (rounded once, to the study's precision, where they land on a leaf) and the worst-case
search, which passes traced values and differentiates through it.

Three kinds of entries:

- plant: the true inertias, the actuator's lag, the input delay and the sensor bias (the airframe's
  effects, :class:`jaxquad.params.Airframe`; their nominal value is the study's airframe's);
- scenario: disturbance amplitude, frequency and phase, initial attitude, sensor noise; their
  nominal value is the study's ``[scenario]`` value;
- controller options, per controller family (``CONTROLLER.OPTION`` in a study): their nominal value
  is the controller's own (its fixed option, else its factory's default), read from the controller
  pytree the study builds. A controller's model inertia (``model = "sampled"``) follows the
  plant's: :func:`link_model`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxquad._arrays import array_module, concrete, device_array
from jaxquad._pytree import pytree_dataclass, replace
from jaxquad.controllers import MPC, PID
from jaxquad.controllers.design import default_wn
from jaxquad.controllers.pid import DEFAULT_ZETA, pole_placement
from jaxquad.controllers.user import float_leaves, with_leaves
from jaxquad.dynamics import AXES
from jaxquad.scenario import Scenario
from jaxquad.simulate import Plant, delay_samples
from jaxquad.study.errors import StudyError
from jaxquad.study.spec import ControllerSpec, ScenarioSpec


@pytree_dataclass
class LoopInputs:
    """What :func:`jaxquad.simulate.simulate` takes, for a batch of closed loops (leading axis n)."""

    controller: Any
    scenario: Scenario
    plant: Plant


@dataclasses.dataclass(frozen=True)
class Bounds:
    """Where a parameter's values are allowed: ``low < v`` (``low <= v`` unless ``strict_low``) and
    the same above. None: no bound."""

    low: float | None = None
    high: float | None = None
    strict_low: bool = False
    strict_high: bool = False

    def describe(self) -> str:
        parts = []
        if self.low is not None:
            parts.append(f"{'>' if self.strict_low else '>='} {self.low:g}")
        if self.high is not None:
            parts.append(f"{'<' if self.strict_high else '<='} {self.high:g}")
        return " and ".join(parts) or "any finite value"

    def contains(self, v: float) -> bool:
        if self.low is not None and (v < self.low or (self.strict_low and v == self.low)):
            return False
        return not (self.high is not None and (v > self.high or (self.strict_high and v == self.high)))

    @property
    def bounded(self) -> bool:
        return self.low is not None or self.high is not None

    def check(self, key: str, value, what: str = "") -> None:
        """Every entry of ``value`` (a number or a sequence) is allowed; StudyError naming ``key``."""
        for v in np.atleast_1d(np.asarray(value, float)):
            if not self.contains(float(v)):
                raise StudyError(
                    key, f"must be {self.describe()}{f' ({what})' if what else ''}, got {value!r}"
                )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Parameter:
    """One uncertain parameter.

    Attributes:
        name: the study's name for it (``inertia_x``; ``sigma_deg`` for an option, sampled as
            ``CONTROLLER.sigma_deg``).
        kind: ``plant``, ``scenario`` or ``controller``.
        unit: its unit as the report prints it ("" for a factor).
        doc: what it is, in a few words.
        bounds: where its values are allowed (also for a fixed controller option of this name).
        apply: ``apply(inputs, values, nominal) -> inputs``: values (n,) onto the batch (module
            docstring); ``nominal`` is this parameter's nominal value in the study, for options
            whose leaves are proportional to a power of the option (the PID's pole placement).
        nominal: ``nominal(scenario, spec, controller) -> float | None``: the value when not
            sampled, from the study's scenario, the controller's spec and the controller pytree it
            builds (None: there is none, so ``relative`` is refused).
        smooth: values enter the closed loop smoothly (the worst-case search may move them); sensor
            noise scales random draws and is searched no more than a grid is.
        conflicts: fixed options of the controller that this parameter cannot be sampled with.
        integer: its values must be whole numbers (a count, such as the input delay in samples);
            the study's parser refuses others, and ``apply`` rounds them.
    """

    name: str
    kind: str
    unit: str
    doc: str
    bounds: Bounds
    apply: Callable[[LoopInputs, Any, Any], LoopInputs]
    nominal: Callable[[ScenarioSpec, ControllerSpec | None, Any], float | None]
    smooth: bool = True
    conflicts: tuple[str, ...] = ()
    integer: bool = False


def _columns(leaf, columns: tuple[int, ...], values):
    """``leaf`` (n, k) with ``columns`` set to ``values`` (n,), rounded once to the leaf's dtype."""
    if concrete(leaf, values):  # on the host, compiling nothing (jaxquad._arrays)
        out = np.array(leaf)
        out[:, list(columns)] = np.asarray(values, out.dtype)[:, None]
        return device_array(out)
    v = jnp.asarray(values, leaf.dtype)
    return leaf.at[:, jnp.asarray(columns)].set(jnp.broadcast_to(v[:, None], (v.shape[0], len(columns))))


def _constant(value):
    return lambda scenario, spec, controller: value


def _plant_inertia(i: int) -> Parameter:
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        return replace(
            inputs, plant=replace(inputs.plant, inertia=_columns(inputs.plant.inertia, (i,), values))
        )

    axis = "xyz"[i]
    return Parameter(
        name=f"inertia_{axis}",
        kind="plant",
        unit="kg m^2",
        doc=f"true {AXES[i]} inertia J{axis}{axis} of the plant",
        bounds=Bounds(low=0.0, strict_low=True),
        apply=apply,
        nominal=lambda scenario, spec, controller: scenario.airframe.inertia[i],
    )


def _zeros(like, columns: int, values):
    """(n, columns) zeros in ``like``'s dtype, n its leading axis: the leaf of an effect the nominal
    loop leaves off (None), for ``apply`` to set; on the host where the values are (:func:`_columns`)."""
    shape = (like.shape[0], columns)
    return np.zeros(shape, like.dtype) if concrete(like, values) else jnp.zeros(shape, like.dtype)


def _actuator_lag() -> Parameter:
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        p = inputs.plant
        leaf = _zeros(p.inertia, 3, values) if p.actuator_lag is None else p.actuator_lag
        return replace(inputs, plant=replace(p, actuator_lag=_columns(leaf, (0, 1, 2), values), lagged=True))

    def nominal(scenario, spec, controller) -> float | None:
        lag = np.unique(np.asarray(scenario.airframe.actuator_lag, float))
        return float(lag[0]) if lag.size == 1 else None

    return Parameter(
        name="actuator_lag_s",
        kind="plant",
        unit="s",
        doc="first-order actuator time constant, all axes (0: no lag)",
        bounds=_NON_NEGATIVE,
        apply=apply,
        nominal=nominal,
    )


def _input_delay() -> Parameter:
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        p = inputs.plant
        # The loop clips a delay to the plant's static max_delay (jaxquad.simulate), so a batch built
        # with too small a queue would lose delays silently: refused where the values are known.
        if concrete(values):
            top = int(np.max(np.rint(np.asarray(values, float)), initial=0))
            if top > p.max_delay:
                raise ValueError(
                    f"input_delay_samples up to {top} on a plant with max_delay = {p.max_delay}: the "
                    "batch's Plant needs max_delay >= the largest delay the study can give"
                )
        return replace(inputs, plant=replace(p, input_delay=delay_samples(values)))

    return Parameter(
        name="input_delay_samples",
        kind="plant",
        unit="samples",
        doc="whole control samples between a command and its application",
        bounds=_NON_NEGATIVE,
        apply=apply,
        nominal=lambda s, spec, c: float(s.airframe.input_delay),
        smooth=False,
        integer=True,
    )


def _sensor_bias(i: int, name: str, unit: str, doc: str) -> Parameter:
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        s = inputs.scenario
        leaf = _zeros(s.x0, 6, values) if s.sensor_bias is None else s.sensor_bias
        return replace(inputs, scenario=replace(s, sensor_bias=_columns(leaf, (i,), values), biased=True))

    return Parameter(
        name=f"sensor_bias_{name}",
        kind="plant",
        unit=unit,
        doc=f"constant bias on the measured {doc}",
        bounds=_ANY,
        apply=apply,
        nominal=lambda s, spec, c: float(s.airframe.sensor_bias[i]),
    )


def _disturbance(field: str, name: str, unit: str, doc: str, bounds: Bounds, scale: float = 1.0) -> Parameter:
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        d = inputs.scenario.disturbance
        # scale * values, before rounding: 2 pi f is formed in the values' precision, as the design is.
        leaf = _columns(getattr(d, field), (0, 1, 2), values * scale)
        return replace(inputs, scenario=replace(inputs.scenario, disturbance=replace(d, **{field: leaf})))

    return Parameter(
        name=name,
        kind="scenario",
        unit=unit,
        doc=doc,
        bounds=bounds,
        apply=apply,
        nominal=lambda s, spec, c: getattr(s, name),
    )


def _state(
    field: str, columns: tuple[int, ...], name: str, unit: str, doc: str, bounds: Bounds, smooth: bool
):
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        leaf = _columns(getattr(inputs.scenario, field), columns, values)
        return replace(inputs, scenario=replace(inputs.scenario, **{field: leaf}))

    return Parameter(
        name=name,
        kind="scenario",
        unit=unit,
        doc=doc,
        bounds=bounds,
        apply=apply,
        nominal=lambda s, spec, c: getattr(s, field)[columns[0]],
        smooth=smooth,
    )


def _signal(
    which: str, field: str, name: str, unit: str, doc: str, bounds: Bounds, nominal: float
) -> Parameter:
    """A leaf of a user signal (:mod:`jaxquad.signals`), one value per sample."""

    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        sig = getattr(inputs.scenario, which)
        old = getattr(sig, field)
        leaf = device_array(array_module(values).asarray(values, old.dtype).reshape(old.shape))
        return replace(inputs, scenario=replace(inputs.scenario, **{which: replace(sig, **{field: leaf})}))

    return Parameter(
        name=name, kind="scenario", unit=unit, doc=doc, bounds=bounds, apply=apply, nominal=_constant(nominal)
    )


_ANY = Bounds()
_NON_NEGATIVE = Bounds(low=0.0)
_POSITIVE = Bounds(low=0.0, strict_low=True)

#: Plant and scenario parameters, by name.
PLANT_AND_SCENARIO: dict[str, Parameter] = {
    p.name: p
    for p in (
        *(_plant_inertia(i) for i in range(3)),
        _disturbance(
            "amplitude", "disturbance_amplitude", "N m", "sine disturbance amplitude, all axes", _ANY
        ),
        _disturbance(
            "omega",
            "disturbance_frequency_hz",
            "Hz",
            "sine disturbance frequency",
            _NON_NEGATIVE,
            2 * math.pi,
        ),
        _disturbance("phase", "disturbance_phase", "rad", "sine disturbance phase", _ANY),
        *(
            _state("x0", (2 * i,), f"x0_{a}", "rad", f"initial {a} angle", _ANY, True)
            for i, a in enumerate(AXES)
        ),
        _state(
            "noise_std",
            (0, 2, 4),
            "noise_angle_std",
            "rad",
            "sensor noise std on phi, theta, psi",
            _NON_NEGATIVE,
            False,
        ),
        _state(
            "noise_std",
            (1, 3, 5),
            "noise_rate_std",
            "rad/s",
            "sensor noise std on p, q, r",
            _NON_NEGATIVE,
            False,
        ),
        _signal("reference", "scale", "reference_scale", "", "factor on a user reference", _ANY, 1.0),
        _signal("reference", "shift", "reference_shift_s", "s", "delay of a user reference", _ANY, 0.0),
        _signal("disturbance", "scale", "disturbance_scale", "", "factor on a user disturbance", _ANY, 1.0),
        _signal("disturbance", "shift", "disturbance_shift_s", "s", "delay of a user disturbance", _ANY, 0.0),
        _actuator_lag(),
        _input_delay(),
        *(
            _sensor_bias(i, name, unit, doc)
            for i, name, unit, doc in (
                (0, "roll", "rad", "roll angle phi"),
                (2, "pitch", "rad", "pitch angle theta"),
                (4, "yaw", "rad", "yaw angle psi"),
                (1, "p", "rad/s", "roll rate p"),
                (3, "q", "rad/s", "pitch rate q"),
                (5, "r", "rad/s", "yaw rate r"),
            )
        ),
    )
}


# ---------------------------------------------------------------------------
# Controller options. Each applies to the controller pytree's leaves.

#: A PID's gain leaves, in the order :func:`jaxquad.controllers.pid.pole_placement` returns them.
GAINS = ("kp", "ki", "kd")


def _set_leaf(field: str, per_axis: bool = False):
    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        ctrl = inputs.controller
        leaf = getattr(ctrl, field)
        xp = array_module(leaf, values)
        v = xp.asarray(values, leaf.dtype)
        v = xp.broadcast_to(v[:, None], leaf.shape) if per_axis else v.reshape(leaf.shape)
        return replace(inputs, controller=replace(ctrl, **{field: device_array(v)}))

    return apply


def _scale_leaves(field: str):
    """A factor on a leaf (one per axis, the same on each): ``leaf * values``."""

    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        leaf = getattr(inputs.controller, field)
        xp = array_module(leaf, values)
        new = xp.asarray(leaf) * xp.asarray(values, leaf.dtype)[:, None]
        return replace(inputs, controller=replace(inputs.controller, **{field: device_array(new)}))

    return apply


def _replace_poles(option: str):
    """A PID's poles re-placed at ``values`` of ``wn`` or ``zeta`` instead of the ``nominal`` its
    gains were placed with: :func:`jaxquad.controllers.pid.pole_placement` is a product of powers of
    J, wn and zeta, so each gain changes by the factor it gives for the new value over the old,
    whatever J and the other option are (one formula, the controller's own)."""

    def apply(inputs: LoopInputs, values, nominal) -> LoopInputs:
        ctrl = inputs.controller
        placed = {"wn": 1.0, "zeta": 1.0}
        new = pole_placement(1.0, **{**placed, option: values})
        old = pole_placement(1.0, **{**placed, option: nominal})
        n = inputs.plant.inertia.shape[0]
        gains = {}
        for k, a, b in zip(GAINS, new, old, strict=True):
            leaf = getattr(ctrl, k)
            xp = array_module(leaf, values)
            factor = xp.broadcast_to(xp.asarray(a / b, leaf.dtype), (n,))  # (a gain free of the option: 1)
            gains[k] = device_array(xp.asarray(leaf) * factor[:, None])
        return replace(inputs, controller=replace(ctrl, **gains))

    return apply


def _leaf_value(field: str):
    """The value a controller pytree holds (one number, whatever the axis), for its nominal."""

    def nominal(scenario, spec, controller) -> float | None:
        if controller is None:
            return None
        v = np.unique(np.asarray(getattr(controller, field), float))
        return float(v[0]) if v.size == 1 else None

    return nominal


def _option(name, unit, doc, bounds, apply, nominal, conflicts=()) -> Parameter:
    return Parameter(
        name=name,
        kind="controller",
        unit=unit,
        doc=doc,
        bounds=bounds,
        apply=apply,
        nominal=nominal,
        conflicts=conflicts,
    )


def _spec_option(option: str, default: float):
    """The value a controller was built with: its study's fixed option, else the factory default."""
    return lambda scenario, spec, controller: float(spec.option_dict.get(option, default))


#: Controller options a study may sample, per controller family, by option name.
CONTROLLER_OPTIONS: dict[str, dict[str, Parameter]] = {
    "mpc": {
        p.name: p
        for p in (
            _option(
                "sigma_deg",
                "deg",
                "membership width",
                _POSITIVE,
                _set_leaf("sigma_deg"),
                _leaf_value("sigma_deg"),
            ),
            _option(
                "threshold",
                "rad",
                "adaptive-horizon error threshold",
                _NON_NEGATIVE,
                _set_leaf("threshold"),
                _leaf_value("threshold"),
            ),
            _option(
                "observer_lambda",
                "",
                "observer pole on all axes, |lambda| < 1",
                Bounds(-1.0, 1.0, True, True),
                _set_leaf("observer_lambda", per_axis=True),
                _leaf_value("observer_lambda"),
            ),
            _option(
                "w_scale",
                "",
                "factor on the input weights W",
                _POSITIVE,
                _scale_leaves("w"),
                _constant(1.0),
            ),
            _option(
                "q_scale",
                "",
                "factor on the output weights Q",
                _NON_NEGATIVE,
                _scale_leaves("q"),
                _constant(1.0),
            ),
        )
    },
    "pid": {
        p.name: p
        for p in (
            _option(
                "wn",
                "rad/s",
                "pole-placement natural frequency",
                _POSITIVE,
                _replace_poles("wn"),
                lambda scenario, spec, controller: float(spec.option_dict.get("wn", default_wn(scenario.dt))),
                conflicts=("kp", "ki", "kd"),
            ),
            _option(
                "zeta",
                "",
                "pole-placement damping",
                _POSITIVE,
                _replace_poles("zeta"),
                _spec_option("zeta", DEFAULT_ZETA),
                conflicts=("kd",),
            ),
            _option(
                "kp_scale",
                "",
                "factor on Kp",
                _NON_NEGATIVE,
                _scale_leaves("kp"),
                _constant(1.0),
            ),
            _option(
                "ki_scale",
                "",
                "factor on Ki",
                _NON_NEGATIVE,
                _scale_leaves("ki"),
                _constant(1.0),
            ),
            _option(
                "kd_scale",
                "",
                "factor on Kd",
                _NON_NEGATIVE,
                _scale_leaves("kd"),
                _constant(1.0),
            ),
        )
    },
}


# A user controller's options are its pytree's floating-point fields (jaxquad.controllers.user).


def user_field(name: str, leaves) -> tuple[str, bool]:
    """(field, scaled) of a user controller's option ``name`` given its float ``leaves``: a field of
    that name, else ``FIELD_scale``, a factor on the field."""
    if name in leaves or not name.endswith("_scale"):
        return name, False
    return name[: -len("_scale")], True


def user_option(name: str) -> Parameter:
    """The entry of a user controller's option ``name``: one of its float fields (every element set
    to the value) or ``FIELD_scale`` (a factor on the field)."""

    def apply(inputs: LoopInputs, values, nominal=None) -> LoopInputs:
        leaves = float_leaves(inputs.controller)
        field, scaled = user_field(name, leaves)
        leaf = leaves[field]
        xp = array_module(leaf, values)
        v = xp.asarray(values, leaf.dtype).reshape((-1,) + (1,) * (leaf.ndim - 1))
        new = device_array(xp.asarray(leaf) * v if scaled else xp.broadcast_to(v, leaf.shape))
        return replace(inputs, controller=with_leaves(inputs.controller, **{field: new}))

    def nominal(scenario, spec, controller) -> float | None:
        if controller is None:
            return 1.0 if name.endswith("_scale") else None
        leaves = float_leaves(controller)
        field, scaled = user_field(name, leaves)
        if scaled:
            return 1.0
        v = np.unique(np.asarray(leaves[field], float))
        return float(v[0]) if v.size == 1 else None

    return _option(
        name, "", "a user controller's field, or a factor on it (FIELD_scale)", _ANY, apply, nominal
    )


def family(controller_type: str) -> str:
    """The option family of a controller type: ``pid``, ``mpc`` (the MPC family), else ``user``."""
    if controller_type == "pid":
        return "pid"
    return "mpc" if controller_type in ("mpc", "afmpc", "do-afmpc") else "user"


def link_model(inputs: LoopInputs, nominal_inertia) -> LoopInputs:
    """A ``model = "sampled"`` controller: its model inertia is each sample's true plant inertia.

    MPC: the prediction model's inertia leaf. PID: its poles placed for that inertia instead of the
    nominal one (each gain changes by the factor the pole placement gives, as in :func:`_replace_poles`).
    """
    ctrl, inertia = inputs.controller, inputs.plant.inertia
    if isinstance(ctrl, MPC):
        xp = array_module(inertia)
        model = device_array(xp.asarray(inertia).astype(ctrl.model_inertia.dtype))
        return replace(inputs, controller=replace(ctrl, model_inertia=model))
    if isinstance(ctrl, PID):
        # In jax.numpy even for concrete values: XLA's float32 division is not numpy's (it can
        # differ in the last bit), and these ratios are formed in the leaves' precision.
        new = pole_placement(inertia, 1.0, 1.0)
        old = pole_placement(jnp.asarray(nominal_inertia, inertia.dtype), 1.0, 1.0)
        gains = {k: getattr(ctrl, k) * (a / b) for k, a, b in zip(GAINS, new, old, strict=True)}
        return replace(inputs, controller=replace(ctrl, **gains))
    raise TypeError(f"model = 'sampled' needs an MPC or PID controller, got {type(ctrl).__name__}")


def lookup(key: str, name: str, controllers: dict[str, ControllerSpec]) -> Parameter:
    """The registry entry of a study's ``[uncertain.NAME]``; StudyError naming ``key`` if none."""
    if "." in name:
        cname, option = name.split(".", 1)
        if cname not in controllers:
            raise StudyError(
                key, f"no controller named {cname!r}; the study has {', '.join(controllers) or 'none'}"
            )
        if controllers[cname].user:
            return user_option(option)
        options = CONTROLLER_OPTIONS[family(controllers[cname].type)]
        if option not in options:
            raise StudyError(
                key,
                f"{controllers[cname].type} option {option!r} cannot be sampled; allowed: "
                f"{', '.join(options)}",
            )
        return options[option]
    if name not in PLANT_AND_SCENARIO:
        raise StudyError(
            key,
            f"unknown parameter; allowed: {', '.join(PLANT_AND_SCENARIO)}, or CONTROLLER.OPTION with OPTION "
            f"in {', '.join(CONTROLLER_OPTIONS['mpc'])} (MPC family) or "
            f"{', '.join(CONTROLLER_OPTIONS['pid'])} (pid)",
        )
    return PLANT_AND_SCENARIO[name]


def target(name: str) -> str | None:
    """The controller a sampled name belongs to (``do-afmpc.sigma_deg`` -> ``do-afmpc``), else None."""
    return name.split(".", 1)[0] if "." in name else None


def controller_varies(study, controller: str) -> bool:
    """Whether :func:`apply_values` may give ``controller`` values of its own per sample: one of its
    options is sampled, or its model follows the plant (``model = "sampled"``; even at the nominal
    plant its gains are recomputed, equal up to rounding). Otherwise every sample runs the same
    controller, which a sweep's chunk uses (its certificate's feedback gains, once per block)."""
    if study.controller(controller).model == "sampled":
        return True
    return any(target(name) == controller for name in study.uncertain_dict)


def apply_values(inputs: LoopInputs, values: dict[str, Any], *, controller: str, study) -> LoopInputs:
    """``inputs`` (for ``controller`` of ``study``) with every parameter of ``values`` applied: those
    of the plant and scenario, and this controller's own options; then the model inertia linked to
    the plant's when the controller's ``model`` is ``sampled``. Pure and differentiable in the values."""
    controllers = {c.name: c for c in study.controllers}
    spec = controllers[controller]
    for name, v in values.items():
        owner = target(name)
        if owner is not None and owner != controller:
            continue
        entry = lookup(f"uncertain.{name}", name, controllers)
        # (The nominal that apply needs, the PID's wn and zeta, comes from the spec alone.)
        inputs = entry.apply(inputs, v, entry.nominal(study.scenario, spec, None))
    if spec.model == "sampled":
        inputs = link_model(inputs, study.scenario.airframe.inertia)
    return inputs


def unit_of(name: str, controllers: dict[str, ControllerSpec]) -> str:
    """The unit of a sampled name, for the report ("" when unknown)."""
    try:
        return lookup(name, name, controllers).unit
    except StudyError:
        return ""
