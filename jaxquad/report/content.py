"""What a report says, independent of its format: sections of text, tables and figures.

:func:`collect` reads a finished run folder and returns a :class:`Report`; ``html`` and ``pdf``
only lay it out, so both formats show the same content.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from jaxquad.analysis import claims as claims_mod
from jaxquad.analysis import readings as readings_mod
from jaxquad.analysis import stats
from jaxquad.report import figures as F
from jaxquad.study.errors import OptionError, StudyError
from jaxquad.study.paper import parse_paper
from jaxquad.study.parameters import unit_of
from jaxquad.study.parse import parse_study
from jaxquad.study.readings import READINGS, reading
from jaxquad.sweep.readings import read_readings
from jaxquad.sweep.storage import (
    LEGACY_SETTINGS,
    MANIFEST,
    ResumeError,
    check_records,
    check_results_design,
    check_rows,
    file_sha256,
    read_manifest,
    read_stored_study,
    study_folder,
)

#: The metric the distributions, sensitivity and convergence sections are about.
KEY_METRIC = "rmse_norm_rad"
SUMMARY = (
    "rmse_norm_rad",
    "rmse_roll_rad",
    "rmse_pitch_rad",
    "rmse_yaw_rad",
    "rmse_steady_mean_rad",
    "max_abs_error_max_rad",
    "settling_time_s",
    "control_effort",
)
PAIRED = ("rmse_norm_rad", "rmse_steady_mean_rad", "max_abs_error_max_rad")
REQUIRED = (MANIFEST, "study.toml", "results.parquet")
#: The interpretation defaults in force, shipped with the package (docs/paper-notes.md links here).
NOTES = "paper-notes.md"


class ReportError(OptionError):
    """A folder that is not a finished run folder; the message names what is missing."""


@dataclasses.dataclass(frozen=True)
class Table:
    title: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    note: str = ""
    #: Cells of prose (wider columns); else numbers, which wrap only between a value and its CI.
    wrap: bool = False


@dataclasses.dataclass(frozen=True)
class Figure:
    name: str  # file stem under figures/
    title: str
    caption: str
    png: bytes


@dataclasses.dataclass(frozen=True)
class Text:
    text: str
    mono: bool = False


@dataclasses.dataclass(frozen=True)
class Section:
    id: str
    title: str
    blocks: tuple = ()


@dataclasses.dataclass(frozen=True)
class Report:
    title: str
    subtitle: str
    provenance: tuple[tuple[str, str], ...]
    sections: tuple[Section, ...]
    appendix: tuple  # parsed docs/paper-notes.md: ("h", level, text) | ("p", text) | ("table", headers, rows)


# ---------------------------------------------------------------------------
# Formatting.


def fmt(x, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def fmt_ci(mean, lo, hi, digits: int = 4) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return fmt(mean, digits)
    return f"{fmt(mean, digits)} [{fmt(lo, digits)}, {fmt(hi, digits)}]"


def pct(x) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:+.1f}%"


def pct_ci(x, lo, hi) -> str:
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return pct(x)
    return f"{pct(x)} [{pct(lo)}, {pct(hi)}]"


# ---------------------------------------------------------------------------
# Reading the run folder.


def check_run_dir(run_dir: Path) -> tuple[dict, pd.DataFrame]:
    """A finished run folder's manifest and results, verified: the manifest is as the sweep wrote it
    (its seal), every file it records (study.toml, results, chunks) hashes to its record, the
    journal holds none but the manifest's records, the results hold one row per (controller,
    sample), and their parameter values are what the study draws with the recorded settings
    (:func:`jaxquad.sweep.storage.check_results_design`; a note on what could not be checked is the
    manifest's ``verification_note``).

    Raises:
        ReportError: naming what is missing, unfinished, unreadable or not as recorded.
    """
    if not run_dir.is_dir():
        raise ReportError(
            "run_dir", f"{str(run_dir)!r} is not a folder (give a run folder written by a sweep)"
        )
    missing = [f for f in REQUIRED if not (run_dir / f).is_file()]
    if missing:
        raise ReportError(
            "run_dir",
            f"{str(run_dir)!r} is not a finished run folder: missing {', '.join(missing)} (written by a "
            "sweep)",
        )
    try:
        manifest = read_manifest(run_dir, "run_dir")
    except ResumeError as e:
        raise ReportError("run_dir", e.message) from None
    status = manifest.get("status")
    if status != "complete":
        raise ReportError(
            "run_dir",
            f"the sweep in {str(run_dir)!r} is not finished (manifest status {status!r}); resume it first",
        )
    resume = "resume the sweep: it recomputes what is wrong and rewrites the results"
    try:
        check_records(run_dir, manifest)
    except ResumeError as e:
        raise ReportError("run_dir", e.message) from None
    for name, rec in manifest.get("outputs", {}).items():
        if (run_dir / name).is_file() and file_sha256(run_dir / name) != rec["sha256"]:
            raise ReportError(
                "run_dir",
                f"{name} in {str(run_dir)!r} is not the file the sweep wrote (sha256 differs); {resume}",
            )
    bad = [
        key
        for key, rec in manifest.get("chunks", {}).items()
        if not (run_dir / "chunks" / f"{key}.parquet").is_file()
        or file_sha256(run_dir / "chunks" / f"{key}.parquet") != rec["sha256"]
    ]
    if bad:
        raise ReportError(
            "run_dir",
            f"chunk(s) {', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''} of {str(run_dir)!r} are missing "
            f"or not as recorded; {resume}",
        )
    try:
        results = pd.read_parquet(run_dir / "results.parquet")
    except Exception as e:  # noqa: BLE001 - any unreadable file
        raise ReportError(
            "run_dir", f"results.parquet in {str(run_dir)!r} is unreadable ({type(e).__name__}); {resume}"
        ) from None
    settings = manifest.get("settings", {})
    names = settings.get("controllers") or list(results["controller"].unique())
    try:
        check_rows(
            results, names, int(settings.get("samples", results["sample"].max() + 1)), where="results.parquet"
        )
    except ResumeError as e:
        raise ReportError("run_dir", f"{e.message}; {resume}") from None
    try:
        note = check_results_design(run_dir, manifest, results)
    except ResumeError as e:
        raise ReportError("run_dir", e.message) from None
    return (dict(manifest, verification_note=note) if note else manifest), results


def _load_study(run_dir: Path, name: str, folder: Path | None = None):
    """(study text, study or None, paper or None, a note on what could not be read); ``folder`` is
    where the study found its files and modules."""
    text = read_stored_study(run_dir)
    if text.startswith("# study given as a Python object"):  # storage.study_bytes
        return text, None, None, "the study was given as a Python object; study.toml holds its validated form"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        return text, None, None, f"study.toml is not valid TOML ({e})"
    paper_raw = data.pop("paper", {})
    try:
        study = parse_study(data, name=name, base=folder)
    except StudyError as e:
        return text, None, None, f"study.toml no longer validates ({e})"
    try:
        paper = parse_paper(paper_raw, controllers=study.controller_names, timing=study.timing.enabled)
    except StudyError as e:
        return text, study, None, f"the study's [paper] table was not read: {e}"
    return text, study, paper, ""


def _param_units(study, params) -> dict[str, str]:
    controllers = {c.name: c for c in study.controllers} if study is not None else {}
    return {p: unit_of(p, controllers) for p in params}


# ---------------------------------------------------------------------------
# Sections.


def _figure(name, title, caption, fig) -> Figure:
    return Figure(name=name, title=title, caption=caption, png=F.png_bytes(fig))


def _summary_section(res, controllers, desc) -> Section:
    metrics = [m for m in SUMMARY if m in res]

    def scaled(c, m, k):
        return desc.loc[(c, m), k] * F.display(m)[1]

    def cell(c, m):
        value = fmt_ci(scaled(c, m, "mean"), scaled(c, m, "mean_ci_low"), scaled(c, m, "mean_ci_high"))
        if m != "settling_time_s":
            return value
        # Only the runs that settle have a settling time: say how many do.
        d = desc.loc[(c, m)]
        survivors = d["n_samples"] - d["n_failed"]
        if survivors == 0:
            return "-"
        share = d["n_used"] / survivors
        return (
            "not settled" if d["n_used"] == 0 else value if share == 1 else f"{value} ({share:.0%} settled)"
        )

    # Metrics as rows, controllers as columns: four or five columns fit any window, eleven did not.
    means = Table(
        "Mean [95% CI] per controller",
        ("metric", *controllers),
        (
            ("failed samples", *(str(int(desc.loc[(c, metrics[0]), "n_failed"])) for c in controllers)),
            *((F.axis_label(m), *(cell(c, m) for c in controllers)) for m in metrics),
        ),
        note="Means over the samples that did not diverge and whose value is finite; the settling time "
        "(||e|| < 0.05 rad for good) is over the runs that settle, with their share when not all do. The CI "
        "is a bootstrap percentile interval; a mean has none with fewer than 2 valid samples (not enough "
        "finite samples), and '-' means no valid sample.",
    )
    rows = []
    for m in metrics:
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
    dist = _figure(
        "distributions",
        "Distributions per controller",
        f"The per-axis RMSE of every sample, per controller ({DISTRIBUTION_KEY}).",
        F.distributions(res, controllers, axes),
    )
    return Section("summary", "Summary", (means, dist, tails))


DISTRIBUTION_KEY = "violin: density; box: quartiles; dots: samples"


def _headline_section(res, controllers, baseline, paper, timing, desc, pairs) -> Section:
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
        failed = f"{int(d['n_failed'])} / {int(d['n_samples'])}"
        if not others:  # nothing to compare with
            rows.append((c, mean, failed))
            continue
        if c == baseline:
            versus, wins = "(baseline)", "-"
        else:
            p = key.loc[c]
            versus, wins = _relative_cell(p), _win_cell(p, ci=False)
        rows.append((c, mean, versus, wins, failed))
    failed_note = "failed: diverged or non-finite samples, left out of the mean."
    blocks.append(
        Table(
            f"{label} per controller, against {baseline}" if others else f"{label} of {baseline}",
            (
                "controller",
                f"mean [95% CI] [{unit}]",
                f"vs {baseline} [95% CI]",
                f"lower than {baseline} on",
                "failed",
            )  # fmt: skip
            if others
            else ("controller", f"mean [95% CI] [{unit}]", "failed"),
            tuple(rows),
            note=f"vs {baseline}: the paired relative difference of the mean (negative: lower, i.e. better, "
            f"than {baseline}); lower on: the share of samples where the controller's value is below "
            f"{baseline}'s (ties count half); {failed_note}"
            if others
            else f"One controller: no comparison. {failed_note[0].upper()}{failed_note[1:]}",
        )
    )
    blocks.append(
        _figure(
            "headline",
            f"{label} per controller",
            f"Every sample's {label} ({DISTRIBUTION_KEY}).",
            F.distributions(res, controllers, [KEY_METRIC]),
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


def _baseline(study, controllers) -> str:
    """The paper's controller (DO-AFMPC with its adaptive horizon) when the run has one, else the first."""
    if "do-afmpc" in controllers:
        return "do-afmpc"
    if study is not None:
        for c in study.controllers:
            if c.name in controllers and c.type == "do-afmpc" and c.option_dict.get("adaptive", True):
                return c.name
    return controllers[0]


def _paired_section(controllers, baseline, pairs) -> Section | None:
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
    fig = _figure(
        "paired",
        "Paired comparison",
        f"Relative difference of the mean against {baseline} with its 95% bootstrap CI; left of 0 is better.",
        F.forest(frames, [c for c in controllers if c != baseline]),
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


def _sensitivity_section(res, controllers, names, units, saltelli: bool) -> Section | None:
    """``names``: the study's uncertain parameters, ``units`` theirs; ``saltelli``: its design is."""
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
        _figure(
            "sensitivity",
            "Sensitivity (tornado)",
            "Spearman rank correlation of the key metric with each parameter, with 95% CIs; "
            "parameters sorted by the largest |rho| over controllers.",
            F.tornado(sens, controllers, KEY_METRIC),
        ),
        _figure(
            "scatter",
            "Key metric against the most influential parameters",
            f"{F.display(KEY_METRIC)[0]} of every non-diverged sample against the top {len(top)} parameters.",
            F.scatter(res, controllers, KEY_METRIC, top, {p: units[p] for p in top}),
        ),
        table,
    ]
    if saltelli:
        sob = stats.sobol(res, KEY_METRIC, list(names))
        blocks.append(
            _figure(
                "sobol",
                "Sobol' indices",
                "First-order and total Sobol' indices (Saltelli design) with bootstrap CIs; NaN indices (a "
                "controller with failed samples, or a constant metric) are not drawn and show as -.",
                F.sobol_bars(sob, controllers, KEY_METRIC),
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


def _convergence_section(res, controllers) -> Section:
    conv = stats.convergence(res, KEY_METRIC)
    return Section(
        "convergence",
        "Convergence",
        (
            _figure(
                "convergence",
                "Convergence of the Monte Carlo mean",
                f"Mean {F.display(KEY_METRIC)[0]} over the first n samples with its 95% t interval; "
                "a flat curve with a narrow band means the sample count suffices.",
                F.convergence(conv, controllers, KEY_METRIC, {c: F.why_empty(res, c) for c in controllers}),
            ),
        ),
    )


def _traces_section(run_dir, res, controllers) -> Section | None:
    path = run_dir / "traces.parquet"
    if not path.is_file():
        return None
    tr = pd.read_parquet(path)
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
            _figure(
                "traces",
                "Worst samples",
                f"The {n} saved worst samples per controller (diverged first, then by RMSE norm); "
                "the worst is bold, the reference dashed. A diverged sample's line ends where it diverged.",
                F.traces(tr, worst, saved),
            ),
        ),
    )


def _failures_section(res) -> Section:
    f = stats.failures(res)
    kinds = [c for c in f.columns if c not in ("controller", "n_samples") and not c.endswith("_fraction")]
    rows = tuple(
        (
            r["controller"],
            str(int(r["n_samples"])),
            *(f"{int(r[k])} ({100 * r[k + '_fraction']:.1f}%)" for k in kinds),
        )
        for _, r in f.iterrows()
    )
    return Section(
        "failures",
        "Failures",
        (
            Text(_failure_counts(f)),
            Table(
                "Failed samples per controller",
                ("controller", "samples", *(k.replace("_", " ") for k in kinds)),
                rows,
                note="diverged: the state left the attitude bound or became non-finite; qp nonconverged: "
                "at least "
                "one QP missed its tolerance; saturated: an input at its limit more than half of the time; "
                "any failure: any of these.",
            ),
        ),
    )


def _failure_counts(f) -> str:
    """One sentence with every controller's count of failed samples (``stats.failures``' frame)."""
    counts = "; ".join(
        f"{r['controller']} {int(r['any_failure'])} of {int(r['n_samples'])} ({int(r['diverged'])} diverged)"
        for _, r in f.iterrows()
    )
    lead = "Every sample failed" if (f["any_failure"] == f["n_samples"]).all() else "Failed samples"
    return f"{lead}: {counts}."


def _timing_section(run_dir) -> Section | None:
    path = run_dir / "timing.csv"
    if not path.is_file():
        return None
    t = pd.read_csv(path)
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


def _paper_section(paper, res, timing, source: str) -> Section | None:
    if paper is None or not (paper.tables or paper.note):
        return None
    blocks = []
    if paper.note:
        blocks.append(Text(paper.note))
    for t in paper.tables:
        df = claims_mod.paper_beside_ours(t, res, timing).set_index(["controller", "metric"])
        headers = ["controller"]
        for col, unit in zip(t.columns, t.units, strict=True):
            ours_unit = claims_mod.conversion(col, unit)[1]
            headers += [f"{F.display(col)[0]}: paper [{unit}]", f"ours [{ours_unit}]"]
        rows = []
        for controller, _ in t.rows:
            cells = [controller]
            for col in t.columns:
                r = df.loc[(controller, col)]
                cells += [fmt(r["paper"]), fmt_ci(r["ours_mean"], r["ours_ci_low"], r["ours_ci_high"])]
            rows.append(tuple(cells))
        blocks.append(
            Table(
                t.title,
                tuple(headers),
                tuple(rows),
                note=(t.note + " " if t.note else "")
                + "Paper: as printed. Ours: mean [95% CI] in the paper's printed unit where a conversion "
                "exists "
                "(rad to deg, us to ms); '-' where no sample has a valid value (e.g. no run settled).",
            )
        )
    return Section("paper", f"The paper's figures beside ours ({source})", tuple(blocks))


READING_METRICS = ("rmse_norm_rad", "rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad")


def _readings_section(run_dir: Path, paper) -> Section | None:
    """How much each of the paper's open readings moves the result (``jaxquad readings``)."""
    found = read_readings(run_dir)
    if found is None:
        return None
    index, base, runs = found
    for r in index["runs"]:
        check_run_dir(run_dir / r["folder"])
    rows, flips = [], []
    base_verdicts = None if paper is None else claims_mod.evaluate(paper, base)
    for name, results in runs.items():
        r = reading(name)
        eff = readings_mod.effects(base, results, READING_METRICS).set_index(["controller", "metric"])
        for c in results["controller"].unique():
            cells = [pct_ci(*(eff.loc[(c, m), k] for k in ("rel_diff", "rel_ci_low", "rel_ci_high")))
                     for m in READING_METRICS]  # fmt: skip
            rows.append((name, r.alternative, c, *cells))
        if paper is not None:
            for before, after in readings_mod.flipped(paper, base, results, before=base_verdicts):
                flips.append((name, before.claim.text, before.verdict, after.verdict))
    n = index["samples"]
    intro = Text(
        f"The study's first {n} samples, run again under each alternative reading of the paper alone (the "
        "controllers it can change; the appendix says what each reading is), against the same samples "
        "under jaxquad's default readings. A change is the paired relative change of the mean with its 95% "
        "bootstrap CI. Single closed loops can move much more than these means: the comparison that holds "
        "is the distribution over samples."
    )
    what = Table(
        "The readings",
        ("reading", "default", "alternative", "what the alternative does"),
        tuple((x.key, x.default, x.alternative, x.doc) for x in READINGS if x.key in runs),
        wrap=True,
    )
    changes = Table(
        f"Change under each reading [95% CI], n = {n} samples",
        ("reading", "alternative", "controller", *(F.display(m)[0] for m in READING_METRICS)),
        tuple(rows),
        note="Positive: the metric is higher (worse) under the alternative reading.",
    )
    blocks = [intro, what, changes]
    if paper is not None and paper.claims:
        blocks.append(
            Table(
                "Claims whose verdict a reading changes",
                ("reading", "claim", f"verdict (default readings, n = {n})", "verdict under the reading"),
                tuple(flips) or (("-", "no reading changes any claim's verdict", "-", "-"),),
                wrap=True,
            )
        )
    return Section("readings", "Which readings move the result", tuple(blocks))


CLAIM_RULE = (
    "Rule: a relative claim is reproduced when the 95% paired bootstrap CI of the difference excludes 0 on "
    "the claimed side and the estimate reaches at least half the claimed change; partly reproduced when it "
    "is significant on that side but smaller; not reproduced otherwise. A 'less' claim without a number is "
    "reproduced when the CI lies below 0. An ordering is reproduced when every neighbouring pair holds "
    "significantly; it is not reproduced when its first pair fails (the method the claim is about, e.g. "
    "DO-AFMPC below AFMPC), whatever the other pairs do, and partly reproduced when that first pair holds "
    "but another fails. Compute times are single measurements without a CI."
)


# ---------------------------------------------------------------------------
# Appendix: docs/paper-notes.md, parsed into headings, paragraphs and pipe tables.


def parse_markdown(text: str) -> tuple:
    blocks, para, table = [], [], []

    def flush():
        if para:
            # Pipes are escaped in the notes' paragraphs too (|phi|), as GitHub needs them in tables.
            blocks.append(("p", " ".join(para).replace("\\|", "|")))
            para.clear()
        if table:
            cells = [
                [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", row.strip())[1:-1]]
                for row in table
            ]
            rows = [r for r in cells if not all(set(c) <= set("-: ") for c in r)]
            blocks.append(("table", tuple(rows[0]), tuple(tuple(r) for r in rows[1:])))
            table.clear()

    for line in text.splitlines():
        if line.startswith("#"):
            flush()
            level = len(line) - len(line.lstrip("#"))
            blocks.append(("h", level, line.lstrip("#").strip()))
        elif line.strip().startswith("|"):
            if para:
                flush()
            table.append(line)
        elif not line.strip():
            flush()
        else:
            if table:
                flush()
            para.append(line.strip())
    flush()
    return tuple(blocks)


def _tuning_section(run_dir) -> Section | None:
    """``jaxquad tune`` results kept in the run folder (``tuning/``), when there are any."""
    path = run_dir / "tuning" / "summary.json"
    if not path.is_file():
        return None
    t = json.loads(path.read_text())
    curve = pd.read_csv(run_dir / "tuning" / "curve.csv")
    params = tuple(
        (p, ", ".join(fmt(v) for v in t["before"][p]), ", ".join(fmt(v) for v in t["after"][p]))
        for p in t["params"]
    )
    change = t["heldout_objective_after"] / t["heldout_objective_before"] - 1
    objectives = (
        (
            "training batch",
            str(t["train_samples"]),
            str(t["seed"]),
            fmt(t["train_objective_before"]),
            fmt(t["train_objective_after"]),
            pct(t["train_objective_after"] / t["train_objective_before"] - 1),
        ),
        (
            "held-out batch",
            str(t["test_samples"]),
            str(t["test_seed"]),
            fmt(t["heldout_objective_before"]),
            fmt(t["heldout_objective_after"]),
            pct(change),
        ),
    )
    intro = Text(
        f"{t['controller']} tuned by Adam ({t['steps']} steps, learning rate {t['learning_rate']}, gradient "
        f"clipped at norm {t['clip']}, backpropagation truncated every {t['gradient_window']} samples) on "
        f"the {t['objective']} of J = sum of squared per-axis RMSE. Diverged held-out samples: "
        f"{t['heldout_diverged_before']} before, {t['heldout_diverged_after']} after; the largest gradient "
        f"norm was {fmt(t['max_grad_norm'])}, with {t['nonfinite_gradient_steps']} non-finite step(s). "
        f"The tuned controller is in tuning/tuned.toml; tuning/heldout/ has the held-out sweep."
    )
    fig = _figure(
        "tuning-learning-curve",
        "Learning curve",
        "Training objective and gradient norm per step.",
        F.learning_curve(curve, t["objective"]),
    )
    return Section(
        "tuning",
        f"Gain tuning of {t['controller']}",
        (
            intro,
            Table("Parameters", ("parameter", "before", "after"), params),
            Table(
                f"Objective ({t['objective']} of J, rad^2)",
                ("batch", "samples", "seed", "before", "after", "change"),
                objectives,
            ),
            fig,
        ),
    )


def _worst_case_section(run_dir) -> Section | None:
    """``jaxquad worst-case`` results kept in the run folder (``worst-case/``), when there are any."""
    path = run_dir / "worst-case" / "summary.json"
    if not path.is_file():
        return None
    w = json.loads(path.read_text())
    sims = w["simulations"]
    names = list(w["box"])
    head = ("case", "cost J [rad^2]", "closed loops", *names)

    def row(label, case, loops):
        return (label, fmt(case["cost"]), loops, *(fmt(case["params"][k]) for k in names))

    searched = f"+{sims['search_gradient']} gradient, {sims['search_forward'] + sims['verification']} forward"
    rows = (
        row("worst sampled", w["worst_sampled"], str(sims["monte_carlo"])),
        row("worst sampled within bounds", w["worst_sampled_within_bounds"], str(sims["monte_carlo"])),
        row("worst found by the search", w["worst_found"], searched),
    )
    box = tuple((k, fmt(lo), fmt(hi)) for k, (lo, hi) in w["box"].items())
    curve = pd.read_csv(run_dir / "worst-case" / "curve.csv")
    intro = Text(
        f"{w['controller']}: a Monte Carlo of {w['samples']} samples ({w['diverged_samples']} diverged); "
        f"then {w['steps']} steps of projected gradient ascent from the {w['starts']} worst samples within "
        f"bounds ({w['found_diverged']} search result(s) diverged). Every cost of the search is re-scored by "
        "the unbatched closed loop."
    )
    fig = _figure(
        "worst-case-search",
        "Worst-case search",
        "Cost J per ascent step of each start.",
        F.search_curves(curve),
    )
    return Section(
        "worst-case",
        f"Worst-case search for {w['controller']}",
        (
            intro,
            Table("Worst cases", head, rows),
            Table("Search box", ("parameter", "low", "high"), box),
            fig,
        ),
    )


# ---------------------------------------------------------------------------


def _where(session: dict) -> str:
    """Where one session's chunks ran: local devices or a dask cluster (and its hardware)."""
    if session.get("executor") == "cluster" or "cluster" in session:
        c = session.get("cluster", session)  # folders from before sessions held it kept it in "cluster"
        return (
            f"dask cluster at {c.get('scheduler')}, {len(c.get('workers', []))} worker(s) at the start; "
            f"hardware: {'; '.join(c.get('hardware', [])) or 'not recorded'}"
        )
    devices, kind = session.get("devices"), session.get("device_kind")
    return f"{devices} local {kind} device(s)" + (f" on {session['host']}" if session.get("host") else "")


def _computed_on(manifest: dict) -> str:
    """Where the chunks ran, session by session, and the block width."""
    lanes = {**LEGACY_SETTINGS, **manifest.get("settings", {})}["lanes"]
    sessions = [s for s in manifest.get("sessions", []) if "executor" in s or "devices" in s]
    if not sessions:  # folders written before the sessions recorded it
        sessions = [manifest.get("settings_info", {})]
    places = list(dict.fromkeys(_where(s) for s in sessions))
    return f"{'; then '.join(places)}; blocks of {lanes} samples"


#: The sections a :class:`~jaxquad.report.helper.Helper` computes while this process does the others:
#: they need none of the statistics the others share, and they are about half of the work (the
#: readings' verdicts, the sensitivity figures).
HELPER_SECTIONS = ("readings", "sensitivity", "traces")


@dataclasses.dataclass(frozen=True)
class _Shared:
    """What the sections :data:`HELPER_SECTIONS` read: plain data, which a helper process gets as it
    is (it parses no study and builds no controller)."""

    run_dir: Path
    paper: object  # a Paper or None
    res: pd.DataFrame  # results.parquet with the derived metrics
    controllers: list[str]
    params: list[str]  # the study's uncertain parameters
    units: dict[str, str]  # of each parameter
    saltelli: bool  # a Saltelli design: Sobol' indices


@dataclasses.dataclass(frozen=True)
class _Inputs:
    """What the sections of a run folder's report read."""

    shared: _Shared
    text: str  # study.toml
    study: object  # a Study, or None where study.toml is not one any more (load_note says why)
    load_note: str
    baseline: str


def _inputs(run_dir: Path, manifest: dict, results: pd.DataFrame) -> _Inputs:
    text, study, paper, load_note = _load_study(
        run_dir, manifest.get("study_name", run_dir.name), study_folder(manifest)
    )
    res = claims_mod.with_derived(results)
    settings = manifest.get("settings", {})
    controllers = [c for c in settings.get("controllers", []) if c in set(res["controller"])] or list(
        res["controller"].unique()
    )
    params = list(study.uncertain_dict) if study is not None else []
    saltelli = study is not None and stats.is_saltelli(study)
    shared = _Shared(run_dir, paper, res, controllers, params, _param_units(study, params), saltelli)
    return _Inputs(shared, text, study, load_note, _baseline(study, controllers))


def helper_sections(shared: _Shared) -> tuple[Section | None, ...]:
    """The sections :data:`HELPER_SECTIONS` (None: one the run has nothing for): what a helper
    process computes while :func:`collect` does the rest."""
    return (
        _readings_section(shared.run_dir, shared.paper),
        _sensitivity_section(shared.res, shared.controllers, shared.params, shared.units, shared.saltelli),
        _traces_section(shared.run_dir, shared.res, shared.controllers),
    )


def collect(run_dir: Path, helper=None) -> Report:
    """The report of a finished run folder. ``helper``: a :class:`~jaxquad.report.helper.Helper`
    that computes :func:`helper_sections` meanwhile (the same sections either way)."""
    run_dir = Path(run_dir)
    manifest, results = check_run_dir(run_dir)
    inp = _inputs(run_dir, manifest, results)
    if helper is not None:
        helper.submit(helper_sections, inp.shared)
    study, paper, res, controllers = inp.study, inp.shared.paper, inp.shared.res, inp.shared.controllers
    settings = manifest.get("settings", {})
    timing = pd.read_csv(run_dir / "timing.csv") if (run_dir / "timing.csv").is_file() else None
    name = study.name if study is not None else manifest.get("study_name", run_dir.name)
    sessions = manifest.get("sessions", [])
    versions = manifest.get("versions", {})
    machine = manifest.get("machine", {})
    prov = [
        ("study", name),
        ("description", study.description if study is not None else ""),
        ("run folder", str(run_dir.resolve())),
        ("status", str(manifest.get("status"))),
        ("samples", str(settings.get("samples"))),
        ("seed", str(settings.get("seed"))),
        ("sampler", study.sampler.method if study is not None else "-"),
        ("precision", str(settings.get("precision"))),
        ("controllers", ", ".join(controllers)),
        ("uncertain parameters", ", ".join(inp.shared.params) or "-"),
        ("chunk size", str(settings.get("chunk_size"))),
        ("computed on", _computed_on(manifest)),
        ("study sha256", str(settings.get("study_sha256"))),
        ("started", str(sessions[0]["start"]) if sessions else "-"),
        ("finished", str(sessions[-1]["end"]) if sessions else "-"),
        ("wall time", f"{manifest.get('wall_s', math.nan):.1f} s over {len(sessions)} session(s)"),
        ("machine", ", ".join(f"{k} {v}" for k, v in machine.items() if v not in ("", None))),
        ("versions", ", ".join(f"{k} {v}" for k, v in versions.items())),
        ("report written", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
    ]
    for note in (inp.load_note, manifest.get("verification_note")):
        if note:
            prov.append(("note", note))
    baseline = inp.baseline
    source = paper.source if paper is not None and paper.source else "paper"
    # The statistics the headline, the summary and the paired comparison share, computed once.
    desc = stats.describe(res, [m for m in SUMMARY if m in res]).set_index(["controller", "metric"])
    pairs = {m: stats.paired(res, m, baseline=baseline) for m in PAIRED} if len(controllers) > 1 else {}
    headline = _headline_section(res, controllers, baseline, paper, timing, desc, pairs)
    beside_paper = _paper_section(paper, res, timing, source)
    summary = _summary_section(res, controllers, desc)
    paired = _paired_section(controllers, baseline, pairs)
    convergence = _convergence_section(res, controllers)
    rest = [
        _failures_section(res),
        _timing_section(run_dir),
        _tuning_section(run_dir),
        _worst_case_section(run_dir),
        Section("study", "Study file", (Text(inp.text, mono=True),)),
    ]
    readings, sensitivity, traces = helper.result() if helper is not None else helper_sections(inp.shared)
    sections = [headline, beside_paper, readings, summary, paired, sensitivity, convergence, traces, *rest]
    appendix = parse_markdown((resources.files("jaxquad.report") / NOTES).read_text())
    return Report(
        title=f"jaxquad report: {name}",
        subtitle=study.description if study is not None else "",
        provenance=tuple(prov),
        sections=tuple(s for s in sections if s is not None),
        appendix=appendix,
    )
