"""Physics tests of the tetrahedral FEM energies (tissuejax.models.fem).

Everything runs in float64 (tests/conftest.py).  Reference numbers of the homogeneous
uniaxial tests are the published tables of VALIDATION §1.4 (E = 10 kPa, ν = 0.45,
μ = 3448.276 Pa, λ = 31034.483 Pa), plus their exact closed forms.

Jitted functions are shared at module level; ``jax.jit`` caches one compilation per law
(``TetBody.law`` is static metadata) and per mesh size, so the whole file compiles each
law only a few times.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq, minimize_scalar
from scipy.spatial.transform import Rotation

from tissuejax import mesh as tmesh
from tissuejax.math import eigh as meigh
from tissuejax.math import polar as mpolar
from tissuejax.math import small as msmall
from tissuejax.models import fem

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

E_TISSUE = 10e3  # Pa
NU_TISSUE = 0.45
MU_PUBLISHED = 3448.276  # Pa, VALIDATION §1.4 (3 decimals)
LAM_PUBLISHED = 31034.483  # Pa
NONLINEAR = ("stvk", "corotational", "stable_neohookean", "neohookean")

# ----------------------------------------------------------------------------------------
# Shared jitted functions
energy_j = jax.jit(fem.energy)
energy_ref_j = jax.jit(fem.energy_reference)
grad_j = jax.jit(jax.grad(fem.energy))
grad_ref_j = jax.jit(jax.grad(fem.energy_reference))
gradient_j = jax.jit(fem.gradient)
pgrad_j = jax.jit(jax.grad(fem.energy, argnums=2))
pgrad_ref_j = jax.jit(jax.grad(fem.energy_reference, argnums=2))
piola_j = jax.jit(fem.first_piola, static_argnums=0)
psi_j = jax.jit(fem.psi, static_argnums=0)
polar_j = jax.jit(fem.polar_rotation)
dpsi_dmu_j = jax.jit(
    lambda law, F, mu, lam: jax.vmap(jax.grad(lambda Fe, m, l: fem.psi(law, Fe, m, l), argnums=1))(F, mu, lam),
    static_argnums=0,
)


@jax.jit
def hvp_j(x, d, body, params):
    """Hessian-vector product through the custom_jvp fast path: jvp of grad(energy)."""
    return jax.jvp(lambda y: jax.grad(fem.energy)(y, body, params), (x,), (d,))[1]


@jax.jit
def hvp_ref_j(x, d, body, params):
    """Hessian-vector product by plain autodiff of the reference energy."""
    return jax.jvp(lambda y: jax.grad(fem.energy_reference)(y, body, params), (x,), (d,))[1]


def _relnorm(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _mu_lam(E=E_TISSUE, nu=NU_TISSUE):
    mu, lam = fem.lame(E, nu)
    return jnp.asarray(mu, jnp.float64), jnp.asarray(lam, jnp.float64)


def _bodies(mesh):
    return {law: fem.make_body(mesh, law) for law in fem.LAWS}


# ----------------------------------------------------------------------------------------
# Fixtures
@pytest.fixture(scope="module")
def small():
    """An anisotropic 2×2×2 box (0.04 × 0.03 × 0.02 m, tissue scale) with a body per law."""
    mesh = tmesh.box(2, 2, 2, size=(0.04, 0.03, 0.02))
    params = fem.make_params(mesh, E_TISSUE, NU_TISSUE, 1000.0)
    h = 0.01  # smallest cell edge [m]
    return mesh, _bodies(mesh), params, h


@pytest.fixture(scope="module")
def deformed(small):
    """A mildly deformed state of the small box (displacements ±0.05 h, no inversion)."""
    mesh, bodies, params, h = small
    rng = np.random.default_rng(20240611)
    x = jnp.asarray(mesh.nodes + 0.05 * h * rng.uniform(-1.0, 1.0, mesh.nodes.shape))
    J = np.linalg.det(np.asarray(fem.deformation_gradient(x, bodies["linear"])))
    assert J.min() > 0.7, J.min()
    return x


@pytest.fixture(scope="module")
def unit_cube():
    mesh = tmesh.box(2, 2, 2)  # unit cube, face areas 1 m²
    return mesh, _bodies(mesh), fem.make_params(mesh, E_TISSUE, NU_TISSUE, 1000.0)


@pytest.fixture(scope="module")
def patch():
    """box(3,3,3) of the unit cube with the 8 interior nodes randomly moved by ±0.15 h."""
    base = tmesh.box(3, 3, 3)
    h = 1.0 / 3.0
    interior = np.setdiff1d(np.arange(base.n_nodes), base.surface_nodes())
    assert interior.size == 8
    rng = np.random.default_rng(7)
    nodes = base.nodes.copy()
    nodes[interior] += 0.15 * h * rng.uniform(-1.0, 1.0, (interior.size, 3))
    mesh = tmesh.Mesh.from_tets(nodes, base.tets, node_sets=base.node_sets)
    assert mesh.volumes().min() > 0.05 * h**3 / 6
    assert np.abs(mesh.nodes[interior] - base.nodes[interior]).max() > 0.1 * h  # really irregular
    return mesh, _bodies(mesh), fem.make_params(mesh, E_TISSUE, NU_TISSUE, 1000.0), interior, h


@pytest.fixture(scope="module")
def single_tet():
    nodes = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    mesh = tmesh.Mesh.from_tets(nodes, np.array([[0, 1, 2, 3]]))
    return mesh, _bodies(mesh), fem.make_params(mesh, E_TISSUE, NU_TISSUE, 1000.0)


def _rotations():
    rots = list(Rotation.random(4, random_state=11).as_matrix())
    rots.append(Rotation.from_rotvec([math.pi, 0.0, 0.0]).as_matrix())  # half turn
    rots.append(Rotation.from_rotvec(math.pi * np.array([1.0, 1.0, -1.0]) / math.sqrt(3)).as_matrix())
    rots.append(Rotation.from_rotvec([0.0, 0.0, 1e-7]).as_matrix())  # tiny
    return rots


# ----------------------------------------------------------------------------------------
# 1. Rigid-motion invariance
@pytest.mark.parametrize("law", NONLINEAR)
def test_rigid_motion_gives_zero_energy_and_force(law, small):
    mesh, bodies, params, h = small
    body = bodies[law]
    X = np.asarray(mesh.nodes)
    # typical scales: a 1 % uniaxial stretch
    xs = jnp.asarray(X * np.array([1.01, 1.0, 1.0]))
    e_scale = float(energy_j(xs, body, params))
    f_scale = float(jnp.max(jnp.abs(grad_j(xs, body, params))))
    assert e_scale > 0 and f_scale > 0
    rng = np.random.default_rng(3)
    for R in _rotations():
        t = rng.uniform(-2.0, 2.0, 3) * 0.04  # translations of the order of the body size
        x = jnp.asarray(X @ R.T + t)
        e = float(energy_j(x, body, params))
        g = np.asarray(grad_j(x, body, params))
        g_hand = np.asarray(gradient_j(x, body, params))
        assert abs(e) <= 1e-9 * e_scale, (law, e, e_scale)
        assert np.abs(g).max() <= 1e-9 * f_scale, (law, np.abs(g).max(), f_scale)
        assert np.abs(g_hand).max() <= 1e-9 * f_scale


@pytest.mark.parametrize("law", NONLINEAR)
def test_objectivity_of_deformed_state(law, small, deformed):
    """E(Qx + t) = E(x), g(Qx + t) = Q g(x), and the internal forces carry no net force or
    net moment (balance of angular momentum) in any deformed state."""
    mesh, bodies, params, h = small
    body = bodies[law]
    x = np.asarray(deformed)
    e0 = float(energy_j(deformed, body, params))
    g0 = np.asarray(grad_j(deformed, body, params))
    scale = np.abs(g0).max()
    assert np.abs(g0.sum(axis=0)).max() <= 1e-11 * scale * mesh.n_nodes
    moment = np.cross(x, g0).sum(axis=0)
    assert np.abs(moment).max() <= 1e-11 * scale * 0.05 * mesh.n_nodes, moment
    for R in _rotations()[:5]:
        t = np.array([0.3, -0.1, 0.05])
        xr = jnp.asarray(x @ R.T + t)
        assert abs(float(energy_j(xr, body, params)) - e0) <= 1e-10 * e0
        gr = np.asarray(grad_j(xr, body, params))
        assert np.abs(gr - g0 @ R.T).max() <= 1e-10 * scale


def test_linear_law_is_not_rotation_invariant(small):
    """Known limitation of the small-strain law: a finite rigid rotation stores energy.
    For a rotation θ about z, ε = diag(cos θ − 1, cos θ − 1, 0), so exactly
    Ψ = 2(μ + λ)(1 − cos θ)²."""
    mesh, bodies, params, h = small
    body = bodies["linear"]
    X = np.asarray(mesh.nodes)
    # translations alone are still free
    assert abs(float(energy_j(jnp.asarray(X + 0.7), body, params))) < 1e-20
    theta = math.radians(30.0)
    R = Rotation.from_rotvec([0.0, 0.0, theta]).as_matrix()
    e = float(energy_j(jnp.asarray(X @ R.T), body, params))
    mu, lam = (float(v) for v in fem.lame(E_TISSUE, NU_TISSUE))
    expected = mesh.total_volume() * 2.0 * (mu + lam) * (1.0 - math.cos(theta)) ** 2
    assert e > 0
    assert e == pytest.approx(expected, rel=1e-10)
    assert float(jnp.max(jnp.abs(grad_j(jnp.asarray(X @ R.T), body, params)))) > 1.0  # spurious forces [N]


# ----------------------------------------------------------------------------------------
# 2. Homogeneous uniaxial stress (VALIDATION §1.4)
SVK_TABLE = [  # λs, P11 [Pa], λt
    (0.5, -1875.0, 1.15650),
    (0.8, -1440.0, 1.07796),
    (0.9, -855.0, 1.04187),
    (1.1, 1155.0, 0.95158),
    (1.2, 2640.0, 0.89554),
    (1.5, 9375.0, 0.66144),
]
NH_TABLE = [  # λs, P11 [Pa], λt, J
    (0.5, -10861.03, 1.35087, 0.91242),
    (0.8, -2499.30, 1.10446, 0.97587),
    (0.9, -1107.13, 1.04831, 0.98906),
    (1.1, 917.03, 0.95784, 1.00921),
    (1.2, 1702.39, 0.92063, 1.01708),
    (1.5, 3586.14, 0.83068, 1.03504),
    (2.0, 5987.96, 0.72594, 1.05396),
]
TABLE_5DIGITS = 5e-6 + 1e-12  # half a unit of the 5th printed decimal


def _P(law, ls, lt):
    mu, lam = _mu_lam()
    return np.asarray(piola_j(law, jnp.diag(jnp.array([ls, lt, lt])), mu, lam))


def _lateral_stretch(law, ls, lo=0.3, hi=2.5):
    """Traction-free lateral stretch: root of P22(λt) = 0 of ``first_piola``."""
    return brentq(lambda lt: float(_P(law, ls, lt)[1, 1]), lo, hi, xtol=1e-15, rtol=1e-15, maxiter=200)


def _nh_closed_form(ls, E=E_TISSUE, nu=NU_TISSUE):
    """VALIDATION §1.4, pure NumPy: μ(λt² − 1) + λ ln(λs λt²) = 0, σ11 = [μ(λs²−1) + λ ln J]/J,
    P11 = J σ11 / λs."""
    mu = E / (2 * (1 + nu))
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    lt = brentq(lambda t: mu * (t * t - 1) + lam * math.log(ls * t * t), 0.2, 3.0, xtol=1e-15, rtol=1e-15)
    J = ls * lt * lt
    sigma11 = (mu * (ls * ls - 1) + lam * math.log(J)) / J
    return J * sigma11 / ls, lt, J


def test_lame_matches_published_values():
    mu, lam = (float(v) for v in fem.lame(E_TISSUE, NU_TISSUE))
    assert abs(mu - MU_PUBLISHED) <= 5e-4
    assert abs(lam - LAM_PUBLISHED) <= 5e-4


@pytest.mark.parametrize("ls,P11_tab,lt_tab", SVK_TABLE)
def test_svk_uniaxial_stress_table(ls, P11_tab, lt_tab):
    lt = math.sqrt(1.0 - NU_TISSUE * (ls * ls - 1.0))  # closed form, exact for SVK
    assert abs(lt - lt_tab) <= TABLE_5DIGITS
    P = _P("stvk", ls, lt)
    P11_closed = E_TISSUE * ls * (ls * ls - 1.0) / 2.0
    assert P[0, 0] == pytest.approx(P11_tab, rel=1e-6)
    assert P[0, 0] == pytest.approx(P11_closed, rel=1e-12)
    # lateral faces traction free at the closed-form λt, and no shear
    assert abs(P[1, 1]) <= 1e-10 * E_TISSUE and abs(P[2, 2]) <= 1e-10 * E_TISSUE
    assert np.abs(P - np.diag(np.diag(P))).max() == 0.0
    # the root of P22 found numerically is the closed form
    assert _lateral_stretch("stvk", ls, 0.3, 1.9) == pytest.approx(lt, abs=1e-12)


def test_svk_uniaxial_no_real_lateral_stretch_beyond_limit():
    """At λs = 2 the table gives P11 = 30 kPa but λt is imaginary (λs² > 1 + 1/ν)."""
    ls = 2.0
    assert E_TISSUE * ls * (ls**2 - 1) / 2 == 30000.0
    assert 1.0 - NU_TISSUE * (ls**2 - 1.0) < 0.0
    # P22 > 0 for every real λt: no traction-free lateral state exists
    lts = np.linspace(1e-3, 2.0, 400)
    assert min(_P("stvk", ls, lt)[1, 1] for lt in lts) > 0.0


def test_svk_compression_extremum_and_collapse():
    """min P11 = −E/(3√3) at λs = 1/√3, then P11 → 0 as λs → 0 (the SVK collapse)."""

    def P11(ls):
        lt = math.sqrt(1.0 - NU_TISSUE * (ls * ls - 1.0))
        return float(_P("stvk", ls, lt)[0, 0])

    res = minimize_scalar(P11, bounds=(0.2, 1.0), method="bounded", options=dict(xatol=1e-10))
    assert res.fun == pytest.approx(-E_TISSUE / (3.0 * math.sqrt(3.0)), rel=1e-6)
    assert res.x == pytest.approx(1.0 / math.sqrt(3.0), rel=1e-6)
    grid = np.linspace(0.05, 1.0, 2001)
    assert min(P11(v) for v in grid[::10]) >= res.fun - 1e-9 * E_TISSUE
    assert abs(P11(0.01)) < 0.03 * abs(res.fun)  # collapse: almost no resistance


@pytest.mark.parametrize("ls,P11_tab,lt_tab,J_tab", NH_TABLE)
def test_neohookean_uniaxial_stress_table(ls, P11_tab, lt_tab, J_tab):
    lt = _lateral_stretch("neohookean", ls)
    P = _P("neohookean", ls, lt)
    P11 = P[0, 0]
    P11_exact, lt_exact, J_exact = _nh_closed_form(ls)
    # the hard check: exact closed form of VALIDATION §1.4
    assert lt == pytest.approx(lt_exact, abs=1e-12)
    assert P11 == pytest.approx(P11_exact, rel=1e-9)
    # the published table, to its printed digits (2 decimals for P, 5 for λt and J)
    assert P11 == pytest.approx(P11_tab, rel=max(1e-6, 0.006 / abs(P11_tab)))
    assert abs(lt - lt_tab) <= TABLE_5DIGITS
    assert abs(ls * lt * lt - J_tab) <= TABLE_5DIGITS
    assert abs(J_exact - ls * lt * lt) <= 1e-12
    assert abs(P[2, 2]) <= 1e-9 * E_TISSUE
    assert np.abs(P - np.diag(np.diag(P))).max() == 0.0


@pytest.mark.parametrize("law", fem.LAWS)
def test_small_uniaxial_strain_recovers_young_and_poisson(law):
    """Every law linearises to Hooke's law with (E, ν): at λs = 1 + 1e-6 the traction-free
    uniaxial test gives P11/(λs − 1) = E and (1 − λt)/(λs − 1) = ν to O(strain)."""
    d = 1e-6
    lt = _lateral_stretch(law, 1.0 + d, 0.9, 1.1)
    P11 = float(_P(law, 1.0 + d, lt)[0, 0])
    assert P11 / d == pytest.approx(E_TISSUE, rel=2e-5)
    assert (1.0 - lt) / d == pytest.approx(NU_TISSUE, rel=2e-5)


@pytest.mark.parametrize("law", ["stvk", "neohookean"])
def test_uniaxial_reaction_on_fe_mesh(law, unit_cube):
    """A homogeneous F = diag(λs, λt, λt) prescribed on all nodes of a unit-cube mesh: the
    total nodal reaction on the x = max face divided by its area (1 m²) is P11, the lateral
    faces carry no net force and the interior node is in equilibrium (exact for P1)."""
    mesh, bodies, params = unit_cube
    body = bodies[law]
    X = mesh.nodes
    xmax, xmin, ymax, zmin = (mesh.node_sets[k] for k in ("xmax", "xmin", "ymax", "zmin"))
    interior = np.setdiff1d(np.arange(mesh.n_nodes), mesh.surface_nodes())
    assert interior.size == 1
    table = SVK_TABLE if law == "stvk" else NH_TABLE
    for row in table:
        ls, P11_tab = row[0], row[1]
        if law == "stvk":
            lt = math.sqrt(1.0 - NU_TISSUE * (ls * ls - 1.0))
            P11_ref, rtol = P11_tab, 1e-6
        else:
            lt = _lateral_stretch(law, ls)
            P11_ref, rtol = _nh_closed_form(ls)[0], 1e-9
        x = jnp.asarray(X * np.array([ls, lt, lt]))
        g = np.asarray(grad_j(x, body, params))  # = external force needed to hold x [N]
        area = 1.0
        assert g[xmax, 0].sum() / area == pytest.approx(P11_ref, rel=rtol)
        assert g[xmin, 0].sum() / area == pytest.approx(-P11_ref, rel=rtol)
        assert abs(g[ymax, 1].sum()) <= 1e-9 * E_TISSUE
        assert abs(g[zmin, 2].sum()) <= 1e-9 * E_TISSUE
        assert np.abs(g[interior]).max() <= 1e-10 * E_TISSUE


# ----------------------------------------------------------------------------------------
# 3. Patch test on an irregular mesh
def _consistent_traction(mesh, P):
    """Exact nodal forces of a uniform stress P on a P1 mesh: every surface triangle t with
    rest area A_t and outward normal N_t gives P N_t A_t / 3 to each of its corners."""
    p = mesh.nodes[mesh.surface]
    NA = 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # N_t A_t (outward)
    f = np.zeros_like(mesh.nodes)
    for c in range(3):
        np.add.at(f, mesh.surface[:, c], NA @ P.T / 3.0)
    return f


@pytest.mark.parametrize("law", fem.LAWS)
def test_patch_test_irregular_mesh(law, patch):
    mesh, bodies, params, interior, h = patch
    body = bodies[law]
    rng = np.random.default_rng(100 + fem.LAWS.index(law))
    amp = 1e-3 if law == "linear" else 0.2  # small strain for the linear law
    A = np.eye(3) + amp * rng.uniform(-1.0, 1.0, (3, 3))
    assert np.linalg.det(A) > 0.5
    b = rng.uniform(-0.5, 0.5, 3)
    x = jnp.asarray(mesh.nodes @ A.T + b)
    mu, lam = _mu_lam()
    P = np.asarray(piola_j(law, jnp.asarray(A), mu, lam))
    f_scale = np.linalg.norm(P) * h * h  # typical nodal force of this stress
    g = np.asarray(grad_j(x, body, params))
    # every element has the same F = A ...
    F = np.asarray(fem.deformation_gradient(x, body))
    assert np.abs(F - A).max() <= 1e-13
    # ... so the interior nodes are in equilibrium
    assert np.abs(g[interior]).max() <= 1e-10 * f_scale, np.abs(g[interior]).max() / f_scale
    # boundary nodal forces are the consistent nodal loads of the traction P N
    assert np.abs(g - _consistent_traction(mesh, P)).max() <= 1e-10 * f_scale
    # face resultants: Σ_face g = P N area.  (Edge nodes also carry load from the two
    # neighbouring faces, but on a box those strips come in opposite pairs and cancel.)
    for name, N in [("xmin", (-1, 0, 0)), ("xmax", (1, 0, 0)), ("ymin", (0, -1, 0)), ("ymax", (0, 1, 0)), ("zmin", (0, 0, -1)), ("zmax", (0, 0, 1))]:
        R = g[mesh.node_sets[name]].sum(axis=0)
        assert np.abs(R - P @ np.asarray(N, float) * 1.0).max() <= 1e-10 * np.linalg.norm(P), (name, R)
    assert np.abs(g.sum(axis=0)).max() <= 1e-10 * np.linalg.norm(P)


# ----------------------------------------------------------------------------------------
# 4. Autodiff vs finite differences
@pytest.mark.parametrize("law", fem.LAWS)
def test_gradient_paths_agree(law, small, deformed):
    """fem.gradient (hand-written P), jax.grad of the custom_jvp energy and jax.grad of the
    plain autodiff reference agree to round-off; energy == energy_reference."""
    mesh, bodies, params, h = small
    body = bodies[law]
    g = grad_j(deformed, body, params)
    assert _relnorm(gradient_j(deformed, body, params), g) <= 1e-12
    assert _relnorm(g, grad_ref_j(deformed, body, params)) <= 1e-12
    e, er = float(energy_j(deformed, body, params)), float(energy_ref_j(deformed, body, params))
    assert e == pytest.approx(er, rel=1e-14)
    assert e > 0


@pytest.mark.parametrize("law", fem.LAWS)
def test_gradient_vs_finite_differences(law, small, deformed):
    mesh, bodies, params, h = small
    body = bodies[law]
    g = np.asarray(grad_j(deformed, body, params))
    rng = np.random.default_rng(5)
    eps = 1e-6  # displacement eps * d, |d|_inf = h
    dirs = [rng.uniform(-1.0, 1.0, mesh.nodes.shape) * h for _ in range(3)]
    dirs.append(g / np.abs(g).max() * h)
    for d in dirs:
        dj = jnp.asarray(d)
        fd = (float(energy_j(deformed + eps * dj, body, params)) - float(energy_j(deformed - eps * dj, body, params))) / (2 * eps)
        ad = float(np.sum(g * d))
        assert abs(fd - ad) <= 1e-6 * abs(ad), (law, fd, ad)


# corotational: 8 s (compile-bound) for the parameter gradient, in the slow suite; the
# parameter gradients of the other laws and the corotational energy, forces and Hessian stay
_LAWS_FAST = [pytest.param(law, marks=pytest.mark.slow) if law == "corotational" else law for law in fem.LAWS]


@pytest.mark.parametrize("law", fem.LAWS)
def test_hessian_vector_product(law, small, deformed):
    """jvp(grad(energy)) vs central differences of the gradient, vs plain autodiff of the
    reference energy, and symmetry of the Hessian (the stress is a true potential's)."""
    mesh, bodies, params, h = small
    body = bodies[law]
    rng = np.random.default_rng(6)
    d1 = jnp.asarray(rng.uniform(-1.0, 1.0, mesh.nodes.shape) * h)
    d2 = jnp.asarray(rng.uniform(-1.0, 1.0, mesh.nodes.shape) * h)
    Hd1 = np.asarray(hvp_j(deformed, d1, body, params))
    eps = 1e-6
    fd = (np.asarray(grad_j(deformed + eps * d1, body, params)) - np.asarray(grad_j(deformed - eps * d1, body, params))) / (2 * eps)
    assert _relnorm(Hd1, fd) <= 1e-6, (law, _relnorm(Hd1, fd))
    assert _relnorm(Hd1, hvp_ref_j(deformed, d1, body, params)) <= 1e-10
    Hd2 = np.asarray(hvp_j(deformed, d2, body, params))
    a, b = float(np.sum(np.asarray(d2) * Hd1)), float(np.sum(np.asarray(d1) * Hd2))
    assert a == pytest.approx(b, rel=1e-10)


@pytest.mark.parametrize("law", _LAWS_FAST)
def test_parameter_gradient_vs_finite_differences(law, small, deformed):
    mesh, bodies, params, h = small
    body = bodies[law]
    pg = pgrad_j(deformed, body, params)
    pg_ref = pgrad_ref_j(deformed, body, params)
    assert _relnorm(pg.mu, pg_ref.mu) <= 1e-12 and _relnorm(pg.lam, pg_ref.lam) <= 1e-12
    assert float(jnp.max(jnp.abs(pg.rho))) == 0.0  # elastic energy does not depend on ρ
    rng = np.random.default_rng(8)
    dmu = jnp.asarray(rng.uniform(-0.5, 0.5, mesh.n_tets)) * params.mu
    dlam = jnp.asarray(rng.uniform(-0.5, 0.5, mesh.n_tets)) * params.lam
    eps = 1e-6

    def E_at(s):
        return float(energy_j(deformed, body, params._replace(mu=params.mu + s * dmu, lam=params.lam + s * dlam)))

    fd = (E_at(eps) - E_at(-eps)) / (2 * eps)
    ad = float(jnp.sum(pg.mu * dmu) + jnp.sum(pg.lam * dlam))
    assert abs(fd - ad) <= 1e-8 * abs(ad), (law, fd, ad)
    # per-element check: ∂E/∂μ_e = V_e ∂Ψ/∂μ (F_e)
    F = fem.deformation_gradient(deformed, body)
    dpsi_dmu = dpsi_dmu_j(law, F, params.mu, params.lam)
    assert _relnorm(pg.mu, body.vol * dpsi_dmu) <= 1e-12


def test_rest_geometry_gradient_matches_reference(small, deformed):
    """The custom_jvp also passes exact derivatives with respect to the rest geometry
    (grad_n, vol) through: compare with plain autodiff of energy_reference."""
    law = "stable_neohookean"
    mesh, bodies, params, h = small
    body = bodies[law]
    gb = jax.jit(jax.grad(fem.energy, argnums=1, allow_int=True))(deformed, body, params)
    gb_ref = jax.jit(jax.grad(fem.energy_reference, argnums=1, allow_int=True))(deformed, body, params)
    assert _relnorm(gb.vol, gb_ref.vol) <= 1e-12
    assert _relnorm(gb.grad_n, gb_ref.grad_n) <= 1e-12
    # ∂E/∂V_e = Ψ(F_e)
    F = fem.deformation_gradient(deformed, body)
    assert _relnorm(gb.vol, fem.psi(law, F, params.mu, params.lam)) <= 1e-12


# ----------------------------------------------------------------------------------------
# 5. All laws coincide at small strain
def test_laws_agree_at_small_strain(small):
    mesh, bodies, params, h = small
    rng = np.random.default_rng(9)
    U = rng.uniform(-1.0, 1.0, mesh.nodes.shape) * h
    diffs = {}
    for amp, tol in [(1e-4, 1e-3), (1e-6, 1e-5)]:
        x = jnp.asarray(mesh.nodes + amp * U)
        e_lin = float(energy_j(x, bodies["linear"], params))
        g_lin = np.asarray(grad_j(x, bodies["linear"], params))
        for law in NONLINEAR:
            e = float(energy_j(x, bodies[law], params))
            g = np.asarray(grad_j(x, bodies[law], params))
            de, dg = abs(e - e_lin) / e_lin, _relnorm(g, g_lin)
            assert de <= tol, (law, amp, de)
            assert dg <= tol, (law, amp, dg)
            diffs[law, amp] = (de, dg)
    # the difference is O(strain): 100× smaller strain → ~100× smaller gradient difference
    for law in NONLINEAR:
        ratio = diffs[law, 1e-4][1] / diffs[law, 1e-6][1]
        assert 50 < ratio < 200, (law, ratio)
    # energies too, where round-off allows: for the neo-Hookean family Ψ ~ μ ε² ≈ 1e-9 Pa
    # at ε = 1e-6 is the difference of O(μ ε) terms (μ/2(I_C − 3) and −μ(J − 1) or −μ ln J),
    # so its relative round-off is ~1e-6 there and the energy ratio is not resolved.
    for law in ("stvk", "corotational"):
        ratio = diffs[law, 1e-4][0] / diffs[law, 1e-6][0]
        assert 50 < ratio < 200, (law, ratio)


# ----------------------------------------------------------------------------------------
# 6. Inversion
def _pushed(body, s):
    # node 0 moved along the normal n = (1,1,1)/√3 of its opposite face (x+y+z = 1): x0 = s(1,1,1).
    # The face is crossed at s = 1/3 (its centroid); J = 1 − 3s.
    return body.rest.at[0].set(s * jnp.ones(3))


@pytest.mark.parametrize("law", ["stable_neohookean", "corotational"])
def test_inversion_safe_laws_push_back(law, single_tet):
    mesh, bodies, params = single_tet
    body = bodies[law]
    mu, lam = (float(v) for v in fem.lame(E_TISSUE, NU_TISSUE))
    V = 1.0 / 6.0
    # corotational with the rotation variant of R: R = I while s < 2/3 (beyond, a half-turn
    # maximises tr(RᵀF) and the element is pushed towards the inverted state, the known
    # corotational failure), so the s-range after inversion is kept below 2/3 for it.
    ss = [0.05, 0.2, 0.3, 1 / 3 - 1e-7, 1 / 3, 1 / 3 + 1e-7, 0.36, 0.45, 0.6] + ([0.8, 1.0, 1.5] if law == "stable_neohookean" else [])
    for s in ss:
        x = _pushed(body, s)
        e = float(energy_j(x, body, params))
        g = np.asarray(grad_j(x, body, params))
        assert np.isfinite(e) and np.all(np.isfinite(g))
        back = -np.ones(3)  # towards the rest position (0,0,0)
        force = -g[0]
        assert float(force @ back) > 0.0, (law, s, force)
        # closed forms along this path: F = I − s 1 1ᵀ, I_C = 3 − 6s + 9s², J = 1 − 3s
        if law == "stable_neohookean":
            lh = lam + mu
            psi = 0.5 * mu * (-6 * s + 9 * s * s) + 0.5 * lh * (-3 * s - mu / lh) ** 2 - 0.5 * mu**2 / lh
            dpsi = 9 * s * (mu + lh)
        else:
            psi = 9 * s * s * (mu + lam / 2)
            dpsi = 18 * s * (mu + lam / 2)
        assert e == pytest.approx(V * psi, rel=1e-10)
        assert g[0] == pytest.approx(V * dpsi / 3 * np.ones(3), rel=1e-8)
    # finite far beyond inversion, even where corotational no longer pushes back
    for s in (0.8, 1.0, 3.0):
        assert np.isfinite(float(energy_j(_pushed(body, s), body, params)))


def test_neohookean_raises_on_inverted_element(single_tet):
    mesh, bodies, params = single_tet
    body = bodies["neohookean"]
    ok = _pushed(body, 0.2)
    assert np.isfinite(float(energy_j(ok, body, params)))
    assert np.all(np.isfinite(np.asarray(grad_j(ok, body, params))))
    bad = _pushed(body, 0.5)  # J = −0.5

    def check(fn):
        with pytest.raises(Exception) as info:
            jax.block_until_ready(fn())
        msg = str(info.value)
        assert "J = det F <= 0" in msg or "inverted" in msg, msg[:500]

    check(lambda: fem.energy(bad, body, params))
    check(lambda: energy_j(bad, body, params))
    check(lambda: grad_j(bad, body, params))
    check(lambda: gradient_j(bad, body, params))
    check(lambda: jax.jit(lambda x: fem.energy(x, body, params))(bad))


def _svd_rotation(F):
    U, _, Vt = np.linalg.svd(F)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def test_polar_rotation_is_proper_rotation_variant():
    rng = np.random.default_rng(12)
    Fs = []
    while len(Fs) < 40:
        F = rng.normal(size=(3, 3))
        s = np.linalg.svd(F, compute_uv=False)
        # keep the rotation unique and well defined: distinct small singular values
        if s[0] / s[2] < 50 and (s[1] - s[2]) > 0.05 * s[0]:
            Fs.append(F)
    Fs = np.stack(Fs)
    assert (np.linalg.det(Fs) < 0).sum() >= 10 and (np.linalg.det(Fs) > 0).sum() >= 10
    R = np.asarray(polar_j(jnp.asarray(Fs)))
    assert np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max() <= 1e-12
    assert np.abs(np.linalg.det(R) - 1.0).max() <= 1e-12
    R_svd = np.stack([_svd_rotation(F) for F in Fs])
    assert np.abs(R - R_svd).max() <= 1e-8
    # R maximises tr(RᵀF) over SO(3): S = RᵀF is symmetric
    S = np.einsum("nki,nkj->nij", R, Fs)
    assert np.abs(S - np.swapaxes(S, 1, 2)).max() <= 1e-12 * np.abs(Fs).max()
    # single (unbatched) matrix
    assert np.abs(np.asarray(polar_j(jnp.asarray(Fs[0]))) - R_svd[0]).max() <= 1e-8


def test_polar_rotation_near_flat_and_repeated_stretches():
    """Elements pass through J = 0 when they invert: R must stay the (well-conditioned)
    rotation variant there — it depends on the gaps s_mid ± s_min, not on s_min itself —
    and repeated stretches (uniaxial states, pure rotations) must not break it."""
    Q1 = Rotation.random(random_state=21).as_matrix()
    Q2 = Rotation.random(random_state=22).as_matrix()
    cases = [Q1 @ np.diag([1.3, 0.8, d]) @ Q2 for d in (1e-3, 1e-5, 1e-7, 1e-9, 1e-12, 0.0, -1e-12, -1e-9, -1e-6, -1e-3)]
    cases += [np.eye(3) - (1.0 - d) / 3.0 * np.ones((3, 3)) for d in (1e-4, 1e-8, 0.0, -1e-8)]  # J = d
    cases += [Q1 @ np.diag(s) @ Q2 for s in ([1.2, 1.2, 0.9], [1.1, 0.95, 0.95], [1.0, 1.0, 1.0], [1.2, 1.2, -0.9], [0.7, 0.7, 0.7])]
    cases += [np.diag([1.5, 0.8, 0.8]), np.diag([0.5, 1.35, 1.35])]
    Fs = np.stack(cases)
    R = np.asarray(polar_j(jnp.asarray(Fs)))
    R_svd = np.stack([_svd_rotation(F) for F in Fs])
    orth = np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).reshape(len(cases), -1).max(axis=1)
    err = np.abs(R - R_svd).reshape(len(cases), -1).max(axis=1)
    dets = np.linalg.det(Fs)
    bad = [(f"det F={d:.1e}", f"|RtR-I|={o:.1e}", f"|R-R_svd|={e:.1e}") for d, o, e in zip(dets, orth, err) if not (o <= 1e-10 and e <= 1e-8)]
    assert not bad, bad


