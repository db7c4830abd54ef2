"""Gain tuning, worst-case search, their objectives and the truncated gradient.

References: numpy for the risk measures; an independent re-simulation (the plain unbatched loop) for
every cost the searches report; the study file parser for the tuned controller they write.
"""

import json
import re
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import traced
from typer.testing import CliRunner

from jaxquad._pytree import replace
from jaxquad.cli import app
from jaxquad.controllers import make_controller
from jaxquad.errors import TuningError
from jaxquad.objective import DIVERGED_COST, chatter_bound, cost, risk, tracking_cost
from jaxquad.report import build_report
from jaxquad.scenario import paper_scenario
from jaxquad.search import tune as tn
from jaxquad.search import worstcase as wc
from jaxquad.simulate import plant, simulate
from jaxquad.study import StudyError, load_study
from jaxquad.sweep import loop_inputs, precision, run_sweep

PID_STUDY = """
name = "tune-pid"
precision = "float32"
[sampler]
method = "sobol"
samples = 8
seed = 3
[scenario]
reference = "tracking"
steps = 40
[controllers.pid]
type = "pid"
# 0.7 x the default pole-placement gains (README, PID): slower, with a larger tracking error.
kp = [0.1827, 0.1827, 0.3465]
ki = [0.137, 0.137, 0.26]
kd = [0.1218, 0.1218, 0.231]
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[uncertain.inertia_z]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
"""

DISTURBANCE_STUDY = """
name = "wc-disturbance"
precision = "float32"
[sampler]
method = "random"
samples = 16
seed = 5
[scenario]
reference = "hover"
steps = 40
[scenario.disturbance]
amplitude = 0.05
frequency_hz = 0.1
[controllers.mpc]
type = "mpc"
[uncertain.disturbance_amplitude]
dist = "uniform"
low = 0.5
high = 1.5
relative = true
[uncertain.x0_roll]
dist = "normal"
mean = 0.0
std = 0.02
"""


def test_risk_measures_match_numpy_and_have_the_expected_gradients():
    costs = np.random.default_rng(0).exponential(size=40)
    assert float(risk(jnp.asarray(costs), "mean")) == pytest.approx(costs.mean(), rel=1e-6)
    assert float(risk(jnp.asarray(costs), "p95")) == pytest.approx(np.quantile(costs, 0.95), rel=1e-6)
    top = np.sort(costs)[-2:]  # ceil(0.05 * 40) = 2 worst
    assert float(risk(jnp.asarray(costs), "cvar")) == pytest.approx(top.mean(), rel=1e-6)
    grad = np.asarray(jax.grad(lambda c: risk(c, "cvar"))(jnp.asarray(costs)))
    expected = np.where(np.isin(costs, top), 0.5, 0.0)
    np.testing.assert_allclose(grad, expected)
    with pytest.raises(ValueError, match="mean, p95, cvar"):
        risk(jnp.asarray(costs), "median")


def test_tracking_cost_penalises_divergence():
    ctrl = make_controller("pid")
    scen = paper_scenario("tracking", steps=20)
    good = simulate(ctrl, scen, plant([0.029, 0.029, 0.055])).metrics
    bad = simulate(ctrl, scen, plant([0.029, 1e-5, 0.055])).metrics  # absurd pitch inertia
    assert bool(bad.diverged) and not bool(good.diverged)
    assert float(tracking_cost(bad)) == DIVERGED_COST
    assert float(tracking_cost(good)) == pytest.approx(float(jnp.sum(good.rmse_rad**2)))


