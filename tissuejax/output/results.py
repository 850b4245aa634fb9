"""The HDF5 results file of a run (schema: :mod:`tissuejax.output` docstring): writing, reading
and validating it, and the run-id check of its companion files."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence
from xml.etree import ElementTree as ET

import h5py
import numpy as np

from ..errors import ResultsError
from ..atomic import atomic_path
from .hdf5 import (
    FORMAT_VERSION,
    RESULTS_FORMAT,
    PathLike,
    check_key,
    create_dataset,
    h5_create,
    open_checked,
    provenance_attrs,
    read_dataset,
    read_error,
    read_tree,
    require,
    root_attrs,
    write_tree,
)
from .xdmf import XDMF_SUFFIXES

STATUSES: tuple[str, ...] = ("completed", "diverged", "interrupted", "failed")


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
    tool_torques: Any | None = None,
    tool_contact_facets: Any | None = None,
    tool_contact_area: Any | None = None,
    tool_contact_zones: Any | None = None,
    solver_stats: Mapping[str, Any] | None = None,
    outputs: Mapping[str, Any] | None = None,
    params: Any | None = None,
    scene_text: str = "",
    status: str = "completed",
    message: str = "",
    run_id: str | None = None,
    run_files: Mapping[str, str] | None = None,
) -> Path:
    """Write the results of a run to one HDF5 file (schema: :mod:`tissuejax.output` docstring), atomically;
    returns the path.

    ``times`` (F,) [s]; ``positions`` (F, N, 3) [m]; ``tool_forces`` (F, n_tools, 3) [N];
    ``tool_positions`` (F, n_tools, 3) [m]; ``tool_torques`` (F, n_tools, 3) [N·m] (optional:
    the torque on each tool about its position); ``tool_names`` n_tools names (default
    ``tool0``, ``tool1``, ...); ``tool_contact_facets`` (F, n_tools) int: surface facets in
    each tool's contact zones, ``tool_contact_area`` (F, n_tools) [m²]: their area,
    ``tool_contact_zones`` (F, n_tools) int: connected zones (each optional); ``solver_stats`` and ``outputs``: name -> (F, ...) arrays;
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
    for key, value in (("forces", tool_forces), ("positions", tool_positions), ("torques", tool_torques)):
        if value is not None:
            a = _per_frame(f"tool_{key}", np.asarray(value, dtype=np.float64), f)
            if a.ndim != 3 or a.shape[2] != 3:
                raise ResultsError(f"tool_{key} has shape {a.shape}; expected (F, n_tools, 3)")
            tools[key] = a
    for key, value, dt in (("contact_facets", tool_contact_facets, np.int64), ("contact_area", tool_contact_area, np.float64), ("contact_zones", tool_contact_zones, np.int64)):
        if value is not None:
            a = _per_frame(f"tool_{key}", np.asarray(value, dtype=dt), f)
            if a.ndim != 2:
                raise ResultsError(f"tool_{key} has shape {a.shape}; expected (F, n_tools)")
            tools[key] = a
    n_tools = {a.shape[1] for a in tools.values()}
    if len(n_tools) > 1:
        raise ResultsError(f"the tool arrays ({', '.join('tool_' + k for k in tools)}) disagree on the number of tools: {sorted(n_tools)}")
    if tool_names is None:
        names = [f"tool{i}" for i in range(n_tools.pop())] if n_tools else []
    else:
        names = [str(s) for s in ([tool_names] if isinstance(tool_names, str) else tool_names)]
        if n_tools and len(names) != next(iter(n_tools)):
            raise ResultsError(f"{len(names)} tool_names for {next(iter(n_tools))} tools in the tool arrays")
    stats = {check_key(k, "solver_stats"): _per_frame(f"solver_stats[{k!r}]", v, f) for k, v in (solver_stats or {}).items()}
    outs = {check_key(k, "outputs"): _per_frame(f"outputs[{k!r}]", v, f) for k, v in (outputs or {}).items()}
    if not isinstance(scene_text, str):
        raise ResultsError(f"scene_text must be the scene's TOML text (str), got {type(scene_text).__name__}")
    companions = {}
    for kind, name in (run_files or {}).items():
        kind, name = check_key(kind, "run_files"), str(name)
        if not name or Path(name).name != name:
            raise ResultsError(f"run_files[{kind!r}] = {name!r} must be a file name in the folder of the results file")
        companions[f"{kind}_file"] = name

    path = Path(path)
    with atomic_path(path) as tmp:
        with h5_create(tmp) as h:
            h.attrs.update({"format": RESULTS_FORMAT, "format_version": FORMAT_VERSION})
            h.attrs.update({"status": status, "message": str(message), "n_frames": f})
            if run_id is not None:
                h.attrs["run_id"] = str(run_id)
            h.attrs.update(companions)
            h.attrs.update(provenance_attrs())
            create_dataset(h, "times", t)
            if pos is not None:
                create_dataset(h, "positions", pos)
            g = h.create_group("tools")
            g.create_dataset("names", data=np.array(names, dtype=object), dtype=h5py.string_dtype(), shape=(len(names),))
            for key, a in tools.items():
                create_dataset(g, key, a)
            for group, values in (("solver", stats), ("outputs", outs)):
                gr = h.create_group(group)
                for k, a in values.items():
                    create_dataset(gr, k, a)
            write_tree(h.create_group("params"), params if params is not None else {})
            create_dataset(h, "scene", scene_text)
    return path


