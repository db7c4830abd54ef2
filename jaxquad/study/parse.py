"""Study files (TOML): read and validated eagerly, before anything is traced or written.

A study names the controllers under test, the scenario every closed loop runs, the uncertain
parameters with their distributions and the sampler. Every error is a :class:`StudyError` whose
message starts with the offending key (``uncertain.inertia_x.low: must be <= high (got 1.2 >
1.1)``). The format, key by key, is documented in docs/sweeps.md, "Study file format".
"""

from __future__ import annotations

import dataclasses
import math
import stat
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from jaxquad.choices import DISTURBANCE_STEPS, LIMITS
from jaxquad.params import PRESETS
from jaxquad.study.controllers import check_sampled_option, parse_controller
from jaxquad.study.errors import (
    OptionError,
    StudyError,
    boolean,
    check_keys,
    choice,
    integer,
    number,
    table,
    text,
    vector,
)
from jaxquad.study.failure import parse_failure
from jaxquad.study.nominal import nominal_value
from jaxquad.study.paper import parse_paper
from jaxquad.study.parameters import Parameter, lookup
from jaxquad.study.plant import MAX_INPUT_DELAY, parse_plant
from jaxquad.study.readings import parse_readings
from jaxquad.study.signals import check_signals, parse_signal
from jaxquad.study.spec import (
    DISTRIBUTIONS,
    MAX_SAMPLES,
    MAX_SEED,
    PRECISIONS,
    REFERENCES,
    SAMPLERS,
    ControllerSpec,
    Distribution,
    SamplerSpec,
    ScenarioSpec,
    StepSpec,
    Study,
    TimingSpec,
    check_name,
    check_saltelli,
)

#: A truncated normal whose std exceeds its width this many times is uniform to within 1e-12 in
#: density, and scipy's inverse CDF loses it to rounding (std = 1e20 puts every sample on the mean).
TRUNCNORMAL_MAX_STD_RATIO = 1e6
#: The references in seconds with a table of their own, ``[scenario.step]`` or ``[scenario.doublet]``,
#: and that table's keys.
STEP_KEYS = {"step": ("amplitude", "start"), "doublet": ("amplitude", "start", "duration")}
STEP_REFERENCES = tuple(STEP_KEYS)


def _parse_sampler(t: dict) -> SamplerSpec:
    check_keys("sampler", t, ("method", "samples", "seed", "scramble"))
    d = SamplerSpec()
    return SamplerSpec(
        method=choice("sampler.method", t.get("method", d.method), SAMPLERS),
        samples=integer("sampler.samples", t.get("samples", d.samples), 1, MAX_SAMPLES),
        seed=integer("sampler.seed", t.get("seed", d.seed), 0, MAX_SEED),
        scramble=boolean("sampler.scramble", t.get("scramble", d.scramble)),
    )


