r"""Axis-aligned bounding-box hierarchy (BVH) over the primitives of one or several meshes —
points, edges or triangles — refitted and queried inside ``jit`` with static shapes: the broad
phase of contact.

Tree (built once on the host, :func:`build`)
--------------------------------------------
A primitive is a row of vertex indices into the position array x (N, 3) [m]: (P, 1) points,
(P, 2) edges, (P, 3) triangles.  Several meshes are one tree over their stacked vertices
(:func:`stack_meshes`: global vertex ids, so primitives of different meshes share no vertex).

The tree is a **perfect binary tree** of depth D with 2^D leaves, each holding at most L
primitives (``leaf_size``), built by recursive median split: each node's primitives, sorted along
the longest extent of their rest centroids, go ⌈n/2⌉ to the left child and ⌊n/2⌋ to the right,
so leaves hold ⌊P/2^D⌋ or ⌈P/2^D⌉ primitives and D = ⌈log₂(P/L)⌉.  Nodes are numbered in heap
order (root 1, children of i are 2i and 2i + 1, level ℓ is [2^ℓ, 2^{ℓ+1}), leaves
[2^D, 2^{D+1})): the topology is implicit, the static arrays are the leaf slots ``slots``
(2^D, L) (primitive id, −1 for an empty slot) and their vertex ids.

Refit (:func:`refit`, inside ``jit``)
-------------------------------------
Slot boxes from the current positions, [min_v x_v − r, max_v x_v + r] over the primitive's
vertices (and over ``x_end`` too for a swept box, for continuous collision detection), an
empty slot [+∞, −∞]; leaf boxes the min/max over their slots; then level by level upwards, the
box of node i the min/max of nodes 2i and 2i + 1 — one reshape per level, D static steps.

Query (:func:`query`, inside ``jit``): what the broad phase promises
--------------------------------------------------------------------
Two primitives a, b are a **candidate pair** when their boxes are within ``d`` on every axis,

    lo_a,k − d ≤ hi_b,k   and   lo_b,k − d ≤ hi_a,k      for k = x, y, z,

(boxes as refitted, with their inflation r), and they pass the filters: with ``exclude_shared``
no two primitives sharing a vertex; in a self query (one tree against itself) each unordered
pair once, a ≠ b.  The candidate set is **exactly** the brute-force set of that test (internal
boxes are exact min/max of their children and rounding is monotone, so a parent pair never
fails where a descendant pair passes), and therefore a **superset of every pair at exact
Euclidean distance ≤ d** (a distance ≤ d implies a gap ≤ d on each axis).  Point–triangle
candidates are a point tree against a triangle tree; edge–edge the edge tree against itself;
triangle–triangle self contact the triangle tree against itself; two bodies, two trees.

Traversal: level-synchronous dual-tree descent.  The frontier is a fixed-capacity buffer of
node pairs (i, j) that pass the box test, starting with all pairs of two levels s_a, s_b
(2^{s_a + s_b} ≤ 4096); each step replaces every pair by its (up to) four child pairs, keeps
those that pass and compacts them (prefix sum + scatter) into the next frontier.  When both
sides are leaves, every pair of their slots is tested and the passing ones are compacted
into the output buffer ``pairs`` (capacity, 2) int32 (unused rows −1) with ``count``.  All
steps are a static Python loop over levels: no data-dependent loop at run time.

Capacity: ``count`` is the true number of candidate pairs and ``frontier_count`` the true
number of node pairs at each step; ``overflow`` is set when any exceeds its buffer.  Then the
result is incomplete and **must not be used** (:meth:`Candidates.to_numpy` refuses it):
:func:`find_candidates` (host side) grows each overflowed buffer to the next power of two above
its count, recompiles and warns naming the new sizes (a frontier step that overflowed
under-counts the steps after it; their counts are scaled by its shortfall, so one
recompilation usually suffices), never truncating silently.  Inside a jitted solver, pass the
sizes found on the host (:meth:`Candidates.fitted_sizes`) and check ``overflow`` (and
``finite``: a NaN position fails every box test, so the result flags it rather than miss
pairs silently; :func:`find_candidates` rejects non-finite positions up front).  The work of
a query follows its buffer sizes, not the true counts, so fitted sizes are also the fast ones.

Traversal choice, measured (``experiments/bench_collision.py``: box surface, point–triangle
queries from every vertex against every triangle, d = 0.1 × mean edge, float64, leaf size 4,
query with buffers fitted to the counts; 2-core CPU shared with another benchmark, load
2.2–3.6, so ±30 %):

    triangles   dual-tree frontier   stack per query   stack / frontier
          972        0.62 ms              0.95 ms            1.5
       10,092        7.5  ms             16.6  ms            2.2
       99,372      154    ms            222    ms            1.4

The stack traversal runs all query lanes in lock step until the longest one finishes, with a
gather and two scatters on every lane each iteration; the dual-tree frontier descends the
shared upper levels once for many queries and does work proportional to the node pairs that
survive each level.  It also serves every pairing (points, edges, triangles, self or two trees)
with one code path.  The cost that remains is the compaction of each level (prefix sums,
scatters and gathers at ~5–10 ns per element on XLA:CPU): see :func:`_compact`.

Everything works under ``jax.vmap`` over positions (a batch of configurations), tested.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CollisionError

__all__ = [
    "BVH",
    "Candidates",
    "build",
    "refit",
    "query",
    "query_points_stack",
    "find_candidates",
    "stack_meshes",
    "brute_force_pairs",
    "traversal_steps",
    "START_PAIRS",
    "MAX_BUFFER",
]

#: the traversal starts with all node pairs of two levels, at most this many
START_PAIRS = 4096


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class BVH:
    """A perfect binary AABB tree over P primitives (see the module docstring).

    Static topology (leaves): ``primitives`` (P, k) int32 vertex ids; ``slots`` (2^D, L) int32
    primitive id of each leaf slot, −1 for an empty slot; ``slot_vertices`` (2^D, L, k) int32
    their vertex ids (0 in an empty slot).  Boxes (leaves, current after :func:`refit`):
    ``boxes`` (2^{D+1}, 6) node boxes [lo_x, lo_y, lo_z, hi_x, hi_y, hi_z] [m] in heap order
    (row 0 unused); ``slot_boxes`` (2^D, L, 6) the primitive boxes per slot ([+∞, −∞] when
    empty).  Static metadata: ``depth`` D, ``leaf_size`` L, ``arity`` k, ``n_primitives`` P,
    ``n_vertices`` (rows of x it indexes: at least max id + 1).
    """

    primitives: jax.Array
    slots: jax.Array
    slot_vertices: jax.Array
    boxes: jax.Array
    slot_boxes: jax.Array
    depth: int = dataclasses.field(metadata=dict(static=True))
    leaf_size: int = dataclasses.field(metadata=dict(static=True))
    arity: int = dataclasses.field(metadata=dict(static=True))
    n_primitives: int = dataclasses.field(metadata=dict(static=True))
    n_vertices: int = dataclasses.field(metadata=dict(static=True))

    @property
    def n_leaves(self) -> int:
        return 1 << self.depth


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Candidates:
    """Candidate pairs of a query.

    ``pairs`` (capacity, 2) int32 primitive ids (a in the first tree, b in the second; a < b in
    a self query), rows ≥ ``count`` are −1; ``count`` int32 true number of pairs;
    ``frontier_count`` (steps,) int32 the true number of node pairs at each traversal step;
    ``overflow`` bool: a buffer was too small and the pairs are incomplete (then counts after
    the first overflowed step may be under-counts); ``finite`` bool: every box was finite (a
    NaN or infinite position fails every box test, so a False result is incomplete too).  ``capacity`` and ``frontier`` (static, a
    tuple per step) are the buffer sizes used.  Under ``vmap`` every array gains the batch axis.
    """

    pairs: jax.Array
    count: jax.Array
    frontier_count: jax.Array
    overflow: jax.Array
    finite: jax.Array
    capacity: int = dataclasses.field(metadata=dict(static=True))
    frontier: tuple[int, ...] = dataclasses.field(metadata=dict(static=True))

    def to_numpy(self) -> np.ndarray:
        """The valid pairs (count, 2) as a NumPy array (host; not under ``vmap``).  Raises
        :class:`CollisionError` on an overflowed or non-finite result rather than return an
        incomplete set."""
        if not bool(np.all(np.asarray(self.finite))):
            raise CollisionError("a tree's boxes are not finite (NaN or infinite positions): the candidate set is incomplete; check the positions before the collision query")
        if bool(np.any(np.asarray(self.overflow))):
            raise CollisionError(
                f"the candidate buffers overflowed ({int(np.max(self.count))} pairs for capacity {self.capacity}, "
                f"node pairs {np.max(np.asarray(self.frontier_count).reshape(-1, len(self.frontier)), axis=0).tolist()} "
                f"for frontier {list(self.frontier)}): the set is incomplete; use find_candidates (which grows them) "
                "or pass larger capacity / frontier"
            )
        return np.asarray(self.pairs)[: int(self.count)]

    def fitted_sizes(self) -> tuple[int, tuple[int, ...]]:
        """(capacity, frontier) fitted to this result (over a batch, its largest counts): the
        next power of two above each true count, to pass to :func:`query` for configurations
        like this one (less work than generous buffers: the traversal's cost follows them)."""
        fc = np.max(np.asarray(self.frontier_count).reshape(-1, len(self.frontier)), axis=0)
        return _next_pow2_above(int(np.max(self.count))), tuple(_next_pow2_above(int(c)) for c in fc)


# -- build (host) --------------------------------------------------------------------------
def stack_meshes(meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack surfaces ``[(nodes (N_i, 3) [m], triangles (F_i, 3)), ...]`` into one vertex array:
    returns (nodes (ΣN_i, 3), triangles (ΣF_i, 3) with global vertex ids, offsets (M + 1,): the
    vertices of mesh i are rows offsets[i]:offsets[i+1])."""
    offsets = np.concatenate([[0], np.cumsum([np.asarray(n).shape[0] for n, _ in meshes])]).astype(np.int64)
    nodes = np.concatenate([np.asarray(n, dtype=np.float64) for n, _ in meshes])
    tris = np.concatenate([np.asarray(t, dtype=np.int64) + o for (_, t), o in zip(meshes, offsets[:-1])])
    return nodes, tris, offsets


def _median_split_order(centroids: np.ndarray, depth: int) -> tuple[np.ndarray, np.ndarray]:
    """Primitive order and leaf starts (2^D + 1,) of the balanced median split."""
    P = centroids.shape[0]
    order = np.arange(P)
    starts = np.array([0, P])
    for _ in range(depth):
        sizes = np.diff(starts)
        seg = np.repeat(np.arange(sizes.size), sizes)
        c = centroids[order]
        nonempty = sizes > 0
        lo = np.full((sizes.size, 3), np.inf)
        hi = np.full((sizes.size, 3), -np.inf)
        idx = starts[:-1][nonempty]
        lo[nonempty] = np.minimum.reduceat(c, idx, axis=0)
        hi[nonempty] = np.maximum.reduceat(c, idx, axis=0)
        axis = np.argmax(np.where(nonempty[:, None], hi - lo, 0.0), axis=1)
        key = c[np.arange(P), axis[seg]]
        perm = np.lexsort((key, seg))
        order = order[perm]
        mid = starts[:-1] + (sizes + 1) // 2
        starts = np.stack([starts[:-1], mid], axis=1).reshape(-1)
        starts = np.concatenate([starts, [P]])
    return order, starts


def build(primitives: np.ndarray, rest_positions: np.ndarray, *, leaf_size: int = 4, dtype=None) -> BVH:
    """Build the tree over ``primitives`` (P, k) vertex ids (k = 1 points, 2 edges, 3 triangles)
    from the rest positions (N, 3) [m] (host, NumPy; the tree's boxes are refitted at them).

    ``leaf_size`` L: primitives per leaf (at most; default 4, measured fastest for surfaces).
    The tree is refitted with position arrays of the same N rows (a point tree over some of the
    vertices indexes the full array).
    ``dtype``: of the boxes (default: JAX's default float).  Raises :class:`CollisionError` for
    empty or malformed input, naming the fix.
    """
    prims = np.asarray(primitives)
    x = np.asarray(rest_positions, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise CollisionError(f"rest positions have shape {x.shape}; expected (N, 3) coordinates in metres")
    if prims.ndim == 1:
        prims = prims[:, None]
    if prims.ndim != 2 or prims.shape[1] not in (1, 2, 3):
        raise CollisionError(f"primitives have shape {prims.shape}; expected (P, 1) points, (P, 2) edges or (P, 3) triangles")
    if prims.shape[0] == 0:
        raise CollisionError("no primitives: a collision tree needs at least one point, edge or triangle")
    if not np.issubdtype(prims.dtype, np.integer):
        raise CollisionError(f"primitives must hold integer vertex ids, got dtype {prims.dtype}")
    n = x.shape[0]
    if prims.min() < 0 or prims.max() >= n:
        bad = int(np.nonzero(np.any((prims < 0) | (prims >= n), axis=1))[0][0])
        raise CollisionError(f"primitive {bad} has vertex ids {prims[bad].tolist()} outside 0..{n - 1}; check the index base (0-based) and, for several meshes, stack them with stack_meshes")
    if not np.all(np.isfinite(x[np.unique(prims)])):
        raise CollisionError("rest positions of the primitives' vertices are not all finite; fix the mesh")
    if int(leaf_size) < 1:
        raise CollisionError(f"leaf_size must be a positive integer, got {leaf_size}")
    P, k = prims.shape
    depth = max(0, int(np.ceil(np.log2(P / int(leaf_size))))) if P > leaf_size else 0
    order, starts = _median_split_order(x[prims].mean(axis=1), depth)
    sizes = np.diff(starts)
    L = int(sizes.max())
    nl = 1 << depth
    col = np.arange(P) - np.repeat(starts[:-1], sizes)
    slots = np.full((nl, L), -1, dtype=np.int64)
    slots[np.repeat(np.arange(nl), sizes), col] = order
    sv = np.where(slots[..., None] >= 0, prims[np.maximum(slots, 0)], 0)
    dt = jnp.zeros(0, dtype=dtype).dtype if dtype is not None else jnp.zeros(0).dtype
    tree = BVH(
        primitives=jnp.asarray(prims, jnp.int32),
        slots=jnp.asarray(slots, jnp.int32),
        slot_vertices=jnp.asarray(sv, jnp.int32),
        boxes=jnp.zeros((2 * nl, 6), dt),
        slot_boxes=jnp.zeros((nl, L, 6), dt),
        depth=depth,
        leaf_size=L,
        arity=k,
        n_primitives=P,
        n_vertices=n,
    )
    return _refit_jit(tree, jnp.asarray(x, dt))


# -- refit (jit) ---------------------------------------------------------------------------
def _check_positions(tree: BVH, x: jax.Array, what: str = "x") -> None:
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < tree.n_vertices:
        raise CollisionError(f"{what} has shape {tuple(x.shape)}; this tree indexes {tree.n_vertices} vertices: pass positions of shape ({tree.n_vertices}, 3) [m] (under vmap, the batch axis first)")


def refit(tree: BVH, x: jax.Array, inflate: float | jax.Array = 0.0, x_end: jax.Array | None = None) -> BVH:
    """The tree with its boxes recomputed from positions x (N, 3) [m] (jittable, static shapes).

    Slot box [min_v x_v − r, max_v x_v + r] over the primitive's vertices v (and over ``x_end``
    as well when given: the box swept by a linear motion x → x_end), r = ``inflate`` [m] ≥ 0;
    leaf boxes the min/max over their slots, then D levels upwards, node i the min/max of 2i and
    2i + 1.  Non-finite positions are not rejected here (inside ``jit`` nothing can raise); a
    NaN or infinite box propagates to the root, and :func:`query` reports it (``finite``).
    """
    x = jnp.asarray(x)
    _check_positions(tree, x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(tree.boxes.dtype)
    pts = x[tree.slot_vertices]  # (nl, L, k, 3)
    lo, hi = pts.min(axis=2), pts.max(axis=2)
    if x_end is not None:
        x_end = jnp.asarray(x_end, x.dtype)
        _check_positions(tree, x_end, "x_end")
        pe = x_end[tree.slot_vertices]
        lo, hi = jnp.minimum(lo, pe.min(axis=2)), jnp.maximum(hi, pe.max(axis=2))
    r = jnp.asarray(inflate, x.dtype)
    valid = (tree.slots >= 0)[..., None]
    lo = jnp.where(valid, lo - r, jnp.inf)
    hi = jnp.where(valid, hi + r, -jnp.inf)
    slot_boxes = jnp.concatenate([lo, hi], axis=-1)
    level = jnp.concatenate([lo.min(axis=1), hi.max(axis=1)], axis=-1)  # leaves (nl, 6)
    levels = [level]
    for _ in range(tree.depth):
        pair = level.reshape(-1, 2, 6)
        level = jnp.concatenate([pair[:, :, :3].min(axis=1), pair[:, :, 3:].max(axis=1)], axis=-1)
        levels.append(level)
    boxes = jnp.concatenate([jnp.zeros((1, 6), x.dtype)] + levels[::-1], axis=0)
    return dataclasses.replace(tree, boxes=boxes, slot_boxes=slot_boxes)


_refit_jit = jax.jit(refit)


# -- query (jit) ---------------------------------------------------------------------------
def _near(a: jax.Array, b: jax.Array, d: jax.Array) -> jax.Array:
    """Box test (..., 6) × (..., 6): gap ≤ d on every axis."""
    return jnp.all((a[..., :3] - d <= b[..., 3:]) & (b[..., :3] - d <= a[..., 3:]), axis=-1)


#: buffers above this many entries would make the float32 prefix sums of :func:`_prefix_sum` inexact
MAX_BUFFER = 1 << 24


def _prefix_sum(c: jax.Array, axis: int = 0) -> jax.Array:
    """Inclusive prefix sum of int32 counts along ``axis`` (0 of a 1-D array, or 1 of a 2-D one).

    Blocked: blocks of B ≤ 128 entries times the upper-triangular matrix of ones (a float32
    matmul, exact while the partial sums stay below 2²⁴ — every buffer here is at most
    :data:`MAX_BUFFER`), then a short ``cumsum`` of the block totals.  Measured on XLA:CPU
    (32768 int32): 0.23 ms and 0.05 s of compilation, against 0.37 ms for ``jnp.cumsum``
    and 0.12 ms but 0.6–0.9 s of compilation for ``lax.associative_scan`` (which made a deep
    query take 20 s to compile).
    """
    if axis == 1:
        K = c.shape[1]
        T = jnp.triu(jnp.ones((K, K), jnp.float32))
        return (c.astype(jnp.float32) @ T).astype(jnp.int32)
    n = c.shape[0]
    B = min(128, 1 << max(0, (n - 1).bit_length()))
    pad = (-n) % B
    r = jnp.pad(c, (0, pad)).reshape(-1, B).astype(jnp.float32)
    w = (r @ jnp.triu(jnp.ones((B, B), jnp.float32))).astype(jnp.int32)
    if w.shape[0] > 1:
        tot = w[:, -1]
        w = w + (jnp.cumsum(tot) - tot)[:, None]
    return w.reshape(-1)[:n]


def _compact(mask: jax.Array, cap: int, carry: Sequence[jax.Array] = ()) -> tuple[jax.Array, jax.Array, list[jax.Array], jax.Array]:
    """Where the set entries of ``mask`` (R, K) go in a packed (cap,) buffer, row-major order.

    Returns (col, filled, carried, count): output slot j holds entry (row_j, col[j]) for
    j < count (``filled``), ``carried`` the int32 arrays of ``carry`` (each (R,)) gathered at
    row_j, count the true number of set entries (may exceed cap).  Ranked in two levels, so
    nothing of size R × K is scattered: with end_r the prefix sum of the row counts, the row of
    slot j is #{r : end_r ≤ j} (a scatter-add of ones at end_r and a prefix sum), and its column
    the number of the row's set entries ranked before it (a scatter of all R × K entries to
    their ranks was measured 1.1–1.4× slower at K = 4 and 16).
    """
    R = mask.shape[0]
    m = mask.reshape(R, -1).astype(jnp.int32)
    K = m.shape[1]
    per = m.sum(axis=1)
    end = _prefix_sum(per)
    count = end[-1]
    hist = jnp.zeros((cap,), jnp.int32).at[end].add(1, mode="drop")
    row = jnp.minimum(_prefix_sum(hist), R - 1)
    j = jnp.arange(cap, dtype=jnp.int32)
    rank = j - (end - per)[row]
    col = jnp.sum(_prefix_sum(m[row], axis=1) <= rank[:, None], axis=1, dtype=jnp.int32) if K > 1 else jnp.zeros_like(j)
    return col, j < count, [c[row] for c in carry], count.astype(jnp.int32)


def _start_levels(da: int, db: int, same: bool) -> tuple[int, int]:
    """Levels (s_a, s_b) whose node pairs start the traversal: 2^{s_a + s_b} ≤ START_PAIRS."""
    budget = int(np.log2(START_PAIRS))
    if same:
        s = min(da, budget // 2)
        return s, s
    sa = min(da, budget // 2)
    sb = min(db, budget - sa)
    return min(da, budget - sb), sb


def _schedule(da: int, db: int, same: bool, stride: int) -> tuple[tuple[int, int], list[tuple[int, int]]]:
    """Start levels and the static descents [(levels down on a, levels down on b), ...]: both
    sides ``stride`` levels while both can, then the deeper side alone, one level a step."""
    la, lb = _start_levels(da, db, same)
    start, steps = (la, lb), []
    while la < da or lb < db:
        s = min(stride, da - la, db - lb)
        steps.append((s, s) if s >= 1 else (1, 0) if la < da else (0, 1))
        la, lb = la + steps[-1][0], lb + steps[-1][1]
    return start, steps


def traversal_steps(tree_a: BVH, tree_b: BVH | None = None, stride: int = 1) -> int:
    """Number of frontier buffers of a :func:`query` of these trees (the start pairs and one per
    descent): the length of a per-step ``frontier`` tuple."""
    tb = tree_a if tree_b is None else tree_b
    return 1 + len(_schedule(tree_a.depth, tb.depth, tree_b is None, stride)[1])


def _frontier_caps(frontier: int | Sequence[int], first: int, steps: list[tuple[int, int]]) -> tuple[int, ...]:
    n = 1 + len(steps)
    caps = (int(frontier),) * n if np.ndim(frontier) == 0 else tuple(int(f) for f in frontier)
    if len(caps) != n or min(caps) < 1 or max(caps) > MAX_BUFFER:
        raise CollisionError(f"frontier must be an int in 1..{MAX_BUFFER} or {n} such ints (one per traversal step), got {frontier}")
    out = [min(caps[0], first)]
    for c, (sa, sb) in zip(caps[1:], steps):  # a step never holds more than its parents could produce
        out.append(min(c, out[-1] << (sa + sb)))
    return tuple(out)


def query(tree_a: BVH, tree_b: BVH | None, d: float | jax.Array, *, capacity: int, frontier: int | Sequence[int], exclude_shared: bool = True, stride: int = 1) -> Candidates:
    """Candidate pairs of primitives of ``tree_a`` and ``tree_b`` (refitted trees; ``tree_b=None``:
    ``tree_a`` against itself, each unordered pair once) whose boxes are within ``d`` [m] on every
    axis (see the module docstring), with ``exclude_shared``: no pair sharing a vertex.

    ``capacity`` (output pairs) and ``frontier`` (node pairs kept per traversal step: one int for
    every step, or :func:`traversal_steps` ints) are static buffer sizes; the result says when
    they were too small (``overflow``): :func:`find_candidates` grows them.  ``stride``: levels
    descended per step on both sides (each frontier pair tests its 4^stride descendant pairs:
    fewer, larger steps; at 10k triangles stride 2 and 3 were measured 1.2× and 2.5× slower
    than 1).  Jittable (``capacity``, ``frontier``, ``exclude_shared``, ``stride``
    static) and vmappable.
    """
    same = tree_b is None
    tb = tree_a if same else tree_b
    dt = jnp.result_type(tree_a.boxes.dtype, tb.boxes.dtype)
    d = jnp.asarray(d, dt)
    capacity = int(capacity)
    if not 1 <= capacity <= MAX_BUFFER:
        raise CollisionError(f"capacity must be a buffer size in 1..{MAX_BUFFER}, got {capacity}")
    (la, lb), steps = _schedule(tree_a.depth, tb.depth, same, int(stride))
    caps = _frontier_caps(frontier, 1 << (la + lb), steps)
    na = jnp.arange(1 << la, dtype=jnp.int32)[:, None] + (1 << la)
    nb = jnp.arange(1 << lb, dtype=jnp.int32)[None, :] + (1 << lb)
    mask = _near(tree_a.boxes[na], tb.boxes[nb], d)
    if same:
        mask = mask & (na <= nb)
    flat = mask.reshape(-1)  # at most START_PAIRS entries: one plain prefix sum and scatter
    pos = jnp.cumsum(flat, dtype=jnp.int32) - 1
    n = pos[-1] + 1
    cols = jnp.zeros((caps[0],), jnp.int32).at[jnp.where(flat, pos, caps[0])].set(jnp.arange(flat.size, dtype=jnp.int32), mode="drop")
    filled = jnp.arange(caps[0]) < n
    fa, fb = (cols >> lb) + (1 << la), (cols & ((1 << lb) - 1)) + (1 << lb)
    counts = [n]
    for cap, (sa, sb) in zip(caps[1:], steps):
        fa, fb = jnp.where(filled, fa, 1), jnp.where(filled, fb, 1)  # dead slots: the roots, masked below
        # descendants sa levels below node i are the 2^sa consecutive heap nodes from i·2^sa
        A = tree_a.boxes.reshape(-1, 1 << sa, 6)[fa]  # (cap_prev, 2^sa, 6)
        B = tb.boxes.reshape(-1, 1 << sb, 6)[fb]
        mask = _near(A[:, :, None, :], B[:, None, :, :], d)  # column α 2^sb + β
        if same:
            mask = mask & ((fa < fb)[:, None, None] | jnp.triu(jnp.ones((1 << sa, 1 << sb), bool))[None])
        mask = mask & filled[:, None, None]
        col, filled, (pa, pb), n = _compact(mask, cap, [fa, fb])
        fa = (pa << sa) + (col >> sb)
        fb = (pb << sb) + (col & ((1 << sb) - 1))
        counts.append(n)
    # leaf pairs -> slot pairs (p, q), column p Lb + q
    ga = jnp.where(filled, fa - tree_a.n_leaves, 0)
    gb = jnp.where(filled, fb - tb.n_leaves, 0)
    La, Lb = tree_a.leaf_size, tb.leaf_size
    mask = _near(tree_a.slot_boxes[ga][:, :, None, :], tb.slot_boxes[gb][:, None, :, :], d) & filled[:, None, None]
    if same:
        upper = jnp.arange(La)[:, None] < jnp.arange(La)[None, :]
        mask = mask & ((ga != gb)[:, None, None] | upper[None])
    if exclude_shared:
        va, vb = tree_a.slot_vertices[ga], tb.slot_vertices[gb]  # (cap, La, ka), (cap, Lb, kb)
        for i in range(tree_a.arity):
            for j in range(tb.arity):
                mask = mask & (va[:, :, None, i] != vb[:, None, :, j])
    col, filled, (ra, rb), count = _compact(mask, capacity, [ga, gb])
    pa = jnp.where(filled, tree_a.slots[ra, col // Lb], -1)
    pb = jnp.where(filled, tb.slots[rb, col % Lb], -1)
    if same:
        pa, pb = jnp.minimum(pa, pb), jnp.maximum(pa, pb)
    qa, qb = pa, pb
    counts = jnp.stack(counts)
    overflow = (count > capacity) | jnp.any(counts > jnp.asarray(caps))
    finite = jnp.all(jnp.isfinite(tree_a.boxes[1])) & jnp.all(jnp.isfinite(tb.boxes[1]))  # the roots: NaN propagates up
    return Candidates(pairs=jnp.stack([qa, qb], axis=1), count=count, frontier_count=counts, overflow=overflow, finite=finite, capacity=capacity, frontier=caps)


def query_points_stack(points: jax.Array, tree: BVH, d: float | jax.Array, *, capacity: int, per_query: int, point_ids: jax.Array | None = None, exclude_shared: bool = True) -> Candidates:
    """The alternative traversal, kept for the measured comparison (module docstring: 1.4–2.2×
    slower than :func:`query` for point–triangle queries): each query point (Q, 3) [m]
    descends ``tree`` with its own fixed-size stack in one ``lax.while_loop`` (all queries in
    lock step, as ``vmap`` of a per-query loop runs), writing up to ``per_query`` hits into its
    row, then the rows are compacted into (capacity, 2) pairs (query index, primitive).
    ``point_ids`` (Q,) the vertex id of each point, for ``exclude_shared``.  ``frontier`` of the
    result is ``(per_query,)``; ``frontier_count`` (1,) the largest number of hits of one point.
    """
    points = jnp.asarray(points)
    Q = points.shape[0]
    d = jnp.asarray(d, tree.boxes.dtype)
    S = tree.depth + 2  # depth-first with the far child pushed: at most one pending node per level
    pbox = jnp.concatenate([points, points], axis=-1)
    ids = jnp.full((Q,), -1, jnp.int32) if point_ids is None else jnp.asarray(point_ids, jnp.int32)
    q = jnp.arange(Q)

    def cond(state):
        return jnp.any(state[1] > 0)

    def body(state):
        stack, sp, out, nout = state
        active = sp > 0
        node = stack[q, jnp.maximum(sp - 1, 0)]
        sp = jnp.where(active, sp - 1, sp)
        leaf = node >= tree.n_leaves
        # internal node: test the children, push those that pass
        c0, c1 = 2 * node, 2 * node + 1
        ok0 = active & ~leaf & _near(pbox, tree.boxes[jnp.minimum(c0, 2 * tree.n_leaves - 1)], d)
        ok1 = active & ~leaf & _near(pbox, tree.boxes[jnp.minimum(c1, 2 * tree.n_leaves - 1)], d)
        stack = stack.at[q, jnp.where(ok1, sp, S)].set(c1, mode="drop")
        sp = sp + ok1
        stack = stack.at[q, jnp.where(ok0, sp, S)].set(c0, mode="drop")
        sp = sp + ok0
        # leaf: test its slots, append the hits
        g = jnp.where(leaf & active, node - tree.n_leaves, 0)
        hit = (leaf & active)[:, None] & _near(pbox[:, None, :], tree.slot_boxes[g], d)
        if exclude_shared:
            hit = hit & ~jnp.any(tree.slot_vertices[g] == ids[:, None, None], axis=-1)
        rank = jnp.cumsum(hit, axis=1, dtype=jnp.int32) - 1
        col = jnp.where(hit, nout[:, None] + rank, per_query)
        out = out.at[q[:, None], col].set(tree.slots[g], mode="drop")
        nout = nout + hit.sum(axis=1, dtype=jnp.int32)
        return stack, sp, out, nout

    stack = jnp.zeros((Q, S), jnp.int32).at[:, 0].set(1)
    state = (stack, jnp.ones((Q,), jnp.int32), jnp.full((Q, per_query), -1, jnp.int32), jnp.zeros((Q,), jnp.int32))
    _, _, out, nout = jax.lax.while_loop(cond, body, state)
    keep = jnp.arange(per_query)[None, :] < nout[:, None]
    col, filled, (row,), count = _compact(keep, capacity, [jnp.arange(Q, dtype=jnp.int32)])
    qa = jnp.where(filled, row, -1)
    qb = jnp.where(filled, out[row, col], -1)
    peak = nout.max().astype(jnp.int32)
    return Candidates(
        pairs=jnp.stack([qa, qb], axis=1),
        count=count,
        frontier_count=peak[None],
        finite=jnp.all(jnp.isfinite(points)) & jnp.all(jnp.isfinite(tree.boxes[1])),
        overflow=(count > capacity) | (peak > per_query),
        capacity=int(capacity),
        frontier=(int(per_query),),
    )


# -- host wrapper ----------------------------------------------------------------------------
def _next_pow2_above(n: int) -> int:
    return 1 << int(n).bit_length()


@functools.partial(jax.jit, static_argnames=("capacity", "frontier", "exclude_shared", "batched", "self_query", "stride"))
def _refit_query(tree_a, tree_b, x, d, inflate, x_end, *, capacity, frontier, exclude_shared, batched, self_query, stride):
    def one(xi, xe):
        ta = refit(tree_a, xi, inflate, x_end=xe)
        tb = None if self_query else refit(tree_b, xi, inflate, x_end=xe)
        return query(ta, tb, d, capacity=capacity, frontier=frontier, exclude_shared=exclude_shared, stride=stride)

    return jax.vmap(one)(x, x_end) if batched else one(x, x_end)


def find_candidates(
    tree_a: BVH,
    x: jax.Array,
    d: float,
    tree_b: BVH | None = None,
    *,
    inflate: float = 0.0,
    x_end: jax.Array | None = None,
    capacity: int | None = None,
    frontier: int | Sequence[int] | None = None,
    exclude_shared: bool = True,
    stride: int = 1,
    max_capacity: int = MAX_BUFFER,
) -> Candidates:
    """Host-side broad phase: refit ``tree_a`` (and ``tree_b``; None = self query) at positions
    x (N, 3) [m] — or a batch (B, N, 3), vmapped — inflating every box by ``inflate`` [m], and
    :func:`query` within ``d`` [m], growing the buffers until nothing overflows.  ``x_end``
    (same shape as x): the boxes swept by x → x_end (:func:`refit`; the candidates of a step,
    for continuous collision detection).

    Each growth sets an overflowed buffer to the next power of two above its true count (the
    largest over a batch), recompiles and warns (``UserWarning`` naming the new ``capacity`` and
    ``frontier``: pass them next time, or the smaller :meth:`Candidates.fitted_sizes`).  A
    frontier step that kept u of its p node pairs under-counts the steps after it by about p/u,
    so their counts (and the pair count) are scaled by that factor before sizing: usually one
    recompilation, another round when the estimate falls short.  The returned
    :class:`Candidates` never overflowed.  Defaults: capacity the next
    power of two above 8 × primitives, frontier above 16 × leaves of the larger tree per step.
    Raises :class:`CollisionError` for a negative or non-finite ``d``, non-finite positions, or
    a buffer above ``max_capacity``.
    """
    d = float(d)
    if not np.isfinite(d) or d < 0:
        raise CollisionError(f"query distance d = {d} must be finite and ≥ 0 [m]")
    x = jnp.asarray(x)
    if not bool(jnp.all(jnp.isfinite(x))):
        bad = np.argwhere(~np.isfinite(np.asarray(x)))[0].tolist()
        raise CollisionError(f"positions are not all finite (first at index {bad}); a NaN box would silently miss contacts: fix the state before the collision query")
    if x_end is not None:
        x_end = jnp.asarray(x_end, x.dtype)
        if x_end.shape != x.shape:
            raise CollisionError(f"x_end has shape {tuple(x_end.shape)}, x {tuple(x.shape)}: the end positions of the sweep must match the start positions")
        if not bool(jnp.all(jnp.isfinite(x_end))):
            raise CollisionError("end positions x_end are not all finite; a NaN box would silently miss contacts: check the step")
    batched = x.ndim == 3
    tb = tree_a if tree_b is None else tree_b
    steps = traversal_steps(tree_a, tree_b, stride)
    cap = int(capacity) if capacity else _next_pow2_above(8 * max(tree_a.n_primitives, tb.n_primitives) - 1)
    if frontier is None:
        frontier = _next_pow2_above(16 * max(tree_a.n_leaves, tb.n_leaves) - 1)
    fr = (int(frontier),) * steps if np.ndim(frontier) == 0 else tuple(int(f) for f in frontier)
    while True:
        res = _refit_query(tree_a, tree_b, x, d, inflate, x_end, capacity=cap, frontier=fr, exclude_shared=exclude_shared, batched=batched, self_query=tree_b is None, stride=stride)
        if not bool(np.all(np.asarray(res.finite))):
            raise CollisionError("a tree's boxes are not finite although the positions are: is inflate finite?")
        if not bool(np.any(np.asarray(res.overflow))):
            return res
        count = int(np.max(res.count))
        peaks = np.max(np.asarray(res.frontier_count).reshape(-1, steps), axis=0)
        used = res.frontier
        # a step that kept u of its p node pairs under-counts every later step by about p / u:
        # scale the later counts by that factor, so that one recompilation usually suffices
        rho, new_fr = 1.0, []
        for p, u, f in zip(peaks, used, fr):
            est = int(np.ceil(p * rho))
            new_fr.append(_next_pow2_above(est) if est > u else f)
            if p > u:
                rho *= p / u
        new_fr = tuple(new_fr)
        est = int(np.ceil(count * rho))
        new_cap = _next_pow2_above(est) if est > cap else cap
        if max((new_cap,) + new_fr) > max_capacity:
            raise CollisionError(
                f"the broad phase needs more than max_capacity = {max_capacity} entries ({count} candidate "
                f"pairs, up to {int(peaks.max())} node pairs within d = {d} m): is d much larger than the "
                "mesh spacing?"
            )
        warnings.warn(
            f"collision candidate buffers too small ({count} pairs for capacity {cap}; node pairs per step "
            f"{peaks.tolist()} for {list(used)}); recompiling with capacity={new_cap}, frontier={new_fr} (pass "
            "these to avoid the recompilation)",
            stacklevel=2,
        )
        cap, fr = new_cap, new_fr


def brute_force_pairs(tree_a: BVH, tree_b: BVH | None, d: float, *, exclude_shared: bool = True) -> np.ndarray:
    """Reference (host, NumPy, O(P_a P_b) memory): every pair passing the same box test and
    filters as :func:`query`, from the refitted slot boxes; sorted (M, 2) int64."""

    def prim_boxes(t):
        sl = np.asarray(t.slots).reshape(-1)
        bx = np.asarray(t.slot_boxes).reshape(-1, 6)
        out = np.empty((t.n_primitives, 6), bx.dtype)
        out[sl[sl >= 0]] = bx[sl >= 0]
        return out

    tb = tree_a if tree_b is None else tree_b
    A, B = prim_boxes(tree_a), prim_boxes(tb)
    dd = np.asarray(d, A.dtype)
    ok = np.all((A[:, None, :3] - dd <= B[None, :, 3:]) & (B[None, :, :3] - dd <= A[:, None, 3:]), axis=-1)
    if tree_b is None:
        ok &= np.triu(np.ones_like(ok), 1)
    if exclude_shared:
        va, vb = np.asarray(tree_a.primitives), np.asarray(tb.primitives)
        for i in range(va.shape[1]):
            for j in range(vb.shape[1]):
                ok &= va[:, None, i] != vb[None, :, j]
    return np.argwhere(ok)
