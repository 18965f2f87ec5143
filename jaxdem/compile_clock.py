"""Seconds a process spends turning Python into XLA programs.

Contract: :class:`CompileClock` is a context manager. While it is open, the
durations JAX reports for tracing a function to a jaxpr, lowering the jaxpr to
MLIR and compiling it with XLA (or reading the compiled program back from the
persistent cache, :mod:`jaxdem.compile_cache`) are added to ``seconds``. Why:
on the CPU a DEM chunk compiles in 5-15 s, and a run that reallocates a list
compiles again, so a run's wall time mixes stepping with compiling; this says
how much of it was the latter (``jaxdem aor`` records it per chunk).

The events are process-wide: a clock counts every compile in the process while
it is open, on any thread, and nested clocks each count them all.
"""

from __future__ import annotations

import threading

from jax import monitoring

# the compile stages JAX times (jax._src.dispatch); a cache hit is timed as a (short) backend compile
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class CompileClock:
    """``with CompileClock() as clock: ...`` (or ``start()`` ... ``stop()``); ``clock.seconds`` (also while
    open) and ``clock.count``."""

    def __init__(self):
        self.seconds = 0.0
        self.count = 0  # backend compiles (and cache reads)
        self._lock = threading.Lock()
        self._open = False

    def _listen(self, event: str, duration: float, **_):
        if event in COMPILE_EVENTS:
            with self._lock:
                self.seconds += float(duration)
                self.count += event == COMPILE_EVENTS[-1]

    def start(self) -> CompileClock:
        if not self._open:
            monitoring.register_event_duration_secs_listener(self._listen)
            self._open = True
        return self

    def stop(self) -> None:
        if self._open:
            monitoring.unregister_event_duration_listener(self._listen)
            self._open = False

    def __enter__(self) -> CompileClock:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
