"""A study's uncertain parameters on the standard normal space, where the failure estimators work.

Notation: u in R^d, its components independent N(0, 1); Phi the standard normal CDF. Parameter j
of the d continuous ones (``uniform``, ``normal``, ``truncnormal``, ``loguniform``; the study's
sorted order, as ``study.uncertain``) is

    x_j = s_j F_j^{-1}(Phi(u_j))

with F_j^{-1} its distribution's inverse CDF (:func:`jaxquad.study.design.inverse_cdf`, which clips
Phi(u) to [EPS, 1 - EPS], so |u| beyond Phi^{-1}(1 - EPS) ~ 7.03 maps to the ends the design reaches)
and s_j the parameter's nominal value where it is ``relative``, else 1: a point u is the sample the
sweep would run for the unit-cube point Phi(u). Two versions: :meth:`StandardNormalMap.to_physical`,
numpy, exactly design.py's inverse CDF of Phi(u); :meth:`StandardNormalMap.to_physical_jax`, JAX,
differentiable in u, equal to it to float64 rounding (amplified by the inverse CDF's slope where
Phi(u) nears 0 or 1). :meth:`StandardNormalMap.to_standard` is the inverse, numpy.

``choice`` and ``grid`` parameters take no dimension: they are conditioned on. The study's
discrete parameters together form :attr:`StandardNormalMap.cells`, every combination of their values
(a full factorial, in name order, the last varying fastest, values equal after ``relative`` merged),
each with its ``weight``: its probability for ``choice`` parameters (values equally likely, as the
design draws them), the share of the sweep's samples for ``grid`` ones (the design's cells are equal).
A failure estimate is run once per cell, on the d continuous parameters with the cell's values
fixed; P(F) = sum over cells of weight P(F | cell) where the mixture means something (choice), the
P(F | cell) themselves where it does not (a grid is a factorial study, not a distribution). A caller
that cannot condition refuses such studies with :func:`check_continuous`.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping

import jax.numpy as jnp
import jax.scipy.special as jsp
import numpy as np
from jax import Array
from scipy import special, stats

from jaxquad.study.design import EPS, inverse_cdf
from jaxquad.study.errors import StudyError
from jaxquad.study.nominal import nominal_value
from jaxquad.study.spec import Distribution, Study

#: Distributions with a dimension on the standard normal space; the others are conditioned on.
CONTINUOUS = ("uniform", "normal", "truncnormal", "loguniform")
DISCRETE = ("choice", "grid")


@dataclasses.dataclass(frozen=True)
class Cell:
    """One combination of the study's discrete parameters: ``values`` (name, physical value), in name
    order, and its ``weight`` (module docstring); the weights of a study's cells sum to 1."""

    values: tuple[tuple[str, float], ...]
    weight: float

    @property
    def value_dict(self) -> dict[str, float]:
        return dict(self.values)


