"""Where a step of the cross-check funnel goes during the discharge: the whole step, the neighbour
rebuild and the rebuild's parts.

A script, not a test. It builds the LIGGGHTS cross-check's matched scene
(``experiments/liggghts_crosscheck.py``: mesh funnel, LIGGGHTS' contact law, one seed), fills
and settles it, removes the plug, runs to ``--at`` seconds after release as ``jaxdem aor`` does
(the same chunks, list tightening included), then times on that state, each call repeated and
the median printed in milliseconds:

* a chunk of ``--steps`` steps (the per-step cost as a run sees it, rebuilds included) and the
  rebuilds it made;
* one rebuild of every list (``Simulation._rebuild``) and, apart, its parts: the update of
  the rows (``neighbors.update_rows``), the half list's slots, the history carried onto them,
  and each wall's list;
* one step without a rebuild (``Simulation._advance``), compiled alone, so with the copies a
  program boundary costs: an upper bound of the step's share; and, compiled alone the same way, its
  pair forces, its wall contacts and forces (every wall) and a mesh wall's contact geometry.

Since session 34 the lists are cut as ``jaxdem aor`` cuts them, the emptied funnel's to one idle row
included (before, the script kept the funnel's floor list, which runs no longer evaluate).

    .venv/bin/python benchmarks/discharge_step.py --seed 2 --at 0.5

Session 28 (2-core AMD EPYC without AVX-512, seed 2, 0.5 s after release, 1846 particles active,
47 rebuilds per 1000 steps), two runs an hour apart on the same state: 1.60 and 1.13 ms per step;
a rebuild 10.1 and 11.0 ms, of it jax-md's update 12.5 and 6.6 ms and the funnel mesh's list
4.6 and 3.1 ms when compiled alone. The machine's speed drifts that much: compare figures
from one sitting only.

Session 29, the same state, the session-28 code (a worktree at ``a69dd31``) and the rows' new
update (``neighbors.update_rows``, commit ``3db0040``) one after the other: 1.473 against 1.405 ms
per step; a rebuild 16.5 against 9.4 ms, of it the rows' update 11.1 against 3.5 ms.

Session 34, seed 2, 0.5 s after release (1847 active, P = 6144, mesh rows 512 x 8 candidates): 0.97 ms
per step in a chunk; compiled alone, the pair forces 0.73 ms, the walls' 0.72 ms, of which the mesh
funnel's contact geometry 0.39 ms (``runs/s34/parts.py``, the same parts on session 31's saved state).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))


def _median_ms(fn, *args, reps: int) -> tuple[float, float]:
    import jax

    jax.block_until_ready(fn(*args))  # compile and warm up outside the timing
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)), 1e3 * float(np.min(times))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--at", type=float, default=0.5, help="seconds after release (default 0.5)")
    ap.add_argument("--steps", type=int, default=1000, help="steps per timed chunk (default 1000)")
    ap.add_argument("--reps", type=int, default=20, help="repetitions of each timed call (default 20)")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import liggghts_crosscheck as cc

    from jaxdem import compile_cache, forces, neighbors, wall_lists
    from jaxdem.funnel import experiment

    compile_cache.enable()
    scene = cc.build_scene(args.seed, duration_s=6.0)
    run = scene.prepared
    sim, params = run.sim, run.params
    state = sim.init(params, run.positions)
    state = sim.run(params, state, scene.settle_steps, chunk=scene.record_every)
    state = sim.set_wall(state, "plug", enabled=False)
    done, target = 0, int(round(args.at / sim.model.dt))
    masses = jnp.asarray(run.particles.mass(), sim.dtype)
    outlet_z = run.config.geometry.outlet_z_m
    while done < target:  # as jaxdem aor's loop: chunks, then the lists cut where it pays
        n = min(scene.record_every, target - done)
        state = sim.run(params, state, n, chunk=n)
        done += n
        in_funnel = np.asarray(experiment._fraction_in_funnel(state, masses, outlet_z))
        state = sim.tighten_pair_list(state, scene.main_steps - done)
        # the emptied funnel's list cut to one idle row, as jaxdem aor does (before session 34 the script kept
        # its floor list, so its heap-phase figures carried about 11 % of a step that runs no longer have)
        state = sim.tighten_wall_lists(state, scene.main_steps - done, idle=experiment._discharged(True, in_funnel))
    params = sim.check_params(params)
    print(
        f"seed {args.seed}, {done * sim.model.dt:.3f} s after release: {int(state.active.sum())} active particles, "
        f"rows K = {state.nbrs.idx.shape[-1]}, half list P = {state.pair_slots.shape[-1]}, "
        f"wall rows {[int(ws.rows.shape[-1]) for ws in state.walls]}"
    )

    end = sim._jit_chunk(params, state, args.steps)
    rebuilds = int(end.n_rebuilds[0] - state.n_rebuilds[0])
    per_step = _median_ms(sim._jit_chunk, params, state, args.steps, reps=4)[0] / args.steps
    print(f"step in a chunk of {args.steps}: {per_step:.3f} ms ({rebuilds} rebuilds)")

    spec, reach = sim.spec, sim.skin + sim.model.attraction_margin
    P = state.pair_slots.shape[-1]
    parts = {
        "rebuild, all lists": (jax.jit(jax.vmap(sim._rebuild)), (state,)),
        "  update of the rows": (
            jax.jit(jax.vmap(lambda s: neighbors.update_rows(spec, s.nbrs, neighbors.to_box(spec, s.position)))),
            (state,),
        ),
        "  half-list slots": (
            jax.jit(jax.vmap(lambda s: neighbors.pair_slots(s.nbrs.idx, P, s.position, s.radius, sim.pair_reach))),
            (state,),
        ),
        "  history carried": (
            jax.jit(
                jax.vmap(lambda s: sim._carry_history(s.nbrs.idx, s.pair_slots, s.nbrs.idx, s.pair_slots, s.history))
            ),
            (state,),
        ),
    }
    for k, (wall, aux) in enumerate(zip(sim.model.walls, sim.wall_aux, strict=True)):

        def wall_rebuild(s, wall=wall, aux=aux, k=k):
            ws, cand = s.walls[k], s.walls[k].candidates
            if wall_lists.is_mesh(wall):
                cand, _ = wall.candidates(s.position, s.radius, ws.offset, reach, aux, wall_lists.slots(wall, ws))
            return wall_lists.rebuild(wall, ws, aux, s.position, s.radius, reach, cand, ws.rows.shape[0])

        parts[f"  wall {k} ({type(wall).__name__}) list"] = (jax.jit(jax.vmap(wall_rebuild)), (state,))
    parts["step without a rebuild, compiled alone"] = (jax.jit(jax.vmap(sim._advance)), (params, state))
    model, pair_fx = sim.model, forces._pair_effects(sim.model, params, "pair")

    def pair_forces(p, s):
        m, inertia = forces.masses(p, s)
        return forces.particle_pairs(model, p, s, m, inertia, pair_fx)[:2]

    def wall_forces(p, s):
        m, inertia = forces.masses(p, s)
        return forces.wall_contacts(model, p, s, m, inertia, sim.wall_aux, pair_fx)[:2]

    parts["  of it: the pair forces"] = (jax.jit(jax.vmap(pair_forces)), (params, state))
    parts["  of it: every wall's contacts and forces"] = (jax.jit(jax.vmap(wall_forces)), (params, state))
    for k, wall in enumerate(sim.model.walls):
        if wall_lists.is_mesh(wall):

            def mesh_geometry(s, wall=wall, aux=sim.wall_aux[k], k=k):
                c = forces.listed_wall_geometry(model, s, wall, s.walls[k], aux)[1]
                return c.distance, c.normal

            parts[f"    of that: wall {k}'s contact geometry"] = (jax.jit(jax.vmap(mesh_geometry)), (state,))
    for name, (fn, fn_args) in parts.items():
        med, best = _median_ms(fn, *fn_args, reps=args.reps)
        print(f"{name:44s} {med:8.3f} ms (best {best:.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
