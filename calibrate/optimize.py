"""The gradient-based calibration loop: multi-start Adam on windowed surrogate gradients, checkpointed.

Contract: :func:`optimize` runs ``optimizer.iterations`` iterations. One
iteration is one forward batch (``starts x seeds`` members, the scene's full
duration) that gives the measured observables, hence the loss of every start

    L(theta) = sum over targets ((mean over seeds of obs(theta) - target) / std)²,

and the windowed forward-mode derivatives (:mod:`calibrate.rollout`) that give
its gradient. The gradient is chained to the unconstrained ``u`` and fed to
``optax.adam``. Every iterate's loss is measured by complete runs, so each
start keeps its best iterate and **backtracks** when the measured loss rose: the
next point is halfway between the best and the rejected iterate, and that
start's later Adam steps are halved (``step_scale``). Why: the loss has cliffs
that a windowed gradient cannot see -- a funnel that arches (measured on the
default sawdust job: from a point 1.5 sigma from both targets, the next steps
raised rolling friction and cohesion until 24 % and then 71 % of the sample
stayed in the funnel, loss 4.7 -> 205 -> 1706) -- and the measured loss can.
After every iteration the optimiser state, the history and
the cost are written atomically to ``checkpoint.npz`` / ``history.json``, and
the iteration is appended to ``log.h5``: killed at any point and started again
with the same configuration, the loop resumes after the last finished
iteration and, every run being deterministic, reaches the same result.

A non-finite loss or gradient, or an iterate that runs away to a bound
(``|u| > 12``: the sigmoid is flat there), stops the loop with the last good
iterate kept and the reason recorded in ``stopped``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import numpy as np
import optax

from jaxdem.io.results import atomic_write, code_fingerprint, warn_other_code, write_json

from .rollout import WindowGradient, forward, observable_sensitivities, window_starts
from .scene import build_scene, member_theta

MISSING_PENALTY_Z = 10.0  # z-score charged for an observable the heap does not have (no flank to fit)
# The measured funnel emptied (the heap was measured), so a parameter set whose funnel arches is
# inconsistent with the data whatever its heap looks like: every loss carries the term (f / F_STD)²
# for the mass fraction f left in the funnel at the end; its gradient (the soft funnel mass) pulls
# cohesion and friction out of the arching region.
FUNNEL_LEFT_STD = 0.02
RUNAWAY_U = 12.0
BACKTRACK = 0.5  # a rejected iterate: go this fraction of the way back to the best one; later steps x this


@dataclasses.dataclass
class Evaluation:
    iteration: int
    start: int
    theta: list
    loss: float
    observables: dict  # mean over seeds
    observables_std: dict
    gradient_theta: list
    sensitivities: dict  # observable -> d(mean over seeds)/d theta [P], from the windowed surrogate
    particle_steps: int  # cumulative cost of the job when this evaluation was finished
    accepted: bool = True  # False: the loss rose above this start's best, the next point backtracks


def point_loss(problem, obs_mean: dict) -> float:
    """Loss of one point from its per-task mean observables ``{key: value}`` (keys: Problem.target_keys,
    plus ``<task>:fraction_left_in_funnel`` per task; a one-task problem has unprefixed keys)."""
    total = 0.0
    for key, t in problem.targets():
        v = obs_mean.get(key, math.nan)
        z = (v - t.value) / t.std if np.isfinite(v) else MISSING_PENALTY_Z
        total += z * z
    for task in problem.tasks:
        left = obs_mean.get(_left_key(problem, task), 0.0)
        total += (left / FUNNEL_LEFT_STD) ** 2
    return float(total)


def _left_key(problem, task) -> str:
    return "fraction_left_in_funnel" if problem.single else f"{task.id}:fraction_left_in_funnel"


def summarize(problem, per_task: list, n_points: int, n_seeds: int):
    """Per point: mean/std over seeds of every task's observables, the loss and its gradient in theta.

    ``per_task``: for each task, (observables per member, sensitivities per member or None).
    """
    out = []
    P = problem.space.size
    for p in range(n_points):
        mean, std, d_obs = {}, {}, {}
        for task, (observables, sensitivities) in zip(problem.tasks, per_task, strict=True):
            rows = observables[p * n_seeds : (p + 1) * n_seeds]
            prefix = "" if problem.single else f"{task.id}:"
            for name in rows[0]:
                vals = np.array([r[name] for r in rows], float)
                finite = vals[np.isfinite(vals)]
                mean[prefix + name] = float(finite.mean()) if finite.size else math.nan
                std[prefix + name] = float(finite.std(ddof=1)) if finite.size > 1 else math.nan
            if sensitivities is not None:
                sens = sensitivities[p * n_seeds : (p + 1) * n_seeds]
                for name in sens[0]:
                    d_obs[prefix + name] = np.mean([s[name] for s in sens], axis=0).tolist()
        grad = np.zeros(P)
        if d_obs:
            for key, t in problem.targets():
                v = mean.get(key, math.nan)
                if np.isfinite(v):
                    grad += 2.0 * (v - t.value) / t.std**2 * np.asarray(d_obs[key])
            for task in problem.tasks:
                key = _left_key(problem, task)
                grad += 2.0 * mean.get(key, 0.0) / FUNNEL_LEFT_STD**2 * np.asarray(d_obs[key])
        out.append((mean, std, point_loss(problem, mean), grad, d_obs))
    return out


class Log:
    """Append-only HDF5 log of every iteration (flushed after each one)."""

    def __init__(self, path: Path, description: dict, names):
        self.path, self.description, self.names = path, description, list(names)

    def append(self, it: int, theta, losses, grads, obs_means, seeds_obs):
        import h5py

        with h5py.File(self.path, "a") as f:
            if "config" not in f.attrs:
                f.attrs["config"] = json.dumps(self.description, default=str)
                f.attrs["parameters"] = json.dumps(self.names)
            g = f.require_group(f"iteration_{it:04d}")
            for name, value in (("theta", theta), ("loss", losses), ("gradient_theta", grads)):
                if name in g:
                    del g[name]
                g.create_dataset(name, data=np.asarray(value, float))
            g.attrs["observables_mean"] = json.dumps(obs_means)
            g.attrs["observables_members"] = json.dumps(seeds_obs)
            f.flush()


def _save(path: Path, u, opt_state, meta: dict) -> None:
    leaves = jax.tree_util.tree_leaves(opt_state)

    def write(f):
        np.savez(f, u=np.asarray(u), meta=json.dumps(meta), **{f"opt{k}": np.asarray(x) for k, x in enumerate(leaves)})

    atomic_write(path, write, binary=True)


def _load(path: Path, opt_state_template):
    with np.load(path, allow_pickle=False) as d:
        u = d["u"]
        meta = json.loads(str(d["meta"]))
        leaves, treedef = jax.tree_util.tree_flatten(opt_state_template)
        new = [np.asarray(d[f"opt{k}"]).astype(np.asarray(x).dtype) for k, x in enumerate(leaves)]
    return u, jax.tree_util.tree_unflatten(treedef, new), meta


def problem_identity(problem, description: dict) -> dict:
    """What a problem runs, as JSON-able data: the job's description (study, model and its identity),
    each experiment's configuration and fixed values, parameters, bounds, targets, optimiser -- the key
    of a checkpoint and of a run cache.

    The tasks are in the key because the description alone does not tell sub-models apart: a
    diagnosis builds one problem per ``size_spread`` strength from the same study and model, and
    before session 21 they shared one key, so every strength read back the first one's runs."""
    return {
        "description": description,
        "tasks": [
            {
                "id": t.id,
                "aor": t.aor.key(),
                "base_values": t.base_values,
                "base_strengths": t.base_strengths,
                "options": t.options,
            }
            for t in problem.tasks
        ],
        "parameters": list(problem.space.names),
        "bounds": [np.asarray(x, float).tolist() for x in problem.space.arrays()],
        "targets": [[k, float(t.value), float(t.std)] for k, t in problem.targets()],
        "optimizer": dataclasses.asdict(problem.optimizer),
    }


