"""Mesh and surface import/export (tissuejax.mesh.io) through meshio."""

from __future__ import annotations

import os
import warnings

import meshio
import numpy as np
import pytest

from tissuejax import atomic
from tissuejax.mesh import io as tio
from tissuejax.mesh import Mesh, MeshError, box, layered_slab, thigh

LAYERS = [("skin", 0.002, 1), ("fat", 0.004, 2), ("muscle", 0.006, 2)]


@pytest.fixture(scope="module")
def slab() -> Mesh:
    return layered_slab((0.03, 0.02), LAYERS, n_xy=(3, 2), origin=(0.001, -0.002, 0.0))


def _files(d) -> list[str]:
    return sorted(os.listdir(d))


def _assert_same_mesh(a: Mesh, b: Mesh, *, exact_nodes: bool = True) -> None:
    if exact_nodes:
        assert np.array_equal(a.nodes, b.nodes)
    else:
        np.testing.assert_allclose(a.nodes, b.nodes, rtol=0, atol=1e-12)
    assert np.array_equal(a.tets, b.tets)
    assert np.array_equal(a.regions, b.regions)
    assert np.array_equal(a.surface, b.surface)
    assert a.nodes.dtype == np.float64 and a.tets.dtype == np.int64 and a.regions.dtype == np.int32


# ----------------------------------------------------------------------------------------
# volume round trips
@pytest.mark.parametrize(
    "name, file_format, names_kept",
    [
        ("slab.vtu", None, False),
        ("slab.msh", None, True),  # Gmsh 2.2 ascii
        ("slab41.msh", "gmsh", True),  # Gmsh 4.1
        ("slab.vtk", None, False),
        ("slab.mesh", None, False),  # Medit ascii
        ("slab.meshb", None, False),  # Medit binary
        ("slab.inp", None, True),  # Abaqus
        ("slab.xdmf", None, False),
    ],
)
def test_volume_round_trip(tmp_path, slab, name, file_format, names_kept):
    out = tio.write_mesh(tmp_path / "sub" / name, slab, file_format=file_format)
    assert out == tmp_path / "sub" / name and out.is_file()
    assert _files(tmp_path / "sub") == [name]  # no temporary or side files
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a clean file reads without warnings
        back = tio.read_mesh(out, file_format=file_format)
    _assert_same_mesh(back, slab)  # every format here writes full double precision
    if names_kept:
        assert back.region_names == slab.region_names
    else:
        assert back.region_names == ("region0", "region1", "region2")
        named = tio.read_mesh(out, region_names=["skin", "fat", "muscle"])
        assert named.region_names == slab.region_names


def test_gmsh22_file_is_ascii_with_physical_groups(tmp_path, slab):
    p = tio.write_mesh(tmp_path / "a.msh", slab)
    text = p.read_text()
    assert text.startswith("$MeshFormat\n2.2 0 8")
    assert "$PhysicalNames" in text and '3 1 "skin"' in text and '3 3 "muscle"' in text
    m = meshio.read(p)
    assert np.array_equal(m.cell_data["gmsh:physical"][0], slab.regions + 1)
    # region_key picks another tag array: the geometrical tags are the same here
    back = tio.read_mesh(p, region_key="gmsh:geometrical")
    assert np.array_equal(back.regions, slab.regions)
    with pytest.raises(MeshError, match=r"no cell data 'nope'.*gmsh:physical"):
        tio.read_mesh(p, region_key="nope")


def test_gmsh_point_and_cell_data_survive_ascii(tmp_path, slab):
    # meshio's ascii Gmsh writer prints NumPy >= 2 scalars as "np.float64(...)"; write_mesh
    # works around it, so the data must read back exactly
    rng = np.random.default_rng(0)
    u = rng.normal(size=(slab.n_nodes, 3))
    e = rng.uniform(1e3, 1e5, size=slab.n_tets)
    for fmt in ("gmsh22", "gmsh"):
        p = tio.write_mesh(tmp_path / f"d-{fmt}.msh", slab, point_data={"u": u}, cell_data={"E": e}, file_format=fmt)
        m = meshio.read(p)
        assert np.array_equal(m.point_data["u"], u)
        assert np.array_equal(m.cell_data["E"][0], e)
        _assert_same_mesh(tio.read_mesh(p), slab)


