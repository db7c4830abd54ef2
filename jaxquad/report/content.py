"""What a run folder's report says: :func:`collect` reads the folder and returns a
:class:`~jaxquad.report.document.Report`, its sections in order.

The folder is read and verified by :func:`jaxquad.sweep.load_run` (and its study file reread for
its ``[paper]`` table by :mod:`jaxquad.report.source`); each section is built by
:mod:`jaxquad.report.sections`. The sections :data:`HELPER_SECTIONS` read only :class:`_Shared` (plain,
picklable data), so a helper process (:mod:`jaxquad.report.worker`) can compute them while this one
computes the others; the report is the same either way.
"""

from __future__ import annotations

import dataclasses
from importlib import resources
from pathlib import Path

import pandas as pd

from jaxquad.analysis import claims as claims_mod
from jaxquad.analysis import stats
from jaxquad.report.document import Report, Section
from jaxquad.report.markdown import parse_markdown
from jaxquad.report.sections.failures import failures_section
from jaxquad.report.sections.paper_tables import paper_section
from jaxquad.report.sections.provenance import provenance_rows, study_file_section
from jaxquad.report.sections.reading_changes import readings_section
from jaxquad.report.sections.search_results import tuning_section, worst_case_section
from jaxquad.report.sections.statistics import (
    PAIRED,
    SUMMARY,
    convergence_section,
    headline_section,
    paired_section,
    sensitivity_section,
    summary_section,
    timing_section,
    traces_section,
)
from jaxquad.report.source import load_study_file, read_search
from jaxquad.study.mismatch import all_failed, model_mismatch
from jaxquad.study.parameters import unit_of
from jaxquad.sweep.run_folder import Run, load_run, read_readings, read_traces
from jaxquad.sweep.storage import study_folder

#: The interpretation defaults in force, shipped with the package (docs/paper-notes.md links here).
NOTES = "paper-notes.md"

#: The sections a :class:`~jaxquad.report.worker.Helper` computes while this process does the others:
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


def _param_units(study, params) -> dict[str, str]:
    controllers = {c.name: c for c in study.controllers} if study is not None else {}
    return {p: unit_of(p, controllers) for p in params}


def _baseline(study, controllers) -> str:
    """The paper's controller (DO-AFMPC with its adaptive horizon) when the run has one, else the first."""
    if "do-afmpc" in controllers:
        return "do-afmpc"
    if study is not None:
        for c in study.controllers:
            if c.name in controllers and c.type == "do-afmpc" and c.option_dict.get("adaptive", True):
                return c.name
    return controllers[0]


def _inputs(run: Run) -> _Inputs:
    run_dir, manifest = run.path, run.manifest
    text, study, paper, load_note = load_study_file(
        run_dir, manifest.get("study_name", run_dir.name), study_folder(manifest)
    )
    res = claims_mod.with_derived(run.results)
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
        readings_section(read_readings(shared.run_dir), shared.paper),
        sensitivity_section(shared.res, shared.controllers, shared.params, shared.units, shared.saltelli),
        traces_section(read_traces(shared.run_dir), shared.res, shared.controllers),
    )


def collect(run_dir: Path, helper=None) -> Report:
    """The report of a finished run folder. ``helper``: a :class:`~jaxquad.report.worker.Helper`
    that computes :func:`helper_sections` meanwhile (the same sections either way).

    Raises:
        RunFolderError: ``run_dir`` is not a finished, intact run folder (:func:`jaxquad.sweep.load_run`).
    """
    run = load_run(run_dir)
    run_dir, manifest = run.path, run.manifest
    inp = _inputs(run)
    if helper is not None:
        helper.submit(helper_sections, inp.shared)
    study, paper, res, controllers = inp.study, inp.shared.paper, inp.shared.res, inp.shared.controllers
    timing = run.timing
    name = study.name if study is not None else manifest.get("study_name", run_dir.name)
    prov = provenance_rows(
        manifest,
        run_dir,
        study,
        name,
        controllers,
        inp.shared.params,
        # Where the study cannot be read again, the study file's own note says why.
        (inp.load_note, run.note if run.study is not None else ""),
        warnings=(*(model_mismatch(study) if study is not None else ()), *all_failed(res)),
    )
    baseline = inp.baseline
    source = paper.source if paper is not None and paper.source else "paper"
    # The statistics the headline, the summary and the paired comparison share, computed once.
    desc = stats.describe(res, [m for m in SUMMARY if m in res]).set_index(["controller", "metric"])
    pairs = {m: stats.paired(res, m, baseline=baseline) for m in PAIRED} if len(controllers) > 1 else {}
    headline = headline_section(res, controllers, baseline, paper, timing, desc, pairs)
    beside_paper = paper_section(paper, res, timing, source)
    summary = summary_section(res, controllers, desc)
    paired = paired_section(controllers, baseline, pairs)
    convergence = convergence_section(res, controllers)
    rest = [
        failures_section(res, inp.shared.params, inp.shared.units),
        timing_section(timing),
        tuning_section(read_search(run_dir, "tuning")),
        worst_case_section(read_search(run_dir, "worst-case")),
        study_file_section(inp.text),
    ]
    readings, sensitivity, traces = helper.result() if helper is not None else helper_sections(inp.shared)
    sections = [headline, beside_paper, readings, summary, paired, sensitivity, convergence, traces, *rest]
    appendix = parse_markdown((resources.files("jaxquad.report") / NOTES).read_text())
    return Report(
        title=f"jaxquad report: {name}",
        subtitle=study.description if study is not None else "",
        provenance=prov,
        sections=tuple(s for s in sections if s is not None),
        appendix=appendix,
    )
