"""Worst-case search over a study's uncertainty box (``jaxquad worst-case``).

Monte Carlo first: the study's design (``samples``, ``seed``) through one
controller, scoring each sample by the tracking cost J of
:mod:`jaxquad.objective`. Then projected gradient ascent on J from the
``starts`` worst samples that stayed within bounds (a diverged one has a
constant cost and no gradient; divergences are counted, and a search point
that diverges is reported as such), over the parameters that enter the closed loop
smoothly (:data:`SEARCHABLE`: true inertias, disturbance amplitude, frequency
and phase, initial attitude); the others (sensor noise, lists and grids,
controller options) keep each start's sampled values.

The box: ``[low, high]`` for uniform, log-uniform and truncated-normal
parameters (relative ones times their nominal value), ``mean +- 3 std`` for
normal ones. The search runs in unit coordinates ``u in [0, 1]^p`` (value =
low + u (high - low)), so one step size suits every parameter: Adam on -J,
then projection (a clip) onto the box. Each start keeps its best point, so the
result is never worse than the start; the gradient is truncated every
``gradient_window`` samples as in :mod:`jaxquad.tune` (the full derivative of
these loops is locally very sensitive). The best points are then re-simulated
with the plain unbatched ``simulate`` (no truncation, no vmap), and that is
the figure reported.

Outputs in ``out`` (default ``runs/<study>/worst-case``): ``cases.csv`` (per
start: its sample, the start and found parameters and costs), ``curve.csv``
(J per step per start), ``summary.json`` (the worst sampled case against the
worst found, and how many closed loops each needed).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from pathlib import Path

import numpy as np
import pandas as pd

from jaxquad.study import Study, StudyError, load_study

SEARCHABLE = (
    "inertia_x",
    "inertia_y",
    "inertia_z",
    "disturbance_amplitude",
    "disturbance_frequency_hz",
    "disturbance_phase",
    "x0_roll",
    "x0_pitch",
    "x0_yaw",
)
TRACE_COUNT = {"n": 0}
#: Closed loops per jitted Monte Carlo batch.
MC_BATCH = 256


@dataclasses.dataclass(frozen=True)
class WorstCaseResult:
    """``cases``: one row per start; ``worst_sampled`` / ``worst_found``: cost J (rad^2) and parameters;
    ``simulations``: closed loops run by the Monte Carlo and by the search; ``out``: the folder."""

    controller: str
    cases: pd.DataFrame
    curve: pd.DataFrame
    worst_sampled: dict
    worst_found: dict
    simulations: dict
    out: Path


def search_box(study: Study) -> dict[str, tuple[float, float]]:
    """name -> (low, high) in absolute units, for the study's searchable uncertain parameters."""
    from jaxquad.sampling import _nominal

    box = {}
    for name, d in study.uncertain_dict.items():
        if name not in SEARCHABLE or d.dist in ("choice", "grid"):
            continue
        if d.dist == "normal":
            low, high = d.mean - 3 * d.std, d.mean + 3 * d.std
        else:
            low, high = d.low, d.high
        scale = _nominal(name, study) if d.relative else 1.0
        # (A normal's -3 std cannot reach a parameter that must stay positive: the study only
        # accepts normal distributions for unbounded parameters.)
        low, high = sorted((low * scale, high * scale))
        if high > low:
            box[name] = (float(low), float(high))
    return box


def apply_parameters(names: tuple[str, ...], values, ctrl, scen, plant, *, sampled_model: bool):
    """The batch (ctrl, scen, plant) with ``names`` set to ``values`` (k, p), differentiably."""
    import jax.numpy as jnp

    from jaxquad._pytree import replace

    inertia, x0 = plant.inertia, scen.x0
    dist = scen.disturbance
    for j, name in enumerate(names):
        v = values[:, j].astype(inertia.dtype)
        three = jnp.broadcast_to(v[:, None], dist.amplitude.shape)
        if name.startswith("inertia_"):
            inertia = inertia.at[:, "xyz".index(name[-1])].set(v)
        elif name == "disturbance_amplitude":
            dist = replace(dist, amplitude=three)
        elif name == "disturbance_frequency_hz":
            dist = replace(dist, omega=2 * jnp.pi * three)
        elif name == "disturbance_phase":
            dist = replace(dist, phase=three)
        else:
            x0 = x0.at[:, {"x0_roll": 0, "x0_pitch": 2, "x0_yaw": 4}[name]].set(v)
    plant = replace(plant, inertia=inertia)
    scen = replace(scen, x0=x0, disturbance=dist)
    if sampled_model:
        ctrl = replace(ctrl, model_inertia=inertia)
    return ctrl, scen, plant


