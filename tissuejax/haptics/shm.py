r"""Shared-memory channels between the haptic process and the physics process (plain NumPy;
no JAX, no locks: the 1 kHz tick never blocks).

Seqlock (:class:`SeqLock`)
    one writer, any number of readers, over a fixed float64 payload.  Word 0 is a sequence
    counter c (int64).  The writer sets c ← c + 1 (odd: "writing"), copies the payload, sets
    c ← c + 1 (even: "stable").  A reader loads c₁, skips if c₁ is odd, copies the payload,
    loads c₂ and accepts the copy only if c₂ = c₁; otherwise it retries (a bounded number of
    times: the haptic side then keeps the previous snapshot for one more tick, it never
    waits).  Aligned 8-byte loads/stores are single instructions on x86-64 and aarch64, and
    the counter/payload accesses are separate interpreter calls, so neither the compiler nor
    (on x86-TSO, where loads are not reordered with loads nor stores with stores) the CPU can
    move a payload access across a counter access.  On weakly ordered CPUs (aarch64) this
    relies on the barriers in the interpreter's own atomics; see ARCHITECTURE "known limits".

Layout of the shared block (bytes; all words 8-byte aligned)
    ``[0, 64)``     control, int64[4]: state (0 starting, 1 running, 2 stop), physics pid,
                    physics steps done, spare; float64[4] at 32: t₀ (perf_counter of the haptic
                    loop's start, a CLOCK_MONOTONIC reading shared by both processes), spare
    ``[64, 104)``   position seqlock: counter + float64[4] (x_h (3,) [m], perf_counter time [s])
    ``[104, ...)``  snapshot seqlock: counter + float64[17 + 5 M] (M = plane capacity):

        0 kind (0 plane, 1 sphere, 2 topological)   1 seq   2 t_phys [s]   3 t_wall [s]
        4 k [N/m]   5 rate [Hz]   6–8 x_ref [m]   9–11 f_ref [N]
        12–14 plane n / sphere o [m]   15 plane a [m] / sphere r [m]   16 m (planes used)
        17 … 17+3M   topological normals (M,3) row-major;  then d (M,) [m];  then facet ids (M,)

:func:`pack_snapshot` / :func:`unpack_snapshot` convert between the immutable snapshot
objects of :mod:`.local` and this layout (the haptic side rebuilds an object only when the
counter changed).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SeqLock", "Channels", "pack_snapshot", "unpack_snapshot", "snapshot_words", "block_size", "DEFAULT_PLANES", "STARTING", "RUNNING", "STOP"]

STARTING, RUNNING, STOP = 0, 1, 2
DEFAULT_PLANES = 64  # capacity of the topological model (a facet's one-ring on a triangle mesh has ~13)
_HEADER = 17
_KINDS = {"plane": 0, "sphere": 1, "topological": 2}
_CTRL = 64
_POS_WORDS = 4
_POS_OFF = _CTRL
_SNAP_OFF = _POS_OFF + 8 * (1 + _POS_WORDS)


def snapshot_words(planes: int) -> int:
    """Float64 words of a snapshot payload with capacity ``planes``."""
    return _HEADER + 5 * int(planes)


def block_size(planes: int = DEFAULT_PLANES) -> int:
    """Bytes of the whole shared block (module docstring)."""
    return _SNAP_OFF + 8 * (1 + snapshot_words(planes))


class SeqLock:
    """A single-writer seqlock over ``n`` float64 words at byte ``offset`` of ``buf`` (module
    docstring).  ``write(values)`` (writer only); ``read(out, n)`` → the (even) counter of a
    consistent copy of the first n words into ``out``, or −1 when ``tries`` attempts all
    collided with a write; ``version()`` the current counter (cheap change test)."""

    def __init__(self, buf, offset: int, n: int):
        self._ctr = np.ndarray((1,), np.int64, buf, offset)
        self._data = np.ndarray((n,), np.float64, buf, offset + 8)
        self.n = int(n)

    def release(self) -> None:
        """Drop the views into the buffer (needed before the shared memory can be closed)."""
        self._ctr = self._data = None

    def version(self) -> int:
        return int(self._ctr[0])

    def write(self, values: np.ndarray) -> int:
        ctr, data = self._ctr, self._data
        c = int(ctr[0])
        ctr[0] = c + 1
        m = len(values)
        data[:m] = values
        ctr[0] = c + 2
        return c + 2

    def read(self, out: np.ndarray, n: int | None = None, tries: int = 4) -> int:
        ctr, data = self._ctr, self._data
        n = self.n if n is None else int(n)
        for _ in range(tries):
            c1 = int(ctr[0])
            if c1 & 1:
                continue
            out[:n] = data[:n]
            if int(ctr[0]) == c1:
                return c1
        return -1


class Channels:
    """Views of one shared block: ``control`` int64[4], ``t0`` float64 view, ``position``
    and ``snapshot`` seqlocks (module docstring).  ``planes`` is the topological capacity."""

    def __init__(self, buf, planes: int = DEFAULT_PLANES):
        self.planes = int(planes)
        self.control = np.ndarray((4,), np.int64, buf, 0)
        self.times = np.ndarray((4,), np.float64, buf, 32)
        self.position = SeqLock(buf, _POS_OFF, _POS_WORDS)
        self.snapshot = SeqLock(buf, _SNAP_OFF, snapshot_words(planes))

    def release(self) -> None:
        self.position.release()
        self.snapshot.release()
        self.control = self.times = None


def pack_snapshot(snap, out: np.ndarray, planes: int) -> int:
    """Write ``snap`` into ``out`` (≥ :func:`snapshot_words` (planes) words); returns the number
    of words used (the reader copies only those).  Raises ValueError when a topological
    model has more planes than the capacity."""
    out[0] = _KINDS[snap.kind]
    out[1] = snap.seq
    out[2] = snap.t_phys
    out[3] = snap.t_wall
    out[4] = snap.k
    out[5] = snap.rate
    out[6:9] = snap.x_ref
    out[9:12] = snap.f_ref
    if snap.kind == "plane":
        out[12:15] = snap.n
        out[15] = snap.a
        out[16] = 0
        return _HEADER
    if snap.kind == "sphere":
        out[12:15] = snap.o
        out[15] = snap.r
        out[16] = 0
        return _HEADER
    m = int(snap.normals.shape[0])
    if m > planes:
        raise ValueError(f"the topological local model has {m} planes, more than the shared-memory capacity {planes}; raise LoopOptions.max_planes")
    out[12:16] = 0.0
    out[16] = m
    M = int(planes)
    out[_HEADER : _HEADER + 3 * m] = snap.normals.reshape(-1)
    out[_HEADER + 3 * M : _HEADER + 3 * M + m] = snap.d
    out[_HEADER + 4 * M : _HEADER + 4 * M + m] = snap.facets
    return _HEADER + 5 * M if m else _HEADER


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def unpack_snapshot(buf: np.ndarray, planes: int):
    """The immutable snapshot object stored in ``buf`` (a private copy of the payload: the
    arrays of the result are read-only slices of fresh copies, never views of shared memory)."""
    from .local import PlaneModel, SphereModel, TopologicalModel  # (this module itself needs only NumPy)

    kind = int(buf[0])
    base = dict(seq=int(buf[1]), t_phys=float(buf[2]), t_wall=float(buf[3]), k=float(buf[4]), rate=float(buf[5]), x_ref=_ro(buf[6:9].copy()), f_ref=_ro(buf[9:12].copy()))
    if kind == 0:
        return PlaneModel(**base, n=_ro(buf[12:15].copy()), a=float(buf[15]))
    if kind == 1:
        return SphereModel(**base, o=_ro(buf[12:15].copy()), r=float(buf[15]))
    if kind != 2:
        raise ValueError(f"shared snapshot has an unknown kind code {kind}")
    m, M = int(buf[16]), int(planes)
    normals = _ro(buf[_HEADER : _HEADER + 3 * m].reshape(m, 3).copy())
    d = _ro(buf[_HEADER + 3 * M : _HEADER + 3 * M + m].copy())
    facets = _ro(buf[_HEADER + 4 * M : _HEADER + 4 * M + m].astype(np.int64))
    return TopologicalModel(**base, normals=normals, d=d, facets=facets)
