r"""Contact localisation: from one colliding facet (or several), the connected contact zone of
a triangle surface, its contour and its area, in work proportional to the zone (the seed's
contour / inner / outer boundary search, as one breadth-first flood fill).

Facet adjacency (:func:`adjacency`, host, once per surface)
-----------------------------------------------------------
Two facets are **edge-adjacent** when they share an edge (two vertices).  Local edge e of
facet (a, b, c) is (v_e, v_{e+1 mod 3}): edge 0 = (a, b), 1 = (b, c), 2 = (c, a).  The
:class:`Adjacency` holds, per facet, the facets across its edges (F, K) int32, −1 padded, and
the local edge each one is across (F, K); K = 3 on a 2-manifold (a facet across each edge, −1
across an edge of the surface's boundary), larger where an edge is shared by more than two
facets (non-manifold edges: every facet on the edge is a neighbour of every other).  Also
the surface's boundary edges (B, 2) (edges with one facet) and one incident facet per vertex
(``vertex_facet``, for seeds from colliding vertices).

The contact zone (:func:`contact_zones`, inside ``jit``)
--------------------------------------------------------
"In contact" is a per-facet predicate the caller supplies: an (F,) bool array, or a function
of facet ids (k,) int32 → (k,) bool evaluated only on the facets the fill visits (so a rigid
tool's signed distance is computed on the zone and its border only: :func:`tool_contact`).
A **zone** is a connected component of the subgraph of in-contact facets under edge
adjacency; the zones found are those containing a seed.

Algorithm: a breadth-first flood fill in one ``lax.while_loop``.  The output buffer
``facets`` (capacity,) is also the queue (zone facets are appended when discovered and popped
in order).  Each iteration either pops a facet f — its K neighbours not yet seen are
classified by the predicate (in contact: appended to the queue; not: *border*, the outer
boundary), then each local edge of f with no in-zone facet across it is a **boundary edge**
(the zone's contour, inner boundary = f, outer = the facet across), appended as the vertex
pair (v_e, v_{e+1}) in f's orientation (so, for outward-oriented facets, the contour runs
counter-clockwise around the zone seen from outside) — or, when the queue is empty, takes the
next seed (a seed already in a zone, or not in contact, starts nothing).  A per-facet status
(unseen / zone / outside) makes each facet classified once.

Work: ``iterations`` = facets popped + seeds taken = ``count`` + (valid seeds); the predicate
is evaluated K times per pop and once per seed; ``visits`` counts the distinct facets
classified = zone facets + their distinct border facets (+ seeds not in contact).  None of it
depends on the surface size F; the only O(F) step is the initialisation of the status array
(an (F,) int8 fill), and, if the caller passes an array predicate, computing that array.

Capacity (static): ``capacity`` facets (the queue), ``capacity_b`` boundary edges (default
3 × capacity: a zone of n facets has at most 3n boundary edges, so it never overflows first).
When a zone does not fit, the fill **stops** with ``overflow`` set and ``count`` the facets
discovered so far (a lower bound, > capacity): the result is incomplete and must not be used
(:meth:`Zone.to_numpy` refuses it, :func:`zone_area` returns NaN).  :func:`find_zones` (host)
grows the capacity, recompiles and warns, as :func:`~tissuejax.collision.bvh.find_candidates`
does; inside ``jit`` pass a capacity found on the host and check ``overflow``.

Several zones: :func:`contact_zones` takes seeds (S,) int32 (−1 = none), e.g. the facets of
the broad phase's candidate pairs (:func:`~tissuejax.collision.bvh.query`: ``pairs[:, 1]`` of
a point / tool tree against the triangle tree) or ``vertex_facet`` of the colliding vertices;
each facet slot carries its zone number (``zone``, in order of discovery) and
:func:`zone_areas` sums the area per zone.  :func:`contact_zone` is the one-seed case.

References for the tests: :func:`reference_zones` (host, SciPy connected components of the
in-contact subgraph).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CollisionError

__all__ = [
    "Adjacency",
    "Zone",
    "adjacency",
    "contact_zones",
    "contact_zone",
    "find_zones",
    "zone_area",
    "zone_areas",
    "facet_areas",
    "tool_contact",
    "tool_contact_facets",
    "tool_contact_zones",
    "reference_zones",
    "MAX_CAPACITY",
]

#: largest zone buffer :func:`find_zones` grows to
MAX_CAPACITY = 1 << 24

# facet status during a fill
_UNSEEN, _ZONE, _OUTSIDE = 0, 1, 2


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Adjacency:
    """Edge adjacency of a triangle surface (module docstring; built by :func:`adjacency`).

    ``triangles`` (F, 3) int32; ``neighbors`` (F, K) int32 the facets across f's edges (−1
    padded); ``neighbor_edge`` (F, K) int32 the local edge of f each is across (0..2, −1
    padded); ``boundary_edges`` (B, 2) int32 the surface's boundary edges (one facet);
    ``vertex_facet`` (N,) int32 one facet incident to each vertex (−1: none).  Static:
    ``n_facets`` F, ``n_vertices`` N, ``non_manifold`` the number of edges with more than two
    facets."""

    triangles: jax.Array
    neighbors: jax.Array
    neighbor_edge: jax.Array
    boundary_edges: jax.Array
    vertex_facet: jax.Array
    n_facets: int = dataclasses.field(metadata=dict(static=True))
    n_vertices: int = dataclasses.field(metadata=dict(static=True))
    non_manifold: int = dataclasses.field(metadata=dict(static=True))

    @property
    def max_degree(self) -> int:
        return int(self.neighbors.shape[1])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Zone:
    """Contact zone(s) of a fill (module docstring).

    ``facets`` (capacity,) int32 zone facets in discovery order (−1 after ``count``);
    ``zone`` (capacity,) int32 the zone number of each (−1 padded); ``count`` int32 facets
    found (a lower bound when ``overflow``); ``n_zones`` int32; ``boundary`` (capacity_b, 2)
    int32 contour edges as vertex pairs (−1 padded), ``boundary_zone`` (capacity_b,) their
    zone, ``boundary_count`` int32; ``border_count`` int32 distinct non-contact facets
    across the contour (the outer boundary; surface boundary edges have none);
    ``iterations`` int32 while-loop iterations, ``visits`` int32 facets classified;
    ``overflow`` bool: a buffer was too small and the result is incomplete.  Static:
    ``capacity``, ``capacity_b``."""

    facets: jax.Array
    zone: jax.Array
    count: jax.Array
    n_zones: jax.Array
    boundary: jax.Array
    boundary_zone: jax.Array
    boundary_count: jax.Array
    border_count: jax.Array
    iterations: jax.Array
    visits: jax.Array
    overflow: jax.Array
    capacity: int = dataclasses.field(metadata=dict(static=True))
    capacity_b: int = dataclasses.field(metadata=dict(static=True))

    def _check(self) -> None:
        if bool(np.any(np.asarray(self.overflow))):
            raise CollisionError(
                f"the contact-zone buffers overflowed (at least {int(np.max(self.count))} facets for capacity {self.capacity}, "
                f"{int(np.max(self.boundary_count))} contour edges for {self.capacity_b}): the zone is incomplete; "
                "use find_zones (which grows them) or pass a larger capacity"
            )

    def to_numpy(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(facets (count,), zone number (count,), contour edges (boundary_count, 2), their
        zone (boundary_count,)) as NumPy arrays (host; not under ``vmap``).  Raises
        :class:`CollisionError` on an overflowed result."""
        self._check()
        n, nb = int(self.count), int(self.boundary_count)
        return np.asarray(self.facets)[:n], np.asarray(self.zone)[:n], np.asarray(self.boundary)[:nb], np.asarray(self.boundary_zone)[:nb]


