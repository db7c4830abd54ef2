"""Tracking MPC family: linear MPC, AFMPC and DO-AFMPC (paper Section 4).

One controller, three configurations (note 12):

- ``mpc``: a single linear model at hover (operating point 5), fixed Np = 10.
- ``afmpc``: the T-S fuzzy model of Table 2 + the adaptive horizon.
- ``do_afmpc``: AFMPC + the disturbance observer and its compensation.

The three differ in leaves only (the active rules, ``adaptive``, ``observer``, the horizons), not in
shapes or static fields: the linear MPC's one rule is the hover rule of a nine-rule base with the
other eight inactive, and it predicts over AFMPC's Np_max = 20 with the steps beyond its Np = 10
masked. So one compiled program serves all three (the first run of a study compiles one MPC
instead of three), and a sweep may mix them.

Each sample: blend the model at the measured state (frozen over the horizon,
note 10), estimate the disturbance, adapt Np, condense the cost over Np_max
with the steps beyond Np masked, solve the QP for the feedback moves u_c, and
apply u = sat(u_c(k) + u_d) with u_d = -d_hat.

Constraints (note 8) are on the applied input u = u_c + u_d, so the QP
bounds on u_c are shifted by u_d; the rate rows compare the first move with
the previously applied input. The decision is U = [u_c(k), ..., u_c(k+Nc-1)];
with G_Z = B_Z the compensation cancels d_hat in the prediction, so it
predicts with u_c alone, and W penalises u_c (penalising u would make the
controller fight its own compensation).

Where the paper leaves a choice open, each reading is an option (the first value of each is the
default; docs/paper-notes.md says which is which). They are boolean leaves, not static fields, so a
study may compare readings without recompiling:

- ``horizon_update``: ``before-solve`` adapts Np from e(k), then solves step k's QP with the new Np;
  ``after-solve`` solves with the current Np and adapts it for k+1.
- ``input_weight``: ``feedback`` (W on u_c) or ``applied`` (W on u = u_c + u_d).
- ``constraints``: ``applied`` (bounds on u = u_c + u_d) or ``feedback`` (the QP's bounds ignore
  u_d: u_c itself within the amplitude limits and the rate limit of the previously applied input;
  the applied input is still projected onto the limits).
- ``previous_input``: u(-1) ``zero``, or ``none`` (the first move limited in amplitude only).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._arrays import device_array
from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.choices import CONSTRAINTS, HORIZON_UPDATES, INPUT_WEIGHTS
from jaxquad.controllers.base import PREVIOUS_INPUTS, ControlOutput, check_reading, initial_input
from jaxquad.controllers.horizon import adapt_horizon
from jaxquad.dynamics import OUTPUT_INDEX
from jaxquad.fuzzy import (
    DEFAULT_SIGMA_DEG,
    HOVER_OPERATING_POINT_DEG,
    PAPER_OPERATING_POINTS_DEG,
    FuzzyModel,
    LinearModel,
    fuzzy_model,
    model_at,
)
from jaxquad.observer import (
    ObserverState,
    compensation,
    estimate,
    observer_gain,
    observer_init,
    observer_update,
)
from jaxquad.params import NOMINAL_INERTIA, InputLimits, default_dtype, paper_limits, saturate
from jaxquad.prediction import condense
from jaxquad.qp import box_and_rate_constraints, solve_qp

#: AFMPC's Np_max (the paper's), the default prediction length of the whole family.
NP_MAX = 20
#: The closed loop's QP iteration cap. Under vmap only the lanes still running after the warm
#: start's polish pay for it (the QP's tail in groups). Ill-conditioned saturated steps (cond(H)
#: 4e3-8e4) need 175-380 iterations, so a cap of 100 stops them over tolerance; 500 solves every
#: closed-loop QP of the paper studies, and solve_qp's default of 2000 solves no more of them and
#: costs more on a QP that never converges (docs/performance.md).
QP_MAX_ITER = 500


@pytree_dataclass
class MPCState:
    """Attributes:
    model: the rule base built from the controller's model inertia (constant
        over a run; built once in ``init`` rather than every sample).
    u_prev: (3,) last applied input, N m.
    horizon: int32, the current Np.
    observer: observer state (unused when the observer is off).
    multipliers: (6 Nc,) last QP multipliers, the warm start.
    """

    model: FuzzyModel
    u_prev: Array
    horizon: Array
    observer: ObserverState
    multipliers: Array


@pytree_dataclass
class MPCProblem:
    """One sample's QP (min 1/2 U'HU + g'U s.t. lower <= C U <= upper) and its context."""

    H: Array
    g: Array
    C: Array
    lower: Array
    upper: Array
    warm_start: Array
    model: LinearModel
    K: Array
    d_hat: Array
    horizon: Array
    next_horizon: Array


