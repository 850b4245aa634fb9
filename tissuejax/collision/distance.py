r"""Unsigned squared distances between the primitives of two triangle surfaces, with the case
(closest-feature pair) that attains them: the narrow-phase kernels of an IPC-style barrier.

All lengths are in metres, every returned distance is **squared** [m²] (as in the IPC Toolkit:
d² is smooth where d is not, and the barrier is written in d²).  Every function takes arrays of
shape (..., 3) that broadcast against each other, is pure ``jax.numpy`` (``jit``, ``vmap``,
``grad``, ``jvp`` all work) and returns (...,) arrays.

Building blocks (each the squared distance to an *unbounded* feature):

* point–point  d² = ‖p − q‖²
* point–line   d² = ‖(e₀ − p) × (e₁ − p)‖² / ‖e₁ − e₀‖²
* point–plane  d² = (n·(p − t₀))² / ‖n‖²,   n = (t₁ − t₀) × (t₂ − t₀)
* line–line    d² = (n·(b₀ − a₀))² / ‖n‖²,  n = (a₁ − a₀) × (b₁ − b₀)

The distance between two *bounded* primitives is the building block of the feature pair that is
closest, its **type** (numbered as ``ipctk.PointTriangleDistanceType`` /
``EdgeEdgeDistanceType`` / ``PointEdgeDistanceType``, so codes compare one to one):

* point–triangle: P_T0, P_T1, P_T2 (a vertex), P_E0 (edge t₀t₁), P_E1 (t₁t₂), P_E2 (t₂t₀), P_T
  (the face);
* edge–edge: EA0_EB0, EA0_EB1, EA1_EB0, EA1_EB1 (two end points), EA_EB0, EA_EB1 (an end point of
  b and the line of a), EA0_EB, EA1_EB (an end point of a and the line of b), EA_EB (the two lines);
* point–edge: P_E0, P_E1 (an end point), P_E (the line).

How the case is found: the minimum of a convex quadratic over a triangle (or over the square of
the two segment parameters) is attained either at its unconstrained stationary point, when that
lies inside, or on the boundary.  So the distance is the **least of the building blocks whose
foot point lies inside its feature**:

* a vertex pair is always admissible;
* point–line when the foot parameter s = (p − e₀)·(e₁ − e₀)/‖e₁ − e₀‖² is in (0, 1) (tested
  without dividing: 0 < (p − e₀)·(e₁ − e₀) < ‖e₁ − e₀‖²);
* point–plane when the projection of p lies inside the triangle (n·((t_{j} − t_i) × (p − t_i))
  ≥ 0 on all three edges) and the triangle is not degenerate, ‖n‖² > ε ‖t₁ − t₀‖² ‖t₂ − t₀‖²;
* line–line when the edges are not parallel, ‖u × v‖² > ε ‖u‖² ‖v‖², and both closest-point
  parameters on the lines are in (0, 1) (u = a₁ − a₀, v = b₁ − b₀; Eberly's numerators
  0 < be − cd < D, 0 < ae − bd < D with D = ac − b²),

with ε = :data:`PARALLEL_TOL` = 1e-20 (sin² of the angle below which two edges count as
parallel, or a triangle as degenerate: the bounded answer is then on the boundary, exact to
O(ε ‖·‖²)).  The type is the arg-min and the distance the building block of that type, so the
gradient is that of one smooth formula (the IPC formulation: the barrier's Hessian is the one of
the selected formula).  This one rule covers the cases that need special code elsewhere:
**parallel edges** (no admissible line–line pair; the minimum is on an end point), **degenerate
(zero-area) triangles** and **zero-length edges** (only vertex and point–line pairs of
non-degenerate edges remain; a triangle collapsed to a point gives the point–point distance,
where ipctk returns NaN).  Differences to ipctk: ipctk counts edges as parallel when
‖u × v‖² < 1e-20 · max(1, ‖u‖²‖v‖²) (absolute below unit length, so a pair of millimetre edges
within 1e-4 rad of parallel is "parallel" there and not here), and for a zero-length edge it
returns the distance to the other edge's line, not segment.

Every division has a guarded denominator (``jnp.where(valid, den, 1)``), so no branch of the
selection produces inf or NaN and gradients stay finite on degenerate input.

``*_distance(..., dtype=k)`` evaluates the building block of a given type k (an int array
broadcasting with the points), as ipctk's ``dtype`` argument does: the barrier fixes the type at
the start of an evaluation and differentiates that formula.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = [
    "PARALLEL_TOL",
    "P_T0",
    "P_T1",
    "P_T2",
    "P_E0",
    "P_E1",
    "P_E2",
    "P_T",
    "EA0_EB0",
    "EA0_EB1",
    "EA1_EB0",
    "EA1_EB1",
    "EA_EB0",
    "EA_EB1",
    "EA0_EB",
    "EA1_EB",
    "EA_EB",
    "PE_P_E0",
    "PE_P_E1",
    "PE_P_E",
    "point_point_distance",
    "point_line_distance",
    "point_plane_distance",
    "line_line_distance",
    "point_edge_distance_type",
    "point_edge_distance",
    "point_triangle_distance_type",
    "point_triangle_distance",
    "edge_edge_distance_type",
    "edge_edge_distance",
]

#: sin² of the angle below which two edges are parallel (or a triangle degenerate)
PARALLEL_TOL = 1e-20

# point–triangle types (ipctk.PointTriangleDistanceType)
P_T0, P_T1, P_T2, P_E0, P_E1, P_E2, P_T = range(7)
# edge–edge types (ipctk.EdgeEdgeDistanceType)
EA0_EB0, EA0_EB1, EA1_EB0, EA1_EB1, EA_EB0, EA_EB1, EA0_EB, EA1_EB, EA_EB = range(9)
# point–edge types (ipctk.PointEdgeDistanceType)
PE_P_E0, PE_P_E1, PE_P_E = range(3)


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sum(a * b, axis=-1)


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    a, b = jnp.broadcast_arrays(a, b)
    return jnp.cross(a, b)


def _safe(den: jax.Array, ok: jax.Array) -> jax.Array:
    """``den`` where ``ok``, else 1 (a guarded denominator: no inf/NaN in an unused branch)."""
    return jnp.where(ok, den, jnp.ones_like(den))


def point_point_distance(p: jax.Array, q: jax.Array) -> jax.Array:
    """Squared distance d² = ‖p − q‖² [m²] of points p, q (..., 3) [m]."""
    return _dot(p - q, p - q)


def point_line_distance(p: jax.Array, e0: jax.Array, e1: jax.Array) -> jax.Array:
    """Squared distance of p to the unbounded line through e₀, e₁ (..., 3) [m]:
    d² = ‖(e₀ − p) × (e₁ − p)‖² / ‖e₁ − e₀‖² [m²].  For e₀ = e₁ (no line) it returns ‖p − e₀‖²."""
    den = _dot(e1 - e0, e1 - e0)
    ok = den > 0
    c = _cross(e0 - p, e1 - p)
    return jnp.where(ok, _dot(c, c) / _safe(den, ok), point_point_distance(p, e0))


def point_plane_distance(p: jax.Array, t0: jax.Array, t1: jax.Array, t2: jax.Array) -> jax.Array:
    """Squared distance of p to the plane through t₀, t₁, t₂ (..., 3) [m]:
    d² = (n·(p − t₀))² / ‖n‖², n = (t₁ − t₀) × (t₂ − t₀) [m²].  For collinear t (no plane) it
    returns ‖p − t₀‖²."""
    n = _cross(t1 - t0, t2 - t0)
    den = _dot(n, n)
    ok = den > 0
    return jnp.where(ok, _dot(n, p - t0) ** 2 / _safe(den, ok), point_point_distance(p, t0))


def line_line_distance(ea0: jax.Array, ea1: jax.Array, eb0: jax.Array, eb1: jax.Array) -> jax.Array:
    """Squared distance between the unbounded lines a₀a₁ and b₀b₁ (..., 3) [m]:
    d² = (n·(b₀ − a₀))² / ‖n‖², n = (a₁ − a₀) × (b₁ − b₀) [m²].  For parallel lines (n = 0) it
    returns the distance of b₀ to line a (:func:`point_line_distance`)."""
    n = _cross(ea1 - ea0, eb1 - eb0)
    den = _dot(n, n)
    ok = den > 0
    return jnp.where(ok, _dot(n, eb0 - ea0) ** 2 / _safe(den, ok), point_line_distance(eb0, ea0, ea1))


def _on_segment(p: jax.Array, e0: jax.Array, e1: jax.Array) -> jax.Array:
    """True where the foot of p on the line e₀e₁ is strictly inside the segment (e₀ ≠ e₁)."""
    e = e1 - e0
    s = _dot(p - e0, e)
    return (s > 0) & (s < _dot(e, e))


def _select(values: list[jax.Array], admissible: list[jax.Array]) -> tuple[jax.Array, jax.Array]:
    """(type, d²): the arg-min and minimum of the admissible building blocks (..., K)."""
    v = jnp.stack(jnp.broadcast_arrays(*values), axis=-1)
    ok = jnp.stack(jnp.broadcast_arrays(*admissible), axis=-1)
    masked = jnp.where(ok, v, jnp.inf)
    k = jnp.argmin(masked, axis=-1).astype(jnp.int32)
    return k, jnp.take_along_axis(v, k[..., None], axis=-1)[..., 0]


def _pick(values: list[jax.Array], k: jax.Array) -> jax.Array:
    v = jnp.stack(jnp.broadcast_arrays(*values), axis=-1)
    k = jnp.broadcast_to(jnp.asarray(k, jnp.int32), v.shape[:-1])
    return jnp.take_along_axis(v, k[..., None], axis=-1)[..., 0]


# -- point–edge ------------------------------------------------------------------------------
def _point_edge_cases(p, e0, e1):
    values = [point_point_distance(p, e0), point_point_distance(p, e1), point_line_distance(p, e0, e1)]
    true = jnp.ones(jnp.broadcast_shapes(p.shape, e0.shape, e1.shape)[:-1], dtype=bool)
    return values, [true, true, _on_segment(p, e0, e1)]


def point_edge_distance_type(p: jax.Array, e0: jax.Array, e1: jax.Array) -> jax.Array:
    """Closest-feature type (int32, ``PE_P_E0`` / ``PE_P_E1`` / ``PE_P_E``) of point p and
    segment e₀e₁ (..., 3) [m]."""
    return _select(*_point_edge_cases(p, e0, e1))[0]


def point_edge_distance(p: jax.Array, e0: jax.Array, e1: jax.Array, dtype: jax.Array | None = None) -> jax.Array:
    """Squared distance [m²] of point p to the segment e₀e₁ (..., 3) [m]; with ``dtype`` the
    building block of that type (see the module docstring)."""
    values, ok = _point_edge_cases(p, e0, e1)
    return _select(values, ok)[1] if dtype is None else _pick(values, dtype)


# -- point–triangle --------------------------------------------------------------------------
def _point_triangle_cases(p, t0, t1, t2):
    p, t0, t1, t2 = jnp.broadcast_arrays(p, t0, t1, t2)
    n = _cross(t1 - t0, t2 - t0)
    n2 = _dot(n, n)
    a, b = t1 - t0, t2 - t0
    flat = n2 > PARALLEL_TOL * _dot(a, a) * _dot(b, b)
    inside = flat
    for ti, tj in ((t0, t1), (t1, t2), (t2, t0)):
        inside = inside & (_dot(n, _cross(tj - ti, p - ti)) >= 0)
    plane = _dot(n, p - t0) ** 2 / _safe(n2, flat)
    values = [
        point_point_distance(p, t0),
        point_point_distance(p, t1),
        point_point_distance(p, t2),
        point_line_distance(p, t0, t1),
        point_line_distance(p, t1, t2),
        point_line_distance(p, t2, t0),
        plane,
    ]
    true = jnp.ones(p.shape[:-1], dtype=bool)
    ok = [true, true, true, _on_segment(p, t0, t1), _on_segment(p, t1, t2), _on_segment(p, t2, t0), inside]
    return values, ok


def point_triangle_distance_type(p: jax.Array, t0: jax.Array, t1: jax.Array, t2: jax.Array) -> jax.Array:
    """Closest-feature type (int32, ``P_T0`` … ``P_T``, ipctk's numbering) of point p and
    triangle t₀t₁t₂ (..., 3) [m]."""
    return _select(*_point_triangle_cases(p, t0, t1, t2))[0]


def point_triangle_distance(p: jax.Array, t0: jax.Array, t1: jax.Array, t2: jax.Array, dtype: jax.Array | None = None) -> jax.Array:
    """Squared distance [m²] of point p to the triangle t₀t₁t₂ (..., 3) [m] (the least admissible
    building block; see the module docstring).  With ``dtype`` (int, broadcasting): the building
    block of that type, e.g. ``P_T`` gives the point–plane distance."""
    values, ok = _point_triangle_cases(p, t0, t1, t2)
    return _select(values, ok)[1] if dtype is None else _pick(values, dtype)


# -- edge–edge -------------------------------------------------------------------------------
def _edge_edge_cases(ea0, ea1, eb0, eb1):
    ea0, ea1, eb0, eb1 = jnp.broadcast_arrays(ea0, ea1, eb0, eb1)
    u, v, w = ea1 - ea0, eb1 - eb0, ea0 - eb0
    a, b, c, d, e = _dot(u, u), _dot(u, v), _dot(v, v), _dot(u, w), _dot(v, w)
    n = _cross(u, v)
    n2 = _dot(n, n)
    skew = n2 > PARALLEL_TOL * a * c
    D = a * c - b * b
    sN = b * e - c * d
    tN = a * e - b * d
    interior = skew & (sN > 0) & (sN < D) & (tN > 0) & (tN < D)
    lines = _dot(n, eb0 - ea0) ** 2 / _safe(n2, skew)
    values = [
        point_point_distance(ea0, eb0),
        point_point_distance(ea0, eb1),
        point_point_distance(ea1, eb0),
        point_point_distance(ea1, eb1),
        point_line_distance(eb0, ea0, ea1),
        point_line_distance(eb1, ea0, ea1),
        point_line_distance(ea0, eb0, eb1),
        point_line_distance(ea1, eb0, eb1),
        lines,
    ]
    true = jnp.ones(u.shape[:-1], dtype=bool)
    ok = [true, true, true, true, _on_segment(eb0, ea0, ea1), _on_segment(eb1, ea0, ea1), _on_segment(ea0, eb0, eb1), _on_segment(ea1, eb0, eb1), interior]
    return values, ok


def edge_edge_distance_type(ea0: jax.Array, ea1: jax.Array, eb0: jax.Array, eb1: jax.Array) -> jax.Array:
    """Closest-feature type (int32, ``EA0_EB0`` … ``EA_EB``, ipctk's numbering) of the segments
    a₀a₁ and b₀b₁ (..., 3) [m]; parallel segments get an end-point type."""
    return _select(*_edge_edge_cases(ea0, ea1, eb0, eb1))[0]


def edge_edge_distance(ea0: jax.Array, ea1: jax.Array, eb0: jax.Array, eb1: jax.Array, dtype: jax.Array | None = None) -> jax.Array:
    """Squared distance [m²] between the segments a₀a₁ and b₀b₁ (..., 3) [m] (the least
    admissible building block, parallel and zero-length edges included; see the module
    docstring).  With ``dtype``: the building block of that type."""
    values, ok = _edge_edge_cases(ea0, ea1, eb0, eb1)
    return _select(values, ok)[1] if dtype is None else _pick(values, dtype)
