"""Scalar closed-loop objectives for gradients: a per-sample tracking cost and its batch risk measures.

Pure JAX, differentiable (``jax.grad``) wherever the closed loop is. Used by
:mod:`jaxquad.search.tune` (minimised over controller parameters) and
:mod:`jaxquad.search.worstcase` (maximised over uncertain parameters).

Per-sample cost: ``J = sum over roll, pitch, yaw of RMSE^2`` (rad^2), the mean
squared tracking error summed over the axes; smooth everywhere, unlike the
RMSE norm at zero. A diverged run's metrics cover only its valid samples, so
its J could be *small*; it is replaced by :data:`DIVERGED_COST`, a constant
(no gradient) above the cost of any run that stays within its bounds while
tracking references of up to 1 rad (errors below 1.5 + 1 rad on roll and
pitch and pi on yaw: J < 2 * 2.5^2 + pi^2 = 22.4). Optimisers are thereby
pushed away from divergence, never towards it, and the count of diverged
samples is reported beside the value.

With a chatter weight w (rad^2 s^2 / (N m)^2, so that J stays in rad^2) the
cost adds ``w * sum over the axes of chatter^2``, the total variation of the
applied input per second (:mod:`jaxquad.metrics`, N m/s): it trades some
tracking for smoother inputs. An input within its rate limit du_max moves at most
du_max per sample, so its chatter is below du_max / dt per axis; a diverged
run's penalty adds w times :func:`chatter_bound`, that bound squared and
summed, to stay above every such run. A zero weight (the default) leaves the
tracking cost as it is, bit for bit. The other metrics of a controller's
behaviour are not offered: the time at a limit counts samples (no gradient),
and overshoot and rise time exist only on a step reference, where their
gradient flows through one sample or two.

Risk measures over a batch of J (``kind``):

- ``mean``;
- ``p95``: the 95% quantile, ``jnp.quantile`` with linear interpolation
  (its gradient flows to the two order statistics it interpolates);
- ``cvar``: conditional value at risk at 95%, the mean of the worst
  ``ceil(0.05 n)`` costs (at least one), by a sort (gradient to those samples).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import Array

from jaxquad.choices import OBJECTIVES
from jaxquad.metrics import Metrics

#: Tail level of the p95 and CVaR objectives.
LEVEL = 0.95
#: Cost of a diverged run (rad^2), above any run within its bounds (see the module docstring).
DIVERGED_COST = 25.0


def chatter_bound(du_max: Array, dt: Array) -> Array:
    """The largest ``sum over the axes of chatter^2`` of an input within its rate limit, (N m/s)^2:
    ``du_max`` (..., 3) N m per sample, ``dt`` (...) s (see the module docstring)."""
    return jnp.sum((du_max / dt[..., None]) ** 2, axis=-1)


def cost(
    rmse_rad: Array,
    diverged: Array,
    *,
    chatter_nmps: Array | None = None,
    chatter_weight: float = 0.0,
    bound: Array | None = None,
) -> Array:
    """Per-sample cost J (rad^2) from the per-axis RMSEs (..., 3) and the divergence flags (...);
    :data:`DIVERGED_COST` for a diverged run. The one definition of J: the closed loop's metrics
    (:func:`tracking_cost`) and a results table's columns both go through it.

    Args:
        chatter_nmps: (..., 3) the input's chatter, N m/s; needed with a weight.
        chatter_weight: w of the module docstring, a Python float (static): 0 adds nothing.
        bound: (...) :func:`chatter_bound` of the run's limits, for the diverged run's penalty.
    """
    j = jnp.sum(rmse_rad**2, axis=-1)
    penalty = jnp.asarray(DIVERGED_COST, j.dtype)
    if chatter_weight:  # a Python branch: without a weight J is the tracking cost's operations alone
        j = j + chatter_weight * jnp.sum(chatter_nmps**2, axis=-1)
        penalty = penalty + chatter_weight * jax.lax.stop_gradient(bound)
    return jnp.where(diverged | ~jnp.isfinite(j), penalty, j)


def tracking_cost(metrics: Metrics, *, chatter_weight: float = 0.0, bound: Array | None = None) -> Array:
    """Per-sample cost J (rad^2) of a closed loop's metrics (:func:`cost`); :data:`DIVERGED_COST`
    (plus the chatter's bound with a weight) for a diverged run."""
    return cost(
        metrics.rmse_rad,
        metrics.diverged,
        chatter_nmps=metrics.chatter_nmps,
        chatter_weight=chatter_weight,
        bound=bound,
    )


def risk(costs: Array, kind: str) -> Array:
    """The batch objective of per-sample ``costs`` (n,); ``kind`` in :data:`OBJECTIVES` (static)."""
    if kind == "mean":
        return jnp.mean(costs)
    if kind == "p95":
        return jnp.quantile(costs, LEVEL)
    if kind == "cvar":
        # (1 - 0.95) * 40 is 2.0000000000000018 in floating point: round before the ceiling.
        k = max(1, math.ceil(round((1 - LEVEL) * costs.shape[0], 9)))
        return jnp.mean(jax.lax.top_k(costs, k)[0])
    raise ValueError(f"objective must be one of {', '.join(OBJECTIVES)}; got {kind!r}")
