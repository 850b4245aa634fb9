r"""The error-against-run-time study (issue 7, part 1): every model × solver × resolution ×
tolerance on the fixed scenes of :mod:`.problems`, error against a converged reference, wall
time, a Pareto front, tables and a generated summary (:mod:`.report`).

Reference per scene: the classic neo-Hookean FEM (the law of the jax-fem S1 reference) on the
``ref`` mesh of :data:`~tissuejax.studies.problems.RESOLUTIONS`, solved by full Newton with a
sparse direct inner solve to ‖R‖ ≤ 1e-8 f_ref (accepted down to 1e-7 where round-off stalls
Newton) along the same load path.  Closed forms where
they apply: the beam reference is checked against BENCHMARKS S1 (−0.0514 m at r2, jax-fem);
the sphere force is bracketed by the exact Sneddon sphere-on-half-space forces of the two layer
moduli (the slab is layered — a 10× stiffer 2 mm skin on 18 mm of tissue — and d/R = 0.4, so
Hertz itself does not apply); the thigh probe (curved, finite, capsule) has no closed form.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..precision import require_x64
from . import metrics, problems, runners

__all__ = ["StudyConfig", "QUICK", "FULL", "TINY", "reference", "run_study", "check_invariants", "sneddon_sphere_force", "lem_available"]

DYN_TOLS = (1e-2, 1e-4, 1e-6)
BENCH_S1_TIP = -0.0514  # m, BENCHMARKS.md S1 r2 neo-Hookean (jax-fem)


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """scenes; models; plan: (resolution label, solver, tolerances[, models]) entries run for
    every scene × model (or only the listed models; or a dict scene → such entries); ref: the reference resolution label per scene; n_inc: load increments per
    scene; max_time: simulated-time cap of the dynamic runs [s]."""

    name: str
    scenes: tuple
    models: tuple
    plan: tuple
    ref: dict
    n_inc: dict = dataclasses.field(default_factory=lambda: {"beam_sag": 4, "slab_sphere": 8, "thigh_probe": 16})
    max_time: float = 4.0
    ref_solver: str = "static_newton_direct"
    ref_tol: float = 1e-8


_DYN = (("implicit_bw", DYN_TOLS), ("implicit_newton", DYN_TOLS), ("explicit_symplectic", DYN_TOLS))

_SOLVER_STUDY = ("ms_linear", "fem_neohookean")
_BEAM_PLAN = (
    ("coarse", "static_newton_direct", (1e-6,)),
    ("base", "static_newton_direct", (1e-6,)),
    ("base", "static_newton_cg", (1e-6,)),
    ("base", "explicit_symplectic", DYN_TOLS),
    # the seed's solver families, measured on two models (one spring, one FEM)
    ("base", "static_newton_sor", (1e-6,), _SOLVER_STUDY),
    ("base", "static_modified_cg", (1e-6,), _SOLVER_STUDY),
    ("base", "implicit_bw", DYN_TOLS, _SOLVER_STUDY),
    ("base", "implicit_newton", DYN_TOLS, _SOLVER_STUDY),
)
_INDENT_PLAN = (
    ("coarse", "static_newton_direct", (1e-6,)),
    ("base", "static_newton_direct", (1e-6,)),
    ("base", "static_newton_cg", (1e-6,)),
    ("base", "implicit_bw", DYN_TOLS),
    ("base", "explicit_symplectic", DYN_TOLS),
)
_THIGH_PLAN = (
    ("coarse", "static_newton_direct", (1e-6,)),
    ("base", "static_newton_direct", (1e-6,)),
    ("base", "explicit_symplectic", DYN_TOLS),
)

FULL = StudyConfig(
    name="full",
    scenes=("slab_sphere", "beam_sag", "thigh_probe"),  # the most relevant first: outputs are written after every model
    models=("ms_linear", "ms_nonlinear", "fem_linear", "fem_stvk", "fem_corotational", "fem_neohookean"),
    plan={"beam_sag": _BEAM_PLAN, "slab_sphere": _INDENT_PLAN, "thigh_probe": _THIGH_PLAN},
    ref={"beam_sag": "ref", "slab_sphere": "ref", "thigh_probe": "ref"},
)
"""The full study (sized for a shared 2-core machine, where compilation dominates): every model
with direct and CG Newton and explicit on the slab and the beam (plus Baraff–Witkin on the
slab), direct and explicit on the thigh, a coarse direct run everywhere; SOR, modified Newton,
Baraff–Witkin and implicit Newton on the beam for one spring and one FEM model.  The tolerance axis: static solves at rtol 1e-6 (one
compile per tolerance), dynamic runs at 1e-2 / 1e-4 / 1e-6 from one run each."""

QUICK = StudyConfig(
    name="quick",
    scenes=("beam_sag",),
    models=("ms_linear", "fem_linear", "fem_neohookean"),
    plan=(("tiny", "static_newton_direct", (1e-6,)), ("tiny", "explicit_symplectic", DYN_TOLS)),
    ref={"beam_sag": "base"},
)

TINY = StudyConfig(
    name="tiny",
    scenes=("beam_sag",),
    models=("fem_neohookean",),
    plan=(((4, 1, 1), "explicit_symplectic", DYN_TOLS), ((8, 2, 2), "explicit_symplectic", DYN_TOLS)),
    ref={"beam_sag": (16, 4, 4)},
    n_inc={"beam_sag": 2},
    ref_solver="explicit_symplectic",
    ref_tol=1e-7,
)
"""The test configuration (cheap compiles): the reference law on nested beams 4×1×1 and 8×2×2
against 16×4×4, everything by damped explicit runs to the steady state (reference: 1e-9)."""


def lem_available() -> tuple[bool, str]:
    """Whether :mod:`tissuejax.lem` is importable with the contract's entry points."""
    try:
        from .. import lem  # noqa: F401
    except Exception as err:  # noqa: BLE001
        return False, f"tissuejax.lem is not importable ({type(err).__name__}: {err})"
    missing = [n for n in ("build", "make_params", "solve") if not hasattr(lem, n)]
    if missing:
        return False, f"tissuejax.lem lacks {missing}"
    return True, ""