def _parse_scenario(t: dict, base: Path | None = None) -> ScenarioSpec:
    allowed = (
        "reference",
        "steps",
        "dt",
        "limits",
        "disturbance",
        "x0",
        "noise_std",
        "substeps",
        "attitude_bound",
        "disturbance_step",
        *STEP_REFERENCES,
    )
    check_keys("scenario", t, allowed)
    d = ScenarioSpec()
    reference, reference_signal = t.get("reference", d.reference), None
    if isinstance(reference, dict):  # a user reference: a CSV file or a function of time
        reference_signal = parse_signal("scenario.reference", reference, base, "rad")
        reference = "user"
    else:
        reference = choice("scenario.reference", reference, REFERENCES)
    dist = table("scenario.disturbance", t.get("disturbance", {}))
    disturbance_signal = None
    if "csv" in dist or "function" in dist:
        sine = [k for k in ("amplitude", "frequency_hz", "phase") if k in dist]
        if sine:
            raise StudyError(
                f"scenario.disturbance.{sine[0]}",
                "belongs to the built-in sine disturbance; a csv or function disturbance is scaled by "
                "[uncertain.disturbance_scale]",
            )
        disturbance_signal = parse_signal("scenario.disturbance", dist, base, "N m")
        dist = {"amplitude": 0.0}
    check_keys("scenario.disturbance", dist, ("amplitude", "frequency_hz", "phase", "csv", "function"))
    freq = number("scenario.disturbance.frequency_hz", dist.get("frequency_hz", d.disturbance_frequency_hz))
    if freq < 0:
        raise StudyError("scenario.disturbance.frequency_hz", f"must be >= 0, got {freq}")
    dt = number("scenario.dt", t.get("dt", d.dt))
    if dt <= 0:
        raise StudyError("scenario.dt", f"must be > 0 s, got {dt}")
    bound = number("scenario.attitude_bound", t.get("attitude_bound", d.attitude_bound))
    if not 0 < bound <= math.pi / 2:
        raise StudyError("scenario.attitude_bound", f"must be in (0, pi/2] rad, got {bound}")
    noise = vector("scenario.noise_std", t.get("noise_std", list(d.noise_std)), 6)
    if any(v < 0 for v in noise):
        raise StudyError("scenario.noise_std", f"must be >= 0, got {list(noise)}")
    steps = integer("scenario.steps", t.get("steps", d.steps), 1, 100_000)
    for name in STEP_REFERENCES:
        if name in t and name != reference:
            raise StudyError(
                f"scenario.{name}", f"belongs to reference = '{name}'; got reference = {reference!r}"
            )
    reference_step = None
    if reference in STEP_REFERENCES:
        reference_step = _parse_step(reference, t, end=steps * dt, bound=bound)
    return ScenarioSpec(
        reference=reference,
        steps=steps,
        dt=dt,
        limits=choice("scenario.limits", t.get("limits", d.limits), LIMITS),
        disturbance_amplitude=number(
            "scenario.disturbance.amplitude", dist.get("amplitude", d.disturbance_amplitude)
        ),
        disturbance_frequency_hz=freq,
        disturbance_phase=number("scenario.disturbance.phase", dist.get("phase", d.disturbance_phase)),
        x0=vector("scenario.x0", t.get("x0", list(d.x0)), 6),
        noise_std=noise,
        substeps=integer("scenario.substeps", t.get("substeps", d.substeps), 1, 1000),
        attitude_bound=bound,
        disturbance_step=choice(
            "scenario.disturbance_step", t.get("disturbance_step", d.disturbance_step), DISTURBANCE_STEPS
        ),
        reference_signal=reference_signal,
        disturbance_signal=disturbance_signal,
        reference_step=reference_step,
    )


def _parse_step(name: str, t: dict, *, end: float, bound: float) -> StepSpec:
    """``[scenario.step]`` or ``[scenario.doublet]``: amplitude (rad, one or per axis, within the
    attitude bound), start (s, in the run) and a doublet's duration (s, > 0)."""
    key = f"scenario.{name}"
    if name not in t:
        raise StudyError(key, f"reference = '{name}' needs a [{key}] table with {', '.join(STEP_KEYS[name])}")
    sub = table(key, t[name])
    check_keys(key, sub, STEP_KEYS[name])
    missing = [k for k in STEP_KEYS[name] if k not in sub]
    if missing:
        raise StudyError(f"{key}.{missing[0]}", f"is required ({', '.join(STEP_KEYS[name])})")
    amplitude = vector(f"{key}.amplitude", sub["amplitude"], 3)
    if any(abs(a) > bound for a in amplitude):
        raise StudyError(
            f"{key}.amplitude",
            f"must be within the attitude bound, |a| <= {bound:g} rad ([scenario] attitude_bound); "
            f"got {list(amplitude)}",
        )
    start = number(f"{key}.start", sub["start"])
    if not 0 <= start < end:
        raise StudyError(
            f"{key}.start", f"must be in [0, {end:g}) s, within the run (steps x dt); got {start:g}"
        )
    duration = None
    if name == "doublet":
        duration = number(f"{key}.duration", sub["duration"])
        if duration <= 0:
            raise StudyError(f"{key}.duration", f"must be > 0 s, got {duration:g}")
    return StepSpec(amplitude=amplitude, start=start, duration=duration)


