"""jaxquad.report of a failure run (``jaxquad failure``): the page built from synthetic folders (subset
simulation and importance sampling, d = 2 and d = 1, several cells, no failure, NaN loops, records
without quartile rates) shows the record's numbers as written and draws its figures; one tiny run of
the estimators end to end, through ``build_report`` and ``jaxquad report``."""

from __future__ import annotations

import html as html_mod
import re
import types

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from jaxquad.report.content import failure_report
from jaxquad.report.document import Figure, Table, Text
from jaxquad.report.html import render_html

PARAMS = ["disturbance_amplitude", "inertia_x"]
FAILURE = [
    {"metric": "diverged", "op": None, "threshold": None},
    {"metric": "max_abs_error_rad", "op": ">", "threshold": 0.16},
]
MANIFEST = {
    "run": "failure",
    "status": "complete",
    "study_name": "hover-rare",
    "settings": {"controller": "pid", "method": "subset", "samples": 500, "seed": 1, "precision": "float64"},
    "sessions": [
        {
            "start": "2026-01-01T00:00:00+0000",
            "end": "2026-01-01T00:00:05+0000",
            "executor": "local",
            "devices": 1,
            "device_kind": "cpu",
            "host": "box",
        }
    ],
    "versions": {"jaxquad": "0.1.0", "jax": "0.10.2"},
    "machine": {"host": "box", "cpu_count": 2},
    "wall_s": 4.3,
}
STUDY_TEXT = 'name = "hover-rare"\n[failure]\nany = ["diverged", "max_abs_error_rad > 0.16"]\n'


def _estimate(method="subset", p=0.003774, lo=0.002216, hi=0.007006, cov=0.3001, **extra) -> dict:
    return {
        "method": method,
        "probability": p,
        "cov": cov,
        "ci_low": lo,
        "ci_high": hi,
        "evaluations": 1400,
        "gradient_evaluations": 0,
        "nan_evaluations": 0,
        "complete": True,
        "runs": 1,
        "levels": [],
        "design_points": None,
        "form_probability": None,
        "form_series_probability": None,
        "effective_sample_size": None,
        "notes": [],
        **extra,
    }


LEVELS = [
    {"run": 0, "threshold": 0.3319, "conditional_probability": 0.1, "evaluations": 500, "cov": 0.134,
     "gamma": 0.0, "acceptance": None},
    {"run": 0, "threshold": 0.23, "conditional_probability": 0.102, "evaluations": 450, "cov": 0.207,
     "gamma": 1.42, "acceptance": 0.58},
    {"run": 0, "threshold": 0.0, "conditional_probability": 0.37, "evaluations": 450, "cov": 0.117,
     "gamma": 3.05, "acceptance": 0.378},
]  # fmt: skip


#: P(failure | quartile) of each parameter, and its prior's quartile edges (open ends as JSON's null).
RATES = ([0.0, 0.0011, 0.0026, 0.0114], [0.0043, 0.0051, 0.0036, 0.0021])
EDGES = ([None, 0.0912, 0.1, 0.1088, None], [0.0232, 0.0261, 0.029, 0.0319, 0.0348])


def _cell(estimate: dict, *, values=None, weight=1.0, design_points=()) -> dict:
    return {
        "values": values or {},
        "weight": weight,
        "estimate": estimate,
        "design_points": list(design_points),
    }


def _record(method="subset", params=PARAMS, cells=None, **extra) -> dict:
    d = len(params)
    record = {
        "study": "hover-rare",
        "controller": "pid",
        "method": method,
        "failure": FAILURE,
        "probability": 0.003774,
        "ci_low": 0.002216,
        "ci_high": 0.007006,
        "cov": 0.3001,
        "evaluations": 1400,
        "wall_s": 4.26,
        "parameters": list(params),
        "map": {"x": params[0], "y": params[1]} if d >= 2 else None,
        "quartile_rates": dict(zip(params, RATES, strict=False)),
        "quartile_edges": dict(zip(params, EDGES, strict=False)),
        "cells": cells if cells is not None else [_cell(_estimate(method, levels=LEVELS))],
    }
    record.update(extra)
    return record


