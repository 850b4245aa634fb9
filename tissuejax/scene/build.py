"""Building a parsed scene: meshes, bodies, terms, tools, probes and the solver, composed into
:class:`Built` (only the terms the scene names).  See :mod:`tissuejax.scene` for the format."""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import CollisionError, SceneError
from .. import atomic
from .. import terms, tools
from ..collision import contact
from ..mesh import Mesh, MeshError
from ..mesh import io as tio
from ..models import fem, springs
from ..solvers import dynamic, newton, static
from ..solvers import system as sysm
from .kinds import kind_of_scene
from . import mesh_tool
from .keys import closest as _closest
from .spec import GENERATORS, BodyContactSpec, BodySpec, LoadSpec, MaterialSpec, MeshSpec, ProbeSpec, Scene, Selector, ToolSpec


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
    per tool; kinematic ((nodes (V,) int, Trajectory) per mesh tool: nodes whose targets
    translate rigidly by p(t) − p(0)).  Static: disp_ramps ((kind, T) per displacement),
    load_ramps ((term, kind, T)), tool_names."""

    x_rest: jax.Array
    owner: jax.Array
    disp: jax.Array
    trajectories: tuple
    disp_ramps: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    load_ramps: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    tool_names: tuple = dataclasses.field(default=(), metadata=dict(static=True))
    kinematic: tuple = ()

    def params_at(self, params: Mapping, t, s) -> dict:
        """Parameters at time t [s] and load factor s: ramped loads, tools on their trajectories."""
        out = dict(params)
        for name, kind, T in self.load_ramps:
            f = ramp_factor(kind, T, t, s)
            out[name] = {k: v * f for k, v in params[name].items()}
        for name, traj in zip(self.tool_names, self.trajectories):
            p = dict(params[name])
            p["tool"] = tools.tool_at(p["tool"], traj, t)
            out[name] = p
        return out

    def targets_at(self, t, s) -> jax.Array:
        """Dirichlet targets x_fixed (N,3) [m] at time t and load factor s (mesh-tool nodes
        moved rigidly along their trajectories)."""
        x = self.x_rest
        if self.disp_ramps:
            f = jnp.stack([jnp.asarray(ramp_factor(k, T, t, s), self.x_rest.dtype) for k, T in self.disp_ramps] + [jnp.zeros((), self.x_rest.dtype)])
            comp = jnp.arange(3)[None, :]
            x = x + self.disp[self.owner, comp] * f[self.owner]
        for nodes, traj in self.kinematic:
            x = x.at[nodes].add((traj.position_at(t) - traj.positions[0]).astype(x.dtype))
        return x


def ramp_factor(kind: str, T: float, t, s):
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


def scene_error(path: str, err: Exception) -> SceneError:
    if isinstance(err, KeyError) and err.args:
        msg = str(err.args[0])
    elif isinstance(err, OSError):  # "mesh file not found: P", not "[Errno 2] mesh file not found: P: 'P'"
        msg = atomic.os_error_text(err)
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
            mesh = GENERATORS[spec.generator](**spec.kwargs)
    except (MeshError, KeyError, ValueError, FileNotFoundError, TypeError) as err:
        raise scene_error(spec.path, err) from None
    extra = {}
    for name, sel in spec.node_sets:
        ids = box_nodes(mesh.nodes, sel)
        if ids.size == 0:
            raise SceneError(f"{sel.path}: the box selects no node of this mesh (bounding box {mesh.nodes.min(0).round(6).tolist()}..{mesh.nodes.max(0).round(6).tolist()})")
        extra[name] = ids
    return mesh.with_node_sets(**extra) if extra else mesh


def box_nodes(X: np.ndarray, sel: Selector) -> np.ndarray:
    tol = 1e-9 * max(float(np.linalg.norm(X.max(0) - X.min(0))), 1e-12)
    lo, hi = np.asarray(sel.lo) - tol, np.asarray(sel.hi) + tol
    return np.nonzero(np.all((X >= lo) & (X <= hi), axis=1))[0]


def _select(bodies: Sequence[BuiltBody], sel: Selector) -> np.ndarray:
    """Global node indices selected by ``sel`` (errors name the selector's key path)."""
    pool = [b for b in bodies if sel.body is None or b.name == sel.body]
    if sel.name is None:
        ids = np.concatenate([box_nodes(b.mesh.nodes, sel) + b.offset for b in pool])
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
        raise SceneError(f'{sel.path}: node set {sel.name!r} exists in bodies {[b.name for b in hits]}; add body = "..." to choose one')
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
        nodes=np.concatenate([b.mesh.nodes for b in bodies]),
        tets=cat("tets"),
        surface=cat("surface"),
        edges=cat("edges"),
        regions=np.concatenate(regions).astype(np.int32),
        region_names=tuple(names),
        node_sets=sets,
    )