# -- adjacency (host) ----------------------------------------------------------------------
def adjacency(triangles: np.ndarray, n_vertices: int | None = None) -> Adjacency:
    """Edge adjacency of the facets ``triangles`` (F, 3) vertex ids (host, NumPy, once per
    surface; ``n_vertices``: rows of the position array, default max id + 1).  Raises
    :class:`CollisionError` for malformed input or a facet with a repeated vertex."""
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3 or tri.shape[0] == 0:
        raise CollisionError(f"triangles have shape {tri.shape}; expected (F, 3) vertex ids with F ≥ 1")
    if not np.issubdtype(tri.dtype, np.integer):
        raise CollisionError(f"triangles must hold integer vertex ids, got dtype {tri.dtype}")
    tri = tri.astype(np.int64)
    F = tri.shape[0]
    nv = int(tri.max()) + 1 if n_vertices is None else int(n_vertices)
    if tri.min() < 0 or tri.max() >= nv:
        raise CollisionError(f"triangle vertex ids must lie in 0..{nv - 1}; got {int(tri.min())}..{int(tri.max())}")
    if np.any((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 2] == tri[:, 0])):
        bad = int(np.nonzero((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 2] == tri[:, 0]))[0][0])
        raise CollisionError(f"facet {bad} has a repeated vertex {tri[bad].tolist()}: remove degenerate facets")
    a, b = tri, np.roll(tri, -1, axis=1)  # local edge e = (v_e, v_{e+1})
    key = np.sort(np.stack([a, b], axis=-1).reshape(-1, 2), axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    rows: list[list[tuple[int, int]]] = [[] for _ in range(F)]
    nbr = -np.ones((F, 3), np.int64)
    # two facets on an edge (the manifold case): vectorised
    two = np.nonzero(counts == 2)[0]
    if two.size:
        s = order[starts[two]]
        t = order[starts[two] + 1]
        nbr[s // 3, s % 3] = t // 3
        nbr[t // 3, t % 3] = s // 3
    extra = np.nonzero(counts > 2)[0]
    for u in extra:  # non-manifold edges: every facet on the edge is a neighbour of every other
        members = order[starts[u] : starts[u + 1]]
        for m in members:
            for o in members:
                if o != m:
                    rows[m // 3].append((int(o // 3), int(m % 3)))
    K = 3 + max((len(r) - 0 for r in rows), default=0)
    neighbors = -np.ones((F, K), np.int64)
    nedge = -np.ones((F, K), np.int64)
    neighbors[:, :3] = nbr
    nedge[:, :3] = np.where(nbr >= 0, np.arange(3)[None, :], -1)
    for f, r in enumerate(rows):
        for j, (o, e) in enumerate(r):
            neighbors[f, 3 + j], nedge[f, 3 + j] = o, e
    if not extra.size:
        neighbors, nedge = neighbors[:, :3], nedge[:, :3]
    one = order[starts[np.nonzero(counts == 1)[0]]]
    boundary = np.stack([a.reshape(-1)[one], b.reshape(-1)[one]], axis=1) if one.size else np.zeros((0, 2), np.int64)
    vf = -np.ones(nv, np.int64)
    vf[tri[::-1].reshape(-1)] = np.repeat(np.arange(F)[::-1], 3)  # the lowest facet id per vertex
    return Adjacency(
        triangles=jnp.asarray(tri, jnp.int32),
        neighbors=jnp.asarray(neighbors, jnp.int32),
        neighbor_edge=jnp.asarray(nedge, jnp.int32),
        boundary_edges=jnp.asarray(boundary, jnp.int32),
        vertex_facet=jnp.asarray(vf, jnp.int32),
        n_facets=F,
        n_vertices=nv,
        non_manifold=int(extra.size),
    )


# -- the fill (jit) ------------------------------------------------------------------------
def _predicate(adj: Adjacency, in_contact: Any) -> Callable[[jax.Array], jax.Array]:
    if callable(in_contact):
        return in_contact
    arr = jnp.asarray(in_contact)
    if arr.shape != (adj.n_facets,):
        raise CollisionError(f"in_contact has shape {arr.shape}; expected ({adj.n_facets},) bool, one per facet (or a function of facet ids)")
    arr = arr.astype(bool)
    return lambda ids: arr[ids]


def contact_zones(adj: Adjacency, in_contact: Any, seeds: jax.Array, capacity: int, capacity_b: int | None = None) -> Zone:
    """The contact zones containing ``seeds`` (S,) int32 facet ids (−1 = none) of the facets
    where ``in_contact`` holds ((F,) bool, or a function facet ids (k,) int32 → (k,) bool):
    a breadth-first flood fill in one ``lax.while_loop`` (module docstring).  ``capacity``
    (zone facets) and ``capacity_b`` (contour edges, default 3 × capacity) are static buffer
    sizes; check ``overflow``.  Jittable (capacities static) and vmappable."""
    capacity = int(capacity)
    capacity_b = 3 * capacity if capacity_b is None else int(capacity_b)
    if not 1 <= capacity <= MAX_CAPACITY or not 1 <= capacity_b <= 3 * MAX_CAPACITY:
        raise CollisionError(f"capacity must be in 1..{MAX_CAPACITY} (and capacity_b in 1..{3 * MAX_CAPACITY}), got {capacity}, {capacity_b}")
    pred = _predicate(adj, in_contact)
    seeds = jnp.atleast_1d(jnp.asarray(seeds, jnp.int32))
    if seeds.ndim != 1:
        raise CollisionError(f"seeds have shape {seeds.shape}; expected (S,) facet ids")
    S = seeds.shape[0]
    # valid seeds first, in their order (an O(S) compaction, so the loop ends after the last one)
    ok = (seeds >= 0) & (seeds < adj.n_facets)
    pos = jnp.where(ok, jnp.cumsum(ok, dtype=jnp.int32) - 1, S)
    seeds = jnp.full((S,), -1, jnp.int32).at[pos].set(seeds, mode="drop")
    n_seeds = jnp.sum(ok, dtype=jnp.int32)
    tri, nbrs_all, nedge_all = adj.triangles, adj.neighbors, adj.neighbor_edge
    i32 = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731

    state0 = dict(
        status=jnp.zeros((adj.n_facets,), jnp.int8),
        facets=jnp.full((capacity,), -1, jnp.int32),
        zone=jnp.full((capacity,), -1, jnp.int32),
        boundary=jnp.full((capacity_b, 2), -1, jnp.int32),
        bzone=jnp.full((capacity_b,), -1, jnp.int32),
        head=i32(0),
        tail=i32(0),
        nb=i32(0),
        border=i32(0),
        n_zones=i32(0),
        ptr=i32(0),
        it=i32(0),
        visits=i32(0),
    )

    def cond(s):
        return ((s["head"] < s["tail"]) | (s["ptr"] < n_seeds)) & (s["tail"] <= capacity)

    def take_seed(s):
        f = seeds[jnp.minimum(s["ptr"], S - 1)]
        fresh = s["status"][f] == _UNSEEN
        c = pred(f[None])[0]
        add = fresh & c
        s = dict(s)
        s["status"] = s["status"].at[f].set(jnp.where(fresh, jnp.where(c, _ZONE, _OUTSIDE), s["status"][f]).astype(jnp.int8))
        s["facets"] = s["facets"].at[jnp.where(add, s["tail"], capacity)].set(f, mode="drop")
        s["zone"] = s["zone"].at[jnp.where(add, s["tail"], capacity)].set(s["n_zones"], mode="drop")
        s["tail"] = s["tail"] + add
        s["n_zones"] = s["n_zones"] + add
        s["visits"] = s["visits"] + fresh
        s["ptr"] = s["ptr"] + 1
        return s

    def pop(s):
        h = s["head"]
        f = s["facets"][h]
        z = s["zone"][h]
        nb = nbrs_all[f]  # (K,)
        ne = nedge_all[f]
        valid = nb >= 0
        nbc = jnp.maximum(nb, 0)
        st = s["status"][nbc]
        new = valid & (st == _UNSEEN)
        c = pred(nbc) & new
        s = dict(s)
        upd = jnp.where(c, _ZONE, _OUTSIDE).astype(jnp.int8)
        s["status"] = s["status"].at[jnp.where(new, nbc, adj.n_facets)].set(upd, mode="drop")
        slot = s["tail"] + jnp.cumsum(c, dtype=jnp.int32) - 1
        slot = jnp.where(c, slot, capacity)
        s["facets"] = s["facets"].at[slot].set(nbc, mode="drop")
        s["zone"] = s["zone"].at[slot].set(z, mode="drop")
        s["tail"] = s["tail"] + jnp.sum(c, dtype=jnp.int32)
        s["visits"] = s["visits"] + jnp.sum(new, dtype=jnp.int32)
        s["border"] = s["border"] + jnp.sum(new & ~c, dtype=jnp.int32)
        # contour: local edges with no in-zone facet across
        inzone = valid & ((st == _ZONE) | c)
        across = jnp.any(inzone[None, :] & (ne[None, :] == jnp.arange(3, dtype=jnp.int32)[:, None]), axis=1)  # (3,)
        bnd = ~across
        v = tri[f]
        edges = jnp.stack([v, jnp.roll(v, -1)], axis=1)  # (3, 2)
        bslot = jnp.where(bnd, s["nb"] + jnp.cumsum(bnd, dtype=jnp.int32) - 1, capacity_b)
        s["boundary"] = s["boundary"].at[bslot].set(edges, mode="drop")
        s["bzone"] = s["bzone"].at[bslot].set(z, mode="drop")
        s["nb"] = s["nb"] + jnp.sum(bnd, dtype=jnp.int32)
        s["head"] = h + 1
        return s

    def body(s):
        s = jax.lax.cond(s["head"] < s["tail"], pop, take_seed, s)
        s["it"] = s["it"] + 1
        return s

    s = jax.lax.while_loop(cond, body, state0)
    overflow = (s["tail"] > capacity) | (s["nb"] > capacity_b)
    return Zone(
        facets=s["facets"],
        zone=s["zone"],
        count=s["tail"],
        n_zones=s["n_zones"],
        boundary=s["boundary"],
        boundary_zone=s["bzone"],
        boundary_count=s["nb"],
        border_count=s["border"],
        iterations=s["it"],
        visits=s["visits"],
        overflow=overflow,
        capacity=capacity,
        capacity_b=capacity_b,
    )


def contact_zone(adj: Adjacency, in_contact: Any, seed: int | jax.Array, capacity: int, capacity_b: int | None = None) -> Zone:
    """The contact zone of one seed facet (:func:`contact_zones` with one seed; a seed not in
    contact gives an empty zone)."""
    return contact_zones(adj, in_contact, jnp.reshape(jnp.asarray(seed, jnp.int32), (1,)), capacity, capacity_b)


# -- areas ---------------------------------------------------------------------------------
def facet_areas(x: jax.Array, triangles: jax.Array) -> jax.Array:
    """Areas (…,) [m²] of the facets ``triangles`` (…, 3) at positions x (N, 3) [m]."""
    p = jnp.asarray(x)[jnp.asarray(triangles)]
    return 0.5 * jnp.linalg.norm(jnp.cross(p[..., 1, :] - p[..., 0, :], p[..., 2, :] - p[..., 0, :]), axis=-1)


def zone_area(x: jax.Array, triangles: jax.Array, zone: Zone) -> jax.Array:
    """Total area [m²] of the zone's facets at positions x (N, 3) [m] (all zones of the fill);
    NaN when the zone overflowed (it is incomplete).  Work O(capacity), jittable."""
    tri = jnp.asarray(triangles)[jnp.maximum(zone.facets, 0)]
    a = facet_areas(x, tri)
    total = jnp.sum(jnp.where(zone.facets >= 0, a, 0.0))
    return jnp.where(zone.overflow, jnp.nan, total)


def zone_areas(x: jax.Array, triangles: jax.Array, zone: Zone, max_zones: int) -> jax.Array:
    """Area per zone (max_zones,) [m²] (zone numbers of :attr:`Zone.zone`; zones beyond
    ``max_zones`` are not counted); NaN when the zone overflowed."""
    tri = jnp.asarray(triangles)[jnp.maximum(zone.facets, 0)]
    a = jnp.where(zone.facets >= 0, facet_areas(x, tri), 0.0)
    out = jax.ops.segment_sum(a, jnp.where(zone.zone >= 0, zone.zone, max_zones), num_segments=int(max_zones))
    return jnp.where(zone.overflow, jnp.nan, out)


# -- rigid-tool predicates -----------------------------------------------------------------
def tool_contact(tool: Any, x: jax.Array, triangles: jax.Array, *, tol: float | jax.Array = 0.0, where: str = "vertices", vertex_mask: jax.Array | None = None) -> Callable[[jax.Array], jax.Array]:
    """The per-facet contact predicate of a rigid tool (anything with
    ``signed_distance(points (..., 3)) -> (...)`` [m], e.g. :mod:`tissuejax.tools`): a
    function facet ids (k,) → (k,) bool, for :func:`contact_zones`, that evaluates the tool
    only on those facets.  ``where = "vertices"``: a facet is in contact when any of its
    vertices has signed distance g ≤ ``tol`` [m] (and, with ``vertex_mask`` (N,) bool, is a
    contact candidate: a vertex the tool acts on); ``"centroid"``: when its centroid does."""
    if where not in ("vertices", "centroid"):
        raise CollisionError(f'where must be "vertices" or "centroid", got {where!r}')
    x = jnp.asarray(x)
    tri = jnp.asarray(triangles)
    mask = None if vertex_mask is None else jnp.asarray(vertex_mask, bool)

    def pred(ids: jax.Array) -> jax.Array:
        t = tri[ids]  # (k, 3)
        p = x[t]  # (k, 3, 3)
        if where == "centroid":
            return tool.signed_distance(p.mean(axis=-2)) <= tol
        hit = tool.signed_distance(p) <= tol
        if mask is not None:
            hit = hit & mask[t]
        return jnp.any(hit, axis=-1)

    return pred


def tool_contact_facets(tool: Any, x: jax.Array, triangles: jax.Array, **kw) -> jax.Array:
    """:func:`tool_contact` on every facet: (F,) bool (O(F); for seeds and references)."""
    tri = jnp.asarray(triangles)
    return tool_contact(tool, x, tri, **kw)(jnp.arange(tri.shape[0], dtype=jnp.int32))


def tool_contact_zones(adj: Adjacency, tool: Any, x: jax.Array, nodes: jax.Array, capacity: int, *, tol: float | jax.Array = 0.0) -> Zone:
    """Every contact zone of a rigid tool on the surface of ``adj`` at positions x (N, 3) [m]:
    the contact candidates ``nodes`` (C,) (the vertices the tool acts on) with signed distance
    ≤ ``tol`` [m] seed the fill through one incident facet each (``vertex_facet``), and a
    facet is in contact when one of its candidate vertices is (:func:`tool_contact`).  Work:
    O(C) for the seeds, then the fill's (zone + border).  Jittable (``capacity`` static);
    ``capacity`` = ``adj.n_facets`` can never overflow."""
    x = jnp.asarray(x)
    nodes = jnp.asarray(nodes, jnp.int32)
    g = tool.signed_distance(x[nodes])
    seeds = jnp.where(g <= tol, adj.vertex_facet[nodes], -1)
    mask = jnp.zeros((adj.n_vertices,), bool).at[nodes].set(True)
    return contact_zones(adj, tool_contact(tool, x, adj.triangles, tol=tol, vertex_mask=mask), seeds, capacity)


# -- host wrapper --------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("capacity", "capacity_b"))
def _zones_jit(adj, in_contact, seeds, capacity, capacity_b):
    return contact_zones(adj, in_contact, seeds, capacity, capacity_b)


def _next_pow2_above(n: int) -> int:
    return 1 << int(n).bit_length()


def find_zones(adj: Adjacency, in_contact: Any, seeds: Any, *, capacity: int | None = None, capacity_b: int | None = None, max_capacity: int = MAX_CAPACITY) -> Zone:
    """Host-side :func:`contact_zones` with an (F,) bool predicate array, growing the buffers
    until nothing overflows: an overflowed fill stops early (its count is only a lower
    bound), so the capacity goes to the next power of two above the number of facets in
    contact (an upper bound on any zone: one recompilation), and it warns
    (``UserWarning`` naming the new capacity: pass it next time).  Default capacity 64.  The
    returned :class:`Zone` never overflowed.  Raises :class:`CollisionError` beyond
    ``max_capacity``."""
    arr = jnp.asarray(in_contact, bool)
    if arr.shape != (adj.n_facets,):
        raise CollisionError(f"in_contact has shape {arr.shape}; expected ({adj.n_facets},) bool")
    seeds = jnp.atleast_1d(jnp.asarray(seeds, jnp.int32))
    bound = int(jnp.sum(arr))  # a zone never holds more facets than are in contact
    cap = int(capacity) if capacity else 64
    cap_b = None if capacity_b is None else int(capacity_b)
    while True:
        z = _zones_jit(adj, arr, seeds, cap, cap_b if cap_b is not None else 3 * cap)
        if not bool(z.overflow):
            return z
        new_cap = _next_pow2_above(bound) if int(z.count) > cap else cap
        new_b = None if cap_b is None else (_next_pow2_above(int(z.boundary_count)) if int(z.boundary_count) > cap_b else cap_b)
        if max(new_cap, new_b or 0) > max_capacity:
            raise CollisionError(f"the contact zone needs more than max_capacity = {max_capacity} facets (at least {int(z.count)} found)")
        warnings.warn(f"contact-zone buffer too small (at least {int(z.count)} facets for capacity {cap}); recompiling with capacity={new_cap} (pass it to avoid the recompilation)", stacklevel=2)
        cap, cap_b = new_cap, new_b


# -- reference (host) ----------------------------------------------------------------------
def reference_zones(triangles: np.ndarray, in_contact: np.ndarray, seeds: Any) -> tuple[np.ndarray, np.ndarray]:
    """Reference (host, SciPy): the facets of the connected components (edge adjacency) of
    the in-contact facets that contain a seed, sorted, and the contour edges of their union,
    as sorted vertex pairs (rows sorted)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    tri = np.asarray(triangles, np.int64)
    F = tri.shape[0]
    inc = np.asarray(in_contact, bool)
    key = np.sort(np.stack([tri, np.roll(tri, -1, axis=1)], axis=-1).reshape(-1, 2), axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    fac = np.repeat(np.arange(F), 3)
    # facet–edge incidence restricted to facets in contact; facets sharing an edge are connected
    keep = inc[fac]
    A = sp.csr_matrix((np.ones(keep.sum()), (fac[keep], inv[keep])), shape=(F, inv.max() + 1))
    G = A @ A.T
    _, labels = connected_components(G, directed=False)
    s = np.atleast_1d(np.asarray(seeds, np.int64))
    s = s[(s >= 0) & (s < F)]
    s = s[inc[s]]
    zone = np.isin(labels, labels[s]) & inc
    facets = np.nonzero(zone)[0]
    # contour: edges of zone facets with no other zone facet on them
    per_edge = np.bincount(inv[zone[fac]], minlength=inv.max() + 1)
    zf = zone[fac]
    bnd = zf & (per_edge[inv] == 1)
    edges = np.sort(key[bnd], axis=1)
    edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))] if edges.size else edges.reshape(0, 2)
    return facets, edges
