"""Statistics against closed forms, hand counts, scipy, and the Ishigami function's Sobol' indices."""

import copy
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from jaxquad.analysis import stats
from jaxquad.study import StudyError, parse_study
from jaxquad.study.design import draw_design, unit_design

pytestmark = pytest.mark.quick


def _frame(values: dict[str, np.ndarray], metric: str = "m", diverged: dict | None = None, **params):
    """A results frame: one row per (controller, sample), ``metric`` and parameter columns."""
    parts = []
    for c, v in values.items():
        n = len(v)
        bad = np.zeros(n, bool) if diverged is None or c not in diverged else np.asarray(diverged[c])
        parts.append(
            pd.DataFrame({"controller": c, "sample": np.arange(n), metric: v, "diverged": bad, **params})
        )
    return pd.concat(parts, ignore_index=True)


# ---------------------------------------------------------------------------
# describe


def test_describe_exponential_against_closed_forms(rng):
    n = 4000
    x = rng.exponential(1.0, n)
    # Diverged rows carry huge values and a NaN (unsettled) is no failure: both must stay out.
    values = np.concatenate([x, [1e6, 1e6, np.nan]])
    df = _frame({"c": values}, diverged={"c": np.r_[np.zeros(n, bool), True, True, False]})
    row = stats.describe(df, ["m"], cvar_level=0.95).iloc[0]
    assert (row.n_samples, row.n_used, row.n_failed) == (n + 3, n, 2)
    assert row["mean"] == pytest.approx(x.mean(), rel=1e-12) and row.worst == x.max()
    assert row.p95 == np.percentile(x, 95) and row.p99 == np.percentile(x, 99)
    assert row["median"] == np.median(x) and row["std"] == pytest.approx(x.std(ddof=1), rel=1e-12)
    # The CI covers the true mean 1, and its width is the normal-theory 2 z s / sqrt(n) within 10%
    # (the mean of 4000 exponentials is close to normal; bootstrap noise with 2000 resamples ~ 3%).
    assert row.mean_ci_low < 1.0 < row.mean_ci_high
    width = 2 * sps.norm.ppf(0.975) * x.std(ddof=1) / np.sqrt(n)
    assert row.mean_ci_high - row.mean_ci_low == pytest.approx(width, rel=0.1)
    # CVaR_0.95 of Exp(1) = VaR + E[X - VaR | X > VaR] = -ln 0.05 + 1 (memorylessness); the tail
    # holds 200 values of spread ~1, so the estimate's SE is ~0.1: tolerance 0.3.
    assert row.cvar == pytest.approx(1 - np.log(0.05), abs=0.3)


def test_cvar_by_hand():
    v = np.arange(1.0, 11.0)  # 1 .. 10
    assert stats.cvar(v, 0.8) == 9.5  # the 2 largest
    assert stats.cvar(v, 0.75) == pytest.approx((10 + 9 + 0.5 * 8) / 2.5)  # 2.5 values
    assert stats.cvar(v, 0.95) == 10 and stats.cvar(v, 0.0) == pytest.approx(v.mean())


def test_describe_is_deterministic_and_defaults_to_summary_metrics(rng):
    df = _frame({"a": rng.random(50), "b": rng.random(50)}, metric="rmse_roll_rad")
    one, two = stats.describe(df, seed=3), stats.describe(df, seed=3)
    pd.testing.assert_frame_equal(one, two)
    assert list(one.metric) == ["rmse_roll_rad"] * 2 and list(one.controller) == ["a", "b"]
    assert not np.array_equal(one.mean_ci_low, stats.describe(df, seed=4).mean_ci_low)


# ---------------------------------------------------------------------------
# paired


def test_paired_exact_shift(rng):
    a = rng.random(200)
    df = _frame({"a": a, "b": a + 0.1})
    out = stats.paired(df, "m").set_index(["controller", "baseline"])
    ab, ba = out.loc[("a", "b")], out.loc[("b", "a")]
    assert ab.n_pairs == 200
    # Every resample of an exact shift has the same mean difference: a degenerate CI.
    np.testing.assert_allclose([ab.mean_diff, ab.diff_ci_low, ab.diff_ci_high], -0.1, atol=1e-12)
    assert (ab.win_rate, ab.win_ci_low, ab.win_ci_high) == (1.0, 1.0, 1.0) and ba.win_rate == 0.0
    assert ab.rel_diff == pytest.approx(a.mean() / (a + 0.1).mean() - 1, rel=1e-12)
    assert ab.rel_ci_low < ab.rel_diff < ab.rel_ci_high


