"""LEM speed (issue 4): a liver-sized closed surface (deformed ellipsoid, 10 cm) at three grid
spacings, and the FEM static solve of the same object, as JSON lines.

Per spacing: element count, build time (host ray casting), factorisation time (compile separate
from steady state), first solve (compile) and steady solve, and the update time for a new tool
position with the factor reused — the full solution (elongations, pressure, rendered surface,
contact forces) and the haptic output alone (tool force; jit drops the surface map).  FEM: a
linear tetrahedral mesh of the same deformed ellipsoid (a mapped cube, similar surface node
count), bottom fixed, the same sphere pushed to the same depth (the covered surface nodes
moved onto the sphere, frictionless), Newton + direct LU: first solve (compile) and a steady
solve for a new tool position from the previous equilibrium.

    python experiments/bench_lem.py [--spacings 0.005 0.0035 0.0025] [--fem-n 20] [--updates 200] [--no-fem]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import tissuejax  # noqa: F401  (x64)
from tissuejax import lem, terms, tools
from tissuejax.models import fem
from tissuejax.solvers import static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

R_TOOL, DEPTH, X_TOOL = 0.01, 0.005, -0.02


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "x64": bool(jax.config.jax_enable_x64),
        "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kw))
    return out, time.perf_counter() - t0


def top_z(X: np.ndarray, x: float) -> float:
    sel = np.abs(X[:, 0] - x) < 0.003
    sel &= np.abs(X[:, 1]) < 0.003
    return float(X[sel, 2].max())


def bench_lem(surf, spacing: float, n_updates: int) -> dict:
    t0 = time.perf_counter()
    body = lem.build(surf, spacing)
    t_build = time.perf_counter() - t0
    params = lem.make_params(body)
    factor, t_fac_first = timed(lem.factorize, body, params)
    factor, t_fac = timed(lem.factorize, body, params)
    z0 = top_z(np.asarray(body.surface_nodes), X_TOOL) + R_TOOL - DEPTH
    centre = lambda k: jnp.asarray([X_TOOL + 0.002 * np.sin(0.1 * k), 0.001 * np.cos(0.1 * k), z0 - 0.001 * np.sin(0.05 * k)])  # noqa: E731

    def full(c, f):
        return lem.solve(body, params, tools.Sphere(c, jnp.asarray(R_TOOL)), factor=f, max_contacts=64)

    @jax.jit
    def haptic(c, f):
        return lem.solve(body, params, tools.Sphere(c, jnp.asarray(R_TOOL)), factor=f, max_contacts=64).tool_force

    sol, t_first = timed(full, centre(0), factor)
    _, t_hfirst = timed(haptic, centre(0), factor)
    tu, th = [], []
    for k in range(1, n_updates + 1):
        c = centre(k)
        jax.block_until_ready(c)
        _, dt = timed(full, c, factor)
        tu.append(dt)
        _, dt = timed(haptic, c, factor)
        th.append(dt)
    # a fresh solve (factor recomputed) for comparison
    _, t_fresh = timed(lambda c: lem.solve(body, params, tools.Sphere(c, jnp.asarray(R_TOOL))), centre(0))
    _, t_fresh = timed(lambda c: lem.solve(body, params, tools.Sphere(c, jnp.asarray(R_TOOL))), centre(0))
    return {
        "bench": "lem",
        "spacing_m": spacing,
        "elements": body.n,
        "tension_springs": body.n_pairs,
        "blocks": body.n_groups,
        "largest_block": body.nmax,
        "surface_vertices": int(body.surface_nodes.shape[0]),
        "build_s": round(t_build, 4),
        "factorize_first_s": round(t_fac_first, 3),
        "factorize_s": round(t_fac, 4),
        "first_solve_s": round(t_first, 3),
        "first_haptic_s": round(t_hfirst, 3),
        "update_full_median_ms": round(1e3 * float(np.median(tu)), 4),
        "update_full_p90_ms": round(1e3 * float(np.percentile(tu, 90)), 4),
        "update_force_median_ms": round(1e3 * float(np.median(th)), 4),
        "update_force_p90_ms": round(1e3 * float(np.percentile(th, 90)), 4),
        "fresh_solve_with_factorisation_s": round(t_fresh, 4),
        "tool_force_N": np.asarray(sol.tool_force).round(5).tolist(),
        "contacts": int(sol.n_contacts),
        "updates": n_updates,
        **machine(),
    }


def bench_fem(n: int) -> dict:
    """Linear FEM of the same object and indentation: surface nodes the sphere covers are moved
    to its surface along z (frictionless imposed displacement, the FEM analogue of the LEM
    contact), bottom fixed; one Newton step (linear law) with a direct LU.  An update for a new
    tool position rebuilds the Dirichlet set and solves again (compiled solve reused)."""
    mesh = lem.liver_tets(n)
    X = mesh.nodes
    body = fem.make_body(mesh, "linear")
    prm = fem.make_params(mesh, 5e3, 0.45, 1050.0)
    sn = mesh.surface_nodes()
    z0 = top_z(X, X_TOOL) + R_TOOL - DEPTH
    opts = NewtonOptions(linear="direct", rtol=1e-8, max_iter=5)

    def setup(c):
        fixed = np.zeros((mesh.n_nodes, 3), bool)
        fixed[mesh.node_sets["bottom"]] = True
        r2 = (X[sn, 0] - c[0]) ** 2 + (X[sn, 1] - c[1]) ** 2
        zs = c[2] - np.sqrt(np.maximum(R_TOOL**2 - r2, 0.0))
        under = sn[(r2 < R_TOOL**2) & (X[sn, 2] > zs)]
        fixed[under, 2] = True
        xf = X.copy()
        xf[under, 2] = c[2] - np.sqrt(R_TOOL**2 - r2[np.isin(sn, under)])
        system = S.make_system([terms.fem_term("liver", body)], np.ones(mesh.n_nodes), fixed)
        return system, jnp.asarray(xf), under

    def run(c, x_start):
        system, xf, under = setup(c)
        out = static.solve_static(system, {"liver": prm}, x_start, xf, options=opts, load_steps=1)
        g = np.asarray(S.gradient(system, {"liver": prm}, out.x))
        return out, -float(g[under, 2].sum()), int(under.size)

    c1 = [X_TOOL, 0.0, z0]
    t0 = time.perf_counter()
    out, F1, nc = run(c1, jnp.asarray(X))
    t_first = time.perf_counter() - t0
    c2 = [X_TOOL + 0.001, 0.0005, z0 - 0.0005]
    t0 = time.perf_counter()
    out2, F2, _ = run(c2, out.x)
    t_upd = time.perf_counter() - t0
    return {
        "bench": "fem_static",
        "n": n,
        "nodes": mesh.n_nodes,
        "tets": mesh.n_tets,
        "surface_nodes": int(sn.size),
        "dofs": 3 * mesh.n_nodes,
        "law": "linear",
        "solver": "Newton + direct LU, imposed contact displacement",
        "first_solve_s": round(t_first, 3),
        "update_solve_s": round(t_upd, 3),
        "newton_iterations_first": int(out.newton_iterations),
        "newton_iterations_update": int(out2.newton_iterations),
        "tool_force_N": round(F1, 5),
        "contact_nodes": nc,
        **machine(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacings", type=float, nargs="+", default=[0.005, 0.0035, 0.0025])
    ap.add_argument("--subdivisions", type=int, default=4)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--fem-n", type=int, nargs="*", default=[20])
    ap.add_argument("--no-fem", action="store_true")
    a = ap.parse_args()
    surf = lem.liver_surface(a.subdivisions)
    for s in a.spacings:
        print(json.dumps(bench_lem(surf, s, a.updates)), flush=True)
    if not a.no_fem:
        for n in a.fem_n:
            print(json.dumps(bench_fem(n)), flush=True)


if __name__ == "__main__":
    main()
