"""A study's failure event, ``[failure]``, and its continuous limit state g (g <= 0: failure).

The study file names what counts as failure for one closed loop::

    [failure]
    any = ["diverged", "max_abs_error_rad > 0.35", "rmse_pitch_rad > 0.05", "max_tilt_rad >= 40 deg"]

A loop fails when any of the conditions holds (``any`` is the only key: an ``all`` is not offered).
A condition is ``"diverged"`` or ``"METRIC OP THRESHOLD [UNIT]"``:

- METRIC is a results.parquet column of a :class:`jaxquad.metrics.Metrics` field
  (:mod:`jaxquad.study.columns`: ``rmse_pitch_rad``, ``time_at_limit_roll_fraction``,
  ``max_tilt_rad``, ``settling_time_s``, ``control_effort``, ...), a per-axis family by its field's
  name, meaning the largest of its three axes (``max_abs_error_rad``, ``rmse_rad``), or a derived
  metric (:data:`jaxquad.study.columns.DERIVED`: ``rmse_norm_rad`` = sqrt of the sum of squares of
  the three RMSEs, ``rmse_steady_mean_rad``, ``max_abs_error_max_rad``). Not the flags and counts
  (:data:`NOT_JUDGED`).
- OP is ``>`` or ``>=``: a loop fails when its metric exceeds the threshold.
- THRESHOLD is a finite number > 0 in the metric's unit, the last word of its name (rad, s, fraction,
  nmps); UNIT, after a space, may repeat that unit, or be ``deg`` for a rad metric (the threshold is
  converted to rad). A metric without a unit word (``control_effort``, in N^2 m^2 s; the QP residuals)
  takes the number alone. Every metric is >= 0, so a threshold <= 0 would fail every loop, and a
  fraction cannot exceed 1: both are refused.

The conditions are kept sorted (their order in the file changes neither the event nor the study's
hash); one metric is judged once (of two thresholds on it, only the smaller one would count).

Limit state. With value v and threshold t, a condition's normalised margin is (t - v) / t, > 0 where
the loop is within the condition, <= 0 where it fails; g is the smallest margin over the conditions.
``diverged`` has the margin

- min((attitude_bound - max_tilt_rad) / attitude_bound,
  (yaw_error_bound - max_abs_error_yaw_rad) / yaw_error_bound) for a loop that did not diverge: how
  near it came to the bounds at which :func:`jaxquad.simulate.simulate` stops it (>= 0, since a run
  stops when a bound is exceeded);
- -(N + 1 - diverged_step) / (N + 1) for one that did (N = ``[scenario] steps``): minus the share of
  the run's N + 1 samples lost to divergence, in [-1, -1 / (N + 1)]. An early divergence is more
  failed than a late one; one at the last sample is 1 / (N + 1) below 0, the margin a loop that
  just did not diverge approaches.

So g <= 0 holds exactly where a condition does, bar the values on a boundary: a metric equal to a
``>`` threshold (g = 0, no failure), a tilt exactly at the bound (g = 0, no divergence), sets of
probability zero; :func:`judge` reports the event itself as ``failed``, with g as ``limit_state``.
A NaN metric (a loop with no valid sample, a settling or rise time never reached) is a failure of
its condition, margin :data:`NAN_MARGIN` (as a value of twice the threshold), so g is never NaN. A
family takes NaN from any NaN axis: name one axis's column for metrics that are NaN on axes without
a step (``overshoot_pitch_fraction``). g is differentiable wherever the metrics are (a min and maxes
of them, for the gradient-found design points of the estimators).

:func:`limit_state` is the JAX function of a :class:`~jaxquad.metrics.Metrics` pytree (batched or
not); :func:`judge` the numpy one of a results table's columns (a pandas DataFrame, or any mapping of
column names to arrays); both are one function (:func:`_evaluate`) over their array module.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad.metrics import Metrics
from jaxquad.simulate import DEFAULT_YAW_ERROR_BOUND
from jaxquad.study.columns import DERIVED, PER_AXIS, axis_columns
from jaxquad.study.errors import StudyError, check_keys, table, type_name
from jaxquad.study.spec import Condition, FailureSpec, Study

__all__ = [
    "DIVERGED",
    "METRICS",
    "NAN_MARGIN",
    "NOT_JUDGED",
    "Condition",
    "FailureSpec",
    "Judgement",
    "MetricRef",
    "judge",
    "judge_results",
    "limit_state",
    "metric_unit",
    "parse_failure",
    "study_limit_state",
]

#: The condition that a loop diverged (:func:`jaxquad.simulate.simulate` stopped it).
DIVERGED = "diverged"
#: Metrics fields no condition names: flags and counts (``diverged`` is a condition of its own) and
#: the mean horizon, a controller's choice rather than a quality of the loop.
NOT_JUDGED = ("reference_settles", "mean_horizon", "diverged", "diverged_step")
#: The units a metric's name ends with; ``deg`` is accepted for ``rad``.
UNITS = ("rad", "s", "fraction", "nmps")
#: The margin of a condition on a metric that is NaN: a failure, as a value of twice the threshold.
NAN_MARGIN = -1.0


class MetricRef(NamedTuple):
    """What a metric name reads: the Metrics ``field`` and how its axes make one value (``scalar``:
    a field of one value; ``axis``: axis ``axis`` of a per-axis field; ``max``, ``mean``, ``norm``:
    of its three axes)."""

    field: str
    reduce: str
    axis: int = -1


#: The derived metrics' definitions (:func:`jaxquad.analysis.claims.with_derived` computes the same).
_DERIVED = {
    "rmse_norm_rad": MetricRef("rmse_rad", "norm"),
    "rmse_steady_mean_rad": MetricRef("rmse_steady_rad", "mean"),
    "max_abs_error_max_rad": MetricRef("max_abs_error_rad", "max"),
}


def _catalogue() -> dict[str, MetricRef]:
    out = {}
    for f in dataclasses.fields(Metrics):
        if f.name in NOT_JUDGED:
            continue
        if f.name in PER_AXIS:
            out[f.name] = MetricRef(f.name, "max")
            for i, column in enumerate(axis_columns(f.name)):
                out[column] = MetricRef(f.name, "axis", i)
        else:
            out[f.name] = MetricRef(f.name, "scalar")
    out.update({k: _DERIVED[k] for k in DERIVED})
    return out


#: Every metric a condition may name, with what it reads.
METRICS = _catalogue()


def metric_unit(metric: str) -> str | None:
    """A metric's unit, the last word of its name (None: a name without one, e.g. control_effort)."""
    unit = metric.rpartition("_")[2]
    return unit if unit in UNITS else None


