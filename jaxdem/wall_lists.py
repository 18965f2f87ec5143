"""Compact lists of the particles near each wall, rebuilt with the neighbour list.

Contract: a wall's contacts are evaluated only for the particles of its list
``WallState.rows`` [W] (particle ids in ascending order, padded with N), each
with the wall's S slots (one for a plane, disc or cone; the candidate triangles
of a mesh), so the wall laws run on W*S entries instead of N*S. The list holds
every particle within ``radius + reach`` of the wall (mesh: every particle with
a candidate triangle) at the rebuild; ``reach = skin + attraction margin``
covers what a particle and the wall can move before the next rebuild (the
rebuild criterion counts both, see ``Simulation._needs_rebuild``). The per-slot
history [W, S, 3] follows its particle (and, for a mesh, its triangle id) from
list to list. More particles near a wall than W is the overflow flag
``WALL_LIST_OVERFLOW``: ``Simulation.run`` grows the lists and reruns the chunk.

Why (funnel, N = 1946, CPU): the funnel cone, plug and pad evaluated on all
N x 3 slots took 0.4 ms of a 1.3 ms step, though a few hundred particles touch
a wall; a mesh funnel with 16 candidate slots per particle made it N x 16.

Of a mesh's S candidate slots a particle is in range of one to a few at a time (a face, two in
a crease, the faces around an edge or a vertex): the contact geometry's dedup and the laws run
on the first K < S candidates in range (:func:`jaxdem.walls.mesh.mesh_contacts` with ``slots``),
and the history of the other slots is zero, as the laws would leave it (:func:`expand`). More
in range than K is ``CONTACT_SLOT_OVERFLOW``: ``Simulation.run`` grows K (the length of
``WallState.contact_histogram`` minus one) and reruns the chunk. The S = M candidate slots themselves
start at ``MeshWall.capacity`` and live in the state's shapes (:func:`slots`): a particle with more
triangles within reach than M (a finely tessellated user mesh) is ``WALL_OVERFLOW``, and ``run``
doubles M (:func:`widen`) and reruns the chunk.

A disabled wall's list holds no particle; in scenes above ``SMALL_SCENE``
particles ``Simulation.set_wall`` shrinks it to one slot when the wall is
removed and sizes and fills it again when it is restored (one recompile each).
An enabled wall that the caller names idle and that no particle is near (the
funnel once it has discharged) is cut to one row by
``Simulation.tighten_wall_lists``; particles that come back overflow it, and it
is regrown straight to the floor list.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import rungs
from .contact.geometry import ContactHistory
from .neighbors import remap_slots


def is_mesh(wall) -> bool:
    return hasattr(wall, "candidates")


SMALL_SCENE = 256  # up to this many particles a list holds every particle: no reallocation, no recompile


def floor_capacity(n_particles: int) -> int:
    """Smallest list: a quarter of the particles (a heap's bottom layer on a pad of
    the funnel scene is about that), so that a growing heap reallocates rarely; all
    particles in small scenes, where a reallocation's recompile (seconds) costs more
    than the lists save."""
    return max(1, min(n_particles, max(int(math.ceil(n_particles / 4)), SMALL_SCENE)))


def near(wall, ws, aux, position, radius, reach, candidates):
    """[N] bool: the particles that belong to the wall's list at a rebuild (none while it is disabled)."""
    on = ws.enabled > 0.5
    if is_mesh(wall):
        return jnp.any(candidates < wall.n_faces, axis=-1) & on
    c = wall.contacts(jax.lax.stop_gradient(position), radius, ws.offset, reach, aux, candidates)
    return jnp.any(c.valid, axis=-1) & on


def slots(wall, ws) -> int:
    """S, the wall's slots per particle in the state ``ws`` (one member's or a batch's): a mesh's
    candidate triangles per particle M (``ws.candidates``' last axis, which grows on
    ``WALL_OVERFLOW``: :func:`grown_candidate_slots`), an analytic wall's fixed ``n_slots``."""
    return int(ws.candidates.shape[-1]) if is_mesh(wall) else wall.n_slots


def grown_candidate_slots(wall, current: int) -> int:
    """M after a ``WALL_OVERFLOW`` (a particle had more triangles within reach than M): twice as
    many, at most the mesh's faces, where no particle can have more."""
    return max(current, min(wall.n_faces, 2 * current))


INITIAL_CONTACT_SLOTS = 4  # K of a mesh at the start: a crease (2) plus an edge or vertex, and one spare


def initial_contact_slots(wall) -> int:
    """K, the contacts per particle the wall laws evaluate at the start (all S slots of an analytic wall)."""
    return min(wall.n_slots, INITIAL_CONTACT_SLOTS) if is_mesh(wall) else wall.n_slots


