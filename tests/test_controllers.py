"""Every controller, parametrised over the registry: limits, vmap, jit, recompilation, LQR limit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxquad._pytree import replace
from jaxquad.controllers import CONTROLLER_NAMES, afmpc, do_afmpc, linear_mpc, make_controller
from jaxquad.params import InputLimits, paper_limits
from jaxquad.scenario import constant, paper_scenario
from jaxquad.simulate import plant, simulate

NOMINAL = np.array([0.029, 0.029, 0.055])
# Batched and unbatched XLA kernels may round differently in the last bit.
# The closed loop itself is well conditioned (a 1e-13 change of inertia moves
# the states by ~5e-13), but the QP's stopping test and restarts are discrete
# decisions: a last-bit difference can stop it an iteration earlier or later,
# which moves its solution within its tolerance (1e-6 relative, ~2e-6 N m).
# One sample of a 2e-6 N m torque difference moves a body rate by
# 2e-6 * 0.2 / 0.029 ~ 1.4e-5 rad/s, hence the state tolerance below.
# Integer and boolean outputs must agree exactly, except the QP's iteration
# count, which is exactly the quantity that may differ.
VMAP_ATOL = 2e-5


def stack(trees):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


# One jitted function for the module: cases with equal structure share a compilation.
SIM = jax.jit(simulate)
STEPS = 40


def run(controller, scenario, p):
    return SIM(controller, scenario, p)


def counted_simulate():
    """A jitted simulate and the list its traces append to."""
    traces = []

    def counted(ctrl, scenario, p):
        traces.append(1)
        return simulate(ctrl, scenario, p)

    return jax.jit(counted), traces


def assert_limits_respected(u, limits):
    """|u| <= u_max and |u(k) - u(k-1)| <= du_max on every step (u(-1) = 0).

    saturate() clips to [max(-u_max, u_prev - du), min(u_max, u_prev + du)],
    so the amplitude holds exactly; the difference u - u_prev is recomputed
    here in floating point and may exceed du_max by a rounding of u_prev (a
    few ulp of 1 N m), never more.
    """
    u = np.asarray(u)
    u_max, du_max = np.asarray(limits.u_max), np.asarray(limits.du_max)
    assert np.all(np.abs(u) <= u_max)
    du = np.diff(np.concatenate([np.zeros((1, 3)), u]), axis=0)
    assert np.all(np.abs(du) <= du_max + 8 * np.finfo(u.dtype).eps)
    at_limit = (np.abs(u) >= u_max * (1 - 1e-9)) | (np.abs(du) >= du_max * (1 - 1e-9))
    return at_limit.mean()


@pytest.mark.quick
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_applied_input_respects_limits_on_every_step(name):
    ctrl = make_controller(name)
    cases = [
        (paper_scenario("tracking", steps=STEPS), NOMINAL),
        (paper_scenario("hover-disturbance", disturbance_amplitude=0.3, steps=STEPS), NOMINAL * 0.9),
        # Attitude steps from rest drive every controller into its limits.
        (
            replace(
                paper_scenario("hover-disturbance", disturbance_amplitude=0.05, steps=STEPS),
                reference=constant([0.6, -0.6, 1.0]),
            ),
            NOMINAL * 1.1,
        ),
    ]
    hit = []
    for scenario, inertia in cases:
        traj = run(ctrl, scenario, plant(inertia)).trajectory
        hit.append(assert_limits_respected(traj.control.u, ctrl.limits))
    assert max(hit) > 0.05, "the limit test never reached a limit"


@pytest.mark.quick
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_vmap_equals_python_loop(name, rng):
    ctrl = make_controller(name)
    scenario = paper_scenario("tracking", disturbance_amplitude=0.05, steps=STEPS)
    inertias = NOMINAL * rng.uniform(0.85, 1.15, (4, 3))
    plants = [plant(j) for j in inertias]
    batched = jax.jit(jax.vmap(simulate, in_axes=(None, None, 0)))(ctrl, scenario, stack(plants))
    for i, p in enumerate(plants):
        single = run(ctrl, scenario, p)
        leaves = jax.tree_util.tree_leaves_with_path(single)
        for (path, a), b in zip(leaves, jax.tree_util.tree_leaves(batched), strict=True):
            a, b = np.asarray(a), np.asarray(b[i])
            if "qp_iterations" in jax.tree_util.keystr(path):
                continue
            if np.issubdtype(a.dtype, np.floating):
                np.testing.assert_allclose(b, a, rtol=0, atol=VMAP_ATOL, err_msg=jax.tree_util.keystr(path))
            else:
                np.testing.assert_array_equal(b, a, err_msg=jax.tree_util.keystr(path))


# MPC and AFMPC run DO-AFMPC's code with other leaves (one program), and op-by-op execution computes
# both sides of every jnp.where anyway: DO-AFMPC's case covers them (each MPC case costs ~1 min).
@pytest.mark.parametrize("name", [n for n in CONTROLLER_NAMES if n not in ("mpc", "afmpc")])
def test_jit_equals_no_jit(name):
    ctrl = make_controller(name)
    # Two samples: the second starts from the state the first carried (eager execution is slow).
    scenario = paper_scenario("hover-disturbance", steps=2)
    p = plant(NOMINAL * 1.05)
    jitted = run(ctrl, scenario, p)
    with jax.disable_jit():
        eager = simulate(ctrl, scenario, p)
    for a, b in zip(jax.tree_util.tree_leaves(jitted), jax.tree_util.tree_leaves(eager), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)


@pytest.mark.quick
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_second_call_with_new_values_does_not_recompile(name):
    f, traces = counted_simulate()
    scenario = paper_scenario("tracking", steps=10)
    f(make_controller(name), scenario, plant(NOMINAL)).metrics.rmse_rad.block_until_ready()
    # New gains, limits, inertias and disturbance values: leaves only, same shapes.
    other = jax.tree_util.tree_map(
        lambda v: v * 1.01 if jnp.issubdtype(v.dtype, jnp.floating) else v, make_controller(name)
    )
    f(other, paper_scenario("hover-disturbance", steps=10), plant(NOMINAL * 0.9))
    assert len(traces) == 1


@pytest.mark.quick
def test_the_mpc_family_shares_one_compiled_program():
    """MPC, AFMPC and DO-AFMPC differ in leaves only: one trace serves all three (the first run
    of a study compiles one MPC program, not three)."""
    f, traces = counted_simulate()
    scenario = paper_scenario("tracking", steps=10)
    for make in (linear_mpc, afmpc, do_afmpc):
        f(make(), scenario, plant(NOMINAL)).metrics.rmse_rad.block_until_ready()
    assert len(traces) == 1


def test_linear_mpc_in_afmpc_shapes_is_the_hover_model_at_np_10():
    """The linear MPC's hover rule among eight inactive ones blends to the hover model exactly,
    and its QP (predicted over Np_max = 20, the steps beyond Np = 10 masked) is the one of a
    10-step prediction built independently (numpy, by powers of A)."""
    ctrl = linear_mpc()
    assert int(ctrl.np_init) == 10 and ctrl.np_max == 20 and not bool(ctrl.adaptive)
    x = jnp.asarray([0.3, 0.1, -0.2, 0.05, 0.1, 0.0])  # far from hover: the blend would move
    state = ctrl.init(x)
    hover = jax.tree_util.tree_map(lambda m: m[0], state.model.local)
    problem = ctrl.qp_problem(state, x, jnp.zeros((21, 3)))
    for a, b in zip(jax.tree_util.tree_leaves(problem.model), jax.tree_util.tree_leaves(hover), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    A, B, R = (np.asarray(v) for v in (hover.A, hover.B, hover.R))
    out = [0, 2, 4]
    free, G = [], np.zeros((30, 9))
    xj = np.asarray(x)
    for j in range(1, 11):
        xj = A @ xj + R
        free.append(xj[out])
        for i in range(j):
            blk = min(i, 2)
            G[3 * (j - 1) : 3 * j, 3 * blk : 3 * blk + 3] += (np.linalg.matrix_power(A, j - 1 - i) @ B)[out]
    q = np.tile(np.asarray(ctrl.q), 10)
    H = 2 * (G.T @ (q[:, None] * G) + np.diag(np.tile(np.asarray(ctrl.w), 3)))
    g = 2 * G.T @ (q * np.concatenate(free))
    np.testing.assert_allclose(np.asarray(problem.H), H, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(problem.g), g, rtol=1e-10, atol=1e-12)


@pytest.mark.quick
def test_unconstrained_long_horizon_mpc_equals_discrete_lqr(rng):
    # With Nc = Np long and no limits, the first move of the finite-horizon LQ
    # problem converges to the infinite-horizon LQR feedback u = -K x on the
    # same (hover) model. The gap decays like rho^(2N) with rho = 0.24 the LQR
    # closed loop's spectral radius: at N = 40 it is far below round-off, so
    # 1e-6 relative leaves room only for the QP's accuracy.
    n = 40
    inf = jnp.full(3, jnp.inf)
    ctrl = linear_mpc(np_horizon=n, n_c=n, limits=InputLimits(u_max=inf, du_max=inf), qp_max_iter=5)
    x0 = jnp.zeros(6)
    state = ctrl.init(x0)
    lin = jax.tree_util.tree_map(lambda m: m[0], state.model.local)
    A, B = np.asarray(lin.A), np.asarray(lin.B)
    Cy = np.eye(6)[[0, 2, 4]]
    Q = Cy.T @ np.diag(np.asarray(ctrl.q)) @ Cy
    R = np.diag(np.asarray(ctrl.w))
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    step = jax.jit(ctrl.step)
    for x in rng.normal(0, 0.3, (5, 6)):
        _, out = step(state, jnp.asarray(x), jnp.zeros((n + 1, 3)))
        np.testing.assert_allclose(np.asarray(out.u), -K @ x, rtol=1e-6, atol=1e-9)


@pytest.mark.quick
def test_observer_removes_a_constant_matched_disturbance():
    # STEPS, as in the tests above, so it reuses their program: DO-AFMPC's steady RMSE is at most
    # 5.2e-5 rad there (2.5e-5 at 100 steps), AFMPC's 0.014-0.074 rad either way.
    scenario = replace(
        paper_scenario("hover-disturbance", steps=STEPS), disturbance=constant([0.05, -0.04, 0.02])
    )
    p = plant(NOMINAL)
    with_obs = run(do_afmpc(), scenario, p).metrics.rmse_steady_rad
    without = run(afmpc(), scenario, p).metrics.rmse_steady_rad
    # Without integral action an MPC holds a steady offset d / (its stiffness);
    # the observer's estimate converges (error x Lambda per step) and cancels it.
    assert np.all(np.asarray(without) > 1e-2)
    assert np.all(np.asarray(with_obs) < 1e-3)


def law(np_prev: int, e: float, threshold: float, np_min=6, np_max=20, alpha=1) -> int:
    """Section 4.3 by hand: shrink by alpha above the threshold, grow below, within [Np_min, Np_max]."""
    return max(np_prev - alpha, np_min) if e > threshold else min(np_prev + alpha, np_max)


@pytest.mark.quick
@pytest.mark.parametrize("order", ["before-solve", "after-solve"])
def test_the_horizon_sequence_is_the_law_applied_to_the_run(order):
    # Threshold 0.05 rad: the tracking run's errors cross it both ways, so both branches of the law act.
    threshold = 0.05
    ctrl = do_afmpc(threshold=threshold, horizon_update=order)
    traj = run(ctrl, paper_scenario("tracking", steps=STEPS), plant(NOMINAL)).trajectory
    used = np.asarray(traj.control.horizon)  # the Np each step's QP used
    x, r = np.asarray(traj.x), np.asarray(traj.reference)
    e = np.linalg.norm(x[:-1, [0, 2, 4]] - r[:-1], axis=1)  # e(k) = ||y(k) - r(k)||, what step k saw
    expected, np_ = [], 10  # start Np = 10 (note 11)
    for k in range(STEPS):
        adapted = law(np_, e[k], threshold)
        # before-solve: step k solves with the Np adapted from e(k); after-solve: with the one it had.
        expected.append(adapted if order == "before-solve" else np_)
        np_ = adapted
    np.testing.assert_array_equal(used, expected)
    assert (np.diff(expected) > 0).any() and (np.diff(expected) < 0).any()  # both branches taken
    assert expected[0] == (9 if order == "before-solve" else 10)


@pytest.mark.quick
@pytest.mark.parametrize(
    "options, field",
    [
        ({"np_min": 25}, "np_min"),
        ({"np_init": 3}, "np_init"),
        ({"w": (0.1, 0.0, 0.1)}, "w"),
        ({"observer_lambda": (0.5, 1.0, 0.5)}, "observer_lambda"),
        ({"inertia": (0.029, -1, 0.05)}, "model_inertia"),
    ],
)
def test_bad_options_are_rejected_by_name(options, field):
    with pytest.raises(ValueError, match=field):
        make_controller("do-afmpc", **options)


@pytest.mark.quick
def test_paper_limits_are_the_default():
    lim = make_controller("do-afmpc").limits
    np.testing.assert_array_equal(lim.u_max, paper_limits().u_max)
