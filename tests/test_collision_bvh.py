"""The AABB hierarchy's broad phase (tissuejax.collision.bvh).

What it promises: the candidate pairs are exactly the pairs whose refitted boxes are within d on
every axis (``brute_force_pairs``, an O(P²) NumPy reference of the same test), with the
shared-vertex and self-pair filters, hence a superset of every pair at exact distance ≤ d.
Checked on perturbed box surfaces (point–triangle, edge–edge and triangle–triangle self
contact), two spheres (two trees), and adversarial meshes: coplanar sheets, zero-area
triangles, meshes exactly d apart (the touching pairs must be in); against the IPC Toolkit's
own broad + narrow phase (``ipctk``: every point–triangle and edge–edge pair it finds within d
is a candidate); buffer overflow detected and grown with a warning, never truncated; ``vmap``
over positions equal to a loop; float32; swept boxes; errors.

Each new tree shape or buffer size compiles the query (~1 s on CPU): the default tests share
small meshes; the wider sweeps (leaf sizes, every primitive kind on every adversarial mesh) are
marked slow."""

import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import tissuejax as tj  # noqa: E402
from tissuejax.collision import bvh, distance  # noqa: E402
from tissuejax.errors import CollisionError  # noqa: E402
from tissuejax.lem.geometry import ellipsoid_surface  # noqa: E402

RNG = np.random.default_rng(2024)


#: the shared mesh of the default tests (same shapes: their compiled queries are reused)
BOX = tj.mesh.box(4, 3, 3, size=(1.0, 0.8, 0.8)).surface_mesh()


def _box_positions(scale=0.03):
    return BOX.nodes + RNG.normal(scale=scale, size=BOX.nodes.shape)


def _sorted(p):
    p = np.asarray(p)
    return p[np.lexsort((p[:, 1], p[:, 0]))] if len(p) else p.reshape(0, 2)


def _mean_edge(x, edges):
    return float(np.mean(np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)))


