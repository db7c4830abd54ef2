"""The interface every controller implements.

A controller is a frozen pytree dataclass: gains and physical values are
array leaves (sweeping them never recompiles), sizes and method switches are
static fields. Like an optax transformation it is a pair of pure functions:

    state = controller.init(x0)
    state, out = controller.step(state, x, reference_preview)

``reference_preview`` is (controller.preview + 1, 3): r(k), r(k+1), ...,
r(k + preview). ``out`` is a :class:`ControlOutput` whose ``u`` already obeys
the amplitude and rate limits exactly.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.choices import PREVIOUS_INPUTS  # noqa: F401 (re-exported with the protocol)
from jaxquad.params import InputLimits


def check_reading(name: str, value: str, allowed: tuple[str, ...]) -> bool:
    """Whether ``value`` is the default (first) reading of ``allowed``; ValueError naming ``name``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value == allowed[0]


def initial_input(previous_input_zero: Array, dtype) -> Array:
    """u(-1): zeros, or NaN for no previous input (:func:`jaxquad.params.saturate` then applies the
    amplitude limit alone to the first move)."""
    return jnp.where(previous_input_zero, jnp.zeros(3, dtype), jnp.full(3, jnp.nan, dtype))


@pytree_dataclass
class ControlOutput:
    """What a controller did at one sample.

    Attributes:
        u: (3,) applied torque (u_c + u_d after saturation), N m.
        u_c: (3,) feedback part, N m.
        d_hat: (3,) disturbance estimate, N m (0 without an observer).
        horizon: int, prediction horizon Np used (0 for PID).
        qp_primal_residual: constraint violation of the QP solution (0 for PID).
        qp_dual_residual: stationarity residual of the QP solution (0 for PID).
        qp_iterations: int, QP iterations used (0 for PID).
        qp_converged: bool (True for PID).
    """

    u: Array
    u_c: Array
    d_hat: Array
    horizon: Array
    qp_primal_residual: Array
    qp_dual_residual: Array
    qp_iterations: Array
    qp_converged: Array


def no_qp_output(u: Array, u_c: Array) -> ControlOutput:
    """Output of a controller that solves no QP."""
    z = jnp.zeros((), u.dtype)
    return ControlOutput(
        u=u,
        u_c=u_c,
        d_hat=jnp.zeros_like(u),
        horizon=jnp.zeros((), jnp.int32),
        qp_primal_residual=z,
        qp_dual_residual=z,
        qp_iterations=jnp.zeros((), jnp.int32),
        qp_converged=jnp.ones((), bool),
    )


class Controller(Protocol):
    """Structural type of a controller (see the module docstring)."""

    limits: InputLimits
    dt: Array

    @property
    def preview(self) -> int: ...

    def init(self, x0: Array) -> Any: ...

    def step(self, state: Any, x: Array, reference_preview: Array) -> tuple[Any, ControlOutput]: ...

    def validate(self) -> None: ...
