"""Throughput and memory benchmark of the engine (a script, not a test).

A settled pile of about 2000 polydisperse spheres (sawdust-like: G = 6 MPa,
Hertz–Mindlin + constant-torque rolling + JKR) in a cylindrical container.
Each case runs in its own process so that peak memory (max RSS) is the case's:

  single     one parameter set, float32: particle-steps/s, compile time
  batch8     8 parameter sets in one vmap batch
  batch32    32 parameter sets
  grad200 / grad1000 / grad5000
             reverse-mode gradient (float64, jax.checkpoint segments of
             ~sqrt(K) steps) of the mean particle height after K steps with
             respect to every calibratable parameter: time and peak memory

Usage: .venv/bin/python benchmarks/throughput.py [--cases single,batch8,...] [--particles 2000]
The settled pile is cached in benchmarks/.cache/ (first run settles it).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

CACHE = Path(__file__).parent / ".cache"
CASES = ("single", "batch8", "batch32", "grad200", "grad1000", "grad5000")


def scene(n: int, dtype: str):
    import numpy as np

    import jaxdem  # noqa: F401
    from jaxdem.contact.law import ContactLaw
    from jaxdem.model import Model
    from jaxdem.params import make_params
    from jaxdem.simulation import Simulation
    from jaxdem.timestep import choose_time_step
    from jaxdem.walls import ConeWall, PlaneWall

    rng = np.random.default_rng(0)
    radius = 0.003 * rng.uniform(0.9, 1.1, n)
    params = make_params(
        shear_modulus=[6e6],
        poisson=[0.3],
        density=[383.0],
        restitution=0.2,
        static_friction=0.6,
        rolling_friction=0.1,
        surface_energy=0.05,
        wall_shear_modulus=(7e10,),
        wall_poisson=(0.3,),
    )
    dt = choose_time_step(params, radius, np.zeros(n, int))
    R = 0.05
    walls = (PlaneWall("floor", (0, 0, 0), (0, 0, 1)), ConeWall("container", 0.0, R, 0.5, R))
    model = Model(
        dt=dt,
        domain_lower=(-R - 0.01, -R - 0.01, -0.01),
        domain_upper=(R + 0.01, R + 0.01, 0.52),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=walls,
        attraction_margin=1e-5,
        dtype=dtype,
    )
    sim = Simulation(model, radius, np.zeros(n, np.int32))
    return sim, params, radius


def settled_positions(n: int):
    import numpy as np

    path = CACHE / f"pile_{n}.npz"
    if path.exists():
        return np.load(path)["position"]
    sim, params, radius = scene(n, "float32")
    # loose lattice in the cylinder, then settle under gravity
    s = 2.3 * radius.max()
    per_layer = [
        (x, y) for x in np.arange(-0.045, 0.045, s) for y in np.arange(-0.045, 0.045, s) if x * x + y * y < 0.044**2
    ]
    pts = [(x, y, s * (0.6 + k // len(per_layer))) for k in range(n) for (x, y) in [per_layer[k % len(per_layer)]]]
    state = sim.init(params, np.array(pts))
    print(f"settling a pile of {n} spheres (cached afterwards) ...", file=sys.stderr, flush=True)
    state = sim.run(params, state, int(0.4 / sim.model.dt))
    CACHE.mkdir(exist_ok=True)
    pos = np.asarray(state.position[0])
    np.savez(path, position=pos)
    return pos


def run_case(case: str, n: int) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdem.params import broadcast_batch

    position = settled_positions(n)
    if case.startswith("grad"):
        steps = int(case[4:])
        sim, params, _ = scene(n, "float64")
        state = sim.init(params, position)
        state = sim.prepare_for_gradient(params, state, steps)
        p = sim.check_params(broadcast_batch(params, 1))

        def loss(p):
            final = sim.rollout(p, state, steps)
            return jnp.mean(final.position[..., 2])

        grad = jax.jit(jax.grad(loss))
        t = time.perf_counter()
        g = grad(p)
        jax.block_until_ready(g)
        first = time.perf_counter() - t
        t = time.perf_counter()
        g = grad(p)
        jax.block_until_ready(g)
        run = time.perf_counter() - t
        finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
        return {
            "case": case,
            "steps": steps,
            "particles": n,
            "compile_plus_run_s": first,
            "gradient_s": run,
            "finite": finite,
            "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    batch = {"single": 1, "batch8": 8, "batch32": 32}[case]
    sim, params, _ = scene(n, "float32")
    params = broadcast_batch(params, batch)
    state = sim.init(params, position)
    t = time.perf_counter()
    state = sim.run(params, state, 10, chunk=10)
    jax.block_until_ready(state.position)
    compile_s = time.perf_counter() - t
    steps = 200 if batch == 1 else 50
    # through Simulation.run, as every command runs: a batch is sharded over the CPU devices (one per
    # core since session 16, jaxdem/__init__.py); the step count is traced, so the call above compiled it
    t = time.perf_counter()
    out = sim.run(params, state, steps, chunk=steps)
    jax.block_until_ready(out.position)
    wall = time.perf_counter() - t
    rebuilds = int(np.asarray(out.n_rebuilds)[0] - np.asarray(state.n_rebuilds)[0])
    return {
        "case": case,
        "batch": batch,
        "particles": n,
        "steps": steps,
        "compile_s": compile_s,
        "step_ms": 1e3 * wall / steps,
        "particle_steps_per_s": n * batch * steps / wall,
        "rebuilds": rebuilds,
        "neighbor_capacity": int(state.nbrs.idx.shape[-1]),
        "devices": len(jax.devices()),
        "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: run one case in this process
    ap.add_argument("--json", help="write all rows to this file")
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(args.case, args.particles)))
        return
    settled_positions(args.particles)
    rows = []
    for case in args.cases.split(","):
        proc = subprocess.run(
            [sys.executable, __file__, "--case", case, "--particles", str(args.particles)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            print(f"{case}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        rows.append(row)
        if case.startswith("grad"):
            print(
                f"{case:9s} N={row['particles']} K={row['steps']:5d}  gradient {row['gradient_s']:8.1f} s  "
                f"(first call incl. compile {row['compile_plus_run_s']:.1f} s)  peak RSS {row['peak_rss_MB']:7.0f} MB  "
                f"finite={row['finite']}",
                flush=True,
            )
        else:
            print(
                f"{case:9s} N={row['particles']} B={row['batch']:3d}  "
                f"{row['particle_steps_per_s']:.3e} particle-steps/s  "
                f"({row['step_ms']:.2f} ms/step, compile {row['compile_s']:.1f} s, K={row['neighbor_capacity']}, "
                f"rebuilds {row['rebuilds']}/{row['steps']}, {row['devices']} devices)  "
                f"peak RSS {row['peak_rss_MB']:7.0f} MB",
                flush=True,
            )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
