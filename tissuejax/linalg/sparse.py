r"""Symmetric 3×3 block-sparse matrices over N nodes (assembled tangent stiffness).

A matrix K ∈ ℝ^{3N×3N} with DOF 3i + c (node i, component c) is stored as B 3×3 blocks
``values[b] = K[3 row[b] : 3 row[b]+3, 3 col[b] : 3 col[b]+3]`` [N/m] on a
:class:`BlockPattern` — the node pairs (i, j) that share an element, both (i, j) and (j, i),
plus every diagonal (i, i) — sorted by (row, col) (block CSR order).

Assembly.  An energy term with element connectivity ``conn`` (E, k) (entries −1: not a node,
e.g. a spring's anchor) supplies element Hessians H_e (E, 3k, 3k), row/column 3a + c for
local node a.  :func:`make_pattern` maps every local block (a, b) of every element to its
block slot once on the host; :func:`assemble` then sums

    K_{ij} = Σ_e Σ_{a,b : conn[e,a]=i, conn[e,b]=j} H_e[3a:3a+3, 3b:3b+3]

with one scatter-add per term (slot −1 entries go to a dummy slot B that is dropped).
All array code (:func:`assemble`, :func:`matvec`, :func:`diagonal_blocks`,
:func:`apply_dirichlet`) is jittable, vmappable and differentiable; pattern construction,
:func:`to_scipy` and :func:`node_coloring` run on the host (NumPy/SciPy).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..math import materialize as _materialize  # keeps a value a buffer in XLA (a one-row scatter is not fused)

__all__ = [
    "BlockPattern",
    "make_pattern",
    "assemble",
    "matvec",
    "operator",
    "Operator",
    "ElementBlocks",
    "element_block_diagonal",
    "element_block_product",
    "diagonal_blocks",
    "apply_dirichlet",
    "to_scipy",
    "node_coloring",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class BlockPattern:
    """Sparsity pattern of a symmetric 3×3 block matrix over ``n_nodes`` nodes.

    row (B,) int32 block rows, sorted (ties by column); col (B,) int32 block columns;
    diag (N,) int32 slot of each node's diagonal block (always present); mirror (B,) int32
    slot of the transposed block (col[b], row[b]).  The pattern is structurally symmetric:
    (i, j) is a block iff (j, i) is.  ``layout``: the pattern in the fast product format of
    the AMG level operators (:class:`tissuejax.linalg.amg.BlockOp`, block-DIA for a banded
    node order, sliced block-ELL otherwise) whose ``values`` hold the slot of each stored 3×3
    block (B: zero padding), for :func:`operator`.
    Arrays are PyTree leaves; ``n_nodes`` = N and ``n_blocks`` = B are static.
    """

    row: jax.Array
    col: jax.Array
    diag: jax.Array
    mirror: jax.Array
    layout: Any
    n_nodes: int = dataclasses.field(metadata=dict(static=True))
    n_blocks: int = dataclasses.field(metadata=dict(static=True))


def _pairs(conn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (E,k) conn: rows a[e, i, j] = conn[e, i], cols b[e, i, j] = conn[e, j] (E,k,k)
    and the mask of pairs whose two entries are nodes."""
    E, k = conn.shape
    a = np.broadcast_to(conn[:, :, None], (E, k, k))
    b = np.broadcast_to(conn[:, None, :], (E, k, k))
    return a, b, (a >= 0) & (b >= 0)


