r"""Positive semi-definite projection of tangent moduli A = ∂²Ψ/∂F² (…,9,9) [Pa].

A⁺ is A with the negative eigenvalues of the symmetric 9×9 clamped to zero (Teran et al. 2005
style projection in F-space), so every element Hessian V Gᵀ A⁺ G is PSD, which Newton needs where
compressed or inverted elements make the tangent indefinite.

* :func:`project_isotropic` — the generic analytic projection for laws with
  Ψ(Q₁FQ₂) = Ψ(F) (rotations Q₁, Q₂), through the invariant subspaces of the moduli;
* :func:`project_eigh` — the reference: clamping the eigenvalues of a batched ``jnp.linalg.eigh``
  (an order of magnitude slower on CPU);
* a law's own closed form (``MaterialLaw.projected_tangent``, e.g. the linear law).

Both generic forms give the same matrix to rounding (tests/test_sparse.py).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..math.eigh import eigh3_lists, svd_frame
from ..math.small import Array, bmm, from_components, materialize, transpose
from .registry import MaterialLaw

__all__ = ["PROJECTIONS", "mode_basis", "project_isotropic", "project_eigh", "projected_tangent_moduli"]

PROJECTIONS = ("analytic", "eigh")

# K[(k,l), n] = Σ_ij U_ki V_lj W[i,j,n]: columns vec(u_i v_iᵀ) (scaling) then
# vec(u_i v_jᵀ ± u_j v_iᵀ)/√2 for (i,j) = (0,1), (0,2), (1,2) (flip +, twist −)
_MODE_W = np.zeros((3, 3, 9))
for _i in range(3):
    _MODE_W[_i, _i, _i] = 1.0
for _n, (_i, _j) in enumerate(((0, 1), (0, 2), (1, 2))):
    _MODE_W[_i, _j, 3 + 2 * _n] = _MODE_W[_j, _i, 3 + 2 * _n] = 1.0 / np.sqrt(2.0)
    _MODE_W[_i, _j, 4 + 2 * _n], _MODE_W[_j, _i, 4 + 2 * _n] = 1.0 / np.sqrt(2.0), -1.0 / np.sqrt(2.0)


def mode_basis(U: Array, V: Array) -> Array:
    """Orthogonal (T,9,9) K whose columns are the invariant directions of isotropic moduli:
    vec(u_i v_iᵀ), then vec(u_i v_jᵀ ± u_j v_iᵀ)/√2 for (i, j) = (0,1), (0,2), (1,2)."""
    T = U.shape[0]
    W = jnp.asarray(_MODE_W, U.dtype)
    UW = materialize(sum(U[:, :, i, None, None] * W[i] for i in range(3)))  # t k j n
    K = sum(UW[:, :, None, j, :] * V[:, None, :, j, None] for j in range(3))  # t k l n
    return K.reshape(T, 9, 9)


def project_isotropic(A: Array, F: Array) -> Array:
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
    U, V = svd_frame(F)
    K = materialize(mode_basis(materialize(U), materialize(V)))
    AK = materialize(bmm(A, K))  # batched jnp.matmul with a transposed operand is ~8x slower on CPU
    # the 9 diagonal entries of KᵀAK and Â_01, Â_12, Â_02, as unrolled sums over p in two
    # passes (XLA's CPU reduce of f64 slices, or one pass per entry, is several times slower)
    dg = sum(K[:, p, :] * AK[:, p, :] for p in range(9))  # (T,9)
    i_n, i_m = np.array([0, 1, 0]), np.array([1, 2, 2])
    od = sum(K[:, p, i_n] * AK[:, p, i_m] for p in range(9))  # (T,3)
    q = materialize(jnp.concatenate([dg, od], -1).T)  # (12,T): Â_nn, then Â_01, Â_12, Â_02
    d = [q[i] for i in range(12)]
    ws, Ws = eigh3_lists([[d[0], d[9], d[11]], [d[9], d[1], d[10]], [d[11], d[10], d[2]]])
    neg = [jnp.minimum(w, 0.0) for w in ws]
    Ns = materialize(from_components([[sum(Ws[i][k] * neg[k] * Ws[j][k] for k in range(3)) for j in range(3)] for i in range(3)]))
    Dm = jnp.minimum(q[3:9].T, 0.0)
    KD = jnp.concatenate([bmm(K[..., :, :3], Ns), K[..., :, 3:] * Dm[..., None, :]], -1)
    return A - bmm(KD, transpose(K))


def project_eigh(A: Array) -> Array:
    """A⁺ = Q diag(max(w, 0)) Qᵀ of the symmetric part of A by batched ``jnp.linalg.eigh``."""
    w, Q = jnp.linalg.eigh(0.5 * (A + transpose(A)))
    return (Q * jnp.maximum(w, 0.0)[..., None, :]) @ transpose(Q)


def projected_tangent_moduli(law: MaterialLaw, F: Array, mu: jax.typing.ArrayLike, lam: jax.typing.ArrayLike, projection: str = "analytic") -> Array:
    """A⁺ (…,9,9) [Pa] of ``law`` at F (…,3,3) with Lamé parameters μ, λ [Pa] broadcastable to (…).

    ``projection="analytic"``: the law's closed form if it has one, else :func:`project_isotropic`
    (or :func:`project_eigh` for a law that is not ``isotropic``); ``"eigh"``: :func:`project_eigh`.
    Raises ``ValueError`` for another ``projection``."""
    if projection not in PROJECTIONS:
        raise ValueError(f"unknown projection {projection!r}; valid: {list(PROJECTIONS)}")
    batch = F.shape[:-2]
    mu = jnp.broadcast_to(jnp.asarray(mu, F.dtype), batch).reshape(-1)
    lam = jnp.broadcast_to(jnp.asarray(lam, F.dtype), batch).reshape(-1)
    F = F.reshape(-1, 3, 3)
    if projection == "analytic" and law.projected_tangent is not None:
        Ap = law.projected_tangent(F, mu, lam)
    else:
        A = law.tangent_moduli(F, mu, lam)
        Ap = project_isotropic(materialize(A), F) if projection == "analytic" and law.isotropic else project_eigh(A)
    return Ap.reshape(batch + (9, 9))
