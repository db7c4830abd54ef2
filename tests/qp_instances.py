"""MPC-shaped QP instances for the QP's tests and benchmarks (numpy only: no pytest, no DAQP)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxquad.qp import box_and_rate_constraints

# The MPC's QP: 3 inputs x 3 moves, amplitude and rate rows.
N_IN, N_MV = 3, 3
N, M = N_IN * N_MV, 2 * N_IN * N_MV
AMP = np.array([1.182, 1.182, 0.131])  # N m
RATE = 0.709  # N m per sample
W_DIAG = np.tile([0.075, 0.075, 0.045], N_MV)
C_NP = np.asarray(box_and_rate_constraints(N_IN, N_MV, dtype=jnp.float64))
BATCH = 2000


def mpc_bounds(rng, count):
    """Amplitude bounds +-AMP shifted by a small offset; rate rows around a
    previous input inside the amplitude box, so u = u_prev is always feasible."""
    off = rng.uniform(-0.1, 0.1, size=(count, N_IN)) * AMP
    amp_lo, amp_hi = -AMP + off, AMP + off
    u_prev = rng.uniform(amp_lo, amp_hi)
    rest = np.full((count, N_IN * (N_MV - 1)), RATE)
    lower = np.concatenate([np.tile(amp_lo, N_MV), u_prev - RATE, -rest], axis=1)
    upper = np.concatenate([np.tile(amp_hi, N_MV), u_prev + RATE, rest], axis=1)
    return lower, upper


def dynamic_matrix(rng, count, horizon=20):
    """G of a step-response (dynamic-matrix) MPC: 3x3 first-order-plus-delay
    plants, 20 outputs steps x 3 moves. Its columns are strongly correlated,
    so H is ill-conditioned (cond ~1e3 - 2e4), unlike a random G."""
    gain = rng.normal(size=(count, 3, 3))
    tau = rng.uniform(1.0, 10.0, size=(count, 3, 3))
    delay = rng.integers(0, 3, size=(count, 3, 3))
    k = np.arange(horizon + 1)[None, :, None, None]
    step = gain[:, None] * np.where(k > delay[:, None], 1 - np.exp(-(k - delay[:, None]) / tau[:, None]), 0.0)
    G = np.zeros((count, 3 * horizon, N))
    for p in range(1, horizon + 1):
        for j in range(min(p, N_MV)):
            G[:, 3 * (p - 1) : 3 * p, 3 * j : 3 * j + 3] = step[:, p - j]
    return G


def conditioned_instances(seed, count, cond_range=(30.0, 500.0)):
    """Feasible MPC-shaped QPs, H = 2 (G'G + W) and g = -2 G'e as in :func:`mpc_instances`, with
    cond(H) spread over ``cond_range``: G = U diag(s) V' (60 x 9, U and V random orthonormal) with
    log-spaced singular values, drawn from a wider range and kept where cond(H) falls inside."""
    rng = np.random.default_rng(seed)
    out = []
    while sum(len(h) for h, *_ in out) < count:
        pool = 2 * count
        kappa = np.exp(rng.uniform(np.log(cond_range[0]), np.log(3 * cond_range[1]), size=pool))
        U = np.linalg.qr(rng.normal(size=(pool, 60, N)))[0]
        V = np.linalg.qr(rng.normal(size=(pool, N, N)))[0]
        s = 0.3 * np.sqrt(kappa[:, None] ** np.linspace(0, 1, N)[None, :])
        G = np.einsum("bij,bj,bkj->bik", U, s, V)
        H = 2 * (np.einsum("bki,bkj->bij", G, G) + np.diag(W_DIAG))
        scale = np.exp(rng.uniform(np.log(0.1), np.log(3.0), size=(pool, 1)))
        g = -2 * np.einsum("bki,bk->bi", G, rng.normal(size=(pool, 60)) * scale)
        lower, upper = mpc_bounds(rng, pool)
        cond = np.linalg.cond(H)
        keep = (cond >= cond_range[0]) & (cond <= cond_range[1])
        out.append((H[keep], g[keep], lower[keep], upper[keep]))
    H, g, lower, upper = (np.concatenate(a)[:count] for a in zip(*out, strict=True))
    C = np.broadcast_to(C_NP, (count, M, N)).copy()
    return H, g, C, lower, upper


def saturated_instances(seed, count):
    """:func:`conditioned_instances` with cond(H) 300-3000 and a linear term ten times larger, so
    the unconstrained minimiser lies far outside the bounds (``|H^-1 g|`` about 8 against
    amplitude bounds of about 1): the saturated steps of a disturbance-rejection loop, with large
    multipliers on the active rows."""
    H, g, C, lower, upper = conditioned_instances(seed, count, cond_range=(300.0, 3000.0))
    return H, 10 * g, C, lower, upper


def mpc_instances(seed, count=BATCH, family="random"):
    """Feasible QPs of the MPC's shape: H = 2 (G'G + W), g = -2 G'e.

    ``family="random"``: G ~ N(0, 0.5^2), 60 x 9 (cond(H) ~ 2 - 8).
    ``family="dynamic"``: the ill-conditioned step-response G above.
    The tracking error e has a log-uniform scale in [0.1, 3], so that some
    instances are unconstrained and most saturate something.
    """
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(count, 60, N)) * 0.5 if family == "random" else dynamic_matrix(rng, count)
    H = 2 * (np.einsum("bki,bkj->bij", G, G) + np.diag(W_DIAG))
    scale = np.exp(rng.uniform(np.log(0.1), np.log(3.0), size=(count, 1)))
    g = -2 * np.einsum("bki,bk->bi", G, rng.normal(size=(count, G.shape[1])) * scale)
    lower, upper = mpc_bounds(rng, count)
    C = np.broadcast_to(C_NP, (count, M, N)).copy()
    return H, g, C, lower, upper
