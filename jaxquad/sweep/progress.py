"""One progress bar for every long-running command (sweeps, tuning, worst-case search).

A ``rich`` bar on standard error, so that a command's printed results on standard output stay
clean when piped; a no-op when disabled.
"""

from __future__ import annotations

import time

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


class ProgressBar:
    """``with ProgressBar(True, total=n, label="sweep") as bar: bar.advance(k, status="...")``.

    Args:
        enabled: show it; False makes every call a no-op.
        total: units of work in all.
        done: units already done (a resumed sweep), shown but not counted in the rate.
        label: shown before the bar.
        unit: what the rate counts (``samples`` gives "1,234 samples/s").
    """

    def __init__(self, enabled: bool, *, total: int, label: str, done: int = 0, unit: str | None = None):
        self.enabled, self.total, self.label, self.done, self.unit = enabled, total, label, done, unit
        self._bar: Progress | None = None

    def __enter__(self) -> ProgressBar:
        if not self.enabled:
            return self
        self._bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[status]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        )
        self._bar.__enter__()
        self._task = self._bar.add_task(self.label, total=self.total, completed=self.done, status="")
        self._t0, self._start = time.perf_counter(), self.done
        return self

    def advance(self, k: int = 1, status: str = "") -> None:
        if self._bar is None:
            return
        self.done += k
        if self.unit and not status:
            rate = (self.done - self._start) / max(time.perf_counter() - self._t0, 1e-9)
            status = f"{rate:,.0f} {self.unit}/s"
        self._bar.update(self._task, advance=k, status=status)

    def __exit__(self, *exc) -> bool:
        if self._bar is not None:
            self._bar.__exit__(*exc)
            self._bar = None
        return False
