"""The scene description: the valid keys of every table, the spec dataclasses, the parser with
its cross-field checks, ``--set`` overrides and the built-in scenes.  See :mod:`tissuejax.scene`
for the format."""

from __future__ import annotations

import copy
import dataclasses
import os
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from ..errors import SceneError
from ..mesh import Mesh
from ..solvers import newton
from . import schema
from .kinds import kind_of_raw
from .keys import closest as _closest


# ========================================================================================
# The valid keys of every table, read from the schema (tissuejax.scene.schema)
_k = schema.keys_of
SCENE_KINDS = ("static", "quasistatic", "dynamic")
SOLVER_TYPES = tuple(schema.SOLVERS)
KIND_SOLVERS = schema.KIND_SOLVERS
RAMPS = ("load", "time", "none")
COMPONENTS = ("xyz", "x", "y", "z", "norm")

TOP_KEYS = _k(schema.SceneFile)
SCENE_KEYS = _k(schema.SceneTable)
BODY_KEYS = tuple(dict.fromkeys(_k(schema.FEMBody) + _k(schema.SpringBody)))
MATERIAL_KEYS = _k(schema.Material)
REGION_KEYS = _k(schema.Region)
SPRING_KEYS = _k(schema.Springs)
SPRING_LAW_PARAMS = schema.SPRING_LAW_PARAMS
FILE_KEYS = _k(schema.MeshFile)
LAYER_KEYS = _k(schema.Layer)
BOX_KEYS = _k(schema.Box)
RAMP_KEYS = _k(schema.Ramped)
CONSTRAINT_KEYS = {"fixed": _k(schema.Fixed), "displacement": _k(schema.Displacement)}
GRAVITY_KEYS = _k(schema.Gravity)
LOAD_KEYS = {"force": _k(schema.Force), "pressure": _k(schema.Pressure)}
TOOL_KEYS = ("name", "shape", "contact", "trajectory")
SHAPE_KEYS = {name: tuple(k for k in _k(m) if k != "shape") for name, m in schema.SHAPE_TABLES.items()}
CONTACT_KEYS = _k(schema.Contact)
BODY_CONTACT_KEYS = _k(schema.BodyContact)
TRAJECTORY_KEYS = {"indent": _k(schema.Indent), "linear": _k(schema.LinearMove), "constant": _k(schema.Constant), "keyframes": _k(schema.Keyframes)}
NEWTON_KEYS = _k(schema._Newton)
SOLVER_KEYS = {
    "static": tuple(k for k in _k(schema.Static) if k not in schema.QUASISTATIC_KEYS),
    "quasistatic": _k(schema.Static),
    "implicit": _k(schema.Implicit),
    "explicit": _k(schema.Explicit),
    "ode": _k(schema.ODE),
}
OUTPUT_KEYS = _k(schema.Output)
PROBE_KEYS = {name: _k(m) for name, m in schema.PROBES.items()}
ODE_METHODS = ("tsit5", "dopri5", "kvaerno5")
GENERATOR_ARGS = {g: tuple(k for k in _k(m) if k not in ("generator", "node_sets")) for g, m in schema.GENERATORS.items()}
"""generator name → its arguments (the valid keys of ``body.mesh`` besides generator, node_sets)."""
GENERATORS: dict[str, Callable[..., Mesh]] = schema.GENERATOR_FUNCTIONS
del _k

#: output file names inside the run directory
FILES = {"xdmf": "frames.xdmf", "xdmf_data": "frames.h5", "results": "results.h5", "plot": "plot.png", "state": "state.h5"}
#: the run files in publish order (tissuejax.output.RunFolder): the frames' data before their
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
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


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
class BodyContactSpec:
    """``[[contact]]``: contact between bodies ``bodies`` (one: self-contact), ``method``, the
    barrier's ``dhat`` [m] / the penalty's ``depth`` [m], ``stiffness`` (barrier κ [Pa], penalty
    [Pa/m]; None: the defaults of the scene reference), buffer ``capacity``."""

    name: str
    bodies: tuple[str, ...]
    method: str = "barrier"
    dhat: float | None = None
    stiffness: float | None = None
    depth: float | None = None
    capacity: int | None = None
    path: str = ""


