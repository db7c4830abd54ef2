"""Reference and disturbance signals, and the paper's scenarios (Section 6).

Signals are sums of an offset and a sinusoid per axis, evaluated analytically,
so a controller can preview the reference ``Np_max`` samples ahead and the
plant integrator can evaluate the disturbance at every RK4 stage.

The paper's tracking references (note 15), with k the sample index and
t = k dt (dt = 0.2 s):

    r1 = cos(0.2 k - 0.1),  r2 = sin(0.05 pi k),  r3 = cos(0.2 k - 0.1)  [rad]

are a manoeuvre in seconds: sinusoids of t with angular frequencies 0.2/0.2 = 1
and 0.05 pi/0.2 = 0.25 pi rad/s, the paper's own, whatever a study's dt (a study
at dt = 0.1 s flies the same manoeuvre, sampled twice as often). The disturbance
scenario (note 17) is hover with d(t) = 0.1 sin(2 pi 0.0318 t) N m on all three
axes. Step and doublet references (:func:`step_reference`) are in seconds too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jaxquad._arrays import array_module, device_array
from jaxquad._pytree import pytree_dataclass, static_field
from jaxquad.choices import SCENARIOS
from jaxquad.params import default_dtype
from jaxquad.signals import Table

PAPER_DT = 0.2
PAPER_STEPS = 150
#: Paper 6.2: disturbance amplitude (N m) and frequency (Hz).
PAPER_DISTURBANCE_AMPLITUDE = 0.1
PAPER_DISTURBANCE_FREQUENCY_HZ = 0.0318


@pytree_dataclass
class Sinusoid:
    """s_i(t) = offset_i + amplitude_i sin(omega_i t + phase_i), per axis.

    Attributes:
        offset: (3,).
        amplitude: (3,).
        omega: (3,) angular frequency, rad/s.
        phase: (3,) rad.
    """

    offset: Array
    amplitude: Array
    omega: Array
    phase: Array

    def __call__(self, t: Array) -> Array:
        """Value at time(s) ``t``: shape ``t.shape + (3,)``."""
        t = jnp.asarray(t, self.offset.dtype)[..., None]
        return self.offset + self.amplitude * jnp.sin(self.omega * t + self.phase)


def constant(value=0.0, dtype=None) -> Sinusoid:
    dtype = dtype or default_dtype()
    xp = array_module(value)
    v = device_array(xp.broadcast_to(xp.asarray(value, dtype), (3,)))
    z = device_array(np.zeros(3, dtype))
    return Sinusoid(offset=v, amplitude=z, omega=z, phase=z)


@pytree_dataclass
class Scenario:
    """What the closed loop is asked to do.

    Attributes:
        reference: r(t), rad, for y = [phi, theta, psi].
        disturbance: d(t), additive body torque, N m.
        x0: (6,) initial state.
        dt: sample time, s.
        noise_std: (6,) standard deviation of white Gaussian sensor noise on
            the measured state (rad, rad/s); used only when ``noisy``.
        noise_key: PRNG key of the noise (``jax.random.PRNGKey``); sample k's
            noise is drawn from ``fold_in(noise_key, k)``, so it depends on the
            sample's key and k only, never on batching.
        steps: static number of control samples N.
        noisy: static; False skips the noise generation altogether.
        sensor_bias: (6,) constant bias on the measured state [phi, p, theta, q, psi, r] (rad,
            rad/s); used only when ``biased`` (None is fine without it).
        biased: static; False adds no bias, not even a zero one (the program of a loop without it).
    """

    reference: Sinusoid
    disturbance: Sinusoid
    x0: Array
    dt: Array
    noise_std: Array = None
    noise_key: Array = None
    steps: int = static_field(default=PAPER_STEPS)
    noisy: bool = static_field(default=False)
    sensor_bias: Array = None
    biased: bool = static_field(default=False)

    def measure(self, x: Array, k: Array) -> Array:
        """What the controller sees at sample k: the state, plus noise if ``noisy``, plus the bias
        if ``biased``."""
        measured = x
        if self.noisy:
            noise = jax.random.normal(jax.random.fold_in(self.noise_key, k), x.shape, x.dtype)
            measured = measured + self.noise_std * noise
        if self.biased:
            measured = measured + self.sensor_bias
        return measured


def paper_reference(dtype=None) -> Sinusoid:
    """Note 15's references as continuous-time sinusoids (rad), at the paper's frequencies in rad/s.

    The paper writes them per sample at dt = 0.2 s; the frequencies are formed from that dt, as
    0.2 / 0.2 and 0.05 pi / 0.2, so the sample time of a study never changes the manoeuvre.
    """
    dtype = dtype or default_dtype()
    w1, w2 = 0.2 / PAPER_DT, 0.05 * np.pi / PAPER_DT
    return Sinusoid(
        offset=device_array(np.zeros(3), dtype),
        amplitude=device_array(np.ones(3), dtype),
        omega=device_array([w1, w2, w1], dtype),
        # cos(a) = sin(a + pi/2): r1 = cos(0.2k - 0.1) = sin(w1 t - 0.1 + pi/2).
        phase=device_array([np.pi / 2 - 0.1, 0.0, np.pi / 2 - 0.1], dtype),
    )


def step_reference(amplitude, start, *, duration=None, dtype=None) -> Table:
    """A step, or with ``duration`` a doublet, of ``amplitude`` rad per axis starting at ``start`` s.

    r(t) = 0 before ``start`` and ``amplitude`` from it (a step); a doublet is ``+amplitude`` on
    [start, start + duration), ``-amplitude`` on [start + duration, start + 2 duration), then 0.
    A held :class:`jaxquad.signals.Table` of these breakpoints, so a sample at a breakpoint
    already takes the new value, and the preview past the run's end sees the last one.

    Args:
        amplitude: rad, a scalar for all axes or (3,) (roll, pitch, yaw).
        start: s, >= 0.
        duration: s, > 0: each half of a doublet; None for a step.
    """
    dtype = dtype or default_dtype()
    a = np.broadcast_to(np.asarray(amplitude, float), (3,))
    # A row of zeros before start: a held table keeps its first row's value before its first time.
    times, values = [start - 1.0, start], [np.zeros(3), a]
    if duration is not None:
        times += [start + duration, start + 2 * duration]
        values += [-a, np.zeros(3)]
    return Table(
        times=device_array(np.asarray(times), dtype),
        values=device_array(np.stack(values), dtype),
        scale=device_array(1.0, dtype),
        shift=device_array(0.0, dtype),
        hold=True,
    )


def sine_disturbance(
    amplitude=PAPER_DISTURBANCE_AMPLITUDE,
    frequency_hz=PAPER_DISTURBANCE_FREQUENCY_HZ,
    phase=0.0,
    dtype=None,
) -> Sinusoid:
    """d(t) = amplitude sin(2 pi f t + phase) on each axis (scalars or (3,))."""
    dtype = dtype or default_dtype()
    xp = array_module(amplitude, frequency_hz, phase)
    b = lambda v: xp.broadcast_to(xp.asarray(v, dtype), (3,))  # noqa: E731
    return Sinusoid(
        offset=device_array(np.zeros(3, dtype)),
        amplitude=device_array(b(amplitude)),
        omega=device_array(2 * np.pi * b(frequency_hz)),
        phase=device_array(b(phase)),
    )


def paper_scenario(
    name: str,
    *,
    disturbance_amplitude: float | None = None,
    steps: int = PAPER_STEPS,
    dt: float = PAPER_DT,
    dtype=None,
) -> Scenario:
    """One of the paper's scenarios.

    Args:
        name: ``"tracking"`` (note 15, no disturbance by default) or
            ``"hover-disturbance"`` (note 17, r = 0, 0.1 N m sine by default).
        disturbance_amplitude: N m, overrides the scenario's default amplitude
            (the paper's 0.0318 Hz sine on all three axes).
        steps: number of samples.
        dt: sample time, s (the references stay the same functions of time).
    """
    dtype = dtype or default_dtype()
    if name == "tracking":
        reference = paper_reference(dtype)
        amplitude = 0.0 if disturbance_amplitude is None else disturbance_amplitude
    elif name == "hover-disturbance":
        reference = constant(0.0, dtype)
        amplitude = PAPER_DISTURBANCE_AMPLITUDE if disturbance_amplitude is None else disturbance_amplitude
    else:
        raise ValueError(f"scenario must be one of {', '.join(SCENARIOS)}; got {name!r}")
    return Scenario(
        reference=reference,
        disturbance=sine_disturbance(amplitude, dtype=dtype),
        x0=device_array(np.zeros(6, dtype)),
        dt=device_array(dt, dtype),
        noise_std=device_array(np.zeros(6, dtype)),
        noise_key=jax.random.PRNGKey(0),
        steps=steps,
    )
