"""A stop request (SIGTERM, Ctrl-C) that is not lost when its KeyboardInterrupt is swallowed.

Contract: :func:`install` (called by the command line, main thread only) makes
SIGTERM, and SIGINT where Python's own handler is in place, call
:func:`request` and raise ``KeyboardInterrupt``; :func:`uninstall` puts the
previous handlers back and clears the request. Long loops call
:func:`raise_if_requested` between compiled chunks
(:meth:`jaxdem.simulation.Simulation.run` does after every chunk), which
raises ``KeyboardInterrupt`` again while a request is pending. :func:`deferred`
holds signals off for a block that must finish (a run's final result files)
and raises on leaving it.

Why: Python runs a signal handler in whatever Python frame is current, and an
exception raised there while Python is inside a callback that C code called
(a garbage-collector callback such as JAX's ``_xla_gc_callback``, a weakref
finaliser) is printed as "Exception ignored" and dropped. The run then went on
to its end and exited 0 as if never stopped (seen once in CI, session 10).
"""

from __future__ import annotations

import contextlib
import signal
import threading

_requested: int | None = None
_previous: dict = {}


def request(signum: int) -> None:
    global _requested
    _requested = signum


def requested() -> int | None:
    """The signal number of a pending stop request, or None."""
    return _requested


def clear() -> None:
    global _requested
    _requested = None


def raise_if_requested() -> None:
    if _requested is not None:
        raise KeyboardInterrupt(f"signal {_requested}")


@contextlib.contextmanager
def deferred():
    """Within the block, SIGINT and SIGTERM only record a stop request, so that the block completes
    (a second Ctrl-C while ``jaxdem aor`` writes its result must not leave result.json unwritten);
    a signal that arrived inside raises ``KeyboardInterrupt`` on leaving. An ignored signal stays
    ignored. Outside the main thread (where Python delivers no signals) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived = []

    def hold(signum, frame):  # no request(): a library caller's later runs must not see it pending
        arrived.append(signum)

    before = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(signum) is not signal.SIG_IGN:
            before[signum] = signal.signal(signum, hold)
    try:
        yield
    finally:
        for signum, handler in before.items():
            signal.signal(signum, handler)
    if arrived:
        raise KeyboardInterrupt(f"signal {arrived[0]}")


def _handler(signum, frame):
    request(signum)
    raise KeyboardInterrupt(f"signal {signum}")


def install() -> None:
    """SIGTERM (kill, a batch scheduler's time limit) and SIGINT end a run the way Ctrl-C does. SIGINT is
    left alone where it is ignored (a script's background job: the shell's doing, kept on purpose)."""
    clear()
    _previous[signal.SIGTERM] = signal.signal(signal.SIGTERM, _handler)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        _previous[signal.SIGINT] = signal.signal(signal.SIGINT, _handler)


def uninstall() -> None:
    for signum, handler in _previous.items():
        signal.signal(signum, handler)
    _previous.clear()
    clear()
