"""Running a built scene: the runners of every solver type, the frame recorder, and the run
folder published as a unit.  See :mod:`tissuejax.scene` for the outputs."""

from __future__ import annotations

import dataclasses
import functools
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import interrupts
from .. import atomic
from .. import output, tools
from ..collision import contact as ccontact
from ..collision import zone as czone
from ..solvers import dynamic, newton
from ..solvers.static import SolverError
from .spec import FILES, RUN_FILES, Scene, SolverSpec
from .kinds import kind_of_built, kind_of_scene
from .build import Built, FrameContext, _jit_params_at, build, grow_contacts
from . import mesh_tool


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


@functools.partial(jax.jit, static_argnames=("capacity",))
def _tool_zone(adj, tool, x, nodes, *, capacity):
    """(facets in contact, contact area [m²], zones) of one tool: every contact zone seeded by
    its penetrating candidate nodes (:func:`tissuejax.collision.zone.tool_contact_zones`)."""
    z = czone.tool_contact_zones(adj, tool, x, nodes, capacity)
    return z.count, czone.zone_area(x, adj.triangles, z), z.n_zones, z.overflow


@jax.jit
def _body_contact(x, body, params, nodes):
    """(contact forces (N, 3) [N] of one [[contact]] term, the force on ``nodes`` (3,) [N],
    the smallest distance between its surfaces [m] (+∞ beyond the activation distance))."""
    g = jax.grad(ccontact.energy)(x, ccontact.with_cache(body, None), params)
    return -g, -jnp.sum(g[nodes], axis=0), ccontact.min_distance(x, body, params)