@dataclasses.dataclass(frozen=True)
class MeshToolContactSpec:
    """``tool.contact`` of a ``shape = "mesh"`` tool: the contact term between the tool's surface
    and ``body``'s (``[[contact]]``'s settings: ``method``, barrier ``dhat`` [m] / penalty
    ``depth`` [m], ``stiffness`` (barrier κ [Pa], penalty [Pa/m]; None: the defaults),
    ``capacity``)."""

    body: str
    method: str = "barrier"
    dhat: float | None = None
    stiffness: float | None = None
    depth: float | None = None
    capacity: int | None = None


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
    """``[[tool]]``: shape and sizes [m], contact (a :class:`MeshToolContactSpec` for ``shape =
    "mesh"``, whose ``file``, ``scale`` and ``origin`` locate the surface), trajectory."""

    name: str
    shape: str
    contact: "ContactSpec | MeshToolContactSpec"
    trajectory: TrajectorySpec
    radius: float | None = None
    height: float | None = None
    length: float | None = None
    axis: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    half_extents: tuple[float, float, float] | None = None
    axes: tuple[tuple[float, float, float], ...] | None = None
    file: str | None = None
    scale: float = 1.0
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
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
    contacts: tuple[BodyContactSpec, ...] = ()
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
        return tuple(names + [ld.name for ld in self.loads] + [t.name for t in self.tools] + [c.name for c in self.contacts])


# ========================================================================================
# From the validated tables (tissuejax.scene.schema) to the spec
def _selector(value: Any, path: str, body: str | None = None) -> Selector:
    """A node selection (a name or a :class:`~tissuejax.scene.schema.Box`) at key path ``path``."""
    if isinstance(value, str):
        return Selector(name=value, body=body, path=path)
    return Selector(lo=tuple(value.min), hi=tuple(value.max), body=body, path=path)


def _ramp(t: Any) -> Ramp:
    return Ramp(t.ramp, t.ramp_time)


def _node_sets(m: Any, path: str) -> tuple[tuple[str, Selector], ...]:
    return tuple((name, _selector(box, f"{path}.node_sets.{name}")) for name, box in m.node_sets.items())


def _mesh_spec(m: Any, path: str) -> MeshSpec:
    if isinstance(m, schema.MeshFile):
        names = None if m.region_names is None else tuple(m.region_names)
        return MeshSpec(None, file=m.file, region_names=names, node_sets=_node_sets(m, path), path=path)
    args = []
    for key in schema.keys_of(type(m)):
        if key in ("generator", "node_sets") or key not in m.model_fields_set:
            continue
        v = getattr(m, key)
        if key == "layers":
            v = tuple((layer.name, layer.thickness, layer.cells) for layer in v)
        args.append((key, v))
    return MeshSpec(m.generator, tuple(args), node_sets=_node_sets(m, path), path=path)


def _material_spec(m: schema.Material, path: str) -> MaterialSpec:
    regions = tuple((name, tuple((k, getattr(r, k)) for k in ("E", "nu", "rho") if getattr(r, k) is not None)) for name, r in m.regions.items())
    return MaterialSpec(m.E, m.nu, m.rho, regions, path)


def _body_spec(b: Any, i: int) -> BodySpec:
    path = f"body[{i}]"
    spr = None
    if b.model == "springs":
        s = b.springs or schema.Springs()
        spr = SpringSpec(k=s.k, c=s.c, extra=tuple((key, getattr(s, key)) for key in SPRING_LAW_PARAMS.get(b.law, ())))
    return BodySpec(
        name=b.name or f"body{i}",
        mesh=_mesh_spec(b.mesh, f"{path}.mesh"),
        model=b.model,
        law=b.law,
        material=_material_spec(b.material, f"{path}.material"),
        springs=spr,
        dtype=b.dtype,
        path=path,
        velocity=tuple(float(v) for v in b.velocity),
    )


