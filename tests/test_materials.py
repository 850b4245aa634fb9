"""Constitutive laws (tissuejax.materials) and the small kernels under them (tissuejax.math).

Physics of every registered law (float64): P = ∂Ψ/∂F, A = ∂P/∂F, a stress-free rest state,
frame indifference and isotropy, the small-strain limit (Hooke's law with the Lamé
coefficients); the registry (a law registered in a test drives an FEM body, an unknown name
names the registered ones); the 3×3 eigen-decomposition and polar rotation against NumPy /
SciPy references, and the rotation's JVP against central differences.
"""

from __future__ import annotations

import ast
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import tissuejax as tj
from tissuejax import materials
from tissuejax import math as tmath
from tissuejax.materials import MATERIALS, MaterialLaw, get_material, register_material
from tissuejax.materials import stvk as stvk_law
from tissuejax.models import fem

MU, LAM = 3.0e3, 2.0e4  # Lamé parameters [Pa] (E ≈ 8.6 kPa, ν ≈ 0.43)
BUILTIN = ("linear", "stvk", "corotational", "stable_neohookean", "neohookean")
#: the laws each per-law test runs on: the corotational law's polar rotation takes ~5 s to compile
#: per test, and tests/test_fem.py checks its energy, stress and tangent in the default suite,
#: so here it runs with the slow tests only
PER_LAW = tuple(pytest.param(law, marks=pytest.mark.slow) if law == "corotational" else law for law in BUILTIN)
_EYE = np.eye(3)
A_HOOKE = MU * (np.einsum("ik,jl->ijkl", _EYE, _EYE) + np.einsum("il,jk->ijkl", _EYE, _EYE)).reshape(9, 9) + LAM * np.einsum("ij,kl->ijkl", _EYE, _EYE).reshape(9, 9)


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _deformations(rng, n: int, scale: float = 0.25) -> np.ndarray:
    """n deformation gradients I + scale·noise with J > 0.3 (inside every law's domain)."""
    out = []
    while len(out) < n:
        F = np.eye(3) + scale * rng.standard_normal((3, 3))
        if np.linalg.det(F) > 0.3:
            out.append(F)
    return np.array(out)


def _lame(n: int):
    return jnp.full((n,), MU), jnp.full((n,), LAM)


def _psi_hooke(H: np.ndarray) -> np.ndarray:
    """Linear elasticity μ ε:ε + λ/2 (tr ε)² of ε = sym H, for a batch (n,3,3)."""
    eps = 0.5 * (H + np.swapaxes(H, -1, -2))
    tr = np.trace(eps, axis1=-2, axis2=-1)
    return MU * np.sum(eps * eps, axis=(-1, -2)) + 0.5 * LAM * tr**2


# ----------------------------------------------------------------------------------------
# 1. Physics of every built-in law
def test_builtin_laws_are_registered_in_order():
    assert materials.names()[: len(BUILTIN)] == BUILTIN
    assert fem.LAWS == materials.names()
    for name in BUILTIN:
        assert isinstance(get_material(name), MaterialLaw)
        assert MATERIALS[name] is get_material(name)


@pytest.mark.parametrize("law", PER_LAW)
def test_stress_is_the_gradient_of_the_energy(law):
    rng = np.random.default_rng(1)
    F = jnp.asarray(_deformations(rng, 20))
    mu, lam = _lame(20)
    m = get_material(law)
    P = np.asarray(m.first_piola(F, mu, lam))
    P_ad = np.asarray(jax.grad(lambda G: jnp.sum(m.psi(G, mu, lam)))(F))
    np.testing.assert_allclose(P, P_ad, rtol=0, atol=1e-10 * np.abs(P_ad).max())
    # the by-name entry points of the FEM dispatch to the same functions
    np.testing.assert_array_equal(np.asarray(fem.first_piola(law, F, mu, lam)), P)
    np.testing.assert_array_equal(np.asarray(fem.psi(law, F, mu, lam)), np.asarray(m.psi(F, mu, lam)))
    # the component-list energy density (the fast energy path) is the same function
    psi_l = np.asarray(m.psi_l(tmath.components(F), mu, lam))
    np.testing.assert_allclose(psi_l, np.asarray(m.psi(F, mu, lam)), rtol=1e-12, atol=1e-12 * MU)
    if m.first_piola_l is not None:
        P_l = np.asarray(tmath.from_components(m.first_piola_l(tmath.components(F), mu, lam)))
        np.testing.assert_allclose(P_l, P, rtol=0, atol=1e-11 * np.abs(P).max())


