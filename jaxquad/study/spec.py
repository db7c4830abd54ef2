"""A validated study: plain, frozen, JSON-serialisable dataclasses (what a sweep runs).

Built by :func:`jaxquad.study.parse_study` from a study file; every field holds a plain Python value,
so a study can be hashed (:meth:`Study.digest`), written to a run folder's manifest and sent to a
cluster worker unchanged.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from jaxquad.params import PRESETS, Airframe
from jaxquad.study.errors import StudyError, integer, options

PRECISIONS = ("float32", "float64")
SAMPLERS = ("random", "sobol", "lhs", "saltelli")
DISTRIBUTIONS = ("uniform", "normal", "truncnormal", "loguniform", "choice", "grid")
#: The built-in references (note 15's tracking, r = 0, and a step or doublet of a [scenario.step] or
#: [scenario.doublet] table); a [scenario.reference] table gives "user".
REFERENCES = ("tracking", "hover", "step", "doublet")
MODELS = ("nominal", "sampled")
#: Bounds of ``sampler.samples`` (and of a ``samples`` override): the design is drawn up front in
#: float64, samples x parameters, so a larger count needs more memory than a sweep's chunks do.
MAX_SAMPLES = 10_000_000
MAX_SEED = 2**32 - 1
#: (table, key, default) of spec fields added since the study hash was first recorded.
LATER_KEYS = (
    ("scenario", "disturbance_step", "continuous"),
    ("scenario", "reference_signal", None),
    ("scenario", "disturbance_signal", None),
    ("scenario", "reference_step", None),
    ("scenario", "plant", None),
)
#: The same for every ``controllers`` entry.
LATER_CONTROLLER_KEYS = (("factory", ""), ("sha256", ""), ("leaves", ()))


@dataclasses.dataclass(frozen=True)
class Distribution:
    """One uncertain parameter: ``dist`` with its arguments; ``relative`` values are factors on the
    parameter's nominal value."""

    dist: str
    low: float | None = None
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    values: tuple[float, ...] | None = None
    relative: bool = False


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    method: str = "random"
    samples: int = 100
    seed: int = 0
    scramble: bool = True


@dataclasses.dataclass(frozen=True)
class SignalSpec:
    """A user's reference or disturbance (:mod:`jaxquad.signals`): ``kind`` ``csv`` (its rows,
    ``times`` and ``values``, read when the study was validated, and how they are ``interpolation``)
    or ``function`` (``source`` is its ``module:function``, found in ``path``, source digest
    ``sha256``). ``source`` of a CSV is the file as the study names it."""

    kind: str
    source: str
    interpolation: str = "linear"
    times: tuple[float, ...] = ()
    values: tuple[tuple[float, float, float], ...] = ()
    path: str = ""
    sha256: str = ""


@dataclasses.dataclass(frozen=True)
class StepSpec:
    """A step or doublet reference (:func:`jaxquad.scenario.step_reference`): ``amplitude`` rad per
    axis (roll, pitch, yaw) from ``start`` s; a doublet's halves last ``duration`` s each (None: a
    step)."""

    amplitude: tuple[float, float, float]
    start: float
    duration: float | None = None


@dataclasses.dataclass(frozen=True)
class ScenarioSpec:
    reference: str = "tracking"
    steps: int = 150
    dt: float = 0.2
    limits: str = "paper"
    disturbance_amplitude: float = 0.0
    disturbance_frequency_hz: float = 0.0318
    disturbance_phase: float = 0.0
    x0: tuple[float, ...] = (0.0,) * 6
    noise_std: tuple[float, ...] = (0.0,) * 6
    substeps: int = 10
    attitude_bound: float = 1.5
    disturbance_step: str = "continuous"
    reference_signal: SignalSpec | None = None
    disturbance_signal: SignalSpec | None = None
    reference_step: StepSpec | None = None
    #: The study's ``[plant]``; None: the paper preset with no actuator or sensor effect.
    plant: Airframe | None = None

    @property
    def airframe(self) -> Airframe:
        """The airframe every loop flies (the paper's Table 1 unless ``[plant]`` says otherwise)."""
        return self.plant if self.plant is not None else PRESETS["paper"]


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A named controller: ``type`` (a built-in controller, ``python`` or an installed entry point),
    ``model`` (nominal or sampled model inertia) and its fixed options, sorted by name (a user
    controller's: its factory's keywords). A user controller's ``factory`` is its ``module:function``,
    found in ``path`` ("" for ``sys.path``) with source digest ``sha256``; ``leaves`` are values set on
    its pytree's fields after the factory (tuned gains), sorted by name."""

    name: str
    type: str
    model: str = "nominal"
    options: tuple[tuple[str, Any], ...] = ()
    factory: str = ""
    path: str = ""
    sha256: str = ""
    leaves: tuple[tuple[str, Any], ...] = ()

    @property
    def user(self) -> bool:
        return bool(self.factory)

    @property
    def leaves_dict(self) -> dict[str, Any]:
        return dict(self.leaves)

    @property
    def option_dict(self) -> dict[str, Any]:
        return dict(self.options)


