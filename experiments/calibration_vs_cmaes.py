"""Gradient calibration against a gradient-free baseline (CMA-ES) on the same loss, side by side.

Runs, for one material (its default job, or a config file), the gradient
optimiser of ``jaxdem calibrate`` and CMA-ES (the ``cma`` package) with complete
runs of the same scene and seeds, CMA-ES with a budget of ``--budget-factor``
times what the gradient job spent. For each it reports the simulated
particle-steps at which some evaluated point first had every target within
its measurement std (the mean over the optimiser's seeds), the best loss and
the wall time, and the ratio of the two costs (the issue's target: gradient
<= 1/3 of CMA-ES). A hit on the optimiser's own two fills can be chance (a
600-particle heap's angle scatters by 3-5 deg between fills, the measured std is
0.88 deg), so each method's first ``--confirm-hits`` hits and its best point are
then confirmed over fresh fills (the config's ``[confirm] seeds``, seeds 1000...,
one batch) and the cost of the first hit that holds is reported beside it.
``--cma-seeds 0,1,2`` runs CMA-ES once per seed, each with the whole budget.
Results go to ``--out/comparison.json``.

Usage::

    .venv/bin/python experiments/calibration_vs_cmaes.py --material sawdust --out runs/cmp-sawdust
    .venv/bin/python experiments/calibration_vs_cmaes.py --config my.toml --out runs/cmp --budget-factor 3
    .venv/bin/python experiments/calibration_vs_cmaes.py --material sawdust --out runs/cmp --cma-seeds 0,1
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
    ap.add_argument(
        "--cma-seeds",
        default="0",
        help="comma-separated seeds of CMA-ES runs, each with the full budget (its path is random: several "
        "runs show its spread)",
    )
    ap.add_argument(
        "--confirm-hits",
        type=int,
        default=3,
        help="confirm each method's first N hits (and its best point) over the config's confirmation fills; "
        "0: no confirmation",
    )
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    cma_seeds = [int(x) for x in args.cma_seeds.split(",") if x.strip()]
    if not cma_seeds:
        ap.error("--cma-seeds names no seed")
    if args.confirm_hits < 0:
        ap.error("--confirm-hits must be >= 0")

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
    methods = [
        {
            "name": "gradient (windowed surrogate, Adam)",
            "history": meta["history"],
            "particle_steps": meta["cost"]["particle_steps"],
            "wall_time_s": time.perf_counter() - t0,
        }
    ]
    budget = args.budget_factor * methods[0]["particle_steps"]

    for cma_seed in cma_seeds:
        t0 = time.perf_counter()

        def report(generation, spent, best, cma_seed=cma_seed):
            if not args.no_progress:
                print(
                    f"CMA-ES (seed {cma_seed}) generation {generation}: {spent:.3g} / {budget:.3g} "
                    f"particle-steps, best loss of the generation {best:.3g}",
                    flush=True,
                )

        cma = cma_es(problem, budget, popsize=args.popsize, seed=cma_seed, progress=report)
        methods.append(
            {
                "name": f"CMA-ES (complete runs, seed {cma_seed})",
                "history": cma["history"],
                "particle_steps": cma["particle_steps"],
                "wall_time_s": time.perf_counter() - t0,
                "popsize": cma["popsize"],
                "seed": cma_seed,
            }
        )

    for m in methods:
        m["cost_to_tolerance"] = cost_to_tolerance(problem, m["history"])
        m["best"] = min(m["history"], key=lambda h: h["loss"])
    confirmation_steps = None
    if args.confirm_hits:
        folder = out / "confirm_hits"
        confirmation_steps = _confirm_hits(problem, methods, args.confirm_hits, folder, not args.no_progress)

    print(
        f"{'method':<40} {'p-steps to tolerance':>21} {'to confirmed':>13} {'p-steps spent':>14} "
        f"{'best loss':>10} {'wall s':>8}"
    )
    for m in methods:
        hit = m["cost_to_tolerance"]
        held = m.get("cost_to_confirmed_tolerance")
        hit_s = f"{hit:.3g}" if hit is not None else "not reached"
        held_s = f"{held:.3g}" if held is not None else ("-" if args.confirm_hits == 0 else "none held")
        print(
            f"{m['name']:<40} {hit_s:>21} {held_s:>13} {m['particle_steps']:14.3g} "
            f"{m['best']['loss']:10.3g} {m['wall_time_s']:8.0f}"
        )
    for m in methods:
        for c in m.get("confirmed", []):
            obs = ", ".join(
                f"{k} {v['mean']:.2f} +- {v['std']:.2f}" for k, v in c["observables"].items() if k in c["within_std"]
            )
            when = f"iteration {c['iteration']}" if "iteration" in c else f"generation {c['generation']}"
            print(
                f"  {m['name']}: {c['role']} ({when}) at {c['particle_steps']:.3g} p-steps, confirmed over "
                f"{len(c['seeds'])} fills: {obs}; within std: {all(c['within_std'].values())}"
            )
    _print_ratio(methods, "cost_to_tolerance", "on the optimiser's own fills")
    if args.confirm_hits:
        _print_ratio(methods, "cost_to_confirmed_tolerance", "of the first hit that held over fresh fills")
    write_json(
        out / "comparison.json",
        {
            "config": cfg.to_dict(),
            "budget_factor": args.budget_factor,
            "cma_seeds": cma_seeds,
            "confirm_hits": args.confirm_hits,
            "confirmation_particle_steps": confirmation_steps,
            "methods": methods,
            **provenance(),
        },
    )
    print(f"-> {out / 'comparison.json'}")
    return 0


def _confirm_hits(problem, methods, n_hits, folder, progress) -> int:
    """Confirm every method's first ``n_hits`` hits and its best point over fresh fills, in one batch.

    Each method gets ``confirmed`` (a list: role, cost, the confirmation's observables and
    ``within_std``) and ``cost_to_confirmed_tolerance``: the cost of its first hit that holds over the
    fresh fills (None: none of the confirmed hits held, or it had none). Returns the batch's particle-steps."""
    from calibrate.baseline import first_hits
    from calibrate.confirm import confirm

    rows, owners = [], []
    for k, m in enumerate(methods):
        picks = [("hit", h) for h in first_hits(problem, m["history"], n_hits)]
        # by value: the best may be a later evaluation of a hit's point, which needs no fills of its own
        if not any(h["theta"] == m["best"]["theta"] for _, h in picks):
            picks.append(("best loss", m["best"]))
        for role, h in picks:
            rows.append(h["theta"])
            owners.append((k, role, h))
    result = confirm(problem, rows, folder, full=False, progress=progress)
    for m in methods:
        m["confirmed"], m["cost_to_confirmed_tolerance"] = [], None
    for (k, role, h), c in zip(owners, result["candidates"], strict=True):
        m = methods[k]
        when = {key: h[key] for key in ("iteration", "start", "generation") if key in h}
        m["confirmed"].append({"role": role, "particle_steps": h["particle_steps"], **when, **c})
        if role == "hit" and all(c["within_std"].values()) and m["cost_to_confirmed_tolerance"] is None:
            m["cost_to_confirmed_tolerance"] = float(h["particle_steps"])
    return result["particle_steps"]


def _print_ratio(methods, key, what) -> None:
    grad, baselines = methods[0], methods[1:]
    for b in baselines:
        if grad[key] is not None and b[key] is not None:
            print(f"{what}: gradient / {b['name']} = {grad[key] / b[key]:.2f} (target <= 0.33)")
        elif grad[key] is not None:
            print(f"{what}: {b['name']} did not reach the tolerance within {b['particle_steps']:.3g} particle-steps")
        elif b[key] is not None:
            print(f"{what}: the gradient job did not reach the tolerance; {b['name']} did at {b[key]:.3g}")
        else:
            print(f"{what}: neither the gradient job nor {b['name']} reached the tolerance")


if __name__ == "__main__":
    sys.exit(main())
