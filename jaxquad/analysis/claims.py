"""The verdict on each of a study's paper claims, and the paper's tables beside our figures.

The claims' schema is :mod:`jaxquad.study.paper`. Every metric is lower-is-better. A ``relative``
claim says the mean of ``controller`` is ``value`` (a fraction, -0.22 = 22% lower) away from the
mean of ``baseline``; ``less`` only that it is lower; ``ordering`` that the means increase along
``order``. The paper's RMSE tables say "deg" but their values are implausibly small (note 20), so
claims are checked as relative changes and orderings, never against the printed numbers.

The verdict rule (:func:`evaluate`), with 95% paired bootstrap CIs from
:func:`jaxquad.analysis.stats.paired` (pairs share the sample):

- ``relative`` (and ``less`` with a ``value``): *reproduced* when the CI of the
  paired mean difference excludes 0 on the claimed side and the point estimate
  of the relative change reaches at least half the claimed magnitude
  (MAGNITUDE_FRACTION); *partly reproduced* when significant on the claimed
  side but smaller; *not reproduced* otherwise (CI includes 0, or the other
  direction).
- ``less`` without a value: *reproduced* when the CI lies below 0, else *not
  reproduced*.
- ``ordering``: each neighbouring pair of ``order`` is a ``less`` claim;
  *reproduced* when all hold; *not reproduced* when the first pair fails (the
  claim is about its first method: "DO-AFMPC < AFMPC < MPC < PID" says most
  of all that DO-AFMPC is below AFMPC), whatever the others do; *partly
  reproduced* when the first pair holds and another fails.
- ``us_per_step`` (timing.csv) is one measurement per controller without a CI:
  the comparisons use the numbers themselves, with the same magnitude rule.

A comparison with fewer than two valid pairs (none survived, or one sample) has no CI and supports
nothing: *not reproduced*, and the reason says there are not enough finite samples. A claim on a
controller missing from the run (a sweep of some of the study's controllers) is *not evaluated*.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pandas as pd

from jaxquad.analysis import stats
from jaxquad.dynamics import AXES
from jaxquad.study.columns import TIMING_METRICS
from jaxquad.study.paper import Claim, Paper, PaperTable

VERDICTS = ("reproduced", "partly reproduced", "not reproduced", "not evaluated")
CONFIDENCE = 0.95
MAGNITUDE_FRACTION = 0.5


@dataclasses.dataclass(frozen=True)
class Verdict:
    claim: Claim
    verdict: str
    reason: str


# ---------------------------------------------------------------------------
# Our figures.


def with_derived(results):
    """``results`` with the derived metric columns (:data:`jaxquad.study.columns.DERIVED`) added (a copy)."""
    out = results.copy()
    rmse = np.stack([results[f"rmse_{a}_rad"].to_numpy(float) for a in AXES])
    out["rmse_norm_rad"] = np.sqrt((rmse**2).sum(axis=0))
    out["rmse_steady_mean_rad"] = np.mean(
        [results[f"rmse_steady_{a}_rad"].to_numpy(float) for a in AXES], axis=0
    )
    out["max_abs_error_max_rad"] = np.max(
        [results[f"max_abs_error_{a}_rad"].to_numpy(float) for a in AXES], axis=0
    )
    return out


def unit_of(metric: str) -> str:
    """Our unit of a metric, from its name."""
    if metric == "us_per_step":
        return "us"
    for suffix, unit in (("_rad", "rad"), ("_s", "s"), ("_fraction", "")):
        if metric.endswith(suffix):
            return unit
    return ""


_CONVERT = {("rad", "deg"): math.degrees(1.0), ("us", "ms"): 1e-3, ("s", "ms"): 1e3, ("rad", "rad"): 1.0}


def conversion(metric: str, unit: str) -> tuple[float, str]:
    """(factor, unit) taking our values of ``metric`` to ``unit``; our own unit when no rule applies."""
    ours = unit_of(metric)
    if (ours, unit) in _CONVERT:
        return _CONVERT[(ours, unit)], unit
    return 1.0, ours


def _timing_value(timing, controller: str) -> float:
    row = timing[timing["controller"] == controller]
    return float(row["us_per_step"].iloc[0]) if len(row) else math.nan


def paper_beside_ours(table: PaperTable, results, timing=None):
    """Long frame: per (controller, column) the paper's number as printed and our mean and 95% CI in
    the printed unit where a conversion is known (rad -> deg, us -> ms), else in our unit."""
    res = with_derived(results)
    present = set(res["controller"])
    metrics = [c for c in table.columns if c not in TIMING_METRICS]
    desc = stats.describe(res, metrics, confidence=CONFIDENCE) if metrics else pd.DataFrame()
    desc = desc.set_index(["controller", "metric"]) if len(desc) else desc
    rows = []
    for controller, values in table.rows:
        for col, unit, printed in zip(table.columns, table.units, values, strict=True):
            factor, ours_unit = conversion(col, unit)
            mean = lo = hi = math.nan
            if controller in present and col in TIMING_METRICS and timing is not None:
                mean = _timing_value(timing, controller) * factor
            elif controller in present and (controller, col) in desc.index:
                d = desc.loc[(controller, col)]
                mean, lo, hi = (float(d[k]) * factor for k in ("mean", "mean_ci_low", "mean_ci_high"))
            rows.append(
                {
                    "controller": controller,
                    "metric": col,
                    "paper": printed,
                    "paper_unit": unit,
                    "ours_mean": mean,
                    "ours_ci_low": lo,
                    "ours_ci_high": hi,
                    "ours_unit": ours_unit,
                }
            )
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# Verdicts.


@dataclasses.dataclass(frozen=True)
class _Comparison:
    """One ``a below b`` comparison: relative change and, from results, the paired CI."""

    rel: float
    significant_below: bool
    significant_above: bool
    text: str


@dataclasses.dataclass(frozen=True)
class _Gap:
    """A comparison that cannot be made: ``measured`` when the data say so (too few finite pairs for a
    CI: nothing supports the claim), not when an input is missing."""

    reason: str
    measured: bool


def _pct(x: float) -> str:
    return f"{x:+.1%}" if math.isfinite(x) else "undefined"


def _paired_of(res):
    """``stats.paired(res, metric, baseline=b)`` by ``(metric, b)``, each computed once: the
    claims of a paper compare the same baselines on the same metrics again and again (the
    bootstrap is seeded, so a repeated call returns the same frame)."""
    return functools.cache(lambda metric, b: stats.paired(res, metric, baseline=b, confidence=CONFIDENCE))


def _compare(res, timing, metric: str, a: str, b: str, paired_of) -> _Comparison | _Gap:
    """``a`` against ``b`` on ``metric``, or why they cannot be compared. ``paired_of``:
    :func:`_paired_of` of ``res``, shared by the comparisons of one evaluation."""
    if metric in TIMING_METRICS:
        if timing is None:
            return _Gap("timing.csv is missing (the study's [timing] was off or the run predates it)", False)
        va, vb = _timing_value(timing, a), _timing_value(timing, b)
        if not (math.isfinite(va) and math.isfinite(vb)):
            return _Gap(f"timing.csv has no us_per_step for {a if not math.isfinite(va) else b}", False)
        rel = va / vb - 1
        return _Comparison(
            rel,
            va < vb,
            va > vb,
            f"{a} {va:.4g} us vs {b} {vb:.4g} us per step ({rel:+.1%}; one measurement, no CI)",
        )
    p = paired_of(metric, b)
    p = p[p["controller"] == a]
    n_pairs = int(p["n_pairs"].iloc[0]) if len(p) else 0
    if n_pairs < 2:
        why = " (NaN: no run settled)" if metric == "settling_time_s" and not n_pairs else ""
        where = "no sample" if not n_pairs else "only 1 sample"
        return _Gap(
            f"{where} where both {a} and {b} have a finite, non-diverged {metric}{why}: not enough "
            "finite samples for a CI",
            True,
        )
    r = p.iloc[0]
    ci = f"{CONFIDENCE:.0%} CI"
    n_samples = int((res["controller"] == a).sum())
    dropped = "" if n_pairs == n_samples else f" of {n_samples} (the others diverged or are NaN)"
    if math.isfinite(r["rel_diff"]):
        change = f"{_pct(r['rel_diff'])} ({ci} {_pct(r['rel_ci_low'])} to {_pct(r['rel_ci_high'])})"
    else:  # a baseline mean of 0: only the difference has a value
        change = (
            f"difference {r['mean_diff']:+.4g} ({ci} {r['diff_ci_low']:+.4g} to {r['diff_ci_high']:+.4g}), "
            f"relative change undefined ({b}'s mean is 0)"
        )
    return _Comparison(
        float(r["rel_diff"]),
        float(r["diff_ci_high"]) < 0,
        float(r["diff_ci_low"]) > 0,
        f"{a} vs {b}: {change}, win rate {r['win_rate']:.0%}, n = {n_pairs} pairs{dropped}",
    )


def _judge_pair(claim: Claim, cmp: _Comparison) -> tuple[str, str]:
    if claim.value is None:  # plain "less"
        if cmp.significant_below:
            return "reproduced", f"{cmp.text}: lower, significantly"
        return "not reproduced", f"{cmp.text}: {'higher' if cmp.rel > 0 else 'not significantly lower'}"
    sign = math.copysign(1.0, claim.value)
    right = cmp.significant_below if sign < 0 else cmp.significant_above
    claimed = f"paper: {claim.value:+.0%}"
    if not right:
        why = "the other direction" if cmp.rel * sign < 0 else "not significant"
        return "not reproduced", f"{cmp.text}; {claimed}; {why}"
    if cmp.rel * sign >= MAGNITUDE_FRACTION * abs(claim.value):
        return "reproduced", f"{cmp.text}; {claimed}"
    return "partly reproduced", f"{cmp.text}; {claimed}; right direction but under half the claimed size"


def evaluate_claim(claim: Claim, results, timing=None) -> Verdict:
    """The verdict on one claim (see the module docstring for the rule)."""
    return evaluate(Paper(claims=(claim,)), results, timing)[0]


def _evaluate_claim(claim: Claim, res, timing, paired_of) -> Verdict:
    missing = [c for c in claim.controllers if c not in set(res["controller"])]
    if missing:
        return Verdict(claim, "not evaluated", f"not in this run: {', '.join(missing)}")
    if claim.kind != "ordering":
        cmp = _compare(res, timing, claim.metric, claim.controller, claim.baseline, paired_of)
        if isinstance(cmp, _Gap):
            # Too few valid pairs is a measured outcome (nothing to support the claim); a missing file is not.
            return Verdict(claim, "not reproduced" if cmp.measured else "not evaluated", cmp.reason)
        return Verdict(claim, *_judge_pair(claim, cmp))
    holds, notes = [], []
    for a, b in zip(claim.order, claim.order[1:], strict=False):
        cmp = _compare(res, timing, claim.metric, a, b, paired_of)
        if isinstance(cmp, _Gap):
            holds.append(False)
            notes.append(f"{a} < {b}: {cmp.reason}")
            continue
        holds.append(cmp.significant_below)
        mark = "holds" if holds[-1] else ("reversed" if cmp.significant_above else "not significant")
        rel = _pct(cmp.rel) if math.isfinite(cmp.rel) else "relative change undefined"
        notes.append(f"{a} < {b} {mark} ({rel})")
    n = len(holds)
    # The claim is about its first method: without its own step the ordering is not reproduced.
    verdict = "reproduced" if all(holds) else "partly reproduced" if holds[0] else "not reproduced"
    lead = "" if holds[0] else f"; the step of {claim.order[0]}, the method the claim is about, fails"
    return Verdict(claim, verdict, f"{sum(holds)} of {n} steps hold: " + "; ".join(notes) + lead)


def evaluate(paper: Paper, results, timing=None) -> list[Verdict]:
    """Verdicts on every claim of ``paper`` against a results frame (and timing.csv's frame)."""
    res = with_derived(results)
    paired_of = _paired_of(res)
    return [_evaluate_claim(c, res, timing, paired_of) for c in paper.claims]