# ------------------------------------------------------------------------------------------------
# The study file's [failure]

_CONDITION = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:([<>=!]+)\s*(.*?))?\s*")
_FORMAT = "'diverged' or 'METRIC > THRESHOLD [UNIT]' (e.g. 'rmse_pitch_rad > 0.05', 'max_tilt_rad >= 30 deg')"


def parse_failure(v: Any, precision: str = "float64") -> FailureSpec:
    """The study file's ``[failure]`` table, validated; ``precision`` is the study's (each threshold
    must survive the cast to it). Raises StudyError naming the key (``failure.any[2]``)."""
    t = table("failure", v)
    if "all" in t:
        raise StudyError(
            "failure.all",
            "not offered: a loop fails when any condition of failure.any holds; list the conditions there",
        )
    check_keys("failure", t, ("any",))
    if "any" not in t:
        raise StudyError("failure.any", f"missing; a list of conditions, each {_FORMAT}")
    items = t["any"]
    if not isinstance(items, list):
        raise StudyError(
            "failure.any", f"must be a list of conditions, each {_FORMAT}; got {items!r} ({type_name(items)})"
        )
    if not items:
        raise StudyError("failure.any", f"must name at least one condition, each {_FORMAT}")
    conditions: list[Condition] = []
    seen: dict[Any, int] = {}
    for i, item in enumerate(items):
        key = f"failure.any[{i}]"
        c = parse_condition(key, item, precision)
        ident = DIVERGED if c.metric == DIVERGED else METRICS[c.metric]
        if ident in seen:
            j = seen[ident]
            raise StudyError(
                key,
                f"{item!r} judges what failure.any[{j}] ({items[j]!r}) judges: one condition per metric "
                "(of two thresholds only the smaller counts)",
            )
        seen[ident] = i
        conditions.append(c)
    conditions.sort(key=lambda c: (c.metric, c.op or "", c.threshold or 0.0))
    return FailureSpec(any=tuple(conditions))


