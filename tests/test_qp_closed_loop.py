"""QPs recorded from real closed loops, solved again by DAQP."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_reference import daqp_solve

from jaxquad._pytree import replace
from jaxquad.controllers import afmpc, do_afmpc, linear_mpc
from jaxquad.scenario import constant, paper_scenario
from jaxquad.simulate import plant, simulate

NOMINAL = np.array([0.029, 0.029, 0.055])

# One worker runs the module, so each dtype's program compiles once, not on both workers at once.
pytestmark = [pytest.mark.quick, pytest.mark.xdist_group("qp-closed-loop")]


@jax.jit
def _probed(ctrl, scenario, p):
    return simulate(ctrl, scenario, p, probe=ctrl.qp_problem)


def recorded_problems(ctrl, dtype):
    """The QP of every step of three closed loops that reach their limits.

    The three scenarios share one pytree structure, and MPC, AFMPC and DO-AFMPC differ in leaves
    only (tests/test_controllers.py), so this compiles once per dtype: the probe is the traced
    controller's own method, not a static argument that would differ per controller.
    """
    cases = [
        (paper_scenario("tracking", steps=40, dtype=dtype), NOMINAL),
        (
            paper_scenario("hover-disturbance", disturbance_amplitude=0.12, steps=40, dtype=dtype),
            NOMINAL * 0.9,
        ),
        # Attitude steps that drive the inputs into their limits.
        (
            replace(
                paper_scenario("hover-disturbance", disturbance_amplitude=0.05, steps=40, dtype=dtype),
                reference=constant([0.6, -0.6, 1.0], dtype),
            ),
            NOMINAL * 1.1,
        ),
    ]
    out = []
    for scenario, inertia in cases:
        res = _probed(ctrl, scenario, plant(inertia, dtype=dtype))
        out.append((res.probe, res.trajectory))
    return out


@pytest.mark.parametrize("make", [linear_mpc, afmpc, do_afmpc], ids=["mpc", "afmpc", "do-afmpc"])
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_closed_loop_qps_match_daqp(make, dtype):
    ctrl = make(dtype=dtype)
    n_active = n_total = 0
    for problems, traj in recorded_problems(ctrl, dtype):
        # The controller's own answer at each step: u_c(k) + u_d before the
        # final saturation is the QP's first move; recompute it from the
        # recorded problem exactly as the step does, and compare it with DAQP.
        u_c = np.asarray(traj.control.u_c, np.float64)
        valid = np.asarray(traj.valid)
        assert valid.all(), "a recorded loop diverged"
        for k in range(problems.H.shape[0]):
            H, g, C, lo, up = (
                np.asarray(getattr(problems, n)[k], np.float64) for n in ("H", "g", "C", "lower", "upper")
            )
            x_ref, lam = daqp_solve(H, g, C, lo, up)
            n_active += int(np.any(np.abs(lam) > 1e-9))
            n_total += 1
            # The applied u_c is the QP's first move, projected onto the
            # first move's box (a no-op at the solution, which is feasible).
            # float64: the polish makes the solution exact up to round-off
            # of a 9x9 system with cond(H) ~ 1e5, i.e. ~1e-10 N m; we allow
            # 1e-7. float32: eps 6e-8 x cond ~1e5 ~ 1e-3 relative at worst on
            # the least-determined directions; measured errors are far
            # below that on the first move, we allow 2e-3 N m (0.2% of the
            # 1.182 N m limit).
            tol = 1e-7 if dtype == jnp.float64 else 2e-3
            np.testing.assert_allclose(u_c[k], x_ref[:3], atol=tol, err_msg=f"step {k}")
    assert n_active / n_total > 0.1, "recorded loops never reached a constraint"
