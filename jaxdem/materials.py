"""Material presets of the seed paper and the derivation of particles from bulk data.

Contract: :func:`preset` returns a :class:`MaterialPreset` for ``sawdust``,
``tree_leaves`` or ``mixture`` built from ``jaxdem/data/seed_facts.toml`` (the
paper's numbers as data): the best-fit parameter set (F5, A7, H9), its Table 1
ranges, the particle count used in EDEM and the bulk density.
:func:`particle_set` turns a preset into N radii, types and a particle density.

**What the paper does not give** (particle density, size distribution, shape),
and how it is derived here, transparently and overridable:

* particle density ρ_p = ρ_bulk / φ with an assumed bulk packing fraction
  φ = 0.60 (random loose-to-poured packing of spheres; ``packing_fraction``);
* radii uniform in [r̄(1-s), r̄(1+s)] with relative half-spread s = 0.10
  (``radius_spread``), then scaled so that the N particles weigh exactly the
  sample mass (100 g) -- which fixes the mean radius from the paper's N;
* the mixture (70:30 by mass) has two types, each with its own particle
  density; the two pure materials' radius ratio is kept and the common scale
  is chosen so that the total count is the paper's 2289;
* spheres stand in for the real fibrous/flaky particles: rolling friction is
  the usual proxy for shape (the paper does the same in EDEM).

Particle–wall (steel) values are the paper's: G = 70 GPa, ν = 0.3, e = 0.8,
μ_s = 0.6, μ_r = 0.1; the particle–wall JKR energy is not given and is 0 here.
"""

from __future__ import annotations

import dataclasses
import tomllib
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import ParameterError
from .params import Params, make_params

DATA = Path(__file__).parent / "data" / "seed_facts.toml"
MATERIALS = ("sawdust", "tree_leaves", "mixture")
CALIBRATABLE = ("poisson", "shear_modulus", "restitution", "static_friction", "rolling_friction", "surface_energy")
DEFAULT_PACKING_FRACTION = 0.60
DEFAULT_RADIUS_SPREAD = 0.10


@lru_cache(maxsize=1)
def seed_facts() -> dict:
    with open(DATA, "rb") as f:
        return tomllib.load(f)


@dataclasses.dataclass(frozen=True)
class MaterialPreset:
    name: str
    best_fit: dict  # SI keys: poisson, shear_modulus, restitution, static_friction, rolling_friction, surface_energy
    ranges: dict  # SI keys -> (low, high), the paper's Table 1
    particle_count: int
    bulk_density: float  # kg/m^3
    sample_mass: float  # kg
    components: tuple  # ((type name, mass fraction, bulk density kg/m^3), ...)
    wall: dict  # particle-wall values (steel)
    measured: dict  # aor_image_mean_deg, aor_image_std_deg, aor_formula_mean_deg, aor_formula_std_deg


def _si_params(d: dict) -> dict:
    out = {}
    for key in CALIBRATABLE:
        source = {"shear_modulus": "shear_modulus_MPa", "surface_energy": "jkr_surface_energy_J_m2"}.get(key, key)
        value = d[source]
        factor = 1e6 if source.endswith("_MPa") else 1.0
        out[key] = tuple(float(v) * factor for v in value) if isinstance(value, list) else float(value) * factor
    return out


def preset(name: str) -> MaterialPreset:
    facts = seed_facts()
    if name not in MATERIALS:
        raise ParameterError(f"unknown material '{name}'; presets are {', '.join(MATERIALS)}")
    m = facts["materials"][name]
    wall = facts["wall"]
    if name == "mixture":
        sd, tl = facts["materials"]["sawdust"], facts["materials"]["tree_leaves"]
        components = (("sawdust", 0.7, sd["bulk_density_kg_m3"]), ("tree_leaves", 0.3, tl["bulk_density_kg_m3"]))
    else:
        components = ((name, 1.0, m["bulk_density_kg_m3"]),)
    return MaterialPreset(
        name=name,
        best_fit=_si_params(facts["best_fit"][name]),
        ranges=_si_params(facts["ranges"][name]),
        particle_count=int(m["sim_particle_count"]),
        bulk_density=float(m["bulk_density_kg_m3"]),
        sample_mass=float(facts["experiment"]["sample_mass_g"]) * 1e-3,
        components=components,
        wall=dict(
            shear_modulus=float(wall["shear_modulus_Pa"]),
            poisson=float(wall["poisson"]),
            restitution=float(wall["restitution"]),
            static_friction=float(wall["static_friction"]),
            rolling_friction=float(wall["rolling_friction"]),
            surface_energy=0.0,
        ),
        measured={k: float(m[k]) for k in m if k.startswith("aor_")},
    )


@dataclasses.dataclass(frozen=True)
class ParticleSet:
    radius: np.ndarray  # [N] m
    type_id: np.ndarray  # [N]
    type_names: tuple
    density: tuple  # particle density per type, kg/m^3
    packing_fraction: float
    radius_spread: float
    sample_mass: float

    @property
    def n(self) -> int:
        return int(self.radius.shape[0])

    def mass(self) -> np.ndarray:
        rho = np.asarray(self.density)[self.type_id]
        return rho * 4.0 / 3.0 * np.pi * self.radius**3

    def describe(self) -> dict:
        return dict(
            n_particles=self.n,
            type_names=list(self.type_names),
            particle_density_kg_m3=list(self.density),
            packing_fraction=self.packing_fraction,
            radius_spread=self.radius_spread,
            mean_radius_m=float(self.radius.mean()),
            min_radius_m=float(self.radius.min()),
            max_radius_m=float(self.radius.max()),
            sample_mass_kg=float(self.mass().sum()),
        )


