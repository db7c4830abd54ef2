"""Physical parameters of the quadrotor (paper Table 1) and its input limits.

Units: SI throughout. Inertias in kg m^2, torques in N m, rotor speeds in
rad/s, the torque-rate limit in N m per sample (the paper's ``u(k) - u(k-1)``).

The paper gives two sets of input limits (see ``docs/paper-notes.md``, note 7):
Section 6's numbers, ``|u| <= [1.182, 1.182, 0.131]`` and ``|du| <= 0.709``,
are the default; :func:`motor_limits` derives amplitude limits from the rotor
speed range through the motor mixer instead, for either frame layout.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._arrays import device_array
from jaxquad._pytree import pytree_dataclass, replace
from jaxquad.choices import LIMITS

Frame = Literal["x", "plus"]
#: Table 1's principal inertias [Jxx, Jyy, Jzz], kg m^2: the nominal plant, and every controller's
#: default model.
NOMINAL_INERTIA = (0.029, 0.029, 0.055)


def default_dtype():
    """float64 when ``jax_enable_x64`` is on, else float32."""
    return np.dtype(jax.dtypes.canonicalize_dtype(np.float64))


@pytree_dataclass
class QuadParams:
    """Rigid-body and rotor parameters (paper Table 1).

    Attributes:
        inertia: (3,) principal inertias [Jxx, Jyy, Jzz], kg m^2. A traced leaf,
            so a batch may carry one inertia per sample.
        mass: kg (not used by the attitude loop; kept for completeness).
        arm_length: m.
        k_thrust: N / (rad/s)^2.
        k_drag: N m / (rad/s)^2.
        omega_min: minimum rotor speed, rad/s.
        omega_max: maximum rotor speed, rad/s.
    """

    inertia: Array
    mass: Array
    arm_length: Array
    k_thrust: Array
    k_drag: Array
    omega_min: Array
    omega_max: Array


def nominal_params(dtype=None) -> QuadParams:
    """The paper's Table 1 quadrotor."""
    dtype = dtype or default_dtype()
    f = lambda v: device_array(v, dtype)  # noqa: E731
    return QuadParams(
        inertia=f(NOMINAL_INERTIA),
        mass=f(1.545),
        arm_length=f(0.255),
        k_thrust=f(5.84e-6),
        k_drag=f(1.168e-7),
        omega_min=f(805.0),
        omega_max=f(1100.0),
    )


def scale_inertia(params: QuadParams, scale) -> QuadParams:
    """Scale the inertias by ``scale`` (scalar or (3,)), e.g. a +-10% mismatch."""
    return replace(params, inertia=params.inertia * jnp.asarray(scale, params.inertia.dtype))


@pytree_dataclass
class InputLimits:
    """Symmetric limits on the applied torque and on its change per sample.

    Attributes:
        u_max: (3,) amplitude limit, |u_i| <= u_max_i, N m.
        du_max: (3,) rate limit, |u_i(k) - u_i(k-1)| <= du_max_i, N m per sample.
    """

    u_max: Array
    du_max: Array


def paper_limits(dtype=None) -> InputLimits:
    """Section 6's limits, the default (note 7)."""
    dtype = dtype or default_dtype()
    return InputLimits(
        u_max=device_array([1.182, 1.182, 0.131], dtype),
        du_max=device_array([0.709, 0.709, 0.709], dtype),
    )


def mixer_matrix(params: QuadParams, frame: Frame = "x") -> Array:
    """Map from squared rotor speeds (4,) to body torques (3,).

    ``"plus"`` is the matrix printed in Section 2 (arms along the body axes).
    ``"x"`` puts the arms at 45 degrees to the body axes, each contributing
    ``l / sqrt(2)`` to both roll and pitch; it is the layout under which
    Section 6's roll/pitch limit 1.182 N m follows from Table 1.

    Returns:
        (3, 4) matrix M with u = M @ omega**2.
    """
    kt_l = params.k_thrust * params.arm_length
    kd = params.k_drag
    zero = jnp.zeros_like(kt_l)
    if frame == "plus":
        rows = [
            [zero, kt_l, zero, -kt_l],
            [-kt_l, zero, kt_l, zero],
            [kd, -kd, kd, -kd],
        ]
    elif frame == "x":
        c = kt_l / jnp.sqrt(jnp.asarray(2.0, kt_l.dtype))
        # Rotors 1..4 at 45, 135, 225, 315 degrees, spinning alternately.
        rows = [
            [-c, -c, c, c],
            [c, -c, -c, c],
            [kd, -kd, kd, -kd],
        ]
    else:  # validated eagerly: this runs in Python, never under trace
        raise ValueError(f"frame must be 'x' or 'plus', got {frame!r}")
    return jnp.stack([jnp.stack(r) for r in rows])


