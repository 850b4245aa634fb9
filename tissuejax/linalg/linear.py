r"""Inner linear solvers for Newton and implicit steps: A u = b with A symmetric (the tangent
stiffness, plus M/h² in dynamics), on vectors shaped like the positions (N,3).

* :func:`cg` — preconditioned conjugate gradients (Hestenes–Stiefel) in ``lax.while_loop``:
  r = b − A u; z = P⁻¹ r; p = z; repeat α = rᵀz / pᵀAp, u += α p, r −= α A p, z = P⁻¹ r,
  β = r⁺ᵀz⁺ / rᵀz, p = z + β p; stop when ‖r‖ ≤ max(rtol ‖b‖, atol) or after ``maxiter``.
  **Indefinite operators do not break it**: on negative or zero curvature pᵀAp ≤ 0 it stops and
  returns the iterate so far (Steihaug truncation), or, on the very first iteration, the
  preconditioned steepest-descent direction P⁻¹b scaled by rᵀz/|pᵀAp| — both are descent
  directions for the Newton line search.  The info says it happened.
* preconditioners built from the assembled 3×3 blocks: ``"jacobi"`` (diagonal), ``"block_jacobi"``
  (inverse node blocks, seed-style 3×3 block-Jacobi), ``"none"``.
* :func:`sor` — the seed's SOR, as **multicolour block SOR**: nodes are coloured so that no two
  nodes of one colour share a block; within a colour all block updates
  u_i ← (1 − ω) u_i + ω A_ii⁻¹ (b_i − Σ_{j≠i} A_ij u_j) are independent (Gauss–Seidel order is
  colour by colour), so each sweep costs one sparse product and vectorises.  Converges for SPD A
  and 0 < ω < 2.
* ``"lu"`` preconditioner — a host-side factorisation kept by handle (:func:`lu_factor`,
  :func:`lu_preconditioner`) and refreshed only when CG needs too many iterations, so one
  factorisation preconditions many Newton iterations and time steps.  **Corotated** (stiffness
  warping): the factor of K(x_f), built at positions x_f, is applied at positions x as
  P⁻¹ = R (LU)⁻¹ Rᵀ with R = blockdiag(R_i) the node rotations of :func:`node_rotations`
  (polar factor of the one-ring shape-matching matrix A_i = Σ_j (x_j − x_i)(x_f,j − x_f,i)ᵀ).
  An isotropic elastic body rigidly rotated by Q has K(Q x) = Q K(x) Qᵀ, so the warped factor
  follows bending and swinging that would otherwise make the lagged factor useless.  Measured on
  the r2 beam (factor at rest, tangent of the sagged beam, random right-hand side, CG to a relative
  residual of 0.1 / 1e-3): 29 / 112 iterations plain, 3 / 7 corotated.
* :func:`direct` — a sparse direct solve on the host via ``jax.pure_callback``: exact and robust
  for small and medium systems; it works under ``jit``
  and ``vmap`` (one factorisation per distinct matrix, all right-hand sides of a batch solved
  with it, e.g. the tangents of ``jax.jacfwd``) but runs on the CPU host even when JAX runs on a GPU.

Host factors (both ``direct`` and ``"lu"``): a **banded Cholesky** (LAPACK ``pbtrf``/``pbtrs``
through SciPy) after a node-wise reverse Cuthill–McKee ordering when the matrix is positive
definite and its band is narrow enough (n b² ≤ :data:`BAND_MAX_FLOPS` and n (b + 1) ≤
:data:`BAND_MAX_ENTRIES`: long or thin bodies such as beams and slabs, and the r4 beam); otherwise **SuperLU** (minimum-degree ordering on AᵀA + A, symmetric mode,
no pivoting), which also takes indefinite matrices.  On the r2 beam (9,963 DOFs, half-band
248, float32): factor 0.03 s against 0.19–0.24 s, one solve 0.8–1.1 ms against 5–6 ms.

All take the matrix as (pattern, values) from :mod:`.sparse`; :func:`cg` takes any linear
``matvec`` (assembled or matrix-free).  Gradients through solves are not taken through these
iterations: the static and implicit solvers differentiate the equilibrium implicitly.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..math import lazy_cond  # re-exported: solvers import it from here
from ..math import polar_rotation
from . import sparse

__all__ = ["CGInfo", "cg", "make_preconditioner", "SORPlan", "sor_plan", "sor", "direct", "PRECONDITIONERS", "lu_factor", "lu_reference", "lu_preconditioner", "node_rotations"]

PRECONDITIONERS = ("none", "jacobi", "block_jacobi", "amg", "lu")


class CGInfo(NamedTuple):
    """iterations; relative residual ‖r‖/‖b‖ at exit; negative_curvature (bool) — exited on pᵀAp ≤ 0."""

    iterations: jax.Array
    residual: jax.Array
    negative_curvature: jax.Array


def _dot(a, b):
    """Σ a⊙b as a flat dot product: XLA's CPU backend runs ``jnp.sum(a * b)`` of a (N, 3) pair
    as a fused reduce ~4× slower than ``dot`` (405 nodes: 4.0 against 0.9 µs)."""
    return jnp.dot(a.reshape(-1), b.reshape(-1))


def cg(matvec: Callable, b, x0=None, precond: Callable | None = None, *, rtol=1e-6, atol=0.0, maxiter: int = 200):
    """Solve A u = b by preconditioned CG (module docstring).  Returns (u, :class:`CGInfo`).

    ``matvec(v) -> A v`` and ``precond(r) -> P⁻¹ r`` act on arrays shaped like ``b``;
    ``x0`` warm-starts (default 0).  Jittable; ``maxiter`` is static."""
    precond = precond or (lambda r: r)
    u0 = jnp.zeros_like(b) if x0 is None else x0
    r0 = b - matvec(u0) if x0 is not None else b
    z0 = precond(r0)
    bnorm = jnp.sqrt(_dot(b, b))
    tiny = jnp.finfo(b.dtype).tiny
    stop = jnp.maximum(rtol * bnorm, atol)

    def cond(s):
        u, r, z, p, rz, k, neg = s
        return (k < maxiter) & (jnp.sqrt(_dot(r, r)) > stop) & ~neg

    def body(s):
        u, r, z, p, rz, k, neg = s
        Ap = matvec(p)
        pAp = _dot(p, Ap)
        bad = ~(pAp > 0)
        alpha = rz / jnp.where(bad, 1.0, pAp)
        # negative curvature: keep u (k > 0), or take the scaled preconditioned residual (k == 0)
        alpha_first = rz / jnp.maximum(jnp.abs(pAp), tiny + 1e-30 * rz)
        u_new = jnp.where(bad, jnp.where(k == 0, u + alpha_first * p, u), u + alpha * p)
        r_new = jnp.where(bad, r, r - alpha * Ap)
        # the loop is about to exit: skip the last preconditioner application (one host
        # triangular solve per inner solve with the LU preconditioner)
        last = (k + 1 >= maxiter) | ~(jnp.sqrt(_dot(r_new, r_new)) > stop) | bad
        z_new = lazy_cond(~last, lambda: precond(r_new), jnp.zeros_like(r_new), batched="select")
        rz_new = _dot(r_new, z_new)
        beta = rz_new / jnp.where(rz == 0, 1.0, rz)
        p_new = z_new + beta * p
        return u_new, r_new, z_new, p_new, rz_new, k + 1, bad

    init = (u0, r0, z0, z0, _dot(r0, z0), jnp.asarray(0, jnp.int32), jnp.asarray(False))
    u, r, _, _, _, k, neg = jax.lax.while_loop(cond, body, init)
    res = jnp.sqrt(_dot(r, r)) / jnp.where(bnorm > 0, bnorm, 1.0)
    return u, CGInfo(k, res, neg)


def _det3_cofactors(D):
    """det D and the cofactor matrix C (C[i][j] = (−1)^{i+j} minor_ij) of (…,3,3) blocks, in
    closed form (elementwise: no LAPACK call, see :func:`_safe_inv3`)."""
    a = [[D[..., i, j] for j in range(3)] for i in range(3)]
    C = [[a[(i + 1) % 3][(j + 1) % 3] * a[(i + 2) % 3][(j + 2) % 3] - a[(i + 1) % 3][(j + 2) % 3] * a[(i + 2) % 3][(j + 1) % 3] for j in range(3)] for i in range(3)]
    det = a[0][0] * C[0][0] + a[0][1] * C[0][1] + a[0][2] * C[0][2]
    return det, C


def _safe_inv3(D):
    """Batched inverse of 3×3 blocks, D⁻¹ = Cᵀ / det D (cofactors C); singular blocks (zero
    stiffness, e.g. an isolated node) fall back to a scaled identity so the preconditioner
    stays finite.

    Closed form rather than ``jnp.linalg.inv``/``det``: those call LAPACK's batched getrf,
    which splits its batch over XLA's intra-op thread pool and blocks a pool thread until the
    pieces finish — two such solves running at once on a 2-core machine (sweep chunks on two
    threads, :func:`tissuejax.batch.run_sweep`) each held one pool thread and waited for the
    other, a deadlock.  The cofactor inverse is backward stable enough for a preconditioner
    (relative error ~ κ(D)·ε per block)."""
    tiny = jnp.finfo(D.dtype).tiny
    scale = jnp.maximum(jnp.abs(jnp.trace(D, axis1=-2, axis2=-1)) / 3.0, tiny)
    Dn = D / scale[..., None, None]  # unit scale: det and cofactors neither over- nor underflow
    det, _ = _det3_cofactors(Dn)
    ok = jnp.abs(det) > 1e-12
    Dn = jnp.where(ok[..., None, None], Dn, jnp.eye(3, dtype=D.dtype))
    det, C = _det3_cofactors(Dn)
    inv = jnp.stack([jnp.stack([C[j][i] for j in range(3)], -1) for i in range(3)], -2) / (det * scale)[..., None, None]
    # singular block: (scale·I)⁻¹ with the scale floored at √tiny, so the fallback stays far from overflow
    fallback = jnp.eye(3, dtype=D.dtype) / jnp.maximum(scale, jnp.sqrt(tiny))[..., None, None]
    return jnp.where(ok[..., None, None], inv, fallback)


def make_preconditioner(kind: str, pattern, values, amg=None, *, components: bool = False) -> Callable:
    """P⁻¹ as a function (N,3) → (N,3) from assembled ``values`` on ``pattern``:
    ``"none"``, ``"jacobi"``, ``"block_jacobi"`` or ``"amg"`` (needs an AMG hierarchy ``amg``).
    ``components``: the function acts on component-major (3,N) vectors instead (the layout of
    :meth:`tissuejax.linalg.sparse.Operator.components`)."""
    if kind == "none":
        return lambda r: r
    if kind == "lu":
        raise ValueError("preconditioner 'lu' is managed by the Newton solver (lu_factor / lu_preconditioner)")
    if kind == "amg":
        if amg is None:
            raise ValueError("preconditioner 'amg' needs an AMG hierarchy (built by the static/implicit driver)")
        from . import amg as amg_mod

        if components:
            return lambda r: amg_mod.vcycle(amg, r)
        return lambda r: amg_mod.vcycle(amg, r.reshape(-1)).reshape(r.shape)
    D = sparse.diagonal_blocks(pattern, values)
    if kind == "jacobi":
        d = jnp.diagonal(D, axis1=-2, axis2=-1)
        dinv = jnp.where(d > 0, 1.0 / jnp.where(d > 0, d, 1.0), 1.0)
        if components:
            dinv = dinv.T
        return lambda r: dinv * r
    if kind == "block_jacobi":
        Dinv = _safe_inv3(D)
        if components:  # z[c] = Σ_d Dinv[c, d] ⊙ r[d], (3, 3, N) ⊙ (3, N)
            DinvT = jnp.transpose(Dinv, (1, 2, 0))
            return lambda r: DinvT[:, 0] * r[0] + DinvT[:, 1] * r[1] + DinvT[:, 2] * r[2]
        return lambda r: jnp.einsum("nij,nj->ni", Dinv, r)
    raise ValueError(f"unknown preconditioner {kind!r}; valid: {list(PRECONDITIONERS)}")


# ------------------------------------------------------------------------------------------
# multicolour block SOR
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class SORPlan:
    """Per colour c: ``nodes[c]`` (n_c,) the nodes of that colour, and its off-diagonal blocks as
    ``local_row[c]`` (index into nodes[c]), ``col[c]`` (global node) and ``slot[c]`` (block slot)."""

    nodes: tuple
    local_row: tuple
    col: tuple
    slot: tuple


def sor_plan(pattern) -> SORPlan:
    """Host-side colouring and per-colour block lists for :func:`sor` (build once per pattern)."""
    colour = np.asarray(sparse.node_coloring(pattern))
    row = np.asarray(pattern.row)
    col = np.asarray(pattern.col)
    off = row != col
    nodes, lrow, cols, slots = [], [], [], []
    for c in range(int(colour.max()) + 1):
        nc = np.nonzero(colour == c)[0]
        pos = np.full(colour.size, -1)
        pos[nc] = np.arange(nc.size)
        sel = np.nonzero(off & (colour[row] == c))[0]
        nodes.append(jnp.asarray(nc, jnp.int32))
        lrow.append(jnp.asarray(pos[row[sel]], jnp.int32))
        cols.append(jnp.asarray(col[sel], jnp.int32))
        slots.append(jnp.asarray(sel, jnp.int32))
    return SORPlan(tuple(nodes), tuple(lrow), tuple(cols), tuple(slots))


def sor(pattern, values, plan: SORPlan, b, x0=None, *, omega=1.5, rtol=1e-4, max_sweeps: int = 50, check_every: int = 5):
    """Multicolour block SOR sweeps for A u = b (module docstring), from ``x0`` (default 0),
    until ‖b − A u‖ ≤ rtol ‖b‖ (checked every ``check_every`` sweeps) or ``max_sweeps``.
    Returns (u, :class:`CGInfo`) with iterations = sweeps."""
    Dinv = _safe_inv3(sparse.diagonal_blocks(pattern, values))
    u0 = jnp.zeros_like(b) if x0 is None else x0
    bnorm = jnp.sqrt(_dot(b, b))

    def sweep(u):
        for nodes, lr, col, slot in zip(plan.nodes, plan.local_row, plan.col, plan.slot):
            s = jax.ops.segment_sum(jnp.einsum("kij,kj->ki", values[slot], u[col]), lr, num_segments=nodes.shape[0])
            new = jnp.einsum("nij,nj->ni", Dinv[nodes], b[nodes] - s)
            u = u.at[nodes].set((1.0 - omega) * u[nodes] + omega * new)
        return u

    def resid(u):
        r = b - sparse.matvec(pattern, values, u)
        return jnp.sqrt(_dot(r, r)) / jnp.where(bnorm > 0, bnorm, 1.0)

    def cond(s):
        u, k, res = s
        return (k < max_sweeps) & (res > rtol)

    def body(s):
        u, k, _ = s
        u = jax.lax.fori_loop(0, check_every, lambda i, v: sweep(v), u)
        return u, k + check_every, resid(u)

    u, k, res = jax.lax.while_loop(cond, body, (u0, jnp.asarray(0, jnp.int32), resid(u0)))
    return u, CGInfo(k, res, jnp.asarray(False))


# ------------------------------------------------------------------------------------------
# direct sparse solve on the host
# A banded Cholesky factor beats SuperLU when reverse Cuthill–McKee leaves a narrow band, as on
# long or thin bodies (beams, slabs).  Measured on the beams, float32: r2 (9,963 DOFs,
# half-band 248) factor 0.03 s against SuperLU's 0.19–0.24 s, one solve 0.8–1.1 ms against
# 5–6 ms; r4 (70,224 DOFs) factor 3.2 s against ~45 s, one solve 37 ms.  The band's cost grows
# as n b² (factor, LAPACK pbtrf: blocked, ~25 GFlop/s here) and n b (storage and solve), so
# bands wider than these caps (bulky 3-D meshes) keep SuperLU.
BAND_MAX_FLOPS = 1.0e11  # banded Cholesky when n b² ≤ this (a factor of ≲ 4 s on one core) …
BAND_MAX_ENTRIES = 1.5e8  # … and n (b + 1) ≤ this (0.6 GB as a float32 band, 1.2 GB as float64)


class _BandedCholesky:
    """P A Pᵀ = L Lᵀ in LAPACK lower band storage (``scipy.linalg.cholesky_banded``), P the
    node-wise reverse Cuthill–McKee permutation.  ``solve(b)`` takes b (n,) or (n, k)."""

    def __init__(self, perm: np.ndarray, cb: np.ndarray):
        self.perm = perm
        self.cb = cb

    def solve(self, b):
        import scipy.linalg as sla

        b = np.asarray(b)
        y = sla.cho_solve_banded((self.cb, True), b[self.perm].astype(self.cb.dtype), check_finite=False)
        out = np.empty_like(y)
        out[self.perm] = y
        return out


def _banded_cholesky(row, col, r, c, v, n_nodes: int, dtype):
    """Banded Cholesky of the symmetric matrix with scalar entries (r, c, v) (duplicates summed),
    or None when the band is too wide (:data:`BAND_MAX_FLOPS`, :data:`BAND_MAX_ENTRIES`) or the matrix is not positive
    definite in ``dtype`` (the caller then uses SuperLU)."""
    import scipy.linalg as sla
    import scipy.sparse as sps
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    n = 3 * n_nodes
    G = sps.csr_matrix((np.ones(row.size, np.int8), (row, col)), shape=(n_nodes, n_nodes))
    perm_nodes = reverse_cuthill_mckee(G, symmetric_mode=True)
    inv_nodes = np.empty(n_nodes, np.int64)
    inv_nodes[perm_nodes] = np.arange(n_nodes)
    b_nodes = int(np.max(np.abs(inv_nodes[row] - inv_nodes[col]), initial=0))
    bw = 3 * b_nodes + 2
    if float(n) * bw * bw > BAND_MAX_FLOPS or float(n) * (bw + 1) > BAND_MAX_ENTRIES:
        return None
    inv = (inv_nodes[:, None] * 3 + np.arange(3)).reshape(-1)
    pr, pc = inv[r], inv[c]
    low = pr >= pc
    ab = np.bincount((pr[low] - pc[low]) * n + pc[low], weights=v[low], minlength=(bw + 1) * n).reshape(bw + 1, n)
    try:
        cb = sla.cholesky_banded(ab.astype(dtype), lower=True, check_finite=False)
    except np.linalg.LinAlgError:  # not positive definite (an indefinite tangent): SuperLU
        return None
    if not np.all(np.isfinite(cb)):
        return None
    perm = (perm_nodes[:, None] * 3 + np.arange(3)).reshape(-1)
    return _BandedCholesky(perm, cb)


def _host_lu(row, col, values, n_nodes: int, dtype=np.float64, banded: bool = True):
    """Host factor of the assembled matrix with a ``solve`` method, or None if it is exactly
    singular: a banded Cholesky (:class:`_BandedCholesky`) when the matrix is positive definite
    and its RCM band is narrow, else SuperLU (minimum-degree ordering, symmetric mode)."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    row = np.asarray(row)
    col = np.asarray(col)
    values = np.asarray(values, dtype=np.float64)
    n = n_nodes * 3
    r = (row[:, None, None] * 3 + np.arange(3)[None, :, None]).repeat(3, axis=2).reshape(-1)
    c = (col[:, None, None] * 3 + np.arange(3)[None, None, :]).repeat(3, axis=1).reshape(-1)
    v = values.reshape(-1)
    if banded:
        chol = _banded_cholesky(row, col, r, c, v, n_nodes, dtype)
        if chol is not None:
            return chol
    A = sps.csc_matrix((v.astype(dtype), (r, c)), shape=(n, n))
    try:
        return spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    except RuntimeError:
        return None


