"""Tetrahedral and surface meshes: the validated geometry every body is built from.

A :class:`Mesh` is plain NumPy data (it never goes through autodiff):

* ``nodes``      (N, 3) float64 rest positions [m]
* ``tets``       (T, 4) int64 node indices, positively oriented
  (``det[x1-x0, x2-x0, x3-x0] > 0``)
* ``surface``    (F, 3) int64 boundary triangles, counter-clockwise seen from outside
  (outward normals)
* ``edges``      (E, 2) int64 unique edges, ``edges[:, 0] < edges[:, 1]``, lexicographically sorted
* ``regions``    (T,) int32 region/material tag of each tetrahedron
* ``region_names`` names of the tags (``region_names[k]`` names tag ``k``)
* ``node_sets``  named node index sets (e.g. ``"bone_surface"``, ``"skin"``)

:class:`SurfaceMesh` holds a closed (or open) triangle surface for surface-only models
(the Long Element Method is built from one).

Every constructor goes through :func:`validate_tets`, which raises :class:`MeshError`
naming the offending element and the fix.  Generators build structured meshes of
hexahedral cells split into six tetrahedra along each cell's (0,0,0)-(1,1,1) diagonal
(Kuhn/Freudenthal split), exactly as the benchmark beam of ``shared/BENCHMARKS.md``.
"""

from __future__ import annotations

import dataclasses
import itertools
import warnings
from typing import Mapping, Sequence

import numpy as np

from .errors import MeshError

__all__ = [
    "MeshError",
    "Mesh",
    "SurfaceMesh",
    "validate_tets",
    "tet_signed_volumes",
    "orient_tets",
    "boundary_faces",
    "unique_edges",
    "box",
    "graded_levels",
    "quarter_cylinder",
    "beam",
    "BEAM_RESOLUTIONS",
    "cylinder",
    "layered_slab",
    "thigh",
    "KUHN_TETS",
]


# ----------------------------------------------------------------------------------------
# Kuhn split of a unit cube.  Cube corners are indexed by their bits (x, y, z) in the order
# below; each tetrahedron is a monotone path 000 -> ... -> 111 through the corners.
_CORNERS = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 1), (1, 0, 1), (0, 1, 1), (1, 1, 1)]


def _kuhn_tets() -> np.ndarray:
    tets = []
    for perm in itertools.permutations(range(3)):
        p = [0, 0, 0]
        path = [tuple(p)]
        for ax in perm:
            p[ax] = 1
            path.append(tuple(p))
        tets.append([_CORNERS.index(c) for c in path])
    return np.asarray(tets, dtype=np.int64)


KUHN_TETS = _kuhn_tets()
"""(6, 4) corner indices of the six Kuhn tetrahedra of a cube (corner order ``_CORNERS``)."""

# Outward faces of a positively oriented tet (a, b, c, d).
_TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


