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

from . import _guard
from ._fastpath import with_fast_gradient
from ..solvers.linear import lazy_cond as _lazy_cond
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

    grad_n_t (4,3,T) is ``grad_n`` stored component-major (``grad_n_t[a, j, e] =
    grad_n[e, a, j]``), the layout of the fast gradient (:func:`gradient`; strided reads of
    ``grad_n`` cost it ~0.4 ms at r2).  It is a derived copy: :func:`make_body` fills it; a
    body built with ``grad_n_t=None`` (or after replacing ``grad_n``) transposes ``grad_n`` on
    the fly instead.  The energy and its autodiff reference read only ``grad_n``.
    """

    tets: jax.Array
    grad_n: jax.Array
    vol: jax.Array
    rest: jax.Array
    incidence: jax.Array
    law: str = dataclasses.field(default="stable_neohookean", metadata=dict(static=True))
    grad_n_t: jax.Array | None = None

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
        grad_n_t=jnp.asarray(np.ascontiguousarray(np.transpose(grad_n, (1, 2, 0))), dtype=dtype),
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



def _positive_det(F, what: str):
    """det F, raising from compiled code (``eqx.error_if``) where an element is inverted or flat
    (J ≤ 0): there the classic neo-Hookean ``what`` is undefined."""
    return _check_positive_J(_det(F), what)


def _check_positive_J(J, what: str):
    """J unchanged where all J > 0; else a run-time error (NaN at a line-search trial point)."""
    if _guard.at_trial_point():  # a line-search trial point: NaN there, the search backtracks
        return jnp.where(J > 0, J, jnp.nan)
    return eqx.error_if(
        J,
        jnp.any(J <= 0),
        f"classic neo-Hookean: an element is inverted or flat (J = det F <= 0), where {what} is "
        "undefined; use law='stable_neohookean', smaller load steps or a smaller time step",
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


def _I(a):
    """The 3×3 identity in ``a``'s dtype (a NumPy float64 constant would promote float32 bodies)."""
    return jnp.eye(3, dtype=a.dtype)


# Component-major ("structure of arrays") per-element code.  A 3×3 field over the elements is
# a nested list ``f[i][j]`` of equally shaped arrays (shape (T,) in the energy path): XLA's CPU
# backend vectorises such scalar code along T, whereas batched (T,3,3) products and minor-axis
# stacks run several times slower.  XLA fuses cheap producers into *every* consumer (it has no
# sibling multi-output fusion on CPU), so values read by many later expressions are kept as
# buffers with :func:`_materialize` (measured at r2: dropping the keep of F slows the
# component-major gradient by ~40 %, dropping those of M or M⁻¹ in the polar rotation too).
def _comp(F):
    """(…,3,3) → nested lists of (…) arrays."""
    return [[F[..., i, j] for j in range(3)] for i in range(3)]


def _stack33(L):
    """Nested lists of (…) arrays → (…,3,3)."""
    return jnp.stack([jnp.stack(r, axis=-1) for r in L], axis=-2)


def _det_l(A):
    return (
        A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1])
        - A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0])
        + A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0])
    )


def _cof_l(A):
    """Cofactor matrix cof A = det(A) A⁻ᵀ of a nested-list 3×3."""
    return [
        [
            A[(i + 1) % 3][(j + 1) % 3] * A[(i + 2) % 3][(j + 2) % 3] - A[(i + 1) % 3][(j + 2) % 3] * A[(i + 2) % 3][(j + 1) % 3]
            for j in range(3)
        ]
        for i in range(3)
    ]


def _keep_l(L):
    """:func:`_materialize` every entry of a nested list."""
    return [[_materialize(a) for a in r] for r in L]


def _sym6(S6):
    s00, s11, s22, s01, s02, s12 = S6
    return [[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]]


# β(u) = 2 cos(⅔ arccos s), s = (u + 1)/2 ∈ [0, 1]: least-squares Chebyshev fit of degree 18
# written in the monomial basis of u (max error 1.6e-15 on [0, 1], checked in
# tests/test_fem.py::test_polar_eigen_polynomial).  It replaces arccos and two cosines of the
# trigonometric eigenvalue formula, which XLA evaluates with scalar (non-vectorised) code.
def _beta_coefficients() -> np.ndarray:
    from numpy.polynomial import chebyshev as C

    s = 0.5 + 0.5 * np.cos(np.linspace(0.0, np.pi, 4001))
    return C.cheb2poly(C.chebfit(2.0 * s - 1.0, 2.0 * np.cos(2.0 / 3.0 * np.arccos(s)), 18))


_BETA = _beta_coefficients()


def _sym_max_eigval(C6):
    """Largest eigenvalue of symmetric 3×3 matrices given by their entries
    (c00, c11, c22, c01, c02, c12).

    Trigonometric form: q = tr C / 3, p² = ‖C − qI‖²_F / 6, r = det((C − qI)/p)/2 ∈ [−1, 1];
    the eigenvalues are q + p β with β the roots of β³ − 3β = 2r, the largest
    β₁ = 2 cos(arccos(r)/3) = 2 cos(⅔ arccos s), s = √((1 + r)/2), a polynomial in s
    (:data:`_BETA`, |error| ≤ 1.6e-15), so l₁ = q + p β₁ is accurate to a few ε relative."""
    c00, c11, c22, c01, c02, c12 = C6
    tiny = jnp.finfo(c00.dtype).tiny
    q = (c00 + c11 + c22) * (1.0 / 3.0)
    a, b, c = c00 - q, c11 - q, c22 - q
    p2 = (a * a + b * b + c * c + 2.0 * (c01 * c01 + c02 * c02 + c12 * c12)) * (1.0 / 6.0)
    p = jnp.sqrt(p2)
    detB = a * (b * c - c12 * c12) - c01 * (c01 * c - c12 * c02) + c02 * (c01 * c12 - b * c02)
    r = jnp.clip(0.5 * detB / jnp.maximum(p2 * p, tiny), -1.0, 1.0)
    u = 2.0 * jnp.sqrt(0.5 + 0.5 * r) - 1.0
    beta = jnp.full_like(u, _BETA[-1])
    for coef in _BETA[-2::-1].tolist():  # Python floats: NumPy scalars would promote float32
        beta = beta * u + coef
    return q + p * beta


_POLAR_TAU = 1e-6  # ‖cof F‖ ≤ τ s_max²: F has (numerically) rank ≤ 1, R = I (see _polar_fix)
_SYM_IJ = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