class Recorder:
    """Collects frames (and streams them to the XDMF series) during a run."""

    def __init__(self, built: Built, folder: output.RunFolder | None, *, contact_zones: bool | None = None):
        """``folder`` None: frames are only collected in memory (no XDMF stream; batch).
        ``contact_zones``: record each tool's contact zone per frame (facets of the body's
        surface with a penetrating candidate vertex, g ≤ 0: their number, area [m²] and
        connected zones; default: when there is a folder, i.e. results.h5 is written)."""
        self.built, self.folder = built, folder
        self.times: list[float] = []
        self.loads: list[float] = []
        self.positions: list[np.ndarray] = []
        self.tool_forces: list[np.ndarray] = []
        self.tool_positions: list[np.ndarray] = []
        self.contact_zones = bool(folder is not None if contact_zones is None else contact_zones) and bool(built.tools)
        self.tool_contact_facets: list[np.ndarray] = []
        self.tool_contact_area: list[np.ndarray] = []
        self.tool_contact_zones: list[np.ndarray] = []
        self.tool_torques: list[np.ndarray] = []
        # mesh tools (scene.mesh_tool): recorded after the analytic tools in every tool array
        self.mesh_tools = tuple(getattr(built, "mesh_tools", ()))
        self.mesh_tool_rows: list[tuple] = []
        self.contact_zones = self.contact_zones or bool(folder is not None if contact_zones is None else contact_zones) and bool(self.mesh_tools)
        self._adj = czone.adjacency(built.mesh.surface, built.mesh.n_nodes) if self.contact_zones else None
        self.probes: dict[str, list[np.ndarray]] = {p.name: [] for p in built.probes}
        # each [[contact]]: the force on its last body and the smallest gap, per frame
        self.body_contacts: dict[str, list[np.ndarray]] = {f"{c.name}_{k}": [] for c in getattr(built, "contacts", ()) for k in ("force", "gap")}
        self.stats: dict[str, list[Any]] = {}
        self.last: dict[str, Any] | None = None
        self.xdmf_error: OSError | None = None
        self.xdmf = output.XdmfSeriesWriter(folder.path / FILES["xdmf"], built.mesh, run_id=folder.run_id, opener=folder.stage_path) if built.scene.output.xdmf and folder is not None else None
        self.X = np.asarray(built.mesh.nodes)

    def frame(self, t: float, s: float, x: Any, v: Any = None, stats: Mapping[str, Any] | None = None, step: int = 0) -> None:
        b = self.built
        dt = b.x_rest.dtype
        p = _jit_params_at(b.drive, b.params, jnp.asarray(t, dt), jnp.asarray(s, dt))
        xj = jnp.asarray(x)
        xn = np.asarray(x, dtype=np.float64)
        forces, poss, contact, zones, torques = [], [], np.zeros_like(xn), [], []
        for bt in b.tools:
            tool, tp = p[bt.name]["tool"], p[bt.name]
            forces.append(np.asarray(tools.reaction_force(xj, tool, tp, nodes=bt.nodes, weights=bt.weights), dtype=np.float64))
            poss.append(np.asarray(tool.position, dtype=np.float64))
            cf = np.asarray(tools.contact_forces(xj, tool, tp, nodes=bt.nodes, weights=bt.weights), dtype=np.float64)
            contact += cf
            # torque on the tool about its reference point: the reactions −f_i act on the lines of action through the nodes
            torques.append(np.cross(xn[bt.nodes] - poss[-1], -cf[bt.nodes]).sum(axis=0))
            if self.contact_zones:  # capacity = every facet: the zone can never overflow
                n, area, nz, over = jax.device_get(_tool_zone(self._adj, tool, xj, bt.nodes, capacity=self._adj.n_facets))
                if over:  # cannot happen (capacity = every facet); never record a truncated zone
                    raise RuntimeError(f"tool {bt.name!r}: the contact-zone buffer overflowed at t = {t:.4g} s")
                zones.append((int(n), float(area), int(nz)))
        for bc in getattr(b, "contacts", ()):
            i = b.system.names.index(bc.name)
            cf, f_last, gap = jax.device_get(_body_contact(xj, b.system.bodies[i], p[bc.name], jnp.asarray(bc.nodes)))
            contact += np.asarray(cf, np.float64)
            self.body_contacts[f"{bc.name}_force"].append(np.asarray(f_last, np.float64) + 0.0)  # + 0.0: never "-0 N"
            self.body_contacts[f"{bc.name}_gap"].append(np.asarray(gap, np.float64))
        if self.mesh_tools:
            rows, cf = mesh_tool.record(b, p, xj, t, self._adj if self.contact_zones else None)
            contact += cf
            self.mesh_tool_rows.append(rows)
        ctx = FrameContext(b, p, xj)
        for pr in b.probes:
            self.probes[pr.name].append(pr.evaluate(xn, self.X, ctx))
        self.times.append(float(t))
        self.loads.append(float(s))
        self.positions.append(xn)
        self.tool_forces.append(np.asarray(forces).reshape(len(b.tools), 3))
        self.tool_positions.append(np.asarray(poss).reshape(len(b.tools), 3))
        self.tool_torques.append(np.asarray(torques).reshape(len(b.tools), 3))
        if self.contact_zones:
            self.tool_contact_facets.append(np.array([z[0] for z in zones], np.int64))
            self.tool_contact_area.append(np.array([z[1] for z in zones], np.float64))
            self.tool_contact_zones.append(np.array([z[2] for z in zones], np.int64))
        for k, val in (stats or {}).items():
            self.stats.setdefault(k, []).append(val)
        self.good(t, s, x, v, step)
        if self.xdmf is not None:  # an OSError here (disk full, a file-size limit) stops the run
            try:
                self.xdmf.write(t, xn, **({"contact_force": contact} if b.tools or getattr(b, "contacts", ()) or self.mesh_tools else {}))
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
        if self.mesh_tools and self.n_frames:
            A = self.tool_arrays()
            n = len(self.built.tools)
            for j, mt in enumerate(self.mesh_tools):
                if mt.direction is not None:
                    out[mt.name] = ((A["positions"][:, n + j] - mt.start) @ mt.direction, -(A["forces"][:, n + j] @ mt.direction) + 0.0)
        return out

    def tool_arrays(self) -> dict[str, np.ndarray]:
        """Every tool's per-frame arrays, the analytic tools first, then the mesh tools: names,
        forces (F, n, 3) [N] (on the tool), positions (F, n, 3) [m] (reference points), torques
        (F, n, 3) [N·m] (about them) and, when recorded, contact facets / area [m²] / zones (F, n)."""
        nt, nm, f = len(self.built.tools), len(self.mesh_tools), self.n_frames
        M = self.mesh_tool_rows
        out = {"names": [t.name for t in self.built.tools] + [m.name for m in self.mesh_tools]}
        for k, (key, own) in enumerate((("forces", self.tool_forces), ("positions", self.tool_positions), ("torques", self.tool_torques))):
            a = _stack(own, (nt, 3)).reshape(f, nt, 3)
            m = np.asarray([[r[k] for r in row] for row in M], np.float64).reshape(f, nm, 3) if nm else np.zeros((f, 0, 3))
            out[key] = np.concatenate([a, m], axis=1)
        if self.contact_zones:
            for k, (key, own, dt) in enumerate(
                (("contact_facets", self.tool_contact_facets, np.int64), ("contact_area", self.tool_contact_area, np.float64), ("contact_zones", self.tool_contact_zones, np.int64))
            ):
                a = _stack(own, (nt,)).reshape(f, nt).astype(dt) if nt else np.zeros((f, 0), dt)
                m = np.asarray([[r[3 + k] for r in row] for row in M], dt).reshape(f, nm) if nm else np.zeros((f, 0), dt)
                out[key] = np.concatenate([a, m], axis=1)
        return out


