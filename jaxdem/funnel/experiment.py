"""The fixed-funnel angle-of-repose experiment, end to end and batched.

Contract: :func:`run_aor` takes an :class:`AorConfig` (one material, a list of
members = parameter set x seed, the scene and the run settings) and an output
folder, runs all members as ONE batch and writes:

* ``result.json`` -- ``members`` (per member: ``aor_formula_deg,
  aor_image_deg, aor_image_std_deg, heap_height_m, bulk_density_kg_m3,
  discharge_time_s, n_particles, n_on_pad, n_lost, at_rest, params, seed`` and
  more) and, for the run, ``wall_time_s, steps, particle_steps_per_s,
  versions``, ``complete`` and the configuration; ``record`` holds, per chunk
  after release, ``time_s``, each member's ``fraction_in_funnel`` and
  ``kinetic_energy_J``, ``wall_clock_s`` (wall time of the run so far, compiles
  and host work included: where a run spends its time) and ``compile_clock_s``
  (the part of it spent tracing and compiling, :mod:`jaxdem.compile_clock`), plus
  ``settle_wall_time_s`` and ``settle_compile_s``. Written atomically; an interrupted run (Ctrl-C) leaves
  one with ``complete: false``.
* ``heap.png`` (member 0; ``heap_<k>.png`` for the others) with the fitted
  flanks and the formula cone; ``profile.png``; ``discharge.png`` (every member's
  fraction in the funnel and kinetic energy against time: arches show as plateaus);
* ``trajectory.h5`` (member 0, down-sampled frames) and ``trajectory.xdmf``;
* ``checkpoint.npz`` after every chunk: rerunning the same command in the same
  folder resumes from it.

Sequence: random loose fill of the blocked funnel (seeded), settling with the
plug closed for ``settle_s``, release (plug removed, t = 0), discharge and heap
formation until ``duration_s`` (or, with ``stop_at_rest``, until every member is
done: its kinetic energy has stayed below ``rest_threshold`` (:func:`~jaxdem.funnel.measure.at_rest`)
for the last ``REST_HOLD_S`` = 0.1 s and its funnel is either empty or *arched* -- no mass has left it for the last
``ARCH_STILL_S`` = 0.5 s while more than 1 % of the sample is still in it; a static
arch in a deterministic run stays static, so running on to ``duration_s`` would
change nothing; members report ``arched``). The discharge time is the first time
the mass left above the outlet falls below 1 % of the sample.

Particles and material (:func:`resolve_material`, :func:`make_particles`): by
default the preset's paper count, sample mass and derived radius (see
:mod:`jaxdem.materials`). Explicit specifications, all optional:

* ``material_values`` (SI keys as in ``MaterialPreset.best_fit`` plus
  ``bulk_density_kg_m3`` and ``wall_*`` keys): with a preset name in
  ``material`` they override the preset's values; with any other name they
  define a one-component custom material and must all be given.
* ``particle_radius_m`` (mean radius): the count is ``n_particles`` if given
  (then the radius is kept and the sample mass is ``n`` times the mean particle
  mass), else the nearest integer to ``sample mass / mean particle mass`` (then
  the sample mass is kept exactly and the radius follows, within the rounding).
  The mean is the expectation over the uniform spread ``radius_spread``.
* ``sample_mass_kg`` without a radius: the radii follow from it and the count.
* ``particle_density_kg_m3``: default bulk density / ``packing_fraction``
  (one-component materials only).

Per-member effect values: a member may carry ``"effects": {name: {param:
value}}`` overriding ``config.effects`` for that member; the set of effect
names is the configuration's (it is static: it decides what is compiled).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from .. import checkpoint, distributed, interrupts, rungs
from ..compile_clock import CompileClock
from ..contact.law import ContactLaw
from ..errors import ParameterError
from ..io.results import code_fingerprint, provenance, warn_other_code, write_json
from ..materials import MATERIALS, MaterialPreset, ParticleSet, material_params, particle_set, preset
from ..params import stack
from ..simulation import Simulation
from ..timestep import DEFAULT_RAYLEIGH_FRACTION, choose_time_step
from .geometry import FunnelGeometry, random_packing
from .measure import at_rest, heap_metrics, on_pad_mask
from .scene import build_model

DISCHARGED_FRACTION = 0.01  # mass fraction left above the outlet that counts as "funnel empty"
ARCH_STILL_S = 0.5  # an arched funnel: nothing has left it for this long (s of simulated time)
ARCH_BOND_NUMBER = 1.5  # cohesive arching warning: pull-off over weight above this ...
ARCH_OUTLET_DIAMETERS = 10.0  # ... with an outlet narrower than this many mean diameters
UNROLL_MAX_MEMBERS = 4  # CPU runs of at most this many members ...
UNROLL_MIN_STEPS = 100_000  # ... and at least this many steps unroll the batch (Simulation._over_batch)
REST_HOLD_S = 0.1  # --stop-at-rest: the kinetic-energy criterion must hold for this long (s)
BEVERLOO_C, BEVERLOO_K = 0.58, 1.5  # Beverloo et al. (1961) discharge-rate constants


@dataclasses.dataclass
class AorConfig:
    material: str
    members: list  # [{"label": str, "params": {SI key: value}, "seed": int}, ...]
    geometry: FunnelGeometry = dataclasses.field(default_factory=FunnelGeometry)
    n_particles: int | None = None  # default: the paper's count for the material
    duration_s: float = 6.0
    settle_s: float = 0.3
    rayleigh_fraction: float = DEFAULT_RAYLEIGH_FRACTION
    packing_fraction: float = 0.60
    radius_spread: float = 0.10
    size_seed: int = 0
    rolling: str = "constant_torque"
    contact_variant: str = "jaxdem"  # "liggghts": LIGGGHTS' cdt rolling and Coulomb rule (ContactLaw.variant)
    dtype: str = "float32"
    frames: int = 61
    chunk_s: float = 0.02
    stop_at_rest: bool = False
    rest_threshold: float = 1e-4
    effects: dict = dataclasses.field(default_factory=dict)  # {effect name: {param: value}}
    funnel_stl: str | None = None  # user funnel mesh (the fill still uses ``geometry``: give matching sizes)
    stl_scale: float = 1.0  # multiplies the STL coordinates (1e-3 for a file in mm)
    # explicit particle specification (module docstring); None keeps the preset's derivation
    particle_radius_m: float | None = None  # mean radius
    particle_density_kg_m3: float | None = None  # default: bulk density / packing_fraction
    sample_mass_kg: float | None = None  # default: the material's (paper: 100 g), scaled to a smaller count
    material_values: dict | None = None  # SI values overriding the preset's, or a custom material's

    def key(self) -> str:
        """Hash of everything that determines the result (for resuming)."""
        d = dataclasses.asdict(self)
        d["geometry"] = dataclasses.asdict(self.geometry)
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def beverloo_discharge_time(geometry: FunnelGeometry, bulk_density, sample_mass, mean_diameter) -> float:
    """Rough discharge time of the sample through the outlet (Beverloo correlation)."""
    free = geometry.outlet_diameter_m - BEVERLOO_K * mean_diameter
    if free <= 0:
        return math.inf
    rate = BEVERLOO_C * bulk_density * math.sqrt(9.81) * free**2.5
    return sample_mass / rate


MATERIAL_KEYS = ("poisson", "shear_modulus", "restitution", "static_friction", "rolling_friction", "surface_energy")
WALL_KEYS = ("wall_static_friction", "wall_rolling_friction", "wall_restitution", "wall_surface_energy")


def resolve_material(config: AorConfig) -> MaterialPreset:
    """The preset named by ``config.material``, with ``config.material_values`` applied (module docstring)."""
    values = dict(config.material_values or {})
    unknown = set(values) - set(MATERIAL_KEYS) - set(WALL_KEYS) - {"bulk_density_kg_m3"}
    if unknown:
        raise ParameterError(
            f"material '{config.material}': unknown value(s) {sorted(unknown)}; known: "
            f"{', '.join(MATERIAL_KEYS + WALL_KEYS)}, bulk_density_kg_m3"
        )
    bulk = values.pop("bulk_density_kg_m3", None)
    if bulk is not None and not (math.isfinite(bulk) and bulk > 0):
        raise ParameterError(f"material '{config.material}': bulk_density_kg_m3 must be positive, got {bulk}")
    if config.material in MATERIALS:
        mat = preset(config.material)
        if bulk is not None and len(mat.components) > 1:
            raise ParameterError(
                f"material '{config.material}' has {len(mat.components)} components, each with its own bulk "
                "density: bulk_density_kg_m3 cannot override it"
            )
        components = mat.components if bulk is None else ((mat.components[0][0], 1.0, bulk),)
    elif config.material_values is None:
        return preset(config.material)  # an unknown name: raises, naming the presets
    else:
        missing = [k for k in MATERIAL_KEYS if k not in values] + ([] if bulk is not None else ["bulk_density_kg_m3"])
        if missing:
            raise ParameterError(f"custom material '{config.material}' lacks value(s) {missing}")
        # a custom material is one component; the wall (steel) and sample size are the paper's
        mat = dataclasses.replace(
            preset("sawdust"), name=config.material, best_fit={}, ranges={}, measured={}, bulk_density=bulk
        )
        components = ((config.material, 1.0, bulk),)
    best = {k: float(values.pop(k, mat.best_fit.get(k, math.nan))) for k in MATERIAL_KEYS}
    wall = dict(mat.wall)
    wall.update({k[len("wall_") :]: float(v) for k, v in values.items()})
    return dataclasses.replace(
        mat, best_fit=best, wall=wall, components=components, bulk_density=mat.bulk_density if bulk is None else bulk
    )


def mean_particle_mass(
    components,
    mean_radius: float,
    *,
    packing_fraction: float,
    radius_spread: float,
    particle_density: dict | None = None,
) -> float:
    """Expected mass of one particle of :func:`jaxdem.materials.particle_set` whose mean radius is ``mean_radius``.

    The same derivation as ``particle_set`` (counts split by mass, radius ratio
    (1/ρ_p)^(1/3) between components), in expectation over the uniform spread
    (E[(1 + s u)^3] = 1 + s²), so that it does not depend on a random sample.
    """
    fractions = np.array([c[1] for c in components], float)
    rho = np.array([(particle_density or {}).get(c[0], c[2] / packing_fraction) for c in components], float)
    ratio = rho ** (-1.0 / 3.0)
    per_particle = rho * ratio**3 * (1 + radius_spread**2)
    weight = fractions / per_particle
    weight = weight / weight.sum()
    scale = mean_radius / float(np.sum(weight * ratio))
    return float(4.0 / 3.0 * math.pi * scale**3 * np.sum(weight * per_particle))


def particle_budget(config: AorConfig, mat: MaterialPreset | None = None) -> tuple[int, float]:
    """(particle count, sample mass in kg) of a configuration (module docstring)."""
    mat = mat or resolve_material(config)
    density = _particle_density(config, mat)
    if mat.name not in MATERIALS and config.particle_radius_m is None and not config.n_particles:
        raise ParameterError(f"custom material '{mat.name}': give particle_radius_m or n_particles")
    if config.particle_radius_m is not None:
        r = config.particle_radius_m
        if not (math.isfinite(r) and r > 0):
            raise ParameterError(f"particle_radius_m must be positive, got {r}")
        mass = config.sample_mass_kg if config.sample_mass_kg is not None else mat.sample_mass
        m1 = mean_particle_mass(
            mat.components,
            r,
            packing_fraction=config.packing_fraction,
            radius_spread=config.radius_spread,
            particle_density=density,
        )
        if config.n_particles:  # count given: keep the radius, the sample mass follows
            return int(config.n_particles), config.n_particles * m1
        return max(1, int(round(mass / m1))), mass  # count derived: keep the sample mass
    n = config.n_particles or mat.particle_count
    if config.sample_mass_kg is not None:
        return int(n), config.sample_mass_kg
    # a smaller count keeps the particle size of the paper's count and scales the sample mass
    return int(n), mat.sample_mass * n / mat.particle_count


def _particle_density(config: AorConfig, mat: MaterialPreset) -> dict | None:
    if config.particle_density_kg_m3 is None:
        return None
    rho = config.particle_density_kg_m3
    if len(mat.components) > 1:
        raise ParameterError(
            f"particle_density_kg_m3 applies to one-component materials; '{mat.name}' has {len(mat.components)}"
        )
    if not (math.isfinite(rho) and rho > 0):
        raise ParameterError(f"particle_density_kg_m3 must be positive, got {rho}")
    return {mat.components[0][0]: float(rho)}


def make_particles(config: AorConfig, mat: MaterialPreset | None = None) -> ParticleSet:
    """The particle set of a configuration (module docstring); validates the specification."""
    mat = mat or resolve_material(config)
    n, sample_mass = particle_budget(config, mat)
    if n < 2:
        raise ParameterError(f"need at least 2 particles, got {n}")
    return particle_set(
        mat.components,
        sample_mass,
        n,
        packing_fraction=config.packing_fraction,
        radius_spread=config.radius_spread,
        particle_density=_particle_density(config, mat),
        seed=config.size_seed,
    )


def member_effects(config: AorConfig, member: dict) -> dict:
    """All parameters of every enabled effect for one member: defaults < config.effects < member["effects"]."""
    from ..effects import get_effect

    own = member.get("effects") or {}
    extra = set(own) - set(config.effects)
    if extra:
        raise ParameterError(
            f"member '{member.get('label', '?')}' sets effect(s) {sorted(extra)} that config.effects does not "
            f"enable ({sorted(config.effects)}): the set of effects is static, one per run"
        )
    out = {}
    for name, value in config.effects.items():
        try:
            effect = get_effect(name)
        except KeyError as e:
            raise ParameterError(str(e.args[0])) from None
        merged = dict(effect.parameters)
        for given in (value, own.get(name)):
            if given is None:
                continue
            given = dict(given) if isinstance(given, dict) else {effect.strength: given}
            unknown = set(given) - set(effect.parameters)
            if unknown:
                raise ParameterError(
                    f"effect '{name}' has no parameter(s) {sorted(unknown)}; it has {list(effect.parameters)}"
                )
            merged.update({k: float(v) for k, v in given.items()})
        out[name] = merged  # every member gets every parameter: the batch needs one pytree structure
    return out


@dataclasses.dataclass
class PreparedRun:
    config: AorConfig
    particles: ParticleSet
    sim: Simulation
    params: object
    positions: np.ndarray
    warnings: list
    fill_info: list
    material: MaterialPreset | None = None


def prepare(config: AorConfig) -> PreparedRun:
    """Validate everything and build the batch (no simulation yet)."""
    mat = resolve_material(config)
    mesh = None
    if config.funnel_stl:
        from ..walls.mesh import MeshError, TriangleMesh

        try:
            mesh = TriangleMesh.load(config.funnel_stl, scale=config.stl_scale, name="funnel")
        except MeshError as e:
            raise ParameterError(str(e)) from None
    if not config.members:
        raise ParameterError("no members to run (give at least one parameter set and seed)")
    if config.duration_s <= 0 or config.settle_s < 0:
        raise ParameterError(f"duration_s must be > 0 and settle_s >= 0, got {config.duration_s}, {config.settle_s}")
    particles = make_particles(config, mat)
    sample_mass = particles.sample_mass
    geometry = config.geometry
    warnings = geometry.validate(max_particle_radius_m=float(particles.radius.max()))
    t_discharge = beverloo_discharge_time(geometry, mat.bulk_density, sample_mass, 2 * particles.radius.mean())
    if config.duration_s < t_discharge:
        raise ParameterError(
            f"duration {config.duration_s:g} s is shorter than the estimated discharge time {t_discharge:.2f} s "
            "(Beverloo correlation): the heap would not be complete"
        )
    params = stack(
        [material_params(mat, particles, m.get("params"), effects=member_effects(config, m)) for m in config.members]
    )
    warnings += cohesive_arching_warnings(params, particles, geometry, [m.get("label", "") for m in config.members])
    # on a rung below the Rayleigh fraction asked for (at most 1.1 % shorter): dt is a constant of the compiled
    # programs, and the fills of other seeds (other smallest particles) then share them (jaxdem.rungs)
    dt = rungs.length_down(choose_time_step(params, particles.radius, particles.type_id, config.rayleigh_fraction))
    seeds = [int(m.get("seed", 0)) for m in config.members]
    fills = [random_packing(geometry, particles.radius, seed=s) for s in seeds]
    positions = np.stack([f[0] for f in fills])
    fill_top = fill_top_rung(geometry, max(f[1]["fill_top_z_m"] for f in fills))
    try:
        law = ContactLaw.variant(config.contact_variant, normal="jkr", rolling=config.rolling)
    except ValueError as e:
        raise ParameterError(str(e)) from None
    margin = _attraction_margin(params, particles)
    model = build_model(
        geometry,
        rungs.length_up(float(particles.radius.max())),
        dt,
        fill_top_z=fill_top,
        law=law,
        attraction_margin=margin,
        effects=tuple(config.effects),
        dtype=config.dtype,
        funnel_mesh=mesh,
        batch_mode=long_run_batch_mode(len(config.members), (config.settle_s + config.duration_s) / dt),
    )
    sim = Simulation(model, particles.radius, particles.type_id, n_types=len(particles.type_names))
    sim.check_params(params)
    return PreparedRun(config, particles, sim, params, positions, warnings, [f[1] for f in fills], mat)


def long_run_batch_mode(n_members: int, n_steps: float) -> str | None:
    """``"unroll"`` for a long CPU run of few members (its extra compile time is seconds of an
    hour's run), else None (the simulation's default)."""
    import jax

    if jax.default_backend() == "cpu" and n_members <= UNROLL_MAX_MEMBERS and n_steps >= UNROLL_MIN_STEPS:
        return "unroll"
    return None


def cohesive_arching_warnings(params, particles: ParticleSet, geometry: FunnelGeometry, labels=()) -> list[str]:
    """Warn when JKR cohesion is likely to arch the outlet: a granular Bond number
    ``Bo = 3πγR* / (m g)`` (pull-off of two particles of mean size over the lighter one's weight,
    the largest over the type pairs) above ``ARCH_BOND_NUMBER`` with an outlet of fewer than
    ``ARCH_OUTLET_DIAMETERS`` mean particle diameters. A heuristic from this scene's measured runs
    (docs/seed_reproduction.md): Bo 0.9 at 7 diameters discharged; Bo 1.8 at 7 left 77 % in the
    funnel after 1.5 s; F5 (Bo 3.5, 7 diameters) arched in one of three fills over 6 s; A7 (Bo 4.4,
    5.6 diameters) in all three."""
    gamma = np.asarray(params.pp.surface_energy, float).reshape(-1, *np.shape(params.pp.surface_energy)[-2:])
    n_types = gamma.shape[-1]
    r_mean = np.array([particles.radius[particles.type_id == t].mean() for t in range(n_types)])
    m_mean = np.array([particles.mass()[particles.type_id == t].mean() for t in range(n_types)])
    r_star = r_mean[:, None] * r_mean[None, :] / (r_mean[:, None] + r_mean[None, :])
    weight = np.minimum(m_mean[:, None], m_mean[None, :]) * 9.81
    bond = (3.0 * np.pi * gamma * r_star / weight).reshape(len(gamma), -1).max(-1)
    n_diam = geometry.outlet_diameter_m / (2.0 * float(particles.radius.mean()))
    out = []
    for b, bo in enumerate(bond):
        if bo > ARCH_BOND_NUMBER and n_diam < ARCH_OUTLET_DIAMETERS:
            name = labels[b] if b < len(labels) and labels[b] else f"member {b}"
            out.append(
                f"{name}: the JKR pull-off is {bo:.1f} times a particle's weight (Bond number) and the outlet "
                f"only {n_diam:.1f} mean particle diameters: the funnel is likely to arch (see `arched` in the results)"
            )
    return out


def _attraction_margin(params, particles) -> float:
    """The neighbour lists' reach beyond contact: the JKR attraction's or a pair effect's, whichever is longer."""
    from ..contact.jkr import attraction_reach
    from ..effects import effect_reach

    reach = max(attraction_reach(params, float(particles.radius.max())), effect_reach(params.effects))
    # a constant of the compiled programs: on a quarter-octave rung, nearby surface energies share them
    return rungs.length_up(max(1.5 * reach, 1e-3 * float(particles.radius.min())), per_octave=4)


