"""Tests of the closed-form references in jaxdem.verify.theory.

Each test states its tolerance and why. Cross-checks are independent: numerical
integration (scipy solve_ivp / quad / minimize_scalar) of the underlying
equations, conservation laws, or values digitised from Chung & Ooi (2011).
"""

import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.optimize import minimize_scalar

from jaxdem.verify import theory as T

# ---------------------------------------------------------------------------
# effective properties
# ---------------------------------------------------------------------------


def test_effective_properties():
    # exact algebra: tolerance = a few ulps
    E, nu = 7.0e10, 0.3
    G = E / (2 * (1 + nu))
    assert T.effective_modulus(E, nu) == pytest.approx(E / (1 - nu**2), rel=1e-14)
    assert T.effective_modulus(E, nu, E, nu) == pytest.approx(E / (2 * (1 - nu**2)), rel=1e-14)
    # a very stiff second body tends to the rigid-wall value (1e-9: E2 = 1e9 E1)
    assert T.effective_modulus(E, nu, 1e9 * E, nu) == pytest.approx(T.effective_modulus(E, nu), rel=1e-8)
    assert T.effective_shear_modulus(E, nu) == pytest.approx(G / (2 - nu), rel=1e-14)
    assert T.effective_shear_modulus(E, nu, E, nu) == pytest.approx(G / (2 * (2 - nu)), rel=1e-14)
    # Mindlin stiffness ratio for a sphere on a rigid wall: 4G*/E* = 2(1-ν)/(2-ν)
    kappa = T.tangential_stiffness_ratio(T.effective_modulus(E, nu), T.effective_shear_modulus(E, nu))
    assert kappa == pytest.approx(2 * (1 - nu) / (2 - nu), rel=1e-14)
    assert T.effective_radius(0.1) == 0.1
    assert T.effective_radius(0.1, 0.1) == pytest.approx(0.05, rel=1e-15)
    assert T.effective_mass(2.0) == 2.0
    assert T.effective_mass(2.0, 2.0) == pytest.approx(1.0, rel=1e-15)


def test_rayleigh_time():
    # direct evaluation of the formula (1e-14: same arithmetic)
    R, rho, E, nu = 0.0025, 4000.0, 3.8e11, 0.23
    G = E / (2 * (1 + nu))
    expected = math.pi * R * math.sqrt(rho / G) / (0.1631 * nu + 0.8766)
    assert T.rayleigh_time(R, rho, G, nu) == pytest.approx(expected, rel=1e-14)


# ---------------------------------------------------------------------------
# Hertz
# ---------------------------------------------------------------------------


def test_hertz_duration_constants():
    # the duration integral by adaptive quadrature (singular endpoint; quad's
    # accuracy ~1e-10) equals (2/5) B(2/5, 1/2)
    integral, _ = quad(lambda x: 1.0 / math.sqrt(1.0 - x**2.5), 0.0, 1.0, limit=200)
    assert T.HERTZ_DURATION_INTEGRAL == pytest.approx(integral, rel=1e-9)
    assert T.HERTZ_DURATION_INTEGRAL == pytest.approx(1.4716, abs=1e-4)
    # the literature's 2.868 (quoted to 4 digits)
    assert T.HERTZ_DURATION_CONSTANT == pytest.approx(2.868, abs=5e-4)
    # the two forms of t_c agree exactly (algebraic identity)
    E_star, R_star, m_star, v = 2.5e10, 0.005, 0.00586, 20.0
    hz = T.hertz_impact(E_star, R_star, m_star, v)
    t_c = T.HERTZ_DURATION_CONSTANT * (m_star**2 / (R_star * E_star**2 * v)) ** 0.2
    assert hz["contact_duration_s"] == pytest.approx(t_c, rel=1e-13)


