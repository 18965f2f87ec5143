"""Neighbour lists from ``jax_md.partition`` with one rebuild decision per batch.

Contract:

* The list holds every pair closer than ``cutoff + skin`` (cutoff = 2 R_max +
  attraction margin), in jax-md's Dense format (idx [N, K], padding = N).
* A rebuild (:func:`update_rows`) bins the particles with jax-md's cell list and
  fills the rows itself (one distance test per candidate, ``lax.top_k``: the same
  pairs as jax-md's update, at half its cost); all-pairs lists use jax-md's update,
  built with ``dr_threshold = 0`` so that it always rebuilds. *We* decide when:
  a rebuild is needed once two particles of a batch member may have closed their gap
  by the skin (twice the largest distance of a displacement from the centre of
  the displacements' bounding box, :func:`displacement_spread`), or a particle and a wall (the particle's displacement
  plus the wall's) since the last build. Under ``vmap`` this is
  one scalar decision for the whole batch (``lax.cond`` outside the ``vmap``), so
  a batch does not rebuild every step (a naive ``vmap`` of jax-md's own update
  turns its ``cond`` into a ``select`` that rebuilds every member every step).
* Positions given to the list carry ``stop_gradient``: the list is a discrete
  choice; gradients flow through the forces, not through the list.
* Allocation happens outside ``jit`` (:func:`allocate_batch`); overflow is a flag
  (jax-md's error code) that the driver turns into a reallocation and a rerun.
* :func:`remap_pairs` carries per-pair contact history across a rebuild by
  matching particle ids, because jax-md reorders slots on every rebuild
  (:func:`remap_slots` does the same for per-slot values of the full rows).
* The *half list* (:func:`pair_slots`): the flat slots ``i*K + k`` of the rows
  that hold each pair once (partner ``idx[i, k] > i``) and whose gap is below
  skin + attraction margin (pairs further apart cannot touch before the next
  rebuild; a pair force acting across a larger gap needs a larger
  ``Model.attraction_margin``), in row order, padded
  with ``N*K`` to a static capacity P that is sized on the mean occupancy
  (:func:`pair_capacity`); it is rebuilt with the list, and a count above P is
  the same overflow flag. The pair laws run on these P pairs only.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from . import rungs
from ._jaxmd import partition_and_space


@dataclasses.dataclass(frozen=True)
class NeighborSpec:
    cutoff: float  # interaction reach without skin [m]
    skin: float  # [m]
    box_lower: tuple[float, float, float]  # the box the cell list covers
    box_size: tuple[float, float, float]
    cell_list: bool = True
    capacity_multiplier: float = 1.25


def make_neighbor_fns(spec: NeighborSpec):
    partition, space = partition_and_space()

    displacement, _ = space.free()
    return partition.neighbor_list(
        displacement,
        np.asarray(spec.box_size, np.float32),
        spec.cutoff + spec.skin,
        dr_threshold=0.0,
        capacity_multiplier=spec.capacity_multiplier,
        disable_cell_list=not spec.cell_list,
        format=partition.NeighborListFormat.Dense,
    )


def to_box(spec: NeighborSpec, position):
    return jax.lax.stop_gradient(position) - jnp.asarray(spec.box_lower, position.dtype)


def dense_packing_capacity(spec: NeighborSpec, min_radius: float, n_particles: int) -> int:
    """Neighbour slots per particle that a dense packing of the smallest spheres can need.

    Centres within ``d = cutoff + skin`` of a particle, in a packing of fraction
    0.74 (the densest possible) of spheres of radius ``r_min``: about
    ``0.74 (d / r_min)^3``. Allocating at least this many slots up front means a
    run that starts sparse (a fill with gaps, a stream) does not overflow and
    recompile as its particles pack into a heap; the half list (``pair_slots``),
    not K, sets the cost of the force evaluation, so empty slots cost little.
    """
    d = spec.cutoff + spec.skin
    return int(min(max(1, n_particles - 1), math.ceil(0.74 * (d / min_radius) ** 3)))


def dense_cell_capacity(spec: NeighborSpec, min_radius: float) -> int:
    """Centres a cell of the cell list can hold when spheres of radius ``min_radius`` pack densely.

    A cell is a cube of side ``cutoff + skin``; at the densest packing (0.74) it holds
    ``0.74 a^3 / (4/3 pi r^3)`` centres on average, 3.9 for the funnel's sawdust. Where the
    cube's faces cut the lattice a cube holds more than the average: x 1.5, plus one. A run
    whose cells still overflow is reallocated like any overflow (a larger list, the chunk again).
    """
    a = spec.cutoff + spec.skin
    mean = 0.74 * a**3 / (4.0 / 3.0 * math.pi * min_radius**3)
    return int(math.ceil(1.5 * mean)) + 1


def allocate_batch(
    fns, spec: NeighborSpec, positions, extra_capacity: int = 0, min_capacity: int = 0, min_radius: float | None = None
):
    """Allocate one list per member with a common capacity (host side, not jittable).

    positions: [B, N, 3]. The member with the most neighbours sets the capacity,
    and all others are built with *its* update function so that the static
    fields agree and the lists stack into one batched pytree. ``min_capacity``:
    at least this many slots per particle (see :func:`dense_packing_capacity`);
    the cell list keeps the capacity the positions need (jax-md: their largest cell
    occupancy x ``capacity_multiplier``), at least :func:`dense_cell_capacity` for
    spheres of ``min_radius``. Before session 16 the rows' top-up went into every
    cell too (jax-md adds ``extra_capacity`` to both): 14 slots per cell instead of
    7 on the 600-particle funnel, 378 candidates per particle to sort through at
    every rebuild instead of 189.
    """
    positions = jnp.asarray(positions)
    boxed = [to_box(spec, p) for p in positions]
    occupancy = [int(jnp.max(jnp.sum(fns.allocate(p).idx < p.shape[0], axis=1))) for p in boxed[:8]]
    if len(boxed) > 8:  # counting all members of a large batch is slow; sample and rely on overflow checks
        occupancy += [int(jnp.max(jnp.sum(fns.allocate(p).idx < p.shape[0], axis=1))) for p in boxed[-1:]]
    worst = int(np.argmax(occupancy))
    base = fns.allocate(boxed[worst], extra_capacity=extra_capacity)
    cells = base.cell_list_capacity
    # K and the cells' depth are shapes of every compiled program: on rungs, other fills share them
    want = rungs.capacity(max(min_capacity, base.idx.shape[1]))
    if base.idx.shape[1] < want:
        base = fns.allocate(boxed[worst], extra_capacity=extra_capacity + want - base.idx.shape[1])
    if cells is not None:
        # jax-md adds the same extra capacity to every CELL of its cell list, and each particle's
        # candidates are 27 cells x that capacity: the rows' top-up must not inflate the cells
        if min_radius:
            cells = max(cells, dense_cell_capacity(spec, float(min_radius)))
        base = dataclasses.replace(base, cell_list_capacity=rungs.capacity(cells))
    base = _canonical_cell_list_fns(fns, base)
    lists = [_update(spec, p, base) for p in boxed]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *lists)


_CELL_LIST_FNS: dict = {}  # id(neighbour fns) -> (those fns, the cell-list functions of their first allocation)


def _canonical_cell_list_fns(fns, nbrs):
    """``nbrs`` with the cell-list functions of the first list ``fns`` allocated.

    jax-md builds new cell-list closures at every allocation (the same box, cell size and
    multiplier: the capacity is a field of the list), and the list's pytree carries them, so
    every reallocated list looked new to ``jit``: the step traced and compiled again even where
    its shapes had not changed, and a Simulation lent another's programs
    (:mod:`jaxdem.shared_programs`) could not use them."""
    if nbrs.cell_list_fn is None:
        return nbrs
    held = _CELL_LIST_FNS.get(id(fns))
    if held is None or held[0] is not fns:
        _CELL_LIST_FNS[id(fns)] = held = (fns, nbrs.cell_list_fn)
    return dataclasses.replace(nbrs, cell_list_fn=held[1])


@functools.partial(jax.jit, static_argnums=0)
def _update(spec, position, nbrs):
    return update_rows(spec, nbrs, position)


def _neighbouring_cells() -> np.ndarray:
    return np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], np.int32)


def update_rows(spec: NeighborSpec, nbrs, position):
    """The Dense list ``nbrs`` rebuilt for ``position`` (boxed, see :func:`to_box`): jax-md's cell
    list bins the particles, and the rows are gathered from the 27 neighbouring cells here.

    The same pairs as ``nbrs.update(position)``, in ascending partner id within each row instead of
    jax-md's cell order, with the same overflow bits (a cell over its capacity, a row with more
    than K partners). Why not jax-md's own: it computes every candidate's distance twice and
    compacts the 27 x cell-capacity candidates of each row into K slots with a scatter, which on
    the CPU is a serial loop; here the distance is computed once and the K nearest-id partners
    are picked with ``lax.top_k``. Measured on the cross-check funnel 0.5 s after release (1946
    particles, K = 18, 8 slots per cell, 22 218 cells): 9.3 ms for jax-md's update, 4.7 ms for
    this one, the same sets of pairs. All-pairs lists (no cell list) and other formats use
    jax-md's update."""
    partition, _ = partition_and_space()
    N, dim = position.shape
    dense = nbrs.format is partition.NeighborListFormat.Dense
    if nbrs.cell_list_fn is None or not dense or N >= 2**24:  # ids keyed as float32 below: exact under 2^24
        return nbrs.update(position)
    K = nbrs.idx.shape[1]
    cl = nbrs.cell_list_fn.update(position, nbrs.cell_list_capacity)
    grid = cl.id_buffer.shape[:dim]  # (z, y, x) cells; particle_cell_id is (x, y, z)
    C = cl.id_buffer.shape[dim]
    per_side = jnp.asarray(grid[::-1], jnp.int32)
    cells = jnp.mod(cl.particle_cell_id[:, None, :] + jnp.asarray(_neighbouring_cells())[None], per_side)
    flat_cell = jnp.sum(cells * jnp.asarray([1, grid[2], grid[2] * grid[1]], jnp.int32), axis=-1).reshape(-1)
    ids = cl.id_buffer.reshape(-1, C)[flat_cell].reshape(N, 27 * C)
    near = cl.position_buffer.reshape(-1, C, dim)[flat_cell].reshape(N, 27 * C, dim)
    d2 = jnp.sum((near - position[:, None, :]) ** 2, axis=-1)
    reach = spec.cutoff + spec.skin  # the list radius; jax-md's cells are at least this wide
    hit = (d2 < reach * reach) & (ids < N) & (ids != jnp.arange(N, dtype=ids.dtype)[:, None])
    # the K smallest partner ids of each row: top_k of minus the id, misses keyed below every id
    key = jnp.where(hit, -ids.astype(jnp.float32), -float(N))
    if key.shape[1] < K:  # rows wider than the candidates (a list topped up past 27 cells' worth)
        key = jnp.pad(key, ((0, 0), (0, K - key.shape[1])), constant_values=-float(N))
    top, _ = jax.lax.top_k(key, K)
    idx = (-top).astype(jnp.int32)
    count = jnp.sum(hit, axis=1)
    error = nbrs.error.update(partition.PartitionErrorCode.CELL_LIST_OVERFLOW, cl.did_buffer_overflow)
    error = error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, jnp.max(count) > K)
    return dataclasses.replace(nbrs, idx=idx, reference_position=position, error=error)


