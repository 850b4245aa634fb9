"""Point–triangle, edge–edge and point–edge squared distances (tissuejax.collision.distance)
against the IPC Toolkit (``ipctk``, the authors' own C++ implementation): values to 1e-12
relative in float64 on random and degenerate configurations, closest-feature types code for
code, gradients against ipctk's gradients and against central finite differences away from
case boundaries; plus closed forms where ipctk has none (a triangle collapsed to a point, a
zero-length edge), jit / vmap / float32, and finite gradients on degenerate input."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tissuejax.collision import distance as D  # noqa: E402

ipctk = pytest.importorskip("ipctk")

RNG = np.random.default_rng(24)
N = 400


def _pt(q):
    return jax.jit(D.point_triangle_distance)(*[jnp.asarray(q[:, i]) for i in range(4)])


def _ee(q):
    return jax.jit(D.edge_edge_distance)(*[jnp.asarray(q[:, i]) for i in range(4)])


def _ipc(fn, q):
    return np.array([fn(*[np.ascontiguousarray(v) for v in row]) for row in q])


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300))


def test_point_triangle_matches_ipctk_on_random_configurations():
    q = RNG.normal(size=(N, 4, 3)) * RNG.uniform(0.01, 10.0, size=(N, 1, 1))  # several length scales [m]
    ref = _ipc(ipctk.point_triangle_distance, q)
    assert _rel(_pt(q), ref) < 1e-12
    types = jax.jit(D.point_triangle_distance_type)(*[q[:, i] for i in range(4)])
    ref_t = np.array([int(ipctk.point_triangle_distance_type(*row).value) for row in q])
    np.testing.assert_array_equal(np.asarray(types), ref_t)
    assert set(ref_t) == set(range(7))  # every region was exercised


def test_edge_edge_matches_ipctk_on_random_configurations():
    q = RNG.normal(size=(N, 4, 3)) * RNG.uniform(0.01, 10.0, size=(N, 1, 1))
    ref = _ipc(ipctk.edge_edge_distance, q)
    assert _rel(_ee(q), ref) < 1e-12
    types = jax.jit(D.edge_edge_distance_type)(*[q[:, i] for i in range(4)])
    ref_t = np.array([int(ipctk.edge_edge_distance_type(*row).value) for row in q])
    np.testing.assert_array_equal(np.asarray(types), ref_t)
    assert set(ref_t) == set(range(9))


def test_point_edge_matches_ipctk():
    q = RNG.normal(size=(N, 3, 3))
    got = jax.jit(D.point_edge_distance)(q[:, 0], q[:, 1], q[:, 2])
    assert _rel(got, _ipc(ipctk.point_edge_distance, q)) < 1e-12
    types = jax.jit(D.point_edge_distance_type)(q[:, 0], q[:, 1], q[:, 2])
    ref_t = np.array([int(ipctk.point_edge_distance_type(*row).value) for row in q])
    np.testing.assert_array_equal(np.asarray(types), ref_t)


def _degenerate_triangles():
    """Point + triangle configurations with zero-area (collinear or repeated-vertex) triangles,
    coplanar points, points on the triangle, tiny and large scales."""
    rows = []
    for _ in range(60):
        a, b, p = RNG.normal(size=(3, 3))
        s = RNG.uniform(0.2, 2.0)
        rows.append([p, a, b, a + s * (b - a)])  # collinear, third vertex beyond b or between
        rows.append([p, a, b, a])  # repeated vertex
        rows.append([p, a, a, b])
        c = RNG.normal(size=3)
        u, v = RNG.uniform(-0.5, 1.5, size=2)
        rows.append([a + u * (b - a) + v * (c - a), a, b, c])  # coplanar point, inside or outside
        w = RNG.dirichlet(np.ones(3))
        rows.append([w[0] * a + w[1] * b + w[2] * c, a, b, c])  # on the triangle (d = 0 up to rounding)
        rows.append([1e-4 * p, 1e-4 * a, 1e-4 * b, 1e-4 * c])  # 0.1 mm scale
    return np.asarray(rows)


def test_point_triangle_degenerate_matches_ipctk():
    q = _degenerate_triangles()
    ref = _ipc(ipctk.point_triangle_distance, q)
    got = np.asarray(_pt(q))
    assert np.all(np.isfinite(ref))
    big = ref > 1e-20
    # exact zeros (a point on the triangle) agree to rounding of the coordinates
    assert _rel(got[big], ref[big]) < 1e-12
    assert np.all(np.abs(got[~big] - ref[~big]) < 1e-24)


def test_triangle_collapsed_to_a_point_is_the_point_distance():
    # ipctk returns NaN here; the closed form is the point–point distance
    p, a = RNG.normal(size=(2, 50, 3))
    got = jax.jit(D.point_triangle_distance)(p, a, a, a)
    assert np.all(np.isnan(_ipc(ipctk.point_triangle_distance, np.stack([p, a, a, a], axis=1))))
    np.testing.assert_allclose(got, np.sum((p - a) ** 2, axis=1), rtol=1e-14)
    assert np.all(np.asarray(jax.jit(D.point_triangle_distance_type)(p, a, a, a)) == D.P_T0)


def test_parallel_edges_match_ipctk():
    rows = []
    for _ in range(80):
        a0, off = RNG.normal(size=(2, 3))
        u = RNG.normal(size=3)
        s0, s1 = RNG.uniform(-1.5, 2.5, size=2)
        k = RNG.choice([1.0, 2.0, 0.5, -1.0])  # exactly parallel (scaling by a power of two or −1)
        rows.append([a0, a0 + u, a0 + off + s0 * u, a0 + off + s0 * u + k * u])
        rows.append([a0, a0 + u, a0 + s0 * u, a0 + s0 * u + k * u])  # collinear: overlapping or apart
        rows.append([a0, a0 + u, a0 + off + s1 * u, a0 + off + s1 * u + u])
    q = np.asarray(rows)
    ref = _ipc(ipctk.edge_edge_distance, q)
    got = np.asarray(_ee(q))
    big = ref > 1e-20
    assert _rel(got[big], ref[big]) < 1e-12
    assert np.all(np.abs(got[~big] - ref[~big]) < 1e-20)
    types = np.asarray(jax.jit(D.edge_edge_distance_type)(*[q[:, i] for i in range(4)]))
    assert not np.any(types == D.EA_EB)  # the parallel case never uses the line–line formula


def test_zero_length_edge_is_the_point_segment_distance():
    # ipctk's edge_edge_distance gives the distance to the other edge's line here (EA0_EB); the
    # bounded answer is its point–segment distance, which ipctk.point_edge_distance computes
    p, b0, b1 = RNG.normal(size=(3, 60, 3))
    got = jax.jit(D.edge_edge_distance)(p, p, b0, b1)
    ref = _ipc(ipctk.point_edge_distance, np.stack([p, b0, b1], axis=1))
    assert _rel(got, ref) < 1e-12
    both = jax.jit(D.edge_edge_distance)(p, p, b0, b0)
    np.testing.assert_allclose(both, np.sum((p - b0) ** 2, axis=1), rtol=1e-14)


def test_fixed_type_matches_ipctk_dtype():
    q = RNG.normal(size=(40, 4, 3))
    for k in range(7):
        got = jax.jit(D.point_triangle_distance)(*[q[:, i] for i in range(4)], dtype=k)
        ref = [ipctk.point_triangle_distance(*row, dtype=ipctk.PointTriangleDistanceType(k)) for row in q]
        assert _rel(got, ref) < 1e-12, k
    for k in range(9):
        got = jax.jit(D.edge_edge_distance)(*[q[:, i] for i in range(4)], dtype=k)
        ref = [ipctk.edge_edge_distance(*row, dtype=ipctk.EdgeEdgeDistanceType(k)) for row in q]
        assert _rel(got, ref) < 1e-11, k


def _interior(fn_type, q, h):
    """Rows whose type does not change under any coordinate perturbation of ±10 h."""
    base = np.asarray(fn_type(*[q[:, i] for i in range(4)]))
    keep = np.ones(len(q), bool)
    for i in range(4):
        for c in range(3):
            for s in (-10 * h, 10 * h):
                e = np.zeros((4, 3))
                e[i, c] = s
                keep &= np.asarray(fn_type(*[(q + e)[:, j] for j in range(4)])) == base
    return q[keep]


@pytest.mark.parametrize("kind", ["point_triangle", "edge_edge"])
def test_gradients_match_ipctk_and_central_differences(kind):
    fn = D.point_triangle_distance if kind == "point_triangle" else D.edge_edge_distance
    fn_type = jax.jit(D.point_triangle_distance_type if kind == "point_triangle" else D.edge_edge_distance_type)
    ref_grad = ipctk.point_triangle_distance_gradient if kind == "point_triangle" else ipctk.edge_edge_distance_gradient
    h = 1e-6
    q = _interior(fn_type, RNG.normal(size=(120, 4, 3)), h)
    assert len(q) > 80
    flat = lambda z: fn(*z.reshape(4, 3))  # noqa: E731
    g = np.asarray(jax.jit(jax.vmap(jax.grad(flat)))(q.reshape(-1, 12)))
    ipc = np.array([ref_grad(*row) for row in q])
    np.testing.assert_allclose(g, ipc, rtol=1e-9, atol=1e-12 * np.max(np.abs(ipc)))
    f = jax.jit(jax.vmap(flat))
    fd = np.zeros_like(g)
    for k in range(12):
        e = np.zeros(12)
        e[k] = h
        fd[:, k] = (np.asarray(f(q.reshape(-1, 12) + e)) - np.asarray(f(q.reshape(-1, 12) - e))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_gradients_are_finite_on_degenerate_input():
    a = jnp.array([0.1, 0.2, 0.3])
    b = jnp.array([1.0, -0.5, 0.25])
    p = jnp.array([0.3, 0.9, -0.4])
    cases = {
        "collapsed triangle": (D.point_triangle_distance, (p, a, a, a)),
        "collinear triangle": (D.point_triangle_distance, (p, a, b, 2 * b - a)),
        "zero-length edges": (D.edge_edge_distance, (a, a, b, b)),
        "parallel edges": (D.edge_edge_distance, (a, b, a + p, b + p)),
        "point on triangle": (D.point_triangle_distance, ((a + b + p) / 3, a, b, p)),
    }
    for name, (fn, args) in cases.items():
        grads = jax.grad(lambda *z: fn(*z), argnums=(0, 1, 2, 3))(*args)  # noqa: B023
        assert all(np.all(np.isfinite(np.asarray(gi))) for gi in grads), name


def test_vmap_jit_and_float32():
    q = RNG.normal(size=(30, 4, 3))
    batched = jax.jit(jax.vmap(D.point_triangle_distance))(*[q[:, i] for i in range(4)])
    looped = [float(D.point_triangle_distance(*row)) for row in q]
    np.testing.assert_allclose(batched, looped, rtol=1e-15)
    q32 = q.astype(np.float32)
    ee32 = jax.jit(D.edge_edge_distance)(*[q32[:, i] for i in range(4)])
    assert ee32.dtype == jnp.float32
    np.testing.assert_allclose(ee32, _ipc(ipctk.edge_edge_distance, q), rtol=2e-4)
    # broadcasting: one point against many triangles
    one = D.point_triangle_distance(q[0, 0], q[:, 1], q[:, 2], q[:, 3])
    assert one.shape == (30,)