def _hertz_ode(E_star, R_star, m_star, v):
    """Integrate m* δ'' = -(4/3) E* sqrt(R*) δ^{3/2} (independent of theory.py)."""
    k = 4.0 / 3.0 * E_star * math.sqrt(R_star)
    d_scale = (m_star * v**2 / k) ** 0.4

    def rhs(t, y):
        return [y[1], -k * max(y[0], 0.0) ** 1.5 / m_star]

    def turn(t, y):
        return y[1]

    def end(t, y):
        return y[0]

    turn.direction = -1
    end.terminal = True
    end.direction = -1
    sol = solve_ivp(
        rhs,
        (0.0, 10 * d_scale / v),
        [0.0, v],
        method="DOP853",
        events=[turn, end],
        rtol=1e-12,
        atol=[1e-14 * d_scale, 1e-14 * v],
    )
    d_max = sol.y_events[0][0][0]
    return {"peak_force_N": k * d_max**1.5, "peak_overlap_m": d_max, "contact_duration_s": sol.t_events[1][0]}


@pytest.mark.parametrize(
    "case",
    [("t1", "glass"), ("t1", "limestone"), ("t2", "aluminium_alloy_test2"), ("t2", "magnesium_alloy")],
)
def test_chung_ooi_hertz_matches_ode(case):
    # closed form vs an independent Hertz ODE integration (rtol 1e-12): they
    # must agree to 1e-6 (the brief's tolerance; the ODE is far more accurate)
    test, material = case
    ref = T.chung_ooi_test1(material) if test == "t1" else T.chung_ooi_test2(material)
    num = _hertz_ode(ref["E_star"], ref["R_star"], ref["m_star"], ref["relative_speed"])
    for key in ("peak_force_N", "peak_overlap_m", "contact_duration_s"):
        assert ref[key] == pytest.approx(num[key], rel=1e-6), key


# Peak force [kN] and end of contact [µs] read off the force–time curves of
# Chung & Ooi (2011) figs. for tests 1 and 2, as digitised in the PySPH
# reproduction of the benchmarks (dineshadepu/pysph, examples/dem/*chung_test_[12]*.csv).
# Digitising a printed plot is good to ~1 %, so we allow 2 %.
PAPER_DIGITISED = {
    ("t1", "glass"): (10.72, 40.5),
    ("t1", "limestone"): (7.16, 54.5),
    ("t2", "aluminium_alloy_test2"): (11.37, 728.0),
    ("t2", "magnesium_alloy"): (7.20, 767.6),
}


@pytest.mark.parametrize("case", list(PAPER_DIGITISED))
def test_chung_ooi_hertz_matches_paper_curves(case):
    test, material = case
    ref = T.chung_ooi_test1(material) if test == "t1" else T.chung_ooi_test2(material)
    f_kn, t_us = PAPER_DIGITISED[case]
    assert ref["peak_force_N"] / 1e3 == pytest.approx(f_kn, rel=0.02)
    assert ref["contact_duration_s"] * 1e6 == pytest.approx(t_us, rel=0.02)


def test_chung_ooi_test1_values():
    # our own closed-form numbers, quoted in the docstrings (4 significant digits)
    g = T.chung_ooi_test1("glass")
    assert g["E_star"] == pytest.approx(2.5e10, rel=1e-14)
    assert g["peak_force_N"] == pytest.approx(10697, rel=1e-4)
    assert g["peak_overlap_m"] == pytest.approx(274.11e-6, rel=1e-4)
    assert g["contact_duration_s"] == pytest.approx(40.339e-6, rel=1e-4)


# ---------------------------------------------------------------------------
# restitution (test 3)
# ---------------------------------------------------------------------------


def test_chung_ooi_test3_and_edem_damping():
    r = T.chung_ooi_test3("cast_iron")
    np.testing.assert_allclose(r["rebound_speed_m_s"], r["restitution"] * 3.9, rtol=1e-15)
    # EDEM's β(e) reproduces e for the unclamped damped Hertz contact; the ODE
    # is integrated with rtol 1e-10, so 1e-7 leaves a wide margin
    np.testing.assert_allclose(r["edem_damping_restitution"], r["restitution"], rtol=1e-7)
    # calibration round trip (brentq xtol 1e-14 on β)
    for e in (0.3, 0.7, 0.95):
        assert T.damped_hertz_restitution(T.beta_for_restitution(e)) == pytest.approx(e, rel=1e-9)


# ---------------------------------------------------------------------------
# impulse theory
# ---------------------------------------------------------------------------


