"""Reports of a finished sweep: ``report.html``, ``report.pdf`` and ``figures/*.png`` in its run folder.

``content`` reads the run folder into sections of tables, figures and text (statistics from
:mod:`jaxquad.analysis.stats`, paper claims from :mod:`jaxquad.analysis.claims`); ``html`` lays it out
as one page and ``pdf`` renders that page for print (WeasyPrint); ``figures`` draws. Host side only
(pandas, matplotlib, jinja2, weasyprint).

Every file is rendered in memory (or to a temporary name) first and moved into place, so an
error leaves the previous report, or none, never a half-written one.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from jaxquad.report.content import Figure, ReportError, check_run_dir, collect
from jaxquad.report.html import render_html
from jaxquad.report.pdf import pdf_unavailable, write_pdf
from jaxquad.sweep.storage import write_atomic

__all__ = ["ReportError", "build_report", "check_run_dir"]


def build_report(run_dir: str | os.PathLike) -> dict[str, Path]:
    """Write the report of the sweep in ``run_dir``.

    Returns:
        Paths by name: ``html``, ``pdf``, and ``figure:<name>`` for each PNG under ``figures/``. Without
        ``pdf`` where WeasyPrint cannot run here (a warning says why; a stale ``report.pdf`` is removed,
        so the folder never holds a PDF that disagrees with the HTML).

    Raises:
        ReportError: ``run_dir`` is not a finished run folder (the message names what is missing).
    """
    run_dir = Path(run_dir)
    report = collect(run_dir)
    html = render_html(report)
    pdf_path = run_dir / "report.pdf"
    tmp = pdf_path.with_name(f".{pdf_path.name}.{os.getpid()}.tmp")
    missing = pdf_unavailable()
    try:
        if not missing:
            write_pdf(html, tmp)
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
