"""What a run folder's report says: :func:`collect` reads a sweep's folder and returns a
:class:`~jaxquad.report.document.Report`, its sections in order; :func:`collect_failure` the same of a
failure run's folder (``jaxquad failure``).

A sweep's folder is read and verified by :func:`jaxquad.sweep.load_run` (and its study file reread for
its ``[paper]`` table by :mod:`jaxquad.report.source`), a failure run's by
:func:`jaxquad.sweep.failure_folder.load_failure_run`; each section is built by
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
from jaxquad.report.sections.failure_run import (
    cells_section,
    design_points_section,
    estimate_section,
    levels_section,
    where_section,
)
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
from jaxquad.sweep.failure_folder import FailureFolder, load_failure_run
from jaxquad.sweep.run_folder import Run, load_run, read_readings, read_traces
from jaxquad.sweep.storage import study_folder

#: The interpretation defaults in force, shipped with the package (docs/paper-notes.md links here).
NOTES = "paper-notes.md"

#: The sections a :class:`~jaxquad.report.worker.Helper` computes while this process does the others:
#: they need none of the statistics the others share, and they are about half of the work (the
#: readings' verdicts, the sensitivity figures).
HELPER_SECTIONS = ("readings", "sensitivity", "traces")
#: The title page's rows (:func:`provenance_rows`) a failure run shares with a sweep; the others are a
#: sweep's settings, and a failure run's own are added (:func:`_failure_provenance`).
FAILURE_PROVENANCE = (
    "warning",
    "study",
    "description",
    "run folder",
    "status",
    "precision",
    "plant",
    "uncertain parameters",
    "computed on",
    "study sha256",
    "started",
    "finished",
    "wall time",
    "machine",
    "versions",
    "report written",
    "note",
)
#: A failure run's settings the title page's other rows show already.
_SHOWN_SETTINGS = ("study_sha256", "controller", "method", "precision")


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
    return Report(
        title=f"jaxquad report: {name}",
        subtitle=study.description if study is not None else "",
        provenance=prov,
        sections=tuple(s for s in sections if s is not None),
        appendix=notes_appendix(),
    )


def notes_appendix() -> tuple:
    """The appendix of every report: the interpretation defaults in force (:data:`NOTES`), which the
    closed loops of a sweep and of a failure run alike ran under."""
    return parse_markdown((resources.files("jaxquad.report") / NOTES).read_text())


def collect_failure(run_dir: Path) -> Report:
    """The report of a finished failure run's folder (``jaxquad failure``): :func:`failure_report` of
    it, read and verified.

    Raises:
        RunFolderError: ``run_dir`` is not a finished, intact failure run
            (:func:`jaxquad.sweep.failure_folder.load_failure_run`; the message names the file at fault).
    """
    return failure_report(load_failure_run(run_dir))


def failure_report(run: FailureFolder) -> Report:
    """The report of a failure run, from what its folder holds (``run``: a
    :class:`~jaxquad.sweep.failure_folder.FailureFolder`): the estimate with its failure event and
    notes, the cells, subset simulation's levels, the design points, where failure lies, and the
    study file; the title page's provenance from the manifest."""
    record, study = run.record, run.study
    params = list(record.get("parameters", []))
    discrete = list(dict.fromkeys(k for c in record.get("cells", []) for k in c.get("values", {})))
    units = _param_units(study, [*params, *discrete])
    name = record.get("study") or run.manifest.get("study_name", run.path.name)
    controller = record.get("controller", run.manifest.get("settings", {}).get("controller"))
    sections = [
        estimate_section(record),
        cells_section(record),
        levels_section(record),
        design_points_section(record, units),
        where_section(record, run.evaluations, units),
        study_file_section(run.study_text),
    ]
    return Report(
        title=f"jaxquad failure report: {name}, {controller}",
        subtitle=study.description if study is not None else "",
        provenance=_failure_provenance(run, name, controller, [*params, *discrete]),
        sections=tuple(s for s in sections if s is not None),
        appendix=notes_appendix(),
    )


def _failure_provenance(run: FailureFolder, name: str, controller: str, params: list[str]):
    """The title page's rows of a failure run: the sweep's that it shares (:data:`FAILURE_PROVENANCE`),
    with the controller, the method and the run's settings after the run folder's status."""
    study, manifest = run.study, run.manifest
    note = "" if study is not None else "study.toml no longer validates: the study's own rows are left out"
    warnings = model_mismatch(study) if study is not None else ()
    rows = provenance_rows(manifest, run.path, study, name, [controller], params, (note,), warnings=warnings)
    rows = [r for r in rows if r[0] in FAILURE_PROVENANCE]
    settings = manifest.get("settings", {})
    own = [
        ("controller", str(controller)),
        ("method", str(run.record.get("method", settings.get("method")))),
        ("settings", ", ".join(f"{k} {v}" for k, v in settings.items() if k not in _SHOWN_SETTINGS) or "-"),
    ]
    at = next((i + 1 for i, r in enumerate(rows) if r[0] == "status"), len(rows))
    return tuple(rows[:at] + own + rows[at:])