# ----------------------------------------------------------------------------------------
def tet_signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes V = det[x1−x0, x2−x0, x3−x0] / 6 of each tetrahedron [m³]."""
    p = nodes[tets]
    return np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0]) / 6.0


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to exactly one tetrahedron, oriented outward.

    Assumes positively oriented tets.  Raises :class:`MeshError` when a face is shared by
    more than two tets (a non-manifold volume mesh).
    """
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if np.any(counts > 2):
        bad = int(np.nonzero(counts[inv] > 2)[0][0] // 4)
        raise MeshError(
            f"non-manifold volume mesh: a face of tetrahedron {bad} is shared by more than two "
            "tetrahedra (duplicate or overlapping elements); remove the duplicated tetrahedra"
        )
    return faces[counts[inv] == 1]


def unique_edges(cells: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2) of tetrahedra (T,4) or triangles (F,3), sorted."""
    if cells.shape[1] == 4:
        e = cells[:, _TET_EDGES].reshape(-1, 2)
    else:
        e = np.concatenate([cells[:, [0, 1]], cells[:, [1, 2]], cells[:, [2, 0]]])
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


def _check_nodes(nodes: np.ndarray, what: str = "mesh") -> np.ndarray:
    nodes = np.asarray(nodes, dtype=np.float64)
    if nodes.ndim != 2 or nodes.shape[1] != 3:
        raise MeshError(f"{what}: node array has shape {nodes.shape}; expected (N, 3) coordinates in metres")
    if nodes.shape[0] == 0:
        raise MeshError(f"{what}: the mesh is empty (no nodes); check the file or generator arguments")
    bad = np.nonzero(~np.all(np.isfinite(nodes), axis=1))[0]
    if bad.size:
        raise MeshError(
            f"{what}: node {int(bad[0])} has non-finite coordinates {nodes[bad[0]].tolist()} "
            f"({bad.size} such nodes); fix or remove them before building a body"
        )
    return nodes


def validate_tets(
    nodes: np.ndarray,
    tets: np.ndarray,
    *,
    regions: np.ndarray | None = None,
    rel_volume_tol: float = 1e-10,
    drop_unreferenced: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Check and repair a tetrahedral mesh.

    Checks, in order: shapes; an empty mesh; non-finite coordinates; indices out of range;
    repeated indices inside one tet; zero-volume tets (|V| < ``rel_volume_tol`` · h³, h the
    bounding-box diagonal); orientation.  A mesh whose tets are *all* negatively oriented is
    re-oriented (swap of local nodes 1 and 2) with a warning; a mesh with *some* inverted tets
    is an error naming them.  Unreferenced nodes are dropped with a warning (indices are
    remapped).

    Returns ``(nodes, tets, regions, kept_node_ids)`` where ``kept_node_ids[i]`` is the
    original index of new node ``i``.
    """
    nodes = _check_nodes(nodes)
    tets = np.asarray(tets)
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise MeshError(f"tetrahedra array has shape {tets.shape}; expected (T, 4) node indices")
    if tets.shape[0] == 0:
        raise MeshError(
            "the mesh has no tetrahedra; a volume model needs a tetrahedral mesh "
            "(for a surface-only model use SurfaceMesh / read_surface)"
        )
    if not np.issubdtype(tets.dtype, np.integer):
        if not np.all(np.isfinite(tets)) or np.any(tets != np.round(tets)):
            raise MeshError("tetrahedra must hold integer node indices")
    tets = tets.astype(np.int64)
    n = nodes.shape[0]
    oob = np.nonzero(np.any((tets < 0) | (tets >= n), axis=1))[0]
    if oob.size:
        t = int(oob[0])
        raise MeshError(
            f"tetrahedron {t} references node indices {tets[t].tolist()} outside 0..{n - 1} "
            f"({oob.size} such tetrahedra); check the index base (0-based) of the element table"
        )
    srt = np.sort(tets, axis=1)
    rep = np.nonzero(np.any(srt[:, 1:] == srt[:, :-1], axis=1))[0]
    if rep.size:
        t = int(rep[0])
        raise MeshError(
            f"tetrahedron {t} repeats a node {tets[t].tolist()} (a degenerate, zero-volume element; "
            f"{rep.size} such); remove it or repair the mesh"
        )
    if regions is None:
        regions = np.zeros(tets.shape[0], dtype=np.int32)
    regions = np.asarray(regions).astype(np.int32).reshape(-1)
    if regions.shape[0] != tets.shape[0]:
        raise MeshError(f"regions has {regions.shape[0]} entries for {tets.shape[0]} tetrahedra; give one tag per tetrahedron")

    vol = tet_signed_volumes(nodes, tets)
    diag = float(np.linalg.norm(nodes.max(axis=0) - nodes.min(axis=0)))
    h = max(diag, np.finfo(float).tiny)
    # scale by the mean element size so a fine mesh of a big body is not flagged
    mean_vol = float(np.mean(np.abs(vol)))
    tol = rel_volume_tol * max(mean_vol, h**3 * 1e-12)
    zero = np.nonzero(np.abs(vol) <= tol)[0]
    if zero.size:
        t = int(zero[0])
        raise MeshError(
            f"tetrahedron {t} (nodes {tets[t].tolist()}) has zero volume ({vol[t]:.3e} m³; "
            f"{zero.size} such); its nodes are coplanar: remove or re-mesh these elements"
        )
    neg = vol < 0
    if np.all(neg):
        warnings.warn(
            "all tetrahedra are negatively oriented (inverted node order); re-oriented them by "
            "swapping local nodes 1 and 2",
            stacklevel=3,
        )
        tets = tets[:, [0, 2, 1, 3]]
    elif np.any(neg):
        bad = np.nonzero(neg)[0]
        raise MeshError(
            f"{bad.size} of {tets.shape[0]} tetrahedra are inverted (negative volume), first "
            f"tetrahedron {int(bad[0])} with nodes {tets[bad[0]].tolist()}; the mesh is not "
            "consistently oriented: fix those elements (swap two of their nodes) or re-mesh"
        )

    used = np.zeros(n, dtype=bool)
    used[tets.ravel()] = True
    kept = np.arange(n)
    if not np.all(used):
        nun = int(np.count_nonzero(~used))
        if not drop_unreferenced:
            raise MeshError(f"{nun} nodes are not referenced by any tetrahedron (first: {int(np.nonzero(~used)[0][0])})")
        warnings.warn(f"dropped {nun} nodes not referenced by any tetrahedron", stacklevel=3)
        kept = np.nonzero(used)[0]
        remap = -np.ones(n, dtype=np.int64)
        remap[kept] = np.arange(kept.size)
        nodes = nodes[kept]
        tets = remap[tets]
    return nodes, tets, regions, kept


# ----------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """A validated tetrahedral mesh (see the module docstring for the fields).

    Build one with :meth:`Mesh.from_tets` (validates, orients, extracts surface and edges),
    a generator (:func:`box`, :func:`beam`, :func:`cylinder`, :func:`layered_slab`,
    :func:`thigh`) or :func:`tissuejax.io.read_mesh`.
    """

    nodes: np.ndarray
    tets: np.ndarray
    surface: np.ndarray
    edges: np.ndarray
    regions: np.ndarray
    region_names: tuple[str, ...] = ("default",)
    node_sets: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_tets(
        cls,
        nodes: np.ndarray,
        tets: np.ndarray,
        regions: np.ndarray | None = None,
        region_names: Sequence[str] | None = None,
        node_sets: Mapping[str, np.ndarray] | None = None,
    ) -> "Mesh":
        """Validate ``nodes``/``tets`` (see :func:`validate_tets`) and build the mesh."""
        nodes, tets, regions, kept = validate_tets(nodes, tets, regions=regions)
        nreg = int(regions.max()) + 1 if regions.size else 1
        if region_names is None:
            region_names = tuple(f"region{k}" for k in range(nreg)) if nreg > 1 else ("default",)
        region_names = tuple(region_names)
        if len(region_names) < nreg:
            raise MeshError(f"region tags go up to {nreg - 1} but only {len(region_names)} region names were given")
        sets = {}
        if node_sets:
            remap = -np.ones(int(kept.max()) + 1 if kept.size else 0, dtype=np.int64)
            remap[kept] = np.arange(kept.size)
            for name, ids in node_sets.items():
                ids = np.asarray(ids, dtype=np.int64)
                ids = remap[ids[(ids >= 0) & (ids < remap.size)]]
                sets[name] = np.unique(ids[ids >= 0])
        return cls(
            nodes=nodes,
            tets=tets,
            surface=boundary_faces(tets),
            edges=unique_edges(tets),
            regions=regions,
            region_names=region_names,
            node_sets=sets,
        )

    # -- basic geometry ------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    def volumes(self) -> np.ndarray:
        """Rest volume of each tetrahedron [m³] (all positive)."""
        return tet_signed_volumes(self.nodes, self.tets)

    def total_volume(self) -> float:
        return float(self.volumes().sum())

    def surface_nodes(self) -> np.ndarray:
        """Sorted indices of the nodes on the boundary surface."""
        return np.unique(self.surface)

    def region_id(self, name: str) -> int:
        """Integer tag of a named region; error lists the valid names."""
        try:
            return self.region_names.index(name)
        except ValueError:
            raise KeyError(f"unknown region {name!r}; this mesh has regions {list(self.region_names)}") from None

    def nodes_where(self, predicate) -> np.ndarray:
        """Indices of nodes whose rest position satisfies ``predicate(nodes) -> bool (N,)``."""
        return np.nonzero(np.asarray(predicate(self.nodes), dtype=bool))[0]

    def surface_mesh(self, node_set: str | None = None) -> "SurfaceMesh":
        """The boundary surface as a :class:`SurfaceMesh` (nodes re-indexed).  With
        ``node_set`` (e.g. ``"skin"``), only the boundary triangles whose three nodes are in
        that set (an open surface patch)."""
        tri = self.surface
        if node_set is not None:
            if node_set not in self.node_sets:
                raise KeyError(f"unknown node set {node_set!r}; this mesh has {sorted(self.node_sets)}")
            inset = np.zeros(self.n_nodes, dtype=bool)
            inset[self.node_sets[node_set]] = True
            tri = tri[np.all(inset[tri], axis=1)]
            if tri.shape[0] == 0:
                raise MeshError(f"no boundary triangle has all its nodes in node set {node_set!r}")
        ids = np.unique(tri)
        remap = -np.ones(self.n_nodes, dtype=np.int64)
        remap[ids] = np.arange(ids.size)
        return SurfaceMesh.from_triangles(self.nodes[ids], remap[tri])

    def with_node_sets(self, **sets: np.ndarray) -> "Mesh":
        new = dict(self.node_sets)
        new.update({k: np.unique(np.asarray(v, dtype=np.int64)) for k, v in sets.items()})
        return dataclasses.replace(self, node_sets=new)

    def summary(self) -> str:
        v = self.volumes()
        lo, hi = self.nodes.min(axis=0), self.nodes.max(axis=0)
        regs = ", ".join(f"{n}: {int(np.sum(self.regions == k))}" for k, n in enumerate(self.region_names))
        return (
            f"Mesh: {self.n_nodes} nodes, {self.n_tets} tets, {self.surface.shape[0]} surface triangles, "
            f"{self.edges.shape[0]} edges; volume {v.sum():.6g} m^3; bbox {lo.round(6).tolist()}..{hi.round(6).tolist()}; "
            f"regions {{{regs}}}"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """A triangle surface: ``nodes`` (N,3) [m], ``triangles`` (F,3) counter-clockwise from outside."""

    nodes: np.ndarray
    triangles: np.ndarray

    @classmethod
    def from_triangles(cls, nodes: np.ndarray, triangles: np.ndarray) -> "SurfaceMesh":
        """Validate a triangle surface: shapes, finite nodes, indices in range, no degenerate
        (zero-area) triangles."""
        nodes = _check_nodes(nodes, "surface mesh")
        tri = np.asarray(triangles)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise MeshError(f"surface mesh: triangle array has shape {tri.shape}; expected (F, 3)")
        if tri.shape[0] == 0:
            raise MeshError("surface mesh has no triangles")
        tri = tri.astype(np.int64)
        oob = np.nonzero(np.any((tri < 0) | (tri >= nodes.shape[0]), axis=1))[0]
        if oob.size:
            raise MeshError(
                f"surface triangle {int(oob[0])} references nodes {tri[oob[0]].tolist()} outside "
                f"0..{nodes.shape[0] - 1}; check the index base of the face table"
            )
        p = nodes[tri]
        area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        scale = float(np.linalg.norm(nodes.max(0) - nodes.min(0))) ** 2
        bad = np.nonzero(area2 <= 1e-14 * max(scale, np.finfo(float).tiny))[0]
        if bad.size:
            raise MeshError(
                f"surface triangle {int(bad[0])} (nodes {tri[bad[0]].tolist()}) has zero area "
                f"({bad.size} such); remove degenerate triangles"
            )
        return cls(nodes=nodes, triangles=tri)

    def edges(self) -> np.ndarray:
        return unique_edges(self.triangles)

    def is_closed(self) -> bool:
        """True when every edge is shared by exactly two triangles (closed 2-manifold)."""
        e = np.sort(np.concatenate([self.triangles[:, [0, 1]], self.triangles[:, [1, 2]], self.triangles[:, [2, 0]]]), axis=1)
        _, counts = np.unique(e, axis=0, return_counts=True)
        return bool(np.all(counts == 2))

    def signed_volume(self) -> float:
        """Enclosed volume by the divergence theorem (positive for outward orientation) [m³]."""
        p = self.nodes[self.triangles]
        return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


# ----------------------------------------------------------------------------------------
# Structured generators.
def _structured_tets(shape: tuple[int, int, int], node_id, mirror_j=None) -> tuple[np.ndarray, np.ndarray]:
    """Kuhn-split tets of an (nx, ny, nz) cell grid.  ``node_id(i, j, k)`` maps lattice
    indices (arrays) to node ids.  ``mirror_j(J) -> bool`` optionally mirrors the split of
    the cells in column J along j (so face diagonals can match a neighbouring grid).
    Returns (tets (6·cells, 4), cell index of each tet)."""
    nx, ny, nz = shape
    I, J, K = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    I, J, K = I.ravel(), J.ravel(), K.ravel()
    mj = np.zeros(I.shape, dtype=bool) if mirror_j is None else np.asarray(mirror_j(J), dtype=bool)
    corners = np.stack([node_id(I + c[0], J + np.where(mj, 1 - c[1], c[1]), K + c[2]) for c in _CORNERS], axis=1)
    tets = np.concatenate([corners[:, t] for t in KUHN_TETS], axis=0)
    cell = np.tile(np.arange(I.size), len(KUHN_TETS))
    return tets.astype(np.int64), cell


def orient_tets(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The tetrahedra ``tets`` (T, 4) reordered to positive orientation: corners 1 and 2 of every
    tetrahedron with signed volume ((x₁ − x₀)×(x₂ − x₀))·(x₃ − x₀)/6 < 0 swapped (a copy;
    ``nodes`` (N, 3) [m])."""
    neg = tet_signed_volumes(nodes, tets) < 0
    tets = tets.copy()
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets


def box(
    nx: int,
    ny: int,
    nz: int,
    size: Sequence[float] = (1.0, 1.0, 1.0),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    zs: np.ndarray | None = None,
) -> Mesh:
    """Box [origin, origin+size] of nx×ny×nz hexahedral cells, each split into 6 Kuhn tets.

    Node index ``i + (nx+1)·(j + (ny+1)·k)`` with i along x, j along y, k along z (the
    benchmark convention).  ``zs`` optionally gives the nz+1 z-levels (absolute) instead of
    a uniform spacing.  Node sets: ``xmin, xmax, ymin, ymax, zmin, zmax`` faces.
    """
    for n in (nx, ny, nz):
        if int(n) < 1:
            raise MeshError(f"box needs at least one cell per axis, got {(nx, ny, nz)}")
    nx, ny, nz = int(nx), int(ny), int(nz)
    sx, sy, sz = (float(s) for s in size)
    ox, oy, oz = (float(o) for o in origin)
    if min(sx, sy, sz) <= 0:
        raise MeshError(f"box size must be positive, got {tuple(size)}")
    xs = ox + np.linspace(0.0, sx, nx + 1)
    ys = oy + np.linspace(0.0, sy, ny + 1)
    zz = oz + np.linspace(0.0, sz, nz + 1) if zs is None else np.asarray(zs, dtype=float)
    if zz.shape != (nz + 1,) or np.any(np.diff(zz) <= 0):
        raise MeshError("zs must be nz+1 strictly increasing z-levels")
    X, Y, Z = np.meshgrid(xs, ys, zz, indexing="ij")
    nodes = np.stack([X.transpose(2, 1, 0).ravel(), Y.transpose(2, 1, 0).ravel(), Z.transpose(2, 1, 0).ravel()], axis=1)

    def nid(i, j, k):
        return i + (nx + 1) * (j + (ny + 1) * k)

    tets, _ = _structured_tets((nx, ny, nz), nid)
    tets = orient_tets(nodes, tets)
    lo, hi = nodes.min(0), nodes.max(0)
    sets = {}
    for ax, name in enumerate("xyz"):
        sets[f"{name}min"] = np.nonzero(np.isclose(nodes[:, ax], lo[ax]))[0]
        sets[f"{name}max"] = np.nonzero(np.isclose(nodes[:, ax], hi[ax]))[0]
    return Mesh.from_tets(nodes, tets, node_sets=sets)


def graded_levels(fine: int, fine_extent: float, growth: float, extent: float) -> np.ndarray:
    """Node levels 0 … ≥ extent [m]: ``fine`` equal cells over ``fine_extent``, then cells growing
    by the factor ``growth`` (> 1) per level until ``extent`` is reached (the last level may
    pass it).  For meshes graded toward a contact (:func:`quarter_cylinder`, :func:`box` ``zs``)."""
    if int(fine) < 1 or not (0 < fine_extent < extent) or not growth > 1.0:
        raise MeshError(f"graded_levels needs fine ≥ 1, 0 < fine_extent < extent and growth > 1, got {fine}, {fine_extent}, {extent}, {growth}")
    h = fine_extent / int(fine)
    lv = list(np.linspace(0.0, fine_extent, int(fine) + 1))
    while lv[-1] < extent:
        h *= growth
        lv.append(lv[-1] + h)
    return np.asarray(lv)


def quarter_cylinder(r_levels: Sequence[float], z_levels: Sequence[float], n_theta: int = 4) -> Mesh:
    """Quarter cylinder 0 ≤ r ≤ r_levels[-1], 0 ≤ θ ≤ π/2, −z_levels[-1] ≤ z ≤ 0 on a structured
    (r, θ, z) grid, Kuhn-split into tets: the quarter model of an axisymmetric indentation
    (a probe on the axis, symmetry rollers on the planes x = 0 and y = 0).

    ``r_levels`` / ``z_levels``: increasing radii and depths starting at 0 (e.g.
    :func:`graded_levels`, fine under the contact); ``n_theta`` angular cells.  On the axis the
    cells degenerate to wedges (their zero-volume Kuhn tets are dropped; the split stays
    conforming).  For an axisymmetric field the angular resolution hardly matters (the Sneddon
    sphere force agrees to 0.03 % between 4 and 8 cells), so the nodes go where the field varies
    — a Cartesian graded quarter block needs about 5× the nodes for the same accuracy.
    Node sets: ``top`` (z = 0), ``bottom``, ``outer`` (r = r_max), ``x0`` (the plane x = 0),
    ``y0`` (y = 0), ``axis``."""
    lr = np.asarray(r_levels, float)
    lz = np.asarray(z_levels, float)
    n_theta = int(n_theta)
    for name, lv in (("r_levels", lr), ("z_levels", lz)):
        if lv.ndim != 1 or lv.size < 2 or lv[0] != 0.0 or np.any(np.diff(lv) <= 0):
            raise MeshError(f"{name} must be ≥ 2 strictly increasing levels starting at 0, got {lv[:4]}…")
    if n_theta < 1:
        raise MeshError(f"quarter_cylinder needs n_theta ≥ 1 angular cells, got {n_theta}")
    nr, nz = lr.size - 1, lz.size - 1
    th = np.linspace(0.0, 0.5 * np.pi, n_theta + 1)
    zl = -lz[::-1]
    n_ax = nz + 1
    R, TH, Z = np.meshgrid(lr[1:], th, zl, indexing="ij")
    ct, st = np.cos(TH), np.sin(TH)
    ct[:, -1], st[:, 0] = 0.0, 0.0  # exactly on the symmetry planes
    ring = np.stack([(R * ct).ravel(), (R * st).ravel(), Z.ravel()], axis=1)
    nodes = np.concatenate([np.stack([np.zeros(n_ax), np.zeros(n_ax), zl], axis=1), ring])

    def nid(i, j, k):
        return np.where(i == 0, k, n_ax + ((i - 1) * (n_theta + 1) + j) * (nz + 1) + k)

    tets, _ = _structured_tets((nr, n_theta, nz), nid)
    srt = np.sort(tets, axis=1)
    tets = orient_tets(nodes, tets[np.all(srt[:, 1:] != srt[:, :-1], axis=1)])
    r = np.hypot(nodes[:, 0], nodes[:, 1])
    sets = {"top": np.nonzero(nodes[:, 2] == 0.0)[0], "bottom": np.nonzero(nodes[:, 2] == zl[0])[0],
            "outer": np.nonzero(np.isclose(r, lr[-1]))[0], "x0": np.nonzero(nodes[:, 0] == 0.0)[0],
            "y0": np.nonzero(nodes[:, 1] == 0.0)[0], "axis": np.arange(n_ax)}
    return Mesh.from_tets(nodes, tets, node_sets=sets)


BEAM_RESOLUTIONS = {"base": (20, 4, 4), "r2": (40, 8, 8), "r4": (80, 16, 16)}
"""Benchmark beam resolutions (cells along x, y, z) of ``shared/BENCHMARKS.md``."""


def beam(res: str | tuple[int, int, int] = "base", size: Sequence[float] = (0.10, 0.02, 0.02)) -> Mesh:
    """The benchmark cantilever block 0.10 × 0.02 × 0.02 m at resolution ``base`` (20×4×4,
    525 nodes, 1,920 tets), ``r2`` (40×8×8, 3,321 nodes, 15,360 tets) or ``r4`` (80×16×16).
    Node sets ``clamp`` (x = 0) and ``tip`` (x = L) are added."""
    if isinstance(res, str):
        if res not in BEAM_RESOLUTIONS:
            raise KeyError(f"unknown beam resolution {res!r}; valid: {list(BEAM_RESOLUTIONS)}")
        res = BEAM_RESOLUTIONS[res]
    m = box(*res, size=size)
    return m.with_node_sets(clamp=m.node_sets["xmin"], tip=m.node_sets["xmax"])


def _disk_map(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elliptical grid mapping of the square [-1,1]² onto the unit disk (smooth, no
    degenerate cells)."""
    return u * np.sqrt(1.0 - v**2 / 2.0), v * np.sqrt(1.0 - u**2 / 2.0)


def cylinder(radius: float, height: float, n_xy: int = 8, n_z: int = 8, origin: Sequence[float] = (0.0, 0.0, 0.0)) -> Mesh:
    """Solid circular cylinder of ``radius`` and ``height`` along z, base centred at ``origin``.

    An n_xy × n_xy × n_z Kuhn-split box over [-1,1]² × [0,1] is mapped onto the disk by the
    elliptical square-to-disk map (no degenerate cells at the axis); tets are re-oriented
    after the map.  Node sets: ``bottom``, ``top``, ``side``.
    """
    if radius <= 0 or height <= 0:
        raise MeshError(f"cylinder radius and height must be positive, got {radius}, {height}")
    m = box(n_xy, n_xy, n_z, size=(2.0, 2.0, 1.0), origin=(-1.0, -1.0, 0.0))
    u, v, w = m.nodes.T
    x, y = _disk_map(u, v)
    nodes = np.stack([radius * x, radius * y, height * w], axis=1) + np.asarray(origin, float)
    tets = orient_tets(nodes, m.tets)
    side = np.nonzero(np.isclose(np.maximum(np.abs(u), np.abs(v)), 1.0))[0]
    sets = {"bottom": np.nonzero(np.isclose(w, 0.0))[0], "top": np.nonzero(np.isclose(w, 1.0))[0], "side": side}
    return Mesh.from_tets(nodes, tets, node_sets=sets)


def layered_slab(
    size_xy: Sequence[float],
    layers: Sequence[tuple[str, float, int]],
    n_xy: Sequence[int] = (8, 8),
    origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> Mesh:
    """A slab of stacked material layers.

    ``layers`` lists ``(name, thickness [m], cells through the thickness)`` from the
    **bottom** (z = origin z) upward; each layer's tets get that layer's region tag (its
    position in the list).  Node sets: ``bottom``, ``top`` and the box faces.
    """
    if len(layers) < 1:
        raise MeshError("layered_slab needs at least one layer (name, thickness, cells)")
    names = [name for name, _, _ in layers]
    if len(set(names)) != len(names):
        raise MeshError(f"layered_slab: layer names must be unique, got {names}")
    zs = [float(origin[2])]
    tags = []
    for k, (name, t, n) in enumerate(layers):
        if t <= 0 or int(n) < 1:
            raise MeshError(f"layer {name!r}: thickness must be > 0 and cells ≥ 1, got {t}, {n}")
        zs.extend(zs[-1] + t * (np.arange(1, int(n) + 1) / int(n)))
        tags.extend([k] * int(n))
    zs = np.asarray(zs)
    nz = zs.size - 1
    m = box(int(n_xy[0]), int(n_xy[1]), nz, size=(size_xy[0], size_xy[1], zs[-1] - zs[0]), origin=origin, zs=zs)
    # region of each tet from the z of its centroid
    zc = m.nodes[m.tets][:, :, 2].mean(axis=1)
    layer_of_cell = np.searchsorted(zs, zc) - 1
    regions = np.asarray(tags)[np.clip(layer_of_cell, 0, nz - 1)]
    sets = dict(m.node_sets)
    sets["bottom"], sets["top"] = sets["zmin"], sets["zmax"]
    return Mesh(
        nodes=m.nodes,
        tets=m.tets,
        surface=m.surface,
        edges=m.edges,
        regions=regions.astype(np.int32),
        region_names=tuple(name for name, _, _ in layers),
        node_sets=sets,
    )


def thigh(
    bone_radius: float = 0.015,
    outer_radius: float = 0.075,
    length: float = 0.20,
    skin_thickness: float = 0.002,
    n_core: int = 2,
    n_tissue: int = 6,
    n_z: int = 10,
    include_bone: bool = True,
) -> Mesh:
    """A thigh-like coaxial cylinder along z: a bone core, a soft-tissue annulus and an
    optional thin skin layer (``skin_thickness = 0`` leaves it out).

    Regions: ``bone`` (0, the femur, modelled rigid: its nodes are in the node set
    ``bone`` so a scene fixes them), ``tissue`` (1) and ``skin`` (2).  The core is an
    n_core-per-quadrant mapped disk; the annulus rings reuse the core's boundary angles
    (4·2·n_core nodes around), so the mesh is conforming.  ``include_bone=False`` drops the
    core tets and keeps only the annulus (its inner surface is node set ``bone_surface``).
    Node sets: ``bone`` (all bone nodes), ``bone_surface``, ``skin`` (outer surface),
    ``ends`` (z = 0 and z = length).
    """
    if not (0 < bone_radius < outer_radius):
        raise MeshError(f"need 0 < bone_radius < outer_radius, got {bone_radius}, {outer_radius}")
    if skin_thickness < 0 or skin_thickness >= outer_radius - bone_radius:
        raise MeshError("skin_thickness must be ≥ 0 and thinner than the soft tissue")
    nq = 2 * int(n_core)  # cells across the square core
    core = box(nq, nq, n_z, size=(2.0, 2.0, 1.0), origin=(-1.0, -1.0, 0.0))
    u, v, w = core.nodes.T
    cx, cy = _disk_map(u, v)
    core_nodes = np.stack([bone_radius * cx, bone_radius * cy, length * w], axis=1)

    # boundary ring of the core square, counter-clockwise, starting at (1, -1)
    ring_uv = []
    s = np.linspace(-1.0, 1.0, nq + 1)
    ring_uv += [(1.0, t) for t in s[:-1]]          # right edge going up
    ring_uv += [(-t, 1.0) for t in s[:-1]]         # top edge going left
    ring_uv += [(-1.0, -t) for t in s[:-1]]        # left edge going down
    ring_uv += [(t, -1.0) for t in s[:-1]]         # bottom edge going right
    ring_uv = np.asarray(ring_uv)
    n_theta = ring_uv.shape[0]
    rx, ry = _disk_map(ring_uv[:, 0], ring_uv[:, 1])
    theta = np.arctan2(ry, rx)
    # the core node id of each ring point at each z level
    nxc = nq + 1
    iu = np.rint((ring_uv[:, 0] + 1.0) / 2.0 * nq).astype(int)
    iv = np.rint((ring_uv[:, 1] + 1.0) / 2.0 * nq).astype(int)

    # radial levels of the annulus: soft tissue then skin
    r_skin_in = outer_radius - skin_thickness
    radii = list(bone_radius + (r_skin_in - bone_radius) * np.arange(1, n_tissue + 1) / n_tissue)
    n_skin = 1 if skin_thickness > 0 else 0
    if n_skin:
        radii.append(outer_radius)
    radii = np.asarray(radii)
    nr = radii.size  # rings outside the core boundary
    n_core_nodes = core_nodes.shape[0]
    zlev = length * np.linspace(0.0, 1.0, n_z + 1)
    R, TH, Zz = np.meshgrid(radii, theta, zlev, indexing="ij")  # (nr, n_theta, nz+1)
    ann_nodes = np.stack([(R * np.cos(TH)).ravel(), (R * np.sin(TH)).ravel(), Zz.ravel()], axis=1)
    nodes = np.concatenate([core_nodes, ann_nodes])

    def nid(i, j, k):
        # i: radial lattice index 0..nr (0 = core boundary), j: angular (periodic), k: z level
        j = np.mod(j, n_theta)
        core_id = iu[j] + nxc * (iv[j] + nxc * k)
        ann_id = n_core_nodes + ((i - 1) * n_theta + j) * (n_z + 1) + k
        return np.where(i == 0, core_id, ann_id)

    # ring segments on the top and left edges of the core run against the core lattice:
    # mirror their split so the core/annulus interface faces match (conforming mesh)
    seg_mirror = np.zeros(n_theta, dtype=bool)
    seg_mirror[nq : 3 * nq] = True
    ann_tets, ann_cell = _structured_tets((nr, n_theta, n_z), nid, mirror_j=lambda J: seg_mirror[J])
    cell_i = ann_cell // (n_theta * n_z)  # radial cell index (meshgrid order i, j, k)
    ann_reg = np.where((n_skin == 1) & (cell_i == nr - 1), 2, 1)
    tets = [ann_tets]
    regs = [ann_reg]
    if include_bone:
        tets.insert(0, core.tets)
        regs.insert(0, np.zeros(core.n_tets, dtype=int))
    tets = np.concatenate(tets)
    regs = np.concatenate(regs)
    if not include_bone:  # keep the core boundary ring, drop the core interior nodes
        used = np.zeros(nodes.shape[0], dtype=bool)
        used[tets.ravel()] = True
        remap = -np.ones(nodes.shape[0], dtype=np.int64)
        remap[used] = np.arange(int(used.sum()))
        nodes, tets = nodes[used], remap[tets]
    tets = orient_tets(nodes, tets)
    rr = np.hypot(nodes[:, 0], nodes[:, 1])
    sets = {
        "bone": np.nonzero(rr <= bone_radius * (1 + 1e-9))[0],
        "bone_surface": np.nonzero(np.isclose(rr, bone_radius, rtol=1e-9, atol=1e-12))[0],
        "skin": np.nonzero(np.isclose(rr, outer_radius))[0],
        "ends": np.nonzero(np.isclose(nodes[:, 2], 0.0) | np.isclose(nodes[:, 2], length))[0],
    }
    mesh = Mesh.from_tets(nodes, tets, regions=regs, region_names=("bone", "tissue", "skin"), node_sets=sets)
    return mesh