def make_pattern(n_nodes: int, conns: Sequence[np.ndarray]) -> tuple[BlockPattern, tuple[jax.Array, ...]]:
    """Build the block pattern of all element connectivities ``conns`` (host, NumPy).

    Each conn is an integer (E_k, k_k) array of node indices in 0..N−1, or −1 for "not a
    node" (ignored: e.g. spring anchors).  Returns ``(pattern, slots)`` with ``slots[k]``
    (E_k, k_k, k_k) int32: the block slot of local block (a, b) of element e, or B (a dummy
    slot, dropped by :func:`assemble`) where conn[e, a] or conn[e, b] is −1.
    """
    N = int(n_nodes)
    if N < 1:
        raise ValueError(f"n_nodes must be >= 1, got {n_nodes}")
    if isinstance(conns, np.ndarray) or hasattr(conns, "shape"):
        raise TypeError("conns must be a sequence of (E, k) connectivity arrays, e.g. [body.tets]; wrap a single array in a list")
    checked = []
    for t, c in enumerate(conns):
        c = np.asarray(c)
        if c.ndim != 2 or not np.issubdtype(c.dtype, np.integer):
            raise ValueError(f"conns[{t}] must be an integer (E, k) array, got dtype {c.dtype} and shape {c.shape}")
        if c.size and (c.min() < -1 or c.max() >= N):
            raise ValueError(f"conns[{t}] has node indices outside -1..{N - 1} (min {c.min()}, max {c.max()})")
        checked.append(c.astype(np.int64))
    keys = [np.arange(N, dtype=np.int64) * (N + 1)]  # every diagonal block
    for c in checked:
        a, b, ok = _pairs(c)
        keys.append((a * N + b)[ok])
    uk = np.unique(np.concatenate(keys))
    B = int(uk.size)
    row = (uk // N).astype(np.int32)
    col = (uk % N).astype(np.int32)
    diag = np.searchsorted(uk, np.arange(N, dtype=np.int64) * (N + 1)).astype(np.int32)
    mirror = np.searchsorted(uk, col.astype(np.int64) * N + row).astype(np.int32)
    slots = []
    for c in checked:
        a, b, ok = _pairs(c)
        s = np.where(ok, np.searchsorted(uk, np.where(ok, a * N + b, 0)), B)
        slots.append(jnp.asarray(s.astype(np.int32)))
    pattern = BlockPattern(row=jnp.asarray(row), col=jnp.asarray(col), diag=jnp.asarray(diag), mirror=jnp.asarray(mirror), layout=_layout(N, row, col), n_nodes=N, n_blocks=B)
    return pattern, tuple(slots)


def _layout(N: int, row: np.ndarray, col: np.ndarray):
    """The :class:`~tissuejax.linalg.amg.BlockOp` layout of the block pattern (row, col),
    with slot maps as values.  The layout is built by :func:`~tissuejax.linalg.amg.block_operator`
    (which picks block-DIA or sliced block-ELL) from a matrix whose scalar entry (b, c, d) holds
    9b + 3c + d + 1, so each stored scalar names its source (0: padding); every stored 3×3
    block must be one whole pattern block or padding, and ``values`` become the slot of each
    stored block (B: padding): (n_diag, N) for block-DIA, (n_q, K_q) per ELL bucket."""
    import scipy.sparse as sp

    from . import amg

    B = row.size
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row, minlength=N))]).astype(np.int64)
    code = (np.arange(9 * B, dtype=np.float64) + 1.0).reshape(B, 3, 3)
    op = amg.block_operator(sp.bsr_matrix((code, col.astype(np.int64), indptr), shape=(3 * N, 3 * N)), 3, dtype=np.float64)
    maps = []
    for v in op.values:
        v = np.asarray(v)
        # back to (…, 3, 3) blocks: DIA (3, 3, D, N) → (D, N, 3, 3); ELL (n, 3, 3K) → (n, K, 3, 3)
        blk = np.transpose(v, (2, 3, 0, 1)) if op.fmt == "dia" else np.transpose(v.reshape(v.shape[0], 3, -1, 3), (0, 2, 1, 3))
        code_of = np.rint(blk).astype(np.int64)
        slot = np.where(code_of[..., 0, 0] > 0, (code_of[..., 0, 0] - 1) // 9, B)
        want = np.where((slot < B)[..., None, None], 9 * slot[..., None, None] + 3 * np.arange(3)[:, None] + np.arange(3) + 1, 0)
        if not (np.array_equal(code_of, blk) and np.array_equal(code_of, want)):
            raise ValueError("internal: the product layout of the block pattern does not hold whole 3x3 blocks (or float64 is off)")
        maps.append(jnp.asarray(slot.astype(np.int32)))
    return dataclasses.replace(op, values=tuple(maps))


def _check_values(pattern: BlockPattern, values) -> None:
    if values.shape != (pattern.n_blocks, 3, 3):
        raise ValueError(f"values must have shape ({pattern.n_blocks}, 3, 3) (one 3x3 block per pattern slot), got {tuple(values.shape)}")


def _check_vector(pattern: BlockPattern, v, name: str = "v") -> None:
    if v.shape != (pattern.n_nodes, 3):
        raise ValueError(f"{name} must have shape ({pattern.n_nodes}, 3) (one 3-vector per node), got {tuple(v.shape)}")


def assemble(pattern: BlockPattern, slots, blocks, diag=None) -> jax.Array:
    """Sum element blocks into block values (B,3,3) [N/m].

    ``slots`` / ``blocks``: sequences (one entry per term, matching :func:`make_pattern`'s
    conns; a single array is accepted for one term) of slot arrays (E_k, k, k) and element
    Hessians (E_k, 3k, 3k) with rows/columns 3a + c.  values[s] = Σ H_e[3a:3a+3, 3b:3b+3]
    over all (e, a, b) with slots[e, a, b] = s (dummy slot B dropped).
    ``diag``: optional (N,3) (added to the diagonal entries, e.g. lumped masses m_i/h²) or
    (N,3,3) (added to the diagonal blocks).

    The element Hessians are taken as symmetric: only their k(k+1)/2 blocks (a ≤ b) are
    scatter-added, the diagonal ones (a = b) into D and the others into O, and
        values[s] = D[s] + O[s] + O[mirror[s]]ᵀ
    (an off-diagonal block (a, b) lands on the slot of (conn[a], conn[b]), which may be the
    lower or the upper one; its transpose belongs to the mirror slot).  This halves the
    scatter — the cost of the assembly on CPU (measured 3.4 vs 7 ms at r2) — and the result
    is exactly symmetric.

    Under ``jax.vmap`` over the blocks (and diag) the sum has its own batching rule, a scatter
    with the batch as the trailing axis of every update (:func:`_assemble_batched`); it is
    differentiable to any order through the plain sum (:func:`_assembler`).
    """
    if not isinstance(slots, (list, tuple)):
        slots, blocks = (slots,), (blocks,)
    if not isinstance(blocks, (list, tuple)) or len(blocks) != len(slots):
        raise ValueError(f"assemble needs one block array per slot array; got {len(slots)} slot arrays and {len(blocks) if isinstance(blocks, (list, tuple)) else 'a non-sequence of'} block arrays")
    if not slots and diag is None:
        raise ValueError("assemble needs at least one (slots, blocks) term or a diag")
    dtypes = [b.dtype for b in blocks] + ([jnp.asarray(diag).dtype] if diag is not None else [])
    dtype = jnp.result_type(*dtypes)
    for t, (s, h) in enumerate(zip(slots, blocks)):
        if s.ndim != 3 or s.shape[1] != s.shape[2]:
            raise ValueError(f"slots[{t}] must have shape (E, k, k), got {tuple(s.shape)}")
        E, k = s.shape[0], s.shape[1]
        if h.shape != (E, 3 * k, 3 * k):
            raise ValueError(f"blocks[{t}] must have shape ({E}, {3 * k}, {3 * k}) to match slots[{t}] {tuple(s.shape)}, got {tuple(h.shape)}")
    d = None
    if diag is not None:
        d = jnp.asarray(diag, dtype)
        N = pattern.n_nodes
        if d.shape == (N, 3):
            d = d[:, :, None] * jnp.eye(3, dtype=dtype)
        elif d.shape != (N, 3, 3):
            raise ValueError(f"diag must have shape ({N}, 3) or ({N}, 3, 3), got {tuple(d.shape)}")
    fn = _assembler(pattern.n_blocks)
    return fn(pattern.mirror, pattern.diag, tuple(slots), tuple(h.astype(dtype) for h in blocks), d)


def _assemble_plain(nb: int, mirror, diag_slot, slots, blocks, d) -> jax.Array:
    """:func:`assemble`'s sum for one matrix (arguments checked, blocks and d in one dtype)."""
    dtype = blocks[0].dtype if blocks else d.dtype
    values = jnp.zeros((nb, 3, 3), dtype)
    offd = None
    for s, h in zip(slots, blocks):
        E, k = s.shape[0], s.shape[1]
        hb = jnp.transpose(h.reshape(E, k, 3, k, 3), (0, 1, 3, 2, 4)).reshape(E, k * k, 3, 3)
        sf = s.reshape(E, k * k)
        for acc, pick in _picks(k):
            # keep the updates a buffer: XLA's CPU scatter is a serial loop, and fusing the
            # element Hessian computation into it (which it does under a joint jit) is ~3x slower
            blk = _materialize(hb[:, pick].reshape(-1, 3, 3))
            tgt = sf[:, pick].reshape(-1)
            # slot B (anchors / padding) is out of bounds: mode="drop" discards it
            if acc == "d":
                values = values.at[tgt].add(blk, mode="drop")
            else:
                offd = (jnp.zeros_like(values) if offd is None else offd).at[tgt].add(blk, mode="drop")
    if offd is not None:
        values = values + offd + jnp.swapaxes(offd[mirror], -1, -2)
    if d is not None:
        values = values.at[diag_slot].add(d, unique_indices=True)
    return values


def _assemble_batched(nb: int, mirror, diag_slot, slots, blocks, d) -> jax.Array:
    """:func:`_assemble_plain` for a batch of m matrices on one pattern — blocks (m, E, 3k, 3k),
    d (m, N, 3, 3) or None → (m, B, 3, 3) — scattered with the batch as the trailing axis of
    every update, so each update is one contiguous 9m-value window.  ``jax.vmap`` of the plain
    sum scatters m·E·k² separate 3×3 windows instead: on the 405-node slab (1,536 tets) over 8
    members, 430–740 µs per member against 120–250 µs unbatched and 200–270 µs here."""
    m = blocks[0].shape[0] if blocks else d.shape[0]
    dtype = blocks[0].dtype if blocks else d.dtype
    values = jnp.zeros((nb, 3, 3, m), dtype)
    offd = None
    for s, h in zip(slots, blocks):
        E, k = s.shape[0], s.shape[1]
        hb = jnp.transpose(h.reshape(m, E, k, 3, k, 3), (1, 2, 4, 3, 5, 0)).reshape(E, k * k, 3, 3, m)
        sf = s.reshape(E, k * k)
        for acc, pick in _picks(k):
            blk = _materialize(hb[:, pick].reshape(-1, 3, 3, m))
            tgt = sf[:, pick].reshape(-1)
            if acc == "d":
                values = values.at[tgt].add(blk, mode="drop")
            else:
                offd = (jnp.zeros_like(values) if offd is None else offd).at[tgt].add(blk, mode="drop")
    if offd is not None:
        values = values + offd + jnp.swapaxes(offd[mirror], 1, 2)
    if d is not None:
        values = values.at[diag_slot].add(jnp.moveaxis(d, 0, -1), unique_indices=True)
    return jnp.moveaxis(values, -1, 0)


def _picks(k: int) -> list[tuple[str, np.ndarray]]:
    """The local blocks (a, b) of a k-node element that are scatter-added: the diagonal ones
    ("d", a = b) and the upper ones ("o", a < b), as flat indices a·k + b."""
    iu, ju = np.triu_indices(k, 1)
    return [(acc, pick) for acc, pick in (("d", np.arange(k) * (k + 1)), ("o", iu * k + ju)) if pick.size]


@functools.lru_cache(maxsize=None)
def _assembler(nb: int):
    """(mirror, diag slots, slots, blocks, d) ↦ :func:`_assemble_plain`, with its own batching
    rule (:func:`_assemble_batched`: a vmapped chunk of Newton solves on one pattern; any other
    batching — a batched pattern or slot array — vmaps the plain sum) and a JVP rule through the
    plain sum, which is linear in (blocks, d), so derivatives of every order use JAX's own
    transposable rules (``custom_vmap`` alone is not reverse-differentiable)."""

    @jax.custom_batching.custom_vmap
    def summed(mirror, diag_slot, slots, blocks, d):
        return _assemble_plain(nb, mirror, diag_slot, slots, blocks, d)

    @summed.def_vmap
    def _rule(axis_size, in_batched, mirror, diag_slot, slots, blocks, d):
        mb, db, sb, bb, ddb = in_batched
        if mb or db or any(sb):

            def full(a, b):
                return a if b else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))

            args = jax.tree.map(full, (mirror, diag_slot, slots, blocks, d), in_batched)
            return jax.vmap(lambda *a: _assemble_plain(nb, *a))(*args), True
        blocks = tuple(h if b else jnp.broadcast_to(h, (axis_size,) + h.shape) for h, b in zip(blocks, bb))
        if d is not None and not ddb:
            d = jnp.broadcast_to(d, (axis_size,) + d.shape)
        return _assemble_batched(nb, mirror, diag_slot, slots, blocks, d), True

    @jax.custom_jvp
    def f(mirror, diag_slot, slots, blocks, d):
        return summed(mirror, diag_slot, slots, blocks, d)

    @f.defjvp
    def _jvp(primals, tangents):
        mirror, diag_slot, slots, blocks, d = primals
        _, _, _, dblocks, dd = tangents
        return f(*primals), _assemble_plain(nb, mirror, diag_slot, slots, dblocks, dd)

    return f


