"""Two elastic spheres pressed together: two-body Hertz contact through the IPC barrier
(issue 24, item 5), the built-in scene ``two_spheres_hertz``.

Hertz (1882): F = (4/3) E* √R* d^{3/2}, 1/E* = (1 − ν₁²)/E₁ + (1 − ν₂²)/E₂, 1/R* = 1/R₁ + 1/R₂,
d the approach of distant points, valid while the contact radius a = √(R* d) is small against
the radii and the bodies.  Each sphere is a graded quarter cap (:func:`tissuejax.mesh.sphere_cap`)
on symmetry rollers; the lower one rests on a frictionless support, the far face of the upper one
is pushed down.  d is measured, not assumed: the support's displacement minus the two apices'
(so the barrier's residual gap, < d̂, does not enter it).

Reference nobody here wrote besides Hertz: symmetry.  Two identical spheres pressed together
by d solve the problem of one of them pressed by d/2 against a rigid frictionless plane (the
interface is the flat mid-plane, tangential traction zero).  That single-body case is solved
here with the rigid analytic plane of :mod:`tissuejax.tools` and its penalty contact on the same
cap mesh: its Hertz error (P1 discretisation and the finite cap) bounds the two-body one, and
the two forces must agree directly.

Contact kinematics.  ``[[contact]]`` has finite kinematics only (the gap at the current
positions).  For two identical spheres this is no approximation of Hertz's linear theory: by
symmetry the contact surface is the flat mid-plane, and the gap to a plane does not change when
the surface slides along it (for a rigid *sphere* it does: +1.5–3 %, tests/test_hertz.py).
Unequal spheres would see that effect.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax import scene, terms, tools
from tissuejax.collision import contact
from tissuejax.models import fem
from tissuejax.solvers import static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

E, NU, R = 10e3, 0.3, 5e-3  # both spheres (the scene's)
ESTAR = 1.0 / (2 * (1 - NU**2) / E)
RSTAR = 1.0 / (2.0 / R)


def hertz(d, estar=ESTAR, rstar=RSTAR):
    return 4.0 / 3.0 * estar * np.sqrt(rstar) * d**1.5


def _parts(built):
    lo, up = built.bodies
    apex = [b.offset + int(b.mesh.node_sets["apex"][0]) for b in (lo, up)]
    return lo, up, apex


@pytest.mark.slow  # not cheap: building the contact (BVH + distance compiles) took 77 s wall on the loaded 2-core machine
def test_two_spheres_scene_builds_with_a_barrier_between_separate_bodies():
    """The built-in scene (coarse override): a barrier contact term between the two caps,
    which start apart — by the scene's gap, more than d̂ — and intersection-free."""
    sc = scene.builtin("two_spheres_hertz", [f"body.{i}.mesh.{k}" for i in (0, 1) for k in ("n_fine=3", "growth=2.0")])
    built = scene.build(sc)
    assert "hertz" in built.system.names and built.contacts[0].method == "barrier"
    lo, up, (a_lo, a_up) = _parts(built)
    X = np.asarray(built.x_rest)
    gap = X[a_up, 2] - X[a_lo, 2]
    term = built.system.bodies[built.system.names.index("hertz")]
    d0 = float(contact.min_distance(jnp.asarray(X), term, {"dhat": jnp.asarray(1e-3)}))
    dhat = float(built.params["hertz"]["dhat"])
    assert gap == pytest.approx(3e-7) and d0 == pytest.approx(gap, rel=1e-9) and d0 > dhat
    assert len(contact.intersections(X, built.contacts[0].surfaces)) == 0
    assert float(contact.energy(jnp.asarray(X), term, built.params["hertz"])) == 0.0


def _cap_areas(mesh):
    """(cap nodes, their lumped areas [m²] on the curved face only)."""
    cap = mesh.node_sets["cap"]
    on = np.zeros(mesh.n_nodes, bool)
    on[cap] = True
    tri = mesh.surface[np.all(on[mesh.surface], axis=1)]
    X = mesh.nodes
    a = 0.5 * np.linalg.norm(np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]]), axis=1)
    w = np.zeros(mesh.n_nodes)
    for k in range(3):
        np.add.at(w, tri[:, k], a / 3.0)
    return cap, w[cap]


def _contact_radius(X, nodes, force, area, p_ref):
    """The largest rest radius [m] of a contact node whose pressure |f_z|/A exceeds 2 % of p_ref."""
    p = np.abs(force) / area
    r = np.hypot(X[nodes, 0], X[nodes, 1])
    hit = p > 0.02 * p_ref
    return float(r[hit].max()) if hit.any() else 0.0


