"""Model vs measurement: simulate every experiment of a study and score the model against it.

Contract: :func:`compare` validates the whole study and model first (every
experiment is planned and prepared before the first run), simulates each
experiment as one batch over its seeds (``out_dir/runs/<id>/``), and writes
``out_dir/compare.json`` (:func:`score`'s dict plus the settings) and
``out_dir/report.md`` with its plots (:mod:`jaxdem.study.report`). ``overwrite``
redoes the comparison and its runs; with ``keep_runs`` as well, it redoes the
comparison but keeps every run folder that holds a complete run of the same
configuration (a resumed calibration compares the same model again for free).

Statistics (also written into compare.json under ``definitions``):

* simulated mean and std over the n seeds (sample std, ddof = 1; 0 for one seed);
* z = (simulated mean − measured) / sqrt(σ_meas² + σ_sim²/n) -- the measurement's
  uncertainty plus the uncertainty of the simulated mean;
* χ² = Σ z² over all measured values with a simulated value; dof = their
  number minus the number of calibrated parameters of the model (its
  [calibrate] entries and effects with bounds: a model carrying them is taken
  as fitted to this study); per observable, χ² over its values and dof = their
  number (the shared parameters are not split between observables).
* failures: every |z| > 2, in words, and for each observable a condition
  along which its z changes steadily (|Pearson r| >= 0.8 over >= 3
  experiments) while some |z| > 2.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..io.results import provenance, write_json
from .format import Study
from .modelspec import ModelSpec
from .observables import OBSERVABLES
from .simulate import plan_experiment, run_plan

Z_DEFINITION = "z = (simulated mean - measured) / sqrt(measured_std^2 + simulated_std^2 / n_seeds)"
DOF_DEFINITION = (
    "dof = number of measured values with a simulated value - number of calibrated parameters of the model "
    "([calibrate] entries and effects with bounds); per observable: the number of its values"
)
FAIL_Z = 2.0
TREND_R = 0.8
CONDITION_WORDS = {  # condition -> (words, unit) for the plain-language failures
    "material": ("material", ""),
    "funnel_outlet_diameter_mm": ("outlet", "mm"),
    "funnel_outlet_height_mm": ("outlet height", "mm"),
    "pad_diameter_mm": ("pad", "mm"),
    "funnel_cone_angle_deg": ("cone angle", "°"),
    "funnel_top_diameter_mm": ("funnel top", "mm"),
    "sample_mass_g": ("sample", "g"),
    "particle_radius_mm": ("particle radius", "mm"),
    "particle_radius_spread": ("radius spread", ""),
}


def compare(
    study: Study,
    model: ModelSpec,
    out_dir,
    *,
    seeds=None,
    max_particles: int | None = None,
    duration_s: float | None = None,
    overwrite: bool = False,
    keep_runs: bool = False,
    progress: bool = True,
) -> dict:
    out = Path(out_dir)
    if (out / "compare.json").exists() and not overwrite:
        raise FileExistsError(f"'{out}' already holds a comparison (compare.json); pass --overwrite to redo it")
    plans = [
        plan_experiment(e, model, None, seeds, max_particles=max_particles, duration_s=duration_s)
        for e in study.experiments
    ]
    runs = {}
    for plan in plans:
        runs[plan.experiment.id] = run_plan(
            plan, out / "runs", progress=progress, overwrite=overwrite and not keep_runs, replace_stale=keep_runs
        )
    result = score(study, runs, model.n_calibrated)
    # prepare() repeats the scene warnings that loading the study gave already
    result["warnings"] = list(dict.fromkeys([*study.warnings, *(w for p in plans for w in p.warnings)]))
    overridden = [p.experiment.id for p in plans if p.particle_count != p.particle_count_uncapped]
    if overridden:
        result["warnings"].append(
            f"--max-particles changed the particle count of {', '.join(overridden)}: smaller samples make smaller "
            "heaps, so heap height, formula AoR and mass on the pad are not comparable with the measurement"
        )
    result.update(
        study=str(study.path),
        study_title=study.title,
        model=model.path,
        model_summary=_model_summary(model),
        settings={"seeds": seeds, "max_particles": max_particles, "duration_s": duration_s},
        versions=provenance()["versions"],
    )
    for plan in plans:
        e = result["experiments"][plan.experiment.id]
        e["particle_count"] = plan.particle_count
        e["sample_mass_sim_g"] = 1e3 * plan.sample_mass_kg
        e["duration_s"] = plan.groups[0].config.duration_s
    out.mkdir(parents=True, exist_ok=True)
    from .report import write_report

    result["report"] = str(write_report(out, result))
    write_json(out / "compare.json", result)
    return result


def _model_summary(model: ModelSpec) -> dict:
    return {
        "parameters": model.parameters,
        "material_parameters": model.material_parameters,
        "effects": {n: {"strength": s.strength, "bounds": s.bounds, **s.options} for n, s in model.effects.items()},
        "calibrated": {k: list(v) for k, v in model.free_parameters().items()},
        "rolling": model.rolling,
        "contact_variant": model.contact_variant,
        "dtype": model.dtype,
    }


def observable_stats(measured_value: float, measured_std: float, simulated: list) -> dict:
    """Mean/std over seeds, combined std and z for one measured value (None entries are runs without a value)."""
    values = [float(v) for v in simulated if v is not None]
    n = len(values)
    out = {
        "simulated_values": list(simulated),
        "n_seeds": n,
        "simulated_mean": None,
        "simulated_std": None,
        "combined_std": None,
        "difference": None,
        "z": None,
    }
    if n == 0:
        return out
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    combined = math.sqrt(measured_std**2 + std**2 / n)
    out.update(
        simulated_mean=mean,
        simulated_std=std,
        combined_std=combined,
        difference=mean - measured_value,
        z=(mean - measured_value) / combined,
    )
    return out


def score(study: Study, runs: dict, n_calibrated: int = 0) -> dict:
    """Per experiment and observable: measured vs simulated, z; χ²/dof; failures (module docstring).

    ``runs``: experiment id -> the rows of :func:`~jaxdem.study.simulate.run_plan` (member 0 is scored).
    """
    experiments, zs = {}, []
    for e in study.experiments:
        rows = [r for r in runs.get(e.id, []) if r["member"] == 0]
        entry = {
            "conditions": e.conditions(),
            "seeds": [r["seed"] for r in rows],
            "run_dirs": sorted({r["run_dir"] for r in rows if r["run_dir"]}),
            "heap_png": next((r["heap_png"] for r in rows if r["heap_png"]), None),
            "simulated": {name: [r[name] for r in rows] for name in OBSERVABLES},
            "observables": {},
        }
        for name, m in study.measured(e.id).items():
            stats = observable_stats(m.value, m.std, entry["simulated"][name])
            entry["observables"][name] = {
                "measured": m.value,
                "measured_std": m.std,
                "n_replicates": m.n_replicates,
                "unit": m.unit,
                **stats,
            }
            if stats["z"] is not None:
                zs.append((name, stats["z"]))
        experiments[e.id] = entry
    n_used = len(zs)
    chi2 = sum(z * z for _, z in zs)
    dof = n_used - n_calibrated
    per_observable = {}
    for name in OBSERVABLES:
        own = [z for o, z in zs if o == name]
        if own:
            c = sum(z * z for z in own)
            per_observable[name] = {"chi2": c, "dof": len(own), "chi2_per_dof": c / len(own)}
    result = {
        "definitions": {"z": Z_DEFINITION, "dof": DOF_DEFINITION, "failure": f"|z| > {FAIL_Z:g}"},
        "experiments": experiments,
        "chi2": {
            "total": chi2,
            "n_measured": study.n_measured,
            "n_compared": n_used,
            "n_calibrated": n_calibrated,
            "dof": dof,
            "chi2_per_dof": chi2 / dof if dof > 0 else None,
            "per_observable": per_observable,
        },
    }
    result["failures"] = failures(study, result)
    return result


def _varying(study: Study) -> dict:
    """Conditions that differ between experiments: name -> {experiment id: value}."""
    table = {e.id: e.conditions() for e in study.experiments}
    out = {}
    for name in CONDITION_WORDS:
        values = {eid: c[name] for eid, c in table.items()}
        if len({str(v) for v in values.values()}) > 1:
            out[name] = values
    return out


def _fmt(value, unit: str) -> str:
    text = f"{value:.3g}" if isinstance(value, float) else str(value)
    return f"{text}{unit}" if unit in ("°", "") else f"{text} {unit}"


def _why_no_value(name: str, entry: dict) -> str:
    """Why no run of an experiment gave observable ``name``, from what its runs did give."""
    sim = entry.get("simulated", {})
    if all(v is None for v in sim.get("discharge_time_s", [None])):
        return "no run gave a value: the funnel did not empty in any fill"
    if name == "aor_image_deg":
        heights = [v for v in sim.get("heap_height_mm", []) if v is not None]
        diameter = 2.0 * entry["conditions"]["particle_radius_mm"]
        if heights and max(heights) < 2.0 * diameter:
            return (
                f"no fill left a heap with flanks to fit (heap height at most {max(heights):.3g} mm, "
                "under two particle diameters)"
            )
        return "no fill left enough of a flank inside the fitting window (20-80 % of the heap height)"
    return "no run gave a value"


def failures(study: Study, result: dict) -> list:
    """Plain-language list of what the model gets wrong (module docstring)."""
    varying = _varying(study)
    lines = []
    for eid, entry in result["experiments"].items():
        where = ", ".join(f"{CONDITION_WORDS[c][0]} {_fmt(v[eid], CONDITION_WORDS[c][1])}" for c, v in varying.items())
        place = f"in '{eid}'" + (f" ({where})" if where else "")
        for name, o in entry["observables"].items():
            obs = OBSERVABLES[name]
            unit = "°" if obs.unit == "deg" else obs.unit
            if o["z"] is None:
                lines.append(f"no simulated {obs.label} {place}: {_why_no_value(name, entry)}")
            elif abs(o["z"]) > FAIL_Z:
                direction = "too high" if o["z"] > 0 else "too low"
                lines.append(
                    f"simulated {obs.label} {direction} by {_fmt(abs(o['difference']), unit)} "
                    f"({abs(o['z']):.1f}σ) {place}"
                )
    for name in OBSERVABLES:
        points = [
            (eid, e["observables"][name]["z"])
            for eid, e in result["experiments"].items()
            if name in e["observables"] and e["observables"][name]["z"] is not None
        ]
        if len(points) < 3 or max(abs(z) for _, z in points) <= FAIL_Z:
            continue
        for cond, values in varying.items():
            if cond == "material":
                continue
            x = np.array([values[eid] for eid, _ in points], float)
            z = np.array([z for _, z in points], float)
            if np.ptp(x) == 0 or np.ptp(z) == 0:
                continue
            r = float(np.corrcoef(x, z)[0, 1])
            if abs(r) >= TREND_R:
                trend = "rises" if r > 0 else "falls"
                # with several conditions varying across the same experiments the trend cannot be pinned on one
                others = [CONDITION_WORDS[c][0] for c in varying if c != cond]
                caveat = f" (or on {', '.join(others)}, which vary too)" if others else ""
                lines.append(
                    f"the {OBSERVABLES[name].label} residual {trend} with {CONDITION_WORDS[cond][0]} "
                    f"(r = {r:.2f}): the model misses how the {OBSERVABLES[name].label} depends on it{caveat}"
                )
    return lines
