"""Batch throughput: N static indentation solves of the layered slab with different materials,
vmapped in chunks (tissuejax.batch) versus a Python loop over the same jitted solve, and the
overhead of running the same sweep on a Dask LocalCluster.  One JSON object per line.

Each scenario: the slab_indentation scene at the small resolution of the example sweep
(tissuejax/scenes/sweeps/slab_materials.toml: 8x8 cells, 3 + 1 layers, 405 nodes, 1,536 tets,
CG + block Jacobi), the sphere pressed to the full 2 mm depth in 8 increments
(solver.n_steps = 8 over solver.duration = 1 s: the loading half of the trajectory, 0.25 mm increments), materials drawn log-uniformly
(skin E 50-400 kPa, tissue E 5-40 kPa) and uniformly (tissue nu 0.40-0.47), seed 0.

Both paths run end to end through tissuejax.batch.run_sweep (build, solve, probes, HDF5
commit per chunk), after a warm-up sweep that compiles (its time is reported as compile_s).

    python experiments/bench_batch.py [--n 256] [--chunk auto|N] [--threads 2] [--n-dask 64] [--workers 2] [--no-dask] [--res small|tiny]

Both paths run on one thread and on --threads threads of this process (chunks side by side,
tissuejax.batch.run_sweep(threads=...)); the issue's ratio is the vmapped chunks on all the
cores against the Python loop on one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import tissuejax  # noqa: E402
from tissuejax import batch  # noqa: E402
from tissuejax.batch import execute, plan  # noqa: E402

tissuejax.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)

RES = {
    "small": ["body.0.mesh.n_xy=[8, 8]", "body.0.mesh.layers.0.cells=3"],
    "tiny": ["body.0.mesh.n_xy=[4, 4]", "body.0.mesh.layers.0.cells=2"],
}


def sweep_text(n: int, res: str, chunk: str) -> str:
    sets = RES[res] + [
        "solver.n_steps=8",
        "solver.duration=1.0",
        'solver.linear="cg"',
        'solver.precond="block_jacobi"',
        'solver.project="auto"',
        "solver.forcing=true",
    ]
    return f"""
[sweep]
name = "bench_batch_{res}"
scene = "slab_indentation"
mode = "random"
samples = {n}
seed = 0
chunk = {chunk}
set = {json.dumps(sets)}

[[parameter]]
key = "body.0.material.regions.skin.E"
distribution = "log_uniform"
low = 50e3
high = 400e3

[[parameter]]
key = "body.0.material.regions.tissue.E"
distribution = "log_uniform"
low = 5e3
high = 40e3