def _params_tree(params: Mapping[str, Any]) -> dict[str, Any]:
    """The parameter PyTree as nested dicts of arrays (tools as {kind, fields})."""
    out: dict[str, Any] = {}
    for name, p in params.items():
        if isinstance(p, Mapping):
            q = {}
            for k, v in p.items():
                if isinstance(v, tools.Tool):
                    # fields left None (a box punch without its own axes) are not stored
                    q[k] = {"kind": type(v).__name__, **{f.name: np.asarray(getattr(v, f.name)) for f in dataclasses.fields(v) if getattr(v, f.name) is not None}}
                else:
                    q[k] = np.asarray(v)
            out[name] = q
        else:
            out[name] = p
    return out


def _run_static(built: Built, rec: Recorder, bar: output.Progress) -> None:
    """Static and quasistatic scenes: a path of equilibria (t_k, s_k), each reached from the
    previous one; a failed solve is retried as two half steps (up to solver.halvings levels)."""
    scene, s = built.scene, built.scene.solver
    dt = built.x_rest.dtype

    def solve(x: Any, a: tuple, b: tuple) -> tuple[Any, newton.NewtonInfo]:
        x0 = _contact_predictor(built, x, a, b)
        x0, ok = mesh_tool.predict(built, x, x0, a[0], b[0])
        if not ok:  # the step would carry a mesh tool through the barrier: refused, so it is bisected
            return x, mesh_tool.refused_info(built)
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
        built = rec.built = grow_contacts(built, x)  # contact buffers grow before they overflow
        rec.good(pt[0], pt[1], x, step=k)
        a = pt
        if rec_it:
            if j % scene.output.every == 0 or j == n_rec - 1:
                rec.frame(pt[0], pt[1], x, stats=stats.row(), step=k)
                stats.reset()
            j += 1
        bar.update(1, iters=int(infos[-1].iterations))


def contact_predictor(pa: Mapping[str, Any], pb: Mapping[str, Any], x: Any, names: Sequence[str], nodes: Sequence[Any]) -> Any:
    """Warm start for the solve at load/time point b from the equilibrium ``x`` (N, 3) [m] at
    point a: a node in contact with a tool (contact gap g < 0, ``Tool.contact_gap``) that the
    tool's translation δ from a to b moves away from (δ·∇g < 0, a retracting tool) moves with
    the tool, so the compressed tissue stays on the tool instead of Newton first rebounding it
    through the tool.  Nodes the tool
    advances into stay where they are (the penalty pushes them).  ``pa`` / ``pb``: the
    parameters at a and b (``params[name]["tool"]`` the posed tool); ``names`` the tools'
    term names and ``nodes`` their candidate node indices (unique).  Pure JAX: jittable and
    vmappable (the batch path runs it under ``jax.vmap``)."""
    for name, idx in zip(names, nodes):
        ta, tb = pa[name]["tool"], pb[name]["tool"]
        shift = (tb.position - ta.position).astype(x.dtype)
        xc = x[idx]
        follow = (ta.contact_gap(xc) < 0) & (ta.contact_normals(xc) @ shift < 0)
        x = x.at[idx].add(jnp.where(follow[:, None], shift[None, :], 0.0))
    return x


