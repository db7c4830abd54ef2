"""A user disturbance for jaxquad: two 1-cosine gusts on roll and pitch (a function of time, in N m).

A 1-cosine gust of amplitude A and length T starting at t0 is A/2 (1 - cos(2 pi (t - t0) / T)) on
[t0, t0 + T] and 0 elsewhere: the discrete-gust shape of aircraft loads standards. jaxquad evaluates
it at every RK4 stage, so it must be a JAX-traceable function of a scalar time returning (3,)
torques about the roll, pitch and yaw axes. A study scales it with [uncertain.disturbance_scale].
"""

import jax.numpy as jnp

#: (start s, length s, amplitude N m on roll, pitch, yaw)
GUSTS = ((4.0, 3.0, (0.08, 0.05, 0.0)), (16.0, 2.0, (-0.05, 0.08, 0.01)))


def one_minus_cosine(t, start, length):
    inside = (t >= start) & (t <= start + length)
    return jnp.where(inside, 0.5 * (1 - jnp.cos(2 * jnp.pi * (t - start) / length)), 0.0)


def gust(t):
    # The torques in the time's precision (the study's), whatever JAX's default float is.
    return sum(one_minus_cosine(t, s, n) * jnp.asarray(a, jnp.result_type(t)) for s, n, a in GUSTS)
