"""The fixed-funnel scene of the ISO 4324 angle-of-repose test, and its initial fill.

Contract
--------
* :class:`FunnelGeometry` is a frozen description of the scene in SI units: a
  conical funnel (axis vertical, z up, centred at x = y = 0) whose outlet lies
  ``outlet_height_m`` above a circular collection pad of surface height
  ``pad_z_m``; an optional cylindrical spout of the outlet diameter hangs below
  the cone. A flat *plug* closes the outlet until release.
* The meshes it builds (:meth:`FunnelGeometry.funnel_mesh`, ``plug_mesh``,
  ``pad_mesh``) are plain :class:`trimesh.Trimesh` objects with shared vertices;
  the engine loads meshes elsewhere, so a user STL (:func:`from_mesh_file`) can
  replace the generated funnel.
* :func:`random_packing` places N non-overlapping spheres inside the blocked
  funnel (loose random sequential addition); the simulation then lets them
  settle under gravity before the plug is removed.

Nothing here depends on the engine: numpy and trimesh only.

Facets: the mesh rings are *inscribed* in the ideal cone, so a facet lies up to
``R (1 - cos(pi / segments))`` inside the ideal wall. The fill test uses the cone
inscribed in the faceted mesh, so a packed sphere never overlaps a facet.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh

from jaxdem.errors import ParameterError

__all__ = [
    "FunnelGeometry",
    "FillRegion",
    "from_mesh_file",
    "random_packing",
]


@dataclass(frozen=True)
class FunnelGeometry:
    """Fixed-funnel scene (SI units).

    Defaults follow the seed paper (ISO 4324 set-up) where it gives a number and
    are stated assumptions where it does not:

    * ``outlet_diameter_m = 0.045``, ``outlet_height_m = 0.150`` and
      ``pad_diameter_m = 0.150``: given by the paper ("a funnel with a 45 mm
      outlet was positioned 150 mm above the base, matching the diameter of the
      collection pad").
    * ``cone_angle_deg = 60.0`` (included angle, i.e. 30 deg wall-to-axis): not
      given; 60 deg is the usual laboratory funnel and is steep enough that the
      wall (wall friction 0.6 in the paper) does not hold the material back.
    * ``top_diameter_m = 0.150``: not given; with 60 deg this gives a cone about
      91 mm tall holding ~0.74 L, comfortably more than the 100 g samples
      (0.43 L of sawdust at 230 kg/m^3).
    * ``spout_length_m = 0.0``: ISO 4324 funnels have a short stem; the paper
      shows none, so by default the cone ends at the outlet.
    * ``pad_z_m = 0.0``: the pad surface is the height datum.
    * ``segments = 48``: azimuthal facets; the faceted wall lies at most
      0.2 % of the radius inside the ideal cone.

    ``outlet_height_m`` is the height of the outlet (the lower end of the spout
    if there is one) above the pad surface.
    """

    outlet_diameter_m: float = 0.045
    outlet_height_m: float = 0.150
    cone_angle_deg: float = 60.0
    top_diameter_m: float = 0.150
    spout_length_m: float = 0.0
    pad_diameter_m: float = 0.150
    pad_z_m: float = 0.0
    segments: int = 48

    # ------------------------------------------------------------------ checks
    @classmethod
    def from_mm(cls, outlet_diameter_mm, outlet_height_mm, pad_diameter_mm, cone_angle_deg, top_diameter_mm):
        """The geometry from user values in millimetres (and the cone angle in degrees)."""
        return cls(
            outlet_diameter_m=outlet_diameter_mm * 1e-3,
            outlet_height_m=outlet_height_mm * 1e-3,
            pad_diameter_m=pad_diameter_mm * 1e-3,
            cone_angle_deg=cone_angle_deg,
            top_diameter_m=top_diameter_mm * 1e-3,
        )

    def validate(self, max_particle_radius_m: float | None = None) -> list[str]:
        """Raise :class:`ParameterError` for an impossible scene; return warnings.

        Errors: non-positive or non-finite sizes, ``top <= outlet`` diameter,
        cone angle outside (0, 180) deg, a pad smaller than the outlet, fewer
        than 3 segments, a negative spout. Warnings (strings): an outlet narrower
        than 5 particle diameters (the flow will arch and may never start), a pad
        narrower than 3 outlet diameters (ISO 4324 heaps spill over a small pad),
        particles larger than the outlet radius.
        """
        positive = {
            "outlet_diameter_m": self.outlet_diameter_m,
            "outlet_height_m": self.outlet_height_m,
            "top_diameter_m": self.top_diameter_m,
            "pad_diameter_m": self.pad_diameter_m,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0.0):
                raise ParameterError(f"{name} must be a positive finite length in metres, got {value!r}")
        if not (np.isfinite(self.spout_length_m) and self.spout_length_m >= 0.0):
            raise ParameterError(f"spout_length_m must be >= 0, got {self.spout_length_m!r}")
        if not np.isfinite(self.pad_z_m):
            raise ParameterError(f"pad_z_m must be finite, got {self.pad_z_m!r}")
        if not (0.0 < self.cone_angle_deg < 180.0):
            raise ParameterError(f"cone_angle_deg (included angle) must lie in (0, 180), got {self.cone_angle_deg!r}")
        if self.top_diameter_m <= self.outlet_diameter_m:
            raise ParameterError(
                f"top_diameter_m={self.top_diameter_m!r} must exceed outlet_diameter_m={self.outlet_diameter_m!r}"
            )
        if self.pad_diameter_m < self.outlet_diameter_m:
            raise ParameterError(
                f"pad_diameter_m={self.pad_diameter_m!r} is smaller than "
                f"outlet_diameter_m={self.outlet_diameter_m!r}; no heap can form"
            )
        if int(self.segments) != self.segments or self.segments < 3:
            raise ParameterError(f"segments must be an integer >= 3, got {self.segments!r}")

        warnings: list[str] = []
        if max_particle_radius_m is not None:
            r = float(max_particle_radius_m)
            if not (np.isfinite(r) and r > 0.0):
                raise ParameterError(f"max_particle_radius_m must be positive, got {max_particle_radius_m!r}")
            n_diam = self.outlet_diameter_m / (2.0 * r)
            if n_diam < 5.0:
                warnings.append(
                    f"outlet_diameter_m={self.outlet_diameter_m:g} is only {n_diam:.1f} particle "
                    f"diameters (max radius {r:g} m): the flow will arch (< 5 diameters)"
                )
            if r >= self.outlet_diameter_m / 2.0:
                warnings.append(
                    f"max_particle_radius_m={r:g} is not smaller than the outlet radius: "
                    "particles cannot pass the outlet"
                )
        if self.pad_diameter_m < 3.0 * self.outlet_diameter_m:
            warnings.append(
                f"pad_diameter_m={self.pad_diameter_m:g} is less than 3 outlet diameters: "
                "the heap will be dominated by the outlet stream"
            )
        return warnings

    # ---------------------------------------------------------------- derived
    @property
    def outlet_radius_m(self) -> float:
        return 0.5 * self.outlet_diameter_m

    @property
    def top_radius_m(self) -> float:
        return 0.5 * self.top_diameter_m

    @property
    def pad_radius_m(self) -> float:
        return 0.5 * self.pad_diameter_m

    @property
    def half_angle_rad(self) -> float:
        """Angle between the funnel wall and the vertical axis."""
        return math.radians(0.5 * self.cone_angle_deg)

    @property
    def outlet_z_m(self) -> float:
        """Absolute z of the outlet (lower end of the spout, or of the cone)."""
        return self.pad_z_m + self.outlet_height_m

    @property
    def cone_bottom_z_m(self) -> float:
        """Absolute z where the cone meets the spout (= outlet z without spout)."""
        return self.outlet_z_m + self.spout_length_m

    @property
    def cone_height_m(self) -> float:
        """Vertical height of the conical part: (R_top - R_out) / tan(half angle)."""
        return (self.top_radius_m - self.outlet_radius_m) / math.tan(self.half_angle_rad)

    @property
    def top_height_m(self) -> float:
        """Height of the funnel top rim above the pad surface."""
        return self.outlet_height_m + self.spout_length_m + self.cone_height_m

    @property
    def top_z_m(self) -> float:
        """Absolute z of the funnel top rim."""
        return self.pad_z_m + self.top_height_m

    def funnel_volume_m3(self) -> float:
        """Inner volume of the ideal funnel: frustum pi h (R^2 + R r + r^2) / 3 plus spout."""
        r, big = self.outlet_radius_m, self.top_radius_m
        frustum = math.pi * self.cone_height_m * (big * big + big * r + r * r) / 3.0
        return frustum + math.pi * r * r * self.spout_length_m

    def plug_center(self) -> np.ndarray:
        """Centre [3] of the plug disc: on the axis, in the outlet plane."""
        return np.array([0.0, 0.0, self.outlet_z_m])

    def plug_radius_m(self, margin_m: float | None = None) -> float:
        """Plug radius = outlet radius + margin (default 10 % of the outlet radius).

        The overlap margin closes the seam between the plug rim and the
        (faceted) outlet ring so no particle can slip through it.
        """
        if margin_m is None:
            margin_m = 0.1 * self.outlet_radius_m
        if margin_m < 0.0:
            raise ParameterError(f"margin_m must be >= 0, got {margin_m!r}")
        return self.outlet_radius_m + margin_m

    # ----------------------------------------------------------------- meshes
    def funnel_mesh(self) -> trimesh.Trimesh:
        """Open, zero-thickness funnel shell (cone frustum, plus spout if any).

        Vertices are rings of ``segments`` points (one vertex per ring position,
        shared by all adjacent triangles); two triangles per ring sector. Faces
        are wound so the normals point into the funnel (towards the axis and
        upwards on the cone), i.e. towards the side the particles are on. The
        lowest ring is the outlet at z = pad_z + outlet_height.
        """
        self.validate()
        n = int(self.segments)
        ring_z = [self.outlet_z_m]
        ring_r = [self.outlet_radius_m]
        if self.spout_length_m > 0.0:
            ring_z.append(self.cone_bottom_z_m)
            ring_r.append(self.outlet_radius_m)
        ring_z.append(self.top_z_m)
        ring_r.append(self.top_radius_m)

        theta = 2.0 * math.pi * np.arange(n) / n
        rings = [
            np.stack([r * np.cos(theta), r * np.sin(theta), np.full(n, z)], axis=1)
            for r, z in zip(ring_r, ring_z, strict=True)
        ]
        vertices = np.concatenate(rings)
        faces = []
        j = np.arange(n)
        jn = (j + 1) % n
        for k in range(len(ring_z) - 1):
            lo, hi = k * n, (k + 1) * n
            # (lo_j, hi_j, lo_j+1) winds clockwise seen from outside -> inward normal
            faces.append(np.stack([lo + j, hi + j, lo + jn], axis=1))
            faces.append(np.stack([lo + jn, hi + j, hi + jn], axis=1))
        faces = np.concatenate(faces)
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)

    def _disc_mesh(self, center: np.ndarray, radius: float) -> trimesh.Trimesh:
        """Triangle fan disc, normal +z (particles rest on its upper side)."""
        n = int(self.segments)
        theta = 2.0 * math.pi * np.arange(n) / n
        rim = np.stack([radius * np.cos(theta), radius * np.sin(theta), np.zeros(n)], axis=1)
        vertices = np.concatenate([np.zeros((1, 3)), rim]) + np.asarray(center, dtype=float)
        j = np.arange(n)
        faces = np.stack([np.zeros(n, dtype=int), 1 + j, 1 + (j + 1) % n], axis=1)
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)

    def plug_mesh(self, margin_m: float | None = None) -> trimesh.Trimesh:
        """The plug as a triangulated disc (fan) in the outlet plane."""
        self.validate()
        return self._disc_mesh(self.plug_center(), self.plug_radius_m(margin_m))

    def pad_mesh(self) -> trimesh.Trimesh:
        """The collection pad as a triangulated disc (fan) at z = pad_z."""
        self.validate()
        return self._disc_mesh(np.array([0.0, 0.0, self.pad_z_m]), self.pad_radius_m)

    def export_stl(self, folder: str | os.PathLike) -> dict[str, str]:
        """Write ``funnel.stl``, ``plug.stl`` and ``pad.stl`` (metres); return name -> path."""
        os.makedirs(folder, exist_ok=True)
        meshes = {"funnel": self.funnel_mesh(), "plug": self.plug_mesh(), "pad": self.pad_mesh()}
        paths = {}
        for name, mesh in meshes.items():
            path = os.path.join(os.fspath(folder), f"{name}.stl")
            mesh.export(path)
            paths[name] = path
        return paths

    # ------------------------------------------------------------ fill region
    def _inscribed(self, radius: float) -> float:
        # the faceted ring of circumradius R has inradius R cos(pi/n)
        return radius * math.cos(math.pi / int(self.segments))

    def fill_region(self, extra_height_m: float = 0.0) -> FillRegion:
        """Region inside the blocked funnel where particles may start.

        Returns a :class:`FillRegion` whose ``inside(points [K,3], radius)``
        tells, for each point, whether a sphere of that radius (scalar or [K])
        centred there lies fully inside the funnel interior above the plug:
        above the outlet plane, inside the spout, at distance >= radius from the
        (inscribed, faceted) cone wall and below the funnel top. With
        ``extra_height_m > 0`` the region continues upward as a cylinder of the
        top diameter (an open fill column above the rim; those particles fall
        into the funnel when the simulation starts). ``lower``/``upper`` bound
        the region for sampling.
        """
        self.validate()
        if not (np.isfinite(extra_height_m) and extra_height_m >= 0.0):
            raise ParameterError(f"extra_height_m must be >= 0, got {extra_height_m!r}")
        z_out = self.outlet_z_m
        z_c0 = self.cone_bottom_z_m
        z_top = self.top_z_m + extra_height_m
        r_out = self._inscribed(self.outlet_radius_m)
        r_top = self._inscribed(self.top_radius_m)
        # the faceted cone contains the cone of radius cos(pi/n) r(z): same apex,
        # half-angle atan(cos(pi/n) tan(alpha))
        alpha = math.atan(self._inscribed(math.tan(self.half_angle_rad)))
        ca, sa = math.cos(alpha), math.sin(alpha)

        def inside(points: np.ndarray, radius) -> np.ndarray:
            p = np.asarray(points, dtype=float)
            r = np.broadcast_to(np.asarray(radius, dtype=float), p.shape[:1])
            rho = np.hypot(p[:, 0], p[:, 1])
            z = p[:, 2]
            ok = (z - r >= z_out) & (z + r <= z_top)
            # signed distance to the (infinite) inscribed cone line, positive inside;
            # using the infinite line is conservative near the spout junction
            d_cone = -(rho - r_out) * ca + (z - z_c0) * sa
            in_spout = z < z_c0
            radial_ok = np.where(in_spout, rho <= r_out - r, d_cone >= r)
            # above the rim only the column cylinder bounds the sphere (plus the cone
            # for its lower part, which the cone-line test already covers)
            radial_ok &= np.where(z > self.top_z_m - r, rho <= r_top - r, True)
            return ok & radial_ok

        lower = np.array([-self.top_radius_m, -self.top_radius_m, z_out])
        upper = np.array([self.top_radius_m, self.top_radius_m, z_top])
        volume = self.funnel_volume_m3() + math.pi * self.top_radius_m**2 * extra_height_m
        return FillRegion(inside=inside, lower=lower, upper=upper, volume_m3=volume)


class FillRegion(NamedTuple):
    """Where initial particles may be placed (see :meth:`FunnelGeometry.fill_region`)."""

    inside: Callable[[np.ndarray, object], np.ndarray]  # (points [K,3], radius) -> bool [K]
    lower: np.ndarray  # [3] bounding box corner (m)
    upper: np.ndarray  # [3]
    volume_m3: float  # ideal volume of the region


def from_mesh_file(path: str | os.PathLike, *, scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Load a user mesh (STL, OBJ, ...) to replace the generated funnel.

    Nothing fancy: the file is loaded with trimesh, scaled (``scale=1e-3`` for a
    CAD file in millimetres) and shifted by ``offset`` (m). The engine takes any
    triangle mesh as a wall; the caller is responsible for the user mesh having
    its outlet where :class:`FunnelGeometry` says (``outlet_z_m``), because the
    plug, fill region and heap measurements are computed from the geometry
    parameters, not from the mesh.
    """
    if not os.path.isfile(path):
        raise ParameterError(f"mesh file path={os.fspath(path)!r} does not exist")
    if not (np.isfinite(scale) and scale > 0.0):
        raise ParameterError(f"scale must be positive, got {scale!r}")
    mesh = trimesh.load(path, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ParameterError(f"mesh file path={os.fspath(path)!r} holds no triangles")
    mesh = mesh.copy()
    mesh.apply_scale(scale)
    mesh.apply_translation(np.asarray(offset, dtype=float))
    return mesh


# ------------------------------------------------------------------- packing
class _SphereGrid:
    """Dense uniform grid hash of placed spheres for vectorised overlap queries.

    The cell size is at least the largest possible centre distance at contact
    (2 r_max + gap), so all spheres that could overlap a candidate lie in the
    3 x 3 x 3 cells around it. Each cell stores up to ``capacity`` indices; the
    capacity doubles when a cell fills up.
    """

    def __init__(self, lower, upper, cell: float, n_max: int, capacity: int = 8):
        self.lower = np.asarray(lower, dtype=float) - cell  # one spare cell each side
        self.cell = float(cell)
        self.shape = np.maximum(np.ceil((np.asarray(upper, float) + cell - self.lower) / cell).astype(int), 1)
        self.slots = np.full((*self.shape, capacity), -1, dtype=np.int64)
        self.count = np.zeros(tuple(self.shape), dtype=np.int64)
        self.pos = np.zeros((n_max, 3))
        self.rad = np.zeros(n_max)
        offs = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1)
        self._offsets = offs.reshape(-1, 3)

    def _cell_of(self, p: np.ndarray) -> np.ndarray:
        c = np.floor((p - self.lower) / self.cell).astype(int)
        return np.clip(c, 0, self.shape - 1)

    def insert(self, i: int, p: np.ndarray, r: float) -> None:
        self.pos[i] = p
        self.rad[i] = r
        cx, cy, cz = self._cell_of(p[None])[0]
        k = self.count[cx, cy, cz]
        if k == self.slots.shape[-1]:
            grown = np.full((*self.shape, 2 * k), -1, dtype=np.int64)
            grown[..., :k] = self.slots
            self.slots = grown
        self.slots[cx, cy, cz, k] = i
        self.count[cx, cy, cz] += 1

    def free(self, p: np.ndarray, r: np.ndarray, gap: float) -> np.ndarray:
        """bool [B]: candidate spheres (p [B,3], r [B]) overlap no stored sphere."""
        c = self._cell_of(p)[:, None, :] + self._offsets[None]  # [B,27,3]
        c = np.clip(c, 0, self.shape - 1)  # edge cells repeat; harmless for a test
        idx = self.slots[c[..., 0], c[..., 1], c[..., 2]].reshape(len(p), -1)  # [B,27*cap]
        valid = idx >= 0
        j = np.where(valid, idx, 0)
        d2 = np.sum((self.pos[j] - p[:, None, :]) ** 2, axis=-1)
        reach = self.rad[j] + r[:, None] + gap
        hit = valid & (d2 < reach * reach)
        return ~np.any(hit, axis=1)


def _check_radii(radii) -> np.ndarray:
    radii = np.asarray(radii, dtype=float)
    if radii.ndim != 1 or radii.size == 0:
        raise ParameterError(f"radii must be a non-empty 1-D array, got shape {radii.shape}")
    if not np.all(np.isfinite(radii) & (radii > 0.0)):
        bad = radii[~(np.isfinite(radii) & (radii > 0.0))][0]
        raise ParameterError(f"radii must be positive and finite, found {bad!r}")
    return radii


def random_packing(
    geometry: FunnelGeometry,
    radii,
    seed: int = 0,
    *,
    max_tries: int = 2000,
    fill_fraction: float = 0.25,
    gap_m: float = 0.0,
    extension_step_m: float | None = None,
    max_extension_m: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Loose random non-overlapping placement of spheres in the blocked funnel.

    Random sequential addition: spheres are placed largest first (small ones
    then fill the gaps), each at the first of up to ``max_tries`` uniform random
    candidates inside :meth:`FunnelGeometry.fill_region` that overlaps neither a
    wall, the plug nor an already placed sphere (with clearance ``gap_m``).
    Random sequential addition jams near a 0.38 solid fraction and slows down
    well before it, so the fill column is sized up front for a solid fraction of
    at most ``fill_fraction`` (default 0.25, loose: the particles settle under
    gravity afterwards): if the funnel is too small for that, or a sphere finds
    no place, the column is extended above the funnel top (a cylinder of the top
    diameter) in steps of ``extension_step_m``. ``info["extended"]`` says so.

    Args:
      geometry: the funnel.
      radii: [N] sphere radii (m).
      seed: for ``np.random.default_rng``; same seed -> same packing.
      max_tries: candidates per sphere before the column is extended.
      fill_fraction: target upper bound of the solid fraction of the region.
      gap_m: minimum clearance between spheres, and from the walls (m).
      extension_step_m: column growth per failure (default 2 max diameters).
      max_extension_m: give up beyond this column height above the rim
        (default 3 funnel heights).

    Returns:
      positions [N,3] (m), in the order of ``radii``, and an info dict
      (``extended``, ``column_extension_m``, ``fill_top_z_m``,
      ``solid_fraction``, ``candidates``, ``seed``).

    Raises:
      ParameterError: bad input, a sphere wider than the funnel, or no room even
        with the largest allowed column.
    """
    radii = _check_radii(radii)
    geometry.validate()
    if not (int(max_tries) == max_tries and max_tries >= 1):
        raise ParameterError(f"max_tries must be a positive integer, got {max_tries!r}")
    if not (0.0 < fill_fraction < 0.6):
        raise ParameterError(f"fill_fraction must be in (0, 0.6), got {fill_fraction!r}")
    if not (np.isfinite(gap_m) and gap_m >= 0.0):
        raise ParameterError(f"gap_m must be >= 0, got {gap_m!r}")
    r_max = float(radii.max())
    if 2.0 * (r_max + gap_m) >= 2.0 * geometry._inscribed(geometry.top_radius_m):
        raise ParameterError(f"largest radius {r_max!r} m does not fit in the funnel top")
    if extension_step_m is None:
        extension_step_m = 4.0 * r_max
    if max_extension_m is None:
        max_extension_m = 3.0 * geometry.top_height_m
    if extension_step_m <= 0.0:
        raise ParameterError(f"extension_step_m must be positive, got {extension_step_m!r}")

    rng = np.random.default_rng(seed)
    n = radii.size
    solid = float(np.sum(4.0 / 3.0 * math.pi * radii**3))
    area_top = math.pi * geometry.top_radius_m**2
    # size the column so that the solid fraction stays <= fill_fraction
    extension = max(0.0, (solid / fill_fraction - geometry.funnel_volume_m3()) / area_top)
    if extension > max_extension_m:
        raise ParameterError(
            f"{n} spheres ({solid:.3g} m^3 solid) need a fill column {extension:.3g} m above the rim "
            f"at fill_fraction={fill_fraction}; more than max_extension_m={max_extension_m:.3g}"
        )

    order = np.argsort(-radii, kind="stable")
    positions = np.full((n, 3), np.nan)
    cell = 2.0 * r_max + gap_m
    candidates = 0

    def build(ext: float):
        region = geometry.fill_region(extra_height_m=ext)
        grid = _SphereGrid(region.lower, region.upper, cell, n)
        for i in order:
            if np.isfinite(positions[i, 0]):
                grid.insert(int(i), positions[i], radii[i])
        return region, grid

    region, grid = build(extension)
    n_extensions = 0  # column growths forced by spheres that found no place
    for i in order:
        r = radii[i]
        placed = False
        tried = 0
        batch = 16
        while not placed:
            if tried >= max_tries:
                extension += extension_step_m
                if extension > max_extension_m:
                    n_done = int(np.sum(np.isfinite(positions[:, 0])))
                    raise ParameterError(
                        f"random_packing placed {n_done} of {n} spheres; no room for radius {r:.3g} m "
                        f"even with a fill column of max_extension_m={max_extension_m:.3g} m above the rim"
                    )
                region, grid = build(extension)
                n_extensions += 1
                tried = 0
            b = min(batch, max_tries - tried)
            u = rng.random((b, 3))
            p = region.lower + u * (region.upper - region.lower)
            tried += b
            candidates += b
            ok = region.inside(p, r + gap_m)
            if np.any(ok):
                q = p[ok]
                free = grid.free(q, np.full(len(q), r), gap_m)
                if np.any(free):
                    k = int(np.argmax(free))  # first free candidate: keeps the draw order meaningful
                    positions[i] = q[k]
                    grid.insert(int(i), q[k], r)
                    placed = True
            batch = min(4 * batch, 1024)

    info = {
        "n_particles": int(n),
        "seed": seed if seed is None or isinstance(seed, int) else repr(seed),
        "extended": bool(extension > 0.0),
        "column_extension_m": float(extension),
        "fill_top_z_m": float(geometry.top_z_m + extension),
        "solid_fraction": float(solid / region.volume_m3),
        "candidates": int(candidates),
        "failure_extensions": int(n_extensions),
    }
    if info["extended"]:
        info["note"] = (
            f"the funnel cannot hold {n} spheres loosely: fill column extended "
            f"{extension * 1e3:.1f} mm above the funnel top (cylinder of the top diameter; "
            f"sized for solid fraction <= {fill_fraction}, {n_extensions} extra step(s) "
            "after failed placements); those spheres fall into the funnel at the start"
        )
    return positions, info
