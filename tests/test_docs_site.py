"""The documentation site and the README: `mkdocs build --strict` passes, the README stays short, and every
```bash and ```python block of README.md and docs/**/*.md runs as written (a user's copy and paste), so the
pages cannot drift from the code. Blocks that are not meant to run (synopses, output samples, TOML) use other
fence languages; the number of executable blocks per page is pinned below, so a new one cannot escape.

Blocks run in a temporary folder that links the repository's studies/ and examples/, and .venv to the
environment under test (so `.venv/bin/jaxquad` is the jaxquad being tested), with that environment first on
PATH. The few commands that are big by nature are shrunk by SUBSTITUTIONS, the only edits made to any block;
each must match. The README's main job runs once, as the shared run folder of the blocks that read
runs/paper-inertia/. The blocks of docs/controllers.md are run, and their results checked, by
tests/test_docs.py.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from report_checks import check_pdf_is_the_html

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
EXECUTABLE = ("bash", "python")
FENCE = re.compile(r"^```([^\n`]*)\n(.*?)^```[ \t]*$", re.S | re.M)

#: Executable blocks per page (pages not listed have none). A block added to a page fails here until it is
#: counted, and so is run.
EXPECTED = {
    "README.md": 3,
    "docs/getting-started.md": 3,
    "docs/simulate.md": 2,
    "docs/sweeps.md": 2,
    "docs/notebook.md": 1,
    "docs/statistics.md": 1,
    "docs/model.md": 2,
    "docs/controllers.md": 4,
    "docs/airframe.md": 1,
    "docs/failure.md": 1,
}

#: The tests command of the set-up: `.ci/run` runs exactly it, and it runs this very suite, so it is
#: compared with `.ci/run` here, not run.
CI_COMMAND = (ROOT / ".ci" / "run").read_text().rstrip("\n").splitlines()[-1]

#: The only edits made to a block before it runs: (text in the block, replacement, why). Each must match
#: at least one block (``test_every_substitution_matches``).
SUBSTITUTIONS = [
    (
        "python3 -m venv .venv && .venv/bin/pip install -e . && ",
        "",
        "the main job's install: the environment under test is already installed (linked as .venv)",
    ),
    (
        ".venv/bin/jaxquad sweep studies/paper-inertia.toml && ",
        ".venv/bin/jaxquad sweep studies/paper-inertia.toml --samples 64 --controllers afmpc,do-afmpc"
        " --no-readings --no-progress && ",
        "the main job's sweep of 1,024 samples x 4 controllers and its readings' 5 x 256: one block of"
        " 64 samples of the two controllers the other blocks read, no readings (tests/test_readings.py)",
    ),
    (
        "tcp://127.0.0.1:8786 --out runs/on-cluster",
        "tcp://127.0.0.1:{port} --out runs/on-cluster --controllers pid --no-report --no-progress",
        "the cluster's sweep: PID alone (each worker compiles every controller) and no report; the block is"
        " about the cluster's plumbing, tests/test_cluster.py checks a cluster's results against a local run",
    ),
    (
        "tcp://127.0.0.1:8786 ",
        "tcp://127.0.0.1:{port} ",
        "the workers' scheduler on a free port (concurrent test runs)",
    ),
    ("--port 8786", "--port {port}", "the scheduler on that port"),
]

#: Blocks checked elsewhere: (page, language) -> the test that runs them.
ELSEWHERE = {("docs/controllers.md", "bash"): "tests/test_docs.py"}


def blocks() -> list[tuple[str, int, str, str]]:
    """(page, line, language, text) of every fenced block of every page."""
    found = []
    for page in PAGES:
        text = page.read_text()
        for m in FENCE.finditer(text):
            language = m.group(1).strip().split(" ")[0]
            found.append(
                (page.relative_to(ROOT).as_posix(), text.count("\n", 0, m.start()) + 1, language, m.group(2))
            )
    return found


BLOCKS = blocks()
TO_RUN: dict[str, tuple[str, int, str, str]] = {}  # a block's text -> its first occurrence: run once
for page, line, language, text in BLOCKS:
    if language in EXECUTABLE and (page, language) not in ELSEWHERE and text.strip() != CI_COMMAND:
        TO_RUN.setdefault(text, (page, line, language, text))
MAIN_JOB = next(t for t in TO_RUN if ".venv/bin/jaxquad sweep studies/paper-inertia.toml &&" in t)
SHARED = "runs/paper-inertia/"  # a block that names it runs in the main job's folder, after it


def test_the_readme_fits_on_a_screen_or_two():
    assert len((ROOT / "README.md").read_text()) < 10_000


def test_every_page_has_the_executable_blocks_counted_here():
    counts = {}
    for page, _, language, _ in BLOCKS:
        counts[page] = counts.get(page, 0) + (language in EXECUTABLE)
    assert {p: n for p, n in counts.items() if n} == EXPECTED
    # A fence that is indented (in a list) would escape the count: there is none.
    for page in PAGES:
        assert not re.search(r"^[ \t]+```", page.read_text(), re.M), page


def test_the_tests_command_is_what_ci_runs():
    commands = [t.strip() for p, _, lang, t in BLOCKS if lang == "bash" and t.strip() == CI_COMMAND]
    assert len(commands) == 2  # the README and docs/getting-started.md
    assert "python -m pytest" in CI_COMMAND


def test_every_substitution_matches():
    for old, _, why in SUBSTITUTIONS:
        assert any(old in t for t in TO_RUN), (old, why)


def test_the_site_builds_strict(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "-f",
            str(ROOT / "mkdocs.yml"),
            "-d",
            str(tmp_path),
        ],
        cwd=ROOT,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "api" / "simulate" / "index.html").is_file()
    assert 'id="jaxquad.simulate.simulate"' in (tmp_path / "api" / "simulate" / "index.html").read_text()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def substituted(text: str) -> str:
    port = free_port()
    for old, new, _ in SUBSTITUTIONS:
        text = text.replace(old, new.format(port=port))
    return text


def folder_for_blocks(folder: Path) -> Path:
    for name in ("studies", "examples"):
        (folder / name).symlink_to(ROOT / name)
    (folder / ".venv").symlink_to(Path(sys.prefix))
    return folder


def run(language: str, text: str, folder: Path) -> str:
    """Run one block in ``folder`` as a user would and return its standard output. A block may leave
    processes in the background (the cluster's scheduler and workers): its output goes to files, not
    pipes they would hold open, and its process group is ended afterwards."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    if language == "bash":
        cmd = ["bash", "-euo", "pipefail", "-c", substituted(text)]
    else:
        cmd = [sys.executable, "-c", text]
    out, err = folder / ".block-stdout", folder / ".block-stderr"
    with out.open("w") as stdout, err.open("w") as stderr:
        proc = subprocess.Popen(
            cmd, cwd=folder, env=env, stdout=stdout, stderr=stderr, start_new_session=True
        )
        try:
            proc.wait(timeout=300)
        finally:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, sig)
            proc.wait()
    assert proc.returncode == 0, (text, err.read_text()[-3000:])
    return out.read_text()


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """The README's main job (substituted), run once: the run folder the other blocks read."""
    folder = folder_for_blocks(tmp_path_factory.mktemp("main-job"))
    return folder, run("bash", MAIN_JOB, folder)


