"""Frozen dataclasses registered as JAX pytrees.

A field is a pytree leaf (traced, sweepable without recompiling) unless it is
declared with :func:`static_field`, in which case it is part of the treedef
(shapes, loop lengths, method switches): changing it recompiles, by design.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, TypeVar

import jax
import jax.numpy as jnp

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is static (hashable metadata) for JAX."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass and register it as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)


def replace(obj: T, **changes: Any) -> T:
    """``dataclasses.replace`` re-exported for pytree dataclasses."""
    return dataclasses.replace(obj, **changes)


def batched_like(tree: T, like: Any) -> T:
    """``tree`` itself, but under ``vmap`` batched wherever ``like`` is, leaf by leaf.

    For the initial carry of a loop: ``vmap`` of a ``scan``, ``fori_loop`` or ``while_loop`` whose
    carry starts as a constant (``jnp.zeros(...)``, a counter) but is batched after one trip batches
    the loop's body twice, the first time in vain, and a closed loop's nested loops multiply that
    into seconds of tracing. Each leaf is selected with itself (``where(p, v, v)``) on a predicate
    that depends on ``like``: the values are the same, and XLA removes nearly all of these selects
    (DO-AFMPC's chunk program keeps 3 of them and 7 tests of a first element, against 453 kernels).
    """

    def first(a):
        a = jnp.ravel(a)[0]
        return jnp.isnan(a) if jnp.issubdtype(a.dtype, jnp.inexact) else a != 0

    leaves = [a for a in jax.tree_util.tree_leaves(like) if jnp.size(a)]
    if not leaves:
        return tree
    pred = functools.reduce(jnp.logical_or, map(first, leaves))
    return jax.tree_util.tree_map(lambda v: jnp.where(pred, v, v), tree)


def all_batched(axis_size: int, in_batched, *args: Any) -> list:
    """The arguments of a ``custom_vmap`` rule, each with the batch axis first (broadcast where the
    rule's ``in_batched`` says it has none)."""
    return [
        a if batched else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))
        for a, batched in zip(args, in_batched, strict=True)
    ]
