"""Long Element Method (tissuejax.lem, SPEC §4): closed forms, conservation, reciprocity,
construction volumes, factor reuse, a flat-punch indentation against FEM, exact gradients
(Taylor tests), vmap, the bad-surface errors and the LEM scene."""

from __future__ import annotations

import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tissuejax as tj
from tissuejax import lem, terms, tools
from tissuejax.mesh import SurfaceMesh
from tissuejax.models import fem
from tissuejax.solvers import static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

LS = sys.modules["tissuejax.lem.solve"]
E0, RHO = 5e3, 1050.0


# ----------------------------------------------------------------------------------------
# shared bodies and compiled functions
@pytest.fixture(scope="module")
def ell():
    """A small 3-family ellipsoid body (two-ended LEs) with a material gradient and a sphere."""
    surf = lem.ellipsoid_surface((0.04, 0.03, 0.025), subdivisions=3)
    body = lem.build(surf, 0.006, E=lambda p: E0 * (1.0 + 10.0 * (p[:, 0] + 0.04)))
    params = lem.make_params(body)
    zt = float(np.asarray(body.surface_nodes)[:, 2].max())
    tool = tools.Sphere(jnp.array([0.002, 0.001, zt + 0.004]), jnp.asarray(0.008))
    return body, params, tool


@pytest.fixture(scope="module")
def jsolve(ell):
    """lem.solve (compiled inside: one executable per body size, tool kind and static options),
    always with an explicit (zero by default) force vector so the tests share executables."""
    zeros = jnp.zeros(ell[0].n)

    def run(body, params, tool=None, *, forces=None, **kw):
        return lem.solve(body, params, tool, forces=zeros if forces is None else forces, **kw)

    return run


def _columns(nx, ny, s=0.01, height=0.1, **kw):
    """nx × ny equal anchored columns (A = s², L = height) of a box."""
    surf = lem.box_surface(size=(nx * s, ny * s, height))
    return lem.build(surf, s, families=(2,), mode="anchored", **kw)


# ----------------------------------------------------------------------------------------
def test_closed_form_spec_4_3():
    """SPEC §4.3: n = 6 equal LEs, no tension, no gravity, ΔL_1 = −δ: ΔL_j = δ/(n−1),
    ΔP = Eδ/(L(n−1)), F_c,1 = A(Eδ/L)·n/(n−1) (0.8 mm, 40 Pa, 0.024 N)."""
    body = _columns(2, 3, E=E0, tension=0.0)
    assert body.n == 6 and np.allclose(body.area, 1e-4) and np.allclose(body.length, 0.1)
    p = lem.make_params(body)
    sol = lem.solve_imposed(body, p, [0], [-4e-3])
    np.testing.assert_allclose(np.asarray(sol.dL[1:]), 0.8e-3, rtol=1e-12)
    np.testing.assert_allclose(float(sol.pressure), 40.0, rtol=1e-12)
    np.testing.assert_allclose(float(sol.element_forces[0]), 0.024, rtol=1e-12)
    # the same through a flat punch on column 0 (its tool force is the reaction, along +z)
    c0 = np.asarray(body.end[0])
    punch = tools.FlatPunch(c0 - np.array([0, 0, 4e-3]), [0, 0, -1.0], 0.004, 0.01)
    st = lem.solve(body, p, punch, gravity=None)
    assert bool(st.contact[0]) and int(st.n_contacts) == 1
    np.testing.assert_allclose(np.asarray(st.tool_force), [0, 0, 0.024], rtol=1e-12, atol=1e-15)
    # no tension, no gravity, ΔV > 0: a uniform rise ΔL = ΔV / Σ A
    up = lem.solve(body, p, gravity=None, dV=3e-7)
    np.testing.assert_allclose(np.asarray(up.dL), 3e-7 / 6e-4, rtol=1e-12)