@pytree_dataclass
class MPC:
    """Attributes (leaves can be swept without recompiling):
    model_inertia: (3,) inertias of the prediction model, kg m^2.
    centers_deg: (N_rules, 2) premise centres (roll, pitch), deg.
    rules_active: (N_rules,) bool, the rules that take part (the linear MPC: hover only).
    sigma_deg: membership width, deg.
    q: (3,) output weights, diag(Q).
    w: (3,) input weights, diag(W).
    limits: amplitude and rate limits on the applied input.
    observer_lambda: (3,) diag(Lambda), |lambda| < 1.
    threshold: adaptive-horizon error threshold, rad.
    np_init, np_min, alpha: horizon start, lower bound and step (ints).
    dt: sample time, s.
    qp_tol: QP tolerance.
    adapt_before_solve, weight_applied, constrain_applied, previous_input_zero: the readings of the
        module docstring as booleans (True: ``before-solve``, ``applied``, ``applied``, ``zero``).
    adaptive: bool, the adaptive horizon (else Np stays np_init).
    observer: bool, the disturbance observer and its compensation.
    Static: np_max, n_c, qp_max_iter, qp_polish.
    """

    model_inertia: Array
    centers_deg: Array
    rules_active: Array
    sigma_deg: Array
    q: Array
    w: Array
    limits: InputLimits
    observer_lambda: Array
    threshold: Array
    np_init: Array
    np_min: Array
    alpha: Array
    dt: Array
    qp_tol: Array
    adapt_before_solve: Array
    weight_applied: Array
    constrain_applied: Array
    previous_input_zero: Array
    adaptive: Array
    observer: Array
    np_max: int = static_field(default=20)
    n_c: int = static_field(default=3)
    qp_max_iter: int = static_field(default=QP_MAX_ITER)
    qp_polish: bool = static_field(default=True)

    @property
    def preview(self) -> int:
        return self.np_max

    def validate(self) -> None:
        """Check the options eagerly (outside jit) with errors that name them."""

        def val(name):
            return np.asarray(getattr(self, name))

        if self.n_c < 1 or self.np_max < 1:
            raise ValueError(f"n_c and np_max must be >= 1, got n_c={self.n_c}, np_max={self.np_max}")
        if self.n_c > self.np_max:
            raise ValueError(f"n_c={self.n_c} must not exceed np_max={self.np_max}")
        np_min, np_init = int(val("np_min")), int(val("np_init"))
        if not 1 <= np_min <= self.np_max:
            raise ValueError(f"np_min must be in 1..np_max={self.np_max}, got {np_min}")
        if not np_min <= np_init <= self.np_max:
            raise ValueError(f"np_init must be in np_min..np_max = {np_min}..{self.np_max}, got {np_init}")
        if int(val("alpha")) < 0:
            raise ValueError(f"alpha must be >= 0, got {int(val('alpha'))}")
        if np.any(val("q") < 0) or val("q").shape != (3,):
            raise ValueError(f"q must be 3 non-negative weights, got {val('q')}")
        if np.any(val("w") <= 0) or val("w").shape != (3,):
            raise ValueError(f"w must be 3 positive weights, got {val('w')}")
        if np.any(np.abs(val("observer_lambda")) >= 1):
            raise ValueError(f"observer_lambda must satisfy |lambda| < 1, got {val('observer_lambda')}")
        if np.any(val("model_inertia") <= 0):
            raise ValueError(f"model_inertia must be > 0, got {val('model_inertia')}")
        if float(val("sigma_deg")) <= 0:
            raise ValueError(f"sigma_deg must be > 0, got {float(val('sigma_deg'))}")

    def rule_base(self) -> FuzzyModel:
        """The T-S rule base of the model inertia: what ``init`` puts in the state, and what the
        stability certificate linearises."""
        return fuzzy_model(
            self.model_inertia,
            self.dt,
            centers_deg=self.centers_deg,
            sigma_deg=self.sigma_deg,
            active=self.rules_active,
        )

    def init(self, x0: Array) -> MPCState:
        model = self.rule_base()
        lin = model_at(model, x0)
        K = observer_gain(lin.B, self.observer_lambda)
        return MPCState(
            model=model,
            u_prev=initial_input(self.previous_input_zero, x0.dtype),
            horizon=jnp.asarray(self.np_init, jnp.int32),
            observer=observer_init(K, x0),
            multipliers=jnp.zeros(6 * self.n_c, x0.dtype),
        )

    def step(self, state: MPCState, x: Array, reference_preview: Array) -> tuple[MPCState, ControlOutput]:
        problem = self.qp_problem(state, x, reference_preview)
        sol = solve_qp(
            problem.H,
            problem.g,
            problem.C,
            problem.lower,
            problem.upper,
            warm_start=problem.warm_start,
            max_iter=self.qp_max_iter,
            tol=self.qp_tol,
            polish=self.qp_polish,
        )
        u_d = compensation(problem.d_hat)
        u_c = sol.x[:3]
        # The QP's accuracy is finite; the projection makes the applied input
        # obey the limits exactly. A non-finite solution falls back to u_prev (0 if there is none).
        fallback = jnp.where(jnp.isfinite(state.u_prev), state.u_prev, 0.0)
        command = jnp.where(jnp.isfinite(u_c + u_d), u_c + u_d, fallback)
        u = saturate(command, state.u_prev, self.limits)
        updated = observer_update(state.observer, problem.K, problem.model, x, u, problem.d_hat)
        observer = jax.tree_util.tree_map(
            lambda a, b: jnp.where(self.observer, a, b), updated, state.observer
        )
        new_state = MPCState(
            model=state.model,
            u_prev=u,
            horizon=problem.next_horizon,
            observer=observer,
            multipliers=jnp.where(jnp.isfinite(sol.multipliers), sol.multipliers, 0.0),
        )
        out = ControlOutput(
            u=u,
            u_c=u - u_d,
            d_hat=problem.d_hat,
            horizon=problem.horizon,
            qp_primal_residual=sol.primal_residual,
            qp_dual_residual=sol.dual_residual,
            qp_iterations=sol.iterations,
            qp_converged=sol.converged,
        )
        return new_state, out

    def qp_problem(self, state: MPCState, x: Array, reference_preview: Array) -> MPCProblem:
        """Everything ``step`` decides before the QP: model, d_hat, Np, and the QP itself."""
        lin = model_at(state.model, x)
        K = observer_gain(lin.B, self.observer_lambda)
        d_hat = jnp.where(self.observer, estimate(state.observer, K, x), 0.0)
        error = jnp.linalg.norm(x[jnp.array(OUTPUT_INDEX)] - reference_preview[0])
        adapted = adapt_horizon(
            state.horizon,
            error,
            threshold=self.threshold,
            alpha=self.alpha,
            np_min=self.np_min,
            np_max=self.np_max,
        )
        adapted = jnp.where(self.adaptive, adapted, state.horizon)
        # Step k's QP uses the Np adapted from e(k), or the one it had (then adapted for k+1).
        horizon = jnp.where(self.adapt_before_solve, adapted, state.horizon)
        u_d = compensation(d_hat)
        cost = condense(lin, x, reference_preview[1:], self.q, self.w, horizon, n_c=self.n_c)
        # W on the applied u = u_c + u_d: (u_c + u_d)' W (u_c + u_d) adds 2 W u_d to each move's gradient.
        g = jnp.where(self.weight_applied, cost.g + 2.0 * jnp.tile(self.w * u_d, self.n_c), cost.g)
        lower, upper = self._bounds(state.u_prev, jnp.where(self.constrain_applied, u_d, 0.0))
        return MPCProblem(
            H=cost.H,
            g=g,
            C=box_and_rate_constraints(3, self.n_c, dtype=x.dtype),
            lower=lower,
            upper=upper,
            warm_start=shift_multipliers(state.multipliers, self.n_c),
            model=lin,
            K=K,
            d_hat=d_hat,
            horizon=horizon,
            next_horizon=adapted,
        )

    def _bounds(self, u_prev: Array, u_d: Array) -> tuple[Array, Array]:
        """Bounds on the rows of ``box_and_rate_constraints`` for the u_c moves (the first rate row
        unbounded when there is no previous input)."""
        n_c = self.n_c
        u_max, du_max = self.limits.u_max, self.limits.du_max
        amp_lo = jnp.tile(-u_max - u_d, n_c)
        amp_hi = jnp.tile(u_max - u_d, n_c)
        known = jnp.isfinite(u_prev)
        first_lo = jnp.where(known, u_prev - u_d - du_max, -jnp.inf)
        first_hi = jnp.where(known, u_prev - u_d + du_max, jnp.inf)
        rate_lo = jnp.concatenate([first_lo, jnp.tile(-du_max, n_c - 1)])
        rate_hi = jnp.concatenate([first_hi, jnp.tile(du_max, n_c - 1)])
        return jnp.concatenate([amp_lo, rate_lo]), jnp.concatenate([amp_hi, rate_hi])


