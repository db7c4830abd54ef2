"""The paper's figures and claims in a study's ``[paper]`` table: the schema, validated with the study.

Schema (every key optional except where marked)::

    [paper]
    source = "Table 4"                  # where in the paper
    note = "..."                        # free text shown in the report
    [paper.tables.table4]               # one table per paper table, any id
    title = "Table 4: ..."              # required
    columns = ["rmse_roll_rad", ...]    # required: our metric names (jaxquad.study.columns.METRICS)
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

How a claim is judged against a sweep's results is :mod:`jaxquad.analysis.claims`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from jaxquad.study.columns import METRICS, TIMING_METRICS
from jaxquad.study.errors import StudyError

KINDS = ("relative", "less", "ordering")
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


# ---------------------------------------------------------------------------
# Parsing and validation.


def _str(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v:
        raise StudyError(key, f"must be a non-empty string, got {v!r}")
    return v


def _metric(key: str, v: Any, *, timing: bool) -> str:
    if v not in METRICS:
        raise StudyError(key, f"unknown metric {v!r}; allowed: {', '.join(METRICS)}")
    if v in TIMING_METRICS and not timing:
        raise StudyError(key, f"{v} comes from timing.csv; the study needs [timing] enabled = true")
    return v


def _controller(key: str, v: Any, controllers: tuple[str, ...]) -> str:
    if v not in controllers:
        raise StudyError(key, f"must be one of the study's controllers {', '.join(controllers)}; got {v!r}")
    return v


def _number(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise StudyError(key, f"must be a number, got {v!r}")
    return float(v)


def _parse_table(key: str, t: Any, controllers: tuple[str, ...], timing: bool) -> PaperTable:
    if not isinstance(t, dict):
        raise StudyError(key, "must be a table with title, columns and one row per controller")
    for k in t:
        if k not in _TABLE_KEYS and k not in controllers:
            raise StudyError(
                f"{key}.{k}",
                f"unknown key; allowed: {', '.join(_TABLE_KEYS)} or a controller of the study "
                f"({', '.join(controllers)})",
            )
    title = _str(f"{key}.title", t.get("title"))
    cols = t.get("columns")
    if not isinstance(cols, list) or not cols:
        raise StudyError(f"{key}.columns", f"must be a non-empty list of metric names, got {cols!r}")
    columns = tuple(_metric(f"{key}.columns[{i}]", c, timing=timing) for i, c in enumerate(cols))
    units = t.get("units", [""] * len(columns))
    if (
        not isinstance(units, list)
        or len(units) != len(columns)
        or not all(isinstance(u, str) for u in units)
    ):
        raise StudyError(
            f"{key}.units", f"must be a list of {len(columns)} strings (one per column), got {units!r}"
        )
    rows = []
    for c in controllers:
        if c not in t:
            continue
        v = t[c]
        if not isinstance(v, list) or len(v) != len(columns):
            raise StudyError(
                f"{key}.{c}", f"must be a list of {len(columns)} numbers (one per column), got {v!r}"
            )
        rows.append((c, tuple(_number(f"{key}.{c}[{i}]", x) for i, x in enumerate(v))))
    if not rows:
        raise StudyError(key, f"no row; give one list per controller, e.g. {controllers[0]} = [...]")
    note = t.get("note", "")
    if not isinstance(note, str):
        raise StudyError(f"{key}.note", f"must be a string, got {note!r}")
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
        raise StudyError(key, "must be a table ([[paper.claims]]) with text, kind and metric")
    kind = t.get("kind")
    if kind not in KINDS:
        raise StudyError(f"{key}.kind", f"must be one of {', '.join(KINDS)}; got {kind!r}")
    needs = {
        "relative": ("controller", "baseline", "value"),
        "less": ("controller", "baseline"),
        "ordering": ("order",),
    }
    allowed = ("text", "kind", "metric", *needs[kind], *(("value",) if kind == "less" else ()))
    for k in t:
        if k not in allowed:
            raise StudyError(f"{key}.{k}", f"unknown key for kind = {kind!r}; allowed: {', '.join(allowed)}")
    for k in ("text", "metric", *needs[kind]):
        if k not in t:
            raise StudyError(
                f"{key}.{k}", f"missing; kind = {kind!r} needs text, metric, {', '.join(needs[kind])}"
            )
    text = _str(f"{key}.text", t["text"])
    metric = _metric(f"{key}.metric", t["metric"], timing=timing)
    if kind == "ordering":
        order = t["order"]
        if not isinstance(order, list) or len(order) < 2:
            raise StudyError(f"{key}.order", f"must list at least 2 controllers, lowest first; got {order!r}")
        order = tuple(_controller(f"{key}.order[{i}]", c, controllers) for i, c in enumerate(order))
        if len(set(order)) != len(order):
            raise StudyError(f"{key}.order", f"names a controller twice: {list(order)}")
        return Claim(text=text, kind=kind, metric=metric, order=order)
    controller = _controller(f"{key}.controller", t["controller"], controllers)
    baseline = _controller(f"{key}.baseline", t["baseline"], controllers)
    if controller == baseline:
        raise StudyError(f"{key}.baseline", f"must differ from controller ({controller!r})")
    value = None
    if "value" in t:
        value = _number(f"{key}.value", t["value"])
        if not (math.isfinite(value) and value > -1 and value != 0):
            raise StudyError(f"{key}.value", f"a relative change must be finite, > -1 and != 0; got {value}")
    return Claim(text=text, kind=kind, metric=metric, controller=controller, baseline=baseline, value=value)


def parse_paper(paper: dict, *, controllers: tuple[str, ...], timing: bool = False) -> Paper:
    """Validate a study's ``[paper]`` table; raises :class:`StudyError` naming the key."""
    allowed = ("source", "note", "tables", "claims")
    for k in paper:
        if k not in allowed:
            raise StudyError(f"paper.{k}", f"unknown key; allowed: {', '.join(allowed)}")
    for k in ("source", "note"):
        if k in paper and not isinstance(paper[k], str):
            raise StudyError(f"paper.{k}", f"must be a string, got {paper[k]!r}")
    tables = paper.get("tables", {})
    if not isinstance(tables, dict):
        raise StudyError("paper.tables", "must be a table of tables, e.g. [paper.tables.table4]")
    claims = paper.get("claims", [])
    if not isinstance(claims, list):
        raise StudyError("paper.claims", "must be an array of tables ([[paper.claims]])")
    return Paper(
        source=paper.get("source", ""),
        note=paper.get("note", ""),
        tables=tuple(_parse_table(f"paper.tables.{k}", v, controllers, timing) for k, v in tables.items()),
        claims=tuple(
            _parse_claim(f"paper.claims[{i}]", c, controllers, timing) for i, c in enumerate(claims)
        ),
    )
