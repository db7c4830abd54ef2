"""Worst-case search over a study's uncertainty box (``jaxquad worst-case``).

Monte Carlo first: the study's design (``samples``, ``seed``) through one controller, scoring each
sample by the tracking cost J of :mod:`jaxquad.objective`. Then projected gradient ascent on J from
the ``starts`` worst samples that stayed within bounds (a diverged one has a constant cost and no
gradient; divergences are counted, and a search point that diverges is reported as such), over the
plant and scenario parameters of the registry that enter the closed loop smoothly (true inertias,
disturbance amplitude, frequency and phase, initial attitude); the others (sensor noise, lists and
grids, controller options) keep each start's sampled values.

The box: ``[low, high]`` for uniform, log-uniform and truncated-normal parameters (relative ones
times their nominal value), ``mean +- 3 std`` for normal ones. The search runs in unit coordinates
``u in [0, 1]^p`` (value = low + u (high - low)), so one step size suits every parameter: Adam on
-J, then projection (a clip) onto the box. Each start keeps its best point, so the result is never
worse than the start; the gradient is truncated every ``gradient_window`` samples as in
:mod:`jaxquad.search.tune`. The best points are then re-simulated with the plain unbatched
``simulate`` (no truncation, no vmap), and that is the figure reported.

Outputs in ``out`` (default ``runs/<study>/worst-case``): ``cases.csv`` (per start: its sample, the
start and found parameters and costs), ``curve.csv`` (J per step per start), ``summary.json`` (the
worst sampled case against the worst found, and how many closed loops each needed).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from jaxquad.objective import DIVERGED_COST, tracking_cost
from jaxquad.search.tune import pick_controller
from jaxquad.simulate import simulate
from jaxquad.study.controllers import add_named_controller
from jaxquad.study.design import draw_design
from jaxquad.study.errors import OptionError, StudyError, integer, options, positive
from jaxquad.study.nominal import nominal_value
from jaxquad.study.parameters import PLANT_AND_SCENARIO, LoopInputs, apply_values
from jaxquad.study.parse import load_study
from jaxquad.study.spec import Study
from jaxquad.sweep.inputs import design_rows, loop_inputs, nominal_inputs
from jaxquad.sweep.progress import ProgressBar
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.storage import check_new_output, write_atomic, write_csv_atomic

#: The parameters the ascent may move: the registry's smooth plant and scenario parameters.
SEARCHABLE = tuple(name for name, p in PLANT_AND_SCENARIO.items() if p.smooth)
#: Closed loops per jitted Monte Carlo batch.
MC_BATCH = 256


@dataclasses.dataclass(frozen=True)
class SearchSpec:
    """A search: every option of :func:`run_worst_case` (checked and completed by :func:`_checked`)."""

    study: Study
    controller: str
    box: dict[str, tuple[float, float]]
    starts: int
    steps: int
    learning_rate: float
    gradient_window: int | None
    out: Path
    progress: bool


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
    controllers = {c.name: c for c in study.controllers}
    box = {}
    for name, d in study.uncertain_dict.items():
        if name not in SEARCHABLE or d.dist in ("choice", "grid"):
            continue
        low, high = (d.mean - 3 * d.std, d.mean + 3 * d.std) if d.dist == "normal" else (d.low, d.high)
        scale = nominal_value(name, study.scenario, controllers) if d.relative else 1.0
        # (A normal's -3 std cannot reach a parameter that must stay positive: the study only
        # accepts normal distributions for unbounded parameters.)
        low, high = sorted((low * scale, high * scale))
        if high > low:
            box[name] = (float(low), float(high))
    return box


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
        StudyError: a bad study or option (named by its keyword), before anything is written.
    """
    if not isinstance(study, Study):
        study = load_study(Path(study))
    study, added = add_named_controller(study, controller)
    controller = added.name if added is not None else controller
    study = study.with_overrides(samples=samples, seed=seed)
    asked = SearchSpec(
        study=study,
        controller=controller,
        box={},
        starts=starts,
        steps=steps,
        learning_rate=learning_rate,
        gradient_window=gradient_window,
        out=out,
        progress=progress,
    )
    with options():
        spec = _checked(asked)
    with precision(study.precision):
        return _search(spec)


def _checked(asked: SearchSpec) -> SearchSpec:
    """The options as asked (None: a default), checked (errors name the keyword), the box filled in."""
    study = asked.study
    controller = pick_controller(study, asked.controller)
    if asked.gradient_window is not None:
        integer("gradient_window", asked.gradient_window, 1, 100_000)
    box = search_box(study)
    if not box:
        raise StudyError(
            "uncertain",
            f"no parameter to search; the box is made of the study's {', '.join(SEARCHABLE)} with a "
            "continuous distribution",
        )
    out = Path(asked.out) if asked.out is not None else Path("runs") / study.name / "worst-case"
    check_new_output(out, "summary.json", "worst-case")
    integer("starts", asked.starts, 1, study.sampler.samples)
    integer("steps", asked.steps, 0, 100_000)
    lr = positive("learning_rate", asked.learning_rate)
    return dataclasses.replace(asked, controller=controller, box=box, out=out, learning_rate=lr)


