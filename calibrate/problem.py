"""A calibration problem: calibrated parameters plus one or more funnel experiments with measured targets.

Contract: a :class:`Problem` is what the optimiser, the confirmation, the
fidelity check and the diagnosis work on. Each :class:`Task` is one
experiment: a funnel configuration (:class:`~jaxdem.funnel.experiment.AorConfig`
template; its members are filled in per batch), its measured targets, the
complete base parameters of a member (SI) and the fixed strengths of the
model's effects. Calibrated names are SI parameter keys (``static_friction``)
or effect strengths ``effects.<catalog name>`` (traced effects only: a static
one such as ``size_spread`` changes the radii and cannot be differentiated).

:func:`from_config` builds the one-experiment problem of a preset job
(:mod:`calibrate.config`); :func:`from_study` builds one task per experiment of
a study (:mod:`jaxdem.study`) with its measurements as targets.
"""

from __future__ import annotations

import dataclasses

from jaxdem.funnel.experiment import AorConfig

from .config import CalibrationConfig, ConfirmConfig, OptimizerConfig, Target
from .space import ParameterSpace


@dataclasses.dataclass(frozen=True)
class Task:
    id: str
    aor: AorConfig
    targets: tuple  # of Target; Target.name is the observable
    base_values: dict  # SI member parameters (material + model), complete
    base_strengths: dict = dataclasses.field(default_factory=dict)  # catalog effect -> fixed strength
    options: dict = dataclasses.field(default_factory=dict)  # catalog effect -> other engine values

    def key(self, target: Target, single: bool) -> str:
        return target.name if single else f"{self.id}:{target.name}"


@dataclasses.dataclass(frozen=True)
class Problem:
    space: ParameterSpace
    tasks: tuple
    optimizer: OptimizerConfig
    confirm: ConfirmConfig
    label: str
    material: str = ""
    # calibrated effect ("effects.<name>") -> its strength in the model as written (a calibrated effect is
    # not among the tasks' base_strengths); start 0 of optimizer.start = "best-fit" takes these
    initial: dict = dataclasses.field(default_factory=dict)

    @property
    def single(self) -> bool:
        return len(self.tasks) == 1

    def target_keys(self) -> list:
        return [task.key(t, self.single) for task in self.tasks for t in task.targets]

    def targets(self) -> list:
        """(key, Target) over every task."""
        return [(task.key(t, self.single), t) for task in self.tasks for t in task.targets]

    def n_measured(self) -> int:
        return sum(len(task.targets) for task in self.tasks)


def from_config(config: CalibrationConfig, *, full: bool = False) -> Problem:
    from jaxdem.materials import preset

    from .scene import scene_geometry

    geometry, n_particles, duration = scene_geometry(config, full)
    mat = preset(config.material)
    base = dict(mat.best_fit)
    base.update({f"wall_{k}": mat.wall[k] for k in ("static_friction", "rolling_friction", "restitution")})
    base["wall_surface_energy"] = mat.wall["surface_energy"]
    base.update(config.fixed)
    aor = AorConfig(
        material=config.material,
        members=[{}],
        geometry=geometry,
        n_particles=n_particles,
        duration_s=duration,
        settle_s=0.3 if full else config.scene.settle_s,
        dtype="float32" if full else config.scene.dtype,
    )
    task = Task(config.material, aor, tuple(config.targets), base)
    return Problem(config.space, (task,), config.optimizer, config.confirm, config.material, config.material)


def from_study(study, model, optimizer: OptimizerConfig, confirm: ConfirmConfig, *, extra_effects=(), label=""):
    """One task per experiment; calibrated: the model's free parameters (plus ``extra_effects``' strengths)."""
    from jaxdem.funnel.experiment import resolve_material
    from jaxdem.study.simulate import plan_experiment, resolve_member

    free = dict(model.free_parameters())
    for name, bounds in extra_effects:
        model = model.with_effect(name, 0.0, tuple(bounds))
        free[f"effects.{name}"] = tuple(bounds)
    names = tuple(free)
    tasks = []
    for experiment in study.experiments:
        measured = study.measured(experiment.id)
        if not measured:
            continue
        plan = plan_experiment(experiment, model, [{"label": "probe"}], (0,), prepare_runs=False)
        group = plan.groups[0]
        material = resolve_material(group.config)
        r = resolve_member(experiment, model, {}, material)
        strengths = {n: s for n, s in r["effects"].items() if f"effects.{n}" not in names}
        targets = tuple(Target(m.observable, m.value, m.std) for m in measured.values())
        # float64 throughout a calibration: the differentiated windows need it (float32 round-off in a
        # 300-step window is comparable to the parameter effect being measured)
        aor = dataclasses.replace(group.config, dtype="float64")
        tasks.append(Task(experiment.id, aor, targets, r["base"], strengths, model.options()))
    free = _within_domain(free, tasks, automatic={n for n, _ in extra_effects})
    space = ParameterSpace(names, tuple(float(b[0]) for b in free.values()), tuple(float(b[1]) for b in free.values()))
    initial = {n: float(model.effects[n.removeprefix("effects.")].strength) for n in names if n.startswith("effects.")}
    label = label or str(getattr(study, "path", "study"))
    return Problem(space, tuple(tasks), optimizer, confirm, label, initial=initial)


def _within_domain(free: dict, tasks, *, automatic=()) -> dict:
    """Effect-strength bounds raised to where every experiment's parameters stay valid.

    A strength is an offset from each experiment's base (``rolling_friction``: μ_r = μ_r,base + s), so a
    catalog bound such as -0.1 runs a base of 0.07 to μ_r = -0.03, which the engine refuses mid-run
    (a new study found this: a diagnosis stopped after five minutes of runs). The lower bound becomes
    the largest of the experiments' smallest valid strengths; for bounds the user gave (not those of an
    ``automatic`` diagnosis candidate) a warning says so."""
    import warnings

    from jaxdem.errors import ParameterError
    from jaxdem.study.catalog import get_entry

    out = dict(free)
    for key, (lo, hi) in free.items():
        if not key.startswith("effects.") or not tasks:
            continue
        name = key.removeprefix("effects.")
        entry = get_entry(name)
        if entry.lower is None:
            continue
        floor = max(float(entry.lower(t.base_values)) for t in tasks)
        if lo >= floor:
            continue
        if floor >= hi:
            raise ParameterError(
                f"effect '{name}': bounds [{lo:g}, {hi:g}] lie below {floor:g}, where {entry.definition} leaves "
                "its valid range for some experiment of the study"
            )
        if name not in automatic:
            warnings.warn(
                f"effect '{name}': lower bound {lo:g} raised to {floor:g}, where {entry.definition} leaves its "
                "valid range for some experiment of the study",
                stacklevel=3,
            )
        out[key] = (floor, hi)
    return out
