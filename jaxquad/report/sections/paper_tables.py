"""The section that sets the paper's printed tables (the study's ``[paper]`` tables) beside this
run's means."""

from __future__ import annotations

from jaxquad.analysis import claims as claims_mod
from jaxquad.report import figures as F
from jaxquad.report.document import Section, Table, Text, fmt, fmt_ci


def paper_section(paper, res, timing, source: str) -> Section | None:
    """Each of the paper's tables with our mean [95% CI] beside every printed value (``timing``:
    ``timing.csv`` or None; ``source``: the paper's name); None without tables or a note."""
    if paper is None or not (paper.tables or paper.note):
        return None
    blocks = []
    if paper.note:
        blocks.append(Text(paper.note))
    for t in paper.tables:
        df = claims_mod.paper_beside_ours(t, res, timing).set_index(["controller", "metric"])
        headers = ["controller"]
        for col, unit in zip(t.columns, t.units, strict=True):
            ours_unit = claims_mod.conversion(col, unit)[1]
            headers += [f"{F.display(col)[0]}: paper [{unit}]", f"ours [{ours_unit}]"]
        rows = []
        for controller, _ in t.rows:
            cells = [controller]
            for col in t.columns:
                r = df.loc[(controller, col)]
                cells += [fmt(r["paper"]), fmt_ci(r["ours_mean"], r["ours_ci_low"], r["ours_ci_high"])]
            rows.append(tuple(cells))
        blocks.append(
            Table(
                t.title,
                tuple(headers),
                tuple(rows),
                note=(t.note + " " if t.note else "")
                + "Paper: as printed. Ours: mean [95% CI] in the paper's printed unit where a conversion "
                "exists "
                "(rad to deg, us to ms); '-' where no sample has a valid value (e.g. no run settled).",
            )
        )
    return Section("paper", f"The paper's figures beside ours ({source})", tuple(blocks))
