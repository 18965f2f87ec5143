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

Solving δ(a) = δ for a: Newton's method on ``x = sqrt(a)``, i.e. on
g(x) = x⁴ - c R* x - δ R* (c = sqrt(4πγ/E*); convex in x), started right of the
root so that it converges monotonically. The start is the smallest of three
upper bounds of the root: ``A + B`` and ``A + B³/(4A²)`` (A = (R*δ)^{1/4},
B = (cR*)^{1/3}; the latter tight in the Hertz limit), and
``x_c + sqrt((δ - δ_c) R* / (6 x_c²))`` (x_c = (cR*/4)^{1/3}, where g' = 0;
tight near the branch point, where Newton from afar converges only linearly).
From it, 4 steps plus the last one below reach round-off in float64: relative
error of x below 2e-13, and below 2e-10 within 1e-6 |δ_c| of the branch point
where the root itself is that ill-conditioned (E* 1e6-1e10 Pa, γ 0.01-1 J/m²,
R* 0.1-10 mm, δ from δ_c to 0.2 R*; 12 steps from the old start left 1e-4 there).
The last iterate is differentiated by one extra Newton step, which gives the
implicit-function derivative without differentiating through the iterations.
The tangential stiffness and the normal damping use
the JKR contact radius (S_n = 2 E* a, S_t = 8 G* a); friction and rolling
resistance are limited by the repulsive part 4 E* a³ / (3 R*).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..safe_math import safe_divide, safe_sqrt, vdot
from .geometry import ContactGeometry, PairConstants
from .hertz_mindlin import NormalResult, damping_coefficient

NEWTON_ITERATIONS = 4


def _branch_point(c, radius_eff):
    """x_c = sqrt(a_c), the minimum of δ(x), and δ_c = δ(x_c) = -3/4 c x_c (<= 0)."""
    x_c = jnp.cbrt(0.25 * c * radius_eff)
    return x_c, -0.75 * c * x_c


def _adhesion(surface_energy, youngs_eff):
    """c = sqrt(4πγ/E*)."""
    return safe_sqrt(4.0 * jnp.pi * surface_energy / youngs_eff)


def jkr_separation_overlap(surface_energy, youngs_eff, radius_eff):
    """δ_c (<= 0): the most negative overlap at which the JKR contact exists."""
    return _branch_point(_adhesion(surface_energy, youngs_eff), radius_eff)[1]


def _newton(x, delta, c, r):
    """One Newton step on g(x) = x⁴ - c r x - δ r, written as one quotient
    x - g/g' = (3x⁴ + δ r) / (4x³ - c r): XLA CPU then keeps each iterate in
    memory instead of recomputing the chain of earlier steps in every consumer
    (measured 2.7x faster steps than x - g/g'). g' > 0 right of the root, where
    the start is; the guard only keeps g' = 0 (x = c = 0) finite."""
    slope = 4.0 * x**3 - c * r
    return (3.0 * x**4 + delta * r) / jnp.where(slope != 0, slope, 1.0)


def _start(delta, c, r, x_c, delta_c):
    """The smallest of three upper bounds of the root (see the module docstring)."""
    A = jnp.sqrt(jnp.sqrt(r * jnp.maximum(delta, 0.0)))
    B = 4.0 ** (1.0 / 3.0) * x_c
    hertz = jnp.where(A > 0, A + safe_divide(c * r, 4.0 * A * A), jnp.inf)
    branch = jnp.where(
        x_c > 0, x_c + jnp.sqrt(jnp.maximum(delta - delta_c, 0.0) * safe_divide(r, 6.0 * x_c * x_c)), jnp.inf
    )
    return jnp.minimum(A + B, jnp.minimum(hertz, branch))


def jkr_sqrt_contact_radius(delta, c, radius_eff, x_c, delta_c):
    """sqrt(a) of the contact radius a on the stable JKR branch for overlap δ (>= δ_c);
    c, x_c and δ_c as returned by :func:`_adhesion` and :func:`_branch_point`."""
    d0, c0, r0 = jax.lax.stop_gradient((delta, c, radius_eff))
    x = _start(d0, c0, r0, *jax.lax.stop_gradient((x_c, delta_c)))
    for _ in range(NEWTON_ITERATIONS):
        x = _newton(x, d0, c0, r0)
    x = jax.lax.stop_gradient(x)
    return _newton(x, delta, c, radius_eff)  # carries the implicit derivative


def jkr_normal(g: ContactGeometry, c: PairConstants) -> NormalResult:
    adhesion = _adhesion(c.surface_energy, c.youngs_eff)
    x_c, delta_c = _branch_point(adhesion, g.radius_eff)
    active = g.in_range & (g.overlap > delta_c) & ((g.overlap > 0) | (c.surface_energy > 0))
    # inactive pairs see a harmless overlap so that no branch produces NaN
    delta = jnp.where(active, g.overlap, 1e-3 * g.radius_eff)
    sqrt_a = jkr_sqrt_contact_radius(delta, adhesion, g.radius_eff, x_c, delta_c)
    a = sqrt_a * sqrt_a
    repulsive = 4.0 * c.youngs_eff * a**3 / (3.0 * g.radius_eff)
    attractive = 4.0 * safe_sqrt(jnp.pi * c.surface_energy * c.youngs_eff) * a * sqrt_a  # a^{3/2} without pow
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
