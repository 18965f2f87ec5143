"""GPU benchmark of the funnel scene: throughput by batch size, peak memory, one gradient window.

Cases (each in its own process, so that the peak memory is the case's own):

  batch B    the angle-of-repose funnel (sawdust, the paper's 1946 particles, JKR +
             constant-torque rolling, cell list) filled and released, B members
             (friction varied), float32: particle-steps/s over ``--steps`` steps after
             a warm-up run that compiles; the batch is sharded over every device
             present (jaxdem.distributed) when there are several
  grad       one calibration gradient window: ``jax.grad`` of the mean particle
             height after ``--grad-steps`` steps through ``Simulation.rollout``
             (jax.checkpoint segments) of a small funnel scene, float64: the time of
             one gradient, and of the first call that also compiles

Peak memory is ``jax.devices()[0].memory_stats()['peak_bytes_in_use']`` (device 0;
reported as n/a where the backend has no memory statistics, e.g. the CPU) and the
process's peak RSS. Sized for under 5 minutes on one GPU with the defaults (not yet timed on
one: no GPU was available when it was written).

Usage: .venv/bin/python benchmarks/gpu.py [--quick] [--batches 1,8,64,256] [--steps 500]
           [--particles 1946] [--grad-steps 1000] [--grad-particles 100] [--json rows.json]
``--quick``: tiny sizes (30 particles, batches 1 and 4, 20 steps, a 20-step gradient) so
that the script can be checked on a CPU in a couple of minutes.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def funnel(n_particles: int, batch: int, dtype: str):
    """The prepared funnel scene with ``batch`` members that share one fill (different friction)."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxdem.funnel.experiment import AorConfig, prepare

    config = AorConfig(material="sawdust", members=[{"seed": 0}], n_particles=n_particles, duration_s=10.0, dtype=dtype)
    run = prepare(config)
    params = jax.tree_util.tree_map(lambda x: jnp.repeat(jnp.asarray(x), batch, axis=0), run.params)
    scale = jnp.asarray(1.0 + 0.2 * np.arange(batch) / max(1, batch - 1))[:, None, None]
    pp = dataclasses.replace(params.pp, static_friction=params.pp.static_friction * scale)
    params = dataclasses.replace(params, pp=pp)
    positions = np.broadcast_to(run.positions[0], (batch,) + run.positions.shape[1:])
    return run.sim, params, positions


def peak_memory():
    import jax

    stats = jax.devices()[0].memory_stats()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return (stats or {}).get("peak_bytes_in_use"), rss