def test_vtu_data_and_argument_checks(tmp_path, slab):
    u = np.arange(slab.n_nodes * 3, dtype=float).reshape(-1, 3)
    p = tio.write_mesh(tmp_path / "d.vtu", slab, point_data={"u": u}, cell_data={"E": np.ones(slab.n_tets)})
    m = meshio.read(p)
    assert np.array_equal(m.point_data["u"], u) and np.array_equal(m.cell_data["region"][0], slab.regions)
    with pytest.raises(MeshError, match=r"point_data 'u' has shape \(3,\)"):
        tio.write_mesh(tmp_path / "x.vtu", slab, point_data={"u": np.zeros(3)})
    with pytest.raises(MeshError, match=r"cell_data 'E' has shape"):
        tio.write_mesh(tmp_path / "x.vtu", slab, cell_data={"E": np.zeros(slab.n_tets + 1)})
    with pytest.raises(MeshError, match="reserved"):
        tio.write_mesh(tmp_path / "x.vtu", slab, cell_data={"region": np.zeros(slab.n_tets)})
    with pytest.raises(MeshError, match=r"unknown mesh file extension '\.foo'"):
        tio.write_mesh(tmp_path / "x.foo", slab)
    assert _files(tmp_path) == ["d.vtu"]


def test_empty_region_and_names_kept_by_gmsh(tmp_path):
    m = thigh(n_core=1, n_tissue=2, n_z=2, include_bone=False)  # region 0 (bone) is empty
    assert 0 not in m.regions
    back = tio.read_mesh(tio.write_mesh(tmp_path / "t.msh", m))
    assert back.region_names == ("bone", "tissue", "skin")
    _assert_same_mesh(back, m)


def test_abaqus_node_sets_and_gmsh_surface_groups(tmp_path, slab):
    back = tio.read_mesh(tio.write_mesh(tmp_path / "a.inp", slab))
    for name in ("top", "bottom", "xmin"):
        assert np.array_equal(back.node_sets[name], slab.node_sets[name])
    # a named physical surface in a Gmsh file becomes a node set
    top = slab.surface[np.all(np.isin(slab.surface, slab.node_sets["top"]), axis=1)]
    mm = meshio.Mesh(
        slab.nodes,
        [("tetra", slab.tets), ("triangle", top), ("vertex", np.array([[0]]))],
        cell_data={"gmsh:physical": [slab.regions + 11, np.full(len(top), 5), np.array([9])], "gmsh:geometrical": [slab.regions + 1, np.full(len(top), 1), np.array([1])]},
        field_data={"tissue": np.array([11, 3]), "lid": np.array([5, 2]), "corner": np.array([9, 0])},
    )
    meshio.write(tmp_path / "g.msh", mm, file_format="gmsh22", binary=False)
    g = tio.read_mesh(tmp_path / "g.msh")
    assert np.array_equal(g.node_sets["lid"], slab.node_sets["top"])
    assert np.array_equal(g.node_sets["corner"], [0])
    # tags 11, 12, 13 -> 0, 1, 2; only 11 is named
    assert np.array_equal(g.regions, slab.regions)
    assert g.region_names == ("tissue", "region12", "region13")
    assert tio.read_mesh(tmp_path / "g.msh", region_names={12: "b"}).region_names == ("tissue", "b", "region13")
    with pytest.raises(MeshError, match="2 region names given for 3 region tags"):
        tio.read_mesh(tmp_path / "g.msh", region_names=["a", "b"])


