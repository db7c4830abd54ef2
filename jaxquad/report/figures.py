"""The report's figures: matplotlib ``Figure`` objects (no pyplot state), one style, PNG bytes.

Angles are shown in degrees (metrics are stored in rad); every axis names its unit. Controllers
keep one colour each, in study order, from :data:`PALETTE` (Okabe-Ito: distinguishable with the common
colour-vision deficiencies).
"""

from __future__ import annotations

import contextlib
import functools
import io
import math
import os
import tempfile
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import LogLocator, MaxNLocator, ScalarFormatter

from jaxquad.dynamics import AXES

PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")

#: One style for every figure (a small rcParams context).
STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 9,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "figure.dpi": 100,
    "savefig.dpi": 130,
    "lines.linewidth": 1.4,
}
WIDTH = 8.0  # inches; the HTML scales every image to the page width

_LABELS = {
    "rmse_norm_rad": "RMSE norm (3 axes)",
    "rmse_steady_mean_rad": "steady-state RMSE, mean of 3 axes",
    "max_abs_error_max_rad": "max |error|, worst axis",
    "settling_time_s": "settling time",
    "control_effort": "control effort",
    "us_per_step": "compute time per step",
}


def display(metric: str) -> tuple[str, float, str]:
    """(label, factor, unit) to show a metric: rad values become deg."""
    label = _LABELS.get(metric)
    if label is None:
        stem = metric
        for unit in ("_rad", "_s", "_fraction", "_nmps"):
            stem = stem.removesuffix(unit)
        for prefix, name in (
            ("rmse_steady_", "steady RMSE "),
            ("rmse_", "RMSE "),
            ("max_abs_error_", "max |error| "),
            ("time_at_limit_", "time at limit "),
            ("cert_", "certificate "),
            ("qp_", "QP "),
        ):
            if stem.startswith(prefix):
                stem = name + stem[len(prefix) :]
                break
        label = stem.replace("_", " ")
    if metric.endswith("_rad"):
        return label, math.degrees(1.0), "deg"
    if metric.endswith("_s"):
        return label, 1.0, "s"
    if metric.endswith("_nmps"):
        return label, 1.0, "N m/s"
    if metric == "control_effort":
        return label, 1.0, "N^2 m^2 s"
    if metric == "us_per_step":
        return label, 1.0, "us"
    return label, 1.0, ""


def axis_label(metric: str) -> str:
    label, _, unit = display(metric)
    return f"{label} [{unit}]" if unit else label


def colors(controllers) -> dict[str, str]:
    return {c: PALETTE[i % len(PALETTE)] for i, c in enumerate(controllers)}


@contextlib.contextmanager
def style():
    with matplotlib.rc_context(STYLE):
        yield


def styled(fn):
    """Run a drawing function inside :func:`style`: axes read the rcParams when they are created."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with style():
            return fn(*args, **kwargs)

    return wrapper


def new_figure(height: float, width: float = WIDTH):
    return Figure(figsize=(width, height), layout="constrained")


@styled
def png_bytes(fig, dpi: float | None = None) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi or STYLE["savefig.dpi"])
    return buf.getvalue()


def warm_up() -> None:
    """Draw and render a small figure: matplotlib loads its fonts and backend on the first one (what a
    helper process does ahead of the report, :mod:`jaxquad.report.worker`)."""
    fig = new_figure(1.0, 1.0)
    fig.add_subplot().set_title("warm-up")
    png_bytes(fig)


def valid_values(res, controller: str, metric: str) -> np.ndarray:
    """A controller's values of a metric over its samples that did not diverge and are finite."""
    g = res[res["controller"] == controller]
    v = g[metric].to_numpy(float)
    return v[np.isfinite(v) & ~g["diverged"].to_numpy(bool)]


# ---------------------------------------------------------------------------
# What a panel says where it has nothing to draw: a reader must tell a failed study from a blank figure.

NO_SURVIVOR = "no sample survived"
ALL_NAN = "all values NaN"


def why_empty(res, controller: str) -> str:
    """Why a controller has no valid value of a metric: all its samples diverged, or its survivors'
    values are NaN (e.g. a settling time where nothing settles)."""
    diverged = res.loc[res["controller"] == controller, "diverged"].to_numpy(bool)
    return NO_SURVIVOR if diverged.all() else ALL_NAN


