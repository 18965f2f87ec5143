"""Measurements of a simulated heap on the collection pad (numpy only).

Contract
--------
Inputs are plain arrays: positions ``[N,3]`` (m), radii ``[N]`` (m), masses
``[N]`` (kg) and a boolean ``active`` mask (removed particles are inactive; their
positions may be NaN). The pad is centred at x = y = 0 with surface height
``pad_z`` and radius ``pad_radius``. Every function returns Python floats / numpy
arrays; :func:`heap_metrics` returns a JSON-serialisable dict.

The two angle-of-repose readings of the seed paper:

* **formula** (Eq. 1): ``phi = atan(H / (d / 2))`` with H the heap height and d
  the pad diameter (:func:`aor_formula`, :func:`heap_height`);
* **image** (ImageJ analogue): orthographic side silhouettes at several
  azimuths, a least-squares straight line on each flank within a height window
  (:func:`silhouette`, :func:`aor_image`).

A particle is *on the pad* (:func:`on_pad_mask`) if it is active, lies within
the pad radius (r_xy <= pad radius + its radius), its centre is below the funnel
outlet and above the pad surface minus its radius, **and** it belongs to the
heap: it is linked to the pad surface through a chain of neighbours, each gap
at most ``HEAP_LINK_GAP`` times the mean of the two radii. Why the chain: a
funnel that arches leaves a plug of particles hanging just below the outlet;
counted as heap, it read as a heap of the outlet's height (150 mm, 68 deg)
over an almost empty pad. Particles still falling apart from the heap are not
heap either. The gap is generous (one radius) because a packing of spheres of
known angle, as :func:`synthetic_cone` builds, leaves gaps of up to about a
radius between its surface layer and its core.

:func:`synthetic_cone` builds a heap of known angle for tests and for checking a
measurement pipeline.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from jaxdem.errors import ParameterError
from jaxdem.funnel.geometry import FunnelGeometry, _SphereGrid

__all__ = [
    "ImageFrame",
    "aor_formula",
    "aor_image",
    "at_rest",
    "heap_bulk_density",
    "heap_height",
    "heap_metrics",
    "on_pad_mask",
    "radial_profile",
    "silhouette",
    "surface_height",
    "synthetic_cone",
]

GRAVITY_M_S2 = 9.81
HEAP_LINK_GAP = 1.0  # largest gap between linked heap particles, in mean radii of the pair


# --------------------------------------------------------------------- input
def _arrays(positions, radii, mask=None):
    p = np.asarray(positions, dtype=float)
    r = np.asarray(radii, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ParameterError(f"positions must have shape [N, 3], got {p.shape}")
    if r.shape != (p.shape[0],):
        raise ParameterError(f"radii must have shape [{p.shape[0]}], got {r.shape}")
    if mask is None:
        return p, r, np.ones(p.shape[0], dtype=bool)
    m = np.asarray(mask, dtype=bool)
    if m.shape != (p.shape[0],):
        raise ParameterError(f"mask must have shape [{p.shape[0]}], got {m.shape}")
    return p, r, m


def on_pad_mask(positions, radii, active, geometry: FunnelGeometry) -> np.ndarray:
    """bool [N]: active particles of the heap resting on the pad (see module docstring)."""
    p, r, a = _arrays(positions, radii, active)
    with np.errstate(invalid="ignore"):
        rho = np.hypot(p[:, 0], p[:, 1])
        candidate = (
            a
            & np.all(np.isfinite(p), axis=1)
            & (rho <= geometry.pad_radius_m + r)
            & (p[:, 2] < geometry.outlet_z_m)
            & (p[:, 2] > geometry.pad_z_m - r)
        )
    return candidate & _linked_to_pad(p, r, candidate, geometry.pad_z_m)


def _linked_to_pad(p, r, candidate, pad_z: float) -> np.ndarray:
    """bool [N]: candidates joined to the pad by a chain of gaps <= HEAP_LINK_GAP mean radii."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(candidate)
    out = np.zeros(len(r), dtype=bool)
    if idx.size == 0:
        return out
    q, s = p[idx], r[idx]
    reach = (1.0 + 0.5 * HEAP_LINK_GAP) * 2.0 * float(s.max())
    pairs = cKDTree(q).query_pairs(reach, output_type="ndarray")
    if pairs.size:
        i, j = pairs[:, 0], pairs[:, 1]
        gap = np.linalg.norm(q[i] - q[j], axis=1) - s[i] - s[j]
        keep = gap <= HEAP_LINK_GAP * 0.5 * (s[i] + s[j])
        i, j = i[keep], j[keep]
    else:
        i = j = np.zeros(0, dtype=int)
    n = len(idx)
    # node n is the pad: linked to every candidate whose gap to the pad surface is within the tolerance
    grounded = np.flatnonzero(q[:, 2] - s - pad_z <= HEAP_LINK_GAP * s)
    rows = np.concatenate([i, grounded])
    cols = np.concatenate([j, np.full(grounded.size, n)])
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n + 1, n + 1))
    _, label = connected_components(graph, directed=False)
    out[idx] = label[:n] == label[n]
    return out


