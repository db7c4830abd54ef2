"""The sections on the results' statistics: the headline, the summary, the paired comparison, the
sensitivity, the convergence of the mean, the worst samples' time traces and the compute times.

Each builder is a function of the results frame (``res``, with the derived metrics of
:func:`jaxquad.analysis.claims.with_derived`) and what it shows; :func:`jaxquad.report.content.collect`
computes the statistics several of them share (``desc``: :func:`jaxquad.analysis.stats.describe` of
:data:`SUMMARY`; ``pairs``: :func:`jaxquad.analysis.stats.paired` of :data:`PAIRED`) once.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from jaxquad.analysis import claims as claims_mod
from jaxquad.analysis import stats
from jaxquad.analysis.summary import NO_SETTLING, mean_over
from jaxquad.report import figures as F
from jaxquad.report.document import Figure, Section, Table, Text, fmt, fmt_ci, pct_ci
from jaxquad.study.columns import axis_columns

#: The metric the distributions, sensitivity and convergence sections are about.
KEY_METRIC = "rmse_norm_rad"
#: The metrics of a step response, shown where some axis of the reference has a step (jaxquad.metrics).
STEP_METRICS = (*axis_columns("overshoot_fraction"), *axis_columns("rise_time_s"))
#: The metrics of the summary's tables.
SUMMARY = (
    "rmse_norm_rad",
    "rmse_roll_rad",
    "rmse_pitch_rad",
    "rmse_yaw_rad",
    "rmse_steady_mean_rad",
    "max_abs_error_max_rad",
    "settling_time_s",
    "control_effort",
    *axis_columns("chatter_nmps"),
    *axis_columns("saturation_time_s"),
    *STEP_METRICS,
)
#: The metrics of the paired comparison.
PAIRED = ("rmse_norm_rad", "rmse_steady_mean_rad", "max_abs_error_max_rad")
#: How a distribution figure draws the samples, for its caption.
DISTRIBUTION_KEY = "violin: density; box: quartiles; dots: samples"
#: How a claim's verdict is reached, under the verdicts table.
CLAIM_RULE = (
    "Rule: a relative claim is reproduced when the 95% paired bootstrap CI of the difference excludes 0 on "
    "the claimed side and the estimate reaches at least half the claimed change; partly reproduced when it "
    "is significant on that side but smaller; not reproduced otherwise. A 'less' claim without a number is "
    "reproduced when the CI lies below 0. An ordering is reproduced when every neighbouring pair holds "
    "significantly; it is not reproduced when its first pair fails (the method the claim is about, e.g. "
    "DO-AFMPC below AFMPC), whatever the other pairs do, and partly reproduced when that first pair holds "
    "but another fails. Compute times are single measurements without a CI."
)


def reference_settles(res) -> bool:
    """Whether the study's reference settles (:mod:`jaxquad.metrics`): a run folder from before the
    ``reference_settles`` column is taken to have one that does, as its report always had."""
    return "reference_settles" not in res or bool(res["reference_settles"].astype(bool).any())


def summary_metrics(res) -> list[str]:
    """The metrics of :data:`SUMMARY` the summary shows: those in ``res``, but the step response's
    where no axis has a step (NaN for every sample)."""
    return [
        m
        for m in SUMMARY
        if m in res
        and (m not in STEP_METRICS or np.isfinite(res[m].to_numpy(np.float64, na_value=np.nan)).any())
    ]


def summary_section(res, controllers, desc) -> Section:
    """The means with their CIs per controller, the distributions of the per-axis RMSE, and the spread
    and tails of every metric of :func:`summary_metrics`."""
    metrics = summary_metrics(res)
    settles = reference_settles(res)

    def scaled(c, m, k):
        return desc.loc[(c, m), k] * F.display(m)[1]

    def cell(c, m):
        value = fmt_ci(scaled(c, m, "mean"), scaled(c, m, "mean_ci_low"), scaled(c, m, "mean_ci_high"))
        if m != "settling_time_s":
            return value
        if not settles:
            return NO_SETTLING
        # Only the runs that settle have a settling time: say how many do.
        d = desc.loc[(c, m)]
        survivors = d["n_samples"] - d["n_failed"]
        if survivors == 0:
            return "-"
        share = d["n_used"] / survivors
        return (
            "not settled" if d["n_used"] == 0 else value if share == 1 else f"{value} ({share:.0%} settled)"
        )

    # Metrics as rows, controllers as columns: a column per controller fits any window, one per metric
    # would not.
    first = metrics[0]
    means = Table(
        "Mean [95% CI] per controller",
        ("metric", *controllers),
        (
            (
                "mean over",
                *(mean_over(*desc.loc[(c, first), ["n_used", "n_samples", "n_failed"]]) for c in controllers),
            ),
            *((F.axis_label(m), *(cell(c, m) for c in controllers)) for m in metrics),
        ),
        note=f"Means over the samples that did not diverge and whose value is finite (mean over: those of "
        f"the {F.display(first)[0]}, of all; a diverged sample is counted, never averaged in); the settling "
        "time (||e|| < 0.05 rad for good) is over the runs that settle, with their share when not all do, "
        "and only for a reference that settles (one that holds its final value over the end of the run). "
        "Chatter: the total variation of the applied input per second; saturation time: the time at the "
        "amplitude limit; overshoot (a fraction of the step) and rise time (10% to 90%) only on the axes "
        "whose reference steps. The CI is a bootstrap percentile interval; a mean has none with fewer than "
        "2 valid samples (not enough finite samples), and '-' means no valid sample.",
    )
    rows = []
    for m in metrics if settles else [m for m in metrics if m != "settling_time_s"]:
        for c in controllers:
            d = desc.loc[(c, m)]
            rows.append(
                (
                    F.axis_label(m),
                    c,
                    f"{int(d['n_used'])} / {int(d['n_samples'])}",
                    *(fmt(scaled(c, m, k)) for k in ("median", "std", "p95", "p99", "worst", "cvar")),
                )
            )
    tails = Table(
        "Spread and tails",
        ("metric", "controller", "used / samples", "median", "std", "p95", "p99", "worst", "CVaR 95%"),
        tuple(rows),
        note="CVaR 95%: the mean of the worst 5% of the samples; worst: the largest value (lower is better).",
    )
    axes = [m for m in ("rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad") if m in res]
    dist = Figure(
        "distributions",
        "Distributions per controller",
        f"The per-axis RMSE of every sample, per controller ({DISTRIBUTION_KEY}).",
        F.png_bytes(F.distributions(res, controllers, axes)),
    )
    return Section("summary", "Summary", (means, dist, tails))


def headline_section(res, controllers, baseline, paper, timing, desc, pairs) -> Section:
    """What a reader wants first: the verdicts on the paper's claims and the key metric per controller
    against the baseline (one table, one figure); the sections after it hold the details."""
    blocks = list(_without_valid_values(res, controllers, desc))
    verdicts = claims_mod.evaluate(paper, res, timing) if paper is not None else []
    if verdicts:
        blocks.append(
            Table(
                "The paper's claims: verdicts",
                ("claim", "verdict", "reason"),
                tuple((v.claim.text, v.verdict, v.reason) for v in verdicts),
                note=CLAIM_RULE,
                wrap=True,
            )
        )
    label, factor, unit = F.display(KEY_METRIC)
    others = [c for c in controllers if c != baseline]
    key = pairs[KEY_METRIC].set_index("controller") if others else None
    rows = []
    for c in controllers:
        d = desc.loc[(c, KEY_METRIC)]
        mean = fmt_ci(*(d[k] * factor for k in ("mean", "mean_ci_low", "mean_ci_high")))
        failed = mean_over(d["n_used"], d["n_samples"], d["n_failed"])
        if not others:  # nothing to compare with
            rows.append((c, mean, failed))
            continue
        if c == baseline:
            versus, wins = "(baseline)", "-"
        else:
            p = key.loc[c]
            versus, wins = _relative_cell(p), _win_cell(p, ci=False)
        rows.append((c, mean, versus, wins, failed))
    failed_note = (
        "mean over: the samples the mean is over, of all; diverged or non-finite samples are counted there, "
        "never averaged in."
    )
    blocks.append(
        Table(
            f"{label} per controller, against {baseline}" if others else f"{label} of {baseline}",
            (
                "controller",
                f"mean [95% CI] [{unit}]",
                f"vs {baseline} [95% CI]",
                f"lower than {baseline} on",
                "mean over",
            )  # fmt: skip
            if others
            else ("controller", f"mean [95% CI] [{unit}]", "mean over"),
            tuple(rows),
            note=f"vs {baseline}: the paired relative difference of the mean (negative: lower, i.e. better, "
            f"than {baseline}); lower on: the share of samples where the controller's value is below "
            f"{baseline}'s (ties count half); {failed_note}"
            if others
            else f"One controller: no comparison. {failed_note[0].upper()}{failed_note[1:]}",
        )
    )
    blocks.append(
        Figure(
            "headline",
            f"{label} per controller",
            f"Every sample's {label} ({DISTRIBUTION_KEY}).",
            F.png_bytes(F.distributions(res, controllers, [KEY_METRIC])),
        )
    )
    return Section("results", "Results at a glance", tuple(blocks))


def _without_valid_values(res, controllers, desc):
    """A Text on the controllers with no valid value of the key metric, so that a report of a study
    where nothing survived says so before its empty tables and figures."""
    label = F.display(KEY_METRIC)[0]
    lines = []
    for c in controllers:
        d = desc.loc[(c, KEY_METRIC)]
        if d["n_used"] == 0:
            lines.append(
                f"{c}: {F.why_empty(res, c)} ({int(d['n_failed'])} of {int(d['n_samples'])} diverged)"
            )
    if lines:
        yield Text(
            f"No valid {label} for {len(lines)} of {len(controllers)} controller(s): "
            + "; ".join(lines)
            + ". "
            "A statistic without a valid sample is shown as '-' and a figure without one says why; the "
            "failed samples are counted in Failures, never averaged in."
        )


def _relative_cell(p) -> str:
    """A paired row's relative difference [95% CI], or what it lacks (:func:`figures.paired_gap`)."""
    value = pct_ci(p["rel_diff"], p["rel_ci_low"], p["rel_ci_high"])
    gap = F.paired_gap(int(p["n_pairs"]), p["rel_diff"])
    if not gap:
        return value
    return f"{value} ({gap})" if math.isfinite(p["rel_diff"]) else gap