@pytest.mark.parametrize("law", PER_LAW)
def test_tangent_is_the_finite_difference_derivative_of_the_stress(law):
    rng = np.random.default_rng(2)
    F = _deformations(rng, 12)
    dF = rng.standard_normal(F.shape)
    mu, lam = _lame(12)
    m = get_material(law)
    A = np.asarray(fem.tangent_moduli(law, jnp.asarray(F), mu, lam))
    assert A.shape == (12, 9, 9)
    h = 1e-6
    fd = (np.asarray(m.first_piola(jnp.asarray(F + h * dF), mu, lam)) - np.asarray(m.first_piola(jnp.asarray(F - h * dF), mu, lam))) / (2 * h)
    lin = np.einsum("tab,tb->ta", A, dF.reshape(12, 9)).reshape(12, 3, 3)
    np.testing.assert_allclose(lin, fd, rtol=0, atol=1e-7 * np.abs(fd).max())
    # a hyperelastic tangent is symmetric (it is a Hessian of Ψ)
    np.testing.assert_allclose(A, np.swapaxes(A, -1, -2), rtol=0, atol=1e-9 * np.abs(A).max())


@pytest.mark.parametrize("law", PER_LAW)
def test_rest_state_has_no_energy_and_no_stress(law):
    m = get_material(law)
    mu, lam = _lame(1)
    eye = jnp.eye(3)[None]
    assert abs(float(m.psi(eye, mu, lam)[0])) <= 1e-12 * MU
    np.testing.assert_allclose(np.asarray(m.first_piola(eye, mu, lam)), 0.0, atol=1e-12 * MU)


@pytest.mark.parametrize("law", PER_LAW)
def test_rotation_invariance(law):
    """Ψ(QF) = Ψ(F) (frame indifference) and Ψ(FQ) = Ψ(F) (isotropy) for rotations Q, with
    P(QF) = Q P(F); the linear law, which a rigid rotation strains, is not invariant."""
    rng = np.random.default_rng(3)
    F = _deformations(rng, 10)
    Q = np.array([_rotation(rng) for _ in range(10)])
    mu, lam = _lame(10)
    m = get_material(law)
    psi = lambda G: np.asarray(m.psi(jnp.asarray(G), mu, lam))  # noqa: E731
    if law == "linear":
        assert not m.isotropic
        assert np.all(np.abs(psi(Q @ F) - psi(F)) > 1e-3 * MU)
        return
    assert m.isotropic
    ref = psi(F)
    np.testing.assert_allclose(psi(Q @ F), ref, rtol=1e-11, atol=1e-12 * MU)
    np.testing.assert_allclose(psi(F @ Q), ref, rtol=1e-11, atol=1e-12 * MU)
    P = np.asarray(m.first_piola(jnp.asarray(F), mu, lam))
    PQ = np.asarray(m.first_piola(jnp.asarray(Q @ F), mu, lam))
    np.testing.assert_allclose(PQ, Q @ P, rtol=0, atol=1e-10 * np.abs(P).max())