def test_single_element_hooke():
    """A single element obeys F = E A ΔL / L: one column with ΔV = Aδ rises by δ and holds
    ΔP = E δ / L (force A ΔP); a punch pushing one of six untensioned columns by δ while ΔV = −Aδ
    lets the fluid out meets F = E A δ / L (the other columns and ΔP stay 0)."""
    s, L, d = 0.01, 0.08, 2e-3
    one = _columns(1, 1, s=s, height=L, E=E0)
    assert one.n == 1
    free = lem.solve(one, lem.make_params(one), gravity=None, dV=s * s * d)
    np.testing.assert_allclose(float(free.dL[0]), d, rtol=1e-12)
    np.testing.assert_allclose(float(free.pressure) * s * s, E0 * s * s * d / L, rtol=1e-12)
    # column 0 of six untensioned columns (the closed-form body) pushed by δ while ΔV = −Aδ
    six = _columns(2, 3, E=E0, tension=0.0)
    A6, L6 = 1e-4, 0.1
    punch = tools.FlatPunch(np.asarray(six.end[0]) - [0, 0, d], [0, 0, -1.0], 0.004, 0.01)
    sol = lem.solve(six, lem.make_params(six), punch, gravity=None, dV=-A6 * d)
    np.testing.assert_allclose(float(sol.tool_force[2]), E0 * A6 * d / L6, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(sol.dL), [-d, 0, 0, 0, 0, 0], atol=1e-15)
    assert abs(float(sol.pressure)) < 1e-10


def test_volume_conservation_and_full_kkt(ell, jsolve):
    """(1/|D|) Σ A_i ΔL_i = ΔV to round-off under gravity, a tool, external forces and ΔV ≠ 0;
    the Schur solution equals a dense solve of the full (n+1) saddle matrix of eq. (15) (with
    the contacted rows replaced by the imposed values)."""
    body, p, tool = ell
    rng = np.random.default_rng(0)
    f = jnp.asarray(rng.normal(size=body.n) * 1e-3)
    for dV in (0.0, 2e-7):
        sol = jsolve(body, p, tool, dV=dV, forces=f)
        assert int(sol.n_contacts) > 0 and bool(sol.converged)
        vol = float(jnp.dot(body.area, sol.dL)) / body.n_families
        assert abs(vol - dV) < 1e-12 * float(jnp.sum(body.area * jnp.abs(sol.dL))), (vol, dV)
    # full saddle matrix, dense
    K = np.asarray(lem.stiffness_matrix(body, p))
    a = np.asarray(body.area)
    b = np.asarray(lem.gravity_load(body, p["density"], lem.DEFAULT_GRAVITY)) - np.asarray(f)
    C = np.nonzero(np.asarray(sol.contact))[0]
    s_lo = np.asarray(lem.ray_interval(tool, body.end, body.direction, body.length)[0])
    n = body.n
    A = np.zeros((n + 1, n + 1))
    A[:n, :n], A[:n, n], A[n, :n] = K, -a, a
    rhs = np.concatenate([b, [3 * 2e-7]])
    A[C] = 0.0
    A[C, C] = 1.0
    rhs[C] = s_lo[C]
    x = np.linalg.solve(A, rhs)
    np.testing.assert_allclose(np.asarray(sol.dL), x[:n], rtol=0, atol=1e-12 * np.abs(x[:n]).max())
    np.testing.assert_allclose(float(sol.pressure), x[n], rtol=1e-10)
    # reaction: F_c = b − (K ΔL) + A ΔP on the contacts, the tool force their sum along u
    Fc = b - K @ x[:n] + a * x[n]
    np.testing.assert_allclose(np.asarray(sol.element_forces)[C], Fc[C], rtol=1e-9)
    assert np.all(Fc[C] >= 0)
    np.testing.assert_allclose(np.asarray(sol.tool_force), (Fc[C, None] * np.asarray(body.direction)[C]).sum(0), rtol=1e-9)


