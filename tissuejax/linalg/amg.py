r"""Smoothed-aggregation algebraic multigrid (SA-AMG) for 3-D elasticity: host setup, JAX V-cycle.

The problem is ``A u = b`` with ``A`` the 3N×3N tangent stiffness of a body of N nodes (DOF index
``3i + c``), symmetric positive definite on the free DOFs, Dirichlet already applied (rows and
columns of fixed DOFs are zero except the diagonal).  The preconditioner is built once on the host
(NumPy/SciPy) and applied as pure, jittable JAX array code (:func:`vcycle`), so it can sit inside
``lax.while_loop`` of a CG solver and be reused over many Newton iterations and time steps;
:func:`amg_refresh` re-does only the numeric part for a new matrix of the same sparsity pattern.

Setup (Vaněk, Mandel & Brezina 1996), level k → k+1, node blocks of size b (3 on the finest level,
6 on coarse levels where every node carries the 6 rigid-body modes):

1. **Near-null space.**  On the finest level the columns of ``B`` (3N×6) are the rigid-body modes
   of ``coords``: three translations ``e_c`` and three rotations ``ω × (x − x̄)`` (in coordinates
   centred at x̄ and scaled by the body size), zeroed on fixed DOFs.  On coarser levels B is the
   R factor of step 4.
2. **Strength of connection** between nodes i ≠ j from the b×b blocks:
   ``s_ij = ‖A_ij‖_F / √(‖A_ii‖_F ‖A_jj‖_F) > θ_k`` (θ_k = ``strength[k]``, the last value
   repeating; default θ = 0.05 on the finest level and 0.1 below, measured best on the beam).
3. **Greedy aggregation.**  Pass 1 (in node order): a node whose strong neighbours are all
   unaggregated becomes a root and forms an aggregate with them.  Pass 2: every left-over node
   joins the pass-1 aggregate it is most strongly connected to.  Pass 3: nodes still left form
   aggregates with their unaggregated strong neighbours.  Pass 4: nodes with only weak couplings
   join the aggregate of their most strongly coupled neighbour (without it, free coarse nodes lost
   their coarse-grid correction and iterations doubled).  Nodes without any coupling (fully
   fixed nodes) stay unaggregated: zero rows of the prolongator, the smoother alone treats them.
4. **Tentative prolongator.**  For each aggregate 𝒜 the rows of B on its DOFs are factorised
   ``B_𝒜 = Q_𝒜 R_𝒜`` (modified Gram–Schmidt with re-orthogonalisation, columns whose residual
   falls under ``1e-10`` of their norm are dropped: singleton aggregates carry only translations).
   T = blockdiag(Q_𝒜) (orthonormal columns, 6 per aggregate), B_c = R (so T B_c = B).
   Dropped columns are zero columns of T; their coarse DOFs get a unit diagonal (fixed coarse DOFs).
5. **Prolongator smoothing.**  ``P = (I − ω D⁻¹A) T`` with D the b×b block diagonal of A and
   ``ω = 4 / (3 ρ)``, ρ ≈ ρ(D⁻¹A) from a 15-step Lanczos run in the D inner product, in which
   D⁻¹A is self-adjoint (the Ritz value is ≈ 0.993 ρ on the r2 beam).
6. **Galerkin operator** ``A_c = Pᵀ A P`` (SciPy BSR products), recursion until ``A_c`` has
   ≤ ``max_coarse`` DOFs; the coarsest operator is inverted densely (symmetric pseudo-inverse if
   it is singular) and stored as a dense matrix (one gemv per cycle).

V-cycle (:func:`vcycle`), one V(ν,ν) cycle from a zero initial guess,

    x ← S(b) ;  r ← b − A x ;  x ← x + P V_{k+1}(Pᵀ r) ;  x ← x + S(b − A x)

with the same polynomial smoother S before and after, so the cycle is a symmetric positive
definite operator (a valid CG preconditioner).  Smoothers, both on the block-Jacobi-preconditioned
operator D⁻¹A with ``λ_max = 1.1 ρ``:

* ``"chebyshev"`` (default): degree-ν Chebyshev polynomial on ``[λ_max / cheb_ratio, λ_max]``
  (Adams, Brezina, Hu & Tuminaro 2003), three-term recurrence (Saad, *Iterative Methods*, Alg. 12.1);
* ``"jacobi"``: ν sweeps of damped block Jacobi ``x ← x + ω_s D⁻¹ (b − A x)``, ω_s = 4 / (3 ρ).

Storage (measured on the 2-core x86 CPU, r2 beam, float64, one matvec of the 380k-entry fine
operator; SciPy CSR 0.23–0.30 ms): padded block-ELL with an (n, b, K·b) value layout 0.54 ms,
scalar ELL 0.91 ms, sorted COO + ``segment_sum`` 1.7 ms, block-DIA in structure-of-arrays layout
0.18–0.30 ms (r4: 0.8–1.1 ms vs SciPy's 1.8 ms).  Every level operator is therefore a
:class:`BlockOp`: block-DIA (``"dia"``: one value array per block offset, the product is a sum of
statically shifted slices, no gather) when the diagonals hold ≤ 1.3× the non-zero blocks
(structured meshes in natural node order), otherwise *sliced* block-ELL (``"ell"``: rows bucketed
by length to limit padding, a gather of x blocks and a batched small matvec per bucket — the
``matmul`` form measured 2–3× faster than multiply-and-sum or ``einsum`` here).  Prolongation and
restriction are sliced block-ELL (rows = fine nodes, resp. aggregates).  Inside the V-cycle
vectors are component-major (b, n) arrays, which keeps the DIA product and the block-diagonal
solves free of strided access.

The V-cycle uses only gathers, static slices and elementwise arithmetic, so it runs unchanged on
GPU.  All arrays of the hierarchy are PyTree leaves; formats, offsets, shapes and options are
static metadata, so :func:`amg_refresh` returns a hierarchy that reuses every compiled function.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Literal, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

__all__ = [
    "BlockOp",
    "AMGLevel",
    "AMGHierarchy",
    "AMGOptions",
    "amg_setup",
    "amg_refresh",
    "vcycle",
    "block_operator",
    "block_matvec",
    "block_jacobi",
    "assemble_block_csr",
    "rigid_body_modes",
]

Smoother = Literal["chebyshev", "jacobi"]
_LANCZOS_STEPS = 15
_LMAX_SAFETY = 1.1
_DROP_TOL = 1e-10


# ----------------------------------------------------------------------------------------
# Block-sparse operators with a jittable matvec
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class BlockOp:
    """A block-sparse matrix with ``shape[0]`` block rows of size ``block[0]`` = bi and
    ``shape[1]`` block columns of size ``block[1]`` = bj, stored for a fast jittable product.

    Vectors are used in *component-major* (structure-of-arrays) layout inside the V-cycle:
    a vector of n blocks is an (b, n) array ``X[c, i] = x[b·i + c]`` (:func:`block_matvec`
    takes and returns the flat interleaved vector).

    ``fmt == "dia"`` (square only): ``values[0]`` (bi, bj, n_diag, n) with
    ``values[0][i, j, d, r] = A[r·bi + i, (r + offsets[d])·bj + j]`` (zero where r + offset leaves
    the matrix); the product is a sum of statically shifted slices (no gather).
    ``fmt == "ell"``: "sliced" block-ELL, the rows sorted by their number of blocks into
    buckets; bucket q holds ``rows[q]`` (n_q,), ``cols[q]`` (n_q, K_q) block columns and
    ``values[q]`` (n_q, bi, K_q·bj) with ``values[q][s, i, k·bj + j]`` the (i, j) entry of the
    k-th block of row ``rows[q][s]``.  Short rows are padded with zero blocks that repeat the
    row's last column.  ``inv_perm`` (n,) puts the concatenated bucket outputs back in row order
    (empty when there is one bucket in natural order).
    """

    values: tuple[jax.Array, ...]
    cols: tuple[jax.Array, ...]
    rows: tuple[jax.Array, ...]
    inv_perm: jax.Array
    fmt: str = dataclasses.field(metadata=dict(static=True))
    shape: tuple[int, int] = dataclasses.field(metadata=dict(static=True))
    block: tuple[int, int] = dataclasses.field(metadata=dict(static=True))
    offsets: tuple[int, ...] = dataclasses.field(default=(), metadata=dict(static=True))

    @property
    def dense_shape(self) -> tuple[int, int]:
        return (self.shape[0] * self.block[0], self.shape[1] * self.block[1])

    @property
    def stored_entries(self) -> int:
        """Stored scalar entries, padding included."""
        return int(sum(v.size for v in self.values))


def _to_soa(x: jax.Array, b: int) -> jax.Array:
    return x.reshape(-1, b).T


def _from_soa(X: jax.Array) -> jax.Array:
    return X.T.reshape(-1)


def _dia_pad(op: BlockOp) -> tuple[int, int]:
    return max(0, -min(op.offsets)), max(0, max(op.offsets))


def _ell_rows(op: BlockOp, Xt: jax.Array) -> jax.Array:
    """Sliced-ELL product on row-major blocks: Xt (n_cols, bj) → (n_rows, bi)."""
    outs = []
    for vals, cols in zip(op.values, op.cols):
        g = Xt[cols].reshape(cols.shape[0], -1, 1)  # (n_q, K_q·bj, 1): gather whole blocks
        outs.append(jnp.matmul(vals, g)[..., 0])  # batched (bi × K_q·bj) matvecs
    Y = outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=0)
    return Y[op.inv_perm] if op.inv_perm.size else Y


def _mv(op: BlockOp, X: jax.Array) -> jax.Array:
    """Y = A X in component-major layout: X (bj, n_cols) → Y (bi, n_rows)."""
    nr, nc = op.shape
    bi, bj = op.block
    if op.fmt == "dia":
        return _dia_product(op.offsets, nr, bi, bj)(op.values[0], X)
    return _ell_rows(op, X.T).T


def _dia_plain(offsets: tuple[int, ...], nr: int, bi: int, bj: int, V: jax.Array, X: jax.Array) -> jax.Array:
    """The block-DIA product Y = A X in component-major layout, V (bi, bj, n_diag, nr),
    X (bj, n_cols) → Y (bi, nr): a sum of statically shifted slices (no gather)."""
    lo, hi = max(0, -min(offsets)), max(0, max(offsets))
    Xp = jnp.pad(X, ((0, 0), (lo, hi))) if (lo or hi) else X
    shifted = [[jax.lax.slice_in_dim(Xp[j], lo + o, lo + o + nr) for o in offsets] for j in range(bj)]
    return _dia_sum(V, shifted, bi, bj, len(offsets), axis=0)


def _dia_batched(offsets: tuple[int, ...], nr: int, bi: int, bj: int, V: jax.Array, X: jax.Array, v_batched: bool) -> jax.Array:
    """:func:`_dia_plain` for a batch written out by hand: X (m, bj, n_cols) → (m, bi, nr), V
    (m, bi, bj, n_diag, nr) (``v_batched``) or shared (bi, bj, n_diag, nr).  The padded X is
    kept a buffer and the components are stacked on axis 1 in place: ``jax.vmap`` of the
    unbatched product stacks them first and transposes the batch in front inside the fused
    loop, which XLA:CPU emits 3–6× slower per member than the unbatched product (measured on
    24 diagonals × 405 rows, float64: 14 µs unbatched; vmapped over 8, 61 µs per member; this
    form 9.4 µs per member)."""
    lo, hi = max(0, -min(offsets)), max(0, max(offsets))
    Xp = jnp.pad(X, ((0, 0), (0, 0), (lo, hi))) if (lo or hi) else X
    Xp = Xp.at[0, 0, 0].set(Xp[0, 0, 0])  # a buffer: not re-padded inside every shifted read
    ys = []
    for i in range(bi):
        acc = None
        for d, o in enumerate(offsets):
            for j in range(bj):
                v = V[:, i, j, d] if v_batched else V[i, j, d][None]
                term = v * jax.lax.slice_in_dim(Xp[:, j], lo + o, lo + o + nr, axis=1)
                acc = term if acc is None else acc + term
        ys.append(acc)
    return jnp.stack(ys, axis=1)


@functools.lru_cache(maxsize=None)
def _dia_product(offsets: tuple[int, ...], nr: int, bi: int, bj: int) -> Callable:
    """(V, X) ↦ the block-DIA product (:func:`_dia_plain`) with its own batching rule
    (:func:`_dia_batched`, under ``jax.vmap``: CG of a vmapped chunk of Newton solves) and a
    JVP rule that differentiates the plain product (bilinear: dY = A(dV) X + A(V) dX), so
    forward and reverse derivatives of every order use JAX's own transposable rules
    (``custom_vmap`` alone is not reverse-differentiable)."""

    @jax.custom_batching.custom_vmap
    def prod(V, X):
        return _dia_plain(offsets, nr, bi, bj, V, X)

    @prod.def_vmap
    def _rule(axis_size, in_batched, V, X):
        v_b, x_b = in_batched
        if not x_b:
            X = jnp.broadcast_to(X, (axis_size,) + X.shape)
        return _dia_batched(offsets, nr, bi, bj, V, X, v_b), True

    @jax.custom_jvp
    def f(V, X):
        return prod(V, X)

    @f.defjvp
    def _jvp(primals, tangents):
        V, X = primals
        dV, dX = tangents
        return f(V, X), _dia_plain(offsets, nr, bi, bj, dV, X) + _dia_plain(offsets, nr, bi, bj, V, dX)

    return f


def _dia_sum(V, shifted, bi: int, bj: int, nd: int, axis: int) -> jax.Array:
    """Σ_{d,j} V[i, j, d] ⊙ shifted[j][d] for every i, stacked along ``axis``.

    One scalar sum per output component, then a stack.  Measured: writing it vectorised over i
    as one (bi, n) expression compiles 2× faster, but XLA then fuses the whole product into
    consumers that read each row several times (the block-diagonal solve of the smoother) and
    the V-cycle runs 2.5× slower (``optimization_barrier`` is dropped by XLA:CPU, no help)."""
    ys = []
    for i in range(bi):
        acc = None
        for d in range(nd):
            for j in range(bj):
                term = V[i, j, d] * shifted[j][d]
                acc = term if acc is None else acc + term
        ys.append(acc)
    return jnp.stack(ys, axis=axis)


def _mv_flat(op: BlockOp, x: jax.Array) -> jax.Array:
    """y = A x on flat interleaved vectors (DOF b·i + c), without layout transposes: DIA reads
    stride-b slices of x (a transpose to component-major first was measured 2–4× slower, XLA
    fuses it into every shifted read), ELL gathers rows of x viewed as (n, b)."""
    nr, nc = op.shape
    bi, bj = op.block
    if op.fmt == "dia":
        lo, hi = _dia_pad(op)
        xp = jnp.pad(x, (bj * lo, bj * hi)) if (lo or hi) else x
        shifted = [[jax.lax.slice(xp, (bj * (lo + o) + j,), (bj * (lo + o + nr - 1) + j + 1,), (bj,)) for o in op.offsets] for j in range(bj)]
        return _dia_sum(op.values[0], shifted, bi, bj, len(op.offsets), axis=1).reshape(-1)
    return _ell_rows(op, x.reshape(nc, bj)).reshape(-1)


def block_matvec(op: BlockOp, x: jax.Array) -> jax.Array:
    """y = A x for a :class:`BlockOp`; jittable.  x is either flat (n_cols·bj,), DOF b·i + c
    (returns flat), or component-major (bj, n_cols) (returns (bi, n_rows); the V-cycle's layout,
    measured 1.4–1.9× faster than the flat form for block-DIA)."""
    nc = op.shape[1]
    bj = op.block[1]
    if x.shape == (nc * bj,):
        return _mv_flat(op, x)
    if x.shape == (bj, nc):
        return _mv(op, x)
    raise ValueError(f"block_matvec: x has shape {tuple(x.shape)}, the operator needs ({nc * bj},) or ({bj}, {nc})")


def _bsr_blocks(M: sp.spmatrix, block: tuple[int, int]):
    """(block rows, block cols, blocks (nnzb, bi, bj), indptr) of a SciPy matrix, rows sorted."""
    B = _as_bsr(M, block)
    return _block_rows(B), B.indices.astype(np.int64), np.asarray(B.data), B.indptr


def _choose_buckets(counts: np.ndarray, max_buckets: int, penalty: float) -> list[np.ndarray]:
    """Split rows into ≤ max_buckets groups of consecutive row lengths minimising
    Σ_q n_q K_q + penalty·(#groups) (dynamic programming over the distinct lengths).
    Returns the rows of each group (in natural order within a group)."""
    vals, inv, num = np.unique(counts, return_inverse=True, return_counts=True)
    m = vals.size
    csum = np.concatenate([[0], np.cumsum(num)])
    INF = float("inf")
    # best[q][j]: min cost covering distinct lengths [0, j) with q groups
    best = np.full((max_buckets + 1, m + 1), INF)
    arg = np.zeros((max_buckets + 1, m + 1), np.int64)
    best[0, 0] = 0.0
    for q in range(1, max_buckets + 1):
        for j in range(1, m + 1):
            i = np.arange(j)
            c = best[q - 1, i] + max(int(vals[j - 1]), 1) * (csum[j] - csum[i]) + penalty
            k = int(np.argmin(c))
            best[q, j], arg[q, j] = c[k], k
    q = int(np.argmin(best[1:, m])) + 1
    bounds = []
    j = m
    while q > 0:
        i = int(arg[q, j])
        bounds.append((i, j))
        j, q = i, q - 1
    bounds.reverse()
    return [np.nonzero((inv >= i) & (inv < j))[0] for i, j in bounds]


def block_operator(M: sp.spmatrix, block: tuple[int, int] | int = 3, *, fmt: str = "auto", dtype=None, max_buckets: int = 6) -> BlockOp:
    """Convert a SciPy sparse matrix to a :class:`BlockOp` of ``block`` = (bi, bj) blocks.

    ``fmt="auto"`` picks block-DIA for a square matrix whose diagonals hold at most 1.3× its
    number of non-zero blocks (and with ≤ 512 scalar diagonals, to bound the unrolled code),
    sliced block-ELL otherwise
    (≤ ``max_buckets`` row buckets, chosen to minimise the padded size plus a per-bucket cost)."""
    if isinstance(block, int):
        block = (block, block)
    bi, bj = block
    if not sp.issparse(M):
        raise TypeError(f"expected a scipy.sparse matrix, got {type(M).__name__}")
    if M.shape[0] % bi or M.shape[1] % bj:
        raise ValueError(f"matrix shape {M.shape} is not a multiple of the block size {block}")
    nr, nc = M.shape[0] // bi, M.shape[1] // bj
    rows, cols, data, indptr = _bsr_blocks(M, block)
    counts = np.diff(indptr)
    dtype = dtype or jnp.asarray(0.0).dtype
    empty_i = jnp.zeros((0,), jnp.int32)
    if fmt == "auto":
        fmt = "ell"
        if nr == nc and rows.size:
            ndiag = np.unique(cols - rows).size
            if ndiag * nr <= 1.3 * rows.size and ndiag * bi * bj <= 512:
                fmt = "dia"
    if fmt == "dia":
        if nr != nc:
            raise ValueError("the block-DIA format needs a square matrix")
        offsets = np.unique(cols - rows) if rows.size else np.zeros(1, np.int64)
        vals = np.zeros((offsets.size, nr, bi, bj))
        vals[np.searchsorted(offsets, cols - rows), rows] = data
        vals = np.ascontiguousarray(np.transpose(vals, (2, 3, 0, 1)))
        return BlockOp((jnp.asarray(vals, dtype),), (), (), empty_i, "dia", (nr, nc), (bi, bj), tuple(int(o) for o in offsets))
    if fmt != "ell":
        raise ValueError(f"unknown BlockOp format {fmt!r}; use 'auto', 'dia' or 'ell'")
    groups = _choose_buckets(counts, max_buckets, penalty=4096.0 / (bi * bj))
    pos = np.arange(rows.size) - np.repeat(indptr[:-1], counts)
    last = np.zeros(nr, np.int64)
    has = counts > 0
    last[has] = cols[indptr[1:][has] - 1]
    where_q = np.zeros(nr, np.int64)
    where_s = np.zeros(nr, np.int64)
    values, colsq, rowsq = [], [], []
    for q, g in enumerate(groups):
        where_q[g], where_s[g] = q, np.arange(g.size)
    for q, g in enumerate(groups):
        K = max(int(counts[g].max()), 1)
        c = np.repeat(last[g][:, None], K, axis=1)
        v = np.zeros((g.size, K, bi, bj))
        e = where_q[rows] == q
        c[where_s[rows[e]], pos[e]] = cols[e]
        v[where_s[rows[e]], pos[e]] = data[e]
        values.append(jnp.asarray(np.transpose(v, (0, 2, 1, 3)).reshape(g.size, bi, K * bj), dtype))
        colsq.append(jnp.asarray(c, jnp.int32))
        rowsq.append(jnp.asarray(g, jnp.int32))
    order = np.concatenate(groups)
    natural = np.array_equal(order, np.arange(nr))
    inv_perm = empty_i if natural else jnp.asarray(np.argsort(order), jnp.int32)
    return BlockOp(tuple(values), tuple(colsq), tuple(rowsq), inv_perm, "ell", (nr, nc), (bi, bj))


def _pattern_error() -> ValueError:
    return ValueError("the new matrix has non-zeros outside the sparsity pattern the hierarchy was built for; call amg_setup instead of amg_refresh")


def _refill(op: BlockOp, M: sp.spmatrix) -> BlockOp:
    """Values of ``M`` in the layout of ``op`` (same static metadata and index arrays, so compiled
    code is reused).  Raises if ``M`` has a non-zero block outside the layout's pattern."""
    bi, bj = op.block
    nr, nc = op.shape
    if M.shape != op.dense_shape:
        raise ValueError(f"matrix shape {M.shape} differs from the hierarchy's {op.dense_shape}")
    rows, cols, data, _ = _bsr_blocks(M, op.block)
    if op.fmt == "dia":
        nz = np.any(data != 0, axis=(1, 2))
        rows, cols, data = rows[nz], cols[nz], data[nz]
        dtype = op.values[0].dtype
        offsets = np.asarray(op.offsets)
        d = np.minimum(np.searchsorted(offsets, cols - rows), offsets.size - 1)
        if rows.size and np.any(offsets[d] != cols - rows):
            raise _pattern_error()
        vals = np.zeros((offsets.size, nr, bi, bj))
        vals[d, rows] = data
        vals = np.ascontiguousarray(np.transpose(vals, (2, 3, 0, 1)))
        return dataclasses.replace(op, values=(jnp.asarray(vals, dtype),))
    dtype = op.values[0].dtype
    sizes = [tuple(c.shape) for c in op.cols]
    starts = np.concatenate([[0], np.cumsum([n_q * K for n_q, K in sizes])])
    # fast path: the blocks sit in the slots they were built in (sorted position within the row)
    where_q = np.zeros(nr, np.int64)
    where_s = np.zeros(nr, np.int64)
    for q, r in enumerate(op.rows):
        r = np.asarray(r).astype(np.int64)
        where_q[r], where_s[r] = q, np.arange(r.size)
    Ks = np.asarray([K for _, K in sizes], np.int64)
    pos = np.arange(rows.size) - np.searchsorted(rows, rows)  # position within the row
    ok = rows.size == 0 or bool(np.all(pos < Ks[where_q[rows]]))
    if ok:
        slot = starts[where_q[rows]] + where_s[rows] * Ks[where_q[rows]] + pos
        flat_cols = np.concatenate([np.asarray(c).astype(np.int64).ravel() for c in op.cols])
        ok = bool(np.all(flat_cols[slot] == cols))
    if not ok:  # general path: look every non-zero block up among the layout's (row, col) keys
        nz = np.any(data != 0, axis=(1, 2))
        rows, cols, data = rows[nz], cols[nz], data[nz]
        keys = np.concatenate([(np.asarray(r).astype(np.int64)[:, None] * nc + np.asarray(c).astype(np.int64)).ravel() for c, r in zip(op.cols, op.rows)])
        order = np.argsort(keys, kind="stable")  # the real slot of a key precedes its padding copies
        want = rows * nc + cols
        loc = np.minimum(np.searchsorted(keys[order], want), keys.size - 1)
        if rows.size and np.any(keys[order][loc] != want):
            raise _pattern_error()
        slot = order[loc]
    flat = np.zeros((int(starts[-1]), bi, bj))
    flat[slot] = data
    values = []
    for q, (n_q, K) in enumerate(sizes):
        v = flat[starts[q] : starts[q + 1]].reshape(n_q, K, bi, bj)
        values.append(jnp.asarray(np.transpose(v, (0, 2, 1, 3)).reshape(n_q, bi, K * bj), dtype))
    return dataclasses.replace(op, values=tuple(values))


# ----------------------------------------------------------------------------------------
# Hierarchy
@dataclasses.dataclass(frozen=True)
class AMGOptions:
    """Static options of a hierarchy (hashable; part of the PyTree metadata)."""

    smoother: str = "chebyshev"
    degree: int = 2
    cheb_ratio: float = 30.0
    strength: tuple[float, ...] = (0.05, 0.1)
    max_coarse: int = 500
    max_levels: int = 10


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class AMGLevel:
    """One level (not the coarsest) of n nodes with b DOFs each.

    Used by the V-cycle: operator ``A`` (b×b blocks), prolongator ``P`` (b×6 blocks) and its
    transpose ``R``, inverse diagonal blocks ``dinv`` (b, b, n) (component-major), and the
    eigenvalue bound ``lmax`` ≈ 1.1 ρ(D⁻¹A) (0-d array).  Kept for :func:`amg_refresh`: ``agg``
    (n,) int32 aggregate of each node (−1: none), ``tblocks`` (n, b, 6) the rows of the tentative
    prolongator, ``coarse_fixed`` (6·n_c,) bool the coarse DOFs whose tentative column was
    dropped, ``fixed`` (n·b,) bool this level's fixed DOFs."""

    A: BlockOp
    P: BlockOp
    R: BlockOp
    dinv: jax.Array
    lmax: jax.Array
    agg: jax.Array
    tblocks: jax.Array
    coarse_fixed: jax.Array
    fixed: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class AMGHierarchy:
    """SA-AMG hierarchy: ``levels`` (finest first) and ``coarse_inv``, the dense inverse (or
    pseudo-inverse) of the coarsest operator.  A PyTree: pass it into jitted functions."""

    levels: tuple[AMGLevel, ...]
    coarse_inv: jax.Array
    options: AMGOptions = dataclasses.field(metadata=dict(static=True))

    @property
    def n_levels(self) -> int:
        """Number of levels including the coarsest."""
        return len(self.levels) + 1

    def sizes(self) -> list[int]:
        """DOFs per level, finest first."""
        return [lv.A.dense_shape[0] for lv in self.levels] + [int(self.coarse_inv.shape[0])]

    def operator_complexity(self) -> float:
        """Σ_k stored(A_k) / stored(A_0), stored scalar entries with padding, the dense coarsest
        inverse included."""
        nnz = [lv.A.stored_entries for lv in self.levels] + [self.coarse_inv.size]
        return float(sum(nnz) / nnz[0])


# ----------------------------------------------------------------------------------------
# Host-side building blocks
def rigid_body_modes(coords: np.ndarray, fixed: np.ndarray | None = None) -> np.ndarray:
    """The 6 rigid-body modes (3N×6) of nodes ``coords`` (N,3): translations e_x, e_y, e_z and
    rotations ω × (x − x̄) with ω = e_x, e_y, e_z, in coordinates centred at the centroid x̄ and
    divided by the body's largest extent (a change of basis of the same span, for conditioning).
    Rows of DOFs in ``fixed`` ((N,3) bool) are zero."""
    X = np.asarray(coords, float)
    N = X.shape[0]
    c = X.mean(axis=0)
    scale = float(np.max(X.max(0) - X.min(0))) or 1.0
    y = (X - c) / scale
    B = np.zeros((N, 3, 6))
    for k in range(3):
        B[:, k, k] = 1.0
    # ω × y for ω = e_x: (0, −y_z, y_y); e_y: (y_z, 0, −y_x); e_z: (−y_y, y_x, 0)
    B[:, 1, 3], B[:, 2, 3] = -y[:, 2], y[:, 1]
    B[:, 0, 4], B[:, 2, 4] = y[:, 2], -y[:, 0]
    B[:, 0, 5], B[:, 1, 5] = -y[:, 1], y[:, 0]
    if fixed is not None:
        B[np.asarray(fixed, bool)] = 0.0
    return B.reshape(3 * N, 6)


def _as_bsr(M: sp.spmatrix, block: tuple[int, int]) -> sp.bsr_matrix:
    """M as a float64 BSR matrix with sorted block indices (a BSR input must have no duplicate
    blocks; conversions from other formats sum duplicates)."""
    if sp.isspmatrix_bsr(M) and M.blocksize == tuple(block) and M.dtype == np.float64:
        Mb = M
    else:
        Mb = sp.bsr_matrix(M, blocksize=block, dtype=np.float64)
    if not Mb.has_sorted_indices:
        Mb.sort_indices()  # conversions sum duplicates; products have none
    return Mb


def _block_rows(Mb: sp.bsr_matrix) -> np.ndarray:
    return np.repeat(np.arange(Mb.shape[0] // Mb.blocksize[0]), np.diff(Mb.indptr))


def _diag_blocks(Ab: sp.bsr_matrix) -> np.ndarray:
    """Diagonal b×b blocks of a square BSR matrix, (n, b, b) (zero where a block is absent)."""
    b = Ab.blocksize[0]
    n = Ab.shape[0] // b
    rows = _block_rows(Ab)
    on = rows == Ab.indices
    D = np.zeros((n, b, b))
    D[rows[on]] = Ab.data[on]
    return D


def _inv_blocks(D: np.ndarray) -> np.ndarray:
    """Inverses of the SPD diagonal blocks; DOFs with an all-zero row get a unit diagonal."""
    D = D.copy()
    dead = np.nonzero(np.all(D == 0, axis=2))
    D[dead[0], dead[1], dead[1]] = 1.0
    try:
        inv = np.linalg.inv(D)
    except np.linalg.LinAlgError as e:
        raise ValueError("a diagonal block of A is singular: A is not positive definite on its free DOFs") from e
    if not np.all(np.isfinite(inv)):
        raise ValueError("a diagonal block of A is singular: A is not positive definite on its free DOFs")
    return inv


def _blockdiag_bsr(Dblocks: np.ndarray) -> sp.bsr_matrix:
    n, b, _ = Dblocks.shape
    return sp.bsr_matrix((Dblocks, np.arange(n), np.arange(n + 1)), shape=(n * b, n * b))


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # einsum, not BLAS ddot: OpenBLAS's threaded ddot showed 10–17 ms stalls under CPU contention
    return float(np.einsum("i,i->", a, b))


def _lanczos_lmax(A: sp.spmatrix, Dinv: sp.spmatrix, steps: int = _LANCZOS_STEPS, seed: int = 0) -> float:
    """Largest eigenvalue of D⁻¹A (a Ritz value: a lower bound that converges fast at the top of
    the spectrum) by Lanczos.  D⁻¹A is self-adjoint in ⟨u, v⟩_D = uᵀDv; with q_k D-orthonormal
    Lanczos vectors we carry r_k = D q_k and z_k = q_k = D⁻¹ r_k, so only D⁻¹ is needed:
    β_{k+1} r_{k+1} = A z_k − α_k r_k − β_k r_{k−1},  α_k = z_kᵀ A z_k,  β² = rᵀ D⁻¹ r."""
    n = A.shape[0]
    r = np.random.default_rng(seed).standard_normal(n)
    z = Dinv @ r
    nrm = math.sqrt(max(_dot(r, z), 1e-300))
    r /= nrm
    z /= nrm
    r_prev = np.zeros(n)
    beta = 0.0
    alphas, betas = [], []
    for _ in range(min(steps, n)):
        w = A @ z
        alpha = _dot(z, w)
        w -= alpha * r
        w -= beta * r_prev
        zw = Dinv @ w
        b2 = _dot(w, zw)
        alphas.append(alpha)
        if b2 <= 1e-28 * max(alpha * alpha, 1e-300):
            break
        beta = math.sqrt(b2)
        betas.append(beta)
        w /= beta
        zw /= beta
        r_prev, r, z = r, w, zw
    k = len(alphas)
    Tm = np.diag(alphas) + np.diag(betas[: k - 1], 1) + np.diag(betas[: k - 1], -1)
    return float(np.linalg.eigvalsh(Tm)[-1])


def _connection_graph(Ab: sp.bsr_matrix) -> sp.csr_matrix:
    """Node graph (n×n CSR, no diagonal) of all non-zero couplings with the values
    s_ij = ‖A_ij‖_F / √(‖A_ii‖_F ‖A_jj‖_F), rounded to 10 decimals (s ≲ 1) so that the ties of a
    structured mesh break the same way for a rescaled matrix (the aggregation is then exactly
    scale invariant)."""
    n = Ab.shape[0] // Ab.blocksize[0]
    rows, cols = _block_rows(Ab), Ab.indices
    norms = np.sqrt(np.einsum("kij,kij->k", Ab.data, Ab.data))
    diag = np.zeros(n)
    on = rows == cols
    diag[rows[on]] = norms[on]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = norms / np.sqrt(diag[rows] * diag[cols])
    s = np.round(np.where(np.isfinite(s), s, 0.0), 10)
    keep = (~on) & (norms > 0) & (s > 0)
    counts = np.bincount(rows[keep], minlength=n)
    return sp.csr_matrix((s[keep], cols[keep], np.concatenate([[0], np.cumsum(counts)])), shape=(n, n))


def _filter(W: sp.csr_matrix, theta: float) -> sp.csr_matrix:
    """Strong connections: the entries of W with s_ij > θ."""
    rows = np.repeat(np.arange(W.shape[0]), np.diff(W.indptr))
    keep = W.data > theta
    counts = np.bincount(rows[keep], minlength=W.shape[0])
    return sp.csr_matrix((W.data[keep], W.indices[keep], np.concatenate([[0], np.cumsum(counts)])), shape=W.shape)


def _join_strongest(agg: np.ndarray, G: sp.csr_matrix, src: np.ndarray) -> np.ndarray:
    """Every node with agg < 0 joins the aggregate (from ``src``) of its most strongly
    connected neighbour in G that has one (vectorised; ties: lowest column)."""
    n = G.shape[0]
    rows = np.repeat(np.arange(n), np.diff(G.indptr))
    cand = (agg[rows] < 0) & (src[G.indices] >= 0)
    out = agg.copy()
    if np.any(cand):
        r, c, s = rows[cand], G.indices[cand], G.data[cand]
        order = np.lexsort((c, -s, r))
        r, c = r[order], c[order]
        first = np.concatenate([[True], r[1:] != r[:-1]])
        out[r[first]] = src[c[first]]
    return out


def _aggregate(S: sp.csr_matrix, W: sp.csr_matrix | None = None) -> tuple[np.ndarray, int]:
    """Greedy Vaněk aggregation of the strength graph ``S`` (``W``: all couplings, for the
    weakly connected leftovers).  Returns (agg (n,), −1 for nodes without any coupling, i.e. fully
    fixed nodes; number of aggregates).

    Pass 1 (node order): a node whose strong neighbours are all unaggregated is a root and forms
    an aggregate with them.  Pass 2: left-over nodes join the pass-1 aggregate they are most
    strongly connected to.  Pass 3: nodes still left form aggregates with their unaggregated
    strong neighbours.  Pass 4: nodes with only weak couplings join the aggregate of their most
    strongly coupled neighbour (repeatedly), or else form aggregates with their unaggregated
    neighbours — so every coupled node gets a coarse-grid correction."""
    n = S.shape[0]
    indptr = S.indptr.tolist()
    ind = S.indices.tolist()
    agg = [-1] * n
    k = 0
    for i in range(n):  # pass 1
        lo, hi = indptr[i], indptr[i + 1]
        if agg[i] >= 0 or lo == hi:
            continue
        nb = ind[lo:hi]
        ok = True
        for j in nb:
            if agg[j] >= 0:
                ok = False
                break
        if ok:
            agg[i] = k
            for j in nb:
                agg[j] = k
            k += 1
    agg1 = np.asarray(agg, np.int64)
    agg2 = _join_strongest(agg1, S, agg1)  # pass 2
    k = _group_leftovers(agg2, S, k, np.diff(S.indptr) > 0)  # pass 3 (in place)
    if W is not None:  # pass 4
        has = np.diff(W.indptr) > 0
        for _ in range(8):
            left = (agg2 < 0) & has
            if not np.any(left):
                break
            new = _join_strongest(agg2, W, agg2)
            if np.array_equal(new, agg2):
                break
            agg2 = new
        k = _group_leftovers(agg2, W, k, has)
    return agg2, k


def _group_leftovers(agg: np.ndarray, G: sp.csr_matrix, k: int, eligible: np.ndarray) -> int:
    """Unaggregated eligible nodes (in order) form aggregates with their unaggregated
    neighbours in G; updates ``agg`` in place and returns the new aggregate count."""
    todo = np.nonzero((agg < 0) & eligible)[0]
    if todo.size == 0:
        return k
    indptr, ind = G.indptr, G.indices
    a = agg.tolist()
    for i in todo.tolist():
        if a[i] >= 0:
            continue
        a[i] = k
        for j in ind[indptr[i] : indptr[i + 1]].tolist():
            if a[j] < 0:
                a[j] = k
        k += 1
    agg[:] = a
    return k


def _tentative(agg: np.ndarray, n_agg: int, B: np.ndarray, b: int):
    """Tentative prolongator blocks by per-aggregate QR of the candidates.

    B (n·b, 6).  Returns tblocks (n, b, 6) (rows of T; zero for unaggregated nodes), Bc
    (n_agg·6, 6) = stacked R factors, coarse_fixed (n_agg·6,) bool (dropped columns)."""
    n = agg.size
    m = B.shape[1]
    Bn = B.reshape(n, b, m)
    tblocks = np.zeros((n, b, m))
    if n_agg == 0:
        return tblocks, np.zeros((0, m)), np.zeros(0, bool)
    nodes = np.nonzero(agg >= 0)[0]
    a = agg[nodes]
    order = np.argsort(a, kind="stable")
    nodes, a = nodes[order], a[order]
    counts = np.bincount(a, minlength=n_agg)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(a.size) - start[a]
    smax = int(counts.max())
    W = np.zeros((n_agg, smax, b, m))
    W[a, pos] = Bn[nodes]
    W = W.reshape(n_agg, smax * b, m)
    Q = np.zeros_like(W)
    R = np.zeros((n_agg, m, m))
    for j in range(m):
        v = W[:, :, j].copy()
        norm0 = np.linalg.norm(v, axis=1)
        for _ in range(2):  # Gram–Schmidt twice is enough
            if j:
                coef = np.einsum("aik,ai->ak", Q[:, :, :j], v)
                R[:, :j, j] += coef
                v -= np.einsum("aik,ak->ai", Q[:, :, :j], coef)
        nv = np.linalg.norm(v, axis=1)
        keep = nv > _DROP_TOL * np.maximum(norm0, 1e-300)
        keep &= norm0 > 0
        R[:, j, j] = np.where(keep, nv, 0.0)
        Q[:, :, j] = np.where(keep[:, None], v / np.where(keep, nv, 1.0)[:, None], 0.0)
        # a dropped column keeps its coefficients on the earlier q's (B = QR to 1e-10); its row of R
        # is zero, so the coarse DOF carries no candidate (a "fixed" coarse DOF)
    tblocks[nodes] = Q.reshape(n_agg, smax, b, m)[a, pos]
    coarse_fixed = (np.abs(np.einsum("ajj->aj", R)) == 0).reshape(-1)
    return tblocks, R.reshape(n_agg * m, m), coarse_fixed


def _tentative_bsr(agg: np.ndarray, tblocks: np.ndarray, n_agg: int) -> sp.bsr_matrix:
    """T as BSR (b×6 blocks): block (i, agg[i]) = tblocks[i] for aggregated nodes i."""
    n, b, m = tblocks.shape
    nodes = np.nonzero(agg >= 0)[0]
    counts = np.zeros(n, np.int64)
    counts[nodes] = 1
    indptr = np.concatenate([[0], np.cumsum(counts)])
    return sp.bsr_matrix((tblocks[nodes], agg[nodes], indptr), shape=(n * b, n_agg * m))


def _numeric_level(Ab: sp.bsr_matrix, T: sp.bsr_matrix, coarse_fixed: np.ndarray):
    """Numeric part of one level: block-diagonal inverse, ρ(D⁻¹A), P = (I − ωD⁻¹A)T with
    ω = 4/(3ρ), and the Galerkin operator A_c = PᵀAP (BSR 6×6, unit diagonal on dropped coarse
    DOFs).  Returns (dinv (n,b,b), ρ, P (BSR b×6), A_c (BSR 6×6))."""
    dinv = _inv_blocks(_diag_blocks(Ab))
    Dinv = _blockdiag_bsr(dinv)
    rho = _lanczos_lmax(Ab, Dinv)
    omega = 4.0 / (3.0 * rho)
    P = _as_bsr(Ab @ T, T.blocksize)  # BSR products keep structurally zero blocks (stable pattern)
    prow = _block_rows(P)
    P.data[:] = np.einsum("kij,kjl->kil", dinv[prow], P.data) * (-omega)
    # + T, whose blocks (i, agg(i)) lie in the pattern of A T since every A_ii is present
    # (a sparse sum would drop blocks that happen to be zero and change the pattern)
    trow = _block_rows(T)
    nc = T.shape[1] // T.blocksize[1]
    keys = prow * nc + P.indices
    want = trow * nc + T.indices
    loc = np.searchsorted(keys, want)
    if want.size and (np.any(loc >= keys.size) or np.any(keys[np.minimum(loc, keys.size - 1)] != want)):
        raise RuntimeError("tentative prolongator block outside the pattern of A T")
    P.data[loc] += T.data
    Ac = _as_bsr(P.T @ (Ab @ P), (6, 6))
    if np.any(coarse_fixed):
        rows = _block_rows(Ac)
        on = np.nonzero(rows == Ac.indices)[0]
        fx = coarse_fixed.reshape(-1, 6)[rows[on]]  # (n_on, 6)
        idx = np.nonzero(fx)
        Ac.data[on[idx[0]], idx[1], idx[1]] += 1.0
        if on.size != Ac.shape[0] // 6:  # an aggregate without a diagonal block (cannot happen for b ≥ 1)
            raise RuntimeError("Galerkin operator lacks a diagonal block")
    return dinv, rho, P, Ac


def _coarse_inverse(Ab: sp.spmatrix) -> np.ndarray:
    """Dense inverse of the (symmetrised) coarsest operator, symmetrised again; the symmetric
    pseudo-inverse when the operator is singular (e.g. a floating body without Dirichlet
    conditions), detected by ‖A A⁻¹ − I‖_max > 1e-6 or a non-positive diagonal of A⁻¹.

    LU (``numpy.linalg.inv``) rather than Cholesky: on the shared 2-core machines SciPy's
    multithreaded OpenBLAS ``potrf`` was measured at 2.1 s for n = 756 under CPU contention
    (12 ms single-threaded), LU at 0.12–0.3 s; unloaded both take a few tens of ms."""
    Ad = Ab.toarray() if sp.issparse(Ab) else np.array(Ab, dtype=np.float64)
    Ad = 0.5 * (Ad + Ad.T)
    try:
        inv = np.linalg.inv(Ad)
        inv = 0.5 * (inv + inv.T)
        ok = bool(np.all(np.isfinite(inv))) and bool(np.all(np.diag(inv) > 0))
        ok = ok and float(np.abs(Ad @ inv - np.eye(Ad.shape[0])).max()) <= 1e-6
    except np.linalg.LinAlgError:
        ok = False
    return inv if ok else sla.pinvh(Ad)


def _check_matrix(A, n_dofs: int | None = None) -> sp.bsr_matrix:
    """Validate A (sparse, square, right size, finite, positive diagonal, symmetric) and return it
    as BSR 3×3.  Symmetry is tested with one random vector v: ‖Av − Aᵀv‖ ≤ 1e-10 max|diag A|
    ‖v‖₁/√n (≈ 1e-10 ‖Av‖), O(nnz) instead of forming A − Aᵀ."""
    if not sp.issparse(A):
        raise TypeError(f"A must be a scipy.sparse matrix (CSR), got {type(A).__name__}")
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"A must be square, got shape {A.shape}")
    if n_dofs is not None and A.shape[0] != n_dofs:
        raise ValueError(f"A has {A.shape[0]} rows but the hierarchy/coords need {n_dofs} (3 DOFs per node)")
    if A.shape[0] % 3:
        raise ValueError(f"A has {A.shape[0]} rows, not a multiple of 3 (3 DOFs per node)")
    Ab = _as_bsr(A, (3, 3))
    if not np.all(np.isfinite(Ab.data)):
        raise ValueError("A has non-finite entries (NaN or inf)")
    d = np.einsum("kii->ki", _diag_blocks(Ab)).reshape(-1)
    if np.any(d <= 0):
        i = int(np.nonzero(d <= 0)[0][0])
        raise ValueError(f"A has a non-positive diagonal entry at DOF {i} ({d[i]:g}): it is not symmetric positive definite (fixed DOFs need a positive diagonal, e.g. 1)")
    v = np.random.default_rng(12345).standard_normal(A.shape[0])
    Av, ATv = A @ v, A.T @ v
    scale = float(np.abs(d).max()) * float(np.abs(v).sum()) / math.sqrt(A.shape[0])
    gap = float(np.linalg.norm(Av - ATv))
    if gap > 1e-10 * scale:
        raise ValueError(f"A is not symmetric: ‖Av − Aᵀv‖ = {gap:.3g} for a random v (‖Av‖ = {float(np.linalg.norm(Av)):.3g})")
    return Ab


def _decoupled_dofs(Ab: sp.bsr_matrix) -> np.ndarray:
    """DOFs whose row has no non-zero off-diagonal entry."""
    b = Ab.blocksize[0]
    n = Ab.shape[0] // b
    rows = _block_rows(Ab)
    nz = Ab.data != 0  # (nnzb, b, b)
    nz = nz & ~((rows == Ab.indices)[:, None, None] & np.eye(b, dtype=bool))  # drop the diagonal
    hits = np.any(nz, axis=2)  # (nnzb, b): row c of the block has an off-diagonal non-zero
    idx = (rows[:, None] * b + np.arange(b)).ravel()
    return np.bincount(idx, weights=hits.ravel(), minlength=n * b) == 0


# ----------------------------------------------------------------------------------------
# Public API
def amg_setup(
    A: sp.spmatrix,
    coords,
    fixed=None,
    *,
    max_coarse: int = 500,
    strength: float | Sequence[float] = (0.05, 0.1),
    smoother: Smoother = "chebyshev",
    degree: int = 2,
    cheb_ratio: float = 30.0,
    max_levels: int = 10,
    dtype=None,
) -> AMGHierarchy:
    """Build an SA-AMG hierarchy for the elasticity matrix ``A`` (see the module docstring).

    A: ``scipy.sparse`` matrix, 3N×3N, symmetric, positive definite on the free DOFs, Dirichlet
    already applied (fixed rows/columns zero off the diagonal, positive diagonal).
    coords: (N,3) node positions (rest, or current for a deformed tangent: they only define the
    rigid-body modes).  fixed: optional (N,3) bool of fixed DOFs; by default the DOFs whose rows
    have no off-diagonal non-zero.  strength: θ of the strength of connection, one value or one
    per level (the last repeating; 0 keeps every non-zero block).  smoother: ``"chebyshev"``
    (degree ``degree`` on [λ_max/cheb_ratio, λ_max]) or ``"jacobi"`` (``degree`` damped
    block-Jacobi sweeps).  max_coarse: the coarsest level has at most this many DOFs (unless
    coarsening stalls or ``max_levels`` is reached).  dtype: dtype of the device arrays (default
    JAX's default float; float32 halves the memory traffic).

    Defaults measured on the clamped beam (PCG iterations to 1e-6 for the gravity load, base /
    r2 / r4): θ = (0.05, 0.1), Chebyshev degree 2, ratio 30, max_coarse 500 give 16 / 20 / 20.
    With θ = 0 the second coarsening is too aggressive (r2: 126 → 4 aggregates, 22 iterations);
    degree 3 saves ~20 % of the iterations for ~30 % more work per cycle; ratio 10–60 changes
    ±2 iterations; V(1,1) damped Jacobi needs ~1.8× the iterations.  Near-incompressible
    ν = 0.49: 34 / 46 iterations (base / r2).
    """
    X = np.asarray(coords, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"coords must have shape (N, 3), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("coords has non-finite entries")
    N = X.shape[0]
    Ab = _check_matrix(A, 3 * N)
    decoupled = _decoupled_dofs(Ab)
    if fixed is None:
        fixed_dofs = decoupled
    else:
        f = np.asarray(fixed)
        if f.shape != (N, 3):
            raise ValueError(f"fixed must be an (N, 3) = ({N}, 3) bool array, got shape {f.shape}")
        fixed_dofs = f.astype(bool).reshape(-1)
        bad = fixed_dofs & ~decoupled
        if np.any(bad):
            i = int(np.nonzero(bad)[0][0])
            raise ValueError(f"DOF {i} is marked fixed but its row of A has off-diagonal non-zeros: apply the Dirichlet conditions to A first (zero the rows/columns, unit diagonal)")
    if smoother not in ("chebyshev", "jacobi"):
        raise ValueError(f"unknown smoother {smoother!r}; use 'chebyshev' or 'jacobi'")
    if int(degree) < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    if not cheb_ratio > 1:
        raise ValueError(f"cheb_ratio must be > 1, got {cheb_ratio}")
    strength = tuple(float(t) for t in np.atleast_1d(np.asarray(strength, dtype=float)))
    if not strength or not all(0 <= t < 1 for t in strength):
        raise ValueError(f"strength must be a value or per-level values in [0, 1), got {strength}")
    if int(max_coarse) < 1 or int(max_levels) < 1:
        raise ValueError("max_coarse and max_levels must be >= 1")
    opts = AMGOptions(smoother=smoother, degree=int(degree), cheb_ratio=float(cheb_ratio), strength=strength, max_coarse=int(max_coarse), max_levels=int(max_levels))
    dtype = dtype or jnp.asarray(0.0).dtype

    B = rigid_body_modes(X, fixed_dofs.reshape(N, 3))
    fixed_k = fixed_dofs
    levels: list[AMGLevel] = []
    while Ab.shape[0] > opts.max_coarse and len(levels) < opts.max_levels - 1:
        b = Ab.blocksize[0]
        W = _connection_graph(Ab)
        theta = opts.strength[min(len(levels), len(opts.strength) - 1)]
        agg, n_agg = _aggregate(_filter(W, theta), W)
        if n_agg == 0 or 6 * n_agg >= Ab.shape[0]:
            break  # coarsening stalls: solve this level directly
        tblocks, Bc, coarse_fixed = _tentative(agg, n_agg, B, b)
        T = _tentative_bsr(agg, tblocks, n_agg)
        dinv, rho, P, Ac = _numeric_level(Ab, T, coarse_fixed)
        levels.append(_device_level(Ab, P, dinv, rho, agg, tblocks, coarse_fixed, fixed_k, dtype))
        Ab, B, fixed_k = Ac, Bc, coarse_fixed
    return AMGHierarchy(levels=tuple(levels), coarse_inv=jnp.asarray(_coarse_inverse(Ab), dtype), options=opts)


def _device_level(Ab, P, dinv, rho, agg, tblocks, coarse_fixed, fixed, dtype) -> AMGLevel:
    b = Ab.blocksize[0]
    return AMGLevel(
        A=block_operator(Ab, b, dtype=dtype),
        P=block_operator(P, (b, 6), fmt="ell", dtype=dtype),
        R=block_operator(P.T, (6, b), fmt="ell", dtype=dtype),
        dinv=jnp.asarray(np.transpose(dinv, (1, 2, 0)), dtype),
        lmax=jnp.asarray(_LMAX_SAFETY * rho, dtype),
        agg=jnp.asarray(agg, jnp.int32),
        tblocks=jnp.asarray(tblocks, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32),
        coarse_fixed=jnp.asarray(coarse_fixed),
        fixed=jnp.asarray(fixed),
    )


def amg_refresh(h: AMGHierarchy, A: sp.spmatrix, coords=None, *, mode: str = "full") -> AMGHierarchy:
    """Update ``h`` for a new matrix ``A`` with the same sparsity pattern (e.g. the next Newton
    iterate's tangent), keeping the aggregates.  The result has the same static structure and
    index arrays as ``h``, so every compiled function is reused.  Raises if ``A`` has non-zeros
    outside the pattern ``h`` was built for.

    ``mode="full"``: recompute block diagonals, ρ estimates, smoothed prolongators, Galerkin
    operators and the coarse inverse (with ``coords`` (N,3), e.g. the current positions of a
    deformed body, the tentative prolongators are also rebuilt from that configuration's
    rigid-body modes on the same aggregates; by default they are kept).
    ``mode="fine"``: only the finest level's operator, block-diagonal inverse and λ_max — the
    smoother follows A while P and the coarse operators stay those of the older matrix.  The cycle
    is still symmetric positive definite (the coarse correction P A_c⁻¹ Pᵀ is SPD for any SPD
    A_c, and the smoother is convergent for the new A); a few times cheaper, weaker when A has
    changed much.  The fixed DOFs are those of the setup."""
    if mode not in ("full", "fine"):
        raise ValueError(f"unknown refresh mode {mode!r}; use 'full' or 'fine'")
    if not h.levels:
        Ab = _check_matrix(A, int(h.coarse_inv.shape[0]))
        return dataclasses.replace(h, coarse_inv=jnp.asarray(_coarse_inverse(Ab), h.coarse_inv.dtype))
    n0 = h.levels[0].A.dense_shape[0]
    Ab = _check_matrix(A, n0)
    if mode == "fine":
        if coords is not None:
            raise ValueError("coords only enter the tentative prolongators: use mode='full' with coords")
        lv = h.levels[0]
        dinv = _inv_blocks(_diag_blocks(Ab))
        rho = _lanczos_lmax(Ab, _blockdiag_bsr(dinv))
        lv = dataclasses.replace(lv, A=_refill(lv.A, Ab), dinv=jnp.asarray(np.transpose(dinv, (1, 2, 0)), lv.dinv.dtype), lmax=jnp.asarray(_LMAX_SAFETY * rho, lv.lmax.dtype))
        return dataclasses.replace(h, levels=(lv,) + tuple(h.levels[1:]))
    B = None
    if coords is not None:
        X = np.asarray(coords, float)
        if X.shape != (n0 // 3, 3) or not np.all(np.isfinite(X)):
            raise ValueError(f"coords must be a finite ({n0 // 3}, 3) array, got shape {X.shape}")
        B = rigid_body_modes(X, np.asarray(h.levels[0].fixed).reshape(-1, 3))
    new_levels = []
    fixed_k = np.asarray(h.levels[0].fixed)
    for lv in h.levels:
        agg = np.asarray(lv.agg).astype(np.int64)
        n_agg = lv.P.shape[1]
        if B is None:
            tblocks, coarse_fixed = np.asarray(lv.tblocks, np.float64), np.asarray(lv.coarse_fixed)
        else:
            tblocks, B, coarse_fixed = _tentative(agg, n_agg, B, Ab.blocksize[0])
        T = _tentative_bsr(agg, tblocks, n_agg)
        dinv, rho, P, Ac = _numeric_level(Ab, T, coarse_fixed)
        dt = lv.dinv.dtype
        new_levels.append(
            dataclasses.replace(
                lv,
                A=_refill(lv.A, Ab),
                P=_refill(lv.P, P),
                R=_refill(lv.R, P.T),
                dinv=jnp.asarray(np.transpose(dinv, (1, 2, 0)), dt),
                lmax=jnp.asarray(_LMAX_SAFETY * rho, dt),
                tblocks=jnp.asarray(tblocks, lv.tblocks.dtype),
                coarse_fixed=jnp.asarray(coarse_fixed),
                fixed=jnp.asarray(fixed_k),
            )
        )
        Ab, fixed_k = Ac, coarse_fixed
    return dataclasses.replace(h, levels=tuple(new_levels), coarse_inv=jnp.asarray(_coarse_inverse(Ab), h.coarse_inv.dtype))


# ----------------------------------------------------------------------------------------
# V-cycle (pure JAX)
def _dinv_apply(dinv: jax.Array, R: jax.Array) -> jax.Array:
    """Block-diagonal solve in component-major layout: dinv (b, b, n), R (b, n) → D⁻¹R."""
    b = dinv.shape[0]
    return jnp.stack([sum(dinv[i, j] * R[j] for j in range(b)) for i in range(b)], axis=0)


def _smooth(lv: AMGLevel, opts: AMGOptions, B: jax.Array, X: jax.Array | None, want_residual: bool):
    """Apply the level's polynomial smoother to A X = B (component-major (b, n) arrays) from X
    (None: zero).  Returns (X, R = B − A X if want_residual else None).

    Chebyshev (Saad Alg. 12.1 on D⁻¹A, interval [a, c] = [λ_max/ratio, λ_max]):
    θ = (c+a)/2, δ = (c−a)/2, σ = θ/δ, ρ₀ = 1/σ, d₀ = D⁻¹r₀/θ; for k ≥ 0: x += d_k, r −= A d_k,
    ρ_{k+1} = 1/(2σ − ρ_k), d_{k+1} = ρ_{k+1}ρ_k d_k + (2ρ_{k+1}/δ) D⁻¹ r.
    Jacobi: x += ω_s D⁻¹ r, r −= A (ω_s D⁻¹ r), ω_s = 4/(3ρ)."""
    A = lv.A
    R = B if X is None else B - _mv(A, X)
    if opts.smoother == "jacobi":
        omega = 4.0 / (3.0 * (lv.lmax / _LMAX_SAFETY))
        for k in range(opts.degree):
            dX = omega * _dinv_apply(lv.dinv, R)
            X = dX if X is None else X + dX
            if k < opts.degree - 1 or want_residual:
                R = R - _mv(A, dX)
        return X, (R if want_residual else None)
    c = lv.lmax
    a = c / opts.cheb_ratio
    theta = 0.5 * (c + a)
    delta = 0.5 * (c - a)
    sigma = theta / delta
    rho = 1.0 / sigma
    D = _dinv_apply(lv.dinv, R) / theta
    for k in range(opts.degree):
        X = D if X is None else X + D
        if k < opts.degree - 1 or want_residual:
            R = R - _mv(A, D)
        if k < opts.degree - 1:
            rho_new = 1.0 / (2.0 * sigma - rho)
            D = (rho_new * rho) * D + (2.0 * rho_new / delta) * _dinv_apply(lv.dinv, R)
            rho = rho_new
    return X, (R if want_residual else None)


def _cycle(h: AMGHierarchy, k: int, B: jax.Array) -> jax.Array:
    if k == len(h.levels):
        b = B.shape[0]
        return _to_soa(h.coarse_inv @ _from_soa(B), b)
    lv = h.levels[k]
    X, R = _smooth(lv, h.options, B, None, True)
    Ec = _cycle(h, k + 1, _mv(lv.R, R))
    X = X + _mv(lv.P, Ec)
    X, _ = _smooth(lv, h.options, B, X, False)
    return X


def vcycle(h: AMGHierarchy, r: jax.Array) -> jax.Array:
    """One symmetric V(ν,ν) cycle from a zero initial guess, z = M⁻¹ r, M⁻¹ symmetric positive
    definite.  r: flat (3N,), or component-major (3, N) (returned in the same layout; cast to
    the hierarchy's dtype and back).  Jittable, usable in ``lax.while_loop``."""
    if h.levels:
        n, b = h.levels[0].A.dense_shape[0], h.levels[0].A.block[0]
    else:
        n, b = int(h.coarse_inv.shape[0]), 3
    dt = h.coarse_inv.dtype
    if r.shape == (b, n // b):  # component-major, the cycle's own layout
        return _cycle(h, 0, r.astype(dt)).astype(r.dtype)
    if r.shape != (n,):
        raise ValueError(f"vcycle: r has shape {tuple(r.shape)}, the hierarchy needs ({n},) (or ({b}, {n // b}) component-major)")
    return _from_soa(_cycle(h, 0, _to_soa(r.astype(dt), b))).astype(r.dtype)


def block_jacobi(A: sp.spmatrix, b: int = 3, dtype=None) -> Callable[[jax.Array], jax.Array]:
    """The block-Jacobi preconditioner r ↦ D⁻¹r (D the b×b block diagonal of A) as a jittable
    closure — the baseline AMG is compared with."""
    dinv = jnp.asarray(np.transpose(_inv_blocks(_diag_blocks(_as_bsr(A, (b, b)))), (1, 2, 0)), dtype or jnp.asarray(0.0).dtype)
    return lambda r: _from_soa(_dinv_apply(dinv, _to_soa(r, b)))


# ----------------------------------------------------------------------------------------
# Assembly helper (element matrices → Dirichlet-applied CSR), used by the tests and benchmarks
def assemble_block_csr(tets, Ke, n_nodes: int, fixed=None) -> sp.csr_matrix:
    """Assemble element matrices ``Ke`` (T, 12, 12), local DOF order 3a + c (corner a, component
    c), of tetrahedra ``tets`` (T, 4) into a 3N×3N CSR matrix, then apply
    homogeneous Dirichlet conditions on ``fixed`` ((N,3) bool or node indices): zero the rows and
    columns, unit diagonal.  The sparsity pattern is the mesh's node adjacency (3×3 blocks) with
    explicit zeros kept, so every tangent of the same mesh has the same pattern (what
    :func:`amg_refresh` needs) even where an entry happens to vanish."""
    tets = np.asarray(tets, np.int64)
    Ke = np.asarray(Ke, np.float64)
    T = tets.shape[0]
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"tets must have shape (T, 4), got {tets.shape}")
    if Ke.shape != (T, 12, 12):
        raise ValueError(f"Ke must have shape ({T}, 12, 12), got {Ke.shape}")
    if not np.all(np.isfinite(Ke)):
        raise ValueError("Ke has non-finite entries")
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(T, 12)
    r = np.repeat(dof, 12, axis=1).ravel()
    c = np.tile(dof, (1, 12)).ravel()
    n = 3 * int(n_nodes)
    A = sp.csr_matrix((Ke.ravel(), (r, c)), shape=(n, n))
    A.sum_duplicates()  # sorted indices; explicit zeros are kept, so the pattern is the mesh's
    if fixed is not None:
        f = np.asarray(fixed)
        if f.dtype == bool:
            if f.shape != (n_nodes, 3):
                raise ValueError(f"fixed must be (N, 3) bool or node indices, got shape {f.shape}")
            mask = f.reshape(-1)
        else:
            m = np.zeros((n_nodes, 3), bool)
            m[f.astype(np.int64)] = True
            mask = m.reshape(-1)
        rows = np.repeat(np.arange(n), np.diff(A.indptr))
        A.data[mask[rows] | mask[A.indices]] = 0.0  # zero the fixed rows and columns in place
        A.data[mask[rows] & (rows == A.indices)] = 1.0
    return A


def _linear_elastic_element_stiffness(grad_n, vol, mu, lam) -> np.ndarray:
    """Small-strain P1 element stiffness (T, 12, 12):
    K_{ai,bj} = V [μ (δ_ij ∇N_a·∇N_b + ∂_j N_a ∂_i N_b) + λ ∂_i N_a ∂_j N_b]
    (the Hessian of Σ_e V_e (μ ε:ε + λ/2 (tr ε)²) in the nodal displacements)."""
    g = np.asarray(grad_n, np.float64)
    V = np.asarray(vol, np.float64)
    mu = np.broadcast_to(np.asarray(mu, np.float64), V.shape)
    lam = np.broadcast_to(np.asarray(lam, np.float64), V.shape)
    gg = np.einsum("tak,tbk->tab", g, g)
    K = mu[:, None, None, None, None] * (gg[:, :, None, :, None] * np.eye(3)[None, None, :, None, :] + np.einsum("taj,tbi->taibj", g, g)) + lam[:, None, None, None, None] * np.einsum(
        "tai,tbj->taibj", g, g
    )
    return (K * V[:, None, None, None, None]).reshape(-1, 12, 12)