def torques_from_rotor_speeds(params: QuadParams, omega: Array, frame: Frame = "x") -> Array:
    """Body torques (3,) N m produced by rotor speeds ``omega`` (4,) rad/s."""
    return mixer_matrix(params, frame) @ omega**2


def motor_limits(params: QuadParams, frame: Frame = "x", du_max=None) -> InputLimits:
    """Amplitude limits implied by the rotor-speed range through the mixer.

    Each torque is linear in the squared speeds, each of which ranges over
    [omega_min^2, omega_max^2], so the largest torque puts every rotor with a
    positive coefficient at full speed and the rest at minimum. Rows of the
    mixer sum to zero, which makes the range symmetric.

    Args:
        params: the quadrotor.
        frame: ``"x"`` (gives Section 6's 1.1835 / 0.1313 N m) or ``"plus"``
            (Section 2's formula, 0.837 / 0.1313 N m).
        du_max: (3,) rate limit; Section 6's 0.709 N m per sample by default.
    """
    m = mixer_matrix(params, frame)
    lo, hi = params.omega_min**2, params.omega_max**2
    u_max = jnp.sum(jnp.where(m > 0, m * hi, m * lo), axis=1)
    if du_max is None:
        du_max = paper_limits(m.dtype).du_max
    return InputLimits(u_max=u_max, du_max=jnp.asarray(du_max, m.dtype))


def make_limits(name: str, dtype=None) -> InputLimits:
    """The input limits of one of :data:`LIMITS` for the nominal quadrotor."""
    if name == "paper":
        return paper_limits(dtype)
    if name in ("motor-x", "motor-plus"):
        return motor_limits(nominal_params(dtype), name.removeprefix("motor-"))
    raise ValueError(f"limits must be one of {', '.join(LIMITS)}; got {name!r}")


def saturate(u: Array, u_prev: Array, limits: InputLimits) -> Array:
    """Project ``u`` onto the inputs allowed after ``u_prev``.

    Both limits are boxes on the first move, so their intersection is a box and
    clipping is the exact projection. It is non-empty whenever ``u_prev`` obeys
    the amplitude limit, which holds inductively from ``u_prev = 0``. A non-finite
    ``u_prev`` is no previous input (the reading ``previous_input = "none"`` of the
    first sample): the amplitude limit alone applies.
    """
    known = jnp.isfinite(u_prev)
    lo = jnp.maximum(-limits.u_max, jnp.where(known, u_prev - limits.du_max, -jnp.inf))
    hi = jnp.minimum(limits.u_max, jnp.where(known, u_prev + limits.du_max, jnp.inf))
    return jnp.clip(u, lo, hi)


