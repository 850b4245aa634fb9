r"""The fixed scenes of the error-against-run-time study, built for any model and resolution.

Each scene is a scene dictionary (the TOML schema of :mod:`tissuejax.scene`) passed through
:func:`tissuejax.scene.parse_scene` and :func:`tissuejax.scene.build`, so the study measures the
same systems the ``tissuejax run`` command solves.  Three scenes (SI units):

``beam_sag``
    BENCHMARKS.md S1: cantilever 0.10 × 0.02 × 0.02 m, E = 50 kPa, ν = 0.45, ρ = 1000 kg/m³,
    clamped at x = 0, gravity 9.81 m/s² along −z.  Observable: the tip deflection (mean
    z-displacement of the nodes at x = L) [m]; reference −0.0514 m (jax-fem, classic
    neo-Hookean, r2).
``slab_sphere``
    the built-in ``slab_indentation`` scene held at its deepest point: a rigid sphere
    (R = 5 mm) pressed 2 mm into a 30 × 30 mm two-layer slab (18 mm tissue E = 10 kPa under a
    2 mm skin E = 100 kPa, ν = 0.45, bottom fixed).  Observable: the indentation force
    −R·d [N] (R the reaction on the tool, d the pressing direction).
``thigh_probe``
    the built-in ``thigh_probe`` scene held at its deepest point: a capsule probe (radius
    10 mm, length 40 mm) pressed 10 mm into a thigh-like cylinder (rigid femur r = 15 mm held,
    tissue to r = 75 mm E = 20 kPa, 2 mm skin E = 100 kPa, ν = 0.45).  Observable: the probe
    force [N].

Models (:data:`MODELS`): ``ms_linear`` (a spring on every mesh edge, the seed's relative
law, k = E·l0² [N], i.e. k_s = E·l0 [N/m] — the project's default calibration),
``ms_nonlinear`` (the same springs with the hyperbolic law t = k_s ΔL/(1 − |ΔL|/Δmax),
k_s = E·l0, Δmax = 0.5 l0: stiffening as an edge approaches half or double its length), and
the FEM laws ``fem_linear``, ``fem_stvk``, ``fem_corotational``, ``fem_neohookean`` (classic,
the reference law) and ``fem_stable_neohookean``.  Per-region moduli of the spring models are
averaged over the tetrahedra around each edge.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import scene as tscene
from .. import tools
from ..models import springs

__all__ = ["MODELS", "SCENES", "RESOLUTIONS", "Problem", "make_problem", "scene_dict", "observable", "edge_moduli"]

MODELS: dict[str, tuple[str, str]] = {
    "ms_linear": ("springs", "relative"),
    "ms_nonlinear": ("springs", "hyperbolic"),
    "fem_linear": ("fem", "linear"),
    "fem_stvk": ("fem", "stvk"),
    "fem_corotational": ("fem", "corotational"),
    "fem_neohookean": ("fem", "neohookean"),
    "fem_stable_neohookean": ("fem", "stable_neohookean"),
}
"""model name → (scene body model, law)."""

SCENES = ("beam_sag", "slab_sphere", "thigh_probe")

RESOLUTIONS: dict[str, dict[str, Any]] = {
    # beam: cells (nx, ny, nz); BENCHMARKS base = 20x4x4, r2 = 40x8x8
    "beam_sag": {"tiny": (10, 2, 2), "coarse": (10, 2, 2), "base": (20, 4, 4), "ref": (40, 8, 8)},
    # slab: (n_xy, tissue cells, skin cells); the built-in scene is (12, 4, 1)
    "slab_sphere": {"tiny": (6, 2, 1), "coarse": (8, 3, 1), "base": (12, 4, 1), "ref": (16, 6, 2)},
    # thigh: (n_core, n_tissue, n_z); the built-in scene is (4, 3, 10)
    "thigh_probe": {"tiny": (3, 2, 6), "coarse": (3, 2, 8), "base": (4, 3, 10), "ref": (5, 4, 12)},
}
"""scene → resolution label → mesh parameters.  ``ref`` is the reference resolution."""

SLAB_DEPTH = 0.002  # m
THIGH_DEPTH = 0.010  # m


def scene_dict(scene: str, res: Any, model: str = "fem_neohookean") -> dict:
    """The scene description (TOML schema of :mod:`tissuejax.scene`) of ``scene`` at mesh
    parameters ``res`` for ``model``; spring moduli are set afterwards by :func:`make_problem`."""
    kind, law = MODELS[model]
    body: dict[str, Any] = {"name": "tissue", "model": kind, "law": law}
    if kind == "springs":
        body["springs"] = {"k": 1.0, **({"dmax": 1.0} if law == "hyperbolic" else {})}  # placeholders
    if scene == "beam_sag":
        body["mesh"] = {"generator": "beam", "res": list(res)}
        body["material"] = {"E": 50e3, "nu": 0.45, "rho": 1000.0}
        return {
            "scene": {"name": "beam_sag", "kind": "static"},
            "body": [body],
            "constraint": [{"type": "fixed", "nodes": "clamp"}],
            "gravity": {"g": [0.0, 0.0, -9.81]},
            "solver": {"type": "static"},
        }
    if scene == "slab_sphere":
        nxy, nt, ns = res
        body["mesh"] = {
            "generator": "layered_slab",
            "size_xy": [0.03, 0.03],
            "n_xy": [nxy, nxy],
            "layers": [{"name": "tissue", "thickness": 0.018, "cells": nt}, {"name": "skin", "thickness": 0.002, "cells": ns}],
        }
        body["material"] = {"nu": 0.45, "rho": 1050.0, "regions": {"tissue": {"E": 10e3}, "skin": {"E": 100e3}}}
        return {
            "scene": {"name": "slab_sphere", "kind": "quasistatic"},
            "body": [body],
            "constraint": [{"type": "fixed", "nodes": "bottom"}],
            "tool": [
                {
                    "name": "sphere",
                    "shape": "sphere",
                    "radius": 0.005,
                    "contact": {"stiffness": 3e8, "eps": 5e-5, "area_weighted": True},
                    "trajectory": {"type": "indent", "start": [0.015, 0.015, 0.025], "direction": [0.0, 0.0, -1.0], "depth": SLAB_DEPTH, "t_load": 1.0, "t_unload": 0.0},
                }
            ],
            "solver": {"type": "static"},
        }
    if scene == "thigh_probe":
        nc, ntis, nz = res
        body["mesh"] = {"generator": "thigh", "bone_radius": 0.015, "outer_radius": 0.075, "length": 0.10, "skin_thickness": 0.002, "n_core": nc, "n_tissue": ntis, "n_z": nz, "include_bone": False}
        body["material"] = {"nu": 0.45, "rho": 1050.0, "regions": {"tissue": {"E": 20e3}, "skin": {"E": 100e3}}}
        return {
            "scene": {"name": "thigh_probe", "kind": "quasistatic"},
            "body": [body],
            "constraint": [{"type": "fixed", "nodes": "bone"}],
            "tool": [
                {
                    "name": "probe",
                    "shape": "capsule",
                    "radius": 0.010,
                    "length": 0.040,
                    "axis": [0.0, 1.0, 0.0],
                    "contact": {"stiffness": 1e8, "eps": 2e-4},
                    "trajectory": {"type": "indent", "start": [0.085, 0.0, 0.05], "direction": [-1.0, 0.0, 0.0], "depth": THIGH_DEPTH, "t_load": 1.0, "t_unload": 0.0},
                }
            ],
            "solver": {"type": "static"},
        }
    raise ValueError(f"unknown study scene {scene!r}; scenes: {list(SCENES)}")


def edge_moduli(mesh, E_tet: np.ndarray) -> np.ndarray:
    """Young's modulus per mesh edge [Pa]: the mean of ``E_tet`` (T,) over the tetrahedra that
    contain the edge (``mesh.edges`` order)."""
    tets = np.asarray(mesh.tets)
    pairs = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
    e = np.sort(tets[:, pairs].reshape(-1, 2), axis=1)
    edges = np.sort(np.asarray(mesh.edges), axis=1)
    n = int(tets.max()) + 1
    key_all = e[:, 0].astype(np.int64) * n + e[:, 1]
    key = edges[:, 0].astype(np.int64) * n + edges[:, 1]
    order = np.argsort(key)
    idx = order[np.searchsorted(key[order], key_all)]
    s = np.zeros(edges.shape[0])
    c = np.zeros(edges.shape[0])
    np.add.at(s, idx, np.repeat(E_tet, 6))
    np.add.at(c, idx, 1.0)
    if np.any(c == 0):
        raise ValueError("an edge belongs to no tetrahedron; the mesh edges do not match its tets")
    return s / c


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """One scene × model × resolution, built.

    ``built`` (:class:`tissuejax.scene.Built`): system, params (full load, tool at its start),
    drive (the tool trajectory reaches full depth at t = 1 and holds), x_rest.  ``volume`` (N,)
    lumped nodal volumes [m³] (weights of the discrete L2 norm).  ``tool`` the BuiltTool or None."""

    scene: str
    model: str
    res: str
    built: Any
    volume: np.ndarray
    tool: Any

    @property
    def n_nodes(self) -> int:
        return int(self.built.x_rest.shape[0])

    @property
    def mesh(self):
        return self.built.mesh

    def params_at(self, frac: float):
        """Parameters at the fraction ``frac`` ∈ [0, 1] of the load path (gravity × frac, the
        tool at frac × its depth)."""
        return self.built.params_at(frac, frac)

    def final_params(self):
        return self.built.params_at(1.0, 1.0)


def make_problem(scene: str, model: str, res: str | tuple, *, dtype=None) -> Problem:
    """Build ``scene`` (:data:`SCENES`) for ``model`` (:data:`MODELS`) at resolution label
    ``res`` (a key of :data:`RESOLUTIONS` [scene]) or explicit mesh parameters."""
    if model not in MODELS:
        raise ValueError(f"unknown study model {model!r}; models: {list(MODELS)}")
    label = res if isinstance(res, str) else "x".join(map(str, res))
    mesh_par = RESOLUTIONS[scene][res] if isinstance(res, str) else tuple(res)
    raw = scene_dict(scene, mesh_par, model)
    built = tscene.build(tscene.parse_scene(raw, default_name=scene))
    kind, law = MODELS[model]
    if kind == "springs":
        mesh = built.mesh
        mat = raw["body"][0]["material"]
        if "regions" in mat:
            table = np.asarray([mat["regions"].get(r, {}).get("E", np.nan) for r in mesh.region_names])
            E_tet = table[mesh.regions]
        else:
            E_tet = np.full(mesh.n_tets, mat["E"])
        body = built.system.bodies[0]
        l0 = np.asarray(body.rest)
        E_edge = edge_moduli(mesh, E_tet)
        if law == "relative":
            p = springs.make_params(body, k=springs.rigidity_from_modulus(body, E_edge))  # [N]: t = k ΔL/l0
        else:
            p = springs.make_params(body, k=E_edge * l0, dmax=0.5 * l0)  # [N/m], [m]
        params = dict(built.params)
        params["tissue"] = jax.tree.map(lambda a: jnp.asarray(a, built.x_rest.dtype), p)
        built = dataclasses.replace(built, params=params)
    tool = built.tools[0] if built.tools else None
    return Problem(scene=scene, model=model, res=label, built=built, volume=built.mesh.lumped(), tool=tool)


def observable(problem: Problem, x) -> float:
    """The scene's scalar output at positions x (N,3): the beam tip deflection [m], or the
    indentation force −R·d [N] on the tool at full depth."""
    X = np.asarray(problem.built.x_rest)
    x = np.asarray(x)
    if problem.tool is None:
        tip = problem.mesh.node_sets["tip"]
        return float(np.mean(x[tip, 2] - X[tip, 2]))
    p = problem.final_params()[problem.tool.name]
    R = tools.reaction_force(jnp.asarray(x), p["tool"], p, nodes=jnp.asarray(problem.tool.nodes), weights=jnp.asarray(problem.tool.weights))
    return float(-np.dot(np.asarray(R), problem.tool.direction))