def _win_cell(p, *, ci: bool) -> str:
    """A paired row's win rate in %, with its CI where asked and defined; '-' without a pair."""
    if not p["n_pairs"]:
        return "-"
    value = f"{100 * p['win_rate']:.0f}%"
    if ci and math.isfinite(p["win_ci_low"]):
        return f"{value} [{100 * p['win_ci_low']:.0f}, {100 * p['win_ci_high']:.0f}]"
    return value


def paired_section(controllers, baseline, pairs) -> Section | None:
    """Each controller against ``baseline``, paired on the sample (``pairs``: metric to
    :func:`jaxquad.analysis.stats.paired`'s frame); None with one controller."""
    if len(controllers) < 2:
        return None
    frames, rows = list(pairs.items()), []
    for m, p in frames:
        for _, r in p.iterrows():
            _, factor, unit = F.display(m)
            rows.append(
                (
                    r["controller"],
                    F.display(m)[0],
                    str(int(r["n_pairs"])),
                    fmt_ci(r["mean_diff"] * factor, r["diff_ci_low"] * factor, r["diff_ci_high"] * factor)
                    + (f" {unit}" if r["n_pairs"] else ""),
                    _relative_cell(r),
                    _win_cell(r, ci=True),
                )
            )
    table = Table(
        f"Each controller against {baseline}, paired on the sample",
        (
            "controller",
            "metric",
            "pairs",
            "mean difference [95% CI]",
            "relative [95% CI]",
            "win rate [95% CI]",
        ),
        tuple(rows),
        note=f"Negative differences: the controller is better than {baseline} (all metrics are "
        "lower-is-better). "
        f"Win rate: the fraction of samples where the controller is lower than {baseline} (ties count half).",
    )
    fig = Figure(
        "paired",
        "Paired comparison",
        f"Relative difference of the mean against {baseline} with its 95% bootstrap CI; left of 0 is better.",
        F.png_bytes(F.forest(frames, [c for c in controllers if c != baseline])),
    )
    return Section("paired", f"Paired comparison against {baseline}", (table, fig))


