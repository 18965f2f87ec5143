"""The ``jaxdem`` command line.

Contract: ``jaxdem <command> [options]``; every command validates its input
before any simulation starts and exits with status 2 and a one-line message on
bad input, 1 on a failed run, 130 when interrupted (after writing what it has).
Heavy imports (JAX, jax-md) happen inside the commands, so ``jaxdem --help`` is
instant. argparse (standard library) is used: the commands are few and flat,
and it adds no dependency or start-up time.
"""

from __future__ import annotations

import argparse
import sys
import threading
import tomllib
from pathlib import Path

from . import interrupts

PARAM_KEYS = {  # user key (unit in the name) -> (SI key, factor)
    "poisson": ("poisson", 1.0),
    "shear_modulus_MPa": ("shear_modulus", 1e6),
    "shear_modulus_Pa": ("shear_modulus", 1.0),
    "restitution": ("restitution", 1.0),
    "static_friction": ("static_friction", 1.0),
    "rolling_friction": ("rolling_friction", 1.0),
    "jkr_surface_energy_J_m2": ("surface_energy", 1.0),
    "surface_energy_J_m2": ("surface_energy", 1.0),
    "wall_static_friction": ("wall_static_friction", 1.0),
    "wall_rolling_friction": ("wall_rolling_friction", 1.0),
    "wall_restitution": ("wall_restitution", 1.0),
    "wall_surface_energy_J_m2": ("wall_surface_energy", 1.0),
}


class InputError(ValueError):
    pass


