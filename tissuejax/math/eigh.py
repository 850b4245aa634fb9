r"""Spectral kernels for symmetric 3×3 matrices: the largest eigenvalue in closed form (no
trigonometric functions), branch-free cyclic Jacobi (component lists or (T,3,3) arrays) and
the SVD frame of F built on it.

All are per-element scalar code on component lists (see :mod:`tissuejax.math.small`), so they
vectorise over elements on XLA's CPU backend and never call LAPACK (whose batched ``syevd``
blocks XLA's intra-op pool: see :func:`eigh3`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .small import Array, CompList, components, from_components

__all__ = ["BETA", "sym_max_eigval", "jacobi_rotate", "eigh3_lists", "eigh3", "svd_frame", "SWEEP_LOOP"]


# β(u) = 2 cos(⅔ arccos s), s = (u + 1)/2 ∈ [0, 1]: least-squares Chebyshev fit of degree 18
# written in the monomial basis of u (max error 1.6e-15 on [0, 1], checked in
# tests/test_fem.py::test_polar_eigen_polynomial).  It replaces arccos and two cosines of the
# trigonometric eigenvalue formula, which XLA evaluates with scalar (non-vectorised) code.
def _beta_coefficients() -> np.ndarray:
    from numpy.polynomial import chebyshev as C

    s = 0.5 + 0.5 * np.cos(np.linspace(0.0, np.pi, 4001))
    return C.cheb2poly(C.chebfit(2.0 * s - 1.0, 2.0 * np.cos(2.0 / 3.0 * np.arccos(s)), 18))


BETA = _beta_coefficients()
"""Monomial coefficients (in u = 2s − 1, lowest first) of β(s) = 2 cos(⅔ arccos s) on [0, 1]."""


def sym_max_eigval(C6) -> Array:
    """Largest eigenvalue of symmetric 3×3 matrices given by their entries
    (c00, c11, c22, c01, c02, c12).

    Trigonometric form: q = tr C / 3, p² = ‖C − qI‖²_F / 6, r = det((C − qI)/p)/2 ∈ [−1, 1];
    the eigenvalues are q + p β with β the roots of β³ − 3β = 2r, the largest
    β₁ = 2 cos(arccos(r)/3) = 2 cos(⅔ arccos s), s = √((1 + r)/2), a polynomial in s
    (:data:`BETA`, |error| ≤ 1.6e-15), so l₁ = q + p β₁ is accurate to a few ε relative."""
    c00, c11, c22, c01, c02, c12 = C6
    tiny = jnp.finfo(c00.dtype).tiny
    q = (c00 + c11 + c22) * (1.0 / 3.0)
    a, b, c = c00 - q, c11 - q, c22 - q
    p2 = (a * a + b * b + c * c + 2.0 * (c01 * c01 + c02 * c02 + c12 * c12)) * (1.0 / 6.0)
    p = jnp.sqrt(p2)
    detB = a * (b * c - c12 * c12) - c01 * (c01 * c - c12 * c02) + c02 * (c01 * c12 - b * c02)
    r = jnp.clip(0.5 * detB / jnp.maximum(p2 * p, tiny), -1.0, 1.0)
    u = 2.0 * jnp.sqrt(0.5 + 0.5 * r) - 1.0
    beta = jnp.full_like(u, BETA[-1])
    for coef in BETA[-2::-1].tolist():  # Python floats: NumPy scalars would promote float32
        beta = beta * u + coef
    return q + p * beta


def jacobi_rotate(A: CompList, V: CompList, p: int, q: int) -> None:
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


SWEEP_LOOP = True  # a rolled lax.fori_loop over sweeps: same speed, ~3x faster compilation


def eigh3_lists(A: CompList, sweeps: int = 4) -> tuple[list[Array], CompList]:
    """Cyclic Jacobi on a symmetric 3×3 matrix given as nested lists of arrays: ``sweeps``
    sweeps of the rotations (0,1), (0,2), (1,2) (:func:`jacobi_rotate`); returns
    (eigenvalues [w0, w1, w2] unsorted, V as nested lists, columns = eigenvectors, A ≈ V diag(w) Vᵀ)."""
    one, zero = jnp.ones_like(A[0][0]), jnp.zeros_like(A[0][0])
    V = [[one if i == j else zero for j in range(3)] for i in range(3)]

    def sweep(_, carry):
        a, v = carry
        M = [[a[0], a[3], a[4]], [a[3], a[1], a[5]], [a[4], a[5], a[2]]]
        W = [list(r) for r in (v[0:3], v[3:6], v[6:9])]
        for p, q in ((0, 1), (0, 2), (1, 2)):
            jacobi_rotate(M, W, p, q)
        return (M[0][0], M[1][1], M[2][2], M[0][1], M[0][2], M[1][2]), tuple(W[0] + W[1] + W[2])

    carry = ((A[0][0], A[1][1], A[2][2], A[0][1], A[0][2], A[1][2]), tuple(V[0] + V[1] + V[2]))
    if SWEEP_LOOP:
        a, v = jax.lax.fori_loop(0, sweeps, sweep, carry)
    else:
        for k in range(sweeps):
            carry = sweep(k, carry)
        a, v = carry
    return [a[0], a[1], a[2]], [list(v[0:3]), list(v[3:6]), list(v[6:9])]


def eigh3(M: Array, sweeps: int = 4) -> tuple[Array, Array]:
    """Eigen-decomposition of symmetric 3×3 matrices (T,3,3) by cyclic Jacobi with a fixed
    number of sweeps (branch-free, batched; 4 sweeps reach rounding level in float64 and
    float32 on random, clustered and repeated spectra — quadratic convergence).  Returns
    (w (T,3) unsorted, V (T,3,3) orthogonal with M ≈ V diag(w) Vᵀ).

    Used instead of LAPACK's batched ``syevd`` (``jnp.linalg.eigh``), which splits its batch
    over XLA's intra-op pool and blocks a pool thread until the pieces are done (two such
    computations at once on a 2-core machine deadlocked; see :mod:`tissuejax.tools`)."""
    w, V = eigh3_lists(components(M), sweeps)
    return jnp.stack(w, -1), from_components(V)


def svd_frame(F: Array) -> tuple[Array, Array]:
    """Orthogonal U, V (T,3,3) (not necessarily rotations) with UᵀFV diagonal (to rounding).

    V: Jacobi eigenvectors of C = FᵀF sorted by decreasing eigenvalue; b_i = F v_i;
    u₁ = b₁/‖b₁‖, u₂ = Gram–Schmidt of b₂ against u₁ (any unit vector ⊥ u₁ when b₂ ≈ 0, flat
    elements), u₃ = u₁ × u₂.  Backward stable: UᵀFV = Σ + O(ε‖F‖)."""
    f = components(F)
    C = [[sum(f[k][i] * f[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    cs, Vl = eigh3_lists(C)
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
    return from_components(U), from_components(V)
