"""Wall contacts on compact lists of nearby particles (``jaxdem.wall_lists``).

* The wall forces, torques and new histories on the lists equal those on a list
  that holds every particle (what the engine did before the lists), after
  warm-up steps with sliding wall contacts, for a plane, a cone and a mesh.
* A wall list too small for the particles near the wall sets
  ``WALL_LIST_OVERFLOW`` at the rebuild; ``run`` grows it and continues as if
  it had been large enough (same trajectory to round-off).
* A mesh's laws run on the K slots in contact of each particle's S candidate
  slots: forces, torques and histories equal those of all S slots, and a K too
  small for the contacts sets ``CONTACT_SLOT_OVERFLOW``; ``run`` grows K and
  continues on the trajectory of all S slots.
* A finely tessellated mesh with more triangles within reach of a particle
  than its S candidate slots sets ``WALL_OVERFLOW`` at the rebuild where the
  particles come near; ``run`` doubles S and continues on the trajectory of a
  wall given enough slots from the start.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxdem import forces, wall_lists
from jaxdem.contact.law import ContactLaw
from jaxdem.errors import ErrorCode
from jaxdem.model import Model
from jaxdem.params import broadcast_batch
from jaxdem.simulation import Simulation
from jaxdem.verify import benchmarks as B
from jaxdem.walls import ConeWall, PlaneWall
from jaxdem.walls.mesh import TriangleMesh
from jaxdem.walls.mesh_wall import MeshWall


@pytest.fixture(autouse=True)
def _quarter_lists(monkeypatch):
    """Lists sized as in a large scene (a quarter of the particles), not every particle."""
    monkeypatch.setattr(wall_lists, "SMALL_SCENE", 1)


def _scene(kind: str, n: int = 60):
    """A cohesive cluster dropped into a cylinder on a floor (or onto a mesh box's bottom), spinning."""
    radii, pos, vel, omega = B._cluster(n, seed=5)
    if kind == "layer":  # two square layers of spheres, the lower one just above the floor
        rng = np.random.default_rng(2)
        side = int(np.ceil(np.sqrt(n / 2)))
        g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(2), indexing="ij"), -1).reshape(-1, 3)[:n]
        radii = np.full(n, 1e-3)
        pos = (g - [(side - 1) / 2, (side - 1) / 2, 0]) * 2.05e-3 + [0.0, 0.0, 1.005e-3]
        vel, omega = rng.normal(scale=0.05, size=(n, 3)), rng.normal(scale=50.0, size=(n, 3))
    R = float(np.max(np.hypot(pos[:, 0], pos[:, 1]) + radii)) + 5e-6  # tube just wider than the cluster
    pos[:, 2] += 5e-6 - (pos[:, 2] - radii).min()  # lowest sphere just above the floor
    if kind == "mesh":
        box = trimesh.creation.box(extents=(2 * R + 2e-3, 2 * R + 2e-3, 0.02))
        box.apply_translation((0.0, 0.0, 0.01 - 1e-4))
        walls = (MeshWall("box", TriangleMesh.from_trimesh(box), capacity=6),)
    else:
        walls = (PlaneWall("floor", (0, 0, 0), (0, 0, 1)), ConeWall("tube", -1e-3, R, 0.02, R))
    params = B._cluster_params()  # cohesive, frictional; wall values default to the particles' (steel moduli)
    model = Model(
        dt=2e-7,
        domain_lower=(-R - 2e-3, -R - 2e-3, -0.002),
        domain_upper=(R + 2e-3, R + 2e-3, 0.022),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=walls,
        gravity=(0.0, 0.0, -9.81 * 2000),  # strong gravity: wall contacts within a few hundred steps
        attraction_margin=2e-5,
        dtype="float64",
    )
    sim = Simulation(model, radii, np.zeros(n, np.int32))
    vel[:, 2] -= 0.3
    state = sim.init(params, pos, velocity=vel, angular_velocity=omega)
    return sim, params, state


def _everyone(sim, state):
    """The same state with every particle in every wall list (history carried)."""
    N = sim.n_particles
    walls = []
    for wall, ws in zip(sim.model.walls, state.walls, strict=True):
        rows = jnp.broadcast_to(jnp.arange(N, dtype=jnp.int32), (ws.rows.shape[0], N))
        hist = jax.vmap(lambda w, r, wall=wall: wall_lists.carry(wall, w, r, w.candidates))(ws, rows)
        walls.append(ws.replace(rows=rows, history=hist))
    return state.replace(walls=tuple(walls))