def _evaluations(params=PARAMS, n=300, seed=0, nan=0, cells=1) -> pd.DataFrame:
    """A frame shaped as evaluations.parquet: failure where the first parameter is large."""
    rng = np.random.default_rng(seed)
    u = rng.standard_normal((n, len(params)))
    g = 0.5 - 0.2 * u[:, 0] + 0.01 * u[:, -1]
    g[:nan] = np.nan
    frame = {
        "sample": np.arange(n, dtype=np.int64),
        "call": np.arange(n, dtype=np.int64) // 100,
        "cell": np.arange(n, dtype=np.int64) % cells,
        "kind": ["g"] * n,
        **{f"u_{j}": u[:, j] for j in range(len(params))},
        **{p: 0.1 + 0.013 * u[:, j] for j, p in enumerate(params)},
        "g": g,
        "failed": ~(g > 0),
    }
    return pd.DataFrame(frame)


def _folder(tmp_path, record, evaluations) -> types.SimpleNamespace:
    """What jaxquad.sweep.failure_folder.load_failure_run returns, built by hand."""
    return types.SimpleNamespace(
        path=tmp_path,
        manifest={**MANIFEST, "settings": {**MANIFEST["settings"], "method": record["method"]}},
        record=record,
        evaluations=evaluations,
        study=None,
        study_text=STUDY_TEXT,
    )


def _page(folder):
    """(the Report, its HTML, the HTML's visible text with white space collapsed)."""
    report = failure_report(folder)
    page = render_html(report)
    body = re.sub(r"<(style|script)[^>]*>.*?</\1>", " ", page, flags=re.S)
    text = " ".join(html_mod.unescape(re.sub(r"<[^>]+>", " ", body)).split())
    return report, page, text


def _figures(report) -> dict[str, Figure]:
    return {b.name: b for s in report.sections for b in s.blocks if isinstance(b, Figure)}


def _table(report, title: str) -> Table:
    return next(b for s in report.sections for b in s.blocks if isinstance(b, Table) and b.title == title)


def test_a_subset_run_shows_its_estimate_levels_and_where_failure_lies(tmp_path):
    record = _record()
    record["cells"][0]["estimate"]["notes"] = ["target_cov 0.1 not reached: CoV 0.3 after 1 complete runs"]
    report, page, text = _page(_folder(tmp_path, record, _evaluations()))
    # The headline: P with its interval and CoV as written, the method, the loops and time, the event.
    assert "P(failure) = 0.003774, 95% [0.002216, 0.007006], CoV 0.3: pid on hover-rare" in text
    assert "by subset simulation, 1400 closed loops in 4.26 s" in text
    # The estimator's notes right under the headline, before the details.
    notes = _table(report, "Read first: what the estimators report")
    assert notes.rows == (tuple(record["cells"][0]["estimate"]["notes"]),)
    assert text.index("target_cov 0.1 not reached") < text.index("The estimate")
    assert "max_abs_error_rad > 0.16 rad (9.167 deg)" in text and "diverged" in text
    order = [m.group(1) for m in re.finditer(r'<section id="([\w-]+)"', page)]
    assert order == ["estimate", "levels", "where", "study", "appendix", "provenance"]
    # The levels: each threshold, and P(g <= b), the running product of the conditional probabilities.
    levels = _table(report, "Intermediate levels")
    assert [r[2] for r in levels.rows] == ["0.3319", "0.23", "0"]
    assert [r[4] for r in levels.rows] == ["0.1", "0.0102", "0.00377"]
    # Where failure lies: every quartile's rate with its range, open ends as infinite, the parameter that
    # matters most first; highest / P(failure) = max rate / P.
    quartiles = _table(report, "P(failure | parameter in a quartile of its prior)")
    first = quartiles.rows[0]
    assert first[0] == "disturbance_amplitude [N m]" and first[1] == "0 (-inf..0.0912)"
    assert first[4] == "0.0114 (0.109..+inf)" and first[5] == f"{0.0114 / 0.003774:.3g}"
    assert quartiles.rows[1][0] == "inertia_x [kg m^2]"
    figures = _figures(report)
    assert set(figures) == {"subset-levels", "failure-map"}
    assert all(f.png[:8] == b"\x89PNG\r\n\x1a\n" for f in figures.values())
    # Provenance from the manifest, and the study file as the run folder keeps it.
    assert "1 local cpu device(s) on box" in text and "jaxquad 0.1.0, jax 0.10.2" in text
    assert "max_abs_error_rad &gt; 0.16" in page and "<script" not in page


