"""Rigid tools given as triangle meshes (``[[tool]]`` with ``shape = "mesh"``; issue 24 item 4).

A mesh tool reuses the contact machinery of ``[[contact]]`` instead of a contact code of its own:

* its vertices become extra rows of the system's node array (after every body's nodes):
  *kinematic* nodes with zero mass whose every DOF is prescribed; their Dirichlet targets move
  rigidly with the trajectory (:class:`~tissuejax.scene.build.Drive` ``kinematic``: x(t) =
  X + p(t) − p(0)); no elastic term touches them;
* the contact between its surface and one body's surface is a
  :func:`tissuejax.collision.contact.make_contact` energy term (barrier or penalty, the
  ``[[contact]]`` settings and defaults), named after the tool;
* the force the tissue exerts on the tool is the contact force on its nodes, −Σ ∂E/∂x_i over
  the tool's nodes [N], and the torque about its reference point c (the trajectory's position)
  is Σ (x_i − c) × (−∂E/∂x_i) [N·m] (:func:`reaction`).

The surface must be closed and manifold — every edge shared by exactly two triangles, which
traverse it in opposite directions (:func:`check_surface`): otherwise a
:class:`~tissuejax.errors.SceneError` names the offending edges (the first few vertex pairs,
0-based in the file's vertex order, with the first one's coordinates, and their count).  A
closed component whose enclosed volume is negative (inside-out: normals pointing inward) is
flipped with a ``UserWarning`` — the documented fallback; every connected component is taken as
a solid of its own (a hollow tool whose cavity is a separate inward-facing shell is not
supported).

Barrier tools in static / quasistatic scenes: the prescribed motion of a step moves the tool
nodes to their targets before Newton's first iteration, without the line search's
continuous-collision check.  :func:`predict` therefore moves the body nodes the tool is
touching (non-zero contact force) with the tool's translation and checks the whole predicted
motion with :func:`tissuejax.collision.contact.max_step`; a step whose prediction would
cross is refused (``newton`` status 4), and the runner bisects it (``solver.halvings``).  Dynamic
scenes take penalty mesh tools only (:mod:`tissuejax.scene.spec`).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..collision import contact
from ..errors import CollisionError, SceneError
from ..mesh import Mesh, MeshError
from ..mesh import io as tio
from .. import terms, tools

__all__ = ["BuiltMeshTool", "check_surface", "read_tool_surface", "place", "with_tool_nodes", "tool_term", "reaction", "predict", "REFUSED"]

REFUSED = 4
"""The Newton status of a step refused before solving: its predicted start would cross a barrier."""

_SHOW = 5  # offending edges listed in a message


@dataclasses.dataclass(frozen=True, eq=False)
class BuiltMeshTool:
    """A mesh tool in the system: its term name, trajectory, its nodes (global ids, one per
    vertex), its triangles (global ids, outward), the body it touches and that body's nodes,
    the unit indentation direction (None without one) and the start of its reference point."""

    name: str
    trajectory: tools.Trajectory
    nodes: np.ndarray
    faces: np.ndarray
    body: str
    body_nodes: np.ndarray
    direction: np.ndarray | None
    start: np.ndarray
    method: str = "barrier"
    path: str = ""

    @property
    def offset(self) -> int:
        return int(self.nodes[0])


def _edge_list(pairs: np.ndarray, points: np.ndarray) -> str:
    shown = ", ".join(f"({int(a)}, {int(b)})" for a, b in pairs[:_SHOW])
    more = f" and {len(pairs) - _SHOW} more" if len(pairs) > _SHOW else ""
    a, b = pairs[0]
    where = f"; the first joins {np.round(points[a], 6).tolist()} and {np.round(points[b], 6).tolist()}"
    return f"{shown}{more}{where}"


def check_surface(points: np.ndarray, triangles: np.ndarray, what: str) -> np.ndarray:
    """The triangles (F, 3) of a closed, manifold, consistently oriented surface with every
    connected component facing outward (positive enclosed volume; an inside-out component is
    flipped with a ``UserWarning``).  Raises :class:`SceneError` naming the offending edges
    (vertex pairs, 0-based) when an edge belongs to one triangle (open), to more than two
    (non-manifold), or to two that traverse it in the same direction (inconsistent
    orientation).  ``what`` starts the messages (e.g. ``tool[0].file 'probe.obj'``)."""
    tri = np.asarray(triangles, np.int64)
    he = tri[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # directed half-edges
    und, inv, cnt = np.unique(np.sort(he, axis=1), axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    need = "a mesh tool needs a closed, manifold surface: every edge shared by exactly two triangles"
    open_ = und[cnt == 1]
    if open_.size:
        raise SceneError(f"{what}: the surface is open: {len(open_)} edge(s) belong to one triangle only (vertex pairs {_edge_list(open_, points)}); {need}; close the holes")
    multi = und[cnt > 2]
    if multi.size:
        raise SceneError(f"{what}: the surface is not manifold: {len(multi)} edge(s) are shared by more than two triangles (vertex pairs {_edge_list(multi, points)}); {need}")
    # each undirected edge has two half-edges: consistent when they run in opposite directions
    forward = he[:, 0] < he[:, 1]
    n_fwd = np.bincount(inv, weights=forward, minlength=len(und))
    bad = und[n_fwd != 1]
    if bad.size:
        raise SceneError(
            f"{what}: the triangles are not consistently oriented: {len(bad)} edge(s) are traversed in the same direction by both of their triangles "
            f"(vertex pairs {_edge_list(bad, points)}); {need}, each pair in opposite directions (fix the face winding)"
        )
    # connected components (by shared vertices), each oriented outward
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = int(points.shape[0])
    g = coo_matrix((np.ones(len(und)), (und[:, 0], und[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    comp = label[tri[:, 0]]
    p = points[tri]
    vol6 = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2]))
    scale = float(np.linalg.norm(points.max(0) - points.min(0))) ** 3
    out = tri.copy()
    flipped = []
    for c in np.unique(comp):
        sel = comp == c
        v = float(vol6[sel].sum()) / 6.0
        if abs(v) <= 1e-12 * scale:
            raise SceneError(f"{what}: a closed component of {int(sel.sum())} triangles encloses no volume ({v:.3g} m³); a mesh tool needs a solid")
        if v < 0:
            out[sel] = out[sel][:, [0, 2, 1]]
            flipped.append(int(sel.sum()))
    if flipped:
        warnings.warn(
            f"{what}: the surface is inside-out (negative enclosed volume: its triangles face inward); flipped {sum(flipped)} triangle(s) of {len(flipped)} component(s) so that they face outward",
            UserWarning,
            stacklevel=3,
        )
    return out


def read_tool_surface(spec: Any, base_dir: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) [m] at the tool's start, triangles (F, 3) outward, local ids) of the
    mesh tool ``spec`` (a :class:`~tissuejax.scene.spec.ToolSpec`): the file read with
    :func:`tissuejax.mesh.io.read_surface`, checked (:func:`check_surface`), placed at
    x = scale · (v − origin) + trajectory start."""
    p = Path(spec.file)
    p = p if p.is_absolute() else Path(base_dir) / p
    what = f"{spec.path}.file {spec.file!r}"
    try:
        surf = tio.read_surface(p)
    except (MeshError, ValueError, OSError) as err:
        msg = str(err) if not isinstance(err, OSError) else f"cannot read {p}: {err.strerror or err}"
        raise SceneError(f"{what}: {msg}") from None
    tri = check_surface(surf.nodes, surf.triangles, what)
    X = float(spec.scale) * (np.asarray(surf.nodes, float) - np.asarray(spec.origin, float)) + np.asarray(spec.trajectory.start, float)
    return X, tri


