"""Smooth surrogates of the heap observables, differentiable in the particle state.

Contract: :func:`soft_observables` maps one member's state to four smooth
numbers (JAX, differentiable, NaN-free gradients):

* ``height``: soft heap height, ``tau * logsumexp(log w_i + (z_i + r_i) / tau)``
  over particles on the pad; ``w_i`` is a product of sigmoids (inside the pad
  radius, below the outlet) and ``exp(-|v_i|² / v0²)``, which leaves out the
  fast stream still falling onto the apex. ``tau = r̄ / 2`` makes it within
  about one radius of the top particle while every top particle contributes.
* ``slope``: minus the least-squares slope of soft surface heights at
  ``r = 0.3, 0.5, 0.7`` pad radii (Gaussian radial weights of width 1.5 r̄),
  the smooth analogue of the image-style flank fit (window 0.2-0.8 R).
* ``pad_mass``: mass inside the pad radius below the outlet (sigmoid weights).
* ``funnel_mass``: mass above the outlet plane.

:func:`observable_rates` turns derivatives of these surrogates into
derivatives of the measured observables (``aor_formula_deg`` etc.) by the
chain rule of each observable's definition, evaluated at the member's
measured values.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

SOFT_NAMES = ("height", "slope", "pad_mass", "funnel_mass")
SLOW_SPEED = 0.1  # m/s: particles faster than this are still falling, not part of the surface
PROFILE_RADII = (0.3, 0.5, 0.7)  # fractions of the pad radius (inside the image window)


def soft_observables(position, velocity, active, radius, mass, geometry):
    """Surrogates of one member: array [4] in the order of SOFT_NAMES (SI units)."""
    r_mean = jnp.mean(radius)
    tau = 0.5 * r_mean
    rho = jnp.sqrt(jnp.sum(position[:, :2] ** 2, -1) + (1e-3 * r_mean) ** 2)
    z = position[:, 2] - geometry.pad_z_m
    below_outlet = geometry.outlet_z_m - geometry.pad_z_m
    log_pad = jax.nn.log_sigmoid((geometry.pad_radius_m - rho) / r_mean) + jax.nn.log_sigmoid(
        (below_outlet - z) / r_mean
    )
    log_slow = -jnp.sum(velocity**2, -1) / SLOW_SPEED**2
    log_w = jnp.where(active, log_pad + log_slow, -1e30)
    top = z + radius
    height = tau * jax.nn.logsumexp(log_w + top / tau)

    width = 1.5 * r_mean
    radii = jnp.asarray(PROFILE_RADII) * geometry.pad_radius_m
    log_radial = -((rho[None, :] - radii[:, None]) ** 2) / (2 * width**2)
    heights = tau * jax.nn.logsumexp(log_w[None, :] + log_radial + top[None, :] / tau, axis=-1)
    rc = radii - jnp.mean(radii)
    slope = -jnp.sum(rc * (heights - jnp.mean(heights))) / jnp.sum(rc**2)

    w_pad = jnp.where(active, jnp.exp(log_pad), 0.0)
    pad_mass = jnp.sum(mass * w_pad)
    in_funnel = jnp.where(active, jax.nn.sigmoid((z - below_outlet) / r_mean), 0.0)
    funnel_mass = jnp.sum(mass * in_funnel)
    return jnp.stack([height, slope, pad_mass, funnel_mass])


def batch_soft_observables(state, radius, mass, geometry):
    """[B, 4] for a batched state."""
    return jax.vmap(lambda p, v, a: soft_observables(p, v, a, radius, mass, geometry))(
        state.position, state.velocity, state.active
    )


def observable_rates(d_soft: np.ndarray, measured: dict, geometry, sample_mass: float, window_s: float) -> dict:
    """Derivatives of the observables from derivatives of the surrogates.

    ``d_soft``: [4, P] derivative of (height, slope, pad_mass, funnel_mass) with
    respect to the P parameters; ``measured``: this member's observables
    (``heap_height_mm, aor_image_deg, bulk_density_kg_m3, discharge_time_s``).
    Returns ``{observable: [P]}``.
    """
    d_h, d_s, d_m, d_f = (np.asarray(x, float) for x in d_soft)
    half = 0.5 * geometry.pad_diameter_m
    H = max(measured["heap_height_mm"] * 1e-3, 1e-4)  # a bare pad has no height to divide by
    deg = 180.0 / math.pi
    s = math.tan(math.radians(measured["aor_image_deg"])) if np.isfinite(measured["aor_image_deg"]) else 0.0
    volume = math.pi / 3.0 * half**2 * H
    density = measured["bulk_density_kg_m3"]
    out = {
        "aor_formula_deg": deg * (1.0 / half) / (1.0 + (H / half) ** 2) * d_h,
        "heap_height_mm": 1e3 * d_h,
        "aor_image_deg": deg / (1.0 + s**2) * d_s,
        "mass_on_pad_g": 1e3 * d_m,
        "bulk_density_kg_m3": d_m / volume - density * d_h / H,
    }
    out["fraction_left_in_funnel"] = d_f / sample_mass
    # discharge rate q = -(funnel mass change) / window: t_d ~ M / q, so dt_d = -(t_d / q) dq
    t_d = measured.get("discharge_time_s")
    if t_d and np.isfinite(t_d):
        q = sample_mass / t_d
        out["discharge_time_s"] = (t_d / q) * d_f / window_s
    else:
        out["discharge_time_s"] = np.zeros_like(d_h)
    return out