def _find(tree_a, x, d, tree_b=None, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # growth warnings are tested on their own below
        return bvh.find_candidates(tree_a, jnp.asarray(x), d, tree_b, **kw)


ALL_KINDS = (("point", "tri"), ("edge", None), ("tri", None))


#: one adversarial check per primitive kind: point–triangle by default, edge–edge and
#: triangle–triangle self contact under ``-m slow`` (each kind compiles its own query)
KINDS = [
    pytest.param(ALL_KINDS[0], id="point-tri"),
    pytest.param(ALL_KINDS[1], id="edge-edge", marks=pytest.mark.slow),
    pytest.param(ALL_KINDS[2], id="tri-tri", marks=pytest.mark.slow),
]


def _check_all_kinds(x, tris, d, leaf_size=4, kinds=ALL_KINDS):
    """Point–triangle, edge–edge and triangle–triangle candidates equal brute force."""
    edges = tj.mesh.core.unique_edges(tris)
    trees = {"tri": bvh.build(tris, x, leaf_size=leaf_size), "edge": bvh.build(edges, x, leaf_size=leaf_size), "point": bvh.build(np.unique(tris)[:, None], x, leaf_size=leaf_size)}
    total = 0
    for a, b in kinds:
        ta, tb = trees[a], None if b is None else trees[b]
        got = _find(ta, x, d, tb).to_numpy()
        ref = bvh.brute_force_pairs(ta, tb, d)
        np.testing.assert_array_equal(_sorted(got), ref, err_msg=f"{a}-{b}")
        total += len(ref)
    assert total > 0
    return trees


@pytest.mark.parametrize("leaf_size", [4, pytest.param(1, marks=pytest.mark.slow), pytest.param(7, marks=pytest.mark.slow)])
def test_perturbed_box_surface_equals_brute_force(leaf_size):
    x = _box_positions()
    _check_all_kinds(x, BOX.triangles, 0.3 * _mean_edge(x, BOX.edges()), leaf_size)


def test_two_spheres_two_trees_equal_brute_force_and_contain_close_pairs():
    r = 0.05
    a = ellipsoid_surface((r, r, r), center=(0.0, 0.0, 0.0), subdivisions=2)
    b = ellipsoid_surface((r, r, r), center=(2 * r + 0.002, 0.001, 0.0), subdivisions=2)
    x, tris, off = bvh.stack_meshes([(a.nodes, a.triangles), (b.nodes, b.triangles)])
    h = _mean_edge(x, tj.mesh.core.unique_edges(tris))
    d = 0.3 * h
    tb = tris[len(a.triangles) :]
    pts_a = bvh.build(np.arange(off[0], off[1])[:, None], x)
    tree_b = bvh.build(tb, x)
    got = _find(pts_a, x, d, tree_b).to_numpy()
    np.testing.assert_array_equal(_sorted(got), bvh.brute_force_pairs(pts_a, tree_b, d))
    assert 0 < len(got) < 0.05 * len(a.nodes) * len(tb)  # only near the gap
    # every vertex–triangle pair at exact distance <= d is a candidate
    P = x[np.arange(off[0], off[1])]
    T = x[tb]
    d2 = np.asarray(jax.jit(distance.point_triangle_distance)(P[:, None], T[None, :, 0], T[None, :, 1], T[None, :, 2]))
    close = np.argwhere(d2 <= d * d)
    assert len(close) > 0
    assert {tuple(p) for p in close} <= {tuple(p) for p in got}


@pytest.mark.slow
def test_two_spheres_every_kind_equals_brute_force():
    r = 0.05
    a = ellipsoid_surface((r, r, r), center=(0.0, 0.0, 0.0), subdivisions=2)
    b = ellipsoid_surface((r, r, r), center=(2 * r + 0.002, 0.001, 0.0), subdivisions=2)
    x, tris, _ = bvh.stack_meshes([(a.nodes, a.triangles), (b.nodes, b.triangles)])
    _check_all_kinds(x, tris, 0.3 * _mean_edge(x, tj.mesh.core.unique_edges(tris)))


@pytest.mark.parametrize("kind", KINDS)
def test_coplanar_sheets_equal_brute_force(kind):
    # two flat grids in the plane z = 0, the second shifted by exactly d in x, plus a copy of
    # the first lifted by d / 2: every box is flat and many boxes touch exactly
    n = 6
    g = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2) * 0.125
    quads = np.array([[i * (n + 1) + j, (i + 1) * (n + 1) + j, (i + 1) * (n + 1) + j + 1, i * (n + 1) + j + 1] for i in range(n) for j in range(n)])
    sheet = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    d = 0.125
    x0 = np.column_stack([g, np.zeros(len(g))])
    x1 = x0 + [n * 0.125 + d, 0.0, 0.0]
    x2 = x0 + [0.0, 0.0, d / 2]
    x, tris, _ = bvh.stack_meshes([(x0, sheet), (x1, sheet), (x2, sheet)])
    trees = _check_all_kinds(x, tris, d, kinds=(kind,))
    # the sheets exactly d apart touch: the point at the left edge of sheet 1 and a triangle
    # of sheet 0 at its right edge are a candidate pair (box gap == d, not < d)
    got = _find(trees["point"], x, d, trees["tri"]).to_numpy()
    p = len(x0) + 0  # sheet 1, vertex (0, 0) at x = n h + d
    t = next(k for k, tri in enumerate(tris[: len(sheet)]) if np.max(x[tri, 0]) == n * 0.125 and np.min(x[tri, 1]) == 0)
    assert any((got[:, 0] == p) & (got[:, 1] == t))
    # ... and that pair goes when d shrinks by a relative 1e-12
    d_less = d * (1 - 1e-12)
    assert not any((_find(trees["point"], x, d_less, trees["tri"]).to_numpy() == [p, t]).all(axis=1))


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_triangles_equal_brute_force(kind):
    # zero-area triangles on the shared box mesh (same sizes: its compiled queries are reused):
    # some collapsed onto a line (the third vertex moved onto the segment of the other two),
    # some onto an edge (a repeated index, which also makes zero-length edges)
    x = _box_positions()
    tris = BOX.triangles.copy()
    for k in range(0, len(tris), 7):
        a, b, c = tris[k]
        x[c] = 0.5 * (x[a] + x[b])
    for k in range(3, len(tris), 11):
        tris[k, 1] = tris[k, 0]
    assert len(np.unique(tris)) == len(BOX.nodes)
    p = x[tris]
    assert np.sum(np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1) < 1e-12) > 20
    _check_all_kinds(x, tris, 0.2 * _mean_edge(BOX.nodes, BOX.edges()), kinds=(kind,))