_NEEDS = {
    "uniform": ("low", "high"),
    "loguniform": ("low", "high"),
    "normal": ("mean", "std"),
    "truncnormal": ("mean", "std", "low", "high"),
    "choice": ("values",),
    "grid": ("values",),
}


def _distribution_args(key: str, t: dict) -> tuple[str, bool, dict[str, Any]]:
    """(dist, relative, arguments) of ``[uncertain.NAME]``, each argument checked on its own."""
    if "dist" not in t:
        raise StudyError(f"{key}.dist", f"missing; must be one of {', '.join(DISTRIBUTIONS)}")
    dist = choice(f"{key}.dist", t["dist"], DISTRIBUTIONS)
    needs = _NEEDS[dist]
    check_keys(key, t, ("dist", "relative", *needs))
    for n in needs:
        if n not in t:
            raise StudyError(f"{key}.{n}", f"missing; dist = {dist!r} needs {', '.join(needs)}")
    args: dict[str, Any] = {}
    for n in needs:
        if n == "values":
            v = t[n]
            if not isinstance(v, list) or not v:
                raise StudyError(f"{key}.values", f"must be a non-empty list of numbers, got {v!r}")
            args[n] = tuple(number(f"{key}.values[{i}]", x) for i, x in enumerate(v))
        else:
            args[n] = number(f"{key}.{n}", t[n])
    if "low" in args and args["low"] > args["high"]:
        raise StudyError(f"{key}.low", f"must be <= high (got {args['low']} > {args['high']})")
    if "std" in args and args["std"] <= 0:
        raise StudyError(f"{key}.std", f"must be > 0, got {args['std']}")
    if dist == "loguniform" and args["low"] <= 0:
        raise StudyError(f"{key}.low", f"loguniform needs low > 0, got {args['low']}")
    if dist == "truncnormal":
        width = args["high"] - args["low"]
        if width == 0:
            raise StudyError(
                f"{key}.low", f"truncnormal needs low < high (got {args['low']} = {args['high']})"
            )
        if args["std"] > TRUNCNORMAL_MAX_STD_RATIO * width:
            raise StudyError(
                f"{key}.std",
                f"{args['std']:g} is over {TRUNCNORMAL_MAX_STD_RATIO:g} times the width high - low = "
                f"{width:g}: the distribution is uniform on [low, high] to rounding; use dist = 'uniform'",
            )
    return dist, boolean(f"{key}.relative", t.get("relative", False)), args


def _parse_distribution(key: str, t: dict, entry: Parameter, nominal: float | None) -> Distribution:
    """One ``[uncertain.NAME]`` whose support must stay where ``entry`` allows values."""
    dist, relative, args = _distribution_args(key, table(key, t))
    if relative and not nominal:
        raise StudyError(
            f"{key}.relative", "this parameter has no non-zero nominal value; give absolute values"
        )
    if entry.integer:
        _check_whole(key, dist, args)
    bounds = entry.bounds
    if bounds.bounded:
        if dist == "normal":
            raise StudyError(
                f"{key}.dist",
                f"a normal distribution is unbounded but this parameter must be {bounds.describe()}; "
                "use truncnormal",
            )
        ends = ("values",) if "values" in args else ("low", "high")
        for end in ends:
            for v in args[end] if end == "values" else (args[end],):
                value = v * nominal if relative else v
                if not bounds.contains(value):
                    absolute = f" (relative: {value:g} {entry.unit})" if relative else ""
                    raise StudyError(
                        f"{key}.{end}",
                        f"must be {bounds.describe()} ({entry.doc}"
                        f"{', in ' + entry.unit if entry.unit else ''}), got {v}{absolute}",
                    )
    return Distribution(dist=dist, relative=relative, **args)