def test_polar_rotation_jvp_vs_finite_differences():
    rng = np.random.default_rng(13)
    jvp = jax.jit(lambda F, dF: jax.jvp(fem.polar_rotation, (F,), (dF,)))
    cases = []
    while len(cases) < 4:  # det F > 0, well conditioned
        F = np.eye(3) + 0.4 * rng.normal(size=(3, 3))
        if np.linalg.det(F) > 0.2 and np.linalg.cond(F) < 10:
            cases.append(F)
    for signs in ([2.0, 1.3, -0.5], [1.5, 0.9, -0.3]):  # inverted, s_mid + s_min ≠ 0
        Q1 = Rotation.random(random_state=len(cases)).as_matrix()
        Q2 = Rotation.random(random_state=len(cases) + 50).as_matrix()
        cases.append(Q1 @ np.diag(signs) @ Q2)
    eps = 1e-6
    for F in cases:
        dF = rng.normal(size=(3, 3))
        R, dR = jvp(jnp.asarray(F), jnp.asarray(dF))
        fd = (np.asarray(polar_j(jnp.asarray(F + eps * dF))) - np.asarray(polar_j(jnp.asarray(F - eps * dF)))) / (2 * eps)
        assert _relnorm(dR, fd) <= 1e-7, (np.linalg.det(F), _relnorm(dR, fd))
        # dR = R W with W skew
        W = np.asarray(R).T @ np.asarray(dR)
        assert np.abs(W + W.T).max() <= 1e-12 * np.abs(W).max()