def rigid_plane_forces(mesh, approaches):
    """The lower cap alone pressed by a rigid frictionless plane (penalty, area-weighted,
    penetration ~0.1 % of the approach) so that its apex moves by ``approaches`` [m]: per
    approach (measured approach d₁ [m], force F [N] on the full sphere, contact radius [m])."""
    body = fem.make_body(mesh, "linear")
    p = fem.make_params(mesh, E=E, nu=NU, rho=1000.0)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["x0"], 0] = True
    fixed[mesh.node_sets["y0"], 1] = True
    fixed[mesh.node_sets["base"], 2] = True  # the scene's frictionless support
    nodes, w = _cap_areas(mesh)
    tt = terms.tool_term("plane", nodes, mesh.n_nodes, w)
    system = S.make_system([terms.fem_term("cap", body), tt], m, fixed)
    opts = NewtonOptions(linear="direct", rtol=1e-9, max_iter=60, omega_min=1.0 / 256)
    (apex,) = mesh.node_sets["apex"]
    X = mesh.nodes
    x = jnp.asarray(X)
    out = []
    for d1 in approaches:
        plane = tools.Plane(point=jnp.array([0.0, 0.0, -d1]), normal=jnp.array([0.0, 0.0, -1.0]))
        p0 = (2 / np.pi) * (E / (1 - NU**2)) * np.sqrt(d1 / R)
        tp = {"tool": plane, "stiffness": jnp.asarray(p0 / (1e-3 * d1)), "eps": jnp.asarray(1e-3 * d1), "axis": jnp.array([0.0, 0.0, -1.0])}
        res = static.solve_static(system, {"cap": p, "plane": tp}, x, options=opts, load_steps=1)
        x = res.x
        f = np.asarray(tools.contact_forces(x, plane, tp, nodes=jnp.asarray(nodes), weights=jnp.asarray(w)))[nodes]
        F = 4.0 * abs(float(f[:, 2].sum()))
        out.append((-(float(x[apex, 2]) - X[apex, 2]), F, _contact_radius(X, nodes, f[:, 2], w, p0)))
    return out


@pytest.mark.slow  # minutes on a 2-core machine: run with -m slow
@pytest.mark.xfail(
    reason="not yet run to completion: the Newton stall first seen here was the direct linear solver dropping the "
    "contact couplings outside the assembled pattern (fixed: solvers.options.Direct now runs factor-preconditioned CG "
    "on the whole tangent; the first load step then converges in 31 iterations), but the four load steps take "
    "~20 min on 2 cores and the comparison with Hertz has not been measured",
    strict=False,
)
def test_two_spheres_force_against_approach_matches_hertz_and_the_rigid_plane_case():
    """The shipped scene, every load step: F/F_Hertz of the two-body barrier contact lies within
    the Hertz error of the rigid-plane single-body case (+ 1 %), and the two forces agree
    directly within 1.5 % at equal approach (they solve one continuum problem)."""
    built = scene.build(scene.builtin("two_spheres_hertz"))
    lo, up, (a_lo, a_up) = _parts(built)
    X = np.asarray(built.x_rest)
    term = built.system.bodies[built.system.names.index("hertz")]
    cp = built.params["hertz"]
    n = built.scene.solver.load_steps
    D = -built.scene.constraints[-1].value[2]
    lo_nodes, lo_w = _cap_areas(lo.mesh)
    lo_nodes = lo_nodes + lo.offset
    x = built.x_rest
    two = []
    for k in range(1, n + 1):
        s = jnp.asarray(k / n)
        x, info = built.solve(built.params, x, s, s)
        assert bool(info.converged), (k, info)
        xn = np.asarray(x)
        assert len(contact.intersections(xn, built.contacts[0].surfaces)) == 0
        d = k / n * D + (xn[a_up, 2] - X[a_up, 2]) - (xn[a_lo, 2] - X[a_lo, 2])
        f = -np.asarray(jax.grad(contact.energy)(x, contact.with_cache(term, None), cp))
        F = -4.0 * float(f[lo_nodes, 2].sum())  # the upper sphere pushes the lower one down
        # the support carries the contact force (global equilibrium of the lower sphere)
        g = np.asarray(S.term_gradient(built.system, built.params, x, "lower"))
        assert 4.0 * float(g[lo.offset + lo.mesh.node_sets["base"], 2].sum()) == pytest.approx(F, rel=1e-4)
        p0 = (2 / np.pi) * ESTAR * np.sqrt(d / RSTAR)
        two.append((d, F, _contact_radius(X, lo_nodes, f[lo_nodes, 2], lo_w, p0)))
    one = rigid_plane_forces(lo.mesh, [d / 2 for d, _, _ in two])
    rows = []
    for (d, F2, a2), (d1, F1, a1) in zip(two, one):
        r2 = F2 / hertz(d)
        r1 = F1 / hertz(d1, E / (1 - NU**2), R)  # one sphere on a rigid plane: E* = E/(1 − ν²), R* = R
        rows.append((d, r2, r1, r2 / r1, a2, a1, np.sqrt(RSTAR * d)))
    print("\n  d [um]  F2/FH   F1/FH   F2/F1   a2 [mm] a1 [mm] aH [mm]")
    for row in rows:
        print("  {:6.2f}  {:.4f}  {:.4f}  {:.4f}  {:.4f}  {:.4f}  {:.4f}".format(row[0] * 1e6, *row[1:4], *(1e3 * np.asarray(row[4:]))))
    for _d, r2, r1, q, *_ in rows:
        assert abs(r2 - 1.0) <= abs(r1 - 1.0) + 0.01, rows
        assert abs(q - 1.0) <= 0.015, rows