def all_pairs_is_cheaper(spec: NeighborSpec, n_particles: int) -> bool:
    """Whether an all-pairs list (N² distances per rebuild) beats a cell list for this scene.

    A cell-list rebuild touches every cell of the box, empty or not; a funnel of a
    few hundred particles in a box of 28 000 cells rebuilt 1.6x faster with all
    pairs (178 particles, CPU: 0.23 vs 0.38 ms per step, a rebuild every 13 steps).
    Rule: all pairs when N² <= 2 x the number of cells.
    """
    cells = float(np.prod(np.maximum(1.0, np.floor(np.asarray(spec.box_size) / (spec.cutoff + spec.skin)))))
    return n_particles * n_particles <= 2.0 * cells


MAX_CELLS = 20_000_000  # a cell list larger than this would take gigabytes


def check_cell_count(spec: NeighborSpec) -> None:
    """Refuse a cell list that would not fit in memory, with the reason and the way out."""
    if not spec.cell_list:
        return
    cells = np.prod(np.floor(np.asarray(spec.box_size) / (spec.cutoff + spec.skin)))
    if cells > MAX_CELLS:
        raise ValueError(
            f"the domain {tuple(round(x, 4) for x in spec.box_size)} m holds {cells:.3g} neighbour cells of "
            f"{spec.cutoff + spec.skin:.3g} m: too many to allocate. Shrink the domain to the region particles "
            f"can reach, or use Model(cell_list=False) for a few hundred particles"
        )


