"""JKR cohesion in the form EDEM uses ("Hertz–Mindlin with JKR").

With contact radius ``a``, surface energy γ, E* and R*::

    F(a) = 4 E* a³ / (3 R*) - 4 sqrt(π γ E*) a^{3/2}      (repulsive > 0)
    δ(a) = a² / R* - sqrt(4 π γ a / E*)

**Convention for γ.** jaxdem's ``surface_energy`` is EDEM's γ, used unchanged:
EDEM values (such as the seed paper's 0.12 J/m²) give the same force law. In
classical JKR notation (Johnson, Kendall & Roberts 1971) this is the law with
work of adhesion ``w = 2γ``: the force minimum (pull-off under load control) is
``F_c = -3 π γ R*`` (= -1.5 π w R*), and the zero-load contact radius is
``a_0 = (9 π γ R*² / E*)^{1/3}``. EDEM's manual states a pull-off of
``-1.5 π γ R*``, which is a factor 2 below what its own force law gives; we keep
the force law (what EDEM simulates) and not the stated pull-off. To convert a
classical work of adhesion w to jaxdem, use γ = w / 2.

**Range.** Attraction continues while the bodies are apart down to the most
negative overlap at which the JKR branch exists, ``δ_c = min_a δ(a)`` at
``a_c = (π γ R*² / (4 E*))^{1/3}`` (separation under displacement control);
beyond it the force is zero. As in EDEM, no hysteresis is tracked: an
approaching pair is attracted from δ_c on.

Solving δ(a) = δ for a: Newton's method on ``x = sqrt(a)`` (f(x) = x⁴/R* - c x - δ,
c = sqrt(4πγ/E*), convex in x), started to the right of the root so that it
converges monotonically; the last iterate is differentiated by one extra Newton
step, which gives the implicit-function derivative without differentiating
through the iterations. The tangential stiffness and the normal damping use
the JKR contact radius (S_n = 2 E* a, S_t = 8 G* a); friction and rolling
resistance are limited by the repulsive part 4 E* a³ / (3 R*).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..safe_math import safe_divide, safe_sqrt, vdot
from .geometry import ContactGeometry, PairConstants
from .hertz_mindlin import NormalResult, damping_coefficient

NEWTON_ITERATIONS = 12


def jkr_separation_overlap(surface_energy, youngs_eff, radius_eff):
    """δ_c (<= 0): the most negative overlap at which the JKR contact exists."""
    a_c = jnp.cbrt(jnp.pi * surface_energy * radius_eff**2 / (4.0 * youngs_eff))
    return a_c**2 / radius_eff - safe_sqrt(4.0 * jnp.pi * surface_energy * a_c / youngs_eff)


def jkr_contact_radius(delta, surface_energy, youngs_eff, radius_eff):
    """Contact radius a on the stable JKR branch for overlap δ (>= δ_c)."""
    c = safe_sqrt(4.0 * jnp.pi * surface_energy / youngs_eff)

    def f(x, delta, c, r):
        return x**4 / r - c * x - delta

    def fprime(x, c, r):
        return 4.0 * x**3 / r - c

    def newton(x, delta, c, r):
        return x - safe_divide(f(x, delta, c, r), fprime(x, c, r))

    d0, c0, r0 = jax.lax.stop_gradient((delta, c, radius_eff))
    # start right of the root: x0^4/R >= δ + c x0 (see module docstring)
    x = jnp.sqrt(jnp.sqrt(r0 * jnp.maximum(d0, 0.0))) + jnp.cbrt(c0 * r0)
    for _ in range(NEWTON_ITERATIONS):
        x = newton(x, d0, c0, r0)
    x = jax.lax.stop_gradient(x)
    x = newton(x, delta, c, radius_eff)  # carries the implicit derivative
    return x * x


def jkr_normal(g: ContactGeometry, c: PairConstants) -> NormalResult:
    delta_c = jkr_separation_overlap(c.surface_energy, c.youngs_eff, g.radius_eff)
    active = g.in_range & (g.overlap > delta_c) & ((g.overlap > 0) | (c.surface_energy > 0))
    # inactive pairs see a harmless overlap so that no branch produces NaN
    delta = jnp.where(active, g.overlap, 1e-3 * g.radius_eff)
    a = jkr_contact_radius(delta, c.surface_energy, c.youngs_eff, g.radius_eff)
    repulsive = 4.0 * c.youngs_eff * a**3 / (3.0 * g.radius_eff)
    attractive = 4.0 * safe_sqrt(jnp.pi * c.surface_energy * c.youngs_eff) * a**1.5
    stiffness = 2.0 * c.youngs_eff * a
    v_n = vdot(g.rel_velocity, g.normal)
    force = repulsive - attractive + damping_coefficient(c.beta, stiffness, g.mass_eff) * v_n
    zero = jnp.zeros_like(repulsive)
    return NormalResult(
        force=jnp.where(active, force, zero),
        coulomb_load=jnp.where(active, repulsive, zero),
        contact_radius=jnp.where(active, a, zero),
        stiffness=jnp.where(active, stiffness, zero),
        active=active,
    )


def attraction_reach(params, max_radius: float) -> float:
    """Largest JKR attraction range |δ_c| (m) of any particle-particle (R* = R_max/2,
    the two largest particles) or particle-wall (R* = R_max) pair of a parameter
    set or batch: what the neighbour cutoff must reach beyond contact."""
    from .geometry import pair_constants

    p, w = params.particles, params.walls
    G, nu = p.shear_modulus[..., :, None], p.poisson[..., :, None]
    pairs = pair_constants(G, nu, p.shear_modulus[..., None, :], p.poisson[..., None, :], params.pp)
    walls = pair_constants(G, nu, w.shear_modulus[..., None, :], w.poisson[..., None, :], params.pw)
    reach_pairs = -jnp.min(jkr_separation_overlap(pairs.surface_energy, pairs.youngs_eff, max_radius / 2.0))
    reach_walls = -jnp.min(jkr_separation_overlap(walls.surface_energy, walls.youngs_eff, max_radius))
    return float(jnp.maximum(reach_pairs, reach_walls))
