"""The sections of a failure run's report (``jaxquad failure``): how rare failure is, and where it lies.

Each builder is a function of the run's record (``failure.json``, as
:func:`jaxquad.sweep.failure_folder.load_failure_run` reads it; every number in it may be None, JSON
having no NaN or inf), its evaluations (``evaluations.parquet``: one row per closed loop, the
parameters in physical units, ``g`` and ``failed``) and the parameters' units. The estimate first,
with the failure event and every note of the estimators; the cells of the discrete parameters; subset
simulation's levels; the design points of importance sampling; the failure rate over each parameter's
quartiles and the map of the two parameters that matter most.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from jaxquad.dynamics import AXES
from jaxquad.report import figures as F
from jaxquad.report.document import Figure, Section, Table, Text, fmt, fmt_ci
from jaxquad.study.columns import DERIVED, PER_AXIS, axis_columns
from jaxquad.study.failure import DIVERGED, metric_unit

#: The estimators by their ``method``, as a sentence names them.
METHODS = {
    "subset": "subset simulation",
    "importance": "importance sampling around design points",
    "mc": "plain Monte Carlo",
}
#: The quartiles of a parameter's prior, the columns of the quartile table.
QUARTILES = ("0-25%", "25-50%", "50-75%", "75-100%")


def _number(x) -> float:
    """A record's number as a float: NaN for None (JSON's stand-in for NaN and inf)."""
    return math.nan if x is None else float(x)


def _interval(p, lo, hi) -> str:
    """``p [lo, hi]`` as every table of the report writes it."""
    return fmt_ci(_number(p), _number(lo), _number(hi))


def _cell_label(cell: dict) -> str:
    """A cell by its discrete parameters' values (``input_delay = 2``), "" for the only cell."""
    return ", ".join(
        f"{k} = {fmt(v) if isinstance(v, int | float) else v}" for k, v in cell.get("values", {}).items()
    )


def _labelled(record: dict) -> list[tuple[str, dict]]:
    """Each cell with its label ("" where the run has one cell, which needs none)."""
    cells = record.get("cells", [])
    if len(cells) < 2:
        return [("", c) for c in cells]
    return [(_cell_label(c) or f"cell {i}", c) for i, c in enumerate(cells)]


def _parameter_label(name: str, units: dict[str, str]) -> str:
    """``name [unit]``, ``-`` for a parameter without a unit (as the figures' axes)."""
    return f"{name} [{units.get(name) or '-'}]"


def _condition(c: dict) -> tuple[str, str]:
    """(the condition as the study writes it, what it judges) of one ``[failure]`` condition."""
    metric = c.get("metric", "")
    if metric == DIVERGED:
        return DIVERGED, "the loop left the attitude or yaw-error bound, or its state became non-finite"
    threshold = _number(c.get("threshold"))
    what, factor, unit = F.display(metric)
    if metric_unit(metric) == "rad":
        value = f"{fmt(threshold)} rad ({fmt(threshold * factor)} {unit})"
    else:
        value = f"{fmt(threshold)} {unit}".rstrip()
    if metric in PER_AXIS:
        # The family's label is its axes' less the axis (``max |error| roll``).
        what = F.display(axis_columns(metric)[0])[0].removesuffix(f" {AXES[0]}")
        what += ": the largest of roll, pitch and yaw"
    elif metric in DERIVED:
        what += f": {DERIVED[metric]}"
    return f"{metric} {c.get('op') or '>'} {value}", what


def _notes(record: dict) -> list[str]:
    """Every note of every cell's estimator (fallbacks, spent budgets, incomplete runs, NaN loops),
    each once, named by its cell where there are several."""
    notes = [
        f"{label}: {n}" if label else n
        for label, c in _labelled(record)
        for n in c.get("estimate", {}).get("notes") or []
    ]
    return list(dict.fromkeys(notes))


def _estimates(record: dict) -> list[dict]:
    return [c.get("estimate", {}) for c in record.get("cells", [])]


def _sum(record: dict, key: str) -> int:
    return int(sum(e.get(key) or 0 for e in _estimates(record)))


