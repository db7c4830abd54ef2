"""Gain tuning by gradient descent through the closed loop (``jaxquad tune``).

One controller of a study is tuned on a *training* batch of the study's sampled plants and
scenarios (the study's design drawn with ``seed``) and judged on a *held-out* batch drawn with
another seed (``test_seed``, default ``seed + 1``), so the reported improvement is not the
training fit.

The objective is a risk measure (mean, p95 or CVaR, :mod:`jaxquad.objective`) of the per-sample
tracking cost over the batch, with ``chatter_weight`` times the input's squared chatter added
(:func:`jaxquad.objective.cost`; 0 by default: tracking alone). Its gradient comes from ``jax.grad``
through the vmapped closed loop (the QP by implicit differentiation, :mod:`jaxquad.qp`). Each step is
one jitted ``value_and_grad``: compiled once, reused for every step (the parameters are traced leaves).

Gradients are truncated every ``gradient_window`` samples (default
:data:`jaxquad.search.options.DEFAULT_GRADIENT_WINDOW`,
whose comment gives the figures): the full derivative of a 150-sample loop of these saturated,
switching controllers overflows for some plants, while the windowed one stays informative.

Parameters stay valid by construction: positive ones (Q and W diagonals, sigma, PID gains) are
optimised as logarithms, the observer pole Lambda as ``atanh(lambda)`` so that ``|lambda| < 1``.
A user controller's tunable parameters are its pytree's float fields (all but ``dt`` by default),
optimised as logarithms when every entry is positive at the start, else as they are; the tuned
values go to the tuned table's ``leaves``.
Optimiser: optax Adam on those coordinates, after clipping the gradient to a global norm (``clip``,
default 1): a second guard, bounding the step whatever the gradient's size. Every step's objective,
gradient norm (before clipping) and parameters go to ``curve.csv``.

A non-finite step (objective or gradient; :class:`NonFiniteStep` says which, for which parameters,
with how many training loops diverged) is not taken: the gains and Adam's state are kept. Every
later step would then start from the same gains on the same batch and repeat it, so the descent
stops there: the remaining steps are counted as non-finite, and the tuned gains are the best
iterate before it (:attr:`TuneResult.nonfinite`, ``summary.json``'s ``nonfinite``). When the
first step cannot be taken (non-finite at the study's gains, or every training loop diverged:
a constant J, a zero gradient) no step ever could: :func:`run_tune` raises
:class:`jaxquad.errors.TuningError` and writes nothing.

Outputs in ``out`` (default ``runs/<study>/tuning``): ``tuned.toml`` (the tuned controller as a
study table), ``tuned-study.toml`` (the study with that table added and its own name,
``<study>-tuned``, so ``jaxquad sweep`` compares before and after in a run folder of its own),
``curve.csv`` and ``learning-curve.png``, ``heldout/`` (a sweep run folder of the original and the
tuned controller on the held-out batch) and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import time
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pandas as pd

from jaxquad._pytree import replace
from jaxquad.controllers.user import UserController, float_leaves, with_leaves
from jaxquad.dynamics import AXES
from jaxquad.errors import TuningError
from jaxquad.objective import OBJECTIVES, chatter_bound, cost, risk, tracking_cost
from jaxquad.report import figures
from jaxquad.search.options import TuneOptions
from jaxquad.simulate import simulate
from jaxquad.study.controllers import add_named_controller, build_controller
from jaxquad.study.design import draw_design
from jaxquad.study.errors import OptionError, StudyError, integer, number, options, positive
from jaxquad.study.parameters import family
from jaxquad.study.parse import load_study, read_study_text, study_folder, study_from_text
from jaxquad.study.spec import MAX_SEED, Study
from jaxquad.sweep.engine import run_sweep
from jaxquad.sweep.inputs import loop_inputs
from jaxquad.sweep.progress import ProgressBar
from jaxquad.sweep.runtime import precision
from jaxquad.sweep.storage import check_new_output, write_atomic, write_csv_atomic

#: Tunable parameters per controller family, with their transform to unconstrained coordinates.
TUNABLE = {
    "mpc": {"q": "log", "w": "log", "observer_lambda": "atanh", "sigma_deg": "log"},
    "pid": {"kp": "log", "ki": "log", "kd": "log"},
}
DEFAULT_PARAMS = {"mpc": ("q", "w"), "pid": ("kp", "ki", "kd")}


@dataclasses.dataclass(frozen=True, kw_only=True)
class TuneSpec(TuneOptions):
    """A tuning run: the study and its text, and the options of :func:`run_tune` (checked and
    completed by :func:`_checked`: ``controller``, ``params``, the seeds and ``out`` are filled in)."""

    study: Study
    study_text: str
    root: Path | None
    tuned_name: str = ""

    @property
    def transforms(self) -> dict[str, str]:
        spec = self.study.controller(self.controller)
        if spec.user:
            leaves = user_leaves(self.study, self.controller)
            return {p: "log" if np.all(leaves[p] > 0) else "identity" for p in self.params}
        return {p: TUNABLE[family(spec.type)][p] for p in self.params}


@dataclasses.dataclass(frozen=True)
class NonFiniteStep:
    """The optimiser step the descent stopped at: its objective or gradient is not finite.

    Attributes:
        step: the step (0 is the study's gains).
        steps: the run's steps; ``steps - step`` were not taken (:attr:`not_taken`).
        part: ``"objective"`` (J itself) or ``"gradient"`` (d J / d theta, with a finite J).
        value: J at that step (rad^2), finite or not.
        params: the parameters whose derivative is not finite (all, when J is not).
        kind: ``"nan"`` or ``"inf"`` (a NaN anywhere makes it ``"nan"``).
        diverged: training loops that diverged at that step, of ``samples``.
        nonfinite_costs: training loops whose cost J is not finite, of ``samples``.
        samples: the training batch.
    """

    step: int
    steps: int
    part: str
    value: float
    params: tuple[str, ...]
    kind: str
    diverged: int
    nonfinite_costs: int
    samples: int

    @property
    def not_taken(self) -> int:
        return self.steps - self.step

    @property
    def cause(self) -> str:
        """What was not finite, in words."""
        loops = f"{self.diverged} of {self.samples} training loops diverged"
        if self.part == "objective":
            costs = f"{self.nonfinite_costs} of {self.samples} costs non-finite"
            return f"the objective J is {self.kind} ({costs}; {loops})"
        finite = f"a finite J = {self.value:.6g} rad^2"
        return f"d J / d {', '.join(self.params)} is {self.kind} with {finite} ({loops})"

    def to_json(self) -> dict:
        value = self.value if math.isfinite(self.value) else None  # JSON has no NaN
        return {**dataclasses.asdict(self), "value": value, "not_taken": self.not_taken, "cause": self.cause}


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What :func:`run_tune` returns: ``before`` / ``after`` parameter values, the learning ``curve``,
    the held-out objective before and after, the held-out sweep ``heldout`` (both controllers), and
    the output folder; ``best_step``, the step whose gains are ``after`` (0: no step lowered the
    training objective), and ``nonfinite``, the step the descent stopped at, or None."""

    controller: str
    tuned_name: str
    before: dict
    after: dict
    curve: pd.DataFrame
    heldout_objective_before: float
    heldout_objective_after: float
    heldout: pd.DataFrame
    out: Path
    best_step: int = 0
    nonfinite: NonFiniteStep | None = None

    @property
    def nonfinite_steps(self) -> int:
        """Steps not taken because the objective or its gradient was not finite."""
        return 0 if self.nonfinite is None else self.nonfinite.not_taken


def _forward(kind: str, value):
    return {"log": jnp.log, "atanh": jnp.arctanh, "identity": jnp.asarray}[kind](value)


def _inverse(kind: str, theta):
    return {"log": jnp.exp, "atanh": jnp.tanh, "identity": jnp.asarray}[kind](theta)


def user_leaves(study: Study, controller: str) -> dict[str, np.ndarray]:
    """A user controller's float fields as the study builds it (float64), but its ``dt``."""
    with jax.enable_x64(True):
        ctrl = build_controller(study.controller(controller), dtype=np.float64, dt=study.scenario.dt)
    return {k: np.asarray(v) for k, v in float_leaves(ctrl).items() if k != "dt"}


def _leaf(ctrl, name: str):
    return float_leaves(ctrl)[name] if isinstance(ctrl, UserController) else getattr(ctrl, name)


def _with(ctrl, values: dict):
    return with_leaves(ctrl, **values) if isinstance(ctrl, UserController) else replace(ctrl, **values)


def pick_controller(study: Study, controller: str | None) -> str:
    """The study's controller ``controller``; by default do-afmpc, else the first."""
    if controller is None:
        return "do-afmpc" if "do-afmpc" in study.controller_names else study.controller_names[0]
    if controller not in study.controller_names:
        raise StudyError(
            "controller", f"{controller!r} is not in the study; allowed: {', '.join(study.controller_names)}"
        )
    return controller


def _check_params(study: Study, controller: str, params) -> tuple[str, ...]:
    if study.controller(controller).user:
        allowed = tuple(user_leaves(study, controller))
        default = allowed
    else:
        fam = family(study.controller(controller).type)
        allowed, default = tuple(TUNABLE[fam]), DEFAULT_PARAMS[fam]
    params = tuple(params) if params else default
    for p in params:
        if p not in allowed:
            raise StudyError(
                "params",
                f"{p!r} cannot be tuned on {controller} ({study.controller(controller).type}); "
                f"allowed: {', '.join(allowed)}",
            )
        if f"{controller}.{p}" in study.uncertain_dict:
            raise StudyError("params", f"{p!r} is sampled by the study ([uncertain.{controller}.{p}])")
    if len(set(params)) != len(params):
        raise StudyError("params", f"repeated names in {', '.join(params)}")
    return params


def tuned_study_text(text: str, name: str, fragment: str, root: Path | None = None) -> str:
    """The study file ``text`` renamed ``name`` (its top-level ``name`` key replaced, or added) with
    the tuned controller's table ``fragment`` appended: a study of its own, with its own run folder.
    ``root``: the folder the study found its files and modules in, which the new file (elsewhere)
    names as its ``root``."""
    head, rest = re.match(r"(?s)(.*?)(^\s*\[.*|\Z)", text, re.M).groups()
    for key, value in (("name", name), ("root", None if root is None else str(root))):
        if value is None:
            continue
        line = f"{key} = {json.dumps(value)}"
        head, count = re.subn(rf"(?m)^\s*{key}\s*=.*$", line, head, count=1)
        if not count:
            head = f"{line}\n{head}"
    return f"{head}{rest}\n# Added by `jaxquad tune` ({time.strftime('%Y-%m-%d')}).\n{fragment}"


def run_tune(study: str | Path, **asked) -> TuneResult:
    """Tune ``params`` of one of the study's controllers; see the module docstring.

    Args:
        study: the study file (``tuned-study.toml`` extends its text).
        **asked: the options, fields of :class:`jaxquad.search.options.TuneOptions` (``steps``,
            ``seed``, ...; their defaults and help texts are the command line's).

    Raises:
        StudyError: a bad study (named by its key) or option (an OptionError, named by its keyword),
            before anything is written.
        TuningError: not one step can be taken from the study's gains (see the module docstring),
            before anything is written.
    """
    given = TuneOptions(**asked)  # an unknown keyword is a TypeError, as for any function
    controller = given.controller
    text = read_study_text(study)
    base = Path(study).resolve().parent
    parsed = study_from_text(text, name=Path(study).stem, base=base)
    parsed, added = add_named_controller(parsed, controller)
    if added is not None:  # the tuned study compares it too: its table joins the study's text
        note = f"# Added by `jaxquad tune`: {controller}, the controller it was asked to tune."
        text = f"{text.rstrip()}\n\n{note}\n{user_table(added, added.name)}"
        parsed, controller = study_from_text(text, name=Path(study).stem, base=base), added.name
    # Only a study with files of its own needs its folder named in the tuned study (written elsewhere).
    own_files = (
        any(c.user for c in parsed.controllers)
        or parsed.scenario.reference_signal
        or parsed.scenario.disturbance_signal
    )
    root = study_folder(tomllib.loads(text), base) if own_files else None
    fields = {f.name: getattr(given, f.name) for f in dataclasses.fields(TuneOptions)}
    with options():
        spec = _checked(
            TuneSpec(**{**fields, "controller": controller}, study=parsed, study_text=text, root=root)
        )
    with precision(parsed.precision):
        return _tune(spec)


def _checked(asked: TuneSpec) -> TuneSpec:
    """The options as asked (None: a default), checked (errors name the keyword), defaults filled in."""
    study = asked.study
    controller = pick_controller(study, asked.controller)
    if asked.objective not in OBJECTIVES:
        raise StudyError("objective", f"must be one of {', '.join(OBJECTIVES)}; got {asked.objective!r}")
    if asked.gradient_window is not None:
        integer("gradient_window", asked.gradient_window, 1, 100_000)
    if number("chatter_weight", asked.chatter_weight) < 0:
        raise StudyError("chatter_weight", f"must be >= 0, got {asked.chatter_weight!r}")
    seed = study.sampler.seed if asked.seed is None else integer("seed", asked.seed, 0, MAX_SEED)
    test_seed = seed + 1 if asked.test_seed is None else integer("test_seed", asked.test_seed, 0, MAX_SEED)
    if test_seed == seed:
        raise StudyError("test_seed", "must differ from seed (the held-out batch must be new plants)")
    for key, most in (("train_samples", 100_000), ("test_samples", 1_000_000)):
        n = integer(key, getattr(asked, key), 2, most)
        try:  # each batch is a design of the study (a Saltelli study has only some sizes)
            study.with_overrides(samples=n)
        except StudyError as e:
            raise StudyError(key, e.message) from None
    tuned_name = f"{controller}-tuned"
    if tuned_name in study.controller_names:
        raise StudyError(f"controllers.{tuned_name}", "the study already has it; rename it or tune another")
    out = Path(asked.out) if asked.out is not None else Path("runs") / study.name / "tuning"
    check_new_output(out, "summary.json", "tuning")
    integer("steps", asked.steps, 1, 100_000)
    return dataclasses.replace(
        asked,
        controller=controller,
        tuned_name=tuned_name,
        params=_check_params(study, controller, asked.params),
        seed=seed,
        test_seed=test_seed,
        out=out,
        learning_rate=positive("learning_rate", asked.learning_rate),
        clip=positive("clip", asked.clip),
        chatter_weight=float(asked.chatter_weight),
    )


def loss_function(spec: TuneSpec):
    """``loss(theta, inputs) -> (objective, (costs, diverged))`` for a batch ``inputs`` whose
    controller's tuned leaves are replaced by the (unbatched) values decoded from ``theta``;
    gradients truncated every ``gradient_window`` samples (:func:`jaxquad.simulate.simulate`)."""
    transforms = spec.transforms

    def loss(theta, inputs):
        n = inputs.plant.inertia.shape[0]
        values = {p: _inverse(transforms[p], theta[p]) for p in spec.params}
        ctrl = _with(
            inputs.controller, {p: jnp.broadcast_to(v, (n, *jnp.shape(v))) for p, v in values.items()}
        )
        run = functools.partial(simulate, gradient_window=spec.gradient_window)
        metrics = jax.vmap(run)(ctrl, inputs.scenario, inputs.plant).metrics
        # The bound only with a weight: without one the loss is the tracking cost alone.
        weighted = spec.chatter_weight
        bound = chatter_bound(inputs.controller.limits.du_max, inputs.scenario.dt) if weighted else None
        costs = tracking_cost(metrics, chatter_weight=spec.chatter_weight, bound=bound)
        return risk(costs, spec.objective), (costs, metrics.diverged)

    return loss


def _training_batch(spec: TuneSpec):
    study = spec.study.with_overrides(samples=spec.train_samples, seed=spec.seed)
    return loop_inputs(study, spec.controller, draw_design(study), np.arange(spec.train_samples))


@dataclasses.dataclass(frozen=True)
class _Descent:
    curve: pd.DataFrame
    start: dict  # the study's values
    tuned: dict  # the best iterate's
    best: float  # its training objective
    best_step: int
    nonfinite: NonFiniteStep | None


def _nonfinite(spec: TuneSpec, k: int, value: float, grads: dict, costs, diverged) -> NonFiniteStep | None:
    """Step ``k``'s non-finite objective or gradient, or None when both are finite."""
    bad = [p for p in spec.params if not np.all(np.isfinite(np.asarray(grads[p])))]
    if math.isfinite(value) and not bad:
        return None
    part = "gradient" if math.isfinite(value) else "objective"
    numbers = [value] if part == "objective" else [np.asarray(grads[p]) for p in bad]
    return NonFiniteStep(
        step=k,
        steps=spec.steps,
        part=part,
        value=value,
        params=tuple(spec.params if part == "objective" else bad),
        kind="nan" if any(np.isnan(v).any() for v in numbers) else "inf",
        diverged=int(np.sum(diverged)),
        nonfinite_costs=int(np.sum(~np.isfinite(np.asarray(costs)))),
        samples=spec.train_samples,
    )


def _cannot_start(spec: TuneSpec, why: str, tries: str) -> TuningError:
    return TuningError(
        f"controllers.{spec.controller}",
        f"no gradient step can be taken from the study's gains: {why}, and every step would repeat it "
        f"(the same gains on the same training batch); nothing was written. Try {tries}",
    )


def _descend(spec: TuneSpec, inputs) -> _Descent:
    """Adam from the study's values, stopped at a non-finite step (see the module docstring)."""
    transforms = spec.transforms
    start = {p: np.asarray(_leaf(inputs.controller, p))[0] for p in spec.params}  # sample 0's: the study's
    for p, v in start.items():
        if transforms[p] == "log" and np.any(v <= 0):
            raise OptionError(
                "params", f"{p} = {v.tolist()} must be > 0 to be tuned (it is optimised as a log)"
            )
    theta = {p: _forward(transforms[p], jnp.asarray(v)) for p, v in start.items()}
    value_and_grad = jax.jit(jax.value_and_grad(loss_function(spec), has_aux=True))
    optimiser = optax.chain(optax.clip_by_global_norm(spec.clip), optax.adam(spec.learning_rate))
    opt_state = optimiser.init(theta)

    @jax.jit
    def update(theta, grads, opt_state):
        # optax's bias correction raises a Python float to an int32 step count, which JAX's strict
        # dtype promotion (a caller's setting, the tests') refuses: optax's own arithmetic, as written.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = optimiser.update(grads, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state

    rows, best, stop = [], (math.inf, theta, 0), None
    with ProgressBar(spec.progress, total=spec.steps, label=f"tune {spec.controller}") as bar:
        bar.status("compiling")
        for k in range(spec.steps + 1):  # step `steps` only evaluates the final parameters
            (value, (costs, diverged)), grads = value_and_grad(theta, inputs)
            value, grad_norm = float(value), float(optax.tree.norm(grads))
            row = {"step": k, "objective": value, "grad_norm": grad_norm, "diverged": int(np.sum(diverged))}
            for p in spec.params:
                v = np.atleast_1d(np.asarray(_inverse(transforms[p], theta[p])))
                row.update({f"{p}[{i}]" if v.size > 1 else p: float(x) for i, x in enumerate(v)})
            rows.append(row)
            if math.isfinite(value) and value < best[0]:
                best = (value, theta, k)
            if k == spec.steps:
                break
            stop = _nonfinite(spec, k, value, grads, costs, diverged)
            if stop is not None and k == 0:
                raise _cannot_start(
                    spec,
                    f"at step 0 {stop.cause}",
                    f"a shorter gradient_window (now {spec.gradient_window}), other params, or check the "
                    "study's plants with a sweep (jaxquad sweep): a diverged loop can leak a NaN into "
                    "the gradient",
                )
            if stop is not None:  # the same gains would give the same step: stop (module docstring)
                break
            if k == 0 and row["diverged"] == spec.train_samples:
                raise _cannot_start(
                    spec,
                    f"every one of the {spec.train_samples} training loops diverged, so J is the constant "
                    f"penalty ({float(np.max(costs)):g} rad^2) and its gradient zero",
                    "checking the study's plants with a sweep (jaxquad sweep), or starting from gains "
                    "that keep some loops within bounds",
                )
            theta, opt_state = update(theta, grads, opt_state)
            bar.advance(1, f"objective {value:.4g}  |grad| {grad_norm:.2g}")
    # The best training iterate (the last one is not always the lowest with a fixed step size).
    tuned = {p: np.asarray(_inverse(transforms[p], best[1][p]), np.float64) for p in spec.params}
    return _Descent(pd.DataFrame(rows), start, tuned, best[0], best[2], stop)


def _tune(spec: TuneSpec) -> TuneResult:
    t0 = time.perf_counter()
    descent = _descend(spec, _training_batch(spec))
    curve, start, tuned, best = descent.curve, descent.start, descent.tuned, descent.best
    train_s = time.perf_counter() - t0

    out = spec.out
    out.mkdir(parents=True, exist_ok=True)
    fragment = _controller_table(spec.study, spec.controller, spec.tuned_name, tuned)
    write_atomic(out / "tuned.toml", fragment.encode())
    tuned_text = tuned_study_text(spec.study_text, f"{spec.study.name}-tuned", fragment, spec.root)
    tomllib.loads(tuned_text)  # the file written must read back
    tuned_study = out / "tuned-study.toml"
    write_atomic(tuned_study, tuned_text.encode())
    write_csv_atomic(curve, out / "curve.csv")
    write_atomic(out / "learning-curve.png", figures.png_bytes(figures.learning_curve(curve, spec.objective)))

    # Held-out batch: a sweep of the original and the tuned controller on new plants (another seed).
    heldout = run_sweep(
        load_study(tuned_study),
        samples=spec.test_samples,
        seed=spec.test_seed,
        out=out / "heldout",
        controllers=[spec.controller, spec.tuned_name],
        progress=spec.progress,
    ).results
    weighted = {"chatter_weight": spec.chatter_weight, "bound": _chatter_bound(spec.study)}
    before, after = (
        heldout_objective(heldout, c, spec.objective, **weighted) for c in (spec.controller, spec.tuned_name)
    )
    diverged = {
        c: int(heldout.loc[heldout.controller == c, "diverged"].sum())
        for c in (spec.controller, spec.tuned_name)
    }
    summary = {
        "study": spec.study.name,
        "controller": spec.controller,
        "tuned_controller": spec.tuned_name,
        "params": list(spec.params),
        "objective": spec.objective,
        "chatter_weight": spec.chatter_weight,
        "train_samples": spec.train_samples,
        "test_samples": spec.test_samples,
        "seed": spec.seed,
        "test_seed": spec.test_seed,
        "steps": spec.steps,
        "learning_rate": spec.learning_rate,
        "clip": spec.clip,
        "gradient_window": spec.gradient_window,
        "before": {p: np.atleast_1d(v).tolist() for p, v in start.items()},
        "after": {p: np.atleast_1d(v).tolist() for p, v in tuned.items()},
        "train_objective_before": float(curve["objective"].iloc[0]),
        "train_objective_after": best,
        "heldout_objective_before": before,
        "heldout_objective_after": after,
        "heldout_diverged_before": diverged[spec.controller],
        "heldout_diverged_after": diverged[spec.tuned_name],
        "max_grad_norm": float(curve["grad_norm"].max()),
        "best_step": descent.best_step,
        "nonfinite_gradient_steps": 0 if descent.nonfinite is None else descent.nonfinite.not_taken,
        "nonfinite": None if descent.nonfinite is None else descent.nonfinite.to_json(),
        "closed_loop_gradient_evaluations": len(curve) * spec.train_samples,
        "train_wall_s": train_s,
        "precision": spec.study.precision,
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=2).encode())
    return TuneResult(
        controller=spec.controller,
        tuned_name=spec.tuned_name,
        before=start,
        after=tuned,
        curve=curve,
        heldout_objective_before=before,
        heldout_objective_after=after,
        heldout=heldout,
        out=out,
        best_step=descent.best_step,
        nonfinite=descent.nonfinite,
    )