def shift_multipliers(y: Array, n_c: int) -> Array:
    """Warm start: move k's multipliers one move earlier for step k+1.

    Rows are [amplitude blocks 0..Nc-1, rate blocks 0..Nc-1] of 3 each. The
    last amplitude block is repeated (held input); the last rate block is 0.
    """
    amp, rate = y.reshape(2, n_c, 3)
    amp = jnp.concatenate([amp[1:], amp[-1:]])
    rate = jnp.concatenate([rate[1:], jnp.zeros_like(rate[:1])])
    return jnp.concatenate([amp.ravel(), rate.ravel()])


#: The input weights diag(W) of Section 6, in N m on its limits (jaxquad.controllers.design scales them
#: to another airframe's).
DEFAULT_W = (0.075, 0.075, 0.045)


def _mpc(
    *,
    centers_deg,
    adaptive: bool,
    observer: bool,
    rules_active=None,
    inertia=NOMINAL_INERTIA,
    q=(1.0, 1.0, 1.0),
    w=DEFAULT_W,
    sigma_deg: float = DEFAULT_SIGMA_DEG,
    observer_lambda=(0.5, 0.5, 0.5),
    threshold: float = 0.01,
    np_init: int = 10,
    np_min: int = 6,
    np_max: int = NP_MAX,
    alpha: int = 1,
    n_c: int = 3,
    limits: InputLimits | None = None,
    dt: float = 0.2,
    qp_max_iter: int = QP_MAX_ITER,
    qp_tol: float = 1e-6,
    qp_polish: bool = True,
    horizon_update: str = "before-solve",
    input_weight: str = "feedback",
    constraints: str = "applied",
    previous_input: str = "zero",
    dtype=None,
) -> MPC:
    dtype = dtype or default_dtype()
    f = lambda v: device_array(v, dtype)  # noqa: E731
    i = lambda v: device_array(v, np.int32)  # noqa: E731
    b = lambda v: device_array(v, bool)  # noqa: E731
    return MPC(
        model_inertia=f(inertia),
        centers_deg=f(centers_deg),
        rules_active=b(np.ones(len(centers_deg), bool) if rules_active is None else rules_active),
        sigma_deg=f(sigma_deg),
        q=f(q),
        w=f(w),
        limits=limits if limits is not None else paper_limits(dtype),
        observer_lambda=f(observer_lambda),
        threshold=f(threshold),
        np_init=i(np_init),
        np_min=i(np_min),
        alpha=i(alpha),
        dt=f(dt),
        qp_tol=f(qp_tol),
        adapt_before_solve=b(check_reading("horizon_update", horizon_update, HORIZON_UPDATES)),
        # True is the default of check_reading; these two readings' defaults say "not applied" / "applied".
        weight_applied=b(not check_reading("input_weight", input_weight, INPUT_WEIGHTS)),
        constrain_applied=b(check_reading("constraints", constraints, CONSTRAINTS)),
        previous_input_zero=b(check_reading("previous_input", previous_input, PREVIOUS_INPUTS)),
        adaptive=b(adaptive),
        observer=b(observer),
        np_max=np_max,
        n_c=n_c,
        qp_max_iter=qp_max_iter,
        qp_polish=qp_polish,
    )


