"""Statistics of a sweep's results: confidence intervals, paired comparisons, failures, sensitivity.

One module for the statistics the report and the claims share: every function follows the
conventions below, which a split would have to restate.

Every function takes the results frame of a sweep
(``results.parquet``: one row per (controller, sample)) and returns a tidy
frame, one row per (controller, ...). Host side: numpy, pandas and scipy.

Conventions shared by every function:

- A value is *valid* when its sample did not diverge and it is finite (an
  unsettled ``settling_time_s`` is NaN). Statistics are over valid values;
  diverged samples are counted (``n_failed``), never averaged in.
- Metrics are lower-is-better; "worst" is the largest value.
- Bootstrap CIs are ``scipy.stats.bootstrap``'s percentile intervals from ``n_boot`` resamples of
  the *samples* (all of a controller's rows, valid or not), drawn from
  ``numpy.random.default_rng(seed)``; the statistic of a resample is taken over its valid values.
  Since the resamples depend on nothing else, they are drawn once per number of samples (as scipy
  draws them) and every CI takes its interval as scipy does; the CIs are scipy's own, bit for bit
  (``tests/test_stats.py``).
  What is resampled is the sample index, as ``paired=True`` does inside scipy, so every column of a
  resample takes the same samples: the resamples depend only on ``seed``, ``n_boot`` and the
  number of samples, and every metric and every controller of a sweep sees the same resamples
  (common random numbers again, which keeps the CIs of paired quantities consistent). Means are
  linear in the resample counts, so the statistic turns a batch of resampled indices into counts
  and all its sums into one matrix product.
- Comparisons are paired on ``sample``: every controller saw the same plants.
"""

from __future__ import annotations

import functools
import math
import re
import warnings

import numpy as np
import pandas as pd
from scipy import stats as sps

from jaxquad.study.columns import SUMMARY_METRICS
from jaxquad.study.spec import saltelli_base_points

#: A batch of bootstrap resamples holds about this many resampled indices (bounds memory: a few
#: arrays of 8 bytes per index).
_BATCH_COUNTS = 2**21
#: Resample counts of at most this many entries (32 MiB of float64: 2000 resamples of 2048 rows)
#: are kept for the next CI over as many rows; larger ones are drawn again, a batch at a time.
_CACHED_COUNTS = 2**22
_SATURATION = re.compile(r"^time_at_limit(_\w+)?_fraction$")


# ---------------------------------------------------------------------------
# Shared helpers.


def _groups(results: pd.DataFrame):
    """(controller, rows sorted by sample) in the order controllers first appear."""
    for controller in results["controller"].unique():
        g = results[results["controller"] == controller]
        yield controller, g.sort_values("sample", kind="stable")