def place(scene: Any, bodies: Sequence[Any], n_nodes: int, make_trajectory: Any) -> tuple[tuple[BuiltMeshTool, ...], np.ndarray]:
    """The scene's mesh tools placed after the ``n_nodes`` body nodes, and their rest vertices
    (V_total, 3) [m].  ``make_trajectory(spec)`` builds a tool's :class:`~tissuejax.tools.Trajectory`."""
    out, X, off = [], [], n_nodes
    by_name = {b.name: b for b in bodies}
    for ts in scene.tools:
        if ts.shape != "mesh":
            continue
        V, tri = read_tool_surface(ts, scene.base_dir)
        ids = np.arange(off, off + V.shape[0])
        b = by_name[ts.contact.body]
        out.append(BuiltMeshTool(ts.name, make_trajectory(ts), ids, tri + off, b.name, b.nodes, ts.trajectory.unit_direction, np.asarray(ts.trajectory.start, float), ts.contact.method, ts.path))
        X.append(V)
        off += V.shape[0]
    return tuple(out), (np.concatenate(X) if X else np.zeros((0, 3)))


def with_tool_nodes(mesh: Mesh, X_tools: np.ndarray) -> Mesh:
    """``mesh`` with the tool vertices appended as nodes no element, surface triangle or edge
    references (the outputs carry their positions; body selections never see them)."""
    if not len(X_tools):
        return mesh
    return dataclasses.replace(mesh, nodes=np.concatenate([mesh.nodes, X_tools]))