def test_paired_noisy_covers_truth_and_skips_invalid_pairs(rng):
    n = 2000
    a = rng.random(n)
    noise = rng.normal(0.0, 0.1, n)
    b = a + 0.05 + noise
    bad = np.zeros(n, bool)
    bad[:5] = True
    df = _frame({"a": a, "b": b, "c": a}, diverged={"b": bad})
    out = stats.paired(df, "m", baseline="b")
    assert list(zip(out.controller, out.baseline, strict=True)) == [("a", "b"), ("c", "b")]
    row = out.iloc[0]
    assert row.n_pairs == n - 5  # the diverged baseline samples drop out of the pairs
    assert row.diff_ci_low < -0.05 < row.diff_ci_high
    # The paired t interval (independent of the bootstrap) has nearly the same width.
    d = (a - b)[~bad]
    t_width = 2 * sps.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    assert row.diff_ci_high - row.diff_ci_low == pytest.approx(t_width, rel=0.1)
    # a < b  <=>  noise > -0.05: probability Phi(0.5).
    assert row.win_ci_low < sps.norm.cdf(0.5) < row.win_ci_high
    with pytest.raises(ValueError, match="baseline: no controller 'zz'"):
        stats.paired(df, "m", baseline="zz")


def test_paired_ties_count_half():
    df = _frame({"a": np.array([1.0, 2.0, 3.0, 4.0]), "b": np.array([1.0, 2.0, 5.0, 0.0])})
    row = stats.paired(df, "m", baseline="b").iloc[0]
    assert row.win_rate == (0.5 + 0.5 + 1 + 0) / 4


# ---------------------------------------------------------------------------
# describe and paired against the hand-written bootstrap they replaced