def remap_slots(old_idx, new_idx, values, pad: int):
    """Carry per-slot values [N, K_old, ...] to the slots of ``new_idx`` [N, K_new].

    A new slot takes the value of the old slot with the same partner id in the
    same row, or zero if the pair is new. ``pad`` is the id of empty slots.
    """
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < pad)
    return jnp.einsum("nkl,nl...->nk...", match.astype(values.dtype), values)


def pair_ids(idx, slots):
    """Particle ids (i, j) of the half-list ``slots`` [P] of Dense rows ``idx`` [N, K], and
    whether each slot holds a pair (padding slots: ``N*K``, ids clipped into range)."""
    N, K = idx.shape
    s = jnp.minimum(slots, max(N * K - 1, 0))
    partner = idx.reshape(-1)[s]
    valid = (slots < N * K) & (partner < N)
    return s // max(K, 1), jnp.minimum(partner, N - 1), valid


def remap_pairs(old_idx, old_slots, new_idx, new_slots, values):
    """Carry per-pair values [P_old, ...] (aligned with ``old_slots``) to ``new_slots`` [P_new].

    Pairs are matched by their particle ids: a new pair (i, j) looks for j in the
    old row i (K compares), which gives the old flat slot ``i*K + k``; an inverse
    map of ``old_slots`` turns that into the old pair. O(P K) compares and one
    scatter of P -- measured 4.6x faster than sorting the old pairs' keys and a
    binary search (funnel N = 1946, P = 7848, K = 15: 0.31 vs 1.46 ms for both
    history leaves), with the same result. A new pair gets zero."""
    N, K = old_idx.shape
    if K == 0 or old_slots.shape[0] == 0:  # no old pairs (a lone particle): every new pair is new
        return jnp.zeros(new_slots.shape[:1] + values.shape[1:], values.dtype)
    i1, j1, v1 = pair_ids(new_idx, new_slots)
    hit = old_idx[i1] == j1[:, None]  # [P_new, K_old]: where j sits in the old row i, if at all
    found = v1 & jnp.any(hit, axis=1)
    old_slot = i1 * K + jnp.argmax(hit, axis=1)
    pair_of_slot = (
        jnp.zeros(N * K + 1, jnp.int32).at[old_slots].set(jnp.arange(old_slots.shape[0], dtype=jnp.int32), mode="drop")
    )  # padding slots (N*K) land on the spare last entry
    picked = values[pair_of_slot[old_slot]]
    return jnp.where(found.reshape(found.shape + (1,) * (picked.ndim - 1)), picked, 0)


