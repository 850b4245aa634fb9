r"""Rotation of the polar decomposition F = R S of 3×3 matrices, in closed form with an exact JVP.

R is the rotation variant (the R ∈ SO(3) maximising tr(RᵀF)), so it stays a proper rotation
for inverted elements (det F ≤ 0), as the corotational law needs.  Kernels work on the
component-list layout (:mod:`tissuejax.math.small`); :func:`polar_rotation` takes (…,3,3)
arrays.  Derivatives: the ``custom_jvp`` of :func:`polar_rotation_l` gives
dR = R [w]×, (tr(S) I − S) w = axial(RᵀdF − dFᵀR), S = RᵀF, and differentiates itself again
for higher derivatives (the closed form and its fallback branch are never differentiated).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .cond import lazy_cond
from .eigh import sym_max_eigval
from .small import SYM_IJ, Array, CompList, cof_l, comp, det_l, keep_l, materialize, stack33, sym6

__all__ = [
    "polar_rotation",
    "polar_rotation_l",
    "polar_signed",
    "polar_closed_form",
    "polar_fix",
    "polar_dR",
    "unit_min_eigvec_l",
    "POLAR_TAU",
    "POLAR_GAP",
]


POLAR_TAU = 1e-6  # ‖cof F‖ ≤ τ s_max²: F has (numerically) rank ≤ 1, R = I (see polar_fix)


def polar_closed_form(f: CompList):
    """Orthogonal polar factor of nested-list F in closed form: (Q, U6, C6, c_min, inv, flat).

    With C = FᵀF, the largest stretch s₁ = √(max eig C) (:func:`sym_max_eigval`), the other
    two through s₂s₃ = |det F|/s₁ and s₂ + s₃ (no split needed), invariants i₁ = Σs,
    i₂ = Σ s_is_j, i₃ = s₁s₂s₃ = |det F|, the stretch U = √C = [−C² + (i₁² − i₂) C + i₁i₃ I] / ((s₁+s₂)(s₂+s₃)(s₁+s₃))
    (Cayley–Hamilton, Hoger & Carlson 1984) and the identity F ± κ cof F = Q (U + κ cof U),
    cof U = C − i₁U + i₂I, κ = 1/s₁ (scale balance), give Q = (F ± κ cof F)(U + κ cof U)⁻¹
    (sign of det F) without dividing by the smallest stretch; det Q = sign det F.  ``inv`` (det F < 0) and ``flat`` (s₂ ≤ τ s₁, rank ≤ 1) flag the elements that
    :func:`polar_fix` treats; U6, C6 are the entries (00, 11, 22, 01, 02, 12)."""
    dtype = f[0][0].dtype
    tiny = jnp.finfo(dtype).tiny
    C6 = [materialize(f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j]) for i, j in SYM_IJ]
    C = sym6(C6)
    J = det_l(f)
    cf = cof_l(f)
    l1 = sym_max_eigval(C6)
    # the other two stretches only through s₂s₃ = |J|/s₁ and s₂ + s₃ = √(l₂ + l₃ + 2s₂s₃),
    # l₂ + l₃ = (‖cof F‖² − J²/l₁)/l₁ (‖cof F‖² = Σ_{i<j} l_il_j): no cancellation, no split
    cof2 = sum(cf[i][j] * cf[i][j] for i in range(3) for j in range(3))
    flat = cof2 <= (POLAR_TAU * l1) ** 2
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
    for i, j in SYM_IJ:
        cc = C[i][0] * C[0][j] + C[i][1] * C[1][j] + C[i][2] * C[2][j]
        uij = al * C[i][j] - den * cc + (be if i == j else 0.0)
        U6.append(uij)
        M6.append(kap * C[i][j] + (1.0 - kap * i1) * uij + (kap * i2 if i == j else 0.0))
    M = sym6([materialize(m) for m in M6])
    cm = cof_l(M)
    dm = M[0][0] * cm[0][0] + M[0][1] * cm[0][1] + M[0][2] * cm[0][2]
    idm = 1.0 / jnp.where(flat, 1.0, dm)
    Minv = sym6([materialize(cm[i][j] * idm) for i, j in SYM_IJ])
    sg = jnp.where(J < 0, -kap, kap).astype(dtype)
    G = [[f[i][j] + sg * cf[i][j] for j in range(3)] for i in range(3)]
    Q = [[G[i][0] * Minv[0][j] + G[i][1] * Minv[1][j] + G[i][2] * Minv[2][j] for j in range(3)] for i in range(3)]
    return Q, U6, C6, s3 * s3, J < 0, flat


def unit_min_eigvec_l(C: CompList, c_min: Array) -> list[Array]:
    """Unit eigenvector (3 arrays) of symmetric nested-list C for its smallest eigenvalue c_min.

    A = C − c_min I: the longest column of adj(A) (the cross products of A's rows), refined by
    one inverse-iteration step v ← adj(A) v (an error δ in c_min tilts the column by δ/gap,
    the step squares that).  Where adj(A) ≈ 0 (rank A ≤ 1: a repeated smallest eigenvalue,
    whose eigenspace is ⊥ A's rows) v = (row k of A) × e_{k+1}, k the largest diagonal entry
    (A ⪰ 0, so that row is the longest and not parallel to e_{k+1}); A = 0 gives e_z."""
    tr = C[0][0] + C[1][1] + C[2][2]
    isc = 1.0 / jnp.maximum(tr, jnp.finfo(tr.dtype).tiny)  # work on A / tr C (scale free)
    A = [[(C[i][j] - (c_min if i == j else 0.0)) * isc for j in range(3)] for i in range(3)]
    adj = cof_l(A)  # symmetric: columns = rows × rows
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


def polar_fix(Q: CompList, C6, c_min: Array, inv: Array, flat: Array) -> CompList:
    """Rotation variant on inverted elements, R = Q (I − 2 v vᵀ) with v the stretch direction
    of the smallest stretch (:func:`unit_min_eigvec_l`; where s₂ = s₃ every unit v of that
    eigenspace gives a maximiser of tr(RᵀF)), and R = I where F has rank ≤ 1 (``flat``, F ≈ 0
    included: R is not defined there, any rotation keeps the energy finite)."""
    v = unit_min_eigvec_l(sym6(C6), c_min)
    Qv = [Q[i][0] * v[0] + Q[i][1] * v[1] + Q[i][2] * v[2] for i in range(3)]
    return [[jnp.where(flat, float(i == j), jnp.where(inv, Q[i][j] - 2.0 * Qv[i] * v[j], Q[i][j])) for j in range(3)] for i in range(3)]


POLAR_GAP = 1e-2  # the signed formula is used where (σ₂ + σ₃)/s₁ ≥ this (error ≲ 10 ε s₁/(σ₂ + σ₃))


def polar_signed(f: CompList) -> tuple[CompList, Array]:
    """Rotation variant R of nested-list F in closed form for both signs of det F: (R, ok).

    Signed stretches σ = (s₁, s₂, sign(J) s₃) make F = R U' with U' symmetric, U'² = C = FᵀF,
    det U' = J, R ∈ SO(3) the maximiser of tr(RᵀF) (no reflection step for inverted F).  From
    l₁ = s₁² (:func:`sym_max_eigval`), κ = 1/s₁, p = σ₂σ₃ = J κ, l₂ + l₃ = (‖cof F‖² − J²/l₁)/l₁
    and t = σ₂ + σ₃ = √(l₂ + l₃ + 2p): cof F = R cof U', so G = F + κ cof F = R M with
    M = U' + κ cof U', whose eigenvalues are (m₁, t, t), m₁ = s₁ + p κ.  Hence
    M⁻¹ = (1/t + 1/m₁) I − M/(t m₁), and with Hoger–Carlson U' (Cayley–Hamilton, invariants
    i₁ = s₁ + t, i₂ = s₁t + p, i₃ = J, D = (s₁ + σ₂)(s₁ + σ₃) = l₁ + s₁t + p),
    M = a C + b C² + c I with a = −κ(l₂ + l₃)/D, b = κ/D, c = κ(i₂ − i₁J/D), so

        R = G (x₀ I + x₁ C + x₂ C²),   x₁ = −a/(t m₁),  x₂ = −b/(t m₁),  x₀ = 1/t + 1/m₁ − c/(t m₁).

    Only s₁, t and m₁ ≥ t are divided by: the relative error is ~ε s₁/t, never ε/s₃, so it
    holds through J = 0.  ``ok`` = t ≥ :data:`POLAR_GAP` s₁ (t/s₁ is the gap that conditions
    the rotation variant; NaN for F = 0 reads as not ok); elsewhere :func:`polar_rotation_lists`
    falls back to :func:`polar_closed_form` + :func:`polar_fix`.  The per-element scalars, G
    and the six entries of W = M⁻¹ are kept as buffers (:func:`materialize`)."""
    # the signed form with these keeps: one r2 corotational gradient 1.26 → 0.93 ms on one core
    # against the unsigned closed form with its reflection branch
    M_ = materialize
    C6 = [M_(f[0][i] * f[0][j] + f[1][i] * f[1][j] + f[2][i] * f[2][j]) for i, j in SYM_IJ]
    C = sym6(C6)
    J = det_l(f)
    cf = cof_l(f)
    l1 = M_(sym_max_eigval(C6))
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
    for i, j in SYM_IJ:
        cc = C[i][0] * C[0][j] + C[i][1] * C[1][j] + C[i][2] * C[2][j]
        W6.append(M_(x1 * C[i][j] + x2 * cc + (x0 if i == j else 0.0)))
    W = sym6(W6)
    G = keep_l([[f[i][j] + kap * cf[i][j] for j in range(3)] for i in range(3)])
    R = [[G[i][0] * W[0][j] + G[i][1] * W[1][j] + G[i][2] * W[2][j] for j in range(3)] for i in range(3)]
    return R, t >= POLAR_GAP * s1


def polar_rotation_lists(f: CompList) -> CompList:
    """R for nested-list F: :func:`polar_signed`, and where it is not accurate (gap
    t/s₁ < :data:`POLAR_GAP`: F of rank ≤ 1, or inverted with s₂ ≈ s₃, where R is not unique)
    :func:`polar_closed_form` + :func:`polar_fix`, evaluated only when some element needs it
    (:func:`~tissuejax.math.cond.lazy_cond`: lazy under ``vmap`` too; the primal of a
    ``custom_jvp`` function, never differentiated through)."""
    R, ok = polar_signed(f)

    def fallback():
        Q, _, C6, c_min, inv, flat = polar_closed_form(f)
        Rf = polar_fix(Q, C6, c_min, inv, flat)
        return [[jnp.where(ok, R[i][j], Rf[i][j]) for j in range(3)] for i in range(3)]

    return lazy_cond(~jnp.all(ok), fallback, R)


def polar_dR(R: CompList, S6, df: CompList) -> CompList:
    """dR = R [w]×,  (tr(S) I − S) w = axial(RᵀdF − dFᵀR)  (nested lists; S = RᵀF symmetric).

    From RᵀF = S symmetric: the skew part of d(RᵀF) vanishes, and with dR = R W, W = [w]×,
    that reads W S + S W = A − Aᵀ (A = RᵀdF), i.e. [(tr S I − S) w]× = A − Aᵀ.  M = tr S I − S
    has eigenvalues s_i + s_j (signed); it is regularised by ε = 1e-12 (|tr S| + 1) for the
    (rare) singular case s₂ + s₃ = 0 of strongly inverted elements."""
    A = [[R[0][i] * df[0][j] + R[1][i] * df[1][j] + R[2][i] * df[2][j] for j in range(3)] for i in range(3)]
    a = [A[2][1] - A[1][2], A[0][2] - A[2][0], A[1][0] - A[0][1]]
    S = sym6(S6)
    t = S[0][0] + S[1][1] + S[2][2]
    eps = 1e-12 * (jnp.abs(t) + 1.0)
    M = [[(t + eps if i == j else 0.0) - S[i][j] for j in range(3)] for i in range(3)]
    cm = cof_l(M)
    idm = 1.0 / (M[0][0] * cm[0][0] + M[0][1] * cm[0][1] + M[0][2] * cm[0][2])
    w = [materialize((cm[i][0] * a[0] + cm[i][1] * a[1] + cm[i][2] * a[2]) * idm) for i in range(3)]
    # (R [w]×)_ij = Σ_k R_ik ε_kjl w_l... column-wise: dR[:,0] = R (0, w2, −w1), etc.
    return [[R[i][1] * w[2] - R[i][2] * w[1], R[i][2] * w[0] - R[i][0] * w[2], R[i][0] * w[1] - R[i][1] * w[0]] for i in range(3)]


@jax.custom_jvp
def _polar_flat(f9):
    """Polar rotation on a tuple of the 9 components of F (row-major); returns R's 9."""
    f = [list(f9[3 * i : 3 * i + 3]) for i in range(3)]
    R = polar_rotation_lists(f)
    return tuple(R[i][j] for i in range(3) for j in range(3))


@_polar_flat.defjvp
def _polar_flat_jvp(primals, tangents):
    # R through the custom_jvp function itself, so that higher derivatives (jax.hessian of
    # the energy) use this rule again instead of differentiating the closed form
    (f9,), (df9,) = primals, tangents
    f = [list(f9[3 * i : 3 * i + 3]) for i in range(3)]
    df = [list(df9[3 * i : 3 * i + 3]) for i in range(3)]
    R9 = _polar_flat(f9)
    R = keep_l([list(R9[3 * i : 3 * i + 3]) for i in range(3)])
    S6 = [materialize(R[0][i] * f[0][j] + R[1][i] * f[1][j] + R[2][i] * f[2][j]) for i, j in SYM_IJ]  # S = RᵀF
    dR = polar_dR(R, S6, df)
    return tuple(R[i][j] for i in range(3) for j in range(3)), tuple(dR[i][j] for i in range(3) for j in range(3))


def polar_rotation_l(f: CompList) -> CompList:
    """Polar rotation of nested-list F (differentiable: exact JVP through :func:`polar_dR`)."""
    R9 = _polar_flat(tuple(f[i][j] for i in range(3) for j in range(3)))
    return [list(R9[3 * i : 3 * i + 3]) for i in range(3)]


def polar_rotation(F: Array) -> Array:
    """Rotation R ∈ SO(3) of the polar decomposition F = R S (batched over leading axes) [-].

    For det F > 0 this is the usual orthogonal polar factor; for inverted elements
    (det F ≤ 0) it is the rotation maximising tr(RᵀF) (the "rotation variant" of the SVD,
    U diag(1,1,−1) Vᵀ with the smallest singular value flipped).  Computed in closed form, no
    iteration, no SVD: :func:`polar_signed` (signed stretches, both signs of det F), and only
    where its gap t/s₁ is below :data:`POLAR_GAP` the Hoger–Carlson form
    :func:`polar_closed_form` with the reflection of :func:`polar_fix`.  Its JVP is exact:
    dR = R [w]×, (tr(S) I − S) w = axial(RᵀdF − dFᵀR), S = RᵀF (:func:`polar_dR`).  Keeps the
    dtype of F.
    """
    F = jnp.asarray(F)
    shape = F.shape[:-2]
    Ff = F.reshape((-1, 3, 3))
    R = polar_rotation_l(comp(Ff))
    return stack33(R).reshape(shape + (3, 3))
