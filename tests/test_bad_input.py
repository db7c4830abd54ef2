"""Every bad input gets ``Error: <key>: ...``, exit code 2 and nothing written: study files that are not
UTF-8, folders, out-of-range options, impossible controller options and distributions, output folders
that are files or cannot be written, a plot path that is a folder."""

import os
from pathlib import Path

import pytest
from test_sweep import write_study
from typer.testing import CliRunner

from jaxquad.cli import app
from jaxquad.study import StudyError, parse_study

pytestmark = pytest.mark.quick

runner = CliRunner()


def sweep_cli(*args):
    return runner.invoke(app, ["sweep", *map(str, args), "--no-progress", "--no-report"])


def assert_refused(res, needle, *never):
    assert res.exit_code == 2, res.output
    assert res.output.startswith("Error: ") and needle in res.output, res.output
    assert "Traceback" not in res.output
    for p in never:
        assert not Path(p).exists(), p


def test_study_files_that_are_not_toml_text(tmp_path):
    out = tmp_path / "out"
    latin = tmp_path / "latin.toml"
    latin.write_bytes(write_study(tmp_path).read_bytes().replace(b'name = "tiny"', b'name = "tin\xfd"'))
    assert_refused(sweep_cli(latin, "--out", out), "STUDY: latin.toml is not UTF-8 text (byte 0xfd", out)
    assert_refused(sweep_cli(tmp_path, "--out", out), "STUDY: ", out)
    assert "is a folder" in sweep_cli(tmp_path, "--out", out).output


def test_a_byte_order_mark_is_read_as_utf8(tmp_path):
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + write_study(tmp_path, samples=4).read_bytes())
    res = runner.invoke(
        app,
        [
            "sweep",
            str(bom),
            "--out",
            str(tmp_path / "r"),
            "--no-progress",
            "--no-report",
            "--controllers",
            "pid",
            "--devices",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--samples", "100000000"], "--samples: must be <= 10000000"),
        (["--samples", "1000000000000"], "--samples: must be <= 10000000"),
        (["--samples", "0"], "--samples: must be >= 1"),
        (["--seed", "-1"], "--seed: must be >= 0"),
        (["--chunk-size", "0"], "--chunk-size: must be >= 1"),
        (["--chunk-size", "2000000"], "--chunk-size: must be <= 1000000"),
        (["--lanes", "100000"], "--lanes: must be <= 65536"),
        (["--save-traces", "99"], "--save-traces: must be <= 40"),
        (["--devices", "5"], "--devices: must be <= "),
        (["--controllers", "lqr"], "--controllers: unknown lqr"),
    ],
)
def test_numeric_options_are_bounded_as_in_the_study_file(tmp_path, args, needle):
    out = tmp_path / "out"
    assert_refused(sweep_cli(write_study(tmp_path), "--out", out, *args), needle, out)


def test_an_output_folder_that_is_a_file(tmp_path):
    study, out = write_study(tmp_path), tmp_path / "taken"
    out.write_text("not a folder")
    assert_refused(sweep_cli(study, "--out", out), "--out: ")
    assert "is a file" in sweep_cli(study, "--out", out).output
    assert_refused(sweep_cli(study, "--out", out / "below"), "is a file, not a folder")
    assert out.read_text() == "not a folder"


def test_an_output_folder_that_cannot_be_written(tmp_path):
    # A read-only folder; root may write in any of those, but not in /proc, which takes no new entry.
    if os.getuid() == 0:
        locked = Path("/proc/self")
    else:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o555)
    before = sorted(p.name for p in locked.iterdir())
    res = sweep_cli(write_study(tmp_path), "--out", locked / "run")
    assert_refused(res, "--out: cannot write in")
    assert sorted(p.name for p in locked.iterdir()) == before


