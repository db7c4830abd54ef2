"""`jaxquad simulate`: JSON output, plots, and exit code 2 with a named option on bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from jaxquad.cli import app

runner = CliRunner()


def test_simulate_json_has_the_documented_keys(tmp_path):
    plot = tmp_path / "loop.png"
    res = runner.invoke(
        app,
        [
            "simulate",
            "--controller",
            "do-afmpc",
            "--scenario",
            "hover-disturbance",
            "--steps",
            "30",
            "--json",
            "--plot",
            str(plot),
        ],
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    for key in ("rmse_rad", "rmse_steady_rad", "max_abs_error_rad"):
        assert len(out[key]) == 3 and all(isinstance(v, float) for v in out[key])
    assert "settling_time_s" in out and out["diverged"] is False
    assert out["disturbance_amplitude"] == pytest.approx(0.1) and out["limits"] == "paper"
    assert plot.stat().st_size > 10_000 and plot.read_bytes()[:4] == b"\x89PNG"


def test_inertia_scale_and_disturbance_change_the_result():
    base = json.loads(
        runner.invoke(
            app,
            ["simulate", "--controller", "mpc", "--scenario", "hover-disturbance", "--steps", "30", "--json"],
        ).stdout
    )
    other = json.loads(
        runner.invoke(
            app,
            [
                "simulate",
                "--controller",
                "mpc",
                "--scenario",
                "hover-disturbance",
                "--steps",
                "30",
                "--json",
                "--inertia-scale",
                "1.1",
                "--disturbance",
                "0.2",
            ],
        ).stdout
    )
    assert other["disturbance_amplitude"] == pytest.approx(0.2)
    assert other["rmse_rad"][0] > 1.5 * base["rmse_rad"][0]  # twice the disturbance, no observer


def test_human_readable_table():
    res = runner.invoke(app, ["simulate", "--controller", "pid", "--steps", "20"])
    assert res.exit_code == 0 and "rmse_rad" in res.stdout and "roll" in res.stdout


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--controller", "lqr"], "--controller"),
        (["--scenario", "landing"], "--scenario"),
        (["--inertia-scale", "0"], "--inertia-scale"),
        (["--inertia-scale", "-1.5"], "--inertia-scale"),
        (["--steps", "0"], "--steps"),
        (["--steps", "many"], "--steps"),
        (["--disturbance", "nan"], "--disturbance"),
        (["--limits", "tight"], "--limits"),
        (["--plot", "figure.bmp"], "--plot"),
    ],
)
def test_bad_options_exit_2_and_name_the_option(args, needle, tmp_path):
    res = runner.invoke(app, ["simulate", *args])
    assert res.exit_code == 2
    assert needle in res.output


def test_bad_plot_path_writes_nothing(tmp_path):
    target = tmp_path / "missing" / "fig.png"
    res = runner.invoke(app, ["simulate", "--plot", str(target)])
    assert res.exit_code == 2 and "--plot" in res.output
    assert not target.parent.exists()


def test_console_script_help():
    res = subprocess.run(
        [sys.executable, "-m", "jaxquad.cli", "simulate", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "--inertia-scale" in res.stdout and "do-afmpc" in res.stdout


def test_core_modules_do_not_import_pandas_or_matplotlib():
    code = (
        "import sys, jaxquad, jaxquad.simulate, jaxquad.controllers, jaxquad.qp;"
        "bad = [m for m in ('pandas', 'matplotlib') if m in sys.modules];"
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_horizon_update_order_is_a_reading_of_simulate():
    # An independent numpy + OSQP implementation of the loop (shared/PAPER-NOTES.md) gives these RMSEs
    # for AFMPC on the tracking scenario under each order of Section 4.3's update (issue 13).
    expected = {None: (0.0848, 0.0388, 0.1083), "after-solve": (0.0860, 0.0327, 0.1080)}
    for order, rmse in expected.items():
        args = ["simulate", "--controller", "afmpc", "--scenario", "tracking", "--json"]
        res = runner.invoke(app, args + (["--horizon-update", order] if order else []))
        assert res.exit_code == 0, res.output
        out = json.loads(res.stdout)
        np.testing.assert_allclose(out["rmse_rad"], rmse, rtol=0.01)
        assert out["readings"].get("horizon_update") == order
    res = runner.invoke(app, ["simulate", "--controller", "pid", "--horizon-update", "after-solve"])
    assert res.exit_code == 2 and "--horizon-update: is a reading of the MPC family" in res.output