def grown_contact_slots(n_slots: int, current: int) -> int:
    """K after a ``CONTACT_SLOT_OVERFLOW``: twice as many, at most the wall's S candidate slots."""
    return min(n_slots, 2 * current)


def expand(values, slot, used, n_slots: int):
    """Per-entry ``values`` [W, K, ...] of the candidate slots ``slot`` [W, K] (where ``used``) back onto
    the wall's S slots [W, S, ...]; zero on the others, as the laws leave a slot out of contact."""
    match = (slot[:, None, :] == jnp.arange(n_slots, dtype=slot.dtype)[None, :, None]) & used[:, None, :]
    k = jnp.argmax(match, axis=-1).astype(jnp.int32)  # [W, S]
    tail = (1,) * (values.ndim - 2)
    picked = jnp.take_along_axis(values, k.reshape(k.shape + tail), 1)
    return jnp.where(jnp.any(match, axis=-1).reshape(k.shape + tail), picked, 0.0)


def histogram(count, k: int):
    """[k + 1] int32: how many rows have 0 ... k entries in range (rows above k are counted in no bin)."""
    return jnp.sum(count[:, None] == jnp.arange(k + 1, dtype=jnp.int32), axis=0, dtype=jnp.int32)


def carry(wall, ws, rows, candidates):
    """History of ``ws`` moved to the list ``rows`` (with the new ``candidates`` [N, M] of a mesh)."""
    N = candidates.shape[0]
    at = jnp.clip(jnp.searchsorted(ws.rows, rows), 0, ws.rows.shape[0] - 1)
    found = (rows < N) & (ws.rows[at] == rows)
    hist = jax.tree_util.tree_map(lambda h: jnp.where(found[:, None, None], h[at], 0.0), ws.history)
    if is_mesh(wall):  # within a row, match the slots by triangle id (candidates are reordered per rebuild)
        p = jnp.minimum(rows, N - 1)
        old, new = ws.candidates[p], candidates[p]
        hist = jax.tree_util.tree_map(lambda h: remap_slots(old, new, h, wall.n_faces), hist)
    return hist


def rebuild(wall, ws, aux, position, radius, reach, candidates, capacity: int):
    """(rows [capacity], history [capacity, S, 3], overflow) for the current positions."""
    N = position.shape[0]
    mask = near(wall, ws, aux, position, radius, reach, candidates)
    (rows,) = jnp.nonzero(mask, size=capacity, fill_value=N)
    rows = rows.astype(jnp.int32)
    return rows, carry(wall, ws, rows, candidates), jnp.sum(mask) > capacity


def disabled_capacity(n_particles: int, current: int) -> int:
    """List capacity of a wall while it is disabled: 1 slot in scenes above ``SMALL_SCENE``, where a
    removed wall (the funnel's plug after release) evaluated on its full list cost 537 of the 1685 wall
    slots of every step (funnel N = 1946) for nothing; small scenes keep theirs (no recompile)."""
    return current if n_particles <= SMALL_SCENE else 1


def widen(wall, ws, n_slots: int):
    """``ws`` (batched) with ``n_slots`` candidate slots per particle: the candidates padded with "no
    triangle" (F), the history with zeros. The next rebuild chooses up to ``n_slots`` triangles and
    carries the history by triangle id (:func:`carry`), as from any other list."""
    M = slots(wall, ws)
    if n_slots == M:
        return ws
    pad = n_slots - M
    cand = jnp.pad(ws.candidates, [(0, 0)] * (ws.candidates.ndim - 1) + [(0, pad)], constant_values=wall.n_faces)
    hist = jax.tree_util.tree_map(lambda h: jnp.pad(h, [(0, 0)] * (h.ndim - 2) + [(0, pad), (0, 0)]), ws.history)
    return ws.replace(candidates=cand, history=hist)


def count(wall, ws, aux, position, radius, reach) -> jax.Array:
    """Particles near the wall now (for sizing a list on the host)."""
    return jnp.sum(near(wall, ws, aux, position, radius, reach, ws.candidates))


def empty(batch: int, capacity: int, n_particles: int, n_slots: int, dtype):
    """An empty list and its zero history (filled by the first rebuild)."""
    rows = jnp.full((batch, capacity), n_particles, jnp.int32)
    return rows, ContactHistory.zeros((batch, capacity, n_slots), dtype)


def grown_capacity(old: int, counts, grow: float, multiplier: float) -> int:
    """New capacity after an overflow: ``grow`` x the old one, at least ``multiplier`` x the count now, on a
    rung (:func:`jaxdem.rungs.capacity`: the rows are a shape of the compiled step)."""
    now = int(np.max(np.asarray(counts))) if np.size(counts) else 0
    return rungs.capacity(max(int(math.ceil(old * grow)) + 1, int(math.ceil(multiplier * now)) + 1))
