"""The [paper] schema (jaxquad.study.paper) is validated with named keys; verdicts
(jaxquad.analysis.claims) on hand-built frames."""

import copy

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from jaxquad.analysis import stats
from jaxquad.analysis.claims import evaluate, evaluate_claim, with_derived
from jaxquad.cli import app
from jaxquad.study import StudyError, load_study, parse_study
from jaxquad.study.paper import Claim, Paper, parse_paper

pytestmark = pytest.mark.quick

AXES = ("roll", "pitch", "yaw")
BASE = {
    "sampler": {"method": "random", "samples": 8, "seed": 1},
    "scenario": {"reference": "tracking", "steps": 20},
    "controllers": {"pid": {"type": "pid"}, "do-afmpc": {"type": "do-afmpc"}},
    "paper": {
        "source": "Table 4",
        "tables": {
            "t4": {
                "title": "Table 4",
                "columns": ["rmse_roll_rad"],
                "units": ["deg"],
                "pid": [0.06],
                "do-afmpc": [0.025],
            }
        },
        "claims": [
            {"text": "ordering", "kind": "ordering", "metric": "rmse_roll_rad", "order": ["do-afmpc", "pid"]},
            {
                "text": "58% lower",
                "kind": "relative",
                "metric": "rmse_roll_rad",
                "controller": "do-afmpc",
                "baseline": "pid",
                "value": -0.58,
            },
        ],
    },
}


def _with(path, value):
    d = copy.deepcopy(BASE)
    t = d
    for k in path[:-1]:
        t = t[k]
    if value is None:
        del t[path[-1]]
    else:
        t[path[-1]] = value
    return d


def test_shipped_paper_studies_parse_their_claims():
    for name, n_claims in (("tracking", 5), ("inertia", 5), ("horizon", 6), ("disturbance", 6)):
        s = load_study(f"studies/paper-{name}.toml")
        p = parse_paper(s.paper, controllers=s.controller_names, timing=s.timing.enabled)
        assert len(p.claims) == n_claims
        for t in p.tables:
            assert all(len(v) == len(t.columns) for _, v in t.rows)
    t4 = parse_paper(
        load_study("studies/paper-tracking.toml").paper, controllers=("pid", "mpc", "afmpc", "do-afmpc")
    )
    assert dict(t4.tables[0].rows)["do-afmpc"] == (0.0251, 0.0242, 0.0332)  # Table 4 as printed


@pytest.mark.parametrize(
    "path, value, key, allowed",
    [
        (("paper", "claims", 1, "metric"), "rmse_rol_rad", "paper.claims[1].metric", "rmse_roll_rad"),
        (("paper", "claims", 0, "kind"), "bigger", "paper.claims[0].kind", "relative, less, ordering"),
        (("paper", "claims", 1, "baseline"), "mpc", "paper.claims[1].baseline", "pid, do-afmpc"),
        (("paper", "claims", 1, "value"), None, "paper.claims[1].value", "missing"),
        (("paper", "claims", 1, "value"), -1.5, "paper.claims[1].value", "> -1"),
        (("paper", "claims", 0, "order"), ["pid", "pid"], "paper.claims[0].order", "twice"),
        (("paper", "claims", 0, "metric"), "us_per_step", "paper.claims[0].metric", "[timing] enabled"),
        (("paper", "tables", "t4", "pid"), [0.1, 0.2], "paper.tables.t4.pid", "1 numbers"),
        (("paper", "tables", "t4", "columns"), ["rmse"], "paper.tables.t4.columns[0]", "rmse_roll_rad"),
        (
            ("paper", "claimed_improvement"),
            {"a": 1},
            "paper.claimed_improvement",
            "source, note, tables, claims",
        ),
    ],
)
def test_bad_paper_tables_name_the_key(path, value, key, allowed):
    with pytest.raises(StudyError) as e:
        parse_study(_with(path, value))
    msg = str(e.value)
    assert msg.startswith(key + ":") and allowed in msg, msg


def test_a_bad_claim_exits_2_before_anything_runs(tmp_path):
    study = tmp_path / "bad.toml"
    study.write_text(
        'name = "bad"\n[controllers.pid]\ntype = "pid"\n[controllers.mpc]\ntype = "mpc"\n'
        '[[paper.claims]]\ntext = "x"\nkind = "less"\nmetric = "rmse"\ncontroller = "pid"\nbaseline = "mpc"\n'
    )
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["sweep", str(study), "--out", str(out), "--no-progress"])
    assert res.exit_code == 2
    assert "paper.claims[0].metric: unknown metric 'rmse'" in res.output
    assert not out.exists()


# ---------------------------------------------------------------------------
# Verdicts on hand-built frames: controller "a" against baseline "b", paired on the sample.


def _frame(values: dict[str, np.ndarray]) -> pd.DataFrame:
    rows = []
    for c, v in values.items():
        df = pd.DataFrame({"controller": c, "sample": np.arange(len(v)), "diverged": False})
        for a in AXES:
            for stem in ("rmse", "rmse_steady", "max_abs_error"):
                df[f"{stem}_{a}_rad"] = v
        rows.append(df)
    return pd.concat(rows, ignore_index=True)


@pytest.fixture
def base_values():
    return 1.0 + 0.1 * np.random.default_rng(0).standard_normal(200)


def _relative(value=-0.22):
    return Claim(text="t", kind="relative", metric="rmse_roll_rad", controller="a", baseline="b", value=value)