[[parameter]]
key = "body.0.material.regions.tissue.nu"
distribution = "uniform"
low = 0.40
high = 0.47
"""


def machine() -> dict:
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "x64": bool(jax.config.jax_enable_x64),
        "loadavg": load,
    }


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def emit(**kw) -> None:
    print(json.dumps(kw, default=str), flush=True)


def timed_sweep(sw, out: Path, warm, **kw) -> tuple[dict, float, float]:
    """(summary, compile+warm-up s, steady s) of one sweep after a warm-up sweep ``warm``."""
    t0 = time.perf_counter()
    batch.run_sweep(warm, out.with_suffix(".warm.h5"), overwrite=True, progress=False, **kw)
    t1 = time.perf_counter()
    s = batch.run_sweep(sw, out, overwrite=True, progress=False, **kw)
    t2 = time.perf_counter()
    return s, t1 - t0, t2 - t1


def _noop(payload: dict) -> int:
    return len(payload["indices"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--chunk", default="auto")
    ap.add_argument("--res", default="small", choices=sorted(RES))
    ap.add_argument("--n-dask", type=int, default=64)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-loop", action="store_true")
    ap.add_argument("--threads", type=int, default=batch.default_threads(), help="threads of the multi-threaded runs (default: the CPU cores)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    chunk = args.chunk if args.chunk == "auto" else int(args.chunk)
    sw = batch.load_sweep(sweep_text(args.n, args.res, str(chunk) if chunk != "auto" else '"auto"'))
    emit(bench="batch", what="machine", note="machine shared with other jobs while measured: timings are pessimistic", **machine())

    # vmapped chunks: the warm-up runs one chunk's worth of the same sweep (compiles).  Each
    # path runs on one thread and on --threads threads of this process (chunks side by side:
    # a compiled call releases the GIL); the loop on one thread is the baseline.
    probe_chunk = plan._plan(sw, list(range(sw.n_scenarios)), None if chunk == "auto" else chunk, False, None, args.threads)[1]["chunk"]
    # (with one scenario no parameter varies, the varying-leaf split would differ and the
    # measured sweep would compile again: the warm-up has a chunk's worth)
    warm = batch.load_sweep(sweep_text(probe_chunk, args.res, str(probe_chunk)))
    res: dict = {}
    configs = [("vmap", False, 1), ("vmap", False, args.threads)]
    if not args.no_loop:
        configs += [("loop", True, 1), ("loop", True, args.threads)]
    for mode, loop, threads in configs:
        r0 = rss_mb()
        out = tmp / f"{mode}_{threads}.h5"
        s, c, t = timed_sweep(sw, out, warm, chunk=probe_chunk, loop=loop, threads=threads)
        res[(mode, threads)] = (t, out)
        extra = {}
        if mode == "vmap":
            extra = dict(
                chunk=s["chunk"],
                chunks=s["chunks"],
                retried_single=int(sum(p == "single" for p in batch.read_batch(out)["path"])),
                per_scenario_bytes_estimate=s["per_scenario_bytes"],
                xla_chunk_bytes=s["xla_bytes"],
            )
        emit(
            bench="batch",
            path=mode,
            threads=threads,
            n=sw.n_scenarios,
            completed=s["completed"],
            failed=s["failed"],
            compile_s=round(c, 2),
            steady_s=round(t, 2),
            per_scenario_ms=round(1e3 * t / sw.n_scenarios, 2),
            throughput_per_s=round(sw.n_scenarios / t, 3),
            peak_rss_mb=round(rss_mb(), 1),
            rss_before_mb=round(r0, 1),
            **extra,
        )
    if not args.no_loop:
        T = args.threads
        base, base_out = res[("loop", 1)]
        fb = batch.read_batch(base_out)["tools"]["sphere"]["peak_force"]
        fa = batch.read_batch(res[("vmap", T)][1])["tools"]["sphere"]["peak_force"]
        emit(
            bench="batch",
            what="vmap_vs_loop",
            target=4.0,
            chunk=probe_chunk,
            threads=T,
            throughput_ratio=round(base / res[("vmap", T)][0], 3),
            note=f"the issue's ratio: vmapped chunks on {T} threads against the Python loop (one thread)",
            vmap_one_thread_ratio=round(base / res[("vmap", 1)][0], 3),
            loop_threads_ratio=round(base / res[("loop", T)][0], 3),
            vmap_threads_vs_loop_threads=round(res[("loop", T)][0] / res[("vmap", T)][0], 3),
            max_rel_diff_peak_force=float(abs(fa - fb).max() / abs(fb).max()),
        )
    if not args.no_dask:
        try:
            import distributed
        except ImportError:
            emit(bench="batch", what="dask", skipped="distributed not installed (pip install 'tissuejax[dask]')")
            return
        nd = min(args.n_dask, args.n)
        swd = batch.load_sweep(sweep_text(nd, args.res, str(probe_chunk)))
        t0 = time.perf_counter()
        cluster = distributed.LocalCluster(
            n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None, env={"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
        )
        client = distributed.Client(cluster)
        client.wait_for_workers(args.workers)
        t_start = time.perf_counter() - t0
        addrs = sorted(client.scheduler_info()["workers"])
        for mode in ("vmap", "loop"):
            kw = {"loop": mode == "loop", "chunk": max(1, -(-nd // (2 * args.workers))) if mode == "loop" else probe_chunk}
            # the same sweep in this process on as many threads as workers: the reference of the overhead
            t0 = time.perf_counter()
            batch.run_sweep(swd, tmp / f"local_{mode}.h5", overwrite=True, progress=False, threads=args.workers, **kw)
            t_local = time.perf_counter() - t0
            # warm-up: one chunk on every worker (each worker process builds and compiles once)
            t0 = time.perf_counter()
            wsw = batch.load_sweep(sweep_text(kw["chunk"], args.res, str(kw["chunk"])))
            payload = plan._plan(wsw, list(range(wsw.n_scenarios)), kw["chunk"], kw["loop"], None)[0][0]
            client.gather([client.submit(execute._run_chunk, payload, workers=[a], pure=False) for a in addrs])
            t_warm = time.perf_counter() - t0
            # the first run of the measured sweep itself is still slower on the workers (measured
            # 8.8 against 4.4 s for 64 loop scenarios): reported, then the sweep runs again
            t0 = time.perf_counter()
            batch.run_sweep(swd, tmp / f"dask_{mode}.first.h5", overwrite=True, progress=False, dask=client, **kw)
            t_first = time.perf_counter() - t0
            t0 = time.perf_counter()
            s = batch.run_sweep(swd, tmp / f"dask_{mode}.h5", overwrite=True, progress=False, dask=client, **kw)
            t_d = time.perf_counter() - t0
            emit(
                bench="batch",
                path=f"dask_local_{mode}",
                workers=args.workers,
                threads_per_worker=1,
                n=nd,
                chunk=kw["chunk"],
                completed=s["completed"],
                cluster_start_s=round(t_start, 2),
                warmup_compile_s=round(t_warm, 2),
                first_run_s=round(t_first, 2),
                steady_s=round(t_d, 2),
                per_scenario_ms=round(1e3 * t_d / nd, 2),
                in_process_threads_per_scenario_ms=round(1e3 * t_local / nd, 2),
                dask_minus_in_process_per_scenario_ms=round(1e3 * (t_d - t_local) / nd, 2),
            )
        # the pure Dask cost of a chunk task: submit + run + gather of a no-op with the same payload
        pl = plan._plan(swd, list(range(nd)), probe_chunk, False, None)[0]
        t0 = time.perf_counter()
        for _ in range(5):
            client.gather([client.submit(_noop, p, pure=False) for p in pl])
        t_rt = (time.perf_counter() - t0) / (5 * len(pl))
        emit(bench="batch", what="dask_task_overhead", per_task_ms=round(1e3 * t_rt, 2), chunk=probe_chunk, per_scenario_ms=round(1e3 * t_rt / probe_chunk, 3), payload_bytes=len(json.dumps(pl[0])))
        client.close()
        cluster.close()


if __name__ == "__main__":
    main()
