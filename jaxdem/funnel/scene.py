"""The fixed-funnel scene as an engine :class:`~jaxdem.model.Model`.

Contract: :func:`build_model` turns a :class:`~jaxdem.funnel.geometry.FunnelGeometry`
(or a user STL funnel), the particle radii and the contact-law choice into a
static Model with three walls, all of wall material 0 (steel in the paper):

* ``funnel``: the cone shell as a triangle mesh (face/edge/vertex contacts);
* ``plug``: a two-sided disc closing the outlet; removed at release;
* ``pad``: the collection pad, a disc with a free rim. Particles that roll off
  fall below the pad and are removed (counted as lost) once they are
  ``2 r_max`` below its surface.
"""

from __future__ import annotations

import numpy as np

from ..contact.law import ContactLaw
from ..model import Model
from ..walls import DiscWall
from ..walls.mesh import TriangleMesh
from ..walls.mesh_wall import MeshWall
from .geometry import FunnelGeometry

WALL_NAMES = ("funnel", "plug", "pad")


def build_model(
    geometry: FunnelGeometry,
    max_radius: float,
    dt: float,
    *,
    fill_top_z: float,
    law: ContactLaw | None = None,
    funnel_mesh: TriangleMesh | None = None,
    attraction_margin: float = 0.0,
    effects: tuple = (),
    dtype: str = "float32",
    mesh_capacity: int = 8,
) -> Model:
    mesh = funnel_mesh or TriangleMesh.from_trimesh(geometry.funnel_mesh(), name="funnel")
    pad_z = geometry.pad_z_m
    walls = (
        MeshWall("funnel", mesh, material=0, capacity=mesh_capacity),
        DiscWall("plug", tuple(geometry.plug_center()), (0.0, 0.0, 1.0), geometry.plug_radius_m(), material=0),
        DiscWall("pad", (0.0, 0.0, pad_z), (0.0, 0.0, 1.0), geometry.pad_radius_m, material=0),
    )
    margin = 4.0 * max_radius
    half_width = max(geometry.top_radius_m, geometry.pad_radius_m, float(np.abs(mesh.vertices[:, :2]).max())) + margin
    top = max(fill_top_z, geometry.top_z_m, float(mesh.vertices[:, 2].max())) + margin
    return Model(
        dt=dt,
        domain_lower=(-half_width, -half_width, pad_z - margin),
        domain_upper=(half_width, half_width, top),
        law=law or ContactLaw(normal="jkr", rolling="constant_torque"),
        walls=walls,
        effects=tuple(effects),
        attraction_margin=attraction_margin,
        remove_below_z=pad_z - 2.0 * max_radius,
        dtype=dtype,
    )
