"""Planning a sweep: which PyTree leaves of a scenario vary and which scenarios share one
compiled call (signatures, vmappability), the memory estimate and chunk size
(:func:`scenario_bytes`, :func:`choose_chunk`), chunks of similar scenarios
(:func:`similar_order`) and the chunk payloads (:func:`_plan`)."""

from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import jax
import numpy as np

from .. import scene as sc
from ..precision import x64_enabled
from ..scene import SceneError, SolverError
from .sweep import Sweep, parse_scenario, toml_literal

#: chunk size limits of the automatic choice: on accelerators, and on the CPU backend where a
#: larger chunk only waits longer for its slowest member (small slab sweep, seconds per
#: scenario, each run on a differently loaded machine: chunks 2 / 4 / 8 1.03 / 1.22 / 1.37;
#: chunk 16 1.50 with the loop at 0.36; chunk 64 2.44)
MAX_CHUNK = 64
MAX_CHUNK_CPU = 8


def _max_chunk() -> int:
    """The automatic chunk cap for the default JAX backend."""
    return MAX_CHUNK_CPU if jax.default_backend() == "cpu" else MAX_CHUNK


#: default memory budget cap [bytes]
MAX_BUDGET = 2 * 1024**3


# ========================================================================================
# Scenario structure: which PyTree leaves vary, which scenarios share a compiled function
def _solver_data(built: sc.Built) -> tuple:
    return (built.system, built.drive, built.params, built.amg, built.plan)


def solver_leaves(built: sc.Built) -> tuple[list, Any]:
    """(leaves, treedef) of a built scenario's solver data (system, drive, params, amg, plan)."""
    return jax.tree_util.tree_flatten(_solver_data(built))


def solve_points(scene: sc.Scene) -> tuple[tuple[tuple[float, float], ...], tuple[float, float], tuple[bool, ...], bool]:
    """The (t, s) points a static/quasistatic run solves, its start point, which points are
    frames, and whether the rest state is a frame (as :func:`tissuejax.scene.run_scene`)."""
    s = scene.solver
    if scene.kind == "static":
        pts = tuple((k / s.load_steps, k / s.load_steps) for k in range(1, s.load_steps + 1))
        return pts, (0.0, 0.0), (True,) * len(pts), True
    times = list(s.times) if s.times else list(np.linspace(0.0, s.duration, s.n_steps + 1))
    first = [(float(times[0]), k / s.load_steps) for k in range(1, s.load_steps + 1)]
    pts = tuple(first + [(float(t), 1.0) for t in times[1:]])
    return pts, (float(times[0]), 0.0), (False,) * (len(first) - 1) + (True,) * len(times), False


def signature(built: sc.Built) -> tuple:
    """What must agree for two scenarios to share one vmapped call: the PyTree structure and
    leaf shapes, the solver options, the number of points, frames, tools and probes."""
    leaves, treedef = solver_leaves(built)
    scene = built.scene
    pts, _, rec, rest = solve_points(scene)
    return (
        treedef,
        tuple((np.shape(l), dtype_str(l)) for l in leaves),
        scene.solver.newton,
        scene.kind,
        len(pts),
        rec,
        rest,
        scene.output.every,
        tuple((t.name, t.nodes.tobytes(), np.asarray(t.weights).tobytes(), None if t.direction is None else t.direction.tobytes(), t.start.tobytes()) for t in built.tools),
        tuple((p.name, p.type, None if p.nodes is None else p.nodes.tobytes(), p.component, p.term) for p in built.probes),
        built.mesh.nodes.tobytes(),
    )


def dtype_str(a: Any) -> str:
    """The NumPy dtype string (e.g. ``'<f8'``) of an array or array-like leaf."""
    d = getattr(a, "dtype", None)
    return np.dtype(d if d is not None else np.asarray(a).dtype).str


