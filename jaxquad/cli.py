"""The ``jaxquad`` command line. Thin: parse options, call one library function, print.

Its length is the commands' declared options (each flag with its help text), one function per
command; the logic is the library's.

The library names its keywords in errors (``samples: must be >= 1``); :func:`_run` maps them to
this command's flags (``--samples``) and exits with code 2, as it does for a file that cannot be
written (a full disk, a read-only folder, a name too long), naming it. Ctrl-C exits with code 130 and
one line. Each command imports the library when it runs: JAX, matplotlib and pandas take seconds to
import, which ``jaxquad --help`` and ``--version`` should not pay (the choices its options offer
come from :mod:`jaxquad.choices`, which imports nothing).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import functools
import inspect
import json
import math
import re
import shlex
import signal
import sys
import warnings
from enum import Enum, StrEnum
from pathlib import Path
from typing import Annotated, get_args, get_origin, get_type_hints

import typer

from jaxquad.choices import (
    CONSTRAINTS,
    CONTROLLER_NAMES,
    DISTURBANCE_STEPS,
    FAILURE_METHODS,
    HORIZON_UPDATES,
    INPUT_WEIGHTS,
    LIMITS,
    PLANT_PRESETS,
    PREVIOUS_INPUTS,
    SCENARIOS,
)
from jaxquad.search.options import TuneOptions

# Help texts: Typer shows them through rich, which reads "[cluster]" as markup and keeps a
# docstring's line breaks, so a paragraph broke mid-sentence at any width. Every command (and the
# group) is built by these classes: each docstring paragraph becomes one line (rich wraps it to the
# terminal), list items stay lines, every help text is escaped, and an option with choices gets a
# short metavar (long ones wrapped mid-word) and a help that names the choices.


def _reflow(doc: str) -> str:
    """One line per paragraph of a docstring and per item of a list ("- "); rich markup escaped."""
    from rich.markup import escape

    paragraphs = []
    for para in inspect.cleandoc(doc).split("\n\n"):
        items: list[str] = []
        for line in para.splitlines():
            if line.lstrip().startswith(("- ", "* ")) or not items:
                items.append(line.strip())
            else:
                items[-1] += " " + line.strip()
        paragraphs.append("\n".join(escape(i) for i in items))
    return "\n\n".join(paragraphs)


def _tidy(command) -> None:
    from rich.markup import escape

    command.help = _reflow(command.help or "")
    for p in command.params:
        text = getattr(p, "help", None) or ""
        desc = getattr(p, "type_descriptor", None)  # Typer's own record of the annotation
        choices = [getattr(c, "value", c) for c in desc.choices or ()] if desc and desc.is_choice else None
        if choices and p.metavar is None:
            p.metavar = f"<{p.name.replace('_', '-')}>"
            if not all(str(c) in text for c in choices):
                text = f"{text} One of: {', '.join(map(str, choices))}.".strip()
        if text:
            p.help = escape(text)


class _Command(typer.core.TyperCommand):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _tidy(self)

    def invoke(self, ctx):
        """Run the command (its options parsed, so never for ``--help``): the compilation cache on
        first, and Ctrl-C anywhere in it, its imports included, as one line and exit code 130."""
        try:
            from jaxquad.sweep.runtime import use_compilation_cache

            use_compilation_cache()
            return super().invoke(ctx)
        except KeyboardInterrupt:
            _fail("interrupted", 130)


class _Group(typer.core.TyperGroup):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        _tidy(self)


app = typer.Typer(
    help="JAX-vectorised robustness studies for quadrotor attitude control (DO-AFMPC and baselines).",
    no_args_is_help=True,
    add_completion=False,
    cls=_Group,
    context_settings={"help_option_names": ["-h", "--help"]},
)

ScenarioName = Enum("ScenarioName", {n.replace("-", "_"): n for n in SCENARIOS}, type=str)
LimitsName = Enum("LimitsName", {n.replace("-", "_"): n for n in LIMITS}, type=str)


def _choices(name: str, values: tuple[str, ...]):
    return Enum(name, {v.replace("-", "_"): v for v in values}, type=str)


HorizonUpdate = _choices("HorizonUpdate", HORIZON_UPDATES)
InputWeight = _choices("InputWeight", INPUT_WEIGHTS)
Constraints = _choices("Constraints", CONSTRAINTS)
PreviousInput = _choices("PreviousInput", PREVIOUS_INPUTS)
DisturbanceStep = _choices("DisturbanceStep", DISTURBANCE_STEPS)
FailureMethod = _choices("FailureMethod", FAILURE_METHODS)


class Precision(StrEnum):
    float64 = "float64"
    float32 = "float32"


PLOT_FORMATS = ("png", "pdf", "svg")


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"jaxquad {version('jaxquad')}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="Print jaxquad's version and exit."),
    ] = False,
) -> None:
    """Run `jaxquad COMMAND --help` for each command's options.

    Compiled programs are kept in ~/.cache/jaxquad/xla (JAX_COMPILATION_CACHE_DIR to move it,
    JAXQUAD_COMPILE_CACHE=0 to turn it off), so a second run skips compilation."""


def _show_warning(default, plain, message, category, *args, **kwargs) -> None:
    """A run folder's warnings (a chunk being redone) as one plain line; others as Python prints them."""
    if issubclass(category, plain):
        print(f"Warning: {message}", file=sys.stderr)
    else:
        default(message, category, *args, **kwargs)


