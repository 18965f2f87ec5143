"""Dynamic state of a simulation (traced) and of its walls.

Contract: :class:`State` holds everything that changes during a run, as JAX
arrays, for ONE member; a batch of B members has a leading axis B on every
array leaf (the neighbour list's static fields -- capacity, update function --
are shared). Shapes: N particles, K neighbour slots, P half-list pairs, S contact
slots of a wall, W particles in a wall's list (:mod:`jaxdem.wall_lists`).

The per-pair tangential/rolling history ``history[p]`` [P, 3] belongs to the
pair of the half-list slot ``pair_slots[p]`` (i < j, seen from i): each pair is
evaluated once and the step reads and writes its history in place
(:mod:`jaxdem.forces`). At every rebuild the history is moved to the new
half list by matching particle ids (:func:`jaxdem.neighbors.remap_pairs`),
because jax-md reorders slots; after setting ``nbrs.idx`` or ``pair_slots`` by
hand, carry it with ``Simulation._carry_history``. The one law without a half
list (EPSD rolling with the contact-point lever) keeps ``history[i, k]``
[N, K, 3] on the full rows, each pair in both slots with opposite signs of the
tangential history.
"""

from __future__ import annotations

import dataclasses

import jax

from .contact.geometry import ContactHistory


def _pytree_dataclass(cls):
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=fields, meta_fields=[])


@_pytree_dataclass
class WallState:
    enabled: jax.Array  # [] 1.0 present, 0.0 removed
    offset: jax.Array  # [3] translation from the wall's defined position [m]
    velocity: jax.Array  # [3] translational velocity [m/s] (moves the offset)
    offset_at_build: jax.Array  # [3] offset when the candidates were chosen
    history: ContactHistory  # [W, S, 3] slot history of the particles of ``rows``
    candidates: jax.Array  # [N, M] int32 mesh triangle per slot (M = 0 for analytic walls)
    rows: jax.Array  # [W] int32 particles near the wall, ascending, padded with N (jaxdem.wall_lists)
    # [K + 1] int32: how many particles of the list had 0, 1, ..., K slots in range of the wall at the last
    # step. Its length sets K, the entries per particle that the wall laws evaluate (jaxdem.walls.mesh.
    # mesh_contacts with slots=K); K < S for a mesh, whose S candidate slots are mostly out of range;
    # an overflow grows it (Simulation.reallocate).
    contact_histogram: jax.Array

    def replace(self, **changes) -> WallState:
        return dataclasses.replace(self, **changes)


@_pytree_dataclass
class State:
    position: jax.Array  # [N, 3] m
    velocity: jax.Array  # [N, 3] m/s
    angular_velocity: jax.Array  # [N, 3] rad/s
    radius: jax.Array  # [N] m
    type_id: jax.Array  # [N] int32
    active: jax.Array  # [N] bool; removed particles are parked and feel no force
    nbrs: object  # jax_md.partition.NeighborList, idx [N, K]
    history: ContactHistory  # [P, 3] (half list) or [N, K, 3] (full rows): see above
    pair_slots: jax.Array  # [P] int32 flat slot i*K + k of each pair i < j of nbrs.idx, row-major; N*K = empty
    walls: tuple  # WallState per wall of the model, in order
    step: jax.Array  # [] int32
    error: jax.Array  # [] int32 bit mask of jaxdem.errors.ErrorCode
    error_step: jax.Array  # [] int32 first step at which an error bit was set
    error_particle: jax.Array  # [] int32 particle that set it
    n_rebuilds: jax.Array  # [] int32 neighbour-list rebuilds so far
    # [] bool: some list was built at other positions than the rest (a reallocation, a loaded checkpoint), so
    # the rebuild criterion's one reference does not hold for all of them: the next step rebuilds every list
    lists_stale: jax.Array

    def replace(self, **changes) -> State:
        return dataclasses.replace(self, **changes)