def _polar_closed_form(f):
    """Orthogonal polar factor of nested-list F in closed form: (Q, U6, C6, c_min, inv, flat).

    With C = FᵀF, the largest stretch s₁ = √(max eig C) (:func:`_sym_max_eigval`), the other
    two through s₂s₃ = |det F|/s₁ and s₂ + s₃ (no split needed), invariants i₁ = Σs,
    i₂ = Σ s_is_j, i₃ = s₁s₂s₃ = |det F|, the stretch U = √C = [−C² + (i₁² − i₂) C + i₁i₃ I] / ((s₁+s₂)(s₂+s₃)(s₁+s₃))
    (Cayley–Hamilton, Hoger & Carlson 1984) and the identity F ± κ cof F = Q (U + κ cof U),
    cof U = C − i₁U + i₂I, κ = 1/s₁ (scale balance), give Q = (F ± κ cof F)(U + κ cof U)⁻¹
    (sign of det F) without dividing by the smallest stretch; det Q = sign det F.  ``inv`` (det F < 0) and ``flat`` (s₂ ≤ τ s₁, rank ≤ 1) flag the elements that
    :func:`_polar_fix` treats; U6, C6 are the entries (00, 11, 22, 01, 02, 12)."""
    dtype = f[0][0].dtype
    tiny = jnp.finfo(dtype).tiny
    C6 = [_materialize(f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j]) for i, j in _SYM_IJ]
    C = _sym6(C6)
    J = _det_l(f)
    cf = _cof_l(f)
    l1 = _sym_max_eigval(C6)
    # the other two stretches only through s₂s₃ = |J|/s₁ and s₂ + s₃ = √(l₂ + l₃ + 2s₂s₃),
    # l₂ + l₃ = (‖cof F‖² − J²/l₁)/l₁ (‖cof F‖² = Σ_{i<j} l_il_j): no cancellation, no split
    cof2 = sum(cf[i][j] * cf[i][j] for i in range(3) for j in range(3))
    flat = cof2 <= (_POLAR_TAU * l1) ** 2
    il1 = 1.0 / jnp.where(flat, 1.0, l1)
    s1 = jnp.sqrt(jnp.maximum(l1, 0.0))
    p23 = jnp.abs(J) * s1 * il1
    t23 = jnp.sqrt(jnp.maximum((cof2 - J * J * il1) * il1 + 2.0 * p23, 0.0))
    i1 = s1 + t23
    i2 = s1 * t23 + p23
    den = 1.0 / jnp.where(flat, 1.0, t23 * (l1 + s1 * t23 + p23))  # (s1+s2)(s2+s3)(s1+s3)
    al, be = (i1 * i1 - i2) * den, i1 * jnp.abs(J) * den
    s3 = 2.0 * p23 / jnp.maximum(t23 + jnp.sqrt(jnp.maximum(t23 * t23 - 4.0 * p23, 0.0)), tiny)  # smaller root
    # κ = 1/s₁ makes F + κ cof F = Q (U + κ cof U) dimensionally balanced (scale invariant)
    kap = s1 * il1
    U6, M6 = [], []
    for i, j in _SYM_IJ:
        cc = C[i][0] * C[0][j] + C[i][1] * C[1][j] + C[i][2] * C[2][j]
        uij = al * C[i][j] - den * cc + (be if i == j else 0.0)
        U6.append(uij)
        M6.append(kap * C[i][j] + (1.0 - kap * i1) * uij + (kap * i2 if i == j else 0.0))
    M = _sym6([_materialize(m) for m in M6])
    cm = _cof_l(M)
    dm = M[0][0] * cm[0][0] + M[0][1] * cm[0][1] + M[0][2] * cm[0][2]
    idm = 1.0 / jnp.where(flat, 1.0, dm)
    Minv = _sym6([_materialize(cm[i][j] * idm) for i, j in _SYM_IJ])
    sg = jnp.where(J < 0, -kap, kap).astype(dtype)
    G = [[f[i][j] + sg * cf[i][j] for j in range(3)] for i in range(3)]
    Q = [[G[i][0] * Minv[0][j] + G[i][1] * Minv[1][j] + G[i][2] * Minv[2][j] for j in range(3)] for i in range(3)]
    return Q, U6, C6, s3 * s3, J < 0, flat


def _unit_min_eigvec_l(C, c_min):
    """Unit eigenvector (3 arrays) of symmetric nested-list C for its smallest eigenvalue c_min.

    A = C − c_min I: the longest column of adj(A) (the cross products of A's rows), refined by
    one inverse-iteration step v ← adj(A) v (an error δ in c_min tilts the column by δ/gap,
    the step squares that).  Where adj(A) ≈ 0 (rank A ≤ 1: a repeated smallest eigenvalue,
    whose eigenspace is ⊥ A's rows) v = (row k of A) × e_{k+1}, k the largest diagonal entry
    (A ⪰ 0, so that row is the longest and not parallel to e_{k+1}); A = 0 gives e_z."""
    tr = C[0][0] + C[1][1] + C[2][2]
    isc = 1.0 / jnp.maximum(tr, jnp.finfo(tr.dtype).tiny)  # work on A / tr C (scale free)
    A = [[(C[i][j] - (c_min if i == j else 0.0)) * isc for j in range(3)] for i in range(3)]
    adj = _cof_l(A)  # symmetric: columns = rows × rows
    n = [adj[0][k] * adj[0][k] + adj[1][k] * adj[1][k] + adj[2][k] * adj[2][k] for k in range(3)]
    b01 = n[0] >= n[1]
    v = [jnp.where(b01, adj[i][0], adj[i][1]) for i in range(3)]
    nv = jnp.maximum(n[0], n[1])
    b2 = nv >= n[2]
    v = [jnp.where(b2, v[i], adj[i][2]) for i in range(3)]
    w = [adj[i][0] * v[0] + adj[i][1] * v[1] + adj[i][2] * v[2] for i in range(3)]
    nw = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    d0, d1, d2 = A[0][0], A[1][1], A[2][2]
    k0 = (d0 >= d1) & (d0 >= d2)
    k1 = ~k0 & (d1 >= d2)
    r = [jnp.where(k0, A[0][i], jnp.where(k1, A[1][i], A[2][i])) for i in range(3)]
    # r × e_{k+1}: k=0 → r × e_y = (−r_z, 0, r_x); k=1 → r × e_z = (r_y, −r_x, 0); k=2 → r × e_x = (0, r_z, −r_y)
    z = jnp.zeros_like(r[0])
    u = [jnp.where(k0, -r[2], jnp.where(k1, r[1], z)), jnp.where(k0, z, jnp.where(k1, -r[0], r[2])), jnp.where(k0, r[0], jnp.where(k1, z, -r[1]))]
    nu = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    # ‖adj(A) v‖ ~ (λ₁λ₂)² with tr A ≤ 1: rank 2 unless λ₂ ≲ ε^(3/8) λ₁
    use_w = nw > jnp.finfo(nw.dtype).eps ** 1.5
    v = [jnp.where(use_w, w[i], u[i]) for i in range(3)]
    nv = jnp.where(use_w, nw, nu)
    ok = nv > jnp.finfo(nv.dtype).tiny
    rv = jax.lax.rsqrt(jnp.where(ok, nv, 1.0))
    return [jnp.where(ok, v[i] * rv, float(i == 2)) for i in range(3)]


def _polar_fix(Q, C6, c_min, inv, flat):
    """Rotation variant on inverted elements, R = Q (I − 2 v vᵀ) with v the stretch direction
    of the smallest stretch (:func:`_unit_min_eigvec_l`; where s₂ = s₃ every unit v of that
    eigenspace gives a maximiser of tr(RᵀF)), and R = I where F has rank ≤ 1 (``flat``, F ≈ 0
    included: R is not defined there, any rotation keeps the energy finite)."""
    v = _unit_min_eigvec_l(_sym6(C6), c_min)
    Qv = [Q[i][0] * v[0] + Q[i][1] * v[1] + Q[i][2] * v[2] for i in range(3)]
    return [[jnp.where(flat, float(i == j), jnp.where(inv, Q[i][j] - 2.0 * Qv[i] * v[j], Q[i][j])) for j in range(3)] for i in range(3)]


_POLAR_GAP = 1e-2  # the signed formula is used where (σ₂ + σ₃)/s₁ ≥ this (error ≲ 10 ε s₁/(σ₂ + σ₃))