def test_the_chatter_term_adds_its_weighted_squares_and_keeps_the_penalty_above():
    rng = np.random.default_rng(2)
    rmse, chatter = rng.uniform(0, 0.3, (6, 3)), rng.uniform(0, 2, (6, 3))
    diverged = np.array([False, True, False, False, True, False])
    du_max, dt = np.array([0.709, 0.709, 0.2]), 0.2
    bound = float(chatter_bound(jnp.asarray(du_max), jnp.asarray(dt)))
    assert bound == pytest.approx(np.sum((du_max / dt) ** 2), rel=1e-15)
    # No weight: the tracking cost, bit for bit, whatever chatter is given.
    plain = cost(jnp.asarray(rmse), jnp.asarray(diverged))
    np.testing.assert_array_equal(
        plain, cost(jnp.asarray(rmse), jnp.asarray(diverged), chatter_nmps=jnp.asarray(chatter))
    )
    w = 0.05

    def weighted(c):
        return cost(jnp.asarray(rmse), jnp.asarray(diverged), chatter_nmps=c, chatter_weight=w, bound=bound)

    expected = np.where(diverged, DIVERGED_COST + w * bound, (rmse**2).sum(-1) + w * (chatter**2).sum(-1))
    np.testing.assert_allclose(weighted(jnp.asarray(chatter)), expected, rtol=1e-14)
    grad = jax.grad(lambda c: jnp.sum(weighted(c)))(jnp.asarray(chatter))
    np.testing.assert_allclose(grad, np.where(diverged[:, None], 0.0, 2 * w * chatter), rtol=1e-14)
    # Any input within its rate limit chatters less than the bound, so a diverged run costs more.
    moves = rng.uniform(-1, 1, (1000, 3)) * du_max
    assert np.sum((np.abs(moves).sum(0) / (1000 * dt)) ** 2) < bound


@pytest.mark.slow
def test_gradient_window_keeps_values_and_is_exact_when_longer_than_the_run():
    # The window is simulate's, the same for every controller: PID (its integral carries the state
    # across the windows) compiles in a fraction of an MPC's time.
    ctrl = make_controller("pid")
    scen = paper_scenario("tracking", steps=20)
    pl = plant([0.03, 0.028, 0.055])

    def cost(kp, window):
        run = simulate(replace(ctrl, kp=kp), scen, pl, gradient_window=window)
        return jnp.sum(run.metrics.rmse_rad**2)

    full = jax.grad(lambda kp: cost(kp, None))(ctrl.kp)
    long = jax.grad(lambda kp: cost(kp, 20))(ctrl.kp)
    short_value, short = jax.value_and_grad(lambda kp: cost(kp, 5))(ctrl.kp)
    np.testing.assert_array_equal(full, long)
    assert float(short_value) == pytest.approx(float(cost(ctrl.kp, None)), rel=1e-12)  # other program
    assert not np.allclose(short, full)  # truncation changes the derivative, not the value


def write(tmp_path, text, name="study.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.slow
def test_tuning_lowers_the_held_out_objective_without_recompiling(tmp_path):
    path = write(tmp_path, PID_STUDY)
    run_sweep(path, out=tmp_path / "run", progress=False)  # tuning kept in a run folder: reported
    with traced() as traces:
        r = tn.run_tune(
            path,
            train_samples=8,
            test_samples=16,
            steps=12,
            learning_rate=0.15,
            out=tmp_path / "run" / "tuning",
            progress=False,
        )
    assert traces["loss"] == 1  # one trace of value_and_grad(loss) for all 13 evaluations
    # Deliberately weak gains: the held-out objective (new plants, another seed) must fall clearly.
    assert r.heldout_objective_after < 0.8 * r.heldout_objective_before
    assert r.curve["objective"].iloc[-1] < r.curve["objective"].iloc[0]
    assert all(np.all(v > 0) for v in r.after.values())
    summary = json.loads((r.out / "summary.json").read_text())
    assert summary["test_seed"] == summary["seed"] + 1 == 4
    # The tuned study loads, under its own name, and its tuned controller carries the tuned gains.
    tuned = load_study(r.out / "tuned-study.toml")
    assert tuned.controller_names == ("pid", "pid-tuned") and tuned.name == "tune-pid-tuned"
    opts = tuned.controller("pid-tuned").option_dict
    np.testing.assert_allclose(opts["kp"], r.after["kp"], rtol=1e-12)
    # The held-out sweep is an ordinary run folder with both controllers on the same samples.
    held = r.heldout
    assert sorted(held.controller.unique()) == ["pid", "pid-tuned"] and len(held) == 32
    assert (r.out / "learning-curve.png").stat().st_size > 10_000
    paths = build_report(tmp_path / "run")
    text = re.sub(r"<[^>]+>", "", paths["html"].read_text())  # what the page shows
    assert "Gain tuning of pid" in text and "held-out batch" in text
    assert paths["figure:tuning-learning-curve"].stat().st_size > 10_000


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"params": ["q"]}, "params: 'q' cannot be tuned on pid (pid); allowed: kp, ki, kd"),
        ({"objective": "median"}, "objective: must be one of mean, p95, cvar"),
        ({"controller": "lqr"}, "controller: 'lqr' is not in the study; allowed: pid"),
        ({"seed": 2, "test_seed": 2}, "test_seed: must differ from seed"),
        ({"learning_rate": -1.0}, "learning_rate: must be a positive number"),
        ({"train_samples": 1}, "train_samples: must be >= 2"),
        ({"chatter_weight": -1.0}, "chatter_weight: must be >= 0, got -1.0"),
    ],
)
def test_tune_rejects_bad_options_before_writing(tmp_path, kwargs, message):
    path = write(tmp_path, PID_STUDY)
    with pytest.raises(StudyError, match=message.replace("(", r"\(").replace(")", r"\)")):
        tn.run_tune(path, out=tmp_path / "t", progress=False, **kwargs)
    assert not (tmp_path / "t").exists()


