r"""Construction of a long-element body from a closed surface (SPEC §4.4) and its parameters.

For every direction family d ∈ D (axes x, y, z = 0, 1, 2) a regular grid of spacing s is laid
over the surface's bounding box in the plane ⟂ e_d and one ray per cell centre is cast along
e_d (:func:`tissuejax.lem.geometry.cast_rays`).  Each interior interval [t_in, t_out] of a ray
becomes

* ``mode = "two_ended"`` (default): two single-ended long elements (LEs) split at the interval
  midpoint — LE⁻ with free end at t_in, u = −e_d, and LE⁺ with free end at t_out, u = +e_d, both
  of rest length L = (t_out − t_in)/2;
* ``mode = "anchored"`` (the organ-on-a-table / ICRA 2001 column case): for the family normal to
  the support, one LE per interval anchored on the support end, L = t_out − t_in, free end on the
  far side (u pointing away from the support).  Other families stay two-ended.

Per LE: cross-section A = s² [m²], rest length L [m], outward unit direction u, free-end rest
point p⁰ [m], the crossed surface triangle and the barycentric coordinates of p⁰ in it, the
family and side.  Elements are stored grouped by (family, side): the tension springs only couple
LEs of one group (4-adjacent cells whose intervals overlap; k_ij = k_T · w_ij with w_ij = 1), so
the stiffness matrix K_s is block diagonal over the groups (:mod:`tissuejax.lem.solve` factors the
blocks).

Rendering map (surface vertex displacement from the element elongations)
    For vertex v with unit normal n_v and family d, ū_{v,d} is the average of ΔL_e over the LEs of
    family d on the side sign(n_v·e_d) whose free ends hit the facets around v, weighted by the
    barycentric coordinate of v in the hit facet (SPEC §4.4); vertices no free end of that family
    hits take the inverse-distance average of the 3 nearest free ends of the group (within 2 s).
    Families are blended with weights ω_{v,d} = (n_v·e_d)² / Σ_{d'} (n_v·e_{d'})² (over the
    families present at v):

        d_v = Σ_d ω_{v,d} ū_{v,d} sign(n_v·e_d) e_d .

    If the surface moves by d_n along its normal, family d's LE elongates by d_n/|n·e_d| (its
    ray meets the moved surface there), and the blend returns exactly d_n n_v for three families
    (Σ_d n_d² · (d_n/|n_d|) sign(n_d) e_d = d_n n).  This departs from SPEC §4.4's plain sum
    Σ_d ū_{v,d}, which counts a uniform normal motion up to three times on curved parts; with one
    family it is the same (displacement along that axis).  The map is stored as a sparse
    (vertex, element, weight) list.

Heights for gravity are computed at solve time from the gravity vector (depth below the highest
surface point along g).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..mesh import Mesh, MeshError, SurfaceMesh
from . import geometry as geo
from .geometry import LEMError

__all__ = ["LEMBody", "build", "make_params", "surface", "rebuild", "MODES", "DEFAULT_E", "DEFAULT_DENSITY"]

MODES = ("two_ended", "anchored")
DEFAULT_E = 5e3  # Pa (SPEC §11, liver)
DEFAULT_DENSITY = 1050.0  # kg/m³ (SPEC §11)
DEFAULT_BETA = 0.5  # k_T = β E s (SPEC §11: 0.1–1 × E·s)

_static = dict(static=True)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class LEMBody:
    """A long-element body (a PyTree: arrays are leaves, sizes and the surface are static).

    Per element (n,): ``area`` A [m²], ``length`` L [m], ``direction`` u (n,3) outward unit,
    ``end`` p⁰ (n,3) free-end rest point [m], ``midpoint`` (n,3) element centre [m] (where the
    material field is sampled), ``alignment`` (n,) n_f·u ∈ (0, 1] of the crossed facet's outward
    normal with the element direction (small for grazing elements), ``family`` (0/1/2 = x/y/z), ``group`` and ``local`` (index of
    the element inside its (family, side) group), ``tri`` / ``bary`` (n,3) the crossed surface
    triangle and barycentric coordinates of p⁰.  Groups: ``group_start`` (G,), ``group_index``
    (G, nmax) element ids (−1 padding).  Tension springs: ``pairs`` (P,2), ``pair_weight`` (P,)
    (k_ij = k_T · w_ij).  Rendering map: ``map_rows`` vertex, ``map_cols`` element,
    ``map_w`` weight (nnz,).  ``surface_nodes`` (Nv,3) rest vertices [m], ``triangles`` (F,3),
    ``spacing`` () [m], ``volume`` () [m³] enclosed by the surface.  Defaults from :func:`build`:
    ``E0`` (n,) [Pa], ``tension0`` (P,) [N/m], ``density0`` () [kg/m³].  Static (part of the
    compiled functions' cache key, so bodies of equal sizes share compiled solves): ``n``
    elements, ``n_groups``, ``nmax``, ``families``, ``mode``, ``support``."""

    area: jax.Array
    length: jax.Array
    direction: jax.Array
    end: jax.Array
    midpoint: jax.Array
    alignment: jax.Array
    family: jax.Array
    group: jax.Array
    local: jax.Array
    tri: jax.Array
    bary: jax.Array
    group_start: jax.Array
    group_index: jax.Array
    pairs: jax.Array
    pair_weight: jax.Array
    map_rows: jax.Array
    map_cols: jax.Array
    map_w: jax.Array
    surface_nodes: jax.Array
    triangles: jax.Array
    spacing: jax.Array
    volume: jax.Array
    E0: jax.Array
    tension0: jax.Array
    density0: jax.Array
    n: int = dataclasses.field(default=0, metadata=_static)
    n_groups: int = dataclasses.field(default=0, metadata=_static)
    nmax: int = dataclasses.field(default=0, metadata=_static)
    families: tuple = dataclasses.field(default=(0, 1, 2), metadata=_static)
    mode: str = dataclasses.field(default="two_ended", metadata=_static)
    support: Any = dataclasses.field(default=None, metadata=_static)

    @property
    def n_families(self) -> int:
        return len(self.families)

    @property
    def surface(self) -> SurfaceMesh:
        """The rendered surface (the input surface's vertices and triangles)."""
        return SurfaceMesh(np.asarray(self.surface_nodes, np.float64), np.asarray(self.triangles, np.int64))

    @property
    def n_pairs(self) -> int:
        return int(self.pairs.shape[0])

    def family_volumes(self) -> np.ndarray:
        """Σ A_i L_i per direction family (both half-LEs of each interval) [m³]; each should equal
        the enclosed volume within the grid discretisation (SPEC §12.6)."""
        A, L, fam = np.asarray(self.area), np.asarray(self.length), np.asarray(self.family)
        return np.asarray([float(np.sum((A * L)[fam == d])) for d in self.families])

    def summary(self) -> str:
        fam = np.asarray(self.family)
        per = ", ".join(f"{'xyz'[d]}: {int(np.sum(fam == d))}" for d in self.families)
        return (
            f"LEMBody: {self.n} long elements ({per}; mode {self.mode}), spacing {float(self.spacing):.4g} m, "
            f"{self.n_pairs} tension springs, {self.n_groups} blocks (largest {self.nmax}), surface "
            f"{self.surface_nodes.shape[0]} vertices / {self.triangles.shape[0]} triangles, volume {float(self.volume):.6g} m³"
        )


# ----------------------------------------------------------------------------------------
def _as_surface(surface: SurfaceMesh | Mesh | str | os.PathLike) -> SurfaceMesh:
    if isinstance(surface, SurfaceMesh):
        return surface
    if isinstance(surface, Mesh):
        return surface.surface_mesh()
    if isinstance(surface, (str, os.PathLike)):
        from ..mesh import io as tio

        try:
            return tio.read_surface(surface)
        except MeshError as err:
            if "volume" in str(err).lower() or "tetra" in str(err).lower():
                return tio.read_mesh(surface).surface_mesh()
            raise
    raise LEMError(f"surface must be a SurfaceMesh, a Mesh (its boundary is used) or a path to a surface file, got {type(surface).__name__}")


def _parse_support(support, mode: str, families: tuple) -> tuple[int, int] | None:
    """(axis, side) of the support: side −1 = the support is at the low end (e.g. "-z", a table)."""
    if mode != "anchored":
        if support is not None:
            raise LEMError(f'support = {support!r} is only used with mode = "anchored"; remove it or set mode = "anchored"')
        return None
    if support is None:
        support = "-z"
    if not (isinstance(support, str) and len(support) == 2 and support[0] in "+-" and support[1] in "xyz"):
        raise LEMError(f'support must be one of "-x", "+x", "-y", "+y", "-z", "+z" (the side the organ rests on), got {support!r}')
    axis = "xyz".index(support[1])
    if axis not in families:
        raise LEMError(f"support {support!r} is along {support[1]}, which is not one of the families {['xyz'[d] for d in families]}; add it")
    return axis, (-1 if support[0] == "-" else 1)


def _families(families) -> tuple[int, ...]:
    names = {"x": 0, "y": 1, "z": 2}
    out = []
    for f in families if isinstance(families, (list, tuple)) else [families]:
        f = names.get(f, f) if isinstance(f, str) else f
        if f not in (0, 1, 2) or isinstance(f, bool):
            raise LEMError(f'families must list axes 0/1/2 or "x"/"y"/"z", got {families!r}')
        out.append(int(f))
    if not out or len(set(out)) != len(out):
        raise LEMError(f"families must be 1 to 3 distinct axes, got {families!r}")
    return tuple(sorted(out))


def _material(E, points: np.ndarray, what: str = "E") -> np.ndarray:
    """Per-element values from a float, an (n,) array or a callable(points (n,3)) -> (n,)."""
    n = points.shape[0]
    if callable(E):
        v = np.asarray(E(points), dtype=float).reshape(-1)
    else:
        v = np.asarray(E, dtype=float)
        v = np.full(n, float(v)) if v.ndim == 0 else v.reshape(-1)
    if v.shape != (n,):
        raise LEMError(f"{what} gives {v.shape[0]} values for {n} long elements; give a float, ({n},) values or a callable(points) -> ({n},)")
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise LEMError(f"{what} must be finite and > 0 at every element (Pa), got range {np.nanmin(v):.4g}..{np.nanmax(v):.4g}")
    return v


def _neighbour_pairs(group: np.ndarray, cell: np.ndarray, tlo: np.ndarray, thi: np.ndarray, shape_of: dict) -> np.ndarray:
    """Pairs of elements of one group in 4-adjacent cells with overlapping intervals."""
    pairs = []
    n = group.size
    W = max(int(max(s[1] for s in shape_of.values())) + 2, 2)
    H = max(int(max(s[0] for s in shape_of.values())) + 2, 2)
    key = (group.astype(np.int64) * H + cell[:, 0]) * W + cell[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    for di, dj in ((1, 0), (0, 1)):
        nk = (group.astype(np.int64) * H + cell[:, 0] + di) * W + cell[:, 1] + dj
        lo = np.searchsorted(ks, nk, side="left")
        hi = np.searchsorted(ks, nk, side="right")
        c = hi - lo
        a = np.repeat(np.arange(n), c)
        b = order[np.repeat(lo, c) + (np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c))]
        ok = (tlo[a] < thi[b]) & (tlo[b] < thi[a])
        pairs.append(np.stack([a[ok], b[ok]], axis=1))
    return np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)


def _surface_map(surf: SurfaceMesh, end, direction, family, group, tri, bary, families, spacing):
    """Sparse (vertex, element, weight) map of the rendering blend (module docstring)."""
    from scipy.spatial import cKDTree

    X = np.asarray(surf.nodes)
    T = np.asarray(surf.triangles)
    nv = X.shape[0]
    nrm = geo.vertex_normals(surf)
    rows, cols, ws = [], [], []
    omega = np.zeros((nv, 3))
    blocks = []
    for d in families:
        for side in (-1, 1):
            sel = np.nonzero((family == d) & (np.sign(direction[:, d]) == side))[0]
            vmask = np.sign(nrm[:, d]) == side
            if sel.size == 0:
                continue
            # barycentric splat of each free end onto its facet's three vertices
            r = T[tri[sel]].reshape(-1)
            c = np.repeat(sel, 3)
            w = bary[sel].reshape(-1) + 1e-3  # a floor so a vertex of the hit facet is never weightless
            ok = vmask[r]
            r, c, w = r[ok], c[ok], w[ok]
            tot = np.bincount(r, weights=w, minlength=nv)
            # vertices of this side without a hit: nearest free ends of the group
            miss = np.nonzero(vmask & (tot == 0))[0]
            if miss.size:
                tree = cKDTree(end[sel])
                k = min(3, sel.size)
                dist, idx = tree.query(X[miss], k=k)
                dist, idx = dist.reshape(miss.size, k), idx.reshape(miss.size, k)
                good = dist < 2.0 * spacing
                wk = np.where(good, 1.0 / np.maximum(dist, 1e-3 * spacing), 0.0)
                rr = np.repeat(miss, k)
                r = np.concatenate([r, rr[good.reshape(-1)]])
                c = np.concatenate([c, sel[idx.reshape(-1)][good.reshape(-1)]])
                w = np.concatenate([w, wk.reshape(-1)[good.reshape(-1)]])
                tot = np.bincount(r, weights=w, minlength=nv)
            has = tot > 0
            omega[has & vmask, d] = nrm[has & vmask, d] ** 2
            blocks.append((d, r, c, w / tot[r]))
    osum = omega.sum(1)
    for d, r, c, w in blocks:
        wd = np.where(osum[r] > 0, omega[r, d] / np.where(osum[r] > 0, osum[r], 1.0), 0.0)
        rows.append(r)
        cols.append(c)
        ws.append(w * wd)
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(ws)
    keep = w > 0
    return r[keep], c[keep], w[keep]


def build(
    surface: SurfaceMesh | Mesh | str | os.PathLike,
    spacing: float,
    *,
    families: Sequence[int | str] = (0, 1, 2),
    mode: str = "two_ended",
    support: str | None = None,
    E: float | np.ndarray | Callable[[np.ndarray], np.ndarray] = DEFAULT_E,
    tension: float | np.ndarray | None = None,
    density: float = DEFAULT_DENSITY,
) -> LEMBody:
    """Build the long elements of a closed, outward surface (module docstring).

    ``surface``: a :class:`SurfaceMesh`, a :class:`Mesh` (its boundary) or a surface/volume file
    path; ``spacing`` s [m] > 0 (SPEC §11 default L_obj/20); ``families`` 1–3 axes (0/1/2 or
    "x"/"y"/"z"); ``mode`` "two_ended" | "anchored" with ``support`` "-z" (default; the side the
    organ rests on) or another signed axis; ``E`` [Pa] a float, (n,) values or a material field
    callable(points (n,3) [m]) -> (n,) sampled at the element midpoints; ``tension`` k_T [N/m] per
    tension spring (float or (P,); default β·E·s with β = 0.5, E the mean of the two elements);
    ``density`` ρ [kg/m³] of the fluid.  Raises :class:`LEMError` for open, non-manifold,
    inconsistently or inward oriented and self-intersecting surfaces and for a spacing that
    gives no element."""
    surf = _as_surface(surface)
    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing > 0):
        raise LEMError(f"spacing must be a positive length [m], got {spacing}")
    if mode not in MODES:
        raise LEMError(f"mode must be one of {MODES}, got {mode!r}")
    fams = _families(families)
    sup = _parse_support(support, mode, fams)
    vol = geo.check_closed_surface(surf)
    X = np.asarray(surf.nodes)
    ext = X.max(0) - X.min(0)
    if spacing > 0.5 * float(np.max(ext)):
        raise LEMError(f"spacing {spacing:.4g} m is too coarse for a surface of extent {ext.round(6).tolist()} m; use at most half the largest extent (SPEC default: 1/20 of it)")
    parts = {k: [] for k in ("end", "dir", "len", "fam", "side", "cell", "tlo", "thi", "tri", "bary", "mid")}
    shapes = {}
    for d in fams:
        hits = geo.cast_rays(surf, d, spacing)
        shapes[d] = hits["shape"]
        if hits["t_in"].size == 0:
            continue
        a1, a2 = geo.grid_axes(d)
        origin = hits["origin"]
        c = hits["cell"]
        base = np.zeros((c.shape[0], 3))
        base[:, a1] = origin[0] + (c[:, 0] + 0.5) * spacing
        base[:, a2] = origin[1] + (c[:, 1] + 0.5) * spacing
        e = np.zeros(3)
        e[d] = 1.0
        t_in, t_out = hits["t_in"], hits["t_out"]
        anchored = sup is not None and sup[0] == d
        if anchored:
            side = -sup[1]  # the free end is opposite the support
            t_end = t_out if side > 0 else t_in
            L = t_out - t_in
            sides = [(side, t_end, L, hits["tri_out"] if side > 0 else hits["tri_in"], hits["bary_out"] if side > 0 else hits["bary_in"])]
        else:
            L = 0.5 * (t_out - t_in)
            sides = [(-1, t_in, L, hits["tri_in"], hits["bary_in"]), (1, t_out, L, hits["tri_out"], hits["bary_out"])]
        for side, t_end, Ls, tri, bary in sides:
            p = base.copy()
            p[:, d] = t_end
            parts["end"].append(p)
            parts["dir"].append(np.tile(side * e, (p.shape[0], 1)))
            parts["len"].append(Ls)
            parts["fam"].append(np.full(p.shape[0], d))
            parts["side"].append(np.full(p.shape[0], side))
            parts["cell"].append(c)
            parts["tlo"].append(t_in if anchored or side < 0 else t_in + L)
            parts["thi"].append(t_out if anchored or side > 0 else t_out - L)
            parts["tri"].append(tri)
            parts["bary"].append(bary)
            parts["mid"].append(p - 0.5 * Ls[:, None] * side * e)
    if not parts["end"]:
        raise LEMError(f"no ray of spacing {spacing:.4g} m crosses the surface; use a finer spacing")
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    fam, side = cat["fam"], cat["side"]
    gkey = fam * 2 + (side > 0)
    uniq_g, group = np.unique(gkey, return_inverse=True)
    order = np.lexsort((cat["cell"][:, 1], cat["cell"][:, 0], group))
    cat = {k: v[order] for k, v in cat.items()}
    group = group[order]
    n = group.size
    if np.any(cat["len"] <= 1e-9 * float(np.max(ext))):
        bad = int(np.nonzero(cat["len"] <= 1e-9 * float(np.max(ext)))[0][0])
        raise LEMError(f"long element {bad} has zero rest length (a ray grazes a thin part of the surface); shift or refine the spacing")
    G = uniq_g.size
    counts = np.bincount(group, minlength=G)
    starts = np.cumsum(counts) - counts
    local = np.arange(n) - starts[group]
    nmax = int(counts.max())
    gidx = -np.ones((G, nmax), np.int64)
    gidx[group, local] = np.arange(n)
    pairs = _neighbour_pairs(group, cat["cell"], cat["tlo"], cat["thi"], shapes)
    pw = np.ones(pairs.shape[0])
    Ev = _material(E, cat["mid"], "E")
    if tension is None:
        kT = DEFAULT_BETA * spacing * 0.5 * (Ev[pairs[:, 0]] + Ev[pairs[:, 1]]) if pairs.size else np.zeros(0)
    else:
        kT = np.asarray(tension, float)
        kT = np.full(pairs.shape[0], float(kT)) if kT.ndim == 0 else kT.reshape(-1)
        if kT.shape != (pairs.shape[0],) or not np.all(np.isfinite(kT)) or np.any(kT < 0):
            raise LEMError(f"tension must be a finite value ≥ 0 [N/m] or ({pairs.shape[0]},) such values, got {np.shape(tension)}")
    if not (np.isfinite(density) and density >= 0):
        raise LEMError(f"density must be ≥ 0 [kg/m³], got {density}")
    rows, cols, w = _surface_map(surf, cat["end"], cat["dir"], cat["fam"], group, cat["tri"], cat["bary"], fams, spacing)
    Tn = np.asarray(surf.triangles)[cat["tri"]]
    fn = np.cross(X[Tn[:, 1]] - X[Tn[:, 0]], X[Tn[:, 2]] - X[Tn[:, 0]])
    align = np.einsum("ij,ij->i", fn / np.linalg.norm(fn, axis=1, keepdims=True), cat["dir"])
    f64 = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    A = np.full(n, spacing * spacing)
    return LEMBody(
        area=jnp.asarray(A, f64),
        length=jnp.asarray(cat["len"], f64),
        direction=jnp.asarray(cat["dir"], f64),
        end=jnp.asarray(cat["end"], f64),
        midpoint=jnp.asarray(cat["mid"], f64),
        alignment=jnp.asarray(align, f64),
        family=jnp.asarray(cat["fam"], jnp.int32),
        group=jnp.asarray(group, jnp.int32),
        local=jnp.asarray(local, jnp.int32),
        tri=jnp.asarray(cat["tri"], jnp.int32),
        bary=jnp.asarray(cat["bary"], f64),
        group_start=jnp.asarray(starts, jnp.int32),
        group_index=jnp.asarray(gidx, jnp.int32),
        pairs=jnp.asarray(pairs.reshape(-1, 2), jnp.int32),
        pair_weight=jnp.asarray(pw, f64),
        map_rows=jnp.asarray(rows, jnp.int32),
        map_cols=jnp.asarray(cols, jnp.int32),
        map_w=jnp.asarray(w, f64),
        surface_nodes=jnp.asarray(X, f64),
        triangles=jnp.asarray(surf.triangles, jnp.int32),
        spacing=jnp.asarray(spacing, f64),
        volume=jnp.asarray(vol, f64),
        E0=jnp.asarray(Ev, f64),
        tension0=jnp.asarray(kT, f64),
        density0=jnp.asarray(float(density), f64),
        n=int(n),
        n_groups=int(G),
        nmax=nmax,
        families=fams,
        mode=mode,
        support=support,
    )


