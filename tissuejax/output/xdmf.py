"""XDMF 3 time series (``NAME.xdmf`` + ``NAME.h5``) that ParaView opens: the one frame writer of
FEM and long-element runs (file layout: :mod:`tissuejax.output` docstring)."""

from __future__ import annotations

import contextlib
import copy
import math
import os
import sys
import uuid
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, ContextManager, Mapping
from xml.etree import ElementTree as ET

import h5py
import numpy as np
from meshio.xdmf import TimeSeriesWriter

from ..errors import ResultsError
from ..atomic import atomic_path
from ..mesh.io import mesh_to_meshio
from ..mesh import Mesh, SurfaceMesh

PathLike = str | os.PathLike

_XI_INCLUDE = "{http://www.w3.org/2003/XInclude}include"
#: the file name suffixes of an XDMF index
XDMF_SUFFIXES = (".xdmf", ".xmf")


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
        raise ValueError(f"{what} {name!r} has shape {a.shape}; XDMF takes scalars (n,), vectors (n, 3), symmetric tensors (n, 6) or tensors (n, 9) / (n, 3, 3)")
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
    raise TypeError(f"an XDMF series needs a tissuejax Mesh (tetrahedra) or SurfaceMesh (triangles), got {type(mesh).__name__}; wrap points and triangles as SurfaceMesh(points, triangles)")


def _check_xdmf_path(path: PathLike) -> Path:
    path = Path(path)
    if path.suffix.lower() not in XDMF_SUFFIXES:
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

    def __init__(
        self, path: PathLike, mesh: Mesh | SurfaceMesh, *, cell_data: Mapping[str, Any] | None = None, run_id: str | None = None, opener: Callable[[Path], ContextManager[Path]] = atomic_path
    ) -> None:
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
