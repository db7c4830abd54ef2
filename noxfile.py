"""Developer sessions: `nox -s quick`, `nox -s tests`, `nox -s lint`, `nox -s docs`, `nox -s bench`."""

from pathlib import Path

import nox

nox.options.sessions = ["lint", "tests", "docs"]
nox.options.default_venv_backend = "venv"


#: The fast tier's marker expression (pyproject's ``markers``): what ``nox -s quick`` runs.
QUICK_TESTS = "quick and not slow"


@nox.session
def tests(session: nox.Session) -> None:
    """The test suite, on both cores."""
    session.install("-e", ".[test]")
    session.run("python", "-m", "pytest", "-n", "2", *session.posargs)


@nox.session
def quick(session: nox.Session) -> None:
    """The fast tier, to run every few minutes: host-side tests and core tests that compile only small
    programs (``pytest -m "quick and not slow"``), on both cores. ``JAXQUAD_TEST_CACHE=DIR`` keeps
    their compiled programs in DIR for the next run (tests/conftest.py)."""
    session.install("-e", ".[test]")
    session.run("python", "-m", "pytest", "-n", "2", "-m", QUICK_TESTS, *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    """ruff lint and format check, and the import contracts of pyproject.toml (lint-imports)."""
    session.install("ruff>=0.5", "import-linter>=2.1")
    session.run("ruff", "check", "jaxquad", "tests", "benchmarks", "examples", "noxfile.py")
    session.run("ruff", "format", "--check", "jaxquad", "tests", "benchmarks", "examples", "noxfile.py")
    # grimp reads the source; it only needs to find the package, not its dependencies.
    session.run("lint-imports", "--no-cache", env={"PYTHONPATH": str(Path(__file__).parent)})


@nox.session
def docs(session: nox.Session) -> None:
    """The documentation site (mkdocs.yml), API reference from the docstrings; every warning (a broken
    link or anchor, a page missing from the nav, a docstring griffe cannot read) fails it. ``site/``."""
    session.install("-e", ".[docs]")
    session.run("mkdocs", "build", "--strict", *session.posargs)


#: ``nox -s bench -- --quick``: every benchmark at small sizes, to check the harness (not the figures).
QUICK = {
    "bench_closed_loop.py": ["--batch", "256", "--steps", "30", "--repeats", "2"],
    "bench_baseline.py": "--batch 256 --steps 30 --repeats 2 --sweep-samples 64 192".split(),
    "bench_profile.py": ["--samples", "256", "--steps", "30", "--repeats", "2"],
    "bench_qp.py": ["--plants", "64", "--steps", "30", "--repeats", "2"],
    "bench_qp_cold.py": ["--count", "200", "--repeats", "2", "--shared", "100"],
    "bench_certificate.py": ["--samples", "128", "--repeats", "2"],
    "bench_memory.py": ["--samples", "1000", "--consolidate", "1000", "10000", "--chunk-size", "256"],
    "bench_sweep.py": ["--samples", "1000", "--devices", "1", "--cluster", "2", "--repeats", "1"],
    "bench_gradient.py": ["--batch", "32", "--repeats", "2"],
    "bench_first_run.py": ["--repeats", "1"],
    "bench_compile.py": ["--repeats", "1"],
    "bench_chunk_options.py": ["--repeats", "2"],
    "bench_chunk_step.py": ["--repeats", "2", "--rounds", "1"],
    "bench_failure.py": ["--repeats", "1", "--target-cov", "0.3"],
}


@nox.session
def bench(session: nox.Session) -> None:
    """Every benchmark at its full sizes (about an hour on 2 cores; the 1M-sample memory case is
    most of it), on an otherwise idle machine; results land in reports/. ``-- --quick``: small sizes."""
    session.install("-e", ".[bench]")
    quick = "--quick" in session.posargs
    # Quick runs check the harness; their figures go to nox's temporary folder, not reports/.
    out = Path(session.create_tmp()) if quick else Path("reports")
    for script, small in QUICK.items():
        name = script.removesuffix(".py").replace("_", "-")
        session.run(
            "python", f"benchmarks/{script}", *(small if quick else []), "--out", str(out / f"{name}.json")
        )
    session.run(
        "python",
        "benchmarks/bench_profile.py",
        "--dtype",
        "float64",
        *(QUICK["bench_profile.py"] if quick else []),
        "--out",
        str(out / "bench-profile-float64.json"),
    )