@pytest.mark.parametrize("law", PER_LAW)
def test_small_strain_limit_is_linear_elasticity(law):
    """A(I) = μ(δ_ik δ_jl + δ_il δ_jk) + λ δ_ij δ_kl, and Ψ(I + δH) = δ² Ψ_lin(H) + O(δ³),
    P(I + δH) = δ (2μ sym H + λ tr H I) + O(δ²)."""
    rng = np.random.default_rng(4)
    m = get_material(law)
    mu, lam = _lame(1)
    A0 = np.asarray(fem.tangent_moduli(law, jnp.eye(3)[None], mu, lam))[0]
    np.testing.assert_allclose(A0, A_HOOKE, rtol=0, atol=1e-9 * LAM)
    H = rng.standard_normal((8, 3, 3))
    d = 1e-4
    mu8, lam8 = _lame(8)
    F = jnp.asarray(np.eye(3) + d * H)
    psi = np.asarray(m.psi(F, mu8, lam8)) / d**2
    np.testing.assert_allclose(psi, _psi_hooke(H), rtol=2e-3)
    eps = 0.5 * (H + np.swapaxes(H, -1, -2))
    sig = 2 * MU * eps + LAM * np.trace(eps, axis1=-2, axis2=-1)[:, None, None] * np.eye(3)
    P = np.asarray(m.first_piola(F, mu8, lam8)) / d
    np.testing.assert_allclose(P, sig, rtol=0, atol=2e-3 * np.abs(sig).max())


@pytest.mark.parametrize("law", [p for p in PER_LAW if p != "linear"])
def test_analytic_projection_of_every_isotropic_law_matches_eigh(law):
    rng = np.random.default_rng(5)
    F = jnp.asarray(_deformations(rng, 16, scale=0.6))
    mu, lam = _lame(16)
    Pa = np.asarray(fem.projected_tangent_moduli(law, F, mu, lam))
    Pe = np.asarray(fem.projected_tangent_moduli(law, F, mu, lam, projection="eigh"))
    np.testing.assert_allclose(Pa, Pe, rtol=0, atol=1e-8 * np.abs(Pe).max())
    assert np.linalg.eigvalsh(0.5 * (Pa + np.swapaxes(Pa, 1, 2))).min() >= -1e-8 * np.abs(Pe).max()


# ----------------------------------------------------------------------------------------
# 2. The registry
def _mooney_rivlin_psi(F, mu, lam):
    """Compressible Mooney–Rivlin (test-only law): c₁(I₁ − 3) + c₂(I₂ − 3) − 2(c₁ + 2c₂) ln J
    + λ/2 (ln J)², c₁ = 0.3 μ, c₂ = 0.2 μ (c₁ + c₂ = μ/2: shear modulus μ; P(I) = 0)."""
    c1, c2 = 0.3 * mu, 0.2 * mu
    C = jnp.swapaxes(F, -1, -2) @ F
    I1 = jnp.trace(C, axis1=-2, axis2=-1)
    I2 = 0.5 * (I1**2 - jnp.sum(C * C, axis=(-1, -2)))
    lnJ = jnp.log(jnp.linalg.det(F))
    return c1 * (I1 - 3.0) + c2 * (I2 - 3.0) - 2.0 * (c1 + 2.0 * c2) * lnJ + 0.5 * lam * lnJ**2


def _mooney_rivlin_numpy(F, mu, lam):
    c1, c2 = 0.3 * mu, 0.2 * mu
    C = np.swapaxes(F, -1, -2) @ F
    I1 = np.trace(C, axis1=-2, axis2=-1)
    I2 = 0.5 * (I1**2 - np.trace(C @ C, axis1=-2, axis2=-1))
    lnJ = np.log(np.linalg.det(F))
    return c1 * (I1 - 3.0) + c2 * (I2 - 3.0) - 2.0 * (c1 + 2.0 * c2) * lnJ + 0.5 * lam * lnJ**2


def _numpy_body_energy(mesh, x, psi_np, mu, lam):
    """Σ_e V_e Ψ(F_e) [J] evaluated from scratch: F = D_s D_m⁻¹, V = det D_m / 6."""
    X, T = mesh.nodes, mesh.tets
    Dm = np.transpose(X[T[:, 1:]] - X[T[:, [0]]], (0, 2, 1))
    Ds = np.transpose(x[T[:, 1:]] - x[T[:, [0]]], (0, 2, 1))
    F = Ds @ np.linalg.inv(Dm)
    return float(np.sum(np.linalg.det(Dm) / 6.0 * psi_np(F, mu, lam)))


@pytest.fixture(scope="module")
def cube():
    mesh = tj.mesh.box(2, 2, 2, size=(0.02, 0.02, 0.02))
    rng = np.random.default_rng(6)
    x = mesh.nodes @ np.diag([1.05, 0.97, 0.99]).T + 1e-4 * rng.standard_normal(mesh.nodes.shape)
    v = rng.standard_normal(mesh.nodes.shape)
    return mesh, x, v