@pytest.mark.parametrize("kind", ["analytic", "mesh"])
def test_wall_lists_equal_all_particles(kind):
    sim, params, state = _scene(kind)
    state = sim.run(params, state, 600)
    W = [ws.rows.shape[-1] for ws in state.walls]
    near = [int(jnp.sum(ws.rows < sim.n_particles)) for ws in state.walls]
    assert all(0 < k < sim.n_particles for k in near), near  # the lists are proper subsets
    assert all(k <= w for k, w in zip(near, W, strict=True))
    assert float(jnp.abs(state.walls[0].history.tangential).max()) > 0  # sliding contacts with history
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    full = _everyone(sim, state)
    s, s_full = B._member(state), B._member(full)
    mass, inertia = forces.masses(p, s)

    def walls(s):
        return forces.wall_contacts(sim.model, p, s, mass, inertia, sim.wall_aux, [])

    f, t, h, ratio, *_ = jax.jit(walls)(s)
    f_all, t_all, h_all, ratio_all, *_ = jax.jit(walls)(s_full)
    assert float(jnp.abs(f).max()) > 0
    # the same law on the same contacts, summed in another order: float64 round-off
    np.testing.assert_allclose(f, f_all, rtol=0, atol=1e-12 * float(jnp.abs(f_all).max()))
    np.testing.assert_allclose(t, t_all, rtol=0, atol=1e-12 * float(jnp.abs(t_all).max()) + 1e-30)
    np.testing.assert_array_equal(ratio, ratio_all)  # exact: the same max of the same numbers
    for k, (wall, ws) in enumerate(zip(sim.model.walls, s.walls, strict=True)):
        # the list's history, written back onto all particles, is the all-particles history
        back = wall_lists.carry(wall, ws.replace(history=h[k]), s_full.walls[k].rows, ws.candidates)
        for a, b in zip(back, h_all[k], strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * (float(jnp.abs(b).max()) or 1.0))


def test_wall_list_overflow_is_reallocated():
    sim, params, state = _scene("layer")
    state = sim.run(params, state, 400)
    N = sim.n_particles
    near = [int(jnp.sum(ws.rows < N)) for ws in state.walls]
    k = int(np.argmax(near))  # the wall with the most particles near it (the tube)
    wall, ws = sim.model.walls[k], state.walls[k]
    assert near[k] >= 4

    def with_list(s, ws_k):
        return s.replace(walls=s.walls[:k] + (ws_k,) + s.walls[k + 1 :])

    # a list with room for half of the particles near the wall
    small_rows = ws.rows[:, : near[k] // 2]
    hist = jax.vmap(lambda w, r: wall_lists.carry(wall, w, r, w.candidates))(ws, small_rows)
    flagged = sim._jit_rebuild(with_list(state, ws.replace(rows=small_rows, history=hist)))
    assert int(flagged.error[0]) == ErrorCode.WALL_LIST_OVERFLOW  # exact: a flag, nothing else overflowed
    # the reference starts from the same contact history (the particles left out of the small list lost theirs)
    kept = jax.vmap(lambda w, r: wall_lists.carry(wall, w, r, w.candidates))(flagged.walls[k], ws.rows)
    ref = sim.run(params, sim._jit_rebuild(with_list(state, ws.replace(history=kept))), 200, chunk=200)
    out = sim.run(params, flagged, 200, chunk=200)  # sees the flag, grows the list, reruns the chunk
    assert out.walls[k].rows.shape[-1] >= near[k]
    # only the list that overflowed grows (exact: shapes)
    others = [w for w in range(len(state.walls)) if w != k]
    assert [out.walls[w].rows.shape for w in others] == [flagged.walls[w].rows.shape for w in others]
    assert int(out.error[0]) == 0
    # round-off: the wall sums in another order after the reallocation (float64)
    np.testing.assert_allclose(out.position, ref.position, rtol=0, atol=1e-12 * float(sim.radius.max()))


def test_a_removed_wall_costs_one_slot_and_is_refilled_when_restored():
    """set_wall(enabled=False) shrinks the wall's list to one empty slot; the run that follows equals
    one where the wall was only switched off (float64 round-off: the wall sums run in another order);
    restoring the wall sizes its list for the particles near it and fills it at once, so the run that
    follows equals one that rebuilt all lists right after switching the wall back on."""
    sim, params, state = _scene("layer")
    state = sim.run(params, state, 400)
    k = sim.model.wall_index("floor")
    N = sim.n_particles

    def switched(s, on):
        ws = s.walls[k].replace(enabled=jnp.full_like(s.walls[k].enabled, on))
        return s.replace(walls=s.walls[:k] + (ws,) + s.walls[k + 1 :])

    off = sim.set_wall(state, "floor", enabled=False)
    assert off.walls[k].rows.shape[-1] == 1 and int(jnp.sum(off.walls[k].rows < N)) == 0
    out = sim.run(params, off, 600, chunk=600)
    ref = sim.run(params, switched(state, 0.0), 600, chunk=600)
    assert int(out.error[0]) == 0 and int(out.n_rebuilds[0]) > int(state.n_rebuilds[0])  # rebuilt while off
    assert out.walls[k].rows.shape[-1] == 1  # a disabled wall never overflows its one slot
    np.testing.assert_allclose(out.position, ref.position, rtol=0, atol=1e-12 * float(sim.radius.max()))
    # the layer fell through where the floor was: some particles are near it when it comes back
    on = sim.set_wall(out, "floor", enabled=True)
    near = int(jnp.sum(on.walls[k].rows < N))
    assert near > 0 and on.walls[k].rows.shape[-1] >= max(near, wall_lists.floor_capacity(N))
    ref_on = sim._jit_rebuild(switched(ref, 1.0))
    np.testing.assert_array_equal(
        np.sort(on.walls[k].rows[0][on.walls[k].rows[0] < N]),
        np.sort(ref_on.walls[k].rows[0][ref_on.walls[k].rows[0] < N]),
    )
    a = sim.run(params, on, 200, chunk=200)
    b = sim.run(params, ref_on, 200, chunk=200)
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12 * float(sim.radius.max()))