def fill_top_rung(geometry: FunnelGeometry, fill_top_z: float) -> float:
    """The top of the fills, its height above the pad rounded up to a rung (the domain's top, a constant
    of the compiled programs, then agrees between fills of other seeds)."""
    return geometry.pad_z_m + rungs.length_up(max(fill_top_z - geometry.pad_z_m, 1e-6))


def _fraction_in_funnel(state, masses, outlet_z):
    above = state.active & (state.position[..., 2] > outlet_z)
    return jnp.sum(jnp.where(above, masses, 0.0), axis=-1) / jnp.sum(masses)


def _discharged(released: bool, fraction_in_funnel) -> tuple[str, ...]:
    """The walls ``Simulation.tighten_wall_lists`` may cut to one idle row: the funnel, once released and
    empty in every member (a funnel that arches keeps its list, and so does every funnel before release)."""
    return ("funnel",) if released and not np.any(np.asarray(fraction_in_funnel) > 0) else ()


def _kinetic(state, masses, radius):
    v2 = jnp.sum(state.velocity**2, -1)
    w2 = jnp.sum(state.angular_velocity**2, -1)
    return 0.5 * masses * v2 + 0.5 * 0.4 * masses * radius**2 * w2


def run_aor(
    config: AorConfig,
    out_dir,
    *,
    overwrite: bool = False,
    progress: bool = True,
    prepared: PreparedRun | None = None,
    show_warnings: bool | None = None,
) -> dict:
    """Run the experiment into ``out_dir`` (see the module docstring); the folder is locked for
    the run (:mod:`jaxdem.io.folder_lock`): a second run into it fails at once. The scene's warnings
    go to stderr before the run when ``show_warnings`` (default: with ``progress``); a study's runs
    print them with their experiment's name instead."""
    from ..io.folder_lock import folder_lock

    out = Path(out_dir)
    if not distributed.is_primary():  # several processes: only process 0 writes into the folder
        return _run_aor(
            config, out, overwrite, progress, prepared, progress if show_warnings is None else show_warnings
        )
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out):
        return _run_aor(
            config, out, overwrite, progress, prepared, progress if show_warnings is None else show_warnings
        )


