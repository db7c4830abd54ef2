r"""Failure probabilities of a limit state on the standard normal space: plain Monte Carlo, subset
simulation, and importance sampling around design points.

Notation
--------
``u`` (d,) is a point of the standard normal space (independent N(0, 1) components), ``g(u)`` the
limit state, failure ``F = {g(u) <= 0}`` and ``p = P(F)``. ``Phi`` and ``phi`` are the standard
normal CDF and density; ``z = Phi^{-1}(0.975)``. Every interval is a two-sided 95% interval.

A limit state is a vectorised callable ``g(u) -> (n,)`` over ``u`` of shape (n, d) (numpy or JAX
arrays; results are read with ``np.asarray``). Each estimator calls it on whole batches (one Monte
Carlo batch, all chains' proposals of one step, all design-point searches' trial points), never one
sample at a time, and counts the rows it evaluated. A NaN value is a numerical failure of what
``g`` evaluates (a closed loop that broke down) and is counted as a failure, ``g = -inf``; the
result says how many there were. A gradient is a callable ``gradient(u) -> (g (n,), dg/du (n, d))``
(``jax.vmap(jax.value_and_grad(g1))`` of a one-sample ``g1``, for one).

Estimators (docs/failure.md gives the formulas and the reasons behind each choice):

- :func:`mc`: plain Monte Carlo, ``k`` failures of ``n``; the exact Clopper-Pearson interval
  (Clopper & Pearson, Biometrika 26, 1934), scipy's ``binomtest(k, n).proportion_ci("exact")``.
- :func:`subset`: subset simulation (Au & Beck, "Estimation of small failure probabilities in high
  dimensions by subset simulation", Prob. Eng. Mech. 16(4), 2001), intermediate thresholds at the
  ``p0`` quantile, conditional samples by adaptive conditional sampling (aCS: Papaioannou, Betz,
  Zwirglmaier & Straub, "MCMC algorithms for subset simulation", Prob. Eng. Mech. 41, 2015,
  Algorithm 5), all chains of a level stepped together. Its coefficient of variation sums the
  linearised error over the samples' lineages: Au & Beck's (eq. 27-29, each level's chain
  correlation ``gamma_i``, levels taken as independent) extended to the correlation between levels
  and between chains that descend from one sample.
- :func:`importance`: design points by the improved HL-RF iteration (Hasofer & Lind 1974, Rackwitz
  & Fiessler 1978; step control by the merit function of Zhang & Der Kiureghian, "Finite element
  reliability methods for inelastic structures", UCB/SEMM-97/05, 1997), FORM's ``Phi(-beta)``, then
  importance sampling from an equal-weight mixture of unit normals centred on the design points.

Host side: numpy and scipy; what runs on an accelerator is ``g`` itself.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from scipy import special
from scipy import stats as sps

from jaxquad.errors import OptionError, StudyWarning

#: ``Phi^{-1}(0.975)``: every interval is a 95% one.
Z95 = float(sps.norm.ppf(0.975))
#: aCS's target acceptance rate and first proposal scale (Papaioannou et al. 2015, Sec. 4.3).
_ACS_ACCEPTANCE = 0.44
_ACS_LAMBDA = 0.6
#: Step sizes the HL-RF line search tries, 1, 1/2, ... (the first one alone, then the rest in one batch).
_LINE_STEPS = 0.5 ** np.arange(10)
#: Armijo's sufficient decrease of the merit function (a fraction of the directional derivative).
_ARMIJO = 1e-4
#: Two converged searches found the same design point when they are closer than this, relative to
#: max(1, |u|); well above the search's tolerance, well below the spacing of distinct design points.
_DISTINCT = 1e-2
#: Design points with beta above the best one's by more than this are left out of the mixture: their
#: first-order share of p is below Phi(-(beta + 3)) / Phi(-beta), a millionth at beta = 3.
_BETA_MARGIN = 3.0

#: The standard normal's quartiles: a parameter's prior quartiles on the standard normal space, since
#: every map to physical units is increasing.
QUARTILES = sps.norm.ppf([0.25, 0.5, 0.75])

LimitState = Callable[[np.ndarray], Any]
Gradient = Callable[[np.ndarray], tuple[Any, Any]]


# ---------------------------------------------------------------------------
# Results.


@dataclasses.dataclass(frozen=True)
class SubsetLevel:
    """One level of a subset simulation: ``F_i = {g <= threshold}`` and ``P(F_i | F_{i-1})``.

    Attributes:
        run: which independent run of :func:`subset` (0, 1, ...) the level belongs to.
        threshold: the level's threshold ``b_i`` (0 at the final level).
        conditional_probability: ``p_i``, the fraction of the level's samples with ``g <= b_i``.
        evaluations: limit-state rows evaluated to draw the level's samples (``N`` at the first level,
            ``N (1 - p0)`` after: the seeds are already evaluated).
        cov: ``delta_i``, the coefficient of variation of ``p_i``.
        gamma: Au & Beck's ``gamma_i``, the chains' correlation factor (0 at the first level).
        acceptance: the aCS acceptance rate of the chains that drew the level (NaN at the first level).
    """

    run: int
    threshold: float
    conditional_probability: float
    evaluations: int
    cov: float
    gamma: float
    acceptance: float


@dataclasses.dataclass(frozen=True, eq=False)
class DesignPoints:
    """Distinct design points (the most likely failure points, ``g = 0`` nearest the origin), best first.

    Attributes:
        u: (k, d) the points.
        g: (k,) the limit state there (within the search's tolerance of 0).
        beta: (k,) reliability indices ``alpha . u`` with ``alpha = -grad g / |grad g|`` (negative where
            the origin fails).
        start: (k,) the start each was found from (the first start is the origin).
        iterations: (k,) the HL-RF iterations it took.
    """

    u: np.ndarray
    g: np.ndarray
    beta: np.ndarray
    start: np.ndarray
    iterations: np.ndarray

    @property
    def form_probabilities(self) -> np.ndarray:
        """(k,) FORM's ``Phi(-beta)`` of each point."""
        return sps.norm.cdf(-self.beta)


@dataclasses.dataclass(frozen=True, eq=False)
class FailureEstimate:
    """A failure probability ``P(g <= 0)`` with its 95% interval, what it cost, and what went wrong.

    Attributes:
        method: ``"mc"``, ``"subset"`` or ``"importance"``: the estimator that made ``probability``
            (``"subset"`` or ``"mc"`` where :func:`importance` fell back; ``notes`` says why).
        probability: the estimate of ``p``.
        cov: its coefficient of variation (standard deviation / mean; inf with no failure seen).
        ci_low, ci_high: the 95% interval: exact Clopper-Pearson for ``mc``, lognormal from
            ``probability`` and ``cov`` for ``subset`` and ``importance`` (docs/failure.md).
        evaluations: limit-state rows evaluated (every batch's rows, the design-point line search's included).
        gradient_evaluations: gradient rows evaluated (design-point search), 0 for ``mc`` and ``subset``.
        nan_evaluations: limit-state rows that were NaN, counted as failures.
        complete: False where a subset simulation stopped before its threshold reached 0 (budget spent,
            thresholds no longer decreasing, ``max_levels``): then ``probability`` estimates
            ``P(g <= levels[-1].threshold)``, an upper bound of ``p``, and ``ci_low`` is 0.
        runs: independent subset simulations averaged (``subset``'s ``target_cov``), else 1.
        levels: each run's subset levels in order (``subset``), else ().
        design_points: the design points of ``importance``, else None.
        form_probability: FORM's ``Phi(-beta)`` of the best design point, else NaN.
        form_series_probability: ``sum_j Phi(-beta_j)`` over ``design_points``: FORM of the series system
            of their tangent half-spaces to first order (Boole's upper bound of their union), else NaN.
        effective_sample_size: Kish's ``(sum I w)^2 / sum (I w)^2`` of the importance weights ``w`` of the
            failed samples (``I`` the failure indicator), else NaN.
        quartile_probabilities: (d, 4) the estimator's estimates of ``P(F and u_j in quartile q)`` (the
            quartiles of u_j's prior, :data:`QUARTILES`) from the samples it drew the estimate from:
            each row sums to ``probability``, and ``4 x`` an entry is ``P(F | u_j in quartile q)``.
            Monte Carlo's samples; importance sampling's, weighted; subset simulation's last level
            (samples of the previous level's event), times the product of the levels before it.
        notes: messages a reader must see: fallbacks, failed design-point searches, a spent budget,
            NaN evaluations.
    """

    method: str
    probability: float
    cov: float
    ci_low: float
    ci_high: float
    evaluations: int
    gradient_evaluations: int = 0
    nan_evaluations: int = 0
    complete: bool = True
    runs: int = 1
    levels: tuple[SubsetLevel, ...] = ()
    design_points: DesignPoints | None = None
    form_probability: float = math.nan
    form_series_probability: float = math.nan
    effective_sample_size: float = math.nan
    quartile_probabilities: np.ndarray | None = None
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict:
        """The estimate as plain JSON values: arrays as lists, non-finite numbers as None (JSON has no
        NaN or inf; an inf ``cov`` means no failure was seen)."""
        out = {}
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "levels":
                value = [{k: _json_number(v) for k, v in dataclasses.asdict(lv).items()} for lv in value]
            elif field.name == "design_points" and value is not None:
                value = {f.name: _json_number(getattr(value, f.name)) for f in dataclasses.fields(value)}
            elif field.name == "notes":
                value = list(value)
            else:
                value = _json_number(value)
            out[field.name] = value
        return out


def _json_number(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return [_json_number(v) for v in value.tolist()]
    if isinstance(value, list):
        return [_json_number(v) for v in value]
    if isinstance(value, bool | str) or value is None:
        return value
    if isinstance(value, int | np.integer):
        return int(value)
    value = float(value)
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------------------
# Shared helpers.


class _Counted:
    """A limit state that checks and counts what it returns: rows evaluated, NaN rows (read as -inf)."""

    def __init__(self, g: LimitState, dimension: int, key: str = "g"):
        self.g, self.dimension, self.key = g, dimension, key
        self.rows = 0
        self.nans = 0

    def __call__(self, u: np.ndarray) -> np.ndarray:
        y = np.asarray(self.g(u), dtype=np.float64)
        if y.shape != (len(u),):
            raise OptionError(
                self.key, f"must return shape ({len(u)},) for a batch of shape {u.shape}, got {y.shape}"
            )
        self.rows += len(u)
        nan = np.isnan(y)
        self.nans += int(nan.sum())
        return np.where(nan, -np.inf, y)


def _nan_note(g: _Counted) -> tuple[str, ...]:
    if not g.nans:
        return ()
    return (f"{g.nans} of {g.rows} limit-state evaluations were NaN and are counted as failures (g = -inf)",)


def _quartile_sums(u: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(d, 4): the sums of ``weight`` over the rows of ``u`` in each quartile of each coordinate."""
    q = np.searchsorted(QUARTILES, u, side="right")  # 0..3
    return np.stack([np.bincount(q[:, j], weights=weight, minlength=4) for j in range(u.shape[1])])


def lognormal_interval(probability: float, cov: float) -> tuple[float, float]:
    """The 95% interval of ``p`` from an estimate ``p_hat`` (unbiased) and its CoV ``delta``, taking
    ``p_hat`` lognormal: ``ln p_hat ~ N(ln p - s^2/2, s^2)``, ``s^2 = ln(1 + delta^2)``, so
    ``p in p_hat exp(s^2/2 -+ z s)``. Positive, and skewed to the right as small-sample estimates of
    small probabilities are; the normal interval ``p_hat (1 -+ z delta)`` where ``delta`` is small.

    Returns:
        (low, high); (0, inf) where ``p_hat`` is 0 or ``delta`` is not finite.
    """
    if not probability > 0 or not math.isfinite(cov):
        return 0.0, math.inf
    s = math.sqrt(math.log1p(cov**2))
    centre = math.log(probability) + s**2 / 2
    return math.exp(centre - Z95 * s), math.exp(centre + Z95 * s)


def _check_dimension(dimension: Any) -> int:
    if isinstance(dimension, bool) or not isinstance(dimension, int | np.integer) or dimension < 1:
        raise OptionError("dimension", f"must be an integer >= 1, got {dimension!r}")
    return int(dimension)


def _check_count(key: str, value: Any, minimum: int = 1, allow_none: bool = False) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise OptionError(key, f"must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_cov(target_cov: Any) -> float | None:
    if target_cov is None:
        return None
    if isinstance(target_cov, bool) or not isinstance(target_cov, int | float) or not target_cov > 0:
        raise OptionError("target_cov", f"must be a number > 0 or None, got {target_cov!r}")
    return float(target_cov)


def _warn(notes: tuple[str, ...]) -> None:
    # stacklevel 3: the caller of the public estimator.
    warnings.warn(StudyWarning("; ".join(notes)), stacklevel=3)


# ---------------------------------------------------------------------------
# Plain Monte Carlo.


def mc(
    g: LimitState,
    dimension: int,
    *,
    max_evaluations: int = 100_000,
    batch: int = 10_000,
    target_cov: float | None = None,
    seed: int = 0,
) -> FailureEstimate:
    """Plain Monte Carlo: batches of standard normal samples until the CoV reaches ``target_cov`` (checked
    after each batch) or ``max_evaluations`` are spent.

    Args:
        g: the limit state, ``g(u (n, d)) -> (n,)``; failure is ``g <= 0``.
        dimension: ``d``.
        max_evaluations: the most samples (the last batch is cut to fit).
        batch: samples per call of ``g``.
        target_cov: stop once ``sqrt((1 - p) / (n p)) <= target_cov`` (and a failure was seen); None:
            spend ``max_evaluations``.
        seed: of ``numpy.random.default_rng``.

    Returns:
        A :class:`FailureEstimate` with ``probability = k / n``, ``cov = sqrt((1 - p) / (n p))`` (inf for
        ``k = 0``), the exact Clopper-Pearson interval (for ``k = 0``: ``[0, 1 - 0.025^(1/n)]``, about
        ``3.7 / n``).
    """
    d = _check_dimension(dimension)
    n_max = _check_count("max_evaluations", max_evaluations)
    batch = _check_count("batch", batch)
    target = _check_cov(target_cov)
    rng = np.random.default_rng(seed)
    counted = _Counted(g, d)
    n = k = 0
    quartiles = np.zeros((d, 4))
    while n < n_max:
        m = min(batch, n_max - n)
        u = rng.standard_normal((m, d))
        failed = counted(u) <= 0
        k += int(np.sum(failed))
        quartiles += _quartile_sums(u, failed.astype(np.float64))
        n += m
        if target is not None and k > 0 and _binomial_cov(k, n) <= target:
            break
    ci = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    return FailureEstimate(
        method="mc",
        probability=k / n,
        cov=_binomial_cov(k, n),
        ci_low=float(ci.low),
        ci_high=float(ci.high),
        evaluations=counted.rows,
        nan_evaluations=counted.nans,
        quartile_probabilities=quartiles / n,
        notes=_nan_note(counted),
    )


def _binomial_cov(k: int, n: int) -> float:
    return math.inf if k == 0 else math.sqrt((1 - k / n) / k)


# ---------------------------------------------------------------------------
# Subset simulation.


@dataclasses.dataclass(frozen=True)
class _SubsetRun:
    """One run's estimate; ``stopped`` says why it ended before g = 0 ("" where it reached it), and
    ``budget`` whether that was the evaluation budget."""

    probability: float
    cov: float
    levels: tuple[SubsetLevel, ...]
    evaluations: int
    quartiles: np.ndarray
    stopped: str = ""
    budget: bool = False

    @property
    def complete(self) -> bool:
        return not self.stopped


def subset(
    g: LimitState,
    dimension: int,
    *,
    samples: int = 1000,
    p0: float = 0.1,
    target_cov: float | None = None,
    max_evaluations: int | None = None,
    max_levels: int = 30,
    seed: int = 0,
    progress: Callable[[SubsetLevel], None] | None = None,
) -> FailureEstimate:
    """Subset simulation with adaptive conditional sampling (module docstring; docs/failure.md).

    Each level holds ``N = samples`` samples; the next threshold is the ``p0`` quantile of their ``g``,
    and the ``N p0`` samples below it seed as many chains of ``1 / p0`` samples (seed included), all
    stepped together: one call of ``g`` per step on ``N p0`` proposals. The run ends at the level whose
    samples hold at least ``N p0`` failures: ``p = prod_i p_i``.

    Args:
        g: the limit state, ``g(u (n, d)) -> (n,)``; failure is ``g <= 0``.
        dimension: ``d``.
        samples: ``N``, samples per level; ``N p0`` and ``1 / p0`` must be integers.
        p0: the intermediate levels' conditional probability.
        target_cov: None: one run. Otherwise independent runs, averaged, until the CoV of their mean,
            ``sqrt(sum_r delta_r^2) / R``, is at most ``target_cov``, or the next run (costing what the last
            one did) would exceed ``max_evaluations``.
        max_evaluations: the evaluation budget (None: none but ``max_levels``). A run stops before a level
            it cannot pay for; if that leaves no complete run, the result is incomplete (an upper bound:
            :class:`FailureEstimate`'s ``complete``).
        max_levels: the most levels per run (``p >= p0^max_levels`` can be reached).
        seed: of ``numpy.random.default_rng``; runs follow one another on that one generator.
        progress: called with each level as it is done (``jaxquad failure`` prints it on stderr).

    Returns:
        A :class:`FailureEstimate`: ``cov`` over the samples' lineages (:func:`_subset_run`), the lognormal
        interval, ``levels`` of every run with each level's Au & Beck ``delta_i`` and ``gamma_i`` (their
        independent-levels total ``sqrt(sum_i delta_i^2)`` is smaller than ``cov``: docs/failure.md).
    """
    d = _check_dimension(dimension)
    n = _check_count("samples", samples, minimum=2)
    if isinstance(p0, bool) or not isinstance(p0, int | float) or not 0 < p0 <= 0.5:
        raise OptionError("p0", f"must be a number in (0, 0.5], got {p0!r}")
    nc = round(n * p0)
    if nc < 1 or not math.isclose(n * p0, nc) or n % nc:
        raise OptionError(
            "p0", f"samples * p0 and 1 / p0 must be integers (chains and their length), got {n} * {p0}"
        )
    target = _check_cov(target_cov)
    budget = _check_count("max_evaluations", max_evaluations, minimum=n, allow_none=True)
    max_levels = _check_count("max_levels", max_levels)
    rng = np.random.default_rng(seed)
    counted = _Counted(g, d)

    runs: list[_SubsetRun] = []
    while True:
        left = math.inf if budget is None else budget - counted.rows
        run = _subset_run(counted, d, n, nc, rng, left, max_levels, len(runs), progress)
        runs.append(run)
        if not run.complete or target is None or _mean_cov(runs) <= target:
            break
        if budget is not None and budget - counted.rows < run.evaluations:
            break  # another run, costing about what this one did, would not fit

    complete = [r for r in runs if r.complete]
    last = runs[-1]
    notes = []
    if not last.complete:
        r = len(runs) - 1
        if complete:
            notes.append(f"subset run {r} {last.stopped}, and is left out of the estimate")
        else:
            b = last.levels[-1].threshold
            notes.append(
                f"subset run {r} {last.stopped}: the estimate is of P(g <= {b:.6g}), an upper bound of p"
            )
    if complete and target is not None and _mean_cov(complete) > target:
        why = (
            f"the evaluation budget (max_evaluations = {budget}) is spent"
            if last.complete or last.budget
            else f"run {len(runs) - 1} {last.stopped}"
        )
        notes.append(
            f"target_cov {target:g} not reached: CoV {_mean_cov(complete):.3g} after {len(complete)} "
            f"complete runs, as {why}"
        )
    used = complete or runs[-1:]
    probability = float(np.mean([r.probability for r in used]))
    quartiles = np.mean([r.quartiles for r in used], axis=0)
    cov = _mean_cov(used)
    low, high = lognormal_interval(probability, cov)
    if not complete:
        low = 0.0
        _warn(tuple(notes))
    return FailureEstimate(
        method="subset",
        probability=probability,
        cov=cov,
        ci_low=low,
        ci_high=high,
        evaluations=counted.rows,
        nan_evaluations=counted.nans,
        complete=bool(complete),
        runs=len(used),
        levels=tuple(lv for r in runs for lv in r.levels),
        quartile_probabilities=quartiles,
        notes=(*notes, *_nan_note(counted)),
    )


def _mean_cov(runs: list[_SubsetRun]) -> float:
    """The CoV of the mean of independent runs' estimates: ``sqrt(sum_r delta_r^2) / R`` (each run's
    variance ``(delta_r p)^2`` about the common mean ``p``)."""
    return math.sqrt(sum(r.cov**2 for r in runs)) / len(runs)


def _subset_run(
    g: _Counted,
    d: int,
    n: int,
    nc: int,
    rng: np.random.Generator,
    budget: float,
    max_levels: int,
    run: int,
    progress: Callable[[SubsetLevel], None] | None = None,
) -> _SubsetRun:
    """One subset simulation of ``n`` samples per level and ``nc`` chains, within ``budget`` evaluations.

    Besides each level's Au & Beck ``delta_i``, it keeps every sample's lineage (the first-level sample
    its chain descends from) and adds each sample's term of the linearised relative error,
    ``(I - p_i) / (N p_i)``, to its lineage: the run's CoV is the root of the sum of the lineages'
    squared totals (:func:`_finish`)."""
    ns = n // nc
    start = g.rows
    u = rng.standard_normal((n, d))
    y = g(u)
    lineage = np.arange(n)
    error = np.zeros(n)
    chains = False  # level 0 is plain Monte Carlo: independent samples
    lam, acceptance, cost = _ACS_LAMBDA, math.nan, n
    levels: list[SubsetLevel] = []
    for i in range(max_levels):
        final = np.count_nonzero(y <= 0) >= nc
        if final:
            threshold = 0.0
        else:
            order = np.sort(y)
            threshold = 0.5 * (order[nc - 1] + order[nc])
            if not math.isfinite(threshold):
                threshold = float(order[nc - 1])
        below = y <= threshold
        p_i = float(below.mean())
        gamma = _chain_correlation(below.reshape(nc, ns)) if chains else 0.0
        cov_i = math.sqrt(max((1 - p_i) / (p_i * n) * (1 + gamma), 0.0))
        levels.append(SubsetLevel(run, float(threshold), p_i, cost, cov_i, gamma, acceptance))
        if progress is not None:
            progress(levels[-1])
        np.add.at(error, lineage, (below - p_i) / (n * p_i))
        # The level's samples in F_i, as a share of all: they estimate P(F_i and u in a quartile).
        quartiles = math.prod(lv.conditional_probability for lv in levels[:-1]) * _quartile_sums(u, below) / n
        if final:
            return _finish(levels, error, g.rows - start, quartiles)
        if i and threshold >= levels[-2].threshold:
            stopped = f"stopped at level {i}: its threshold {threshold:.6g} is no lower than the last"
            return _finish(levels, error, g.rows - start, quartiles, stopped)
        cost = nc * (ns - 1)
        if g.rows - start + cost > budget:
            stopped = f"stopped at level {i} (threshold {threshold:.6g} > 0): the evaluation budget ran out"
            return _finish(levels, error, g.rows - start, quartiles, stopped, budget=True)
        seeds = np.flatnonzero(below)
        if len(seeds) > nc:
            # Ties at the threshold (a chain that rejects repeats its sample): any nc of them are
            # samples of F_i alike.
            seeds = np.sort(rng.choice(seeds, nc, replace=False))
        lineage = np.repeat(lineage[seeds], ns)
        u, y, lam, acceptance = _acs_level(g, u[seeds], y[seeds], threshold, ns, lam, rng)
        chains = True
    stopped = f"stopped at max_levels = {max_levels} (threshold {levels[-1].threshold:.6g} > 0)"
    return _finish(levels, error, g.rows - start, quartiles, stopped)


def _finish(
    levels: list[SubsetLevel],
    error: np.ndarray,
    evaluations: int,
    quartiles: np.ndarray,
    stopped: str = "",
    budget: bool = False,
) -> _SubsetRun:
    # The lineages are independent given the thresholds (a chain depends on its seed alone), and the
    # product of the conditional probabilities does not depend on the thresholds to first order, so
    # the lineages' totals are independent terms of ln p_hat - ln p (docs/failure.md).
    probability = math.prod(lv.conditional_probability for lv in levels)
    cov = math.sqrt(np.sum(error**2))
    return _SubsetRun(probability, cov, tuple(levels), evaluations, quartiles, stopped, budget)


def _acs_level(
    g: _Counted,
    seeds: np.ndarray,
    seed_values: np.ndarray,
    threshold: float,
    ns: int,
    lam: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """The next level's samples: one aCS chain of ``ns`` samples from each seed (the seed first).

    Papaioannou et al. 2015, Algorithm 5, with every chain stepped at once: the proposal
    ``v ~ N(rho u, diag(s^2))``, ``s = min(lambda sigma_hat, 1)``, ``rho = sqrt(1 - s^2)`` leaves the
    standard normal invariant, so a proposal is accepted iff ``g(v) <= threshold``; ``sigma_hat`` is
    the seeds' standard deviation per component. ``lambda`` follows the acceptance rate of all chains
    after each step (their rule, with the step in place of their group of chains):
    ``ln lambda += (a_hat - 0.44) / sqrt(j)``, and carries over to the next level.

    Returns:
        (u (nc ns, d), g (nc ns,), lambda, acceptance rate), chain by chain: row ``c ns + j`` is step
        ``j`` of chain ``c``.
    """
    nc, d = seeds.shape
    spread = seeds.std(axis=0, ddof=1) if nc > 1 else np.ones(d)
    spread = np.where(spread > 0, spread, 1.0)
    u = np.empty((nc, ns, d))
    y = np.empty((nc, ns))
    u[:, 0], y[:, 0] = seeds, seed_values
    accepted = 0
    for j in range(1, ns):
        s = np.minimum(lam * spread, 1.0)
        v = np.sqrt(1 - s**2) * u[:, j - 1] + s * rng.standard_normal((nc, d))
        yv = g(v)
        ok = yv <= threshold
        u[:, j] = np.where(ok[:, None], v, u[:, j - 1])
        y[:, j] = np.where(ok, yv, y[:, j - 1])
        accepted += int(ok.sum())
        lam = math.exp(math.log(lam) + (ok.mean() - _ACS_ACCEPTANCE) / math.sqrt(j))
    return u.reshape(nc * ns, d), y.reshape(nc * ns), lam, accepted / (nc * (ns - 1))


def _chain_correlation(indicator: np.ndarray) -> float:
    """Au & Beck's ``gamma`` (2001, eq. 27-29) from the level's indicators, (chains, samples per chain):
    ``gamma = 2 sum_{k=1}^{ns-1} (1 - k / ns) rho(k)``, ``rho(k) = R(k) / R(0)``, ``R(k)`` the
    indicator's autocovariance at lag ``k`` averaged over the chains' ``nc (ns - k)`` pairs."""
    nc, ns = indicator.shape
    x = indicator.astype(np.float64)
    p = x.mean()
    r0 = p * (1 - p)
    if r0 == 0:
        return 0.0
    gamma = 0.0
    for k in range(1, ns):
        rk = np.sum(x[:, :-k] * x[:, k:]) / (nc * (ns - k)) - p**2
        gamma += 2 * (1 - k / ns) * rk / r0
    return float(gamma)


# ---------------------------------------------------------------------------
# Importance sampling around design points.


@dataclasses.dataclass(frozen=True, eq=False)
class _Search:
    """The design points, what to tell the reader, and whether any start's search failed."""

    points: DesignPoints
    notes: tuple[str, ...]
    failed: bool


def importance(
    g: LimitState,
    gradient: Gradient,
    dimension: int,
    *,
    samples: int = 10_000,
    batch: int = 10_000,
    target_cov: float | None = None,
    starts: int | np.ndarray = 16,
    max_iterations: int = 100,
    tolerance: float = 1e-4,
    fallback: str | None = "subset",
    fallback_options: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> FailureEstimate:
    """Design points by improved HL-RF from several starts, FORM, then importance sampling from an
    equal-weight mixture of unit normals centred on them.

    The searches run together: each iteration is one ``gradient`` call on the unfinished starts, one
    ``g`` call at their full HL-RF steps, and one more on the halved steps of those whose merit did not
    decrease enough. A start stops, with a note, at a non-finite value or gradient, a zero gradient, a
    line search that finds no lower merit, or ``max_iterations``. Where no start converges the
    estimate comes from ``fallback`` on the same ``g``, said in ``notes`` and in a warning.

    Args:
        g: the limit state, ``g(u (n, d)) -> (n,)``; failure is ``g <= 0``.
        gradient: ``gradient(u (n, d)) -> (g (n,), dg/du (n, d))`` of the same limit state.
        dimension: ``d``.
        samples: the most importance samples.
        batch: importance samples per call of ``g``.
        target_cov: stop sampling once the estimate's CoV is at most this (checked after each batch);
            None: draw ``samples``.
        starts: how many starts (the origin, then standard normal draws), or the starts themselves (k, d).
        max_iterations: HL-RF iterations per start.
        tolerance: a start has converged where ``|g| <= tolerance * g_scale`` (``g_scale`` the largest
            ``|g|`` at the starts) and ``|u - (alpha . u) alpha| <= tolerance * max(1, |u|)``.
        fallback: ``"subset"``, ``"mc"``, or None (then a NaN estimate) where no design point is found.
        fallback_options: keyword arguments of the fallback (its ``seed`` is this ``seed`` unless given).
        seed: of ``numpy.random.default_rng``: the starts, then the samples.

    Returns:
        A :class:`FailureEstimate`: ``probability = mean(I w)``, ``w = phi(u) / q(u)``, ``cov`` from the
        sample variance of ``I w``, the lognormal interval, ``design_points``, ``form_probability``,
        ``form_series_probability`` and ``effective_sample_size``.
    """
    d = _check_dimension(dimension)
    n_max = _check_count("samples", samples, minimum=2)
    batch = _check_count("batch", batch)
    target = _check_cov(target_cov)
    max_iterations = _check_count("max_iterations", max_iterations)
    if isinstance(tolerance, bool) or not isinstance(tolerance, int | float) or not tolerance > 0:
        raise OptionError("tolerance", f"must be a number > 0, got {tolerance!r}")
    if fallback not in ("subset", "mc", None):
        raise OptionError("fallback", f"must be 'subset', 'mc' or None, got {fallback!r}")
    rng = np.random.default_rng(seed)
    if isinstance(starts, np.ndarray | list | tuple):
        u0 = np.array(starts, dtype=np.float64)
        if u0.ndim != 2 or u0.shape[1] != d or not len(u0) or not np.isfinite(u0).all():
            raise OptionError("starts", f"must be a count or finite starts of shape (k, {d}), got {u0.shape}")
    else:
        k = _check_count("starts", starts)
        u0 = np.vstack([np.zeros((1, d)), rng.standard_normal((k - 1, d))])
    counted = _Counted(g, d)
    counted_gradient = _CountedGradient(gradient, d)
    search = _design_points(counted_gradient, counted, u0, max_iterations, float(tolerance))
    points, notes = search.points, list(search.notes)

    if not len(points.beta):
        notes.append(
            f"no design point found from {len(u0)} starts: "
            + (
                f"falling back to {_FALLBACK_NAMES[fallback]} on the same limit state"
                if fallback
                else "no fallback asked for (fallback=None): the estimate is NaN"
            )
        )
        _warn(tuple(notes))
        if fallback is None:
            return FailureEstimate(
                method="importance",
                probability=math.nan,
                cov=math.nan,
                ci_low=math.nan,
                ci_high=math.nan,
                evaluations=counted.rows,
                gradient_evaluations=counted_gradient.rows,
                nan_evaluations=counted.nans,
                notes=(*notes, *_nan_note(counted)),
            )
        options = {"seed": seed, **(fallback_options or {})}
        result = (subset if fallback == "subset" else mc)(g, d, **options)
        return dataclasses.replace(
            result,
            evaluations=counted.rows + result.evaluations,
            gradient_evaluations=counted_gradient.rows,
            nan_evaluations=counted.nans + result.nan_evaluations,
            notes=(*notes, *_nan_note(counted), *result.notes),
        )
    if search.failed:
        _warn(search.notes)

    centres = points.u
    s1 = s2 = 0.0
    n = 0
    quartiles = np.zeros((d, 4))
    while n < n_max:
        m = min(batch, n_max - n)
        u = centres[rng.integers(len(centres), size=m)] + rng.standard_normal((m, d))
        iw = np.where(counted(u) <= 0, np.exp(_log_weights(u, centres)), 0.0)
        s1, s2, n = s1 + iw.sum(), s2 + np.sum(iw**2), n + m
        quartiles += _quartile_sums(u, iw)
        if target is not None and s1 > 0 and _is_cov(s1, s2, n) <= target:
            break
    probability = s1 / n
    cov = _is_cov(s1, s2, n)
    low, high = lognormal_interval(probability, cov)
    if s1 == 0:
        notes.append(f"no importance sample of {n} failed: the estimate is 0 and its interval unknown")
        high = math.nan
    form = points.form_probabilities
    return FailureEstimate(
        method="importance",
        probability=float(probability),
        cov=cov,
        ci_low=low,
        ci_high=high,
        evaluations=counted.rows,
        gradient_evaluations=counted_gradient.rows,
        nan_evaluations=counted.nans,
        design_points=points,
        form_probability=float(form[0]),
        form_series_probability=float(form.sum()),
        effective_sample_size=float(s1**2 / s2) if s2 > 0 else 0.0,
        quartile_probabilities=quartiles / n,
        notes=(*notes, *_nan_note(counted)),
    )


_FALLBACK_NAMES = {"subset": "subset simulation (subset)", "mc": "plain Monte Carlo (mc)"}


def _log_weights(u: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``ln phi(u) - ln q(u)`` for ``q = (1/k) sum_j phi(u - c_j)``, from
    ``phi(u - c) / phi(u) = exp(u . c - |c|^2 / 2)``."""
    a = u @ centres.T - 0.5 * np.sum(centres**2, axis=1)
    return math.log(len(centres)) - special.logsumexp(a, axis=1)


def _is_cov(s1: float, s2: float, n: int) -> float:
    """The CoV of ``mean(I w)`` from the sums of ``I w`` and ``(I w)^2`` over ``n`` samples."""
    if s1 == 0:
        return math.inf
    mean = s1 / n
    variance = max(s2 - n * mean**2, 0.0) / (n - 1)
    return math.sqrt(variance / n) / mean


class _CountedGradient:
    """A gradient that checks its shapes and counts the rows it evaluated (a NaN stays a NaN: the search
    stops there)."""

    def __init__(self, gradient: Gradient, dimension: int):
        self.gradient, self.dimension = gradient, dimension
        self.rows = 0

    def __call__(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        value, grad = self.gradient(u)
        value, grad = np.asarray(value, dtype=np.float64), np.asarray(grad, dtype=np.float64)
        if value.shape != (len(u),) or grad.shape != u.shape:
            raise OptionError(
                "gradient",
                f"must return shapes ({len(u)},) and {u.shape} for a batch of shape {u.shape}, "
                f"got {value.shape} and {grad.shape}",
            )
        self.rows += len(u)
        return value, grad


def _design_points(
    gradient: _CountedGradient, g: _Counted, u0: np.ndarray, max_iterations: int, tolerance: float
) -> _Search:
    """Improved HL-RF from every start at once; the distinct converged points, best first.

    HL-RF's step from ``u`` is to ``u* = ((grad g . u - g) / |grad g|^2) grad g``, the design point of
    ``g``'s linearisation at ``u``. Along ``d = u* - u`` the step ``t`` (1, 1/2, ...) is the first
    with Armijo's decrease of the merit ``m(u) = |u|^2 / 2 + c |g(u)|``, ``c = 2 max(|u|, |u*|) / |grad g|``
    (``c > |u| / |grad g|`` makes ``d`` a descent direction of ``m``: Zhang & Der Kiureghian 1997).
    """
    k, d = u0.shape
    u = u0.copy()
    active = np.ones(k, bool)
    done = np.zeros(k, bool)
    found_g = np.full(k, np.nan)
    found_beta = np.full(k, np.nan)
    iterations = np.zeros(k, int)
    why: dict[int, str] = {}
    g_scale = None
    for it in range(1, max_iterations + 1):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        value, grad = gradient(u[idx])
        iterations[idx] = it
        norm = np.linalg.norm(grad, axis=1)
        bad_value = ~np.isfinite(value)
        bad_grad = ~bad_value & ~np.isfinite(grad).all(axis=1)
        zero = ~bad_value & ~bad_grad & (norm == 0)
        for mask, text in (
            (bad_value, "non-finite limit state"),
            (bad_grad, "non-finite gradient"),
            (zero, "zero gradient"),
        ):
            for i in idx[mask]:
                why[i] = f"{text} at iteration {it}"
        ok = ~(bad_value | bad_grad | zero)
        active[idx[~ok]] = False
        idx, value, grad, norm = idx[ok], value[ok], grad[ok], norm[ok]
        if g_scale is None:
            g_scale = float(np.max(np.abs(value), initial=0.0)) or 1.0
        if not len(idx):
            continue
        x = u[idx]
        alpha = -grad / norm[:, None]
        along = np.sum(alpha * x, axis=1)
        converged = (np.abs(value) <= tolerance * g_scale) & (
            np.linalg.norm(x - along[:, None] * alpha, axis=1)
            <= tolerance * np.maximum(1.0, np.linalg.norm(x, axis=1))
        )
        hit = idx[converged]
        done[hit], active[hit] = True, False
        found_g[hit], found_beta[hit] = value[converged], along[converged]
        step = ~converged
        idx, x, value, grad, norm = idx[step], x[step], value[step], grad[step], norm[step]
        if not len(idx):
            continue
        target = ((np.sum(grad * x, axis=1) - value) / norm**2)[:, None] * grad
        direction = target - x
        c = 2 * np.maximum(np.linalg.norm(x, axis=1), np.linalg.norm(target, axis=1)) / norm
        merit = 0.5 * np.sum(x**2, axis=1) + c * np.abs(value)
        slope = np.sum(x * direction, axis=1) - c * np.abs(value)
        new, stalled = _line_search(g, x, direction, merit, slope, c)
        u[idx] = new
        for i in idx[stalled]:
            why[i] = f"no step along the HL-RF direction lowered the merit function at iteration {it}"
        active[idx[stalled]] = False
    for i in np.flatnonzero(active):
        why[i] = f"not converged in max_iterations = {max_iterations} iterations"

    notes = tuple(f"design-point search from start {i} stopped: {why[i]}" for i in sorted(why))
    order = [i for i in np.argsort(found_beta, kind="stable") if done[i]]
    kept: list[int] = []
    for i in order:
        scale = _DISTINCT * max(1.0, float(np.linalg.norm(u[i])))
        if all(np.linalg.norm(u[i] - u[j]) > scale for j in kept):
            kept.append(i)
    far = [i for i in kept if found_beta[i] > found_beta[kept[0]] + _BETA_MARGIN]
    if far:
        kept = [i for i in kept if i not in far]
        notes += (
            f"design points from starts {far} (beta {np.round(found_beta[far], 3).tolist()}) are more than "
            f"{_BETA_MARGIN:g} above the best beta {found_beta[kept[0]]:.4g} and left out of the mixture",
        )
    kept_ = np.array(kept, int)
    points = DesignPoints(
        u=u[kept_].reshape(len(kept_), d),
        g=found_g[kept_],
        beta=found_beta[kept_],
        start=kept_,
        iterations=iterations[kept_],
    )
    return _Search(points, notes, bool(why))


def _line_search(
    g: _Counted, x: np.ndarray, direction: np.ndarray, merit: np.ndarray, slope: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The accepted points ``x + t d`` and which searches stalled (no step lowered the merit).

    The full step first, for every search (HL-RF's own step, accepted near a design point); the
    remaining steps in one batch for those that need them."""

    def merit_at(t: np.ndarray, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        trial = x[sel, None, :] + t[None, :, None] * direction[sel, None, :]
        m, n_t = trial.shape[:2]
        value = g(trial.reshape(m * n_t, -1)).reshape(m, n_t)
        return trial, 0.5 * np.sum(trial**2, axis=2) + c[sel, None] * np.abs(value)

    n = len(x)
    new = x.copy()
    stalled = np.zeros(n, bool)
    everyone = np.arange(n)
    trial, m_trial = merit_at(_LINE_STEPS[:1], everyone)
    full = m_trial[:, 0] <= merit + _ARMIJO * slope
    new[full] = trial[full, 0]
    rest = everyone[~full]
    if len(rest):
        t = _LINE_STEPS[1:]
        trial, m_trial = merit_at(t, rest)
        armijo = m_trial <= merit[rest, None] + _ARMIJO * t[None, :] * slope[rest, None]
        first = np.argmax(armijo, axis=1)
        best = np.argmin(np.where(np.isfinite(m_trial), m_trial, np.inf), axis=1)
        pick = np.where(armijo.any(axis=1), first, best)
        lower = m_trial[np.arange(len(rest)), pick] < merit[rest]
        new[rest[lower]] = trial[lower, pick[lower]]
        stalled[rest[~lower]] = True
    return new, stalled
