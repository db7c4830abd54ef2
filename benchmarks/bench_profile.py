"""Where the time of a DO-AFMPC control step goes, and how far from the CPU's peak it runs.

1. Record ``--samples`` control steps (default 10,000) from real vmapped closed loops (the
   tracking scenario, inertias within +-10%): the controller state, measured state, reference
   preview and QP of each step (``simulate(..., probe=...)``), and the applied input.
2. Time each stage of the step as its own jitted, vmapped function over all recorded samples:

   - ``model+condense``: T-S memberships and blend, the adaptive horizon, the condensed H and g;
   - ``qp``: ``solve_qp`` on the recorded QPs with their recorded warm starts (so it sees the
     closed loop's iteration counts; under vmap its while loop runs to the slowest lane);
   - ``observer``: K = (I - Lambda) pinv(B_Z), d_hat, and the update of z;
   - ``plant``: one RK4 sample (10 substeps, disturbance at every stage);
   - ``step``: the whole ``controller.step`` + plant, to compare with the sum of the stages;
   - diagnostics ``. blend`` and ``. condense``: the two halves of ``model+condense``;
     ``. qp, max_iter=0`` (setup and warm-start polish only) and ``. qp, no polish`` (the GPAD
     iterations alone, to the slowest lane: without the polish more lanes iterate);

   and the closed loop itself (vmap(simulate) over the recorded plants, per simulated step).
3. FLOPs. XLA's ``compiled.cost_analysis()["flops"]`` counts the body of every loop (``while``,
   which is also what ``scan`` and ``fori_loop`` become) once, whatever its trip count, so for a
   closed loop of 150 steps with a 10-substep RK4 and an iterative QP it undercounts by orders of
   magnitude. It is reported as is (``xla_flops_one_trip``), and the FLOP rate uses a count from
   the jaxpr instead: multiply-adds count 2, other floating-point arithmetic and reductions 1 per
   element (comparisons and selects 0), each ``scan`` body times its length, and each ``while``
   body times its measured trip count: the QP's GPAD loop runs ``iterations / check_every``
   trips per round (the effective, slowest-lane count under vmap, and separately the mean lane's),
   its outer loop (warm-start polish round + iteration round) its measured rounds.
4. The peak: cores x clock x FLOPs per cycle per core; the FLOPs per cycle are an assumption about
   the microarchitecture (see ``peak_flops``), stated in the report.

    python benchmarks/bench_profile.py [--samples 10000] [--steps 150] [--repeats 5] [--dtype float32]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_closed_loop as cl  # noqa: E402  (sets up JAX)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.extend import core as jcore  # noqa: E402

from jaxquad.controllers.horizon import adapt_horizon  # noqa: E402
from jaxquad.dynamics import OUTPUT_INDEX, rk4_step  # noqa: E402
from jaxquad.fuzzy import model_at  # noqa: E402
from jaxquad.observer import estimate, observer_gain, observer_update  # noqa: E402
from jaxquad.prediction import condense  # noqa: E402
from jaxquad.qp import solve_qp  # noqa: E402
from jaxquad.simulate import simulate  # noqa: E402
from jaxquad.sweep.storage import write_atomic  # noqa: E402

CHECK_EVERY = 5  # solve_qp's default check_every: one GPAD while trip is this many iterations

# --------------------------------------------------------------------------------------------
# A FLOP count from the jaxpr, with loop trip counts.

_ARITH = {
    "add", "sub", "mul", "div", "neg", "max", "min", "abs", "sign", "sqrt", "rsqrt", "cbrt",
    "exp", "exp2", "log", "log1p", "expm1", "sin", "cos", "tan", "tanh", "logistic", "atan2",
    "pow", "integer_pow", "square", "erf", "rem", "add_any",
}  # fmt: skip
_REDUCE = {"reduce_sum", "reduce_max", "reduce_min", "reduce_prod", "cumsum", "cumprod", "cummax"}


def _size(aval) -> int:
    return math.prod(aval.shape)


def _is_float(aval) -> bool:
    return hasattr(aval, "dtype") and jnp.issubdtype(aval.dtype, jnp.floating)


def _sub_jaxprs(params):
    for v in params.values():
        for item in v if isinstance(v, tuple | list) else (v,):
            if isinstance(item, jcore.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jcore.Jaxpr):
                yield item


def count_flops(jaxpr, trips: dict[str, float], found: list | None = None, path: str = "") -> float:
    """Floating-point operations of ``jaxpr`` (see the module docstring).

    ``trips`` maps a while loop's path to its trip count (default 1, as XLA counts): whiles are
    numbered in program order within their enclosing while, ``w0``, ``w0/w1``, ...; scans, jit
    calls and conds are transparent to the numbering. ``found`` collects
    ``(path, flops_per_trip, trips)`` of every while loop met.
    """
    total = 0.0
    n_while = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "while":
            p = f"{path}/w{n_while}".lstrip("/")
            n_while += 1
            k = trips.get(p, 1.0)
            per_trip = count_flops(eqn.params["body_jaxpr"].jaxpr, trips, found, p)
            per_trip += count_flops(eqn.params["cond_jaxpr"].jaxpr, trips, found, p)
            if found is not None:
                found.append((p, per_trip, k))
            total += k * per_trip
        elif name == "scan":
            total += eqn.params["length"] * count_flops(eqn.params["jaxpr"].jaxpr, trips, found, path)
        elif name == "cond":
            total += max(count_flops(b.jaxpr, trips, found, path) for b in eqn.params["branches"])
        elif name == "dot_general":
            (lhs_contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval
            k = math.prod(lhs.shape[i] for i in lhs_contract)
            total += 2 * _size(eqn.outvars[0].aval) * k
        elif name in _ARITH and _is_float(eqn.outvars[0].aval):
            total += _size(eqn.outvars[0].aval)
        elif name in _REDUCE and _is_float(eqn.invars[0].aval):
            total += _size(eqn.invars[0].aval)
        else:
            for sub in _sub_jaxprs(eqn.params):
                total += count_flops(sub, trips, found, path)
    return total


def jaxpr_flops(fn, args, trips=None) -> tuple[float, list]:
    found: list = []
    jaxpr = jax.make_jaxpr(fn)(*args)
    return count_flops(jaxpr.jaxpr, trips or {}, found), found


# --------------------------------------------------------------------------------------------
# The peak of this CPU.


def peak_flops(dtype) -> dict:
    """Peak FLOP/s = cores x clock x (FMA units x SIMD lanes x 2) per cycle.

    Assumptions: 2 FMA pipes per core (true of Intel Skylake-SP and later, and AMD Zen 2-5); the
    vector width is the CPU's widest FMA (AVX-512 where flagged, else AVX2, else SSE) except on
    AMD Zen 4 (family 25 with AVX-512), whose FMA pipes are 256 bits wide (AVX-512 executes in two
    halves); the clock is the current ``cpu MHz`` of /proc/cpuinfo (no turbo headroom assumed:
    under a hypervisor that is what the guest reports).
    """
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    flags = set(re.search(r"^flags\s*:\s*(.*)$", info, re.M).group(1).split()) if info else set()
    mhz = [float(m) for m in re.findall(r"^cpu MHz\s*:\s*([\d.]+)", info, re.M)]
    ghz = (max(mhz) if mhz else 2.0) / 1e3
    family = re.search(r"^cpu family\s*:\s*(\d+)", info, re.M)
    vendor = re.search(r"^vendor_id\s*:\s*(\S+)", info, re.M)
    zen4 = vendor and vendor.group(1) == "AuthenticAMD" and family and int(family.group(1)) == 25
    if "avx512f" in flags and not zen4:
        bits = 512
    elif "fma" in flags or "avx2" in flags:
        bits = 256
    else:
        bits = 128
    lanes = bits // (8 * np.dtype(dtype).itemsize)
    per_cycle = 2 * lanes * 2  # 2 FMA pipes x lanes x (multiply + add)
    cores = os.cpu_count() or 1
    model = re.search(r"^model name\s*:\s*(.*)$", info, re.M)
    return {
        "cpu": model.group(1) if model else "unknown",
        "cores": cores,
        "ghz": ghz,
        "fma_bits": bits,
        "flops_per_cycle_per_core": per_cycle,
        "peak_gflops": cores * ghz * per_cycle,
        "peak_gflops_one_core": ghz * per_cycle,
        "assumption": "2 FMA pipes/core; FMA width "
        f"{bits} bit{' (Zen 4: AVX-512 on 256-bit pipes)' if zen4 and 'avx512f' in flags else ''}; "
        f"{ghz:.2f} GHz from /proc/cpuinfo, no turbo",
    }


# --------------------------------------------------------------------------------------------
# Recording and stages.


def _flat(tree, n):
    """(plants, steps, ...) leaves -> (n, ...)."""
    return jax.tree_util.tree_map(lambda v: v.reshape((-1, *v.shape[2:]))[:n], tree)


def record(dtype, samples: int, steps: int):
    """Controller states, inputs and QPs of ``samples`` control steps of real closed loops."""
    n_plants = -(-samples // steps)
    ctrl, scen, plants = cl.closed_loop_inputs("do-afmpc", dtype, n_plants, steps)

    def one(pl):
        def probe(state, x, preview):
            return state, x, preview, ctrl.qp_problem(state, x, preview)

        return simulate(ctrl, scen, pl, probe=probe)

    res = jax.jit(jax.vmap(one))(plants)
    state, x, preview, problem = _flat(res.probe, samples)
    traj = res.trajectory
    k = jnp.broadcast_to(jnp.arange(steps), (n_plants, steps))
    rec = {
        "state": state,
        "x": x,
        "preview": preview,
        "problem": problem,
        "u": _flat(traj.control.u, samples),
        "t": _flat(k * scen.dt, samples),
        "inertia": _flat(jnp.broadcast_to(plants.inertia[:, None], (n_plants, steps, 3)), samples),
    }
    iters = np.asarray(traj.control.qp_iterations)  # (plants, steps)
    closed_loop = {
        "plants": n_plants,
        "iterations_mean": float(iters.mean()),
        "iterations_max": int(iters.max()),
        # Under vmap each step's QP loop runs to the slowest of the batch's lanes.
        "iterations_effective_per_step": float(iters.max(axis=0).mean()),
    }
    return ctrl, scen, plants, rec, closed_loop


def stages(ctrl, scen):
    """Per-sample functions of each stage: name -> (fn, argument names)."""
    out = jnp.array(OUTPUT_INDEX)

    def model_condense(state, x, preview):
        lin = model_at(state.model, x)
        error = jnp.linalg.norm(x[out] - preview[0])
        horizon = adapt_horizon(
            state.horizon,
            error,
            threshold=ctrl.threshold,
            alpha=ctrl.alpha,
            np_min=ctrl.np_min,
            np_max=ctrl.np_max,
        )
        cost = condense(lin, x, preview[1:], ctrl.q, ctrl.w, horizon, n_c=ctrl.n_c)
        return cost.H, cost.g

    def blend(state, x):
        return model_at(state.model, x)

    def condense_only(problem, x, preview):
        cost = condense(problem.model, x, preview[1:], ctrl.q, ctrl.w, problem.horizon, n_c=ctrl.n_c)
        return cost.H, cost.g

    def qp(problem, max_iter=ctrl.qp_max_iter, polish=ctrl.qp_polish):
        return solve_qp(
            problem.H,
            problem.g,
            problem.C,
            problem.lower,
            problem.upper,
            warm_start=problem.warm_start,
            max_iter=max_iter,
            tol=ctrl.qp_tol,
            polish=polish,
        )

    def observer(state, x, problem, u):
        K = observer_gain(problem.model.B, ctrl.observer_lambda)
        d_hat = estimate(state.observer, K, x)
        return d_hat, observer_update(state.observer, K, problem.model, x, u, d_hat)

    def plant(x, u, inertia, t):
        return rk4_step(x, u, inertia, t, scen.dt, scen.disturbance, substeps=10)

    def step(state, x, preview, inertia, t):
        state, o = ctrl.step(state, x, preview)
        return state, rk4_step(x, o.u, inertia, t, scen.dt, scen.disturbance, substeps=10)

    return {
        "model+condense": (model_condense, ("state", "x", "preview")),
        "qp": (qp, ("problem",)),
        "observer": (observer, ("state", "x", "problem", "u")),
        "plant": (plant, ("x", "u", "inertia", "t")),
        "step": (step, ("state", "x", "preview", "inertia", "t")),
        # Diagnostics: the two halves of model+condense (not counted in the shares).
        ". blend": (blend, ("state", "x")),
        ". condense": (condense_only, ("problem", "x", "preview")),
        # ... and of the QP: without iterations (setup + warm-start polish), without the polish.
        ". qp, max_iter=0": (lambda p: qp(p, max_iter=0), ("problem",)),
        ". qp, no polish": (lambda p: qp(p, polish=False), ("problem",)),
    }


def qp_trips(iterations: float, rounds: float) -> dict[str, float]:
    """While trips of solve_qp: outer loop ``w0`` (rounds), GPAD blocks ``w0/w0`` per round."""
    return {"w0": rounds, "w0/w0": iterations / CHECK_EVERY / max(rounds, 1.0), "w0/w1": 0.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=10_000, help="recorded control steps (the batch)")
    ap.add_argument("--steps", type=int, default=150, help="steps of each recorded closed loop")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    ap.add_argument("--out", type=Path, default=Path("reports/bench-profile.json"))
    args = ap.parse_args()
    dtype = np.dtype(args.dtype).type
    n = args.samples

    ctrl, scen, plants, rec, closed_loop = record(dtype, n, args.steps)
    one = jax.tree_util.tree_map(lambda v: v[0], rec)

    # QP iterations and rounds on the recorded problems (per lane), and the solver's while trips.
    qp_fn = stages(ctrl, scen)["qp"][0]
    sol = jax.jit(jax.vmap(qp_fn))(rec["problem"])
    iters = np.asarray(sol.iterations)
    warm_polished = float(np.mean(iters == 0))  # accepted by the warm-start polish, round 0 only
    rounds_mean = 1.0 + (1.0 - warm_polished)
    rounds_eff = 1.0 if warm_polished == 1.0 else 2.0
    qp_info = {
        "iterations_mean": float(iters.mean()),
        "iterations_median": float(np.median(iters)),
        "iterations_p99": float(np.percentile(iters, 99)),
        "iterations_max": int(iters.max()),
        "max_iter": ctrl.qp_max_iter,
        "converged_fraction": float(np.mean(np.asarray(sol.converged))),
        "warm_polish_accepted_fraction": warm_polished,
        "closed_loop": closed_loop,
    }
    # (slowest lane: the whole recorded batch runs as one vmapped solve; mean lane)
    trips = {
        name: (qp_trips(float(iters.max()), rounds_eff), qp_trips(float(iters.mean()), rounds_mean))
        for name in ("qp", "step")
    }
    trips[". qp, max_iter=0"] = (qp_trips(0.0, 1.0),) * 2
    iters_np = np.asarray(jax.jit(jax.vmap(lambda p: qp_fn(p, polish=False)))(rec["problem"]).iterations)
    trips[". qp, no polish"] = (qp_trips(float(iters_np.max()), 1.0), qp_trips(float(iters_np.mean()), 1.0))
    qp_info["no_polish_iterations_mean"] = float(iters_np.mean())
    qp_info["no_polish_iterations_max"] = int(iters_np.max())

    rows = []
    for name, (fn, names) in stages(ctrl, scen).items():
        batch_args = tuple(rec[a] for a in names)
        compiled = jax.jit(jax.vmap(fn)).lower(*batch_args).compile()
        median, runs = cl.time_runs(compiled, batch_args, args.repeats)
        one_args = tuple(one[a] for a in names)
        trips_eff, trips_mean = trips.get(name, (None, None))
        flops_eff, found = jaxpr_flops(fn, one_args, trips_eff)
        flops_mean, _ = jaxpr_flops(fn, one_args, trips_mean)
        ca = jax.jit(fn).lower(*one_args).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, list | tuple) else ca
        rows.append(
            {
                "stage": name,
                "batch": n,
                "median_s": median,
                "runs_s": runs,
                "us_per_sample": median / n * 1e6,
                "flops_per_sample": flops_eff,
                "flops_per_sample_mean_lane": flops_mean,
                "gflops_achieved": flops_eff * n / median / 1e9,
                # What the lanes needed: the mean lane's QP iterations instead of the slowest's.
                "gflops_useful": flops_mean * n / median / 1e9,
                "xla_flops_one_trip": float(ca.get("flops", float("nan"))),
                "while_loops": [{"path": p, "flops_per_trip": f, "trips": k} for p, f, k in found],
            }
        )

    # The closed loop itself, per simulated step, over the recorded plants.
    loop_fn = cl.closed_loop_function(batched=True)
    loop_args = (ctrl, scen, plants)
    compiled = jax.jit(loop_fn).lower(*loop_args).compile()
    median, runs = cl.time_runs(compiled, loop_args, args.repeats)
    n_loop = plants.inertia.shape[0] * args.steps
    loop_trips = qp_trips(closed_loop["iterations_effective_per_step"], rounds_eff)
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list | tuple) else ca
    loop_flops, _ = jaxpr_flops(
        lambda c, s, p: simulate(c, s, p).metrics.rmse_rad, (ctrl, scen, plant_one(plants)), loop_trips
    )
    loop_row = {
        "stage": "closed loop (vmap simulate)",
        "batch": n_loop,
        "median_s": median,
        "runs_s": runs,
        "us_per_sample": median / n_loop * 1e6,
        "flops_per_sample": loop_flops / args.steps,
        "gflops_achieved": loop_flops * plants.inertia.shape[0] / median / 1e9,
        "xla_flops_one_trip": float(ca.get("flops", float("nan"))) / plants.inertia.shape[0],
    }
    peak = peak_flops(dtype)
    parts = [r for r in rows if r["stage"] in ("model+condense", "qp", "observer", "plant")]
    total = sum(r["us_per_sample"] for r in parts)
    for r in parts:
        r["share_of_stages"] = r["us_per_sample"] / total
    for r in [*rows, loop_row]:
        r["fraction_of_peak"] = r["gflops_achieved"] / peak["peak_gflops"]

    print(f"DO-AFMPC {args.dtype}, {n} recorded control steps ({closed_loop['plants']} loops x {args.steps})")
    print(
        f"{'stage':<28} {'us/sample':>10} {'share':>7} {'kFLOP/sample':>13} {'GFLOP/s':>9} {'% peak':>7} "
        f"{'useful GFLOP/s':>15}"
    )
    for r in [*rows, loop_row]:
        share = f"{100 * r['share_of_stages']:6.1f}%" if "share_of_stages" in r else "       "
        print(
            f"{r['stage']:<28} {r['us_per_sample']:10.3f} {share} {r['flops_per_sample'] / 1e3:13.1f} "
            f"{r['gflops_achieved']:9.3f} {100 * r['fraction_of_peak']:6.2f}% "
            f"{r.get('gflops_useful', float('nan')):15.3f}"
        )
    step_us = next(r["us_per_sample"] for r in rows if r["stage"] == "step")
    print(
        f"sum of stages {total:.3f} us/sample; step {step_us:.3f}; closed loop "
        f"{loop_row['us_per_sample']:.3f} us/step"
    )
    print(
        f"QP iterations per lane: mean {qp_info['iterations_mean']:.1f}, "
        f"median {qp_info['iterations_median']:.0f}, "
        f"p99 {qp_info['iterations_p99']:.0f}, max {qp_info['iterations_max']} (cap {ctrl.qp_max_iter}); "
        f"warm-start polish accepted {100 * warm_polished:.1f}%; closed loop: mean "
        f"{closed_loop['iterations_mean']:.1f}, "
        f"slowest lane per step {closed_loop['iterations_effective_per_step']:.1f}"
    )
    print(f"peak {peak['peak_gflops']:.1f} GFLOP/s ({peak['assumption']})")
    record_ = {
        **cl.machine_record(),
        "dtype": args.dtype,
        "samples": n,
        "steps": args.steps,
        "repeats": args.repeats,
        "stages": rows,
        "closed_loop": loop_row,
        "qp": qp_info,
        "peak": peak,
        "lscpu": _lscpu(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(record_, indent=2, default=float).encode())
    print(f"wrote {args.out}")


def plant_one(plants):
    return jax.tree_util.tree_map(lambda v: v[0] if getattr(v, "ndim", 0) else v, plants)


def _lscpu() -> str:
    try:
        return subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return ""


if __name__ == "__main__":
    main()
