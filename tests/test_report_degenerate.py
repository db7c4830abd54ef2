"""jaxquad.report on degenerate sweeps: every sample diverged (one controller), one sample, a metric
that is constant over the samples, and metrics that are NaN for every sample that survived. Each report
is written in full (HTML and PDF), says why a number is missing instead of printing one, and counts the
failures."""

import html as html_mod
import re
import warnings

import numpy as np
import pandas as pd
import pytest

from jaxquad.analysis import stats
from jaxquad.analysis.claims import with_derived
from jaxquad.report import build_report
from jaxquad.report import figures as F
from jaxquad.report.sections.statistics import KEY_METRIC
from jaxquad.sweep import run_sweep

# One worker runs this module, so its module fixtures are built once.
pytestmark = pytest.mark.xdist_group("report-degenerate")

# PID (the cheapest controller) over 25 steps with a noisy sensor, as tests/test_sweep.py's and
# tests/test_report.py's studies: the same static shapes, so their compiled programs are shared through
# the run's compilation cache. Two PIDs of different gains make the paired comparisons and claims.
STUDY = """
name = "{name}"
precision = "float32"
[sampler]
method = "{method}"
samples = {samples}
seed = 3
[scenario]
reference = "{reference}"
steps = 25
{x0}
[controllers.pid]
type = "pid"
[controllers.pid-slow]
type = "pid"
wn = 2.0
[uncertain.inertia_x]
dist = "uniform"
low = 0.9
high = 1.1
relative = true
[uncertain.noise_angle_std]
{noise}
[paper]
source = "a test"
[paper.tables.t]
title = "A printed table"
columns = ["rmse_roll_rad", "settling_time_s"]
units = ["deg", "s"]
pid = [0.06, 1.0]
{claims}
"""
NOISY = 'dist = "uniform"\nlow = 0.0\nhigh = 0.002'
CLAIMS = """
[[paper.claims]]
text = "PID-slow is 20% below PID"
kind = "relative"
metric = "rmse_norm_rad"
controller = "pid-slow"
baseline = "pid"
value = -0.2
[[paper.claims]]
text = "PID-slow < PID"
kind = "ordering"
metric = "rmse_norm_rad"
order = ["pid-slow", "pid"]
"""
#: What a report must never print for a missing number ("+nan%", "nan [nan, nan]").
NAN_PRINTED = re.compile(r"(?i)[+-]nan|nan%|nan \[")


def _sweep(root, name, *, controllers=None, save_traces=None, **fields):
    study = root / f"{name}.toml"
    study.write_text(STUDY.format(name=name, **fields))
    out = root / name
    run_sweep(study, out=out, controllers=controllers, save_traces=save_traces, devices=1, progress=False)
    return out


def _text(path) -> str:
    """The report's text up to its study file (what the report itself says), tags stripped."""
    page = path.read_text()
    page = re.sub(r"<style.*?</style>", "", page, flags=re.S)
    text = re.sub(r"\s+", " ", html_mod.unescape(re.sub(r"<[^>]+>", " ", page)))
    # The cell markup leaves a space before punctuation ("pid-slow ,"); the report's sentences have none.
    text = re.sub(r" (?=[,.;:)])", "", text)
    report, study = text.split('Study file name = "')
    return report


def _check_files(paths) -> None:
    assert paths["pdf"].read_bytes()[:5] == b"%PDF-" and paths["pdf"].stat().st_size > 10_000
    for name in ("headline", "distributions", "convergence"):
        assert paths[f"figure:{name}"].read_bytes()[:4] == b"\x89PNG"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("degenerate")