def sneddon_sphere_force(E: float, nu: float, R: float, d: float) -> float:
    """Exact frictionless rigid sphere on an elastic half-space (VALIDATION §1.1, Sneddon):
    d = (a/2) ln((R+a)/(R−a)), F = (E*/2)[(a²+R²) ln((R+a)/(R−a)) − 2aR] [N]."""
    from scipy.optimize import brentq

    Es = E / (1 - nu**2)
    a = brentq(lambda a: 0.5 * a * np.log((R + a) / (R - a)) - d, 1e-12 * R, R * (1 - 1e-12))
    L = np.log((R + a) / (R - a))
    return float(0.5 * Es * ((a * a + R * R) * L - 2 * a * R))


def _atomic_save_npz(path: Path, **arrays) -> None:
    from ..atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def reference(scene: str, res: Any, cache_dir: Path | None, n_inc: int, log: Callable = print, solver: str = "static_newton_direct", tol: float = 1e-8) -> dict:
    """The converged reference of ``scene`` (module docstring), cached as
    ``reference_<scene>_<res>.npz`` in ``cache_dir``.  Returns a dict with the problem, x,
    the observable and the solve statistics."""
    try:
        return _reference(scene, res, cache_dir, n_inc, log, solver, tol, "fem_neohookean")
    except RuntimeError as err:
        # the classic law raises at J <= 0 — also at a line-search trial point, which aborts the
        # solve; the log-free stable neo-Hookean (same small-strain limit) is then the reference
        log(f"reference {scene}: classic neo-Hookean failed ({str(err)[:200]}); using the stable neo-Hookean")
        out = _reference(scene, res, cache_dir, n_inc, log, solver, tol, "fem_stable_neohookean")
        out["fallback"] = str(err)[:300]
        return out


def _reference(scene, res, cache_dir, n_inc, log, solver, tol, law) -> dict:
    prob = problems.make_problem(scene, law, res)
    tag = "" if law == "fem_neohookean" else f"_{law}"
    path = None if cache_dir is None else Path(cache_dir) / f"reference_{scene}_{prob.res}_{solver}{tag}.npz"
    if path is not None and path.is_file():
        z = np.load(path)
        if z["x"].shape == (prob.n_nodes, 3):
            log(f"reference {scene} {prob.res}: cached {path}")
            return {"problem": prob, "x": z["x"], "obs": float(z["obs"]), "wall_s": float(z["wall_s"]), "iterations": int(z["iterations"]), "cached": True, "law": law}
    opts_tol = tol
    t0 = time.perf_counter()
    (r,) = runners.run(prob, solver, (opts_tol,), n_inc=n_inc, max_time=20.0)
    if not r.converged and not r.extra.get("rel_residual", 1.0) <= 1e-7:
        raise RuntimeError(f"the reference solve of {scene} at {prob.res} did not converge: {r.status} {r.message}")
    obs = problems.observable(prob, r.x)
    log(
        f"reference {scene} {prob.res}: {prob.n_nodes} nodes, observable {obs:.6g}, {r.iterations} Newton iterations, wall {r.wall_s:.2f} s (+{r.compile_s:.1f} s compile), total {time.perf_counter() - t0:.1f} s"
    )
    if path is not None:
        _atomic_save_npz(path, x=r.x, obs=obs, wall_s=r.wall_s, iterations=r.iterations)
    return {"problem": prob, "x": r.x, "obs": obs, "wall_s": r.wall_s, "iterations": r.iterations, "cached": False, "law": law}


