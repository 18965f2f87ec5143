"""Which values of a parameter the data allow, where its local slopes say nothing: chi² along its range.

Contract: :func:`chi2_slices` takes the calibrated point ``theta`` and the indices of the
parameters to scan; for each such parameter k it runs complete runs at ``theta`` with
parameter k set to each of ``SLICE_FRACTIONS`` of its range (the others at ``theta``) and
at ``theta`` itself, every point over the same fill seeds, one batch per experiment. Each
point gets chi² over the problem's targets, std_i = sqrt(measurement std² + s_i²/n), s_i
the fill-to-fill spread pooled over the scan's points and n the number of fills, and the
standard error of that chi² from the simulation noise of its means
(:func:`calibrate.score_test.chi2_se`). A value is **allowed** when its chi² exceeds the
scan's smallest by at most ``DELTA_CHI2`` (2σ for one parameter) plus twice the combined
standard error of the two (the runs cannot tell them apart closer than that). Returned per
parameter name (``slice_summary``): ``values``, ``chi2``, ``chi2_se``, ``allowed``,
``interval`` (the smallest and largest allowed value), ``closed_below`` / ``closed_above``
(a value outside the interval on that side is ruled out -- the data, not the bounds, end
it), and ``std`` = interval width / 4 when both sides are closed (the std of a Gaussian
whose 2σ interval it is), else None: a one-sided statement ("at least 0.1") is what the
data give, and a Gaussian std made of the bounds would claim more than they know. Plus
the particle-steps spent.

Why: the Laplace uncertainty of :mod:`calibrate.identify` needs slopes, and a parameter
whose effect saturates has none at the optimum: session 13's small_rolling_friction
calibration (truth +0.25) could not tell 0.25 from the bound 0.3 (chi²/dof 0.80 at 0.3,
1.05 at 0.268 over fresh fills), neither from the fit's points nor from paired finite
differences, and reported the prior's std. A coarse scan of complete runs says what the
local slopes cannot: which part of the range the data rule out.
"""

from __future__ import annotations

import numpy as np

from .point_runs import complete_runs
from .score_test import chi2_se, point_chi2

# of each scanned parameter's range, besides the point itself; the bounds are in it, so that "open above"
# means the upper bound itself is allowed, not only the last value scanned below it
SLICE_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)
DELTA_CHI2 = 4.0  # chi² above the minimum at the edge of a one-parameter 2σ interval


def slice_points(theta, lower, upper, k: int, fractions=SLICE_FRACTIONS) -> np.ndarray:
    """[len(fractions) + 1, P]: ``theta`` first, then ``theta`` with parameter k at each fraction of its range."""
    theta = np.asarray(theta, float)
    lo, hi = float(np.asarray(lower, float)[k]), float(np.asarray(upper, float)[k])
    points = np.tile(theta, (len(fractions) + 1, 1))
    points[1:, k] = lo + np.asarray(fractions, float) * (hi - lo)
    return points


def slice_summary(values, chi2, chi2_se_, delta=DELTA_CHI2) -> dict:
    """Allowed values, their interval and whether the data close it on each side (see the module docstring).

    Values are sorted; a non-finite chi² (a run that gave no value) is never allowed and never closes a side."""
    values, chi2, se = (np.asarray(x, float) for x in (values, chi2, chi2_se_))
    order = np.argsort(values)
    values, chi2, se = values[order], chi2[order], se[order]
    finite = np.isfinite(chi2)
    if not finite.any():
        raise ValueError("no point of the slice has a finite chi²")
    m = int(np.nanargmin(np.where(finite, chi2, np.nan)))
    allowed = finite & (chi2 - chi2[m] <= delta + 2.0 * np.sqrt(se**2 + se[m] ** 2))
    inside = values[allowed]
    lo, hi = float(inside.min()), float(inside.max())
    closed_below = bool(np.any(finite & ~allowed & (values < lo)))
    closed_above = bool(np.any(finite & ~allowed & (values > hi)))
    return {
        "values": values.tolist(),
        "chi2": chi2.tolist(),
        "chi2_se": se.tolist(),
        "allowed": allowed.tolist(),
        "best": float(values[m]),
        "interval": [lo, hi],
        "closed_below": closed_below,
        "closed_above": closed_above,
        "std": (hi - lo) / 4.0 if closed_below and closed_above else None,
        "delta_chi2": delta,
    }


def chi2_slices(problem, theta, indices, seeds, *, progress=False) -> tuple[dict, int]:
    """See the module docstring; returns ({parameter name: :func:`slice_summary` + ``theta``}, particle-steps)."""
    lower, upper = problem.space.arrays()
    targets = dict(problem.targets())
    keys = list(targets)
    measured = np.array([targets[k].value for k in keys], float)
    meas_std = np.array([targets[k].std for k in keys], float)
    n = len(seeds)
    out, cost = {}, 0
    for k in indices:
        name = problem.space.names[k]
        points = slice_points(theta, lower, upper, k)
        rows, steps = complete_runs(problem, points, seeds, progress=progress, desc=f"identifiability: {name} slice")
        cost += steps
        # pooled fill-to-fill spread of each target over the scan's points (3 fills alone are too few)
        spread = np.array([[row[1].get(key, np.nan) for key in keys] for row in rows], float)
        pooled = np.sqrt(np.nanmean(spread**2, axis=0)) if np.isfinite(spread).any() else np.zeros(len(keys))
        sigma = np.sqrt(meas_std**2 + np.nan_to_num(pooled) ** 2 / n)
        good = np.ones(len(keys), bool)
        chi2 = [point_chi2(row[0], keys, measured, sigma, good) for row in rows]
        se = [chi2_se(row[0], row[1], keys, measured, sigma, good, n) for row in rows]
        summary = slice_summary(points[:, k], chi2, se)
        summary["theta"] = float(theta[k])
        out[name] = summary
    return out, cost


def slice_ends(s: dict) -> tuple[str, str]:
    """("closed" or "open" below, the same above): whether the data end the interval on each side."""
    return ("closed" if s["closed_below"] else "open", "closed" if s["closed_above"] else "open")


def slice_words(name: str, s: dict, lower: float, upper: float) -> str:
    """One line: what the scan says about ``name``."""
    lo, hi = s["interval"]
    first, last = min(s["values"]), max(s["values"])
    scanned = f"scanned {first:.4g} to {last:.4g} within the bounds {lower:.4g} to {upper:.4g}"
    if s["closed_below"] and s["closed_above"]:
        return f"{name}: the data allow {lo:.4g} to {hi:.4g} (2σ, std {s['std']:.2g}; {scanned})"
    if s["closed_below"]:
        return f"{name}: the data ask for at least {lo:.4g}; no larger value is ruled out ({scanned})"
    if s["closed_above"]:
        return f"{name}: the data ask for at most {hi:.4g}; no smaller value is ruled out ({scanned})"
    return f"{name}: the data rule out no value ({scanned})"


__all__ = ["DELTA_CHI2", "SLICE_FRACTIONS", "chi2_slices", "slice_ends", "slice_points", "slice_summary", "slice_words"]
