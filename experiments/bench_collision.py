"""Benchmark: the collision broad phase (tissuejax.collision.bvh) against brute force and ipctk.

Usage: python experiments/bench_collision.py [--sizes 9,29,91] [--scene box|spheres]
       [--repeats 20] [--dtype float64] [--leaf 4] [--frac 0.1] [--no-stack] [--no-ipctk]
       python experiments/bench_collision.py --contact-step [--repeats 5]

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

``--contact-step`` (run alone: no broad-phase sizes): the added cost of contact on an implicit
step of the built-in ``block_on_block`` scene (two FEM blocks, 139 nodes, barrier, implicit
Euler dt = 1/60 s, float64).  One JSON object per configuration, with the machine fields
above and measurement "contact_step":

* ``case = "apart"``, ``contact`` true / false: the same two bodies with the block lifted
  ``--lift`` (default 0.1 m) above the base and released at rest, so ``--steps`` (default 5)
  steps of free fall never reach the barrier (no pair within d̂): the step with the contact
  term (broad phase, CCD bound of every line search, empty pair sets) against the step of the
  scene without its ``[[contact]]`` entry.  ``compile_s`` = first step − the steady step (the
  jitted step compiles on its first call), ``step_ms`` the median over ``--repeats`` runs of
  the steps (each run restarts from the initial state, so every run does the same work),
  ``newton_iterations`` per step, ``contact_over_none`` the ratio of the step times.
* ``case = "impact"``: the shipped scene's first time step (the 5 m/s impact, contact only:
  without the term the block falls through the base), advanced as the scene runner does
  (a step that does not converge is retried as two halves, ``halvings`` levels): ``frame_ms``
  (median), ``substeps``, ``newton_iterations`` (summed), ``cg_iterations``.  Its step is the
  one the contact "apart" case compiled (same shapes and options: ``precompiled`` true), so
  ``first_frame_s`` is no compile time.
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
from tissuejax.collision import contact as contact_mod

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


def _contact_scene(contact: bool, overrides: list[str]):
    """The block_on_block scene (with or without its [[contact]] table), built."""
    import tomllib

    from tissuejax import scene

    raw = tomllib.loads(scene.builtin_path("block_on_block").read_text())
    if not contact:
        raw.pop("contact")
    raw["output"].pop("probes", None)  # (the probe selects the block's bottom at rest; steps do not evaluate it)
    raw = scene.apply_overrides(raw, overrides)
    return scene.build(scene.parse_scene(raw, default_name="block_on_block"))


def _advance(built, state, h, levels):
    """One implicit step of h [s], halved (recursively) until Newton converges: (state, infos)."""
    new, info = built.step(built.params, state, jnp.asarray(h, state.x.dtype), jnp.asarray(-1, jnp.int32))
    if bool(info.converged) or levels == 0:
        return new, [info]
    mid, a = _advance(built, state, 0.5 * h, levels - 1)
    end, b = _advance(built, mid, 0.5 * h, levels - 1)
    return end, a + b


def contact_step(args) -> None:
    """The ``--contact-step`` measurement (module docstring)."""
    base = {
        "bench": "collision",
        "measurement": "contact_step",
        "scene": "block_on_block",
        "machine": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "dtype": "float64",
        "repeats": args.repeats,
    }
    lift = ["body.1.mesh.origin=[0.0053, 0.0047, %r]" % (0.025 + args.lift), "body.1.velocity=[0.0, 0.0, 0.0]"]
    times = {}
    for with_contact in (True, False):
        t0 = time.perf_counter()
        built = _contact_scene(with_contact, lift)
        build_s = time.perf_counter() - t0
        h = jnp.asarray(built.dt, built.x_rest.dtype)

        def run(built=built, h=h):
            st, iters, cg, conv = built.state0, 0, 0, True
            for _ in range(args.steps):
                st, info = built.step(built.params, st, h, jnp.asarray(-1, jnp.int32))
                iters += int(info.iterations)
                cg += int(np.sum(np.asarray(info.inner_iterations)))
                conv &= bool(info.converged)
            jax.block_until_ready(st.x)
            return st, iters, cg, conv

        t0 = time.perf_counter()
        built.step(built.params, built.state0, h, jnp.asarray(-1, jnp.int32))[0].x.block_until_ready()
        first_s = time.perf_counter() - t0
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            st, iters, cg, conv = run()
            ts.append(time.perf_counter() - t0)
        step_ms = 1e3 * float(np.median(ts)) / args.steps
        row = dict(base, case="apart", contact=with_contact, nodes=int(built.mesh.n_nodes), tets=int(built.mesh.n_tets), lift_m=args.lift, steps=args.steps, dt_s=built.dt)
        row.update(
            build_s=build_s,
            first_step_s=first_s,
            compile_s=first_s - 1e-3 * step_ms,
            step_ms=step_ms,
            newton_iterations=iters / args.steps,
            cg_iterations=cg / args.steps,
            converged=conv,
            fall_m=float(np.mean(np.asarray(built.state0.x)[built.bodies[1].nodes, 2] - np.asarray(st.x)[built.bodies[1].nodes, 2])),
        )
        if with_contact:
            term = built.system.bodies[built.system.names.index(built.contacts[0].name)]
            row["min_distance_m"] = float(contact_mod.min_distance(st.x, term, built.params[built.contacts[0].name]))
        times[with_contact] = step_ms
        if not with_contact:
            row["contact_over_none"] = times[True] / step_ms
        row["loadavg_1min"] = os.getloadavg()[0]
        print(json.dumps(row), flush=True)
    # the impact: the shipped scene's first frame, halved as the runner does
    t0 = time.perf_counter()
    built = _contact_scene(True, [])
    build_s = time.perf_counter() - t0
    levels = built.scene.solver.halvings
    t0 = time.perf_counter()
    _advance(built, built.state0, built.dt, levels)
    first_s = time.perf_counter() - t0
    ts = []
    for _ in range(max(1, args.repeats // 2)):
        t0 = time.perf_counter()
        st, infos = _advance(built, built.state0, built.dt, levels)
        jax.block_until_ready(st.x)
        ts.append(time.perf_counter() - t0)
    term = built.system.bodies[built.system.names.index(built.contacts[0].name)]
    row = dict(base, case="impact", contact=True, nodes=int(built.mesh.n_nodes), tets=int(built.mesh.n_tets), dt_s=built.dt, halvings=levels, precompiled=True)
    row.update(
        build_s=build_s,
        first_frame_s=first_s,
        frame_ms=1e3 * float(np.median(ts)),
        substeps=len(infos),
        newton_iterations=sum(int(i.iterations) for i in infos),
        cg_iterations=sum(int(np.sum(np.asarray(i.inner_iterations))) for i in infos),
        converged=all(bool(i.converged) for i in infos),
        min_distance_m=float(contact_mod.min_distance(st.x, term, built.params[built.contacts[0].name])),
        loadavg_1min=os.getloadavg()[0],
    )
    print(json.dumps(row), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="box", choices=["box", "spheres"])
    ap.add_argument("--sizes", default=None, help="box: cells per side (9,29,91); spheres: subdivisions (3,4,6)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per median (default 20; --contact-step: 5 runs)")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--leaf", type=int, default=4)
    ap.add_argument("--frac", type=float, default=0.1, help="d as a fraction of the mean edge length")
    ap.add_argument("--no-stack", action="store_true")
    ap.add_argument("--no-ipctk", action="store_true")
    ap.add_argument("--contact-step", action="store_true", help="only the added cost of contact on an implicit step of block_on_block")
    ap.add_argument("--steps", type=int, default=5, help="--contact-step: steps per timed run")
    ap.add_argument("--lift", type=float, default=0.1, help="--contact-step: height [m] the block is lifted for the apart case")
    args = ap.parse_args()
    if args.contact_step:
        args.repeats = 5 if args.repeats is None else args.repeats
        contact_step(args)
        return
    args.repeats = 20 if args.repeats is None else args.repeats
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
