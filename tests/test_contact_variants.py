"""The LIGGGHTS-compatible variants of the contact laws, against their closed forms.

``ContactLaw(rolling_hold=False, rolling_twist=False)`` must be LIGGGHTS 3.8's
``cdt`` rolling torque and ``friction_rule="liggghts"`` its ``tangential_model
history`` (see :mod:`jaxdem.contact.rolling` and
:mod:`jaxdem.contact.hertz_mindlin`). Each case evaluates one contact in float64
and compares with the formula written out here: the tolerance is 1e-12
relative (a few ulps of float64 after a handful of operations).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.contact.geometry import ContactGeometry, ContactHistory, PairConstants, restitution_to_beta
from jaxdem.contact.hertz_mindlin import hertz_normal, mindlin_tangential
from jaxdem.contact.law import ContactLaw, pair_interaction, pair_interaction_both

jax.config.update("jax_enable_x64", True)

RTOL = 1e-12
R_STAR, DELTA, MASS, INERTIA, LEVER = 1.0e-3, 2.0e-6, 1.0e-5, 4.0e-12, 0.999e-3
E_STAR, G_STAR, MU_S, MU_R, E_REST = 5.0e7, 2.0e7, 0.5, 0.2, 0.3
DT = 1.0e-6


def geometry(omega, v_rel=(0.0, 0.0, 0.0)):
    return ContactGeometry(
        overlap=jnp.float64(DELTA),
        normal=jnp.array([0.0, 0.0, 1.0]),
        rel_velocity=jnp.array(v_rel, dtype=jnp.float64),
        rel_angular_velocity=jnp.array(omega, dtype=jnp.float64),
        radius_eff=jnp.float64(R_STAR),
        mass_eff=jnp.float64(MASS),
        inertia_eff=jnp.float64(INERTIA),
        rolling_inertia=jnp.float64(INERTIA),
        lever=jnp.float64(LEVER),
        in_range=jnp.bool_(True),
    )


def constants():
    f = jnp.float64
    return PairConstants(
        youngs_eff=f(E_STAR),
        shear_eff=f(G_STAR),
        beta=restitution_to_beta(f(E_REST)),
        static_friction=f(MU_S),
        rolling_friction=f(MU_R),
        surface_energy=f(0.0),
        rolling_damping=f(0.3),
    )


def hertz_elastic():
    return 4.0 / 3.0 * E_STAR * np.sqrt(R_STAR) * DELTA**1.5


def rolling_torque(law, omega):
    """Total torque on i minus the tangential force's torque (zero here: v_rel = 0, ξ = 0)."""
    g = geometry(omega)
    _, torque, _, _ = pair_interaction(law, g, constants(), ContactHistory.zeros((), jnp.float64), DT)
    return np.asarray(torque)


CDT = ContactLaw(rolling="constant_torque", rolling_radius="effective", rolling_hold=False, rolling_twist=False)


def test_liggghts_cdt_is_the_plain_constant_torque_without_its_normal_part():
    omega = np.array([3.0, 0.0, 4.0])  # rad/s, 4 of them about the contact normal
    limit = MU_R * hertz_elastic() * R_STAR
    expected = -limit * np.array([3.0, 0.0, 0.0]) / 5.0  # -L ω̂, then (ω̂·n) n removed
    np.testing.assert_allclose(rolling_torque(CDT, omega), expected, rtol=RTOL, atol=0)
    # with the twist kept it is -L ω̂ in full, whatever |ω| (no stopping torque near rest)
    with_twist = ContactLaw(rolling_radius="effective", rolling_hold=False)
    for scale in (1.0, 1e-9):
        np.testing.assert_allclose(rolling_torque(with_twist, scale * omega), -limit * omega / 5.0, rtol=RTOL, atol=0)
    assert np.all(rolling_torque(CDT, np.zeros(3)) == 0.0)


def test_without_twisting_resistance_a_spin_about_the_normal_is_free():
    spin = np.array([0.0, 0.0, 7.0])
    assert np.all(rolling_torque(CDT, spin) == 0.0)
    held = ContactLaw(rolling_radius="effective", rolling_twist=False)
    assert np.all(rolling_torque(held, spin) == 0.0)
    # the default resists it: the stopping torque -I* ω / dt, capped at μ_r F R*
    default = rolling_torque(ContactLaw(rolling_radius="effective"), spin)
    limit = MU_R * hertz_elastic() * R_STAR
    assert INERTIA * 7.0 / DT > limit  # so the cap applies
    np.testing.assert_allclose(default, [0.0, 0.0, -limit], rtol=RTOL, atol=1e-30)


