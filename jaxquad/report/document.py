"""The report as data: sections of tables, figures and text, and how its numbers are written.

A :class:`Report` says what a report holds, independent of its format: ``html`` and ``pdf`` only
lay it out, so both formats show the same content. The section builders
(:mod:`jaxquad.report.sections`) write every number with :func:`fmt`, :func:`fmt_ci`, :func:`pct`
and :func:`pct_ci`, so a value reads the same in every table.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Table:
    """A table of text cells; ``note`` is printed under it."""

    title: str
    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    note: str = ""
    #: Cells of prose (wider columns); else numbers, which wrap only between a value and its CI.
    wrap: bool = False


@dataclasses.dataclass(frozen=True)
class Figure:
    """A drawn figure as PNG bytes, written to ``figures/<name>.png`` and embedded in the HTML."""

    name: str  # file stem under figures/
    title: str
    caption: str
    png: bytes


@dataclasses.dataclass(frozen=True)
class Text:
    """A paragraph; ``mono``: preformatted (the study file)."""

    text: str
    mono: bool = False


@dataclasses.dataclass(frozen=True)
class Section:
    """One section of the report: its anchor ``id``, its title and its blocks (Table, Figure, Text)."""

    id: str
    title: str
    blocks: tuple = ()


@dataclasses.dataclass(frozen=True)
class Report:
    """A whole report: the title page's provenance rows, the sections in order, and the appendix."""

    title: str
    subtitle: str
    provenance: tuple[tuple[str, str], ...]
    sections: tuple[Section, ...]
    #: paper-notes.md as :func:`jaxquad.report.markdown.parse_markdown` returns it.
    appendix: tuple


def fmt(x, digits: int = 4) -> str:
    """A number in ``digits`` significant digits (scientific far from 1, an integer as it is); "-" for
    None or a non-finite value."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    x = float(x)
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f"{x:.{digits - 1}e}"
    return f"{x:.{digits}g}"


def fmt_ci(mean, lo, hi, digits: int = 4) -> str:
    """``mean [lo, hi]``, or the mean alone where the interval is not finite."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return fmt(mean, digits)
    return f"{fmt(mean, digits)} [{fmt(lo, digits)}, {fmt(hi, digits)}]"


def pct(x) -> str:
    """A fraction as a signed percentage (``+12.3%``); "-" where it is not finite."""
    return "-" if not math.isfinite(x) else f"{100 * x:+.1f}%"


def pct_ci(x, lo, hi) -> str:
    """``pct [lo, hi]``, or the percentage alone where the interval is not finite."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return pct(x)
    return f"{pct(x)} [{pct(lo)}, {pct(hi)}]"