def _half_mask(idx, position, radius, reach, xp):
    """[N, K] bool: the slot holds a pair i < j and, if ``position`` is given, the pair's gap
    ``|x_i - x_j| - r_i - r_j`` is below ``reach``."""
    N = idx.shape[0]
    upper = (idx < N) & (idx > xp.arange(N)[:, None])
    if position is None:
        return upper
    j = xp.minimum(idx, N - 1)
    d2 = xp.sum((position[:, None, :] - position[j]) ** 2, axis=-1)
    limit = radius[:, None] + radius[j] + reach
    return upper & (d2 < limit**2)


def pair_slots(idx, capacity: int, position=None, radius=None, reach: float | None = None):
    """Flat slots (``i*K + k``, row-major, so i ascending) of the pairs i < j of a
    Dense list ``idx`` [N, K]; [capacity] int32 padded with ``N*K``, and whether
    the pairs did not fit (overflow). Jittable; ``capacity`` is static.

    With ``position`` [N, 3], ``radius`` [N] and ``reach`` (skin + attraction margin), only
    pairs whose gap is below ``reach`` are kept. The rows hold every pair closer than
    ``2 R_max + margin + skin``, which for a small particle beside a large one, or two small
    ones, is far beyond what can touch before the next rebuild: a pair's gap closes by less than the
    skin in between (``Simulation._needs_rebuild``), so a pair whose gap exceeds skin + margin
    now cannot come within the margin of contact. Measured: 56 % of the rows' pairs kept in the sawdust–leaf mixture,
    82 % for sawdust alone (radii ±10 %); the pair laws run on the kept ones only."""
    N, K = idx.shape
    if position is not None:
        position = jax.lax.stop_gradient(position)  # a discrete choice, like the list itself
        radius = jax.lax.stop_gradient(radius)
    upper = _half_mask(idx, position, radius, reach, jnp).reshape(-1)
    (slots,) = jnp.nonzero(upper, size=capacity, fill_value=N * K)
    return slots.astype(jnp.int32), jnp.sum(upper) > capacity


