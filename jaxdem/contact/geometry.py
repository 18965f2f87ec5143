"""Geometry and mixed constants of one contact.

Conventions (SI units):

* ``normal`` is the unit vector from the centre of body *i* towards the other
  body (particle *j*, or the closest point of a wall).
* ``overlap`` δ = R_i + R_j - |x_j - x_i| for two spheres and R_i - distance for
  a wall; positive when the bodies interpenetrate, negative when apart.
* ``rel_velocity`` is the velocity of *i*'s material at the contact point minus
  the other body's: ``v_i - v_j + l_i ω_i × n + l_j ω_j × n``; the overlap rate
  is ``rel_velocity · normal``.
* ``lever`` l_i is the distance from the centre of *i* to the contact point
  (R_i - δ/2 for equal-stiffness spheres, R_i - δ against a rigid wall).

Mixing rules are EDEM's (Hertz–Mindlin no-slip):
``1/E* = (1-ν_i²)/E_i + (1-ν_j²)/E_j``, ``1/G* = (2-ν_i)/G_i + (2-ν_j)/G_j``
(with E = 2G(1+ν)), ``1/R* = 1/R_i + 1/R_j``, ``1/m* = 1/m_i + 1/m_j`` and the
damping ratio ``β = ln e / sqrt(ln² e + π²)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class ContactGeometry(NamedTuple):
    overlap: jax.Array  # []
    normal: jax.Array  # [3]
    rel_velocity: jax.Array  # [3]
    rel_angular_velocity: jax.Array  # [3] ω_i - ω_j (ω_i against a wall)
    radius_eff: jax.Array  # [] R*
    mass_eff: jax.Array  # [] m*
    inertia_eff: jax.Array  # [] I_i I_j / (I_i + I_j)
    rolling_inertia: jax.Array  # [] Ai et al. (2011): 1/I_r = 1/(I_i + m_i l_i²) + 1/(I_j + m_j l_j²)
    lever: jax.Array  # [] l_i
    in_range: jax.Array  # [] bool: the slot holds a real partner


class PairConstants(NamedTuple):
    youngs_eff: jax.Array  # E*  [Pa]
    shear_eff: jax.Array  # G*  [Pa]
    beta: jax.Array  # damping ratio from restitution (<= 0)
    static_friction: jax.Array
    rolling_friction: jax.Array
    surface_energy: jax.Array  # γ [J/m²], EDEM convention
    rolling_damping: jax.Array  # η_r of the EPSD model


class ContactHistory(NamedTuple):
    tangential: jax.Array  # [..., 3] accumulated tangential displacement ξ [m]
    rolling: jax.Array  # [..., 3] elastic rolling torque of the EPSD model [N m]

    @staticmethod
    def zeros(shape, dtype) -> ContactHistory:
        z = jnp.zeros(tuple(shape) + (3,), dtype)
        return ContactHistory(z, z)


def youngs_modulus(shear_modulus, poisson):
    return 2.0 * shear_modulus * (1.0 + poisson)


def restitution_to_beta(e):
    """β = ln e / sqrt(ln² e + π²); β = 0 for e = 1 (no damping)."""
    log_e = jnp.log(e)
    return log_e / jnp.sqrt(log_e * log_e + jnp.pi**2)


def pair_constants(G_i, nu_i, G_j, nu_j, interaction) -> PairConstants:
    """Mixed constants of pairs, broadcasting over any leading shape.

    ``interaction`` is an :class:`~jaxdem.params.InteractionParams` whose fields
    broadcast with the moduli (e.g. [T, T] tables with [T, 1] and [1, T] moduli).
    """
    E_i, E_j = youngs_modulus(G_i, nu_i), youngs_modulus(G_j, nu_j)
    youngs_eff = 1.0 / ((1.0 - nu_i**2) / E_i + (1.0 - nu_j**2) / E_j)
    shear_eff = 1.0 / ((2.0 - nu_i) / G_i + (2.0 - nu_j) / G_j)
    return PairConstants(
        youngs_eff=youngs_eff,
        shear_eff=shear_eff,
        beta=restitution_to_beta(interaction.restitution),
        static_friction=interaction.static_friction,
        rolling_friction=interaction.rolling_friction,
        surface_energy=interaction.surface_energy,
        rolling_damping=interaction.rolling_damping,
    )
