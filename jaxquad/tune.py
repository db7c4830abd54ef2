"""Gain tuning by gradient descent through the closed loop (``jaxquad tune``).

One controller of a study is tuned on a *training* batch of the study's
sampled plants and scenarios (the study's design drawn with ``seed``) and
judged on a *held-out* batch drawn with another seed (``test_seed``, default
``seed + 1``), so the reported improvement is not the training fit.

The objective is a risk measure (mean, p95 or CVaR, :mod:`jaxquad.objective`)
of the per-sample tracking cost over the batch. Its gradient comes from
``jax.grad`` through the vmapped closed loop (the QP by implicit
differentiation, :mod:`jaxquad.qp`). Each step is one jitted
``value_and_grad``: compiled once, reused for every step (the parameters are
traced leaves; ``TRACE_COUNT`` lets the tests check it).

Gradients are truncated every ``gradient_window`` samples (default
:data:`DEFAULT_GRADIENT_WINDOW`, measured below): the full derivative of a
150-sample loop of these saturated, switching controllers overflows for some
plants, while the windowed one stays informative.

Parameters stay valid by construction: positive ones (Q and W diagonals,
sigma, PID gains) are optimised as logarithms, the observer pole Lambda as
``atanh(lambda)`` so that ``|lambda| < 1``. Optimiser: optax Adam on those
coordinates, after clipping the gradient to a global norm (``clip``, default
1): a second guard, bounding the step whatever the gradient's size.
Non-finite gradients skip the
step (``optax.apply_if_finite``) and are counted. Every step's objective,
gradient norm (before clipping) and parameters go to ``curve.csv``.

Outputs in ``out`` (default ``runs/<study>/tuning``): ``tuned.toml`` (the
tuned controller as a study table), ``tuned-study.toml`` (the study with that
table added, so ``jaxquad sweep`` compares before and after), ``curve.csv`` and
``learning-curve.png``, ``heldout/`` (a sweep run folder of the original and the
tuned controller on the held-out batch) and ``summary.json``.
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

from jaxquad.objective import OBJECTIVES
from jaxquad.study import Study, StudyError, load_study

#: Tunable parameters per controller family, with their transform to unconstrained coordinates.
TUNABLE = {
    "mpc": {"q": "log", "w": "log", "observer_lambda": "atanh", "sigma_deg": "log"},
    "pid": {"kp": "log", "ki": "log", "kd": "log"},
}
DEFAULT_PARAMS = {"mpc": ("q", "w"), "pid": ("kp", "ki", "kd")}
TRACE_COUNT = {"n": 0}
#: Truncated backpropagation window, samples (2 s at dt = 0.2 s). Measured on 16 paper-inertia plants,
#: DO-AFMPC, float32, d J / d Q over 150 samples: median / max gradient norm 2.6e-3 / inf with the
#: full derivative, 7.8e-4 / 4.5e7 with a 50-sample window, 7.8e-4 / 122 at 25, 3.2e-4 / 2.0e-2 at
#: 10. The loops are locally very sensitive (the implicit gradient matches central differences only
#: for steps below ~1e-8; README, "Gradients through the closed loop"), so the full derivative says
#: little about larger steps.
DEFAULT_GRADIENT_WINDOW = 10


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What :func:`run_tune` returns: ``before`` / ``after`` parameter values, the learning ``curve``,
    the held-out objective before and after, the held-out sweep ``heldout`` (both controllers), and
    the output folder."""

    controller: str
    tuned_name: str
    before: dict
    after: dict
    curve: pd.DataFrame
    heldout_objective_before: float
    heldout_objective_after: float
    heldout: pd.DataFrame
    out: Path


def _family(ctype: str) -> str:
    return "pid" if ctype == "pid" else "mpc"


def _forward(kind: str, value):
    import jax.numpy as jnp

    return jnp.log(value) if kind == "log" else jnp.arctanh(value)


def _inverse(kind: str, theta):
    import jax.numpy as jnp

    return jnp.exp(theta) if kind == "log" else jnp.tanh(theta)


