r"""Small dense kernels shared by the models, materials and solvers (no dependence on any of them).

* :mod:`.small` — 3×3 determinant, cofactor, inverse, traces; the component-list ("structure
  of arrays") layout and :func:`materialize`; small batched products; constant 9×9 tensor
  tables (index 3i + j for entry (i, j)).
* :mod:`.eigh` — symmetric 3×3 spectra: largest eigenvalue in closed form, branch-free cyclic
  Jacobi :func:`eigh3`, the SVD frame of F.
* :mod:`.polar` — the rotation of the polar decomposition F = R S in closed form, with an exact
  ``custom_jvp``.
* :mod:`.cond` — :func:`lazy_cond`, a conditional that stays lazy under ``vmap``.
"""

from __future__ import annotations

from . import cond, eigh, polar, small
from .cond import lazy_cond
from .eigh import eigh3, eigh3_lists, svd_frame, sym_max_eigval
from .polar import polar_rotation, polar_rotation_l
from .small import (
    Array,
    CompList,
    bmm,
    cof,
    cof_l,
    comp,
    components,
    det,
    det_l,
    eye_like,
    from_components,
    inverse,
    inverse_transpose,
    keep_l,
    materialize,
    sq_l,
    stack33,
    sym6,
    trace,
    transpose,
)

__all__ = [
    "cond",
    "eigh",
    "polar",
    "small",
    "lazy_cond",
    "eigh3",
    "eigh3_lists",
    "svd_frame",
    "sym_max_eigval",
    "polar_rotation",
    "polar_rotation_l",
    "Array",
    "CompList",
    "bmm",
    "cof",
    "cof_l",
    "comp",
    "components",
    "det",
    "det_l",
    "eye_like",
    "from_components",
    "inverse",
    "inverse_transpose",
    "keep_l",
    "materialize",
    "sq_l",
    "stack33",
    "sym6",
    "trace",
    "transpose",
]