def test_the_half_list_evaluation_gives_the_cdt_torque_on_both_particles():
    # LIGGGHTS: i gets -τ, j gets +τ (a couple, R* is the same lever for both)
    g = geometry([1.0, 2.0, 2.0])
    _, t_i, t_j, _, _ = pair_interaction_both(
        CDT, g, jnp.float64(LEVER), constants(), ContactHistory.zeros((), jnp.float64), DT
    )
    np.testing.assert_allclose(np.asarray(t_j), -np.asarray(t_i), rtol=RTOL, atol=0)
    limit = MU_R * hertz_elastic() * R_STAR
    np.testing.assert_allclose(np.asarray(t_i), -limit * np.array([1.0, 2.0, 0.0]) / 3.0, rtol=RTOL, atol=0)


def liggghts_case(xi0, v_t, v_n):
    g = geometry([0.0, 0.0, 0.0], v_rel=(v_t[0], v_t[1], v_n))
    c = constants()
    normal = hertz_normal(g, c)
    force, xi = mindlin_tangential(g, c, normal, jnp.array(xi0, dtype=jnp.float64), DT, rule="liggghts")
    a = np.sqrt(R_STAR * DELTA)
    s_t = 8.0 * G_STAR * a
    beta = float(restitution_to_beta(E_REST))
    gamma_n = -2.0 * np.sqrt(5.0 / 6.0) * beta * np.sqrt(2.0 * E_STAR * a * MASS)
    gamma_t = -2.0 * np.sqrt(5.0 / 6.0) * beta * np.sqrt(s_t * MASS)
    f_total = hertz_elastic() + gamma_n * v_n
    xi_new = np.array(xi0) + DT * np.array([v_t[0], v_t[1], 0.0])
    return np.asarray(force), np.asarray(xi), s_t, gamma_t, f_total, xi_new


def test_liggghts_friction_rule_sticking_keeps_spring_plus_damping_even_above_the_limit():
    v_t, v_n = (5.0e-2, 0.0), 0.05  # loading, the damping above the limit
    force, xi, s_t, gamma_t, f_total, xi_new = liggghts_case([1.0e-8, 0.0, 0.0], v_t, v_n)
    assert f_total > hertz_elastic()
    expected = -s_t * xi_new - gamma_t * np.array([v_t[0], v_t[1], 0.0])
    np.testing.assert_allclose(force, expected, rtol=RTOL, atol=0)
    np.testing.assert_allclose(xi, xi_new, rtol=RTOL, atol=0)
    assert s_t * np.linalg.norm(xi_new) < MU_S * f_total  # the spring alone is below the limit
    assert np.linalg.norm(force) > MU_S * hertz_elastic()  # the default rule would have capped this


@pytest.mark.parametrize("v_n", [0.05, -0.3])  # loading, and unloading fast enough that F_n < 0
def test_liggghts_friction_rule_sliding_is_the_spring_rescaled_to_mu_abs_fn(v_n):
    force, xi, s_t, _, f_total, xi_new = liggghts_case([3.0e-5, 1.0e-5, 0.0], (1.0e-3, 0.0), v_n)
    limit = MU_S * abs(f_total)
    assert s_t * np.linalg.norm(xi_new) > limit
    expected = -s_t * xi_new * limit / (s_t * np.linalg.norm(xi_new))
    np.testing.assert_allclose(force, expected, rtol=RTOL, atol=0)
    np.testing.assert_allclose(xi, -expected / s_t, rtol=RTOL, atol=0)
    if v_n < 0:
        assert f_total < 0  # |F_n| is what limits friction, as in LIGGGHTS


def test_liggghts_history_is_projected_without_keeping_its_length():
    # ξ with a normal component (the normal turned): LIGGGHTS drops that part
    force, xi, *_ = liggghts_case([1.0e-9, 0.0, 1.0e-9], (0.0, 0.0), 0.0)
    np.testing.assert_allclose(xi, [1.0e-9, 0.0, 0.0], rtol=RTOL, atol=0)


def test_unknown_variants_are_refused():
    with pytest.raises(ValueError, match="friction rule"):
        ContactLaw(friction_rule="coulomb")


