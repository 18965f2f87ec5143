"""Sphere / triangle-mesh contact geometry: closest points, dedup, loading, gradients."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402

from jaxdem.walls.mesh import (  # noqa: E402
    MeshError,
    TriangleMesh,
    closest_point_on_triangle,
    mesh_candidates,
    mesh_contacts,
)

# ---------------------------------------------------------------- helpers


def ref_closest(p, a, b, c):
    """Independent float64 reference: plane projection if inside, else nearest edge."""
    n = np.cross(b - a, c - a)
    q0 = p - np.dot(p - a, n) / np.dot(n, n) * n
    bary = [np.dot(np.cross(y - x, q0 - x), n) for x, y in ((b, c), (c, a), (a, b))]
    if min(bary) >= 0:
        return q0
    best = None
    for x, y in ((a, b), (b, c), (c, a)):
        t = np.clip(np.dot(p - x, y - x) / np.dot(y - x, y - x), 0, 1)
        q = x + t * (y - x)
        if best is None or np.linalg.norm(p - q) < np.linalg.norm(p - best):
            best = q
    return best


def ref_mesh_distance(mesh, p):
    return min(np.linalg.norm(p - ref_closest(p, *t)) for t in mesh.triangles())


def run(mesh, pos, radii, capacity=16, reach=0.0, margin=0.0, dtype=jnp.float64):
    # Pad to 128 spheres (extra ones far away) so jit caches are shared between tests.
    pos = np.asarray(pos, float).reshape(-1, 3)
    n = len(pos)
    radii = np.broadcast_to(np.asarray(radii, float), (n,))
    pos = jnp.asarray(np.vstack([pos, np.full((128 - n, 3), 1e3)]), dtype)
    radii = jnp.asarray(np.r_[radii, np.full(128 - n, 0.1)], dtype)
    arrays = mesh.device_arrays(dtype)
    idx, overflow = mesh_candidates(pos, radii, arrays, capacity, reach + margin)
    assert not overflow
    return jax.tree.map(lambda x: x[:n], mesh_contacts(pos, radii, idx, arrays, margin))


def valid_ids(c, n=0):
    return sorted(np.asarray(c.feature_id[n])[np.asarray(c.valid[n])].tolist())


def square():
    v = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    return TriangleMesh.from_arrays(v, [[0, 1, 2], [0, 2, 3]], "square")


def fan(n=6, height=0.0):
    ang = 2 * np.pi * np.arange(n) / n
    v = np.vstack([[0, 0, height], np.c_[np.cos(ang), np.sin(ang), np.zeros(n)]])
    f = [[0, 1 + i, 1 + (i + 1) % n] for i in range(n)]
    return TriangleMesh.from_arrays(v, f, "fan")


def grid(n=4):
    xs = np.linspace(0, 1, n + 1)
    v = np.array([[x, y, 0] for y in xs for x in xs])
    f = []
    for j in range(n):
        for i in range(n):
            k = j * (n + 1) + i
            f += [[k, k + 1, k + n + 2], [k, k + n + 2, k + n + 1]]
    return TriangleMesh.from_arrays(v, f, "grid")


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def transformed(mesh, rot, shift):
    return TriangleMesh.from_arrays(mesh.vertices @ rot.T + shift, mesh.faces, mesh.name)


# ---------------------------------------------------------------- closest point


def test_closest_point_matches_reference_and_hits_all_regions():
    rng = np.random.default_rng(0)
    fn = jax.jit(jax.vmap(closest_point_on_triangle))
    tris = rng.normal(size=(400, 3, 3))
    # Points spread over all 7 Voronoi regions: barycentrics in [-1, 2], off-plane offset.
    w = rng.uniform(-1.0, 2.0, size=(400, 3))
    w[:, 2] = 1 - w[:, 0] - w[:, 1]
    normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    pts = np.einsum("ni,nij->nj", w, tris) + rng.normal(size=(400, 1)) * normal
    q, code = map(np.asarray, fn(*map(jnp.asarray, (pts, tris[:, 0], tris[:, 1], tris[:, 2]))))
    assert set(code.tolist()) == set(range(7))
    s = np.linspace(0, 1, 61)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    for i in range(len(pts)):
        a, b, c = tris[i]
        ref = ref_closest(pts[i], a, b, c)
        # float64, exact formulas on both sides: agreement to rounding (1e-9).
        np.testing.assert_allclose(q[i], ref, atol=1e-9)
        # Brute force: no sampled point of the triangle is closer (1e-12 slack for rounding).
        samples = a + u[keep, None] * (b - a) + v[keep, None] * (c - a)
        assert np.linalg.norm(pts[i] - q[i]) <= np.linalg.norm(pts[i] - samples, axis=1).min() + 1e-12
        # The feature code names where q lies: vertices exactly, edges to rounding.
        if code[i] >= 4:
            np.testing.assert_array_equal(q[i], tris[i, code[i] - 4])
        elif code[i] >= 1:
            x, y = tris[i, code[i] - 1], tris[i, code[i] % 3]
            assert np.linalg.norm(np.cross(y - x, q[i] - x)) < 1e-9 * np.linalg.norm(y - x)


def test_closest_point_degenerate_triangles_are_finite_and_exact():
    # Collinear and single-point triangles: the answer is the nearest segment point (1e-12, exact formulas).
    rng = np.random.default_rng(1)
    for a, b, c in [([0, 0, 0], [1, 0, 0], [2, 0, 0]), ([0, 0, 0], [2, 0, 0], [1, 0, 0]), [[1, 1, 1]] * 3]:
        a, b, c = map(np.asarray, (a, b, c))
        pts = rng.normal(size=(50, 3)) * 2
        qs, codes = jax.jit(jax.vmap(closest_point_on_triangle, (0, None, None, None)))(pts, a * 1.0, b * 1.0, c * 1.0)
        for p, q, code in zip(pts, np.asarray(qs), np.asarray(codes), strict=True):
            ref = min(
                (
                    x + np.clip(np.dot(p - x, y - x) / max(np.dot(y - x, y - x), 1e-300), 0, 1) * (y - x)
                    for x, y in ((a, b), (b, c), (c, a))
                ),
                key=lambda r: np.linalg.norm(p - r),
            )
            assert np.all(np.isfinite(q)) and 0 <= int(code) <= 6
            np.testing.assert_allclose(np.linalg.norm(p - q), np.linalg.norm(p - ref), atol=1e-12)


# ---------------------------------------------------------------- dedup


def test_face_interior_one_contact_both_sides():
    m = square()
    c = run(m, [[0.7, 0.2, 0.3], [0.7, 0.2, -0.3]], 0.5, margin=0.1)
    for n, sign in ((0, 1), (1, -1)):
        assert valid_ids(c, n) == [0]
        k = int(np.argmax(c.valid[n]))
        # 0.3 and (0,0,+-1) are exact in binary floating point up to one rounding: 1e-12.
        assert abs(float(c.distance[n, k]) - 0.3) < 1e-12
        np.testing.assert_allclose(c.normal[n, k], [0, 0, sign], atol=1e-12)
        np.testing.assert_allclose(c.point[n, k], [0.7, 0.2, 0.0], atol=1e-12)


def test_shared_edge_and_shared_vertex_give_one_contact():
    m = square()
    diag = int(np.flatnonzero((m.edges == [0, 2]).all(1))[0])
    c = run(m, [0.5, 0.5, 0.3], 0.5)
    assert valid_ids(c) == [m.n_faces + diag]
    f = fan()
    c = run(f, [[0, 0, 0.3], [0.0, 0.0, -0.2]], 0.4, margin=0.05)
    vertex0 = f.n_faces + f.n_edges + 0
    assert valid_ids(c, 0) == [vertex0] and valid_ids(c, 1) == [vertex0]
    assert abs(float(c.distance[0][np.asarray(c.valid[0])][0]) - 0.3) < 1e-12  # exact data, 1e-12


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dedup_robust_under_rotation_sweep(dtype):
    # A sphere sliding over a rotated, shifted flat grid (path through vertices, along and across
    # edges) must always see exactly one contact at its height: any double or missing contact is
    # a dedup bug. Distance tolerance: 1e-4 (float32 rounding of metre-scale coordinates) / 1e-10.
    rng = np.random.default_rng(2)
    rot, shift = random_rotation(rng), np.array([0.3, -1.2, 2.0])
    m = transformed(grid(4), rot, shift)
    t = np.linspace(0.05, 0.95, 37)
    local = np.concatenate(
        [np.c_[t, t, 0 * t], np.c_[t, np.full_like(t, 0.5), 0 * t], np.c_[np.full_like(t, 0.25), t, 0 * t]]
    )
    height = 0.1
    pos = (local + [0, 0, height]) @ rot.T + shift
    c = run(m, pos, 0.12, capacity=24, margin=0.02, dtype=dtype)
    counts = np.asarray(c.valid).sum(1)
    assert np.all(counts == 1), np.flatnonzero(counts != 1)
    d = np.asarray(c.distance)[np.asarray(c.valid)]
    np.testing.assert_allclose(d, height, atol=1e-4 if dtype == jnp.float32 else 1e-10)
    assert c.distance.dtype == dtype and c.normal.dtype == dtype


def test_convex_ridge_one_edge_contact():
    # Roof: two faces meeting at the ridge x = 0, sloping down to either side.
    v = [[-1, -1, -0.5], [0, -1, 0], [0, 1, 0], [-1, 1, -0.5], [1, -1, -0.5], [1, 1, -0.5]]
    m = TriangleMesh.from_arrays(v, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]], "roof")
    ridge = m.n_faces + int(np.flatnonzero((m.edges == [1, 2]).all(1))[0])
    p = np.array([0.02, 0.1, 0.3])
    c = run(m, p, 0.35)
    assert valid_ids(c) == [ridge]
    # Exact: distance to the ridge line (1e-12).
    assert abs(float(c.distance[0][np.asarray(c.valid[0])][0]) - np.hypot(0.02, 0.3)) < 1e-12
    # Over one slope near the ridge: one face contact, the ridge reported by the other face is dropped.
    c = run(m, [-0.2, 0.1, 0.3], 0.45)
    assert len(valid_ids(c)) == 1 and valid_ids(c)[0] < m.n_faces


def test_concave_crease_two_face_contacts_no_edge():
    # V trough with 45 degree flanks; sphere resting in it touches both flanks.
    v = [[-1, -1, 1], [0, -1, 0], [0, 1, 0], [-1, 1, 1], [1, -1, 1], [1, 1, 1]]
    m = TriangleMesh.from_arrays(v, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]], "trough")
    h = 0.5
    c = run(m, [0, 0.1, h], 0.4, margin=0.2)  # margin large enough that the crease edge is in range
    ids = valid_ids(c)
    assert len(ids) == 2 and all(i < m.n_faces for i in ids)
    d = np.asarray(c.distance[0])[np.asarray(c.valid[0])]
    np.testing.assert_allclose(d, h / np.sqrt(2), atol=1e-12)  # exact geometry, 1e-12
    # Concave corner (floor + wall): the wall reports the shared edge, which must be dropped.
    v = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [0, 1, 1]]
    m = TriangleMesh.from_arrays(v, [[0, 1, 2], [0, 2, 3], [0, 3, 5], [0, 5, 4]], "corner")
    c = run(m, [0.3, 0.5, 0.2], 0.3, margin=0.2)
    assert len(valid_ids(c)) == 2 and all(i < m.n_faces for i in valid_ids(c))
    c = run(m, [0.6, 0.5, 0.2], 0.25, margin=0.5)  # edge at 0.63 < 0.75 in range, wall face too
    assert all(i < m.n_faces for i in valid_ids(c))


# ---------------------------------------------------------------- trimesh meshes


def test_icosphere_outside_points_one_contact_at_true_distance():
    # Convex closed mesh, points just outside: exactly one local minimum each; its distance must
    # equal the brute-force minimum over all faces (float64, 1e-9).
    m = TriangleMesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2), "ball", require_watertight=True)
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(40, 3))
    pos = 1.08 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    ref = np.array([ref_mesh_distance(m, p) for p in pos])
    c = run(m, pos, ref + 0.02, capacity=32, margin=0.05)
    assert np.all(np.asarray(c.valid).sum(1) == 1)
    np.testing.assert_allclose(np.asarray(c.distance)[np.asarray(c.valid)], ref, atol=1e-9)


def test_inside_convex_shell_matches_perpendicular_feet():
    # Inside a closed convex shell every contact is concave: the exact local minima are the faces
    # whose perpendicular foot lies inside the face (edges/vertices never are). Ids must match exactly;
    # points include directions through mesh vertices, where 5-6 faces meet.
    m = TriangleMesh.from_trimesh(trimesh.creation.icosphere(subdivisions=2), "shell")
    rng = np.random.default_rng(5)
    dirs = rng.normal(size=(120, 3))
    dirs[:30] = m.vertices[rng.integers(0, len(m.vertices), 30)]
    pos = (1 - rng.uniform(0.02, 0.12, (120, 1))) * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    radius, margin = 0.1, 0.02
    tri = m.triangles()
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = run(m, pos, radius, capacity=48, margin=margin)
    counts = []
    for i, p in enumerate(pos):
        foot = p - np.einsum("fk,fk->f", p - tri[:, 0], n)[:, None] / np.einsum("fk,fk->f", n, n)[:, None] * n
        inside = np.ones(len(tri), bool)
        for x, y in ((0, 1), (1, 2), (2, 0)):
            inside &= np.einsum("fk,fk->f", np.cross(tri[:, y] - tri[:, x], foot - tri[:, x]), n) > 0
        want = np.flatnonzero(inside & (np.linalg.norm(p - foot, axis=1) < radius + margin)).tolist()
        assert valid_ids(c, i) == want
        counts.append(len(want))
    assert max(counts) >= 5  # the vertex cases really were hit


def test_box_faces_edges_vertices_and_inside_corner():
    m = TriangleMesh.from_trimesh(trimesh.creation.box(extents=(1, 1, 1)), "box").translated([0.5, 0.5, 0.5])
    F, E = m.n_faces, m.n_edges
    pos = [[0.3, 0.4, 1.2], [0.5, 0.5, 1.2], [0.6, -0.1, 1.1], [1.1, 1.1, 1.1], [0.2, 0.25, 0.3]]
    c = run(m, pos, [0.25, 0.25, 0.25, 0.25, 0.35], capacity=12)
    kinds = [[(i >= F) + (i >= F + E) for i in valid_ids(c, n)] for n in range(len(pos))]
    # above a face, above its centre (on the diagonal), near an edge, near a corner, inside touching 3 walls
    assert kinds == [[0], [1], [1], [2], [0, 0, 0]]
    d = np.sort(np.asarray(c.distance[4])[np.asarray(c.valid[4])])
    np.testing.assert_allclose(d, [0.2, 0.25, 0.3], atol=1e-12)  # exact wall distances, 1e-12


def test_stl_round_trip_merges_vertices(tmp_path):
    src = trimesh.creation.icosphere(subdivisions=1)
    path = tmp_path / "ball.stl"
    src.export(path)
    m = TriangleMesh.load(path, scale=1e-3, require_watertight=True)
    # STL stores 3 vertices per face; merged mesh shares them: V, E = 3F/2 of a closed mesh.
    assert m.name == "ball" and len(m.vertices) == len(src.vertices) and m.n_edges == 3 * m.n_faces // 2
    np.testing.assert_allclose(np.linalg.norm(m.vertices, axis=1), 1e-3, rtol=1e-6)  # float32 STL
    np.testing.assert_array_equal(m.triangles(), m.vertices[m.faces])
    moved = m.translated([1.0, 0, 0])
    np.testing.assert_allclose(moved.vertices - m.vertices, [[1.0, 0, 0]] * len(m.vertices))
    assert moved.faces is m.faces


def test_load_errors(tmp_path):
    box = trimesh.creation.box()
    open_path = tmp_path / "open.stl"
    trimesh.Trimesh(box.vertices, box.faces[:-2]).export(open_path)
    TriangleMesh.load(open_path)  # open meshes are fine by default
    with pytest.raises(MeshError, match="scale"):
        TriangleMesh.load(open_path, scale=0.0)
    with pytest.raises(MeshError, match="watertight"):
        TriangleMesh.load(open_path, require_watertight=True)
    with pytest.raises(MeshError, match="watertight"):
        TriangleMesh.from_trimesh(trimesh.Trimesh(box.vertices, box.faces[:-2]), require_watertight=True)
    missing = tmp_path / "nope.stl"
    with pytest.raises(MeshError, match="nope.stl"):
        TriangleMesh.load(missing)
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not a mesh")
    with pytest.raises(MeshError, match="junk.stl"):
        TriangleMesh.load(junk)
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 4\n")
    with pytest.raises(MeshError, match="degenerate.*flat.obj"):
        TriangleMesh.load(flat)
    with pytest.raises(MeshError, match="NaN"):
        TriangleMesh.from_arrays([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], [[0, 1, 2]])
    with pytest.raises(MeshError, match="NaN"):
        TriangleMesh.from_trimesh(trimesh.Trimesh([[0, 0, 0], [1, 0, np.inf], [0, 1, 0]], [[0, 1, 2]], process=False))
    with pytest.raises(MeshError, match="no faces"):
        TriangleMesh.from_arrays(np.zeros((3, 3)), np.zeros((0, 3), int))


# ---------------------------------------------------------------- gradients, jit, vmap


@jax.jit
def overlap_sum(pos, radii, idx, arrays, margin=0.0):
    c = mesh_contacts(pos, radii, idx, arrays, margin)
    return jnp.sum(jnp.where(c.valid, radii[:, None] - c.distance, 0.0))


@jax.jit
def overlap_and_normal_sum(pos, radii, idx, arrays, margin=0.0):
    c = mesh_contacts(pos, radii, idx, arrays, margin)
    return overlap_sum(pos, radii, idx, arrays, margin) + jnp.sum(jnp.where(c.valid[..., None], c.normal, 0.0))


def test_gradients_finite_at_vertex_edge_and_padding():
    m = fan(height=0.0)
    arrays = m.device_arrays(jnp.float64)
    # centre exactly on the vertex, exactly on an edge, above the vertex, far away (all padding)
    pos = jnp.array([[0, 0, 0], [0.5, 0, 0], [0, 0, 0.1], [5, 5, 5]], jnp.float64)
    radii = jnp.full(4, 0.3)
    idx, _ = mesh_candidates(pos, radii, arrays, 8, 0.05)
    assert np.all(np.asarray(idx[3]) == m.n_faces)
    g = jax.grad(overlap_and_normal_sum)(pos, radii, idx, arrays, 0.05)
    assert np.all(np.isfinite(g))
    c = mesh_contacts(pos, radii, idx, arrays, 0.05)
    assert all(np.all(np.isfinite(x)) for x in (c.distance, c.normal, c.point))


@pytest.mark.parametrize("p, kind", [([0.3, 0.2, 0.25], 0), ([0.5, 0.01, 0.3], 1), ([1.1, 0.05, 0.15], 2)])
def test_gradient_matches_finite_differences(p, kind):
    m = fan(height=0.2)  # a cone: faces not axis-aligned
    arrays = m.device_arrays(jnp.float64)
    pos = jnp.array([p], jnp.float64)
    radii = jnp.array([0.4])
    idx, _ = mesh_candidates(pos, radii, arrays, 8, 0.1)
    f = lambda x: overlap_sum(x, radii, idx, arrays)  # noqa: E731
    ids = valid_ids(mesh_contacts(pos, radii, idx, arrays))  # one contact on a face / edge / vertex
    assert len(ids) == 1 and (ids[0] >= m.n_faces) + (ids[0] >= m.n_faces + m.n_edges) == kind
    g = np.asarray(jax.grad(f)(pos))
    h = 1e-6
    fd = np.array([(f(pos.at[0, k].add(h)) - f(pos.at[0, k].add(-h))) / (2 * h) for k in range(3)])
    # Central differences in float64, smooth region: error O(h^2) + rounding 1e-16/h ~ 1e-10.
    np.testing.assert_allclose(g[0], fd, rtol=1e-6, atol=1e-9)


def test_jit_and_vmap_match_eager():
    m = fan(height=0.2)
    arrays = m.device_arrays(jnp.float64)
    rng = np.random.default_rng(4)
    batch = jnp.asarray(rng.uniform([-1, -1, 0.1], [1, 1, 0.5], size=(3, 10, 3)))
    radii = jnp.full(10, 0.3)

    def pipeline(pos, arrays):
        idx, _ = mesh_candidates(pos, radii, arrays, 8, 0.05)
        return mesh_contacts(pos, radii, idx, arrays, 0.05)

    eager = [pipeline(p, arrays) for p in batch]
    batched = jax.jit(jax.vmap(pipeline, in_axes=(0, None)))(batch, arrays)  # arrays traced, n_edges too
    for b in range(3):
        for got, want in zip(batched, eager[b], strict=True):
            np.testing.assert_allclose(np.asarray(got[b]), np.asarray(want), atol=1e-12)
    g = jax.jit(jax.vmap(jax.grad(lambda p: jnp.sum(pipeline(p, arrays).distance))))(batch)
    assert np.all(np.isfinite(g))


def test_candidates_order_padding_and_overflow():
    m = fan()
    arrays = m.device_arrays(jnp.float64)
    pos, radii = jnp.array([[0.0, 0.0, 0.1], [0.6, 0.1, 0.1]]), jnp.array([0.2, 0.2])
    idx, overflow = mesh_candidates(pos, radii, arrays, 3, 0.0)
    assert bool(overflow)  # six faces meet at the centre vertex, only three slots
    idx, overflow = mesh_candidates(pos, radii, arrays, 10, 0.0)
    assert not bool(overflow) and idx.shape == (2, 10) and idx.dtype == jnp.int32
    ref = np.array(
        [
            ref_mesh_distance(TriangleMesh.from_arrays(m.vertices, m.faces[[f]]), np.asarray(pos[1]))
            for f in range(m.n_faces)
        ]
    )
    want = np.argsort(ref, kind="stable")[: int(np.sum(ref < 0.2))]
    got = np.asarray(idx[1])
    np.testing.assert_array_equal(got[: len(want)], want)
    assert np.all(got[len(want) :] == m.n_faces)
    assert sorted(np.asarray(idx[0])[:6].tolist()) == list(range(6)) and np.all(np.asarray(idx[0])[6:] == 6)


def test_face_grid_search_finds_the_candidates_of_the_search_over_every_face():
    """The grid (``jaxdem.walls.face_grid``) lists in each cell the faces a point of it can reach: the
    candidates it finds are those of testing every face, for points on, near and off a fine mesh,
    on cell boundaries and outside the grid. Exact (integer face ids; the same distances)."""
    from jaxdem.walls import face_grid

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)  # 5120 faces of ~0.06 edge
    m = TriangleMesh.from_trimesh(sphere)
    reach, radius = 0.02, 0.1
    arrays = m.device_arrays(jnp.float64, search_cutoff=radius + reach)
    assert arrays.grid is not None and arrays.grid.faces.shape[-1] < m.n_faces // 10
    rng = np.random.default_rng(3)
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shells = d * rng.uniform(0.85, 1.15, size=(400, 1))  # within reach of the surface or not
    cell = float(arrays.grid.cell)
    on_planes = np.asarray(arrays.grid.lower) + cell * np.round((shells[:50] - np.asarray(arrays.grid.lower)) / cell)
    far = rng.uniform(-3, 3, size=(20, 3))  # mostly outside the grid
    pos = jnp.asarray(np.vstack([shells, on_planes, far]))
    radii = jnp.asarray(rng.uniform(0.5, 1.0, len(pos)) * radius)
    want, over_all = mesh_candidates(pos, radii, m.device_arrays(jnp.float64), 64, reach)
    got, over_grid = mesh_candidates(pos, radii, arrays, 64, reach)
    assert not bool(over_all) and not bool(over_grid)
    want, got = np.asarray(want), np.asarray(got)
    n_found = np.sum(want < m.n_faces, axis=1)
    assert n_found.max() > 10 and np.sum(n_found == 0) > 20  # some spheres reach many faces, some none
    np.testing.assert_array_equal(np.sort(got, axis=1), np.sort(want, axis=1))
    # a search farther than the grid holds is flagged, not answered short
    assert bool(mesh_candidates(pos, radii, arrays, 64, 2 * reach + radius)[1])
    # a coarse mesh, whose faces each cross most cells, is searched face by face
    assert face_grid.build(TriangleMesh.from_trimesh(trimesh.creation.box()).triangles(), 0.1) is None


def test_face_grid_search_skips_far_spheres_and_answers_in_the_spheres_order():
    """The grid search searches only the chunks of spheres whose cells list faces
    (``mesh._grid_candidates``): with most spheres far from the mesh, shuffled among the near
    ones, every sphere still gets the candidates of the search over every face, in its own
    row (the partition is undone exactly), one member or a ``vmap``-ed batch (where both branches
    of the skip run). Exact: integer face ids."""
    from jaxdem.walls import mesh as mesh_module

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    m = TriangleMesh.from_trimesh(sphere)
    reach, radius = 0.02, 0.1
    arrays = m.device_arrays(jnp.float64, search_cutoff=radius + reach)
    rng = np.random.default_rng(11)
    d = rng.normal(size=(70, 3))
    near = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.95, 1.05, size=(70, 1))
    far = rng.uniform(4.0, 6.0, size=(3 * mesh_module.NEAR_CHUNK, 3))  # outside the grid: whole chunks skipped
    pos = np.vstack([near, far])[rng.permutation(70 + len(far))]
    radii = jnp.asarray(rng.uniform(0.5, 1.0, len(pos)) * radius)
    want, _ = mesh_candidates(jnp.asarray(pos), radii, m.device_arrays(jnp.float64), 16, reach)
    got, over = mesh_candidates(jnp.asarray(pos), radii, arrays, 16, reach)
    want, got = np.asarray(want), np.asarray(got)
    assert not bool(over) and np.sum(want < m.n_faces) > 70
    # the same set per sphere (faces at equal distance, sharing the closest point, may swap places)
    np.testing.assert_array_equal(np.sort(got, axis=1), np.sort(want, axis=1))
    # and exactly each sphere's own grid search: the near spheres alone (no chunk skipped), row by row
    close = np.flatnonzero(np.linalg.norm(pos, axis=1) < 2.0)
    alone, _ = mesh_candidates(jnp.asarray(pos[close]), radii[close], arrays, 16, reach)
    np.testing.assert_array_equal(got[close], np.asarray(alone))
    assert np.all(np.delete(got, close, axis=0) == m.n_faces)
    batch = jnp.stack([jnp.asarray(pos), jnp.asarray(pos[::-1])])
    got_b, _ = jax.vmap(lambda p, r: mesh_candidates(p, r, arrays, 16, reach))(batch, jnp.stack([radii, radii[::-1]]))
    np.testing.assert_array_equal(np.asarray(got_b[0]), got)
    np.testing.assert_array_equal(np.asarray(got_b[1]), got[::-1])