def _polar_cases():
    """One fixed-size batch (compiled once) of hard polar-decomposition inputs, with the
    relative gap (s_mid + sign(det F) s_min)/s_max that conditions the rotation variant."""
    rng = np.random.default_rng(31)
    Q1 = Rotation.random(60, random_state=32).as_matrix()
    Q2 = Rotation.random(60, random_state=33).as_matrix()
    cases = list(rng.normal(size=(80, 3, 3)))  # random, about half inverted
    for k, d in enumerate([1e-2, 1e-5, 1e-8, 1e-11, 1e-14, 0.0, -1e-14, -1e-8, -1e-4, -1e-2]):
        cases.append(Q1[k] @ np.diag([1.7, 0.6, d]) @ Q2[k])  # near-singular, both signs of J
    for k, d in enumerate([-0.2, -0.5, -0.8, -1.1, -0.3]):  # inverted, s_mid + s_min > 0
        cases.append(Q1[20 + k] @ np.diag([2.0, 1.3, d]) @ Q2[20 + k])
    cases += list(Rotation.random(10, random_state=34).as_matrix())  # exact rotations
    cases += [Rotation.from_rotvec([np.pi, 0, 0]).as_matrix(), np.eye(3)]
    for k, sv in enumerate([[1.2, 1.2, 0.9], [1.1, 0.95, 0.95], [0.7, 0.7, 0.7], [1.2, 1.2, -0.9], [1.5, 1.0, 1.0]]):
        cases.append(Q1[40 + k] @ np.diag(sv) @ Q2[40 + k])  # repeated stretches
    cases += [1e4 * cases[0], 1e-4 * cases[1]]  # scale invariance
    Fs = np.stack(cases)
    s = np.linalg.svd(Fs, compute_uv=False)
    gap = (s[:, 1] + np.sign(np.linalg.det(Fs)) * s[:, 2]) / s[:, 0]
    return Fs, gap