# ------------------------------------------------------------------- formula
def aor_formula(heap_height_m: float, pad_diameter_m: float) -> float:
    """Angle of repose (deg) by the paper's Eq. 1: ``atan(H / (d / 2))``."""
    if not (np.isfinite(pad_diameter_m) and pad_diameter_m > 0.0):
        raise ParameterError(f"pad_diameter_m must be positive, got {pad_diameter_m!r}")
    if not (np.isfinite(heap_height_m) and heap_height_m >= 0.0):
        raise ParameterError(f"heap_height_m must be >= 0, got {heap_height_m!r}")
    return math.degrees(math.atan(heap_height_m / (0.5 * pad_diameter_m)))


def surface_height(points_xy, positions, radii, mask=None, *, chunk: int = 512) -> np.ndarray:
    """Top of the highest masked sphere above each point: [M] absolute z, -inf if none.

    A sphere (c, r) covers the vertical line through (x, y) if its horizontal
    distance s < r there; its top on that line is c_z + sqrt(r^2 - s^2).
    """
    p, r, m = _arrays(positions, radii, mask)
    p, r = p[m], r[m]
    q = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    out = np.full(len(q), -np.inf)
    for k in range(0, len(q), chunk):
        d2 = (q[k : k + chunk, None, 0] - p[None, :, 0]) ** 2 + (q[k : k + chunk, None, 1] - p[None, :, 1]) ** 2
        cap2 = r[None] ** 2 - d2
        top = np.where(cap2 > 0.0, p[None, :, 2] + np.sqrt(np.maximum(cap2, 0.0)), -np.inf)
        if top.shape[1]:
            out[k : k + chunk] = top.max(axis=1)
    return out


