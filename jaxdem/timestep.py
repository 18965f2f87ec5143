"""Time step from the Rayleigh time of the smallest, softest particle.

``T_R = π R sqrt(ρ / G) / (0.1631 ν + 0.8766)`` (Ning & Ghadiri; as in EDEM). The
default step is 20 % of T_R (the seed paper's choice); steps above
``MAX_RAYLEIGH_FRACTION`` (40 %, the top of EDEM's recommended 20–40 % band) are
refused, because Hertz contacts between soft particles then lose energy
conservation and stability.
"""

from __future__ import annotations

import numpy as np

from .errors import ParameterError

DEFAULT_RAYLEIGH_FRACTION = 0.20
MAX_RAYLEIGH_FRACTION = 0.40


def rayleigh_time(radius, density, shear_modulus, poisson):
    radius, density, shear_modulus, poisson = (np.asarray(x, float) for x in (radius, density, shear_modulus, poisson))
    return np.pi * radius * np.sqrt(density / shear_modulus) / (0.1631 * poisson + 0.8766)


def critical_rayleigh_time(params, radii, type_id) -> float:
    """Smallest Rayleigh time over all particles and all members of a batch."""
    radii = np.asarray(radii, float)
    type_id = np.asarray(type_id, int)
    G = np.asarray(params.particles.shear_modulus, float)
    nu = np.asarray(params.particles.poisson, float)
    rho = np.asarray(params.particles.density, float)
    G, nu, rho = (np.atleast_2d(x) for x in (G, nu, rho))  # [B, T]
    times = rayleigh_time(radii[None, :], rho[:, type_id], G[:, type_id], nu[:, type_id])
    return float(np.min(times))


def choose_time_step(params, radii, type_id, fraction=DEFAULT_RAYLEIGH_FRACTION) -> float:
    check_fraction(fraction)
    return fraction * critical_rayleigh_time(params, radii, type_id)


def check_fraction(fraction):
    if not (0 < fraction <= MAX_RAYLEIGH_FRACTION):
        raise ParameterError(
            f"time step fraction {fraction:g} of the Rayleigh time is outside (0, {MAX_RAYLEIGH_FRACTION}]"
        )


def check_time_step(dt, params, radii, type_id) -> float:
    """Raise if ``dt`` exceeds the allowed fraction of the Rayleigh time; return the fraction."""
    t_r = critical_rayleigh_time(params, radii, type_id)
    fraction = dt / t_r
    if not (dt > 0) or fraction > MAX_RAYLEIGH_FRACTION * (1 + 1e-9):
        raise ParameterError(
            f"time step dt = {dt:.3e} s is {fraction:.0%} of the Rayleigh time {t_r:.3e} s; "
            f"the limit is {MAX_RAYLEIGH_FRACTION:.0%} (use at most {MAX_RAYLEIGH_FRACTION * t_r:.3e} s)"
        )
    return fraction
