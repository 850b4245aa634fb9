"""Element Hessians (FEM, springs), their PSD projection, and the 3×3 block-sparse matrix
(tissuejax.linalg.sparse): assembled products against jax.jvp(jax.grad(energy)), dense
matrices against jax.hessian, projections against a batched eigh, Dirichlet elimination,
colouring, float32, jit/vmap.  Small meshes only (the whole file runs in well under 30 s)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tissuejax import mesh as tmesh
from tissuejax.materials import projection as mproj
from tissuejax.models import fem, springs
from tissuejax.linalg import sparse

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

E_YOUNG, NU = 50e3, 0.45
SPRING_LAW_PARAMS = {
    "relative": {},
    "linear": {},
    "hyperbolic": {"dmax": 0.3},
    "exponential": {"beta": 4.0},
    "polynomial": {"k3": 300.0},
}

# jitted entry points shared by the tests (law / sizes are static: one compile each)
fem_hess_j = jax.jit(fem.element_hessians, static_argnames=("project", "projection"))
spring_hess_j = jax.jit(springs.element_hessians, static_argnames=("project",))
assemble_j = jax.jit(sparse.assemble)
matvec_j = jax.jit(sparse.matvec)


@jax.jit
def fem_hvp_j(x, v, body, params):
    return jax.jvp(lambda y: jax.grad(fem.energy)(y, body, params), (x,), (v,))[1]


@jax.jit
def spring_hvp_j(x, v, body, params):
    return jax.jvp(lambda y: jax.grad(springs.energy)(y, body, params), (x,), (v,))[1]


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _min_eig_ratio(H, ref=None):
    """min eigenvalue / max |eigenvalue| per matrix of a (…, n, n) stack (symmetrised); the
    scale is taken from ``ref`` (e.g. the unprojected matrices) when given: a projection of a
    negative definite matrix is zero up to rounding."""
    H = np.asarray(H, dtype=np.float64)
    w = np.linalg.eigvalsh(0.5 * (H + np.swapaxes(H, -1, -2)))
    scale = np.abs(w).max(axis=-1) if ref is None else np.abs(np.linalg.eigvalsh(np.asarray(ref, np.float64))).max(axis=-1)
    return w[..., 0] / np.maximum(scale, 1e-300)


@pytest.fixture(scope="module")
def beam():
    return tmesh.beam((4, 2, 2))


@pytest.fixture(scope="module")
def fem_setup(beam):
    rng = np.random.default_rng(0)
    h = 0.1 / 4
    x = jnp.asarray(beam.nodes + 0.03 * h * rng.standard_normal(beam.nodes.shape))
    v = jnp.asarray(rng.standard_normal(beam.nodes.shape))
    params = fem.make_params(beam, E_YOUNG, NU)
    pattern, (slots,) = sparse.make_pattern(beam.n_nodes, [np.asarray(beam.tets)])
    return x, v, params, pattern, slots


# ----------------------------------------------------------------------------------------
# FEM: moduli, element Hessians, assembled matrix
@pytest.mark.parametrize("law", [pytest.param(law, marks=pytest.mark.slow) if law == "corotational" else law for law in fem.LAWS])  # corotational: 10 s
def test_element_hessians_match_jax_hessian_per_element(law, beam, fem_setup):
    """H_e = V Gᵀ (∂P/∂F) G against autodiff of the element energy, on a compressed state
    with inverted elements (the neo-Hookean, undefined there, on the mildly perturbed one);
    G is onto, so this also checks the hand-written moduli ∂P/∂F."""
    x, _, params, _, _ = fem_setup
    if law != "neohookean":
        x = _deformed(beam, "wild")
    body = fem.make_body(beam, law)
    H = fem_hess_j(x, body, params)
    assert H.shape == (beam.n_tets, 12, 12) and H.dtype == jnp.float64

    def e_elem(xe, gn, vol, mu, lam):
        F = jnp.einsum("ac,aj->cj", xe, gn)
        return vol * fem.psi(law, F, mu, lam)

    ref = jax.jit(jax.vmap(jax.hessian(e_elem)))(x[body.tets], body.grad_n, body.vol, params.mu, params.lam).reshape(-1, 12, 12)
    # corotational: strongly inverted elements (s_i + s_j → 0) make M = tr(S) I − S nearly
    # singular; the two routes through its ε regularisation then agree to ~1e-10 only
    tol = 1e-9 if law == "corotational" else 1e-10
    np.testing.assert_allclose(H, ref, rtol=0, atol=tol * float(jnp.abs(ref).max()))
    np.testing.assert_allclose(H, jnp.swapaxes(H, 1, 2), rtol=0, atol=1e-12 * float(jnp.abs(H).max()))


@pytest.mark.parametrize("law", [pytest.param(law, marks=pytest.mark.slow) if law == "corotational" else law for law in fem.LAWS])  # corotational: 10 s
def test_fem_assembled_matvec_equals_hvp_and_dense_equals_hessian(law, beam, fem_setup):
    x, v, params, pattern, slots = fem_setup
    body = fem.make_body(beam, law)
    values = assemble_j(pattern, [slots], [fem_hess_j(x, body, params)])
    assert values.shape == (pattern.n_blocks, 3, 3)
    assert _rel(matvec_j(pattern, values, v), fem_hvp_j(x, v, body, params)) < 1e-10
    n = 3 * beam.n_nodes
    K = sparse.to_scipy(pattern, values).toarray()
    Kref = np.asarray(jax.jit(jax.hessian(fem.energy))(x, body, params)).reshape(n, n)
    np.testing.assert_allclose(K, Kref, rtol=0, atol=1e-10 * np.abs(Kref).max())
    np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(K).max())


# ----------------------------------------------------------------------------------------
# PSD projection
def _deformed(beam, kind: str, seed: int = 3):
    """Positions of the beam under a rotated uniform dilation ("stretch", every element
    tangent PSD) or a compression with random distortion ("wild", compressed and inverted
    elements, indefinite tangents for every nonlinear law)."""
    X = beam.nodes
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    if kind == "stretch":
        return jnp.asarray(1.02 * X @ R.T)
    rng = np.random.default_rng(seed)
    return jnp.asarray(0.6 * X + 0.004 * rng.standard_normal(X.shape))  # 38 of 96 elements inverted


@pytest.mark.parametrize("law", ["linear", pytest.param("corotational", marks=pytest.mark.slow), "stable_neohookean"])  # corotational: 7 s
def test_projection_is_identity_on_a_psd_state(law, beam, fem_setup):
    """A⁺ = A − K D Kᵀ with D = 0 when no eigenvalue is negative: the property does not
    depend on the law (the other laws are covered at moduli level below; the compiled
    corotational / stable neo-Hookean projections are reused by the next test)."""
    _, _, params, _, _ = fem_setup
    body = fem.make_body(beam, law)
    x = _deformed(beam, "stretch")
    H = fem_hess_j(x, body, params)
    assert _min_eig_ratio(H).min() > -1e-12  # the premise: a PSD state
    for projection in fem.PROJECTIONS:
        Hp = fem_hess_j(x, body, params, project=True, projection=projection)
        np.testing.assert_allclose(Hp, H, rtol=0, atol=1e-12 * float(jnp.abs(H).max()))


@pytest.mark.parametrize("law", [pytest.param("corotational", marks=pytest.mark.slow), "stable_neohookean"])  # corotational: 27 s (compile-bound)
def test_projection_of_inverted_elements(law, beam, fem_setup):
    """(St Venant–Kirchhoff and the classic neo-Hookean: at moduli level below.)"""
    _, _, params, pattern, slots = fem_setup
    body = fem.make_body(beam, law)
    x = _deformed(beam, "wild")
    J = np.linalg.det(np.asarray(fem.deformation_gradient(x, body)))
    assert (J < 0).sum() > 5, "the test state must invert some elements"
    H = fem_hess_j(x, body, params)
    assert _min_eig_ratio(H).min() < -1e-3  # indefinite without projection
    Hp = fem_hess_j(x, body, params, project=True, projection="analytic")
    He = fem_hess_j(x, body, params, project=True, projection="eigh")
    assert _min_eig_ratio(Hp, H).min() > -1e-10
    assert _min_eig_ratio(He, H).min() > -1e-10
    scale = float(jnp.abs(H).max())
    np.testing.assert_allclose(Hp, He, rtol=0, atol=1e-10 * scale)  # analytic == eigh clamp
    K = sparse.to_scipy(pattern, assemble_j(pattern, [slots], [Hp])).toarray()
    assert np.linalg.eigvalsh(K)[0] > -1e-10 * np.abs(K).max()


_moduli_j = jax.jit(fem.tangent_moduli, static_argnums=(0,))
# the analytic projection of isotropic moduli does not depend on the law: one compile for all
_iso_j = jax.jit(mproj.project_isotropic)
_eigh_j = jax.jit(mproj.project_eigh)


@pytest.mark.slow  # 8 s; run with -m slow
def test_projected_moduli_all_isotropic_laws_and_degenerate_states():
    """Random (incl. inverted) F plus repeated / zero singular values, reflections,
    rotations: analytic == eigh clamp, PSD, no NaN, for every isotropic law; float32 for the
    default law."""
    Rs = Rotation.random(4, random_state=1).as_matrix()
    special = np.array(
        [
            np.eye(3),
            Rs[0],
            Rs[1] @ np.diag([2, 2, 2.0]) @ Rs[2].T,
            Rs[3] @ np.diag([1, 0.3, 0.0]) @ Rs[0].T,
            Rs[0] @ np.diag([1, 0, 0.0]),
            np.zeros((3, 3)),
            Rs[0] @ np.diag([1, 1, -1.0]),
            Rs[2] @ np.diag([0.2, 0.2, -0.1]) @ Rs[3].T,
            Rs[1] @ np.diag([1, 1 + 1e-9, 0.7]) @ Rs[2].T,
        ]
    )
    rng = np.random.default_rng(7)
    rand = np.eye(3) + 0.5 * rng.standard_normal((60, 3, 3))
    rand[:8, :, 0] *= -1.0
    n = 32
    cases = {
        "stvk": np.concatenate([special, rand]),
        "stable_neohookean": np.concatenate([special, rand]),
        # corotational: no s_i + s_j = 0 states (its tangent is singular there) nor F = 0
        "corotational": np.concatenate([special[[0, 1, 2, 3, 7, 8]], rand]),
        "neohookean": np.concatenate([special[[0, 1, 2, 8]], rand[np.linalg.det(rand) > 0]]),
    }
    runs = [(law, jnp.float64, 1e-12) for law in cases] + [("stable_neohookean", jnp.float32, 3e-5)]
    for law, dtype, tol in runs:
        F = jnp.asarray(cases[law][:n], dtype)
        mu, lam = jnp.full(n, 3e3, dtype), jnp.full(n, 3e4, dtype)
        A = _moduli_j(law, F, mu, lam)
        Pa = _iso_j(A, F)
        Pe = _eigh_j(A)
        assert Pa.dtype == dtype and bool(jnp.all(jnp.isfinite(Pa)))
        scale = np.abs(np.asarray(A, np.float64)).max(axis=(1, 2))
        err = np.abs(np.asarray(Pa, np.float64) - np.asarray(Pe, np.float64)).max(axis=(1, 2)) / scale
        assert err.max() < tol, (law, dtype, err)
        w = np.linalg.eigvalsh(np.asarray(Pa, np.float64))
        assert (w[:, 0] / scale).min() > -10 * tol
        if dtype == jnp.float64 and law != "neohookean":
            assert (np.linalg.eigvalsh(np.asarray(A))[:, 0] / scale).min() < -1e-3  # something was projected


def test_projection_linear_law_closed_form():
    F = jnp.asarray(np.eye(3) + 0.4 * np.random.default_rng(2).standard_normal((5, 3, 3)))
    mu, lam = jnp.full(5, 3e3), jnp.full(5, 3e4)
    Pa = fem.projected_tangent_moduli("linear", F, mu, lam)
    Pe = fem.projected_tangent_moduli("linear", F, mu, lam, projection="eigh")
    np.testing.assert_allclose(Pa, Pe, rtol=0, atol=1e-11 * 3e4)
    np.testing.assert_allclose(Pa, fem.tangent_moduli("linear", F, mu, lam), rtol=0, atol=1e-11 * 3e4)  # already PSD
    with pytest.raises(ValueError, match="unknown projection"):
        fem.projected_tangent_moduli("linear", F, mu, lam, projection="svd")


def test_neohookean_hessian_raises_for_inverted_elements(beam, fem_setup):
    _, _, params, _, _ = fem_setup
    body = fem.make_body(beam, "neohookean")
    x = jnp.asarray(beam.nodes).at[:, 0].multiply(-1.0)  # mirror: every element inverted
    with pytest.raises(Exception, match="neo-Hookean"):
        jax.block_until_ready(fem_hess_j(x, body, params))


# ----------------------------------------------------------------------------------------
# springs
def _anchored_network(beam):
    """Edge springs of the beam plus one anchored spring per clamp node (anchors ≥ N)."""
    clamp = beam.node_sets["clamp"]
    anchors = beam.nodes[clamp] - np.array([0.01, 0.0, 0.0])
    n = beam.n_nodes
    pairs = np.concatenate([beam.edges, np.stack([clamp, n + np.arange(clamp.size)], 1)])
    return pairs, anchors


@pytest.mark.parametrize("law", list(SPRING_LAW_PARAMS))
def test_spring_matvec_equals_hvp_with_anchors(law, beam, fem_setup):
    x, v, _, _, _ = fem_setup
    pairs, anchors = _anchored_network(beam)
    body = springs.make_body(beam.nodes, pairs, anchors=anchors, law=law)
    params = springs.make_params(body, 50.0, **SPRING_LAW_PARAMS[law])
    conn = springs.hessian_conn(body)
    assert conn.shape == (body.n_springs, 2) and (conn == -1).sum() == anchors.shape[0]
    pattern, (slots,) = sparse.make_pattern(beam.n_nodes, [conn])
    H = spring_hess_j(x, body, params)
    assert H.shape == (body.n_springs, 6, 6)
    values = assemble_j(pattern, [slots], [H])
    assert _rel(matvec_j(pattern, values, v), spring_hvp_j(x, v, body, params)) < 1e-10
    n = 3 * beam.n_nodes
    K = sparse.to_scipy(pattern, values).toarray()
    Kref = np.asarray(jax.jit(jax.hessian(springs.energy))(x, body, params)).reshape(n, n)
    np.testing.assert_allclose(K, Kref, rtol=0, atol=1e-10 * np.abs(Kref).max())


def test_thigh_network_two_terms_matvec(fem_setup):
    skin = tmesh.thigh().surface_mesh("skin")
    surf, vol = springs.thigh_network(skin, thickness=0.03)
    n = skin.nodes.shape[0]
    ps = springs.make_params(surf, 40.0, c=0.1)
    pv = springs.make_params(vol, 150.0 * (1 + 0.3 * np.cos(np.arange(n))), dmax=0.02, c=0.2)
    rng = np.random.default_rng(5)
    x = jnp.asarray(skin.nodes + 0.003 * rng.standard_normal(skin.nodes.shape))
    v = jnp.asarray(rng.standard_normal(skin.nodes.shape))
    pattern, (s_surf, s_vol) = sparse.make_pattern(n, [springs.hessian_conn(surf), springs.hessian_conn(vol)])
    values = assemble_j(pattern, [s_surf, s_vol], [spring_hess_j(x, surf, ps), spring_hess_j(x, vol, pv)])
    hv = spring_hvp_j(x, v, surf, ps) + spring_hvp_j(x, v, vol, pv)
    assert _rel(matvec_j(pattern, values, v), hv) < 1e-10
    # at rest the anchored hyperbolic springs contribute their full stiffness k along u
    H0 = spring_hess_j(jnp.asarray(skin.nodes), vol, pv)
    assert np.allclose(np.trace(np.asarray(H0[:, :3, :3]), axis1=1, axis2=2), np.asarray(pv["k"]))


def test_spring_projection_drops_compressive_geometric_stiffness():
    X = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    body = springs.make_body(X, np.array([[0, 1]]), law="linear")
    params = springs.make_params(body, 100.0)
    x = jnp.asarray([[0.0, 0, 0], [0.5, 0, 0]])  # compressed to half length: t/l = −100 N/m
    H = spring_hess_j(x, body, params)
    Hp = spring_hess_j(x, body, params, project=True)
    assert _min_eig_ratio(H)[0] < -0.3 and _min_eig_ratio(Hp)[0] > -1e-14
    np.testing.assert_allclose(Hp[0, :3, :3], np.diag([100.0, 0, 0]), atol=1e-12)
    xs = jnp.asarray([[0.0, 0, 0], [1.5, 0, 0]])  # stretched: already PSD, unchanged
    np.testing.assert_allclose(spring_hess_j(xs, body, params, project=True), spring_hess_j(xs, body, params))


# ----------------------------------------------------------------------------------------
# the block-sparse matrix itself
def test_pattern_structure(beam):
    conn = np.asarray(beam.tets)
    pattern, (slots,) = sparse.make_pattern(beam.n_nodes, [conn])
    row, col, diag = (np.asarray(a) for a in (pattern.row, pattern.col, pattern.diag))
    assert row.dtype == np.int32 and col.dtype == np.int32 and diag.dtype == np.int32
    assert np.all(np.diff(row.astype(np.int64) * beam.n_nodes + col) > 0)  # sorted, unique
    assert np.array_equal(row[diag], np.arange(beam.n_nodes)) and np.array_equal(col[diag], np.arange(beam.n_nodes))
    pairs = set(zip(row.tolist(), col.tolist()))
    assert all((j, i) in pairs for i, j in pairs)  # structurally symmetric
    edges = {tuple(e) for e in beam.edges.tolist()}
    assert len(pairs) == beam.n_nodes + 2 * len(edges)
    s = np.asarray(slots)
    assert s.shape == (beam.n_tets, 4, 4)
    assert np.array_equal(row[s], np.broadcast_to(conn[:, :, None], s.shape))
    assert np.array_equal(col[s], np.broadcast_to(conn[:, None, :], s.shape))
    # −1 entries map to the dummy slot B
    p2, (s2,) = sparse.make_pattern(5, [np.array([[0, -1], [2, 4]])])
    assert np.asarray(s2)[0].tolist() == [[int(p2.diag[0]), p2.n_blocks], [p2.n_blocks, p2.n_blocks]]
    assert p2.n_blocks == 5 + 2


def test_pattern_and_assemble_errors(beam, fem_setup):
    _, _, _, pattern, slots = fem_setup
    with pytest.raises(ValueError, match="outside -1"):
        sparse.make_pattern(4, [np.array([[0, 5]])])
    with pytest.raises(ValueError, match="integer"):
        sparse.make_pattern(4, [np.array([0.0, 1.0])])
    with pytest.raises(TypeError, match="sequence"):
        sparse.make_pattern(4, np.array([[0, 1]]))
    H = jnp.zeros((beam.n_tets, 12, 12))
    with pytest.raises(ValueError, match="must have shape"):
        sparse.assemble(pattern, [slots], [H[:, :6, :6]])
    with pytest.raises(ValueError, match="one block array per slot"):
        sparse.assemble(pattern, [slots], [H, H])
    with pytest.raises(ValueError, match="diag must have shape"):
        sparse.assemble(pattern, [slots], [H], diag=jnp.ones((3,)))
    values = assemble_j(pattern, slots, H)  # a single term without lists
    with pytest.raises(ValueError, match="v must have shape"):
        sparse.matvec(pattern, values, jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="values must have shape"):
        sparse.matvec(pattern, values[:-1], jnp.zeros((beam.n_nodes, 3)))


def test_assemble_diag_terms(beam, fem_setup):
    x, v, params, pattern, slots = fem_setup
    body = fem.make_body(beam, "linear")
    H = fem_hess_j(x, body, params)
    m = jnp.asarray(np.random.default_rng(0).uniform(1, 2, (beam.n_nodes, 3)))
    K = matvec_j(pattern, assemble_j(pattern, [slots], [H]), v)
    np.testing.assert_allclose(matvec_j(pattern, assemble_j(pattern, [slots], [H], diag=m), v), K + m * v, rtol=1e-12)
    D = jnp.asarray(np.random.default_rng(1).standard_normal((beam.n_nodes, 3, 3)))
    np.testing.assert_allclose(matvec_j(pattern, assemble_j(pattern, [slots], [H], diag=D), v), K + jnp.einsum("nij,nj->ni", D, v), rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(jax.jit(sparse.diagonal_blocks)(pattern, assemble_j(pattern, [], [], diag=D)), D)


def test_apply_dirichlet(beam, fem_setup):
    x, _, params, pattern, slots = fem_setup
    body = fem.make_body(beam, "stable_neohookean")
    values = assemble_j(pattern, [slots], [fem_hess_j(x, body, params, project=True, projection="analytic")])
    fixed = np.zeros((beam.n_nodes, 3), bool)
    fixed[beam.node_sets["clamp"]] = True
    fixed[beam.node_sets["tip"][0], 1] = True  # one single component too
    Kd = sparse.to_scipy(pattern, jax.jit(sparse.apply_dirichlet)(pattern, values, jnp.asarray(fixed))).toarray()
    K = sparse.to_scipy(pattern, values).toarray()
    f = fixed.reshape(-1)
    np.testing.assert_array_equal(Kd[f][:, f], np.eye(f.sum()))
    assert np.all(Kd[f][:, ~f] == 0) and np.all(Kd[~f][:, f] == 0)
    np.testing.assert_array_equal(Kd[~f][:, ~f], K[~f][:, ~f])
    np.testing.assert_allclose(Kd, Kd.T, rtol=0, atol=1e-12 * np.abs(Kd).max())
    assert np.linalg.eigvalsh(Kd)[0] > 0  # clamped: SPD
    # whole-node (N,) mask is the same as all three components
    node_fixed = np.zeros(beam.n_nodes, bool)
    node_fixed[beam.node_sets["clamp"]] = True
    dirichlet_j = jax.jit(sparse.apply_dirichlet)
    np.testing.assert_array_equal(dirichlet_j(pattern, values, node_fixed), dirichlet_j(pattern, values, np.repeat(node_fixed[:, None], 3, 1)))
    with pytest.raises(ValueError, match="fixed must have shape"):
        sparse.apply_dirichlet(pattern, values, np.zeros((2, 3), bool))


def test_node_coloring_is_valid(beam, fem_setup):
    _, _, _, pattern, _ = fem_setup
    colour = sparse.node_coloring(pattern)
    row, col = np.asarray(pattern.row), np.asarray(pattern.col)
    off = row != col
    assert colour.shape == (beam.n_nodes,) and colour.min() == 0
    assert np.all(colour[row[off]] != colour[col[off]])
    assert colour.max() + 1 <= 15  # Kuhn meshes: ≤ 14 neighbours, greedy uses ≤ 15 colours


def test_diagonal_blocks(fem_setup):
    x, _, params, pattern, slots = fem_setup
    values = jnp.asarray(np.random.default_rng(0).standard_normal((pattern.n_blocks, 3, 3)))
    K = sparse.to_scipy(pattern, values).toarray()
    D = np.asarray(jax.jit(sparse.diagonal_blocks)(pattern, values))
    for i in (0, 7, pattern.n_nodes - 1):
        np.testing.assert_array_equal(D[i], K[3 * i : 3 * i + 3, 3 * i : 3 * i + 3])


# ----------------------------------------------------------------------------------------
# precision, jit, vmap
@pytest.mark.slow  # 6-10 s; float32 bodies of every law stay float32 (tests/test_precision.py) in the default run
def test_float32_bodies(beam, fem_setup):
    x, v, params, pattern, slots = fem_setup
    p32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), params)
    # corotational: its polar rotation promotes float32 to float64 unless cast back; the
    # float32 projection is checked at moduli level above
    for law in ("corotational",):
        b64 = fem.make_body(beam, law)
        b32 = fem.make_body(beam, law, dtype=jnp.float32)
        x32 = x.astype(jnp.float32)
        H32 = fem_hess_j(x32, b32, p32)
        assert H32.dtype == jnp.float32
        H64 = fem_hess_j(x, b64, params)
        assert float(jnp.abs(H32 - H64).max() / jnp.abs(H64).max()) < 1e-4
        vals32 = assemble_j(pattern, [slots], [H32])
        assert vals32.dtype == jnp.float32
        y32 = matvec_j(pattern, vals32, v.astype(jnp.float32))
        assert y32.dtype == jnp.float32 and _rel(y32, fem_hvp_j(x, v, b64, params)) < 1e-4
    # float64 parameters are cast to the positions' dtype
    assert fem_hess_j(x.astype(jnp.float32), fem.make_body(beam, "linear", dtype=jnp.float32), params).dtype == jnp.float32
    sb = springs.edge_body(beam, law="relative")
    sb32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32) if jnp.issubdtype(a.dtype, jnp.floating) else a, sb)
    sp = springs.make_params(sb32, 50.0)
    assert spring_hess_j(x.astype(jnp.float32), sb32, sp).dtype == jnp.float32


def test_jit_and_vmap_over_params(beam, fem_setup):
    x, v, params, pattern, slots = fem_setup
    body = fem.make_body(beam, "stable_neohookean")
    Es = jnp.asarray([20e3, 50e3, 80e3])

    def product(E):
        mu, lam = fem.lame(E, NU)
        p = fem.FEMParams(mu=jnp.full(beam.n_tets, mu), lam=jnp.full(beam.n_tets, lam), rho=params.rho)
        values = sparse.assemble(pattern, [slots], [fem.element_hessians(x, body, p)])
        return sparse.matvec(pattern, values, v)

    batched = jax.jit(jax.vmap(product))(Es)
    for k, E in enumerate(Es):
        mu, lam = fem.lame(E, NU)
        p = fem.FEMParams(mu=jnp.full(beam.n_tets, mu), lam=jnp.full(beam.n_tets, lam), rho=params.rho)
        np.testing.assert_allclose(batched[k], fem_hvp_j(x, v, body, p), rtol=1e-10, atol=1e-8)
    # a parameter gradient through the assembled product (d/dE of vᵀKv = vᵀKv / E for fixed ν)
    g = jax.jit(jax.grad(lambda E: jnp.sum(v * product(E))))(Es[1])
    np.testing.assert_allclose(g, jnp.sum(v * batched[1]) / Es[1], rtol=1e-9)


# ----------------------------------------------------------------------------------------
# the product layout (sparse.operator) against SciPy, in both formats
def _permuted_beam(beam, seed=3):
    """The beam with its nodes in a random order: the block band is lost, so the pattern's
    product layout is sliced block-ELL instead of block-DIA."""
    perm = np.random.default_rng(seed).permutation(beam.n_nodes)
    inv = np.argsort(perm)
    return beam.nodes[perm], inv[np.asarray(beam.tets)]


@pytest.mark.parametrize("order", ["natural", "permuted"])
def test_operator_layout_matches_scipy_and_matvec(order):
    base = tmesh.beam("base")  # 525 nodes: in natural order 15 block diagonals hold 1.29x its blocks
    nodes, tets = (base.nodes, np.asarray(base.tets)) if order == "natural" else _permuted_beam(base)
    pattern, (slots,) = sparse.make_pattern(len(nodes), [tets])
    assert pattern.layout.fmt == ("dia" if order == "natural" else "ell")
    rng = np.random.default_rng(0)
    values = jnp.asarray(rng.standard_normal((pattern.n_blocks, 3, 3)))
    v = jnp.asarray(rng.standard_normal((len(nodes), 3)))
    K = sparse.to_scipy(pattern, values)
    ref = (K @ np.asarray(v).reshape(-1)).reshape(-1, 3)
    op_j = jax.jit(lambda a, b: sparse.operator(pattern, a)(b))
    np.testing.assert_allclose(op_j(values, v), ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(op_j(values, v), matvec_j(pattern, values, v), rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    # vmap over values and vectors (a batch of different matrices)
    V2 = jnp.stack([values, 2.0 * values + 1.0])
    v2 = jnp.stack([v, -v])
    out = jax.jit(jax.vmap(lambda a, b: sparse.operator(pattern, a)(b)))(V2, v2)
    for i in range(2):
        np.testing.assert_allclose(out[i], matvec_j(pattern, V2[i], v2[i]), rtol=1e-12, atol=1e-10)
    # linear in both arguments: jvp with respect to the values and the vector
    dV = jnp.asarray(rng.standard_normal(values.shape))
    dv = jnp.asarray(rng.standard_normal(v.shape))
    _, t = jax.jit(lambda *x: jax.jvp(lambda a, b: sparse.operator(pattern, a)(b), x[:2], x[2:]))(values, v, dV, dv)
    np.testing.assert_allclose(t, matvec_j(pattern, dV, v) + matvec_j(pattern, values, dv), rtol=1e-11, atol=1e-10)
    # and the reverse mode: the gradient of wᵀ K v with respect to v is Kᵀ w
    w = jnp.asarray(rng.standard_normal(v.shape))
    g = jax.jit(jax.grad(lambda b, a: jnp.sum(w * sparse.operator(pattern, a)(b))))(v, values)
    np.testing.assert_allclose(np.asarray(g).reshape(-1), K.T @ np.asarray(w).reshape(-1), rtol=1e-11, atol=1e-10)
    # the component-major product (the layout Newton's CG runs in)
    comp_j = jax.jit(lambda a, b: sparse.operator(pattern, a).components(b))
    np.testing.assert_allclose(comp_j(values, v.T).T, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    with pytest.raises(ValueError, match="values must have shape"):
        sparse.operator(pattern, values[:-1])
    with pytest.raises(ValueError, match="v must have shape"):
        sparse.operator(pattern, values)(v[:-1])
    with pytest.raises(ValueError, match="component-major"):
        sparse.operator(pattern, values).components(v)


def test_operator_layout_with_anchored_spring_terms():
    """A pattern with an isolated node (no element), a one-sided (anchored) spring and two terms
    still multiplies exactly: padding slots contribute nothing."""
    conn_a = np.array([[0, 1], [1, 2], [3, -1]])
    conn_b = np.array([[0, 2, 4]])
    pattern, _ = sparse.make_pattern(6, [conn_a, conn_b])
    rng = np.random.default_rng(5)
    values = jnp.asarray(rng.standard_normal((pattern.n_blocks, 3, 3)))
    v = jnp.asarray(rng.standard_normal((6, 3)))
    ref = (sparse.to_scipy(pattern, values) @ np.asarray(v).reshape(-1)).reshape(-1, 3)
    np.testing.assert_allclose(sparse.operator(pattern, values)(v), ref, rtol=1e-12, atol=1e-13)


# ----------------------------------------------------------------------------------------
# the hand-written batching rules (a vmapped chunk of Newton solves): the block-DIA product and
# the assembly scatter, against the per-member results, and their derivatives
def test_batched_dia_product_equals_per_member_products_and_differentiates():
    # a chain of 40 nodes with springs to the next and the next-but-one node: block-DIA with
    # offsets -2..2 (the same product code as a mesh's 15 block diagonals, far less to compile)
    n = 40
    conn = np.array([[i, i + 1] for i in range(n - 1)] + [[i, i + 2] for i in range(n - 2)])
    pattern, _ = sparse.make_pattern(n, [conn])
    assert pattern.layout.fmt == "dia" and pattern.layout.offsets == (-2, -1, 0, 1, 2)
    rng = np.random.default_rng(1)
    m = 3
    V = jnp.asarray(rng.standard_normal((m, pattern.n_blocks, 3, 3)))
    U = jnp.asarray(rng.standard_normal((m, 3, n)))
    Ks = [sparse.to_scipy(pattern, V[i]) for i in range(m)]

    def ref(i, u):
        return (Ks[i] @ np.asarray(u).T.reshape(-1)).reshape(-1, 3).T

    comp = lambda a, u: sparse.operator(pattern, a).components(u)  # noqa: E731
    tol = dict(rtol=1e-12, atol=1e-11)
    both = jax.jit(jax.vmap(comp))(V, U)  # values and vectors batched
    shared_v = jax.jit(jax.vmap(comp, in_axes=(None, 0)))(V[0], U)  # one matrix, many vectors
    shared_u = jax.jit(jax.vmap(comp, in_axes=(0, None)))(V, U[0])  # many matrices, one vector
    for i in range(m):
        np.testing.assert_allclose(both[i], ref(i, U[i]), **tol)
        np.testing.assert_allclose(shared_v[i], ref(0, U[i]), **tol)
        np.testing.assert_allclose(shared_u[i], ref(i, U[0]), **tol)
    # nested vmap (an outer batch over the inner one) falls back to JAX's own rules
    nested = jax.jit(jax.vmap(jax.vmap(comp)))(jnp.stack([V, 2.0 * V]), jnp.stack([U, U]))
    np.testing.assert_allclose(nested[1], 2.0 * both, **tol)
    # forward and reverse derivatives under vmap: d(wᵀ K u)/du = Kᵀ w, d/dV by finite differences
    W = jnp.asarray(rng.standard_normal(U.shape))
    g = jax.jit(jax.vmap(jax.grad(lambda a, u, w: jnp.sum(w * comp(a, u)), argnums=(0, 1))))(V, U, W)
    for i in range(m):
        np.testing.assert_allclose(np.asarray(g[1][i]).T.reshape(-1), Ks[i].T @ np.asarray(W[i]).T.reshape(-1), rtol=1e-11, atol=1e-10)
    dV = jnp.asarray(rng.standard_normal(V.shape))
    f = jax.jit(lambda a: jnp.sum(W * jax.vmap(comp)(a, U)))
    fd = (f(V + 1e-6 * dV) - f(V - 1e-6 * dV)) / 2e-6
    np.testing.assert_allclose(jnp.sum(jax.jit(jax.grad(f))(V) * dV), fd, rtol=1e-7)
    t = jax.jit(lambda a, da: jax.jvp(lambda b: jax.vmap(comp)(b, U), (a,), (da,))[1])(V, dV)
    np.testing.assert_allclose(t, jax.jit(jax.vmap(comp))(dV, U), rtol=1e-12, atol=1e-11)


def test_batched_assembly_equals_per_member_assembly_and_differentiates():
    """Two terms (tets, and springs with an anchor: slot B dropped) plus a diagonal, assembled
    for a batch of members by the batch-last scatter rule, equal each member's own assembly; an
    unbatched term or diagonal is shared; gradients and tangents go through the plain sum."""
    conn_a = np.array([[0, 1], [1, 2], [3, -1]])
    conn_b = np.array([[0, 2, 4, 5], [1, 2, 3, 5]])
    pattern, (sa, sb) = sparse.make_pattern(6, [conn_a, conn_b])
    rng = np.random.default_rng(2)
    m = 4
    Ha = jnp.asarray(rng.standard_normal((m, 3, 6, 6)))
    Hb = jnp.asarray(rng.standard_normal((m, 2, 12, 12)))
    Ha, Hb = Ha + jnp.swapaxes(Ha, -1, -2), Hb + jnp.swapaxes(Hb, -1, -2)  # symmetric element Hessians
    D = jnp.asarray(rng.standard_normal((m, 6, 3)))
    asm = jax.jit(lambda ha, hb, d: sparse.assemble(pattern, [sa, sb], [ha, hb], diag=d))
    tol = dict(rtol=1e-13, atol=1e-12)
    out = jax.jit(jax.vmap(asm))(Ha, Hb, D)
    for i in range(m):
        np.testing.assert_allclose(out[i], asm(Ha[i], Hb[i], D[i]), **tol)
    shared = jax.jit(jax.vmap(asm, in_axes=(0, None, None)))(Ha, Hb[0], D[0])  # one batched term, rest shared
    for i in range(m):
        np.testing.assert_allclose(shared[i], asm(Ha[i], Hb[0], D[0]), **tol)
    nodiag = jax.jit(jax.vmap(lambda ha, hb: sparse.assemble(pattern, [sa, sb], [ha, hb])))(Ha, Hb)
    np.testing.assert_allclose(nodiag[2], jax.jit(lambda ha, hb: sparse.assemble(pattern, [sa, sb], [ha, hb]))(Ha[2], Hb[2]), **tol)
    # the assembled matrix equals the dense sum of the element matrices (a reference without scatter)
    K = np.zeros((18, 18))
    for conn, H in ((conn_a, Ha[1]), (conn_b, Hb[1])):
        for e, nodes in enumerate(conn):
            for a, i in enumerate(nodes):
                for b, j in enumerate(nodes):
                    if i >= 0 and j >= 0:
                        K[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] += np.asarray(H[e, 3 * a : 3 * a + 3, 3 * b : 3 * b + 3])
    K += np.diag(np.asarray(D[1]).reshape(-1))
    np.testing.assert_allclose(sparse.to_scipy(pattern, out[1]).toarray(), K, **tol)
    # derivatives under vmap: the sum is linear, so d/dH of Σ W ⊙ K(H) is W gathered back
    W = jnp.asarray(rng.standard_normal(out.shape))
    f = jax.jit(lambda ha, hb, d: jnp.sum(W * jax.vmap(asm)(ha, hb, d)))
    dHa, dHb, dD = (jnp.asarray(rng.standard_normal(a.shape)) for a in (Ha, Hb, D))
    dHa, dHb = dHa + jnp.swapaxes(dHa, -1, -2), dHb + jnp.swapaxes(dHb, -1, -2)
    g = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(Ha, Hb, D)
    lin = jnp.sum(g[0] * dHa) + jnp.sum(g[1] * dHb) + jnp.sum(g[2] * dD)
    np.testing.assert_allclose(lin, f(dHa, dHb, dD), rtol=1e-11)
    t = jax.jit(lambda a, da: jax.jvp(lambda *x: jax.vmap(asm)(*x), a, da)[1])((Ha, Hb, D), (dHa, dHb, dD))
    np.testing.assert_allclose(t, jax.jit(jax.vmap(asm))(dHa, dHb, dD), **tol)
