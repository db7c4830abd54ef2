"""The DO-AFMPC closed loop written as a plain Python/numpy loop: the baseline of ``bench_baseline``.

This is how a competent user would write the paper's loop without JAX: one plant, one Python
``for`` over the samples, small numpy arrays, and an established QP solver set up once and then
fed each sample's data through its parameter-update interface, warm-started from its previous
solution:

- ``solver="osqp"`` (default): OSQP 1.x, ``setup`` once with the dense 9x9 upper triangle of H
  and the constant 18x9 constraint matrix, then ``update(Px=, q=, l=, u=)`` per sample with
  ``warm_starting`` on (OSQP starts from its previous primal and dual solution) and
  ``polishing`` on (an active-set refinement, so it returns the exact solution like jaxquad's
  polished GPAD);
- ``solver="daqp"``: DAQP's ``Model``, ``setup`` once and ``update(H=, f=, bupper=, blower=)``
  per sample; DAQP is a dual active-set method and reuses the workspace (and working set) of
  the previous solve.

It computes the same closed loop as :func:`jaxquad.simulate.simulate` for the same controller,
scenario and plant (``tests/test_baseline.py`` checks the trajectories agree), so a speed ratio
between the two compares like with like. Nothing of jaxquad is called inside the loop: the
parameters are read from its pytrees once, and the model, condensing, observer and RK4 plant
are written out again here, in numpy, on purpose (an independent implementation).

Per sample k, in the order of ``jaxquad.controllers.mpc.MPC.step`` and ``simulate``:
blend the T-S model at the measured state, K = (I - Lambda) pinv(B_Z), d_hat = K x - z, adapt
Np from ||y - r(k)||, condense over Np_max with steps beyond Np masked, bounds on u_c shifted
by u_d = -d_hat, solve, u = sat(u_c + u_d), update the observer with the applied u, integrate
the plant with RK4 substeps (disturbance evaluated at every stage), stop cleanly on divergence.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

OUT = np.array([0, 2, 4])  # y = [phi, theta, psi]


@dataclass
class BaselineTrajectory:
    """x (N+1, 6); u, u_c, d_hat (N, 3); horizon (N,); qp_iterations (N,); valid (N+1,)."""

    x: np.ndarray
    u: np.ndarray
    u_c: np.ndarray
    d_hat: np.ndarray
    horizon: np.ndarray
    qp_iterations: np.ndarray
    valid: np.ndarray


def _f(v) -> np.ndarray:
    return np.asarray(v, np.float64)


def _sinusoid(s):
    offset, amplitude, omega, phase = (_f(getattr(s, n)) for n in ("offset", "amplitude", "omega", "phase"))
    return lambda t: offset + amplitude * np.sin(omega * np.asarray(t)[..., None] + phase)


# --- the plant and its linearisation (paper Section 2-3), scalar math on floats ------------------


def _rhs(x, u, a, b):
    phi, p, theta, q, _, r = x
    s, c = math.sin(phi), math.cos(phi)
    qs_rc = q * s + r * c
    return np.array(
        [
            p + qs_rc * math.tan(theta),
            a[0] * q * r + b[0] * u[0],
            q * c - r * s,
            a[1] * p * r + b[1] * u[1],
            qs_rc / math.cos(theta),
            a[2] * p * q + b[2] * u[2],
        ]
    )


def _coefficients(inertia):
    jxx, jyy, jzz = inertia
    return (jyy - jzz) / jxx, (jzz - jxx) / jyy, (jxx - jyy) / jzz


def _jacobian(x, a):
    x1, x2, x3, x4, _, x6 = x
    s1, c1 = math.sin(x1), math.cos(x1)
    t3, c3, s3 = math.tan(x3), math.cos(x3), math.sin(x3)
    qc_rs, rc_qs = x4 * c1 - x6 * s1, x6 * c1 + x4 * s1
    return np.array(
        [
            [t3 * qc_rs, 1, (t3**2 + 1) * rc_qs, s1 * t3, 0, c1 * t3],
            [0, 0, 0, a[0] * x6, 0, a[0] * x4],
            [-rc_qs, 0, 0, c1, 0, -s1],
            [0, a[1] * x6, 0, 0, 0, a[1] * x2],
            [qc_rs / c3, 0, s3 * rc_qs / c3**2, s1 / c3, 0, c1 / c3],
            [0, a[2] * x4, 0, a[2] * x2, 0, 0],
        ]
    )


def _local_models(inertia, centers, dt):
    """A_i, B_i, R_i of the rule base (Euler discretisation at each operating point)."""
    a = _coefficients(inertia)
    b = 1.0 / inertia
    bbar = np.zeros((6, 3))
    bbar[[1, 3, 5], [0, 1, 2]] = b
    As, Bs, Rs = [], [], []
    for phi, theta in centers:
        x_op = np.array([phi, 0.0, theta, 0.0, 0.0, 0.0])
        abar = _jacobian(x_op, a)
        As.append(np.eye(6) + abar * dt)
        Bs.append(bbar * dt)
        Rs.append((_rhs(x_op, np.zeros(3), a, b) - abar @ x_op) * dt)
    return np.array(As), np.array(Bs), np.array(Rs)


class BaselineLoop:
    """One DO-AFMPC (or AFMPC / linear MPC) closed loop in numpy, QP solver set up once.

    Args:
        controller: a :class:`jaxquad.controllers.MPC` (its parameters are read once).
        scenario: a noise-free :class:`jaxquad.scenario.Scenario`.
        plant: a single (unbatched) :class:`jaxquad.simulate.Plant`.
        solver: ``"osqp"`` or ``"daqp"``.
        eps: the QP tolerance (OSQP's eps_abs = eps_rel; DAQP's primal_tol);
            default the controller's ``qp_tol``.
    """

    def __init__(self, controller, scenario, plant, *, solver: str = "osqp", eps: float | None = None):
        if solver not in ("osqp", "daqp"):
            raise ValueError(f"solver must be 'osqp' or 'daqp', got {solver!r}")
        if scenario.noisy:
            raise ValueError("the baseline runs noise-free scenarios only")
        c = controller
        self.solver = solver
        self.eps = float(np.asarray(c.qp_tol)) if eps is None else eps
        self.dt = float(np.asarray(scenario.dt))
        self.steps = scenario.steps
        self.x0 = _f(scenario.x0)
        self.reference = _sinusoid(scenario.reference)
        self.disturbance = _sinusoid(scenario.disturbance)
        self.inertia = _f(plant.inertia)
        self.attitude_bound = float(np.asarray(plant.attitude_bound))
        self.yaw_error_bound = float(np.asarray(plant.yaw_error_bound))
        self.substeps = plant.substeps
        self.np_max, self.n_c = c.np_max, c.n_c
        self.adaptive, self.observer = bool(np.asarray(c.adaptive)), bool(np.asarray(c.observer))
        self.q, self.w, self.lam = _f(c.q), _f(c.w), _f(c.observer_lambda)
        self.threshold = float(np.asarray(c.threshold))
        self.np_init, self.np_min, self.alpha = (int(np.asarray(v)) for v in (c.np_init, c.np_min, c.alpha))
        self.u_max, self.du_max = _f(c.limits.u_max), _f(c.limits.du_max)
        self.centers = np.deg2rad(_f(c.centers_deg))
        self.rules_active = np.asarray(c.rules_active, bool)
        self.sigma = float(np.deg2rad(np.asarray(c.sigma_deg, np.float64)))
        self.local = _local_models(_f(c.model_inertia), self.centers, float(np.asarray(c.dt)))
        # Inputs applied at prediction step j (held after Nc): the block index of each step.
        self.blocks = np.minimum(np.arange(self.np_max), self.n_c - 1)
        nu = 3 * self.n_c
        diff = np.eye(self.n_c) - np.eye(self.n_c, k=-1)
        self.C = np.vstack([np.eye(nu), np.kron(diff, np.eye(3))])
        self.w_diag = np.tile(self.w, self.n_c)
        self.preview_offsets = np.arange(self.np_max + 1)

    # --- one control step ---------------------------------------------------------------------

    def _blend(self, x):
        z = np.array([x[0], x[2]])
        logw = -np.sum((z - self.centers) ** 2, axis=1) / (2 * self.sigma**2)
        logw = np.where(self.rules_active, logw, -np.inf)
        mu = np.exp(logw - logw.max())
        mu /= mu.sum()
        As, Bs, Rs = self.local
        return np.tensordot(mu, As, 1), np.tensordot(mu, Bs, 1), mu @ Rs

    def _gain(self, B):
        return (1.0 - self.lam)[:, None] * np.linalg.solve(B.T @ B, B.T)

    def _condense(self, A, B, R, x, r_future, horizon):
        """H (3Nc, 3Nc), g (3Nc,) by the recursion over the horizon (paper Section 4.1)."""
        nu = 3 * self.n_c
        c, G = x.copy(), np.zeros((6, nu))
        H = np.diag(self.w_diag)
        g = np.zeros(nu)
        for j in range(horizon):  # steps beyond Np have zero weight: skip them
            c = A @ c + R
            G = A @ G
            blk = 3 * self.blocks[j]
            G[:, blk : blk + 3] += B
            dy = G[OUT]
            wdy = self.q[:, None] * dy
            H += dy.T @ wdy
            g += wdy.T @ (c[OUT] - r_future[j])
        return 2.0 * H, 2.0 * g

    def _bounds(self, u_prev, u_d):
        n_c = self.n_c
        lower = np.concatenate(
            [np.tile(-self.u_max - u_d, n_c), u_prev - u_d - self.du_max, np.tile(-self.du_max, n_c - 1)]
        )
        upper = np.concatenate(
            [np.tile(self.u_max - u_d, n_c), u_prev - u_d + self.du_max, np.tile(self.du_max, n_c - 1)]
        )
        return lower, upper

    # --- QP solver: set up once, updated per sample ----------------------------------------------

    def _setup_solver(self, H, g, lower, upper):
        if self.solver == "osqp":
            import osqp
            import scipy.sparse as sp

            n = H.shape[0]
            # A dense upper-triangular pattern, so that every sample's H fits the same structure.
            pattern = sp.triu(np.ones((n, n)), format="csc")
            self._p_rows = pattern.indices
            self._p_cols = np.repeat(np.arange(n), np.diff(pattern.indptr))
            P = sp.csc_matrix((H[self._p_rows, self._p_cols], pattern.indices, pattern.indptr), (n, n))
            self._osqp = osqp.OSQP()
            self._osqp.setup(
                P,
                g,
                sp.csc_matrix(self.C),
                lower,
                upper,
                verbose=False,
                eps_abs=self.eps,
                eps_rel=self.eps,
                polishing=True,
                warm_starting=True,
            )
        else:
            import daqp

            self._daqp = daqp.Model()
            self._daqp.setup(H, g, self.C, upper, lower, np.zeros(len(upper), np.int32))
            settings = self._daqp.settings
            settings["primal_tol"] = self.eps  # dual_tol keeps DAQP's tighter default, 1e-12
            self._daqp.settings = settings

    def _solve(self, H, g, lower, upper, first: bool):
        if first:
            self._setup_solver(H, g, lower, upper)
        if self.solver == "osqp":
            if not first:
                self._osqp.update(Px=H[self._p_rows, self._p_cols], q=g, l=lower, u=upper)
            res = self._osqp.solve(raise_error=False)
            return res.x, res.info.iter
        if not first:
            self._daqp.update(H=H, f=g, bupper=upper, blower=lower)
        x, _, _, info = self._daqp.solve()
        return np.asarray(x), int(info.get("iterations", 0))

    # --- the closed loop ------------------------------------------------------------------------

    def _diverged(self, x, r):
        tilt = max(abs(x[0]), abs(x[2]))
        return (
            not np.all(np.isfinite(x))
            or tilt > self.attitude_bound
            or abs(x[4] - r[2]) > self.yaw_error_bound
        )

    def _plant_step(self, x, u, t0):
        a, b = _coefficients(self.inertia), 1.0 / self.inertia
        h = self.dt / self.substeps
        f = lambda t, x: _rhs(x, u + self.disturbance(t), a, b)  # noqa: E731
        for i in range(self.substeps):
            t = t0 + i * h
            k1 = f(t, x)
            k2 = f(t + h / 2, x + h / 2 * k1)
            k3 = f(t + h / 2, x + h / 2 * k2)
            k4 = f(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def run(self) -> BaselineTrajectory:
        N, dt = self.steps, self.dt
        x = self.x0.copy()
        _, B0, _ = self._blend(x)
        z = self._gain(B0) @ x  # d_hat(0) = 0
        u_prev = np.zeros(3)
        horizon = self.np_init
        alive = not self._diverged(x, self.reference(0.0))
        xs, us, ucs, dhs = np.zeros((N + 1, 6)), np.zeros((N, 3)), np.zeros((N, 3)), np.zeros((N, 3))
        horizons, iters = np.zeros(N, np.int32), np.zeros(N, np.int32)
        valid = np.zeros(N + 1, bool)
        xs[0], valid[0] = x, alive
        for k in range(N):
            t = k * dt
            if not alive:  # frozen, as simulate does
                xs[k + 1] = x
                continue
            preview = self.reference((k + self.preview_offsets) * dt)
            A, B, R = self._blend(x)
            K = self._gain(B)
            d_hat = K @ x - z if self.observer else np.zeros(3)
            new_horizon = horizon
            if self.adaptive:
                error = np.linalg.norm(x[OUT] - preview[0])
                if error > self.threshold:
                    new_horizon = max(horizon - self.alpha, self.np_min)
                else:
                    new_horizon = min(horizon + self.alpha, self.np_max)
            H, g = self._condense(A, B, R, x, preview[1:], new_horizon)
            u_d = -d_hat
            lower, upper = self._bounds(u_prev, u_d)
            sol, it = self._solve(H, g, lower, upper, first=k == 0)
            command = sol[:3] + u_d
            if not np.all(np.isfinite(command)):
                command = u_prev
            u = np.clip(
                command,
                np.maximum(-self.u_max, u_prev - self.du_max),
                np.minimum(self.u_max, u_prev + self.du_max),
            )
            x_next = self._plant_step(x, u, t)
            alive = not self._diverged(x_next, self.reference(t + dt))
            us[k], ucs[k], dhs[k], horizons[k], iters[k] = u, u - u_d, d_hat, new_horizon, it
            if alive:
                if self.observer:
                    z = z + K @ (A @ x - x + B @ u + R + B @ d_hat)
                u_prev, horizon, x = u, new_horizon, x_next
            xs[k + 1], valid[k + 1] = x, alive
        return BaselineTrajectory(
            x=xs, u=us, u_c=ucs, d_hat=dhs, horizon=horizons, qp_iterations=iters, valid=valid
        )


@contextlib.contextmanager
def quiet_stdout():
    """Silence C-level stdout: OSQP 1.1 prints "Polishing not needed" even with verbose=False."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def run_baseline(controller, scenario, plant, *, solver: str = "osqp", eps: float | None = None):
    """Set up and run one baseline closed loop; returns a :class:`BaselineTrajectory`."""
    with quiet_stdout():
        return BaselineLoop(controller, scenario, plant, solver=solver, eps=eps).run()
