"""`jaxquad simulate`: JSON output, plots, and exit code 2 with a named option on bad input."""

import json
import re
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from jaxquad.cli import app

pytestmark = pytest.mark.quick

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
    # for AFMPC on the tracking scenario under each order of Section 4.3's update.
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


def test_version_prints_the_installed_version():
    from importlib.metadata import version

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.strip() == f"jaxquad {version('jaxquad')}"


def test_list_options_take_commas_as_the_repeated_option(tmp_path):
    study = tmp_path / "s.toml"
    study.write_text('[controllers.pid]\ntype = "pid"\n[controllers.mpc]\ntype = "mpc"\n')
    # Split at the comma: the unknown name is named alone (unsplit, 'pid,nosuch' would be).
    res = runner.invoke(
        app, ["sweep", str(study), "--controllers", "pid,nosuch", "--out", str(tmp_path / "r")]
    )
    assert res.exit_code == 2 and "Error: --controllers: unknown nosuch; the study has pid, mpc" in res.stderr
    assert not (tmp_path / "r").exists()


def test_simulate_table_has_units_and_four_significant_digits():
    res = runner.invoke(
        app, ["simulate", "--controller", "pid", "--scenario", "hover-disturbance", "--steps", "20"]
    )
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    rmse = next(line for line in lines if line.startswith("RMSE  "))
    assert rmse.split()[1] == "rad" and all(
        len(v.replace(".", "").lstrip("0")) <= 4 for v in rmse.split()[2:]
    )
    assert any(line.startswith("control effort") and "N^2 m^2 s" in line for line in lines)
    assert lines[-1].split() == ["diverged", "no"]


def test_the_summary_table_says_how_many_samples_settle():
    from jaxquad.analysis.summary import table

    rows = []
    for controller, used in (("a", 0), ("b", 3)):
        for metric in ("rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad", "settling_time_s"):
            rows.append({"controller": controller, "metric": metric, "n_samples": 4, "n_failed": 0,
                         "n_used": used if metric == "settling_time_s" else 4, "mean": 0.01, "p95": 0.02,
                         "median": 2.5 if used else np.nan})  # fmt: skip
    lines = table(pd.DataFrame(rows)).splitlines()
    assert lines[2].split()[-3:] == ["0%", "not", "settled"]
    assert lines[3].split()[-2:] == ["75%", "2.50"]


def test_a_piped_sweep_prints_the_table_on_stdout_and_plain_progress_lines_on_stderr(tmp_path):
    study = tmp_path / "tiny.toml"
    study.write_text(
        'name = "tiny"\n[sampler]\nsamples = 4\n[scenario]\nsteps = 10\n'
        '[controllers.pid]\ntype = "pid"\n[controllers.slow]\ntype = "pid"\nwn = 2.0\n'
    )
    cmd = [
        sys.executable,
        "-m",
        "jaxquad.cli",
        "sweep",
        str(study),
        "--out",
        str(tmp_path / "r"),
        "--no-report",
    ]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = r.stdout.splitlines()
    assert out[0].startswith("controller") and [line.split()[0] for line in out[2:4]] == ["pid", "slow"]
    assert out[4:] == [f"results: {tmp_path / 'r'}"]  # nothing else on stdout
    # Standard error is not a terminal: plain lines, the last one with each controller's samples.
    last = [line for line in r.stderr.splitlines() if line.startswith("tiny: ")][-1]
    assert last.startswith("tiny: 8/8 samples (100%)") and "[pid 4/4; slow 4/4]" in last


def test_plain_progress_lines_come_while_nothing_advances(monkeypatch, capsys):
    import time

    from jaxquad.sweep import progress

    monkeypatch.setattr(progress, "PLAIN_INTERVAL_S", 0.05)
    with progress.ProgressBar(True, label="job", unit="samples", parts={"a": (4, 0)}, terminal=False) as bar:
        bar.status("compiling", part="a")
        time.sleep(0.3)  # a compilation: no advance, lines still come
        bar.advance(4, part="a")
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("job: ")]
    assert len(lines) >= 3
    assert any("[a 0/4 (compiling)]" in line for line in lines)
    assert lines[-1].startswith("job: 4/4 samples (100%)") and "ETA 0:00:00" in lines[-1]


