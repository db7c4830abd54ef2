"""A study's failure event (jaxquad/study/failure.py) and its parameters on the standard normal space
(jaxquad/study/standard_normal.py): bad [failure] tables exit 2 naming the key with nothing written;
the limit state against hand computations, its sign against the event, its gradient against central
differences, numpy against JAX; the map against scipy's distributions, the design and its inverse."""

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy import stats
from typer.testing import CliRunner

from jaxquad.analysis.claims import with_derived
from jaxquad.certificate import Certificate
from jaxquad.cli import app
from jaxquad.metrics import Metrics
from jaxquad.simulate import DEFAULT_YAW_ERROR_BOUND
from jaxquad.study import StudyError, draw_design, load_study, parse_study
from jaxquad.study.columns import DERIVED, PER_AXIS, axis_columns, flatten
from jaxquad.study.design import EPS, unit_design
from jaxquad.study.failure import (
    METRICS,
    NAN_MARGIN,
    judge,
    judge_results,
    limit_state,
    parse_failure,
    study_limit_state,
)
from jaxquad.study.nominal import nominal_value
from jaxquad.study.spec import Condition, FailureSpec
from jaxquad.study.standard_normal import (
    check_continuous,
    dimension,
    standard_normal_map,
    to_physical,
    to_physical_jax,
    to_standard,
)

ROOT = Path(__file__).parent.parent
runner = CliRunner()

STUDY = """
name = "tiny"
[sampler]
samples = 4
[scenario]
steps = 10
[controllers.pid]
type = "pid"
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
"""

#: A study's attitude bound and run length, for the synthetic metrics.
BOUND, STEPS = 1.5, 150
BOUNDS = {"attitude_bound": BOUND, "steps": STEPS}

# ------------------------------------------------------------------------------------------------
# [failure] in the study file


def sweep_cli(tmp_path, failure: str):
    path = tmp_path / "study.toml"
    # A top-level key goes before the study's tables, a table after them.
    path.write_text(STUDY + failure if failure.lstrip().startswith("[") else failure + STUDY)
    out = tmp_path / "out"
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--no-progress", "--no-report"])
    return res, out


BAD = [
    ('[failure]\nany = ["diverged", "rmse_pitch_radians > 0.05"]', "failure.any[1]: unknown metric"),
    (
        '[failure]\nany = ["rmse_pitch_rad > 0.05 s"]',
        "failure.any[0]: rmse_pitch_rad is in rad (or deg), not 's'",
    ),
    ('[failure]\nany = ["settling_time_s > 2 deg"]', "failure.any[0]: settling_time_s is in s, not 'deg'"),
    ('[failure]\nany = ["control_effort > 3 rad"]', "failure.any[0]: control_effort has no unit word"),
    ('[failure]\nany = ["rmse_pitch_rad > 0"]', "failure.any[0]: the threshold must be > 0"),
    ('[failure]\nany = ["max_tilt_rad >= -10 deg"]', "failure.any[0]: the threshold must be > 0"),
    ('[failure]\nany = ["rmse_pitch_rad > nan"]', "failure.any[0]: the threshold must be finite"),
    ('[failure]\nany = ["rmse_pitch_rad > inf"]', "failure.any[0]: the threshold must be finite"),
    (
        '[failure]\nany = ["rmse_pitch_rad > 1e-50"]',
        "failure.any[0]: the threshold 1e-50 is not representable",
    ),
    (
        '[failure]\nany = ["time_at_limit_fraction > 1"]',
        "failure.any[0]: time_at_limit_fraction is a fraction",
    ),
    (
        '[failure]\nany = ["rmse_pitch_rad > 0.05rad"]',
        "failure.any[0]: the threshold '0.05rad' is not a number",
    ),
    ('[failure]\nany = ["rmse_pitch_rad > 0.05 rad rad"]', "failure.any[0]: needs one number"),
    ('[failure]\nany = ["rmse_pitch_rad"]', "failure.any[0]: needs a threshold"),
    ('[failure]\nany = ["rmse_pitch_rad < 0.05"]', "failure.any[0]: the comparison must be > or >="),
    ('[failure]\nany = ["rmse_pitch_rad = 0.05"]', "failure.any[0]: the comparison must be > or >="),
    ('[failure]\nany = ["rmse pitch > 0.05"]', "failure.any[0]: must be 'diverged' or"),
    ('[failure]\nany = ["diverged > 0"]', "failure.any[0]: 'diverged' takes no threshold"),
    ('[failure]\nany = ["diverged_step > 3"]', "failure.any[0]: 'diverged_step' cannot be judged"),
    ('[failure]\nany = ["diverged", 0.3]', "failure.any[1]: must be a string"),
    ("[failure]\nany = []", "failure.any: must name at least one condition"),
    ('[failure]\nany = "diverged"', "failure.any: must be a list of conditions"),
    ("[failure]\n", "failure.any: missing"),
    ('[failure]\nall = ["diverged"]', "failure.all: not offered"),
    ('[failure]\nany = ["diverged"]\nnone = 1', "failure.none: unknown key; allowed: any"),
    ("failure = 3", "failure: must be a table"),
    ('[failure]\nany = ["diverged", "diverged"]', "failure.any[1]: 'diverged' judges what failure.any[0]"),
    (
        '[failure]\nany = ["max_abs_error_rad > 0.3", "max_abs_error_max_rad > 0.2"]',
        "failure.any[1]: 'max_abs_error_max_rad > 0.2' judges what failure.any[0]",
    ),
    (
        '[failure]\nany = ["rmse_roll_rad > 0.1", "rmse_roll_rad >= 2 deg"]',
        "failure.any[1]: 'rmse_roll_rad >= 2 deg' judges what failure.any[0]",
    ),
]