def linear_mpc(*, np_horizon: int = 10, **options) -> MPC:
    """Baseline MPC: one linear model at hover, fixed Np (default 10), no observer.

    In AFMPC's shapes (module docstring): the hover rule and eight inactive copies of it, and
    predictions over AFMPC's default Np_max (or ``np_horizon``, if larger) with the steps beyond
    ``np_horizon`` masked.
    """
    options.setdefault("np_max", max(np_horizon, NP_MAX))
    n_rules = len(PAPER_OPERATING_POINTS_DEG)
    return _mpc(
        centers_deg=np.repeat(HOVER_OPERATING_POINT_DEG, n_rules, axis=0),
        rules_active=np.arange(n_rules) == 0,
        adaptive=False,
        observer=False,
        np_init=np_horizon,
        np_min=min(np_horizon, options.pop("np_min", np_horizon)),
        **options,
    )


def afmpc(**options) -> MPC:
    """AFMPC: T-S fuzzy model (Table 2) + adaptive horizon, no observer."""
    return _mpc(centers_deg=PAPER_OPERATING_POINTS_DEG, adaptive=True, observer=False, **options)


def do_afmpc(**options) -> MPC:
    """DO-AFMPC (the paper's method): AFMPC + disturbance observer."""
    return _mpc(centers_deg=PAPER_OPERATING_POINTS_DEG, adaptive=True, observer=True, **options)
