"""Which values of a parameter the data allow, where its local slopes say nothing or the model still
misfits after its fit: chi² along its range.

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
it), and ``std`` when both sides are closed: a quarter of the interval widened by half the
gap to the first ruled-out value on each side (the edge of a 2σ interval lies somewhere in
that gap; without it a valley one grid point wide would claim a std of 0), else None: a
one-sided statement ("at least 0.1") is what the data give, and a Gaussian std made of the
bounds would claim more than they know. ``theta_chi2`` / ``theta_allowed`` say whether the
scan rules out the calibrated point itself, and ``means`` / ``spreads`` keep every point's
simulated targets, so that :func:`refine_slice` can add points to the same scan. Plus the
particle-steps spent.

:func:`refine_slice` runs more points between the scan's best value and its neighbours
(quarters of each gap) and sums up the old and new points as one scan;
:func:`valley_vertex` is the vertex of a parabola fitted to the allowed values and their
neighbours, a steadier estimate than the noisiest-lowest point;
:func:`ruled_out_point` picks the parameter whose scan rules out the calibrated point by the
widest margin -- the fit stopped short of the minimum (session 14: small_wall_friction's fit
ended at +0.12, truth -0.4, chi²/dof 6.0 after it).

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
# a scan that looks for a minimum the fit missed (calibrate/study_job.py: MISFIT_P) needs a finer grid: session 15's
# small_wall_friction has its valley (chi² 22 at -0.4 against 90 at the fit's +0.12, fills 2000-2002) between the
# quarter points -0.5 and -0.275 of its range [-0.5, 0.4], where the 5-point grid saw chi² 92 and 57
MISFIT_FRACTIONS = tuple(float(x) for x in np.linspace(0.0, 1.0, 9))
DELTA_CHI2 = 4.0  # chi² above the minimum at the edge of a one-parameter 2σ interval


def slice_points(theta, lower, upper, k: int, fractions=SLICE_FRACTIONS) -> np.ndarray:
    """[len(fractions) + 1, P]: ``theta`` first, then ``theta`` with parameter k at each fraction of its range."""
    lo, hi = float(np.asarray(lower, float)[k]), float(np.asarray(upper, float)[k])
    return points_along(
        theta, k, np.concatenate([[np.asarray(theta, float)[k]], lo + np.asarray(fractions) * (hi - lo)])
    )


def points_along(theta, k: int, values) -> np.ndarray:
    """[len(values), P]: ``theta`` with parameter k at each of ``values``."""
    points = np.tile(np.asarray(theta, float), (len(values), 1))
    points[:, k] = values
    return points


def slice_summary(values, chi2, chi2_se_, delta=DELTA_CHI2, theta_index: int | None = None) -> dict:
    """Allowed values, their interval and whether the data close it on each side (see the module docstring).

    Values are sorted; a non-finite chi² (a run that gave no value) is never allowed and never closes a side.
    ``theta_index``: the position (before sorting) of the calibrated point, for ``theta_chi2`` / ``theta_allowed``."""
    values, chi2, se = (np.asarray(x, float) for x in (values, chi2, chi2_se_))
    finite = np.isfinite(chi2)
    if not finite.any():
        raise ValueError("no point of the slice has a finite chi²")
    m0 = int(np.nanargmin(np.where(finite, chi2, np.nan)))

    def allowed_at(i):
        return bool(finite[i] and chi2[i] - chi2[m0] <= delta + 2.0 * np.sqrt(se[i] ** 2 + se[m0] ** 2))

    theta = {}
    if theta_index is not None:
        theta = {"theta_chi2": float(chi2[theta_index]), "theta_allowed": allowed_at(theta_index)}
    order = np.argsort(values, kind="stable")
    allowed = np.array([allowed_at(i) for i in order], bool)
    values, chi2, se, finite = values[order], chi2[order], se[order], finite[order]
    m = int(np.flatnonzero(order == m0)[0])
    inside = values[allowed]
    lo, hi = float(inside.min()), float(inside.max())
    out_below = values[finite & ~allowed & (values < lo)]
    out_above = values[finite & ~allowed & (values > hi)]
    closed_below, closed_above = bool(out_below.size), bool(out_above.size)
    std = None
    if closed_below and closed_above:
        std = (hi - lo + 0.5 * (lo - out_below.max()) + 0.5 * (out_above.min() - hi)) / 4.0
    return {
        "values": values.tolist(),
        "chi2": chi2.tolist(),
        "chi2_se": se.tolist(),
        "allowed": allowed.tolist(),
        "best": float(values[m]),
        "interval": [lo, hi],
        "closed_below": closed_below,
        "closed_above": closed_above,
        "std": std,
        "delta_chi2": delta,
        **theta,
    }


def _summarize(problem, values, means, spreads, n: int, theta: float) -> dict:
    """:func:`slice_summary` of points whose simulated targets are ``means`` / ``spreads`` (theta's first)."""
    targets = dict(problem.targets())
    keys = list(targets)
    measured = np.array([targets[k].value for k in keys], float)
    meas_std = np.array([targets[k].std for k in keys], float)
    # pooled fill-to-fill spread of each target over the scan's points (3 fills alone are too few)
    spread = np.array([[row.get(key, np.nan) for key in keys] for row in spreads], float)
    pooled = np.sqrt(np.nanmean(spread**2, axis=0)) if np.isfinite(spread).any() else np.zeros(len(keys))
    sigma = np.sqrt(meas_std**2 + np.nan_to_num(pooled) ** 2 / n)
    good = np.ones(len(keys), bool)
    chi2 = [point_chi2(mean, keys, measured, sigma, good) for mean in means]
    se = [chi2_se(mean, s, keys, measured, sigma, good, n) for mean, s in zip(means, spreads, strict=True)]
    summary = slice_summary(values, chi2, se, theta_index=0)
    summary.update(
        theta=float(theta),
        n_fills=n,
        # kept unsorted, theta's first, as refine_slice adds to them
        point_values=[float(v) for v in values],
        means=[{k: mean.get(k) for k in keys} for mean in means],
        spreads=[{k: s.get(k) for k in keys} for s in spreads],
    )
    return summary


def chi2_slices(
    problem, theta, indices, seeds, *, fractions=SLICE_FRACTIONS, progress=False, cache=None
) -> tuple[dict, int]:
    """See the module docstring; returns ({parameter name: :func:`slice_summary` + ``theta``}, particle-steps).
    ``fractions``: of each range, the values scanned besides theta; ``cache``: a
    :class:`calibrate.run_cache.RunCache` (a rerun reads back the slices already run)."""
    lower, upper = problem.space.arrays()
    out, cost = {}, 0
    for k in indices:
        name = problem.space.names[k]
        points = slice_points(theta, lower, upper, k, fractions)
        rows, steps = complete_runs(
            problem, points, seeds, progress=progress, desc=f"identifiability: {name} slice", cache=cache
        )
        cost += steps
        out[name] = _summarize(problem, points[:, k], [r[0] for r in rows], [r[1] for r in rows], len(seeds), theta[k])
    return out, cost


def refine_values(s: dict, lower: float, upper: float) -> list[float]:
    """Quarters of the gaps between the scan's best value and its neighbours on each side (within the bounds)."""
    values = np.unique(np.asarray(s["values"], float))
    best = float(s["best"])
    below, above = values[values < best], values[values > best]
    new = []
    if below.size:
        new += list(best + (below.max() - best) * np.array([0.25, 0.5, 0.75]))
    if above.size:
        new += list(best + (above.min() - best) * np.array([0.25, 0.5, 0.75]))
    return [float(np.clip(v, lower, upper)) for v in new]


def refine_slice(problem, theta, k: int, s: dict, seeds, *, progress=False, cache=None) -> tuple[dict, int]:
    """Run :func:`refine_values` of scan ``s`` of parameter k (the others at ``theta``) over the same fills,
    and return the old and new points summed up as one scan (:func:`_summarize`) and the particle-steps."""
    lower, upper = problem.space.arrays()
    name = problem.space.names[k]
    values = refine_values(s, float(lower[k]), float(upper[k]))
    points = points_along(theta, k, values)
    rows, cost = complete_runs(
        problem, points, seeds, progress=progress, desc=f"identifiability: {name} refined", cache=cache
    )
    merged = _summarize(
        problem,
        list(s["point_values"]) + values,
        list(s["means"]) + [r[0] for r in rows],
        list(s["spreads"]) + [r[1] for r in rows],
        len(seeds),
        s["theta"],
    )
    merged["refined"] = values
    return merged, cost


def valley_vertex(s: dict) -> float:
    """The vertex of a parabola fitted (weighted by 1 / (chi2_se² + 1)) to the allowed values and one value
    on each side of them, where it opens upward and lies inside the allowed interval; else the best value."""
    values, chi2, se = (np.asarray(s[k], float) for k in ("values", "chi2", "chi2_se"))
    allowed = np.asarray(s["allowed"], bool)
    idx = np.flatnonzero(allowed)
    use = np.zeros(len(values), bool)
    use[max(0, idx.min() - 1) : idx.max() + 2] = True
    use &= np.isfinite(chi2)
    if np.unique(values[use]).size < 3:
        return float(s["best"])
    a, b, _ = np.polyfit(values[use], chi2[use], 2, w=1.0 / np.sqrt(se[use] ** 2 + 1.0))
    lo, hi = s["interval"]
    if a <= 0 or not lo <= -b / (2 * a) <= hi:
        return float(s["best"])
    return float(-b / (2 * a))


def ruled_out_point(slices: dict) -> str | None:
    """The parameter whose scan rules out the calibrated point by the most chi² (None if no scan does)."""
    out = {n: s["theta_chi2"] - min(s["chi2"]) for n, s in slices.items() if not s.get("theta_allowed", True)}
    return max(out, key=out.get) if out else None


def better_point(slices: dict) -> str | None:
    """The parameter whose scan found a value that beats the calibrated point by more than ``DELTA_CHI2``
    on the same fills (None if none does), the widest margin first.

    Weaker than :func:`ruled_out_point` (which also asks for the gap to clear twice its simulation noise),
    and used only where the model still misfits after its fit: there staying put is no safer than moving.
    Session 20's small_cohesion calibration stopped at 0.193 (truth 0.13), where its scan over the
    confirmation fills read chi² 40.8 against 19.5 at 0.125, a gap inside the noise allowance (24.8)."""
    out = {n: s["theta_chi2"] - min(s["chi2"]) for n, s in slices.items()}
    out = {n: gap for n, gap in out.items() if gap > DELTA_CHI2}
    return max(out, key=out.get) if out else None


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


__all__ = [
    "DELTA_CHI2",
    "better_point",
    "MISFIT_FRACTIONS",
    "SLICE_FRACTIONS",
    "chi2_slices",
    "points_along",
    "refine_slice",
    "refine_values",
    "ruled_out_point",
    "slice_ends",
    "slice_points",
    "slice_summary",
    "slice_words",
    "valley_vertex",
]