def test_polar_rotation_matches_svd_reference():
    """The closed-form R against numpy's SVD rotation variant U diag(1,1,det UVᵀ) Vᵀ to 1e-10
    on random, near-singular (J → 0 from both sides), inverted, exactly rotated, repeated-
    stretch and scaled F, wherever the rotation variant is well posed (gap > 1e-3)."""
    Fs, gap = _polar_cases()
    R = np.asarray(polar_j(jnp.asarray(Fs)))
    R_svd = np.stack([_svd_rotation(F) for F in Fs])
    ok = gap > 1e-3
    assert ok.sum() >= 100 and (np.linalg.det(Fs[ok]) < 0).sum() >= 30
    err = np.abs(R - R_svd).reshape(len(Fs), -1).max(axis=1)
    assert err[ok].max() <= 1e-10, (err[ok].max(), Fs[ok][err[ok].argmax()])
    assert np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max() <= 1e-12
    assert np.abs(np.linalg.det(R) - 1.0).max() <= 1e-12
    # the maximising property holds even where R is not unique (gap ≤ 1e-3)
    trR, trS = np.einsum("nij,nij->n", R, Fs), np.einsum("nij,nij->n", R_svd, Fs)
    assert np.all(trR >= trS - 1e-9 * np.abs(Fs).reshape(len(Fs), -1).max(axis=1))


