"""``pytest --compile-times PATH``: each test's XLA compile seconds, by program, from JAX's own compile
events. Most of the suite's time is compiling (docs/performance.md): which programs
a test compiles, and for how long, says what a change of the tests changed, where whole suites' wall
times on a shared host move by 10% from one run to the next.

Each process writes JSON lines, one per test: ``{"test", "wall_s", "compile_s", "programs"}``,
``programs`` the compile seconds per jitted function's name (``jit(simulate)``, ...). With xdist every
worker writes ``PATH.<worker>``, and the controlling process prints the tests that compiled most and
the total. Compiles in a test's subprocesses (the command line, cluster workers) are not seen.
"""

from __future__ import annotations

import collections
import contextlib
import json
import os
import time
from pathlib import Path

import jax
import pytest

#: JAX records this event once per program it compiles or loads from the compilation cache, with the
#: jitted function's name (jax/_src/interpreters/pxla.py): a load is a few milliseconds.
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def events_by_function(event: str, *, seconds: bool = False):
    """JAX's ``event`` while the block runs, by jitted function's name: how many (or, ``seconds``, how
    long in all). JAX's own events, not counters in the library."""
    totals: collections.Counter = collections.Counter()

    def listener(name, duration, **kwargs):
        if name == event:
            totals[kwargs.get("fun_name", "?")] += duration if seconds else 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield totals
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def pytest_addoption(parser):
    parser.addoption(
        "--compile-times",
        metavar="PATH",
        default=None,
        help="write each test's XLA compile seconds by program to PATH (JSON lines; PATH.<worker> per "
        "xdist worker) and print the tests that compiled most",
    )


class CompileTimes:
    """Writes one row per test: its compile seconds by program (setup, call and teardown together)."""

    def __init__(self, path: Path):
        self.file = path.open("w")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        start = time.perf_counter()
        with events_by_function(COMPILE_EVENT, seconds=True) as programs:
            yield
        programs = {k: round(v, 3) for k, v in programs.most_common()}
        row = {
            "test": item.nodeid,
            "wall_s": round(time.perf_counter() - start, 3),
            "compile_s": round(sum(programs.values()), 3),
            "programs": programs,
        }
        self.file.write(json.dumps(row) + "\n")
        self.file.flush()

    def pytest_unconfigure(self, config):
        self.file.close()


def read_rows(path: Path) -> list[dict]:
    """Every row that ``path`` and its per-worker files hold."""
    files = [path, *sorted(path.parent.glob(path.name + ".gw*"))]
    return [json.loads(line) for f in files if f.is_file() for line in f.read_text().splitlines()]


def pytest_configure(config):
    path = config.getoption("--compile-times", default=None)
    if path is None:
        return
    path = Path(path).resolve()
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is not None:
        config.pluginmanager.register(CompileTimes(path.with_name(f"{path.name}.{worker}")), "compile-times")
    elif not config.getoption("numprocesses", default=None):  # no xdist, or -n 0
        config.pluginmanager.register(CompileTimes(path), "compile-times")
    else:  # xdist's controller: the workers write, it reads them at the end
        for old in path.parent.glob(path.name + ".gw*"):
            old.unlink()
        path.unlink(missing_ok=True)


def pytest_terminal_summary(terminalreporter, config):
    path = config.getoption("--compile-times", default=None)
    if path is None or os.environ.get("PYTEST_XDIST_WORKER"):
        return
    rows = read_rows(Path(path).resolve())
    total, wall = sum(r["compile_s"] for r in rows), sum(r["wall_s"] for r in rows)
    terminalreporter.write_sep("=", f"XLA compile: {total:.1f} s of {wall:.1f} s in {len(rows)} tests")
    for r in sorted(rows, key=lambda r: -r["compile_s"])[:15]:
        top = ", ".join(f"{k} {v:.1f}" for k, v in list(r["programs"].items())[:3])
        terminalreporter.write_line(f"{r['compile_s']:7.1f} s  {r['test']}  ({top})")