def _angular_momentum(x, v, w, m, I):
    return I * w + m * np.cross(x, v)


def test_two_sphere_impulse_conservation():
    # conservation laws hold to round-off (1e-12 relative) for random collisions
    rng = np.random.default_rng(0)
    for _ in range(50):
        R1, R2 = rng.uniform(0.01, 0.2, 2)
        m1, m2 = rng.uniform(0.1, 5.0, 2)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        v1, v2, w1, w2 = (rng.normal(size=3) for _ in range(4))
        v1 = v1 + 2.0 * n  # make them approach
        mu, e = rng.uniform(0.05, 1.0), rng.uniform(0.1, 1.0)
        r = T.impulse_theory_two_spheres(v1, w1, v2, w2, R1, R2, m1, m2, mu, e, normal=n)
        p0 = m1 * v1 + m2 * v2
        p1 = m1 * r["v1"] + m2 * r["v2"]
        np.testing.assert_allclose(p1, p0, rtol=1e-12, atol=1e-12 * np.linalg.norm(p0))
        # angular momentum about the contact point (placed at the origin)
        I1, I2 = 0.4 * m1 * R1**2, 0.4 * m2 * R2**2
        x1, x2 = -R1 * n, R2 * n
        L0 = _angular_momentum(x1, v1, w1, m1, I1) + _angular_momentum(x2, v2, w2, m2, I2)
        L1 = _angular_momentum(x1, r["v1"], r["w1"], m1, I1) + _angular_momentum(x2, r["v2"], r["w2"], m2, I2)
        np.testing.assert_allclose(L1, L0, rtol=1e-12, atol=1e-12 * np.linalg.norm(L0))
        # normal restitution and Coulomb bound
        u_after = (r["v1"] + np.cross(r["w1"], R1 * n)) - (r["v2"] + np.cross(r["w2"], -R2 * n))
        assert np.dot(u_after, n) == pytest.approx(-e * r["approach_speed"], rel=1e-12)
        jt = np.linalg.norm(r["tangential_impulse"])
        jn = np.linalg.norm(r["normal_impulse"])
        assert jt <= mu * jn * (1 + 1e-12)
        # kinetic energy does not increase
        ke0 = 0.5 * (m1 * v1 @ v1 + I1 * w1 @ w1 + m2 * v2 @ v2 + I2 * w2 @ w2)
        ke1 = 0.5 * (m1 * r["v1"] @ r["v1"] + I1 * r["w1"] @ r["w1"] + m2 * r["v2"] @ r["v2"] + I2 * r["w2"] @ r["w2"])
        assert ke1 <= ke0 * (1 + 1e-12)
        # sticking ends with zero slip
        if not r["sliding"]:
            np.testing.assert_allclose(r["slip_after"], 0.0, atol=1e-12 * np.linalg.norm(r["slip_before"]))


def test_sphere_wall_angular_momentum_about_contact():
    # L = I ω + m R v_t (rolling sense) is conserved to round-off by contact impulses
    rng = np.random.default_rng(1)
    R, m = 0.05, 1.3
    I = 0.4 * m * R**2
    v_n = rng.uniform(0.1, 5, 200)
    v_t = rng.uniform(-5, 5, 200)
    w = rng.uniform(-100, 100, 200)
    mu, e = 0.3, 0.7
    r = T.impulse_theory_sphere_wall(v_n, v_t, w, R, m, mu, e)
    np.testing.assert_allclose(I * r["omega_after"] + m * R * r["v_t_after"], I * w + m * R * v_t, rtol=1e-12)
    assert np.all(np.abs(r["tangential_impulse"]) <= mu * r["normal_impulse"] * (1 + 1e-12))


def test_two_sevenths_rule():
    # no spin, large μ: sticking, v_t' = ω'R = (5/7) v_t exactly (round-off)
    R, m = 0.0025, 1e-3
    v_t = np.array([0.1, 1.0, 3.0])
    r = T.impulse_theory_sphere_wall(1.0, v_t, 0.0, R, m, mu=10.0, e=0.5)
    assert not r["sliding"].any()
    np.testing.assert_allclose(r["v_t_after"], 5.0 / 7.0 * v_t, rtol=1e-14)
    np.testing.assert_allclose(r["omega_after"] * R, 5.0 / 7.0 * v_t, rtol=1e-14)
    np.testing.assert_allclose(r["slip_after"], 0.0, atol=1e-15)
    np.testing.assert_allclose(r["v_n_after"], 0.5, rtol=1e-15)


