"""The paper's open readings: which controllers each can change, the study variant it makes, a
readings run on the same samples (and its base when the design is not prefix-stable), the paired
effects against a computation by hand, and the verdicts a reading flips."""

import json

import numpy as np
import pytest
from test_claims import _frame

from jaxquad.analysis import reading_effects
from jaxquad.analysis.claims import evaluate
from jaxquad.study import StudyError, parse_study
from jaxquad.study.paper import Claim, Paper
from jaxquad.study.readings import READINGS, affected, reading, variant
from jaxquad.sweep import run_sweep
from jaxquad.sweep.reading_runs import read_readings, run_readings

pytestmark = pytest.mark.quick

STUDY = {
    "sampler": {"method": "lhs", "samples": 12, "seed": 4},
    "scenario": {"reference": "hover", "steps": 20, "disturbance": {"amplitude": 0.1}},
    "controllers": {
        "p": {"type": "pid"},
        "a": {"type": "afmpc"},
        "d": {"type": "do-afmpc"},
        "fixed": {"type": "do-afmpc", "adaptive": False, "np_init": 10, "np_min": 10},
        "late": {"type": "do-afmpc", "horizon_update": "after-solve"},
    },
    "uncertain": {"inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}},
}


PID_STUDY = """
[sampler]
method = "lhs"
samples = 12
seed = 4
[scenario]
reference = "hover"
steps = 20
disturbance.amplitude = 0.1
[controllers.p]
type = "pid"
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[readings]
samples = 8
"""


def test_each_reading_changes_the_controllers_it_can():
    s = parse_study(STUDY)
    changed = {r.key: affected(s, r) for r in READINGS}
    assert changed["horizon_update"] == ("a", "d")  # adaptive, not already after-solve
    assert changed["input_weight"] == changed["constraints"] == ("d", "fixed", "late")  # an observer
    assert changed["previous_input"] == changed["limits"] == ("p", "a", "d", "fixed", "late")
    assert changed["disturbance_step"] == ("p", "a", "d", "fixed", "late")  # a disturbance to hold
    still = parse_study({**STUDY, "scenario": {"reference": "hover", "disturbance": {"amplitude": 0.0}}})
    assert affected(still, reading("disturbance_step")) == ()
    v = variant(s, reading("horizon_update"))
    assert v.controller("d").option_dict["horizon_update"] == "after-solve"
    assert "horizon_update" not in v.controller("p").option_dict and v.digest() != s.digest()
    assert variant(s, reading("disturbance_step")).scenario.disturbance_step == "held"


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"controllers": {"d": {"type": "do-afmpc", "horizon_update": "later"}}},
         "controllers.d.horizon_update: must be one of before-solve, after-solve; got 'later'"),
        ({"controllers": {"p": {"type": "pid", "input_weight": "applied"}}},
         "controllers.p.input_weight: unknown key"),
        ({"scenario": {"disturbance_step": "midpoint"}},
         "scenario.disturbance_step: must be one of continuous, held"),
        ({"readings": {"samples": 13}}, "readings.samples: must be <= 12"),
        ({"readings": {"names": ["order"]}}, "readings.names: must be a non-empty list of horizon_update"),
    ],
)  # fmt: skip
def test_bad_readings_name_their_key(change, needle):
    with pytest.raises(StudyError) as e:
        parse_study({**STUDY, **change})
    assert needle in str(e.value)


def test_effects_are_the_paired_change_of_the_mean(rng):
    base = _frame({"d": 1 + 0.1 * rng.standard_normal(50), "p": np.ones(50)})
    under = _frame({"d": base.loc[base.controller == "d", "rmse_roll_rad"].to_numpy() * 1.1})
    eff = reading_effects.effects(base, under, ["rmse_roll_rad"]).iloc[0]
    by_hand = under["rmse_roll_rad"].mean() / base.loc[base.controller == "d", "rmse_roll_rad"].mean() - 1
    assert eff["controller"] == "d" and eff["rel_diff"] == pytest.approx(by_hand, rel=1e-12)
    assert eff["rel_ci_low"] == pytest.approx(0.1, abs=1e-9) and eff["rel_ci_high"] == pytest.approx(
        0.1, abs=1e-9
    )


def test_a_reading_that_reverses_a_pair_flips_its_verdict(rng):
    b = 1 + 0.05 * rng.standard_normal(100)
    base = _frame({"d": 0.8 * b, "p": b})
    claim = Claim(text="d below p", kind="less", metric="rmse_roll_rad", controller="d", baseline="p")
    paper = Paper(claims=(claim,))
    assert reading_effects.flipped(paper, base, _frame({"d": 0.9 * b})) == []  # still below
    ((before, after),) = reading_effects.flipped(paper, base, _frame({"d": 1.2 * b}))
    assert (before.verdict, after.verdict) == ("reproduced", "not reproduced")
    # The base's verdicts computed once for several readings (as the report does) give the same flips.
    known = evaluate(paper, base)
    assert reading_effects.flipped(paper, base, _frame({"d": 1.2 * b}), before=known) == [(before, after)]


def test_readings_of_a_sweep_run_on_the_same_samples(tmp_path):
    # PID alone (compiles fast): previous_input, disturbance_step and limits change it. An LHS design is
    # not prefix-stable, so the base is a sweep of the readings' samples under the default readings.
    path = tmp_path / "study.toml"
    path.write_text(PID_STUDY)
    out = tmp_path / "run"
    full = run_sweep(path, out=out, devices=1, progress=False).results
    runs = run_readings(out, devices=1, progress=False)
    assert [r.reading for r in runs] == ["default", "previous_input", "disturbance_step", "limits"]
    index, base, under = read_readings(out)
    assert index["base"] == "readings/default" and len(base) == 8 and set(under) == {
        "previous_input", "disturbance_step", "limits"
    }  # fmt: skip
    # The base is not the first 8 rows of the 12-sample LHS sweep, but the same 8 samples everywhere.
    assert not np.array_equal(base["inertia_x"], full["inertia_x"][:8])
    for df in under.values():
        np.testing.assert_array_equal(df["inertia_x"], base["inertia_x"])
    held = under["disturbance_step"]["rmse_roll_rad"].to_numpy()
    assert not np.array_equal(held, base["rmse_roll_rad"].to_numpy())  # holding d over a sample changes it
    assert json.loads((out / "readings" / "index.json").read_text())["samples"] == 8
    again = run_readings(out, devices=1, progress=False)  # done already: verified and kept
    assert [r.reading for r in again] == [r.reading for r in runs]