def _mean_edge(X: np.ndarray, faces: np.ndarray) -> float:
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    return float(np.linalg.norm(X[e[:, 1]] - X[e[:, 0]], axis=1).mean())


_jit_min_distance = jax.jit(contact.min_distance)


def tool_term(mt: BuiltMeshTool, spec: Any, body_surface: np.ndarray, moduli: Sequence[float], X: np.ndarray, dtype) -> tuple[terms.Term, dict]:
    """The contact term of a mesh tool (its name is the tool's) and its parameters, with the
    defaults of ``[[contact]]`` taken from the *body*: barrier d̂ = a tenth of its mean surface
    edge, κ = its smallest Young's modulus; penalty k = 10 E_min / h, depth = 2 h.  The barrier
    refuses a tool that intersects the body at the start."""
    c = spec.contact
    body_s = contact.surface_of(mt.body, body_surface, X)
    try:
        tool_s = contact.surface_of(mt.name, mt.faces, X)
        cb = contact.make_contact([body_s, tool_s], X, method=c.method, capacity=c.capacity, dtype=dtype)
    except CollisionError as err:
        raise SceneError(f"{spec.path}: {err}") from None
    if c.method == "penalty":
        # one-sided, like the analytic tools: the body's surface nodes inside the tool.  The tool's
        # vertices inside the body are not penalised: a rigid tool's corners switch between the
        # body's surface triangles as it deforms, which stalled Newton (a box pressed into a block:
        # the line search stopped at a residual of 15 % of the force)
        cb = dataclasses.replace(cb, families=cb.families[:1], closest_sign=True)
    h = _mean_edge(X, body_s.faces)
    if not moduli and c.stiffness is None:
        raise SceneError(f"{spec.path}.contact.stiffness is required: body {mt.body!r} gives no Young's modulus to default it from")
    E_min = min(moduli) if moduli else 0.0
    if c.method == "barrier":
        params = {"kappa": c.stiffness if c.stiffness is not None else E_min, "dhat": c.dhat if c.dhat is not None else 0.1 * h}
    else:
        params = {"stiffness": c.stiffness if c.stiffness is not None else 10.0 * E_min / h, "depth": c.depth if c.depth is not None else 2.0 * h}
    params = {k: jnp.asarray(float(v), dtype) for k, v in params.items()}
    if c.capacity is None:
        cb = _sized(cb, mt, params, X, dtype)
    if c.method == "barrier":
        hit = contact.intersections(X, [body_s, tool_s])
        if len(hit):
            where = np.round(X[hit[0, :2]].mean(axis=0), 6).tolist()
            raise SceneError(
                f"{spec.path}: mesh tool {mt.name!r} and body {mt.body!r} intersect at the start ({len(hit)} surface edges cross triangles, the first near {where} m); "
                'the barrier needs an intersection-free start: start the trajectory outside the body, or use contact.method = "penalty"'
            )
        d0 = float(_jit_min_distance(jnp.asarray(X, dtype), cb, params))
        if d0 < float(params["dhat"]):
            warnings.warn(
                f"{spec.path}: mesh tool {mt.name!r} starts {d0:.3g} m from body {mt.body!r}, within dhat = {float(params['dhat']):.3g} m: the barrier repels them from the first step",
                UserWarning,
                stacklevel=3,
            )
    return terms.contact_term(mt.name, cb), params


