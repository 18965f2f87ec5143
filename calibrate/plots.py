"""Plots of a calibration: loss curve, parameter trajectories, the friction trade-off.

Contract: each function takes the history list of :mod:`calibrate.optimize`
(one entry per start and iteration) and writes one PNG; nothing is shown.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .slices import slice_ends  # noqa: E402
from .space import user_name  # noqa: E402


def _by_start(history):
    starts = sorted({h["start"] for h in history})
    return {s: sorted((h for h in history if h["start"] == s), key=lambda h: h["iteration"]) for s in starts}


def plot_loss(path, history, title=""):
    fig, ax = plt.subplots(figsize=(6, 4))
    for s, rows in _by_start(history).items():
        ax.semilogy([r["iteration"] for r in rows], [max(r["loss"], 1e-6) for r in rows], "o-", label=f"start {s}")
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="loss = 1 (one std)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss  Σ ((sim − measured) / std)²")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_parameters(path, history, names, lower, upper, title=""):
    P = len(names)
    fig, axes = plt.subplots(1, P, figsize=(3.2 * P, 3.2), squeeze=False)
    for k, name in enumerate(names):
        ax = axes[0, k]
        user, factor = user_name(name)
        for s, rows in _by_start(history).items():
            ax.plot([r["iteration"] for r in rows], [r["theta"][k] / factor for r in rows], "o-", label=f"start {s}")
        ax.set_ylim(lower[k] / factor, upper[k] / factor)
        ax.set_xlabel("iteration")
        ax.set_title(user, fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_tradeoff(path, history, names, target, jacobian_row, theta0, lower, upper, pair=None):
    """Evaluated points of two parameters coloured by one observable, with the linearised target line
    ``J·(θ - θ*) = 0`` (and its ±1 std band): the combinations that give the same observable."""
    if pair is None:
        pair = [n for n in ("static_friction", "rolling_friction") if n in names]
        pair = pair if len(pair) == 2 else list(names[:2])
    if len(pair) < 2:
        return False
    i, j = names.index(pair[0]), names.index(pair[1])
    (ui, fi), (uj, fj) = user_name(pair[0]), user_name(pair[1])
    X = np.array([h["theta"] for h in history], float)
    y = np.array([h["observables"].get(target.name, np.nan) for h in history], float)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    sc = ax.scatter(X[:, i] / fi, X[:, j] / fj, c=y, cmap="viridis", edgecolor="k", s=40)
    fig.colorbar(sc, ax=ax, label=f"{target.name} (simulated)")
    gi, gj = jacobian_row[i] * fi, jacobian_row[j] * fj  # per user unit
    xi = np.linspace(lower[i] / fi, upper[i] / fi, 50)
    x0i, x0j = theta0[i] / fi, theta0[j] / fj
    if abs(gj) > 1e-12:
        for offset, style in ((0.0, "-"), (target.std, ":"), (-target.std, ":")):
            ax.plot(xi, x0j + (offset - gi * (xi - x0i)) / gj, "r" + style, lw=1.2)
    ax.plot([x0i], [x0j], "r*", ms=14, label=f"calibrated; line: {target.name} = {target.value:g} ± {target.std:g}")
    ax.set_xlim(lower[i] / fi, upper[i] / fi)
    ax.set_ylim(lower[j] / fj, upper[j] / fj)
    ax.set_xlabel(ui)
    ax.set_ylabel(uj)
    ax.set_title("trade-off at the target (linearised)", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def plot_slices(path, slices: dict, lower, upper, names):
    """chi² (± its simulation standard error) along each scanned parameter's range
    (:mod:`calibrate.slices`), the allowed values filled, the calibrated value marked (and where the fit
    stopped, when its scan moved it)."""
    scanned = list(slices)
    fig, axes = plt.subplots(1, len(scanned), figsize=(4.2 * len(scanned), 3.4), squeeze=False)
    for ax, name in zip(axes[0], scanned, strict=True):
        s = slices[name]
        k = list(names).index(name)
        user, factor = user_name(name)
        v = np.asarray(s["values"], float) / factor
        chi2, se, allowed = (np.asarray(s[key], float) for key in ("chi2", "chi2_se", "allowed"))
        ax.errorbar(v, chi2, yerr=se, fmt="-", color="0.5", lw=1, capsize=3)
        ax.plot(v[allowed > 0], chi2[allowed > 0], "o", color="tab:green", label="allowed (2σ)")
        ax.plot(v[allowed == 0], chi2[allowed == 0], "x", color="tab:red", ms=8, label="ruled out")
        ax.axvline(s.get("calibrated", s["theta"]) / factor, color="k", ls="--", lw=0.8, label="calibrated")
        if "calibrated" in s:  # the scan ruled out where the fit stopped and moved it (calibrate/study_job.py)
            ax.axvline(s["theta"] / factor, color="tab:red", ls=":", lw=0.8, label="the fit stopped here")
        lo, hi = (x / factor for x in s["interval"])
        ax.axvspan(lo, hi, color="tab:green", alpha=0.12, lw=0)
        ends = slice_ends(s)
        ax.set_title(f"allowed {lo:.3g} to {hi:.3g} ({ends[0]} below, {ends[1]} above)", fontsize=8)
        ax.set_xlim(lower[k] / factor, upper[k] / factor)
        ax.set_xlabel(user)
        ax.set_ylabel("chi²")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
