r"""Tetrahedral finite elements (P1, one quadrature point): hyperelastic energy functions.

Kinematics (SPEC §3.1, seed eqs. (4)–(5)).  For a tetrahedron with rest nodes X₀..X₃ and
current nodes x₀..x₃, ``D_m = [X₁−X₀, X₂−X₀, X₃−X₀]``, ``D_s = [x₁−x₀, x₂−x₀, x₃−x₀]``,
the deformation gradient is ``F = D_s D_m⁻¹`` and the Green–Lagrange strain is
``E = ½(FᵀF − I)``.  The element energy is ``V_e Ψ(F)`` (``V_e = |det D_m|/6`` [m³],
Ψ [J/m³]) and the body energy is the sum over elements [J].

Constitutive laws Ψ(F; μ, λ) — Lamé parameters μ, λ [Pa] per element:

``linear``
    small strain, ε = sym(F) − I:  Ψ = μ ε:ε + λ/2 (tr ε)².  Not rotation invariant.
``stvk``
    St Venant–Kirchhoff (seed §II-B):  Ψ = μ E:E + λ/2 (tr E)².  Collapses in strong
    compression (P₁₁ → 0 as λ_s → 0); this is the model's known failure, not a bug.
``corotational``
    Ψ = μ ‖F − R‖² + λ/2 (tr(RᵀF − I))², R the rotation of the polar decomposition F = R S
    (the rotation maximising tr(RᵀF) over SO(3), i.e. the *rotation variant* of the polar
    factor, which stays a proper rotation for inverted elements, det F ≤ 0).
``stable_neohookean``
    log-free Smith, de Goes & Kim (2018) form, as in warp.fem:
    Ψ = μ/2 (I_C − 3) + λ̂/2 (J − 1 − μ/λ̂)² − μ²/(2λ̂),  λ̂ = λ + μ,  I_C = tr FᵀF,
    J = det F.  Ψ(I) = 0, P(I) = 0, it linearises to Hooke's law with (μ, λ), and it stays
    finite for J ≤ 0 (inversion-safe).
``neohookean``
    classic compressible form (FEniCS demo, FElupe ``NeoHookeCompressible``, the jax-fem
    S1 reference): Ψ = μ/2 (I_C − 3) − μ ln J + λ/2 (ln J)².  Undefined for J ≤ 0: the
    energy then raises a clear runtime error (``equinox.error_if``), never a NaN.

First Piola–Kirchhoff stresses P = ∂Ψ/∂F are written out by hand for the fast gradient:
element gradient ``g_a = V_e P ∇N_a`` with ∇N_a the rest shape-function gradients, assembled
by scatter-add (measured faster than a gather over the node→corner incidence table).  :func:`energy` carries a ``jax.custom_jvp`` so that ``jax.grad`` of it
uses this path, ``jax.jvp(jax.grad(energy))`` gives exact Hessian–vector products, and
gradients with respect to the parameters are exact too.  Autodiff of the plain energy is kept
as :func:`energy_reference` and the tests check one against the other.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._fastpath import with_fast_gradient
from ..mesh import Mesh

__all__ = [
    "LAWS",
    "TetBody",
    "FEMParams",
    "make_body",
    "make_params",
    "lame",
    "young_poisson",
    "lumped_mass",
    "deformation_gradient",
    "energy",
    "energy_reference",
    "gradient",
    "element_energies",
    "psi",
    "first_piola",
    "polar_rotation",
]

LAWS = ("linear", "stvk", "corotational", "stable_neohookean", "neohookean")


# ----------------------------------------------------------------------------------------
# Parameters and body
class FEMParams(NamedTuple):
    """Per-element material parameters (a PyTree of arrays; what users differentiate).

    mu, lam: Lamé parameters [Pa], shape (T,);  rho: density [kg/m³], shape (T,).
    """

    mu: jax.Array
    lam: jax.Array
    rho: jax.Array


def lame(E, nu):
    """Lamé parameters from Young's modulus E [Pa] and Poisson's ratio ν:
    μ = E / (2(1+ν)),  λ = E ν / ((1+ν)(1−2ν)).  Works on arrays and under jit/grad."""
    E = jnp.asarray(E)
    nu = jnp.asarray(nu)
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def young_poisson(mu, lam):
    """Inverse of :func:`lame`: E = μ(3λ+2μ)/(λ+μ), ν = λ/(2(λ+μ))."""
    mu = jnp.asarray(mu)
    lam = jnp.asarray(lam)
    return mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class TetBody:
    """Static topology and rest geometry of a tetrahedral body.

    Array fields are PyTree leaves (so a body can be passed into jitted functions without
    recompiling for a new mesh of the same size); ``law`` is static metadata.

    tets (T,4) int32; grad_n (T,4,3) rest shape-function gradients ∇N_a [1/m];
    vol (T,) rest volumes [m³]; rest (N,3) rest positions [m]; incidence (N,K) int32 indices
    into the flattened (T·4) element-corner list, padded with T·4 (a zero row) — the node →
    corner table used for lumped masses and by node-block solvers.
    """

    tets: jax.Array
    grad_n: jax.Array
    vol: jax.Array
    rest: jax.Array
    incidence: jax.Array
    law: str = dataclasses.field(default="stable_neohookean", metadata=dict(static=True))

    @property
    def n_nodes(self) -> int:
        return int(self.rest.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.tets.shape[0])


def _incidence(tets: np.ndarray, n_nodes: int) -> np.ndarray:
    flat = tets.reshape(-1)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=n_nodes)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = int(counts.max())
    inc = np.full((n_nodes, k), flat.size, dtype=np.int32)
    col = np.arange(flat.size) - np.repeat(start, counts)
    inc[flat[order], col] = order
    return inc


def make_body(mesh: Mesh, law: str = "stable_neohookean", dtype=None) -> TetBody:
    """Precompute the rest geometry of ``mesh`` for the constitutive ``law`` (one of
    :data:`LAWS`).  ``dtype`` defaults to JAX's default float (float64 with x64 enabled)."""
    if law not in LAWS:
        raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")
    X = mesh.nodes
    tets = mesh.tets
    Dm = np.transpose(X[tets[:, 1:]] - X[tets[:, [0]]], (0, 2, 1))  # columns = edges
    det = np.linalg.det(Dm)
    if np.any(det <= 0):
        bad = int(np.nonzero(det <= 0)[0][0])
        raise ValueError(f"tetrahedron {bad} is inverted or degenerate in the rest mesh; validate it with Mesh.from_tets")
    Bm = np.linalg.inv(Dm)  # rows k: gradient of N_{k+1}
    grad_n = np.concatenate([-Bm.sum(axis=1, keepdims=True), Bm], axis=1)  # (T,4,3)
    dtype = dtype or jnp.asarray(0.0).dtype
    return TetBody(
        tets=jnp.asarray(tets, dtype=jnp.int32),
        grad_n=jnp.asarray(grad_n, dtype=dtype),
        vol=jnp.asarray(det / 6.0, dtype=dtype),
        rest=jnp.asarray(X, dtype=dtype),
        incidence=jnp.asarray(_incidence(tets, X.shape[0])),
        law=law,
    )