def test_signed_polar_formula_covers_inverted_elements_without_reflection():
    """The signed closed form (:func:`tissuejax.math.polar.polar_signed`) alone, without the fallback, gives
    the rotation variant for both signs of det F wherever the gap (s_mid + sign(J) s_min)/s_max
    is at least ``POLAR_GAP``: inverted elements, J → 0 from both sides, repeated stretches,
    scaled F.  Its mask marks exactly the elements that need the fallback, and the public
    function agrees with it under ``vmap`` (where the fallback is lazy, not a select)."""
    Fs, gap = _polar_cases()
    Q = Rotation.random(random_state=37).as_matrix()
    degenerate = np.stack(
        [np.zeros((3, 3)), np.outer([1.0, 2, 3], [0.5, -1, 2]), np.diag([1.0, 1, -1]), -np.eye(3), Q @ np.diag([1.4, 0.9, -0.9]), Q @ np.diag([1.4, 0.9, -0.895])]
    )  # gaps 0, 0, 0, 0, 0, 0.0036
    Fs = np.concatenate([Fs, degenerate])
    gap = np.concatenate([gap, [0.0, 0.0, 0.0, 0.0, 0.0, 0.005 / 1.4]])
    R, ok = jax.jit(lambda F: mpolar.polar_signed(msmall.comp(F)))(jnp.asarray(Fs))
    R, ok = np.asarray(msmall.stack33(R)), np.asarray(ok)
    clear = np.abs(gap - mpolar.POLAR_GAP) > 1e-6
    np.testing.assert_array_equal(ok[clear], (gap >= mpolar.POLAR_GAP)[clear])
    assert (np.linalg.det(Fs[ok]) < 0).sum() >= 30 and (~ok).sum() == len(degenerate)
    R_svd = np.stack([_svd_rotation(F) for F in Fs])
    err = np.abs(R - R_svd).reshape(len(Fs), -1).max(axis=1)
    assert err[ok].max() <= 1e-12, (err[ok].max(), gap[ok][err[ok].argmax()])
    orth = np.abs(np.einsum("nki,nkj->nij", R[ok], R[ok]) - np.eye(3)).max()
    assert orth <= 1e-12
    Rv = np.asarray(jax.jit(jax.vmap(fem.polar_rotation))(jnp.asarray(Fs.reshape(-1, 1, 3, 3)))).reshape(Fs.shape)
    np.testing.assert_allclose(Rv, np.asarray(polar_j(jnp.asarray(Fs))), rtol=0, atol=1e-14)


