"""Running scenarios: the vmapped (or looped) static group, the single scenario through the
scene runner, one chunk (:func:`_run_chunk`, also the Dask task), chunks on worker threads or
a Dask cluster, and :func:`run_sweep`, which commits every chunk to the batch file
(:mod:`tissuejax.batch.store`)."""

from __future__ import annotations

import contextlib
import functools
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import SweepError
from .. import output, tools
from .. import interrupts
from .. import scene as sc
from ..precision import enable_x64, x64_enabled
from ..scene import SceneError, SolverError
from ..solvers import static
from .plan import _plan, dtype_str, is_vmappable, same_leaf, signature, solve_points, solver_leaves
from .store import _check_file, _commit, _create_file, _file_summary
from .sweep import Sweep, load_sweep, parse_scenario


# ========================================================================================
# The vmapped static path
@functools.lru_cache(maxsize=32)
def _step_fn(options, treedef, varying: tuple[int, ...], n_leaves: int, tool_names: tuple[str, ...], batched: bool) -> Callable:
    """One load/time point for one scenario (or, ``batched``, a chunk under ``jax.vmap``):
    (varying leaves, fixed leaves, tool nodes, tool weights, x, a, b) → (x*, stats, tool
    forces (T,3), tool positions (T,3)); a, b the (t, s) of the previous and this point."""
    fixed = tuple(i for i in range(n_leaves) if i not in set(varying))

    def step(vary, rest, tnodes, tweights, x, a, b):
        leaves = [None] * n_leaves
        for i, v in zip(varying, vary):
            leaves[i] = v
        for i, v in zip(fixed, rest):
            leaves[i] = v
        system, drive, params, amg, plan = jax.tree_util.tree_unflatten(treedef, leaves)
        dt = x.dtype
        pa = drive.params_at(params, a[0], a[1])
        pb = drive.params_at(params, b[0], b[1])
        x0 = sc.contact_predictor(pa, pb, x, tool_names, tnodes)
        x1, info = static.equilibrium(system, pb, x0, drive.targets_at(b[0], b[1]), options=options, amg=amg, plan=plan)
        res = info.residuals
        last = jnp.take(res, info.iterations)
        forces = [tools.reaction_force(x1, pb[n]["tool"], pb[n], nodes=tnodes[k], weights=tweights[k]) for k, n in enumerate(tool_names)]
        pos = [pb[n]["tool"].position.astype(dt) for n in tool_names]
        F = jnp.stack(forces) if forces else jnp.zeros((0, 3), dt)
        P = jnp.stack(pos) if pos else jnp.zeros((0, 3), dt)
        stats = {"iterations": info.iterations, "converged": info.converged, "status": info.status, "residual": last, "inner": jnp.sum(info.inner_iterations)}
        return x1, stats, F, P

    if batched:
        step = jax.vmap(step, in_axes=(0, None, None, None, 0, 0, 0))
    return jax.jit(step)


_COMPILED: dict = {}
_COMPILE_LOCK = threading.Lock()  # chunk threads share compiled calls: compile each key once
#: held while a computation that may call a LAPACK kernel runs (and around every scene-runner
#: scenario): LAPACK's batched kernels split their batch over XLA's intra-op pool and block a
#: pool thread until it is done, so two of them at once on as many pool threads as cores
#: deadlock (seen on 2 cores: both pool threads waiting, the CPU idle).  The built-in static
#: solves call none (tests/test_batch.py::test_static_step_calls_no_lapack_kernel).
_EXCLUSIVE = threading.Lock()
_LAPACK: dict = {}


def _compiled(fn: Callable, key: tuple, args: tuple) -> Any:
    shapes = tuple((np.shape(a), dtype_str(a)) for a in jax.tree_util.tree_leaves(args))
    k = (key, shapes)
    with _COMPILE_LOCK:
        if k not in _COMPILED:
            _COMPILED[k] = fn.lower(*args).compile()
        return _COMPILED[k]


def _exclusive(compiled: Any) -> Any:
    """The context a call of ``compiled`` runs in: :data:`_EXCLUSIVE` if its HLO has a LAPACK
    custom call, else none."""
    k = id(compiled)
    if k not in _LAPACK:
        try:
            _LAPACK[k] = "lapack" in compiled.as_text().lower()
        except Exception:  # noqa: BLE001 - no HLO text: assume the worst
            _LAPACK[k] = True
    return _EXCLUSIVE if _LAPACK[k] else contextlib.nullcontext()


