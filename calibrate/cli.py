"""The ``jaxdem calibrate`` and ``jaxdem fidelity`` commands (registered by :mod:`jaxdem.cli`).

Contract: :func:`add_commands` adds both sub-commands to the ``jaxdem`` parser.
Everything is validated (:func:`calibrate.config.load_config`) before any
simulation starts; a bad configuration exits with status 2 and one line.
Heavy imports happen inside the commands.
"""

from __future__ import annotations

import sys


def _config(args):
    from jaxdem.errors import ParameterError

    from .config import default_config, load_config

    try:
        if args.config:
            cfg = load_config(args.config, full=bool(getattr(args, "full", False)))
            if args.material and args.material != cfg.material:
                raise ParameterError(
                    f"--material {args.material} contradicts material = {cfg.material} in {args.config}"
                )
            return cfg
        if not args.material:
            raise ParameterError("give --material (sawdust, tree_leaves, mixture) or --config FILE")
        return default_config(args.material, full=bool(getattr(args, "full", False)))
    except ParameterError as e:
        print(f"jaxdem {args.command}: error: {e}", file=sys.stderr)
        return None


OPTIMIZER_ARGS = ("starts", "seeds", "iterations", "learning_rate", "windows", "window_steps")


def _optimizer_values(args) -> dict:
    return {k: getattr(args, k) for k in OPTIMIZER_ARGS if getattr(args, k, None) is not None}


def _optimizer(args):
    from .config import OptimizerConfig

    return OptimizerConfig(**_optimizer_values(args))


def _study_inputs(args, study_path):
    from jaxdem.study import load_model, load_study

    return load_study(study_path), load_model(args.model)


def _calibrate_study(args) -> int:
    from jaxdem.errors import ParameterError

    from .study_job import calibrate_study, chi2_summary

    try:
        study, model = _study_inputs(args, args.study)
        result = calibrate_study(
            study,
            model,
            args.out,
            optimizer=_optimizer(args),
            misfit_scan=not args.no_misfit_scan,
            progress=not args.no_progress,
        )
    except (ParameterError, FileExistsError) as e:
        print(f"jaxdem calibrate: error: {e}", file=sys.stderr)
        return 2
    print(f"chi2/dof before {result['chi2_dof_before']:.2f} -> after {result['chi2_dof_after']:.2f}")
    print(f"  {chi2_summary(result)}")
    ident = result["identifiability"]
    source = ident.get("param_std_source", {})
    for k, v in result["params"].items():
        print(f"  {k:<26} {v:10.4g} ± {result['param_std'][k]:.3g}  ({source.get(k, 'laplace')})")
    if ident.get("moved"):
        m = ident["moved"]
        print(
            f"  the fit stopped at {m['parameter']} = {m['from']:.4g}; moved to {m['to']:.4g} by its chi2 scan "
            f"({m['note'].split(';')[0]})"
        )
    if ident.get("misfit_scale", 1.0) > 1.0:
        print(f"  stds widened x{ident['misfit_scale']:.3g}: the model does not fit to within the stated errors")
    print(f"-> {args.out}/calibration.json, {args.out}/report.md")
    return 0


def _diagnose(args) -> int:
    from jaxdem.errors import ParameterError

    from .diagnose import diagnose

    try:
        study, model = _study_inputs(args, args.study)
        candidates = [c.strip() for c in args.candidates.split(",")] if args.candidates else None
        result = diagnose(
            study,
            model,
            args.out,
            candidates=candidates,
            optimizer=_optimizer(args),
            progress=not args.no_progress,
            jacobian=args.jacobian,
            **({} if args.budget_calibrations is None else {"budget_calibrations": args.budget_calibrations}),
            **({} if args.tie_break_fills is None else {"tie_break_fills": args.tie_break_fills}),
        )
    except (ParameterError, KeyError) as e:
        print(f"jaxdem diagnose: error: {e}", file=sys.stderr)
        return 2
    print(result["explanation"])
    cost = result["cost"]
    per = f" = {cost['calibrations']:.2f} calibrations" if cost.get("calibrations") else ""
    print(f"verdict: {result['verdict']}   cost {cost['particle_steps']:.3g} particle-steps{per}")
    print(f"-> {args.out}/diagnosis.json")
    return 0


