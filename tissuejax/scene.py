r"""Declarative scenes: a TOML file → a validated, typed :class:`Scene` (:func:`load_scene`) →
only the parts it names (:func:`build` → :class:`Built`) → a run that writes its outputs
(:func:`run_scene`).

The parsed description (frozen dataclasses, no arrays) is kept apart from the built objects
(meshes, the :class:`~tissuejax.solvers.system.System`, the parameter PyTree, the compiled
solve/step functions).  The builder composes only what the scene names: no contact term
without a ``[[tool]]``, no velocity state for a static scene, no stability bound for an
implicit scene, no gravity term without ``[gravity]``.

Every key is checked: an unknown or misspelled key at any level is an error that lists the
valid keys (and suggests the closest one); wrong types and out-of-range values are errors
naming the key path, e.g. ``body[0].material.nu must be in (-1, 0.5), got 0.7``.

Scene file reference (SI units throughout: m, s, kg, N, Pa)
------------------------------------------------------------

``[scene]``
    ``name`` (str, default: the file stem), ``description`` (str), ``kind`` =
    ``"static"`` (default; one equilibrium reached in ``solver.load_steps`` increments; the
    "time" of a static scene is the load factor s ∈ [0, 1], one frame per increment) |
    ``"quasistatic"`` (a sequence of static equilibria at times t_k, e.g. an indentation
    following a tool trajectory) | ``"dynamic"`` (time integration from rest).

``[[body]]`` (one or more; their nodes are concatenated in order into one system)
    ``name`` (default ``"body<i>"``; the energy-term name in ``params``), ``mesh`` (table,
    required, below), ``model`` = ``"fem"`` (default) | ``"springs"`` (a spring on every mesh
    edge), ``law`` (fem: one of :data:`tissuejax.models.fem.LAWS`, default
    ``"stable_neohookean"``; springs: one of ``springs.SPRING_LAWS``, default
    ``"relative"``), ``material`` = {``E`` [Pa] > 0, ``nu`` ∈ (−1, 0.5), ``rho`` [kg/m³] > 0}
    with optional per-region overrides ``[body.material.regions.<region>]`` {E, nu, rho}
    (FEM needs all three for every region; springs need ``rho`` for the lumped mass),
    ``springs`` = {``k`` (relative law [N], others [N/m]; default for ``"relative"``:
    E·l0²), ``c`` [N·s] ≥ 0 (stored in params; dashpots are not yet used by the solvers),
    ``dmax`` [m] (hyperbolic), ``beta`` [1/m] (exponential), ``k3`` [N/m³] (polynomial)},
    ``dtype`` = ``"float64"`` (default) | ``"float32"`` (all bodies must agree).

``body.mesh``
    ``{generator = NAME, ...its arguments}`` or ``{file = "path", region_names = [...]}``
    (path relative to the scene file; any volume format :func:`tissuejax.io.read_mesh`
    reads).  Generators: ``beam`` (``res`` = "base" | "r2" | "r4" | [nx, ny, nz], ``size``
    [3] m), ``box`` (``nx``, ``ny``, ``nz`` required, ``size``, ``origin``),
    ``layered_slab`` (``size_xy`` [2] m and ``layers`` = [{name, thickness [m], cells}, ...]
    bottom first, required; ``n_xy`` [2], ``origin``), ``thigh`` (``bone_radius``,
    ``outer_radius``, ``length``, ``skin_thickness`` [m], ``n_core``, ``n_tissue``,
    ``n_z``, ``include_bone``), ``cylinder`` (``radius``, ``height`` [m] required, ``n_xy``,
    ``n_z``, ``origin``).  ``node_sets = {NAME = {min = [3], max = [3]}}`` adds named boxes.

Node selectors (``nodes = ...``)
    a node-set name of the mesh (e.g. ``"clamp"``, ``"tip"``, ``"bottom"``, ``"bone"``,
    ``"skin"``), ``"all"``, ``"surface"``, or a box ``{min = [x, y, z], max = [x, y, z]}``
    [m] (inclusive; ``inf``/``-inf`` allowed).  With several bodies add ``body = "name"``
    where a set name exists in more than one body (boxes and "all"/"surface" span all
    bodies unless ``body`` is given).

``[[constraint]]``
    ``type = "fixed"``: ``nodes``, ``body``, ``components`` (subset of ``"xyz"``, default
    all) held at rest.  ``type = "displacement"``: the same plus ``value`` = [ux, uy, uz] m
    (prescribed displacement of the selected components), ``ramp``, ``ramp_time``.  A later
    constraint overrides an earlier one on shared DOFs.

Ramps (``ramp = ...``, for displacements, gravity and loads)
    ``"load"`` (default): scaled by the load factor s of a static scene (s = 1 in the other
    kinds: applied in full from the start); ``"time"``: scaled by min(t / ramp_time, 1),
    ``ramp_time`` [s] > 0 defaulting to the scene's end time; ``"none"``: in full from the
    first solve.

``[gravity]``
    ``g`` [3] m/s² (default [0, 0, −9.81]), ``ramp``, ``ramp_time``.

``[[load]]``
    ``type = "force"``: ``name``, ``nodes``, ``body``, ``force`` [3] N (the total, spread
    over the nodes), ``distribution`` = ``"uniform"`` (equal shares, default) | ``"area"``
    (by lumped surface area), ``ramp``, ``ramp_time``.  ``type = "pressure"``: ``name``,
    ``nodes``, ``body``, ``pressure`` [Pa] (> 0 pushes inward) on the boundary triangles
    whose three nodes are selected (a dead load, :func:`tissuejax.terms.pressure_forces`),
    ``ramp``, ``ramp_time``.

``[[tool]]`` (rigid, frictionless penalty contact; its reaction force is recorded every frame)
    ``name``; ``shape`` = ``"sphere"`` (``radius``) | ``"plane"`` (``normal``) |
    ``"capsule"`` (``radius``, ``length``, ``axis`` of the segment) | ``"flat_punch"``
    (``radius``, ``height`` (default = radius), ``axis`` = pressing direction) |
    ``"box_punch"`` (``half_extents`` [3], ``axes`` [3][3] rows, default identity); a plane
    normal or punch axis defaults to the trajectory's direction.
    ``contact`` = {``stiffness`` (required; [Pa/m] with ``area_weighted = true``, the
    default, else [N/m]), ``eps`` [m] = 1e-4 (smooth onset), ``nodes`` = "surface",
    ``body``}.  ``trajectory`` moves the tool's reference point (sphere/punch/box centre,
    plane point, capsule mid-point): ``{type = "indent", start, direction, depth, t_load =
    1, t_hold = 0, t_unload = t_load}`` | ``{type = "linear", start, velocity [m/s], t_end
    [s]}`` | ``{type = "constant", position}`` | ``{type = "keyframes", times [s], positions
    [[3], ...]}``.

``[solver]``
    ``type`` = ``"static"`` (kinds static and quasistatic) | ``"implicit"`` (default for
    dynamic) | ``"explicit"`` | ``"ode"``.  Newton settings (static, implicit): ``method``
    ("newton" | "modified"), ``refresh``, ``linear`` ("cg" | "sor" | "direct"), ``precond``
    (one of ``solvers.linear.PRECONDITIONERS``: "block_jacobi", "jacobi", "none", "amg", "lu"), ``operator`` ("assembled" |
    "matrix_free"), ``rtol``, ``atol`` [N], ``max_iter``, ``lin_rtol``, ``lin_maxiter``,
    ``forcing``, ``omega``, ``omega_min``, ``line_search``, ``project`` (PSD-projected
    element Hessians, default true), ``sor_omega`` (see
    :class:`~tissuejax.solvers.newton.NewtonOptions`).  static: ``load_steps`` = 1, ``halvings``
    = 6 (a failed increment is retried as two halves, recursively).  quasistatic:
    ``n_steps`` = 20 or ``times`` [s], ``duration`` [s] (default the latest trajectory end,
    else 1), ``load_steps`` (for the first equilibrium), ``halvings`` = 4.  implicit:
    ``dt`` [s] = 1/60, ``duration`` [s] = 1, ``alpha`` [1/s], ``beta`` [s], ``baraff_witkin``,
    ``halvings`` = 4.  explicit: ``dt`` [s] or ``"auto"`` (``safety`` × the stable step,
    safety = 0.9), ``duration``, ``alpha``, ``beta``, ``scheme`` ("symplectic" |
    "forward"); a dt above the stability bound 2/ω_max is refused.  ode (diffrax): ``dt``
    [s] (the output interval; steps are adaptive), ``duration``, ``alpha``, ``beta``,
    ``method`` ("tsit5" | "dopri5" | "kvaerno5"), ``rtol``, ``atol``, ``max_steps``.

``[output]``
    ``every`` = 1 (a frame every n steps; the last step always), ``xdmf`` = true, ``hdf5``
    = true, ``plot`` = true, ``positions`` = true (positions in the HDF5 file), ``probes``
    = [{``name``, ``type``, ``nodes`` | ``point``, ``body``, ``component`` = "xyz" | "x" |
    "y" | "z" | "norm", ``term``}, ...]: ``mean_displacement`` (mean u over the nodes [m]),
    ``max_displacement`` (largest ‖u‖, or the signed component of largest magnitude [m]),
    ``point_displacement`` (u of the node nearest to ``point`` [m]), ``reaction`` (Σ ∂E/∂x
    over the nodes: the force the supports apply to the body [N]), ``energy`` (of ``term``,
    default the total [J]).

Outputs of :func:`run_scene` in its directory: ``frames.xdmf`` + ``frames.h5`` (ParaView;
displacement ``u`` and, with tools, ``contact_force`` per node), ``results.h5``
(:func:`tissuejax.results.write_results` schema: positions, tool forces and positions,
per-frame solver statistics, probes, parameters, the scene text, the status), ``plot.png``
(tool force against indentation depth, else the first probe against time or load) and, when
a run diverges or is interrupted, ``state.h5`` (:func:`tissuejax.results.save_state`).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import os
import time
import tomllib
import warnings
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .errors import SceneError
from . import io as tio
from . import mesh as tmesh
from . import results, terms, tools
from .mesh import Mesh, MeshError
from .models import fem, springs
from .solvers import dynamic, linear, newton, static
from .solvers import system as sysm
from .solvers.static import SolverError

__all__ = [
    "SceneError",
    "Scene",
    "SceneInfo",
    "MeshSpec",
    "MaterialSpec",
    "SpringSpec",
    "BodySpec",
    "Selector",
    "Ramp",
    "ConstraintSpec",
    "GravitySpec",
    "LoadSpec",
    "ContactSpec",
    "TrajectorySpec",
    "ToolSpec",
    "SolverSpec",
    "ProbeSpec",
    "OutputSpec",
    "Built",
    "BuiltBody",
    "BuiltTool",
    "Probe",
    "Drive",
    "load_scene",
    "parse_scene",
    "apply_overrides",
    "build",
    "run_scene",
    "builtin",
    "builtin_path",
    "list_builtin",
    "SolverError",
]


# ========================================================================================
# Schema: the valid keys of every table (also the reference the error messages list)
SCENE_KINDS = ("static", "quasistatic", "dynamic")
SOLVER_TYPES = ("static", "implicit", "explicit", "ode")
KIND_SOLVERS = {"static": ("static",), "quasistatic": ("static",), "dynamic": ("implicit", "explicit", "ode")}
RAMPS = ("load", "time", "none")
COMPONENTS = ("xyz", "x", "y", "z", "norm")

TOP_KEYS = ("scene", "body", "constraint", "gravity", "load", "tool", "solver", "output")
SCENE_KEYS = ("name", "description", "kind")
BODY_KEYS = ("name", "mesh", "model", "law", "material", "springs", "dtype")
MATERIAL_KEYS = ("E", "nu", "rho", "regions")
REGION_KEYS = ("E", "nu", "rho")
SPRING_KEYS = ("k", "c", "dmax", "beta", "k3")
SPRING_LAW_PARAMS = {"hyperbolic": ("dmax",), "exponential": ("beta",), "polynomial": ("k3",)}
FILE_KEYS = ("file", "region_names", "node_sets")
LAYER_KEYS = ("name", "thickness", "cells")
BOX_KEYS = ("min", "max")
RAMP_KEYS = ("ramp", "ramp_time")
CONSTRAINT_KEYS = {
    "fixed": ("type", "nodes", "body", "components"),
    "displacement": ("type", "nodes", "body", "components", "value") + RAMP_KEYS,
}
GRAVITY_KEYS = ("g",) + RAMP_KEYS
LOAD_KEYS = {
    "force": ("type", "name", "nodes", "body", "force", "distribution") + RAMP_KEYS,
    "pressure": ("type", "name", "nodes", "body", "pressure") + RAMP_KEYS,
}
SHAPE_KEYS = {
    "sphere": ("radius",),
    "plane": ("normal",),
    "capsule": ("radius", "length", "axis"),
    "flat_punch": ("radius", "height", "axis"),
    "box_punch": ("half_extents", "axes"),
}
TOOL_KEYS = ("name", "shape", "contact", "trajectory")
CONTACT_KEYS = ("stiffness", "eps", "area_weighted", "nodes", "body")
TRAJECTORY_KEYS = {
    "indent": ("type", "start", "direction", "depth", "t_load", "t_hold", "t_unload"),
    "linear": ("type", "start", "velocity", "t_end"),
    "constant": ("type", "position"),
    "keyframes": ("type", "times", "positions"),
}
NEWTON_KEYS = (
    "method", "refresh", "linear", "precond", "operator", "rtol", "atol", "max_iter",
    "lin_rtol", "lin_maxiter", "forcing", "omega", "omega_min", "line_search", "project", "sor_omega",
    "lu_refresh_iters", "lu_corotate",
)
SOLVER_KEYS = {
    "static": ("type",) + NEWTON_KEYS + ("load_steps", "halvings"),
    "quasistatic": ("type",) + NEWTON_KEYS + ("load_steps", "halvings", "n_steps", "times", "duration"),
    "implicit": ("type",) + NEWTON_KEYS + ("dt", "duration", "alpha", "beta", "baraff_witkin", "halvings"),
    "explicit": ("type", "dt", "safety", "duration", "alpha", "beta", "scheme"),
    "ode": ("type", "dt", "duration", "alpha", "beta", "method", "rtol", "atol", "max_steps"),
}
OUTPUT_KEYS = ("every", "xdmf", "hdf5", "plot", "positions", "probes")
PROBE_KEYS = {
    "mean_displacement": ("name", "type", "nodes", "body", "component"),
    "max_displacement": ("name", "type", "nodes", "body", "component"),
    "point_displacement": ("name", "type", "point", "body", "component"),
    "reaction": ("name", "type", "nodes", "body", "component"),
    "energy": ("name", "type", "term"),
}
ODE_METHODS = ("tsit5", "dopri5", "kvaerno5")

#: output file names inside the run directory
FILES = {"xdmf": "frames.xdmf", "xdmf_data": "frames.h5", "results": "results.h5", "plot": "plot.png", "state": "state.h5"}
#: the run files in publish order (tissuejax.results.RunFolder): the frames' data before their
#: index, results.h5 (the entry: present only when the whole set is one run's) last
RUN_FILES = (FILES["xdmf_data"], FILES["xdmf"], FILES["plot"], FILES["state"], FILES["results"])


# ========================================================================================
# Low-level validation helpers
_REQUIRED = object()


def _show(v: Any) -> str:
    if isinstance(v, dict):
        return "a table"
    if isinstance(v, list):
        return f"a list {v!r}" if len(repr(v)) < 60 else "a list"
    return f"{v!r} ({type(v).__name__})"


def _closest(word: str, options: Sequence[str]) -> str | None:
    low = {o.lower(): o for o in options}
    hit = difflib.get_close_matches(word.lower(), list(low), n=1, cutoff=0.6)
    return low[hit[0]] if hit else None


def _unknown_key_message(key: str, path: str, valid: Sequence[str]) -> str:
    full = f"{path}.{key}" if path else key
    close = _closest(key, valid)
    hint = f"; did you mean {close!r}?" if close else "."
    where = f"in {path}" if path else "at the top level"
    return f"unknown key {full!r}{hint} Valid keys {where}: {', '.join(valid)}"


def _choice_message(path: str, value: Any, choices: Sequence[str]) -> str:
    close = _closest(str(value), choices) if isinstance(value, str) else None
    hint = f" (did you mean {close!r}?)" if close else ""
    return f"{path} must be one of {', '.join(repr(c) for c in choices)}; got {_show(value)}{hint}"


class _Table:
    """A TOML table under validation: unknown keys are rejected on construction; ``get``
    converts and checks one key (its path is ``<path>.<key>``)."""

    def __init__(self, data: Any, path: str, keys: Sequence[str]):
        if not isinstance(data, dict):
            raise SceneError(f"{path or 'the scene'} must be a table, got {_show(data)}")
        for k in data:
            if k not in keys:
                raise SceneError(_unknown_key_message(k, path, keys))
        self.data = data
        self.path = path

    def key_path(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, conv: Callable[[Any, str], Any], default: Any = _REQUIRED) -> Any:
        if key not in self.data:
            if default is _REQUIRED:
                raise SceneError(f"{self.key_path(key)} is required")
            return default
        return conv(self.data[key], self.key_path(key))

    def raw(self, key: str, default: Any = None) -> Any:
        return self.data.get(key, default)


def _interval(spec: str) -> tuple[float, float, bool, bool]:
    lo, hi = (float(p) for p in spec[1:-1].split(","))
    return lo, hi, spec[0] == "[", spec[-1] == "]"


def _interval_words(spec: str) -> str:
    lo, hi, lo_in, hi_in = _interval(spec)
    if math.isinf(hi) and not math.isinf(lo):
        return f"{'>=' if lo_in else '>'} {lo:g}"
    if math.isinf(lo) and not math.isinf(hi):
        return f"{'<=' if hi_in else '<'} {hi:g}"
    return f"in {spec}"


def _real(spec: str = "(-inf, inf)", *, allow_inf: bool = False) -> Callable[[Any, str], float]:
    """Converter: a (finite, unless ``allow_inf``) number within the interval ``spec``."""
    lo, hi, lo_in, hi_in = _interval(spec)

    def conv(v: Any, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SceneError(f"{path} must be a number, got {_show(v)}")
        v = float(v)
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            raise SceneError(f"{path} must be a finite number, got {v}")
        ok = (v >= lo if lo_in else v > lo) and (v <= hi if hi_in else v < hi)
        if not ok and not (allow_inf and math.isinf(v)):
            raise SceneError(f"{path} must be {_interval_words(spec)}, got {v:g}")
        return v

    return conv


def _integer(minimum: int | None = None) -> Callable[[Any, str], int]:
    def conv(v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SceneError(f"{path} must be an integer, got {_show(v)}")
        if minimum is not None and v < minimum:
            raise SceneError(f"{path} must be >= {minimum}, got {v}")
        return int(v)

    return conv


def _boolean(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise SceneError(f"{path} must be true or false, got {_show(v)}")
    return v


def _projection(v: Any, path: str) -> bool | str:
    if isinstance(v, bool) or v == "auto":
        return v
    raise SceneError(f"{path} must be true, false or \"auto\" (project only where the tangent is indefinite), got {_show(v)}")


def _string(v: Any, path: str) -> str:
    if not isinstance(v, str):
        raise SceneError(f"{path} must be a string, got {_show(v)}")
    return v


def _name(v: Any, path: str) -> str:
    s = _string(v, path)
    if not s or "/" in s or s.strip() != s:
        raise SceneError(f"{path} must be a non-empty name without '/' or surrounding spaces, got {s!r}")
    return s


def _choice(choices: Sequence[str]) -> Callable[[Any, str], str]:
    def conv(v: Any, path: str) -> str:
        if not isinstance(v, str) or v not in choices:
            raise SceneError(_choice_message(path, v, choices))
        return v

    return conv


def _list(v: Any, path: str, n: int | None = None, what: str = "numbers") -> list:
    if not isinstance(v, list):
        raise SceneError(f"{path} must be a list of {n if n else ''}{' ' if n else ''}{what}, got {_show(v)}")
    if n is not None and len(v) != n:
        raise SceneError(f"{path} must be a list of {n} {what}, got {len(v)} entries")
    return v


def _vector(n: int = 3, spec: str = "(-inf, inf)", *, allow_inf: bool = False) -> Callable[[Any, str], tuple[float, ...]]:
    real = _real(spec, allow_inf=allow_inf)

    def conv(v: Any, path: str) -> tuple[float, ...]:
        return tuple(real(x, f"{path}[{i}]") for i, x in enumerate(_list(v, path, n)))

    return conv


def _direction(v: Any, path: str) -> tuple[float, float, float]:
    d = _vector(3)(v, path)
    if not np.linalg.norm(d) > 0:
        raise SceneError(f"{path} must be a non-zero direction, got {list(d)}")
    return d


def _int_vector(n: int, minimum: int = 1) -> Callable[[Any, str], tuple[int, ...]]:
    integer = _integer(minimum)

    def conv(v: Any, path: str) -> tuple[int, ...]:
        return tuple(integer(x, f"{path}[{i}]") for i, x in enumerate(_list(v, path, n, "integers")))

    return conv


def _reals(spec: str = "(-inf, inf)") -> Callable[[Any, str], tuple[float, ...]]:
    real = _real(spec)

    def conv(v: Any, path: str) -> tuple[float, ...]:
        items = _list(v, path)
        if not items:
            raise SceneError(f"{path} must not be empty")
        return tuple(real(x, f"{path}[{i}]") for i, x in enumerate(items))

    return conv


def _tables(v: Any, path: str) -> list:
    """An array of tables ([[name]] or name = [{...}, ...])."""
    if isinstance(v, dict):
        raise SceneError(f"{path} must be an array of tables: write [[{path}]] (double brackets) or {path} = [{{...}}]")
    items = _list(v, path, what="tables")
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise SceneError(f"{path}[{i}] must be a table, got {_show(it)}")
    return items


def _discriminator(data: Any, path: str, key: str, choices: Sequence[str], default: str | None = None) -> str:
    if not isinstance(data, dict):
        raise SceneError(f"{path} must be a table, got {_show(data)}")
    if key not in data:
        if default is not None:
            return default
        raise SceneError(f"{path}.{key} is required: one of {', '.join(repr(c) for c in choices)}")
    return _choice(choices)(data[key], f"{path}.{key}")


def _freeze(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return tuple((k, _freeze(x)) for k, x in v.items())
    return v


# ========================================================================================
# The parsed description
@dataclasses.dataclass(frozen=True)
class SceneInfo:
    """``[scene]``: name, description, kind (static | quasistatic | dynamic)."""

    name: str
    description: str = ""
    kind: str = "static"


@dataclasses.dataclass(frozen=True)
class Selector:
    """A node selection: a node-set ``name`` (or "all"/"surface") or a box [lo, hi] [m],
    optionally restricted to one ``body``.  ``path`` is the key path, for errors."""

    name: str | None = None
    lo: tuple[float, float, float] | None = None
    hi: tuple[float, float, float] | None = None
    body: str | None = None
    path: str = ""

    def describe(self) -> str:
        what = repr(self.name) if self.name is not None else f"box {list(self.lo)}..{list(self.hi)}"
        return what + (f" of body {self.body!r}" if self.body else "")


@dataclasses.dataclass(frozen=True)
class Ramp:
    """How a prescribed quantity is applied: kind "load" | "time" | "none"; ``time`` [s] the
    ramp duration for "time" (None: the scene end time)."""

    kind: str = "load"
    time: float | None = None


@dataclasses.dataclass(frozen=True)
class MeshSpec:
    """``body.mesh``: a generator with its arguments, or a file; extra named box node sets."""

    generator: str | None
    args: tuple[tuple[str, Any], ...] = ()
    file: str | None = None
    region_names: tuple[str, ...] | None = None
    node_sets: tuple[tuple[str, Selector], ...] = ()
    path: str = ""

    @property
    def kwargs(self) -> dict[str, Any]:
        return dict(self.args)


@dataclasses.dataclass(frozen=True)
class MaterialSpec:
    """``body.material``: default E [Pa], nu, rho [kg/m³] and per-region overrides
    ``regions = ((region, ((key, value), ...)), ...)``."""

    E: float | None = None
    nu: float | None = None
    rho: float | None = None
    regions: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()
    path: str = ""


@dataclasses.dataclass(frozen=True)
class SpringSpec:
    """``body.springs``: k (None: E·l0² for the relative law), c [N·s] and the law's extra
    parameters ``extra = ((name, value), ...)``."""

    k: float | None = None
    c: float = 0.0
    extra: tuple[tuple[str, float], ...] = ()


@dataclasses.dataclass(frozen=True)
class BodySpec:
    """``[[body]]`` (see the module docstring)."""

    name: str
    mesh: MeshSpec
    model: str
    law: str
    material: MaterialSpec
    springs: SpringSpec | None = None
    dtype: str = "float64"
    path: str = ""


@dataclasses.dataclass(frozen=True)
class ConstraintSpec:
    """``[[constraint]]``: type fixed | displacement, the nodes, the components, the
    prescribed displacement ``value`` [m] and its ramp."""

    type: str
    nodes: Selector
    components: str = "xyz"
    value: tuple[float, float, float] | None = None
    ramp: Ramp = Ramp()
    path: str = ""


@dataclasses.dataclass(frozen=True)
class GravitySpec:
    """``[gravity]``: g [m/s²] and its ramp."""

    g: tuple[float, float, float] = (0.0, 0.0, -9.81)
    ramp: Ramp = Ramp()


@dataclasses.dataclass(frozen=True)
class LoadSpec:
    """``[[load]]``: a total force [N] over nodes or a pressure [Pa] on surface faces."""

    name: str
    type: str
    nodes: Selector
    force: tuple[float, float, float] | None = None
    distribution: str = "uniform"
    pressure: float | None = None
    ramp: Ramp = Ramp()
    path: str = ""


@dataclasses.dataclass(frozen=True)
class ContactSpec:
    """``tool.contact``: penalty stiffness k ([Pa/m] area weighted, else [N/m]), eps [m],
    candidate nodes."""

    stiffness: float
    eps: float = 1e-4
    area_weighted: bool = True
    nodes: Selector = Selector(name="surface")


@dataclasses.dataclass(frozen=True)
class TrajectorySpec:
    """``tool.trajectory``: type indent | linear | constant | keyframes and its values
    (positions [m], times [s], velocity [m/s])."""

    type: str
    start: tuple[float, float, float] | None = None
    direction: tuple[float, float, float] | None = None
    depth: float = 0.0
    t_load: float = 1.0
    t_hold: float = 0.0
    t_unload: float | None = None
    velocity: tuple[float, float, float] | None = None
    t_end: float | None = None
    times: tuple[float, ...] | None = None
    positions: tuple[tuple[float, float, float], ...] | None = None

    @property
    def end_time(self) -> float:
        """Time [s] after which the trajectory holds still."""
        if self.type == "indent":
            return self.t_load + self.t_hold + (self.t_load if self.t_unload is None else self.t_unload)
        if self.type == "linear":
            return float(self.t_end)
        if self.type == "keyframes":
            return float(self.times[-1])
        return 0.0

    @property
    def unit_direction(self) -> np.ndarray | None:
        """The indentation direction (unit), when the trajectory has one."""
        if self.type == "indent":
            d = np.asarray(self.direction, float)
        elif self.type == "linear":
            d = np.asarray(self.velocity, float)
        elif self.type == "keyframes":
            p = np.asarray(self.positions, float)
            rel = p - p[0]
            d = rel[int(np.argmax(np.linalg.norm(rel, axis=1)))]
        else:
            return None
        n = np.linalg.norm(d)
        return d / n if n > 0 else None


@dataclasses.dataclass(frozen=True)
class ToolSpec:
    """``[[tool]]``: shape and sizes [m], contact, trajectory."""

    name: str
    shape: str
    contact: ContactSpec
    trajectory: TrajectorySpec
    radius: float | None = None
    height: float | None = None
    length: float | None = None
    axis: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    half_extents: tuple[float, float, float] | None = None
    axes: tuple[tuple[float, float, float], ...] | None = None
    path: str = ""


@dataclasses.dataclass(frozen=True)
class SolverSpec:
    """``[solver]`` (module docstring).  ``newton`` holds the validated Newton options for
    static and implicit solvers (None for explicit/ode)."""

    type: str
    newton: newton.NewtonOptions | None = None
    load_steps: int = 1
    halvings: int = 6
    n_steps: int = 20
    times: tuple[float, ...] | None = None
    duration: float | None = None
    dt: float | None = None
    dt_auto: bool = False
    safety: float = 0.9
    alpha: float = 0.0
    beta: float = 0.0
    baraff_witkin: bool = False
    scheme: str = "symplectic"
    method: str = "tsit5"
    rtol: float = 1e-6
    atol: float = 1e-9
    max_steps: int = 100_000


@dataclasses.dataclass(frozen=True)
class ProbeSpec:
    """One ``output.probes`` entry."""

    name: str
    type: str
    nodes: Selector | None = None
    point: tuple[float, float, float] | None = None
    component: str = "xyz"
    term: str | None = None
    path: str = ""


@dataclasses.dataclass(frozen=True)
class OutputSpec:
    """``[output]``."""

    every: int = 1
    xdmf: bool = True
    hdf5: bool = True
    plot: bool = True
    positions: bool = True
    probes: tuple[ProbeSpec, ...] = ()


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene description (no arrays, nothing built).  ``text`` is the TOML
    source (with the applied ``--set`` overrides appended as comments); ``base_dir``
    resolves relative mesh paths."""

    info: SceneInfo
    bodies: tuple[BodySpec, ...]
    constraints: tuple[ConstraintSpec, ...] = ()
    gravity: GravitySpec | None = None
    loads: tuple[LoadSpec, ...] = ()
    tools: tuple[ToolSpec, ...] = ()
    solver: SolverSpec = SolverSpec("static")
    output: OutputSpec = OutputSpec()
    text: str = ""
    base_dir: str = "."

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def kind(self) -> str:
        return self.info.kind

    @property
    def end_time(self) -> float:
        """Last time of the run [s] (static scenes: the load factor 1)."""
        s = self.solver
        if self.kind == "static":
            return 1.0
        if self.kind == "quasistatic":
            return s.times[-1] if s.times else float(s.duration)
        return float(s.duration)

    @property
    def term_names(self) -> tuple[str, ...]:
        """Energy-term names the built system will have, in order."""
        names = [b.name for b in self.bodies]
        if self.gravity is not None:
            names.append("gravity")
        return tuple(names + [ld.name for ld in self.loads] + [t.name for t in self.tools])