def test_gross_sliding_limit():
    # tanθ > (7/2) μ (1 + e): v_t' = v_t - μ(1+e)v_n, ω'R = (5/2) μ (1+e) v_n (round-off)
    R, m, mu, e = 0.0025, 1e-3, 0.092, 0.98
    theta = np.radians([35.0, 50.0, 85.0])
    v_n, v_t = 3.9 * np.cos(theta), 3.9 * np.sin(theta)
    assert np.all(np.tan(theta) > 3.5 * mu * (1 + e))
    r = T.impulse_theory_sphere_wall(v_n, v_t, 0.0, R, m, mu, e)
    assert r["sliding"].all()
    np.testing.assert_allclose(r["v_t_after"], v_t - mu * (1 + e) * v_n, rtol=1e-14)
    np.testing.assert_allclose(r["omega_after"] * R, 2.5 * mu * (1 + e) * v_n, rtol=1e-14)


def test_two_spheres_reduces_to_wall():
    # an immovable second sphere (m2=None) acts like a wall (round-off)
    R, m, mu, e = 0.1, 2.0, 0.4, 0.5
    for v_t, w in [(0.3, 0.0), (0.01, 1.0), (0.5, -4.0)]:
        wall = T.impulse_theory_sphere_wall(0.2, v_t, w, R, m, mu, e)
        # sphere 1 moves +x towards sphere 2; tangential along +y; forward rolling spin is -z
        r = T.impulse_theory_two_spheres([0.2, v_t, 0], [0, 0, -w], [0, 0, 0], [0, 0, 0], R, 1.0, m, None, mu, e)
        assert r["v1"][1] == pytest.approx(float(wall["v_t_after"]), rel=1e-13, abs=1e-15)
        assert -r["w1"][2] == pytest.approx(float(wall["omega_after"]), rel=1e-13, abs=1e-15)
        assert -r["v1"][0] == pytest.approx(float(wall["v_n_after"]), rel=1e-13)


def test_chung_ooi_test7_opposite_spins_do_not_slip():
    # equal and opposite spins: the contact points move together; no friction
    for material in ("aluminium_alloy", "copper"):
        r = T.chung_ooi_test7(material)
        np.testing.assert_allclose(r["initial_angular_velocity_rad_s"][[0, -1]], [0.17498, 22.8601], rtol=1e-4)
        np.testing.assert_allclose(r["final_angular_velocity_rad_s"], r["initial_angular_velocity_rad_s"], rtol=1e-14)
        np.testing.assert_allclose(r["final_tangential_velocity_m_s"], 0.0, atol=1e-15)
        np.testing.assert_allclose(r["final_normal_velocity_m_s"], -0.5 * 0.2, rtol=1e-14)
        assert not r["sliding"].any()


def test_chung_ooi_test7_same_spins():
    # same-sense spins: slip 2ωR; sliding iff 2ωR > 3.5 μ (1+e) · 0.4 (exact inequality)
    r = T.chung_ooi_test7("aluminium_alloy", spin="same")
    w = r["initial_angular_velocity_rad_s"]
    np.testing.assert_array_equal(r["sliding"], 2 * w * 0.1 > 3.5 * 0.4 * 1.5 * 0.4)
    # momentum: the two spheres' tangential velocities are opposite (equal masses)
    np.testing.assert_allclose(r["final_tangential_velocity_m_s"], -r["final_tangential_velocity_2_m_s"], atol=1e-15)


