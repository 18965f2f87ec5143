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
    .venv/bin/python experiments/hidden_effect_proof.py --out runs/proof-small --designs small_air_drag,small_control
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--designs", default="hidden_air_drag,hidden_wall_friction,control")
    ap.add_argument(
        "--candidates",
        default=None,
        help="comma-separated effects to try (default, as for jaxdem diagnose: every catalog effect)",
    )
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument(
        "--resume",
        action="store_true",
        help="read back a compare or diagnosis already finished in --out on the same study, candidates and seeds "
        "(the calibration resumes from its checkpoint either way)",
    )
    args = ap.parse_args(argv)

    from calibrate.config import OptimizerConfig
    from calibrate.proof import prove_design
    from calibrate.slices import slice_ends
    from jaxdem.io.results import provenance, write_json

    optimizer = dataclasses.replace(OptimizerConfig(), iterations=args.iterations, seeds=args.seeds, starts=1)
    out = Path(args.out)
    rows = []
    for d in args.designs.split(","):
        d = d.strip()
        candidates = [c.strip() for c in args.candidates.split(",")] if args.candidates else None
        rows.append(
            prove_design(
                d,
                out / Path(d).stem,
                optimizer=optimizer,
                candidates=candidates,
                progress=not args.no_progress,
                resume=args.resume,
            )
        )
    print(f"{'design':<22} {'chi2/dof':>9} {'verdict':>16} {'after':>7} {'recovered':>18} {'truth':>8}  checks")
    for r in rows:
        after = f"{r['chi2_dof_after']:.2f}" if "chi2_dof_after" in r else "-"
        rec = f"{r['recovered']:.3g} ± {r['recovered_std']:.2g}" if "recovered" in r else "-"
        truth = r.get("truth")
        checks = ", ".join(f"{k} {'ok' if v else 'FAIL'}" for k, v in r["checks"].items())
        print(
            f"{r['design']:<22} {r['compare_chi2_dof'] or float('nan'):9.2f} {r['verdict']:>16} {after:>7} "
            f"{rec:>18} {truth if truth is not None else '-':>8}  {checks}"
        )
        print(
            f"    cost: diagnose {r['diagnose_particle_steps']:.3g} particle-steps"
            + (f", calibrate {r['calibrate_particle_steps']:.3g}" if "calibrate_particle_steps" in r else "")
        )
        if "recovered_interval" in r:
            scan = r["recovered_interval"]
            ends = slice_ends(scan)
            print(
                f"    chi2 scan: allowed {scan['interval'][0]:.3g} to {scan['interval'][1]:.3g}"
                f" ({ends[0]} below, {ends[1]} above)"
            )
        if "moved_from" in r:
            print(f"    the fit stopped at {r['moved_from']:.3g}; its chi2 scan moved it")
        if r.get("misfit_scale", 1.0) > 1.0:
            print(f"    std widened x{r['misfit_scale']:.3g} (sqrt of chi2/dof after)")
    write_json(out / "proof.json", {"rows": rows, "optimizer": dataclasses.asdict(optimizer), **provenance()})
    print(f"-> {out / 'proof.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
