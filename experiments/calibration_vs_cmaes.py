"""Gradient calibration against a gradient-free baseline (CMA-ES) on the same loss, side by side.

Runs, for one material (its default job, or a config file), the gradient
optimiser of ``jaxdem calibrate`` and CMA-ES (the ``cma`` package) with complete
runs of the same scene and seeds, CMA-ES with a budget of ``--budget-factor``
times what the gradient job spent. For each it reports the simulated
particle-steps at which some evaluated point first had every target within
its measurement std (the mean over the optimiser's seeds), the best loss and
the wall time, and the ratio of the two costs (the issue's target: gradient
<= 1/3 of CMA-ES). Results go to ``--out/comparison.json``.

Usage::

    .venv/bin/python experiments/calibration_vs_cmaes.py --material sawdust --out runs/cmp-sawdust
    .venv/bin/python experiments/calibration_vs_cmaes.py --config my.toml --out runs/cmp --budget-factor 3
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--material", default="sawdust")
    ap.add_argument("--config")
    ap.add_argument("--out", required=True)
    ap.add_argument("--budget-factor", type=float, default=3.0, help="CMA-ES budget / gradient job cost")
    ap.add_argument("--popsize", type=int, default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from calibrate.baseline import cma_es, cost_to_tolerance
    from calibrate.config import default_config, load_config
    from calibrate.optimize import optimize
    from calibrate.problem import from_config
    from calibrate.progress import Progress
    from jaxdem.io.results import provenance, write_json

    cfg = load_config(args.config) if args.config else default_config(args.material)
    problem = from_config(cfg)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    bar = Progress(cfg.optimizer.iterations, not args.no_progress, f"gradient {cfg.material}")
    try:
        meta = optimize(problem, out / "gradient", cfg.to_dict(), progress=bar)
    finally:
        bar.close()
    grad_wall = time.perf_counter() - t0
    grad_cost = meta["cost"]["particle_steps"]
    grad_hit = cost_to_tolerance(problem, meta["history"])

    t0 = time.perf_counter()
    budget = args.budget_factor * grad_cost

    def report(generation, spent, best):
        if not args.no_progress:
            print(
                f"CMA-ES generation {generation}: {spent:.3g} / {budget:.3g} particle-steps, "
                f"best loss of the generation {best:.3g}"
            )

    cma = cma_es(problem, budget, popsize=args.popsize, seed=cfg.optimizer.seed, progress=report)
    cma_wall = time.perf_counter() - t0
    cma_hit = cost_to_tolerance(problem, cma["history"])

    rows = [
        (
            "gradient (windowed surrogate, Adam)",
            grad_hit,
            grad_cost,
            min(h["loss"] for h in meta["history"]),
            grad_wall,
        ),
        ("CMA-ES (complete runs)", cma_hit, cma["particle_steps"], cma["best"]["loss"], cma_wall),
    ]
    print(f"{'method':<38} {'p-steps to tolerance':>22} {'p-steps spent':>14} {'best loss':>10} {'wall s':>8}")
    for name, hit, spent, loss, wall in rows:
        hit_s = f"{hit:.3g}" if hit is not None else "not reached"
        print(f"{name:<38} {hit_s:>22} {spent:14.3g} {loss:10.3g} {wall:8.0f}")
    if grad_hit is not None and cma_hit is not None:
        print(f"ratio gradient / CMA-ES = {grad_hit / cma_hit:.2f} (target <= 0.33)")
    elif grad_hit is not None:
        print(f"CMA-ES did not reach the tolerance within {cma['particle_steps']:.3g} particle-steps")
    else:
        print("the gradient job did not reach the tolerance")
    write_json(
        out / "comparison.json",
        {
            "config": cfg.to_dict(),
            "gradient": {
                "cost_to_tolerance": grad_hit,
                "particle_steps": grad_cost,
                "wall_time_s": grad_wall,
                "history": meta["history"],
            },
            "cma_es": {
                "cost_to_tolerance": cma_hit,
                "particle_steps": cma["particle_steps"],
                "wall_time_s": cma_wall,
                "popsize": cma["popsize"],
                "history": cma["history"],
            },
            **provenance(),
        },
    )
    print(f"-> {out / 'comparison.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
