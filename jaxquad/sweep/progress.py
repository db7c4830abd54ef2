"""One progress display for every long-running command (sweeps, tuning, worst-case search).

On standard error, so that a command's results on standard output stay clean when piped. On a
terminal: a ``rich`` bar per part (a sweep's controllers, each counting its own samples). Anywhere
else (a log file, a pipe, CI): a plain line every few seconds, from a thread of its own so that it
also comes while XLA compiles, and one at the end. A part can carry a status ("first chunk
(compiles)") until its first work is done. A no-op when disabled.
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
    TimeRemainingColumn,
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
        self.terminal = terminal
        self._bar: Progress | None = None
        self._live = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None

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
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=console,
            )
            self._bar.__enter__()
            self._tasks = {
                p: self._bar.add_task(self._name(p), total=t, completed=d, status="")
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

    def _plain(self, force: bool = False) -> None:
        with self._lock:
            now = time.perf_counter()
            if not force and now - self._last_line < PLAIN_INTERVAL_S:
                return
            self._last_line = now
            self._print(now)

    def _print(self, now: float) -> None:
        total = sum(t for t, _ in self.parts.values())
        done = sum(self.done.values())
        rate = self._rate()
        eta = "-" if rate <= 0 else str(timedelta(seconds=round((total - done) / rate)))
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
        self.status_of[part] = text
        if self._bar is not None:
            self._bar.update(self._tasks[part], status=text)

    def advance(self, k: int = 1, status: str = "", part=None) -> None:
        if not self._live:
            return
        self.done[part] += k
        if self.unit and not status:
            status = f"{self._rate():,.0f} {self.unit}/s"
        # A plain line shows a single part's own status (tune's objective), not a rate it has already.
        self.status_of[part] = status if self._bar is not None or not self.unit else ""
        if self._bar is not None:
            self._bar.update(self._tasks[part], advance=k, status=status)
        else:
            self._plain()

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None
        elif self._live:
            self._stop.set()
            self._ticker.join()
            self._plain(force=True)
        self._live = False
        return False
