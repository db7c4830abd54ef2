"""One chunk of a sweep: samples through one controller, block by block, in one compiled program.

A chunk of at most ``chunk_size`` samples runs in steps of one block of ``lanes`` samples per
device (the last padded with copies of its last sample, dropped afterwards), so every step of a
controller has the same shapes and compiles once, whatever the sample count. Sample i runs in lane
i % lanes of its block (a chunk that starts inside a block is padded in front too), since a
block's lanes do not all round alike. The program is
``jit(lax.map(vmap(simulate + certificate)))`` over blocks, the blocks sharded over the local
devices (``jax.shard_map``); a step is its one-block-per-device call, and the chunk queues all
its steps before it awaits the first, so the caller can count finished blocks. Every block runs
the same program and a sample the same lane, so a sample's result does not depend on the chunk
size or the device count, bit for bit (tests/test_sweep.py).

The certificate of a controller that every sample shares (none of its options sampled, its model
not following the plant: :func:`jaxquad.study.parameters.controller_varies`) takes that controller
unbatched: its 27 feedback gains, each a condensing and a solve, then cost once per block instead
of once per sample, and only the plant's part runs per lane, a fraction of the batched
certificate's time (``benchmarks/bench_certificate.py`` times both cases). The gains round as an
unbatched computation does, so a float32 spectral radius moves by up to 4e-3 relative against the
batched gains (float64: 3e-12); either is float32's answer to an eigenvalue that is sensitive to
rounding in K (both within 3e-3 of float64 on paper-inertia's 1,024 samples).

Why a fixed block width: XLA's CPU kernels round differently for different batch widths (in
float32, widths 8 and 16 agree bit for bit, 32 and 64 differ from them in the last bits).
On a CPU blocks wider than 64 lanes gain little speed (``benchmarks/bench_sweep.py --lanes``;
docs/performance.md) and pad small sweeps more; changing
``lanes`` changes results in the last bits, so it is one of a run's settings. 64 suits CPUs; a GPU
wants thousands of lanes per block.

A chunk is a pure function of its :class:`ChunkTask`, here or on a cluster worker.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pandas as pd
from jax.sharding import Mesh, PartitionSpec

from jaxquad._arrays import host_arrays
from jaxquad.certificate import mpc_certificate, no_certificate
from jaxquad.controllers import MPC
from jaxquad.simulate import simulate
from jaxquad.study.columns import flatten
from jaxquad.study.parameters import LoopInputs, controller_varies
from jaxquad.study.spec import Study
from jaxquad.sweep.inputs import loop_inputs
from jaxquad.sweep.runtime import COMPILER_OPTIONS, precision

#: Samples per vmapped block, the default (module docstring).
LANES = 64
#: Samples per chunk, the default. A chunk's host work (its inputs, its rows and parquet file, its
#: journal line) is mostly per chunk, not per sample, and takes cores the devices would use: 1,024
#: spends much less of it per sample-step than 256 (``benchmarks/bench_sweep.py --chunk-size``).
#: The results do not depend on it.
DEFAULT_CHUNK_SIZE = 1024


@dataclasses.dataclass(frozen=True)
class ChunkTask:
    """Chunk ``index`` of ``controller``: samples ``samples`` with their design ``rows``.

    ``chunk_size`` (the run's: how many devices share a chunk's steps) and ``lanes`` fix the program's
    shapes.
    Everything a worker needs, in a few kB: a task never depends on another worker's data.
    """

    study: Study
    controller: str
    index: int
    samples: np.ndarray
    rows: dict[str, np.ndarray]
    chunk_size: int
    lanes: int = LANES


def chunk_devices(chunk_size: int, devices: int, lanes: int = LANES) -> int:
    """Devices a chunk is sharded over: no more than it has blocks, so small chunks are not padded."""
    return max(1, min(devices, -(-chunk_size // lanes)))


def _block(inputs: LoopInputs, with_trajectory: bool, shared_controller: bool):
    """One block's results. The certificate of a controller that every sample shares is worked out
    from the block's first lane's copy, unbatched: its feedback gains (27 condensings and solves)
    then cost once per block instead of once per sample; only the plant's part is per lane."""
    res = jax.vmap(simulate)(inputs.controller, inputs.scenario, inputs.plant)
    ctrl = inputs.controller
    if isinstance(ctrl, MPC):
        if shared_controller:
            ctrl = jax.tree_util.tree_map(lambda v: v[0], ctrl)
        cert = jax.vmap(mpc_certificate, in_axes=(None if shared_controller else 0, 0))(
            ctrl, inputs.plant.inertia
        )
    else:
        cert = jax.vmap(lambda j: no_certificate(j.dtype))(inputs.plant.inertia)
    return res.metrics, cert, (res.trajectory if with_trajectory else None)