def test_maxwell_betti(ell, jsolve):
    """Reciprocity: a force on LE i changes ΔL_j exactly as the same force on LE j changes ΔL_i
    (symmetric K_s and one Pascal pressure)."""
    body, p, _ = ell
    rng = np.random.default_rng(1)
    for i, j in rng.choice(body.n, size=(3, 2), replace=False):
        fi = jnp.zeros(body.n).at[i].set(0.01)
        fj = jnp.zeros(body.n).at[j].set(0.01)
        a = jsolve(body, p, None, gravity=None, forces=fi).dL[j]
        b = jsolve(body, p, None, gravity=None, forces=fj).dL[i]
        assert abs(float(a)) > 0 or abs(float(b)) > 0
        np.testing.assert_allclose(float(a), float(b), rtol=1e-10, atol=1e-20)


def test_box_construction_volumes():
    """SPEC §12.6: each family's Σ A L (both half-LEs) is the box volume — exact for a box whose
    sides are multiples of s, within the grid error (one cell row per side) otherwise; LE⁺ and
    LE⁻ counts match; anchored columns give Σ A L = V with one LE per interval."""
    size = (0.10, 0.06, 0.04)
    V = np.prod(size)
    body = lem.build(lem.box_surface(size=size, n=(3, 2, 2)), 0.01)
    np.testing.assert_allclose(body.family_volumes(), V, rtol=1e-12)
    fam, up = np.asarray(body.family), np.asarray(body.direction).sum(1) > 0
    for d in range(3):
        assert np.sum((fam == d) & up) == np.sum((fam == d) & ~up) > 0
    assert body.n == 2 * (6 * 4 + 10 * 4 + 10 * 6)
    col = lem.build(lem.box_surface(size=size), 0.01, families=("z",), mode="anchored")
    assert col.n == 60 and np.allclose(col.family_volumes(), V, rtol=1e-12) and np.allclose(col.length, 0.04)
    # misaligned: sides 0.105 × 0.063 × 0.047 with s = 0.01 (ceil → 11 × 7 × 5 cells)
    size2 = (0.105, 0.063, 0.047)
    s = 0.01
    b2 = lem.build(lem.box_surface(size=size2), s)
    V2 = np.prod(size2)
    for d, vol in zip((0, 1, 2), b2.family_volumes()):
        o = [k for k in range(3) if k != d]
        ext = [np.ceil(size2[k] / s) * s for k in o]
        np.testing.assert_allclose(vol, ext[0] * ext[1] * size2[d], rtol=1e-12)  # whole cells
        bound = sum(s * size2[k] for k in o) * size2[d] + s * s * size2[d]
        assert abs(vol - V2) <= bound
    # a smooth closed surface: within 2 % at L/13 (boundary cells of the midpoint rule)
    e = lem.build(lem.ellipsoid_surface((0.04, 0.03, 0.025), subdivisions=4), 0.006)
    assert np.all(np.abs(e.family_volumes() / e.volume - 1) < 0.02), e.family_volumes() / e.volume


def test_reused_factor_equals_fresh(ell, jsolve):
    """A solve with the factor of the same E/tension reused equals a fresh solve, for new tool
    positions, densities and gravity; the factor does not change under load-only changes."""
    body, p, tool = ell
    factor = lem.factorize(body, p)
    for k, (dz, rho) in enumerate(((0.0, RHO), (-0.002, 1000.0), (0.001, 1070.0))):
        q = dict(p, density=jnp.asarray(rho, jnp.float64))
        t = tool.translate([0.001 * k, 0.0, dz])
        a = jsolve(body, q, t, factor=factor, gravity=(0.0, 0.5, -9.81))
        b = jsolve(body, q, t, gravity=(0.0, 0.5, -9.81))
        np.testing.assert_allclose(np.asarray(a.dL), np.asarray(b.dL), rtol=1e-12, atol=1e-16)
        np.testing.assert_allclose(np.asarray(a.tool_force), np.asarray(b.tool_force), rtol=1e-12, atol=1e-16)
        np.testing.assert_allclose(np.asarray(a.surface_positions), np.asarray(b.surface_positions), rtol=1e-13)


