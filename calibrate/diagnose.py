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
   the same fill seeds in one batch per experiment (:func:`fd_evaluate`);
   ``jacobian="surrogate"``: the windowed forward-mode surrogate of the
   calibration, which is cheaper but sees only its short windows and
   under-reads effects that act along the whole fall by 20-50x (measured on
   ``small_air_drag``, see :func:`fd_evaluate`). Static effects
   (``size_spread``) always by a finite difference of complete runs;
3. computes Rao's score test for each candidate: with ``W = diag(1/σ²)``
   (σ² = measurement variance + simulation variance of the seed mean),
   ``U = Jᵀ W r``, ``I = Jᵀ W J``, the efficient score of candidate k given
   the re-fitted present parameters ``U*ₖ = Uₖ - I_kp I_pp⁻¹ U_p`` and its
   variance ``Vₖ = I_kk - I_kp I_pp⁻¹ I_pk``; ``z = U* / √V``. Under "the
   effect is absent" z ~ N(0, 1). Effects whose strength can only be positive
   (air drag, cohesion from zero) are tested one-sided (p = Φ(-z)), the
   others two-sided (p = 2Φ(-|z|)); the reported statistic is z²;
4. confirms with complete runs (all candidates and points in one batch per
   experiment, over the score test's fills): for each traced candidate, the
   linearised single-effect fit (strength ``U*/V``, the present parameters
   moved by ``-I_pp⁻¹ I_pk U*/V``) at 0.5, 1 and 2 times its step
   (:func:`line_points`); the best point gives ``refit_chi2_dof`` and
   ``refit_strength`` (all of them: ``refit_points``). While the leading
   significant candidate's best point is its largest step and its chi²/dof is
   above 1.5, its line goes on at 4x, then 8x (:func:`extension_multiple`:
   one more complete run per experiment each, only when needed, and only while the diagnosis stays
   within ``budget_calibrations`` calibrations' worth of particle-steps: :func:`calibration_reference`,
   reported in ``cost``). With free present
   parameters a short gradient refit from that point follows (``refit_iterations``);
5. ranks the significant candidates (p < ``alpha / K``, Bonferroni over the K
   candidates, alpha = 0.05) by the chi²/dof that adding each reaches
   (``fitted_chi2_dof``: the confirmation runs, for static candidates the
   linearised fit), the others after them by p (:func:`rank`), and says
   ``verdict``: the first if it is significant and lowers χ²/dof, else ``none``.
   Why the confirmation decides the order: the score is a slope at zero, and on
   small_air_drag a steeper but worse-fitting effect outscored the hidden one;
6. when other candidates remain within the noise of the top one (:func:`rivals`),
   runs the best points of the top one and of those rivals again over
   ``tie_break_fills`` fills (the line's fills and fresh ones, one batch per
   experiment, as many as the budget leaves room for), replaces their chi² by
   these better-averaged ones and ranks again (:func:`tie_break`).

Costs are counted in simulated particle-steps like every job.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxdem.errors import ParameterError
from jaxdem.io.results import provenance, write_json

from .config import OptimizerConfig
from .fd_jacobian import FD_STEP, fd_points  # noqa: F401 (FD_STEP: the step fd_evaluate takes)
from .optimize import optimize, summarize
from .problem import from_study
from .progress import Progress
from .rollout import WindowGradient, forward, observable_sensitivities, run_points, window_starts
from .scene import build_scene, member_theta

ALPHA = 0.05
ONE_SIDED = {"air_drag": True, "cohesion": True}  # strength >= 0 when the base has none of it
# strength bounds of each candidate in the refits (catalog units); also what calibrate.proof adds
DEFAULT_BOUNDS = {
    "rolling_friction": (-0.1, 0.3),
    "cohesion": (0.0, 0.5),  # sqrt(J/m²)
    "air_drag": (0.0, 20.0),  # drag coefficient on the sphere's cross-section (flakes: up to ~10)
    "wall_friction": (-0.5, 0.4),
}
SIZE_SPREAD_STEP = 0.1
# what a diagnosis may spend, in calibrations of the study with the same optimiser (issue #5's target);
# only the optional parts (line extensions, the gradient refit's iterations) are cut to fit it
# (see calibration_reference, affordable)
BUDGET_CALIBRATIONS = 3.0
RIVAL_MARGIN = 4.0  # chi² gap below which another candidate fits the misfit as well as the top one
# when rivals remain, the best points of the top candidate and of its rivals are run again over this many
# fills (the line's fills included), inside the budget (tie_break); 0: never
TIE_BREAK_FILLS = 6


def default_candidates(model) -> list:
    from jaxdem.study.catalog import CATALOG

    return [name for name in CATALOG if name not in model.effects]


def evaluate(problem, theta, seeds, *, gradients=True, progress=False, desc="evaluate") -> dict:
    """Mean observables (keys of the problem), their std over seeds, d(mean)/d(theta) and the cost, at one point."""
    from tqdm import tqdm

    o = problem.optimizer
    theta = np.asarray(theta, float)[None, :]
    per_task, cost = [], 0
    bar = tqdm(problem.tasks, desc=desc, unit="experiment", disable=not progress, dynamic_ncols=True)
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


LINE_MULTIPLES = (0.5, 1.0, 2.0)  # confirmation runs at these multiples of the linearised fit (line_points)
# the leading candidate's line is extended (x2 per round, at most this many rounds) while its best point is
# the largest step tried and its chi²/dof is still above GOOD_FIT_CHI2_DOF (extension_multiple)
MAX_LINE_EXTENSIONS = 2
GOOD_FIT_CHI2_DOF = 1.5


def fd_evaluate(problem, theta, seeds, *, progress=False, desc="evaluate") -> dict:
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
    rows, cost = complete_runs(problem, points, seeds, progress=progress, desc=desc)
    mean, std = rows[0][0], rows[0][1]
    # a value missing at the base or a shifted point gives a zero slope (the observable is left out)
    d = {}
    for key in mean:
        slopes = [(rows[k + 1][0].get(key, math.nan) - mean[key]) / steps[k] for k in range(P)]
        d[key] = np.nan_to_num(slopes, nan=0.0, posinf=0.0, neginf=0.0).tolist()
    return {"mean": mean, "std": std, "loss": rows[0][2], "d": d, "particle_steps": cost}


def complete_runs(problem, points, seeds, *, progress=False, desc="complete runs"):
    """Complete runs of every point (rows of ``points`` [N, P]) over the same fill seeds, one batch per
    experiment; returns (:func:`calibrate.optimize.summarize` rows, one per point; particle-steps)."""
    points = np.atleast_2d(np.asarray(points, float))
    per_task, cost = run_points(problem, points, seeds, progress=progress, desc=desc)
    return summarize(problem, [(obs, None) for obs in per_task], len(points), len(seeds)), cost


def line_points(J, sigma, present: list, candidates: list, ranking: list, theta0, lo, hi, multiples=None, only=None):
    """The points of the confirmation runs: for each candidate k (those named in ``only``, default all),
    the linearised single-effect fit scaled by each of ``multiples`` (default ``LINE_MULTIPLES``).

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
    factors, points, owners, multiples = tuple(LINE_MULTIPLES if multiples is None else multiples), [], [], []
    for k, name in enumerate(candidates):
        if only is not None and name not in only:
            continue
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

    Why: the linearised step under-reads effects that act nonlinearly (session 10: drag at 4.2 against
    the truth's 8 on small_air_drag, where the 2x point happened to land near it); a truth further out
    than 2x would otherwise leave the hidden effect fitting worse than a rival and lose the ranking."""
    if p_value >= threshold or len(tried) < 2:
        return None
    by_multiple = sorted(tried, key=lambda t: t["multiple"])
    last, before = by_multiple[-1], by_multiple[-2]
    best = min(tried, key=lambda t: t["chi2"])
    if best is not last or not last["chi2"] < before["chi2"] or last["chi2"] / dof <= GOOD_FIT_CHI2_DOF:
        return None
    if bounds is not None:
        lo, hi = bounds
        width = hi - lo
        if min(abs(last["strength"] - lo), abs(hi - last["strength"])) <= 1e-5 * width:
            return None
    return 2.0 * last["multiple"]


def calibration_reference(per_point: float, n_seeds: int, optimizer, *, fit_cost=None, confirm_seeds=3) -> float:
    """The particle-steps of one calibration of the study (``jaxdem calibrate --study``) with ``optimizer``:
    its optimisation plus the before/after compare over ``confirm_seeds`` fresh fills.

    ``per_point``: the measured cost of one point's complete runs over the diagnosis's ``n_seeds`` fills
    and every experiment. The optimisation is ``fit_cost`` where the diagnosis re-fitted the model (that
    fit is the same optimiser on the same study), else ``iterations x starts`` such points (a lower
    bound: a calibration's gradient windows come on top). ``jaxdem calibrate --study`` reports its
    optimisation in ``cost``; its two compare runs are the ``2 x confirm_seeds`` fills added here."""
    per_fill = per_point / max(1, n_seeds)
    optimisation = fit_cost if fit_cost else optimizer.iterations * optimizer.starts * per_fill * optimizer.seeds
    return float(optimisation + 2 * confirm_seeds * per_fill)


def affordable(spent: float, extra: float, reserved: float, reference: float, budget=BUDGET_CALIBRATIONS) -> bool:
    """Whether ``extra`` particle-steps more (with ``reserved`` still to come) keep the diagnosis within
    ``budget`` calibrations of ``reference`` each; no budget (None or <= 0) affords everything."""
    if budget is None or budget <= 0 or not reference:
        return True
    return spent + extra + reserved <= budget * reference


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


def rank(entries: list, threshold: float) -> list:
    """Best first: the candidates whose score test is significant (p < ``threshold``) by the chi²/dof
    that adding each reaches (``fitted_chi2_dof``: the confirmation runs, else the linearised fit), then
    the others by p-value.

    Why not by p alone: the score is a slope at zero strength, and effects that act nonlinearly (drag
    grows along the fall) can be outscored by others whose slope is steeper but whose fit is worse.
    On small_air_drag (session 9) cohesion outscored the hidden drag (z² 114 against 71) while its own
    complete runs left chi²/dof at 5.0."""
    significant = sorted(
        (e for e in entries if e["p_value"] < threshold), key=lambda e: (e["fitted_chi2_dof"], e["p_value"])
    )
    rest = sorted((e for e in entries if e["p_value"] >= threshold), key=lambda e: e["p_value"])
    return significant + rest


def rivals(J, sigma, present: list, ranking: list, candidates: list, margin=None, significance=None) -> list:
    """The candidates that explain the misfit about as well as the best-ranked one.

    The gap between two single-effect models is the difference of their fitted chi² (``refit_chi2``
    of the confirmation runs) where both have one; otherwise that of the linearised model, where
    fitting candidate k alone (present parameters re-fitted) lowers chi2 by exactly its statistic z_k²
    (tests/test_diagnose.py), so the gap is z_top² - z_k². Below ``margin`` (default ``RIVAL_MARGIN``,
    4: the data prefer the top one by less than "2 sigma") the data do not tell them apart; nor when
    the gap of confirmed chi² is below twice its simulation noise, for a candidate significant by its own test (p below
    ``significance``, default the verdict's alpha / K) (``gap_noise``, from each point's ``refit_chi2_se``,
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
    if significance is None:  # Bonferroni over the candidates, as for the verdict
        significance = ALPHA / len(ranking)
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
            if entry["p_value"] < significance:
                noise = 2.0 * math.hypot(top.get("refit_chi2_se") or 0.0, entry.get("refit_chi2_se") or 0.0)
        else:
            gap = top["statistic"] - entry["statistic"]
        if gap >= max(margin, noise) or entry["p_value"] >= 0.5:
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
    seeds = tuple(range(optimizer.seeds)) if seeds is None else tuple(seeds)
    confirm = ConfirmConfig(top=1, seeds=max(2, len(seeds)), full=False)
    cost = {"fit": 0, "score": 0, "refit": 0}

    # 1. re-fit the present model
    # (a model with nothing free, such as the bare presets, is tested as it stands)
    present_names = list(model.free_parameters())
    theta_present = np.zeros(0)
    fit_evaluations = 0
    if present_names:
        present = from_study(study, model, optimizer, confirm)
        present_names = list(present.space.names)
        bar = Progress(optimizer.iterations, progress, "diagnose: refit the model")
        try:
            meta = optimize(
                present, out / "fit", {"diagnose-fit": str(study.path), "model": str(model.path)}, progress=bar
            )
        finally:
            bar.close()
        best = min(meta["history"], key=lambda h: h["loss"])
        theta_present = np.asarray(best["theta"], float)
        cost["fit"] = meta["cost"]["particle_steps"]
        fit_evaluations = len(meta["history"])

    # 2. residuals and Jacobian at the fitted point, every candidate at 0
    traced = [c for c in candidates if get_entry(c).traced]
    if not traced and not present_names:
        raise ParameterError(
            "nothing to test against: the model has no free parameter and every candidate "
            f"({', '.join(candidates)}) is static; add a traced candidate (e.g. air_drag) or free a parameter"
        )
    static = [c for c in candidates if not get_entry(c).traced]
    extra = [(c, DEFAULT_BOUNDS.get(c, (-1.0, 1.0))) for c in traced]
    full = from_study(study, model, optimizer, confirm, extra_effects=extra)
    theta0 = np.concatenate([theta_present, np.zeros(len(traced))])
    if jacobian == "surrogate":
        at = evaluate(full, theta0, seeds, progress=progress, desc="diagnose: score test")
    elif jacobian == "complete-runs":
        at = fd_evaluate(full, theta0, seeds, progress=progress, desc="diagnose: score test (complete runs)")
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
    ranking = score_test(J[good], residual[good], sigma[good], present_names, traced + static, ONE_SIDED)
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
        rows, steps = complete_runs(full, points, seeds, progress=progress, desc="diagnose: confirm along the fit")
        cost["refit"] += steps
        per_point = steps / len(points)
        reference = calibration_reference(per_point, len(seeds), optimizer, fit_cost=cost["fit"])
        for k, name in enumerate(traced):
            entry = by_name[name]
            mine = [i for i in range(len(points)) if owners[i] == k]
            # chi² with the same sigma as the statistic above (measurement and simulation variance), so that
            # "it lowers chi²/dof" compares like with like
            tried = [
                {
                    "multiple": multiples[i],
                    "strength": float(points[i][p0 + k]),
                    "chi2": _chi2(rows[i][0], keys, measured, sigma, good),
                    "chi2_se": chi2_se(rows[i][0], rows[i][1], keys, measured, sigma, good, len(seeds)),
                }
                for i in mine
            ]
            b = int(np.argmin([t["chi2"] for t in tried]))
            entry["refit_points"] = [{**t, "chi2_dof": t["chi2"] / refit_dof} for t in tried]
            entry["refit_chi2"] = tried[b]["chi2"]
            entry["refit_chi2_dof"] = tried[b]["chi2"] / refit_dof
            entry["refit_strength"] = tried[b]["strength"]
            entry["refit_chi2_se"] = tried[b]["chi2_se"]
            best_theta[name] = points[mine[b]]
        # 3a. extend the leading significant candidate's line while its best point is the largest step
        threshold = ALPHA / max(1, len(ranking))
        significant = [by_name[n] for n in traced if by_name[n]["p_value"] < threshold]
        # the gradient refit of 3b still to come: as many evaluations per candidate as it has iterations,
        # each costing what one evaluation of the fit did
        reserved = _refit_iterations(refit_iterations, optimizer, present_names) * _refit_iteration_cost(
            cost["fit"], fit_evaluations, len(traced)
        )
        for _ in range(MAX_LINE_EXTENSIONS if significant else 0):
            lead = min(significant, key=lambda e: e["refit_chi2"])
            k = traced.index(lead["effect"])
            col = p0 + k
            m = extension_multiple(lead["refit_points"], lead["p_value"], threshold, refit_dof, (lo[col], hi[col]))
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
                full, ext, seeds, progress=progress, desc=f"diagnose: extend {lead['effect']} to {m:g}x"
            )
            cost["refit"] += steps
            chi2_m = _chi2(rows[0][0], keys, measured, sigma, good)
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
                {"diagnose-refit": str(study.path), "candidates": traced},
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
                chi2_h = _chi2(h["observables"], keys, measured, sigma, good)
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
    threshold = ALPHA / max(1, len(ranking))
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
    ranking[:] = rank(ranking, threshold)
    close = rivals(J[good], sigma[good], present_names, ranking, traced + static)
    tie = None
    if close and tie_break_fills and ranking[0]["p_value"] < threshold:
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
        )
        if "particle_steps" in tie:
            cost["tie_break"] = tie["particle_steps"]
            ranking[:] = rank(ranking, threshold)
            close = rivals(J[good], sigma[good], present_names, ranking, traced + static)
    top = ranking[0] if ranking else None
    verdict = "none"
    if top is not None and top["p_value"] < threshold and top["fitted_chi2_dof"] < chi2_dof:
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
        "alpha": ALPHA,
        "threshold_p": threshold,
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
    _plot(out / "diagnosis.png", ranking, threshold, chi2_dof)
    (out / "diagnosis.md").write_text(result["explanation"] + "\n")
    return result


def tie_break(
    full, ranking, close, best_theta, seeds, n_fills, chi2_args, refit_dof, *, per_fill, room, progress=False
) -> dict:
    """Run the best points of the top candidate and of its rivals again over ``n_fills`` fills.

    The line's chi² of each contender is a mean over the line's few fills (two by default), and rivals
    are candidates whose gap to the top one is within that noise (:func:`rivals`); more fills of the
    same points shrink the noise by sqrt(fills), so the data can decide where the line could not. The
    fills are the line's seeds followed by fresh ones; all contenders in one batch per experiment.
    ``per_fill``: the particle-steps of one point over one fill in the line's batch (the cost estimate);
    ``room``: the particle-steps the budget has left (None: no cap): fewer fills are run where it asks
    for it, none when that would add no fill to the line's. Updates the contenders' ``refit_chi2``,
    ``refit_chi2_dof``, ``refit_chi2_se``, ``fitted_chi2_dof`` (the line's value kept in
    ``tie_break``) and returns what ran: {candidates, seeds, fills, particle_steps}, or {candidates,
    skipped} with the reason."""
    keys, measured, sigma, good = chi2_args
    names = [e for e in [ranking[0]["effect"]] + [r["effect"] for r in close] if e in best_theta]
    if len(names) < 2:
        return {"candidates": names, "skipped": "fewer than two contenders have complete runs to repeat"}
    n = n_fills
    if room is not None and per_fill > 0:
        n = min(n, int(max(room, 0.0) // (len(names) * per_fill)))
    if n <= len(seeds):
        return {
            "candidates": names,
            "skipped": f"the budget leaves room for {max(n, 0)} fills per contender, no more than the "
            f"line's {len(seeds)}",
        }
    seeds_tb = tuple(seeds) + tuple(range(max(seeds) + 1, max(seeds) + 1 + n - len(seeds)))
    points = np.array([best_theta[e] for e in names])
    rows, steps = complete_runs(full, points, seeds_tb, progress=progress, desc=f"diagnose: tie-break over {n} fills")
    by_name = {e["effect"]: e for e in ranking}
    for i, name in enumerate(names):
        entry = by_name[name]
        chi2 = _chi2(rows[i][0], keys, measured, sigma, good)
        se = chi2_se(rows[i][0], rows[i][1], keys, measured, sigma, good, n)
        entry["tie_break"] = {
            "fills": n,
            "line_chi2_dof": entry["refit_chi2_dof"],
            "line_chi2_se": entry.get("refit_chi2_se"),
            "chi2_dof": chi2 / refit_dof,
            "chi2_se": se,
        }
        entry.update(
            refit_chi2=chi2, refit_chi2_dof=chi2 / refit_dof, refit_chi2_se=se, fitted_chi2_dof=chi2 / refit_dof
        )
    return {"candidates": names, "seeds": list(seeds_tb), "fills": n, "particle_steps": int(steps)}


def _budget_room(cost: dict, reference, budget):
    """Particle-steps the budget has left after what ``cost`` has spent (None: no budget or no yardstick)."""
    return budget * reference - sum(cost.values()) if budget and reference else None


def _refit_iteration_cost(fit_cost, fit_evaluations: int, n_candidates: int) -> float:
    """Particle-steps of one gradient-refit iteration: one evaluation per candidate, each costed like one
    of the fit's (0 without a fit: no refit runs)."""
    return n_candidates * fit_cost / fit_evaluations if fit_evaluations else 0.0


def _refit_iterations(refit_iterations, optimizer, present_names) -> int:
    if refit_iterations is None:
        return max(2, optimizer.iterations // 3) if present_names else 0
    return int(refit_iterations)


def _cost_summary(cost: dict, reference, budget) -> dict:
    total = int(sum(cost.values()))
    return {
        **cost,
        "particle_steps": total,
        "calibration_particle_steps": reference,
        "calibrations": total / reference if reference else None,
        "budget_calibrations": budget,
    }


def _cost_words(cost: dict) -> str:
    words = f"Cost: {cost['particle_steps']:.3g} particle-steps"
    if cost.get("calibrations") is not None:
        words += (
            f", {cost['calibrations']:.2f} calibrations of this study with the same optimiser "
            f"({cost['calibration_particle_steps']:.3g} each; "
            + (f"budget {cost['budget_calibrations']:g})" if cost.get("budget_calibrations") else "no budget)")
        )
    cut = cost.get("refit_iterations_cut")
    if cut:
        words += f"; the budget cut the gradient refit from {cut['requested']} to {cut['run']} iterations"
    return words + "."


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


def _chi2(observables: dict, keys, measured, sigma, good) -> float:
    simulated = np.array([observables.get(k, math.nan) for k in keys], float)
    r = (measured - simulated) / sigma
    use = good & np.isfinite(r)
    return float(np.sum(r[use] ** 2)) if use.any() else math.inf


def _static_shift(study, model, optimizer, confirm, name, extra, theta0, seeds, progress=False) -> dict:
    """Complete runs with the static effect ``name`` stepped, the traced candidates at zero as in ``theta0``.

    (The traced candidates keep the problem's parameter space non-empty when the model itself has
    nothing free; at strength zero they change nothing.)
    """
    shifted_model = model.with_effect(name, SIZE_SPREAD_STEP)
    problem = from_study(study, shifted_model, optimizer, confirm, extra_effects=extra)
    return evaluate(problem, theta0, seeds, gradients=False, progress=progress, desc=f"diagnose: {name} step")


def explain(ranking: list, verdict: str, chi2_dof: float, threshold: float, close: list = (), tie=None) -> str:
    lines = [f"The fitted model has chi2/dof = {chi2_dof:.2f}."]
    if tie and "particle_steps" in tie:
        by_name = {e["effect"]: e for e in ranking}
        moved = ", ".join(
            f"'{n}' {by_name[n]['tie_break']['line_chi2_dof']:.2f} -> {by_name[n]['tie_break']['chi2_dof']:.2f}"
            for n in tie["candidates"]
        )
        lines.append(
            f"The line's runs left {len(tie['candidates']) - 1} rival(s) within the simulation noise of the top "
            f"candidate, so their best points were run again over {tie['fills']} fills (chi2/dof over "
            f"the line's fills -> over {tie['fills']}): {moved}; the ranking below uses the latter."
        )
    elif tie:
        lines.append(f"Rivals remained, but they were not run again over more fills: {tie['skipped']}.")
    if verdict == "none":
        lines.append(
            f"No missing effect stands out: no candidate's score test reaches p < {threshold:.3g} "
            "(5 % after Bonferroni over the candidates) with a refit that lowers chi2/dof."
        )
    elif len(ranking) > 1 and ranking[0]["statistic"] < max(e["statistic"] for e in ranking):
        steepest = max(ranking, key=lambda e: e["statistic"])
        lines.append(
            f"Ranked by the chi2/dof each significant candidate reaches when added: '{verdict}' fits better "
            f"than '{steepest['effect']}', whose score at zero strength is larger (z = {steepest['z']:.2f}) "
            f"but whose runs reached only chi2/dof = {steepest['fitted_chi2_dof']:.2f}."
        )
    if verdict != "none":
        top = ranking[0]
        direction = "positive" if top["z"] > 0 else "negative"
        lo, hi = DEFAULT_BOUNDS.get(verdict, (-1.0, 1.0))
        guess = recommended_strength(top, (lo, hi))
        lines.append(
            f"The misfit points to '{verdict}': score z = {top['z']:.2f} (p = {top['p_value']:.2g}), "
            f"a {direction} strength would reduce it; the linearised fit puts it at {_g(top.get('one_step_strength'))}"
            f"{_confirmation(top)}. Add it to model.toml and run jaxdem calibrate on the study:"
        )
        lines += ["", "```toml", f"[effects.{verdict}]", f"strength = {guess:.4g}", f"bounds = [{lo:g}, {hi:g}]", "```"]
        if close:
            names = ", ".join(
                f"'{r['effect']}' (chi2 gap {r['statistic_gap']:.2g}"
                + (f", twice its simulation noise {r['gap_noise']:.2g}" if r.get("gap_noise") else "")
                + f", pattern correlation {_g(r['pattern_correlation'])})"
                for r in close
            )
            lines += [
                "",
                f"**Not decisive:** {names} would explain the misfit about as well (a fit with either leaves "
                f"chi2 within {RIVAL_MARGIN:g}, or within twice the simulation noise of the two chi² values, "
                "of the other). Before trusting "
                f"'{verdict}', add experiments whose conditions move these effects differently (fall "
                "height, particle size, outlet), or calibrate each and compare on fresh seeds.",
            ]
    lines.append("")
    lines.append("| effect | z | p | one-step strength | refit chi2/dof | refit strength | method |")
    lines.append("|---|---|---|---|---|---|---|")
    for e in ranking:
        rc = "-" if e["refit_chi2_dof"] is None else f"{e['refit_chi2_dof']:.2f}"
        rs = _g(e["refit_strength"])
        lines.append(
            f"| {e['effect']} | {e['z']:.2f} | {e['p_value']:.2g} | {_g(e.get('one_step_strength'))} | {rc} | {rs} "
            f"| {e['method']} |"
        )
    return "\n".join(lines)


def _confirmation(entry: dict) -> str:
    if entry.get("refit_points"):
        pts = entry["refit_points"]
        tried = ", ".join(f"{t['strength']:.3g} -> {t['chi2_dof']:.2f}" for t in pts)
        edge = ""
        best = min(pts, key=lambda t: t["chi2"])
        if len(pts) > 1 and best["multiple"] == max(t["multiple"] for t in pts):
            edge = "; that is the largest step tried, so the best strength may lie further out"
            if entry.get("extension_skipped"):
                edge += f" (not run further: {entry['extension_skipped']})"
        fills = f" over {entry['tie_break']['fills']} fills" if entry.get("tie_break") else ""
        return (
            f", and complete runs with it reached chi2/dof = {entry['refit_chi2_dof']:.2f}{fills} at strength "
            f"{entry['refit_strength']:.3g} (strength -> chi2/dof over the line's fills: {tried}{edge})"
        )
    if entry.get("refit_chi2_dof") is not None:
        return (
            f", and a short refit with it reached chi2/dof = {entry['refit_chi2_dof']:.2f} at strength "
            f"{_g(entry['refit_strength'])}"
        )
    return f", which would bring chi2/dof to {entry['fitted_chi2_dof']:.2f} in the linearised model"


def recommended_strength(entry: dict, bounds) -> float:
    """The strength to add a ranked candidate at, inside the bounds: the best of its confirmation runs
    where it has them (they include the linearised one-step estimate, so that point is never worse in
    chi²), else the one-step estimate, else a gradient refit's strength; 0 when there is none.

    Why not the gradient refit first: on small_rolling_friction (session 6) the one-step estimate was
    0.158 against the truth's 0.15, while the two-iteration refit had not moved from its start (0.02)."""
    value = entry.get("refit_strength") if entry.get("refit_points") else None
    if value is None:
        value = entry.get("one_step_strength")
    if value is None:
        value = entry.get("refit_strength")
    return 0.0 if value is None else float(min(max(value, bounds[0]), bounds[1]))


def _g(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _plot(path, ranking, threshold, chi2_dof):
    """Left: the score statistics against the significance threshold. Right: chi²/dof of each
    candidate's confirmation runs against its strength, the fitted model's chi²/dof as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    names = [e["effect"] for e in ranking]
    ax.barh(names[::-1], [e["statistic"] for e in ranking][::-1], color="tab:blue")
    ax.axvline(norm.isf(threshold) ** 2, color="r", ls="--", label=f"threshold (p = {threshold:.3g}, one-sided)")
    ax.set_xlabel("score statistic z²")
    ax.set_title("missing-effect ranking (best first)")
    ax.legend(fontsize=8)
    for e in ranking:
        pts = sorted(e.get("refit_points") or [], key=lambda t: t["multiple"])
        if pts:
            best = min(pts, key=lambda t: t["chi2_dof"])
            label = f"{e['effect']} (best {best['chi2_dof']:.2f} at {best['strength']:.3g})"
            bx.plot([t["multiple"] for t in pts], [t["chi2_dof"] for t in pts], "o-", label=label)
    bx.axhline(chi2_dof, color="k", ls="--", lw=1, label="without any (fitted model)")
    bx.axhline(1.0, color="0.6", ls=":", lw=1)
    bx.set_xscale("log", base=2)
    bx.set_yscale("log")
    ticks = sorted({t["multiple"] for e in ranking for t in e.get("refit_points") or []} | set(LINE_MULTIPLES))
    bx.set_xticks(ticks, [f"{m:g}" for m in ticks])
    bx.set_xlabel("strength / linearised fit (one-step estimate)")
    bx.set_ylabel("chi²/dof")
    bx.set_title("confirmation runs along each linearised fit")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
