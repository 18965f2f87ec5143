"""Experiment + model + members -> one batched funnel run -> observables in the study's units.

Contract:

* :func:`plan_experiment` resolves every member (material < model
  [parameters] < the member's own values; effect strengths through the
  catalog) into one :class:`~jaxdem.funnel.experiment.AorConfig` per static
  configuration -- normally one; members whose ``size_spread`` differs need
  different radii, which are static, so they form separate batches -- and
  prepares each (all checks, the fills), raising
  :class:`~jaxdem.study.source.StudyError` before anything runs.
* :func:`run_plan` runs each batch with ``run_aor`` into
  ``out_dir/<experiment id>/`` (``.../spread<k>/`` when there are several) and
  returns one dict per (member, seed), member-major: ``experiment, member,
  label, seed, params`` (SI, as simulated), ``effects`` (catalog strengths),
  every observable of :data:`~jaxdem.study.observables.OBSERVABLES` in its
  unit (``None`` where undefined), ``aor_image_std_deg, n_particles, n_on_pad,
  n_lost, at_rest, sample_mass_sim_g, run_dir, heap_png``. A folder holding a
  complete run of the same configuration is reused, an interrupted one resumed.
* :func:`simulate_experiment` = both.

A *member* here is a dict ``{"label": str, "params": {SI key: value},
"effects": {catalog name: strength}}`` (all optional; ``ModelSpec.member``
builds one from a calibrator's flat vector); each member runs once per seed.

Particles: the experiment's mean radius, spread, density and sample mass give
the count (``particle_count`` overrides it, keeping the radius); that count and
the resulting sample mass are then fixed, so ``size_spread`` only redistributes
the same mass over the same particles (mass-exact). ``max_particles`` caps the
count (radius kept, sample scaled: a quick look, not a comparison of heap
sizes; ``mass_on_pad_g`` is reported per experiment sample).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path

from ..errors import ParameterError
from ..funnel.experiment import (
    MATERIAL_KEYS,
    WALL_KEYS,
    AorConfig,
    PreparedRun,
    particle_budget,
    prepare,
    resolve_material,
    run_aor,
)
from . import catalog
from .format import Experiment
from .modelspec import ModelSpec
from .observables import simulated_values
from .source import StudyError

RUN_KEY_FILE = "study_run.json"


@dataclasses.dataclass
class RunGroup:
    config: AorConfig
    slots: list  # [(member index, seed)] in the order of config.members
    folder: str  # relative to the run root
    prepared: PreparedRun | None = None


@dataclasses.dataclass
class ExperimentPlan:
    experiment: Experiment
    model: ModelSpec
    members: list  # resolved: {"label", "params" (SI, complete), "effects" (strengths)}
    seeds: tuple
    groups: list
    particle_count: int
    sample_mass_kg: float  # simulated
    particle_count_uncapped: int  # before max_particles
    warnings: list


def _fail(experiment: Experiment, model: ModelSpec, message: str) -> StudyError:
    origin = f" (model {model.path})" if model.path else ""
    return StudyError(experiment.file, experiment.line, f"experiment '{experiment.id}'", message + origin)


def _base_config(experiment: Experiment, **kw) -> AorConfig:
    kw.setdefault("members", [{}])
    return AorConfig(
        material=experiment.material,
        material_values=experiment.material_values,
        geometry=experiment.geometry(),
        particle_density_kg_m3=experiment.particle_density_kg_m3,
        duration_s=experiment.duration_s,
        settle_s=experiment.settle_s,
        **kw,
    )


def resolve_member(experiment: Experiment, model: ModelSpec, member: dict, material, k: int = 0) -> dict:
    """One member's complete SI parameters and effect strengths (see module docstring)."""
    unknown = set(member) - {"label", "params", "effects"}
    if unknown:
        raise ParameterError(f"member {k}: unknown key(s) {sorted(unknown)}; a member has label, params, effects")
    base = dict(material.best_fit)
    base.update({key: material.wall[key[len("wall_") :]] for key in WALL_KEYS})
    base.update(model.base_params(experiment.material))
    own = dict(member.get("params") or {})
    bad = set(own) - set(MATERIAL_KEYS) - set(WALL_KEYS)
    if bad:
        raise ParameterError(f"member {k}: unknown parameter(s) {sorted(bad)}; known: {MATERIAL_KEYS + WALL_KEYS}")
    base.update({key: float(v) for key, v in own.items()})
    strengths = model.strengths()
    extra = set(member.get("effects") or {}) - set(strengths)
    if extra:
        raise ParameterError(
            f"member {k}: effect(s) {sorted(extra)} are not in the model ({', '.join(strengths) or 'none'}); "
            "add them to the model (ModelSpec.with_effect) so that every member of the batch has them"
        )
    strengths.update({n: float(s) for n, s in (member.get("effects") or {}).items()})
    return {"label": str(member.get("label", f"m{k}")), "base": base, "effects": strengths}


