"""The error of a study or option that cannot run, and the checks that raise it.

Every message starts with the key at fault: a study file's key (``uncertain.inertia_x.low``), or, for
an :class:`OptionError`, a keyword of the library function that was called (``samples``,
``chunk_size``). The library never names command-line flags; :mod:`jaxquad.cli` maps an option's
keyword to its flag when it prints the error (a study file's key stays as it is, even where it is
spelt like a keyword: the study's ``controllers`` table is not the ``controllers`` option).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

from jaxquad.errors import OptionError, StudyError  # the study layer raises them; re-exported


@contextlib.contextmanager
def options():
    """Checks inside this block are of keyword arguments: their StudyErrors become OptionErrors."""
    try:
        yield
    except OptionError:
        raise
    except StudyError as e:
        raise OptionError(e.key, e.message) from None


def type_name(v: Any) -> str:
    return type(v).__name__


def check_keys(where: str, table: dict, allowed) -> None:
    """Every key of ``table`` is one of ``allowed``."""
    for k in table:
        if k not in allowed:
            raise StudyError(
                f"{where}.{k}" if where else k, f"unknown key; allowed: {', '.join(sorted(allowed))}"
            )


def number(key: str, v: Any) -> float:
    """A finite int or float (not a bool)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise StudyError(key, f"must be a number, got {v!r} ({type_name(v)})")
    if not math.isfinite(v):
        raise StudyError(key, f"must be finite, got {v!r}")
    return float(v)


def integer(key: str, v: Any, minimum: int | None = None, maximum: int | None = None) -> int:
    """An int (not a bool) in [minimum, maximum]."""
    if isinstance(v, bool) or not isinstance(v, int):
        raise StudyError(key, f"must be an integer, got {v!r} ({type_name(v)})")
    if minimum is not None and v < minimum:
        raise StudyError(key, f"must be >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise StudyError(key, f"must be <= {maximum}, got {v}")
    return v


def positive(key: str, v: Any) -> float:
    """A finite number > 0."""
    x = number(key, v)
    if x <= 0:
        raise StudyError(key, f"must be a positive number, got {v!r}")
    return x


def boolean(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise StudyError(key, f"must be true or false, got {v!r} ({type_name(v)})")
    return v


def choice(key: str, v: Any, allowed: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in allowed:
        raise StudyError(key, f"must be one of {', '.join(allowed)}; got {v!r}")
    return v


def vector(key: str, v: Any, n: int) -> tuple[float, ...]:
    """A number (repeated n times) or a list of n numbers."""
    if isinstance(v, int | float) and not isinstance(v, bool):
        return (number(key, v),) * n
    if not isinstance(v, list) or len(v) != n:
        raise StudyError(key, f"must be a number or a list of {n} numbers, got {v!r}")
    return tuple(number(f"{key}[{i}]", x) for i, x in enumerate(v))


def table(key: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise StudyError(key, f"must be a table, got {v!r} ({type_name(v)})")
    return v


def text(key: str, v: Any, *, empty: bool = False) -> str:
    if not isinstance(v, str) or (not empty and not v):
        raise StudyError(key, f"must be a {'' if empty else 'non-empty '}string, got {v!r}")
    return v
