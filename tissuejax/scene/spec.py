"""The scene description: the valid keys of every table, the spec dataclasses, the parser with
its cross-field checks, ``--set`` overrides and the built-in scenes.  See :mod:`tissuejax.scene`
for the format."""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..errors import SceneError
from .. import mesh as tmesh
from ..mesh import Mesh
from ..models import fem, springs
from ..solvers import linear, newton
from .kinds import kind_of_raw
from .keys import REQUIRED as _REQUIRED, Table as _Table, boolean as _boolean, choice as _choice, closest as _closest, direction as _direction, discriminator as _discriminator, int_vector as _int_vector, integer as _integer, sequence as _list, identifier as _name, _projection, real as _real, reals as _reals, show as _show, string as _string, tables as _tables, vector as _vector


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


def parse_ramp(t: _Table) -> Ramp:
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
    return ConstraintSpec("displacement", nodes, comps, value=t.get("value", _vector(3)), ramp=parse_ramp(t), path=path)


def _parse_load(v: Any, i: int) -> LoadSpec:
    path = f"load[{i}]"
    kind = _discriminator(v, path, "type", tuple(LOAD_KEYS))
    t = _Table(v, path, LOAD_KEYS[kind])
    common = dict(name=t.get("name", _name, f"load{i}"), type=kind, nodes=_parse_selector(t), ramp=parse_ramp(t), path=path)
    if kind == "force":
        return LoadSpec(force=t.get("force", _vector(3)), distribution=t.get("distribution", _choice(("uniform", "area")), "uniform"), **common)
    return LoadSpec(pressure=t.get("pressure", _real()), **common)


def _parse_contact(v: Any, path: str) -> ContactSpec:
    t = _Table(v, path, CONTACT_KEYS)
    return ContactSpec(
        stiffness=t.get("stiffness", _real("(0, inf)")), eps=t.get("eps", _real("(0, inf)"), 1e-4),
        area_weighted=t.get("area_weighted", _boolean, True), nodes=_parse_selector(t, default=Selector(name="surface")),
    )


def parse_trajectory(v: Any, path: str) -> TrajectorySpec:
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
    traj = t.get("trajectory", parse_trajectory)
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


def parse_output(v: Any) -> OutputSpec:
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
    kind = kind_of_raw(raw)  # e.g. a body with model = "lem": the long-element scene keys
    if kind is not None:
        return kind.parse(raw, text=text, base_dir=base_dir, default_name=default_name)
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
        gravity = GravitySpec(gt.get("g", _vector(3), (0.0, 0.0, -9.81)), parse_ramp(gt))
    scene = Scene(
        info=info,
        bodies=bodies,
        constraints=tuple(_parse_constraint(c, i) for i, c in enumerate(top.get("constraint", _tables, []))),
        gravity=gravity,
        loads=tuple(_parse_load(ld, i) for i, ld in enumerate(top.get("load", _tables, []))),
        tools=tools_,
        solver=solver,
        output=parse_output(top.raw("output")),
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


