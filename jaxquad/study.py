"""Study files (TOML): what a sweep runs, validated eagerly.

A study names the controllers under test, the scenario every closed loop
runs, the uncertain parameters with their distributions and the sampler.
Every controller sees the same samples (common random numbers), so
comparisons between controllers are paired.

Validation happens here, before anything is traced or written: every
error is a :class:`StudyError` whose message starts with the offending key
(``uncertain.inertia_x.low: must be <= high (got 1.2 > 1.1)``). The format,
key by key, is documented in the README's "Sweeps" section.

Host side only: plain Python and numpy; no JAX arrays are created here
except by :func:`jaxquad.controllers.make_controller` when it checks a
controller's options.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import math
import tomllib
from pathlib import Path
from typing import Any

from jaxquad.controllers import CONTROLLER_NAMES, REGISTRY
from jaxquad.controllers import mpc as _mpc_module

PRECISIONS = ("float32", "float64")
SAMPLERS = ("random", "sobol", "lhs", "saltelli")
DISTRIBUTIONS = ("uniform", "normal", "truncnormal", "loguniform", "choice", "grid")
REFERENCES = ("tracking", "hover")
LIMITS = ("paper", "motor-x", "motor-plus")
MODELS = ("nominal", "sampled")
NOMINAL_INERTIA = (0.029, 0.029, 0.055)


class StudyError(ValueError):
    """A study file that cannot run; the message starts with the key at fault."""


# ---------------------------------------------------------------------------
# The uncertain parameters a study may sample.


@dataclasses.dataclass(frozen=True)
class ParamInfo:
    """nominal: the value when not sampled (and the base of a relative one);
    lower: smallest allowed value; strict: lower itself excluded; unit."""

    nominal: float | None
    lower: float | None
    strict: bool
    unit: str
    doc: str


def _plant_and_scenario_params() -> dict[str, ParamInfo]:
    p = {
        "inertia_x": ParamInfo(NOMINAL_INERTIA[0], 0.0, True, "kg m^2", "true roll inertia Jxx of the plant"),
        "inertia_y": ParamInfo(NOMINAL_INERTIA[1], 0.0, True, "kg m^2", "true pitch inertia Jyy"),
        "inertia_z": ParamInfo(NOMINAL_INERTIA[2], 0.0, True, "kg m^2", "true yaw inertia Jzz"),
        "disturbance_amplitude": ParamInfo(None, None, False, "N m", "sine disturbance amplitude, all axes"),
        "disturbance_frequency_hz": ParamInfo(None, 0.0, False, "Hz", "sine disturbance frequency"),
        "disturbance_phase": ParamInfo(None, None, False, "rad", "sine disturbance phase"),
        "noise_angle_std": ParamInfo(None, 0.0, False, "rad", "sensor noise std on phi, theta, psi"),
        "noise_rate_std": ParamInfo(None, 0.0, False, "rad/s", "sensor noise std on p, q, r"),
    }
    for axis in ("roll", "pitch", "yaw"):
        p[f"x0_{axis}"] = ParamInfo(None, None, False, "rad", f"initial {axis} angle")
    return p


PARAMETERS: dict[str, ParamInfo] = _plant_and_scenario_params()

#: Controller options a study may sample, per controller family: name -> ParamInfo.
#: ``w_scale`` / ``q_scale`` multiply the weight vectors; PID ``wn`` / ``zeta``
#: re-place the poles (``kp_scale`` ... scale the resulting gains).
MPC_SAMPLED_OPTIONS = {
    "sigma_deg": ParamInfo(None, 0.0, True, "deg", "membership width"),
    "threshold": ParamInfo(None, 0.0, False, "rad", "adaptive-horizon error threshold"),
    "observer_lambda": ParamInfo(None, -1.0, True, "", "observer pole on all axes, |lambda| < 1"),
    "w_scale": ParamInfo(1.0, 0.0, True, "", "factor on the input weights W"),
    "q_scale": ParamInfo(1.0, 0.0, False, "", "factor on the output weights Q"),
}
PID_SAMPLED_OPTIONS = {
    "wn": ParamInfo(None, 0.0, True, "rad/s", "pole-placement natural frequency"),
    "zeta": ParamInfo(None, 0.0, True, "", "pole-placement damping"),
    "kp_scale": ParamInfo(1.0, 0.0, False, "", "factor on Kp"),
    "ki_scale": ParamInfo(1.0, 0.0, False, "", "factor on Ki"),
    "kd_scale": ParamInfo(1.0, 0.0, False, "", "factor on Kd"),
}


def _family(ctype: str) -> str:
    return "pid" if ctype == "pid" else "mpc"


def sampled_options_for(ctype: str) -> dict[str, ParamInfo]:
    return PID_SAMPLED_OPTIONS if _family(ctype) == "pid" else MPC_SAMPLED_OPTIONS


def controller_options_for(ctype: str) -> tuple[str, ...]:
    """Fixed options a study may set on a controller of type ``ctype``."""
    skip = {"centers_deg", "limits", "dt", "dtype", "inertia", "options"}
    if _family(ctype) == "pid":
        names = set(inspect.signature(REGISTRY["pid"]).parameters) - skip
        return tuple(sorted(names | {"kp", "ki", "kd"}))
    names = set(inspect.signature(_mpc_module._mpc).parameters) - skip - {"observer"}
    if ctype == "mpc":
        names |= {"np_horizon"}
    return tuple(sorted(names))


# ---------------------------------------------------------------------------
# Spec dataclasses (plain Python values; JSON-serialisable through asdict).


@dataclasses.dataclass(frozen=True)
class Distribution:
    """One uncertain parameter: ``dist`` with its arguments; ``relative``
    values are factors on the parameter's nominal value."""

    dist: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[float, ...] | None = None
    relative: bool = False


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    method: str = "random"
    samples: int = 100
    seed: int = 0
    scramble: bool = True


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    reference: str = "tracking"
    steps: int = 150
    dt: float = 0.2
    limits: str = "paper"
    disturbance_amplitude: float = 0.0
    disturbance_frequency_hz: float = 0.0318
    disturbance_phase: float = 0.0
    x0: tuple[float, ...] = (0.0,) * 6
    noise_std: tuple[float, ...] = (0.0,) * 6
    substeps: int = 10
    attitude_bound: float = 1.5


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A named controller: ``type`` (a registered controller), ``model``
    (nominal or sampled model inertia) and fixed options."""

    name: str
    type: str
    model: str = "nominal"
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def option_dict(self) -> dict[str, Any]:
        return dict(self.options)


@dataclasses.dataclass(frozen=True)
class TimingSpec:
    enabled: bool = False
    repeats: int = 5


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    description: str
    precision: str
    sampler: SamplerSpec
    scenario: ScenarioSpec
    controllers: tuple[ControllerSpec, ...]
    uncertain: tuple[tuple[str, Distribution], ...]
    timing: TimingSpec
    paper: dict = dataclasses.field(default_factory=dict, compare=False)

    @property
    def controller_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.controllers)

    @property
    def uncertain_dict(self) -> dict[str, Distribution]:
        return dict(self.uncertain)

    def controller(self, name: str) -> ControllerSpec:
        return next(c for c in self.controllers if c.name == name)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """sha256 of the validated study (what changes results), not of its formatting."""
        d = self.to_json()
        d.pop("paper", None)
        d.pop("description", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def with_overrides(
        self, *, samples: int | None = None, seed: int | None = None, controllers: list[str] | None = None
    ) -> Study:
        """The study with the CLI's overrides applied, validated the same way."""
        sampler = self.sampler
        if samples is not None:
            _check_int("--samples", samples, 1)
            sampler = dataclasses.replace(sampler, samples=samples)
        if seed is not None:
            _check_int("--seed", seed, 0)
            sampler = dataclasses.replace(sampler, seed=seed)
        samples_key = "--samples" if samples is not None else "sampler.samples"
        ctrls = self.controllers
        if controllers:
            unknown = [c for c in controllers if c not in self.controller_names]
            if unknown:
                raise StudyError(
                    f"--controllers: unknown {', '.join(unknown)}; the study has "
                    f"{', '.join(self.controller_names)}"
                )
            ctrls = tuple(c for c in self.controllers if c.name in controllers)
            _check_controller_references(self.uncertain, ctrls, strict=True)
            unc = tuple(
                (k, v) for k, v in self.uncertain if "." not in k or k.split(".", 1)[0] in controllers
            )
            _check_saltelli(sampler, unc, samples_key=samples_key)
            return dataclasses.replace(self, sampler=sampler, controllers=ctrls, uncertain=unc)
        _check_saltelli(sampler, self.uncertain, samples_key=samples_key)
        return dataclasses.replace(self, sampler=sampler)


