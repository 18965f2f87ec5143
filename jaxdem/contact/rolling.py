"""Rolling resistance: EDEM's constant directional torque (CDT) and the
elastic–plastic spring–dashpot model (EPSD, Ai et al. 2011, model C).

**Radius convention** (``rolling_radius``): EDEM multiplies by the distance from
the particle's centre to the contact point (``"contact"``: R_i - δ/2 against a
particle, R_i - δ against a wall); LIGGGHTS' ``cdt`` and ``epsd`` models use the
effective radius R* (``"effective"``), which for two equal spheres is half
EDEM's value, so LIGGGHTS' torque is half EDEM's for the same μ_r.

**CDT** (EDEM "rolling friction", type A)::

    τ_i = -μ_r F_c R_r ω̂,   ω = ω_i - ω_j

capped at ``I* |ω| / dt`` (I* = I_i I_j / (I_i + I_j)), the torque that stops the
relative rotation within one step. Without the cap the torque flips sign every
step around ω = 0, and resting heaps creep or oscillate (a known defect of
type-A models, Ai et al. 2011); with it a pair at rest stays at rest. The cap
does not change the torque of a rolling contact (|ω| dt ≫ μ_r F_c R_r / I*).

**EPSD** (Ai et al. 2011, model C; as LIGGGHTS ``epsd2``)::

    k_r = 2.25 S_n μ_r² R_r²                 (S_n: normal contact stiffness)
    M_k <- rotate(M_k) - k_r ω_r dt,  |M_k| <= μ_r F_c R_r
    M_d = -η_r 2 sqrt(I_r k_r) ω_r           (only while |M_k| < limit)

with ω_r the rolling part of ω_i - ω_j (normal component removed: no twisting
torque, so rolling resistance cannot spin particles about the normal) and I_r
the rolling inertia of the pair (Ai et al. eq. 14).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..safe_math import safe_divide, safe_norm, safe_sqrt, vdot
from .geometry import ContactGeometry, PairConstants
from .hertz_mindlin import NormalResult, project_history


def rolling_radius(g: ContactGeometry, convention: str):
    if convention == "contact":
        return g.lever
    if convention == "effective":
        return g.radius_eff
    raise ValueError(f"unknown rolling radius convention '{convention}' (use 'contact' or 'effective')")


def constant_torque(g: ContactGeometry, c: PairConstants, normal: NormalResult, dt, convention="contact"):
    omega = g.rel_angular_velocity
    speed = safe_norm(omega)
    magnitude = c.rolling_friction * normal.coulomb_load * rolling_radius(g, convention)
    magnitude = jnp.minimum(magnitude, g.inertia_eff * speed / dt)
    torque = -magnitude * safe_divide(omega, speed)
    return jnp.where(normal.active, torque, jnp.zeros_like(torque))


def epsd(g: ContactGeometry, c: PairConstants, normal: NormalResult, spring, dt, convention="effective"):
    """Torque on *i* and the new elastic rolling torque (per-contact history)."""
    omega = g.rel_angular_velocity
    omega_r = omega - vdot(omega, g.normal) * g.normal
    radius = rolling_radius(g, convention)
    k_r = 2.25 * normal.stiffness * (c.rolling_friction * radius) ** 2
    spring = project_history(spring, g.normal) - k_r * omega_r * dt
    limit = c.rolling_friction * normal.coulomb_load * radius
    size = safe_norm(spring)
    at_limit = size > limit
    spring = jnp.where(at_limit, spring * safe_divide(limit, size), spring)
    damping = c.rolling_damping * 2.0 * safe_sqrt(g.rolling_inertia * k_r)
    torque = spring - jnp.where(at_limit, 0.0, damping) * omega_r
    zero = jnp.zeros_like(torque)
    return jnp.where(normal.active, torque, zero), jnp.where(normal.active, spring, zero)
