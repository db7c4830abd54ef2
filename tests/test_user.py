"""User controllers, references and disturbances (docs/controllers.md); the example of examples/ is
run by tests/test_docs.py.

Checked against things built independently of the study machinery: numpy's interpolation for a
table, a factory's controller put straight into ``simulate`` for a sweep's rows, and a projection by
hand for the loop's saturation of a user's input.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import import_file, traced
from typer.testing import CliRunner

from jaxquad.cli import app
from jaxquad.controllers.user import check_controller, wrap
from jaxquad.params import NOMINAL_INERTIA, paper_limits
from jaxquad.scenario import paper_scenario
from jaxquad.signals import Function, Table
from jaxquad.simulate import plant, simulate
from jaxquad.study.parse import load_study
from jaxquad.sweep import run_sweep

pytestmark = pytest.mark.quick

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"

#: A user controller module: a P-D law whose gain is a leaf; ``nan_above`` makes it return NaN when
#: its gain is above that (a per-sample failure).
TOY = """
import dataclasses
import jax, jax.numpy as jnp
from jaxquad.controllers.base import no_qp_output


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Toy:
    gain: jax.Array
    nan_above: jax.Array
    limits: object
    dt: jax.Array
    preview = 0

    def validate(self):
        pass

    def init(self, x0):
        return jnp.zeros((), x0.dtype)

    def step(self, state, x, r):
        e = x[jnp.array([0, 2, 4])] - r[0]
        u = -self.gain * e - 0.1 * x[jnp.array([1, 3, 5])]
        u = jnp.where(self.gain > self.nan_above, jnp.nan, u)
        return state + 1, no_qp_output(u, u)


def make(*, dt, dtype, limits, gain=0.3, nan_above=1e9):
    return Toy(gain=jnp.asarray(gain, dtype), nan_above=jnp.asarray(nan_above, dtype), limits=limits,
               dt=jnp.asarray(dt, dtype))