#: A keyword of a function a command calls on its behalf, and the command's option that gives it
#: (the report after ``sweep`` or ``tune`` is about the folder their ``--out`` named).
_ALIASES = {"run_dir": "out"}


def _flag(ctx: typer.Context, key: str) -> str:
    """The command's flag (or argument) for a library keyword; the key itself when it has none."""
    params = {p.name: p for p in ctx.command.params}
    p = params.get(key) or params.get(_ALIASES.get(key, ""))
    if p is None:
        return key
    return p.opts[0] if p.param_type_name == "option" else (p.metavar or p.name.upper())


def _fail(message: str, code: int = 2):
    typer.echo(f"Error: {message}", err=True)
    raise typer.Exit(code)


def _run(ctx: typer.Context, fn, *args, hint=None, **kwargs):
    """``fn(*args, **kwargs)``; a bad study or option (StudyError, naming its key) exits with code 2,
    the key shown as the command's flag, and so does a file that cannot be written (:func:`_os_error`,
    followed by ``hint(error)`` when given); a run folder's warnings print as plain lines while it
    runs."""
    from jaxquad.errors import StudyWarning
    from jaxquad.study.errors import OptionError, StudyError
    from jaxquad.sweep.storage import RunFolderWarning

    try:
        with warnings.catch_warnings():  # restores Python's printer and filters afterwards
            # A run folder's warning is what the command says it does (a chunk recomputed): printed,
            # every time, whatever filter the caller set.
            warnings.simplefilter("always", RunFolderWarning)
            warnings.simplefilter("always", StudyWarning)
            plain = (RunFolderWarning, StudyWarning)
            warnings.showwarning = functools.partial(_show_warning, warnings.showwarning, plain)
            return fn(*args, **kwargs)
    except StudyError as e:  # an OptionError names a keyword, any other a key of the study file
        key = _flag(ctx, e.key) if isinstance(e, OptionError) else e.key
        _fail(f"{key}: {e.message}" if key else e.message)
    except OSError as e:
        _fail(_os_error(ctx, e) + (hint(e) if hint else ""))
    except SystemExit as e:  # typer's own exit is not one: this is a user's module, factory or signal
        _fail(
            f"user code called sys.exit({e.code!r}) (a controller factory, signal or module the study "
            "or --controller names); raise an exception there instead to report a problem",
            1,
        )


#: Why a name a file system refuses is refused, and what it takes.
_TOO_LONG = "a file or folder name may be at most 255 bytes, a path at most 4096"


def _os_error(ctx: typer.Context, e: OSError) -> str:
    """An OSError as one line: the command's flag or argument whose path holds the file, the file, and
    what went wrong, a full disk said in words."""
    path = e.filename
    flag = ""
    if path is not None:
        for name, value in ctx.params.items():
            if isinstance(value, Path) and (Path(path) == value or value in Path(path).parents):
                flag = f"{_flag(ctx, name)}: "
                break
    where = f"{str(path)!r}: " if path is not None else ""
    if e.errno == errno.ENOSPC:
        return f"{flag}the disk is full: cannot write {str(path or 'a file')!r} ({e.strerror})"
    if e.errno == errno.ENAMETOOLONG:
        return f"{flag}{where}name too long ({_TOO_LONG})"
    return f"{flag}{where}{e.strerror or type(e).__name__}"


def _names(values: list[str] | None) -> list[str] | None:
    """A list option's names: each given value split at commas (``--controllers afmpc,do-afmpc`` is
    ``--controllers afmpc --controllers do-afmpc``)."""
    if not values:
        return values
    return [n.strip() for v in values for n in v.split(",") if n.strip()]


def _bad(param: str, message: str) -> typer.BadParameter:
    return typer.BadParameter(message, param_hint=param)


