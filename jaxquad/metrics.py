"""Per-run metrics of a closed loop (notes 16 and 19).

Errors are e(k) = y(k) - r(k) for k = 1..N, the state after each applied
input, in rad. Metrics of a diverged run cover its valid samples only and the
run carries ``diverged = True``: statistics must count it, never average it
in silently.

The applied inputs u(k), k = 0..N-1, count where the state they lead to,
x(k + 1), is valid. Their chatter is their total variation per second,
sum_k |u(k) - u(k-1)| / (n dt) over the n valid inputs, with u(-1) taken as
u(0): the move from rest to the first input is the response to the initial
error, not chatter.

A reference *settles* when every axis holds its final value r(N) (within
:data:`REFERENCE_TOL`) over the last :data:`SETTLE_WINDOW` of the run; only
then is a settling time meaningful (the sinusoids of the tracking scenario
never settle, a hover or a step that starts early enough does).

An axis has a *step* when its reference goes from r(0) to a final value r(N)
at least :data:`MIN_STEP` away, stays between the two, and holds r(N) over the
end of the run (a step, or a ramp to a hold; not a sinusoid, a doublet, which
ends where it began, or hover). With delta = r(N) - r(0), s(k) = (y(k) - r(0))
sign(delta) the progress towards the new value and k0 the first sample whose
reference has left r(0):

- overshoot = max(0, max over valid k >= k0 of s(k) - |delta|) / |delta|;
- rise time = t90 - t10, the times s crosses 90% and 10% of |delta|: t90 the
  last upward crossing of 90% before the first valid sample k >= k0 at or
  above it, t10 the last upward crossing of 10% before that, each linearly
  interpolated between the two samples around it (a controller with a
  preview may start moving before k0). NaN where s never reaches 90%, or
  starts above a level it then has to cross.

Both are NaN on an axis without a step. A step at t = 0 has r(0) = r(N): start
it one sample or later to measure its response from the initial state.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.dynamics import OUTPUT_INDEX
from jaxquad.params import InputLimits
from jaxquad.trajectory import Trajectory

#: Steady state is k > 25 (after 5 s at dt = 0.2 s), note 16.
STEADY_START = 25
#: Settling band on ||y - r||, rad, note 19.
SETTLE_TOL = 0.05
#: Relative slack when deciding that an input sits at its limit.
AT_LIMIT_RTOL = 1e-6
#: A reference holds a value when it stays within this of it, rad: far below any move a study makes,
#: far above float32 rounding of angles up to pi.
REFERENCE_TOL = 1e-6
#: The part of the run, at its end, over which a settling reference must hold its final value.
SETTLE_WINDOW = 0.25
#: The smallest net change of a reference that counts as a step, rad: overshoot is a fraction of it.
MIN_STEP = 1e-3
#: The levels of the rise time, fractions of the step.
RISE_LEVELS = (0.1, 0.9)


@pytree_dataclass
class Metrics:
    """Attributes:
    rmse_rad: (3,) RMSE of roll, pitch, yaw over k = 1..N.
    rmse_steady_rad: (3,) RMSE over k > STEADY_START.
    max_abs_error_rad: (3,) max |e| per axis.
    settling_time_s: first time after which ||e|| < SETTLE_TOL for good; NaN
        if the run ends outside the band. Computed for any reference; it means
        something only where ``reference_settles``.
    control_effort: sum_k ||u(k)||^2 dt, N^2 m^2 s.
    time_at_limit_fraction: (3,) fraction of samples with the input at its
        amplitude or rate limit, per axis.
    chatter_nmps: (3,) total variation of the applied input per second, N m/s
        (module docstring).
    saturation_time_s: (3,) time with the input at its amplitude limit, s.
    overshoot_fraction: (3,) overshoot of a step, a fraction of the step; NaN on
        an axis without a step (module docstring).
    rise_time_s: (3,) 10% to 90% rise time of a step, s; NaN on an axis without
        a step or that never reaches 90% of it.
    reference_settles: bool, the reference holds its final value over the end of
        the run (module docstring).
    max_tilt_rad: the largest |phi| or |theta| over the valid samples k = 0..N, rad: how near the run
        came to the attitude bound (a failure event's continuous margin to divergence).
    qp_max_primal_residual, qp_max_dual_residual: worst QP residuals of the run.
    qp_nonconverged_fraction: fraction of samples whose QP missed its tolerance.
    mean_horizon: average Np used.
    diverged: bool.
    diverged_step: first invalid sample index, -1 if none.
    """

    rmse_rad: Array
    rmse_steady_rad: Array
    max_abs_error_rad: Array
    settling_time_s: Array
    control_effort: Array
    time_at_limit_fraction: Array
    chatter_nmps: Array
    saturation_time_s: Array
    overshoot_fraction: Array
    rise_time_s: Array
    reference_settles: Array
    max_tilt_rad: Array
    qp_max_primal_residual: Array
    qp_max_dual_residual: Array
    qp_nonconverged_fraction: Array
    mean_horizon: Array
    diverged: Array
    diverged_step: Array


def _masked_rms(e: Array, mask: Array) -> Array:
    n = jnp.sum(mask).astype(e.dtype)
    return jnp.sqrt(jnp.sum(jnp.where(mask[:, None], e**2, 0.0), axis=0) / n)


def _last_below(s: Array, level: Array, before: Array) -> Array:
    """Per axis, the last sample j < ``before`` with s(j) < ``level`` (-1: none); s (N+1, 3)."""
    idx = jnp.arange(s.shape[0])[:, None]
    return jnp.max(jnp.where((idx < before) & (s < level), idx, -1), axis=0)


def _crossing(t: Array, s: Array, level: Array, j: Array) -> Array:
    """The time s crosses ``level`` upwards between samples j and j + 1 (s(j) < level <= s(j + 1)),
    linearly interpolated; j (3,) valid indices (clipped where they are not, for a NaN-free where)."""
    j = jnp.clip(j, 0, s.shape[0] - 2)
    lo, hi = (jnp.take_along_axis(s, i[None], axis=0)[0] for i in (j, j + 1))
    rise = hi - lo
    frac = (level - lo) / jnp.where(rise > 0, rise, 1.0)
    return t[j] + (t[j + 1] - t[j]) * frac


def step_response(traj: Trajectory, y: Array) -> tuple[Array, Array, Array]:
    """(overshoot fraction, rise time s, held) per axis (3,) of the outputs y (N+1, 3) against the
    trajectory's reference (module docstring); held: the axis holds r(N) over the end of the run."""
    r = traj.reference
    n = r.shape[0] - 1
    tail = n - math.floor(n * SETTLE_WINDOW)  # static: the first sample of the end of the run
    held = jnp.all(jnp.abs(r[tail:] - r[-1]) <= REFERENCE_TOL, axis=0)
    delta = r[-1] - r[0]
    size = jnp.abs(delta)
    sign = jnp.where(delta < 0, -1.0, 1.0).astype(r.dtype)
    between = jnp.all(((r - r[0]) * sign >= -REFERENCE_TOL) & ((r - r[-1]) * sign <= REFERENCE_TOL), axis=0)
    is_step = held & between & (size >= MIN_STEP)
    size = jnp.where(is_step, size, 1.0)  # no division by 0 on the axes that are masked anyway

    idx = jnp.arange(n + 1)[:, None]
    k0 = jnp.argmax(jnp.abs(r - r[0]) > REFERENCE_TOL, axis=0)  # first sample off r(0)
    after = (idx >= k0) & traj.valid[:, None]
    s = (y - r[0]) * sign
    peak = jnp.max(jnp.where(after, s, -jnp.inf), axis=0)
    overshoot = jnp.maximum(peak - size, 0.0) / size

    low, high = (level * size for level in RISE_LEVELS)
    reached = after & (s >= high)
    first_high = jnp.argmax(reached, axis=0)
    j90 = _last_below(s, high, first_high)
    j10 = _last_below(s, low, j90 + 1)
    rise = _crossing(traj.t, s, high, j90) - _crossing(traj.t, s, low, j10)
    rises = jnp.any(reached, axis=0) & (j90 >= 0) & (j10 >= 0)
    nan = jnp.asarray(jnp.nan, r.dtype)
    return (
        jnp.where(is_step & jnp.any(after, axis=0), overshoot, nan),
        jnp.where(is_step & rises, rise, nan),
        held,
    )


def compute_metrics(
    traj: Trajectory,
    limits: InputLimits,
    *,
    steady_start: int = STEADY_START,
    settle_tol: float = SETTLE_TOL,
) -> Metrics:
    """Metrics of one trajectory (see :class:`Metrics`)."""
    y = traj.x[:, jnp.array(OUTPUT_INDEX)]
    e_all = y - traj.reference  # k = 0..N
    e = e_all[1:]
    valid = traj.valid[1:]
    n = e.shape[0]
    k = jnp.arange(1, n + 1)
    dt = traj.t[1] - traj.t[0]

    # Settling: one past the last sample outside the band (k = 0..N).
    outside = (jnp.linalg.norm(e_all, axis=1) >= settle_tol) | ~traj.valid
    idx = jnp.arange(n + 1)
    last_outside = jnp.max(jnp.where(outside, idx, -1))
    settling = jnp.where(last_outside < n, (last_outside + 1).astype(dt.dtype) * dt, jnp.nan)

    control = traj.control
    u = control.u
    u_prev = jnp.concatenate([jnp.zeros_like(u[:1]), u[:-1]])
    at_amp = jnp.abs(u) >= limits.u_max * (1 - AT_LIMIT_RTOL)
    at_rate = jnp.abs(u - u_prev) >= limits.du_max * (1 - AT_LIMIT_RTOL)
    vmask = valid[:, None]
    nvalid = jnp.maximum(jnp.sum(valid), 1)
    # u(-1) = u(0): the first input's own size is no chatter (module docstring).
    moves = jnp.abs(jnp.diff(u, axis=0, prepend=u[:1]))
    overshoot, rise, held = step_response(traj, y)

    diverged = ~jnp.all(traj.valid)
    first_invalid = jnp.argmin(traj.valid)  # first False; 0 if all True
    return Metrics(
        rmse_rad=_masked_rms(e, valid),
        rmse_steady_rad=_masked_rms(e, valid & (k > steady_start)),
        max_abs_error_rad=jnp.max(jnp.where(vmask, jnp.abs(e), 0.0), axis=0),
        settling_time_s=settling,
        control_effort=jnp.sum(jnp.where(vmask, u**2, 0.0)) * dt,
        time_at_limit_fraction=jnp.sum((at_amp | at_rate) & vmask, axis=0) / nvalid,
        chatter_nmps=jnp.sum(jnp.where(vmask, moves, 0.0), axis=0) / (nvalid.astype(dt.dtype) * dt),
        saturation_time_s=jnp.sum(at_amp & vmask, axis=0).astype(dt.dtype) * dt,
        overshoot_fraction=overshoot,
        rise_time_s=rise,
        reference_settles=jnp.all(held),
        max_tilt_rad=jnp.max(
            jnp.where(traj.valid, jnp.maximum(jnp.abs(traj.x[:, 0]), jnp.abs(traj.x[:, 2])), 0.0)
        ),
        qp_max_primal_residual=jnp.max(jnp.where(valid, control.qp_primal_residual, 0.0)),
        qp_max_dual_residual=jnp.max(jnp.where(valid, control.qp_dual_residual, 0.0)),
        qp_nonconverged_fraction=jnp.sum(valid & ~control.qp_converged) / nvalid,
        mean_horizon=jnp.sum(jnp.where(valid, control.horizon, 0)) / nvalid,
        diverged=diverged,
        diverged_step=jnp.where(diverged, first_invalid, -1),
    )