def _check_whole(key: str, dist: str, args: dict) -> None:
    """A parameter that counts (the input delay in samples) takes whole numbers: a ``choice`` or
    ``grid`` of them, up to :data:`jaxquad.study.plant.MAX_INPUT_DELAY` (the loop's static queue)."""
    if dist not in ("choice", "grid"):
        raise StudyError(
            f"{key}.dist",
            f"takes whole numbers: use dist = 'choice' or 'grid' with integer values, not {dist!r}",
        )
    for i, v in enumerate(args["values"]):
        if v != int(v) or not 0 <= v <= MAX_INPUT_DELAY:
            raise StudyError(
                f"{key}.values[{i}]", f"must be a whole number of samples in 0..{MAX_INPUT_DELAY}, got {v:g}"
            )


def _parse_uncertain(t: dict, scenario: ScenarioSpec, controllers: dict[str, ControllerSpec]):
    uncertain = []
    for pname, dist in t.items():
        key = f"uncertain.{pname}"
        entry = lookup(key, pname, controllers)
        if "." in pname:
            check_sampled_option(key, controllers[pname.split(".", 1)[0]], entry.name)
        uncertain.append(
            (pname, _parse_distribution(key, dist, entry, nominal_value(pname, scenario, controllers)))
        )
    return tuple(sorted(uncertain))


def check_precision(key: str, v: Any, precision: str) -> None:
    """Every number in ``v`` (a study's value or table, keys below ``key``) survives the cast to the
    study's ``precision``: a non-zero value that would become 0 (below the smallest normal number,
    as XLA flushes subnormals to zero) or overflow to inf is a StudyError naming its key."""
    if isinstance(v, dict):
        for k, x in v.items():
            check_precision(f"{key}.{k}", x, precision)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            check_precision(f"{key}[{i}]", x, precision)
    elif isinstance(v, int | float) and not isinstance(v, bool) and v != 0 and math.isfinite(v):
        info = np.finfo(precision)
        if not float(info.tiny) <= abs(v) <= float(info.max):
            fits_float64 = abs(v) >= np.finfo(np.float64).tiny
            wider = ", or precision = 'float64'" if precision != "float64" and fits_float64 else ""
            raise StudyError(
                key,
                f"{v!r} is not representable in {precision} (the study's precision): it would become "
                f"{'0' if abs(v) < 1 else 'inf'}; give 0 or a magnitude from {info.tiny:.4g} to "
                f"{info.max:.4g}{wider}",
            )


def study_folder(data: dict, base: Path | None) -> Path | None:
    """The folder a study's relative file names and modules are found in: its ``root`` key (relative
    to the study file's folder ``base``), else ``base``."""
    if "root" not in data:
        return base
    root = Path(text("root", data["root"]))
    root = root if root.is_absolute() or base is None else base / root
    if not root.is_dir():
        raise StudyError("root", f"{str(root)!r} is not a folder")
    return root.resolve()


