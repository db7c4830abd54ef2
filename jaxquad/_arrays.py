"""Device arrays of concrete values, built on the host.

Every ``jax.numpy`` operation outside ``jit``, ``jnp.asarray(value, dtype)`` included, runs a small
XLA computation that is compiled the first time it meets a new shape and dtype. A sweep builds its
controllers and each chunk's inputs eagerly, so its first run would compile dozens of them in its
first seconds, one after another, while the other cores have nothing to do (docs/performance.md).
Concrete values are therefore formed with numpy and copied with ``jax.device_put``, which compiles
nothing. numpy and XLA round conversions, additions and multiplications alike (IEEE, to nearest),
so these arrays are the same bit for bit; XLA's float32 division on CPU is not always correctly
rounded, so a division in a leaf's own precision stays in ``jax.numpy``. Under a trace (tuning's
gradients, the worst-case search) the values are tracers, and the same code runs in ``jax.numpy``.
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

_HOST = contextvars.ContextVar("jaxquad_host_arrays", default=False)


def concrete(*values: Any) -> bool:
    """Whether no leaf of ``values`` is traced (by ``jit``, ``grad`` or ``vmap``)."""
    return not any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(values))


def array_module(*values: Any):
    """numpy where ``values`` are concrete, else ``jax.numpy`` (module docstring)."""
    return np if concrete(*values) else jnp


def device_array(value: Any, dtype: Any = None) -> jax.Array | np.ndarray:
    """``value`` as a device array of ``dtype`` (None: its own), rounded once, compiling nothing
    where it is concrete; a traced value goes through ``jnp.asarray``. Under :func:`host_arrays`, a
    numpy array instead."""
    if not concrete(value):
        return jnp.asarray(value, dtype)
    if isinstance(value, jax.Array) and (dtype is None or value.dtype == np.dtype(dtype)):
        return value
    if _HOST.get():
        return np.asarray(value, dtype)
    return jax.device_put(np.asarray(value, dtype))


@contextlib.contextmanager
def host_arrays():
    """:func:`device_array` gives numpy arrays while the block runs (in this thread): for values that
    are a jitted program's arguments, which jit copies to the devices itself (a sweep's chunks). The
    same values and dtypes, so the same program; and no ``jax.device_put`` per leaf, which would be
    most of the time the host takes to build a chunk's inputs."""
    token = _HOST.set(True)
    try:
        yield
    finally:
        _HOST.reset(token)