@functools.partial(jax.jit, static_argnames=("window",))
def _batch_costs(inputs: LoopInputs, window: int | None = None):
    run = functools.partial(simulate, gradient_window=window)
    return tracking_cost(jax.vmap(run)(inputs.controller, inputs.scenario, inputs.plant).metrics)


@jax.jit
def _single_cost(inputs: LoopInputs):
    return tracking_cost(simulate(inputs.controller, inputs.scenario, inputs.plant).metrics)


def monte_carlo(
    study: Study, controller: str, design: dict, indices: np.ndarray, progress: bool = False
) -> np.ndarray:
    """Cost J of each sample in ``indices``, in fixed-size jitted batches (one compilation)."""
    out = []
    label = f"worst-case {controller}: Monte Carlo"
    with ProgressBar(progress, total=len(indices), label=label, unit="samples") as bar:
        bar.status("compiling")
        for start in range(0, len(indices), MC_BATCH):
            idx = indices[start : start + MC_BATCH]
            if len(indices) > MC_BATCH:
                idx = np.concatenate([idx, np.full(MC_BATCH - len(idx), idx[-1])])
            costs = _batch_costs(loop_inputs(study, controller, design_rows(design, idx), idx))
            out.append(np.asarray(costs)[: min(MC_BATCH, len(indices) - start)])
            bar.advance(len(out[-1]))
    return np.concatenate(out)


def _starts(spec: SearchSpec, mc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Monte Carlo order worst first, the start samples): the worst samples that stayed within bounds.

    A diverged sample has the constant cost DIVERGED_COST and no gradient: the search starts from
    the worst samples that stayed within bounds (it may still push them over, and says so).
    """
    n = len(mc)
    order = np.argsort(-np.nan_to_num(mc, nan=np.inf), kind="stable")
    finite = order[mc[order] < DIVERGED_COST]
    if len(finite) < spec.starts:
        raise OptionError(
            "starts",
            f"only {len(finite)} of {n} samples stayed within bounds ({n - len(finite)} diverged); ask "
            f"for at most {len(finite)} starts",
        )
    return order, np.sort(finite[: spec.starts])


def _ascend(spec: SearchSpec, values_at, u0) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Projected Adam ascent on J from ``u0`` (starts, p); returns (best u, best batched J, curve rows)."""
    optimiser = optax.adam(spec.learning_rate)

    def costs(u):
        return _batch_costs(values_at(u), window=spec.gradient_window)

    def total(u):
        j = costs(u)
        return jnp.sum(j), j

    # The starts are independent, so the gradient of the sum is each start's own gradient. One
    # program gives each step's costs and gradient: a forward program beside it would be a second
    # compile of the same batched loop, and a second forward pass per step.
    value_and_grad = jax.jit(jax.value_and_grad(total, has_aux=True))

    @jax.jit
    def update(u, g, state):
        with jax.numpy_dtype_promotion("standard"):  # optax's own promotions (tune.py's update)
            step, state = optimiser.update(-g, state, u)  # ascent on J
        return jnp.clip(optax.apply_updates(u, step), 0, 1), state

    u, state = u0, optimiser.init(u0)
    best_u, best_j = np.asarray(u0), np.full(u0.shape[0], -np.inf)
    rows = []
    with ProgressBar(spec.progress, total=spec.steps, label=f"worst-case {spec.controller}: search") as bar:
        bar.status("compiling")
        for k in range(spec.steps + 1):
            (_, j), g = value_and_grad(u)
            j = np.asarray(j)
            rows += [{"step": k, "start": s, "cost": float(v)} for s, v in enumerate(j)]
            better = j > best_j
            best_j = np.where(better, j, best_j)
            best_u = np.where(better[:, None], np.asarray(u), best_u)
            if k == spec.steps:
                break
            u, state = update(u, jnp.where(jnp.isfinite(g), g, 0), state)
            bar.advance(1, f"worst J {best_j.max():.4g}")
    return best_u, best_j, rows