@app.command(cls=_Command)
def simulate(
    ctx: typer.Context,
    controller: Annotated[
        str,
        typer.Option(
            help=f"Controller under test: {', '.join(CONTROLLER_NAMES)}, an installed entry point of "
            "jaxquad.controllers, or your factory as module:function (from the current folder, then "
            "sys.path; docs/controllers.md)."
        ),
    ] = "do-afmpc",
    scenario: Annotated[
        ScenarioName, typer.Option(help="tracking: Section 6.1 references; hover-disturbance: Section 6.2.")
    ] = "tracking",
    inertia_scale: Annotated[
        float,
        typer.Option(help="Scale of the plant's true inertias (the controller keeps the nominal model)."),
    ] = 1.0,
    disturbance: Annotated[
        float | None,
        typer.Option(
            help="Torque disturbance amplitude, N m (0.0318 Hz sine on all axes). "
            "Default: 0 for tracking, 0.1 for hover-disturbance."
        ),
    ] = None,
    steps: Annotated[int, typer.Option(help="Number of control samples.")] = 150,
    dt: Annotated[
        float,
        typer.Option(help="Sample time, s; the built-in controllers are designed for it (docs/airframe.md)."),
    ] = 0.2,
    plant: Annotated[
        str,
        typer.Option(
            help=f"The airframe: a preset ({', '.join(PLANT_PRESETS)}) or a TOML file with a [plant] table, "
            "e.g. a study file; the built-in controllers are designed for its nominal description."
        ),
    ] = "paper",
    limits: Annotated[
        LimitsName,
        typer.Option(
            help="Input limits: the airframe's own (the paper preset: Section 6's numbers), or derived from "
            "the rotor speeds (X or plus frame)."
        ),
    ] = "paper",
    precision: Annotated[Precision, typer.Option(help="Floating-point precision.")] = "float64",
    as_json: Annotated[bool, typer.Option("--json", help="Print the metrics as one JSON object.")] = False,
    plot: Annotated[
        Path | None,
        typer.Option(
            help="Write a figure of angles vs references and inputs vs limits (.png, .pdf or .svg)."
        ),
    ] = None,
    horizon_update: Annotated[
        HorizonUpdate | None,
        typer.Option(
            help="Reading (MPC family): adapt Np from e(k) before solving step k's QP, or solve with the "
            "current Np and adapt after. Default: before-solve.",
            show_default=False,
        ),
    ] = None,
    input_weight: Annotated[
        InputWeight | None,
        typer.Option(
            help="Reading (MPC family): W penalises the feedback u_c or the applied u = u_c + u_d. "
            "Default: feedback.",
            show_default=False,
        ),
    ] = None,
    constraints: Annotated[
        Constraints | None,
        typer.Option(
            help="Reading (MPC family): the QP's limits on the applied u = u_c + u_d, or on u_c alone. "
            "Default: applied.",
            show_default=False,
        ),
    ] = None,
    previous_input: Annotated[
        PreviousInput | None,
        typer.Option(
            help="Reading: u(-1) = 0 (the first move rate-limited from rest), or none (amplitude limit "
            "only). Default: zero.",
            show_default=False,
        ),
    ] = None,
    disturbance_step: Annotated[
        DisturbanceStep,
        typer.Option(help="Reading: the disturbance evaluated at every RK4 stage, or held over each sample."),
    ] = "continuous",
    run: Annotated[
        Path | None,
        typer.Option(
            help="Run one sample of this run folder again (its study, parameters and precision), with "
            "--sample and optionally --controller (default: the run's first).",
            show_default=False,
        ),
    ] = None,
    sample: Annotated[
        int | None, typer.Option(help="The sample of --run to run again.", show_default=False)
    ] = None,
) -> None:
    """Simulate one closed loop with the paper's defaults and print its metrics.

    The reading options choose between the paper's open readings (docs/paper-notes.md); their
    defaults are jaxquad's. With --run DIR --sample N it runs sample N of a run folder again instead."""
    if run is not None or sample is not None:
        _simulate_sample(ctx, run, sample, as_json, plot)
        return
    if not (math.isfinite(inertia_scale) and inertia_scale > 0):
        raise _bad("--inertia-scale", f"must be a finite number > 0, got {inertia_scale}")
    if disturbance is not None and not math.isfinite(disturbance):
        raise _bad("--disturbance", f"must be a finite amplitude in N m, got {disturbance}")
    if not 1 <= steps <= 100_000:
        raise _bad("--steps", f"must be an integer in 1..100000, got {steps}")
    _check_plot(plot)

    from jaxquad.sweep.runtime import use_sequential_schedule
    from jaxquad.sweep.single import run_single

    use_sequential_schedule()  # one loop: before JAX's first operation
    given = {
        "horizon_update": horizon_update,
        "input_weight": input_weight,
        "constraints": constraints,
        "previous_input": previous_input,
    }
    result = _run(
        ctx,
        run_single,
        controller=controller,
        scenario=ScenarioName(scenario).value,
        inertia_scale=inertia_scale,
        disturbance=disturbance,
        steps=steps,
        dt=dt,
        limits=LimitsName(limits).value,
        plant=plant,
        precision=Precision(precision).value,
        readings={k: v.value for k, v in given.items() if v is not None},
        disturbance_step=DisturbanceStep(disturbance_step).value,
    )
    _print_single(result, as_json, plot)


def _check_plot(plot: Path | None) -> None:
    """``--plot``: a file of a known format in a folder that exists."""
    if plot is None:
        return
    fmt = plot.suffix.lstrip(".").lower()
    if fmt not in PLOT_FORMATS:
        raise _bad("--plot", f"file must end in one of .{', .'.join(PLOT_FORMATS)}; got {str(plot)!r}")
    if plot.is_dir():
        raise _bad("--plot", f"{str(plot)!r} is a folder; give a file name, e.g. {str(plot / 'loop.png')!r}")
    if not plot.parent.is_dir():
        raise _bad("--plot", f"folder {str(plot.parent)!r} does not exist")


def _print_single(result, as_json: bool, plot: Path | None) -> None:
    """A single loop's metrics on stdout (a table, or one JSON object) and its figure in ``plot``."""
    from jaxquad.report.figures import save_figure_atomically, trajectory_figure

    if plot is not None:
        try:
            save_figure_atomically(
                trajectory_figure(result.trajectory, result.limits, title=result.title), plot
            )
        except OSError as e:
            _fail(f"--plot: cannot write {str(plot)!r} ({e.strerror})")
    typer.echo(json.dumps(result.summary) if as_json else result.table())


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether option ``name`` was given on the command line (by the source's name: typer's own
    click is not ``click``, whose enum would never compare equal)."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name == "COMMANDLINE"


