"""Per-controller aggregates of a sweep's results (``summary.csv``).

One row per (controller, metric). ``n_samples`` counts every sample;
``n_failed`` the diverged ones; ``n_qp_nonconverged`` the samples where at
least one QP missed its tolerance. The statistics ``mean``, ``std`` (ddof 1),
``median``, ``p95`` and ``max`` are over the samples that did NOT diverge and
whose value is finite (``n_used`` of them): a diverged run's metrics cover
only its valid samples, so they are counted, never averaged in.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

#: Metrics summarised, in this order (the columns of results.parquet).
SUMMARY_METRICS = (
    "rmse_roll_rad",
    "rmse_pitch_rad",
    "rmse_yaw_rad",
    "rmse_steady_roll_rad",
    "rmse_steady_pitch_rad",
    "rmse_steady_yaw_rad",
    "max_abs_error_roll_rad",
    "max_abs_error_pitch_rad",
    "max_abs_error_yaw_rad",
    "settling_time_s",
    "control_effort",
    "mean_horizon",
    "qp_max_primal_residual",
    "qp_nonconverged_fraction",
    "cert_spectral_radius",
    "cert_observer_contraction",
)
STATS = ("mean", "std", "median", "p95", "max")


def summarise(results: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for controller, g in results.groupby("controller", sort=False):
        ok = ~g["diverged"].to_numpy(bool)
        n_failed = int((~ok).sum())
        n_qp = int((g["qp_nonconverged_fraction"].to_numpy() > 0).sum())
        for metric in SUMMARY_METRICS:
            if metric not in g:
                continue
            v = g[metric].to_numpy(float)[ok]
            v = v[np.isfinite(v)]
            stats = dict.fromkeys(STATS, np.nan)
            if len(v):
                stats = {
                    "mean": v.mean(),
                    "std": v.std(ddof=1) if len(v) > 1 else np.nan,
                    "median": np.median(v),
                    "p95": np.percentile(v, 95),
                    "max": v.max(),
                }
            rows.append(
                {
                    "controller": controller,
                    "metric": metric,
                    "n_samples": len(g),
                    "n_failed": n_failed,
                    "n_qp_nonconverged": n_qp,
                    "n_used": len(v),
                    **stats,
                }
            )
    return pd.DataFrame(rows)


def table(summary: pd.DataFrame) -> str:
    """A short text table: per controller, failures and RMSE per axis (mean and p95, deg)."""
    head = (
        f"{'controller':<14}{'samples':>8}{'failed':>7}  "
        + "".join(f"{'rmse ' + a + ' deg':>20}" for a in ("roll", "pitch", "yaw"))
        + f"{'settle s':>10}"
    )
    lines = [head, " " * 29 + "".join(f"{'mean / p95':>20}" for _ in range(3)) + f"{'median':>10}"]
    for controller, g in summary.groupby("controller", sort=False):
        m = g.set_index("metric")
        first = m.iloc[0]
        cells = []
        for a in ("roll", "pitch", "yaw"):
            r = m.loc[f"rmse_{a}_rad"]
            cells.append(f"{np.degrees(r['mean']):9.3f} / {np.degrees(r['p95']):7.3f}")
        settle = m.loc["settling_time_s", "median"] if "settling_time_s" in m.index else np.nan
        lines.append(
            f"{controller:<14}{int(first['n_samples']):>8}{int(first['n_failed']):>7}  "
            + "".join(f"{c:>20}" for c in cells)
            + f"{settle:>10.2f}"
        )
    return "\n".join(lines)