def optimize(problem, out: Path, description: dict, progress=None, *, start_points=None, fixed=None) -> dict:
    """Run (or resume) the loop; returns the history and cost (see module docstring).

    ``description``: JSON-able identity of the job (its configuration); a checkpoint written for another
    description is ignored. ``start_points`` [starts, P] replaces the Latin-hypercube starts;
    ``fixed`` [starts, P] holds values that stay fixed for a start (NaN: calibrated) -- so that
    several different sub-models (each start with its own free parameters) share one batch."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # a diagnosis' fit/ and refit/ are sub-folders made here
    o = problem.optimizer
    space = problem.space
    seeds = tuple(range(o.seeds))
    scenes = [build_scene(problem, task, o.starts, seeds) for task in problem.tasks]
    marks = [window_starts(sc, o.windows, o.window_steps) for sc in scenes]
    windows = [WindowGradient(sc, o.window_steps) for sc in scenes]
    opt = optax.adam(o.learning_rate)
    first = starting_points(problem) if start_points is None else np.asarray(start_points, float)
    u = space.to_unconstrained(first)
    free = np.ones_like(u) if fixed is None else np.isnan(np.asarray(fixed, float)).astype(float)
    held = np.zeros_like(u) if fixed is None else np.nan_to_num(np.asarray(fixed, float))
    opt_state = opt.init(u)
    ckpt = out / "checkpoint.npz"
    # the job's description and what it runs: parameters, bounds, starts, targets, optimiser (a checkpoint of
    # another problem in the same folder -- a different effect added, a target changed -- is not resumed)
    identity = {
        **problem_identity(problem, description),
        "starts": np.asarray(first, float).tolist(),
        "fixed": None if fixed is None else np.asarray(fixed, float).tolist(),
    }
    key = json.dumps(identity, sort_keys=True, default=str)
    # "code": the code that started the fit (a resumed checkpoint keeps the fingerprint of its first iterations)
    meta = {
        "key": key,
        "code": code_fingerprint(),
        "iteration": 0,
        "history": [],
        "cost": zero_cost(),
        "stopped": None,
    }
    if ckpt.exists():
        u_saved, state_saved, meta_saved = _load(ckpt, opt_state)
        if meta_saved.get("key") == key:
            u, opt_state, meta = u_saved, state_saved, meta_saved
            warn_other_code(f"the checkpoint {ckpt} (iteration {meta['iteration']})", meta.get("code"))
    log = Log(out / "log.h5", description, space.names)
    while meta["iteration"] < o.iterations and meta["stopped"] is None:
        it = meta["iteration"]
        t0 = time.perf_counter()
        theta = free * space.to_theta(u) + (1.0 - free) * held
        members = member_theta(theta, len(seeds))
        per_task, member_rows = [], {}
        cost = meta["cost"]
        for scene, mark, window in zip(scenes, marks, windows, strict=True):
            sub = None if progress is None else progress.sub(it, f"{scene.task.id} forward")
            fwd = forward(scene, members, mark, progress=sub)
            d_soft = []
            for k, snap in enumerate(fwd.snapshots):
                d_soft.append(window(members, snap))
                if progress is not None:
                    progress.sub(it, f"{scene.task.id} gradient")((k + 1) / len(fwd.snapshots))
            per_task.append((fwd.observables, observable_sensitivities(scene, fwd, d_soft, o.window_steps)))
            member_rows[scene.task.id] = fwd.observables
            cost["particle_steps"] += fwd.particle_steps + len(fwd.snapshots) * window.particle_steps()
            cost["forward_particle_steps"] += fwd.particle_steps
            cost["n_windows"] += len(fwd.snapshots)
        points = summarize(problem, per_task, o.starts, len(seeds))
        losses = [p[2] for p in points]
        grads = np.stack([p[3] for p in points])
        grad_u = grads * space.dtheta_du(u) * free
        cost["n_gradient_evals"] += o.starts
        cost["wall_time_s"] += time.perf_counter() - t0
        best = meta.get("best") or [None] * o.starts  # per start: the lowest measured loss and its u
        accepted = np.ones(o.starts, bool)
        for s in range(o.starts):
            if best[s] is None or (np.isfinite(losses[s]) and losses[s] <= best[s]["loss"]):
                best[s] = {"u": np.asarray(u[s], float).tolist(), "loss": float(losses[s])}
            else:
                accepted[s] = False
        for s in range(o.starts):
            ev = Evaluation(
                it,
                s,
                theta[s].tolist(),
                losses[s],
                points[s][0],
                points[s][1],
                grads[s].tolist(),
                points[s][4],
                cost["particle_steps"],
                bool(accepted[s]),
            )
            meta["history"].append(dataclasses.asdict(ev))
        log.append(it, theta, losses, grads, [p[0] for p in points], member_rows)
        meta["iteration"] = it + 1
        if not (np.all(np.isfinite(losses)) and np.all(np.isfinite(grad_u))):
            meta["stopped"] = f"iteration {it}: non-finite loss or gradient (losses {losses}); last good iterate kept"
        else:
            # Adam on the accepted starts (a rejected start's gradient is not used); a rejected start goes
            # back halfway to its best iterate and its later steps are scaled down
            updates, opt_state = opt.update(np.where(accepted[:, None], grad_u, 0.0), opt_state)
            scale = np.asarray(meta.get("step_scale") or [1.0] * o.starts, float)
            scale = np.where(accepted, scale, BACKTRACK * scale)
            best_u = np.asarray([b["u"] for b in best], float)
            new_u = np.where(
                accepted[:, None], u + scale[:, None] * np.asarray(updates), best_u + BACKTRACK * (u - best_u)
            )
            meta["best"], meta["step_scale"] = best, scale.tolist()
            if np.any(np.abs(new_u) > RUNAWAY_U):
                meta["stopped"] = (
                    f"iteration {it}: a parameter ran onto its bound (|u| > {RUNAWAY_U}); "
                    "the data push it outside the given range -- widen the bounds or check the targets"
                )
            else:
                u = np.asarray(new_u)
        _save(ckpt, u, opt_state, meta)
        write_json(out / "history.json", {"history": meta["history"], "cost": meta["cost"], "stopped": meta["stopped"]})
        if progress is not None:
            progress.iteration_done(it, min(losses), space.user_dict(theta[int(np.argmin(losses))]))
    meta["dt_s"] = {sc.task.id: sc.sim.model.dt for sc in scenes}
    meta["n_particles"] = {sc.task.id: sc.n_particles for sc in scenes}
    return meta


START_MARGIN = 0.05  # fraction of a parameter's range that start 0 keeps from each bound


def starting_points(problem) -> np.ndarray:
    """[starts, P]: the optimiser's first iterates (``optimizer.start``, see :class:`calibrate.config.OptimizerConfig`).

    "best-fit": start 0 is the first task's base value of each calibrated parameter (a material job: the
    paper's best-fit set; a study: its model as written) and, for a calibrated effect, its strength in the
    model as written (``Problem.initial``, else 0), replaced by the bounds' midpoint where
    it lies outside them, and moved to 5 % of the range inside where it lies on or nearer to a bound
    (the unconstrained transform is flat there); the other starts are the Latin hypercube of
    ``optimizer.seed``. Same points for the gradient job and the baseline.

    Why inside and not the midpoint for a value within the bounds: it is a value the user (or
    ``diagnosis.md``, whose best confirmed strength can be the bound itself) asked to start from; until
    session 13 it was reset to the midpoint, and a proof calibration recommended at rolling friction 0.3
    on bounds [-0.1, 0.3] started at 0.1, three times further from the truth (0.25) than its advice.
    """
    o, space = problem.optimizer, problem.space
    if o.start != "best-fit":
        return space.sample(o.starts, o.seed)
    lo, hi = (np.asarray(x, float) for x in space.arrays())
    base = problem.tasks[0].base_values
    strengths = problem.tasks[0].base_strengths
    first = []
    for k, name in enumerate(space.names):
        if name in problem.initial:
            v = problem.initial[name]
        elif name.startswith("effects."):
            v = strengths.get(name[len("effects.") :], 0.0)
        else:
            v = base.get(name)
        margin = START_MARGIN * (hi[k] - lo[k])
        inside = v is not None and np.isfinite(v) and lo[k] <= v <= hi[k]
        first.append(float(np.clip(v, lo[k] + margin, hi[k] - margin)) if inside else 0.5 * (lo[k] + hi[k]))
    rest = space.sample(o.starts - 1, o.seed) if o.starts > 1 else np.zeros((0, space.size))
    return np.concatenate([np.asarray(first)[None, :], rest], axis=0)


def zero_cost() -> dict:
    return {"particle_steps": 0, "forward_particle_steps": 0, "n_gradient_evals": 0, "n_windows": 0, "wall_time_s": 0.0}


def best_points(history: list, top: int) -> list:
    """The ``top`` lowest-loss evaluations, at most one per start (distinct candidates)."""
    best = {}
    for h in history:
        if np.isfinite(h["loss"]) and (h["start"] not in best or h["loss"] < best[h["start"]]["loss"]):
            best[h["start"]] = h
    return sorted(best.values(), key=lambda h: h["loss"])[:top]


__all__ = ["best_points", "optimize", "zero_cost", "point_loss", "problem_identity", "starting_points", "summarize"]
