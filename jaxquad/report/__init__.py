"""Reports of a finished sweep or failure run: ``report.html``, ``report.pdf`` and ``figures/*.png``
in its run folder.

``content`` (:func:`~jaxquad.report.content.collect`; :func:`~jaxquad.report.content.collect_failure`
for a failure run, ``jaxquad failure``) reads the run folder (verified by
:func:`jaxquad.sweep.load_run`; ``source`` rereads its study file and searches) into a ``document``
(sections of tables, figures and text, and how numbers are written), each section built by a module
of ``sections`` (statistics from :mod:`jaxquad.analysis.stats`, paper claims from
:mod:`jaxquad.analysis.claims`) and the appendix by ``markdown``; ``html`` lays it out as one page
and ``pdf`` renders that page for print (WeasyPrint); ``figures`` draws; ``worker`` is the helper
process that computes some sections meanwhile. Host side only (pandas, matplotlib, jinja2,
weasyprint).

Every file is rendered in memory (or to a temporary name) first and moved into place, so an
error leaves the previous report, or none, never a half-written one.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from jaxquad.report import figures
from jaxquad.report.content import collect, collect_failure
from jaxquad.report.document import Figure
from jaxquad.report.html import render_html
from jaxquad.report.pdf import pdf_unavailable, write_pdf
from jaxquad.report.worker import Helper, wanted
from jaxquad.sweep.storage import is_failure_run, naming, write_atomic

__all__ = ["build_report", "collect", "collect_failure", "report_helper"]


def report_helper() -> Helper | None:
    """A second process for :func:`build_report`, started now so that it imports matplotlib and
    WeasyPrint meanwhile; None where it cannot pay (one CPU, or ``JAXQUAD_REPORT_HELPER=0``).
    Close it when done (it is a context manager)."""
    if not wanted():
        return None
    try:
        return Helper(warm=(figures.warm_up, pdf_unavailable))
    except OSError:  # no Python to start (an embedded or frozen interpreter): one process
        return None


def build_report(run_dir: str | os.PathLike, *, helper: Helper | None = None) -> dict[str, Path]:
    """Write the report of the sweep, or of the failure run (``jaxquad failure``), in ``run_dir``.

    ``helper`` (:func:`report_helper`): a second process that computes some of the sections
    (:data:`jaxquad.report.content.HELPER_SECTIONS`) while this one computes the others, then lays
    out the PDF; the files are the same without it.

    Returns:
        Paths by name: ``html``, ``pdf``, and ``figure:<name>`` for each PNG under ``figures/``. Without
        ``pdf`` where WeasyPrint cannot run here (a warning says why; a stale ``report.pdf`` is removed,
        so the folder never holds a PDF that disagrees with the HTML).

    Raises:
        RunFolderError: ``run_dir`` is not a finished, intact run folder (:func:`jaxquad.sweep.load_run`,
            or :func:`jaxquad.sweep.failure_folder.load_failure_run` for a failure run; the message names
            the file at fault).
    """
    run_dir = Path(run_dir)
    # A failure run's folder says so in its manifest; its report has no sections for a helper.
    report = collect_failure(run_dir) if is_failure_run(run_dir) else collect(run_dir, helper)
    html = render_html(report)
    pdf_path = run_dir / "report.pdf"
    tmp = pdf_path.with_name(f".{pdf_path.name}.{os.getpid()}.tmp")
    # Asked of the helper where there is one: this process then never imports WeasyPrint.
    missing = pdf_unavailable() if helper is None else helper.call(pdf_unavailable)
    try:
        if not missing:
            # First, as without a helper: a PDF that fails leaves the previous report as it was.
            try:
                if helper is None:
                    write_pdf(html, tmp)
                else:
                    helper.call(write_pdf, html, tmp)
            except OSError as e:
                raise naming(e, pdf_path) from None
        figs = run_dir / "figures"
        figs.mkdir(exist_ok=True)
        paths: dict[str, Path] = {}
        for s in report.sections:
            for b in s.blocks:
                if isinstance(b, Figure):
                    paths[f"figure:{b.name}"] = figs / f"{b.name}.png"
                    write_atomic(paths[f"figure:{b.name}"], b.png)
        write_atomic(run_dir / "report.html", html.encode())
        if missing:
            pdf_path.unlink(missing_ok=True)
            warnings.warn(missing, RuntimeWarning, stacklevel=2)
            return {"html": run_dir / "report.html", **paths}
        os.replace(tmp, pdf_path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"html": run_dir / "report.html", "pdf": pdf_path, **paths}
