"""Nonlinear attitude dynamics of the quadrotor (paper Section 2).

Notation: state x = [phi, p, theta, q, psi, r] (Euler angles in rad, body rates
in rad/s), input u = body torques [N m], disturbance d = additive body torques
[N m] matched with the input, J = (Jxx, Jyy, Jzz) [kg m^2].

An actuator with first-order lag, tau [s] per axis, applies u_a with
du_a/dt = (u_c - u_a)/tau to the command u_c held over the sample; within the
sample u_a is the exact solution :func:`lag_response` (tau = 0: no lag,
u_a = u_c), and its transient u_a - u_c is integrated exactly as well
(:func:`lag_impulse`, :func:`rk4_step`).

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


def lag_response(u_c: Array, u_a0: Array, tau: Array, elapsed: Array) -> Array:
    """The lagged torque u_a (3,) ``elapsed`` s after it was ``u_a0``, under the held command ``u_c``:
    u_c + (u_a0 - u_c) exp(-elapsed/tau), the exact solution of du_a/dt = (u_c - u_a)/tau.

    An axis with tau <= 0 has no lag (u_a = u_c). Its untaken branch divides by 1 instead of tau, so
    neither it nor its gradient (which ``jnp.where`` multiplies by zero, not drops) is NaN.
    """
    lagged = tau > 0
    safe_tau = jnp.where(lagged, tau, jnp.ones_like(tau))
    return jnp.where(lagged, u_c + (u_a0 - u_c) * jnp.exp(-elapsed / safe_tau), u_c)


def lag_impulse(u_c: Array, u_a0: Array, tau: Array, elapsed: Array) -> Array:
    """E (3,), N m s: the integral over ``elapsed`` s of the lag's transient u_a - u_c,
    (u_a0 - u_c) tau (1 - exp(-elapsed/tau)); 0 where tau <= 0 (safe as in :func:`lag_response`).
    At tau = 0 exactly its derivative in tau is 0, where the one from above is u_a0 - u_c: a search
    started at exactly no lag sees no slope."""
    lagged = tau > 0
    safe_tau = jnp.where(lagged, tau, jnp.ones_like(tau))
    return jnp.where(lagged, (u_a0 - u_c) * safe_tau * -jnp.expm1(-elapsed / safe_tau), jnp.zeros_like(u_c))


def rk4_step(
    x: Array,
    u: Array,
    inertia: Array,
    t0: Array,
    dt: Array,
    disturbance: Callable[[Array], Array],
    *,
    substeps: int = 10,
    lag: tuple[Array, Array] | None = None,
) -> Array:
    """Integrate the plant over one sample with zero-order hold on ``u``.

    Classical RK4 with ``substeps`` equal substeps (note 6). The disturbance
    torque is a function of continuous time, evaluated at every RK4 stage, so
    a disturbance that varies within a sample is integrated, not held.

    With ``lag`` the plant receives u_a = u + (u_a0 - u) exp(-s/tau), s the time into the sample.
    Its transient enters the rates alone, w' = ... + (u_a - u)/J, so the integrator carries
    v = w - E(s)/J (:func:`lag_impulse`) instead of the rates w, whose equation has the held ``u``,
    and every stage sees the true state, v + E(s)/J: the transient is integrated exactly. Evaluating
    u_a itself at the stages would leave the error of RK4 on exp(-s/tau), about h/6 of the torque's
    change per sample when tau is below a substep h (a motor's 10 ms under 20 ms substeps), and
    would jump at tau = 0 (where the first stage sees u_a0 for any tau > 0 but u at tau = 0). Here
    tau -> 0 tends to the loop without lag, and a lag faster than a substep is no less accurate.

    Args:
        x: (6,) state at ``t0``.
        u: (3,) applied torque (with ``lag``: the actuator's command), held over [t0, t0 + dt].
        inertia: (3,) the plant's true inertias.
        t0: start time, s.
        dt: sample time, s.
        disturbance: t -> (3,) additive torque, N m.
        substeps: static number of RK4 substeps.
        lag: ``(u_a0, tau)``: the actuator's torque at ``t0`` (3,), N m, and its time constants (3,),
            s. None: no lag (static; the integrator is then the same program as without the option).

    Returns:
        (6,) state at ``t0 + dt``.
    """
    h = dt / substeps

    def true_state(v, elapsed):
        """The state x = v + E/J on the rates (``v`` itself without lag)."""
        if lag is None:
            return v
        return v.at[1::2].add(lag_impulse(u, lag[0], lag[1], elapsed) / inertia)

    def f(t, v, stage):
        # The elapsed time from i and h, not t - t0, which would carry t0's rounding; only with lag.
        elapsed = None if lag is None else stage[0] * h + stage[1] * h
        return attitude_rhs(true_state(v, elapsed), u + disturbance(t), inertia)

    def body(i, v):
        t = t0 + i * h
        k1 = f(t, v, (i, 0.0))
        k2 = f(t + h / 2, v + h / 2 * k1, (i, 0.5))
        k3 = f(t + h / 2, v + h / 2 * k2, (i, 0.5))
        k4 = f(t + h, v + h * k3, (i, 1.0))
        return v + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    return true_state(jax.lax.fori_loop(0, substeps, body, x), dt)