def test_gravity_baseline_and_surface_map(ell, jsolve):
    """Gravity baseline: the input shape is the rest shape under gravity — with a tool, displacements and forces equal the g = 0 solve (the problem is linear) and the
    pressure adds ΔP_g.  The rendering blend turns element data of a uniform normal surface motion
    back into that motion (mean within 2 %), and a uniform rise lifts the top vertex along +z."""
    body, p, tool = ell
    a = jsolve(body, p, tool, baseline=True)
    b = jsolve(body, p, tool, gravity=None)
    g = jsolve(body, p, None)
    np.testing.assert_allclose(np.asarray(a.dL), np.asarray(b.dL), atol=1e-15)
    np.testing.assert_allclose(np.asarray(a.tool_force), np.asarray(b.tool_force), rtol=1e-12)
    np.testing.assert_allclose(float(a.pressure), float(b.pressure + g.pressure), rtol=1e-12)
    sag = jsolve(body, p, None)
    assert float(jnp.min(sag.dL)) < 0 < float(jnp.max(sag.dL))  # hydrostatic bulge at the bottom
    # rendering map: element data of a uniform normal motion c (ΔL_e = c / (n·u_e)) render as c n
    c = 1e-4
    d = np.asarray(lem.surface_displacement(body, c / body.alignment))
    nrm = lem.geometry.vertex_normals(body.surface)
    dn = np.einsum("ij,ij->i", d, nrm)
    tang = np.linalg.norm(d - dn[:, None] * nrm, axis=1)
    print(f"normal motion rendered: mean {dn.mean() / c:.4f} c, 5-95 % {np.percentile(dn, 5) / c:.3f}..{np.percentile(dn, 95) / c:.3f} c, tangential p90 {np.percentile(tang, 90) / c:.3f} c")
    assert abs(dn.mean() / c - 1) < 0.03 and np.percentile(np.abs(dn / c - 1), 90) < 0.15 and np.percentile(tang, 90) < 0.15 * c
    # no tension, no gravity, ΔV > 0: every element holds the same pressure, E ΔL_i / L_i = ΔP
    # (a uniform rise for equal lengths); the top vertex moves up
    up = jsolve(body, dict(p, tension=jnp.zeros_like(p["tension"])), None, gravity=None, dV=1e-6)
    np.testing.assert_allclose(np.asarray(up.dL * p["E"] / body.length), float(up.pressure), rtol=1e-10)
    top = int(np.argmax(np.asarray(body.surface_nodes)[:, 2]))
    dt = np.asarray(up.surface_displacement[top])
    assert dt[2] > 0 and abs(dt[0]) < 0.05 * dt[2] and abs(dt[1]) < 0.05 * dt[2]


def _fem_punch(W, H, R, d, E, nu, n):
    """Linear FEM box (bottom bonded), frictionless rigid flat punch as imposed u_z = −d on the
    top nodes within radius R.  Returns (force [N], top-surface u_z profile function)."""
    mesh = tj.mesh.box(*n, size=(W, W, H))
    X = mesh.nodes
    body = fem.make_body(mesh, "linear")
    prm = fem.make_params(mesh, E, nu, 1000.0)
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[np.isclose(X[:, 2], 0.0)] = True
    r = np.hypot(X[:, 0] - W / 2, X[:, 1] - W / 2)
    under = np.isclose(X[:, 2], H) & (r <= R + 1e-9)
    fixed[under, 2] = True
    system = S.make_system([terms.fem_term("box", body)], np.ones(mesh.n_nodes), fixed)
    xf = X.copy()
    xf[under, 2] -= d
    x, info = static.equilibrium(system, {"box": prm}, jnp.asarray(xf), jnp.asarray(xf), options=NewtonOptions(linear="direct", rtol=1e-10, max_iter=4))
    assert bool(info.converged)
    F = -float(np.asarray(S.gradient(system, {"box": prm}, x))[under, 2].sum())
    top = np.isclose(X[:, 2], H)
    uz = np.asarray(x)[:, 2] - X[:, 2]
    return F, lambda rr, w: float(uz[top & (np.abs(r - rr) < w)].mean())