# ========================================================================================
# Parsing
def _parse_selector(t: _Table, key: str = "nodes", default: Any = _REQUIRED, body_key: str = "body") -> Selector:
    body = t.get(body_key, _name, None) if body_key else None
    path = t.key_path(key)
    if key not in t.data:
        if default is _REQUIRED:
            raise SceneError(f"{path} is required: a node-set name, \"all\", \"surface\" or a box {{min = [x, y, z], max = [x, y, z]}}")
        return dataclasses.replace(default, body=body, path=path)
    return _selector_value(t.data[key], path, body)


def _selector_value(v: Any, path: str, body: str | None = None) -> Selector:
    if isinstance(v, str):
        return Selector(name=_name(v, path), body=body, path=path)
    if isinstance(v, dict):
        bt = _Table(v, path, BOX_KEYS)
        lo = bt.get("min", _vector(3, allow_inf=True), (-math.inf,) * 3)
        hi = bt.get("max", _vector(3, allow_inf=True), (math.inf,) * 3)
        if any(a > b for a, b in zip(lo, hi)):
            raise SceneError(f"{path}: min {list(lo)} must be <= max {list(hi)} in every component")
        return Selector(lo=lo, hi=hi, body=body, path=path)
    raise SceneError(f"{path} must be a node-set name (string) or a box {{min = [...], max = [...]}}, got {_show(v)}")