COUNT_MASS_TOLERANCE = 0.05  # a given particle_count whose mass is off sample_mass_g by more is warned about


def plan_experiment(
    experiment: Experiment,
    model: ModelSpec,
    members: list | None = None,
    seeds=None,
    *,
    max_particles: int | None = None,
    duration_s: float | None = None,
    prepare_runs: bool = True,
) -> ExperimentPlan:
    """Resolve, group and (``prepare_runs``) validate the batches of one experiment (module docstring)."""
    members = [{"label": "model"}] if members is None else list(members)
    if not members:
        raise _fail(experiment, model, "no members to simulate")
    seeds = tuple(experiment.seeds if seeds is None else seeds)
    try:
        probe = _base_config(
            experiment,
            particle_radius_m=experiment.particle_radius_m,
            sample_mass_kg=experiment.sample_mass_kg,
            n_particles=experiment.particle_count,
            radius_spread=experiment.radius_spread,
        )
        material = resolve_material(probe)
        n, mass = particle_budget(probe, material)
        n_uncapped = n
        if max_particles and n > max_particles:
            n, mass = particle_budget(dataclasses.replace(probe, n_particles=int(max_particles)), material)
        resolved, groups = [], {}
        for k, member in enumerate(members):
            r = resolve_member(experiment, model, member, material, k)
            applied = catalog.apply_all(r["base"], r["effects"], model.options())
            spread = experiment.radius_spread + applied.radius_spread_offset
            if not 0 <= spread < 1:
                raise ParameterError(
                    f"member {k}: size_spread gives a relative radius spread of {spread:g}, outside [0, 1) "
                    f"(the experiment's own spread is {experiment.radius_spread:g})"
                )
            resolved.append({"label": r["label"], "params": applied.params, "effects": r["effects"]})
            for seed in seeds:
                slot = {"label": r["label"], "params": applied.params, "seed": int(seed), "effects": applied.effects}
                groups.setdefault(spread, []).append((k, int(seed), slot))
    except ParameterError as e:
        raise _fail(experiment, model, str(e)) from None
    plan_groups = []
    for g, (spread, entries) in enumerate(groups.items()):
        config = _base_config(
            experiment,
            members=[e[2] for e in entries],
            n_particles=n,
            sample_mass_kg=mass,  # fixed: size_spread keeps count and mass (module docstring)
            radius_spread=spread,
            rolling=model.rolling,
            contact_variant=model.contact_variant,
            dtype=model.dtype,
            effects=model.engine_effects(),
        )
        if duration_s is not None:
            config = dataclasses.replace(config, duration_s=float(duration_s))
        folder = experiment.id if len(groups) == 1 else f"{experiment.id}/spread{g}"
        plan_groups.append(RunGroup(config, [(e[0], e[1]) for e in entries], folder))
    plan = ExperimentPlan(experiment, model, resolved, seeds, plan_groups, n, mass, n_uncapped, [])
    counted = n_uncapped == n and experiment.particle_count is not None
    if counted and abs(mass - experiment.sample_mass_kg) > COUNT_MASS_TOLERANCE * experiment.sample_mass_kg:
        # the count wins (study format); a heap of another mass has another height and formula angle
        plan.warnings.append(
            f"experiment '{experiment.id}': particle_count = {n} of this radius and density is a sample of "
            f"{1e3 * mass:.4g} g, not the {1e3 * experiment.sample_mass_kg:.4g} g of sample_mass_g: that is what "
            "is simulated, so heap height and formula AoR are those of the larger or smaller heap "
            "(mass on the pad is reported as the fraction on the pad times sample_mass_g)"
        )
    if prepare_runs:
        for group in plan.groups:
            try:
                group.prepared = prepare(group.config)
            except ParameterError as e:
                raise _fail(experiment, model, str(e)) from None
            plan.warnings += [f"experiment '{experiment.id}': {w}" for w in group.prepared.warnings]
    return plan