def run_worst_case(
    study: Study | str | Path,
    *,
    controller: str | None = None,
    samples: int | None = None,
    seed: int | None = None,
    starts: int = 4,
    steps: int = 20,
    learning_rate: float = 0.05,
    gradient_window: int | None = 10,
    out: str | Path | None = None,
    progress: bool = True,
) -> WorstCaseResult:
    """Monte Carlo, then projected gradient ascent from the worst samples; see the module docstring.

    Raises:
        StudyError: a bad study or option (named), before anything is written.
    """
    from jaxquad.study import _check_int
    from jaxquad.tune import _pick_controller

    if not isinstance(study, Study):
        study = load_study(Path(study))
    study = study.with_overrides(samples=samples, seed=seed)
    controller = _pick_controller(study, controller)
    _check_int("--starts", starts, 1, study.sampler.samples)
    _check_int("--steps", steps, 0, 100_000)
    if gradient_window is not None:
        _check_int("--gradient-window", gradient_window, 1, 100_000)
    if not (isinstance(learning_rate, int | float) and math.isfinite(learning_rate) and learning_rate > 0):
        raise StudyError(f"--learning-rate: must be a positive number, got {learning_rate!r}")
    box = search_box(study)
    if not box:
        raise StudyError(
            f"uncertain: no parameter to search; the box is made of the study's {', '.join(SEARCHABLE)} "
            "with a continuous distribution"
        )
    out = Path(out) if out is not None else Path("runs") / study.name / "worst-case"
    if (out / "summary.json").exists():
        raise StudyError(f"--out: {out} already holds a worst-case run; choose another folder or remove it")

    from jaxquad.sweep import study_precision

    with study_precision(study):
        return _search(study, controller, box, starts, steps, learning_rate, gradient_window, out, progress)


def _costs(study: Study, controller: str, design: dict, indices: np.ndarray) -> np.ndarray:
    """Cost J of each sample in ``indices`` (Monte Carlo), in fixed-size jitted batches."""
    import jax

    from jaxquad.objective import tracking_cost
    from jaxquad.simulate import simulate
    from jaxquad.sweep import build_inputs

    fn = jax.jit(jax.vmap(lambda c, s, p: tracking_cost(simulate(c, s, p).metrics)))
    out = []
    for start in range(0, len(indices), MC_BATCH):
        idx = indices[start : start + MC_BATCH]
        padded = (
            np.concatenate([idx, np.full(MC_BATCH - len(idx), idx[-1])]) if len(indices) > MC_BATCH else idx
        )
        out.append(np.asarray(fn(*build_inputs(study, controller, design, padded)))[: len(idx)])
    return np.concatenate(out)