@dataclasses.dataclass(frozen=True)
class TimingSpec:
    enabled: bool = False
    repeats: int = 5


@dataclasses.dataclass(frozen=True)
class ReadingsSpec:
    """A study's ``[readings]`` (:mod:`jaxquad.study.readings`): run the study again under each of the
    paper's alternative readings ``names`` (all of them by default), one at a time, on its first
    ``samples`` samples, when ``enabled``."""

    enabled: bool = False
    samples: int = 256
    names: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Condition:
    """One condition of a failure event (:mod:`jaxquad.study.failure`): ``metric`` ``diverged`` (no
    ``op`` or ``threshold``), or a results column, per-axis family or derived metric that fails when
    ``op`` (``>`` or ``>=``) ``threshold``, in the metric's own unit (rad for a threshold given in deg)."""

    metric: str
    op: str | None = None
    threshold: float | None = None


@dataclasses.dataclass(frozen=True)
class FailureSpec:
    """A study's ``[failure]``: a closed loop fails when any of the conditions ``any`` holds."""

    any: tuple[Condition, ...]


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    description: str
    precision: str
    sampler: SamplerSpec
    scenario: ScenarioSpec
    controllers: tuple[ControllerSpec, ...]
    uncertain: tuple[tuple[str, Distribution], ...]
    timing: TimingSpec
    paper: dict = dataclasses.field(default_factory=dict, compare=False)
    readings: ReadingsSpec = dataclasses.field(default_factory=ReadingsSpec, compare=False)
    #: The study file's folder ("" for none), where its relative file names, modules and ``root``
    #: are found: a run records it, to read the study again.
    folder: str = dataclasses.field(default="", compare=False)
    #: The study's ``[failure]`` event (None: the study has none).
    failure: FailureSpec | None = None

    @property
    def controller_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.controllers)

    @property
    def uncertain_dict(self) -> dict[str, Distribution]:
        return dict(self.uncertain)

    def controller(self, name: str) -> ControllerSpec:
        return next(c for c in self.controllers if c.name == name)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def code(self) -> dict[str, dict[str, str]]:
        """The user code and data the study runs, by the study-file key that names each: what it is
        (``module:function`` or a CSV file), where it was found and the sha256 of its content. A run
        folder records it, so that a change is named by the file that changed."""
        out = {}
        for c in self.controllers:
            if c.user:
                out[f"controllers.{c.name}"] = {"source": c.factory, "folder": c.path, "sha256": c.sha256}
        for key in ("reference", "disturbance"):
            sig = getattr(self.scenario, f"{key}_signal")
            if sig is None:
                continue
            if sig.kind == "csv":
                rows = json.dumps([sig.interpolation, sig.times, sig.values]).encode()
                digest, folder = hashlib.sha256(rows).hexdigest(), self.folder  # relative to the study
            else:
                digest, folder = sig.sha256, sig.path
            out[f"scenario.{key}"] = {"source": sig.source, "folder": folder, "sha256": digest}
        return out

    def digest(self) -> str:
        """sha256 of the validated study (what changes results), not of its formatting."""
        d = self.to_json()
        d.pop("paper", None)
        d.pop("description", None)
        d.pop("readings", None)  # the readings' own runs are separate sweeps
        d.pop("folder", None)
        if d.get("failure") is None:  # added later, as LATER_KEYS: a study without it keeps its hash
            d.pop("failure", None)
        # Keys added after run folders began to record this hash count only when set, so that the
        # folders of studies that do not set them keep their hash (and resume).
        for table, key, default in LATER_KEYS:
            if d[table].get(key) == default:
                del d[table][key]
        # Where a user's code or table was found is not what it computes: its digest and rows are.
        for c in d["controllers"]:
            c.pop("path")
            for key, default in LATER_CONTROLLER_KEYS:
                if c.get(key) == default:
                    del c[key]
        for key in ("reference_signal", "disturbance_signal"):
            if d["scenario"].get(key):
                d["scenario"][key].pop("path")
                if d["scenario"][key]["kind"] == "csv":
                    d["scenario"][key].pop("source")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def with_overrides(
        self,
        *,
        samples: int | None = None,
        seed: int | None = None,
        controllers: list[str] | tuple[str, ...] | None = None,
    ) -> Study:
        """The study with a caller's overrides, validated as the study file's own keys are; errors
        are OptionErrors naming the keyword (``samples``, ``seed``, ``controllers``)."""
        with options():
            return self._overridden(samples, seed, controllers)

    def _overridden(self, samples, seed, controllers) -> Study:
        sampler = self.sampler
        if samples is not None:
            sampler = dataclasses.replace(sampler, samples=integer("samples", samples, 1, MAX_SAMPLES))
        if seed is not None:
            sampler = dataclasses.replace(sampler, seed=integer("seed", seed, 0, MAX_SEED))
        study = dataclasses.replace(self, sampler=sampler)
        controllers = _names("controllers", controllers)
        if controllers:
            unknown = [c for c in controllers if c not in self.controller_names]
            if unknown:
                raise StudyError(
                    "controllers",
                    f"unknown {', '.join(unknown)}; the study has {', '.join(self.controller_names)}",
                )
            keep = tuple(c for c in self.controllers if c.name in controllers)
            # A sampled option of a controller left out is no column of this run: drop it.
            unc = tuple(
                (k, v) for k, v in self.uncertain if "." not in k or k.split(".", 1)[0] in controllers
            )
            study = dataclasses.replace(study, controllers=keep, uncertain=unc)
        key = "samples" if samples is not None else "sampler.samples"
        check_saltelli(study.sampler, study.uncertain, samples_key=key)
        return study