def _calibrate(args) -> int:
    if args.study:
        if args.refine is not None:
            # a study job confirms in its own way (calibrate.study_job) and has no refinement rounds
            print(
                "jaxdem calibrate: error: --refine goes with a material job (--material/--config), not --study",
                file=sys.stderr,
            )
            return 2
        return _calibrate_study(args)
    cfg = _config(args)
    if cfg is None:
        return 2
    import dataclasses

    from .job import run_calibration

    if _optimizer_values(args):  # command-line values override the config's [optimizer]
        cfg = dataclasses.replace(cfg, optimizer=dataclasses.replace(cfg.optimizer, **_optimizer_values(args)))
    if args.refine is not None:
        if args.refine < 0:
            print(f"jaxdem calibrate: error: --refine must be >= 0, got {args.refine}", file=sys.stderr)
            return 2
        cfg = dataclasses.replace(cfg, confirm=dataclasses.replace(cfg.confirm, refine=args.refine))

    try:
        result = run_calibration(cfg, args.out, overwrite=args.overwrite, progress=not args.no_progress)
    except FileExistsError as e:
        print(f"jaxdem calibrate: error: {e}", file=sys.stderr)
        return 2
    if result.get("interrupted"):
        # the confirmation runs stopped part-way: their heaps were still forming, so no verdict is printed
        print(
            f"jaxdem calibrate: interrupted during a confirmation; {args.out}/calibration.json holds the unfinished "
            "runs' values (complete: false). Rerun the same command to resume from the checkpoint.",
            file=sys.stderr,
        )
        return 130  # as every jaxdem command that was stopped after writing what it has
    print(f"calibrated {result['material']} ({result['confirm_scene']} scene confirmation):")
    for k, v in result["params"].items():
        print(f"  {k:<26} {v:10.4g} ± {result['param_std'][k]:.3g}")
    for name, t in result["targets"].items():
        c = result["confirm"][name]
        res = result["resolution"][name]
        se = f", SE {res['standard_error']:.2f}" if res["standard_error"] is not None else ""
        print(
            f"  {name:<26} {c['mean']:8.2f} ± {c['std']:.2f} (n={c['n_seeds']}{se})"
            f"  target {t['value']:g} ± {t['std']:g}"
            f"  {'within std' if result['within_std'][name] else 'OUTSIDE std'}"
        )
        if res["fills_to_resolve"] is not None and res["fills_to_resolve"] > c["n_seeds"]:
            print(
                f"  {'':<26} the fills scatter more than the measurement: about {res['fills_to_resolve']} fills "
                f"would resolve its std (a mean's SE of {t['std'] / 2:.2g})"
            )
    if result["undischarged_seeds"]:
        left = result["confirm"]["fraction_left_in_funnel"]["mean"]
        print(
            f"  warning: the funnel did not empty in confirmation fill(s) {result['undischarged_seeds']} "
            f"({100 * left:.0f} % of the sample left in it on average): an arch at the outlet or a slow "
            "discharge, which pulls the angles down"
        )
    _print_rounds(result)
    cost = result["cost"]
    print(
        f"  cost: {cost['particle_steps']:.3g} particle-steps, {cost['wall_time_s']:.0f} s, "
        f"{cost['n_full_runs']} confirmation runs, {cost['n_gradient_evals']} gradient evaluations"
    )
    if result["stopped"]:
        print(f"  stopped early: {result['stopped']}")
    print(f"-> {args.out}/calibration.json")
    return 0 if result["complete"] else 1