def constant_note(values: np.ndarray, unit: str) -> str:
    """``"constant: x unit"`` where every value (at least two) is the same, ``"one sample: x unit"``
    where there is one, else ``""``: such a distribution has no spread to draw and no rank to correlate."""
    if not len(values) or values.min() != values.max():
        return ""
    what = "one sample" if len(values) == 1 else "constant"
    return f"{what}: {values[0]:.4g} {unit}".rstrip()


def note(ax, text: str, *, x: float = 0.5, y: float = 0.5, transform=None) -> None:
    """Grey explanatory text on ``ax`` (axes coordinates unless ``transform``)."""
    ax.text(
        x,
        y,
        text,
        ha="center",
        va="center",
        color="0.3",
        fontsize=STYLE["legend.fontsize"],
        transform=ax.transAxes if transform is None else transform,
        bbox={"boxstyle": "round", "facecolor": "white", "edgecolor": "0.75"},
    ).set_in_layout(False)  # where an axis has no data to set its limits, a note may lie outside them


def paired_gap(n_pairs: int, rel: float) -> str:
    """What a paired comparison lacks: ``""`` where it has a relative difference with a CI."""
    if n_pairs == 0:
        return "no finite pair"
    if not np.isfinite(rel):
        return "undefined: baseline mean 0"
    if n_pairs < 2:
        return "1 pair: not enough finite samples for a CI"
    return ""


# ---------------------------------------------------------------------------


#: A controller whose middle 90% spans less than this share of a shared axis reads as a flat line
#: (e.g. three MPCs beside PID's long tail): its metric then gets one panel per controller.
SQUASHED = 1 / 10


def _squashed(data) -> bool:
    # A controller without spread (one sample, a constant) is a dot however the axis is shared.
    filled = [d for d in data if len(d) and d.max() > d.min()]
    if len(filled) < 2:
        return False
    lo = min(d.min() for d in filled)
    hi = max(d.max() for d in filled)
    if not hi > lo:
        return False
    spans = [np.subtract(*np.percentile(d, [95, 5])) for d in filled]
    return min(spans) < SQUASHED * (hi - lo)


def _violin(ax, data, positions, colours, rng) -> None:
    """Violin (density), box (quartiles) and jittered dots (samples) of each array at its position.

    An array without spread (one sample, or a constant) has no density: it gets the box and dots only.
    """
    spread = [i for i, d in enumerate(data) if d.max() > d.min()]
    if spread:
        parts = ax.violinplot(
            [data[i] for i in spread], positions=[positions[i] for i in spread], showextrema=False, widths=0.8
        )
        for body, i in zip(parts["bodies"], spread, strict=True):
            body.set_facecolor(colours[i])
            body.set_alpha(0.35)
    ax.boxplot(data, positions=positions, widths=0.18, showfliers=False, medianprops={"color": "black"})
    for x, d, c in zip(positions, data, colours, strict=True):
        ax.plot(x + 0.28 + rng.uniform(-0.08, 0.08, len(d)), d, ".", ms=2.5, alpha=0.5, color=c)


@styled
def distributions(res, controllers, metrics):
    """Violin + box + points of each metric per controller, one row per metric.

    A row shares one axis across controllers where that reads; where one controller's spread dwarfs
    another's (:data:`SQUASHED`), each controller gets its own panel and axis, and the row's title says so.
    A controller without valid values says why in its place (:func:`why_empty`), a constant one its value.
    """
    n = len(metrics)
    fig = new_figure(3.0 * n)
    rows = fig.subfigures(n, 1, squeeze=False)[:, 0]
    col = colors(controllers)
    rng = np.random.default_rng(0)
    for sub, metric in zip(rows, metrics, strict=True):
        _, factor, unit = display(metric)
        data = [valid_values(res, c, metric) * factor for c in controllers]
        if _squashed(data):
            sub.suptitle(f"{axis_label(metric)}: one axis per controller (spreads differ widely)", size=10)
            axes = sub.subplots(1, len(controllers), squeeze=False)[0]
            for ax, c, d in zip(axes, controllers, data, strict=True):
                if len(d):
                    _violin(ax, [d], [0], [col[c]], rng)
                    _label_constant(ax, d, unit, x=0, transform=ax.get_xaxis_transform())
                else:
                    note(ax, why_empty(res, c))
                ax.set_xticks([0], [c])
                ax.set_xlim(-0.6, 0.6)
            axes[0].set_ylabel(unit)
            continue
        ax = sub.subplots()
        pos = [i for i, d in enumerate(data) if len(d)]
        if pos:
            _violin(ax, [data[i] for i in pos], pos, [col[controllers[i]] for i in pos], rng)
        else:
            ax.set_yticks([])
        for i, (c, d) in enumerate(zip(controllers, data, strict=True)):
            if len(d):
                _label_constant(ax, d, unit, x=i, transform=ax.get_xaxis_transform())
            else:
                note(ax, why_empty(res, c), x=i, transform=ax.get_xaxis_transform())
        ax.set_xticks(range(len(controllers)), controllers)
        ax.set_xlim(-0.6, len(controllers) - 0.4)
        ax.set_ylabel(axis_label(metric))
    return fig


