"""XLA backend options given per program, which ``jax.jit(..., compiler_options=...)`` cannot pass.

XLA's CPU compiler reads a few of its settings, the small-loop hoisting threshold among them, from
``xla_backend_extra_options``, a map of strings in the module's own ``DebugOptions``
(``xla/service/cpu/cpu_options.cc``: per program). A jit's ``compiler_options`` become XLA's option
overrides, which set DebugOptions fields by name, scalars only: for a map XLA answers
INVALID_ARGUMENT ("not a valid message value", ``CompileOptions::ApplyOption``). The other way to
set the map, the process's ``XLA_FLAGS``, sets it for every program of the process, so that a
program's numbers would depend on how the process that ran it was started.

:func:`install` wraps JAX's ``get_compile_options`` so that a program whose ``compiler_options``
hold ``"xla_backend_extra_options": "key=value,key2=value2"`` gets those entries in its own
compile options, and only it: the rest of its options are JAX's, and a program whose options do not
name the key compiles with exactly the options it had (the same bytes, tests/test_runtime.py). The
entries are appended to the serialized options, which protobuf merges into the map, a later entry
of a key replacing an earlier one (``XLA_FLAGS``'s). JAX's caches key on them: the jit's on
``compiler_options``, the persistent compilation cache on the serialized options.

Without the wrapper such a program does not compile at all (XLA's INVALID_ARGUMENT), so no process
runs it with other settings without saying so. The wrapper relies on two things of JAX 0.10 that
are not public API, checked by the tests: ``pxla`` looks up ``compiler.get_compile_options`` when
it compiles, and the field numbers of XLA's compile options below.
"""

from __future__ import annotations

import functools

from jax._src import compiler

#: The DebugOptions field, as named in ``compiler_options``.
KEY = "xla_backend_extra_options"

# XLA's protos: CompileOptionsProto.executable_build_options = 3,
# ExecutableBuildOptionsProto.debug_options = 3, DebugOptions.xla_backend_extra_options = 500
# (map<string, string>: an entry is a message with key = 1, value = 2).
_BUILD_OPTIONS, _DEBUG_OPTIONS, _EXTRA_OPTIONS, _MAP_KEY, _MAP_VALUE = 3, 3, 500, 1, 2


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        low, n = n & 0x7F, n >> 7
        if not n:
            out.append(low)
            return bytes(out)
        out.append(low | 0x80)


def _field(number: int, payload: bytes) -> bytes:
    """One length-delimited protobuf field (wire type 2)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def parse(value: str) -> dict[str, str]:
    """``"a=1,b=2"`` -> ``{"a": "1", "b": "2"}``, XLA_FLAGS's spelling of the map."""
    entries = {}
    for item in filter(None, value.split(",")):
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{KEY}: expected key=value[,key=value...], got {value!r}")
        entries[key] = val
    return entries


def with_extra_options(options, entries: dict[str, str]):
    """A copy of the compile options ``options`` (``xla_client.CompileOptions``) with ``entries`` in
    their DebugOptions' backend map."""
    body = b"".join(
        _field(_EXTRA_OPTIONS, _field(_MAP_KEY, k.encode()) + _field(_MAP_VALUE, v.encode()))
        for k, v in sorted(entries.items())  # sorted: the same bytes, the same cache key
    )
    return options.ParseFromString(
        options.SerializeAsString() + _field(_BUILD_OPTIONS, _field(_DEBUG_OPTIONS, body))
    )


def _wrap(get_compile_options):
    @functools.wraps(get_compile_options)
    def wrapped(*args, env_options_overrides=None, **kwargs):
        if not env_options_overrides or KEY not in env_options_overrides:
            return get_compile_options(*args, env_options_overrides=env_options_overrides, **kwargs)
        rest = dict(env_options_overrides)
        entries = parse(rest.pop(KEY))
        options = get_compile_options(*args, env_options_overrides=rest, **kwargs)
        return with_extra_options(options, entries)

    wrapped.jaxquad_backend_options = True
    return wrapped


def install() -> None:
    """Wrap JAX's ``get_compile_options`` (once per process; a second call changes nothing)."""
    if not getattr(compiler.get_compile_options, "jaxquad_backend_options", False):
        compiler.get_compile_options = _wrap(compiler.get_compile_options)
