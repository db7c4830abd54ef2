"""The independent QP reference for the tests: DAQP (a dual active-set solver in C)."""

from __future__ import annotations

import daqp
import numpy as np

#: DAQP's own feasibility tolerance is 1e-6 by default; ask for more so the
#: reference is an order of magnitude tighter than what we assert.
DAQP_SETTINGS = {"primal_tol": 1e-10, "dual_tol": 1e-10}
BIG = 1e30  # DAQP's stand-in for an infinite bound


def daqp_solve(H, g, C, lower, upper):
    """(x, multipliers) from DAQP; multipliers y_i > 0 at the upper bound, as jaxquad's."""
    H, g, C = (np.array(a, dtype=np.float64, order="C") for a in (H, g, C))
    lo = np.where(np.isfinite(lower), lower, -BIG).astype(np.float64)
    up = np.where(np.isfinite(upper), upper, BIG).astype(np.float64)
    x, _, flag, info = daqp.solve(H, g, C, up, lo, np.zeros(len(up), np.int32), **DAQP_SETTINGS)
    assert flag >= 1, f"DAQP failed with exit flag {flag}"
    return np.asarray(x), np.asarray(info["lam"])
