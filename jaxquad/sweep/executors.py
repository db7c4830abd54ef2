"""Where a sweep's chunks run, behind one interface: this process's devices, or a dask cluster.

An executor takes the chunks still to compute and yields each one's rows as it finishes; the sweep
stores them as they come, so storage, resume and results do not depend on where chunks ran.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol

import pandas as pd

from jaxquad.sweep.chunk import ChunkTask, run_chunk
from jaxquad.sweep.runtime import device_kind


class Executor(Protocol):
    def describe(self) -> dict:
        """What the manifest records of this session's compute (devices, or scheduler and workers)."""
        ...

    def run(self, tasks: list[ChunkTask]) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        """Compute every task; yield (task, rows) as each finishes."""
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

    def run(self, tasks: list[ChunkTask]) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        for task in tasks:
            yield task, run_chunk(task, self.devices)

    def close(self) -> None:
        pass