def _check_params(study: Study, controller: str, params) -> tuple[str, ...]:
    family = _family(study.controller(controller).type)
    allowed = TUNABLE[family]
    params = tuple(params) if params else DEFAULT_PARAMS[family]
    for p in params:
        if p not in allowed:
            raise StudyError(
                f"--params: {p!r} cannot be tuned on {controller} ({study.controller(controller).type}); "
                f"allowed: {', '.join(allowed)}"
            )
        if f"{controller}.{p}" in study.uncertain_dict:
            raise StudyError(f"--params: {p!r} is sampled by the study ([uncertain.{controller}.{p}])")
    if len(set(params)) != len(params):
        raise StudyError(f"--params: repeated names in {', '.join(params)}")
    return params


def _pick_controller(study: Study, controller: str | None) -> str:
    if controller is None:
        return "do-afmpc" if "do-afmpc" in study.controller_names else study.controller_names[0]
    if controller not in study.controller_names:
        raise StudyError(
            f"--controller: {controller!r} is not in the study; allowed: {', '.join(study.controller_names)}"
        )
    return controller


def _batch(study: Study, controller: str, samples: int, seed: int):
    from jaxquad.sampling import draw_design
    from jaxquad.sweep import build_inputs

    design = draw_design(study.with_overrides(samples=samples, seed=seed))
    return build_inputs(study, controller, design, np.arange(samples))


def loss_function(params: tuple[str, ...], transforms: dict, objective: str, gradient_window: int | None):
    """``loss(theta, ctrl, scen, plant) -> (objective, (costs, diverged))`` for a batched controller
    ``ctrl`` whose ``params`` are replaced by the (unbatched) values decoded from ``theta``; gradients
    truncated every ``gradient_window`` samples (see :func:`jaxquad.simulate.simulate`)."""
    import jax
    import jax.numpy as jnp

    from jaxquad._pytree import replace
    from jaxquad.objective import risk, tracking_cost
    from jaxquad.simulate import simulate

    def loss(theta, ctrl, scen, plant):
        TRACE_COUNT["n"] += 1
        n = plant.inertia.shape[0]
        values = {p: _inverse(transforms[p], theta[p]) for p in params}
        ctrl = replace(ctrl, **{p: jnp.broadcast_to(v, (n, *jnp.shape(v))) for p, v in values.items()})
        run = functools.partial(simulate, gradient_window=gradient_window)
        metrics = jax.vmap(run)(ctrl, scen, plant).metrics
        costs = tracking_cost(metrics)
        return risk(costs, objective), (costs, metrics.diverged)

    return loss


