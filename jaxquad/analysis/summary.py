"""Per-controller aggregates of a sweep's results (``summary.csv``) and the table the CLI prints.

One row per (controller, metric), from :func:`jaxquad.analysis.stats.describe` (without its
bootstrap): ``n_samples`` counts every sample, ``n_failed`` the diverged ones,
``n_qp_nonconverged`` the samples where at least one QP missed its tolerance, ``n_used`` the
samples the statistics are over (not diverged, finite); ``mean``, ``std`` (ddof 1), ``median``,
``p95`` and ``max``. A diverged run's metrics cover only its valid samples, so they are counted,
never averaged in. The row of ``reference_settles`` has the share of the samples whose reference
settles as its mean: where it is 0 (the tracking sinusoids) the table shows no settling time.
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


def mean_over(n_used: int, n_samples: int, n_failed: int) -> str:
    """How many samples a mean is over: "250 of 256 (6 diverged)", with the survivors that have no
    finite value where there are any ("248 of 256 (6 diverged, 2 non-finite)")."""
    n_used, n_samples, n_failed = int(n_used), int(n_samples), int(n_failed)
    nonfinite = n_samples - n_failed - n_used
    extra = f", {nonfinite} non-finite" if nonfinite > 0 else ""
    return f"{n_used} of {n_samples} ({n_failed} diverged{extra})"


_UNSETTLED = "reference does not settle"
#: What a settling time is where the reference does not settle (:mod:`jaxquad.metrics`).
NO_SETTLING = f"n/a ({_UNSETTLED})"


def _deg(rad: float) -> str:
    """rad as deg to 3 decimals; '-' where no sample has a value (all diverged)."""
    return f"{np.degrees(rad):.3f}" if np.isfinite(rad) else "-"


def _settling(m: pd.DataFrame) -> tuple[str, str]:
    """(settled share, median settling time) of one controller's summary rows ``m`` (by metric)."""
    if "settling_time_s" not in m.index:
        return "-", "-"
    s = m.loc["settling_time_s"]
    if s["n_samples"] == s["n_failed"]:
        return "-", "-"
    # A summary without the flag (a run folder from before it) is read as a reference that settles.
    if "reference_settles" in m.index and m.loc["reference_settles", "mean"] == 0:
        return "n/a", f"({_UNSETTLED})"
    settled = f"{100 * s['n_used'] / max(int(s['n_samples']), 1):.0f}%"  # n_used: a finite time
    return settled, "not settled" if s["n_used"] == 0 else f"{s['median']:.2f}"


def table(summary: pd.DataFrame) -> str:
    """A short text table: per controller, the samples the means are over (:func:`mean_over`), RMSE
    per axis (mean and p95, deg), and the share of samples that settle (||e|| < 0.05 rad for good)
    with their median settling time; "n/a" where the reference does not settle."""
    rows = []
    for controller, g in summary.groupby("controller", sort=False):
        m = g.set_index("metric")
        rmse = [m.loc[f"rmse_{a}_rad"] for a in AXES]
        first = rmse[0]
        over = mean_over(min(r["n_used"] for r in rmse), first["n_samples"], first["n_failed"])
        cells = [f"{_deg(r['mean']):>9} / {_deg(r['p95']):>7}" for r in rmse]
        rows.append((controller, over, cells, *_settling(m)))
    name_w = max([12, *(len(r[0]) for r in rows)]) + 2
    over_w = max([16, *(len(r[1]) for r in rows)]) + 2
    last_w = max([12, *(len(r[4]) + 1 for r in rows)])
    lines = [
        f"{'controller':<{name_w}}{'mean over':<{over_w}}"
        + "".join(f"{'rmse ' + a + ' deg':>20}" for a in AXES)
        + f"{'settled':>9}{'settle s':>{last_w}}",
        " " * name_w
        + f"{'(valid of all)':<{over_w}}"
        + "".join(f"{'mean / p95':>20}" for _ in AXES)
        + f"{'':>9}{'median':>{last_w}}",
    ]
    for controller, over, cells, settled, median in rows:
        lines.append(
            f"{controller:<{name_w}}{over:<{over_w}}"
            + "".join(f"{c:>20}" for c in cells)
            + f"{settled:>9}{median:>{last_w}}"
        )
    return "\n".join(lines)