def run_batch(batch: int, n: int, steps: int) -> dict:
    import jax
    import numpy as np

    t = time.perf_counter()
    sim, params, positions = funnel(n, batch, "float32")
    state = sim.init(params, positions)
    setup = time.perf_counter() - t
    t = time.perf_counter()
    state = sim.run(params, state, max(1, steps // 5), chunk=steps)  # compiles (and grows lists if needed)
    warm = time.perf_counter() - t
    t = time.perf_counter()
    out = sim.run(params, state, steps, chunk=steps)
    wall = time.perf_counter() - t
    mesh = sim._mesh(batch)
    gpu, rss = peak_memory()
    return {
        "case": f"batch{batch}",
        "batch": batch,
        "particles": sim.n_particles,
        "steps": steps,
        "devices": 1 if mesh is None else int(mesh.devices.size),
        "batch_mode": sim.batch_mode,
        "setup_s": setup,
        "compile_and_warmup_s": warm,
        "step_ms": 1e3 * wall / steps,
        "particle_steps_per_s": sim.n_particles * batch * steps / wall,
        "rebuilds": int(np.asarray(out.n_rebuilds)[0] - np.asarray(state.n_rebuilds)[0]),
        "neighbor_capacity": int(out.nbrs.idx.shape[-1]),
        "peak_gpu_bytes": gpu,
        "peak_rss_MB": rss,
        "device": str(jax.devices()[0].device_kind),
    }


def run_grad(n: int, steps: int) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxdem.params import broadcast_batch

    sim, params, positions = funnel(n, 1, "float64")
    state = sim.init(params, positions)
    state = sim.prepare_for_gradient(params, state, steps)  # capacity for the whole window
    p = sim.check_params(broadcast_batch(params, 1))

    def loss(p):
        return jnp.mean(sim.rollout(p, state, steps).position[..., 2])

    grad = jax.jit(jax.grad(loss))
    t = time.perf_counter()
    jax.block_until_ready(grad(p))
    first = time.perf_counter() - t
    t = time.perf_counter()
    g = jax.block_until_ready(grad(p))
    wall = time.perf_counter() - t
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
    gpu, rss = peak_memory()
    return {
        "case": "grad",
        "particles": sim.n_particles,
        "steps": steps,
        "first_call_s": first,
        "gradient_s": wall,
        "finite": finite,
        "peak_gpu_bytes": gpu,
        "peak_rss_MB": rss,
        "device": str(jax.devices()[0].device_kind),
    }


def _mb(x):
    return "n/a" if x is None else f"{x / 2**20:.0f} MB"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, to check the script on a CPU")
    ap.add_argument("--batches", help="comma-separated batch sizes (default 1,8,64,256; quick: 1,4)")
    ap.add_argument("--steps", type=int, help="timed steps per batch case (default 500; quick: 20)")
    ap.add_argument("--particles", type=int, help="funnel particles (default 1946, the paper's; quick: 30)")
    ap.add_argument("--grad-steps", type=int, help="steps of the gradient window (default 1000; quick: 20)")
    ap.add_argument("--grad-particles", type=int, help="particles of the gradient scene (default 100; quick: 30)")
    ap.add_argument("--json", help="also write the rows to this file")
    ap.add_argument("--case", help=argparse.SUPPRESS)  # internal: one case in this process
    args = ap.parse_args()
    q = args.quick
    batches = [int(b) for b in (args.batches or ("1,4" if q else "1,8,64,256")).split(",")]
    steps = args.steps or (20 if q else 500)
    n = args.particles or (30 if q else 1946)
    grad_steps = args.grad_steps or (20 if q else 1000)
    grad_n = args.grad_particles or (30 if q else 100)
    if args.case:
        sys.path.insert(0, str(ROOT))
        row = run_grad(grad_n, grad_steps) if args.case == "grad" else run_batch(int(args.case[5:]), n, steps)
        print("ROW " + json.dumps(row), flush=True)
        return 0
    import jax

    sys.path.insert(0, str(ROOT))
    import jaxdem  # noqa: F401

    devices = jax.devices()
    print(f"{len(devices)} device(s): {devices[0].device_kind} ({jax.default_backend()})", flush=True)
    rows, t_all = [], time.perf_counter()
    passthrough = [f"--steps={steps}", f"--particles={n}", f"--grad-steps={grad_steps}", f"--grad-particles={grad_n}"]
    for case in [f"batch{b}" for b in batches] + ["grad"]:
        proc = subprocess.run(
            [sys.executable, __file__, "--case", case, *passthrough], capture_output=True, text=True, cwd=ROOT
        )
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("ROW ")]
        if proc.returncode != 0 or not lines:
            print(f"{case}: failed (rc {proc.returncode})\n{proc.stderr[-3000:]}", file=sys.stderr, flush=True)
            continue
        row = json.loads(lines[-1][4:])
        rows.append(row)
        if case == "grad":
            print(
                f"gradient window: jax.grad through Simulation.rollout of {row['steps']} steps, "
                f"N={row['particles']}, float64: {row['gradient_s']:.2f} s per gradient "
                f"(first call incl. compile {row['first_call_s']:.1f} s), finite={row['finite']}, "
                f"peak GPU memory {_mb(row['peak_gpu_bytes'])}, peak RSS {row['peak_rss_MB']:.0f} MB",
                flush=True,
            )
        else:
            print(
                f"funnel N={row['particles']} B={row['batch']:4d}: {row['particle_steps_per_s']:.3e} particle-steps/s "
                f"({row['step_ms']:.3f} ms/step over {row['steps']} steps, {row['devices']} device(s), "
                f"{row['batch_mode']}, compile+warm-up {row['compile_and_warmup_s']:.1f} s, "
                f"rebuilds {row['rebuilds']}, K={row['neighbor_capacity']})  "
                f"peak GPU memory {_mb(row['peak_gpu_bytes'])}, peak RSS {row['peak_rss_MB']:.0f} MB",
                flush=True,
            )
    print(f"total {time.perf_counter() - t_all:.0f} s", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0 if len(rows) == len(batches) + 1 else 1


if __name__ == "__main__":
    sys.exit(main())
