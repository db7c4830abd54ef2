"""The paper's figures and claims in a study's ``[paper]`` table: parse, validate, check.

Schema (every key optional except where marked)::

    [paper]
    source = "Table 4"                  # where in the paper
    note = "..."                        # free text shown in the report
    [paper.tables.table4]               # one table per paper table, any id
    title = "Table 4: ..."              # required
    columns = ["rmse_roll_rad", ...]    # required: our metric names (METRICS)
    units = ["deg", ...]                # the unit each column is printed in
    pid = [0.0599, ...]                 # one row per study controller, as printed
    [[paper.claims]]
    text = "..."                        # required: the claim in words
    kind = "relative"                   # required: relative, less or ordering
    metric = "rmse_roll_rad"            # required: one of METRICS
    controller = "do-afmpc"             # relative, less
    baseline = "afmpc"                  # relative, less
    value = -0.22                       # relative (required), less (optional): claimed change
    order = ["do-afmpc", "afmpc"]       # ordering: lowest first

Every metric is lower-is-better. A ``relative`` claim says the mean of
``controller`` is ``value`` (a fraction, -0.22 = 22% lower) away from the
mean of ``baseline``; ``less`` only that it is lower; ``ordering`` that the
means increase along ``order``. The paper's RMSE tables say "deg" but their
values are implausibly small (note 20), so claims are checked as relative
changes and orderings, never against the printed numbers.

The verdict rule (:func:`evaluate`), with 95% paired bootstrap CIs from
:func:`jaxquad.stats.paired` (pairs share the sample):

- ``relative`` (and ``less`` with a ``value``): *reproduced* when the CI of the
  paired mean difference excludes 0 on the claimed side and the point estimate
  of the relative change reaches at least half the claimed magnitude
  (MAGNITUDE_FRACTION); *partly reproduced* when significant on the claimed
  side but smaller; *not reproduced* otherwise (CI includes 0, or the other
  direction).
- ``less`` without a value: *reproduced* when the CI lies below 0, else *not
  reproduced*.
- ``ordering``: each neighbouring pair of ``order`` is a ``less`` claim;
  *reproduced* when all hold, *partly reproduced* when some do, *not
  reproduced* when none does.
- ``us_per_step`` (timing.csv) is one measurement per controller without a CI:
  the comparisons use the numbers themselves, with the same magnitude rule.

A claim on a controller missing from the run (``--controllers``) is *not
evaluated*. Host side: plain Python here; pandas and :mod:`jaxquad.stats`
are imported only by the functions that evaluate.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from jaxquad.study import StudyError
from jaxquad.summary import SUMMARY_METRICS

AXES = ("roll", "pitch", "yaw")
KINDS = ("relative", "less", "ordering")
#: Metrics computed from the per-axis columns (``with_derived``).
DERIVED = {
    "rmse_norm_rad": "sqrt(rmse_roll^2 + rmse_pitch^2 + rmse_yaw^2)",
    "rmse_steady_mean_rad": "mean of the three steady-state RMSEs (Table 6's single column)",
    "max_abs_error_max_rad": "largest per-axis max |error|",
}
#: Per-controller figures from timing.csv rather than results.parquet.
TIMING_METRICS = ("us_per_step",)
METRICS = (
    *SUMMARY_METRICS,
    *(f"time_at_limit_{a}_fraction" for a in AXES),
    *DERIVED,
    *TIMING_METRICS,
)
VERDICTS = ("reproduced", "partly reproduced", "not reproduced", "not evaluated")
CONFIDENCE = 0.95
MAGNITUDE_FRACTION = 0.5
_TABLE_KEYS = ("title", "columns", "units", "note")


@dataclasses.dataclass(frozen=True)
class PaperTable:
    key: str
    title: str
    columns: tuple[str, ...]
    units: tuple[str, ...]
    rows: tuple[tuple[str, tuple[float, ...]], ...]
    note: str = ""


@dataclasses.dataclass(frozen=True)
class Claim:
    text: str
    kind: str
    metric: str
    controller: str | None = None
    baseline: str | None = None
    value: float | None = None
    order: tuple[str, ...] = ()

    @property
    def controllers(self) -> tuple[str, ...]:
        return self.order if self.kind == "ordering" else (self.controller, self.baseline)


@dataclasses.dataclass(frozen=True)
class Paper:
    source: str = ""
    note: str = ""
    tables: tuple[PaperTable, ...] = ()
    claims: tuple[Claim, ...] = ()


@dataclasses.dataclass(frozen=True)
class Verdict:
    claim: Claim
    verdict: str
    reason: str


# ---------------------------------------------------------------------------
# Parsing and validation.


def _str(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise StudyError(f"{key}: must be a non-empty string, got {v!r}")
    return v


def _metric(key: str, v: Any, *, timing: bool) -> str:
    if v not in METRICS:
        raise StudyError(f"{key}: unknown metric {v!r}; allowed: {', '.join(METRICS)}")
    if v in TIMING_METRICS and not timing:
        raise StudyError(f"{key}: {v} comes from timing.csv; the study needs [timing] enabled = true")
    return v


def _controller(key: str, v: Any, controllers: tuple[str, ...]) -> str:
    if v not in controllers:
        raise StudyError(f"{key}: must be one of the study's controllers {', '.join(controllers)}; got {v!r}")
    return v


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StudyError(f"{key}: must be a number, got {v!r}")
    return float(v)


def _parse_table(key: str, t: Any, controllers: tuple[str, ...], timing: bool) -> PaperTable:
    if not isinstance(t, dict):
        raise StudyError(f"{key}: must be a table with title, columns and one row per controller")
    for k in t:
        if k not in _TABLE_KEYS and k not in controllers:
            raise StudyError(
                f"{key}.{k}: unknown key; allowed: {', '.join(_TABLE_KEYS)} or a controller of the study "
                f"({', '.join(controllers)})"
            )
    title = _str(f"{key}.title", t.get("title"))
    cols = t.get("columns")
    if not isinstance(cols, list) or not cols:
        raise StudyError(f"{key}.columns: must be a non-empty list of metric names, got {cols!r}")
    columns = tuple(_metric(f"{key}.columns[{i}]", c, timing=timing) for i, c in enumerate(cols))
    units = t.get("units", [""] * len(columns))
    if (
        not isinstance(units, list)
        or len(units) != len(columns)
        or not all(isinstance(u, str) for u in units)
    ):
        raise StudyError(
            f"{key}.units: must be a list of {len(columns)} strings (one per column), got {units!r}"
        )
    rows = []
    for c in controllers:
        if c not in t:
            continue
        v = t[c]
        if not isinstance(v, list) or len(v) != len(columns):
            raise StudyError(
                f"{key}.{c}: must be a list of {len(columns)} numbers (one per column), got {v!r}"
            )
        rows.append((c, tuple(_number(f"{key}.{c}[{i}]", x) for i, x in enumerate(v))))
    if not rows:
        raise StudyError(f"{key}: no row; give one list per controller, e.g. {controllers[0]} = [...]")
    note = t.get("note", "")
    if not isinstance(note, str):
        raise StudyError(f"{key}.note: must be a string, got {note!r}")
    return PaperTable(
        key=key.rsplit(".", 1)[-1],
        title=title,
        columns=columns,
        units=tuple(units),
        rows=tuple(rows),
        note=note,
    )


def _parse_claim(key: str, t: Any, controllers: tuple[str, ...], timing: bool) -> Claim:
    if not isinstance(t, dict):
        raise StudyError(f"{key}: must be a table ([[paper.claims]]) with text, kind and metric")
    kind = t.get("kind")
    if kind not in KINDS:
        raise StudyError(f"{key}.kind: must be one of {', '.join(KINDS)}; got {kind!r}")
    needs = {
        "relative": ("controller", "baseline", "value"),
        "less": ("controller", "baseline"),
        "ordering": ("order",),
    }
    allowed = ("text", "kind", "metric", *needs[kind], *(("value",) if kind == "less" else ()))
    for k in t:
        if k not in allowed:
            raise StudyError(f"{key}.{k}: unknown key for kind = {kind!r}; allowed: {', '.join(allowed)}")
    for k in ("text", "metric", *needs[kind]):
        if k not in t:
            raise StudyError(
                f"{key}.{k}: missing; kind = {kind!r} needs text, metric, {', '.join(needs[kind])}"
            )
    text = _str(f"{key}.text", t["text"])
    metric = _metric(f"{key}.metric", t["metric"], timing=timing)
    if kind == "ordering":
        order = t["order"]
        if not isinstance(order, list) or len(order) < 2:
            raise StudyError(f"{key}.order: must list at least 2 controllers, lowest first; got {order!r}")
        order = tuple(_controller(f"{key}.order[{i}]", c, controllers) for i, c in enumerate(order))
        if len(set(order)) != len(order):
            raise StudyError(f"{key}.order: names a controller twice: {list(order)}")
        return Claim(text=text, kind=kind, metric=metric, order=order)
    controller = _controller(f"{key}.controller", t["controller"], controllers)
    baseline = _controller(f"{key}.baseline", t["baseline"], controllers)
    if controller == baseline:
        raise StudyError(f"{key}.baseline: must differ from controller ({controller!r})")
    value = None
    if "value" in t:
        value = _number(f"{key}.value", t["value"])
        if not (math.isfinite(value) and value > -1 and value != 0):
            raise StudyError(f"{key}.value: a relative change must be finite, > -1 and != 0; got {value}")
    return Claim(text=text, kind=kind, metric=metric, controller=controller, baseline=baseline, value=value)


def parse_paper(paper: dict, *, controllers: tuple[str, ...], timing: bool = False) -> Paper:
    """Validate a study's ``[paper]`` table; raises :class:`StudyError` naming the key."""
    allowed = ("source", "note", "tables", "claims")
    for k in paper:
        if k not in allowed:
            raise StudyError(f"paper.{k}: unknown key; allowed: {', '.join(allowed)}")
    for k in ("source", "note"):
        if k in paper and not isinstance(paper[k], str):
            raise StudyError(f"paper.{k}: must be a string, got {paper[k]!r}")
    tables = paper.get("tables", {})
    if not isinstance(tables, dict):
        raise StudyError("paper.tables: must be a table of tables, e.g. [paper.tables.table4]")
    claims = paper.get("claims", [])
    if not isinstance(claims, list):
        raise StudyError("paper.claims: must be an array of tables ([[paper.claims]])")
    return Paper(
        source=paper.get("source", ""),
        note=paper.get("note", ""),
        tables=tuple(_parse_table(f"paper.tables.{k}", v, controllers, timing) for k, v in tables.items()),
        claims=tuple(
            _parse_claim(f"paper.claims[{i}]", c, controllers, timing) for i, c in enumerate(claims)
        ),
    )