def read_params_file(path) -> list[dict]:
    """Parameter sets from a TOML file: ``[[set]]`` tables with ``label`` and keys of PARAM_KEYS."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"parameter file '{path}' does not exist")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"parameter file '{path}' is not valid TOML: {e}") from None
    unknown_top = set(data) - {"set"}
    if unknown_top:
        raise InputError(f"{path}: unknown top-level key(s) {sorted(unknown_top)}; use [[set]] tables")
    sets = data.get("set")
    if not isinstance(sets, list) or not sets:
        raise InputError(f"{path}: no [[set]] tables found")
    out = []
    for k, entry in enumerate(sets, 1):
        values = {}
        for key, value in entry.items():
            if key == "label":
                continue
            if key not in PARAM_KEYS:
                raise InputError(f"{path}: set {k}: unknown key '{key}'; known keys: {', '.join(PARAM_KEYS)}")
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise InputError(f"{path}: set {k}: '{key}' must be a number, got {value!r}")
            si, factor = PARAM_KEYS[key]
            values[si] = float(value) * factor
        out.append({"label": str(entry.get("label", f"set{k}")), "params": values})
    return out


def _aor(args) -> int:
    from . import distributed

    try:
        distributed.setup_from_args(args)  # first: a multi-host run must start before any JAX computation
    except distributed.DistributedError as e:
        raise InputError(str(e)) from None
    from .errors import ParameterError, SimulationError
    from .funnel.experiment import AorConfig, run_aor
    from .funnel.geometry import FunnelGeometry
    from .materials import MATERIALS

    if args.material not in MATERIALS:
        raise InputError(f"unknown material '{args.material}'; choose from {', '.join(MATERIALS)}")
    if args.params_file:
        sets = read_params_file(args.params_file)
    elif args.params == "best-fit":
        sets = [{"label": _best_label(args.material), "params": {}}]
    else:
        raise InputError(f"--params must be 'best-fit' (or use --params-file), got '{args.params}'")
    seeds = list(range(args.seeds)) if args.seeds else [args.seed]
    members = [{**s, "seed": seed} for s in sets for seed in seeds]
    geometry = FunnelGeometry.from_mm(
        args.outlet_diameter_mm, args.outlet_height_mm, args.pad_diameter_mm, args.cone_angle_deg, args.top_diameter_mm
    )
    config = AorConfig(
        material=args.material,
        members=members,
        geometry=geometry,
        n_particles=args.particles,
        duration_s=args.duration,
        settle_s=args.settle,
        rolling=args.rolling,
        contact_variant=args.contact_variant,
        dtype=args.dtype,
        stop_at_rest=args.stop_at_rest,
        funnel_stl=args.funnel_stl,
        stl_scale=args.stl_scale,
    )
    try:
        primary = distributed.is_primary()  # several processes: process 0 reports and writes the results
        result = run_aor(config, args.out, overwrite=args.overwrite, progress=primary and not args.no_progress)
    except (ParameterError, FileExistsError) as e:
        raise InputError(str(e)) from None
    except SimulationError as e:
        print(f"jaxdem aor: {e}", file=sys.stderr)
        return 1
    if not primary:
        return 0 if result["complete"] else 130
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(
        f"{'label':>10} {'seed':>4} {'AoR formula':>12} {'AoR image':>14} {'H (mm)':>7} "
        f"{'discharge':>9} {'lost':>5} rest"
    )
    for m in result["members"]:
        if m["discharge_time_s"] is not None:
            dis = f"{m['discharge_time_s']:.2f} s"
        else:
            dis = f"arch {100 * m['fraction_left_in_funnel']:.0f}%" if m.get("arched") else "not empty"
        print(
            f"{m['label']:>10} {m['seed']:>4} {m['aor_formula_deg']:11.2f}° {m['aor_image_deg']:7.2f} ± "
            f"{m['aor_image_std_deg']:4.2f}° {1e3 * m['heap_height_m']:7.1f} {dis:>9} {m['n_lost']:>5} "
            f"{'yes' if m['at_rest'] else 'no'}"
        )
    print(
        f"{result['steps']} steps, {result['wall_time_s']:.0f} s wall, "
        f"{result['particle_steps_per_s']:.3g} particle-steps/s -> {args.out}/result.json"
    )
    return 0 if result["complete"] else 130


def _best_label(material):
    from .materials import seed_facts

    return seed_facts()["best_fit"][material]["set"]


def _compare(args) -> int:
    from .errors import ParameterError, SimulationError
    from .study import StudyError, load_model, load_study
    from .study.compare import compare

    if args.seeds is not None and args.seeds < 1:
        raise InputError(f"--seeds must be >= 1, got {args.seeds}")
    if args.max_particles is not None and args.max_particles < 2:
        raise InputError(f"--max-particles must be >= 2, got {args.max_particles}")
    if args.duration is not None and not args.duration > 0:
        raise InputError(f"--duration must be > 0, got {args.duration}")
    try:
        study = load_study(args.study)
        model = load_model(args.model)
        result = compare(
            study,
            model,
            args.out,
            seeds=None if args.seeds is None else list(range(args.seeds)),
            max_particles=args.max_particles,
            duration_s=args.duration,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (StudyError, ParameterError, FileExistsError) as e:
        raise InputError(str(e)) from None
    except SimulationError as e:
        print(f"jaxdem compare: {e}", file=sys.stderr)
        return 1
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    c = result["chi2"]
    per_dof = "n/a" if c["chi2_per_dof"] is None else f"{c['chi2_per_dof']:.3g}"
    print(f"chi2/dof = {per_dof} (chi2 = {c['total']:.3g}, {c['n_compared']} values, dof = {c['dof']})")
    for line in result["failures"] or ["no measured value is off by more than 2 sigma"]:
        print(f"  {line}")
    print(f"-> {result['report']}, {Path(args.out) / 'compare.json'}")
    return 0


def _synthesize(args) -> int:
    from .errors import ParameterError, SimulationError
    from .study import StudyError
    from .study.synthetic import synthesize

    if args.noise_seed is not None and args.noise_seed < 0:
        raise InputError(f"--noise-seed must be >= 0, got {args.noise_seed}")
    try:
        result = synthesize(
            args.design,
            args.out,
            runs_dir=args.runs,
            noise_seed=args.noise_seed,
            progress=not args.no_progress,
            overwrite=args.overwrite,
        )
    except (StudyError, ParameterError, FileExistsError) as e:
        raise InputError(str(e)) from None
    except SimulationError as e:
        print(f"jaxdem synthesize: {e}", file=sys.stderr)
        return 1
    for w in result["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    study = result["study"]
    print(
        f"{len(study.experiments)} experiments, {study.n_measured} measured values, "
        f"{len(result['seeds'])} truth seeds each, noise seed {result['noise_seed']}"
    )
    print(f"-> {Path(args.out) / 'study.toml'}, measurements.csv (the answer key: truth.json, not for diagnosis)")
    return 0


def _verify(args) -> int:
    from .verify.benchmarks import run_verification
    from .verify.report import format_table, write_json

    rows = run_verification(quick=args.quick, progress=None if args.no_progress else print)
    print(format_table(rows))
    if args.json:
        write_json(rows, args.json)
    failed = [r for r in rows if not r["passed"]]
    print(f"{len(rows) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


def build_parser() -> argparse.ArgumentParser:
    from . import distributed  # light: jax is imported with the package anyway

    parser = argparse.ArgumentParser(prog="jaxdem", description="Batched, differentiable DEM in JAX.")
    sub = parser.add_subparsers(dest="command", required=True)

    a = sub.add_parser(
        "aor", help="fixed-funnel angle-of-repose test (ISO 4324), batched over parameter sets and seeds"
    )
    a.add_argument("--material", required=True, help="sawdust, tree_leaves or mixture")
    a.add_argument("--params", default="best-fit", help="'best-fit': the seed paper's set for the material")
    a.add_argument("--params-file", help="TOML file with [[set]] tables (several parameter sets)")
    a.add_argument("--seed", type=int, default=0, help="seed of the random fill (default 0)")
    a.add_argument("--seeds", type=int, help="run seeds 0 .. N-1 for every parameter set")
    a.add_argument("--particles", type=int, help="particle count (default: the paper's); the particle size is kept")
    a.add_argument("--duration", type=float, default=6.0, help="simulated time after release, s (default 6)")
    a.add_argument("--settle", type=float, default=0.3, help="settling time before release, s (default 0.3)")
    a.add_argument("--rolling", default="constant_torque", choices=["constant_torque", "epsd", "none"])
    a.add_argument(
        "--contact-variant",
        default="jaxdem",
        choices=["jaxdem", "liggghts"],  # jaxdem.contact.law.CONTACT_VARIANTS (not imported: start-up time)
        help="'liggghts': LIGGGHTS' cdt rolling torque (lever R*, no static hold, no twisting resistance) and its "
        "Coulomb rule, for parameters calibrated in LIGGGHTS (default: jaxdem's own law)",
    )
    a.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    a.add_argument("--outlet-diameter-mm", type=float, default=45.0)
    a.add_argument("--outlet-height-mm", type=float, default=150.0)
    a.add_argument("--pad-diameter-mm", type=float, default=150.0)
    a.add_argument("--cone-angle-deg", type=float, default=60.0, help="included angle of the funnel cone")
    a.add_argument("--top-diameter-mm", type=float, default=150.0)
    a.add_argument("--funnel-stl", help="use this STL/OBJ mesh as the funnel wall (give matching --outlet/--top sizes)")
    a.add_argument("--stl-scale", type=float, default=1.0, help="multiply STL coordinates (1e-3 for mm files)")
    a.add_argument(
        "--stop-at-rest",
        action="store_true",
        help="stop once every member has been at rest for 0.1 s, its funnel empty or arched (nothing out for 0.5 s)",
    )
    a.add_argument("--out", required=True, help="output folder (refused if it exists, unless --overwrite)")
    a.add_argument("--overwrite", action="store_true")
    a.add_argument("--no-progress", action="store_true")
    distributed.add_distributed_arguments(a)
    a.set_defaults(func=_aor)

    c = sub.add_parser("compare", help="simulate every experiment of a study and score a model against it")
    c.add_argument("study", help="study folder (study.toml + measurements.csv), or 'seed' for the paper's")
    c.add_argument("--model", help="model.toml: parameters, effects, calibrated parameters (default: presets)")
    c.add_argument("--out", required=True, help="output folder: report.md, compare.json, runs/")
    c.add_argument("--seeds", type=int, help="run seeds 0 .. N-1 for every experiment (default: the study's)")
    c.add_argument("--max-particles", type=int, help="cap the particle count (radius kept): a quick look")
    c.add_argument("--duration", type=float, help="simulated time after release, s (default: the study's)")
    c.add_argument("--overwrite", action="store_true", help="redo the runs and the comparison")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=_compare)

    y = sub.add_parser(
        "synthesize", help="simulate a design with a ground-truth model and write a noisy study (a hidden effect)"
    )
    y.add_argument(
        "design",
        help="design TOML ([[experiment]] or a factorial [design], [truth] model, [noise] stds), or a shipped "
        "design: " + ", ".join(sorted(f.stem for f in (Path(__file__).parent / "data" / "designs").glob("*.toml"))),
    )
    y.add_argument("--out", required=True, help="study folder to write: study.toml, measurements.csv, truth.json")
    y.add_argument("--runs", help="folder of the truth's runs (default OUT/truth_runs; complete runs are reused)")
    y.add_argument("--noise-seed", type=int, help="replace the design's noise_seed (another noise realisation)")
    y.add_argument("--overwrite", action="store_true", help="replace an existing study in OUT")
    y.add_argument("--no-progress", action="store_true")
    y.set_defaults(func=_synthesize)

    v = sub.add_parser("verify", help="closed-form verification: Hertz, Chung & Ooi, JKR, conservation, gradients")
    v.add_argument("--quick", action="store_true", help="fewer cases (about 3 minutes)")
    v.add_argument("--json", help="also write the rows as a JSON list")
    v.add_argument("--no-progress", action="store_true")
    v.set_defaults(func=_verify)

    from calibrate.cli import add_commands as add_calibration_commands

    add_calibration_commands(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .compile_cache import enable as enable_compilation_cache

    enable_compilation_cache()  # programs compiled by an earlier run are read back (jaxdem/compile_cache.py)
    # SIGTERM (kill, a batch scheduler's time limit) ends a run the way Ctrl-C does: results so far
    # written as incomplete, the checkpoint kept. A job started in the background by a script ignores
    # SIGINT (the shell's doing), so SIGTERM is the way to stop it cleanly. Python runs the handler
    # between two compiled chunks, not inside one; jaxdem/interrupts.py keeps the request alive where
    # the KeyboardInterrupt it raises is swallowed.
    handlers = threading.current_thread() is threading.main_thread()
    if handlers:
        interrupts.install()
    try:
        return args.func(args)
    except InputError as e:
        print(f"jaxdem {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        if handlers:
            interrupts.uninstall()


if __name__ == "__main__":
    sys.exit(main())
