"""The fixed-funnel scene as an engine :class:`~jaxdem.model.Model`.

Contract: :func:`build_model` turns a :class:`~jaxdem.funnel.geometry.FunnelGeometry`
(or a user STL funnel), the particle radii and the contact-law choice into a
static Model with three walls, all of wall material 0 (steel in the paper):

* ``funnel``: the cone shell -- by default the exact analytic frustum
  (:class:`~jaxdem.walls.ConeWall`, one contact slot per particle); with
  ``funnel_mesh`` (a user STL, or ``use_mesh=True`` for the generated trimesh
  funnel) a triangle mesh with face/edge/vertex contacts;
* ``plug``: a two-sided disc closing the outlet; removed at release;
* ``pad``: the collection pad, a disc with a free rim. Particles that roll off
  fall below the pad and are removed (counted as lost) once they are
  ``2 r_max`` below its surface.
"""

from __future__ import annotations

import numpy as np

from ..contact.law import ContactLaw
from ..model import Model
from ..walls import ConeWall, DiscWall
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
    mesh_capacity: int = 8,  # initial candidate triangles per particle; a run doubles them where it needs more
    use_mesh: bool = False,
    batch_mode: str | None = None,
) -> Model:
    if funnel_mesh is None and use_mesh:
        funnel_mesh = TriangleMesh.from_trimesh(geometry.funnel_mesh(), name="funnel")
    if funnel_mesh is not None:
        funnel = MeshWall("funnel", funnel_mesh, material=0, capacity=mesh_capacity)
        extent = np.abs(funnel_mesh.vertices[:, :2]).max()
        top_mesh = float(funnel_mesh.vertices[:, 2].max())
    else:
        funnel = ConeWall(
            "funnel",
            geometry.cone_bottom_z_m,
            geometry.outlet_radius_m,
            geometry.top_z_m,
            geometry.top_radius_m,
            material=0,
        )
        extent, top_mesh = geometry.top_radius_m, geometry.top_z_m
    spout = ()
    if funnel_mesh is None and geometry.spout_length_m > 0:
        spout = (
            ConeWall(
                "spout",
                geometry.outlet_z_m,
                geometry.outlet_radius_m,
                geometry.cone_bottom_z_m,
                geometry.outlet_radius_m,
                material=0,
            ),
        )
    pad_z = geometry.pad_z_m
    walls = (
        funnel,
        *spout,
        DiscWall("plug", tuple(geometry.plug_center()), (0.0, 0.0, 1.0), geometry.plug_radius_m(), material=0),
        DiscWall("pad", (0.0, 0.0, pad_z), (0.0, 0.0, 1.0), geometry.pad_radius_m, material=0),
    )
    margin = 4.0 * max_radius
    half_width = max(geometry.top_radius_m, geometry.pad_radius_m, float(extent)) + margin
    top = max(fill_top_z, geometry.top_z_m, top_mesh) + margin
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
        batch_mode=batch_mode,
    )
