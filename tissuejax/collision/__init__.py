r"""Collision detection between deformable bodies, self-contact and mesh tools (issue 24).

What is here (the broad phase, distance kernels, CCD, contact localisation, contact energies)
-------------------------------------------------------------------------------------------------
* :mod:`~tissuejax.collision.bvh` — an axis-aligned bounding-box hierarchy over points, edges
  or triangles of one or several meshes (stacked vertex arrays, :func:`stack_meshes`).  Built
  once on the host (balanced median split into a perfect binary tree, implicit heap topology),
  refitted inside ``jit`` from the positions x (N, 3) [m] level by level, and queried inside
  ``jit`` by a level-synchronous dual-tree descent for every pair of primitives whose boxes
  are within a distance d [m] on each axis:

      lo_a − d ≤ hi_b  and  lo_b − d ≤ hi_a   componentwise,

  a superset of the pairs at Euclidean distance ≤ d, and exactly the brute-force set of that
  test.  Pairs go into a fixed-capacity buffer (capacity, 2) int32 with their true count;
  overflow is reported, and :func:`find_candidates` grows the buffers and recompiles with a
  warning — nothing is ever silently dropped.  Works under ``vmap`` over positions.
* :mod:`~tissuejax.collision.distance` — unsigned squared distances d² [m²] and their
  closest-feature type for point–triangle (vertex / edge / face regions), edge–edge (with the
  parallel and zero-length cases) and point–edge, in the IPC formulation (the least admissible
  of point–point, point–line, point–plane and line–line squared distances), type codes numbered
  as the IPC Toolkit's; jittable, vmappable, differentiable.
* :mod:`~tissuejax.collision.ccd` — continuous collision detection for linear motions x → x + Δx:
  Additive CCD (Li, Kaufman, Jiang 2021; ``ipc::AdditiveCCD`` reproduced to 1e-15) for
  point–triangle and edge–edge pairs, vectorised over all pairs in one ``lax.while_loop`` with
  an iteration cap (capped pairs keep a safe, short toi and are counted): a conservative time of
  impact t ∈ [0, tmax] on which the distance stays above ξ (at t itself ≥ ξ + (1 − s)(d₀ − ξ),
  rescaling s = 0.8).  :func:`max_step` bounds a step over padded candidate buffers,
  :func:`step_bound` runs the swept broad phase (``refit(x_end=x + Δx)`` + ``query``) and the
  bound inside ``jit`` (overflow reported, α = 0), :func:`find_step_bound` grows the buffers on
  the host.  The step bound of an IPC line search; not differentiated (stop_gradient).

* :mod:`~tissuejax.collision.zone` — contact localisation: the edge adjacency of a triangle
  surface (host, once), and from one colliding facet (or several seeds: broad-phase
  candidates, colliding vertices) the connected contact zone(s) of a caller-supplied per-facet
  predicate, their contour (boundary edges) and area, by a breadth-first flood fill in one
  ``lax.while_loop`` whose iterations are the zone's facets plus the seeds (its border facets
  are classified, nothing else of the surface is visited); fixed-capacity buffers with
  ``overflow`` (:func:`find_zones` grows them and warns); rigid-tool predicates (a facet is in
  contact when a vertex, or its centroid, has signed distance ≤ tol); a SciPy
  connected-components reference.  Used by the haptic topological model (the colliding
  facet's neighbourhood) and by scene runs (per-frame zone size and contact area in
  results.h5).

* :mod:`~tissuejax.collision.contact` — contact between two bodies' surfaces or of one body
  with itself as an energy term the existing solvers minimise (``terms.contact_term``, scene
  ``[[contact]]``): an IPC log barrier κ d̂ Σ w b(d²/d̂²) over point–triangle and edge–edge
  (mollified) pairs below d̂, intersection-free through the additive-CCD bound on every Newton
  step, or the seed's penalty ½ k Σ A δ² on each node's interpenetration depth; Gauss–Newton PSD
  pair blocks (a *dynamic* term: its pairs are found at each configuration), envelope-theorem
  distance derivatives (exact to second order), one swept broad-phase query per Newton
  iteration (:func:`~tissuejax.collision.contact.prepare`), buffers that poison the energy
  when they overflow and grow in runs before they do, a segment–triangle intersection check.

What comes next (not built yet)
-------------------------------
* lagged Coulomb friction between bodies (a positive ``friction`` is refused today);
* rigid mesh tools (OBJ/STL) next to the analytic tools.

Layering: this package imports only ``errors`` (NumPy and JAX otherwise); it never imports
solvers, scene, output, batch, haptics, studies or identify (``tests/test_structure.py``).
"""

from __future__ import annotations

from . import bvh, ccd, contact, distance, zone
from .bvh import (
    BVH,
    Candidates,
    brute_force_pairs,
    build,
    find_candidates,
    query,
    query_points_stack,
    refit,
    stack_meshes,
    traversal_steps,
)
from .ccd import (
    CCDInfo,
    StepBound,
    edge_edge_ccd,
    find_step_bound,
    max_step,
    max_step_jit,
    point_triangle_ccd,
    step_bound,
    step_bound_jit,
)
from .zone import (
    Adjacency,
    Zone,
    adjacency,
    contact_zone,
    contact_zones,
    facet_areas,
    find_zones,
    reference_zones,
    tool_contact,
    tool_contact_facets,
    tool_contact_zones,
    zone_area,
    zone_areas,
)
from .distance import (
    edge_edge_distance,
    edge_edge_distance_type,
    line_line_distance,
    point_edge_distance,
    point_edge_distance_type,
    point_line_distance,
    point_plane_distance,
    point_point_distance,
    point_triangle_distance,
    point_triangle_distance_type,
)

__all__ = [
    "bvh",
    "ccd",
    "contact",
    "distance",
    "zone",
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
    "point_point_distance",
    "point_line_distance",
    "point_plane_distance",
    "line_line_distance",
    "point_edge_distance",
    "point_edge_distance_type",
    "point_triangle_distance",
    "point_triangle_distance_type",
    "edge_edge_distance",
    "edge_edge_distance_type",
    "CCDInfo",
    "StepBound",
    "point_triangle_ccd",
    "edge_edge_ccd",
    "max_step",
    "max_step_jit",
    "step_bound",
    "step_bound_jit",
    "find_step_bound",
    "Adjacency",
    "Zone",
    "adjacency",
    "contact_zone",
    "contact_zones",
    "find_zones",
    "zone_area",
    "zone_areas",
    "facet_areas",
    "tool_contact",
    "tool_contact_facets",
    "tool_contact_zones",
    "reference_zones",
]
