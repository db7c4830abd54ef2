"""What the report is of: the title page's provenance rows (the study, the settings, where and when
the chunks ran, the versions) and the study file itself."""

from __future__ import annotations

import math
import time
from pathlib import Path

from jaxquad.report.document import Section, Text
from jaxquad.study.plant import describe_scenario
from jaxquad.sweep.storage import LEGACY_SETTINGS


def _where(session: dict) -> str:
    """Where one session's chunks ran: local devices or a dask cluster (and its hardware)."""
    if session.get("executor") == "cluster" or "cluster" in session:
        # The fields are the session's own, or under "cluster" in a folder of the earlier format.
        c = session.get("cluster", session)
        return (
            f"dask cluster at {c.get('scheduler')}, {len(c.get('workers', []))} worker(s) at the start; "
            f"hardware: {'; '.join(c.get('hardware', [])) or 'not recorded'}"
        )
    devices, kind = session.get("devices"), session.get("device_kind")
    return f"{devices} local {kind} device(s)" + (f" on {session['host']}" if session.get("host") else "")


def _computed_on(manifest: dict) -> str:
    """Where the chunks ran, session by session, and the block width."""
    lanes = {**LEGACY_SETTINGS, **manifest.get("settings", {})}["lanes"]
    sessions = [s for s in manifest.get("sessions", []) if "executor" in s or "devices" in s]
    if not sessions:  # sessions that do not record where they ran: the settings_info does
        sessions = [manifest.get("settings_info", {})]
    places = list(dict.fromkeys(_where(s) for s in sessions))
    return f"{'; then '.join(places)}; blocks of {lanes} samples"


def provenance_rows(
    manifest: dict,
    run_dir: Path,
    study,
    name: str,
    controllers: list[str],
    params: list[str],
    notes,
    warnings=(),
) -> tuple[tuple[str, str], ...]:
    """The title page's (label, value) rows.

    Args:
        manifest: the run folder's verified manifest (:func:`jaxquad.sweep.load_run`).
        run_dir: the run folder.
        study: the study, or None where ``study.toml`` is not one any more.
        name: the study's name.
        controllers: the controllers reported on, in order.
        params: the study's uncertain parameters.
        notes: what could not be read or checked; each one that is not empty is a "note" row.
        warnings: what the results should be doubted for (:mod:`jaxquad.study.mismatch`), first.
    """
    settings = manifest.get("settings", {})
    sessions = manifest.get("sessions", [])
    versions = manifest.get("versions", {})
    machine = manifest.get("machine", {})
    prov = [
        ("study", name),
        ("description", study.description if study is not None else ""),
        ("run folder", str(run_dir.resolve())),
        ("status", str(manifest.get("status"))),
        ("samples", str(settings.get("samples"))),
        ("seed", str(settings.get("seed"))),
        ("sampler", study.sampler.method if study is not None else "-"),
        ("precision", str(settings.get("precision"))),
        ("plant", describe_scenario(study.scenario) if study is not None else "-"),
        ("controllers", ", ".join(controllers)),
        ("uncertain parameters", ", ".join(params) or "-"),
        ("chunk size", str(settings.get("chunk_size"))),
        ("computed on", _computed_on(manifest)),
        ("study sha256", str(settings.get("study_sha256"))),
        ("started", str(sessions[0]["start"]) if sessions else "-"),
        ("finished", str(sessions[-1]["end"]) if sessions else "-"),
        ("wall time", f"{manifest.get('wall_s', math.nan):.1f} s over {len(sessions)} session(s)"),
        ("machine", ", ".join(f"{k} {v}" for k, v in machine.items() if v not in ("", None))),
        ("versions", ", ".join(f"{k} {v}" for k, v in versions.items())),
        ("report written", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
    ]
    prov = [("warning", w) for w in warnings] + prov
    prov += [("note", note) for note in notes if note]
    return tuple(prov)


def study_file_section(text: str) -> Section:
    """The study file as the run folder keeps it (``study.toml``)."""
    return Section("study", "Study file", (Text(text, mono=True),))