def test_a_registered_law_drives_an_fem_body(cube):
    mesh, x, v = cube
    name = "test_mooney_rivlin"
    register_material(name, MaterialLaw(psi=_mooney_rivlin_psi, description="test-only"))
    try:
        assert name in fem.LAWS and get_material(name).isotropic
        body = fem.make_body(mesh, name)
        params = fem.make_params(mesh, 9e3, 0.45, 1000.0)
        mu, lam = float(params.mu[0]), float(params.lam[0])
        xj = jnp.asarray(x)
        e = float(jax.jit(fem.energy)(xj, body, params))
        assert e == pytest.approx(_numpy_body_energy(mesh, x, _mooney_rivlin_numpy, mu, lam), rel=1e-12)
        assert float(jax.jit(fem.energy_reference)(xj, body, params)) == pytest.approx(e, rel=1e-12)
        # forces through the fast path (autodiff stress) against central differences of E
        g = np.asarray(jax.jit(jax.grad(fem.energy))(xj, body, params))
        h = 1e-7
        fd = (_numpy_body_energy(mesh, x + h * v, _mooney_rivlin_numpy, mu, lam) - _numpy_body_energy(mesh, x - h * v, _mooney_rivlin_numpy, mu, lam)) / (2 * h)
        assert float(np.sum(g * v)) == pytest.approx(fd, rel=1e-6)
        # Hessian blocks from the autodiff tangent = jvp of the fast gradient
        hv = np.asarray(jax.jit(lambda y, t: jax.jvp(lambda z: jax.grad(fem.energy)(z, body, params), (y,), (t,))[1])(xj, jnp.asarray(v)))
        hess = jax.jit(fem.element_hessians, static_argnames=("project", "projection"))
        H = np.asarray(hess(xj, body, params))
        ve = v[mesh.tets].reshape(-1, 12)
        he = np.einsum("tab,tb->ta", H, ve).reshape(-1, 4, 3)
        hv_blocks = np.zeros_like(v)
        np.add.at(hv_blocks, mesh.tets.reshape(-1), he.reshape(-1, 3))
        np.testing.assert_allclose(hv_blocks, hv, rtol=0, atol=1e-9 * np.abs(hv).max())
        # the generic analytic projection applies to it (isotropic)
        Hp = np.asarray(hess(xj, body, params, project=True))
        Hpe = np.asarray(hess(xj, body, params, project=True, projection="eigh"))
        np.testing.assert_allclose(Hp, Hpe, rtol=0, atol=1e-8 * np.abs(Hpe).max())
    finally:
        MATERIALS.pop(name, None)
    assert name not in fem.LAWS
    with pytest.raises(ValueError, match="unknown FEM law"):
        fem.make_body(mesh, name)


def test_a_registered_component_list_stress_takes_the_component_major_gradient(cube):
    """A law with ``first_piola_l`` (a scaled St Venant–Kirchhoff here) gets the component-major
    gradient path; the energy and forces are exactly twice those of ``stvk``."""
    mesh, x, _ = cube

    def piola_l(f, mu, lam):
        P = stvk_law.first_piola(tmath.from_components(f), mu, lam)
        return [[2.0 * c for c in row] for row in tmath.components(P)]

    law = MaterialLaw(
        psi=lambda F, mu, lam: 2.0 * stvk_law.psi(F, mu, lam),
        first_piola=lambda F, mu, lam: 2.0 * stvk_law.first_piola(F, mu, lam),
        tangent_moduli=lambda F, mu, lam: 2.0 * stvk_law.tangent_moduli(F, mu, lam),
        first_piola_l=piola_l,
    )
    name = "test_scaled_stvk"
    register_material(name, law)
    try:
        params = fem.make_params(mesh, 9e3, 0.45, 1000.0)
        xj = jnp.asarray(x)
        body, ref = fem.make_body(mesh, name), fem.make_body(mesh, "stvk")
        assert float(fem.energy(xj, body, params)) == pytest.approx(2.0 * float(fem.energy(xj, ref, params)), rel=1e-13)
        g = np.asarray(fem.gradient(xj, body, params))
        np.testing.assert_allclose(g, 2.0 * np.asarray(fem.gradient(xj, ref, params)), rtol=0, atol=1e-12 * np.abs(g).max())
        np.testing.assert_allclose(np.asarray(jax.grad(fem.energy)(xj, body, params)), g, rtol=0, atol=1e-12 * np.abs(g).max())
    finally:
        MATERIALS.pop(name, None)


