"""tissuejax — differentiable soft-tissue simulation in JAX.

Precision: importing tissuejax turns on JAX's float64 mode (``jax_enable_x64``) because
verification and parameter identification need it.  Set the environment variable
``TISSUEJAX_X64=0`` before the import to keep JAX's float32 default (real-time paths);
bodies can also be built in float32 explicitly with ``make_body(..., dtype=jnp.float32)``.
"""

from __future__ import annotations

import os as _os

import jax as _jax

X64 = _os.environ.get("TISSUEJAX_X64", "1") not in ("0", "false", "False", "no")
if X64:
    _jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

from . import errors, io, mesh  # noqa: E402
from .errors import TissuejaxError  # noqa: E402
from .mesh import Mesh, MeshError, SurfaceMesh  # noqa: E402
from .models import external, fem, springs  # noqa: E402

__all__ = ["errors", "TissuejaxError", "io", "mesh", "Mesh", "MeshError", "SurfaceMesh", "fem", "springs", "external", "X64", "__version__"]
