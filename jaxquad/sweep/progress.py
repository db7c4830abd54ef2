"""One progress display for every long-running command (sweeps, tuning, worst-case search).

On standard error, so that a command's results on standard output stay clean when piped. On a
terminal: a ``rich`` bar per part (a sweep's controllers, each counting its own samples). Anywhere
else (a log file, a pipe, CI): a plain line every few seconds, from a thread of its own so that it
also comes while XLA compiles, and one at the end. A part can carry a status ("compiling") until
its first work is done. A no-op when disabled.

The ETA comes from measured times between advances (a sweep's blocks): each part's own time per
unit, leaving out its first advance, which holds its compilation; a part not started yet is
estimated at the mean of the parts measured so far, plus their mean start-up (compilation) time.
"""

from __future__ import annotations

import sys
import threading
import time
from datetime import timedelta

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
)

#: Seconds between two plain lines when standard error is not a terminal.
PLAIN_INTERVAL_S = 5.0


class ProgressBar:
    """``with ProgressBar(True, total=n, label="sweep") as bar: bar.advance(k, status="...")``.

    Args:
        enabled: show it; False makes every call a no-op.
        total: units of work in all (of the one part, when ``parts`` is not given).
        done: units already done (a resumed sweep), shown but not counted in the rate.
        label: shown before the bar (before each part's name).
        unit: what the rate counts (``samples`` gives "1,234 samples/s").
        parts: name -> (total, done), one bar each (a sweep's controllers); ``advance(k, part=name)``.
        terminal: draw bars (True) or print plain lines (False); default: whether stderr is a terminal.
    """

    def __init__(
        self,
        enabled: bool,
        *,
        total: int = 0,
        label: str,
        done: int = 0,
        unit: str | None = None,
        parts: dict[str, tuple[int, int]] | None = None,
        terminal: bool | None = None,
    ):
        self.enabled, self.label, self.unit = enabled, label, unit
        self.parts = dict(parts) if parts else {None: (total, done)}
        self.done = {p: d for p, (_, d) in self.parts.items()}
        self.status_of = dict.fromkeys(self.parts, "")
        # (time, units) of each advance, per part: what the ETA is measured from.
        self._marks: dict = {p: [] for p in self.parts}
        self._began: dict = {}  # part -> time of its first status or advance
        self.terminal = terminal
        self._bar: Progress | None = None
        self._live = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        self._shown = None  # (units done, statuses) of the last plain line

    # -- the display ------------------------------------------------------------------------------

    def __enter__(self) -> ProgressBar:
        if not self.enabled:
            return self
        console = Console(stderr=True)
        self.terminal = console.is_terminal if self.terminal is None else self.terminal
        self._t0, self._last_line = time.perf_counter(), -PLAIN_INTERVAL_S
        self._start = sum(self.done.values())
        self._live = True
        if self.terminal:
            self._bar = Progress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TaskProgressColumn(),
                TextColumn("{task.fields[status]}"),
                TimeElapsedColumn(),
                TextColumn("ETA {task.fields[eta]}"),
                console=console,
            )
            self._bar.__enter__()
            self._tasks = {
                p: self._bar.add_task(self._name(p), total=t, completed=d, status="", eta="-")
                for p, (t, d) in self.parts.items()
            }
        else:
            self._ticker = threading.Thread(target=self._tick, daemon=True, name="jaxquad-progress")
            self._ticker.start()
        return self

    def _tick(self) -> None:
        while not self._stop.wait(PLAIN_INTERVAL_S / 5):
            self._plain()

    def _name(self, part) -> str:
        return self.label if part is None else f"{self.label} {part}"

    def _rate(self) -> float:
        return (sum(self.done.values()) - self._start) / max(time.perf_counter() - self._t0, 1e-9)

    def _seconds_per_unit(self, part) -> float | None:
        """A part's measured time per unit: from its first advance to its last (the first holds the
        compilation); None before two advances."""
        marks = self._marks[part]
        if len(marks) < 2:
            return None
        units = sum(k for _, k in marks[1:])
        return (marks[-1][0] - marks[0][0]) / max(units, 1)

    def eta_s(self, part=...) -> float | None:
        """Seconds left, of one part or (by default) of all; None while nothing is measured.

        A part's units at its measured time per unit (else the mean of the parts measured); a part
        whose first advance is still to come also pays the start-up the others paid before theirs
        (their compilation: the first advance's time beyond its units' share), less what it waited.
        """
        parts = self.parts if part is ... else [part]
        left = {p: self.parts[p][0] - self.done[p] for p in parts}
        if not any(left.values()):
            return 0.0
        per_unit = {p: s for p in self.parts if (s := self._seconds_per_unit(p)) is not None}
        if not per_unit:
            return None
        guess = sum(per_unit.values()) / len(per_unit)
        overheads = [
            max(self._marks[p][0][0] - t0 - self._marks[p][0][1] * per_unit.get(p, guess), 0.0)
            for p, t0 in self._began.items()
            if self._marks[p]
        ]
        overhead = sum(overheads) / len(overheads) if overheads else 0.0
        now, total = time.perf_counter(), 0.0
        for p, k in left.items():
            total += k * per_unit.get(p, guess)
            if k and not self._marks[p]:
                total += max(overhead - (now - self._began[p] if p in self._began else 0.0), 0.0)
        return total

    def _eta(self, part=...) -> str:
        left = self.eta_s(part)
        return "-" if left is None else str(timedelta(seconds=round(left)))

    def _state(self) -> tuple:
        return dict(self.done), dict(self.status_of)

    def _plain(self, force: bool = False) -> None:
        with self._lock:
            now = time.perf_counter()
            if not force and now - self._last_line < PLAIN_INTERVAL_S:
                return
            self._last_line, self._shown = now, self._state()
            self._print(now)

    def _print(self, now: float) -> None:
        total = sum(t for t, _ in self.parts.values())
        done = sum(self.done.values())
        rate = self._rate()
        eta = self._eta()
        parts = "; ".join(
            f"{p} {self.done[p]}/{t}{f' ({self.status_of[p]})' if self.status_of[p] else ''}"
            for p, (t, _) in self.parts.items()
            if p is not None
        )
        unit = f" {self.unit}" if self.unit else ""
        line = f"{self.label}: {done}/{total}{unit} ({100 * done / max(total, 1):.0f}%)"
        line += f", {rate:,.0f}{unit}/s, elapsed {timedelta(seconds=round(now - self._t0))}, ETA {eta}"
        own = self.status_of.get(None, "")
        print(
            line + (f" [{parts}]" if parts else "") + (f", {own}" if own else ""), file=sys.stderr, flush=True
        )

    # -- what the caller reports ------------------------------------------------------------------

    def status(self, text: str, part=None) -> None:
        """Show ``text`` beside a part (e.g. "compiling") until the next :meth:`advance` of it."""
        if not self._live:
            return
        self._began.setdefault(part, time.perf_counter())
        self.status_of[part] = text
        if self._bar is not None:
            self._bar.update(self._tasks[part], status=text)

    def advance(self, k: int = 1, status: str = "", part=None) -> None:
        if not self._live:
            return
        self.done[part] += k
        now = time.perf_counter()
        self._began.setdefault(part, self._marks[part][-1][0] if self._marks[part] else now)
        self._marks[part].append((now, k))
        if self.unit and not status:
            status = f"{self._rate():,.0f} {self.unit}/s"
        # A plain line shows a single part's own status (tune's objective), not a rate it has already.
        self.status_of[part] = status if self._bar is not None or not self.unit else ""
        if self._bar is not None:
            self._bar.update(self._tasks[part], advance=k, status=status)
            for p, task in self._tasks.items():
                self._bar.update(task, eta=self._eta(p))
        else:
            self._plain()

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None
        elif self._live:
            self._stop.set()
            self._ticker.join()
            if self._state() != self._shown:  # the last line may already say where it ended
                self._plain(force=True)
        self._live = False
        return False
