"""The effect catalog: candidate physical effects, each ONE strength that is off at 0 and smooth there.

Contract: :data:`CATALOG` maps a name to a :class:`CatalogEntry`;
:func:`get_entry` also turns any engine plug-in registered with
:func:`jaxdem.effects.register_effect` into an entry (its strength is the
plug-in's first parameter), so a user's own effect is a candidate like the
built-in ones. ``entry.apply(base, s)`` maps a member's base parameters (SI
dict with the keys of ``MaterialPreset.best_fit`` and the ``wall_*`` values)
and a strength ``s`` to an :class:`Applied`: the member's parameters, its
engine-effect values (for ``AorConfig`` members' ``"effects"``) and an offset
of the relative radius spread (a static particle-set change).
``apply(base, 0)`` returns ``base`` unchanged, no force and no offset.

Strengths are *offsets from the base* so that 0 always means "the model
without this effect" -- also when the base already has some of it (the
presets' rolling friction is 0.12, not 0):

==================  =======================================  =========================================
name                strength s                               what changes
==================  =======================================  =========================================
rolling_friction    μ_r − μ_r,base (= μ_r when the base is   pp.rolling_friction = μ_r,base + s
                    0)
cohesion            √γ − √γ_base (= √γ when the base is 0)   pp.surface_energy γ = (√γ_base + s)²
air_drag            drag coefficient C_d                     effects.air_drag.drag_coefficient = s
wall_friction       μ_wall − μ_wall,base                     pw.static_friction = μ_wall,base + s
size_spread         added relative radius half-spread        radius_spread = spread_base + s (static)
<plug-in>           its first parameter                      effects.<name>.<first parameter> = s
==================  =======================================  =========================================

Why these forms: the JKR force contains −4√(πγE*)a^1.5, whose derivative in γ
is infinite at γ = 0; in s = √γ it is linear, so d(observable)/ds at s = 0
exists and is not zero (γ_base + s² would be smooth but have zero slope).
``wall_friction`` at 0 is the base's wall friction (the paper's steel, 0.6), not
the particle friction: "off" must reproduce the base; to test "the wall grips
like the particles", set ``wall_static_friction`` equal to ``static_friction``
in the model's [parameters]. ``size_spread`` keeps each particle's random
number u_i ∈ [−1, 1] (seeded) and the particle count, and rescales all radii by
one factor so that the sample mass stays exact: r_i = c(s) r̄ (1 + (s₀ + s) u_i).

``traced`` says whether the strength enters the traced ``Params`` (so that
``jax.grad`` can differentiate an observable with respect to it; the
``apply`` arithmetic works on JAX arrays too) or is static (``size_spread``
changes the radii, which are static arrays: finite differences, one run per
value). ``target`` names the changed leaf. ``check(base, s)`` raises
:class:`~jaxdem.errors.ParameterError` for a strength that leaves the valid
domain (a negative friction, √γ_base + s < 0).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from ..errors import ParameterError


@dataclasses.dataclass(frozen=True)
class Applied:
    params: dict  # SI member parameters (base with this effect's change)
    effects: dict  # {engine effect name: {parameter: value}}
    radius_spread_offset: float = 0.0  # added to the experiment's relative radius spread (static)


@dataclasses.dataclass(frozen=True)
class CatalogEntry:
    name: str
    strength: str  # what s is, in words (with unit)
    definition: str  # how s enters, as a formula
    traced: bool
    target: str  # the Params leaf (traced) or the static quantity it changes
    engine_effect: str | None  # the engine effect that must be enabled for it (config-wide), if any
    fn: Callable = dataclasses.field(repr=False)  # (base dict, s) -> Applied
    lower: Callable | None = dataclasses.field(default=None, repr=False)  # base -> smallest valid s

    def check(self, base: dict, strength: float) -> None:
        if self.lower is not None:
            lo = self.lower(base)
            if float(strength) < lo - 1e-12:
                raise ParameterError(
                    f"effect '{self.name}': strength {float(strength):g} is below {lo:g}, where "
                    f"{self.definition} leaves its valid range"
                )

    def apply(self, base: dict, strength) -> Applied:
        """The member's parameters with this effect at ``strength`` (validated when it is a number)."""
        if isinstance(strength, (int, float)):
            self.check(base, strength)
        return self.fn(dict(base), strength)


