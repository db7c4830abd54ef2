"""Developer sessions: `nox -s tests`, `nox -s lint`, `nox -s bench`."""

import nox

nox.options.sessions = ["lint", "tests"]
nox.options.default_venv_backend = "venv"


@nox.session
def tests(session: nox.Session) -> None:
    """The test suite, on both cores."""
    session.install("-e", ".[test]")
    session.run("python", "-m", "pytest", "-n", "2", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    """ruff lint and format check."""
    session.install("ruff>=0.5")
    session.run("ruff", "check", "jaxquad", "tests", "benchmarks", "noxfile.py")
    session.run("ruff", "format", "--check", "jaxquad", "tests", "benchmarks", "noxfile.py")


@nox.session
def bench(session: nox.Session) -> None:
    """Benchmarks; results land in reports/."""
    session.install("-e", ".[bench]")
    session.run("python", "benchmarks/bench_closed_loop.py", *session.posargs)
    session.run("python", "benchmarks/bench_sweep.py")