def _constraint_spec(c: Any, i: int) -> ConstraintSpec:
    path = f"constraint[{i}]"
    nodes = _selector(c.nodes, f"{path}.nodes", c.body)
    if c.type == "fixed":
        return ConstraintSpec("fixed", nodes, c.components, path=path)
    return ConstraintSpec("displacement", nodes, c.components, value=tuple(c.value), ramp=_ramp(c), path=path)


def _load_spec(ld: Any, i: int) -> LoadSpec:
    path = f"load[{i}]"
    common = dict(name=ld.name or f"load{i}", type=ld.type, nodes=_selector(ld.nodes, f"{path}.nodes", ld.body), ramp=_ramp(ld), path=path)
    if ld.type == "force":
        return LoadSpec(force=tuple(ld.force), distribution=ld.distribution, **common)
    return LoadSpec(pressure=ld.pressure, **common)


def trajectory_spec(m: Any) -> TrajectorySpec:
    """The :class:`TrajectorySpec` of a validated trajectory table."""
    if m.type == "indent":
        return TrajectorySpec("indent", start=tuple(m.start), direction=tuple(m.direction), depth=m.depth, t_load=m.t_load, t_hold=m.t_hold, t_unload=m.t_unload)
    if m.type == "linear":
        return TrajectorySpec("linear", start=tuple(m.start), velocity=tuple(m.velocity), t_end=m.t_end)
    if m.type == "constant":
        return TrajectorySpec("constant", start=tuple(m.position))
    positions = tuple(tuple(p) for p in m.positions)
    return TrajectorySpec("keyframes", start=positions[0], times=tuple(m.times), positions=positions)


def _tool_spec(t: Any, i: int, bodies: Sequence[str] = ()) -> ToolSpec:
    path = f"tool[{i}]"
    traj = trajectory_spec(t.trajectory)
    if t.shape == "mesh":
        c = t.contact
        body = c.body
        if body is None:
            if len(bodies) != 1:
                raise SceneError(f"{path}.contact.body is required: the scene has {len(bodies)} bodies ({', '.join(bodies)}); name the one the mesh tool touches")
            body = bodies[0]
        mc = MeshToolContactSpec(body=body, method=c.method, dhat=c.dhat, stiffness=c.stiffness, depth=c.depth, capacity=c.capacity)
        return ToolSpec(name=t.name or f"tool{i}", shape="mesh", contact=mc, trajectory=traj, file=t.file, scale=t.scale, origin=tuple(t.origin), path=path)
    kw: dict[str, Any] = {}
    for key in SHAPE_KEYS[t.shape]:
        v = getattr(t, key)
        kw[key] = tuple(tuple(r) for r in v) if key == "axes" and v is not None else (tuple(v) if isinstance(v, tuple) else v)
    if t.shape == "flat_punch" and kw["height"] is None:
        kw["height"] = kw["radius"]
    for key in ("axis", "normal"):
        if key in kw and kw[key] is None:
            if traj.unit_direction is None:
                raise SceneError(f"{path}.{key} is required: the {traj.type!r} trajectory has no direction to default it to")
            kw[key] = tuple(float(c) for c in traj.unit_direction)
    c = t.contact
    contact = ContactSpec(stiffness=c.stiffness, eps=c.eps, area_weighted=c.area_weighted, nodes=_selector(c.nodes, f"{path}.contact.nodes", c.body))
    return ToolSpec(name=t.name or f"tool{i}", shape=t.shape, contact=contact, trajectory=traj, path=path, **kw)


def _contact_spec(c: Any, i: int) -> BodyContactSpec:
    return BodyContactSpec(name=c.name or f"contact{i}", bodies=tuple(c.bodies), method=c.method, dhat=c.dhat, stiffness=c.stiffness, depth=c.depth, capacity=c.capacity, path=f"contact[{i}]")