def _host_direct(row, col, values, b):
    b = np.asarray(b)
    values = np.asarray(values)
    row = np.asarray(row).reshape(-1, np.asarray(row).shape[-1])[0]
    col = np.asarray(col).reshape(-1, np.asarray(col).shape[-1])[0]
    # under vmap (vmap_method="expand_dims") b and values carry leading batch axes (size 1 where
    # unbatched): factor each distinct matrix once and solve all its right-hand sides together
    lead = np.broadcast_shapes(b.shape[:-2], values.shape[:-3])
    bb = np.broadcast_to(b, lead + b.shape[-2:]).reshape((-1,) + b.shape[-2:])
    vv = values.reshape((-1,) + values.shape[-3:])
    iv = np.broadcast_to(np.arange(vv.shape[0]).reshape(values.shape[:-3] or ()), lead).reshape(-1)
    out = np.empty(bb.shape, b.dtype)
    for k in np.unique(iv):
        sel = np.nonzero(iv == k)[0]
        lu = _host_lu(row, col, vv[k], b.shape[-2])
        if lu is None:  # exactly singular: report as NaN, the caller's checks turn it into an error
            out[sel] = np.nan
            continue
        rhs = bb[sel].reshape(sel.size, -1).T.astype(np.float64)
        out[sel] = lu.solve(rhs).T.reshape((sel.size,) + b.shape[-2:]).astype(b.dtype)
    return out.reshape(lead + b.shape[-2:])


