"""A stop the user asked for (Ctrl-C, SIGTERM), kept where Python may drop it.

A signal handler's exception is raised in whatever Python code runs when the signal arrives. Inside a
garbage-collector callback (JAX registers one, ``_xla_gc_callback``) Python prints it as "Exception
ignored" and carries on, so a stop could be lost and a sweep run on to its end. The command line's
handler (:func:`request`) therefore also notes the request, and the long waits (a sweep's chunks, the
report's helper) call :func:`check` at points where an exception is not swallowed.
"""

from __future__ import annotations

_requested = False


def request(signum=None, frame=None) -> None:
    """The signal handler: note the stop, and raise it here (where it is not swallowed, this is it)."""
    global _requested
    _requested = True
    raise KeyboardInterrupt


def check() -> None:
    """Raise the noted stop, once (a KeyboardInterrupt), if one was asked for and not yet raised."""
    global _requested
    if _requested:
        _requested = False
        raise KeyboardInterrupt


def clear() -> None:
    """Forget a stop that has been acted on."""
    global _requested
    _requested = False
