r"""The physics side of the haptic loop: adapters that step a body with the tool at a given
position and report what the local model needs (:class:`~tissuejax.haptics.local.ContactReport`).

Adapter protocol (:class:`PhysicsAdapter`)
    ``rate`` [Hz] (the step is h = 1/rate of simulated time), ``tool_start`` (3,) [m],
    ``topology`` (surface triangles + one-rings, or None), ``sphere_radius`` [m];
    ``prepare()`` compiles and returns the report at the start position; ``step(x_tool,
    normal, want_stiffness) -> ContactReport`` advances one step with the tool's reference
    point at ``x_tool`` and, when asked, the effective contact stiffness along ``normal``.
    ``step`` is called from the physics thread only.

:class:`SceneAdapter` drives any scene that :func:`tissuejax.scene.build` makes (FEM or
mass-spring bodies, one or more rigid tools) with an implicit-Euler (``kind = "dynamic"``,
``solver.type = "implicit"``) or a static solver (``static``/``quasistatic``: quasi-static
equilibria warm-started from the last one).  The effective contact stiffness is

    k = −nᵀ (∂F/∂x_tool) n  [N/m],   F = reaction_force(x*(x_tool)) the force ON the tool

with x*(x_tool) the implicit step's (or the equilibrium's) solution; ∂F/∂x_tool · (−n) comes
from one ``jax.jvp`` through the solve, whose tangent is the implicit-function-theorem solve
of :func:`tissuejax.solvers.newton.minimize` (nothing unrolled).  For an implicit step the
inertia M/h² is part of the tangent (the stiffness felt over one physics period); for the
static adapter it is the quasi-static contact stiffness.  :func:`contact_stiffness` is the
same quantity as a pure function of the tissue parameters (``jax.grad``/``jax.jvp`` with
respect to E etc. work through it).

:class:`LEMAdapter` drives a Long Element Method body (``tissuejax.lem``, optional) through
``lem.solve`` / ``lem.contact_stiffness`` (static LEM: one solve per physics step).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from .. import tools
from ..solvers import dynamic, newton, static
from .local import ContactReport, SurfaceTopology

__all__ = ["PhysicsAdapter", "SceneAdapter", "LEMAdapter", "contact_stiffness", "lem_available"]


class PhysicsAdapter(Protocol):
    """What the physics thread needs from a body model (module docstring)."""

    rate: float
    tool_start: np.ndarray
    topology: SurfaceTopology | None
    sphere_radius: float

    def prepare(self) -> ContactReport: ...

    def step(self, x_tool: np.ndarray, normal: np.ndarray, want_stiffness: bool = True) -> ContactReport: ...


def _with_tool(params: dict, name: str, p) -> tuple[dict, dict]:
    tp = dict(params[name])
    tp["tool"] = tp["tool"].with_position(p)
    out = dict(params)
    out[name] = tp
    return out, tp


def contact_stiffness(system, params: dict, tool_name: str, nodes, weights, x_start, x_fixed, p, n, options: newton.Newton = newton.Newton()):
    """Quasi-static effective contact stiffness k = −nᵀ(∂F/∂p)n [N/m] of a system with the
    tool ``tool_name`` at reference point p (3,) [m] (n (3,) the unit contact normal, out of
    the tissue), and the force F (3,) [N] on the tool: returns (k, F).  F is the reaction at
    the static equilibrium x*(p) (from ``x_start``, Dirichlet targets ``x_fixed``); the
    derivative is a ``jax.jvp`` through the implicitly differentiated solve, so k itself is
    differentiable with respect to ``params`` (e.g. ``jax.grad`` of k w.r.t. a Young's
    modulus).  Pure; jit it with ``options`` static."""

    def force(q):
        prm, tp = _with_tool(params, tool_name, q)
        x, _ = static.equilibrium(system, prm, x_start, x_fixed, options=options)
        return tools.reaction_force(x, tp["tool"], tp, nodes, weights)

    F, dF = jax.jvp(force, (jnp.asarray(p),), (-jnp.asarray(n),))
    return jnp.dot(jnp.asarray(n), dF), F


@functools.lru_cache(maxsize=16)
def _step_fns(kind: str, opts: Any, tool_name: str):
    """Jitted (primal, with-stiffness) step functions for an implicit or static scene."""

    def primal(system, params, state, p, h, targets, nodes, weights, factor):
        prm, tp = _with_tool(params, tool_name, p)
        if kind == "implicit":
            st, info = dynamic.implicit_step(opts, system, prm, state, h, targets, factor=factor)
            x = st.x
        else:
            x, info = static.equilibrium(system, prm, state, targets, options=opts)
            st = x
        tool = tp["tool"]
        F = tools.reaction_force(x, tool, tp, nodes, weights)
        g = tool.contact_gap(x[nodes])  # the gap the contact force acts on
        return st, F, g, info

    def with_k(system, params, state, p, n, h, targets, nodes, weights, factor):
        f = lambda q: primal(system, params, state, q, h, targets, nodes, weights, factor)
        (st, F, g, info), (_, dF, _, _) = jax.jvp(f, (p,), (-n,))
        return st, F, g, info, jnp.dot(n, dF)

    return jax.jit(primal), jax.jit(with_k)


class SceneAdapter:
    """Steps a :class:`tissuejax.scene.Built` scene with one tool following the haptic point.

    ``built``: from :func:`tissuejax.scene.build`; ``tool``: the name of the tool the device
    drives (default: the only one); ``rate`` [Hz]: physics rate (implicit step h = 1/rate);
    ``tangent_rtol``: tolerance of the stiffness (jvp) solve; ``sphere_radius`` [m]: initial
    radius of a sphere local model (default: the largest distance of the contact candidates
    from the body's centroid plus the tool's size — the radius of a convex body)."""

    def __init__(self, built, tool: str | None = None, rate: float = 60.0, *, tangent_rtol: float = 1e-4, sphere_radius: float | None = None):
        names = [bt.name for bt in built.tools]
        if not names:
            raise ValueError("the physics scene has no [[tool]]: add the tool the haptic device drives")
        if tool is None:
            if len(names) > 1:
                raise ValueError(f"the physics scene has several tools {names}: say which one the device drives (haptic.tool)")
            tool = names[0]
        if tool not in names:
            raise ValueError(f"haptic.tool = {tool!r} is not a tool of the physics scene; its tools: {names}")
        if not (rate > 0):
            raise ValueError(f"physics rate must be > 0 Hz, got {rate}")
        scene = built.scene
        s = scene.solver
        if s.type == "implicit":
            self.kind = "implicit"
            opts = dynamic.ImplicitOptions(alpha=s.alpha, beta=s.beta, baraff_witkin=s.baraff_witkin, newton=dataclasses.replace(s.newton, tangent_rtol=tangent_rtol))
        elif s.type == "static":
            self.kind = "static"
            opts = dataclasses.replace(s.newton, tangent_rtol=tangent_rtol)
        else:
            raise ValueError(f'the haptic physics needs an implicit (kind = "dynamic", solver.type = "implicit") or static scene; got solver.type = {s.type!r}')
        if built.amg is not None or built.plan is not None:
            raise ValueError("the haptic physics adapter supports CG (jacobi/block_jacobi/lu/none) and direct solvers, not AMG or SOR")
        self.built = built
        self.tool_name = tool
        self.rate = float(rate)
        self._bt = next(bt for bt in built.tools if bt.name == tool)
        self.tool_start = np.asarray(self._bt.start, float)
        dt = built.x_rest.dtype
        self._h = jnp.asarray(1.0 / self.rate, dt)
        self._nodes = jnp.asarray(self._bt.nodes)
        self._weights = jnp.asarray(self._bt.weights, dt)
        self._targets = built.drive.targets_at(jnp.zeros((), dt), jnp.ones((), dt))
        self._state = built.state0
        self._t = 0.0
        self._factor = jnp.asarray(-1, jnp.int32)
        self._primal, self._with_k = _step_fns(self.kind, opts, tool)
        self._dtype = dt
        mesh = built.mesh
        surf_ids = np.unique(mesh.surface)
        remap = -np.ones(mesh.n_nodes, dtype=np.int64)
        remap[surf_ids] = np.arange(surf_ids.size)
        self._surf_ids = surf_ids
        self.topology = SurfaceTopology.from_triangles(remap[mesh.surface])
        self._vnormals = self._vertex_normals(np.asarray(mesh.nodes))
        cand = np.asarray(mesh.nodes)[self._bt.nodes]
        c = np.asarray(mesh.nodes).mean(axis=0)
        tool_obj = built.params[tool]["tool"]
        size = float(getattr(tool_obj, "radius", 0.0))
        self.sphere_radius = float(sphere_radius) if sphere_radius is not None else float(np.max(np.linalg.norm(cand - c, axis=1))) + size

    def _vertex_normals(self, X: np.ndarray) -> np.ndarray:
        tri = self.built.mesh.surface
        n = np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]])
        vn = np.zeros_like(X)
        for j in range(3):
            np.add.at(vn, tri[:, j], n)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)

    def _x(self) -> np.ndarray:
        return np.asarray(self._state.x if self.kind == "implicit" else self._state)

    def _report(self, p: np.ndarray, F, g, info, k) -> ContactReport:
        x = self._x()
        g = np.asarray(g)
        i = int(np.argmin(g))
        F = np.asarray(F, float)
        fm = float(np.linalg.norm(F))
        normal = F / fm if fm > 1e-9 else self._vnormals[self._bt.nodes[i]]
        if self.kind == "implicit":
            self._factor = info.factor if info.factor is not None else self._factor
        kk = None if k is None else float(k)
        return ContactReport(
            t=self._t,
            x_tool=np.array(p, float),
            force=F,
            stiffness=kk,
            gap=float(g[i]),
            normal=np.asarray(normal, float),
            surface_x=x[self._surf_ids],
            converged=bool(info.converged),
            iterations=int(info.iterations),
        )

    def _call(self, p: np.ndarray, n: np.ndarray, want: bool):
        pj = jnp.asarray(p, self._dtype)
        args = (self.built.system, self.built.params, self._state, pj)
        tail = (self._h, self._targets, self._nodes, self._weights, self._factor)
        if want:
            st, F, g, info, k = self._with_k(*args, jnp.asarray(n, self._dtype), *tail)
        else:
            (st, F, g, info), k = self._primal(*args, *tail), None
        return st, F, g, info, k

    def prepare(self) -> ContactReport:
        """Compile both step functions (one call each, at the start position; the state is
        not advanced) and return the report there."""
        n = np.array([0.0, 0.0, 1.0])
        self._call(self.tool_start, n, False)
        st, F, g, info, k = self._call(self.tool_start, n, True)
        jax.block_until_ready(F)
        return self._report(self.tool_start, F, g, info, None)

    def step(self, x_tool: np.ndarray, normal: np.ndarray, want_stiffness: bool = True) -> ContactReport:
        p = np.asarray(x_tool, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"physics step: tool position must be finite (3,), got {p!r}")
        st, F, g, info, k = self._call(p, np.asarray(normal, float), want_stiffness)
        if not bool(info.converged) and not np.all(np.isfinite(np.asarray(st.x if self.kind == "implicit" else st))):
            raise FloatingPointError(f"physics step diverged at t = {self._t:.4g} s ({newton.STATUS.get(int(info.status), info.status)})")
        self._state = st
        self._t += 1.0 / self.rate
        return self._report(p, F, g, info, k)

    def full_force(self, x_tool: np.ndarray, want_stiffness: bool = False) -> np.ndarray:
        """The full model's force at x_tool from the current state without advancing it (for
        accuracy checks; costs one step; ``want_stiffness`` reuses the stiffness-step function,
        so a caller that compiled only that one compiles nothing new)."""
        st, F, g, info, _ = self._call(np.asarray(x_tool, float), np.array([0.0, 0.0, 1.0]), want_stiffness)
        return np.asarray(F, float)


# ------------------------------------------------------------------------------------------
def lem_available() -> bool:
    """Whether the optional Long Element Method package ``tissuejax.lem`` imports and has
    the interface :class:`LEMAdapter` uses."""
    try:
        from .. import lem  # noqa: F401
    except Exception:  # noqa: BLE001 - any import problem means "not available"
        return False
    return all(hasattr(lem, n) for n in ("build", "make_params", "solve", "contact_stiffness", "surface"))


class LEMAdapter:
    """A static LEM body (``tissuejax.lem``) under a rigid tool following the haptic point:
    each physics step is one ``lem.solve`` with the tool moved (factorisation reused), the
    stiffness ``lem.contact_stiffness``.  ``body``/``params`` from ``lem.build`` /
    ``lem.make_params``; ``tool`` a :class:`tissuejax.tools.Tool` at its start position."""

    def __init__(self, body, params, tool: tools.Tool, rate: float = 60.0, *, sphere_radius: float | None = None):
        if not lem_available():
            raise ImportError("the LEM physics adapter needs tissuejax.lem (the Long Element Method package), which is not available in this installation")
        from .. import lem

        self._lem = lem
        self.body, self.params, self.rate = body, params, float(rate)
        self.tool = tool
        self.tool_start = np.asarray(tool.position, float)
        self._factor = lem.factorize(body, params) if hasattr(lem, "factorize") else None
        surf = lem.surface(body)
        self.topology = SurfaceTopology.from_triangles(np.asarray(surf.triangles))
        self._rest = np.asarray(surf.nodes, float)
        c = self._rest.mean(axis=0)
        self.sphere_radius = float(sphere_radius) if sphere_radius is not None else float(np.max(np.linalg.norm(self._rest - c, axis=1))) + float(getattr(tool, "radius", 0.0))
        self._t = 0.0

        def solve(tl):
            sol = lem.solve(body, params, tl, factor=self._factor)
            return sol.tool_force, sol.surface_positions

        self._solve = jax.jit(solve)
        self._k = jax.jit(lambda tl: lem.contact_stiffness(body, params, tl, factor=self._factor))

    def _report(self, p, F, X, k) -> ContactReport:
        F = np.asarray(F, float)
        X = np.asarray(X, float)
        g = np.asarray(self.tool.with_position(p).signed_distance(X))
        i = int(np.argmin(g))
        fm = float(np.linalg.norm(F))
        normal = F / fm if fm > 1e-9 else _unit_or_z(np.asarray(p, float) - X[i])
        return ContactReport(t=self._t, x_tool=np.array(p, float), force=F, stiffness=k, gap=float(g[i]), normal=normal, surface_x=X)

    def prepare(self) -> ContactReport:
        tl = self.tool.with_position(self.tool_start)
        F, X = self._solve(tl)
        self._k(tl)
        return self._report(self.tool_start, F, X, None)

    def step(self, x_tool: np.ndarray, normal: np.ndarray, want_stiffness: bool = True) -> ContactReport:
        p = np.asarray(x_tool, float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"physics step: tool position must be finite (3,), got {p!r}")
        tl = self.tool.with_position(p)
        F, X = self._solve(tl)
        k = float(self._k(tl)) if want_stiffness else None
        self._t += 1.0 / self.rate
        return self._report(p, F, X, k)


def _unit_or_z(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.array([0.0, 0.0, 1.0])
