"""Benchmark: energy, gradient and Hessian–vector product of every model at a beam resolution.

Usage: python experiments/bench_energy.py [--res r2] [--repeats 200] [--dtype float64]

Prints one JSON object per model with compile time (first call, includes tracing) and the
median steady-state wall time of energy / gradient / HVP (``time.perf_counter`` around
``block_until_ready``; also the median process-CPU time and the 1-minute load average, since
the 2-core machine is shared).  Gradient = ``jax.grad(energy)`` (the public path); HVP =
``jax.jvp(jax.grad(energy))``, one call at a new point (its primal part included).

``hvp_in_loop_ms``: the marginal cost of one more product at a fixed point inside one compiled
loop, as a CG solve applies them (``lax.fori_loop`` of K products, each input depending on the
previous output; (t(K=25) − t(K=5)) / 20).  XLA hoists the loop-invariant primal part (the polar
rotation of the corotational law, the invariants of neo-Hookean) out of the loop, so this is
the per-iteration price inside the solvers, where one Newton step applies tens of products at
one x.  Issue #2 targets at r2 on the 2-core machine: gradient ≤ 1 ms
and HVP ≤ 1.5 ms for the neo-Hookean and corotational models; springs gradient ≤ 0.5 ms.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import tissuejax as tj
from tissuejax.models import fem, springs

tj.enable_x64()  # float64 (tissuejax changes no JAX setting when imported); --dtype float32 casts explicitly


def _time(f, *args, repeats: int):
    """(compile s, wall median s, wall 10th percentile s, process-CPU median s).  The CPU time
    (all threads of this process) is less sensitive to other jobs on a shared machine."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(*args))
        cs.append(time.process_time() - c)
        ts.append(time.perf_counter() - t)
    return compile_s, float(np.median(ts)), float(np.percentile(ts, 10)), float(np.median(cs))


def _hvp_loop(efn, K, x, v, body, params):
    """K Hessian–vector products at the fixed point x in one ``fori_loop`` (as CG applies
    them): v_{k+1} = v + 1e-9 H v_k, so no product can be skipped or hoisted."""
    g = lambda y: jax.grad(efn)(y, body, params)  # noqa: E731

    def step(_, w):
        return v + 1e-9 * jax.jvp(g, (x,), (w,))[1]

    return jax.lax.fori_loop(0, K, step, v)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", default="r2")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--models", default="all")
    ap.add_argument(
        "--pin-core",
        type=int,
        default=None,
        help="pin the process to one CPU core (os.sched_setaffinity); on the 2-core machine XLA's two-thread execution of these ms-sized kernels is slower than one core",
    )
    args = ap.parse_args()
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    mesh = tj.mesh.beam(args.res)
    rng = np.random.default_rng(0)
    h = 0.1 / tj.mesh.BEAM_RESOLUTIONS[args.res][0] if isinstance(args.res, str) else 1e-3
    x = jnp.asarray(mesh.nodes + 0.02 * h * rng.standard_normal(mesh.nodes.shape), dtype)
    v = jnp.asarray(rng.standard_normal(mesh.nodes.shape), dtype)
    base = {
        "res": args.res,
        "nodes": mesh.n_nodes,
        "tets": mesh.n_tets,
        "dtype": args.dtype,
        "jax_version": jax.__version__,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "backend": jax.default_backend(),
        "pinned_core": args.pin_core,
    }
    p = fem.make_params(mesh, 50e3, 0.45, 1000.0)
    p = jax.tree_util.tree_map(lambda a: a.astype(dtype), p)
    names = list(fem.LAWS) + ["springs/relative"] if args.models == "all" else args.models.split(",")
    for name in names:
        if name.startswith("springs"):
            body = springs.edge_body(mesh, law=name.split("/")[1])
            body = jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, body)
            params = springs.make_params(body, k=50e3 * np.asarray(body.rest) ** 2)
            efn, model = springs.energy, f"{name} (seed eq. 2, k=E l0^2), {body.n_springs} springs"
        else:
            body = fem.make_body(mesh, name, dtype=dtype)
            params = p
            efn, model = fem.energy, f"fem/{name}"
        e = jax.jit(efn)
        g = jax.jit(jax.grad(efn))
        hv = jax.jit(lambda x, v, b, pp: jax.jvp(lambda y: jax.grad(efn)(y, b, pp), (x,), (v,))[1])
        ce, te, _, _ = _time(e, x, body, params, repeats=args.repeats)
        cg, tg, tg10, tgc = _time(g, x, body, params, repeats=args.repeats)
        ch, th, th10, thc = _time(hv, x, v, body, params, repeats=args.repeats)
        loop_t = {}
        for K in (5, 25):
            hk = jax.jit(functools.partial(_hvp_loop, efn, K))
            loop_t[K] = _time(hk, x, v, body, params, repeats=max(args.repeats // 4, 10))[1]
        th_loop = (loop_t[25] - loop_t[5]) / 20.0
        print(
            json.dumps(
                {
                    **base,
                    "model": model,
                    "compile_s": {"energy": ce, "grad": cg, "hvp": ch},
                    "energy_ms": 1e3 * te,
                    "grad_ms": 1e3 * tg,
                    "grad_p10_ms": 1e3 * tg10,
                    "hvp_ms": 1e3 * th,
                    "hvp_p10_ms": 1e3 * th10,
                    "hvp_in_loop_ms": 1e3 * th_loop,
                    "grad_cpu_ms": 1e3 * tgc,
                    "hvp_cpu_ms": 1e3 * thc,
                    "loadavg_1min": os.getloadavg()[0],
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
