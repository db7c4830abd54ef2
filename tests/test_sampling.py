"""The design: distributions against scipy, determinism, prefix stability, grids."""

import copy

import numpy as np
import pytest
from scipy import stats

from jaxquad.study import Distribution, parse_study
from jaxquad.study.design import draw_design, inverse_cdf, unit_design

pytestmark = pytest.mark.quick

STUDY = {
    "sampler": {"method": "random", "samples": 4000, "seed": 3},
    "controllers": {"c": {"type": "do-afmpc"}},
    "uncertain": {
        "inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True},
        "inertia_y": {"dist": "uniform", "low": 0.02, "high": 0.04},
        "disturbance_amplitude": {"dist": "loguniform", "low": 0.01, "high": 1.0},
        "x0_roll": {"dist": "normal", "mean": 0.1, "std": 0.05},
        "x0_pitch": {"dist": "truncnormal", "mean": 0.0, "std": 0.2, "low": -0.1, "high": 0.3},
        "disturbance_phase": {"dist": "choice", "values": [0.0, 1.0, 2.0]},
    },
}


def test_distributions_match_scipy():
    d = draw_design(parse_study(STUDY))
    assert d["inertia_x"].min() >= 0.029 * 0.9 and d["inertia_x"].max() <= 0.029 * 1.1
    assert stats.kstest(d["inertia_x"], stats.uniform(0.029 * 0.9, 0.029 * 0.2).cdf).pvalue > 1e-3
    assert stats.kstest(d["inertia_y"], stats.uniform(0.02, 0.02).cdf).pvalue > 1e-3
    assert stats.kstest(d["disturbance_amplitude"], stats.loguniform(0.01, 1.0).cdf).pvalue > 1e-3
    assert stats.kstest(d["x0_roll"], stats.norm(0.1, 0.05).cdf).pvalue > 1e-3
    a, b = (-0.1 - 0.0) / 0.2, (0.3 - 0.0) / 0.2
    assert stats.kstest(d["x0_pitch"], stats.truncnorm(a, b, 0.0, 0.2).cdf).pvalue > 1e-3
    assert set(np.unique(d["disturbance_phase"])) == {0.0, 1.0, 2.0}


@pytest.mark.parametrize("method", ["random", "sobol", "lhs"])
def test_design_is_deterministic_and_in_the_unit_cube(method):
    a, b = unit_design(method, 64, 3, 7), unit_design(method, 64, 3, 7)
    assert np.array_equal(a, b) and a.min() >= 0 and a.max() < 1
    assert not np.array_equal(a, unit_design(method, 64, 3, 8))


@pytest.mark.parametrize("method", ["random", "sobol"])
def test_random_and_sobol_are_prefix_stable(method):
    assert np.array_equal(unit_design(method, 100, 2, 1)[:37], unit_design(method, 37, 2, 1))


def test_lhs_puts_one_point_per_stratum():
    u = unit_design("lhs", 50, 2, 0)
    for j in range(2):
        assert sorted(np.floor(u[:, j] * 50).astype(int)) == list(range(50))


def test_grid_is_a_full_factorial_cycled_over_samples():
    s = copy.deepcopy(STUDY)
    s["sampler"]["samples"] = 12
    s["uncertain"] = {
        "disturbance_amplitude": {"dist": "grid", "values": [0.0, 0.1]},
        "disturbance_frequency_hz": {"dist": "grid", "values": [0.01, 0.02, 0.05]},
        "inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True},
    }
    d = draw_design(parse_study(s))
    cells = list(zip(d["disturbance_amplitude"], d["disturbance_frequency_hz"], strict=True))
    assert cells[:6] == [(a, f) for a in (0.0, 0.1) for f in (0.01, 0.02, 0.05)] and cells[6:] == cells[:6]


def test_inverse_cdf_by_hand():
    u = np.array([0.0, 0.25, 0.5, 0.999999])
    np.testing.assert_allclose(inverse_cdf(Distribution("uniform", low=1.0, high=3.0), u)[1:3], [1.5, 2.0])
    np.testing.assert_allclose(inverse_cdf(Distribution("loguniform", low=1.0, high=100.0), u)[2], 10.0)
    np.testing.assert_array_equal(inverse_cdf(Distribution("choice", values=(5.0, 6.0)), u), [5, 5, 6, 6])