def _label_constant(ax, values: np.ndarray, unit: str, *, x: float = 0.5, transform=None) -> None:
    """:func:`constant_note` near the top of ``ax`` (at ``x``), where the values have no spread."""
    text = constant_note(values, unit)
    if text:
        note(ax, text, x=x, y=0.85, transform=transform)


@styled
def forest(paired_frames, controllers):
    """Paired relative difference of each controller against the baseline, with CIs (one panel per
    metric); left of 0 is better than the baseline."""
    n = len(paired_frames)
    fig = new_figure(1.0 + 0.45 * max(len(controllers), 2), WIDTH)
    axes = fig.subplots(1, n, squeeze=False, sharey=True)[0]
    col = colors(controllers)
    for ax, (metric, p) in zip(axes, paired_frames, strict=True):
        p = p.reset_index(drop=True)
        for j, r in p.iterrows():
            lo, hi = 100 * r["rel_ci_low"], 100 * r["rel_ci_high"]
            x = 100 * r["rel_diff"]
            c = col.get(r["controller"], "black")
            if not np.isfinite(x):
                note(ax, paired_gap(int(r["n_pairs"]), x), y=j, transform=ax.get_yaxis_transform())
            elif np.isfinite(lo) and np.isfinite(hi):
                ax.errorbar(x, j, xerr=[[x - lo], [hi - x]], fmt="o", color=c, capsize=3)
            else:
                ax.plot(x, j, "o", color=c)
                ax.annotate("no CI", (x, j), xytext=(6, 0), textcoords="offset points", va="center", size=8)
        if not np.isfinite(p["rel_diff"].to_numpy(float)).any():
            ax.set_xticks([])
        ax.axvline(0, color="0.3", lw=1, ls="--")
        ax.set_yticks(range(len(p)), list(p["controller"]))
        ax.set_ylim(max(len(p), 1) - 0.4, -0.6)  # top down, also where no row has a point
        ax.set_title(display(metric)[0])
        ax.set_xlabel(f"vs {p['baseline'].iloc[0] if len(p) else '-'} [%]")
    return fig


@styled
def tornado(sens, controllers, metric):
    """Spearman rank correlation of the metric with each parameter, per controller, with CIs.

    A correlation that is NaN is drawn as its reason, ``sens["note"]`` (where that column is given).
    """
    params = (
        sens.assign(a=sens["spearman"].abs())
        .groupby("parameter")["a"]
        .max()
        .sort_values(ascending=True)
        .index
    )
    k = len(controllers)
    fig = new_figure(1.2 + 0.35 * len(params) * max(k, 1) ** 0.5 + 0.4)
    ax = fig.subplots()
    col = colors(controllers)
    h = 0.8 / max(k, 1)
    for j, c in enumerate(controllers):
        s = sens[sens["controller"] == c].set_index("parameter").reindex(params)
        y = np.arange(len(params)) - 0.4 + h * (k - 1 - j) + h / 2
        rho = s["spearman"].to_numpy(float)
        err = np.abs(np.stack([rho - s["ci_low"].to_numpy(float), s["ci_high"].to_numpy(float) - rho]))
        ax.barh(y, rho, height=h, color=col[c], label=c, xerr=np.nan_to_num(err), capsize=2)
        if "note" in s:
            for yi, r, why in zip(y, rho, s["note"], strict=True):
                if not np.isfinite(r):
                    note(ax, f"{c}: {why}", y=yi, transform=ax.get_yaxis_transform())
    ax.axvline(0, color="0.3", lw=1)
    ax.set_yticks(range(len(params)), list(params))
    ax.set_ylim(-0.6, len(params) - 0.4)  # the bars' band, also where none has a length
    ax.set_xlim(-1.05, 1.05)
    ax.set_xlabel(f"Spearman rank correlation with {display(metric)[0]} [-]")
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=len(controllers))
    return fig


