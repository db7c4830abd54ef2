"""Per-axis discrete PID, the paper's first baseline (note 12).

u_i = Kp_i e_i + Ki_i I_i + Kd_i de_i/dt, with e = r(k) - y(k) the angle
error (rad) and I its integral (rad s). The derivative of the error is
r'(k) - y'(k): the reference rate from the one-sample preview,
(r(k+1) - r(k))/dt, minus the Euler-angle rates computed from the measured
body rates (they differ from the body rates at the 1 rad attitudes of the
tracking scenario). Differentiating the measurement rather than e avoids a
derivative kick at the start, where e jumps from 0 to r(0).
The paper gives no gains. The defaults place each axis's poles, for the
double integrator J theta'' = u, at natural frequency wn = 3 rad/s and
damping zeta = 1 (Kp = J wn^2, Kd = 2 zeta wn J) with Ki = Kp wn / 4: of a
grid (wn 1..6 rad/s, zeta 0.5..1.1, Ki = 0 or Kp wn / 16..4) on the nominal
plant, the best balance of tracking RMSE and hover disturbance rejection
(docs/paper-notes.md); faster poles go unstable at the
0.2 s sample time. The tuner tunes them. Anti-windup by clamping: the integral is frozen on an axis while
its command is saturated.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._arrays import array_module, device_array
from jaxquad._pytree import pytree_dataclass
from jaxquad.controllers.base import (
    PREVIOUS_INPUTS,
    ControlOutput,
    check_reading,
    initial_input,
    no_qp_output,
)
from jaxquad.dynamics import OUTPUT_INDEX, euler_rates
from jaxquad.params import NOMINAL_INERTIA, InputLimits, default_dtype, paper_limits, saturate

DEFAULT_WN = 3.0
DEFAULT_ZETA = 1.0
DEFAULT_KI_RATIO = 4.0  # Ki = Kp wn / DEFAULT_KI_RATIO


@pytree_dataclass
class PIDState:
    """Attributes: integral (3,) rad s; u_prev (3,) last applied input, N m."""

    integral: Array
    u_prev: Array


@pytree_dataclass
class PID:
    """Attributes: kp (3,) N m/rad, ki (3,) N m/(rad s), kd (3,) N m s/rad,
    limits, dt (s), previous_input_zero (bool: u(-1) = 0, else no u(-1); see
    :data:`jaxquad.controllers.base.PREVIOUS_INPUTS`)."""

    kp: Array
    ki: Array
    kd: Array
    limits: InputLimits
    dt: Array
    previous_input_zero: Array

    @property
    def preview(self) -> int:
        return 1

    def validate(self) -> None:
        for name in ("kp", "ki", "kd"):
            v = np.asarray(getattr(self, name))
            if v.shape != (3,) or bool(np.any(v < 0)):
                raise ValueError(f"PID {name} must be 3 non-negative gains, got {v}")

    def init(self, x0: Array) -> PIDState:
        return PIDState(
            integral=jnp.zeros(3, x0.dtype), u_prev=initial_input(self.previous_input_zero, x0.dtype)
        )

    def step(self, state: PIDState, x: Array, reference_preview: Array) -> tuple[PIDState, ControlOutput]:
        e = reference_preview[0] - x[jnp.array(OUTPUT_INDEX)]
        e_rate = (reference_preview[1] - reference_preview[0]) / self.dt - euler_rates(x)
        integral = state.integral + e * self.dt
        u_c = self.kp * e + self.ki * integral + self.kd * e_rate
        u = saturate(u_c, state.u_prev, self.limits)
        integral = jnp.where(u == u_c, integral, state.integral)
        return PIDState(integral=integral, u_prev=u), no_qp_output(u, u_c)


def pole_placement(inertia, wn, zeta) -> tuple[Array, Array, Array]:
    """(Kp, Ki, Kd) placing each axis's poles of J theta'' = u at ``wn`` rad/s with damping ``zeta``:
    Kp = J wn^2, Ki = Kp wn / 4, Kd = 2 zeta wn J (module docstring). Each gain is a product of powers
    of J, wn and zeta, so changing one of them scales every gain by its own factor."""
    kp = inertia * wn**2
    return kp, kp * wn / DEFAULT_KI_RATIO, 2.0 * zeta * wn * inertia


def pid(
    *,
    inertia=NOMINAL_INERTIA,
    wn: float = DEFAULT_WN,
    zeta: float = DEFAULT_ZETA,
    limits: InputLimits | None = None,
    dt: float = 0.2,
    previous_input: str = "zero",
    dtype=None,
) -> PID:
    """PID with the documented pole-placement defaults for ``inertia``; ``previous_input`` is the
    reading of u(-1) (:data:`jaxquad.controllers.base.PREVIOUS_INPUTS`)."""
    dtype = dtype or default_dtype()
    # numpy for concrete options (jaxquad._arrays): products, and a division by 4, which is exact,
    # so the gains are those of jax.numpy bit for bit.
    xp = array_module(inertia, wn, zeta)
    kp, ki, kd = pole_placement(xp.asarray(inertia, dtype), wn, zeta)
    return PID(
        kp=device_array(kp),
        ki=device_array(ki),
        kd=device_array(kd),
        limits=limits if limits is not None else paper_limits(dtype),
        dt=device_array(dt, dtype),
        previous_input_zero=device_array(check_reading("previous_input", previous_input, PREVIOUS_INPUTS)),
    )
