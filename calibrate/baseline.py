"""Gradient-free baseline: CMA-ES (the maintained ``cma`` package) on the same loss with complete runs.

Contract: :func:`cma_es` minimises :func:`calibrate.optimize.point_loss` over
the same parameter space, scene and seeds as the gradient job, each
generation's population being one batch of complete runs, until the budget in
simulated particle-steps is spent. CMA-ES works in the box normalised to
[0, 1]^P with its own bound handling. The result lists every evaluation with
the cumulative particle-steps at which it finished, so the cost to reach a
tolerance can be read off (:func:`cost_to_tolerance`), for this baseline and
for the gradient history alike, and the first hits picked out for confirmation
over fresh fills (:func:`first_hits`).
"""

from __future__ import annotations

import math

import numpy as np

from .optimize import starting_points, summarize
from .rollout import forward
from .scene import build_scene, member_theta


def cma_es(problem, budget_particle_steps: float, *, popsize=None, seed=0, progress=None) -> dict:
    import cma

    space = problem.space
    lo, hi = space.arrays()
    P = space.size
    popsize = popsize or max(4, problem.optimizer.starts)
    seeds = tuple(range(problem.optimizer.seeds))
    scenes = [build_scene(problem, task, popsize, seeds) for task in problem.tasks]
    x0 = (starting_points(problem)[0] - lo) / (hi - lo)  # the gradient job's first start
    es = cma.CMAEvolutionStrategy(
        x0.tolist(), 0.3, {"bounds": [[0.0] * P, [1.0] * P], "popsize": popsize, "seed": seed + 1, "verbose": -9}
    )
    history, spent, generation = [], 0, 0
    while spent < budget_particle_steps and not es.stop():
        xs = es.ask()
        theta = lo + (hi - lo) * np.clip(np.array(xs), 0.0, 1.0)
        per_task = []
        for scene in scenes:
            fwd = forward(scene, member_theta(theta, len(seeds)))
            per_task.append((fwd.observables, None))
            spent += fwd.particle_steps
        points = summarize(problem, per_task, popsize, len(seeds))
        losses = [p[2] for p in points]
        for k in range(popsize):
            history.append(
                {
                    "generation": generation,
                    "theta": theta[k].tolist(),
                    "loss": losses[k],
                    "observables": points[k][0],
                    "particle_steps": spent,
                }
            )
        es.tell(xs, [loss if math.isfinite(loss) else 1e12 for loss in losses])
        generation += 1
        if progress is not None:
            progress(generation, spent, min(losses))
    best = min(history, key=lambda h: h["loss"])
    return {"history": history, "best": best, "particle_steps": spent, "generations": generation, "popsize": popsize}


def within_tolerance(problem, observables: dict) -> bool:
    return all(
        math.isfinite(observables.get(key, math.nan)) and abs(observables[key] - t.value) <= t.std
        for key, t in problem.targets()
    )


def cost_to_tolerance(problem, evaluations: list) -> float | None:
    """Particle-steps spent when an evaluation first had every target within its std (None: never)."""
    hits = first_hits(problem, evaluations, 1)
    return float(hits[0]["particle_steps"]) if hits else None


def first_hits(problem, evaluations: list, n: int) -> list:
    """The first ``n`` evaluations (in the order of their cost) with every target within its std, one per
    distinct point: a CMA-ES population or a backtracking start can evaluate the same theta twice, and
    confirming it twice would spend fresh fills on nothing new.

    Why the experiment confirms these and not only the first: an evaluation's mean is over the optimiser's
    two fills, which scatter by 3-5 deg on the proxy against a measured std of 0.88 deg, so a hit there
    can be chance; the cost that counts is that of the first hit that holds over fresh fills."""
    out, seen = [], set()
    for h in sorted(evaluations, key=lambda h: h["particle_steps"]):
        key = tuple(round(float(x), 12) for x in h["theta"])
        if key in seen or not within_tolerance(problem, h["observables"]):
            continue
        seen.add(key)
        out.append(h)
        if len(out) == n:
            break
    return out


__all__ = ["cma_es", "cost_to_tolerance", "first_hits", "within_tolerance"]
