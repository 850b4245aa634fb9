"""Benchmark: element Hessians, block assembly and the block-sparse product on the beam.

Usage: python experiments/bench_hessian.py [--res base,r2] [--laws stable_neohookean,corotational]
       [--repeats 50] [--dtype float64] [--pin-core 0] [--eigh]

Prints one JSON object per measurement: scene, res, law, op, compile_s (first call, includes
tracing), wall_s (median steady-state wall time over ``--repeats`` calls, ``time.perf_counter``
around ``block_until_ready``), p10_s, cpu_s (median process CPU time per call: with
``--pin-core`` a measure that survives other processes sharing the machine, whose 1-minute load
average is recorded as loadavg_1min), plus jax_version, cpu_count, machine.  Ops:

* ``element_hessians``            fem.element_hessians(project=False)  → (T,12,12)
* ``element_hessians_project``    project=True, analytic projection (default)
* ``element_hessians_project_eigh`` project=True, batched jnp.linalg.eigh (with ``--eigh``)
* ``assemble``                    sparse.assemble of precomputed element Hessians → (B,3,3)
* ``hessians+assemble``           both in one jit (what a Newton step runs; XLA cancels the
                                  12×12 ↔ block-layout transposes)
* ``hessians_project+assemble``   the same with project=True
* ``matvec``                      sparse.matvec (B,3,3) × (N,3)

Targets at r2 (2-core CPU): element Hessians + assembly ≲ 10 ms, matvec ≲ 1 ms.  Material
E = 50 kPa, ν = 0.45 (fem.make_params); positions perturbed by 2 % of a cell.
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
from tissuejax.models import fem
from tissuejax.linalg import sparse

tj.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)


def _time(f, *args, repeats: int):
    """(compile_s, median wall_s, p10 wall_s, median process-CPU s) of ``f(*args)``."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    ts, cs = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return compile_s, float(np.median(ts)), float(np.percentile(ts, 10)), float(np.median(cs))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", default="base,r2")
    ap.add_argument("--laws", default="stable_neohookean,corotational")
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--eigh", action="store_true", help="also time the eigh-based projection (slow on CPU)")
    ap.add_argument("--pin-core", type=int, default=None, help="pin the process to one CPU core (os.sched_setaffinity)")
    args = ap.parse_args()
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    base = {
        "scene": "beam",
        "dtype": args.dtype,
        "jax_version": jax.__version__,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "backend": jax.default_backend(),
        "pinned_core": args.pin_core,
        "repeats": args.repeats,
    }
    rng = np.random.default_rng(0)
    for res in args.res.split(","):
        mesh = tj.mesh.beam(res)
        h = 0.1 / tj.mesh.BEAM_RESOLUTIONS[res][0]
        x = jnp.asarray(mesh.nodes + 0.02 * h * rng.standard_normal(mesh.nodes.shape), dtype)
        v = jnp.asarray(rng.standard_normal(mesh.nodes.shape), dtype)
        params = jax.tree_util.tree_map(lambda a: a.astype(dtype), fem.make_params(mesh, 50e3, 0.45, 1000.0))
        pattern, (slots,) = sparse.make_pattern(mesh.n_nodes, [np.asarray(mesh.tets)])
        info = {**base, "res": res, "nodes": mesh.n_nodes, "tets": mesh.n_tets, "blocks": pattern.n_blocks}

        def emit(law, op, c, w, p10, cpu):
            print(json.dumps({**info, "law": law, "model": f"fem/{law}", "op": op, "compile_s": c, "wall_s": w, "p10_s": p10, "cpu_s": cpu, "loadavg_1min": os.getloadavg()[0]}), flush=True)

        for law in args.laws.split(","):
            body = fem.make_body(mesh, law, dtype=dtype)
            ops = {
                "element_hessians": jax.jit(lambda x, b, p: fem.element_hessians(x, b, p)),
                "element_hessians_project": jax.jit(lambda x, b, p: fem.element_hessians(x, b, p, project=True)),
            }
            if args.eigh:
                ops["element_hessians_project_eigh"] = jax.jit(lambda x, b, p: fem.element_hessians(x, b, p, True, "eigh"))
            for op, f in ops.items():
                emit(law, op, *_time(f, x, body, params, repeats=args.repeats))
            H = jax.block_until_ready(ops["element_hessians"](x, body, params))
            asm = jax.jit(lambda s, H: sparse.assemble(pattern, [s], [H]))
            emit(law, "assemble", *_time(asm, slots, H, repeats=args.repeats))
            for project in (False, True):
                both = jax.jit(lambda x, b, p, s: sparse.assemble(pattern, [s], [fem.element_hessians(x, b, p, project=project)]))
                emit(law, "hessians_project+assemble" if project else "hessians+assemble", *_time(both, x, body, params, slots, repeats=args.repeats))
            values = jax.block_until_ready(asm(slots, H))
            mv = jax.jit(lambda vals, v: sparse.matvec(pattern, vals, v))
            emit(law, "matvec", *_time(mv, values, v, repeats=max(args.repeats, 200)))


if __name__ == "__main__":
    main()
