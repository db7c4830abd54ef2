"""A user's controller in the loop: its input held to the limits, its shapes checked before it runs.

A user controller follows the protocol of :mod:`jaxquad.controllers.base` (docs/controllers.md):
a frozen pytree with ``init``, ``step``, ``validate``, ``limits``, ``dt`` and ``preview``. jaxquad
runs it wrapped in :class:`UserController`, which projects whatever ``step`` returns onto the box
the amplitude and rate limits allow after the previously applied input (the built-ins do this
themselves), so the applied torques obey the limits whatever the user's code does. A non-finite
input is passed on as it is: the plant state becomes non-finite and the loop ends the run as
diverged at that sample, a per-sample failure like any other.

:func:`check_controller` is the dry run a study or a command makes before anything runs: the
attributes the loop reads, ``validate``, and ``init`` / ``step`` traced with abstract values alone
(``jax.eval_shape``), under ``jit`` and ``vmap``, for shapes and dtypes. It raises ``ValueError``
with a message that says what is wrong; it never runs a closed loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._pytree import pytree_dataclass, replace
from jaxquad.controllers.base import ControlOutput, initial_input
from jaxquad.params import InputLimits, saturate


@pytree_dataclass
class UserState:
    """The wrapped controller's own state and the input applied at the previous sample."""

    inner: Any
    u_prev: Array


@pytree_dataclass
class UserController:
    """A user's controller ``inner`` with its input projected onto the limits (module docstring).

    Attributes:
        inner: the user's controller pytree (its array leaves may be sampled and tuned).
        previous_input_zero: bool, u(-1) = 0 (the first move rate-limited from rest) or none
            (docs/paper-notes.md).
    """

    inner: Any
    previous_input_zero: Array

    @property
    def limits(self) -> InputLimits:
        return self.inner.limits

    @property
    def dt(self) -> Array:
        return self.inner.dt

    @property
    def preview(self) -> int:
        return int(self.inner.preview)

    def init(self, x0: Array) -> UserState:
        return UserState(inner=self.inner.init(x0), u_prev=initial_input(self.previous_input_zero, x0.dtype))

    def step(self, state: UserState, x: Array, reference_preview: Array) -> tuple[UserState, ControlOutput]:
        inner, out = self.inner.step(state.inner, x, reference_preview)
        u = saturate(jnp.asarray(out.u, x.dtype), state.u_prev, self.limits)
        return UserState(inner=inner, u_prev=u), replace(out, u=u)

    def validate(self) -> None:
        self.inner.validate()


def wrap(controller, previous_input_zero: bool = True) -> UserController:
    return UserController(inner=controller, previous_input_zero=jnp.asarray(previous_input_zero))


def float_leaves(controller) -> dict[str, Array]:
    """The user controller's floating-point array fields by name: what a study may sample or tune."""
    inner = controller.inner if isinstance(controller, UserController) else controller
    if not dataclasses.is_dataclass(inner):
        return {}
    out = {}
    for f in dataclasses.fields(inner):
        v = getattr(inner, f.name)
        if isinstance(v, jax.Array | np.ndarray) and jnp.issubdtype(v.dtype, jnp.floating):
            out[f.name] = v
    return out


def with_leaves(controller: UserController, **leaves) -> UserController:
    """``controller`` with fields of its inner pytree replaced."""
    return replace(controller, inner=replace(controller.inner, **leaves))


_ATTRIBUTES = ("init", "step", "validate", "limits", "dt", "preview")


def _describe(tree) -> str:
    return str(jax.tree_util.tree_map(lambda v: f"{v.dtype}{list(v.shape)}", tree))


def check_controller(controller, dtype) -> None:
    """The dry run of the module docstring for ``controller`` (not wrapped); ValueError if it fails."""
    missing = [a for a in _ATTRIBUTES if not hasattr(controller, a)]
    if missing:
        raise ValueError(
            f"the factory's {type(controller).__name__} has no {', '.join(missing)} (a controller needs "
            f"{', '.join(_ATTRIBUTES)}; docs/controllers.md)"
        )
    for name in ("init", "step", "validate"):
        if not callable(getattr(controller, name)):
            raise ValueError(f"{name} must be a method, got {type(getattr(controller, name)).__name__}")
    if not isinstance(controller.limits, InputLimits):
        raise ValueError(
            f"limits must be a jaxquad.params.InputLimits (take the factory's limits keyword), got "
            f"{type(controller.limits).__name__}"
        )
    preview = controller.preview
    if isinstance(preview, bool) or not isinstance(preview, int | np.integer) or not 0 <= preview <= 1000:
        raise ValueError(
            f"preview must be a Python int in 0..1000 (static: it sizes the reference), got {preview!r}"
        )
    try:
        leaves = jax.tree_util.tree_leaves(controller)
    except Exception as e:  # noqa: BLE001 - any failure to flatten is the user's to see
        raise ValueError(f"is not a JAX pytree ({type(e).__name__}: {e})") from None
    bad = [type(v).__name__ for v in leaves if not isinstance(v, jax.Array | np.ndarray | float | int | bool)]
    if bad:
        raise ValueError(
            f"has pytree leaves that are not arrays ({', '.join(sorted(set(bad)))}); mark them static "
            "(jaxquad._pytree.static_field) or make them arrays"
        )
    try:
        controller.validate()
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"validate() failed: {type(e).__name__}: {e}") from None
    x = jax.ShapeDtypeStruct((6,), dtype)
    r = jax.ShapeDtypeStruct((preview + 1, 3), dtype)

    def one(c, x, r):
        state = c.init(x)
        new_state, out = c.step(state, x, r)
        return state, new_state, out

    try:
        state, new_state, out = jax.eval_shape(one, controller, x, r)
    except Exception as e:  # noqa: BLE001
        raise ValueError(
            f"init or step does not trace with abstract inputs: {type(e).__name__}: {e}"
        ) from None
    if not isinstance(out, ControlOutput):
        raise ValueError(
            f"step must return (state, ControlOutput), got a {type(out).__name__} as its second value "
            "(jaxquad.controllers.base.no_qp_output(u, u_c) makes one)"
        )
    if out.u.shape != (3,) or out.u.dtype != dtype:
        raise ValueError(f"step's ControlOutput.u must be {np.dtype(dtype)}[3] (N m), got {_describe(out.u)}")
    if jax.tree_util.tree_structure(state) != jax.tree_util.tree_structure(new_state) or _describe(
        state
    ) != _describe(new_state):
        raise ValueError(
            f"step must return a state of init's structure, shapes and dtypes (the loop carries it): "
            f"init gives {_describe(state)}, step gives {_describe(new_state)}"
        )
    batched = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (2, *jnp.shape(v))), controller)
    xs = jax.ShapeDtypeStruct((2, 6), dtype)
    rs = jax.ShapeDtypeStruct((2, preview + 1, 3), dtype)
    try:
        jax.eval_shape(jax.jit(jax.vmap(one)), batched, xs, rs)
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"init or step does not trace under jit and vmap: {type(e).__name__}: {e}") from None