def test_gmsh41_physical_volumes_in_blocks(tmp_path, slab):
    # what Gmsh itself writes: one element block per volume entity, physical tags in $Entities
    order = np.argsort(slab.regions, kind="stable")
    blocks = [("tetra", slab.tets[slab.regions == k]) for k in range(3)]
    tag = [np.full(len(b[1]), k + 1) for k, b in enumerate(blocks)]
    node_region = np.zeros(slab.n_nodes, dtype=int)
    node_region[slab.tets[order].ravel()] = np.repeat(slab.regions[order], 4)  # last (highest) region wins
    assert set(np.unique(node_region)) == {0, 1, 2}
    mm = meshio.Mesh(
        slab.nodes,
        blocks,
        point_data={"gmsh:dim_tags": np.stack([np.full(slab.n_nodes, 3), node_region + 1], axis=1)},
        cell_data={"gmsh:physical": [t + 100 for t in tag], "gmsh:geometrical": tag},
        field_data={name: np.array([k + 101, 3]) for k, name in enumerate(slab.region_names)},
    )
    meshio.write(tmp_path / "g41.msh", mm, file_format="gmsh", binary=True)
    g = tio.read_mesh(tmp_path / "g41.msh")
    assert g.region_names == slab.region_names
    assert np.array_equal(g.nodes, slab.nodes)
    assert np.array_equal(g.tets, slab.tets[order]) and np.array_equal(g.regions, slab.regions[order])


def test_untagged_file_has_default_region(tmp_path):
    b = box(2, 2, 1, size=(0.02, 0.02, 0.01))
    meshio.write(tmp_path / "plain.vtu", meshio.Mesh(b.nodes, [("tetra", b.tets)]))
    back = tio.read_mesh(tmp_path / "plain.vtu")
    assert back.region_names == ("default",) and np.all(back.regions == 0)
    _assert_same_mesh(back, b)


def test_mesh_meshio_helpers(slab):
    m = tio.mesh_to_meshio(slab)
    assert m.cells[0].type == "tetra" and np.array_equal(m.cell_data["region"][0], slab.regions)
    back = tio.mesh_from_meshio(m, region_names=slab.region_names)
    _assert_same_mesh(back, slab)
    assert back.region_names == slab.region_names