@pytest.mark.quick
@pytest.mark.parametrize(
    ("failure", "needle"), BAD, ids=[n.split(":")[0] + f"-{i}" for i, (_, n) in enumerate(BAD)]
)
def test_a_bad_failure_table_exits_2_naming_the_key_with_nothing_written(tmp_path, failure, needle):
    res, out = sweep_cli(tmp_path, "\n" + failure + "\n")
    assert res.exit_code == 2, res.output
    flat = " ".join(res.output.split())
    assert flat.startswith("Error: ") and needle in flat, res.output
    assert "Traceback" not in res.output
    assert not out.exists()


@pytest.mark.quick
def test_an_unknown_metric_lists_the_allowed_ones():
    with pytest.raises(StudyError) as e:
        parse_failure({"any": ["rmse_pitch > 0.1"]})
    assert e.value.key == "failure.any[0]"
    for name in (
        "diverged",
        "rmse_pitch_rad",
        "rmse_rad",
        "rmse_norm_rad",
        "max_tilt_rad",
        "chatter_roll_nmps",
    ):
        assert name in e.value.message


@pytest.mark.quick
def test_a_failure_table_parses_to_sorted_conditions_in_the_metric_s_unit():
    spec = parse_failure(
        {
            "any": [
                "rmse_pitch_rad > 0.05",
                "diverged",
                "max_tilt_rad >= 30 deg",
                "time_at_limit_fraction > 0.3",
            ]
        }
    )
    assert spec == FailureSpec(
        any=(
            Condition("diverged"),
            Condition("max_tilt_rad", ">=", math.radians(30)),
            Condition("rmse_pitch_rad", ">", 0.05),
            Condition("time_at_limit_fraction", ">", 0.3),
        )
    )
    assert parse_failure({"any": ["max_tilt_rad>0.5 rad"]}) == FailureSpec(
        (Condition("max_tilt_rad", ">", 0.5),)
    )
    assert parse_failure({"any": ["time_at_limit_roll_fraction >= 1"]}).any[0].threshold == 1.0