def test_unknown_and_duplicate_names_are_clear_errors(cube):
    mesh = cube[0]
    for call in (lambda: get_material("no_such_law"), lambda: fem.make_body(mesh, "no_such_law"), lambda: fem.psi("no_such_law", jnp.eye(3)[None], 1.0, 1.0)):
        with pytest.raises(ValueError) as info:
            call()
        msg = str(info.value)
        assert "unknown FEM law 'no_such_law'" in msg and "register_material" in msg
        for law in BUILTIN:
            assert repr(law) in msg
    with pytest.raises(ValueError, match="already registered"):
        register_material("stvk", stvk_law.LAW)
    with pytest.raises(TypeError, match="MaterialLaw"):
        register_material("test_not_a_law", stvk_law.psi)
    assert "test_not_a_law" not in MATERIALS
    with pytest.raises(TypeError, match="psi"):
        MaterialLaw(psi=None)


def test_layering_math_materials_models():
    """math imports nothing else of the package; materials only math (and the models' trial-point
    flag, the leaf module ``tissuejax.trial``); models never the solvers."""
    root = pathlib.Path(tj.__file__).parent

    def imports(path):
        """(module, imported name) of every tissuejax import in ``path``, relative ones resolved."""
        parts = ("tissuejax",) + path.parent.relative_to(root).parts
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = parts[: len(parts) - node.level + 1] if node.level else ()
                mod = ".".join(base + ((node.module,) if node.module else ()))
                out.update((mod, a.name) for a in node.names)
            elif isinstance(node, ast.Import):
                out.update((a.name, "") for a in node.names)
        return {(m, n) for m, n in out if m.startswith("tissuejax")}

    for path in (root / "math").glob("*.py"):
        assert all(m.startswith("tissuejax.math") for m, _ in imports(path)), path
    for path in (root / "materials").glob("*.py"):
        for m, n in imports(path):
            assert m.startswith(("tissuejax.math", "tissuejax.materials")) or (m, n) == ("tissuejax", "trial"), (path, m, n)
    for path in (root / "models").glob("*.py"):
        assert not any(m.startswith("tissuejax.solvers") for m, _ in imports(path)), path


