"""Analytic walls: infinite planes and finite two-sided discs.

Contract: for positions [N,3] and radii [N], each wall returns
:class:`WallContacts` with S contact slots per particle (S = 1 here):
``distance`` [N,S] from the sphere centre to the closest wall point,
``normal`` [N,S,3] the unit vector from that point towards the sphere centre,
``valid`` [N,S] whether the sphere is within ``radius + margin`` of it. The
engine turns these into forces (overlap = radius - distance).

* :class:`PlaneWall` is one-sided: its normal points into the region where
  particles live; a centre behind the plane has distance < 0 (a blown-up run).
* :class:`DiscWall` (centre, normal, radius) is two-sided and has a free rim:
  inside the rim the closest point is on the face, outside it on the rim circle,
  so particles can roll over the edge of a collection pad and fall off.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..safe_math import safe_divide, safe_norm, vdot


class WallContacts(NamedTuple):
    distance: jax.Array  # [N, S]
    normal: jax.Array  # [N, S, 3] wall -> sphere centre
    valid: jax.Array  # [N, S]
    # a mesh asked for K < S entries per particle: the candidate slot of each entry [N, K] and the
    # candidates in range per particle [N] (more than K: the entries miss some; the engine's overflow)
    slot: jax.Array | None = None
    in_range: jax.Array | None = None


def _unit(v, what: str) -> tuple[float, float, float]:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n == 0:
        raise ValueError(f"{what} must be a non-zero 3-vector, got {v.tolist()}")
    return tuple((v / n).tolist())


@dataclasses.dataclass(frozen=True)
class PlaneWall:
    name: str
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    material: int = 0

    def __post_init__(self):
        object.__setattr__(self, "normal", _unit(self.normal, f"normal of plane '{self.name}'"))
        object.__setattr__(self, "point", tuple(float(x) for x in self.point))

    n_slots = 1

    def contacts(self, position, radius, offset, margin, aux=None, candidates=None) -> WallContacts:
        n = jnp.asarray(self.normal, position.dtype)
        p0 = jnp.asarray(self.point, position.dtype) + offset
        distance = vdot(position - p0, n)
        normal = jnp.broadcast_to(n, position.shape)
        return WallContacts(distance[:, None], normal[:, None, :], (distance < radius + margin)[:, None])


@dataclasses.dataclass(frozen=True)
class DiscWall:
    name: str
    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    radius: float
    material: int = 0

    def __post_init__(self):
        object.__setattr__(self, "normal", _unit(self.normal, f"normal of disc '{self.name}'"))
        object.__setattr__(self, "center", tuple(float(x) for x in self.center))
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius of disc '{self.name}' must be positive, got {self.radius}")

    n_slots = 1

    def contacts(self, position, radius, offset, margin, aux=None, candidates=None) -> WallContacts:
        n = jnp.asarray(self.normal, position.dtype)
        rel = position - (jnp.asarray(self.center, position.dtype) + offset)
        height = vdot(rel, n)
        radial = rel - height[:, None] * n
        rho = safe_norm(radial)
        # outside the rim the closest point is on the rim circle
        shrink = jnp.where(rho > self.radius, safe_divide(jnp.full_like(rho, self.radius), rho), 1.0)
        closest = radial * shrink[:, None]
        to_centre = rel - closest
        distance = safe_norm(to_centre)
        # exactly on the face (distance 0) the face normal, signed by side, is used
        side = jnp.where(height >= 0, 1.0, -1.0)
        normal = jnp.where((distance > 0)[:, None], safe_divide(to_centre, distance[:, None]), side[:, None] * n)
        return WallContacts(distance[:, None], normal[:, None, :], (distance < radius + margin)[:, None])


@dataclasses.dataclass(frozen=True)
class ConeWall:
    """A two-sided conical frustum shell about the vertical axis through ``center_xy``:
    radius ``radius_bottom`` at height ``z_bottom``, ``radius_top`` at ``z_top``
    (a cylinder if equal). Exact for a surface of revolution: the closest point
    is the closest point of the generator segment in the (ρ, z) half-plane, so
    the rims are edges with the correct contact. One slot per particle; the
    parametric funnel uses it instead of a faceted mesh (8 mesh slots per
    particle cost about as much as all particle pairs together)."""

    name: str
    z_bottom: float
    radius_bottom: float
    z_top: float
    radius_top: float
    center_xy: tuple[float, float] = (0.0, 0.0)
    material: int = 0

    def __post_init__(self):
        if not (self.z_top > self.z_bottom):
            raise ValueError(f"cone '{self.name}': z_top must exceed z_bottom")
        if self.radius_bottom < 0 or self.radius_top < 0 or max(self.radius_bottom, self.radius_top) == 0:
            raise ValueError(f"cone '{self.name}': radii must be >= 0 and not both zero")

    n_slots = 1

    def contacts(self, position, radius, offset, margin, aux=None, candidates=None) -> WallContacts:
        dtype = position.dtype
        rel = position - (jnp.asarray((*self.center_xy, 0.0), dtype) + offset)
        rho = safe_norm(rel[:, :2])
        a = jnp.asarray((self.radius_bottom, self.z_bottom), dtype)
        b = jnp.asarray((self.radius_top, self.z_top), dtype)
        p = jnp.stack([rho, rel[:, 2]], axis=-1)
        ab = b - a
        t = jnp.clip(vdot2(p - a, ab) / vdot2(ab, ab), 0.0, 1.0)
        q = a + t[:, None] * ab  # closest generator point (ρ_q, z_q)
        # back to 3-D: same azimuth as the particle (any azimuth on the axis)
        unit_xy = jnp.where((rho > 0)[:, None], safe_divide(rel[:, :2], rho[:, None]), jnp.asarray((1.0, 0.0), dtype))
        closest = jnp.concatenate([unit_xy * q[:, :1], q[:, 1:]], axis=-1)
        to_centre = rel - closest
        distance = safe_norm(to_centre)
        # on the surface: the generator's normal in the (ρ, z) plane, towards the axis side
        gen_n = jnp.asarray((ab[1], -ab[0]), dtype) / jnp.sqrt(vdot2(ab, ab))
        fallback = jnp.concatenate([unit_xy * gen_n[0], jnp.broadcast_to(gen_n[1], (position.shape[0], 1))], axis=-1)
        normal = jnp.where((distance > 0)[:, None], safe_divide(to_centre, distance[:, None]), fallback)
        return WallContacts(distance[:, None], normal[:, None, :], (distance < radius + margin)[:, None])


def vdot2(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]
