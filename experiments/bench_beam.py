"""Beam benchmarks S1 (static sag), S2 (implicit dynamics) and S3 (scaling) of
../shared/BENCHMARKS.md.  Prints one JSON object per measurement.

    python experiments/bench_beam.py                       # S1 + S2 at base and r2
    python experiments/bench_beam.py --res base r2 r4 --scene S1
    python experiments/bench_beam.py --scene S2 --dt 0.016667 0.05
    # the figures quoted in the issue notes:
    python experiments/bench_beam.py --res r2 --scene S1 --law neohookean stable_neohookean --precond lu --lin-rtol 1e-3 [--pin-core 0]
    python experiments/bench_beam.py --res r2 --scene S2 --precond lu --lin-rtol 1e-1 --rtol 1e-2 [--pin-core 0]

compile_s: the first call (tracing + XLA compilation + one run); wall_s: the median of --repeat
(default 3) steady-state calls of the same compiled functions (wall_min_s / wall_max_s: range).  S2 wall_s is for the whole simulated second (per simulated
second).  S3: run several --res and fit cost ∝ nodes^p (printed as a "S3" record).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import tissuejax as tj
from tissuejax import terms
from tissuejax.models import fem
from tissuejax.linalg import linear
from tissuejax.solvers import dynamic, static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

tj.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)

REF = {"S1": {"base": -0.0413, "r2": -0.0514}, "S2": {"base": -0.0405, "r2": -0.0520}}


def build(res: str, law: str):
    mesh = tj.mesh.beam(res)
    body = fem.make_body(mesh, law)
    p = fem.make_params(mesh, E=50e3, nu=0.45, rho=1000.0)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    fixed = np.zeros(mesh.n_nodes, bool)
    fixed[mesh.node_sets["clamp"]] = True
    system = S.make_system([terms.fem_term("beam", body), terms.gravity_term("gravity", m)], m, fixed)
    params = {"beam": p, "gravity": {"g": jnp.array([0.0, 0.0, -9.81])}}
    return mesh, system, params


def tip(mesh, x):
    t = mesh.node_sets["tip"]
    return float(jnp.mean(x[t, 2] - jnp.asarray(mesh.nodes)[t, 2]))


def base_record(**kw):
    rec = {
        "jax_version": jax.__version__,
        "cpu_count": os.cpu_count(),
        "cpus_used": len(os.sched_getaffinity(0)),
        "machine": platform.machine(),
        "platform": platform.platform(),
        "backend": jax.default_backend(),
    }
    rec["loadavg_1min"] = round(os.getloadavg()[0], 2)
    rec["host_factor"] = "superlu" if linear.BAND_MAX_FLOPS <= 0 else f"banded_cholesky_if_n_b2<={linear.BAND_MAX_FLOPS:g}"
    rec.update(kw)
    return rec


def _walls(walls: list[float]) -> dict:
    """wall_s: the median of the steady-state runs; wall_min_s / wall_max_s: their range."""
    return {"wall_s": round(float(np.median(walls)), 4), "wall_min_s": round(min(walls), 4), "wall_max_s": round(max(walls), 4), "repeats": len(walls)}


def options_from(args) -> NewtonOptions:
    return NewtonOptions(
        method=args.method,
        linear=args.linear,
        precond=args.precond,
        operator=args.operator,
        rtol=args.rtol,
        atol=0.0,
        lin_rtol=args.lin_rtol,
        forcing=args.forcing,
        max_iter=args.max_iter,
        lin_maxiter=args.lin_maxiter,
        lu_refresh_iters=args.lu_refresh,
        lu_corotate=not args.no_corotate,
    )


def s1(res: str, law: str, args) -> dict:
    mesh, system, params = build(res, law)
    x0 = jnp.asarray(mesh.nodes)
    opts = options_from(args)
    t0 = time.perf_counter()
    out = static.solve_static(system, params, x0, options=opts, load_steps=args.load_steps)
    out.x.block_until_ready()
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out = static.solve_static(system, params, x0, options=opts, load_steps=args.load_steps)
        out.x.block_until_ready()
        walls.append(time.perf_counter() - t0)
    d = tip(mesh, out.x)
    ref = REF["S1"].get(res)
    return base_record(
        scene="S1",
        res=res,
        nodes=mesh.n_nodes,
        tets=mesh.n_tets,
        model=f"fem/{law}",
        solver=opts.flat() | {"load_steps": args.load_steps},
        compile_s=round(compile_s, 4),
        **_walls(walls),
        tip_deflection_m=d,
        reference_m=ref,
        rel_error=None if ref is None else abs(d - ref) / abs(ref),
        newton_iterations=out.newton_iterations,
        inner_iterations=out.inner_iterations,
    )


def s2(res: str, law: str, dt: float, args) -> dict:
    mesh, system, params = build(res, law)
    x0 = jnp.asarray(mesh.nodes)
    iopts = dynamic.ImplicitOptions(alpha=6.0, baraff_witkin=args.bw, newton=dataclasses.replace(options_from(args), max_iter=args.max_iter))
    step = jax.jit(lambda s, h, f: dynamic.implicit_step(iopts, system, params, s, h, factor=f))
    n = int(round(1.0 / dt))

    def run():
        s = dynamic.initial_state(x0)
        its, inner, ok = 0, 0, True
        f = jnp.asarray(-1, jnp.int32)
        for _ in range(n):
            s, info = step(s, dt, f)
            f = info.factor
            its += int(info.iterations)
            inner += int(np.sum(np.asarray(info.inner_iterations)))
            ok &= bool(info.converged) or args.bw
        s.x.block_until_ready()
        return s, its, inner, ok

    t0 = time.perf_counter()
    jax.block_until_ready(step(dynamic.initial_state(x0), dt, jnp.asarray(-1, jnp.int32)))
    compile_s = time.perf_counter() - t0
    walls = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        s, its, inner, ok = run()
        walls.append(time.perf_counter() - t0)
    wall = float(np.median(walls))
    d = tip(mesh, s.x)
    ref = REF["S2"].get(res)
    return base_record(
        scene="S2",
        res=res,
        nodes=mesh.n_nodes,
        tets=mesh.n_tets,
        model=f"fem/{law}",
        dt=dt,
        steps=n,
        solver={"implicit_euler": "baraff_witkin" if args.bw else "newton"} | iopts.newton_options.flat() | {"alpha": 6.0},
        compile_s=round(compile_s, 4),
        **_walls(walls),
        wall_per_sim_s=round(wall / (n * dt), 4),
        tip_deflection_m=d,
        reference_m=ref,
        rel_error=None if ref is None else abs(d - ref) / abs(ref),
        newton_iterations=its,
        inner_iterations=inner,
        all_converged=ok,
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", nargs="+", default=["base", "r2"])
    ap.add_argument("--scene", nargs="+", default=["S1", "S2"], choices=["S1", "S2"])
    ap.add_argument("--law", nargs="+", default=["stable_neohookean", "neohookean"])
    ap.add_argument("--dt", nargs="+", type=float, default=[1.0 / 60.0, 1.0 / 20.0])
    ap.add_argument("--method", default="newton")
    ap.add_argument("--linear", default="cg")
    ap.add_argument("--precond", default="block_jacobi")
    ap.add_argument(
        "--operator",
        default="assembled",
        choices=["assembled", "matrix_free"],
        help="CG operator: assembled tangent blocks, or Hessian-vector products (with --precond lu the tangent is assembled only when the lagged factor is refreshed)",
    )
    ap.add_argument("--rtol", type=float, default=1e-6)
    ap.add_argument("--lin-rtol", type=float, default=1e-3)
    ap.add_argument("--forcing", action="store_true")
    ap.add_argument("--lu-refresh", type=int, default=20, help="refactor the lagged LU when the last CG solve took more iterations than this")
    ap.add_argument("--no-corotate", action="store_true", help="apply the lagged LU without the node rotations (plain lagged factor)")
    ap.add_argument("--max-iter", type=int, default=30)
    ap.add_argument("--lin-maxiter", type=int, default=2000)
    ap.add_argument("--load-steps", type=int, default=1)
    ap.add_argument("--bw", action="store_true", help="S2 with the one-iteration Baraff-Witkin step")
    ap.add_argument("--no-band", action="store_true", help="host factors by SuperLU only (no banded Cholesky), for comparison")
    ap.add_argument("--repeat", type=int, default=3, help="steady-state runs after the compiling one (wall_s is their median)")
    ap.add_argument("--pin-core", type=int, default=None, help="run on this CPU core only (XLA's 2-thread CPU execution is slower here)")
    args = ap.parse_args(argv)
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    if args.no_band:
        linear.BAND_MAX_FLOPS = 0.0
    costs = {}
    for res in args.res:
        for law in args.law:
            if "S1" in args.scene:
                r = s1(res, law, args)
                print(json.dumps(r), flush=True)
                costs.setdefault(("S1", law), []).append((r["nodes"], r["wall_s"]))
            if "S2" in args.scene and law == "stable_neohookean":
                for dt in args.dt:
                    r = s2(res, law, dt, args)
                    print(json.dumps(r), flush=True)
                    if abs(dt - 1 / 60) < 1e-6:
                        costs.setdefault(("S2", law), []).append((r["nodes"], r["wall_s"]))
    for (scene, law), pts in costs.items():
        if len(pts) >= 2:
            n, t = np.log(np.array(pts)).T
            p = float(np.polyfit(n, t, 1)[0])
            print(json.dumps(base_record(scene="S3", of=scene, model=f"fem/{law}", nodes=[int(np.exp(v)) for v in n], wall_s=[float(np.exp(v)) for v in t], cost_exponent=round(p, 3))), flush=True)


if __name__ == "__main__":
    main()