def closed_form_note(scene: str, ref_obs: float) -> dict:
    """The closed-form check of a scene's reference (module docstring)."""
    if scene == "beam_sag":
        return {
            "closed_form": "BENCHMARKS S1 r2 NH tip (jax-fem)",
            "value": BENCH_S1_TIP,
            "ref_rel_dev": abs(ref_obs - BENCH_S1_TIP) / abs(BENCH_S1_TIP),
            "note": "not a continuum closed form: EB theory (0.0736 m) is far outside small strain",
        }
    if scene == "slab_sphere":
        lo = sneddon_sphere_force(10e3, 0.45, 0.005, problems.SLAB_DEPTH)
        hi = sneddon_sphere_force(100e3, 0.45, 0.005, problems.SLAB_DEPTH)
        return {
            "closed_form": "Sneddon sphere on a half-space, E = 10 kPa / 100 kPa",
            "value": [lo, hi],
            "inside": bool(lo <= ref_obs <= hi),
            "note": "Hertz does not apply: layered slab (2 mm skin 10x stiffer), d/R = 0.4, finite thickness; only a bracket",
        }
    return {"closed_form": None, "note": "no closed form (curved finite body, capsule probe, rigid core)"}


def _row(prob, solver, res_label, r: runners.RunResult, ref: dict, omega1) -> dict:
    row = {
        "scene": prob.scene,
        "model": prob.model,
        "solver": solver,
        "res": res_label,
        "n_nodes": prob.n_nodes,
        "tol": r.extra.get("tol", None),
        "status": r.status,
        "converged": r.converged,
        "wall_s": r.wall_s,
        "compile_s": r.compile_s,
        "iterations": r.iterations,
        "inner": r.inner,
        "steps": r.steps,
        "dt": r.extra.get("dt"),
        "alpha": r.extra.get("alpha"),
        "message": r.message,
        "obs": np.nan,
        "obs_ref": ref["obs"],
        "err_obs": np.nan,
        "err_l2": np.nan,
        "err_max": np.nan,
    }
    if r.x is not None and np.all(np.isfinite(r.x)):
        X = np.asarray(prob.built.x_rest)
        rp = ref["problem"]
        Xr = np.asarray(rp.built.x_rest)
        u_ref = metrics.interpolate_p1(Xr, rp.mesh.tets, ref["x"] - Xr, X)
        l2, mx = metrics.relative_errors(r.x - X, u_ref, prob.volume)
        obs = problems.observable(prob, r.x)
        row.update(obs=obs, err_obs=abs(obs - ref["obs"]) / abs(ref["obs"]), err_l2=l2, err_max=mx)
    return row


LEM_SCENES = ("slab_sphere", "beam_sag")
"""Scenes the LEM can express: the slab (anchored on its bottom, support −z) and the beam
(anchored at the clamp, support −x).  The thigh's support is the inner bone cylinder, which the
LEM's signed-axis support cannot express: no LEM rows there."""


