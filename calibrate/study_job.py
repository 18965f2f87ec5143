"""Calibrate a model on a whole study and show the error before and after.

Contract: :func:`calibrate_study` fits the model's free parameters (its
``[calibrate]`` entries and effects with ``bounds``) to every measurement of
the study with :func:`calibrate.optimize.optimize` (one task per experiment;
start 0 is the model as written -- its parameter values and effect strengths,
the bounds' midpoint where a value lies outside them, 5 % of the range inside
where it lies on or next to a bound --,
the other starts a Latin hypercube),
then runs ``jaxdem compare`` twice -- the model as written (``before/``) and
the calibrated model (``after/``) -- over fresh seeds, and writes into the
output folder ``calibration.json`` (``params`` with ``param_std`` from the
Laplace approximation, ``chi2_dof_before``, ``chi2_dof_after``, ``cost``,
``identifiability``, ``bounds``), ``loss.png``, ``parameters.png``, ``log.h5`` and
``report.md`` with both versions side by side. Rerun in the same folder, it
resumes: the fit from its checkpoint, the complete runs after it from their
folders and ``runs_cache/``.

Where the fit's own points leave a parameter at its prior (``constrained`` <
``MIN_CONSTRAINED``) and there are at least two confirmation fills, its slopes
are measured again with paired finite differences (:mod:`calibrate.fd_jacobian`);
where that still leaves it at its prior, chi² is scanned along its range
(:mod:`calibrate.slices`: ``identifiability.slices``, ``slices.png``, a line in
``report.md``), and a scan closed on both sides gives its ``param_std``
(``identifiability.param_std_source`` says where each std comes from).

Where the calibrated model still misses the data (chi² after the fit above its
``MISFIT_P`` quantile for its dof), every calibrated parameter is scanned, on a
finer grid (``MISFIT_FRACTIONS``: eighths of the range): a fit
whose noisy loss stopped it short of the minimum (session 14, small_wall_friction:
+0.12 for a truth of -0.4, chi²/dof 6.0 after) is found out when a scan rules out
the calibrated value, or (session 20) when a scanned value beats it by more than
``DELTA_CHI2`` on the same fills (:func:`calibrate.slices.better_point`). Then the scan is
refined around its best value, the parameter moves to the vertex of the valley
(:func:`calibrate.slices.valley_vertex`), the ``after/`` compare runs again there (the fit's
own is kept in ``after-fit/``), and ``identifiability.moved`` records from where to where and
why. Because the scan chose the new value on the confirmation fills, the moved model's
``chi2_dof_after`` comes from one more compare over fills nothing has used
(``after-fresh/``, seeds ``VALIDATION_SEED0`` ...); its value on the scan's fills is kept as
``moved.chi2_dof_on_scan_fills``. Every std that the data give (Laplace or a scan) is then
multiplied by max(1, sqrt(chi²/dof after)) -- the Particle Data Group's scale
factor: errors stated for a model that fits, widened by how much it does not
(``identifiability.misfit_scale``; unscaled in ``param_std_unscaled``). The misfit
scan costs P scans of ten points of complete runs over the confirmation fills
(about 4 optimisations on the one-parameter small designs); ``misfit_scan=False``
(``--no-misfit-scan``) leaves it out, the widening stays.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path

import numpy as np
from scipy.stats import chi2 as chi2_distribution

from jaxdem.errors import ParameterError
from jaxdem.io.results import provenance, write_json

from .config import ConfirmConfig, OptimizerConfig
from .fd_jacobian import paired_jacobian
from .identify import identifiability
from .optimize import optimize, problem_identity
from .plots import plot_loss, plot_parameters, plot_slices
from .problem import from_study
from .progress import Progress
from .run_cache import RunCache
from .slices import (
    DELTA_CHI2,
    MISFIT_FRACTIONS,
    SLICE_FRACTIONS,
    better_point,
    chi2_slices,
    refine_slice,
    ruled_out_point,
    slice_words,
    valley_vertex,
)

CONFIRM_SEED0 = 2000  # disjoint from the seeds 0... of the fit and 1000... of synthetic studies
VALIDATION_SEED0 = 3000  # a moved point's own fills: the scan that moved it used CONFIRM_SEED0...
# below this (1 - posterior std / prior std) for any parameter, the history's local Jacobian is replaced by
# paired finite differences at the calibrated point (the fit's points may be too close to resolve a slope)
MIN_CONSTRAINED = 0.5
# chi² after the fit with a smaller upper-tail probability than this for its dof: the model still misses the
# data, so every calibrated parameter is scanned along its range (the fit may have stopped short of the minimum)
MISFIT_P = 0.01


def calibrated_model(model, names, theta):
    """The model with the calibrated values written in and nothing left to calibrate."""
    params = dict(model.parameters)
    calibrate = dict(model.calibrate)
    effects = dict(model.effects)
    for name, value in zip(names, np.asarray(theta, float), strict=True):
        if name.startswith("effects."):
            effect = name[len("effects.") :]
            effects[effect] = dataclasses.replace(effects[effect], strength=float(value), bounds=None)
        else:
            params[name] = float(value)
            calibrate.pop(name, None)
    return dataclasses.replace(model, parameters=params, calibrate=calibrate, effects=effects)


def _use_slices(ident: dict, free) -> None:
    """For a parameter in ``free`` (left at its prior by the slopes, or moved by its scan, so that the Laplace
    std says nothing of it), a scan closed on both sides gives the std, and a one-sided scan leaves the prior's
    std standing and says so in ``param_std_source``. For any other scanned parameter (scanned because the
    model misfits), a closed scan wider than the Laplace std replaces it: the wider of two honest answers."""
    source = dict.fromkeys(ident["param_std"], "laplace")
    for name, s in ident["slices"].items():
        if name in free and s["std"] is None:
            ident["param_std"][name] = ident["prior_std"][name]
            ident["constrained"][name] = 0.0
            source[name] = "prior (the chi2 slice is open on one side at least)"
        elif s["std"] is not None and (name in free or s["std"] > ident["param_std"][name]):
            ident["param_std"][name] = s["std"]
            ident["constrained"][name] = 1.0 - s["std"] / ident["prior_std"][name]
            source[name] = "chi2 slice"
    ident["param_std_source"] = source


def _fitted_chi2(comparison: dict, n_free: int) -> tuple[float, int, float, float]:
    """chi², dof (the values compared less the ``n_free`` fitted parameters), chi²/dof and the upper-tail
    probability of chi² for that dof, of a compare run of a calibrated model."""
    chi2 = comparison["chi2"]["total"]
    dof = max(1, comparison["chi2"]["n_compared"] - n_free)
    return chi2, dof, chi2 / dof, float(chi2_distribution.sf(chi2, dof))


def _scale_for_misfit(ident: dict, chi2_dof: float) -> None:
    """Multiply every std that the data give (not a prior's) by max(1, sqrt(chi2_dof)): see the module docstring."""
    scale = max(1.0, float(np.sqrt(chi2_dof)))
    ident["misfit_scale"] = scale
    ident["param_std_unscaled"] = dict(ident["param_std"])
    for name, source in ident["param_std_source"].items():
        if not source.startswith("prior"):
            ident["param_std"][name] *= scale


def calibrate_study(
    study, model, out_dir, *, optimizer: OptimizerConfig, confirm_seeds=3, misfit_scan=True, progress=True
) -> dict:
    from jaxdem.study.compare import compare

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # start 0 is the model as written (e.g. the strength a diagnosis recommends), the others Latin hypercube
    optimizer = dataclasses.replace(optimizer, start="best-fit")
    problem = from_study(study, model, optimizer, ConfirmConfig(top=1, seeds=confirm_seeds))
    if problem.space.size == 0:
        raise ParameterError(
            f"model '{model.path}' calibrates nothing: give [calibrate] bounds or an effect with bounds"
        )
    description = {
        "study": str(study.path),
        "model": str(model.path),
        "model_identity": model.identity(),
        "optimizer": dataclasses.asdict(optimizer),
    }
    bar = Progress(optimizer.iterations, progress, "calibrate on the study")
    try:
        meta = optimize(problem, out, description, progress=bar)
    finally:
        bar.close()
    history = meta["history"]
    best = min(history, key=lambda h: h["loss"])
    theta = np.asarray(best["theta"], float)
    fitted = calibrated_model(model, problem.space.names, theta)
    seeds = tuple(range(CONFIRM_SEED0, CONFIRM_SEED0 + confirm_seeds))
    # a rerun reads back the complete runs already done: compare keeps runs of the same configuration, the
    # slopes and scans are cached (calibrate/run_cache.py); after a move the fit's compare is in after-fit/
    cache = RunCache(out / "runs_cache", problem_identity(problem, description))
    compare_again = functools.partial(compare, study, seeds=seeds, progress=progress, overwrite=True, keep_runs=True)
    before = compare_again(model, out / "before")
    fit_dir = out / "after-fit" if (out / "after-fit" / "compare.json").exists() else out / "after"
    after = compare_again(fitted, fit_dir)
    # before: nothing fitted (dof = n); after: the free parameters were fitted to this study
    n_free = problem.space.size
    chi2_before = before["chi2"]["total"]
    dof_before = max(1, before["chi2"]["n_compared"])
    chi2_after, dof_after, chi2_dof_after, p_after = _fitted_chi2(after, n_free)
    identify = functools.partial(
        identifiability,
        history,
        list(problem.space.names),
        [t for _, t in problem.targets()],
        theta,
        problem.space.lower,
        problem.space.upper,
        keys=[k for k, _ in problem.targets()],
        n_seeds=optimizer.seeds,
    )
    ident = identify()
    fd_cost = 0
    if len(seeds) >= 2 and min(ident["constrained"].values()) < MIN_CONSTRAINED:  # 2 fills: a slope error
        # the history's points too close together for their slopes to rise above the fill noise: measure
        # the slopes with paired fills at a step set by the range instead (calibrate/fd_jacobian.py)
        J, cov, fd_cost = paired_jacobian(
            problem, theta, seeds, progress=progress, desc="identifiability: slopes", cache=cache
        )
        source = f"paired finite differences of complete runs over {len(seeds)} fills"
        local = ident
        ident = identify(jacobian=(J, cov, source))
        ident["local_fit"] = {k: local[k] for k in ("jacobian", "jacobian_std", "fisher", "param_std", "constrained")}
    slice_cost = 0
    names = list(problem.space.names)
    loose = [k for k, name in enumerate(names) if ident["constrained"][name] < MIN_CONSTRAINED]
    misfit = misfit_scan and p_after < MISFIT_P
    scanned = list(range(len(names))) if misfit else loose
    if len(seeds) >= 2 and scanned:
        # no slope even from paired fills (an effect that saturates, session 13), or a model that still misses
        # the data (a fit stopped short by its noisy loss, session 14): scan chi² along the range
        fractions = MISFIT_FRACTIONS if misfit else SLICE_FRACTIONS  # a minimum the fit missed may be narrow
        ident["slices"], slice_cost = chi2_slices(
            problem, theta, scanned, seeds, fractions=fractions, progress=progress, cache=cache
        )
        ident["slice_reason"] = (
            f"the model still misses the data after the fit (chi2/dof {chi2_dof_after:.3g}, p = {p_after:.2g})"
            if misfit
            else "the slopes leave a parameter at its prior"
        )
        free = {names[k] for k in loose}
        moved = ruled_out_point(ident["slices"])
        ruled_out = moved is not None
        if moved is None and misfit:  # the fit's point misfits: a clearly better scanned value is the better bet
            moved = better_point(ident["slices"])
        if moved is not None:
            k = names.index(moved)
            scan, cost = refine_slice(problem, theta, k, ident["slices"][moved], seeds, progress=progress, cache=cache)
            ident["slices"][moved] = scan
            slice_cost += cost
            new = valley_vertex(scan)
            ident["moved"] = {
                "parameter": moved,
                "from": float(theta[k]),
                "to": new,
                "chi2_at_fit": scan["theta_chi2"],
                "chi2_best_scanned": float(min(scan["chi2"])),
                "chi2_dof_after_fit": chi2_dof_after,
                "note": (
                    "the scan ruled out the fit's value"
                    if ruled_out
                    else "the model misfit at the fit's value and the scan found one better by more than "
                    f"{DELTA_CHI2:g} in chi²"
                )
                + "; the Jacobian and the other scans are the fit's point's",
            }
            scan["calibrated"] = new  # the plot marks both: where the fit stopped and where it moved
            theta = theta.copy()
            theta[k] = new
            fitted = calibrated_model(model, names, theta)
            if fit_dir == out / "after":  # keep the fit's own compare beside the moved one
                shutil.rmtree(out / "after-fit", ignore_errors=True)
                (out / "after").rename(out / "after-fit")
            after = compare_again(fitted, out / "after")
            # the scan chose the new value on the confirmation fills, so chi² there reads it optimistically:
            # the moved model is judged on fills nothing has seen (after/ stays paired with before/)
            ident["moved"]["chi2_dof_on_scan_fills"] = _fitted_chi2(after, n_free)[2]
            fresh = tuple(range(VALIDATION_SEED0, VALIDATION_SEED0 + confirm_seeds))
            after = compare(
                study, fitted, out / "after-fresh", seeds=fresh, progress=progress, overwrite=True, keep_runs=True
            )
            ident["moved"]["judged_on_seeds"] = list(fresh)
            chi2_after, dof_after, chi2_dof_after, p_after = _fitted_chi2(after, n_free)
            free.add(moved)
        _use_slices(ident, free)
    else:
        ident["param_std_source"] = dict.fromkeys(ident["param_std"], "laplace")
    if "moved" not in ident and fit_dir != out / "after":  # an earlier run moved it; this one did not
        shutil.rmtree(out / "after", ignore_errors=True)
        fit_dir.rename(out / "after")
    _scale_for_misfit(ident, chi2_dof_after)
    title = f"study {study.path}: {len(history)} evaluations"
    if ident.get("slices"):
        plot_slices(out / "slices.png", ident["slices"], problem.space.lower, problem.space.upper, problem.space.names)
    plot_loss(out / "loss.png", history, title)
    plot_parameters(
        out / "parameters.png", history, list(problem.space.names), problem.space.lower, problem.space.upper, title
    )
    result = {
        "study": str(study.path),
        "model": str(model.path),
        "params": problem.space.as_dict(theta),
        "param_std": ident["param_std"],
        "bounds": {
            n: [float(a), float(b)] for n, a, b in zip(problem.space.names, *problem.space.arrays(), strict=True)
        },
        "chi2_dof_before": chi2_before / dof_before,
        "chi2_before": chi2_before,
        "dof_before": dof_before,
        "chi2_dof_after": chi2_dof_after,
        "chi2_after": chi2_after,
        "dof_after": dof_after,
        "chi2_p_after": p_after,
        "fit_loss": best["loss"],
        "stopped": meta.get("stopped"),
        "cost": {
            **meta["cost"],
            "particle_steps": meta["cost"]["particle_steps"] + fd_cost + slice_cost,
            "identifiability_particle_steps": fd_cost + slice_cost,
            "confirmation": "two compare runs, see before/ and after/",
        },
        "identifiability": ident,
        "confirm_seeds": list(seeds),
        "fitted_model": {
            "parameters": fitted.parameters,
            "effects": {n: e.strength for n, e in fitted.effects.items()},
        },
        **provenance(),
    }
    write_json(out / "calibration.json", result)
    (out / "report.md").write_text(_report(result, before, after))
    return result


def _report(result, before, after) -> str:
    lines = [
        "# Calibration on a study: before and after",
        "",
        f"Study `{result['study']}`, model `{result['model']}`.",
        "",
        f"chi2/dof before: **{result['chi2_dof_before']:.2f}**, after: **{result['chi2_dof_after']:.2f}**",
        "",
        chi2_summary(result),
        "",
        *_move_and_scale_words(result),
        "| parameter | calibrated | ± std (Laplace, or the chi2 slice that closes) | constrained (1 - std / prior) |",
        "|---|---|---|---|",
    ]
    constrained = result.get("identifiability", {}).get("constrained", {})
    for k, v in result["params"].items():
        c = constrained.get(k)
        words = "-" if c is None else f"{c:.2f}" + (" (the data leave it at its prior)" if c < MIN_CONSTRAINED else "")
        lines.append(f"| {k} | {v:.4g} | {result['param_std'][k]:.2g} | {words} |")
    slices = result.get("identifiability", {}).get("slices") or {}
    if slices:
        lines += ["", "chi2 along the range of each parameter the slopes leave free ([slices](slices.png)):", ""]
        lines += [f"* {slice_words(name, s, *result['bounds'][name])}" for name, s in slices.items()]
    lines += ["", "| experiment | observable | measured | before | after |", "|---|---|---|---|---|"]
    for eid, e in after["experiments"].items():
        for name, row in e["observables"].items():
            b = before["experiments"][eid]["observables"].get(name, {})
            lines.append(
                f"| {eid} | {name} | {row['measured']:.3g} ± {row['measured_std']:.2g} | {_sim(b)} | {_sim(row)} |"
            )
    lines += ["", "![loss](loss.png)", "", "Reports: [before](before/report.md), [after](after/report.md)", ""]
    return "\n".join(lines)


def _move_and_scale_words(result) -> list[str]:
    """Lines for the report: a value moved by its scan, and stds widened for a model that misfits."""
    ident = result.get("identifiability", {})
    lines = []
    m = ident.get("moved")
    if m:
        lines += [
            f"The fit stopped at {m['parameter']} = {m['from']:.4g} (chi2 {m['chi2_at_fit']:.4g} over the "
            f"confirmation fills, chi2/dof {m['chi2_dof_after_fit']:.3g} after it); {m['note'].split(';')[0]} "
            f"(best scanned chi2 {m['chi2_best_scanned']:.4g}): it was moved to the scan's valley, {m['to']:.4g}, "
            "and the 'after' compare ran there"
            + (
                f", then again over fresh fills {m['judged_on_seeds']} (the 'after' column below; chi2/dof "
                f"{m['chi2_dof_on_scan_fills']:.3g} on the scan's own fills)."
                if "judged_on_seeds" in m
                else "."
            ),
            "",
        ]
    scale = ident.get("misfit_scale", 1.0)
    if scale > 1.0:
        lines += [
            f"chi2/dof after is {scale**2:.3g} > 1: the stds the data give are multiplied by sqrt of it, "
            f"{scale:.3g} (the Particle Data Group's scale factor for errors of a model that misfits).",
            "",
        ]
    return lines


def chi2_summary(result) -> str:
    """chi2 and dof on both sides in words: with few values per free parameter, chi2/dof can rise
    while chi2 falls, because fitting k parameters takes k degrees of freedom from 'after'."""
    k = result["dof_before"] - result["dof_after"]
    text = (
        f"chi2 {result['chi2_before']:.4g} over {result['dof_before']} dof (nothing fitted) -> "
        f"{result['chi2_after']:.4g} over {result['dof_after']} dof ({k} parameters fitted)"
    )
    if result["chi2_after"] < result["chi2_before"] and result["chi2_dof_after"] >= result["chi2_dof_before"]:
        text += (
            f"; chi2 fell, but chi2/dof rose: the {k} fitted parameters use up {k} of the {result['dof_before']} dof"
        )
    return text


def _sim(row) -> str:
    if not row or row.get("simulated_mean") is None:
        return "-"
    return f"{row['simulated_mean']:.3g} (z = {row['z']:+.1f})"


__all__ = ["calibrate_study", "calibrated_model", "chi2_summary"]