"""


def study_text(controller: str = 'factory = "toy:make"', extra: str = "", samples: int = 8) -> str:
    return textwrap.dedent(f"""\
        name = "toy"
        [sampler]
        method = "random"
        samples = {samples}
        seed = 1
        [scenario]
        reference = "hover"
        steps = 20
        x0 = [0.2, 0, -0.1, 0, 0.05, 0]
        [controllers.mine]
        type = "python"
        {controller}
        [uncertain.inertia_x]
        dist = "uniform"
        low = 0.9
        high = 1.1
        relative = true
        """) + textwrap.dedent(extra)


def write(tmp_path: Path, module: str = TOY, name: str = "toy", **kw) -> Path:
    (tmp_path / f"{name}.py").write_text(module)
    path = tmp_path / "study.toml"
    path.write_text(study_text(**kw))
    return path


runner = CliRunner()


def jaxquad(*args):
    """The command line, in this process (the subprocess of test_cli.py shows it works as one)."""
    return runner.invoke(app, [str(a) for a in args])


# -- signals ------------------------------------------------------------------------------------


def test_a_table_interpolates_as_numpy_does_and_holds_its_ends():
    times = np.array([0.0, 1.0, 2.5, 4.0])
    values = np.array([[0, 0, 0], [1, -1, 2], [1, 0.5, 0], [0, 0, 3.0]])
    t = np.linspace(-1, 5, 61)
    linear = Table(jnp.asarray(times), jnp.asarray(values), jnp.asarray(2.0), jnp.asarray(0.5))
    expected = np.stack([np.interp(t - 0.5, times, values[:, a]) for a in range(3)], axis=-1)
    np.testing.assert_allclose(np.asarray(linear(jnp.asarray(t))), 2.0 * expected, rtol=1e-6, atol=1e-6)
    hold = Table(jnp.asarray(times), jnp.asarray(values), jnp.asarray(1.0), jnp.asarray(0.0), hold=True)
    idx = np.clip(np.searchsorted(times, t, side="right") - 1, 0, 3)  # the last row at or before t
    np.testing.assert_array_equal(np.asarray(hold(jnp.asarray(t))), values[idx].astype(np.float32))


def test_a_function_signal_is_the_function_scaled_and_delayed():
    sig = Function(jnp.asarray(3.0), jnp.asarray(0.25), fn=lambda t: jnp.stack([t, t**2, jnp.sin(t)]))
    t = np.linspace(0, 2, 9)
    tau = t - 0.25
    np.testing.assert_allclose(
        np.asarray(sig(jnp.asarray(t).reshape(3, 3))).reshape(9, 3),
        3.0 * np.stack([tau, tau**2, np.sin(tau)], axis=-1),
        rtol=1e-6,
    )


# -- the checks before anything runs -----------------------------------------------------------

BROKEN = {
    "no step": (TOY.replace("def step(", "def not_step("), "has no step"),
    "wrong shape": (TOY.replace("no_qp_output(u, u)", "no_qp_output(u[:2], u[:2])"),
                    "ControlOutput.u must be float32[3]"),
    "does not trace": (TOY.replace("e = x[", "e = float(x[0]) + x["), "does not trace"),
    "state changes shape": (TOY.replace("return state + 1,", "return jnp.zeros(2) + state,"),
                            "a state of init's structure"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BROKEN))
def test_a_broken_user_controller_is_refused_before_anything_is_written(tmp_path, case):
    module, needle = BROKEN[case]
    path = write(tmp_path, module=module)
    r = jaxquad("sweep", path, "--out", tmp_path / "run", "--no-progress")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.startswith("Error: controllers.mine: ") and needle in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


def test_a_reference_table_shorter_than_the_run_is_refused(tmp_path):
    (tmp_path / "short.csv").write_text("t,roll,pitch,yaw\n0,0,0,0\n2.0,0.1,0,0\n")
    path = write(tmp_path)
    path.write_text(
        path.read_text().replace('reference = "hover"\n', "") + '[scenario.reference]\ncsv = "short.csv"\n'
    )
    r = jaxquad("sweep", path, "--out", tmp_path / "run", "--no-progress")
    assert r.exit_code == 2
    assert "Error: scenario.reference.csv: short.csv covers t = 0..2 s, but the run needs 0..4 s" in r.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ('factory = "nosuch:make"', "controllers.mine.factory: cannot import 'nosuch'"),
        ('factory = "toy:missing"', "controllers.mine.factory: module 'toy'"),
        ('factory = "toy:make"\noptions = { dt = 0.1 }', "controllers.mine.options.dt: is given by jaxquad"),
        ('factory = "toy:make"\noptions = { bogus = 1 }', "the factory toy:make failed: TypeError"),
    ],
)
def test_bad_user_controller_tables_name_their_key(tmp_path, change, needle):
    r = jaxquad("sweep", write(tmp_path, controller=change), "--out", tmp_path / "run")
    assert r.exit_code == 2 and needle in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()


def test_check_controller_accepts_the_example_in_both_precisions():
    make_controller = import_file(EXAMPLES / "lqr_integral.py").make_controller
    for dtype in (np.float32, np.float64):
        with jax.enable_x64(dtype == np.float64):
            check_controller(make_controller(dt=0.2, dtype=dtype, limits=paper_limits(dtype)), dtype)


# -- in the loop --------------------------------------------------------------------------------


def test_the_loop_holds_a_user_input_to_the_limits():
    class Wild:  # returns 100 N m alternating in sign: far outside both limits
        limits, dt, preview = paper_limits(np.float32), jnp.asarray(0.2, np.float32), 0

        def validate(self):
            pass

        def init(self, x0):
            return jnp.zeros((), x0.dtype)

        def step(self, k, x, r):
            from jaxquad.controllers.base import no_qp_output

            u = jnp.full(3, 100.0, x.dtype) * jnp.where(k % 2 == 0, 1.0, -1.0)
            return k + 1, no_qp_output(u, u)

    jax.tree_util.register_pytree_node(Wild, lambda w: ((), None), lambda aux, ch: Wild())
    with jax.enable_x64(False):
        # A heavy plant (100 x the inertias), so that the torques cannot make it diverge in 8 samples.
        heavy = plant(100 * np.asarray(NOMINAL_INERTIA), dtype=np.float32)
        traj = simulate(
            wrap(Wild()), paper_scenario("hover-disturbance", steps=8, dtype=np.float32), heavy
        ).trajectory
    assert bool(np.all(traj.valid))
    u = np.asarray(traj.control.u)
    lim = paper_limits(np.float64)
    u_max, du_max = np.asarray(lim.u_max), np.asarray(lim.du_max)
    # The projection of +-100 onto the box after u(k-1) (u(-1) = 0), by hand.
    expected, prev = [], np.zeros(3)
    for k in range(8):
        want = 100.0 if k % 2 == 0 else -100.0
        prev = np.clip(want, np.maximum(-u_max, prev - du_max), np.minimum(u_max, prev + du_max))
        expected.append(prev)
    np.testing.assert_allclose(u, np.array(expected), rtol=1e-6)


def test_nan_from_a_user_controller_fails_those_samples_only_and_a_rerun_does_not_recompile(tmp_path):
    extra = """
    [uncertain."mine.gain"]
    dist = "uniform"
    low = 0.2
    high = 0.4
    """
    path = write(tmp_path, controller='factory = "toy:make"\noptions = { nan_above = 0.3 }', extra=extra)
    res = run_sweep(path, out=tmp_path / "a", progress=False).results
    bad = res["mine.gain"] > 0.3
    assert 0 < bad.sum() < len(res)
    assert (
        res.loc[bad, "diverged"].all() and (res.loc[bad, "diverged_step"] == 1).all()
    )  # x(1), after the first input
    assert not res.loc[~bad, "diverged"].any() and np.isfinite(res.loc[~bad, "rmse_roll_rad"]).all()
    summary = pd.read_csv(tmp_path / "a" / "summary.csv")
    assert (summary.loc[summary.controller == "mine", "n_failed"] == int(bad.sum())).all()
    # The good samples equal single runs of the factory's controller with their gain.
    study = load_study(path)
    toy = import_file(tmp_path / "toy.py")
    lim, step = paper_limits(np.float32), jax.jit(simulate)
    for _, row in res[~bad].iterrows():
        ctrl = wrap(toy.make(dt=0.2, dtype=np.float32, limits=lim, gain=row["mine.gain"], nan_above=0.3))
        hover = paper_scenario("hover-disturbance", steps=20, disturbance_amplitude=0.0, dtype=np.float32)
        scen = dataclasses.replace(hover, x0=jnp.asarray(study.scenario.x0, np.float32))
        inertia = np.asarray(NOMINAL_INERTIA) * [row["inertia_x"] / NOMINAL_INERTIA[0], 1, 1]
        m = step(ctrl, scen, plant(inertia, dtype=np.float32)).metrics
        np.testing.assert_allclose(row[["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
                                   np.asarray(m.rmse_rad), rtol=1e-5)  # fmt: skip
    with traced() as counts:
        run_sweep(path, out=tmp_path / "b", seed=2, progress=False)
    assert counts["chunk_program"] == 0


def test_a_shifted_table_reference_equals_single_runs_and_a_shift_past_its_rows_is_refused(tmp_path):
    ramp = "t,roll,pitch,yaw\n-2,0,0,0\n1,0.3,0,0\n3,0.3,-0.2,0\n6,0,0,0.1\n"
    (tmp_path / "ramp.csv").write_text(ramp)
    extra = """
    [scenario.reference]
    csv = "ramp.csv"
    [uncertain.reference_shift_s]
    dist = "uniform"
    low = 0.0
    high = 1.5
    """
    path = write(tmp_path, extra=extra)
    path.write_text(path.read_text().replace('reference = "hover"\n', ""))
    res = run_sweep(path, samples=4, out=tmp_path / "run", progress=False).results.set_index("sample")
    study = load_study(path)
    toy = import_file(tmp_path / "toy.py")
    rows = np.loadtxt(tmp_path / "ramp.csv", delimiter=",", skiprows=1)
    f32 = lambda v: jnp.asarray(v, np.float32)  # noqa: E731
    hover = paper_scenario("hover-disturbance", steps=20, disturbance_amplitude=0.0, dtype=np.float32)
    ctrl = wrap(toy.make(dt=0.2, dtype=np.float32, limits=paper_limits(np.float32)))
    for _, row in res.iterrows():
        ref = Table(f32(rows[:, 0]), f32(rows[:, 1:]), f32(1.0), f32(row["reference_shift_s"]))
        scen = dataclasses.replace(hover, reference=ref, x0=jnp.asarray(study.scenario.x0, np.float32))
        inertia = [row["inertia_x"], *NOMINAL_INERTIA[1:]]
        m = jax.jit(simulate)(ctrl, scen, plant(inertia, dtype=np.float32)).metrics
        np.testing.assert_allclose(row[["rmse_roll_rad", "rmse_pitch_rad", "rmse_yaw_rad"]].to_numpy(float),
                                   np.asarray(m.rmse_rad), rtol=1e-5)  # fmt: skip
    # Shifts up to 3 s need rows from -3 s: the table starts at -2.
    path.write_text(path.read_text().replace("high = 1.5", "high = 3.0"))
    r = jaxquad("sweep", path, "--out", tmp_path / "other")
    assert r.exit_code == 2 and "ramp.csv covers t = -2..6 s, but the run needs -3..4 s" in r.stderr, r.stderr
    assert not (tmp_path / "other").exists()


def test_tune_and_worst_case_take_a_factory_on_the_command_line(tmp_path, monkeypatch):
    from jaxquad.search.tune import run_tune

    study_dir = tmp_path / "s"
    study_dir.mkdir()
    path = write(study_dir)
    (study_dir / "pd.py").write_text(TOY)
    monkeypatch.chdir(study_dir)
    tuned = run_tune(path, controller="pd:make", train_samples=4, test_samples=4, steps=2,
                     out=tmp_path / "tuning", progress=False)  # fmt: skip
    assert tuned.controller == "pd" and set(tuned.after) == {"gain", "nan_above"}
    again = load_study(tmp_path / "tuning" / "tuned-study.toml")
    assert {"mine", "pd", "pd-tuned"} <= set(again.controller_names)
    # worst-case adds it the same way (tune's helper): a factory that does not import is its option's error.
    r = jaxquad("worst-case", path, "--controller", "pd:nosuch", "--out", tmp_path / "wc")
    assert r.exit_code == 2 and r.stderr.startswith("Error: --controller: module 'pd'"), r.stderr
    assert not (tmp_path / "wc").exists()


# -- entry points and the command line ----------------------------------------------------------


def test_an_installed_entry_point_is_a_controller_type(tmp_path, monkeypatch):
    site = tmp_path / "site"
    site.mkdir()
    (site / "toy_pkg.py").write_text(TOY)
    info = site / "toy_pkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-pkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[jaxquad.controllers]\ntoy-pd = toy_pkg:make\n")
    monkeypatch.syspath_prepend(str(site))
    path = tmp_path / "study.toml"
    path.write_text(study_text(controller="").replace('type = "python"', 'type = "toy-pd"\ngain = 0.25'))
    study = load_study(path)
    spec = study.controller("mine")
    assert (spec.type, spec.factory, spec.options) == ("toy-pd", "toy_pkg:make", (("gain", 0.25),))
    r = jaxquad("simulate", "--controller", "toy-pd", "--steps", "10", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["controller"] == "toy-pd"


def test_simulate_takes_a_factory_from_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "toy.py").write_text(TOY)
    monkeypatch.chdir(tmp_path)
    r = jaxquad(
        "simulate", "--controller", "toy:make", "--scenario", "hover-disturbance", "--steps", "10", "--json"
    )
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["controller"] == "toy:make" and not out["diverged"]
    r = jaxquad("simulate", "--controller", "toy:nope")
    assert r.exit_code == 2 and r.stderr.startswith("Error: --controller: module 'toy'")


# -- run folders ------------------------------------------------------------------------------


def test_a_run_folder_of_a_user_study_resumes_and_reports_from_elsewhere(tmp_path, monkeypatch):
    study_dir = tmp_path / "study"
    study_dir.mkdir()
    path = write(study_dir)
    out = tmp_path / "run"
    run_sweep(path, out=out, progress=False)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    r = jaxquad("resume", out, "--no-progress", "--no-report")
    assert r.exit_code == 0, r.stderr
    # Changing the controller's code changes what the folder computes: it refuses to resume.
    shutil.copy(path, elsewhere / "copy.toml")
    (study_dir / "toy.py").write_text(TOY.replace("0.1 * x", "0.2 * x"))
    r = jaxquad("resume", out, "--no-progress", "--no-report")
    assert r.exit_code == 2 and "study_sha256" in r.stderr, r.stderr
