r"""Surface checks, closed liver-like surfaces and batched ray casting for the Long Element Method
(SPEC §4.4).  Host-side NumPy only (construction is not differentiated).

Surface checks (:func:`check_closed_surface`)
    A long-element body needs a closed, consistently outward-oriented, non-self-intersecting
    triangle surface.  In order: every undirected edge must belong to exactly two triangles
    (1: the surface is open; > 2: non-manifold); every directed edge must appear once (else two
    neighbours disagree on the orientation); the enclosed signed volume
    V = (1/6) Σ_f x₀·(x₁ × x₂) must be > 0 (else the normals point inward).  Self-intersections
    are detected during ray casting: along every ray the crossings of a valid surface alternate
    entering / leaving, starting with entering and ending with leaving.

Ray casting (:func:`cast_rays`)
    The rays of one direction family are all parallel to the axis e_d, so the acceleration
    structure is a uniform 2-D grid over the plane ⟂ e_d (the LEM grid itself): every triangle is
    binned into the grid cells whose centres fall in its projected bounding box, and only those
    (triangle, cell) pairs are tested (vectorised, no loop over triangles per ray).  A hit is a
    cell centre inside the projected triangle (edge functions, inclusive with a relative
    tolerance); its ray parameter t (the coordinate along e_d) comes from the barycentric
    coordinates.  Crossings shared by several triangles (a ray through an edge or vertex) are
    merged: equal t with one orientation is one crossing, equal t with both orientations is a
    graze and is dropped.  Cost O(F + pairs + hits log hits).

Generators
    :func:`ellipsoid_surface` (a subdivided icosahedron scaled to semi-axes a, b, c),
    :func:`liver_surface` (an ellipsoid of ~10 cm deformed by a thickness taper, an arch and a
    lateral bend, an orientation-preserving map so the surface stays embedded),
    :func:`liver_tets` (a tetrahedral mesh of the same deformed ellipsoid: a Kuhn-split cube
    mapped onto the ball by the spherified-cube map, for FEM comparisons) and
    :func:`box_surface`.
"""

from __future__ import annotations

import numpy as np

from ..errors import LEMError
from ..mesh import Mesh, SurfaceMesh
from .. import mesh as tmesh

__all__ = [
    "LEMError",
    "check_closed_surface",
    "vertex_normals",
    "cast_rays",
    "ellipsoid_surface",
    "liver_surface",
    "liver_map",
    "liver_tets",
    "box_surface",
    "LIVER_SEMI_AXES",
]


# ----------------------------------------------------------------------------------------
# checks
def check_closed_surface(surface: SurfaceMesh) -> float:
    """Check that ``surface`` is closed, manifold, consistently and outward oriented.

    Returns its enclosed volume V [m³] (> 0).  Raises :class:`LEMError` naming the first
    offending edge or the orientation problem and the fix."""
    tri = np.asarray(surface.triangles, dtype=np.int64)
    directed = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    uniq, inv, counts = np.unique(und, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    if np.any(counts == 1):
        bad = uniq[counts == 1]
        raise LEMError(
            f"the surface is open: {bad.shape[0]} edges belong to only one triangle (first edge between nodes "
            f"{bad[0].tolist()}); a long-element body needs a closed surface — fill the holes (or cap the open ends) "
            "before building"
        )
    if np.any(counts > 2):
        bad = uniq[counts > 2]
        raise LEMError(
            f"the surface is non-manifold: edge {bad[0].tolist()} is shared by {int(counts[counts > 2][0])} triangles "
            f"({bad.shape[0]} such edges); split it into separate closed surfaces or remove the duplicated triangles"
        )
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    if np.any(dcounts > 1):
        d = np.unique(directed, axis=0)[dcounts > 1][0]
        f = int(np.nonzero(np.all(directed == d, axis=1))[0][0] % tri.shape[0])
        raise LEMError(
            f"the surface is not consistently oriented: the two triangles at edge {d.tolist()} (one is triangle {f}) "
            "traverse it in the same direction; re-orient the triangles so that all are counter-clockwise seen from outside"
        )
    vol = surface.signed_volume()
    if not vol > 0:
        raise LEMError(
            f"the surface is oriented inward (enclosed signed volume {vol:.4g} m³ ≤ 0): its triangles are clockwise seen from outside; reverse the vertex order of every triangle (triangles[:, ::-1])"
        )
    return float(vol)


def vertex_normals(surface: SurfaceMesh) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) of an outward surface."""
    X = np.asarray(surface.nodes)
    tri = np.asarray(surface.triangles)
    fn = np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]])  # 2·area·n
    n = np.zeros_like(X)
    for k in range(3):
        np.add.at(n, tri[:, k], fn)
    nrm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(nrm > 0, nrm, 1.0)


# ----------------------------------------------------------------------------------------
# ray casting
def grid_axes(d: int) -> tuple[int, int]:
    """The two in-plane axes (cyclic) of direction family d ∈ {0, 1, 2}."""
    return (d + 1) % 3, (d + 2) % 3


def grid_layout(lo: np.ndarray, hi: np.ndarray, d: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid of family d over the bounding box [lo, hi]: (origin (2,), shape (2,) int).  The grid
    is centred on the box; cell (i, j) has centre origin + ((i + ½) s, (j + ½) s)."""
    ax = grid_axes(d)
    ext = np.asarray([hi[ax[0]] - lo[ax[0]], hi[ax[1]] - lo[ax[1]]])
    shape = np.maximum(np.ceil(ext / spacing - 1e-9).astype(np.int64), 1)
    centre = 0.5 * np.asarray([hi[ax[0]] + lo[ax[0]], hi[ax[1]] + lo[ax[1]]])
    origin = centre - 0.5 * shape * spacing
    return origin, shape