def matvec(pattern: BlockPattern, values, v) -> jax.Array:
    """y = K v, (N,3): y_i = Σ_{b : row[b] = i} values[b] v_{col[b]} (gather, 3×3 products,
    sorted segment sum)."""
    _check_values(pattern, values)
    _check_vector(pattern, v)
    vc = v[pattern.col].astype(jnp.result_type(values.dtype, v.dtype))
    prod = values[:, :, 0] * vc[:, None, 0] + values[:, :, 1] * vc[:, None, 1] + values[:, :, 2] * vc[:, None, 2]
    return jax.ops.segment_sum(prod, pattern.row, num_segments=pattern.n_nodes, indices_are_sorted=True)


class ElementBlocks(NamedTuple):
    """Element Hessian blocks whose connectivity is data, not pattern: the contact pairs of a
    step (:mod:`tissuejax.collision.contact`), found anew at every configuration.

    ``conn`` (C, k) int32 node ids (−1: an unused row of a fixed-capacity buffer; such rows must
    have zero blocks), ``blocks`` (C, 3k, 3k) [N/m], row/column 3a + c for local node a, and
    ``free`` (N, 3) 1.0 on free DOFs, 0.0 on prescribed ones (Dirichlet elimination, as
    :func:`apply_dirichlet`).  Their node-diagonal 3×3 blocks go into the assembled values
    (:func:`element_block_diagonal`, so every preconditioner sees them); the off-diagonal rest
    is applied by :func:`element_block_product` inside :class:`Operator`."""

    conn: jax.Array
    blocks: jax.Array
    free: jax.Array


