"""Per-run metrics of a closed loop (notes 16 and 19).

Errors are e(k) = y(k) - r(k) for k = 1..N, the state after each applied
input, in rad. Metrics of a diverged run cover its valid samples only and the
run carries ``diverged = True``: statistics must count it, never average it
in silently.
"""

from __future__ import annotations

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


@pytree_dataclass
class Metrics:
    """Attributes:
    rmse_rad: (3,) RMSE of roll, pitch, yaw over k = 1..N.
    rmse_steady_rad: (3,) RMSE over k > STEADY_START.
    max_abs_error_rad: (3,) max |e| per axis.
    settling_time_s: first time after which ||e|| < SETTLE_TOL for good; NaN
        if the run ends outside the band.
    control_effort: sum_k ||u(k)||^2 dt, N^2 m^2 s.
    time_at_limit_fraction: (3,) fraction of samples with the input at its
        amplitude or rate limit, per axis.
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
    qp_max_primal_residual: Array
    qp_max_dual_residual: Array
    qp_nonconverged_fraction: Array
    mean_horizon: Array
    diverged: Array
    diverged_step: Array


def _masked_rms(e: Array, mask: Array) -> Array:
    n = jnp.sum(mask).astype(e.dtype)
    return jnp.sqrt(jnp.sum(jnp.where(mask[:, None], e**2, 0.0), axis=0) / n)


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

    diverged = ~jnp.all(traj.valid)
    first_invalid = jnp.argmin(traj.valid)  # first False; 0 if all True
    return Metrics(
        rmse_rad=_masked_rms(e, valid),
        rmse_steady_rad=_masked_rms(e, valid & (k > steady_start)),
        max_abs_error_rad=jnp.max(jnp.where(vmask, jnp.abs(e), 0.0), axis=0),
        settling_time_s=settling,
        control_effort=jnp.sum(jnp.where(vmask, u**2, 0.0)) * dt,
        time_at_limit_fraction=jnp.sum((at_amp | at_rate) & vmask, axis=0) / nvalid,
        qp_max_primal_residual=jnp.max(jnp.where(valid, control.qp_primal_residual, 0.0)),
        qp_max_dual_residual=jnp.max(jnp.where(valid, control.qp_dual_residual, 0.0)),
        qp_nonconverged_fraction=jnp.sum(valid & ~control.qp_converged) / nvalid,
        mean_horizon=jnp.sum(jnp.where(valid, control.horizon, 0)) / nvalid,
        diverged=diverged,
        diverged_step=jnp.where(diverged, first_invalid, -1),
    )
