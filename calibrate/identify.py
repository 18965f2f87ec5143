"""What the measurements constrain: sensitivities, free combinations and parameter uncertainties.

Contract: :func:`identifiability` takes the optimisation history, the targets
and the calibrated point and returns

* ``jacobian``: d(observable)/d(parameter) at the calibrated point, one row per
  target. It is a local linear fit (weighted least squares, Gaussian weights of
  width 0.25 of each parameter's range) of the measured observables of every
  evaluated point, so it is made of complete runs, not of the surrogate; with
  fewer points than parameters + 2 nearby it falls back to the surrogate's
  sensitivities at the calibrated point (``jacobian_source`` says which);
* ``jacobian_std``: the standard error of each slope of that fit (from its
  weighted residuals; 0 for the surrogate fallback);
* ``fisher``: ``Σ_i (J_i J_iᵀ - C_i) / std_i²`` (clipped to be positive
  semi-definite), ``C_i`` the covariance of row i's fitted slopes: the squared
  slope of a noisy fit over-reads the true one by its variance on average
  (``E[Ĵ²] = J² + Var Ĵ``), so ``Jᵀ diag(1/std²) J`` alone (``fisher_uncorrected``)
  over-states what the data fix when the slopes are made of a few noisy runs
  (small_rolling_friction, session 6: 9473 against 4791 corrected; the strength's
  std 0.010 -> 0.014). std is the measurement std or, given
  the number of seeds each evaluation averaged (``n_seeds``), the combined std
  ``sqrt(std_meas² + s²/n_seeds)`` -- s the fill-to-fill spread of the simulated
  observable, pooled (same weights) over the evaluated points near the
  calibrated point. The fit's own simulated means scatter by s/sqrt(n_seeds),
  and that scatter moves the fitted parameters as much as measurement noise
  does; leaving it out makes the uncertainties too small (measured on the small
  hidden-effect study: a strength std 4x smaller than its error);
  ``param_std``: the Laplace approximation,
  posterior std from ``(F + Σ0⁻¹)⁻¹`` where the prior Σ0 is the uniform
  distribution over the bounds (std = range/√12) -- without it one AoR would
  leave the matrix singular;
* ``constrained``: per parameter, 1 - posterior std / prior std (0: the data
  say nothing, 1: fully fixed by the data);
* ``free_directions``: eigenvectors of the prior-whitened Fisher matrix whose
  eigenvalue is below 1 (the data shrink those combinations less than the
  bounds do), as parameter combinations, with their eigenvalues.
"""

from __future__ import annotations

import numpy as np


def local_jacobian(history: list, names: list, targets, theta0, lower, upper, width: float = 0.25, keys=None):
    """(J [n_targets, P], slope covariances [n_targets, P, P], source); see the module docstring."""
    keys = [t.name for t in targets] if keys is None else keys
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    X = np.array([h["theta"] for h in history], float)
    x0 = np.asarray(theta0, float)
    w = _weights(history, x0, lo, hi, width)
    P = len(names)
    rows, covs, ok = [], [], np.count_nonzero(w > 0.05) >= P + 2
    if ok:
        A = np.hstack([np.ones((len(X), 1)), X - x0])
        for key in keys:
            y = np.array([h["observables"].get(key, np.nan) for h in history], float)
            good = np.isfinite(y)
            coef, cov = weighted_slopes(A[good], y[good], w[good])
            rows.append(coef[1:])
            covs.append(cov[1:, 1:])
        return np.array(rows), np.array(covs), "local linear fit of complete runs"
    best = min(history, key=lambda h: h["loss"])
    J = np.array([best["sensitivities"][key] for key in keys], float)
    return J, np.zeros((len(keys), P, P)), "windowed surrogate at the optimum"


def weighted_slopes(A, y, w):
    """Weighted least squares ``y ≈ A c`` (weights ``w``) and the sandwich covariance of ``c`` for
    residuals of one common variance, estimated from the weighted residuals with the effective
    number of points ``(Σw)²/Σw²``; the covariance is NaN-free and zero when there are no spare points."""
    sw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
    n_eff = w.sum() ** 2 / max(float((w**2).sum()), 1e-300)
    spare = n_eff - A.shape[1]
    if spare <= 0:
        return coef, np.zeros((A.shape[1], A.shape[1]))
    r = y - A @ coef
    s2 = float(np.sum(w * r**2) / w.sum()) * n_eff / spare
    bread = np.linalg.pinv((A * w[:, None]).T @ A)
    meat = (A * w[:, None]).T @ (A * w[:, None])
    return coef, s2 * bread @ meat @ bread


