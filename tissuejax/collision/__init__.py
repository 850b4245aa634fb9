r"""Collision detection between deformable bodies, self-contact and mesh tools (issue 24).

What is here (steps 1–2: the broad phase, the distance kernels, contact localisation)
-------------------------------------------------------------------------------------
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

What comes next (not built yet)
-------------------------------
* response as energy terms (``tissuejax.terms``): the seed's penalty on interpenetration and an
  IPC log barrier b(d²; d̂) over the candidate point–triangle and edge–edge pairs, with a
  continuous-collision-detection bound on each Newton line-search step (the swept boxes of
  :func:`refit`'s ``x_end``), lagged friction, self-contact;
* rigid mesh tools (OBJ/STL), multi-body scenes with ``[[contact]]`` tables.

Layering: this package imports only ``errors`` (NumPy and JAX otherwise); it never imports
solvers, scene, output, batch, haptics, studies or identify (``tests/test_structure.py``).
"""

from __future__ import annotations

from . import bvh, distance, zone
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
