"""Running a sweep's chunks on a ``dask.distributed`` cluster (``jaxquad sweep --scheduler``).

The split of work is the local one: the sweep process (the client) draws the
design, owns the run folder and writes every chunk file, manifest and summary
itself; a worker only computes. Each task is one (controller, chunk) pair and
carries what it needs: the validated study, the chunk's sample indices and its
rows of the design (a few kB), so a task never depends on data held by another
worker and a lost worker costs nothing but its running tasks, which the
scheduler reassigns (dask's ``allowed-failures``; an exception raised inside a
task is retried ``retries`` times more). Results come back as they finish and
are stored at once, so ``--resume`` after an interrupted cluster sweep is the
local resume: finished chunk files are kept, the rest are submitted again.

Same results as a local run: a worker runs :func:`jaxquad.sweep.run_chunk`,
the very function of the local path, whose output does not depend on the
device count or chunk order (see :mod:`jaxquad.sweep`); bitwise equality needs
the same jaxquad, JAX and CPU model on the workers as on the client. The client
checks the versions when it connects and again on every returned chunk (a
worker may join later), and records the hardware the chunks ran on.

Compile once per worker: the compiled chunk function is cached in the worker
process (``jaxquad.sweep``'s jit cache), and every chunk of a controller has the
same shapes, so each worker traces each controller once (a test counts).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import numpy as np
import pandas as pd

from jaxquad.study import Study, StudyError

#: Extra attempts for a task that raised (a worker that died is handled by the scheduler).
RETRIES = 2
CONNECT_TIMEOUT_S = 20


def connect(address: str):
    """A ``distributed.Client`` on the scheduler at ``address``; StudyError (exit 2) naming
    ``--scheduler`` when dask is missing, the address is malformed or nothing answers."""
    if "://" not in address or address.endswith("://"):
        raise StudyError(
            f"--scheduler: {address!r} is not a scheduler address; expected PROTOCOL://HOST:PORT, "
            "e.g. tcp://127.0.0.1:8786"
        )
    try:
        from distributed import Client
    except ImportError:
        raise StudyError(
            "--scheduler needs dask.distributed, which is not installed: pip install 'jaxquad[cluster]'"
        ) from None
    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise StudyError(f"--scheduler: no dask scheduler answered at {address!r} ({e})") from None
    try:
        _check_workers(client)
    except StudyError:
        client.close()
        raise
    return client


class ClusterError(RuntimeError):
    """Chunks that failed on the cluster (the others are stored; ``--resume`` reruns the rest)."""


def _versions() -> dict[str, str]:
    from jaxquad.storage import versions

    v = versions()
    return {k: v[k] for k in ("jaxquad", "jax", "jaxlib", "numpy")}


def _hardware() -> str:
    """What XLA compiles for: machine, CPU model and JAX device kind (results are bitwise those of
    a local run when they match the client's)."""
    import platform

    import jax

    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"{platform.machine()} {model} ({jax.devices()[0].device_kind})"


def _check_workers(client) -> None:
    """Workers must run the same jaxquad and JAX as the client, or results would silently differ."""
    address = client.scheduler.address
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
    except TimeoutError:
        raise StudyError(
            f"--scheduler: no worker joined the scheduler at {address!r} within {CONNECT_TIMEOUT_S} s; "
            f"start one with: dask worker {address} --nthreads 1"
        ) from None
    mine = _versions()
    try:
        found = client.run(_versions)
    except Exception as e:  # e.g. ModuleNotFoundError: jaxquad is not installed on a worker
        raise StudyError(f"--scheduler: a worker of {address!r} cannot run jaxquad ({e!r})") from None
    for worker, theirs in found.items():
        diff = {k: (mine[k], theirs.get(k)) for k in mine if theirs.get(k) != mine[k]}
        if diff:
            what = ", ".join(f"{k} {a} here, {b} there" for k, (a, b) in diff.items())
            raise StudyError(
                f"--scheduler: worker {worker} runs other versions ({what}); install the same ones"
            )


def describe(client) -> dict:
    """For the manifest: the scheduler and its workers."""
    info = client.scheduler_info()
    return {
        "scheduler": client.scheduler.address,
        "workers": sorted(info.get("workers", {})),
    }


def compute_chunk(
    study: Study, controller: str, rows: dict, indices: np.ndarray, chunk_size: int, lanes: int
) -> tuple[pd.DataFrame, dict, str]:
    """The task a worker runs: one chunk through :func:`jaxquad.sweep.run_chunk` on all its devices;
    returns the rows with the worker's versions and hardware, which the client checks and records.

    A worker process asks XLA for one CPU device per core it may use before its first JAX
    operation, as the CLI does, unless ``JAX_NUM_CPU_DEVICES`` was set when the worker started
    (several workers on one host: give each its share). It uses the compilation cache as the CLI
    does (:func:`jaxquad.sweep.use_compilation_cache`).
    """
    import jax

    from jaxquad import sweep

    if "JAX_NUM_CPU_DEVICES" not in os.environ:
        sweep.use_cpu_devices()
    sweep.use_compilation_cache()
    df = sweep.run_chunk(study, controller, rows, indices, chunk_size, jax.local_device_count(), lanes)
    return df, _versions(), _hardware()


def run_chunks(
    client,
    study: Study,
    design: dict[str, np.ndarray],
    chunks: list[np.ndarray],
    todo,
    chunk_size: int,
    lanes: int,
    info: dict,
) -> Iterator[tuple[str, int, pd.DataFrame]]:
    """Submit every (controller, chunk index) of ``todo``; yield (controller, index, rows) as each
    finishes, in completion order, recording the workers' hardware in ``info["hardware"]``.

    A chunk whose task failed on every attempt does not stop the others: they are all stored, then
    ClusterError lists the failed ones. A worker with other versions than the client's (one that
    joined after the check in :func:`connect`) is a failure too: its rows are not stored. Unfinished
    tasks are cancelled if the caller stops early."""
    from distributed import as_completed

    from jaxquad.sweep import design_rows

    tag = uuid.uuid4().hex[:8]
    futures = {}
    for c, i in todo:
        idx = chunks[i]
        fut = client.submit(
            compute_chunk,
            study,
            c,
            design_rows(design, idx),
            idx,
            chunk_size,
            lanes,
            key=f"jaxquad-{tag}-{c}-{i:06d}",
            retries=RETRIES,
            pure=False,
        )
        futures[fut] = (c, i)
    mine, hardware, failed = _versions(), set(info.get("hardware", [])), []
    try:
        for fut in as_completed(list(futures), loop=client.loop):
            c, i = futures.pop(fut)
            try:
                df, theirs, where = fut.result()
            except Exception as e:  # raised in the task on every attempt, or too many workers lost
                failed.append(f"chunk {i} of {c!r} ({e!r})")
                continue
            finally:
                fut.release()  # the worker may drop the result as soon as it is stored here
            if theirs != mine:
                failed.append(f"chunk {i} of {c!r} (computed with {theirs}, here {mine})")
                continue
            if where not in hardware:
                hardware.add(where)
                info["hardware"] = sorted(hardware)
            yield c, i, df
    finally:
        if futures:
            client.cancel(list(futures))
    if failed:
        raise ClusterError(
            f"{len(failed)} chunk(s) failed on the cluster: {'; '.join(failed[:5])}"
            f"{' ...' if len(failed) > 5 else ''}. The other chunks are stored: fix the cause and "
            "rerun with --resume."
        )
