"""Sphere / triangle-mesh contact geometry (no forces).

Contract
--------
* A :class:`TriangleMesh` is static host-side geometry in metres: ``vertices``
  [V,3] float64, ``faces`` [F,3] int32, unique undirected ``edges`` [E,2] int32
  and ``face_edges`` [F,3] int32 (the edges (v0,v1), (v1,v2), (v2,v0) of each
  face). Meshes are two-sided and need not be watertight (e.g. a funnel shell).
* :meth:`TriangleMesh.device_arrays` gives :class:`MeshArrays` for use in jit.
* :func:`mesh_candidates` (run when the neighbour list is rebuilt) picks for each
  sphere up to M triangles closer than ``radius + reach``, nearest first, padded
  with F ("no triangle"): ``idx`` [N,M] int32, plus an ``overflow`` flag.
* :func:`mesh_contacts` (run every step) returns :class:`MeshContacts` [N,M]
  (or [N,K] with ``slots=K``: only the first K candidates within range):
  ``distance`` from the sphere centre to the closest point of the triangle,
  ``normal`` the unit vector from that point towards the centre (wall -> sphere,
  valid from either side of a face), ``point`` the closest point, a global
  ``feature_id`` (face f -> f, edge e -> F + e, vertex v -> F + E + v; -1 where
  not valid) and ``valid``. The overlap ``radius - distance`` and the forces are
  left to the engine. Values of invalid slots are finite but meaningless.

Everything is pure JAX: jit/vmap-able, computed in the dtype of ``positions``,
and differentiable in ``positions`` with finite gradients everywhere (including
a centre exactly on the mesh and padded slots).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..safe_math import safe_divide, safe_norm, safe_unit, vdot
from . import face_grid

# Local feature codes returned by closest_point_on_triangle.
FACE, EDGE_AB, EDGE_BC, EDGE_CA, VERTEX_A, VERTEX_B, VERTEX_C = range(7)


class MeshError(ValueError):
    """A mesh file or array cannot be used as a wall."""


class MeshArrays(NamedTuple):
    """Device copy of a mesh. ``n_edges`` (E) only offsets global feature ids;
    it is a python int, or a traced scalar when MeshArrays is a jit argument."""

    triangles: jax.Array  # [F,3,3] vertex coordinates of each face
    face_edge_ids: jax.Array  # [F,3] int32 index into edges of (v0,v1),(v1,v2),(v2,v0)
    face_vertex_ids: jax.Array  # [F,3] int32 vertex index of v0, v1, v2
    n_edges: int
    grid: face_grid.FaceGrid | None = None  # faces per cell for mesh_candidates (None: test every face)


class MeshContacts(NamedTuple):
    distance: jax.Array  # [N,M] centre -> closest point
    normal: jax.Array  # [N,M,3] unit, closest point -> centre
    point: jax.Array  # [N,M,3] closest point on the triangle
    feature_id: jax.Array  # [N,M] int32 global feature id, -1 where not valid
    valid: jax.Array  # [N,M] bool
    slot: jax.Array  # [N,M] int32 candidate slot of each entry (M entries: 0 ... M-1; K entries: see mesh_contacts)
    in_range: jax.Array  # [N] int32 candidate triangles within radius + margin (more than K: an overflow)


@dataclasses.dataclass(frozen=True, eq=False)
class TriangleMesh:
    vertices: np.ndarray  # [V,3] float64, metres
    faces: np.ndarray  # [F,3] int32
    edges: np.ndarray  # [E,2] int32, unique undirected, sorted pairs
    face_edges: np.ndarray  # [F,3] int32
    name: str = "mesh"

    @classmethod
    def from_arrays(cls, vertices, faces, name: str = "mesh", require_watertight: bool = False) -> TriangleMesh:
        """Validate vertex/face arrays and build the edge tables (no merging)."""
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        if len(f) == 0:
            raise MeshError(f"mesh '{name}' has no faces")
        if not np.all(np.isfinite(v)):
            raise MeshError(f"mesh '{name}' has NaN or infinite vertex coordinates")
        if f.min() < 0 or f.max() >= len(v):
            raise MeshError(f"mesh '{name}' has face indices outside [0, {len(v)})")
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
        scale = np.ptp(v, axis=0).max() if len(v) else 0.0
        bad = np.flatnonzero(area <= 1e-12 * scale**2)
        if len(bad):
            raise MeshError(f"mesh '{name}' has {len(bad)} degenerate (zero-area) faces, e.g. face {bad[:5].tolist()}")
        pairs = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]], axis=-1).reshape(-1, 2)
        edges, inverse, counts = np.unique(pairs, axis=0, return_inverse=True, return_counts=True)
        if require_watertight and np.any(counts != 2):
            n_open = int(np.sum(counts != 2))
            raise MeshError(f"mesh '{name}' is not watertight: {n_open} edges are not shared by exactly two faces")
        return cls(v, f.astype(np.int32), edges.astype(np.int32), inverse.reshape(-1, 3).astype(np.int32), name)

    @classmethod
    def from_trimesh(cls, mesh, name: str = "mesh", require_watertight: bool = False) -> TriangleMesh:
        """From a ``trimesh.Trimesh`` (or Scene); duplicate vertices are merged so
        that neighbouring faces share edges and vertices."""
        import trimesh

        if isinstance(mesh, trimesh.Scene):  # e.g. an OBJ with several objects
            geoms = [g for g in mesh.dump() if isinstance(g, trimesh.Trimesh)]
            mesh = trimesh.util.concatenate(geoms) if geoms else None
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:  # also point clouds, paths
            raise MeshError(f"mesh '{name}' has no faces")
        v = np.asarray(mesh.vertices, np.float64).reshape(-1, 3)
        f = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
        if not np.all(np.isfinite(v)):  # check before merging: merging would hide NaNs
            raise MeshError(f"mesh '{name}' has NaN or infinite vertex coordinates")
        merged = trimesh.Trimesh(v, f, process=False)
        merged.merge_vertices(merge_tex=True, merge_norm=True)
        return cls.from_arrays(merged.vertices, merged.faces, name, require_watertight)

    @classmethod
    def load(cls, path, scale: float = 1.0, name: str | None = None, require_watertight: bool = False) -> TriangleMesh:
        """Load an STL/OBJ/... file with trimesh; ``scale`` multiplies coordinates
        (1e-3 for a file in millimetres)."""
        import trimesh

        path = os.fspath(path)
        name = name or os.path.splitext(os.path.basename(path))[0]
        if not os.path.isfile(path):
            raise MeshError(f"mesh file not found: {path}")
        if not (np.isfinite(scale) and scale > 0):
            raise MeshError(f"scale must be a positive number, got {scale} for mesh file {path}")
        try:
            loaded = trimesh.load(path, process=False)
        except Exception as exc:  # trimesh raises many types for bad files
            raise MeshError(f"trimesh cannot load mesh file {path}: {exc}") from exc
        try:
            mesh = cls.from_trimesh(loaded, name, require_watertight)
        except MeshError as exc:
            raise MeshError(f"{exc} (file {path})") from None
        return dataclasses.replace(mesh, vertices=mesh.vertices * float(scale)) if scale != 1.0 else mesh

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def translated(self, offset) -> TriangleMesh:
        return dataclasses.replace(self, vertices=self.vertices + np.asarray(offset, np.float64).reshape(3))

    def triangles(self) -> np.ndarray:
        return self.vertices[self.faces]

    def device_arrays(self, dtype=jnp.float32, search_cutoff: float | None = None) -> MeshArrays:
        """Device copy; ``search_cutoff`` (the largest radius + reach :func:`mesh_candidates` will be
        asked for) adds a grid of the faces near each cell (:mod:`jaxdem.walls.face_grid`) where it
        pays, so that the candidates are searched among a cell's faces instead of all of them."""
        built = None if search_cutoff is None else face_grid.build(self.triangles(), search_cutoff)
        return MeshArrays(
            jnp.asarray(self.triangles(), dtype),
            jnp.asarray(self.face_edges, jnp.int32),
            jnp.asarray(self.faces, jnp.int32),
            self.n_edges,
            None if built is None else face_grid.device_grid(built, dtype),
        )