@dataclasses.dataclass(frozen=True)
class StandardNormalMap:
    """The map of one study (module docstring): ``names``, the continuous parameters, are the columns
    of u, with their ``distributions`` and ``scales`` (nominal value where relative, else 1);
    ``cells``, the discrete parameters' combinations (one empty cell of weight 1 when there are none)."""

    names: tuple[str, ...]
    distributions: tuple[Distribution, ...]
    scales: tuple[float, ...]
    cells: tuple[Cell, ...]

    @property
    def d(self) -> int:
        """The dimension of the standard normal space."""
        return len(self.names)

    @property
    def discrete(self) -> bool:
        """The study has choice or grid parameters (a cell must be given)."""
        return bool(self.cells[0].values)

    def to_physical(self, u, *, cell: Cell | None = None) -> dict[str, np.ndarray]:
        """Every uncertain parameter's values at the points u, numpy.

        Args:
            u: (n, d) points of the standard normal space.
            cell: the discrete parameters' values (one of :attr:`cells`); needed where there are any.

        Returns:
            name -> (n,) float64 in absolute units (relative parameters multiplied by their nominal
            value), every uncertain parameter of the study in name order, as
            :func:`jaxquad.study.design.draw_design` returns them.
        """
        u = self._points(np.asarray(u, np.float64))
        p = special.ndtr(u)
        out = {
            name: inverse_cdf(dist, p[:, j]) * scale
            for j, (name, dist, scale) in enumerate(
                zip(self.names, self.distributions, self.scales, strict=True)
            )
        }
        return self._with_cell(out, u.shape[0], cell, lambda v, n: np.full(n, v))

    def to_physical_jax(self, u: Array, *, cell: Cell | None = None) -> dict[str, Array]:
        """:meth:`to_physical` in JAX, differentiable in u (jit- and vmap-able; u's dtype, float64 for
        the tails: in float32 Phi(u) is 1 beyond u ~ 5.4 and the clip is float32's ``epsneg``)."""
        u = self._points(u)
        p = jsp.ndtr(u)
        eps = max(EPS, float(jnp.finfo(p.dtype).epsneg))
        p = jnp.clip(p, eps, 1 - eps)
        out = {
            name: _inverse_cdf_jax(dist, p[:, j]) * scale
            for j, (name, dist, scale) in enumerate(
                zip(self.names, self.distributions, self.scales, strict=True)
            )
        }
        return self._with_cell(out, u.shape[0], cell, lambda v, n: jnp.full(n, v, p.dtype))

    def to_standard(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """The inverse of :meth:`to_physical`: the points u (n, d) of the continuous parameters'
        ``values`` (name -> (n,), absolute units; the discrete ones, if given, are not read). Values
        at or beyond a distribution's ends map to |u| ~ 7.03, as the design's clip; a parameter of
        zero width (uniform with low = high) to 0."""
        cols = [
            _to_standard(dist, np.asarray(values[name], np.float64) / scale)
            for name, dist, scale in zip(self.names, self.distributions, self.scales, strict=True)
        ]
        n = len(np.asarray(values[self.names[0]])) if self.names else 0
        return np.stack(cols, axis=-1) if cols else np.zeros((n, 0))

    def _points(self, u):
        if u.ndim != 2 or u.shape[1] != self.d:
            raise ValueError(f"u must be (n, {self.d}) (the study's continuous parameters), got {u.shape}")
        return u

    def _with_cell(self, out: dict, n: int, cell: Cell | None, full) -> dict:
        if self.discrete and cell is None:
            names = ", ".join(k for k, _ in self.cells[0].values)
            raise ValueError(f"the study's choice or grid parameters ({names}) need a cell: one of .cells")
        if cell is not None:
            if cell not in self.cells:
                raise ValueError(f"{cell} is not one of the study's cells")
            out.update({k: full(v, n) for k, v in cell.values})
        return {k: out[k] for k in sorted(out)}


def standard_normal_map(study: Study) -> StandardNormalMap:
    """The study's map (module docstring); nominal values of relative parameters resolved once."""
    controllers = {c.name: c for c in study.controllers}

    def scale(name: str, dist: Distribution) -> float:
        return float(nominal_value(name, study.scenario, controllers)) if dist.relative else 1.0

    continuous = [(k, d) for k, d in study.uncertain if d.dist in CONTINUOUS]
    discrete = [(k, d) for k, d in study.uncertain if d.dist in DISCRETE]
    weights: dict[tuple[float, ...], float] = {}
    levels = []
    for k, d in discrete:
        s = scale(k, d)  # once per parameter: a controller option's nominal builds the controller
        levels.append([v * s for v in d.values])
    for combo in itertools.product(*levels):
        weights[combo] = weights.get(combo, 0.0) + float(np.prod([1 / len(lv) for lv in levels]))
    cells = tuple(
        Cell(values=tuple(zip((k for k, _ in discrete), combo, strict=True)), weight=w)
        for combo, w in weights.items()
    )
    return StandardNormalMap(
        names=tuple(k for k, _ in continuous),
        distributions=tuple(d for _, d in continuous),
        scales=tuple(scale(k, d) for k, d in continuous),
        cells=cells,
    )


def dimension(study: Study) -> int:
    """d, the number of the study's continuous uncertain parameters."""
    return sum(d.dist in CONTINUOUS for _, d in study.uncertain)


def to_physical(study: Study, u, *, cell: Cell | None = None) -> dict[str, np.ndarray]:
    """:meth:`StandardNormalMap.to_physical` of the study's map."""
    return standard_normal_map(study).to_physical(u, cell=cell)


def to_physical_jax(study: Study, u: Array, *, cell: Cell | None = None) -> dict[str, Array]:
    """:meth:`StandardNormalMap.to_physical_jax` of the study's map (build the map once with
    :func:`standard_normal_map` where it is called often: it resolves nominal values)."""
    return standard_normal_map(study).to_physical_jax(u, cell=cell)


def to_standard(study: Study, values: Mapping[str, np.ndarray]) -> np.ndarray:
    """:meth:`StandardNormalMap.to_standard` of the study's map."""
    return standard_normal_map(study).to_standard(values)


def check_continuous(study: Study) -> None:
    """For callers that do not condition on discrete parameters: a StudyError naming the first
    ``choice`` or ``grid`` parameter's ``dist``."""
    for k, d in study.uncertain:
        if d.dist in DISCRETE:
            raise StudyError(
                f"uncertain.{k}.dist",
                f"{d.dist!r} has no place on the standard normal space: fix the parameter's value in the "
                "study (leave it out of [uncertain]) or give it a continuous distribution (uniform, "
                "normal, truncnormal, loguniform)",
            )


def _inverse_cdf_jax(dist: Distribution, p: Array) -> Array:
    """design.inverse_cdf of the continuous distributions, in JAX, p already clipped."""
    if dist.dist == "uniform":
        return dist.low + (dist.high - dist.low) * p
    if dist.dist == "loguniform":
        lo, hi = float(np.log(dist.low)), float(np.log(dist.high))
        return jnp.exp(lo + (hi - lo) * p)
    if dist.dist == "normal":
        return dist.mean + dist.std * jsp.ndtri(p)
    if dist.dist == "truncnormal":
        a, b = (dist.low - dist.mean) / dist.std, (dist.high - dist.mean) / dist.std
        # scipy's truncnorm.ppf: from the lower tail where a < 0, else from the upper one (its
        # survival function), so that an interval far in the upper tail keeps its digits.
        if a < 0:
            lo, mass = float(special.ndtr(a)), float(special.ndtr(b) - special.ndtr(a))
            z = jsp.ndtri(lo + p * mass)
        else:
            lo, mass = float(special.ndtr(-b)), float(special.ndtr(-a) - special.ndtr(-b))
            z = -jsp.ndtri(lo + (1 - p) * mass)
        return jnp.clip(dist.mean + dist.std * z, dist.low, dist.high)
    raise ValueError(f"no standard normal map for dist {dist.dist!r}")


def _to_standard(dist: Distribution, x: np.ndarray) -> np.ndarray:
    """u of values x (relative ones already divided by the nominal) of one continuous parameter."""
    if dist.dist == "normal":
        return (x - dist.mean) / dist.std
    if dist.dist in ("uniform", "loguniform"):
        lo, hi = (dist.low, dist.high) if dist.dist == "uniform" else (np.log(dist.low), np.log(dist.high))
        if hi == lo:
            return np.zeros_like(x)
        t = x if dist.dist == "uniform" else np.log(x)
        p, q = (t - lo) / (hi - lo), (hi - t) / (hi - lo)
    else:
        a, b = (dist.low - dist.mean) / dist.std, (dist.high - dist.mean) / dist.std
        p = stats.truncnorm.cdf(x, a, b, loc=dist.mean, scale=dist.std)
        q = stats.truncnorm.sf(x, a, b, loc=dist.mean, scale=dist.std)
    # Phi^{-1} from the nearer tail: 1 - p loses the digits of a p near 1.
    p, q = np.clip(p, EPS, 1 - EPS), np.clip(q, EPS, 1 - EPS)
    return np.where(p < 0.5, special.ndtri(p), -special.ndtri(q))