_jit_contact_predictor = jax.jit(contact_predictor, static_argnums=3)


def _contact_predictor(built: Built, x: Any, a: tuple, b: tuple) -> Any:
    """:func:`contact_predictor` between the points a = (t, s) and b of a built scene."""
    if not built.tools:
        return x
    dt = built.x_rest.dtype
    pa = _jit_params_at(built.drive, built.params, jnp.asarray(a[0], dt), jnp.asarray(a[1], dt))
    pb = _jit_params_at(built.drive, built.params, jnp.asarray(b[0], dt), jnp.asarray(b[1], dt))
    names = tuple(bt.name for bt in built.tools)
    return _jit_contact_predictor(pa, pb, jnp.asarray(x, dt), names, tuple(jnp.asarray(bt.nodes) for bt in built.tools))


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
    if opts.linear.name != "direct":
        tips.append('solver.linear = "direct"')
    return "Try " + ", ".join(tips) + ", or check the materials, constraints (a body needs supports or contact) and loads"


def _static_error(scene: Scene, f: _Failure) -> SolverError:
    (a, x) = f.good
    s = scene.solver
    where = f"load factor s = {a[1]:.4g}" if scene.kind == "static" else f"t = {a[0]:.4g} s (load factor {a[1]:.3g})"
    steps = "load_steps" if scene.kind == "static" else "n_steps"
    msg = f"the static solve diverged after the last equilibrium at {where}: {_describe(f.info)}, with {s.halvings} halving level(s). {_hints(s, f.info, steps)}"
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


def _run_implicit(built: Built, rec: Recorder, bar: output.Progress) -> None:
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
            msg = (
                f"implicit Euler diverged at t = {float(good.t):.4g} s (step {k}, dt = {built.dt:.4g} s halved {s.halvings} time(s)): "
                f"{_describe(f.info)}. {_hints(s, f.info, 'halvings (or a smaller solver.dt)')}"
            )
            raise SolverError(msg, state={"t": float(good.t), "x": np.asarray(good.x), "v": np.asarray(good.v), "step": k - 1}, info=f.info) from None
        stats.add(infos)
        built = rec.built = grow_contacts(built, state.x)  # contact buffers grow before they overflow
        rec.good(float(state.t), 1.0, state.x, state.v, k)
        if k % scene.output.every == 0 or k == built.n_steps:
            rec.frame(float(state.t), 1.0, state.x, state.v, stats=stats.row(), step=k)
            stats.reset()
        bar.update(1, t=float(state.t), iters=infos[-1].iterations)


def _run_explicit(built: Built, rec: Recorder, bar: output.Progress) -> None:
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
            msg = (
                f"explicit integration blew up between t = {float(state.t):.4g} s and {float(state.t) + n * built.dt:.4g} s "
                f"(dt = {built.dt:.4g} s, stability bound {built.h_stable:.4g} s): non-finite or runaway positions. "
                'Use a smaller solver.dt (or "auto") or implicit Euler'
            )
            raise SolverError(msg, state={"t": float(state.t), "x": np.asarray(state.x), "v": np.asarray(state.v), "step": k})
        state, k = new, k + n
        rec.frame(float(state.t), 1.0, state.x, state.v, stats={"steps": n}, step=k)
        bar.update(n, t=float(state.t))


def _run_ode(built: Built, rec: Recorder, bar: output.Progress) -> None:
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
        sol = ode.simulate_ode(built.system, p, built.x_rest, t1=float(ts[-1]), alpha=s.alpha, beta=s.beta, x_fixed_fn=xf, solver=method, rtol=s.rtol, atol=s.atol, ts=ts, max_steps=s.max_steps)
        xs, vs = (np.asarray(a) for a in sol.ys)
        nsteps = int(np.asarray(sol.stats["num_steps"]))
    except Exception as err:  # diffrax raises when it exceeds max_steps or hits NaN
        raise SolverError(
            f'the ode integration failed: {str(err).splitlines()[0]}. Try a smaller rtol, more max_steps, an implicit method (kvaerno5) or solver.type = "implicit"',
            state={"t": 0.0, "x": np.asarray(built.x_rest), "v": np.zeros_like(np.asarray(built.x_rest)), "step": 0},
        ) from None
    for i, (k, t) in enumerate(zip(ks, ts)):
        if not (np.all(np.isfinite(xs[i])) and np.all(np.isfinite(vs[i]))):
            raise SolverError(
                f"the ode integration produced non-finite values at t = {t:.4g} s; try a smaller rtol or an implicit method", state=dict(rec.last or {"t": 0.0, "x": np.asarray(built.x_rest)})
            )
        rec.frame(float(t), 1.0, xs[i], vs[i], stats={"converged": True, "solver_steps": nsteps if i == len(ts) - 1 else 0}, step=k)
    bar.update(built.n_steps, t=float(ts[-1]))


