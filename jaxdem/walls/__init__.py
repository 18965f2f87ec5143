"""Walls: analytic planes and discs, and triangle meshes loaded with trimesh.

Every wall kind offers ``contacts(position, radius, offset, margin, aux, candidates)
-> WallContacts`` with a fixed number of slots per particle (``n_slots``);
meshes also choose candidate triangles per particle when the neighbour list is
rebuilt, and with ``slots=K`` return only the first K candidates in range of
contact (the engine's laws run on those: :mod:`jaxdem.wall_lists`). A wall's
*dynamic* state (enabled flag, translation, velocity, contact history) lives in
:class:`jaxdem.state.WallState`, so a wall can be removed (the funnel plug at
release) or moved during a run without recompiling.
"""

from .primitives import ConeWall, DiscWall, PlaneWall, WallContacts

__all__ = ["ConeWall", "DiscWall", "PlaneWall", "WallContacts"]