def run_tune(
    study: Study | str | Path,
    *,
    controller: str | None = None,
    params: list[str] | tuple[str, ...] | None = None,
    objective: str = "mean",
    train_samples: int = 64,
    test_samples: int = 256,
    steps: int = 40,
    learning_rate: float = 0.05,
    clip: float = 1.0,
    gradient_window: int | None = DEFAULT_GRADIENT_WINDOW,
    seed: int | None = None,
    test_seed: int | None = None,
    out: str | Path | None = None,
    progress: bool = True,
) -> TuneResult:
    """Tune ``params`` of one of the study's controllers; see the module docstring.

    Raises:
        StudyError: a bad study or option (named), before anything is written.
    """
    from jaxquad.study import _check_int

    path = None
    if not isinstance(study, Study):
        path = Path(study)
        study = load_study(path)
    controller = _pick_controller(study, controller)
    params = _check_params(study, controller, params)
    if objective not in OBJECTIVES:
        raise StudyError(f"--objective: must be one of {', '.join(OBJECTIVES)}; got {objective!r}")
    _check_int("--train-samples", train_samples, 2, 100_000)
    _check_int("--test-samples", test_samples, 2, 1_000_000)
    _check_int("--steps", steps, 1, 100_000)
    if gradient_window is not None:
        _check_int("--gradient-window", gradient_window, 1, 100_000)
    for key, v in (("--learning-rate", learning_rate), ("--clip", clip)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise StudyError(f"{key}: must be a positive number, got {v!r}")
    seed = study.sampler.seed if seed is None else _check_int("--seed", seed, 0, 2**32 - 1)
    test_seed = seed + 1 if test_seed is None else _check_int("--test-seed", test_seed, 0, 2**32 - 1)
    if test_seed == seed:
        raise StudyError("--test-seed: must differ from --seed (the held-out batch must be new plants)")
    tuned_name = f"{controller}-tuned"
    if tuned_name in study.controller_names:
        raise StudyError(f"controllers.{tuned_name}: the study already has it; rename it or tune another")
    if path is None:
        raise StudyError("study: run_tune needs the study file (tuned-study.toml extends its text)")
    out = Path(out) if out is not None else Path("runs") / study.name / "tuning"
    if (out / "summary.json").exists():
        raise StudyError(f"--out: {out} already holds a tuning run; choose another folder or remove it")

    from jaxquad.sweep import study_precision

    with study_precision(study):
        return _tune(
            study, path, controller, tuned_name, params, objective, train_samples, test_samples, steps,
            learning_rate, clip, gradient_window, seed, test_seed, out, progress,
        )  # fmt: skip


def _tune(
    study, path, controller, tuned_name, params, objective, train_samples, test_samples, steps,
    learning_rate, clip, gradient_window, seed, test_seed, out, progress,
):  # fmt: skip
    import jax
    import jax.numpy as jnp
    import optax

    from jaxquad.storage import write_atomic, write_csv_atomic
    from jaxquad.sweep import run_sweep

    transforms = {p: TUNABLE[_family(study.controller(controller).type)][p] for p in params}
    ctrl, scen, plant = _batch(study, controller, train_samples, seed)
    start = {p: np.asarray(getattr(ctrl, p))[0] for p in params}  # the study's values, sample 0
    for p, v in start.items():
        if transforms[p] == "log" and np.any(v <= 0):
            raise StudyError(
                f"--params: {p} = {v.tolist()} must be > 0 to be tuned (it is optimised as a log)"
            )
    theta = {p: _forward(transforms[p], jnp.asarray(v)) for p, v in start.items()}
    loss = loss_function(params, transforms, objective, gradient_window)
    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    optimiser = optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate)), 10
    )
    opt_state = optimiser.init(theta)

    @jax.jit
    def update(theta, grads, opt_state):
        updates, opt_state = optimiser.update(grads, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state

    rows = []
    best = (math.inf, theta)
    t0 = time.perf_counter()
    with _bar(progress, steps, f"tune {controller}") as advance:
        for k in range(steps + 1):  # step `steps` only evaluates the final parameters
            (value, (costs, diverged)), grads = value_and_grad(theta, ctrl, scen, plant)
            value = float(value)
            grad_norm = float(optax.tree.norm(grads))
            row = {"step": k, "objective": value, "grad_norm": grad_norm, "diverged": int(np.sum(diverged))}
            for p in params:
                v = np.atleast_1d(np.asarray(_inverse(transforms[p], theta[p])))
                for i, x in enumerate(v):
                    row[f"{p}[{i}]" if v.size > 1 else p] = float(x)
            rows.append(row)
            if math.isfinite(value) and value < best[0]:
                best = (value, theta)
            if k == steps:
                break
            theta, opt_state = update(theta, grads, opt_state)
            advance(1, f"objective {value:.4g}  |grad| {grad_norm:.2g}")
    train_s = time.perf_counter() - t0
    curve = pd.DataFrame(rows)
    # The best training iterate (the last one is not always the lowest with a fixed step size).
    tuned = {p: np.asarray(_inverse(transforms[p], best[1][p]), np.float64) for p in params}

    out.mkdir(parents=True, exist_ok=True)
    fragment = _controller_table(study, controller, tuned_name, tuned)
    write_atomic(out / "tuned.toml", fragment.encode())
    tuned_study = out / "tuned-study.toml"
    write_atomic(
        tuned_study,
        Path(path).read_bytes()
        + f"\n# Added by `jaxquad tune` ({time.strftime('%Y-%m-%d')}).\n{fragment}".encode(),
    )
    write_csv_atomic(curve, out / "curve.csv")
    from jaxquad.report import figures

    write_atomic(out / "learning-curve.png", figures.png_bytes(figures.learning_curve(curve, objective)))

    # Held-out batch: a sweep of the original and the tuned controller on new plants (another seed).
    heldout = run_sweep(
        tuned_study,
        samples=test_samples,
        seed=test_seed,
        out=out / "heldout",
        controllers=[controller, tuned_name],
        progress=progress,
    )
    before_after = _heldout_objective(heldout, controller, tuned_name, objective)
    summary = {
        "study": study.name,
        "controller": controller,
        "tuned_controller": tuned_name,
        "params": list(params),
        "objective": objective,
        "train_samples": train_samples,
        "test_samples": test_samples,
        "seed": seed,
        "test_seed": test_seed,
        "steps": steps,
        "learning_rate": learning_rate,
        "clip": clip,
        "gradient_window": gradient_window,
        "before": {p: np.atleast_1d(v).tolist() for p, v in start.items()},
        "after": {p: np.atleast_1d(v).tolist() for p, v in tuned.items()},
        "train_objective_before": rows[0]["objective"],
        "train_objective_after": best[0],
        "heldout_objective_before": before_after[0],
        "heldout_objective_after": before_after[1],
        "heldout_diverged_before": int(heldout.loc[heldout.controller == controller, "diverged"].sum()),
        "heldout_diverged_after": int(heldout.loc[heldout.controller == tuned_name, "diverged"].sum()),
        "max_grad_norm": float(curve["grad_norm"].max()),
        "nonfinite_gradient_steps": int((~np.isfinite(curve["grad_norm"])).sum()),
        "closed_loop_gradient_evaluations": (steps + 1) * train_samples,
        "train_wall_s": train_s,
        "precision": study.precision,
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=2).encode())
    return TuneResult(
        controller=controller,
        tuned_name=tuned_name,
        before=start,
        after=tuned,
        curve=curve,
        heldout_objective_before=before_after[0],
        heldout_objective_after=before_after[1],
        heldout=heldout,
        out=out,
    )


