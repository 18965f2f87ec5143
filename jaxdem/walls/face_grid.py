"""A uniform grid of a mesh's faces, for finding the triangles near a sphere without testing them all.

Contract
--------
* :func:`build` (host side, once per mesh and search distance) covers the mesh's bounding box,
  grown by ``cutoff`` on every side, with cubic cells and lists in each cell every face that
  comes within ``cutoff`` + half the cell's diagonal of the cell's centre. So a face within
  ``cutoff`` of a point is in the list of the point's cell, and a point outside the grid is
  farther than ``cutoff`` from every face. It returns None for meshes of fewer than
  :data:`MIN_FACES` faces and where the lists would be half as long as the mesh or more (a coarse
  mesh, whose long faces cross most cells): testing every face is then about as cheap.
* :class:`FaceGrid` is the device copy; :func:`faces_near` gives a point's list [L] int32
  (padded with F; all F where the point is outside the grid). Jittable, no gradients (an index).

Why: :func:`jaxdem.walls.mesh.mesh_candidates` runs at every neighbour-list rebuild, about every
20 steps of a funnel discharge, and tested every face: 276 ms per rebuild for a 4096-face funnel
STL and 1946 spheres on a 2-core CPU. A bounding-sphere prefilter over all faces saved little,
because picking the faces that pass (``top_k``, ``nonzero``) over [N, F] cost 120-175 ms itself.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

MIN_FACES = 64  # smaller meshes are searched face by face: a gathered list would save next to nothing
MAX_CELLS = 2**20  # cells of a grid; a larger box gets larger cells
MAX_ENTRIES = 2**24  # cells x list length; beyond it the mesh is searched face by face


class FaceGrid(NamedTuple):
    lower: jax.Array  # [3] corner of cell (0, 0, 0), metres
    cell: jax.Array  # [] cell edge, metres
    shape: jax.Array  # [3] int32 cells along x, y, z
    faces: jax.Array  # [cells, L] int32 faces listed in each cell, padded with F
    cutoff: jax.Array  # [] the search distance the lists hold: a search beyond it is flagged, not answered


def build(triangles: np.ndarray, cutoff: float) -> tuple | None:
    """``(lower [3], cell, shape [3], faces [cells, L], cutoff)`` for ``triangles`` [F, 3, 3], or None where
    lists of about the mesh's own length would gain nothing (see the module docstring)."""
    tri = np.asarray(triangles, np.float64)
    n_faces = tri.shape[0]
    if n_faces < MIN_FACES:
        return None
    cutoff = float(cutoff)
    if not (math.isfinite(cutoff) and cutoff > 0):
        raise ValueError(f"the search distance must be positive, got {cutoff}")
    # grown face boxes [F, 3], 1 % wider than asked: a point the device (float32) puts in the
    # neighbouring cell of a boundary still finds its faces
    pad = 1.01 * cutoff
    lo_f, hi_f = tri.min(axis=1) - pad, tri.max(axis=1) + pad
    lower, upper = lo_f.min(axis=0), hi_f.max(axis=0)
    cell = cutoff  # a sphere's own cell and its list span about three search distances
    while True:
        shape = np.maximum(1, np.ceil((upper - lower) / cell)).astype(np.int64)
        if np.prod(shape) <= MAX_CELLS:
            break
        cell *= 1.25
    first = np.clip(np.floor((lo_f - lower) / cell).astype(np.int64), 0, shape - 1)
    last = np.clip(np.floor((hi_f - lower) / cell).astype(np.int64), 0, shape - 1)
    span = last - first + 1  # [F, 3] cells covered along each axis
    per_face = np.prod(span, axis=1)
    if per_face.sum() > 8 * MAX_ENTRIES:  # the boxes alone: too many pairs to test on the host
        return None
    face = np.repeat(np.arange(n_faces), per_face)
    k = np.arange(per_face.sum()) - np.repeat(np.cumsum(per_face) - per_face, per_face)  # index within a face's box
    sy, sz = span[face, 1], span[face, 2]
    ijk = first[face] + np.stack([k // (sy * sz), (k // sz) % sy, k % sz], axis=1)
    # keep a (cell, face) pair only if the face comes within pad + half the cell's diagonal of the cell's
    # centre: every point of the cell is within half the diagonal of it (a long slanted face's box
    # crosses many cells it never comes near)
    keep = np.empty(len(face), bool)
    reach = pad + 0.5 * math.sqrt(3.0) * cell
    for a in range(0, len(face), 2**20):
        b = slice(a, a + 2**20)
        centre = lower + (ijk[b] + 0.5) * cell
        q = trimesh.triangles.closest_point(tri[face[b]], centre)
        keep[b] = np.sum((q - centre) ** 2, axis=-1) < reach * reach
    face, ijk = face[keep], ijk[keep]
    flat = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
    n_cells = int(np.prod(shape))
    counts = np.bincount(flat, minlength=n_cells)
    L = int(counts.max(initial=1))
    if 2 * L > n_faces or n_cells * L > MAX_ENTRIES:
        return None
    order = np.argsort(flat, kind="stable")  # faces in ascending order within each cell
    flat, face = flat[order], face[order]
    slot = np.arange(len(flat)) - np.repeat(np.cumsum(counts) - counts, counts)
    faces = np.full((n_cells, L), n_faces, np.int32)
    faces[flat, slot] = face
    return lower, cell, shape.astype(np.int32), faces, cutoff


def device_grid(built, dtype) -> FaceGrid:
    lower, cell, shape, faces, cutoff = built
    return FaceGrid(
        jnp.asarray(lower, dtype),
        jnp.asarray(cell, dtype),
        jnp.asarray(shape),
        jnp.asarray(faces),
        jnp.asarray(cutoff, dtype),
    )


def faces_near(grid: FaceGrid, p, n_faces: int):
    """[L] int32: the faces listed in the cell of point ``p`` [3] (all ``n_faces`` outside the grid)."""
    ijk = jnp.floor((p - grid.lower.astype(p.dtype)) / grid.cell.astype(p.dtype))
    inside = jnp.all((ijk >= 0) & (ijk < grid.shape), axis=-1)
    ijk = jnp.clip(ijk, 0, grid.shape - 1).astype(jnp.int32)
    flat = (ijk[0] * grid.shape[1] + ijk[1]) * grid.shape[2] + ijk[2]
    return jnp.where(inside, grid.faces[flat], n_faces)


__all__ = ["FaceGrid", "build", "device_grid", "faces_near"]
