"""Rigid sphere indenting a thick linear-elastic block: Hertz / Sneddon (VALIDATION §1.1).

Quarter model of the axisymmetric problem (:func:`tissuejax.mesh.quarter_cylinder`: a graded
(r, θ, z) grid, 12 equal cells over 1.3 A then growth 1.2 to 100 A, 4 angular cells; A the
contact radius at the deeper depth), symmetry rollers on the planes x = 0 and y = 0, bottom
bonded, lateral face free.  A frictionless penalty sphere (area-weighted, penetration < 0.2 %
of the depth) is pushed to d = 0.05 mm and 0.1 mm (d/R = 0.01, 0.02).

References nobody here wrote: Sneddon's exact sphere F(d) (VALIDATION §1.1) times the
finite-thickness factor of a bonded layer (Dimitriadis et al. 2002, Biophys J 82:2798, eq. for
bonded samples with α₀(ν), β₀(ν); it is the Hayes effect VALIDATION quotes: +1.5 % at
a/h = 1/60), here +0.6–0.9 %.

Contact kinematics.  Hertz and Sneddon evaluate the gap on the undeformed surface along the
axis (linear contact theory).  With ``tool_term(..., reference=X)`` the FE contact does the
same, and F/F_ref is 1.3 % at d/R = 0.01 (P1 discretisation; measured 1.0085 at h = a/12 with
d/R = 0.05).  With the default finite kinematics (the gap at the current positions) the
surface under the sphere also moves toward the axis by ~(1 − 2ν)(1 + ν) p₀ a/(3E), which
pulls more material under the sphere: measured +1.5 % at d/R = 0.01 and +3 % at 0.05 for
ν = 0.3 — a real effect of finite deformation, not a discretisation error.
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


def sneddon(d):
    """Exact rigid sphere on a half-space: d = (a/2) ln((R+a)/(R−a)), F = (E*/2)[(a²+R²) ln((R+a)/(R−a)) − 2aR]."""
    a = np.sqrt(R * d)
    for _ in range(50):
        f = 0.5 * a * np.log((R + a) / (R - a)) - d
        fp = 0.5 * np.log((R + a) / (R - a)) + a * R / (R**2 - a**2)
        a = a - f / fp
    return 0.5 * ESTAR * ((a**2 + R**2) * np.log((R + a) / (R - a)) - 2 * a * R), a


def bonded_layer_factor(chi, nu=NU):
    """Dimitriadis et al. (2002) finite-thickness correction of a bonded layer, χ = a/h."""
    a0 = -(1.2876 - 1.4678 * nu + 1.3442 * nu**2) / (1 - nu)
    b0 = (0.6387 - 1.0277 * nu + 1.5164 * nu**2) / (1 - nu)
    return 1 - 2 * a0 / np.pi * chi + 4 * a0**2 / np.pi**2 * chi**2 - 8 / np.pi**3 * (a0**3 + 4 * np.pi**2 * b0 / 15) * chi**3 + 16 * a0 / np.pi**4 * (a0**3 + 3 * np.pi**2 * b0 / 5) * chi**4


A = np.sqrt(R * 0.1e-3)  # contact radius at the deeper indentation [m]
EXTENT = 100 * A


def block():
    lv = tj.mesh.graded_levels(12, 1.3 * A, 1.2, EXTENT)
    return tj.mesh.quarter_cylinder(lv, lv, 4)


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


def test_quarter_cylinder_is_a_valid_conforming_quarter():
    lv = tj.mesh.graded_levels(3, 1.0, 1.5, 6.0)
    m = tj.mesh.quarter_cylinder(lv, lv[:4], 3)
    v = tj.mesh.tet_signed_volumes(m.nodes, m.tets)
    assert np.all(v > 0)
    # the polygonal quarter disk (3 chords) times the height
    area = 0.5 * lv[-1] ** 2 * 3 * np.sin(np.pi / 6)
    assert v.sum() == pytest.approx(area * lv[3], rel=1e-12)
    # conforming: every interior face is shared by exactly two tets, so the boundary is the
    # closed outer surface (top, bottom, outer, two planes) with total area of those faces
    X = m.nodes
    tri = X[m.surface]
    s_area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    chord = 2 * lv[-1] * np.sin(np.pi / 12)
    assert s_area == pytest.approx(2 * area + 2 * lv[-1] * lv[3] + 3 * chord * lv[3], rel=1e-12)
    assert set(m.node_sets) >= {"top", "bottom", "outer", "x0", "y0", "axis"}
    assert np.all(X[m.node_sets["x0"], 0] == 0.0) and np.all(X[m.node_sets["y0"], 1] == 0.0)
    with pytest.raises(tj.mesh.MeshError, match="strictly increasing"):
        tj.mesh.quarter_cylinder([0.0, 1.0, 1.0], lv)


def test_linear_contact_kinematics_term_is_consistent():
    """tool_term(reference=X): the gap at X + ((x − X)·n) n, so forces act along n only, lateral
    displacements do not change the energy, and the Hessian hook equals autodiff's Hessian."""
    import jax

    lv = tj.mesh.graded_levels(3, 1e-3, 1.5, 4e-3)
    mesh = tj.mesh.quarter_cylinder(lv, lv, 2)
    X = mesh.nodes
    cn = mesh.node_sets["top"]
    tt = terms.tool_term("s", cn, mesh.n_nodes, np.full(cn.size, 1e-7), reference=X)
    n = jnp.array([0.0, 0.6, -0.8])
    p = {"tool": tools.Sphere(center=jnp.array([0.0, 0.0, R - 2e-4]), radius=jnp.asarray(R)), "stiffness": jnp.asarray(1e8), "eps": jnp.asarray(1e-7), "axis": n}
    x = jnp.asarray(X + 1e-5 * np.random.default_rng(0).standard_normal(X.shape))
    en = lambda y: tt.energy(y, tt.body, p)  # noqa: E731
    g = jax.grad(en)(x)
    assert float(jnp.max(jnp.abs(g))) > 0
    assert float(jnp.max(jnp.abs(g - (g @ n)[:, None] * n))) < 1e-12 * float(jnp.max(jnp.abs(g)))
    lateral = jnp.cross(n, jnp.array([1.0, 0.0, 0.0]))
    assert float(en(x + 3e-5 * lateral)) == pytest.approx(float(en(x)), rel=1e-12)
    H = jax.hessian(en)(x).reshape(X.size, X.size)
    for proj in (False, True):
        blocks = tt.hessian(x, tt.body, p, proj)
        for c, i in enumerate(np.asarray(cn)):
            ref = H[3 * i : 3 * i + 3, 3 * i : 3 * i + 3]
            if proj:  # rank-one blocks h n nᵀ: the projection keeps h ≥ 0
                ref = max(float(n @ ref @ n), 0.0) * jnp.outer(n, n)
            np.testing.assert_allclose(np.asarray(blocks[c]), np.asarray(ref), atol=1e-12 * float(jnp.max(jnp.abs(H))))
    with pytest.raises(ValueError, match="axis"):
        tt.energy(x, tt.body, {k: v for k, v in p.items() if k != "axis"})
    with pytest.raises(ValueError, match="reference positions"):
        terms.tool_term("s", cn, mesh.n_nodes, reference=X[:-1])