def _parse_ramp(t: _Table) -> Ramp:
    kind = t.get("ramp", _choice(RAMPS), "load")
    rt = t.get("ramp_time", _real("(0, inf)"), None)
    if rt is not None and kind != "time":
        raise SceneError(f"{t.key_path('ramp_time')} is only used with ramp = \"time\" (ramp is {kind!r})")
    return Ramp(kind, rt)


def _beam_res(v: Any, path: str) -> str | tuple[int, int, int]:
    if isinstance(v, str):
        return _choice(tuple(tmesh.BEAM_RESOLUTIONS))(v, path)
    return _int_vector(3)(v, path)


def _layers(v: Any, path: str) -> tuple[tuple[str, float, int], ...]:
    out = []
    for i, item in enumerate(_tables(v, path)):
        lt = _Table(item, f"{path}[{i}]", LAYER_KEYS)
        out.append((lt.get("name", _name), lt.get("thickness", _real("(0, inf)")), lt.get("cells", _integer(1))))
    if not out:
        raise SceneError(f"{path} must list at least one layer {{name, thickness, cells}}")
    return tuple(out)


_POS = "(0, inf)"
GENERATOR_ARGS: dict[str, dict[str, Callable[[Any, str], Any]]] = {
    "beam": {"res": _beam_res, "size": _vector(3, _POS)},
    "box": {"nx": _integer(1), "ny": _integer(1), "nz": _integer(1), "size": _vector(3, _POS), "origin": _vector(3)},
    "layered_slab": {"size_xy": _vector(2, _POS), "layers": _layers, "n_xy": _int_vector(2), "origin": _vector(3)},
    "thigh": {
        "bone_radius": _real(_POS), "outer_radius": _real(_POS), "length": _real(_POS),
        "skin_thickness": _real("[0, inf)"), "n_core": _integer(1), "n_tissue": _integer(1),
        "n_z": _integer(1), "include_bone": _boolean,
    },
    "cylinder": {"radius": _real(_POS), "height": _real(_POS), "n_xy": _integer(1), "n_z": _integer(1), "origin": _vector(3)},
}
"""generator name → {argument: converter} (the valid keys of ``body.mesh`` per generator)."""
GENERATOR_REQUIRED = {"box": ("nx", "ny", "nz"), "layered_slab": ("size_xy", "layers"), "cylinder": ("radius", "height")}
_GENERATORS: dict[str, Callable[..., Mesh]] = {
    "beam": tmesh.beam, "box": tmesh.box, "layered_slab": tmesh.layered_slab, "thigh": tmesh.thigh, "cylinder": tmesh.cylinder,
}


def _parse_node_sets(t: _Table) -> tuple[tuple[str, Selector], ...]:
    v = t.raw("node_sets")
    if v is None:
        return ()
    path = t.key_path("node_sets")
    if not isinstance(v, dict):
        raise SceneError(f"{path} must be a table {{NAME = {{min = [...], max = [...]}}}}, got {_show(v)}")
    out = []
    for name, box in v.items():
        sel = _selector_value(box, f"{path}.{name}")
        if sel.name is not None:
            raise SceneError(f"{path}.{name} must be a box {{min = [x, y, z], max = [x, y, z]}}")
        out.append((_name(name, f"{path}.{name}"), sel))
    return tuple(out)


def _parse_mesh(v: Any, path: str) -> MeshSpec:
    if not isinstance(v, dict):
        raise SceneError(f"{path} must be a table {{generator = ..., ...}} or {{file = ...}}, got {_show(v)}")
    if "file" in v and "generator" in v:
        raise SceneError(f"{path}: give either generator = ... or file = ..., not both")
    if "file" in v:
        t = _Table(v, path, FILE_KEYS)
        names = t.get("region_names", lambda x, p: tuple(_name(s, f"{p}[{i}]") for i, s in enumerate(_list(x, p, what="names"))), None)
        return MeshSpec(None, file=t.get("file", _string), region_names=names, node_sets=_parse_node_sets(t), path=path)
    if "generator" not in v:
        raise SceneError(f"{path} needs generator = one of {', '.join(repr(g) for g in GENERATOR_ARGS)}, or file = \"path\"")
    gen = _choice(tuple(GENERATOR_ARGS))(v["generator"], f"{path}.generator")
    spec = GENERATOR_ARGS[gen]
    t = _Table(v, path, ("generator",) + tuple(spec) + ("node_sets",))
    args = []
    for key, conv in spec.items():
        if t.has(key):
            args.append((key, t.get(key, conv)))
        elif key in GENERATOR_REQUIRED.get(gen, ()):
            raise SceneError(f"{t.key_path(key)} is required for generator {gen!r}")
    return MeshSpec(gen, tuple(args), node_sets=_parse_node_sets(t), path=path)


def _parse_material(v: Any, path: str, model: str) -> MaterialSpec:
    t = _Table(v, path, MATERIAL_KEYS)
    convs = {"E": _real("(0, inf)"), "nu": _real("(-1, 0.5)"), "rho": _real("(0, inf)")}
    vals = {k: t.get(k, c, None) for k, c in convs.items()}
    regions = []
    reg = t.raw("regions")
    if reg is not None:
        rpath = t.key_path("regions")
        if not isinstance(reg, dict):
            raise SceneError(f"{rpath} must be a table of region tables, e.g. [{rpath}.skin] E = 1e5")
        for rname, rv in reg.items():
            rt = _Table(rv, f"{rpath}.{rname}", REGION_KEYS)
            over = tuple((k, rt.get(k, c)) for k, c in convs.items() if rt.has(k))
            regions.append((rname, over))
    if model == "fem":
        for k in ("E", "nu", "rho"):
            if vals[k] is None and not regions:
                raise SceneError(f"{path}.{k} is required for an FEM body (or give it per region in {path}.regions)")
    elif vals["rho"] is None and not regions:
        raise SceneError(f"{path}.rho is required (the lumped nodal masses)")
    return MaterialSpec(vals["E"], vals["nu"], vals["rho"], tuple(regions), path)


def _parse_springs(v: Any, path: str, law: str, material: MaterialSpec) -> SpringSpec:
    t = _Table({} if v is None else v, path, SPRING_KEYS)
    allowed = ("k", "c") + SPRING_LAW_PARAMS.get(law, ())
    for key in t.data:
        if key not in allowed:
            raise SceneError(f"{t.key_path(key)} is not a parameter of spring law {law!r} (its parameters: {', '.join(allowed)})")
    k = t.get("k", _real("[0, inf)"), None)
    if k is None and (law != "relative" or material.E is None):
        raise SceneError(f"{path}.k is required (the relative law defaults it to E·l0² when material.E is given)")
    conv = {"dmax": _real("(0, inf)"), "beta": _real("[0, inf)"), "k3": _real("[0, inf)")}
    extra = []
    for key in SPRING_LAW_PARAMS.get(law, ()):
        extra.append((key, t.get(key, conv[key])))
    return SpringSpec(k=k, c=t.get("c", _real("[0, inf)"), 0.0), extra=tuple(extra))


def _parse_body(v: Any, i: int) -> BodySpec:
    path = f"body[{i}]"
    t = _Table(v, path, BODY_KEYS)
    model = t.get("model", _choice(("fem", "springs")), "fem")
    if model == "fem":
        law = t.get("law", _choice(fem.LAWS), "stable_neohookean")
        if t.has("springs"):
            raise SceneError(f"{path}.springs is only used with model = \"springs\"")
    else:
        law = t.get("law", _choice(tuple(springs.SPRING_LAWS)), "relative")
    mesh = t.get("mesh", _parse_mesh)
    material = t.get("material", lambda x, p: _parse_material(x, p, model))
    spr = _parse_springs(t.raw("springs"), t.key_path("springs"), law, material) if model == "springs" else None
    return BodySpec(
        name=t.get("name", _name, f"body{i}"), mesh=mesh, model=model, law=law, material=material, springs=spr,
        dtype=t.get("dtype", _choice(("float64", "float32")), "float64"), path=path,
    )


def _components(v: Any, path: str) -> str:
    s = _string(v, path)
    if not s or any(c not in "xyz" for c in s) or len(set(s)) != len(s):
        raise SceneError(f"{path} must be a non-empty subset of \"xyz\" (e.g. \"xyz\", \"z\", \"xy\"), got {s!r}")
    return "".join(c for c in "xyz" if c in s)


def _parse_constraint(v: Any, i: int) -> ConstraintSpec:
    path = f"constraint[{i}]"
    kind = _discriminator(v, path, "type", tuple(CONSTRAINT_KEYS))
    t = _Table(v, path, CONSTRAINT_KEYS[kind])
    nodes = _parse_selector(t)
    comps = t.get("components", _components, "xyz")
    if kind == "fixed":
        return ConstraintSpec("fixed", nodes, comps, path=path)
    return ConstraintSpec("displacement", nodes, comps, value=t.get("value", _vector(3)), ramp=_parse_ramp(t), path=path)


def _parse_load(v: Any, i: int) -> LoadSpec:
    path = f"load[{i}]"
    kind = _discriminator(v, path, "type", tuple(LOAD_KEYS))
    t = _Table(v, path, LOAD_KEYS[kind])
    common = dict(name=t.get("name", _name, f"load{i}"), type=kind, nodes=_parse_selector(t), ramp=_parse_ramp(t), path=path)
    if kind == "force":
        return LoadSpec(force=t.get("force", _vector(3)), distribution=t.get("distribution", _choice(("uniform", "area")), "uniform"), **common)
    return LoadSpec(pressure=t.get("pressure", _real()), **common)


def _parse_contact(v: Any, path: str) -> ContactSpec:
    t = _Table(v, path, CONTACT_KEYS)
    return ContactSpec(
        stiffness=t.get("stiffness", _real("(0, inf)")), eps=t.get("eps", _real("(0, inf)"), 1e-4),
        area_weighted=t.get("area_weighted", _boolean, True), nodes=_parse_selector(t, default=Selector(name="surface")),
    )


def _parse_trajectory(v: Any, path: str) -> TrajectorySpec:
    kind = _discriminator(v, path, "type", tuple(TRAJECTORY_KEYS))
    t = _Table(v, path, TRAJECTORY_KEYS[kind])
    if kind == "indent":
        return TrajectorySpec(
            "indent", start=t.get("start", _vector(3)), direction=t.get("direction", _direction),
            depth=t.get("depth", _real("[0, inf)")), t_load=t.get("t_load", _real(_POS), 1.0),
            t_hold=t.get("t_hold", _real("[0, inf)"), 0.0), t_unload=t.get("t_unload", _real("[0, inf)"), None),
        )
    if kind == "linear":
        return TrajectorySpec("linear", start=t.get("start", _vector(3)), velocity=t.get("velocity", _vector(3)), t_end=t.get("t_end", _real(_POS)))
    if kind == "constant":
        return TrajectorySpec("constant", start=t.get("position", _vector(3)))
    times = t.get("times", _reals("[0, inf)"))
    if any(b <= a for a, b in zip(times, times[1:])):
        raise SceneError(f"{path}.times must increase strictly, got {list(times)}")
    pos_raw = _list(t.get("positions", lambda x, p: x), t.key_path("positions"), len(times), "points [x, y, z] (one per time)")
    positions = tuple(_vector(3)(p, f"{t.key_path('positions')}[{k}]") for k, p in enumerate(pos_raw))
    return TrajectorySpec("keyframes", start=positions[0], times=times, positions=positions)


def _parse_tool(v: Any, i: int) -> ToolSpec:
    path = f"tool[{i}]"
    shape = _discriminator(v, path, "shape", tuple(SHAPE_KEYS))
    t = _Table(v, path, TOOL_KEYS + SHAPE_KEYS[shape])
    traj = t.get("trajectory", _parse_trajectory)
    kw: dict[str, Any] = {}
    if shape in ("sphere", "capsule", "flat_punch"):
        kw["radius"] = t.get("radius", _real(_POS))
    if shape == "capsule":
        kw["length"] = t.get("length", _real("[0, inf)"))
        kw["axis"] = t.get("axis", _direction)
    if shape == "flat_punch":
        kw["height"] = t.get("height", _real(_POS), kw["radius"])
        kw["axis"] = t.get("axis", _direction, None)
    if shape == "plane":
        kw["normal"] = t.get("normal", _direction, None)
    if shape == "box_punch":
        kw["half_extents"] = t.get("half_extents", _vector(3, _POS))
        if t.has("axes"):
            rows = _list(t.raw("axes"), t.key_path("axes"), 3, "rows [3]")
            kw["axes"] = tuple(_vector(3)(r, f"{t.key_path('axes')}[{k}]") for k, r in enumerate(rows))
    for key in ("axis", "normal"):
        if key in kw and kw[key] is None:
            if traj.unit_direction is None:
                raise SceneError(f"{path}.{key} is required: the {traj.type!r} trajectory has no direction to default it to")
            kw[key] = tuple(float(c) for c in traj.unit_direction)
    return ToolSpec(name=t.get("name", _name, f"tool{i}"), shape=shape, contact=t.get("contact", _parse_contact), trajectory=traj, path=path, **kw)


def _newton_options(t: _Table, defaults: Mapping[str, Any]) -> newton.NewtonOptions:
    convs = {
        "method": _choice(("newton", "modified")), "refresh": _integer(1), "linear": _choice(("cg", "sor", "direct")),
        "precond": _choice(linear.PRECONDITIONERS), "operator": _choice(("assembled", "matrix_free")),
        "rtol": _real("[0, inf)"), "atol": _real("[0, inf)"), "max_iter": _integer(1), "lin_rtol": _real("(0, 1)"),
        "lin_maxiter": _integer(1), "forcing": _boolean, "omega": _real("(0, 1]"), "omega_min": _real("(0, 1]"),
        "line_search": _boolean, "project": _projection, "sor_omega": _real("(0, 2)"),
        "lu_refresh_iters": _integer(0), "lu_corotate": _boolean,
    }
    kw = dict(defaults)
    kw.update({k: t.get(k, c) for k, c in convs.items() if t.has(k)})
    try:
        return newton.NewtonOptions(**kw)
    except ValueError as err:
        raise SceneError(f"{t.path}: {err}") from None