def test_cli_tune_and_worst_case_exit_2_on_bad_options(tmp_path):
    path = write(tmp_path, PID_STUDY)
    runner = CliRunner()
    res = runner.invoke(app, ["tune", str(path), "--params", "zeta", "--out", str(tmp_path / "t")])
    assert res.exit_code == 2 and "--params: 'zeta'" in res.output and "allowed: kp, ki, kd" in res.output
    assert not (tmp_path / "t").exists()
    res = runner.invoke(app, ["tune", str(path), "--test-seed", "3", "--out", str(tmp_path / "t")])
    assert res.exit_code == 2 and "--test-seed: must differ from seed" in res.output
    res = runner.invoke(app, ["worst-case", str(path), "--starts", "0", "--out", str(tmp_path / "w")])
    assert res.exit_code == 2 and "--starts: must be >= 1" in res.output and not (tmp_path / "w").exists()


def test_search_box_follows_the_distributions(tmp_path):
    study = load_study(write(tmp_path, DISTURBANCE_STUDY))
    box = wc.search_box(study)
    assert box["disturbance_amplitude"] == pytest.approx((0.025, 0.075))
    assert box["x0_roll"] == pytest.approx((-0.06, 0.06))  # normal: mean +- 3 std


@pytest.mark.slow
def test_worst_case_search_beats_its_starts(tmp_path):
    path = write(tmp_path, DISTURBANCE_STUDY)
    out = tmp_path / "run" / "worst-case"  # as kept in a run folder, which the report shows
    with traced() as traces:
        r = wc.run_worst_case(path, starts=2, steps=10, learning_rate=0.1, out=out, progress=False)
    # One program gives each step's per-start costs and their gradient, traced once for all 10
    # steps; no forward program of its own.
    assert traces["total"] == 1 and traces["costs"] == 0
    cases = r.cases
    # Its costs are each start's own J: at step 0 (the start points) those of the unbatched loop, which
    # on this smooth hover case agree to float32 rounding (measured 1.3e-6 relative).
    first = r.curve[r.curve["step"] == 0].set_index("start")["cost"]
    np.testing.assert_allclose(first[cases["start_sample"]], cases["start_cost"], rtol=1e-4)
    # Never worse than where it started (both scored by the same unbatched loop) ...
    assert np.all(cases["found_cost"] >= cases["start_cost"])
    # ... and here clearly worse: at hover a larger disturbance amplitude is a larger error.
    assert r.worst_found["cost"] >= 1.1 * cases["start_cost"].max()
    box = wc.search_box(load_study(path))
    for k, (lo, hi) in box.items():
        assert np.all((cases[f"found_{k}"] >= lo - 1e-9) & (cases[f"found_{k}"] <= hi + 1e-9))
    # The reported cost is what the sweep's own input builder and the plain loop give at the
    # reported parameters (an independent construction of the same closed loop).
    study = load_study(path)
    design = {k: np.array([v]) for k, v in r.worst_found["params"].items()}
    with precision(study.precision):
        one = jax.tree_util.tree_map(lambda v: v[0], loop_inputs(study, "mpc", design, np.array([0])))
        again = float(
            jax.jit(lambda *a: tracking_cost(simulate(*a).metrics))(one.controller, one.scenario, one.plant)
        )
    assert again == pytest.approx(r.worst_found["cost"], rel=1e-5)
    assert r.simulations == {
        "monte_carlo": 16,
        "search_forward": 0,
        "search_gradient": 22,
        "verification": 4,
    }
    from jaxquad.report.sections.search_results import worst_case_section
    from jaxquad.report.source import read_search

    section = worst_case_section(read_search(tmp_path / "run", "worst-case"))  # the report's section
    assert section.title == "Worst-case search for mpc"
    rows = {row[0]: row for row in section.blocks[1].rows}  # the worst cases table
    assert float(rows["worst found by the search"][1]) == pytest.approx(r.worst_found["cost"], rel=1e-3)