# ---------------------------------------------------------------------------
# Validation helpers: every message starts with the key.


def _type_name(v: Any) -> str:
    return type(v).__name__


def _check_keys(where: str, table: dict, allowed: tuple[str, ...] | set[str]) -> None:
    for k in table:
        if k not in allowed:
            raise StudyError(
                f"{where + '.' if where else ''}{k}: unknown key; allowed: {', '.join(sorted(allowed))}"
            )


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StudyError(f"{key}: must be a number, got {v!r} ({_type_name(v)})")
    if not math.isfinite(v):
        raise StudyError(f"{key}: must be finite, got {v!r}")
    return float(v)


def _check_int(key: str, v: Any, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise StudyError(f"{key}: must be an integer, got {v!r} ({_type_name(v)})")
    if minimum is not None and v < minimum:
        raise StudyError(f"{key}: must be >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise StudyError(f"{key}: must be <= {maximum}, got {v}")
    return v


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise StudyError(f"{key}: must be true or false, got {v!r} ({_type_name(v)})")
    return v


def _choice(key: str, v: Any, allowed: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in allowed:
        raise StudyError(f"{key}: must be one of {', '.join(allowed)}; got {v!r}")
    return v


def _vector(key: str, v: Any, n: int) -> tuple[float, ...]:
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (_number(key, v),) * n
    if not isinstance(v, list) or len(v) != n:
        raise StudyError(f"{key}: must be a number or a list of {n} numbers, got {v!r}")
    return tuple(_number(f"{key}[{i}]", x) for i, x in enumerate(v))


def _table(key: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise StudyError(f"{key}: must be a table, got {v!r} ({_type_name(v)})")
    return v


# ---------------------------------------------------------------------------
# Sections.


def _parse_sampler(t: dict) -> SamplerSpec:
    _check_keys("sampler", t, ("method", "samples", "seed", "scramble"))
    d = SamplerSpec()
    return SamplerSpec(
        method=_choice("sampler.method", t.get("method", d.method), SAMPLERS),
        samples=_check_int("sampler.samples", t.get("samples", d.samples), 1, 10_000_000),
        seed=_check_int("sampler.seed", t.get("seed", d.seed), 0, 2**32 - 1),
        scramble=_bool("sampler.scramble", t.get("scramble", d.scramble)),
    )


def saltelli_base_points(samples: int, d: int) -> int | None:
    """N of a Saltelli design of ``samples = N (d + 2)`` closed loops, or None if there is none.

    N must be a power of 2: ``scipy.stats.sobol_indices`` refuses any other N
    (the balance of the Sobol' points the A and B blocks come from).
    """
    n, rest = divmod(samples, d + 2)
    return n if rest == 0 and n >= 1 and n & (n - 1) == 0 else None


def _check_saltelli(sampler: SamplerSpec, uncertain, *, samples_key: str = "sampler.samples") -> None:
    """A ``saltelli`` sampler needs random parameters only and N (d + 2) samples, N a power of 2."""
    if sampler.method != "saltelli":
        return
    for k, dist in uncertain:
        if dist.dist == "grid":
            raise StudyError(
                f"uncertain.{k}.dist: grid parameters cannot be used with sampler.method = 'saltelli' "
                "(its A, B and AB blocks redraw every parameter); give a distribution or use another sampler"
            )
    d = len(uncertain)
    if d == 0:
        raise StudyError("sampler.method: 'saltelli' needs at least one [uncertain.PARAM]")
    if saltelli_base_points(sampler.samples, d) is None:
        lo = 2 ** max(0, (sampler.samples // (d + 2)).bit_length() - 1)
        valid = sorted({lo * (d + 2), 2 * lo * (d + 2)})
        raise StudyError(
            f"{samples_key}: with sampler.method = 'saltelli' and d = {d} parameters the sweep runs "
            f"N * (d + 2) = N * {d + 2} closed loops with N a power of 2 (e.g. "
            f"{' or '.join(map(str, valid))}); got {sampler.samples}"
        )


def _parse_scenario(t: dict) -> ScenarioSpec:
    allowed = (
        "reference",
        "steps",
        "dt",
        "limits",
        "disturbance",
        "x0",
        "noise_std",
        "substeps",
        "attitude_bound",
    )
    _check_keys("scenario", t, allowed)
    d = ScenarioSpec()
    dist = _table("scenario.disturbance", t.get("disturbance", {}))
    _check_keys("scenario.disturbance", dist, ("amplitude", "frequency_hz", "phase"))
    freq = _number("scenario.disturbance.frequency_hz", dist.get("frequency_hz", d.disturbance_frequency_hz))
    if freq < 0:
        raise StudyError(f"scenario.disturbance.frequency_hz: must be >= 0, got {freq}")
    dt = _number("scenario.dt", t.get("dt", d.dt))
    if dt <= 0:
        raise StudyError(f"scenario.dt: must be > 0 s, got {dt}")
    bound = _number("scenario.attitude_bound", t.get("attitude_bound", d.attitude_bound))
    if not 0 < bound <= math.pi / 2:
        raise StudyError(f"scenario.attitude_bound: must be in (0, pi/2] rad, got {bound}")
    noise = _vector("scenario.noise_std", t.get("noise_std", list(d.noise_std)), 6)
    if any(v < 0 for v in noise):
        raise StudyError(f"scenario.noise_std: must be >= 0, got {list(noise)}")
    return ScenarioSpec(
        reference=_choice("scenario.reference", t.get("reference", d.reference), REFERENCES),
        steps=_check_int("scenario.steps", t.get("steps", d.steps), 1, 100_000),
        dt=dt,
        limits=_choice("scenario.limits", t.get("limits", d.limits), LIMITS),
        disturbance_amplitude=_number(
            "scenario.disturbance.amplitude", dist.get("amplitude", d.disturbance_amplitude)
        ),
        disturbance_frequency_hz=freq,
        disturbance_phase=_number("scenario.disturbance.phase", dist.get("phase", d.disturbance_phase)),
        x0=_vector("scenario.x0", t.get("x0", list(d.x0)), 6),
        noise_std=noise,
        substeps=_check_int("scenario.substeps", t.get("substeps", d.substeps), 1, 1000),
        attitude_bound=bound,
    )


def _parse_controller(name: str, t: dict) -> ControllerSpec:
    key = f"controllers.{name}"
    if "type" not in t:
        raise StudyError(f"{key}.type: missing; must be one of {', '.join(CONTROLLER_NAMES)}")
    ctype = _choice(f"{key}.type", t["type"], CONTROLLER_NAMES)
    allowed = controller_options_for(ctype)
    _check_keys(key, t, ("type", "model", *allowed))
    model = _choice(f"{key}.model", t.get("model", "nominal"), MODELS)
    options = {}
    for k, v in t.items():
        if k in ("type", "model"):
            continue
        ok = k
        if k in ("adaptive", "qp_polish"):
            options[k] = _bool(f"{key}.{ok}", v)
        elif k in ("np_init", "np_min", "np_max", "alpha", "n_c", "qp_max_iter", "np_horizon"):
            options[k] = _check_int(f"{key}.{ok}", v, 0 if k == "alpha" else 1, 1000)
        elif k in ("q", "w", "observer_lambda", "kp", "ki", "kd"):
            options[k] = _vector(f"{key}.{ok}", v, 3)
        else:
            options[k] = _number(f"{key}.{ok}", v)
    np_min, np_max = options.get("np_min"), options.get("np_max")
    if np_min is not None and np_max is not None and np_min > np_max:
        raise StudyError(f"{key}.np_min: must be <= np_max (got {np_min} > {np_max})")
    spec = ControllerSpec(name=name, type=ctype, model=model, options=tuple(sorted(options.items())))
    try:  # the controller's own checks, on its nominal configuration
        build_controller(spec)
    except (ValueError, TypeError) as e:
        raise StudyError(f"{key}: {e}") from None
    return spec


def build_controller(spec: ControllerSpec, *, dtype=None, limits=None, dt: float = 0.2, **overrides):
    """The controller of ``spec`` with fixed options, then ``overrides`` (sampled values).

    Sampled options: ``inertia`` (the model inertia), MPC ``sigma_deg``,
    ``threshold``, ``observer_lambda`` (scalar, all axes), ``w_scale``,
    ``q_scale``; PID ``wn``, ``zeta``, ``kp_scale``, ``ki_scale``, ``kd_scale``.
    One function serves the batch and the single runs the tests compare with.
    """
    from jaxquad._pytree import replace
    from jaxquad.controllers import make_controller

    opts = spec.option_dict
    adaptive = opts.pop("adaptive", None)
    gains = {k: opts.pop(k) for k in ("kp", "ki", "kd") if k in opts}
    scales = {k: overrides.pop(k) for k in list(overrides) if k.endswith("_scale")}
    if "observer_lambda" in overrides:
        overrides["observer_lambda"] = (overrides["observer_lambda"],) * 3
    for k in ("q", "w"):
        if f"{k}_scale" in scales:
            base = opts.get(k, (1.0, 1.0, 1.0) if k == "q" else (0.075, 0.075, 0.045))
            opts[k] = tuple(float(b) * scales.pop(f"{k}_scale") for b in base)
    opts.update(overrides)
    if limits is not None:
        opts["limits"] = limits
    ctrl = make_controller(spec.type, dt=dt, dtype=dtype, **opts)
    if adaptive is not None:
        ctrl = replace(ctrl, adaptive=adaptive)
    if gains or scales:
        import jax.numpy as jnp

        changes = {}
        for k in ("kp", "ki", "kd"):
            v = jnp.asarray(gains[k], ctrl.kp.dtype) if k in gains else getattr(ctrl, k)
            if f"{k}_scale" in scales:
                v = v * jnp.asarray(scales[f"{k}_scale"], v.dtype)
            changes[k] = v
        ctrl = replace(ctrl, **changes)
        ctrl.validate()
    return ctrl


def _parse_distribution(key: str, t: dict, info: ParamInfo) -> Distribution:
    t = _table(key, t)
    if "dist" not in t:
        raise StudyError(f"{key}.dist: missing; must be one of {', '.join(DISTRIBUTIONS)}")
    dist = _choice(f"{key}.dist", t["dist"], DISTRIBUTIONS)
    needs = {
        "uniform": ("low", "high"),
        "loguniform": ("low", "high"),
        "normal": ("mean", "std"),
        "truncnormal": ("mean", "std", "low", "high"),
        "choice": ("values",),
        "grid": ("values",),
    }[dist]
    _check_keys(key, t, ("dist", "relative", *needs))
    for n in needs:
        if n not in t:
            raise StudyError(f"{key}.{n}: missing; dist = {dist!r} needs {', '.join(needs)}")
    relative = _bool(f"{key}.relative", t.get("relative", False))
    if relative and not info.nominal:
        raise StudyError(
            f"{key}.relative: this parameter has no non-zero nominal value; give absolute values"
        )
    args: dict[str, Any] = {}
    for n in needs:
        if n == "values":
            v = t[n]
            if not isinstance(v, list) or not v:
                raise StudyError(f"{key}.values: must be a non-empty list of numbers, got {v!r}")
            args[n] = tuple(_number(f"{key}.values[{i}]", x) for i, x in enumerate(v))
        else:
            args[n] = _number(f"{key}.{n}", t[n])
    if "low" in args and args["low"] > args["high"]:
        raise StudyError(f"{key}.low: must be <= high (got {args['low']} > {args['high']})")
    if "std" in args and args["std"] <= 0:
        raise StudyError(f"{key}.std: must be > 0, got {args['std']}")
    if dist == "loguniform" and args["low"] <= 0:
        raise StudyError(f"{key}.low: loguniform needs low > 0, got {args['low']}")
    if dist == "truncnormal" and args["low"] == args["high"]:
        raise StudyError(f"{key}.low: truncnormal needs low < high (got {args['low']} = {args['high']})")
    # The support must stay where the parameter is allowed.
    if info.lower is not None:
        lower = 0.0 if relative else info.lower
        strict = True if relative else info.strict
        if dist == "normal":
            raise StudyError(
                f"{key}.dist: a normal distribution is unbounded below but this parameter "
                f"must be {'>' if strict else '>='} {lower}; use truncnormal"
            )
        lowest = min(args["values"]) if "values" in args else args["low"]
        if lowest < lower or (strict and lowest == lower):
            what = "values" if "values" in args else "low"
            raise StudyError(
                f"{key}.{what}: must be {'>' if strict else '>='} {lower} "
                f"({info.doc}{', relative factor' if relative else ''}), got {lowest}"
            )
    if key.endswith("observer_lambda"):
        highest = max(args["values"]) if "values" in args else args.get("high", math.inf)
        if dist == "normal" or highest >= 1:
            raise StudyError(f"{key}: observer_lambda must stay < 1, got up to {highest}")
    return Distribution(dist=dist, relative=relative, **args)


def _param_info(key: str, name: str, controllers: dict[str, ControllerSpec]) -> ParamInfo:
    if "." in name:
        cname, opt = name.split(".", 1)
        if cname not in controllers:
            raise StudyError(
                f"{key}: no controller named {cname!r}; the study has {', '.join(controllers) or 'none'}"
            )
        allowed = sampled_options_for(controllers[cname].type)
        if opt not in allowed:
            raise StudyError(
                f"{key}: {controllers[cname].type} option {opt!r} cannot be sampled; "
                f"allowed: {', '.join(allowed)}"
            )
        return allowed[opt]
    if name not in PARAMETERS:
        raise StudyError(
            f"{key}: unknown parameter; allowed: {', '.join(PARAMETERS)}, or "
            f"CONTROLLER.OPTION with OPTION in {', '.join(MPC_SAMPLED_OPTIONS)} (MPC family) "
            f"or {', '.join(PID_SAMPLED_OPTIONS)} (pid)"
        )
    return PARAMETERS[name]


def _check_controller_references(uncertain, controllers, *, strict: bool) -> None:
    names = {c.name for c in controllers}
    for k, _ in uncertain:
        if "." in k and strict and k.split(".", 1)[0] not in names:
            raise StudyError(f"uncertain.{k}: no controller named {k.split('.', 1)[0]!r}")


def nominal_of(name: str, scenario: ScenarioSpec) -> float:
    """The nominal value of a plant or scenario parameter under ``scenario``."""
    fixed = {
        "disturbance_amplitude": scenario.disturbance_amplitude,
        "disturbance_frequency_hz": scenario.disturbance_frequency_hz,
        "disturbance_phase": scenario.disturbance_phase,
        "noise_angle_std": scenario.noise_std[0],
        "noise_rate_std": scenario.noise_std[1],
        "x0_roll": scenario.x0[0],
        "x0_pitch": scenario.x0[2],
        "x0_yaw": scenario.x0[4],
    }
    if name in fixed:
        return fixed[name]
    return PARAMETERS[name].nominal


def parse_study(data: dict, *, name: str = "study") -> Study:
    """Validate a study given as a parsed TOML table."""
    top = (
        "name",
        "description",
        "precision",
        "sampler",
        "scenario",
        "controllers",
        "uncertain",
        "timing",
        "paper",
    )
    _check_keys("", data, top)
    sname = data.get("name", name)
    if not isinstance(sname, str) or not sname or any(c in sname for c in "/\\ "):
        raise StudyError(f"name: must be a non-empty string without spaces or slashes, got {sname!r}")
    desc = data.get("description", "")
    if not isinstance(desc, str):
        raise StudyError(f"description: must be a string, got {desc!r}")
    precision = _choice("precision", data.get("precision", "float32"), PRECISIONS)
    sampler = _parse_sampler(_table("sampler", data.get("sampler", {})))
    scenario = _parse_scenario(_table("scenario", data.get("scenario", {})))
    ctrl_table = _table("controllers", data.get("controllers", {}))
    if not ctrl_table:
        raise StudyError(
            'controllers: at least one controller is needed, e.g. [controllers.do-afmpc] type = "do-afmpc"'
        )
    controllers = {}
    for cname, t in ctrl_table.items():
        if any(c in cname for c in "./\\ "):
            raise StudyError(f"controllers.{cname}: a controller name cannot contain '.', '/' or spaces")
        controllers[cname] = _parse_controller(cname, _table(f"controllers.{cname}", t))
    unc_table = _table("uncertain", data.get("uncertain", {}))
    uncertain = []
    for pname, t in unc_table.items():
        key = f"uncertain.{pname}"
        info = _param_info(key, pname, controllers)
        if "." not in pname and info.nominal is None:
            info = dataclasses.replace(info, nominal=nominal_of(pname, scenario))
        uncertain.append((pname, _parse_distribution(key, t, info)))
    _check_saltelli(sampler, uncertain)
    timing_t = _table("timing", data.get("timing", {}))
    _check_keys("timing", timing_t, ("enabled", "repeats"))
    timing = TimingSpec(
        enabled=_bool("timing.enabled", timing_t.get("enabled", False)),
        repeats=_check_int("timing.repeats", timing_t.get("repeats", 5), 1, 1000),
    )
    paper = _table("paper", data.get("paper", {}))
    from jaxquad.claims import parse_paper  # imports StudyError from here

    parse_paper(paper, controllers=tuple(controllers), timing=timing.enabled)
    return Study(
        name=sname,
        description=desc,
        precision=precision,
        sampler=sampler,
        scenario=scenario,
        controllers=tuple(controllers.values()),
        uncertain=tuple(sorted(uncertain)),
        timing=timing,
        paper=paper,
    )


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; raises :class:`StudyError` naming the key."""
    path = Path(path)
    if not path.is_file():
        raise StudyError(f"STUDY: file {str(path)!r} does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"STUDY: {path.name} is not valid TOML: {e}") from None
    return parse_study(data, name=path.stem)