def element_block_diagonal(n_nodes: int, eb: ElementBlocks) -> jax.Array:
    """Σ over elements of the node-diagonal blocks H_e[3a:3a+3, 3a:3a+3] at node conn[e, a]:
    (N, 3, 3) [N/m], with the Dirichlet rows and columns of prescribed DOFs zeroed (the
    assembled values put 1 on their diagonal)."""
    C, k = eb.conn.shape
    H = eb.blocks.reshape(C, k, 3, k, 3)
    d = jnp.stack([H[:, a, :, a, :] for a in range(k)], axis=1)  # (C, k, 3, 3)
    valid = eb.conn >= 0
    d = jnp.where(valid[..., None, None], d, 0.0)
    out = jnp.zeros((n_nodes, 3, 3), eb.blocks.dtype).at[jnp.where(valid, eb.conn, 0)].add(d)
    return out * eb.free[:, :, None] * eb.free[:, None, :]


def element_block_product(eb: ElementBlocks, v: jax.Array) -> jax.Array:
    """(Σ_e off-diagonal node blocks of H_e) v for v (N, 3): the part of the element blocks
    that :func:`element_block_diagonal` leaves out, gathered, multiplied and scatter-added over
    the C rows; prescribed DOFs masked on both sides."""
    C, k = eb.conn.shape
    valid = eb.conn >= 0
    idx = jnp.where(valid, eb.conn, 0)
    vf = v * eb.free
    ve = jnp.where(valid[..., None], vf[idx], 0.0).reshape(C, 3 * k)
    off = 1.0 - jnp.kron(jnp.eye(k, dtype=eb.blocks.dtype), jnp.ones((3, 3), eb.blocks.dtype))
    y = jnp.einsum("cij,cj->ci", eb.blocks * off, ve).reshape(C, k, 3)
    y = jnp.where(valid[..., None], y, 0.0)
    return jnp.zeros_like(v).at[idx].add(y) * eb.free