def cast_rays(surface: SurfaceMesh, d: int, spacing: float) -> dict[str, np.ndarray]:
    """Intersect the rays of family d (one per grid cell centre, along +e_d) with the surface.

    Returns a dict of the interior intervals: ``cell`` (K, 2) grid indices, ``t_in``, ``t_out`` (K,)
    coordinates along e_d of the entering / leaving crossings [m], ``tri_in``, ``tri_out`` (K,)
    the crossed triangles, ``bary_in``, ``bary_out`` (K, 3) barycentric coordinates of the
    crossing points, and ``origin`` (2,), ``shape`` (2,) of the grid.  Raises :class:`LEMError`
    when crossings do not alternate entering / leaving (a self-intersecting or overlapping
    surface)."""
    X = np.asarray(surface.nodes, dtype=np.float64)
    tri = np.asarray(surface.triangles, dtype=np.int64)
    lo, hi = X.min(0), X.max(0)
    origin, shape = grid_layout(lo, hi, d, spacing)
    a1, a2 = grid_axes(d)
    P = X[tri]  # (F, 3, 3)
    u = (P[:, :, a1] - origin[0]) / spacing - 0.5  # cell coordinates of the vertices
    v = (P[:, :, a2] - origin[1]) / spacing - 0.5
    i0 = np.ceil(u.min(1) - 1e-9).astype(np.int64)
    i1 = np.floor(u.max(1) + 1e-9).astype(np.int64)
    j0 = np.ceil(v.min(1) - 1e-9).astype(np.int64)
    j1 = np.floor(v.max(1) + 1e-9).astype(np.int64)
    i0, j0 = np.maximum(i0, 0), np.maximum(j0, 0)
    i1, j1 = np.minimum(i1, shape[0] - 1), np.minimum(j1, shape[1] - 1)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    # projected (signed, doubled) area; triangles parallel to e_d are never crossed
    du1, dv1 = u[:, 1] - u[:, 0], v[:, 1] - v[:, 0]
    du2, dv2 = u[:, 2] - u[:, 0], v[:, 2] - v[:, 0]
    area2 = du1 * dv2 - dv1 * du2
    ok = np.abs(area2) > 1e-12 * max(1.0, float(np.max(np.abs(area2), initial=0.0)))
    cnt = np.where(ok, ni * nj, 0)
    empty = {
        k: np.zeros((0,) + s, dt)
        for k, s, dt in (("cell", (2,), np.int64), ("t_in", (), float), ("t_out", (), float), ("tri_in", (), np.int64), ("tri_out", (), np.int64), ("bary_in", (3,), float), ("bary_out", (3,), float))
    }
    empty.update(origin=origin, shape=shape)
    total = int(cnt.sum())
    if total == 0:
        return empty
    f = np.repeat(np.arange(tri.shape[0]), cnt)
    start = np.repeat(np.cumsum(cnt) - cnt, cnt)
    k = np.arange(total) - start
    nj_f = np.maximum(nj[f], 1)
    ci = i0[f] + k // nj_f
    cj = j0[f] + k % nj_f
    # barycentric coordinates of the cell centre (ci, cj) in the projected triangle
    pu, pv = ci - u[f, 0], cj - v[f, 0]
    A = area2[f]
    b1 = (pu * dv2[f] - pv * du2[f]) / A
    b2 = (du1[f] * pv - dv1[f] * pu) / A
    b0 = 1.0 - b1 - b2
    tol = 1e-10
    inside = (b0 >= -tol) & (b1 >= -tol) & (b2 >= -tol)
    f, ci, cj = f[inside], ci[inside], cj[inside]
    bary = np.stack([b0[inside], b1[inside], b2[inside]], axis=1)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    t = np.einsum("hk,hk->h", bary, P[f][:, :, d])
    # orientation: the outward normal's e_d component; < 0 means the +e_d ray enters
    nd = np.sign(area2[f])  # sign of (n·e_d) for the cyclic axes (a1, a2, d)
    cell = ci * shape[1] + cj
    order = np.lexsort((t, cell))
    f, cell, t, nd, bary = f[order], cell[order], t[order], nd[order], bary[order]
    # merge crossings at the same point (edges, vertices): one orientation → one crossing
    scale = float(np.linalg.norm(hi - lo))
    new = np.ones(t.size, dtype=bool)
    new[1:] = (cell[1:] != cell[:-1]) | (np.abs(t[1:] - t[:-1]) > 1e-9 * scale)
    run = np.cumsum(new) - 1
    first = np.nonzero(new)[0]
    smin = np.minimum.reduceat(nd, first)
    smax = np.maximum.reduceat(nd, first)
    keep = first[smin == smax]
    f, cell, t, nd, bary = f[keep], cell[keep], t[keep], nd[keep], bary[keep]
    del run
    if t.size == 0:
        return empty
    # alternation check per ray: entering (nd < 0) at even positions, leaving at odd ones
    cstart = np.ones(t.size, dtype=bool)
    cstart[1:] = cell[1:] != cell[:-1]
    firsts = np.nonzero(cstart)[0]
    counts = np.diff(np.append(firsts, t.size))
    pos = np.arange(t.size) - np.repeat(firsts, counts)
    expect = np.where(pos % 2 == 0, -1.0, 1.0)
    bad = (nd != expect) | np.repeat(counts % 2 == 1, counts)
    if np.any(bad):
        h = int(np.nonzero(bad)[0][0])
        c = int(cell[h])
        raise LEMError(
            f"the surface self-intersects or overlaps itself: the ray of direction family {'xyz'[d]} through grid cell "
            f"({c // shape[1]}, {c % shape[1]}) crosses it in the order "
            f"{['in' if s < 0 else 'out' for s in nd[cell == c]]} (a valid closed surface alternates in, out, ...; "
            f"first bad crossing at triangle {int(f[h])}); repair the self-intersection"
        )
    ein, eout = pos % 2 == 0, pos % 2 == 1
    return dict(
        cell=np.stack([cell[ein] // shape[1], cell[ein] % shape[1]], axis=1),
        t_in=t[ein],
        t_out=t[eout],
        tri_in=f[ein],
        tri_out=f[eout],
        bary_in=bary[ein],
        bary_out=bary[eout],
        origin=origin,
        shape=shape,
    )


# ----------------------------------------------------------------------------------------
# generators
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (nodes (N,3), outward triangles (F,3)), 20·4^k triangles."""
    t = (1.0 + 5.0**0.5) / 2.0
    V = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    F = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    V = np.asarray(V, float)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    F = np.asarray(F, np.int64)
    for _ in range(int(subdivisions)):
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        key = np.sort(e, axis=1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = V[uniq[:, 0]] + V[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = V.shape[0] + inv.reshape(3, -1).T  # midpoint ids of edges (01, 12, 20)
        V = np.concatenate([V, mid])
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
        F = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1), np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    return V, F


def ellipsoid_surface(semi_axes=(0.05, 0.035, 0.025), center=(0.0, 0.0, 0.0), subdivisions: int = 3) -> SurfaceMesh:
    """Closed outward ellipsoid surface with semi-axes (a, b, c) [m] about ``center``: an
    icosphere subdivided ``subdivisions`` times (20·4^k triangles, 10·4^k + 2 vertices)."""
    ax = np.asarray(semi_axes, float)
    if ax.shape != (3,) or np.any(ax <= 0):
        raise LEMError(f"ellipsoid semi_axes must be three positive lengths [m], got {semi_axes}")
    if int(subdivisions) < 0 or int(subdivisions) > 7:
        raise LEMError(f"ellipsoid subdivisions must be in 0..7, got {subdivisions}")
    V, F = _icosphere(subdivisions)
    return SurfaceMesh.from_triangles(V * ax + np.asarray(center, float), F)


LIVER_SEMI_AXES = (0.05, 0.035, 0.03)
"""Semi-axes [m] of the ellipsoid the liver-like shape is deformed from (10 cm long)."""


def liver_map(points: np.ndarray, semi_axes=LIVER_SEMI_AXES, taper: float = 0.45, arch: float = 0.25, bend: float = 0.15) -> np.ndarray:
    """The orientation-preserving deformation that turns the ellipsoid into a liver-like shape:
    with ξ = x/a ∈ [−1, 1],

        x' = x,   y' = y + bend·b·sin(πξ/2),   z' = z·(1 − taper·(ξ + 1)/2) + arch·c·(1 − ξ²)

    (thick right lobe at ξ = −1 tapering to a thin left lobe, arched top, lateral bend).  Its
    Jacobian determinant is 1 − taper·(ξ + 1)/2 > 0 for taper < 1, so an embedded surface stays
    embedded and outward."""
    if not 0 <= taper < 1:
        raise LEMError(f"liver taper must be in [0, 1) (it thins the left lobe), got {taper}")
    a, b, c = (float(s) for s in semi_axes)
    x, y, z = np.asarray(points, float).T
    xi = np.clip(x / a, -1.0, 1.0)
    return np.stack([x, y + bend * b * np.sin(0.5 * np.pi * xi), z * (1.0 - taper * (xi + 1.0) / 2.0) + arch * c * (1.0 - xi**2)], axis=1)


def liver_surface(subdivisions: int = 3, semi_axes=LIVER_SEMI_AXES, center=(0.0, 0.0, 0.0), taper: float = 0.45, arch: float = 0.25, bend: float = 0.15) -> SurfaceMesh:
    """A closed outward liver-like surface (~10 cm long; :func:`liver_map` of an ellipsoid)."""
    ell = ellipsoid_surface(semi_axes, (0.0, 0.0, 0.0), subdivisions)
    X = liver_map(ell.nodes, semi_axes, taper, arch, bend) + np.asarray(center, float)
    return SurfaceMesh.from_triangles(X, ell.triangles)


def _spherified_cube(p: np.ndarray) -> np.ndarray:
    """The smooth bijection of the cube [−1, 1]³ onto the unit ball (x√(1 − y²/2 − z²/2 + y²z²/3), ...)."""
    x, y, z = p.T
    x2, y2, z2 = x * x, y * y, z * z
    return np.stack([x * np.sqrt(1 - y2 / 2 - z2 / 2 + y2 * z2 / 3), y * np.sqrt(1 - z2 / 2 - x2 / 2 + z2 * x2 / 3), z * np.sqrt(1 - x2 / 2 - y2 / 2 + x2 * y2 / 3)], axis=1)


def liver_tets(n: int = 8, semi_axes=LIVER_SEMI_AXES, center=(0.0, 0.0, 0.0), taper: float = 0.45, arch: float = 0.25, bend: float = 0.15, ellipsoid: bool = False) -> Mesh:
    """Tetrahedral mesh of the liver-like solid (or the plain ellipsoid with ``ellipsoid=True``):
    an n×n×n Kuhn-split cube mapped onto the ball, scaled by the semi-axes and deformed by
    :func:`liver_map`.  6n³ tets, 6n² + 2 surface nodes.  Node set ``bottom``: surface nodes in the
    lowest 15 % of the height."""
    cube = tmesh.box(n, n, n, size=(2.0, 2.0, 2.0), origin=(-1.0, -1.0, -1.0))
    X = _spherified_cube(cube.nodes) * np.asarray(semi_axes, float)
    if not ellipsoid:
        X = liver_map(X, semi_axes, taper, arch, bend)
    X = X + np.asarray(center, float)
    m = Mesh.from_tets(X, tmesh.orient_tets(X, cube.tets))
    sn = m.surface_nodes()
    z = m.nodes[:, 2]
    zlo, zhi = z.min(), z.max()
    bottom = sn[z[sn] <= zlo + 0.15 * (zhi - zlo)]
    return m.with_node_sets(bottom=bottom, surface=sn)


def box_surface(size=(0.1, 0.06, 0.04), origin=(0.0, 0.0, 0.0), n: int | tuple[int, int, int] = 1) -> SurfaceMesh:
    """Closed outward surface of the box [origin, origin + size] (its faces split into n cells per
    edge, two triangles each)."""
    nn = (n, n, n) if np.isscalar(n) else tuple(n)
    return tmesh.box(*nn, size=size, origin=origin).surface_mesh()