def _search(spec: SearchSpec) -> WorstCaseResult:
    study, names = spec.study, tuple(spec.box)
    t0 = time.perf_counter()
    n = study.sampler.samples
    design = draw_design(study)
    mc = monte_carlo(study, spec.controller, design, np.arange(n), spec.progress)
    mc_s = time.perf_counter() - t0
    order, start_idx = _starts(spec, mc)
    low = np.array([spec.box[k][0] for k in names])
    width = np.array([spec.box[k][1] - spec.box[k][0] for k in names])
    base = nominal_inputs(study, spec.controller, start_idx)
    rows = design_rows(design, start_idx)
    dtype = base.plant.inertia.dtype

    def values_at(u):
        """The starts' closed loops with the searched parameters at ``low + u * width``."""
        v = jnp.asarray(low, dtype) + u * jnp.asarray(width, dtype)
        return apply_values(
            base,
            {**rows, **{k: v[:, j] for j, k in enumerate(names)}},
            controller=spec.controller,
            study=study,
        )

    start_values = np.stack([design[k][start_idx] for k in names], axis=1)
    u0 = jnp.asarray(np.clip((start_values - low) / width, 0, 1), dtype)
    best_u, best_j, curve_rows = _ascend(spec, values_at, u0)
    for r in curve_rows:
        r["start"] = int(start_idx[r["start"]])
    search_s = time.perf_counter() - t0 - mc_s

    # Score the starts and the found points with the plain unbatched loop (no vmap, no gradient
    # truncation): these loops can be so sensitive that the batched and the unbatched evaluation of
    # the same point differ by amplified float32 rounding (docs/model.md, "Gradients through the closed
    # loop"), so every reported figure comes from this one evaluation, and a start stays its own
    # answer if the search's point scores lower here.
    def verify(u) -> np.ndarray:
        inputs = values_at(jnp.asarray(u, dtype))
        return np.array(
            [
                float(_single_cost(jax.tree_util.tree_map(lambda v, i=i: v[i], inputs)))
                for i in range(spec.starts)
            ]
        )

    start_verified, best_verified = verify(u0), verify(best_u)
    keep = best_verified >= start_verified
    outcome = Outcome(
        monte_carlo=mc,
        order=order,
        start_samples=start_idx,
        start_values=start_values,
        found_values=low + np.where(keep[:, None], best_u, np.asarray(u0)) * width,
        start_cost=start_verified,
        found_cost=np.where(keep, best_verified, start_verified),
        batched_best=best_j,
        curve=pd.DataFrame(curve_rows),
        monte_carlo_s=mc_s,
        search_s=search_s,
    )
    return _write(spec, design, outcome)


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What a search found: the Monte Carlo costs (n,) and their order worst first, the start samples,
    the start and found parameter values (starts, p) and their unbatched costs, the best batched cost
    per start, the ascent curve, and the wall times."""

    monte_carlo: np.ndarray
    order: np.ndarray
    start_samples: np.ndarray
    start_values: np.ndarray
    found_values: np.ndarray
    start_cost: np.ndarray
    found_cost: np.ndarray
    batched_best: np.ndarray
    curve: pd.DataFrame
    monte_carlo_s: float
    search_s: float


def _write(spec: SearchSpec, design: dict, o: Outcome) -> WorstCaseResult:
    names, study, mc = tuple(spec.box), spec.study, o.monte_carlo
    cases = pd.DataFrame(
        {
            "start_sample": o.start_samples,
            "monte_carlo_cost": mc[o.start_samples],
            "start_cost": o.start_cost,
            "found_cost": o.found_cost,
            "search_best_batched_cost": o.batched_best,
            **{f"start_{k}": o.start_values[:, i] for i, k in enumerate(names)},
            **{f"found_{k}": o.found_values[:, i] for i, k in enumerate(names)},
        }
    )
    finite = o.order[mc[o.order] < DIVERGED_COST]
    worst = int(np.argmax(o.found_cost))

    def sampled(i: int) -> dict:
        return {"sample": i, "cost": float(mc[i]), "params": {k: float(design[k][i]) for k in names}}

    summary = {
        "study": study.name,
        "controller": spec.controller,
        "precision": study.precision,
        "samples": study.sampler.samples,
        "seed": study.sampler.seed,
        "box": {k: list(v) for k, v in spec.box.items()},
        "diverged_samples": int(np.sum(mc >= DIVERGED_COST)),
        "found_diverged": int(np.sum(o.found_cost >= DIVERGED_COST)),
        "worst_sampled_within_bounds": sampled(int(finite[0])),
        "worst_sampled": sampled(int(o.order[0])),
        "worst_found": {
            "start_sample": int(o.start_samples[worst]),
            "cost": float(o.found_cost[worst]),
            "params": {k: float(o.found_values[worst, i]) for i, k in enumerate(names)},
        },
        "simulations": {
            "monte_carlo": study.sampler.samples,
            # Each step's costs come with their gradient (one program): no forward-only loops. The
            # key stays, so the report reads alike the run folders whose searches count some.
            "search_forward": 0,
            "search_gradient": spec.starts * (spec.steps + 1),
            "verification": 2 * spec.starts,
        },
        "starts": spec.starts,
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "gradient_window": spec.gradient_window,
        "monte_carlo_wall_s": o.monte_carlo_s,
        "search_wall_s": o.search_s,
    }
    spec.out.mkdir(parents=True, exist_ok=True)
    write_csv_atomic(cases, spec.out / "cases.csv")
    write_csv_atomic(o.curve, spec.out / "curve.csv")
    write_atomic(spec.out / "summary.json", json.dumps(summary, indent=2).encode())
    return WorstCaseResult(
        controller=spec.controller,
        cases=cases,
        curve=o.curve,
        worst_sampled=summary["worst_sampled"],
        worst_found=summary["worst_found"],
        simulations=summary["simulations"],
        out=spec.out,
    )
