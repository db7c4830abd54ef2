"""The paper's open readings, each an option with a default and an alternative (docs/paper-notes.md).

A study may ask (``[readings]``) how much its results hinge on them: the study is run again under each
alternative reading, one at a time, on the same samples (:mod:`jaxquad.sweep.reading_runs`), and the
report shows each reading's paired change and the claims whose verdict it flips
(:mod:`jaxquad.analysis.reading_effects`). This module says what the readings are and which of a study's
controllers each can change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from jaxquad.controllers.base import PREVIOUS_INPUTS
from jaxquad.controllers.mpc import CONSTRAINTS, HORIZON_UPDATES, INPUT_WEIGHTS
from jaxquad.simulate import DISTURBANCE_STEPS
from jaxquad.study.errors import StudyError, boolean, check_keys, integer, table
from jaxquad.study.spec import ControllerSpec, ReadingsSpec, Study


@dataclasses.dataclass(frozen=True)
class Reading:
    """One open reading: the study key ``key`` of ``[controllers.NAME]`` or ``[scenario]``
    (``where``), its ``default`` and its ``alternative``, what the alternative means, and
    ``changes(spec, study)``: whether the alternative can change that controller's results."""

    key: str
    where: str
    default: str
    alternative: str
    doc: str
    changes: Callable[[ControllerSpec, Study], bool]


def _adaptive(spec: ControllerSpec, study: Study) -> bool:
    return spec.type in ("afmpc", "do-afmpc") and spec.option_dict.get("adaptive", True)


def _observer(spec: ControllerSpec, study: Study) -> bool:
    return spec.type == "do-afmpc"  # the compensation u_d is 0 without the observer


def _any(spec: ControllerSpec, study: Study) -> bool:
    return not spec.user  # a user controller's options are its factory's own


def _disturbed(spec: ControllerSpec, study: Study) -> bool:
    sc = study.scenario
    return (
        sc.disturbance_amplitude != 0
        or "disturbance_amplitude" in study.uncertain_dict
        or bool(sc.disturbance_signal)
    )


def _paper_limits(spec: ControllerSpec, study: Study) -> bool:
    return study.scenario.limits == "paper"


#: Every open reading with a plausible alternative, in the order the report lists them.
READINGS: tuple[Reading, ...] = (
    Reading("horizon_update", "controllers", *HORIZON_UPDATES,
            "solve step k's QP with the current Np, then adapt it for k + 1 (note 11)", _adaptive),
    Reading("input_weight", "controllers", *INPUT_WEIGHTS,
            "W penalises the applied u = u_c + u_d, not the MPC's own move u_c", _observer),
    Reading("constraints", "controllers", *CONSTRAINTS,
            "the QP limits u_c itself, ignoring the compensation u_d (note 8 has them on u)", _observer),
    Reading("previous_input", "controllers", *PREVIOUS_INPUTS,
            "no u(-1): the first move is limited in amplitude only, not in rate from rest", _any),
    Reading("disturbance_step", "scenario", *DISTURBANCE_STEPS,
            "the disturbance held at d(k dt) over each sample instead of evaluated at every RK4 stage",
            _disturbed),
    Reading("limits", "scenario", "paper", "motor-plus",
            "Section 2's torque limit, 0.837 N m on roll and pitch, instead of Section 6's 1.182 (note 7)",
            _paper_limits),
)  # fmt: skip
NAMES = tuple(r.key for r in READINGS)


def reading(name: str) -> Reading:
    return next(r for r in READINGS if r.key == name)


def affected(study: Study, r: Reading) -> tuple[str, ...]:
    """The study's controllers whose results the alternative of ``r`` can change (none already has
    it as a fixed option)."""
    out = []
    for spec in study.controllers:
        if not r.changes(spec, study):
            continue
        current = (
            spec.option_dict.get(r.key, r.default)
            if r.where == "controllers"
            else getattr(study.scenario, r.key)
        )
        if current != r.alternative:
            out.append(spec.name)
    return tuple(out)


def variant(study: Study, r: Reading) -> Study:
    """The study under the alternative of ``r`` (for the controllers it changes, or its scenario)."""
    if r.where == "scenario":
        return dataclasses.replace(
            study, scenario=dataclasses.replace(study.scenario, **{r.key: r.alternative})
        )
    names = affected(study, r)
    controllers = tuple(
        dataclasses.replace(c, options=tuple(sorted({**c.option_dict, r.key: r.alternative}.items())))
        if c.name in names
        else c
        for c in study.controllers
    )
    return dataclasses.replace(study, controllers=controllers)


def parse_readings(t: dict, samples: int) -> ReadingsSpec:
    """Validate ``[readings]`` (``samples`` at most the study's)."""
    t = table("readings", t)
    check_keys("readings", t, ("enabled", "samples", "names"))
    d = ReadingsSpec()
    names = t.get("names", list(NAMES))
    if not isinstance(names, list) or not names or any(n not in NAMES for n in names):
        raise StudyError("readings.names", f"must be a non-empty list of {', '.join(NAMES)}; got {names!r}")
    return ReadingsSpec(
        enabled=boolean("readings.enabled", t.get("enabled", d.enabled)),
        samples=integer("readings.samples", t.get("samples", min(d.samples, samples)), 1, samples),
        names=tuple(n for n in NAMES if n in names),
    )