def _per_element(value, mesh: Mesh, name: str) -> np.ndarray:
    """Scalar, (T,) array, or {region name: value} mapping → (T,) float array."""
    T = mesh.n_tets
    if isinstance(value, Mapping):
        out = np.full(T, np.nan)
        for reg, v in value.items():
            out[mesh.regions == mesh.region_id(reg)] = float(v)
        missing = [mesh.region_names[k] for k in np.unique(mesh.regions[np.isnan(out)])]
        if missing:
            raise ValueError(f"{name}: no value given for region(s) {missing}; give one for every region {list(mesh.region_names)}")
        return out
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(T, float(arr))
    if arr.shape != (T,):
        raise ValueError(f"{name}: expected a scalar, a region mapping or shape ({T},), got shape {arr.shape}")
    return arr


def make_params(mesh: Mesh, E=10e3, nu=0.45, rho=1000.0) -> FEMParams:
    """Per-element parameters from Young's modulus E [Pa], Poisson ratio ν and density ρ
    [kg/m³]; each may be a scalar, a (T,) array or a {region name: value} mapping
    (heterogeneous tissue).  Raises on ν ∉ (−1, 0.5), E ≤ 0 or ρ ≤ 0."""
    E = _per_element(E, mesh, "E")
    nu = _per_element(nu, mesh, "nu")
    rho = _per_element(rho, mesh, "rho")
    if np.any(~np.isfinite(E)) or np.any(E <= 0):
        raise ValueError("Young's modulus E must be finite and > 0 Pa")
    if np.any(nu <= -1) or np.any(nu >= 0.5):
        raise ValueError("Poisson's ratio must lie in (-1, 0.5); use 0.49-0.499 for nearly incompressible tissue")
    if np.any(rho <= 0):
        raise ValueError("density rho must be > 0 kg/m^3")
    mu, lam = lame(E, nu)
    return FEMParams(mu=jnp.asarray(mu), lam=jnp.asarray(lam), rho=jnp.asarray(rho))


