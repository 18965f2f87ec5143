"""Traced, calibratable parameters as one pytree.

Contract: every number a user may calibrate or batch over lives in :class:`Params`
as a JAX array (SI units). Shapes, for one parameter set, with ``T`` particle
types and ``W`` wall materials::

    particles.shear_modulus  [T]   Pa        particles.poisson [T]   particles.density [T] kg/m^3
    walls.shear_modulus      [W]   Pa        walls.poisson     [W]
    pp.<field>               [T, T]          particle-particle interaction (symmetric)
    pw.<field>               [T, W]          particle-wall interaction
    effects[name]            []    strength of a pluggable effect (0 switches it off)

A batch of ``B`` parameter sets has one extra leading axis of length ``B`` on
every leaf; :func:`batch_size` reads it and :func:`broadcast_batch` makes it.
Static choices (which laws, capacities, time step) are *not* here: they live in
:class:`jaxdem.model.Model`. :func:`validate` checks physical ranges on the host
and raises :class:`~jaxdem.errors.ParameterError` naming the parameter and value.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ParameterError


def _pytree_dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])


@_pytree_dataclass
class MaterialParams:
    """Bulk properties of each particle type (EDEM inputs: ν, G, ρ)."""

    shear_modulus: jax.Array
    poisson: jax.Array
    density: jax.Array


@_pytree_dataclass
class WallMaterialParams:
    """Bulk properties of each wall material (walls are rigid in motion, elastic in contact)."""

    shear_modulus: jax.Array
    poisson: jax.Array


@_pytree_dataclass
class InteractionParams:
    """Pair properties: restitution e, static friction μ_s, rolling friction μ_r,
    JKR surface energy γ (EDEM convention, see :mod:`jaxdem.contact.jkr`) and the
    viscous damping ratio η_r of the EPSD rolling model (unused by other models)."""

    restitution: jax.Array
    static_friction: jax.Array
    rolling_friction: jax.Array
    surface_energy: jax.Array
    rolling_damping: jax.Array


INTERACTION_FIELDS = tuple(f.name for f in dataclasses.fields(InteractionParams))
MATERIAL_FIELDS = tuple(f.name for f in dataclasses.fields(MaterialParams))


@_pytree_dataclass
class Params:
    particles: MaterialParams
    walls: WallMaterialParams
    pp: InteractionParams
    pw: InteractionParams
    effects: dict

    @property
    def n_types(self) -> int:
        return self.particles.density.shape[-1]

    @property
    def n_wall_materials(self) -> int:
        return self.walls.poisson.shape[-1]

    def astype(self, dtype) -> Params:
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)


# Physical ranges checked by `validate`: (low, high, low_inclusive, high_inclusive)
_RANGES = {
    "shear_modulus": (0.0, np.inf, False, False),
    "poisson": (-1.0, 0.5, False, False),
    "density": (0.0, np.inf, False, False),
    "restitution": (0.0, 1.0, False, True),
    "static_friction": (0.0, np.inf, True, False),
    "rolling_friction": (0.0, np.inf, True, False),
    "surface_energy": (0.0, np.inf, True, False),
    "rolling_damping": (0.0, np.inf, True, False),
}


def check_range(name: str, value) -> None:
    """Raise ParameterError if any entry of ``value`` lies outside the range of ``name``."""
    base = name.rsplit(".", 1)[-1]
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        bad = arr[~np.isfinite(arr)].ravel()[0]
        raise ParameterError(f"parameter '{name}' is not finite: {bad}")
    if base not in _RANGES:
        return
    lo, hi, lo_inc, hi_inc = _RANGES[base]
    too_low = arr < lo if lo_inc else arr <= lo
    too_high = arr > hi if hi_inc else arr >= hi
    bad_mask = too_low | too_high
    if np.any(bad_mask):
        bad = arr[bad_mask].ravel()[0]
        lb = "[" if lo_inc else "("
        rb = "]" if hi_inc else ")"
        raise ParameterError(f"parameter '{name}' = {bad:g} is outside its physical range {lb}{lo:g}, {hi:g}{rb}")


def validate(params: Params) -> None:
    """Check ranges, symmetry and shapes of a parameter set or batch (host side)."""
    T, W = params.n_types, params.n_wall_materials
    batch = params.particles.density.shape[:-1]
    for group, width in (("particles", (T,)), ("walls", (W,)), ("pp", (T, T)), ("pw", (T, W))):
        obj = getattr(params, group)
        for f in dataclasses.fields(obj):
            value = np.asarray(getattr(obj, f.name))
            expected = batch + width
            if value.shape != expected:
                raise ParameterError(
                    f"parameter '{group}.{f.name}' has shape {value.shape}, expected {expected} "
                    f"(batch {batch}, {T} particle types, {W} wall materials)"
                )
            check_range(f"{group}.{f.name}", value)
            if group == "pp" and not np.allclose(value, np.swapaxes(value, -1, -2)):
                raise ParameterError(f"parameter 'pp.{f.name}' must be symmetric in the two particle types")
    for path, value in jax.tree_util.tree_leaves_with_path(params.effects):
        name = "effects" + jax.tree_util.keystr(path)
        value = np.asarray(value)
        if value.shape[: len(batch)] != batch:
            raise ParameterError(f"effect parameter '{name}' has shape {value.shape}, expected batch {batch}")
        if not np.all(np.isfinite(value)):
            raise ParameterError(f"effect parameter '{name}' is not finite: {value.ravel()[0]}")


def batch_size(params: Params) -> int | None:
    """Length of the leading batch axis, or None for a single parameter set."""
    shape = params.particles.density.shape
    return None if len(shape) == 1 else int(shape[0])


def broadcast_batch(params: Params, size: int) -> Params:
    """Give every leaf a leading batch axis of ``size`` (copies an unbatched set)."""
    if batch_size(params) is not None:
        if batch_size(params) != size:
            raise ParameterError(f"parameter batch has {batch_size(params)} members, expected {size}")
        return params
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (size,) + jnp.shape(x)), params)


def stack(param_sets: Sequence[Params]) -> Params:
    """Stack unbatched parameter sets into one batch (all must have the same structure)."""
    if not param_sets:
        raise ParameterError("cannot stack an empty list of parameter sets")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *param_sets)


def member(params: Params, index: int) -> Params:
    """One member of a batch."""
    return jax.tree_util.tree_map(lambda x: x[index], params)


def _pair_table(values, n: int, m: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 0:
        return np.full((n, m), float(arr))
    if arr.shape != (n, m):
        raise ParameterError(f"'{name}' must be a scalar or a {n}x{m} table, got shape {arr.shape}")
    return arr


def _effect_params(name: str, value, arr) -> dict:
    """``{param: value}`` as given, or a bare number as the effect's strength (its first parameter)."""
    from .effects import get_effect  # effects import params' users; keep the import local

    effect = get_effect(name)
    given = dict(value) if isinstance(value, Mapping) else {effect.strength: value}
    unknown = set(given) - set(effect.parameters)
    if unknown:
        raise ParameterError(f"effect '{name}' has no parameter(s) {sorted(unknown)}; it has {list(effect.parameters)}")
    return {k: arr(x) for k, x in given.items()}