@pytest.mark.quick
def test_every_metric_of_the_results_but_flags_and_counts_can_be_judged():
    names = set(METRICS)
    for f in dataclasses.fields(Metrics):
        if f.name in PER_AXIS:
            assert {f.name, *axis_columns(f.name)} <= names
        elif f.name not in ("reference_settles", "mean_horizon", "diverged", "diverged_step"):
            assert f.name in names
    assert set(DERIVED) <= names


@pytest.mark.quick
def test_the_study_hash_is_unchanged_without_failure_and_changed_with_it():
    # Recorded before [failure] existed: run folders of studies without it keep their hash (and resume).
    study = load_study(ROOT / "studies" / "paper-inertia.toml")
    assert study.failure is None
    assert study.digest() == "1b950400bf1354c04d8923a8e889f6ddfd5e11581becf07c8b687d76f93a88a0"
    text = (ROOT / "studies" / "paper-inertia.toml").read_text()
    a = _study_text(text + '\n[failure]\nany = ["diverged", "rmse_pitch_rad > 0.05"]\n')
    b = _study_text(text + '\n[failure]\nany = ["rmse_pitch_rad > 0.05", "diverged"]\n')
    c = _study_text(text + '\n[failure]\nany = ["diverged", "rmse_pitch_rad > 0.06"]\n')
    assert a.failure is not None and a.digest() != study.digest()
    assert a.digest() == b.digest() != c.digest()


def _study_text(text):
    from jaxquad.study import study_from_text

    return study_from_text(text, name="paper-inertia", base=ROOT / "studies")


# ------------------------------------------------------------------------------------------------
# The limit state

SPEC = parse_failure(
    {
        "any": [
            "diverged",
            "max_abs_error_rad > 0.35",
            "rmse_pitch_rad > 0.05",
            "time_at_limit_fraction >= 0.3",
            "rmse_norm_rad > 0.08",
            "settling_time_s > 20",
        ]
    }
)


def synthetic(n, rng, *, dtype=np.float64, nan=0.0):
    """n loops' Metrics: values around SPEC's thresholds, consistent divergence (a loop that did not
    diverge stayed within the bounds), a share ``nan`` of settling times NaN."""
    per_axis = lambda scale: rng.uniform(0, scale, (n, 3))
    diverged = rng.random(n) < 0.15
    tilt = np.where(diverged, rng.uniform(0, BOUND, n), BOUND * rng.uniform(0.2, 1.0, n))
    max_err = per_axis(0.4)
    max_err[:, 2] = np.minimum(max_err[:, 2], DEFAULT_YAW_ERROR_BOUND)
    settling = rng.uniform(0, 25, n)
    settling[rng.random(n) < nan] = np.nan
    m = Metrics(
        rmse_rad=per_axis(0.06),
        rmse_steady_rad=per_axis(0.05),
        max_abs_error_rad=max_err,
        settling_time_s=settling,
        control_effort=rng.uniform(0, 5, n),
        time_at_limit_fraction=per_axis(0.35),
        chatter_nmps=per_axis(1.0),
        saturation_time_s=per_axis(3.0),
        overshoot_fraction=per_axis(0.3),
        rise_time_s=per_axis(2.0),
        reference_settles=rng.random(n) < 0.5,
        max_tilt_rad=tilt,
        qp_max_primal_residual=rng.uniform(0, 1e-6, n),
        qp_max_dual_residual=rng.uniform(0, 1e-6, n),
        qp_nonconverged_fraction=rng.uniform(0, 0.1, n),
        mean_horizon=rng.uniform(5, 20, n),
        diverged=diverged,
        diverged_step=np.where(diverged, rng.integers(0, STEPS + 1, n), -1).astype(np.int32),
    )
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a.astype(dtype) if a.dtype == np.float64 else a), m)


