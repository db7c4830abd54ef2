"""What each of the paper's open readings changes: paired effects on the key metrics, flipped verdicts.

Both take the base results (the default readings) and one reading's results on the same samples:
the reading's run holds only the controllers it can change, each paired sample by sample with the
same controller's base run (:func:`jaxquad.analysis.stats.paired`, so the CIs are paired bootstrap
intervals), and the paper's claims are judged on the base and on the base with those controllers'
rows replaced by the reading's.
"""

from __future__ import annotations

import pandas as pd

from jaxquad.analysis import stats
from jaxquad.analysis.claims import Verdict, evaluate, with_derived
from jaxquad.study.paper import Paper

EFFECT_COLUMNS = ("controller", "metric", "n_pairs", "rel_diff", "rel_ci_low", "rel_ci_high", "win_rate")


def effects(base: pd.DataFrame, reading: pd.DataFrame, metrics) -> pd.DataFrame:
    """Per (controller of ``reading``, metric): the paired relative change of the mean under the
    reading against the base (``rel_diff`` = mean(reading) / mean(base) - 1 over the samples valid in
    both, with its 95% CI), and the fraction of samples where the reading is lower (``win_rate``)."""
    base, reading = with_derived(base), with_derived(reading)
    rows = []
    for c in reading["controller"].unique():
        pair = pd.concat(
            [base[base["controller"] == c].assign(controller="base"), reading[reading["controller"] == c]]
        )
        pair.loc[pair["controller"] == c, "controller"] = "reading"
        for m in metrics:
            p = stats.paired(pair, m, baseline="base").iloc[0]
            rows.append({"controller": c, "metric": m, **{k: p[k] for k in EFFECT_COLUMNS[2:]}})
    return pd.DataFrame(rows, columns=EFFECT_COLUMNS)


def flipped(
    paper: Paper, base: pd.DataFrame, reading: pd.DataFrame, *, before: list[Verdict] | None = None
) -> list[tuple[Verdict, Verdict]]:
    """(base verdict, verdict under the reading) of every claim whose verdict the reading changes.
    ``before``: ``evaluate(paper, base)`` where the caller has it already (the report judges the
    base once for all its readings)."""
    changed = set(reading["controller"])
    under = pd.concat([base[~base["controller"].isin(changed)], reading], ignore_index=True)
    before = evaluate(paper, base) if before is None else before
    after = evaluate(paper, under)
    return [(b, a) for b, a in zip(before, after, strict=True) if b.verdict != a.verdict]
