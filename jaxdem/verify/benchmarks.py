"""Simulation side of the verification: each case runs the real engine.

Contract: every case function returns a list of *rows*, dicts with keys
``test, quantity, simulated, reference, rel_error, tolerance, passed, why``
(floats, bool, strings). ``rel_error = |simulated - reference| / max(|reference|, floor)``
where ``floor`` is a case-specific scale for quantities whose reference may be
zero or cross zero (stated in ``why``). :func:`run_verification` calls all of
them; ``quick=True`` uses fewer angles / restitution values.

Naming (a contract used by reports and tests): Chung & Ooi (2011) rows use
``test = "chung_ooi_<k>"``; rows of tests 1 and 2 name the material and one of
``peak_force_N``, ``peak_overlap_m``, ``contact_duration_s`` in ``quantity``
(e.g. ``"glass peak_force_N"``); JKR rows use tests starting with ``jkr``.

References come from :mod:`jaxdem.verify.theory` (closed forms and ODE
integrations, independent of the engine). All runs are float64.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import forces as forces_mod
from .. import neighbors
from ..contact.geometry import ContactGeometry, ContactHistory, pair_constants
from ..contact.jkr import jkr_normal
from ..contact.law import ContactLaw, pair_interaction
from ..model import Model
from ..params import broadcast_batch, make_params, stack
from ..simulation import Simulation
from ..timestep import rayleigh_time
from ..walls import PlaneWall
from . import theory as T

RIGID_WALL_G = 1.0e20  # Pa: wall shear modulus standing in for a rigid wall (theory assumes E_wall = inf)


# ---------------------------------------------------------------------------
# rows
# ---------------------------------------------------------------------------


def row(test: str, quantity: str, simulated, reference, tolerance: float, why: str, floor: float = 0.0) -> dict:
    """One comparison. ``floor`` bounds the denominator of the relative error from
    below, for references that are (close to) zero."""
    simulated, reference = float(simulated), float(reference)
    denom = max(abs(reference), float(floor))
    if denom > 0:
        err = abs(simulated - reference) / denom
    else:
        err = 0.0 if simulated == reference else math.inf
    passed = bool(np.isfinite(simulated) and err <= tolerance)
    return {
        "test": test,
        "quantity": quantity,
        "simulated": simulated,
        "reference": reference,
        "rel_error": float(err),
        "tolerance": float(tolerance),
        "passed": passed,
        "why": why,
    }


# ---------------------------------------------------------------------------
# engine helpers
# ---------------------------------------------------------------------------


def _material_params(name: str, **kw):
    m = T.CHUNG_OOI_MATERIALS[name]
    G = float(T.shear_modulus(m["E"], m["nu"]))
    kw.setdefault("wall_shear_modulus", (RIGID_WALL_G,))
    kw.setdefault("wall_poisson", (0.25,))
    return make_params(shear_modulus=[G], poisson=[m["nu"]], density=[m["rho"]], **kw)


def _trace(sim: Simulation, params, state, n_steps: int, observe: Callable):
    """Advance ``n_steps`` with ``sim.step`` and record ``observe(state, forces)``
    before every step (forces = the ForceResult that step uses, per member).

    Returns (final state, trace as numpy arrays with a leading step axis).
    Raises SimulationError if any member failed (the trace cannot reallocate:
    the neighbour capacity from ``init`` must suffice -- small scenes only).
    The compiled scan is kept per (observe, n_steps) on the simulation object (it
    references the simulation, so a module-level cache would keep it alive)."""
    params = sim.check_params(broadcast_batch(params, state.position.shape[0]))
    cache = vars(sim).setdefault("_verify_trace_cache", {})
    key = (observe, n_steps)
    if key not in cache:
        model = sim.model

        def member_forces(p, s):
            return forces_mod.compute(model, p, s, sim.wall_aux)

        def run(p, s0):
            def body(s, _):
                res = jax.vmap(member_forces)(p, s)
                return sim.step(p, s), observe(s, res)

            return jax.lax.scan(body, s0, None, length=n_steps)

        cache[key] = jax.jit(run)
    final, trace = cache[key](params, state)
    sim.check(final)
    return final, jax.tree_util.tree_map(np.asarray, trace)


def _dummy_above(position, radius, axis=2):
    """A spectator particle next to each scene particle.

    Works around Simulation.init failing for a particle with no neighbour in
    reach (an empty neighbour list: ``ValueError: zero-size array`` in
    ``_check_initial_overlaps``): the spectator sits 0.1 R away on the far
    side (``axis``) and never touches anything."""
    p = np.array(position, float)
    d = np.zeros(3)
    d[axis] = 2.1 * radius
    return p + d


def _kinetic_energy(params, state):
    """Translational + rotational kinetic energy per member [B]."""

    def one(p, s):
        m, inertia = forces_mod.masses(p, s)
        act = s.active
        kt = 0.5 * jnp.sum(jnp.where(act, m * jnp.sum(s.velocity**2, -1), 0.0))
        kr = 0.5 * jnp.sum(jnp.where(act, inertia * jnp.sum(s.angular_velocity**2, -1), 0.0))
        return kt + kr

    return jax.vmap(one)(params, state)


# ---------------------------------------------------------------------------
# Chung & Ooi (2011) tests 1-4, 7, 8
# ---------------------------------------------------------------------------


def _hertz_model(dt, lower, upper, walls=(), law=None, **kw):
    law = law or ContactLaw(normal="hertz", rolling="none")
    return Model(
        dt=dt,
        domain_lower=lower,
        domain_upper=upper,
        law=law,
        walls=walls,
        gravity=(0.0, 0.0, 0.0),
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
        **kw,
    )


def _impact_rows(test, material, peak_force, peak_overlap, duration, ref, dt, steps_per_contact):
    h = 1.0 / steps_per_contact
    tol_peak = 10.0 * h**2 + 1e-7
    tol_dur = 2.0 * h + 1e-4
    why_force = (
        f"peak of the sampled history, dt = t_c/{steps_per_contact:.0f}: symplectic Euler is time-symmetric "
        f"for this conservative contact, so the peak is off by O((dt/t_c)^2), and so is sampling near the "
        f"maximum (measured 1.4 (dt/t_c)^2): tolerance 10 (dt/t_c)^2 = {tol_peak:.1e}"
    )
    why_dur = (
        f"duration = (last - first step with non-zero normal force + 1) dt: sampling error up to one step "
        f"at each end, 2 dt/t_c = {2 * h:.1e} (the O(dt^2) integration error is far smaller)"
    )
    return [
        row(test, f"{material} peak_force_N", peak_force, ref["peak_force_N"], tol_peak, why_force),
        row(test, f"{material} peak_overlap_m", peak_overlap, ref["peak_overlap_m"], tol_peak, why_force),
        row(test, f"{material} contact_duration_s", duration, ref["contact_duration_s"], tol_dur, why_dur),
    ]


def _contact_stats(force, overlap, dt):
    """force, overlap: [steps] of one member. Returns peak force, peak overlap, duration."""
    on = np.nonzero(force != 0.0)[0]
    duration = (on[-1] - on[0] + 1) * dt if on.size else 0.0
    return float(np.max(force)), float(np.max(overlap)), float(duration)


def chung_ooi_1(steps_per_contact: float = 400.0) -> list[dict]:
    """Test 1: two identical spheres, ±10 m/s head-on (glass, limestone), e = 1, μ = 0."""
    materials = T.CHUNG_OOI_INPUTS[1]["materials"]
    refs = [T.chung_ooi_test1(m) for m in materials]
    R, v = T.CHUNG_OOI_INPUTS[1]["radius"], T.CHUNG_OOI_INPUTS[1]["speed"]
    dt = min(r["contact_duration_s"] for r in refs) / steps_per_contact
    params = stack([_material_params(m, restitution=1.0, static_friction=0.0) for m in materials])
    model = _hertz_model(dt, (-4 * R, -2 * R, -2 * R), (4 * R, 2 * R, 2 * R))
    sim = Simulation(model, [R, R], [0, 0])
    gap = 0.5 * 2 * v * dt  # contact starts within the first step
    pos = np.array([[-R - gap / 2, 0, 0], [R + gap / 2, 0, 0]])
    st = sim.init(params, pos, velocity=np.array([[v, 0, 0], [-v, 0, 0]]))
    n = int(1.3 * max(r["contact_duration_s"] for r in refs) / dt) + 10

    def observe(s, f):
        # force on sphere 0 along -x is the normal (repulsive) force
        return -f.force[:, 0, 0], 2 * R - (s.position[:, 1, 0] - s.position[:, 0, 0])

    _, (force, overlap) = _trace(sim, params, st, n, observe)
    rows = []
    for b, (mat, ref) in enumerate(zip(materials, refs, strict=True)):
        fp, dp, tc = _contact_stats(force[:, b], overlap[:, b], dt)
        spc = ref["contact_duration_s"] / dt
        rows += _impact_rows("chung_ooi_1", mat, fp, dp, tc, ref, dt, spc)
    return rows


def chung_ooi_2(steps_per_contact: float = 400.0) -> list[dict]:
    """Test 2: sphere on a rigid plane at 0.2 m/s (Al alloy ν = 0.30, Mg alloy), e = 1, μ = 0.

    The plane's material has G = 1e20 Pa: 1/E* = (1-ν²)/E + (1-ν_w²)/E_w differs
    from theory's rigid-wall E/(1-ν²) by ~1e-9 relative."""
    materials = T.CHUNG_OOI_INPUTS[2]["materials"]
    refs = [T.chung_ooi_test2(m) for m in materials]
    R, v = T.CHUNG_OOI_INPUTS[2]["radius"], T.CHUNG_OOI_INPUTS[2]["speed"]
    dt = min(r["contact_duration_s"] for r in refs) / steps_per_contact
    params = stack([_material_params(m, restitution=1.0, static_friction=0.0) for m in materials])
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    model = _hertz_model(dt, (-2 * R, -2 * R, -0.5 * R), (2 * R, 2 * R, 5 * R), walls=(floor,))
    sim = Simulation(model, [R, R], [0, 0])
    p0 = np.array([0.0, 0.0, R + 0.5 * v * dt])
    st = sim.init(params, np.stack([p0, _dummy_above(p0, R)]), velocity=np.array([[0, 0, -v], [0, 0, 0]]))
    n = int(1.3 * max(r["contact_duration_s"] for r in refs) / dt) + 10

    def observe(s, f):
        return f.force[:, 0, 2], R - s.position[:, 0, 2]

    _, (force, overlap) = _trace(sim, params, st, n, observe)
    rows = []
    for b, (mat, ref) in enumerate(zip(materials, refs, strict=True)):
        fp, dp, tc = _contact_stats(force[:, b], overlap[:, b], dt)
        spc = ref["contact_duration_s"] / dt
        name = mat.removesuffix("_test2")
        rows += _impact_rows("chung_ooi_2", name, fp, dp, tc, ref, dt, spc)
    return rows