def _param_offset(key: str):
    def fn(base, s):
        base[key] = base[key] + s
        return Applied(base, {})

    return fn


def _cohesion(base, s):
    base["surface_energy"] = (base["surface_energy"] ** 0.5 + s) ** 2
    return Applied(base, {})


def _air_drag(base, s):
    return Applied(base, {"air_drag": {"drag_coefficient": s}})


def _size_spread(base, s):
    return Applied(base, {}, s)


CATALOG: dict[str, CatalogEntry] = {
    e.name: e
    for e in (
        CatalogEntry(
            "rolling_friction",
            "added rolling friction coefficient (1)",
            "μ_r = μ_r,base + s",
            True,
            "pp.rolling_friction",
            None,
            _param_offset("rolling_friction"),
            lambda b: -b["rolling_friction"],
        ),
        CatalogEntry(
            "cohesion",
            "added square root of the JKR surface energy (√(J/m²))",
            "γ = (√γ_base + s)²",
            True,
            "pp.surface_energy",
            None,
            _cohesion,
            lambda b: -(b["surface_energy"] ** 0.5),
        ),
        CatalogEntry(
            "air_drag",
            "drag coefficient C_d (1)",
            "F = −½ ρ_air C_d π R² |v| v, C_d = s",
            True,
            "effects.air_drag.drag_coefficient",
            "air_drag",
            _air_drag,
            lambda b: 0.0,
        ),
        CatalogEntry(
            "wall_friction",
            "particle-wall static friction minus the base's (1)",
            "μ_wall = μ_wall,base + s",
            True,
            "pw.static_friction",
            None,
            _param_offset("wall_static_friction"),
            lambda b: -b["wall_static_friction"],
        ),
        CatalogEntry(
            "size_spread",
            "added relative radius half-spread (1)",
            "r_i = c r̄ (1 + (s₀ + s) u_i), c keeping the sample mass",
            False,
            "particles.radius_spread (static radii)",
            None,
            _size_spread,
            None,  # s₀ + s ∈ [0, 1) is checked with the experiment (s₀ is the experiment's)
        ),
    )
}


def plugin_entry(name: str) -> CatalogEntry:
    """An entry for an engine effect registered with ``register_effect`` (strength = its first parameter)."""
    from ..effects import get_effect

    effect = get_effect(name)  # KeyError for an unknown name
    param = effect.strength

    def fn(base, s):
        return Applied(base, {name: {param: s}})

    return CatalogEntry(
        name,
        f"'{param}' of the '{name}' plug-in ({effect.kind} effect)",
        f"{param} = s",
        True,
        f"effects.{name}.{param}",
        name,
        fn,
    )


def get_entry(name: str) -> CatalogEntry:
    """The catalog entry ``name``: built-in, else a registered engine plug-in."""
    if name in CATALOG:
        return CATALOG[name]
    try:
        return plugin_entry(name)
    except KeyError:
        raise KeyError(f"unknown effect '{name}'; the catalog has {', '.join(available())}") from None


def available() -> list:
    """Built-in entries, then every registered engine plug-in not already covered by one."""
    from ..effects import REGISTRY

    return list(CATALOG) + [n for n in REGISTRY if n not in CATALOG]


def apply_all(base: dict, strengths: dict, options: dict | None = None) -> Applied:
    """Apply several effects in turn (each entry changes different quantities, so the order does not matter).

    ``strengths``: {catalog name: s}; ``options``: {catalog name: {other engine-effect parameter: value}}
    (e.g. ``air_density`` of ``air_drag``), merged into that effect's engine values.
    """
    params, effects, offset = dict(base), {}, 0.0
    for name, s in strengths.items():
        entry = get_entry(name)
        out = entry.apply(params, s)
        params = out.params
        offset = offset + out.radius_spread_offset
        for engine, values in out.effects.items():
            effects[engine] = {**(options or {}).get(name, {}), **effects.get(engine, {}), **values}
    return Applied(params, effects, offset)