# Host-side cache of factorisations, so one LU can precondition CG over many Newton iterations
# and time steps (the factorisation reused while the tangent changes slowly).  A handle is a
# plain int32 that travels through jitted code; the factor itself stays on the host.
_FACTORS: dict[int, object] = {}
_NEXT = [1]
_KEEP = 8  # factorisations kept alive (oldest evicted)
_FACTORS_LOCK = threading.Lock()  # solves on several threads (batch chunks) share the cache


def _host_factor(row, col, values, n_nodes, x_ref):
    # float32 factors: half the memory traffic per triangular solve; CG runs in the caller's
    # precision, so only the preconditioner is single precision
    lu = _host_lu(row, col, values, int(np.asarray(n_nodes)), np.float32)
    with _FACTORS_LOCK:
        h = _NEXT[0]
        _NEXT[0] += 1
        if lu is not None:
            _FACTORS[h] = (lu, np.array(x_ref))
            for old in sorted(_FACTORS)[:-_KEEP]:
                del _FACTORS[old]
    return np.asarray(h if lu is not None else -1, np.int32)


def _host_factor_solve(handle, r):
    r = np.asarray(r)
    entry = _FACTORS.get(int(np.asarray(handle)))
    if entry is None:  # evicted or singular: identity (CG then still converges, slowly)
        return r
    return entry[0].solve(r.reshape(-1).astype(np.float32)).reshape(r.shape).astype(r.dtype)


