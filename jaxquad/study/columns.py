"""The columns of a sweep's results: every closed-loop metric and certificate field, axes spelled out.

One row per (controller, sample) holds ``controller``, ``controller_type``, ``sample``, the sampled
parameters, then the columns named here: each field of :class:`jaxquad.metrics.Metrics` (a (3,)
field becomes three columns, ``rmse_rad`` -> ``rmse_roll_rad``, ``rmse_pitch_rad``,
``rmse_yaw_rad``) and each field of :class:`jaxquad.certificate.Certificate` as ``cert_<field>``.
A study's ``[paper]`` claims may name these, the derived metrics and the timing metric.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxquad.certificate import Certificate
from jaxquad.dynamics import AXES
from jaxquad.metrics import Metrics

#: Metrics fields with one value per axis, (3,) per sample.
PER_AXIS = (
    "rmse_rad",
    "rmse_steady_rad",
    "max_abs_error_rad",
    "time_at_limit_fraction",
    "chatter_nmps",
    "saturation_time_s",
    "overshoot_fraction",
    "rise_time_s",
)


def axis_columns(field: str) -> tuple[str, ...]:
    """``rmse_rad`` -> (``rmse_roll_rad``, ``rmse_pitch_rad``, ``rmse_yaw_rad``): the axis goes before
    the unit, the field's last word (one word: ``chatter_nmps`` is in N m/s)."""
    stem, _, unit = field.rpartition("_")
    return tuple(f"{stem}_{a}_{unit}" for a in AXES)


def flatten(metrics: Metrics, cert: Certificate) -> dict[str, np.ndarray]:
    """A batch's metrics (leading axis n) and certificates as columns (n,) named as above."""
    out = {}
    for f in dataclasses.fields(metrics):
        v = np.asarray(getattr(metrics, f.name))
        if f.name in PER_AXIS:
            for i, name in enumerate(axis_columns(f.name)):
                out[name] = v[:, i]
        else:
            out[f.name] = v
    for f in dataclasses.fields(cert):
        out[f"cert_{f.name}"] = np.asarray(getattr(cert, f.name))
    return out


#: Metrics summarised per controller (summary.csv, the report's statistics), in this order. New ones
#: go at the end: ``benchmarks/compare_studies.py`` holds the rows an old record has to their bits and
#: reports the others as added. ``reference_settles`` is a flag, its mean the share of the samples
#: whose reference settles (a settling time means something only there, :mod:`jaxquad.metrics`).
SUMMARY_METRICS = (
    *axis_columns("rmse_rad"),
    *axis_columns("rmse_steady_rad"),
    *axis_columns("max_abs_error_rad"),
    "settling_time_s",
    "control_effort",
    "mean_horizon",
    "qp_max_primal_residual",
    "qp_nonconverged_fraction",
    "cert_spectral_radius",
    "cert_observer_contraction",
    *axis_columns("chatter_nmps"),
    *axis_columns("saturation_time_s"),
    *axis_columns("overshoot_fraction"),
    *axis_columns("rise_time_s"),
    "max_tilt_rad",
    "reference_settles",
)
#: Metrics computed from the per-axis columns (:func:`jaxquad.analysis.claims.with_derived`).
DERIVED = {
    "rmse_norm_rad": "sqrt(rmse_roll^2 + rmse_pitch^2 + rmse_yaw^2)",
    "rmse_steady_mean_rad": "mean of the three steady-state RMSEs (Table 6's single column)",
    "max_abs_error_max_rad": "largest per-axis max |error|",
}
#: Per-controller figures from timing.csv rather than results.parquet.
TIMING_METRICS = ("us_per_step",)
#: What a ``[paper]`` claim or table column may name: the metrics, not the flag of the reference.
METRICS = (
    *(m for m in SUMMARY_METRICS if m != "reference_settles"),
    *axis_columns("time_at_limit_fraction"),
    *DERIVED,
    *TIMING_METRICS,
)