def _mesh_model(wall, half_width: float, z_range) -> Model:
    """Cohesive, frictional spheres (float64) under strong gravity with one mesh ``wall``, in a box of
    +-``half_width`` in x and y and ``z_range`` in z: wall contacts within a few hundred steps."""
    return Model(
        dt=2e-7,
        domain_lower=(-half_width, -half_width, z_range[0]),
        domain_upper=(half_width, half_width, z_range[1]),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=(wall,),
        gravity=(0.0, 0.0, -9.81 * 2000),
        attraction_margin=2e-5,
        dtype="float64",
    )


def _corner_scene():
    """Spheres pressed into the floor edges and corners of a mesh box (two and three faces at once),
    sliding and spinning, and a few on the open floor."""
    r, L = 1e-3, 0.01
    box = trimesh.creation.box(extents=(L, L, 0.01))
    box.apply_translation((0.0, 0.0, 0.005))  # floor at z = 0
    e = L / 2 - 0.999 * r  # 1 um into each face it touches
    z = 0.999 * r
    pos = np.array(
        [[e, 0, z], [-e, 1e-3, z], [2e-3, e, z], [0, -e, z], [e, e, z], [-e, -e, z], [e, -e, z], [-e, e, z]]
        + [[x, y, z] for x in (-1.5e-3, 1.5e-3) for y in (-1.5e-3, 1.5e-3)]
    )
    n = len(pos)
    rng = np.random.default_rng(4)
    model = _mesh_model(MeshWall("box", TriangleMesh.from_trimesh(box), capacity=12), L, (-0.002, 0.012))
    sim = Simulation(model, np.full(n, r), np.zeros(n, np.int32))
    vel = rng.normal(scale=0.05, size=(n, 3))
    state = sim.init(B._cluster_params(), pos, velocity=vel, angular_velocity=rng.normal(scale=50.0, size=(n, 3)))
    return sim, B._cluster_params(), state


def _with_contact_slots(state, k: int):
    """The state with the mesh wall's laws evaluated on ``k`` slots per particle."""
    ws = state.walls[0]
    return state.replace(walls=(ws.replace(contact_histogram=jnp.zeros((ws.rows.shape[0], k + 1), jnp.int32)),))