def make_params(body: LEMBody, E=None, tension=None, density=None) -> dict:
    """The differentiable parameters of a body: ``{"E": (n,) [Pa], "tension": (P,) [N/m],
    "density": () [kg/m³]}``.

    ``E``: None (the body's), a float, (n,) values or a material field callable(midpoints (n,3))
    -> (n,); ``tension``: None (the body's k_ij), a float k_T for every spring or (P,) values;
    ``density``: None (the body's) or a float.  Concrete values are validated (positive E,
    non-negative tension and density); traced values (inside jit/vmap/grad) pass through."""
    dt = body.area.dtype

    def conv(v, default, n, what, positive):
        if v is None:
            return default
        if callable(v):
            v = _material(v, np.asarray(body.midpoint), what)
        if isinstance(v, jax.core.Tracer):
            return jnp.broadcast_to(v, (n,) if n is not None else ()).astype(dt)
        a = np.asarray(v, dtype=float)
        if n is not None and a.ndim == 0:
            a = np.full(n, float(a))
        if a.shape != ((n,) if n is not None else ()):
            raise LEMError(f"{what} has shape {a.shape}; expected {(n,) if n is not None else ()} (a float is broadcast)")
        if not np.all(np.isfinite(a)) or (np.any(a <= 0) if positive else np.any(a < 0)):
            raise LEMError(f"{what} must be finite and {'> 0' if positive else '≥ 0'}, got range {a.min():.4g}..{a.max():.4g}")
        return jnp.asarray(a, dt)

    return {
        "E": conv(E, body.E0, body.n, "E [Pa]", True),
        "tension": conv(tension, body.tension0, body.n_pairs, "tension [N/m]", False),
        "density": conv(density, body.density0, None, "density [kg/m³]", False),
    }


