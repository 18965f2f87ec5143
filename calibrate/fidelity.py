"""Gradient fidelity: the windowed surrogate gradient against finite differences of complete runs.

Contract: :func:`gradient_fidelity` picks ``n_points`` points of the parameter
space (Latin hypercube, seeded; or the points the caller gives, :func:`parse_point`
reads ``--at``) and, at each, computes for every calibrated
parameter and every target observable

* the finite-difference slope of the complete run's observable, central
  differences ``(obs(θ + h e_p) - obs(θ - h e_p)) / 2h`` with ``h`` a fraction
  ``step`` of the parameter's range, paired seed by seed (common random fills,
  so fill noise cancels as far as it can) -- mean over seeds and its standard
  error;
* the surrogate slope of the optimiser (:mod:`calibrate.rollout`), mean over
  the same seeds;

and reports, per point and observable, whether the signs agree for every
parameter whose finite-difference slope is significant at 2σ, and the cosine
similarity of the two gradient vectors, each component scaled by its
parameter's range (so that the cosine does not depend on units). The
complete runs of one point and all its ± steps are one batch.

Every complete run is kept in the result (``runs``: point, parameter, side, seed and
its observables), and each row counts, per parameter, the fills of the + and the −
step whose funnel did not empty (``undischarged``: more than
:data:`~jaxdem.funnel.experiment.DISCHARGED_FRACTION` of the sample left in it at the end:
an arch at the outlet, or a discharge slower than the run). Why: near the outlet's
arching threshold one side of a step can arch where the other does not, and the
difference quotient then measures the jump of a heap that never formed, not a slope
of the heap's angle (session 33, the default proxy at μ_s 0.6,
μ_r 0.25, γ 0.006 J/m², e 0.45: rolling friction's finite-difference slope came out at
−96 ± 24 °/unit on the image angle over 6 fills; rerun for 3 fills, two at μ_r + h kept
69-71 % of the sample in the funnel and built 11-14 mm heaps, the third kept 22 % and
built 37.5 mm, against 28-32 mm for the three emptied fills at μ_r − h). The console
names such parameters.

With a folder (``jaxdem fidelity --full --out DIR``) the ± steps run instead as ``jaxdem aor``
batches on another scene, the paper's (its particle count and geometry, 6 s), one batch per
point and parameter in ``DIR/fd``, each resumed from its checkpoint or read back when the
command is rerun; the surrogate stays the optimiser's, on the proxy. Why: the issue's target
is the surrogate against the slope of the full 6 s angle, and the proxy's own runs (the
default) say only whether the surrogate follows the proxy.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from jaxdem.funnel.experiment import DISCHARGED_FRACTION

from .rollout import WindowGradient, forward, observable_sensitivities, window_starts
from .scene import build_scene, member_theta


def parse_point(space, text: str) -> np.ndarray:
    """``"static_friction=0.6,rolling_friction=0.1,..."`` (user keys, units in the names, every
    calibrated parameter once) as a point θ in SI; a clear error for anything else."""
    from jaxdem.errors import ParameterError

    users = [space.user_name(n) for n in space.names]
    index = {u: (k, f) for k, (u, f) in enumerate(users)}
    theta = np.full(space.size, np.nan)
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in index:
            known = ", ".join(u for u, _ in users)
            raise ParameterError(f"--at: '{item}' is not NAME=VALUE with NAME one of {known}")
        try:
            v = float(value)
        except ValueError:
            raise ParameterError(f"--at: {key}={value!r} is not a number") from None
        k, factor = index[key]
        theta[k] = v * factor
    missing = [u for (u, _), t in zip(users, theta, strict=True) if np.isnan(t)]
    if missing:
        raise ParameterError(f"--at: no value for {', '.join(missing)}")
    lo, hi = space.arrays()
    for (u, f), t, a, b in zip(users, theta, lo, hi, strict=True):
        if not a <= t <= b:
            raise ParameterError(f"--at: {u}={t / f:g} is outside its bounds [{a / f:g}, {b / f:g}]")
    return theta


def gradient_fidelity(
    problem, *, n_points=2, n_seeds=3, step=0.1, seed=1, points=None, progress=False, fd_problem=None, out=None
) -> dict:
    """See the module docstring; ``problem`` must have one task. ``points`` ([n, P], SI), if
    given, replaces the Latin-hypercube points (each moved inside the bounds by one step).
    ``progress``: a bar over the three phases (the complete runs at the points, their
    gradient windows, the complete runs at the ± steps), each with its completion.

    ``out`` (a folder): the ± steps run as ``jaxdem aor`` batches in it, one per point and parameter
    (``fd/point{j}-{parameter}``: ``result.json``, heap images, checkpoint), on ``fd_problem``'s scene
    (default ``problem``'s): with :func:`calibrate.problem.from_config` ``(config, full=True)`` that is
    the paper's scene, 6 s, the slope the issue asks the surrogate to follow. A killed command rerun
    with the same ``out`` reads the finished batches and resumes the unfinished one from its checkpoint."""
    from .progress import Progress

    bar = Progress(3, progress, "fidelity")
    try:
        return _gradient_fidelity(problem, n_points, n_seeds, step, seed, points, bar, fd_problem, out, progress)
    finally:
        bar.close()


def _gradient_fidelity(problem, n_points, n_seeds, step, seed, points, bar, fd_problem, out, progress) -> dict:
    space = problem.space
    task = problem.tasks[0]
    P = space.size
    lo, hi = space.arrays()
    width = hi - lo
    h = step * width
    chosen = space.sample(n_points, seed) if points is None else np.atleast_2d(np.asarray(points, float))
    n_points = len(chosen)
    # keep the ± steps inside the bounds
    points = np.clip(chosen, lo + 1.01 * h, hi - 1.01 * h)
    seeds = tuple(range(n_seeds))
    o = problem.optimizer
    names = [t.name for t in task.targets]

    center = build_scene(problem, task, n_points, seeds)
    marks = window_starts(center, o.windows, o.window_steps)
    fwd_c = forward(center, member_theta(points, n_seeds), marks, progress=bar.sub(None, "runs at the points"))
    bar.bar.update(1)
    window = WindowGradient(center, o.window_steps)
    d_soft = []
    for k, s in enumerate(fwd_c.snapshots):
        bar.sub(None, "gradient windows")(k / max(1, len(fwd_c.snapshots)))
        d_soft.append(window(member_theta(points, n_seeds), s))
    sens = observable_sensitivities(center, fwd_c, d_soft, o.window_steps)
    bar.bar.update(1)

    shifted = []
    for x in points:
        for p in range(P):
            for sign in (+1, -1):
                y = x.copy()
                y[p] += sign * h[p]
                shifted.append(y)
    if out is None:
        fd_scene = build_scene(problem, task, len(shifted), seeds)
        fwd_fd = forward(
            fd_scene, member_theta(np.array(shifted), n_seeds), progress=bar.sub(None, "runs at the ± steps")
        )
        fd_observables, fd_cost = fwd_fd.observables, fwd_fd.particle_steps
    else:
        fd_observables, fd_cost = _folder_runs(fd_problem or problem, shifted, P, seeds, out, bar, progress)
    bar.bar.update(1)
    cost = fwd_c.particle_steps + len(d_soft) * window.particle_steps() + fd_cost

    def undischarged(observables, k0):  # the seeds of members k0 ... k0 + n_seeds - 1 that kept their sample
        return [s for i, s in enumerate(seeds) if observables[k0 + i]["fraction_left_in_funnel"] > DISCHARGED_FRACTION]

    report = []
    for j, x in enumerate(points):
        # member of the first fill at + of each parameter (its fills at - follow): the order of `shifted`
        plus_at = [((j * P + p) * 2) * n_seeds for p in range(P)]
        # the same fills for every observable: counted once per point, listed in each of its rows
        arched = [
            {"plus": undischarged(fd_observables, k), "minus": undischarged(fd_observables, k + n_seeds)}
            for k in plus_at
        ]
        center_arched = undischarged(fwd_c.observables, j * n_seeds)
        for name in names:
            fd_mean, fd_se, sur = np.zeros(P), np.zeros(P), np.zeros(P)
            for p in range(P):
                k_plus = plus_at[p]
                k_minus = k_plus + n_seeds
                plus = np.array([fd_observables[k_plus + s][name] for s in range(n_seeds)], float)
                minus = np.array([fd_observables[k_minus + s][name] for s in range(n_seeds)], float)
                slopes = (plus - minus) / (2 * h[p])
                good = np.isfinite(slopes)
                fd_mean[p] = slopes[good].mean() if good.any() else np.nan
                fd_se[p] = slopes[good].std(ddof=1) / np.sqrt(good.sum()) if good.sum() > 1 else np.nan
                sur[p] = np.mean([sens[j * n_seeds + s][name][p] for s in range(n_seeds)])
            significant = np.abs(fd_mean) > 2 * fd_se
            agree = np.sign(fd_mean) == np.sign(sur)
            a, b = fd_mean * width, sur * width
            cosine = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))) if np.all(np.isfinite(a)) else np.nan
            report.append(
                {
                    "point": space.user_dict(x),
                    "observable": name,
                    "parameters": list(space.names),
                    "fd_slope": fd_mean.tolist(),
                    "fd_stderr": fd_se.tolist(),
                    "surrogate_slope": sur.tolist(),
                    "significant_2sigma": significant.tolist(),
                    "sign_agrees": agree.tolist(),
                    "signs_ok": bool(np.all(agree[significant])),
                    "cosine": cosine,
                    "undischarged": arched,
                    "center_undischarged": center_arched,
                }
            )
    runs = [
        {"point": j, "parameter": None, "side": 0, "seed": s, "observables": fwd_c.observables[j * n_seeds + i]}
        for j in range(n_points)
        for i, s in enumerate(seeds)
    ]
    for m, obs in enumerate(fd_observables):
        group, s = divmod(m, n_seeds)
        (j, p), side = divmod(group // 2, P), 1 - 2 * (group % 2)
        runs.append({"point": j, "parameter": space.names[p], "side": side, "seed": seeds[s], "observables": obs})
    return {
        "rows": report,
        "runs": runs,
        "step_fraction": step,
        "n_seeds": n_seeds,
        "seeds": list(seeds),
        "particle_steps": int(cost),
        "fd_scene": "own" if out is None else _scene_name(fd_problem or problem),
        "fd_folder": None if out is None else str(Path(out) / "fd"),
        "targets_met": bool(all(r["signs_ok"] and r["cosine"] >= 0.8 for r in report)),
    }


def _scene_name(problem) -> str:
    aor = problem.tasks[0].aor
    n = "the paper's count" if aor.n_particles is None else f"{aor.n_particles} particles"
    return f"{n}, {1e3 * aor.geometry.pad_diameter_m:g} mm pad, {aor.duration_s:g} s"


def _folder_runs(problem, shifted, P, seeds, out, bar, progress):
    """The ± steps' complete runs as ``jaxdem aor`` batches in ``out/fd``, one per point and parameter
    (its + fills, then its − fills); returns their observables in the order of ``shifted`` x ``seeds``
    and the particle-steps they cost. Why one batch per parameter: each is a whole result on disk once
    it ends (about half an hour on the paper's scene for 2 x 3 fills on two cores), so a session that
    ends mid-command keeps every finished slope."""
    from jaxdem.funnel.experiment import run_aor

    from .confirm import confirm_config, finished_result, observables_of, particle_steps

    n_seeds = len(seeds)
    if list(seeds) != list(range(seeds[0], seeds[0] + n_seeds)):
        raise ValueError("the fills of a folder batch are consecutive seeds")
    observables, cost = [], 0
    for g in range(0, len(shifted), 2):
        j, p = divmod(g // 2, P)
        name = problem.space.names[p]
        folder = Path(out) / "fd" / f"point{j}-{name}"
        bar.sub(None, f"± steps: point {j}, {name}")(g / len(shifted))
        aor = confirm_config(problem, shifted[g : g + 2], n_seeds, seeds[0])
        # members named by their step (the heap images' titles), not "candidate0/1"
        labels = [f"{name}+h"] * n_seeds + [f"{name}-h"] * n_seeds
        aor = dataclasses.replace(aor, members=[{**m, "label": x} for m, x in zip(aor.members, labels, strict=True)])
        if finished_result(folder, aor) is None:
            run_aor(aor, folder, overwrite=False, progress=progress)
        # read back from the file in both cases, so that a resumed command sees what a finished one saw
        result = json.loads((folder / "result.json").read_text())
        observables.extend(observables_of(m) for m in result["members"])
        cost += particle_steps(result)
    return observables, cost


def format_report(result: dict) -> str:
    lines = []
    for r in result["rows"]:
        lines.append(f"point {', '.join(f'{k}={v:.3g}' for k, v in r['point'].items())}   observable {r['observable']}")
        lines.append(f"  {'parameter':<22} {'FD slope':>12} {'± SE':>10} {'surrogate':>12}  sig  sign")
        for k, name in enumerate(r["parameters"]):
            lines.append(
                f"  {name:<22} {r['fd_slope'][k]:12.4g} {r['fd_stderr'][k]:10.3g} {r['surrogate_slope'][k]:12.4g}"
                f"  {'yes' if r['significant_2sigma'][k] else ' no'}  {'ok' if r['sign_agrees'][k] else 'WRONG'}"
            )
        lines.append(
            f"  cosine similarity (range-scaled) {r['cosine']:.3f}; signs of significant slopes "
            f"{'agree' if r['signs_ok'] else 'DISAGREE'}"
        )
        if r.get("center_undischarged"):
            lines.append(f"  the funnel did not empty in fill(s) {r['center_undischarged']} at the point itself")
        for name, a in zip(r["parameters"], r.get("undischarged", []), strict=False):
            if a["plus"] or a["minus"]:
                lines.append(
                    f"  {name}: the funnel did not empty in fill(s) {a['plus']} at + and {a['minus']} at - "
                    "(an arch, or a discharge slower than the run): this slope may measure the discharge, "
                    "not the heap's angle"
                )
    lines.append(
        f"targets (same sign where significant, cosine >= 0.8): {'met' if result['targets_met'] else 'NOT met'}"
    )
    if result.get("fd_folder"):
        lines.append(f"finite differences on {result['fd_scene']} (runs in {result['fd_folder']})")
    lines.append(f"cost: {result['particle_steps']:.3g} particle-steps")
    return "\n".join(lines)