def test_an_importance_run_lists_its_design_points_and_their_commands(tmp_path):
    points = [
        {"beta": 2.6364, "g": 6.0e-5, "parameters": {"disturbance_amplitude": 0.1343, "inertia_x": 0.029},
         "sample": 508, "command": "jaxquad simulate --run /runs/f --sample 508"},
        {"beta": 3.5, "g": -1e-4, "parameters": {"disturbance_amplitude": 0.1502, "inertia_x": 0.0251},
         "sample": 611, "command": "jaxquad simulate --run /runs/f --sample 611"},
    ]  # fmt: skip
    estimate = _estimate(
        "importance",
        p=0.003952,
        lo=0.002874,
        hi=0.005594,
        cov=0.1711,
        gradient_evaluations=89,
        form_probability=0.00419,
        form_series_probability=0.00442,
        effective_sample_size=27.1,
    )
    record = _record(
        "importance",
        probability=0.003952,
        ci_low=0.002874,
        ci_high=0.005594,
        cov=0.1711,
        evaluations=660,
        cells=[_cell(estimate, design_points=points)],
    )
    report, page, text = _page(_folder(tmp_path, record, _evaluations()))
    assert "P(failure) = 0.003952, 95% [0.002874, 0.005594], CoV 0.171" in text
    table = _table(report, "Design points")
    assert table.headers[1:3] == ("disturbance_amplitude [N m]", "inertia_x [kg m^2]")
    assert [r[1] for r in table.rows] == ["0.1343", "0.1502"] and [r[-1] for r in table.rows] == [
        "508",
        "611",
    ]
    # FORM's Phi(-beta) of each point, against scipy.
    assert [float(r[5]) for r in table.rows] == pytest.approx(
        [float(f"{sps.norm.cdf(-p['beta']):.3g}") for p in points]
    )
    for p in points:
        assert p["command"] in text
    assert "levels" not in {s.id for s in report.sections}
    assert set(_figures(report)) == {"failure-map"}
    assert "27.1" in _table(report, "FORM beside importance sampling").rows[0]