def parse_condition(key: str, item: Any, precision: str = "float64") -> Condition:
    """One condition of ``failure.any`` (module docstring)."""
    if not isinstance(item, str):
        raise StudyError(key, f"must be a string, {_FORMAT}; got {item!r} ({type_name(item)})")
    m = _CONDITION.fullmatch(item)
    if m is None:
        raise StudyError(key, f"must be {_FORMAT}; got {item!r}")
    metric, op, rest = m.groups()
    if metric == DIVERGED:
        if op is not None:
            raise StudyError(key, f"'diverged' takes no threshold: write \"diverged\"; got {item!r}")
        return Condition(DIVERGED)
    if metric in NOT_JUDGED:
        raise StudyError(
            key,
            f"{metric!r} cannot be judged (a flag, count or the controller's horizon); "
            f"allowed: {', '.join((DIVERGED, *METRICS))}",
        )
    if metric not in METRICS:
        raise StudyError(key, f"unknown metric {metric!r}; allowed: {', '.join((DIVERGED, *METRICS))}")
    if op is None:
        raise StudyError(key, f"needs a threshold: '{metric} > THRESHOLD'; got {item!r}")
    if op not in (">", ">="):
        raise StudyError(
            key, f"the comparison must be > or >= (a loop fails when {metric} exceeds it), got {op!r}"
        )
    threshold = _threshold(key, metric, rest.split())
    if threshold <= 0:
        raise StudyError(
            key,
            f"the threshold must be > 0, got {threshold:g}: {metric} is never negative, so "
            f"'{op} {threshold:g}' would hold on (nearly) every loop",
        )
    if metric_unit(metric) == "fraction" and (threshold > 1 or (threshold == 1 and op == ">")):
        raise StudyError(
            key, f"{metric} is a fraction, at most 1: '{op} {threshold:g}' never holds; give one in (0, 1]"
        )
    info = np.finfo(precision)
    if not float(info.tiny) <= threshold <= float(info.max):
        raise StudyError(
            key,
            f"the threshold {threshold!r} is not representable in {precision} (the study's precision); "
            f"give one from {info.tiny:.4g} to {info.max:.4g}",
        )
    return Condition(metric, op, threshold)


def _threshold(key: str, metric: str, words: list[str]) -> float:
    """The threshold in the metric's unit from its words after the comparison: a number, then
    optionally the unit."""
    if not words or len(words) > 2:
        raise StudyError(key, f"needs one number after the comparison, then optionally its unit; got {words}")
    try:
        value = float(words[0])
    except ValueError:
        raise StudyError(
            key, f"the threshold {words[0]!r} is not a number (a unit goes after a space: '0.35 rad')"
        ) from None
    if not math.isfinite(value):
        raise StudyError(key, f"the threshold must be finite, got {words[0]!r}")
    ours = metric_unit(metric)
    if len(words) == 2:
        unit = words[1]
        if ours is None:
            raise StudyError(key, f"{metric} has no unit word; give the number alone, got unit {unit!r}")
        if unit == "deg" and ours == "rad":
            return math.radians(value)
        if unit != ours:
            also = " (or deg)" if ours == "rad" else ""
            raise StudyError(key, f"{metric} is in {ours}{also}, not {unit!r}")
    return value


# ------------------------------------------------------------------------------------------------
# The limit state


def _evaluate(
    xp, spec: FailureSpec, field: Callable[[str], Any], *, attitude_bound, yaw_error_bound, steps: int
):
    """(failed, g) of the loops whose Metrics field ``name`` is ``field(name)`` ((...) or, per axis,
    (..., 3)), computed with the array module ``xp`` (numpy or jax.numpy)."""
    failed, margins = [], []
    for c in spec.any:
        if c.metric == DIVERGED:
            diverged = field("diverged")
            near = xp.minimum(
                _margin(xp, _value(xp, field, "max_tilt_rad"), attitude_bound),
                _margin(xp, _value(xp, field, "max_abs_error_yaw_rad"), yaw_error_bound),
            )
            lost = (steps + 1 - field("diverged_step").astype(near.dtype)) / (steps + 1)
            margins.append(xp.where(diverged, -lost, near))
            failed.append(diverged)
        else:
            v = _value(xp, field, c.metric)
            margins.append(_margin(xp, v, c.threshold))
            failed.append(((v > c.threshold) if c.op == ">" else (v >= c.threshold)) | xp.isnan(v))
    return xp.any(xp.stack(failed), axis=0), xp.min(xp.stack(margins), axis=0)