def _region_values(mat: MaterialSpec, key: str, mesh: Mesh) -> float | dict[str, float] | None:
    """Scalar default, or {region: value} with the per-region overrides (every region needs one)."""
    over = {}
    for rname, vals in mat.regions:
        if rname not in mesh.region_names:
            close = _closest(rname, mesh.region_names)
            raise SceneError(f"{mat.path}.regions.{rname}: the mesh has no region {rname!r}{f' (did you mean {close!r}?)' if close else ''}; regions: {', '.join(mesh.region_names)}")
        for k, v in vals:
            if k == key:
                over[rname] = v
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


def _cast(tree: Any, dtype) -> Any:
    return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def _body_term(spec: BodySpec, b: BuiltBody, n_total: int, dtype) -> tuple[terms.Term, Any, np.ndarray]:
    """The energy term, its parameters and the lumped nodal masses (n,) [kg] of one body."""
    mesh, mat = b.mesh, spec.material
    rho = _region_values(mat, "rho", mesh)
    if rho is None:
        raise SceneError(f"{mat.path}.rho is required (the lumped nodal masses)")
    mass = mesh.lumped(_per_tet(rho, mesh))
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
                k = springs.rigidity_from_modulus(sb, E)
            params = _cast(springs.make_params(sb, k=k, c=sp.c, **dict(sp.extra)), dtype)
            term = terms.spring_term(spec.name, sb)
    except SceneError:
        raise
    except (ValueError, KeyError) as err:
        raise scene_error(spec.path, err) from None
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
                raise SceneError(f'{ld.path}.nodes: none of the selected nodes is on the surface; use distribution = "uniform"')
            f[ids] = np.outer(area / area.sum(), ld.force)
        return f
    inset = np.zeros(mesh.n_nodes, bool)
    inset[ids] = True
    faces = mesh.surface[np.all(inset[mesh.surface], axis=1)]
    if faces.shape[0] == 0:
        raise SceneError(f"{ld.path}.nodes: no boundary triangle has all three nodes in {ld.nodes.describe()}; select a surface patch")
    return terms.pressure_forces(mesh.nodes, faces, ld.pressure)


def make_trajectory(spec: ToolSpec, dtype) -> tools.Trajectory:
    """The :class:`~tissuejax.tools.Trajectory` of a tool's ``trajectory`` table."""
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
    except tools.ToolError as err:
        raise scene_error(spec.path, err) from None
    return traj.__class__(jnp.asarray(traj.times, dtype), jnp.asarray(traj.positions, dtype))


def make_tool(spec: ToolSpec, dtype) -> tuple[tools.Tool, tools.Trajectory]:
    tr = spec.trajectory
    traj = make_trajectory(spec, dtype)
    try:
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
        raise scene_error(spec.path, err) from None
    return tool.astype(dtype), traj


def _tool_term(spec: ToolSpec, bodies: Sequence[BuiltBody], mesh: Mesh, dtype) -> tuple[terms.Term, dict, BuiltTool]:
    tool, traj = make_tool(spec, dtype)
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
class BuiltContact:
    """A ``[[contact]]`` in the system: its term name, the bodies it joins (one: self-contact),
    their surfaces (global node ids) and the nodes of the last body (the recorded contact force
    acts on them)."""

    name: str
    bodies: tuple[str, ...]
    surfaces: tuple
    nodes: np.ndarray
    method: str


def _body_moduli(spec: BodySpec) -> list[float]:
    m = spec.material
    vals = [m.E] if m.E is not None else []
    vals += [v for _, kv in m.regions for k, v in kv if k == "E"]
    return [float(v) for v in vals if v is not None]


