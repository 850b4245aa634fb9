"""tissuejax — differentiable soft-tissue simulation in JAX.

Precision: importing tissuejax changes no JAX setting.  Verification, parameter
identification, the studies and the scene builder's default (float64) bodies need float64:
call :func:`tissuejax.enable_x64` first (or set ``JAX_ENABLE_X64=1`` in the environment);
the ``tissuejax`` command does so itself unless ``TISSUEJAX_X64=0``.  Code that needs float64
raises :class:`~tissuejax.errors.PrecisionError` (or, for a scene, ``SceneError``) naming the
fix when it is off.  Real-time paths can build their bodies in float32 explicitly
(``make_body(..., dtype=jnp.float32)``).
"""

from __future__ import annotations

import importlib as _importlib

from . import errors, mesh, tools
from .errors import (
    DeviceError,
    HapticLoopError,
    LEMError,
    MeshError,
    ModelError,
    OutputError,
    PrecisionError,
    RecordingError,
    ResultsError,
    SceneError,
    SolverError,
    SweepError,
    TimeStepError,
    TissuejaxError,
    ToolError,
)
from .mesh import Mesh, SurfaceMesh
from .mesh import io  # tj.io.read_mesh: the module tissuejax.mesh.io (mesh file import/export)
from .models import external, fem, springs
from .precision import enable_x64, x64_enabled
from .scene import Scene, build, builtin, load_scene, run_scene
from .solvers import dynamic, newton, options, static
from .solvers.newton import Newton, NewtonOptions
from .solvers.options import AMG, CG, SOR, BlockJacobi, Direct, Identity, Jacobi, LaggedFactor
from .solvers.static import equilibrium, solve_static
from .solvers.system import System, make_system
from .version import __version__

#: subpackages imported on first use (``tissuejax.haptics`` etc.), so that ``import tissuejax``
#: stays light: a user of the FEM energies never loads the haptic loop or the Dask sweep code
LAZY_SUBPACKAGES = ("lem", "identify", "haptics", "batch", "studies", "materials", "output", "collision")
#: former names of modules, still reachable as attributes (``tissuejax.results`` is
#: :mod:`tissuejax.output`, ``tissuejax.recording`` is :mod:`tissuejax.identify.recording`; the
#: modules ``tissuejax.results`` and ``tissuejax.recording`` themselves are gone)
LAZY_ALIASES = {"results": "output", "recording": "identify.recording"}


def __getattr__(name: str):
    if name in LAZY_SUBPACKAGES:
        return _importlib.import_module(f"{__name__}.{name}")
    if name in LAZY_ALIASES:
        return _importlib.import_module(f"{__name__}.{LAZY_ALIASES[name]}")
    raise AttributeError(f"module 'tissuejax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(LAZY_SUBPACKAGES))


__all__ = [
    "__version__",
    "enable_x64",
    "x64_enabled",
    # meshes and file formats
    "mesh",
    "io",
    "Mesh",
    "SurfaceMesh",
    # models and tools
    "fem",
    "springs",
    "external",
    "tools",
    # systems and solvers
    "System",
    "make_system",
    "newton",
    "Newton",
    "NewtonOptions",
    "options",
    "CG",
    "SOR",
    "Direct",
    "Identity",
    "Jacobi",
    "BlockJacobi",
    "AMG",
    "LaggedFactor",
    "static",
    "equilibrium",
    "solve_static",
    "dynamic",
    # scenes
    "Scene",
    "load_scene",
    "builtin",
    "build",
    "run_scene",
    # errors
    "errors",
    "TissuejaxError",
    "MeshError",
    "LEMError",
    "SceneError",
    "SweepError",
    "ToolError",
    "SolverError",
    "TimeStepError",
    "PrecisionError",
    "ResultsError",
    "OutputError",
    "RecordingError",
    "ModelError",
    "DeviceError",
    "HapticLoopError",
]