def _old_resampled_sums(columns, n_boot, seed):
    """stats.py's bootstrap before scipy drew it: sums of columns (n, k) over resamples, (n_boot, k)."""
    n, k = columns.shape
    rng = np.random.default_rng(seed)
    rows = max(1, 2**21 // max(n, 1))
    out = np.empty((n_boot, k))
    for start in range(0, n_boot, rows):
        b = min(rows, n_boot - start)
        idx = rng.integers(0, n, (b, n)) + (np.arange(b) * n)[:, None]
        counts = np.bincount(idx.ravel(), minlength=b * n).reshape(b, n)
        out[start : start + b] = counts @ columns
    return out


def _old_percentile_ci(boot, confidence=0.95):
    """Its percentile interval, NaN replicates (resamples without a valid value) left out."""
    tail = 100 * (1 - confidence) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanpercentile(boot, [tail, 100 - tail], axis=0)


def _old_mean_ci(g, metrics, n_boot, seed):
    """The old describe's CI of the mean of each metric over one controller's rows g."""
    v = g[metrics].to_numpy(np.float64)
    ok = np.isfinite(v) & ~g["diverged"].to_numpy(bool)[:, None]
    boot = _old_resampled_sums(np.column_stack([np.where(ok, v, 0.0), ok]), n_boot, seed)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _old_percentile_ci(boot[:, : len(metrics)] / boot[:, len(metrics) :])


def _old_paired_ci(x, y, ok, n_boot, seed):
    """The old paired's CIs (2, 3): mean_diff, rel_diff, win_rate of x against y over ok pairs."""
    x, y = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
    win = np.where(ok, (x < y) + 0.5 * (x == y), 0.0)
    c, sx, sy, sw = _old_resampled_sums(np.column_stack([ok, x, y, win]).astype(float), n_boot, seed).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return _old_percentile_ci(np.column_stack([(sx - sy) / c, sx / sy - 1, sw / c]))


def _endpoint_tolerance(lo, hi, n_boot, confidence=0.95, n_se=5):
    """n_se standard errors of the difference of two independent bootstrap percentile endpoints.

    The p-quantile of B replicates with density f has SE sqrt(p (1 - p) / B) / f(q_p); for a
    near-normal bootstrap distribution of SD s (estimated from the CI: its width / 2 z) that is
    sqrt(p (1 - p) / B) / phi(z_p) * s, 0.019 s at p = 0.025 and B = 20000; the difference of two
    independent ones has sqrt(2) times that. 5 SE: 0.13 s, 3% of the interval's width (4 s), tight
    enough to tell a 90% interval (endpoints 0.32 s inside) from a 95% one.
    """
    p, z = (1 - confidence) / 2, sps.norm.ppf((1 + confidence) / 2)
    s = (np.asarray(hi) - np.asarray(lo)) / (2 * z)
    return n_se * np.sqrt(2 * p * (1 - p) / n_boot) / sps.norm.pdf(sps.norm.ppf(p)) * s + 1e-12


def _mixed_frame(rng):
    """Three controllers (one with another sample count), NaN and diverged rows, a sparse metric."""
    parts = []
    for c, n, scale in (("a", 300, 1.0), ("b", 300, 0.8), ("c", 257, 1.3)):
        base = rng.lognormal(0.0, 0.4, n)
        m1 = scale * base * rng.lognormal(0.0, 0.2, n)
        m2 = scale * base**2 + rng.exponential(0.3, n)
        m2[rng.random(n) < 0.2] = np.nan  # unsettled: no failure, no value
        sparse = np.full(n, np.nan)
        sparse[[3, 50, 200]] = [1.0, 2.0, 4.0]  # 3 valid values: some resamples have none
        diverged = rng.random(n) < 0.02
        diverged[[3, 50, 200]] = False
        parts.append(
            pd.DataFrame(
                {
                    "controller": c,
                    "sample": np.arange(n),
                    "m1": m1,
                    "m2": m2,
                    "sparse": sparse,
                    "diverged": diverged,
                }
            )
        )
    return pd.concat(parts, ignore_index=True)


def test_describe_matches_the_hand_written_bootstrap(rng):
    df = _mixed_frame(rng)
    metrics = ["m1", "m2", "sparse"]
    n_boot = 20000  # the Monte Carlo error of an endpoint falls as 1 / sqrt(n_boot)
    new = stats.describe(df, metrics, n_boot=n_boot).set_index(["controller", "metric"])
    for c, g in df.groupby("controller", sort=False):
        row = new.loc[c]
        v = g[metrics].to_numpy(np.float64, copy=True)
        v[g["diverged"].to_numpy(bool)] = np.nan
        np.testing.assert_allclose(row["mean"], np.nanmean(v, axis=0), rtol=1e-12)  # the same numbers
        # Same seed: the same index draws (rng.integers(0, n, (b, n)) from default_rng(seed)
        # both), so the endpoints agree far inside the tolerance; another seed: independent
        # resamples, which must agree within bootstrap Monte Carlo error.
        for old_seed, cols in ((0, metrics), (1, ["m1", "m2"])):
            old_lo, old_hi = _old_mean_ci(g, metrics, n_boot, old_seed)
            tol = _endpoint_tolerance(old_lo, old_hi, n_boot)
            for j, m in enumerate(metrics):
                if m in cols:
                    assert abs(row.loc[m, "mean_ci_low"] - old_lo[j]) <= tol[j], (c, m, old_seed)
                    assert abs(row.loc[m, "mean_ci_high"] - old_hi[j]) <= tol[j], (c, m, old_seed)
        # The sparse metric's resamples without a valid value are left out, not a NaN CI.
        assert 1.0 <= row.loc["sparse", "mean_ci_low"] < row.loc["sparse", "mean_ci_high"] <= 4.0


def test_paired_matches_the_hand_written_bootstrap(rng):
    df = _mixed_frame(rng)
    df = df[df["sample"] < 257]  # paired on sample: the samples every controller has
    n_boot = 20000
    new = stats.paired(df, "m2", baseline="b", n_boot=n_boot).set_index("controller")
    wide = df.pivot(index="sample", columns="controller", values="m2")
    bad = df.pivot(index="sample", columns="controller", values="diverged").astype(bool)
    for c in ("a", "c"):
        x, y = wide[c].to_numpy(), wide["b"].to_numpy()
        ok = np.isfinite(x) & np.isfinite(y) & ~bad[c].to_numpy() & ~bad["b"].to_numpy()
        row = new.loc[c]
        assert row.n_pairs == ok.sum()
        assert row.mean_diff == pytest.approx((x - y)[ok].mean(), rel=1e-12)
        assert row.rel_diff == pytest.approx(x[ok].mean() / y[ok].mean() - 1, rel=1e-12)
        assert row.win_rate == pytest.approx(((x < y) + 0.5 * (x == y))[ok].mean(), rel=1e-12)
        got = row[["diff_ci_low", "rel_ci_low", "win_ci_low", "diff_ci_high", "rel_ci_high", "win_ci_high"]]
        for old_seed in (0, 1):
            old = _old_paired_ci(x, y, ok, n_boot, old_seed)  # (2, 3)
            tol = _endpoint_tolerance(old[0], old[1], n_boot)
            assert (np.abs(got.to_numpy(float).reshape(2, 3) - old) <= tol).all(), (c, old_seed)


def _scipy_bootstrap_ci(columns, estimate, *, n_boot, seed, confidence):
    """The CIs as scipy.stats.bootstrap draws them itself (stats.py's way before it drew the
    resamples once per n): the statistic maps scipy's resampled row index to the estimates."""
    n = columns.shape[0]

    def statistic(idx, axis=-1):
        idx = np.moveaxis(np.asarray(idx, np.intp), axis, -1)
        flat = idx.reshape(-1, n)
        counts = np.bincount((flat + (np.arange(len(flat)) * n)[:, None]).ravel(), minlength=flat.size)
        with np.errstate(divide="ignore", invalid="ignore"):
            est = np.asarray(estimate((counts.reshape(-1, n) @ columns).T))
        return est.reshape(*est.shape[:-1], *idx.shape[:-1])

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", sps.DegenerateDataWarning)
        warnings.simplefilter("ignore", RuntimeWarning)
        res = sps.bootstrap(
            (np.arange(n),),
            statistic,
            vectorized=True,
            method="percentile",
            n_resamples=n_boot,
            batch=max(1, stats._BATCH_COUNTS // n),
            confidence_level=confidence,
            rng=np.random.default_rng(seed),
        )
    lo = np.array(res.confidence_interval.low, np.float64, ndmin=1)
    hi = np.array(res.confidence_interval.high, np.float64, ndmin=1)
    nan = np.isnan(lo) | np.isnan(hi)
    if nan.any():  # what stats.py does with resamples that have no valid value
        alpha = (1 - confidence) / 2
        dist = np.asarray(res.bootstrap_distribution).reshape(*lo.shape, -1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanquantile(dist[nan], [alpha, 1 - alpha], axis=-1)
        lo[nan], hi[nan] = q[0], q[1]
    return lo, hi


@pytest.mark.parametrize("n", [2, 257, 3001])  # 3001 samples: resamples in 3 batches
def test_describe_and_paired_give_scipys_own_bootstrap_cis_bit_for_bit(rng, n, monkeypatch):
    df = _mixed_frame(rng)
    if n != 257:
        df = pd.concat(
            [
                g.sample(n, replace=True, random_state=1).assign(sample=np.arange(n))
                for _, g in df.groupby("controller")
            ]
        )
    else:
        df = df[df["sample"] < n]
    metrics = ["m1", "m2", "sparse"]
    ours = stats.describe(df, metrics), stats.paired(df, "m2", baseline="b"), stats.paired(df, "sparse")
    ours_90 = stats.paired(df, "m1", confidence=0.9, seed=7, n_boot=500)
    monkeypatch.setattr(stats, "_bootstrap_ci", _scipy_bootstrap_ci)
    theirs = stats.describe(df, metrics), stats.paired(df, "m2", baseline="b"), stats.paired(df, "sparse")
    for a, b in zip(ours, theirs, strict=True):
        pd.testing.assert_frame_equal(a, b, check_exact=True)
    pd.testing.assert_frame_equal(
        ours_90, stats.paired(df, "m1", confidence=0.9, seed=7, n_boot=500), check_exact=True
    )
    assert ours[0]["mean_ci_low"].notna().any()


# ---------------------------------------------------------------------------
# failures


def test_failures_by_hand():
    df = pd.DataFrame(
        {
            "controller": ["a"] * 4 + ["b"] * 4,
            "sample": list(range(4)) * 2,
            "diverged": [True, False, False, False, False, False, False, False],
            "qp_nonconverged_fraction": [0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan],
            "time_at_limit_roll_fraction": [0.0, 0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0],
            "time_at_limit_yaw_fraction": [0.9, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0],
        }
    )
    out = stats.failures(df).set_index("controller")
    a, b = out.loc["a"], out.loc["b"]
    assert (a.n_samples, a.diverged, a.qp_nonconverged, a.saturated, a.any_failure) == (4, 1, 1, 2, 3)
    assert a.any_failure_fraction == 0.75 and a.saturated_fraction == 0.5
    assert (b.diverged, b.qp_nonconverged, b.saturated, b.any_failure) == (0, 0, 0, 0)  # 0.5 is not above
    assert stats.failures(df, time_at_limit_threshold=0.4).loc[1, "saturated"] == 1


# ---------------------------------------------------------------------------
# sensitivity


def test_sensitivity_against_spearmanr(rng):
    n = 500
    x, noise = rng.random(n), rng.random(n)
    df = _frame({"c": np.exp(3 * x) + 0.3 * rng.random(n)}, x=x, noise=noise, const=np.ones(n))
    df.loc[:2, "diverged"] = True
    out = stats.sensitivity(df, "m", ["x", "noise", "const"]).set_index("parameter")
    keep = np.arange(n) > 2
    for p in ("x", "noise"):
        ref = sps.spearmanr(df[p][keep], df["m"][keep])
        assert out.loc[p, "spearman"] == pytest.approx(ref.statistic, rel=1e-12)
        assert out.loc[p, "p_value"] == pytest.approx(ref.pvalue, rel=1e-6, abs=1e-300)
        assert out.loc[p, "n"] == n - 3
    assert out.loc["noise", "ci_low"] < 0 < out.loc["noise", "ci_high"]
    assert out.loc["x", "ci_low"] > 0.5
    assert np.isnan(out.loc["const", ["spearman", "ci_low", "ci_high", "p_value"]].astype(float)).all()


def test_sensitivity_monotone_is_one_and_ci_is_bonett_wright(rng):
    x = rng.random(100)
    row = stats.sensitivity(_frame({"c": x**3}, x=x), "m", ["x"]).iloc[0]
    assert row.spearman == 1.0 and row.p_value == 0.0
    # Fisher z with the Bonett-Wright SE, by hand at the estimate (r ~ 0.7 here, n = 100).
    y = x + rng.normal(0, 0.28, 100)
    row = stats.sensitivity(_frame({"c": y}, x=x), "m", ["x"], confidence=0.9).iloc[0]
    z, se = np.arctanh(row.spearman), np.sqrt((1 + row.spearman**2 / 2) / (100 - 3))
    np.testing.assert_allclose(
        [row.ci_low, row.ci_high], np.tanh(z + np.array([-1, 1]) * sps.norm.ppf(0.95) * se), rtol=1e-12
    )


# ---------------------------------------------------------------------------
# Saltelli design and Sobol' indices

ISHIGAMI_STUDY = {
    "sampler": {"method": "saltelli", "samples": 2048 * 5, "seed": 5},
    "controllers": {"c": {"type": "pid"}},
    "uncertain": {
        name: {"dist": "uniform", "low": -np.pi, "high": np.pi}
        for name in ("disturbance_phase", "x0_pitch", "x0_roll")
    },
}
ISHIGAMI_PARAMS = ["disturbance_phase", "x0_pitch", "x0_roll"]  # x1, x2, x3 in name order


def _ishigami_frame(study_dict=ISHIGAMI_STUDY):
    design = draw_design(parse_study(study_dict))
    x1, x2, x3 = (design[p] for p in ISHIGAMI_PARAMS)
    a, b = 7.0, 0.1
    y = np.sin(x1) + a * np.sin(x2) ** 2 + b * x3**4 * np.sin(x1)
    return _frame({"c": y}, metric="ish", **design)


def _ishigami_indices(a=7.0, b=0.1):
    """Analytic first-order and total indices of the Ishigami function on U(-pi, pi)^3."""
    v1 = 0.5 * (1 + b * np.pi**4 / 5) ** 2
    v2 = a**2 / 8
    v13 = 8 * b**2 * np.pi**8 / 225
    var = v1 + v2 + v13
    return np.array([v1, v2, 0.0]) / var, np.array([v1 + v13, v2, v13]) / var


def test_saltelli_design_layout():
    n_base, d = 8, 3
    u = unit_design("saltelli", n_base * (d + 2), d, 4)
    ab = unit_design("sobol", n_base, 2 * d, 4)  # the same scrambled Sobol' points in 2d
    blocks = u.reshape(d + 2, n_base, d)
    np.testing.assert_array_equal(blocks[0], ab[:, :d])
    np.testing.assert_array_equal(blocks[1], ab[:, d:])
    for i in range(d):
        expected = ab[:, :d].copy()
        expected[:, i] = ab[:, d + i]
        np.testing.assert_array_equal(blocks[2 + i], expected)


def test_sobol_recovers_the_ishigami_indices():
    df = _ishigami_frame()
    out = stats.sobol(df, "ish", ISHIGAMI_PARAMS[::-1], n_boot=300).set_index("parameter")
    first, total = _ishigami_indices()  # S1 = 0.314, 0.442, 0; ST = 0.558, 0.442, 0.244
    np.testing.assert_allclose(first, [0.3139, 0.4424, 0.0], atol=1e-4)
    np.testing.assert_allclose(total, [0.5576, 0.4424, 0.2437], atol=1e-4)
    est_first, est_total = out.loc[ISHIGAMI_PARAMS, "first_order"], out.loc[ISHIGAMI_PARAMS, "total_order"]
    # N = 2048 base points: the Saltelli (2010) estimators' bootstrap SE here is 0.01 .. 0.03,
    # so 0.06 is 2 .. 6 SE; and every 95% interval covers the analytic value.
    np.testing.assert_allclose(est_first, first, atol=0.06)
    np.testing.assert_allclose(est_total, total, atol=0.06)
    assert (out.loc[ISHIGAMI_PARAMS, "first_ci_low"] <= first).all()
    assert (first <= out.loc[ISHIGAMI_PARAMS, "first_ci_high"]).all()
    assert (out.loc[ISHIGAMI_PARAMS, "total_ci_low"] <= total).all()
    assert (total <= out.loc[ISHIGAMI_PARAMS, "total_ci_high"]).all()
    assert (out.n_base == 2048).all() and (out.n_failed == 0).all()


def test_sobol_matches_scipy_and_its_bootstrap_statistic():
    s = copy.deepcopy(ISHIGAMI_STUDY)
    s["sampler"]["samples"] = 64 * 5
    df = _ishigami_frame(s)
    out = stats.sobol(df, "ish", ISHIGAMI_PARAMS, n_boot=200, seed=9)
    pd.testing.assert_frame_equal(out, stats.sobol(df, "ish", ISHIGAMI_PARAMS, n_boot=200, seed=9))
    y = df["ish"].to_numpy().reshape(5, 64)
    res = sps.sobol_indices(func={"f_A": y[:1], "f_B": y[1:2], "f_AB": y[2:, None]}, n=64)
    np.testing.assert_allclose(out.first_order, res.first_order, rtol=1e-12)
    np.testing.assert_allclose(out.total_order, res.total_order, rtol=1e-12)
    # SobolResult.bootstrap takes no rng and draws from numpy's legacy global state (hence the
    # NPY002 waivers): seed it, redraw the same indices, and the statistic stats.sobol bootstraps
    # gives scipy's bootstrap distribution.
    state = np.random.get_state()  # noqa: NPY002
    try:
        np.random.seed(9)  # noqa: NPY002
        boot = res.bootstrap(confidence_level=0.95, n_resamples=200)
        np.random.seed(9)  # noqa: NPY002
        idx = np.random.randint(0, 64, (200, 64))  # noqa: NPY002
    finally:
        np.random.set_state(state)  # noqa: NPY002
    mine = stats._sobol_statistic(res)(idx)  # (2, d, resamples), one call for all of them
    np.testing.assert_allclose(mine[0], boot.first_order.bootstrap_distribution, rtol=1e-10)
    np.testing.assert_allclose(mine[1], boot.total_order.bootstrap_distribution, rtol=1e-10)
    # The point estimate too (scipy's bootstrap also calls it on the whole data, for BCa).
    np.testing.assert_allclose(stats._sobol_statistic(res)(np.arange(64)), [res.first_order, res.total_order])


def test_sobol_ishigami_against_salib_and_the_analytic_indices():
    from SALib.analyze import sobol as salib_sobol

    df = _ishigami_frame()  # N = 2048 base points of the design a saltelli sweep runs
    ours = stats.sobol(df, "ish", ISHIGAMI_PARAMS, n_boot=300).set_index("parameter").loc[ISHIGAMI_PARAMS]
    # The same outputs in SALib's layout: base point j holds A_j, AB_1j .. AB_dj, B_j in a row.
    y = df["ish"].to_numpy().reshape(5, 2048)
    problem = {"num_vars": 3, "names": ISHIGAMI_PARAMS, "bounds": [[-np.pi, np.pi]] * 3}
    ref = salib_sobol.analyze(
        problem,
        np.column_stack([y[0], *y[2:], y[1]]).ravel(),
        calc_second_order=False,
        num_resamples=1000,
        conf_level=0.95,
        seed=1,  # SALib only seeds a truthy seed
    )
    first, total = _ishigami_indices()
    # Each package's stated 95% interval covers the analytic indices: ours (BCa) and SALib's
    # (estimate +- z SE of its bootstrap).
    for est, lo, hi, sal, sal_half, truth in (
        (ours.first_order, ours.first_ci_low, ours.first_ci_high, ref["S1"], ref["S1_conf"], first),
        (ours.total_order, ours.total_ci_low, ours.total_ci_high, ref["ST"], ref["ST_conf"], total),
    ):
        assert ((lo <= truth) & (truth <= hi)).all()
        assert (np.abs(sal - truth) <= sal_half).all()
        # The two estimates agree within the sum of their CI half-widths.
        assert (np.abs(est - sal) <= (hi - lo) / 2 + sal_half).all()
    # On the same points the two are one estimator (Saltelli 2010 first order, Jansen total,
    # over Var(A u B)) but for the constant they centre the outputs on: SALib the mean of all
    # outputs, scipy that of A and B. Total indices do not depend on it; first-order ones move by
    # exactly (mean_all - mean_AB) * mean(f_AB_i - f_A) / Var(A u B), ours minus SALib's.
    np.testing.assert_allclose(ours.total_order, ref["ST"], rtol=1e-10)
    shift = (y.mean() - y[:2].mean()) * (y[2:] - y[0]).mean(axis=1) / y[:2].var()
    np.testing.assert_allclose(ours.first_order - ref["S1"], shift, rtol=1e-6, atol=1e-14)


def test_sobol_failures_and_non_saltelli_results():
    s = copy.deepcopy(ISHIGAMI_STUDY)
    s["sampler"]["samples"] = 16 * 5
    df = _ishigami_frame(s)
    assert stats.is_saltelli(df, ISHIGAMI_PARAMS) and stats.is_saltelli(parse_study(s))
    df.loc[7, "diverged"] = True
    out = stats.sobol(df, "ish", ISHIGAMI_PARAMS, n_boot=50)
    assert out.first_order.isna().all() and (out.n_failed == 1).all()
    assert stats.sobol(df, "ish", ISHIGAMI_PARAMS, n_boot=50, failure_value=10.0).first_order.notna().all()
    # A subset of the parameters, or another sampler's design, is refused by name.
    assert not stats.is_saltelli(df, ISHIGAMI_PARAMS[:2])
    with pytest.raises(ValueError, match="not a Saltelli design over"):
        stats.sobol(df, "ish", ISHIGAMI_PARAMS[:2])
    s["sampler"]["method"] = "sobol"
    other = _ishigami_frame(s)
    assert not stats.is_saltelli(other, ISHIGAMI_PARAMS) and not stats.is_saltelli(parse_study(s))
    with pytest.raises(ValueError, match="samples 32 .. 47 are not block A with column 'disturbance_phase'"):
        stats.sobol(other, "ish", ISHIGAMI_PARAMS)


@pytest.mark.parametrize(
    "change, needle",
    [
        (
            {"sampler": {"method": "saltelli", "samples": 81}},
            "sampler.samples: with sampler.method = 'saltelli'",
        ),
        (
            {"sampler": {"method": "saltelli", "samples": 15}},
            r"N \* 5 closed loops with N a power of 2 \(e.g. 10 or 20\)",
        ),
        (
            {"uncertain": {**ISHIGAMI_STUDY["uncertain"], "inertia_x": {"dist": "grid", "values": [0.03]}}},
            "uncertain.inertia_x.dist: grid parameters cannot be used with sampler.method = 'saltelli'",
        ),
        ({"uncertain": {}}, "sampler.method: 'saltelli' needs at least one"),
        ({"sampler": {"method": "sobolx"}}, "sampler.method: must be one of random, sobol, lhs, saltelli"),
    ],
)
def test_saltelli_study_errors(change, needle):
    s = {**copy.deepcopy(ISHIGAMI_STUDY), **change}
    with pytest.raises(StudyError, match=needle):
        parse_study(s)


def test_saltelli_samples_override_is_checked():
    study = parse_study(ISHIGAMI_STUDY)
    assert study.with_overrides(samples=32 * 5).sampler.samples == 160
    with pytest.raises(StudyError, match="^samples: with sampler.method = 'saltelli'"):
        study.with_overrides(samples=100)


# ---------------------------------------------------------------------------
# convergence


def test_convergence_ci_shrinks_like_one_over_sqrt_n(rng):
    x = rng.exponential(1.0, 4096)
    out = stats.convergence(_frame({"c": x}), "m")
    assert out.n.iloc[0] == 8 and out.n.iloc[-1] == 4096 and out.n.is_monotonic_increasing
    last = out.iloc[-1]
    np.testing.assert_allclose(
        [last.ci_low, last.ci_high], sps.t.interval(0.95, 4095, loc=x.mean(), scale=sps.sem(x)), rtol=1e-12
    )
    # width * sqrt(n) estimates 2 t s, s -> 1: constant within sampling noise of s (~15% at n >= 64).
    big = out[out.n >= 64]
    scaled = (big.ci_high - big.ci_low) * np.sqrt(big.n)
    np.testing.assert_allclose(scaled, 2 * 1.96, rtol=0.2)
    pts = stats.convergence(_frame({"c": x}), "m", points=[100, 400])
    w = (pts.ci_high - pts.ci_low).to_numpy()
    assert w[1] / w[0] == pytest.approx(0.5, rel=0.2)


@pytest.mark.quick
@pytest.mark.parametrize(("k", "n"), [(0, 1024), (1, 10), (20, 1024), (7, 7), (3, 5000)])
def test_the_failure_probability_s_exact_interval(k, n):
    """Clopper-Pearson from the beta distribution's quantiles (the definition, not scipy's binomtest):
    [B(0.025; k, n - k + 1), B(0.975; k + 1, n - k)]; with no failure the one-sided bound solving
    (1 - p)^n = 0.05."""
    from scipy.stats import beta

    p, low, high = stats.failure_probability(k, n)
    if k == 0:
        assert (p, low) == (0.0, 0.0) and high == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)
        assert (1 - high) ** n == pytest.approx(0.05, rel=1e-9)
        assert stats.describe_probability(k, n) == f"p < {high:.2g}"
        return
    assert p == k / n
    assert low == pytest.approx(beta.ppf(0.025, k, n - k + 1), rel=1e-9)
    want_high = 1.0 if k == n else beta.ppf(0.975, k + 1, n - k)
    assert high == pytest.approx(want_high, rel=1e-9)


def test_conditional_failure_rates_of_a_parameter_with_one_value():
    """A parameter held at one value (a `grid` of one, a fixed column): one bin, both edges that value."""

    res = pd.DataFrame(
        {"controller": "pid", "sample": range(4), "failed": [True, False, False, True], "j": 0.029}
    )
    (row,) = stats.conditional_failure_rates(res, ["j"]).itertuples()
    assert (row.low, row.high, row.n, row.failed) == (0.029, 0.029, 4, 2)
