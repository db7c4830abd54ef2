"""A user's code in a study: ``module:function`` references and the ``jaxquad.controllers`` entry points.

A reference is imported from the study file's folder first (``base``: a module ``base/NAME.py`` or
a package ``base/NAME/``, which may import its siblings), then from the current folder, then from
``sys.path`` (installed packages). Where it was found
and the digest of its source file travel with the study (:class:`jaxquad.study.spec.ControllerSpec`,
:class:`jaxquad.study.spec.SignalSpec`): a worker imports the same file, and a run folder refuses
to resume once the code it ran has changed.

Installed packages register controller factories under the entry-point group
``jaxquad.controllers`` (``[project.entry-points."jaxquad.controllers"] my-lqr = "pkg.mod:make"``);
a study then says ``type = "my-lqr"``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.metadata
import importlib.util
import re
import sys
from pathlib import Path

ENTRY_POINT_GROUP = "jaxquad.controllers"
_REFERENCE = re.compile(r"^[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*:[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)*$")


@dataclasses.dataclass(frozen=True)
class Found:
    """A resolved reference: the object, the folder its top module was imported from ("" for
    ``sys.path``) and the sha256 of the module's source file ("" when it has none)."""

    obj: object
    path: str
    sha256: str


def is_reference(text: str) -> bool:
    """Whether ``text`` has the form ``module:attribute`` (dotted names)."""
    return isinstance(text, str) and bool(_REFERENCE.match(text))


def _local(module: str, base: Path | None) -> Path | None:
    """The first of ``base`` and the current folder that holds ``module``'s top module."""
    top = module.split(".", 1)[0]
    for folder in (base, Path.cwd()):
        if folder is not None and (
            (folder / f"{top}.py").is_file() or (folder / top / "__init__.py").is_file()
        ):
            return Path(folder).resolve()
    return None


#: (folder, top module) -> sha256 of its source when this process imported it from there.
_IMPORTED: dict[tuple[str, str], str] = {}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""


def _import(module: str, folder: Path | None):
    """Import ``module``, from ``folder`` when given. A module of that name imported from elsewhere,
    or from there before its file changed, is imported again: the study's own file, as it is now,
    wins. An unchanged module is the same object each time (its classes and functions are parts
    of the compiled programs' keys: a new object would recompile them)."""
    if folder is None:
        return importlib.import_module(module)
    top = module.split(".", 1)[0]
    source = folder / f"{top}.py" if (folder / f"{top}.py").is_file() else folder / top / "__init__.py"
    key, sha = (str(folder), top), _digest(source)
    loaded = sys.modules.get(top)
    origin = getattr(loaded, "__file__", None)
    fresh = origin is not None and Path(origin).resolve() == source.resolve() and _IMPORTED.get(key) == sha
    if loaded is not None and not fresh:
        for name in [m for m in sys.modules if m == top or m.startswith(f"{top}.")]:
            del sys.modules[name]
    _IMPORTED[key] = sha
    sys.path.insert(0, str(folder))
    try:
        importlib.invalidate_caches()
        return importlib.import_module(module)
    finally:
        sys.path.remove(str(folder))


def resolve(reference: str, base: Path | None = None, *, path: str | None = None) -> Found:
    """The object ``module:attr`` names, imported as the module docstring says; ``path`` (a
    recorded folder, "" for ``sys.path``) replaces the search. ValueError saying what failed."""
    if not is_reference(reference):
        raise ValueError(f"must be 'module:function' (e.g. 'my_controller:make'), got {reference!r}")
    module, attr = reference.split(":")
    folder = (Path(path) if path else None) if path is not None else _local(module, base)
    try:
        mod = _import(module, folder)
    except (Exception, SystemExit) as e:  # noqa: BLE001 - the user's import error, shown as it is
        searched = dict.fromkeys(str(Path(f).resolve()) for f in (base, Path.cwd()) if f is not None)
        where = f" (from {folder})" if folder else f" (not in {', '.join(searched)} nor on sys.path)"
        raise ValueError(f"cannot import {module!r}{where}: {type(e).__name__}: {e}") from None
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"module {module!r} ({getattr(mod, '__file__', '?')}) has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"{reference} is a {type(obj).__name__}, not a callable")
    source = getattr(mod, "__file__", None)
    return Found(obj=obj, path=str(folder) if folder else "", sha256=_digest(Path(source)) if source else "")


def entry_points() -> dict[str, str]:
    """The installed controller factories: entry name -> ``module:attr``."""
    return {e.name: e.value for e in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}