def test_polar_rotation_degenerate_inputs_stay_finite():
    """F = 0, rank-1 F, reflections and the non-unique strongly inverted states
    (s_mid + s_min = 0, e.g. F = diag(1,1,−1) or the pushed-through tet's I − 1 1ᵀ): R stays a
    proper rotation (no NaN); where F has rank ≥ 2 it maximises tr(RᵀF)."""
    Fs = np.stack(
        [
            np.zeros((3, 3)),
            np.outer([1.0, 2, 3], [0.5, -1, 2]),
            np.diag([1.0, 1e-9, 0.0]),
            np.diag([1.0, 1, -1]),
            np.diag([2.0, 1, -1]),
            np.eye(3) - np.ones((3, 3)),
            -np.eye(3),
            Rotation.random(random_state=35).as_matrix() @ np.diag([1.4, 0.9, -0.9]),
        ]
    )
    R = np.asarray(polar_j(jnp.asarray(Fs)))
    assert np.all(np.isfinite(R))
    assert np.abs(np.einsum("nki,nkj->nij", R, R) - np.eye(3)).max() <= 1e-12
    assert np.abs(np.linalg.det(R) - 1.0).max() <= 1e-12
    rank2 = np.linalg.matrix_rank(Fs, tol=1e-6) >= 2
    trR = np.einsum("nij,nij->n", R, Fs)
    trS = np.einsum("nij,nij->n", np.stack([_svd_rotation(F) for F in Fs]), Fs)
    np.testing.assert_allclose(trR[rank2], trS[rank2], rtol=1e-12, atol=1e-12)