# ---------------------------------------------------------------------------
# Our figures.


def with_derived(results):
    """``results`` with the DERIVED metric columns added (a copy)."""
    import numpy as np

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
    import pandas as pd

    from jaxquad import stats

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


def _compare(res, timing, metric: str, a: str, b: str) -> _Comparison | str:
    """``a`` against ``b`` on ``metric``; a string says why it cannot be compared."""
    if metric in TIMING_METRICS:
        if timing is None:
            return "timing.csv is missing (the study's [timing] was off or the run predates it)"
        va, vb = _timing_value(timing, a), _timing_value(timing, b)
        if not (math.isfinite(va) and math.isfinite(vb)):
            return f"timing.csv has no us_per_step for {a if not math.isfinite(va) else b}"
        rel = va / vb - 1
        return _Comparison(
            rel,
            va < vb,
            va > vb,
            f"{a} {va:.4g} us vs {b} {vb:.4g} us per step ({rel:+.1%}; one measurement, no CI)",
        )
    from jaxquad import stats

    p = stats.paired(res, metric, baseline=b, confidence=CONFIDENCE)
    p = p[p["controller"] == a]
    if not len(p) or not p["n_pairs"].iloc[0]:
        why = " (NaN: no run settled)" if metric == "settling_time_s" else ""
        return f"no sample where both {a} and {b} have a finite, non-diverged {metric}{why}"
    r = p.iloc[0]
    ci = f"{CONFIDENCE:.0%} CI"
    n_samples = int((res["controller"] == a).sum())
    dropped = "" if int(r["n_pairs"]) == n_samples else f" of {n_samples} (the others diverged or are NaN)"
    return _Comparison(
        float(r["rel_diff"]),
        float(r["diff_ci_high"]) < 0,
        float(r["diff_ci_low"]) > 0,
        f"{a} vs {b}: {r['rel_diff']:+.1%} ({ci} {r['rel_ci_low']:+.1%} to {r['rel_ci_high']:+.1%}), "
        f"win rate {r['win_rate']:.0%}, n = {int(r['n_pairs'])} pairs{dropped}",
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
    missing = [c for c in claim.controllers if c not in set(results["controller"])]
    if missing:
        return Verdict(claim, "not evaluated", f"not in this run: {', '.join(missing)}")
    res = with_derived(results)
    if claim.kind != "ordering":
        cmp = _compare(res, timing, claim.metric, claim.controller, claim.baseline)
        if isinstance(cmp, str):
            # No valid pair is a measured outcome (nothing to support the claim); a missing file is not.
            return Verdict(claim, "not reproduced" if cmp.startswith("no sample") else "not evaluated", cmp)
        return Verdict(claim, *_judge_pair(claim, cmp))
    held, notes = 0, []
    for a, b in zip(claim.order, claim.order[1:], strict=False):
        cmp = _compare(res, timing, claim.metric, a, b)
        if isinstance(cmp, str):
            notes.append(f"{a} < {b}: {cmp}")
            continue
        ok = cmp.significant_below
        held += ok
        mark = "holds" if ok else ("reversed" if cmp.significant_above else "not significant")
        notes.append(f"{a} < {b} {mark} ({cmp.rel:+.1%})")
    n = len(claim.order) - 1
    verdict = "reproduced" if held == n else "partly reproduced" if held else "not reproduced"
    return Verdict(claim, verdict, f"{held} of {n} steps hold: " + "; ".join(notes))


def evaluate(paper: Paper, results, timing=None) -> list[Verdict]:
    """Verdicts on every claim of ``paper`` against a results frame (and timing.csv's frame)."""
    return [evaluate_claim(c, results, timing) for c in paper.claims]
