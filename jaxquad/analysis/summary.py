"""Per-controller aggregates of a sweep's results (``summary.csv``) and the table the CLI prints.

One row per (controller, metric), from :func:`jaxquad.analysis.stats.describe` (without its
bootstrap): ``n_samples`` counts every sample, ``n_failed`` the diverged ones,
``n_qp_nonconverged`` the samples where at least one QP missed its tolerance, ``n_used`` the
samples the statistics are over (not diverged, finite); ``mean``, ``std`` (ddof 1), ``median``,
``p95`` and ``max``. A diverged run's metrics cover only its valid samples, so they are counted,
never averaged in.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from jaxquad.analysis.stats import describe, failures
from jaxquad.dynamics import AXES

COLUMNS = (
    "controller",
    "metric",
    "n_samples",
    "n_failed",
    "n_qp_nonconverged",
    "n_used",
    "mean",
    "std",
    "median",
    "p95",
    "max",
)


def summarise(results: pd.DataFrame) -> pd.DataFrame:
    """What ``summary.csv`` holds (module docstring)."""
    d = describe(results, n_boot=0).rename(columns={"worst": "max"})
    qp = failures(results).set_index("controller")["qp_nonconverged"]
    d["n_qp_nonconverged"] = d["controller"].map(qp).astype(int)
    return d[list(COLUMNS)].reset_index(drop=True)


def _deg(rad: float) -> str:
    """rad as deg to 3 decimals; '-' where no sample has a value (all diverged)."""
    return f"{np.degrees(rad):.3f}" if np.isfinite(rad) else "-"


def table(summary: pd.DataFrame) -> str:
    """A short text table: per controller, failures, RMSE per axis (mean and p95, deg), and the
    fraction of samples that settle (||e|| < 0.05 rad for good) with their median settling time."""
    head = (
        f"{'controller':<14}{'samples':>8}{'failed':>7}  "
        + "".join(f"{'rmse ' + a + ' deg':>20}" for a in AXES)
        + f"{'settled':>9}{'settle s':>12}"
    )
    lines = [head, " " * 29 + "".join(f"{'mean / p95':>20}" for _ in AXES) + f"{'':>9}{'median':>12}"]
    for controller, g in summary.groupby("controller", sort=False):
        m = g.set_index("metric")
        first = m.iloc[0]
        cells = []
        for a in AXES:
            r = m.loc[f"rmse_{a}_rad"]
            cells.append(f"{_deg(r['mean']):>9} / {_deg(r['p95']):>7}")
        settled, median = "-", "-"
        if "settling_time_s" in m.index:  # n_used: the samples that settled (a finite time)
            s = m.loc["settling_time_s"]
            settled = f"{100 * s['n_used'] / max(int(s['n_samples']), 1):.0f}%"
            survived = s["n_samples"] > s["n_failed"]
            median = "-" if not survived else "not settled" if s["n_used"] == 0 else f"{s['median']:.2f}"
        lines.append(
            f"{controller:<14}{int(first['n_samples']):>8}{int(first['n_failed']):>7}  "
            + "".join(f"{c:>20}" for c in cells)
            + f"{settled:>9}{median:>12}"
        )
    return "\n".join(lines)
