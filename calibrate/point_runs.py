"""The observables at points of a problem's parameter space over given fills, for the diagnosis.

Contract: each function takes a problem (:func:`calibrate.problem.from_study`), points (theta in the
problem's space) and fill seeds; it returns the mean observables over the seeds (keys of the problem),
their std over the seeds, and the particle-steps it spent:

- :func:`complete_runs`: complete runs of many points, one batch per experiment, all over the same fills;
- :func:`fd_evaluate`: one point, with d(mean)/d(theta) by forward differences of complete runs (the
  score test's default Jacobian);
- :func:`evaluate`: one point, with d(mean)/d(theta) by the windowed forward-mode surrogate of the
  calibration (cheaper, but it sees only its short windows), or without gradients.
"""

from __future__ import annotations

import math

import numpy as np

from .fd_jacobian import FD_STEP, fd_points  # noqa: F401 (FD_STEP: the step fd_evaluate takes)
from .optimize import summarize
from .rollout import WindowGradient, forward, observable_sensitivities, run_points, window_starts
from .scene import build_scene, member_theta


def evaluate(problem, theta, seeds, *, gradients=True, progress=False, desc="evaluate") -> dict:
    """Mean observables (keys of the problem), their std over seeds, d(mean)/d(theta) and the cost, at one point."""
    from jaxdem.io.progress import progress_bar

    o = problem.optimizer
    theta = np.asarray(theta, float)[None, :]
    per_task, cost = [], 0
    bar = progress_bar(iterable=problem.tasks, desc=desc, unit="experiment", enabled=progress)
    for task in bar:
        bar.set_postfix_str(task.id)
        scene = build_scene(problem, task, 1, seeds)
        members = member_theta(theta, len(seeds))
        marks = window_starts(scene, o.windows, o.window_steps) if gradients else ()
        fwd = forward(scene, members, marks)
        cost += fwd.particle_steps
        sens = None
        if gradients:
            window = WindowGradient(scene, o.window_steps)
            d_soft = [window(members, s) for s in fwd.snapshots]
            cost += len(d_soft) * window.particle_steps()
            sens = observable_sensitivities(scene, fwd, d_soft, o.window_steps)
        per_task.append((fwd.observables, sens))
    mean, std, loss, _, d_obs = summarize(problem, per_task, 1, len(seeds))[0]
    return {"mean": mean, "std": std, "loss": loss, "d": d_obs, "particle_steps": cost}


def fd_evaluate(problem, theta, seeds, *, progress=False, desc="evaluate", cache=None) -> dict:
    """Like :func:`evaluate`, but d(mean)/d(theta) by forward differences of complete runs.

    One batch per experiment holds the point and the P shifted points (step ``FD_STEP`` of each
    parameter's range, towards the inside), every one over the same fill seeds: the paired fills
    cancel most of the fill-to-fill scatter. Why not the windowed autodiff surrogate: an effect that
    acts along the whole fall (air drag) changes the observables over the whole run, and the
    surrogate's few short windows see a small part of it: on the small air-drag study the surrogate
    gave d(mass on pad)/d(C_d) = 0.0011-0.0023 g where the truth runs show about 0.03-0.07 g.
    """
    points, steps = fd_points(theta, *problem.space.arrays())  # FD_STEP of each range, towards the inside
    P = len(steps)
    rows, cost = complete_runs(problem, points, seeds, progress=progress, desc=desc, cache=cache)
    mean, std = rows[0][0], rows[0][1]
    # a value missing at the base or a shifted point gives a zero slope (the observable is left out)
    d = {}
    for key in mean:
        slopes = [(rows[k + 1][0].get(key, math.nan) - mean[key]) / steps[k] for k in range(P)]
        d[key] = np.nan_to_num(slopes, nan=0.0, posinf=0.0, neginf=0.0).tolist()
    return {"mean": mean, "std": std, "loss": rows[0][2], "d": d, "particle_steps": cost}


def complete_runs(problem, points, seeds, *, progress=False, desc="complete runs", cache=None):
    """Complete runs of every point (rows of ``points`` [N, P]) over the same fill seeds, one batch per
    experiment; returns (:func:`calibrate.optimize.summarize` rows, one per point; particle-steps).
    ``cache``: a :class:`calibrate.run_cache.RunCache` (see :func:`calibrate.rollout.run_points`)."""
    points = np.atleast_2d(np.asarray(points, float))
    per_task, cost = run_points(problem, points, seeds, progress=progress, desc=desc, cache=cache)
    return summarize(problem, [(obs, None) for obs in per_task], len(points), len(seeds)), cost


__all__ = ["complete_runs", "evaluate", "fd_evaluate"]
