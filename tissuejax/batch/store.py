"""The batch results file: one HDF5 row per scenario, created with every row pending,
committed chunk by chunk (atomic copy-on-write), checked on resume and read back
(:func:`read_batch`).  Its schema is in the docstring of :mod:`tissuejax.batch`."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import h5py
import numpy as np

from ..errors import SweepError
from .. import output
from ..atomic import atomic_path
from .sweep import Sweep, toml_literal

FORMAT = "tissuejax-batch"
FORMAT_VERSION = 1


# ========================================================================================
# The results file
def _strings(n: int, value: str = "") -> np.ndarray:
    return np.array([value] * n, dtype=object)


def _create_file(path: Path, sweep: Sweep) -> None:
    n = sweep.n_scenarios
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs.update(
                {
                    "format": FORMAT,
                    "format_version": FORMAT_VERSION,
                    "sweep": sweep.name,
                    "scene": sweep.scene_source,
                    "fingerprint": sweep.fingerprint(),
                    "n_scenarios": n,
                    "mode": sweep.mode,
                    **output.provenance_attrs(),
                }
            )
            s = h5py.string_dtype()
            f.create_dataset("sweep_text", data=sweep.text, dtype=s)
            f.create_dataset("scene_text", data=sweep.scene_text, dtype=s)
            f.create_dataset("common_overrides", data=np.array(list(sweep.common) or [""], dtype=object), dtype=s)
            g = f.create_group("parameters")
            for k, p in enumerate(sweep.parameters):
                col = [v[k] for v in sweep.values]
                if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in col):
                    ds = g.create_dataset(p.name, data=np.asarray(col, np.float64))
                else:
                    ds = g.create_dataset(p.name, data=np.array([toml_literal(v) for v in col], dtype=object), dtype=s)
                ds.attrs["key"] = p.key
            f.create_dataset("overrides", data=np.array(["\n".join(sweep.overrides(i)) for i in range(n)], dtype=object), dtype=s)
            f.create_dataset("done", data=np.zeros(n, bool))
            f.create_dataset("status", data=_strings(n, "pending"), dtype=s)
            f.create_dataset("message", data=_strings(n), dtype=s)
            f.create_dataset("path", data=_strings(n), dtype=s)
            f.create_dataset("chunk", data=np.full(n, -1, np.int64))
            f.create_dataset("wall_s", data=np.full(n, np.nan))
            f.create_dataset("newton_iterations", data=np.full(n, -1, np.int64))
            f.create_dataset("n_frames", data=np.zeros(n, np.int64))
            for grp in ("frames", "tools", "probes"):
                f.create_group(grp)


def _framed(f: h5py.File, name: str, n: int, row_value: np.ndarray, dtype=np.float64) -> h5py.Dataset:
    """The (S, F, ...) dataset ``name`` (created NaN-filled, resized along F when needed)."""
    a = np.asarray(row_value)
    tail = a.shape[1:]
    F = a.shape[0]
    if name not in f:
        fill = np.nan if np.dtype(dtype).kind == "f" else -1
        f.create_dataset(name, shape=(n, max(F, 1)) + tail, maxshape=(n, None) + tail, dtype=dtype, fillvalue=fill, chunks=(1, max(F, 1)) + tail)
    ds = f[name]
    if ds.shape[1] < F:
        ds.resize(F, axis=1)
    return ds


def _commit(path: Path, rows: Mapping[int, dict], chunk_no: int) -> None:
    """Write finished rows atomically: copy the file, write the rows and their done flags,
    flush, fsync, rename over the original."""
    with atomic_path(path) as tmp:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            n = int(f.attrs["n_scenarios"])
            for i, r in rows.items():
                f["status"][i] = r["status"]
                f["message"][i] = r["message"][:20000]
                f["path"][i] = r.get("path", "")
                f["chunk"][i] = chunk_no
                f["wall_s"][i] = float(r.get("wall_s", np.nan))
                f["newton_iterations"][i] = int(r.get("iterations", 0))
                row = r.get("row")
                if row is not None:
                    nf = len(row["t"])
                    f["n_frames"][i] = nf
                    if nf:
                        _framed(f, "frames/t", n, row["t"])[i, :nf] = row["t"]
                        _framed(f, "frames/load", n, row["load"])[i, :nf] = row["load"]
                        _framed(f, "frames/iterations", n, row["iterations"], np.int64)[i, :nf] = row["iterations"]
                        for tn, tv in row["tools"].items():
                            _framed(f, f"tools/{tn}/force", n, tv["force"])[i, :nf] = tv["force"]
                            _framed(f, f"tools/{tn}/position", n, tv["position"])[i, :nf] = tv["position"]
                        for pn, pv in row["probes"].items():
                            if len(pv):
                                _framed(f, f"probes/{pn}", n, pv)[i, :nf] = pv
                    for tn, tv in row["tools"].items():
                        name = f"tools/{tn}/peak_force"
                        if name not in f:
                            f.create_dataset(name, data=np.full(n, np.nan))
                        f[name][i] = tv["peak_force"]
                f["done"][i] = True
            f.flush()


def _check_file(path: Path, sweep: Sweep) -> np.ndarray:
    """The done mask of an existing results file of this sweep (errors if it is another's)."""
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise SweepError(f"{path} is not a readable HDF5 file ({err}); delete it or use --overwrite") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise SweepError(f"{path} is not a tissuejax batch results file (format {f.attrs.get('format')!r}); choose another --out")
        if f.attrs.get("fingerprint") != sweep.fingerprint() or int(f.attrs["n_scenarios"]) != sweep.n_scenarios:
            raise SweepError(
                f"{path} was written by a different sweep (other scene text, overrides or scenarios: fingerprint "
                f"{f.attrs.get('fingerprint')} != {sweep.fingerprint()}); resume only with the same sweep, or use another --out / --overwrite"
            )
        return np.asarray(f["done"][()], bool)


def read_batch(path: str | os.PathLike) -> dict[str, Any]:
    """Read a batch results file into nested dicts of NumPy arrays (schema: :mod:`tissuejax.batch` docstring);
    ``attrs`` holds the file attributes."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"batch results file not found: {path}")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != FORMAT:
            raise SweepError(f"{path} is not a tissuejax batch results file")
        out = output.read_tree(f)
        out["attrs"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
    return out


def _file_summary(path: Path) -> dict[str, Any]:
    with h5py.File(path, "r") as f:
        st = f["status"].asstr()[()]
        done = np.asarray(f["done"][()], bool)
        n = int(f.attrs["n_scenarios"])
    vals, cnt = np.unique(np.asarray(st, dtype=str), return_counts=True)
    c = dict(zip(vals.tolist(), cnt.tolist()))
    return {"n_scenarios": n, "done": int(done.sum()), "completed": c.get("completed", 0), "failed": c.get("failed", 0), "invalid": c.get("invalid", 0), "pending": c.get("pending", 0)}
