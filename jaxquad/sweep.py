"""The sweep engine: a study's samples through every controller, vmapped, chunked, resumable.

For each controller, samples 0..n-1 run in chunks of ``chunk_size``; the last
chunk is padded (with copies of its last sample, then dropped) so every chunk
has the same shapes and each controller compiles once, whatever n is. A chunk
is the pure ``jax.jit(jax.vmap(simulate + certificate))`` over per-sample
controller, scenario and plant pytrees stacked along axis 0; static fields
(steps, Np_max, Nc, ...) are the study's and identical across the batch.

Reproducibility: the design is drawn up front from the seed
(:mod:`jaxquad.sampling`), sample i's sensor-noise key is
``fold_in(PRNGKey(seed), i)``, and every chunk is a pure function of its
samples, so results do not depend on the order chunks run in, on resuming, or
on the number of devices.

Devices: a chunk's LANES-wide blocks are sharded over the local JAX devices
(``jax.shard_map``); each device runs whole blocks, so every sample is computed
by the same compiled block program wherever it runs, and results are bitwise
identical for 1, 2 or more devices (tests/test_sweep.py). On CPU, XLA runs one
closed loop's small kernels on about one core, so the CLI asks for one CPU
device per core (``jax_num_cpu_devices``, see :func:`use_cpu_devices`) and both
cores of a 2-core machine stay busy.

Cluster: with ``scheduler=`` the same chunks run as tasks on a dask.distributed
cluster (:mod:`jaxquad.cluster`); this process still draws the design and
writes every file, so storage, resume and results are those of a local run.

Host side: numpy and pandas live here and in storage/summary, never below.
"""

from __future__ import annotations

import contextlib
import math
import os
import statistics
import time
from pathlib import Path

import numpy as np
import pandas as pd

from jaxquad.sampling import draw_design
from jaxquad.storage import RunDir, study_bytes, write_csv_atomic, write_parquet_atomic
from jaxquad.study import NOMINAL_INERTIA, Study, StudyError, load_study
from jaxquad.summary import summarise

AXES = ("roll", "pitch", "yaw")
DEFAULT_CHUNK_SIZE = 256
#: Counts traces of the chunk function (a test checks one per controller).
TRACE_COUNT = {"n": 0}


# ---------------------------------------------------------------------------
# Per-sample inputs, built for a batch of indices (a single run is a batch of one).


def _dtype(study: Study):
    return np.float64 if study.precision == "float64" else np.float32


def _limits(study: Study):
    from jaxquad.runner import make_limits

    return make_limits(study.scenario.limits, _dtype(study))


def _noisy(study: Study) -> bool:
    names = study.uncertain_dict
    sampled = "noise_angle_std" in names or "noise_rate_std" in names
    return sampled or any(v > 0 for v in study.scenario.noise_std)


def design_rows(design: dict[str, np.ndarray], indices: np.ndarray) -> dict[str, np.ndarray]:
    """The rows ``indices`` of a design (what one chunk needs of it)."""
    return {k: v[indices] for k, v in design.items()}


