"""What a diagnosis may spend, in calibrations of the study: the yardstick, the checks against it, the report.

Contract: arithmetic on particle-step counts (the unit every job's cost is counted in); nothing here
runs a simulation. :func:`calibration_reference` is the yardstick, one calibration of the study with the
same optimiser; a diagnosis stays within ``BUDGET_CALIBRATIONS`` of them (:func:`affordable`,
:func:`_budget_room`), and only its optional parts (the line's extensions, the gradient refit's
iterations, the tie-break's fills) are cut to fit. :func:`_cost_summary` and :func:`_cost_words` report
what was spent (``cost`` in diagnosis.json, the last line of diagnosis.md).
"""

from __future__ import annotations

# what a diagnosis may spend, in calibrations of the study with the same optimiser (issue #5's target);
# only the optional parts (line extensions, the gradient refit's iterations) are cut to fit it
# (see calibration_reference, affordable)
BUDGET_CALIBRATIONS = 3.0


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


__all__ = ["BUDGET_CALIBRATIONS", "affordable", "calibration_reference"]
