"""Subset simulation of a shipped study's failure probability: OpenTURNS' ``SubsetSampling`` over
jaxquad's jitted single closed loop, one Python call per sample, against ``jaxquad failure``'s
batched estimator (:func:`jaxquad.search.failure.run_failure`: blocks of 64 loops sharded over one CPU
device per core, as ``jaxquad failure`` runs them) at the same CoV.

Both run in this one process, each from a cold start: the wall times include each one's compile
(OpenTURNS' single loop is jitted once; ``run_failure`` compiles its batched program). OpenTURNS'
``SubsetSampling`` makes one run of ``N`` samples per level and stops at the failure domain; it is
run with ``N`` doubled from ``--ot-samples`` until its CoV is at most ``--target-cov``, and every run's
evaluations and time are counted. ``run_failure`` averages runs until ``--target-cov``. Medians of
``--repeats`` runs, seeds ``--seed + repeat``; JSON to ``reports/bench-failure.json``.

    python benchmarks/bench_failure.py [--study studies/rare-hover-pid.toml] [--controller pid]
        [--target-cov 0.2] [--samples 1000] [--ot-samples 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def cpu_model() -> str:
    """The CPU's model name (what ``lscpu`` prints), else the platform's machine."""
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else ():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.machine()


def single_loop_g(study, controller: str):
    """g of one closed loop at physical ``values`` (name -> (1,)), jitted once."""
    import jax
    import numpy as np

    from jaxquad.simulate import simulate
    from jaxquad.study.failure import study_limit_state
    from jaxquad.study.parameters import apply_values
    from jaxquad.sweep.inputs import nominal_inputs

    base = nominal_inputs(study, controller, np.arange(1))

    @jax.jit
    def g(values):
        inputs = apply_values(base, values, controller=controller, study=study)
        metrics = jax.vmap(simulate)(inputs.controller, inputs.scenario, inputs.plant).metrics
        return study_limit_state(study, metrics)[0]

    return g


def run_openturns(study, controller: str, target_cov: float, samples: int, seed: int) -> dict:
    import numpy as np
    import openturns as ot

    from jaxquad.study.standard_normal import standard_normal_map

    t0 = time.perf_counter()
    smap = standard_normal_map(study)
    g = single_loop_g(study, controller)
    calls = 0

    def func(u):
        nonlocal calls
        calls += 1
        values = smap.to_physical(np.asarray(u, np.float64).reshape(1, -1))
        return [float(g(values))]

    f = ot.PythonFunction(smap.d, 1, func)
    event = ot.ThresholdEvent(
        ot.CompositeRandomVector(f, ot.RandomVector(ot.Normal(smap.d))), ot.LessOrEqual(), 0.0
    )
    n, runs = samples, []
    while True:
        ot.RandomGenerator.SetSeed(seed)
        algo = ot.SubsetSampling(event)
        algo.setMaximumOuterSampling(n)
        algo.setBlockSize(1)
        algo.run()
        res = algo.getResult()
        runs.append(
            {
                "samples": n,
                "probability": res.getProbabilityEstimate(),
                "cov": res.getCoefficientOfVariation(),
                "levels": algo.getStepsNumber(),
            }
        )
        if runs[-1]["cov"] <= target_cov or n >= 64 * samples:
            break
        n *= 2
    wall = time.perf_counter() - t0
    return {**runs[-1], "evaluations": calls, "wall_s": wall, "runs": runs}


def run_jaxquad(study, controller: str, target_cov: float, samples: int, seed: int) -> dict:
    from jaxquad.search.failure import run_failure

    out = Path(tempfile.mkdtemp()) / "f"
    t0 = time.perf_counter()
    r = run_failure(
        study,
        controller=controller,
        method="subset",
        target_cov=target_cov,
        max_evaluations=10**6,
        samples=samples,
        seed=seed,
        out=out,
    )
    wall = time.perf_counter() - t0
    shutil.rmtree(out.parent)
    return {
        "probability": r.probability,
        "ci": [r.ci_low, r.ci_high],
        "cov": r.cov,
        "evaluations": r.evaluations,
        "wall_s": wall,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--study", default=str(ROOT / "studies" / "rare-hover-pid.toml"))
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--target-cov", type=float, default=0.2)
    ap.add_argument("--samples", type=int, default=1000, help="run_failure's samples per level")
    ap.add_argument("--ot-samples", type=int, default=1000, help="OpenTURNS' first samples per level")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=45)
    ap.add_argument("--out", default=str(ROOT / "reports" / "bench-failure.json"))
    args = ap.parse_args()

    import jax
    import openturns as ot

    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()  # as `jaxquad failure` does, before JAX's first operation
    jax.config.update("jax_enable_x64", True)
    from jaxquad.study.parse import load_study

    study = load_study(Path(args.study))
    rows = {"openturns": [], "jaxquad": []}
    for k in range(args.repeats):
        seed = args.seed + k
        rows["openturns"].append(
            run_openturns(study, args.controller, args.target_cov, args.ot_samples, seed)
        )
        jax.clear_caches()
        rows["jaxquad"].append(run_jaxquad(study, args.controller, args.target_cov, args.samples, seed))
        jax.clear_caches()
        print(
            f"repeat {k}: openturns {rows['openturns'][-1]['wall_s']:.1f} s, "
            f"jaxquad {rows['jaxquad'][-1]['wall_s']:.1f} s",
            flush=True,
        )

    def med(name, key):
        return statistics.median(r[key] for r in rows[name])

    summary = {
        name: {key: med(name, key) for key in ("probability", "cov", "evaluations", "wall_s")}
        for name in rows
    }
    ratio = summary["openturns"]["wall_s"] / summary["jaxquad"]["wall_s"]
    report = {
        "study": study.name,
        "controller": args.controller,
        "target_cov": args.target_cov,
        "samples": args.samples,
        "ot_samples": args.ot_samples,
        "repeats": args.repeats,
        "compile_included": True,
        "openturns_version": ot.__version__,
        "jax_version": jax.__version__,
        "machine": cpu_model(),
        "median": summary,
        "wall_time_ratio": ratio,
        "runs": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    for name, s in summary.items():
        loops = f"{s['evaluations']:.0f} loops"
        print(f"{name}: p {s['probability']:.3g}, CoV {s['cov']:.3f}, {loops}, {s['wall_s']:.1f} s")
    print(f"wall-time ratio openturns / jaxquad: {ratio:.1f}x -> {out}")


if __name__ == "__main__":
    main()
