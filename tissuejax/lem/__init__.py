r"""The Long Element Method (SPEC §4): a closed membrane filled with incompressible fluid, split
into long elements along 1–3 axis families; unknowns are the elongations ΔL and one pressure ΔP.

Usage::

    from tissuejax import lem, tools
    surf = lem.liver_surface()                         # or tissuejax.mesh.io.read_surface("organ.stl")
    body = lem.build(surf, spacing=0.005, E=5e3, density=1050.0)
    params = lem.make_params(body)                     # {"E": (n,), "tension": (P,), "density": ()}
    factor = lem.factorize(body, params)               # once per material
    sol = lem.solve(body, params, tools.Sphere([0, 0, 0.05], 0.01), factor=factor)
    sol.tool_force, sol.surface_positions              # haptic and graphic output

Modules: :mod:`.geometry` (surface checks, ray casting, liver-like generators), :mod:`.build`
(:class:`LEMBody`, :func:`build`, :func:`make_params`, :func:`rebuild`), :mod:`.solve`
(:func:`factorize`, :func:`solve`, :func:`solve_imposed`, :func:`contact_stiffness`),
:mod:`.contact` (ray–tool intervals), :mod:`.scene` (the ``model = "lem"`` scenes: parser,
builder and runner, registered as a body kind of :mod:`tissuejax.scene`).  The bodies are
static (one saddle-point solve per tool position); dynamic LEM (SPEC §4.6) is not built yet.
"""

from .build import DEFAULT_DENSITY, DEFAULT_E, MODES, LEMBody, build, make_params, rebuild, surface
from .contact import SUPPORTED_TOOLS, ray_interval
from .geometry import LEMError, box_surface, check_closed_surface, ellipsoid_surface, liver_surface, liver_tets
from .solve import (
    DEFAULT_GRAVITY,
    LEMFactor,
    LEMSolution,
    contact_stiffness,
    factorize,
    gravity_load,
    solve,
    solve_imposed,
    stiffness,
    stiffness_matrix,
    surface_displacement,
)

__all__ = [
    "LEMBody",
    "LEMError",
    "LEMFactor",
    "LEMSolution",
    "MODES",
    "DEFAULT_E",
    "DEFAULT_DENSITY",
    "DEFAULT_GRAVITY",
    "SUPPORTED_TOOLS",
    "build",
    "make_params",
    "rebuild",
    "surface",
    "factorize",
    "solve",
    "solve_imposed",
    "contact_stiffness",
    "gravity_load",
    "stiffness",
    "stiffness_matrix",
    "surface_displacement",
    "ray_interval",
    "check_closed_surface",
    "ellipsoid_surface",
    "liver_surface",
    "liver_tets",
    "box_surface",
]
