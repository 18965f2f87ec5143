"""A triangle mesh used as a wall of the scene.

Contract: :class:`MeshWall` wraps a static :class:`~jaxdem.walls.mesh.TriangleMesh`
with a wall material and a number of contact slots per particle. Candidate
triangles are chosen per particle when the neighbour list is rebuilt (within
radius + reach, reach = skin + attraction margin); between rebuilds only those
M candidates are tested, and the history of slot m belongs to candidate
triangle ``candidates[:, m]`` (remapped by triangle id on every rebuild).
``capacity`` is the initial M; the simulation doubles it when a particle has
more triangles within reach (``WALL_OVERFLOW``, :func:`jaxdem.wall_lists.widen`),
so the M in use is the state's (``WallState.candidates.shape[-1]``).
"""

from __future__ import annotations

import dataclasses

from .mesh import TriangleMesh, mesh_candidates, mesh_contacts
from .primitives import WallContacts


@dataclasses.dataclass(frozen=True, eq=False)
class MeshWall:
    name: str
    mesh: TriangleMesh
    material: int = 0
    capacity: int = 8  # initial candidate triangles per particle (M); grows on overflow

    @property
    def n_slots(self) -> int:
        """The initial M (see :func:`jaxdem.wall_lists.slots` for the M of a state)."""
        return self.capacity

    @property
    def n_faces(self) -> int:
        return int(self.mesh.faces.shape[0])

    def device_arrays(self, dtype, search_cutoff: float | None = None):
        """The mesh on the device; ``search_cutoff``: the largest radius + reach of the candidate search,
        for its grid of faces (:meth:`~jaxdem.walls.mesh.TriangleMesh.device_arrays`)."""
        return self.mesh.device_arrays(dtype, search_cutoff)

    def candidates(self, position, radius, offset, reach, aux, capacity: int | None = None):
        """Up to ``capacity`` (default: the initial M) triangles within ``radius + reach``, nearest first."""
        return mesh_candidates(position - offset, radius, aux, capacity or self.capacity, reach)

    def contacts(self, position, radius, offset, margin, aux=None, candidates=None, slots=None) -> WallContacts:
        """Contacts with the candidate triangles; ``slots`` = K < ``capacity``: only the first K
        candidates in range, as K entries per particle (:func:`~jaxdem.walls.mesh.mesh_contacts`)."""
        c = mesh_contacts(position - offset, radius, candidates, aux, margin, slots)
        return WallContacts(c.distance, c.normal, c.valid, c.slot, c.in_range)
