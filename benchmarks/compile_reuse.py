"""How much of each funnel run is compiling, when several runs of one scene share a process.

A script, not a test. It runs ``jaxdem aor``'s experiment (``run_aor``) for seeds 0 .. N-1
one after another in this process, each a separate run (its own fill, its own Simulation), and
prints for each its wall time, the seconds JAX spent tracing, lowering and compiling
(``jaxdem.compile_clock``), the number of XLA compiles, and whether it ran programs of a
Simulation built earlier (``jaxdem.shared_programs``). The first run pays for the programs; the
others show what the shared programs and the rungs of ``jaxdem.rungs`` save.

    .venv/bin/python benchmarks/compile_reuse.py --particles 300 --duration 0.5 --seeds 3

Set ``JAXDEM_COMPILATION_CACHE=off`` to leave the persistent cache out of the figures (the
default keeps it, as the commands do), ``JAXDEM_SHARED_PROGRAMS=0`` to see the runs without
shared programs.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--material", default="sawdust")
    ap.add_argument("--particles", type=int, default=300)
    ap.add_argument("--duration", type=float, default=0.5, help="seconds after release")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json", type=Path, help="also write the rows here")
    args = ap.parse_args(argv)

    from jaxdem import shared_programs
    from jaxdem.compile_cache import enable
    from jaxdem.compile_clock import CompileClock
    from jaxdem.funnel.experiment import AorConfig, run_aor

    cache = enable()
    print(
        f"persistent compilation cache: {cache or 'off'}; shared programs: up to "
        f"{shared_programs.REGISTRY.capacity} scenes"
    )
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            config = AorConfig(
                material=args.material, n_particles=args.particles, duration_s=args.duration, members=[{"seed": seed}]
            )
            hits = shared_programs.REGISTRY.hits
            with CompileClock() as clock:
                t0 = time.perf_counter()
                result = run_aor(config, Path(tmp) / f"seed{seed}", progress=False)
                wall = time.perf_counter() - t0
            member = result["members"][0]
            row = {
                "seed": seed,
                "wall_s": wall,
                "compile_s": clock.seconds,
                "xla_compiles": clock.count,
                "shared_programs": shared_programs.REGISTRY.hits > hits,
                "steps": result["steps"],
                "aor_formula_deg": member["aor_formula_deg"],
            }
            rows.append(row)
            print(
                f"seed {seed}: wall {wall:7.1f} s  compiling {clock.seconds:6.1f} s  ({clock.count} XLA compiles)  "
                f"shared programs: {'yes' if row['shared_programs'] else 'no '}  "
                f"AoR formula {row['aor_formula_deg']:.2f} deg",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