def test_mesh_laws_on_the_slots_in_contact_equal_all_slots():
    sim, params, state = _corner_scene()
    S = sim.model.walls[0].n_slots
    assert state.walls[0].contact_histogram.shape[-1] - 1 == wall_lists.INITIAL_CONTACT_SLOTS < S
    state = sim.run(params, state, 300)
    K = state.walls[0].contact_histogram.shape[-1] - 1  # grown if a corner had more triangles in range
    assert K < S
    p = B._member(sim.check_params(broadcast_batch(params, 1)))
    s, s_all = B._member(state), B._member(_with_contact_slots(state, S))
    mass, inertia = forces.masses(p, s)

    def walls(s):
        return forces.wall_contacts(sim.model, p, s, mass, inertia, sim.wall_aux, [])

    f, t, h, ratio, hist, over = jax.jit(walls)(s)
    f_all, t_all, h_all, ratio_all, hist_all, over_all = jax.jit(walls)(s_all)
    counts = np.asarray(hist_all[0])  # particles with 0 ... S triangles in range
    assert counts[2:].sum() > 0 and counts[4:].sum() > 0, counts  # floor edges, corners (several triangles)
    assert not bool(over) and not bool(over_all)
    np.testing.assert_array_equal(np.asarray(hist[0]), counts[: K + 1])
    assert float(jnp.abs(f).max()) > 0
    # the same law on the same contacts in the same order, the zeros of the other slots left out:
    # float64 round-off at most (the sums add the same non-zero terms)
    np.testing.assert_allclose(f, f_all, rtol=0, atol=1e-12 * float(jnp.abs(f_all).max()))
    np.testing.assert_allclose(t, t_all, rtol=0, atol=1e-12 * float(jnp.abs(t_all).max()) + 1e-30)
    np.testing.assert_array_equal(ratio, ratio_all)
    assert float(jnp.abs(h_all[0].tangential).max()) > 0  # sliding contacts carry history
    for a, b in zip(h[0], h_all[0], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * (float(jnp.abs(b).max()) or 1.0))


def test_contact_slot_overflow_grows_the_slots_and_keeps_the_trajectory():
    sim, params, state = _corner_scene()
    S = sim.model.walls[0].n_slots
    state = sim.run(params, state, 300)
    reference = sim.run(params, _with_contact_slots(state, S), 300)
    one = _with_contact_slots(state, 1)
    flagged = sim._jit_chunk(sim.check_params(broadcast_batch(params, 1)), one, 1)
    assert int(flagged.error[0]) == ErrorCode.CONTACT_SLOT_OVERFLOW  # an edge, a corner: one slot; nothing else
    grown = sim.run(params, one, 300)
    K = grown.walls[0].contact_histogram.shape[-1] - 1
    assert 1 < K <= S
    np.testing.assert_allclose(grown.position, reference.position, rtol=0, atol=1e-15)
    # the history by (particle, triangle): the reallocation's rebuild chose the candidates afresh, nearest
    # first, so a triangle may sit in another slot of its particle's row
    F = sim.model.walls[0].n_faces
    for a, b in zip(_history_by_triangle(grown, F), _history_by_triangle(reference, F), strict=True):
        assert a.keys() == b.keys()
        scale = max((float(np.abs(v).max()) for v in b.values()), default=0.0) or 1.0
        for key, v in b.items():
            np.testing.assert_allclose(a[key], v, rtol=0, atol=1e-12 * scale, err_msg=str(key))


def _history_by_triangle(state, F: int) -> tuple[dict, dict]:
    """Member 0's mesh-wall history (tangential, rolling) as {(particle, triangle): value}, non-zero entries;
    ``F``: the mesh's triangles (the padding of the candidates)."""
    ws = state.walls[0]
    rows, cand = np.asarray(ws.rows[0]), np.asarray(ws.candidates[0])
    N = cand.shape[0]
    out = []
    for h in ws.history:
        h = np.asarray(h[0])
        out.append(
            {
                (int(p), int(cand[p, k])): h[w, k]
                for w, p in enumerate(rows)
                if p < N
                for k in range(cand.shape[1])
                if cand[p, k] < F and np.any(h[w, k] != 0)
            }
        )
    return tuple(out)