def _wall_impacts(specs, dt, n_steps):
    """Batch of single-sphere impacts on a rigid plane z = 0 (normal +z), all with the same radius.

    specs: list of (params, velocity [3]) per member. Returns the sphere's final
    velocity and angular velocity [B, 3] (after the contact ended)."""
    R = T.CHUNG_OOI_INPUTS[3]["radius"]
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    model = _hertz_model(dt, (-2 * R, -2 * R, -0.5 * R), (2 * R, 2 * R, 6 * R), walls=(floor,))
    sim = Simulation(model, [R, R], [0, 0])
    params = stack([p for p, _ in specs])
    velocity = np.array([v for _, v in specs], float)
    B = len(specs)
    p0 = np.array([0.0, 0.0, R + 0.5 * np.abs(velocity[:, 2]).max() * dt])
    pos = np.broadcast_to(np.stack([p0, _dummy_above(p0, R)]), (B, 2, 3))
    vel = np.zeros((B, 2, 3))
    vel[:, 0] = velocity
    st = sim.init(params, pos, velocity=vel)
    st = sim.run(params, st, n_steps)
    if np.any(np.asarray(st.position[:, 0, 2]) < R):
        raise RuntimeError("a sphere is still in contact with the wall at the end of the run")
    return np.asarray(st.velocity[:, 0]), np.asarray(st.angular_velocity[:, 0])


def _wall_dt(steps_per_contact):
    """Common step of tests 3 and 4: t_c of the stiffest, fastest impact (Al oxide, 3.9 m/s) / steps."""
    assert T.CHUNG_OOI_INPUTS[3]["radius"] == T.CHUNG_OOI_INPUTS[4]["radius"]
    return T.chung_ooi_test3("aluminium_oxide", (1.0,))["elastic_contact_duration_s"] / steps_per_contact


def _test3_spec(restitutions, steps_per_contact):
    inp = T.CHUNG_OOI_INPUTS[3]
    v = inp["speed"]
    refs = {m: T.chung_ooi_test3(m, restitutions) for m in inp["materials"]}
    specs, labels = [], []
    for m in inp["materials"]:
        for e in restitutions:
            specs.append((_material_params(m, restitution=e, static_friction=0.0), [0.0, 0.0, -v]))
            labels.append((m, e))
    t_max = max(r["elastic_contact_duration_s"] for r in refs.values())
    disc = 2.5 / steps_per_contact
    why = (
        f"restitution = rebound / impact speed after the contact ended; EDEM's beta(e) is exact for the "
        f"unclamped damped Hertz contact (theory.edem_damping_restitution = e to 1e-9), so the error is the "
        f"time discretisation, first order because the damping force is explicit in v: 2.5 dt/t_c = "
        f"{disc:.1e} (measured 1.2 dt/t_c at e = 0.2)"
    )

    def rows_of(v_after, w_after):
        out = []
        for b, (m, e) in enumerate(labels):
            ref = refs[m]["edem_damping_restitution"][list(restitutions).index(e)]
            out.append(row("chung_ooi_3", f"{m} restitution e={e:g}", v_after[b, 2] / v, ref, disc, why))
        return out

    return specs, 2.0 * t_max, rows_of


def _test4_spec(angles, materials, steps_per_contact):
    inp = T.CHUNG_OOI_INPUTS[4]
    R, speed, mu, e = inp["radius"], inp["speed"], inp["friction"], inp["restitution"]
    angles = np.asarray(inp["incidence_deg"] if angles is None else angles, float)
    materials = tuple(materials or inp["materials"])
    refs = {m: T.chung_ooi_test4(m, incidence_deg=angles, tangential="total", damping="edem") for m in materials}
    specs, labels = [], []
    for m in materials:
        for th in angles:
            a = math.radians(th)
            specs.append(
                (
                    _material_params(m, restitution=e, static_friction=mu),
                    [speed * math.sin(a), 0.0, -speed * math.cos(a)],
                )
            )
            labels.append((m, th))
    v_n_min = speed * math.cos(math.radians(angles.max()))
    t_max = max(float(T.hertz_impact(r["E_star"], R, r["mass"], v_n_min)["contact_duration_s"]) for r in refs.values())
    disc = 2.0 / steps_per_contact

    def rows_of(v_after, w_after):
        out = []
        for b, (m, th) in enumerate(labels):
            ref = refs[m]
            k = int(np.argmin(np.abs(angles - th)))
            vt, vn = specs[b][1][0], -specs[b][1][2]
            et = v_after[b, 0] / vt
            w = w_after[b, 1]  # forward-rolling sense for motion along +x on a floor with normal +z
            patch = math.degrees(math.atan2(v_after[b, 0] - w * R, v_after[b, 2]))
            # the friction impulse mu m (1+e) v_n in each quantity's units (its gross-sliding value)
            f_et = mu * (1 + e) * vn / vt
            f_w = 2.5 * mu * (1 + e) * vn / R
            f_angle = math.degrees(math.atan(ref["K"] * mu * (1 + e) / e))
            lever = float(T.hertz_impact(ref["E_star"], R, ref["mass"], vn)["peak_overlap_m"]) / R
            if ref["regime"][k] == "gross_sliding":
                tol_et, tol_w = disc, disc + lever
                why = (
                    f"gross sliding: closed form, exact for any tangential stiffness; time discretisation "
                    f"O(dt/t_c) (tolerance {disc:.0e}); omega and the angle also carry the lever arm: the engine "
                    f"applies F_t at the contact point R - delta (as EDEM), theory at R: <= delta_max/R = "
                    f"{lever:.1e}"
                )
            else:
                beta = abs(float(T.edem_beta(e)))
                tol_et = tol_w = disc + 2 * lever + 2 * beta
                why = (
                    f"partial slip: stick/slip ODE reference, error relative to the friction-impulse scale "
                    f"mu(1+e)v_n (the quantities cross or near zero). Differences: lever R - delta vs R, "
                    f"O(delta_max/R) = {lever:.1e} (checked: vanishes as E grows), jaxdem's tangential damping "
                    f"that the ODE omits, O(|beta|) = {beta:.1e}, discretisation {disc:.0e}"
                )
            tag = f"theta={th:g}"
            out.append(
                row(
                    "chung_ooi_4",
                    f"{m} tangential_restitution {tag}",
                    et,
                    ref["tangential_restitution"][k],
                    tol_et,
                    why,
                    floor=f_et,
                )
            )
            out.append(
                row(
                    "chung_ooi_4",
                    f"{m} rebound_angular_velocity_rad_s {tag}",
                    w,
                    ref["rebound_angular_velocity_rad_s"][k],
                    tol_w,
                    why,
                    floor=f_w,
                )
            )
            out.append(
                row(
                    "chung_ooi_4",
                    f"{m} rebound_angle_deg {tag}",
                    patch,
                    ref["rebound_angle_deg"][k],
                    tol_w,
                    why,
                    floor=f_angle,
                )
            )
        return out

    return specs, 1.5 * t_max, rows_of


def _run_wall_specs(parts, steps_per_contact):
    dt = _wall_dt(steps_per_contact)
    specs = [s for p in parts for s in p[0]]
    n = int(max(p[1] for p in parts) / dt) + 20
    v_after, w_after = _wall_impacts(specs, dt, n)
    rows, start = [], 0
    for p_specs, _, rows_of in parts:
        stop = start + len(p_specs)
        rows += rows_of(v_after[start:stop], w_after[start:stop])
        start = stop
    return rows


def chung_ooi_3(restitutions=(0.2, 0.4, 0.6, 0.8, 1.0), steps_per_contact: float = 400.0) -> list[dict]:
    """Test 3: normal impact on a rigid wall at 3.9 m/s with e = 0.2 ... 1 (Al oxide, cast iron)."""
    return _run_wall_specs([_test3_spec(restitutions, steps_per_contact)], steps_per_contact)


def chung_ooi_4(angles=None, materials=None, steps_per_contact: float = 400.0) -> list[dict]:
    """Test 4: oblique impact on a rigid wall, 3.9 m/s, mu = 0.092, e = 0.98, no initial spin.

    Compared with theory.chung_ooi_test4 (EDEM total-displacement spring, beta from
    EDEM's formula): the closed form in gross sliding, the stick/slip ODE below."""
    return _run_wall_specs([_test4_spec(angles, materials, steps_per_contact)], steps_per_contact)


def chung_ooi_3_and_4(
    restitutions=(0.2, 0.4, 0.6, 0.8, 1.0), angles=None, materials=None, steps_per_contact: float = 400.0
) -> list[dict]:
    """Tests 3 and 4 in one batch (same sphere, wall and step: one compilation)."""
    parts = [_test3_spec(restitutions, steps_per_contact), _test4_spec(angles, materials, steps_per_contact)]
    return _run_wall_specs(parts, steps_per_contact)