@pytest.mark.slow
def test_flat_punch_box_vs_fem():
    """A 6 × 6 × 3 cm box (E = 5 kPa) on a table, indented 1 mm by a flat punch of radius 1 cm:
    LEM columns (z family anchored on the bottom, s = 3 mm, default tension k = 0.5 E s) against
    linear FEM (ν = 0.45, 16 × 16 × 8 cells, bottom bonded, punch as imposed u_z).

    Measured: F_FEM = 0.170 N, F_LEM = 0.146 N (ratio 0.86); without tension the LEM is a Winkler
    foundation, F = E A_c δ / L ·(1 + 1/n) = 0.052 N (ratio 0.31): the tension springs carry the
    shear coupling.  Surface u_z at r = 1.5 cm: FEM −0.28 mm, LEM −0.13 mm; far field (r ≈ 2.7 cm):
    LEM +0.18 mm (the displaced volume rises uniformly, Pascal + incompressibility) where the FEM
    surface stays within ±0.1 mm.  Bounds: 0.7 ≤ F_LEM/F_FEM ≤ 1.1; Winkler ratio < 0.45; the LEM
    surface near the punch sinks less than the FEM one; the LEM far field rises.  (Slow: ~15 s,
    mostly compiling the FEM Newton solve.)"""
    W, H, R, d = 0.06, 0.03, 0.01, 1e-3
    F_fem, prof_fem = _fem_punch(W, H, R, d, E0, 0.45, (16, 16, 8))
    body = lem.build(lem.box_surface(size=(W, W, H), n=(20, 20, 10)), 0.003, families=("z",), mode="anchored", E=E0)
    punch = tools.FlatPunch([W / 2, W / 2, H - d], [0, 0, -1.0], R, 0.01)
    solve = lem.solve
    sol = solve(body, lem.make_params(body), punch, gravity=None, max_contacts=128)
    wink = solve(body, lem.make_params(body, tension=0.0), punch, gravity=None, max_contacts=128)
    assert bool(sol.converged) and float(sol.max_penetration) == 0.0
    F_lem, F_w = float(sol.tool_force[2]), float(wink.tool_force[2])
    n_c = int(wink.n_contacts)
    np.testing.assert_allclose(F_w, E0 * n_c * 9e-6 * d / H * (1 + n_c / (body.n - n_c)), rtol=1e-10)
    ratio = F_lem / F_fem
    print(f"F_FEM = {F_fem:.4f} N, F_LEM = {F_lem:.4f} N (ratio {ratio:.3f}), Winkler {F_w:.4f} N ({F_w / F_fem:.3f})")
    assert 0.7 <= ratio <= 1.1, ratio
    assert F_w / F_fem < 0.45
    Xs = np.asarray(body.surface_nodes)
    r = np.hypot(Xs[:, 0] - W / 2, Xs[:, 1] - W / 2)
    top = np.isclose(Xs[:, 2], H)
    uz = np.asarray(sol.surface_displacement)[:, 2]

    def prof_lem(rr, w):
        return float(uz[top & (np.abs(r - rr) < w)].mean())

    near_f, near_l = prof_fem(0.015, 0.002), prof_lem(0.015, 0.0016)
    far_f, far_l = prof_fem(0.027, 0.002), prof_lem(0.027, 0.0016)
    print(f"u_z(1.5 cm): FEM {near_f * 1e3:.3f} mm, LEM {near_l * 1e3:.3f} mm; u_z(2.7 cm): FEM {far_f * 1e3:.3f} mm, LEM {far_l * 1e3:.3f} mm")
    assert near_f < near_l < 0
    assert far_l > 0 and abs(far_f) < 0.1 * d


