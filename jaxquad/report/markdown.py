"""The report's appendix (``paper-notes.md``, package data) as headings, paragraphs and pipe tables.

Just the Markdown that file uses: ``#`` headings, paragraphs, and GitHub pipe tables whose ``\\|``
is a literal pipe. The HTML lays the blocks out with the rest of the report, so the appendix needs no
Markdown library.
"""

from __future__ import annotations

import re


def parse_markdown(text: str) -> tuple:
    """The blocks of ``text``, in order: ``("h", level, text)`` for a heading, ``("p", text)`` for a
    paragraph (its lines joined), ``("table", headers, rows)`` for a pipe table (its separator row
    dropped)."""
    blocks, para, table = [], [], []

    def flush():
        if para:
            # Pipes are escaped in the notes' paragraphs too (|phi|), as GitHub needs them in tables.
            blocks.append(("p", " ".join(para).replace("\\|", "|")))
            para.clear()
        if table:
            cells = [
                [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", row.strip())[1:-1]]
                for row in table
            ]
            rows = [r for r in cells if not all(set(c) <= set("-: ") for c in r)]
            blocks.append(("table", tuple(rows[0]), tuple(tuple(r) for r in rows[1:])))
            table.clear()

    for line in text.splitlines():
        if line.startswith("#"):
            flush()
            level = len(line) - len(line.lstrip("#"))
            blocks.append(("h", level, line.lstrip("#").strip()))
        elif line.strip().startswith("|"):
            if para:
                flush()
            table.append(line)
        elif not line.strip():
            flush()
        else:
            if table:
                flush()
            para.append(line.strip())
    flush()
    return tuple(blocks)