def heap_height(
    positions,
    radii,
    on_pad,
    *,
    pad_z: float = 0.0,
    center_radius_m: float | None = None,
    n_sectors: int = 16,
) -> float:
    """Heap height H (m) above the pad surface, robust to a single perched particle.

    Choice: the surface height map (top of the highest sphere above each point,
    :func:`surface_height`) is sampled on a polar grid (the axis and 4 rings)
    inside a central disc of radius ``center_radius_m`` (default: one median
    particle diameter) split into ``n_sectors`` azimuthal sectors; H is the
    **median over sectors of the per-sector maximum**, minus ``pad_z``. Every
    sector contains the axis point, so on a cone this is exactly the top of the
    sphere over the axis; a particle perched more than about its radius off the
    axis raises only the sectors it covers (under half of them) and is voted
    out by the median. A particle covering the axis itself counts: it is the
    top of the heap.
    """
    p, r, m = _arrays(positions, radii, on_pad)
    if not np.any(m):
        return 0.0
    if int(n_sectors) != n_sectors or n_sectors < 1:
        raise ParameterError(f"n_sectors must be a positive integer, got {n_sectors!r}")
    if center_radius_m is None:
        center_radius_m = 2.0 * float(np.median(r[m]))
    if not (center_radius_m > 0.0):
        raise ParameterError(f"center_radius_m must be positive, got {center_radius_m!r}")
    # samples per sector: 5 radii (the axis point included, so an apex sphere is
    # read at its very top) x 4 azimuths
    n_ring, n_az = 5, 4
    rho = center_radius_m * np.arange(n_ring) / (n_ring - 1)
    phi = 2.0 * math.pi * (np.arange(n_sectors * n_az) + 0.5) / (n_sectors * n_az)
    rr, pp = np.meshgrid(rho, phi, indexing="ij")  # [ring, az]
    xy = np.stack([rr * np.cos(pp), rr * np.sin(pp)], axis=-1).reshape(-1, 2)
    h = surface_height(xy, p, r, m).reshape(n_ring, n_sectors, n_az)
    sector_max = np.max(h, axis=(0, 2))
    sector_max = np.where(np.isfinite(sector_max), sector_max, pad_z)  # no sphere: bare pad
    return float(max(np.median(sector_max) - pad_z, 0.0))


