"""The tie-break: when rivals remain, the best points of the top candidate and of its rivals run again over more fills.

Contract: :func:`tie_break` runs the contenders' best points (complete runs, all contenders in one batch
per experiment) over the line's fills and fresh ones, as many as asked (``--tie-break-fills``, default
``TIE_BREAK_FILLS``) and the budget's room allow, and replaces each contender's confirmed chi² in its
ranking entry by the better-averaged one; the caller ranks again. Why: rivals are candidates whose chi²
gap to the top one is within the noise of a mean over the line's few fills, and more fills of the same
points shrink that noise by sqrt(fills).
"""

from __future__ import annotations

import numpy as np

from .point_runs import complete_runs
from .score_test import chi2_se, point_chi2

# when rivals remain, the best points of the top candidate and of its rivals are run again over this many
# fills (the line's fills included), inside the budget (tie_break); 0: never
TIE_BREAK_FILLS = 6


def tie_break(
    full,
    ranking,
    close,
    best_theta,
    seeds,
    n_fills,
    chi2_args,
    refit_dof,
    *,
    per_fill,
    room,
    progress=False,
    cache=None,
) -> dict:
    """Run the best points of the top candidate and of its rivals again over ``n_fills`` fills.

    The line's chi² of each contender is a mean over the line's few fills (two by default), and rivals
    are candidates whose gap to the top one is within that noise (:func:`calibrate.score_test.rivals`);
    more fills of the same points shrink the noise by sqrt(fills), so the data can decide where the line
    could not. The fills are the line's seeds followed by fresh ones; all contenders in one batch per
    experiment.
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
    rows, steps = complete_runs(
        full, points, seeds_tb, progress=progress, desc=f"diagnose: tie-break over {n} fills", cache=cache
    )
    by_name = {e["effect"]: e for e in ranking}
    for i, name in enumerate(names):
        entry = by_name[name]
        chi2 = point_chi2(rows[i][0], keys, measured, sigma, good)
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


__all__ = ["TIE_BREAK_FILLS", "tie_break"]