@pytest.mark.parametrize("kind", ["analytic", "mesh"])
def test_a_wall_list_far_larger_than_its_particles_is_cut_back_and_the_run_is_unchanged(kind):
    sim, params, state = _scene(kind)
    state = sim.run(params, state, 300)
    N = sim.n_particles
    wide = _everyone(sim, state)  # every particle on every list, as after a fill that packed them all
    assert sim.tighten_wall_lists(wide, 10) is wide  # ten steps do not pay for a recompile
    tight = sim.tighten_wall_lists(wide, 10**9)
    near = [int(jnp.sum(ws.rows < N)) for ws in tight.walls]
    sizes = [ws.rows.shape[-1] for ws in tight.walls]
    assert all(0 < k <= w < N for k, w in zip(near, sizes, strict=True)), (near, sizes)
    # never below the floor list's wall slots (a pad that a heap will cover): exact, shapes
    floor = [
        max(1, wall_lists.floor_capacity(N) // wall_lists.slots(w, ws))
        for w, ws in zip(sim.model.walls, tight.walls, strict=True)
    ]
    assert all(w >= f for w, f in zip(sizes, floor, strict=True)), (sizes, floor)
    a, b = sim.run(params, tight, 300), sim.run(params, wide, 300)
    # the same contacts on fewer rows: float64 round-off
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.angular_velocity, b.angular_velocity, rtol=1e-9, atol=1e-9)


def _fine_floor_scene(capacity: int):
    """Nine spheres falling onto the top of a box whose faces are cut into 0.6 mm triangles: a
    resting sphere has ~20 triangles within its radius + reach, more than ``capacity``."""
    r, L = 1e-3, 0.01
    box = trimesh.creation.box(extents=(L, L, 0.01))
    box.apply_translation((0.0, 0.0, -0.005))  # top face (the floor) at z = 0
    for _ in range(4):
        box = box.subdivide()
    model = _mesh_model(MeshWall("floor", TriangleMesh.from_trimesh(box), capacity=capacity), L, (-0.012, 0.012))
    g = np.stack(np.meshgrid([-2.5e-3, 0.0, 2.5e-3], [-2.5e-3, 0.0, 2.5e-3], indexing="ij"), -1).reshape(-1, 2)
    pos = np.concatenate([g + [1.1e-4, 0.7e-4], np.full((9, 1), 1.6e-3)], axis=1)  # 0.6 mm above the floor
    rng = np.random.default_rng(8)
    vel = rng.normal(scale=0.05, size=(9, 3)) - [0.0, 0.0, 0.5]
    sim = Simulation(model, np.full(9, r), np.zeros(9, np.int32))
    state = sim.init(B._cluster_params(), pos, velocity=vel, angular_velocity=rng.normal(scale=50.0, size=(9, 3)))
    return sim, B._cluster_params(), state


def test_more_triangles_within_reach_than_candidate_slots_grows_the_slots_and_keeps_the_trajectory():
    sim, params, state = _fine_floor_scene(capacity=8)
    assert wall_lists.slots(sim.model.walls[0], state.walls[0]) == 8  # nothing within reach at the start
    assert sim.wall_aux[0].grid is not None  # 3072 faces: searched through the face grid
    ref_sim, _, ref = _fine_floor_scene(capacity=32)
    p = sim.check_params(broadcast_batch(params, 1))
    # the chunk in which the spheres come within reach of more triangles than 8 flags it ...
    flagged = sim._jit_chunk(p, state, 1500)
    assert int(flagged.error[0]) & ErrorCode.WALL_OVERFLOW, int(flagged.error[0])
    # ... and run doubles the slots, reruns the chunk and carries on as the wall with 32 slots from the start
    a, b = sim.run(params, state, 3000, chunk=1500), ref_sim.run(params, ref, 3000, chunk=1500)
    M = wall_lists.slots(sim.model.walls[0], a.walls[0])
    near = int(jnp.max(jnp.sum(b.walls[0].candidates < sim.model.walls[0].n_faces, axis=-1)))
    assert 8 < near <= M == wall_lists.slots(ref_sim.model.walls[0], b.walls[0]) == 32, (near, M)  # 8 -> 16 -> 32
    assert int(a.error[0]) == 0 and bool(jnp.all(a.position[0, :, 2] < 1.001e-3))  # resting on the floor
    # the same candidates in the same order (nearest first), so the same contacts: float64 round-off
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.angular_velocity, b.angular_velocity, rtol=1e-9, atol=1e-9)