def _valid(g: pd.DataFrame, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """(values, valid) of one metric: float64 (n,), and not diverged and finite (n,) bool."""
    if metric not in g:
        raise ValueError(f"metric {metric!r} is not a column of the results")
    v = g[metric].to_numpy(np.float64, na_value=np.nan)
    ok = ~g["diverged"].to_numpy(bool) & np.isfinite(v)
    return np.where(ok, v, 0.0), ok


def _draw_counts(n: int, n_boot: int, seed: int):
    """How often each of ``n`` rows is drawn in each resample, (b, n) float64 per batch:
    ``scipy.stats.bootstrap``'s resamples of n rows, drawn as it draws them (batches of
    ``_BATCH_COUNTS // n`` resamples, each ``rng.integers(0, n, (b, n))`` from
    ``numpy.random.default_rng(seed)``)."""
    rng = np.random.default_rng(seed)
    batch = max(1, _BATCH_COUNTS // n)
    for k in range(0, n_boot, batch):
        b = min(batch, n_boot - k)
        idx = rng.integers(0, n, (b, n))
        counts = np.bincount((idx + (np.arange(b) * n)[:, None]).ravel(), minlength=b * n)
        # float64: the product with the columns is the same as with integer counts, without a cast.
        counts = counts.reshape(b, n).astype(np.float64)
        counts.setflags(write=False)  # shared by the calls of _cached_counts
        yield counts


@functools.lru_cache(maxsize=3)
def _cached_counts(n: int, n_boot: int, seed: int) -> tuple[np.ndarray, ...]:
    return tuple(_draw_counts(n, n_boot, seed))


def _resample_counts(n: int, n_boot: int, seed: int):
    """:func:`_draw_counts`, kept for the next CI over as many rows up to :data:`_CACHED_COUNTS`
    entries: they depend on nothing else, and a report takes about 120 CIs over the same rows."""
    if n * n_boot <= _CACHED_COUNTS:
        return _cached_counts(n, n_boot, seed)
    return _draw_counts(n, n_boot, seed)


def _bootstrap_ci(
    columns: np.ndarray, estimate, *, n_boot: int, seed: int, confidence: float
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile CIs (each ``estimate``'s shape) of ``estimate(sums)`` over resamples of the rows.

    What ``scipy.stats.bootstrap(..., method="percentile", vectorized=True)`` computes from
    ``numpy.random.default_rng(seed)`` for a statistic of the resampled row index (n >= 2 rows),
    with its resamples drawn once per n (:func:`_resample_counts`): a resample's sums (c, b) of
    ``columns`` (n, c) are its counts times the columns, and ``estimate`` maps them to the
    estimates (..., b); the interval is ``scipy.stats.quantile`` of those at (1 -/+ confidence) / 2,
    as scipy takes it. ``tests/test_stats.py`` checks the CIs equal to scipy's own, bit for bit.

    Percentile, not BCa: (1) BCa's acceleration is a jackknife, n more evaluations of the statistic
    over n - 1 rows each, which at 10^4 samples costs several times the 2000 resamples; (2) for a
    mean over hundreds of samples its bias and skewness corrections are small next to the
    interval; (3) its acceleration is 0 / 0 (NaN) when every jackknife estimate is the same, as
    for a win rate of 1, where the percentile interval is the right degenerate one ([1, 1]); and
    (4) the reports of run folders already written keep their CIs.
    """
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        # An infinite replicate (a ratio over a resample whose baseline mean is 0) may warn.
        warnings.simplefilter("ignore", RuntimeWarning)
        parts = [np.asarray(estimate((c @ columns).T)) for c in _resample_counts(len(columns), n_boot, seed)]
        dist = np.concatenate(parts, axis=-1)
        alpha = (1 - confidence) / 2
        level = np.asarray(alpha, dtype=dist.dtype)
        ci = sps.quantile(dist, np.stack((level, 1 - level), axis=-1), axis=-1)
    lo = np.array(ci[..., 0], np.float64, ndmin=1)
    hi = np.array(ci[..., 1], np.float64, ndmin=1)
    nan = np.isnan(lo) | np.isnan(hi)
    if nan.any():
        # A resample with no valid value has no mean (0 / 0) and the percentile interval then
        # propagates NaN. Such resamples are left out (the bootstrap conditional on one valid
        # value, as these CIs always were), by the quantile scipy takes (linear) ignoring NaN; a
        # column whose every resample is NaN stays NaN.
        dist = dist.reshape(*lo.shape, -1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            q = np.nanquantile(dist[nan], [alpha, 1 - alpha], axis=-1)
        lo[nan], hi[nan] = q[0], q[1]
    return lo, hi


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return num / den


def cvar(values: np.ndarray, level: float = 0.95) -> float:
    """Conditional value at risk: the mean of the worst (largest) fraction 1 - level of ``values``.

    The exact tail mean of the empirical distribution: with k = (1 - level) n, the floor(k)
    largest values count fully and the next one with weight k - floor(k) (Rockafellar and
    Uryasev 2002), so CVaR is continuous in ``level`` and equals the maximum when k <= 1.
    """
    v = np.sort(np.asarray(values, np.float64))[::-1]
    if len(v) == 0:
        return np.nan
    k = (1 - level) * len(v)
    if k <= 1:
        return float(v[0])
    whole = int(np.floor(k))
    tail = v[:whole].sum() + (k - whole) * (v[whole] if whole < len(v) else 0.0)
    return float(tail / k)


def _check_confidence(confidence: float) -> None:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


# ---------------------------------------------------------------------------
# Distributions of each metric.

DESCRIBE_COLUMNS = (
    "controller",
    "metric",
    "n_samples",
    "n_used",
    "n_failed",
    "mean",
    "mean_ci_low",
    "mean_ci_high",
    "std",
    "median",
    "p95",
    "p99",
    "worst",
    "cvar",
)


def describe(
    results: pd.DataFrame,
    metrics: list[str] | tuple[str, ...] | None = None,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
    cvar_level: float = 0.95,
) -> pd.DataFrame:
    """Per (controller, metric): the distribution over valid samples, with a CI of the mean.

    Args:
        results: the sweep's results frame.
        metrics: metric columns; None: those of :data:`jaxquad.study.columns.SUMMARY_METRICS` present.
        confidence: level of the bootstrap percentile CI of the mean (module docstring).
        n_boot: bootstrap resamples; 0: no CI (NaN), for a summary that needs none.
        seed: seed of the resamples.
        cvar_level: CVaR is the mean of the worst ``1 - cvar_level`` fraction (:func:`cvar`).

    Returns:
        One row per (controller, metric): ``n_samples`` (all rows), ``n_used`` (valid),
        ``n_failed`` (diverged), ``mean``, ``mean_ci_low``, ``mean_ci_high``, ``std`` (ddof 1),
        ``median``, ``p95``, ``p99`` (``numpy.percentile``, linear), ``worst`` (max), ``cvar``.
        Statistics of a metric with no valid value are NaN; the CI needs 2 valid values.
    """
    _check_confidence(confidence)
    if metrics is None:
        metrics = [m for m in SUMMARY_METRICS if m in results]
    groups = list(_groups(results))
    # Controllers with the same number of samples share one bootstrap: one call for all their metrics.
    by_n: dict[int, list[int]] = {}
    for i, (_, g) in enumerate(groups):
        by_n.setdefault(len(g), []).append(i)
    cols = [[_valid(g, m) for m in metrics] for _, g in groups]
    cis: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for n, members in by_n.items():
        if n < 2 or not metrics or n_boot == 0:
            continue
        # Columns: the valid values of every (member, metric), then their valid counts.
        values = [v for i in members for v, _ in cols[i]]
        counts = [ok for i in members for _, ok in cols[i]]
        k = len(values)
        lo, hi = _bootstrap_ci(
            np.column_stack(values + counts).astype(np.float64),
            lambda s, k=k: _ratio(s[:k], s[k:]),
            n_boot=n_boot,
            seed=seed,
            confidence=confidence,
        )
        for j, i in enumerate(members):
            part = slice(j * len(metrics), (j + 1) * len(metrics))
            cis[i] = lo[part], hi[part]
    rows = []
    for i, (controller, g) in enumerate(groups):
        n_failed = int(g["diverged"].to_numpy(bool).sum())
        lo, hi = cis.get(i, (None, None))
        for j, metric in enumerate(metrics):
            v, ok = cols[i][j]
            v = v[ok]
            row = {"controller": controller, "metric": metric, "n_samples": len(g), "n_used": len(v)}
            row["n_failed"] = n_failed
            row.update(dict.fromkeys(DESCRIBE_COLUMNS[5:], np.nan))
            if len(v):
                row.update(
                    mean=v.mean(),
                    median=np.median(v),
                    p95=np.percentile(v, 95),
                    p99=np.percentile(v, 99),
                    worst=v.max(),
                    cvar=cvar(v, cvar_level),
                )
            if len(v) > 1:
                row.update(std=v.std(ddof=1))
                if lo is not None:
                    row.update(mean_ci_low=lo[j], mean_ci_high=hi[j])
            rows.append(row)
    return pd.DataFrame(rows, columns=DESCRIBE_COLUMNS)


# ---------------------------------------------------------------------------
# Paired comparisons.

PAIRED_COLUMNS = (
    "controller",
    "baseline",
    "metric",
    "n_pairs",
    "mean_diff",
    "diff_ci_low",
    "diff_ci_high",
    "rel_diff",
    "rel_ci_low",
    "rel_ci_high",
    "win_rate",
    "win_ci_low",
    "win_ci_high",
)


def paired(
    results: pd.DataFrame,
    metric: str,
    *,
    baseline: str | None = None,
    confidence: float = 0.95,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Paired differences of ``metric`` between controllers, over samples where both are valid.

    Args:
        results: the sweep's results frame.
        metric: one metric column.
        baseline: compare every other controller with this one; None: all ordered pairs.
        confidence: level of the bootstrap percentile CIs.
        n_boot, seed: bootstrap resamples of the samples (module docstring); every pair and
            every statistic uses the same resamples.

    Returns:
        One row per (controller, baseline): ``n_pairs``; ``mean_diff`` = mean(controller -
        baseline) (negative: the controller is better); ``rel_diff`` = mean(controller) /
        mean(baseline) - 1 over the pairs; ``win_rate``, the fraction of pairs where the
        controller is lower (ties count half); each with ``*_ci_low`` / ``*_ci_high``.
    """
    _check_confidence(confidence)
    controllers = list(results["controller"].unique())
    if baseline is not None and baseline not in controllers:
        raise ValueError(f"baseline: no controller {baseline!r}; the results have {', '.join(controllers)}")
    pairs = [(c, b) for c in controllers for b in (controllers if baseline is None else [baseline]) if c != b]
    if metric not in results:
        raise ValueError(f"metric {metric!r} is not a column of the results")
    wide = results.pivot(index="sample", columns="controller", values=metric).astype(np.float64)
    diverged = results.pivot(index="sample", columns="controller", values="diverged")
    valid = wide.notna() & np.isfinite(wide) & diverged.eq(False)
    if not pairs or wide.empty:
        return pd.DataFrame(columns=PAIRED_COLUMNS)
    x = wide[[c for c, _ in pairs]].to_numpy()
    y = wide[[b for _, b in pairs]].to_numpy()
    ok = valid[[c for c, _ in pairs]].to_numpy() & valid[[b for _, b in pairs]].to_numpy()
    x, y = np.where(ok, x, 0.0), np.where(ok, y, 0.0)
    win = np.where(ok, (x < y) + 0.5 * (x == y), 0.0)
    # Columns: pairs, then sums of controller, baseline and wins, all over the valid pairs.
    terms = np.stack([ok.astype(np.float64), x, y, win])  # (4, n, P)
    n, n_p = terms.shape[1], len(pairs)

    def estimates(s):  # sums (4 P, ...) -> mean_diff, rel_diff, win_rate (3, P, ...)
        count, sx, sy, sw = s.reshape(4, n_p, *s.shape[1:])
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.stack([(sx - sy) / count, sx / sy - 1, sw / count])

    point = estimates(terms.sum(axis=1).reshape(-1))
    lo = hi = np.full((3, n_p), np.nan)
    if n >= 2 and n_boot > 0:
        # Every pair and statistic takes the same resampled samples: the pairing of the design.
        columns = np.concatenate(terms, axis=1)  # (n, 4 P)
        lo, hi = _bootstrap_ci(columns, estimates, n_boot=n_boot, seed=seed, confidence=confidence)
    n_pairs_all = terms[0].sum(axis=0)
    rows = []
    for p, (c, b) in enumerate(pairs):
        n_pairs = int(n_pairs_all[p])
        row = {"controller": c, "baseline": b, "metric": metric, "n_pairs": n_pairs}
        for s, name in enumerate(("diff", "rel", "win")):
            key = {"diff": "mean_diff", "rel": "rel_diff", "win": "win_rate"}[name]
            ci_ok = n_pairs > 1
            row[key] = point[s, p] if n_pairs else np.nan
            row[f"{name}_ci_low"] = lo[s, p] if ci_ok else np.nan
            row[f"{name}_ci_high"] = hi[s, p] if ci_ok else np.nan
        rows.append(row)
    return pd.DataFrame(rows, columns=PAIRED_COLUMNS)


# ---------------------------------------------------------------------------
# Failures.


def failures(results: pd.DataFrame, *, time_at_limit_threshold: float = 0.5) -> pd.DataFrame:
    """Per controller: how many samples failed, and how.

    Args:
        results: the sweep's results frame.
        time_at_limit_threshold: a sample is ``saturated`` when the fraction of steps an input
            sits at its limit exceeds this on any axis (``time_at_limit_*_fraction``).

    Returns:
        One row per controller: ``n_samples``; counts ``diverged``, ``qp_nonconverged`` (at
        least one QP missed its tolerance: ``qp_nonconverged_fraction > 0``), ``saturated`` and
        ``any_failure`` (any of the three); and each count over ``n_samples`` as ``*_fraction``.
        A column missing from the results (no QP for a PID-only sweep) counts no failure.
    """
    saturation_cols = [c for c in results.columns if _SATURATION.match(c)]
    rows = []
    for controller, g in _groups(results):
        diverged = g["diverged"].to_numpy(bool)
        qp = np.zeros(len(g), bool)
        if "qp_nonconverged_fraction" in g:
            qp = g["qp_nonconverged_fraction"].to_numpy(np.float64, na_value=np.nan) > 0
        saturated = np.zeros(len(g), bool)
        for c in saturation_cols:
            saturated |= g[c].to_numpy(np.float64, na_value=np.nan) > time_at_limit_threshold
        counts = {
            "diverged": diverged,
            "qp_nonconverged": qp,
            "saturated": saturated,
            "any_failure": diverged | qp | saturated,
        }
        row = {"controller": controller, "n_samples": len(g)}
        row.update({k: int(v.sum()) for k, v in counts.items()})
        row.update({f"{k}_fraction": v.mean() if len(g) else np.nan for k, v in counts.items()})
        rows.append(row)
    order = ["diverged", "qp_nonconverged", "saturated", "any_failure"]
    columns = ["controller", "n_samples", *order, *(f"{k}_fraction" for k in order)]
    return pd.DataFrame(rows, columns=columns)


def failure_probability(k: int, n: int, level: float = 0.95) -> tuple[float, float, float]:
    """(estimate, low, high) of a failure probability from ``k`` failures in ``n`` independent loops:
    k / n and the exact (Clopper-Pearson) interval at ``level`` (scipy's binomial test). With no
    failure the interval is one-sided, [0, 1 - (1 - level)^(1/n)], the bound "p < 2.9e-3" of 0 in
    1,024 at 95% (a two-sided interval would spend half its level on a lower end that is 0 anyway)."""
    if n <= 0:
        return math.nan, math.nan, math.nan
    if k == 0:
        return 0.0, 0.0, 1.0 - (1.0 - level) ** (1.0 / n)
    ci = sps.binomtest(int(k), int(n)).proportion_ci(confidence_level=level, method="exact")
    return k / n, float(ci.low), float(ci.high)


def describe_probability(k: int, n: int, level: float = 0.95) -> str:
    """:func:`failure_probability` as a report writes it: ``p < 0.0029`` for no failure in 1,024,
    ``p = 0.0195 [0.012, 0.03]`` for 20."""
    p, low, high = failure_probability(k, n, level)
    if not math.isfinite(p):
        return "-"
    if k == 0:
        return f"p < {high:.2g}"
    return f"p = {p:.3g} [{low:.2g}, {high:.2g}]"


def conditional_failure_rates(results: pd.DataFrame, params, *, bins: int = 4) -> pd.DataFrame:
    """Where failure lies: per controller and sampled parameter, the failure rate of the samples in
    each of ``bins`` equal-count bins of the parameter (its quantiles over the controller's samples),
    with the exact 95% interval of :func:`failure_probability`. ``results`` must have ``failed`` (a
    sweep of a study with ``[failure]``). ``spread`` is the largest rate less the smallest: the
    parameters a failure hinges on come first, per controller."""
    rows = []
    for controller, g in _groups(results):
        failed = g["failed"].to_numpy(bool)
        for p in params:
            x = g[p].to_numpy(np.float64)
            edges = np.unique(np.quantile(x, np.linspace(0, 1, bins + 1)))
            which = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, max(len(edges) - 2, 0))
            for b in range(max(len(edges) - 1, 1)):
                inside = which == b
                n, k = int(inside.sum()), int(failed[inside].sum())
                rate, low, high = failure_probability(k, n)
                # One distinct value: one bin, both of its edges that value.
                lo_edge = float(edges[b])
                hi_edge = float(edges[b + 1]) if len(edges) > 1 else lo_edge
                rows.append(
                    {
                        "controller": controller,
                        "parameter": p,
                        "bin": b,
                        "low": lo_edge,
                        "high": hi_edge,
                        "n": n,
                        "failed": k,
                        "rate": rate,
                        "ci_low": low,
                        "ci_high": high,
                    }
                )
    out = pd.DataFrame(
        rows,
        columns=["controller", "parameter", "bin", "low", "high", "n", "failed", "rate", "ci_low", "ci_high"],
    )
    spread = out.groupby(["controller", "parameter"])["rate"].agg(lambda r: r.max() - r.min())
    out["spread"] = [spread[(c, p)] for c, p in zip(out["controller"], out["parameter"], strict=True)]
    first = {c: i for i, c in enumerate(results["controller"].unique())}
    out["_order"] = out["controller"].map(first)
    out = out.sort_values(
        ["_order", "spread", "parameter", "bin"], ascending=[True, False, True, True], kind="stable"
    )
    return out.drop(columns="_order").reset_index(drop=True)


# ---------------------------------------------------------------------------
# Sensitivity: rank correlations and Sobol' indices.

SENSITIVITY_COLUMNS = ("controller", "parameter", "metric", "spearman", "ci_low", "ci_high", "p_value", "n")
#: The fewest valid samples :func:`sensitivity` correlates (its CI's SE divides by n - 3).
SPEARMAN_MIN_SAMPLES = 4


def _spearman(x: np.ndarray, y: np.ndarray) -> np.float64:
    """Pearson correlation of the ranks (ties: average ranks); NaN if either is constant."""
    rx, ry = sps.rankdata(x), sps.rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    den = np.sqrt((rx**2).sum() * (ry**2).sum())
    return np.clip((rx * ry).sum() / den, -1.0, 1.0) if den > 0 else np.float64(np.nan)


def sensitivity(
    results: pd.DataFrame, metric: str, params: list[str] | tuple[str, ...], *, confidence: float = 0.95
) -> pd.DataFrame:
    """Spearman rank correlation of ``metric`` with each parameter, per controller.

    The CI is Fisher's z = artanh(r) +- z_{(1+confidence)/2} * SE, back-transformed, with the
    Bonett-Wright SE sqrt((1 + r^2 / 2) / (n - 3)) (Bonett and Wright 2000, Psychometrika
    65:23). Their simulations give near-nominal coverage for n >= 25 also at large |rho|, where
    the older Fieller SE sqrt(1.06 / (n - 3)) is too narrow; it is closed form, so it needs no
    seed and costs nothing next to a bootstrap. ``p_value``: two-sided test of rho = 0 by
    t = r sqrt((n - 2) / (1 - r^2)) with n - 2 degrees of freedom (as ``scipy.stats.spearmanr``).

    Args:
        results: the sweep's results frame.
        metric: one metric column; only valid samples (module docstring) enter.
        params: parameter columns (the study's ``[uncertain.*]`` names).
        confidence: level of the CI.

    Returns:
        One row per (controller, parameter): ``spearman``, ``ci_low``, ``ci_high``, ``p_value``,
        ``n`` (samples used). A constant parameter or metric, or n < :data:`SPEARMAN_MIN_SAMPLES`, gives NaN.
    """
    _check_confidence(confidence)
    missing = [p for p in params if p not in results]
    if missing:
        raise ValueError(f"params: {', '.join(missing)} not columns of the results")
    z_crit = sps.norm.ppf((1 + confidence) / 2)
    rows = []
    for controller, g in _groups(results):
        v, ok = _valid(g, metric)
        for p in params:
            x = g[p].to_numpy(np.float64, na_value=np.nan)
            use = ok & np.isfinite(x)
            n = int(use.sum())
            r = _spearman(x[use], v[use]) if n >= SPEARMAN_MIN_SAMPLES else np.nan
            lo = hi = pv = np.nan
            if np.isfinite(r):
                with np.errstate(divide="ignore", invalid="ignore"):
                    z, se = np.arctanh(r), np.sqrt((1 + r**2 / 2) / (n - 3))
                    lo, hi = np.tanh(z - z_crit * se), np.tanh(z + z_crit * se)
                    t = r * np.sqrt((n - 2) / (1 - r**2))
                pv = float(2 * sps.t.sf(abs(t), n - 2))
            rows.append(
                {
                    "controller": controller,
                    "parameter": p,
                    "metric": metric,
                    "spearman": r,
                    "ci_low": lo,
                    "ci_high": hi,
                    "p_value": pv,
                    "n": n,
                }
            )
    return pd.DataFrame(rows, columns=SENSITIVITY_COLUMNS)


def _saltelli_base(g: pd.DataFrame, names: list[str]) -> int:
    """N of the Saltelli design (:mod:`jaxquad.study.design`) that one controller's rows hold.

    Raises:
        ValueError: naming what is not a Saltelli design over ``names``.
    """
    d = len(names)
    samples = g["sample"].to_numpy()
    if not np.array_equal(samples, np.arange(len(g))):
        raise ValueError("not a Saltelli design: the samples are not exactly 0 .. n-1 once each")
    base = saltelli_base_points(len(g), d)
    if base is None:
        raise ValueError(
            f"not a Saltelli design over the {d} parameters {', '.join(names)}: {len(g)} samples "
            f"is not N * (d + 2) = N * {d + 2} with N a power of 2 (sampler.method = 'saltelli'; "
            "params must be all the study's uncertain parameters)"
        )
    x = g[names].to_numpy(np.float64).reshape(d + 2, base, d)
    a, b = x[0], x[1]
    for i in range(d):
        expected = a.copy()
        expected[:, i] = b[:, i]
        if not np.array_equal(x[2 + i], expected, equal_nan=True):
            raise ValueError(
                f"not a Saltelli design over {', '.join(names)}: samples {(2 + i) * base} .. "
                f"{(3 + i) * base - 1} are not block A with column {names[i]!r} from block B "
                "(params must be all the study's uncertain parameters)"
            )
    return base


def is_saltelli(results, params: list[str] | tuple[str, ...] | None = None) -> bool:
    """Whether :func:`sobol` can analyse these results.

    Args:
        results: a :class:`jaxquad.study.Study` (checks its sampler and sample count), or a
            results frame (checks that every controller's rows hold the blocks over ``params``).
        params: for a frame, all the design's parameters (``list(study.uncertain_dict)``).
    """
    if hasattr(results, "sampler"):
        d = len(results.uncertain)
        return (
            results.sampler.method == "saltelli"
            and saltelli_base_points(results.sampler.samples, d) is not None
        )
    if params is None:
        raise TypeError("is_saltelli: a results frame needs params (all the design's parameters)")
    names = sorted(params)
    if any(p not in results for p in names) or len(results) == 0:
        return False
    try:
        for _, g in _groups(results):
            _saltelli_base(g, names)
    except ValueError:
        return False
    return True


SOBOL_COLUMNS = (
    "controller",
    "parameter",
    "metric",
    "first_order",
    "first_ci_low",
    "first_ci_high",
    "total_order",
    "total_ci_low",
    "total_ci_high",
    "n_base",
    "n_failed",
)


def sobol(
    results: pd.DataFrame,
    metric: str,
    params: list[str] | tuple[str, ...],
    *,
    confidence: float = 0.95,
    n_boot: int = 999,
    seed: int = 0,
    failure_value: float | None = None,
) -> pd.DataFrame:
    """Sobol' first-order and total indices of ``metric``, per controller, from a Saltelli design.

    The blocks A, B, AB_i are read back from ``sample`` (layout in :mod:`jaxquad.study.design`);
    the indices are ``scipy.stats.sobol_indices(func={"f_A", "f_B", "f_AB"})`` (Saltelli 2010
    estimators). CIs are BCa bootstrap intervals over the N base points: the statistic and
    method of ``SobolResult.bootstrap`` (the result's own estimator on its centred outputs;
    tests/test_stats.py checks it against that method, and the indices against SALib), run
    through ``scipy.stats.bootstrap`` with ``numpy.random.default_rng(seed)``, because
    ``SobolResult.bootstrap`` draws from numpy's global state and so cannot be seeded without
    changing other code's random numbers.

    Failures: an index needs the metric at every point of the design, so a controller with
    diverged or non-finite samples gets NaN indices (``n_failed`` says how many), unless
    ``failure_value`` is given: those samples then take that value (a finite penalty, e.g. the
    metric's worst valid value or the divergence bound), and the indices describe the
    metric with failures scored as that value. A metric that is the same at every point has no
    variance to apportion: NaN indices too.

    Args:
        results: a sweep of a ``sampler.method = "saltelli"`` study.
        metric: one metric column.
        params: all the design's parameters (``list(study.uncertain_dict)``), in any order.
        confidence: level of the CIs.
        n_boot: bootstrap resamples.
        seed: seed of the resamples.
        failure_value: the value given to failed samples; None: NaN indices.

    Returns:
        One row per (controller, parameter): ``first_order``, ``first_ci_low``,
        ``first_ci_high``, ``total_order``, ``total_ci_low``, ``total_ci_high``, ``n_base`` (N),
        ``n_failed``.

    Raises:
        ValueError: the results are not a Saltelli design over ``params``.
    """
    _check_confidence(confidence)
    names = sorted(params)
    missing = [p for p in names if p not in results]
    if missing:
        raise ValueError(f"params: {', '.join(missing)} not columns of the results")
    d = len(names)
    rows = []
    for controller, g in _groups(results):
        base = _saltelli_base(g, names)
        v, ok = _valid(g, metric)
        n_failed = int((~ok).sum())
        est = np.full((2, d), np.nan)
        lo = hi = np.full((2, d), np.nan)
        v = np.where(ok, v, np.nan if failure_value is None else failure_value)
        # Without variance there is nothing to apportion: scipy's estimators would give 0 for 0 / 0.
        if (n_failed == 0 or failure_value is not None) and v.max() > v.min():
            f = v.reshape(d + 2, base)
            res = sps.sobol_indices(func={"f_A": f[:1], "f_B": f[1:2], "f_AB": f[2:, None]}, n=base)
            est = np.stack([res.first_order, res.total_order]).reshape(2, d)
            lo, hi = _sobol_ci(res, confidence, n_boot, seed)
        for i, p in enumerate(names):
            rows.append(
                {
                    "controller": controller,
                    "parameter": p,
                    "metric": metric,
                    "first_order": est[0, i],
                    "first_ci_low": lo[0, i],
                    "first_ci_high": hi[0, i],
                    "total_order": est[1, i],
                    "total_ci_low": lo[1, i],
                    "total_ci_high": hi[1, i],
                    "n_base": base,
                    "n_failed": n_failed,
                }
            )
    return pd.DataFrame(rows, columns=SOBOL_COLUMNS)


def _sobol_statistic(res):
    """The statistic of ``SobolResult.bootstrap``, vectorised: indices (2, d, ...) of resamples idx (..., N).

    ``SobolResult.bootstrap`` applies the result's estimator (``_indices_method``, Saltelli 2010
    unless ``sobol_indices`` was given another) to the base points idx of its outputs as
    ``sobol_indices`` left them (centred once on the mean of A and B, Sobol' and Levitan 1999).
    It is not vectorised (scipy loops over the resamples); here each resample is one output of
    the estimator's ``(s, n)`` layout, so a batch of resamples is one call. ``_indices_method``
    and ``_f_*`` are private attributes of ``SobolResult``, the ones its bootstrap reads;
    tests/test_stats.py checks this statistic against that method, so it fails if they change.
    """
    f_a, f_b, f_ab = res._f_A[0], res._f_B[0], res._f_AB[:, 0]  # (N,), (N,), (d, N)
    d = f_ab.shape[0]

    def statistic(idx, axis=-1):
        idx = np.moveaxis(np.asarray(idx, np.intp), axis, -1)
        flat = idx.reshape(-1, idx.shape[-1])  # (b, m): resample j is output j
        with np.errstate(divide="ignore", invalid="ignore"):
            est = np.asarray(res._indices_method(f_a[flat], f_b[flat], f_ab[:, flat]))
        est = est.reshape(2, len(flat), d)  # undo the estimator's squeeze of b == 1 or d == 1
        return np.moveaxis(est, 1, -1).reshape(2, d, *idx.shape[:-1])

    return statistic


def _sobol_ci(res, confidence: float, n_boot: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """BCa CIs (2, d) of the indices of a ``SobolResult``, resampling its N base points."""
    n, d = res._f_A.shape[-1], res._f_AB.shape[0]
    with warnings.catch_warnings():  # a constant metric: degenerate bootstrap, NaN CIs
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", sps.DegenerateDataWarning)
        boot = sps.bootstrap(
            (np.arange(n),),
            _sobol_statistic(res),
            vectorized=True,
            method="BCa",
            n_resamples=n_boot,
            # A batch gathers (d + 2) outputs per index, for the resamples and for BCa's jackknife.
            batch=max(1, _BATCH_COUNTS // ((d + 2) * n)),
            confidence_level=confidence,
            rng=np.random.default_rng(seed),
        )
    return np.asarray(boot.confidence_interval.low), np.asarray(boot.confidence_interval.high)


# ---------------------------------------------------------------------------
# Convergence of the Monte Carlo estimate.

CONVERGENCE_COLUMNS = ("controller", "metric", "n", "n_used", "mean", "ci_low", "ci_high")


def convergence_points(n: int, *, count: int = 20, start: int = 8) -> np.ndarray:
    """About ``count`` sample counts from min(start, n) to n on a geometric grid (ints, n last)."""
    if n < 1:
        return np.zeros(0, np.int64)
    return np.unique(np.geomspace(min(start, n), n, count).round().astype(np.int64))


def convergence(
    results: pd.DataFrame,
    metric: str,
    *,
    points: list[int] | np.ndarray | None = None,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """The running mean of ``metric`` and its CI over the first n samples, as n grows.

    The CI is Student's t: mean +- t_{(1+confidence)/2, k-1} s / sqrt(k) over the k valid values
    among samples 0 .. n-1. It is closed form, so a curve of many n costs no bootstrap, and its
    width falls as 1 / sqrt(n), which is what the curve is there to show.

    Args:
        results: the sweep's results frame.
        metric: one metric column.
        points: the sample counts n; None: :func:`convergence_points` of each controller's count.
        confidence: level of the CI.

    Returns:
        One row per (controller, n): ``n_used`` (valid among the first n), ``mean``, ``ci_low``,
        ``ci_high`` (NaN with fewer than 2 valid values).
    """
    _check_confidence(confidence)
    rows = []
    for controller, g in _groups(results):
        v, ok = _valid(g, metric)
        grid = convergence_points(len(g)) if points is None else np.asarray(points, np.int64)
        for n in grid:
            x = v[:n][ok[:n]]
            k = len(x)
            mean = x.mean() if k else np.nan
            lo = hi = np.nan
            if k > 1:
                half = sps.t.ppf((1 + confidence) / 2, k - 1) * x.std(ddof=1) / np.sqrt(k)
                lo, hi = mean - half, mean + half
            rows.append(
                {
                    "controller": controller,
                    "metric": metric,
                    "n": int(n),
                    "n_used": k,
                    "mean": mean,
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return pd.DataFrame(rows, columns=CONVERGENCE_COLUMNS)
