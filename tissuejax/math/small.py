r"""Small 3×3 kernels: determinant, cofactor, inverse, traces, the component-list layout, small batched
products and the constant 9×9 tables of the tangent moduli.

Two layouts of a batch of 3×3 matrices are used:

* **arrays** (…,3,3), batched over the leading axes (the reference energy, stresses, moduli);
* **component lists** ("structure of arrays"): a nested list ``f[i][j]`` of equally shaped
  arrays, shape (T,) in the energy path.  XLA's CPU backend vectorises such scalar code along
  T, whereas batched (T,3,3) products and minor-axis stacks run several times slower.  XLA
  fuses cheap producers into *every* consumer (it has no sibling multi-output fusion on CPU),
  so values read by many later expressions are kept as buffers with :func:`materialize`
  (measured at r2: dropping the keep of F slows the component-major gradient by ~40 %,
  dropping those of M or M⁻¹ in the polar rotation too).  ``*_l`` functions take and return
  this layout.

Index convention of the (9,9) tables: vec F has entry 3i + j for F_ij (row-major), so a
fourth-order tensor A_ijkl is stored as A[3i+j, 3k+l].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Array",
    "CompList",
    "det",
    "cof",
    "inverse",
    "inverse_transpose",
    "trace",
    "transpose",
    "eye_like",
    "comp",
    "stack33",
    "components",
    "from_components",
    "det_l",
    "cof_l",
    "sq_l",
    "sym6",
    "SYM_IJ",
    "materialize",
    "keep_l",
    "bmm",
    "outer9",
    "t4",
    "EYE",
    "EPS3",
    "I9",
    "IKJL",
    "ILJK",
    "IJKL",
    "P_SYM",
    "P_VOL",
    "P_DEV",
    "HJ_IDX",
    "HJ_SGN",
]


Array = jax.Array
CompList = list[list[jax.Array]]
"""A 3×3 field in the component-list layout: ``f[i][j]`` equally shaped arrays."""


# ----------------------------------------------------------------------------------------
# Array form (…,3,3)
def det(F: Array) -> Array:
    """det F of (…,3,3) by cofactor expansion along the first row:
    F₀₀(F₁₁F₂₂ − F₁₂F₂₁) − F₀₁(F₁₀F₂₂ − F₁₂F₂₀) + F₀₂(F₁₀F₂₁ − F₁₁F₂₀)."""
    return (
        F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
        - F[..., 0, 1] * (F[..., 1, 0] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 0])
        + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0])
    )


def cof(F: Array) -> Array:
    """Cofactor matrix, cof F = det(F) F⁻ᵀ (= ∂ det F / ∂F): with columns a, b, c of F its
    columns are b × c, c × a, a × b."""
    a, b, c = F[..., :, 0], F[..., :, 1], F[..., :, 2]
    return jnp.stack([jnp.cross(b, c), jnp.cross(c, a), jnp.cross(a, b)], axis=-1)


def inverse_transpose(A: Array) -> Array:
    """A⁻ᵀ = cof(A) / det(A) of (…,3,3) (for symmetric A this is A⁻¹).  No guard: det A = 0
    gives inf/NaN."""
    return cof(A) / det(A)[..., None, None]


def inverse(A: Array) -> Array:
    """A⁻¹ = cof(A)ᵀ / det(A) of (…,3,3) (adjugate over determinant).  No guard: det A = 0
    gives inf/NaN."""
    return transpose(inverse_transpose(A))


def trace(A: Array) -> Array:
    """tr A = A₀₀ + A₁₁ + A₂₂ of (…,3,3)."""
    return A[..., 0, 0] + A[..., 1, 1] + A[..., 2, 2]


def transpose(A: Array) -> Array:
    """Aᵀ of (…,n,m) (the last two axes swapped)."""
    return jnp.swapaxes(A, -1, -2)


def eye_like(a: Array) -> Array:
    """The 3×3 identity in ``a``'s dtype (a NumPy float64 constant would promote float32 bodies)."""
    return jnp.eye(3, dtype=a.dtype)


# ----------------------------------------------------------------------------------------
# Component lists
def comp(F: Array) -> CompList:
    """(…,3,3) → nested lists ``f[i][j] = F[..., i, j]`` of (…) arrays (strided views)."""
    return [[F[..., i, j] for j in range(3)] for i in range(3)]


def stack33(L: CompList) -> Array:
    """Nested lists of (…) arrays → (…,3,3) (inverse of :func:`comp`)."""
    return jnp.stack([jnp.stack(r, axis=-1) for r in L], axis=-2)


def components(M: Array) -> CompList:
    """(T,3,3) → nested lists of contiguous (T,) arrays (component-major: moves the 3×3 axes
    first, so per-element scalar code such as Jacobi then vectorises over elements)."""
    Mt = jnp.moveaxis(M, (-2, -1), (0, 1))
    return [[Mt[i, j] for j in range(3)] for i in range(3)]


def from_components(L: CompList) -> Array:
    """Nested lists of (T,) arrays → (T,3,3) (inverse of :func:`components`, one stack)."""
    return jnp.moveaxis(jnp.stack([jnp.stack(r) for r in L]), (0, 1), (-2, -1))