def test_gradients_taylor(ell):
    """Exact gradients of the tool force and of surface displacements w.r.t. the elasticity field,
    the tension constants, the density and the tool position (one function of the stacked
    parameters θ): along each block direction v the Taylor remainder |f(θ + hv) − f(θ) − h ∇f·v|
    falls ≈ 4× per halving of h (second order; round-off for density, on which the solution is
    affine for a fixed contact set)."""
    body, p, tool = ell
    rng = np.random.default_rng(2)
    wv = jnp.asarray(rng.normal(size=(body.surface_nodes.shape[0], 3)))
    n, P = body.n, body.n_pairs
    theta0 = jnp.concatenate([p["E"], p["tension"], p["density"][None], tool.center])

    def f(th):  # not jitted itself: lem.solve's compiled executable is reused
        q = {"E": th[:n], "tension": th[n : n + P], "density": th[n + P]}
        sol = lem.solve(body, q, tool.with_position(th[n + P + 1 :]))
        return sol.tool_force[2] + 50.0 * jnp.sum(wv * sol.surface_displacement)

    grad = jax.grad(f)(theta0)
    f0 = f(theta0)
    blocks = {"E": (slice(0, n), 50.0, 1.0), "tension": (slice(n, n + P), 1.0, 1.0), "density": (slice(n + P, n + P + 1), 1.0, 40.0), "tool": (slice(n + P + 1, n + P + 4), 1.0, 4e-4)}
    for name, (sl, scale, h0) in blocks.items():
        v = jnp.zeros_like(theta0).at[sl].set(scale * jnp.asarray(rng.normal(size=sl.stop - sl.start)))
        df = float(jnp.dot(grad, v))
        assert abs(df) > 0, name
        rem = [abs(float(f(theta0 + h * v) - f0 - h * df)) for h in (h0, h0 / 2, h0 / 4)]
        if name == "density":
            assert max(rem) < 1e-12 * abs(float(f0)), (name, rem)
        else:
            assert rem[1] < 0.3 * rem[0] and rem[2] < 0.3 * rem[1], (name, rem)
            assert rem[0] < 0.2 * abs(h0 * df), (name, rem)


def test_contact_stiffness_and_vmap(ell, jsolve):
    """contact_stiffness equals the finite-difference slope d|F|/d(depth); jax.vmap over
    parameter sets equals a loop."""
    body, p, tool = ell
    k = float(lem.contact_stiffness(body, p, tool))
    h = 1e-7
    F = lambda dz: float(jnp.linalg.norm(jsolve(body, p, tool.translate([0, 0, dz])).tool_force))  # noqa: E731
    fd = (F(-h) - F(h)) / (2 * h)
    assert k > 0
    np.testing.assert_allclose(k, fd, rtol=1e-4)
    Es = jnp.stack([p["E"], 1.3 * p["E"], 0.7 * p["E"]])
    rhos = jnp.asarray([RHO, 1000.0, 1070.0], jnp.float64)

    def force(E, rho):
        return lem.solve(body, dict(p, E=E, density=rho), tool).tool_force

    batched = jax.vmap(force)(Es, rhos)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(jsolve(body, dict(p, E=Es[i], density=rhos[i]), tool).tool_force), rtol=1e-11)
    assert float(batched[1, 2]) > float(batched[0, 2]) > float(batched[2, 2]) > 0  # stiffer tissue pushes back harder


