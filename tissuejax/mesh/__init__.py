"""Meshes: the validated geometry every body is built from, its generators and its file formats.

* :mod:`.core` — :class:`Mesh` (tetrahedra, surface, edges, regions, node sets) and
  :class:`SurfaceMesh`, validation (:func:`validate_tets`), orientation, surface and edge
  extraction, the Kuhn split :data:`KUHN_TETS`; :class:`~tissuejax.errors.MeshError`.
* :mod:`.generators` — structured meshes: :func:`box`, :func:`beam`, :func:`cylinder`,
  :func:`layered_slab`, :func:`thigh`, :func:`quarter_cylinder` with :func:`graded_levels`, :func:`sphere_cap`.
* :mod:`.io` — meshio import and export of volume meshes and surfaces (``read_mesh``,
  ``write_mesh``, ``read_surface``, ``write_surface``; the package's top level exposes it as
  ``io`` too: ``tj.io.read_mesh``).

Every public name of :mod:`.core` and :mod:`.generators` is re-exported here
(``tissuejax.mesh.box(...)``, ``from tissuejax.mesh import Mesh``).
"""

from __future__ import annotations

from . import core, generators, io
from .core import (
    KUHN_TETS,
    Mesh,
    MeshError,
    SurfaceMesh,
    boundary_faces,
    orient_tets,
    tet_signed_volumes,
    unique_edges,
    validate_tets,
)
from .generators import (
    BEAM_RESOLUTIONS,
    beam,
    box,
    cylinder,
    graded_levels,
    layered_slab,
    quarter_cylinder,
    sphere_cap,
    thigh,
)

__all__ = [
    "core",
    "generators",
    "io",
    "MeshError",
    "Mesh",
    "SurfaceMesh",
    "validate_tets",
    "tet_signed_volumes",
    "orient_tets",
    "boundary_faces",
    "unique_edges",
    "box",
    "graded_levels",
    "quarter_cylinder",
    "sphere_cap",
    "beam",
    "BEAM_RESOLUTIONS",
    "cylinder",
    "layered_slab",
    "thigh",
    "KUHN_TETS",
]