def test_chung_ooi_test8_normalised_rigid_result():
    # β = 1 - x (sliding, x < 1) or 0 (sticking), independent of the second sphere (round-off)
    r = T.chung_ooi_test8("aluminium_alloy")
    x = r["normalised_inverse_incidence"]
    beta = np.where(x < 1.0, 1.0 - x, 0.0)
    np.testing.assert_allclose(r["contact_tangential_restitution"], beta, atol=1e-12)
    np.testing.assert_array_equal(r["sliding"], x < 1.0)
    fixed = T.chung_ooi_test8("nylon", fixed_second=True, radius_2=0.2)
    np.testing.assert_allclose(fixed["contact_tangential_restitution"], beta, atol=1e-12)


# ---------------------------------------------------------------------------
# oblique elastic impact (test 4)
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("tangential", ["total", "incremental"])
def test_oblique_ode_gross_sliding_is_exact(tangential):
    # in gross sliding, the ODE (rtol 1e-10) reproduces the rigid-body result;
    # 1e-7 relative covers the integration and event-location error
    E, nu, rho, R = 3.8e11, 0.23, 4000.0, 0.0025
    m = float(T.sphere_mass(R, rho))
    Es, Gs = float(T.effective_modulus(E, nu)), float(T.effective_shear_modulus(E, nu))
    for e in (1.0, 0.98, 0.5):
        theta = math.radians(60.0)
        v_n, v_t = 3.9 * math.cos(theta), 3.9 * math.sin(theta)
        ode = T.oblique_impact_wall_ode(v_n, v_t, 0.0, R, m, Es, Gs, 0.092, e, tangential=tangential)
        rig = T.impulse_theory_sphere_wall(v_n, v_t, 0.0, R, m, 0.092, e)
        assert ode["stick_fraction"] == 0.0
        assert ode["v_n_after"] == pytest.approx(e * v_n, rel=1e-7)
        assert ode["v_t_after"] == pytest.approx(float(rig["v_t_after"]), rel=1e-7)
        assert ode["omega_after"] == pytest.approx(float(rig["omega_after"]), rel=1e-7)


@pytest.mark.parametrize("tangential", ["total", "incremental"])
@pytest.mark.parametrize("e", [1.0, 0.98, 0.5])
def test_oblique_gross_sliding_threshold(tangential, e):
    # the analytic onset of sliding throughout brackets the ODE's onset of any
    # sticking within ±1e-3 in ψ1 (the ODE resolves it to ~1e-7)
    E, nu = 3.8e11, 0.23
    Es, Gs = float(T.effective_modulus(E, nu)), float(T.effective_shear_modulus(E, nu))
    kappa = float(T.tangential_stiffness_ratio(Es, Gs))
    mu, R, m = 0.092, 0.0025, 2.6e-4
    psi_c = T.gross_sliding_threshold(kappa, e, 3.5, tangential)
    for factor, sticks in ((1.0 - 1e-3, True), (1.0 + 1e-3, False)):
        v_s = factor * psi_c * mu * (1 + e) / kappa  # V_n = 1
        r = T.oblique_impact_ode(1.0, v_s, Es, Gs, R, m, mu, e, tangential=tangential)
        assert (r["stick_fraction"] > 0) == sticks


def test_oblique_ode_limits():
    # frictionless: elastic normal rebound, tangential untouched (1e-8: ODE tolerance)
    Es, Gs = 4e11, 1.5e11
    r = T.oblique_impact_ode(2.0, 1.0, Es, Gs, 0.001, 1e-5, 0.0, 1.0)
    assert r["restitution"] == pytest.approx(1.0, rel=1e-8)
    assert r["slip_after"] == 1.0
    # ... lasting the Hertz contact time (checks the ODE's scaling; 1e-8)
    t_c = T.hertz_impact(Es, 0.001, 1e-5, 2.0)["contact_duration_s"]
    assert r["contact_duration_s"] == pytest.approx(float(t_c), rel=1e-8)
    # μ huge: the contact sticks and only slips at the very end, where the cap
    # μ F_el ∝ δ^{3/2} vanishes faster than the spring force (exactly one switch)
    for tangential in ("total", "incremental"):
        r = T.oblique_impact_ode(2.0, 0.5, Es, Gs, 0.001, 1e-5, 1e3, 1.0, tangential=tangential)
        assert r["switches"] == 1
        assert r["stick_fraction"] > 0.99
        assert r["restitution"] == pytest.approx(1.0, rel=1e-8)


