"""A user controller for jaxquad: LQR with integral action on the hover model, per axis.

Each axis at hover is the double integrator J theta'' = u. Sampled with a zero-order hold at dt and
augmented with the integral of the angle error, its state is z = [e, e', xi] (e = angle - reference,
e' = rate - reference rate, xi += e dt), and

    z(k+1) = A z(k) + B u(k),  A = [[1, dt, 0], [0, 1, 0], [dt, 0, 1]],  B = [dt^2 / (2 J), dt / J, 0]

The gain minimises sum z'Qz + u'Ru with Q = diag(q_angle, q_rate, q_int), R = r: K = (R + B'PB)^-1
B'PA with P from scipy's discrete algebraic Riccati solver, computed when the factory runs. The gains
are then three leaves per axis (k_angle, k_rate, k_int), so a study may sample them and
`jaxquad tune` may tune them. The integral is frozen on an axis whose command exceeds its torque
limit (anti-windup); jaxquad's loop projects the command onto the limits.

This is the example of docs/controllers.md: `factory = "lqr_integral:make_controller"`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from jaxquad.controllers.base import no_qp_output
from jaxquad.dynamics import euler_rates
from jaxquad.params import NOMINAL_INERTIA, InputLimits


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class LQRIntegral:
    """Attributes: k_angle (3,) N m/rad, k_rate (3,) N m s/rad, k_int (3,) N m/(rad s), limits, dt."""

    k_angle: jax.Array
    k_rate: jax.Array
    k_int: jax.Array
    limits: InputLimits
    dt: jax.Array

    @property
    def preview(self) -> int:
        return 1  # r(k) and r(k+1): the reference rate

    def validate(self) -> None:
        for name in ("k_angle", "k_rate", "k_int"):
            if np.shape(getattr(self, name)) != (3,):
                raise ValueError(f"{name} must have 3 gains, got shape {np.shape(getattr(self, name))}")

    def init(self, x0: jax.Array) -> jax.Array:
        return jnp.zeros(3, x0.dtype)  # the integral of the angle error, rad s

    def step(self, integral, x, reference_preview):
        angle, rate = x[jnp.array([0, 2, 4])], euler_rates(x)
        e = angle - reference_preview[0]
        e_rate = rate - (reference_preview[1] - reference_preview[0]) / self.dt
        u = -(self.k_angle * e + self.k_rate * e_rate + self.k_int * integral)
        wound_up = jnp.abs(u) > self.limits.u_max
        integral = jnp.where(wound_up, integral, integral + e * self.dt)
        return integral, no_qp_output(u, u)


def lqr_gains(inertia, dt, q_angle, q_rate, q_int, r) -> np.ndarray:
    """(3, 3): per axis (row), the gains on [e, e', xi] of the discrete LQR above."""
    gains = []
    for j in np.asarray(inertia, float):
        a = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [dt, 0.0, 1.0]])
        b = np.array([[dt**2 / (2 * j)], [dt / j], [0.0]])
        q, rr = np.diag([q_angle, q_rate, q_int]), np.array([[r]])
        p = scipy.linalg.solve_discrete_are(a, b, q, rr)
        gains.append(np.linalg.solve(rr + b.T @ p @ b, b.T @ p @ a)[0])
    return np.array(gains)


#: Section 6's torque limits, N m: the input weight r is written for them (as the MPC family's W).
PAPER_U_MAX = np.array([1.182, 1.182, 0.131])


def make_controller(
    *, dt, dtype, limits, airframe=None, q_angle=1.0, q_rate=0.05, q_int=0.2, r=1.0, inertia=None
) -> LQRIntegral:
    """The factory a study names. jaxquad passes dt, dtype and limits, and the study's airframe
    (``[plant]``) because the factory names ``airframe``; the rest are the study's ``options`` (the
    LQR weights, and the model inertia, kg m^2: by default the airframe's, else Table 1's).

    The input weight is normalised as the built-in MPCs' is (docs/airframe.md): r weighs the torque
    as a fraction of the airframe's limits, so on an airframe with limits u_max it is r (u_ref /
    u_max)^2 per axis, u_ref Section 6's limits; on the paper's airframe exactly r."""
    if inertia is None:
        inertia = NOMINAL_INERTIA if airframe is None else airframe.inertia
    u_max = PAPER_U_MAX if airframe is None else airframe.torque_limits("paper")[0]
    k = np.stack(
        [
            lqr_gains([j], float(dt), q_angle, q_rate, q_int, r * (u_ref / u) ** 2)[0]
            for j, u_ref, u in zip(inertia, PAPER_U_MAX, u_max, strict=True)
        ]
    )
    as_array = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    return LQRIntegral(
        k_angle=as_array(k[:, 0]),
        k_rate=as_array(k[:, 1]),
        k_int=as_array(k[:, 2]),
        limits=limits,
        dt=as_array(dt),
    )