def _names(key: str, names) -> tuple[str, ...] | None:
    """A list of names as a caller gives it: a string is one name or several separated by commas (as
    on the command line), not a sequence of one-letter names."""
    if names is None:
        return None
    if isinstance(names, str):
        names = names.split(",")
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names):
        raise StudyError(key, f"must be a list of names (strings), e.g. ['pid'], got {names!r}")
    return tuple(n.strip() for n in names if n.strip())


#: The longest file name most file systems take, in bytes (a run folder is named after its study).
MAX_NAME_BYTES = 255


def check_name(key: str, name) -> str:
    """A study name: it names the run folder (``runs/NAME``), so it must be one plain folder name."""
    if (
        not isinstance(name, str)
        or name in ("", ".", "..")
        or any(c in name for c in "/\\ ")
        or not name.isprintable()
        or len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES
    ):
        raise StudyError(
            key,
            "must be a folder name: a non-empty string of printable characters without spaces or "
            f"slashes, not '.' or '..', at most {MAX_NAME_BYTES} bytes; got {name!r}",
        )
    return name


def saltelli_base_points(samples: int, d: int) -> int | None:
    """N of a Saltelli design of ``samples = N (d + 2)`` closed loops, or None if there is none.

    N must be a power of 2: ``scipy.stats.sobol_indices`` refuses any other N (the balance of the
    Sobol' points the A and B blocks come from).
    """
    n, rest = divmod(samples, d + 2)
    return n if rest == 0 and n >= 1 and n & (n - 1) == 0 else None


def check_saltelli(sampler: SamplerSpec, uncertain, *, samples_key: str = "sampler.samples") -> None:
    """A ``saltelli`` sampler needs random parameters only and N (d + 2) samples, N a power of 2."""
    if sampler.method != "saltelli":
        return
    for k, dist in uncertain:
        if dist.dist == "grid":
            raise StudyError(
                f"uncertain.{k}.dist",
                "grid parameters cannot be used with sampler.method = 'saltelli' (its A, B and AB blocks "
                "redraw every parameter); give a distribution or use another sampler",
            )
    d = len(uncertain)
    if d == 0:
        raise StudyError("sampler.method", "'saltelli' needs at least one [uncertain.PARAM]")
    if saltelli_base_points(sampler.samples, d) is None:
        lo = 2 ** max(0, (sampler.samples // (d + 2)).bit_length() - 1)
        valid = sorted({lo * (d + 2), 2 * lo * (d + 2)})
        raise StudyError(
            samples_key,
            f"with sampler.method = 'saltelli' and d = {d} parameters the sweep runs N * (d + 2) = "
            f"N * {d + 2} closed loops with N a power of 2 (e.g. {' or '.join(map(str, valid))}); "
            f"got {sampler.samples}",
        )