def by_hand(m):
    """(failed, g) of SPEC row by row, in Python floats."""
    a = jax.tree_util.tree_map(np.asarray, m)
    failed, g = [], []
    for i in range(len(a.diverged)):
        rmse = a.rmse_rad[i]
        conds = [  # (value, threshold, failed)
            (max(a.max_abs_error_rad[i]), 0.35, max(a.max_abs_error_rad[i]) > 0.35),
            (rmse[1], 0.05, rmse[1] > 0.05),
            (max(a.time_at_limit_fraction[i]), 0.3, max(a.time_at_limit_fraction[i]) >= 0.3),
            (math.sqrt(sum(r * r for r in rmse)), 0.08, math.sqrt(sum(r * r for r in rmse)) > 0.08),
            (a.settling_time_s[i], 20.0, not a.settling_time_s[i] <= 20.0),
        ]
        margins = [-1.0 if math.isnan(v) else (t - v) / t for v, t, _ in conds]
        if a.diverged[i]:
            margins.append(-(STEPS + 1 - a.diverged_step[i]) / (STEPS + 1))
        else:
            tilt = (BOUND - a.max_tilt_rad[i]) / BOUND
            yaw = (DEFAULT_YAW_ERROR_BOUND - a.max_abs_error_rad[i][2]) / DEFAULT_YAW_ERROR_BOUND
            margins.append(min(tilt, yaw))
        failed.append(bool(a.diverged[i]) or any(f for _, _, f in conds))
        g.append(min(margins))
    return np.array(failed), np.array(g)


@pytest.mark.quick
def test_the_limit_state_against_a_hand_computation():
    m = synthetic(400, np.random.default_rng(0), nan=0.05)
    failed, g = by_hand(m)
    np.testing.assert_allclose(np.asarray(limit_state(SPEC, m, **BOUNDS)), g, rtol=1e-14, atol=1e-15)
    assert 0.1 < failed.mean() < 0.95  # both sides of the event are exercised
    # g <= 0 exactly where a condition holds (a property over random values: no boundary ties).
    np.testing.assert_array_equal(np.asarray(limit_state(SPEC, m, **BOUNDS)) <= 0, failed)


@pytest.mark.quick
def test_the_sign_of_g_is_the_event_over_random_specs_and_values():
    rng = np.random.default_rng(1)
    names = [k for k in METRICS if not k.startswith("qp_")]
    for trial in range(20):
        chosen = rng.choice(names, size=3, replace=False)
        m = synthetic(200, rng, nan=0.05)
        cols = _columns(m)
        items = []
        for name in chosen:
            v = (
                np.asarray(with_derived(cols)[name])
                if name in cols or name in DERIVED
                else _family(cols, name)
            )
            t = float(np.nanquantile(v, rng.uniform(0.3, 0.9)))
            if name.endswith("_fraction"):
                t = min(t, 1.0)
            items.append(f"{name} {rng.choice(['>', '>='])} {t!r}")
        spec = parse_failure({"any": items + (["diverged"] if trial % 2 else [])})
        j = judge(spec, cols, **BOUNDS)
        g = np.asarray(limit_state(spec, m, **BOUNDS))
        np.testing.assert_array_equal(g <= 0, j.failed, err_msg=str(items))
        np.testing.assert_allclose(j.limit_state, g, rtol=1e-14, atol=1e-15)
        assert not np.isnan(g).any()


def _columns(m):
    n = m.diverged.shape[0]
    cert = Certificate(*(np.zeros(n),) * 2, np.ones(n, bool), np.zeros(n))
    return pd.DataFrame(flatten(jax.tree_util.tree_map(np.asarray, m), cert))


def _family(cols, name):
    return np.max([cols[c] for c in axis_columns(name)], axis=0)