def _pair_impact(params, R1, R2, v1, v2, w1, w2, dt, n_steps):
    """Batch of two-sphere impacts along x: sphere 0 (R1) at -x moving at v1 (x), sphere 1
    (R2) at +x moving at v2; w1, w2: [B, 3] spins. Returns final velocities and spins [B, 2, 3]."""
    L = 2 * (R1 + R2)
    model = _hertz_model(dt, (-L, -L, -L), (L, L, L))
    sim = Simulation(model, [R1, R2], [0, 0])
    B = w1.shape[0]
    gap = 0.5 * (v1 - v2) * dt
    pos = np.array([[-R1 - gap / 2, 0.0, 0.0], [R2 + gap / 2, 0.0, 0.0]])
    vel = np.zeros((B, 2, 3))
    vel[:, 0, 0], vel[:, 1, 0] = v1, v2
    st = sim.init(params, np.broadcast_to(pos, (B, 2, 3)), velocity=vel, angular_velocity=np.stack([w1, w2], axis=1))
    st = sim.run(params, st, n_steps)
    sep = np.asarray(st.position[:, 1, 0] - st.position[:, 0, 0])
    if np.any(sep < R1 + R2):
        raise RuntimeError("the spheres are still in contact at the end of the run")
    return np.asarray(st.velocity), np.asarray(st.angular_velocity)


def chung_ooi_7(n_spins: int = 17, steps_per_contact: float = 400.0) -> list[dict]:
    """Test 7: two identical Al-alloy spheres, ±0.2 m/s, equal and opposite spins ω = 2 tanθ.

    The contact points move together (no slip): no friction acts, the spins are
    unchanged, the tangential velocity stays zero and the normal velocity is -e v."""
    inp = T.CHUNG_OOI_INPUTS[7]
    R, v, mu, e = inp["radius"], inp["speed"], inp["friction"], inp["restitution"]
    theta = np.linspace(5.0, 85.0, n_spins)
    omega = (v / R) * np.tan(np.radians(theta))
    ref = T.chung_ooi_test7("aluminium_alloy", omega=omega)
    E_star = float(T.effective_modulus(ref["E"], ref["nu"], ref["E"], ref["nu"]))
    t_c = float(T.hertz_impact(E_star, R / 2, ref["mass"] / 2, 2 * v)["contact_duration_s"])
    dt = t_c / steps_per_contact
    B = len(omega)
    params = broadcast_batch(_material_params("aluminium_alloy", restitution=e, static_friction=mu), B)
    z = np.zeros(B)
    w1 = np.stack([z, z, omega], -1)
    vel, spin = _pair_impact(params, R, R, v, -v, w1, -w1, dt, int(1.6 * steps_per_contact) + 20)
    rows = []
    disc = 2.5 / steps_per_contact
    why_exact = (
        "no slip at the contact (equal and opposite spins): the tangential force is exactly zero, so "
        "the spin and the tangential velocity are unchanged to round-off"
    )
    why_n = f"normal restitution of the damped Hertz contact; first-order time discretisation, 2.5 dt/t_c = {disc:.1e}"
    for b, th in enumerate(theta):
        tag = f"theta={th:g}"
        rows.append(
            row(
                "chung_ooi_7",
                f"final_angular_velocity_rad_s {tag}",
                spin[b, 0, 2],
                ref["final_angular_velocity_rad_s"][b],
                1e-9,
                why_exact,
            )
        )
        rows.append(
            row(
                "chung_ooi_7",
                f"final_tangential_velocity_m_s {tag}",
                vel[b, 0, 1],
                ref["final_tangential_velocity_m_s"][b],
                1e-9,
                why_exact + " (relative to omega R)",
                floor=omega[b] * R,
            )
        )
        rows.append(
            row(
                "chung_ooi_7",
                f"final_normal_velocity_m_s {tag}",
                vel[b, 0, 0],
                ref["final_normal_velocity_m_s"][b],
                disc,
                why_n,
            )
        )
    return rows


def chung_ooi_8(angles=None, steps_per_contact: float = 400.0) -> list[dict]:
    """Test 8: a spinning Al-alloy sphere (R1 = 0.1 m, 0.2 m/s, spin V_s/R1) hits a sphere of
    R2 = 0.5 m at rest; μ = 0.4, e = 0.5; V_s = V_n tanθ.

    Rigid-body theory (theory.chung_ooi_test8) is exact in gross sliding, where the
    friction impulse is μ m*(1+e)V_n whatever the tangential stiffness. Below the
    gross-sliding threshold of the elastic contact (total spring, theory.gross_sliding_threshold)
    the tangential result depends on the tangential compliance and on jaxdem's
    tangential damping (β = -0.22 at e = 0.5), which no reference in theory.py models:
    there only the normal velocity is compared."""
    inp = T.CHUNG_OOI_INPUTS[8]
    R1, R2, V_n, mu, e = inp["radius"], inp["radius_2"], inp["speed"], inp["friction"], inp["restitution"]
    angles = np.asarray(np.arange(85.0, 0.0, -5.0) if angles is None else angles, float)
    ref = T.chung_ooi_test8("aluminium_alloy", incidence_deg=angles)
    mat = T.CHUNG_OOI_MATERIALS["aluminium_alloy"]
    E_star = float(T.effective_modulus(mat["E"], mat["nu"], mat["E"], mat["nu"]))
    G_star = float(T.effective_shear_modulus(mat["E"], mat["nu"], mat["E"], mat["nu"]))
    kappa = float(T.tangential_stiffness_ratio(E_star, G_star))
    psi_gs = T.gross_sliding_threshold(kappa, e, 3.5, "total")
    m1 = ref["mass"]
    m2 = float(T.sphere_mass(R2, mat["rho"]))
    R_star, m_star = float(T.effective_radius(R1, R2)), float(T.effective_mass(m1, m2))
    hz = T.hertz_impact(E_star, R_star, m_star, V_n)
    dt = float(hz["contact_duration_s"]) / steps_per_contact
    B = len(angles)
    params = broadcast_batch(_material_params("aluminium_alloy", restitution=e, static_friction=mu), B)
    V_s = V_n * np.tan(np.radians(angles))
    z = np.zeros(B)
    w1 = np.stack([z, z, V_s / R1], -1)
    vel, spin = _pair_impact(params, R1, R2, V_n, 0.0, w1, np.zeros_like(w1), dt, int(1.6 * steps_per_contact) + 20)
    slip = vel[:, 0, 1] + spin[:, 0, 2] * R1 - vel[:, 1, 1] + spin[:, 1, 2] * R2
    lever = float(hz["peak_overlap_m"]) / R1
    disc = 2.5 / steps_per_contact
    scale_v = mu * (1 + e) * m_star * V_n / m1  # tangential velocity change of sphere 1 in gross sliding
    rows = []
    for b, th in enumerate(angles):
        tag = f"theta={th:g}"
        psi1 = float(T.normalised_incidence(math.tan(math.radians(th)), kappa, mu, e))
        rows.append(
            row(
                "chung_ooi_8",
                f"final_normal_velocity_m_s {tag}",
                vel[b, 0, 0],
                ref["final_normal_velocity_m_s"][b],
                disc,
                f"normal restitution, first-order time discretisation 2.5 dt/t_c = {disc:.1e}",
            )
        )
        if psi1 < psi_gs:
            continue
        beta = abs(float(T.edem_beta(e)))
        tol = disc + 0.1 * beta
        why = (
            f"gross sliding (psi1 = {psi1:.2f} >= {psi_gs:.2f}): rigid-body impulse mu m*(1+e)V_n; discretisation "
            f"{disc:.0e}; spin and slip also carry the lever arm R - delta/2 vs R (<= delta_max/R1 = {lever:.1e}); "
            f"relative to the gross-sliding change (floor). With tangential damping (|beta| = {beta:.2f}) the "
            f"LAMMPS/LIGGGHTS rescale rule (spring + damping = Coulomb limit) stores a backward spring while "
            f"c|v_t| > mu F_el early in the contact, and the force then dips below the limit: impulse deficit "
            f"0.9-1.5 % at e = 0.5, 0.13 % at e = 0.8, 0.01 % at e = 0.95 (measured; a property of the rule, "
            f"reported): tolerance + 0.1 |beta|"
        )
        rows.append(
            row(
                "chung_ooi_8",
                f"final_tangential_velocity_m_s {tag}",
                vel[b, 0, 1],
                ref["final_tangential_velocity_m_s"][b],
                tol,
                why,
                floor=scale_v,
            )
        )
        rows.append(
            row(
                "chung_ooi_8",
                f"final_angular_velocity_rad_s {tag}",
                spin[b, 0, 2],
                ref["final_angular_velocity_rad_s"][b],
                tol + lever,
                why,
                floor=2.5 * scale_v / R1,
            )
        )
        rows.append(
            row(
                "chung_ooi_8",
                f"contact_tangential_restitution {tag}",
                slip[b] / V_s[b],
                ref["contact_tangential_restitution"][b],
                tol + lever,
                why,
                floor=3.5 * scale_v / V_s[b],
            )
        )
    return rows


# ---------------------------------------------------------------------------
# JKR cohesion
# ---------------------------------------------------------------------------

JKR_MATERIAL = {"E": 1.0e7, "nu": 0.3, "rho": 1000.0, "gamma": 0.12, "R": 1.0e-3}


def _jkr_law_force(E_star, G_star, R_star, gamma):
    """Normal force of the engine's JKR law (jaxdem.contact.jkr.jkr_normal) for one pair
    at rest, as a jitted function of the overlap δ (float64)."""
    from ..contact.geometry import PairConstants

    c = PairConstants(
        youngs_eff=jnp.float64(E_star),
        shear_eff=jnp.float64(G_star),
        beta=jnp.float64(0.0),
        static_friction=jnp.float64(0.0),
        rolling_friction=jnp.float64(0.0),
        surface_energy=jnp.float64(gamma),
        rolling_damping=jnp.float64(0.0),
    )
    zero3 = jnp.zeros(3)

    def force(delta):
        g = ContactGeometry(
            overlap=delta,
            normal=jnp.array([1.0, 0.0, 0.0]),
            rel_velocity=zero3,
            rel_angular_velocity=zero3,
            radius_eff=jnp.float64(R_star),
            mass_eff=jnp.float64(1.0),
            inertia_eff=jnp.float64(1.0),
            rolling_inertia=jnp.float64(1.0),
            lever=jnp.float64(R_star),
            in_range=jnp.bool_(True),
        )
        n = jkr_normal(g, c)
        return n.force, n.contact_radius, n.active

    return jax.jit(force)


