"""The HDF5 layer shared by the results file and the state checkpoint (:mod:`tissuejax.output`
docstring): format constants, provenance attributes, files written through a Python file object,
nested dicts as groups, and checked opening with clear errors."""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import importlib.metadata
import os
import platform
import re
import sys
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import h5py
import numpy as np

from ..errors import ResultsError
from ..atomic import is_temp_of

PathLike = str | os.PathLike

RESULTS_FORMAT = "tissuejax-results"
STATE_FORMAT = "tissuejax-state"
FORMAT_VERSION = 1

_COMPRESS_MIN_BYTES = 16 * 1024


@contextlib.contextmanager
def h5_create(path: PathLike) -> Iterator[h5py.File]:
    """A new HDF5 file at ``path``, written through a Python file object so that a failing
    write raises ``OSError`` with its errno (:mod:`tissuejax.output` docstring).  Closed (and flushed) on exit."""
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
        from ..version import __version__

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
# HDF5 helpers
def create_dataset(group: h5py.Group, name: str, value: Any) -> h5py.Dataset:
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


def read_dataset(ds: h5py.Dataset) -> Any:
    """A dataset's value: string datasets as ``str`` (or arrays of ``str``), others as NumPy values."""
    if h5py.check_string_dtype(ds.dtype) is not None:
        v = ds.asstr()[()]
        return v if isinstance(v, str) else np.array(v.tolist(), dtype=str).reshape(ds.shape)
    return ds[()]


def check_key(key: Any, where: str) -> str:
    """``key`` as the name of an HDF5 member; :class:`ResultsError` (naming ``where``) when it cannot be one."""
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


def write_tree(group: h5py.Group, tree: Any) -> None:
    """Nested dicts (or NamedTuples) -> groups; leaves -> datasets; ``None`` leaves are skipped."""
    for key, value in _tree_items(tree):
        key = check_key(key, group.name)
        if value is None:
            continue
        if _is_tree(value):
            write_tree(group.create_group(key), value)
        else:
            create_dataset(group, key, value)


def read_tree(group: h5py.Group) -> dict[str, Any]:
    """The nested dict stored under ``group`` (one HDF5 group per level, as ``/params``):
    datasets as NumPy arrays (0-d ones as NumPy scalars), string datasets as ``str`` (or arrays
    of ``str``)."""
    return {k: read_tree(v) if isinstance(v, h5py.Group) else read_dataset(v) for k, v in group.items()}


def open_checked(path: PathLike, fmt: str, what: str) -> tuple[h5py.File, Path]:
    """Open an HDF5 file for reading after checking it exists, is HDF5 and has ``format == fmt``
    with a ``format_version`` this code reads."""
    path = Path(path)
    if not path.exists():
        orphans = _temporaries_of(path)
        hint = f" (an interrupted run left {orphans[0].name} beside it: its outputs were never published; run it again)" if orphans else ""
        raise FileNotFoundError(errno.ENOENT, f"{what} file not found: {path}{hint}", str(path))
    if path.is_dir():
        raise ResultsError(f"{path} is a directory; give the path of a {what} file (.h5)")
    try:
        hdf5 = h5py.is_hdf5(path)
        f = h5py.File(path, "r") if hdf5 else None
    except OSError as err:
        raise read_error(path, what, err) from None
    if not hdf5:
        raise ResultsError(f"{path} is not an HDF5 file, so not a tissuejax {what} file (truncated or another format?)")
    try:
        found = f.attrs.get("format")
        if found != fmt:
            raise ResultsError(f"{path} is not a tissuejax {what} file: root attribute 'format' is {found!r}, expected {fmt!r}")
        version = f.attrs.get("format_version")
        if version is None:
            raise ResultsError(f"{path}: the root attribute 'format_version' is missing")
        if int(version) > FORMAT_VERSION:
            raise ResultsError(f"{path} has format_version {int(version)}, newer than this tissuejax reads ({FORMAT_VERSION}): upgrade tissuejax")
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


def read_error(path: Path, what: str, err: OSError) -> OSError:
    """h5py's ``OSError`` on reading ``path``, as a clear error: a ``PermissionError`` for an
    unreadable file, else a :class:`ResultsError` (truncated or corrupt file)."""
    code = err.errno
    if code is None:
        m = re.search(r"errno = (\d+)", str(err))
        code = int(m.group(1)) if m else None
    if code in (errno.EACCES, errno.EPERM):
        return PermissionError(errno.EACCES, f"cannot read the {what} file {path}: permission denied; fix its permissions (chmod u+r)", str(path))
    first = str(err).splitlines()[0] if str(err) else type(err).__name__
    return ResultsError(f"{path}: this {what} file cannot be read ({first}); it is truncated or corrupt (an interrupted copy, a full disk?): write it again, e.g. rerun the scene")


def require(f: h5py.File, path: Path, names: Sequence[str], kind: type, what: str) -> None:
    """Check that ``names`` are members of ``f`` of ``kind`` (``h5py.Dataset`` or ``h5py.Group``), else :class:`ResultsError`."""
    missing = [n for n in names if not isinstance(f.get(n), kind)]
    if missing:
        label = "dataset" if kind is h5py.Dataset else "group"
        raise ResultsError(f"{path}: corrupt {what} file: missing {label}(s) {', '.join('/' + m for m in missing)}")


def root_attrs(f: h5py.File) -> dict[str, Any]:
    """The root attributes of ``f`` as a dict (NumPy scalars as Python values)."""
    out = {}
    for k, v in f.attrs.items():
        out[k] = v.item() if isinstance(v, np.generic) else v
    return out