def det_l(A: CompList) -> Array:
    """det A of a nested-list 3×3 (the expansion of :func:`det`)."""
    return A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1]) - A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0]) + A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0])


def cof_l(A: CompList) -> CompList:
    """Cofactor matrix cof A = det(A) A⁻ᵀ of a nested-list 3×3:
    (cof A)_ij = A_{i+1,j+1} A_{i+2,j+2} − A_{i+1,j+2} A_{i+2,j+1} (indices mod 3)."""
    return [[A[(i + 1) % 3][(j + 1) % 3] * A[(i + 2) % 3][(j + 2) % 3] - A[(i + 1) % 3][(j + 2) % 3] * A[(i + 2) % 3][(j + 1) % 3] for j in range(3)] for i in range(3)]


def sq_l(A: CompList) -> Array:
    """‖A‖²_F = Σ_ij A_ij² of a nested-list 3×3 (row-major summation order)."""
    return sum(A[i][j] * A[i][j] for i in range(3) for j in range(3))


SYM_IJ = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
"""The (i, j) of the six independent entries of a symmetric 3×3, in the order of :func:`sym6`."""


def sym6(S6) -> CompList:
    """Six entries (s00, s11, s22, s01, s02, s12) → the symmetric nested-list 3×3."""
    s00, s11, s22, s01, s02, s12 = S6
    return [[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]]


def materialize(a: Array) -> Array:
    """Identity that makes XLA keep ``a`` as a buffer: ``a.at[0].set(a[0])``, a one-row
    scatter (not fusible, updates in place).  XLA's CPU fusion otherwise inlines a producer
    such as the (T,9,9) moduli into every element of a consumer that reads it many times
    (the 12×12 contraction), recomputing it ~10× (measured 40 ms instead of 6 ms at r2);
    ``lax.optimization_barrier`` is removed before fusion on CPU."""
    return a.at[0].set(a[0])


def keep_l(L: CompList) -> CompList:
    """:func:`materialize` every entry of a nested list."""
    return [[materialize(a) for a in r] for r in L]


# ----------------------------------------------------------------------------------------
# Small batched products
def bmm(A: Array, B: Array) -> Array:
    """Batched small matrix product (…,n,m)@(…,m,p), (AB)_ik = Σ_j A_ij B_jk, as a sum of
    broadcast products (fuses into one elementwise loop on CPU; batched 3×3 / 9×9
    ``dot_general``s run several times slower there)."""
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def outer9(a: Array, b: Array) -> Array:
    """(…,3,3) ⊗ (…,3,3) → (…,9,9): out[..., 3i+j, 3k+l] = a_ij b_kl."""
    s = a.shape[:-2]
    return a.reshape(s + (9, 1)) * b.reshape(s + (1, 9))


def t4(x: Array) -> Array:
    """(…,3,3,3,3) → (…,9,9) (A_ijkl → A[3i+j, 3k+l])."""
    return x.reshape(x.shape[:-4] + (9, 9))


# ----------------------------------------------------------------------------------------
# Constant tables (NumPy float64; cast with jnp.asarray(·, dtype) before use)
EYE = np.eye(3)
EPS3 = np.zeros((3, 3, 3))
"""Levi-Civita symbol ε_ijk."""
EPS3[0, 1, 2] = EPS3[1, 2, 0] = EPS3[2, 0, 1] = 1.0
EPS3[0, 2, 1] = EPS3[2, 1, 0] = EPS3[1, 0, 2] = -1.0
# ∂² det F/∂F_ia ∂F_jb = Σ_kc ε_ijk ε_abc F_kc, as a (9,9) table of (index into vec F, sign)
_HJ = np.einsum("ijk,abc->iajbkc", EPS3, EPS3).reshape(9, 9, 9)
HJ_IDX = np.argmax(np.abs(_HJ), axis=-1)
"""(9,9) index into vec F of the one non-zero term of ∂² det F/∂F_ia∂F_jb (see :data:`HJ_SGN`)."""
HJ_SGN = np.take_along_axis(_HJ, HJ_IDX[..., None], axis=-1)[..., 0]
"""(9,9) sign (0, ±1): ∂² det F/∂F² = HJ_SGN · (vec F)[HJ_IDX]."""
I9 = np.eye(9)
IKJL = np.einsum("ik,jl->ijkl", EYE, EYE).reshape(9, 9)  # δ_ik δ_jl  (identity on vec F)
ILJK = np.einsum("il,jk->ijkl", EYE, EYE).reshape(9, 9)  # δ_il δ_jk  (transpose map)
IJKL = np.einsum("ij,kl->ijkl", EYE, EYE).reshape(9, 9)  # δ_ij δ_kl  (trace ⊗ trace)
P_SYM = 0.5 * (IKJL + ILJK)  # projector on symmetric dF
P_VOL = IJKL / 3.0  # volumetric projector
P_DEV = P_SYM - P_VOL  # deviatoric symmetric projector
