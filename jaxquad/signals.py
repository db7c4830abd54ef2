"""A user's reference or disturbance signals: a table (from a CSV file) or a JAX-traceable function.

Both are signals like :class:`jaxquad.scenario.Sinusoid`: ``signal(t)`` has shape ``t.shape + (3,)``
(roll, pitch, yaw: rad for a reference, N m for a disturbance), so the loop previews a reference
and the plant integrator evaluates a disturbance at every RK4 stage. Each carries two leaves a
study may sample (``reference_scale``, ``disturbance_shift_s``, ...):

    signal(t) = scale * s(t - shift)

The table's samples and times are leaves too (a table never recompiles for new values of the same
length); the function is static (a new function is a new program).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import Array

from jaxquad._pytree import pytree_dataclass, static_field

#: How a table is read between its rows: ``linear`` interpolation, or ``hold`` (the value of the
#: last row at or before t: steps stay steps).
INTERPOLATIONS = ("linear", "hold")


@pytree_dataclass
class Table:
    """s(t) from rows (t_i, s_i), t strictly increasing; outside [t_0, t_end] the end values hold.

    Attributes:
        times: (m,) s.
        values: (m, 3).
        scale, shift: () the factor on the values and the delay in s.
        hold: static, zero-order hold instead of linear interpolation.
    """

    times: Array
    values: Array
    scale: Array
    shift: Array
    hold: bool = static_field(default=False)

    def __call__(self, t: Array) -> Array:
        tau = jnp.asarray(t, self.values.dtype) - self.shift
        if self.hold:
            i = jnp.clip(jnp.searchsorted(self.times, tau, side="right") - 1, 0, self.times.shape[0] - 1)
            s = self.values[i]
        else:
            s = jnp.stack([jnp.interp(tau, self.times, self.values[:, a]) for a in range(3)], axis=-1)
        return self.scale * s


@pytree_dataclass
class Function:
    """s(t) = ``fn(t)``, a user's JAX-traceable function of a scalar time returning (3,).

    Attributes:
        scale, shift: () the factor on the values and the delay in s.
        fn: static.
    """

    scale: Array
    shift: Array
    fn: Callable[[Array], Array] = static_field(default=None)

    def __call__(self, t: Array) -> Array:
        tau = jnp.asarray(t, self.scale.dtype) - self.shift
        flat = jax.vmap(lambda s: jnp.asarray(self.fn(s), self.scale.dtype).reshape(3))(tau.reshape(-1))
        return self.scale * flat.reshape((*tau.shape, 3))