@pytest.mark.slow  # ~60 s: the default suite must stay under 10 min on a 2-core machine; run with -m slow
def test_sphere_indentation_matches_sneddon_on_a_bonded_block():
    mesh = block()
    X = mesh.nodes
    body = fem.make_body(mesh, "linear")
    p = fem.make_params(mesh, E=E, nu=NU, rho=1000.0)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["x0"], 0] = True  # symmetry rollers
    fixed[mesh.node_sets["y0"], 1] = True
    fixed[mesh.node_sets["bottom"]] = True  # bonded bottom
    nodes, w = top_areas(mesh)
    # omega_min 1/256: nodes crossing the contact edge can need a short first step
    opts = NewtonOptions(linear="direct", rtol=1e-9, max_iter=60, omega_min=1.0 / 256)
    axis = jnp.array([0.0, 0.0, -1.0])
    forces = {}
    for kin in ("linear", "finite"):
        tt = terms.tool_term("sphere", nodes, mesh.n_nodes, w, reference=X if kin == "linear" else None)
        system = S.make_system([terms.fem_term("block", body), tt], m, fixed)
        x = jnp.asarray(X)
        for d in (0.05e-3, 0.1e-3):
            sphere = tools.Sphere(center=jnp.array([0.0, 0.0, R - d]), radius=jnp.asarray(R))
            p0 = (2 / np.pi) * ESTAR * np.sqrt(d / R)
            k = p0 / (1e-3 * d)  # [Pa/m]: penetration ~ 0.1 % of d at the peak pressure
            tp = {"tool": sphere, "stiffness": jnp.asarray(k), "eps": jnp.asarray(1e-3 * d), "axis": axis}
            out = static.solve_static(system, {"block": p, "sphere": tp}, x, options=opts, load_steps=2)
            x = out.x
            xc = terms.contact_positions(x, tt.body, tp)
            F = 4.0 * float(tools.reaction_force(xc, sphere, tp, nodes=jnp.asarray(nodes), weights=jnp.asarray(w))[2])
            pen = -float(jnp.min(sphere.signed_distance(xc[nodes])))
            assert pen < 2e-3 * d
            Fs, a = sneddon(d)
            forces[kin, d] = F / (Fs * bonded_layer_factor(a / EXTENT))
            assert abs(F / hertz(d) - F / Fs) < 0.01  # Hertz is the d/R → 0 limit: within 1 % here
    for d in (0.05e-3, 0.1e-3):
        # linear contact theory: the FE solves Sneddon's problem to its P1 error
        assert 1.0 <= forces["linear", d] <= 1.02, forces
        # finite kinematics: stiffer by the lateral surface motion, O((1 − 2ν)√(d/R))
        assert 1.005 <= forces["finite", d] / forces["linear", d] <= 1.04, forces
    r1, r2 = (forces["finite", d] / forces["linear", d] - 1.0 for d in (0.05e-3, 0.1e-3))
    assert 1.1 < r2 / r1 < 1.8  # grows like √d (√2 = 1.41)
    # the d^{3/2} law between the two depths (Sneddon's own exponent here is 1.497)
    Fl = {d: forces["linear", d] * sneddon(d)[0] * bonded_layer_factor(sneddon(d)[1] / EXTENT) for d in (0.05e-3, 0.1e-3)}
    exponent = np.log(Fl[0.1e-3] / Fl[0.05e-3]) / np.log(2.0)
    assert abs(exponent - 1.5) < 0.02, exponent