@pytest.mark.quick
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_numpy_judgement_of_a_results_table_equals_the_jax_limit_state(dtype):
    m = synthetic(300, np.random.default_rng(2), dtype=dtype, nan=0.1)
    j = judge(SPEC, _columns(m), **BOUNDS)
    g = limit_state(SPEC, m, **BOUNDS)
    assert g.dtype == dtype and j.limit_state.dtype == dtype
    tol = 1e-14 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(j.limit_state, np.asarray(g), rtol=tol, atol=tol)
    np.testing.assert_array_equal(j.failed, by_hand(m)[0])
    # jit, vmap and one loop alone agree with the batch.
    jitted = jax.jit(lambda m: limit_state(SPEC, m, **BOUNDS))(m)  # XLA may round a division differently
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(g), rtol=tol, atol=tol)
    one = jax.tree_util.tree_map(lambda a: a[7], m)
    assert float(limit_state(SPEC, one, **BOUNDS)) == pytest.approx(float(g[7]), rel=tol)


@pytest.mark.quick
def test_the_derived_metrics_read_as_the_report_derives_them():
    cols = _columns(synthetic(50, np.random.default_rng(3)))
    derived = with_derived(cols)
    for name in DERIVED:
        j = judge(FailureSpec((Condition(name, ">", 0.1),)), cols, **BOUNDS)
        np.testing.assert_allclose(j.limit_state, (0.1 - derived[name].to_numpy()) / 0.1, rtol=1e-14)


@pytest.mark.quick
def test_a_nan_metric_fails_its_condition_with_a_finite_g_and_gradient():
    spec = parse_failure({"any": ["settling_time_s > 20", "rmse_pitch_rad > 0.05"]})
    m = jax.tree_util.tree_map(lambda a: a[0], synthetic(1, np.random.default_rng(4)))
    m = dataclasses.replace(m, settling_time_s=jnp.asarray(jnp.nan), rmse_rad=jnp.asarray([0.01, 0.01, 0.01]))
    assert float(limit_state(spec, m, **BOUNDS)) == NAN_MARGIN
    grad = jax.grad(lambda s: limit_state(spec, dataclasses.replace(m, settling_time_s=s), **BOUNDS))(
        m.settling_time_s
    )
    assert float(grad) == 0.0


@pytest.mark.quick
def test_the_divergence_margin_is_continuous_at_the_divergence_boundary():
    spec = parse_failure({"any": ["diverged"]})
    m = jax.tree_util.tree_map(lambda a: a[0], synthetic(1, np.random.default_rng(5)))
    m = dataclasses.replace(m, max_abs_error_rad=jnp.asarray([0.1, 0.1, 0.1]))

    def g(tilt, diverged=False, step=-1):
        loop = dataclasses.replace(
            m,
            max_tilt_rad=jnp.asarray(tilt),
            diverged=jnp.asarray(diverged),
            diverged_step=jnp.asarray(step, jnp.int32),
        )
        return float(limit_state(spec, loop, **BOUNDS))

    # Not diverged: g falls to 0 as the tilt nears the bound, linearly in the distance.
    for eps in (1e-1, 1e-3, 1e-6):
        assert g(BOUND * (1 - eps)) == pytest.approx(eps, rel=1e-9)
    assert g(BOUND) == 0.0
    # Diverged at the last sample: just below 0, within 1/(N + 1) of the loop that just did not.
    assert g(BOUND * 0.999, True, STEPS) == pytest.approx(-1 / (STEPS + 1))
    assert abs(g(BOUND * (1 - 1e-9)) - g(BOUND, True, STEPS)) <= 1 / (STEPS + 1) + 1e-9
    # An earlier divergence is more failed; at the first sample g = -1.
    steps = [g(0.5, True, k) for k in range(STEPS + 1)]
    assert np.all(np.diff(steps) > 0) and steps[0] == -1.0 and max(steps) < 0


