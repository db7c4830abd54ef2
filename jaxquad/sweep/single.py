"""One closed loop from named options: what ``jaxquad simulate`` runs.

Host side (it converts results to Python values); the loop itself is the pure
:func:`jaxquad.simulate.simulate`, jitted, in the precision asked for (a context, restored after).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxquad.analysis.summary import NO_SETTLING
from jaxquad.choices import PLANT_PRESETS
from jaxquad.controllers import CONTROLLER_NAMES
from jaxquad.controllers.design import design
from jaxquad.params import PRESETS, Airframe, InputLimits, scale_inertia
from jaxquad.scenario import PAPER_DISTURBANCE_AMPLITUDE, PAPER_DT, paper_scenario
from jaxquad.simulate import plant as true_plant
from jaxquad.simulate import simulate
from jaxquad.study.controllers import build_controller, named_controller
from jaxquad.study.errors import OptionError, StudyError, options
from jaxquad.study.parse import read_study_text
from jaxquad.study.plant import describe, parse_plant
from jaxquad.sweep.runtime import COMPILER_OPTIONS
from jaxquad.sweep.runtime import precision as precision_of
from jaxquad.trajectory import Trajectory

#: The one closed loop jaxquad compiles (``jaxquad simulate``, a study's ``[timing]``): ``simulate``
#: with the chunk program's options, XLA's loop emitters, which compile it in a third less time.
single_loop = jax.jit(simulate, compiler_options=COMPILER_OPTIONS)
#: The readings only the MPC family has (PID has previous_input too).
MPC_READINGS = ("horizon_update", "input_weight", "constraints")


def _py(v: Any) -> Any:
    """Array -> JSON-ready Python value, NaN -> None."""
    a = np.asarray(v)
    if a.dtype == bool:
        return a.tolist()
    if np.issubdtype(a.dtype, np.integer):
        return a.tolist()
    out = a.astype(float).tolist()
    if isinstance(out, list):
        return [None if not math.isfinite(x) else x for x in out]
    return None if not math.isfinite(out) else out


#: The per-axis rows of :meth:`SingleRun.table`: (summary key, name, unit).
PER_AXIS_ROWS = (
    ("rmse_rad", "RMSE", "rad"),
    ("rmse_steady_rad", "RMSE, steady state (k > 25)", "rad"),
    ("max_abs_error_rad", "max |error|", "rad"),
    ("time_at_limit_fraction", "time at an input limit", "fraction"),
    ("saturation_time_s", "time at the amplitude limit", "s"),
    ("chatter_nmps", "chatter (total variation of u)", "N m/s"),
    ("overshoot_fraction", "overshoot of a step", "fraction"),
    ("rise_time_s", "rise time of a step (10-90%)", "s"),
)


@dataclasses.dataclass(frozen=True)
class SingleRun:
    trajectory: Trajectory
    limits: InputLimits
    summary: dict
    title: str

    def table(self) -> str:
        """The metrics with their units, four significant digits (``--json`` has every digit)."""
        s = self.summary
        num = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
        lines = [self.title, f"{'metric':<34}{'unit':<12}{'roll':>10}{'pitch':>10}{'yaw':>10}"]
        for key, name, unit in PER_AXIS_ROWS:
            lines.append(f"{name:<34}{unit:<12}" + "".join(f"{num(v):>10}" for v in s[key]))
        settled = "not settled" if s["settling_time_s"] is None else num(s["settling_time_s"])
        if not s["reference_settles"]:
            settled = NO_SETTLING
        rows = (
            ("settling time (||e|| < 0.05 rad)", "s", settled),
            ("control effort", "N^2 m^2 s", num(s["control_effort"])),
            ("QP max primal residual", "N m", num(s["qp_max_primal_residual"])),
            ("QP not converged", "fraction", num(s["qp_nonconverged_fraction"])),
            ("mean horizon Np", "samples", num(s["mean_horizon"])),
            ("diverged", "", "yes" if s["diverged"] else "no"),
        )
        lines += [f"{name:<34}{unit:<12}{value:>10}" for name, unit, value in rows]
        return "\n".join(lines)


def metrics_summary(metrics) -> dict:
    """A loop's metrics as JSON-ready values (NaN as None), with the RMSE in deg too."""
    out = {f.name: _py(getattr(metrics, f.name)) for f in dataclasses.fields(metrics)}
    out["rmse_deg"] = [None if v is None else math.degrees(v) for v in out["rmse_rad"]]
    return out


def read_plant(given: str, key: str = "plant") -> Airframe:
    """The airframe a command names: a preset (:data:`jaxquad.choices.PLANT_PRESETS`), or a TOML file
    with a ``[plant]`` table (a study file's, or one of its own); OptionError naming ``key``."""
    if given in PLANT_PRESETS:
        return PRESETS[given]
    if not given.endswith(".toml"):
        raise OptionError(
            key,
            f"must be one of {', '.join(PLANT_PRESETS)} or a TOML file with a [plant] table; got {given!r}",
        )
    import tomllib

    text = read_study_text(given, key)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise OptionError(key, f"{given!r} is not valid TOML: {e}") from None
    if "plant" not in data:
        raise OptionError(
            key, f"{given!r} has no [plant] table; give a preset ({', '.join(PLANT_PRESETS)}) or one"
        )
    try:
        return parse_plant(data["plant"])
    except StudyError as e:
        raise OptionError(key, f"{given!r}: {e.key}: {e.message}") from None