def _run_aor(config, out, overwrite, progress, prepared, show_warnings) -> dict:
    ckpt_path = out / "checkpoint.npz"
    key = config.key()
    resume = ckpt_path.exists() and checkpoint.read_meta(ckpt_path).get("config_key") == key and not overwrite
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise FileExistsError(f"output folder '{out}' exists and is not empty (pass --overwrite to replace it)")
    distributed.barrier("jaxdem-aor-start")  # several processes: all have looked at the folder before any writes
    out = distributed.output_folder(out)  # ... and only process 0 writes into it (the others: a scratch folder)
    out.mkdir(parents=True, exist_ok=True)
    if overwrite and not resume:
        for f in ("checkpoint.npz", "result.json", "trajectory.h5", "trajectory.xdmf"):
            (out / f).unlink(missing_ok=True)
    run = prepared or prepare(config)
    if show_warnings:  # before hours of running, not only in the summary at the end
        for w in run.warnings:
            print(f"warning: {w}", file=sys.stderr)
    sim, params, particles, geometry = run.sim, run.params, run.particles, config.geometry
    dt = sim.model.dt
    B = len(config.members)
    masses = jnp.asarray(particles.mass(), sim.dtype)
    radius = jnp.asarray(particles.radius, sim.dtype)
    chunk = max(1, int(round(config.chunk_s / dt)))
    n_settle = int(round(config.settle_s / dt))
    n_main = int(round(config.duration_s / dt))
    total = n_settle + n_main
    frame_every = max(1, n_main // max(1, config.frames - 1))

    state = sim.init(params, run.positions)
    record = {"time_s": [], "fraction_in_funnel": [], "kinetic_energy_J": [], "wall_clock_s": [], "compile_clock_s": []}
    record["settle_wall_time_s"] = record["settle_compile_s"] = None
    code = code_fingerprint()
    wall_before = 0.0
    if resume:
        state, meta = checkpoint.load(ckpt_path, sim, state)
        record, wall_before = meta["record"], meta["wall_time_s"]
        record.setdefault("wall_clock_s", [None] * len(record["time_s"]))  # a checkpoint from before session 25
        record.setdefault("settle_wall_time_s", None)
        record.setdefault("compile_clock_s", [None] * len(record["time_s"]))  # ... from before session 26
        record.setdefault("settle_compile_s", None)
        warn_other_code(f"the checkpoint {ckpt_path}", meta.get("code"))
        code = meta.get("code", code)  # the code that ran the steps before the checkpoint
    done = int(np.asarray(state.step)[0])

    from ..io.trajectory import TrajectoryWriter, write_xdmf

    traj_path = out / "trajectory.h5"
    attrs = {
        "material": config.material,
        "member": 0,
        "params": config.members[0],
        "dt": dt,
        **provenance()["versions"],
    }
    writer = TrajectoryWriter(traj_path, particles.n, attrs, radius=particles.radius, particle_type=particles.type_id)
    bar = _progress(total, done, progress, f"aor {config.material} B={B}")
    t0 = time.perf_counter()
    compile_before = meta.get("compile_s") if resume else 0.0  # None: a checkpoint without the clock
    clock = CompileClock().start()

    def compiled():
        return None if compile_before is None else compile_before + clock.seconds

    complete = False
    try:
        # a resumed run continues its trajectory: the frames up to the checkpoint are kept
        writer.open(resume_after=max(0, done - n_settle) * dt if resume else None)
        while done < total:
            if done == n_settle:  # release: remove the plug
                state = sim.set_wall(state, "plug", enabled=False)
            limit = n_settle if done < n_settle else total
            n = min(chunk, limit - done)
            state = sim.run(params, state, n, chunk=n)
            done += n
            released = done > n_settle
            in_funnel = np.asarray(_fraction_in_funnel(state, masses, geometry.outlet_z_m)) if released else None
            state = sim.tighten_pair_list(state, total - done)  # e.g. after the heap lost particles over the rim
            # e.g. the funnel's, once it is empty; from then on to one row (idle: nothing falls back up into it)
            state = sim.tighten_wall_lists(state, total - done, idle=_discharged(released, in_funnel))
            if done == n_settle:
                record["settle_wall_time_s"] = wall_before + time.perf_counter() - t0
                record["settle_compile_s"] = compiled()
            if released:
                t = (done - n_settle) * dt
                record["time_s"].append(t)
                record["wall_clock_s"].append(wall_before + time.perf_counter() - t0)
                record["compile_clock_s"].append(compiled())
                record["fraction_in_funnel"].append(in_funnel.tolist())
                record["kinetic_energy_J"].append(np.asarray(jnp.sum(_kinetic(state, masses, radius), -1)).tolist())
                if (done - n_settle) % frame_every < n or done == total:
                    writer.write_frame(
                        t, np.asarray(state.position[0]), np.asarray(state.velocity[0]), np.asarray(state.active[0])
                    )
                if config.stop_at_rest and _all_done(masses, radius, record, config):
                    total = done
            checkpoint.save(
                out / "checkpoint.npz",
                state,
                {
                    "config_key": key,
                    "code": code,
                    "record": record,
                    "wall_time_s": wall_before + time.perf_counter() - t0,
                    "compile_s": compiled(),
                },
            )
            bar.update(n)
        complete = True
    except KeyboardInterrupt:
        print("\ninterrupted: writing an incomplete result.json")
    finally:
        clock.stop()
        bar.close()
        writer.close()
    # a Ctrl-C while the final files are written waits until result.json is there (then exits 130)
    with interrupts.deferred():
        write_xdmf(traj_path, out / "trajectory.xdmf")
        wall = wall_before + time.perf_counter() - t0
        result = _result(config, run, state, record, done, n_settle, wall, complete, out)
        result["compile_time_s"] = compiled()  # of wall_time_s: tracing and compiling (None: unknown)
        write_json(out / "result.json", result)
        if complete:
            (out / "checkpoint.npz").unlink(missing_ok=True)
    return result


def _recorded_ke_ratio(record, masses, radius) -> np.ndarray:
    """[records, B] kinetic energy per particle over m g 2r, the quantity of the at-rest criterion
    (`measure.at_rest`), from the record, which holds the sum over particles."""
    masses, radius = np.asarray(masses, float), np.asarray(radius, float)
    ke = np.asarray(record["kinetic_energy_J"], float).reshape(len(record["time_s"]), -1)
    return ke / masses.shape[-1] / float(np.mean(masses * 9.81 * 2 * radius))


def _all_done(masses, radius, record, config) -> bool:
    empty = np.asarray(record["fraction_in_funnel"][-1]) <= DISCHARGED_FRACTION
    times = np.asarray(record["time_s"], float)
    if times[-1] < REST_HOLD_S:
        return False
    ke_ratio = _recorded_ke_ratio(record, masses, radius)
    # Held for REST_HOLD_S, not read at one instant: the kinetic energy dips for a moment
    # whenever a moving particle leaves over the pad rim and is removed.
    quiet = np.all(ke_ratio[times >= times[-1] - REST_HOLD_S] < config.rest_threshold, axis=0)
    still = _arched(record["time_s"], np.asarray(record["fraction_in_funnel"]), masses)
    return bool(np.all((empty | still) & quiet))


def _arched(times, fractions, masses) -> np.ndarray:
    """[B] whether each member's funnel holds more than 1 % of the sample and has lost less than half
    the smallest particle's mass over the last ``ARCH_STILL_S`` (fractions: [records, B])."""
    fractions = np.asarray(fractions, float)
    if fractions.ndim != 2 or not len(times) or times[-1] < ARCH_STILL_S:
        return np.zeros(fractions.shape[-1] if fractions.ndim == 2 else 0, bool)
    masses = np.asarray(masses, float)
    tol = 0.5 * masses.min() / masses.sum()
    k = int(np.searchsorted(np.asarray(times), times[-1] - ARCH_STILL_S, side="right")) - 1
    k = max(k, 0)
    return (fractions[-1] > DISCHARGED_FRACTION) & (fractions[k] - fractions[-1] < tol)


def _discharge_time(times, fractions) -> float | None:
    for k, f in enumerate(fractions):
        if f <= DISCHARGED_FRACTION:
            if k == 0:
                return float(times[0])
            t0, t1, f0, f1 = times[k - 1], times[k], fractions[k - 1], f
            return float(t0 + (t1 - t0) * (f0 - DISCHARGED_FRACTION) / (f0 - f1))
    return None


def _result(config, run, state, record, done, n_settle, wall, complete, out):
    import matplotlib

    matplotlib.use("Agg")
    from .plots import plot_discharge, plot_heap, plot_profile

    particles, geometry, sim = run.particles, config.geometry, run.sim
    masses = particles.mass()
    members = []
    fractions = (
        np.asarray(record["fraction_in_funnel"]) if record["fraction_in_funnel"] else np.zeros((0, len(config.members)))
    )
    for b, member in enumerate(config.members):
        pos = np.asarray(state.position[b], float)
        active = np.asarray(state.active[b])
        metrics = heap_metrics(pos, particles.radius, masses, active, geometry)
        rest, ke_ratio = at_rest(
            np.asarray(state.velocity[b], float),
            np.asarray(state.angular_velocity[b], float),
            masses,
            particles.radius,
            active,
            config.rest_threshold,
        )
        f_b = fractions[:, b].tolist() if len(fractions) else []
        arched = bool(_arched(record["time_s"], fractions[:, b : b + 1], masses)[0]) if len(fractions) else False
        values = dict((run.material or resolve_material(config)).best_fit)
        values.update(member.get("params") or {})
        members.append(
            {
                "label": member.get("label", f"member{b}"),
                "seed": int(member.get("seed", 0)),
                "params": values,
                "effects": member_effects(config, member),
                "aor_formula_deg": metrics["aor_formula_deg"],
                "aor_image_deg": metrics["aor_image_deg"],
                "aor_image_std_deg": metrics["aor_image_std_deg"],
                "heap_height_m": metrics["heap_height_m"],
                "bulk_density_kg_m3": metrics["bulk_density_kg_m3"],
                "discharge_time_s": _discharge_time(record["time_s"], f_b),
                "fraction_left_in_funnel": f_b[-1] if f_b else 1.0,
                "arched": arched,
                "n_particles": particles.n,
                "n_on_pad": metrics["n_on_pad"],
                "n_lost": int(particles.n - active.sum()),
                "mass_on_pad_kg": metrics["mass_on_pad_kg"],
                "at_rest": bool(rest),
                "kinetic_energy_ratio": float(ke_ratio),
                "profile_r_m": metrics["profile_r_m"],
                "profile_h_m": metrics["profile_h_m"],
                "aor_image_flanks_deg": metrics.get("aor_image_flanks_deg"),
            }
        )
        on_pad = on_pad_mask(pos, particles.radius, active, geometry)
        name = "heap.png" if b == 0 else f"heap_{b}.png"
        title = f"{config.material} {members[-1]['label']} seed {members[-1]['seed']}"
        plot_heap(out / name, pos, particles.radius, on_pad, metrics, geometry, title=title)
        if b == 0:
            plot_profile(out / "profile.png", metrics, geometry, title=title)
    if record["time_s"]:
        plot_discharge(
            out / "discharge.png",
            record["time_s"],
            fractions,
            _recorded_ke_ratio(record, masses, particles.radius),
            [f"{m['label']} seed {m['seed']}" for m in members],
            discharged_fraction=DISCHARGED_FRACTION,
            rest_threshold=config.rest_threshold,
            title=f"{config.material}: discharge and kinetic energy",
        )
    steps = int(done)
    simulated = max(0, steps - n_settle) * sim.model.dt
    info = provenance()
    return {
        "complete": complete,
        "material": config.material,
        "members": members,
        "wall_time_s": wall,
        "steps": steps,
        "settle_steps": n_settle,
        "simulated_time_s": simulated,
        "stopped_at_rest": bool(complete and config.stop_at_rest and simulated < config.duration_s - sim.model.dt),
        "dt_s": sim.model.dt,
        "particle_steps_per_s": steps * particles.n * len(config.members) / max(wall, 1e-9),
        "versions": info["versions"],
        "devices": info["devices"],
        "particles": particles.describe(),
        "geometry": dataclasses.asdict(geometry),
        "config": {k: v for k, v in dataclasses.asdict(config).items() if k not in ("geometry",)},
        "contact_law": dataclasses.asdict(sim.model.law),
        "warnings": run.warnings,
        "record": record,
        "n_neighbor_capacity": int(state.nbrs.idx.shape[-1]),
    }


def _progress(total, initial, enabled, desc):
    from jaxdem.io.progress import progress_bar

    return progress_bar(
        total=total,
        initial=initial,
        enabled=enabled,
        desc=desc,
        unit="step",
        unit_scale=True,
        smoothing=0.05,
    )
