"""Benchmark: the topological haptic snapshot build (``tissuejax.haptics.local.build_snapshot``,
kind "topological") on the surfaces of the haptic scenes (thigh_exam, liver_palpation) and of
finer boxes, with a synthetic contact report: the tool's reference point 1 mm closer to the
surface than its radius (10 mm) above the outermost vertex along an axis, force 2 N along
the outward normal.

Usage: python experiments/bench_snapshot.py [--repeats 200] [--boxes 16,32,64]

Prints one JSON object per surface: facets, vertices, build_ms (median over the repeats of
build_snapshot, after one warm-up call that compiles what it needs), topology_s (building the
SurfaceTopology once), planes (of the snapshot), loadavg_1min.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from tissuejax import mesh  # noqa: E402
from tissuejax.haptics import config, local  # noqa: E402


def _case(name: str, tri: np.ndarray, X: np.ndarray, axis: int, repeats: int) -> dict:
    t0 = time.perf_counter()
    topo = local.SurfaceTopology.from_triangles(tri)
    t_topo = time.perf_counter() - t0
    d = np.zeros(3)
    d[axis] = 1.0
    v = int(np.argmax(X @ d))
    x0 = X[v] + d * (0.010 - 0.001)
    rep = local.ContactReport(t=0.0, x_tool=x0, force=2.0 * d, stiffness=400.0, gap=-0.001, normal=d, surface_x=X)
    snap = local.build_snapshot("topological", rep, seq=1, t_wall=0.0, rate=60.0, k=400.0, topology=topo)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        local.build_snapshot("topological", rep, seq=1, t_wall=0.0, rate=60.0, k=400.0, topology=topo)
        ts.append(time.perf_counter() - t0)
    return {
        "surface": name,
        "facets": int(tri.shape[0]),
        "vertices": int(X.shape[0]),
        "build_ms": round(1e3 * float(np.median(ts)), 4),
        "topology_s": round(t_topo, 4),
        "planes": int(snap.normals.shape[0]),
        "colliding_facet": int(snap.facets[0]),
        "loadavg_1min": os.getloadavg()[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--boxes", default="16,32,64")
    a = ap.parse_args()
    for name, axis in (("thigh_exam", 0), ("liver_palpation", 2)):
        ad = config.make_physics(config.load_haptic_scene(name))
        X = np.asarray(ad.built.mesh.nodes)[np.unique(ad.built.mesh.surface)]
        print(json.dumps(_case(name, ad.topology.triangles, X, axis, a.repeats)), flush=True)
    for n in (int(s) for s in a.boxes.split(",") if s):
        m = mesh.box(n, n, max(1, n // 2), size=(0.12, 0.12, 0.06))
        ids = np.unique(m.surface)
        remap = -np.ones(m.n_nodes, np.int64)
        remap[ids] = np.arange(ids.size)
        print(json.dumps(_case(f"box{n}", remap[m.surface], np.asarray(m.nodes)[ids], 2, max(10, a.repeats // 4))), flush=True)


if __name__ == "__main__":
    main()