def test_polar_dR_vs_central_differences_batch():
    """The analytic dR = R[w]× against central differences of R for a batch that takes the
    reflection branch (inverted elements present) and for the same F without them (the
    component-major path of the fast gradient is checked by test_hessian_vector_product)."""
    Fs, gap = _polar_cases()
    sel = (gap > 0.05) & (np.linalg.svd(Fs, compute_uv=False)[:, 0] < 10)
    Fs = Fs[sel][:48]
    rng = np.random.default_rng(36)
    dF = rng.normal(size=Fs.shape)
    jvp = jax.jit(lambda F, dF: jax.jvp(fem.polar_rotation, (F,), (dF,)))
    eps = 1e-6
    flipped = Fs * np.sign(np.linalg.det(Fs))[:, None, None]  # same batch, no inverted element
    for batch in (Fs, flipped):  # with and without inverted elements (cond branch / not)
        d = dF
        R, dR = (np.asarray(a) for a in jvp(jnp.asarray(batch), jnp.asarray(d)))
        fd = (np.asarray(polar_j(jnp.asarray(batch + eps * d))) - np.asarray(polar_j(jnp.asarray(batch - eps * d)))) / (2 * eps)
        scale = np.abs(fd).reshape(len(batch), -1).max(axis=1)
        rel = np.abs(dR - fd).reshape(len(batch), -1).max(axis=1) / scale
        assert rel.max() <= 2e-7, (rel.max(), np.linalg.det(batch[rel.argmax()]))
        W = np.einsum("nki,nkj->nij", R, dR)
        assert np.abs(W + np.swapaxes(W, 1, 2)).max() <= 1e-11 * np.abs(W).max()


def test_polar_eigen_polynomial():
    """β(s) = 2cos(⅔ arccos s) polynomial (replaces arccos/cos) to 3e-15 on [0, 1], and the
    largest eigenvalue of C = FᵀF against numpy.linalg.eigvalsh, incl. repeated spectra."""
    s = np.linspace(0.0, 1.0, 20001)
    u = 2.0 * s - 1.0
    beta = np.polynomial.polynomial.polyval(u, meigh.BETA)
    assert np.abs(beta - 2.0 * np.cos(2.0 / 3.0 * np.arccos(s))).max() <= 3e-15
    Fs, _ = _polar_cases()
    C = np.einsum("nki,nkj->nij", Fs, Fs)
    C6 = [jnp.asarray(C[:, i, j]) for i, j in msmall.SYM_IJ]
    l1 = np.asarray(jax.jit(meigh.sym_max_eigval)(C6))
    ref = np.linalg.eigvalsh(C)[:, -1]
    np.testing.assert_allclose(l1, ref, rtol=1e-13, atol=1e-300)


def test_gradient_without_stored_soa_layout(small, deformed):
    """A body without the derived ``grad_n_t`` copy (grad_n_t=None) transposes grad_n on the
    fly and gives the same gradient."""
    mesh, bodies, params, h = small
    body = bodies["corotational"]
    import dataclasses

    bare = dataclasses.replace(body, grad_n_t=None)
    np.testing.assert_array_equal(np.asarray(body.grad_n_t), np.transpose(np.asarray(body.grad_n), (1, 2, 0)))
    assert _relnorm(gradient_j(deformed, bare, params), gradient_j(deformed, body, params)) <= 1e-13


# ----------------------------------------------------------------------------------------
# 7. Lamé helpers, parameters and input validation
def test_lame_and_young_poisson_inverse():
    for E, nu in [(10e3, 0.45), (3e5, 0.3), (1.0, -0.5), (2e3, 0.499)]:
        mu, lam = fem.lame(E, nu)
        assert float(mu) == pytest.approx(E / (2 * (1 + nu)), rel=1e-15)
        assert float(lam) == pytest.approx(E * nu / ((1 + nu) * (1 - 2 * nu)), rel=1e-15)
        E2, nu2 = fem.young_poisson(mu, lam)
        assert float(E2) == pytest.approx(E, rel=1e-12)
        assert float(nu2) == pytest.approx(nu, rel=1e-12, abs=1e-15)
    # arrays and autodiff: dμ/dE = 1/(2(1+ν))
    dmu = jax.grad(lambda E: fem.lame(E, 0.45)[0])(10e3)
    assert float(dmu) == pytest.approx(1 / 2.9, rel=1e-14)
    mu, lam = fem.lame(jnp.array([1e3, 2e3]), jnp.array([0.3, 0.4]))
    assert mu.shape == (2,) and lam.shape == (2,)