def lem_row(scene: str, res: str, ref: dict) -> dict:
    """One LEM row (SPEC §4): the long elements of the scene's mesh surface at the mesh's cell
    spacing, anchored on the supported side, E per element midpoint (the layer moduli), gravity as
    in the scene (none on the slab); static solve with the factor reused (wall = one solve after
    compile; compile_s = build + factorize + first solve).  Errors: the observable; displacement
    norms over the LEM surface vertices, unweighted."""
    import jax

    from .. import lem

    prob = problems.make_problem(scene, "fem_linear", res)
    row = {
        "scene": scene,
        "model": "lem",
        "solver": "lem_static_schur",
        "res": prob.res,
        "n_nodes": 0,
        "tol": None,
        "status": "error",
        "converged": False,
        "wall_s": np.nan,
        "compile_s": np.nan,
        "iterations": 0,
        "inner": 0,
        "steps": 1,
        "dt": None,
        "alpha": None,
        "message": "",
        "obs": np.nan,
        "obs_ref": ref["obs"],
        "err_obs": np.nan,
        "err_l2": np.nan,
        "err_max": np.nan,
    }
    try:
        t0 = time.perf_counter()
        if scene == "slab_sphere":
            sp = 0.03 / (problems.RESOLUTIONS[scene][res] if isinstance(res, str) else res)[0]
            body = lem.build(prob.mesh, sp, mode="anchored", support="-z", E=lambda p: np.where(p[:, 2] > 0.018, 100e3, 10e3), density=1050.0)
            tool, g = prob.final_params()["sphere"]["tool"], (0.0, 0.0, 0.0)
        else:
            sp = 0.10 / (problems.RESOLUTIONS[scene][res] if isinstance(res, str) else res)[0]
            body = lem.build(prob.mesh, sp, mode="anchored", support="-x", E=50e3, density=1000.0)
            tool, g = None, (0.0, 0.0, -9.81)
        params = lem.make_params(body)
        fac = lem.factorize(body, params)
        sol = jax.block_until_ready(lem.solve(body, params, tool, factor=fac, gravity=g))
        t1 = time.perf_counter()
        sol = jax.block_until_ready(lem.solve(body, params, tool, factor=fac, gravity=g))
        t2 = time.perf_counter()
        S = lem.surface(body)
        Xs = np.asarray(S.nodes)
        u = np.asarray(sol.surface_displacement)
        rp = ref["problem"]
        Xr = np.asarray(rp.built.x_rest)
        u_ref = metrics.interpolate_p1(Xr, rp.mesh.tets, ref["x"] - Xr, Xs)
        l2, mx = metrics.relative_errors(u, u_ref, np.ones(Xs.shape[0]))
        if tool is None:
            tip = np.isclose(Xs[:, 0], Xs[:, 0].max())
            obs = float(np.mean(u[tip, 2]))
        else:
            obs = float(-np.dot(np.asarray(sol.tool_force), prob.tool.direction))
        row.update(
            n_nodes=int(Xs.shape[0]),
            status="converged",
            converged=True,
            wall_s=t2 - t1,
            compile_s=t1 - t0,
            obs=obs,
            err_obs=abs(obs - ref["obs"]) / abs(ref["obs"]),
            err_l2=l2,
            err_max=mx,
            message=f"{int(np.asarray(body.area).shape[0])} long elements, spacing {sp * 1e3:.2f} mm, {int(np.sum(np.asarray(sol.contact)))} in contact",
        )
    except Exception as err:  # noqa: BLE001
        row["message"] = f"{type(err).__name__}: {str(err).splitlines()[0][:240] if str(err) else ''}"
    return row


def _write_partial(rows, refs, config, out, t_start) -> None:
    from . import report

    meta = {
        "config": config.name,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax_version": __import__("jax").__version__,
        "total_s": time.perf_counter() - t_start,
        "lem": dict(zip(("available", "note"), lem_available())),
        "references": refs,
        "load_note": "2-core machine shared with other jobs during the run: wall times are pessimistic and noisy",
        "partial": True,
    }
    report.write_error_runtime(rows, meta, out)


def run_study(config: StudyConfig, out_dir: str | os.PathLike = "tissuejax-studies", *, log: Callable = print, with_lem: bool = True) -> dict:
    """Run ``config``; write the tables, plot, summary and JSON lines into ``out_dir`` (see
    :func:`tissuejax.studies.report.write_error_runtime`).  Returns {"rows", "refs", "paths"}."""
    require_x64("the error-against-run-time study")
    from . import report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    refs: dict = {}
    t_start = time.perf_counter()
    for scene in config.scenes:
        ref = reference(scene, config.ref[scene], out, config.n_inc[scene], log, config.ref_solver, config.ref_tol)
        refs[scene] = {
            "res": ref["problem"].res,
            "n_nodes": ref["problem"].n_nodes,
            "obs": ref["obs"],
            "wall_s": ref["wall_s"],
            "law": ref["law"],
            "fallback": ref.get("fallback"),
            "iterations": ref["iterations"],
            **closed_form_note(scene, ref["obs"]),
        }
        for model in config.models:
            by_res: dict = {}
            plan = config.plan[scene] if isinstance(config.plan, dict) else config.plan
            for entry in plan:
                res, solver, tols = entry[:3]
                if len(entry) > 3 and model not in entry[3]:
                    continue
                if res not in by_res:
                    by_res[res] = problems.make_problem(scene, model, res)
                prob = by_res[res]
                omega1 = None
                if runners.SOLVERS[solver].kind != "static":
                    omega1 = by_res.get((res, "omega1"))
                    if omega1 is None:
                        omega1 = runners.lowest_frequency(prob)
                        by_res[(res, "omega1")] = omega1
                t0 = time.perf_counter()
                results = runners.run(prob, solver, tols, n_inc=config.n_inc[scene], omega1=omega1, max_time=config.max_time)
                for r in results:
                    row = _row(prob, solver, prob.res, r, ref, omega1)
                    rows.append(row)
                    log(json.dumps({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in row.items() if k != "message"} | {"message": row["message"][:120]}))
                log(f"  [{time.perf_counter() - t_start:7.1f} s] {scene} {model} {prob.res} {solver}: {time.perf_counter() - t0:.1f} s")
            _write_partial(rows, refs, config, out, t_start)  # an interrupted study keeps its finished models
        if with_lem and lem_available()[0] and scene in LEM_SCENES:
            for res in dict.fromkeys(p[0] for p in (config.plan[scene] if isinstance(config.plan, dict) else config.plan)):
                row = lem_row(scene, res, ref)
                rows.append(row)
                log(json.dumps({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in row.items()}, default=str))
            _write_partial(rows, refs, config, out, t_start)
    lem_ok, lem_msg = lem_available() if with_lem else (False, "LEM rows not requested")
    meta = {
        "config": config.name,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax_version": __import__("jax").__version__,
        "total_s": time.perf_counter() - t_start,
        "lem": {"available": lem_ok, "note": lem_msg},
        "references": refs,
        "load_note": "2-core machine shared with other jobs during the run: wall times are pessimistic and noisy",
    }
    paths = report.write_error_runtime(rows, meta, out)
    return {"rows": rows, "refs": refs, "meta": meta, "paths": paths}


