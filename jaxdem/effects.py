"""Pluggable effects: extra force/torque terms with a strength that switches them off at 0.

Contract: an effect is one function plus one registration::

    @register_effect("air_drag", kind="body", parameters={"drag_coefficient": 0.0, "air_density": 1.2})
    def air_drag(ctx, p):
        speed = safe_norm(ctx.velocity, keepdims=True)
        area = jnp.pi * ctx.radius[:, None] ** 2
        return -0.5 * p["air_density"] * p["drag_coefficient"] * area * speed * ctx.velocity, None

* ``kind="body"``: ``fn(ctx: BodyContext, params) -> (force [N,3], torque [N,3] or None)``,
  acting on each particle alone (drag, buoyancy, a field force).
* ``kind="pair"``: ``fn(geometry, constants, normal_result, params) -> (force [3], torque [3])``
  for ONE pair, vmapped with the built-in laws (a user's own cohesion law), with
  the geometry written from body i; also called for particle-wall contacts.
  ``geometry.in_range`` says whether the slot holds a partner; the result is
  masked by it. A particle pair is evaluated once (:mod:`jaxdem.forces`): the
  force on j is minus the force on i, and the torque on j minus the torque on i
  (right for central forces and couples); an effect whose torque is neither
  returns a third value, the torque on j.

``params`` is the effect's entry of ``Params.effects``: a dict of traced arrays
named by ``parameters`` (their defaults fill missing entries). The first
parameter is the strength; an effect must give exactly zero force when it is 0
and be smooth there (so that the gradient with respect to it at 0 exists --
what ``jaxdem diagnose`` uses). Effects are batched and differentiable like
everything else because they are plain JAX functions of traced inputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .safe_math import safe_norm


class BodyContext(NamedTuple):
    position: jax.Array  # [N, 3]
    velocity: jax.Array  # [N, 3]
    angular_velocity: jax.Array  # [N, 3]
    radius: jax.Array  # [N]
    mass: jax.Array  # [N]
    type_id: jax.Array  # [N]
    active: jax.Array  # [N]


@dataclasses.dataclass(frozen=True)
class Effect:
    name: str
    kind: str
    fn: Callable
    parameters: dict
    # (low, high) of the strength that a diagnosis may fit within, in the strength's unit; None: undeclared
    strength_bounds: tuple | None = None
    # a pair effect acting across gaps: the name of its parameter that holds how far beyond contact it
    # reaches (m); the neighbour lists must cover it (Model.attraction_margin), None: contact only
    reach: str | None = None

    @property
    def strength(self) -> str:
        return next(iter(self.parameters))

    def resolve(self, given: dict | None, dtype) -> dict:
        """Fill defaults; unknown keys are an error."""
        given = dict(given or {})
        unknown = set(given) - set(self.parameters)
        if unknown:
            raise KeyError(
                f"effect '{self.name}' has no parameter(s) {sorted(unknown)}; it has {list(self.parameters)}"
            )
        return {k: jnp.asarray(given.get(k, v), dtype) for k, v in self.parameters.items()}


REGISTRY: dict[str, Effect] = {}


def register_effect(
    name: str,
    *,
    kind: str,
    parameters: dict,
    strength_bounds: tuple | None = None,
    reach: str | None = None,
    replace: bool = False,
):
    """Decorator registering ``fn`` as effect ``name`` (see module docstring).

    ``strength_bounds`` (low, high), in the strength's unit, is the range a diagnosis tries the effect
    in when it is a candidate (``jaxdem diagnose``): the engine cannot guess the scale of a user's
    parameter (a surface tension of 0.07 N/m, a fluid density of 1000 kg/m³)."""
    if kind not in ("body", "pair"):
        raise ValueError(f"effect kind must be 'body' or 'pair', got '{kind}'")
    if not parameters:
        raise ValueError(f"effect '{name}' needs at least one parameter (its strength)")
    if strength_bounds is not None:
        lo, hi = (float(b) for b in strength_bounds)
        if not (lo < hi and lo <= 0.0 <= hi):
            raise ValueError(
                f"effect '{name}': strength_bounds must be (low, high) with low < high and 0 inside "
                f"(0 is the effect switched off), got {tuple(strength_bounds)}"
            )
        strength_bounds = (lo, hi)
    if reach is not None and (kind != "pair" or reach not in parameters):
        raise ValueError(f"effect '{name}': reach must name one of its parameters of a pair effect, got {reach!r}")

    def decorate(fn):
        if name in REGISTRY and not replace:
            raise ValueError(f"an effect named '{name}' is already registered (pass replace=True)")
        REGISTRY[name] = Effect(name, kind, fn, dict(parameters), strength_bounds, reach)
        return fn

    return decorate


def get_effect(name: str) -> Effect:
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown effect '{name}'; registered: {sorted(REGISTRY)}") from None


@register_effect("air_drag", kind="body", parameters={"drag_coefficient": 0.0, "air_density": 1.2})
def air_drag(ctx: BodyContext, p):
    """Quadratic drag in still air, F = -1/2 ρ_air C_d π R² |v| v (light leaf fragments)."""
    speed = safe_norm(ctx.velocity, keepdims=True)
    area = jnp.pi * ctx.radius[:, None] ** 2
    return -0.5 * p["air_density"] * p["drag_coefficient"] * area * speed * ctx.velocity, None


def effect_reach(effects: dict) -> float:
    """How far beyond contact the pair effects in ``effects`` ({name: {parameter: value or array}}, as in
    ``Params.effects``) act, m: the largest value of each one's ``reach`` parameter (0 if none)."""
    import numpy as np

    reach = 0.0
    for name, values in effects.items():
        key = get_effect(name).reach
        value = values.get(key) if key is not None else None
        if value is not None and not isinstance(value, jax.core.Tracer):  # a traced reach: checked where concrete
            reach = max(reach, float(np.max(np.asarray(value))))
    return reach