def surface(body: LEMBody) -> SurfaceMesh:
    """The rendered surface: the input surface whose vertices solutions' ``surface_displacement`` refer to."""
    return body.surface


def rebuild(body: LEMBody, surface_positions, *, spacing: float | None = None, E=None, tension=None, density=None) -> LEMBody:
    """The re-build path for large deformation or topology change (SPEC §4.1: "the matrix A and its
    inverse change for large deformations"): a new body on the deformed surface (same triangles,
    vertices at ``surface_positions`` (Nv,3) [m]) with the same families, mode and support.  The
    material is carried over from the old elements by nearest midpoint unless ``E`` is given;
    ``tension`` defaults to the mean old spring constant.  Factor the new body again."""
    Xn = np.asarray(surface_positions, float)
    old = body.surface
    if Xn.shape != np.asarray(old.nodes).shape:
        raise LEMError(f"surface_positions has shape {Xn.shape}; expected {np.asarray(old.nodes).shape} (the body's surface vertices)")
    surf = SurfaceMesh.from_triangles(Xn, old.triangles)
    if E is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(np.asarray(body.midpoint))
        E0 = np.asarray(body.E0)

        def E(points):  # noqa: E306 - nearest old element's modulus
            return E0[tree.query(points)[1]]

    if tension is None:
        t0 = np.asarray(body.tension0)
        tension = float(t0.mean()) if t0.size else None
    return build(surf, spacing or float(body.spacing), families=body.families, mode=body.mode, support=body.support, E=E, tension=tension, density=float(body.density0) if density is None else density)