def particle_set(
    components,
    sample_mass: float,
    n_particles: int,
    *,
    packing_fraction: float = DEFAULT_PACKING_FRACTION,
    radius_spread: float = DEFAULT_RADIUS_SPREAD,
    size_ratio: dict | None = None,
    particle_density: dict | None = None,
    seed: int = 0,
) -> ParticleSet:
    """N spheres whose total mass is ``sample_mass`` (see module docstring).

    ``components``: ((name, mass fraction, bulk density), ...). ``size_ratio``
    gives relative mean radii per component (default: the pure-material radii
    that N particles of each alone would have, i.e. r ∝ (1/ρ_p)^(1/3) at equal
    count); ``particle_density`` overrides ρ_p per component.
    """
    if not 0 < packing_fraction < 0.75:
        raise ParameterError(f"packing_fraction = {packing_fraction} must be in (0, 0.75)")
    if not 0 <= radius_spread < 1:
        raise ParameterError(f"radius_spread = {radius_spread} must be in [0, 1)")
    if n_particles < len(components):
        raise ParameterError(f"need at least one particle per component, got n_particles = {n_particles}")
    if sample_mass <= 0:
        raise ParameterError(f"sample mass must be positive, got {sample_mass}")
    names = tuple(c[0] for c in components)
    fractions = np.array([c[1] for c in components], float)
    if np.any(fractions <= 0) or not np.isclose(fractions.sum(), 1.0):
        raise ParameterError(f"mass fractions must be positive and sum to 1, got {fractions.tolist()}")
    rho = np.array([(particle_density or {}).get(c[0], c[2] / packing_fraction) for c in components], float)
    default_ratio = rho ** (-1.0 / 3.0)
    ratio = np.array([(size_ratio or {}).get(n, r) for n, r in zip(names, default_ratio, strict=True)], float)
    rng = np.random.default_rng(seed)
    # unit-scale sample: counts split by mass, E[r^3] of the uniform spread included
    third_moment = 1 + radius_spread**2  # E[(1+s u)^3] for u ~ U(-1, 1): 1 + s² (odd terms vanish)
    per_particle = rho * ratio**3 * third_moment  # mass per particle at unit scale (x 4/3 π)
    count_weight = fractions / per_particle
    counts = np.floor(n_particles * count_weight / count_weight.sum()).astype(int)
    counts[np.argmax(fractions)] += n_particles - counts.sum()
    type_id = np.repeat(np.arange(len(components)), counts)
    unit = ratio[type_id] * (1 + radius_spread * rng.uniform(-1, 1, n_particles))
    # exact sample mass: scale all radii by one factor
    mass_unit = (rho[type_id] * 4.0 / 3.0 * np.pi * unit**3).sum()
    scale = (sample_mass / mass_unit) ** (1.0 / 3.0)
    order = rng.permutation(n_particles)
    return ParticleSet(
        radius=(unit * scale)[order],
        type_id=type_id[order].astype(np.int32),
        type_names=names,
        density=tuple(float(x) for x in rho),
        packing_fraction=packing_fraction,
        radius_spread=radius_spread,
        sample_mass=sample_mass,
    )


def material_params(
    p: MaterialPreset, particles: ParticleSet, values: dict | None = None, dtype=None, effects: dict | None = None
) -> Params:
    """Params for a preset: the best-fit set, overridden by ``values`` (SI keys).

    One set of particle-particle values is applied to all pair types (the paper
    calibrates the mixture as one set); per-type bulk values are shared too,
    except the particle density, which comes from the particle set.
    """
    v = dict(p.best_fit)
    for key, value in (values or {}).items():
        if key not in v and key not in (
            "wall_static_friction",
            "wall_rolling_friction",
            "wall_restitution",
            "wall_surface_energy",
        ):
            raise ParameterError(f"unknown parameter '{key}'; known: {sorted(v)} and wall_* variants")
        v[key] = value
    T = len(particles.type_names)
    kwargs = {} if dtype is None else {"dtype": dtype}
    return make_params(
        shear_modulus=[v["shear_modulus"]] * T,
        poisson=[v["poisson"]] * T,
        density=list(particles.density),
        restitution=v["restitution"],
        static_friction=v["static_friction"],
        rolling_friction=v["rolling_friction"],
        surface_energy=v["surface_energy"],
        wall_shear_modulus=(p.wall["shear_modulus"],),
        wall_poisson=(p.wall["poisson"],),
        wall_restitution=v.get("wall_restitution", p.wall["restitution"]),
        wall_static_friction=v.get("wall_static_friction", p.wall["static_friction"]),
        wall_rolling_friction=v.get("wall_rolling_friction", p.wall["rolling_friction"]),
        wall_surface_energy=v.get("wall_surface_energy", p.wall["surface_energy"]),
        effects=effects,
        **kwargs,
    )
