"""Outputs of a simulation run, every one written atomically (SI units throughout).

* :func:`write_xdmf_series` / :class:`XdmfSeriesWriter`: an XDMF 3 time series
  (``NAME.xdmf`` + ``NAME.h5``) of a tetrahedral :class:`~tissuejax.mesh.Mesh` or a
  triangle :class:`~tissuejax.mesh.SurfaceMesh` (the LEM's rendered surface) that ParaView
  opens (use the *XDMF3 Reader T*, the temporal one, or let ParaView pick).  The geometry
  is the **rest** geometry ``X``; every frame stores the displacement ``u = x - X`` [m] as
  point data (plus any other point data, e.g. nodal forces [N]), and (tetra meshes) the
  region tags, plus optional per-cell data, as cell data.  ParaView's *Warp By Vector*
  filter on ``u`` (scale 1) shows the motion.
  meshio's ``TimeSeriesWriter`` writes one geometry shared by all frames and has no API
  for per-frame points, hence displacement rather than deformed points.
* :func:`write_results` / :func:`read_results`: one HDF5 file with everything a run
  produced (schema below).
* :func:`save_state` / :func:`load_state`: a small HDF5 checkpoint of the last good state
  (written when a simulation diverges or is interrupted).
* :func:`plot_series`: a PNG plot of a scene's main output (needs ``tissuejax[plot]``).
* :class:`RunFolder`: the output folder of one run, published as a unit (below);
  :func:`check_output_dir` / :func:`check_output_file`: up-front checks of an output path,
  raising :class:`OutputError` (one line: the path, the cause, the fix).
* :class:`Progress`: a dependency-free progress bar.

Atomicity: every writer writes to temporary files in the destination directory and renames
them into place only once complete (:func:`tissuejax.atomic.atomic_path`); a failure midway
leaves neither a partial file nor a temporary file behind.  The XDMF pair is published
``.h5`` first, then ``.xdmf``, and the ``.xdmf`` always references the final ``.h5`` name.
HDF5 files are written through a Python file object, so a failing write (a full disk, a
file-size limit) raises ``OSError`` with its errno (HDF5's own POSIX driver reports such
failures only while closing, as unraisable errors, and may crash).

Run folders (:class:`RunFolder`): a run writes every file of its folder under a temporary
name (*staging*) and publishes them together in :meth:`RunFolder.commit`: (1) the old run's
entry file (``results.h5``) is removed, then its other files (those of the known run file
names, in reverse publish order, so an index such as ``frames.xdmf`` goes before its data
``frames.h5``; stale files the new run does not produce, e.g. an old ``state.h5``, go too);
(2) the staged files are renamed into place in publish order (``frames.h5`` before
``frames.xdmf``), the entry file last.  So whenever ``results.h5`` exists, every file of the
set beside it is the same run's; an interrupted commit leaves either the old set without
its entry or part of the new set without its entry, which :func:`read_results` refuses
(``FileNotFoundError`` naming the interrupted write).  Every file of a run carries the run's
``run_id`` (uuid4 hex: a root attribute of each HDF5 file, an ``Information`` element of the
``.xdmf``), ``results.h5`` names its companions (root attributes ``frames_file``,
``xdmf_file``, ``state_file``) and :func:`read_results` refuses a companion with another run
id.  A new :class:`RunFolder` removes the temporaries that killed runs left behind.

XDMF file layout: the first frame's grid holds the Topology (tetra or triangle, int64) and
Geometry (float64), the later frames include them with an XInclude pointer (the layout of
FEniCS's ``XDMFFile``).  meshio's own writer keeps the mesh in an extra, static grid outside the
time collection (meshio issue #1399), which VTK's XDMF reader (ParaView's "XDMF Reader")
loads as a second, never-moving block of a multi-block data set; this module moves that
grid into the first frame, so the reader yields one unstructured grid per time step.
Static cell data (region tags, ``cell_data``) are written once and referenced by every frame.

HDF5 results file (``write_results``), ``format_version = 1``.  F = number of frames,
N = nodes, n_tools = tools.  Datasets over 16 KiB are gzip-compressed (level 4, shuffle).

=============================  ==========================  ========  =====================================================
path                           shape / type                unit      meaning
=============================  ==========================  ========  =====================================================
``/`` attr ``format``          str                                   ``"tissuejax-results"``
``/`` attr ``format_version``  int                                   ``1``
``/`` attr ``status``          str                                   ``"completed"``, ``"diverged"``, ``"interrupted"`` or
                                                                     ``"failed"`` (outputs could not be written: disk full, ...)
``/`` attr ``message``         str                                   human-readable outcome (e.g. why it diverged)
``/`` attr ``run_id``          str                                   the run's id (optional; every file of the run has it)
``/`` attr ``<kind>_file``     str                                   a companion file of the same run, by name in this
                                                                     folder (optional): ``frames_file``, ``xdmf_file``, ...
``/`` attr ``created_utc``     str                                   creation time, ISO 8601 UTC (``...+00:00``)
``/`` attr ``n_frames``        int                                   F
``/`` attr ``<pkg>_version``   str                                   ``tissuejax``, ``jax``, ``numpy``, ``h5py``, ``meshio``,
                                                                     ``python`` versions (``"not installed"`` if absent)
``/`` attr ``platform``        str                                   ``platform.platform()``
``/`` attr ``machine``         str                                   ``platform.machine()`` (e.g. ``x86_64``)
``/times``                     (F,) float64                s         time of each frame
``/positions``                 (F, N, 3) float64           m         nodal positions per frame (optional)
``/tools/names``               (n_tools,) str                        tool names (always present, may be empty)
``/tools/forces``              (F, n_tools, 3) float64     N         force each tool feels per frame (optional)
``/tools/positions``           (F, n_tools, 3) float64     m         tool positions per frame (optional)
``/solver/<name>``             (F,) any dtype                        per-frame solver statistics: ``iterations``,
                                                                     ``residual``, ``inner_iterations``, ``converged``, ...
``/outputs/<name>``            (F, ...) any dtype          SI        named per-frame outputs (e.g. ``tip_deflection`` [m])
``/params/<group>/.../<name>`` any shape / str             SI        nested parameter dict, one HDF5 group per level
``/scene``                     str (scalar)                          the scene's TOML text
=============================  ==========================  ========  =====================================================

State checkpoint (``save_state``), ``format_version = 1``: root attributes ``format =
"tissuejax-state"``, ``format_version``, ``t`` [s], ``step``, ``reason``, ``created_utc``,
optional ``run_id`` and the versions above; datasets ``/x`` (N, 3) [m], optional ``/v`` (N, 3) [m/s], group
``/extra`` (nested dict, as ``/params``).
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import errno
import importlib.metadata
import math
import os
import platform
import re
import shutil
import sys
import time
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, ContextManager, Iterator, Mapping, Sequence, TextIO
from xml.etree import ElementTree as ET

import h5py
import numpy as np
from meshio.xdmf import TimeSeriesWriter

from . import interrupts
from .errors import ResultsError, OutputError
from .atomic import atomic_path, describe_os_error, is_temp_of, temp_path
from .mesh import Mesh, SurfaceMesh
from .mesh.io import mesh_to_meshio

__all__ = [
    "ResultsError",
    "OutputError",
    "RunFolder",
    "save_failure",
    "check_output_dir",
    "check_output_file",
    "RESULTS_FORMAT",
    "STATE_FORMAT",
    "FORMAT_VERSION",
    "STATUSES",
    "software_versions",
    "provenance_attrs",
    "read_tree",
    "write_xdmf_series",
    "XdmfSeriesWriter",
    "write_results",
    "read_results",
    "save_state",
    "load_state",
    "plot_series",
    "Progress",
]

PathLike = str | os.PathLike

RESULTS_FORMAT = "tissuejax-results"
STATE_FORMAT = "tissuejax-state"
FORMAT_VERSION = 1
STATUSES: tuple[str, ...] = ("completed", "diverged", "interrupted", "failed")

_COMPRESS_MIN_BYTES = 16 * 1024
_XI_INCLUDE = "{http://www.w3.org/2003/XInclude}include"
_XDMF_SUFFIXES = (".xdmf", ".xmf")


@contextlib.contextmanager
def _h5_create(path: PathLike) -> Iterator[h5py.File]:
    """A new HDF5 file at ``path``, written through a Python file object so that a failing
    write raises ``OSError`` with its errno (module docstring).  Closed (and flushed) on exit."""
    fh = open(path, "w+b")
    try:
        with h5py.File(fh, "w") as h:
            yield h
        fh.flush()
    finally:
        fh.close()


# ----------------------------------------------------------------------------------------
# provenance
def _dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        mod = sys.modules.get(name)
        return str(getattr(mod, "__version__", "not installed"))


def software_versions() -> dict[str, str]:
    """Versions of tissuejax, jax, numpy, h5py, meshio and Python (``"not installed"``
    where a distribution is absent; tissuejax falls back to ``tissuejax.__version__``
    when it runs from a source tree that is not installed)."""
    out = {name: _dist_version(name) for name in ("tissuejax", "jax", "numpy", "h5py", "meshio")}
    if out["tissuejax"] == "not installed":
        from .version import __version__

        out["tissuejax"] = __version__
    out["python"] = platform.python_version()
    return out


def provenance_attrs() -> dict[str, str]:
    """The provenance root attributes every HDF5 file of a run carries: ``<pkg>_version``
    (:func:`software_versions`), ``platform``, ``machine`` and ``created_utc`` (ISO 8601 UTC,
    seconds)."""
    attrs = {f"{k}_version": v for k, v in software_versions().items()}
    attrs["platform"] = platform.platform()
    attrs["machine"] = platform.machine()
    attrs["created_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return attrs


# ----------------------------------------------------------------------------------------
# XDMF time series
def _xdmf_array(name: str, value: Any, n: int, what: str, entity: str = "node") -> np.ndarray:
    """One frame's (n, ...) array (one entry per ``entity``: node, tetrahedron or triangle) in a
    dtype and shape XDMF/ParaView understand."""
    a = np.asarray(value)
    if a.shape[:1] != (n,):
        raise ValueError(f"{what} {name!r} has shape {a.shape}; expected one entry per {entity} ({n}, ...)")
    if a.ndim == 3 and a.shape[1:] == (3, 3):
        a = a.reshape(n, 9)  # XDMF "Tensor": 9 components per entry
    if not (a.ndim == 1 or (a.ndim == 2 and a.shape[1] in (1, 2, 3, 6, 9))):
        raise ValueError(
            f"{what} {name!r} has shape {a.shape}; XDMF takes scalars (n,), vectors (n, 3), "
            "symmetric tensors (n, 6) or tensors (n, 9) / (n, 3, 3)"
        )
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    elif a.dtype.kind == "f" and a.dtype.itemsize < 4:
        a = a.astype(np.float32)
    elif a.dtype.kind not in "iuf":
        raise ValueError(f"{what} {name!r} has dtype {a.dtype}; XDMF takes integer or real numbers")
    return np.ascontiguousarray(a)


def _xdmf_mesh(mesh: Mesh | SurfaceMesh) -> tuple[np.ndarray, str, np.ndarray, dict[str, np.ndarray]]:
    """(rest points X (N, 3) float64 [m], XDMF cell type, cells (C, k) int64, static cell data)
    of a tetrahedral mesh (cell data: the region tags ``region``) or a triangle surface (none)."""
    if isinstance(mesh, Mesh):
        m = mesh_to_meshio(mesh)  # points, tetra block, "region" tags
        (block,) = m.cells
        return m.points, block.type, block.data, {"region": m.cell_data["region"][0]}
    if isinstance(mesh, SurfaceMesh):
        return np.asarray(mesh.nodes, np.float64), "triangle", np.asarray(mesh.triangles, np.int64), {}
    raise TypeError(f"an XDMF series needs a tissuejax Mesh (tetrahedra) or SurfaceMesh (triangles), got {type(mesh).__name__}; "
                    "wrap points and triangles as SurfaceMesh(points, triangles)")


def _check_xdmf_path(path: PathLike) -> Path:
    path = Path(path)
    if path.suffix.lower() not in _XDMF_SUFFIXES:
        raise ValueError(f"XDMF path {path} must end in .xdmf or .xmf (its data goes to {path.stem}.h5 beside it)")
    return path


class XdmfSeriesWriter:
    """Incremental XDMF time-series writer; the files appear only on :meth:`close`.

    ``XdmfSeriesWriter(path, mesh, cell_data=None)`` opens ``path`` (``NAME.xdmf``) and its
    data file ``NAME.h5`` for ``mesh``, a tetrahedral :class:`~tissuejax.mesh.Mesh` or a
    triangle :class:`~tissuejax.mesh.SurfaceMesh` (points and triangles: ``SurfaceMesh(X, tri)``),
    under temporary names in the same directory; each
    :meth:`write` stores one frame straight to the HDF5 file (frames are not kept in
    memory).  :meth:`close` publishes both files atomically (``.h5`` first, then
    ``.xdmf``); :meth:`abort` removes the temporary files.  As a context manager it closes
    on a normal exit and aborts when the block raises, so a failing run leaves no partial
    file behind.  To keep the frames of an interrupted run, catch the exception inside
    the block (or call :meth:`close` yourself)::

        with XdmfSeriesWriter("out/run.xdmf", mesh) as w:
            for t, x, f in frames:
                w.write(t, x, force=f)   # t [s], x (N, 3) [m], f (N, 3) [N]

    ``cell_data``: static per-cell arrays (T, ...) per tetrahedron or (F, ...) per triangle,
    written once (for a tetra mesh with the region tags, cell data ``region``) and referenced
    by every frame.  ``run_id``: stored as the
    root attribute ``run_id`` of ``NAME.h5`` and as ``<Information Name="run_id">`` in the
    ``.xdmf`` (default: a fresh uuid4 hex, :attr:`run_id`).  ``opener``: the context manager
    that turns each final path into the temporary path written (default
    :func:`~tissuejax.atomic.atomic_path`, which publishes on close); pass
    :meth:`RunFolder.stage_path` to stage both files in a run folder instead, which publishes
    them on :meth:`RunFolder.commit`.
    """

    def __init__(self, path: PathLike, mesh: Mesh | SurfaceMesh, *, cell_data: Mapping[str, Any] | None = None,
                 run_id: str | None = None, opener: Callable[[Path], ContextManager[Path]] = atomic_path) -> None:
        self.path = _check_xdmf_path(path)
        self.run_id = run_id or uuid.uuid4().hex
        self.h5_path = self.path.with_suffix(".h5")
        self.mesh = mesh
        points, cell_type, cells, cd = _xdmf_mesh(mesh)
        self._rest = np.asarray(mesh.nodes, dtype=np.float64)
        entity = "tetrahedron" if cell_type == "tetra" else cell_type
        for k, v in (cell_data or {}).items():
            if k in cd:
                raise ValueError(f"cell_data key {k!r} is reserved for the region tags; rename it")
            cd[k] = _xdmf_array(k, v, cells.shape[0], "cell data", entity)
        self._cell_data = cd
        self._static_attrs: list[ET.Element] | None = None
        self._times: list[float] = []
        self._closed = False
        self._fh = None
        self._stack = contextlib.ExitStack()
        try:
            tmp_xdmf = self._stack.enter_context(opener(self.path))
            tmp_h5 = self._stack.enter_context(opener(self.h5_path))
            self._tmp_paths = (tmp_xdmf, tmp_h5)
            w = TimeSeriesWriter(tmp_xdmf, data_format="HDF")
            # instead of TimeSeriesWriter.__enter__ (which opens STEM.h5 in the current
            # directory): data go to the temporary file (through a Python file object, so a
            # failing write raises OSError), references name the final one
            w.h5_filename = self.h5_path.name
            self._fh = open(tmp_h5, "w+b")
            w.h5_file = h5py.File(self._fh, "w")
            w.h5_file.attrs["run_id"] = self.run_id
            ET.SubElement(w.domain, "Information", Name="run_id", Value=self.run_id)
            self._writer = w
            w.write_points_cells(points, [(cell_type, cells)])
        except BaseException:
            self._abort_files(*sys.exc_info())
            raise

    # -- public API -------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Frames written so far."""
        return len(self._times)

    @property
    def closed(self) -> bool:
        """True once :meth:`close` or :meth:`abort` ran (or the constructor failed)."""
        return self._closed

    def write(self, t: float, x: Any, **point_data: Any) -> None:
        """Append the frame at time ``t`` [s] with nodal positions ``x`` (N, 3) [m]; stores
        ``u = x - X`` [m] and each ``point_data`` array (N,), (N, 3), (N, 6), (N, 9) or
        (N, 3, 3) in SI units.  Times must increase strictly."""
        self._check_open()
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"frame time must be finite, got {t}")
        if self._times and t <= self._times[-1]:
            raise ValueError(f"frame times must increase strictly: {t} after {self._times[-1]}")
        x = np.asarray(x, dtype=np.float64)
        n = self._rest.shape[0]
        if x.shape != self._rest.shape:
            raise ValueError(f"positions have shape {x.shape}; expected ({n}, 3) [m]")
        if "u" in point_data:
            raise ValueError("point data 'u' is reserved for the displacement x - X; rename it")
        pd = {"u": x - self._rest}
        pd.update({k: _xdmf_array(k, v, n, "point data") for k, v in point_data.items()})
        w = self._writer
        if self._static_attrs is None:
            w.write_data(t, point_data=pd, cell_data={k: [v] for k, v in self._cell_data.items()})
            grid = list(w.collection)[-1]
            self._static_attrs = [e for e in grid if e.tag == "Attribute" and e.get("Center") == "Cell"]
        else:
            w.write_data(t, point_data=pd)
            grid = list(w.collection)[-1]
            grid.extend(copy.deepcopy(e) for e in self._static_attrs)  # same HDF5 datasets
        self._times.append(t)

    def close(self) -> Path:
        """Write the XDMF index and publish both files (``.h5`` first); returns the
        ``.xdmf`` path.  Idempotent."""
        if self._closed:
            return self.path
        try:
            self._inline_mesh()
            self._writer.__exit__(None, None, None)  # writes the XML, closes the HDF5 file
            self._fh.close()
        except BaseException:
            self._abort_files(*sys.exc_info())
            raise
        self._closed = True
        self._stack.close()  # renames (or stages) .h5, then .xdmf
        return self.path

    def abort(self) -> None:
        """Discard everything written; no file appears (idempotent)."""
        if not self._closed:
            self._abort_files(ResultsError, ResultsError("XDMF series aborted"), None)

    def __enter__(self) -> XdmfSeriesWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        elif not self._closed:
            self._abort_files(exc_type, exc, tb)

    # -- internals ----------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ResultsError(f"XDMF series {self.path} is already closed or aborted")

    def _abort_files(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self._closed = True
        w = getattr(self, "_writer", None)
        h5 = getattr(w, "h5_file", None)
        if h5 is not None:
            with contextlib.suppress(Exception):
                h5.close()
        if getattr(self, "_fh", None) is not None:
            with contextlib.suppress(Exception):
                self._fh.close()
        # atomic_path removes its temporary file when it sees an exception
        with contextlib.suppress(BaseException):
            self._stack.__exit__(exc_type, exc or exc_type(), tb)

    def _inline_mesh(self) -> None:
        """Move the static mesh grid into the first frame (FEniCS layout) so ParaView
        shows one, moving, block; the later frames point at ``Grid[1]``."""
        w = self._writer
        frames = list(w.collection)
        if not frames:
            return
        mesh_grid = next(g for g in w.domain if g.get("GridType") == "Uniform")
        first = frames[0]
        for child in [c for c in first if c.tag == _XI_INCLUDE]:
            first.remove(child)
        for i, child in enumerate(list(mesh_grid)):
            first.insert(i, child)
        w.domain.remove(mesh_grid)
        name = w.collection.get("Name")
        ptr = f'xpointer(//Grid[@Name="{name}"]/Grid[1]/*[self::Topology or self::Geometry])'
        for k, g in enumerate(frames):
            g.set("Name", f"step{k}")
            g.set("GridType", "Uniform")
            for inc in g.iter(_XI_INCLUDE):
                inc.set("xpointer", ptr)


def write_xdmf_series(
    path: PathLike,
    mesh: Mesh | SurfaceMesh,
    times: Any,
    positions: Any,
    point_data: Mapping[str, Any] | None = None,
    cell_data: Mapping[str, Any] | None = None,
) -> Path:
    """Write a whole XDMF time series at once (see :class:`XdmfSeriesWriter`); returns the
    ``.xdmf`` path.

    ``mesh``: a tetrahedral :class:`~tissuejax.mesh.Mesh` or a triangle
    :class:`~tissuejax.mesh.SurfaceMesh`; ``times`` (F,) [s]; ``positions`` (F, N, 3) [m]
    (stored as displacement ``u``); ``point_data`` name -> (F, N, ...) per-frame nodal arrays
    (SI units); ``cell_data`` name -> static per-cell arrays (T, ...) or (F_tri, ...).
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise ValueError(f"times must be (F,) [s], got shape {times.shape}")
    f, n = times.shape[0], np.shape(mesh.nodes)[0]
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape != (f, n, 3):
        raise ValueError(f"positions have shape {positions.shape}; expected (F, N, 3) = ({f}, {n}, 3) [m]")
    pdata = {k: np.asarray(v) for k, v in (point_data or {}).items()}
    for k, v in pdata.items():
        if v.shape[:2] != (f, n):
            raise ValueError(f"point_data {k!r} has shape {v.shape}; expected (F, N, ...) = ({f}, {n}, ...)")
    with XdmfSeriesWriter(path, mesh, cell_data=cell_data) as w:
        for i in range(f):
            w.write(times[i], positions[i], **{k: v[i] for k, v in pdata.items()})
    return w.path


# ----------------------------------------------------------------------------------------
# HDF5 helpers
def _create(group: h5py.Group, name: str, value: Any) -> h5py.Dataset:
    """A dataset; strings as UTF-8, arrays over 16 KiB gzip-compressed."""
    if isinstance(value, str):
        return group.create_dataset(name, data=value, dtype=h5py.string_dtype())
    a = np.asarray(value)
    if a.dtype.kind in "US" or (a.dtype == object and all(isinstance(s, str) for s in a.ravel().tolist())):
        items = [str(s) for s in a.ravel().tolist()]
        return group.create_dataset(name, data=np.array(items, dtype=object).reshape(a.shape), dtype=h5py.string_dtype())
    if a.dtype.kind not in "biufc":
        raise ResultsError(f"cannot store {group.name}/{name}: dtype {a.dtype} is not numeric, boolean or text")
    kw: dict[str, Any] = {}
    if a.ndim and a.nbytes >= _COMPRESS_MIN_BYTES:
        kw = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    return group.create_dataset(name, data=a, **kw)


def _read_dataset(ds: h5py.Dataset) -> Any:
    if h5py.check_string_dtype(ds.dtype) is not None:
        v = ds.asstr()[()]
        return v if isinstance(v, str) else np.array(v.tolist(), dtype=str).reshape(ds.shape)
    return ds[()]


def _check_key(key: Any, where: str) -> str:
    key = str(key)
    if not key or "/" in key or key in (".", ".."):
        raise ResultsError(f"{where}: key {key!r} cannot name an HDF5 member (empty, '.', '..' or contains '/')")
    return key


def _tree_items(tree: Any) -> Iterator[tuple[Any, Any]]:
    if isinstance(tree, Mapping):
        return iter(tree.items())
    if isinstance(tree, tuple) and hasattr(tree, "_asdict"):  # NamedTuple, e.g. FEMParams
        return iter(tree._asdict().items())
    raise ResultsError(f"expected a (nested) dict of arrays, got {type(tree).__name__}")


def _is_tree(v: Any) -> bool:
    return isinstance(v, Mapping) or (isinstance(v, tuple) and hasattr(v, "_asdict"))


def _write_tree(group: h5py.Group, tree: Any) -> None:
    """Nested dicts (or NamedTuples) -> groups; leaves -> datasets; ``None`` leaves are skipped."""
    for key, value in _tree_items(tree):
        key = _check_key(key, group.name)
        if value is None:
            continue
        if _is_tree(value):
            _write_tree(group.create_group(key), value)
        else:
            _create(group, key, value)


def read_tree(group: h5py.Group) -> dict[str, Any]:
    """The nested dict stored under ``group`` (one HDF5 group per level, as ``/params``):
    datasets as NumPy arrays (0-d ones as NumPy scalars), string datasets as ``str`` (or arrays
    of ``str``)."""
    return {k: read_tree(v) if isinstance(v, h5py.Group) else _read_dataset(v) for k, v in group.items()}


def _open_checked(path: PathLike, fmt: str, what: str) -> tuple[h5py.File, Path]:
    """Open an HDF5 file for reading after checking it exists, is HDF5 and has ``format == fmt``
    with a ``format_version`` this code reads."""
    path = Path(path)
    if not path.exists():
        orphans = _temporaries_of(path)
        hint = (f" (an interrupted run left {orphans[0].name} beside it: its outputs were never published; run it again)"
                if orphans else "")
        raise FileNotFoundError(errno.ENOENT, f"{what} file not found: {path}{hint}", str(path))
    if path.is_dir():
        raise ResultsError(f"{path} is a directory; give the path of a {what} file (.h5)")
    try:
        hdf5 = h5py.is_hdf5(path)
        f = h5py.File(path, "r") if hdf5 else None
    except OSError as err:
        raise _read_error(path, what, err) from None
    if not hdf5:
        raise ResultsError(f"{path} is not an HDF5 file, so not a tissuejax {what} file (truncated or another format?)")
    try:
        found = f.attrs.get("format")
        if found != fmt:
            raise ResultsError(
                f"{path} is not a tissuejax {what} file: root attribute 'format' is "
                f"{found!r}, expected {fmt!r}"
            )
        version = f.attrs.get("format_version")
        if version is None:
            raise ResultsError(f"{path}: the root attribute 'format_version' is missing")
        if int(version) > FORMAT_VERSION:
            raise ResultsError(
                f"{path} has format_version {int(version)}, newer than this tissuejax reads "
                f"({FORMAT_VERSION}): upgrade tissuejax"
            )
    except BaseException:
        f.close()
        raise
    return f, path


def _temporaries_of(path: Path) -> list[Path]:
    """Temporary files of ``path`` (:func:`tissuejax.atomic.temp_path`) beside it."""
    try:
        return sorted(p for p in path.parent.iterdir() if is_temp_of(p.name, path.name))
    except OSError:
        return []


def _read_error(path: Path, what: str, err: OSError) -> OSError:
    """h5py's ``OSError`` on reading ``path``, as a clear error: a ``PermissionError`` for an
    unreadable file, else a :class:`ResultsError` (truncated or corrupt file)."""
    code = err.errno
    if code is None:
        m = re.search(r"errno = (\d+)", str(err))
        code = int(m.group(1)) if m else None
    if code in (errno.EACCES, errno.EPERM):
        return PermissionError(errno.EACCES, f"cannot read the {what} file {path}: permission denied; fix its permissions (chmod u+r)", str(path))
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return ResultsError(f"{path}: this {what} file cannot be read ({first}); it is truncated or corrupt "
                        "(an interrupted copy, a full disk?): write it again, e.g. rerun the scene")


def _require(f: h5py.File, path: Path, names: Sequence[str], kind: type, what: str) -> None:
    missing = [n for n in names if not isinstance(f.get(n), kind)]
    if missing:
        label = "dataset" if kind is h5py.Dataset else "group"
        raise ResultsError(f"{path}: corrupt {what} file: missing {label}(s) {', '.join('/' + m for m in missing)}")


def _attrs(f: h5py.File) -> dict[str, Any]:
    out = {}
    for k, v in f.attrs.items():
        out[k] = v.item() if isinstance(v, np.generic) else v
    return out


# ----------------------------------------------------------------------------------------
# results file
def _per_frame(name: str, value: Any, f: int, tail: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.asarray(value)
    if a.ndim == 0 or a.shape[0] != f or (tail is not None and a.shape[1:] != tail):
        want = f"({f}{''.join(', ' + str(s) for s in tail) if tail else ', ...'})"
        raise ResultsError(f"{name} has shape {a.shape}; expected one entry per frame {want}")
    return a


def write_results(
    path: PathLike,
    *,
    times: Any,
    positions: Any | None = None,
    tool_forces: Any | None = None,
    tool_positions: Any | None = None,
    tool_names: Sequence[str] | None = None,
    solver_stats: Mapping[str, Any] | None = None,
    outputs: Mapping[str, Any] | None = None,
    params: Any | None = None,
    scene_text: str = "",
    status: str = "completed",
    message: str = "",
    run_id: str | None = None,
    run_files: Mapping[str, str] | None = None,
) -> Path:
    """Write the results of a run to one HDF5 file (schema: module docstring), atomically;
    returns the path.

    ``times`` (F,) [s]; ``positions`` (F, N, 3) [m]; ``tool_forces`` (F, n_tools, 3) [N];
    ``tool_positions`` (F, n_tools, 3) [m]; ``tool_names`` n_tools names (default
    ``tool0``, ``tool1``, ...); ``solver_stats`` and ``outputs``: name -> (F, ...) arrays;
    ``params``: nested dict (or NamedTuple such as ``FEMParams``) of arrays / strings, one
    HDF5 group per level (``None`` leaves are skipped); ``scene_text``: the scene's TOML;
    ``status``: one of :data:`STATUSES`; ``message``: free text.  ``run_id``: the run's id
    (root attribute; :class:`RunFolder.run_id`); ``run_files``: kind -> file name (in the
    folder of ``path``) of the run's companion files, e.g. ``{"frames": "frames.h5"}``, stored
    as root attributes ``<kind>_file`` and checked by :func:`read_results`.  Raises
    :class:`ResultsError` for inconsistent shapes and unknown statuses.
    """
    if status not in STATUSES:
        raise ResultsError(f"status {status!r} is not one of {STATUSES}")
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1:
        raise ResultsError(f"times must be (F,) [s], got shape {t.shape}")
    f = t.shape[0]
    pos = None
    if positions is not None:
        pos = _per_frame("positions", np.asarray(positions, dtype=np.float64), f)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise ResultsError(f"positions have shape {pos.shape}; expected (F, N, 3) [m]")
    tools: dict[str, np.ndarray] = {}
    for key, value in (("forces", tool_forces), ("positions", tool_positions)):
        if value is not None:
            a = _per_frame(f"tool_{key}", np.asarray(value, dtype=np.float64), f)
            if a.ndim != 3 or a.shape[2] != 3:
                raise ResultsError(f"tool_{key} has shape {a.shape}; expected (F, n_tools, 3)")
            tools[key] = a
    n_tools = {a.shape[1] for a in tools.values()}
    if len(n_tools) > 1:
        raise ResultsError(f"tool_forces and tool_positions disagree on the number of tools: {sorted(n_tools)}")
    if tool_names is None:
        names = [f"tool{i}" for i in range(n_tools.pop())] if n_tools else []
    else:
        names = [str(s) for s in ([tool_names] if isinstance(tool_names, str) else tool_names)]
        if n_tools and len(names) != next(iter(n_tools)):
            raise ResultsError(f"{len(names)} tool_names for {next(iter(n_tools))} tools in the tool arrays")
    stats = {_check_key(k, "solver_stats"): _per_frame(f"solver_stats[{k!r}]", v, f) for k, v in (solver_stats or {}).items()}
    outs = {_check_key(k, "outputs"): _per_frame(f"outputs[{k!r}]", v, f) for k, v in (outputs or {}).items()}
    if not isinstance(scene_text, str):
        raise ResultsError(f"scene_text must be the scene's TOML text (str), got {type(scene_text).__name__}")
    companions = {}
    for kind, name in (run_files or {}).items():
        kind, name = _check_key(kind, "run_files"), str(name)
        if not name or Path(name).name != name:
            raise ResultsError(f"run_files[{kind!r}] = {name!r} must be a file name in the folder of the results file")
        companions[f"{kind}_file"] = name

    path = Path(path)
    with atomic_path(path) as tmp:
        with _h5_create(tmp) as h:
            h.attrs.update({"format": RESULTS_FORMAT, "format_version": FORMAT_VERSION})
            h.attrs.update({"status": status, "message": str(message), "n_frames": f})
            if run_id is not None:
                h.attrs["run_id"] = str(run_id)
            h.attrs.update(companions)
            h.attrs.update(provenance_attrs())
            _create(h, "times", t)
            if pos is not None:
                _create(h, "positions", pos)
            g = h.create_group("tools")
            g.create_dataset("names", data=np.array(names, dtype=object), dtype=h5py.string_dtype(), shape=(len(names),))
            for key, a in tools.items():
                _create(g, key, a)
            for group, values in (("solver", stats), ("outputs", outs)):
                gr = h.create_group(group)
                for k, a in values.items():
                    _create(gr, k, a)
            _write_tree(h.create_group("params"), params if params is not None else {})
            _create(h, "scene", scene_text)
    return path


def read_results(path: PathLike, *, load_positions: bool = True, check_run: bool = True) -> dict[str, Any]:
    """Read and validate a file of :func:`write_results`.

    Returns a dict with the keyword names of :func:`write_results` (``times``,
    ``positions`` (``None`` if absent or ``load_positions=False``), ``tool_forces``,
    ``tool_positions``, ``tool_names`` (list), ``solver_stats``, ``outputs``, ``params``
    (nested dicts), ``scene_text``, ``status``, ``message``) plus ``attrs`` (all root
    attributes: versions, platform, creation time, ``run_id``, ...).  Raises
    ``FileNotFoundError`` for a missing file (naming an interrupted write when temporaries
    of it lie beside it) and :class:`ResultsError` for a file that is not HDF5, truncated or
    corrupt, not a tissuejax results file, from a newer format version, or lacks datasets /
    has inconsistent shapes.  ``check_run``: when the file has a ``run_id``, each companion
    it names (``<kind>_file`` attributes, e.g. ``frames_file = "frames.h5"``) that exists
    beside it must carry the same ``run_id``, else :class:`ResultsError` (the files are of
    different runs: an interrupted write or a copy); a missing companion is allowed.
    """
    h, path = _open_checked(path, RESULTS_FORMAT, "results")
    try:
        out = _read_results_file(h, path, load_positions)
    except OSError as err:  # a dataset that cannot be read: a corrupt file
        raise _read_error(path, "results", err) from None
    if check_run:
        _check_companions(path, out["attrs"])
    return out


def _run_id_of(path: Path) -> str | None:
    """The ``run_id`` of a run file: an HDF5 root attribute, or the ``Information`` element
    of an ``.xdmf``; ``None`` when it has none.  Raises :class:`ResultsError` for a file that
    cannot be read."""
    try:
        if path.suffix.lower() in _XDMF_SUFFIXES:
            info = ET.parse(path).getroot().find("./Domain/Information[@Name='run_id']")
            return None if info is None else info.get("Value")
        with h5py.File(path, "r") as h:
            v = h.attrs.get("run_id")
    except (OSError, ET.ParseError) as err:
        raise ResultsError(f"{path} cannot be read ({str(err).splitlines()[0] if str(err) else type(err).__name__}); "
                           "it is truncated or corrupt: run the scene again") from None
    return None if v is None else str(v.decode() if isinstance(v, bytes) else v)


def _check_companions(path: Path, attrs: Mapping[str, Any]) -> None:
    run_id = attrs.get("run_id")
    if run_id is None:
        return
    for key, name in sorted(attrs.items()):
        if not key.endswith("_file") or not isinstance(name, str) or Path(name).name != name:
            continue
        other = path.with_name(name)
        if not other.is_file():
            continue
        found = _run_id_of(other)
        if found != str(run_id):
            have = f"run id {found}" if found else "no run id"
            raise ResultsError(
                f"{path} and {other} are of different runs ({path.name} has run id {run_id}, {name} has {have}): "
                "an interrupted or failed write, or files copied together, left them disagreeing; run the scene again "
                "into this folder (or pass check_run=False to read the results file alone)"
            )


def _read_results_file(h: h5py.File, path: Path, load_positions: bool) -> dict[str, Any]:
    with h:
        _require(h, path, ["times", "scene", "tools/names"], h5py.Dataset, "results")
        _require(h, path, ["solver", "outputs", "params"], h5py.Group, "results")
        for attr in ("status", "message"):
            if attr not in h.attrs:
                raise ResultsError(f"{path}: corrupt results file: root attribute {attr!r} is missing")
        t = h["times"][()]
        if t.ndim != 1:
            raise ResultsError(f"{path}: /times has shape {t.shape}, expected (F,)")
        f = t.shape[0]

        def frames(name: str, tail: tuple[int, ...] | None = None) -> Any:
            if name not in h:
                return None
            ds = h[name]
            if not isinstance(ds, h5py.Dataset) or not ds.shape or ds.shape[0] != f or (tail and ds.shape[1:] != tail):
                raise ResultsError(f"{path}: /{name} has shape {getattr(ds, 'shape', None)}; expected {f} frames like /times")
            return _read_dataset(ds)

        names = [str(s) for s in h["tools/names"].asstr()[()].tolist()]
        out = {
            "times": t,
            "positions": frames("positions") if load_positions else None,
            "tool_forces": frames("tools/forces", (len(names), 3)),
            "tool_positions": frames("tools/positions", (len(names), 3)),
            "tool_names": names,
            "solver_stats": {k: frames(f"solver/{k}") for k in h["solver"]},
            "outputs": {k: frames(f"outputs/{k}") for k in h["outputs"]},
            "params": read_tree(h["params"]),
            "scene_text": _read_dataset(h["scene"]),
            "status": str(h.attrs["status"]),
            "message": str(h.attrs["message"]),
            "attrs": _attrs(h),
        }
    if out["positions"] is not None and (out["positions"].ndim != 3 or out["positions"].shape[2] != 3):
        raise ResultsError(f"{path}: /positions has shape {out['positions'].shape}; expected (F, N, 3)")
    return out


# ----------------------------------------------------------------------------------------
# last good state
def save_state(
    path: PathLike,
    *,
    t: float,
    x: Any,
    v: Any | None = None,
    step: int,
    reason: str,
    extra: Mapping[str, Any] | None = None,
    run_id: str | None = None,
) -> Path:
    """Checkpoint the last good state atomically to a small HDF5 file; returns the path.

    ``t`` [s]; ``x`` (N, 3) positions [m]; ``v`` (N, 3) velocities [m/s] (optional);
    ``step`` the step index; ``reason`` why it was saved (e.g. ``"diverged: residual is
    NaN at step 12"``); ``extra`` a nested dict of arrays / strings (solver state, tool
    positions, ...); ``run_id`` the run's id (root attribute, optional).
    """
    xa = np.asarray(x, dtype=np.float64)
    if xa.ndim != 2 or xa.shape[1] != 3:
        raise ResultsError(f"x has shape {xa.shape}; expected (N, 3) positions [m]")
    va = None
    if v is not None:
        va = np.asarray(v, dtype=np.float64)
        if va.shape != xa.shape:
            raise ResultsError(f"v has shape {va.shape}; expected the shape of x {xa.shape} [m/s]")
    path = Path(path)
    with atomic_path(path) as tmp:
        with _h5_create(tmp) as h:
            h.attrs.update({"format": STATE_FORMAT, "format_version": FORMAT_VERSION})
            h.attrs.update({"t": float(t), "step": int(step), "reason": str(reason)})
            if run_id is not None:
                h.attrs["run_id"] = str(run_id)
            h.attrs.update(provenance_attrs())
            _create(h, "x", xa)
            if va is not None:
                _create(h, "v", va)
            _write_tree(h.create_group("extra"), extra if extra is not None else {})
    return path


def save_failure(path: PathLike, err: Any, *, run_id: str | None = None) -> Path:
    """Save the last good state a failed solve carries (a :class:`~tissuejax.errors.SolverError`:
    ``err.state`` a dict with ``x`` (N, 3) [m] and optional ``t`` [s], ``v``, ``step``, or the
    positions alone) with :func:`save_state`, the error message as the reason; returns the path
    and sets ``err.path``.  Solvers never write files themselves: their callers do this."""
    st = getattr(err, "state", None)
    if st is None:
        raise ResultsError(f"{type(err).__name__} carries no state to save")
    st = st if isinstance(st, Mapping) else {"x": st}
    out = save_state(path, t=float(st.get("t", 0.0)), x=st["x"], v=st.get("v"), step=int(st.get("step", 0)), reason=str(err), run_id=run_id)
    with contextlib.suppress(AttributeError):
        err.path = out
    return out


def load_state(path: PathLike) -> dict[str, Any]:
    """Read a checkpoint of :func:`save_state`: a dict with ``t`` (float, s), ``x`` (N, 3)
    [m], ``v`` ((N, 3) [m/s] or ``None``), ``step`` (int), ``reason`` (str), ``extra``
    (nested dict) and ``attrs`` (root attributes, ``run_id`` among them when saved with one).
    Errors as :func:`read_results` (a truncated file: :class:`ResultsError`)."""
    h, path = _open_checked(path, STATE_FORMAT, "state")
    try:
        return _read_state_file(h, path)
    except OSError as err:
        raise _read_error(path, "state", err) from None


def _read_state_file(h: h5py.File, path: Path) -> dict[str, Any]:
    with h:
        _require(h, path, ["x"], h5py.Dataset, "state")
        for attr in ("t", "step", "reason"):
            if attr not in h.attrs:
                raise ResultsError(f"{path}: corrupt state file: root attribute {attr!r} is missing")
        x = h["x"][()]
        v = h["v"][()] if "v" in h else None
        if x.ndim != 2 or x.shape[1] != 3 or (v is not None and v.shape != x.shape):
            raise ResultsError(f"{path}: /x {x.shape} (and /v) must be (N, 3)")
        return {
            "t": float(h.attrs["t"]),
            "x": x,
            "v": v,
            "step": int(h.attrs["step"]),
            "reason": str(h.attrs["reason"]),
            "extra": read_tree(h["extra"]) if isinstance(h.get("extra"), h5py.Group) else {},
            "attrs": _attrs(h),
        }


# ----------------------------------------------------------------------------------------
# output folders
_PROBE = "tissuejax-probe"  # the probe file of check_output_dir: .tissuejax-probe.tmp-<hex>


def check_output_dir(path: PathLike, what: str = "output folder") -> Path:
    """Check that ``path`` can hold a run's files before any work is done: it is not an
    existing file, it exists or can be created (with its parents), and a file can be
    created and removed in it (a probe ``.tissuejax-probe.tmp-<hex>``).  Returns ``path``;
    raises :class:`OutputError` (``errno`` ENOTDIR for a file where the folder goes, else the
    errno of the failure: EACCES, EROFS, ENOSPC, ...) naming the folder and the fix."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"the {what} {path} is an existing file, not a folder: give a folder path (--out DIR) or move the file away",
                          code=errno.ENOTDIR, filename=path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(describe_os_error(err, f"create the {what}", path), code=err.errno, filename=path) from None
    probe = temp_path(path / _PROBE)
    try:
        with open(probe, "wb") as fh:
            fh.write(b"tissuejax")
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as err:
        raise OutputError(describe_os_error(err, f"write into the {what}", path), code=err.errno, filename=path) from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()
    return path


def check_output_file(path: PathLike, what: str = "output file") -> Path:
    """Check that the file ``path`` can be written (atomically, beside itself): it is not a
    folder and its folder passes :func:`check_output_dir`.  Returns ``path``; raises
    :class:`OutputError` (``errno`` EISDIR for a folder)."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"the {what} {path} is a folder: give a file path (e.g. {path / 'results.h5'})", code=errno.EISDIR, filename=path)
    check_output_dir(path.parent, f"folder of the {what} {path.name}")
    return path


class RunFolder:
    """The output folder of one run, published as a unit (module docstring, "Run folders").

    ``RunFolder(path, names, *, entry="results.h5", phase_hook=None, run_id=None)`` checks the
    folder (:func:`check_output_dir`; creates it) and removes the temporaries of ``names``
    that earlier, killed runs left (:attr:`orphans_removed`; in sub-folders too when a name
    has one, e.g. ``"echo/frame.png"``).  ``names``: the file names (relative to ``path``) a
    run of this kind writes, in publish order (e.g. ``frames.h5`` before ``frames.xdmf``);
    ``entry`` the file published last (added to ``names`` when missing): its presence means
    the whole set is this run's.  :attr:`run_id`: ``run_id`` or a fresh uuid4 hex, to be
    stored in every file of the run.

    Writers write through :meth:`stage` (a name) or :meth:`stage_path` (a path in the folder;
    the ``opener`` of :class:`XdmfSeriesWriter`): a temporary path whose file is *staged*
    (fsync-ed and remembered, not renamed) when the block exits normally and removed when
    it raises.  :meth:`commit` publishes the staged files (module docstring): it removes the
    old run's entry file, then every other old file of ``names`` (and of the staged names),
    then renames the staged files in publish order with the entry last.  :meth:`abort`
    removes whatever is staged.  As a context manager it aborts when the block raises.

    ``phase_hook(name)`` is called at every step, so that tests can stop the process at each
    one: ``"prepared"`` (checked and cleaned), ``"staged:<name>"`` (a file staged),
    ``"staged"`` (commit starts), ``"removed:<name>"`` (an old file removed),
    ``"removed-old"``, ``"published:<name>"`` (a file renamed into place), ``"committed"``.
    Runners add their own (:func:`tissuejax.scene.run_scene`: ``"frame:<k>"``).
    """

    def __init__(self, path: PathLike, names: Sequence[str], *, entry: str = "results.h5",
                 phase_hook: Callable[[str], Any] | None = None, run_id: str | None = None) -> None:
        self.path = check_output_dir(path)
        names = [self._check_name(n) for n in names]
        entry = self._check_name(entry)
        self.names: tuple[str, ...] = tuple(dict.fromkeys([n for n in names if n != entry] + [entry]))
        self.entry = entry
        self.run_id = str(run_id) if run_id else uuid.uuid4().hex
        self.phase_hook = phase_hook
        self.committed = False
        self._staged: dict[str, Path] = {}
        self._writing: set[Path] = set()
        self.orphans_removed: list[Path] = self.remove_orphans()
        self.phase("prepared")

    # -- helpers ------------------------------------------------------------------------
    @staticmethod
    def _check_name(name: str) -> str:
        n = Path(name)
        if n.is_absolute() or not n.parts or ".." in n.parts or n.name.startswith("."):
            raise ValueError(f"run file name {name!r} must be a relative path inside the folder, without '..' or a leading dot")
        return n.as_posix()

    def phase(self, name: str) -> None:
        """Report the phase ``name`` to the phase hook (if any)."""
        if self.phase_hook is not None:
            self.phase_hook(name)

    def remove_orphans(self) -> list[Path]:
        """Remove the temporary files of the known names (and of the folder probe) that killed
        runs left behind; returns the paths removed."""
        removed = []
        by_dir: dict[Path, set[str]] = {}
        for n in self.names + (_PROBE,):
            by_dir.setdefault((self.path / n).parent, set()).add(Path(n).name)
        for d, finals in by_dir.items():
            try:
                entries = list(d.iterdir())
            except OSError:
                continue
            for p in entries:
                if p.name.startswith(".") and any(is_temp_of(p.name, f) for f in finals) and p.is_file():
                    with contextlib.suppress(FileNotFoundError):
                        p.unlink()
                        removed.append(p)
        return removed

    @property
    def staged(self) -> dict[str, Path]:
        """name -> temporary path of the files staged so far."""
        return dict(self._staged)

    def final(self, name: str) -> Path:
        """The published path of ``name``."""
        return self.path / self._check_name(name)

    # -- staging -------------------------------------------------------------------------
    @contextlib.contextmanager
    def stage(self, name: str, *, required: bool = True) -> Iterator[Path]:
        """Yield a temporary path for the run file ``name`` (same folder, same extension); when
        the block exits normally the file is fsync-ed and staged for :meth:`commit` (a file
        staged earlier under ``name`` is dropped); when it raises, the temporary is removed.
        ``required=False``: a block that creates no file stages nothing (else
        ``FileNotFoundError``)."""
        name = self._check_name(name)
        tmp = temp_path(self.path / name)
        tmp.parent.mkdir(parents=True, exist_ok=True)
        self._writing.add(tmp)
        try:
            yield tmp
            if not tmp.is_file():
                if not required:
                    return
                raise FileNotFoundError(errno.ENOENT, f"the writer of {name} did not create its temporary file", str(tmp))
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise
        finally:
            self._writing.discard(tmp)
        old = self._staged.pop(name, None)
        if old is not None:
            with contextlib.suppress(OSError):
                old.unlink()
        self._staged[name] = tmp
        self.phase(f"staged:{name}")

    def stage_path(self, path: PathLike) -> ContextManager[Path]:
        """:meth:`stage` for a path inside the folder (``folder.path / name``), e.g. the
        ``opener`` of :class:`XdmfSeriesWriter`."""
        rel = os.path.relpath(os.path.abspath(path), os.path.abspath(self.path))
        if rel.startswith(".."):
            raise ValueError(f"{path} is not inside the run folder {self.path}")
        return self.stage(rel)

    def discard(self, name: str) -> None:
        """Drop the staged file ``name`` (no-op when none is staged)."""
        tmp = self._staged.pop(self._check_name(name), None)
        if tmp is not None:
            with contextlib.suppress(OSError):
                tmp.unlink()

    def abort(self) -> None:
        """Remove every staged file; the folder keeps the previous run's files (idempotent)."""
        for name in list(self._staged):
            self.discard(name)

    # -- publishing ----------------------------------------------------------------------
    def publish_order(self) -> list[str]:
        """The staged names in the order :meth:`commit` renames them: ``names`` order, staged
        names not in ``names`` after them, the entry last."""
        known = [n for n in self.names if n in self._staged and n != self.entry]
        extra = [n for n in self._staged if n not in self.names]
        return known + extra + ([self.entry] if self.entry in self._staged else [])

    def commit(self) -> dict[str, Path]:
        """Publish the staged files as the folder's run (module docstring); returns name ->
        published path.  ``OSError`` from a removal or a rename propagates (the folder is then
        left in one of the interrupted states, all refused by :func:`read_results`)."""
        if self._writing:
            raise ResultsError(f"cannot commit {self.path}: {', '.join(p.name for p in sorted(self._writing))} still being written")
        self.phase("staged")
        order = self.publish_order()
        old = [self.entry] + [n for n in reversed(self.names) if n != self.entry] + [n for n in order if n not in self.names]
        for name in dict.fromkeys(old):
            p = self.path / name
            if p.is_file() or p.is_symlink():
                p.unlink()
                self.phase(f"removed:{name}")
        self._sync_dirs()
        self.phase("removed-old")
        published = {}
        for name in order:
            dst = self.path / name
            os.replace(self._staged[name], dst)
            del self._staged[name]
            published[name] = dst
            self.phase(f"published:{name}")
        self._sync_dirs()
        self.committed = True
        self.phase("committed")
        return published

    def _sync_dirs(self) -> None:
        """fsync the folder (and sub-folders of names) so the renames are durable (POSIX)."""
        for d in dict.fromkeys((self.path / n).parent for n in self.names):
            with contextlib.suppress(OSError, AttributeError):
                fd = os.open(d, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is not None:
            self.abort()


# ----------------------------------------------------------------------------------------
# plot
def plot_series(
    path: PathLike,
    x: Any,
    ys: Mapping[str, Any],
    xlabel: str,
    ylabel: str,
    title: str = "",
    *,
    dpi: int = 120,
) -> Path:
    """Plot one or more curves ``ys`` (label -> (M,) values) against ``x`` (M,) to a PNG
    file, atomically; returns the path.  Labels should carry units, e.g.
    ``xlabel="time [s]"``.  Uses matplotlib's Agg canvas directly (pyplot and the global
    backend are left alone).  Raises ``ImportError`` naming ``pip install
    'tissuejax[plot]'`` when matplotlib is missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(
            "plot_series needs matplotlib, which is not installed: pip install 'tissuejax[plot]'"
        ) from err
    xa = np.asarray(x, dtype=np.float64)
    if xa.ndim != 1:
        raise ValueError(f"x must be (M,), got shape {xa.shape}")
    if not ys:
        raise ValueError("ys is empty: give at least one curve {label: values}")
    curves = {}
    for label, y in ys.items():
        ya = np.asarray(y, dtype=np.float64)
        if ya.shape != xa.shape:
            raise ValueError(f"curve {label!r} has shape {ya.shape}; expected the shape of x {xa.shape}")
        curves[str(label)] = ya
    fig = Figure(figsize=(6.4, 4.0), layout="tight")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for label, ya in curves.items():
        ax.plot(xa, ya, label=label, marker="." if xa.size <= 50 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(curves) > 1 or any(curves):
        ax.legend()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


# ----------------------------------------------------------------------------------------
# progress bar
def _fmt_duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.3g}"
    if isinstance(v, np.ndarray) and v.size == 1:
        return _fmt_value(v.item())
    return str(v)


class Progress:
    """A progress bar without dependencies.

    ``Progress(total, desc, file=None (sys.stderr), enabled=None)``; use as a context
    manager and call :meth:`update` ``(n=1, **postfix)`` per step (``postfix`` values, e.g.
    ``residual=1e-9``, are shown after the bar).  On a TTY it redraws one line (percentage,
    count, elapsed < ETA, rate) at most every ``min_interval`` seconds (10 Hz); on other
    streams (logs, CI) it prints at most ``max_lines`` plain lines, one per
    ``100/max_lines`` % of ``total`` (with ``total=None``: only the final line).
    ``enabled=None`` draws when the stream exists; ``False`` is silent.  An update costs a
    clock read and a comparison; write errors on the stream disable the bar rather than
    stopping the run.
    """

    def __init__(
        self,
        total: int | None,
        desc: str = "",
        file: TextIO | None = None,
        enabled: bool | None = None,
        *,
        unit: str = "it",
        min_interval: float = 0.1,
        max_lines: int = 10,
    ) -> None:
        self.total = None if total is None else int(total)
        self.desc = desc
        self.file = sys.stderr if file is None else file
        self.enabled = (self.file is not None) if enabled is None else bool(enabled and self.file is not None)
        self.unit = unit
        self.min_interval = float(min_interval)
        self.max_lines = max(1, int(max_lines))
        self.n = 0
        self.postfix: dict[str, Any] = {}
        try:
            self.tty = bool(self.file.isatty())
        except (AttributeError, ValueError, OSError):
            self.tty = False
        self._start = time.monotonic()
        self._last_draw = -math.inf
        self._last_len = 0
        self._milestone = 0
        self._printed_n = -1
        self._closed = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` steps and set the ``postfix`` values shown after the bar.  A safe
        point for interrupts: raises ``KeyboardInterrupt`` while one is pending
        (:func:`tissuejax.interrupts.check`: a Ctrl-C or SIGTERM that a gc callback swallowed)."""
        interrupts.check()
        self.n += n
        if postfix:
            self.postfix.update(postfix)
        if not self.enabled:
            return
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw >= self.min_interval or (self.total is not None and self.n >= self.total):
                self._last_draw = now
                self._emit(self.format(now), final=False)
        elif self.total:
            mark = min(self.max_lines, self.n * self.max_lines // self.total)
            if mark > self._milestone:
                self._milestone = mark
                self._emit(self.format(), final=False)

    def close(self) -> None:
        """Draw the final state (and end the TTY line). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self.tty:
            self._emit(self.format(), final=True)
        elif self._printed_n != self.n or self._milestone == 0:
            self._emit(self.format(), final=True)

    def format(self, now: float | None = None) -> str:
        """The status line: ``desc: 40% |########            | 40/100 [00:02<00:03, 19.8 it/s] k=v``."""
        elapsed = (time.monotonic() if now is None else now) - self._start
        rate = self.n / elapsed if elapsed > 0 else math.inf
        if rate >= 1 or rate == 0 or not math.isfinite(rate):
            speed = f"{rate:.3g} {self.unit}/s" if math.isfinite(rate) else f"? {self.unit}/s"
        else:
            speed = f"{1 / rate:.3g} s/{self.unit}"
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            frac = min(1.0, self.n / self.total)
            eta = (self.total - self.n) / rate if rate > 0 and math.isfinite(rate) else math.inf
            bar = "#" * int(frac * 20)
            line = f"{head}{frac * 100:3.0f}% |{bar:<20}| {self.n}/{self.total} [{_fmt_duration(elapsed)}<{_fmt_duration(max(eta, 0.0))}, {speed}]"
        else:
            line = f"{head}{self.n} {self.unit} [{_fmt_duration(elapsed)}, {speed}]"
        if self.postfix:
            line += " " + ", ".join(f"{k}={_fmt_value(v)}" for k, v in self.postfix.items())
        return line

    def _emit(self, line: str, final: bool) -> None:
        try:
            if self.tty:
                width = shutil.get_terminal_size((80, 24)).columns - 1
                line = line[:width]
                pad = max(0, self._last_len - len(line))
                self._last_len = len(line)
                self.file.write("\r" + line + " " * pad + ("\n" if final else ""))
            else:
                self.file.write(line + "\n")
            self._printed_n = self.n
            self.file.flush()
        except (OSError, ValueError):  # closed or broken stream: stop drawing, keep running
            self.enabled = False