def pair_capacity(
    idx, multiplier: float, minimum: int = 0, position=None, radius=None, reach: float | None = None
) -> int:
    """Static half-list capacity for Dense lists ``idx`` [B, N, K] (host side); with
    ``position`` [B, N, 3], ``radius`` [B, N] and ``reach``, counting the pairs that
    :func:`pair_slots` keeps.

    ``multiplier`` x the largest member's pair count, at least ``minimum`` (a
    reallocation's size) and 2N (four neighbours per particle: headroom for a
    loose start that packs), at most N*K/2 (a symmetric Dense list cannot hold
    more pairs). The floor used to be N*K/4; with K sized for a dense packing
    up front (:func:`dense_packing_capacity`, K = 17 for the funnel) that made
    P twice the pairs present, and the step cost follows P: pile of 2000 at
    3200 pairs, 1.6 ms -> 0.71 ms per step with the history on the half list."""
    idx = np.asarray(idx)
    N, K = idx.shape[-2:]
    idx = idx.reshape(int(np.prod(idx.shape[:-2])), N, K)  # not -1: K may be 0 (a lone particle)
    if position is None:
        counts = [int(_half_mask(row, None, None, None, np).sum()) for row in idx]
    else:
        position = np.asarray(position, float).reshape(-1, N, 3)
        radius = np.broadcast_to(np.asarray(radius, float), (len(idx), N))
        counts = [int(_half_mask(row, x, r, reach, np).sum()) for row, x, r in zip(idx, position, radius, strict=True)]
    count = max(counts) if counts else 0
    # on a rung (jaxdem.rungs): P is a shape of the compiled step, and other fills then share it
    return max(min(rungs.capacity(headroom_capacity(count, multiplier, N, minimum)), (N * K) // 2), count)


def headroom_capacity(count: int, multiplier: float, n_particles: int, minimum: int = 0) -> int:
    """Half-list slots for ``count`` pairs: ``multiplier`` x count + 1, at least ``minimum`` and
    two slots per particle (four neighbours each: headroom for particles that pack closer).
    Shared by the initial sizing (:func:`pair_capacity`) and ``Simulation.tighten_pair_list``,
    so that a tightened list keeps the headroom of a fresh one."""
    return max(int(np.ceil(multiplier * count)) + 1, minimum, 2 * n_particles)


def displacement_spread(spec: NeighborSpec, position, nbrs, active):
    """``(largest, spread)`` of the active particles' displacements Δ since the last build:
    ``largest = max |Δ_i|`` and ``spread = max |Δ_i - c|``, c the centre of the displacements'
    bounding box. Two particles' separation changed by ``|Δ_i - Δ_j| <= 2 spread``, whatever
    their common motion: a stream falling together, or a bed sliding down a funnel as a whole,
    changes no gap. (The bounding box's diagonal bounds it too, in one pass less, but counts the
    funnel's converging flow in x and y as well: 47 instead of 38 rebuilds per 1000 steps on the
    cross-check's discharge, session 30.) No active particle: ``(0, 0)``."""
    moved = to_box(spec, position) - nbrs.reference_position
    keep = active[:, None]
    big = jnp.asarray(jnp.finfo(moved.dtype).max, moved.dtype)
    lo = jnp.min(jnp.where(keep, moved, big), axis=0)
    hi = jnp.max(jnp.where(keep, moved, -big), axis=0)
    centre = jnp.where(jnp.any(active), 0.5 * lo + 0.5 * hi, 0.0)  # halves first: no overflow
    spread = jnp.max(jnp.where(active, jnp.sum((moved - centre) ** 2, axis=-1), 0.0))
    largest = jnp.max(jnp.where(active, jnp.sum(moved**2, axis=-1), 0.0))
    return jnp.sqrt(largest), jnp.sqrt(spread)


def overflowed(nbrs) -> jax.Array:
    return nbrs.did_buffer_overflow != 0
