"""The stability certificate as the sweep computes it: 64-lane blocks in a ``lax.map``.

``mpc_certificate`` of DO-AFMPC for ``--samples`` plant inertias drawn within +-10% of the model's,
vmapped over 64-lane blocks, the blocks in a ``lax.map`` (as ``jaxquad.sweep.chunk`` does, without
the closed loop, with the chunk program's compiler options), in the chunk's two cases: the
controller shared by every sample (an argument, not batched: its feedback gains once per block) and
the controller batched (one copy per sample, as when one of its options is sampled). Reports the
time per sample of each (median of ``--repeats``) and the compile times.

    taskset -c 1 python benchmarks/bench_certificate.py [--samples 1280] [--repeats 5]
        [--dtype float32]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxquad.certificate import mpc_certificate  # noqa: E402
from jaxquad.controllers import make_controller  # noqa: E402
from jaxquad.sweep.runtime import COMPILER_OPTIONS  # noqa: E402
from jaxquad.sweep.storage import write_atomic  # noqa: E402

# The sweep's own compiler options (its chunk program's): its loops compiled as the sweep's are.
OPTIONS = {"compiler_options": COMPILER_OPTIONS}

LANES = 64


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=1280, help="a multiple of 64")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-certificate.json"))
    args = ap.parse_args()
    if args.samples % LANES:
        ap.error(f"--samples must be a multiple of {LANES}")
    dtype = np.dtype(args.dtype).type
    ctrl = make_controller("do-afmpc", dtype=dtype)
    rng = np.random.default_rng(0)
    inertia = np.asarray(ctrl.model_inertia) * rng.uniform(0.9, 1.1, size=(args.samples, 3))
    blocks = jax.numpy.asarray(inertia.reshape(-1, LANES, 3), dtype)
    copies = jax.tree_util.tree_map(lambda v: jax.numpy.broadcast_to(v, (*blocks.shape[:2], *v.shape)), ctrl)
    cases = {
        "shared": (
            jax.jit(lambda c, J: jax.lax.map(jax.vmap(lambda j: mpc_certificate(c, j)), J), **OPTIONS),
            (ctrl, blocks),
        ),
        "per_sample": (
            jax.jit(lambda c, J: jax.lax.map(lambda b: jax.vmap(mpc_certificate)(*b), (c, J)), **OPTIONS),
            (copies, blocks),
        ),
    }
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": cl.machine_record(),
        "dtype": args.dtype,
        "samples": args.samples,
    }
    for name, (fn, fn_args) in cases.items():
        t0 = time.perf_counter()
        compiled = fn.lower(*fn_args).compile()
        compile_s = time.perf_counter() - t0
        median, runs = cl.time_runs(compiled, fn_args, args.repeats)
        cert = compiled(*fn_args)
        record[name] = {
            "us_per_sample": median / args.samples * 1e6,
            "runs_us_per_sample": [t / args.samples * 1e6 for t in runs],
            "compile_s": compile_s,
            "spectral_radius_max": float(np.max(np.asarray(cert.spectral_radius))),
            "lyapunov_ok_fraction": float(np.mean(np.asarray(cert.lyapunov_ok))),
        }
        r = record[name]
        print(
            f"certificate, controller {name.replace('_', '-')}: {r['us_per_sample']:.0f} us per sample "
            f"(median of {args.repeats}), compile {compile_s:.1f} s; max spectral radius "
            f"{r['spectral_radius_max']:.4f}, Lyapunov ok {r['lyapunov_ok_fraction']:.3f}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
