"""Tests of the smoothed-aggregation AMG preconditioner (tissuejax.linalg.amg).

Test matrices: the small-strain (linear) P1 stiffness of the benchmark cantilever beam
(shared/BENCHMARKS.md: 0.10 × 0.02 × 0.02 m, E = 50 kPa, ν = 0.45, clamped at x = 0), assembled
with SciPy from ``fem.make_body(mesh, "linear")`` gradients and volumes; the element matrices are
checked against ``jax.hessian`` of ``fem.psi("linear", ...)``.  The PCG used here is the
project's CG, :func:`tissuejax.linalg.linear.cg`, from a zero start to ‖r‖ ≤ TOL ‖b‖.

Jitted solvers are module-level and take the hierarchy as an argument, so a refreshed hierarchy
(same static structure) reuses the compiled code — one of the properties tested.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from tissuejax import mesh as tmesh
from tissuejax.models import fem
from tissuejax.linalg import amg, linear

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

E_BEAM = 50e3
NU_BEAM = 0.45
TOL = 1e-8
MAXITER = 3000


def beam_problem(res, nu=NU_BEAM, E=E_BEAM):
    """(mesh, A (Dirichlet-applied CSR), fixed (N,3) bool) of the clamped benchmark beam."""
    mesh = tmesh.beam(res)
    body = fem.make_body(mesh, "linear")
    mu, lam = fem.lame(E, nu)
    Ke = amg._linear_elastic_element_stiffness(body.grad_n, body.vol, float(mu), float(lam))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["clamp"]] = True
    return mesh, amg.assemble_block_csr(mesh.tets, Ke, mesh.n_nodes, fixed), fixed


def rhs(A, fixed, seed=1):
    b = np.random.default_rng(seed).standard_normal(A.shape[0])
    b[fixed.reshape(-1)] = 0.0
    return jnp.asarray(b)


def pcg(matvec, b, precond, maxiter=MAXITER):
    """(x, iterations, ‖r‖/‖b‖) of :func:`linear.cg` from x = 0 to ‖r‖ ≤ TOL ‖b‖ (jittable)."""
    x, info = linear.cg(matvec, b, precond=precond, rtol=TOL, maxiter=maxiter)
    return x, info.iterations, info.residual


_TRACES = {"amg": 0}


@jax.jit
def pcg_amg(h, b):
    _TRACES["amg"] += 1  # counts compilations (a Python side effect runs only while tracing)
    A0 = h.levels[0].A
    return pcg(lambda x: amg.block_matvec(A0, x), b, lambda r: amg.vcycle(h, r))


@jax.jit
def pcg_jacobi(A0, dinv, b):
    """PCG with the block-Jacobi preconditioner r ↦ D⁻¹r (dinv (3, 3, N) component-major)."""
    return pcg(lambda x: amg.block_matvec(A0, x), b, lambda r: amg._from_soa(amg._dinv_apply(dinv, amg._to_soa(r, 3))))


vcycle_j = jax.jit(amg.vcycle)


@pytest.fixture(scope="module")
def base():
    mesh, A, fixed = beam_problem("base")
    return mesh, A, fixed, amg.amg_setup(A, mesh.nodes, fixed)


@pytest.fixture(scope="module")
def r2():
    mesh, A, fixed = beam_problem("r2")
    return mesh, A, fixed, amg.amg_setup(A, mesh.nodes, fixed)


def _check_solution(A, b, x, tol):
    b = np.asarray(b)
    rel = np.linalg.norm(b - A @ np.asarray(x)) / np.linalg.norm(b)
    assert rel <= 1.01 * tol, rel


# ----------------------------------------------------------------------------------------
def test_element_stiffness_is_hessian_of_linear_energy():
    mesh = tmesh.beam("base")
    body = fem.make_body(mesh, "linear")
    mu, lam = (float(v) for v in fem.lame(E_BEAM, NU_BEAM))
    Ke = amg._linear_elastic_element_stiffness(body.grad_n, body.vol, mu, lam)
    idx = np.array([0, 17, 444, 1919])

    def e(u, g, V):
        F = jnp.eye(3) + jnp.einsum("ac,aj->cj", u.reshape(4, 3), g)
        return V * fem.psi("linear", F, mu, lam)

    H = jax.jit(jax.vmap(jax.hessian(e), in_axes=(None, 0, 0)))(jnp.zeros(12), body.grad_n[idx], body.vol[idx])
    np.testing.assert_allclose(Ke[idx], np.asarray(H), rtol=1e-12, atol=1e-12 * np.abs(Ke[idx]).max())


@pytest.mark.slow  # 8-12 s (the r2 hierarchy); the V-cycle preconditioner is checked on the base mesh in the default run
def test_pcg_converges_with_mesh_independent_iterations(base, r2):
    its = {}
    for name, (_, A, fixed, h) in {"base": base, "r2": r2}.items():
        b = rhs(A, fixed)
        x, k, res = pcg_amg(h, b)
        assert x.dtype == jnp.float64
        assert float(res) <= TOL
        _check_solution(A, b, x, TOL)
        its[name] = int(k)
    print("AMG-PCG iterations to 1e-8:", its)
    assert its["base"] <= 40 and its["r2"] <= 40
    assert its["r2"] <= 2 * its["base"]


def test_amg_beats_block_jacobi(base):
    mesh, A, fixed, h = base
    b = rhs(A, fixed)
    _, k_amg, _ = pcg_amg(h, b)
    x, k_bj, res = pcg_jacobi(h.levels[0].A, h.levels[0].dinv, b)
    assert float(res) <= TOL
    z = np.asarray(amg.block_jacobi(A)(b))  # the public closure: r ↦ D⁻¹r with D the 3×3 block diagonal
    nodes = np.arange(1, 6)  # free nodes (x > 0)
    blocks = np.stack([A[3 * i : 3 * i + 3, 3 * i : 3 * i + 3].toarray() for i in nodes])
    bb = np.asarray(b).reshape(-1, 3)[nodes]
    np.testing.assert_allclose(z.reshape(-1, 3)[nodes], np.linalg.solve(blocks, bb[..., None])[..., 0], rtol=1e-10)
    print(f"base iterations to 1e-8: AMG {int(k_amg)}, block-Jacobi {int(k_bj)}")
    assert int(k_bj) >= 10 * int(k_amg)


def test_vcycle_is_symmetric_positive_definite(base):
    mesh, A, fixed, h = base
    rng = np.random.default_rng(7)
    n = A.shape[0]
    for _ in range(3):
        u, v = (jnp.asarray(rng.standard_normal(n)) for _ in range(2))
        Mu, Mv = vcycle_j(h, u), vcycle_j(h, v)
        lhs, rhs_ = float(u @ Mv), float(Mu @ v)
        scale = float(jnp.linalg.norm(u) * jnp.linalg.norm(Mv))
        assert abs(lhs - rhs_) <= 1e-11 * scale
        assert float(v @ Mv) > 0 and float(u @ Mu) > 0
    # in the A-norm the cycle is a contraction: ‖I − MA‖_A < 1 (power-iteration estimate)
    e = jnp.asarray(rng.standard_normal(n))
    e = e.at[jnp.asarray(fixed.reshape(-1))].set(0.0)
    mv = jax.jit(lambda x: amg.block_matvec(h.levels[0].A, x))
    ratio = 0.0
    for _ in range(10):
        e_new = e - vcycle_j(h, mv(e))
        ratio = float(jnp.sqrt((e_new @ mv(e_new)) / (e @ mv(e))))
        e = e_new / jnp.linalg.norm(e_new)
    assert ratio < 0.9, ratio


def test_vcycle_jittable_and_dtype(base):
    """vcycle under jit (and, through pcg_amg, inside lax.while_loop) keeps float64 and is linear."""
    mesh, A, fixed, h = base
    r = rhs(A, fixed)
    z = vcycle_j(h, r)
    assert z.dtype == jnp.float64 and z.shape == r.shape
    z2 = vcycle_j(h, 2.0 * r - r)
    np.testing.assert_allclose(np.asarray(z2), np.asarray(z), rtol=0, atol=1e-12 * float(jnp.abs(z).max()))
    np.testing.assert_allclose(np.asarray(vcycle_j(h, 3.0 * r)), 3.0 * np.asarray(z), rtol=1e-12, atol=1e-12 * float(jnp.abs(z).max()))
    assert float(jnp.abs(z[jnp.asarray(fixed.reshape(-1))]).max()) == 0.0  # zero residual on fixed DOFs stays zero
    # the component-major (3, N) input (Newton's CG layout) gives the same cycle, transposed
    zc = jax.jit(amg.vcycle)(h, r.reshape(-1, 3).T)
    assert zc.shape == (3, r.size // 3)
    np.testing.assert_allclose(np.asarray(zc.T).reshape(-1), np.asarray(z), rtol=1e-12, atol=1e-12 * float(jnp.abs(z).max()))


def test_refresh_scaled_matrix_equals_fresh_setup(base):
    mesh, A, fixed, h = base
    c = 3.7
    h_ref = amg.amg_refresh(h, c * A)
    h_new = amg.amg_setup(c * A, mesh.nodes, fixed)
    assert h_ref.sizes() == h_new.sizes()
    r = rhs(A, fixed, seed=3)
    z_ref, z_new, z_old = vcycle_j(h_ref, r), vcycle_j(h_new, r), vcycle_j(h, r)
    scale = float(jnp.abs(z_new).max())
    np.testing.assert_allclose(np.asarray(z_ref), np.asarray(z_new), atol=1e-10 * scale)
    np.testing.assert_allclose(np.asarray(z_ref), np.asarray(z_old) / c, atol=1e-10 * scale)


def test_refresh_perturbed_matrix_reuses_compiled_code(base):
    mesh, A, fixed, h = base
    # heterogeneous stiffness, same pattern: E varies ±40 % along the beam
    body = fem.make_body(mesh, "linear")
    xc = np.asarray(mesh.nodes)[mesh.tets].mean(axis=1)[:, 0]
    E = E_BEAM * (1.0 + 0.4 * np.sin(120.0 * xc))
    mu, lam = fem.lame(E, NU_BEAM)
    Ke = amg._linear_elastic_element_stiffness(body.grad_n, body.vol, np.asarray(mu), np.asarray(lam))
    A2 = amg.assemble_block_csr(mesh.tets, Ke, mesh.n_nodes, fixed)
    b = rhs(A, fixed)
    pcg_amg(h, b)  # compiled (maybe earlier)
    traces = _TRACES["amg"]
    h2 = amg.amg_refresh(h, A2)
    assert jax.tree_util.tree_structure(h2) == jax.tree_util.tree_structure(h)
    x, k_ref, res = pcg_amg(h2, b)
    assert _TRACES["amg"] == traces, "the refreshed hierarchy recompiled the solver"
    assert float(res) <= TOL
    _check_solution(A2, b, x, TOL)
    _, k0, _ = pcg_amg(h, b)
    h_fine = amg.amg_refresh(h, A2, mode="fine")  # smoother follows A2, coarse levels stay
    x, k_fine, res = pcg_amg(h_fine, b)
    assert _TRACES["amg"] == traces and float(res) <= TOL
    _check_solution(A2, b, x, TOL)
    print(f"E varying ±40 %: {int(k_ref)} iterations after a full refresh, {int(k_fine)} after a fine-level refresh ({int(k0)} for the uniform beam)")
    assert int(k_ref) <= int(k0) + 3 and int(k_fine) <= int(k0) + 10
    with pytest.raises(ValueError, match="mode"):
        amg.amg_refresh(h, A2, mode="partial")


def test_refresh_with_rotated_coords_equals_fresh_setup(base):
    mesh, A, fixed, h = base
    ang = 0.7
    Rm = np.array([[np.cos(ang), -np.sin(ang), 0.0], [np.sin(ang), np.cos(ang), 0.0], [0.0, 0.0, 1.0]])
    Q = sp.block_diag([Rm] * mesh.n_nodes, format="csr")
    Ab = A.tobsr(blocksize=(3, 3))  # rotate every 3×3 block: Q A Qᵀ with A's exact pattern
    A_rot = sp.bsr_matrix((np.einsum("ij,kjl,ml->kim", Rm, Ab.data, Rm), Ab.indices, Ab.indptr), shape=A.shape).tocsr()
    X_rot = np.asarray(mesh.nodes) @ Rm.T
    h_ref = amg.amg_refresh(h, A_rot, coords=X_rot)
    h_new = amg.amg_setup(A_rot, X_rot, fixed)
    r = jnp.asarray(Q @ np.asarray(rhs(A, fixed, seed=5)))
    z_ref, z_new = vcycle_j(h_ref, r), vcycle_j(h_new, r)
    np.testing.assert_allclose(np.asarray(z_ref), np.asarray(z_new), atol=1e-9 * float(jnp.abs(z_new).max()))
    # and the rotated problem still converges like the original
    _, k_rot, res = pcg_amg(h_ref, r)
    _, k0, _ = pcg_amg(h, jnp.asarray(Q.T @ np.asarray(r)))
    assert float(res) <= TOL and abs(int(k_rot) - int(k0)) <= 2


def test_nearly_incompressible_still_converges():
    mesh, A, fixed = beam_problem("base", nu=0.49)
    h = amg.amg_setup(A, mesh.nodes, fixed)
    b = rhs(A, fixed)
    x, k, res = pcg_amg(h, b)
    print(f"nu = 0.49, base: {int(k)} AMG-PCG iterations to 1e-8 (r2: experiments/bench_amg.py)")
    assert float(res) <= TOL and int(k) <= 80
    _check_solution(A, b, x, TOL)


def test_fixed_dofs_detected_from_matrix(base):
    mesh, A, fixed, h = base
    h_auto = amg.amg_setup(A, mesh.nodes)  # fixed=None: the DOFs without off-diagonal couplings
    np.testing.assert_array_equal(np.asarray(h_auto.levels[0].fixed), fixed.reshape(-1))
    assert h_auto.sizes() == h.sizes()


@jax.jit
def pcg_mixed(h, A0, b):
    """float64 CG (matvec A0) preconditioned by a hierarchy of any dtype."""
    return pcg(lambda v: amg.block_matvec(A0, v), b, lambda r: amg.vcycle(h, r), maxiter=300)


def test_floating_body_float32_jacobi_and_single_level():
    """Without Dirichlet conditions A is singular (6 rigid modes): the coarsest level falls back to
    the pseudo-inverse and PCG still converges for a load orthogonal to the rigid modes — here
    with a float32 hierarchy and the damped block-Jacobi smoother preconditioning a float64 CG.
    A problem under max_coarse is a single dense level, i.e. an exact solve."""
    mesh = tmesh.beam("base")
    body = fem.make_body(mesh, "linear")
    mu, lam = (float(v) for v in fem.lame(E_BEAM, NU_BEAM))
    A = amg.assemble_block_csr(mesh.tets, amg._linear_elastic_element_stiffness(body.grad_n, body.vol, mu, lam), mesh.n_nodes)
    h32 = amg.amg_setup(A, mesh.nodes, smoother="jacobi", degree=1, dtype=jnp.float32)
    assert not np.any(np.asarray(h32.levels[0].fixed))
    assert h32.coarse_inv.dtype == jnp.float32 and h32.levels[0].A.values[0].dtype == jnp.float32
    Q, _ = np.linalg.qr(amg.rigid_body_modes(mesh.nodes))
    b = np.random.default_rng(0).standard_normal(A.shape[0])
    b -= Q @ (Q.T @ b)
    x, k, res = pcg_mixed(h32, amg.block_operator(A, 3), jnp.asarray(b))
    print(f"floating body, float32 hierarchy, Jacobi V(1,1): {int(k)} iterations")
    assert x.dtype == jnp.float64 and float(res) <= TOL and int(k) <= 80
    _check_solution(A, b, x, TOL)

    small = tmesh.box(4, 1, 1, size=(0.04, 0.01, 0.01))
    sb = fem.make_body(small, "linear")
    As = amg.assemble_block_csr(small.tets, amg._linear_elastic_element_stiffness(sb.grad_n, sb.vol, mu, lam), small.n_nodes, small.node_sets["xmin"])
    hs = amg.amg_setup(As, small.nodes)
    assert hs.sizes() == [As.shape[0]] and hs.n_levels == 1
    r = np.random.default_rng(1).standard_normal(As.shape[0])
    z = vcycle_j(hs, jnp.asarray(r))
    np.testing.assert_allclose(As @ np.asarray(z), r, atol=1e-10 * np.abs(r).max())
    h_same = amg.amg_refresh(hs, 2.0 * As)
    np.testing.assert_allclose(np.asarray(vcycle_j(h_same, jnp.asarray(r))), np.asarray(z) / 2.0, rtol=1e-10)


def test_block_operator_formats_match_scipy():
    rng = np.random.default_rng(0)
    M = sp.random(60, 42, density=0.15, random_state=1, format="csr")
    S = sp.random(60, 60, density=0.2, random_state=2, format="csr")
    S = (S + S.T).tocsr()
    mv = jax.jit(amg.block_matvec)
    cases = [(M, (3, 6), "ell"), (S, (3, 3), "dia"), (S, (6, 6), "auto")]
    for mat, blk, fmt in cases:
        op = amg.block_operator(mat, blk, fmt=fmt)
        x = rng.standard_normal(mat.shape[1])
        np.testing.assert_allclose(np.asarray(mv(op, jnp.asarray(x))), mat @ x, rtol=1e-12, atol=1e-12)
        X = jnp.asarray(x.reshape(-1, blk[1]).T)  # component-major input gives component-major output
        np.testing.assert_allclose(np.asarray(mv(op, X)).T.reshape(-1), mat @ x, rtol=1e-12, atol=1e-12)
        op2 = amg._refill(op, 2.0 * mat)
        np.testing.assert_allclose(np.asarray(mv(op2, jnp.asarray(x))), 2.0 * (mat @ x), rtol=1e-12, atol=1e-12)
    # a block-tridiagonal matrix: DIA with offsets (-1, 0, 1); a dense matrix does not fit either layout
    tri = sp.kron(sp.diags([np.ones(19), np.ones(20), np.ones(19)], [-1, 0, 1]), np.ones((3, 3)), format="csr")
    dense = sp.csr_matrix(np.ones((60, 60)))
    assert amg.block_operator(tri, 3).fmt == "dia" and amg.block_operator(tri, 3).offsets == (-1, 0, 1)
    for fmt in ("dia", "ell"):
        with pytest.raises(ValueError, match="outside the sparsity pattern"):
            amg._refill(amg.block_operator(tri, (3, 3), fmt=fmt), dense)
    with pytest.raises(ValueError, match="multiple of the block size"):
        amg.block_operator(sp.identity(10, format="csr"), 3)
    with pytest.raises(ValueError, match="block_matvec"):
        amg.block_matvec(amg.block_operator(tri, 3), jnp.zeros(61))


def test_input_errors(base):
    mesh, A, fixed, h = base
    X = mesh.nodes
    with pytest.raises(TypeError, match="scipy.sparse"):
        amg.amg_setup(A.toarray(), X, fixed)
    with pytest.raises(ValueError, match="square"):
        amg.amg_setup(A[:, :-3], X, fixed)
    with pytest.raises(ValueError, match="coords"):
        amg.amg_setup(A, X[:-1], fixed)
    with pytest.raises(ValueError, match=r"coords must have shape"):
        amg.amg_setup(A, X[:, :2], fixed)
    bad = A.copy()
    bad.data[5] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        amg.amg_setup(bad, X, fixed)
    Xn = np.array(X, float)
    Xn[3, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        amg.amg_setup(A, Xn, fixed)
    asym = A.tolil()
    asym[10, 20] = asym[10, 20] + 1e3
    with pytest.raises(ValueError, match="not symmetric"):
        amg.amg_setup(asym.tocsr(), X, fixed)
    neg = A.copy().tolil()
    neg[7, 7] = -1.0
    with pytest.raises(ValueError, match="non-positive diagonal"):
        amg.amg_setup(neg.tocsr(), X, fixed)
    wrong_fixed = fixed.copy()
    wrong_fixed[mesh.node_sets["tip"]] = True
    with pytest.raises(ValueError, match="Dirichlet"):
        amg.amg_setup(A, X, wrong_fixed)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        amg.amg_setup(A, X, fixed[:-1])
    with pytest.raises(ValueError, match="smoother"):
        amg.amg_setup(A, X, fixed, smoother="gauss-seidel")
    with pytest.raises(ValueError, match="degree"):
        amg.amg_setup(A, X, fixed, degree=0)
    with pytest.raises(ValueError, match="strength"):
        amg.amg_setup(A, X, fixed, strength=1.5)
    with pytest.raises(ValueError, match="vcycle"):
        amg.vcycle(h, jnp.zeros(A.shape[0] + 3))
    with pytest.raises(ValueError, match="rows"):
        amg.amg_refresh(h, sp.identity(A.shape[0] + 3, format="csr"))
    wider = sp.diags(np.ones(A.shape[0] - 30), 30)  # couples nodes 10 apart: not in the beam's pattern
    with pytest.raises(ValueError, match="outside the sparsity pattern"):
        amg.amg_refresh(h, (A + wider + wider.T).tocsr())