def _parse_solver(v: Any, kind: str) -> SolverSpec:
    path = "solver"
    v = {} if v is None else v
    stype = _discriminator(v, path, "type", SOLVER_TYPES, KIND_SOLVERS[kind][0])
    if stype not in KIND_SOLVERS[kind]:
        raise SceneError(f"solver.type = {stype!r} does not fit scene.kind = {kind!r}; use {' or '.join(repr(s) for s in KIND_SOLVERS[kind])}")
    keyset = "quasistatic" if kind == "quasistatic" else stype
    t = _Table(v, path, SOLVER_KEYS[keyset])
    pos, nonneg = _real(_POS), _real("[0, inf)")
    if stype == "static":
        out = dict(type="static", newton=_newton_options(t, {}), load_steps=t.get("load_steps", _integer(1), 1))
        if kind == "quasistatic":
            if t.has("times") and (t.has("n_steps") or t.has("duration")):
                raise SceneError("solver.times lists the quasistatic times; do not combine it with n_steps or duration")
            times = t.get("times", _reals("[0, inf)"), None)
            if times is not None and any(b <= a for a, b in zip(times, times[1:])):
                raise SceneError(f"solver.times must increase strictly, got {list(times)}")
            out.update(times=times, n_steps=t.get("n_steps", _integer(1), 20), duration=t.get("duration", pos, None),
                       halvings=t.get("halvings", _integer(0), 4))
        else:
            out["halvings"] = t.get("halvings", _integer(0), 6)
        return SolverSpec(**out)
    common = dict(type=stype, duration=t.get("duration", pos, 1.0), alpha=t.get("alpha", nonneg, 0.0), beta=t.get("beta", nonneg, 0.0))
    if stype == "implicit":
        return SolverSpec(
            newton=_newton_options(t, {"max_iter": 10, "rtol": 1e-6}), dt=t.get("dt", pos, 1.0 / 60.0),
            baraff_witkin=t.get("baraff_witkin", _boolean, False), halvings=t.get("halvings", _integer(0), 4), **common,
        )
    if stype == "explicit":
        raw_dt = t.raw("dt", "auto")
        if isinstance(raw_dt, str) and raw_dt != "auto":
            raise SceneError(f"solver.dt must be a time step in seconds or \"auto\", got {raw_dt!r}")
        auto = raw_dt == "auto"
        dt = None if auto else pos(raw_dt, "solver.dt")
        return SolverSpec(dt=dt, dt_auto=auto, safety=t.get("safety", _real("(0, 1]"), 0.9),
                          scheme=t.get("scheme", _choice(("symplectic", "forward")), "symplectic"), **common)
    return SolverSpec(
        dt=t.get("dt", pos, 1.0 / 60.0), method=t.get("method", _choice(ODE_METHODS), "tsit5"),
        rtol=t.get("rtol", pos, 1e-6), atol=t.get("atol", pos, 1e-9), max_steps=t.get("max_steps", _integer(1), 100_000), **common,
    )


def _parse_probe(v: Any, i: int) -> ProbeSpec:
    path = f"output.probes[{i}]"
    kind = _discriminator(v, path, "type", tuple(PROBE_KEYS))
    t = _Table(v, path, PROBE_KEYS[kind])
    name = t.get("name", _name)
    if kind == "energy":
        return ProbeSpec(name, kind, term=t.get("term", _name, None), component="norm", path=path)
    comp = t.get("component", _choice(COMPONENTS), "xyz")
    if kind == "point_displacement":
        return ProbeSpec(name, kind, point=t.get("point", _vector(3)), nodes=Selector(name="all", body=t.get("body", _name, None), path=path),
                         component=comp, path=path)
    return ProbeSpec(name, kind, nodes=_parse_selector(t), component=comp, path=path)


def _parse_output(v: Any) -> OutputSpec:
    t = _Table({} if v is None else v, "output", OUTPUT_KEYS)
    probes = tuple(_parse_probe(p, i) for i, p in enumerate(t.get("probes", _tables, [])))
    return OutputSpec(
        every=t.get("every", _integer(1), 1), xdmf=t.get("xdmf", _boolean, True), hdf5=t.get("hdf5", _boolean, True),
        plot=t.get("plot", _boolean, True), positions=t.get("positions", _boolean, True), probes=probes,
    )


def _unique(names: Iterable[tuple[str, str]], what: str) -> None:
    seen: dict[str, str] = {}
    for name, path in names:
        if name in seen:
            raise SceneError(f"{path}.name = {name!r} is already used by {seen[name]}; {what} must have unique names")
        seen[name] = path


def _cross_check(scene: Scene) -> None:
    """Checks across sections that need no mesh: unique names, body references, the
    quasistatic time range, what an ODE scene can drive."""
    named = [(b.name, b.path) for b in scene.bodies] + [(ld.name, ld.path) for ld in scene.loads] + [(t.name, t.path) for t in scene.tools]
    if scene.gravity is not None:
        named.insert(len(scene.bodies), ("gravity", "[gravity]"))
    _unique(named, "bodies, loads and tools (they name the energy terms)")
    bodies = [b.name for b in scene.bodies]

    def check_body(sel: Selector | None) -> None:
        if sel is not None and sel.body is not None and sel.body not in bodies:
            close = _closest(sel.body, bodies)
            raise SceneError(f"{sel.path}: unknown body {sel.body!r}{f' (did you mean {close!r}?)' if close else ''}; bodies: {', '.join(bodies)}")

    for c in scene.constraints:
        check_body(c.nodes)
    for ld in scene.loads:
        check_body(ld.nodes)
    for tl in scene.tools:
        check_body(tl.contact.nodes)
    for b in scene.bodies:
        for _, sel in b.mesh.node_sets:
            check_body(sel)
    probes = scene.output.probes
    reserved = {"load_factor"} | {f"{t.name}_{s}" for t in scene.tools for s in ("depth", "force")}
    _unique([(p.name, p.path) for p in probes], "probes")
    for p in probes:
        check_body(p.nodes)
        if p.name in reserved:
            raise SceneError(f"{p.path}.name = {p.name!r} is reserved for a recorded output; choose another name")
        if p.type == "energy" and p.term is not None and p.term not in scene.term_names:
            close = _closest(p.term, scene.term_names)
            raise SceneError(f"{p.path}.term: unknown energy term {p.term!r}{f' (did you mean {close!r}?)' if close else ''}; terms: {', '.join(scene.term_names)}")
    s = scene.solver
    if s.type == "ode":
        for tl in scene.tools:
            if tl.trajectory.type != "constant":
                raise SceneError(f"{tl.path}.trajectory: an ode scene keeps the parameters fixed, so tools cannot move; use solver.type = \"implicit\" or \"explicit\", or a constant trajectory")
        for ld in list(scene.loads) + ([scene.gravity] if scene.gravity else []):
            if ld.ramp.kind == "time":
                where = getattr(ld, "path", "[gravity]")
                raise SceneError(f"{where}.ramp = \"time\" is not supported by an ode scene (its loads are constant); use solver.type = \"implicit\"")


def parse_scene(raw: Mapping[str, Any], *, text: str = "", base_dir: str | os.PathLike = ".", default_name: str = "scene") -> Scene:
    """Validate a TOML document (already parsed into a dict) into a :class:`Scene`.
    Raises :class:`SceneError` naming the key path of the first problem."""
    from .lem import scene as _lem_scene  # a body with model = "lem": the long-element scene keys

    if _lem_scene.is_lem(raw):
        return _lem_scene.parse_scene(raw, text=text, base_dir=base_dir, default_name=default_name)
    top = _Table(dict(raw), "", TOP_KEYS)
    st = _Table(top.raw("scene", {}), "scene", SCENE_KEYS)
    info = SceneInfo(st.get("name", _name, default_name), st.get("description", _string, ""), st.get("kind", _choice(SCENE_KINDS), "static"))
    bodies = tuple(_parse_body(b, i) for i, b in enumerate(top.get("body", _tables)))
    if not bodies:
        raise SceneError("the scene needs at least one [[body]]")
    dtypes = {b.dtype for b in bodies}
    if len(dtypes) > 1:
        raise SceneError(f"all bodies must use the same dtype (one system), got {sorted(dtypes)}")
    gravity = None
    tools_ = tuple(_parse_tool(tl, i) for i, tl in enumerate(top.get("tool", _tables, [])))
    solver = _parse_solver(top.raw("solver"), info.kind)
    if info.kind == "quasistatic" and solver.times is None and solver.duration is None:
        end = max((t.trajectory.end_time for t in tools_), default=0.0)
        solver = dataclasses.replace(solver, duration=end if end > 0 else 1.0)
    if top.has("gravity"):
        gt = _Table(top.raw("gravity"), "gravity", GRAVITY_KEYS)
        gravity = GravitySpec(gt.get("g", _vector(3), (0.0, 0.0, -9.81)), _parse_ramp(gt))
    scene = Scene(
        info=info,
        bodies=bodies,
        constraints=tuple(_parse_constraint(c, i) for i, c in enumerate(top.get("constraint", _tables, []))),
        gravity=gravity,
        loads=tuple(_parse_load(ld, i) for i, ld in enumerate(top.get("load", _tables, []))),
        tools=tools_,
        solver=solver,
        output=_parse_output(top.raw("output")),
        text=text,
        base_dir=str(base_dir),
    )
    _cross_check(scene)
    return scene


# ----------------------------------------------------------------------------------------
# --set overrides
def _override_value(text: str) -> Any:
    """A TOML value (number, bool, string in quotes, list, inline table); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A copy of the TOML dict with ``key.path=value`` overrides applied, e.g.
    ``body.0.mesh.res=base`` or ``solver.dt=0.01`` (integers index arrays of tables; missing
    tables are created; the value is parsed as TOML, a bare word as a string)."""
    out = copy.deepcopy(dict(raw))
    for item in overrides:
        if "=" not in item:
            raise SceneError(f"--set {item!r}: expected KEY=VALUE, e.g. body.0.mesh.res=base")
        key, value = (s.strip() for s in item.split("=", 1))
        parts = key.split(".")
        if not key or any(not p for p in parts):
            raise SceneError(f"--set {item!r}: the key must be a dotted path such as solver.dt or body.0.mesh.res")
        node: Any = out
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            where = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise SceneError(f"--set {item!r}: {'.'.join(parts[:depth]) or 'the scene'} is an array of {len(node)} tables; index it with 0..{len(node) - 1}")
                idx: Any = int(part)
            elif isinstance(node, dict):
                idx = part
                if not last and part not in node:
                    node[part] = {}
            else:
                raise SceneError(f"--set {item!r}: {'.'.join(parts[:depth])} is a value, not a table")
            if last:
                node[idx] = _override_value(value)
            else:
                node = node[idx]
                if not isinstance(node, (dict, list)):
                    raise SceneError(f"--set {item!r}: {where} is a value, not a table")
    return out


def _looks_like_path(source: Any) -> bool:
    if isinstance(source, os.PathLike):
        return True
    return isinstance(source, str) and "\n" not in source and (source.endswith(".toml") or Path(source).is_file())


def load_scene(source: str | os.PathLike, overrides: Sequence[str] = ()) -> Scene:
    """Parse and validate a scene: ``source`` is a path to a ``.toml`` file or the TOML text
    itself; ``overrides`` are ``key=value`` strings (:func:`apply_overrides`)."""
    if _looks_like_path(source):
        path = Path(source)
        if not path.is_file():
            raise SceneError(f"scene file not found: {path}")
        text, base, name, where = path.read_text(encoding="utf-8"), path.resolve().parent, path.stem, str(path)
    else:
        text, base, name, where = str(source), Path.cwd(), "scene", "scene text"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{where}: invalid TOML: {err}") from None
    raw = apply_overrides(raw, overrides)
    if overrides:
        text = text.rstrip("\n") + "\n\n# overrides applied (tissuejax run --set):\n" + "".join(f"#   {o}\n" for o in overrides)
    return parse_scene(raw, text=text, base_dir=base, default_name=name)


def list_builtin() -> list[str]:
    """Names of the built-in scenes shipped in ``tissuejax/scenes``."""
    root = resources.files("tissuejax") / "scenes"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def builtin_path(name: str) -> Path:
    """Path of a built-in scene file; unknown names list the valid ones."""
    names = list_builtin()
    if name not in names:
        close = _closest(name, names)
        raise SceneError(f"unknown built-in scene {name!r}{f' (did you mean {close!r}?)' if close else ''}; built-in scenes: {', '.join(names)}")
    return Path(str(resources.files("tissuejax") / "scenes" / f"{name}.toml"))


def builtin(name: str, overrides: Sequence[str] = ()) -> Scene:
    """Load the built-in scene ``name`` (see :func:`list_builtin`) with optional overrides."""
    return load_scene(builtin_path(name), overrides)


# ========================================================================================
# Building
@dataclasses.dataclass(frozen=True, eq=False)
class BuiltBody:
    """A body placed in the system: its mesh, node range [offset, offset + n_nodes)."""

    name: str
    mesh: Mesh
    offset: int
    model: str
    law: str

    @property
    def n_nodes(self) -> int:
        return self.mesh.n_nodes

    @property
    def nodes(self) -> np.ndarray:
        """Global node indices of this body."""
        return np.arange(self.offset, self.offset + self.n_nodes)


@dataclasses.dataclass(frozen=True, eq=False)
class BuiltTool:
    """A tool in the system: its term name, trajectory, candidate nodes (global) and weights,
    and the unit indentation direction (None without one)."""

    name: str
    trajectory: tools.Trajectory
    nodes: np.ndarray
    weights: np.ndarray
    direction: np.ndarray | None
    start: np.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class Drive:
    """The time dependence of a scene (a PyTree passed into the compiled functions): the
    Dirichlet targets, the load ramps and the tool trajectories.

    x_rest (N,3) [m]; owner (N,3) int32: index of the displacement constraint prescribing a
    DOF (K = none); disp (K+1,3) [m] prescribed displacements (last row 0); trajectories one
    per tool.  Static: disp_ramps ((kind, T) per displacement), load_ramps ((term, kind, T)),
    tool_names."""

    x_rest: jax.Array
    owner: jax.Array
    disp: jax.Array
    trajectories: tuple
    disp_ramps: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    load_ramps: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    tool_names: tuple = dataclasses.field(default=(), metadata=dict(static=True))

    def params_at(self, params: Mapping, t, s) -> dict:
        """Parameters at time t [s] and load factor s: ramped loads, tools on their trajectories."""
        out = dict(params)
        for name, kind, T in self.load_ramps:
            f = _ramp_factor(kind, T, t, s)
            out[name] = {k: v * f for k, v in params[name].items()}
        for name, traj in zip(self.tool_names, self.trajectories):
            p = dict(params[name])
            p["tool"] = tools.tool_at(p["tool"], traj, t)
            out[name] = p
        return out

    def targets_at(self, t, s) -> jax.Array:
        """Dirichlet targets x_fixed (N,3) [m] at time t and load factor s."""
        if not self.disp_ramps:
            return self.x_rest
        f = jnp.stack([jnp.asarray(_ramp_factor(k, T, t, s), self.x_rest.dtype) for k, T in self.disp_ramps] + [jnp.zeros((), self.x_rest.dtype)])
        comp = jnp.arange(3)[None, :]
        return self.x_rest + self.disp[self.owner, comp] * f[self.owner]


