"""Rigid sphere indenting a thick linear-elastic block: Hertz (VALIDATION §1.1).

Quarter model (symmetry planes x = 0 and y = 0 carry rollers), a block graded toward the
contact (8 equal cells over 1.2 A, then growth 1.5 to 27 A; A the contact radius at 0.1 mm),
bottom bonded, lateral faces free.  A
frictionless penalty sphere (area-weighted, penetration < 0.2 % of the depth) is pushed to
d = 0.05 mm and 0.1 mm (d/R = 0.01, 0.02), where Hertz F = 4/3 E* √R d^{3/2} is within 0.5 % of
the exact Sneddon sphere.

Expected deviations, stated and measured: the block (≈ 27 A, i.e. 38a at the shallow depth,
bonded at the bottom) is stiffer than a half-space by the Hayes layer factor (+1.5 % at a/h =
1/60 per VALIDATION, ≈ +2–3 % here, growing with a), and P1 tetrahedra are too stiff on this
mesh (fine cells a/4.7): F/F_Hertz = 1.076 at d/R = 0.01; refining the contact cells to a/7 gives
1.065 (so ≈ 3–4 % is discretisation, the rest the domain).  ν = 0.3 keeps P1 volumetric locking
out of it (at ν = 0.45 the same mesh gives 1.11).  We accept 1.00 ≤ F/F_Hertz ≤ 1.10 and the
d^{3/2} law between the two depths to ±0.04 in the exponent.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import tissuejax as tj
from tissuejax import terms, tools
from tissuejax.models import fem
from tissuejax.solvers import static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

E, NU, R = 10e3, 0.3, 5e-3
ESTAR = E / (1 - NU**2)


def hertz(d):
    return 4.0 / 3.0 * ESTAR * np.sqrt(R) * d**1.5


A = np.sqrt(R * 0.1e-3)  # contact radius at the deeper indentation [m]


def levels(fine=8, fine_extent=1.2 * A, growth=1.5, extent=25 * A):
    """Node levels 0..extent: ``fine`` equal cells over the contact, then geometric growth."""
    h = fine_extent / fine
    lv = list(np.linspace(0.0, fine_extent, fine + 1))
    while lv[-1] < extent:
        h *= growth
        lv.append(lv[-1] + h)
    lv[-1] = max(lv[-1], extent)
    return np.asarray(lv)


def graded_block():
    lv = levels()
    n = lv.size - 1
    base = tj.mesh.box(n, n, n)
    idx = np.rint(base.nodes * n).astype(int)
    nodes = np.stack([lv[idx[:, 0]], lv[idx[:, 1]], -lv[::-1][idx[:, 2]]], axis=1)
    return tj.Mesh.from_tets(nodes, base.tets)


def top_areas(mesh):
    """Lumped nodal areas of the top face z = 0 only (not of the symmetry planes)."""
    faces = mesh.surface
    X = mesh.nodes
    top = faces[np.all(np.abs(X[faces, 2]) < 1e-12, axis=1)]
    a = 0.5 * np.linalg.norm(np.cross(X[top[:, 1]] - X[top[:, 0]], X[top[:, 2]] - X[top[:, 0]]), axis=1)
    w = np.zeros(mesh.n_nodes)
    for k in range(3):
        np.add.at(w, top[:, k], a / 3.0)
    nodes = np.unique(top)
    return nodes, w[nodes]


@pytest.mark.slow  # 36 s: the default suite must stay under 10 min on a 2-core machine; run with -m slow
def test_sphere_indentation_matches_hertz():
    mesh = graded_block()
    X = mesh.nodes
    body = fem.make_body(mesh, "linear")
    p = fem.make_params(mesh, E=E, nu=NU, rho=1000.0)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[np.isclose(X[:, 0], 0.0), 0] = True  # symmetry rollers
    fixed[np.isclose(X[:, 1], 0.0), 1] = True
    fixed[np.isclose(X[:, 2], X[:, 2].min())] = True  # bonded bottom
    nodes, w = top_areas(mesh)
    system = S.make_system([terms.fem_term("block", body), terms.tool_term("sphere", nodes, mesh.n_nodes, w)], m, fixed)
    x = jnp.asarray(X)
    opts = NewtonOptions(linear="direct", rtol=1e-9, max_iter=40)
    forces = {}
    for d in (0.05e-3, 0.1e-3):
        sphere = tools.Sphere(center=jnp.array([0.0, 0.0, R - d]), radius=jnp.asarray(R))
        p0 = (2 / np.pi) * ESTAR * np.sqrt(d / R)
        k = p0 / (1e-3 * d)  # [Pa/m]: penetration ~ 0.1 % of d at the peak pressure
        params = {"block": p, "sphere": {"tool": sphere, "stiffness": jnp.asarray(k), "eps": jnp.asarray(1e-4 * d)}}
        out = static.solve_static(system, params, x, options=opts, load_steps=2)
        x = out.x
        F = 4.0 * float(tools.reaction_force(x, sphere, params["sphere"], nodes=jnp.asarray(nodes), weights=jnp.asarray(w))[2])
        pen = -float(jnp.min(sphere.signed_distance(x[nodes])))
        assert pen < 2e-3 * d
        forces[d] = F
        ratio = F / hertz(d)
        assert 1.0 <= ratio <= 1.10, (d, F, hertz(d), ratio)
    d1, d2 = sorted(forces)
    exponent = np.log(forces[d2] / forces[d1]) / np.log(d2 / d1)
    assert abs(exponent - 1.5) < 0.04, exponent