class Operator:
    """K as a product for many right-hand sides with the same values (see :func:`operator`):
    ``op(v)`` for node-major (N,3) vectors, ``op.components(u)`` for component-major (3,N)
    vectors u[c, i] = v[i, c] (the layout in which block-DIA reads contiguous rows; CG runs in
    it, :func:`tissuejax.solvers.newton.minimize`).  ``extra``: :class:`ElementBlocks` whose
    off-diagonal part is added to every product (their diagonal is already in the values), or
    functions v (N,3) ↦ (N,3) added as they are (an exact Hessian–vector product)."""

    def __init__(self, pattern: BlockPattern, op: Any, dtype, extra: tuple = ()):
        self.pattern, self.op, self.dtype, self.extra = pattern, op, dtype, tuple(extra)

    def with_extra(self, extra: Sequence[ElementBlocks]) -> "Operator":
        """The same product plus the off-diagonal parts of ``extra``."""
        return Operator(self.pattern, self.op, self.dtype, self.extra + tuple(extra))

    def _extra(self, v: jax.Array) -> jax.Array:
        y = jnp.zeros_like(v)
        for eb in self.extra:
            y = y + (eb(v) if callable(eb) else element_block_product(eb, v))
        return y

    def __call__(self, v: jax.Array) -> jax.Array:
        from . import amg

        _check_vector(self.pattern, v)
        v = v.astype(jnp.result_type(self.dtype, v.dtype))
        y = amg.block_matvec(self.op, v.reshape(-1)).reshape(v.shape)
        return y + self._extra(v) if self.extra else y

    def components(self, u: jax.Array) -> jax.Array:
        from . import amg

        if u.shape != (3, self.pattern.n_nodes):
            raise ValueError(f"u must have shape (3, {self.pattern.n_nodes}) (component-major), got {tuple(u.shape)}")
        u = u.astype(jnp.result_type(self.dtype, u.dtype))
        y = amg.block_matvec(self.op, u)
        return y + self._extra(u.T).T if self.extra else y