def build_inputs(
    study: Study,
    controller: str,
    design: dict[str, np.ndarray],
    indices: np.ndarray,
    *,
    keys_for: np.ndarray | None = None,
):
    """(controller, scenario, plant) pytrees with a leading batch axis, for rows ``indices`` of
    ``design``. Sample i's noise key is ``fold_in(PRNGKey(seed), i)`` with i from ``keys_for``
    (default ``indices``: the design is the whole study's)."""
    import jax
    import jax.numpy as jnp

    from jaxquad.scenario import Scenario, Sinusoid, constant, paper_reference
    from jaxquad.simulate import DEFAULT_YAW_ERROR_BOUND, Plant
    from jaxquad.study import build_controller

    dtype = _dtype(study)
    sc = study.scenario
    n = len(indices)
    rows = design_rows(design, indices)

    def col(name, default):
        return rows[name] if name in rows else np.full(n, default, float)

    inertia = np.stack([col(f"inertia_{a}", NOMINAL_INERTIA[i]) for i, a in enumerate("xyz")], axis=1)
    x0 = np.tile(np.asarray(sc.x0, float), (n, 1))
    for i, a in zip((0, 2, 4), AXES, strict=True):
        x0[:, i] = col(f"x0_{a}", sc.x0[i])
    noise = np.tile(np.asarray(sc.noise_std, float), (n, 1))
    if "noise_angle_std" in rows:
        noise[:, [0, 2, 4]] = rows["noise_angle_std"][:, None]
    if "noise_rate_std" in rows:
        noise[:, [1, 3, 5]] = rows["noise_rate_std"][:, None]
    amp = col("disturbance_amplitude", sc.disturbance_amplitude)
    freq = col("disturbance_frequency_hz", sc.disturbance_frequency_hz)
    phase = col("disturbance_phase", sc.disturbance_phase)

    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    ref = paper_reference(sc.dt, dtype) if sc.reference == "tracking" else constant(0.0, dtype)
    ref = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n, *v.shape)), ref)
    three = lambda v: np.repeat(v[:, None], 3, axis=1)  # noqa: E731
    disturbance = Sinusoid(
        offset=f(np.zeros((n, 3))),
        amplitude=f(three(amp)),
        omega=f(three(2 * np.pi * freq)),
        phase=f(three(phase)),
    )
    base_key = jax.random.PRNGKey(study.sampler.seed)
    numbers = indices if keys_for is None else keys_for
    keys = jax.vmap(lambda i: jax.random.fold_in(base_key, i))(jnp.asarray(numbers, jnp.uint32))
    scenario = Scenario(
        reference=ref,
        disturbance=disturbance,
        x0=f(x0),
        dt=f(np.full(n, sc.dt)),
        noise_std=f(noise),
        noise_key=keys,
        steps=sc.steps,
        noisy=_noisy(study),
    )
    plant = Plant(
        inertia=f(inertia),
        attitude_bound=f(np.full(n, sc.attitude_bound)),
        yaw_error_bound=f(np.full(n, DEFAULT_YAW_ERROR_BOUND)),
        substeps=sc.substeps,
    )

    spec = study.controller(controller)
    prefix = f"{controller}."
    sampled = {k[len(prefix) :]: v for k, v in rows.items() if k.startswith(prefix)}
    limits = _limits(study)
    if spec.model == "sampled":
        sampled["inertia"] = inertia
    if sampled:
        ctrls = [
            build_controller(
                spec,
                dtype=dtype,
                limits=limits,
                dt=sc.dt,
                **{k: (tuple(v[j]) if np.ndim(v) > 1 else float(v[j])) for k, v in sampled.items()},
            )
            for j in range(n)
        ]
        ctrl = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *ctrls)
    else:
        one = build_controller(spec, dtype=dtype, limits=limits, dt=sc.dt)
        ctrl = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (n, *jnp.shape(v))), one)
    return ctrl, scenario, plant


# ---------------------------------------------------------------------------
# The pure batch function, jitted once per (treedef, chunk size).


def _one(ctrl, scen, plant, *, with_trajectory: bool):
    from jaxquad.certificate import mpc_certificate, no_certificate
    from jaxquad.controllers.mpc import MPC
    from jaxquad.simulate import simulate

    res = simulate(ctrl, scen, plant)
    if isinstance(ctrl, MPC):
        cert = mpc_certificate(ctrl, plant.inertia)
    else:
        cert = no_certificate(plant.inertia.dtype)
    return res.metrics, cert, (res.trajectory if with_trajectory else None)


_JITTED: dict = {}
#: Samples per vmapped block. XLA's CPU kernels round differently for
#: different batch widths (measured in float32: widths 8 and 16 agree bit for
#: bit, 32 and 64 differ from them in the last bits), so a chunk always runs
#: as ``lax.map`` over blocks of this fixed width; results are then bitwise
#: identical whatever the chunk size (tests/test_sweep.py). Wider blocks run
#: faster (measured: 64 lanes ~0.65x the throughput of one 256-wide vmap),
#: but pad small sweeps more; changing LANES changes results in the last bits.
#: The default suits CPUs; a GPU wants thousands of lanes per block (``--lanes``,
#: recorded with the run's settings so a resumed sweep keeps it).
LANES = 64


