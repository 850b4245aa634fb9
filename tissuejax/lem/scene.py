r"""Scenes with a long-element body (``model = "lem"``), run through ``tissuejax run``.

:mod:`tissuejax.scene` hands a TOML document whose body has ``model = "lem"`` to
:func:`parse_scene`, its :class:`~tissuejax.scene.Scene` to :func:`build` and the run to
:func:`run_scene`.  The same strictness applies: every key is checked, unknown keys are errors
naming the key path.

Scene keys (SI units)
---------------------
``[scene]`` as usual; ``kind`` = ``"static"`` (frames at load factors s = k/load_steps, the tool at
its trajectory point t = s, gravity ramped by s) or ``"quasistatic"`` (a static LEM solve per time
t_k of ``solver.n_steps`` / ``solver.times`` / ``solver.duration``).

``[[body]]`` (exactly one): ``name``, ``model = "lem"``, ``surface`` = ``{generator = "liver" |
"ellipsoid" | "box", ...}`` or ``{file = "path"}`` (a closed surface: OBJ/STL/PLY/OFF/VTK/...;
a volume mesh file gives its boundary), ``material = {E [Pa], rho [kg/m³] = 1050}``,
``lem = {spacing [m] (required), families = ["x", "y", "z"], mode = "two_ended" | "anchored",
support = "-z" (anchored), tension [N/m] (default 0.5·E·s), baseline = false (gravity baseline),
max_contacts = 64, max_iter = 16, min_alignment = 0.5}``.  Generators: ``liver`` (``subdivisions``
= 3, ``semi_axes`` [3] m, ``center`` [3], ``taper``, ``arch``, ``bend``), ``ellipsoid``
(``semi_axes``, ``center``, ``subdivisions``), ``box`` (``size``, ``origin``, ``n``).

``[[tool]]`` (at most one): ``name``, ``shape`` = ``"sphere"`` (``radius``) | ``"plane"``
(``normal``) | ``"flat_punch"`` (``radius``, ``height``, ``axis``) | ``"box_punch"``
(``half_extents``, ``axes``), ``trajectory`` as for FEM scenes.  LEM contact imposes the element
displacements (no penalty), so there is no ``contact`` table.

``[gravity]`` ``g``, ``ramp``, ``ramp_time`` (no ``[gravity]``: no gravity).  ``[solver]`` ``type =
"static"``, ``load_steps``, ``n_steps``, ``times``, ``duration``.  No ``[[constraint]]`` or
``[[load]]`` (use ``mode = "anchored"`` for a support).  ``[output]`` as usual, with the probes
``point_displacement``, ``mean_displacement`` and ``max_displacement`` over surface vertices
(``nodes`` = "all" | "surface" | a box).

Outputs: ``results.h5`` (the results schema; positions are the surface vertices; outputs
``<tool>_depth``, ``<tool>_force``, ``pressure`` and the probes; solver stats: active-set
iterations, contacts, convergence), ``frames.xdmf`` + ``frames.h5`` (the deformed surface with
``u``), ``plot.png`` (force against depth), ``state.h5`` when a solve fails.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np

from .. import tools
from .. import interrupts
from .. import scene as sc
from ..output import Progress, RunFolder, XdmfSeriesWriter, plot_series
from . import schema
from ..solvers.static import SolverError
from . import geometry as geo
from .build import build as lem_build
from .build import make_params
from .solve import factorize, solve

__all__ = ["is_lem", "parse_scene", "build", "run_scene", "LEMBuilt", "LEMBodySpec", "LEMSpec", "SurfaceSpec"]

PROBES = ("point_displacement", "mean_displacement", "max_displacement")
_SURFACE_FN = {"liver": geo.liver_surface, "ellipsoid": geo.ellipsoid_surface, "box": geo.box_surface}


def is_lem(raw: Mapping[str, Any]) -> bool:
    """True when the TOML document has a body with ``model = "lem"``."""
    b = raw.get("body") if isinstance(raw, Mapping) else None
    return isinstance(b, list) and any(isinstance(x, dict) and x.get("model") == "lem" for x in b)


@dataclasses.dataclass(frozen=True)
class SurfaceSpec:
    """``body.surface``: a generator with arguments, or a file."""

    generator: str | None
    args: tuple = ()
    file: str | None = None
    path: str = ""


@dataclasses.dataclass(frozen=True)
class LEMSpec:
    """``body.lem`` (module docstring)."""

    spacing: float
    families: tuple = (0, 1, 2)
    mode: str = "two_ended"
    support: str | None = None
    tension: float | None = None
    baseline: bool = False
    max_contacts: int = 64
    max_iter: int = 16
    min_alignment: float = 0.5


@dataclasses.dataclass(frozen=True)
class LEMBodySpec(sc.BodySpec):
    """A ``[[body]]`` with ``model = "lem"``: the surface and the LEM settings."""

    surface: SurfaceSpec | None = None
    lem: LEMSpec | None = None


# ----------------------------------------------------------------------------------------
# parsing: the tables are validated by tissuejax.lem.schema, then turned into the spec
def _body_spec(b: schema.LEMBody, i: int) -> LEMBodySpec:
    path = f"body[{i}]"
    srf = b.surface
    if isinstance(srf, schema.SurfaceFile):
        surface = SurfaceSpec(None, file=srf.file, path=f"{path}.surface")
    else:
        args = tuple((k, getattr(srf, k)) for k in sc.schema.keys_of(type(srf)) if k != "generator" and k in srf.model_fields_set)
        surface = SurfaceSpec(srf.generator, args, path=f"{path}.surface")
    s = b.lem
    lem = LEMSpec(
        spacing=s.spacing,
        families=tuple("xyz".index(a) for a in s.families),
        mode=s.mode,
        support=s.support,
        tension=s.tension,
        baseline=s.baseline,
        max_contacts=s.max_contacts,
        max_iter=s.max_iter,
        min_alignment=s.min_alignment,
    )
    return LEMBodySpec(
        name=b.name or f"body{i}",
        mesh=sc.MeshSpec(None, path=f"{path}.surface"),
        model="lem",
        law="lem",
        material=sc.MaterialSpec(E=b.material.E, rho=b.material.rho, path=f"{path}.material"),
        path=path,
        surface=surface,
        lem=lem,
    )


def _tool_spec(t: Any, i: int) -> sc.ToolSpec:
    path = f"tool[{i}]"
    traj = sc.trajectory_spec(t.trajectory)
    kw: dict[str, Any] = {}
    for key in sc.SHAPE_KEYS[t.shape]:
        v = getattr(t, key)
        kw[key] = tuple(tuple(r) for r in v) if key == "axes" and v is not None else (tuple(v) if isinstance(v, tuple) else v)
    if t.shape == "flat_punch" and kw["height"] is None:
        kw["height"] = kw["radius"]
    for key in ("axis", "normal"):
        if key in kw and kw[key] is None:
            if traj.unit_direction is None:
                raise sc.SceneError(f"{path}.{key} is required: the {traj.type!r} trajectory has no direction to default it to")
            kw[key] = tuple(float(c) for c in traj.unit_direction)
    return sc.ToolSpec(name=t.name or f"tool{i}", shape=t.shape, contact=None, trajectory=traj, path=path, **kw)


def _solver_spec(s: schema.LEMSolver, kind: str, tools_: tuple) -> sc.SolverSpec:
    if kind == "static":
        return sc.SolverSpec("static", load_steps=s.load_steps)
    duration = s.duration
    if s.times is None and duration is None:
        end = max((tl.trajectory.end_time for tl in tools_), default=0.0)
        duration = end if end > 0 else 1.0
    return sc.SolverSpec("static", load_steps=s.load_steps, times=s.times, n_steps=20 if s.n_steps is None else s.n_steps, duration=duration)


def parse_scene(raw: Mapping[str, Any] | schema.LEMSceneFile, *, text: str = "", base_dir: str | os.PathLike = ".", default_name: str = "scene") -> sc.Scene:
    """Validate a scene whose body is a long-element body (module docstring): a TOML dict or a
    Python-built :class:`~tissuejax.lem.schema.LEMSceneFile`."""
    m = sc.schema.validate(raw, schema.LEMSceneFile)
    info = sc.SceneInfo(m.scene.name or default_name, m.scene.description, m.scene.kind)
    body = _body_spec(m.body[0], 0)
    tools_ = tuple(_tool_spec(tl, i) for i, tl in enumerate(m.tool))
    gravity = None if m.gravity is None else sc.GravitySpec(tuple(m.gravity.g), sc.Ramp(m.gravity.ramp, m.gravity.ramp_time))
    output = sc.output_spec(m.output)
    names = [body.name] + [tl.name for tl in tools_]
    if len(set(names)) != len(names):
        raise sc.SceneError(f"body and tool names must differ, got {names}")
    reserved = {"load_factor", "pressure"} | {f"{tl.name}_{s}" for tl in tools_ for s in ("depth", "force")}
    seen = set()
    for pr in output.probes:
        if pr.type not in PROBES:
            raise sc.SceneError(f"{pr.path}.type = {pr.type!r} is not available for a long-element body; use one of {', '.join(PROBES)}")
        if pr.name in reserved or pr.name in seen:
            raise sc.SceneError(f"{pr.path}.name = {pr.name!r} is reserved or already used; choose another name")
        seen.add(pr.name)
        if pr.nodes is not None and pr.nodes.name not in (None, "all", "surface"):
            raise sc.SceneError(f'{pr.path}.nodes: a long-element body has the node selections "all", "surface" or a box, got {pr.nodes.name!r}')
    return sc.Scene(info=info, bodies=(body,), gravity=gravity, tools=tools_, solver=_solver_spec(m.solver, info.kind, tools_), output=output, text=text or m.to_toml(), base_dir=str(base_dir))


# ----------------------------------------------------------------------------------------
# building
@dataclasses.dataclass(frozen=True, eq=False)
class LEMBuilt:
    """A built long-element scene: the :class:`~tissuejax.lem.LEMBody`, its parameters and
    factor, the tool (or None) with its trajectory, the probes (vertex index sets)."""

    scene: sc.Scene
    body: Any
    params: dict
    factor: Any
    tool: Any = None
    trajectory: Any = None
    tool_name: str | None = None
    direction: np.ndarray | None = None
    start: np.ndarray | None = None
    probes: tuple = ()


def _surface(spec: SurfaceSpec, base_dir: str):
    try:
        if spec.file is not None:
            p = Path(spec.file)
            return p if p.is_absolute() else Path(base_dir) / p
        return _SURFACE_FN[spec.generator](**dict(spec.args))
    except (geo.LEMError, ValueError, TypeError) as err:
        raise sc.SceneError(f"{spec.path}: {err}") from None


def build(scene: sc.Scene) -> LEMBuilt:
    """Build the body (ray casting, SPEC §4.4), its factor, the tool and the probes."""
    spec = scene.bodies[0]
    ls = spec.lem
    surf = _surface(spec.surface, scene.base_dir)
    try:
        body = lem_build(surf, ls.spacing, families=ls.families, mode=ls.mode, support=ls.support, E=spec.material.E, tension=ls.tension, density=spec.material.rho)
    except (geo.LEMError, FileNotFoundError) as err:
        raise sc.scene_error(spec.path, err) from None
    params = make_params(body)
    factor = factorize(body, params)
    tool = traj = name = direction = start = None
    if scene.tools:
        ts = scene.tools[0]
        tool, traj = sc.make_tool(ts, jnp.float64)
        name, direction, start = ts.name, ts.trajectory.unit_direction, np.asarray(ts.trajectory.start, float)
    X = np.asarray(body.surface_nodes)
    probes = []
    for pr in scene.output.probes:
        if pr.type == "point_displacement":
            ids = np.asarray([int(np.argmin(np.linalg.norm(X - np.asarray(pr.point), axis=1)))])
        elif pr.nodes.name in ("all", "surface"):
            ids = np.arange(X.shape[0])
        else:
            ids = sc.box_nodes(X, pr.nodes)
            if ids.size == 0:
                raise sc.SceneError(f"{pr.path}.nodes: the box selects no surface vertex (bounding box {X.min(0).round(6).tolist()}..{X.max(0).round(6).tolist()})")
        probes.append(sc.Probe(pr.name, pr.type, ids, pr.component))
    return LEMBuilt(scene, body, params, factor, tool, traj, name, direction, start, tuple(probes))


# ----------------------------------------------------------------------------------------
# running
def _frames(scene: sc.Scene) -> list[tuple[float, float]]:
    s = scene.solver
    if scene.kind == "static":
        return [(0.0, 0.0)] + [(k / s.load_steps, k / s.load_steps) for k in range(1, s.load_steps + 1)]
    times = list(s.times) if s.times else list(np.linspace(0.0, s.duration, s.n_steps + 1))
    return [(float(t), 1.0) for t in times]


def run_scene(scene: sc.Scene | LEMBuilt, out_dir: str | os.PathLike, progress: bool = True, *, phase_hook=None) -> dict[str, Any]:
    """Run a long-element scene and write its outputs (module docstring); returns the summary
    dict of :func:`tissuejax.scene.run_scene`.  The folder is checked before the build and
    published as a unit, file-system failures end in :class:`~tissuejax.output.OutputError`
    after saving what is still possible, and ``phase_hook`` is called at each write phase,
    all as in :func:`tissuejax.scene.run_scene`."""
    t0 = time.perf_counter()
    folder = RunFolder(out_dir, sc.RUN_FILES, entry=sc.FILES["results"], phase_hook=phase_hook)  # before the build
    built = scene if isinstance(scene, LEMBuilt) else build(scene)
    scene = built.scene
    ls = scene.bodies[0].lem
    body, params, factor = built.body, built.params, built.factor
    g_full = np.asarray(scene.gravity.g if scene.gravity else (0.0, 0.0, 0.0), float)
    T_end = scene.end_time
    X = np.asarray(body.surface_nodes)
    rec: dict[str, list] = {k: [] for k in ("t", "s", "x", "F", "P", "pressure", "iters", "contacts", "conv", "pen")}
    probes = {p.name: [] for p in built.probes}
    status, message, good = "completed", "", None
    errors: list = []
    points = _frames(scene)
    opts = dict(baseline=ls.baseline, max_contacts=ls.max_contacts, max_iter=ls.max_iter, min_alignment=ls.min_alignment)
    try:
        with Progress(len(points), scene.name, enabled=progress, unit="step") as bar:
            for k, (t, s) in enumerate(points):
                f = 1.0
                if scene.gravity is not None:
                    r = scene.gravity.ramp
                    f = float(sc.ramp_factor(r.kind, r.time or T_end, t, s))
                tool = None if built.tool is None else tools.tool_at(built.tool, built.trajectory, t)
                sol = solve(body, params, tool, factor=factor, gravity=tuple(f * g_full), **opts)
                x = np.asarray(sol.surface_positions)
                if not (np.all(np.isfinite(x)) and np.isfinite(float(sol.pressure))):
                    raise SolverError(
                        f"the LEM solve at t = {t:.4g} s gave non-finite values (degenerate contact set?); check the tool path and the spacing",
                        state={"t": t, "x": rec["x"][-1] if rec["x"] else X, "step": k},
                    )
                rec["t"].append(t)
                rec["s"].append(s)
                rec["x"].append(x)
                rec["F"].append(np.asarray(sol.tool_force)[None] if tool is not None else np.zeros((0, 3)))
                rec["P"].append(np.asarray(tool.position)[None] if tool is not None else np.zeros((0, 3)))
                rec["pressure"].append(float(sol.pressure))
                rec["iters"].append(int(sol.iterations))
                rec["contacts"].append(int(sol.n_contacts))
                rec["conv"].append(bool(sol.converged))
                rec["pen"].append(float(sol.max_penetration))
                for pr in built.probes:
                    probes[pr.name].append(pr.evaluate(x, X, None))
                folder.phase(f"frame:{len(rec['t'])}")
                bar.update(1, contacts=int(sol.n_contacts))
        message = f"completed {len(rec['t'])} frames"
    except BaseException as err:
        if isinstance(err, KeyboardInterrupt) or interrupts.requested():  # also an error the interrupt caused where it landed
            interrupts.clear()  # handled here: the outputs below are written in full
            status, message = "interrupted", f"interrupted by the user after {len(rec['t'])} frames"
            if rec["x"]:
                good = {"t": rec["t"][-1], "x": rec["x"][-1], "step": len(rec["t"])}
        elif isinstance(err, SolverError):
            status, message = "diverged", str(err)
            st = err.state
            good = {"t": st["t"], "x": np.asarray(st["x"]), "step": st["step"]}
        else:
            folder.abort()
            raise
    nf = len(rec["t"])
    nt = 1 if built.tool is not None else 0
    F = np.asarray(rec["F"]).reshape(nf, nt, 3)
    P = np.asarray(rec["P"]).reshape(nf, nt, 3)
    outputs: dict[str, Any] = {name: np.asarray(v) for name, v in probes.items()}
    outputs["pressure"] = np.asarray(rec["pressure"])
    if scene.kind == "static":
        outputs["load_factor"] = np.asarray(rec["s"])
    depth = force = None
    if nt and built.direction is not None and nf:
        depth = (P[:, 0] - built.start) @ built.direction
        force = -(F[:, 0] @ built.direction) + 0.0  # + 0.0: no -0 N where the tool does not touch
        outputs[f"{built.tool_name}_depth"], outputs[f"{built.tool_name}_force"] = depth, force
    o = scene.output

    def frames() -> bool:
        if not (nf and o.xdmf):
            return False
        with XdmfSeriesWriter(folder.path / sc.FILES["xdmf"], body.surface, run_id=folder.run_id, opener=folder.stage_path) as w:
            for t, x in zip(rec["t"], rec["x"]):
                w.write(t, x)
        return True

    def plot(tmp: Path) -> None:
        if depth is not None:
            plot_series(tmp, 1e3 * depth, {f"{built.tool_name} force [N]": force}, "indentation depth [mm]", "tool force along the indentation [N]", scene.name)
        else:
            xs = np.asarray(rec["s"] if scene.kind == "static" else rec["t"])
            plot_series(tmp, xs, {"pressure ΔP [Pa]": outputs["pressure"]}, "load factor s [-]" if scene.kind == "static" else "time [s]", "fluid pressure [Pa]", scene.name)

    kw = None
    if o.hdf5:
        stats = {"active_set_iterations": np.asarray(rec["iters"]), "contacts": np.asarray(rec["contacts"]), "converged": np.asarray(rec["conv"]), "max_penetration": np.asarray(rec["pen"])}
        kw = dict(
            times=np.asarray(rec["t"]),
            tool_forces=F,
            tool_positions=P,
            tool_names=[built.tool_name] if nt else [],
            solver_stats=stats,
            outputs=outputs,
            params={scene.bodies[0].name: {k: np.asarray(v) for k, v in params.items()}},
            scene_text=scene.text,
        )
    positions = np.asarray(rec["x"]).reshape(nf, X.shape[0], 3) if o.hdf5 and o.positions else None
    try:
        files, state_file, status, message = sc.publish_run(folder, status, message, errors=errors, frames=frames, plot=plot if o.plot and nf else None, good=good, results_kw=kw, positions=positions)
    except BaseException:
        folder.abort()
        raise
    peak = float(np.max(force)) + 0.0 if force is not None and force.size else None  # + 0.0: never "-0 N"
    summary = {
        "scene": scene.name,
        "status": status,
        "message": message,
        "frames": nf,
        "t_end": rec["t"][-1] if nf else None,
        "wall_s": round(time.perf_counter() - t0, 3),
        "files": files,
        "state_file": state_file,
        "peak_tool_force_N": peak,
        "probes": {k: np.asarray(v[-1]).tolist() for k, v in probes.items() if v},
        "newton_iterations": 0,
        "elements": body.n,
        "active_set_iterations": int(sum(rec["iters"])),
        "notes": sc.untouched_tools([built.tool_name], F, X) if nt else [],
    }
    if errors:
        raise sc.io_failure(folder, errors, summary)
    return summary


sc.register_body_kind(sc.BodyKind("lem", detect=is_lem, parse=parse_scene, build=build, run=run_scene, built_type=LEMBuilt, schema=schema.LEMSceneFile))