def parse_study(data: dict, *, name: str = "study", base: Path | None = None) -> Study:
    """Validate a study given as a parsed TOML table; ``base`` is the study file's folder (where its
    CSV files and Python modules are looked for first; None: the current folder)."""
    top = (
        "name",
        "description",
        "precision",
        "sampler",
        "scenario",
        "controllers",
        "uncertain",
        "timing",
        "paper",
        "readings",
        "root",
        "plant",
        "failure",
    )
    check_keys("", data, top)
    given = Path(base) if base is not None else None
    base = study_folder(data, given)
    sname = check_name("name", data.get("name", name))
    desc = text("description", data.get("description", ""), empty=True)
    precision = choice("precision", data.get("precision", "float32"), PRECISIONS)
    sampler = _parse_sampler(table("sampler", data.get("sampler", {})))
    scenario = _parse_scenario(table("scenario", data.get("scenario", {})), base)
    check_precision("scenario", data.get("scenario", {}), precision)
    if "plant" in data:
        airframe = parse_plant(data["plant"])
        check_precision("plant", data["plant"], precision)
        # The paper preset as it is: the study is the one without [plant] (its hash and its results).
        scenario = dataclasses.replace(scenario, plant=None if airframe == PRESETS["paper"] else airframe)
    ctrl_table = table("controllers", data.get("controllers", {}))
    if not ctrl_table:
        raise StudyError(
            "controllers", 'at least one controller is needed, e.g. [controllers.do-afmpc] type = "do-afmpc"'
        )
    controllers = {}
    for cname, t in ctrl_table.items():
        if any(c in cname for c in "./\\ ") or not cname.isprintable():
            raise StudyError(
                f"controllers.{cname!r}",
                "a controller name names files: printable characters, without '.', '/' or spaces",
            )
        controllers[cname] = parse_controller(
            cname, table(f"controllers.{cname}", t), base, scenario.dt, scenario.airframe
        )
        if not controllers[cname].user:  # a user factory casts its own options (it is given the dtype)
            check_precision(f"controllers.{cname}", t, precision)
    uncertain = _parse_uncertain(table("uncertain", data.get("uncertain", {})), scenario, controllers)
    check_precision("uncertain", data.get("uncertain", {}), precision)
    check_signals(scenario, dict(uncertain))
    check_saltelli(sampler, uncertain)
    timing_t = table("timing", data.get("timing", {}))
    check_keys("timing", timing_t, ("enabled", "repeats"))
    timing = TimingSpec(
        enabled=boolean("timing.enabled", timing_t.get("enabled", False)),
        repeats=integer("timing.repeats", timing_t.get("repeats", 5), 1, 1000),
    )
    paper = table("paper", data.get("paper", {}))
    parse_paper(paper, controllers=tuple(controllers), timing=timing.enabled)
    readings = parse_readings(data.get("readings", {}), sampler.samples)
    failure = parse_failure(data["failure"], precision) if "failure" in data else None
    return Study(
        name=sname,
        description=desc,
        precision=precision,
        sampler=sampler,
        scenario=scenario,
        controllers=tuple(controllers.values()),
        uncertain=uncertain,
        timing=timing,
        paper=paper,
        readings=readings,
        folder=str(given) if given is not None else "",
        failure=failure,
    )


def read_study_text(path: str | Path, key: str = "study") -> str:
    """A study file's text; OptionError naming ``key`` (the keyword that gave the file) for a missing
    file, a folder, unreadable or non-UTF-8 bytes. A UTF-8 byte-order mark (as some Windows editors
    write) is accepted."""
    path = Path(path)
    if path.is_dir():
        raise OptionError(
            key, f"{str(path)!r} is a folder; give a study file (TOML), e.g. studies/paper-inertia.toml"
        )
    if path.exists() and not path.is_file():  # reading a fifo would wait for a writer
        raise OptionError(
            key, f"{str(path)!r} is not a regular file ({_kind(path)}); give a study file (TOML)"
        )
    if not path.is_file():
        raise OptionError(key, f"file {str(path)!r} does not exist")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise OptionError(key, f"cannot read {str(path)!r} ({e.strerror})") from None
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise OptionError(
            key,
            f"{path.name} is not UTF-8 text (byte {data[e.start]:#04x} at offset {e.start}); save it as "
            "UTF-8",
        ) from None


def _kind(path: Path) -> str:
    mode = path.stat().st_mode
    kinds = {
        stat.S_ISCHR: "a character device",
        stat.S_ISBLK: "a block device",
        stat.S_ISFIFO: "a named pipe",
        stat.S_ISSOCK: "a socket",
    }
    return next((name for test, name in kinds.items() if test(mode)), "not a file")


def study_from_text(source: str, *, name: str, key: str = "study", base: Path | None = None) -> Study:
    """Parse and validate a study file's text; ``name`` is the default study name (the file stem),
    ``base`` its folder. Invalid TOML is an OptionError naming ``key``; an invalid study, a
    StudyError naming its key."""
    try:
        data = tomllib.loads(source)
    except tomllib.TOMLDecodeError as e:
        raise OptionError(key, f"not valid TOML: {e}") from None
    except RecursionError:  # tomllib parses nested arrays and tables by recursion
        raise OptionError(key, "not valid TOML for a study: arrays or tables nested too deeply") from None
    return parse_study(data, name=name, base=base)


def load_study(path: str | Path, key: str = "study") -> Study:
    """Read and validate a study file; raises :class:`StudyError` naming the key at fault."""
    path = Path(path)
    return study_from_text(read_study_text(path, key), name=path.stem, key=key, base=path.resolve().parent)