def _help(args, width):
    """The help of a command as rich draws it at a terminal width (rich reads COLUMNS)."""
    res = CliRunner().invoke(app, [*args, "--help"], env={"COLUMNS": str(width), "TERM": "dumb"})
    assert res.exit_code == 0, res.output
    return res.output


def _flat(text: str) -> str:
    """The help's words in order, without the option boxes' frames."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", text).split())


@pytest.mark.parametrize("command", ["sweep", "simulate", "readings", "tune", "worst-case"])
def test_help_paragraphs_reflow_to_the_terminal_width(command):
    import inspect

    from jaxquad import cli

    callback = next(c.callback for c in app.registered_commands if c.callback.__name__.replace("_", "-")
                    in (command, f"{command}-command"))  # fmt: skip
    doc = inspect.cleandoc(callback.__doc__)
    for width in (80, 160):
        out = _help([command], width)
        head = out.split("╭")[0]  # the command's own text, above the option boxes
        paragraphs = [p.splitlines() for p in re.split(r"\n\s*\n", head) if p.strip()][1:]  # after Usage
        for lines in paragraphs:
            lines = [ln.strip() for ln in lines]
            if any(ln.startswith(("- ", "* ")) for ln in lines):
                continue  # a list: a line per item
            # A line of a paragraph ends only where the next word would not fit: every line but the
            # last is filled to within a word of the width (rich draws a 1-space margin each side).
            for ln, nxt in zip(lines, lines[1:], strict=False):
                assert len(ln) + 1 + len(nxt.split()[0]) > width - 2, (width, ln)
        # Every paragraph of the docstring is there, word for word.
        for para in cli._reflow(doc).split("\n\n"):
            assert " ".join(para.replace("\\[", "[").split()) in _flat(head), para


def test_help_shows_square_brackets_and_names_the_choices():
    sweep = _flat(_help(["sweep"], 120))
    assert "Run the study's [readings] at the end" in sweep  # was eaten as rich markup
    assert "(needs jaxquad[cluster])" in sweep and "\\[" not in sweep
    simulate = _help(["simulate"], 80)
    # A choice option shows a short metavar (a long one wrapped mid-word) and its help names the choices.
    assert "<scenario>" in simulate and "<limits>" in simulate and "hover-disturba " not in simulate
    assert "One of: paper, motor-x, motor-plus." in _flat(simulate)


def test_the_eta_comes_from_measured_block_times_without_the_compiling_one(monkeypatch, capsys):
    from jaxquad.sweep import progress

    clock = [0.0]
    monkeypatch.setattr(progress.time, "perf_counter", lambda: clock[0])
    parts = {"a": (10, 0), "b": (10, 0)}
    with progress.ProgressBar(True, label="job", unit="samples", parts=parts, terminal=False) as bar:
        bar.status("compiling", part="a")  # at t = 0
        assert bar.eta_s() is None  # nothing measured yet
        for t, k in ((5.0, 2), (6.0, 2), (7.0, 2)):  # the first block took 5 s: it compiled
            clock[0] = t
            bar.advance(k, part="a")
        # a: 4 samples in the 2 s after its first block, 0.5 s each; 4 left: 2 s. Its start-up: 5 s
        # less its 2 samples' 1 s. b, not started: the same start-up, then 10 x 0.5 s.
        assert bar.eta_s("a") == 2.0 and bar.eta_s("b") == 9.0 and bar.eta_s() == 11.0
        bar._plain(force=True)
        clock[0] = 8.0
        bar.status("compiling", part="b")
        clock[0] = 11.0  # b has compiled for 3 s of the 4 s start-up
        assert bar.eta_s("b") == 6.0
        for _ in range(2):
            bar.advance(2, part="a")
        assert bar.eta_s("a") == 0.0
    lines = [line for line in capsys.readouterr().err.splitlines() if line.startswith("job: ")]
    assert any(line.startswith("job: 6/20 samples (30%)") and "ETA 0:00:11" in line for line in lines)