@styled
def scatter(res, controllers, metric, params, units):
    """The metric against each of the top parameters: rows are controllers (each its own metric
    scale, so a dependence within one controller shows), columns parameters."""
    k, n = len(controllers), len(params)
    fig = new_figure(0.6 + 1.7 * k, WIDTH)
    axes = fig.subplots(k, n, squeeze=False, sharex="col", sharey="row")
    col = colors(controllers)
    _, factor, unit = display(metric)
    for i, c in enumerate(controllers):
        g = res[(res["controller"] == c) & ~res["diverged"].astype(bool)]
        g = g[np.isfinite(g[metric].to_numpy(float))]
        for j, p in enumerate(params):
            ax = axes[i, j]
            if i == k - 1:
                ax.set_xlabel(f"{p} [{units.get(p) or '-'}]")
            if not len(g):
                # The row shares its y axis: no ticks for a row without data.
                ax.set_yticks([])
                note(ax, why_empty(res, c))
                continue
            ax.plot(g[p], g[metric] * factor, ".", ms=3.5, alpha=0.7, color=col[c])
            if j == 0:
                _label_constant(ax, g[metric].to_numpy(float) * factor, unit)
            ax.xaxis.set_major_locator(MaxNLocator(4))
            ax.yaxis.set_major_locator(MaxNLocator(4))
        axes[i, 0].set_ylabel(f"{c}\n[{unit}]" if unit else c)
    fig.suptitle(f"{display(metric)[0]} against the sampled parameters", fontsize=STYLE["axes.titlesize"])
    return fig


@styled
def failure_map(res, controllers, px: str, py: str, units, *, by: str = "controller", marks=None):
    """Where failure lies: each controller's samples over the two parameters its failure hinges on
    most, the failed ones marked (a study's ``[failure]``, the results' ``failed``).

    ``by``: the column of ``res`` whose values ``controllers`` are, one panel each (a failure run's
    cells); ``marks``: {panel: [(x, y), ...]} drawn as stars (a failure run's design points)."""
    k = len(controllers)
    cols = min(k, 3)
    rows = -(-k // cols)
    fig = new_figure(0.6 + 2.4 * rows if k > 1 else 4.0, WIDTH)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[k:]:
        ax.set_visible(False)
    for ax, c in zip(axes.ravel(), controllers, strict=False):
        g = res[res[by] == c]
        bad = g["failed"].to_numpy(bool)
        ax.plot(g.loc[~bad, px], g.loc[~bad, py], ".", ms=3, color="0.6", label="survived")
        ax.plot(g.loc[bad, px], g.loc[bad, py], "x", ms=4, color="#c0392b", label="failed")
        points = np.asarray((marks or {}).get(c) or np.zeros((0, 2)), float).reshape(-1, 2)
        if len(points):
            ax.plot(
                *points.T, "*", ms=13, color=PALETTE[4], mec="black", mew=0.8, label="design point", zorder=5
            )
        ax.set_title(f"{c}: {int(bad.sum())} of {len(g)} failed")
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(4))
    for ax in axes[-1]:
        ax.set_xlabel(f"{px} [{units.get(px) or '-'}]")
    for ax in axes[:, 0]:
        ax.set_ylabel(f"{py} [{units.get(py) or '-'}]")
    axes[0, 0].legend(loc="best", fontsize="small")
    return fig


@styled
def subset_levels(levels, probability: float):
    """Subset simulation's thresholds b against P(g <= b), the product of the levels' conditional
    probabilities so far: one line per run (and cell, ``levels["cell"]``), failure at b = 0 dashed,
    the estimate ``probability`` dotted where it is positive."""
    fig = new_figure(3.6)
    ax = fig.subplots()
    groups = list(levels.groupby(["cell", "run"], sort=False))
    for i, ((cell, run), g) in enumerate(groups):
        keep = g["cumulative"].to_numpy(float) > 0
        label = f"{cell}, run {run}" if cell else f"run {run}"
        ax.plot(
            g["cumulative"].to_numpy(float)[keep],
            g["threshold"].to_numpy(float)[keep],
            "-o",
            ms=4,
            color=PALETTE[i % len(PALETTE)],
            label=label,
        )
    ax.axhline(0, color="#c0392b", ls="--", lw=1, label="failure: g = 0")
    if np.isfinite(probability) and probability > 0:
        ax.axvline(probability, color="0.3", ls=":", lw=1, label=f"estimate {probability:.3g}")
    ax.set_xscale("log")
    ax.set_xlabel("P(g <= b), cumulative [-]")
    ax.set_ylabel("threshold b of g [-]")
    ax.legend(loc="best", fontsize="small", ncol=1 + (len(groups) > 6))
    return fig


