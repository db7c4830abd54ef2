"""What the report reads of a run folder beyond :class:`jaxquad.sweep.Run` (which
:func:`jaxquad.sweep.load_run` reads and verifies): the study file as written, for its ``[paper]``
table, and the searches kept in the folder (tuning, worst case), each None where there is none.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pandas as pd

from jaxquad.errors import StudyError
from jaxquad.study.paper import parse_paper
from jaxquad.study.parse import parse_study
from jaxquad.sweep.storage import PYTHON_OBJECT_STUDY, read_stored_study


def load_study_file(run_dir: Path, name: str, folder: Path | None = None):
    """(study text, study or None, paper or None, a note on what could not be read): the study file as
    written (not the run's overrides of samples, seed and controllers, so that its ``[paper]`` table
    reads as it was written); ``folder`` is where the study found its files and modules."""
    text = read_stored_study(run_dir)
    if text.startswith(PYTHON_OBJECT_STUDY):
        return text, None, None, "the study was given as a Python object; study.toml holds its validated form"
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        return text, None, None, f"study.toml is not valid TOML ({e})"
    paper_raw = data.pop("paper", {})
    try:
        study = parse_study(data, name=name, base=folder)
    except StudyError as e:
        return text, None, None, f"study.toml no longer validates ({e})"
    try:
        paper = parse_paper(paper_raw, controllers=study.controller_names, timing=study.timing.enabled)
    except StudyError as e:
        return text, study, None, f"the study's [paper] table was not read: {e}"
    return text, study, paper, ""


def read_search(run_dir: Path, folder: str) -> tuple[dict, pd.DataFrame] | None:
    """``summary.json`` and ``curve.csv`` of a search kept in the run folder (``folder``: ``tuning``
    for ``jaxquad tune``, ``worst-case`` for ``jaxquad worst-case``), or None where there is none."""
    path = run_dir / folder / "summary.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text()), pd.read_csv(run_dir / folder / "curve.csv")
