"""Funnel scene: derived sizes, validation, meshes, fill region and the random packing."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import trimesh

from jaxdem.errors import ParameterError
from jaxdem.funnel.geometry import FunnelGeometry, from_mesh_file, random_packing


def test_derived_sizes_by_hand():
    # 60 deg included angle -> 30 deg to the axis; radii 22.5 mm and 75 mm:
    # cone height = 52.5 mm / tan(30 deg) = 90.9327 mm. Exact formulas: 1e-12 relative.
    g = FunnelGeometry()
    h = 0.0525 / math.tan(math.radians(30.0))
    assert g.cone_height_m == pytest.approx(h, rel=1e-12)
    assert g.top_height_m == pytest.approx(0.150 + h, rel=1e-12)
    frustum = math.pi * h * (0.075**2 + 0.075 * 0.0225 + 0.0225**2) / 3.0
    assert g.funnel_volume_m3() == pytest.approx(frustum, rel=1e-12)
    gs = FunnelGeometry(spout_length_m=0.02)
    assert gs.top_height_m == pytest.approx(0.170 + h, rel=1e-12)
    assert gs.funnel_volume_m3() == pytest.approx(frustum + math.pi * 0.0225**2 * 0.02, rel=1e-12)
    np.testing.assert_allclose(g.plug_center(), [0.0, 0.0, 0.150])
    assert g.plug_radius_m() > g.outlet_radius_m


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"outlet_diameter_m": 0.0}, "outlet_diameter_m"),
        ({"outlet_height_m": -0.1}, "outlet_height_m"),
        ({"top_diameter_m": 0.04}, "top_diameter_m"),
        ({"cone_angle_deg": 0.0}, "cone_angle_deg"),
        ({"cone_angle_deg": 180.0}, "cone_angle_deg"),
        ({"pad_diameter_m": 0.03}, "pad_diameter_m"),
        ({"spout_length_m": -0.01}, "spout_length_m"),
        ({"segments": 2}, "segments"),
        ({"pad_diameter_m": float("nan")}, "pad_diameter_m"),
    ],
)
def test_validation_errors_name_the_parameter(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        FunnelGeometry(**kwargs).validate()
    assert issubclass(ParameterError, ValueError)


def test_validation_warnings():
    g = FunnelGeometry()
    assert g.validate() == []
    assert g.validate(max_particle_radius_m=0.003) == []  # 45 mm = 7.5 diameters: fine
    warnings = g.validate(max_particle_radius_m=0.005)  # 4.5 diameters
    assert any("arch" in w for w in warnings)


@pytest.mark.parametrize("spout", [0.0, 0.02])
def test_funnel_mesh_is_a_shared_vertex_open_shell(spout):
    g = FunnelGeometry(spout_length_m=spout, segments=32)
    mesh = g.funnel_mesh()
    n_rings = 3 if spout else 2
    n = g.segments
    assert len(mesh.vertices) == n * n_rings  # one vertex per ring position
    assert len(mesh.faces) == 2 * n * (n_rings - 1)
    # an open tube (annulus topology) has Euler characteristic V - E + F = 0
    assert len(mesh.edges_unique) == len(mesh.vertices) + len(mesh.faces)
    counts = np.bincount(mesh.edges_unique_inverse)
    assert set(counts.tolist()) <= {1, 2}  # manifold: no edge in three faces
    assert np.count_nonzero(counts == 1) == 2 * n  # boundary = outlet and top rings
    assert mesh.is_winding_consistent
    # outlet at the right height and radius, top rim at top height (exact to 1e-12 m)
    z = mesh.vertices[:, 2]
    rho = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1])
    assert z.min() == pytest.approx(g.pad_z_m + g.outlet_height_m, abs=1e-12)
    np.testing.assert_allclose(rho[np.isclose(z, z.min())], g.outlet_radius_m, atol=1e-12)
    assert z.max() == pytest.approx(g.top_z_m, abs=1e-12)
    # normals face the interior: towards the axis
    c = mesh.triangles_center
    assert np.all(np.sum(mesh.face_normals[:, :2] * c[:, :2], axis=1) < 0.0)


def test_disc_meshes_and_stl_export(tmp_path):
    g = FunnelGeometry()
    pad = g.pad_mesh()
    n = g.segments
    polygon_area = 0.5 * n * g.pad_radius_m**2 * math.sin(2 * math.pi / n)  # inscribed n-gon
    assert pad.area == pytest.approx(polygon_area, rel=1e-12)
    assert np.all(pad.face_normals[:, 2] > 0.999)
    plug = g.plug_mesh()
    assert plug.vertices[:, 2] == pytest.approx(g.outlet_z_m)
    paths = g.export_stl(tmp_path)
    assert set(paths) == {"funnel", "plug", "pad"}
    loaded = from_mesh_file(paths["funnel"], scale=1.0)
    assert len(loaded.faces) == len(g.funnel_mesh().faces)
    mm = from_mesh_file(paths["pad"], scale=1e3)  # e.g. a CAD file in other units
    assert mm.vertices[:, 0].max() == pytest.approx(1e3 * pad.vertices[:, 0].max(), rel=1e-5)
    with pytest.raises(ParameterError, match="path"):
        from_mesh_file(tmp_path / "missing.stl")


def test_fill_region_inside():
    g = FunnelGeometry()
    region = g.fill_region()
    r = 0.003
    mid = g.outlet_z_m + 0.5 * g.cone_height_m
    pts = np.array(
        [
            [0.0, 0.0, mid],  # on the axis
            [0.0, 0.0, g.outlet_z_m + 0.5 * r],  # through the plug
            [0.0, 0.0, g.top_z_m - 0.5 * r],  # sticking out of the top
            [g.outlet_radius_m + 0.5 * g.cone_height_m * math.tan(math.radians(30)) - 0.5 * r, 0.0, mid],  # wall
        ]
    )
    np.testing.assert_array_equal(region.inside(pts, r), [True, False, False, False])
    assert g.fill_region(extra_height_m=0.01).inside(pts[2:3], r)[0]


def _plane_clearance(mesh: trimesh.Trimesh, p: np.ndarray) -> np.ndarray:
    """Signed distance of each point to the nearest (inward-facing) facet plane.

    The default funnel is a convex frustum, so inside it the distance to the wall
    is the minimum over its facet planes: an independent check of the analytic
    inscribed-cone test in fill_region.
    """
    n = mesh.face_normals
    d = np.einsum("kfj,fj->kf", p[:, None, :] - mesh.triangles[None, :, 0, :], n)
    return d.min(axis=1)


def test_random_packing_no_overlap_inside_and_reproducible():
    g = FunnelGeometry()
    rng = np.random.default_rng(0)
    radii = rng.uniform(0.002, 0.004, 2300)
    t0 = time.perf_counter()
    pos, info = random_packing(g, radii, seed=7)
    elapsed = time.perf_counter() - t0
    assert elapsed < 15.0  # a few seconds expected; generous for slow CI machines
    assert pos.shape == (2300, 3) and np.all(np.isfinite(pos))
    # no overlaps: all pairs, exact geometry (the packing guarantees >= 0 clearance)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    gap = d - (radii[:, None] + radii[None])
    np.fill_diagonal(gap, np.inf)
    assert gap.min() >= -1e-12
    # inside: above the plug, and clear of every facet of the actual mesh
    assert np.all(pos[:, 2] - radii >= g.outlet_z_m - 1e-12)
    clearance = _plane_clearance(g.funnel_mesh(), pos)
    assert np.all(clearance >= radii - 1e-12)
    assert np.all(pos[:, 2] + radii <= info["fill_top_z_m"] + 1e-12)
    # 2300 spheres of 2-4 mm (2.9e-4 m^3 solid) do not fit loosely in 0.74 L
    assert info["extended"] and info["column_extension_m"] > 0.0 and "extended" in info["note"]
    assert info["solid_fraction"] <= 0.25 + 1e-9
    pos2, _ = random_packing(g, radii, seed=7)
    np.testing.assert_array_equal(pos, pos2)
    pos3, _ = random_packing(g, radii, seed=8)
    assert not np.allclose(pos, pos3)


def test_random_packing_small_fill_is_not_extended_and_errors():
    g = FunnelGeometry()
    pos, info = random_packing(g, np.full(200, 0.003), seed=1)
    assert not info["extended"] and info["column_extension_m"] == 0.0
    assert np.all(pos[:, 2] + 0.003 <= g.top_z_m + 1e-12)
    with pytest.raises(ParameterError, match="max_extension_m"):
        random_packing(g, np.full(3000, 0.004), seed=1, max_extension_m=0.01)
    with pytest.raises(ParameterError, match="radii"):
        random_packing(g, np.array([0.003, -0.001]), seed=1)
    with pytest.raises(ParameterError, match="radius"):
        random_packing(g, np.array([0.1]), seed=1)