_jit_fill = jax.jit(lambda x, body, params: contact.fill(x, body, params)[0])


def _sized(cb: contact.ContactBody, mt: BuiltMeshTool, params: dict, X: np.ndarray, dtype) -> contact.ContactBody:
    """``cb`` with buffers for twice the candidate pairs found with the tool at each keyframe
    of its trajectory over the undeformed body (the tool's path is known in advance, so the
    first solves never overflow; the runners grow them further as the body deforms)."""
    most = None
    for p in np.asarray(mt.trajectory.positions, float):
        x = np.array(X, float)
        x[mt.nodes] += p - np.asarray(mt.trajectory.positions[0], float)
        n = np.asarray(_jit_fill(jnp.asarray(x, dtype), cb, params))
        most = n if most is None else np.maximum(most, n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return contact.grow(cb, most)


@jax.jit
def reaction(x: jax.Array, body: contact.ContactBody, params: Any, nodes: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(contact forces (N, 3) [N] of the tool's term, the force the tissue exerts on the tool
    (3,) [N] = −Σ ∂E/∂x_i over its ``nodes``, the torque about its reference point ``c`` (3,)
    [N·m] = Σ (x_i − c) × (−∂E/∂x_i))."""
    f = -jax.grad(contact.energy)(x, contact.with_cache(body, None), params)
    ft = f[nodes]
    return f, jnp.sum(ft, axis=0), jnp.sum(jnp.cross(x[nodes] - c, ft), axis=0)


@jax.jit
def _predicted(x, body, params, tool_mask, shift):
    f = jax.grad(contact.energy)(x, contact.with_cache(body, None), params)
    touching = jnp.any(f != 0, axis=1) | tool_mask
    x0 = x + jnp.where(touching[:, None], shift[None, :], 0.0)
    return x0, contact.max_step(x, x0 - x, contact.with_cache(body, None), params)


def predict(built: Any, x: Any, x0: Any, pa: float, pb: float) -> tuple[Any, bool]:
    """Warm start for the static solve at time b from the equilibrium x at time a, for every
    mesh tool of ``built``: the body nodes it touches move with its translation p(b) − p(a)
    (so a pressing tool carries its contact zone along instead of jumping into it), and for the
    barrier whether that predicted motion is free of crossings (continuous collision
    detection).  ``x0``: the start other predictors made (its rows of those nodes are replaced);
    ``pa``, ``pb``: the times [s] (the load factor of a static scene).  Returns (x0, ok)."""
    mts = getattr(built, "mesh_tools", ())
    if not mts:
        return x0, True
    dt = built.x_rest.dtype
    ok = True
    x0 = jnp.asarray(x0, dt)
    for mt in mts:
        i = built.system.names.index(mt.name)
        shift = (mt.trajectory.position_at(jnp.asarray(pb, dt)) - mt.trajectory.position_at(jnp.asarray(pa, dt))).astype(dt)
        mask = np.zeros(x0.shape[0], bool)
        mask[mt.nodes] = True
        xp, alpha = _predicted(jnp.asarray(x, dt), built.system.bodies[i], built.params[mt.name], jnp.asarray(mask), shift)
        moved = np.asarray(jnp.any(xp != jnp.asarray(x, dt), axis=1))
        x0 = jnp.where(jnp.asarray(moved)[:, None], xp, x0)
        if mt.method == "barrier" and float(alpha) < 1.0 and not _free(built, mt, x0, pb):
            ok = False
    return x0, ok


def _free(built: Any, mt: BuiltMeshTool, x0: Any, t: float) -> bool:
    """Whether the predicted start x0 with the tool at its targets at time t is
    intersection-free (the exact edge–triangle test): run when the conservative CCD bound of
    the predicted motion is below 1, which it is whenever a gap shrinks by 80 % (e.g. at a body
    triangle with one vertex in the carried zone), not only when surfaces cross."""
    dt = built.x_rest.dtype
    x = np.array(built.drive.targets_at(jnp.asarray(t, dt), jnp.ones((), dt)), np.float64)
    free = ~np.asarray(built.system.fixed).all(axis=1)
    x[free] = np.asarray(x0, np.float64)[free]
    b = next(b for b in built.bodies if b.name == mt.body)
    surfaces = [contact.surface_of(mt.body, b.mesh.surface + b.offset, x), contact.surface_of(mt.name, mt.faces, x)]
    return len(contact.intersections(x, surfaces)) == 0


def refused_info(built: Any) -> Any:
    """The Newton diagnostics of a step :func:`predict` refused (status :data:`REFUSED`, not
    converged, no iteration): the static runner bisects such a step like a failed solve."""
    from ..solvers import newton

    nan = np.asarray(np.nan)
    return newton.NewtonInfo(np.asarray(0), np.asarray(False), np.asarray(REFUSED), np.full(1, np.nan), np.zeros(1, np.int64), np.zeros(1), np.asarray(0), nan)


def _zones(adj: Any, touched: np.ndarray) -> int:
    """Connected components (across shared edges) of the facets ``touched`` (F,) bool."""
    idx = np.nonzero(touched)[0]
    if not idx.size:
        return 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    nb = np.asarray(adj.neighbors)[idx]
    rows = np.repeat(idx, nb.shape[1])
    cols = nb.reshape(-1)
    keep = (cols >= 0) & touched[np.maximum(cols, 0)]
    F = touched.size
    g = coo_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])), shape=(F, F))
    _, label = connected_components(g, directed=False)
    return int(np.unique(label[idx]).size)


def record(built: Any, params: Any, x: jax.Array, t: float, adj: Any = None) -> tuple[list[tuple], np.ndarray]:
    """One frame of every mesh tool: rows (force on the tool (3,) [N], reference point (3,) [m],
    torque about it (3,) [N·m] and, with ``adj`` (the adjacency of the scene's surface), the
    touched body's surface facets with a vertex under non-zero contact force: their number,
    area [m²] and connected zones), and the contact forces (N, 3) [N] of all mesh tools."""
    rows, total = [], np.zeros(tuple(x.shape), np.float64)
    dt = x.dtype
    xn = None
    for mt in built.mesh_tools:
        i = built.system.names.index(mt.name)
        c = mt.trajectory.position_at(jnp.asarray(t, dt)).astype(dt)
        f, F, T = jax.device_get(reaction(x, built.system.bodies[i], params[mt.name], jnp.asarray(mt.nodes), c))
        f = np.asarray(f, np.float64)
        total += f
        row = (np.asarray(F, np.float64) + 0.0, np.asarray(c, np.float64), np.asarray(T, np.float64) + 0.0)
        if adj is not None:
            tri = np.asarray(adj.triangles)
            on_body = np.zeros(x.shape[0], bool)
            on_body[mt.body_nodes] = True
            loaded = np.any(f != 0, axis=1) & on_body
            touched = np.any(loaded[tri], axis=1)
            if xn is None:
                xn = np.asarray(x, np.float64)
            p = xn[tri[touched]]
            area = 0.5 * float(np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()) if touched.any() else 0.0
            row = row + (int(touched.sum()), area, _zones(adj, touched))
        rows.append(row)
    return rows, total