def check_invariants(rows, refs: dict, *, consistency: float = 2e-3) -> list[str]:
    """The invariants a finished study must satisfy; returns the list of violations (empty = ok).

    1. Per scene and error norm, the Pareto front is monotone (time up, error strictly down) and
       no run dominates a front point.
    2. Solver consistency: every converged run with tol ≤ 1e-6 reaches the observable of the
       direct-solver run of the same scene/model/mesh within ``consistency`` (relative): all
       solvers approximate the same discrete equilibrium.
    3. Refinement: for the reference law on the nested beam meshes, the static direct error
       decreases from the coarser to the finer study mesh.
    4. Closed forms: the beam reference within 0.5 % of BENCHMARKS S1 (−0.0514 m) when it is
       the r2 mesh; the slab reference force inside the Sneddon bracket of its two layer moduli.
    """
    from . import report

    bad = []
    for sc in dict.fromkeys(r["scene"] for r in rows):
        sr = [r for r in rows if r["scene"] == sc]
        for key in ("err_obs", "err_l2"):
            ok = [r for r in sr if r.get("converged") and np.isfinite(r[key]) and np.isfinite(r["wall_s"])]
            front = metrics.pareto_front([r["wall_s"] for r in ok], [r[key] for r in ok])
            if not metrics.is_monotone_front([r["wall_s"] for r in ok], [r[key] for r in ok], front):
                bad.append(f"{sc}: the {key} Pareto front is not monotone")
            if [id(r) for r in report.pareto_rows(sr, key)] != [id(ok[i]) for i in front]:
                bad.append(f"{sc}: report.pareto_rows disagrees with metrics.pareto_front for {key}")
        direct = {(r["model"], r["res"]): r for r in sr if r["solver"] == "static_newton_direct" and r.get("converged")}
        for r in sr:
            d = direct.get((r["model"], r["res"]))
            if d is None or not r.get("converged") or r["tol"] is None or r["tol"] > 1e-6:
                continue
            dev = abs(r["obs"] - d["obs"]) / abs(d["obs"])
            if dev > consistency:
                bad.append(f"{sc} {r['model']} {r['res']} {r['solver']} tol {r['tol']:.0e}: observable {r['obs']:.6g} differs from the direct solve {d['obs']:.6g} by {dev:.2e}")
        if sc == "beam_sag":
            e = {r["res"]: r["err_obs"] for r in sr if r["model"] == "fem_neohookean" and r["solver"] == "static_newton_direct" and r.get("converged")}
            if "coarse" in e and "base" in e and not e["base"] < e["coarse"]:
                bad.append(f"beam_sag: the reference-law error does not decrease with refinement ({e['coarse']:.3g} -> {e['base']:.3g})")
    for sc, ref in refs.items():
        if sc == "beam_sag" and ref.get("res") == "ref" and ref["ref_rel_dev"] > 5e-3:
            bad.append(f"beam_sag: the r2 reference tip {ref['obs']:.5g} m is {100 * ref['ref_rel_dev']:.2f} % from BENCHMARKS S1 -0.0514 m")
        if sc == "slab_sphere" and not ref.get("inside", True):
            bad.append(f"slab_sphere: the reference force {ref['obs']:.4g} N is outside the Sneddon bracket {ref['value']}")
    return bad
