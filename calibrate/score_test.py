"""The statistics a diagnosis decides with: Rao's score test, a point's chi² and its noise, ranking, rivals.

Contract: pure functions of arrays and of the diagnosis's ranking entries (dicts); nothing here runs a
simulation.

- :func:`score_test`: with ``W = diag(1/σ²)`` (σ² = measurement variance + simulation variance of the
  seed mean), ``U = Jᵀ W r``, ``I = Jᵀ W J``, the efficient score of candidate k given the re-fitted
  present parameters ``U*ₖ = Uₖ - I_kp I_pp⁻¹ U_p`` and its variance ``Vₖ = I_kk - I_kp I_pp⁻¹ I_pk``;
  ``z = U* / √V``. Under "the effect is absent" z ~ N(0, 1). Effects whose strength can only be
  positive (``ONE_SIDED``: air drag, cohesion from zero) are tested one-sided (p = Φ(-z)), the others
  two-sided (p = 2Φ(-|z|)); the reported statistic is z². The projection itself is :func:`_efficient`,
  which the confirmation line (:func:`calibrate.diagnose.line_points`) uses too;
- :func:`point_chi2`, :func:`chi2_se`: a point's chi² against the measurements, and its standard error from
  the simulation noise of the point's mean over its fills;
- :func:`rank`: the significant candidates by the chi²/dof that adding each reaches, the others by p;
- :func:`rivals`: the candidates the data cannot tell from the best-ranked one.

``ALPHA``, ``ONE_SIDED``, ``RIVAL_MARGIN`` and ``RIVAL_MAX_P`` are read from this module when they are used (here, in
:mod:`calibrate.diagnose` and in :mod:`calibrate.diagnosis_report`), so a test that patches them here
reaches every use.
"""

from __future__ import annotations

import math

import numpy as np

ALPHA = 0.05
ONE_SIDED = {"air_drag": True, "cohesion": True}  # strength >= 0 when the base has none of it
RIVAL_MARGIN = 4.0  # chi² gap below which another candidate fits the misfit as well as the top one
# a candidate whose own score test has p at or above this says nothing for its effect (a one-sided one
# pointing the impossible way has p > 0.5), so however close its chi², it is no rival explanation
RIVAL_MAX_P = 0.5


def _efficient(J, sigma, residual, p: int):
    """Efficient scores ``U*`` [K] and information ``I*`` [K, K] of the candidates (columns p: of J),
    the p present parameters projected out: ``U* = U_c - I_cp I_pp⁻¹ U_p``,
    ``I* = I_cc - I_cp I_pp⁻¹ I_pc`` (``W = diag(1/σ²)``, ``U = Jᵀ W r``, ``I = Jᵀ W J``); and
    ``A = I_pp⁻¹ I_pc`` [p, K], whose column k is how far the present optimum moves back per unit of
    candidate k's strength (``-A[:, k]``)."""
    W = np.diag(1.0 / np.asarray(sigma, float) ** 2)
    U = J.T @ W @ np.asarray(residual, float)
    info = J.T @ W @ J
    if not p:
        return U, info, np.zeros((0, info.shape[0]))
    Ipp = info[:p, :p] + 1e-12 * np.trace(info[:p, :p]) * np.eye(p)
    A = np.linalg.solve(Ipp, info[:p, p:])
    return U[p:] - A.T @ U[:p], info[p:, p:] - info[p:, :p] @ A, A


