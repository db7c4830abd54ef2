"""``jaxquad sweep --scheduler``: a dask LocalCluster (two worker processes on loopback) against the
local run, bit for bit; one compilation per controller per worker; a worker killed mid-sweep; a
killed client resumed on the cluster; bad options exit 2 and write nothing."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pandas as pd
import pytest
from distributed import Client, LocalCluster
from test_sweep import sweep, write_study
from typer.testing import CliRunner

from jaxquad.cli import app
from jaxquad.sweep import cluster as jq_cluster

pytestmark = pytest.mark.slow


def local_cluster():
    # Processes, not threads: each worker has its own JAX runtime and jit cache, as on a real cluster.
    # One CPU device each, as this process has: the same programs, so the workers find them in the
    # compilation cache the test run shares (a worker with other devices compiles for itself).
    return LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        # Any free port: the default one may be another cluster's on this machine, which dask answers
        # with a warning and a socket left to the garbage collector.
        dashboard_address=":0",
        env={"JAX_NUM_CPU_DEVICES": "1"},
    )


def count_traces(client) -> None:
    """On every worker, count JAX's traces of the chunk program (its own compile events)."""

    def register():
        import builtins
        import collections

        import jax

        counts = builtins._jaxquad_traces = collections.Counter()

        def listener(event, duration, **kw):
            if event == "/jax/core/compile/jaxpr_trace_duration":
                counts[kw.get("fun_name")] += 1

        jax.monitoring.register_event_duration_secs_listener(listener)

    client.run(register)


def trace_counts(client) -> list[int]:
    return sorted(client.run(lambda: __import__("builtins")._jaxquad_traces["chunk_program"]).values())