def read_results(path: PathLike, *, load_positions: bool = True, check_run: bool = True) -> dict[str, Any]:
    """Read and validate a file of :func:`write_results`.

    Returns a dict with the keyword names of :func:`write_results` (``times``,
    ``positions`` (``None`` if absent or ``load_positions=False``), ``tool_forces``,
    ``tool_positions``, ``tool_torques``, ``tool_names`` (list), ``tool_contact_facets``,
    ``tool_contact_area``, ``tool_contact_zones`` (each ``None`` if absent, e.g. in files
    written before they existed), ``solver_stats``, ``outputs``, ``params``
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
    h, path = open_checked(path, RESULTS_FORMAT, "results")
    try:
        out = _read_results_file(h, path, load_positions)
    except OSError as err:  # a dataset that cannot be read: a corrupt file
        raise read_error(path, "results", err) from None
    if check_run:
        _check_companions(path, out["attrs"])
    return out


def _run_id_of(path: Path) -> str | None:
    """The ``run_id`` of a run file: an HDF5 root attribute, or the ``Information`` element
    of an ``.xdmf``; ``None`` when it has none.  Raises :class:`ResultsError` for a file that
    cannot be read."""
    try:
        if path.suffix.lower() in XDMF_SUFFIXES:
            info = ET.parse(path).getroot().find("./Domain/Information[@Name='run_id']")
            return None if info is None else info.get("Value")
        with h5py.File(path, "r") as h:
            v = h.attrs.get("run_id")
    except (OSError, ET.ParseError) as err:
        raise ResultsError(f"{path} cannot be read ({str(err).splitlines()[0] if str(err) else type(err).__name__}); it is truncated or corrupt: run the scene again") from None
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
        require(h, path, ["times", "scene", "tools/names"], h5py.Dataset, "results")
        require(h, path, ["solver", "outputs", "params"], h5py.Group, "results")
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
            return read_dataset(ds)

        names = [str(s) for s in h["tools/names"].asstr()[()].tolist()]
        out = {
            "times": t,
            "positions": frames("positions") if load_positions else None,
            "tool_forces": frames("tools/forces", (len(names), 3)),
            "tool_positions": frames("tools/positions", (len(names), 3)),
            "tool_torques": frames("tools/torques", (len(names), 3)),
            "tool_names": names,
            "tool_contact_facets": frames("tools/contact_facets", (len(names),)),
            "tool_contact_area": frames("tools/contact_area", (len(names),)),
            "tool_contact_zones": frames("tools/contact_zones", (len(names),)),
            "solver_stats": {k: frames(f"solver/{k}") for k in h["solver"]},
            "outputs": {k: frames(f"outputs/{k}") for k in h["outputs"]},
            "params": read_tree(h["params"]),
            "scene_text": read_dataset(h["scene"]),
            "status": str(h.attrs["status"]),
            "message": str(h.attrs["message"]),
            "attrs": root_attrs(h),
        }
    if out["positions"] is not None and (out["positions"].ndim != 3 or out["positions"].shape[2] != 3):
        raise ResultsError(f"{path}: /positions has shape {out['positions'].shape}; expected (F, N, 3)")
    return out