def jkr_law() -> list[dict]:
    """Law level: the engine's JKR force over overlaps, for a sphere pair (R* = R/2).

    Pull-off = -min_δ F(δ) vs 3πγR*; zero-load contact radius and overlap vs
    (9πγR*²/E*)^(1/3) and a0²/(3R*); the range ends at δ_c = -3a_c²/R*."""
    from scipy.optimize import brentq, minimize_scalar

    m = JKR_MATERIAL
    E_star = float(T.effective_modulus(m["E"], m["nu"], m["E"], m["nu"]))
    G_star = float(T.effective_shear_modulus(m["E"], m["nu"], m["E"], m["nu"]))
    R_star = m["R"] / 2
    gamma = m["gamma"]
    ref = T.jkr_reference(gamma, R_star, E_star)
    law = _jkr_law_force(E_star, G_star, R_star, gamma)

    def F(d):
        return float(law(jnp.float64(d))[0])

    d_c, d_0 = ref["separation_overlap_m"], ref["zero_load_overlap_m"]
    res = minimize_scalar(F, bounds=(d_c, d_0), method="bounded", options={"xatol": 1e-12 * abs(d_c)})
    d_zero = brentq(F, res.x, 10 * d_0, xtol=1e-15 * d_0, rtol=1e-15)
    a_zero = float(law(jnp.float64(d_zero))[1])
    # the attraction ends at δ_c: force just inside the range, and none just outside
    d_near = d_c * (1 - 1e-10)
    inside = F(d_near)
    outside_active = bool(law(jnp.float64(d_c * (1 + 1e-10)))[2])
    # the whole stable branch against theory's brentq inverse, away from the branch point
    sweep = np.linspace(d_c * (1 - 1e-4), 20 * d_0, 400)
    f_law = np.asarray(jax.vmap(lambda d: law(d)[0])(jnp.asarray(sweep)))
    f_ref = T.jkr_force(T.jkr_contact_radius(sweep, gamma, R_star, E_star), gamma, R_star, E_star)
    sweep_err = float(np.max(np.abs(f_law - f_ref)))
    why_min = (
        "minimum of the law's force over a bounded scalar search (xatol 1e-12 |δ_c|); F is flat there, so the "
        "error is the Newton solve's round-off (4 iterations from a bracketing start + 1 differentiable step)"
    )
    rows = [
        row("jkr_pull_off", "pull_off_force_N (law, sphere pair)", -res.fun, ref["pull_off_force_N"], 1e-9, why_min),
        row(
            "jkr_zero_load_radius",
            "zero_load_contact_radius_m (law, sphere pair)",
            a_zero,
            ref["zero_load_radius_m"],
            1e-9,
            "root of F(δ) = 0 by brentq to round-off; a from the law's Newton solve",
        ),
        row(
            "jkr_zero_load_radius",
            "zero_load_overlap_m (law, sphere pair)",
            d_zero,
            ref["zero_load_overlap_m"],
            1e-9,
            "root of F(δ) = 0 by brentq to round-off",
        ),
        row(
            "jkr_force_curve",
            "max |F_law - F_theory| over δ in [δ_c(1-1e-4), 20 δ0] (400 points), N",
            sweep_err,
            0.0,
            1e-10,
            "law vs theory's brentq inverse of δ(a), relative to the pull-off force: round-off of the Newton solve",
            floor=ref["pull_off_force_N"],
        ),
        row(
            "jkr_separation",
            "force_near_separation_N (law, δ = δ_c (1 - 1e-10))",
            inside,
            float(T.jkr_force(T.jkr_contact_radius(d_near, gamma, R_star, E_star), gamma, R_star, E_star)),
            1e-8,
            "same δ through theory's brentq inverse; within ~1e-6 |δ_c| of the branch point the two roots of "
            "δ(a) = δ nearly coincide; the law's Newton solve starts from an upper bound built around the branch "
            "point, so it converges there too (measured 6.5e-12; 1e-8 leaves room for other platforms)",
        ),
        row(
            "jkr_separation",
            "contact_active_beyond_separation (law, δ = δ_c (1 + 1e-10), 1 = yes)",
            float(outside_active),
            0.0,
            0.0,
            "beyond δ_c no JKR contact exists (EDEM convention)",
            floor=1.0,
        ),
    ]
    return rows


def _jkr_wall_sim(dt, margin):
    m = JKR_MATERIAL
    R = m["R"]
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    model = Model(
        dt=dt,
        domain_lower=(-3 * R, -3 * R, -R),
        domain_upper=(3 * R, 3 * R, 6 * R),
        law=ContactLaw(normal="jkr", rolling="none"),
        walls=(floor,),
        gravity=(0.0, 0.0, 0.0),
        attraction_margin=margin,
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
    )
    return Simulation(model, [R, R], [0, 0])


def jkr_wall(n_steps: int = 8000) -> list[dict]:
    """Dynamic JKR checks against a rigid cohesive plane (R* = R):

    * settling: a sphere released at rest touching the plane (δ = 0), zero gravity,
      e = 0.3, settles where F = 0: overlap a0²/(3R*) and contact radius a0;
    * pull-off: a sphere of huge density (it stands in for a held sphere) with the
      plane drawn away at constant speed (through the JKR range in 0.8 ``n_steps``):
      displacement-controlled separation passes the force minimum -3πγR* and lets
      go at δ_c = -3 a_c²/R*. Both runs share one compiled trace of ``n_steps``."""
    m = JKR_MATERIAL
    R, gamma = m["R"], m["gamma"]
    G = float(T.shear_modulus(m["E"], m["nu"]))
    E_star = 1.0 / ((1 - m["nu"] ** 2) / m["E"] + (1 - 0.25**2) / (2 * RIGID_WALL_G * 1.25))
    ref = T.jkr_reference(gamma, R, E_star)
    dt = 1.0e-6
    sim = _jkr_wall_sim(dt, 1.2 * abs(ref["separation_overlap_m"]))

    def params(rho, e):
        return make_params(
            shear_modulus=[G],
            poisson=[m["nu"]],
            density=[rho],
            restitution=e,
            static_friction=0.0,
            surface_energy=0.0,
            wall_surface_energy=gamma,
            wall_shear_modulus=(RIGID_WALL_G,),
            wall_poisson=(0.25,),
        )

    p0 = np.array([0.0, 0.0, R])
    pos = np.stack([p0, _dummy_above(p0, R)])

    def observe(s, f):
        return f.force[:, 0, 2], R - (s.position[:, 0, 2] - s.walls[0].offset[:, 2]), s.velocity[:, 0]

    # settling
    p_settle = params(m["rho"], 0.3)
    _, (_, overlap, v) = _trace(sim, p_settle, sim.init(p_settle, pos), n_steps, observe)
    d_settle = float(overlap[-1, 0])
    v_left = float(np.abs(v[-1, 0]).max())
    a_settle = float(T.jkr_contact_radius(d_settle, gamma, R, E_star))
    # pull-off, starting from the zero-load overlap
    p_pull = params(1.0e9, 1.0)
    span = ref["zero_load_overlap_m"] - ref["separation_overlap_m"]
    pull_speed = span / (0.8 * n_steps * dt)
    st = sim.init(p_pull, pos - np.array([0.0, 0.0, ref["zero_load_overlap_m"]]))
    st = sim.set_wall(st, "floor", velocity=(0.0, 0.0, -pull_speed))
    _, (fz, overlap, _) = _trace(sim, p_pull, st, n_steps, observe)
    fz, overlap = fz[:, 0], overlap[:, 0]
    on = np.nonzero(fz != 0)[0]
    last = overlap[on[-1]]
    step = pull_speed * dt
    osc = v_left
    return [
        row(
            "jkr_zero_load_radius",
            "settled_overlap_m (sphere on cohesive wall, zero gravity)",
            d_settle,
            ref["zero_load_overlap_m"],
            1e-6,
            f"damped (e = 0.3) oscillation about the F = 0 point, {n_steps} steps ~ 25 e-folding times; "
            f"residual speed {osc:.1e} m/s",
        ),
        row(
            "jkr_zero_load_radius",
            "settled_contact_radius_m (sphere on cohesive wall, zero gravity)",
            a_settle,
            ref["zero_load_radius_m"],
            1e-6,
            "a from the settled overlap through the inverse of δ(a) (theory)",
        ),
        row(
            "jkr_pull_off",
            "pull_off_force_N (wall drawn away at constant speed)",
            -fz.min(),
            ref["pull_off_force_N"],
            1e-6,
            f"largest sampled tensile force; overlap steps of {step:.0e} m around a flat minimum, the sphere "
            "moves < 1e-3 of the span (its density is 1e9 kg/m³), no damping (e = 1)",
        ),
        row(
            "jkr_separation",
            "last_overlap_in_contact_m (wall drawn away)",
            last,
            ref["separation_overlap_m"],
            step / abs(ref["separation_overlap_m"]) + 1e-6,
            "the contact must persist down to δ_c; sampling error one overlap step v dt",
        ),
    ]


# ---------------------------------------------------------------------------
# conservation and invariances
# ---------------------------------------------------------------------------


def _box_walls(L):
    return tuple(
        PlaneWall(f"{name}", tuple(-L * np.asarray(n, float)), n)
        for name, n in (
            ("x-", (1, 0, 0)),
            ("x+", (-1, 0, 0)),
            ("y-", (0, 1, 0)),
            ("y+", (0, -1, 0)),
            ("z-", (0, 0, 1)),
            ("z+", (0, 0, -1)),
        )
    )