def _contact_term(spec: BodyContactSpec, scene: Scene, bodies: Sequence[BuiltBody], mesh: Mesh, dtype) -> tuple[terms.Term, dict, BuiltContact]:
    """The contact term of a ``[[contact]]`` entry with its defaults (scene reference), after
    checking the start: bodies that intersect refuse the barrier (it needs an
    intersection-free start), a self-contact whose d̂ exceeds the rest gaps is refused."""
    by_name = {b.name: b for b in bodies}
    specs = {b.name: b for b in scene.bodies}
    X = mesh.nodes
    surfaces = tuple(contact.surface_of(n, by_name[n].mesh.surface + by_name[n].offset, X) for n in spec.bodies)
    h = float(np.mean([np.linalg.norm(X[s.edges[:, 1]] - X[s.edges[:, 0]], axis=1).mean() for s in surfaces]))
    moduli = [E for n in spec.bodies for E in _body_moduli(specs[n])]
    if not moduli:
        raise SceneError(f"{spec.path}.stiffness is required: the bodies {list(spec.bodies)} give no Young's modulus to default it from")
    E_min = min(moduli)
    label = f"bodies {spec.bodies[0]!r} and {spec.bodies[1]!r}" if len(spec.bodies) == 2 else f"body {spec.bodies[0]!r}"
    try:
        cb = contact.make_contact(surfaces, X, method=spec.method, capacity=spec.capacity, dtype=dtype)
    except CollisionError as err:
        raise SceneError(f"{spec.path}: {err}") from None
    if spec.method == "barrier":
        dhat = spec.dhat if spec.dhat is not None else 0.1 * h
        params = {"kappa": spec.stiffness if spec.stiffness is not None else E_min, "dhat": dhat}
    else:
        params = {"stiffness": spec.stiffness if spec.stiffness is not None else 10.0 * E_min / h, "depth": spec.depth if spec.depth is not None else 2.0 * h}
    hit = contact.intersections(X, surfaces)
    if len(hit) and spec.method == "barrier":
        where = np.round(X[hit[0, :2]].mean(axis=0), 6).tolist()
        raise SceneError(
            f"{spec.path}: {label} intersect at the start ({len(hit)} surface edges cross triangles, the first near {where} m); "
            'the barrier needs an intersection-free start: move them apart, or use method = "penalty" (which pushes an interpenetration out)'
        )
    params = _cast({k: float(v) for k, v in params.items()}, dtype)
    if spec.method == "barrier" and len(spec.bodies) == 1:  # (two bodies closer than d̂ are pushed apart from the first step)
        d0 = float(_jit_min_distance(jnp.asarray(X, dtype), cb, params))
        if d0 < float(params["dhat"]):
            raise SceneError(
                f"{spec.path}.dhat = {float(params['dhat']):.4g} m is larger than the rest distance {d0:.4g} m between surface features of {label} that share no node: "
                f"the barrier would push the body apart at rest; use dhat < {d0:.3g} m"
            )
    last = by_name[spec.bodies[-1]]
    return terms.contact_term(spec.name, cb), params, BuiltContact(spec.name, tuple(spec.bodies), surfaces, last.nodes, spec.method)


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

    def evaluate(self, x: np.ndarray, X: np.ndarray, ctx: "FrameContext") -> np.ndarray:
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
    contacts: tuple = ()
    mesh_tools: tuple = ()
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
_jit_min_distance = jax.jit(contact.min_distance)


@functools.lru_cache(maxsize=32)
def _solve_fn(options: newton.Newton) -> Callable:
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
    kind = kind_of_scene(scene)  # e.g. a long-element body: its own builder (tissuejax.lem.scene)
    if kind is not None:
        return kind.build(scene)
    dtype = jnp.float32 if scene.bodies[0].dtype == "float32" else jnp.float64
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise SceneError(
            "the scene's bodies are float64 (the default) but JAX runs in float32: call tissuejax.enable_x64() first "
            '(or set JAX_ENABLE_X64=1; the tissuejax command does it unless TISSUEJAX_X64=0), or set dtype = "float32" on the bodies'
        )
    bodies, offset = [], 0
    for spec in scene.bodies:
        m = _make_mesh(spec.mesh, scene.base_dir)
        bodies.append(BuiltBody(spec.name, m, offset, spec.model, spec.law))
        offset += m.n_nodes
    mesh = _combine(bodies)
    # mesh tools: their vertices are kinematic nodes after the bodies' (scene.mesh_tool)
    mesh_tools, X_tools = mesh_tool.place(scene, bodies, mesh.n_nodes, lambda ts: make_trajectory(ts, dtype))
    mesh = mesh_tool.with_tool_nodes(mesh, X_tools)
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
        if ts.shape == "mesh":
            continue
        term, p, bt = _tool_term(ts, bodies, mesh, dtype)
        term_list.append(term)
        params[ts.name] = p
        built_tools.append(bt)
    built_contacts = []
    for cs in scene.contacts:
        term, p, bc = _contact_term(cs, scene, bodies, mesh, dtype)
        term_list.append(term)
        params[cs.name] = p
        built_contacts.append(bc)
    by_name, tool_specs = {b.name: b for b in bodies}, {ts.name: ts for ts in scene.tools}
    for mt in mesh_tools:
        spec = tool_specs[mt.name]
        b = by_name[mt.body]
        moduli = _body_moduli(next(bs for bs in scene.bodies if bs.name == mt.body))
        term, p = mesh_tool.tool_term(mt, spec, b.mesh.surface + b.offset, moduli, mesh.nodes, dtype)
        term_list.append(term)
        params[mt.name] = p
    fixed, owner, table, disp_ramps = _fixed_and_targets(scene, bodies, mesh.nodes)
    for mt in mesh_tools:  # kinematic: every DOF prescribed (their targets follow the trajectory)
        fixed[mt.nodes] = True
    try:
        system = sysm.make_system(term_list, mass, fixed)
    except ValueError as err:
        raise SceneError(f"cannot compose the system: {err}") from None
    x_rest = jnp.asarray(mesh.nodes, dtype)
    drive = Drive(
        x_rest=x_rest,
        owner=jnp.asarray(owner),
        disp=jnp.asarray(table, dtype),
        trajectories=tuple(bt.trajectory for bt in built_tools),
        disp_ramps=disp_ramps,
        load_ramps=tuple(load_ramps),
        tool_names=tuple(bt.name for bt in built_tools),
        kinematic=tuple((jnp.asarray(mt.nodes, jnp.int32), mt.trajectory) for mt in mesh_tools),
    )
    probes = tuple(_make_probe(p, bodies, mesh.nodes) for p in scene.output.probes)
    common = dict(
        scene=scene,
        mesh=mesh,
        bodies=tuple(bodies),
        system=system,
        params=params,
        drive=drive,
        tools=tuple(built_tools),
        probes=probes,
        x_rest=x_rest,
        contacts=tuple(built_contacts),
        mesh_tools=mesh_tools,
    )
    return _build_solver(scene, common)


