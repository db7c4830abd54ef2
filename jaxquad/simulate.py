"""The closed loop: observe -> control -> plant, as one ``lax.scan``.

Per sample k: the controller reads the measured state x(k) (plus sensor
noise when the scenario has it) and the reference preview
r(k..k+preview) and returns the applied input u(k); the plant is integrated
over [k dt, (k+1) dt] with RK4 substeps, u held and the disturbance
evaluated in continuous time at every stage (the reading ``disturbance_step =
"continuous"``), or held at d(k dt) over the sample (``"held"``).

Three effects between the controller and the plant, each off by default and
switched by a static field, so that a loop without them compiles to the
loop of the plant alone (the same operations, the same scan carry: its results are those bits):

- sensor bias: a constant (6,) added to what the controller measures
  (:class:`jaxquad.scenario.Scenario`, ``biased``);
- input delay: the command of sample k is applied from sample k + d on, d a
  traced whole number of samples (zero torque until the first command
  arrives); a static ``max_delay`` sizes the queue of commands the scan
  carries, and d is clipped to [0, max_delay];
- actuator lag: the plant receives u_a, du_a/dt = (u_c - u_a)/tau per axis,
  with u_c the (delayed) command held over the sample and u_a(0) = 0: the
  exact solution within the sample, its transient integrated exactly by the
  plant's RK4 (:func:`jaxquad.dynamics.rk4_step`), u_a carried to the next.

The trajectory's ``control.u`` stays the controller's command (the one that
obeys the input limits), and so do the metrics.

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

from jaxquad._arrays import array_module, concrete, device_array
from jaxquad._pytree import batched_like, pytree_dataclass, static_field
from jaxquad.choices import DISTURBANCE_STEPS
from jaxquad.controllers.base import Controller
from jaxquad.dynamics import lag_response, rk4_step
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
        actuator_lag: (3,) first-order time constant tau from the command to the applied torque, s,
            per axis (0 on an axis: no lag there); read only when ``lagged`` (else None is fine).
        input_delay: int32 scalar, whole samples d from a command to its application, clipped to
            [0, ``max_delay``]; read only when ``max_delay`` > 0 (else None is fine). A leaf, so a
            batch may hold different delays under one program.
        lagged: static; False: no actuator model, the plant receives the command itself.
        max_delay: static, the largest delay the loop can apply: it sizes the (max_delay, 3) queue
            of commands in the scan's carry. 0: no queue and no delay.
    """

    inertia: Array
    attitude_bound: Array
    yaw_error_bound: Array
    disturbance_held: Array
    substeps: int = static_field(default=10)
    actuator_lag: Array = None
    input_delay: Array = None
    lagged: bool = static_field(default=False)
    max_delay: int = static_field(default=0)


def delay_samples(values) -> Array:
    """A delay leaf: ``values`` (samples) rounded to whole numbers, int32; numpy in, numpy out
    (:mod:`jaxquad._arrays`), so the sweep compiles nothing to form it."""
    xp = array_module(values)
    return device_array(xp.rint(xp.asarray(values)).astype(xp.int32))


def plant(
    inertia=NOMINAL_INERTIA,
    *,
    attitude_bound=DEFAULT_ATTITUDE_BOUND,
    yaw_error_bound=DEFAULT_YAW_ERROR_BOUND,
    substeps=10,
    disturbance_step: str = "continuous",
    actuator_lag=0.0,
    input_delay=0,
    lagged: bool | None = None,
    max_delay: int | None = None,
    dtype=None,
) -> Plant:
    """The plant with true ``inertia``; ``disturbance_step`` one of :data:`DISTURBANCE_STEPS`.

    Args:
        actuator_lag: s, >= 0, a scalar for all axes or (3,): :attr:`Plant.actuator_lag`.
        input_delay: whole samples, >= 0: :attr:`Plant.input_delay`.
        lagged: static; None: whether any ``actuator_lag`` is nonzero (True when it is traced).
        max_delay: static; None: ``input_delay`` itself (which must then be concrete). A batch of
            plants with different delays needs one ``max_delay``, the largest.

    The defaults (no lag, no delay) give the plant of a loop without these effects, the same program.
    """
    dtype = dtype or default_dtype()
    if disturbance_step not in DISTURBANCE_STEPS:
        raise ValueError(
            f"disturbance_step must be one of {', '.join(DISTURBANCE_STEPS)}; got {disturbance_step!r}"
        )
    if concrete(actuator_lag):
        lag = np.asarray(actuator_lag, float)
        if lag.shape not in ((), (3,)) or not np.all(lag >= 0):
            raise ValueError(f"actuator_lag must be >= 0 s, one value or three; got {actuator_lag!r}")
        if lagged is None:
            lagged = bool(np.any(lag > 0))
        elif not lagged and np.any(lag > 0):
            raise ValueError(f"actuator_lag is {actuator_lag!r} but lagged=False would ignore it")
    elif lagged is None:
        lagged = True  # a traced lag may be nonzero
    if concrete(input_delay):
        delay = np.asarray(input_delay, float)
        if delay.shape != () or delay < 0 or delay != np.rint(delay):
            raise ValueError(f"input_delay must be a whole number of samples >= 0; got {input_delay!r}")
        max_delay = int(delay) if max_delay is None else max_delay
        if delay > max_delay:
            raise ValueError(f"input_delay {input_delay!r} exceeds max_delay {max_delay!r}")
    elif max_delay is None:
        raise ValueError("a traced input_delay needs a static max_delay (the largest it can be)")
    if not isinstance(max_delay, int | np.integer) or max_delay < 0:
        raise ValueError(f"max_delay must be a whole number of samples >= 0; got {max_delay!r}")
    return Plant(
        inertia=jnp.asarray(inertia, dtype),
        attitude_bound=jnp.asarray(attitude_bound, dtype),
        yaw_error_bound=jnp.asarray(yaw_error_bound, dtype),
        disturbance_held=jnp.asarray(disturbance_step == "held"),
        substeps=substeps,
        actuator_lag=jnp.broadcast_to(jnp.asarray(actuator_lag, dtype), (3,)) if lagged else None,
        input_delay=delay_samples(input_delay) if max_delay else None,
        lagged=lagged,
        max_delay=int(max_delay),
    )


