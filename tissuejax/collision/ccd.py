r"""Continuous collision detection (CCD): the largest fraction of a linear step that two
primitives — a point and a triangle, or two edges — can travel without touching, the
step bound of an IPC line search (no step ever crosses a surface).

Additive CCD (ACCD; Li, Kaufman, Jiang, *Codimensional Incremental Potential Contact*, SIGGRAPH
2021, and ``ipc::AdditiveCCD`` of the IPC Toolkit, which this reproduces step for step)
------------------------------------------------------------------------------------------------
The vertices move linearly, x_i(t) = x_i + t Δx_i for t ∈ [0, 1] (positions x_i [m] at t = 0,
displacements Δx_i [m] over the step).  The distance between the primitives is invariant under a
common translation, so the mean displacement is subtracted, Δx̃_i = Δx_i − mean_j Δx_j, and
the relative motion of the two sides is bounded by

    l_p = max_{i ∈ side a} ‖Δx̃_i‖ + max_{j ∈ side b} ‖Δx̃_j‖   [m per unit t]

(point–triangle: ‖Δp̃‖ + max_k ‖Δt̃_k‖; edge–edge: max ‖Δã_k‖ + max ‖Δb̃_k‖): every closest-point
pair moves apart or together at most at rate l_p, so the distance d(t) is l_p-Lipschitz in t.
With the minimum separation ξ = ``min_distance`` [m] (0: contact itself) and the rescaling
s = ``conservative_rescaling`` ∈ (0, 1], starting from t = 0:

    gap   = (1 − s)(d(0) − ξ)                               (evaluated as (d² − ξ²)/(d + ξ))
    repeat:  t_l = s (d(t) − ξ) / l_p                       (a step that cannot close d − ξ)
             if t > 0 and d(t + t_l) − ξ < gap: impact, toi = t
             t ← t + t_l;  if t > tmax: no impact (toi = tmax)

Over each accepted sub-step the distance drops by at most l_p t_l = s (d − ξ) < d − ξ, so on
all of [0, toi] the distance stays above ξ (in exact arithmetic): at the accepted times
(toi included) d − ξ ≥ gap = (1 − s)(d(0) − ξ), in between d − ξ ≥ (1 − s)²(d(0) − ξ).  The
step stops at about a fraction (1 − s) of the initial gap.  With s = 0.8
(the default here, Tight Inclusion's; ipctk's ACCD defaults to 0.9) and a head-on approach the
result is 0.8 of the true time of impact; when the distance falls more slowly than l_p t the
sub-steps shrink and the answer approaches the time at which d − ξ reaches the gap.  Measured
against the exact time of impact t* (``ipctk.TightInclusionCCD``, rescaling 1) over random
impacting motions, s = 0.8: toi / t* min 0.39–0.41, median 0.67–0.74 (point–triangle,
edge–edge; ``tests/test_collision_ccd.py``).

"Impact" means the distance falls below the gap, not necessarily contact: two primitives
whose distance shrinks from d(0) to below (1 − s) d(0) get toi < tmax although they never
touch (ipctk's ACCD alike).  That only shortens the step, never misses a contact.

Special cases, as ipctk: d(0) ≤ ξ (touching or already intersecting) → toi = 0, impact;
l_p = 0 (a rigid translation, or no motion) → no impact, toi = tmax.  Guard added here: a
sub-step that ends at d ≤ ξ (possible only by rounding) is rejected even on the first
iteration (ipctk accepts the first one unconditionally), so the returned toi never lands on a
contact.  The distance is evaluated at the actual positions x + t Δx (not at the
mean-subtracted ones, ipctk's choice; the same in exact arithmetic).

Like ipctk's ACCD this is not provably conservative in floating point (a gap below the rounding
of the distance, ~ε · ‖x‖ with ε the machine epsilon, can be missed): in float32 keep the
initial gaps well above 1e-7 × the coordinates' magnitude (1e-4 relative is comfortable) or
work in float64.  Tight Inclusion CCD (ipctk's default) is provably conservative and ~100×
slower; ACCD is what runs vectorised here.

Vectorisation and cost
----------------------
Every function takes arrays of shape (..., 3) that broadcast against each other and treats all
leading entries as independent pairs, in one ``jax.lax.while_loop`` that iterates until every
pair is finished or ``max_iter`` iterations: the cost is (number of pairs) × (iterations of the
slowest pair).  Pairs that reach ``max_iter`` return their current t — still conservative,
only short — and are counted (``return_info=True``).  The slow case is a small gap d − ξ
with large motion that does not close it (sliding along a surface): about l_p / (s (d − ξ))
iterations to cover the step.  Jittable and vmappable, float32 or float64 (the result has the
inputs' floating dtype).

Gradients: the time of impact is a step-size bound, not a differentiable quantity.  Inputs are
wrapped in ``jax.lax.stop_gradient``: derivatives through the toi are zero, by design.

Mesh level
----------
:func:`max_step` — the step fraction α ∈ [0, 1] for node positions x (N, 3) [m] and a step
Δx (N, 3) [m]: the minimum toi over padded candidate pair buffers (point–triangle and
edge–edge, −1 rows ignored; the rows :func:`~tissuejax.collision.bvh.query` writes).
:func:`step_bound` — the same with the broad phase inside ``jit``: refit the trees with the swept
boxes of x → x + Δx, query within ξ into fixed-capacity buffers, then :func:`max_step`;
``overflow`` is reported and α is then 0 (a safe but useless step: regrow the buffers).
Pairs outside the candidate set never touch during the step (their swept boxes are apart),
so ignoring them is exact for contact; their ACCD toi may still be < 1 (the "impact" above),
so the α over the candidates can exceed the α over all pairs — both are safe.
:func:`find_step_bound` — host side: on overflow grows the buffers through
:func:`~tissuejax.collision.bvh.find_candidates` (warning, recompiling), never truncating.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CollisionError
from . import bvh
from .distance import edge_edge_distance, point_triangle_distance

__all__ = [
    "DEFAULT_RESCALING",
    "DEFAULT_MAX_ITER",
    "CCDInfo",
    "StepBound",
    "additive_ccd",
    "point_triangle_ccd",
    "edge_edge_ccd",
    "max_step",
    "max_step_jit",
    "step_bound",
    "step_bound_jit",
    "find_step_bound",
]

#: the default conservative rescaling s (Tight Inclusion's default; ipctk's ACCD uses 0.9)
DEFAULT_RESCALING = 0.8
#: the default iteration cap of the vectorised loop
DEFAULT_MAX_ITER = 1000


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CCDInfo:
    """Per-pair diagnostics of a CCD call (arrays of the pairs' shape): ``impact`` bool — the
    distance would fall below the gap within [0, tmax] (toi < tmax or a touch at t = 0);
    ``iterations`` int32 — ACCD iterations the pair used; ``capped`` bool — the pair reached
    ``max_iter`` (its toi is conservative but may be short of ACCD's answer)."""

    impact: jax.Array
    iterations: jax.Array
    capped: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepBound:
    """Result of :func:`max_step` / :func:`step_bound`.

    ``alpha`` scalar: the step fraction in [0, tmax] (the minimum toi over the valid pairs;
    tmax when none impacts); ``toi_pt`` (C_pt,) and ``toi_ee`` (C_ee,) per-pair tois (tmax on
    padding rows); ``n_capped`` int32: valid pairs that reached ``max_iter`` (their toi is
    short but safe); ``iterations`` int32: iterations of the slowest pair; ``count_pt`` /
    ``count_ee`` int32: candidate pairs (valid rows); ``overflow`` bool: a candidate buffer was
    too small (the pair set is incomplete; alpha is then 0 — never use it, regrow the buffers);
    ``finite`` bool: positions and step were finite (else alpha is 0 too).
    """

    alpha: jax.Array
    toi_pt: jax.Array
    toi_ee: jax.Array
    n_capped: jax.Array
    iterations: jax.Array
    count_pt: jax.Array
    count_ee: jax.Array
    overflow: jax.Array
    finite: jax.Array


# -- the ACCD kernel -------------------------------------------------------------------------
def additive_ccd(
    distance_sq: Callable[..., jax.Array],
    points: Sequence[jax.Array],
    displacements: Sequence[jax.Array],
    sides: tuple[int, ...],
    *,
    min_distance: float | jax.Array = 0.0,
    tmax: float | jax.Array = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
    return_info: bool = False,
):
    """Generic vectorised ACCD (see the module docstring) for ``distance_sq(*points) -> d²``
    [m²] over k points (..., 3) [m] moving by ``displacements`` (..., 3) [m]; ``sides`` the
    number of points on side a (the rest is side b): l_p = max over a + max over b of the
    mean-subtracted displacement norms.  Returns toi (...) in [0, tmax], or (toi, CCDInfo)
    with ``return_info``."""
    s = float(conservative_rescaling)
    if not 0.0 < s <= 1.0:
        raise CollisionError(f"conservative_rescaling must be in (0, 1], got {conservative_rescaling}")
    if isinstance(max_iter, (int, np.integer)) and int(max_iter) < 1:
        raise CollisionError(f"max_iter must be a positive integer, got {max_iter}")
    max_iter = jnp.asarray(max_iter, jnp.int32)  # may be traced: no recompilation per cap
    arrs = [jnp.asarray(a) for a in (*points, *displacements)]
    dt = jnp.result_type(*arrs)
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.zeros(0).dtype
    arrs = jnp.broadcast_arrays(*[jax.lax.stop_gradient(a.astype(dt)) for a in arrs])
    if arrs[0].shape[-1:] != (3,):
        raise CollisionError(f"CCD points must have shape (..., 3) [m], got {arrs[0].shape}")
    k = len(points)
    x0, dx = arrs[:k], arrs[k:]
    shape = x0[0].shape[:-1]
    xi = jax.lax.stop_gradient(jnp.asarray(min_distance, dt))
    tmax = jax.lax.stop_gradient(jnp.asarray(tmax, dt))

    mean = sum(dx) / k
    norms = [jnp.linalg.norm(v - mean, axis=-1) for v in dx]
    lp = functools.reduce(jnp.maximum, norms[: sides[0]]) + functools.reduce(jnp.maximum, norms[sides[0] :])
    moving = lp > 0
    lp_safe = jnp.where(moving, lp, 1)

    def gap_of(d2):  # d − ξ, as (d² − ξ²)/(d + ξ) (exact when d is close to ξ)
        d2 = jnp.maximum(d2, 0)
        return (d2 - xi * xi) / jnp.maximum(jnp.sqrt(d2) + xi, jnp.finfo(dt).tiny)

    # The first iteration evaluates d(0) (one copy of the distance code in the program: the
    # loop body's), the next ones the sub-steps.  State: t accepted, g = d(t) − ξ, the gap,
    # started, done, impact, touching, iterations per pair, loop count.
    zero = jnp.zeros(shape, dt)
    false = jnp.zeros(shape, bool)
    state = (zero, zero, zero, jnp.bool_(False), false, false, false, jnp.zeros(shape, jnp.int32), jnp.int32(0))

    def cond(st):
        return ~st[3] | (jnp.any(~st[4]) & (st[8] < max_iter))

    def body(st):
        t, g, gap, started, done, impact, touching, it, n = st
        tl = jnp.where(started, s * g / lp_safe, 0)
        tn = t + tl
        gn = gap_of(distance_sq(*[p + tn[..., None] * v for p, v in zip(x0, dx)]))
        # first pass: d(0); d(0) ≤ ξ (NaN counts as touching: safe) is an impact at 0
        first_touch = ~(gn > 0)
        g0 = jnp.where(started, g, gn)
        gap = jnp.where(started, gap, (1 - s) * gn)
        touching = jnp.where(started, touching, first_touch)
        done = jnp.where(started, done, first_touch | ~moving)
        impact = jnp.where(started, impact, first_touch)
        # sub-steps: reject one that ends below the gap (after the first) or at contact
        hit = ((t > 0) & (gn < gap)) | ~(gn > 0)
        active = started & ~done
        accept = active & ~hit
        t = jnp.where(accept, tn, t)
        g = jnp.where(accept, gn, g0)
        past = accept & (t > tmax)
        impact = impact | (active & hit)
        done = done | (active & hit) | past
        return t, g, gap, jnp.bool_(True), done, impact, touching, it + active.astype(jnp.int32), n + started.astype(jnp.int32)

    t, _, _, _, done, impact, touching, it, _ = jax.lax.while_loop(cond, body, state)
    capped = ~done
    impact = impact | capped  # a capped pair stops where it is: a conservative impact time
    toi = jnp.where(impact, jnp.minimum(t, tmax), tmax)
    toi = jnp.where(touching, zero, toi)
    if return_info:
        return toi, CCDInfo(impact=impact, iterations=it, capped=capped)
    return toi


def point_triangle_ccd(
    p: jax.Array,
    t0: jax.Array,
    t1: jax.Array,
    t2: jax.Array,
    dp: jax.Array,
    dt0: jax.Array,
    dt1: jax.Array,
    dt2: jax.Array,
    *,
    min_distance: float | jax.Array = 0.0,
    tmax: float | jax.Array = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
    return_info: bool = False,
):
    """Conservative time of impact t ∈ [0, tmax] of point p and triangle t₀t₁t₂ (..., 3) [m]
    moving linearly by dp, dt₀, dt₁, dt₂ (..., 3) [m] over t ∈ [0, 1]: on [0, t] the distance
    stays above ``min_distance`` ξ [m]; tmax when no impact within [0, tmax]; 0 when the
    distance is already ≤ ξ.  Additive CCD, l_p = ‖Δp̃‖ + max_k ‖Δt̃_k‖ (module docstring).
    ``conservative_rescaling`` s ∈ (0, 1] static, ``max_iter`` an int (may be traced); ``return_info``: also a
    :class:`CCDInfo`.  Not differentiated (stop_gradient)."""
    return additive_ccd(
        point_triangle_distance,
        (p, t0, t1, t2),
        (dp, dt0, dt1, dt2),
        (1, 3),
        min_distance=min_distance,
        tmax=tmax,
        conservative_rescaling=conservative_rescaling,
        max_iter=max_iter,
        return_info=return_info,
    )


def edge_edge_ccd(
    ea0: jax.Array,
    ea1: jax.Array,
    eb0: jax.Array,
    eb1: jax.Array,
    dea0: jax.Array,
    dea1: jax.Array,
    deb0: jax.Array,
    deb1: jax.Array,
    *,
    min_distance: float | jax.Array = 0.0,
    tmax: float | jax.Array = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
    return_info: bool = False,
):
    """Conservative time of impact t ∈ [0, tmax] of the segments a₀a₁ and b₀b₁ (..., 3) [m]
    moving linearly by Δa₀, Δa₁, Δb₀, Δb₁ (..., 3) [m] over t ∈ [0, 1] (parallel and
    zero-length edges included: the distance kernel handles them).  Additive CCD, l_p =
    max_k ‖Δã_k‖ + max_k ‖Δb̃_k‖; otherwise as :func:`point_triangle_ccd`."""
    return additive_ccd(
        edge_edge_distance,
        (ea0, ea1, eb0, eb1),
        (dea0, dea1, deb0, deb1),
        (2, 2),
        min_distance=min_distance,
        tmax=tmax,
        conservative_rescaling=conservative_rescaling,
        max_iter=max_iter,
        return_info=return_info,
    )


# -- mesh level ------------------------------------------------------------------------------
def max_step(
    x: jax.Array,
    dx: jax.Array,
    faces: jax.Array,
    edges: jax.Array,
    pt_pairs: jax.Array,
    ee_pairs: jax.Array,
    *,
    points: jax.Array | None = None,
    min_distance: float | jax.Array = 0.0,
    tmax: float | jax.Array = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
) -> StepBound:
    """The largest step fraction α ≤ tmax for which no candidate pair collides: α = min over
    the valid pairs of their CCD toi (tmax when there is none).

    x (N, 3) [m] positions at the start of the step, dx (N, 3) [m] the step (the end is x + dx);
    ``faces`` (F, 3) and ``edges`` (E, 2) vertex ids; ``pt_pairs`` (C_pt, 2) int rows (point,
    face) and ``ee_pairs`` (C_ee, 2) rows (edge, edge) — the ``pairs`` buffers of
    :func:`~tissuejax.collision.bvh.query` (point tree against triangle tree, edge tree against
    itself): a row with a negative entry is padding and is ignored.  The point column indexes
    ``points`` (P,) vertex ids — the point tree's ``primitives[:, 0]`` — or, with
    ``points=None``, is a vertex id itself.  Either pair buffer may have zero rows.

    Pairs sharing a vertex are the caller's business (the query's ``exclude_shared``): a shared
    vertex is at distance 0 and would give α = 0.  ``overflow`` is False here (the buffers are
    the caller's); ``finite`` is False, and α 0, when a position or step of a valid pair is not
    finite.  Jittable (``conservative_rescaling`` static; :data:`max_step_jit` is the jitted
    form) and vmappable.
    """
    x = jnp.asarray(x)
    dt = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.zeros(0).dtype
    x = jax.lax.stop_gradient(x.astype(dt))
    dx = jax.lax.stop_gradient(jnp.asarray(dx, dt))
    if x.ndim != 2 or x.shape[1] != 3 or dx.shape != x.shape:
        raise CollisionError(f"x and dx must both have shape (N, 3) [m], got {tuple(x.shape)} and {tuple(dx.shape)}")
    faces = jnp.asarray(faces, jnp.int32).reshape(-1, 3)
    edges = jnp.asarray(edges, jnp.int32).reshape(-1, 2)
    pt_pairs = jnp.asarray(pt_pairs, jnp.int32).reshape(-1, 2)
    ee_pairs = jnp.asarray(ee_pairs, jnp.int32).reshape(-1, 2)
    tmax = jnp.asarray(tmax, dt)
    kw = dict(min_distance=min_distance, tmax=tmax, conservative_rescaling=conservative_rescaling, max_iter=max_iter, return_info=True)

    def run(kernel, vids, valid):
        if valid.shape[0] == 0:
            z = jnp.zeros((0,), dt)
            return z, jnp.int32(0), jnp.int32(0), jnp.bool_(True)
        vids = jnp.where(valid[:, None], vids, 0)
        xs, ds = x[vids], dx[vids]  # (C, 4, 3)
        ok = jnp.all(jnp.isfinite(xs) & jnp.isfinite(ds), axis=(1, 2)) | ~valid
        xs, ds = jnp.where(ok[:, None, None], xs, 0), jnp.where(ok[:, None, None], ds, 0)
        toi, info = kernel(*[xs[:, i] for i in range(4)], *[ds[:, i] for i in range(4)], **kw)
        toi = jnp.where(valid, toi, tmax)
        capped = jnp.sum(info.capped & valid, dtype=jnp.int32)
        return toi, capped, jnp.max(jnp.where(valid, info.iterations, 0)), jnp.all(ok)

    pv = pt_pairs[:, 0] if points is None else jnp.asarray(points, jnp.int32).reshape(-1)[jnp.maximum(pt_pairs[:, 0], 0)]
    pt_valid = jnp.all(pt_pairs >= 0, axis=1)
    pt_vids = jnp.concatenate([pv[:, None], faces[jnp.maximum(pt_pairs[:, 1], 0)]], axis=1)
    ee_valid = jnp.all(ee_pairs >= 0, axis=1)
    ee_vids = jnp.concatenate([edges[jnp.maximum(ee_pairs[:, 0], 0)], edges[jnp.maximum(ee_pairs[:, 1], 0)]], axis=1)
    toi_pt, cap_pt, it_pt, fin_pt = run(point_triangle_ccd, pt_vids, pt_valid)
    toi_ee, cap_ee, it_ee, fin_ee = run(edge_edge_ccd, ee_vids, ee_valid)
    finite = fin_pt & fin_ee
    alpha = tmax
    for toi in (toi_pt, toi_ee):
        if toi.shape[0]:
            alpha = jnp.minimum(alpha, jnp.min(toi))
    alpha = jnp.where(finite, alpha, jnp.zeros((), dt))
    return StepBound(
        alpha=alpha,
        toi_pt=toi_pt,
        toi_ee=toi_ee,
        n_capped=cap_pt + cap_ee,
        iterations=jnp.maximum(it_pt, it_ee),
        count_pt=jnp.sum(pt_valid, dtype=jnp.int32),
        count_ee=jnp.sum(ee_valid, dtype=jnp.int32),
        overflow=jnp.bool_(False),
        finite=finite,
    )


def step_bound(
    point_tree: bvh.BVH,
    face_tree: bvh.BVH,
    edge_tree: bvh.BVH,
    x: jax.Array,
    dx: jax.Array,
    *,
    capacity_pt: int,
    frontier_pt: int | Sequence[int],
    capacity_ee: int,
    frontier_ee: int | Sequence[int],
    min_distance: float | jax.Array = 0.0,
    tmax: float | jax.Array = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
) -> StepBound:
    """Broad and narrow phase of one step inside ``jit``: the trees (built by
    :func:`~tissuejax.collision.bvh.build` over the surface's points (P, 1), triangles (F, 3)
    and edges (E, 2)) are refitted with the boxes swept by x → x + tmax·dx, queried within ξ =
    ``min_distance`` [m] (point–triangle, edge–edge self query, no pair sharing a
    vertex) into buffers of the given static sizes, and :func:`max_step` bounds the step.

    ``overflow`` (a buffer too small: pairs missing) or a non-finite box set α = 0 — safe,
    but the caller must regrow the buffers (:func:`find_step_bound` does, host side, or pass
    sizes from :meth:`~tissuejax.collision.bvh.Candidates.fitted_sizes`).  Vmappable.
    """
    x = jnp.asarray(x)
    x_end = x + jnp.asarray(tmax, x.dtype) * jnp.asarray(dx, x.dtype)
    tp = bvh.refit(point_tree, x, x_end=x_end)
    tf = bvh.refit(face_tree, x, x_end=x_end)
    te = bvh.refit(edge_tree, x, x_end=x_end)
    cpt = bvh.query(tp, tf, min_distance, capacity=capacity_pt, frontier=frontier_pt)
    cee = bvh.query(te, None, min_distance, capacity=capacity_ee, frontier=frontier_ee)
    res = max_step(
        x,
        dx,
        face_tree.primitives,
        edge_tree.primitives,
        cpt.pairs,
        cee.pairs,
        points=point_tree.primitives[:, 0],
        min_distance=min_distance,
        tmax=tmax,
        conservative_rescaling=conservative_rescaling,
        max_iter=max_iter,
    )
    overflow = cpt.overflow | cee.overflow
    finite = res.finite & cpt.finite & cee.finite
    alpha = jnp.where(overflow | ~finite, jnp.zeros_like(res.alpha), res.alpha)
    return dataclasses.replace(res, alpha=alpha, overflow=overflow, finite=finite)


#: :func:`max_step` under ``jit`` (``conservative_rescaling`` static; ``max_iter`` may vary
#: without recompiling)
max_step_jit = jax.jit(max_step, static_argnames=("conservative_rescaling",))

#: :func:`step_bound` under ``jit`` (buffer sizes and ``conservative_rescaling`` static)
step_bound_jit = jax.jit(step_bound, static_argnames=("capacity_pt", "frontier_pt", "capacity_ee", "frontier_ee", "conservative_rescaling"))


def _next_pow2_above(n: int) -> int:
    return 1 << int(n).bit_length()


def find_step_bound(
    point_tree: bvh.BVH,
    face_tree: bvh.BVH,
    edge_tree: bvh.BVH,
    x: jax.Array,
    dx: jax.Array,
    *,
    min_distance: float = 0.0,
    tmax: float = 1.0,
    conservative_rescaling: float = DEFAULT_RESCALING,
    max_iter: int = DEFAULT_MAX_ITER,
    capacity_pt: int | None = None,
    frontier_pt: int | Sequence[int] | None = None,
    capacity_ee: int | None = None,
    frontier_ee: int | Sequence[int] | None = None,
) -> tuple[StepBound, dict]:
    """Host-side :func:`step_bound` that never truncates: runs :data:`step_bound_jit` with the
    given buffer sizes (defaults as :func:`~tissuejax.collision.bvh.find_candidates`: the next
    power of two above 8 × primitives, frontier above 16 × leaves); when a buffer overflowed,
    :func:`~tissuejax.collision.bvh.find_candidates` on the same swept boxes grows it (warning,
    naming the new sizes) and the bound is recomputed with the grown sizes.

    Returns (StepBound — never overflowed, the sizes used: a dict of ``capacity_pt``,
    ``frontier_pt``, ``capacity_ee``, ``frontier_ee`` to pass to :func:`step_bound` /
    :data:`step_bound_jit` for steps like this one).  Raises :class:`CollisionError` for
    non-finite x or dx."""
    x = jnp.asarray(x)
    dx = jnp.asarray(dx, x.dtype)
    if x.ndim != 2 or dx.shape != x.shape:
        raise CollisionError(f"x and dx must both have shape (N, 3) [m], got {tuple(x.shape)} and {tuple(dx.shape)}")
    if not bool(jnp.all(jnp.isfinite(x))) or not bool(jnp.all(jnp.isfinite(dx))):
        raise CollisionError("positions x or step dx are not all finite: a NaN step cannot be bounded; check the state and the Newton direction")

    def sizes(ta, tb, cap, fr):
        tb = ta if tb is None else tb
        cap = int(cap) if cap else _next_pow2_above(8 * max(ta.n_primitives, tb.n_primitives) - 1)
        if fr is None:
            fr = _next_pow2_above(16 * max(ta.n_leaves, tb.n_leaves) - 1)
        fr = (int(fr),) * bvh.traversal_steps(ta, None if tb is ta else tb) if np.ndim(fr) == 0 else tuple(int(f) for f in fr)
        return cap, fr

    cap_pt, fr_pt = sizes(point_tree, face_tree, capacity_pt, frontier_pt)
    cap_ee, fr_ee = sizes(edge_tree, None, capacity_ee, frontier_ee)
    x_end = x + float(tmax) * dx
    kw = dict(min_distance=float(min_distance), tmax=float(tmax), conservative_rescaling=float(conservative_rescaling), max_iter=int(max_iter))
    for _ in range(8):
        res = step_bound_jit(point_tree, face_tree, edge_tree, x, dx, capacity_pt=cap_pt, frontier_pt=fr_pt, capacity_ee=cap_ee, frontier_ee=fr_ee, **kw)
        if not bool(res.finite):
            raise CollisionError("the step bound's boxes or positions are not finite although x and dx are: check the trees' vertex count")
        if not bool(res.overflow):
            return res, dict(capacity_pt=cap_pt, frontier_pt=fr_pt, capacity_ee=cap_ee, frontier_ee=fr_ee)
        # grow through the broad phase's own wrapper (it warns, naming the sizes)
        cpt = bvh.find_candidates(point_tree, x, kw["min_distance"], face_tree, x_end=x_end, capacity=cap_pt, frontier=fr_pt)
        cee = bvh.find_candidates(edge_tree, x, kw["min_distance"], None, x_end=x_end, capacity=cap_ee, frontier=fr_ee)
        (cap_pt, fr_pt), (cap_ee, fr_ee) = (cpt.capacity, cpt.frontier), (cee.capacity, cee.frontier)
    raise CollisionError("the step bound's candidate buffers still overflow after growing them 8 times; report this (the broad phase and the bound disagree)")
