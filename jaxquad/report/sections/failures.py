"""The failures section: how many samples of each controller failed, and how."""

from __future__ import annotations

from jaxquad.analysis import stats
from jaxquad.report.document import Section, Table, Text


def failures_section(res) -> Section:
    """The count and share of each kind of failure (:func:`jaxquad.analysis.stats.failures`) per
    controller."""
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
    return Section(
        "failures",
        "Failures",
        (
            Text(_failure_counts(f)),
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
