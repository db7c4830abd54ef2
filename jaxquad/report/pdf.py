"""The report as a paginated PDF (matplotlib's PdfPages): the same content as the HTML.

A title page with the provenance, tables drawn as matplotlib tables (long ones continue over
pages, cells wrapped), one figure per page with its title and caption, text pages for the study
file and the appendix. Pages are A4 landscape.
"""

from __future__ import annotations

import io
import re
import textwrap

import matplotlib.image as mpimg
import numpy as np
from matplotlib.backends.backend_pdf import PdfPages

from jaxquad.report import figures as F
from jaxquad.report.content import Figure, Report, Table, Text

PAGE = (11.69, 8.27)
MARGIN = 0.05
TEXT_FONT = 8.5
TABLE_FONT = 8
LINES_PER_PAGE = 50
LINE_H = 0.0175  # figure fraction per table text line
CHARS_PER_LINE = 140  # of TABLE_FONT text across the usable width


def _page(title: str = "", kicker: str = ""):
    """A blank A4 landscape page with an optional title (and the section it belongs to above it)."""
    fig = F.new_figure(PAGE[1], PAGE[0])
    fig.set_layout_engine(None)
    if kicker:
        fig.text(MARGIN, 1 - MARGIN + 0.025, kicker, fontsize=8.5, color="#555555", va="top")
    if title:
        fig.text(
            MARGIN, 1 - MARGIN, "\n".join(textwrap.wrap(title, 110)), fontsize=13, weight="bold", va="top"
        )
    return fig


def _plain(s: str) -> str:
    return re.sub(r"\*\*([^*]+)\*\*", r"\1", s.replace("`", ""))


def _text_pages(pdf, title: str, lines: list[str], *, mono: bool = False, kicker: str = "") -> None:
    family = "monospace" if mono else "sans-serif"
    for start in range(0, max(len(lines), 1), LINES_PER_PAGE):
        fig = _page(title if start == 0 else f"{title} (continued)", kicker)
        chunk = lines[start : start + LINES_PER_PAGE]
        fig.text(
            MARGIN,
            1 - MARGIN - 0.05,
            "\n".join(chunk),
            fontsize=TEXT_FONT,
            family=family,
            va="top",
            linespacing=1.3,
        )
        pdf.savefig(fig)


def _wrap_lines(text: str, width: int) -> list[str]:
    out = []
    for para in text.split("\n"):
        out.extend(textwrap.wrap(para, width) or [""])
    return out


def _table_pages(pdf, title: str, headers, rows, note: str = "", kicker: str = "", intro: str = "") -> None:
    lengths = np.array([[len(str(c)) for c in r] for r in rows] or [[0] * len(headers)], float)
    longest_word = np.array([max(len(w) for w in str(h).split() or [""]) for h in headers], float)
    want = np.clip(np.maximum(np.percentile(lengths, 90, axis=0), longest_word + 1), 6, 70)
    frac = want / want.sum()
    widths = np.maximum((frac * CHARS_PER_LINE).astype(int), 6)

    def wrap(row):
        cells = ["\n".join(textwrap.wrap(str(c), int(w)) or [""]) for c, w in zip(row, widths, strict=True)]
        return cells, max(c.count("\n") + 1 for c in cells)

    head, head_lines = wrap(headers)
    wrapped = [wrap(r) for r in rows]
    intro_lines = _wrap_lines(intro, 160) if intro else []
    box_h = 1 - 2 * MARGIN - 0.16 - 0.022 * len(intro_lines)  # below the title and intro, above the note
    budget = box_h / LINE_H - (head_lines + 0.6)
    pages, cur, used = [], [], 0.0
    for cells, n in wrapped:
        if cur and used + n + 0.6 > budget:
            pages.append(cur)
            cur, used = [], 0.0
        cur.append((cells, n))
        used += n + 0.6
    pages.append(cur)
    for i, page in enumerate(pages):
        fig = _page(title if i == 0 else f"{title} (continued)", kicker)
        if intro_lines and i == 0:
            fig.text(MARGIN, 1 - MARGIN - 0.05, "\n".join(intro_lines), fontsize=9, va="top")
        ax = fig.add_axes((MARGIN, MARGIN + 0.06, 1 - 2 * MARGIN, box_h))
        ax.axis("off")
        if page:
            table = ax.table(
                cellText=[c for c, _ in page],
                colLabels=head,
                colWidths=list(frac),
                loc="upper left",
                cellLoc="left",
                colLoc="left",
            )
            table.auto_set_font_size(False)
            table.set_fontsize(TABLE_FONT)
            for (r, _), cell in table.get_celld().items():
                n = head_lines if r == 0 else page[r - 1][1]
                cell.set_height((n + 0.6) * LINE_H / box_h)
                cell.set_edgecolor("#d8d8d8")
                if r == 0:
                    cell.set_facecolor("#f4f6f8")
                    cell.set_text_props(weight="bold")
        if note and i == len(pages) - 1:
            fig.text(
                MARGIN, MARGIN, "\n".join(_wrap_lines(note, 170)), fontsize=7, color="#555555", va="bottom"
            )
        pdf.savefig(fig)


