"""Nonlinear attitude dynamics of the quadrotor (paper Section 2).

Notation: state x = [phi, p, theta, q, psi, r] (Euler angles in rad, body rates
in rad/s), input u = body torques [N m], disturbance d = additive body torques
[N m] matched with the input, J = (Jxx, Jyy, Jzz) [kg m^2].

The pitch-rate equation uses (Jzz - Jxx)/Jyy p r, the rigid-body Euler
equation and the sign the paper's own Jacobian uses (note 2); the printed
dynamics line has the opposite sign.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

#: Names of the three attitude axes, in the order of y = [phi, theta, psi] and u = [u1, u2, u3].
AXES = ("roll", "pitch", "yaw")
#: Indices of the outputs y = C x = [phi, theta, psi] in the state.
OUTPUT_INDEX = (0, 2, 4)
#: Indices of the body rates [p, q, r] in the state.
RATE_INDEX = (1, 3, 5)
N_STATE = 6
N_INPUT = 3


def output_matrix(dtype=jnp.float32) -> Array:
    """C (3, 6) with y = C x."""
    return jnp.eye(N_STATE, dtype=dtype)[jnp.array(OUTPUT_INDEX)]


def inertia_coefficients(inertia: Array) -> tuple[Array, Array]:
    """(a, b): a = [a1, a2, a3] gyroscopic and b = 1/J input coefficients."""
    jxx, jyy, jzz = inertia[0], inertia[1], inertia[2]
    a = jnp.stack([(jyy - jzz) / jxx, (jzz - jxx) / jyy, (jxx - jyy) / jzz])
    return a, 1.0 / inertia


def attitude_rhs(x: Array, u: Array, inertia: Array) -> Array:
    """f(x, u): time derivative of the state (6,) for torque ``u`` (3,)."""
    _, p, _, q, _, r = x
    a, b = inertia_coefficients(inertia)
    angle_rates = euler_rates(x)
    return jnp.stack(
        [
            angle_rates[0],
            a[0] * q * r + b[0] * u[0],
            angle_rates[1],
            a[1] * p * r + b[1] * u[1],
            angle_rates[2],
            a[2] * p * q + b[2] * u[2],
        ]
    )


def euler_rates(x: Array) -> Array:
    """d/dt [phi, theta, psi] (3,) from the body rates: the kinematic rows of f."""
    phi, p, theta, q, _, r = x
    s, c = jnp.sin(phi), jnp.cos(phi)
    return jnp.stack([p + (q * s + r * c) * jnp.tan(theta), q * c - r * s, (q * s + r * c) / jnp.cos(theta)])


def attitude_jacobian(x: Array, inertia: Array) -> tuple[Array, Array]:
    """The paper's analytic Jacobian (Section 3), as printed (note 3).

    Returns:
        (Abar, Bbar): df/dx (6, 6) and df/du (6, 3) at ``x`` (any u: f is
        affine in u).
    """
    x1, x2, x3, x4, _, x6 = x
    a, b = inertia_coefficients(inertia)
    s1, c1 = jnp.sin(x1), jnp.cos(x1)
    t3, c3, s3 = jnp.tan(x3), jnp.cos(x3), jnp.sin(x3)
    qc_rs = x4 * c1 - x6 * s1  # q cos(phi) - r sin(phi)
    rc_qs = x6 * c1 + x4 * s1  # r cos(phi) + q sin(phi)
    z = jnp.zeros_like(x1)
    one = jnp.ones_like(x1)
    abar = jnp.stack(
        [
            jnp.stack([t3 * qc_rs, one, (t3**2 + 1) * rc_qs, s1 * t3, z, c1 * t3]),
            jnp.stack([z, z, z, a[0] * x6, z, a[0] * x4]),
            jnp.stack([-rc_qs, z, z, c1, z, -s1]),
            jnp.stack([z, a[1] * x6, z, z, z, a[1] * x2]),
            jnp.stack([qc_rs / c3, z, s3 * rc_qs / c3**2, s1 / c3, z, c1 / c3]),
            jnp.stack([z, a[2] * x4, z, a[2] * x2, z, z]),
        ]
    )
    bbar = jnp.zeros((N_STATE, N_INPUT), x.dtype).at[jnp.array(RATE_INDEX), jnp.arange(3)].set(b)
    return abar, bbar


def rk4_step(
    x: Array,
    u: Array,
    inertia: Array,
    t0: Array,
    dt: Array,
    disturbance: Callable[[Array], Array],
    *,
    substeps: int = 10,
) -> Array:
    """Integrate the plant over one sample with zero-order hold on ``u``.

    Classical RK4 with ``substeps`` equal substeps (note 6). The disturbance
    torque is a function of continuous time, evaluated at every RK4 stage, so
    a disturbance that varies within a sample is integrated, not held.

    Args:
        x: (6,) state at ``t0``.
        u: (3,) applied torque, held over [t0, t0 + dt].
        inertia: (3,) the plant's true inertias.
        t0: start time, s.
        dt: sample time, s.
        disturbance: t -> (3,) additive torque, N m.
        substeps: static number of RK4 substeps.

    Returns:
        (6,) state at ``t0 + dt``.
    """
    h = dt / substeps

    def f(t, x):
        return attitude_rhs(x, u + disturbance(t), inertia)

    def body(i, x):
        t = t0 + i * h
        k1 = f(t, x)
        k2 = f(t + h / 2, x + h / 2 * k1)
        k3 = f(t + h / 2, x + h / 2 * k2)
        k4 = f(t + h, x + h * k3)
        return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, substeps, body, x)