@pytree_dataclass
class ActuatorState:
    """What the loop carries between samples for the effects of :class:`Plant` (module docstring).

    Attributes:
        applied: (3,) the lagged torque u_a at the sample time, N m (None when not ``lagged``).
        queue: (max_delay, 3) the last ``max_delay`` commands, the newest first, N m (None when
            ``max_delay`` is 0).
    """

    applied: Array = None
    queue: Array = None


def _actuator_init(plant: Plant, dtype) -> ActuatorState:
    """Nothing applied before the loop starts: u_a(0) = 0 and no command queued."""
    return ActuatorState(
        applied=jnp.zeros(3, dtype) if plant.lagged else None,
        queue=jnp.zeros((plant.max_delay, 3), dtype) if plant.max_delay else None,
    )


def _delayed(plant: Plant, queue: Array, u: Array) -> tuple[Array, Array]:
    """(the command due at this sample, the queue for the next) after the command ``u``."""
    if not plant.max_delay:
        return u, queue
    commands = jnp.concatenate([u[None], queue])  # commands[j]: the command of j samples ago
    d = jnp.clip(plant.input_delay, 0, plant.max_delay)
    return jax.lax.dynamic_index_in_dim(commands, d, keepdims=False), commands[:-1]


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
    if plant.lagged and plant.actuator_lag is None:
        raise ValueError("Plant.lagged needs its actuator_lag (3,) time constants")
    if plant.max_delay and plant.input_delay is None:
        raise ValueError(f"Plant.max_delay = {plant.max_delay} needs its input_delay")
    if scenario.biased and scenario.sensor_bias is None:
        raise ValueError("Scenario.biased needs its sensor_bias (6,)")
    dt = scenario.dt
    steps = scenario.steps
    preview_offsets = jnp.arange(controller.preview + 1)
    x0 = scenario.x0

    def body(carry, k):
        x, ctrl_state, alive, actuator = carry
        if gradient_window is not None:
            cut = (k > 0) & (k % gradient_window == 0)
            x, ctrl_state, actuator = jax.tree_util.tree_map(
                lambda v: jnp.where(cut, jax.lax.stop_gradient(v), v), (x, ctrl_state, actuator)
            )
        t = k.astype(dt.dtype) * dt
        preview = scenario.reference((k + preview_offsets).astype(dt.dtype) * dt)
        measured = scenario.measure(x, k)
        probed = None if probe is None else probe(ctrl_state, measured, preview)
        ctrl_state_new, out = controller.step(ctrl_state, measured, preview)
        d_now = scenario.disturbance(t)
        stage = lambda s: jnp.where(plant.disturbance_held, d_now, scenario.disturbance(s))  # noqa: E731
        u_due, queue = _delayed(plant, actuator.queue, out.u)
        lag = (actuator.applied, plant.actuator_lag) if plant.lagged else None
        x_next = rk4_step(x, u_due, plant.inertia, t, dt, stage, substeps=plant.substeps, lag=lag)
        applied = lag_response(u_due, *lag, dt) if plant.lagged else None
        actuator_next = ActuatorState(applied=applied, queue=queue)
        alive_next = alive & ~_is_diverged(x_next, scenario.reference(t + dt), plant)
        # Freeze a diverged run at its last good state, with zero input, so no
        # non-finite value is ever fed back into the controller.
        x_next = jnp.where(alive_next, x_next, x)
        out = jax.tree_util.tree_map(lambda v: jnp.where(alive, v, jnp.zeros_like(v)), out)
        ctrl_state = jax.tree_util.tree_map(
            lambda new, old: jnp.where(alive_next, new, old), ctrl_state_new, ctrl_state
        )
        actuator = jax.tree_util.tree_map(
            lambda new, old: jnp.where(alive_next, new, old), actuator_next, actuator
        )
        record = (x_next, out, d_now, alive_next, probed)
        return (x_next, ctrl_state, alive_next, actuator), record

    alive0 = ~_is_diverged(x0, scenario.reference(jnp.zeros_like(dt)), plant)
    # Without lag and delay the actuator's state has no leaves: the carry is (x, ctrl_state, alive).
    carry0 = (x0, controller.init(scenario.measure(x0, 0)), alive0, _actuator_init(plant, x0.dtype))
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