def operator(pattern: BlockPattern, values) -> Operator:
    r"""v ↦ K v for many products with the same ``values`` (an iterative solve): an
    :class:`Operator` (``op(v)`` on (N,3), ``op.components(u)`` on (3,N)).

    The blocks are gathered once into ``pattern.layout`` (the AMG operators' product format,
    :func:`tissuejax.linalg.amg.block_matvec`: block-DIA, a sum of statically shifted slices
    with no gather, when the node order is banded; sliced block-ELL otherwise), so no product
    runs the serial scatter of XLA's CPU segment sum (:func:`matvec`).  Measured on the 405-node
    slab (4,797 blocks, block-DIA holding 1.27× the blocks, float64, one core): 13 µs (node-major)
    and 7 µs (component-major) against 48 µs per product.  Same value as :func:`matvec` up to
    summation order; jittable, vmappable and differentiable."""
    _check_values(pattern, values)
    padded = jnp.concatenate([values, jnp.zeros((1, 3, 3), values.dtype)])  # slot B: padding
    lay = pattern.layout
    if lay.fmt == "dia":  # (D, N) slots → (3, 3, D, N)
        vals = tuple(jnp.transpose(padded[m], (2, 3, 0, 1)) for m in lay.values)
    else:  # (n_q, K) slots → (n_q, 3, 3K)
        vals = tuple(jnp.transpose(padded[m], (0, 2, 1, 3)).reshape(m.shape[0], 3, 3 * m.shape[1]) for m in lay.values)
    return Operator(pattern, dataclasses.replace(lay, values=tuple(_materialize(v) for v in vals)), values.dtype)