def _segment_point(p, a, b):
    """Closest point to p on segment ab (a itself if a == b)."""
    ab = b - a
    t = jnp.clip(safe_divide(vdot(p - a, ab), vdot(ab, ab)), 0.0, 1.0)
    return a + t * ab


def closest_point_on_triangle(p, a, b, c):
    """Closest point q to p [3] on triangle abc and its feature code (int32):
    0 face interior, 1/2/3 edge ab/bc/ca, 4/5/6 vertex a/b/c.

    Ericson, Real-Time Collision Detection, 5.1.5: Voronoi-region tests in the
    same order as the book, evaluated branch-free (``jnp.select`` takes the first
    true region). Edge points are clamped segment projections, the interior
    point is the projection onto the plane. A degenerate (zero-area) triangle uses the
    nearest of its three edges, so no division by zero ever happens."""
    ab, ac = b - a, c - a
    d1, d2 = vdot(ab, p - a), vdot(ac, p - a)
    d3, d4 = vdot(ab, p - b), vdot(ac, p - b)
    d5, d6 = vdot(ab, p - c), vdot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2  # barycentrics * denom
    code = jnp.select(
        [
            (d1 <= 0) & (d2 <= 0),
            (d3 >= 0) & (d4 <= d3),
            (vc <= 0) & (d1 >= 0) & (d3 <= 0),
            (d6 >= 0) & (d5 <= d6),
            (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
        ],
        [jnp.int32(k) for k in (VERTEX_A, VERTEX_B, EDGE_AB, VERTEX_C, EDGE_CA, EDGE_BC)],
        jnp.int32(FACE),
    )
    q_ab, q_bc, q_ca = _segment_point(p, a, b), _segment_point(p, b, c), _segment_point(p, c, a)
    n = jnp.cross(ab, ac)
    n2 = vdot(n, n)  # |ab|^2 |ac|^2 sin^2(angle at a), independent of p (no cancellation)
    eps = jnp.finfo(jnp.result_type(p, a)).eps
    degenerate = n2 <= 16 * eps * vdot(ab, ab) * vdot(ac, ac)
    q_face = p - n * safe_divide(vdot(n, p - a), n2)  # projection onto the plane
    # The point of the region, and for a degenerate triangle the nearest of its three edges (codes
    # 1, 2, 3; the first of equals, as argmin takes it), by selects instead of indexing a stack and an
    # argmin: batched over [rows, candidates] those became a gather and a variadic reduce with int64
    # indices (session 26, the mesh funnel 0.5 s after release, 732 rows x 8 candidates: the contacts
    # took 553 instead of 602 us per call, median of 8 alternating rounds, bit-identical).
    e_ab, e_bc, e_ca = (vdot(x - p, x - p) for x in (q_ab, q_bc, q_ca))
    first = (e_ab <= e_bc) & (e_ab <= e_ca)
    edge = jnp.where(first, EDGE_AB, jnp.where(e_bc <= e_ca, EDGE_BC, EDGE_CA)).astype(jnp.int32)
    code = jnp.where(degenerate, edge, code)
    points = (q_face, q_ab, q_bc, q_ca, a, b, c)  # in the order of the codes
    q = jnp.select([(code == k)[..., None] for k in range(1, 7)], list(points[1:]), q_face)
    return q, code


_closest_all = jax.vmap(closest_point_on_triangle, in_axes=(None, 0, 0, 0))


@functools.partial(jax.jit, static_argnames="capacity")
def mesh_candidates(positions, radii, mesh: MeshArrays, capacity: int, reach):
    """Up to ``capacity`` triangles per sphere whose distance from the centre is
    < radius + reach, nearest first, padded with F. Returns ``(idx [N,M] int32,
    overflow)``; overflow is True if any sphere had more triangles in range.
    Meant for rebuilds. Without ``mesh.grid`` every face is measured (O(N*F));
    with it, the L faces listed in the sphere's cell (O(N*L), exact as long as
    radius + reach stays within the grid's search distance, which the
    simulation sizes on its largest particle; a sphere searching farther sets
    ``overflow``). Spheres are processed in chunks so that memory stays
    O(chunk*F) (or O(chunk*L)) with chunk*F ~ 2^21."""
    positions = jax.lax.stop_gradient(positions)
    tri = mesh.triangles.astype(positions.dtype)
    n_faces = tri.shape[0]

    def one(p, r):
        if mesh.grid is None:
            faces, t = None, tri
        else:
            faces = face_grid.faces_near(mesh.grid, p, n_faces)
            t = tri[jnp.minimum(faces, n_faces - 1)]
        q, _ = _closest_all(p, t[:, 0], t[:, 1], t[:, 2])
        d2 = jnp.sum((q - p) ** 2, axis=-1)
        cutoff = jnp.maximum(r + reach, 0.0)
        inside = d2 < cutoff * cutoff
        if faces is not None:
            inside = inside & (faces < n_faces)
        m = min(capacity, d2.shape[0])  # the faces measured: all F, or a cell's L
        score, at = jax.lax.top_k(jnp.where(inside, -d2, -jnp.inf), m)
        idx = jnp.where(score > -jnp.inf, at if faces is None else faces[at], n_faces)
        idx = jnp.pad(idx, (0, capacity - m), constant_values=n_faces)
        return idx.astype(jnp.int32), jnp.sum(inside) > capacity

    radii = jax.lax.stop_gradient(radii).astype(positions.dtype)
    if mesh.grid is None:
        chunk = max(1, min(positions.shape[0], 2**21 // n_faces))
        idx, over = jax.lax.map(lambda x: one(*x), (positions, radii), batch_size=chunk)
        return idx, jnp.any(over)
    idx, over = _grid_candidates(one, positions, radii, mesh.grid, n_faces, capacity)
    # a search beyond the grid's distance could miss faces: flagged, never answered short, wherever the
    # sphere is (skipped ones included). The lists hold 1 % beyond it; half of that absorbs the rounding
    # of radius + reach.
    beyond = jnp.maximum(radii + reach, 0.0) > 1.005 * mesh.grid.cutoff.astype(positions.dtype)
    return idx, over | jnp.any(beyond)


NEAR_CHUNK = 128  # spheres searched together; a chunk without one near the mesh is skipped


def _grid_candidates(one, positions, radii, grid, n_faces: int, capacity: int):
    """:func:`mesh_candidates` with a face grid: only chunks of spheres whose cells list faces are searched.

    Most spheres of a scene are far from its mesh (a funnel's heap on the pad, the stream below the
    outlet), and their cells list no face, so their answer is known: no candidate. The spheres whose
    cells list faces are put first (a stable partition, so the search order is the spheres' own), the
    search runs in chunks of :data:`NEAR_CHUNK` under a ``lax.cond`` that skips chunks with none of
    them, and the answers go back to the spheres' order. Where the cond runs as a real branch (one
    member, or members one after another: ``batch_mode`` map or unroll) that skips the far spheres'
    closest-point tests; under ``vmap`` both branches run and the answer is the same. Measured on the
    LIGGGHTS cross-check's funnel (96 faces, lists of 13; 1946 spheres, 2-core CPU, one process
    alternating the two): settled in the blocked funnel (730 spheres near faces) 2.61 -> 1.67 ms,
    0.5 s after release (526 near) 2.60 -> 1.48 ms, every sphere far (the heap phase) 0.3 ms; the
    same candidates. Chunks of 64, 256 and 512 were slower (per-chunk overhead, or chunks half
    empty of near spheres)."""
    N = positions.shape[0]
    first_face = jax.vmap(lambda p: face_grid.faces_near(grid, p, n_faces)[0])(positions)
    near = first_face < n_faces
    # a stable partition, near spheres first: sphere i goes to place back[i] (no sort: two running counts)
    n_near = jnp.sum(near, dtype=jnp.int32)
    back = jnp.where(near, jnp.cumsum(near, dtype=jnp.int32) - 1, n_near + jnp.cumsum(~near, dtype=jnp.int32) - 1)
    order = jnp.zeros((N,), jnp.int32).at[back].set(jnp.arange(N, dtype=jnp.int32))
    c = min(NEAR_CHUNK, N)
    n_chunks = -(-N // c)
    pad = n_chunks * c - N
    rows = jnp.pad(order, (0, pad), constant_values=0).reshape(n_chunks, c)
    live = jnp.pad(near[order], (0, pad), constant_values=False).reshape(n_chunks, c)

    def search(chunk):  # a far sphere in a searched chunk finds no face by itself; padding rows repeat sphere 0
        at, _ = chunk
        return jax.vmap(one)(positions[at], radii[at])

    def skip(chunk):
        return jnp.full((c, capacity), n_faces, jnp.int32), jnp.zeros((c,), bool)

    idx, over = jax.lax.map(lambda ch: jax.lax.cond(jnp.any(ch[1]), search, skip, ch), (rows, live))
    return idx.reshape(-1, capacity)[back], jnp.any(over)


def _dedup(fid, ids7, point, real, in_range, tol, n_faces):
    """Valid mask of one sphere's M slots (see :func:`mesh_contacts`)."""
    m = fid.shape[0]
    boundary = fid >= n_faces  # edge or vertex feature
    contains = jnp.any(ids7[None, :, :] == fid[:, None, None], axis=-1) & real[None, :]  # [i, j]
    gap2 = jnp.sum((point[:, None, :] - point[None, :, :]) ** 2, axis=-1)
    elsewhere = gap2 > tol * tol
    # (b) a triangle containing feature i has its closest point elsewhere -> i is
    # not a local minimum of the distance over the surface.
    kept = in_range & ~(boundary & jnp.any(contains & elsewhere, axis=1))
    # (a) same feature (or same point) already kept in a lower slot.
    same = (fid[:, None] == fid[None, :]) | ~elsewhere
    lower = jnp.arange(m)[None, :] < jnp.arange(m)[:, None]
    return kept & ~jnp.any(same & lower & kept[None, :], axis=1)


def first_in_range(in_range, k: int):
    """The first ``k`` true slots of each row of ``in_range`` [N, M], in slot order: ``(slot [N, k]
    int32, used [N, k] bool, count [N] int32)``; ``slot`` is M - 1 where ``used`` is false. Gathers
    only, nothing summed: the values picked with ``slot`` are exactly the slots' own."""
    M = in_range.shape[-1]
    cum = jnp.cumsum(in_range, axis=-1, dtype=jnp.int32)
    count = cum[..., -1]
    j = jnp.arange(k, dtype=jnp.int32)
    # the j-th true slot is preceded by exactly the slots whose running count is <= j
    slot = jnp.sum(cum[..., :, None] <= j, axis=-2, dtype=jnp.int32)
    return jnp.minimum(slot, M - 1), j < count[..., None], count


@functools.partial(jax.jit, static_argnames="slots")
def mesh_contacts(positions, radii, idx, mesh: MeshArrays, margin=0.0, slots: int | None = None) -> MeshContacts:
    """Contact geometry of spheres [N] with their candidate triangles ``idx`` [N,M].

    ``slots`` = K < M: the entries are the first K candidates within ``radius + margin`` (in slot
    order; ``slot`` names each one's candidate slot, ``in_range`` counts them, and a sphere with more
    than K loses the rest: the caller's overflow). The dedup below then compares K entries instead of
    M, and gives the same contacts, because every triangle it consults for an entry in range is in
    range itself: a triangle containing an entry's feature is at most as far from the centre.

    A slot is valid if it holds a triangle (idx < F), distance < radius + margin
    (margin >= 0 lets cohesion act before touching), and it survives the dedup,
    which keeps exactly the local minima of the centre-to-surface distance, one
    contact per touching feature. Within one sphere's slots:

    (a) a contact is dropped if a lower slot with the same ``feature_id`` (or the
        same closest point, within a rounding tolerance) is kept: an edge or
        vertex reported by each of its adjacent faces counts once;
    (b) an edge/vertex contact is dropped if a candidate triangle containing that
        edge/vertex has its own closest point elsewhere (e.g. in its interior, or
        on another edge): then the edge/vertex point is not a local minimum. This
        removes the spurious edge of a concave corner and the extra vertex next to
        an edge contact;
    (c) face-interior contacts are never dropped by (b): a sphere in a concave
        crease keeps one contact on each flank.

    Exact for conforming meshes (no T-junctions) whose triangles containing a
    touched feature are all among the candidates (true unless ``overflow``).
    """
    dtype = positions.dtype
    tri_all = mesh.triangles.astype(dtype)
    n_faces = tri_all.shape[0]
    real = (idx >= 0) & (idx < n_faces)
    face = jnp.clip(idx, 0, n_faces - 1)  # gather a real triangle, mask afterwards
    tri = tri_all[face]  # [N,M,3,3]
    q, local = jax.vmap(_closest_all)(positions, tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
    diff = positions[:, None, :] - q
    distance = safe_norm(diff)
    # Centre exactly on the surface: no direction; fall back to the face normal.
    face_n = safe_unit(jnp.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]))
    normal = jnp.where((distance > 0)[..., None], safe_divide(diff, distance[..., None]), face_n)
    # Global ids of the 7 features of each slot's triangle, in local-code order.
    ids7 = jnp.concatenate(
        [face[..., None], n_faces + mesh.face_edge_ids[face], n_faces + mesh.n_edges + mesh.face_vertex_ids[face]],
        axis=-1,
    ).astype(jnp.int32)
    fid = jnp.take_along_axis(ids7, local[..., None], axis=-1)[..., 0]
    radii = jnp.asarray(radii, dtype)
    in_range = real & (distance < radii[:, None] + margin)
    M = idx.shape[-1]
    slot = jnp.broadcast_to(jnp.arange(M, dtype=jnp.int32), idx.shape)
    count = jnp.sum(in_range, axis=-1, dtype=jnp.int32)
    if slots is not None and slots < M:  # keep the entries in range: the dedup is quadratic in the entries
        first, used, count = first_in_range(in_range, slots)

        def pick(x):
            return jnp.take_along_axis(x, first.reshape(first.shape + (1,) * (x.ndim - 2)), 1)

        distance, normal, q, fid, ids7 = (pick(x) for x in (distance, normal, q, fid, ids7))
        real, in_range, slot = used, used, first
    # "Same point" tolerance: far above rounding of q, far below any real contact spacing.
    eps = jnp.finfo(dtype).eps
    tol = jax.lax.stop_gradient(jnp.sqrt(eps) * radii + 64 * eps * safe_norm(positions))
    valid = jax.vmap(_dedup, in_axes=(0, 0, 0, 0, 0, 0, None))(fid, ids7, q, real, in_range, tol, n_faces)
    return MeshContacts(distance, normal, q, jnp.where(valid, fid, -1), valid, slot, count)


__all__ = [
    "MeshArrays",
    "MeshContacts",
    "MeshError",
    "TriangleMesh",
    "closest_point_on_triangle",
    "first_in_range",
    "mesh_candidates",
    "mesh_contacts",
]
