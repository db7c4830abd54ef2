"""The report as a PDF: ``report.html`` itself, laid out by WeasyPrint with the print rules of its
stylesheet (A4 landscape, page numbers, each section on a new page, the title page with the verdicts).

One rendering of one document, so the PDF cannot say something the HTML does not; every figure is
the HTML's PNG. WeasyPrint is pure Python over Pango, a system library (Debian: ``libpango-1.0-0``,
``libpangoft2-1.0-0``); where Pango is missing, :func:`pdf_unavailable` says so and the report is
written without its PDF.
"""

from __future__ import annotations

import functools
import logging


@functools.cache
def _weasyprint():
    try:
        import weasyprint
    except (ImportError, OSError) as e:  # OSError: WeasyPrint is installed but Pango is not
        return None, f"{type(e).__name__}: {e}"
    return weasyprint, ""


def pdf_unavailable() -> str:
    """Why no PDF can be written here ("" when it can): WeasyPrint or its system libraries missing."""
    module, why = _weasyprint()
    if module is not None:
        return ""
    return (
        f"report.pdf not written: WeasyPrint could not be loaded ({why}). It needs Pango: on Debian or "
        "Ubuntu, apt-get install libpango-1.0-0 libpangoft2-1.0-0; report.html is complete without it."
    )


def write_pdf(html: str, path) -> None:
    """Render the report's HTML to ``path`` (print media)."""
    weasyprint, why = _weasyprint()
    if weasyprint is None:
        raise RuntimeError(pdf_unavailable())
    # WeasyPrint logs every CSS rule meant for screens only (e.g. a media query it skips) as a warning;
    # they are expected here, not problems of the report.
    logging.getLogger("weasyprint").setLevel(logging.ERROR)
    weasyprint.HTML(string=html).write_pdf(path)