@dataclasses.dataclass(frozen=True)
class Airframe:
    """A quadrotor as a study describes it: plain numbers (hashable, JSON-ready), from which the
    plant's :class:`QuadParams`, its input limits and every built-in controller's design are derived.

    Attributes:
        preset: the preset it is (:data:`PRESETS`), or ``custom``.
        inertia: (3,) principal inertias, kg m^2.
        mass: kg. arm_length: m (centre to rotor). k_thrust: N / (rad/s)^2. k_drag: N m / (rad/s)^2.
        omega_min, omega_max: rotor speed range, rad/s.
        frame: ``x`` or ``plus`` (:func:`mixer_matrix`).
        u_max: (3,) torque limits, N m, or None: derived from the rotors (:func:`motor_limits`).
        du_max: (3,) torque-rate limit, N m per sample.
        actuator_lag: (3,) first-order time constant between commanded and applied torque, s (0: none).
        input_delay: whole control samples between a command and its application (0: none).
        sensor_bias: (6,) constant bias on the measured state [phi, p, theta, q, psi, r], rad and rad/s.
        source: where the numbers come from.
    """

    preset: str
    inertia: tuple[float, float, float]
    mass: float
    arm_length: float
    k_thrust: float
    k_drag: float
    omega_min: float
    omega_max: float
    frame: str = "x"
    u_max: tuple[float, float, float] | None = None
    du_max: tuple[float, float, float] = (0.709, 0.709, 0.709)
    actuator_lag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    input_delay: int = 0
    sensor_bias: tuple[float, ...] = (0.0,) * 6
    source: str = ""

    def quad_params(self, dtype=None) -> QuadParams:
        dtype = dtype or default_dtype()
        f = lambda v: device_array(v, dtype)  # noqa: E731
        return QuadParams(
            inertia=f(self.inertia),
            mass=f(self.mass),
            arm_length=f(self.arm_length),
            k_thrust=f(self.k_thrust),
            k_drag=f(self.k_drag),
            omega_min=f(self.omega_min),
            omega_max=f(self.omega_max),
        )

    def torque_limits(self, reading: str = "paper") -> tuple[np.ndarray, np.ndarray]:
        """(u_max, du_max), (3,) float64 each, N m and N m per sample, of the limits a reading puts in
        force (note 7): ``paper``, the airframe's own (its ``u_max``, else derived from its rotors and
        frame); ``motor-x`` / ``motor-plus``, derived from its rotors for that frame."""
        if reading not in LIMITS:
            raise ValueError(f"limits must be one of {', '.join(LIMITS)}; got {reading!r}")
        du_max = np.asarray(self.du_max, float)
        if reading == "paper" and self.u_max is not None:
            return np.asarray(self.u_max, float), du_max
        frame = self.frame if reading == "paper" else reading.removeprefix("motor-")
        with jax.enable_x64(True):  # the rotors' numbers, not their float32 rounding
            derived = motor_limits(self.quad_params(np.float64), frame, du_max=du_max)
        return np.asarray(derived.u_max, float), du_max

    def input_limits(self, reading: str = "paper", dtype=None) -> InputLimits:
        """:meth:`torque_limits` in ``dtype``; the paper preset's are :func:`make_limits`' (Section
        6's numbers, or the rotors' formed in ``dtype``), so that the paper's studies keep their bits."""
        dtype = dtype or default_dtype()
        if self.preset == "paper":
            return make_limits(reading, dtype)
        u_max, du_max = self.torque_limits(reading)
        return InputLimits(u_max=device_array(u_max, dtype), du_max=device_array(du_max, dtype))


#: The airframes a study names by ``[plant] preset`` (docs/airframe.md gives their sources).
PRESETS: dict[str, Airframe] = {
    "paper": Airframe(
        preset="paper",
        inertia=NOMINAL_INERTIA,
        mass=1.545,
        arm_length=0.255,
        k_thrust=5.84e-6,
        k_drag=1.168e-7,
        omega_min=805.0,
        omega_max=1100.0,
        frame="x",
        u_max=(1.182, 1.182, 0.131),
        du_max=(0.709, 0.709, 0.709),
        source="the paper's Table 1 and Section 6's limits",
    ),
    # A Crazyflie 2.x-class nano quadrotor: inertia from Foerster (2015, ETH, system identification
    # of the Crazyflie 2.0), mass and arm from Bitcraze's datasheet (27 g, 92 mm motor to motor),
    # thrust coefficient from Luis & Le Ny (2016; 3.16e-10 N/rpm^2), yaw torque per thrust 0.00596 m
    # (Foerster), rotor speeds 0..2300 rad/s (about 60 g of thrust in all). Limits from the rotors:
    # 9.9e-3 N m roll and pitch, 1.8e-3 N m yaw; no rate limit beyond the amplitude's (the rotors'
    # dynamics are the actuator lag's to model).
    "nano": Airframe(
        preset="nano",
        inertia=(1.66e-5, 1.66e-5, 2.93e-5),
        mass=0.027,
        arm_length=0.046,
        k_thrust=2.88e-8,
        k_drag=1.72e-10,
        omega_min=0.0,
        omega_max=2300.0,
        frame="x",
        u_max=None,
        du_max=(0.02, 0.02, 0.004),
        source="Crazyflie 2.x class: Foerster 2015, Luis & Le Ny 2016, Bitcraze datasheet",
    ),
}
