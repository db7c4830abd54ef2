"""Gradients of closed-loop metrics through the whole loop (QP by implicit differentiation) against
central finite differences in float64.

Reference: the jitted forward loop re-run on perturbed parameters, at two step sizes, at several
points (two plants, the tracking and the hover-disturbance scenario). The points are smooth ones: the
quotients at h and h/10 agree to 1e-5 relative, so no active-set switch, horizon change or saturation
edge lies within h (these loops are rough at small scales, docs/model.md "Gradients through the closed
loop": a jump gives O(1) disagreement). Steps are 1e-5 of max(|value|, 0.1), relative for the small
inertias; the quotient's noise then comes from the QP's 1e-6 tolerance on non-polished solves and stays
below 1e-6 relative. Tolerance 1e-5 relative (+1e-9 absolute); a missing chain-rule term gives O(1).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.controllers import make_controller
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate

# One worker runs the module: the DO-AFMPC cases share their programs, compiled once, not on both
# workers at once.
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("gradients")]
STEPS = 30


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def tracking_cost(ctrl, pl, scen):
    return jnp.sum(simulate(ctrl, scen, pl).metrics.rmse_rad ** 2)


def set_leaf(obj, path, value):
    head, *rest = path.split(".")
    if not rest:
        return dataclasses.replace(obj, **{head: value})
    return dataclasses.replace(obj, **{head: set_leaf(getattr(obj, head), ".".join(rest), value)})


def get_leaf(obj, path):
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


CASES = {
    "do-afmpc": [
        "c:q",
        "c:w",
        "c:observer_lambda",
        "c:sigma_deg",
        "p:inertia",
        "s:disturbance.amplitude",
        "s:disturbance.omega",
        "s:disturbance.phase",
    ],
    "pid": ["c:kp", "c:ki", "c:kd", "p:inertia"],
}


def central_difference(forward, args, slot, path, value, i, h):
    out = []
    for sign in (1, -1):
        v = value.copy()
        v.flat[i] += sign * h
        moved = list(args)
        moved[slot] = set_leaf(args[slot], path, jnp.asarray(v, jnp.float64))
        out.append(float(forward(*moved)))
    return (out[0] - out[1]) / (2 * h)


@pytest.mark.parametrize(
    "controller,scenario,inertia_scale,amplitude",
    [
        ("do-afmpc", "tracking", [1.05, 1.05, 1.05], 0.05),
        ("do-afmpc", "hover-disturbance", [0.93, 1.02, 0.96], 0.08),
        ("pid", "tracking", [1.05, 1.05, 1.05], 0.05),
        ("pid", "hover-disturbance", [0.93, 1.02, 0.96], 0.08),
    ],
)
def test_closed_loop_gradients_match_central_differences(controller, scenario, inertia_scale, amplitude):
    dtype = jnp.float64
    ctrl = make_controller(controller, dtype=dtype)
    scen = paper_scenario(scenario, disturbance_amplitude=amplitude, steps=STEPS, dtype=dtype)
    pl = plant(np.array([0.029, 0.029, 0.055]) * np.array(inertia_scale), dtype=dtype)
    args = [ctrl, pl, scen]
    grads = jax.jit(jax.grad(tracking_cost, argnums=(0, 1, 2), allow_int=True))(*args)
    forward = jax.jit(tracking_cost)
    for spec in CASES[controller]:
        kind, path = spec.split(":")
        slot = {"c": 0, "p": 1, "s": 2}[kind]
        value = np.asarray(get_leaf(args[slot], path), np.float64)
        grad = np.asarray(get_leaf(grads[slot], path)).ravel()
        for i in range(value.size):
            h = 1e-5 * max(abs(value.flat[i]), 0.1)  # inertias are ~0.03: a step relative to them
            fd = central_difference(forward, args, slot, path, value, i, h)
            fd_fine = central_difference(forward, args, slot, path, value, i, h / 10)
            assert abs(fd - fd_fine) <= 1e-5 * abs(fd) + 1e-10, (spec, i, "not a smooth point")
            assert abs(grad[i] - fd) <= 1e-5 * abs(fd) + 1e-9, (spec, i, grad[i], fd)
