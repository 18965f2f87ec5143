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

Rerun with the same configuration in the same folder, it resumes; a folder
holding another job is refused unless ``overwrite``.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from jaxdem.io.results import provenance, write_json

from .config import CalibrationConfig
from .confirm import confirm
from .identify import identifiability
from .optimize import best_points, optimize
from .plots import plot_loss, plot_parameters, plot_tradeoff
from .problem import from_config
from .progress import Progress
from .space import SI_TO_USER


def _check_folder(out: Path, config: CalibrationConfig, overwrite: bool) -> None:
    marker = out / "job.json"
    key = json.dumps(config.to_dict(), sort_keys=True)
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


def _run_calibration(config, out, overwrite, progress):
    _check_folder(out, config, overwrite)
    full = config.confirm.full
    t0 = time.perf_counter()
    problem = from_config(config)
    bar = Progress(config.optimizer.iterations, progress, f"calibrate {config.material}")
    try:
        meta = optimize(problem, out, config.to_dict(), progress=bar)
    finally:
        bar.close()
    history = meta["history"]
    space = config.space
    candidates = best_points(history, config.confirm.top)
    confirmed = confirm(
        from_config(config, full=full), [c["theta"] for c in candidates], out / "confirm", full=full, progress=progress
    )

    # the best confirmed candidate: lowest loss over the confirmation seeds
    def confirmed_loss(c):
        return sum(((c["observables"][t.name]["mean"] - t.value) / t.std) ** 2 for t in config.targets)

    order = sorted(range(len(confirmed["candidates"])), key=lambda k: confirmed_loss(confirmed["candidates"][k]))
    best = confirmed["candidates"][order[0]]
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
    cost = dict(meta["cost"])
    cost["optimisation_particle_steps"] = cost["particle_steps"]
    cost["confirmation_particle_steps"] = confirmed["particle_steps"]
    cost["particle_steps"] += confirmed["particle_steps"]
    cost["n_full_runs"] = confirmed["n_full_runs"]
    cost["wall_time_s_this_session"] = time.perf_counter() - t0
    cost["wall_time_s"] += confirmed["wall_time_s"]
    title = f"{config.material}: {len(history)} evaluations"
    plot_loss(out / "loss.png", history, title)
    plot_parameters(out / "parameters.png", history, list(space.names), space.lower, space.upper, title)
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
        "complete": bool(confirmed["complete"]) and meta.get("stopped") is None,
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
            "iterations": meta["iteration"],
            "best_loss": min(h["loss"] for h in history),
            "dt_s": meta.get("dt_s"),
            "n_particles": meta.get("n_particles"),
            "optimiser_seeds": list(range(config.optimizer.seeds)),
            "start_seed": config.optimizer.seed,
        },
        "config": config.to_dict(),
        **provenance(),
    }
    write_json(out / "calibration.json", result)
    return result