def _ramp_factor(kind: str, T: float, t, s):
    if kind == "none":
        return 1.0
    if kind == "load":
        return s
    return jnp.clip(t / T, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class _Sliced:
    """An energy (or Hessian hook) of a body that owns nodes [start, stop) of a larger system."""

    fn: Callable
    start: int
    stop: int
    hessian: bool = False

    def __call__(self, x, body, params, *args):
        return self.fn(x[self.start : self.stop], body, params, *args)


def _offset_term(term: terms.Term, start: int, n: int) -> terms.Term:
    conn = None if term.conn is None else np.where(np.asarray(term.conn) >= 0, np.asarray(term.conn) + start, -1)
    hess = None if term.hessian is None else _Sliced(term.hessian, start, start + n, True)
    return terms.Term(term.name, _Sliced(term.energy, start, start + n), term.body, hessian=hess, conn=conn, linear=term.linear, load=term.load)


def _scene_error(path: str, err: Exception) -> SceneError:
    if isinstance(err, KeyError) and err.args:
        msg = str(err.args[0])
    elif isinstance(err, OSError):  # "mesh file not found: P", not "[Errno 2] mesh file not found: P: 'P'"
        msg = tio.os_error_text(err)
    else:
        msg = str(err)
    return SceneError(f"{path}: {msg}")


def _make_mesh(spec: MeshSpec, base_dir: str) -> Mesh:
    try:
        if spec.file is not None:
            p = Path(spec.file)
            p = p if p.is_absolute() else Path(base_dir) / p
            mesh = tio.read_mesh(p, region_names=list(spec.region_names) if spec.region_names else None)
        else:
            mesh = _GENERATORS[spec.generator](**spec.kwargs)
    except (MeshError, KeyError, ValueError, FileNotFoundError, TypeError) as err:
        raise _scene_error(spec.path, err) from None
    extra = {}
    for name, sel in spec.node_sets:
        ids = _box_nodes(mesh.nodes, sel)
        if ids.size == 0:
            raise SceneError(f"{sel.path}: the box selects no node of this mesh (bounding box {mesh.nodes.min(0).round(6).tolist()}..{mesh.nodes.max(0).round(6).tolist()})")
        extra[name] = ids
    return mesh.with_node_sets(**extra) if extra else mesh


def _box_nodes(X: np.ndarray, sel: Selector) -> np.ndarray:
    tol = 1e-9 * max(float(np.linalg.norm(X.max(0) - X.min(0))), 1e-12)
    lo, hi = np.asarray(sel.lo) - tol, np.asarray(sel.hi) + tol
    return np.nonzero(np.all((X >= lo) & (X <= hi), axis=1))[0]


def _select(bodies: Sequence[BuiltBody], sel: Selector) -> np.ndarray:
    """Global node indices selected by ``sel`` (errors name the selector's key path)."""
    pool = [b for b in bodies if sel.body is None or b.name == sel.body]
    if sel.name is None:
        ids = np.concatenate([_box_nodes(b.mesh.nodes, sel) + b.offset for b in pool])
        if ids.size == 0:
            boxes = "; ".join(f"{b.name}: {b.mesh.nodes.min(0).round(6).tolist()}..{b.mesh.nodes.max(0).round(6).tolist()}" for b in pool)
            raise SceneError(f"{sel.path}: the box {list(sel.lo)}..{list(sel.hi)} selects no node (bounding boxes {boxes})")
        return ids
    if sel.name == "all":
        return np.concatenate([b.nodes for b in pool])
    if sel.name == "surface":
        return np.concatenate([b.mesh.surface_nodes() + b.offset for b in pool])
    hits = [b for b in pool if sel.name in b.mesh.node_sets]
    if not hits:
        available = sorted({k for b in pool for k in b.mesh.node_sets} | {"all", "surface"})
        close = _closest(sel.name, available)
        raise SceneError(f"{sel.path}: unknown node set {sel.name!r}{f' (did you mean {close!r}?)' if close else ''}; available: {', '.join(available)}")
    if len(hits) > 1:
        raise SceneError(f"{sel.path}: node set {sel.name!r} exists in bodies {[b.name for b in hits]}; add body = \"...\" to choose one")
    b = hits[0]
    ids = np.asarray(b.mesh.node_sets[sel.name], dtype=np.int64)
    if ids.size == 0:
        raise SceneError(f"{sel.path}: node set {sel.name!r} of body {b.name!r} is empty")
    return ids + b.offset


def _combine(bodies: Sequence[BuiltBody]) -> Mesh:
    """One mesh of all bodies (for the outputs): nodes concatenated, region and node-set
    names prefixed ``body/`` when there are several bodies."""
    if len(bodies) == 1:
        return bodies[0].mesh
    names, regions, sets = [], [], {}
    for b in bodies:
        regions.append(b.mesh.regions + len(names))
        names.extend(f"{b.name}/{r}" for r in b.mesh.region_names)
        sets.update({f"{b.name}/{k}": v + b.offset for k, v in b.mesh.node_sets.items()})
    cat = lambda f: np.concatenate([getattr(b.mesh, f) + b.offset for b in bodies])  # noqa: E731
    return Mesh(
        nodes=np.concatenate([b.mesh.nodes for b in bodies]), tets=cat("tets"), surface=cat("surface"), edges=cat("edges"),
        regions=np.concatenate(regions).astype(np.int32), region_names=tuple(names), node_sets=sets,
    )


def _region_values(mat: MaterialSpec, key: str, mesh: Mesh) -> float | dict[str, float] | None:
    """Scalar default, or {region: value} with the per-region overrides (every region needs one)."""
    over = {}
    for rname, vals in mat.regions:
        if rname not in mesh.region_names:
            close = _closest(rname, mesh.region_names)
            raise SceneError(f"{mat.path}.regions.{rname}: the mesh has no region {rname!r}{f' (did you mean {close!r}?)' if close else ''}; regions: {', '.join(mesh.region_names)}")
        over.update({rname: v for k, v in vals if k == key})
    default = getattr(mat, key)
    if not over:
        return default
    out = {}
    used = {mesh.region_names[k] for k in np.unique(mesh.regions)}
    for r in mesh.region_names:
        if r not in used:  # a named region without elements (e.g. thigh(include_bone=False))
            continue
        if r in over:
            out[r] = over[r]
        elif default is not None:
            out[r] = default
        else:
            raise SceneError(f"{mat.path}: no {key} for region {r!r}; give {mat.path}.{key} or {mat.path}.regions.{r}.{key}")
    return out


def _per_tet(value: float | dict[str, float], mesh: Mesh) -> np.ndarray:
    if isinstance(value, dict):
        table = np.asarray([value.get(r, np.nan) for r in mesh.region_names])
        return table[mesh.regions]
    return np.full(mesh.n_tets, float(value))


def _lumped_mass(mesh: Mesh, rho: np.ndarray) -> np.ndarray:
    """m_a = Σ_e ρ_e V_e / 4 [kg] (the same lumping as :func:`fem.lumped_mass`)."""
    m = np.zeros(mesh.n_nodes)
    np.add.at(m, mesh.tets.ravel(), np.repeat(rho * mesh.volumes() / 4.0, 4))
    return m


def _cast(tree: Any, dtype) -> Any:
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def _body_term(spec: BodySpec, b: BuiltBody, n_total: int, dtype) -> tuple[terms.Term, Any, np.ndarray]:
    """The energy term, its parameters and the lumped nodal masses (n,) [kg] of one body."""
    mesh, mat = b.mesh, spec.material
    rho = _region_values(mat, "rho", mesh)
    if rho is None:
        raise SceneError(f"{mat.path}.rho is required (the lumped nodal masses)")
    mass = _lumped_mass(mesh, _per_tet(rho, mesh))
    try:
        if spec.model == "fem":
            E, nu = _region_values(mat, "E", mesh), _region_values(mat, "nu", mesh)
            for key, val in (("E", E), ("nu", nu)):
                if val is None:
                    raise SceneError(f"{mat.path}.{key} is required for an FEM body (or per region in {mat.path}.regions)")
            body = fem.make_body(mesh, spec.law, dtype=dtype)
            params = _cast(fem.make_params(mesh, E, nu, rho), dtype)
            term = terms.fem_term(spec.name, body)
        else:
            sb = springs.edge_body(mesh, law=spec.law)
            sp = spec.springs
            k = sp.k
            if k is None:
                E = _region_values(mat, "E", mesh)
                if isinstance(E, dict):
                    raise SceneError(f"{spec.path}.springs.k is required when E varies per region")
                k = E * np.asarray(sb.rest) ** 2
            params = _cast(springs.make_params(sb, k=k, c=sp.c, **dict(sp.extra)), dtype)
            term = terms.spring_term(spec.name, sb)
    except SceneError:
        raise
    except (ValueError, KeyError) as err:
        raise _scene_error(spec.path, err) from None
    if b.n_nodes != n_total:
        term = _offset_term(term, b.offset, b.n_nodes)
    return term, params, mass


def _fixed_and_targets(scene: Scene, bodies: Sequence[BuiltBody], X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple]:
    """Dirichlet mask (N,3), owner table (N,3), displacement table (K+1,3), ramps."""
    N = X.shape[0]
    fixed = np.zeros((N, 3), bool)
    disps = [c for c in scene.constraints if c.type == "displacement"]
    K = len(disps)
    owner = np.full((N, 3), K, np.int32)
    table = np.zeros((K + 1, 3))
    ramps = []
    k = 0
    for c in scene.constraints:
        ids = _select(bodies, c.nodes)
        cols = ["xyz".index(ch) for ch in c.components]
        for col in cols:
            fixed[ids, col] = True
            owner[ids, col] = K if c.type == "fixed" else k
        if c.type == "displacement":
            table[k] = c.value
            ramps.append((c.ramp.kind, c.ramp.time or scene.end_time))
            k += 1
    return fixed, owner, table, tuple(ramps)


def _load_forces(ld: LoadSpec, bodies: Sequence[BuiltBody], mesh: Mesh) -> np.ndarray:
    """Nodal forces (N,3) [N] of one force or pressure load."""
    ids = _select(bodies, ld.nodes)
    f = np.zeros((mesh.n_nodes, 3))
    if ld.type == "force":
        if ld.distribution == "uniform":
            f[ids] = np.asarray(ld.force) / ids.size
        else:
            area = tools.surface_node_areas(mesh)[ids]
            if not area.sum() > 0:
                raise SceneError(f"{ld.path}.nodes: none of the selected nodes is on the surface; use distribution = \"uniform\"")
            f[ids] = np.outer(area / area.sum(), ld.force)
        return f
    inset = np.zeros(mesh.n_nodes, bool)
    inset[ids] = True
    faces = mesh.surface[np.all(inset[mesh.surface], axis=1)]
    if faces.shape[0] == 0:
        raise SceneError(f"{ld.path}.nodes: no boundary triangle has all three nodes in {ld.nodes.describe()}; select a surface patch")
    return terms.pressure_forces(mesh.nodes, faces, ld.pressure)


def _make_tool(spec: ToolSpec, dtype) -> tuple[tools.Tool, tools.Trajectory]:
    tr = spec.trajectory
    try:
        if tr.type == "indent":
            traj = tools.Trajectory.indent(tr.start, tr.direction, tr.depth, tr.t_load, tr.t_hold, tr.t_unload)
        elif tr.type == "linear":
            traj = tools.Trajectory.linear(tr.start, tr.velocity, tr.t_end)
        elif tr.type == "constant":
            traj = tools.Trajectory.constant(tr.start)
        else:
            traj = tools.Trajectory(np.asarray(tr.times), np.asarray(tr.positions))
        p = np.asarray(tr.start, float)
        if spec.shape == "sphere":
            tool = tools.Sphere(p, spec.radius)
        elif spec.shape == "plane":
            tool = tools.Plane(p, np.asarray(spec.normal))
        elif spec.shape == "capsule":
            ax = np.asarray(spec.axis) / np.linalg.norm(spec.axis)
            tool = tools.Capsule(p - 0.5 * spec.length * ax, p + 0.5 * spec.length * ax, spec.radius)
        elif spec.shape == "flat_punch":
            tool = tools.FlatPunch(p, np.asarray(spec.axis), spec.radius, spec.height)
        else:
            tool = tools.BoxPunch(p, None if spec.axes is None else np.asarray(spec.axes), np.asarray(spec.half_extents))
    except tools.ToolError as err:
        raise _scene_error(spec.path, err) from None
    return tool.astype(dtype), traj.__class__(jnp.asarray(traj.times, dtype), jnp.asarray(traj.positions, dtype))


def _tool_term(spec: ToolSpec, bodies: Sequence[BuiltBody], mesh: Mesh, dtype) -> tuple[terms.Term, dict, BuiltTool]:
    tool, traj = _make_tool(spec, dtype)
    nodes = np.unique(_select(bodies, spec.contact.nodes))
    if spec.contact.area_weighted:
        w = tools.surface_node_areas(mesh)[nodes]
        if not w.sum() > 0:
            raise SceneError(f"{spec.path}.contact.nodes: no selected node is on the surface; select surface nodes or set area_weighted = false")
    else:
        w = np.ones(nodes.size)
    term = terms.tool_term(spec.name, nodes, mesh.n_nodes, w)
    params = {"tool": tool, **_cast(tools.contact_params(spec.contact.stiffness, spec.contact.eps), dtype)}
    direction = spec.trajectory.unit_direction
    return term, params, BuiltTool(spec.name, traj, nodes, w, direction, np.asarray(spec.trajectory.start, float))


@dataclasses.dataclass(frozen=True, eq=False)
class Probe:
    """A named per-frame output (see ``output.probes``): ``evaluate(x, X, ctx)`` → value."""

    name: str
    type: str
    nodes: np.ndarray | None
    component: str
    term: str | None = None

    def _pick(self, v: np.ndarray) -> np.ndarray:
        if self.component == "xyz":
            return v
        if self.component == "norm":
            return np.asarray(np.linalg.norm(v))
        return np.asarray(v["xyz".index(self.component)])

    def evaluate(self, x: np.ndarray, X: np.ndarray, ctx: "_FrameContext") -> np.ndarray:
        if self.type == "energy":
            return np.asarray(ctx.energy(self.term))
        if self.type == "reaction":
            return self._pick(ctx.gradient()[self.nodes].sum(axis=0))
        u = x[self.nodes] - X[self.nodes]
        if self.type in ("mean_displacement", "point_displacement"):
            return self._pick(u.mean(axis=0))
        # max_displacement
        if self.component in ("xyz", "norm"):
            i = int(np.argmax(np.linalg.norm(u, axis=1)))
            return self._pick(u[i])
        c = u[:, "xyz".index(self.component)]
        return np.asarray(c[int(np.argmax(np.abs(c)))])


def _make_probe(spec: ProbeSpec, bodies: Sequence[BuiltBody], X: np.ndarray) -> Probe:
    if spec.type == "energy":
        return Probe(spec.name, spec.type, None, "norm", spec.term)
    ids = _select(bodies, spec.nodes)
    if spec.type == "point_displacement":
        ids = ids[[int(np.argmin(np.linalg.norm(X[ids] - np.asarray(spec.point), axis=1)))]]
    return Probe(spec.name, spec.type, ids, spec.component)


@dataclasses.dataclass(frozen=True, eq=False)
class Built:
    """What :func:`build` makes of a :class:`Scene`.

    ``system`` the composed energy terms (only those the scene names), ``params`` the
    parameter PyTree at full load (``{term name: ...}``; what users differentiate),
    ``drive`` the time dependence (:class:`Drive`), ``state0`` the initial state (positions
    (N,3) for static and quasistatic scenes, a :class:`~tissuejax.solvers.dynamic.State`
    with velocities for dynamic ones).  Compiled callables (jitted once per options and
    reused across steps and scenes of the same sizes): ``solve(params, x_start, t, s) -> (x,
    NewtonInfo)`` (static/quasistatic), ``step(params, state, h) -> (State, NewtonInfo)``
    (implicit), ``step(params, state, h, n) -> State`` (explicit, n steps).  ``h_stable``:
    the explicit stability bound [s] (explicit scenes only)."""

    scene: Scene
    mesh: Mesh
    bodies: tuple[BuiltBody, ...]
    system: sysm.System
    params: dict
    drive: Drive
    tools: tuple[BuiltTool, ...]
    probes: tuple[Probe, ...]
    x_rest: jax.Array
    state0: Any
    solve: Callable | None = None
    step: Callable | None = None
    h_stable: float | None = None
    dt: float | None = None
    n_steps: int | None = None
    amg: Any = None
    plan: Any = None

    @property
    def term_names(self) -> tuple[str, ...]:
        return self.system.names

    def params_at(self, t: float, s: float = 1.0) -> dict:
        """The parameters at time t [s] and load factor s (tools moved, loads ramped)."""
        dt = self.x_rest.dtype
        return _jit_params_at(self.drive, self.params, jnp.asarray(t, dt), jnp.asarray(s, dt))


@jax.jit
def _jit_params_at(drive, params, t, s):
    return drive.params_at(params, t, s)


_jit_stable_time_step = jax.jit(dynamic.stable_time_step)


@functools.lru_cache(maxsize=32)
def _solve_fn(options: newton.NewtonOptions) -> Callable:
    def solve(system, drive, amg, plan, params, x_start, t, s):
        return static.equilibrium(system, drive.params_at(params, t, s), x_start, drive.targets_at(t, s), options=options, amg=amg, plan=plan)

    return jax.jit(solve)


@functools.lru_cache(maxsize=32)
def _implicit_fn(options: dynamic.ImplicitOptions) -> Callable:
    def step(system, drive, amg, plan, params, state, h, factor=None):
        t1 = state.t + h
        one = jnp.ones((), state.x.dtype)
        return dynamic.implicit_step(options, system, drive.params_at(params, t1, one), state, h, drive.targets_at(t1, one), amg=amg, plan=plan, factor=factor)

    return jax.jit(step)


@functools.lru_cache(maxsize=32)
def _explicit_fn(scheme: str, alpha: float, beta: float) -> Callable:
    def advance(system, drive, params, state, h, n):
        one = jnp.ones((), state.x.dtype)

        def body(_, st):
            t1 = st.t + h
            return dynamic.explicit_step(system, drive.params_at(params, t1, one), st, h, drive.targets_at(t1, one), alpha=alpha, beta=beta, scheme=scheme)

        return jax.lax.fori_loop(0, n, body, state)

    return jax.jit(advance, static_argnums=5)


def _bind(fn: Callable, *head: Any) -> Callable:
    @functools.wraps(fn)
    def bound(*args: Any) -> Any:
        return fn(*head, *args)

    return bound


def build(scene: Scene) -> Built:
    """Build the meshes, bodies, terms, parameters, initial state and compiled callables of
    ``scene`` — only those it names.  Raises :class:`SceneError` for problems that need the
    meshes (unknown node sets or regions, empty selections, an explicit dt above the
    stability bound)."""
    if any(b.model == "lem" for b in scene.bodies):  # long-element body: its own builder (tissuejax.lem.scene)
        from .lem import scene as _lem_scene

        return _lem_scene.build(scene)
    dtype = jnp.float32 if scene.bodies[0].dtype == "float32" else jnp.float64
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise SceneError("the scene asks for float64 but JAX runs in float32 (TISSUEJAX_X64=0); set dtype = \"float32\" on the bodies")
    bodies, offset = [], 0
    for spec in scene.bodies:
        m = _make_mesh(spec.mesh, scene.base_dir)
        bodies.append(BuiltBody(spec.name, m, offset, spec.model, spec.law))
        offset += m.n_nodes
    mesh = _combine(bodies)
    N = mesh.n_nodes
    term_list, params, mass = [], {}, np.zeros(N)
    for spec, b in zip(scene.bodies, bodies):
        term, p, m = _body_term(spec, b, N, dtype)
        term_list.append(term)
        params[spec.name] = p
        mass[b.offset : b.offset + b.n_nodes] = m
    load_ramps = []
    if scene.gravity is not None:
        term_list.append(terms.gravity_term("gravity", mass))
        params["gravity"] = {"g": jnp.asarray(scene.gravity.g, dtype)}
        load_ramps.append(("gravity", scene.gravity.ramp.kind, scene.gravity.ramp.time or scene.end_time))
    for ld in scene.loads:
        term_list.append(terms.force_term(ld.name))
        params[ld.name] = {"forces": jnp.asarray(_load_forces(ld, bodies, mesh), dtype)}
        load_ramps.append((ld.name, ld.ramp.kind, ld.ramp.time or scene.end_time))
    built_tools = []
    for ts in scene.tools:
        term, p, bt = _tool_term(ts, bodies, mesh, dtype)
        term_list.append(term)
        params[ts.name] = p
        built_tools.append(bt)
    fixed, owner, table, disp_ramps = _fixed_and_targets(scene, bodies, mesh.nodes)
    try:
        system = sysm.make_system(term_list, mass, fixed)
    except ValueError as err:
        raise SceneError(f"cannot compose the system: {err}") from None
    x_rest = jnp.asarray(mesh.nodes, dtype)
    drive = Drive(
        x_rest=x_rest, owner=jnp.asarray(owner), disp=jnp.asarray(table, dtype), trajectories=tuple(bt.trajectory for bt in built_tools),
        disp_ramps=disp_ramps, load_ramps=tuple(load_ramps), tool_names=tuple(bt.name for bt in built_tools),
    )
    probes = tuple(_make_probe(p, bodies, mesh.nodes) for p in scene.output.probes)
    common = dict(scene=scene, mesh=mesh, bodies=tuple(bodies), system=system, params=params, drive=drive, tools=tuple(built_tools), probes=probes, x_rest=x_rest)
    return _build_solver(scene, common)


def _check_assembled(scene: Scene, system: sysm.System, options: newton.NewtonOptions | None) -> None:
    if options is not None and options.precond == "lu" and not system.assembled:
        raise SceneError("solver: precond = \"lu\" factors the assembled tangent, but a term has no Hessian hook; use another preconditioner (e.g. \"none\" with operator = \"matrix_free\")")
    if options is not None and options.operator == "assembled" and not system.assembled:
        raise SceneError("solver: a term has no Hessian hook, so the tangent cannot be assembled; set solver.operator = \"matrix_free\" (with linear = \"cg\")")


def _build_solver(scene: Scene, common: dict) -> Built:
    s = scene.solver
    system, drive, params, x_rest = common["system"], common["drive"], common["params"], common["x_rest"]
    dtype = x_rest.dtype
    if s.type == "static":
        _check_assembled(scene, system, s.newton)
        amg, plan = static.prepare(system, _jit_params_at(drive, params, jnp.zeros((), dtype), jnp.ones((), dtype)), x_rest, s.newton)
        solve = _bind(_solve_fn(s.newton), system, drive, amg, plan)
        return Built(**common, state0=x_rest, solve=solve, amg=amg, plan=plan)
    state0 = dynamic.State(x_rest, jnp.zeros_like(x_rest), jnp.zeros((), dtype))
    if s.type == "implicit":
        _check_assembled(scene, system, s.newton)
        opts = dynamic.ImplicitOptions(alpha=s.alpha, beta=s.beta, baraff_witkin=s.baraff_witkin, newton=s.newton)
        amg, plan = static.prepare(system, _jit_params_at(drive, params, jnp.zeros((), dtype), jnp.ones((), dtype)), x_rest, s.newton)
        n = max(1, int(round(s.duration / s.dt)))
        _check_tool_travel(common["tools"], common["mesh"], s.dt)
        step = _bind(_implicit_fn(opts), system, drive, amg, plan)
        return Built(**common, state0=state0, step=step, dt=s.dt, n_steps=n, amg=amg, plan=plan)
    if s.type == "explicit":
        if np.any(np.asarray(system.mass)[~np.asarray(system.fixed).all(axis=1)] <= 0):
            raise SceneError("explicit integration needs a positive mass at every free node")
        p0 = _jit_params_at(drive, params, jnp.zeros((), dtype), jnp.ones((), dtype))
        h_stable = float(_jit_stable_time_step(system, p0, x_rest))
        # a tool that touches later adds its penalty stiffness to ω_max: bound the step with each
        # tool at every keyframe of its trajectory too (at rest, the penalty law is linear past eps)
        for t_key in sorted({float(t) for tr in drive.trajectories for t in np.asarray(tr.times)} - {0.0}):
            pk = _jit_params_at(drive, params, jnp.asarray(t_key, dtype), jnp.ones((), dtype))
            h_stable = min(h_stable, float(_jit_stable_time_step(system, pk, x_rest)))
        dt = s.safety * h_stable if s.dt_auto else s.dt
        _check_tool_travel(common["tools"], common["mesh"], dt)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore" if s.scheme == "symplectic" else "default")
                dynamic.check_time_step(dt, h_stable, scheme=s.scheme)
        except dynamic.TimeStepError as err:
            raise SceneError(f"solver.dt = {dt:.4g} s: {err}") from None
        n = max(1, int(math.ceil(s.duration / dt - 1e-9)))
        step = _bind(_explicit_fn(s.scheme, s.alpha, s.beta), system, drive)
        return Built(**common, state0=state0, step=step, h_stable=h_stable, dt=dt, n_steps=n)
    # ode: diffrax integrates in one call; frames every dt
    n = max(1, int(round(s.duration / s.dt)))
    return Built(**common, state0=state0, dt=s.dt, n_steps=n)


def tool_travel_per_step(tool: "BuiltTool", dt: float) -> tuple[float, float]:
    """(travel [m], v_max [m/s]): the largest distance the tool's trajectory covers within one
    time step ``dt`` [s], min(v_max·dt, path length), with v_max its fastest keyframe segment."""
    times = np.asarray(tool.trajectory.times, float)
    pos = np.asarray(tool.trajectory.positions, float)
    if times.size < 2:
        return 0.0, 0.0
    seg = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    dur = np.diff(times)
    vmax = float(np.max(np.where(dur > 0, seg / np.where(dur > 0, dur, 1.0), 0.0)))
    return min(vmax * float(dt), float(np.sum(seg))), vmax


def _check_tool_travel(built_tools, mesh, dt: float) -> None:
    """Warn when a tool moves farther in one time step than a quarter of the smallest mesh edge
    at its contact candidates: the penalty contact is then not resolved (nodes are skipped over
    or thrown in one step; found by the stability study: 2 mm in one explicit step recorded 0 N),
    and the recorded tool force means nothing.  The quarter is a heuristic margin."""
    if not built_tools:
        return
    X = np.asarray(mesh.nodes)
    E = np.asarray(mesh.edges)
    lengths = np.linalg.norm(X[E[:, 0]] - X[E[:, 1]], axis=1)
    for bt in built_tools:
        near = np.zeros(X.shape[0], bool)
        near[np.asarray(bt.nodes)] = True
        sel = near[E[:, 0]] | near[E[:, 1]]
        h = float(np.min(lengths[sel])) if np.any(sel) else float(np.min(lengths))
        d, vmax = tool_travel_per_step(bt, dt)
        if d > 0.25 * h:
            warnings.warn(
                f"tool {bt.name!r} moves up to {d:.3g} m per time step (dt = {dt:.3g} s), more than a quarter of the "
                f"smallest element edge at its contact nodes ({h:.3g} m): the contact is not resolved and the recorded "
                f"tool force is meaningless; use solver.dt <= {0.25 * h / vmax:.3g} s or a slower trajectory",
                RuntimeWarning, stacklevel=3,
            )


# ========================================================================================
# Running
class _Failure(Exception):
    """A solve that did not converge even after halving; carries the last good state."""

    def __init__(self, info: Any, good: Any, where: str):
        super().__init__(where)
        self.info, self.good, self.where = info, good, where


def _host(info: newton.NewtonInfo) -> newton.NewtonInfo:
    return jax.tree_util.tree_map(np.asarray, info)


def _describe(info: newton.NewtonInfo) -> str:
    st = int(info.status)
    res = np.asarray(info.residuals)
    fin = res[np.isfinite(res)]
    last = float(fin[-1]) if fin.size else float("nan")
    return f"{newton.STATUS.get(st, st)} after {int(info.iterations)} Newton iterations (residual {last:.3e} N, force scale {float(info.f_ref):.3e} N)"


class _Stats:
    """Solver statistics accumulated between two frames."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.iterations = self.inner = self.substeps = 0
        self.residual = float("nan")
        self.converged = True

    def add(self, infos: Sequence[newton.NewtonInfo]) -> None:
        for info in infos:
            self.iterations += int(info.iterations)
            self.inner += int(np.sum(info.inner_iterations))
            res = np.asarray(info.residuals)
            fin = res[np.isfinite(res)]
            self.residual = float(fin[-1]) if fin.size else float("nan")
            self.converged &= bool(info.converged)
            self.substeps += 1

    def row(self) -> dict[str, Any]:
        return {"iterations": self.iterations, "residual": self.residual, "inner_iterations": self.inner, "converged": self.converged, "substeps": self.substeps}


class _FrameContext:
    """Lazily evaluated per-frame quantities shared by the probes."""

    def __init__(self, built: Built, params: dict, x: jax.Array):
        self.built, self.params, self.x = built, params, x
        self._grad: np.ndarray | None = None

    def gradient(self) -> np.ndarray:
        if self._grad is None:
            self._grad = np.asarray(_jit_gradient(self.built.system, self.params, self.x))
        return self._grad

    def energy(self, term: str | None) -> float:
        if term is None:
            return float(_jit_energy(self.built.system, self.params, self.x))
        return float(_jit_term_energy(self.built.system, self.params, self.x, term))


_jit_gradient = jax.jit(sysm.gradient)
_jit_energy = jax.jit(sysm.energy)
_jit_term_energy = jax.jit(sysm.term_energy, static_argnums=3)


class _Recorder:
    """Collects frames (and streams them to the XDMF series) during a run."""

    def __init__(self, built: Built, folder: results.RunFolder | None):
        """``folder`` None: frames are only collected in memory (no XDMF stream; batch)."""
        self.built, self.folder = built, folder
        self.times: list[float] = []
        self.loads: list[float] = []
        self.positions: list[np.ndarray] = []
        self.tool_forces: list[np.ndarray] = []
        self.tool_positions: list[np.ndarray] = []
        self.probes: dict[str, list[np.ndarray]] = {p.name: [] for p in built.probes}
        self.stats: dict[str, list[Any]] = {}
        self.last: dict[str, Any] | None = None
        self.xdmf_error: OSError | None = None
        self.xdmf = (results.XdmfSeriesWriter(folder.path / FILES["xdmf"], built.mesh, run_id=folder.run_id, opener=folder.stage_path)
                     if built.scene.output.xdmf and folder is not None else None)
        self.X = np.asarray(built.mesh.nodes)

    def frame(self, t: float, s: float, x: Any, v: Any = None, stats: Mapping[str, Any] | None = None, step: int = 0) -> None:
        b = self.built
        dt = b.x_rest.dtype
        p = _jit_params_at(b.drive, b.params, jnp.asarray(t, dt), jnp.asarray(s, dt))
        xj = jnp.asarray(x)
        xn = np.asarray(x, dtype=np.float64)
        forces, poss, contact = [], [], np.zeros_like(xn)
        for bt in b.tools:
            tool, tp = p[bt.name]["tool"], p[bt.name]
            forces.append(np.asarray(tools.reaction_force(xj, tool, tp, nodes=bt.nodes, weights=bt.weights), dtype=np.float64))
            poss.append(np.asarray(tool.position, dtype=np.float64))
            contact += np.asarray(tools.contact_forces(xj, tool, tp, nodes=bt.nodes, weights=bt.weights), dtype=np.float64)
        ctx = _FrameContext(b, p, xj)
        for pr in b.probes:
            self.probes[pr.name].append(pr.evaluate(xn, self.X, ctx))
        self.times.append(float(t))
        self.loads.append(float(s))
        self.positions.append(xn)
        self.tool_forces.append(np.asarray(forces).reshape(len(b.tools), 3))
        self.tool_positions.append(np.asarray(poss).reshape(len(b.tools), 3))
        for k, val in (stats or {}).items():
            self.stats.setdefault(k, []).append(val)
        self.good(t, s, x, v, step)
        if self.xdmf is not None:  # an OSError here (disk full, a file-size limit) stops the run
            try:
                self.xdmf.write(t, xn, **({"contact_force": contact} if b.tools else {}))
            except OSError as err:
                self.xdmf_error = _blame(err, self.xdmf.h5_path)
                raise
        if self.folder is not None:
            self.folder.phase(f"frame:{self.n_frames}")

    def abort_xdmf(self) -> None:
        """Discard the frames streamed so far (frees their space)."""
        if self.xdmf is not None:
            self.xdmf.abort()

    def good(self, t: float, s: float, x: Any, v: Any = None, step: int = 0) -> None:
        """Remember the last good state (saved if the run diverges or is interrupted)."""
        self.last = {"t": float(t), "s": float(s), "x": np.asarray(x, np.float64), "v": None if v is None else np.asarray(v, np.float64), "step": int(step)}

    @property
    def n_frames(self) -> int:
        return len(self.times)

    def tool_curves(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{tool: (depth [m], indentation force −R·d [N])} for tools with a direction."""
        out = {}
        F = np.asarray(self.tool_forces).reshape(self.n_frames, len(self.built.tools), 3)
        P = np.asarray(self.tool_positions).reshape(self.n_frames, len(self.built.tools), 3)
        for i, bt in enumerate(self.built.tools):
            if bt.direction is not None:  # + 0.0: no -0 N where the tool does not touch
                out[bt.name] = ((P[:, i] - bt.start) @ bt.direction, -(F[:, i] @ bt.direction) + 0.0)
        return out


def _params_tree(params: Mapping[str, Any]) -> dict[str, Any]:
    """The parameter PyTree as nested dicts of arrays (tools as {kind, fields})."""
    out: dict[str, Any] = {}
    for name, p in params.items():
        if isinstance(p, Mapping):
            q = {}
            for k, v in p.items():
                if isinstance(v, tools.Tool):
                    q[k] = {"kind": type(v).__name__, **{f.name: np.asarray(getattr(v, f.name)) for f in dataclasses.fields(v)}}
                else:
                    q[k] = np.asarray(v)
            out[name] = q
        else:
            out[name] = p
    return out


def _run_static(built: Built, rec: _Recorder, bar: results.Progress) -> None:
    """Static and quasistatic scenes: a path of equilibria (t_k, s_k), each reached from the
    previous one; a failed solve is retried as two half steps (up to solver.halvings levels)."""
    scene, s = built.scene, built.scene.solver
    dt = built.x_rest.dtype

    def solve(x: Any, a: tuple, b: tuple) -> tuple[Any, newton.NewtonInfo]:
        x0 = _contact_predictor(built, x, a, b)
        return _host_pair(built.solve(built.params, x0, jnp.asarray(b[0], dt), jnp.asarray(b[1], dt)))

    if scene.kind == "static":
        start = (0.0, 0.0)
        points = [(k / s.load_steps, k / s.load_steps) for k in range(1, s.load_steps + 1)]
        record = [True] * len(points)
        rec.frame(0.0, 0.0, built.x_rest, stats=_Stats().row())
    else:
        times = list(s.times) if s.times else list(np.linspace(0.0, s.duration, s.n_steps + 1))
        start = (times[0], 0.0)
        first = [(times[0], k / s.load_steps) for k in range(1, s.load_steps + 1)]
        points = first + [(t, 1.0) for t in times[1:]]
        record = [False] * (len(first) - 1) + [True] * len(times)
        rec.good(times[0], 0.0, built.x_rest)
    x, a = built.x_rest, start
    stats = _Stats()
    n_rec, j = sum(record), 0
    for k, (pt, rec_it) in enumerate(zip(points, record), start=1):
        try:
            x, infos = _solve_segment(solve, x, a, pt, s.halvings)
        except _Failure as f:
            raise _static_error(scene, f) from None
        stats.add(infos)
        rec.good(pt[0], pt[1], x, step=k)
        a = pt
        if rec_it:
            if j % scene.output.every == 0 or j == n_rec - 1:
                rec.frame(pt[0], pt[1], x, stats=stats.row(), step=k)
                stats.reset()
            j += 1
        bar.update(1, iters=int(infos[-1].iterations))


def _contact_predictor(built: Built, x: Any, a: tuple, b: tuple) -> Any:
    """Warm start for the solve at point b from the equilibrium x at point a: a node in
    contact with a tool (g < 0) that the tool's translation δ from a to b moves away from
    (δ·∇g < 0, a retracting tool) moves with the tool, so the compressed tissue stays on the
    tool instead of Newton first rebounding it through the tool.  Nodes the tool advances
    into stay where they are (the penalty pushes them)."""
    if not built.tools:
        return x
    dt = built.x_rest.dtype
    pa = _jit_params_at(built.drive, built.params, jnp.asarray(a[0], dt), jnp.asarray(a[1], dt))
    pb = _jit_params_at(built.drive, built.params, jnp.asarray(b[0], dt), jnp.asarray(b[1], dt))
    xs = np.array(x, dtype=np.float64)
    for bt in built.tools:
        ta, tb = pa[bt.name]["tool"], pb[bt.name]["tool"]
        shift = np.asarray(tb.position, np.float64) - np.asarray(ta.position, np.float64)
        if not np.any(shift):
            continue
        xc = jnp.asarray(xs[bt.nodes], dt)
        g = np.asarray(ta.signed_distance(xc))
        n = np.asarray(ta.normals(xc), np.float64)
        follow = bt.nodes[(g < 0) & (n @ shift < 0)]
        xs[follow] += shift
    return jnp.asarray(xs, dt)


def _host_pair(out: tuple[Any, newton.NewtonInfo]) -> tuple[Any, newton.NewtonInfo]:
    return out[0], _host(out[1])


def _midpoint(a: Any, b: Any) -> Any:
    return tuple(0.5 * (u + v) for u, v in zip(a, b))


def _solve_segment(solve: Callable, x: Any, a: tuple, b: tuple, levels: int, depth: int = 0) -> tuple[Any, list]:
    """Reach point b from the equilibrium x at point a; on failure bisect [a, b] recursively."""
    x1, info = solve(x, a, b)
    if bool(info.converged):
        return x1, [info]
    if depth >= levels:
        raise _Failure(info, (a, x), f"{a} -> {b}")
    m = _midpoint(a, b)
    xm, i1 = _solve_segment(solve, x, a, m, levels, depth + 1)
    xb, i2 = _solve_segment(solve, xm, m, b, levels, depth + 1)
    return xb, i1 + i2


def _hints(s: SolverSpec, info: newton.NewtonInfo, steps: str) -> str:
    """What to try after a failed Newton solve, given the options in use; ``steps`` names the
    step count to raise (``"load_steps"``, ``"n_steps"``, or ``"halvings (or a smaller dt)"``)."""
    opts = s.newton
    tips = [f"more solver.{steps}"] + ([] if steps.startswith("halvings") else ["more solver.halvings"])
    res = np.asarray(info.residuals)
    fin = res[np.isfinite(res)]
    stalled = int(info.status) == 1 and fin.size > 1 and fin[-1] < 1e-3 * fin[0]
    if stalled:
        tips.insert(0, f"more solver.max_iter (the residual fell {fin[0] / fin[-1]:.1e}-fold) or a looser solver.rtol")
        if opts.project:
            tips.insert(1, "solver.project = false (the PSD-projected tangent converges only linearly)")
    else:
        tips.append("more solver.max_iter")
    if opts.linear != "direct":
        tips.append("solver.linear = \"direct\"")
    return "Try " + ", ".join(tips) + ", or check the materials, constraints (a body needs supports or contact) and loads"


def _static_error(scene: Scene, f: _Failure) -> SolverError:
    (a, x) = f.good
    s = scene.solver
    where = f"load factor s = {a[1]:.4g}" if scene.kind == "static" else f"t = {a[0]:.4g} s (load factor {a[1]:.3g})"
    steps = "load_steps" if scene.kind == "static" else "n_steps"
    msg = (f"the static solve diverged after the last equilibrium at {where}: {_describe(f.info)}, "
           f"with {s.halvings} halving level(s). {_hints(s, f.info, steps)}")
    return SolverError(msg, state={"t": a[0], "s": a[1], "x": np.asarray(x)}, info=f.info)


def _implicit_segment(step: Callable, state: dynamic.State, h: float, levels: int, depth: int = 0, one_iteration: bool = False) -> tuple[dynamic.State, list]:
    """One implicit step of size h; a failed step is retried as two half steps (recursively).
    ``one_iteration`` (Baraff–Witkin): the single linearised iteration never reports
    "converged", so a step is accepted when it stayed finite (status 2 = non-finite fails)."""
    new, info = step(state, h)
    info = _host(info)
    ok = (int(info.status) != 2 and bool(np.all(np.isfinite(np.asarray(new.x))))) if one_iteration else bool(info.converged)
    if ok:
        return new, [info]
    if depth >= levels:
        raise _Failure(info, state, f"h = {h:.4g} s")
    mid, i1 = _implicit_segment(step, state, 0.5 * h, levels, depth + 1, one_iteration)
    end, i2 = _implicit_segment(step, mid, 0.5 * h, levels, depth + 1, one_iteration)
    return end, i1 + i2


def _run_implicit(built: Built, rec: _Recorder, bar: results.Progress) -> None:
    scene, s = built.scene, built.scene.solver
    dt = built.x_rest.dtype
    state = built.state0
    lu = {"handle": jnp.asarray(-1, jnp.int32)}  # a lagged LU factorisation (precond = "lu") lives across steps

    def step(st, h):
        new, info = built.step(built.params, st, jnp.asarray(h, dt), lu["handle"])
        if info.factor is not None:
            lu["handle"] = info.factor
        return new, info

    rec.frame(0.0, 1.0, state.x, state.v, stats=_Stats().row())
    stats = _Stats()
    for k in range(1, built.n_steps + 1):
        try:
            state, infos = _implicit_segment(step, state, built.dt, s.halvings, one_iteration=s.baraff_witkin)
        except _Failure as f:
            good = f.good
            msg = (f"implicit Euler diverged at t = {float(good.t):.4g} s (step {k}, dt = {built.dt:.4g} s halved {s.halvings} time(s)): "
                   f"{_describe(f.info)}. {_hints(s, f.info, 'halvings (or a smaller solver.dt)')}")
            raise SolverError(msg, state={"t": float(good.t), "x": np.asarray(good.x), "v": np.asarray(good.v), "step": k - 1}, info=f.info) from None
        stats.add(infos)
        rec.good(float(state.t), 1.0, state.x, state.v, k)
        if k % scene.output.every == 0 or k == built.n_steps:
            rec.frame(float(state.t), 1.0, state.x, state.v, stats=stats.row(), step=k)
            stats.reset()
        bar.update(1, t=float(state.t), iters=infos[-1].iterations)


def _run_explicit(built: Built, rec: _Recorder, bar: results.Progress) -> None:
    scene = built.scene
    dt = built.x_rest.dtype
    state = built.state0
    rec.frame(0.0, 1.0, state.x, state.v, stats={"steps": 0})
    size = float(np.linalg.norm(np.ptp(np.asarray(built.x_rest), axis=0)))
    k = 0
    while k < built.n_steps:
        n = min(scene.output.every, built.n_steps - k)
        new = built.step(built.params, state, jnp.asarray(built.dt, dt), n)
        x = np.asarray(new.x)
        if not np.all(np.isfinite(x)) or np.max(np.abs(x - np.asarray(built.x_rest))) > 100 * size:
            msg = (f"explicit integration blew up between t = {float(state.t):.4g} s and {float(state.t) + n * built.dt:.4g} s "
                   f"(dt = {built.dt:.4g} s, stability bound {built.h_stable:.4g} s): non-finite or runaway positions. "
                   "Use a smaller solver.dt (or \"auto\") or implicit Euler")
            raise SolverError(msg, state={"t": float(state.t), "x": np.asarray(state.x), "v": np.asarray(state.v), "step": k})
        state, k = new, k + n
        rec.frame(float(state.t), 1.0, state.x, state.v, stats={"steps": n}, step=k)
        bar.update(n, t=float(state.t))


def _run_ode(built: Built, rec: _Recorder, bar: results.Progress) -> None:
    import diffrax

    from .solvers import ode

    scene, s = built.scene, built.scene.solver
    dtype = built.x_rest.dtype
    every = scene.output.every
    ks = list(range(0, built.n_steps + 1, every))
    if ks[-1] != built.n_steps:
        ks.append(built.n_steps)
    ts = np.asarray(ks, float) * s.dt
    p = built.params_at(0.0, 1.0)
    drive = built.drive
    xf = (lambda t: drive.targets_at(t, jnp.ones((), dtype))) if drive.disp_ramps else None
    method = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "kvaerno5": diffrax.Kvaerno5}[s.method]()
    try:
        sol = ode.simulate_ode(built.system, p, built.x_rest, t1=float(ts[-1]), alpha=s.alpha, beta=s.beta, x_fixed_fn=xf,
                               solver=method, rtol=s.rtol, atol=s.atol, ts=ts, max_steps=s.max_steps)
        xs, vs = (np.asarray(a) for a in sol.ys)
        nsteps = int(np.asarray(sol.stats["num_steps"]))
    except Exception as err:  # diffrax raises when it exceeds max_steps or hits NaN
        raise SolverError(f"the ode integration failed: {str(err).splitlines()[0]}. Try a smaller rtol, more max_steps, an implicit method (kvaerno5) or solver.type = \"implicit\"",
                          state={"t": 0.0, "x": np.asarray(built.x_rest), "v": np.zeros_like(np.asarray(built.x_rest)), "step": 0}) from None
    for i, (k, t) in enumerate(zip(ks, ts)):
        if not (np.all(np.isfinite(xs[i])) and np.all(np.isfinite(vs[i]))):
            raise SolverError(f"the ode integration produced non-finite values at t = {t:.4g} s; try a smaller rtol or an implicit method",
                              state=dict(rec.last or {"t": 0.0, "x": np.asarray(built.x_rest)}))
        rec.frame(float(t), 1.0, xs[i], vs[i], stats={"converged": True, "solver_steps": nsteps if i == len(ts) - 1 else 0}, step=k)
    bar.update(built.n_steps, t=float(ts[-1]))