def test_bad_surfaces_raise_clear_errors():
    box = lem.box_surface(size=(0.05, 0.04, 0.03), n=2)
    X, T = np.asarray(box.nodes), np.asarray(box.triangles)
    with pytest.raises(lem.LEMError, match="open"):
        lem.build(SurfaceMesh.from_triangles(X, T[1:]), 0.005)
    with pytest.raises(lem.LEMError, match="non-manifold"):
        lem.build(SurfaceMesh.from_triangles(X, np.concatenate([T, T[:1]])), 0.005)
    flip = T.copy()
    flip[0] = flip[0, ::-1]
    with pytest.raises(lem.LEMError, match="consistently oriented"):
        lem.build(SurfaceMesh.from_triangles(X, flip), 0.005)
    with pytest.raises(lem.LEMError, match="inward"):
        lem.build(SurfaceMesh.from_triangles(X, T[:, ::-1]), 0.005)
    b2 = lem.box_surface(size=(0.05, 0.04, 0.03), origin=(0.02, 0.01, 0.01), n=2)
    both = SurfaceMesh.from_triangles(np.concatenate([X, b2.nodes]), np.concatenate([T, np.asarray(b2.triangles) + X.shape[0]]))
    with pytest.raises(lem.LEMError, match="self-intersects"):
        lem.build(both, 0.005)
    with pytest.raises(lem.LEMError, match="spacing"):
        lem.build(box, 0.2)
    with pytest.raises(lem.LEMError, match="support"):
        lem.build(box, 0.01, support="-z")
    body = lem.build(box, 0.01)
    with pytest.raises(lem.LEMError, match="Capsule"):
        lem.solve(body, lem.make_params(body), tools.Capsule([0, 0, 0.1], [0, 0.01, 0.1], 0.01))
    with pytest.raises(lem.LEMError, match="E"):
        lem.make_params(body, E=-1.0)


def test_rebuild_after_large_deformation(ell, jsolve):
    """The re-build path: a new body on the deformed surface, same families, material carried
    over; its volume is the deformed surface's."""
    body, p, tool = ell
    sol = jsolve(body, p, tool.translate([0, 0, -0.003]))
    nb = lem.rebuild(body, sol.surface_positions)
    assert nb.families == body.families and nb.mode == body.mode
    assert abs(nb.volume - SurfaceMesh(np.asarray(sol.surface_positions), body.surface.triangles).signed_volume()) < 1e-15
    assert np.all(np.abs(nb.family_volumes() / nb.volume - 1) < 0.03)
    assert float(jnp.min(nb.E0)) >= float(jnp.min(body.E0)) and float(jnp.max(nb.E0)) <= float(jnp.max(body.E0))


SCENE = """
[scene]
name = "lem_small"
kind = "quasistatic"

[[body]]
name = "organ"
model = "lem"
surface = { generator = "ellipsoid", semi_axes = [0.04, 0.03, 0.025], subdivisions = 3 }
material = { E = 5e3, rho = 1050.0 }
lem = { spacing = 0.006 }

[gravity]
g = [0.0, 0.0, -9.81]

[[tool]]
name = "sphere"
shape = "sphere"
radius = 0.008
trajectory = { type = "indent", start = [0.002, 0.001, 0.033], direction = [0.0, 0.0, -1.0], depth = 0.006, t_load = 1.0, t_unload = 1.0 }

[solver]
n_steps = 6

[output]
probes = [{ name = "sink", type = "point_displacement", point = [0.0, 0.0, 0.025], component = "z" }]
"""


@pytest.fixture(scope="module")
def lem_run(tmp_path_factory, ell):
    """(scene file, output folder) of one ``tissuejax run`` of :data:`SCENE` (the same body sizes
    as the ``ell`` fixture, so the compiled solve is shared)."""
    from tissuejax.cli import main

    d = tmp_path_factory.mktemp("lem_run")
    path = d / "lem_small.toml"
    path.write_text(SCENE)
    assert main(["run", str(path), "--out", str(d / "out"), "--no-progress"]) == 0
    return path, d / "out"