def _lead(record: dict) -> str:
    """The headline's sentence: the probability, its interval and CoV, and what it took."""
    p, lo, hi = (_number(record.get(k)) for k in ("probability", "ci_low", "ci_high"))
    method = METHODS.get(record.get("method"), str(record.get("method")))
    who = f"{record.get('controller')} on {record.get('study')}"
    wall = fmt(_number(record.get("wall_s")), 3)
    took = f"{method}, {fmt(record.get('evaluations'))} closed loops in {wall} s"
    if p == 0:
        bound = f"its 95% upper bound is {fmt(hi)}" if math.isfinite(hi) else "its interval is unknown"
        return f"P(failure) = 0: no sample of the estimate failed, and {bound} ({who}; {took})."
    if not math.isfinite(p):
        return f"No estimate: P(failure) is undefined ({who}; {took}); the notes below say why."
    ci = f", 95% [{fmt(lo)}, {fmt(hi)}]" if math.isfinite(lo) and math.isfinite(hi) else ""
    cov = _number(record.get("cov"))
    cov_text = fmt(cov, 3) if math.isfinite(cov) else "unknown"
    lead = f"P(failure) = {fmt(p)}{ci}, CoV {cov_text}: {who}, by {took}."
    if _incomplete(record):
        lead += (
            " An upper bound: subset simulation stopped before its threshold reached 0 (the notes say where)."
        )
    return lead


def _incomplete(record: dict) -> list[str]:
    """The cells whose subset simulation stopped before its threshold reached 0 ("the estimate" for
    the only cell)."""
    return [
        label or "the estimate"
        for label, c in _labelled(record)
        if c.get("estimate", {}).get("complete") is False
    ]


def estimate_section(record: dict) -> Section:
    """The headline: the probability with its 95% interval and CoV, the method and what it cost, the
    failure event written out, and every note of the estimators, which a reader must see first."""
    incomplete = _incomplete(record)
    blocks: list = [Text(_lead(record))]
    notes = _notes(record)
    if notes:
        blocks.append(
            Table(
                "Read first: what the estimators report",
                ("note",),
                tuple((n,) for n in notes),
                note="Fallbacks, a spent budget, incomplete subset runs and broken loops: each qualifies the "
                "estimate above.",
                wrap=True,
            )
        )
    methods = sorted({e.get("method") for e in _estimates(record)} - {record.get("method"), None})
    method = METHODS.get(record.get("method"), str(record.get("method")))
    if methods:
        method += (
            f" (the estimate of some cells by {', '.join(METHODS.get(m, m) for m in methods)}: see the notes)"
        )
    cov = _number(record.get("cov"))
    rows = [
        (
            "P(failure), 95% CI",
            _interval(record.get("probability"), record.get("ci_low"), record.get("ci_high")),
        ),
        ("coefficient of variation", fmt(cov, 3) if math.isfinite(cov) else "unknown (no failure seen)"),
        ("controller", str(record.get("controller"))),
        ("study", str(record.get("study"))),
        ("method", method),
        ("closed loops evaluated", fmt(record.get("evaluations"))),
        ("of them differentiated (design-point search)", fmt(_sum(record, "gradient_evaluations"))),
        ("broken loops (NaN g, counted as failures)", fmt(_sum(record, "nan_evaluations"))),
        ("wall time [s]", fmt(_number(record.get("wall_s")), 3)),
        ("cells of the discrete parameters", fmt(len(record.get("cells", [])))),
        (
            "complete",
            "yes"
            if not incomplete
            else "no: an upper bound of P(failure), see the notes"
            if incomplete == ["the estimate"]
            else f"no ({', '.join(incomplete)}): an upper bound of P(failure), see the notes",
        ),
    ]
    blocks.append(
        Table(
            "The estimate",
            ("quantity", "value"),
            tuple(rows),
            note="P(failure): the probability that a closed loop of the study's distribution meets its "
            "failure event. The interval is exact (Clopper-Pearson) for plain Monte Carlo, lognormal from "
            "the estimate and its CoV for subset simulation and importance sampling; over several cells "
            "the estimates are combined by the cells' weights. An incomplete subset simulation (stopped "
            "before its threshold reached 0) estimates an upper bound of P(failure).",
            wrap=True,
        )
    )
    blocks.append(
        Table(
            "The failure event: a loop fails when any of these holds",
            ("condition", "what it judges"),
            tuple(_condition(c) for c in record.get("failure", [])),
            note="The limit state g is the smallest normalised margin over the conditions, (threshold - "
            "value) / threshold; g <= 0 is failure, and a broken loop (NaN g) counts as one.",
            wrap=True,
        )
    )
    return Section("estimate", "How rare is failure", tuple(blocks))


