"""The sections of the searches kept in a run folder: gain tuning (``jaxquad tune``, ``tuning/``)
and the worst-case search (``jaxquad worst-case``, ``worst-case/``)."""

from __future__ import annotations

import pandas as pd

from jaxquad.report import figures as F
from jaxquad.report.document import Figure, Section, Table, Text, fmt, pct


def tuning_section(found: tuple[dict, pd.DataFrame] | None) -> Section | None:
    """``jaxquad tune``'s results kept in the run folder: ``found`` is its ``summary.json`` and
    ``curve.csv`` (:func:`jaxquad.report.source.read_search`), None where there are none."""
    if found is None:
        return None
    t, curve = found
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
        f"the {t['objective']} of J = sum of squared per-axis RMSE"
        f"{_chatter_term(t.get('chatter_weight') or 0.0)}. Diverged held-out samples: "
        f"{t['heldout_diverged_before']} before, {t['heldout_diverged_after']} after; the largest gradient "
        f"norm was {fmt(t['max_grad_norm'])}, with {t['nonfinite_gradient_steps']} non-finite step(s). "
        f"The tuned controller is in tuning/tuned.toml; tuning/heldout/ has the held-out sweep."
    )
    fig = Figure(
        "tuning-learning-curve",
        "Learning curve",
        "Training objective and gradient norm per step.",
        F.png_bytes(F.learning_curve(curve, t["objective"])),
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


def worst_case_section(found: tuple[dict, pd.DataFrame] | None) -> Section | None:
    """``jaxquad worst-case``'s results kept in the run folder: ``found`` is its ``summary.json`` and
    ``curve.csv`` (:func:`jaxquad.report.source.read_search`), None where there are none."""
    if found is None:
        return None
    w, curve = found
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
    intro = Text(
        f"{w['controller']}: a Monte Carlo of {w['samples']} samples ({w['diverged_samples']} diverged); "
        f"then {w['steps']} steps of projected gradient ascent from the {w['starts']} worst samples within "
        f"bounds ({w['found_diverged']} search result(s) diverged). Every cost of the search is re-scored by "
        "the unbatched closed loop."
    )
    fig = Figure(
        "worst-case-search",
        "Worst-case search",
        "Cost J per ascent step of each start.",
        F.png_bytes(F.search_curves(curve)),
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


def _chatter_term(weight: float) -> str:
    """The objective's chatter term as the tuning ran it (none at weight 0, the default)."""
    return f" + {weight:g} x sum of squared per-axis chatter (N m/s)" if weight else ""