def _solver_spec(s: Any, kind: str) -> SolverSpec:
    if s.type == "static":
        out = dict(type="static", newton=s.newton_options(), load_steps=s.load_steps)
        if kind == "quasistatic":
            out.update(times=s.times, n_steps=20 if s.n_steps is None else s.n_steps, duration=s.duration, halvings=4 if s.halvings is None else s.halvings)
        else:
            out["halvings"] = 6 if s.halvings is None else s.halvings
        return SolverSpec(**out)
    common = dict(type=s.type, duration=s.duration, alpha=s.alpha, beta=s.beta)
    if s.type == "implicit":
        return SolverSpec(newton=s.newton_options({"max_iter": 10, "rtol": 1e-6}), dt=s.dt, baraff_witkin=s.baraff_witkin, halvings=s.halvings, **common)
    if s.type == "explicit":
        auto = s.dt == "auto"
        return SolverSpec(dt=None if auto else s.dt, dt_auto=auto, safety=s.safety, scheme=s.scheme, **common)
    return SolverSpec(dt=s.dt, method=s.method, rtol=s.rtol, atol=s.atol, max_steps=s.max_steps, **common)


def _probe_spec(p: Any, i: int) -> ProbeSpec:
    path = f"output.probes[{i}]"
    if p.type == "energy":
        return ProbeSpec(p.name, "energy", term=p.term, component="norm", path=path)
    if p.type == "point_displacement":
        return ProbeSpec(p.name, p.type, point=tuple(p.point), nodes=Selector(name="all", body=p.body, path=path), component=p.component, path=path)
    return ProbeSpec(p.name, p.type, nodes=_selector(p.nodes, f"{path}.nodes", p.body), component=p.component, path=path)


def output_spec(m: schema.Output) -> OutputSpec:
    """The :class:`OutputSpec` of a validated ``[output]`` table."""
    return OutputSpec(every=m.every, xdmf=m.xdmf, hdf5=m.hdf5, plot=m.plot, positions=m.positions, probes=tuple(_probe_spec(p, i) for i, p in enumerate(m.probes)))


def _unique(names: Iterable[tuple[str, str]], what: str) -> None:
    seen: dict[str, str] = {}
    for name, path in names:
        if name in seen:
            raise SceneError(f"{path}.name = {name!r} is already used by {seen[name]}; {what} must have unique names")
        seen[name] = path


def _cross_check(scene: Scene) -> None:
    """Checks across sections that need no mesh: unique names, body references, the
    quasistatic time range, what an ODE scene can drive."""
    named = [(b.name, b.path) for b in scene.bodies] + [(ld.name, ld.path) for ld in scene.loads] + [(t.name, t.path) for t in scene.tools] + [(c.name, c.path) for c in scene.contacts]
    if scene.gravity is not None:
        named.insert(len(scene.bodies), ("gravity", "[gravity]"))
    _unique(named, "bodies, loads, tools and contacts (they name the energy terms)")
    bodies = [b.name for b in scene.bodies]
    if scene.kind != "dynamic":
        for b in scene.bodies:
            if any(b.velocity):
                raise SceneError(f'{b.path}.velocity is an initial velocity: only a dynamic scene uses it (scene.kind = "dynamic"); remove it or change the kind')
    for c in scene.contacts:
        for name in c.bodies:
            if name not in bodies:
                close = _closest(name, bodies)
                raise SceneError(f"{c.path}.bodies: unknown body {name!r}{f' (did you mean {close!r}?)' if close else ''}; bodies: {', '.join(bodies)}")

    def check_body(sel: Selector | None) -> None:
        if sel is not None and sel.body is not None and sel.body not in bodies:
            close = _closest(sel.body, bodies)
            raise SceneError(f"{sel.path}: unknown body {sel.body!r}{f' (did you mean {close!r}?)' if close else ''}; bodies: {', '.join(bodies)}")

    for c in scene.constraints:
        check_body(c.nodes)
    for ld in scene.loads:
        check_body(ld.nodes)
    for tl in scene.tools:
        if tl.shape != "mesh":
            check_body(tl.contact.nodes)
            continue
        if tl.contact.body not in bodies:
            close = _closest(tl.contact.body, bodies)
            raise SceneError(f"{tl.path}.contact.body: unknown body {tl.contact.body!r}{f' (did you mean {close!r}?)' if close else ''}; bodies: {', '.join(bodies)}")
        if scene.kind == "dynamic" and tl.contact.method == "barrier":
            raise SceneError(
                f'{tl.path}.contact.method = "barrier": a mesh tool moves by prescribed node positions, which the dynamic solvers apply without a collision check, '
                'so the barrier cannot keep the tool and the body apart; use method = "penalty" in a dynamic scene (or a quasistatic scene)'
            )
    for b in scene.bodies:
        for _, sel in b.mesh.node_sets:
            check_body(sel)
    probes = scene.output.probes
    reserved = {"load_factor"} | {f"{t.name}_{s}" for t in scene.tools for s in ("depth", "force")} | {f"{c.name}_{s}" for c in scene.contacts for s in ("force", "gap")}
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
                raise SceneError(f'{tl.path}.trajectory: an ode scene keeps the parameters fixed, so tools cannot move; use solver.type = "implicit" or "explicit", or a constant trajectory')
        for ld in list(scene.loads) + ([scene.gravity] if scene.gravity else []):
            if ld.ramp.kind == "time":
                where = getattr(ld, "path", "[gravity]")
                raise SceneError(f'{where}.ramp = "time" is not supported by an ode scene (its loads are constant); use solver.type = "implicit"')


