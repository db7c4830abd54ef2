"""The failures section: how many samples of each controller failed, and how."""

from __future__ import annotations

from jaxquad.analysis import stats
from jaxquad.report import figures as F
from jaxquad.report.document import Figure, Section, Table, Text, fmt


def failures_section(res, params=(), units=None) -> Section:
    """The count and share of each kind of failure (:func:`jaxquad.analysis.stats.failures`) per
    controller; with a study's ``[failure]`` (the results' ``failed``), where it lies over the sampled
    ``params`` (:func:`where_failure_lies`)."""
    f = stats.failures(res)
    kinds = [c for c in f.columns if c not in ("controller", "n_samples") and not c.endswith("_fraction")]
    # With a [failure] table the sweep judged every sample against it (the results' "failed").
    event = res.groupby("controller", sort=False)["failed"].sum() if "failed" in res else None
    rows = tuple(
        (
            r["controller"],
            str(int(r["n_samples"])),
            *(f"{int(r[k])} ({100 * r[k + '_fraction']:.1f}%)" for k in kinds),
            stats.describe_probability(int(r["diverged"]), int(r["n_samples"])),
            *(
                ()
                if event is None
                else (stats.describe_probability(int(event[r["controller"]]), int(r["n_samples"])),)
            ),
        )
        for _, r in f.iterrows()
    )
    event_column = () if event is None else ("P([failure] event), 95%",)
    lies = where_failure_lies(res, list(params), units or {}) if "failed" in res and params else ()
    return Section(
        "failures",
        "Failures",
        (
            Text(_failure_counts(f)),
            *lies,
            Table(
                "Failed samples per controller",
                (
                    "controller",
                    "samples",
                    *(k.replace("_", " ") for k in kinds),
                    "P(diverged), 95%",
                    *event_column,
                ),
                rows,
                note="diverged: the state left the attitude bound or became non-finite; qp nonconverged: "
                "at least "
                "one QP missed its tolerance; saturated: an input at its limit more than half of the time; "
                "any failure: any of these. P(diverged): the probability that a loop of the study's "
                "distribution diverges, k / n with its exact (Clopper-Pearson) 95% interval, or with no "
                "divergence the exact one-sided 95% bound 1 - 0.05^(1/n) (3.0 / n for large n); P([failure] "
                "event): the same for the study's failure event, where it has one.",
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


def where_failure_lies(res, params: list[str], units: dict[str, str]) -> tuple:
    """Each controller's failure rate over the quartiles of every sampled parameter (the exact 95%
    interval of each), the parameters its failure hinges on most first, and a map of the two that
    matter most over all controllers, the failed samples marked."""
    rates = stats.conditional_failure_rates(res, params)
    if rates.empty or not rates["failed"].any():
        return (Text("No sample met the study's [failure] event: there is nowhere to show it lies."),)
    rows = []
    for (c, p), g in rates.groupby(["controller", "parameter"], sort=False):
        cells = [f"{fmt(r.low, 3)}..{fmt(r.high, 3)}: {r.failed}/{r.n}" for r in g.itertuples()]
        rows.append((c, p, f"{100 * g['spread'].iloc[0]:.1f}%", "; ".join(cells)))
    table = Table(
        "Failure rate over each parameter's quartiles",
        ("controller", "parameter", "spread", "failed / samples per quartile"),
        rows,
        note="The samples of each controller in four equal-count bins of each sampled parameter, and how "
        "many of each met the study's [failure] event; spread: the largest bin's rate less the smallest's. "
        "A parameter whose bins differ little is not where failure lies. Any sample of the run can be run "
        "again as one closed loop and plotted (docs/simulate.md).",
        wrap=True,
    )
    blocks = [table]
    top = rates.groupby("parameter")["spread"].max().sort_values(ascending=False, kind="stable")
    if len(top) >= 2:
        px, py = top.index[0], top.index[1]
        controllers = list(res["controller"].unique())
        blocks.append(
            Figure(
                "failure-map",
                "Where failure lies",
                f"Every sample over {px} and {py}, the two parameters the failure rate varies most with; "
                "failed samples marked x.",
                F.png_bytes(F.failure_map(res, controllers, px, py, units)),
            )
        )
    return tuple(blocks)