def _chatter_bound(study: Study) -> float:
    """:func:`jaxquad.objective.chatter_bound` of the study's input limits and sample time."""
    sc = study.scenario
    du_max = np.asarray(sc.airframe.input_limits(sc.limits).du_max, np.float64)
    return float(chatter_bound(du_max, np.asarray(sc.dt, np.float64)))


def heldout_objective(
    results: pd.DataFrame, controller: str, objective: str, *, chatter_weight: float = 0.0, bound: float = 0.0
) -> float:
    """The objective of ``controller`` on a sweep's results, by the cost and risk of training (in
    float64: the stored metrics are exact in it, whatever the study's precision); ``chatter_weight``
    and ``bound`` as :func:`jaxquad.objective.cost` takes them."""
    g = results[results.controller == controller].sort_values("sample")
    per_axis = lambda stem, unit: np.stack(  # noqa: E731
        [g[f"{stem}_{a}_{unit}"].to_numpy(np.float64) for a in AXES], axis=-1
    )
    chatter = per_axis("chatter", "nmps") if chatter_weight else None
    with precision("float64"):
        costs = cost(
            jnp.asarray(per_axis("rmse", "rad")),
            jnp.asarray(g["diverged"].to_numpy(bool)),
            chatter_nmps=None if chatter is None else jnp.asarray(chatter),
            chatter_weight=chatter_weight,
            bound=jnp.asarray(bound),
        )
        return float(risk(costs, objective))


