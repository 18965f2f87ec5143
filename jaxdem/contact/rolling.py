"""Rolling resistance: EDEM's constant directional torque (CDT) and the
elastic–plastic spring–dashpot model (EPSD, Ai et al. 2011, model C).

**Radius convention** (``rolling_radius``): EDEM multiplies by the distance from
the particle's centre to the contact point (``"contact"``: R_i - δ/2 against a
particle, R_i - δ against a wall); LIGGGHTS' ``cdt`` and ``epsd`` models use the
effective radius R* (``"effective"``), which for two equal spheres is half
EDEM's value, so LIGGGHTS' torque is half EDEM's for the same μ_r.

**CDT** (EDEM "rolling friction", type A)::

    τ_i = -μ_r F_c R_r ω̂,   ω = ω_i - ω_j

for a rolling contact. Near rest the torque is instead the one that stops the
relative rotation within this step, ``-(I* ω / dt + τ_t)`` (I* = I_i I_j /
(I_i + I_j), τ_t the torque of this contact's tangential force), whenever that
is smaller than the limit μ_r F_c R_r: rolling resistance then acts as static
resistance and holds a sphere on a slope exactly, instead of flipping sign every
step around ω = 0 (the known creep/oscillation of type-A models, Ai et al.
2011). For |ω| dt ≫ μ_r F_c R_r / I* this is the plain constant torque.

Two static switches (:class:`~jaxdem.contact.law.ContactLaw`) give the other
codes' variants of the same model:

* ``rolling_hold=False``: no stopping torque near rest, the torque is
  ``-μ_r F_c R_r ω̂`` whenever ω ≠ 0 and zero at ω = 0 (the model as written by
  EDEM and LIGGGHTS' ``cdt``). A resting sphere then chatters: ω changes sign
  every few steps and the torque with it.
* ``rolling_twist=False``: the component of the torque along the contact normal
  is removed, so nothing resists relative spin about the normal (LIGGGHTS
  ``cdt`` projects the torque after scaling it by ω̂, so its magnitude is
  μ_r F_c R_r |ω̂ - (ω̂·n) n|).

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


def constant_torque(
    g: ContactGeometry,
    c: PairConstants,
    normal: NormalResult,
    dt,
    convention="contact",
    tangential_torque=None,
    hold=True,
    twist=True,
):
    """Rolling torque on *i*; ``tangential_torque`` is this contact's l_i n × F_t on *i*.

    ``hold`` and ``twist`` are the static switches of the module docstring."""
    limit = c.rolling_friction * normal.coulomb_load * rolling_radius(g, convention)
    omega = g.rel_angular_velocity
    if hold:
        if not twist:
            omega = omega - vdot(omega, g.normal) * g.normal
        stopping = -g.inertia_eff * omega / dt
        if tangential_torque is not None:
            # n × F_t has no normal component, so this keeps a twist-free torque twist-free
            stopping = stopping - tangential_torque
        size = safe_norm(stopping)
        torque = stopping * jnp.minimum(1.0, safe_divide(limit, size))
    else:
        torque = -limit * safe_divide(omega, safe_norm(omega, keepdims=True))
        if not twist:
            torque = torque - vdot(torque, g.normal) * g.normal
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