def _margin(xp, v, threshold):
    """(threshold - v) / threshold; NAN_MARGIN where v is NaN (and no NaN in its gradient)."""
    nan = xp.isnan(v)
    return xp.where(nan, NAN_MARGIN, (threshold - xp.where(nan, threshold, v)) / threshold)


def _value(xp, field: Callable[[str], Any], metric: str):
    ref = METRICS[metric]
    x = field(ref.field)
    if ref.reduce == "scalar":
        return x
    if ref.reduce == "axis":
        return x[..., ref.axis]
    if ref.reduce == "max":
        return xp.max(x, axis=-1)
    if ref.reduce == "mean":
        return xp.mean(x, axis=-1)
    return xp.sqrt(xp.sum(x**2, axis=-1))  # norm


def limit_state(
    spec: FailureSpec,
    metrics: Metrics,
    *,
    attitude_bound: float,
    steps: int,
    yaw_error_bound: float = DEFAULT_YAW_ERROR_BOUND,
) -> Array:
    """g of closed loops (module docstring): <= 0 where the loop fails. Pure JAX, jit-, vmap- and
    grad-able.

    Args:
        spec: the failure event.
        metrics: the loops' metrics, unbatched or with leading batch axes.
        attitude_bound: the plant's attitude bound, rad (the study's ``[scenario] attitude_bound``).
        steps: N, the run's steps (``[scenario] steps``).
        yaw_error_bound: the plant's yaw-error bound, rad.

    Returns:
        g, the batch's shape, the metrics' dtype.
    """
    return _evaluate(
        jnp,
        spec,
        lambda name: getattr(metrics, name),
        attitude_bound=attitude_bound,
        yaw_error_bound=yaw_error_bound,
        steps=steps,
    )[1]


@dataclasses.dataclass(frozen=True)
class Judgement:
    """Rows judged against a failure event: ``failed`` (bool) and ``limit_state`` (g), each (n,)."""

    failed: np.ndarray
    limit_state: np.ndarray


def judge(
    spec: FailureSpec,
    results: Mapping[str, Any],
    *,
    attitude_bound: float,
    steps: int,
    yaw_error_bound: float = DEFAULT_YAW_ERROR_BOUND,
) -> Judgement:
    """The rows of a results table (a DataFrame, or a mapping of column names to (n,) arrays, named
    as :mod:`jaxquad.study.columns` names them) judged against ``spec``: numpy, in the columns'
    precision; ``limit_state`` equals :func:`limit_state` on the same values. Arguments as there."""

    def field(name: str) -> np.ndarray:
        if name in PER_AXIS:
            return np.stack([np.asarray(results[c]) for c in axis_columns(name)], axis=-1)
        return np.asarray(results[name])

    failed, g = _evaluate(
        np, spec, field, attitude_bound=attitude_bound, yaw_error_bound=yaw_error_bound, steps=steps
    )
    return Judgement(failed=np.asarray(failed, bool), limit_state=np.asarray(g))


def _spec_of(study: Study) -> FailureSpec:
    if study.failure is None:
        raise StudyError("failure", f"the study has no [failure] table; e.g. [failure] any = [{_FORMAT}]")
    return study.failure


def study_limit_state(study: Study, metrics: Metrics) -> Array:
    """:func:`limit_state` of the study's ``[failure]`` with its plant's bounds and run length (the
    yaw-error bound is :data:`jaxquad.simulate.DEFAULT_YAW_ERROR_BOUND`, as the sweep's plant's)."""
    sc = study.scenario
    return limit_state(_spec_of(study), metrics, attitude_bound=sc.attitude_bound, steps=sc.steps)


def judge_results(study: Study, results: Mapping[str, Any]) -> Judgement:
    """:func:`judge` of a sweep's results against the study's ``[failure]`` (bounds as
    :func:`study_limit_state`'s)."""
    sc = study.scenario
    return judge(_spec_of(study), results, attitude_bound=sc.attitude_bound, steps=sc.steps)
