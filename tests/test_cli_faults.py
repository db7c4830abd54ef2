"""Faults a careless or hostile user meets: each is one `Error:` line with an exit code, never a
traceback, and leaves nothing half-written. Full disks, unwritable folders and Ctrl-C are simulated
in-process (the tests run as root, which no chmod stops); files the OS itself refuses (a name too
long, a fifo, /dev/null) are real."""

import errno
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_sweep import write_study
from typer.testing import CliRunner

import jaxquad.cli
from jaxquad.cli import app
from jaxquad.study import StudyError, parse_study

pytestmark = [pytest.mark.quick, pytest.mark.xdist_group("cli-faults")]

runner = CliRunner()
PID = ["--controllers", "pid", "--devices", "1", "--no-progress", "--no-report"]


def flat(text: str) -> str:
    """Output without typer's box and line breaks."""
    return " ".join(text.replace("│", " ").split())


def assert_error(res, code: int, *needles: str) -> str:
    text = flat(res.output)
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output and text.startswith("Error: "), res.output
    for n in needles:
        assert n in text, (n, text)
    return text


def tmp_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


# -- the command line's own habits ----------------------------------------------------------------


@pytest.mark.parametrize("args", [["--help"], ["-h"], ["sweep", "--help"], ["sweep", "-h"], ["--version"]])
def test_help_and_version_import_no_numerical_library(args):
    code = textwrap.dedent(f"""
        import sys
        sys.argv = ["jaxquad", *{args!r}]
        from jaxquad.cli import main
        try:
            main()
        except SystemExit as e:
            assert not e.code, e.code
        heavy = [m for m in ("jax", "scipy", "pandas", "matplotlib") if m in sys.modules]
        print("heavy:", heavy)
        """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.splitlines()[-1] == "heavy: []", res.stdout
    assert ("Usage:" in res.stdout) != (args == ["--version"])


def test_h_is_help_for_every_command():
    for args in (["-h"], ["sweep", "-h"], ["report", "-h"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 0 and "Usage:" in res.output and "--help" in res.output, res.output


def test_the_choices_the_cli_offers_are_the_registry_s():
    from jaxquad.choices import CONTROLLER_NAMES
    from jaxquad.controllers import REGISTRY

    assert tuple(REGISTRY) == CONTROLLER_NAMES


def test_the_last_plain_progress_line_is_printed_once(capsys):
    from jaxquad.sweep import progress

    with progress.ProgressBar(True, label="job", unit="samples", total=4, terminal=False) as bar:
        bar.advance(4)
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("job: ")]
    assert len(lines) == 1 and lines[0].startswith("job: 4/4 samples (100%)"), lines


# -- study files ------------------------------------------------------------------------------------


def test_a_study_that_is_not_a_regular_file(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    for path, kind in ((fifo, "a named pipe"), (Path("/dev/null"), "a character device")):
        res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "r"), *PID])
        assert_error(res, 2, f"STUDY: '{path}' is not a regular file ({kind})")
    assert not (tmp_path / "r").exists()


def test_a_study_nested_too_deeply_for_the_parser(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000)
    res = runner.invoke(app, ["sweep", str(deep), "--out", str(tmp_path / "r"), *PID])
    assert_error(res, 2, "STUDY: not valid TOML for a study: arrays or tables nested too deeply")
    assert len(res.output.splitlines()) <= 3


