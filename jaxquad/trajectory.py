"""The time series of one closed loop: what :func:`jaxquad.simulate.simulate` records and
:mod:`jaxquad.metrics` reads.

Its own module so that the metrics (which read a trajectory) and the loop (which writes one and then
computes its metrics) both depend on it, and not on each other.
"""

from __future__ import annotations

from jax import Array

from jaxquad._pytree import pytree_dataclass
from jaxquad.controllers.base import ControlOutput


@pytree_dataclass
class Trajectory:
    """Per-sample time series of one closed loop (N samples).

    Attributes:
        t: (N+1,) times, s.
        x: (N+1, 6) states x(0..N).
        reference: (N+1, 3) r(0..N), rad.
        d: (N, 3) true disturbance at the sample times, N m.
        valid: (N+1,) bool, False from the first diverged sample on.
        control: what the controller did at samples 0..N-1, a :class:`ControlOutput` whose leaves
            have a leading (N,) axis: ``control.u`` (N, 3) the applied inputs, ``control.horizon``
            (N,), ``control.qp_converged`` (N,), ...
    """

    t: Array
    x: Array
    reference: Array
    d: Array
    valid: Array
    control: ControlOutput