def _print_rounds(result: dict) -> None:
    """One line per refinement round: its confirmed angles, its offsets, and which round was chosen."""
    ref = result.get("refinement") or {}
    if len(ref.get("rounds", ())) < 2 and not ref.get("asked"):
        return
    for rd in ref["rounds"]:
        values = ", ".join(f"{name} {c['mean']:.2f}" for name, c in rd["confirm"].items())
        shift = (
            ""
            if rd["offset"] is None
            else "  targets shifted by " + ", ".join(f"{n} {-v:+.2f}" for n, v in rd["offset"].items())
        )
        gains = rd.get("gain") or {}
        if any(g["gain"] != 1.0 for g in gains.values()):
            shift += " (gain " + ", ".join(f"{n} {g['gain']:.2f}" for n, g in gains.items()) + ")"
        seg = rd.get("segment")
        if seg:
            a, b = seg["between"]
            predicted = ", ".join(f"{n} {v:.2f}" for n, v in seg["predicted"].items())
            fitted = seg.get("fitted", [a, b])  # a segment round from before lines were fitted to more points
            along = f", line fitted to rounds {', '.join(map(str, fitted))}" if len(fitted) > 2 else ""
            shift = f"  between rounds {a} and {b} at t = {seg['t']:.2f} (predicted {predicted}{along})"
        mark = "  <- chosen" if rd["round"] == ref["chosen_round"] else ""
        print(f"  round {rd['round']}: confirmed {values}, loss {rd['confirmed_loss']:.2f}{shift}{mark}")
    if ref.get("stopped"):
        print(f"  refinement: {ref['stopped']}")


def _fidelity(args) -> int:
    cfg = _config(args)
    if cfg is None:
        return 2
    from pathlib import Path

    from jaxdem.errors import ParameterError
    from jaxdem.io.results import provenance, write_json

    from .fidelity import format_report, gradient_fidelity, parse_point
    from .problem import from_config

    problem = from_config(cfg)
    try:
        points = [parse_point(problem.space, a) for a in args.at] if args.at else None
    except ParameterError as e:
        print(f"jaxdem fidelity: {e}", file=sys.stderr)
        return 2
    if args.full and not args.out:
        print(
            "jaxdem fidelity: --full runs the ± steps in the --out folder (to resume them); give --out", file=sys.stderr
        )
        return 2
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    result = gradient_fidelity(
        problem,
        n_points=args.points,
        n_seeds=args.seeds,
        step=args.step,
        seed=args.seed,
        points=points,
        progress=not args.no_progress,
        fd_problem=from_config(cfg, full=True) if args.full else None,
        out=out if args.full else None,
    )
    print(format_report(result))
    if out is not None:
        write_json(out / "fidelity.json", {**result, "config": cfg.to_dict(), **provenance()})
        print(f"-> {out / 'fidelity.json'}")
    return 0


def _optimizer_arguments(p) -> None:
    g = p.add_argument_group("optimiser (override the config's [optimizer]; defaults for studies)")
    g.add_argument("--starts", type=int)
    g.add_argument("--seeds", type=int)
    g.add_argument("--iterations", type=int)
    g.add_argument("--learning-rate", type=float, dest="learning_rate")
    g.add_argument("--windows", type=int)
    g.add_argument("--window-steps", type=int, dest="window_steps")


