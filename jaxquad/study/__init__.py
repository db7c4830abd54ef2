"""What a study is: its file format, the parameter registry, the design of its samples.

The bottom of the host side (plain Python, numpy and scipy; JAX only to build nominal controllers
and to apply parameters to pytrees). Modules, lowest first:

- ``errors``: :class:`StudyError` and the checks that raise it;
- ``spec``: the validated study as frozen dataclasses;
- ``parameters``: the registry of uncertain parameters (one entry each, with its ``apply``);
- ``controllers``: the fixed options of each controller type and the controller a spec builds;
- ``columns``: the columns of a sweep's results;
- ``nominal``: a sampled parameter's nominal value in a study;
- ``paper``: the schema of a study's ``[paper]`` figures and claims;
- ``parse``: study files read and validated;
- ``design``: the samples' parameter values, drawn up front from the seed.
"""

from jaxquad.study.controllers import build_controller
from jaxquad.study.design import draw_design
from jaxquad.study.errors import StudyError
from jaxquad.study.parameters import CONTROLLER_OPTIONS, PLANT_AND_SCENARIO, LoopInputs, Parameter
from jaxquad.study.parse import load_study, parse_study, read_study_text, study_from_text
from jaxquad.study.spec import (
    ControllerSpec,
    Distribution,
    SamplerSpec,
    ScenarioSpec,
    Study,
    TimingSpec,
    saltelli_base_points,
)

__all__ = [
    "CONTROLLER_OPTIONS",
    "PLANT_AND_SCENARIO",
    "ControllerSpec",
    "Distribution",
    "LoopInputs",
    "Parameter",
    "SamplerSpec",
    "ScenarioSpec",
    "Study",
    "StudyError",
    "TimingSpec",
    "build_controller",
    "draw_design",
    "load_study",
    "parse_study",
    "read_study_text",
    "saltelli_base_points",
    "study_from_text",
]