def corrected_fisher(J, cov, std):
    """``Σ_i (J_i J_iᵀ - C_i) / std_i²``, projected onto the positive semi-definite matrices."""
    F = sum((np.outer(j, j) - c) / s**2 for j, c, s in zip(J, cov, std, strict=True))
    F = np.atleast_2d(np.asarray(F, float))
    evals, evecs = np.linalg.eigh(0.5 * (F + F.T))
    return (evecs * np.clip(evals, 0.0, None)) @ evecs.T


def _weights(history: list, theta0, lower, upper, width: float = 0.25):
    X = np.array([h["theta"] for h in history], float)
    dn = (X - np.asarray(theta0, float)) / (np.asarray(upper, float) - np.asarray(lower, float))
    return np.exp(-0.5 * np.sum(dn**2, axis=1) / width**2)


def simulation_std(history: list, keys, theta0, lower, upper) -> np.ndarray:
    """Fill-to-fill std of each observable, pooled (variance, Gaussian weights) over the evaluated points
    near ``theta0``; NaN where no point has a std (one seed per point)."""
    w = _weights(history, theta0, lower, upper)
    out = []
    for key in keys:
        s = np.array([h.get("observables_std", {}).get(key, np.nan) for h in history], float)
        good = np.isfinite(s) & (w > 0)
        out.append(float(np.sqrt(np.sum(w[good] * s[good] ** 2) / np.sum(w[good]))) if good.any() else np.nan)
    return np.array(out)


def identifiability(
    history: list, names: list, targets, theta0, lower, upper, keys=None, n_seeds=None, jacobian=None
) -> dict:
    """See the module docstring; ``keys``: the history's observable key of each target (default its name);
    ``n_seeds``: the fills each evaluation averaged (None: measurement std only); ``jacobian``: (J, slope
    covariance, source) measured elsewhere (e.g. :func:`calibrate.fd_jacobian.paired_jacobian`) instead of
    the local fit of the history (which still gives the simulation std)."""
    keys = [t.name for t in targets] if keys is None else list(keys)
    if jacobian is None:
        J, slope_cov, source = local_jacobian(history, names, targets, theta0, lower, upper, keys=keys)
    else:
        J, slope_cov, source = (np.asarray(jacobian[0], float), np.asarray(jacobian[1], float), jacobian[2])
    measured_std = np.array([t.std for t in targets], float)
    sim_std = np.full(len(keys), np.nan)
    std = measured_std
    if n_seeds:
        sim_std = simulation_std(history, keys, theta0, lower, upper)
        std = np.sqrt(measured_std**2 + np.nan_to_num(sim_std) ** 2 / n_seeds)
    F_plain = J.T @ np.diag(1.0 / std**2) @ J
    F = corrected_fisher(J, slope_cov, std)
    prior_std = (np.asarray(upper, float) - np.asarray(lower, float)) / np.sqrt(12.0)
    cov = np.linalg.inv(F + np.diag(1.0 / prior_std**2))
    post = np.sqrt(np.diag(cov))
    whitened = F * np.outer(prior_std, prior_std)
    evals, evecs = np.linalg.eigh(whitened)
    free = []
    for k in range(len(evals)):
        if evals[k] < 1.0:
            v = evecs[:, k] * prior_std
            v = v / np.max(np.abs(v))
            free.append({"eigenvalue": float(evals[k]), "combination": dict(zip(names, v.tolist(), strict=True))})
    return {
        "parameters": list(names),
        "targets": keys,
        "jacobian": J.tolist(),
        "jacobian_source": source,
        "jacobian_std": np.sqrt(np.clip(np.diagonal(slope_cov, axis1=1, axis2=2), 0.0, None)).tolist(),
        "fisher": F.tolist(),
        "fisher_uncorrected": F_plain.tolist(),
        "target_std": dict(zip(keys, std.tolist(), strict=True)),
        "simulation_std": dict(zip(keys, [None if not np.isfinite(v) else float(v) for v in sim_std], strict=True)),
        "n_seeds": n_seeds,
        "param_std": dict(zip(names, post.tolist(), strict=True)),
        "prior_std": dict(zip(names, prior_std.tolist(), strict=True)),
        "constrained": dict(zip(names, (1.0 - post / prior_std).tolist(), strict=True)),
        "correlation": (cov / np.outer(post, post)).tolist(),
        "free_directions": free,
    }