# ----------------------------------------------------------------------------------------
# hexahedra
def _hex_grid(nx, ny, nz, xs=None):
    b = box(nx, ny, nz, size=(0.03, 0.02, 0.01))
    nodes = b.nodes.copy()
    if xs is not None:  # non-uniform x spacing
        i = np.rint(nodes[:, 0] / 0.03 * nx).astype(int)
        nodes[:, 0] = xs[i]

    def nid(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    I, J, K = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    hexes = np.stack(
        [nid(I, J, K), nid(I + 1, J, K), nid(I + 1, J + 1, K), nid(I, J + 1, K), nid(I, J, K + 1), nid(I + 1, J, K + 1), nid(I + 1, J + 1, K + 1), nid(I, J + 1, K + 1)],
        axis=1,
    )  # VTK order
    return b, nodes, hexes


def test_hexahedra_are_kuhn_split(tmp_path):
    xs = np.array([0.0, 0.004, 0.012, 0.03])
    b, nodes, hexes = _hex_grid(3, 2, 2, xs)
    tags = np.arange(len(hexes)) % 2 + 7
    meshio.write(tmp_path / "h.vtu", meshio.Mesh(nodes, [("hexahedron", hexes)], cell_data={"region": [tags]}))
    with pytest.warns(UserWarning, match="split 12 hexahedra into 72 tetrahedra"):
        m = tio.read_mesh(tmp_path / "h.vtu")
    assert m.n_tets == 6 * len(hexes)
    assert np.all(m.volumes() > 0)
    assert m.total_volume() == pytest.approx(0.03 * 0.02 * 0.01, rel=1e-12)
    # hexahedron h -> tets 6h..6h+5, each with the hexahedron's volume and tag
    hv = np.diff(xs)[np.arange(len(hexes)) // 4] * 0.01 * 0.005
    np.testing.assert_allclose(m.volumes().reshape(-1, 6).sum(axis=1), hv, rtol=1e-12)
    assert np.array_equal(m.regions, np.repeat(tags - 7, 6))
    assert m.surface_mesh().is_closed()
    # the same tetrahedra as the box generator (same split)
    assert np.array_equal(np.unique(np.sort(m.tets, axis=1), axis=0), np.unique(np.sort(b.tets, axis=1), axis=0))


def test_mirrored_hexahedra_are_reoriented(tmp_path):
    _, nodes, hexes = _hex_grid(2, 1, 1)
    mirrored = hexes[:, [0, 3, 2, 1, 4, 7, 6, 5]]  # left-handed ordering
    with pytest.warns(UserWarning) as rec:
        m = tio.mesh_from_meshio(meshio.Mesh(nodes, [("hexahedron", mirrored)]))
    assert any("negatively oriented" in str(w.message) for w in rec)
    assert np.all(m.volumes() > 0) and m.total_volume() == pytest.approx(6e-6, rel=1e-12)


def test_inconsistent_or_collapsed_hexahedra_raise():
    _, nodes, hexes = _hex_grid(3, 2, 2)
    bad = hexes.copy()
    bad[1] = bad[1][[1, 2, 3, 0, 5, 6, 7, 4]]  # same cell, local frame rotated about z
    with pytest.raises(MeshError, match="not consistently ordered.*non-matching diagonals"):
        tio.mesh_from_meshio(meshio.Mesh(nodes, [("hexahedron", bad)]))
    bad = hexes.copy()
    bad[2, 3] = bad[2, 0]
    with pytest.raises(MeshError, match="hexahedron 2 repeats a node"):
        tio.mesh_from_meshio(meshio.Mesh(nodes, [("hexahedron", bad)]))


# ----------------------------------------------------------------------------------------
# read errors
def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.vtu"):
        tio.read_mesh(tmp_path / "nope.vtu")
    with pytest.raises(FileNotFoundError, match="nope.stl"):
        tio.read_surface(tmp_path / "nope.stl")


def test_unknown_extension_and_unreadable_file(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    with pytest.raises(MeshError, match=r"unknown mesh file extension '\.xyz'; supported: \.msh .*\.vtu"):
        tio.read_mesh(tmp_path / "a.xyz")
    with pytest.raises(MeshError, match=r"unknown mesh file extension"):
        tio.read_surface(tmp_path / "a.xyz")
    (tmp_path / "bad.vtu").write_text("not xml")
    with pytest.raises(MeshError, match=r"could not read .*bad\.vtu \(as vtu"):
        tio.read_mesh(tmp_path / "bad.vtu")
    (tmp_path / "bad.msh").write_text("$MeshFormat\n9.9 0 8\n")
    with pytest.raises(MeshError, match=r"could not read .*bad\.msh \(as gmsh"):
        tio.read_mesh(tmp_path / "bad.msh")
    with pytest.raises(MeshError, match="is a directory"):
        tio.read_mesh(tmp_path)


def test_surface_only_file_rejected_by_read_mesh(tmp_path, slab):
    s = slab.surface_mesh()
    meshio.write(tmp_path / "s.vtu", meshio.Mesh(s.nodes, [("triangle", s.triangles)]))
    with pytest.raises(MeshError, match=r"contains only surface cells \(triangle: 124 cells\).*read_surface.*gmsh -3"):
        tio.read_mesh(tmp_path / "s.vtu")
    tio.write_surface(tmp_path / "s.stl", s)
    with pytest.raises(MeshError, match="contains only surface cells"):
        tio.read_mesh(tmp_path / "s.stl")


@pytest.mark.parametrize("cell_type, n_nodes", [("tetra10", 10), ("wedge", 6), ("pyramid", 5), ("hexahedron20", 20)])
def test_unsupported_volume_cells(tmp_path, cell_type, n_nodes):
    pts = np.random.default_rng(1).random((n_nodes + 1, 3))
    cells = [("tetra", np.array([[0, 1, 2, 3]])), (cell_type, np.tile(np.arange(n_nodes), (2, 1)))]
    meshio.write(tmp_path / "u.vtu", meshio.Mesh(pts, cells))
    with pytest.raises(MeshError, match=rf"unsupported volume cell type\(s\) \({cell_type}: 2 cells\).*linear tetrahedra.*-order 1"):
        tio.read_mesh(tmp_path / "u.vtu")


def test_empty_meshes(tmp_path):
    (tmp_path / "zero.vtu").write_bytes(b"")
    with pytest.raises(MeshError, match=r"empty \(0 bytes\)"):
        tio.read_mesh(tmp_path / "zero.vtu")
    meshio.write(tmp_path / "pts.mesh", meshio.Mesh(np.random.default_rng(2).random((4, 3)), []))
    with pytest.raises(MeshError, match=r"the mesh is empty \(4 points, no tetrahedra\)"):
        tio.read_mesh(tmp_path / "pts.mesh")
    (tmp_path / "none.msh").write_text("$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n0\n$EndNodes\n$Elements\n0\n$EndElements\n")
    with pytest.raises(MeshError, match="empty"):
        tio.read_mesh(tmp_path / "none.msh")
    with pytest.raises(MeshError, match="the mesh is empty"):
        tio.mesh_from_meshio(meshio.Mesh(np.zeros((0, 3)), [("tetra", np.zeros((0, 4), dtype=int))]))


def test_two_dimensional_points(tmp_path):
    p2 = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    meshio.write(tmp_path / "flat.mesh", meshio.Mesh(p2, [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(MeshError, match=r"points are 2-D \(3, 2\).*3-D"):
        tio.read_mesh(tmp_path / "flat.mesh")
    with pytest.raises(MeshError, match=r"points are 2-D"):
        tio.read_surface(tmp_path / "flat.mesh")
    with pytest.raises(MeshError, match=r"points are 2-D"):
        tio.mesh_from_meshio(meshio.Mesh(p2, [("triangle", np.array([[0, 1, 2]]))]))


def test_invalid_elements_are_caught_by_mesh_validation(tmp_path):
    b = box(2, 1, 1, size=(0.02, 0.01, 0.01))
    tets = b.tets.copy()
    tets[3] = tets[3][[1, 0, 2, 3]]
    meshio.write(tmp_path / "inv.vtu", meshio.Mesh(b.nodes, [("tetra", tets)]))
    with pytest.raises(MeshError, match="first tetrahedron 3"):
        tio.read_mesh(tmp_path / "inv.vtu")
    nodes = b.nodes.copy()
    nodes[5] = np.nan
    meshio.write(tmp_path / "nan.vtu", meshio.Mesh(nodes, [("tetra", b.tets)]))
    with pytest.raises(MeshError, match="node 5 has non-finite"):
        tio.read_mesh(tmp_path / "nan.vtu")
    # stray nodes (e.g. CAD points) are dropped with a warning
    meshio.write(tmp_path / "extra.vtu", meshio.Mesh(np.vstack([b.nodes, [[1.0, 1.0, 1.0]]]), [("tetra", b.tets)]))
    with pytest.warns(UserWarning, match="dropped 1 nodes"):
        m = tio.read_mesh(tmp_path / "extra.vtu")
    assert np.array_equal(m.nodes, b.nodes)


def test_non_integer_region_tags(tmp_path):
    b = box(1, 1, 1)
    meshio.write(tmp_path / "f.vtu", meshio.Mesh(b.nodes, [("tetra", b.tets)], cell_data={"region": [np.linspace(0, 1, 6)]}))
    with pytest.raises(MeshError, match="non-integer values"):
        tio.read_mesh(tmp_path / "f.vtu")
    meshio.write(tmp_path / "i.vtu", meshio.Mesh(b.nodes, [("tetra", b.tets)], cell_data={"CellEntityIds": [np.array([4.0, 4, 4, 2, 2, 2])]}))
    assert np.array_equal(tio.read_mesh(tmp_path / "i.vtu").regions, [1, 1, 1, 0, 0, 0])


# ----------------------------------------------------------------------------------------
# surfaces
@pytest.mark.parametrize("ext", ["obj", "ply", "off", "vtu", "vtk", "msh"])
def test_surface_round_trip_exact(tmp_path, slab, ext):
    s = slab.surface_mesh()
    p = tio.write_surface(tmp_path / f"s.{ext}", s)
    assert _files(tmp_path) == [f"s.{ext}"]
    r = tio.read_surface(p)
    assert np.array_equal(r.nodes, s.nodes) and np.array_equal(r.triangles, s.triangles)


def test_stl_round_trip_ascii_and_binary(tmp_path, slab):
    s = slab.surface_mesh()
    r = tio.read_surface(tio.write_surface(tmp_path / "s.stl", slab))  # a Mesh writes its surface
    assert r.nodes.shape == s.nodes.shape  # meshio merged the repeated facet vertices
    assert np.array_equal(r.nodes[r.triangles], s.nodes[s.triangles])  # ascii STL: exact
    assert r.is_closed() and r.signed_volume() == pytest.approx(slab.total_volume(), rel=1e-12)
    meshio.write(tmp_path / "b.stl", meshio.Mesh(s.nodes, [("triangle", s.triangles)]), binary=True)
    rb = tio.read_surface(tmp_path / "b.stl")
    assert rb.is_closed() and rb.triangles.shape == s.triangles.shape
    np.testing.assert_allclose(rb.nodes[rb.triangles], s.nodes[s.triangles], rtol=1e-6, atol=0)  # float32
    assert rb.signed_volume() == pytest.approx(s.signed_volume(), rel=1e-5)


def test_quads_split_and_unreferenced_nodes_dropped(tmp_path):
    cube = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=float) * 0.01
    quads = np.array([[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]])
    pts = np.vstack([[[9.0, 9.0, 9.0]], cube])  # a stray first vertex
    meshio.write(tmp_path / "q.obj", meshio.Mesh(pts, [("quad", quads + 1)]))
    s = tio.read_surface(tmp_path / "q.obj")
    assert s.nodes.shape == (8, 3) and s.triangles.shape == (12, 3)
    assert np.array_equal(s.nodes, cube)
    assert s.is_closed() and s.signed_volume() == pytest.approx(1e-6, rel=1e-12)


def test_read_surface_errors(tmp_path, slab):
    tio.write_mesh(tmp_path / "v.vtu", slab)
    with pytest.raises(MeshError, match=r"no surface triangles.*tetra: 180 cells.*read_mesh\(path\)\.surface_mesh\(\)"):
        tio.read_surface(tmp_path / "v.vtu")
    meshio.write(tmp_path / "l.vtk", meshio.Mesh(slab.nodes[:3], [("line", np.array([[0, 1], [1, 2]]))]))
    with pytest.raises(MeshError, match="no surface triangles"):
        tio.read_surface(tmp_path / "l.vtk")
    pts = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=float)
    meshio.write(tmp_path / "deg.obj", meshio.Mesh(pts, [("triangle", np.array([[0, 1, 3], [0, 1, 2]]))]))
    with pytest.raises(MeshError, match="surface triangle 1 .*zero area"):
        tio.read_surface(tmp_path / "deg.obj")
    meshio.write(tmp_path / "t6.vtu", meshio.Mesh(np.random.default_rng(3).random((6, 3)), [("triangle6", np.array([np.arange(6)]))]))
    with pytest.raises(MeshError, match=r"unsupported surface cell type\(s\) \(triangle6"):
        tio.read_surface(tmp_path / "t6.vtu")


# ----------------------------------------------------------------------------------------
# atomic writes
def test_failed_write_keeps_target_and_leaves_no_temp(tmp_path, slab, monkeypatch):
    target = tmp_path / "m.vtu"
    tio.write_mesh(target, slab)
    before = target.read_bytes()

    def broken_write(path, *args, **kwargs):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(meshio, "write", broken_write)
    with pytest.raises(RuntimeError, match="disk full"):
        tio.write_mesh(target, box(1, 1, 1))
    with pytest.raises(RuntimeError, match="disk full"):
        tio.write_surface(tmp_path / "s.stl", slab.surface_mesh())
    assert target.read_bytes() == before
    assert _files(tmp_path) == ["m.vtu"]


def test_atomic_path_helper(tmp_path):
    target = tmp_path / "deep" / "er" / "run.h5"
    with atomic.atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".run.tmp-") and tmp.name.endswith(".h5")
        assert not target.exists()
        tmp.write_text("new")
    assert target.read_text() == "new" and _files(target.parent) == ["run.h5"]
    with pytest.raises(ValueError):
        with atomic.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise ValueError("boom")
    assert target.read_text() == "new" and _files(target.parent) == ["run.h5"]
    with pytest.raises(FileNotFoundError, match="did not create"):
        with atomic.atomic_path(target):
            pass
    with atomic.atomic_path(tmp_path / "a.vol.gz") as tmp:
        assert tmp.name.endswith(".vol.gz")
        tmp.write_bytes(b"x")
    assert (tmp_path / "a.vol.gz").read_bytes() == b"x"