def user_table(spec, name: str, leaves: dict | None = None) -> str:
    """The study table of a user controller ``spec`` named ``name``, with ``leaves`` set."""
    lines = [f'[controllers."{name}"]', f"type = {_toml_value(spec.type)}"]
    if spec.type == "python":
        lines.append(f"factory = {_toml_value(spec.factory)}")
        opts = ", ".join(f"{k} = {_toml_value(v)}" for k, v in spec.options)
        lines.append(f"options = {{ {opts} }}" if opts else "options = {}")
    else:
        lines += [f"{k} = {_toml_value(v)}" for k, v in spec.options]
    if leaves:
        lines.append(f'[controllers."{name}".leaves]')
        lines += [f"{k} = {_toml_value(v)}" for k, v in sorted(leaves.items())]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, np.ndarray) and v.ndim == 0:
        return _toml_value(v.item())
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(x) for x in np.asarray(v).tolist()) + "]"
    return repr(float(v)) if isinstance(v, float | np.floating) else str(v)


def _controller_table(study: Study, controller: str, name: str, tuned: dict) -> str:
    spec = study.controller(controller)
    if spec.user:
        return user_table(spec, name, {**spec.leaves_dict, **{p: np.asarray(v) for p, v in tuned.items()}})
    options = {**spec.option_dict, **{p: np.atleast_1d(v) for p, v in tuned.items()}}
    if "sigma_deg" in tuned:
        options["sigma_deg"] = float(np.asarray(tuned["sigma_deg"]).ravel()[0])
    lines = [f'[controllers."{name}"]', f"type = {_toml_value(spec.type)}"]
    if spec.model != "nominal":
        lines.append(f"model = {_toml_value(spec.model)}")
    lines += [f"{k} = {_toml_value(v)}" for k, v in sorted(options.items())]
    return "\n".join(lines) + "\n"