_RUNNERS = {"static": _run_static, "implicit": _run_implicit, "explicit": _run_explicit, "ode": _run_ode}


def _progress_total(built: Built) -> int:
    s = built.scene.solver
    if s.type == "static":
        if built.scene.kind == "static":
            return s.load_steps
        return s.load_steps + (len(s.times) - 1 if s.times else s.n_steps)
    return int(built.n_steps)


def _plot(built: Built, rec: _Recorder, path: Path) -> Path | None:
    """The main output: tool force against depth, else the first probe against time/load."""
    curves = rec.tool_curves()
    if curves:
        xs = next(iter(curves.values()))[0]
        if len(curves) == 1 or all(np.allclose(c[0], xs) for c in curves.values()):
            return results.plot_series(path, 1e3 * xs, {f"{k} force [N]": c[1] for k, c in curves.items()},
                                       "indentation depth [mm]", "tool force along the indentation [N]", built.scene.name)
    x = np.asarray(rec.loads if built.scene.kind == "static" else rec.times)
    xlabel = "load factor s [-]" if built.scene.kind == "static" else "time [s]"
    if built.probes:
        pr = built.probes[0]
        y = np.asarray(rec.probes[pr.name])
        unit = {"reaction": "N", "energy": "J"}.get(pr.type, "m")
        ys = {f"{pr.name} {c} [{unit}]": y[:, i] for i, c in enumerate("xyz")} if y.ndim == 2 else {f"{pr.name} [{unit}]": y}
        return results.plot_series(path, x, ys, xlabel, pr.name, built.scene.name)
    if built.tools:
        F = np.linalg.norm(np.asarray(rec.tool_forces), axis=2)
        return results.plot_series(path, x, {f"|{bt.name} force| [N]": F[:, i] for i, bt in enumerate(built.tools)}, xlabel, "tool force [N]", built.scene.name)
    u = [np.max(np.linalg.norm(p - rec.X, axis=1)) for p in rec.positions]
    return results.plot_series(path, x, {"max |u| [m]": np.asarray(u)}, xlabel, "largest displacement [m]", built.scene.name)


