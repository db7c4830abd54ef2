"""Where a sweep's chunks run, behind one interface: this process's devices, or a dask cluster.

An executor takes the chunks still to compute and yields each one's rows as it finishes; the sweep
stores them as they come, so storage, resume and results do not depend on where chunks ran.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Protocol

import pandas as pd

from jaxquad.sweep.chunk import ChunkTask, run_chunk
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
    """Chunks one after another in this process, each sharded over ``devices`` local devices."""

    def __init__(self, devices: int):
        self.devices = devices

    def describe(self) -> dict:
        return {"executor": "local", "devices": self.devices, "device_kind": device_kind()}

    def run(
        self, tasks: list[ChunkTask], report: Report | None = None
    ) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        report = report or (lambda task, k: None)
        for task in tasks:
            report(task, 0)
            # Block by block: run_chunk awaits its blocks in order.
            yield task, run_chunk(task, self.devices, on_block=lambda k, task=task: report(task, k))

    def close(self) -> None:
        pass