def add_commands(sub) -> None:
    c = sub.add_parser("calibrate", help="gradient-based calibration of contact parameters to measured AoR")
    c.add_argument("--material", help="sawdust, tree_leaves or mixture (the default job of the preset)")
    c.add_argument("--config", help="TOML calibration config (targets, parameters, bounds, budget)")
    c.add_argument("--out", required=True, help="output folder; the same job in the same folder resumes")
    c.add_argument(
        "--full",
        action="store_true",
        help="the full job: confirm on the paper's scene (N, geometry, 6 s), by default the best candidate, 9 fills",
    )
    c.add_argument(
        "--refine",
        type=int,
        metavar="ROUNDS",
        help="after the confirmation, up to ROUNDS rounds that shift the proxy's targets by the offset the last "
        "confirmation measured, optimise again and confirm on fresh fills; from the second round on, where two "
        "confirmed candidates bracket the measurements, confirm the point between them instead, the line fitted "
        "to every confirmation on it (overrides [confirm] "
        "refine; a finished job in the same folder keeps its first round)",
    )
    c.add_argument("--overwrite", action="store_true", help="replace a folder holding another job")
    c.add_argument("--no-progress", action="store_true")
    c.add_argument("--study", help="calibrate a model (--model) on a study folder instead of a preset")
    c.add_argument("--model", help="model.toml for --study (its [calibrate] entries and effect bounds)")
    c.add_argument(
        "--no-misfit-scan",
        action="store_true",
        help="--study: where the calibrated model still misfits, do not scan chi² along every parameter's range "
        "(P scans of ten points of complete runs; the stds are still widened by sqrt(chi2/dof))",
    )
    _optimizer_arguments(c)
    c.set_defaults(func=_calibrate)

    d = sub.add_parser("diagnose", help="rank the missing physical effects of a model on a study")
    d.add_argument("study", help="study folder (study.toml + measurements.csv)")
    d.add_argument("--model", help="model.toml (default: the presets, no effects)")
    d.add_argument("--out", required=True)
    d.add_argument(
        "--candidates",
        help="comma-separated effects to test (default: every catalog effect the model lacks, then every "
        "effect its plug-ins register and it does not switch on)",
    )
    d.add_argument("--no-progress", action="store_true")
    d.add_argument(
        "--jacobian",
        choices=("complete-runs", "surrogate"),
        default="complete-runs",
        help="sensitivities of the score test: finite differences of complete runs over paired fills (default) "
        "or the calibration's windowed autodiff surrogate (cheaper; under-reads effects acting along the fall)",
    )
    d.add_argument(
        "--budget-calibrations",
        type=float,
        dest="budget_calibrations",
        help="most particle-steps the optional parts (line extensions, refit iterations) may take the diagnosis to, "
        "in calibrations of "
        "the study with the same optimiser (default 3, calibrate.diagnosis_budget.BUDGET_CALIBRATIONS; 0: no cap)",
    )
    d.add_argument(
        "--tie-break-fills",
        type=int,
        dest="tie_break_fills",
        help="when other candidates fit within the noise of the top one, run their best points again over this "
        "many fills, the line's included, inside the budget (default 6, calibrate.tie_break.TIE_BREAK_FILLS; 0: never)",
    )
    _optimizer_arguments(d)
    d.set_defaults(func=_diagnose)

    f = sub.add_parser("fidelity", help="surrogate gradient vs finite differences of complete runs")
    f.add_argument("--material")
    f.add_argument("--config")
    f.add_argument("--points", type=int, default=2, help="points of parameter space (default 2)")
    f.add_argument("--seeds", type=int, default=3, help="fills per point (default 3)")
    f.add_argument("--step", type=float, default=0.1, help="finite-difference step, fraction of each range")
    f.add_argument("--seed", type=int, default=1, help="seed of the points")
    f.add_argument(
        "--at",
        action="append",
        metavar="NAME=VALUE,...",
        help="a point to check instead of random ones (every calibrated parameter, user units, "
        "e.g. static_friction=0.74,rolling_friction=0.16,jkr_surface_energy_J_m2=0.03,restitution=0.39); repeatable",
    )
    f.add_argument("--out", help="folder for fidelity.json")
    f.add_argument(
        "--full",
        action="store_true",
        help="finite differences of the paper's scene (its particle count and geometry, 6 s), as jaxdem aor batches "
        "in --out/fd, one per point and parameter, resumed when rerun; the surrogate stays the optimiser's (the proxy)",
    )
    f.add_argument("--no-progress", action="store_true", help="no progress bar")
    f.set_defaults(func=_fidelity)


__all__ = ["add_commands"]
