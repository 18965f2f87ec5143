"""The simulated batch of one task and the differentiable map from calibrated values to engine parameters.

Contract: :func:`build_scene` turns a :class:`~calibrate.problem.Problem`, one
of its tasks and the fill seeds into a :class:`Scene`: a prepared funnel
experiment (:func:`jaxdem.funnel.experiment.prepare`) for ``B = n_points x
n_seeds`` members, member ``b = point * n_seeds + seed_index``. The time step
and the cohesion reach are chosen once for the stiffest and stickiest corner
of the bounds, so every iterate the optimiser can reach is valid with the same
static model (one compilation for the whole job).

:meth:`Scene.params` is the differentiable map ``theta [B, P] -> Params``: the
task's base values with the calibrated ones put in, the model's effects applied
through the catalog (their arithmetic works on traced arrays), written into
the ``pp`` tables (particle-particle values), ``pw`` (``wall_*``), the per-type
bulk tables (G, ν) and ``Params.effects`` (engine effects such as air drag).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxdem.funnel.experiment import AorConfig, PreparedRun, prepare
from jaxdem.funnel.geometry import FunnelGeometry
from jaxdem.params import Params

from .config import CalibrationConfig

_PP = ("restitution", "static_friction", "rolling_friction", "surface_energy")
_WALL = ("wall_restitution", "wall_static_friction", "wall_rolling_friction", "wall_surface_energy")
_BULK = ("shear_modulus", "poisson")


def scene_geometry(config: CalibrationConfig, full: bool = False) -> tuple[FunnelGeometry, int | None, float]:
    """Geometry, particle count (None: the paper's) and duration of the optimised or the full scene."""
    if full:
        return FunnelGeometry(), None, 6.0
    s = config.scene
    geometry = FunnelGeometry.from_mm(
        s.outlet_diameter_mm, s.outlet_height_mm, s.pad_diameter_mm, s.cone_angle_deg, s.top_diameter_mm
    )
    return geometry, s.particles, s.duration_s


def _split(names, values):
    params = {n: v for n, v in zip(names, values, strict=True) if not n.startswith("effects.")}
    strengths = {n[len("effects.") :]: v for n, v in zip(names, values, strict=True) if n.startswith("effects.")}
    return params, strengths


def member_values(task, names, theta_row) -> tuple[dict, dict]:
    """Host-side (params SI dict, engine effects dict) of one member with calibrated values ``theta_row``."""
    from jaxdem.study.catalog import apply_all

    params, strengths = _split(names, [float(x) for x in theta_row])
    values = {**task.base_values, **params}
    applied = apply_all(values, {**task.base_strengths, **strengths}, task.options)
    return applied.params, applied.effects


@dataclasses.dataclass
class Scene:
    problem: object
    task: object
    aor: AorConfig
    run: PreparedRun
    n_points: int
    seeds: tuple
    base: Params = None

    @property
    def sim(self):
        return self.run.sim

    @property
    def batch(self) -> int:
        return self.n_points * len(self.seeds)

    @property
    def n_particles(self) -> int:
        return self.run.particles.n

    @property
    def names(self):
        return self.problem.space.names

    def params(self, theta) -> Params:
        """Engine parameters of the batch for ``theta`` [B, P] (SI; differentiable)."""
        from jaxdem.study.catalog import apply_all

        theta = jnp.asarray(theta)
        B = theta.shape[0]
        given, strengths = _split(self.names, [theta[:, k] for k in range(theta.shape[1])])
        values = {k: jnp.full((B,), float(v)) for k, v in self.task.base_values.items()}
        values.update(given)
        applied = apply_all(values, {**self.task.base_strengths, **strengths}, self.task.options)
        return write_values(self.base, applied.params, applied.effects)


def write_values(base: Params, values: dict, effects: dict) -> Params:
    """Put per-member values (arrays [B]) into the leaves of ``base`` (batched)."""
    pp = {f.name: getattr(base.pp, f.name) for f in dataclasses.fields(base.pp)}
    pw = {f.name: getattr(base.pw, f.name) for f in dataclasses.fields(base.pw)}
    bulk = {f.name: getattr(base.particles, f.name) for f in dataclasses.fields(base.particles)}

    def put(table, key, v, extra_axes):
        v = jnp.asarray(v, table[key].dtype).reshape((-1,) + (1,) * extra_axes)
        table[key] = jnp.broadcast_to(v, table[key].shape)

    for key in _PP:
        if key in values:
            put(pp, key, values[key], 2)
    for key in _WALL:
        if key in values:
            put(pw, key[len("wall_") :], values[key], 2)
    for key in _BULK:
        if key in values:
            put(bulk, key, values[key], 1)
    fx = {name: dict(p) for name, p in base.effects.items()}
    for name, group in effects.items():
        if name not in fx:
            raise KeyError(f"engine effect '{name}' is not compiled into this scene (add it to the model)")
        for key, v in group.items():
            old = fx[name][key]
            fx[name][key] = jnp.broadcast_to(jnp.asarray(v, old.dtype), old.shape)
    return dataclasses.replace(
        base,
        pp=type(base.pp)(**pp),
        pw=type(base.pw)(**pw),
        particles=type(base.particles)(**bulk),
        effects=fx,
    )


def _corner(problem, task) -> np.ndarray:
    """Values that give the smallest Rayleigh step and the longest cohesion reach within the bounds."""
    space = problem.space
    stiff = ("shear_modulus", "poisson", "surface_energy", "wall_surface_energy", "effects.cohesion")
    mid = 0.5 * (np.asarray(space.lower) + np.asarray(space.upper))
    return np.array([hi if n in stiff else m for n, hi, m in zip(space.names, space.upper, mid, strict=True)])


def build_scene(problem, task, n_points: int, seeds) -> Scene:
    seeds = tuple(int(s) for s in seeds)
    params, effects = member_values(task, problem.space.names, _corner(problem, task))
    members = [
        {"label": f"p{p}s{s}", "params": params, "effects": effects, "seed": s} for p in range(n_points) for s in seeds
    ]
    aor = dataclasses.replace(task.aor, members=members)
    scene = Scene(problem, task, aor, prepare(aor), n_points, seeds)
    scene.base = scene.run.params  # the corner's values; every calibrated leaf is overwritten per call
    return scene


def member_theta(theta_points: np.ndarray, n_seeds: int) -> np.ndarray:
    """Repeat each point's values for its seeds: [n_points, P] -> [n_points * n_seeds, P]."""
    return np.repeat(np.asarray(theta_points, float), n_seeds, axis=0)