def _memory_of(compiled: Any) -> int | None:
    """XLA's estimate of the temporary + output buffers of a compiled call [bytes] (None if
    the backend does not report it)."""
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.output_size_in_bytes + m.argument_size_in_bytes)
    except Exception:  # noqa: BLE001 - optional diagnostics
        return None


def _frames_of(scene: sc.Scene, pts, rec, rest, x_rest_host, per_point: dict) -> dict:
    """Pick the frames of one scenario from its per-point results (as the scene runner)."""
    every = scene.output.every
    n_rec = sum(rec)
    t, s, xs, F, P, its = [], [], [], [], [], []
    if rest:
        t.append(0.0), s.append(0.0), xs.append(x_rest_host), its.append(0)
        F.append(None), P.append(None)
    acc, j = 0, 0
    for k, (pt, r) in enumerate(zip(pts, rec)):
        acc += int(per_point["iterations"][k])
        if r:
            if j % every == 0 or j == n_rec - 1:
                t.append(pt[0]), s.append(pt[1]), xs.append(per_point["x"][k]), its.append(acc)
                F.append(per_point["F"][k]), P.append(per_point["P"][k])
                acc = 0
            j += 1
    return {"t": t, "s": s, "x": xs, "F": F, "P": P, "iterations": its}


def _row_from_frames(built: sc.Built, fr: dict, rest_forces: tuple | None) -> dict:
    """A results row (frames, tool forces/positions, probes, peak forces) of one scenario."""
    X = np.asarray(built.mesh.nodes)
    nt = len(built.tools)
    F = [f if f is not None else rest_forces[0] for f in fr["F"]]
    P = [p if p is not None else rest_forces[1] for p in fr["P"]]
    F = np.asarray(F, np.float64).reshape(len(fr["t"]), nt, 3)
    P = np.asarray(P, np.float64).reshape(len(fr["t"]), nt, 3)
    need_ctx = any(p.type in ("reaction", "energy") for p in built.probes)
    probes: dict[str, list] = {p.name: [] for p in built.probes}
    for k, x in enumerate(fr["x"]):
        xn = np.asarray(x, np.float64)
        ctx = sc.FrameContext(built, built.params_at(fr["t"][k], fr["s"][k]), jnp.asarray(x)) if need_ctx else None
        for p in built.probes:
            probes[p.name].append(p.evaluate(xn, X, ctx))
    return _row(built, fr["t"], fr["s"], F, P, probes, fr["iterations"])


def _row(built: sc.Built, t, s, F, P, probes, iterations) -> dict:
    nt = len(built.tools)
    n = len(t)
    F = np.asarray(F, np.float64).reshape(n, nt, 3)
    P = np.asarray(P, np.float64).reshape(n, nt, 3)
    peak = np.full(nt, np.nan)
    for i, bt in enumerate(built.tools):
        if n == 0:
            continue
        if bt.direction is not None:
            peak[i] = float(np.max(-(F[:, i] @ bt.direction)))
        else:
            peak[i] = float(np.max(np.linalg.norm(F[:, i], axis=1)))
    out = {
        "t": np.asarray(t, np.float64),
        "load": np.asarray(s, np.float64),
        "iterations": np.asarray(iterations, np.int64),
        "tools": {bt.name: {"force": F[:, i], "position": P[:, i], "peak_force": peak[i]} for i, bt in enumerate(built.tools)},
        "probes": {k: np.asarray(v, np.float64) for k, v in probes.items()},
    }
    return out


def _finite_row(row: dict) -> bool:
    arrs = [row["t"]] + [v for tl in row["tools"].values() for v in (tl["force"], tl["position"])] + list(row["probes"].values())
    return all(np.all(np.isfinite(a)) for a in arrs)


def _rest_outputs(built: sc.Built) -> tuple:
    """Tool forces and positions of the rest frame (static scenes record it)."""
    p = built.params_at(0.0, 0.0)
    x = built.x_rest
    F = [np.asarray(tools.reaction_force(x, p[bt.name]["tool"], p[bt.name], nodes=bt.nodes, weights=bt.weights)) for bt in built.tools]
    P = [np.asarray(p[bt.name]["tool"].position) for bt in built.tools]
    return (np.asarray(F).reshape(-1, 3), np.asarray(P).reshape(-1, 3))


