"""Hertz–Mindlin (no slip) normal and tangential laws, as EDEM defines them.

Normal (Hertz, with EDEM's viscous damping)::

    F_n   = 4/3 E* sqrt(R*) δ^{3/2}                    (elastic, repulsive > 0)
    S_n   = 2 E* sqrt(R* δ)  = 2 E* a,  a = sqrt(R* δ)  (normal stiffness)
    F_n^d = -2 sqrt(5/6) β sqrt(S_n m*) v_n            (v_n: overlap rate)

The damping is not clamped: the total normal force may briefly become
attractive while the bodies separate, as in EDEM and LIGGGHTS' defaults.

Tangential (Mindlin no-slip with history)::

    S_t   = 8 G* sqrt(R* δ) = 8 G* a
    ξ    <- rotate(ξ) + v_t dt                          (per-contact history)
    F_t   = -S_t ξ - 2 sqrt(5/6) β sqrt(S_t m*) v_t
    |F_t| <= μ_s F_c                                    (Coulomb)

``F_c`` is the normal load that limits friction: the elastic Hertz force, or
the repulsive part of the JKR force. While sliding, ξ is rescaled so that the
spring plus damping force equals the Coulomb limit (the LIGGGHTS rule). When the
contact normal turns, ξ is projected onto the new tangent plane and rescaled to
keep its length.

``friction_rule="liggghts"`` (static, :class:`~jaxdem.contact.law.ContactLaw`)
is LIGGGHTS 3.8's ``tangential_model history`` instead, for cross-checks: ξ is
advanced and then projected (not length-preserving), the limit is μ_s |F_n|
with the *total* normal force (elastic + damping), and only the spring force
-S_t ξ is compared with it; while sliding the force is the rescaled spring alone
(no damping), while sticking it is spring + damping, which may exceed the limit.

References: Tsuji et al. (1992) Powder Technol. 71:239; EDEM
Hertz–Mindlin (no slip) theory guide; Di Renzo & Di Maio (2004).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..safe_math import safe_divide, safe_norm, safe_sqrt, vdot
from .geometry import ContactGeometry, PairConstants

DAMPING_FACTOR = 2.0 * (5.0 / 6.0) ** 0.5


class NormalResult(NamedTuple):
    force: jax.Array  # [] total normal force on the pair, repulsive > 0 (elastic + damping)
    coulomb_load: jax.Array  # [] load limiting friction and constant-torque rolling (>= 0)
    contact_radius: jax.Array  # [] a
    stiffness: jax.Array  # [] S_n
    active: jax.Array  # [] bool: the contact exists


def damping_coefficient(beta, stiffness, mass_eff):
    """-2 sqrt(5/6) β sqrt(S m*) (non-negative since β <= 0)."""
    return -DAMPING_FACTOR * beta * safe_sqrt(stiffness * mass_eff)


def hertz_normal(g: ContactGeometry, c: PairConstants) -> NormalResult:
    active = g.in_range & (g.overlap > 0)
    delta = jnp.where(active, g.overlap, 0.0)
    a = safe_sqrt(g.radius_eff * delta)
    # 4/3 E* sqrt(R*) δ^1.5 written as 4/3 E* a δ: the contact radius a is needed anyway, and XLA's float32
    # pow (a log and an exp per pair) was 5 % of a funnel step (session 32, runs/s32/ab_pow.py)
    elastic = 4.0 / 3.0 * c.youngs_eff * a * delta
    stiffness = 2.0 * c.youngs_eff * a
    v_n = vdot(g.rel_velocity, g.normal)
    force = elastic + damping_coefficient(c.beta, stiffness, g.mass_eff) * v_n
    zero = jnp.zeros_like(elastic)
    return NormalResult(
        force=jnp.where(active, force, zero),
        coulomb_load=jnp.where(active, elastic, zero),
        contact_radius=jnp.where(active, a, zero),
        stiffness=jnp.where(active, stiffness, zero),
        active=active,
    )


def project_history(xi, normal):
    """Project a tangential vector onto the plane normal to ``normal``, keeping its length."""
    length = safe_norm(xi)
    projected = xi - vdot(xi, normal) * normal
    return projected * safe_divide(length, safe_norm(projected))


FRICTION_RULES = ("elastic_load", "liggghts")


def mindlin_tangential(g: ContactGeometry, c: PairConstants, normal: NormalResult, xi, dt, rule="elastic_load"):
    """Tangential force on *i* and the new accumulated tangential displacement.

    ``rule`` is one of :data:`FRICTION_RULES` (module docstring): both share the
    spring and damping of Mindlin's no-slip model and differ in the Coulomb limit."""
    v_t = g.rel_velocity - vdot(g.rel_velocity, g.normal) * g.normal
    stiffness = 8.0 * c.shear_eff * normal.contact_radius
    damping = damping_coefficient(c.beta, stiffness, g.mass_eff)
    if rule == "elastic_load":
        force, xi = _elastic_load_rule(g, c, normal, xi, v_t, dt, stiffness, damping)
    elif rule == "liggghts":
        force, xi = _liggghts_rule(g, c, normal, xi, v_t, dt, stiffness, damping)
    else:
        raise ValueError(f"unknown friction rule '{rule}', choose from {list(FRICTION_RULES)}")
    zero = jnp.zeros_like(xi)
    return jnp.where(normal.active, force, zero), jnp.where(normal.active, xi, zero)


def _elastic_load_rule(g, c, normal, xi, v_t, dt, stiffness, damping):
    xi = project_history(xi, g.normal) + v_t * dt
    trial = -stiffness * xi - damping * v_t
    limit = c.static_friction * normal.coulomb_load
    magnitude = safe_norm(trial)
    sliding = magnitude > limit
    force = jnp.where(sliding, trial * safe_divide(limit, magnitude), trial)
    # while sliding, the spring stores exactly what the Coulomb limit allows
    xi_sliding = -safe_divide(force + damping * v_t, stiffness)
    return force, jnp.where(sliding, xi_sliding, xi)


def _liggghts_rule(g, c, normal, xi, v_t, dt, stiffness, damping):
    xi = xi + v_t * dt
    xi = xi - vdot(xi, g.normal) * g.normal
    spring = -stiffness * xi
    limit = c.static_friction * jnp.abs(normal.force)
    magnitude = safe_norm(spring)
    sliding = magnitude > limit
    force = jnp.where(sliding, spring * safe_divide(limit, magnitude), spring - damping * v_t)
    return force, jnp.where(sliding, -safe_divide(force, stiffness), xi)