def from_model(m: schema.SceneFile, *, text: str = "", base_dir: str | os.PathLike = ".", default_name: str = "scene") -> Scene:
    """The :class:`Scene` of a validated :class:`~tissuejax.scene.schema.SceneFile` (the checks
    across tables run here: unique names, body references, what the solver can drive)."""
    kind = m.scene.kind
    info = SceneInfo(m.scene.name or default_name, m.scene.description, kind)
    tools_ = tuple(_tool_spec(t, i, [b.name or f"body{j}" for j, b in enumerate(m.body)]) for i, t in enumerate(m.tool))
    solver = _solver_spec(m.solver, kind)
    if kind == "quasistatic" and solver.times is None and solver.duration is None:
        end = max((t.trajectory.end_time for t in tools_), default=0.0)
        solver = dataclasses.replace(solver, duration=end if end > 0 else 1.0)
    gravity = None if m.gravity is None else GravitySpec(tuple(m.gravity.g), _ramp(m.gravity))
    scene = Scene(
        info=info,
        bodies=tuple(_body_spec(b, i) for i, b in enumerate(m.body)),
        constraints=tuple(_constraint_spec(c, i) for i, c in enumerate(m.constraint)),
        gravity=gravity,
        loads=tuple(_load_spec(ld, i) for i, ld in enumerate(m.load)),
        tools=tools_,
        contacts=tuple(_contact_spec(c, i) for i, c in enumerate(m.contact)),
        solver=solver,
        output=output_spec(m.output),
        text=text or m.to_toml(),
        base_dir=str(base_dir),
    )
    _cross_check(scene)
    return scene


def parse_scene(raw: Mapping[str, Any] | schema.SceneFile, *, text: str = "", base_dir: str | os.PathLike = ".", default_name: str = "scene") -> Scene:
    """Validate a TOML document (already parsed into a dict), or a Python-built
    :class:`~tissuejax.scene.schema.SceneFile`, into a :class:`Scene`.  Raises one
    :class:`SceneError` naming the key path of every problem (the first on its first line)."""
    if not isinstance(raw, schema.SceneFile):
        kind = kind_of_raw(raw)  # e.g. a body with model = "lem": the long-element scene keys
        if kind is not None:
            return kind.parse(raw, text=text, base_dir=base_dir, default_name=default_name)
    return from_model(schema.validate(raw), text=text, base_dir=base_dir, default_name=default_name)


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


def load_scene(source: str | os.PathLike | schema.SceneFile, overrides: Sequence[str] = ()) -> Scene:
    """Parse and validate a scene: ``source`` is a path to a ``.toml`` file, the TOML text itself
    or a Python-built :class:`~tissuejax.scene.schema.SceneFile`; ``overrides`` are ``key=value``
    strings (:func:`apply_overrides`)."""
    if isinstance(source, schema.SceneFile):
        if not overrides:
            return from_model(source, base_dir=Path.cwd())
        source = source.to_toml()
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