def _run_static_group(builts: Sequence[sc.Built], varying: tuple[int, ...], chunk: int, batched: bool) -> tuple[list[dict], dict]:
    """Run statically-solved scenarios sharing one signature: vmapped over ``varying`` leaves
    in one call per point (``batched``), or one scenario at a time through the same jitted,
    unbatched step.  Returns (per-scenario dicts with "row", "converged", "message"), info."""
    ref = builts[0]
    leaves0, treedef = solver_leaves(ref)
    n_leaves = len(leaves0)
    fixed = [i for i in range(n_leaves) if i not in set(varying)]
    scene = ref.scene
    names = tuple(bt.name for bt in ref.tools)
    tnodes = tuple(jnp.asarray(bt.nodes, jnp.int32) for bt in ref.tools)
    tweights = tuple(jnp.asarray(bt.weights, ref.x_rest.dtype) for bt in ref.tools)
    dt = ref.x_rest.dtype
    fn = _step_fn(scene.solver.newton, treedef, varying, n_leaves, names, batched)
    key = (scene.solver.newton, treedef, varying, names, batched)
    rest_fixed = [leaves0[i] for i in fixed]
    pts_all = [solve_points(b.scene) for b in builts]
    n_pts = len(pts_all[0][0])
    x_rest_host = np.asarray(ref.x_rest)
    info = {"chunk": chunk if batched else 1, "xla_bytes": None}
    m = len(builts)
    if batched:
        pad = list(builts) + [builts[-1]] * (chunk - m)
        vary = [jnp.asarray(np.stack([np.asarray(solver_leaves(b)[0][i]) for b in pad])) for i in varying]
        ab = np.asarray([[p[1]] + list(p[0]) for p in (pts_all + [pts_all[-1]] * (chunk - m))], np.float64)  # (C, P+1, 2)
        x = jnp.broadcast_to(ref.x_rest, (chunk,) + ref.x_rest.shape)
        args = (vary, rest_fixed, tnodes, tweights, x, jnp.asarray(ab[:, 0], dt), jnp.asarray(ab[:, 1], dt))
        comp = _compiled(fn, key, args)
        info["xla_bytes"] = _memory_of(comp)
        per = [{"x": [], "F": [], "P": [], "iterations": [], "converged": []} for _ in range(m)]
        for k in range(n_pts):
            with _exclusive(comp):
                x, st, F, P = comp(vary, rest_fixed, tnodes, tweights, x, jnp.asarray(ab[:, k], dt), jnp.asarray(ab[:, k + 1], dt))
                xh, Fh, Ph = np.asarray(x), np.asarray(F), np.asarray(P)
                its, conv = np.asarray(st["iterations"]), np.asarray(st["converged"])
            for j in range(m):
                per[j]["x"].append(xh[j]), per[j]["F"].append(Fh[j]), per[j]["P"].append(Ph[j])
                per[j]["iterations"].append(its[j]), per[j]["converged"].append(bool(conv[j]))
    else:
        per = []
        for b in builts:
            lv = solver_leaves(b)[0]
            vary = [lv[i] for i in varying]
            restb = [lv[i] for i in fixed]
            pts, start, _, _ = solve_points(b.scene)
            ab = [start] + list(pts)
            x = b.x_rest
            d = {"x": [], "F": [], "P": [], "iterations": [], "converged": []}
            for k in range(n_pts):
                args = (vary, restb, tnodes, tweights, x, jnp.asarray(ab[k], dt), jnp.asarray(ab[k + 1], dt))
                comp = _compiled(fn, key, args)
                with _exclusive(comp):
                    x, st, F, P = comp(*args)
                    d["x"].append(np.asarray(x)), d["F"].append(np.asarray(F)), d["P"].append(np.asarray(P))
                    d["iterations"].append(int(st["iterations"])), d["converged"].append(bool(st["converged"]))
            per.append(d)
    out = []
    for b, d, (pts, _, rec, rest) in zip(builts, per, pts_all):
        fr = _frames_of(b.scene, pts, rec, rest, x_rest_host, d)
        row = _row_from_frames(b, fr, _rest_outputs(b) if rest else None)
        ok = all(d["converged"])
        msg = "" if ok else f"Newton did not converge at point {d['converged'].index(False) + 1} of {n_pts}"
        out.append({"row": row, "converged": ok and _finite_row(row), "message": msg, "iterations": int(sum(d["iterations"]))})
    return out, info


