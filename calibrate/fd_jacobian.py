"""Paired finite-difference Jacobian of complete runs, with the standard error of every slope.

Contract: :func:`paired_jacobian` runs the point ``theta`` and, for each calibrated
parameter k, the point moved by ``step_k`` (``FD_STEP`` of its range, towards the
inside of the bounds), every one over the same fill seeds, in one batch per
experiment. A slope is the mean over fills of the paired difference
``(obs(theta + step_k e_k) - obs(theta)) / step_k`` of each fill; its covariance
across parameters is the covariance of those per-fill differences over the fills,
divided by their number (``ddof = 1``). Returns ``(J [targets, P], slope covariance
[targets, P, P], particle-steps)`` in the layout of
:func:`calibrate.identify.local_jacobian`, rows in the problem's target order.

Why: the calibration's own history is where the local Jacobian comes from
(:func:`calibrate.identify.local_jacobian`), but an optimiser that converges
evaluates points too close together for their slopes to rise above the
fill-to-fill noise: session 13's small_rolling_friction calibration evaluated
strengths 0.262-0.280 only, the slope-noise correction left a Fisher information of
0 and the reported std was the prior's. Pairing the fills cancels most of the
fill noise (each fill's packing is the same at both points), and the step is set by
the range, not by where the optimiser happened to go. A value missing at either
point of a fill leaves that fill out; with fewer than two fills left the slope is 0
with variance 0 (no information, and none claimed).
"""

from __future__ import annotations

import numpy as np

from .rollout import run_points

FD_STEP = 0.1  # fraction of each parameter's range


def fd_steps(theta, lower, upper, fraction: float = FD_STEP) -> np.ndarray:
    """The step of each parameter: ``fraction`` of its range, negative where a positive one would leave it."""
    theta, lo, hi = (np.asarray(x, float) for x in (theta, lower, upper))
    steps = fraction * (hi - lo)
    return np.where(theta + steps <= hi, steps, -steps)


def fd_points(theta, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """([P + 1, P] points: ``theta`` then ``theta`` moved by each parameter's step, the steps [P])."""
    theta = np.asarray(theta, float)
    steps = fd_steps(theta, lower, upper)
    points = np.tile(theta, (theta.size + 1, 1))
    points[1:] += np.diag(steps)
    return points, steps


def paired_slopes(base: np.ndarray, shifted: np.ndarray, steps: np.ndarray):
    """Slopes and their covariance from per-fill values: ``base`` [fills], ``shifted`` [P, fills].

    Returns (slope [P], covariance [P, P]); fills with a non-finite value anywhere are left out."""
    diffs = (np.asarray(shifted, float) - np.asarray(base, float)[None, :]) / np.asarray(steps, float)[:, None]
    keep = np.all(np.isfinite(diffs), axis=0)
    P, n = diffs.shape[0], int(keep.sum())
    if n < 2:
        return np.zeros(P), np.zeros((P, P))
    d = diffs[:, keep]
    return d.mean(axis=1), np.atleast_2d(np.cov(d, ddof=1)) / n


def paired_jacobian(problem, theta, seeds, *, progress=False, desc="paired finite differences", cache=None):
    """See the module docstring; ``cache``: a :class:`calibrate.run_cache.RunCache`."""
    points, steps = fd_points(theta, *problem.space.arrays())
    P, n = len(steps), len(seeds)
    per_task, cost = run_points(problem, points, seeds, progress=progress, desc=desc, cache=cache)
    values = {}
    for task, observables in zip(problem.tasks, per_task, strict=True):
        prefix = "" if problem.single else f"{task.id}:"
        for name in observables[0]:
            per_member = np.array([_number(m.get(name)) for m in observables], float)
            values[prefix + name] = per_member.reshape(P + 1, n)  # point-major, as member_theta repeats
    keys = [k for k, _ in problem.targets()]
    J, cov = np.zeros((len(keys), P)), np.zeros((len(keys), P, P))
    for i, key in enumerate(keys):
        if key in values:
            J[i], cov[i] = paired_slopes(values[key][0], values[key][1:], steps)
    return J, cov, cost


def _number(value) -> float:
    return np.nan if value is None else float(value)


__all__ = ["FD_STEP", "fd_points", "fd_steps", "paired_jacobian", "paired_slopes"]
