"""Study files: the paper's studies load; each kind of bad input names its key."""

import copy
from pathlib import Path

import pytest

from jaxquad.study import StudyError, load_study, parse_study

pytestmark = pytest.mark.quick

STUDIES = sorted((Path(__file__).parent.parent / "studies").glob("*.toml"))

BASE = {
    "sampler": {"method": "random", "samples": 8, "seed": 1},
    "scenario": {"reference": "tracking", "steps": 20},
    "controllers": {
        "do-afmpc": {"type": "do-afmpc"},
        "np6": {"type": "do-afmpc", "adaptive": False, "np_init": 6, "np_max": 20},
    },
    "uncertain": {"inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}},
}


@pytest.mark.parametrize("path", STUDIES, ids=[p.stem for p in STUDIES])
def test_shipped_studies_validate(path):
    study = load_study(path)
    assert study.name == path.stem and study.controllers and study.sampler.samples >= 1


def test_base_study_parses():
    s = parse_study(BASE)
    assert s.controller_names == ("do-afmpc", "np6")
    assert s.uncertain_dict["inertia_x"].relative


def _with(path, value):
    d = copy.deepcopy(BASE)
    *head, last = path
    t = d
    for k in head:
        t = t.setdefault(k, {})
    if value is ...:
        del t[last]
    else:
        t[last] = value
    return d


@pytest.mark.parametrize(
    "path, value, needle",
    [
        (("bogus",), 1, "bogus: unknown key"),
        (("sampler", "samples"), 0, "sampler.samples: must be >= 1"),
        (("sampler", "samples"), "many", "sampler.samples: must be an integer"),
        (("sampler", "method"), "halton", "sampler.method: must be one of"),
        (("sampler", "seed"), -1, "sampler.seed"),
        (("scenario", "steps"), 2.5, "scenario.steps: must be an integer"),
        (("scenario", "reference"), "landing", "scenario.reference"),
        (("scenario", "dt"), 0.0, "scenario.dt"),
        (("scenario", "typo"), 1, "scenario.typo: unknown key"),
        (("precision",), "float16", "precision: must be one of"),
        (("controllers", "x", "type"), "lqr", "controllers.x.type"),
        (("controllers", "np6", "np_min"), 25, "controllers.np6.np_min: must be <= np_max (got 25 > 20)"),
        (("controllers", "np6", "np_max"), 4, "controllers.np6"),
        (("controllers", "np6", "gain"), 1.0, "controllers.np6.gain: unknown key"),
        (("controllers", "np6", "adaptive"), "no", "controllers.np6.adaptive: must be true or false"),
        (("uncertain", "inertia_x", "low"), 1.2, "uncertain.inertia_x.low: must be <= high (got 1.2 > 1.1)"),
        (("uncertain", "inertia_x", "low"), -0.1, "uncertain.inertia_x.low: must be > 0"),
        (("uncertain", "inertia_x", "dist"), "cauchy", "uncertain.inertia_x.dist"),
        (("uncertain", "inertia_x", "dist"), "normal", "uncertain.inertia_x"),
        (
            ("uncertain", "inertia_q"),
            {"dist": "uniform", "low": 0, "high": 1},
            "uncertain.inertia_q: unknown",
        ),
        (
            ("uncertain", "np6.sigma_deg"),
            {"dist": "uniform", "low": 0, "high": 30},
            "uncertain.np6.sigma_deg.low",
        ),
        (("uncertain", "nope.sigma_deg"), {"dist": "uniform", "low": 1, "high": 30}, "no controller named"),
        (("uncertain", "x0_roll"), {"dist": "normal", "mean": 0, "std": 0}, "uncertain.x0_roll.std"),
        (
            ("uncertain", "disturbance_amplitude"),
            {"dist": "loguniform", "low": 0, "high": 1},
            "uncertain.disturbance_amplitude.low",
        ),
        (("uncertain", "x0_roll"), {"dist": "choice", "values": []}, "uncertain.x0_roll.values"),
        (("uncertain", "x0_roll"), {"dist": "uniform", "low": 0}, "uncertain.x0_roll.high: missing"),
    ],
)
def test_bad_input_names_the_key(path, value, needle):
    with pytest.raises(StudyError) as e:
        parse_study(_with(path, value))
    assert needle in str(e.value)


def test_inertia_must_be_positive_in_absolute_terms():
    d = _with(("uncertain", "inertia_x"), {"dist": "uniform", "low": 0.0, "high": 0.03})
    with pytest.raises(StudyError, match=r"uncertain.inertia_x.low: must be > 0"):
        parse_study(d)


def test_overrides_are_validated():
    s = parse_study(BASE)
    with pytest.raises(StudyError, match="^samples: must be >= 1"):
        s.with_overrides(samples=0)
    with pytest.raises(StudyError, match="^controllers: unknown pid"):
        s.with_overrides(controllers=["pid"])
    assert s.with_overrides(controllers=["np6"]).controller_names == ("np6",)


def test_digest_ignores_formatting_but_not_content():
    a, b = parse_study(BASE), parse_study(copy.deepcopy(BASE))
    assert a.digest() == b.digest()
    assert a.digest() != a.with_overrides(seed=2).digest()