@jax.jit
def _contact_fill(x, body, params):
    return contact.fill(x, body, params)[0]


def grow_contacts(built: Built, x: Any) -> Built:
    """``built`` with every ``[[contact]]`` candidate buffer that the configuration x fills
    past half grown (twice its count, a power of two) and the solver re-bound to the new
    sizes, with a warning (:func:`tissuejax.collision.contact.grow`; the next solve
    recompiles); ``built`` itself when every buffer has room.  The runners call it after each
    accepted step, so a buffer grows before it can overflow (an overflow would make the
    energy NaN and stop the solve, never drop a contact)."""
    names = [bc.name for bc in built.contacts] + [mt.name for mt in built.mesh_tools]
    if not names:
        return built
    bodies = list(built.system.bodies)
    changed = False
    for name in names:
        i = built.system.names.index(name)
        counts = np.asarray(_contact_fill(jnp.asarray(x), bodies[i], built.params[name]))
        grown = contact.grow(bodies[i], counts)
        if grown is not bodies[i]:
            bodies[i], changed = grown, True
    if not changed:
        return built
    system = dataclasses.replace(built.system, bodies=tuple(bodies))
    s = built.scene.solver
    if s.type == "static":
        return dataclasses.replace(built, system=system, solve=_bind(_solve_fn(s.newton), system, built.drive, built.amg, built.plan))
    if s.type == "implicit":
        opts = dynamic.ImplicitOptions(alpha=s.alpha, beta=s.beta, baraff_witkin=s.baraff_witkin, newton=s.newton)
        return dataclasses.replace(built, system=system, step=_bind(_implicit_fn(opts), system, built.drive, built.amg, built.plan))
    if s.type == "explicit":
        return dataclasses.replace(built, system=system, step=_bind(_explicit_fn(s.scheme, s.alpha, s.beta), system, built.drive))
    return dataclasses.replace(built, system=system)


def _check_assembled(scene: Scene, system: sysm.System, options: newton.Newton | None) -> None:
    if options is not None and options.precond == "lu" and not system.assembled:
        raise SceneError('solver: precond = "lu" factors the assembled tangent, but a term has no Hessian hook; use another preconditioner (e.g. "none" with operator = "matrix_free")')
    if options is not None and options.operator == "assembled" and not system.assembled:
        raise SceneError('solver: a term has no Hessian hook, so the tangent cannot be assembled; set solver.operator = "matrix_free" (with linear = "cg")')


def _build_solver(scene: Scene, common: dict) -> Built:
    s = scene.solver
    system, drive, params, x_rest = common["system"], common["drive"], common["params"], common["x_rest"]
    dtype = x_rest.dtype
    if s.type == "static":
        _check_assembled(scene, system, s.newton)
        amg, plan = static.prepare(system, _jit_params_at(drive, params, jnp.zeros((), dtype), jnp.ones((), dtype)), x_rest, s.newton)
        solve = _bind(_solve_fn(s.newton), system, drive, amg, plan)
        return Built(**common, state0=x_rest, solve=solve, amg=amg, plan=plan)
    v0 = np.zeros(x_rest.shape)
    for spec, b in zip(scene.bodies, common["bodies"]):
        v0[b.offset : b.offset + b.n_nodes] = spec.velocity
    v0[np.asarray(system.fixed)] = 0.0
    state0 = dynamic.State(x_rest, jnp.asarray(v0, dtype), jnp.zeros((), dtype))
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
                RuntimeWarning,
                stacklevel=3,
            )


class FrameContext:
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
