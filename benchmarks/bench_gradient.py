"""Cost of a gradient through the closed loop relative to the forward evaluation.

A batch of ``--batch`` DO-AFMPC closed loops (default 256, 150 samples each, the paper-inertia plants,
float32): the objective is the mean over the batch of J = sum of squared per-axis RMSE, and its
gradient with respect to Q, W and Lambda comes from ``jax.value_and_grad`` (the QP by implicit
differentiation), with the default truncation window of ``jaxquad tune`` and without truncation.
Medians of ``--repeats`` runs after a warm-up; compile times on their own.

    python benchmarks/bench_gradient.py [--batch 256] [--repeats 5] [--devices 1]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX, and its timer)

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "reports" / "bench-gradient.json")
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxquad._pytree import replace
    from jaxquad.objective import risk, tracking_cost
    from jaxquad.search.options import DEFAULT_GRADIENT_WINDOW
    from jaxquad.simulate import simulate
    from jaxquad.study import draw_design, load_study
    from jaxquad.sweep import loop_inputs, precision
    from jaxquad.sweep.storage import write_atomic

    study = load_study(ROOT / "studies" / "paper-inertia.toml").with_overrides(samples=args.batch)
    with precision(study.precision):
        batch = loop_inputs(study, "do-afmpc", draw_design(study), np.arange(args.batch))
    ctrl, scen, plant = batch.controller, batch.scenario, batch.plant
    theta = {"q": ctrl.q[0], "w": ctrl.w[0], "observer_lambda": ctrl.observer_lambda[0]}

    def objective(theta, window):
        n = args.batch
        c = replace(ctrl, **{k: jnp.broadcast_to(v, (n, *v.shape)) for k, v in theta.items()})
        run = functools.partial(simulate, gradient_window=window)
        return risk(tracking_cost(jax.vmap(run)(c, scen, plant).metrics), "mean")

    cases = {
        "forward": jax.jit(functools.partial(objective, window=None)),
        f"value_and_grad, window {DEFAULT_GRADIENT_WINDOW}": jax.jit(
            jax.value_and_grad(functools.partial(objective, window=DEFAULT_GRADIENT_WINDOW))
        ),
        "value_and_grad, full": jax.jit(jax.value_and_grad(functools.partial(objective, window=None))),
    }
    rows = []
    for name, fn in cases.items():
        t0 = time.perf_counter()
        fn.lower(theta).compile()
        compile_s = time.perf_counter() - t0
        run_s, _ = cl.time_runs(fn, (theta,), args.repeats)
        rows.append({"case": name, "compile_s": compile_s, "run_s": run_s})
    forward = rows[0]["run_s"]
    for r in rows:
        r["ratio_to_forward"] = r["run_s"] / forward
        print(
            f"{r['case']:32s} compile {r['compile_s']:6.2f} s   run {r['run_s'] * 1e3:9.1f} ms   "
            f"x{r['ratio_to_forward']:.2f} the forward evaluation",
            flush=True,
        )
    record = {
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "batch": args.batch,
        "steps": int(scen.steps),
        "controller": "do-afmpc",
        "precision": study.precision,
        "repeats": args.repeats,
        "results": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