#: What a rerun of a run folder's sample takes from the command line; the loop's other options are
#: the run's own.
_RERUN_OPTIONS = ("controller", "as_json", "plot", "run", "sample")


def _simulate_sample(ctx: typer.Context, run: Path | None, sample: int | None, as_json: bool, plot) -> None:
    """``simulate --run DIR --sample N``: one sample of a run folder again (jaxquad.sweep.rerun)."""
    if run is None or sample is None:
        missing = "--run" if run is None else "--sample"
        raise _bad(missing, "--run DIR and --sample N go together (the sample of that run folder)")
    given = [p.opts[0] for p in ctx.command.params if p.name not in _RERUN_OPTIONS and _given(ctx, p.name)]
    if given:
        raise _bad(given[0], "is the run's own with --run (its study decides the loop); leave it out")
    _check_plot(plot)
    from jaxquad.sweep.rerun import rerun_sample
    from jaxquad.sweep.runtime import use_sequential_schedule

    use_sequential_schedule()
    chosen = _given(ctx, "controller")
    result = _run(ctx, rerun_sample, run, sample, controller=ctx.params["controller"] if chosen else None)
    _print_single(result, as_json, plot)


@app.command(cls=_Command)
def sweep(
    ctx: typer.Context,
    study: Annotated[
        Path, typer.Argument(help="Study file (TOML), e.g. studies/paper-inertia.toml.", show_default=False)
    ],
    samples: Annotated[int | None, typer.Option(help="Override the study's sampler.samples.")] = None,
    seed: Annotated[int | None, typer.Option(help="Override the study's sampler.seed.")] = None,
    out: Annotated[Path | None, typer.Option(help="Run folder. Default: runs/<study name>.")] = None,
    chunk_size: Annotated[
        int | None,
        typer.Option(
            help="Samples per compiled batch: bounds memory; results do not depend on it. Padded to "
            "whole blocks of --lanes. Default: 1024, or --lanes if more.",
            show_default=False,
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            help="Continue the sweep in --out: options not given are the run folder's, given ones must "
            "equal them; finished chunks are verified and kept (see also: jaxquad resume DIR)."
        ),
    ] = False,
    controllers: Annotated[
        list[str] | None,
        typer.Option(
            "--controllers",
            help="Run only these of the study's controllers: repeat the option, or separate names by commas.",
        ),
    ] = None,
    save_traces: Annotated[
        int | None,
        typer.Option(
            help="Keep the time series of the N worst samples per controller in traces.parquet. Default: 0.",
            show_default=False,
        ),
    ] = None,
    devices: Annotated[
        int | None,
        typer.Option(
            help="Devices each chunk is sharded over. Default: all; on CPU, one per core (XLA host "
            "devices). Results do not depend on it.",
            show_default=False,
        ),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            help="Run the chunks on a dask.distributed cluster, e.g. tcp://127.0.0.1:8786 (needs "
            "jaxquad[cluster]). Chunks are stored here as they finish; results equal a local run.",
            show_default=False,
        ),
    ] = None,
    lanes: Annotated[
        int | None,
        typer.Option(
            help="Samples per vmapped block. Default: 64, which suits CPUs; a GPU wants thousands (e.g. "
            "4096, with --chunk-size a multiple of it). Another width rounds differently: metrics move by "
            "ulps, or more on samples where that flips a horizon switch or QP active set.",
            show_default=False,
        ),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar (on standard error).")] = True,
    report: Annotated[
        bool, typer.Option(help="Write OUT/report.html, report.pdf and figures/ at the end (jaxquad report).")
    ] = True,
    readings: Annotated[
        bool,
        typer.Option(help="Run the study's [readings] at the end when it enables them (jaxquad readings)."),
    ] = True,
) -> None:
    """Run a Monte Carlo study: every sample through every controller, vmapped and chunked.

    Writes OUT/results.parquet (one row per controller and sample: the sampled parameters, every
    metric, the divergence flag, QP residuals and the stability certificate), OUT/summary.csv,
    OUT/manifest.json and the study file, then prints a summary table. Ctrl-C or kill loses no
    finished chunk: continue with jaxquad resume OUT. A bad study file exits with code 2 and writes
    nothing.
    """
    from jaxquad.sweep.engine import run_sweep
    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()  # before JAX's first operation
    options = dict(
        samples=samples,
        seed=seed,
        out=out,
        chunk_size=chunk_size,
        resume=resume,
        controllers=_names(controllers),
        save_traces=save_traces,
        devices=devices,
        scheduler=scheduler,
        lanes=lanes,
        progress=progress,
    )
    with _report_helper(report) as helper:
        folder = functools.partial(_sweep_folder, study, out)
        run = _sweep_or_exit(ctx, folder, run_sweep, study, **options)
        _finish_sweep(ctx, run, report, readings, devices, progress, helper)


