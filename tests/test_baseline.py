"""The numpy/QP-solver baseline of benchmarks/ computes the same closed loop as jaxquad's simulate.

This is what makes the speed ratio of benchmarks/bench_baseline.py fair: the baseline
(benchmarks/baseline_numpy.py) is an independent numpy implementation (its own Jacobian, blend,
condensing, observer and RK4) driving an established QP solver, and its trajectory must agree with
``jaxquad.simulate.simulate`` for the same controller, scenario and plant.
"""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxquad.controllers import make_controller
from jaxquad.scenario import paper_scenario
from jaxquad.simulate import plant, simulate

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from baseline_numpy import run_baseline  # noqa: E402

pytestmark = pytest.mark.quick

pytest.importorskip("daqp")

STEPS = 30


@pytest.fixture(scope="module")
def loops():
    """DO-AFMPC on the tracking scenario with a disturbance and a 5% inertia mismatch, float64."""
    dtype = jnp.float64
    ctrl = make_controller("do-afmpc", dtype=dtype)
    scen = paper_scenario("tracking", disturbance_amplitude=0.05, steps=STEPS, dtype=dtype)
    pl = plant(np.array([0.029, 0.029, 0.055]) * 1.05, dtype=dtype)
    traj = jax.jit(simulate)(ctrl, scen, pl).trajectory
    return ctrl, scen, pl, traj


# Tolerances on the state (rad, rad/s) and input (N m). jaxquad's QP is polished to the exact
# active-set solution (float64: ~1e-10 N m, see tests/test_qp_closed_loop.py).
# - DAQP is an active-set method: exact up to round-off too (its primal_tol set to 1e-10), so the
#   two loops differ only by round-off of 9x9 solves with cond(H) ~ 1e5 (measured ~1e-13); 1e-9.
# - OSQP is ADMM: polishing makes it exact only when it finds a non-empty active set; on
#   unconstrained samples it returns the ADMM iterate, accurate to about eps_abs + eps_rel * scale
#   (|H|, |g| ~ 1e2 here). With eps = 1e-9 that is ~1e-7 N m per sample at most, and the closed
#   loop (stable, Lambda = 0.5) does not amplify it over 30 samples (measured 2e-8): 1e-6.
@pytest.mark.parametrize("solver, eps, tol", [("daqp", 1e-10, 1e-9), ("osqp", 1e-9, 1e-6)])
def test_baseline_matches_simulate(loops, solver, eps, tol):
    pytest.importorskip(solver)
    ctrl, scen, pl, traj = loops
    base = run_baseline(ctrl, scen, pl, solver=solver, eps=eps)
    assert base.valid.all() and np.asarray(traj.valid).all()
    # The adaptive horizon is a discrete decision: it must be identical, sample for sample.
    np.testing.assert_array_equal(base.horizon, np.asarray(traj.control.horizon))
    np.testing.assert_allclose(base.x, np.asarray(traj.x), atol=tol, rtol=0)
    np.testing.assert_allclose(base.u, np.asarray(traj.control.u), atol=tol, rtol=0)
    np.testing.assert_allclose(base.d_hat, np.asarray(traj.control.d_hat), atol=tol, rtol=0)
    # The loop reaches the input limits (so the QP's constraints matter) and the observer acts.
    u_max = np.asarray(ctrl.limits.u_max)
    assert np.any(np.abs(base.u) >= u_max - 1e-9)
    assert np.abs(base.d_hat).max() > 1e-3