def spin_on_floor(law, steps=4000):
    """A sphere resting on a floor, spun about the floor's normal: ω_z after ``steps`` steps."""
    from jaxdem.model import Model
    from jaxdem.params import make_params
    from jaxdem.simulation import Simulation
    from jaxdem.timestep import rayleigh_time
    from jaxdem.walls import PlaneWall

    radius, shear, poisson, density = 1.0e-3, 1.0e7, 0.3, 1000.0
    dt = 0.2 * float(rayleigh_time(radius, density, shear, poisson))
    model = Model(
        dt=dt,
        domain_lower=(-0.01,) * 3,
        domain_upper=(0.01,) * 3,
        law=law,
        walls=(PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),),
        dtype="float64",
        cell_list=False,
    )
    params = make_params(
        shear_modulus=[shear],
        poisson=[poisson],
        density=[density],
        restitution=0.5,
        static_friction=0.5,
        rolling_friction=0.3,
        wall_rolling_friction=0.3,
    )
    sim = Simulation(model, [radius], [0])
    # resting at its gravity overlap already, so nothing bounces
    weight = density * 4.0 / 3.0 * np.pi * radius**3 * 9.81
    e_eff = 2.0 * shear * (1.0 + poisson) / (1.0 - poisson**2)  # the floor is rigid
    overlap = (weight / (4.0 / 3.0 * e_eff * np.sqrt(radius))) ** (2.0 / 3.0)
    state = sim.init(
        params,
        np.array([[0.0, 0.0, radius - overlap]]),
        angular_velocity=np.array([[0.0, 0.0, 50.0]]),
    )
    state = sim.run(params, state, steps)
    return np.asarray(state.angular_velocity)[0, 0], steps * dt


@pytest.mark.parametrize("hold", [True, False])
def test_a_resting_sphere_keeps_its_spin_about_the_normal_without_twisting_resistance(hold):
    # LIGGGHTS' cdt: resting particles keep spinning about the vertical. The spin about the
    # contact normal moves the contact point nowhere, so no tangential force acts either:
    # ω_z must stay 50 rad/s to round-off (1e-9 relative over 4000 float64 steps).
    law = ContactLaw(rolling="constant_torque", rolling_radius="effective", rolling_hold=hold, rolling_twist=False)
    omega, _ = spin_on_floor(law)
    np.testing.assert_allclose(omega, [0.0, 0.0, 50.0], rtol=1e-9, atol=1e-9)


def test_the_default_constant_torque_stops_a_spin_about_the_normal_and_holds_it():
    # -μ_r F R ω̂ decelerates ω_z at μ_r F R / I; from 50 rad/s it stops within
    # t = 50 I / (μ_r m g R*) = 50 · 0.4 R / (0.3 g) = 6.8 ms, well inside the run
    omega, t = spin_on_floor(ContactLaw(rolling="constant_torque", rolling_radius="effective"))
    assert t > 2.0 * 50.0 * 0.4 * 1.0e-3 / (0.3 * 9.81)
    assert np.all(np.abs(omega) < 1e-6)  # held at rest, not oscillating about zero


def test_the_liggghts_variant_sets_every_switch_and_reaches_the_funnel_model():
    """``ContactLaw.variant('liggghts')`` is cdt (lever R*, no hold, no twist) with LIGGGHTS' Coulomb rule,
    and ``AorConfig(contact_variant=...)`` (``jaxdem aor --contact-variant``) builds the model with it."""
    from jaxdem.cli import build_parser
    from jaxdem.contact.law import CONTACT_VARIANTS
    from jaxdem.errors import ParameterError
    from jaxdem.funnel.experiment import AorConfig, prepare
    from jaxdem.funnel.geometry import FunnelGeometry

    law = ContactLaw.variant("liggghts", normal="jkr")
    assert (law.normal, law.radius_convention, law.rolling_hold, law.rolling_twist, law.friction_rule) == (
        "jkr",
        "effective",
        False,
        False,
        "liggghts",
    )
    assert ContactLaw.variant("jaxdem") == ContactLaw()
    with pytest.raises(ValueError, match="unknown contact variant"):
        ContactLaw.variant("edem")
    commands = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    choices = next(a.choices for a in commands.choices["aor"]._actions if a.dest == "contact_variant")
    assert tuple(choices) == CONTACT_VARIANTS  # the CLI's literal list stays in step with the library

    small = dict(
        material="sawdust",
        geometry=FunnelGeometry(
            outlet_diameter_m=0.024, outlet_height_m=0.04, pad_diameter_m=0.072, top_diameter_m=0.06
        ),
        n_particles=8,
        duration_s=0.2,
        settle_s=0.0,
        particle_radius_m=2e-3,
        members=[{"seed": 0}],
    )
    run = prepare(AorConfig(**small, contact_variant="liggghts"))
    assert run.sim.model.law == ContactLaw.variant("liggghts", normal="jkr")
    with pytest.raises(ParameterError, match="unknown contact variant"):
        prepare(AorConfig(**small, contact_variant="edem"))