# ------------------------------------------------------------------- profile
def radial_profile(
    positions, radii, on_pad, pad_radius: float, n_bins: int = 30, *, pad_z: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Surface height h(r) of the heap above the pad, max over azimuth.

    Bins split [0, pad_radius] evenly; ``h[b]`` is the top of the highest sphere
    over the circle of radius ``r[b]`` (the bin centre): a sphere at horizontal
    distance rho from the axis reaches ``z + sqrt(r^2 - (rho - r_b)^2)`` there
    when ``|rho - r_b| < r``. Bins no sphere reaches read 0 (bare pad).

    Returns bin centres r [n_bins] (m) and h [n_bins] (m above the pad).
    """
    p, r, m = _arrays(positions, radii, on_pad)
    if not (np.isfinite(pad_radius) and pad_radius > 0.0):
        raise ParameterError(f"pad_radius must be positive, got {pad_radius!r}")
    if int(n_bins) != n_bins or n_bins < 1:
        raise ParameterError(f"n_bins must be a positive integer, got {n_bins!r}")
    edges = np.linspace(0.0, pad_radius, int(n_bins) + 1)
    rb = 0.5 * (edges[1:] + edges[:-1])
    p, r = p[m], r[m]
    if len(p) == 0:
        return rb, np.zeros_like(rb)
    rho = np.hypot(p[:, 0], p[:, 1])
    cap2 = r[:, None] ** 2 - (rho[:, None] - rb[None]) ** 2  # [N, bins]
    top = np.where(cap2 > 0.0, p[:, 2:3] + np.sqrt(np.maximum(cap2, 0.0)), -np.inf)
    h = np.max(top, axis=0) - pad_z
    return rb, np.where(np.isfinite(h), np.maximum(h, 0.0), 0.0)


def heap_bulk_density(masses, on_pad, profile_r_m, profile_h_m, pad_radius: float) -> tuple[float, float]:
    """Bulk density = mass on the pad / volume under the surface of revolution h(r).

    The volume is the midpoint sum over the profile's annuli,
    ``V = sum_b h_b * pi (e_{b+1}^2 - e_b^2)`` with even bin edges e over
    [0, pad_radius] (as :func:`radial_profile` makes them). h(r) is the envelope
    (max over azimuth), so V slightly overestimates a rough heap's volume and the
    density is a slight underestimate. Returns (density kg/m^3, volume m^3);
    density is NaN for an empty pad.
    """
    mass = float(np.sum(np.asarray(masses, dtype=float)[np.asarray(on_pad, dtype=bool)]))
    h = np.asarray(profile_h_m, dtype=float)
    if np.asarray(profile_r_m).shape != h.shape:
        raise ParameterError("profile_r_m and profile_h_m must have the same shape")
    edges = np.linspace(0.0, pad_radius, h.size + 1)
    volume = float(np.sum(h * math.pi * (edges[1:] ** 2 - edges[:-1] ** 2)))
    density = mass / volume if volume > 0.0 else float("nan")
    return float(density), volume


# ---------------------------------------------------------------- silhouette
class ImageFrame(NamedTuple):
    """Pixel <-> metre mapping of a side image.

    Column j has its centre at ``s = s_min + (j + 0.5) pixel_m`` along the image's
    horizontal axis ``(cos(azimuth), sin(azimuth), 0)``; row i (row 0 at the top,
    as in a camera image) has its centre at ``z = z_max - (i + 0.5) pixel_m``.
    """

    azimuth_rad: float
    pixel_m: float
    s_min: float
    z_max: float
    n_rows: int
    n_cols: int

    def col_to_s(self, j):
        return self.s_min + (np.asarray(j) + 0.5) * self.pixel_m

    def row_to_z(self, i):
        return self.z_max - (np.asarray(i) + 0.5) * self.pixel_m

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(s_min, s_max, z_min, z_max) for ``imshow(extent=...)``."""
        return (
            self.s_min,
            self.s_min + self.n_cols * self.pixel_m,
            self.z_max - self.n_rows * self.pixel_m,
            self.z_max,
        )


def silhouette(
    positions, radii, on_pad, azimuth_rad: float, pixel_m: float, extent=None
) -> tuple[np.ndarray, ImageFrame]:
    """Binary orthographic side image of the on-pad spheres.

    The camera looks horizontally along ``(-sin(az), cos(az), 0)``; a sphere
    projects to a disc of its radius centred at ``(s, z)`` with
    ``s = x cos(az) + y sin(az)``. A pixel is set when its centre lies inside a
    disc (rasterised per column as vertical chords, exact at pixel centres).

    Args:
      extent: (s_min, s_max, z_min, z_max) in metres; default: the spheres'
        bounding box plus two pixels.

    Returns:
      image [rows, cols] bool (row 0 at the top) and its :class:`ImageFrame`.
    """
    p, r, m = _arrays(positions, radii, on_pad)
    if not (np.isfinite(pixel_m) and pixel_m > 0.0):
        raise ParameterError(f"pixel_m must be positive, got {pixel_m!r}")
    p, r = p[m], r[m]
    s_c = p[:, 0] * math.cos(azimuth_rad) + p[:, 1] * math.sin(azimuth_rad)
    z_c = p[:, 2]
    if extent is None:
        if len(p) == 0:
            raise ParameterError("extent must be given when no particle is on the pad")
        pad = 2.0 * pixel_m
        extent = (
            float(np.min(s_c - r)) - pad,
            float(np.max(s_c + r)) + pad,
            float(np.min(z_c - r)) - pad,
            float(np.max(z_c + r)) + pad,
        )
    s_min, s_max, z_min, z_max = (float(v) for v in extent)
    if not (s_max > s_min and z_max > z_min):
        raise ParameterError(f"extent must be (s_min < s_max, z_min < z_max), got {extent!r}")
    n_cols = int(math.ceil((s_max - s_min) / pixel_m))
    n_rows = int(math.ceil((z_max - z_min) / pixel_m))
    if n_cols * n_rows > 50_000_000:
        raise ParameterError(f"pixel_m={pixel_m!r} gives a {n_rows} x {n_cols} image; too large")
    frame = ImageFrame(float(azimuth_rad), float(pixel_m), s_min, z_max, n_rows, n_cols)

    # columns whose centre lies within each disc's horizontal span
    j0 = np.maximum(np.ceil((s_c - r - s_min) / pixel_m - 0.5).astype(int), 0)
    j1 = np.minimum(np.floor((s_c + r - s_min) / pixel_m - 0.5).astype(int), n_cols - 1)
    count = np.maximum(j1 - j0 + 1, 0)
    sphere = np.repeat(np.arange(len(p)), count)
    start = np.repeat(j0, count)
    cols = start + (np.arange(sphere.size) - np.repeat(np.cumsum(count) - count, count))
    ds = frame.col_to_s(cols) - s_c[sphere]
    half = np.sqrt(np.maximum(r[sphere] ** 2 - ds**2, 0.0))
    # rows whose centre lies within the chord [z - half, z + half]
    i0 = np.maximum(np.ceil((z_max - z_c[sphere] - half) / pixel_m - 0.5).astype(int), 0)
    i1 = np.minimum(np.floor((z_max - z_c[sphere] + half) / pixel_m - 0.5).astype(int), n_rows - 1)
    keep = i1 >= i0
    diff = np.zeros((n_rows + 1, n_cols), dtype=np.int32)
    np.add.at(diff, (i0[keep], cols[keep]), 1)
    np.add.at(diff, (i1[keep] + 1, cols[keep]), -1)
    image = np.cumsum(diff[:-1], axis=0) > 0
    return image, frame


def _top_edge(image: np.ndarray, frame: ImageFrame) -> tuple[np.ndarray, np.ndarray]:
    """(s, z) of the upper boundary of each non-empty column (z at the pixel's top edge)."""
    filled = image.any(axis=0)
    first = np.argmax(image, axis=0)
    cols = np.nonzero(filled)[0]
    # the boundary lies between the first set pixel centre and the empty one above
    return frame.col_to_s(cols), frame.row_to_z(first[cols]) + 0.5 * frame.pixel_m


def aor_image(
    positions,
    radii,
    on_pad,
    pad_radius: float,
    n_azimuths: int = 8,
    window: tuple[float, float] = (0.2, 0.8),
    *,
    pad_z: float = 0.0,
    pixel_m: float | None = None,
    heap_height_m: float | None = None,
    min_points: int = 5,
) -> dict:
    """Angle of repose from side silhouettes: the analogue of the ImageJ Angle Tool.

    For each of ``n_azimuths`` view directions evenly spread over [0, pi) (a
    view from the opposite side is the mirror image), the silhouette's upper
    boundary (top edge per column) is split at the apex (median s of the columns
    within half a median radius of the highest point) into a left and a right
    flank. On each flank, a straight line ``z = a + b s`` is fitted by least
    squares to the boundary points whose height above the pad lies within
    ``window`` times the heap height (default 20 % to 80 %: above the foot at
    the pad rim and below the rounded top). Flank angle = atan(|b|).

    Args:
      pixel_m: default one fifth of the median on-pad radius.
      heap_height_m: default :func:`heap_height`.
      min_points: a flank with fewer boundary points in the window gives NaN.

    Returns dict: ``mean_deg``, ``std_deg`` (sample std, ddof=1, over the valid
    flanks), ``angles_deg`` [2 n_azimuths] (left, right per azimuth), ``n_valid``,
    ``lines`` (per flank: azimuth_rad, side, slope, intercept_m, s_from_m,
    s_to_m, angle_deg; the line is z = intercept + slope * s in absolute z),
    ``window_z_m`` (absolute z bounds), ``heap_height_m``, ``pixel_m``.
    """
    p, r, m = _arrays(positions, radii, on_pad)
    if int(n_azimuths) != n_azimuths or n_azimuths < 1:
        raise ParameterError(f"n_azimuths must be a positive integer, got {n_azimuths!r}")
    lo, hi = (float(w) for w in window)
    if not (0.0 <= lo < hi <= 1.0):
        raise ParameterError(f"window must satisfy 0 <= lo < hi <= 1, got {window!r}")
    nan_result = {
        "mean_deg": float("nan"),
        "std_deg": float("nan"),
        "angles_deg": [float("nan")] * (2 * int(n_azimuths)),
        "n_valid": 0,
        "lines": [],
        "window_z_m": [float("nan"), float("nan")],
        "heap_height_m": 0.0,
        "pixel_m": float("nan"),
    }
    if not np.any(m):
        return nan_result
    r_med = float(np.median(r[m]))
    if pixel_m is None:
        pixel_m = r_med / 5.0
    if heap_height_m is None:
        heap_height_m = heap_height(p, r, m, pad_z=pad_z)
    z_lo, z_hi = pad_z + lo * heap_height_m, pad_z + hi * heap_height_m
    # one frame for all azimuths: the pad plus overhanging particles, up to the highest sphere
    r_max = float(np.max(r[m]))
    reach = pad_radius + 2.0 * r_max + 2.0 * pixel_m
    extent = (-reach, reach, pad_z - 2.0 * r_max, float(np.max(p[m, 2] + r[m])) + 2.0 * pixel_m)

    angles, lines = [], []
    for k in range(int(n_azimuths)):
        az = math.pi * k / n_azimuths
        image, frame = silhouette(p, r, m, az, pixel_m, extent)
        s, z = _top_edge(image, frame)
        apex = float(np.median(s[z >= z.max() - 0.5 * r_med])) if len(s) else 0.0
        in_window = (z >= z_lo) & (z <= z_hi)
        for side, sel in (("left", in_window & (s < apex)), ("right", in_window & (s > apex))):
            if np.count_nonzero(sel) < min_points:
                angles.append(float("nan"))
                continue
            slope, intercept = np.polyfit(s[sel], z[sel], 1)
            angle = math.degrees(math.atan(abs(slope)))
            angles.append(angle)
            lines.append(
                {
                    "azimuth_rad": float(az),
                    "side": side,
                    "slope": float(slope),
                    "intercept_m": float(intercept),
                    "s_from_m": float(s[sel].min()),
                    "s_to_m": float(s[sel].max()),
                    "angle_deg": float(angle),
                }
            )
    a = np.asarray(angles)
    valid = a[np.isfinite(a)]
    return {
        "mean_deg": float(valid.mean()) if valid.size else float("nan"),
        "std_deg": float(valid.std(ddof=1)) if valid.size > 1 else float("nan"),
        "angles_deg": [float(v) for v in a],
        "n_valid": int(valid.size),
        "lines": lines,
        "window_z_m": [float(z_lo), float(z_hi)],
        "heap_height_m": float(heap_height_m),
        "pixel_m": float(pixel_m),
    }


# --------------------------------------------------------------------- rest
def at_rest(
    velocities,
    angular_velocities,
    masses,
    radii,
    active,
    threshold: float = 1e-4,
    *,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> tuple[bool, float]:
    """Whether the heap has come to rest.

    Kinetic energy per particle ``E_i = m v^2 / 2 + I w^2 / 2`` with the solid
    sphere's ``I = 2/5 m r^2``. Criterion: ``mean(E) / mean(m g d) < threshold``
    over active particles, i.e. the mean kinetic energy relative to the energy
    needed to lift a particle by one diameter d = 2r (default 1e-4: a particle
    with that energy would rise by 1e-4 d). Returns (at rest, the ratio); an
    empty selection is at rest with ratio 0.
    """
    v = np.asarray(velocities, dtype=float)
    w = np.zeros_like(v) if angular_velocities is None else np.asarray(angular_velocities, dtype=float)
    mass = np.asarray(masses, dtype=float)
    r = np.asarray(radii, dtype=float)
    a = np.asarray(active, dtype=bool)
    n = mass.shape[0]
    expected = (("velocities", v, (n, 3)), ("angular_velocities", w, (n, 3)), ("radii", r, (n,)), ("active", a, (n,)))
    for name, arr, shape in expected:
        if arr.shape != shape:
            raise ParameterError(f"{name} must have shape {shape}, got {arr.shape}")
    if not (threshold > 0.0):
        raise ParameterError(f"threshold must be positive, got {threshold!r}")
    if not np.any(a):
        return True, 0.0
    m, r, v, w = mass[a], r[a], v[a], w[a]
    inertia = 0.4 * m * r * r
    ke = 0.5 * m * np.sum(v * v, axis=1) + 0.5 * inertia * np.sum(w * w, axis=1)
    ratio = float(np.mean(ke) / np.mean(m * gravity_m_s2 * 2.0 * r))
    return bool(ratio < threshold), ratio


# ------------------------------------------------------------------ summary
def heap_metrics(
    positions,
    radii,
    masses,
    active,
    geometry: FunnelGeometry,
    *,
    n_bins: int = 30,
    n_azimuths: int = 8,
    window: tuple[float, float] = (0.2, 0.8),
    pixel_m: float | None = None,
) -> dict:
    """All heap measurements in one JSON-serialisable dict.

    Keys: ``aor_formula_deg``, ``aor_image_deg``, ``aor_image_std_deg``,
    ``aor_image_flanks_deg``, ``aor_image_lines``, ``heap_height_m``,
    ``bulk_density_kg_m3``, ``heap_volume_m3``, ``n_on_pad``, ``n_active``,
    ``mass_on_pad_kg``, ``profile_r_m``, ``profile_h_m``, ``pad_diameter_m``,
    ``window``, ``pixel_m``.
    """
    p, r, a = _arrays(positions, radii, active)
    mass = np.asarray(masses, dtype=float)
    if mass.shape != r.shape:
        raise ParameterError(f"masses must have shape {r.shape}, got {mass.shape}")
    on = on_pad_mask(p, r, a, geometry)
    pad_z, pad_r = geometry.pad_z_m, geometry.pad_radius_m
    height = heap_height(p, r, on, pad_z=pad_z)
    prof_r, prof_h = radial_profile(p, r, on, pad_r, n_bins, pad_z=pad_z)
    density, volume = heap_bulk_density(mass, on, prof_r, prof_h, pad_r)
    img = aor_image(p, r, on, pad_r, n_azimuths, window, pad_z=pad_z, pixel_m=pixel_m, heap_height_m=height)
    return {
        "aor_formula_deg": aor_formula(height, geometry.pad_diameter_m),
        "aor_image_deg": img["mean_deg"],
        "aor_image_std_deg": img["std_deg"],
        "aor_image_flanks_deg": img["angles_deg"],
        "aor_image_lines": img["lines"],
        "heap_height_m": float(height),
        "bulk_density_kg_m3": float(density),
        "heap_volume_m3": float(volume),
        "n_on_pad": int(np.count_nonzero(on)),
        "n_active": int(np.count_nonzero(a)),
        "mass_on_pad_kg": float(np.sum(mass[on])),
        "profile_r_m": [float(v) for v in prof_r],
        "profile_h_m": [float(v) for v in prof_h],
        "pad_diameter_m": float(geometry.pad_diameter_m),
        "window": [float(window[0]), float(window[1])],
        "pixel_m": img["pixel_m"],
    }


# ----------------------------------------------------------- synthetic heap
def synthetic_cone(
    angle_deg: float,
    base_radius_m: float,
    particle_radius_m: float,
    seed: int = 0,
    *,
    pad_z: float = 0.0,
    interior: bool = True,
    surface_tries_per_site: float = 20.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Equal spheres packed in a cone of known angle standing on the pad.

    The cone has apex height ``H = base_radius tan(angle)`` above ``pad_z``.
    Every sphere lies inside it, and a random surface layer of spheres is
    *tangent to the cone from inside*, so the envelope of the particles is the
    cone surface (up to gaps between surface spheres), as on a real heap:

    * one sphere on the axis touching the cone: its top is at
      ``H - r (1 / cos(angle) - 1)``, so the formula reads a slightly smaller
      angle (by < 0.4 deg for r / base_radius <= 0.04 at 30-40 deg);
    * surface spheres by random sequential addition on the offset cone
      (centres at normal distance r inside the cone, centre height >= pad_z + r);
    * if ``interior``, an FCC lattice (random offset and rotation) of touching
      spheres fills the rest, minus lattice sites that would overlap the
      surface layer.

    Measured on this heap (4 seeds, 25-45 deg, base radius 75 mm), the image
    method reads low by about 0.25 / 0.5 / 0.9 deg for r = 2 / 3 / 4 mm: side
    silhouettes of a rough cone sag slightly more near the apex, where fewer
    surface spheres lie close to the image plane. Keep r / base_radius <= 0.035
    for a +-1 deg check.

    Returns positions [N,3] (m) and radii [N] (all ``particle_radius_m``).
    """
    if not (0.0 < angle_deg < 90.0):
        raise ParameterError(f"angle_deg must be in (0, 90), got {angle_deg!r}")
    r = float(particle_radius_m)
    big = float(base_radius_m)
    if not (r > 0.0):
        raise ParameterError(f"particle_radius_m must be positive, got {particle_radius_m!r}")
    if not (big > 4.0 * r):
        raise ParameterError(f"base_radius_m={base_radius_m!r} must exceed 4 particle radii ({4 * r:g} m)")
    th = math.radians(angle_deg)
    tan_t, cos_t = math.tan(th), math.cos(th)
    height = big * tan_t
    z_apex_c = pad_z + height - r / cos_t  # centre of the sphere touching the cone on the axis
    rho_max = (z_apex_c - (pad_z + r)) / tan_t
    if rho_max <= 0.0:
        raise ParameterError("cone too flat or too small for one layer of particles")
    rng = np.random.default_rng(seed)

    def offset_z(rho):
        return z_apex_c - rho * tan_t

    lower = np.array([-big, -big, pad_z])
    upper = np.array([big, big, pad_z + height])
    n_cap = int(4.0 * math.pi * big * big * height / (4.0 / 3.0 * math.pi * r**3)) + 16
    grid = _SphereGrid(lower, upper, 2.0 * r * 1.0001, n_cap)
    placed = [np.array([0.0, 0.0, z_apex_c])]
    grid.insert(0, placed[0], r)

    # random sequential addition on the offset cone; uniform in area (dA ~ rho d rho)
    area = math.pi * rho_max**2 / cos_t
    n_try = int(surface_tries_per_site * area / (math.pi * r * r))
    batch = 256
    for start in range(0, n_try, batch):
        b = min(batch, n_try - start)
        rho = rho_max * np.sqrt(rng.random(b))
        phi = 2.0 * math.pi * rng.random(b)
        q = np.stack([rho * np.cos(phi), rho * np.sin(phi), offset_z(rho)], axis=1)
        free = grid.free(q, np.full(b, r), 0.0)
        for c in q[free]:
            # candidates of one batch may overlap each other: re-check one by one
            if grid.free(c[None], np.array([r]), 0.0)[0]:
                grid.insert(len(placed), c, r)
                placed.append(c)

    if interior:
        a = 2.0 * math.sqrt(2.0) * r * 1.0001  # FCC cubic cell of touching spheres
        basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]]) * a
        n_cell = int(math.ceil(2.0 * big / a)) + 2
        idx = np.arange(-n_cell, n_cell + 1)
        cx, cy, cz = np.meshgrid(idx, idx, np.arange(0, int(math.ceil(height / a)) + 2), indexing="ij")
        cells = np.stack([cx, cy, cz], -1).reshape(-1, 1, 3) * a
        lat = (cells + basis[None]).reshape(-1, 3) + rng.random(3) * a
        psi = 2.0 * math.pi * rng.random()
        rot = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
        lat = lat @ rot.T
        lat[:, 2] += pad_z + r - lat[:, 2].min()  # bottom layer rests on the pad
        rho = np.hypot(lat[:, 0], lat[:, 1])
        inside = (lat[:, 2] >= pad_z + r) & (lat[:, 2] <= offset_z(rho))
        lat = lat[inside]
        free = grid.free(lat, np.full(len(lat), r), 0.0)
        placed.extend(lat[free])
    positions = np.asarray(placed)
    return positions, np.full(len(positions), r)