RUNNERS = {"static": _run_static, "implicit": _run_implicit, "explicit": _run_explicit, "ode": _run_ode}


def _progress_total(built: Built) -> int:
    s = built.scene.solver
    if s.type == "static":
        if built.scene.kind == "static":
            return s.load_steps
        return s.load_steps + (len(s.times) - 1 if s.times else s.n_steps)
    return int(built.n_steps)


def _plot(built: Built, rec: Recorder, path: Path) -> Path | None:
    """The main output: tool force against depth, else the first probe against time/load."""
    curves = rec.tool_curves()
    if curves:
        xs = next(iter(curves.values()))[0]
        if len(curves) == 1 or all(np.allclose(c[0], xs) for c in curves.values()):
            return output.plot_series(path, 1e3 * xs, {f"{k} force [N]": c[1] for k, c in curves.items()}, "indentation depth [mm]", "tool force along the indentation [N]", built.scene.name)
    x = np.asarray(rec.loads if built.scene.kind == "static" else rec.times)
    xlabel = "load factor s [-]" if built.scene.kind == "static" else "time [s]"
    if built.probes:
        pr = built.probes[0]
        y = np.asarray(rec.probes[pr.name])
        unit = {"reaction": "N", "energy": "J"}.get(pr.type, "m")
        ys = {f"{pr.name} {c} [{unit}]": y[:, i] for i, c in enumerate("xyz")} if y.ndim == 2 else {f"{pr.name} [{unit}]": y}
        return output.plot_series(path, x, ys, xlabel, pr.name, built.scene.name)
    if built.tools:
        F = np.linalg.norm(np.asarray(rec.tool_forces), axis=2)
        return output.plot_series(path, x, {f"|{bt.name} force| [N]": F[:, i] for i, bt in enumerate(built.tools)}, xlabel, "tool force [N]", built.scene.name)
    u = [np.max(np.linalg.norm(p - rec.X, axis=1)) for p in rec.positions]
    return output.plot_series(path, x, {"max |u| [m]": np.asarray(u)}, xlabel, "largest displacement [m]", built.scene.name)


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
    what = "; ".join(f"{w} could not be written: {atomic.describe_os_error(e)}" for w, e in errors)
    return "failed", (f"{message}; " if message else "") + what


