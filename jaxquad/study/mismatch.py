"""Plants far from a controller's model: what a study should say before its results are read.

A built-in controller is designed for one inertia (the airframe's nominal, or its ``model_inertia``);
the loops fly the sampled plants. Where a sampled inertia differs from the model's by more than
:data:`MISMATCH_FACTOR` on any axis, the study is testing a controller outside what any design
allows for: the plant's angular acceleration per unit torque is off by that factor, and a factor 2
is a gain margin of 6 dB, the classical minimum a loop is designed to keep. It still runs (a study
may mean to explore that), with a warning on stderr and in the report. The limits cannot differ:
every controller's QP bounds and saturation are the limits in force.
"""

from __future__ import annotations

import numpy as np

from jaxquad.controllers.design import MODEL_INERTIA
from jaxquad.dynamics import AXES
from jaxquad.study.spec import Distribution, Study

#: A plant inertia this many times the model's, or its inverse, is warned of (module docstring).
MISMATCH_FACTOR = 2.0
#: A normal distribution's support as far as the warning is concerned: mean +- this many std.
NORMAL_SPAN = 4.0


def support(dist: Distribution) -> tuple[float, float]:
    """(lowest, highest) value a distribution gives (a normal's within :data:`NORMAL_SPAN` std)."""
    if dist.values is not None:
        return min(dist.values), max(dist.values)
    if dist.dist == "normal":
        return dist.mean - NORMAL_SPAN * dist.std, dist.mean + NORMAL_SPAN * dist.std
    return dist.low, dist.high


def inertia_ranges(study: Study) -> list[tuple[float, float]]:
    """Per axis, the (lowest, highest) true inertia the study's samples can have, kg m^2."""
    nominal = study.scenario.airframe.inertia
    uncertain = study.uncertain_dict
    out = []
    for i, axis in enumerate("xyz"):
        dist = uncertain.get(f"inertia_{axis}")
        if dist is None:
            out.append((nominal[i], nominal[i]))
            continue
        lo, hi = support(dist)
        if dist.relative:
            lo, hi = lo * nominal[i], hi * nominal[i]
        out.append((lo, hi))
    return out


def model_mismatch(study: Study) -> list[str]:
    """One sentence per built-in controller whose model is more than :data:`MISMATCH_FACTOR` from a
    plant the study samples (none for ``model = "sampled"`` or a user's controller)."""
    ranges = inertia_ranges(study)
    messages = []
    for c in study.controllers:
        if c.user or c.model == "sampled":
            continue
        model = c.option_dict.get(MODEL_INERTIA, study.scenario.airframe.inertia)
        bad = []
        for axis, m, (lo, hi) in zip(AXES, model, ranges, strict=True):
            ratio = max(hi / m, m / lo) if lo > 0 else np.inf
            if ratio > MISMATCH_FACTOR:
                bad.append(f"{axis} {lo:.3g}..{hi:.3g} against the model's {m:.3g} kg m^2 ({ratio:.3g}x)")
        if bad:
            messages.append(
                f"controllers.{c.name}: the plant's inertia differs from the controller's model by more than "
                f"{MISMATCH_FACTOR:g}x ({'; '.join(bad)}): a gain margin of 6 dB used up before any other "
                "uncertainty. Give the controller model = 'sampled' or a model_inertia near the plant's, or "
                "the [plant] the loops fly"
            )
    return messages


def all_failed(results) -> list[str]:
    """One sentence per controller every one of whose loops diverged (``results``: a sweep's rows)."""
    messages = []
    for name, g in results.groupby("controller", sort=False):
        if len(g) and bool(g["diverged"].all()):
            messages.append(
                f"controllers.{name}: every one of its {len(g)} loops diverged; its statistics describe no "
                "surviving loop (check its design against the [plant], docs/airframe.md)"
            )
    return messages