def test_a_nul_in_the_study_name(tmp_path):
    study = tmp_path / "nul.toml"
    study.write_text(write_study(tmp_path).read_text().replace('name = "tiny"', 'name = "ti\\u0000ny"'))
    res = runner.invoke(app, ["sweep", str(study), "--out", str(tmp_path / "r"), *PID])
    assert_error(res, 2, "name: must be a folder name", "'ti\\x00ny'")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("scenario", "needle"),
    [
        ({"dt": 1e-300}, "scenario.dt: 1e-300 is not representable in float32"),
        ({"disturbance": {"amplitude": 1e39}}, "scenario.disturbance.amplitude: 1e+39 is not representable"),
        ({"x0": [0, 0, 1e-45, 0, 0, 0]}, "scenario.x0[2]: 1e-45 is not representable in float32"),
    ],
)
def test_values_the_study_s_precision_cannot_hold(scenario, needle):
    study = {"controllers": {"p": {"type": "pid"}}, "scenario": scenario}
    with pytest.raises(StudyError) as e:
        parse_study(study)
    assert needle in str(e.value) and "(the study's precision): it would become " in str(e.value)
    assert ("become inf" in str(e.value)) == ("1e+39" in needle)
    parse_study({**study, "precision": "float64"})  # a float64 study holds them


def test_a_dt_that_float32_makes_zero_exits_2(tmp_path):
    study = tmp_path / "dt.toml"
    study.write_text(write_study(tmp_path).read_text().replace("steps = 25", "steps = 25\ndt = 1e-300"))
    res = runner.invoke(app, ["sweep", str(study), "--out", str(tmp_path / "r"), *PID])
    assert_error(res, 2, "scenario.dt: 1e-300 is not representable in float32", "precision = 'float64'")


FACTORIES = {
    "quitter": "import sys\n\ndef make(dt, dtype, limits):\n    sys.exit(3)\n",
    "leaver": "import sys\n\nsys.exit(4)\n\ndef make(dt, dtype, limits):\n    pass\n",
}


@pytest.mark.parametrize(
    ("module", "needle"),
    [
        ("quitter", "controllers.q: the factory quitter:make called sys.exit(3)"),
        ("leaver", "controllers.q.factory: cannot import 'leaver' (from "),
    ],
)
def test_a_user_factory_that_calls_sys_exit(tmp_path, module, needle):
    (tmp_path / f"{module}.py").write_text(FACTORIES[module])
    study = tmp_path / "user.toml"
    study.write_text(f'[controllers.q]\ntype = "python"\nfactory = "{module}:make"\n[sampler]\nsamples = 4\n')
    res = runner.invoke(
        app, ["sweep", str(study), "--out", str(tmp_path / "r"), "--no-progress", "--no-report"]
    )
    text = assert_error(res, 2, needle)
    assert module != "leaver" or "SystemExit: 4" in text
    assert not (tmp_path / "r").exists()


# -- output folders -------------------------------------------------------------------------------


def test_an_out_name_too_long_for_the_file_system(tmp_path):
    out = tmp_path / ("r" * 300)
    res = runner.invoke(app, ["sweep", str(write_study(tmp_path)), "--out", str(out), *PID])
    assert_error(res, 2, "--out: ", "name too long (a file or folder name may be at most 255 bytes")
    assert list(tmp_path.iterdir()) == [tmp_path / "study.toml"]


def _failing_fsync(monkeypatch, fails):
    """``os.fsync`` that raises ENOSPC for the files ``fails(path)`` picks, as a full disk does."""
    real = os.fsync

    def fsync(fd):
        if fails(os.readlink(f"/proc/self/fd/{fd}")):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_full_disk_during_a_sweep(tmp_path, monkeypatch):
    out = tmp_path / "r"
    # The first chunk is stored, the second meets a full disk.
    _failing_fsync(monkeypatch, lambda p: "pid-000001.parquet" in p and p.endswith(".tmp"))
    args = ["sweep", str(write_study(tmp_path, samples=8)), "--out", str(out), "--chunk-size", "4", *PID]
    res = runner.invoke(app, args)
    assert_error(
        res,
        2,
        f"the disk is full: cannot write '{out / 'chunks' / 'pid-000001.parquet'}' (No space left on device)",
        f"finished chunks are kept; free some space, then continue with jaxquad resume {out}",
    )
    assert tmp_files(out) == []
    assert (out / "chunks" / "pid-000000.parquet").is_file()
    assert not (out / "chunks" / "pid-000001.parquet").exists()


