"""The state checkpoint: the last good state of a run that diverged or was interrupted, in a small
HDF5 file (layout: :mod:`tissuejax.output` docstring)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from ..errors import ResultsError
from ..atomic import atomic_path
from .hdf5 import (
    FORMAT_VERSION,
    STATE_FORMAT,
    PathLike,
    create_dataset,
    h5_create,
    open_checked,
    provenance_attrs,
    read_error,
    read_tree,
    require,
    root_attrs,
    write_tree,
)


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
        with h5_create(tmp) as h:
            h.attrs.update({"format": STATE_FORMAT, "format_version": FORMAT_VERSION})
            h.attrs.update({"t": float(t), "step": int(step), "reason": str(reason)})
            if run_id is not None:
                h.attrs["run_id"] = str(run_id)
            h.attrs.update(provenance_attrs())
            create_dataset(h, "x", xa)
            if va is not None:
                create_dataset(h, "v", va)
            write_tree(h.create_group("extra"), extra if extra is not None else {})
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
    h, path = open_checked(path, STATE_FORMAT, "state")
    try:
        return _read_state_file(h, path)
    except OSError as err:
        raise read_error(path, "state", err) from None


def _read_state_file(h: h5py.File, path: Path) -> dict[str, Any]:
    with h:
        require(h, path, ["x"], h5py.Dataset, "state")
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
            "attrs": root_attrs(h),
        }