def padded_size(chunk_size: int, devices: int = 1, lanes: int = LANES) -> int:
    """The batch a chunk of ``chunk_size`` samples actually runs: whole blocks of ``lanes``, a
    multiple of ``devices`` of them."""
    return -(-chunk_size // (lanes * devices)) * lanes * devices


def chunk_devices(chunk_size: int, devices: int, lanes: int = LANES) -> int:
    """Devices a chunk is sharded over: no more than it has blocks, so small chunks are not padded."""
    return max(1, min(devices, -(-chunk_size // lanes)))


def batch_function(with_trajectory: bool = False, devices: int = 1, lanes: int = LANES):
    """jit(lax.map(vmap(simulate + certificate))) over blocks of ``lanes`` samples, sharded over the
    first ``devices`` local devices; compiled once per controller pytree structure and chunk size.
    Inputs have a leading axis, a multiple of lanes * devices."""
    key = (with_trajectory, devices, lanes)
    if key not in _JITTED:
        import jax

        def traced(*args):
            TRACE_COUNT["n"] += 1
            return _one(*args, with_trajectory=with_trajectory)

        def batched(*args):
            blocks = jax.tree_util.tree_map(lambda v: v.reshape((-1, lanes, *v.shape[1:])), args)
            out = jax.lax.map(lambda b: jax.vmap(traced)(*b), blocks)
            return jax.tree_util.tree_map(lambda v: v.reshape((-1, *v.shape[2:])), out)

        fn = batched
        if devices > 1:
            from jax.sharding import Mesh, PartitionSpec

            mesh = Mesh(np.array(jax.local_devices()[:devices]), ("samples",))
            spec = PartitionSpec("samples")
            # No collectives: each device maps its own blocks. Constants created inside the
            # loop (a scan's initial carry) are device-invariant, which check_vma would reject.
            fn = jax.shard_map(batched, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
        _JITTED[key] = jax.jit(fn)
    return _JITTED[key]


def _usable_cores() -> int:
    """Cores this process may run on (its CPU affinity, e.g. a container's or taskset's share)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def use_cpu_devices(n: int | None = None) -> int:
    """Ask XLA for ``n`` CPU devices (default: one per usable core) so a sweep keeps every core busy.

    Only possible before JAX runs its first operation in this process (a JAX rule); afterwards
    this leaves the devices as they are. Returns the number of local devices now in use.
    """
    import jax

    if n is not None and not 1 <= n <= 64:
        return jax.local_device_count()  # run_sweep's --devices check reports it
    try:
        jax.config.update("jax_num_cpu_devices", n or _usable_cores())
    except RuntimeError:  # backends already initialised: keep what there is
        pass
    return jax.local_device_count()


def use_compilation_cache() -> Path | None:
    """Keep compiled programs on disk (JAX's persistent compilation cache), so that running a study
    again, or another with the same controllers and sizes, skips XLA compilation (about 6 s per MPC
    controller's chunk function on CPU). Same program, same results: only compile time changes.

    The folder is ``$JAX_COMPILATION_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/jaxquad/xla``
    (default ``~/.cache/jaxquad/xla``); ``JAXQUAD_COMPILE_CACHE=0`` turns it off. JAX keys entries
    by program, compile options, JAX version and device, so a stale entry is never used. Returns
    the folder, or None when off or not writable (then everything compiles as usual).
    """
    import jax

    if os.environ.get("JAXQUAD_COMPILE_CACHE", "1").strip().lower() in ("0", "off", "false", "no"):
        return None  # (a JAX_COMPILATION_CACHE_DIR set by the user stays in force: JAX reads it)
    if jax.config.jax_compilation_cache_dir:  # JAX_COMPILATION_CACHE_DIR, or the caller's choice
        return Path(jax.config.jax_compilation_cache_dir)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = base / "jaxquad" / "xla"
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path


def _columns(metrics, cert) -> dict[str, np.ndarray]:
    import dataclasses

    out = {}
    for field in dataclasses.fields(metrics):
        v = np.asarray(getattr(metrics, field.name))
        if v.ndim == 2:
            stem, _, unit = field.name.rpartition("_")
            for i, a in enumerate(AXES):
                out[f"{stem}_{a}_{unit}"] = v[:, i]
        else:
            out[field.name] = v
    for field in dataclasses.fields(cert):
        out[f"cert_{field.name}"] = np.asarray(getattr(cert, field.name))
    return out


def run_chunk(
    study: Study,
    controller: str,
    rows: dict[str, np.ndarray],
    indices: np.ndarray,
    chunk_size: int,
    devices: int = 1,
    lanes: int = LANES,
) -> pd.DataFrame:
    """Rows of one chunk: samples ``indices`` (at most chunk_size) with their design ``rows``, padded
    to a whole number of blocks per device, and run. A pure function of its arguments, here or on a
    cluster worker (:mod:`jaxquad.cluster`)."""
    import jax

    jax.config.update("jax_enable_x64", study.precision == "float64")
    n = len(indices)
    devices = chunk_devices(chunk_size, devices, lanes)
    size = padded_size(chunk_size, devices, lanes)
    # Padding repeats the last sample (its design row and its noise key), and is dropped below.
    pad = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
    args = build_inputs(study, controller, rows, pad, keys_for=np.asarray(indices)[pad])
    # Full float32 products on GPUs too (their default may be TF32); no effect on CPU.
    with jax.default_matmul_precision("highest"):
        metrics, cert, _ = batch_function(devices=devices, lanes=lanes)(*args)
    cols = {k: v[:n] for k, v in _columns(metrics, cert).items()}
    df = pd.DataFrame(
        {
            "controller": controller,
            "controller_type": study.controller(controller).type,
            "sample": np.asarray(indices, np.int64),
            **rows,
            **cols,
        }
    )
    return df


# ---------------------------------------------------------------------------
# Executors.


@contextlib.contextmanager
def study_precision(study: Study):
    """``jax_enable_x64`` as the study's precision asks, restored afterwards: running a study must not
    change the caller's JAX configuration."""
    import jax

    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", study.precision == "float64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", before)


def _chunks(n: int, chunk_size: int) -> list[np.ndarray]:
    return [np.arange(s, min(s + chunk_size, n)) for s in range(0, n, chunk_size)]


def run_sweep(
    study: Study | str | Path,
    *,
    samples: int | None = None,
    seed: int | None = None,
    out: str | Path | None = None,
    chunk_size: int | None = None,
    resume: bool = False,
    controllers: list[str] | None = None,
    save_traces: int = 0,
    devices: int | None = None,
    scheduler: str | None = None,
    lanes: int = LANES,
    progress: bool = True,
) -> pd.DataFrame:
    """Run a study; return its results (one row per (controller, sample)).

    Args:
        study: a study file, or a validated :class:`~jaxquad.study.Study`.
        samples, seed: override the study's sampler.samples / sampler.seed.
        out: run folder; default ``runs/<study name>``.
        chunk_size: samples per compiled batch (bounds memory; results do not depend on it); default
            256, or ``lanes`` if that is more. Each chunk is padded to whole blocks of ``lanes``.
        resume: continue the sweep already in ``out`` (same study and settings).
        controllers: run only these of the study's controllers.
        save_traces: keep the time series of this many samples per controller (the worst by RMSE norm,
            diverged first) in ``traces.parquet``.
        devices: local JAX devices each chunk is sharded over (default all; results do not depend
            on it). On CPU there is one device unless :func:`use_cpu_devices` ran first, which the
            CLI does. Not used with ``scheduler``: each worker shards over all of its own devices.
        scheduler: address of a ``dask.distributed`` scheduler (``tcp://HOST:PORT``); the chunks run
            as tasks on its workers and are stored here as they finish (:mod:`jaxquad.cluster`).
            Results are those of a local run.
        lanes: samples per vmapped block (default 64, right for CPUs; thousands on a GPU). Results
            do not depend on the chunk size or device count, but do, in the last bits, on this.
        progress: show a rich progress bar.

    Raises:
        StudyError (or ResumeError): bad study or settings; nothing is written.
    """
    path = None
    if not isinstance(study, Study):
        path = Path(study)
        study = load_study(path)
    study = study.with_overrides(samples=samples, seed=seed, controllers=controllers)
    from jaxquad.study import _check_int

    _check_int("--lanes", lanes, 1, 65536)
    # Chunks are padded to whole blocks: by default a chunk is at least one block.
    chunk_size = max(DEFAULT_CHUNK_SIZE, lanes) if chunk_size is None else chunk_size
    _check_int("--chunk-size", chunk_size, 1, 1_000_000)
    _check_int("--save-traces", save_traces, 0, study.sampler.samples)

    import jax

    available = jax.local_device_count()
    if scheduler is not None and devices is not None:
        raise StudyError(
            "--devices: applies to a local sweep; with --scheduler each worker uses all of its own "
            "devices (set JAX_NUM_CPU_DEVICES when starting a worker to choose)"
        )
    devices = available if devices is None else _check_int("--devices", devices, 1, available)
    out = Path(out) if out is not None else Path("runs") / study.name
    design = draw_design(study)
    n = study.sampler.samples
    chunk_size = min(chunk_size, n)
    chunks = _chunks(n, chunk_size)
    names = list(study.controller_names)
    settings = {
        "study_sha256": study.digest(),
        "samples": n,
        "seed": study.sampler.seed,
        "chunk_size": chunk_size,
        "controllers": names,
        "precision": study.precision,
        "lanes": lanes,
    }
    run = RunDir(out, settings)
    with contextlib.ExitStack() as stack:
        client = None
        if scheduler is not None:
            from jaxquad import cluster

            client = cluster.connect(scheduler)  # before anything is written: a bad address exits 2
            stack.callback(client.close)
        run.open(study_bytes(study, path), resume=resume)
        return _execute(study, design, run, chunks, client, stack, devices, lanes, save_traces, progress)


def _execute(study, design, run, chunks, client, stack, devices, lanes, save_traces, progress):
    """run_sweep's loop over the missing chunks, here or on the cluster, then the consolidated files."""
    import jax

    names = list(study.controller_names)
    n, chunk_size, out = study.sampler.samples, run.settings["chunk_size"], run.out
    status = "interrupted"
    stack.callback(lambda: run.finish(status))  # runs before the client closes (LIFO)
    run.manifest["settings_info"] = {
        "devices": devices,
        "device_kind": jax.local_devices()[0].device_kind,
        "study_name": study.name,
    }
    todo = [(c, i) for c in names for i in range(len(chunks)) if not run.done(c, i)]
    if client is None:
        finished = (
            (c, i, run_chunk(study, c, design_rows(design, chunks[i]), chunks[i], chunk_size, devices, lanes))
            for c, i in todo
        )
    else:
        from jaxquad import cluster

        info = run.manifest["settings_info"]
        info.update(devices=None, device_kind=None, cluster=cluster.describe(client))
        finished = cluster.run_chunks(client, study, design, chunks, todo, chunk_size, lanes, info["cluster"])
        stack.callback(finished.close)  # cancels what is still queued on the cluster
    with study_precision(study):
        total = len(names) * n
        done = total - sum(len(chunks[i]) for _, i in todo)
        with _progress(progress, total=total, done=done, label=study.name) as bar:
            for c, i, rows in finished:
                run.write_chunk(c, i, rows)
                bar(len(chunks[i]))
        results = run.read_chunks(names, len(chunks))
        results = results.sort_values(["controller", "sample"], kind="stable").reset_index(drop=True)
        write_parquet_atomic(results, out / "results.parquet")
        write_csv_atomic(summarise(results), out / "summary.csv")
        if study.timing.enabled:
            write_csv_atomic(time_per_step(study), out / "timing.csv")
        if save_traces:
            kept = traces(study, design, results, save_traces, chunk_size, lanes)
            write_parquet_atomic(kept, out / "traces.parquet")
        status = "complete"
        results.attrs["out"] = str(out)
        return results


class _progress:
    """A rich progress bar with samples/s and ETA (a no-op when disabled)."""

    def __init__(self, enabled: bool, *, total: int, done: int, label: str):
        self.enabled, self.total, self.done, self.label = enabled, total, done, label

    def __enter__(self):
        if not self.enabled:
            return lambda k: None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskProgressColumn,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        speed = TextColumn("{task.fields[speed]}")
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            speed,
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
        )
        self.bar.__enter__()
        self.task = self.bar.add_task(self.label, total=self.total, completed=self.done, speed="")
        self.t0, self.start = time.perf_counter(), self.done

        def advance(k):
            self.done += k
            rate = (self.done - self.start) / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.update(self.task, advance=k, speed=f"{rate:,.0f} samples/s")

        return advance

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False


# ---------------------------------------------------------------------------
# Compute time per control step (Table 6) and saved traces.


def time_per_step(study: Study) -> pd.DataFrame:
    """Median wall time per control step of one unbatched, jitted closed loop per controller
    (sample 0's design replaced by the nominal plant and scenario), measured here, never assumed."""
    import jax

    from jaxquad.simulate import simulate

    jax.config.update("jax_enable_x64", study.precision == "float64")
    rows = []
    nominal = {}
    for c in study.controller_names:
        batch = build_inputs(study, c, nominal, np.zeros(1, int))
        ctrl, scen, plant = jax.tree_util.tree_map(lambda v: v[0], batch)
        fn = jax.jit(simulate)
        t0 = time.perf_counter()
        compiled = fn.lower(ctrl, scen, plant).compile()
        compile_s = time.perf_counter() - t0
        runs = []
        for _ in range(study.timing.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(ctrl, scen, plant).metrics.rmse_rad)
            runs.append(time.perf_counter() - t0)
        med = statistics.median(runs)
        rows.append(
            {
                "controller": c,
                "controller_type": study.controller(c).type,
                "steps": scen.steps,
                "repeats": study.timing.repeats,
                "compile_s": compile_s,
                "median_run_s": med,
                "us_per_step": med / scen.steps * 1e6,
                "precision": study.precision,
            }
        )
    return pd.DataFrame(rows)


def traces(
    study: Study, design, results: pd.DataFrame, count: int, chunk_size: int, lanes: int = LANES
) -> pd.DataFrame:
    """Time series of the ``count`` worst samples per controller, rerun through a padded chunk."""
    import jax

    frames = []
    for c, g in results.groupby("controller", sort=False):
        norm = np.sqrt(sum(g[f"rmse_{a}_rad"].to_numpy(float) ** 2 for a in AXES))
        order = np.lexsort((-np.nan_to_num(norm, nan=np.inf), ~g["diverged"].to_numpy(bool)))
        picked = np.sort(g["sample"].to_numpy()[order[:count]])
        size = padded_size(max(chunk_size, len(picked)), 1, lanes)
        padded = np.concatenate([picked, np.full(size - len(picked), picked[-1])])
        fn = batch_function(with_trajectory=True, lanes=lanes)
        with jax.default_matmul_precision("highest"):  # as run_chunk
            _, _, traj = fn(*build_inputs(study, c, design, padded))
        for j, s in enumerate(picked):
            t = np.asarray(traj.t[j])
            x = np.asarray(traj.x[j])
            r = np.asarray(traj.reference[j])
            u = np.vstack([np.asarray(traj.u[j]), np.full((1, 3), np.nan)])
            cols = {
                "controller": c,
                "sample": int(s),
                "k": np.arange(len(t)),
                "t_s": t,
                "valid": np.asarray(traj.valid[j]),
            }
            for i, a in enumerate(AXES):
                cols[f"{a}_rad"] = x[:, 2 * i]
                cols[f"{a}_rate_rad_s"] = x[:, 2 * i + 1]
                cols[f"ref_{a}_rad"] = r[:, i]
                cols[f"u_{a}_nm"] = u[:, i]
            frames.append(pd.DataFrame(cols))
    return pd.concat(frames, ignore_index=True)


def sample_count(n: int, chunk_size: int) -> int:
    return math.ceil(n / chunk_size)