def check_main_job(folder: Path, stdout: str) -> None:
    run_dir = folder / "runs" / "paper-inertia"
    for name in ("results.parquet", "summary.csv", "manifest.json", "report.html", "report.pdf"):
        assert (run_dir / name).is_file(), name
    assert (folder / "do-afmpc-tracking.png").stat().st_size > 0
    check_pdf_is_the_html(run_dir)  # the check, on the paper-inertia report itself
    assert re.search(r"^do-afmpc\s+64 of 64 \(0 diverged\)\s", stdout, re.M)


def check_simulate(folder: Path, stdout: str) -> None:
    # docs/simulate.md shows the output; the run prints it, to rounding (another CPU may round differently).
    shown = next(t for p, _, lang, t in BLOCKS if p == "docs/simulate.md" and lang == "text" and " on " in t)
    assert stdout.splitlines()[0] == shown.splitlines()[0]
    rmse = lambda s: [float(v) for v in re.search(r"^RMSE +rad +(.*)$", s, re.M).group(1).split()]  # noqa: E731
    assert rmse(stdout) == pytest.approx(rmse(shown), rel=1e-2)


def check_single_loops(folder: Path, stdout: str) -> None:
    # docs/simulate.md's Python snippet: the single-loop compiler was in force, and its loop gives the
    # RMSEs of the same loop compiled here with XLA's default flags, to float32's rounding (over the
    # four controllers' loops, measured up to 1.8e-5 rad apart: docs/performance.md).
    import jax

    from jaxquad.controllers import do_afmpc
    from jaxquad.scenario import paper_scenario
    from jaxquad.simulate import plant, simulate

    first, printed = stdout.splitlines()[:2]
    assert first == "True"
    here = jax.jit(simulate)(do_afmpc(), paper_scenario("tracking"), plant()).metrics.rmse_rad
    assert [float(v) for v in printed.strip("[]").split()] == pytest.approx(list(map(float, here)), abs=1e-4)


SINGLE_LOOPS = next(t for p, _, lang, t in BLOCKS if p == "docs/simulate.md" and lang == "python")
CHECKS = {
    "jaxquad simulate --controller do-afmpc --scenario hover-disturbance": check_simulate,
    SINGLE_LOOPS.strip(): check_single_loops,
}


#: Blocks that name one of these run after the main job, on its worker (xdist_group): they read its run
#: folder, or compile the programs it compiled (its study; DO-AFMPC's single loop), which they then
#: load from the run's compilation cache instead of compiling them at the same time on the other worker.
AFTER_THE_MAIN_JOB = (SHARED, "studies/paper-inertia.toml", "jaxquad simulate --controller do-afmpc")


def needs_the_main_job(text: str) -> bool:
    return any(s in text for s in AFTER_THE_MAIN_JOB)


@pytest.mark.parametrize(
    "block",
    [
        pytest.param(
            t, id=f"{p}:{line}", marks=[pytest.mark.xdist_group("docs-site")] if needs_the_main_job(t) else []
        )
        for t, (p, line, _, _) in TO_RUN.items()
    ],
)
def test_a_block_runs_as_written(block, request, tmp_path):
    page, line, language, text = TO_RUN[block]
    shared = request.getfixturevalue("shared") if needs_the_main_job(text) else None
    if block == MAIN_JOB:
        check_main_job(*shared)
        return
    folder = shared[0] if SHARED in text else folder_for_blocks(tmp_path)
    stdout = run(language, text, folder)
    for command, check in CHECKS.items():
        if text.strip() == command:
            check(folder, stdout)