def test_chung_ooi_test4_reference():
    r = T.chung_ooi_test4("aluminium_oxide")
    slide = r["regime"] == "gross_sliding"
    # regimes: incidence >= 30° slides throughout (threshold 29.62° for the total spring)
    np.testing.assert_array_equal(slide, r["incidence_deg"] >= 30.0)
    thr = math.degrees(math.atan(r["psi_gross_sliding"] * r["friction"] * (1 + r["restitution"]) / r["kappa"]))
    assert thr == pytest.approx(29.62, abs=0.01)
    # in gross sliding the ODE equals the closed form (1e-7: ODE tolerance)
    for key, theory_key in (
        ("tangential_restitution", "tangential_restitution_sliding_theory"),
        ("rebound_angular_velocity_rad_s", "rebound_angular_velocity_sliding_theory"),
        ("rebound_angle_deg", "rebound_angle_sliding_theory_deg"),
    ):
        np.testing.assert_allclose(r[key][slide], r[theory_key][slide], rtol=1e-7, atol=1e-9)
    # the closed form: ω'R = (5/2) μ (1+e) v_n, e_t = 1 - μ(1+e)/tanθ (round-off)
    np.testing.assert_allclose(
        r["rebound_angular_velocity_sliding_theory"] * r["radius"], 2.5 * 0.092 * 1.98 * r["v_n"], rtol=1e-14
    )
    # rigid theory: sticking below tanθ = 3.5 μ (1+e) (32.5°), 2/7 rule there
    rigid_stick = r["rigid_regime"] == "sticking"
    np.testing.assert_array_equal(rigid_stick, np.tan(np.radians(r["incidence_deg"])) < 3.5 * 0.092 * 1.98)
    np.testing.assert_allclose(r["tangential_restitution_rigid"][rigid_stick], 5 / 7, rtol=1e-14)


# Chung & Ooi (2011) test 4, aluminium oxide: tangential restitution and
# post-impact angular velocity magnitude at 15°, 20°, 25° (partial slip), as
# digitised from the paper's figures in the PySPH reproduction. Digitising is
# good to ~1-2 %, the paper's curves are themselves DEM results, so 3 %.
PAPER_TEST4 = {15.0: (0.624, 373.3), 20.0: (0.614, 505.8), 25.0: (0.636, 593.1)}


def test_chung_ooi_test4_partial_slip_matches_paper():
    angles = sorted(PAPER_TEST4)
    r = T.chung_ooi_test4("aluminium_oxide", incidence_deg=angles)
    for i, a in enumerate(angles):
        et, w = PAPER_TEST4[a]
        assert r["tangential_restitution"][i] == pytest.approx(et, rel=0.03)
        assert r["rebound_angular_velocity_rad_s"][i] == pytest.approx(w, rel=0.03)


# ---------------------------------------------------------------------------
# JKR
# ---------------------------------------------------------------------------

JKR = {"gamma": 0.12, "R_star": 5e-4, "E_star": 5e7}


def test_jkr_zero_load_and_pull_off():
    g, R, E = JKR["gamma"], JKR["R_star"], JKR["E_star"]
    a0 = T.jkr_zero_load_radius(g, R, E)
    f_scale = T.jkr_pull_off_force(g, R)
    # F(a0) = 0 to round-off relative to the force scale
    assert abs(T.jkr_force(a0, g, R, E)) < 1e-12 * f_scale
    # min F = -3πγR*: bounded scalar minimisation (xatol tight) agrees to 1e-9
    res = minimize_scalar(
        lambda a: T.jkr_force(a, g, R, E), bounds=(1e-9 * a0, a0), method="bounded", options={"xatol": 1e-14 * a0}
    )
    assert res.fun == pytest.approx(-3 * math.pi * g * R, rel=1e-9)
    assert res.x == pytest.approx(T.jkr_reference(g, R, E)["pull_off_radius_m"], rel=1e-5)