def make_params(
    *,
    shear_modulus,
    poisson,
    density,
    restitution,
    static_friction,
    rolling_friction=0.0,
    surface_energy=0.0,
    rolling_damping=0.3,
    wall_shear_modulus=(7.0e10,),
    wall_poisson=(0.3,),
    wall_restitution=None,
    wall_static_friction=None,
    wall_rolling_friction=None,
    wall_surface_energy=0.0,
    wall_rolling_damping=None,
    effects: Mapping[str, Mapping[str, float]] | None = None,
    dtype=jnp.float64,
) -> Params:
    """Build and validate one parameter set (SI units).

    Per-type values are sequences of length T (or scalars for one type); pair
    values are scalars (same for all pairs) or T x T tables; wall pair values are
    scalars or T x W tables and default to the particle-particle value of the
    type with itself. ``effects`` maps an effect name to its parameters, e.g.
    ``{"air_drag": {"drag_coefficient": 0.47}}`` (missing ones take the
    effect's defaults).
    """
    G = np.atleast_1d(np.asarray(shear_modulus, float))
    T = G.shape[0]
    nu = np.broadcast_to(np.atleast_1d(np.asarray(poisson, float)), (T,))
    rho = np.broadcast_to(np.atleast_1d(np.asarray(density, float)), (T,))
    Gw = np.atleast_1d(np.asarray(wall_shear_modulus, float))
    W = Gw.shape[0]
    nuw = np.broadcast_to(np.atleast_1d(np.asarray(wall_poisson, float)), (W,))

    pp_values = dict(
        restitution=restitution,
        static_friction=static_friction,
        rolling_friction=rolling_friction,
        surface_energy=surface_energy,
        rolling_damping=rolling_damping,
    )
    pp = {k: _pair_table(v, T, T, k) for k, v in pp_values.items()}
    wall_values = dict(
        restitution=wall_restitution,
        static_friction=wall_static_friction,
        rolling_friction=wall_rolling_friction,
        surface_energy=wall_surface_energy,
        rolling_damping=wall_rolling_damping,
    )
    pw = {}
    for k, v in wall_values.items():
        if v is None:  # default: the type's own value against itself
            pw[k] = np.repeat(np.diag(pp[k])[:, None], W, axis=1)
        else:
            pw[k] = _pair_table(v, T, W, "wall_" + k)

    def arr(x):
        return jnp.asarray(np.array(x), dtype)

    params = Params(
        particles=MaterialParams(arr(G), arr(nu), arr(rho)),
        walls=WallMaterialParams(arr(Gw), arr(nuw)),
        pp=InteractionParams(**{k: arr(v) for k, v in pp.items()}),
        pw=InteractionParams(**{k: arr(v) for k, v in pw.items()}),
        effects={name: _effect_params(name, v, arr) for name, v in (effects or {}).items()},
    )
    validate(params)
    return params
