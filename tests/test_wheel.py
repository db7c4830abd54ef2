"""jaxquad as a user installs it: a wheel, in a fresh virtual environment, run outside the repository.
The report's appendix (the interpretation defaults) is package data, so `jaxquad report` works there."""

import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_jaxquad_report_works_from_an_installed_wheel(tmp_path):
    from test_sweep import write_study

    from jaxquad.sweep import run_sweep

    run = tmp_path / "run"
    run_sweep(write_study(tmp_path, samples=4), out=run, controllers=["pid"], devices=1, progress=False)
    wheels = tmp_path / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheels),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = wheels.glob("jaxquad-*.whl")
    assert "jaxquad/report/paper-notes.md" in zipfile.ZipFile(wheel).namelist()
    # A fresh environment with the wheel installed; its dependencies are this one's (a path entry, so
    # the editable install of the repository here is not seen there).
    env = tmp_path / "env"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(env)], check=True, timeout=120)
    site = Path(sysconfig.get_path("purelib", vars={"base": str(env), "platbase": str(env)}))
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site), str(wheel)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (site / "dependencies.pth").write_text(sysconfig.get_path("purelib") + "\n")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    python = env / "bin" / "python"
    where = subprocess.run(
        [python, "-c", "import jaxquad; print(jaxquad.__file__)"],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        check=True,
    )
    assert where.stdout.startswith(str(site)), where.stdout
    report = subprocess.run(
        [python, "-m", "jaxquad.cli", "report", str(run)],
        cwd=elsewhere,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert report.returncode == 0, report.stderr[-3000:]
    html = re.sub(r"<[^>]+>", "", (run / "report.html").read_text())  # what the page shows
    notes = (ROOT / "jaxquad" / "report" / "paper-notes.md").read_text()
    heading = next(line.lstrip("# ").strip() for line in notes.splitlines() if line.startswith("## "))
    assert heading in html and "not found" not in html
    shutil.rmtree(env)
