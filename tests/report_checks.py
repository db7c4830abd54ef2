"""Checks of a report's PDF against its HTML, shared by tests/test_report.py (a tiny study's report)
and tests/test_docs_site.py (the README main job's paper-inertia report)."""

from __future__ import annotations

import re
from pathlib import Path


def _pdf_runs(reader):
    """(text, fill colour) of every text run the PDF draws, in order: pypdf calls the operator visitor
    before the text visitor, so the last ``rg`` seen is the colour a run is drawn in."""
    runs, colour = [], [None]

    def operand(op, args, cm, tm):
        if op == b"rg":
            colour[0] = tuple(round(float(a), 3) for a in args)

    def text(t, cm, tm, font, size):
        if t.strip():
            runs.append((t, colour[0]))

    for page in reader.pages:
        page.extract_text(visitor_operand_before=operand, visitor_text=text)
    return runs


def _words(text: str) -> set[str]:
    """Words, split at white space and at brackets and punctuation around them (which pypdf may or may
    not set apart from an inline element); a hyphen or slash stays part of its word."""
    return set(re.findall(r"[^\s()\[\];,:\"']+", text))


def check_pdf_is_the_html(out: Path) -> None:
    """report.pdf of the run folder ``out`` is its report.html through WeasyPrint: every section title
    of the HTML in its text, the title page holding the verdicts, a page at least per section,
    numbered pages, no word of the HTML broken across lines, and verdicts in their colours."""
    import html as html_mod

    import pypdf

    from jaxquad.report.content import collect
    from jaxquad.report.document import Table

    html = (out / "report.html").read_text()
    reader = pypdf.PdfReader(out / "report.pdf")
    pages = [p.extract_text() for p in reader.pages]
    text = "\n".join(pages)

    def heads(tag):
        return [
            html_mod.unescape(re.sub(r"<[^>]+>", "", t)) for t in re.findall(rf"<{tag}>(.*?)</{tag}>", html)
        ]

    titles = heads("h2")
    assert len(titles) >= 10 and "Results at a glance" in titles[0] and titles[-1] == "Provenance"
    # The title page: the report's title and the first section, with the verdicts when there are claims.
    assert html_mod.unescape(re.search(r"<h1>(.*?)</h1>", html).group(1)) in pages[0]
    assert "Results at a glance" in pages[0]
    if "The paper&#39;s claims: verdicts" in html:
        assert "The paper's claims: verdicts" in pages[0]
    for t in titles + heads("h3"):
        assert " ".join(t.split()) in " ".join(text.split()), t
    # Each section starts a page: the page a title is on grows with the section.
    first = [next(i for i, p in enumerate(pages) if t.split(":")[0] in p) for t in titles]
    assert first == sorted(first) and len(set(first)) == len(titles)
    assert all(f"page {i + 1} of {len(pages)}" in p for i, p in enumerate(pages))
    # Every word the PDF shows is a word of the page (or of its page footers): a word broken across
    # two lines would leave two fragments that are not. Prose may break after a hyphen, as print does.
    body = re.sub(r"<(style|script)[^>]*>.*?</\1>", " ", html, flags=re.S)
    inline_joined = re.sub(r"</?(code|strong|span)\b[^>]*>", "", body)
    allowed = _words(html_mod.unescape(re.sub(r"<[^>]+>", " ", inline_joined)))
    allowed |= _words(f"page of {len(pages)} " + " ".join(map(str, range(len(pages) + 1))))
    lines = text.splitlines()
    at_hyphen = {
        w
        for a, b in zip(lines, lines[1:], strict=False)
        if a.split() and b.split() and a.split()[-1].endswith("-")
        for w in _words(f"{a.split()[-1]} {b.split()[0]}")
        if _words(a.split()[-1] + b.split()[0]) <= allowed
    }
    broken = sorted(_words(text) - allowed - at_hyphen)
    assert broken == [], broken[:20]
    # And the table cells' words in particular (the claims' reasons and the CIs wrap the most).
    cells = {w for s in collect(out).sections for b in s.blocks if isinstance(b, Table)
             for row in b.rows for c in row for w in _words(str(c))}  # fmt: skip
    assert cells - _words(text) == set()
    # Verdicts drawn in their colours (html.py's .v-* rules).
    colour = {
        "not reproduced": (0.698, 0.235, 0.0),
        "partly reproduced": (0.604, 0.357, 0.0),
        "reproduced": (0.0, 0.42, 0.31),
    }
    drawn = {(t.strip(), c) for t, c in _pdf_runs(reader) if t.strip() in colour}
    assert all(c == colour[t] for t, c in drawn), drawn
    assert bool(drawn) == ('class="verdict' in html)  # every report with verdicts draws them