def _polar_signed(f):
    """Rotation variant R of nested-list F in closed form for both signs of det F: (R, ok).

    Signed stretches σ = (s₁, s₂, sign(J) s₃) make F = R U' with U' symmetric, U'² = C = FᵀF,
    det U' = J, R ∈ SO(3) the maximiser of tr(RᵀF) (no reflection step for inverted F).  From
    l₁ = s₁² (:func:`_sym_max_eigval`), κ = 1/s₁, p = σ₂σ₃ = J κ, l₂ + l₃ = (‖cof F‖² − J²/l₁)/l₁
    and t = σ₂ + σ₃ = √(l₂ + l₃ + 2p): cof F = R cof U', so G = F + κ cof F = R M with
    M = U' + κ cof U', whose eigenvalues are (m₁, t, t), m₁ = s₁ + p κ.  Hence
    M⁻¹ = (1/t + 1/m₁) I − M/(t m₁), and with Hoger–Carlson U' (Cayley–Hamilton, invariants
    i₁ = s₁ + t, i₂ = s₁t + p, i₃ = J, D = (s₁ + σ₂)(s₁ + σ₃) = l₁ + s₁t + p),
    M = a C + b C² + c I with a = −κ(l₂ + l₃)/D, b = κ/D, c = κ(i₂ − i₁J/D), so

        R = G (x₀ I + x₁ C + x₂ C²),   x₁ = −a/(t m₁),  x₂ = −b/(t m₁),  x₀ = 1/t + 1/m₁ − c/(t m₁).

    Only s₁, t and m₁ ≥ t are divided by: the relative error is ~ε s₁/t, never ε/s₃, so it
    holds through J = 0.  ``ok`` = t ≥ :data:`_POLAR_GAP` s₁ (t/s₁ is the gap that conditions
    the rotation variant; NaN for F = 0 reads as not ok); elsewhere :func:`_polar_rotation_lists`
    falls back to :func:`_polar_closed_form` + :func:`_polar_fix`.  The per-element scalars, G
    and the six entries of M⁻¹ are kept as buffers (:func:`_materialize`): one r2 gradient
    1.26 → 0.93 ms on one core against the unsigned form with its reflection branch."""
    M_ = _materialize
    C6 = [M_(f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j]) for i, j in _SYM_IJ]
    C = _sym6(C6)
    J = _det_l(f)
    cf = _cof_l(f)
    l1 = M_(_sym_max_eigval(C6))
    cof2 = sum(cf[i][j] * cf[i][j] for i in range(3) for j in range(3))
    kap = M_(jax.lax.rsqrt(l1))  # 1/s₁
    s1 = l1 * kap
    p = J * kap  # σ₂σ₃
    l23 = (cof2 - J * J * kap * kap) * kap * kap  # l₂ + l₃
    t = jnp.sqrt(jnp.maximum(l23 + 2.0 * p, 0.0))  # σ₂ + σ₃
    D = l1 + s1 * t + p
    m1 = s1 + p * kap
    tm = t * m1
    q = 1.0 / (tm * D)
    iD, beta = tm * q, D * q  # 1/D, 1/(t m₁): one division
    a = -kap * l23 * iD
    b = kap * iD
    c = kap * ((s1 * t + p) - (s1 + t) * J * iD)
    x1, x2 = M_(-beta * a), M_(-beta * b)
    x0 = M_((t + m1) * beta - beta * c)
    W6 = []
    for i, j in _SYM_IJ:
        cc = C[i][0] * C[0][j] + C[i][1] * C[1][j] + C[i][2] * C[2][j]
        W6.append(M_(x1 * C[i][j] + x2 * cc + (x0 if i == j else 0.0)))
    W = _sym6(W6)
    G = _keep_l([[f[i][j] + kap * cf[i][j] for j in range(3)] for i in range(3)])
    R = [[G[i][0] * W[0][j] + G[i][1] * W[1][j] + G[i][2] * W[2][j] for j in range(3)] for i in range(3)]
    return R, t >= _POLAR_GAP * s1


def _polar_rotation_lists(f):
    """R for nested-list F: :func:`_polar_signed`, and where it is not accurate (gap
    t/s₁ < :data:`_POLAR_GAP`: F of rank ≤ 1, or inverted with s₂ ≈ s₃, where R is not unique)
    :func:`_polar_closed_form` + :func:`_polar_fix`, evaluated only when some element needs it
    (:func:`~tissuejax.solvers.linear.lazy_cond`: lazy under ``vmap`` too; the primal of a
    ``custom_jvp`` function, never differentiated through)."""
    R, ok = _polar_signed(f)

    def fallback():
        Q, _, C6, c_min, inv, flat = _polar_closed_form(f)
        Rf = _polar_fix(Q, C6, c_min, inv, flat)
        return [[jnp.where(ok, R[i][j], Rf[i][j]) for j in range(3)] for i in range(3)]

    return _lazy_cond(~jnp.all(ok), fallback, R)


def _polar_dR(R, S6, df):
    """dR = R [w]×,  (tr(S) I − S) w = axial(RᵀdF − dFᵀR)  (nested lists; S = RᵀF symmetric).

    From RᵀF = S symmetric: the skew part of d(RᵀF) vanishes, and with dR = R W, W = [w]×,
    that reads W S + S W = A − Aᵀ (A = RᵀdF), i.e. [(tr S I − S) w]× = A − Aᵀ.  M = tr S I − S
    has eigenvalues s_i + s_j (signed); it is regularised by ε = 1e-12 (|tr S| + 1) for the
    (rare) singular case s₂ + s₃ = 0 of strongly inverted elements."""
    A = [[R[0][i] * df[0][j] + R[1][i] * df[1][j] + R[2][i] * df[2][j] for j in range(3)] for i in range(3)]
    a = [A[2][1] - A[1][2], A[0][2] - A[2][0], A[1][0] - A[0][1]]
    S = _sym6(S6)
    t = S[0][0] + S[1][1] + S[2][2]
    eps = 1e-12 * (jnp.abs(t) + 1.0)
    M = [[(t + eps if i == j else 0.0) - S[i][j] for j in range(3)] for i in range(3)]
    cm = _cof_l(M)
    idm = 1.0 / (M[0][0] * cm[0][0] + M[0][1] * cm[0][1] + M[0][2] * cm[0][2])
    w = [_materialize((cm[i][0] * a[0] + cm[i][1] * a[1] + cm[i][2] * a[2]) * idm) for i in range(3)]
    # (R [w]×)_ij = Σ_k R_ik ε_kjl w_l... column-wise: dR[:,0] = R (0, w2, −w1), etc.
    return [
        [R[i][1] * w[2] - R[i][2] * w[1], R[i][2] * w[0] - R[i][0] * w[2], R[i][0] * w[1] - R[i][1] * w[0]]
        for i in range(3)
    ]


@jax.custom_jvp
def _polar_flat(f9):
    """Polar rotation on a tuple of the 9 components of F (row-major); returns R's 9."""
    f = [list(f9[3 * i : 3 * i + 3]) for i in range(3)]
    R = _polar_rotation_lists(f)
    return tuple(R[i][j] for i in range(3) for j in range(3))