@app.command("resume", cls=_Command)
def resume_command(
    ctx: typer.Context,
    run_dir: Annotated[
        Path,
        typer.Argument(metavar="DIR", help="A run folder of jaxquad sweep (its --out).", show_default=False),
    ],
    devices: Annotated[
        int | None,
        typer.Option(
            help="Devices each chunk is sharded over. Default: all (one per CPU core).", show_default=False
        ),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(help="Run the remaining chunks on this dask.distributed cluster.", show_default=False),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar (on standard error).")] = True,
    report: Annotated[bool, typer.Option(help="Write the report at the end.")] = True,
    readings: Annotated[
        bool, typer.Option(help="Run the study's [readings] at the end when it enables them.")
    ] = True,
) -> None:
    """Continue an interrupted sweep, or failure run, with the study and settings it was started with.

    Every stored chunk is verified against the checksum the manifest recorded: a missing, truncated,
    corrupt or misplaced chunk is recomputed (and said so); the results then equal an uninterrupted
    run's, bit for bit. A failure run (jaxquad failure) replays its stored closed loops and runs only
    the rest. A folder that another run is using is refused. Exits with code 2 if DIR holds neither.
    """
    from jaxquad.sweep.engine import resume_sweep
    from jaxquad.sweep.runtime import use_cpu_devices
    from jaxquad.sweep.storage import is_failure_run

    use_cpu_devices()
    if is_failure_run(run_dir):
        from jaxquad.search.failure import resume_failure

        if _given(ctx, "scheduler") or _given(ctx, "devices"):
            flag = "--scheduler" if _given(ctx, "scheduler") else "--devices"
            raise _bad(flag, "applies to a sweep; a failure run uses this process's devices")
        r = _sweep_or_exit(ctx, lambda: run_dir, resume_failure, run_dir, progress=progress)
        _print_failure(ctx, r, report)
        return
    with _report_helper(report) as helper:
        options = dict(devices=devices, scheduler=scheduler, progress=progress)
        run = _sweep_or_exit(ctx, lambda: run_dir, resume_sweep, run_dir, **options)
        _finish_sweep(ctx, run, report, readings, devices, progress, helper)


def _sweep_folder(study: Path, out: Path | None) -> Path | None:
    """The run folder ``jaxquad sweep`` writes in: ``--out``, else ``run_sweep``'s default for the
    study's name; None when the study file does not say."""
    if out is not None:
        return out
    import tomllib

    from jaxquad.study.errors import StudyError
    from jaxquad.study.parse import read_study_text
    from jaxquad.sweep.storage import default_out

    try:
        name = tomllib.loads(read_study_text(study)).get("name", study.stem)
    except (StudyError, tomllib.TOMLDecodeError, RecursionError):
        return None
    return default_out(name) if isinstance(name, str) else None


def _sweep_or_exit(ctx: typer.Context, folder, fn, *args, again_with: str = "resume", **kwargs):
    """``_run(ctx, fn, ...)`` for a command that stores chunks in the run folder ``folder()``: Ctrl-C
    (code 130) and a file that cannot be written (code 2) say how to continue (``jaxquad
    {again_with} FOLDER``); a cluster's failure exits with code 1."""
    from jaxquad.errors import ClusterError
    from jaxquad.sweep.storage import MANIFEST

    def again(first: str = "") -> str:
        where = folder()
        try:
            started = where is not None and (where / MANIFEST).is_file()
        except OSError:  # e.g. a name too long to look up
            started = False
        if not started:
            return "the sweep had not started: nothing to continue"
        command = f"jaxquad {again_with} {shlex.quote(str(where))}"
        return f"finished chunks are kept; {first}continue with {command}"

    def hint(e: OSError) -> str:
        return "; " + again("free some space, then " if e.errno == errno.ENOSPC else "")

    try:
        return _run(ctx, fn, *args, hint=hint, **kwargs)
    except KeyboardInterrupt:
        _fail(f"interrupted: {again()}", 130)
    except ClusterError as e:
        _fail(f"{_flag(ctx, e.key)}: {e.message}", 1)


@contextlib.contextmanager
def _report_helper(report: bool):
    """The report's helper process (None: no report, or no second CPU), closed on the way out. A sweep
    starts it first: it imports the report's libraries while the sweep compiles on one core."""
    helper = None
    if report:  # (a sweep without its report imports none of the report's libraries)
        from jaxquad.report import report_helper

        helper = report_helper()
    with helper if helper is not None else contextlib.nullcontext():
        yield helper


def _finish_sweep(
    ctx: typer.Context, run, report: bool, readings: bool, devices, progress: bool, helper=None
) -> None:
    """The summary table of the finished ``run``, then the study's readings (when it enables them) and
    the report."""
    from jaxquad.analysis.summary import summarise, table
    from jaxquad.sweep.reading_runs import enabled, run_readings

    typer.echo(table(summarise(run.results)))
    out = run.path
    typer.echo(f"results: {out}")
    if readings and enabled(out):
        runs = _sweep_or_exit(
            ctx, lambda: out, run_readings, out, devices=devices, progress=progress, again_with="readings"
        )
        typer.echo(f"readings: {len(runs)} run(s) in {out / 'readings'}")
    if report:
        _write_report(ctx, out, after_sweep=True, helper=helper)


def _write_report(ctx: typer.Context, run_dir: Path, *, after_sweep: bool = False, helper=None) -> None:
    from jaxquad.report import build_report

    # The sweep's results are complete on disk whatever happens to its report: say so.
    again = f"; write it with jaxquad report {shlex.quote(str(run_dir))}"
    if after_sweep:
        again = f"; the results in {run_dir} are complete{again}"
    on_file_error = again if after_sweep else ""
    try:
        # The sweep's helper, or one of the report's own.
        with _report_helper(True) if helper is None else contextlib.nullcontext(helper) as helper:
            paths = _run(ctx, build_report, run_dir, helper=helper, hint=lambda e: on_file_error)
    except KeyboardInterrupt:
        _fail(f"interrupted: the report was not written (a previous one is left as it was){again}", 130)
    except Exception as e:
        if not after_sweep or isinstance(e, typer.Exit):
            raise
        # The sweep's results are complete on disk: say so rather than lose them in a traceback.
        _fail(
            f"the report failed ({type(e).__name__}: {e}); the results in {run_dir} are complete; "
            f"rerun `jaxquad report {run_dir}`",
            1,
        )
    typer.echo(f"report: {paths['html']}" + (f" and {paths['pdf']}" if "pdf" in paths else " (no PDF)"))


@app.command("readings", cls=_Command)
def readings_command(
    ctx: typer.Context,
    run_dir: Annotated[
        Path,
        typer.Argument(
            metavar="DIR", help="A finished run folder of jaxquad sweep (its --out).", show_default=False
        ),
    ],
    samples: Annotated[
        int | None,
        typer.Option(
            help="Run the first N samples. Default: the study's [readings] samples, else 256.",
            show_default=False,
        ),
    ] = None,
    names: Annotated[
        list[str] | None,
        typer.Option(
            "--reading",
            help="Only these readings: repeat the option, or separate names by commas. Default: all.",
            show_default=False,
        ),
    ] = None,
    devices: Annotated[
        int | None,
        typer.Option(
            help="Devices each chunk is sharded over. Default: all (one per CPU core).", show_default=False
        ),
    ] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar (on standard error).")] = True,
    report: Annotated[bool, typer.Option(help="Write the report at the end.")] = True,
) -> None:
    """Run a finished sweep again under each of the paper's alternative readings, one at a time.

    Each reading (horizon update order, input weight, constraints, u(-1), disturbance within a
    sample, torque limit; docs/paper-notes.md) runs on the study's first samples for the controllers
    it can change, into DIR/readings/; the report then shows each reading's paired change of the key
    metrics and every paper claim whose verdict it flips ("Which readings move the result").
    """
    from jaxquad.sweep.reading_runs import run_readings
    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()
    given = tuple(_names(names)) if names else None
    runs = _sweep_or_exit(
        ctx,
        lambda: run_dir,
        run_readings,
        run_dir,
        samples=samples,
        names=given,
        devices=devices,
        progress=progress,
        again_with="readings",
    )
    for r in runs:
        typer.echo(f"{r.reading}: {', '.join(r.controllers)} on {r.samples} samples -> {run_dir / r.folder}")
    if report:
        _write_report(ctx, run_dir)


@app.command("report", cls=_Command)
def report_command(
    ctx: typer.Context,
    run_dir: Annotated[
        Path,
        typer.Argument(
            metavar="DIR",
            help="A finished run folder of jaxquad sweep or jaxquad failure (its --out).",
            show_default=False,
        ),
    ],
) -> None:
    """Write DIR/report.html (self-contained), report.pdf and figures/*.png from a run folder.

    The report holds the study and its provenance, per-controller statistics with CIs, distributions,
    the paired comparison, sensitivity, convergence, traces, failures, timing and, for the paper's
    studies, the paper's figures beside ours with a verdict on each claim. A failure run's report holds
    its estimate, subset levels or design points, and where failure lies. The run folder is verified
    first (every recorded checksum, one row per controller and sample). Exits with code 2 if DIR is
    not a finished, intact run folder.
    """
    _write_report(ctx, run_dir)


def _with_options(options: type):
    """A command's ``**options`` as one option per field of the dataclass ``options``: its default, its
    help (``metadata["help"]``) and choices (``metadata["choices"]``), a tuple field repeatable. They
    come after the command's arguments and before its own keyword-only options; the command gets the
    values as the library takes them from :func:`_option_values`."""

    def decorate(command):
        hints = get_type_hints(options)
        fields = []
        for f in dataclasses.fields(options):
            kind = hints[f.name]
            if "choices" in f.metadata:
                kind = _choices(f.name.title(), f.metadata["choices"])
            for arg in get_args(kind):
                if get_origin(arg) is tuple:
                    kind = list[get_args(arg)[0]] | None
            option = typer.Option(help=f.metadata["help"])
            fields.append(
                inspect.Parameter(
                    f.name,
                    inspect.Parameter.KEYWORD_ONLY,
                    default=f.default,
                    annotation=Annotated[kind, option],
                )
            )
        own = inspect.signature(command).parameters.values()
        positional = [p for p in own if p.kind is p.POSITIONAL_OR_KEYWORD]
        keyword = [p for p in own if p.kind is p.KEYWORD_ONLY]
        command.__signature__ = inspect.Signature([*positional, *fields, *keyword])
        return command

    return decorate


def _option_values(values: dict) -> dict:
    """The options of :func:`_with_options` as the library takes them: a choice as its name, a list
    option's values split at commas (:func:`_names`)."""
    return {
        k: v.value if isinstance(v, Enum) else _names(v) if isinstance(v, list) else v
        for k, v in values.items()
    }


@app.command(cls=_Command)
@_with_options(TuneOptions)
def tune(
    ctx: typer.Context,
    study: Annotated[Path, typer.Argument(help="Study file (TOML): its plants, scenario, controllers.")],
    *,
    report: Annotated[bool, typer.Option(help="Write the held-out sweep's report (OUT/heldout/).")] = True,
    **options,
) -> None:
    """Tune controller gains by gradient descent through the closed loop, judged on held-out plants.

    Adam on a training batch of the study's sampled plants; the gradient of the objective comes from
    jax.grad through the vmapped closed loop (the QP differentiated implicitly). Writes OUT/tuned.toml
    (the tuned controller as a study table), OUT/tuned-study.toml (the study plus that controller,
    named <study>-tuned), OUT/curve.csv and learning-curve.png, OUT/heldout/ (a sweep of the original
    and the tuned controller on new plants, with its report) and OUT/summary.json. Bad options exit
    with code 2. A step whose objective or gradient is not finite stops the descent, with a warning;
    where the study's own gains give one (no step can be taken), it exits with code 1, writing nothing.
    """
    from jaxquad.errors import TuningError
    from jaxquad.search.tune import run_tune
    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()
    options = _option_values(options)
    try:
        result = _run(ctx, run_tune, study, **options)
    except TuningError as e:
        _fail(_option_flags(ctx, str(e), ("gradient_window", "params")), 1)
    stop = result.nonfinite
    if stop is not None:
        typer.echo(
            f"Warning: tuning stopped at step {stop.step} of {stop.steps}: {stop.cause}; that step was not "
            f"taken and the {stop.not_taken} left count as non-finite (each would repeat it from the same "
            f"gains); the tuned gains are step {result.best_step}'s, the lowest finite J up to it",
            err=True,
        )
    typer.echo(f"tuned {result.controller} -> {result.tuned_name}")
    for p in result.before:
        typer.echo(f"  {p}: {_fmt(result.before[p])} -> {_fmt(result.after[p])}")
    before, after = result.heldout_objective_before, result.heldout_objective_after
    typer.echo(f"held-out {options['objective']} J: {before:.6g} -> {after:.6g} rad^2 ({_change(result)})")
    typer.echo(f"output: {result.out}")
    if report:
        _write_report(ctx, result.out / "heldout", after_sweep=True)


#: The ``--controller`` of the searches (worst case, failure): one of the study's, or a user factory.
NamedController = Annotated[
    str | None,
    typer.Option(
        help="The study's controller, or a user factory module:function (added to the study). "
        "Default: do-afmpc, else the first."
    ),
]


@app.command("worst-case", cls=_Command)
def worst_case(
    ctx: typer.Context,
    study: Annotated[Path, typer.Argument(help="Study file (TOML): its uncertain parameters are the box.")],
    controller: NamedController = None,
    samples: Annotated[int | None, typer.Option(help="Monte Carlo samples. Default: the study's.")] = None,
    seed: Annotated[int | None, typer.Option(help="Design seed. Default: the study's.")] = None,
    starts: Annotated[int, typer.Option(help="Searches, started from the worst samples.")] = 4,
    steps: Annotated[int, typer.Option(help="Gradient-ascent steps per start.")] = 20,
    learning_rate: Annotated[float, typer.Option(help="Adam step in unit-box coordinates.")] = 0.05,
    gradient_window: Annotated[
        int, typer.Option(help="Truncated backpropagation window, samples (docs/model.md, Gradient health).")
    ] = 10,
    out: Annotated[Path | None, typer.Option(help="Output folder. Default: runs/<study>/worst-case.")] = None,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Search the study's uncertainty box for the plant and disturbance that one controller handles worst.

    A Monte Carlo over the study's design scores every sample by J (sum of squared per-axis RMSE); then
    projected gradient ascent (Adam, clipped to the box) runs from the worst samples that stayed within
    bounds, over the inertias, disturbance amplitude / frequency / phase and initial attitude the study
    samples. Prints the worst sampled case against the worst found and the closed loops each needed;
    writes OUT/cases.csv, curve.csv and summary.json. Bad options exit with code 2.
    """
    from jaxquad.search.worstcase import run_worst_case
    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()
    r = _run(
        ctx,
        run_worst_case,
        study,
        controller=controller,
        samples=samples,
        seed=seed,
        starts=starts,
        steps=steps,
        learning_rate=learning_rate,
        gradient_window=gradient_window,
        out=out,
        progress=progress,
    )
    sims = r.simulations
    typer.echo(
        f"{r.controller}: worst of {sims['monte_carlo']} sampled: J = {r.worst_sampled['cost']:.6g} rad^2"
    )
    typer.echo(
        f"worst found by {sims['search_gradient']} gradient evaluations: "
        f"J = {r.worst_found['cost']:.6g} rad^2 at "
        + ", ".join(f"{k} = {v:.6g}" for k, v in r.worst_found["params"].items())
    )
    typer.echo(f"output: {r.out}")


@app.command("failure", cls=_Command)
def failure(
    ctx: typer.Context,
    study: Annotated[
        Path, typer.Argument(help="Study file (TOML) with a [failure] table (docs/failure.md).")
    ],
    controller: NamedController = None,
    method: Annotated[
        FailureMethod,
        typer.Option(
            help="subset: subset simulation; importance: design points by gradients, FORM, importance "
            "sampling; mc: plain Monte Carlo with the exact interval."
        ),
    ] = "subset",
    target_cov: Annotated[float, typer.Option(help="Stop at this coefficient of variation.")] = 0.1,
    max_evaluations: Annotated[int, typer.Option(help="At most this many closed loops.")] = 100_000,
    samples: Annotated[
        int,
        typer.Option(help="Subset simulation's samples per level; importance sampling's draws; mc's batch."),
    ] = 2000,
    seed: Annotated[int | None, typer.Option(help="Seed. Default: the study's.")] = None,
    starts: Annotated[
        int, typer.Option(help="importance: design-point searches (the origin, then random starts).")
    ] = 16,
    max_iterations: Annotated[int, typer.Option(help="importance: HL-RF iterations per search.")] = 100,
    out: Annotated[
        Path | None, typer.Option(help="Run folder. Default: runs/<study>/failure-<controller>.")
    ] = None,
    progress: Annotated[bool, typer.Option(help="Print each level of subset simulation on stderr.")] = True,
    report: Annotated[
        bool, typer.Option(help="Write OUT/report.html, report.pdf and figures/ at the end (jaxquad report).")
    ] = True,
) -> None:
    """Estimate how rare the study's [failure] event is for one controller.

    Maps the study's uncertain parameters to the standard normal space and runs the closed loops in
    batches: subset simulation (the default), importance sampling around gradient-found design points,
    or plain Monte Carlo, to --target-cov or --max-evaluations. Prints the probability with its 95%
    interval, the CoV and the closed loops it took; writes OUT/failure.json, OUT/evaluations.parquet
    (every closed loop, rerun one with jaxquad simulate --run OUT --sample N) and the report. Ctrl-C or
    kill loses at most the loops since the last level: continue with jaxquad resume OUT. Bad options
    exit with code 2 and write nothing.
    """
    from jaxquad.search.failure import run_failure
    from jaxquad.sweep.runtime import use_cpu_devices

    use_cpu_devices()
    options = dict(
        controller=controller,
        method=FailureMethod(method).value,
        target_cov=target_cov,
        max_evaluations=max_evaluations,
        samples=samples,
        seed=seed,
        starts=starts,
        max_iterations=max_iterations,
        out=out,
        progress=progress,
    )
    folder = functools.partial(_failure_folder, study, out, controller)
    r = _sweep_or_exit(ctx, folder, run_failure, study, **options)
    _print_failure(ctx, r, report)


def _failure_folder(study: Path, out: Path | None, controller: str | None) -> Path | None:
    """The run folder ``jaxquad failure`` writes in (as :func:`_sweep_folder`, for a failure run)."""
    if out is not None:
        return out
    from jaxquad.errors import JaxquadError
    from jaxquad.search.failure import default_failure_folder

    try:
        return default_failure_folder(study, controller)
    except JaxquadError:  # a study or controller that did not validate: no run began
        return None


def _print_failure(ctx: typer.Context, r, report: bool) -> None:
    cov = f"{r.cov:.3g}" if math.isfinite(r.cov) else "inf"
    typer.echo(
        f"{r.controller}: P(failure) = {r.probability:.4g}, 95% [{r.ci_low:.3g}, {r.ci_high:.3g}], CoV {cov} "
        f"({r.method}, {r.evaluations} closed loops, {r.wall_s:.1f} s)"
    )
    for _, estimate in r.cells:
        for note in estimate.notes:
            typer.echo(f"Note: {note}", err=True)
    if report:
        _write_report(ctx, r.out, after_sweep=True)
    typer.echo(f"output: {r.out}")


def _option_flags(ctx: typer.Context, message: str, names: tuple[str, ...]) -> str:
    """``message`` with the options' keywords ``names`` (``gradient_window``) written as their flags."""
    return re.sub(rf"\b({'|'.join(names)})\b", lambda m: _flag(ctx, m[0]), message)


def _change(result) -> str:
    """The held-out change of a tuning, or why there is none to show."""
    before, after = result.heldout_objective_before, result.heldout_objective_after
    if not (math.isfinite(before) and math.isfinite(after)):
        return "not comparable: a held-out objective is not finite"
    if result.best_step == 0:
        return "unchanged: no step lowered the training objective, the tuned gains are the study's"
    if before == 0:
        return "no relative change: the objective before is 0"
    return f"{(after / before - 1) * 100:+.1f}%"


def _fmt(v) -> str:
    import numpy as np

    return np.array2string(np.atleast_1d(np.asarray(v)), precision=4, separator=", ")


def main() -> None:
    """The ``jaxquad`` command. Ctrl-C outside a command's own run (while Python imports what the
    command line needs, or prints help) exits as it does inside one: one line, code 130. SIGTERM (a
    batch scheduler's stop, ``kill``) stops the same way."""
    from jaxquad import _stop

    # SIGTERM stops as Ctrl-C does (finished chunks kept, the session marked interrupted); both are
    # noted as well as raised, so that one raised where Python swallows it is not lost (jaxquad._stop).
    signal.signal(signal.SIGTERM, _stop.request)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _stop.request)
    try:
        app()
    except KeyboardInterrupt:
        _stop.clear()
        print("Error: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
