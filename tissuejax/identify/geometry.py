r"""Geometry for identification: probes as rigid tools at a site pose, a graded thigh *sector*
mesh for per-site FEM solves, a structured cylinder surface for the mass-spring thigh network,
and angular interpolation of per-site parameters around the thigh axis.

Why a sector.  Pressing a probe into one site of a thigh deforms only a neighbourhood of it.
The thigh of :func:`tissuejax.mesh.thigh` is axisymmetric apart from its material, so every
site sees the same geometry rotated: one sector mesh (polar angle |θ| ≤ Θ about the site,
|z − z_site| ≤ Z, between the femur surface and the skin), graded toward the contact, serves
every site, with each site's material field evaluated at the rotated element angles.  Its cut
faces are clamped (a far-field approximation whose effect shrinks with Θ and Z; the data
generator uses a larger, finer sector than the fitted model).
"""

from __future__ import annotations

import math

import numpy as np
import jax.numpy as jnp

from .. import tools
from ..mesh import Mesh, SurfaceMesh, box
from .recording import Probe, RecordingError

__all__ = ["probe_tool", "thigh_sector", "outer_surface_areas", "cylinder_surface", "cylinder_patch", "angle_weights", "site_angle", "rotation_z"]


def probe_tool(probe: Probe, contact_point, direction, axis, depth, *, height=None):
    """The rigid tool of ``probe`` pressed ``depth`` [m] along the unit ``direction`` from the
    pose where it touches ``contact_point`` (jnp arrays; differentiable in all of them).

    sphere: centre c = p + (δ − R) d; flat punch: face centre p + δ d, normal d, height
    ``height`` [m] (default R); echographic: capsule of radius W/2 around the segment
    c ± ((L − W)/2) a, c = p + (δ − W/2) d; platen: plane through p + δ d with normal d (the
    specimen lies on the side d points to).  The LEM model's tools
    (:func:`tissuejax.identify.lem_model.lem_tool`) are these, except the echographic probe."""
    p, d, a = contact_point, direction, axis
    if probe.kind == "sphere":
        return tools.Sphere(p + (depth - probe.radius) * d, jnp.asarray(probe.radius, p.dtype))
    if probe.kind == "flat_punch":
        h = probe.radius if height is None else height
        return tools.FlatPunch(p + depth * d, d, jnp.asarray(probe.radius, p.dtype), jnp.asarray(h, p.dtype))
    if probe.kind == "echographic":
        r = 0.5 * probe.width
        h = 0.5 * (probe.length - probe.width)
        c = p + (depth - r) * d
        if h <= 0:
            return tools.Sphere(c, jnp.asarray(r, p.dtype))
        return tools.Capsule(c - h * a, c + h * a, jnp.asarray(r, p.dtype))
    if probe.kind == "platen":
        return tools.Plane(p + depth * d, d)
    raise RecordingError(f"probe.kind: no tool for {probe.kind!r}")


def _graded(n: int, half: float, beta: float) -> np.ndarray:
    """n+1 symmetric levels on [−half, half], finer near 0: half·sinh(β u)/sinh(β), u uniform."""
    u = np.linspace(-1.0, 1.0, n + 1)
    return half * (u if beta == 0 else np.sinh(beta * u) / np.sinh(beta))


def thigh_sector(
    bone_radius: float = 0.015,
    outer_radius: float = 0.075,
    skin_thickness: float = 0.002,
    half_angle: float = np.deg2rad(40.0),
    half_length: float = 0.045,
    n_r: int = 6,
    n_theta: int = 16,
    n_z: int = 12,
    n_skin: int = 1,
    radial_ratio: float = 1.35,
    grading: float = 1.5,
) -> Mesh:
    """A graded sector of the thigh annulus around the site at polar angle 0, z = 0.

    Nodes (r cos θ, r sin θ, z): r from the femur (``bone_radius``) to the skin in ``n_r``
    tissue cells whose thickness shrinks toward the skin by ``radial_ratio`` per cell, then
    ``n_skin`` cells of skin; θ ∈ [−Θ, Θ] and z ∈ [−Z, Z] in ``n_theta`` / ``n_z`` cells
    graded toward 0 (sinh map, strength ``grading``).  Regions ``tissue`` (0) and ``skin`` (1);
    node sets ``bone_surface`` (r = bone), ``skin`` (r = outer), ``cut`` (θ = ±Θ or z = ±Z),
    ``fixed`` (bone surface ∪ cut faces)."""
    if not (0 < bone_radius < outer_radius - skin_thickness):
        raise RecordingError(f"thigh sector: need 0 < bone_radius < outer_radius − skin_thickness, got {bone_radius}, {outer_radius}, {skin_thickness}")
    r_in = outer_radius - skin_thickness
    g = radial_ratio ** np.arange(n_r)[::-1]
    r_t = bone_radius + (r_in - bone_radius) * np.concatenate([[0.0], np.cumsum(g) / g.sum()])
    r_levels = r_t if skin_thickness <= 0 or n_skin == 0 else np.concatenate([r_t, r_in + skin_thickness * np.arange(1, n_skin + 1) / n_skin])
    th = _graded(n_theta, half_angle, grading)
    zz = _graded(n_z, half_length, grading)
    nr = r_levels.size - 1
    base = box(nr, n_theta, n_z)
    idx = np.rint(base.nodes * np.array([nr, n_theta, n_z])).astype(int)
    R, T, Z = r_levels[idx[:, 0]], th[idx[:, 1]], zz[idx[:, 2]]
    nodes = np.stack([R * np.cos(T), R * np.sin(T), Z], axis=1)
    cent_i = idx[base.tets].mean(axis=1)[:, 0]  # radial lattice coordinate of each tet centroid
    skin = cent_i > (n_r if skin_thickness > 0 else np.inf)
    regions = skin.astype(int)
    sets = {
        "bone_surface": np.nonzero(idx[:, 0] == 0)[0],
        "skin": np.nonzero(idx[:, 0] == nr)[0],
        "cut": np.nonzero((idx[:, 1] == 0) | (idx[:, 1] == n_theta) | (idx[:, 2] == 0) | (idx[:, 2] == n_z))[0],
    }
    sets["fixed"] = np.union1d(sets["bone_surface"], sets["cut"])
    return Mesh.from_tets(nodes, base.tets, regions=regions, region_names=("tissue", "skin"), node_sets=sets)