def _figure_page(pdf, b: Figure, kicker: str = "") -> None:
    page = _page(b.title, kicker)
    buf = io.BytesIO()
    with F.style():
        b.fig.savefig(buf, format="png", dpi=200)
    buf.seek(0)
    img = mpimg.imread(buf, format="png")
    h, w = img.shape[:2]
    box_w, box_h = 1 - 2 * MARGIN, 1 - 2 * MARGIN - 0.16
    page_aspect = PAGE[1] / PAGE[0]
    # Fit the image (aspect h/w) into the box, in figure fractions.
    fw = min(box_w, box_h / (h / w) * page_aspect)
    fh = fw * (h / w) / page_aspect
    ax = page.add_axes(((1 - fw) / 2, MARGIN + 0.08 + (box_h - fh), fw, fh))
    ax.imshow(img, interpolation="antialiased")
    ax.axis("off")
    page.text(
        MARGIN, MARGIN, "\n".join(_wrap_lines(b.caption, 150)), fontsize=8, color="#555555", va="bottom"
    )
    pdf.savefig(page)


def write_pdf(report: Report, path) -> None:
    """Write the PDF to ``path`` (the caller makes it atomic)."""
    with PdfPages(path, metadata={"Title": report.title, "Creator": "jaxquad"}) as pdf:
        fig = _page()
        fig.text(MARGIN, 1 - MARGIN, report.title, fontsize=18, weight="bold", va="top")
        y = 1 - MARGIN - 0.06
        if report.subtitle:
            fig.text(
                MARGIN,
                y,
                "\n".join(_wrap_lines(report.subtitle, 120)),
                fontsize=11,
                color="#555555",
                va="top",
            )
            y -= 0.06
        fig.text(MARGIN, y - 0.02, "Provenance", fontsize=13, weight="bold", va="top")
        lines = []
        for k, v in report.provenance:
            wrapped = _wrap_lines(v, 115) or [""]
            lines.append(f"{k:<22}{wrapped[0]}")
            lines.extend(" " * 22 + w for w in wrapped[1:])
        fig.text(
            MARGIN, y - 0.07, "\n".join(lines), fontsize=8.5, family="monospace", va="top", linespacing=1.35
        )
        fig.text(
            MARGIN,
            MARGIN,
            "Contents: "
            + "; ".join(s.title for s in report.sections)
            + "; Appendix: interpretation defaults",
            fontsize=8,
            color="#555555",
            wrap=True,
        )
        pdf.savefig(fig)

        for s in report.sections:
            intro = ""
            for b in s.blocks:
                if isinstance(b, Text) and not b.mono:
                    intro = b.text
                elif isinstance(b, Table):
                    _table_pages(pdf, b.title, b.headers, b.rows, b.note, kicker=s.title, intro=intro)
                    intro = ""
                elif isinstance(b, Figure):
                    _figure_page(pdf, b, kicker=s.title)
                elif isinstance(b, Text):
                    lines = [w for line in b.text.splitlines() for w in (textwrap.wrap(line, 130) or [""])]
                    _text_pages(pdf, s.title, lines, mono=True)
            if intro:
                _text_pages(pdf, s.title, _wrap_lines(intro, 150))

        title = "Appendix: interpretation defaults in force"
        pending: list[str] = []
        heading = title
        for blk in report.appendix:
            if blk[0] == "h":
                if pending:
                    _text_pages(pdf, heading, pending)
                    pending = []
                heading = f"Appendix: {_plain(blk[2])}" if blk[1] > 1 else title
            elif blk[0] == "p":
                pending.extend([*_wrap_lines(_plain(blk[1]), 160), ""])
            else:
                if pending:
                    _text_pages(pdf, heading, pending)
                    pending = []
                _table_pages(
                    pdf, heading, [_plain(h) for h in blk[1]], [[_plain(c) for c in r] for r in blk[2]]
                )
        if pending:
            _text_pages(pdf, heading, pending)
