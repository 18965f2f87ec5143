"""Progress bars of long runs: the one tqdm factory every command uses.

Contract: :func:`progress_bar` takes tqdm's keyword arguments plus ``enabled`` and
returns a tqdm bar. On a terminal it is tqdm's own bar. Written to a file or a
pipe (a batch job's log: ``jaxdem calibrate ... > job.log 2>&1``) it prints plain
lines instead of carriage-return redraws, at most one every
:data:`LOG_INTERVAL_S` seconds, and always the bar's last state when it closes;
so a log shows how far a two-hour job is and its ETA, one line a minute, rather
than nothing (``--no-progress``) or one line megabytes long. ``enabled=False``
prints nothing.
"""

from __future__ import annotations

import sys
import time

# One line a minute: a full job's confirmation runs for one to two hours, so its log gets about a
# hundred lines, enough to see the rate and the ETA, few enough to read.
LOG_INTERVAL_S = 60.0


class _LogLines:
    """A text stream for tqdm that turns its redraws into whole lines, rate-limited.

    tqdm redraws by writing ``"\\r" + status``; a closing bar writes its last status and then ``"\\n"``.
    Each status replaces the pending one; a status is written as a line when ``interval`` seconds have
    passed since the last line, and the pending one is written when the bar ends its line."""

    def __init__(self, stream, interval: float, clock=time.monotonic):
        self.stream, self.interval, self.clock = stream, interval, clock
        self.pending, self.last_line, self.last_time = "", None, None

    def write(self, text: str) -> None:
        ends_line = "\n" in text
        status = text.replace("\r", "").strip()
        if status:
            self.pending = status
            now = self.clock()
            if self.last_time is None or now - self.last_time >= self.interval:
                self._emit(now)
        if ends_line:
            self._emit(self.clock())

    def _emit(self, now: float) -> None:
        if self.pending and self.pending != self.last_line:
            self.stream.write(self.pending + "\n")
            self.stream.flush()
            self.last_line, self.last_time = self.pending, now
        self.pending = ""

    def flush(self) -> None:
        self.stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # a closed or foreign stream: treat as a log
        return False


def progress_bar(*, enabled: bool = True, stream=None, interval: float = LOG_INTERVAL_S, **tqdm_kwargs):
    """A tqdm bar, a bar on a terminal and rate-limited plain lines elsewhere (see the module)."""
    from tqdm import tqdm

    stream = sys.stderr if stream is None else stream
    if enabled and not _is_terminal(stream):
        # no width: a log line is never cut (until session 39 it was cut at 100 columns, which dropped the
        # current parameters a calibration's bar shows after its loss); tqdm then draws a 10-column bar
        tqdm_kwargs = {**tqdm_kwargs, "file": _LogLines(stream, interval), "dynamic_ncols": False, "ncols": None}
    else:
        # on a terminal the bar follows the window's width (a resized window would otherwise wrap it)
        tqdm_kwargs = {"dynamic_ncols": True, **tqdm_kwargs, "file": stream}
    return tqdm(disable=not enabled, **tqdm_kwargs)


__all__ = ["LOG_INTERVAL_S", "progress_bar"]