def energy_conservation(
    n_spheres: int = 8, duration: float = 0.06, steps_per_contact: float = 100.0, seed: int = 0
) -> list[dict]:
    """e = 1, μ = 0, no gravity: spheres in a box of six planes. The kinetic energy at
    every instant without any contact equals the initial one."""
    rng = np.random.default_rng(seed)
    R, E, nu, rho, speed = 5e-3, 1.0e9, 0.25, 2800.0, 1.0
    L = 5 * R
    G = float(T.shear_modulus(E, nu))
    params = make_params(
        shear_modulus=[G],
        poisson=[nu],
        density=[rho],
        restitution=1.0,
        static_friction=0.0,
        wall_shear_modulus=(RIGID_WALL_G,),
        wall_poisson=(0.25,),
    )
    m = float(T.sphere_mass(R, rho))
    E_pp = float(T.effective_modulus(E, nu, E, nu))
    t_c = float(T.hertz_impact(E_pp, R / 2, m / 2, 3 * speed)["contact_duration_s"])  # the fastest contacts
    dt = t_c / steps_per_contact
    model = Model(
        dt=dt,
        domain_lower=(-L, -L, -L),
        domain_upper=(L, L, L),
        law=ContactLaw(rolling="none"),
        walls=_box_walls(L),
        gravity=(0.0, 0.0, 0.0),
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
    )
    radii = np.full(n_spheres, R)
    sim = Simulation(model, radii, np.zeros(n_spheres, int))
    # start as a loose lattice (gaps 0.1 R: every sphere has neighbours in reach, which Simulation.init
    # needs) with random velocities; then give every row room for all other spheres (no overflow later)
    k = int(math.ceil(n_spheres ** (1 / 3)))
    g = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), -1).reshape(-1, 3)[:n_spheres]
    pos = (g - (k - 1) / 2) * 2.1 * R
    vel = rng.normal(size=(n_spheres, 3))
    vel *= speed / np.linalg.norm(vel, axis=1, keepdims=True)
    st = sim.init(params, pos, velocity=vel)
    st = sim.reallocate(st, grow=(n_spheres - 1) / st.nbrs.idx.shape[-1] + 0.01)
    n = int(duration / dt)
    pb = broadcast_batch(params, 1)

    def observe(s, f):
        return _kinetic_energy(pb, s), f.max_overlap_ratio > 0

    _, (ke, touching) = _trace(sim, params, st, n, observe)
    ke, touching = ke[:, 0], touching[:, 0]
    free = ~touching
    onsets = int(np.sum(touching[1:] & ~touching[:-1]))
    dev = float(np.max(np.abs(ke[free] - ke[0])) / ke[0])
    last = int(np.nonzero(free)[0][-1])
    tol = 0.4 / steps_per_contact**2
    why = (
        f"symplectic Euler, dt = t_c/{steps_per_contact:g} (t_c of the fastest contacts): the energy error "
        f"of a Hertz contact is bounded while it lasts and second order in dt/t_c after it (measured: 4.7e-6, "
        f"5.8e-7, 1.2e-7 at t_c/100, /200, /400 for {onsets} contact episodes); tolerance 0.4 (dt/t_c)^2"
    )
    return [
        row(
            "energy_conservation",
            f"max |KE - KE0|/KE0 at contact-free steps ({n_spheres} spheres, box)",
            dev,
            0.0,
            tol,
            why,
            floor=1.0,
        ),
        row("energy_conservation", "kinetic energy at the last contact-free step, J", ke[last], ke[0], tol, why),
    ]


def _cluster(n: int = 100, R0: float = 1.0e-3, seed: int = 1, overlap: float = 1e-3):
    """A random polydisperse aggregate (radii uniform in [0.8, 1.2] R0): each sphere
    is attached to a random earlier one with an overlap of ``overlap`` x the smaller
    radius (about the JKR zero-load overlap of the cluster material), and kept
    only if it overlaps no other sphere by more than 1 %. Random velocities
    (0.05 m/s) and spins (50 rad/s)."""
    rng = np.random.default_rng(seed)
    radii = R0 * rng.uniform(0.8, 1.2, n)
    pos = np.zeros((n, 3))
    for i in range(1, n):
        while True:
            k = rng.integers(i)
            u = rng.normal(size=3)
            u /= np.linalg.norm(u)
            x = pos[k] + u * (radii[k] + radii[i] - overlap * min(radii[k], radii[i]))
            d = np.linalg.norm(pos[:i] - x, axis=1)
            ov = (radii[:i] + radii[i] - d) / np.minimum(radii[:i], radii[i])
            ov[k] = 0.0
            if ov.max() < 0.01:
                pos[i] = x
                break
    pos -= pos.mean(0)
    vel = rng.normal(scale=0.05, size=(n, 3))
    omega = rng.normal(scale=50.0, size=(n, 3))
    return radii, pos, vel, omega


def _cluster_sim(radii, pos, margin, skin=None, cell_list=True, dt=None, params=None):
    span = np.abs(pos).max() + 3 * radii.max()
    dt = dt or 0.1 * float(rayleigh_time(radii.min(), 1000.0, params.particles.shear_modulus[0], 0.3))
    model = Model(
        dt=dt,
        domain_lower=(-span,) * 3,
        domain_upper=(span,) * 3,
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        gravity=(0.0, 0.0, 0.0),
        attraction_margin=margin,
        dtype="float64",
        skin=skin,
        cell_list=cell_list,
    )
    return Simulation(model, radii, np.zeros(len(radii), int))


def _cluster_params():
    G = float(T.shear_modulus(1.0e7, 0.3))
    return make_params(
        shear_modulus=[G],
        poisson=[0.3],
        density=[1000.0],
        restitution=0.5,
        static_friction=0.5,
        rolling_friction=0.1,
        surface_energy=0.05,
    )


def _member(tree, b=0):
    return jax.tree_util.tree_map(lambda x: x[b], tree)


def _same_forces_rows(test, quantities, a, b, why, scale_f, scale_t, tolerance=1e-13):
    """Two rows asserting that force results ``a`` and ``b`` agree to round-off (force, torque)."""
    return [
        row(
            test,
            quantities[0],
            np.abs(np.asarray(a.force) - np.asarray(b.force)).max(),
            0.0,
            tolerance,
            why,
            floor=scale_f,
        ),
        row(
            test,
            quantities[1],
            np.abs(np.asarray(a.torque) - np.asarray(b.torque)).max(),
            0.0,
            tolerance,
            why,
            floor=scale_t,
        ),
    ]