def cells_section(record: dict) -> Section | None:
    """Each cell of the discrete (choice, grid) parameters: its values, weight and own estimate; None
    for a run of one cell."""
    labelled = _labelled(record)
    if len(labelled) < 2:
        return None
    rows = []
    for label, c in labelled:
        e = c.get("estimate", {})
        cov = _number(e.get("cov"))
        rows.append(
            (
                label,
                fmt(_number(c.get("weight"))),
                _interval(e.get("probability"), e.get("ci_low"), e.get("ci_high")),
                fmt(cov, 3) if math.isfinite(cov) else "unknown",
                METHODS.get(e.get("method"), str(e.get("method"))),
                fmt(e.get("evaluations")),
                "yes" if e.get("complete", True) else "no",
            )
        )
    return Section(
        "cells",
        "Per cell of the discrete parameters",
        (
            Table(
                "P(failure | cell)",
                ("cell", "weight", "P(failure | cell) [95% CI]", "CoV", "method", "closed loops", "complete"),
                tuple(rows),
                note="choice and grid parameters are conditioned on: one estimate per combination of their "
                "values, combined as P(failure) = sum of weight x P(failure | cell). A choice's weight is "
                "the cell's probability, a grid's its share of a sweep's samples.",
            ),
        ),
    )


def _levels(record: dict) -> pd.DataFrame:
    """Subset simulation's levels of every cell, with each level's cumulative P(g <= threshold)."""
    frames = []
    for label, c in _labelled(record):
        lv = pd.DataFrame(c.get("estimate", {}).get("levels") or [])
        if lv.empty:
            continue
        lv = lv.astype(
            {
                k: float
                for k in ("threshold", "conditional_probability", "cov", "gamma", "acceptance")
                if k in lv
            }
        )
        lv.insert(0, "cell", label)
        if "run" not in lv:
            lv["run"] = 0
        lv["level"] = lv.groupby("run").cumcount() + 1
        lv["cumulative"] = lv.groupby("run")["conditional_probability"].cumprod()
        frames.append(lv)
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def levels_section(record: dict) -> Section | None:
    """Subset simulation's intermediate levels (a table, and their thresholds against the cumulative
    probability, one line per run); None where no cell ran subset simulation."""
    lv = _levels(record)
    if lv.empty:
        return None
    several = len(record.get("cells", [])) > 1
    rows = tuple(
        (
            *((r.cell,) if several else ()),
            str(int(r.run)),
            str(int(r.level)),
            fmt(r.threshold),
            fmt(r.conditional_probability, 3),
            fmt(r.cumulative, 3),
            fmt(r.cov, 3),
            fmt(r.gamma, 3),
            fmt(r.acceptance, 3),
            fmt(int(r.evaluations)) if np.isfinite(_number(r.evaluations)) else "-",
        )
        for r in lv.itertuples()
    )
    headers = (
        *(("cell",) if several else ()),
        "run",
        "level",
        "threshold b",
        "P(level | previous)",
        "P(g <= b)",
        "CoV",
        "gamma",
        "acceptance",
        "closed loops",
    )
    return Section(
        "levels",
        "Subset simulation's levels",
        (
            Table(
                "Intermediate levels",
                headers,
                rows,
                note="Each level F_i = {g <= b_i} is reached from the previous one's failing samples by "
                "Markov chains (adaptive conditional sampling); b_i is the level's threshold (0 at the last "
                "level, failure itself), P(level | previous) its conditional probability, P(g <= b) the "
                "product so far. CoV: of the level's conditional probability; gamma: Au & Beck's correlation "
                "factor of its chains; acceptance: the chains' acceptance rate (none at the first level, "
                "drawn by plain Monte Carlo). A run that stops before b reaches 0 is incomplete.",
            ),
            Figure(
                "subset-levels",
                "Subset simulation's thresholds",
                "Each level's threshold b against P(g <= b), the product of the conditional probabilities so "
                "far, one line per run (and cell); failure is g <= 0, the dashed line, which a complete run "
                "reaches at its estimate.",
                F.png_bytes(F.subset_levels(lv, _number(record.get("probability")))),
            ),
        ),
    )


