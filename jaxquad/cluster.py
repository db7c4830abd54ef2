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
the same jaxquad, JAX and CPU family on the workers as on the client (the
client checks the versions before submitting anything).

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


def _versions() -> dict[str, str]:
    from jaxquad.storage import versions

    v = versions()
    return {k: v[k] for k in ("jaxquad", "jax", "jaxlib", "numpy")}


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
) -> pd.DataFrame:
    """The task a worker runs: one chunk through :func:`jaxquad.sweep.run_chunk` on all its devices.

    A worker process asks XLA for one CPU device per core before its first JAX operation, as the
    CLI does, unless ``JAX_NUM_CPU_DEVICES`` was set when the worker started.
    """
    import jax

    from jaxquad import sweep

    if "JAX_NUM_CPU_DEVICES" not in os.environ:
        sweep.use_cpu_devices()
    return sweep.run_chunk(study, controller, rows, indices, chunk_size, jax.local_device_count(), lanes)


def run_chunks(
    client,
    study: Study,
    design: dict[str, np.ndarray],
    chunks: list[np.ndarray],
    todo,
    chunk_size: int,
    lanes: int,
) -> Iterator[tuple[str, int, pd.DataFrame]]:
    """Submit every (controller, chunk index) of ``todo``; yield (controller, index, rows) as each
    finishes, in completion order. Unfinished tasks are cancelled if the caller stops early."""
    from distributed import as_completed

    tag = uuid.uuid4().hex[:8]
    futures = {}
    for c, i in todo:
        idx = chunks[i]
        fut = client.submit(
            compute_chunk,
            study,
            c,
            {k: v[idx] for k, v in design.items()},
            idx,
            chunk_size,
            lanes,
            key=f"jaxquad-{tag}-{c}-{i:06d}",
            retries=RETRIES,
            pure=False,
        )
        futures[fut] = (c, i)
    try:
        for fut in as_completed(list(futures), loop=client.loop):
            c, i = futures.pop(fut)
            try:
                df = fut.result()
            except Exception as e:  # raised in the task on every attempt, or too many workers lost
                raise RuntimeError(
                    f"chunk {i} of {c!r} failed on the cluster ({e!r}); the finished chunks are kept: "
                    "fix the cause and rerun with --resume"
                ) from e
            fut.release()  # the worker may drop the result as soon as it is stored here
            yield c, i, df
    finally:
        if futures:
            client.cancel(list(futures))