@pytest.mark.parametrize("kind", KINDS)
def test_touching_boxes_at_exactly_d_are_candidates(kind):
    # two box surfaces with a face-to-face gap of exactly d (dyadic coordinates: exact)
    a = tj.mesh.box(2, 2, 2, size=(1.0, 1.0, 1.0)).surface_mesh()
    b = tj.mesh.box(2, 2, 2, size=(1.0, 1.0, 1.0), origin=(1.25, 0.0, 0.0)).surface_mesh()
    x, tris, off = bvh.stack_meshes([(a.nodes, a.triangles), (b.nodes, b.triangles)])
    d = 0.25
    pts_b = bvh.build(np.arange(off[1], off[2])[:, None], x)
    tri_a = bvh.build(tris[: len(a.triangles)], x)
    got = _find(pts_b, x, d, tri_a).to_numpy()
    np.testing.assert_array_equal(_sorted(got), bvh.brute_force_pairs(pts_b, tri_a, d))
    # the exact distances of the candidates: the face pairs are at exactly d
    P, T = x[off[1] + got[:, 0]], x[tris[got[:, 1]]]
    d2 = np.asarray(distance.point_triangle_distance(P, T[:, 0], T[:, 1], T[:, 2]))
    assert np.isclose(d2.min(), d * d, rtol=0, atol=1e-15)
    # every vertex of b's facing side (x = 1.25) is within d of a's face x = 1
    facing = np.nonzero(np.isclose(b.nodes[:, 0], 1.25))[0]
    assert set(facing) <= set(got[:, 0])
    if kind != ALL_KINDS[0]:  # point–triangle was checked above, on the two bodies' own trees
        _check_all_kinds(x, tris, d, kinds=(kind,))


def test_superset_of_ipctk_narrow_phase_pairs_within_d():
    ipctk = pytest.importorskip("ipctk")
    x = _box_positions(0.06)
    tris, edges = BOX.triangles, BOX.edges()
    d = 0.6 * _mean_edge(x, edges)
    mesh = ipctk.CollisionMesh(x, edges.astype(np.int32), tris.astype(np.int32))
    cands = ipctk.Candidates()
    cands.build(mesh, x, d, ipctk.BruteForce())  # inflation d: generous, then the exact narrow phase
    fv = {(c.vertex_id, c.face_id) for c in cands.fv_candidates if ipctk.point_triangle_distance(x[c.vertex_id], *x[tris[c.face_id]]) <= d * d}
    ee = {tuple(sorted((c.edge0_id, c.edge1_id))) for c in cands.ee_candidates if ipctk.edge_edge_distance(*x[edges[c.edge0_id]], *x[edges[c.edge1_id]]) <= d * d}
    assert len(fv) > 30 and len(ee) > 30
    pts = bvh.build(np.unique(tris)[:, None], x)
    got_fv = {tuple(p) for p in _find(pts, x, d, bvh.build(tris, x)).to_numpy()}
    got_ee = {tuple(p) for p in _find(bvh.build(edges, x), x, d).to_numpy()}
    assert fv <= got_fv
    assert ee <= got_ee
    # with ipctk's own box test (boxes inflated by d/2 each) its candidates are our set
    lbvh = ipctk.Candidates()
    lbvh.build(mesh, x, d / 2, ipctk.LBVH())
    assert {(c.vertex_id, c.face_id) for c in lbvh.fv_candidates} == got_fv


def test_overflow_is_detected_and_the_wrapper_grows_the_buffers():
    s = tj.mesh.box(3, 3, 2).surface_mesh()
    x = jnp.asarray(s.nodes + RNG.normal(scale=0.02, size=s.nodes.shape))
    d = 0.3 * _mean_edge(np.asarray(x), s.edges())
    tt = bvh.build(s.triangles, np.asarray(x))
    ref = bvh.brute_force_pairs(tt, None, d)
    # a capacity that is too small: the query reports the true count, the wrapper grows the
    # buffer to the next power of two above it, recompiles once, warns, returns the full set
    with pytest.warns(UserWarning, match=f"{len(ref)} pairs for capacity 8.*recompiling with capacity={1 << len(ref).bit_length()}") as rec:
        res = bvh.find_candidates(tt, x, d, capacity=8)
    assert len(rec) == 1 and not bool(res.overflow) and res.capacity == 1 << len(ref).bit_length()
    np.testing.assert_array_equal(_sorted(res.to_numpy()), ref)
    # a node-pair frontier that is too small is detected, and the result refuses to be read
    cap, fr = res.fitted_sizes()
    tight = jax.jit(lambda t: bvh.query(t, None, d, capacity=cap, frontier=4))(tt)
    assert bool(tight.overflow) and int(np.max(tight.frontier_count)) > 4 and int(tight.count) < len(ref)
    with pytest.raises(CollisionError, match="overflowed"):
        tight.to_numpy()
    # both too small: the truncated steps' counts are scaled up, one recompilation suffices
    with pytest.warns(UserWarning, match="recompiling") as rec:
        res = bvh.find_candidates(tt, x, d, capacity=8, frontier=4)
    assert len(rec) == 1 and not bool(res.overflow)
    assert res.capacity >= len(ref) and min(res.frontier) > 4
    np.testing.assert_array_equal(_sorted(res.to_numpy()), ref)