def _host_factor_reference(handle, x):
    entry = _FACTORS.get(int(np.asarray(handle)))
    x = np.asarray(x)
    if entry is None or entry[1].shape != x.shape:  # no factor: no rotation (R = I)
        return x
    return entry[1].astype(x.dtype)


def lu_factor(pattern, values, x_ref=None) -> jax.Array:
    """Factor the assembled matrix on the host (float32 banded Cholesky or SuperLU, see the
    module docstring) and return an int32 handle
    (−1 if singular) usable inside ``jit``: :func:`lu_preconditioner` applies it.  ``x_ref``
    (N,3) [m]: the positions the matrix was assembled at, kept with the factor for the
    corotated application (:func:`lu_reference`); default zeros (no rotation information)."""
    if x_ref is None:
        x_ref = jnp.zeros((pattern.n_nodes, 3), values.dtype)
    return jax.pure_callback(_host_factor, jax.ShapeDtypeStruct((), jnp.int32), pattern.row, pattern.col, values, jnp.asarray(pattern.n_nodes), x_ref, vmap_method="sequential")


def lu_reference(handle, x) -> jax.Array:
    """The positions (N,3) stored with factor ``handle`` (``x`` itself when the handle is −1 or
    evicted, so the rotations are the identity)."""
    return jax.pure_callback(_host_factor_reference, jax.ShapeDtypeStruct(x.shape, x.dtype), handle, x, vmap_method="sequential")