def _spearman_gaps(res, sens) -> list[str]:
    """Why each correlation of ``sens`` that is NaN is NaN ("" where it is a number)."""
    _, factor, unit = F.display(KEY_METRIC)
    gaps = []
    for _, r in sens.iterrows():
        c, n = r["controller"], int(r["n"])
        if math.isfinite(r["spearman"]):
            gaps.append("")
        elif n == 0:
            gaps.append(F.why_empty(res, c))
        elif n < stats.SPEARMAN_MIN_SAMPLES:
            gaps.append(f"{n} finite sample(s): not enough finite samples")
        else:
            gaps.append(
                F.constant_note(F.valid_values(res, c, KEY_METRIC) * factor, unit) or "constant parameter"
            )
    return gaps


def sensitivity_section(res, controllers, names, units, saltelli: bool) -> Section | None:
    """The key metric's rank correlation with each sampled parameter, and Sobol' indices where the
    design is Saltelli's; None where no parameter varies.

    ``names``: the study's uncertain parameters, ``units`` theirs; ``saltelli``: its design is.
    """
    params = [p for p in names if p in res and res[p].nunique() > 1]
    if not params:
        return None
    sens = stats.sensitivity(res, KEY_METRIC, params)
    sens["note"] = _spearman_gaps(res, sens)
    rows = tuple(
        (
            r["controller"],
            r["parameter"],
            f"{r['spearman']:+.2f}" if math.isfinite(r["spearman"]) else r["note"],
            f"[{r['ci_low']:+.2f}, {r['ci_high']:+.2f}]" if math.isfinite(r["ci_low"]) else "-",
            fmt(r["p_value"], 2),
            str(int(r["n"])),
        )
        for _, r in sens.iterrows()
    )
    table = Table(
        f"Spearman rank correlation of {F.display(KEY_METRIC)[0]} with each sampled parameter",
        ("controller", "parameter", "rho", "95% CI", "p-value", "n"),
        rows,
        note="n: the samples that did not diverge and have a finite value; a rank correlation needs "
        f"{stats.SPEARMAN_MIN_SAMPLES} of them and some spread in both the metric and the parameter.",
    )
    top = list(
        sens.assign(a=sens["spearman"].abs())
        .groupby("parameter")["a"]
        .max()
        .sort_values(ascending=False)
        .index[:3]
    )
    blocks = [
        Figure(
            "sensitivity",
            "Sensitivity (tornado)",
            "Spearman rank correlation of the key metric with each parameter, with 95% CIs; "
            "parameters sorted by the largest |rho| over controllers.",
            F.png_bytes(F.tornado(sens, controllers, KEY_METRIC)),
        ),
        Figure(
            "scatter",
            "Key metric against the most influential parameters",
            f"{F.display(KEY_METRIC)[0]} of every non-diverged sample against the top {len(top)} parameters.",
            F.png_bytes(F.scatter(res, controllers, KEY_METRIC, top, {p: units[p] for p in top})),
        ),
        table,
    ]
    if saltelli:
        sob = stats.sobol(res, KEY_METRIC, list(names))
        blocks.append(
            Figure(
                "sobol",
                "Sobol' indices",
                "First-order and total Sobol' indices (Saltelli design) with bootstrap CIs; NaN indices (a "
                "controller with failed samples, or a constant metric) are not drawn and show as -.",
                F.png_bytes(F.sobol_bars(sob, controllers, KEY_METRIC)),
            )
        )
        blocks.append(
            Table(
                f"Sobol' indices of {F.display(KEY_METRIC)[0]}",
                ("controller", "parameter", "first order [95% CI]", "total [95% CI]"),
                tuple(
                    (
                        r["controller"],
                        r["parameter"],
                        fmt_ci(r["first_order"], r["first_ci_low"], r["first_ci_high"], 3),
                        fmt_ci(r["total_order"], r["total_ci_low"], r["total_ci_high"], 3),
                    )
                    for _, r in sob.iterrows()
                ),
            )
        )
    return Section("sensitivity", "Sensitivity", tuple(blocks))