def _stack(values: list, tail: tuple[int, ...] = ()) -> np.ndarray:
    return np.asarray(values) if values else np.zeros((0,) + tail)


def _blame(err: OSError, path: Path) -> OSError:
    """``err`` with ``filename`` set to ``path`` when it has none (a failing ``write()`` names
    no file), so that the message says which file could not be written."""
    if err.filename is None:
        err.filename = str(path)
    return err


def _io_status(status: str, message: str, errors: Sequence[tuple[str, OSError]]) -> tuple[str, str]:
    """The run's status and message once outputs failed to be written: "failed", the
    original outcome kept in the message, then what could not be written and why."""
    if not errors:
        return status, message
    what = "; ".join(f"{w} could not be written: {tio.describe_os_error(e)}" for w, e in errors)
    return "failed", (f"{message}; " if message else "") + what


def publish_run(folder: results.RunFolder, status: str, message: str, *, errors: list[tuple[str, OSError]],
                frames: Callable[[], bool] | None = None, plot: Callable[[Path], Any] | None = None,
                good: Mapping[str, Any] | None = None, results_kw: Mapping[str, Any] | None = None,
                positions: Any = None) -> tuple[dict[str, str], str | None, str, str]:
    """Stage a run's files into ``folder`` and commit them (the commit order of
    :class:`~tissuejax.results.RunFolder`); shared by the FEM and the long-element runners.

    ``frames()`` stages the XDMF pair (returns False when there are no frames); ``plot(tmp)``
    writes the PNG to ``tmp`` (may write nothing); ``good`` the last good state (``t`` [s],
    ``x`` (N, 3) [m], optional ``v``, ``step``), saved to ``state.h5`` when the run did not
    complete; ``results_kw`` the :func:`~tissuejax.results.write_results` arguments except
    ``positions``, status, message and the run id; ``positions`` (F, N, 3) [m] or None.
    Every ``OSError`` of a writer is appended to ``errors`` (what, error) and the run goes on
    with the files still possible: frames first (their temporaries are removed on failure,
    which frees their space), the plot, the state, then results (retried without positions
    when they do not fit).  The status becomes "failed" with a message naming each failure.
    Returns (kind -> published path, the state file or None, status, message)."""
    kinds: dict[str, str] = {}
    if frames is not None:
        try:
            if frames():
                kinds.update(xdmf=FILES["xdmf"], xdmf_data=FILES["xdmf_data"])
        except OSError as err:
            errors.append((f"the frames ({FILES['xdmf']} + {FILES['xdmf_data']})", _blame(err, folder.final(FILES["xdmf_data"]))))
    if plot is not None:
        try:
            with folder.stage(FILES["plot"], required=False) as tmp:
                plot(tmp)
            if FILES["plot"] in folder.staged:
                kinds["plot"] = FILES["plot"]
        except ImportError:
            warnings.warn("matplotlib is not installed, so no plot was written; pip install 'tissuejax[plot]' adds plots", RuntimeWarning, stacklevel=3)
        except OSError as err:
            errors.append((f"the plot ({FILES['plot']})", _blame(err, folder.final(FILES["plot"]))))
    st, msg = _io_status(status, message, errors)
    if st != "completed" and good:
        try:
            with folder.stage(FILES["state"]) as tmp:
                results.save_state(tmp, t=good.get("t", 0.0), x=good["x"], v=good.get("v"), step=good.get("step", 0), reason=msg, run_id=folder.run_id)
            kinds["state"] = FILES["state"]
        except OSError as err:
            errors.append((f"the last good state ({FILES['state']})", _blame(err, folder.final(FILES["state"]))))
    if results_kw is not None:
        companions = {"frames": FILES["xdmf_data"], "xdmf": FILES["xdmf"], "state": FILES["state"]}
        run_files = {k: v for k, v in companions.items() if v in kinds.values()}
        for pos in ([positions, None] if positions is not None else [None]):
            st, msg = _io_status(status, message, errors)
            try:
                with folder.stage(FILES["results"]) as tmp:
                    results.write_results(tmp, positions=pos, status=st, message=msg, run_id=folder.run_id, run_files=run_files, **results_kw)
                kinds["results"] = FILES["results"]
                break
            except OSError as err:
                errors.append((f"the results ({FILES['results']}{' with positions' if pos is not None else ''})", _blame(err, folder.final(FILES["results"]))))
    try:
        published = folder.commit()
    except OSError as err:
        folder.abort()
        errors.append((f"publishing the run folder {folder.path}", err))
        published = {}
    st, msg = _io_status(status, message, errors)
    files = {k: str(folder.final(kinds[k])) for k in ("xdmf", "xdmf_data", "results", "plot", "state") if k in kinds and kinds[k] in published}
    return files, files.get("state"), st, msg