def test_reproduced_partly_and_not(base_values):
    b = base_values
    noise = 0.01 * np.random.default_rng(1).standard_normal(len(b))
    cases = {
        "reproduced": b * 0.75 + noise,
        "partly reproduced": b * 0.95 + noise,
        "not reproduced": b * 1.10 + noise,
    }
    for expected, a in cases.items():
        v = evaluate_claim(_relative(), _frame({"a": a, "b": b}))
        assert v.verdict == expected, v.reason
        # The reason quotes our figure: the relative change of the means, computed here independently.
        assert f"{a.mean() / b.mean() - 1:+.1%}" in v.reason and "95% CI" in v.reason
    # No real difference: the CI covers 0.
    same = b + 0.05 * np.random.default_rng(2).standard_normal(len(b))
    v = evaluate_claim(_relative(), _frame({"a": same, "b": b}))
    assert v.verdict == "not reproduced" and "not significant" in v.reason
    # A claimed increase is judged the other way round.
    assert evaluate_claim(_relative(+0.2), _frame({"a": b * 1.3, "b": b})).verdict == "reproduced"


def test_less_ordering_and_missing(base_values):
    b = base_values
    less = Claim(text="t", kind="less", metric="rmse_norm_rad", controller="a", baseline="b")
    assert evaluate_claim(less, _frame({"a": b * 0.99, "b": b})).verdict == "reproduced"
    assert evaluate_claim(less, _frame({"a": b * 1.01, "b": b})).verdict == "not reproduced"
    order = Claim(text="t", kind="ordering", metric="rmse_roll_rad", order=("a", "b", "c"))
    frames = {"a": b * 0.8, "b": b, "c": b * 1.2}
    assert evaluate_claim(order, _frame(frames)).verdict == "reproduced"
    # The first pair (the claim's own method) holds, a later one is reversed: partly.
    v = evaluate_claim(order, _frame({**frames, "c": b * 0.9}))
    assert v.verdict == "partly reproduced" and "1 of 2 steps hold" in v.reason and "reversed" in v.reason
    # The first pair reversed: not reproduced, even though the other pair holds (the paper-inertia case:
    # DO-AFMPC above AFMPC while AFMPC < MPC holds).
    v = evaluate_claim(order, _frame({"a": b * 1.05, "b": b, "c": b * 1.2}))
    assert v.verdict == "not reproduced" and "1 of 2 steps hold" in v.reason
    assert "the step of a, the method the claim is about, fails" in v.reason
    assert evaluate_claim(order, _frame({"a": b * 1.2, "b": b, "c": b * 0.8})).verdict == "not reproduced"
    assert evaluate_claim(order, _frame({"a": b, "b": b})).verdict == "not evaluated"


def test_settling_time_never_settled_is_not_reproduced(base_values):
    df = _frame({"a": base_values, "b": base_values}).assign(settling_time_s=np.nan)
    claim = Claim(text="t", kind="less", metric="settling_time_s", controller="a", baseline="b")
    v = evaluate_claim(claim, df)
    assert v.verdict == "not reproduced" and "no run settled" in v.reason


def test_timing_claims_use_the_measured_numbers(base_values):
    df = _frame({"a": base_values, "b": base_values})
    timing = pd.DataFrame({"controller": ["a", "b"], "us_per_step": [40.0, 100.0]})
    claim = Claim(text="t", kind="relative", metric="us_per_step", controller="a", baseline="b", value=-0.52)
    v = evaluate_claim(claim, df, timing)
    assert v.verdict == "reproduced" and "-60.0%" in v.reason and "no CI" in v.reason
    v = evaluate_claim(claim, df, timing.assign(us_per_step=[90.0, 100.0]))
    assert v.verdict == "partly reproduced"
    assert evaluate_claim(claim, df, None).verdict == "not evaluated"


def test_derived_metrics():
    df = with_derived(_frame({"a": np.array([3.0, 4.0])}))
    np.testing.assert_allclose(df["rmse_norm_rad"], np.sqrt(3) * np.array([3.0, 4.0]))
    np.testing.assert_allclose(df["rmse_steady_mean_rad"], [3.0, 4.0])


def test_a_papers_claims_share_their_paired_comparisons(base_values, monkeypatch):
    """``evaluate`` computes each (metric, baseline) comparison once for all the claims of a paper,
    and its verdicts are those of each claim evaluated on its own."""
    b = base_values
    frame = _frame({"a": b * 0.8, "b": b, "c": b * 1.2})
    claims = (
        _relative(),
        Claim(text="t", kind="less", metric="rmse_roll_rad", controller="c", baseline="b"),
        Claim(text="t", kind="ordering", metric="rmse_roll_rad", order=("a", "b", "c")),
        Claim(text="t", kind="less", metric="rmse_norm_rad", controller="a", baseline="b"),
    )
    alone = [evaluate_claim(c, frame) for c in claims]
    calls = []
    paired = stats.paired

    def counted(res, metric, **kw):
        calls.append((metric, kw["baseline"]))
        return paired(res, metric, **kw)

    monkeypatch.setattr(stats, "paired", counted)
    shared = evaluate(Paper(claims=claims), frame)
    assert [(v.verdict, v.reason) for v in shared] == [(v.verdict, v.reason) for v in alone]
    # rmse_roll_rad against b (four comparisons), against c (one), rmse_norm_rad against b.
    assert sorted(calls) == [("rmse_norm_rad", "b"), ("rmse_roll_rad", "b"), ("rmse_roll_rad", "c")]
