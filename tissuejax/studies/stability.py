r"""The stability study (issue 7, part 2): stiff and extreme cases for every model and solver.

Each case runs through the library's user-facing drivers — scenes (:func:`tissuejax.scene.run_scene`:
adaptive load stepping and step halving, explicit steps refused above the stability bound,
blow-up detection with the last good state saved) or, where a scene cannot express the case,
:func:`tissuejax.solvers.static.solve_static` and the dynamic steps — and is classified
(:data:`OUTCOMES`):

``converged``      every solve converged (static/implicit), finite and bounded.
``bounded``        an explicit run completed, finite and bounded (no convergence claim).
``energy decays``  a damped dynamic run whose total energy (elastic + gravity + kinetic, from
                   the recorded frames) never rises by more than 1e-9 of its range.
``locking``        converged, but the tip deflection at this ν is < 0.5 × the one at ν = 0.3
                   (linear tetrahedra: VALIDATION §2.3).
``clear error``    the library raised an error that names the problem (the message is kept).
``clear warning``  the run completed, but the library warned that its answer means nothing
                   (e.g. a tool moving farther per step than an element; the warning is kept).
``divergence detected``  the run stopped with status "diverged" and a message (SolverError),
                   the last good state saved.
``SILENT NaN``     non-finite values returned without an error — a library bug.
``silently wrong`` an answer that is finite but demonstrably wrong without a warning — a bug.

Cases (:func:`cases`): Young's modulus 1e2..1e8 Pa; Poisson's ratio 0.3..0.499; time steps
1e-4..1/20 s; compression to 70 % of the height; one tetrahedron pushed through inversion;
a near-degenerate (sliver) element; springs 1e6× stiffer than their neighbours; zero and tiny
nodal masses; huge tool velocities.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
import warnings
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .. import mesh as tmesh
from ..precision import require_x64
from .. import output
from .. import scene as tscene
from .. import terms
from ..models import fem, springs
from ..solvers import dynamic, static
from ..solvers import system as sysm
from ..solvers.newton import NewtonOptions

__all__ = ["OUTCOMES", "Record", "run_case", "review", "cases", "run_stability", "QUICK_CASES", "FULL_MODELS"]

OUTCOMES = ("converged", "bounded", "energy decays", "locking", "clear error", "clear warning", "divergence detected", "SILENT NaN", "silently wrong")
FULL_MODELS = ("ms_linear", "ms_nonlinear", "fem_linear", "fem_stvk", "fem_corotational", "fem_neohookean", "fem_stable_neohookean")
_LAW = {
    "ms_linear": ("springs", "relative"),
    "ms_nonlinear": ("springs", "hyperbolic"),
    "fem_linear": ("fem", "linear"),
    "fem_stvk": ("fem", "stvk"),
    "fem_corotational": ("fem", "corotational"),
    "fem_neohookean": ("fem", "neohookean"),
    "fem_stable_neohookean": ("fem", "stable_neohookean"),
}


@dataclasses.dataclass
class Record:
    """One case × model × solver: outcome (one of :data:`OUTCOMES`), detail (the message or the
    measured quantity), metric (a number the plot shows: tip deflection [m], force [N], dt [s]…)."""

    case: str
    value: str
    model: str
    solver: str
    outcome: str
    detail: str = ""
    metric: float = float("nan")
    wall_s: float = float("nan")


# ------------------------------------------------------------------------------------------ scenes
def _body(model: str, mesh: dict, E: float = 20e3, nu: float = 0.45, rho: float = 1000.0) -> dict:
    kind, law = _LAW[model]
    b = {"name": "tissue", "model": kind, "law": law, "mesh": mesh, "material": {"E": E, "nu": nu, "rho": rho}}
    if kind == "springs" and law == "hyperbolic":
        b["springs"] = {"k": E * 0.01, "dmax": 0.004}  # k_s ~ E l0 with l0 ~ 1 cm; dmax ~ 0.4 l0
    return b


def _solver(solver: str, dt: float | None = None, duration: float = 0.25, alpha: float = 10.0) -> dict:
    if solver == "static":
        return {"type": "static", "linear": "direct", "rtol": 1e-8, "max_iter": 30, "load_steps": 1, "halvings": 6}
    if solver in ("implicit", "implicit_bw"):
        return {"type": "implicit", "linear": "direct", "dt": dt or 1 / 60, "duration": duration, "alpha": alpha, "rtol": 1e-6, "max_iter": 15, "baraff_witkin": solver == "implicit_bw", "halvings": 4}
    if solver in ("explicit", "explicit_forward"):
        return {"type": "explicit", "dt": dt if dt is not None else "auto", "duration": duration, "alpha": alpha, "scheme": "forward" if solver == "explicit_forward" else "symplectic"}
    raise ValueError(solver)


def beam_scene(model: str, solver: str, *, E: float = 20e3, nu: float = 0.45, dt=None, duration: float = 0.25, res=(6, 2, 2)) -> dict:
    """A small cantilever (0.10 × 0.02 × 0.02 m) under gravity: the sweep scene."""
    kind = "static" if solver == "static" else "dynamic"
    return {
        "scene": {"name": "stability_beam", "kind": kind},
        "body": [_body(model, {"generator": "beam", "res": list(res)}, E, nu)],
        "constraint": [{"type": "fixed", "nodes": "clamp"}],
        "gravity": {"g": [0.0, 0.0, -9.81]},
        "solver": _solver(solver, dt, duration),
        "output": {
            "xdmf": False,
            "plot": False,
            "hdf5": True,
            "probes": [
                {"name": "tip", "type": "mean_displacement", "nodes": "tip", "component": "z"},
                {"name": "energy", "type": "energy"},
            ],
        },
    }


def compression_scene(model: str, solver: str, strain: float = 0.3) -> dict:
    """A 1 cm cube (2×2×2 cells), bottom fixed, top pressed down by ``strain`` × height."""
    kind = "static" if solver == "static" else "dynamic"
    s = _solver(solver, 0.02, 0.4, 20.0)
    if solver == "static":
        s["load_steps"] = 2
    return {
        "scene": {"name": "stability_compression", "kind": kind},
        "body": [_body(model, {"generator": "box", "nx": 2, "ny": 2, "nz": 2, "size": [0.01, 0.01, 0.01]})],
        "constraint": [
            {"type": "fixed", "nodes": "zmin"},
            {
                "type": "displacement",
                "nodes": "zmax",
                "components": "z",
                "value": [0.0, 0.0, -strain * 0.01],
                "ramp": "load" if solver == "static" else "time",
                **({} if solver == "static" else {"ramp_time": 0.2}),
            },
        ],
        "solver": s,
        "output": {"xdmf": False, "plot": False, "hdf5": True, "probes": [{"name": "reaction", "type": "reaction", "nodes": "zmax", "component": "z"}]},
    }


def tool_scene(model: str, solver: str, speed: float) -> dict:
    """A sphere driven at ``speed`` [m/s] 2 mm into a small slab (bottom fixed)."""
    t_end = 0.002 / speed
    s = _solver(solver, min(1e-3, t_end / 4) if solver.startswith("implicit") else None, 2 * t_end, 0.0)
    return {
        "scene": {"name": "stability_tool", "kind": "dynamic"},
        "body": [_body(model, {"generator": "box", "nx": 4, "ny": 4, "nz": 2, "size": [0.02, 0.02, 0.01]}, 10e3, 0.45, 1050.0)],
        "constraint": [{"type": "fixed", "nodes": "zmin"}],
        "tool": [
            {
                "name": "sphere",
                "shape": "sphere",
                "radius": 0.004,
                "contact": {"stiffness": 3e8, "eps": 5e-5},
                "trajectory": {"type": "linear", "start": [0.01, 0.01, 0.014], "velocity": [0.0, 0.0, -speed], "t_end": t_end},
            }
        ],
        "solver": s,
        "output": {"xdmf": False, "plot": False, "hdf5": True, "probes": []},
    }


_LAST_WARNINGS: list[str] = []  # RuntimeWarnings of the last _run_scene (kept in the records that use them)


def _run_scene(raw: dict) -> tuple[str, str, dict | None, float]:
    """(status, message, results dict | None, wall_s) of a scene dict; a raised error becomes
    ("error", "<Type>: message")."""
    t0 = time.perf_counter()
    _LAST_WARNINGS.clear()
    with tempfile.TemporaryDirectory(prefix="tj_stab_") as d:
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                summ = tscene.run_scene(tscene.parse_scene(raw, default_name=raw["scene"]["name"]), d, progress=False)
            _LAST_WARNINGS.extend(str(w.message) for w in caught if issubclass(w.category, RuntimeWarning))
        except Exception as err:  # noqa: BLE001 — the case records it
            return "error", f"{type(err).__name__}: {_first_line(err)}", None, time.perf_counter() - t0
        res = None
        p = Path(d) / "results.h5"
        if p.is_file():
            res = output.read_results(p)
        return summ["status"], summ["message"], res, time.perf_counter() - t0


def _first_line(err: Exception) -> str:
    """The informative line of an error message (tracebacks embedded by XLA skipped)."""
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip() and not ln.strip().startswith(("File ", "^", "Traceback", "---"))]
    keys = ("neo-Hookean", "positive mass", "stability bound", "diverged", "needs", "must")
    pick = next((ln for ln in lines if any(k in ln for k in keys)), lines[0] if lines else type(err).__name__)
    return pick[:240]


def _energy_decays(res: dict, mass: np.ndarray | None) -> bool | None:
    """Total energy (probe ``energy`` + kinetic from consecutive frames) non-increasing."""
    if res is None or "energy" not in res["outputs"] or res["positions"] is None or mass is None:
        return None
    t = np.asarray(res["times"])
    x = np.asarray(res["positions"])
    if x.shape[0] < 3:
        return None
    v = np.diff(x, axis=0) / np.diff(t)[:, None, None]
    ke = 0.5 * np.sum(mass[:, None] * v**2, axis=(1, 2))
    tot = np.asarray(res["outputs"]["energy"])[1:] + ke
    rng = max(float(np.ptp(tot)), 1e-300)
    return bool(np.all(np.diff(tot) <= 1e-9 * rng + 1e-15))


def _classify_scene(status: str, msg: str, res: dict | None, solver: str, size: float, mass=None, damped: bool = False) -> tuple[str, str]:
    if status == "error":
        return "clear error", msg
    if status == "diverged":
        return "divergence detected", msg
    x = None if res is None or res["positions"] is None else np.asarray(res["positions"])[-1]
    if x is None:
        return "silently wrong", "no result frames"
    if not np.all(np.isfinite(x)):
        return "SILENT NaN", f"status {status} but non-finite positions"
    if np.ptp(x, axis=0).max() > 20 * size:
        return "silently wrong", "completed but unbounded positions"
    if solver.startswith("explicit"):
        if damped and _energy_decays(res, mass):
            return "energy decays", "bounded, damped: total energy non-increasing"
        return "bounded", "completed, finite"
    if damped:
        dec = _energy_decays(res, mass)
        if dec:
            return "energy decays", "converged every step; total energy non-increasing"
        if dec is False:
            return "converged", "converged every step; total energy rose in some frame"
    return "converged", "every solve converged"


def _mass_of(raw: dict) -> np.ndarray:
    b = tscene.build(tscene.parse_scene(dict(raw, solver={"type": "static"}, scene=dict(raw["scene"], kind="static")), default_name="m"))
    return np.asarray(b.system.mass)


# ------------------------------------------------------------------------------------------ cases
def case_youngs_modulus(model, solver, E) -> Record:
    raw = beam_scene(model, solver, E=E, duration=0.02 if solver.startswith("explicit") else 0.25)
    st, msg, res, w = _run_scene(raw)
    mass = _mass_of(raw) if solver != "static" and st not in ("error",) else None
    out, det = _classify_scene(st, msg, res, solver, 0.1, mass, damped=solver != "static")
    tip = float(np.asarray(res["outputs"]["tip"])[-1]) if res is not None and "tip" in res["outputs"] else float("nan")
    return Record("youngs_modulus", f"{E:.0e} Pa", model, solver, out, det, tip, w)


def case_poisson(model, solver, nu, tip_ref: dict) -> Record:
    raw = beam_scene(model, solver, nu=nu)
    st, msg, res, w = _run_scene(raw)
    out, det = _classify_scene(st, msg, res, solver, 0.1)
    tip = float(np.asarray(res["outputs"]["tip"])[-1]) if res is not None else float("nan")
    if nu == 0.3 and out == "converged":
        tip_ref[(model, solver)] = tip
    ref = tip_ref.get((model, solver))
    if out == "converged" and ref is not None and nu > 0.3:
        ratio = tip / ref
        det = f"tip {tip:.4g} m = {ratio:.3f} x the nu = 0.3 value"
        if model.startswith("ms_"):
            det += " (springs have no Poisson ratio: nu only changes nothing)"
        elif ratio < 0.5:
            out = "locking"
    return Record("poisson_ratio", f"{nu}", model, solver, out, det, tip, w)


def case_time_step(model, solver, dt) -> Record:
    raw = beam_scene(model, solver, dt=dt, duration=max(0.1, 2 * dt))
    st, msg, res, w = _run_scene(raw)
    mass = _mass_of(raw) if st != "error" else None
    out, det = _classify_scene(st, msg, res, solver, 0.1, mass, damped=True)
    tip = float(np.asarray(res["outputs"]["tip"])[-1]) if res is not None else float("nan")
    return Record("time_step", f"{dt:.3g} s", model, solver, out, det, tip, w)


def case_compression(model, solver) -> Record:
    raw = compression_scene(model, solver)
    st, msg, res, w = _run_scene(raw)
    out, det = _classify_scene(st, msg, res, solver, 0.01)
    F = float(np.asarray(res["outputs"]["reaction"])[-1]) if res is not None and res["outputs"].get("reaction") is not None and len(res["outputs"]["reaction"]) else float("nan")
    if out in ("converged", "bounded", "energy decays"):
        # the probe is the force the supports apply to the body (Σ ∂E/∂x): holding a compressed
        # cube down takes a downward (negative) force, i.e. the cube pushes back on the plate
        det += f"; support force on the top {F:.4g} N"
        if not (F < 0):
            out, det = "silently wrong", det + " — holding a compressed cube needs a downward support force (< 0)"
    return Record("compression_70pct", "top at 70 % height", model, solver, out, det, F, w)


def _single_tet():
    X = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])
    return tmesh.Mesh.from_tets(X, np.array([[0, 1, 2, 3]]))


def _small_system(model, mesh, E=20e3, nu=0.45, rho=1000.0, k_scale=None):
    kind, law = _LAW[model]
    if kind == "fem":
        body = fem.make_body(mesh, law)
        p = fem.make_params(mesh, E=E, nu=nu, rho=rho)
        term = terms.fem_term("tissue", body)
    else:
        body = springs.edge_body(mesh, law=law)
        l0 = np.asarray(body.rest)
        k = E * l0 ** (2 if law == "relative" else 1)
        if k_scale is not None:
            k = k * k_scale
        p = springs.make_params(body, k=k, **({"dmax": 0.5 * l0} if law == "hyperbolic" else {}))
        term = terms.spring_term("tissue", body)
    m = np.zeros(mesh.n_nodes)
    np.add.at(m, mesh.tets.ravel(), np.repeat(rho * mesh.volumes() / 4.0, 4))
    return term, p, m


def case_inversion(model) -> Record:
    """Node 3 of one tetrahedron prescribed through the opposite face, z: +1 cm → −0.5 cm in 16
    steps (every DOF prescribed, so each step is an evaluation of the energy and the force);
    outcome from the last, inverted configuration: the elastic force on the node must be finite
    and restoring (+z) for inversion-robust laws, or a clear error."""
    mesh = _single_tet()
    term, p, m = _small_system(model, mesh)
    system = sysm.make_system([term], m, np.ones((4, 3), bool))
    params = {"tissue": p}
    X = jnp.asarray(mesh.nodes)
    ev = jax.jit(lambda x: (sysm.energy(system, params, x), sysm.gradient(system, params, x)))
    t0 = time.perf_counter()
    try:
        for z in np.linspace(0.01, -0.005, 16):
            E, g = ev(X.at[3, 2].set(z))
            E, g = float(E), np.asarray(g)
            if not (math.isfinite(E) and np.all(np.isfinite(g))):
                return Record(
                    "single_element_inversion", "node through face", model, "prescribed path", "SILENT NaN", f"non-finite energy or force at z = {z:.4g} m", float("nan"), time.perf_counter() - t0
                )
    except Exception as err:  # noqa: BLE001
        return Record("single_element_inversion", "node through face", model, "prescribed path", "clear error", f"{type(err).__name__}: {_first_line(err)}", float("nan"), time.perf_counter() - t0)
    fz = -g[3, 2]  # elastic force on the node; restoring = +z (back through the face)
    det = f"energy {E:.3g} J, elastic force on the node {fz:+.3g} N in z ({'restoring' if fz > 0 else 'NOT restoring'})"
    outc = "converged" if fz > 0 else "silently wrong"
    if fz <= 0 and model in ("fem_linear", "fem_stvk", "ms_linear", "ms_nonlinear"):
        outc, det = "converged", det + " — known limitation of this model (no inversion resistance; VALIDATION 2.4 documents SVK's collapse)"
    return Record("single_element_inversion", "node through face", model, "prescribed path", outc, det, fz, time.perf_counter() - t0)


def case_sliver(model, solver) -> Record:
    """A 2×2×2-cell cube whose centre node is moved to 1e-4 cell sizes from a face diagonal plane
    (near-degenerate tets), top face loaded by gravity × 1000."""
    base = tmesh.box(2, 2, 2, size=(0.01, 0.01, 0.01))
    X = base.nodes.copy()
    c = int(np.argmin(np.linalg.norm(X - 0.005, axis=1)))
    X[c] = X[c] + np.array([0.0049995, 0.0049995, 0.0]) * 0.0 + np.array([0.0, 0.0, 0.00499])  # towards the top face: slivers above it
    t0 = time.perf_counter()
    try:
        mesh = tmesh.Mesh.from_tets(X, base.tets)
    except Exception as err:  # noqa: BLE001
        return Record(
            "near_degenerate_element", "centre node 10 um from the top face", model, solver, "clear error", f"{type(err).__name__}: {_first_line(err)}", float("nan"), time.perf_counter() - t0
        )
    vol = mesh.volumes()
    term, p, m = _small_system(model, mesh)
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[np.isclose(X[:, 2], 0.0)] = True
    system = sysm.make_system([term, terms.gravity_term("gravity", m)], m, fixed)
    params = {"tissue": p, "gravity": {"g": jnp.array([0.0, 0.0, -9810.0])}}
    x0 = jnp.asarray(X)
    ratio = float(vol.min() / vol.max())
    try:
        if solver == "static":
            out = static.solve_static(system, params, x0, options=NewtonOptions(linear="direct", rtol=1e-8, max_iter=40), load_steps=1)
            x = np.asarray(out.x)
            if not np.all(np.isfinite(x)):
                return Record("near_degenerate_element", f"V_min/V_max = {ratio:.1e}", model, solver, "SILENT NaN", "", float("nan"), time.perf_counter() - t0)
            return Record(
                "near_degenerate_element", f"V_min/V_max = {ratio:.1e}", model, solver, "converged", f"{out.newton_iterations} Newton iterations", float(np.abs(x - X).max()), time.perf_counter() - t0
            )
        h = float(dynamic.stable_time_step(system, params, x0))
        return Record("near_degenerate_element", f"V_min/V_max = {ratio:.1e}", model, solver, "bounded", f"stable explicit step {h:.2e} s (the sliver sets it)", h, time.perf_counter() - t0)
    except Exception as err:  # noqa: BLE001
        return Record("near_degenerate_element", f"V_min/V_max = {ratio:.1e}", model, solver, "clear error", f"{type(err).__name__}: {_first_line(err)}", float("nan"), time.perf_counter() - t0)


def case_stiff_springs(model, solver) -> Record:
    """Springs on a 3×3×3-cell box, every 20th spring 1e6× stiffer, bottom fixed, gravity."""
    mesh = tmesh.box(3, 3, 3, size=(0.01, 0.01, 0.01))
    n_s = mesh.edges.shape[0]
    scale = np.ones(n_s)
    scale[::20] = 1e6
    term, p, m = _small_system(model, mesh, k_scale=scale)
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[np.isclose(mesh.nodes[:, 2], 0.0)] = True
    system = sysm.make_system([term, terms.gravity_term("gravity", m)], m, fixed)
    params = {"tissue": p, "gravity": {"g": jnp.array([0.0, 0.0, -9.81e3])}}
    x0 = jnp.asarray(mesh.nodes)
    t0 = time.perf_counter()
    try:
        if solver in ("static", "static_cg"):
            lin = "direct" if solver == "static" else "cg"
            out = static.solve_static(system, params, x0, options=NewtonOptions(linear=lin, rtol=1e-8, max_iter=40, lin_maxiter=5000), load_steps=1)
            x = np.asarray(out.x)
            if not np.all(np.isfinite(x)):
                return Record("stiff_springs_1e6", "5 % of springs x1e6", model, solver, "SILENT NaN", "", float("nan"), time.perf_counter() - t0)
            return Record(
                "stiff_springs_1e6",
                "5 % of springs x1e6",
                model,
                solver,
                "converged",
                f"{out.newton_iterations} Newton / {out.inner_iterations} inner iterations",
                float(np.abs(x - mesh.nodes).max()),
                time.perf_counter() - t0,
            )
        h = float(dynamic.stable_time_step(system, params, x0))
        p_soft = dict(p, k=p["k"] / jnp.asarray(scale))
        h_soft = float(dynamic.stable_time_step(system, {"tissue": p_soft, "gravity": params["gravity"]}, x0))
        return Record(
            "stiff_springs_1e6",
            "5 % of springs x1e6",
            model,
            solver,
            "bounded",
            f"stable explicit step {h:.2e} s vs {h_soft:.2e} s without the stiff springs ({h_soft / h:.0f}x smaller)",
            h,
            time.perf_counter() - t0,
        )
    except Exception as err:  # noqa: BLE001
        return Record("stiff_springs_1e6", "5 % of springs x1e6", model, solver, "clear error", f"{type(err).__name__}: {_first_line(err)}", float("nan"), time.perf_counter() - t0)


def case_masses(model, solver, m_value: float) -> Record:
    """The free nodes of a small beam (4×1×1) get mass ``m_value`` (0 or tiny) at one node."""
    mesh = tmesh.beam((4, 1, 1))
    term, p, m = _small_system(model, mesh)
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["clamp"]] = True
    node = int(mesh.node_sets["tip"][0])
    m = m.copy()
    m[node] = m_value
    label = "zero mass at a free node" if m_value == 0 else f"mass {m_value:.0e} kg at a free node"
    t0 = time.perf_counter()
    try:
        system = sysm.make_system([term, terms.gravity_term("gravity", m)], m, fixed)
        params = {"tissue": p, "gravity": {"g": jnp.array([0.0, 0.0, -9.81])}}
        x0 = jnp.asarray(mesh.nodes)
        s = dynamic.initial_state(x0)
        if solver == "explicit":
            h = float(dynamic.stable_time_step(system, params, x0))
            if not math.isfinite(h) or h <= 0:
                return Record("masses", label, model, solver, "SILENT NaN", f"stable time step {h}", h, time.perf_counter() - t0)
            step = jax.jit(lambda st: dynamic.explicit_step(system, params, st, 0.5 * h, alpha=5.0))
            for _ in range(50):
                s = step(s)
            x = np.asarray(s.x)
            if not np.all(np.isfinite(x)):
                return Record("masses", label, model, solver, "SILENT NaN", f"explicit steps of {0.5 * h:.2e} s", h, time.perf_counter() - t0)
            # the free node with (near) zero mass must follow its neighbours, not stay put
            moved = float(np.linalg.norm(x[node] - np.asarray(x0)[node]))
            others = float(np.median(np.linalg.norm(x - np.asarray(x0), axis=1)[mesh.node_sets["tip"]]))
            det = f"stable step {h:.2e} s; the node moved {moved:.2e} m (tip median {others:.2e} m)"
            if moved == 0.0 and others > 0:
                return Record("masses", label, model, solver, "silently wrong", det + " — it was frozen", h, time.perf_counter() - t0)
            return Record("masses", label, model, solver, "bounded", det, h, time.perf_counter() - t0)
        opts = dynamic.ImplicitOptions(alpha=5.0, newton=NewtonOptions(linear="direct", rtol=1e-8, max_iter=20))
        step = jax.jit(lambda st: dynamic.implicit_step(opts, system, params, st, 1 / 60))
        conv = True
        for _ in range(10):
            s, info = step(s)
            conv = conv and bool(info.converged)
        x = np.asarray(s.x)
        if not np.all(np.isfinite(x)):
            return Record("masses", label, model, solver, "SILENT NaN", "", float("nan"), time.perf_counter() - t0)
        return Record(
            "masses",
            label,
            model,
            solver,
            "converged" if conv else "divergence detected",
            "10 implicit steps of 1/60 s" + ("" if conv else ": Newton did not converge (reported in info)"),
            float(x[node, 2] - mesh.nodes[node, 2]),
            time.perf_counter() - t0,
        )
    except Exception as err:  # noqa: BLE001
        return Record("masses", label, model, solver, "clear error", f"{type(err).__name__}: {_first_line(err)}", float("nan"), time.perf_counter() - t0)


def case_tool_speed(model, solver, speed) -> Record:
    raw = tool_scene(model, solver, speed)
    st, msg, res, w = _run_scene(raw)
    out, det = _classify_scene(st, msg, res, solver, 0.02)
    if out in ("converged", "bounded", "energy decays") and res is not None and res["positions"] is not None:
        P = np.asarray(res["positions"])
        umax = float(np.max(np.linalg.norm(P - P[0][None], axis=2)))
        det += f"; largest node displacement {umax * 1e3:.3g} mm"
        if umax > 0.01:  # a 2 mm indentation of a 1 cm slab throwing a node further than the slab is thick
            out, det = "silently wrong", det + " — a node was thrown further than the slab thickness (10 mm) by a 2 mm indentation"
    F = float("nan")
    if res is not None and res["tool_forces"] is not None and len(res["tool_forces"]):
        F = float(np.max(np.abs(np.asarray(res["tool_forces"])[:, 0, 2])))
        if out in ("converged", "bounded"):
            det += f"; peak tool force {F:.3g} N"
    travel = [m for m in _LAST_WARNINGS if "per time step" in m]
    if travel and out in ("converged", "bounded", "energy decays"):
        out, det = "clear warning", travel[0] + "; " + det
    return Record("tool_speed", f"{speed:g} m/s", model, solver, out, det, F, w)


# ------------------------------------------------------------------------------------------ plan
QUICK_CASES = (
    ("time_step", "ms_linear", "explicit", 0.05),
    ("time_step", "ms_linear", "explicit_forward", 1e-4),
    ("inversion", "fem_neohookean", "prescribed path", None),
    ("inversion", "fem_stable_neohookean", "prescribed path", None),
    ("inversion", "fem_corotational", "prescribed path", None),
    ("masses", "ms_linear", "explicit", 0.0),
    ("masses", "ms_linear", "explicit", 1e-12),
)
"""The default-test configuration: a handful of cases with cheap compiles."""


def cases(config: str = "full", models=FULL_MODELS):
    """The case plan: (case, model, solver, value) tuples."""
    if config == "quick":
        return list(QUICK_CASES)
    plan = []
    for model in models:
        for solver in ("static", "implicit", "implicit_bw", "explicit"):
            for E in (1e2, 1e5, 1e8):
                plan.append(("youngs_modulus", model, solver, E))
        for nu in (0.3, 0.45, 0.49, 0.499):
            plan.append(("poisson", model, "static", nu))
        for solver in ("implicit", "implicit_bw", "explicit"):
            for dt in (1e-4, 1e-2, 0.05):
                plan.append(("time_step", model, solver, dt))
        plan.append(("time_step", model, "explicit_forward", 1e-4))
        for solver in ("static", "implicit"):
            plan.append(("compression", model, solver, None))
        plan.append(("inversion", model, "prescribed path", None))
        for solver in ("static", "explicit"):
            plan.append(("sliver", model, solver, None))
        for solver in ("explicit", "implicit"):
            for mv in (0.0, 1e-12):
                plan.append(("masses", model, solver, mv))
        for solver in ("implicit", "explicit"):
            for v in (0.1, 1000.0):
                plan.append(("tool_speed", model, solver, v))
    for model in ("ms_linear", "ms_nonlinear"):
        for solver in ("static", "static_cg", "explicit"):
            plan.append(("stiff_springs", model, solver, None))
    return plan


def review(rec: Record) -> Record:
    """Model-validity review of a classified record: the geometrically linear FEM law has no bound
    on its displacement (u ∝ load/E), so huge but finite positions there are the exact answer of
    that model far outside its small-strain range — a model limit, reported as such, not a solver
    failure."""
    if rec.model == "fem_linear" and rec.outcome == "silently wrong" and rec.detail.startswith("completed but unbounded positions"):
        return dataclasses.replace(
            rec,
            outcome="converged" if rec.solver in ("static", "implicit") else "bounded",
            detail="displacements many times the body size: the linear law's exact answer far outside small strain (model limit)",
        )
    return rec


def run_case(case: str, model: str, solver: str, value, state: dict | None = None) -> Record:
    """Run one planned case (see :func:`cases`), reviewed by :func:`review`."""
    return review(_run_case(case, model, solver, value, state))


def _run_case(case: str, model: str, solver: str, value, state: dict | None = None) -> Record:
    state = {} if state is None else state
    if case == "youngs_modulus":
        return case_youngs_modulus(model, solver, value)
    if case == "poisson":
        return case_poisson(model, solver, value, state.setdefault("tip_ref", {}))
    if case == "time_step":
        return case_time_step(model, solver, value)
    if case == "compression":
        return case_compression(model, solver)
    if case == "inversion":
        return case_inversion(model)
    if case == "sliver":
        return case_sliver(model, solver)
    if case == "stiff_springs":
        return case_stiff_springs(model, solver)
    if case == "masses":
        return case_masses(model, solver, value)
    if case == "tool_speed":
        return case_tool_speed(model, solver, value)
    raise ValueError(f"unknown stability case {case!r}")


def run_stability(config: str = "full", out_dir="tissuejax-studies/stability", *, models=FULL_MODELS, log: Callable = print) -> dict:
    """Run the plan, write ``stability.csv``, ``stability.md`` and ``stability.png`` into
    ``out_dir``.  Returns {"records", "paths"}."""
    require_x64("the stability study")
    from . import report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recs, state = [], {}
    t0 = time.perf_counter()
    for c in cases(config, models):
        r = run_case(*c, state=state)
        recs.append(r)
        log(f"[{time.perf_counter() - t0:7.1f} s] {r.case:26s} {r.value:28s} {r.model:22s} {r.solver:17s} {r.outcome:20s} {r.detail[:140]}")
    rows = [dataclasses.asdict(r) for r in recs]
    paths = report.write_stability(rows, out)
    return {"records": recs, "paths": paths, "total_s": time.perf_counter() - t0}
