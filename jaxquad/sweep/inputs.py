"""The closed loops of a batch of samples: the study's nominal plant, scenario and controller,
broadcast over the batch, with each sample's design values applied by the parameter registry.

Sample i's sensor-noise key is ``fold_in(PRNGKey(seed), i)``, so it depends on the sample's
number only, never on chunking (zeros in a study without noise, whose loops draw none). Build
inputs under the study's precision (:func:`jaxquad.sweep.runtime.precision`): float64 leaves need
``jax_enable_x64``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad._arrays import device_array
from jaxquad.scenario import Scenario, Sinusoid, constant, paper_reference, step_reference
from jaxquad.simulate import DEFAULT_YAW_ERROR_BOUND, Plant
from jaxquad.study.controllers import build_controller
from jaxquad.study.parameters import LoopInputs, apply_values
from jaxquad.study.signals import build_signal
from jaxquad.study.spec import Study


def dtype_of(study: Study):
    return np.float64 if study.precision == "float64" else np.float32


def noisy(study: Study) -> bool:
    """Whether any sample has sensor noise (otherwise the loop skips drawing it)."""
    names = study.uncertain_dict
    sampled = "noise_angle_std" in names or "noise_rate_std" in names
    return sampled or any(v > 0 for v in study.scenario.noise_std)


def lagged(study: Study) -> bool:
    """Whether any sample's actuators lag (otherwise the loop carries no actuator state)."""
    return any(study.scenario.airframe.actuator_lag) or "actuator_lag_s" in study.uncertain_dict


def max_delay(study: Study) -> int:
    """The largest input delay any sample can have, in samples: the static size of the loop's queue
    of commands (0: no queue). A sampled delay is a ``choice`` or ``grid`` of whole numbers."""
    fixed = study.scenario.airframe.input_delay
    dist = study.uncertain_dict.get("input_delay_samples")
    return max(fixed, int(max(dist.values))) if dist is not None else fixed


def biased(study: Study) -> bool:
    """Whether any sample's sensors are biased (otherwise the loop adds no bias, not even zero)."""
    sampled = any(k.startswith("sensor_bias_") for k in study.uncertain_dict)
    return sampled or any(study.scenario.airframe.sensor_bias)


def nominal_controller(study: Study, controller: str):
    """The study's controller ``controller`` with its fixed options, unbatched, in the study's precision."""
    dtype = dtype_of(study)
    sc = study.scenario
    limits = sc.airframe.input_limits(sc.limits, dtype)
    spec = study.controller(controller)
    return build_controller(spec, dtype=dtype, limits=limits, dt=sc.dt, check=False, airframe=sc.airframe)


def noise_keys(seed: int, samples: np.ndarray):
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(samples, jnp.uint32))


def _batch(tree, n: int):
    """Each leaf of ``tree`` repeated ``n`` times along a new first axis."""

    def repeat(v):
        if isinstance(v, np.ndarray) or (isinstance(v, jax.Array) and not v.weak_type):
            return device_array(np.broadcast_to(v, (n, *v.shape)))
        return jnp.broadcast_to(v, (n, *jnp.shape(v)))  # a Python number keeps its weak type

    return jax.tree_util.tree_map(repeat, tree)


def _no_keys(n: int):
    """Zeros in the shape of ``n`` PRNG keys (their shape depends on JAX's PRNG)."""
    key = jax.eval_shape(jax.random.PRNGKey, 0)
    return device_array(np.zeros((n, *key.shape), key.dtype))


def standard_normal_inputs(base: LoopInputs, study: Study, controller: str, smap, cell, u) -> LoopInputs:
    """The loops ``base`` (one per row of ``u``) at the points ``u`` of the standard normal space, the
    discrete parameters at ``cell``'s values: ``smap``, the study's
    :class:`~jaxquad.study.standard_normal.StandardNormalMap`, maps them to physical values, and the
    registry puts those on the loops, differentiably in u. The failure estimators' loops and a rerun of
    one of them are built here alike."""
    return apply_values(base, smap.to_physical_jax(u, cell=cell), controller=controller, study=study)


def nominal_inputs(study: Study, controller: str, samples: np.ndarray) -> LoopInputs:
    """The nominal closed loop of ``controller``, one per entry of ``samples`` (their numbers give
    the noise keys). Values are formed in float64 and rounded once to the study's precision, on the
    host (:mod:`jaxquad._arrays`: a chunk's inputs compile nothing)."""
    dtype = dtype_of(study)
    sc = study.scenario
    n = len(samples)
    f = lambda v: device_array(v, dtype)  # noqa: E731
    rows = lambda v: np.tile(np.asarray(v, float), (n, 1))  # noqa: E731
    if sc.reference_signal is not None:
        ref = build_signal(sc.reference_signal, dtype)
    elif sc.reference_step is not None:
        step = sc.reference_step
        ref = step_reference(step.amplitude, step.start, duration=step.duration, dtype=dtype)
    else:
        ref = paper_reference(dtype) if sc.reference == "tracking" else constant(0.0, dtype)
    if sc.disturbance_signal is not None:
        disturbance = _batch(build_signal(sc.disturbance_signal, dtype), n)
    else:
        disturbance = Sinusoid(
            offset=f(np.zeros((n, 3))),
            amplitude=f(rows([sc.disturbance_amplitude] * 3)),
            omega=f(rows([2 * np.pi * sc.disturbance_frequency_hz] * 3)),
            phase=f(rows([sc.disturbance_phase] * 3)),
        )
    # A loop without noise draws none, so its keys are never read: zeros of a key's shape save
    # compiling the PRNG where no sample is noisy.
    scenario = Scenario(
        reference=_batch(ref, n),
        disturbance=disturbance,
        x0=f(rows(sc.x0)),
        dt=f(np.full(n, sc.dt)),
        noise_std=f(rows(sc.noise_std)),
        noise_key=noise_keys(study.sampler.seed, samples) if noisy(study) else _no_keys(n),
        steps=sc.steps,
        noisy=noisy(study),
        sensor_bias=f(rows(sc.airframe.sensor_bias)) if biased(study) else None,
        biased=biased(study),
    )
    plant = Plant(
        inertia=f(rows(sc.airframe.inertia)),
        attitude_bound=f(np.full(n, sc.attitude_bound)),
        yaw_error_bound=f(np.full(n, DEFAULT_YAW_ERROR_BOUND)),
        disturbance_held=device_array(np.full(n, sc.disturbance_step == "held")),
        substeps=sc.substeps,
        actuator_lag=f(rows(sc.airframe.actuator_lag)) if lagged(study) else None,
        input_delay=device_array(np.full(n, sc.airframe.input_delay, np.int32)) if max_delay(study) else None,
        lagged=lagged(study),
        max_delay=max_delay(study),
    )
    controller_batch = _batch(nominal_controller(study, controller), n)
    return LoopInputs(controller=controller_batch, scenario=scenario, plant=plant)


def loop_inputs(
    study: Study, controller: str, rows: dict[str, np.ndarray], samples: np.ndarray
) -> LoopInputs:
    """The closed loops of samples ``samples`` of ``controller``, with their design ``rows``
    (name -> (n,) values, as :func:`jaxquad.study.draw_design` gives them, in the same order)."""
    return apply_values(nominal_inputs(study, controller, samples), rows, controller=controller, study=study)


def design_rows(design: dict[str, np.ndarray], indices: np.ndarray) -> dict[str, np.ndarray]:
    """The rows ``indices`` of a design (what one chunk needs of it)."""
    return {k: v[indices] for k, v in design.items()}