@styled
def sobol_bars(sob, controllers, metric):
    """First-order and total Sobol' indices per parameter, one panel per controller, with CIs."""
    k = len(controllers)
    fig = new_figure(2.6 * k)
    axes = fig.subplots(k, 1, squeeze=False, sharex=True)[:, 0]
    for ax, c in zip(axes, controllers, strict=True):
        s = sob[sob["controller"] == c]
        x = np.arange(len(s))
        for off, key, colr, lab in (
            (-0.2, "first", PALETTE[0], "first order"),
            (0.2, "total", PALETTE[1], "total"),
        ):
            v = s[f"{key}_order" if key == "first" else "total_order"].to_numpy(float)
            lo, hi = s[f"{key}_ci_low"].to_numpy(float), s[f"{key}_ci_high"].to_numpy(float)
            err = np.nan_to_num(np.abs(np.stack([v - lo, hi - v])))
            ax.bar(x + off, v, width=0.4, color=colr, label=lab, yerr=err, capsize=3)
        if not np.isfinite(s[["first_order", "total_order"]].to_numpy(float)).any():
            failed = int(s["n_failed"].max()) if len(s) else 0
            note(ax, f"no indices: {failed} failed samples" if failed else "no indices: constant metric")
        ax.set_xticks(x, list(s["parameter"]))
        ax.set_ylabel(f"{c}: index [-]")
        ax.set_ylim(bottom=min(0, ax.get_ylim()[0]))
    axes[0].legend(loc="best")
    axes[0].set_title(f"Sobol' indices of {display(metric)[0]}")
    return fig


