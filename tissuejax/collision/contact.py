r"""Contact between deformable surfaces as energy terms: the seed's penalty on the fictitious
interpenetration, and an intersection-free IPC log barrier with a continuous-collision step
bound — both minimised by the existing Newton, implicit and static solvers.

Surfaces
--------
A :class:`ContactBody` holds the *pair families* of one contact (one ``[[contact]]`` entry):
for two bodies A and B, the points of A against the triangles of B, the points of B against the
triangles of A and (barrier) the edges of A against the edges of B; for self-contact of A, the
points of A against its own triangles and its edges against its own edges, pairs that share a
vertex excluded.  Every family is an AABB tree pair (:mod:`.bvh`) over global node ids of the
system's position array x (N, 3) [m].  At each configuration the energy refits the trees at x
(held constant for differentiation: the pair *set* is piecewise constant, the energy of each
pair carries the derivative) and queries every pair within the activation distance into a
fixed-capacity buffer.  A buffer that overflows makes the energy NaN — the solve stops with
its last good state instead of missing contacts silently — and :func:`fill` tells the host how
full the buffers are so a runner can grow them (:func:`grow`) before they overflow.

Barrier (``method = "barrier"``; Li et al. 2020, *Incremental Potential Contact*)
----------------------------------------------------------------------------------
For each point–triangle and edge–edge pair at unsigned distance d < d̂, with s = d²/d̂²,

    E = κ d̂ Σ_pairs w_pair b(s),    b(s) = −(s − 1)² ln s  (0 < s < 1),  b = 0 for s ≥ 1,

κ [Pa] a pressure scale, d̂ [m] the activation distance, w_pair [m²] the rest area of the pair's
point (a third of its incident triangles) or the mean rest area of its two edges (a third of
their incident triangles).  b is C² at s = 1 and → +∞ as d → 0, so every minimiser is
intersection-free; the pressure at gap d is p ≈ −2κ b′(s) d/d̂ (≈ 1.7 κ at d = d̂/2).  The
line search never crosses: :func:`max_step` bounds every step by the time of impact of the
swept candidate pairs (continuous collision detection on the swept boxes of :func:`.bvh.refit`).
Element Hessians (12 × 12 per pair) are projected to PSD in Newton solves (IPC's choice).
Edge–edge pairs carry IPC's mollifier m(‖a × b‖²) (:func:`_mollifier`), which takes their
barrier smoothly to 0 as the edges turn parallel, where the edge–edge distance is not smooth.

Penalty (``method = "penalty"``; the seed §IV-A)
-------------------------------------------------
For every point p of one body inside the other, behind a triangle whose plane it projects into
(barycentric coordinates in [0, 1]) at signed depth δ = n̂·(p − t₀) ∈ (−δ_max, 0) (n̂ the
triangle's outward unit normal), the shallowest such triangle is the point's exit face and

    E = ½ k Σ_points A_p δ²,

k [Pa/m] the penalty stiffness (pressure per metre of interpenetration), A_p [m²] the point's
rest area.  The penalty lets the surfaces interpenetrate by p/k; it needs no step bound, acts
on nodes only (an edge crossing an edge is not penalised) and does not apply to self-contact
(a surface point is never inside its own body): use the barrier for that.

Everything here is pure JAX (``jit``, ``grad``, ``vmap`` over positions); building the trees and
:func:`intersections` run on the host.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CollisionError
from . import bvh, ccd
from .distance import edge_edge_distance_type, point_triangle_distance_type

__all__ = [
    "METHODS",
    "PairFamily",
    "ContactBody",
    "Surface",
    "surface_of",
    "make_contact",
    "barrier",
    "energy",
    "pair_energies",
    "hessian_blocks",
    "max_step",
    "prepare",
    "with_cache",
    "fill",
    "grow",
    "min_distance",
    "intersections",
    "contact_force",
]

METHODS = ("barrier", "penalty")


# -- surfaces (host) -----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Surface:
    """A closed, outward-oriented triangle surface in global node ids: ``faces`` (F, 3),
    ``edges`` (E, 2) unique sorted, ``points`` (P,) its vertices, and the rest area weights
    ``point_area`` (P,), ``edge_area`` (E,) [m²] (a third of the incident triangles' area).
    ``name``: the body it bounds (for messages)."""

    name: str
    faces: np.ndarray
    edges: np.ndarray
    points: np.ndarray
    point_area: np.ndarray
    edge_area: np.ndarray


def surface_of(name: str, faces: np.ndarray, X: np.ndarray) -> Surface:
    """The :class:`Surface` of triangles ``faces`` (F, 3) (global ids into X (N, 3) [m],
    outward-oriented).  Raises :class:`CollisionError` for an empty or degenerate surface."""
    faces = np.asarray(faces, dtype=np.int64)
    X = np.asarray(X, dtype=np.float64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise CollisionError(f"body {name!r}: its surface has shape {faces.shape}; a contact needs (F, 3) triangles")
    a = 0.5 * np.linalg.norm(np.cross(X[faces[:, 1]] - X[faces[:, 0]], X[faces[:, 2]] - X[faces[:, 0]]), axis=1)
    if np.any(a <= 0) or not np.all(np.isfinite(a)):
        bad = int(np.nonzero(~(a > 0))[0][0])
        raise CollisionError(f"body {name!r}: surface triangle {bad} (nodes {faces[bad].tolist()}) has zero area; fix the mesh")
    points, inv = np.unique(faces.reshape(-1), return_inverse=True)
    pa = np.zeros(points.size)
    np.add.at(pa, inv, np.repeat(a / 3.0, 3))
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, einv = np.unique(e, axis=0, return_inverse=True)
    ea = np.zeros(edges.shape[0])
    np.add.at(ea, einv.reshape(-1), np.repeat(a / 3.0, 3))
    return Surface(name, faces, edges, points, pa, ea)


# -- the contact body (PyTree) -------------------------------------------------------------
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class PairFamily:
    """Candidate pairs of one kind: primitives of ``tree_a`` (points (P, 1) or edges (E, 2))
    against those of ``tree_b`` (triangles or edges; ``None``: ``tree_a`` against itself),
    with the rest area weights ``weight_a``, ``weight_b`` [m²] of their primitives and (edges)
    their squared rest lengths ``length2_a``, ``length2_b`` [m²] (the mollifier's scale).  Static:
    ``kind`` ("pt" | "ee"), the buffer sizes ``capacity`` (pairs) and ``frontier`` (node pairs
    per traversal step) of the energy's query and ``ccd_capacity`` of the swept query."""

    tree_a: bvh.BVH
    tree_b: bvh.BVH | None
    weight_a: jax.Array
    weight_b: jax.Array
    length2_a: jax.Array
    length2_b: jax.Array
    kind: str = dataclasses.field(metadata=dict(static=True))
    capacity: int = dataclasses.field(metadata=dict(static=True))
    frontier: int = dataclasses.field(metadata=dict(static=True))
    ccd_capacity: int = dataclasses.field(metadata=dict(static=True))

    @property
    def primitives_b(self) -> jax.Array:
        return (self.tree_a if self.tree_b is None else self.tree_b).primitives


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class ContactBody:
    """The body of a contact term: its pair families, optionally the candidate pairs of one
    broad-phase query (``cache``, :func:`prepare` / :func:`with_cache`); static ``method``
    (:data:`METHODS`), ``names`` (the bodies, one for self-contact) and ``n_nodes`` (rows of x)."""

    families: tuple
    cache: tuple | None = None
    method: str = dataclasses.field(default="barrier", metadata=dict(static=True))
    names: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    n_nodes: int = dataclasses.field(default=0, metadata=dict(static=True))
    closest_sign: bool = dataclasses.field(default=False, metadata=dict(static=True))

    def cache_valid(self) -> jax.Array:
        """False when a buffer of the cache overflowed (or a position was not finite): the
        pairs of :func:`prepare` are incomplete and the energy on them is NaN."""
        ok = jnp.asarray(True)
        for _, bad in self.cache or ():
            ok = ok & ~bad
        return ok


def _pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def _length2(prims, X) -> np.ndarray:
    p = np.asarray(prims)
    return np.sum((X[p[:, 1]] - X[p[:, 0]]) ** 2, axis=1) if p.ndim == 2 and p.shape[1] == 2 else np.zeros(p.shape[0])


def _family(kind, prims_a, w_a, prims_b, w_b, X, dtype, capacity, self_query) -> PairFamily:
    ta = bvh.build(prims_a, X, dtype=dtype)
    tb = None if self_query else bvh.build(prims_b, X, dtype=dtype)
    n_a = int(np.asarray(prims_a).shape[0])
    # flat face-to-face contact gives several edge–edge candidates per edge (every crossing
    # edge within d̂), fewer point–triangle ones per point; the swept buffers hold twice as many
    cap = _pow2(capacity if capacity else max(256, (4 if kind == "pt" else 8) * n_a))
    leaves = max(ta.n_leaves, (tb or ta).n_leaves)
    la = _length2(prims_a, X)
    lb = la if self_query else _length2(prims_b, X)
    return PairFamily(ta, tb, jnp.asarray(w_a, dtype), jnp.asarray(w_b, dtype), jnp.asarray(la, dtype), jnp.asarray(lb, dtype), kind, cap, _pow2(16 * leaves), 2 * cap)


def make_contact(surfaces: Sequence[Surface], X: np.ndarray, *, method: str = "barrier", capacity: int | None = None, dtype=None) -> ContactBody:
    """The :class:`ContactBody` of two surfaces ``[A, B]`` or of one (``[A]``: self-contact)
    over the rest positions X (N, 3) [m] of the whole system.  ``capacity``: pairs per family
    buffer (default 4 × the family's first-side points, 8 × its edges, at least 256, a power of
    two; the swept buffers of the line search twice that).
    Raises :class:`CollisionError` for an unknown method or a penalty self-contact."""
    if method not in METHODS:
        raise CollisionError(f"contact method must be one of {METHODS}, got {method!r}")
    X = np.asarray(X, dtype=np.float64)
    dt = jnp.zeros(0, dtype=dtype).dtype if dtype is not None else jnp.zeros(0).dtype
    fams = []
    if len(surfaces) == 1:
        (A,) = surfaces
        if method == "penalty":
            raise CollisionError(
                f'self-contact of body {A.name!r} needs method = "barrier": the penalty measures how deep a point is inside the other body, and a surface point is never inside its own'
            )
        fams.append(_family("pt", A.points[:, None], A.point_area, A.faces, np.zeros(A.faces.shape[0]), X, dt, capacity, False))
        fams.append(_family("ee", A.edges, A.edge_area, None, A.edge_area, X, dt, capacity, True))
    elif len(surfaces) == 2:
        A, B = surfaces
        if np.intersect1d(A.points, B.points).size:
            raise CollisionError(f"bodies {A.name!r} and {B.name!r} share surface nodes; a contact pair needs two separate bodies (or self = true for one)")
        for P, Q in ((A, B), (B, A)):
            fams.append(_family("pt", P.points[:, None], P.point_area, Q.faces, np.zeros(Q.faces.shape[0]), X, dt, capacity, False))
        if method == "barrier":
            fams.append(_family("ee", A.edges, A.edge_area, B.edges, B.edge_area, X, dt, capacity, False))
    else:
        raise CollisionError(f"a contact names one body (self-contact) or two, got {len(surfaces)}")
    return ContactBody(tuple(fams), None, method, tuple(s.name for s in surfaces), int(X.shape[0]))


# -- the barrier and the pair energies -----------------------------------------------------
def barrier(s: jax.Array) -> jax.Array:
    """b(s) = −(s − 1)² ln s for 0 < s < 1, 0 for s ≥ 1, +∞ for s ≤ 0 (dimensionless; s =
    d²/d̂²).  C² at s = 1; the derivatives are finite wherever the value is."""
    active = (s > 0) & (s < 1)
    ss = jnp.where(active, s, 1.0)
    b = -((ss - 1.0) ** 2) * jnp.log(ss)
    return jnp.where(s <= 0, jnp.inf, jnp.where(active, b, 0.0))


def _template(dtype) -> jax.Array:
    """Four well-separated points standing in for an unused buffer row (finite derivatives)."""
    return jnp.asarray([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.3, 1.0]], dtype)


def _query(fam: PairFamily, x: jax.Array, x_end: jax.Array | None, d) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Primitive pairs (C, 2) int32 (−1 unused) of ``fam`` whose boxes come within ``d`` [m] at x
    — or anywhere on the linear motion x → x_end (swept boxes) —, their true count and ``bad``
    (a buffer overflowed or a position is not finite: the set is incomplete)."""
    xs = jax.lax.stop_gradient(x)
    xe = None if x_end is None else jax.lax.stop_gradient(x_end)
    ta = bvh.refit(fam.tree_a, xs, x_end=xe)
    tb = None if fam.tree_b is None else bvh.refit(fam.tree_b, xs, x_end=xe)
    cap = fam.capacity if x_end is None else fam.ccd_capacity
    c = bvh.query(ta, tb, d, capacity=cap, frontier=fam.frontier, exclude_shared=True)
    return c.pairs, c.count, c.overflow | ~c.finite


def _query_distance(body: ContactBody, params) -> jax.Array:
    return params["dhat"] if body.method == "barrier" else params["depth"]


def prepare(x: jax.Array, x_end: jax.Array, body: ContactBody, params) -> tuple:
    """The candidate pairs of every family for all configurations on the segment x → x_end
    (the swept boxes, within the activation distance d̂ — the penalty's depth): a cache for
    :func:`with_cache`, so that the energy, its derivatives and the step bound at any point of
    the segment (a Newton line search) use one broad-phase query.  Per family (pairs (C, 2)
    int32, bad bool); not differentiated."""
    out = []
    for fam in body.families:
        pairs, _, bad = _query(fam, x, x_end, _query_distance(body, params))
        out.append((pairs, bad))
    return tuple(out)


def with_cache(body: ContactBody, cache: tuple | None) -> ContactBody:
    """``body`` whose energy, Hessian and step bound use the pairs of :func:`prepare`."""
    return dataclasses.replace(body, cache=cache)


def _family_pairs(fam: PairFamily, k: int, body: ContactBody, x: jax.Array, params):
    """(conn (C, 4) node ids, −1 unused; weights (C,) [m²], 0 unused; bad) of family k at x:
    the cached pairs when the body has a cache, else a query at x."""
    if body.cache is not None:
        pairs, bad = body.cache[k]
    else:
        pairs, _, bad = _query(fam, x, None, _query_distance(body, params))
    valid = pairs[:, 0] >= 0
    ia = jnp.where(valid, pairs[:, 0], 0)
    ib = jnp.where(valid, pairs[:, 1], 0)
    conn = jnp.concatenate([fam.tree_a.primitives[ia], fam.primitives_b[ib]], axis=1)
    conn = jnp.where(valid[:, None], conn, -1)
    w = fam.weight_a[ia] if fam.kind == "pt" else 0.5 * (fam.weight_a[ia] + fam.weight_b[ib])
    w = jnp.where(valid, w, 0.0).astype(x.dtype)
    eps = jnp.where(valid, 1e-3 * fam.length2_a[ia] * fam.length2_b[ib], 1.0).astype(x.dtype) if fam.kind == "ee" else None
    return conn, w, eps, bad


def _gather(x: jax.Array, conn: jax.Array) -> jax.Array:
    """(C, 4, 3) pair coordinates, the template in unused rows."""
    valid = conn[:, :1] >= 0
    return jnp.where(valid[..., None], x[jnp.maximum(conn, 0)], _template(x.dtype))


def _ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    ok = den > 0
    return jnp.clip(jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0), 0.0, 1.0)


def _pt_closest(y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(r = p − q, β (3,)) for point y[0] and triangle y[1:4]: q = Σ β_k t_k its closest point,
    β the barycentric coordinates of the closest feature that :mod:`.distance` classifies (the
    type is piecewise constant; β a smooth function of y within it)."""
    p, t0, t1, t2 = y[0], y[1], y[2], y[3]
    typ = point_triangle_distance_type(*jax.lax.stop_gradient((p, t0, t1, t2)))
    one, zero = jnp.ones((), y.dtype), jnp.zeros((), y.dtype)

    def edge(a, b):
        e = b - a
        return _ratio(jnp.dot(p - a, e), jnp.dot(e, e))

    u01, u12, u20 = edge(t0, t1), edge(t1, t2), edge(t2, t0)
    ab, ac, ap = t1 - t0, t2 - t0, p - t0
    d00, d01, d11, d20, d21 = jnp.dot(ab, ab), jnp.dot(ab, ac), jnp.dot(ac, ac), jnp.dot(ap, ab), jnp.dot(ap, ac)
    den = d00 * d11 - d01 * d01
    ok = den > 0
    den = jnp.where(ok, den, 1.0)
    v = jnp.where(ok, (d11 * d20 - d01 * d21) / den, 0.0)
    w = jnp.where(ok, (d00 * d21 - d01 * d20) / den, 0.0)
    betas = jnp.stack(
        [
            jnp.stack([one, zero, zero]),
            jnp.stack([zero, one, zero]),
            jnp.stack([zero, zero, one]),
            jnp.stack([1 - u01, u01, zero]),
            jnp.stack([zero, 1 - u12, u12]),
            jnp.stack([u20, zero, 1 - u20]),
            jnp.stack([1 - v - w, v, w]),
        ]
    )
    beta = betas[typ]
    return p - (beta[0] * t0 + beta[1] * t1 + beta[2] * t2), beta


def _ee_closest(y: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(r = p_a − p_b, s, t) for edges y[0]y[1] and y[2]y[3]: p_a = a₀ + s(a₁ − a₀) and
    p_b = b₀ + t(b₁ − b₀) the closest points of the type :mod:`.distance` classifies."""
    a0, a1, b0, b1 = y[0], y[1], y[2], y[3]
    typ = edge_edge_distance_type(*jax.lax.stop_gradient((a0, a1, b0, b1)))
    u, v, w = a1 - a0, b1 - b0, a0 - b0
    a, b, c, d, e = jnp.dot(u, u), jnp.dot(u, v), jnp.dot(v, v), jnp.dot(u, w), jnp.dot(v, w)
    D = a * c - b * b
    one, zero = jnp.ones((), y.dtype), jnp.zeros((), y.dtype)
    s_ll, t_ll = _ratio(b * e - c * d, D), _ratio(a * e - b * d, D)
    proj_a = lambda q: _ratio(jnp.dot(q - a0, u), a)  # noqa: E731
    proj_b = lambda q: _ratio(jnp.dot(q - b0, v), c)  # noqa: E731
    st = jnp.stack(
        [
            jnp.stack([zero, zero]),
            jnp.stack([zero, one]),
            jnp.stack([one, zero]),
            jnp.stack([one, one]),
            jnp.stack([proj_a(b0), zero]),
            jnp.stack([proj_a(b1), one]),
            jnp.stack([zero, proj_b(a0)]),
            jnp.stack([one, proj_b(a1)]),
            jnp.stack([s_ll, t_ll]),
        ]
    )[typ]
    return (a0 + st[0] * u) - (b0 + st[1] * v), st[0], st[1]


@jax.custom_jvp
def _pt_d2(y: jax.Array) -> jax.Array:
    """Point–triangle squared distance [m²] of y (4, 3), equal to
    :func:`.distance.point_triangle_distance`, with the envelope-theorem derivative: ∂d²/∂p =
    2r, ∂d²/∂t_k = −2β_k r (β held fixed: the closest point is a minimiser).  The rule is itself
    differentiable (r and β are functions of y), so second derivatives are exact; its first
    derivative needs no derivative of the distance's case analysis.  Measured on 4,000 random
    pairs (float64, 2-core CPU): value, gradient and Hessian equal the kernel's by autodiff to
    5e-14; the gradient compiles in 0.44 s against 1.05 s and the Hessian runs in 0.6 ms against
    5.3 ms."""
    r, _ = _pt_closest(y)
    return jnp.dot(r, r)


@_pt_d2.defjvp
def _pt_d2_jvp(primals, tangents):
    (y,), (dy,) = primals, tangents
    r, beta = _pt_closest(y)
    rdot = dy[0] - (beta[0] * dy[1] + beta[1] * dy[2] + beta[2] * dy[3])
    return jnp.dot(r, r), 2.0 * jnp.dot(r, rdot)


@jax.custom_jvp
def _ee_d2(y: jax.Array) -> jax.Array:
    """Edge–edge squared distance [m²] of y (4, 3), equal to
    :func:`.distance.edge_edge_distance`, with the envelope-theorem derivative (as
    :func:`_pt_d2`): ∂/∂a₀ = 2(1 − s)r, ∂/∂a₁ = 2sr, ∂/∂b₀ = −2(1 − t)r, ∂/∂b₁ = −2tr."""
    r, _, _ = _ee_closest(y)
    return jnp.dot(r, r)


@_ee_d2.defjvp
def _ee_d2_jvp(primals, tangents):
    (y,), (dy,) = primals, tangents
    r, s, t = _ee_closest(y)
    rdot = (1 - s) * dy[0] + s * dy[1] - (1 - t) * dy[2] - t * dy[3]
    return jnp.dot(r, r), 2.0 * jnp.dot(r, rdot)


def _sq_distance(kind: str, y: jax.Array) -> jax.Array:
    """Squared distance [m²] of a pair y (4, 3): point–triangle or edge–edge."""
    return _pt_d2(y) if kind == "pt" else _ee_d2(y)


def _barrier_of_distance(d: jax.Array, w: jax.Array, kappa, dhat) -> jax.Array:
    """φ(d) = κ d̂ w b(d²/d̂²) [J] of one pair at distance d [m]."""
    return kappa * dhat * w * barrier((d / dhat) ** 2)


def _mollifier(y: jax.Array, eps: jax.Array) -> jax.Array:
    """IPC's edge–edge mollifier m = (2 − c/ε) c/ε for c < ε, else 1, with c = ‖a × b‖² of the two
    edge vectors and ε = 10⁻³ ‖a₀‖² ‖b₀‖² (their rest lengths): it takes the barrier of two
    nearly parallel edges smoothly to 0, where their distance stops being smooth (the
    point–triangle pairs carry such a contact)."""
    a, b = y[1] - y[0], y[3] - y[2]
    cr = jnp.cross(a, b)
    r = jnp.sum(cr * cr) / eps
    return jnp.where(r < 1.0, (2.0 - r) * r, 1.0)


def _barrier_pair(kind: str, y: jax.Array, w: jax.Array, kappa, dhat, eps=None) -> jax.Array:
    s = _sq_distance(kind, y) / dhat**2
    e = kappa * dhat * w * barrier(jnp.where(w > 0, s, 1.0))
    if kind == "ee":
        e = e * _mollifier(y, eps)
    return jnp.where(w > 0, e, 0.0)


def _plane_depth(y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Signed depth δ = n̂·(p − t₀) [m] of point y[0] below the plane of triangle y[1:4] and
    whether its projection falls inside the triangle."""
    p, a, b, c = y[0], y[1], y[2], y[3]
    n = jnp.cross(b - a, c - a)
    nn = jnp.sqrt(jnp.maximum(jnp.sum(n * n), 1e-300))
    delta = jnp.dot(n, p - a) / nn
    ab, ac, ap = b - a, c - a, p - a
    d00, d01, d11 = jnp.dot(ab, ab), jnp.dot(ab, ac), jnp.dot(ac, ac)
    d20, d21 = jnp.dot(ap, ab), jnp.dot(ap, ac)
    den = jnp.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    tol = 1e-9
    inside = (v >= -tol) & (w >= -tol) & (v + w <= 1 + tol)
    return delta, inside


def _penalty_pair(y: jax.Array, w: jax.Array, k) -> jax.Array:
    delta, _ = _plane_depth(y)
    return jnp.where(w > 0, 0.5 * k * w * jnp.minimum(delta, 0.0) ** 2, 0.0)


def _penalty_select(conn: jax.Array, w: jax.Array, Y: jax.Array, depth, n_nodes: int, closest_sign: bool = False) -> jax.Array:
    """Weights of the point–triangle pairs kept by the penalty: each point's shallowest exit
    face among the triangles it is behind (by less than ``depth``) and projects into.

    ``closest_sign`` (mesh tools): only points inside the other surface count, a point being
    inside when it is behind the plane of its closest candidate triangle (unsigned distance; of
    triangles equally close, the one it is most in front of decides, which is exact at convex
    edges).  Without it a point outside a box but beside a side face's plane — e.g. a node just
    below the bottom face of a punch, beside its side faces — counts as penetrating that face."""
    Ys = jax.lax.stop_gradient(Y)
    delta, inside = jax.vmap(_plane_depth)(Ys)
    active = (w > 0) & inside & (delta < 0) & (delta > -depth)
    if closest_sign:
        valid = w > 0
        pid0 = jnp.where(valid, conn[:, 0], n_nodes)
        d2 = jnp.where(valid, jax.vmap(_pt_d2)(Ys), jnp.inf)
        dmin = jax.ops.segment_min(d2, pid0, num_segments=n_nodes + 1)
        tie = valid & (d2 <= dmin[pid0] * (1 + 1e-9) + 1e-30)
        sign = jax.ops.segment_max(jnp.where(tie, delta, -jnp.inf), pid0, num_segments=n_nodes + 1)
        active = active & (sign[pid0] < 0)
    pid = jnp.where(active, conn[:, 0], n_nodes)  # inactive rows into a dummy segment
    key = jnp.where(active, delta, -jnp.inf)
    best = jax.ops.segment_max(key, pid, num_segments=n_nodes + 1)
    chosen = active & (key >= best[pid])
    idx = jnp.arange(conn.shape[0])
    first = jax.ops.segment_min(jnp.where(chosen, idx, conn.shape[0]), pid, num_segments=n_nodes + 1)
    return jnp.where(chosen & (idx == first[pid]), w, 0.0)


def _family_terms(fam: PairFamily, k: int, body: ContactBody, x: jax.Array, params):
    """(conn, Y, weights, bad) of family k at x, the penalty's selection applied."""
    conn, w, eps, bad = _family_pairs(fam, k, body, x, params)
    Y = _gather(x, conn)
    if body.method == "penalty":
        w = _penalty_select(conn, w, Y, params["depth"], body.n_nodes, body.closest_sign)
    return conn, Y, w, eps, bad


def _pair_fn(fam: PairFamily, body: ContactBody, params):
    """The energy [J] of one pair f(y (4, 3), w, eps)."""
    if body.method == "barrier":
        return lambda y, w, eps: _barrier_pair(fam.kind, y, w, params["kappa"], params["dhat"], eps)
    return lambda y, w, eps: _penalty_pair(y, w, params["stiffness"])


def pair_energies(x: jax.Array, body: ContactBody, params) -> tuple[tuple[jax.Array, jax.Array], ...]:
    """Per family (conn (C, 4), energies (C,) [J]) at x (zeros in unused rows; NaN everywhere
    when the family's candidate set is incomplete)."""
    out = []
    for k, fam in enumerate(body.families):
        conn, Y, w, eps, bad = _family_terms(fam, k, body, x, params)
        e = jax.vmap(_pair_fn(fam, body, params))(Y, w, eps if eps is not None else jnp.ones_like(w))
        # an incomplete set poisons the energy and, through Σx (whose derivative is 1 at every
        # node, unlike the pairs' selects), every component of its gradient
        poison = jnp.where(bad, jnp.nan, 0.0) * jnp.sum(x)
        out.append((conn, jnp.where(bad, jnp.nan, e) + poison / e.shape[0]))
    return tuple(out)


def energy(x: jax.Array, body: ContactBody, params) -> jax.Array:
    """Contact energy [J] at x (N, 3) [m] (module docstring); NaN when a candidate buffer
    overflowed or a position is not finite (never a silently incomplete sum).  ``params``:
    barrier {"kappa" [Pa], "dhat" [m]}, penalty {"stiffness" [Pa/m], "depth" [m]}."""
    total = jnp.zeros((), x.dtype)
    for _, e in pair_energies(x, body, params):
        total = total + jnp.sum(e)
    return total


def hessian_blocks(x: jax.Array, body: ContactBody, params, project: bool = True) -> tuple[jax.Array, jax.Array]:
    """Gauss–Newton pair Hessians (C, 12, 12) [N/m] over conn (C, 4) at x, every family stacked:
    the dynamic Hessian hook of the contact term.

    Barrier: φ″(d)₊ ∇d ∇dᵀ with ∇d = ∇(d²)/(2d); penalty: k w ∇δ ∇δᵀ.  These drop the
    curvature of the distance itself (f′(d) ∇²d: negative semidefinite for the repulsive
    barrier, whose f′ < 0), so they are PSD by construction (``project`` changes nothing) and
    need one gradient of d² per pair instead of its Hessian.  Newton
    on them is a Gauss–Newton method on the contact term (exact on the elastic terms); the
    implicit-function-theorem derivative uses the exact Hessian–vector product
    (:func:`tissuejax.solvers.newton.minimize`)."""
    x = jax.lax.stop_gradient(x)
    blocks, conns = [], []
    for k, fam in enumerate(body.families):
        conn, Y, w, eps, bad = _family_terms(fam, k, body, x, params)
        if body.method == "barrier":
            kappa, dhat = params["kappa"], params["dhat"]
            q, gq = jax.vmap(jax.value_and_grad(lambda y, fam=fam: _sq_distance(fam.kind, y)))(Y)
            d = jnp.sqrt(jnp.maximum(q, 1e-300))
            act = (w > 0) & (q < dhat**2) & (q > 0)
            dd = jnp.where(act, d, 0.5 * dhat)
            phi2 = jax.vmap(jax.grad(jax.grad(_barrier_of_distance)), in_axes=(0, 0, None, None))(dd, w, kappa, dhat)
            g = gq.reshape(-1, 12) / (2.0 * dd[:, None])
            c = jnp.where(act, jnp.maximum(phi2, 0.0), 0.0)
            if fam.kind == "ee":  # the mollifier held constant (Gauss–Newton)
                c = c * jax.vmap(_mollifier)(Y, eps)
        else:
            delta, g = jax.vmap(jax.value_and_grad(lambda y: _plane_depth(y)[0]))(Y)
            g = g.reshape(-1, 12)
            c = jnp.where((w > 0) & (delta < 0), params["stiffness"] * w, 0.0)
        H = c[:, None, None] * g[:, :, None] * g[:, None, :]
        blocks.append(jnp.where(bad, jnp.nan, H))
        conns.append(conn)
    return jnp.concatenate(blocks), jnp.concatenate(conns)


# -- step bound (continuous collision detection) --------------------------------------------
def _toi(kind: str, y: jax.Array, dy: jax.Array, max_iter: int = 100) -> jax.Array:
    """Conservative time of impact in [0, 1] of pairs (C, 4, 3) moving by dy (C, 4, 3): additive
    CCD (:mod:`.ccd`, the distance stays ≥ 0.2 of its start at the returned time), capped at
    ``max_iter`` sub-steps (a capped pair keeps its last safe time: a shorter step, never a
    crossing)."""
    f = ccd.point_triangle_ccd if kind == "pt" else ccd.edge_edge_ccd
    return f(y[:, 0], y[:, 1], y[:, 2], y[:, 3], dy[:, 0], dy[:, 1], dy[:, 2], dy[:, 3], max_iter=max_iter)


def max_step(x: jax.Array, dx: jax.Array, body: ContactBody, params) -> jax.Array:
    """The largest α ∈ [0, 1] such that no pair crosses on [x, x + α dx]: each candidate pair of
    the swept boxes (the body's cache when it has one — :func:`prepare` over x → x + dx —, else a
    swept query) at its conservative time of impact.  0 when the swept candidate set is
    incomplete (a buffer overflowed): never an unchecked step.  The penalty has no bound (1)."""
    if body.method != "barrier":
        return jnp.ones((), x.dtype)
    x = jax.lax.stop_gradient(x)
    dx = jax.lax.stop_gradient(dx)
    swept = body if body.cache is not None else with_cache(body, prepare(x, x + dx, body, params))
    alpha = jnp.ones((), x.dtype)
    for k, fam in enumerate(body.families):
        conn, _, _, bad = _family_pairs(fam, k, swept, x, params)
        valid = conn[:, 0] >= 0
        Y = _gather(x, conn)
        dY = jnp.where(valid[:, None, None], dx[jnp.maximum(conn, 0)], 0.0)
        t = jnp.where(valid, _toi(fam.kind, Y, dY), 1.0)
        alpha = jnp.where(bad, 0.0, jnp.minimum(alpha, jnp.min(t)))
    return alpha


# -- diagnostics ---------------------------------------------------------------------------
def min_distance(x: jax.Array, body: ContactBody, params) -> jax.Array:
    """Smallest unsigned distance [m] among the candidate pairs within the activation distance
    (+∞ when there is none; for the penalty, the query depth)."""
    d2 = jnp.asarray(jnp.inf, x.dtype)
    body = with_cache(body, None)
    for k, fam in enumerate(body.families):
        conn, w, _, _ = _family_pairs(fam, k, body, x, params)
        Y = _gather(x, conn)
        s = jax.vmap(lambda y, fam=fam: _sq_distance(fam.kind, y))(Y)
        d2 = jnp.minimum(d2, jnp.min(jnp.where(w > 0, s, jnp.inf)))
    return jnp.sqrt(d2)


def fill(x: jax.Array, body: ContactBody, params) -> tuple[jax.Array, jax.Array]:
    """(counts (families,), capacities (families,)) of the energy's candidate buffers at x."""
    counts = []
    for fam in body.families:
        _, n, _ = _query(fam, x, None, _query_distance(body, params))
        counts.append(n)
    return jnp.stack(counts), jnp.asarray([f.capacity for f in body.families])


def grow(body: ContactBody, counts: Sequence[int], *, headroom: float = 2.0) -> ContactBody:
    """``body`` with every family buffer that holds fewer than ``headroom`` × its count grown to
    the next power of two above that (a new static size: the solver recompiles), with a
    ``UserWarning`` naming the new capacities; ``body`` itself when nothing needs to grow."""
    fams, grown = [], []
    for fam, n in zip(body.families, counts):
        need = int(np.ceil(headroom * int(n)))
        if need > fam.capacity:
            cap = _pow2(need)
            if cap > bvh.MAX_BUFFER:
                raise CollisionError(f"contact {'/'.join(body.names)}: {int(n)} candidate pairs need a buffer above the largest ({bvh.MAX_BUFFER}); use a smaller dhat or coarser surfaces")
            grown.append(f"{fam.kind} {fam.capacity} → {cap}")
            fam = dataclasses.replace(fam, capacity=cap, ccd_capacity=2 * cap)
        fams.append(fam)
    if not grown:
        return body
    warnings.warn(f"contact {'/'.join(body.names)}: candidate buffers grown ({', '.join(grown)}); the solver recompiles", UserWarning, stacklevel=2)
    return dataclasses.replace(body, families=tuple(fams))


def contact_force(x: jax.Array, body: ContactBody, params, nodes: np.ndarray) -> jax.Array:
    """Total contact force (3,) [N] on the nodes ``nodes`` (one body's global ids): −Σ ∂E/∂x."""
    g = jax.grad(energy)(x, with_cache(body, None), params)
    return -jnp.sum(g[jnp.asarray(nodes)], axis=0)


def _segment_triangle(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Whether segments p0p1 cross triangles abc (vectorised Möller–Trumbore, closed)."""
    d = p1 - p0
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1) * np.linalg.norm(d, axis=1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0 - a
    u = np.einsum("ij,ij->i", s, h) * inv
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)


def intersections(x: np.ndarray, surfaces: Sequence[Surface]) -> np.ndarray:
    """Edge–triangle intersections (K, 3) (edge node, edge node, triangle index) between two surfaces (edges of each
    against triangles of the other), or within one surface (pairs sharing no vertex), at
    positions x (N, 3) [m] (host; exact segment–triangle tests on the BVH's overlapping boxes).
    Empty when the surfaces are apart: the test of "never interpenetrates"."""
    x = np.asarray(x, dtype=np.float64)
    out = []
    pairs = [(surfaces[0], surfaces[0])] if len(surfaces) == 1 else [(surfaces[0], surfaces[1]), (surfaces[1], surfaces[0])]
    for P, Q in pairs:
        te = bvh.build(P.edges, x, dtype=jnp.float64 if jax.config.jax_enable_x64 else None)
        tt = bvh.build(Q.faces, x, dtype=te.boxes.dtype)
        cand = bvh.find_candidates(te, jnp.asarray(x, te.boxes.dtype), 0.0, tt, exclude_shared=True).to_numpy()
        if cand.size == 0:
            continue
        e, f = P.edges[cand[:, 0]], Q.faces[cand[:, 1]]
        hit = _segment_triangle(x[e[:, 0]], x[e[:, 1]], x[f[:, 0]], x[f[:, 1]], x[f[:, 2]])
        out.append(np.stack([e[hit][:, 0], e[hit][:, 1], cand[hit, 1]], axis=1) if hit.any() else np.zeros((0, 3), np.int64))
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)
