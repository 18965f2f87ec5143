"""The progress factory: a bar on a terminal, rate-limited whole lines in a log, nothing when disabled.

Exact checks on the text written (no simulation): a log must get no carriage returns, at most one
line per interval, and the bar's last state when it closes."""

import io

from jaxdem.io.progress import _LogLines, progress_bar


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_log_lines_are_rate_limited_and_keep_the_last_state():
    out, clock = io.StringIO(), _Clock()
    log = _LogLines(out, interval=60.0, clock=clock)
    log.write("\r 10%")  # the first status is written at once: the log shows the job has started
    clock.t = 30.0
    log.write("\r 20%")  # within the interval: held back
    log.write("\r 30%")
    clock.t = 61.0
    log.write("\r 40%")  # the interval has passed: written
    clock.t = 70.0
    log.write("\r100%")  # held back, then written when the bar ends its line
    log.write("\n")
    assert out.getvalue() == "10%\n40%\n100%\n"  # tqdm's padding stripped


def test_a_closing_bar_does_not_repeat_its_last_line():
    out, clock = io.StringIO(), _Clock()
    log = _LogLines(out, interval=60.0, clock=clock)
    log.write("\rdone")
    log.write("\rdone")  # tqdm's close redraws the final state before its newline
    log.write("\n")
    assert out.getvalue() == "done\n"


def test_a_bar_written_to_a_file_prints_plain_lines():
    out = io.StringIO()
    bar = progress_bar(total=3, desc="job", unit="it", stream=out, interval=0.0)
    for _ in range(3):
        bar.update(1)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert lines and lines[-1].startswith("job: 100%") and "3/3" in lines[-1]


def test_a_bar_on_a_terminal_is_tqdms_own():
    out = _Terminal()
    bar = progress_bar(total=2, desc="job", stream=out)
    bar.update(2)
    bar.close()
    assert "\r" in out.getvalue()  # tqdm's redraw, untouched


def test_a_disabled_bar_prints_nothing():
    out = io.StringIO()
    bar = progress_bar(total=2, desc="job", enabled=False, stream=out)
    bar.update(2)
    bar.close()
    assert out.getvalue() == ""


def test_a_log_line_is_not_cut_at_any_width():
    """A calibration's bar carries the current parameters after its loss: a log must keep all of it."""
    out = io.StringIO()
    bar = progress_bar(total=2, desc="calibrate", stream=out, interval=0.0)
    postfix = {f"parameter_{k}": 0.123456 for k in range(8)}
    bar.set_postfix(postfix)
    bar.update(2)
    bar.close()
    last = out.getvalue().splitlines()[-1]
    assert len(last) > 150 and "parameter_7=0.123" in last