def outer_surface_areas(mesh: Mesh, node_set: str = "skin") -> tuple[np.ndarray, np.ndarray]:
    """(nodes, lumped areas [m²]) of the boundary triangles whose three nodes lie in
    ``node_set`` (the skin only — not the cut faces): the contact candidates and weights."""
    inset = np.zeros(mesh.n_nodes, bool)
    inset[mesh.node_sets[node_set]] = True
    tri = mesh.surface[np.all(inset[mesh.surface], axis=1)]
    X = mesh.nodes
    a = 0.5 * np.linalg.norm(np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]]), axis=1)
    w = np.zeros(mesh.n_nodes)
    for k in range(3):
        np.add.at(w, tri[:, k], a / 3.0)
    nodes = np.unique(tri)
    return nodes, w[nodes]


def cylinder_surface(radius: float, length: float, n_theta: int, n_z: int, z0: float = 0.0) -> SurfaceMesh:
    """A closed-around (periodic in θ), open-ended cylinder surface along z: n_theta × (n_z+1)
    nodes at uniform angles θ_j = 2πj/n_theta and heights z0 + length·k/n_z, two triangles per
    quad, counter-clockwise seen from outside."""
    th = 2 * np.pi * np.arange(n_theta) / n_theta
    z = z0 + length * np.arange(n_z + 1) / n_z
    T, Zg = np.meshgrid(th, z, indexing="ij")
    nodes = np.stack([radius * np.cos(T).ravel(), radius * np.sin(T).ravel(), Zg.ravel()], axis=1)
    nid = lambda j, k: (j % n_theta) * (n_z + 1) + k  # noqa: E731
    tris = []
    for j in range(n_theta):
        for k in range(n_z):
            a, b, c, d = nid(j, k), nid(j + 1, k), nid(j + 1, k + 1), nid(j, k + 1)
            tris += [(a, b, c), (a, c, d)]
    return SurfaceMesh.from_triangles(nodes, np.asarray(tris))


def cylinder_patch(radius: float, half_angle: float, half_length: float, n_theta: int, n_z: int) -> SurfaceMesh:
    """A patch θ ∈ [−Θ, Θ], z ∈ [−Z, Z] of a cylinder surface about the z axis (n_theta × n_z
    quads, two triangles each, counter-clockwise seen from outside); node (j, k) has index
    j·(n_z+1) + k."""
    th = np.linspace(-half_angle, half_angle, n_theta + 1)
    z = np.linspace(-half_length, half_length, n_z + 1)
    T, Zg = np.meshgrid(th, z, indexing="ij")
    nodes = np.stack([radius * np.cos(T).ravel(), radius * np.sin(T).ravel(), Zg.ravel()], axis=1)
    nid = lambda j, k: j * (n_z + 1) + k  # noqa: E731
    tris = []
    for j in range(n_theta):
        for k in range(n_z):
            a, b, c, d = nid(j, k), nid(j + 1, k), nid(j + 1, k + 1), nid(j, k + 1)
            tris += [(a, b, c), (a, c, d)]
    return SurfaceMesh.from_triangles(nodes, np.asarray(tris))


def rotation_z(phi: float) -> np.ndarray:
    """The rotation R_z(φ) (3, 3) by φ [rad] about the z axis (the thigh axis):
    rows (cos φ, −sin φ, 0), (sin φ, cos φ, 0), (0, 0, 1)."""
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def site_angle(point, axis_point=(0.0, 0.0, 0.0), axis_dir=(0.0, 0.0, 1.0)) -> float:
    """Polar angle [rad] of ``point`` about the thigh axis (x toward θ = 0)."""
    a = np.asarray(axis_dir, float)
    a /= np.linalg.norm(a)
    rel = np.asarray(point, float) - np.asarray(axis_point, float)
    rad = rel - (rel @ a) * a
    e1 = np.array([1.0, 0.0, 0.0]) - a[0] * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return float(np.arctan2(rad @ e2, rad @ e1))


def angle_weights(angles: np.ndarray, site_angles: np.ndarray) -> np.ndarray:
    """Periodic piecewise-linear interpolation weights W (M, S) from S site angles [rad] to M
    angles: a parameter field p(θ) = W @ p_sites, exact at the sites, linear in angle between
    circumferential neighbours (one site: constant)."""
    angles = np.mod(np.asarray(angles, float), 2 * np.pi)
    sa = np.mod(np.asarray(site_angles, float), 2 * np.pi)
    S = sa.size
    W = np.zeros((angles.size, S))
    if S == 1:
        W[:] = 1.0
        return W
    order = np.argsort(sa)
    s_sorted = sa[order]
    ext = np.concatenate([s_sorted, [s_sorted[0] + 2 * np.pi]])
    for m, th in enumerate(angles):
        t = th if th >= s_sorted[0] else th + 2 * np.pi
        k = min(int(np.searchsorted(ext, t, side="right")) - 1, S - 1)
        k = max(k, 0)
        span = ext[k + 1] - ext[k]
        f = (t - ext[k]) / span
        W[m, order[k]] += 1.0 - f
        W[m, order[(k + 1) % S]] += f
    return W