#: A user controller module: a P-D law (tests/test_user.py's TOY) whose output is NaN once its gain is
#: above ``nan_above`` (the loop diverges: J is the penalty, its gradient zero), and whose derivative
#: alone is NaN once the gain is above ``nan_slope_above`` (sqrt at 0: value 0, slope inf, times the
#: zero slope of 0 * gain): a non-finite gradient with a finite J.
SLOPE = """
import dataclasses
import jax, jax.numpy as jnp
from jaxquad.controllers.base import no_qp_output


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Toy:
    gain: jax.Array
    nan_above: jax.Array
    nan_slope_above: jax.Array
    limits: object
    dt: jax.Array
    preview = 0

    def validate(self):
        pass

    def init(self, x0):
        return jnp.zeros((), x0.dtype)

    def step(self, state, x, r):
        e = x[jnp.array([0, 2, 4])] - r[0]
        u = -self.gain * e - 0.1 * x[jnp.array([1, 3, 5])]
        above = self.gain > self.nan_slope_above
        u = u + jnp.sqrt(jnp.where(above, 0 * self.gain, 1.0)) - jnp.where(above, 0.0, 1.0)
        u = jnp.where(self.gain > self.nan_above, jnp.nan, u)
        return state + 1, no_qp_output(u, u)


def make(*, dt, dtype, limits, gain=0.3, nan_above=1e9, nan_slope_above=1e9):
    f = lambda v: jnp.asarray(v, dtype)
    return Toy(gain=f(gain), nan_above=f(nan_above), nan_slope_above=f(nan_slope_above), limits=limits,
               dt=f(dt))
"""


def slope_study(tmp_path, options: str):
    (tmp_path / "slope.py").write_text(SLOPE)
    return write(
        tmp_path,
        textwrap.dedent(f"""\
            name = "slope"
            precision = "float32"
            [sampler]
            method = "random"
            samples = 4
            seed = 1
            [scenario]
            reference = "hover"
            steps = 20
            x0 = [0.2, 0, -0.1, 0, 0.05, 0]
            [controllers.mine]
            type = "python"
            factory = "slope:make"
            options = {{ {options} }}
            [uncertain.inertia_x]
            dist = "uniform"
            low = 0.9
            high = 1.1
            relative = true
            """),
    )


def tune_slope(path, out, *args):
    flags = [
        "--params",
        "gain",
        "--train-samples",
        "4",
        "--test-samples",
        "4",
        "--no-progress",
        "--no-report",
    ]
    return CliRunner().invoke(app, ["tune", str(path), *flags, "--out", str(out), *[str(a) for a in args]])


