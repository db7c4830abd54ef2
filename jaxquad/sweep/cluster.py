"""Running a sweep's chunks on a ``dask.distributed`` cluster (``scheduler="tcp://HOST:PORT"``).

The split of work is the local one: the sweep process (the client) draws the design, owns the run
folder and writes every chunk file, manifest and summary itself; a worker only computes. Each
task is one :class:`~jaxquad.sweep.chunk.ChunkTask` (a few kB: the validated study, the chunk's
sample numbers and its rows of the design), so a task never depends on data held by another
worker and a lost worker costs nothing but its running tasks, which the scheduler reassigns
(dask's ``allowed-failures``; an exception raised inside a task is retried :data:`RETRIES` times
more). Results come back as they finish and are stored at once, so resuming an interrupted
cluster sweep is the local resume.

Same results as a local run: a worker runs :func:`jaxquad.sweep.chunk.run_chunk`, the very
function of the local path, whose output does not depend on the device count or chunk order;
bitwise equality needs the same jaxquad, JAX and CPU model on the workers as on the client. The
client checks the versions when it connects and again on every returned chunk (a worker may join
later), and records the hardware the chunks ran on.

Compile once per worker: JAX keeps the compiled chunk program in the worker process, and every
chunk of a controller has the same shapes, so each worker traces each controller once.
"""

from __future__ import annotations

import platform
import uuid
from collections.abc import Iterator

import jax
import pandas as pd

from jaxquad.errors import ClusterError, OptionError
from jaxquad.sweep.chunk import ChunkTask, run_chunk
from jaxquad.sweep.runtime import use_compilation_cache, use_cpu_devices
from jaxquad.sweep.storage import versions

#: Extra attempts for a task that raised (a worker that died is handled by the scheduler).
RETRIES = 2
CONNECT_TIMEOUT_S = 20


def _versions() -> dict[str, str]:
    v = versions()
    return {k: v[k] for k in ("jaxquad", "jax", "jaxlib", "numpy")}


def _hardware() -> str:
    """What XLA compiles for: machine, CPU model and JAX device kind (results are bitwise those of
    a local run when they match the client's)."""
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"{platform.machine()} {model} ({jax.devices()[0].device_kind})"


def compute_chunk(task: ChunkTask) -> tuple[pd.DataFrame, dict, str]:
    """The task a worker runs: one chunk on all its devices; returns the rows with the worker's
    versions and hardware, which the client checks and records.

    A worker process asks XLA for one CPU device per core it may use before its first JAX
    operation, unless ``JAX_NUM_CPU_DEVICES`` was set when the worker started (several workers on
    one host: give each its share), and uses the compilation cache as the command line does.
    """
    use_cpu_devices()
    use_compilation_cache()
    return run_chunk(task, jax.local_device_count()), _versions(), _hardware()


def connect(address: str):
    """A ``distributed.Client`` on the scheduler at ``address`` with at least one worker running
    the client's versions; OptionError naming ``scheduler`` when dask is missing, the address is
    malformed or nothing answers."""
    if "://" not in address or address.endswith("://"):
        raise OptionError(
            "scheduler",
            f"{address!r} is not a scheduler address; expected PROTOCOL://HOST:PORT, e.g. tcp://127.0.0.1:8786",
        )
    try:  # an optional extra: imported only when a cluster is asked for
        from distributed import Client
    except ImportError:
        raise OptionError(
            "scheduler", "needs dask.distributed, which is not installed: pip install 'jaxquad[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise OptionError("scheduler", f"no dask scheduler answered at {address!r} ({e})") from None
    try:
        _check_workers(client)
    except OptionError:
        client.close()
        raise
    return client


def _check_workers(client) -> None:
    """Workers must run the same jaxquad and JAX as the client, or results would silently differ."""
    address = client.scheduler.address
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        raise OptionError(
            "scheduler",
            f"no worker joined the scheduler at {address!r} within {CONNECT_TIMEOUT_S} s; start one with: "
            f"dask worker {address} --nthreads 1",
        ) from None
    mine = _versions()
    try:
        found = client.run(_versions)
    except Exception as e:  # noqa: BLE001 - e.g. ModuleNotFoundError: jaxquad is not installed on a worker
        raise OptionError("scheduler", f"a worker of {address!r} cannot run jaxquad ({e!r})") from None
    for worker, theirs in found.items():
        diff = {k: (mine[k], theirs.get(k)) for k in mine if theirs.get(k) != mine[k]}
        if diff:
            what = ", ".join(f"{k} {a} here, {b} there" for k, (a, b) in diff.items())
            raise OptionError(
                "scheduler", f"worker {worker} runs other versions ({what}); install the same ones"
            )


class ClusterExecutor:
    """Chunks as tasks on a dask cluster (:class:`jaxquad.sweep.executors.Executor`)."""

    def __init__(self, client):
        self.client = client
        self.hardware: set[str] = set()
        self._futures: dict = {}

    def describe(self) -> dict:
        info = self.client.scheduler_info()
        return {
            "executor": "cluster",
            "scheduler": self.client.scheduler.address,
            "workers": sorted(info.get("workers", {})),
            "hardware": sorted(self.hardware),
        }

    def run(self, tasks: list[ChunkTask], report=None) -> Iterator[tuple[ChunkTask, pd.DataFrame]]:
        """Submit every task; yield (task, rows) as each finishes, in completion order. ``report``
        (:data:`jaxquad.sweep.executors.Report`) hears of a chunk when it is submitted and when it is
        stored: a worker's blocks are not seen from here.

        A chunk whose task failed on every attempt does not stop the others: they are all stored,
        then ClusterError lists the failed ones. A worker with other versions than the client's (one
        that joined after :func:`connect` checked) is a failure too: its rows are not stored.
        """
        from distributed import as_completed  # the optional extra, as in connect

        tag = uuid.uuid4().hex[:8]
        for task in tasks:
            fut = self.client.submit(
                compute_chunk,
                task,
                key=f"jaxquad-{tag}-{task.controller}-{task.index:06d}",
                retries=RETRIES,
                pure=False,
            )
            self._futures[fut] = task
            if report is not None:
                report(task, 0)
        mine, failed = _versions(), []
        for fut in as_completed(list(self._futures), loop=self.client.loop):
            task = self._futures.pop(fut)
            where = f"chunk {task.index} of {task.controller!r}"
            try:
                df, theirs, hardware = fut.result()
            except Exception as e:  # noqa: BLE001 - raised in the task on every attempt, or workers lost
                failed.append(f"{where} ({e!r})")
                continue
            finally:
                fut.release()  # the worker may drop the result as soon as it is stored here
            if theirs != mine:
                failed.append(f"{where} (computed with {theirs}, here {mine})")
                continue
            self.hardware.add(hardware)
            if report is not None:
                report(task, len(task.samples))
            yield task, df
        if failed:
            raise ClusterError(
                "scheduler",
                f"{len(failed)} chunk(s) failed on the cluster: {'; '.join(failed[:5])}"
                f"{' ...' if len(failed) > 5 else ''}. The other chunks are stored: fix the cause and resume "
                "the sweep.",
            )

    def close(self) -> None:
        """Cancel what is still queued, and disconnect."""
        if self._futures:
            self.client.cancel(list(self._futures))
            self._futures.clear()
        self.client.close()