def test_ctrl_c_during_a_sweep_names_the_folder_to_resume(tmp_path, monkeypatch):
    from jaxquad.sweep.storage import RunDir

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(RunDir, "write_chunk", interrupted)
    res = runner.invoke(app, ["sweep", str(write_study(tmp_path)), *PID])  # no --out: runs/tiny
    assert_error(res, 130, "interrupted: finished chunks are kept; continue with jaxquad resume runs/tiny")


def test_ctrl_c_while_a_command_imports_the_library(monkeypatch, capsys, tmp_path):
    class Interrupt:  # Ctrl-C as Python imports the sweep engine
        def find_spec(self, name, path=None, target=None):
            if name == "jaxquad.sweep.engine":
                raise KeyboardInterrupt

    monkeypatch.delitem(sys.modules, "jaxquad.sweep.engine", raising=False)
    monkeypatch.setattr(sys, "meta_path", [Interrupt(), *sys.meta_path])
    monkeypatch.setattr(sys, "argv", ["jaxquad", "sweep", str(write_study(tmp_path)), "--no-progress"])
    with pytest.raises(SystemExit) as e:
        jaxquad.cli.main()
    err = capsys.readouterr().err
    assert e.value.code == 130 and err.strip() == "Error: interrupted", err


# -- reports ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished run folder without its report."""
    tmp = tmp_path_factory.mktemp("finished")
    out = tmp / "run"
    res = runner.invoke(app, ["sweep", str(write_study(tmp, samples=4)), "--out", str(out), *PID])
    assert res.exit_code == 0, res.output
    return out


def test_ctrl_c_during_the_report(tmp_path, monkeypatch):
    import jaxquad.report

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(jaxquad.report, "build_report", interrupted)
    res = runner.invoke(app, ["report", str(tmp_path)])
    assert_error(res, 130, "interrupted: the report was not written", f"jaxquad report {tmp_path}")


def test_a_report_into_a_folder_that_cannot_be_written(finished, monkeypatch):
    import jaxquad.report

    def refused(html, path):  # WeasyPrint's open() in a read-only folder
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))

    monkeypatch.setattr(jaxquad.report, "pdf_unavailable", lambda: "")
    monkeypatch.setattr(jaxquad.report, "write_pdf", refused)
    res = runner.invoke(app, ["report", str(finished)])
    assert_error(res, 2, f"DIR: '{finished / 'report.pdf'}': Permission denied")
    assert not (finished / "report.html").exists() and tmp_files(finished) == []


def test_a_full_disk_during_the_report(finished, monkeypatch):
    import jaxquad.report

    # No PDF here (WeasyPrint writes its file itself); the HTML meets the full disk.
    monkeypatch.setattr(jaxquad.report, "pdf_unavailable", lambda: "no PDF in this test")
    _failing_fsync(monkeypatch, lambda p: "report.html" in p)
    res = runner.invoke(app, ["report", str(finished)])
    assert_error(res, 2, f"DIR: the disk is full: cannot write '{finished / 'report.html'}'")
    assert not (finished / "report.html").exists() and tmp_files(finished) == []


@pytest.mark.quick
def test_a_stop_raised_where_python_swallows_it_is_not_lost(monkeypatch):
    """A signal's KeyboardInterrupt raised inside a garbage-collector callback (JAX has one) is printed
    and dropped by Python; the command line's handler notes it too, and the next check raises it."""
    import gc

    from jaxquad import _stop

    dropped = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))

    def callback(phase, info):
        if phase == "start":
            _stop.request()

    gc.callbacks.append(callback)
    try:
        gc.collect()
    finally:
        gc.callbacks.remove(callback)
    assert dropped and dropped[0] is KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        _stop.check()
    _stop.check()  # once: the stop has been raised