# ----------------------------------------------------------------------------------------
# 3. Kernels
def test_small_kernels_against_numpy():
    rng = np.random.default_rng(7)
    A = rng.standard_normal((50, 3, 3))
    Aj = jnp.asarray(A)
    np.testing.assert_allclose(np.asarray(tmath.det(Aj)), np.linalg.det(A), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(tmath.inverse(Aj)), np.linalg.inv(A), rtol=1e-9, atol=1e-9 * np.abs(np.linalg.inv(A)).max())
    np.testing.assert_allclose(np.asarray(tmath.cof(Aj)), np.linalg.det(A)[:, None, None] * np.swapaxes(np.linalg.inv(A), 1, 2), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tmath.trace(Aj)), np.trace(A, axis1=1, axis2=2), rtol=1e-14)
    L = tmath.components(Aj)
    np.testing.assert_array_equal(np.asarray(tmath.from_components(L)), A)
    np.testing.assert_array_equal(np.asarray(tmath.stack33(tmath.comp(Aj))), A)
    np.testing.assert_allclose(np.asarray(tmath.det_l(L)), np.linalg.det(A), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(tmath.from_components(tmath.cof_l(L))), np.asarray(tmath.cof(Aj)), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(np.asarray(tmath.sq_l(L)), np.sum(A * A, axis=(1, 2)), rtol=1e-14)
    np.testing.assert_array_equal(np.asarray(jax.jit(tmath.materialize)(Aj)), A)
    np.testing.assert_allclose(np.asarray(tmath.bmm(Aj, Aj)), A @ A, rtol=1e-12, atol=1e-13)


def _symmetric_cases(rng):
    """Random symmetric 3×3 matrices with generic, clustered and repeated spectra."""
    out = []
    for w in ([1.0, 2.0, 3.0], [1.0, 1.0 + 1e-9, 5.0], [2.0, 2.0, 2.0], [-4.0, 0.0, 4.0], [1e-8, 1.0, 1.0], [-1.0, -1.0, 3.0]):
        for _ in range(20):
            Q = _rotation(rng)
            out.append(Q @ np.diag(np.array(w) * (1 + 0.3 * rng.random())) @ Q.T)
    out += [0.5 * (M + M.T) for M in rng.standard_normal((200, 3, 3))]
    return np.array(out)


def test_eigh3_matches_numpy_eigh():
    rng = np.random.default_rng(8)
    M = _symmetric_cases(rng)
    w, V = (np.asarray(a) for a in jax.jit(tmath.eigh3)(jnp.asarray(M)))
    scale = np.abs(M).max(axis=(1, 2))
    np.testing.assert_allclose(np.sort(w, axis=1), np.linalg.eigh(M)[0], rtol=0, atol=1e-13 * scale.max())
    np.testing.assert_allclose(np.swapaxes(V, 1, 2) @ V, np.broadcast_to(np.eye(3), M.shape), atol=1e-13)
    resid = np.abs(M @ V - V * w[:, None, :]).max(axis=(1, 2))
    assert np.all(resid <= 1e-13 * scale), resid.max()


def test_polar_rotation_matches_scipy_polar():
    rng = np.random.default_rng(9)
    F = rng.standard_normal((200, 3, 3))
    R = np.asarray(jax.jit(tmath.polar_rotation)(jnp.asarray(F)))
    for Fi, Ri in zip(F, R):
        if np.linalg.det(Fi) > 0:
            Rs, _ = scipy.linalg.polar(Fi)
        else:  # rotation variant: the smallest singular value flipped
            U, s, Vt = np.linalg.svd(Fi)
            Rs = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        s = np.linalg.svd(Fi, compute_uv=False)
        gap = (s[1] + np.sign(np.linalg.det(Fi)) * s[2]) / s[0]  # conditions the rotation variant
        np.testing.assert_allclose(Ri, Rs, rtol=0, atol=1e-12 / max(gap, 1e-3))
        assert np.linalg.det(Ri) == pytest.approx(1.0, abs=1e-12)


def test_polar_rotation_jvp_matches_central_differences():
    rng = np.random.default_rng(10)
    F = rng.standard_normal((40, 3, 3))
    F = F[np.array([np.linalg.svd(f, compute_uv=False)[1:].sum() > 0.3 * np.linalg.norm(f, 2) for f in F])]
    dF = rng.standard_normal(F.shape)
    R, dR = jax.jit(lambda a, b: jax.jvp(tmath.polar_rotation, (a,), (b,)))(jnp.asarray(F), jnp.asarray(dF))
    h = 1e-6
    fd = (np.asarray(tmath.polar_rotation(jnp.asarray(F + h * dF))) - np.asarray(tmath.polar_rotation(jnp.asarray(F - h * dF)))) / (2 * h)
    np.testing.assert_allclose(np.asarray(dR), fd, rtol=0, atol=1e-7)
    # dR = R W with W skew: the tangent of SO(3)
    W = np.swapaxes(np.asarray(R), 1, 2) @ np.asarray(dR)
    np.testing.assert_allclose(W, -np.swapaxes(W, 1, 2), atol=1e-10 * np.abs(W).max())


def test_lazy_cond_lives_in_math_and_is_reexported():
    from tissuejax.linalg import linear
    from tissuejax.solvers import newton

    assert linear.lazy_cond is tmath.lazy_cond and newton._lazy_cond is tmath.lazy_cond
    out = jax.jit(jax.vmap(lambda p, v: tmath.lazy_cond(p, lambda: 2.0 * v, v)))(jnp.array([True, False]), jnp.array([1.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(out), [2.0, 3.0])