def lumped_mass(body: TetBody, rho) -> jax.Array:
    """Row-sum lumped nodal masses m_a = Σ_e ρ_e V_e / 4 [kg], shape (N,).  Differentiable in ρ."""
    rho = jnp.broadcast_to(jnp.asarray(rho, body.vol.dtype), body.vol.shape)
    per_corner = jnp.repeat((rho * body.vol / 4.0), 4)
    per_corner = jnp.concatenate([per_corner, jnp.zeros((1,), per_corner.dtype)])
    return jnp.sum(per_corner[body.incidence], axis=1)


# ----------------------------------------------------------------------------------------
# Small 3×3 helpers (batched over leading axes)
def _det(F):
    return (
        F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
        - F[..., 0, 1] * (F[..., 1, 0] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 0])
        + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0])
    )


def _cof(F):
    """Cofactor matrix, cof F = det(F) F⁻ᵀ (= ∂ det F / ∂F)."""
    a, b, c = F[..., :, 0], F[..., :, 1], F[..., :, 2]
    return jnp.stack([jnp.cross(b, c), jnp.cross(c, a), jnp.cross(a, b)], axis=-1)


def _tr(A):
    return A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]


def _T(A):
    return jnp.swapaxes(A, -1, -2)


_EYE = np.eye(3)


def _sym_eigvals(H):
    """Eigenvalues l1 ≥ l2 ≥ l3 of symmetric 3×3 matrices (trigonometric formula, batched)."""
    p1 = H[..., 0, 1] ** 2 + H[..., 0, 2] ** 2 + H[..., 1, 2] ** 2
    q = _tr(H) / 3.0
    p2 = (H[..., 0, 0] - q) ** 2 + (H[..., 1, 1] - q) ** 2 + (H[..., 2, 2] - q) ** 2 + 2.0 * p1
    p = jnp.sqrt(p2 / 6.0)
    ps = jnp.where(p > 0, p, 1.0)
    B = (H - q[..., None, None] * _EYE) / ps[..., None, None]
    r = jnp.clip(_det(B) / 2.0, -1.0, 1.0)
    phi = jnp.arccos(r) / 3.0
    l1 = q + 2.0 * p * jnp.cos(phi)
    l3 = q + 2.0 * p * jnp.cos(phi + 2.0 * jnp.pi / 3.0)
    return l1, 3.0 * q - l1 - l3, l3


def _sym_min_eigvec(H, lam_min):
    """Unit eigenvector of symmetric 3×3 matrices H for their smallest eigenvalue
    ``lam_min``: the largest cross product of two rows of H − λ_min I."""
    A = H - lam_min[..., None, None] * _EYE
    c01 = jnp.cross(A[..., 0, :], A[..., 1, :])
    c02 = jnp.cross(A[..., 0, :], A[..., 2, :])
    c12 = jnp.cross(A[..., 1, :], A[..., 2, :])
    n01, n02, n12 = (jnp.sum(c * c, -1) for c in (c01, c02, c12))
    best = jnp.where((n01 >= n02) & (n01 >= n12), 0, jnp.where(n02 >= n12, 1, 2))
    v = jnp.where((best == 0)[..., None], c01, jnp.where((best == 1)[..., None], c02, c12))
    nv = jnp.sqrt(jnp.sum(v * v, -1, keepdims=True))
    fallback = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], H.dtype), v.shape)
    return jnp.where(nv > 1e-150, v / jnp.maximum(nv, 1e-300), fallback)


def _polar_rotation_primal(F):
    """Closed-form polar rotation, stable for nearly flat elements.

    With C = FᵀF, stretches s₁ ≥ s₂ from √eig(C) and s₃ = |det F|/(s₁ s₂), invariants
    i1, i2, i3 and U = √C = [−C² + (i1² − i2) C + i1 i3 I] / (i1 i2 − i3) (Hoger & Carlson
    1984), the identity F ± cof F = Q (U + cof U), cof U = C − i1 U + i2 I, gives the
    orthogonal polar factor Q = (F ± cof F)(U + cof U)⁻¹ without dividing by the smallest
    stretch (det Q = sign det F).  Inverted elements get the rotation variant Q (I − 2 v vᵀ),
    v the stretch direction of the smallest s_k."""
    C = _T(F) @ F
    c1, c2, c3 = _sym_eigvals(C)
    s1, s2 = (jnp.sqrt(jnp.maximum(c, 0.0)) for c in (c1, c2))
    J = _det(F)
    s3 = jnp.abs(J) / jnp.maximum(s1 * s2, 1e-300)
    i1 = s1 + s2 + s3
    i2 = s1 * s2 + s2 * s3 + s3 * s1
    i3 = s1 * s2 * s3
    U = (-(C @ C) + (i1**2 - i2)[..., None, None] * C + (i1 * i3)[..., None, None] * _EYE) / (i1 * i2 - i3)[..., None, None]
    M = C + (1.0 - i1)[..., None, None] * U + i2[..., None, None] * _EYE  # U + cof U
    sgn = jnp.where(J < 0, -1.0, 1.0)[..., None, None]
    Q = (F + sgn * _cof(F)) @ (_T(_cof(M)) / _det(M)[..., None, None])
    v = _sym_min_eigvec(C, c3)
    refl = _EYE - 2.0 * v[..., :, None] * v[..., None, :]
    return jnp.where((J < 0)[..., None, None], Q @ refl, Q)