def diagonal_blocks(pattern: BlockPattern, values) -> jax.Array:
    """The N diagonal blocks K_ii (N,3,3) (for block-Jacobi and SOR)."""
    _check_values(pattern, values)
    return values[pattern.diag]


def apply_dirichlet(pattern: BlockPattern, values, fixed) -> jax.Array:
    """Eliminate prescribed DOFs symmetrically: zero the rows and columns of every DOF with
    ``fixed`` (N,3) bool (or (N,) for whole nodes) True and set its diagonal entry to 1.

    The result is the identity on the fixed DOFs and K restricted to the free DOFs elsewhere,
    so it stays symmetric (and SPD on the free subspace when K is); solve K' u = r with
    r = 0 on fixed DOFs for a zero increment there."""
    _check_values(pattern, values)
    fixed = jnp.asarray(fixed, bool)
    N = pattern.n_nodes
    if fixed.shape == (N,):
        fixed = jnp.broadcast_to(fixed[:, None], (N, 3))
    if fixed.shape != (N, 3):
        raise ValueError(f"fixed must have shape ({N}, 3) or ({N},), got {tuple(fixed.shape)}")
    fr = fixed[pattern.row]  # (B,3): row DOFs fixed
    fc = fixed[pattern.col]
    keep = ~fr[:, :, None] & ~fc[:, None, :]
    out = jnp.where(keep, values, jnp.zeros((), values.dtype))
    ones = (pattern.row == pattern.col)[:, None, None] & fr[:, :, None] & jnp.eye(3, dtype=bool)
    return jnp.where(ones, jnp.ones((), values.dtype), out)


def to_scipy(pattern: BlockPattern, values):
    """The 3N×3N matrix as ``scipy.sparse.csr_matrix`` (host copy; DOF 3i + c)."""
    import scipy.sparse as sp

    _check_values(pattern, values)
    row = np.asarray(pattern.row)
    col = np.asarray(pattern.col)
    vals = np.asarray(values)
    N = pattern.n_nodes
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row, minlength=N))]).astype(np.int64)
    return sp.bsr_matrix((vals, col.astype(np.int64), indptr), shape=(3 * N, 3 * N)).tocsr()


def node_coloring(pattern: BlockPattern) -> np.ndarray:
    """Greedy distance-1 colouring of the node graph (host): colour[i] is the smallest
    colour not used by an earlier neighbour j (a block (i, j), j ≠ i), so no two nodes that
    share a block have the same colour — the nodes of one colour can be relaxed
    simultaneously in multicolour SOR.  Returns (N,) int colours 0..C−1."""
    row = np.asarray(pattern.row)
    col = np.asarray(pattern.col)
    N = pattern.n_nodes
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row, minlength=N))])
    colour = np.full(N, -1, dtype=np.int64)
    cols = col.tolist()
    ptr = indptr.tolist()
    out = colour.tolist()
    for i in range(N):
        used = {out[j] for j in cols[ptr[i] : ptr[i + 1]] if j != i}
        c = 0
        while c in used:
            c += 1
        out[i] = c
    return np.asarray(out, dtype=np.int64)
