"""Closed-form reference results for verifying jaxdem (numpy/scipy only, SI units).

Every function takes plain material/kinematic inputs and returns plain floats,
numpy arrays or a ``dict`` of named reference quantities, so that the
``jaxdem verify`` command can compare simulations against them.

Contents
--------
* Effective properties: :func:`effective_modulus`, :func:`effective_shear_modulus`,
  :func:`effective_radius`, :func:`effective_mass`, :func:`rayleigh_time`.
* Hertz elastic normal impact: :func:`hertz_impact` (and the exact constants
  :data:`HERTZ_DURATION_INTEGRAL`, :data:`HERTZ_DURATION_CONSTANT`).
* Viscous Hertz damping: :func:`edem_beta`, :func:`damped_hertz_restitution`,
  :func:`beta_for_restitution`, :func:`edem_damping_restitution`.
* Rigid-body impulse theory with Coulomb friction:
  :func:`impulse_theory_sphere_wall`, :func:`impulse_theory_two_spheres`.
* Oblique impact of an elastic sphere with Coulomb friction:
  :func:`normalised_incidence`, :func:`gross_sliding_threshold`,
  :func:`oblique_impact_ode`, :func:`oblique_impact_wall_ode`.
* Chung & Ooi (2011) benchmarks: :data:`CHUNG_OOI_MATERIALS`,
  :data:`CHUNG_OOI_INPUTS`, :func:`chung_ooi_test1` ... :func:`chung_ooi_test8`
  (tests 1, 2, 3, 4, 7, 8).
* JKR adhesion in the EDEM convention: :func:`jkr_force`, :func:`jkr_overlap`,
  :func:`jkr_contact_radius`, :func:`jkr_pull_off_force`,
  :func:`jkr_zero_load_radius`, :func:`jkr_separation_overlap`,
  :func:`jkr_reference`, :func:`edem_documented_jkr`.

Sign conventions
----------------
Normal velocities are *approach* speeds (> 0 when the bodies move towards each
other). For a sphere on a wall the tangential centre velocity ``v_t`` and the
angular velocity ``omega`` are scalars in the plane of motion, with ``omega``
counted positive in the *forward-rolling* sense: the contact point moves at
``V_s = v_t - omega R`` relative to the wall, and rolling without slip is
``v_t = omega R``. (Plots in Chung & Ooi show the post-impact angular velocity
of test 4 as negative numbers because of their choice of axes; the magnitudes
are what is compared.)

Reference: C. Thornton, "Granular Dynamics, Contact Mechanics and Particle System
Simulations" (Springer 2015), ch. 2-4, for Hertz/Mindlin impact; K.L. Johnson,
"Contact Mechanics" (CUP 1985) for Hertz and JKR.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq
from scipy.special import beta as _beta_fn

__all__ = [
    "HERTZ_DURATION_INTEGRAL",
    "HERTZ_DURATION_CONSTANT",
    "EDEM_DAMPING_FACTOR",
    "effective_modulus",
    "effective_shear_modulus",
    "effective_radius",
    "effective_mass",
    "shear_modulus",
    "sphere_mass",
    "sphere_inertia",
    "rayleigh_time",
    "hertz_impact",
    "edem_beta",
    "damped_hertz_restitution",
    "beta_for_restitution",
    "edem_damping_restitution",
    "impulse_theory_sphere_wall",
    "impulse_theory_two_spheres",
    "tangential_stiffness_ratio",
    "normalised_incidence",
    "gross_sliding_threshold",
    "oblique_impact_ode",
    "oblique_impact_wall_ode",
    "CHUNG_OOI_MATERIALS",
    "CHUNG_OOI_INPUTS",
    "chung_ooi_test1",
    "chung_ooi_test2",
    "chung_ooi_test3",
    "chung_ooi_test4",
    "chung_ooi_test7",
    "chung_ooi_test8",
    "jkr_force",
    "jkr_overlap",
    "jkr_contact_radius",
    "jkr_pull_off_force",
    "jkr_zero_load_radius",
    "jkr_critical_radius",
    "jkr_separation_overlap",
    "jkr_reference",
    "edem_documented_jkr",
]

# ---------------------------------------------------------------------------
# Hertz constants
# ---------------------------------------------------------------------------

#: I = ∫_0^1 dx / sqrt(1 - x^{5/2}) = (2/5) B(2/5, 1/2) = (2/5) Γ(2/5) Γ(1/2) / Γ(9/10)
#: = 1.4716375921623523. Hertz contact duration t_c = 2 I δ_max / v.
HERTZ_DURATION_INTEGRAL = 0.4 * float(_beta_fn(0.4, 0.5))

#: t_c = C (m*² / (R* E*² v))^{1/5} with C = 2 I (15/16)^{2/5} = 2.8682656991953315
#: (the "2.868" of the literature).
HERTZ_DURATION_CONSTANT = 2.0 * HERTZ_DURATION_INTEGRAL * (15.0 / 16.0) ** 0.4

#: EDEM's damping prefactor 2 sqrt(5/6): F_d = -2 sqrt(5/6) β sqrt(S m*) v.
EDEM_DAMPING_FACTOR = 2.0 * math.sqrt(5.0 / 6.0)


# ---------------------------------------------------------------------------
# Effective properties
# ---------------------------------------------------------------------------


def shear_modulus(E, nu):
    """Isotropic shear modulus G = E / (2 (1 + ν))."""
    return np.asarray(E, dtype=float) / (2.0 * (1.0 + np.asarray(nu, dtype=float)))


def sphere_mass(R, rho):
    """Mass of a solid sphere, m = (4/3) π R³ ρ."""
    return 4.0 / 3.0 * math.pi * np.asarray(R, dtype=float) ** 3 * np.asarray(rho, dtype=float)


def sphere_inertia(m, R):
    """Moment of inertia of a solid sphere about a diameter, I = (2/5) m R²."""
    return 0.4 * np.asarray(m, dtype=float) * np.asarray(R, dtype=float) ** 2


def effective_modulus(E1, nu1, E2=None, nu2=None):
    """Hertz effective (contact) modulus E*.

    1/E* = (1 - ν1²)/E1 + (1 - ν2²)/E2   (Johnson 1985, eq. 4.20);
    ``E2=None`` means a rigid wall: 1/E* = (1 - ν1²)/E1.
    """
    inv = (1.0 - np.asarray(nu1, dtype=float) ** 2) / np.asarray(E1, dtype=float)
    if E2 is not None:
        if nu2 is None:
            raise ValueError("nu2 is required when E2 is given")
        inv = inv + (1.0 - np.asarray(nu2, dtype=float) ** 2) / np.asarray(E2, dtype=float)
    return 1.0 / inv


def effective_shear_modulus(E1, nu1, E2=None, nu2=None):
    """Effective shear modulus G* in the EDEM (Hertz–Mindlin no-slip) convention.

    1/G* = (2 - ν1)/G1 + (2 - ν2)/G2 with G = E / (2 (1 + ν)); the Mindlin
    tangential stiffness is then S_t = 8 G* a (a = contact radius). ``E2=None``
    means a rigid wall: 1/G* = (2 - ν1)/G1. (EDEM Theory Reference Guide,
    "Hertz-Mindlin (no slip)"; Mindlin 1949.)
    """
    nu1 = np.asarray(nu1, dtype=float)
    inv = (2.0 - nu1) / shear_modulus(E1, nu1)
    if E2 is not None:
        if nu2 is None:
            raise ValueError("nu2 is required when E2 is given")
        nu2 = np.asarray(nu2, dtype=float)
        inv = inv + (2.0 - nu2) / shear_modulus(E2, nu2)
    return 1.0 / inv


def effective_radius(R1, R2=None):
    """R* = R1 R2 / (R1 + R2); ``R2=None`` (flat wall) gives R* = R1."""
    R1 = np.asarray(R1, dtype=float)
    if R2 is None:
        return R1
    R2 = np.asarray(R2, dtype=float)
    return R1 * R2 / (R1 + R2)


def effective_mass(m1, m2=None):
    """m* = m1 m2 / (m1 + m2); ``m2=None`` (infinitely heavy wall) gives m* = m1."""
    m1 = np.asarray(m1, dtype=float)
    if m2 is None:
        return m1
    m2 = np.asarray(m2, dtype=float)
    return m1 * m2 / (m1 + m2)


def rayleigh_time(R, rho, G, nu):
    """Rayleigh-wave time step T_R = π R sqrt(ρ/G) / (0.1631 ν + 0.8766).

    Time for a Rayleigh wave to cross a sphere's hemisphere (Ning & Ghadiri /
    Li, Xu & Thornton 2005; the usual DEM critical time step, EDEM uses a
    fraction of it).
    """
    R = np.asarray(R, dtype=float)
    return (
        math.pi
        * R
        * np.sqrt(np.asarray(rho, dtype=float) / np.asarray(G, dtype=float))
        / (0.1631 * np.asarray(nu, dtype=float) + 0.8766)
    )


# ---------------------------------------------------------------------------
# Hertz elastic normal impact
# ---------------------------------------------------------------------------


def hertz_impact(E_star, R_star, m_star, v):
    """Undamped Hertz normal impact at relative approach speed ``v``.

    Force law F = (4/3) E* sqrt(R*) δ^{3/2}; energy balance
    (1/2) m* v² = (8/15) E* sqrt(R*) δ_max^{5/2} gives (Johnson 1985, §11.4)::

        δ_max = (15 m* v² / (16 E* sqrt(R*)))^{2/5}
        F_max = (4/3) E* sqrt(R*) δ_max^{3/2}
        t_c   = 2 I δ_max / v,  I = ∫_0^1 dx/sqrt(1 - x^{5/2}) = (2/5) B(2/5, 1/2)
              = 2.868266 (m*² / (R* E*² v))^{1/5}

    (v(δ) = v sqrt(1 - (δ/δ_max)^{5/2}); the approach and the rebound are
    symmetric, so the peak is reached at t_c/2 and the rebound speed is v.)

    Returns ``dict(peak_force_N, peak_overlap_m, contact_duration_s,
    time_to_peak_s, rebound_speed_m_s)``.
    """
    E_star = np.asarray(E_star, dtype=float)
    R_star = np.asarray(R_star, dtype=float)
    m_star = np.asarray(m_star, dtype=float)
    v = np.asarray(v, dtype=float)
    delta_max = (15.0 * m_star * v**2 / (16.0 * E_star * np.sqrt(R_star))) ** 0.4
    f_max = 4.0 / 3.0 * E_star * np.sqrt(R_star) * delta_max**1.5
    t_c = 2.0 * HERTZ_DURATION_INTEGRAL * delta_max / v
    return {
        "peak_force_N": f_max,
        "peak_overlap_m": delta_max,
        "contact_duration_s": t_c,
        "time_to_peak_s": 0.5 * t_c,
        "rebound_speed_m_s": v,
    }


# ---------------------------------------------------------------------------
# Viscous damping of the Hertz contact and the restitution it produces
# ---------------------------------------------------------------------------


def edem_beta(e):
    """EDEM's damping ratio β = ln e / sqrt(ln² e + π²) (β = 0 for e = 1, β <= 0).

    Derived for a linear spring–dashpot, but with EDEM's Hertz damping
    F_d = -2 sqrt(5/6) β sqrt(S_n m*) v_n and an *unclamped* normal force (the
    force may turn attractive near separation, as in EDEM and jaxdem) it gives
    the input e exactly: :func:`edem_damping_restitution` returns e to ~1e-9
    (ODE tolerance) for e in [0.2, 1]. Clamping the force at zero (no
    attraction) would change this (Thornton, Cummins & Cleary 2013).
    """
    e = np.asarray(e, dtype=float)
    with np.errstate(divide="ignore"):
        le = np.log(e)
    return np.where(e >= 1.0, 0.0, le / np.sqrt(le**2 + math.pi**2))


def _normal_forces(x, u, damp):
    """Scaled Hertz force (δ in units of δ_max(v), t in δ_max/v, m* = 1).

    f_el = (5/4) x^{3/2}, k_n = d f_el/dx = (15/8) x^{1/2},
    f_n = f_el + damp sqrt(k_n) u  with damp = -2 sqrt(5/6) β.
    """
    xp = max(x, 0.0)
    f_el = 1.25 * xp**1.5
    k_n = 1.875 * math.sqrt(xp)
    return f_el, k_n, f_el + damp * math.sqrt(k_n) * u


_RTOL = 1e-10
_ATOL = 1e-13
_T_MAX = 200.0  # scaled time; an undamped impact lasts 2 I = 2.94


@lru_cache(maxsize=256)
def _normal_impact_scaled(damp):
    """Scaled damped Hertz impact (see :func:`_normal_forces`): (rebound u, contact time)."""

    def rhs(t, y):
        return [y[1], -_normal_forces(y[0], y[1], damp)[2]]

    def end(t, y):
        return y[0]

    end.terminal = True
    end.direction = -1
    sol = solve_ivp(rhs, (0.0, _T_MAX), [0.0, 1.0], method="DOP853", events=end, rtol=_RTOL, atol=_ATOL)
    if sol.t_events[0].size == 0:  # captured by the attractive damping force
        return 0.0, math.inf
    return float(sol.y_events[0][0][1]), float(sol.t_events[0][0])


def damped_hertz_restitution(beta):
    """Normal restitution of a Hertz contact with EDEM-form viscous damping.

    Model (EDEM Hertz–Mindlin, as in jaxdem; the force is *not* clamped, so it
    may be attractive at the end of the contact)::

        m* δ'' = -(4/3) E* sqrt(R*) δ^{3/2} + 2 sqrt(5/6) β sqrt(S_n m*) δ',
        S_n = 2 E* sqrt(R* δ)

    Scaling δ by δ_max(v) and t by δ_max/v removes E*, R*, m* and v: the
    restitution depends on β alone. Integrated with scipy ``solve_ivp``
    (DOP853, rtol 1e-10) until the overlap returns to zero.
    """
    damp = -EDEM_DAMPING_FACTOR * float(beta)
    if damp == 0.0:
        return 1.0
    return -_normal_impact_scaled(damp)[0]


@lru_cache(maxsize=256)
def beta_for_restitution(e):
    """β (<= 0) for which :func:`damped_hertz_restitution` equals ``e`` (brentq)."""
    e = float(e)
    if not 0.0 < e <= 1.0:
        raise ValueError("restitution must lie in (0, 1]")
    if e == 1.0:
        return 0.0
    lo = -0.05
    while damped_hertz_restitution(lo) > e:
        lo *= 2.0
        if lo < -50.0:
            raise ValueError(f"cannot reach restitution {e}")
    return brentq(lambda b: damped_hertz_restitution(b) - e, lo, 0.0, xtol=1e-14, rtol=1e-13)


def edem_damping_restitution(e):
    """Restitution actually produced by EDEM's damping with β = :func:`edem_beta` (e).

    EDEM (and jaxdem's Hertz–Mindlin law) sets β from the input e with the
    linear spring–dashpot formula. Returns the restitution this really gives for
    the (unclamped) damped Hertz contact, by ODE integration; it equals e to
    ~1e-9, i.e. the EDEM formula is exact for this model.
    """
    e = np.atleast_1d(np.asarray(e, dtype=float))
    out = np.array([damped_hertz_restitution(float(edem_beta(x))) for x in e])
    return out if out.size > 1 else float(out[0])


# ---------------------------------------------------------------------------
# Rigid-body impulse theory with Coulomb friction
# ---------------------------------------------------------------------------


def impulse_theory_sphere_wall(v_n, v_t, omega, R, m, mu, e, I=None):
    """Rigid-body impact of a sphere on a fixed wall with Coulomb friction.

    Inputs: approach speed ``v_n`` (> 0), tangential centre velocity ``v_t``,
    angular velocity ``omega`` (forward-rolling sense, see module docstring),
    radius, mass, friction coefficient, normal restitution, moment of inertia
    (default solid sphere (2/5) m R²). All may be numpy arrays (broadcast).

    Theory (Routh; Brach 1991; Thornton 2015 §4.2), K = 1 + m R²/I (7/2 for a
    solid sphere)::

        normal impulse      P_n = m (1 + e) v_n,   rebound speed e v_n
        contact slip        V_s = v_t - ω R
        stick impulse       P_stick = m V_s / K     (brings V_s to exactly 0)
        if |P_stick| <= μ P_n :  P_t = P_stick                 ("sticking")
        else                  :  P_t = μ P_n sign(V_s)         ("sliding")
        v_t' = v_t - P_t/m,   ω' = ω + P_t R / I,   V_s' = V_s - K P_t / m

    Sliding occurs iff |V_s| > K μ (1 + e) v_n. For a solid sphere without spin
    that is tanθ > (7/2) μ (1 + e); sticking then gives the "2/7 rule"
    v_t' = ω' R = (5/7) v_t; sliding gives v_t' = v_t - μ (1 + e) v_n and
    ω' R = (5/2) μ (1 + e) v_n. Impulses at the contact point conserve the
    angular momentum about that point, L = I ω + m R v_t (rolling sense).

    Returns dict with ``v_n_after`` (rebound speed, > 0 away from the wall),
    ``v_t_after``, ``omega_after``, ``slip_before``, ``slip_after``,
    ``normal_impulse``, ``tangential_impulse``, ``sliding`` (bool array).
    """
    v_n = np.asarray(v_n, dtype=float)
    v_t = np.asarray(v_t, dtype=float)
    omega = np.asarray(omega, dtype=float)
    R = np.asarray(R, dtype=float)
    m = np.asarray(m, dtype=float)
    I = sphere_inertia(m, R) if I is None else np.asarray(I, dtype=float)
    K = 1.0 + m * R**2 / I
    p_n = m * (1.0 + e) * v_n
    slip = v_t - omega * R
    p_stick = m * slip / K
    sliding = np.abs(p_stick) > mu * p_n
    p_t = np.where(sliding, mu * p_n * np.sign(slip), p_stick)
    v_t_after = v_t - p_t / m
    omega_after = omega + p_t * R / I
    return {
        "v_n_after": e * v_n,
        "v_t_after": v_t_after,
        "omega_after": omega_after,
        "slip_before": slip,
        "slip_after": v_t_after - omega_after * R,
        "normal_impulse": p_n,
        "tangential_impulse": p_t,
        "sliding": sliding,
    }


def impulse_theory_two_spheres(v1, w1, v2, w2, R1, R2, m1, m2, mu, e, I1=None, I2=None, normal=(1.0, 0.0, 0.0)):
    """Rigid-body collision of two spheres with Coulomb friction (3-D vectors).

    ``v1, w1, v2, w2``: centre and angular velocities, shape (..., 3);
    ``normal``: unit vector from centre 1 to centre 2 at impact (default +x).
    ``m2=None`` makes sphere 2 immovable (infinite mass and inertia). Moments of
    inertia default to solid spheres.

    Contact point: r1 = R1 n from centre 1, r2 = -R2 n from centre 2. Relative
    contact velocity u = (v1 + w1 × r1) - (v2 + w2 × r2); approach
    u_n = u·n (> 0), slip u_t = u - u_n n. Impulse J on sphere 1 (-J on 2)::

        J_n = -(1 + e) m* u_n n,                      m* = m1 m2 / (m1 + m2)
        J_stick = -M_t u_t,  1/M_t = 1/m1 + R1²/I1 + 1/m2 + R2²/I2
        J_t = J_stick if |J_stick| <= μ |J_n| else -μ |J_n| u_t/|u_t|
        v1' = v1 + J/m1,  w1' = w1 + r1 × J / I1,  v2' = v2 - J/m2,  w2' = w2 - r2 × J / I2

    Normal and tangential parts decouple for spheres (the normal impulse passes
    through both centres; a tangential impulse J_t changes the slip by J_t/M_t
    and leaves u_n unchanged), so this is the exact rigid-body result with
    Coulomb friction and no tangential restitution (Brach 1991; Thornton 2015).
    Linear momentum and the angular momentum about any fixed point are
    conserved. For two solid spheres M_t = m*/(7/2), so the sliding condition
    |u_t| > (7/2) μ (1 + e) u_n is the same as for a sphere on a wall.

    Returns dict ``v1, w1, v2, w2`` (after), ``normal_impulse``,
    ``tangential_impulse`` (vectors on sphere 1), ``slip_before``,
    ``slip_after`` (tangential contact velocity vectors), ``approach_speed``,
    ``sliding``.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    v1 = np.asarray(v1, dtype=float)
    w1 = np.asarray(w1, dtype=float)
    v2 = np.asarray(v2, dtype=float)
    w2 = np.asarray(w2, dtype=float)
    m1 = float(m1)
    I1 = float(sphere_inertia(m1, R1)) if I1 is None else float(I1)
    if m2 is None:
        inv_m2 = 0.0
        inv_I2 = 0.0
    else:
        m2 = float(m2)
        inv_m2 = 1.0 / m2
        inv_I2 = 1.0 / (float(sphere_inertia(m2, R2)) if I2 is None else float(I2))
    m_star = 1.0 / (1.0 / m1 + inv_m2)
    inv_mt = 1.0 / m1 + R1**2 / I1 + inv_m2 + R2**2 * inv_I2
    r1 = R1 * n
    r2 = -R2 * n
    u = (v1 + np.cross(w1, r1)) - (v2 + np.cross(w2, r2))
    u_n = np.sum(u * n, axis=-1)
    u_t = u - u_n[..., None] * n
    jn_mag = (1.0 + e) * m_star * u_n
    j_stick = -u_t / inv_mt
    stick_mag = np.linalg.norm(j_stick, axis=-1)
    sliding = stick_mag > mu * np.abs(jn_mag)
    scale = np.where(sliding, mu * np.abs(jn_mag) / np.where(stick_mag > 0, stick_mag, 1.0), 1.0)
    j_t = j_stick * scale[..., None]
    J = -jn_mag[..., None] * n + j_t
    v1a = v1 + J / m1
    w1a = w1 + np.cross(r1, J) / I1
    v2a = v2 - J * inv_m2
    w2a = w2 - np.cross(r2, J) * inv_I2
    ua = (v1a + np.cross(w1a, r1)) - (v2a + np.cross(w2a, r2))
    ua_t = ua - np.sum(ua * n, axis=-1)[..., None] * n
    return {
        "v1": v1a,
        "w1": w1a,
        "v2": v2a,
        "w2": w2a,
        "normal_impulse": -jn_mag[..., None] * n,
        "tangential_impulse": j_t,
        "slip_before": u_t,
        "slip_after": ua_t,
        "approach_speed": u_n,
        "sliding": sliding,
    }


# ---------------------------------------------------------------------------
# Oblique impact of an elastic sphere with Coulomb friction
# ---------------------------------------------------------------------------


def tangential_stiffness_ratio(E_star, G_star):
    """κ = S_t / S_n = 8 G* a / (2 E* a) = 4 G* / E*.

    For a sphere on a rigid wall (or two equal spheres) in the EDEM convention
    κ = 2 (1 - ν)/(2 - ν) (Mindlin 1949).
    """
    return 4.0 * np.asarray(G_star, dtype=float) / np.asarray(E_star, dtype=float)


def normalised_incidence(tan_theta, kappa, mu, e):
    """Normalised incidence ψ1 = κ tanθ / (μ (1 + e)), tanθ = V_s / V_n at the contact.

    With κ = 2 (1 - ν)/(2 - ν) this is the brief's/Thornton's
    ψ1 = 2 (1 - ν)/(2 - ν) · tanθ / (μ (1 + e)); for e = 1 it is half of Maw,
    Barber & Fawcett's (1976) ψ1 = κ tanθ / μ. In gross sliding the recoil is
    ψ2 = κ V_s' / (μ (1 + e) V_n) = ψ1 - κ K.
    """
    return kappa * np.asarray(tan_theta, dtype=float) / (mu * (1.0 + e))


def gross_sliding_threshold(kappa, e, K=3.5, tangential="total"):
    """Smallest ψ1 (:func:`normalised_incidence`) at which the contact slides throughout.

    * ``"rigid"``: rigid-body theory, ψ1 >= κ K (tanθ >= K μ (1 + e)).
    * ``"incremental"``: Hertz normal + incremental Mindlin spring
      dF_t = κ S_n dξ + Coulomb cap μ F_n (Maw et al. 1976; Thornton's DEM):
      ψ1 >= κ K - e/(1 + e). For e = 1 and Maw et al.'s normalisation κ tanθ/μ
      this reads 2κK - 1, i.e. their "4χ - 1" with χ = κK/2 (our reading of their
      notation).
    * ``"total"``: EDEM/jaxdem total-displacement spring F_t = 8 G* a ξ with the
      cap on the elastic Hertz load: ψ1 >= κ K - (2/3) e/(1 + e).

    Derivation (elastic models). Sliding throughout means |F_t| = μ F_n for the
    whole contact, so the slip decreases as V_s(t) = V_s - K μ P_n(t)/m*. The
    spring stays at the cap as long as the "trial" spring force moves outwards
    at least as fast as the cap: incremental, σ κ V_s >= μ δ'; total,
    σ V_s >= (2 μ /(3 κ)) δ' (because μ F_el / S_t = 2 μ δ /(3 κ)). Both are
    linear in the impulse and most restrictive at separation, where δ' = -e V_n
    and (with the cap on the elastic load) the impulse is exactly m*(1 + e) V_n,
    which gives the thresholds above (κ K >= 1, always true for a solid sphere).
    Checked against :func:`oblique_impact_ode` (onset of any sticking) to 1e-6
    for e = 1, 0.98 and 0.5, both spring forms, with EDEM damping.
    """
    if tangential == "rigid":
        return kappa * K
    if tangential == "incremental":
        return kappa * K - e / (1.0 + e)
    if tangential == "total":
        return kappa * K - 2.0 * e / (3.0 * (1.0 + e))
    raise ValueError(f"unknown tangential model {tangential!r}")


def _oblique_scaled(s0, kappa, mu, K, damp, tangential):
    """Scaled oblique impact; see :func:`oblique_impact_ode`. Returns (u_end, s_end, info)."""
    if s0 == 0.0 or mu == 0.0:
        u_end, t_end = _normal_impact_scaled(damp)
        return u_end, s0, {"stick_time": 0.0, "slip_time": t_end, "switches": 0, "contact_time": t_end}
    sign0 = 1.0 if s0 > 0 else -1.0
    s0 = abs(s0)
    total = tangential == "total"
    if tangential not in ("total", "incremental"):
        raise ValueError(f"unknown tangential model {tangential!r}")
    slip_rate = 2.0 * mu / (3.0 * kappa) if total else mu / kappa

    def rhs_stick(t, y):
        x, u, s, q = y
        f_el, k_n, f_n = _normal_forces(x, u, damp)
        f = kappa * k_n * q if total else q
        dq = s if total else kappa * k_n * s
        return [u, -f_n, -K * f, dq]

    def make_rhs_slip(sig):
        def rhs(t, y):
            x, u, s = y
            f_el, k_n, f_n = _normal_forces(x, u, damp)
            return [u, -f_n, -K * sig * mu * f_el]

        return rhs

    def end(t, y):
        return y[0]

    end.terminal = True
    end.direction = -1

    def ev_stick(t, y):  # leaving the friction cone
        x, u, s, q = y
        f_el, k_n, _ = _normal_forces(x, u, damp)
        f = kappa * k_n * q if total else q
        return abs(f) - mu * f_el

    ev_stick.terminal = True
    ev_stick.direction = 1

    def make_ev_slip(sig):
        def ev(t, y):  # trial spring force no longer pushes outwards
            return sig * y[2] / slip_rate - y[1]

        ev.terminal = True
        ev.direction = -1
        return ev

    # initial mode: both the cap and the spring start as δ^{3/2}
    sig = 1.0
    mode = "slip" if s0 > slip_rate else "stick"
    t = 0.0
    y = [0.0, 1.0, s0] + ([0.0] if mode == "stick" else [])
    info = {"stick_time": 0.0, "slip_time": 0.0, "switches": 0}
    skip = 0.0  # integrate this long without switch events (tangency at a switch)
    prev_y = None
    for _ in range(400):
        if mode == "stick":
            fun, ev_switch = rhs_stick, ev_stick
        else:
            fun, ev_switch = make_rhs_slip(sig), make_ev_slip(sig)
        if skip > 0.0:
            sol = solve_ivp(fun, (t, t + skip), y, method="DOP853", events=[end], rtol=_RTOL, atol=_ATOL)
            skip = 0.0
            if sol.t_events[0].size:
                t_end = sol.t_events[0][0]
                info[mode + "_time"] += t_end - t
                info["contact_time"] = t_end
                ye = sol.y_events[0][0]
                return ye[1], sign0 * ye[2], info
            info[mode + "_time"] += sol.t[-1] - t
            t, y = sol.t[-1], list(sol.y[:, -1])
            continue
        sol = solve_ivp(fun, (t, t + _T_MAX), y, method="DOP853", events=[end, ev_switch], rtol=_RTOL, atol=_ATOL)
        if sol.t_events[0].size:
            t_end = sol.t_events[0][0]
            info[mode + "_time"] += t_end - t
            ye = sol.y_events[0][0]
            info["contact_time"] = t_end
            return ye[1], sign0 * ye[2], info
        if not sol.t_events[1].size:
            raise RuntimeError("oblique impact ODE did not terminate")
        te = sol.t_events[1][0]
        ye = sol.y_events[1][0]
        if te - t < 1e-12:
            # the mode just entered is left at once: the switch was a tangency of the
            # cone; go back to the previous mode and step past it without events
            if prev_y is not None:
                mode = "slip" if mode == "stick" else "stick"
                y = prev_y
            skip = 1e-9
            continue
        info[mode + "_time"] += te - t
        info["switches"] += 1
        x, u, s = ye[0], ye[1], ye[2]
        prev_y = list(ye)
        if mode == "stick":
            f_el, k_n, _ = _normal_forces(x, u, damp)
            f = kappa * k_n * ye[3] if total else ye[3]
            sig = 1.0 if f >= 0 else -1.0
            mode = "slip"
            y = [x, u, s]
        else:
            # re-enter the cone on its boundary: F_t = σ μ F_el, i.e. for the total
            # form ξ = σ μ F_el / S_t = σ (2 μ / (3 κ)) δ
            f_el, k_n, _ = _normal_forces(x, u, damp)
            q = sig * 2.0 * mu * x / (3.0 * kappa) if total else sig * mu * f_el
            mode = "stick"
            y = [x, u, s, q]
        t = te
    raise RuntimeError("too many stick/slip switches")


def oblique_impact_ode(v_n, v_s, E_star, G_star, R_star, m_star, mu, e=1.0, K=3.5, tangential="total", damping="exact"):
    """Oblique impact of elastic spheres with a stick/slip tangential spring (numerical reference).

    Contact model (Hertz–Mindlin no-slip with Coulomb limit)::

        normal:      F_n = (4/3) E* sqrt(R*) δ^{3/2} - 2 sqrt(5/6) β sqrt(S_n m*) δ',
                     S_n = 2 E* a, a = sqrt(R* δ)   (not clamped, as EDEM/jaxdem)
        tangential:  S_t = 8 G* a = κ S_n,  κ = 4 G*/E*
                     "total"       F_t = S_t ξ, ξ' = V_s   (EDEM; jaxdem)
                     "incremental" F_t' = S_t V_s          (Mindlin–Deresiewicz
                                                            no-slip; Thornton, Yade)
                     |F_t| <= μ F_el (cap on the elastic Hertz load, as EDEM/jaxdem);
                     at the cap the spring is rescaled to the cap.
        motion:      m* δ'' = -F_n,  V_s' = -K F_t / m*

    ``K = m* (1/m1 + R1²/I1 + 1/m2 + R2²/I2)`` is 7/2 for a solid sphere on a
    wall and for two solid spheres. No tangential damping (jaxdem/EDEM add
    -2 sqrt(5/6) β sqrt(S_t m*) V_s to the trial force; it changes nothing in
    gross sliding and is O(|β|) = 0.6 % of the stick-phase force for e = 0.98). ``damping="exact"``
    chooses β so that the normal restitution is exactly ``e``
    (:func:`beta_for_restitution`); ``"edem"`` uses β = :func:`edem_beta` (e)
    like EDEM/jaxdem; the two agree to ~1e-9.

    Solved piecewise (stick / slip) with scipy ``solve_ivp`` (DOP853, rtol 1e-10)
    and event location of every stick↔slip transition, in units where
    δ_max(v_n) = 1, v_n = 1, m* = 1. Exact results it reproduces: gross sliding
    gives tangential impulse μ m* (1 + e) v_n (the damping impulse integrates
    to zero over a contact that starts and ends at δ = 0, so ∫F_el dt = m*(1+e)v_n).

    Returns dict: ``restitution`` (normal), ``slip_after`` (V_s'),
    ``tangential_impulse`` (on the sphere, opposing the initial slip when > 0),
    ``stick_fraction`` (fraction of the contact time spent sticking),
    ``switches``, ``contact_duration_s``.
    """
    kappa = float(tangential_stiffness_ratio(E_star, G_star))
    if damping == "exact":
        beta = beta_for_restitution(float(e))
    elif damping == "edem":
        beta = float(edem_beta(e))
    else:
        raise ValueError("damping must be 'exact' or 'edem'")
    damp = -EDEM_DAMPING_FACTOR * beta
    s0 = float(v_s) / float(v_n)
    u_end, s_end, info = _oblique_scaled(s0, kappa, float(mu), float(K), damp, tangential)
    delta0 = float(hertz_impact(E_star, R_star, m_star, v_n)["peak_overlap_m"])
    t0 = delta0 / float(v_n)
    dur = info.get("contact_time", info["stick_time"] + info["slip_time"])
    return {
        "restitution": float(-u_end),
        "slip_after": float(s_end * float(v_n)),
        "tangential_impulse": float(m_star) * (float(v_s) - float(s_end) * float(v_n)) / float(K),
        "stick_fraction": float(info["stick_time"] / dur) if dur > 0 else 0.0,
        "switches": int(info["switches"]),
        "contact_duration_s": float(dur * t0),
        "beta": float(beta),
    }


def oblique_impact_wall_ode(
    v_n, v_t, omega, R, m, E_star, G_star, mu, e=1.0, I=None, tangential="total", damping="exact"
):
    """:func:`oblique_impact_ode` for a sphere on a fixed wall, in centre velocities.

    Same sign conventions as :func:`impulse_theory_sphere_wall`. Returns dict
    ``v_n_after`` (rebound speed), ``v_t_after``, ``omega_after``,
    ``slip_after``, ``stick_fraction``, ``switches``.
    """
    I = float(sphere_inertia(m, R)) if I is None else float(I)
    K = 1.0 + m * R**2 / I
    slip = v_t - omega * R
    res = oblique_impact_ode(v_n, slip, E_star, G_star, R, m, mu, e=e, K=K, tangential=tangential, damping=damping)
    p_t = res["tangential_impulse"]
    return {
        "v_n_after": res["restitution"] * v_n,
        "v_t_after": v_t - p_t / m,
        "omega_after": omega + p_t * R / I,
        "slip_after": res["slip_after"],
        "stick_fraction": res["stick_fraction"],
        "switches": res["switches"],
    }


# ---------------------------------------------------------------------------
# Chung & Ooi (2011) benchmarks
# ---------------------------------------------------------------------------

#: Materials of Chung & Ooi (2011), Granular Matter 13:643–656: E [Pa], ν, ρ [kg/m³].
#: Tests 1–4 values are those of the paper as reproduced consistently by the Yade
#: (Angelidakis, Chareyre & Caulk 2023) and Kratos benchmark scripts; our Hertz
#: results for tests 1–2 match the paper's force curves (digitised) to ~1 %.
#: Aluminium alloy appears with ν = 0.30 in test 2 and ν = 0.33 (ρ = 2700) in
#: tests 4–8; copper and nylon (tests 7–8) are taken from reproductions of the
#: benchmark (PySPH examples), not from the paper itself.
CHUNG_OOI_MATERIALS = {
    "glass": {"E": 4.8e10, "nu": 0.20, "rho": 2800.0},
    "limestone": {"E": 2.0e10, "nu": 0.25, "rho": 2500.0},
    "aluminium_alloy_test2": {"E": 7.0e10, "nu": 0.30, "rho": 2699.0},
    "magnesium_alloy": {"E": 4.0e10, "nu": 0.35, "rho": 1800.0},
    "aluminium_oxide": {"E": 3.8e11, "nu": 0.23, "rho": 4000.0},
    "cast_iron": {"E": 1.0e11, "nu": 0.25, "rho": 7000.0},
    "aluminium_alloy": {"E": 7.0e10, "nu": 0.33, "rho": 2700.0},
    "copper": {"E": 1.2e11, "nu": 0.35, "rho": 8900.0},
    "nylon": {"E": 2.5e9, "nu": 0.40, "rho": 1000.0},
}

#: Input sets. ``speed`` is each sphere's speed (test 1: ±10 m/s, relative 20 m/s).
#: ``source`` says how sure the inputs are.
CHUNG_OOI_INPUTS = {
    1: {
        "title": "Elastic normal impact of two identical spheres",
        "materials": ("glass", "limestone"),
        "radius": 0.010,
        "speed": 10.0,
        "source": "paper (confirmed by Yade/Kratos scripts and the paper's force curves)",
    },
    2: {
        "title": "Elastic normal impact of a sphere with a rigid plane",
        "materials": ("aluminium_alloy_test2", "magnesium_alloy"),
        "radius": 0.10,
        "speed": 0.2,
        "source": "paper (confirmed by Yade/Kratos scripts and the paper's force curves)",
    },
    3: {
        "title": "Normal contact with different coefficients of restitution",
        "materials": ("aluminium_oxide", "cast_iron"),
        "radius": 0.0025,
        "speed": 3.9,
        "restitution": (0.2, 0.4, 0.6, 0.8, 1.0),
        "source": "paper (Yade/Kratos scripts)",
    },
    4: {
        "title": "Oblique impact of a sphere with a rigid plane, constant speed, varying incidence",
        "materials": ("aluminium_oxide", "aluminium_alloy"),
        "radius": 0.0025,
        "speed": 3.9,
        "friction": 0.092,
        "restitution": 0.98,
        "incidence_deg": tuple(range(5, 90, 5)),
        "source": "paper (Yade/Kratos scripts; digitised results agree with the gross-sliding theory)",
    },
    7: {
        "title": "Impact of two identical spheres, constant normal speed, equal and opposite spins",
        "materials": ("aluminium_alloy", "copper"),
        "radius": 0.10,
        "speed": 0.2,
        "friction": 0.4,
        "restitution": 0.5,
        "omega": "ω = (0.2/0.1) tan θ, θ = 5°..85° (0.175..22.9 rad/s); ω1 = +ω, ω2 = -ω about the same axis",
        "source": "reconstructed from the Kratos benchmark script and the PySPH reproduction; not checked "
        "against the paper text",
    },
    8: {
        "title": "Impact of two differently sized spheres, constant normal speed, varying spin",
        "materials": ("aluminium_alloy", "nylon"),
        "radius": 0.10,
        "radius_2": 0.50,
        "speed": 0.2,
        "friction": 0.4,
        "restitution": 0.5,
        "source": "partly defined here: sphere 1 (R = 0.1 m, 0.2 m/s, spin ω = V_s/R so the slip comes from "
        "spin alone, Kratos) hits a sphere of R2 = 5 R1 at rest (PySPH); the normalised rigid-body "
        "result does not depend on R2 or m2",
    },
}


def _material(name):
    try:
        return CHUNG_OOI_MATERIALS[name]
    except KeyError:
        raise ValueError(f"unknown Chung & Ooi material {name!r}; known: {sorted(CHUNG_OOI_MATERIALS)}") from None


def chung_ooi_test1(material="glass"):
    """Chung & Ooi test 1: two identical spheres, R = 0.010 m, ±10 m/s head-on.

    E* = E/(2 (1 - ν²)), R* = R/2, m* = m/2, v = 20 m/s relative;
    reference = :func:`hertz_impact`. (glass: F_max = 10.70 kN, δ_max = 274.1 µm,
    t_c = 40.34 µs; limestone: 7.108 kN, 368.3 µm, 54.20 µs.)
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[1]
    R = inp["radius"]
    m = float(sphere_mass(R, p["rho"]))
    E_star = float(effective_modulus(p["E"], p["nu"], p["E"], p["nu"]))
    R_star = float(effective_radius(R, R))
    m_star = float(effective_mass(m, m))
    v = 2.0 * inp["speed"]
    out = {k: float(val) for k, val in hertz_impact(E_star, R_star, m_star, v).items()}
    out.update(E_star=E_star, R_star=R_star, m_star=m_star, relative_speed=v, mass=m, radius=R, **p)
    return out


def chung_ooi_test2(material="aluminium_alloy_test2"):
    """Chung & Ooi test 2: sphere R = 0.10 m on a rigid plane at 0.2 m/s.

    Wall rigid: E* = E/(1 - ν²), R* = R, m* = m; reference = :func:`hertz_impact`.
    (Al alloy: F_max = 11.37 kN, δ_max = 49.72 µm, t_c = 731.7 µs; Mg alloy:
    7.233 kN, 52.12 µm, 767.1 µs.) ``material`` may also be "aluminium_alloy"
    (ν = 0.33 variant).
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[2]
    R = inp["radius"]
    m = float(sphere_mass(R, p["rho"]))
    E_star = float(effective_modulus(p["E"], p["nu"]))
    v = inp["speed"]
    out = {k: float(val) for k, val in hertz_impact(E_star, R, m, v).items()}
    out.update(E_star=E_star, R_star=R, m_star=m, relative_speed=v, mass=m, radius=R, **p)
    return out


def chung_ooi_test3(material="aluminium_oxide", restitution=None):
    """Chung & Ooi test 3: R = 2.5 mm sphere, 3.9 m/s normal impact on a rigid wall.

    Reference: rebound speed e v for each input restitution e (0.2 ... 1.0); the
    simulated restitution must equal the input one. Also returned:
    ``edem_damping_restitution`` — what a Hertz contact damped with EDEM's
    β = ln e/sqrt(ln² e + π²) really gives (so a code using that β shows this
    value rather than e), and the undamped Hertz quantities.
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[3]
    e = np.asarray(inp["restitution"] if restitution is None else restitution, dtype=float)
    R = inp["radius"]
    v = inp["speed"]
    m = float(sphere_mass(R, p["rho"]))
    E_star = float(effective_modulus(p["E"], p["nu"]))
    hz = hertz_impact(E_star, R, m, v)
    return {
        "restitution": e,
        "rebound_speed_m_s": e * v,
        "edem_damping_restitution": np.atleast_1d(edem_damping_restitution(e)),
        "edem_beta": edem_beta(e),
        "impact_speed_m_s": v,
        "elastic_peak_force_N": float(hz["peak_force_N"]),
        "elastic_contact_duration_s": float(hz["contact_duration_s"]),
        "E_star": E_star,
        "mass": m,
        "radius": R,
        **p,
    }


def chung_ooi_test4(
    material="aluminium_oxide", incidence_deg=None, mu=None, e=None, tangential="total", damping="exact"
):
    """Chung & Ooi test 4: oblique impact on a rigid wall at 3.9 m/s, varying incidence.

    Inputs (paper): R = 2.5 mm, |v| = 3.9 m/s, θ = 5°..85° from the wall normal,
    μ = 0.092, e = 0.98, aluminium oxide (also aluminium alloy, ν = 0.33), no
    initial spin; wall rigid: E* = E/(1 - ν²), G* = G/(2 - ν),
    κ = 4G*/E* = 2(1 - ν)/(2 - ν), K = 7/2.

    Quantities reported by the paper (and by the Yade/Kratos scripts):
    tangential coefficient of restitution of the *centre* velocity
    e_t = v_t'/v_t, post-impact angular velocity ω', and the rebound angle of the
    *contact patch* (contact-point velocity), tan θ' = V_s'/v_n'. We also
    return the centre-velocity rebound angle.

    Regimes, with ψ1 = κ tanθ / (μ (1 + e)) (:func:`normalised_incidence`):

    * gross sliding, ψ1 >= :func:`gross_sliding_threshold` (κK - (2/3) e/(1+e)
      for the total-form spring, θ >= 29.62° for Al oxide; κK - e/(1+e) for the
      incremental one, θ >= 28.10°), exact and independent of the tangential
      stiffness::

          e_t = 1 - μ (1 + e) / tanθ
          ω' R = (mR²/I) μ (1 + e) v_n = (5/2) μ (1 + e) v_n
          tan θ'_patch = (tanθ - K μ (1 + e)) / e,   ψ2 = ψ1 - κ K

    * below it the contact sticks for part of the impact and the result depends
      on the tangential compliance: reference = :func:`oblique_impact_wall_ode`
      (Hertz–Mindlin no-slip, ``tangential`` "total" = EDEM/jaxdem spring,
      "incremental" = Mindlin–Deresiewicz/Thornton). The rigid-body theory
      (sticking: e_t = 5/7, ω'R = (5/7) v_t, θ'_patch = 0 below
      tanθ = K μ (1 + e), i.e. 32.5° for Al oxide) is returned as ``*_rigid``
      for comparison; the elastic theory (Maw, Barber & Fawcett 1976) instead
      lets the contact point reverse (negative patch angles) at small incidence.

    Main keys (``tangential_restitution``, ``rebound_angular_velocity_rad_s``,
    ``rebound_angle_deg``) come from the ODE, which equals the closed form in the
    gross-sliding regime (tested to 1e-7); ``*_sliding_theory`` holds the closed form
    everywhere (valid only where ``regime == "gross_sliding"``).
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[4]
    mu = inp["friction"] if mu is None else mu
    e = inp["restitution"] if e is None else e
    theta = np.asarray(inp["incidence_deg"] if incidence_deg is None else incidence_deg, dtype=float)
    R = inp["radius"]
    speed = inp["speed"]
    m = float(sphere_mass(R, p["rho"]))
    I = float(sphere_inertia(m, R))
    K = 1.0 + m * R**2 / I
    E_star = float(effective_modulus(p["E"], p["nu"]))
    G_star = float(effective_shear_modulus(p["E"], p["nu"]))
    kappa = float(tangential_stiffness_ratio(E_star, G_star))
    rad = np.radians(theta)
    v_n = speed * np.cos(rad)
    v_t = speed * np.sin(rad)
    tan_t = np.tan(rad)
    psi1 = normalised_incidence(tan_t, kappa, mu, e)
    psi_gs = gross_sliding_threshold(kappa, e, K, tangential)
    regime = np.where(psi1 >= psi_gs, "gross_sliding", "partial_slip")

    rigid = impulse_theory_sphere_wall(v_n, v_t, 0.0, R, m, mu, e, I)
    et_slide = 1.0 - mu * (1.0 + e) / tan_t
    w_slide = (m * R**2 / I) * mu * (1.0 + e) * v_n / R
    patch_slide = np.degrees(np.arctan((tan_t - K * mu * (1.0 + e)) / e))

    et, w, patch, centre, stick = [], [], [], [], []
    for vn, vt in zip(v_n, v_t, strict=True):
        r = oblique_impact_wall_ode(vn, vt, 0.0, R, m, E_star, G_star, mu, e, I, tangential, damping)
        et.append(r["v_t_after"] / vt)
        w.append(r["omega_after"])
        patch.append(math.degrees(math.atan2(r["slip_after"], r["v_n_after"])))
        centre.append(math.degrees(math.atan2(r["v_t_after"], r["v_n_after"])))
        stick.append(r["stick_fraction"])
    return {
        "incidence_deg": theta,
        "v_n": v_n,
        "v_t": v_t,
        "psi1": psi1,
        "psi_gross_sliding": psi_gs,
        "psi_rigid_sliding": kappa * K,
        "regime": regime,
        "tangential_restitution": np.array(et),
        "rebound_angular_velocity_rad_s": np.array(w),
        "rebound_angle_deg": np.array(patch),
        "rebound_angle_centre_deg": np.array(centre),
        "stick_fraction": np.array(stick),
        "tangential_restitution_sliding_theory": et_slide,
        "rebound_angular_velocity_sliding_theory": w_slide,
        "rebound_angle_sliding_theory_deg": patch_slide,
        "tangential_restitution_rigid": rigid["v_t_after"] / v_t,
        "rebound_angular_velocity_rigid": rigid["omega_after"],
        "rebound_angle_rigid_deg": np.degrees(np.arctan2(rigid["slip_after"], rigid["v_n_after"])),
        "rigid_regime": np.where(rigid["sliding"], "sliding", "sticking"),
        "kappa": kappa,
        "K": K,
        "E_star": E_star,
        "G_star": G_star,
        "mass": m,
        "radius": R,
        "friction": mu,
        "restitution": e,
        **p,
    }


def chung_ooi_test7(material="aluminium_alloy", omega=None, spin="opposite"):
    """Chung & Ooi test 7: two identical spheres, ±0.2 m/s head-on, spinning.

    Reconstructed inputs (see :data:`CHUNG_OOI_INPUTS`): R = 0.1 m, centres on
    the x axis (sphere 1 at -x moving +x, sphere 2 at +x moving -x, 0.2 m/s
    each), spins about z: ω1 = +ω, ω2 = -ω (``spin="opposite"``), with
    ω = 2 tan θ rad/s, θ = 5°..85°; μ = 0.4, e = 0.5.

    With equal and opposite spins both contact points move with the same
    velocity ω R (ŷ): there is no slip, hence no friction, and rigid-body theory
    (:func:`impulse_theory_two_spheres`) gives ω' = ω, zero tangential centre
    velocity and normal velocities ∓ e·0.2 m/s — which is also what the paper's
    plotted results show (post-impact tangential velocity ≈ 0 over 0–23 rad/s).
    ``spin="same"`` (ω2 = +ω, defined here) gives slip 2ωR and exercises the
    sliding/sticking branches: sliding iff 2ωR > (7/2) μ (1 + e)·0.4.

    Returns arrays for sphere 1: ``initial_angular_velocity_rad_s``,
    ``final_angular_velocity_rad_s`` (z), ``final_tangential_velocity_m_s``
    (y), ``final_normal_velocity_m_s`` (x), ``sliding``; and for sphere 2
    ``final_angular_velocity_2_rad_s``, ``final_tangential_velocity_2_m_s``.
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[7]
    R, v = inp["radius"], inp["speed"]
    mu, e = inp["friction"], inp["restitution"]
    if omega is None:
        omega = (v / R) * np.tan(np.radians(np.arange(5.0, 90.0, 5.0)))
    omega = np.asarray(omega, dtype=float)
    m = float(sphere_mass(R, p["rho"]))
    z = np.zeros_like(omega)
    v1 = np.stack([z + v, z, z], axis=-1)
    v2 = np.stack([z - v, z, z], axis=-1)
    w1 = np.stack([z, z, omega], axis=-1)
    s2 = -1.0 if spin == "opposite" else 1.0
    if spin not in ("opposite", "same"):
        raise ValueError("spin must be 'opposite' or 'same'")
    w2 = np.stack([z, z, s2 * omega], axis=-1)
    r = impulse_theory_two_spheres(v1, w1, v2, w2, R, R, m, m, mu, e)
    return {
        "initial_angular_velocity_rad_s": omega,
        "final_angular_velocity_rad_s": r["w1"][..., 2],
        "final_tangential_velocity_m_s": r["v1"][..., 1],
        "final_normal_velocity_m_s": r["v1"][..., 0],
        "final_angular_velocity_2_rad_s": r["w2"][..., 2],
        "final_tangential_velocity_2_m_s": r["v2"][..., 1],
        "sliding": r["sliding"],
        "mass": m,
        "radius": R,
        "friction": mu,
        "restitution": e,
        **p,
    }


def chung_ooi_test8(material="aluminium_alloy", incidence_deg=None, radius_2=None, fixed_second=False):
    """Chung & Ooi test 8: spinning sphere hitting a larger sphere at rest.

    Definition used (partly our own, see :data:`CHUNG_OOI_INPUTS`): sphere 1
    (R1 = 0.1 m) moves at V_n = 0.2 m/s along +x towards sphere 2 (R2 = 0.5 m,
    same material, at rest; ``fixed_second=True`` makes it immovable) with zero
    tangential centre velocity and spin ω_z = V_s/R1, so that its contact point
    slips at V_s = V_n tanθ (ŷ), θ = 85°..5°; μ = 0.4, e = 0.5.

    Rigid-body theory (:func:`impulse_theory_two_spheres`) in the normalised
    form of the benchmark (Kratos' "special quantity"), with
    x = K μ (1 + e) V_n / V_s and K = 7/2 for two solid spheres of any sizes::

        x < 1 (sliding):  β = V_s'/V_s = 1 - x,  V_s'/V_n' = (V_s - K μ (1+e) V_n)/(e V_n)
        x >= 1 (sticking): β = 0,  V_s' = 0

    Returns ``tan_incidence`` (V_s/V_n), ``normalised_inverse_incidence`` (x),
    ``contact_tangential_restitution`` (β), ``tan_recoil`` (V_s'/V_n'), and
    sphere 1's ``final_tangential_velocity_m_s``, ``final_angular_velocity_rad_s``,
    ``final_normal_velocity_m_s``, ``sliding``.
    """
    p = _material(material)
    inp = CHUNG_OOI_INPUTS[8]
    R1 = inp["radius"]
    R2 = inp["radius_2"] if radius_2 is None else radius_2
    V_n = inp["speed"]
    mu, e = inp["friction"], inp["restitution"]
    theta = np.asarray(np.arange(85.0, 0.0, -5.0) if incidence_deg is None else incidence_deg, dtype=float)
    V_s = V_n * np.tan(np.radians(theta))
    m1 = float(sphere_mass(R1, p["rho"]))
    m2 = None if fixed_second else float(sphere_mass(R2, p["rho"]))
    z = np.zeros_like(V_s)
    v1 = np.stack([z + V_n, z, z], axis=-1)
    w1 = np.stack([z, z, V_s / R1], axis=-1)
    zero = np.zeros_like(v1)
    r = impulse_theory_two_spheres(v1, w1, zero, zero, R1, R2, m1, m2, mu, e)
    slip_after = r["slip_after"][..., 1]
    K = 3.5
    return {
        "incidence_deg": theta,
        "tan_incidence": V_s / V_n,
        "normalised_inverse_incidence": K * mu * (1.0 + e) * V_n / V_s,
        "contact_tangential_restitution": slip_after / V_s,
        "tan_recoil": slip_after / (e * V_n),
        "final_tangential_velocity_m_s": r["v1"][..., 1],
        "final_angular_velocity_rad_s": r["w1"][..., 2],
        "final_normal_velocity_m_s": r["v1"][..., 0],
        "sliding": r["sliding"],
        "mass": m1,
        "radius": R1,
        "radius_2": R2,
        "friction": mu,
        "restitution": e,
        **p,
    }


# ---------------------------------------------------------------------------
# JKR adhesion, EDEM convention
# ---------------------------------------------------------------------------
#
# jaxdem's γ is EDEM's "surface energy" γ, used unchanged. EDEM's force law
#     F(a) = 4 E* a³ / (3 R*) - 4 sqrt(π γ E*) a^{3/2},   δ(a) = a²/R* - sqrt(4 π γ a / E*)
# is classical JKR (Johnson, Kendall & Roberts 1971, Proc. R. Soc. A 324:301;
# Johnson 1985 §5.5: F = 4E*a³/(3R) - sqrt(8π w E* a³), δ = a²/R - sqrt(2π w a/E*))
# with work of adhesion w = 2γ (γ per surface, w = γ1 + γ2 - γ12 = 2γ).


def jkr_force(a, gamma, R_star, E_star):
    """JKR normal force (repulsive > 0) at contact radius a: 4E*a³/(3R*) - 4 sqrt(πγE*) a^{3/2}."""
    a = np.asarray(a, dtype=float)
    return 4.0 * E_star * a**3 / (3.0 * R_star) - 4.0 * np.sqrt(math.pi * gamma * E_star) * a**1.5


def jkr_overlap(a, gamma, R_star, E_star):
    """JKR overlap at contact radius a: δ(a) = a²/R* - sqrt(4 π γ a / E*) (< 0: apart)."""
    a = np.asarray(a, dtype=float)
    return a**2 / R_star - np.sqrt(4.0 * math.pi * gamma * a / E_star)


def jkr_pull_off_force(gamma, R_star):
    """Magnitude of the force-controlled pull-off force, 3 π γ R* (= 1.5 π w R*).

    It is -min_a F(a), reached at a_f = (9 π γ R*² / (4 E*))^{1/3} (independent of E*).
    """
    return 3.0 * math.pi * gamma * R_star


def jkr_zero_load_radius(gamma, R_star, E_star):
    """Contact radius at zero load, F(a0) = 0: a0 = (9 π γ R*² / E*)^{1/3}."""
    return (9.0 * math.pi * gamma * R_star**2 / E_star) ** (1.0 / 3.0)


def jkr_critical_radius(gamma, R_star, E_star):
    """a_c = (π γ R*² / (4 E*))^{1/3}: where dδ/da = 0 (displacement-controlled separation)."""
    return (math.pi * gamma * R_star**2 / (4.0 * E_star)) ** (1.0 / 3.0)


def jkr_separation_overlap(gamma, R_star, E_star):
    """δ_c = min_a δ(a) = δ(a_c) = -3 a_c² / R* (most negative overlap with a JKR contact).

    The force there is F(a_c) = -(5/3) π γ R* (classical -(5/6) π w R*).
    """
    a_c = jkr_critical_radius(gamma, R_star, E_star)
    return float(jkr_overlap(a_c, gamma, R_star, E_star))


def _jkr_radius_scalar(delta, gamma, R_star, E_star):
    a_c = jkr_critical_radius(gamma, R_star, E_star)
    d_c = jkr_separation_overlap(gamma, R_star, E_star) if gamma > 0 else 0.0
    if delta < d_c:
        return math.nan
    if delta == d_c:
        return a_c

    def g(a):
        return float(jkr_overlap(a, gamma, R_star, E_star)) - delta

    hi = max(2.0 * a_c, math.sqrt(R_star * max(delta, 0.0)), 1e-300)
    while g(hi) <= 0.0:
        hi *= 2.0
    return brentq(g, a_c, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps, maxiter=500)


def jkr_contact_radius(delta, gamma, R_star, E_star):
    """Contact radius on the stable JKR branch (a >= a_c) for overlap δ; NaN below δ_c.

    Solves δ(a) = δ with scipy ``brentq`` on [a_c, a_hi] (δ(a) increases
    monotonically for a > a_c).
    """
    d = np.asarray(delta, dtype=float)
    out = np.vectorize(lambda x: _jkr_radius_scalar(float(x), gamma, R_star, E_star), otypes=[float])(d)
    return out if out.ndim else float(out)


def jkr_reference(gamma, R_star, E_star):
    """Summary of the JKR reference values (EDEM convention, classical w = 2γ).

    Returns dict: ``work_of_adhesion`` (2γ), ``pull_off_force_N`` (3πγR*,
    magnitude, force control), ``pull_off_radius_m`` (a_f), ``zero_load_radius_m``
    (a0), ``zero_load_overlap_m`` (δ(a0) = a0²/(3R*)), ``critical_radius_m``
    (a_c), ``separation_overlap_m`` (δ_c = -3a_c²/R*), ``separation_force_N``
    (F(a_c) = -(5/3)πγR*).
    """
    a0 = jkr_zero_load_radius(gamma, R_star, E_star)
    a_c = jkr_critical_radius(gamma, R_star, E_star)
    a_f = (9.0 * math.pi * gamma * R_star**2 / (4.0 * E_star)) ** (1.0 / 3.0)
    return {
        "work_of_adhesion": 2.0 * gamma,
        "pull_off_force_N": jkr_pull_off_force(gamma, R_star),
        "pull_off_radius_m": a_f,
        "zero_load_radius_m": a0,
        "zero_load_overlap_m": float(jkr_overlap(a0, gamma, R_star, E_star)),
        "critical_radius_m": a_c,
        "separation_overlap_m": jkr_separation_overlap(gamma, R_star, E_star),
        "separation_force_N": float(jkr_force(a_c, gamma, R_star, E_star)),
    }


def edem_documented_jkr(gamma, R_star, E_star):
    """Values printed in EDEM's documentation ("Hertz-Mindlin with JKR"), for comparison.

    EDEM states::

        F_pullout = (3/2) π γ R*
        δ_c = a_c²/R* - sqrt(4 π γ a_c / E*),  a_c = [9 π γ R*² / (2 E*) · (3/4 - 1/√2)]^{1/3}

    Neither follows from EDEM's own force law: its minimum force is -3 π γ R*
    (:func:`jkr_pull_off_force`), a factor 2 larger in magnitude — the stated
    value is the classical JKR pull-off 1.5 π w R* with w = γ instead of the
    w = 2γ that the force law implies; and min_a δ(a) is reached at
    a_c = (π γ R*²/(4E*))^{1/3}, not at EDEM's a_c. jaxdem simulates the force
    law (γ unchanged from EDEM inputs), so compare simulations with
    :func:`jkr_reference`, not with these numbers.

    Returns dict ``pull_off_force_N``, ``critical_radius_m``,
    ``separation_overlap_m`` (EDEM's formulas) and the ratios to the force-law
    values (``pull_off_ratio`` = 0.5, ``critical_radius_ratio``).
    """
    F = 1.5 * math.pi * gamma * R_star
    a_c = (9.0 * math.pi * gamma * R_star**2 / (2.0 * E_star) * (0.75 - 1.0 / math.sqrt(2.0))) ** (1.0 / 3.0)
    d_c = float(jkr_overlap(a_c, gamma, R_star, E_star))
    return {
        "pull_off_force_N": F,
        "critical_radius_m": a_c,
        "separation_overlap_m": d_c,
        "pull_off_ratio": F / jkr_pull_off_force(gamma, R_star),
        "critical_radius_ratio": a_c / jkr_critical_radius(gamma, R_star, E_star),
    }
