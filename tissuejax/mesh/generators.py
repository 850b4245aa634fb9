"""Structured mesh generators: box, benchmark beam, cylinder, layered slab, thigh, and the
graded quarter cylinder of axisymmetric indentations and the graded quarter sphere cap of
two-body (Hertz) contacts.

They build structured meshes of hexahedral cells split into six tetrahedra along each cell's
(0,0,0)-(1,1,1) diagonal (Kuhn/Freudenthal split, :data:`~tissuejax.mesh.core.KUHN_TETS`),
exactly as the benchmark beam of ``shared/BENCHMARKS.md``, and return validated
:class:`~tissuejax.mesh.core.Mesh` objects with named node sets.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .core import _CORNERS, KUHN_TETS, Mesh, MeshError, orient_tets

__all__ = [
    "box",
    "graded_levels",
    "quarter_cylinder",
    "sphere_cap",
    "beam",
    "BEAM_RESOLUTIONS",
    "cylinder",
    "layered_slab",
    "thigh",
]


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
    sets = {
        "top": np.nonzero(nodes[:, 2] == 0.0)[0],
        "bottom": np.nonzero(nodes[:, 2] == zl[0])[0],
        "outer": np.nonzero(np.isclose(r, lr[-1]))[0],
        "x0": np.nonzero(nodes[:, 0] == 0.0)[0],
        "y0": np.nonzero(nodes[:, 1] == 0.0)[0],
        "axis": np.arange(n_ax),
    }
    return Mesh.from_tets(nodes, tets, node_sets=sets)


def _levels_to(fine: int, fine_extent: float, growth: float, extent: float) -> np.ndarray:
    """:func:`graded_levels` ending exactly at ``extent`` (a last cell shorter than half the one
    before it is merged into that one)."""
    lv = graded_levels(fine, fine_extent, growth, extent)
    lv = np.append(lv[lv < extent * (1 - 1e-12)], extent)
    if lv.size > 3 and lv[-1] - lv[-2] < 0.5 * (lv[-2] - lv[-3]) and lv[-2] > fine_extent * (1 + 1e-12):
        lv = np.delete(lv, -2)
    return lv


def sphere_cap(
    radius: float,
    cap_radius: float,
    height: float,
    fine_extent: float,
    n_fine: int = 10,
    growth: float = 1.25,
    n_theta: int = 4,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    facing: str = "up",
) -> Mesh:
    """Quarter (0 ≤ θ ≤ π/2) of a spherical cap: the quarter model of a sphere of ``radius`` R [m]
    touching another body at its apex (two-body Hertz contact).

    The cap's curved face is the sphere z = √(R² − r²) − R for r ≤ ``cap_radius`` (< R), apex at
    ``origin``; its flat far face (the body's support) lies ``height`` [m] below the apex
    (``facing = "up"``: the curved face looks along +z) — or the mirror image above it
    (``facing = "down"``).  The mesh is :func:`quarter_cylinder` on graded levels, ``n_fine``
    equal cells over ``fine_extent`` [m] (the contact zone) then growing by ``growth`` per cell
    to ``cap_radius`` in r and to ``height`` through the depth, with ``n_theta`` angular cells,
    whose flat top is mapped onto the sphere by moving every node in z proportionally through
    the depth (z → z + (1 − ζ/height) (√(R² − r²) − R), ζ the node's depth).  Node sets:
    ``cap`` (the curved face), ``base`` (the flat far face), ``outer`` (r = cap_radius), ``x0``
    and ``y0`` (the symmetry planes), ``axis`` and ``apex`` (its node on the curved face)."""
    R, rc, H, fe = float(radius), float(cap_radius), float(height), float(fine_extent)
    if facing not in ("up", "down"):
        raise MeshError(f'sphere_cap facing must be "up" or "down", got {facing!r}')
    if not (R > 0 and 0 < rc < R):
        raise MeshError(f"sphere_cap needs 0 < cap_radius < radius, got cap_radius {rc}, radius {R}")
    sag = R - np.sqrt(R * R - rc * rc)
    if not H > sag:
        raise MeshError(f"sphere_cap height {H} must exceed the cap's sag {sag:.4g} m (R − √(R² − cap_radius²)): the far face would cut the sphere")
    if not (0 < fe < min(rc, H)):
        raise MeshError(f"sphere_cap fine_extent must be in (0, min(cap_radius, height)) = (0, {min(rc, H):.4g}), got {fe}")
    lr = _levels_to(n_fine, fe, growth, rc)
    lz = _levels_to(n_fine, fe, growth, H)
    m = quarter_cylinder(lr, lz, n_theta)
    X = m.nodes.copy()
    r = np.hypot(X[:, 0], X[:, 1])
    zeta = -X[:, 2]  # depth below the flat top, 0 … H
    z = -zeta + (1.0 - zeta / H) * (np.sqrt(np.maximum(R * R - r * r, 0.0)) - R)
    X[:, 2] = z if facing == "up" else -z
    X = X + np.asarray(origin, float)
    tets = orient_tets(X, m.tets)  # the mirror image turns every tet inside out
    sets = {k: v for k, v in m.node_sets.items() if k not in ("top", "bottom")}
    sets["cap"] = m.node_sets["top"]
    sets["base"] = m.node_sets["bottom"]
    axis = m.node_sets["axis"]
    sets["apex"] = axis[m.nodes[axis, 2] == 0.0]
    return Mesh.from_tets(X, tets, node_sets=sets)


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
    ring_uv += [(1.0, t) for t in s[:-1]]  # right edge going up
    ring_uv += [(-t, 1.0) for t in s[:-1]]  # top edge going left
    ring_uv += [(-1.0, -t) for t in s[:-1]]  # left edge going down
    ring_uv += [(t, -1.0) for t in s[:-1]]  # bottom edge going right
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