def same_leaf(a: Any, b: Any) -> bool:
    """Whether two leaves agree in shape, dtype and values (NaN equal to NaN)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))


def is_vmappable(scene: sc.Scene) -> bool:
    """Whether the scene runs on the vmapped static path (solver ``"static"``)."""
    return scene.solver.type == "static"


# ========================================================================================
# Chunk size: the memory estimate of one scenario and the memory budget
def scenario_bytes(built: sc.Built, varying: Sequence[int] = ()) -> int:
    """Estimated working set of one scenario's Newton solve [bytes] (:mod:`tissuejax.batch` docstring):
    8 · (2 Σ E (3k)² + 27 B + 120 N) plus the varying leaves."""
    system = built.system
    N = system.n_nodes
    elem = 0
    for b, spec in zip(system.bodies, system.specs):
        if spec.hessian is not None:
            conn = getattr(b, "tets", None)
            if conn is None and isinstance(b, Mapping) and "nodes" in b:
                elem += int(np.shape(b["nodes"])[0]) * 9
            elif conn is not None:
                k = int(np.shape(conn)[1])
                elem += int(np.shape(conn)[0]) * (3 * k) ** 2
    B = 0
    if system.pattern is not None:
        B = int(np.shape(system.pattern.row)[0]) if hasattr(system.pattern, "row") else 0
    leaves, _ = solver_leaves(built)
    vary = sum(np.asarray(leaves[i]).nbytes for i in varying)
    return int(8 * (2 * elem + 27 * B + 120 * N) + vary)


def _available_memory() -> int:
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        try:
            return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            return 4 * 1024**3


def choose_chunk(per_scenario: int, n: int, budget: int | None = None, max_chunk: int | None = None) -> int:
    """Scenarios per vmapped call: the most that fit ``budget`` bytes (default a quarter of
    the available memory, at most 2 GiB) at ``per_scenario`` bytes each, at most ``max_chunk``
    (default :data:`MAX_CHUNK_CPU` on the CPU backend, :data:`MAX_CHUNK` otherwise) and at
    most ``n`` (the scenarios to run)."""
    max_chunk = _max_chunk() if max_chunk is None else max_chunk
    if budget is None:
        budget = min(_available_memory() // 4, MAX_BUDGET)
    fit = max(1, int(budget // max(per_scenario, 1)))
    return int(max(1, min(fit, max_chunk, n)))


# ========================================================================================
# The chunk payload: what one chunk (the unit of work, of commits and of Dask tasks) carries
def _chunk_payload(sweep: Sweep, indices: Sequence[int], mode: str, chunk: int, varying: tuple[int, ...] | None, number: int) -> dict:
    return {
        "scene_text": sweep.scene_text,
        "scene_base": sweep.scene_base,
        "scene_name": sweep.scene_name,
        "common": list(sweep.common),
        "indices": [int(i) for i in indices],
        "overrides": [list(sweep.overrides(i)) for i in indices],
        "mode": mode,
        "chunk": int(chunk),
        "varying": None if varying is None else [int(v) for v in varying],
        "number": int(number),
        "x64": x64_enabled(),  # a Dask worker process computes in the precision of the caller
    }


# ========================================================================================
# Planning: groups of scenarios that share a compiled call, and their chunks
def _plan(sweep: Sweep, pending: Sequence[int], chunk: int | None, loop: bool, budget: int | None, parts: int = 1) -> tuple[list[dict], dict]:
    """Split the pending scenarios into chunk payloads.  Structural parameters (those whose
    change alters the PyTree signature) define groups; within a group the leaves that vary
    are found by building one scenario per parameter that differs from the group's first."""
    plan_info: dict[str, Any] = {"groups": 0, "chunk": None, "per_scenario_bytes": None, "structural": []}
    if not pending:
        return [], plan_info
    pending = list(pending)
    cache: dict[tuple, Any] = {}

    def build(values: tuple) -> sc.Built | None:
        ov = tuple(f"{p.key}={toml_literal(v)}" for p, v in zip(sweep.parameters, values))
        if ov not in cache:
            try:
                cache[ov] = sc.build(parse_scenario(sweep.scene_text, sweep.scene_base, sweep.scene_name, sweep.common + ov))
            except (SceneError, SolverError):
                cache[ov] = None
        return cache[ov]

    # which parameters are structural: compare the signature after changing one parameter.
    # The comparisons use every scenario of the sweep (not only the pending ones), so a
    # resumed sweep finds the same groups and varying leaves (and reuses compiled calls).
    everyone = list(range(sweep.n_scenarios))
    base_v = sweep.values[pending[0]]
    base = None
    for i in [pending[0]] + everyone:
        base = build(sweep.values[i])
        if base is not None:
            base_v = sweep.values[i]
            break
    structural: list[int] = []
    if base is None or not is_vmappable(base.scene):
        groups: dict[tuple, list[int]] = {(): everyone}
        vmappable = False
    else:
        vmappable = True
        sig0 = signature(base)
        for k in range(len(sweep.parameters)):
            other = next((sweep.values[i] for i in everyone if toml_literal(sweep.values[i][k]) != toml_literal(base_v[k])), None)
            if other is None:
                continue
            b = build(base_v[:k] + (other[k],) + base_v[k + 1 :])
            if b is None or signature(b) != sig0:
                structural.append(k)
        groups = {}
        for i in everyone:
            groups.setdefault(tuple(toml_literal(sweep.values[i][k]) for k in structural), []).append(i)
    todo = set(pending)
    plan_info["structural"] = [sweep.parameters[k].name for k in structural]
    plan_info["groups"] = len(groups)
    payloads: list[dict] = []
    number = 0
    for group in groups.values():
        members = [i for i in group if i in todo]
        if not members:
            continue
        varying: tuple[int, ...] | None = None
        size = 1
        if vmappable:
            ref_v = sweep.values[group[0]]
            ref = build(ref_v)
            if ref is not None and is_vmappable(ref.scene):
                l0 = solver_leaves(ref)[0]
                vset: set[int] = set()
                for k in range(len(sweep.parameters)):
                    if k in structural:
                        continue
                    other = next((sweep.values[i] for i in group if toml_literal(sweep.values[i][k]) != toml_literal(ref_v[k])), None)
                    if other is None:
                        continue
                    b = build(ref_v[:k] + (other[k],) + ref_v[k + 1 :])
                    if b is None or signature(b) != signature(ref):
                        continue
                    lb = solver_leaves(b)[0]
                    vset.update(j for j in range(len(l0)) if not same_leaf(l0[j], lb[j]))
                varying = tuple(sorted(vset))
                per = scenario_bytes(ref, varying)
                # sized on the whole group (not the pending part) so a resumed sweep reuses
                # the compiled call; with several workers, at least one chunk per worker
                size = chunk if chunk is not None else choose_chunk(per, -(-len(group) // max(parts, 1)), budget)
                plan_info["per_scenario_bytes"] = per
                plan_info["chunk"] = size if plan_info["chunk"] is None else max(plan_info["chunk"], size)
        mode = "loop" if (loop and varying is not None) else ("vmap" if varying is not None else "single")
        if mode == "single":
            size = max(1, min(chunk or 8, -(-len(members) // max(parts, 1))))
            parts_of = [members[s : s + size] for s in range(0, len(members), size)]
        else:
            # chunks of similar scenarios (a chunk iterates until its slowest member has
            # converged), cut from the whole group so a resumed sweep re-forms the same chunks
            order = [group[j] for j in similar_order([sweep.values[i] for i in group], [k for k in range(len(sweep.parameters)) if k not in structural], size)]
            parts_of = [[i for i in order[s : s + size] if i in todo] for s in range(0, len(order), size)]
        for part in parts_of:
            if part:
                payloads.append(_chunk_payload(sweep, part, mode, size, varying, number))
                number += 1
    cache.clear()
    return payloads, plan_info


def _ranks(column: Sequence[Any]) -> np.ndarray:
    """Each value's rank among the distinct values of ``column``, scaled to [0, 1] (numbers
    by value, anything else by its TOML text)."""
    try:
        keys = np.asarray([float(v) for v in column])
    except (TypeError, ValueError):
        keys = np.asarray([toml_literal(v) for v in column])
    distinct, inverse = np.unique(keys, return_inverse=True)
    return inverse.reshape(-1) / max(distinct.size - 1, 1)


def similar_order(values: Sequence[tuple], dims: Sequence[int], size: int) -> list[int]:
    """An order of the scenarios ``values`` (one tuple of parameter values each) whose
    consecutive runs of ``size`` are chunks of similar scenarios: a k-d split of the
    parameters' ranks (over ``dims``), each time along the parameter whose ranks spread most,
    at a multiple of ``size`` near the middle, down to groups of ``size``.

    Under ``vmap`` a chunk runs until its slowest member has converged (Newton, CG, line
    search), so mixing easy and hard scenarios makes the easy ones wait; on the example slab
    sweep (64 random materials, chunks of 8) chunks in index order took 212 ms per scenario,
    k-d chunks 188 ms, and 8 copies of one scenario (no waiting at all) 177 ms."""
    n = len(values)
    if size <= 1 or n <= size or not dims:
        return list(range(n))
    R = np.column_stack([_ranks([v[k] for v in values]) for k in dims])

    def split(idx: np.ndarray) -> list[int]:
        if idx.size <= size:
            return idx.tolist()
        spread = np.ptp(R[idx], axis=0)
        if not np.any(spread > 0):
            return idx.tolist()
        d = int(np.argmax(spread))
        o = idx[np.argsort(R[idx, d], kind="stable")]
        h = size * max(1, int(round(idx.size / (2 * size))))  # < idx.size since idx.size > size
        return split(o[:h]) + split(o[h:])

    return split(np.arange(n))
