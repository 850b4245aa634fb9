"""Contact localisation (tissuejax.collision.zone): the flood-filled zones equal SciPy's
connected components of the in-contact facets, the fill's work is the zone plus its border
(independent of the surface size), overflow is reported and grown, and the contact area of a
flat punch on a flat block is π a² within the discretisation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax import mesh, tools
from tissuejax.collision import zone as Z
from tissuejax.errors import CollisionError


def _sorted_edges(e: np.ndarray) -> np.ndarray:
    e = np.sort(np.asarray(e).reshape(-1, 2), axis=1)
    return e[np.lexsort((e[:, 1], e[:, 0]))] if e.size else e.reshape(0, 2)


def _surfaces():
    box = mesh.box(5, 4, 3).surface
    top = box[np.all(mesh.box(5, 4, 3).nodes[box][:, :, 2] > 0.999, axis=1)]  # an open surface (boundary edges)
    cyl = mesh.cylinder(0.05, 0.1, 3, 2).surface
    fin = np.concatenate([box, [[box[0, 0], box[0, 1], int(box.max()) + 1]]])  # a fin on an edge: non-manifold
    return {"box": box, "top": top, "cylinder": cyl, "non_manifold": fin}


@pytest.mark.parametrize("name", ["box", "top", "cylinder", "non_manifold"])
def test_zones_equal_the_connected_components_reference(name):
    tri = _surfaces()[name]
    adj = Z.adjacency(tri)
    if name == "top":
        assert adj.boundary_edges.shape[0] > 0
    if name == "non_manifold":
        assert adj.non_manifold == 1 and adj.max_degree > 3
    rng = np.random.default_rng(len(tri))
    F = tri.shape[0]
    cap = 512  # one compiled fill per surface
    for density in (0.3, 0.6, 0.9, 1.0):
        for _ in range(3):
            inc = rng.random(F) < density
            seeds = rng.integers(-1, F, size=5)
            z = Z.find_zones(adj, inc, seeds, capacity=cap)
            facets, zid, contour, czid = z.to_numpy()
            ref, ref_contour = Z.reference_zones(tri, inc, seeds)
            np.testing.assert_array_equal(np.sort(facets), ref)
            assert len(set(facets.tolist())) == facets.size  # each facet once
            np.testing.assert_array_equal(_sorted_edges(contour), ref_contour)
            # zone numbers: each zone alone is its seed's component, contours labelled alike
            for k in range(int(z.n_zones)):
                mine = facets[zid == k]
                alone, alone_contour = Z.reference_zones(tri, inc, [mine[0]])
                np.testing.assert_array_equal(np.sort(mine), alone)
                np.testing.assert_array_equal(_sorted_edges(contour[czid == k]), alone_contour)
            assert int(z.iterations) == int(z.count) + int(np.sum(seeds >= 0))


def test_contour_is_oriented_and_closed_on_a_closed_surface():
    m = mesh.box(6, 6, 3)
    tri = m.surface
    adj = Z.adjacency(tri, m.n_nodes)
    c = m.nodes[tri].mean(axis=1)
    inc = np.linalg.norm(c - [0.5, 0.5, 1.0], axis=1) < 0.3  # a disc on the top face
    seed = int(np.nonzero(inc)[0][0])
    z = Z.find_zones(adj, inc, [seed], capacity=512)
    facets, _, contour, _ = z.to_numpy()
    # every contour vertex has one outgoing and one incoming edge: a closed loop, oriented
    out, inn = np.bincount(contour[:, 0], minlength=m.n_nodes), np.bincount(contour[:, 1], minlength=m.n_nodes)
    np.testing.assert_array_equal(out, inn)
    # counter-clockwise seen from outside (+z): positive signed area of the loop
    p = m.nodes
    area = 0.5 * np.sum(p[contour[:, 0], 0] * p[contour[:, 1], 1] - p[contour[:, 1], 0] * p[contour[:, 0], 1])
    assert area > 0 and area == pytest.approx(float(Z.zone_area(p, tri, z)), rel=1e-9)


def test_work_is_the_zone_and_its_border_whatever_the_surface_size():
    # the same zone (a disc of facets of the same cell size) on ever larger surfaces
    seen = set()
    for n in (6, 12, 24):
        h = 0.01
        m = mesh.box(n, n, 2, size=(n * h, n * h, 2 * h))
        tri = m.surface
        adj = Z.adjacency(tri, m.n_nodes)
        c = m.nodes[tri].mean(axis=1)
        centre = np.array([3 * h, 3 * h, 2 * h])
        inc = (np.linalg.norm(c - centre, axis=1) < 2.2 * h) & (c[:, 2] > 1.999 * h)
        seed = int(np.argmin(np.linalg.norm(c - centre, axis=1) + 1e9 * ~inc))
        z = Z.find_zones(adj, inc, [seed], capacity=64)
        facets, _, _, _ = z.to_numpy()
        nb = np.asarray(adj.neighbors)[facets].reshape(-1)
        border = np.setdiff1d(nb[nb >= 0], facets)
        assert int(z.iterations) == facets.size + 1  # one pop per zone facet, plus the seed
        assert int(z.visits) == facets.size + border.size == int(z.count) + int(z.border_count)
        seen.add((int(z.iterations), int(z.visits), adj.n_facets))
    assert len({s[:2] for s in seen}) == 1 and len({s[2] for s in seen}) == 3  # same work, 3 surface sizes


def test_overflow_is_reported_never_truncated():
    m = mesh.box(6, 6, 3)
    tri = m.surface
    adj = Z.adjacency(tri, m.n_nodes)
    inc = np.ones(tri.shape[0], bool)
    assert tri.shape[0] <= 512
    z = jax.jit(Z.contact_zone, static_argnames=("capacity",))(adj, inc, 0, capacity=16)
    assert bool(z.overflow) and int(z.count) > 16
    with pytest.raises(CollisionError, match="overflowed"):
        z.to_numpy()
    assert np.isnan(float(Z.zone_area(m.nodes, tri, z)))
    with pytest.warns(UserWarning, match="recompiling with capacity=512"):  # at once above the bound: 288 facets
        z2 = Z.find_zones(adj, inc, [0], capacity=16)
    assert not bool(z2.overflow) and int(z2.count) == tri.shape[0]  # the whole closed surface, no contour
    assert int(z2.boundary_count) == 0 and int(z2.n_zones) == 1
    with pytest.raises(CollisionError, match="max_capacity"):
        Z.find_zones(adj, inc, [0], capacity=16, max_capacity=32)


def test_callable_predicate_jit_and_vmap():
    m = mesh.box(4, 4, 2)
    tri = m.surface
    adj = Z.adjacency(tri, m.n_nodes)
    rng = np.random.default_rng(3)
    inc = rng.random((3, tri.shape[0])) < 0.7
    f = jax.jit(jax.vmap(lambda p: Z.contact_zone(adj, lambda ids: p[ids], 5, capacity=256)))
    zs = f(jnp.asarray(inc))
    for b in range(3):
        ref, _ = Z.reference_zones(tri, inc[b], [5])
        np.testing.assert_array_equal(np.sort(np.asarray(zs.facets[b])[: int(zs.count[b])]), ref)


def test_flat_punch_contact_area_is_pi_a_squared():
    # a flat punch of radius a pressed 0.1 mm into the top face of a flat block (rigid geometry):
    # the centroid rule's area is π a² within the facets the rim cuts, the vertex rule's is larger
    h, n, a = 0.0025, 24, 0.02
    m = mesh.box(n, n, 1, size=(n * h, n * h, 0.01))
    x = jnp.asarray(m.nodes)
    punch = tools.FlatPunch(center=[0.03, 0.03, 0.01 - 1e-4], axis=[0.0, 0.0, -1.0], radius=a, height=0.01)
    adj = Z.adjacency(m.surface, m.n_nodes)
    exact = np.pi * a * a
    rim = 2 * np.pi * a * h  # the band of facets the rim crosses
    inc = np.asarray(Z.tool_contact_facets(punch, x, m.surface, where="centroid"))
    z = Z.find_zones(adj, inc, [int(np.nonzero(inc)[0][0])], capacity=1024)
    assert int(z.n_zones) == 1 and int(z.count) == int(inc.sum())
    centroid = float(Z.zone_area(x, m.surface, z))
    # the vertex rule, every zone at once, seeded by the penetrating top vertices and evaluating
    # the tool on the zone and its border only
    top = np.nonzero(np.asarray(m.nodes)[:, 2] > 0.01 - 1e-9)[0]
    zt = jax.jit(Z.tool_contact_zones, static_argnames=("capacity",))(adj, punch, x, jnp.asarray(top), capacity=1024)
    assert not bool(zt.overflow) and int(zt.n_zones) == 1
    vertices = float(Z.zone_area(x, m.surface, zt))
    # measured (h / a = 0.0625, 0.125, 0.25): centroid rule −0.03 %, −0.03 %, −0.5 % of π a²;
    # vertex rule +5 %, +9 %, +15 % (about 0.4 × the rim band 2π a h)
    assert abs(centroid - exact) < 0.05 * rim
    assert exact + 0.2 * rim < vertices < exact + 0.6 * rim


def test_adjacency_input_errors():
    with pytest.raises(CollisionError, match="expected \\(F, 3\\)"):
        Z.adjacency(np.zeros((0, 3), int))
    with pytest.raises(CollisionError, match="repeated vertex"):
        Z.adjacency(np.array([[0, 1, 1]]))
    adj = Z.adjacency(np.array([[0, 1, 2], [0, 2, 3]]))
    np.testing.assert_array_equal(np.asarray(adj.neighbors), [[-1, -1, 1], [0, -1, -1]])  # across edges (2, 0) and (0, 2)
    assert sorted(map(tuple, np.asarray(adj.boundary_edges).tolist())) == [(0, 1), (1, 2), (2, 3), (3, 0)]
    with pytest.raises(CollisionError, match="in_contact has shape"):
        Z.contact_zone(adj, np.ones(3, bool), 0, capacity=4)
