"""The section on how much each of the paper's open readings moves the result (``jaxquad readings``):
the paired change of the key metrics under each alternative reading, and the claims whose verdict it
changes (:mod:`jaxquad.analysis.reading_effects`)."""

from __future__ import annotations

from jaxquad.analysis import claims as claims_mod
from jaxquad.analysis import reading_effects
from jaxquad.report import figures as F
from jaxquad.report.document import Section, Table, Text, pct_ci
from jaxquad.study.readings import READINGS, reading
from jaxquad.sweep.run_folder import Readings

READING_METRICS = ("rmse_norm_rad", "rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad")


def readings_section(found: Readings | None, paper) -> Section | None:
    """How much each of the paper's open readings moves the result.

    Args:
        found: the readings' samples, the base results on them and each reading's results
            (:func:`jaxquad.sweep.run_folder.read_readings`); None: the run has no readings.
        paper: the study's Paper, or None (then no verdicts).
    """
    if found is None:
        return None
    base, runs = found.base, found.runs
    rows, flips = [], []
    base_verdicts = None if paper is None else claims_mod.evaluate(paper, base)
    for name, results in runs.items():
        r = reading(name)
        eff = reading_effects.effects(base, results, READING_METRICS).set_index(["controller", "metric"])
        for c in results["controller"].unique():
            cells = [pct_ci(*(eff.loc[(c, m), k] for k in ("rel_diff", "rel_ci_low", "rel_ci_high")))
                     for m in READING_METRICS]  # fmt: skip
            rows.append((name, r.alternative, c, *cells))
        if paper is not None:
            for before, after in reading_effects.flipped(paper, base, results, before=base_verdicts):
                flips.append((name, before.claim.text, before.verdict, after.verdict))
    n = found.samples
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