def convergence_section(res, controllers) -> Section:
    """The Monte Carlo mean of the key metric over the first n samples, per controller."""
    conv = stats.convergence(res, KEY_METRIC)
    return Section(
        "convergence",
        "Convergence",
        (
            Figure(
                "convergence",
                "Convergence of the Monte Carlo mean",
                f"Mean {F.display(KEY_METRIC)[0]} over the first n samples with its 95% t interval; "
                "a flat curve with a narrow band means the sample count suffices.",
                F.png_bytes(
                    F.convergence(
                        conv, controllers, KEY_METRIC, {c: F.why_empty(res, c) for c in controllers}
                    )
                ),
            ),
        ),
    )


def traces_section(tr: pd.DataFrame | None, res, controllers) -> Section | None:
    """The saved worst samples' time traces (``tr``: ``traces.parquet``; None: the sweep saved none)."""
    if tr is None:
        return None
    saved = [c for c in controllers if c in set(tr["controller"])]
    worst = {}
    for c in saved:
        g = res[
            (res["controller"] == c) & res["sample"].isin(tr.loc[tr["controller"] == c, "sample"].unique())
        ]
        order = g.assign(d=~g["diverged"].astype(bool), m=-g[KEY_METRIC].fillna(np.inf)).sort_values(
            ["d", "m"]
        )
        worst[c] = (int(order["sample"].iloc[0]), bool(not order["d"].iloc[0]))
    n = tr.groupby("controller")["sample"].nunique().max()
    return Section(
        "traces",
        "Time traces of the worst samples",
        (
            Figure(
                "traces",
                "Worst samples",
                f"The {n} saved worst samples per controller (diverged first, then by RMSE norm); "
                "the worst is bold, the reference dashed. A diverged sample's line ends where it diverged.",
                F.png_bytes(F.traces(tr, worst, saved)),
            ),
        ),
    )


def timing_section(t: pd.DataFrame | None) -> Section | None:
    """The compute time per control step (``t``: ``timing.csv``; None: the study measured none)."""
    if t is None:
        return None
    rows = tuple(
        (
            r["controller"],
            r["controller_type"],
            fmt(r["us_per_step"]),
            fmt(r["compile_s"], 3),
            str(int(r["repeats"])),
            r["precision"],
        )
        for _, r in t.iterrows()
    )
    return Section(
        "timing",
        "Compute time per control step",
        (
            Table(
                "Measured here, unbatched (median of the jitted runs / steps)",
                ("controller", "type", "us per step", "compile s", "repeats", "precision"),
                rows,
            ),
        ),
    )