def run_plan(
    plan: ExperimentPlan,
    out_dir=None,
    *,
    progress: bool = True,
    overwrite: bool = False,
    replace_stale: bool = False,
) -> list:
    """Run every batch of a plan; one observable dict per (member, seed) (module docstring).

    ``overwrite`` reruns everything; ``replace_stale`` keeps complete runs of the same
    configuration and resumes interrupted ones, but replaces a run folder that holds
    another configuration (instead of refusing it).
    """
    if out_dir is None:
        with tempfile.TemporaryDirectory(prefix="jaxdem-study-") as tmp:
            out = _run_groups(plan, Path(tmp), progress, overwrite, replace_stale)
        for row in out:  # the folder is gone
            row["run_dir"] = row["heap_png"] = None
        return out
    return _run_groups(plan, Path(out_dir), progress, overwrite, replace_stale)


def _run_groups(plan: ExperimentPlan, root: Path, progress: bool, overwrite: bool, replace_stale: bool) -> list:
    rows = {}
    for group in plan.groups:
        folder = root / group.folder
        result = _reuse(folder, group.config) if not overwrite else None
        if result is None:
            stale = replace_stale and not _resumable(folder, group.config)
            if progress and group.prepared is not None:  # the scene's warnings, named by experiment
                for w in group.prepared.warnings:
                    print(f"warning: experiment '{plan.experiment.id}': {w}", file=sys.stderr)
            result = run_aor(
                group.config,
                folder,
                overwrite=overwrite or stale,
                progress=progress,
                prepared=group.prepared,
                show_warnings=group.prepared is None and progress,
            )
            if not result["complete"]:  # run_aor saw Ctrl-C and wrote what it had: stop the study here
                raise KeyboardInterrupt
            (folder / RUN_KEY_FILE).write_text(
                json.dumps({"config_key": group.config.key(), "experiment": plan.experiment.id}) + "\n"
            )
        for b, ((k, seed), member) in enumerate(zip(group.slots, result["members"], strict=True)):
            values = simulated_values(member, result, plan.experiment.sample_mass_kg)
            heap = folder / ("heap.png" if b == 0 else f"heap_{b}.png")
            rows[(k, seed)] = {
                "experiment": plan.experiment.id,
                "member": k,
                "label": plan.members[k]["label"],
                "seed": seed,
                "params": plan.members[k]["params"],
                "effects": plan.members[k]["effects"],
                **values,
                "aor_image_std_deg": member["aor_image_std_deg"],
                "n_particles": member["n_particles"],
                "n_on_pad": member["n_on_pad"],
                "n_lost": member["n_lost"],
                "at_rest": member["at_rest"],
                "sample_mass_sim_g": 1e3 * result["particles"]["sample_mass_kg"],
                "run_dir": str(folder),
                "heap_png": str(heap) if heap.exists() else None,
            }
    return [rows[(k, int(s))] for k in range(len(plan.members)) for s in plan.seeds]


def _resumable(folder: Path, config: AorConfig) -> bool:
    """Whether ``folder`` holds an interrupted run of exactly this configuration."""
    from ..checkpoint import read_meta

    path = folder / "checkpoint.npz"
    try:
        return path.exists() and read_meta(path).get("config_key") == config.key()
    except (OSError, ValueError, KeyError):
        return False


def _reuse(folder: Path, config: AorConfig) -> dict | None:
    """A complete earlier result of exactly this configuration in ``folder``, else None."""
    try:
        key = json.loads((folder / RUN_KEY_FILE).read_text())["config_key"]
        result = json.loads((folder / "result.json").read_text())
    except (OSError, ValueError, KeyError):
        return None
    return result if key == config.key() and result.get("complete") else None


def simulate_experiment(
    experiment: Experiment,
    model: ModelSpec,
    members: list | None = None,
    seeds=None,
    out_dir=None,
    progress: bool = True,
    *,
    max_particles: int | None = None,
    duration_s: float | None = None,
    overwrite: bool = False,
) -> list:
    """Plan, validate and run all members x seeds of one experiment (one batch per static configuration)."""
    plan = plan_experiment(experiment, model, members, seeds, max_particles=max_particles, duration_s=duration_s)
    return run_plan(plan, out_dir, progress=progress, overwrite=overwrite)