@_polar_flat.defjvp
def _polar_flat_jvp(primals, tangents):
    # R through the custom_jvp function itself, so that higher derivatives (jax.hessian of
    # the energy) use this rule again instead of differentiating the closed form
    (f9,), (df9,) = primals, tangents
    f = [list(f9[3 * i : 3 * i + 3]) for i in range(3)]
    df = [list(df9[3 * i : 3 * i + 3]) for i in range(3)]
    R9 = _polar_flat(f9)
    R = _keep_l([list(R9[3 * i : 3 * i + 3]) for i in range(3)])
    S6 = [_materialize(R[0][i] * f[0][j] + R[1][i] * f[1][j] + R[2][i] * f[2][j]) for i, j in _SYM_IJ]  # S = RᵀF
    dR = _polar_dR(R, S6, df)
    return tuple(R[i][j] for i in range(3) for j in range(3)), tuple(dR[i][j] for i in range(3) for j in range(3))


def _polar_l(f):
    """Polar rotation of nested-list F (differentiable: exact JVP through :func:`_polar_dR`)."""
    R9 = _polar_flat(tuple(f[i][j] for i in range(3) for j in range(3)))
    return [list(R9[3 * i : 3 * i + 3]) for i in range(3)]


def polar_rotation(F):
    """Rotation R ∈ SO(3) of the polar decomposition F = R S (batched over leading axes).

    For det F > 0 this is the usual orthogonal polar factor; for inverted elements
    (det F ≤ 0) it is the rotation maximising tr(RᵀF) (the "rotation variant" of the SVD,
    U diag(1,1,−1) Vᵀ with the smallest singular value flipped).  Computed in closed form
    (:func:`_polar_closed_form`: Hoger–Carlson, eigenvalues by a polynomial instead of
    arccos/cos, no iteration, no SVD) and, only when some element is inverted, the reflection
    Q (I − 2 v vᵀ) of :func:`_polar_fix`.  Its JVP is exact:
    dR = R [w]×, (tr(S) I − S) w = axial(RᵀdF − dFᵀR), S = RᵀF.  Keeps the dtype of F.
    """
    F = jnp.asarray(F)
    shape = F.shape[:-2]
    Ff = F.reshape((-1, 3, 3))
    R = _polar_l(_comp(Ff))
    return _stack33(R).reshape(shape + (3, 3))


# ----------------------------------------------------------------------------------------
# Energy densities Ψ(F) [J/m³] and stresses P = ∂Ψ/∂F [Pa], batched over elements.
def psi(law: str, F, mu, lam):
    """Strain-energy density Ψ(F; μ, λ) of ``law`` [J/m³] (see the module docstring)."""
    if law == "linear":
        eps = 0.5 * (F + _T(F)) - _I(F)
        tre = _tr(eps)
        return mu * jnp.sum(eps * eps, axis=(-1, -2)) + 0.5 * lam * tre**2
    if law == "stvk":
        E = 0.5 * (_T(F) @ F - _I(F))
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
        return _psi_neohookean(_det(F), jnp.sum(F * F, axis=(-1, -2)), mu, lam)
    raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")