@styled
def convergence(conv, controllers, metric, why: dict[str, str] | None = None):
    """Running mean of the metric over the first n samples with its 95% CI, one panel per controller
    (each its own scale: a tight controller's band would vanish on a shared one).

    A controller without a finite mean gets an empty panel that says why (``why[controller]``, else
    :data:`ALL_NAN`); the sample axis is logarithmic only on panels with data.
    """
    k = len(controllers)
    ncol = min(k, 2)
    nrow = -(-k // ncol)
    fig = new_figure(0.6 + 2.3 * nrow)
    axes = fig.subplots(nrow, ncol, squeeze=False, sharex=True)
    col = colors(controllers)
    _, factor, unit = display(metric)
    for idx, c in enumerate(controllers):
        ax = axes[idx // ncol, idx % ncol]
        _convergence_panel(
            ax, conv[conv["controller"] == c], factor, unit, col[c], (why or {}).get(c, ALL_NAN)
        )
        ax.set_title(c, fontsize=STYLE["legend.fontsize"])
        ax.set_ylabel(f"mean [{unit}]" if unit else "mean")
        if idx // ncol == nrow - 1 or idx + ncol >= k:
            ax.set_xlabel("samples n [-]")
    for idx in range(k, nrow * ncol):
        axes[idx // ncol, idx % ncol].set_visible(False)
    fig.suptitle(
        f"Mean {display(metric)[0]} over the first n samples (band: 95% CI)", fontsize=STYLE["axes.titlesize"]
    )
    return fig


def _convergence_panel(ax, g, factor: float, unit: str, colour: str, why: str) -> None:
    mean = g["mean"].to_numpy(float) * factor
    if not np.isfinite(mean).any():
        # Ticks stay: the panels share their x axis, and with it its locator.
        ax.set_yticks([])
        note(ax, why)
        return
    ax.plot(g["n"], mean, "-o", ms=3, color=colour)
    ax.fill_between(g["n"], g["ci_low"] * factor, g["ci_high"] * factor, color=colour, alpha=0.25, lw=0)
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter("")
    if not np.isfinite(g["ci_low"].to_numpy(float)).any():
        note(ax, "fewer than 2 finite samples: no CI", y=0.85)
    elif np.isfinite(mean).sum() > 1:  # (one point is one n, not one sample)
        _label_constant(ax, mean[np.isfinite(mean)], unit)


@styled
def traces(tr, worst: dict[str, tuple[int, bool]], controllers):
    """Angles against references of the saved samples: rows are axes, columns controllers; the worst
    sample of each controller (``worst[c] = (sample, diverged)``) is drawn bold, the others thin."""
    k = len(controllers)
    fig = new_figure(6.8, WIDTH)
    axes = fig.subplots(3, k, squeeze=False, sharex=True, sharey="row")
    col = colors(controllers)
    for j, c in enumerate(controllers):
        g = tr[tr["controller"] == c]
        for i, a in enumerate(AXES):
            ax = axes[i, j]
            if not g["valid"].to_numpy(bool).any():
                note(ax, "every saved sample diverged at the start")
            for n, (s, h) in enumerate(g.groupby("sample")):
                t = h["t_s"].to_numpy(float)
                ok = h["valid"].to_numpy(bool)
                y = np.where(ok, np.degrees(h[f"{a}_rad"].to_numpy(float)), np.nan)
                bold = s == worst.get(c, (None,))[0]
                ax.plot(
                    t,
                    y,
                    color=col[c],
                    lw=1.6 if bold else 0.8,
                    alpha=1.0 if bold else 0.45,
                    zorder=3 if bold else 2,
                )
                if n == 0:
                    ref = np.degrees(h[f"ref_{a}_rad"].to_numpy(float))
                    ax.plot(t, ref, color="black", ls="--", lw=0.9, zorder=4)
            if j == 0:
                ax.set_ylabel(f"{a} [deg]")
            if i == 0:
                s_worst, diverged = worst.get(c, ("-", False))
                what = "diverged" if diverged else "worst"
                ax.set_title(f"{c} ({what}: sample {s_worst})", fontsize=STYLE["legend.fontsize"])
            if i == 2:
                ax.set_xlabel("time [s]")
    handles = [
        Line2D([], [], color="black", ls="--", lw=0.9, label="reference"),
        Line2D([], [], color="0.3", lw=1.6, label="worst saved sample"),
        Line2D([], [], color="0.3", lw=0.8, alpha=0.45, label="other saved samples"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=3)
    return fig


@styled
def learning_curve(curve, objective: str):
    """Training objective and gradient norm per optimiser step of a tuning run."""
    fig = new_figure(3.0)
    a, b = fig.subplots(1, 2)
    a.plot(curve["step"], curve["objective"], "-o", ms=3, color=PALETTE[0])
    a.set_xlabel("optimiser step [-]")
    a.set_ylabel(f"{objective} of J [rad^2]")
    a.set_title("training objective")
    b.semilogy(curve["step"], curve["grad_norm"], "-o", ms=3, color=PALETTE[1])
    b.set_xlabel("optimiser step [-]")
    b.set_ylabel("gradient norm, before clipping [-]")
    b.set_title("gradient health")
    return fig


@styled
def search_curves(curve):
    """Cost J per ascent step of each worst-case search start (batched evaluation)."""
    fig = new_figure(3.0)
    ax = fig.subplots()
    for i, (start, g) in enumerate(curve.groupby("start", sort=True)):
        ax.plot(
            g["step"], g["cost"], "-o", ms=3, color=PALETTE[i % len(PALETTE)], label=f"from sample {start}"
        )
    ax.set_xlabel("ascent step [-]")
    ax.set_ylabel("cost J [rad^2]")
    ax.legend(loc="best")
    return fig


# ---------------------------------------------------------------------------
# One closed loop (jaxquad simulate --plot).


@styled
def trajectory_figure(traj, limits, *, title: str = ""):
    """Angles against references and inputs against their limits (a 2x3 grid)."""
    t = np.asarray(traj.t)
    x = np.asarray(traj.x)
    ref = np.asarray(traj.reference)
    u = np.asarray(traj.control.u)
    u_max = np.asarray(limits.u_max)
    fig = new_figure(6, 12)
    axes = fig.subplots(2, 3, sharex=True)
    for i, name in enumerate(AXES):
        ax = axes[0, i]
        ax.plot(t, np.rad2deg(x[:, 2 * i]), color=PALETTE[0], label="measured")
        ax.plot(t, np.rad2deg(ref[:, i]), color=PALETTE[1], ls="--", label="reference")
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(alpha=0.3)
        ax = axes[1, i]
        ax.step(t[:-1], u[:, i], where="post", color=PALETTE[2], label="applied torque")
        for s in (-1, 1):
            ax.axhline(s * u_max[i], color="0.3", ls=":", label="limit" if s > 0 else None)
        ax.set_ylabel(f"u{i + 1} [N m]")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[1, 0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def save_figure_atomically(fig, path: str | os.PathLike) -> None:
    """Write to a temporary file beside ``path`` and rename: never a half-written figure."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, format=fmt, dpi=120)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
