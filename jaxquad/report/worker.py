"""A second process for the report, so that a report uses two cores where it would use one.

Most of a report is single-threaded Python: drawing the figures, judging the paper's claims and the
readings, WeasyPrint's layout. A :class:`Helper` is a Python process of its own that runs
module-level functions given by reference, one call at a time; the report hands it the sections that
are mostly figures and then the PDF (:func:`jaxquad.report.build_report`). Started at the beginning
of a sweep, it imports the report's libraries (matplotlib, WeasyPrint) while the sweep still compiles
on one core.

A call that fails in the helper, for whatever reason (an exception, a helper that died or could not
start), runs again in the caller: the caller gets the function's own result or exception either way,
and the report is the same with or without a helper (``tests/test_report.py`` checks it byte for
byte).

The process is a plain ``python -c`` child talking pickles over two pipes, not a
``multiprocessing`` one: a spawned ``multiprocessing`` child re-imports the caller's main script,
which runs a user's unguarded script twice, and a forked one would copy JAX's threads.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import subprocess
import sys
from collections.abc import Callable, Iterable
from pathlib import Path

from jaxquad import _stop

#: ``JAXQUAD_REPORT_HELPER=0`` turns the helper off (a report then runs in one process).
ENV = "JAXQUAD_REPORT_HELPER"
#: How often a caller waiting for the helper's answer looks up (a Ctrl-C is acted on within it), s.
_POLL_S = 0.2


def wanted() -> bool:
    """Whether a helper can pay here: a second CPU, and not turned off by :data:`ENV`."""
    if os.environ.get(ENV, "1").strip().lower() in ("0", "off", "false", "no"):
        return False
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return cpus >= 2


def _serve(read_fd: int, write_fd: int) -> None:
    """The helper's loop: the warm-up functions first, then (fn, args) calls until None or EOF."""
    # Ctrl-C goes to the whole process group: the caller handles it and closes the helper.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with os.fdopen(read_fd, "rb") as inbox, os.fdopen(write_fd, "wb") as outbox:
        try:
            for fn in pickle.load(inbox):
                fn()
            while (job := pickle.load(inbox)) is not None:
                fn, args = job
                try:
                    out = (True, fn(*args))
                except BaseException:  # noqa: BLE001 - the caller runs the call again and sees the error
                    out = (False, None)
                try:
                    data = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
                except Exception:  # noqa: BLE001 - an unpicklable result: the caller runs the call
                    data = pickle.dumps((False, None))
                outbox.write(data)
                outbox.flush()
        except (EOFError, OSError):  # the caller is gone
            return


class Helper:
    """A helper process running one call at a time (:meth:`submit`, then :meth:`result`).

    Args:
        warm: functions (module-level, taking nothing) the process calls first, e.g. to import the
            libraries its calls will need.
    """

    def __init__(self, warm: Iterable[Callable[[], object]] = ()):
        to_child, from_parent = os.pipe()
        to_parent, from_child = os.pipe()
        # The child imports this jaxquad, wherever the caller found it.
        root = str(Path(__file__).resolve().parents[2])
        path = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
        # One BLAS thread: waiting BLAS threads spin, on the core the caller needs (docs/reports.md).
        env = {**os.environ, "PYTHONPATH": path, "OPENBLAS_NUM_THREADS": "1"}
        code = f"from jaxquad.report.worker import _serve; _serve({to_child}, {from_child})"
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-c", code],
                pass_fds=(to_child, from_child),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                env=env,
            )
        finally:
            os.close(to_child)
            os.close(from_child)
        self._outbox = os.fdopen(from_parent, "wb")
        self._inbox = os.fdopen(to_parent, "rb")
        self._pending: tuple | None = None
        self._alive = True  # False after any failure to talk to it: the stream may be out of step
        #: How many calls the helper ran, and how many ran in the caller instead (a failure in the
        #: helper, or a helper gone).
        self.served = self.fallbacks = 0
        self._send(list(warm))

    def _send(self, obj) -> bool:
        """Whether ``obj`` reached the helper."""
        if not self._alive:
            return False
        try:
            data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - e.g. a local function: the call runs here
            return False
        try:
            self._outbox.write(data)
            self._outbox.flush()
        except (OSError, ValueError):  # the helper is gone, or closed
            self._alive = False
        return self._alive

    def submit(self, fn: Callable, *args) -> None:
        """Start ``fn(*args)`` in the helper (``fn`` module-level, the arguments picklable); the
        previous call's result must have been taken."""
        if self._pending is not None:
            raise RuntimeError("the helper runs one call at a time: take the previous result first")
        self._pending = (fn, args, self._send((fn, args)))

    def result(self):
        """The submitted call's result, from the helper, or computed here when the helper failed."""
        if self._pending is None:
            raise RuntimeError("nothing was submitted")
        (fn, args, sent), self._pending = self._pending, None
        if sent and self._alive:
            try:
                self._wait_for_answer()
                ok, value = pickle.load(self._inbox)
            except Exception:  # noqa: BLE001 - EOF (it died), a broken pipe or stream
                ok, self._alive = False, False
            except BaseException:  # Ctrl-C while waiting: stop the call (and its writes) now
                self.close()
                raise
            if ok:
                self.served += 1
                return value
        self.fallbacks += 1
        return fn(*args)

    def _wait_for_answer(self) -> None:
        """Until the helper's answer can be read, in short waits: the kernel gives a Ctrl-C to any
        thread of the process that does not block it (a library's thread pool may not), and only a
        wait that returns lets this thread run Python's handler. One answer per call, so nothing is
        left in the stream's buffer that the descriptor would not show."""
        while not select.select([self._inbox], [], [], _POLL_S)[0]:
            _stop.check()

    def call(self, fn: Callable, *args):
        """``fn(*args)`` in the helper: :meth:`submit` and :meth:`result`."""
        self.submit(fn, *args)
        return self.result()

    def close(self) -> None:
        """Stop the process now, whatever it is doing: it holds nothing the caller needs."""
        self._alive = False
        for f in (self._outbox, self._inbox):
            try:
                f.close()
            except OSError:
                pass
        if self._process.poll() is None:
            self._process.kill()
        self._process.wait()

    def __enter__(self) -> Helper:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
