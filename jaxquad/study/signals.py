"""A study's own reference and disturbance: ``[scenario.reference]`` and ``[scenario.disturbance]``
tables naming a CSV file or a ``module:function`` (:mod:`jaxquad.signals`).

A CSV file has a header ``t,roll,pitch,yaw`` and one row per time (s, strictly increasing; angles
in rad for a reference, torques in N m for a disturbance). Its rows are read when the study is
validated and travel with it, so a run folder holds the numbers it ran with. A relative file name
is relative to the study file's folder. The rows must cover the run, [0, steps dt], at every
sampled time shift; beyond the last row (the reference preview past the run's end) the last value
holds. A function of time is checked by tracing it once: ``fn(t)`` for a scalar time must give
three finite numbers.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.signals import INTERPOLATIONS, Function, Table
from jaxquad.study.errors import StudyError, check_keys, choice, text
from jaxquad.study.spec import Distribution, ScenarioSpec, SignalSpec
from jaxquad.study.user import resolve

HEADER = ("t", "roll", "pitch", "yaw")
#: The sampled parameters of a user signal (:mod:`jaxquad.study.parameters`) -> the signal.
SIGNAL_PARAMETERS = {
    "reference_scale": "reference",
    "reference_shift_s": "reference",
    "disturbance_scale": "disturbance",
    "disturbance_shift_s": "disturbance",
}


def read_csv(key: str, path: Path, unit: str) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...]]:
    """(times, rows) of a signal's CSV file; StudyError naming ``key`` and the line at fault."""
    if not path.is_file():
        raise StudyError(key, f"file {str(path)!r} does not exist")
    try:
        source = path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise StudyError(key, f"cannot read {str(path)!r} as UTF-8 text ({e})") from None
    lines = [r for r in csv.reader(io.StringIO(source)) if r and any(c.strip() for c in r)]
    if not lines or tuple(c.strip().lower() for c in lines[0]) != HEADER:
        got = ",".join(lines[0]) if lines else "an empty file"
        raise StudyError(
            key, f"{path.name}: the first line must be the header {','.join(HEADER)} ({unit}); got {got!r}"
        )
    times, rows = [], []
    for n, row in enumerate(lines[1:], start=2):
        if len(row) != 4:
            raise StudyError(
                key, f"{path.name} line {n}: needs 4 numbers (t, roll, pitch, yaw), got {len(row)}"
            )
        try:
            vals = [float(c) for c in row]
        except ValueError:
            raise StudyError(key, f"{path.name} line {n}: not numbers: {','.join(row)!r}") from None
        if not all(math.isfinite(v) for v in vals):
            raise StudyError(key, f"{path.name} line {n}: values must be finite, got {','.join(row)!r}")
        if times and vals[0] <= times[-1]:
            raise StudyError(
                key,
                f"{path.name} line {n}: times must increase strictly (t = {vals[0]:g} after {times[-1]:g})",
            )
        times.append(vals[0])
        rows.append(tuple(vals[1:]))
    if len(times) < 2:
        raise StudyError(key, f"{path.name}: needs at least 2 rows after the header, got {len(times)}")
    return tuple(times), tuple(rows)


def check_function(key: str, fn) -> None:
    """``fn(t)`` of a scalar time traces and gives three finite numbers at t = 0."""
    try:
        # A time of the default float type, as the user's own constants (``jnp.asarray(0.1)``) have.
        t = jnp.zeros((), jnp.result_type(float))
        out = jax.eval_shape(fn, t)
        value = np.asarray(jax.jit(fn)(t))
    except Exception as e:  # noqa: BLE001 - the user's error, shown as it is
        raise StudyError(key, f"fn(t) does not trace with a scalar time: {type(e).__name__}: {e}") from None
    if getattr(out, "shape", None) != (3,) or value.shape != (3,):
        raise StudyError(
            key,
            "fn(t) of a scalar time must return 3 values (roll, pitch, yaw), got shape "
            f"{getattr(out, 'shape', '?')}",
        )
    if not np.all(np.isfinite(value)):
        raise StudyError(key, f"fn(0) is not finite: {value.tolist()}")


