"""Every built-in controller designed from an airframe's nominal description, not from Table 1.

What the airframe gives each controller (docs/airframe.md):

- the model inertia: the T-S rule base, the observer and the PID's pole placement use the
  airframe's nominal inertia, or ``model_inertia``, a deliberately wrong model;
- the limits: the QP's bounds and the saturation are the limits in force;
- the MPC family's input weights in normalised units: a study's ``w`` weighs the input as a
  fraction of the airframe's own limits, scaled so that the paper's numbers mean what they meant
  on Table 1's quadrotor. W_i = w_i (u_ref_i / u_max_i)^2 with u_ref Section 6's limits, so the
  weight of an input at 10% of its limit is the same on every airframe, and on the paper preset
  (u_max = u_ref, the factor 1.0 exactly) W is the paper's, bit for bit. Errors stay in rad;
- the PID's bandwidth tied to the sample rate: wn = 3 (0.2 / dt) rad/s, the design point of the
  paper's 0.2 s (3 rad/s). With gains proportional to the inertia the discretised nominal loop's
  poles depend on wn dt alone, so the loop is as stable at any dt as at 0.2 s (spectral radius
  0.82 per sample; tests/test_airframes.py checks it against the eigenvalues of the discrete loop).
"""

from __future__ import annotations

import numpy as np

from jaxquad.controllers.mpc import DEFAULT_W, afmpc, do_afmpc, linear_mpc
from jaxquad.controllers.pid import DEFAULT_WN, pid
from jaxquad.params import PRESETS, Airframe, default_dtype

#: The sample time the paper's PID design point (3 rad/s) is written for, s.
DESIGN_DT = 0.2
#: Below this sample time (1 MHz) the PID's bandwidth stops growing with the rate: its gains (J wn^2)
#: would overflow before any loop could use them.
MIN_DESIGN_DT = 1e-6
#: The keyword options every built-in takes from the airframe, and the one a study may give instead.
MODEL_INERTIA = "model_inertia"

_FACTORIES = {"pid": pid, "mpc": linear_mpc, "afmpc": afmpc, "do-afmpc": do_afmpc}


def weight_scale(airframe: Airframe) -> np.ndarray:
    """(u_ref / u_max)^2 per axis, float64: the factor from normalised to absolute input weights
    (module docstring); 1.0 exactly on the paper preset."""
    u_ref = PRESETS["paper"].torque_limits("paper")[0]
    return (u_ref / airframe.torque_limits("paper")[0]) ** 2


def default_wn(dt: float) -> float:
    """The PID's natural frequency at sample time ``dt``: 3 rad/s at 0.2 s, wn dt held (3.0 exactly
    at dt = 0.2; held from :data:`MIN_DESIGN_DT` down)."""
    return DEFAULT_WN * (DESIGN_DT / max(dt, MIN_DESIGN_DT))


def design(
    name: str,
    airframe: Airframe,
    *,
    dt: float,
    limits=None,
    dtype=None,
    **options,
):
    """The built-in controller ``name`` designed for ``airframe`` at sample time ``dt``; ``options``
    (the factory's keywords, ``w`` normalised, ``model_inertia`` for a model other than the nominal)
    on top. ``limits``: the limits in force (default: the airframe's own)."""
    dtype = dtype or default_dtype()
    if limits is None:
        limits = airframe.input_limits("paper", dtype)
    model = options.pop(MODEL_INERTIA, None)
    inertia = airframe.inertia if model is None else tuple(model)
    if name == "pid":
        options.setdefault("wn", default_wn(dt))
    else:
        w = np.asarray(options.pop("w", DEFAULT_W), float)
        options["w"] = w * weight_scale(airframe)
    return _FACTORIES[name](inertia=inertia, limits=limits, dt=dt, dtype=dtype, **options)
