"""Benchmark: the collision broad phase (tissuejax.collision.bvh) against brute force and ipctk.

Usage: python experiments/bench_collision.py [--sizes 9,29,91] [--scene box|spheres]
       [--repeats 20] [--dtype float64] [--leaf 4] [--frac 0.1] [--no-stack] [--no-ipctk]

Scenes: ``box`` — the surface of a unit box of n×n×n cells (12 n² triangles: n = 9, 29, 91 give
972, 10,092 and 99,372), vertices jittered by 1 % of a cell; ``spheres`` — two icospheres of
radius 5 cm (subdivision n, 2·20·4ⁿ triangles), a gap of d/2 between them.  Point–triangle
queries from every surface vertex against every triangle (self contact included, incident
pairs excluded), d = ``--frac`` × the mean edge length; also the edge–edge self query.

Prints one JSON object per size: machine (platform.node()), processor, cpu_count, loadavg_1min,
jax_version, dtype, triangles, vertices, edges, d_m, build_s (host tree builds), compile_s (the
jitted refit + query, first call), refit_ms (both trees), query_ms (point–triangle query on
refitted trees, buffers fitted to the counts), step_ms (refit + query in one jit: what a time
step pays), candidates, capacity / frontier used, ee_query_ms + ee_candidates (edge–edge),
stack_query_ms (the per-query stack traversal, ``query_points_stack``, same pairs),
brute_ms (a jitted all-pairs box test counting the same pairs, null with the reason when the
Q × T table would exceed 1e8 entries), ipctk_ms (``ipctk.LBVH`` build with boxes inflated by
d/2 + ``detect_face_vertex_candidates``: its broad phase for the same pairs; ipctk rebuilds its
tree every call, so this is its refit + query), ipctk_candidates (equal to ours: the same box
test), ipctk_all_ms (``ipctk.Candidates.build``: every candidate kind), and the ratios
brute_over_step, ipctk_over_step, stack_over_query.  A last object gives the cost exponents
between consecutive sizes (n log n is ≈ 1.1 per decade-step at these sizes).

Times are medians over ``--repeats`` calls with ``block_until_ready`` (``time.perf_counter``);
compile time separate.  Targets (issue 24; reported, not asserted): refit + query ≤ 1 ms at 10k
triangles, ≤ 10 ms at 100k, cost growing no faster than n log n.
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

import tissuejax as tj
from tissuejax.collision import bvh

tj.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)

BRUTE_MAX = 10**8


def _median_ms(f, *args, repeats: int) -> float:
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def _scene(kind: str, n: int, rng) -> tuple[np.ndarray, np.ndarray, float]:
    """(vertices (N,3) [m], triangles (F,3), mean edge length [m])."""
    if kind == "box":
        s = tj.mesh.box(n, n, n).surface_mesh()
        x = s.nodes + 0.01 * rng.standard_normal(s.nodes.shape) / n
        tris = s.triangles
    else:
        from tissuejax.lem.geometry import ellipsoid_surface

        r = 0.05
        a = ellipsoid_surface((r, r, r), subdivisions=n)
        e = tj.mesh.core.unique_edges(a.triangles)
        h = float(np.mean(np.linalg.norm(a.nodes[e[:, 0]] - a.nodes[e[:, 1]], axis=1)))
        b = ellipsoid_surface((r, r, r), center=(2 * r + 0.05 * h, 0.0, 0.0), subdivisions=n)
        x, tris, _ = bvh.stack_meshes([(a.nodes, a.triangles), (b.nodes, b.triangles)])
    e = tj.mesh.core.unique_edges(tris)
    return x, tris, float(np.mean(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)))


def _brute(pt: bvh.BVH, tt: bvh.BVH, d):
    """Count of point–triangle pairs passing the box test, all pairs at once (jitted)."""

    def f(x):
        p = x[pt.primitives[:, 0]]
        v = x[tt.primitives]
        lo, hi = v.min(axis=1), v.max(axis=1)
        near = jnp.all((p[:, None, :] - d <= hi[None]) & (lo[None] - d <= p[:, None, :]), axis=-1)
        near &= jnp.all(pt.primitives[:, :1, None] != tt.primitives[None, :, :], axis=-1)
        return jnp.sum(near)

    return jax.jit(f)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="box", choices=["box", "spheres"])
    ap.add_argument("--sizes", default=None, help="box: cells per side (9,29,91); spheres: subdivisions (3,4,6)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--leaf", type=int, default=4)
    ap.add_argument("--frac", type=float, default=0.1, help="d as a fraction of the mean edge length")
    ap.add_argument("--no-stack", action="store_true")
    ap.add_argument("--no-ipctk", action="store_true")
    args = ap.parse_args()
    sizes = [int(s) for s in (args.sizes or ("9,29,91" if args.scene == "box" else "3,4,6")).split(",")]
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    ipctk = None
    if not args.no_ipctk:
        try:
            import ipctk
        except ImportError:
            ipctk = None
    base = {
        "bench": "collision",
        "scene": args.scene,
        "machine": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "dtype": args.dtype,
        "leaf_size": args.leaf,
        "repeats": args.repeats,
        "ipctk_version": getattr(ipctk, "__version__", None),
        "ipctk_threads": ipctk.get_num_threads() if ipctk else None,
    }
    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        x_np, tris, h = _scene(args.scene, n, rng)
        d = args.frac * h
        edges = tj.mesh.core.unique_edges(tris)
        verts = np.unique(tris)
        t0 = time.perf_counter()
        pt = bvh.build(verts[:, None], x_np, leaf_size=args.leaf, dtype=dtype)
        tt = bvh.build(tris, x_np, leaf_size=args.leaf, dtype=dtype)
        et = bvh.build(edges, x_np, leaf_size=args.leaf, dtype=dtype)
        build_s = time.perf_counter() - t0
        x = jnp.asarray(x_np, dtype)
        # buffers fitted to this configuration (what a simulation would pass after its first step)
        first = bvh.find_candidates(pt, x, d, tt, capacity=1 << 20, frontier=1 << 20)
        cap, fr = first.fitted_sizes()
        ee_first = bvh.find_candidates(et, x, d, capacity=1 << 20, frontier=1 << 20)
        ee_cap, ee_fr = ee_first.fitted_sizes()

        refit = jax.jit(lambda a, b, x: (bvh.refit(a, x), bvh.refit(b, x)))
        query = jax.jit(lambda a, b: bvh.query(a, b, d, capacity=cap, frontier=fr))  # noqa: B023
        step = jax.jit(lambda a, b, x: bvh.query(bvh.refit(a, x), bvh.refit(b, x), d, capacity=cap, frontier=fr))  # noqa: B023
        ee_query = jax.jit(lambda e: bvh.query(e, None, d, capacity=ee_cap, frontier=ee_fr))  # noqa: B023
        t0 = time.perf_counter()
        res = jax.block_until_ready(step(pt, tt, x))
        compile_s = time.perf_counter() - t0
        assert not bool(res.overflow)
        ra, rb = refit(pt, tt, x)
        row = dict(
            base,
            size=n,
            triangles=int(len(tris)),
            vertices=int(len(verts)),
            edges=int(len(edges)),
            d_m=d,
            build_s=build_s,
            compile_s=compile_s,
            capacity=cap,
            frontier=list(fr),
            refit_ms=_median_ms(refit, pt, tt, x, repeats=args.repeats),
            query_ms=_median_ms(query, ra, rb, repeats=args.repeats),
            step_ms=_median_ms(step, pt, tt, x, repeats=args.repeats),
            candidates=int(res.count),
            ee_query_ms=_median_ms(ee_query, bvh.refit(et, x), repeats=args.repeats),
            ee_candidates=int(ee_first.count),
        )
        if not args.no_stack:
            per = max(1, int(np.max(np.bincount(np.asarray(first.to_numpy())[:, 0], minlength=1))))
            per = 1 << per.bit_length()
            sq = jax.jit(
                lambda t, p: bvh.query_points_stack(
                    p,
                    t,
                    d,
                    capacity=cap,
                    per_query=per,  # noqa: B023
                    point_ids=jnp.asarray(verts, jnp.int32),
                )
            )  # noqa: B023
            px = x[jnp.asarray(verts)]
            r2 = sq(rb, px)
            assert int(r2.count) == row["candidates"] and not bool(r2.overflow)
            row["stack_query_ms"] = _median_ms(sq, rb, px, repeats=max(3, args.repeats // 4))
            row["stack_over_query"] = row["stack_query_ms"] / row["query_ms"]
        if len(verts) * len(tris) <= BRUTE_MAX:
            b = _brute(pt, tt, jnp.asarray(d, dtype))
            assert int(b(x)) == row["candidates"]
            row["brute_ms"] = _median_ms(b, x, repeats=max(3, args.repeats // 4))
            row["brute_over_step"] = row["brute_ms"] / row["step_ms"]
        else:
            row["brute_ms"] = None
            row["brute_reason"] = f"{len(verts)} x {len(tris)} pairs exceed {BRUTE_MAX:.0e} (memory)"
        if ipctk is not None:
            xf = np.asfortranarray(x_np)
            E = np.asfortranarray(edges.astype(np.int32))
            F = np.asfortranarray(tris.astype(np.int32))

            def ipc_fv():
                bp = ipctk.LBVH()
                bp.build(xf, E, F, d / 2)
                return bp.detect_face_vertex_candidates()

            ts = []
            for _ in range(max(3, args.repeats // 2)):
                t = time.perf_counter()
                fv = ipc_fv()
                ts.append(time.perf_counter() - t)
            row["ipctk_ms"] = 1e3 * float(np.median(ts))
            row["ipctk_candidates"] = len(fv)
            cm = ipctk.CollisionMesh(xf, E, F)
            ts = []
            for _ in range(max(3, args.repeats // 4)):
                c = ipctk.Candidates()
                t = time.perf_counter()
                c.build(cm, xf, d / 2, ipctk.LBVH())
                ts.append(time.perf_counter() - t)
            row["ipctk_all_ms"] = 1e3 * float(np.median(ts))
            row["ipctk_over_step"] = row["ipctk_ms"] / row["step_ms"]
        row["loadavg_1min"] = os.getloadavg()[0]
        print(json.dumps(row), flush=True)
        rows.append(row)
    if len(rows) > 1:
        expo = {}
        for key in ("refit_ms", "query_ms", "step_ms"):
            expo[key] = [float(np.log(b[key] / a[key]) / np.log(b["triangles"] / a["triangles"])) for a, b in zip(rows, rows[1:])]
        nlogn = [float(np.log(b["triangles"] * np.log(b["triangles"]) / (a["triangles"] * np.log(a["triangles"]))) / np.log(b["triangles"] / a["triangles"])) for a, b in zip(rows, rows[1:])]
        print(json.dumps(dict(base, summary="cost exponents d log t / d log n between consecutive sizes", triangles=[r["triangles"] for r in rows], nlogn_exponent=nlogn, **expo)), flush=True)


if __name__ == "__main__":
    main()