def _phi_minus(beta: float) -> float:
    """FORM's Phi(-beta)."""
    return 0.5 * math.erfc(beta / math.sqrt(2)) if math.isfinite(beta) else math.nan


def design_points_section(record: dict, units: dict[str, str]) -> Section | None:
    """The design points of importance sampling (the most likely failure points, g = 0 nearest the
    origin of the standard normal space): each one's parameters in physical units, its reliability
    index beta and g, FORM's Phi(-beta), and the command that runs it again as one closed loop; None
    where no cell has one."""
    params = list(record.get("parameters", []))
    labelled = [(label, c) for label, c in _labelled(record) if c.get("design_points")]
    if not labelled:
        return None
    several = len(record.get("cells", [])) > 1
    rows, commands = [], []
    for label, c in labelled:
        for i, dp in enumerate(c["design_points"]):
            beta = _number(dp.get("beta"))
            values = dp.get("parameters", {})
            sample = dp.get("sample")
            rows.append(
                (
                    *((label,) if several else ()),
                    str(i + 1),
                    *(fmt(_number(values.get(p))) for p in params),
                    fmt(beta),
                    fmt(_number(dp.get("g")), 3),
                    fmt(_phi_minus(beta), 3),
                    "-" if sample is None else str(sample),
                )
            )
            if dp.get("command"):
                commands.append(dp["command"])
    table = Table(
        "Design points",
        (
            *(("cell",) if several else ()),
            "point",
            *(_parameter_label(p, units) for p in params),
            "beta",
            "g",
            "FORM Phi(-beta)",
            "sample",
        ),
        tuple(rows),
        note="A design point is a point of the failure boundary g = 0 nearest the origin of the standard "
        "normal space: the most likely way to fail, found by gradients through the closed loop (improved "
        "HL-RF). beta: its distance from the origin (the reliability index, negative where the nominal loop "
        "fails); FORM's Phi(-beta) is the probability of the half-space beyond its tangent plane, a "
        "first-order estimate that importance sampling around the points corrects. sample: its row of "
        "evaluations.parquet, which the commands below run again as one closed loop.",
    )
    summary = Table(
        "FORM beside importance sampling",
        (
            *(("cell",) if several else ()),
            "FORM Phi(-beta), best point",
            "FORM, series of the points",
            "estimate [95% CI]",
            "effective sample size",
        ),
        tuple(
            (
                *((label,) if several else ()),
                fmt(_number(e.get("form_probability")), 3),
                fmt(_number(e.get("form_series_probability")), 3),
                _interval(e.get("probability"), e.get("ci_low"), e.get("ci_high")),
                fmt(_number(e.get("effective_sample_size")), 3),
            )
            for label, e in ((label, c.get("estimate", {})) for label, c in labelled)
        ),
        note="FORM's series estimate sums Phi(-beta) over the design points (Boole's upper bound of their "
        "half-spaces' union). The effective sample size is Kish's, of the failing samples' weights: a few "
        "dozen or more make the interval trustworthy.",
    )
    blocks: list = [table, summary]
    if commands:
        blocks += [
            Text("Each design point runs again as one closed loop with:"),
            Text("\n".join(commands), mono=True),
        ]
    return Section("design-points", "Design points", tuple(blocks))


def _quartile_rows(record: dict, units: dict[str, str]) -> list[tuple[float, tuple[str, ...]]]:
    """(how much failure hinges on the parameter, the row) of each parameter with quartile rates."""
    rates, edges = record.get("quartile_rates") or {}, record.get("quartile_edges") or {}
    p = _number(record.get("probability"))
    out = []
    for name in record.get("parameters", []):
        r = ([_number(x) for x in rates.get(name) or ()] + [math.nan] * 4)[:4]
        e = ([_number(x) for x in edges.get(name) or ()] + [math.nan] * 5)[:5]
        e[0] = -math.inf if math.isnan(e[0]) else e[0]
        e[-1] = math.inf if math.isnan(e[-1]) else e[-1]
        cells = tuple(f"{fmt(r[q], 3)} ({_edge(e[q])}..{_edge(e[q + 1])})" for q in range(4))
        finite = [x for x in r if math.isfinite(x)]
        ratio = max(finite) / p if finite and p > 0 and math.isfinite(p) else math.nan
        out.append((ratio, (_parameter_label(name, units), *cells, fmt(ratio, 3))))
    return out