# ========================================================================================
# The per-scenario path: the scene runner itself
def _run_single(built: sc.Built) -> dict:
    """Run one built scenario through the scene runner (halving, all solver types)."""
    rec = sc.Recorder(built, None)
    status, message = "completed", ""
    try:
        with output.Progress(None, enabled=False) as bar:
            sc.RUNNERS[built.scene.solver.type](built, rec, bar)
    except SolverError as err:
        status, message = "failed", str(err)
    row = _row(built, rec.times, rec.loads, rec.tool_forces, rec.tool_positions, rec.probes, rec.stats.get("iterations", [0] * rec.n_frames))
    if status == "completed" and not _finite_row(row):
        status, message = "failed", "non-finite values in the outputs (NaN/inf)"
    return {"status": status, "message": message, "row": row, "iterations": int(sum(rec.stats.get("iterations", [])))}


# ========================================================================================
# One chunk: the unit of work, of commits and of Dask tasks
def _error_row(status: str, message: str) -> dict:
    return {"status": status, "message": message, "row": None, "iterations": 0, "path": "single", "wall_s": 0.0}


def _run_chunk(payload: Mapping[str, Any]) -> dict:
    """Run one chunk (locally or as a Dask task): build its scenarios, run them vmapped
    ("vmap"), through the same jitted step one by one ("loop") or through the scene runner
    ("single").  Returns {"rows": {index: row}, "info": {...}} with plain NumPy values."""
    if payload.get("x64") and not x64_enabled():  # a fresh worker process: tissuejax changes no JAX setting on import
        enable_x64()
    t0 = time.perf_counter()
    idx = list(payload["indices"])
    rows: dict[int, dict] = {}
    builts: dict[int, sc.Built] = {}
    for i, ov in zip(idx, payload["overrides"]):
        try:
            scene = parse_scenario(payload["scene_text"], payload["scene_base"], payload["scene_name"], list(payload["common"]) + list(ov))
            builts[i] = sc.build(scene)
        except SceneError as err:
            rows[i] = _error_row("invalid", str(err))
        except SolverError as err:
            rows[i] = _error_row("failed", str(err))
    info: dict[str, Any] = {"number": payload["number"], "mode": payload["mode"], "chunk": payload["chunk"], "xla_bytes": None}
    t_build = time.perf_counter() - t0
    single: list[int] = []
    mode = payload["mode"]
    if mode in ("vmap", "loop") and builts:
        ok = [i for i in idx if i in builts and is_vmappable(builts[i].scene)]
        single += [i for i in idx if i in builts and i not in ok]
        if ok:
            ref = builts[ok[0]]
            sig = signature(ref)
            varying = tuple(payload["varying"] or ())
            l0 = solver_leaves(ref)[0]
            fixed = [k for k in range(len(l0)) if k not in set(varying)]
            members = []
            for i in ok:
                b = builts[i]
                if signature(b) == sig and all(same_leaf(l0[k], lv) for k, lv in zip(fixed, (solver_leaves(b)[0][k] for k in fixed))):
                    members.append(i)
                else:
                    single.append(i)
            if members:
                t1 = time.perf_counter()
                outs, ginfo = _run_static_group([builts[i] for i in members], varying, max(payload["chunk"], len(members)) if mode == "vmap" else 1, mode == "vmap")
                info.update(ginfo)
                wall = (time.perf_counter() - t1 + t_build) / len(members)
                for i, o in zip(members, outs):
                    if o["converged"]:
                        rows[i] = {"status": "completed", "message": "", "row": o["row"], "iterations": o["iterations"], "path": mode, "wall_s": wall}
                    else:
                        single.append(i)
    else:
        single += [i for i in idx if i in builts]
    for i in sorted(single):
        t1 = time.perf_counter()
        try:
            with _EXCLUSIVE:  # the scene runner's own compiled steps are not inspected
                r = _run_single(builts[i])
        except Exception as err:  # noqa: BLE001 - e.g. equinox runtime errors raised from compiled code
            if interrupts.requested():  # an error the interrupt caused where it landed (a JAX host callback): not the scenario's
                raise KeyboardInterrupt from None
            if isinstance(err, (SceneError, ValueError)):
                r = {"status": "failed", "message": f"{type(err).__name__}: {err}", "row": None, "iterations": 0}
            elif isinstance(err, FloatingPointError):
                r = {"status": "failed", "message": f"non-finite values: {err}", "row": None, "iterations": 0}
            else:
                r = {"status": "failed", "message": f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}", "row": None, "iterations": 0}
        r["path"] = "single"
        r["wall_s"] = time.perf_counter() - t1
        rows[i] = r
    info["wall_s"] = time.perf_counter() - t0
    return {"rows": rows, "info": info}