@pytest.fixture(scope="module")
def all_failed(root):
    """x0 beyond the attitude bound (1.5 rad): every sample diverges at its first step. One controller
    of the two, a Saltelli design (Sobol' indices) and saved traces. The sweep may warn that every loop
    diverged: here that is the point."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*every one of its \d+ loops diverged")
        return _sweep(
            root,
            "all-failed",
            method="saltelli",
            samples=16,
            reference="tracking",
            x0="x0 = [1.7, 0.0, 0.0, 0.0, 0.0, 0.0]",
            noise=NOISY,
            claims="",
            controllers=["pid"],
            save_traces=2,
        )


def test_every_sample_failed(all_failed):
    paths = build_report(all_failed)
    _check_files(paths)
    assert paths["figure:traces"].is_file() and paths["figure:sobol"].is_file()
    text = _text(paths["html"])
    assert (
        "No valid RMSE norm (3 axes) for 1 of 1 controller(s): pid: no sample survived (16 of 16 diverged)"
        in text
    )
    # The failures are counted, in the sentence and in the table.
    assert "Every sample failed: pid 16 of 16 (16 diverged)." in text
    assert "pid 16 16 (100.0%) 0 (0.0%) 0 (0.0%) 16 (100.0%) p = 1 [0.79, 1]" in text
    # The warning that every loop of a controller diverged, in the provenance (after the study file).
    page = re.sub(r"\s+", " ", html_mod.unescape(re.sub(r"<[^>]+>", " ", paths["html"].read_text())))
    assert "warning controllers.pid: every one of its 16 loops diverged" in page
    # Beside every mean, how many samples it is over and how many failed.
    assert (
        "mean over 0 of 16 (16 diverged)" in text
        and "RMSE norm (3 axes) of pid controller mean [95% CI] [deg] mean over pid - 0 of 16 (16 diverged)"
        in text
    )
    # The new metrics, NaN or not, are '-'; the tracking reference has no settling time at all.
    assert re.search(r"chatter roll \[N m/s ?\] - ", text) and "saturation time yaw [s] - " in text
    assert "settling time [s] n/a (reference does not settle)" in text and "overshoot roll" not in text
    assert "pid inertia_x no sample survived - - 0" in text
    assert "pid inertia_x - -" in text  # the Sobol' indices of a study where nothing survived
    assert not NAN_PRINTED.search(text)


def test_figures_without_a_survivor_say_why(all_failed):
    res = with_derived(pd.read_parquet(all_failed / "results.parquet"))
    conv = stats.convergence(res, KEY_METRIC)
    assert conv["mean"].isna().all()
    draw = {
        "distributions": lambda: F.distributions(res, ["pid"], [KEY_METRIC]),
        "scatter": lambda: F.scatter(res, ["pid"], KEY_METRIC, ["inertia_x"], {"inertia_x": "kg m^2"}),
        "convergence": lambda: F.convergence(conv, ["pid"], KEY_METRIC, {"pid": F.why_empty(res, "pid")}),
    }
    for name, figure in draw.items():
        fig = figure()
        notes = [t.get_text() for ax in fig.axes for t in ax.texts]
        assert notes == ["no sample survived"], name
        assert F.png_bytes(fig)[:4] == b"\x89PNG", name
    # No log scale without positive data: the axis that could not be log-scaled stays linear.
    assert fig.axes[0].get_xscale() == "linear"


@pytest.fixture(scope="module")
def one_sample(root):
    return _sweep(
        root, "one-sample", method="sobol", samples=1, reference="tracking", x0="", noise=NOISY, claims=CLAIMS
    )


def test_one_sample(one_sample):
    paths = build_report(one_sample)
    _check_files(paths)
    text = _text(paths["html"])
    one_pair = (
        "only 1 sample where both pid-slow and pid have a finite, non-diverged rmse_norm_rad: not enough "
        "finite samples for a CI"
    )
    assert f"PID-slow is 20% below PID not reproduced {one_pair}" in text
    assert f"0 of 1 steps hold: pid-slow < pid: {one_pair}" in text
    # A relative difference of one pair is shown, without a CI, and says why.
    assert re.search(
        r"pid-slow 23\.\d+ [+-]\d+\.\d% \(1 pair: not enough finite samples for a CI\) 0% "
        r"1 of 1 \(0 diverged\)",
        text,
    )
    # The steady-state RMSE needs more than 25 steps: NaN for every sample, so no pair.
    assert "pid-slow steady-state RMSE, mean of 3 axes 0 - no finite pair -" in text
    assert "Failed samples: pid 0 of 1 (0 diverged); pid-slow 0 of 1 (0 diverged)." in text
    assert not NAN_PRINTED.search(text)


@pytest.fixture(scope="module")
def constant(root):
    """Hover from rest with no disturbance and no sensor noise: every error is exactly 0 whatever the
    sampled inertia, so every RMSE is the constant 0."""
    return _sweep(
        root,
        "constant",
        method="saltelli",
        samples=16,
        reference="hover",
        x0="",
        noise='dist = "choice"\nvalues = [0.0]',
        claims=CLAIMS,
    )


def test_constant_metric(constant):
    res = with_derived(pd.read_parquet(constant / "results.parquet"))
    assert (res[KEY_METRIC] == 0).all() and res["inertia_x"].nunique() > 1
    paths = build_report(constant)
    _check_files(paths)
    text = _text(paths["html"])
    assert (
        "pid inertia_x constant: 0 deg - - 16" in text and "pid-slow inertia_x constant: 0 deg - - 16" in text
    )
    assert "pid-slow 0 [0, 0] undefined: baseline mean 0 50% 16 of 16 (0 diverged)" in text
    assert "relative change undefined (pid's mean is 0), win rate 50%, n = 16 pairs" in text
    assert "pid-slow < pid not significant (relative change undefined)" in text
    assert "pid inertia_x - -" in text
    assert "Failed samples: pid 0 of 16 (0 diverged); pid-slow 0 of 16 (0 diverged)." in text
    # Hover settles: a settling time, but no step to overshoot.
    assert "settling time [s] " in text and "does not settle" not in text and "overshoot roll" not in text
    assert not NAN_PRINTED.search(text)
    assert np.isfinite(stats.describe(res, [KEY_METRIC])["mean_ci_low"]).all()  # a real CI: [0, 0]
    # Nothing to apportion: no Sobol' index, rather than scipy's 0 from 0 / 0.
    sob = stats.sobol(res, KEY_METRIC, ["inertia_x", "noise_angle_std"])
    assert sob[["first_order", "total_order"]].isna().all().all()