@jax.custom_jvp
def polar_rotation(F):
    """Rotation R ∈ SO(3) of the polar decomposition F = R S (batched over leading axes).

    For det F > 0 this is the usual orthogonal polar factor; for inverted elements
    (det F ≤ 0) it is the rotation maximising tr(RᵀF) (the "rotation variant" of the SVD,
    U diag(1,1,−1) Vᵀ with the smallest singular value flipped).  Computed in closed form
    (Hoger–Carlson, no iteration, no SVD) plus an analytic reflection fix; its JVP is exact:
    dR = R [w]×, (tr(S) I − S) w = axial(RᵀdF − dFᵀR), S = RᵀF.
    """
    return _polar_rotation_primal(F)


@polar_rotation.defjvp
def _polar_rotation_jvp(primals, tangents):
    (F,), (dF,) = primals, tangents
    R = polar_rotation(F)
    S = _T(R) @ F
    S = 0.5 * (S + _T(S))
    A = _T(R) @ dF
    A = A - _T(A)  # skew = [a]× with a = axial
    a = jnp.stack([A[..., 2, 1], A[..., 0, 2], A[..., 1, 0]], axis=-1)
    M = _tr(S)[..., None, None] * _EYE - S
    # regularise the (rare) singular case s_i + s_j = 0 of strongly inverted elements
    eps = 1e-12 * (jnp.abs(_tr(S)) + 1.0)
    M = M + eps[..., None, None] * _EYE
    # closed-form 3×3 solve (M⁻¹ = cof(M)ᵀ / det M; batched LAPACK solves are slow on CPU)
    w = jnp.einsum("...ji,...j->...i", _cof(M), a) / _det(M)[..., None]
    W = jnp.stack(
        [
            jnp.stack([jnp.zeros_like(w[..., 0]), -w[..., 2], w[..., 1]], -1),
            jnp.stack([w[..., 2], jnp.zeros_like(w[..., 0]), -w[..., 0]], -1),
            jnp.stack([-w[..., 1], w[..., 0], jnp.zeros_like(w[..., 0])], -1),
        ],
        -2,
    )
    return R, R @ W