def default_disturbance(airframe: Airframe) -> float:
    """Section 6.2's 0.1 N m on the paper preset; on another airframe, the same fraction of its roll
    limit (the paper's disturbance is 8.5% of the roll limit, 76% of the yaw limit)."""
    ratio = airframe.torque_limits("paper")[0][0] / PRESETS["paper"].torque_limits("paper")[0][0]
    return PAPER_DISTURBANCE_AMPLITUDE * float(ratio)


def run_single(
    *,
    controller: str = "do-afmpc",
    scenario: str = "tracking",
    inertia_scale: float = 1.0,
    disturbance: float | None = None,
    steps: int = 150,
    dt: float = PAPER_DT,
    limits: str = "paper",
    plant: str = "paper",
    precision: str = "float64",
    readings: dict[str, str] | None = None,
    disturbance_step: str = "continuous",
) -> SingleRun:
    """Simulate one closed loop; the plant's inertias are scaled, the controller's model is nominal.

    Args:
        controller: a built-in controller, an installed entry point of ``jaxquad.controllers``, or
            a user factory ``module:function`` (imported from the current folder first, then from
            ``sys.path``; its keywords' defaults).
        dt: the sample time, s (the built-in controllers are designed for it, docs/airframe.md).
        limits: the reading of the input limits (``paper``: the airframe's own).
        plant: the airframe, a preset or a TOML file with a ``[plant]`` table (:func:`read_plant`);
            the built-in controllers are designed for its nominal description.
        readings: the controller's readings of the paper that differ from the defaults (keyword ->
            value: ``horizon_update``, ``input_weight``, ``constraints`` for the MPC family,
            ``previous_input`` for every controller; docs/paper-notes.md).
        disturbance_step: the plant's reading of the disturbance within a sample.

    Raises:
        OptionError: a reading the controller does not have.
    """
    readings = dict(readings or {})
    mpc_only = sorted(set(readings) & set(MPC_READINGS))
    if controller == "pid" and mpc_only:
        raise OptionError(mpc_only[0], "is a reading of the MPC family (mpc, afmpc, do-afmpc), not of pid")
    user = None
    if controller not in CONTROLLER_NAMES:
        with options():
            user = named_controller("controller", controller, Path.cwd())
        if readings:
            raise OptionError(
                sorted(readings)[0], "is a reading of the built-in controllers, not of a user's"
            )
    if not (math.isfinite(dt) and dt > 0):
        raise OptionError("dt", f"must be a finite number of seconds > 0, got {dt}")
    airframe = read_plant(plant)
    if disturbance is None and scenario == "hover-disturbance":
        disturbance = default_disturbance(airframe)
    dtype = np.float64 if precision == "float64" else np.float32
    with precision_of(precision):
        lim = airframe.input_limits(limits, dtype)
        if user is not None:
            ctrl = build_controller(user, dtype=dtype, limits=lim, dt=dt, airframe=airframe)
        else:
            ctrl = design(controller, airframe, dt=dt, limits=lim, dtype=dtype, **readings)
            ctrl.validate()
        scen = paper_scenario(scenario, disturbance_amplitude=disturbance, steps=steps, dt=dt, dtype=dtype)
        if any(airframe.sensor_bias):
            bias = np.asarray(airframe.sensor_bias, dtype)
            scen = dataclasses.replace(scen, sensor_bias=bias, biased=True)
        true = scale_inertia(airframe.quad_params(dtype), inertia_scale)
        loop_plant = true_plant(
            true.inertia,
            disturbance_step=disturbance_step,
            actuator_lag=airframe.actuator_lag,
            input_delay=airframe.input_delay,
            dtype=dtype,
        )
        result = single_loop(ctrl, scen, loop_plant)
    metrics = metrics_summary(result.metrics)
    amp = float(np.max(np.asarray(scen.disturbance.amplitude)))
    summary = {
        "controller": controller,
        "scenario": scenario,
        "inertia_scale": inertia_scale,
        "disturbance_amplitude": amp,
        "steps": steps,
        "dt": float(scen.dt),
        "plant": airframe.preset,
        "airframe": dataclasses.asdict(airframe),
        "limits": limits,
        "u_max": _py(lim.u_max),
        "du_max": _py(lim.du_max),
        "precision": precision,
        "readings": {**readings, "disturbance_step": disturbance_step},
        **metrics,
    }
    title = (
        f"{controller} on {scenario}: inertia x{inertia_scale:g}, disturbance {amp:g} N m, "
        f"{steps} samples of {float(scen.dt):g} s, {limits} limits\n"
        f"plant: {describe(airframe, lim)}"
    )
    return SingleRun(trajectory=result.trajectory, limits=lim, summary=summary, title=title)