def invariances(n: int = 100, warm_steps: int = 50) -> list[dict]:
    """On a dense polydisperse cluster with friction, constant-torque rolling and JKR
    (random velocities and spins, no walls, no gravity), after ``warm_steps`` steps
    so that the tangential history is non-zero:

    * Newton's third law: |Σ F| / Σ |F| (pair forces only: no gravity, no walls);
    * neighbour list = all pairs: forces from the cell-list rows equal forces from
      rows holding every other particle (history carried by partner id);
    * forces unchanged by a neighbour rebuild at the same positions."""
    params = _cluster_params()
    radii, pos, vel, omega = _cluster(n)
    E_star = float(T.effective_modulus(1.0e7, 0.3, 1.0e7, 0.3))
    margin = 1.2 * abs(T.jkr_separation_overlap(0.05, radii.max() / 2, E_star))
    sim = _cluster_sim(radii, pos, margin, params=params)
    st = sim.init(params, pos, velocity=vel, angular_velocity=omega)
    st = sim.run(params, st, warm_steps)
    pb = sim.check_params(broadcast_batch(params, 1))
    p0, s0 = _member(pb), _member(st)
    compute = jax.jit(lambda p, s: forces_mod.compute(sim.model, p, s, sim.wall_aux))
    res = compute(p0, s0)
    f = np.asarray(res.force)
    n_contacts = int(np.asarray(res.n_contacts).sum()) // 2
    xi = float(np.abs(np.asarray(s0.history.tangential)).max())
    newton = float(np.linalg.norm(f.sum(0)) / np.linalg.norm(f, axis=1).sum())
    why_n = (
        f"each pair is evaluated once and its force added to one particle and subtracted from the other, "
        f"so the pair forces cancel up to the order of the per-particle sums (N = {len(radii)}, "
        f"{n_contacts} contacts, max |ξ| = {xi:.1e} m)"
    )
    rows = [
        row(
            "newton_third_law",
            "|sum F| / sum |F| (JKR + friction + rolling cluster)",
            newton,
            0.0,
            1e-13,
            why_n,
            floor=1.0,
        )
    ]
    # all pairs: every row lists all other particles
    N = len(radii)
    all_idx = np.array([[j for j in range(N) if j != i] for i in range(N)], np.int32)
    slots, _ = neighbors.pair_slots(jnp.asarray(all_idx), N * (N - 1) // 2)
    hist = jax.jit(sim._carry_history)(s0.nbrs.idx, s0.pair_slots, jnp.asarray(all_idx), slots, s0.history)
    s_all = s0.replace(nbrs=s0.nbrs.set(idx=jnp.asarray(all_idx)), history=hist, pair_slots=slots)
    res_all = compute(p0, s_all)
    scale_f = np.abs(f).max()
    scale_t = np.abs(np.asarray(res.torque)).max()
    why_a = (
        "same pair law on rows with all N-1 partners: only the order of the per-particle sums differs "
        "(padding slots add exact zeros), so round-off, relative to the largest force / torque"
    )
    rows += _same_forces_rows(
        "neighbour_list_vs_all_pairs",
        ("max |F_list - F_all|, N", "max |tau_list - tau_all|, N m"),
        res,
        res_all,
        why_a,
        scale_f,
        scale_t,
    )
    # rebuild at the same positions. jax-md rebuilds in the same slot order when nothing moved, so the
    # slots of every row are first shuffled (partner ids and history together: still a valid state),
    # and the rebuild has to carry the history back by partner id
    rng = np.random.default_rng(7)
    perm = np.argsort(rng.random(np.asarray(st.nbrs.idx).shape), axis=-1)
    shuffled_idx = jnp.asarray(np.take_along_axis(np.asarray(st.nbrs.idx), perm, -1))
    P = st.pair_slots.shape[-1]
    shuffled_slots = jax.vmap(lambda idx: neighbors.pair_slots(idx, P)[0])(shuffled_idx)
    if sim.pair_history:  # the half list follows the shuffled rows: its pairs come in another order
        shuffled_hist = jax.vmap(sim._carry_history)(
            st.nbrs.idx, st.pair_slots, shuffled_idx, shuffled_slots, st.history
        )
    else:
        shuffled_hist = ContactHistory(
            *(jnp.asarray(np.take_along_axis(np.asarray(h), perm[..., None], -2)) for h in st.history)
        )
    st_s = st.replace(nbrs=st.nbrs.set(idx=shuffled_idx), history=shuffled_hist, pair_slots=shuffled_slots)
    st_r = sim._jit_rebuild(st_s)
    s_r = _member(st_r)
    moved = int(np.sum(np.asarray(st_r.nbrs.idx) != shuffled_idx))
    res_r = compute(p0, s_r)
    why_r = (
        f"rebuild at the same positions from shuffled slots ({moved} slots changed partner); the history "
        f"is carried by partner id, so the forces equal the original ones to round-off"
    )
    rows += _same_forces_rows(
        "rebuild_invariance",
        ("max |F_before - F_after| across a rebuild, N", "max |tau_before - tau_after| across a rebuild, N m"),
        res,
        res_r,
        why_r,
        scale_f,
        scale_t,
    )
    return rows


def skin_invariance(n: int = 60, n_steps: int = 300, skins=(0.01, 0.6)) -> list[dict]:
    """Two runs of a settling cohesive aggregate on a floor (gravity, friction, rolling,
    JKR) that differ only in the neighbour skin, hence in how often the list is
    rebuilt (and its slots reordered): the trajectories agree to round-off, which
    proves that the tangential/rolling history is carried across rebuilds."""
    params = _cluster_params()
    radii, pos, vel, omega = _cluster(n, seed=2)
    pos[:, 2] += -np.min(pos[:, 2] - radii)  # lowest sphere touches the floor
    E_star = float(T.effective_modulus(1.0e7, 0.3, 1.0e7, 0.3))
    margin = 1.2 * abs(T.jkr_separation_overlap(0.05, radii.max(), E_star))
    span = np.abs(pos).max() + 3 * radii.max()
    dt = 0.1 * float(rayleigh_time(radii.min(), 1000.0, params.particles.shear_modulus[0], 0.3))
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    out, sims = [], []  # final states, simulations
    for skin in skins:
        model = Model(
            dt=dt,
            domain_lower=(-span, -span, -radii.max()),
            domain_upper=(span, span, 2 * span),
            law=ContactLaw(normal="jkr", rolling="constant_torque"),
            walls=(floor,),
            attraction_margin=margin,
            dtype="float64",
            skin=skin * radii.max(),
        )
        sim = Simulation(model, radii, np.zeros(n, int))
        st = sim.init(params, pos, velocity=vel, angular_velocity=omega)
        st = sim.run(params, st, n_steps)
        out.append(st)
        sims.append(sim)
    # control: the same run with the contact history wiped once half-way shows how much the
    # trajectory depends on the history that the two runs must agree on
    sim0 = sims[0]
    st = sim0.init(params, pos, velocity=vel, angular_velocity=omega)
    st = sim0.run(params, st, n_steps // 2)
    st = st.replace(history=jax.tree_util.tree_map(jnp.zeros_like, st.history))
    st = sim0.run(params, st, n_steps - n_steps // 2)
    control = float(np.abs(np.asarray(st.position) - np.asarray(out[0].position)).max()) / radii.max()
    a, b = out
    dx = float(np.abs(np.asarray(a.position) - np.asarray(b.position)).max())
    dw = float(np.abs(np.asarray(a.angular_velocity) - np.asarray(b.angular_velocity)).max())
    w_scale = float(np.abs(np.asarray(a.angular_velocity)).max())
    moved = float(np.abs(np.asarray(a.position[0]) - pos).max())
    rebuilds = [int(s.n_rebuilds[0]) for s in out]
    xi = float(np.abs(np.asarray(a.history.tangential)).max())
    why = (
        f"skins {skins[0]:g} and {skins[1]:g} R_max: {rebuilds[0]} vs {rebuilds[1]} rebuilds in {n_steps} steps "
        f"(spheres moved up to {moved / radii.max():.2f} R, max |ξ| = {xi:.1e} m); only the order of the "
        f"per-row force sums differs, so round-off (1e-16) amplified by the contact dynamics over the run; "
        f"control: wiping the history once half-way moves the spheres by {control:.1e} R"
    )
    return [
        row(
            "skin_invariance",
            "max |x_skin1 - x_skin2| / R_max after the run",
            dx / radii.max(),
            0.0,
            1e-9,
            why,
            floor=1.0,
        ),
        row("skin_invariance", "max |w_skin1 - w_skin2| / max |w| after the run", dw, 0.0, 1e-9, why, floor=w_scale),
    ]


# ---------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------

GRAD_FIELDS = (
    ("particles", "shear_modulus"),
    ("particles", "poisson"),
    ("particles", "density"),
    ("walls", "shear_modulus"),
    ("walls", "poisson"),
    ("pp", "restitution"),
    ("pp", "static_friction"),
    ("pp", "rolling_friction"),
    ("pp", "surface_energy"),
    ("pp", "rolling_damping"),
    ("pw", "restitution"),
    ("pw", "static_friction"),
    ("pw", "rolling_friction"),
    ("pw", "surface_energy"),
    ("pw", "rolling_damping"),
)


def _get(params, group, field):
    return getattr(getattr(params, group), field)


def _set(params, group, field, value):
    sub = dataclasses.replace(getattr(params, group), **{field: value})
    return dataclasses.replace(params, **{group: sub})


def _grad_scene(n: int = 12, seed: int = 3):
    """A small cohesive aggregate resting on a floor, sliding and spinning (JKR, CDT rolling, gravity)."""
    G = float(T.shear_modulus(1.0e7, 0.3))
    params = make_params(
        shear_modulus=[G],
        poisson=[0.3],
        density=[1000.0],
        restitution=0.5,
        static_friction=0.3,
        rolling_friction=0.05,
        surface_energy=0.05,
        wall_shear_modulus=(G,),
        wall_poisson=(0.25,),
        wall_restitution=0.6,
        wall_static_friction=0.4,
        wall_rolling_friction=0.08,
        wall_surface_energy=0.04,
    )
    radii, pos, vel, omega = _cluster(n, seed=seed)
    pos[:, 2] += -np.min(pos[:, 2] - radii) - 1e-3 * radii.min()  # lowest sphere slightly in contact
    vel[:, 2] = 0.0
    E_star = float(T.effective_modulus(1.0e7, 0.3, 1.0e7, 0.3))
    margin = 1.2 * abs(T.jkr_separation_overlap(0.05, radii.max(), E_star))
    span = max(np.abs(pos).max(), radii.sum()) + 3 * radii.max()  # also room for the touching chain
    dt = 0.2 * float(rayleigh_time(radii.min(), 1000.0, G, 0.3))
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    model = Model(
        dt=dt,
        domain_lower=(-span, -span, -radii.max()),
        domain_upper=(span, span, 2 * span),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=(floor,),
        attraction_margin=margin,
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
    )
    return Simulation(model, radii, np.zeros(n, int)), params, pos, vel, omega


def _observable(params, state):
    """Total kinetic energy [J] per member (translational + rotational)."""
    return _kinetic_energy(params, state)


def _touching_chain(radii):
    """Spheres in a row on the floor: every floor contact at overlap exactly 0 in float64
    (z_i == r_i) and each neighbour pair at overlap exactly 0 where x_{i+1} - x_i == r_i + r_{i+1}
    can be met bit for bit, else apart by a few ulps. Returns positions and the exact-pair count."""
    x = np.zeros(len(radii))
    x[0] = -0.5 * float(np.sum(2 * radii))
    exact = 0
    for i in range(1, len(radii)):
        s = radii[i - 1] + radii[i]
        xi = x[i - 1] + s
        while xi - x[i - 1] < s:
            xi = np.nextafter(xi, np.inf)
        exact += int(xi - x[i - 1] == s)
        x[i] = xi
    return np.stack([x, np.zeros_like(x), radii.copy()], -1), exact


def gradients(n: int = 12, n_steps: int = 144, rel_step: float = 1e-5) -> list[dict]:
    """jax.grad through ``sim.rollout`` vs central finite differences for every
    calibratable parameter (float64). Observable: kinetic energy after ``n_steps``
    (n_steps = k², so the default checkpoint segments divide it evenly).

    Compared as logarithmic sensitivities p ∂f/∂p; FD step ``rel_step`` × p (all
    2 x 15 perturbed runs). Then NaN-freedom: the gradient of a
    rollout that starts with every contact at overlap exactly 0 and every velocity
    and spin exactly 0 (with and without cohesion) is finite."""
    sim, params, pos, vel, omega = _grad_scene(n)
    st1 = sim.init(params, pos, velocity=vel, angular_velocity=omega)
    # every row can hold all other spheres: the rollout (which cannot reallocate) never overflows
    st1 = sim.reallocate(st1, grow=(n - 1) / st1.nbrs.idx.shape[-1] + 0.01)
    p1 = sim.check_params(broadcast_batch(params, 1))

    def loss(p, s):
        return _observable(p, sim.rollout(p, s, n_steps))[0]

    value_and_grad = jax.jit(jax.value_and_grad(loss))
    f0, grad = value_and_grad(p1, st1)
    # finite differences with the same compiled function (same shapes: no recompilation)
    fB = []
    for group, field in GRAD_FIELDS:
        for sign in (1.0, -1.0):
            x = np.asarray(_get(p1, group, field)) * (1.0 + sign * rel_step)
            fB.append(float(value_and_grad(_set(p1, group, field, jnp.asarray(x)), st1)[0]))
    sens_g, sens_fd, names = [], [], []
    for k, (group, field) in enumerate(GRAD_FIELDS):
        v = float(np.asarray(_get(params, group, field)).ravel()[0])
        g = float(np.asarray(_get(grad, group, field)).sum())  # single type / material: one entry
        fd = (fB[2 * k] - fB[2 * k + 1]) / (2 * rel_step * v) if v != 0 else 0.0
        sens_g.append(v * g)
        sens_fd.append(v * fd)
        names.append(f"{group}.{field}")
    floor = 1e-6 * max(abs(x) for x in sens_fd)
    rows = []
    why = (
        f"central differences with step {rel_step:g} p: truncation O(step^2) ~ 1e-10, round-off of the simulated "
        f"f (~1e-15 f: order of the force sums) / step ~ 1e-10 f (smaller steps are worse: measured), plus rare "
        f"stick/slip or contact-onset switches between p - h and p + h; tolerance 1e-4 of the sensitivity "
        f"(floor 1e-6 of the largest, for parameters the scene hardly uses); "
        f"f = KE after {n_steps} steps = {float(f0):.3e} J"
    )
    for name, g, fd in zip(names, sens_g, sens_fd, strict=True):
        unused = " (unused by constant-torque rolling: both exactly zero)" if name.endswith("rolling_damping") else ""
        rows.append(row("gradient_vs_fd", f"p dKE/dp, {name}{unused}", g, fd, 1e-4, why, floor=floor))
    # NaN-freedom at the singular points, with the same compiled gradient
    chain, exact = _touching_chain(sim.radius)
    st0 = st1.replace(
        position=jnp.asarray(chain[None]),
        velocity=jnp.zeros_like(st1.velocity),
        angular_velocity=jnp.zeros_like(st1.angular_velocity),
        history=jax.tree_util.tree_map(jnp.zeros_like, st1.history),
    )
    st0 = sim._jit_rebuild(st0)
    assert bool(np.all(np.asarray(st0.active))), "the touching chain must lie inside the domain"
    for label, gamma in (("with cohesion", None), ("cohesionless (JKR law with gamma = 0: Hertz)", 0.0)):
        p = p1
        if gamma is not None:
            p = _set(
                _set(p, "pp", "surface_energy", jnp.zeros_like(p.pp.surface_energy)),
                "pw",
                "surface_energy",
                jnp.zeros_like(p.pw.surface_energy),
            )
        _, g0 = value_and_grad(p, st0)
        bad = sum(int(np.sum(~np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(g0))
        rows.append(
            row(
                "gradient_nan_free",
                f"non-finite gradient entries, zero overlap and velocity, {label}",
                bad,
                0.0,
                0.0,
                f"double-where guards at overlap 0, |v_t| = 0, |w| = 0 (safe_math): the "
                f"gradient of the rollout must be finite ({n} floor contacts and {exact} sphere pairs at "
                f"overlap exactly 0, all at rest)",
                floor=1.0,
            )
        )
    return rows


def law_nan_free() -> list[dict]:
    """Law level: the gradient of every normal x rolling law combination for one pair at
    overlap exactly 0 with zero relative velocity, spin and history is finite."""
    from ..params import InteractionParams

    zero3 = jnp.zeros(3)
    n = jnp.array([0.0, 0.0, 1.0])
    rows = []
    for normal in ("hertz", "jkr"):
        for rolling in ("none", "constant_torque", "epsd"):
            law = ContactLaw(normal=normal, rolling=rolling)
            for gamma in (0.0, 0.05) if normal == "jkr" else (0.0,):

                def f(x, law=law, gamma=gamma):
                    overlap, E, nu, e, mu, mu_r, ga, vt, w = x
                    inter = InteractionParams(e, mu, mu_r, ga + gamma, jnp.float64(0.3))
                    c = pair_constants(E, nu, E, nu, inter)
                    g = ContactGeometry(
                        overlap=overlap,
                        normal=n,
                        rel_velocity=vt * jnp.array([1.0, 0, 0]),
                        rel_angular_velocity=w * jnp.array([0, 1.0, 0]),
                        radius_eff=jnp.float64(5e-4),
                        mass_eff=jnp.float64(1e-6),
                        inertia_eff=jnp.float64(1e-13),
                        rolling_inertia=jnp.float64(1e-12),
                        lever=jnp.float64(1e-3),
                        in_range=jnp.bool_(True),
                    )
                    h = ContactHistory(zero3, zero3)
                    force, torque, hist, _ = pair_interaction(law, g, c, h, 1e-6)
                    return jnp.sum(force) + jnp.sum(torque) + jnp.sum(hist.tangential) + jnp.sum(hist.rolling)

                x0 = jnp.array([0.0, 3.8e6, 0.3, 0.5, 0.5, 0.1, 0.0, 0.0, 0.0])
                g = np.asarray(jax.grad(f)(x0))
                bad = int(np.sum(~np.isfinite(g)))
                rows.append(
                    row(
                        "gradient_nan_free",
                        f"non-finite law gradient entries, {normal} + {rolling}, "
                        f"gamma = {gamma:g}, overlap = v = w = 0",
                        bad,
                        0.0,
                        0.0,
                        "d(force, torque, history)/d(overlap, moduli, e, mu, mu_r, gamma, v_t, w) at the "
                        "singular point must be finite (double-where guards)",
                        floor=1.0,
                    )
                )
    return rows


# ---------------------------------------------------------------------------
# rolling resistance
# ---------------------------------------------------------------------------

ROLL_MATERIAL = {"R": 5.0e-3, "E": 1.0e9, "nu": 0.3, "rho": 2500.0, "mu_s": 0.5, "mu_r": 0.1, "e": 0.5}


def _roll_params():
    m = ROLL_MATERIAL
    G = float(T.shear_modulus(m["E"], m["nu"]))
    return make_params(
        shear_modulus=[G],
        poisson=[m["nu"]],
        density=[m["rho"]],
        restitution=m["e"],
        static_friction=m["mu_s"],
        rolling_friction=m["mu_r"],
        wall_shear_modulus=(RIGID_WALL_G,),
        wall_poisson=(0.25,),
    )


def _resting_overlap(load):
    """Hertz overlap of a sphere on a rigid plane under ``load`` [N]."""
    m = ROLL_MATERIAL
    E_star = float(T.effective_modulus(m["E"], m["nu"]))
    return (3.0 * load / (4.0 * E_star * math.sqrt(m["R"]))) ** (2.0 / 3.0)


def rolling_constant_torque(n_steps: int = 10000, v0: float = 0.05, tilt_ratio: float = 0.5) -> list[dict]:
    """Constant-torque (EDEM type A) rolling friction, Hertz–Mindlin, gravity -z:

    * sphere 0 rolls without slip on a plane at v0: a rigid sphere with resisting
      torque μ_r F_n l (l = R - δ, EDEM's contact-point lever) and no slip obeys
      m a = F_t, I a / l = -F_t l - μ_r m g l, so a = -μ_r g l² / (I/m + l²)
      (= -(5/7) μ_r g for l = R); it stops and stays stopped;
    * sphere 1 rests on the plane: it must not move at all;
    * sphere 2 rests on a disc tilted by α with tan α = ``tilt_ratio`` μ_r, inside the
      rolling-resistance cone (tan α < μ_r): it must stay at rest (no creep)."""
    from ..walls import DiscWall

    m = ROLL_MATERIAL
    R, mu_r = m["R"], m["mu_r"]
    g = 9.81
    params = _roll_params()
    mass = float(T.sphere_mass(R, m["rho"]))
    G = float(T.shear_modulus(m["E"], m["nu"]))
    dt = 0.2 * float(rayleigh_time(R, m["rho"], G, m["nu"]))
    alpha = math.atan(tilt_ratio * mu_r)
    n_disc = (math.sin(alpha), 0.0, math.cos(alpha))
    c_disc = np.array([0.0, 20 * R, 10 * R])
    walls = (PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), DiscWall("slope", tuple(c_disc), n_disc, 2 * R))
    model = Model(
        dt=dt,
        domain_lower=(-5 * R, -5 * R, -R),
        domain_upper=(30 * R, 30 * R, 20 * R),
        law=ContactLaw(normal="hertz", rolling="constant_torque"),
        walls=walls,
        gravity=(0.0, 0.0, -g),
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
    )
    sim = Simulation(model, [R, R, R], [0, 0, 0])
    d_flat = _resting_overlap(mass * g)
    d_slope = _resting_overlap(mass * g * math.cos(alpha))
    lever = R - d_flat
    pos = np.array([[0.0, 0.0, lever], [0.0, 2.1 * R, lever], c_disc + (R - d_slope) * np.asarray(n_disc)])
    vel = np.array([[v0, 0, 0], [0, 0, 0], [0, 0, 0]])
    omega = np.array([[0, v0 / lever, 0], [0, 0, 0], [0, 0, 0]])  # rolling without slip
    st = sim.init(params, pos, velocity=vel, angular_velocity=omega)

    def observe(s, f):
        return s.velocity[:, 0, 0], s.position[:, 1:], s.angular_velocity[:, 1:]

    final, (vx, p_rest, w_rest) = _trace(sim, params, st, n_steps, observe)
    vx, p_rest, w_rest = vx[:, 0], p_rest[:, 0], w_rest[:, 0]  # member 0; spheres 1, 2
    t = np.arange(n_steps) * dt
    a_ref = -mu_r * g * lever**2 / (0.4 * R**2 + lever**2)
    t_stop = v0 / abs(a_ref)
    fit = (t > 0.1 * t_stop) & (t < 0.8 * t_stop)
    a_sim = float(np.polyfit(t[fit], vx[fit], 1)[0])
    after = t > 1.2 * t_stop
    v_after = float(np.abs(vx[after]).max()) if np.any(after) else math.nan
    drift_flat = float(np.abs(p_rest[:, 0] - pos[1]).max())
    drift_slope = float(np.linalg.norm(p_rest[-1, 1] - pos[2]))
    spin_slope = float(np.linalg.norm(w_rest[-1, 1]))
    T_run = n_steps * dt
    free_roll = 0.5 * (5.0 / 7.0) * g * math.sin(alpha) * T_run**2  # how far it would roll without resistance
    rows = [
        row(
            "rolling_constant_torque",
            "deceleration of a sphere rolling without slip, m/s^2",
            a_sim,
            a_ref,
            1e-6,
            f"least-squares slope of v(t) over 0.1..0.8 t_stop, after the tangential spring's start-up "
            f"oscillation (period ~50 steps) has been damped out: the forces are then constant, and symplectic "
            f"Euler is exact for constant acceleration (round-off and the residual oscillation); (5/7) mu_r g = "
            f"{5 / 7 * mu_r * g:.4f} m/s^2 differs from the lever-corrected reference by {d_flat / R:.0e}",
        ),
        row(
            "rolling_constant_torque",
            "speed after stopping (t > 1.2 t_stop), m/s",
            v_after,
            0.0,
            1e-9,
            "near rest the rolling torque is the one that stops the relative rotation within the step (at most "
            "the constant torque), so it does not reverse it: no oscillation about rest (relative to v0)",
            floor=v0,
        ),
        row(
            "rolling_constant_torque",
            f"drift of a sphere at rest on a flat plane over {n_steps} steps, m",
            drift_flat,
            0.0,
            1e-12,
            "gravity is normal to the plane: no tangential force, no torque; exact (relative to R)",
            floor=R,
        ),
        row(
            "rolling_constant_torque",
            f"drift of a sphere at rest on a slope (tan a = {tilt_ratio:g} mu_r) over {n_steps} steps, m",
            drift_slope,
            0.0,
            1e-4,
            f"inside the rolling-resistance cone the sphere must stay put; relative to the distance it would roll "
            f"freely in the same time, {free_roll:.2e} m (the friction spring's static deflection, ~1e-8 m, is "
            f"1e-5 of it)",
            floor=free_roll,
        ),
        row(
            "rolling_constant_torque",
            "spin of the sphere resting on the slope at the end, rad/s",
            spin_slope,
            0.0,
            1e-4,
            "relative to the spin it would reach rolling freely for the whole run, (5/7) g sin(a) T / R",
            floor=5.0 / 7.0 * g * math.sin(alpha) * T_run / R,
        ),
    ]
    del final
    return rows


def rolling_epsd(n_steps: int = 10000, omega0: float = 2.0) -> list[dict]:
    """EPSD rolling resistance (Ai et al. 2011, model C): a sphere resting on a plane and
    given a small rolling spin ``omega0`` about y comes to rest (the elastic rolling spring
    with viscous damping η_r = 0.3 dissipates the rotation; no creep afterwards)."""
    m = ROLL_MATERIAL
    R = m["R"]
    g = 9.81
    params = _roll_params()
    mass = float(T.sphere_mass(R, m["rho"]))
    G = float(T.shear_modulus(m["E"], m["nu"]))
    dt = 0.2 * float(rayleigh_time(R, m["rho"], G, m["nu"]))
    model = Model(
        dt=dt,
        domain_lower=(-5 * R, -5 * R, -R),
        domain_upper=(5 * R, 5 * R, 5 * R),
        law=ContactLaw(normal="hertz", rolling="epsd"),
        walls=(PlaneWall("floor", (0, 0, 0), (0, 0, 1)),),
        gravity=(0.0, 0.0, -g),
        dtype="float64",
        cell_list=False,  # brute-force pairs: small scene, half the compile time
    )
    sim = Simulation(model, [R, R], [0, 0])
    lever = R - _resting_overlap(mass * g)
    pos = np.array([[0.0, 0.0, lever], [0.0, 2.1 * R, lever]])
    st = sim.init(params, pos, angular_velocity=np.array([[0.0, omega0, 0.0], [0.0, 0.0, 0.0]]))

    def observe(s, f):
        return jnp.linalg.norm(s.angular_velocity[:, 0], axis=-1), jnp.linalg.norm(s.velocity[:, 0], axis=-1)

    final, (w, v) = _trace(sim, params, st, n_steps, observe)
    w, v = w[:, 0], v[:, 0]
    tail = slice(int(0.9 * n_steps), None)
    moved = float(np.linalg.norm(np.asarray(final.position[0, 0]) - pos[0]))
    return [
        row(
            "rolling_epsd",
            f"max spin over the last 10 % of {n_steps} steps / initial spin",
            w[tail].max(),
            0.0,
            1e-6,
            "EPSD: the rolling spring (k_r = 2.25 S_n mu_r^2 R*^2) with damping 0.3 of critical stops the "
            "rotation within ~1000 steps and holds it (no creep)",
            floor=omega0,
        ),
        row(
            "rolling_epsd",
            "max speed over the last 10 % / initial contact speed omega0 R",
            v[tail].max(),
            0.0,
            1e-6,
            f"the sphere comes to rest (it rolled {moved:.1e} m before stopping)",
            floor=omega0 * R,
        ),
    ]


# ---------------------------------------------------------------------------
# pluggable effect: air drag
# ---------------------------------------------------------------------------


def _drag_observe(s, f):
    return s.position[:, 0], s.velocity[:, 0]


def air_drag(duration: float = 0.6) -> list[dict]:
    """Air drag plugin (Model(effects=("air_drag",))): a light sphere falling from rest
    reaches v_t = sqrt(2 m g / (ρ_air C_d π R²)); with C_d = 0 the trajectory of a sphere
    bouncing on the floor equals, bit for bit, that of a model without the effect."""
    R, rho, C_d, rho_air, g = 1.0e-3, 20.0, 0.47, 1.2, 9.81
    G = 1.0e5

    def params(drag=None):
        return make_params(
            shear_modulus=[G],
            poisson=[0.3],
            density=[rho],
            restitution=0.5,
            static_friction=0.3,
            wall_shear_modulus=(RIGID_WALL_G,),
            wall_poisson=(0.25,),
            effects=None if drag is None else {"air_drag": {"drag_coefficient": drag}},
        )

    mass = float(T.sphere_mass(R, rho))
    v_t = math.sqrt(2 * mass * g / (rho_air * C_d * math.pi * R**2))
    tau = v_t / g
    fall = v_t * tau * math.log(math.cosh(duration / tau))  # z(t) = v_t tau ln cosh(t / tau)
    dt = 0.2 * float(rayleigh_time(R, rho, G, 0.3))
    n = int(duration / dt)
    z_floor = -(fall + 10 * R)
    floor = PlaneWall("floor", (0.0, 0.0, z_floor), (0.0, 0.0, 1.0))
    sims = {}
    for effects in (("air_drag",), ()):
        model = Model(
            dt=dt,
            domain_lower=(-3 * R, -3 * R, z_floor - R),
            domain_upper=(3 * R, 6 * R, 3 * R),
            walls=(floor,),
            effects=effects,
            dtype="float64",
            cell_list=False,
        )
        sims[effects] = Simulation(model, [R, R], [0, 0])
    # two spheres side by side (0.1 R apart) move together: Simulation.init needs a neighbour in reach
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 2.1 * R, 0.0]])
    sim = sims[("air_drag",)]
    st = sim.init(params(), pos)
    _, (x, v) = _trace(sim, params(C_d), st, n, _drag_observe)
    v_end = -float(v[-1, 0, 2])
    rows = [
        row(
            "air_drag",
            "terminal velocity of a falling sphere, m/s",
            v_end,
            v_t,
            1e-2,
            f"after {duration:g} s = {duration / tau:.1f} time constants v_t/g: v = v_t tanh(t g/v_t) is "
            f"within {2 * math.exp(-2 * duration / tau):.0e} of v_t; the explicit step's fixed point is exactly "
            f"v_t (drag = weight); O(dt g / v_t) = {dt / tau:.0e} lag",
        )
    ]
    # strength 0 vs no effect: spheres dropped onto the floor, bouncing to rest
    low = pos + np.array([0.0, 0.0, z_floor + 1.5 * R])
    vel = np.tile([0.0, 0.0, -0.1], (2, 1))
    st0 = sim.init(params(), low, velocity=vel)
    _, (x0, _) = _trace(sim, params(0.0), st0, n, _drag_observe)
    plain = sims[()]
    _, (x1, _) = _trace(plain, params(), plain.init(params(), low, velocity=vel), n, _drag_observe)
    bounces = int(np.sum(np.diff((x1[:, 0, 2] < z_floor + R).astype(int)) == 1))
    diff = float(np.abs(x0 - x1).max())
    rows.append(
        row(
            "air_drag",
            "max |x(C_d = 0) - x(no effect)| over the trajectory, m",
            diff,
            0.0,
            0.0,
            f"the effect must add exactly zero force at strength 0 ({n} steps, {bounces} contacts with the floor)",
            floor=R,
        )
    )
    return rows


# ---------------------------------------------------------------------------
# driver
# ---------------------------------------------------------------------------


def cases(quick: bool = False) -> list[tuple[str, Callable[[], list[dict]]]]:
    """The verification cases as (name, zero-argument function). ``quick`` picks fewer
    restitution values, incidence angles, materials and spins (for tests and CI);
    the full set also resolves every contact more finely (t_c/1000 for Chung & Ooi,
    t_c/200 for the energy test) and uses a larger cluster for the invariances."""
    if quick:
        restitutions, angles4, materials4 = (0.2, 0.6, 1.0), (5, 20, 45, 70), ("aluminium_oxide",)
        spins7, angles8, spc12, spc, n_cluster, spc_energy = 3, (85, 70, 40), 400.0, 400.0, 100, 100.0
    else:
        restitutions, angles4, materials4 = (0.2, 0.4, 0.6, 0.8, 1.0), None, None
        spins7, angles8, spc12, spc, n_cluster, spc_energy = 17, None, 1000.0, 1000.0, 200, 200.0
    return [
        ("chung_ooi_1", lambda: chung_ooi_1(spc12)),
        ("chung_ooi_2", lambda: chung_ooi_2(spc12)),
        ("chung_ooi_3_and_4", lambda: chung_ooi_3_and_4(restitutions, angles4, materials4, spc)),
        ("chung_ooi_7", lambda: chung_ooi_7(spins7, spc)),
        ("chung_ooi_8", lambda: chung_ooi_8(angles8, spc)),
        ("jkr_law", jkr_law),
        ("jkr_wall", jkr_wall),
        ("energy_conservation", lambda: energy_conservation(steps_per_contact=spc_energy)),
        ("invariances", lambda: invariances(n_cluster)),
        ("skin_invariance", skin_invariance),
        ("law_nan_free", law_nan_free),
        ("gradients", gradients),
        ("rolling_constant_torque", rolling_constant_torque),
        ("rolling_epsd", rolling_epsd),
        ("air_drag", air_drag),
    ]


def run_verification(quick: bool = False, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Run every case and return all rows (see the module docstring).

    ``progress(message)`` is called before and after each case (e.g. ``print``)."""
    rows = []
    todo = cases(quick)
    for k, (name, fn) in enumerate(todo):
        if progress is not None:
            progress(f"[{k + 1}/{len(todo)}] {name} ...")
        t0 = time.perf_counter()
        new = fn()
        for r in new:
            r.setdefault("case", name)
        rows += new
        if progress is not None:
            bad = sum(not r["passed"] for r in new)
            progress(f"[{k + 1}/{len(todo)}] {name}: {len(new)} rows, {bad} failed, {time.perf_counter() - t0:.1f} s")
    return rows
