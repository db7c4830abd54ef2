"""The closed loop: observe -> control -> plant, as one ``lax.scan``.

Per sample k: the controller reads the measured state x(k) (plus sensor
noise when the scenario has it) and the reference preview
r(k..k+preview) and returns the applied input u(k); the plant is integrated
over [k dt, (k+1) dt] with RK4 substeps, u held and the disturbance
evaluated in continuous time at every stage (the reading ``disturbance_step =
"continuous"``), or held at d(k dt) over the sample (``"held"``).

A run that diverges (a non-finite state, |phi| or |theta| beyond
``attitude_bound``, where the Euler-angle model nears its singularity, or a
yaw error beyond ``yaw_error_bound``) stops cleanly: from then on the state is frozen at its
last finite value, the input is zero, the samples are marked invalid and
the run is flagged. Nothing non-finite reaches the controller, so one bad
sample of a batch never poisons the others.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._pytree import batched_like, pytree_dataclass, static_field
from jaxquad.choices import DISTURBANCE_STEPS
from jaxquad.controllers.base import Controller
from jaxquad.dynamics import rk4_step
from jaxquad.metrics import Metrics, compute_metrics
from jaxquad.params import NOMINAL_INERTIA, default_dtype
from jaxquad.scenario import Scenario
from jaxquad.trajectory import Trajectory

DEFAULT_ATTITUDE_BOUND = 1.5  # rad (86 deg): the Euler model is singular at 90 deg pitch
DEFAULT_YAW_ERROR_BOUND = float(np.pi)  # rad: half a turn off the yaw reference


@pytree_dataclass
class Plant:
    """The true plant.

    Attributes:
        inertia: (3,) true inertias, kg m^2.
        attitude_bound: |phi| or |theta| beyond which a run counts as diverged, rad.
        yaw_error_bound: |psi - r_psi| beyond which a run counts as diverged, rad
            (yaw has no singularity; losing it by half a turn is a failure).
        disturbance_held: bool, the disturbance held over each sample instead of evaluated at every
            RK4 stage (:data:`DISTURBANCE_STEPS`).
        substeps: static number of RK4 substeps per sample.
    """

    inertia: Array
    attitude_bound: Array
    yaw_error_bound: Array
    disturbance_held: Array
    substeps: int = static_field(default=10)


def plant(
    inertia=NOMINAL_INERTIA,
    *,
    attitude_bound=DEFAULT_ATTITUDE_BOUND,
    yaw_error_bound=DEFAULT_YAW_ERROR_BOUND,
    substeps=10,
    disturbance_step: str = "continuous",
    dtype=None,
) -> Plant:
    """The plant with true ``inertia``; ``disturbance_step`` one of :data:`DISTURBANCE_STEPS`."""
    dtype = dtype or default_dtype()
    if disturbance_step not in DISTURBANCE_STEPS:
        raise ValueError(
            f"disturbance_step must be one of {', '.join(DISTURBANCE_STEPS)}; got {disturbance_step!r}"
        )
    return Plant(
        inertia=jnp.asarray(inertia, dtype),
        attitude_bound=jnp.asarray(attitude_bound, dtype),
        yaw_error_bound=jnp.asarray(yaw_error_bound, dtype),
        disturbance_held=jnp.asarray(disturbance_step == "held"),
        substeps=substeps,
    )


@pytree_dataclass
class SimResult:
    """Attributes: trajectory; metrics; probe: whatever ``probe`` returned at
    each sample, stacked along a leading time axis (None without a probe)."""

    trajectory: Trajectory
    metrics: Metrics
    probe: Any = None


def _is_diverged(x: Array, r: Array, plant: Plant) -> Array:
    """Non-finite state, roll/pitch near the singularity, or yaw lost."""
    tilt = jnp.maximum(jnp.abs(x[0]), jnp.abs(x[2]))
    yaw_error = jnp.abs(x[4] - r[2])
    bad = (tilt > plant.attitude_bound) | (yaw_error > plant.yaw_error_bound)
    return ~jnp.all(jnp.isfinite(x)) | bad


def simulate(
    controller: Controller,
    scenario: Scenario,
    plant: Plant,
    *,
    probe: Callable[[Any, Array, Array], Any] | None = None,
    gradient_window: int | None = None,
) -> SimResult:
    """Run one closed loop; jit and vmap it from outside.

    Args:
        controller: any controller of :mod:`jaxquad.controllers`.
        scenario: reference, disturbance, x0, dt and the number of samples.
        plant: the true plant.
        probe: optional ``(controller_state, x, reference_preview) -> pytree``
            evaluated before each control step and returned stacked, e.g. the
            MPC's QP (``controller.qp_problem``) for offline checks. Static.
        gradient_window: truncated backpropagation through time (static). Every
            ``gradient_window`` samples the carried plant and controller states
            pass no gradient back, so a derivative sees the parameters' effect
            within each window only. None (default): the full derivative. The
            forward values are unchanged either way. Long closed loops of these
            saturated, switching controllers can have sensitivities that grow
            by orders of magnitude per 10 s; see docs/model.md, "Gradient health".

    Returns:
        SimResult with the trajectory and its metrics.
    """
    dt = scenario.dt
    steps = scenario.steps
    preview_offsets = jnp.arange(controller.preview + 1)
    x0 = scenario.x0

    def body(carry, k):
        x, ctrl_state, alive = carry
        if gradient_window is not None:
            cut = (k > 0) & (k % gradient_window == 0)
            x, ctrl_state = jax.tree_util.tree_map(
                lambda v: jnp.where(cut, jax.lax.stop_gradient(v), v), (x, ctrl_state)
            )
        t = k.astype(dt.dtype) * dt
        preview = scenario.reference((k + preview_offsets).astype(dt.dtype) * dt)
        measured = scenario.measure(x, k)
        probed = None if probe is None else probe(ctrl_state, measured, preview)
        ctrl_state_new, out = controller.step(ctrl_state, measured, preview)
        d_now = scenario.disturbance(t)
        stage = lambda s: jnp.where(plant.disturbance_held, d_now, scenario.disturbance(s))  # noqa: E731
        x_next = rk4_step(x, out.u, plant.inertia, t, dt, stage, substeps=plant.substeps)
        alive_next = alive & ~_is_diverged(x_next, scenario.reference(t + dt), plant)
        # Freeze a diverged run at its last good state, with zero input, so no
        # non-finite value is ever fed back into the controller.
        x_next = jnp.where(alive_next, x_next, x)
        out = jax.tree_util.tree_map(lambda v: jnp.where(alive, v, jnp.zeros_like(v)), out)
        ctrl_state = jax.tree_util.tree_map(
            lambda new, old: jnp.where(alive_next, new, old), ctrl_state_new, ctrl_state
        )
        record = (x_next, out, d_now, alive_next, probed)
        return (x_next, ctrl_state, alive_next), record

    alive0 = ~_is_diverged(x0, scenario.reference(jnp.zeros_like(dt)), plant)
    carry0 = (x0, controller.init(scenario.measure(x0, 0)), alive0)
    carry0 = batched_like(carry0, x0)  # constants of init batched from the start (_pytree)
    _, (xs, outs, ds, alive, probed) = jax.lax.scan(body, carry0, jnp.arange(steps))
    t = jnp.arange(steps + 1, dtype=dt.dtype) * dt
    traj = Trajectory(
        t=t,
        x=jnp.concatenate([x0[None], xs]),
        reference=scenario.reference(t),
        d=ds,
        valid=jnp.concatenate([alive0[None], alive]),
        control=outs,
    )
    return SimResult(trajectory=traj, metrics=compute_metrics(traj, controller.limits), probe=probed)