def _heldout_objective(results: pd.DataFrame, before: str, after: str, objective: str) -> tuple[float, float]:
    """The objective of each controller on the held-out sweep, computed as in training (host side)."""
    import jax.numpy as jnp

    from jaxquad.objective import DIVERGED_COST, risk

    values = []
    for name in (before, after):
        g = results[results.controller == name].sort_values("sample")
        j = sum(g[f"rmse_{a}_rad"].to_numpy(np.float64) ** 2 for a in ("roll", "pitch", "yaw"))
        j = np.where(g["diverged"].to_numpy(bool) | ~np.isfinite(j), DIVERGED_COST, j)
        values.append(float(risk(jnp.asarray(j), objective)))
    return values[0], values[1]


def _toml_value(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(x) for x in np.asarray(v).tolist()) + "]"
    return repr(float(v)) if isinstance(v, float | np.floating) else str(v)


def _controller_table(study: Study, controller: str, name: str, tuned: dict) -> str:
    spec = study.controller(controller)
    options = {**spec.option_dict, **{p: np.atleast_1d(v) for p, v in tuned.items()}}
    if "sigma_deg" in tuned:
        options["sigma_deg"] = float(np.asarray(tuned["sigma_deg"]).ravel()[0])
    lines = [f'[controllers."{name}"]', f"type = {_toml_value(spec.type)}"]
    if spec.model != "nominal":
        lines.append(f"model = {_toml_value(spec.model)}")
    lines += [f"{k} = {_toml_value(v)}" for k, v in sorted(options.items())]
    return "\n".join(lines) + "\n"


class _bar:
    """A rich progress bar over optimiser steps (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, label: str):
        self.enabled, self.total, self.label = enabled, total, label

    def __enter__(self):
        if not self.enabled:
            return lambda k, text="": None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[status]}"),
            TimeRemainingColumn(),
        )
        self.bar.__enter__()
        task = self.bar.add_task(self.label, total=self.total, status="")
        return lambda k, text="": self.bar.update(task, advance=k, status=text)

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False