def publish_run(
    folder: output.RunFolder,
    status: str,
    message: str,
    *,
    errors: list[tuple[str, OSError]],
    frames: Callable[[], bool] | None = None,
    plot: Callable[[Path], Any] | None = None,
    good: Mapping[str, Any] | None = None,
    results_kw: Mapping[str, Any] | None = None,
    positions: Any = None,
) -> tuple[dict[str, str], str | None, str, str]:
    """Stage a run's files into ``folder`` and commit them (the commit order of
    :class:`~tissuejax.output.RunFolder`); shared by the FEM and the long-element runners.

    ``frames()`` stages the XDMF pair (returns False when there are no frames); ``plot(tmp)``
    writes the PNG to ``tmp`` (may write nothing); ``good`` the last good state (``t`` [s],
    ``x`` (N, 3) [m], optional ``v``, ``step``), saved to ``state.h5`` when the run did not
    complete; ``results_kw`` the :func:`~tissuejax.output.write_results` arguments except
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
                output.save_state(tmp, t=good.get("t", 0.0), x=good["x"], v=good.get("v"), step=good.get("step", 0), reason=msg, run_id=folder.run_id)
            kinds["state"] = FILES["state"]
        except OSError as err:
            errors.append((f"the last good state ({FILES['state']})", _blame(err, folder.final(FILES["state"]))))
    if results_kw is not None:
        companions = {"frames": FILES["xdmf_data"], "xdmf": FILES["xdmf"], "state": FILES["state"]}
        run_files = {k: v for k, v in companions.items() if v in kinds.values()}
        for pos in [positions, None] if positions is not None else [None]:
            st, msg = _io_status(status, message, errors)
            try:
                with folder.stage(FILES["results"]) as tmp:
                    output.write_results(tmp, positions=pos, status=st, message=msg, run_id=folder.run_id, run_files=run_files, **results_kw)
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


def io_failure(folder: output.RunFolder, errors: Sequence[tuple[str, OSError]], summary: dict[str, Any]) -> output.OutputError:
    """The error a runner raises after :func:`publish_run` met file-system failures: the first
    failure, then what was saved all the same."""
    what, err = errors[0]
    files = summary["files"]
    saved = []
    if "results" in files:
        without = any(w.startswith(f"the results ({FILES['results']} with positions") for w, _ in errors)
        saved.append(f'{FILES["results"]} (status "failed", {summary["frames"]} frames{", without positions" if without else ""})')
    if "state" in files:
        saved.append(f"{FILES['state']} (the last good state)")
    saved += [Path(files[k]).name for k in ("xdmf", "xdmf_data", "plot") if k in files]
    tail = f"saved in {folder.path}: {', '.join(saved)}" if saved else f"nothing could be saved in {folder.path}"
    more = f" (and {len(errors) - 1} more failure(s), listed in the results message)" if len(errors) > 1 else ""
    return output.OutputError(f"{what} could not be written: {atomic.describe_os_error(err)}{more}; {tail}", code=atomic.os_errno(err), filename=err.filename, saved=files, summary=summary)


def untouched_tools(names: Sequence[str], forces: np.ndarray, X: np.ndarray) -> list[str]:
    """Notes (and warnings) for tools whose force is zero in every frame: the trajectory never
    reaches the body.  ``forces`` (F, n_tools, 3) [N], ``X`` (N, 3) the rest nodes [m]."""
    notes = []
    F = np.asarray(forces, dtype=np.float64).reshape(-1, len(names), 3)
    if not F.shape[0]:
        return notes
    lo, hi = np.round(X.min(axis=0), 6).tolist(), np.round(X.max(axis=0), 6).tolist()
    for i, name in enumerate(names):
        if not np.any(F[:, i]):
            note = f"tool {name!r} never touched the body: its force is 0 N in all {F.shape[0]} frames; check its trajectory (start, direction, depth) against the body's bounding box {lo}..{hi} m"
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

    The folder is checked before the scene is built (:func:`tissuejax.output.check_output_dir`:
    :class:`~tissuejax.output.OutputError` for a file in its place or a folder that cannot be
    written) and cleared of the temporaries of killed runs; the outputs are staged and
    published as a unit (:class:`~tissuejax.output.RunFolder`: results.h5 last, stale files
    of an earlier run such as its state.h5 removed), so a kill at any moment leaves a folder
    that :func:`~tissuejax.output.read_results` either reads as one run or refuses.  A
    file-system failure (disk full, a file-size limit) stops the run; the frames' temporaries
    are removed, the state and the results (without positions if need be) are still saved
    with status "failed", and :class:`~tissuejax.output.OutputError` is raised (its
    ``summary`` and ``saved`` say what was written).  ``phase_hook(name)``: called at each
    write phase (:class:`~tissuejax.output.RunFolder`, plus ``"frame:<k>"`` after frame k)."""
    t0 = time.perf_counter()
    if not isinstance(scene, Built):
        kind = kind_of_scene(scene) if isinstance(scene, Scene) else kind_of_built(scene)  # e.g. long-element scenes
        if kind is not None:
            return kind.run(scene, out_dir, progress=progress, phase_hook=phase_hook)
        if not isinstance(scene, Scene):
            raise TypeError(f"run_scene takes a Scene or a built scene, got {type(scene).__name__}")
    folder = output.RunFolder(out_dir, RUN_FILES, entry=FILES["results"], phase_hook=phase_hook)  # before the (costly) build
    built = scene if isinstance(scene, Built) else build(scene)
    scene = built.scene
    rec = Recorder(built, folder)
    status, message, good = "completed", "", None
    errors: list[tuple[str, OSError]] = []
    try:
        try:
            with output.Progress(_progress_total(built), scene.name, enabled=progress, unit="step") as bar:
                RUNNERS[scene.solver.type](built, rec, bar)
            message = f"completed {rec.n_frames} frames"
        except BaseException as err:
            if isinstance(err, KeyboardInterrupt) or interrupts.requested():
                # Ctrl-C / SIGTERM; also an error it caused where it landed (e.g. inside a JAX host callback)
                interrupts.clear()  # handled here: the outputs below are written in full
                status, message = "interrupted", f"interrupted by the user after {rec.n_frames} frames"
                good = rec.last
            elif isinstance(err, SolverError):
                status, message = "diverged", str(err)
                good = (err.state if isinstance(err.state, dict) else None) or rec.last
            elif isinstance(err, OSError):  # the frames could not be streamed (disk full, a file-size limit, ...) or another file-system failure
                rec.abort_xdmf()
                errors.append((f"the frames ({FILES['xdmf']} + {FILES['xdmf_data']})" if err is rec.xdmf_error else "a file of the run", err))
                status, message, good = "failed", f"the run stopped after {rec.n_frames} frames", rec.last
            else:
                raise
        files, state_file, status, message = _write_outputs(built, rec, folder, status, message, good, errors)
    except BaseException:
        rec.abort_xdmf()
        folder.abort()
        raise
    summary = _summary(built, rec, status, message, files, state_file, time.perf_counter() - t0)
    if errors:
        raise io_failure(folder, errors, summary)
    return summary


