"""The progress display of optimisation jobs (calibration, diagnosis).

Contract: :class:`Progress` is one bar over iterations
(:func:`jaxdem.io.progress.progress_bar`: plain lines in a log); :meth:`Progress.sub`
returns a callback that shows the phase of the current iteration (forward run,
gradient windows) with its completion; :meth:`Progress.iteration_done` shows the
best loss and parameters and advances the bar. Disabled, it prints nothing.
"""

from __future__ import annotations


class Progress:
    """Iteration bar (tqdm) whose description shows the phase and whose postfix shows loss and parameters."""

    def __init__(self, total: int, enabled: bool, desc: str):
        from jaxdem.io.progress import progress_bar

        self.bar = progress_bar(total=total, enabled=enabled, desc=desc, unit="it")

    def sub(self, it: int | None, phase: str):
        prefix = "" if it is None else f"iteration {it} "

        def update(fraction: float):
            self.bar.set_description(f"{prefix}{phase} {100 * fraction:3.0f}%")

        return update

    def iteration_done(self, it: int, loss: float, params: dict):
        self.bar.set_postfix({"loss": f"{loss:.3g}", **{k: f"{v:.3g}" for k, v in params.items()}})
        self.bar.update(1)

    def close(self):
        self.bar.close()


__all__ = ["Progress"]
