"""Forward runs of a calibration batch and gradients through windows of them.

Contract: :func:`forward` runs every member of a :class:`~calibrate.scene.Scene`
(fill, settle with the plug in, release, discharge until the scene's duration)
for the values ``theta`` [B, P] and returns the measured observables of each
member (the same measurement code as ``jaxdem aor``) and the states at the
starts of the differentiated windows. :func:`window_sensitivities` returns,
per member, the derivative of the soft surrogates (:mod:`calibrate.surrogate`)
at the end of a window of ``window_steps`` steps started from each saved state,
with respect to every calibrated parameter, by forward-mode differentiation
(``jax.jvp``, all parameters in one ``vmap`` over tangents, so the primal run
is shared). Forward mode needs no stored trajectory, so memory does not grow
with the window length.

Why windows (truncated gradients): pathwise gradients of a dense granular
flow grow by about x40 per 1000 steps and carry no information beyond
1000-2000 steps, while the heap forms over tens of thousands. Each window
measures how the parameters change the heap's growth over a short stretch
started from the true state of the forward run; the windows are spread over
the heap-forming phase and their effects are added, scaled by the ratio of the
forming time to the differentiated time (the effects of earlier windows on
later ones, the chaotic part, are what is cut off).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.errors import LIST_OVERFLOW, union_code
from jaxdem.funnel.experiment import _discharge_time, _discharged, _fraction_in_funnel
from jaxdem.funnel.measure import heap_metrics

from .scene import Scene, build_scene, member_theta
from .surrogate import SOFT_NAMES, batch_soft_observables, observable_rates

CHUNK_S = 0.02  # host checks (errors, overflow) and discharge records every 20 ms simulated


@dataclasses.dataclass
class ForwardResult:
    observables: list  # per member: {observable: value}
    snapshots: list  # states at window starts (batched)
    snapshot_times: list  # s after release
    particle_steps: int
    wall_time_s: float
    records: dict


def window_starts(scene: Scene, n_windows: int, window_steps: int) -> list[int]:
    """Steps after release at which windows start: spread over the heap-forming phase."""
    g = 9.81
    geometry = scene.run.config.geometry
    dt = scene.sim.model.dt
    fall = math.sqrt(2.0 * max(geometry.outlet_z_m - geometry.pad_z_m, 1e-6) / g)
    n_main = int(round(scene.aor.duration_s / dt))
    first = int(fall / dt)
    last = max(first + 1, n_main - window_steps)
    return [int(first + (last - first) * (k + 0.5) / n_windows) for k in range(n_windows)]


def measure(scene: Scene, state, records) -> list[dict]:
    run = scene.run
    masses = run.particles.mass()
    out = []
    times = records["time_s"]
    fractions = np.asarray(records["fraction_in_funnel"]) if times else np.zeros((0, scene.batch))
    for b in range(scene.batch):
        pos = np.asarray(state.position[b], float)
        m = heap_metrics(pos, run.particles.radius, masses, np.asarray(state.active[b]), run.config.geometry)
        f_b = fractions[:, b].tolist() if len(fractions) else []
        t_d = _discharge_time(times, f_b)
        if t_d is None:  # not empty yet: extrapolate the mean discharge rate (documented in the result)
            left = f_b[-1] if f_b else 1.0
            t_d = times[-1] / max(1.0 - left, 1e-3) if times else math.inf
        out.append(
            {
                "aor_formula_deg": m["aor_formula_deg"],
                "aor_image_deg": m["aor_image_deg"],
                "heap_height_mm": 1e3 * m["heap_height_m"],
                "bulk_density_kg_m3": m["bulk_density_kg_m3"],
                "discharge_time_s": float(t_d),
                "fraction_left_in_funnel": float(f_b[-1]) if f_b else 1.0,
                "mass_on_pad_g": 1e3 * m["mass_on_pad_kg"],
                "n_on_pad": m["n_on_pad"],
                "n_lost": int(run.particles.n - np.asarray(state.active[b]).sum()),
            }
        )
    return out


def forward(scene: Scene, theta_members, snapshot_steps=(), progress=None) -> ForwardResult:
    """Run all members to the scene's duration; ``snapshot_steps``: steps after release to keep states at."""
    sim, run = scene.sim, scene.run
    dt = sim.model.dt
    params = scene.params(jnp.asarray(theta_members))
    masses = jnp.asarray(run.particles.mass(), sim.dtype)
    # one compiled chunk length for the whole run (a new length would recompile the step loop):
    # settling, the main run and the window starts are all rounded to whole chunks
    chunk = max(1, int(round(CHUNK_S / dt)))
    n_settle = chunk * int(math.ceil(scene.aor.settle_s / dt / chunk))
    n_main = chunk * max(1, int(round(scene.aor.duration_s / dt / chunk)))
    marks = sorted({chunk * max(1, int(round(s / chunk))) for s in snapshot_steps if 0 <= s < n_main})
    t0 = time.perf_counter()
    state = sim.init(params, run.positions)
    for _ in range(n_settle // chunk):
        state = sim.run(params, state, chunk, chunk=chunk)
    state = sim.set_wall(state, "plug", enabled=False)
    records = {"time_s": [], "fraction_in_funnel": []}
    snapshots, done = [], 0
    while done < n_main:
        state = sim.run(params, state, chunk, chunk=chunk)
        done += chunk
        in_funnel = np.asarray(_fraction_in_funnel(state, masses, run.config.geometry.outlet_z_m))
        if done > (marks[-1] if marks else 0):  # the windows start from snapshots of one shape (one compile)
            state = sim.tighten_pair_list(state, n_main - done)
            state = sim.tighten_wall_lists(state, n_main - done, idle=_discharged(True, in_funnel))
        if done in marks:
            snapshots.append(state)
        records["time_s"].append(done * dt)
        records["fraction_in_funnel"].append(in_funnel.tolist())
        if progress is not None:
            progress(done / n_main)
    wall = time.perf_counter() - t0
    steps = n_settle + n_main
    return ForwardResult(
        observables=measure(scene, state, records),
        snapshots=snapshots,
        snapshot_times=[m * dt for m in marks],
        particle_steps=steps * run.particles.n * scene.batch,
        wall_time_s=wall,
        records=records,
    )


class WindowGradient:
    """Compiled forward-mode derivative of the surrogates over one window (one compilation per scene)."""

    def __init__(self, scene: Scene, window_steps: int):
        self.scene, self.window_steps = scene, window_steps
        sim, run = scene.sim, scene.run
        radius = jnp.asarray(run.particles.radius, sim.dtype)
        mass = jnp.asarray(run.particles.mass(), sim.dtype)
        P = scene.problem.space.size
        geometry = run.config.geometry

        def soft_end(theta, state):
            params = scene.params(theta)
            end = sim.rollout(params, state, window_steps)
            return batch_soft_observables(end, radius, mass, geometry), end.error

        def derivatives(theta, state):
            B = theta.shape[0]
            basis = jnp.broadcast_to(jnp.eye(P, dtype=theta.dtype)[:, None, :], (P, B, P))

            def along(t):
                (_, err), (d_soft, _) = jax.jvp(lambda th: soft_end(th, state), (theta,), (t,))
                return d_soft, err

            d_soft, err = jax.vmap(along)(basis)  # [P, B, 4]
            return jnp.moveaxis(d_soft, 0, -1), err[0]  # [B, 4, P]

        self._fn = jax.jit(derivatives)

    def __call__(self, theta_members, state) -> np.ndarray:
        """[B, 4, P] derivatives of the surrogates at the window's end (reallocates and retries on overflow)."""
        theta = jnp.asarray(theta_members, self.scene.sim.dtype)
        for _ in range(4):
            d_soft, err = self._fn(theta, state)
            code = union_code(err)
            if not code & LIST_OVERFLOW:
                break
            state = self.scene.sim.reallocate(state, overflow=code & LIST_OVERFLOW)
        self.scene.sim.check(state.replace(error=err))
        d = np.asarray(d_soft, float)
        if not np.all(np.isfinite(d)):
            raise FloatingPointError("the window derivative is not finite")
        return d

    def particle_steps(self) -> int:
        """Cost of one call in particle-steps: the primal plus one tangent per parameter."""
        P = self.scene.problem.space.size
        return self.window_steps * self.scene.n_particles * self.scene.batch * (1 + P)


def run_points(problem, points, seeds, *, progress=False, desc="complete runs", cache=None):
    """Complete runs of every point (rows of ``points`` [N, P]) over the same fill seeds, one batch per
    experiment: (per task, the observables of its members, point-major as :func:`member_theta` repeats
    them; particle-steps). With a :class:`calibrate.run_cache.RunCache`, a call made before is read back
    (its particle-steps counted again: the figure is what the result cost) and a new one is stored."""
    from jaxdem.io.progress import progress_bar

    points = np.atleast_2d(np.asarray(points, float))
    if cache is not None and (done := cache.get(points, seeds)) is not None:
        return done
    per_task, cost = [], 0
    bar = progress_bar(iterable=problem.tasks, desc=desc, unit="experiment", enabled=progress)
    for task in bar:
        bar.set_postfix_str(task.id)
        scene = build_scene(problem, task, len(points), seeds)
        fwd = forward(scene, member_theta(points, len(seeds)), ())
        cost += fwd.particle_steps
        per_task.append(fwd.observables)
    if cache is not None:
        cache.put(points, seeds, per_task, cost)
    return per_task, cost


def observable_sensitivities(scene: Scene, fwd: ForwardResult, d_soft_windows: list, window_steps: int) -> list:
    """Per member ``{observable: [P]}``: window derivatives added and scaled to the forming phase."""
    dt = scene.sim.model.dt
    n_windows = len(d_soft_windows)
    window_s = window_steps * dt
    starts = fwd.snapshot_times
    forming_s = max(scene.aor.duration_s - (starts[0] if starts else 0.0), window_s)
    scale = forming_s / (n_windows * window_s)
    total = np.sum(np.stack(d_soft_windows), axis=0) * scale  # [B, 4, P]
    sample_mass = float(scene.run.particles.mass().sum())
    geometry = scene.run.config.geometry
    return [
        observable_rates(total[b], fwd.observables[b], geometry, sample_mass, forming_s) for b in range(scene.batch)
    ]


__all__ = ["SOFT_NAMES", "ForwardResult", "WindowGradient", "forward", "observable_sensitivities", "window_starts"]