def _edge(x: float) -> str:
    if math.isinf(x):
        return "-inf" if x < 0 else "+inf"
    return fmt(x, 3)


def where_section(record: dict, evaluations: pd.DataFrame, units: dict[str, str]) -> Section:
    """Where failure lies: the estimated failure rate within each quartile of every parameter's prior
    (the parameters failure hinges on most first), and a map of the two that matter most with every
    closed loop evaluated, the failing ones and the design points marked."""
    blocks: list = []
    if not record.get("quartile_rates"):
        blocks.append(Text("failure.json records no failure rates per quartile: there is no table of them."))
    else:
        rows = _quartile_rows(record, units)
        rows.sort(key=lambda r: -r[0] if math.isfinite(r[0]) else math.inf)
        blocks.append(
            Table(
                "P(failure | parameter in a quartile of its prior)",
                ("parameter", *(f"{q} (range)" for q in QUARTILES), "highest / P(failure)"),
                tuple(r for _, r in rows),
                note="The estimated probability of failure given that the parameter lies in one quartile of "
                "its prior distribution (its range in physical units beside it); the four average to "
                "P(failure). highest / P(failure): 1 where failure does not depend on the parameter, 4 where "
                "all of it lies in one quartile; the parameters failure hinges on most first.",
            )
        )
    if _number(record.get("probability")) == 0:
        blocks.append(
            Text("No closed loop failed: the rates are 0, and the map shows only where the loops ran.")
        )
    fig = _map(record, evaluations, units)
    if fig is not None:
        blocks.append(fig)
    else:
        blocks.append(
            Text("failure.json names no parameters to map, or evaluations.parquet lacks them: no map.")
        )
    return Section("where", "Where failure lies", tuple(blocks))


#: How each estimator chose the points it evaluated, for the map's caption.
_DRAWN = {
    "subset": "Subset simulation draws its later levels near failure, so the points crowd there and their "
    "density is not the prior's.",
    "importance": "Importance sampling searches for the design points, then draws around them, so the points "
    "crowd there and their density is not the prior's.",
    "mc": "Plain Monte Carlo draws from the prior, so the points' density is the prior's.",
}


def _map(record: dict, evaluations: pd.DataFrame, units: dict[str, str]) -> Figure | None:
    """The map of the record's ``map`` parameters over the evaluated loops (kind ``g``); with one
    parameter, g against it; None where the record names nothing to map or the frame lacks it."""
    params = record.get("parameters", [])
    m = record.get("map") or {}
    if m:
        px, py = m.get("x"), m.get("y")
        what = f"over {px} and {py}, the two parameters failure hinges on most"
    elif len(params) == 1:
        px, py = params[0], "g"
        what = f"by its limit state g against {px}, the one uncertain parameter (g <= 0: failure)"
    else:
        return None
    if not px or not py or px not in evaluations or py not in evaluations:
        return None
    ev = evaluations[evaluations["kind"] == "g"] if "kind" in evaluations else evaluations
    labelled = _labelled(record)
    names = {i: label or str(record.get("controller")) for i, (label, _) in enumerate(labelled)}
    cell = ev["cell"].to_numpy(np.int64) if "cell" in ev else np.zeros(len(ev), np.int64)
    panels = pd.DataFrame(
        {
            "panel": [names.get(int(c), f"cell {c}") for c in cell],
            px: ev[px].to_numpy(float),
            py: ev[py].to_numpy(float),
            "failed": ev["failed"].to_numpy(bool) if "failed" in ev else ~(ev["g"].to_numpy(float) > 0),
        }
    )

    def coordinate(point: dict, name: str) -> float:
        return _number(point.get("g") if name == "g" else point.get("parameters", {}).get(name))

    marks = {
        names[i]: [(coordinate(d, px), coordinate(d, py)) for d in c.get("design_points") or []]
        for i, (_, c) in enumerate(labelled)
    }
    stars = ", design points *" if any(marks.values()) else ""
    caption = f"Every closed loop evaluated {what}; failing loops marked x{stars}. "
    caption += _DRAWN.get(record.get("method"), "")
    figure = F.failure_map(
        panels, list(dict.fromkeys(names.values())), px, py, {"g": "-", **units}, by="panel", marks=marks
    )
    return Figure("failure-map", "Where failure lies", caption.strip(), F.png_bytes(figure))