def test_tune_and_worst_case_refuse_an_output_that_is_a_file_before_they_run(tmp_path):
    study, taken = write_study(tmp_path), tmp_path / "taken"
    taken.write_text("")
    for command in ("tune", "worst-case"):
        res = runner.invoke(
            app, [command, str(study), "--controller", "pid", "--out", str(taken), "--no-progress"]
        )
        assert_refused(res, "--out: ")
        assert "is a file" in res.output and taken.read_text() == ""


def test_simulate_refuses_a_plot_path_that_is_a_folder_before_it_runs(tmp_path):
    folder = tmp_path / "fig.png"
    folder.mkdir()
    res = runner.invoke(app, ["simulate", "--plot", str(folder)])
    text = " ".join(res.output.replace("│", " ").split())  # typer's box wraps long messages
    assert res.exit_code == 2 and "--plot" in text and "is a folder" in text
    assert "rmse" not in text  # refused before the simulation


BASE = {
    "controllers": {"d": {"type": "do-afmpc"}, "p": {"type": "pid"}},
    "uncertain": {"inertia_x": {"dist": "uniform", "low": 0.9, "high": 1.1, "relative": True}},
}


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"controllers": {"d": {"type": "do-afmpc", "qp_tol": -1.0}}}, "controllers.d.qp_tol: must be > 0"),
        (
            {"controllers": {"d": {"type": "do-afmpc", "threshold": -0.1}}},
            "controllers.d.threshold: must be >= 0",
        ),
        ({"controllers": {"p": {"type": "pid", "wn": -3}}}, "controllers.p.wn: must be > 0, got -3"),
        ({"controllers": {"p": {"type": "pid", "zeta": 0}}}, "controllers.p.zeta: must be > 0"),
        (
            {"controllers": {"d": {"type": "do-afmpc", "observer_lambda": 1.0}}},
            "controllers.d.observer_lambda",
        ),
        (
            {
                "uncertain": {
                    "x0_roll": {"dist": "truncnormal", "mean": 0, "std": 1e20, "low": -0.5, "high": 0.5}
                }
            },
            "uncertain.x0_roll.std: 1e+20 is over 1e+06 times the width",
        ),
        (
            {
                "controllers": {"p": {"type": "pid", "kp": [0.2, 0.2, 0.3]}},
                "uncertain": {"p.wn": {"dist": "uniform", "low": 2, "high": 4}},
            },
            "uncertain.p.wn: wn places the poles, but controllers.p fixes kp",
        ),
        (
            {"controllers": {"p": {"type": "pid", "model": "sampled", "kd": [0.1, 0.1, 0.2]}}},
            "controllers.p.model: 'sampled' places a PID's poles",
        ),
        (
            {"uncertain": {"d.sigma_deg": {"dist": "uniform", "low": -1, "high": 1, "relative": True}}},
            "uncertain.d.sigma_deg.low: must be > 0",
        ),
    ],
)
def test_impossible_options_and_distributions_name_their_key(change, needle):
    study = {k: dict(v) for k, v in BASE.items()}
    for k, v in change.items():
        study[k] = {**study[k], **v}
    with pytest.raises(StudyError) as e:
        parse_study(study)
    assert needle in str(e.value)


def test_a_study_key_is_not_shown_as_an_option(tmp_path):
    # The study's [controllers] table shares its name with the sweep's --controllers option.
    study = tmp_path / "empty.toml"
    study.write_text("[sampler]\nsamples = 4\n")
    res = sweep_cli(study, "--out", tmp_path / "out")
    assert_refused(res, "Error: controllers: at least one controller is needed", tmp_path / "out")


def test_tune_checks_its_batch_sizes_against_the_study_before_writing(tmp_path):
    saltelli = Path(__file__).parent.parent / "studies" / "sensitivity-sobol.toml"
    out = tmp_path / "t"
    res = runner.invoke(app, ["tune", str(saltelli), "--out", str(out), "--no-progress"])
    assert_refused(res, "--train-samples: with sampler.method = 'saltelli'", out)