# ----------------------------------------------------------------------------------------
# Energy densities Ψ(F) [J/m³] and stresses P = ∂Ψ/∂F [Pa], batched over elements.
def psi(law: str, F, mu, lam):
    """Strain-energy density Ψ(F; μ, λ) of ``law`` [J/m³] (see the module docstring)."""
    if law == "linear":
        eps = 0.5 * (F + _T(F)) - _EYE
        tre = _tr(eps)
        return mu * jnp.sum(eps * eps, axis=(-1, -2)) + 0.5 * lam * tre**2
    if law == "stvk":
        E = 0.5 * (_T(F) @ F - _EYE)
        trE = _tr(E)
        return mu * jnp.sum(E * E, axis=(-1, -2)) + 0.5 * lam * trE**2
    if law == "corotational":
        R = polar_rotation(F)
        D = F - R
        t = _tr(_T(R) @ F) - 3.0
        return mu * jnp.sum(D * D, axis=(-1, -2)) + 0.5 * lam * t**2
    if law == "stable_neohookean":
        lh = lam + mu
        J = _det(F)
        Ic = jnp.sum(F * F, axis=(-1, -2))
        return 0.5 * mu * (Ic - 3.0) + 0.5 * lh * (J - 1.0 - mu / lh) ** 2 - 0.5 * mu**2 / lh
    if law == "neohookean":
        J = _det(F)
        J = eqx.error_if(
            J,
            jnp.any(J <= 0),
            "classic neo-Hookean: an element is inverted or flat (J = det F <= 0), where "
            "mu/2(I1-3) - mu ln J + lam/2 (ln J)^2 is undefined; use law='stable_neohookean', "
            "smaller load steps or a smaller time step",
        )
        lnJ = jnp.log(J)
        Ic = jnp.sum(F * F, axis=(-1, -2))
        return 0.5 * mu * (Ic - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2
    raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")


def first_piola(law: str, F, mu, lam):
    """First Piola–Kirchhoff stress P = ∂Ψ/∂F [Pa], written out by hand.

    linear: 2μ ε + λ tr(ε) I;  stvk: F(2μE + λ tr(E) I);  corotational: 2μ(F − R) + λ tr(RᵀF − I) R;
    stable_neohookean: μF + (λ̂(J − 1) − μ) cof F;  neohookean: μ(F − F⁻ᵀ) + λ ln J F⁻ᵀ.
    """
    m = mu[..., None, None]
    l = lam[..., None, None]
    if law == "linear":
        eps = 0.5 * (F + _T(F)) - _EYE
        return 2.0 * m * eps + l * _tr(eps)[..., None, None] * _EYE
    if law == "stvk":
        E = 0.5 * (_T(F) @ F - _EYE)
        return F @ (2.0 * m * E + l * _tr(E)[..., None, None] * _EYE)
    if law == "corotational":
        R = polar_rotation(F)
        return 2.0 * m * (F - R) + l * (_tr(_T(R) @ F) - 3.0)[..., None, None] * R
    if law == "stable_neohookean":
        lh = lam + mu
        J = _det(F)
        return m * F + (lh * (J - 1.0) - mu)[..., None, None] * _cof(F)
    if law == "neohookean":
        J = _det(F)
        J = eqx.error_if(
            J,
            jnp.any(J <= 0),
            "classic neo-Hookean: an element is inverted or flat (J = det F <= 0); use "
            "law='stable_neohookean', smaller load steps or a smaller time step",
        )
        FinvT = _cof(F) / J[..., None, None]
        return m * (F - FinvT) + (lam * jnp.log(J))[..., None, None] * FinvT
    raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")


# ----------------------------------------------------------------------------------------
def _check_x(x, body: TetBody):
    if x.shape != body.rest.shape:
        raise ValueError(
            f"positions have shape {tuple(x.shape)} but the body has {body.rest.shape[0]} nodes; "
            f"pass x with shape {tuple(body.rest.shape)} (metres)"
        )


def deformation_gradient(x, body: TetBody):
    """F_e = Σ_a x_a ⊗ ∇N_a for every element, shape (T,3,3)."""
    _check_x(x, body)
    xe = x[body.tets]  # (T,4,3)
    return jnp.einsum("tac,taj->tcj", xe, body.grad_n)


def element_energies(x, body: TetBody, params: FEMParams):
    """V_e Ψ(F_e) for every element [J], shape (T,)."""
    F = deformation_gradient(x, body)
    return body.vol * psi(body.law, F, params.mu, params.lam)


def energy_reference(x, body: TetBody, params: FEMParams):
    """Plain autodiff-able elastic energy Σ_e V_e Ψ(F_e) [J] (the reference for tests)."""
    return jnp.sum(element_energies(x, body, params))


def _assemble(elem, body: TetBody):
    """Sum per-corner vectors (T,4,3) into nodes (N,3) by scatter-add (measured faster on CPU
    than the gather over ``body.incidence``: 0.31 vs 0.56 ms at r2 on one core)."""
    return jnp.zeros(body.rest.shape, elem.dtype).at[body.tets.reshape(-1)].add(elem.reshape(-1, 3))


def gradient(x, body: TetBody, params: FEMParams):
    """∂E/∂x [N] (the negative of the elastic nodal forces), shape (N,3): g_a = Σ_e V_e P_e ∇N_a."""
    F = deformation_gradient(x, body)
    P = first_piola(body.law, F, params.mu, params.lam)
    ge = body.vol[:, None, None] * jnp.einsum("tcj,taj->tac", P, body.grad_n)
    return _assemble(ge, body)


def _energy(x, body: TetBody, params: FEMParams):
    """Elastic energy E(x) = Σ_e V_e Ψ(F_e) [J] of the body's ``law``.

    ``-jax.grad(energy)`` gives the nodal forces [N] through the hand-written stress path
    (:func:`gradient`); ``jax.jvp`` of that gradient gives exact Hessian–vector products;
    derivatives with respect to ``params`` (and the rest geometry) are exact.
    """
    return energy_reference(x, body, params)


energy = with_fast_gradient(_energy, gradient)
energy.__doc__ = _energy.__doc__
