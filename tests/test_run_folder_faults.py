"""Run folders that never lie: an output path that would land on other files, a study file, manifest,
journal or chunk changed in a finished or interrupted run folder, a second sweep, a dead session, a
changed user controller. Each change is refused (exit 2, naming the file) or recomputed (a warning
naming the chunk), by resume and report alike, and nothing else is overwritten or mixed."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import filelock
import pandas as pd
import pytest
from test_sweep import write_study
from test_user import write as write_user_study
from typer.testing import CliRunner

from jaxquad import RunFolderError, load_run
from jaxquad.cli import app
from jaxquad.study import StudyError
from jaxquad.sweep import RunFolderWarning, resume_sweep, run_sweep
from jaxquad.sweep.storage import SEAL, manifest_bytes, read_manifest

# One worker runs this module, so its module fixture is built once.
pytestmark = [pytest.mark.quick, pytest.mark.xdist_group("run-folder-faults")]

runner = CliRunner()
KW = {"chunk_size": 16, "controllers": ["pid"], "devices": 1, "progress": False}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A 32-sample PID sweep in 2 chunks, and the same with another seed; tests work on copies."""
    root = tmp_path_factory.mktemp("faults")
    path = write_study(root, samples=32)
    full = run_sweep(path, out=root / "full", **KW).results
    other = run_sweep(path, out=root / "seed12", seed=12, **KW).results
    return path, root, full, other


def copy(reference, tmp_path, name="full"):
    out = tmp_path / "run"
    shutil.copytree(reference[1] / name, out)
    return out


def manifest_of(out):
    return json.loads((out / "manifest.json").read_text())


def files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def assert_same(resumed, df):
    pd.testing.assert_frame_equal(resumed, df, check_exact=True)


def sweep_cli(*args):
    return runner.invoke(app, ["sweep", *map(str, args), "--no-progress", "--no-report", "--devices", "1"])


# -- where the results go -------------------------------------------------------------------------


def test_an_out_path_ending_in_dotdot_overwrites_nothing(reference, tmp_path, monkeypatch):
    here = tmp_path / "work"
    here.mkdir()
    (here / "notes.txt").write_text("mine")
    (here / "summary.csv").write_text("my,table\n")
    (here / "study.toml").write_text("# not a jaxquad study\n")
    before = files(here)
    monkeypatch.chdir(here)
    res = sweep_cli(reference[0], "--samples", "16", "--out", "nothere/..", "--controllers", "pid")
    assert res.exit_code == 2, res.output
    assert "--out" in res.output and "exists and is not a jaxquad run folder" in res.output
    assert files(here) == before and not (here / "nothere").exists()


@pytest.mark.parametrize("name", ["..", ".", "a\x00b", "x" * 300])
def test_a_study_name_must_be_one_plain_folder_name(reference, tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    text = reference[0].read_text().replace('name = "tiny"', f"name = {json.dumps(name)}")
    (tmp_path / "s.toml").write_text(text)
    (tmp_path / "notes.txt").write_text("mine")
    res = sweep_cli(tmp_path / "s.toml", "--samples", "16", "--controllers", "pid")
    assert res.exit_code == 2, res.output
    assert "name: must be a folder name" in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "s.toml"]


# -- the study file and the manifest ---------------------------------------------------------------


def test_the_report_refuses_an_edited_study_file(reference, tmp_path):
    out = copy(reference, tmp_path)
    study = out / "study.toml"
    study.write_text(study.read_text().replace("high = 1.1", "high = 1.3", 1))
    with pytest.raises(
        RunFolderError, match="study.toml in .* is not the study file this sweep started with"
    ):
        load_run(out)
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 2 and "study.toml" in res.output, res.output
    assert not (out / "report.html").exists()
    # resume refuses it as well, even an edit that changes no value (a comment)
    study.write_text(reference[0].read_text() + "# a comment\n")
    with pytest.raises(RunFolderError, match="study.toml in .* is not the study file"):
        resume_sweep(out, devices=1, progress=False)


def test_a_folder_without_the_study_record_is_checked_by_the_study_hash(reference, tmp_path):
    # As a folder from before the study file's record and the seal: the study's hash catches the edit.
    out = copy(reference, tmp_path)
    manifest = manifest_of(out)
    for key in ("inputs", SEAL):
        del manifest[key]
    (out / "manifest.json").write_text(json.dumps(manifest))
    load_run(out)  # as it is, it verifies
    study = out / "study.toml"
    study.write_text(study.read_text().replace("high = 1.1", "high = 1.3", 1))
    with pytest.raises(RunFolderError, match="not the study this sweep ran"):
        load_run(out)


