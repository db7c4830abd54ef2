"""Where a sweep's chunks run, behind one interface: this process's devices, or a dask cluster.

An executor takes the chunks still to compute and yields each one's rows as it finishes; the sweep
stores them as they come, so storage, resume and results do not depend on where chunks ran.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Protocol

import pandas as pd

from jaxquad.sweep.chunk import ChunkTask, StartedChunk, start_chunk
from jaxquad.sweep.runtime import device_kind

#: ``report(task, k)``: progress of a task (k samples more done; 0 when it starts).
Report = Callable[[ChunkTask, int], None]


class Executor(Protocol):
    def describe(self) -> dict:
        """What the manifest records of this session's compute (devices, or scheduler and workers)."""
        ...

    def run(
        self, tasks: list[ChunkTask], report: Report | None = None
    ) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        """Compute every task; yield (task, rows) as each finishes. ``report(task, k)``: ``k`` more of
        the task's samples are done, as finely as the executor sees them; ``k = 0``: it starts."""
        ...

    def close(self) -> None:
        """Stop what is still queued and release what the executor holds."""
        ...


class LocalExecutor:
    """Chunks in this process, each sharded over ``devices`` local devices, one after another on the
    devices: the next chunk's steps are dispatched before the current one's are awaited, so the
    devices have work while the host builds a chunk's inputs, stores the rows of the one before, or
    traces and compiles the next controller's program (a shorter sweep on 2 cores:
    ``benchmarks/bench_sweep.py``; docs/performance.md).
    The same programs on the same inputs: the same rows as one chunk at a time.
    """

    def __init__(self, devices: int):
        self.devices = devices

    def describe(self) -> dict:
        return {"executor": "local", "devices": self.devices, "device_kind": device_kind()}

    def run(
        self, tasks: list[ChunkTask], report: Report | None = None
    ) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        report = report or (lambda task, k: None)
        previous = None
        for task in tasks:
            report(task, 0)
            try:
                started = start_chunk(task, self.devices)
            except Exception:
                if previous is not None:  # computed already: stored before the error stops the sweep
                    yield previous.task, self._rows(previous, report)
                raise
            if previous is not None:
                yield previous.task, self._rows(previous, report)
            previous = started
        if previous is not None:
            yield previous.task, self._rows(previous, report)

    @staticmethod
    def _rows(started: StartedChunk, report: Report) -> pd.DataFrame:
        # Block by block: the steps are awaited in order.
        return started.rows(on_block=lambda k: report(started.task, k))

    def close(self) -> None:
        pass