def _psi_neohookean(J, Ic, mu, lam):
    """Classic neo-Hookean μ/2(I₁−3) − μ ln J + λ/2 (ln J)² from J and I₁, with its guard: +inf at
    a line-search trial point where J ≤ 0 (rejected), a clear error at an accepted state."""
    if _guard.at_trial_point():
        ok = J > 0
        lnJ = jnp.log(jnp.where(ok, J, 1.0))
        return jnp.where(ok, 0.5 * mu * (Ic - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2, jnp.inf)
    J = eqx.error_if(
        J,
        jnp.any(J <= 0),
        "classic neo-Hookean: an element is inverted or flat (J = det F <= 0), where "
        "mu/2(I1-3) - mu ln J + lam/2 (ln J)^2 is undefined; use law='stable_neohookean', "
        "smaller load steps or a smaller time step",
    )
    lnJ = jnp.log(J)
    return 0.5 * mu * (Ic - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2


def first_piola(law: str, F, mu, lam):
    """First Piola–Kirchhoff stress P = ∂Ψ/∂F [Pa], written out by hand.

    linear: 2μ ε + λ tr(ε) I;  stvk: F(2μE + λ tr(E) I);  corotational: 2μ(F − R) + λ tr(RᵀF − I) R;
    stable_neohookean: μF + (λ̂(J − 1) − μ) cof F;  neohookean: μ(F − F⁻ᵀ) + λ ln J F⁻ᵀ.
    """
    m = mu[..., None, None]
    l = lam[..., None, None]
    if law == "linear":
        eps = 0.5 * (F + _T(F)) - _I(F)
        return 2.0 * m * eps + l * _tr(eps)[..., None, None] * _I(F)
    if law == "stvk":
        E = 0.5 * (_T(F) @ F - _I(F))
        return F @ (2.0 * m * E + l * _tr(E)[..., None, None] * _I(F))
    if law == "corotational":
        R = polar_rotation(F)
        return 2.0 * m * (F - R) + l * (_tr(_T(R) @ F) - 3.0)[..., None, None] * R
    if law == "stable_neohookean":
        lh = lam + mu
        J = _det(F)
        return m * F + (lh * (J - 1.0) - mu)[..., None, None] * _cof(F)
    if law == "neohookean":
        J = _positive_det(F, "the stress")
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


def _grad_n_t(body: TetBody):
    """(4,3,T) component-major shape-function gradients (stored, or transposed on the fly)."""
    return body.grad_n_t if body.grad_n_t is not None else jnp.moveaxis(body.grad_n, 0, -1)


def _first_piola_corotational_l(f, mu, lam):
    """Corotational P = ∂Ψ/∂F on nested-list F (the formula of :func:`first_piola`), using
    tr(RᵀF) − 3 and P = 2μF + (λ(tr RᵀF − 3) − 2μ) R."""
    R = _keep_l(_polar_l(f))
    t = sum(R[i][j] * f[i][j] for i in range(3) for j in range(3))
    k = _materialize(lam * (t - 3.0) - 2.0 * mu)
    return [[2.0 * mu * f[i][j] + k * R[i][j] for j in range(3)] for i in range(3)]


def gradient(x, body: TetBody, params: FEMParams):
    """∂E/∂x [N] (the negative of the elastic nodal forces), shape (N,3): g_a = Σ_e V_e P_e ∇N_a.

    Corotational law: component-major evaluation (one (T,) array per component, see the notes
    above :func:`_comp`): corner positions gathered per component, F_cj = Σ_{a≥1}
    (x_a − x_0)_c ∇N_aj, P by :func:`_first_piola_corotational_l` (closed-form polar rotation),
    per-corner forces V P ∇N_a summed into the nodes by one-dimensional scatter-adds per corner
    and component (~2.5× faster than the batched path at r2).  Other laws: batched
    :func:`first_piola` and ``einsum``.  Same values to rounding (tested)."""
    _check_x(x, body)
    if body.law != "corotational":
        # the batched (T,3,3) path: as fast for the polynomial laws (measured at r2: stable
        # neo-Hookean 1.15 vs 1.15–1.5 ms) and it compiles 3× faster
        F = deformation_gradient(x, body)
        P = first_piola(body.law, F, params.mu, params.lam)
        return _assemble(body.vol[:, None, None] * jnp.einsum("tcj,taj->tac", P, body.grad_n), body)
    B = _grad_n_t(body)
    Bl = [[B[a, j] for j in range(3)] for a in range(4)]
    tets = body.tets
    xc = [x[:, c] for c in range(3)]
    x0 = [xc[c][tets[:, 0]] for c in range(3)]
    d = [[xc[c][tets[:, a]] - x0[c] for c in range(3)] for a in range(1, 4)]
    f = _keep_l([[d[0][c] * Bl[1][j] + d[1][c] * Bl[2][j] + d[2][c] * Bl[3][j] for j in range(3)] for c in range(3)])
    P = _first_piola_corotational_l(f, params.mu, params.lam)
    VP = _keep_l([[P[c][j] * body.vol for j in range(3)] for c in range(3)])
    # per-corner forces stay component-major: 12 one-dimensional scatter-adds (T,) → (N,)
    # instead of stacking them into (T,4,3) for one (T·4,3) scatter (the stack along the minor
    # axis alone cost ~0.6 ms at r2; gradient 3.4 → 2.7 ms on one core)
    cols = []
    for c in range(3):
        acc = jnp.zeros(body.rest.shape[0], VP[0][0].dtype)
        for a in range(4):
            acc = acc.at[tets[:, a]].add(VP[c][0] * Bl[a][0] + VP[c][1] * Bl[a][1] + VP[c][2] * Bl[a][2])
        cols.append(acc)
    return jnp.stack(cols, axis=-1)


def _deformation_gradient_l(x, body: TetBody):
    """F_cj = Σ_{a≥1} (x_a − x_0)_c ∇N_aj as nested lists of (T,) arrays (component-major)."""
    B = _grad_n_t(body)
    tets = body.tets
    xc = [x[:, c] for c in range(3)]
    x0 = [xc[c][tets[:, 0]] for c in range(3)]
    d = [[xc[c][tets[:, a]] - x0[c] for c in range(3)] for a in range(1, 4)]
    return [[d[0][c] * B[1, j] + d[1][c] * B[2, j] + d[2][c] * B[3, j] for j in range(3)] for c in range(3)]


def _psi_l(law: str, f, mu, lam):
    """Ψ of :func:`psi` on a nested-list F of (T,) arrays (same formulas, same guards)."""
    sq = lambda A: sum(A[i][j] * A[i][j] for i in range(3) for j in range(3))  # noqa: E731
    if law == "linear":
        eps = [[0.5 * (f[i][j] + f[j][i]) - (1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
        tre = eps[0][0] + eps[1][1] + eps[2][2]
        return mu * sq(eps) + 0.5 * lam * tre**2
    if law == "stvk":
        E = [[0.5 * (sum(f[k][i] * f[k][j] for k in range(3)) - (1.0 if i == j else 0.0)) for j in range(3)] for i in range(3)]
        trE = E[0][0] + E[1][1] + E[2][2]
        return mu * sq(E) + 0.5 * lam * trE**2
    if law == "corotational":
        R = _keep_l(_polar_l(f))
        t = sum(R[i][j] * f[i][j] for i in range(3) for j in range(3)) - 3.0
        D = [[f[i][j] - R[i][j] for j in range(3)] for i in range(3)]
        return mu * sq(D) + 0.5 * lam * t**2
    J = _det_l(f)
    Ic = sq(f)
    if law == "stable_neohookean":
        lh = lam + mu
        return 0.5 * mu * (Ic - 3.0) + 0.5 * lh * (J - 1.0 - mu / lh) ** 2 - 0.5 * mu**2 / lh
    if law == "neohookean":
        return _psi_neohookean(J, Ic, mu, lam)
    raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")


def _energy(x, body: TetBody, params: FEMParams):
    """Elastic energy E(x) = Σ_e V_e Ψ(F_e) [J] of the body's ``law``.

    ``-jax.grad(energy)`` gives the nodal forces [N] through the hand-written stress path
    (:func:`gradient`); ``jax.jvp`` of that gradient gives exact Hessian–vector products;
    derivatives with respect to ``params`` (and the rest geometry) are exact.  The value is
    computed component-major (one (T,) array per entry of F: 1.5 → 0.5 ms for the stable
    neo-Hookean at r2, one core) and equals :func:`energy_reference` to rounding (tested).
    """
    _check_x(x, body)
    f = _keep_l(_deformation_gradient_l(x, body))  # buffers: each entry is read by several sums
    return jnp.sum(body.vol * _psi_l(body.law, f, params.mu, params.lam))


# the value from the component-major _energy, x-derivatives from ``gradient``, and derivatives
# with respect to params and the rest geometry (grad_n, vol) from energy_reference
energy = with_fast_gradient(energy_reference, gradient, value=_energy)
energy.__doc__ = _energy.__doc__


# ----------------------------------------------------------------------------------------
# Element Hessians: tangent moduli A = ∂P/∂F, their PSD projection, and the 12×12 blocks
#
# Index conventions.  vec F has entry 3i + j for F_ij (row-major), so A[..., 3i+j, 3k+l] =
# ∂P_ij/∂F_kl = ∂²Ψ/∂F_ij∂F_kl (symmetric, [Pa]).  The element Hessian is
# H_e = V_e Gᵀ A_e G with G the 9×12 map ∂ vec F/∂ x_e, G[(c,j),(a,d)] = δ_cd ∇N_aj, i.e.
#     H_e[3a+c, 3b+d] = V_e Σ_{j,k} ∇N_aj A[(c,j),(d,k)] ∇N_bk      [N/m],
# rows/columns 3a + c for local node a of ``body.tets[e]`` and component c.
#
# Performance notes (XLA CPU, measured at r2 = 15,360 tets, experiments/bench_hessian.py):
# * small batched contractions are sums of broadcast products over element-major (T, …)
#   arrays, not einsum/matmul: batched 3×3 / 9×9 dot_generals run several times slower
#   (G-contraction 12.9 ms as einsum, ~2.5–4.5 ms as broadcast sums; a batched matmul with a
#   transposed operand 17 ms against 2 ms);
# * XLA fuses a cheap producer into every element of a consumer that reads it many times, so
#   the (T,9,9) moduli and the contraction's intermediate are kept as buffers
#   (:func:`_materialize`; without it 40 ms instead of ~6 ms); ``optimization_barrier`` does
#   not prevent this on CPU;
# * ``jnp.stack`` along a minor axis of many pieces is slow (a select chain per element), so
#   per-element scalar code (Jacobi, SVD frame) runs on component-major (T,) arrays and is
#   stacked once.

_EPS3 = np.zeros((3, 3, 3))
_EPS3[0, 1, 2] = _EPS3[1, 2, 0] = _EPS3[2, 0, 1] = 1.0
_EPS3[0, 2, 1] = _EPS3[2, 1, 0] = _EPS3[1, 0, 2] = -1.0
# ∂² det F/∂F_ia ∂F_jb = Σ_kc ε_ijk ε_abc F_kc, as a (9,9) table of (index into vec F, sign)
_HJ = np.einsum("ijk,abc->iajbkc", _EPS3, _EPS3).reshape(9, 9, 9)
_HJ_IDX = np.argmax(np.abs(_HJ), axis=-1)
_HJ_SGN = np.take_along_axis(_HJ, _HJ_IDX[..., None], axis=-1)[..., 0]
_I9 = np.eye(9)
_IKJL = np.einsum("ik,jl->ijkl", _EYE, _EYE).reshape(9, 9)  # δ_ik δ_jl  (identity on vec F)
_ILJK = np.einsum("il,jk->ijkl", _EYE, _EYE).reshape(9, 9)  # δ_il δ_jk  (transpose map)
_IJKL = np.einsum("ij,kl->ijkl", _EYE, _EYE).reshape(9, 9)  # δ_ij δ_kl  (trace ⊗ trace)
_P_SYM = 0.5 * (_IKJL + _ILJK)
_P_VOL = _IJKL / 3.0
_P_DEV = _P_SYM - _P_VOL


def _bmm(A, B):
    """Batched small matrix product (…,n,m)@(…,m,p) as a sum of broadcast products (fuses
    into one elementwise loop on CPU)."""
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def _outer9(a, b):
    """(…,3,3) ⊗ (…,3,3) → (…,9,9): out[..., 3i+j, 3k+l] = a_ij b_kl."""
    s = a.shape[:-2]
    return a.reshape(s + (9, 1)) * b.reshape(s + (1, 9))


def _t4(x):
    """(…,3,3,3,3) → (…,9,9)."""
    return x.reshape(x.shape[:-4] + (9, 9))


def tangent_moduli(law: str, F, mu, lam):
    """Tangent moduli A = ∂P/∂F = ∂²Ψ/∂F² [Pa] of ``law``, shape (…,9,9), written by hand
    (index 3i+j for F_ij; batched over the leading axes of F (…,3,3), μ and λ (…)).

    linear:   A = μ(δ_ik δ_jl + δ_il δ_jk) + λ δ_ij δ_kl.
    stvk:     A = δ_ik S_lj + μ(F_il F_kj + (FFᵀ)_ik δ_jl) + λ F_ij F_kl,  S = 2μE + λ tr(E) I.
    corotational (R the polar rotation, S = RᵀF, M = tr(S) I − S):
              A = 2μ I + λ vec R ⊗ vec R + (λ(tr S − 3) − 2μ) Z M⁻¹ Zᵀ,
              Z_{(k,l),q} = (R [e_q]×)_kl — from dR = R [w]×, w = M⁻¹ axial(RᵀdF − dFᵀR), with
              the same ε regularisation of M as :func:`polar_rotation`'s JVP.
    stable_neohookean: A = μ I + λ̂ cof F ⊗ cof F + (λ̂(J − 1) − μ) ∂²J/∂F²,
              (∂²J/∂F²)_{(i,a),(j,b)} = Σ ε_ijk ε_abc F_kc.
    neohookean (G = F⁻ᵀ): A = μ I + (μ − λ ln J) G_il G_kj + λ G_ij G_kl; raises (at run time)
              for J ≤ 0 like :func:`psi`.
    Checked against ``jax.jacfwd`` of :func:`first_piola` in the tests.
    """
    mu = jnp.asarray(mu, F.dtype)
    lam = jnp.asarray(lam, F.dtype)
    batch = F.shape[:-2]
    m2 = mu[..., None, None]
    l2 = lam[..., None, None]
    I9 = jnp.asarray(_I9, F.dtype)
    e = jnp.asarray(_EYE, F.dtype)  # typed constants: a NumPy float64 would promote float32 bodies
    if law == "linear":
        A = m2 * jnp.asarray(_IKJL + _ILJK, F.dtype) + l2 * jnp.asarray(_IJKL, F.dtype)
        return jnp.broadcast_to(A, batch + (9, 9))
    if law == "stvk":
        E = 0.5 * (_T(F) @ F - e)
        S = 2.0 * m2 * E + l2 * _tr(E)[..., None, None] * e
        Ft = _T(F)
        t1 = e[:, None, :, None] * _T(S)[..., None, :, None, :]  # δ_ik S_lj
        t2 = F[..., :, None, None, :] * Ft[..., None, :, :, None]  # F_il F_kj
        t3 = _bmm(F, Ft)[..., :, None, :, None] * e[None, :, None, :]  # (FFᵀ)_ik δ_jl
        return _t4(t1 + m2[..., None, None] * (t2 + t3)) + l2 * _outer9(F, F)
    if law == "corotational":
        R = polar_rotation(F).astype(F.dtype)
        S = _T(R) @ F
        S = 0.5 * (S + _T(S))
        trS = _tr(S)
        M = trS[..., None, None] * e - S
        M = M + (1e-12 * (jnp.abs(trS) + 1.0))[..., None, None] * e
        Minv = _cof(M) / _det(M)[..., None, None]  # M symmetric: M⁻¹ = cof(M)/det(M)
        eps = jnp.asarray(_EPS3, F.dtype)
        # Z[..., k, l, q] = Σ_m R_km ε_mql
        Z = sum(R[..., :, m, None, None] * _T(eps[m])[None, :, :] for m in range(3))
        Z = Z.reshape(batch + (9, 3))
        ZMZ = _bmm(_bmm(Z, Minv), _T(Z))
        k = (lam * (trS - 3.0) - 2.0 * mu)[..., None, None]
        return 2.0 * m2 * I9 + l2 * _outer9(R, R) + k * ZMZ
    if law == "stable_neohookean":
        lh = lam + mu
        J = _det(F)
        Ff = F.reshape(batch + (9,))
        HJ = jnp.asarray(_HJ_SGN, F.dtype) * Ff[..., _HJ_IDX]
        g = _cof(F)
        return m2 * I9 + lh[..., None, None] * _outer9(g, g) + (lh * (J - 1.0) - mu)[..., None, None] * HJ
    if law == "neohookean":
        J = _positive_det(F, "the tangent")
        G = _cof(F) / J[..., None, None]
        t = G[..., :, None, None, :] * _T(G)[..., None, :, :, None]  # G_il G_kj
        return m2 * I9 + (mu - lam * jnp.log(J))[..., None, None] * _t4(t) + l2 * _outer9(G, G)
    raise ValueError(f"unknown FEM law {law!r}; valid laws: {list(LAWS)}")


def _materialize(a):
    """Identity that makes XLA keep ``a`` as a buffer: ``a.at[0].set(a[0])``, a one-row
    scatter (not fusible, updates in place).  XLA's CPU fusion otherwise inlines a producer
    such as the (T,9,9) moduli into every element of a consumer that reads it many times
    (the 12×12 contraction), recomputing it ~10× (measured 40 ms instead of 6 ms at r2);
    ``lax.optimization_barrier`` is removed before fusion on CPU."""
    return a.at[0].set(a[0])


def _jacobi_rotate(A, V, p: int, q: int) -> None:
    """One Jacobi rotation zeroing A[p][q] of a symmetric 3×3 matrix held as nested lists of
    equally shaped arrays (in place); accumulates the rotation into the columns of V.

    t = tan θ = 2 a_pq sgn(d) / (|d| + √(d² + 4 a_pq²)), d = a_qq − a_pp (the smaller root,
    |θ| ≤ π/4; t = 0 when a_pq = 0, ±1 when d = 0), c = 1/√(1 + t²), s = t c."""
    apq, app, aqq = A[p][q], A[p][p], A[q][q]
    d = aqq - app
    den = jnp.abs(d) + jnp.sqrt(d * d + 4.0 * apq * apq)
    t = jnp.where(d >= 0, 2.0, -2.0) * apq / jnp.maximum(den, jnp.finfo(d.dtype).tiny)
    c = jax.lax.rsqrt(1.0 + t * t)
    s = t * c
    r = 3 - p - q
    arp, arq = A[r][p], A[r][q]
    A[p][p] = app - t * apq
    A[q][q] = aqq + t * apq
    A[p][q] = A[q][p] = jnp.zeros_like(apq)
    A[r][p] = A[p][r] = c * arp - s * arq
    A[r][q] = A[q][r] = s * arp + c * arq
    for k in range(3):
        vkp, vkq = V[k][p], V[k][q]
        V[k][p] = c * vkp - s * vkq
        V[k][q] = s * vkp + c * vkq


_SWEEP_LOOP = True  # a rolled lax.fori_loop over sweeps: same speed, ~3x faster compilation


def _eigh3_lists(A, sweeps: int = 4):
    """Cyclic Jacobi on a symmetric 3×3 matrix given as nested lists of arrays; returns
    (eigenvalues [w0, w1, w2], V as nested lists, columns = eigenvectors)."""
    one, zero = jnp.ones_like(A[0][0]), jnp.zeros_like(A[0][0])
    V = [[one if i == j else zero for j in range(3)] for i in range(3)]

    def sweep(_, carry):
        a, v = carry
        M = [[a[0], a[3], a[4]], [a[3], a[1], a[5]], [a[4], a[5], a[2]]]
        W = [list(r) for r in (v[0:3], v[3:6], v[6:9])]
        for p, q in ((0, 1), (0, 2), (1, 2)):
            _jacobi_rotate(M, W, p, q)
        return (M[0][0], M[1][1], M[2][2], M[0][1], M[0][2], M[1][2]), tuple(W[0] + W[1] + W[2])

    carry = ((A[0][0], A[1][1], A[2][2], A[0][1], A[0][2], A[1][2]), tuple(V[0] + V[1] + V[2]))
    if _SWEEP_LOOP:
        a, v = jax.lax.fori_loop(0, sweeps, sweep, carry)
    else:
        for k in range(sweeps):
            carry = sweep(k, carry)
        a, v = carry
    return [a[0], a[1], a[2]], [list(v[0:3]), list(v[3:6]), list(v[6:9])]


def _components(M):
    """(T,3,3) → nested lists of contiguous (T,) arrays (component-major: the per-element
    scalar code below then vectorises over elements)."""
    Mt = jnp.moveaxis(M, (-2, -1), (0, 1))
    return [[Mt[i, j] for j in range(3)] for i in range(3)]


def _from_components(L):
    return jnp.moveaxis(jnp.stack([jnp.stack(r) for r in L]), (0, 1), (-2, -1))


def _eigh3(M, sweeps: int = 4):
    """Eigen-decomposition of symmetric 3×3 matrices (T,3,3) by cyclic Jacobi with a fixed
    number of sweeps (branch-free, batched; 4 sweeps reach rounding level in float64 and
    float32 on random, clustered and repeated spectra — quadratic convergence).  Returns
    (w (T,3) unsorted, V (T,3,3) orthogonal with M ≈ V diag(w) Vᵀ)."""
    w, V = _eigh3_lists(_components(M), sweeps)
    return jnp.stack(w, -1), _from_components(V)


def _svd_frame(F):
    """Orthogonal U, V (T,3,3) (not necessarily rotations) with UᵀFV diagonal (to rounding).

    V: Jacobi eigenvectors of C = FᵀF sorted by decreasing eigenvalue; b_i = F v_i;
    u₁ = b₁/‖b₁‖, u₂ = Gram–Schmidt of b₂ against u₁ (any unit vector ⊥ u₁ when b₂ ≈ 0, flat
    elements), u₃ = u₁ × u₂.  Backward stable: UᵀFV = Σ + O(ε‖F‖)."""
    f = _components(F)
    C = [[sum(f[k][i] * f[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    cs, Vl = _eigh3_lists(C)
    vs = [[Vl[k][i] for k in range(3)] for i in range(3)]  # vs[i] = column i as 3 arrays
    for i, j in ((0, 1), (1, 2), (0, 1)):  # sorting network, descending eigenvalues
        sw = cs[i] < cs[j]
        cs[i], cs[j] = jnp.where(sw, cs[j], cs[i]), jnp.where(sw, cs[i], cs[j])
        vi, vj = vs[i], vs[j]
        vs[i] = [jnp.where(sw, b, a) for a, b in zip(vi, vj)]
        vs[j] = [jnp.where(sw, a, b) for a, b in zip(vi, vj)]
    tiny = jnp.finfo(F.dtype).tiny

    def mv(v):
        return [sum(f[i][k] * v[k] for k in range(3)) for i in range(3)]

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    def cross(a, b):
        return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]

    b1, b2 = mv(vs[0]), mv(vs[1])
    n1 = dot(b1, b1)
    r1 = jax.lax.rsqrt(jnp.maximum(n1, tiny))
    ok1 = n1 > tiny
    u1 = [jnp.where(ok1, b1[k] * r1, float(k == 0)) for k in range(3)]
    ub = dot(u1, b2)
    w = [b2[k] - ub * u1[k] for k in range(3)]
    nw = dot(w, w)
    # fallback ⊥ u1: u1 × e_x or u1 × e_y, whichever is longer (one has ‖·‖² ≥ 1/2)
    fa = [jnp.zeros_like(u1[0]), u1[2], -u1[1]]
    fb = [-u1[2], jnp.zeros_like(u1[0]), u1[0]]
    na, nb = dot(fa, fa), dot(fb, fb)
    useb = nb > na
    fc = [jnp.where(useb, b, a) for a, b in zip(fa, fb)]
    rc = jax.lax.rsqrt(jnp.maximum(jnp.maximum(na, nb), tiny))
    rw = jax.lax.rsqrt(jnp.maximum(nw, tiny))
    okw = nw > tiny
    u2 = [jnp.where(okw, w[k] * rw, fc[k] * rc) for k in range(3)]
    u3 = cross(u1, u2)
    U = [[u[k] for u in (u1, u2, u3)] for k in range(3)]
    V = [[v[k] for v in vs] for k in range(3)]
    return _from_components(U), _from_components(V)


# K[(k,l), n] = Σ_ij U_ki V_lj W[i,j,n]: columns vec(u_i v_iᵀ) (scaling) then
# vec(u_i v_jᵀ ± u_j v_iᵀ)/√2 for (i,j) = (0,1), (0,2), (1,2) (flip +, twist −)
_MODE_W = np.zeros((3, 3, 9))
for _i in range(3):
    _MODE_W[_i, _i, _i] = 1.0
for _n, (_i, _j) in enumerate(((0, 1), (0, 2), (1, 2))):
    _MODE_W[_i, _j, 3 + 2 * _n] = _MODE_W[_j, _i, 3 + 2 * _n] = 1.0 / np.sqrt(2.0)
    _MODE_W[_i, _j, 4 + 2 * _n], _MODE_W[_j, _i, 4 + 2 * _n] = 1.0 / np.sqrt(2.0), -1.0 / np.sqrt(2.0)


def _mode_basis(U, V):
    """Orthogonal (T,9,9) K whose columns are the invariant directions of isotropic moduli."""
    T = U.shape[0]
    W = jnp.asarray(_MODE_W, U.dtype)
    UW = _materialize(sum(U[:, :, i, None, None] * W[i] for i in range(3)))  # t k j n
    K = sum(UW[:, :, None, j, :] * V[:, None, :, j, None] for j in range(3))  # t k l n
    return K.reshape(T, 9, 9)


def _project_isotropic(A, F):
    """PSD projection of the tangent moduli A (T,9,9) of an isotropic law at F (T,3,3).

    For Ψ(Q₁FQ₂) = Ψ(F), Q_i ∈ SO(3), and F = UΣVᵀ (U, V orthogonal), the nine orthonormal
    matrices vec(u_i v_iᵀ) (the *scaling* subspace, where A acts as a 3×3 block) and
    vec(u_i v_jᵀ ± u_j v_iᵀ)/√2, i < j (the *flip* / *twist* modes, eigenvectors of A for
    every isotropic law) split A into one 3×3 block and six eigenvalues (Teran, Sifakis,
    Irving & Fedkiw 2005; Smith, de Goes & Kim 2019).  With K the (9,9) matrix of these
    directions, Â = KᵀAK, Â_s = Ŵ diag(ŵ) Ŵᵀ its scaling block (Jacobi) and λ_m = Â_mm:
        A⁺ = A − K D Kᵀ,   D = blockdiag(Ŵ diag(min(ŵ, 0)) Ŵᵀ, diag(min(λ_m, 0))),
    the same matrix as clamping the eigenvalues of the 9×9 A, and A⁺ = A exactly wherever
    A is already PSD."""
    U, V = _svd_frame(F)
    K = _materialize(_mode_basis(_materialize(U), _materialize(V)))
    AK = _materialize(_bmm(A, K))  # batched jnp.matmul with a transposed operand is ~8x slower on CPU
    # the 9 diagonal entries of KᵀAK and Â_01, Â_12, Â_02, as unrolled sums over p in two
    # passes (XLA's CPU reduce of f64 slices, or one pass per entry, is several times slower)
    dg = sum(K[:, p, :] * AK[:, p, :] for p in range(9))  # (T,9)
    i_n, i_m = np.array([0, 1, 0]), np.array([1, 2, 2])
    od = sum(K[:, p, i_n] * AK[:, p, i_m] for p in range(9))  # (T,3)
    q = _materialize(jnp.concatenate([dg, od], -1).T)  # (12,T): Â_nn, then Â_01, Â_12, Â_02
    d = [q[i] for i in range(12)]
    ws, Ws = _eigh3_lists([[d[0], d[9], d[11]], [d[9], d[1], d[10]], [d[11], d[10], d[2]]])
    neg = [jnp.minimum(w, 0.0) for w in ws]
    Ns = _materialize(_from_components([[sum(Ws[i][k] * neg[k] * Ws[j][k] for k in range(3)) for j in range(3)] for i in range(3)]))
    Dm = jnp.minimum(q[3:9].T, 0.0)
    KD = jnp.concatenate([_bmm(K[..., :, :3], Ns), K[..., :, 3:] * Dm[..., None, :]], -1)
    return A - _bmm(KD, _T(K))


def _project_linear(mu, lam, dtype, batch):
    """A⁺ of the small-strain law: A = 2μ P_dev + (2μ + 3λ) P_vol (+ 0 on skew dF), so
    A⁺ = max(2μ, 0) P_dev + max(2μ + 3λ, 0) P_vol."""
    mu = jnp.asarray(mu, dtype)[..., None, None]
    lam = jnp.asarray(lam, dtype)[..., None, None]
    A = jnp.maximum(2.0 * mu, 0.0) * jnp.asarray(_P_DEV, dtype) + jnp.maximum(2.0 * mu + 3.0 * lam, 0.0) * jnp.asarray(_P_VOL, dtype)
    return jnp.broadcast_to(A, batch + (9, 9))


def _project_eigh(A):
    """A⁺ = Q diag(max(w, 0)) Qᵀ of the symmetric part of A by batched ``jnp.linalg.eigh``."""
    w, Q = jnp.linalg.eigh(0.5 * (A + _T(A)))
    return (Q * jnp.maximum(w, 0.0)[..., None, :]) @ _T(Q)


PROJECTIONS = ("analytic", "eigh")


def projected_tangent_moduli(law: str, F, mu, lam, projection: str = "analytic"):
    """Positive semi-definite part A⁺ of :func:`tangent_moduli` (…,9,9) [Pa]: the negative
    eigenvalues of the symmetric 9×9 A clamped to zero (Teran et al. 2005 style projection in
    F-space, so every element Hessian V Gᵀ A⁺ G is PSD — what Newton needs where compressed or
    inverted elements make the tangent indefinite).

    ``projection="analytic"`` (default) uses the invariant subspaces of isotropic laws (see
    :func:`_project_isotropic`; closed form for ``linear``); ``"eigh"`` clamps the
    eigenvalues from a batched ``jnp.linalg.eigh`` (reference; ~70 ms at r2 on the 2-core
    CPU against a few ms).  Both give the same matrix to rounding (tested)."""
    if projection not in PROJECTIONS:
        raise ValueError(f"unknown projection {projection!r}; valid: {list(PROJECTIONS)}")
    batch = F.shape[:-2]
    mu = jnp.broadcast_to(jnp.asarray(mu, F.dtype), batch).reshape(-1)
    lam = jnp.broadcast_to(jnp.asarray(lam, F.dtype), batch).reshape(-1)
    F = F.reshape(-1, 3, 3)
    if law == "linear" and projection == "analytic":
        Ap = _project_linear(mu, lam, F.dtype, F.shape[:-2])
    else:
        A = tangent_moduli(law, F, mu, lam)
        Ap = _project_eigh(A) if projection == "eigh" else _project_isotropic(_materialize(A), F)
    return Ap.reshape(batch + (9, 9))


def _element_blocks(A, grad_n, vol):
    """(T,9,9) moduli → (T,12,12) element Hessians in two passes (the intermediate kept as a
    buffer: fusing it into the 144 outputs recomputes it, measured 6.2 vs 4.5 ms at r2):
        B[t,c,j,b,d] = Σ_k A[(c,j),(d,k)] ∇N_bk,    H[t,(a,c),(b,d)] = V Σ_j ∇N_aj B[t,c,j,b,d]."""
    A = A.reshape(A.shape[:-2] + (3, 3, 3, 3))  # t c j d k
    gn = grad_n.astype(A.dtype)
    Bm = _materialize(sum(A[:, :, :, None, :, k] * gn[:, None, None, :, None, k] for k in range(3)))  # t c j b d
    H = sum(gn[:, :, None, None, None, j] * Bm[:, None, :, j, :, :] for j in range(3))  # t a c b d
    return (H * vol.astype(A.dtype)[:, None, None, None, None]).reshape(A.shape[0], 12, 12)


def element_hessians(x, body: TetBody, params: FEMParams, project: bool = False, projection: str = "analytic"):
    """Element Hessians H_e = ∂²(V_e Ψ(F_e))/∂x_e² [N/m], shape (T,12,12).

    H_e = V_e Gᵀ A_e G with A_e = ∂P/∂F (:func:`tangent_moduli`, the derivative of
    :func:`first_piola`) and G[(c,j),(a,d)] = δ_cd ∇N_aj the map from the element's nodal
    positions to F; row/column 3a + c for local node a of ``body.tets[e]`` and component c.
    Summed over elements these give the Hessian of :func:`energy` (tests: ``jax.hessian``
    per element and ``jax.jvp(jax.grad(energy))`` products).

    ``project=True`` replaces A_e by its PSD part A_e⁺ (negative eigenvalues of the
    symmetric 9×9 clamped to zero, :func:`projected_tangent_moduli`), making every H_e PSD
    (it is then not the exact Hessian where elements are strongly compressed or inverted).
    ``projection`` selects how ("analytic" default, "eigh" reference).  The result has the
    dtype of x (μ, λ are cast to it); works under jit/vmap.
    """
    _check_x(x, body)
    F = deformation_gradient(x, body)
    mu = jnp.asarray(params.mu, F.dtype)
    lam = jnp.asarray(params.lam, F.dtype)
    if project:
        A = projected_tangent_moduli(body.law, F, mu, lam, projection)
    else:
        A = tangent_moduli(body.law, F, mu, lam)
    return _element_blocks(_materialize(A), body.grad_n, body.vol)


__all__ += ["tangent_moduli", "projected_tangent_moduli", "element_hessians", "PROJECTIONS"]