def node_rotations(pattern, x, x_ref) -> jax.Array:
    r"""Rotation R_i (N,3,3) of each node's one-ring from ``x_ref`` to ``x``: the polar factor of
    A_i = Σ_j (x_j − x_i)(x_ref,j − x_ref,i)ᵀ over the off-diagonal blocks (i, j) of the
    sparsity pattern (shape matching, Müller et al. 2005).  R_i = I when x = x_ref (A_i is then
    symmetric positive semi-definite).  A node without neighbours gets I."""
    row, col = pattern.row, pattern.col
    dx = x[col] - x[row]
    dr = x_ref[col] - x_ref[row]
    A = jax.ops.segment_sum(dx[:, :, None] * dr[:, None, :], row, num_segments=pattern.n_nodes)
    # a node whose neighbours do not span 3-D (or no neighbours) keeps a well-defined polar factor
    scale = jnp.maximum(jnp.max(jnp.abs(A), axis=(1, 2), keepdims=True), jnp.finfo(x.dtype).tiny)
    eye = jnp.eye(3, dtype=x.dtype)
    return polar_rotation(A / scale + 1e-9 * eye)


def lu_preconditioner(handle, rotations=None) -> Callable:
    """P⁻¹ r = (LU)⁻¹ r with a (possibly lagged) factorisation from :func:`lu_factor`: an exact
    solve for the matrix it was built from, an excellent preconditioner for nearby ones.  With
    ``rotations`` (N,3,3) from :func:`node_rotations`: P⁻¹ r = R (LU)⁻¹ (Rᵀ r) (corotated)."""

    def solve(r):
        return jax.pure_callback(_host_factor_solve, jax.ShapeDtypeStruct(r.shape, r.dtype), handle, r, vmap_method="sequential")

    if rotations is None:
        return solve

    def apply(r):
        z = solve(jnp.einsum("nji,nj->ni", rotations, r))
        return jnp.einsum("nij,nj->ni", rotations, z)

    return apply


def direct(pattern, values, b):
    """Solve A u = b exactly on the host (float64 banded Cholesky or SuperLU, module docstring).  Returns (u, CGInfo) with
    iterations = 1; a singular matrix gives NaN, which callers report as a failed solve."""
    out = jax.ShapeDtypeStruct(b.shape, b.dtype)
    u = jax.pure_callback(_host_direct, out, pattern.row, pattern.col, values, b, vmap_method="expand_dims")
    r = b - sparse.matvec(pattern, values, u)
    bnorm = jnp.sqrt(_dot(b, b))
    res = jnp.sqrt(_dot(r, r)) / jnp.where(bnorm > 0, bnorm, 1.0)
    return u, CGInfo(jnp.asarray(1, jnp.int32), res, jnp.asarray(False))