@pytest.mark.parametrize(
    "case",
    ["no failure", "one parameter", "nan loops", "no quartile rates", "incomplete", "undefined"],
)
def test_degenerate_runs_give_a_page_that_says_so(tmp_path, monkeypatch, case):
    params, evaluations = PARAMS, _evaluations()
    record = _record()
    if case == "no failure":
        n = 1000
        high = 1 - 0.025 ** (1 / n)  # the exact interval's upper end with no failure
        record = _record(
            "mc",
            probability=0.0,
            ci_low=0.0,
            ci_high=high,
            cov=None,
            evaluations=n,
            quartile_rates={p: [0.0, 0.0, 0.0, 0.0] for p in PARAMS},
            cells=[_cell(_estimate("mc", 0.0, 0.0, high, None))],
        )
        evaluations = evaluations.assign(g=1.0, failed=False)
    elif case == "one parameter":
        params = PARAMS[:1]
        record, evaluations = _record(params=params), _evaluations(params)
    elif case == "nan loops":
        evaluations = _evaluations(nan=40)
        record["cells"][0]["estimate"]["nan_evaluations"] = 40
    elif case == "no quartile rates":
        record.pop("quartile_rates")
        record["quartile_edges"] = None
        record["map"] = None
    elif case == "incomplete":
        record["cells"][0]["estimate"].update(complete=False, ci_low=0.0)
        record["cells"][0]["estimate"]["notes"] = [
            "subset run 0 spent the budget: the estimate is of P(g <= 0.23), an upper bound of p"
        ]
        record["ci_low"] = 0.0
        record["quartile_rates"]["inertia_x"] = [None, 0.004, None, None]
    elif case == "undefined":
        record.update(
            probability=None, ci_low=None, ci_high=None, cov=None, map={"x": "gone", "y": "inertia_x"}
        )
    from jaxquad.report import figures as F

    drawn = []
    monkeypatch.setattr(
        F, "failure_map", lambda *a, _map=F.failure_map, **k: drawn.append(_map(*a, **k)) or drawn[-1]
    )
    report, page, text = _page(_folder(tmp_path, record, evaluations))
    figures = _figures(report)
    assert all(f.png[:4] == b"\x89PNG" for f in figures.values())
    if case == "no failure":
        assert (
            f"P(failure) = 0: no sample of the estimate failed, and its 95% upper bound is {high:.4g}" in text
        )
        assert "unknown (no failure seen)" in text and "the map shows only where the loops ran" in text
        assert "failure-map" in figures and drawn[0].axes[0].get_title() == "pid: 0 of 300 failed"
    elif case == "one parameter":
        # g against the one parameter: the panel counts the failing loops.
        failed = int(evaluations["failed"].sum())
        assert drawn[0].axes[0].get_ylabel() == "g [-]" and drawn[0].axes[0].get_title().startswith(
            f"pid: {failed} of"
        )
        assert len(_table(report, "P(failure | parameter in a quartile of its prior)").rows) == 1
    elif case == "nan loops":
        assert _table(report, "The estimate").rows[7][1] == "40"
        # A broken loop (NaN g) is drawn as a failure.
        failed = int((~(evaluations["g"] > 0)).sum())
        assert failed > 40 and drawn[0].axes[0].get_title() == f"pid: {failed} of 300 failed"
    elif case == "no quartile rates":
        assert (
            "records no failure rates per quartile" in text
            and "no map" in text
            and not figures.keys() - {"subset-levels"}
        )
    elif case == "incomplete":
        assert "subset run 0 spent the budget" in text
        assert "no: an upper bound of P(failure)" in text and "CoV 0.3: pid on hover-rare" in text
        assert "An upper bound: subset simulation stopped before its threshold reached 0" in text
        row = next(
            r
            for r in _table(report, "P(failure | parameter in a quartile of its prior)").rows
            if "inertia" in r[0]
        )
        assert row[1].startswith("- (") and row[5] == f"{0.004 / 0.003774:.3g}"
    elif case == "undefined":
        assert "No estimate: P(failure) is undefined" in text and "failure-map" not in figures


def test_a_run_over_several_cells_shows_each_cell(tmp_path):
    cells = [
        _cell(
            _estimate(p=p, lo=p / 2, hi=2 * p, levels=LEVELS, notes=[f"note of delay {d}"]),
            values={"input_delay": d},
            weight=0.5,
        )
        for d, p in ((0, 0.001), (2, 0.006548))
    ]
    record = _record(cells=cells)
    report, page, text = _page(_folder(tmp_path, record, _evaluations(cells=2)))
    rows = _table(report, "P(failure | cell)").rows
    assert [r[0] for r in rows] == ["input_delay = 0", "input_delay = 2"]
    assert rows[1][1] == "0.5" and rows[1][2] == "0.006548 [0.003274, 0.0131]"
    assert "input_delay = 2: note of delay 2" in text
    # The levels of both cells, named by their cell.
    assert {r[0] for r in _table(report, "Intermediate levels").rows} == {
        "input_delay = 0",
        "input_delay = 2",
    }
    assert "cells" in {s.id for s in report.sections}
    assert any(isinstance(b, Text) and b.mono for s in report.sections for b in s.blocks)