def test_make_params_regions_and_validation():
    slab = tmesh.layered_slab((0.1, 0.1), [("a", 0.01, 1), ("b", 0.01, 1)], (2, 2))
    assert set(np.unique(slab.regions)) == {0, 1}
    p = fem.make_params(slab, E={"a": 5e3, "b": 20e3}, nu={"a": 0.3, "b": 0.45}, rho={"a": 900.0, "b": 1100.0})
    in_a, in_b = slab.regions == slab.region_id("a"), slab.regions == slab.region_id("b")
    mu_a, lam_a = (float(v) for v in fem.lame(5e3, 0.3))
    mu_b, lam_b = (float(v) for v in fem.lame(20e3, 0.45))
    np.testing.assert_allclose(np.asarray(p.mu)[in_a], mu_a, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(p.mu)[in_b], mu_b, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(p.lam)[in_a], lam_a, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(p.lam)[in_b], lam_b, rtol=1e-15)
    np.testing.assert_array_equal(np.asarray(p.rho)[in_a], 900.0)
    np.testing.assert_array_equal(np.asarray(p.rho)[in_b], 1100.0)
    # the layers sit where the mesh says: "a" below z = 0.01, "b" above
    zc = slab.nodes[slab.tets][:, :, 2].mean(axis=1)
    assert np.all(zc[in_a] < 0.01) and np.all(zc[in_b] > 0.01)
    # scalars and per-element arrays
    assert p.mu.shape == (slab.n_tets,)
    E_arr = np.linspace(1e3, 2e3, slab.n_tets)
    np.testing.assert_allclose(np.asarray(fem.make_params(slab, E=E_arr).mu), E_arr / 2.9, rtol=1e-15)
    # invalid input
    for nu in (0.5, 0.6, -1.0):
        with pytest.raises(ValueError):
            fem.make_params(slab, E=10e3, nu=nu)
    for E in (0.0, -1.0, float("nan"), {"a": 1e3, "b": -1e3}):
        with pytest.raises(ValueError):
            fem.make_params(slab, E=E)
    with pytest.raises(ValueError):
        fem.make_params(slab, rho=0.0)
    with pytest.raises(ValueError, match="b"):
        fem.make_params(slab, E={"a": 10e3})  # region b missing
    with pytest.raises((KeyError, ValueError)):
        fem.make_params(slab, E={"a": 1e3, "b": 1e3, "c": 1e3})  # no such region
    with pytest.raises(ValueError, match="shape"):
        fem.make_params(slab, E=np.ones(slab.n_tets + 1) * 1e3)


def test_make_body_and_shape_errors(small):
    mesh, bodies, params, h = small
    with pytest.raises(ValueError) as info:
        fem.make_body(mesh, "mooney_rivlin")
    for law in fem.LAWS:
        assert law in str(info.value)
    body = bodies["stable_neohookean"]
    bad = jnp.zeros((mesh.n_nodes - 1, 3))
    for fn in (fem.energy, fem.gradient, fem.energy_reference, energy_j, jax.grad(fem.energy)):
        with pytest.raises(ValueError) as info:
            fn(bad, body, params)
        msg = str(info.value)
        assert "shape" in msg and str((mesh.n_nodes, 3)) in msg and str((mesh.n_nodes - 1, 3)) in msg, msg
    with pytest.raises(ValueError):
        fem.energy(jnp.zeros((mesh.n_nodes, 2)), body, params)


# ----------------------------------------------------------------------------------------
# 8. Lumped mass
def test_lumped_mass(small):
    mesh, bodies, params, h = small
    body = bodies["stable_neohookean"]
    V = mesh.total_volume()
    m = np.asarray(fem.lumped_mass(body, 1000.0))
    assert m.shape == (mesh.n_nodes,) and np.all(m > 0)
    assert m.sum() == pytest.approx(1000.0 * V, rel=1e-13)
    assert V == pytest.approx(0.04 * 0.03 * 0.02, rel=1e-13)
    # lumping: each tet gives ρV_e/4 to its corners; mass centre = volume centroid
    com = (m[:, None] * mesh.nodes).sum(0) / m.sum()
    np.testing.assert_allclose(com, [0.02, 0.015, 0.01], rtol=1e-12)
    # differentiable in ρ, scalar and per element
    dM = jax.grad(lambda r: jnp.sum(fem.lumped_mass(body, r)))(1000.0)
    assert float(dM) == pytest.approx(V, rel=1e-13)
    dM_e = jax.grad(lambda r: jnp.sum(fem.lumped_mass(body, r)))(params.rho)
    np.testing.assert_allclose(np.asarray(dM_e), np.asarray(body.vol), rtol=1e-13)
    # heterogeneous density on a layered slab: total = Σ ρ_r V_r
    slab = tmesh.layered_slab((0.1, 0.1), [("a", 0.01, 1), ("b", 0.02, 1)], (2, 2))
    p = fem.make_params(slab, rho={"a": 900.0, "b": 1100.0})
    ms = fem.lumped_mass(fem.make_body(slab), p.rho)
    assert float(jnp.sum(ms)) == pytest.approx(0.01 * (900.0 * 0.01 + 1100.0 * 0.02), rel=1e-13)
    # the host lumping of the scene builder (Mesh.lumped) is the same row sum, node by node
    np.testing.assert_allclose(slab.lumped(np.asarray(p.rho)), np.asarray(ms), rtol=1e-13)
    np.testing.assert_allclose(mesh.lumped(), m / 1000.0, rtol=1e-13)


# ----------------------------------------------------------------------------------------
# 9. jit / vmap
def test_jit_with_body_argument_no_retrace(small, deformed):
    mesh, bodies, params, h = small
    body = bodies["corotational"]
    f = jax.jit(fem.energy)
    e1 = float(f(deformed, body, params))
    assert e1 == pytest.approx(float(fem.energy(deformed, body, params)), rel=1e-14)
    n_compiled = f._cache_size() if hasattr(f, "_cache_size") else None
    # another mesh of the same size reuses the compiled function
    other = tmesh.box(2, 2, 2, size=(0.05, 0.05, 0.05))
    body2 = fem.make_body(other, "corotational")
    p2 = fem.make_params(other, 20e3, 0.3)
    e2 = float(f(jnp.asarray(other.nodes * 1.01), body2, p2))
    assert e2 == pytest.approx(float(fem.energy(jnp.asarray(other.nodes * 1.01), body2, p2)), rel=1e-14)
    if n_compiled is not None:
        assert f._cache_size() == n_compiled  # no new compilation for the new body


def test_vmap_over_params(small, deformed):
    law = "stable_neohookean"
    mesh, bodies, params, h = small
    body = bodies[law]
    Es = [5e3, 10e3, 40e3]
    plist = [fem.make_params(mesh, E, NU_TISSUE, 1000.0) for E in Es]
    batch = jax.tree.map(lambda *a: jnp.stack(a), *plist)
    e_v = np.asarray(jax.jit(jax.vmap(fem.energy, in_axes=(None, None, 0)))(deformed, body, batch))
    g_v = np.asarray(jax.jit(jax.vmap(jax.grad(fem.energy), in_axes=(None, None, 0)))(deformed, body, batch))
    e_loop = np.array([float(energy_j(deformed, body, p)) for p in plist])
    g_loop = np.stack([np.asarray(grad_j(deformed, body, p)) for p in plist])
    np.testing.assert_allclose(e_v, e_loop, rtol=1e-13)
    np.testing.assert_allclose(g_v, g_loop, rtol=1e-12, atol=1e-14 * np.abs(g_loop).max())
    # at fixed ν every law's energy is proportional to E
    np.testing.assert_allclose(e_loop / np.array(Es), e_loop[0] / Es[0], rtol=1e-12)
    # and a batch of states with vmap over x
    xs = jnp.stack([deformed, body.rest, 2 * deformed - body.rest])
    e_x = np.asarray(jax.vmap(fem.energy, in_axes=(0, None, None))(xs, body, params))
    np.testing.assert_allclose(e_x, [float(energy_j(x, body, params)) for x in xs], rtol=1e-13, atol=1e-18)
