"""Hidden-effect proof: synthesize studies with a hidden effect (and a control), then compare, diagnose,
add the recommended effect, calibrate, and check the error falls and the strength is recovered.

For each design (default: the shipped ``hidden_air_drag``, ``hidden_wall_friction`` and ``control``):

1. ``synthesize`` the study (truth runs + seeded measurement noise; the answer key ``truth.json`` is
   read only at the end, to score the result);
2. ``compare`` the starting model (the presets, no effects) -- does it flag the misfit?
3. ``diagnose`` it over the candidate effects -- is the hidden effect ranked first? does the control
   give ``none``?
4. if a verdict is given, add that effect with bounds to the model and ``calibrate`` it on the study --
   chi²/dof before and after, and the recovered strength against the truth in units of its std.

Prints one table and writes ``--out/proof.json``. On the 2-core development machine the shipped designs
(six experiments of 700-1000 particles, 3 s) take many hours; ``--designs`` also takes design files,
so a smaller design (fewer, smaller samples, shorter runs) gives a quicker, rougher version.

Usage::

    .venv/bin/python experiments/hidden_effect_proof.py --out runs/proof
    .venv/bin/python experiments/hidden_effect_proof.py --out runs/proof-small --designs hidden_air_drag,control
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CANDIDATES = "air_drag,wall_friction,rolling_friction,cohesion"
BOUNDS = {"air_drag": (0.0, 20.0), "wall_friction": (-0.5, 0.4), "rolling_friction": (-0.1, 0.3), "cohesion": (0, 0.5)}


def run_design(design: str, out: Path, optimizer, candidates, progress: bool) -> dict:
    from calibrate.diagnose import diagnose
    from calibrate.study_job import calibrate_study
    from jaxdem.study import load_model, load_study
    from jaxdem.study.compare import compare
    from jaxdem.study.synthetic import synthesize

    study_dir = out / design / "study"
    if not (study_dir / "measurements.csv").exists():
        synthesize(design, study_dir, progress=progress)
    study = load_study(study_dir)
    model = load_model(None)
    cmp = compare(study, model, out / design / "compare", progress=progress, overwrite=True)
    diag = diagnose(
        study, model, out / design / "diagnose", candidates=candidates, optimizer=optimizer, progress=progress
    )
    row = {
        "design": design,
        "compare_chi2_dof": cmp["chi2"]["chi2_per_dof"],
        "compare_failures": cmp["failures"],
        "verdict": diag["verdict"],
        "ranking": [(r["effect"], r["statistic"], r["p_value"]) for r in diag["ranking"]],
        "diagnose_particle_steps": diag["cost"]["particle_steps"],
    }
    truth = json.loads((study_dir / "truth.json").read_text())  # the answer key: read only to score
    hidden = {n: truth["truth"]["strengths"][n] for n in truth["truth"]["hidden_effects"]}
    row["hidden"] = hidden
    if diag["verdict"] != "none":
        name = diag["verdict"]
        with_effect = model.with_effect(name, 0.0, BOUNDS.get(name, (-1.0, 1.0)))
        cal = calibrate_study(study, with_effect, out / design / "calibrate", optimizer=optimizer, progress=progress)
        value, std = cal["params"][f"effects.{name}"], cal["param_std"][f"effects.{name}"]
        row.update(
            chi2_dof_before=cal["chi2_dof_before"],
            chi2_dof_after=cal["chi2_dof_after"],
            recovered=value,
            recovered_std=std,
            truth=hidden.get(name),
            recovered_sigmas=(value - hidden[name]) / std if name in hidden and std > 0 else None,
            calibrate_particle_steps=cal["cost"]["particle_steps"],
        )
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--designs", default="hidden_air_drag,hidden_wall_friction,control")
    ap.add_argument("--candidates", default=CANDIDATES)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from calibrate.config import OptimizerConfig
    from jaxdem.io.results import provenance, write_json

    optimizer = dataclasses.replace(OptimizerConfig(), iterations=args.iterations, seeds=args.seeds, starts=1)
    out = Path(args.out)
    rows = [
        run_design(d.strip(), out, optimizer, args.candidates.split(","), not args.no_progress)
        for d in args.designs.split(",")
    ]
    print(f"{'design':<22} {'chi2/dof':>9} {'verdict':>16} {'after':>7} {'recovered':>18} {'truth':>8}")
    for r in rows:
        after = f"{r['chi2_dof_after']:.2f}" if "chi2_dof_after" in r else "-"
        rec = f"{r['recovered']:.3g} ± {r['recovered_std']:.2g}" if "recovered" in r else "-"
        truth = r.get("truth")
        print(
            f"{r['design']:<22} {r['compare_chi2_dof'] or float('nan'):9.2f} {r['verdict']:>16} {after:>7} "
            f"{rec:>18} {truth if truth is not None else '-':>8}"
        )
    write_json(out / "proof.json", {"rows": rows, "optimizer": dataclasses.asdict(optimizer), **provenance()})
    print(f"-> {out / 'proof.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