# ========================================================================================
# Running a sweep
def default_threads() -> int:
    """Chunk threads of an in-process sweep: the usable CPU cores on the CPU backend, one on
    an accelerator (one device: its chunks queue anyway)."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _run_threads(payloads: Sequence[dict], n: int, commit: Callable[[dict], None]) -> None:
    """Run the chunk payloads on ``n`` worker threads (a compiled XLA call releases the GIL,
    so the chunks' solves run on separate cores) and ``commit`` each result in this thread as
    it arrives.  An exception in a worker, in ``commit`` or a KeyboardInterrupt stops the
    workers from starting new chunks and propagates; chunks still running then finish in the
    background (daemon threads) and are discarded: only committed chunks count."""
    todo: queue.Queue = queue.Queue()
    for p in payloads:
        todo.put(p)
    done: queue.Queue = queue.Queue()
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            try:
                p = todo.get_nowait()
            except queue.Empty:
                return
            try:
                done.put(("ok", _run_chunk(p)))
            except BaseException as err:  # noqa: BLE001 - handed to the committing thread
                done.put(("error", err))
                return

    workers = [threading.Thread(target=work, name=f"tissuejax-batch-{k}", daemon=True) for k in range(max(1, min(n, len(payloads))))]
    for w in workers:
        w.start()
    try:
        for _ in range(len(payloads)):
            while True:
                try:
                    kind, res = done.get(timeout=0.25)  # a timeout keeps Ctrl-C responsive
                    break
                except queue.Empty:
                    if not any(w.is_alive() for w in workers) and done.empty():
                        raise RuntimeError("batch: the chunk threads stopped before every chunk was run") from None
            if kind == "error":
                raise res
            commit(res)
    finally:
        stop.set()


def _executor(dask: Any, workers: int | None):
    """(submit(payload) -> future-like, as_completed(futures), close()) for a Dask client."""
    try:
        import distributed
    except ImportError:
        raise ImportError("running a sweep on Dask needs the 'distributed' package: pip install 'tissuejax[dask]' (or pip install \"dask[distributed]\")") from None
    own = []
    if isinstance(dask, distributed.Client):
        client = dask
    elif dask == "local":
        n = workers or os.cpu_count() or 1
        cluster = distributed.LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, env={"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
        )
        client = distributed.Client(cluster)
        own = [client, cluster]
    elif dask == "local-threads":  # in-process workers (tests: no process start-up, shared compile cache)
        cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=workers or 1, processes=False, dashboard_address=None)
        client = distributed.Client(cluster)
        own = [client, cluster]
    else:
        client = distributed.Client(str(dask))

    def close():
        for o in own:
            with contextlib.suppress(Exception):
                o.close()

    return client, distributed.as_completed, close


def run_sweep(
    sweep: Sweep | str | os.PathLike,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    overwrite: bool = False,
    chunk: int | None = None,
    loop: bool = False,
    dask: Any = None,
    workers: int | None = None,
    threads: int | None = None,
    progress: bool = True,
    memory_budget: int | None = None,
    on_chunk: Callable[[int, Mapping[int, dict]], None] | None = None,
) -> dict[str, Any]:
    """Run ``sweep`` (a :class:`Sweep` or a sweep file / built-in name) into the HDF5 file
    ``out`` (schema: :mod:`tissuejax.batch` docstring) and return a summary dict: ``status`` ("completed" |
    "interrupted"), ``n_scenarios``, ``ran`` (scenarios run now), ``skipped`` (finished
    before, with ``resume``), ``completed`` / ``failed`` / ``invalid`` counts over the file,
    ``chunks``, ``chunk`` (the size), ``groups``, ``structural`` (parameters that change
    shapes), ``wall_s``, ``file``.

    ``resume``: continue an existing file of the same sweep (only unfinished rows run);
    ``overwrite``: start afresh; without either an existing file is an error.  ``chunk``:
    scenarios per vmapped call (default the sweep's, else from the memory estimate, see
    :func:`choose_chunk`, with ``memory_budget`` bytes).  ``loop``: run vmappable scenarios one
    by one through the same jitted step (the reference the vmapped path is tested against).
    ``dask``: ``"local"`` (a ``LocalCluster`` of ``workers`` single-threaded processes), a
    scheduler address, or a ``distributed.Client``.  ``threads``: without ``dask``, chunks run
    on this many threads of this process (default :func:`default_threads`: the CPU cores on
    the CPU backend, else 1), committed as they finish.  ``on_chunk(number, rows)`` is called after
    each chunk is committed (an exception it raises stops the sweep like Ctrl-C: what is
    committed stays)."""
    t0 = time.perf_counter()
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep, chunk=chunk)
    chunk = chunk if chunk is not None else sweep.chunk
    if chunk is not None and chunk < 1:
        raise SweepError(f"chunk must be >= 1, got {chunk}")
    path = Path(out)
    if path.exists() and not (resume or overwrite):
        raise SweepError(f"{path} exists; pass --resume to continue it (the same sweep) or --overwrite to start again")
    if resume and path.exists() and not overwrite:
        done = _check_file(path, sweep)
    else:
        if path.exists():
            path.unlink()
        _create_file(path, sweep)
        done = np.zeros(sweep.n_scenarios, bool)
    pending = [i for i in range(sweep.n_scenarios) if not done[i]]
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise SweepError(f"threads must be an integer >= 1, got {threads!r}")
    if dask is not None and threads not in (None, 1):
        raise SweepError("threads runs chunks in this process; on a Dask cluster set the worker processes instead (workers=N, --workers N)")
    n_threads = 1 if dask is not None else (threads or default_threads())
    parts = n_threads
    if dask is not None:
        parts = workers or (os.cpu_count() or 1) if isinstance(dask, str) and dask.startswith("local") else max(1, workers or 1)
    payloads, plan_info = _plan(sweep, pending, chunk, loop, memory_budget, parts)
    status = "completed"
    ran = 0
    chunk_infos: list[dict] = []
    counts = {"failed": 0}

    def commit(res: dict) -> None:
        nonlocal ran
        _commit(path, res["rows"], res["info"]["number"])
        ran += len(res["rows"])
        counts["failed"] += sum(r["status"] != "completed" for r in res["rows"].values())
        chunk_infos.append(res["info"])
        bar.update(len(res["rows"]), failed=counts["failed"])
        if on_chunk is not None:
            on_chunk(res["info"]["number"], res["rows"])

    with output.Progress(len(pending), f"batch {sweep.name}", enabled=progress, unit="scenario") as bar:
        try:
            if dask is None and (n_threads == 1 or len(payloads) <= 1):
                for p in payloads:
                    commit(_run_chunk(p))
            elif dask is None:
                _run_threads(payloads, n_threads, commit)
            else:
                client, as_completed, close = _executor(dask, workers)
                futures = []
                try:
                    futures = [client.submit(_run_chunk, p, pure=False) for p in payloads]
                    for fut in as_completed(futures):
                        commit(fut.result())
                finally:
                    with contextlib.suppress(Exception):
                        client.cancel(futures)
                    close()
        except KeyboardInterrupt:
            interrupts.clear()  # handled here: the committed chunks stay
            status = "interrupted"
    summary = _file_summary(path)
    xla = [c.get("xla_bytes") for c in chunk_infos if c.get("xla_bytes")]
    summary.update(
        {
            "status": status,
            "ran": ran,
            "skipped": int(done.sum()),
            "chunks": len(payloads),
            "chunk": plan_info["chunk"],
            "groups": plan_info["groups"],
            "structural": plan_info["structural"],
            "per_scenario_bytes": plan_info["per_scenario_bytes"],
            "xla_bytes": max(xla) if xla else None,
            "wall_s": round(time.perf_counter() - t0, 3),
            "file": str(path),
            "sweep": sweep.name,
            "dask": None if dask is None else str(dask),
            "threads": n_threads,
        }
    )
    return summary
