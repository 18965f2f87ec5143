"""When the lists are rebuilt (``Simulation._needs_rebuild``), and that they hold every contact in between.

The lists hold every pair and every particle--wall pair whose gap was below skin + attraction
margin at the build. A rebuild is due once a pair's gap may have closed by the skin: for two
particles ``|Δ_i - Δ_j| <= 2 max |Δ - c|`` (c the centre of the displacements' bounding box, so
motion shared by all does not count), for a particle and a wall ``|Δ_i| + |Δ_wall|``.

* ``displacement_spread`` against numpy on random displacements, inactive particles ignored.
* A cloud translating as a whole rebuilds no pair list, in free space; with a wall ahead it
  rebuilds once per skin of travel (the wall's bound), not per half skin.
* A gas with a common drift towards a wall, stepped one step at a time through many rebuilds:
  after every step every overlapping pair is in the half list and every particle touching the
  wall in its list (exact: sets). A criterion one factor of 2 too lax fails this check.
* A wall's list filled between rebuilds (``set_wall``) after the particles moved 0.8 skin away
  from the wall still holds every particle that can come back within the margin before the next
  rebuild (``Simulation._refill_reach``); a state saved after they moved 0.8 skin towards it loads
  with its lists marked stale (``State.lists_stale``): its first step rebuilds them for the loaded
  positions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem import checkpoint, neighbors
from jaxdem.contact.law import ContactLaw
from jaxdem.model import Model
from jaxdem.params import make_params
from jaxdem.simulation import Simulation
from jaxdem.timestep import rayleigh_time
from jaxdem.verify import benchmarks as B
from jaxdem.walls import PlaneWall

R = 1.0e-3
G, NU, RHO = 1.0e8, 0.3, 2500.0
DT = 0.2 * float(rayleigh_time(R, RHO, G, NU))


def _params():
    return make_params(shear_modulus=[G], poisson=[NU], density=[RHO], restitution=0.5, static_friction=0.5)


def _model(skin, walls=()):
    return Model(
        dt=DT,
        domain_lower=(-0.05,) * 3,
        domain_upper=(0.05,) * 3,
        law=ContactLaw(rolling="none"),
        gravity=(0.0, 0.0, 0.0),
        dtype="float64",
        skin=skin,
        walls=tuple(walls),
    )


def _lattice(k, spacing):
    grid = np.stack(np.meshgrid(*(np.arange(k),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return (grid - (k - 1) / 2) * spacing


def test_displacement_spread_against_numpy():
    rng = np.random.default_rng(0)
    N = 50
    spec = neighbors.NeighborSpec(cutoff=0.1, skin=0.01, box_lower=(-1.0,) * 3, box_size=(2.0,) * 3, cell_list=False)
    ref = rng.uniform(-0.5, 0.5, (N, 3))
    moved = rng.normal(scale=0.01, size=(N, 3)) + np.array([0.3, -0.2, 0.1])  # a common drift
    active = rng.random(N) > 0.2
    moved[~active] = 5.0  # parked far away: must not count

    class Nbrs:
        reference_position = neighbors.to_box(spec, jnp.asarray(ref))

    largest, spread = neighbors.displacement_spread(spec, jnp.asarray(ref + moved), Nbrs, jnp.asarray(active))
    m = moved[active]
    centre = 0.5 * (m.min(0) + m.max(0))
    # float64 round-off of a few subtractions of numbers ~0.5
    np.testing.assert_allclose(float(largest), np.linalg.norm(m, axis=1).max(), rtol=1e-12)
    np.testing.assert_allclose(float(spread), np.linalg.norm(m - centre, axis=1).max(), rtol=1e-12)
    assert float(spread) < 0.1 * float(largest)  # the drift is not counted
    # the bound the criterion rests on: every pair's relative displacement is within 2 spread
    rel = np.linalg.norm(m[:, None] - m[None], axis=-1).max()
    assert rel <= 2 * float(spread) * (1 + 1e-12)
    none = neighbors.displacement_spread(spec, jnp.asarray(ref + moved), Nbrs, jnp.zeros(N, bool))
    assert [float(x) for x in none] == [0.0, 0.0]


def _translating_cloud(walls):
    skin = 0.1 * R
    pos = _lattice(3, 3.0 * R)  # gaps of R: no contact
    sim = Simulation(_model(skin, walls), np.full(len(pos), R), np.zeros(len(pos), int))
    v = np.array([1.0, 0.0, 0.0])
    state = sim.init(_params(), pos, velocity=np.broadcast_to(v, pos.shape))
    n = int(round(5 * skin / (np.linalg.norm(v) * DT)))  # five skins of travel
    end = sim.run(_params(), state, n, chunk=n)
    return int(np.asarray(end.n_rebuilds - state.n_rebuilds)[0])


def test_a_cloud_moving_as_a_whole_rebuilds_only_for_the_walls():
    assert _translating_cloud(()) == 0  # no gap between particles changes
    # a wall far ahead: the particle--wall gaps close by the travel, one rebuild per skin of it
    # (five skins: 4 or 5 rebuilds by where the round-off puts the fifth); 2 max |Δ| would give ~10
    wall = PlaneWall("ahead", (0.04, 0.0, 0.0), (-1.0, 0.0, 0.0))
    assert _translating_cloud((wall,)) in (4, 5)


def test_lists_hold_every_contact_between_rebuilds():
    rng = np.random.default_rng(1)
    skin = 0.02 * R
    pos = _lattice(4, 2.3 * R)
    N = len(pos)
    # a drift towards the wall and random relative velocities: pairs close at up to ~2 m/s
    vel = rng.normal(scale=0.7, size=pos.shape) + np.array([2.0, 0.0, 0.0])
    wall = PlaneWall("ahead", (float(pos[:, 0].max() + 1.6 * R), 0.0, 0.0), (-1.0, 0.0, 0.0))
    sim = Simulation(_model(skin, (wall,)), np.full(N, R), np.zeros(N, int))
    params = _params()
    state = sim.init(params, pos, velocity=vel)
    p = sim.check_params(jax.tree_util.tree_map(lambda x: x[None], params))
    step = jax.jit(sim.step)
    pairs_seen = wall_seen = 0
    for _ in range(400):
        state = step(p, state)
        s = B._member(state)
        x = np.asarray(s.position)
        gap = np.linalg.norm(x[:, None] - x[None], axis=-1) - 2 * R
        i, j = np.nonzero(np.triu(gap < 0.0, 1))
        idx = np.asarray(s.nbrs.idx)
        K = idx.shape[1]
        slots = np.asarray(s.pair_slots)
        slots = slots[slots < N * K]
        listed = {(min(a, b), max(a, b)) for a, b in zip(slots // K, idx.reshape(-1)[slots], strict=True)}
        missing = {(int(a), int(b)) for a, b in zip(i, j, strict=True)} - listed
        assert not missing, f"step {int(s.step)}: overlapping pairs {sorted(missing)} not in the half list"
        pairs_seen += len(i)
        touching = set(np.nonzero(x[:, 0] > wall.point[0] - R)[0].tolist())
        rows = set(np.asarray(s.walls[0].rows).tolist()) - {N}
        assert touching <= rows, f"step {int(s.step)}: particles {sorted(touching - rows)} touch the wall, unlisted"
        wall_seen += len(touching)
    rebuilds = int(np.asarray(state.n_rebuilds)[0])
    assert rebuilds >= 20, rebuilds  # the check spans many rebuilds
    assert pairs_seen > 50 and wall_seen > 20, (pairs_seen, wall_seen)  # and many contacts


def _layer_over_a_floor(skin):
    """Spheres over a floor (z = 0) with gaps from 0 to 3 skins, at rest, just rebuilt."""
    rng = np.random.default_rng(2)
    xy = _lattice(6, 2.5 * R)[:, :2]
    xy = np.unique(xy, axis=0)
    gap = rng.uniform(0.0, 3.0 * skin, len(xy))
    pos = np.column_stack([xy, R + gap])
    floor = PlaneWall("floor", (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    sim = Simulation(_model(skin, (floor,)), np.full(len(pos), R), np.zeros(len(pos), int))
    return sim, sim.init(_params(), pos), gap


def _listed(state):
    rows = np.asarray(state.walls[0].rows[0])
    return set(rows[rows < state.position.shape[1]].tolist())


def test_a_list_filled_between_rebuilds_counts_the_motion_since_the_last():
    skin = 0.1 * R
    sim, state, gap = _layer_over_a_floor(skin)
    assert _listed(state) == set(np.nonzero(gap < skin)[0].tolist())  # the rebuild's list: gap below the reach
    lifted = state.replace(position=state.position + jnp.array([0.0, 0.0, 0.8 * skin]))
    assert not bool(jax.vmap(sim._needs_rebuild)(lifted)[0])  # 0.8 skin: no rebuild due yet
    refilled = sim.set_wall(lifted, "floor", enabled=True)
    # any of these can move a skin from where the rebuild saw it, back to within the margin (0) of the floor
    assert set(np.nonzero(gap < skin)[0].tolist()) <= _listed(refilled)


def test_a_loaded_state_lists_what_its_positions_need(tmp_path):
    skin = 0.1 * R
    sim, state, gap = _layer_over_a_floor(skin)
    lowered = state.replace(position=state.position - jnp.array([0.0, 0.0, 0.8 * skin]))
    checkpoint.save(tmp_path / "c.npz", lowered)
    loaded, _ = checkpoint.load(tmp_path / "c.npz", sim, state)
    np.testing.assert_array_equal(loaded.position, lowered.position)
    # its first step rebuilds, at the loaded positions, after which it may move a skin before the next one
    stepped = sim.run(_params(), loaded, 1)
    assert int(stepped.n_rebuilds[0]) == int(loaded.n_rebuilds[0]) + 1
    assert set(np.nonzero(gap - 0.8 * skin < skin)[0].tolist()) <= _listed(stepped)