def test_a_local_cluster_gives_the_results_of_a_local_run_bit_for_bit(tmp_path):
    path = write_study(tmp_path, samples=100)
    # The local run first: the workers then take its programs from the test run's compilation cache.
    # Chunks of 32, each one padded block of the default 64 lanes: the programs tests/test_sweep.py
    # compiles for this study, not programs of their own (~20 s of compile for the MPC family's).
    local = sweep(path, tmp_path / "local", chunk_size=32)
    with local_cluster() as cl, Client(cl) as client:
        count_traces(client)
        remote = sweep(path, tmp_path / "remote", chunk_size=32, devices=None, scheduler=cl.scheduler_address)
        # Two controllers, four chunks each: every worker traced each controller it ran at most once.
        counts = trace_counts(client)
        assert sum(counts) >= 2 and max(counts) <= 2
        workers = sorted(client.scheduler_info()["workers"])
    pd.testing.assert_frame_equal(remote, local, check_exact=True)
    on_disk = pd.read_parquet(tmp_path / "remote" / "results.parquet")
    pd.testing.assert_frame_equal(on_disk, local, check_exact=True)
    manifest = json.loads((tmp_path / "remote" / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    cluster = manifest["sessions"][-1]
    assert cluster["executor"] == "cluster" and cluster["host"]
    assert cluster["scheduler"] == cl.scheduler_address and cluster["workers"] == workers
    assert len(cluster["hardware"]) == 1 and "cpu" in cluster["hardware"][0]
    assert sorted(p.name for p in (tmp_path / "remote" / "chunks").iterdir()) == sorted(
        f"{c}-{i:06d}.parquet" for c in ("do-afmpc", "pid") for i in range(4)
    )


def test_a_worker_killed_mid_sweep_loses_nothing(tmp_path):
    path = write_study(tmp_path, samples=320)  # 20 chunks: both workers stay busy long after the first
    out = tmp_path / "remote"
    kw = {"chunk_size": 16, "controllers": ["do-afmpc"]}  # one padded block of 64 lanes per chunk
    local = sweep(path, tmp_path / "local", **kw)  # first: the workers take its program from the cache
    with local_cluster() as cl, Client(cl) as client:
        result, errors = {}, []

        def run():
            try:
                result["df"] = sweep(path, out, devices=None, scheduler=cl.scheduler_address, **kw)
            except BaseException as e:  # reported below
                errors.append(e)

        thread = threading.Thread(target=run)
        thread.start()
        # Once a chunk is stored, kill -9 a worker while it is computing another one.
        deadline, victim = time.time() + 180, None
        while time.time() < deadline and victim is None and thread.is_alive():
            if list((out / "chunks").glob("*.parquet")) if (out / "chunks").exists() else []:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    victim = busy[0]
            time.sleep(0.02)
        assert not errors, errors
        assert victim is not None, "no worker was busy after the first chunk"
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        thread.join(300)
        assert not thread.is_alive() and not errors, errors
        # The scheduler saw the worker go with at least one chunk in progress, and ran it elsewhere.
        removed = [e for _, e in client.get_events(victim) if e.get("action") == "remove-worker"]
        assert removed and removed[0]["processing-tasks"]
    pd.testing.assert_frame_equal(result["df"], local, check_exact=True)
    assert len(list((out / "chunks").glob("*.parquet"))) == 20
    hardware = json.loads((out / "manifest.json").read_text())["sessions"][-1]["hardware"]
    assert len(hardware) == 1  # both workers on this machine


def test_a_killed_client_resumes_on_the_cluster(tmp_path):
    path = write_study(tmp_path, samples=192)  # 12 chunks
    out = tmp_path / "remote"
    args = [
        "--chunk-size",
        "16",
        "--controllers",
        "do-afmpc",
        "--no-progress",
        "--no-report",
    ]
    local = sweep(path, tmp_path / "local", chunk_size=16, controllers=["do-afmpc"])  # first: see above
    with local_cluster() as cl:
        cmd = [sys.executable, "-m", "jaxquad.cli", "sweep", str(path), "--out", str(out), *args]
        proc = subprocess.Popen([*cmd, "--scheduler", cl.scheduler_address])
        deadline = time.time() + 180
        while time.time() < deadline and not list((out / "chunks").glob("*.parquet")):
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.parquet")}
        assert 1 <= len(kept) < 12 and not (out / "results.parquet").exists()
        # Everything but where it runs comes from the run folder.
        resumed = CliRunner().invoke(
            app, ["resume", str(out), "--no-progress", "--no-report", "--scheduler", cl.scheduler_address]
        )
        assert resumed.exit_code == 0, resumed.output
    # Finished chunks were kept, not recomputed.
    assert all((out / "chunks" / name).stat().st_mtime_ns == t for name, t in kept.items())
    pd.testing.assert_frame_equal(pd.read_parquet(out / "results.parquet"), local, check_exact=True)
    assert len(json.loads((out / "manifest.json").read_text())["sessions"]) == 2


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--scheduler", "127.0.0.1:8786"], "--scheduler: '127.0.0.1:8786' is not a scheduler address"),
        (["--scheduler", "tcp://127.0.0.1:9"], "--scheduler: no dask scheduler answered"),
        (["--scheduler", "tcp://127.0.0.1:9", "--devices", "1"], "--devices: applies to a local sweep"),
    ],
)
def test_bad_scheduler_options_exit_2_and_write_nothing(tmp_path, monkeypatch, options, message):
    monkeypatch.setattr(jq_cluster, "CONNECT_TIMEOUT_S", 1)
    path = write_study(tmp_path, samples=4)
    out = tmp_path / "never"
    result = CliRunner().invoke(app, ["sweep", str(path), "--out", str(out), "--no-progress", *options])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    assert not out.exists()


def test_a_chunk_that_fails_on_every_attempt_stops_the_sweep_and_keeps_the_others(tmp_path, monkeypatch):
    path = write_study(tmp_path, samples=64)
    out = tmp_path / "remote"
    real, attempts = jq_cluster.run_chunk, []

    def flaky(task, devices):
        if task.samples[0] == 32:
            attempts.append(1)
            raise ValueError("broken worker library")
        return real(task, devices)

    monkeypatch.setattr(jq_cluster, "run_chunk", flaky)
    # Threads in this process, so the patched function is the one the workers call.
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cl:
        with pytest.raises(
            jq_cluster.ClusterError, match="1 chunk.*chunk 2 of 'pid'.*broken worker.*resume the sweep"
        ):
            sweep(path, out, chunk_size=16, devices=None, scheduler=cl.scheduler_address, controllers=["pid"])
    assert len(attempts) == 1 + jq_cluster.RETRIES
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"
    # The failure stopped nothing else: the three other chunks are stored.
    stored = sorted(p.name for p in (out / "chunks").glob("*.parquet"))
    assert stored == [f"pid-{i:06d}.parquet" for i in (0, 1, 3)] and not (out / "results.parquet").exists()
    monkeypatch.setattr(jq_cluster, "run_chunk", real)
    resumed = sweep(path, out, chunk_size=16, resume=True, controllers=["pid"])  # locally, this time
    local = sweep(path, tmp_path / "local", chunk_size=16, controllers=["pid"])
    pd.testing.assert_frame_equal(resumed, local, check_exact=True)