@pytest.mark.quick
def test_the_gradient_of_g_against_central_differences():
    spec = parse_failure(
        {
            "any": [
                "diverged",
                "max_abs_error_rad > 0.35",
                "rmse_pitch_rad > 0.05",
                "rmse_norm_rad >= 0.08",
                "chatter_yaw_nmps > 0.8",
            ]
        }
    )
    rng = np.random.default_rng(6)
    batch = synthetic(40, rng)
    floats = ("rmse_rad", "max_abs_error_rad", "chatter_nmps", "max_tilt_rad")
    binding = set()
    for i in range(40):
        loop = jax.tree_util.tree_map(lambda a, i=i: a[i], batch)
        x0 = {k: getattr(loop, k) for k in floats}
        f = lambda x, loop=loop: limit_state(spec, dataclasses.replace(loop, **x), **BOUNDS)
        grad = jax.grad(f)(x0)
        h = 1e-6
        for k in floats:
            flat = np.asarray(x0[k]).reshape(-1)
            for j in range(flat.size):
                e = np.zeros_like(flat)
                e[j] = h
                up = {**x0, k: jnp.asarray((flat + e).reshape(np.shape(x0[k])))}
                down = {**x0, k: jnp.asarray((flat - e).reshape(np.shape(x0[k])))}
                fd = (float(f(up)) - float(f(down))) / (2 * h)
                g = np.asarray(grad[k]).reshape(-1)[j]
                assert g == pytest.approx(fd, rel=1e-6, abs=1e-8), (i, k, j)
                if g != 0:
                    binding.add(k)
    assert binding == set(floats)  # every condition's metrics bound g somewhere


def test_the_sweep_s_own_samples_are_judged_as_their_columns_say(tmp_path):
    from jaxquad import sweep as sw

    path = tmp_path / "study.toml"
    path.write_text(STUDY.replace("samples = 4", "samples = 16").replace("steps = 10", "steps = 25"))
    results = sw.run_sweep(path, out=tmp_path / "r", progress=False, devices=1).results
    t, tilt = float(results["rmse_pitch_rad"].median()), float(results["max_tilt_rad"].quantile(0.75))
    text = f'\n[failure]\nany = ["diverged", "rmse_pitch_rad > {t!r}", "max_tilt_rad >= {tilt!r} rad"]\n'
    study = load_study(_write(tmp_path / "failure.toml", STUDY + text))
    j = judge_results(study, results)
    expected = results["diverged"].to_numpy() | (results["rmse_pitch_rad"].to_numpy() > t)
    expected |= results["max_tilt_rad"].to_numpy() >= tilt
    np.testing.assert_array_equal(j.failed, expected)
    assert 0 < j.failed.sum() < len(results)
    np.testing.assert_array_equal(j.limit_state <= 0, j.failed)
    with pytest.raises(StudyError, match="no \\[failure\\] table"):
        study_limit_state(load_study(path), None)


def _write(path, text):
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------------------------
# The standard normal space

UNCERTAIN = {
    "inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True},
    "inertia_y": {"dist": "loguniform", "low": 0.8, "high": 1.25, "relative": True},
    "x0_roll": {"dist": "normal", "mean": 0.0, "std": 0.05},
    "x0_pitch": {"dist": "truncnormal", "mean": 0.0, "std": 0.2, "low": -0.1, "high": 0.4},
    "disturbance_amplitude": {"dist": "truncnormal", "mean": 0.0, "std": 0.01, "low": 0.02, "high": 0.05},
    "noise_angle_std": {"dist": "uniform", "low": 0.0, "high": 0.002},
}


def _study(uncertain, **sampler):
    return parse_study(
        {
            "sampler": {"method": "random", "samples": 64, "seed": 3, **sampler},
            "scenario": {"steps": 10},
            "controllers": {"pid": {"type": "pid"}},
            "uncertain": uncertain,
        }
    )


def _by_scipy(study, u):
    """u -> Phi -> each distribution's ppf (scipy's own distributions), times the nominal if relative."""
    p = np.clip(stats.norm.cdf(u), EPS, 1 - EPS)
    out = {}
    for j, (name, d) in enumerate(study.uncertain):
        if d.dist == "uniform":
            x = stats.uniform(d.low, d.high - d.low).ppf(p[:, j])
        elif d.dist == "loguniform":
            x = stats.loguniform(d.low, d.high).ppf(p[:, j])
        elif d.dist == "normal":
            x = stats.norm(d.mean, d.std).ppf(p[:, j])
        else:
            a, b = (d.low - d.mean) / d.std, (d.high - d.mean) / d.std
            x = stats.truncnorm(a, b, loc=d.mean, scale=d.std).ppf(p[:, j])
        scale = (
            nominal_value(name, study.scenario, {c.name: c for c in study.controllers}) if d.relative else 1
        )
        out[name] = x * scale
    return out