def test_lem_scene_runs(lem_run, ell):
    """An LEM scene runs through ``tissuejax run``: results (standard schema), an XDMF surface
    series, a force that rises with depth and falls back; the shipped lem_liver scene parses;
    LEM-specific key errors."""
    from tissuejax import output
    from tissuejax import scene as sc

    path, out = lem_run
    r = output.read_results(out / "results.h5")
    F, depth = r["outputs"]["sphere_force"], r["outputs"]["sphere_depth"]
    np.testing.assert_allclose(depth, [0, 0.002, 0.004, 0.006, 0.004, 0.002, 0], atol=1e-12)
    assert np.all(np.diff(F[:4]) > 0) and F[3] > 0.05 and np.allclose(F[:4], F[::-1][:4])
    assert r["positions"].shape == (7, ell[0].surface_nodes.shape[0], 3)
    assert r["outputs"]["sink"][3] < 0 and (out / "frames.xdmf").is_file() and (out / "frames.h5").is_file()
    full = sc.builtin("lem_liver")
    assert full.bodies[0].model == "lem" and full.bodies[0].lem.spacing == 0.0035 and full.tools[0].shape == "sphere"
    bad = {
        "body.0.lem.spacng=0.01": "unknown key 'body[0].lem.spacng'",
        "tool.0.contact={stiffness=1.0}": "imposes the contact displacements",
        "body.0.material.nu=0.45": "unknown key 'body[0].material.nu'",
        "scene.kind=dynamic": "not available for a long-element body",
    }
    for override, msg in bad.items():
        with pytest.raises(sc.SceneError, match=re.escape(msg)):
            sc.load_scene(path, [override])


def test_lem_frames_have_the_fem_layout(lem_run, ell, tmp_path):
    """The LEM run's frames.xdmf is written like a FEM run's (one output.XdmfSeriesWriter, staged
    in the run folder): the same grid layout — no static mesh grid beside the time collection,
    frame 0 holds the mesh, the later frames include it —, triangles instead of tetrahedra, the
    run id of results.h5; read back with meshio, its times are the results times and its u the
    results positions minus the rest surface."""
    import h5py
    import meshio

    from helpers import xdmf_layout
    from tissuejax import mesh as tm
    from tissuejax import output

    _, out = lem_run
    r = output.read_results(out / "results.h5")
    folder = output.RunFolder(tmp_path, ("frames.h5", "frames.xdmf"))  # a FEM run's writer, as scene.py calls it
    with output.XdmfSeriesWriter(folder.path / "frames.xdmf", tm.beam((2, 1, 1)), run_id=folder.run_id, opener=folder.stage_path) as w:
        for k in range(3):
            w.write(float(k), w.mesh.nodes + 1e-3 * k)
    folder.commit()
    lem_lay, fem_lay = xdmf_layout(out / "frames.xdmf"), xdmf_layout(tmp_path / "frames.xdmf")
    assert lem_lay["domain"] == fem_lay["domain"] == [("Grid", "Collection", "Temporal"), ("Information", None, None)]
    assert lem_lay["first"] == fem_lay["first"] and lem_lay["later"] == fem_lay["later"]
    assert lem_lay["names"] == [f"step{k}" for k in range(len(r["times"]))]
    assert lem_lay["topology"] == {"Triangle"} and fem_lay["topology"] == {"Tetrahedron"}
    with h5py.File(out / "frames.h5") as h:
        assert h.attrs["run_id"] == r["attrs"]["run_id"]

    body = ell[0]
    rest = np.asarray(body.surface_nodes)
    with meshio.xdmf.TimeSeriesReader(out / "frames.xdmf") as rd:
        points, cells = rd.read_points_cells()
        frames = [rd.read_data(k) for k in range(rd.num_steps)]
    np.testing.assert_array_equal(points, rest)
    assert len(cells) == 1 and cells[0].type == "triangle"
    np.testing.assert_array_equal(cells[0].data, np.asarray(body.triangles))
    assert [f[0] for f in frames] == list(r["times"])
    for k, (_, pd, cd) in enumerate(frames):
        assert set(pd) == {"u"} and cd == {}
        np.testing.assert_array_equal(pd["u"], r["positions"][k] - rest)