def test_a_nonfinite_step_stops_the_descent_and_is_reported(tmp_path):
    # Adam raises the gain (0.3) by about the learning rate in log coordinates per step: 0.33 at step 1,
    # 0.37 at step 2, past 0.35, where the derivative is NaN.
    path = slope_study(tmp_path, "nan_slope_above = 0.35")
    res = tune_slope(path, tmp_path / "t", "--steps", "4", "--learning-rate", "0.1")
    assert res.exit_code == 0, res.output
    warning = [line for line in res.stderr.splitlines() if line.startswith("Warning:")]
    assert len(warning) == 1 and re.fullmatch(
        r"Warning: tuning stopped at step 2 of 4: d J / d gain is nan with a finite J = [0-9.e-]+ rad\^2 "
        r"\(0 of 4 training loops diverged\); that step was not taken and the 2 left count as non-finite "
        r"\(each would repeat it from the same gains\); the tuned gains are step 2's, the lowest finite J "
        r"up to it",
        warning[0],
    ), warning
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert summary["nonfinite_gradient_steps"] == 2 and summary["best_step"] == 2
    assert summary["nonfinite"]["step"] == 2 and summary["nonfinite"]["part"] == "gradient"
    after = summary["after"]["gain"][0]
    # The tuned gain is step 2's (its J is finite and the lowest): past the threshold, but no step from it.
    assert 0.35 < after < 0.4
    rows = (tmp_path / "t" / "curve.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and rows[-1].split(",")[2] == ""  # steps 0..2; step 2's |grad| NaN
    tuned = load_study(tmp_path / "t" / "tuned-study.toml").controller("mine-tuned").leaves_dict
    assert float(np.asarray(tuned["gain"])) == pytest.approx(after, rel=1e-12)


def test_a_chatter_weight_joins_the_objective_in_training_and_on_the_held_out_batch(tmp_path):
    path = slope_study(tmp_path, "")
    res = tune_slope(path, tmp_path / "t", "--steps", "2", "--chatter-weight", "0.5")
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert summary["chatter_weight"] == 0.5
    # The held-out objective, by hand from the held-out sweep's columns (no loop diverges here: the
    # penalty and its bound do not enter, test_the_chatter_term_... checks them).
    held = pd.read_parquet(tmp_path / "t" / "heldout" / "results.parquet")
    assert not held["diverged"].any()
    for c, key in (("mine", "before"), ("mine-tuned", "after")):
        g = held[held.controller == c]
        rmse = g[[f"rmse_{a}_rad" for a in ("roll", "pitch", "yaw")]].to_numpy(np.float64)
        chatter = g[[f"chatter_{a}_nmps" for a in ("roll", "pitch", "yaw")]].to_numpy(np.float64)
        j = (rmse**2).sum(1) + 0.5 * (chatter**2).sum(1)
        assert summary[f"heldout_objective_{key}"] == pytest.approx(j.mean(), rel=1e-12)
    # The same tuning without a weight minimises the tracking cost alone: a lower objective.
    res = tune_slope(path, tmp_path / "u", "--steps", "2")
    plain = json.loads((tmp_path / "u" / "summary.json").read_text())
    assert plain["chatter_weight"] == 0.0
    assert plain["train_objective_before"] < summary["train_objective_before"]


@pytest.mark.parametrize(
    "options,cause",
    [
        # The derivative is NaN at the study's gain: at step 0, so at every step.
        (
            "nan_slope_above = 0.2",
            r"at step 0 d J / d gain is nan with a finite J = [0-9.e-]+ rad\^2 \(0 of 4 training loops "
            r"diverged\)",
        ),
        # Every loop returns NaN at once: diverged, J the constant penalty, the gradient zero.
        (
            "nan_above = 0.2",
            r"every one of the 4 training loops diverged, so J is the constant penalty \(25 rad\^2\) and "
            r"its gradient zero",
        ),
    ],
)
def test_tuning_that_cannot_take_a_step_fails_with_one_line_and_writes_nothing(tmp_path, options, cause):
    path = slope_study(tmp_path, options)
    res = tune_slope(path, tmp_path / "t", "--steps", "3")
    assert res.exit_code == 1, res.output
    assert "+0.0%" not in res.output and "tuned mine" not in res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and re.fullmatch(
        rf"Error: controllers.mine: no gradient step can be taken from the study's gains: {cause}, and every "
        r"step would repeat it \(the same gains on the same training batch\); nothing was written\. Try .*",
        lines[0],
    ), lines
    assert "--gradient-window (now 10), other --params" in lines[0] or "jaxquad sweep" in lines[0]
    assert not (tmp_path / "t").exists()
    # The library says the same, quietly.
    with pytest.raises(TuningError, match="no gradient step can be taken") as e:
        tn.run_tune(
            path,
            params=["gain"],
            train_samples=4,
            test_samples=4,
            steps=3,
            out=tmp_path / "u",
            progress=False,
        )
    assert e.value.key == "controllers.mine" and not (tmp_path / "u").exists()