def test_jkr_separation_point():
    g, R, E = JKR["gamma"], JKR["R_star"], JKR["E_star"]
    a_c = T.jkr_critical_radius(g, R, E)
    # dδ/da = 0 at a_c: central difference (h = 1e-5 a_c) relative to δ scale/a_c, 1e-8
    h = 1e-5 * a_c
    slope = (T.jkr_overlap(a_c + h, g, R, E) - T.jkr_overlap(a_c - h, g, R, E)) / (2 * h)
    assert abs(slope) < 1e-8 * abs(T.jkr_separation_overlap(g, R, E)) / a_c
    # δ_c = -3 a_c²/R* and F(a_c) = -(5/3)πγR* (algebra, round-off)
    assert T.jkr_separation_overlap(g, R, E) == pytest.approx(-3 * a_c**2 / R, rel=1e-13)
    assert T.jkr_force(a_c, g, R, E) == pytest.approx(-5 / 3 * math.pi * g * R, rel=1e-12)
    # it is the minimum of δ(a)
    res = minimize_scalar(
        lambda a: T.jkr_overlap(a, g, R, E),
        bounds=(1e-6 * a_c, 10 * a_c),
        method="bounded",
        options={"xatol": 1e-12 * a_c},
    )
    assert res.fun == pytest.approx(T.jkr_separation_overlap(g, R, E), rel=1e-10)


def test_jkr_contact_radius_round_trip():
    g, R, E = JKR["gamma"], JKR["R_star"], JKR["E_star"]
    a_c = T.jkr_critical_radius(g, R, E)
    a = a_c * np.array([1.0, 1.001, 1.5, 3.0, 10.0, 100.0])
    delta = T.jkr_overlap(a, g, R, E)
    # brentq at rtol 4 eps: the inverse is good to ~1e-10 except near a_c, where
    # δ(a) is flat (δ - δ_c ∝ (a - a_c)²) and a is determined only to ~sqrt(eps)
    np.testing.assert_allclose(T.jkr_contact_radius(delta[1:], g, R, E), a[1:], rtol=1e-9)
    assert T.jkr_contact_radius(delta[0], g, R, E) == pytest.approx(a_c, rel=1e-7)
    assert math.isnan(T.jkr_contact_radius(1.01 * T.jkr_separation_overlap(g, R, E), g, R, E))
    # γ = 0 is Hertz: a = sqrt(R* δ)
    assert T.jkr_contact_radius(1e-6, 0.0, R, E) == pytest.approx(math.sqrt(R * 1e-6), rel=1e-12)


def test_jkr_matches_classical_with_w_equal_2gamma():
    # Johnson (1985) with work of adhesion w: F = 4E*a³/(3R) - sqrt(8π w E* a³),
    # δ = a²/R - sqrt(2π w a / E*), pull-off 1.5 π w R; with w = 2γ (round-off)
    g, R, E = JKR["gamma"], JKR["R_star"], JKR["E_star"]
    w = T.jkr_reference(g, R, E)["work_of_adhesion"]
    assert w == 2 * g
    a = np.linspace(1e-6, 1e-4, 7)
    np.testing.assert_allclose(
        T.jkr_force(a, g, R, E), 4 * E * a**3 / (3 * R) - np.sqrt(8 * math.pi * w * E * a**3), rtol=1e-12, atol=1e-18
    )
    np.testing.assert_allclose(
        T.jkr_overlap(a, g, R, E), a**2 / R - np.sqrt(2 * math.pi * w * a / E), rtol=1e-12, atol=1e-20
    )
    assert T.jkr_pull_off_force(g, R) == pytest.approx(1.5 * math.pi * w * R, rel=1e-15)


def test_edem_documented_jkr_values():
    # EDEM's printed pull-off is half its force law's minimum; its a_c is not argmin δ
    g, R, E = JKR["gamma"], JKR["R_star"], JKR["E_star"]
    d = T.edem_documented_jkr(g, R, E)
    assert d["pull_off_force_N"] == pytest.approx(1.5 * math.pi * g * R, rel=1e-15)
    assert d["pull_off_ratio"] == pytest.approx(0.5, rel=1e-15)
    assert d["critical_radius_ratio"] == pytest.approx((18 * (0.75 - 2**-0.5)) ** (1 / 3), rel=1e-12)
    assert d["separation_overlap_m"] > T.jkr_separation_overlap(g, R, E)