@pytest.mark.quick
def test_the_map_is_each_distribution_s_ppf_of_phi():
    study = _study(UNCERTAIN)
    assert dimension(study) == 6 and standard_normal_map(study).names == tuple(sorted(UNCERTAIN))
    u = np.random.default_rng(7).normal(size=(500, 6)) * 2
    got, want = to_physical(study, u), _by_scipy(study, u)
    assert list(got) == sorted(UNCERTAIN)
    for name in UNCERTAIN:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-12, atol=1e-15, err_msg=name)


@pytest.mark.quick
def test_a_point_is_the_sample_the_sweep_runs_for_its_unit_cube_point():
    study = _study(UNCERTAIN, method="sobol")
    cube = unit_design("sobol", 64, 6, 3)
    mine = to_physical(study, stats.norm.ppf(cube))
    for name, x in draw_design(study).items():
        np.testing.assert_allclose(mine[name], x, rtol=1e-12, atol=1e-15, err_msg=name)


@pytest.mark.quick
def test_the_jax_map_equals_the_numpy_map_and_differentiates_as_it_differences():
    study = _study(UNCERTAIN)
    smap = standard_normal_map(study)
    u = np.random.default_rng(8).uniform(-6, 6, (400, 6))
    np_x = smap.to_physical(u)
    jx_x = jax.jit(smap.to_physical_jax)(jnp.asarray(u))
    for name in UNCERTAIN:
        scale = max(np.max(np.abs(np_x[name])), 1e-3)
        np.testing.assert_allclose(
            np.asarray(jx_x[name]), np_x[name], rtol=0, atol=1e-14 * scale, err_msg=name
        )
    # Per-point derivatives dx_j/du_j against central differences of the numpy map.
    v = u[np.all(np.abs(u) < 4, axis=1)][:50]
    h = 1e-5
    for j, name in enumerate(smap.names):
        dx = jax.vmap(jax.grad(lambda row, j=j, name=name: smap.to_physical_jax(row[None])[name][0]))(
            jnp.asarray(v)
        )
        e = np.zeros(6)
        e[j] = h
        fd = (smap.to_physical(v + e)[name] - smap.to_physical(v - e)[name]) / (2 * h)
        np.testing.assert_allclose(np.asarray(dx)[:, j], fd, rtol=1e-6, atol=1e-12, err_msg=name)
        others = np.delete(np.asarray(dx), j, axis=1)
        assert not others.any()  # each parameter depends on its own coordinate only
    assert to_physical_jax(study, jnp.zeros((2, 6)))["x0_roll"].shape == (2,)


@pytest.mark.quick
def test_to_standard_inverts_the_map():
    study = _study(UNCERTAIN)
    u = np.random.default_rng(9).uniform(-5, 5, (1000, 6))
    np.testing.assert_allclose(to_standard(study, to_physical(study, u)), u, rtol=0, atol=1e-8)
    mid = np.random.default_rng(10).normal(size=(200, 6))
    np.testing.assert_allclose(to_standard(study, to_physical(study, mid)), mid, rtol=0, atol=1e-12)