def _write_outputs(
    built: Built, rec: Recorder, folder: output.RunFolder, status: str, message: str, good: Mapping[str, Any] | None, errors: list[tuple[str, OSError]]
) -> tuple[dict[str, str], str | None, str, str]:
    o = built.scene.output
    A = rec.tool_arrays()

    def frames() -> bool:
        if rec.xdmf is None or rec.xdmf.closed:
            return False
        if not rec.n_frames:
            rec.xdmf.abort()
            return False
        rec.xdmf.close()
        return True

    outputs: dict[str, Any] = {name: _stack(v) for name, v in rec.probes.items()}
    outputs.update({name: _stack(v) for name, v in rec.body_contacts.items()})
    if built.scene.kind == "static":
        outputs["load_factor"] = np.asarray(rec.loads)
    for name, (depth, force) in rec.tool_curves().items() if rec.n_frames else []:
        outputs[f"{name}_depth"], outputs[f"{name}_force"] = depth, force
    kw = None
    if o.hdf5:
        kw = dict(
            times=np.asarray(rec.times),
            tool_forces=A["forces"],
            tool_positions=A["positions"],
            tool_torques=A["torques"],
            tool_names=A["names"],
            tool_contact_facets=A.get("contact_facets"),
            tool_contact_area=A.get("contact_area"),
            tool_contact_zones=A.get("contact_zones"),
            solver_stats={k: np.asarray(v) for k, v in rec.stats.items()},
            outputs=outputs,
            params=_params_tree(built.params),
            scene_text=built.scene.text,
        )
    plot = (lambda tmp: _plot(built, rec, tmp)) if o.plot and rec.n_frames >= 1 else None
    positions = _stack(rec.positions, (built.mesh.n_nodes, 3)) if o.hdf5 and o.positions else None
    return publish_run(folder, status, message, errors=errors, frames=frames, plot=plot, good=good, results_kw=kw, positions=positions)


def _summary(built: Built, rec: Recorder, status: str, message: str, files: dict, state_file: str | None, wall: float) -> dict[str, Any]:
    peak = None
    A = rec.tool_arrays()
    if A["names"] and rec.n_frames:
        curves = rec.tool_curves()
        if curves:
            peak = float(max(np.max(c[1]) for c in curves.values())) + 0.0  # + 0.0: never "-0 N"
        else:
            peak = float(np.max(np.linalg.norm(A["forces"], axis=2)))
    notes = untouched_tools(A["names"], A["forces"], rec.X[: rec.X.shape[0] - sum(len(m.nodes) for m in rec.mesh_tools)]) if A["names"] else []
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