def score_test(J, residual, sigma, present: list, candidates: list, one_sided: dict) -> list:
    """Rao score statistics (module docstring). ``J`` [n_obs, P] with columns present + candidates."""
    from scipy.stats import norm

    u, info, _ = _efficient(J, sigma, residual, len(present))
    out = []
    for k, name in enumerate(candidates):
        u_eff, v_eff = u[k], info[k, k]
        z = float(u_eff / math.sqrt(v_eff)) if v_eff > 0 else 0.0
        if one_sided.get(name, False):
            pv = float(norm.sf(z))
        else:
            pv = float(2 * norm.sf(abs(z)))
        # Gauss-Newton step from 0 with the present parameters re-fitted alongside: the strength that the
        # linearised model fits (exact for a linear Gaussian model), a first guess for the calibration
        one_step = float(u_eff / v_eff) if v_eff > 0 else None
        out.append(
            {
                "effect": name,
                "z": z,
                "statistic": z * z,
                "p_value": pv,
                "fisher": float(max(v_eff, 0.0)),
                "one_step_strength": one_step,
            }
        )
    return out


def mark_significant(entries: list, alpha: float | None = None) -> list:
    """Holm's step-down over the K candidates' score tests: sorted by p, the i-th (from 0) is
    significant when it and every one before it has p < alpha / (K - i). Sets ``significant`` (bool)
    and ``holm_level`` (its alpha / (K - i)) in each entry; returns the entries.

    Why Holm and not Bonferroni (p < alpha / K for every candidate, until session 21): the chance of a
    false alarm where no effect is missing is the same -- any candidate passes only if the smallest p is
    below alpha / K, as before -- but once one candidate is significant the next needs only
    alpha / (K - 1), and so on. Session 21's custom-material design (hidden rolling friction on a base
    of none) had the truth at p = 0.015 behind cohesion (1e-7) and size spread (6e-4): Bonferroni's
    0.01 left it out although its complete runs fitted best (chi²/dof 2.15 against 3.94), and the
    verdict was ``none``; Holm's third level is 0.0167."""
    alpha = ALPHA if alpha is None else alpha
    order = sorted(entries, key=lambda e: e["p_value"])
    passing = True
    for i, e in enumerate(order):
        e["holm_level"] = alpha / (len(order) - i)
        passing = passing and e["p_value"] < e["holm_level"]
        e["significant"] = bool(passing)
    return entries


def rank(entries: list, alpha: float | None = None) -> list:
    """Best first: the candidates whose score test is significant (:func:`mark_significant`) by the
    chi²/dof that adding each reaches (``fitted_chi2_dof``: the confirmation runs, else the linearised
    fit), then the others by p-value.

    Why not by p alone: the score is a slope at zero strength, and effects that act nonlinearly (drag
    grows along the fall) can be outscored by others whose slope is steeper but whose fit is worse.
    On small_air_drag (session 9) cohesion outscored the hidden drag (z² 114 against 71) while its own
    complete runs left chi²/dof at 5.0."""
    mark_significant(entries, alpha)
    significant = sorted((e for e in entries if e["significant"]), key=lambda e: (e["fitted_chi2_dof"], e["p_value"]))
    rest = sorted((e for e in entries if not e["significant"]), key=lambda e: e["p_value"])
    return significant + rest