@pytest.mark.quick
def test_choice_and_grid_parameters_are_conditioned_on():
    study = _study(
        {
            **UNCERTAIN,
            "inertia_z": {"dist": "choice", "values": [0.9, 1.0, 1.0], "relative": True},
            "disturbance_phase": {"dist": "grid", "values": [0.0, 1.5]},
        }
    )
    smap = standard_normal_map(study)
    assert smap.d == dimension(study) == 6 and "inertia_z" not in smap.names
    nz = nominal_value("inertia_z", study.scenario, {})
    cells = {c.values: c.weight for c in smap.cells}
    assert cells == pytest.approx(
        {
            (("disturbance_phase", 0.0), ("inertia_z", 0.9 * nz)): 1 / 6,
            (("disturbance_phase", 1.5), ("inertia_z", 0.9 * nz)): 1 / 6,
            (("disturbance_phase", 0.0), ("inertia_z", 1.0 * nz)): 1 / 3,
            (("disturbance_phase", 1.5), ("inertia_z", 1.0 * nz)): 1 / 3,
        }
    )
    u = np.zeros((3, 6))
    with pytest.raises(ValueError, match="need a cell"):
        smap.to_physical(u)
    cell = smap.cells[1]
    x = smap.to_physical(u, cell=cell)
    assert list(x) == sorted([*UNCERTAIN, "inertia_z", "disturbance_phase"])
    np.testing.assert_array_equal(x["inertia_z"], np.full(3, cell.value_dict["inertia_z"]))
    np.testing.assert_array_equal(
        np.asarray(smap.to_physical_jax(jnp.asarray(u), cell=cell)["inertia_z"]), x["inertia_z"]
    )
    # A caller that does not condition refuses, naming the parameter's dist.
    with pytest.raises(StudyError) as e:
        check_continuous(study)
    assert e.value.key == "uncertain.disturbance_phase.dist" and "continuous distribution" in e.value.message
    check_continuous(_study(UNCERTAIN))


def test_a_sweep_judges_its_own_samples_and_the_report_gives_the_event_s_probability(tmp_path):
    """The rows' `failed` is the condition evaluated here on the rows' own columns (numpy by hand), and
    the report's failures table gives P(event) with its exact interval."""
    from jaxquad.analysis.stats import describe_probability
    from jaxquad.report.content import collect
    from jaxquad.sweep import run_sweep

    # A study file (not a Python object): the report reads its parameters again from it.
    study = tmp_path / "judged.toml"
    study.write_text(
        'name = "judged"\n[sampler]\nsamples = 16\nseed = 2\n'
        '[scenario]\nreference = "hover"\nsteps = 30\n[scenario.disturbance]\namplitude = 0.1\n'
        '[controllers.pid]\ntype = "pid"\n'
        '[uncertain.disturbance_amplitude]\ndist = "uniform"\nlow = 0.01\nhigh = 0.5\n'
        '[uncertain.inertia_x]\ndist = "uniform"\nlow = 0.95\nhigh = 1.05\nrelative = true\n'
        '[failure]\nany = ["diverged", "max_abs_error_rad > 0.1"]\n'
    )
    res = run_sweep(study, out=tmp_path / "r", progress=False).results
    worst = res[["max_abs_error_roll_rad", "max_abs_error_pitch_rad", "max_abs_error_yaw_rad"]].max(axis=1)
    want = res["diverged"].to_numpy() | (worst.to_numpy() > 0.1)
    assert 0 < want.sum() < len(res) and np.array_equal(res["failed"].to_numpy(), want)
    assert np.array_equal(res["limit_state"].to_numpy() <= 0, want)
    section = next(s for s in collect(tmp_path / "r").sections if s.id == "failures")
    table = section.blocks[-1]
    assert table.headers[-1] == "P([failure] event), 95%"
    assert table.rows[0][-1] == describe_probability(int(want.sum()), len(res))
    # Where it lies: the amplitude's quartiles, counted here by hand, come first (the larger spread).
    lies = section.blocks[1]
    assert (
        lies.title == "Failure rate over each parameter's quartiles"
        and lies.rows[0][1] == "disturbance_amplitude"
    )
    amplitude = res["disturbance_amplitude"].to_numpy()
    edges = np.quantile(amplitude, [0, 0.25, 0.5, 0.75, 1])
    top = amplitude >= edges[3]
    assert lies.rows[0][3].endswith(f": {int(want[top].sum())}/{int(top.sum())}")
    assert section.blocks[2].name == "failure-map"