def _io_failure(folder: results.RunFolder, errors: Sequence[tuple[str, OSError]], summary: dict[str, Any]) -> results.OutputError:
    """The error a runner raises after :func:`publish_run` met file-system failures: the first
    failure, then what was saved all the same."""
    what, err = errors[0]
    files = summary["files"]
    saved = []
    if "results" in files:
        without = any(w.startswith(f"the results ({FILES['results']} with positions") for w, _ in errors)
        saved.append(f"{FILES['results']} (status \"failed\", {summary['frames']} frames{', without positions' if without else ''})")
    if "state" in files:
        saved.append(f"{FILES['state']} (the last good state)")
    saved += [Path(files[k]).name for k in ("xdmf", "xdmf_data", "plot") if k in files]
    tail = f"saved in {folder.path}: {', '.join(saved)}" if saved else f"nothing could be saved in {folder.path}"
    more = f" (and {len(errors) - 1} more failure(s), listed in the results message)" if len(errors) > 1 else ""
    return results.OutputError(f"{what} could not be written: {tio.describe_os_error(err)}{more}; {tail}",
                               code=tio._os_errno(err), filename=err.filename, saved=files, summary=summary)


def _untouched_tools(names: Sequence[str], forces: np.ndarray, X: np.ndarray) -> list[str]:
    """Notes (and warnings) for tools whose force is zero in every frame: the trajectory never
    reaches the body.  ``forces`` (F, n_tools, 3) [N], ``X`` (N, 3) the rest nodes [m]."""
    notes = []
    F = np.asarray(forces, dtype=np.float64).reshape(-1, len(names), 3)
    if not F.shape[0]:
        return notes
    lo, hi = np.round(X.min(axis=0), 6).tolist(), np.round(X.max(axis=0), 6).tolist()
    for i, name in enumerate(names):
        if not np.any(F[:, i]):
            note = (f"tool {name!r} never touched the body: its force is 0 N in all {F.shape[0]} frames; check its trajectory "
                    f"(start, direction, depth) against the body's bounding box {lo}..{hi} m")
            warnings.warn(note, RuntimeWarning, stacklevel=3)
            notes.append(note)
    return notes


def run_scene(scene: Scene | Built, out_dir: str | os.PathLike, progress: bool = True, *, phase_hook: Callable[[str], Any] | None = None) -> dict[str, Any]:
    """Run a scene (or an already :func:`build`-ed one) and write its outputs into
    ``out_dir`` (module docstring).  Returns a summary dict: ``scene``, ``status``
    ("completed" | "diverged" | "interrupted"), ``message``, ``frames``, ``t_end``,
    ``wall_s``, ``files`` (kind → path), ``state_file`` (the saved last good state when the
    run did not complete), ``peak_tool_force_N`` (largest indentation force, with tools),
    ``probes`` (last value of each probe), ``newton_iterations``, ``notes`` (e.g. a tool that
    never touched the body, also a ``RuntimeWarning``).

    A diverging solve (Newton failure after the halvings, NaN, an explicit blow-up) stops the
    run with status "diverged", its last good state saved; Ctrl-C (or SIGTERM through the
    CLI) stops it with status "interrupted" and the frames so far.

    The folder is checked before the scene is built (:func:`tissuejax.results.check_output_dir`:
    :class:`~tissuejax.results.OutputError` for a file in its place or a folder that cannot be
    written) and cleared of the temporaries of killed runs; the outputs are staged and
    published as a unit (:class:`~tissuejax.results.RunFolder`: results.h5 last, stale files
    of an earlier run such as its state.h5 removed), so a kill at any moment leaves a folder
    that :func:`~tissuejax.results.read_results` either reads as one run or refuses.  A
    file-system failure (disk full, a file-size limit) stops the run; the frames' temporaries
    are removed, the state and the results (without positions if need be) are still saved
    with status "failed", and :class:`~tissuejax.results.OutputError` is raised (its
    ``summary`` and ``saved`` say what was written).  ``phase_hook(name)``: called at each
    write phase (:class:`~tissuejax.results.RunFolder`, plus ``"frame:<k>"`` after frame k)."""
    t0 = time.perf_counter()
    if not isinstance(scene, Built) and (not isinstance(scene, Scene) or any(b.model == "lem" for b in scene.bodies)):
        from .lem import scene as _lem_scene  # long-element scenes run their own static solves

        return _lem_scene.run_scene(scene, out_dir, progress=progress, phase_hook=phase_hook)
    folder = results.RunFolder(out_dir, RUN_FILES, entry=FILES["results"], phase_hook=phase_hook)  # before the (costly) build
    built = scene if isinstance(scene, Built) else build(scene)
    scene = built.scene
    rec = _Recorder(built, folder)
    status, message, good = "completed", "", None
    errors: list[tuple[str, OSError]] = []
    try:
        try:
            with results.Progress(_progress_total(built), scene.name, enabled=progress, unit="step") as bar:
                _RUNNERS[scene.solver.type](built, rec, bar)
            message = f"completed {rec.n_frames} frames"
        except SolverError as err:
            status, message = "diverged", str(err)
            good = (err.state if isinstance(err.state, dict) else None) or rec.last
        except KeyboardInterrupt:
            status, message = "interrupted", f"interrupted by the user after {rec.n_frames} frames"
            good = rec.last
        except OSError as err:  # the frames could not be streamed (disk full, a file-size limit, ...) or another file-system failure
            rec.abort_xdmf()
            errors.append((f"the frames ({FILES['xdmf']} + {FILES['xdmf_data']})" if err is rec.xdmf_error else "a file of the run", err))
            status, message, good = "failed", f"the run stopped after {rec.n_frames} frames", rec.last
        files, state_file, status, message = _write_outputs(built, rec, folder, status, message, good, errors)
    except BaseException:
        rec.abort_xdmf()
        folder.abort()
        raise
    summary = _summary(built, rec, status, message, files, state_file, time.perf_counter() - t0)
    if errors:
        raise _io_failure(folder, errors, summary)
    return summary


def _write_outputs(built: Built, rec: _Recorder, folder: results.RunFolder, status: str, message: str, good: Mapping[str, Any] | None,
                   errors: list[tuple[str, OSError]]) -> tuple[dict[str, str], str | None, str, str]:
    o = built.scene.output
    nt = len(built.tools)

    def frames() -> bool:
        if rec.xdmf is None or rec.xdmf.closed:
            return False
        if not rec.n_frames:
            rec.xdmf.abort()
            return False
        rec.xdmf.close()
        return True

    outputs: dict[str, Any] = {name: _stack(v) for name, v in rec.probes.items()}
    if built.scene.kind == "static":
        outputs["load_factor"] = np.asarray(rec.loads)
    for name, (depth, force) in (rec.tool_curves().items() if rec.n_frames else []):
        outputs[f"{name}_depth"], outputs[f"{name}_force"] = depth, force
    kw = None
    if o.hdf5:
        kw = dict(times=np.asarray(rec.times), tool_forces=_stack(rec.tool_forces, (nt, 3)), tool_positions=_stack(rec.tool_positions, (nt, 3)),
                  tool_names=[t.name for t in built.tools], solver_stats={k: np.asarray(v) for k, v in rec.stats.items()}, outputs=outputs,
                  params=_params_tree(built.params), scene_text=built.scene.text)
    plot = (lambda tmp: _plot(built, rec, tmp)) if o.plot and rec.n_frames >= 1 else None
    positions = _stack(rec.positions, (built.mesh.n_nodes, 3)) if o.hdf5 and o.positions else None
    return publish_run(folder, status, message, errors=errors, frames=frames, plot=plot, good=good, results_kw=kw, positions=positions)


def _summary(built: Built, rec: _Recorder, status: str, message: str, files: dict, state_file: str | None, wall: float) -> dict[str, Any]:
    peak = None
    if built.tools and rec.n_frames:
        curves = rec.tool_curves()
        if curves:
            peak = float(max(np.max(c[1]) for c in curves.values())) + 0.0  # + 0.0: never "-0 N"
        else:
            peak = float(np.max(np.linalg.norm(np.asarray(rec.tool_forces), axis=2)))
    notes = _untouched_tools([t.name for t in built.tools], np.asarray(rec.tool_forces), rec.X) if built.tools else []
    return {
        "scene": built.scene.name,
        "status": status,
        "message": message,
        "frames": rec.n_frames,
        "t_end": rec.times[-1] if rec.times else None,
        "wall_s": round(wall, 3),
        "files": files,
        "state_file": state_file,
        "peak_tool_force_N": peak,
        "probes": {k: np.asarray(v[-1]).tolist() for k, v in rec.probes.items() if v},
        "newton_iterations": int(sum(rec.stats.get("iterations", []))),
        "notes": notes,
    }