def _layer_under_a_lid():
    """Two layers of spheres without gravity under a lid 1 mm above them (beyond the lists' reach:
    nothing is near it at the start); three of the upper layer fly up at 1 m/s, the others drift."""
    r, side = 1e-3, 5
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    pos = (g - [(side - 1) / 2, (side - 1) / 2, 0]) * 2.05e-3 + [0.0, 0.0, 1.005e-3]
    n = len(pos)
    lid_z = float(pos[:, 2].max()) + r + 1e-3
    half = side * 2.05e-3
    model = Model(
        dt=5e-6,  # 9 % of the Rayleigh time of these soft spheres
        domain_lower=(-half, -half, -0.002),
        domain_upper=(half, half, lid_z + 0.002),
        law=ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=(PlaneWall("floor", (0, 0, 0), (0, 0, 1)), PlaneWall("lid", (0, 0, lid_z), (0, 0, -1))),
        gravity=(0.0, 0.0, 0.0),
        attraction_margin=2e-5,
        dtype="float64",
    )
    sim = Simulation(model, np.full(n, r), np.zeros(n, np.int32))
    rng = np.random.default_rng(3)
    vel = rng.normal(scale=0.02, size=(n, 3))
    vel[np.flatnonzero(g[:, 2] == 1)[[3, 12, 20]], 2] = 1.0
    state = sim.init(B._cluster_params(), pos, velocity=vel, angular_velocity=rng.normal(scale=20.0, size=(n, 3)))
    return sim, B._cluster_params(), state, lid_z


def test_an_idle_wall_is_cut_to_one_row_and_regrown_to_the_floor_when_particles_come_back(monkeypatch):
    """A wall nothing is near keeps its floor list, unless the caller names it idle (the funnel once it
    has discharged): then it is cut to one row and the run is unchanged while nothing reaches it. When
    particles do come back, the rebuild that sees them overflows the row, ``run`` regrows the list
    straight to the floor, and the run equals one whose list was never cut."""
    sim, params, state, lid_z = _layer_under_a_lid()
    k, N = sim.model.wall_index("lid"), sim.n_particles
    floor = max(1, wall_lists.floor_capacity(N))  # a plane: one slot per row
    kept = sim.tighten_wall_lists(state, 10**9)
    assert kept.walls[k].rows.shape[-1] >= floor  # not idle: cut no lower than the floor list (exact: shapes)
    cut = sim.tighten_wall_lists(state, 10**9, idle=("lid",))
    assert cut.walls[k].rows.shape[-1] == 1 and int(jnp.sum(cut.walls[k].rows < N)) == 0
    assert [ws.rows.shape for i, ws in enumerate(cut.walls) if i != k] == [
        ws.rows.shape for i, ws in enumerate(state.walls) if i != k
    ]
    with pytest.raises(ValueError, match="no wall named 'roof'"):
        sim.tighten_wall_lists(state, 10**9, idle=("roof",))
    with monkeypatch.context() as m:  # a small scene, whose lists are never cut, still refuses an unknown name
        m.setattr(wall_lists, "SMALL_SCENE", 10**6)
        with pytest.raises(ValueError, match="no wall named 'roof'"):
            sim.tighten_wall_lists(state, 10**9, idle=("roof",))
    # 100 steps (0.5 mm of the 1 mm gap): nothing near the lid, the same run on one row (float64 round-off)
    a, b = sim.run(params, cut, 100, chunk=100), sim.run(params, state, 100, chunk=100)
    assert a.walls[k].rows.shape[-1] == 1 and int(a.error[0]) == 0
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-15)
    # on through the impact on the lid and back: the row overflows, the list is regrown to the floor
    a, b = sim.run(params, a, 400, chunk=100), sim.run(params, b, 400, chunk=100)
    # a few particles came back, and the list went to the floor at once, not to a few rows (exact: shapes)
    assert int(a.error[0]) == 0 and a.walls[k].rows.shape[-1] >= floor
    assert float(jnp.max(b.position[0][:, 2])) < lid_z  # the three hit the lid ...
    assert int(jnp.sum(b.velocity[0][:, 2] < -0.1)) == 3  # ... and came back down
    # the same contacts, summed in another order after the reallocation: float64 round-off
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12 * float(sim.radius.max()))
    np.testing.assert_allclose(a.velocity, b.velocity, rtol=0, atol=1e-9)
