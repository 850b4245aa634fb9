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
naming the offending element and the fix.  :data:`KUHN_TETS` is the Kuhn/Freudenthal split of
a cube into six tetrahedra along its (0,0,0)-(1,1,1) diagonal, used by the structured
generators (:mod:`tissuejax.mesh.generators`) and by the hexahedron import of
:mod:`tissuejax.mesh.io`.
"""

from __future__ import annotations

import dataclasses
import itertools
import warnings
from typing import Mapping, Sequence

import numpy as np

from ..errors import MeshError

__all__ = [
    "MeshError",
    "Mesh",
    "SurfaceMesh",
    "validate_tets",
    "tet_signed_volumes",
    "orient_tets",
    "boundary_faces",
    "unique_edges",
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
        raise MeshError(f"non-manifold volume mesh: a face of tetrahedron {bad} is shared by more than two tetrahedra (duplicate or overlapping elements); remove the duplicated tetrahedra")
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
        raise MeshError(f"{what}: node {int(bad[0])} has non-finite coordinates {nodes[bad[0]].tolist()} ({bad.size} such nodes); fix or remove them before building a body")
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
        raise MeshError("the mesh has no tetrahedra; a volume model needs a tetrahedral mesh (for a surface-only model use SurfaceMesh / read_surface)")
    if not np.issubdtype(tets.dtype, np.integer):
        if not np.all(np.isfinite(tets)) or np.any(tets != np.round(tets)):
            raise MeshError("tetrahedra must hold integer node indices")
    tets = tets.astype(np.int64)
    n = nodes.shape[0]
    oob = np.nonzero(np.any((tets < 0) | (tets >= n), axis=1))[0]
    if oob.size:
        t = int(oob[0])
        raise MeshError(f"tetrahedron {t} references node indices {tets[t].tolist()} outside 0..{n - 1} ({oob.size} such tetrahedra); check the index base (0-based) of the element table")
    srt = np.sort(tets, axis=1)
    rep = np.nonzero(np.any(srt[:, 1:] == srt[:, :-1], axis=1))[0]
    if rep.size:
        t = int(rep[0])
        raise MeshError(f"tetrahedron {t} repeats a node {tets[t].tolist()} (a degenerate, zero-volume element; {rep.size} such); remove it or repair the mesh")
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
        raise MeshError(f"tetrahedron {t} (nodes {tets[t].tolist()}) has zero volume ({vol[t]:.3e} m³; {zero.size} such); its nodes are coplanar: remove or re-mesh these elements")
    neg = vol < 0
    if np.all(neg):
        warnings.warn(
            "all tetrahedra are negatively oriented (inverted node order); re-oriented them by swapping local nodes 1 and 2",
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
    :func:`thigh`) or :func:`tissuejax.mesh.io.read_mesh`.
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

    def lumped(self, per_tet=1.0) -> np.ndarray:
        """Row-sum lumping of a per-element density onto the nodes, (N,): m_a = Σ_{e ∋ a} w_e V_e / 4
        (``per_tet`` scalar or (T,); a density ρ [kg/m³] gives the lumped masses [kg], 1 the
        nodal volumes [m³]).  The differentiable JAX form on a body is
        :func:`tissuejax.models.fem.lumped_mass`."""
        w = np.broadcast_to(np.asarray(per_tet, dtype=float), (self.n_tets,))
        m = np.zeros(self.n_nodes)
        np.add.at(m, self.tets.ravel(), np.repeat(w * self.volumes() / 4.0, 4))
        return m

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
            raise MeshError(f"surface triangle {int(oob[0])} references nodes {tri[oob[0]].tolist()} outside 0..{nodes.shape[0] - 1}; check the index base of the face table")
        p = nodes[tri]
        area2 = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        scale = float(np.linalg.norm(nodes.max(0) - nodes.min(0))) ** 2
        bad = np.nonzero(area2 <= 1e-14 * max(scale, np.finfo(float).tiny))[0]
        if bad.size:
            raise MeshError(f"surface triangle {int(bad[0])} (nodes {tri[bad[0]].tolist()}) has zero area ({bad.size} such); remove degenerate triangles")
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


def orient_tets(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The tetrahedra ``tets`` (T, 4) reordered to positive orientation: corners 1 and 2 of every
    tetrahedron with signed volume ((x₁ − x₀)×(x₂ − x₀))·(x₃ − x₀)/6 < 0 swapped (a copy;
    ``nodes`` (N, 3) [m])."""
    neg = tet_signed_volumes(nodes, tets) < 0
    tets = tets.copy()
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return tets
