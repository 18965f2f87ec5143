"""One calibration job end to end: optimise, confirm, assess identifiability, write the results.

Contract: :func:`run_calibration` runs :func:`calibrate.optimize.optimize` (or
resumes it), confirms the best ``confirm.top`` candidates with complete runs
over fresh seeds (:mod:`calibrate.confirm`), estimates what the data constrain
(:mod:`calibrate.identify`) and writes into the output folder:

* ``calibration.json``: ``material, params`` (user units, best confirmed
  candidate), ``param_std`` (Laplace), ``targets``, ``confirm`` (per
  observable: ``mean, std, n_seeds``), ``rel_error``, ``within_std``, ``resolution``
  (per target: the mean's standard error and the fills that would resolve the std),
  ``cost`` (``particle_steps, wall_time_s, n_full_runs, n_gradient_evals``),
  ``identifiability``, ``config``, ``versions``, ``seeds``, ``complete``;
* ``loss.png``, ``parameters.png``, ``tradeoff.png``; ``log.h5`` (every
  iteration), ``history.json``, ``checkpoint.npz``; ``confirm/`` (the
  confirmation runs: ``result.json``, heap images, trajectory).

With ``confirm.refine = R`` (``--refine R``) up to R refinement rounds follow
(:mod:`calibrate.refine`): each optimises again on the proxy, from the last
round's best points, against the targets shifted by the offset the last
confirmation measured between the paper's scene (or fresh fills) and the proxy
(from the second refinement on, scaled by the gain the last two confirmed
candidates measured, :func:`calibrate.refine.scene_gains`), and confirms on
fills of its own in ``refine<r>/`` (same files as the first round's). From the
second refinement on, where the two best confirmed candidates bracket the
measurements (:func:`calibrate.refine.confirmed_segment`), the round is a
segment round instead: no optimisation, the point the line between their
confirmations (and every earlier segment round's on the same line) puts nearest
the measurements, confirmed on fills of its own in ``segment<r>/confirm/``.
They stop once a confirmation is within every target's std. The result is the
round whose confirmation is nearest the measured targets;
``calibration.json`` gains ``refinement`` (every round's targets, offsets,
candidate, confirmation and cost, the chosen round, why the rounds stopped), and
the cost counts every round.

Rerun with the same configuration in the same folder, it resumes; a folder
holding another job is refused unless ``overwrite``. ``refine`` is not part of
a job's identity: asking a finished job for more rounds reuses what it ran.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from jaxdem.io.results import provenance, write_json

from .config import CalibrationConfig
from .confirm import CONFIRM_SEED0, confirm
from .identify import identifiability
from .optimize import best_points, optimize, zero_cost
from .plots import plot_loss, plot_parameters, plot_tradeoff
from .problem import from_config
from .progress import Progress
from .refine import confirmed_segment, next_targets, round_seed0, scene_gains, stop_reason
from .space import SI_TO_USER


def _check_folder(out: Path, config: CalibrationConfig, overwrite: bool) -> None:
    marker = out / "job.json"
    key = json.dumps(config.job_description(), sort_keys=True)
    if out.exists() and any(out.iterdir()):
        same = marker.exists() and json.loads(marker.read_text()).get("key") == key
        if not same:
            if not overwrite:
                raise FileExistsError(
                    f"output folder '{out}' holds something else (pass --overwrite to replace it; "
                    "the same job in the same folder resumes)"
                )
            # empty it rather than remove it: the folder itself carries this job's lock
            for child in out.iterdir():
                if child.is_dir() and not child.is_symlink():
                    shutil.rmtree(child)
                else:
                    child.unlink()
    out.mkdir(parents=True, exist_ok=True)
    write_json(marker, {"key": key})


def run_calibration(config: CalibrationConfig, out_dir, *, overwrite=False, progress=True):
    """The calibration job into ``out_dir``, which stays locked while it runs (a second job into
    the same folder fails at once, :mod:`jaxdem.io.folder_lock`). Where it confirms is the config's
    ``confirm.full`` (``load_config``/``default_config`` with ``full``, as ``--full``)."""
    from jaxdem import distributed
    from jaxdem.io.folder_lock import folder_lock

    out = Path(out_dir)
    if not distributed.is_primary():  # several processes: only process 0 writes into the folder
        return _run_calibration(config, out, overwrite, progress)
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out):
        return _run_calibration(config, out, overwrite, progress)


def _confirmed_loss(targets, candidate: dict) -> float:
    """Sum over the measured targets of ((confirmed mean - measured) / std)²."""
    return sum(((candidate["observables"][t.name]["mean"] - t.value) / t.std) ** 2 for t in targets)


def _round(
    config,
    problem,
    confirm_problem,
    folder,
    description,
    progress,
    index,
    start_points=None,
    offset=None,
    gain=None,
) -> dict:
    """One round: optimise ``problem`` (round 0: the config's; later rounds: shifted targets) into
    ``folder``, confirm its best ``confirm.top`` candidates on fills of the round's own, and pick the one
    whose confirmation is nearest the measured targets (``config.targets``, never the shifted ones)."""
    label = f"calibrate {config.material}" + (f" (refinement {index})" if index else "")
    bar = Progress(config.optimizer.iterations, progress, label)
    try:
        meta = optimize(problem, folder, description, progress=bar, start_points=start_points)
    finally:
        bar.close()
    candidates = best_points(meta["history"], config.confirm.top)
    confirmed = confirm(
        confirm_problem,
        [c["theta"] for c in candidates],
        folder / "confirm",
        full=config.confirm.full,
        progress=progress,
        seed0=round_seed0(CONFIRM_SEED0, index),
    )
    losses = [_confirmed_loss(config.targets, c) for c in confirmed["candidates"]]
    k = int(np.argmin(losses))
    return {
        "index": index,
        "folder": folder,
        "meta": meta,
        "targets": problem.tasks[0].targets,
        "confirmed": confirmed,
        "best": confirmed["candidates"][k],
        "proxy": candidates[k]["observables"],
        "loss": float(losses[k]),
        "offset": offset,  # the shift of this round's targets (None: round 0, the measured ones)
        "gain": gain,  # the scene's gain per observable the shift used (None: 1, the constant offset)
    }


def _segment_round(config, confirm_problem, folder, progress, index, segment, first_meta) -> dict:
    """A segment round: confirm the one point ``segment`` (:func:`calibrate.refine.confirmed_segment`) on
    the round's own fills, with no optimisation (its cost is the confirmation's alone)."""
    theta = np.array([segment["params_si"][n] for n in config.space.names], float)
    confirmed = confirm(
        confirm_problem,
        [theta],
        folder / "confirm",
        full=config.confirm.full,
        progress=progress,
        seed0=round_seed0(CONFIRM_SEED0, index),
    )
    best = confirmed["candidates"][0]
    meta = {
        "history": [],
        "iteration": 0,
        "cost": zero_cost(),
        "stopped": None,
        "dt_s": first_meta.get("dt_s"),
        "n_particles": first_meta.get("n_particles"),
    }
    return {
        "index": index,
        "folder": folder,
        "meta": meta,
        "targets": config.targets,
        "confirmed": confirmed,
        "best": best,
        "proxy": None,
        "loss": _confirmed_loss(config.targets, best),
        "offset": None,
        "gain": None,
        "segment": segment,
    }


def _round_summary(rd: dict) -> dict:
    best = rd["best"]
    return {
        "round": rd["index"],
        "folder": str(rd["folder"]),
        "optimised_targets": {t.name: {"value": t.value, "std": t.std} for t in rd["targets"]},
        "params_si": best["params"],
        # a segment round has no proxy evaluation: its candidate was placed by the confirmations
        "kind": "segment" if rd.get("segment") else "proxy",
        "proxy": None if rd["proxy"] is None else {t.name: rd["proxy"].get(t.name) for t in rd["targets"]},
        "confirm": {t.name: best["observables"][t.name] for t in rd["targets"]},
        "confirmed_loss": rd["loss"],
        "within_std": best["within_std"],
        "seeds": best["seeds"],
        "offset": rd["offset"],
        "gain": rd["gain"],
        "segment": rd.get("segment"),
        "segment_declined": rd.get("segment_declined"),
        "particle_steps": rd["meta"]["cost"]["particle_steps"] + rd["confirmed"]["particle_steps"],
    }


def _run_calibration(config, out, overwrite, progress):
    _check_folder(out, config, overwrite)
    t0 = time.perf_counter()
    description = config.job_description()
    problem = from_config(config)
    confirm_problem = from_config(config, full=config.confirm.full)
    rounds = [_round(config, problem, confirm_problem, out, description, progress, 0)]
    refine_stop = None
    for r in range(1, config.confirm.refine + 1):
        prev = rounds[-1]
        # the proxy's targets are corrected from the rounds that evaluated the proxy (a segment round did not);
        # from the second of them on, the last two say how far the scene moves per degree of the proxy
        # (calibrate.refine.scene_gains reads the rounds' summaries: their "proxy" and "confirm"); round 1
        # has one point: the constant offset
        proxied = [rd for rd in rounds if rd["proxy"] is not None]
        base = proxied[-1]
        gain = (
            scene_gains(config.targets, _round_summary(proxied[-2]), _round_summary(base))
            if len(proxied) >= 2
            else None
        )
        targets_r, offset = next_targets(config.targets, base["best"]["observables"], base["proxy"], gain)
        refine_stop = stop_reason(
            config.targets,
            prev["best"]["within_std"],
            offset,
            prev["meta"].get("stopped"),
            complete=prev["confirmed"]["complete"],
        )
        if refine_stop:
            break
        declined = None
        if r >= 2:
            segment, why = confirmed_segment(config.targets, [_round_summary(rd) for rd in rounds])
            if segment is not None:
                rounds.append(
                    _segment_round(
                        config, confirm_problem, out / f"segment{r}", progress, r, segment, rounds[0]["meta"]
                    )
                )
                continue
            declined = why
        shifted = dataclasses.replace(problem.tasks[0], targets=targets_r)
        # every start of the round begins where a start of the last optimising round did best, best first
        starts = [h["theta"] for h in best_points(base["meta"]["history"], config.optimizer.starts)]
        starts += [starts[0]] * (config.optimizer.starts - len(starts))
        rounds.append(
            _round(
                config,
                dataclasses.replace(problem, tasks=(shifted,)),
                confirm_problem,
                out / f"refine{r}",
                # a gain is part of a later round's identity; round 1's key is what it was before gains
                {**description, "refine_round": r, "offset": offset, **({"gain": gain} if gain else {})},
                progress,
                r,
                start_points=np.asarray(starts, float),
                offset=offset,
                gain=gain,
            )
        )
        rounds[-1]["segment_declined"] = declined
    else:
        if config.confirm.refine:
            refine_stop = f"the {config.confirm.refine} refinement round(s) asked for were run"
    # the round whose confirmation is nearest the measurements (each round's on fills of its own)
    chosen = min(rounds, key=lambda rd: rd["loss"])
    meta, confirmed, best, history = chosen["meta"], chosen["confirmed"], chosen["best"], chosen["meta"]["history"]
    if not history:
        # a segment round optimised nothing: its point's sensitivities come from every round's proxy
        # evaluations (the same proxy scene and seeds in every round; only their losses' targets differ)
        history = [h for rd in rounds for h in rd["meta"]["history"]]
    space = config.space
    theta_best = np.array([best["params"][n] for n in space.names])
    ident = identifiability(
        history,
        list(space.names),
        config.targets,
        theta_best,
        space.lower,
        space.upper,
        n_seeds=config.optimizer.seeds,
    )
    cost = zero_cost()
    cost.update({"optimisation_particle_steps": 0, "confirmation_particle_steps": 0, "n_full_runs": 0})
    for rd in rounds:
        for key in ("particle_steps", "forward_particle_steps", "n_gradient_evals", "n_windows", "wall_time_s"):
            cost[key] += rd["meta"]["cost"][key]
        cost["optimisation_particle_steps"] += rd["meta"]["cost"]["particle_steps"]
        cost["confirmation_particle_steps"] += rd["confirmed"]["particle_steps"]
        cost["particle_steps"] += rd["confirmed"]["particle_steps"]
        cost["n_full_runs"] += rd["confirmed"]["n_full_runs"]
        cost["wall_time_s"] += rd["confirmed"]["wall_time_s"]
    cost["wall_time_s_this_session"] = time.perf_counter() - t0
    # the loss and parameter plots run on through the rounds (a later round's loss is against its shifted
    # targets, so the curve may step at a round's first iteration); the trade-off is the chosen round's
    trail, offset_it = [], 0
    for rd in rounds:
        trail += [{**h, "iteration": h["iteration"] + offset_it} for h in rd["meta"]["history"]]
        offset_it += rd["meta"]["iteration"]
    title = f"{config.material}: {len(trail)} evaluations" + (f", {len(rounds)} rounds" if len(rounds) > 1 else "")
    plot_loss(out / "loss.png", trail, title)
    plot_parameters(out / "parameters.png", trail, list(space.names), space.lower, space.upper, title)
    primary = config.targets[0]
    plot_tradeoff(
        out / "tradeoff.png",
        history,
        list(space.names),
        primary,
        ident["jacobian"][0],
        theta_best,
        space.lower,
        space.upper,
    )
    user = space.user_dict(theta_best)
    result = {
        "complete": all(rd["confirmed"]["complete"] for rd in rounds) and meta.get("stopped") is None,
        # a confirmation stopped mid-run: its values are of unfinished runs, not a verdict
        "interrupted": not all(rd["confirmed"]["complete"] for rd in rounds),
        "stopped": meta.get("stopped"),
        "material": config.material,
        "params": user,
        "params_si": best["params"],
        "param_std": {SI_TO_USER[n][0]: ident["param_std"][n] / SI_TO_USER[n][1] for n in space.names},
        "targets": {t.name: {"value": t.value, "std": t.std} for t in config.targets},
        "confirm": best["observables"],
        "confirm_scene": confirmed["scene"],
        "confirm_seeds": best["seeds"],
        "rel_error": best["rel_error"],
        "within_std": best["within_std"],
        "resolution": best["resolution"],
        "undischarged_seeds": best["undischarged_seeds"],
        "candidates": confirmed["candidates"],
        "cost": cost,
        "identifiability": ident,
        "optimisation": {
            "iterations": sum(rd["meta"]["iteration"] for rd in rounds),
            "best_loss": min(h["loss"] for h in history),
            "dt_s": meta.get("dt_s"),
            "n_particles": meta.get("n_particles"),
            "optimiser_seeds": list(range(config.optimizer.seeds)),
            "start_seed": config.optimizer.seed,
        },
        "refinement": {
            "asked": config.confirm.refine,
            "chosen_round": chosen["index"],
            "stopped": refine_stop,
            "rounds": [_round_summary(rd) for rd in rounds],
        },
        "config": config.to_dict(),
        **provenance(),
    }
    write_json(out / "calibration.json", result)
    return result