def rivals(J, sigma, present: list, ranking: list, candidates: list, margin=None, significance=None) -> list:
    """The candidates that explain the misfit about as well as the best-ranked one.

    The gap between two single-effect models is the difference of their fitted chi² (``refit_chi2``
    of the confirmation runs) where both have one; otherwise that of the linearised model, where
    fitting candidate k alone (present parameters re-fitted) lowers chi2 by exactly its statistic z_k²
    (tests/test_diagnose.py), so the gap is z_top² - z_k². Below ``margin`` (default ``RIVAL_MARGIN``,
    4: the data prefer the top one by less than "2 sigma") the data do not tell them apart; nor when
    the gap of confirmed chi² is below twice its simulation noise, for a candidate significant by its
    own test (p below ``significance``; default: Holm's step-down at alpha, as for the verdict)
    (``gap_noise``, from each point's ``refit_chi2_se``,
    :func:`chi2_se`: session 12's small_rolling_friction had cohesion at 16.2 against air drag's 23.0
    and the truth's rolling friction at 32.4, each a mean over two fills). ``pattern_correlation``: the
    correlation of the two candidates' predicted changes (efficient Jacobian columns, present
    parameters projected out, weighted by 1/sigma²): near ±1 means they move the measured values the
    same way, and only experiments that separate them can decide. Returns [{effect, statistic_gap,
    gap_noise, pattern_correlation}], closest first.
    Only candidates whose own test says something (one-sided ones in their possible direction) count."""
    if not ranking:
        return []
    margin = RIVAL_MARGIN if margin is None else margin
    if significance is None:  # Holm over the candidates, as for the verdict (mark_significant)
        mark_significant(ranking)
    _, eff, _ = _efficient(J, sigma, np.zeros(J.shape[0]), len(present))
    top = ranking[0]
    t = candidates.index(top["effect"])
    out = []
    for entry in ranking[1:]:
        noise = 0.0
        if top.get("refit_chi2") is not None and entry.get("refit_chi2") is not None:
            gap = entry["refit_chi2"] - top["refit_chi2"]
            # the noise widens the margin only for a candidate its own score test finds (one the data do
            # not ask for is no explanation, however noisy its runs)
            if entry["significant"] if significance is None else entry["p_value"] < significance:
                noise = 2.0 * math.hypot(top.get("refit_chi2_se") or 0.0, entry.get("refit_chi2_se") or 0.0)
        else:
            gap = top["statistic"] - entry["statistic"]
        if gap >= max(margin, noise) or entry["p_value"] >= RIVAL_MAX_P:
            continue
        k = candidates.index(entry["effect"])
        denom = math.sqrt(max(eff[t, t], 0.0) * max(eff[k, k], 0.0))
        corr = float(eff[t, k] / denom) if denom > 0 else None
        out.append(
            {
                "effect": entry["effect"],
                "statistic_gap": float(gap),
                "gap_noise": float(noise),
                "pattern_correlation": corr,
            }
        )
    return sorted(out, key=lambda r: r["statistic_gap"])


def chi2_se(observables: dict, std: dict, keys, measured, sigma, good, n_seeds: int) -> float:
    """Standard error of a point's chi² from the simulation noise of its mean over ``n_seeds`` fills.

    chi² = sum r_i² / sigma_i² with r_i = measured - simulated mean; the mean carries the variance
    v_i = std_i² / n (std over the point's own fills). For a Gaussian mean, Var(r²) = 4 ρ² v + 2 v²
    with ρ the true residual; ρ² is estimated by r² - v from the observed r, since E[r²] = ρ² + v
    (the observed r² alone over-reads the noise), and the sum is floored at its value for ρ = 0. Other
    fills give another chi² by about this much, so two candidates' chi² closer than twice the combined
    error are not told apart by the runs (:func:`rivals`). 0 where no observable has a std (one fill)."""
    simulated = np.array([observables.get(k, math.nan) for k in keys], float)
    spread = np.array([(std or {}).get(k, math.nan) for k in keys], float)
    r = measured - simulated
    v = spread**2 / max(1, n_seeds)
    use = good & np.isfinite(r) & np.isfinite(v)
    if not use.any():
        return 0.0
    floor = float(np.sum(2.0 * v[use] ** 2 / sigma[use] ** 4))  # the variance at zero residual
    var = float(np.sum((4.0 * (r[use] ** 2 - v[use]) * v[use] + 2.0 * v[use] ** 2) / sigma[use] ** 4))
    return math.sqrt(max(var, floor))


def point_chi2(observables: dict, keys, measured, sigma, good) -> float:
    simulated = np.array([observables.get(k, math.nan) for k in keys], float)
    r = (measured - simulated) / sigma
    use = good & np.isfinite(r)
    return float(np.sum(r[use] ** 2)) if use.any() else math.inf


__all__ = [
    "ALPHA",
    "ONE_SIDED",
    "RIVAL_MARGIN",
    "RIVAL_MAX_P",
    "chi2_se",
    "mark_significant",
    "point_chi2",
    "rank",
    "rivals",
    "score_test",
]
