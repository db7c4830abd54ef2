"""The sample design of a study: distributions over a unit-cube design.

The whole design is drawn up front, in float64 numpy, from the study's seed
(it is small: samples x parameters), so sample i's parameters never depend on
chunking, workers or the order chunks run in. Each random parameter takes one
column of a unit-cube design U (n, d) from the sampler:

- ``random``: ``numpy.random.default_rng(seed).random((n, d))``; the first n
  rows do not depend on the total count (a larger sweep extends a smaller one).
- ``sobol``: scrambled Sobol' points (``scipy.stats.qmc.Sobol``, seeded); also
  prefix-stable. Balance properties hold best for n a power of 2.
- ``lhs``: Latin hypercube (``scipy.stats.qmc.LatinHypercube``, seeded); the
  design depends on n.
- ``saltelli``: the design of Sobol' sensitivity indices (Saltelli et al.
  2010, Comput. Phys. Commun. 181:259). ``samples`` counts every closed loop
  and must be n = N (d + 2), N a power of 2 (:func:`jaxquad.study.spec.saltelli_base_points`).
  N scrambled Sobol' points in 2d dimensions (seeded) give A = U[:, :d] and
  B = U[:, d:]; the rows are the blocks, N rows each, in this order::

      A | B | AB_1 | ... | AB_d       AB_i = A with column i taken from B

  so sample ``k N + j`` is row j of block k, and the columns are the random
  parameters in the order of their names, as for every sampler. This is the
  layout of ``f_A``, ``f_B``, ``f_AB`` in ``scipy.stats.sobol_indices``;
  :func:`jaxquad.analysis.stats.sobol` reads the blocks back from the sample index.
  Not prefix-stable (the blocks move with N); grid parameters are refused.

and maps it through the inverse CDF of its distribution. ``grid`` parameters
take no column: all grid parameters together form a full factorial (in the
order of their names, the last varying fastest) and sample i takes cell
``i mod n_cells``, so with n a multiple of n_cells every cell gets the same
number of random draws of the other parameters.
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
from scipy import stats
from scipy.stats import qmc

from jaxquad.study.nominal import nominal_value
from jaxquad.study.spec import SAMPLERS, Distribution, Study, saltelli_base_points

#: The unit design is clipped to [EPS, 1 - EPS] before inverse CDFs.
EPS = 1e-12


def unit_design(method: str, n: int, d: int, seed: int, *, scramble: bool = True) -> np.ndarray:
    """(n, d) points in [0, 1)^d."""
    if d == 0:
        return np.zeros((n, 0))
    if method == "random":
        return np.random.default_rng(seed).random((n, d))
    if method == "sobol":
        with warnings.catch_warnings():  # "balance properties ... power of 2": documented above
            warnings.simplefilter("ignore", UserWarning)
            return qmc.Sobol(d, scramble=scramble, rng=seed).random(n)
    if method == "lhs":
        return qmc.LatinHypercube(d, rng=seed).random(n)
    if method == "saltelli":
        return saltelli_design(n, d, seed, scramble=scramble)
    raise ValueError(f"sampler.method must be one of {', '.join(SAMPLERS)}; got {method!r}")


def saltelli_design(n: int, d: int, seed: int, *, scramble: bool = True) -> np.ndarray:
    """(n, d) rows [A; B; AB_1; ...; AB_d], N = n / (d + 2) rows each (module docstring)."""
    base = saltelli_base_points(n, d)
    if base is None:
        raise ValueError(
            f"sampler.samples: a Saltelli design needs N * {d + 2} rows, N a power of 2; got {n}"
        )
    ab = qmc.Sobol(2 * d, scramble=scramble, rng=seed).random(base)
    a, b = ab[:, :d], ab[:, d:]
    blocks = [a, b]
    for i in range(d):
        a_b = a.copy()
        a_b[:, i] = b[:, i]
        blocks.append(a_b)
    return np.concatenate(blocks)


def inverse_cdf(dist: Distribution, u: np.ndarray) -> np.ndarray:
    """Map u in [0, 1) to the distribution's values (float64)."""
    u = np.clip(u, EPS, 1 - EPS)
    if dist.dist == "uniform":
        return dist.low + (dist.high - dist.low) * u
    if dist.dist == "loguniform":
        lo, hi = np.log(dist.low), np.log(dist.high)
        return np.exp(lo + (hi - lo) * u)
    if dist.dist == "normal":
        return dist.mean + dist.std * stats.norm.ppf(u)
    if dist.dist == "truncnormal":
        a, b = (dist.low - dist.mean) / dist.std, (dist.high - dist.mean) / dist.std
        return np.clip(stats.truncnorm.ppf(u, a, b, loc=dist.mean, scale=dist.std), dist.low, dist.high)
    if dist.dist == "choice":
        values = np.asarray(dist.values, float)
        return values[np.minimum((u * len(values)).astype(np.int64), len(values) - 1)]
    raise ValueError(f"no inverse CDF for dist {dist.dist!r}")


def draw_design(study: Study) -> dict[str, np.ndarray]:
    """Every uncertain parameter's value for samples 0..n-1, in absolute units.

    Returns:
        name -> (n,) float64; relative parameters already multiplied by their
        nominal value.
    """
    n = study.sampler.samples
    uncertain = study.uncertain_dict
    random_names = [k for k, d in uncertain.items() if d.dist != "grid"]
    grid_names = [k for k, d in uncertain.items() if d.dist == "grid"]
    u = unit_design(
        study.sampler.method, n, len(random_names), study.sampler.seed, scramble=study.sampler.scramble
    )
    out = {name: inverse_cdf(uncertain[name], u[:, j]) for j, name in enumerate(random_names)}
    if grid_names:
        cells = np.asarray(list(itertools.product(*(uncertain[g].values for g in grid_names))), float)
        rows = cells[np.arange(n) % len(cells)]
        for j, name in enumerate(grid_names):
            out[name] = rows[:, j].copy()
    controllers = {c.name: c for c in study.controllers}
    for name, dist in uncertain.items():
        if dist.relative:
            out[name] = out[name] * nominal_value(name, study.scenario, controllers)
    return {k: out[k] for k in sorted(out)}