def _search(study, controller, box, starts, steps, learning_rate, gradient_window, out, progress):
    import jax
    import jax.numpy as jnp
    import optax

    from jaxquad.objective import DIVERGED_COST, tracking_cost
    from jaxquad.sampling import draw_design
    from jaxquad.simulate import simulate
    from jaxquad.storage import write_atomic, write_csv_atomic
    from jaxquad.sweep import build_inputs
    from jaxquad.tune import _bar

    t0 = time.perf_counter()
    n = study.sampler.samples
    design = draw_design(study)
    mc = _costs(study, controller, design, np.arange(n))
    mc_s = time.perf_counter() - t0
    order = np.argsort(-np.nan_to_num(mc, nan=np.inf), kind="stable")
    # A diverged sample has the constant cost DIVERGED_COST and no gradient: the search starts from
    # the worst samples that stayed within bounds (it may still push them over, and says so).
    finite = order[mc[order] < DIVERGED_COST]
    if len(finite) < starts:
        raise StudyError(
            f"--starts: only {len(finite)} of {n} samples stayed within bounds ({n - len(finite)} "
            f"diverged); ask for at most {len(finite)} starts"
        )
    start_idx = np.sort(finite[:starts])
    names = tuple(box)
    low = np.array([box[k][0] for k in names])
    width = np.array([box[k][1] - box[k][0] for k in names])
    base = build_inputs(study, controller, design, start_idx)
    sampled_model = study.controller(controller).model == "sampled"
    dtype = base[2].inertia.dtype
    low_j, width_j = jnp.asarray(low, dtype), jnp.asarray(width, dtype)

    def costs(u, ctrl, scen, plant):
        TRACE_COUNT["n"] += 1
        batch = apply_parameters(names, low_j + u * width_j, ctrl, scen, plant, sampled_model=sampled_model)
        run = functools.partial(simulate, gradient_window=gradient_window)
        return tracking_cost(jax.vmap(run)(*batch).metrics)

    # The starts are independent, so the gradient of the sum is each start's own gradient.
    value_and_grad = jax.jit(jax.value_and_grad(lambda u, *b: jnp.sum(costs(u, *b)), has_aux=False))
    per_start = jax.jit(costs)
    optimiser = optax.adam(learning_rate)

    @jax.jit
    def update(u, grad, state):
        step, state = optimiser.update(-grad, state, u)  # ascent on J
        return jnp.clip(optax.apply_updates(u, step), 0, 1), state

    start_values = np.stack([design[k][start_idx] for k in names], axis=1)
    u0 = u = jnp.asarray(np.clip((start_values - low) / width, 0, 1), dtype)
    state = optimiser.init(u)
    best_u, best_j = np.asarray(u), np.full(starts, -np.inf)
    rows = []
    with _bar(progress, steps, f"worst-case {controller}") as advance:
        for k in range(steps + 1):
            j = np.asarray(per_start(u, *base))
            for s, value in enumerate(j):
                rows.append({"step": k, "start": int(start_idx[s]), "cost": float(value)})
            better = j > best_j
            best_j = np.where(better, j, best_j)
            best_u = np.where(better[:, None], np.asarray(u), best_u)
            if k == steps:
                break
            _, grad = value_and_grad(u, *base)
            grad = jnp.where(jnp.isfinite(grad), grad, 0)
            u, state = update(u, grad, state)
            advance(1, f"worst J {best_j.max():.4g}")
    search_s = time.perf_counter() - t0 - mc_s

    # Score the starts and the found points with the plain unbatched loop (no vmap, no gradient
    # truncation): these loops can be so sensitive that the batched and the unbatched evaluation of
    # the same point differ by amplified float32 rounding (README, "Gradients through the closed
    # loop"), so every reported figure comes from this one evaluation, and a start stays its own
    # answer if the search's point scores lower here.
    single = jax.jit(lambda c, s, p: tracking_cost(simulate(c, s, p).metrics))

    def verify(values):
        moved = apply_parameters(names, jnp.asarray(values, dtype), *base, sampled_model=sampled_model)
        return np.array(
            [float(single(*jax.tree_util.tree_map(lambda v, i=i: v[i], moved))) for i in range(starts)]
        )

    start_verified = verify(low + np.asarray(u0) * width)
    best_verified = verify(low + best_u * width)
    keep = best_verified >= start_verified
    verified = np.where(keep, best_verified, start_verified)
    found_values = np.where(keep[:, None], low + best_u * width, low + np.asarray(u0) * width)
    cases = pd.DataFrame(
        {
            "start_sample": start_idx,
            "monte_carlo_cost": mc[start_idx],
            "start_cost": start_verified,
            "found_cost": verified,
            "search_best_batched_cost": best_j,
            **{f"start_{k}": start_values[:, i] for i, k in enumerate(names)},
            **{f"found_{k}": found_values[:, i] for i, k in enumerate(names)},
        }
    )
    worst_mc = int(order[0])
    worst_found = int(np.argmax(verified))
    summary = {
        "study": study.name,
        "controller": controller,
        "precision": study.precision,
        "samples": n,
        "seed": study.sampler.seed,
        "box": {k: list(v) for k, v in box.items()},
        "diverged_samples": int(np.sum(mc >= DIVERGED_COST)),
        "found_diverged": int(np.sum(verified >= DIVERGED_COST)),
        "worst_sampled_within_bounds": {
            "sample": int(finite[0]),
            "cost": float(mc[finite[0]]),
            "params": {k: float(design[k][finite[0]]) for k in names},
        },
        "worst_sampled": {
            "sample": worst_mc,
            "cost": float(mc[worst_mc]),
            "params": {k: float(design[k][worst_mc]) for k in names},
        },
        "worst_found": {
            "start_sample": int(start_idx[worst_found]),
            "cost": float(verified[worst_found]),
            "params": {k: float(found_values[worst_found, i]) for i, k in enumerate(names)},
        },
        "simulations": {
            "monte_carlo": n,
            "search_forward": starts * (steps + 1),
            "search_gradient": starts * steps,
            "verification": 2 * starts,
        },
        "starts": starts,
        "steps": steps,
        "learning_rate": learning_rate,
        "gradient_window": gradient_window,
        "monte_carlo_wall_s": mc_s,
        "search_wall_s": search_s,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(cases, out / "cases.csv")
    curve = pd.DataFrame(rows)
    write_csv_atomic(curve, out / "curve.csv")
    write_atomic(out / "summary.json", json.dumps(summary, indent=2).encode())
    return WorstCaseResult(
        controller=controller,
        cases=cases,
        curve=curve,
        worst_sampled=summary["worst_sampled"],
        worst_found=summary["worst_found"],
        simulations=summary["simulations"],
        out=out,
    )
