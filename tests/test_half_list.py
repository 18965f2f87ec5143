"""The half list (each pair evaluated once) against the full rows (both orders of each pair).

* ``forces.particle_pairs`` (half list) equals ``forces.particle_rows`` (every
  pair in both rows, the reference) on a polydisperse two-type cluster with
  friction, rolling, JKR and a pair effect, after warm-up steps so that the
  tangential and rolling histories are non-zero: forces, torques, new history,
  contact counts and overlap ratios, for every rolling law the half list serves.
* A half list too small for the pairs sets the overflow flag at the rebuild;
  ``run`` reallocates it and continues as if it had been large enough.
* EPSD with the contact-point lever (two springs per pair) takes the rows path.
* The half list holds only the pairs that can touch before the next rebuild (gap below
  skin + attraction margin); the forces are those of every pair of the rows.
* A half list mostly left empty (particles lost) is cut back by ``tighten_pair_list``
  without changing the trajectory; a checkpointed state loads with the lists of a fresh one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem import forces, neighbors
from jaxdem.contact.geometry import ContactHistory
from jaxdem.contact.law import ContactLaw, half_list_supported
from jaxdem.effects import register_effect
from jaxdem.errors import ErrorCode
from jaxdem.model import Model
from jaxdem.params import broadcast_batch, make_params
from jaxdem.simulation import Simulation
from jaxdem.verify import benchmarks as B


@register_effect("test_pair_couple", kind="pair", parameters={"strength": 0.0}, replace=True)
def _pair_couple(g, c, normal, p):
    """A central pull and a couple resisting relative spin within 0.1 mm: both odd under i <-> j."""
    near = g.in_range & (g.overlap > -1e-4)
    pull = jnp.where(near, p["strength"] * 1e-3 * g.radius_eff, 0.0)
    return pull * g.normal, -jnp.where(near, p["strength"] * 1e-9, 0.0) * g.rel_angular_velocity


def _scene(law: ContactLaw, n: int = 60, effects=()):
    radii, pos, vel, omega = B._cluster(n, seed=3)
    type_id = np.arange(n) % 2
    params = make_params(
        shear_modulus=[3.8e6, 7.0e6],
        poisson=[0.3, 0.25],
        density=[1000.0, 1400.0],
        restitution=[[0.5, 0.4], [0.4, 0.6]],
        static_friction=[[0.5, 0.3], [0.3, 0.7]],
        rolling_friction=[[0.1, 0.05], [0.05, 0.2]],
        surface_energy=0.05 if law.normal == "jkr" else 0.0,
        effects={name: {"strength": 1.0} for name in effects},
    )
    span = np.abs(pos).max() + 3 * radii.max()
    model = Model(
        dt=2e-7,
        domain_lower=(-span,) * 3,
        domain_upper=(span,) * 3,
        law=law,
        gravity=(0.0, 0.0, 0.0),
        attraction_margin=2e-5,
        dtype="float64",
        effects=tuple(effects),
    )
    sim = Simulation(model, radii, type_id)
    state = sim.init(params, pos, velocity=vel, angular_velocity=omega)
    return sim, params, sim.run(params, state, 40)


def _both_rows(idx, slots, history):
    """History of the half list ([P], pair i < j seen from i) on the full rows [N, K]: in
    row i's slot as it is, in row j's slot with the opposite sign."""
    idx, slots, N = np.asarray(idx), np.asarray(slots), idx.shape[0]
    K = idx.shape[1]
    out = [np.zeros(idx.shape + (3,)) for _ in history]
    for p, slot in enumerate(slots):
        if slot >= N * K or idx.reshape(-1)[slot] >= N:
            continue
        i, k = divmod(int(slot), K)
        j = idx[i, k]
        (kj,) = np.nonzero(idx[j] == i)
        for h, src in zip(out, history, strict=True):
            h[i, k] = np.asarray(src)[p]
            h[j, kj[0]] = -np.asarray(src)[p]
    return ContactHistory(*(jnp.asarray(h) for h in out))


LAWS = [
    ContactLaw(normal="jkr", rolling="constant_torque"),
    ContactLaw(normal="jkr", rolling="constant_torque", rolling_radius="effective"),
    ContactLaw(normal="hertz", rolling="epsd"),
    ContactLaw(normal="hertz", rolling="none"),
]


@pytest.mark.parametrize("law", LAWS, ids=lambda law: f"{law.normal}-{law.rolling}-{law.radius_convention}")
def test_half_list_equals_rows(law):
    sim, params, state = _scene(law, effects=("test_pair_couple",))
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    s = B._member(state)
    assert float(jnp.abs(s.history.tangential).max()) > 0  # the comparison includes the history
    mass, inertia = forces.masses(p, s)
    effects = forces._pair_effects(sim.model, p, "pair")
    assert effects  # the pair effect takes part
    half = jax.jit(lambda p, s: forces.particle_pairs(sim.model, p, s, mass, inertia, effects))(p, s)
    s_rows = s.replace(history=_both_rows(s.nbrs.idx, s.pair_slots, s.history))
    rows = jax.jit(lambda p, s: forces.particle_rows(sim.model, p, s, mass, inertia, effects))(p, s_rows)
    f, t, h, ratio, n_contacts = half
    assert int(n_contacts.sum()) > 0
    # round-off: the same law in another summation order / orientation (float64)
    np.testing.assert_allclose(f, rows[0], rtol=0, atol=1e-12 * float(jnp.abs(rows[0]).max()))
    np.testing.assert_allclose(t, rows[1], rtol=0, atol=1e-12 * float(jnp.abs(rows[1]).max()))
    # the largest overlap / radius: round-off of R_i + R_j - |x_j - x_i| (XLA may contract it into other
    # FMAs), ~1e-16; the particle it names is one in contact
    assert float(ratio[0]) > 0
    np.testing.assert_allclose(ratio[0], rows[3][0], rtol=0, atol=1e-13)
    assert int(n_contacts[int(ratio[1])]) > 0 and int(rows[4][int(rows[3][1])]) > 0
    np.testing.assert_array_equal(n_contacts, rows[4])  # exact: counts
    for new, ref in zip(_both_rows(s.nbrs.idx, s.pair_slots, h), rows[2], strict=True):
        scale = float(jnp.abs(ref).max()) or 1.0
        np.testing.assert_allclose(new, ref, rtol=0, atol=1e-12 * scale)
    # Newton's third law of the pair forces: a sum of exact negatives, round-off only
    assert float(jnp.linalg.norm(f.sum(0))) <= 1e-13 * float(jnp.linalg.norm(f, axis=1).sum())


def test_half_list_overflow_is_reallocated():
    law = ContactLaw(normal="jkr", rolling="constant_torque")
    sim, params, state = _scene(law)
    N, K = state.nbrs.idx.shape[-2:]
    pairs = int(jnp.sum((state.nbrs.idx < N) & (state.nbrs.idx > jnp.arange(N)[:, None])))
    small_slots = jax.vmap(lambda idx: neighbors.pair_slots(idx, pairs // 2)[0])(state.nbrs.idx)
    history = jax.vmap(sim._carry_history)(state.nbrs.idx, state.pair_slots, state.nbrs.idx, small_slots, state.history)
    small = state.replace(pair_slots=small_slots, history=history)
    flagged = sim._jit_rebuild(small)
    assert int(flagged.error[0]) == ErrorCode.PAIR_OVERFLOW  # exact: a flag; the rows did not overflow
    K_before = flagged.nbrs.idx.shape[-1]
    # the reference starts from the same history: the pairs that did not fit into the small list lost theirs
    # (the rebuild reorders the rows, so which pairs those are is read from the flagged state)
    same = jax.vmap(sim._carry_history)(
        flagged.nbrs.idx, flagged.pair_slots, state.nbrs.idx, state.pair_slots, flagged.history
    )
    ref = sim.run(params, sim._jit_rebuild(state.replace(history=same)), 30, chunk=30)
    out = sim.run(params, flagged, 30, chunk=30)  # sees the flag, reallocates, reruns the chunk
    assert out.pair_slots.shape[-1] >= pairs
    assert out.nbrs.idx.shape[-1] == K_before  # only the list that overflowed grew
    assert int(out.error[0]) == 0
    # the same trajectory (round-off: sums in another order after the reallocation)
    np.testing.assert_allclose(out.position, ref.position, rtol=0, atol=1e-12 * float(sim.radius.max()))


def test_half_list_drops_only_pairs_that_cannot_touch():
    """The half list keeps a pair of the rows only if its gap is below skin + attraction margin:
    fewer pairs than the rows hold on this polydisperse cluster, and forces, torques and new
    history equal those computed on every pair of the rows (float64 round-off of another
    summation order: 1e-12 of the largest value); a gap just inside the reach is kept, just
    outside is dropped."""
    law = ContactLaw(normal="jkr", rolling="constant_torque")
    sim, params, state = _scene(law, effects=("test_pair_couple",))
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    s = B._member(state)
    N, K = s.nbrs.idx.shape
    every, _ = neighbors.pair_slots(s.nbrs.idx, N * K // 2)
    n_kept = int(jnp.sum(s.pair_slots < N * K))
    assert n_kept < int(jnp.sum(every < N * K))
    s_every = s.replace(
        pair_slots=every, history=sim._carry_history(s.nbrs.idx, s.pair_slots, s.nbrs.idx, every, s.history)
    )
    mass, inertia = forces.masses(p, s)
    effects = forces._pair_effects(sim.model, p, "pair")
    run = jax.jit(lambda p, s: forces.particle_pairs(sim.model, p, s, mass, inertia, effects))
    kept, ref = run(p, s), run(p, s_every)
    for a, b in zip(kept[:2], ref[:2], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * float(jnp.abs(b).max()))
    np.testing.assert_array_equal(kept[4], ref[4])  # contact counts: exact
    # two spheres of radius 1 and 2 at gap g, reach 0.5: kept for g < 0.5 only
    idx = jnp.array([[1], [0]])
    for gap, expected in [(0.49, 1), (0.51, 0)]:
        x = jnp.array([[0.0, 0.0, 0.0], [3.0 + gap, 0.0, 0.0]])
        slots, _ = neighbors.pair_slots(idx, 1, x, jnp.array([1.0, 2.0]), 0.5)
        assert int(jnp.sum(slots < 2)) == expected, gap


def test_a_half_list_left_mostly_empty_is_tightened_and_the_run_unchanged():
    """Two thirds of a cluster parked (as particles lost over a pad's rim are): ``tighten_pair_list``
    cuts the half list to what the rest needs and the trajectory stays that of the larger list
    (float64; the same pairs in the same order, so only padding is summed differently: 1e-12 of
    the radius after 60 steps). A list in full use, or too few steps left to pay for a recompile,
    keeps its size."""
    law = ContactLaw(normal="jkr", rolling="constant_torque")
    sim, params, state = _scene(law, n=120)
    N, K = state.nbrs.idx.shape[-2:]
    assert sim.tighten_pair_list(state, 10**9) is state  # in full use: 178 of 240 slots
    keep = np.zeros((1, N), bool)
    keep[:, :40] = True
    parked = jnp.where(jnp.asarray(keep)[..., None], state.position, jnp.asarray(sim.parking))
    sparse = sim._jit_rebuild(state.replace(active=jnp.asarray(keep), position=parked))
    P = sparse.pair_slots.shape[-1]
    assert sim.tighten_pair_list(sparse, 10) is sparse  # 10 steps do not pay for a compile
    tight = sim.tighten_pair_list(sparse, 10**9)
    used = int(jnp.sum(sparse.pair_slots < N * K))
    assert tight.pair_slots.shape[-1] * 1.5 <= P  # the slack that triggers it
    assert used <= tight.pair_slots.shape[-1]
    assert int(jnp.sum(tight.pair_slots < N * K)) == used and int(tight.error[0]) == 0
    ref, out = sim.run(params, sparse, 60, chunk=30), sim.run(params, tight, 60, chunk=30)
    assert out.pair_slots.shape[-1] == tight.pair_slots.shape[-1]  # nothing overflowed
    np.testing.assert_allclose(out.position, ref.position, rtol=0, atol=1e-12 * float(sim.radius.max()))
    np.testing.assert_allclose(out.angular_velocity, ref.angular_velocity, rtol=1e-12, atol=1e-12)


def test_a_resumed_state_has_the_lists_of_a_fresh_one(tmp_path):
    """``checkpoint.load`` sizes the rows as ``Simulation.init`` does (for a dense packing), so a
    resumed run does not overflow and recompile as its heap packs; the forces of the loaded state
    are those of the saved one (float64; the history remapped by partner id: 1e-12 relative)."""
    from jaxdem import checkpoint

    sim, params, state = _scene(ContactLaw(normal="jkr", rolling="constant_torque"), n=120)
    checkpoint.save(tmp_path / "c.npz", state, {"note": "x"})
    loaded, meta = checkpoint.load(tmp_path / "c.npz", sim, state)
    assert meta == {"note": "x"}
    assert loaded.nbrs.idx.shape[-1] == state.nbrs.idx.shape[-1]
    assert loaded.nbrs.cell_list_capacity == state.nbrs.cell_list_capacity
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    a = forces.compute(sim.model, p, B._member(state), sim.wall_aux)
    b = forces.compute(sim.model, p, B._member(loaded), sim.wall_aux)
    for x, y in ((a.force, b.force), (a.torque, b.torque)):
        np.testing.assert_allclose(y, x, rtol=0, atol=1e-12 * float(jnp.abs(x).max()))


def test_pair_capacity_bounds():
    idx = np.array([[[1, 2, 3], [0, 3, 3], [0, 3, 3]]])  # N = 3 (pad 3): pairs (0,1), (0,2)
    assert neighbors.pair_capacity(idx, 1.25) == 4  # ceil(1.25 * 2) + 1 = 4 = N*K/2
    slots, over = neighbors.pair_slots(jnp.asarray(idx[0]), 2)
    assert slots.tolist() == [0, 1] and not bool(over)
    assert bool(neighbors.pair_slots(jnp.asarray(idx[0]), 1)[1])


def test_epsd_contact_lever_uses_rows():
    law = ContactLaw(normal="hertz", rolling="epsd", rolling_radius="contact")
    assert not half_list_supported(law)
    sim, params, state = _scene(law, n=30)
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    res = forces.compute(sim.model, p, B._member(state), sim.wall_aux)
    f = np.asarray(res.force)
    assert np.all(np.isfinite(f)) and int(res.n_contacts.sum()) > 0
    assert np.linalg.norm(f.sum(0)) <= 1e-12 * np.linalg.norm(f, axis=1).sum()