def test_an_edited_manifest_is_refused_by_resume_and_report(reference, tmp_path):
    # The seed and the study hash changed to match each other: the seal does not.
    out = copy(reference, tmp_path)
    manifest = manifest_of(out)
    other = manifest_of(reference[1] / "seed12")["settings"]
    manifest["settings"].update(seed=12, study_sha256=other["study_sha256"])
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    before = files(out)
    # The seal dropped as well: a manifest with the study file's record is no folder from before seals.
    del manifest[SEAL]
    (tmp_path / "unsealed").mkdir()
    (tmp_path / "unsealed" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(RunFolderError, match="was changed after the sweep wrote it"):
        read_manifest(tmp_path / "unsealed")
    for args in (["report", str(out)], ["resume", str(out), "--no-progress", "--no-report"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "manifest.json" in res.output and "was changed" in res.output, (
            res.output
        )
    assert files(out) == before


def test_chunks_of_another_seed_are_recomputed_whatever_their_records_say(reference, tmp_path):
    # Every record made to agree (the seed and the study hash, the seal: as if rewritten consistently),
    # the results and chunk 0 from seed 12, chunk 1 from seed 11: the chunks' content is checked.
    _, root, full, other = reference
    out = copy(reference, tmp_path)
    manifest = manifest_of(root / "seed12")
    manifest["chunks"]["pid-000001"] = manifest_of(out)["chunks"]["pid-000001"]
    shutil.copy(root / "seed12" / "chunks" / "pid-000000.parquet", out / "chunks")
    shutil.copy(root / "seed12" / "results.parquet", out / "results.parquet")
    (out / "manifest.json").write_bytes(manifest_bytes(manifest))
    with pytest.warns(RunFolderWarning, match="chunk pid-000001 .* not this run's design"):
        resumed = resume_sweep(out, devices=1, progress=False).results
    pd.testing.assert_frame_equal(resumed, other, check_exact=True)  # all of it seed 12's


def test_the_report_checks_the_results_design_against_the_study(reference, tmp_path):
    # A folder without a seal whose seed and hash were edited to match: the results' parameter values
    # are not what that seed draws.
    _, root, _, other = reference
    out = copy(reference, tmp_path)
    manifest = manifest_of(out)
    for key in ("inputs", SEAL):  # as a folder from before these records
        del manifest[key]
    manifest["settings"].update(
        seed=12, study_sha256=manifest_of(root / "seed12")["settings"]["study_sha256"]
    )
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(
        RunFolderError, match="do not hold the inertia_x values that its study and settings draw"
    ):
        load_run(out)
    # resume recomputes every chunk (none is seed 12's), saying so, and then the folder reports
    with pytest.warns(RunFolderWarning, match="not this run's design"):
        resumed = resume_sweep(out, devices=1, progress=False).results
    pd.testing.assert_frame_equal(resumed, other, check_exact=True)
    load_run(out)


def test_an_edited_journal_is_named(reference, tmp_path):
    out = copy(reference, tmp_path)
    rec = manifest_of(out)["chunks"]["pid-000000"]
    (out / "chunks.jsonl").write_text(json.dumps({**rec, "sha256": "0" * 64}) + "\n")
    with pytest.raises(
        RunFolderError, match="line 1 of .*chunks.jsonl.* is not a record of this finished sweep"
    ):
        load_run(out)
    (out / "chunks.jsonl").write_text("not json\n")
    with pytest.raises(RunFolderError, match="chunks.jsonl"):
        load_run(out)
    with pytest.warns(RunFolderWarning, match="line 1 of .*chunks.jsonl.* is not a chunk record"):
        resumed = resume_sweep(out, devices=1, progress=False).results
    pd.testing.assert_frame_equal(resumed, reference[2], check_exact=True)
    load_run(out)


# -- sessions ------------------------------------------------------------------------------------


def test_a_second_sweep_names_the_one_that_holds_the_folder(reference, tmp_path):
    # As the first of two sweeps started together has it: its folder made and locked, no manifest yet.
    out = tmp_path / "run"
    (out / "chunks").mkdir(parents=True)
    with filelock.FileLock(out / ".lock", timeout=0):
        res = sweep_cli(reference[0], "--out", out, "--controllers", "pid")
        assert res.exit_code == 2 and "is in use by another sweep" in res.output, res.output
        assert "not a jaxquad run folder" not in res.output
    assert sorted(p.name for p in out.iterdir()) == [".lock", "chunks"]


def test_a_killed_session_is_marked_interrupted_on_resume(reference, tmp_path):
    # kill -9 leaves the session's status "running" (nothing ran to end it).
    out = copy(reference, tmp_path)
    manifest = manifest_of(out)
    manifest["status"] = "running"
    manifest["sessions"][-1].update(status="running", end=None)
    (out / "manifest.json").write_bytes(manifest_bytes(manifest))
    (out / "chunks" / "pid-000001.parquet").unlink()
    pd.testing.assert_frame_equal(
        resume_sweep(out, devices=1, progress=False).results, reference[2], check_exact=True
    )
    assert [s["status"] for s in manifest_of(out)["sessions"]] == ["interrupted", "complete"]


@pytest.mark.slow
def test_sigterm_stops_a_sweep_as_ctrl_c_does(reference, tmp_path):
    # A batch scheduler's stop: the session ends, marked interrupted, and the folder resumes.
    path = write_study(tmp_path, samples=96)
    out = tmp_path / "run"
    args = ["sweep", path, "--out", out, "--chunk-size", "16", "--controllers", "do-afmpc", "--devices", "1"]
    cmd = [sys.executable, "-m", "jaxquad.cli", *map(str, args), "--no-progress", "--no-report"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / "chunks").glob("*.parquet")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert f"interrupted: finished chunks are kept; continue with jaxquad resume {out}" in err
    manifest = manifest_of(out)
    assert manifest["status"] == "interrupted" and manifest["sessions"][-1]["status"] == "interrupted"
    assert manifest["sessions"][-1]["end"] is not None


def test_resuming_with_another_study_says_so(reference, tmp_path):
    out = copy(reference, tmp_path)
    text = reference[0].read_text().replace("[controllers.pid]", "[controllers.p2]")
    (tmp_path / "other.toml").write_text(text)
    with pytest.raises(RunFolderError, match="was started by another study: its controllers") as e:
        run_sweep(tmp_path / "other.toml", out=out, resume=True, devices=1, progress=False)
    assert e.value.key == "out"
    res = runner.invoke(app, ["sweep", str(tmp_path / "other.toml"), "--out", str(out), "--resume"])
    assert res.exit_code == 2 and "--out" in res.output and "--controllers" not in res.output, res.output


def test_a_resume_after_a_user_controller_changed_names_its_file(tmp_path, monkeypatch):
    path = write_user_study(tmp_path)
    out = tmp_path / "run"

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt  # as Ctrl-C at the first chunk: a run folder, no chunk yet

    monkeypatch.setattr("jaxquad.sweep.engine._execute", interrupt)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, out=out, devices=1, progress=False)
    monkeypatch.undo()
    (tmp_path / "toy.py").write_text((tmp_path / "toy.py").read_text() + "\n# edited\n")
    with pytest.raises(RunFolderError) as e:
        resume_sweep(out, devices=1, progress=False)
    assert f"controllers.mine's source file {str(tmp_path / 'toy.py')!r} (toy:make)" in e.value.message


# -- the Python API ------------------------------------------------------------------------------


def test_run_sweep_reads_a_string_of_controllers_as_names(reference, tmp_path):
    df = run_sweep(reference[0], out=tmp_path / "a", **{**KW, "controllers": "pid"}).results
    assert set(df["controller"]) == {"pid"}
    with pytest.raises(StudyError, match="controllers: must be a list of names") as e:
        run_sweep(reference[0], out=tmp_path / "b", **{**KW, "controllers": 3})
    assert not (tmp_path / "b").exists() and e.value.key == "controllers"


def test_a_finished_folder_still_verifies_and_reports_as_before(reference, tmp_path):
    # The records added here leave an untouched folder as it was: it verifies and resumes to itself.
    out = copy(reference, tmp_path)
    load_run(out)
    manifest = manifest_of(out)
    expected = hashlib.sha256((out / "study.toml").read_bytes()).hexdigest()
    assert manifest["inputs"] == {"study.toml": {"sha256": expected}}
    pd.testing.assert_frame_equal(
        resume_sweep(out, devices=1, progress=False).results, reference[2], check_exact=True
    )
    assert os.path.getsize(out / "chunks.jsonl") == 0
    assert Path(out / "manifest.json").read_bytes() == manifest_bytes(manifest_of(out))


def test_run_sweep_returns_the_run_that_load_run_reads_back(reference, tmp_path):
    from jaxquad import Run

    run = run_sweep(reference[0], out=tmp_path / "r", save_traces=2, **KW)
    again = load_run(tmp_path / "r")
    assert isinstance(run, Run) and isinstance(again, Run) and again.path == run.path
    pd.testing.assert_frame_equal(again.results, run.results, check_exact=True)
    assert again.manifest == run.manifest and again.study == run.study and again.note == run.note == ""
    assert again.study.sampler.samples == 32 and again.controllers == ("pid",)
    pd.testing.assert_frame_equal(again.summary, run.summary)
    assert set(again.traces["sample"]) == set(run.traces["sample"]) and len(set(run.traces["sample"])) == 2
    assert again.readings is None and again.timing is None


def test_a_recorded_output_that_is_missing_is_named(reference, tmp_path):
    out = copy(reference, tmp_path)
    (out / "summary.csv").unlink()
    with pytest.raises(RunFolderError, match="summary.csv in .* is not the file the sweep wrote .missing"):
        load_run(out)
    assert_same(resume_sweep(out, devices=1, progress=False).results, reference[2])
    assert load_run(out).summary.equals(pd.read_csv(reference[1] / "full" / "summary.csv"))
