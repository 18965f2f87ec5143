"""Which missing physical effect would reduce the misfit: score test at zero strength, then refits.

Contract: :func:`diagnose` takes a study, a model and the candidate effects
(default: every catalog effect the model does not have) and

1. re-fits the model's own free parameters to the study (the optimiser of
   :mod:`calibrate.optimize`; skipped when the model has none);
2. at the fitted point, with every candidate at strength 0, evaluates the
   residuals ``r = measured - simulated`` and the Jacobian ``J`` of every
   measured observable with respect to the present parameters and each
   candidate's strength. Default (``jacobian="complete-runs"``): forward
   differences of complete runs, all shifted points and the base point over
   the same fill seeds in one batch per experiment
   (:func:`calibrate.point_runs.fd_evaluate`);
   ``jacobian="surrogate"``: the windowed forward-mode surrogate of the
   calibration, which is cheaper but sees only its short windows and
   under-reads effects that act along the whole fall by 20-50x (measured on
   ``small_air_drag``, see :func:`calibrate.point_runs.fd_evaluate`). Static effects
   (``size_spread``) always by a finite difference of complete runs;
3. computes Rao's score test for each candidate (:func:`calibrate.score_test.score_test`):
   the efficient score of its strength given the re-fitted present parameters,
   ``z = U* / √V`` with ``W = diag(1/σ²)`` (σ² = measurement variance +
   simulation variance of the seed mean); under "the effect is absent"
   z ~ N(0, 1). Effects whose strength can only be positive (air drag,
   cohesion from zero) are tested one-sided, the others two-sided; the
   reported statistic is z²;
4. confirms with complete runs (all candidates and points in one batch per
   experiment, over the score test's fills): for each traced candidate, the
   linearised single-effect fit (strength ``U*/V``, the present parameters
   moved by ``-I_pp⁻¹ I_pk U*/V``) at 0.5, 1 and 2 times its step
   (:func:`line_points`); the best point gives ``refit_chi2_dof`` and
   ``refit_strength`` (all of them: ``refit_points``). A static candidate
   (``size_spread``: the radii are static arrays) gets the same line, each
   strength a batch of its own, within the strengths that keep every
   experiment's radius spread in [0, 0.9]. While the leading
   significant candidate's best point is its largest step and its chi²/dof is
   above 1.5, its line goes on at 4x, then 8x (:func:`extension_multiple`:
   one more complete run per experiment each, only when needed, and only while the diagnosis stays
   within ``budget_calibrations`` calibrations' worth of particle-steps:
   :func:`calibrate.diagnosis_budget.calibration_reference`, reported in ``cost``). With free present
   parameters a short gradient refit from that point follows (``refit_iterations``);
5. ranks the significant candidates (Holm's step-down over the K candidates at alpha = 0.05:
   the smallest p below alpha / K, the next below alpha / (K - 1), ...;
   :func:`calibrate.score_test.mark_significant`) by the chi²/dof that adding each reaches
   (``fitted_chi2_dof``: the confirmation runs; the linearised fit where the
   budget left no room for them), the others after them by p (:func:`calibrate.score_test.rank`), and says
   ``verdict``: the first if it is significant and lowers χ²/dof, else ``none``.
   Why the confirmation decides the order: the score is a slope at zero, and on
   small_air_drag a steeper but worse-fitting effect outscored the hidden one;
6. when other candidates remain within the noise of the top one (:func:`calibrate.score_test.rivals`),
   runs the best points of the top one and of those rivals again over
   ``tie_break_fills`` fills (the line's fills and fresh ones, one batch per
   experiment, as many as the budget leaves room for), replaces their chi² by
   these better-averaged ones and ranks again (:func:`calibrate.tie_break.tie_break`).

Costs are counted in simulated particle-steps like every job. Rerun in the same folder, a diagnosis
resumes: its fit and refit from their checkpoints (``fit/``, ``refit/``), its complete runs from
``runs_cache/`` (:mod:`calibrate.run_cache`); only a static candidate's step (``size_spread``) runs again.

This module holds the orchestration and the confirmation line (:func:`line_points`,
:func:`extension_multiple`); the parts live apart: :mod:`calibrate.candidates` (which effects, their
bounds), :mod:`calibrate.point_runs` (observables and slopes at points), :mod:`calibrate.score_test`
(the statistics), :mod:`calibrate.diagnosis_budget` (the cost yardstick), :mod:`calibrate.tie_break`
and :mod:`calibrate.diagnosis_report` (diagnosis.md, diagnosis.png). Every name they had here is still
imported from here, but ``ALPHA``, ``ONE_SIDED`` and ``RIVAL_MARGIN`` are read from
:mod:`calibrate.score_test` when used: patch them there.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxdem.errors import ParameterError
from jaxdem.io.results import provenance, write_json

from . import score_test as stats  # ALPHA, ONE_SIDED read when used, so that a patch of them reaches the verdict
from .candidates import DEFAULT_BOUNDS, SIZE_SPREAD_STEP, candidate_bounds, default_candidates
from .config import OptimizerConfig
from .diagnosis_budget import (
    BUDGET_CALIBRATIONS,
    _budget_room,
    _cost_summary,
    _cost_words,
    _refit_iteration_cost,
    _refit_iterations,
    affordable,
    calibration_reference,
)
from .diagnosis_report import _plot, explain, recommended_strength
from .optimize import optimize, problem_identity
from .point_runs import complete_runs, evaluate, fd_evaluate
from .problem import from_study
from .progress import Progress
from .run_cache import RunCache
from .score_test import (
    ALPHA,
    ONE_SIDED,
    RIVAL_MARGIN,
    _efficient,
    chi2_se,
    mark_significant,
    point_chi2,
    rank,
    rivals,
    score_test,
)
from .tie_break import TIE_BREAK_FILLS, tie_break

LINE_MULTIPLES = (0.5, 1.0, 2.0)  # confirmation runs at these multiples of the linearised fit (line_points)
# and, for a two-sided effect, one run the other way: its linearised step comes from a one-sided finite
# difference at zero, which on a response that is flat on one side points the wrong way (session 14,
# small_wall_friction: the truth is -0.4, a step of +0.09 moved nothing beyond the fill noise, and the
# one-step estimate came out at +0.2)
REVERSE_MULTIPLE = -1.0
# the leading candidate's line is extended (x2 per round, at most this many rounds) while its best point is
# the largest step tried and its chi²/dof is still above GOOD_FIT_CHI2_DOF (extension_multiple)
MAX_LINE_EXTENSIONS = 2
GOOD_FIT_CHI2_DOF = 1.5


def line_points(J, sigma, present: list, candidates: list, ranking: list, theta0, lo, hi, multiples=None, only=None):
    """The points of the confirmation runs: for each candidate k (those named in ``only``, default all),
    the linearised single-effect fit scaled by each of ``multiples`` (default ``LINE_MULTIPLES``, plus
    ``REVERSE_MULTIPLE`` for a candidate that is not one-sided, :data:`calibrate.score_test.ONE_SIDED`).

    The linearised fit sets strength k to its one-step estimate ``s = U*/V`` and moves the present
    parameters by ``-I_pp⁻¹ I_pk s`` (how their optimum shifts when k is added; the fit before it is
    kept). Multiples, because that estimate is only as good as the linear model: on small_air_drag it
    put the drag coefficient at 4.2 against the truth's 8 (drag slows the fall more the longer it
    acts, so complete-run slopes at 0 under-read it). A strength whose estimate is missing or points
    where the bounds forbid falls back to 5 % of its range in the score's direction (the other way if
    the bounds forbid that too: a one-sided effect whose score points below zero). Every point is
    clipped into the bounds; duplicates after clipping are dropped. ``J`` [n_obs, p + K] has the
    columns present + candidates. Returns (points [N, P], owners: the candidate index of each row,
    multiples: the multiple of the linearised step each row was made from)."""
    p0 = len(present)
    theta0 = np.asarray(theta0, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    width = hi - lo
    inner_lo, inner_hi = lo + 1e-6 * width, hi - 1e-6 * width
    _, _, A = _efficient(J, sigma, np.zeros(J.shape[0]), p0)
    by_name = {r["effect"]: r for r in ranking}
    given, points, owners, multiples = multiples, [], [], []
    for k, name in enumerate(candidates):
        if only is not None and name not in only:
            continue
        factors = tuple(LINE_MULTIPLES) if given is None else tuple(given)
        if given is None and not stats.ONE_SIDED.get(name, False):
            factors += (REVERSE_MULTIPLE,)
        col = p0 + k
        entry = by_name[name]
        s = entry.get("one_step_strength")
        base = np.clip(theta0[col], inner_lo[col], inner_hi[col])

        def moves(step, col=col, base=base):
            return abs(np.clip(theta0[col] + step, inner_lo[col], inner_hi[col]) - base) > 1e-9 * width[col]

        if s is None or not math.isfinite(s) or not moves(s):
            # 5 % of the range in the score's direction, or the other way where the bounds forbid it
            s = (1.0 if entry["z"] >= 0 else -1.0) * 0.05 * width[col]
            s = s if moves(s) else -s
        per_unit = -A[:, k]  # shift of the present optimum per unit of strength
        seen = []
        for m in factors:
            point = theta0.copy()
            point[col] = np.clip(theta0[col] + m * s, inner_lo[col], inner_hi[col])
            # the present parameters follow the strength actually run (clipped or not)
            point[:p0] = theta0[:p0] + per_unit * (point[col] - theta0[col])
            point = np.clip(point, inner_lo, inner_hi)
            if any(np.array_equal(point, q) for q in seen):
                continue
            seen.append(point)
            points.append(point)
            owners.append(k)
            multiples.append(m)
    return np.array(points), owners, multiples


def extension_multiple(tried: list, p_value: float, threshold: float, dof: int, bounds=None):
    """The next multiple to run on a candidate's line, or None: twice the largest one tried, when the
    candidate is significant, its best point is that largest multiple, chi² fell on the way there, and
    chi²/dof (``dof`` degrees of freedom) is still above ``GOOD_FIT_CHI2_DOF``; not when the largest
    point already sits at a bound of the strength (``bounds`` (lo, hi); a longer step would clip onto it).
    The same the other way: when the best point is the most negative multiple (the reverse run of a
    two-sided effect), twice that one.

    Why: the linearised step under-reads effects that act nonlinearly (session 10: drag at 4.2 against
    the truth's 8 on small_air_drag, where the 2x point happened to land near it); a truth further out
    than 2x would otherwise leave the hidden effect fitting worse than a rival and lose the ranking."""
    if p_value >= threshold or len(tried) < 2:
        return None
    by_multiple = sorted(tried, key=lambda t: t["multiple"])
    best = min(tried, key=lambda t: t["chi2"])
    if best is by_multiple[0] and best["multiple"] < 0:  # the reverse side
        last, before = by_multiple[0], by_multiple[1]
    else:
        last, before = by_multiple[-1], by_multiple[-2]
    if best is not last or not last["chi2"] < before["chi2"] or last["chi2"] / dof <= GOOD_FIT_CHI2_DOF:
        return None
    if bounds is not None:
        lo, hi = bounds
        width = hi - lo
        if min(abs(last["strength"] - lo), abs(hi - last["strength"])) <= 1e-5 * width:
            return None
    return 2.0 * last["multiple"]


def _static_shift(study, model, optimizer, confirm, name, extra, theta0, seeds, progress=False) -> dict:
    """Complete runs with the static effect ``name`` stepped, the traced candidates at zero as in ``theta0``.

    (The traced candidates keep the problem's parameter space non-empty when the model itself has
    nothing free; at strength zero they change nothing.)
    """
    shifted_model = model.with_effect(name, SIZE_SPREAD_STEP)
    problem = from_study(study, shifted_model, optimizer, confirm, extra_effects=extra)
    return evaluate(problem, theta0, seeds, gradients=False, progress=progress, desc=f"diagnose: {name} step")


def _line_point(multiple, strength, row, fit) -> dict:
    """One confirmation point: its multiple, strength, chi² and chi²'s standard error (``row``: a
    :func:`calibrate.optimize.summarize` row; ``fit``: (keys, measured, sigma, good, n_fills))."""
    keys, measured, sigma, good, n_fills = fit
    return {
        "multiple": multiple,
        "strength": float(strength),
        "chi2": point_chi2(row[0], keys, measured, sigma, good),
        "chi2_se": chi2_se(row[0], row[1], keys, measured, sigma, good, n_fills),
    }


def _record_line(entry: dict, tried: list, refit_dof: int) -> int:
    """Write a candidate's confirmation points and its best one into its ranking entry; the best's index."""
    b = int(np.argmin([t["chi2"] for t in tried]))
    entry["refit_points"] = [{**t, "chi2_dof": t["chi2"] / refit_dof} for t in tried]
    entry.update(
        refit_chi2=tried[b]["chi2"],
        refit_chi2_dof=tried[b]["chi2"] / refit_dof,
        refit_strength=tried[b]["strength"],
        refit_chi2_se=tried[b]["chi2_se"],
    )
    return b


def _static_bounds(study, name: str) -> tuple:
    """Where a static candidate's strength keeps every experiment valid: ``size_spread`` adds to each
    experiment's relative radius half-spread s0, and s0 + s must stay in [0, 0.9] (at 1 a radius reaches 0)."""
    if name != "size_spread":
        raise ParameterError(f"no confirmation range for the static candidate '{name}'")
    spreads = [float(e.radius_spread) for e in study.experiments]
    return (-min(spreads), 0.9 - max(spreads))


