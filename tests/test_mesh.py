"""Mesh generators and the validation in tissuejax.mesh."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from tissuejax.mesh import (
    BEAM_RESOLUTIONS,
    Mesh,
    MeshError,
    SurfaceMesh,
    beam,
    box,
    cylinder,
    layered_slab,
    sphere_cap,
    thigh,
    validate_tets,
)


def euler_characteristic(mesh: Mesh) -> int:
    s = mesh.surface_mesh()
    return s.nodes.shape[0] - s.edges().shape[0] + s.triangles.shape[0]


def assert_valid_volume_mesh(mesh: Mesh) -> None:
    vol = mesh.volumes()
    assert np.all(vol > 0)
    s = mesh.surface_mesh()
    assert s.is_closed()
    # outward orientation: the divergence-theorem volume equals the tet volume sum
    assert s.signed_volume() == pytest.approx(vol.sum(), rel=1e-12)


# ----------------------------------------------------------------------------------------
# generators
@pytest.mark.parametrize("res, n_nodes, n_tets", [("base", 525, 1920), ("r2", 3321, 15360)])
def test_beam_counts_volume_and_closed_surface(res, n_nodes, n_tets):
    m = beam(res)
    assert (m.n_nodes, m.n_tets) == (n_nodes, n_tets)
    assert np.all(m.volumes() > 0)
    assert m.total_volume() == pytest.approx(0.1 * 0.02 * 0.02, rel=1e-12)
    assert_valid_volume_mesh(m)
    assert euler_characteristic(m) == 2
    assert m.nodes.dtype == np.float64 and m.tets.dtype == np.int64 and m.regions.dtype == np.int32


def test_beam_node_ordering_and_node_sets():
    nx, ny, nz = BEAM_RESOLUTIONS["base"]
    m = beam("base")
    i, j, k = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij")
    idx = i + (nx + 1) * (j + (ny + 1) * k)
    expected = np.stack([0.1 * i / nx, 0.02 * j / ny, 0.02 * k / nz], axis=-1)
    np.testing.assert_allclose(m.nodes[idx], expected, rtol=0, atol=1e-15)
    assert np.array_equal(m.node_sets["clamp"], np.sort(idx[0].ravel()))
    assert np.array_equal(m.node_sets["tip"], np.sort(idx[-1].ravel()))
    with pytest.raises(KeyError, match="unknown beam resolution"):
        beam("r3")


def test_mesh_fields_consistent():
    m = box(3, 2, 2, size=(0.03, 0.02, 0.02))
    # edges unique, sorted, lexicographic
    assert np.all(m.edges[:, 0] < m.edges[:, 1])
    assert np.array_equal(m.edges, np.unique(m.edges, axis=0))
    # Euler for a 3-ball: V - E + F - T = 1
    faces = np.unique(np.sort(m.tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]].reshape(-1, 3), axis=1), axis=0)
    assert m.n_nodes - m.edges.shape[0] + faces.shape[0] - m.n_tets == 1
    assert m.regions.shape == (m.n_tets,) and m.region_names == ("default",)


def test_box_euler_and_faces():
    m = box(2, 3, 4, size=(0.2, 0.3, 0.4), origin=(1.0, -1.0, 0.5))
    assert_valid_volume_mesh(m)
    assert euler_characteristic(m) == 2
    assert m.total_volume() == pytest.approx(0.2 * 0.3 * 0.4, rel=1e-12)
    assert np.allclose(m.nodes[m.node_sets["xmax"], 0], 1.2)
    assert np.allclose(m.nodes[m.node_sets["zmin"], 2], 0.5)


def test_cylinder_volume_converges_from_below():
    r, h = 0.02, 0.05
    exact = np.pi * r**2 * h
    errors = []
    for n in (4, 8, 16):
        m = cylinder(r, h, n_xy=n, n_z=2)
        assert_valid_volume_mesh(m)
        assert euler_characteristic(m) == 2
        v = m.total_volume()
        assert v < exact  # inscribed polygon
        errors.append((exact - v) / exact)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.01
    m = cylinder(r, h, n_xy=8, n_z=3)
    rr = np.hypot(m.nodes[:, 0], m.nodes[:, 1])
    np.testing.assert_allclose(rr[m.node_sets["side"]], r, rtol=1e-12)
    assert np.allclose(m.nodes[m.node_sets["top"], 2], h)


def test_layered_slab_regions_follow_layers():
    layers = [("skin", 0.002, 1), ("fat", 0.005, 2), ("muscle", 0.010, 3)]
    m = layered_slab((0.04, 0.03), layers, n_xy=(4, 3), origin=(0.0, 0.0, -0.01))
    assert m.region_names == ("skin", "fat", "muscle")
    assert_valid_volume_mesh(m)
    assert euler_characteristic(m) == 2
    zc = m.nodes[m.tets][:, :, 2].mean(axis=1)
    z0 = -0.01
    for k, (name, t, n) in enumerate(layers):
        sel = m.regions == k
        assert np.count_nonzero(sel) == 6 * 4 * 3 * n, name
        assert np.all((zc[sel] > z0) & (zc[sel] < z0 + t)), name
        z0 += t
    assert m.total_volume() == pytest.approx(0.04 * 0.03 * 0.017, rel=1e-12)
    assert np.allclose(m.nodes[m.node_sets["top"], 2], 0.007)
    with pytest.raises(MeshError, match="at least one layer"):
        layered_slab((1, 1), [])


def _surface_nodes_on(m: Mesh, radii, length) -> bool:
    p = m.nodes[m.surface_nodes()]
    rr = np.hypot(p[:, 0], p[:, 1])
    on = np.isclose(p[:, 2], 0.0, atol=1e-12) | np.isclose(p[:, 2], length, atol=1e-12)
    for r in radii:
        on |= np.isclose(rr, r, rtol=1e-9)
    return bool(np.all(on))


def test_thigh_regions_and_node_sets():
    m = thigh(n_core=2, n_tissue=3, n_z=3)
    assert m.region_names == ("bone", "tissue", "skin")
    assert set(np.unique(m.regions).tolist()) == {0, 1, 2}
    assert_valid_volume_mesh(m)
    assert euler_characteristic(m) == 2
    # conforming core/annulus interface: no interior face leaks into the boundary
    assert _surface_nodes_on(m, [0.075], 0.20)
    rr = np.hypot(m.nodes[:, 0], m.nodes[:, 1])
    np.testing.assert_allclose(rr[m.node_sets["skin"]], 0.075, rtol=1e-9)
    assert np.all(rr[m.node_sets["bone"]] <= 0.015 * (1 + 1e-9))
    np.testing.assert_allclose(rr[m.node_sets["bone_surface"]], 0.015, rtol=1e-9)
    # bone tets lie inside the bone radius, tissue tets between bone and skin, skin tets in
    # the outer 2 mm (judged by the radii of their nodes)
    rt = rr[m.tets]
    tol = 1e-9
    assert np.all(rt[m.regions == 0] <= 0.015 + tol)
    assert np.all((rt[m.regions == 1] >= 0.015 - tol) & (rt[m.regions == 1] <= 0.073 + tol))
    assert np.all(rt[m.regions == 2] >= 0.073 - tol)
    # the volume lies below (inscribed polygons) but close to the cylinder
    exact = np.pi * 0.075**2 * 0.20
    assert 0.95 * exact < m.total_volume() < exact


def test_thigh_without_bone_is_a_tube():
    m = thigh(n_core=2, n_tissue=3, n_z=3, include_bone=False)
    assert 0 not in np.unique(m.regions)
    s = m.surface_mesh()
    assert s.is_closed()
    assert euler_characteristic(m) == 0  # a tube's surface is a torus
    assert s.signed_volume() == pytest.approx(m.total_volume(), rel=1e-12)
    assert np.all(m.volumes() > 0)
    assert _surface_nodes_on(m, [0.015, 0.075], 0.20)
    rr = np.hypot(m.nodes[:, 0], m.nodes[:, 1])
    assert rr.min() == pytest.approx(0.015, rel=1e-9)  # core interior nodes dropped
    np.testing.assert_allclose(rr[m.node_sets["bone_surface"]], 0.015, rtol=1e-9)
    # the inner hole surface is part of the boundary
    assert np.all(np.isin(m.node_sets["bone_surface"], m.surface_nodes()))


def test_thigh_without_skin():
    m = thigh(n_core=1, n_tissue=2, n_z=2, skin_thickness=0.0)
    assert set(np.unique(m.regions).tolist()) == {0, 1}
    assert_valid_volume_mesh(m)


# ----------------------------------------------------------------------------------------
# validation
def _unit_tets():
    m = box(2, 1, 1)
    return m.nodes.copy(), m.tets.copy()


def test_non_finite_coordinates_name_the_node():
    nodes, tets = _unit_tets()
    nodes[3, 1] = np.nan
    with pytest.raises(MeshError, match=r"node 3 has non-finite coordinates"):
        Mesh.from_tets(nodes, tets)
    nodes[3, 1] = np.inf
    with pytest.raises(MeshError, match=r"node 3 has non-finite"):
        validate_tets(nodes, tets)


def test_zero_volume_tet_is_named():
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]], dtype=float)
    tets = np.array([[0, 1, 2, 3], [0, 1, 4, 2]])  # second one is flat (z = 0)
    with pytest.raises(MeshError, match=r"tetrahedron 1 .*zero volume"):
        Mesh.from_tets(nodes, tets)


def test_consistently_inverted_mesh_is_reoriented():
    nodes, tets = _unit_tets()
    with pytest.warns(UserWarning, match="negatively oriented"):
        m = Mesh.from_tets(nodes, tets[:, [1, 0, 2, 3]])
    assert np.all(m.volumes() > 0)
    assert m.total_volume() == pytest.approx(1.0, rel=1e-12)
    assert_valid_volume_mesh(m)


def test_partly_inverted_mesh_names_first_bad_tet():
    nodes, tets = _unit_tets()
    tets[[4, 9]] = tets[[4, 9]][:, [1, 0, 2, 3]]
    with pytest.raises(MeshError, match=r"2 of 12 tetrahedra are inverted.*first tetrahedron 4"):
        Mesh.from_tets(nodes, tets)


def test_index_out_of_range_and_repeated_node():
    nodes, tets = _unit_tets()
    bad = tets.copy()
    bad[2, 1] = nodes.shape[0] + 5
    with pytest.raises(MeshError, match=r"tetrahedron 2 references node indices .*outside 0\.\.11"):
        Mesh.from_tets(nodes, bad)
    bad = tets.copy()
    bad[5, 0] = -1
    with pytest.raises(MeshError, match=r"tetrahedron 5 references"):
        Mesh.from_tets(nodes, bad)
    bad = tets.copy()
    bad[7, 3] = bad[7, 0]
    with pytest.raises(MeshError, match=r"tetrahedron 7 repeats a node"):
        Mesh.from_tets(nodes, bad)


def test_unreferenced_nodes_dropped_and_remapped():
    nodes, tets = _unit_tets()
    extra = np.array([[5.0, 5.0, 5.0], [-3.0, 2.0, 1.0]])
    # put one stray node first and one in the middle, so every index shifts
    all_nodes = np.concatenate([extra[:1], nodes[:6], extra[1:], nodes[6:]])
    old_to_new = np.concatenate([np.arange(1, 7), np.arange(8, 14)])
    regions = np.arange(tets.shape[0]) % 2
    with pytest.warns(UserWarning, match="dropped 2 nodes"):
        m = Mesh.from_tets(all_nodes, old_to_new[tets], regions, ("a", "b"), node_sets={"s": [0, 1, 7, 8]})
    assert np.array_equal(m.nodes, nodes)
    assert np.array_equal(m.tets, tets)
    assert np.array_equal(m.regions, regions)
    assert np.array_equal(m.node_sets["s"], [0, 6])  # stray nodes 0 and 7 removed
    ref = Mesh.from_tets(nodes, tets)
    assert np.array_equal(m.surface, ref.surface) and np.array_equal(m.edges, ref.edges)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(MeshError, match="not referenced"):
            validate_tets(all_nodes, old_to_new[tets], drop_unreferenced=False)


def test_empty_inputs_raise():
    with pytest.raises(MeshError, match=r"empty \(no nodes\)"):
        Mesh.from_tets(np.zeros((0, 3)), np.zeros((0, 4), dtype=int))
    nodes, _ = _unit_tets()
    with pytest.raises(MeshError, match="no tetrahedra"):
        Mesh.from_tets(nodes, np.zeros((0, 4), dtype=int))
    with pytest.raises(MeshError, match=r"expected \(N, 3\)"):
        Mesh.from_tets(nodes[:, :2], np.array([[0, 1, 2, 3]]))
    with pytest.raises(MeshError, match=r"expected \(T, 4\)"):
        Mesh.from_tets(nodes, np.array([[0, 1, 2]]))
    with pytest.raises(MeshError, match="regions has 1 entries"):
        Mesh.from_tets(*_unit_tets(), regions=[0])
    with pytest.raises(MeshError, match="region names"):
        Mesh.from_tets(*_unit_tets(), regions=np.arange(12) % 3, region_names=("a", "b"))


def test_surface_mesh_validation():
    nodes = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    tri = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    s = SurfaceMesh.from_triangles(nodes, tri)
    assert s.is_closed() and s.signed_volume() == pytest.approx(1 / 6)
    with pytest.raises(MeshError, match=r"surface triangle 1 references nodes .*outside 0\.\.3"):
        SurfaceMesh.from_triangles(nodes, np.array([[0, 2, 1], [0, 1, 4]]))
    flat = np.concatenate([nodes, [[2.0, 0.0, 0.0]]])
    with pytest.raises(MeshError, match=r"surface triangle 1 .*zero area"):
        SurfaceMesh.from_triangles(flat, np.array([[0, 2, 1], [0, 1, 4]]))
    with pytest.raises(MeshError, match="no triangles"):
        SurfaceMesh.from_triangles(nodes, np.zeros((0, 3), dtype=int))
    assert not SurfaceMesh.from_triangles(nodes, tri[:3]).is_closed()


def test_generator_argument_errors():
    with pytest.raises(MeshError, match="at least one cell"):
        box(0, 1, 1)
    with pytest.raises(MeshError, match="positive"):
        cylinder(-1.0, 1.0)
    with pytest.raises(MeshError, match="bone_radius < outer_radius"):
        thigh(bone_radius=0.1, outer_radius=0.05)


def test_sphere_cap_is_a_valid_graded_quarter_cap_facing_either_way():
    """The quarter cap: positive tets, a closed outward surface, the curved face on the sphere,
    the far face flat at the height, the node sets; "down" is the mirror image of "up"."""
    R, rc, H, o = 5e-3, 4e-3, 6e-3, np.array([1e-3, -2e-3, 3e-3])
    up = sphere_cap(R, rc, H, 1e-3, n_fine=4, growth=1.5, n_theta=3, origin=o)
    down = sphere_cap(R, rc, H, 1e-3, n_fine=4, growth=1.5, n_theta=3, origin=o, facing="down")
    for m, sign in ((up, 1.0), (down, -1.0)):
        assert_valid_volume_mesh(m)
        assert euler_characteristic(m) == 2
        X = m.nodes - o
        cap, base = m.node_sets["cap"], m.node_sets["base"]
        np.testing.assert_allclose(np.linalg.norm(X[cap] - [0.0, 0.0, -sign * R], axis=1), R, rtol=1e-12)
        np.testing.assert_allclose(X[base, 2], -sign * H, atol=1e-15)
        assert np.all(sign * X[:, 2] <= 1e-15) and np.all(sign * X[:, 2] >= -H - 1e-15)
        (apex,) = m.node_sets["apex"]
        np.testing.assert_allclose(X[apex], 0.0, atol=1e-15)
        assert np.all(X[m.node_sets["x0"], 0] == 0.0) and np.all(X[m.node_sets["y0"], 1] == 0.0)
        np.testing.assert_allclose(np.hypot(X[m.node_sets["outer"], 0], X[m.node_sets["outer"], 1]), rc, rtol=1e-12)
        np.testing.assert_allclose(X[m.node_sets["axis"], :2], 0.0, atol=1e-15)
        # graded toward the apex: the first radial cells are the fine ones, the last ends at rc
        r = np.unique(np.round(np.hypot(X[cap, 0], X[cap, 1]), 12))
        np.testing.assert_allclose(r[:5], np.linspace(0.0, 1e-3, 5), atol=1e-12)
        assert r[-1] == pytest.approx(rc)
    np.testing.assert_allclose(down.nodes - o, (up.nodes - o) * [1.0, 1.0, -1.0], atol=1e-15)
    # the volume lies below (inscribed polygons, chords in r) but close to the exact quarter cap
    exact = 0.25 * np.pi * (rc**2 * H - R * rc**2 + 2.0 * (R**3 - (R**2 - rc**2) ** 1.5) / 3.0)
    fine = sphere_cap(R, rc, H, 1e-3, n_fine=4, growth=1.2, n_theta=12)
    assert 0.99 * exact < fine.total_volume() < exact
    with pytest.raises(MeshError, match="cap_radius < radius"):
        sphere_cap(R, R, H, 1e-3)
    with pytest.raises(MeshError, match="sag"):
        sphere_cap(R, rc, 1e-3, 5e-4)
    with pytest.raises(MeshError, match="facing"):
        sphere_cap(R, rc, H, 1e-3, facing="left")
    with pytest.raises(MeshError, match="fine_extent"):
        sphere_cap(R, rc, H, 5e-3)