def parse_signal(key: str, t: dict, base: Path | None, unit: str, extra: tuple[str, ...] = ()) -> SignalSpec:
    """``[scenario.reference]`` or the user part of ``[scenario.disturbance]``: ``csv`` or ``function``."""
    check_keys(key, t, ("csv", "function", "interpolation", *extra))
    given = [k for k in ("csv", "function") if k in t]
    if len(given) != 1:
        raise StudyError(
            key,
            f"give one of csv (a file with columns {','.join(HEADER)}) or function ('module:function'); "
            f"got {', '.join(given) or 'neither'}",
        )
    if given == ["function"]:
        if "interpolation" in t:
            raise StudyError(f"{key}.interpolation", "applies to a csv table only")
        ref = text(f"{key}.function", t["function"])
        try:
            found = resolve(ref, base)
        except ValueError as e:
            raise StudyError(f"{key}.function", str(e)) from None
        check_function(f"{key}.function", found.obj)
        return SignalSpec(kind="function", source=ref, path=found.path, sha256=found.sha256)
    name = text(f"{key}.csv", t["csv"])
    path = Path(name) if Path(name).is_absolute() or base is None else base / name
    times, values = read_csv(f"{key}.csv", path, unit)
    interpolation = choice(f"{key}.interpolation", t.get("interpolation", "linear"), INTERPOLATIONS)
    return SignalSpec(kind="csv", source=name, interpolation=interpolation, times=times, values=values)


def _support(dist: Distribution) -> tuple[float, float] | None:
    if dist.values is not None:
        return min(dist.values), max(dist.values)
    if dist.low is not None:
        return dist.low, dist.high
    return None


def check_signals(scenario: ScenarioSpec, uncertain: dict[str, Distribution]) -> None:
    """The signal parameters sampled belong to a user signal, and each CSV covers the run at every
    shift the study may draw."""
    signals = {"reference": scenario.reference_signal, "disturbance": scenario.disturbance_signal}
    for name, which in SIGNAL_PARAMETERS.items():
        if name in uncertain and signals[which] is None:
            raise StudyError(
                f"uncertain.{name}",
                f"scales or shifts a user {which} ([scenario.{which}] csv or function); this study's "
                f"{which} is built in",
            )
    for name in ("disturbance_amplitude", "disturbance_frequency_hz", "disturbance_phase"):
        if name in uncertain and scenario.disturbance_signal is not None:
            raise StudyError(
                f"uncertain.{name}",
                "is a parameter of the built-in sine disturbance; a user disturbance takes disturbance_scale "
                "or disturbance_shift_s",
            )
    end = scenario.steps * scenario.dt
    for which, sig in signals.items():
        if sig is None or sig.kind != "csv":
            continue
        shift = uncertain.get(f"{which}_shift_s")
        lo, hi = (0.0, 0.0) if shift is None else (_support(shift) or (None, None))
        if lo is None:
            raise StudyError(
                f"uncertain.{which}_shift_s.dist",
                "an unbounded shift cannot be checked against the table's rows; use truncnormal or uniform",
            )
        first, last = sig.times[0], sig.times[-1]
        need_first, need_last = 0.0 - hi, end - lo  # (0.0 - 0.0 is 0, not -0)
        if first > need_first or last < need_last:
            raise StudyError(
                f"scenario.{which}.csv",
                f"{sig.source} covers t = {first:g}..{last:g} s, but the run needs "
                f"{need_first:g}..{need_last:g} s "
                f"({scenario.steps} samples of {scenario.dt:g} s"
                f"{f', shifted by {lo:g}..{hi:g} s' if shift is not None else ''})",
            )


def build_signal(sig: SignalSpec, dtype) -> Table | Function:
    """The signal pytree of ``sig`` (scale 1, shift 0), unbatched, in ``dtype``."""
    one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
    if sig.kind == "csv":
        return Table(
            times=jnp.asarray(sig.times, dtype),
            values=jnp.asarray(sig.values, dtype),
            scale=one,
            shift=zero,
            hold=sig.interpolation == "hold",
        )
    found = resolve(sig.source, path=sig.path)
    if sig.sha256 and found.sha256 != sig.sha256:
        raise ValueError(f"{sig.source}: its source file changed since the study was validated")
    return Function(scale=one, shift=zero, fn=found.obj)