@functools.partial(
    jax.jit,
    static_argnames=("with_trajectory", "devices", "lanes", "shared_controller"),
    compiler_options=COMPILER_OPTIONS,
)
def chunk_program(
    inputs: LoopInputs,
    *,
    with_trajectory: bool = False,
    devices: int = 1,
    lanes: int = LANES,
    shared_controller: bool = False,
):
    """``(metrics, certificate, trajectory or None)`` of every sample of ``inputs`` (leading axis a
    multiple of ``lanes * devices``), as ``lax.map`` over blocks of ``lanes`` sharded over the first
    ``devices`` local devices. Compiled once per controller structure (MPC, AFMPC and DO-AFMPC share
    one), chunk shape and settings. ``shared_controller``: every lane's certificate takes the
    block's first controller (module docstring); a study whose MPC controllers differ in it
    compiles both programs."""

    def blocks(batch):
        shaped = jax.tree_util.tree_map(lambda v: v.reshape((-1, lanes, *v.shape[1:])), batch)
        out = jax.lax.map(lambda block: _block(block, with_trajectory, shared_controller), shaped)
        return jax.tree_util.tree_map(lambda v: v.reshape((-1, *v.shape[2:])), out)

    if devices == 1:
        return blocks(inputs)
    mesh = Mesh(np.array(jax.local_devices()[:devices]), ("samples",))
    spec = PartitionSpec("samples")
    # No collectives: each device maps its own blocks. Constants created inside the loop (a scan's
    # initial carry) are device-invariant, which check_vma would reject.
    return jax.shard_map(blocks, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(inputs)


def padded(samples: np.ndarray, size: int, offset: int = 0) -> np.ndarray:
    """Positions 0..len-1 of ``samples`` after ``offset`` copies of the first, then the last repeated
    up to ``size``."""
    n = len(samples)
    return np.concatenate([np.zeros(offset, np.int64), np.arange(n), np.full(size - offset - n, n - 1)])


def _on_host(tree):
    """``tree`` with its leaves as numpy arrays, but for weak-typed ones (whose type the program
    depends on). jit splits a device array over the devices with a slicing program compiled for
    each leaf shape, and a host array by copying each device's part, with nothing to compile. The
    same values, the same program."""
    host = lambda v: np.asarray(v) if isinstance(v, jax.Array) and not v.weak_type else v  # noqa: E731
    return jax.tree_util.tree_map(host, tree)


@dataclasses.dataclass(frozen=True)
class StartedChunk:
    """A chunk whose steps are dispatched (:func:`start_chunk`); :meth:`rows` awaits them."""

    task: ChunkTask
    running: list  # each step's (metrics, certificate), JAX arrays still being computed
    offset: int  # the lanes of padding in front of the chunk's first sample
    step: int  # samples per step

    def rows(self, on_block=None) -> pd.DataFrame:
        """The chunk's results rows, its steps awaited in order: ``on_block(k)`` hears of each finished
        step with its ``k`` real samples."""
        task, n, offset, step = self.task, len(self.task.samples), self.offset, self.step
        done = []
        for i, out in enumerate(self.running):
            done.append(flatten(*jax.device_get(out)))
            if on_block is not None:  # the step's real samples
                on_block(min((i + 1) * step, offset + n) - max(i * step, offset))
        cols = {k: np.concatenate([d[k] for d in done])[offset : offset + n] for k in done[0]}
        return pd.DataFrame(
            {
                "controller": task.controller,
                "controller_type": task.study.controller(task.controller).type,
                "sample": np.asarray(task.samples, np.int64),
                **task.rows,
                **cols,
            }
        )


def start_chunk(task: ChunkTask, devices: int = 1) -> StartedChunk:
    """Dispatch every step of one chunk, sharded over ``devices`` local devices, without awaiting
    them (the first call of a program traces and compiles it first).

    The chunk runs as steps of one block per device, each the same compiled program (a sample's
    numbers depend on its block alone, never on the chunk size). Steps holding only padding are not
    run.
    """
    study, n = task.study, len(task.samples)
    devices = chunk_devices(task.chunk_size, devices, task.lanes)
    step = task.lanes * devices
    # Sample i runs in lane i % lanes of its block whatever the chunk size: a chunk that starts
    # inside a block is padded in front. A lane's last bits can differ from another's (XLA's
    # vectorised loops do not treat all lanes alike: were every chunk to begin at lane 0, 23 of 200
    # PID samples would differ between chunks of 64 and of 100), so a sample's lane is part of its
    # result.
    offset = int(task.samples[0]) % task.lanes if n else 0
    pad = padded(task.samples, -(-(offset + n) // step) * step, offset)
    rows = {k: v[pad] for k, v in task.rows.items()}
    samples = np.asarray(task.samples)[pad]
    shared = not controller_varies(study, task.controller)
    # Full float32 products on GPUs too (their default may be TF32); no effect on CPU.
    with precision(study.precision), jax.default_matmul_precision("highest"):
        # The whole chunk's inputs at once, each step a slice of them: every value is formed per
        # sample, so the same values as built step by step, at a fraction of the host time that a
        # host call per step takes. Host arrays (numpy, but for weak-typed leaves): jit copies them to
        # the devices.
        with host_arrays():
            inputs = _on_host(loop_inputs(study, task.controller, rows, samples))
        running = []
        for start in range(0, len(pad), step):
            part = jax.tree_util.tree_map(lambda v: v[start : start + step], inputs)  # noqa: B023
            running.append(
                chunk_program(part, devices=devices, lanes=task.lanes, shared_controller=shared)[:2]
            )
    return StartedChunk(task, running, offset, step)


def run_chunk(task: ChunkTask, devices: int = 1, on_block=None) -> pd.DataFrame:
    """The results rows of one chunk, sharded over ``devices`` local devices: :func:`start_chunk`,
    then its steps awaited in order (``on_block(k)``: :meth:`StartedChunk.rows`), so progress moves
    per block."""
    return start_chunk(task, devices).rows(on_block)