def _fit_present(study, model, optimizer, confirm, out, progress):
    """Step 1: the model's own free parameters fitted to the study (the optimiser of :mod:`calibrate.optimize`,
    its files under ``out/fit``). Returns (their names, the best theta [p], the fit's particle-steps, its
    number of evaluations); a model with nothing free, such as the bare presets, is tested as it stands:
    ([], [], 0, 0)."""
    present_names = list(model.free_parameters())
    theta_present = np.zeros(0)
    fit_cost, fit_evaluations = 0, 0
    if present_names:
        present = from_study(study, model, optimizer, confirm)
        present_names = list(present.space.names)
        bar = Progress(optimizer.iterations, progress, "diagnose: refit the model")
        try:
            meta = optimize(
                present,
                out / "fit",
                {"diagnose-fit": str(study.path), "model": str(model.path), "model_identity": model.identity()},
                progress=bar,
            )
        finally:
            bar.close()
        best = min(meta["history"], key=lambda h: h["loss"])
        theta_present = np.asarray(best["theta"], float)
        fit_cost = meta["cost"]["particle_steps"]
        fit_evaluations = len(meta["history"])
    return present_names, theta_present, fit_cost, fit_evaluations


def diagnose(
    study,
    model,
    out_dir,
    *,
    candidates=None,
    optimizer: OptimizerConfig,
    refit_iterations=None,
    seeds=None,
    progress=True,
    jacobian="complete-runs",
    budget_calibrations=BUDGET_CALIBRATIONS,
    tie_break_fills=TIE_BREAK_FILLS,
) -> dict:
    from jaxdem.study.catalog import get_entry

    from .config import ConfirmConfig

    if tie_break_fills < 0:
        raise ParameterError(f"tie_break_fills must be 0 (never) or a number of fills, got {tie_break_fills}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    candidates = list(candidates or default_candidates(model))
    # every candidate checked before anything runs: a known effect, not already on, with bounds to try it in
    traced, static, extra = [], [], []
    for c in candidates:
        try:
            entry = get_entry(c)
        except KeyError as e:
            raise ParameterError(f"candidate '{c}': {e.args[0]}") from None
        if c in model.effects:
            raise ParameterError(f"candidate '{c}' is already on in the model; a diagnosis tests absent effects")
        if entry.traced:
            traced.append(c)
            extra.append((c, candidate_bounds(c)))
        else:
            static.append(c)
    seeds = tuple(range(optimizer.seeds)) if seeds is None else tuple(seeds)
    confirm = ConfirmConfig(top=1, seeds=max(2, len(seeds)), full=False)
    cost = {"fit": 0, "score": 0, "refit": 0}

    # 1. re-fit the present model
    present_names, theta_present, cost["fit"], fit_evaluations = _fit_present(
        study, model, optimizer, confirm, out, progress
    )

    # 2. residuals and Jacobian at the fitted point, every candidate at 0
    if not traced and not present_names:
        raise ParameterError(
            "nothing to test against: the model has no free parameter and every candidate "
            f"({', '.join(candidates)}) is static; add a traced candidate (e.g. air_drag) or free a parameter"
        )
    full = from_study(study, model, optimizer, confirm, extra_effects=extra)
    # complete runs already done are read back when the diagnosis is rerun in the same folder (run_cache.py)
    cache = RunCache(
        out / "runs_cache",
        problem_identity(full, {"diagnose": str(study.path), "model_identity": model.identity()}),
    )
    theta0 = np.concatenate([theta_present, np.zeros(len(traced))])
    if jacobian == "surrogate":
        at = evaluate(full, theta0, seeds, progress=progress, desc="diagnose: score test")
    elif jacobian == "complete-runs":
        at = fd_evaluate(
            full, theta0, seeds, progress=progress, desc="diagnose: score test (complete runs)", cache=cache
        )
    else:
        raise ParameterError(f"jacobian must be 'complete-runs' or 'surrogate', got {jacobian!r}")
    cost["score"] += at["particle_steps"]
    keys = [k for k, _ in full.targets()]
    targets = dict(full.targets())
    measured = np.array([targets[k].value for k in keys])
    simulated = np.array([at["mean"].get(k, math.nan) for k in keys])
    sim_var = np.array([(at["std"].get(k, 0.0) or 0.0) ** 2 / len(seeds) for k in keys])
    sim_var = np.nan_to_num(sim_var)
    sigma = np.sqrt(np.array([targets[k].std for k in keys]) ** 2 + sim_var)
    good = np.isfinite(simulated)
    J = np.array([at["d"][k] for k in keys], float)
    for name in static:  # finite differences of complete runs, paired seeds
        shifted = _static_shift(study, model, optimizer, confirm, name, extra, theta0, seeds, progress)
        cost["score"] += shifted["particle_steps"]
        column = np.array(
            [(shifted["mean"].get(k, math.nan) - at["mean"].get(k, math.nan)) / SIZE_SPREAD_STEP for k in keys]
        )
        J = np.hstack([J, np.nan_to_num(column)[:, None]])
    names_all = present_names + traced + static
    residual = measured - simulated
    ranking = score_test(J[good], residual[good], sigma[good], present_names, traced + static, stats.ONE_SIDED)
    n_obs = int(good.sum())
    chi2 = float(np.sum((residual[good] / sigma[good]) ** 2))
    dof = max(1, n_obs - len(present_names))

    # 3. confirm with complete runs along each traced candidate's linearised fit (one batch for all)
    p0 = len(present_names)
    refit_dof = max(1, n_obs - p0 - 1)
    # one calibration's particle-steps, the yardstick of the budget (from the line runs below; without
    # traced candidates, from the score test's complete runs, one point per parameter plus the base)
    reference = None
    if jacobian == "complete-runs" and not traced:
        reference = calibration_reference(
            at["particle_steps"] / (1 + theta0.size), len(seeds), optimizer, fit_cost=cost["fit"]
        )
    by_name = {r["effect"]: r for r in ranking}
    best_theta = {}  # each traced candidate's best confirmation point, where the gradient refit starts
    if traced:
        lo, hi = full.space.arrays()
        points, owners, multiples = line_points(
            J[good][:, : p0 + len(traced)], sigma[good], present_names, traced, ranking, theta0, lo, hi
        )
        rows, steps = complete_runs(
            full, points, seeds, progress=progress, desc="diagnose: confirm along the fit", cache=cache
        )
        cost["refit"] += steps
        per_point = steps / len(points)
        reference = calibration_reference(per_point, len(seeds), optimizer, fit_cost=cost["fit"])
        for k, name in enumerate(traced):
            entry = by_name[name]
            # the range it was tried in, kept where every experiment stays valid (problem._within_domain):
            # what diagnosis.md tells the user to calibrate it within
            entry["bounds"] = [float(lo[p0 + k]), float(hi[p0 + k])]
            mine = [i for i in range(len(points)) if owners[i] == k]
            # chi² with the same sigma as the statistic above (measurement and simulation variance), so that
            # "it lowers chi²/dof" compares like with like
            fit = (keys, measured, sigma, good, len(seeds))
            tried = [_line_point(multiples[i], points[i][p0 + k], rows[i], fit) for i in mine]
            best_theta[name] = points[mine[_record_line(entry, tried, refit_dof)]]
        # 3a. extend the leading significant candidate's line while its best point is the largest step
        mark_significant(ranking, stats.ALPHA)
        significant = [by_name[n] for n in traced if by_name[n]["significant"]]
        # the gradient refit of 3b still to come: as many evaluations per candidate as it has iterations,
        # each costing what one evaluation of the fit did
        reserved = _refit_iterations(refit_iterations, optimizer, present_names) * _refit_iteration_cost(
            cost["fit"], fit_evaluations, len(traced)
        )
        for _ in range(MAX_LINE_EXTENSIONS if significant else 0):
            lead = min(significant, key=lambda e: e["refit_chi2"])
            k = traced.index(lead["effect"])
            col = p0 + k
            m = extension_multiple(
                lead["refit_points"], lead["p_value"], lead["holm_level"], refit_dof, (lo[col], hi[col])
            )
            if m is None:
                break
            ext, _, ext_multiples = line_points(
                J[good][:, : p0 + len(traced)],
                sigma[good],
                present_names,
                traced,
                ranking,
                theta0,
                lo,
                hi,
                multiples=(m,),
                only=[lead["effect"]],
            )
            if not len(ext) or any(np.array_equal(ext[0], q) for q in points):
                break
            if not affordable(sum(cost.values()), per_point, reserved, reference, budget_calibrations):
                lead["extension_skipped"] = (
                    f"a run at {m:g}x would take the diagnosis past {budget_calibrations:g} calibrations' worth "
                    f"of particle-steps ({budget_calibrations * reference:.3g})"
                )
                break
            rows, steps = complete_runs(
                full, ext, seeds, progress=progress, desc=f"diagnose: extend {lead['effect']} to {m:g}x", cache=cache
            )
            cost["refit"] += steps
            chi2_m = point_chi2(rows[0][0], keys, measured, sigma, good)
            se_m = chi2_se(rows[0][0], rows[0][1], keys, measured, sigma, good, len(seeds))
            point = {"multiple": ext_multiples[0], "strength": float(ext[0][col]), "chi2": chi2_m, "chi2_se": se_m}
            lead["refit_points"].append({**point, "chi2_dof": chi2_m / refit_dof})
            points = np.vstack([points, ext[:1]])
            if chi2_m < lead["refit_chi2"]:
                lead.update(
                    refit_chi2=chi2_m,
                    refit_chi2_dof=chi2_m / refit_dof,
                    refit_strength=point["strength"],
                    refit_chi2_se=se_m,
                )
                best_theta[lead["effect"]] = ext[0]

    # 3a'. a static candidate (size_spread) is confirmed like a traced one, by complete runs along its
    # linearised fit; each strength is its own problem (the radii are static arrays), each one batch per
    # experiment over the same fills, the traced candidates at zero
    if static:
        lo_s, hi_s = full.space.arrays()
        static_lo, static_hi = zip(*(_static_bounds(study, n) for n in static), strict=True)
        ext_lo, ext_hi = np.concatenate([lo_s, static_lo]), np.concatenate([hi_s, static_hi])
        theta_ext = np.concatenate([theta0, np.zeros(len(static))])
        n_traced = p0 + len(traced)
        if not traced:
            per_point = at["particle_steps"] / (1 + theta0.size)  # one point of the score test's batch
        for j, name in enumerate(static):
            entry = by_name[name]
            col = n_traced + j
            entry["bounds"] = [float(ext_lo[col]), float(ext_hi[col])]
            pts, _, mults = line_points(
                J[good], sigma[good], present_names, traced + static, ranking, theta_ext, ext_lo, ext_hi, only=[name]
            )
            if not affordable(sum(cost.values()), per_point * len(pts), 0.0, reference, budget_calibrations):
                entry["confirmation_skipped"] = (
                    f"its {len(pts)} complete runs would take the diagnosis past {budget_calibrations:g} "
                    "calibrations' worth of particle-steps"
                )
                continue
            tried = []
            for point, m in zip(pts, mults, strict=True):
                strength = float(point[col])
                shifted = from_study(study, model.with_effect(name, strength), optimizer, confirm, extra_effects=extra)
                own_cache = RunCache(
                    out / "runs_cache",
                    problem_identity(shifted, {"diagnose": str(study.path), "model_identity": model.identity()}),
                )
                rows, steps = complete_runs(
                    shifted,
                    point[None, :n_traced],
                    seeds,
                    progress=progress,
                    desc=f"diagnose: confirm {name} at {strength:.3g}",
                    cache=own_cache,
                )
                cost["refit"] += steps
                tried.append(_line_point(m, strength, rows[0], (keys, measured, sigma, good, len(seeds))))
            if tried:
                _record_line(entry, tried, refit_dof)

    # 3b. with free present parameters, polish each candidate's best point with a short gradient refit
    # (all candidates in one batch: start k frees candidate k only)
    refit_iterations = _refit_iterations(refit_iterations, optimizer, present_names)
    refit_cut = None
    if traced and refit_iterations > 0 and fit_evaluations:
        # as many iterations as the budget leaves room for (each one evaluation per candidate, costed
        # like one of the fit); the extensions above already kept the requested refit inside it
        per_iteration = _refit_iteration_cost(cost["fit"], fit_evaluations, len(traced))
        room = _budget_room(cost, reference, budget_calibrations)
        if room is not None and room < refit_iterations * per_iteration:
            refit_cut = {"requested": refit_iterations, "run": max(0, int(room // per_iteration))}
            refit_iterations = refit_cut["run"]
    if traced and refit_iterations > 0:
        refit_opt = dataclasses.replace(optimizer, starts=len(traced), iterations=refit_iterations)
        refit = from_study(study, model, refit_opt, confirm, extra_effects=extra)
        P = refit.space.size
        start = np.array([best_theta[name] for name in traced])
        fixed = np.full((len(traced), P), np.nan)
        for k in range(len(traced)):
            for j in range(len(traced)):
                if j != k:
                    fixed[k, p0 + j] = 0.0
        bar = Progress(refit_iterations, progress, f"diagnose: refit with each of {len(traced)} candidates")
        try:
            meta = optimize(
                refit,
                out / "refit",
                {"diagnose-refit": str(study.path), "candidates": traced, "model_identity": model.identity()},
                bar,
                start_points=start,
                fixed=fixed,
            )
        finally:
            bar.close()
        cost["refit"] += meta["cost"]["particle_steps"]
        for k, name in enumerate(traced):
            entry = by_name[name]
            for h in meta["history"]:
                if h["start"] != k:
                    continue
                chi2_h = point_chi2(h["observables"], keys, measured, sigma, good)
                if chi2_h < entry["refit_chi2"]:
                    se_h = chi2_se(h["observables"], h["observables_std"], keys, measured, sigma, good, len(seeds))
                    entry.update(
                        refit_chi2=chi2_h,
                        refit_chi2_dof=chi2_h / refit_dof,
                        refit_strength=h["theta"][p0 + k],
                        refit_chi2_se=se_h,
                    )
                    best_theta[name] = np.asarray(h["theta"], float)
    for entry in ranking:
        entry.setdefault("refit_chi2_dof", None)
        entry.setdefault("refit_strength", None)
        entry["method"] = (
            "finite difference" if entry["effect"] in static or jacobian == "complete-runs" else "windowed surrogate"
        )

    chi2_dof = chi2 / dof
    threshold = stats.ALPHA / max(1, len(ranking))  # Holm's first level: no candidate is significant above it
    for entry in ranking:
        entry.setdefault("refit_chi2", None)
        entry.setdefault("refit_points", [])
        # what adding the effect does to chi2/dof: the confirmation runs where there are any, else the
        # linearised fit (chi² drops by exactly the statistic)
        entry["fitted_chi2_dof"] = (
            entry["refit_chi2_dof"]
            if entry["refit_chi2_dof"] is not None
            else max(chi2 - entry["statistic"], 0.0) / refit_dof
        )
    ranking[:] = rank(ranking, stats.ALPHA)
    close = rivals(J[good], sigma[good], present_names, ranking, traced + static)
    tie = None
    if close and tie_break_fills and ranking[0]["significant"]:
        tie = tie_break(
            full,
            ranking,
            close,
            best_theta,
            seeds,
            tie_break_fills,
            (keys, measured, sigma, good),
            refit_dof,
            per_fill=per_point / len(seeds) if traced else 0.0,
            room=_budget_room(cost, reference, budget_calibrations),
            progress=progress,
            cache=cache,
        )
        if "particle_steps" in tie:
            cost["tie_break"] = tie["particle_steps"]
            ranking[:] = rank(ranking, stats.ALPHA)
            close = rivals(J[good], sigma[good], present_names, ranking, traced + static)
    top = ranking[0] if ranking else None
    verdict = "none"
    if top is not None and top["significant"] and top["fitted_chi2_dof"] < chi2_dof:
        verdict = top["effect"]
    summary = {**_cost_summary(cost, reference, budget_calibrations), "refit_iterations_cut": refit_cut}
    result = {
        "study": str(study.path),
        "model": str(model.path) if model.path else None,
        "chi2": chi2,
        "chi2_dof": chi2_dof,
        "dof": dof,
        "n_measured": n_obs,
        "present_parameters": dict(zip(present_names, theta_present.tolist(), strict=True)),
        "ranking": ranking,
        "verdict": verdict,
        # other candidates the data cannot tell from the top one (see rivals); [] when it stands alone
        "rivals": close if verdict != "none" else [],
        # the contenders run again over more fills when rivals remained (None: there were none)
        "tie_break": tie,
        "alpha": stats.ALPHA,
        "threshold_p": threshold,
        "significance": "Holm step-down: the i-th smallest p (from 0) below alpha / (K - i); see holm_level",
        "residuals": {
            k: {"measured": float(m), "simulated": float(s), "sigma": float(g)}
            for k, m, s, g in zip(keys, measured, simulated, sigma, strict=True)
        },
        "jacobian": {"rows": keys, "columns": names_all, "values": J.tolist()},
        "jacobian_method": jacobian,
        "cost": summary,
        "seeds": list(seeds),
        "explanation": explain(ranking, verdict, chi2_dof, threshold, close, tie) + "\n\n" + _cost_words(summary),
        **provenance(),
    }
    write_json(out / "diagnosis.json", result)
    _plot(out / "diagnosis.png", ranking, threshold, chi2_dof, LINE_MULTIPLES)
    (out / "diagnosis.md").write_text(result["explanation"] + "\n")
    return result


__all__ = [
    "ALPHA",
    "BUDGET_CALIBRATIONS",
    "DEFAULT_BOUNDS",
    "GOOD_FIT_CHI2_DOF",
    "LINE_MULTIPLES",
    "MAX_LINE_EXTENSIONS",
    "REVERSE_MULTIPLE",
    "ONE_SIDED",
    "RIVAL_MARGIN",
    "SIZE_SPREAD_STEP",
    "TIE_BREAK_FILLS",
    "affordable",
    "calibration_reference",
    "chi2_se",
    "complete_runs",
    "default_candidates",
    "diagnose",
    "evaluate",
    "explain",
    "extension_multiple",
    "fd_evaluate",
    "line_points",
    "rank",
    "recommended_strength",
    "rivals",
    "score_test",
    "tie_break",
]
