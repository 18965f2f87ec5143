"""Confirmation of calibrated candidates by complete funnel runs over fresh seeds.

Contract: :func:`confirm` runs every candidate (SI parameter dicts) with
``confirm.seeds`` fills the optimiser never saw (seeds 1000, 1001, ...; a
refinement round's own ``seed0``) as one
``jaxdem aor`` batch (:func:`jaxdem.funnel.experiment.run_aor`, so the folder
holds the usual ``result.json``, heap images and trajectory, and resumes from
its checkpoint when rerun) on the optimised scene, or on the paper's full scene
(its particle count and geometry, 6 s) when ``full`` is set. It returns, per
candidate, every observable's mean, std and number of seeds, the relative
error against each target, whether the mean lies within the target's std (``within_std``), what
the fills can resolve (``resolution``: the mean's standard error and the number of fills whose
standard error would be half the target's std, :func:`resolution`), the fills that did not empty
the funnel (``undischarged_seeds``: more than 1 % of the sample left in it at the end) and the
particle-steps spent.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxdem.funnel.experiment import DISCHARGED_FRACTION, AorConfig, run_aor

CONFIRM_SEED0 = 1000


def resolution(fill_std: float, n_seeds: int, target_std: float) -> dict:
    """What a confirmation over ``n_seeds`` fills can say about a target measured to ``target_std``.

    ``standard_error`` = fill_std / sqrt(n); ``fills_to_resolve`` = the fills whose standard error
    would be half the target's std, ceil((2 fill_std / target_std)^2), so that the mean's 2-SE band
    fits inside the measurement's +- std. Why: on the default proxy one fill's angle scatters by
    3-5 deg between fills while the measured std is 0.88 deg, and a mean over 3 fills then lands
    inside or outside the std by chance; the number says how far the confirmation is from deciding.
    Both are None where the fill-to-fill std is unknown (one fill) or not finite."""
    if n_seeds < 2 or not math.isfinite(fill_std) or not target_std > 0:
        return {"standard_error": None, "fills_to_resolve": None}
    return {
        "standard_error": float(fill_std / math.sqrt(n_seeds)),
        "fills_to_resolve": max(2, math.ceil((2.0 * fill_std / target_std) ** 2)),
    }


def observables_of(member: dict) -> dict:
    return {
        "aor_formula_deg": member["aor_formula_deg"],
        "aor_image_deg": member["aor_image_deg"],
        "heap_height_mm": 1e3 * member["heap_height_m"],
        "bulk_density_kg_m3": member["bulk_density_kg_m3"],
        "discharge_time_s": member["discharge_time_s"] if member["discharge_time_s"] is not None else math.nan,
        "mass_on_pad_g": 1e3 * member["mass_on_pad_kg"],
        "fraction_left_in_funnel": member["fraction_left_in_funnel"],
    }


def confirm_config(problem, candidates: list, n_seeds: int, seed0: int = CONFIRM_SEED0) -> AorConfig:
    """One batch: every candidate (theta rows) x ``n_seeds`` fresh fills (seeds ``seed0``, ...), on the
    problem's (only) task."""
    from .scene import member_values

    task = problem.tasks[0]
    members = []
    for k, theta in enumerate(candidates):
        params, effects = member_values(task, problem.space.names, theta)
        for j in range(n_seeds):
            members.append({"label": f"candidate{k}", "params": params, "effects": effects, "seed": seed0 + j})
    return dataclasses.replace(task.aor, members=members)


def particle_steps(result: dict) -> int:
    """The particle-steps a ``jaxdem aor`` result cost: steps x particles x members."""
    return int(result["steps"]) * int(result["members"][0]["n_particles"]) * len(result["members"])


def finished_result(out: Path, aor: AorConfig) -> dict | None:
    """The result of an earlier, complete confirmation of the same batch (a resumed job), else None."""
    path = out / "result.json"
    if not path.exists():
        return None
    import json

    result = json.loads(path.read_text())
    same = result.get("config", {}).get("members") == json.loads(json.dumps(aor.members))
    return result if result.get("complete") and same else None


def confirm(
    problem, candidates: list, out: Path, *, full: bool, progress: bool = True, seed0: int = CONFIRM_SEED0
) -> dict:
    """Confirm candidate theta rows of a one-task problem (built for the scene to confirm on) over the fills
    ``seed0``, ``seed0 + 1``, ... (a refinement round passes its own, :func:`calibrate.refine.round_seed0`)."""
    n = problem.confirm.seeds
    aor = confirm_config(problem, candidates, n, seed0)
    result = finished_result(out, aor) or run_aor(aor, out, overwrite=False, progress=progress)
    per_candidate = []
    for k, theta in enumerate(candidates):
        values = problem.space.as_dict(theta)
        rows = [observables_of(m) for m in result["members"][k * n : (k + 1) * n]]
        stats = {}
        for name in rows[0]:
            vals = np.array([r[name] for r in rows], float)
            finite = vals[np.isfinite(vals)]
            stats[name] = {
                "mean": float(finite.mean()) if finite.size else math.nan,
                "std": float(finite.std(ddof=1)) if finite.size > 1 else math.nan,
                "n_seeds": int(finite.size),
            }
        rel = {
            t.name: (stats[t.name]["mean"] - t.value) / t.value if t.value else math.nan
            for t in problem.tasks[0].targets
        }
        within = {t.name: abs(stats[t.name]["mean"] - t.value) <= t.std for t in problem.tasks[0].targets}
        resolved = {
            t.name: resolution(stats[t.name]["std"], stats[t.name]["n_seeds"], t.std) for t in problem.tasks[0].targets
        }
        # fills that ended with their funnel not emptied (the discharge time's 99 %): an arch at the outlet,
        # or a discharge slower than the run; both pull the heap's angles down
        undischarged = [seed0 + j for j, r in enumerate(rows) if r["fraction_left_in_funnel"] > DISCHARGED_FRACTION]
        per_candidate.append(
            {
                "params": values,
                "observables": stats,
                "rel_error": rel,
                "within_std": within,
                "resolution": resolved,
                "seeds": [seed0 + j for j in range(n)],
                "undischarged_seeds": undischarged,
            }
        )
    return {
        "scene": "full" if full else "optimised",
        "folder": str(out),
        "complete": result["complete"],
        "candidates": per_candidate,
        "particle_steps": particle_steps(result),
        "wall_time_s": result["wall_time_s"],
        "n_full_runs": len(result["members"]),
        "dt_s": result["dt_s"],
    }