def test_vmap_over_positions_equals_a_loop():
    s = BOX
    X = jnp.asarray(s.nodes[None] + RNG.normal(scale=0.03, size=(4,) + s.nodes.shape))
    d = 0.3 * _mean_edge(s.nodes, s.edges())
    pts = bvh.build(np.arange(len(s.nodes))[:, None], s.nodes)
    tt = bvh.build(s.triangles, s.nodes)
    batch = _find(pts, X, d, tt)  # batched positions: jax.vmap of refit + query, sized for the worst
    cap, fr = batch.capacity, batch.frontier
    assert batch.pairs.shape == (4, cap, 2) and batch.count.shape == (4,)
    counts = []
    for i in range(4):
        loop = _find(pts, X[i], d, tt, capacity=cap, frontier=fr)
        np.testing.assert_array_equal(batch.pairs[i], loop.pairs)
        assert int(batch.count[i]) == int(loop.count)
        np.testing.assert_array_equal(_sorted(loop.to_numpy()), bvh.brute_force_pairs(bvh.refit(pts, X[i]), bvh.refit(tt, X[i]), d))
        counts.append(int(loop.count))
    assert len(set(counts)) > 1  # the configurations differ


def test_stack_traversal_equals_the_dual_tree_descent():
    s = BOX
    x = _box_positions()
    d = 0.3 * _mean_edge(x, s.edges())
    pts, tt = bvh.build(np.arange(len(x))[:, None], x), bvh.build(s.triangles, x)
    ref = bvh.brute_force_pairs(pts, tt, d)
    r = jax.jit(lambda t, p: bvh.query_points_stack(p, t, d, capacity=4096, per_query=64, point_ids=jnp.arange(p.shape[0])))(tt, jnp.asarray(x))
    assert not bool(r.overflow)
    np.testing.assert_array_equal(_sorted(r.to_numpy()), ref)


def test_float32_positions():
    s = BOX
    x = _box_positions().astype(np.float32)
    d = np.float32(0.3 * _mean_edge(s.nodes, s.edges()))
    tt = bvh.build(s.triangles, x, dtype=jnp.float32)
    assert tt.boxes.dtype == jnp.float32
    res = _find(tt, jnp.asarray(x), float(d))
    np.testing.assert_array_equal(_sorted(res.to_numpy()), bvh.brute_force_pairs(bvh.refit(tt, jnp.asarray(x)), None, d))


def test_swept_boxes_and_inflation():
    s = tj.mesh.box(3, 3, 3).surface_mesh()
    x0 = s.nodes
    x1 = s.nodes + RNG.normal(scale=0.05, size=s.nodes.shape)
    tt = bvh.build(s.triangles, x0)
    t = bvh.refit(tt, jnp.asarray(x0), inflate=0.01, x_end=jnp.asarray(x1))
    lo = np.minimum(x0[s.triangles].min(1), x1[s.triangles].min(1)) - 0.01
    hi = np.maximum(x0[s.triangles].max(1), x1[s.triangles].max(1)) + 0.01
    slots = np.asarray(t.slots)
    np.testing.assert_array_equal(np.asarray(t.slot_boxes)[slots >= 0], np.concatenate([lo, hi], 1)[slots[slots >= 0]])
    np.testing.assert_array_equal(np.asarray(t.boxes)[1], np.concatenate([lo.min(0), hi.max(0)]))  # the root


def test_bad_input_raises_naming_the_fix():
    s = tj.mesh.box(2, 2, 2).surface_mesh()
    x = s.nodes
    with pytest.raises(CollisionError, match="outside 0.."):
        bvh.build(s.triangles + 1000, x)
    with pytest.raises(CollisionError, match="expected"):
        bvh.build(np.zeros((3, 4), int), x)
    with pytest.raises(CollisionError, match="no primitives"):
        bvh.build(np.zeros((0, 3), int), x)
    tt = bvh.build(s.triangles, x)
    with pytest.raises(CollisionError, match="this tree indexes"):
        bvh.refit(tt, jnp.zeros((3, 3)))
    with pytest.raises(CollisionError, match="finite and"):
        bvh.find_candidates(tt, jnp.asarray(x), -1.0)
    bad = x.copy()
    bad[5, 1] = np.nan
    with pytest.raises(CollisionError, match="not all finite"):
        bvh.find_candidates(tt, jnp.asarray(bad), 0.1)
    # inside jit a NaN position cannot raise: the result says so, and refuses to be read
    res = jax.jit(lambda x: bvh.query(bvh.refit(tt, x), None, 0.1, capacity=1024, frontier=1024))(jnp.asarray(bad))
    assert not bool(res.finite)
    with pytest.raises(CollisionError, match="not finite"):
        res.to_numpy()
    with pytest.raises(CollisionError, match="frontier must be"):
        bvh.query(tt, None, 0.1, capacity=16, frontier=(4, 4))
