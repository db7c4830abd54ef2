"""Run folders that verify themselves: chunks copied, truncated, deleted or unrecorded are recomputed
on resume (and said so) and named by the report; a corrupt manifest or results file is a clear error;
one row per (controller, sample); the lock; every session recorded. Each resumed folder is compared
with an uninterrupted run, numeric columns exactly equal."""

import hashlib
import json
import shutil

import filelock
import pandas as pd
import pytest
from test_sweep import write_study
from typer.testing import CliRunner

from jaxquad import RunFolderError, load_run
from jaxquad.cli import app
from jaxquad.sweep import RunFolderWarning, resume_sweep, run_sweep
from jaxquad.sweep.storage import SEAL, check_rows, manifest_bytes

# One worker runs this module, so its module fixture is built once.
pytestmark = [pytest.mark.quick, pytest.mark.xdist_group("storage")]

runner = CliRunner()
KW = {"chunk_size": 16, "controllers": ["pid"], "devices": 1, "progress": False}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A 48-sample PID sweep in 3 chunks, run once, uninterrupted; tests work on copies of it."""
    root = tmp_path_factory.mktemp("storage")
    path = write_study(root, samples=48)
    full = run_sweep(path, out=root / "full", **KW).results
    return path, root / "full", full


def copy(reference, tmp_path):
    path, full, df = reference
    out = tmp_path / "run"
    shutil.copytree(full, out)
    return path, out, df


def chunk(out, i):
    return out / "chunks" / f"pid-{i:06d}.parquet"


def write_manifest(out, manifest):
    """Write a manifest as the sweep writes one (sealed): a state the sweep itself can leave."""
    (out / "manifest.json").write_bytes(manifest_bytes(manifest))


def assert_same(resumed, df):
    pd.testing.assert_frame_equal(resumed, df, check_exact=True)


def resumed_with_warning(out, match):
    with pytest.warns(RunFolderWarning, match=match):
        return resume_sweep(out, devices=1, progress=False).results


def test_a_chunk_copied_over_another_is_recomputed(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    shutil.copy(chunk(out, 0), chunk(out, 1))
    with pytest.raises(RunFolderError, match="pid-000001"):  # the report refuses it, naming it
        load_run(out)
    assert_same(resumed_with_warning(out, "pid-000001.*do not match the recorded sha256"), df)
    load_run(out)  # and after the resume the folder verifies again


def test_a_truncated_chunk_is_recomputed(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    data = chunk(out, 2).read_bytes()
    chunk(out, 2).write_bytes(data[: len(data) // 2])
    (out / "results.parquet").unlink()
    assert_same(resumed_with_warning(out, "pid-000002"), df)
    assert_same(pd.read_parquet(out / "results.parquet"), df)


def test_a_deleted_chunk_is_recomputed_quietly(reference, tmp_path, recwarn):
    path, out, df = copy(reference, tmp_path)
    chunk(out, 1).unlink()
    assert_same(resume_sweep(out, devices=1, progress=False).results, df)
    assert not [w for w in recwarn if issubclass(w.category, RunFolderWarning)]  # missing is no surprise


def test_a_chunk_without_record_is_checked_by_its_content(reference, tmp_path):
    # As after a kill between a chunk's file and its record: the content must be exactly its samples.
    path, out, df = copy(reference, tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("pid-000000", "pid-000001"):
        del manifest["chunks"][key]
    write_manifest(out, manifest)
    shutil.copy(chunk(out, 2), chunk(out, 1))  # unrecorded and misplaced: samples 32..47 at 16..31
    before = chunk(out, 0).stat().st_mtime_ns
    assert_same(resumed_with_warning(out, "pid-000001.*does not hold exactly samples 16..31"), df)
    assert chunk(out, 0).stat().st_mtime_ns == before  # right content: kept
    assert set(json.loads((out / "manifest.json").read_text())["chunks"]) == {
        f"pid-{i:06d}" for i in range(3)
    }


def test_corrupt_manifest_or_results_are_clear_errors(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    text = (out / "results.parquet").read_bytes()
    (out / "results.parquet").write_bytes(text[:100])
    res = runner.invoke(app, ["report", str(out)])
    assert res.exit_code == 2 and "Error: DIR: results.parquet" in res.output and "resume" in res.output
    assert_same(resume_sweep(out, devices=1, progress=False).results, df)  # rebuilt from the chunks
    manifest = out / "manifest.json"
    manifest.write_text(manifest.read_text()[:200])
    for args in (["report", str(out)], ["resume", str(out), "--no-progress", "--no-report"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "manifest" in res.output and "corrupt" in res.output, res.output
        assert res.output.startswith("Error: DIR: ") and "Traceback" not in res.output
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--resume", "--no-progress"])
    assert res.exit_code == 2 and "corrupt" in res.output


def test_resume_needs_no_option_and_records_every_session(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    chunk(out, 1).unlink()
    (out / "results.parquet").unlink()
    res = runner.invoke(app, ["resume", str(out), "--no-progress", "--no-report", "--devices", "1"])
    assert res.exit_code == 0, res.output
    assert_same(pd.read_parquet(out / "results.parquet"), df)
    sessions = json.loads((out / "manifest.json").read_text())["sessions"]
    assert len(sessions) == 2
    for s in sessions:
        assert s["status"] == "complete" and s["devices"] == 1 and s["executor"] == "local"
        assert {"start", "end", "wall_s", "host", "pid", "device_kind", "versions"} <= set(s)
    # The sweep command with --resume takes the same settings from the folder; a conflicting one is refused.
    again = runner.invoke(
        app, ["sweep", str(path), "--out", str(out), "--resume", "--no-progress", "--no-report"]
    )
    assert again.exit_code == 0, again.output
    bad = runner.invoke(
        app, ["sweep", str(path), "--out", str(out), "--resume", "--lanes", "32", "--no-report"]
    )
    assert bad.exit_code == 2 and "--lanes: " in bad.output and "lanes (was 64, now 32)" in bad.output
    res = runner.invoke(app, ["resume", str(tmp_path / "nothing")])
    assert res.exit_code == 2 and "DIR: " in res.output and "does not exist" in res.output


def test_a_second_live_sweep_on_the_same_folder_is_refused(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    chunk(out, 1).unlink()
    held = filelock.FileLock(out / ".lock", timeout=0)  # what a running sweep holds
    held.acquire()
    try:
        with pytest.raises(RunFolderError, match="is in use by another sweep"):
            resume_sweep(out, devices=1, progress=False)
    finally:
        held.release()
    assert not chunk(out, 1).exists()  # nothing ran
    # The lock file left behind is no obstacle.
    assert_same(resume_sweep(out, devices=1, progress=False).results, df)


def test_the_merge_wants_exactly_one_row_per_controller_and_sample(reference):
    df = reference[2]
    check_rows(df, ["pid"], 48, where="x")
    doubled = pd.concat([df, df.iloc[[5]]])
    with pytest.raises(RunFolderError, match="1 duplicated .*pid/5"):
        check_rows(doubled, ["pid"], 48, where="x")
    with pytest.raises(RunFolderError, match="1 missing .*pid/7"):
        check_rows(df.drop(index=7), ["pid"], 48, where="x")
    with pytest.raises(RunFolderError, match="48 missing"):
        check_rows(df, ["pid", "mpc"], 48, where="x")


# The command line prints a run folder's warnings as lines: shown, not raised as the suite's filter would.
def test_the_cli_says_which_chunk_it_recomputes(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    shutil.copy(chunk(out, 2), chunk(out, 0))
    res = runner.invoke(app, ["resume", str(out), "--no-progress", "--no-report", "--devices", "1"])
    assert res.exit_code == 0, res.output
    assert "Warning: chunk pid-000000 of " in res.output and "recomputing it" in res.output
    assert_same(pd.read_parquet(out / "results.parquet"), df)


def test_a_folder_from_before_the_records_resumes_and_reports(reference, tmp_path):
    # As jaxquad wrote run folders before the chunk records: no chunks, outputs, options or study_name,
    # sessions without their executor, settings_info, and a results file to rebuild.
    path, out, df = copy(reference, tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    for k in ("chunks", "outputs", "options", "study_name", "inputs", "code", SEAL):
        manifest.pop(k)
    manifest["settings"].pop("lanes")
    manifest["sessions"] = [
        {"start": s["start"], "end": s["end"], "wall_s": s["wall_s"]} for s in manifest["sessions"]
    ]
    manifest["settings_info"] = {"devices": 1, "device_kind": "cpu", "study_name": "tiny"}
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "chunks.jsonl").unlink()
    (out / "results.parquet").unlink()
    before = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()}
    assert_same(resume_sweep(out, devices=1, progress=False).results, df)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").iterdir()} == before  # checked, kept
    assert set(json.loads((out / "manifest.json").read_text())["chunks"]) == {
        f"pid-{i:06d}" for i in range(3)
    }
    load_run(out)


def test_a_start_that_fails_leaves_no_half_made_folder(reference, tmp_path, monkeypatch):
    path = reference[0]
    out = tmp_path / "new"

    def fail(*args, **kwargs):
        raise KeyboardInterrupt  # as if Ctrl-C came while the folder was being set up

    monkeypatch.setattr("jaxquad.sweep.storage.RunDir._write_manifest", fail)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(path, out=out, **KW)
    assert not out.exists()
    monkeypatch.undo()
    run_sweep(path, out=out, samples=16, **KW)  # and the folder can be used


def test_a_resume_with_other_versions_says_so(reference, tmp_path):
    path, out, df = copy(reference, tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["versions"]["jax"] = "0.0.1"
    write_manifest(out, manifest)
    assert_same(resumed_with_warning(out, "started with other versions .jax 0.0.1 then"), df)


def test_the_report_reads_a_study_file_with_a_byte_order_mark(reference, tmp_path):
    from jaxquad.report.content import collect

    path, out, df = copy(reference, tmp_path)
    (out / "study.toml").write_bytes(b"\xef\xbb\xbf" + (out / "study.toml").read_bytes())
    # As a sweep started from that file records it.
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["inputs"]["study.toml"]["sha256"] = hashlib.sha256((out / "study.toml").read_bytes()).hexdigest()
    write_manifest(out, manifest)
    report = collect(out)
    assert dict(report.provenance)["uncertain parameters"] == "inertia_x, inertia_z, noise_angle_std, x0_roll"
    assert "note" not in dict(report.provenance)
