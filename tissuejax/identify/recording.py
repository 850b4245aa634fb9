r"""Recorded indentation and compression experiments: an HDF5 schema, validation on load, and
CSV import (what the identifier :mod:`tissuejax.identify` fits to).

A :class:`Recording` holds

* the **protocol**: ``"indentation"`` (a probe pressed into a body) or
  ``"platen_compression"`` (a specimen squeezed between two parallel platens);
* the **probe** (:class:`Probe`): ``sphere`` (radius), ``flat_punch`` (radius), ``echographic``
  (a rounded rectangular face of ``width`` × ``length``: a capsule of radius width/2 whose
  straight part is length − width long) or ``platen`` (an unbounded plane);
* the **specimen** (:class:`Specimen`): a mesh file or a :mod:`tissuejax.mesh` generator with
  its keyword arguments;
* **sites** (:class:`Site`): where the probe was placed — the contact point at zero
  displacement [m], the unit pressing direction (into the specimen) and the probe's long axis —
  each with one or more **trials** (:class:`Trial`): time t [s], probe displacement δ [m] along
  the pressing direction (positive into the specimen) and the measured force [N] — normal
  (positive when the specimen pushes back on the probe) or a (K,3) vector force on the probe;
* sensor noise (force and displacement standard deviations), provenance, a free-text
  description, a ``synthetic`` flag, and for synthetic data the ground truth and generator
  settings (JSON).

File layout (HDF5, SI units unless a dataset's ``units`` attribute says otherwise; every unit
in :data:`UNITS` is converted to SI on load)::

    /                      attrs format="tissuejax-recording", format_version=1, protocol,
                                 description, synthetic, created_utc, tissuejax_version
    /probe                 attrs kind, radius [m], width [m], length [m]
    /specimen              attrs source ("generator"|"file"), generator, args (JSON), file, region_names (JSON)
    /sites/<site>          attrs contact_point (3,) [m], direction (3,), axis (3,)
    /sites/<site>/<trial>  datasets time (K,) [s], displacement (K,) [m], force (K,) or (K,3) [N]
                           (attr units on each); attrs label, speed [m/s]
    /noise                 attrs force_std [N], displacement_std [m]
    /provenance            attrs (free key → str/number), e.g. source, instrument, licence, citation
    /ground_truth          attr json (synthetic data: the true parameters)
    /generator             attr json (synthetic data: the generator settings)

Loading (:func:`load`) validates everything and raises :class:`RecordingError` naming the field
and the fix: unknown or missing units, non-monotonic time, NaN/inf, missing datasets or
columns, length mismatches, zero directions, unknown protocol or probe kind.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import io as _io
import json
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

import numpy as np

from ..errors import RecordingError, SceneError
from ..scene import schema as _s

__all__ = [
    "RecordingError",
    "Probe",
    "Specimen",
    "Trial",
    "Site",
    "Recording",
    "PROTOCOLS",
    "PROBE_KINDS",
    "UNITS",
    "to_si",
    "save",
    "load",
    "read_csv",
    "geometry_from_toml",
    "FORMAT",
    "FORMAT_VERSION",
]

FORMAT = "tissuejax-recording"
FORMAT_VERSION = 1
PROTOCOLS = ("indentation", "platen_compression")
PROBE_KINDS = ("sphere", "flat_punch", "echographic", "platen")

#: accepted units per quantity → factor to SI
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "min": 60.0, "h": 3600.0},
    "length": {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "um": 1e-6, "µm": 1e-6, "in": 0.0254},
    "force": {"N": 1.0, "mN": 1e-3, "kN": 1e3, "lbf": 4.4482216152605},
}
_QUANTITY = {"time": "time", "displacement": "length", "force": "force"}


def to_si(values, unit: str, quantity: str, field: str) -> np.ndarray:
    """``values`` in ``unit`` converted to SI for ``quantity`` ("time"|"length"|"force")."""
    table = UNITS[quantity]
    u = str(unit).strip()
    key = u if u in table else None
    if key is None:  # case-insensitive, except where case matters (mN vs MN, mm vs Mm)
        ci = {k.lower(): k for k in table if k not in ("mN", "mm", "ms")}
        key = ci.get(u.lower())
    if key is None:
        raise RecordingError(f"{field}: unknown unit {unit!r} for a {quantity}; use one of {list(table)} (set the dataset's 'units' attribute, the CSV header, e.g. 'Load (N)', or --units)")
    return np.asarray(values, dtype=float) * table[key]


# ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Probe:
    """Probe geometry [m]: kind ∈ :data:`PROBE_KINDS`; ``radius`` (sphere, flat punch),
    ``width``/``length`` (echographic rounded rectangle).  A platen needs no size."""

    kind: str
    radius: float | None = None
    width: float | None = None
    length: float | None = None

    def __post_init__(self):
        if self.kind not in PROBE_KINDS:
            raise RecordingError(f"probe.kind: unknown probe {self.kind!r}; use one of {list(PROBE_KINDS)}")
        need = {"sphere": ("radius",), "flat_punch": ("radius",), "echographic": ("width", "length"), "platen": ()}[self.kind]
        for name in need:
            v = getattr(self, name)
            if v is None or not np.isfinite(v) or v <= 0:
                raise RecordingError(f"probe.{name}: a {self.kind} probe needs a finite {name} > 0 in metres, got {v!r}")
        if self.kind == "echographic" and self.length < self.width:
            raise RecordingError(f"probe.length: an echographic probe face must be at least as long as it is wide ({self.length} < {self.width} m)")


@dataclasses.dataclass(frozen=True)
class Specimen:
    """The body: ``generator`` (a :mod:`tissuejax.mesh` generator name) with ``args``, or a
    mesh ``file`` (path; relative paths are resolved against the recording's folder)."""

    generator: str | None = None
    args: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    file: str | None = None
    region_names: tuple[str, ...] | None = None

    def __post_init__(self):
        if (self.generator is None) == (self.file is None):
            raise RecordingError("specimen: give exactly one of a mesh generator (with its args) or a mesh file")
        if self.generator is not None:
            from .. import mesh as _mesh

            fn = getattr(_mesh, self.generator, None)
            if self.generator.startswith("_") or not callable(fn):
                raise RecordingError(f"specimen.generator: {self.generator!r} is not a tissuejax.mesh generator; use one of ['box', 'beam', 'cylinder', 'layered_slab', 'thigh']")

    def build(self, base_dir: str | Path = "."):
        """The specimen :class:`~tissuejax.mesh.Mesh` (generator call or mesh file read)."""
        from ..mesh import io as _io_mod
        from .. import mesh as _mesh

        if self.generator is not None:
            try:
                return getattr(_mesh, self.generator)(**dict(self.args))
            except TypeError as err:
                raise RecordingError(f"specimen.args: {err}; check the arguments of tissuejax.mesh.{self.generator}") from None
        p = Path(self.file)
        if not p.is_absolute():
            p = Path(base_dir) / p
        return _io_mod.read_mesh(p, region_names=self.region_names) if self.region_names else _io_mod.read_mesh(p)


@dataclasses.dataclass(frozen=True)
class Trial:
    """One recorded loading: time (K,) [s] strictly increasing, displacement (K,) [m] along the
    pressing direction (+ into the specimen), force (K,) [N] normal (+ when the specimen pushes
    on the probe) or (K,3) the vector force on the probe.  ``label`` (e.g. "slow"), ``speed``
    [m/s] nominal probe speed (information only)."""

    name: str
    time: np.ndarray
    displacement: np.ndarray
    force: np.ndarray
    label: str = ""
    speed: float | None = None

    def normal_force(self, direction: np.ndarray) -> np.ndarray:
        """Normal force (K,) [N]: the stored normal force, or for a vector force F on the probe
        its component against the pressing direction d: −F·d."""
        f = np.asarray(self.force)
        return f if f.ndim == 1 else -(f @ np.asarray(direction, float))


@dataclasses.dataclass(frozen=True)
class Site:
    """A probe placement: contact_point (3,) [m] where the probe touches at zero displacement,
    direction (3,) unit pressing direction, axis (3,) unit long axis of the probe face
    (echographic probes; otherwise any vector ⟂ direction), trials."""

    name: str
    contact_point: np.ndarray
    direction: np.ndarray
    axis: np.ndarray
    trials: tuple[Trial, ...]


@dataclasses.dataclass(frozen=True)
class Recording:
    """A validated experiment (module docstring).  ``base_dir`` resolves a relative mesh file."""

    protocol: str
    probe: Probe
    specimen: Specimen
    sites: tuple[Site, ...]
    description: str = ""
    synthetic: bool = False
    force_std: float | None = None
    displacement_std: float | None = None
    provenance: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    ground_truth: Mapping[str, Any] | None = None
    generator_settings: Mapping[str, Any] | None = None
    base_dir: str = "."

    def __post_init__(self):
        validate(self)

    @property
    def n_samples(self) -> int:
        return sum(len(t.time) for s in self.sites for t in s.trials)

    def summary(self) -> str:
        kind = "SYNTHETIC " if self.synthetic else ""
        lines = [f"{kind}{self.protocol} recording: probe {self.probe.kind}, {len(self.sites)} site(s), {self.n_samples} samples"]
        for s in self.sites:
            tr = ", ".join(f"{t.name} ({len(t.time)} samples, max δ {1e3 * np.max(t.displacement):.2f} mm, max F {np.max(t.normal_force(s.direction)):.3g} N)" for t in s.trials)
            lines.append(f"  {s.name}: {tr}")
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------
def _unit_vector(v, field: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise RecordingError(f"{field}: must be 3 finite numbers, got {v!r}")
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise RecordingError(f"{field}: is the zero vector; give the probe's pressing direction (e.g. [0, 0, -1])")
    return a / n


def _check_trial(t: Trial, field: str) -> None:
    for name in ("time", "displacement", "force"):
        a = np.asarray(getattr(t, name))
        if a.size == 0:
            raise RecordingError(f"{field}/{name}: is empty; a trial needs at least 2 samples")
        if not np.all(np.isfinite(a)):
            k = int(np.nonzero(~np.isfinite(a.reshape(a.shape[0], -1)).any(axis=1))[0][0])
            raise RecordingError(f"{field}/{name}: sample {k} is NaN or inf; remove or interpolate the bad rows before fitting")
    K = len(t.time)
    if K < 2:
        raise RecordingError(f"{field}: has {K} sample; a trial needs at least 2")
    if np.asarray(t.time).ndim != 1 or np.asarray(t.displacement).shape != (K,):
        raise RecordingError(f"{field}: time and displacement must be 1-D of the same length, got {np.shape(t.time)} and {np.shape(t.displacement)}")
    f = np.asarray(t.force)
    if f.shape not in ((K,), (K, 3)):
        raise RecordingError(f"{field}/force: shape {f.shape} does not match {K} time samples; give (K,) normal force or (K,3) vector force")
    dt = np.diff(np.asarray(t.time))
    if np.any(dt <= 0):
        k = int(np.nonzero(dt <= 0)[0][0])
        raise RecordingError(f"{field}/time: not strictly increasing at sample {k + 1} ({float(t.time[k])!r} then {float(t.time[k + 1])!r} s); sort the rows or drop duplicated time stamps")


def validate(rec: Recording) -> None:
    """Check a recording (raises :class:`RecordingError`)."""
    if rec.protocol not in PROTOCOLS:
        raise RecordingError(f"protocol: unknown protocol {rec.protocol!r}; use one of {list(PROTOCOLS)}")
    if not isinstance(rec.probe, Probe) or not isinstance(rec.specimen, Specimen):
        raise RecordingError("probe/specimen: must be Probe and Specimen objects")
    if rec.protocol == "platen_compression" and rec.probe.kind != "platen":
        raise RecordingError(f"probe.kind: platen_compression needs probe kind 'platen', got {rec.probe.kind!r}")
    if not rec.sites:
        raise RecordingError("sites: the recording has no sites; add at least one site with one trial")
    names = [s.name for s in rec.sites]
    if len(set(names)) != len(names):
        raise RecordingError(f"sites: site names must be unique, got {names}")
    for s in rec.sites:
        field = f"sites/{s.name}"
        _unit_vector(s.direction, f"{field}.direction")
        _unit_vector(s.axis, f"{field}.axis")
        cp = np.asarray(s.contact_point, float)
        if cp.shape != (3,) or not np.all(np.isfinite(cp)):
            raise RecordingError(f"{field}.contact_point: must be 3 finite coordinates in metres, got {s.contact_point!r}")
        if not s.trials:
            raise RecordingError(f"{field}: has no trials; add a group with time, displacement and force")
        for t in s.trials:
            _check_trial(t, f"{field}/{t.name}")
    for name in ("force_std", "displacement_std"):
        v = getattr(rec, name)
        if v is not None and (not np.isfinite(v) or v < 0):
            raise RecordingError(f"noise.{name}: must be a finite value >= 0, got {v!r}")


# ------------------------------------------------------------------------------------------
def _attr_str(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def save(rec: Recording, path: str | Path) -> Path:
    """Write ``rec`` to ``path`` (HDF5, SI units, atomic: temp name then rename)."""
    import h5py

    from ..atomic import atomic_path
    from ..version import __version__

    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs.update(
                format=FORMAT,
                format_version=FORMAT_VERSION,
                protocol=rec.protocol,
                description=rec.description,
                synthetic=bool(rec.synthetic),
                created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                tissuejax_version=__version__,
            )
            g = f.create_group("probe")
            g.attrs["kind"] = rec.probe.kind
            for k in ("radius", "width", "length"):
                if getattr(rec.probe, k) is not None:
                    g.attrs[k] = float(getattr(rec.probe, k))
            g = f.create_group("specimen")
            sp = rec.specimen
            g.attrs["source"] = "generator" if sp.generator else "file"
            if sp.generator:
                g.attrs["generator"] = sp.generator
                g.attrs["args"] = json.dumps(dict(sp.args), default=_json_default)
            else:
                g.attrs["file"] = str(sp.file)
            if sp.region_names:
                g.attrs["region_names"] = json.dumps(list(sp.region_names))
            gs = f.create_group("sites")
            for s in rec.sites:
                gg = gs.create_group(s.name)
                gg.attrs.update(contact_point=np.asarray(s.contact_point, float), direction=np.asarray(s.direction, float), axis=np.asarray(s.axis, float))
                for t in s.trials:
                    gt = gg.create_group(t.name)
                    gt.attrs["label"] = t.label
                    if t.speed is not None:
                        gt.attrs["speed"] = float(t.speed)
                    for name, unit in (("time", "s"), ("displacement", "m"), ("force", "N")):
                        d = gt.create_dataset(name, data=np.asarray(getattr(t, name), float))
                        d.attrs["units"] = unit
            g = f.create_group("noise")
            for k in ("force_std", "displacement_std"):
                if getattr(rec, k) is not None:
                    g.attrs[k] = float(getattr(rec, k))
            g = f.create_group("provenance")
            for k, v in dict(rec.provenance).items():
                g.attrs[k] = v if isinstance(v, (int, float, str, bool)) else json.dumps(v, default=_json_default)
            if rec.ground_truth is not None:
                f.create_group("ground_truth").attrs["json"] = json.dumps(rec.ground_truth, default=_json_default)
            if rec.generator_settings is not None:
                f.create_group("generator").attrs["json"] = json.dumps(rec.generator_settings, default=_json_default)
    return path


def _read_dataset(g, name: str, field: str, quantity: str) -> np.ndarray:
    if name not in g:
        raise RecordingError(f"{field}/{name}: missing dataset; every trial needs 'time' [s], 'displacement' [m] and 'force' [N]")
    d = g[name]
    unit = _attr_str(d.attrs.get("units", {"time": "s", "length": "m", "force": "N"}[quantity]))
    return to_si(d[()], unit, quantity, f"{field}/{name}")


def load(path: str | Path) -> Recording:
    """Read and validate a recording file (raises :class:`RecordingError` naming the problem)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording {str(path)!r} not found")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise RecordingError(f"{path}: not an HDF5 file ({err}); CSV tables are imported with tissuejax.identify.recording.read_csv / `tissuejax fit --data FILE.csv`") from None
    with f:
        fmt = _attr_str(f.attrs.get("format", ""))
        if fmt != FORMAT:
            raise RecordingError(f"{path}: attribute format is {fmt!r}, expected {FORMAT!r}; is this a tissuejax recording?")
        ver = int(f.attrs.get("format_version", 0))
        if ver > FORMAT_VERSION:
            raise RecordingError(f"{path}: format_version {ver} is newer than this tissuejax reads ({FORMAT_VERSION}); upgrade tissuejax")
        for grp in ("probe", "specimen", "sites"):
            if grp not in f:
                raise RecordingError(f"/{grp}: missing group; see the recording schema in tissuejax.identify.recording")
        protocol = _attr_str(f.attrs.get("protocol", ""))
        pa = f["probe"].attrs
        if "kind" not in pa:
            raise RecordingError("/probe.kind: missing attribute; set it to one of " + str(list(PROBE_KINDS)))
        probe = Probe(_attr_str(pa["kind"]), *(float(pa[k]) if k in pa else None for k in ("radius", "width", "length")))
        sa = f["specimen"].attrs
        region_names = tuple(json.loads(_attr_str(sa["region_names"]))) if "region_names" in sa else None
        if "generator" in sa:
            specimen = Specimen(generator=_attr_str(sa["generator"]), args=json.loads(_attr_str(sa.get("args", "{}"))), region_names=region_names)
        elif "file" in sa:
            specimen = Specimen(file=_attr_str(sa["file"]), region_names=region_names)
        else:
            raise RecordingError("/specimen: give attribute 'generator' (with 'args' JSON) or 'file' (a mesh path)")
        sites = []
        for sname in f["sites"]:
            g = f["sites"][sname]
            field = f"/sites/{sname}"
            for k in ("contact_point", "direction"):
                if k not in g.attrs:
                    raise RecordingError(f"{field}.{k}: missing attribute (3 numbers; contact point in m, pressing direction unit vector)")
            d = _unit_vector(g.attrs["direction"], f"{field}.direction")
            axis = g.attrs["axis"] if "axis" in g.attrs else np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            trials = []
            for tname in g:
                gt = g[tname]
                tf = f"{field}/{tname}"
                trials.append(
                    Trial(
                        tname,
                        _read_dataset(gt, "time", tf, "time"),
                        _read_dataset(gt, "displacement", tf, "length"),
                        _read_dataset(gt, "force", tf, "force"),
                        label=_attr_str(gt.attrs.get("label", "")),
                        speed=float(gt.attrs["speed"]) if "speed" in gt.attrs else None,
                    )
                )
            sites.append(Site(sname, np.asarray(g.attrs["contact_point"], float), d, _unit_vector(axis, f"{field}.axis"), tuple(trials)))
        noise = f["noise"].attrs if "noise" in f else {}
        prov = {k: (v.item() if hasattr(v, "item") else _attr_str(v)) for k, v in (f["provenance"].attrs.items() if "provenance" in f else [])}
        gt_json = json.loads(_attr_str(f["ground_truth"].attrs["json"])) if "ground_truth" in f else None
        gen_json = json.loads(_attr_str(f["generator"].attrs["json"])) if "generator" in f else None
        return Recording(
            protocol=protocol,
            probe=probe,
            specimen=specimen,
            sites=tuple(sites),
            description=_attr_str(f.attrs.get("description", "")),
            synthetic=bool(f.attrs.get("synthetic", False)),
            force_std=float(noise["force_std"]) if "force_std" in noise else None,
            displacement_std=float(noise["displacement_std"]) if "displacement_std" in noise else None,
            provenance=prov,
            ground_truth=gt_json,
            generator_settings=gen_json,
            base_dir=str(path.parent),
        )


# ------------------------------------------------------------------------------------------
# CSV import
_COLUMN_PATTERNS = {
    "time": re.compile(r"^\s*(time|t)\b", re.I),
    "displacement": re.compile(r"(disp|compression|extension|position|depth|indent|stroke|deflection|\bz\b)", re.I),
    "force": re.compile(r"(load|force|\bf\b)", re.I),
}
_UNIT_IN_NAME = re.compile(r"[\(\[]\s*([^\)\]]+?)\s*[\)\]]")


def _float_row(cells: Sequence[str]) -> list[float] | None:
    try:
        vals = [float(c) for c in cells if c.strip() != ""]
    except ValueError:
        return None
    return vals if len(vals) >= 2 else None


def _one_number(cells: Sequence[str]) -> bool:
    """True for a row with exactly one non-empty cell, a number (a one-column table)."""
    vals = [c for c in cells if c.strip() != ""]
    if len(vals) != 1:
        return False
    try:
        float(vals[0])
    except ValueError:
        return False
    return True


def _parse_value_with_unit(text: str) -> tuple[float, str] | None:
    m = re.match(r"^\s*([-+0-9.eE]+)\s*([A-Za-zµ/]*)\s*;?\s*$", text)
    if not m:
        return None
    try:
        return float(m.group(1)), m.group(2)
    except ValueError:
        return None


def _header_metadata(lines: Sequence[str]) -> dict[str, Any]:
    """``key: value`` lines before the table (e.g. Instron exports: "Cylinder Diameter: 50mm;")."""
    meta: dict[str, Any] = {}
    for ln in lines:
        s = ln.strip().rstrip(";").strip()
        if ":" in s:
            k, v = s.split(":", 1)
            key = k.strip()
            pv = _parse_value_with_unit(v)
            unit_in_key = _UNIT_IN_NAME.search(key)
            if pv is not None:
                val, unit = pv
                if not unit and unit_in_key:
                    unit = unit_in_key.group(1)
                meta[_UNIT_IN_NAME.sub("", key).strip().lower()] = (val, unit)
            else:
                meta[key.lower()] = v.strip()
        elif s:
            meta.setdefault("_lines", []).append(s)
    return meta


def _length_si(val_unit: tuple[float, str], field: str) -> float:
    val, unit = val_unit
    return float(to_si(val, unit or "m", "length", field))


def read_csv(
    path: str | Path,
    *,
    protocol: str | None = None,
    probe: Probe | None = None,
    specimen: Specimen | None = None,
    contact_point: Sequence[float] | None = None,
    direction: Sequence[float] | None = None,
    axis: Sequence[float] | None = None,
    columns: Mapping[str, str | int] | None = None,
    units: Mapping[str, str] | None = None,
    speed: float | None = None,
    description: str | None = None,
    force_std: float | None = None,
    provenance: Mapping[str, Any] | None = None,
    max_displacement: float | None = None,
) -> Recording:
    """Import a lab table: header lines (free text and ``key: value`` metadata), one row of
    column names, then numeric rows.  Two columns are (displacement, force); three or more need
    time, displacement and force columns, found by name (``Time``, ``Compression`` /
    ``Displacement`` / ``Extension`` / ``Position`` / ``Depth``, ``Load`` / ``Force``) or given
    in ``columns`` (name or 0-based index).  Units come from the column names ("Load (N)",
    "Compression (mm)") or ``units`` (e.g. ``{"displacement": "mm"}``); a column whose unit is
    not known is an error.  Without a time column, time = displacement / ``speed`` [m/s] (or the
    ``Speed (mm/min)`` header), else the sample index with a note (rate effects then cannot be
    fitted).  Geometry: the arguments, else the header (``Cylinder Diameter`` / ``Height`` and
    "Compression test" → a cylinder between platens).  ``max_displacement`` [m] keeps the rows
    up to that displacement (e.g. the small-strain part)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CSV file {str(path)!r} not found")
    text = path.read_text(encoding="utf-8-sig", errors="replace")
    delim = ";" if text.count(";") > text.count(",") * 2 and text.count(",") < 5 else ","
    rows = list(csv.reader(_io.StringIO(text), delimiter=delim))
    start = next((i for i, r in enumerate(rows) if _float_row(r) is not None), None)
    if start is None:
        single = next((i for i, r in enumerate(rows) if _one_number(r)), None)
        if single is not None:
            raise RecordingError(
                f"{path}: the numeric rows have one column only (line {single + 1}: {','.join(rows[single]).strip()[:40]!r}); "
                f"the table needs at least two numeric columns (displacement, force) separated by {delim!r} "
                "(another delimiter, e.g. tabs or spaces, is not read: convert the file to CSV)"
            )
        raise RecordingError(f"{path}: no numeric rows found; the table needs at least two numeric columns (displacement, force)")
    header = None
    if start > 0 and _float_row(rows[start - 1]) is None and len([c for c in rows[start - 1] if c.strip()]) >= 2:
        header = [c.strip() for c in rows[start - 1]]
    meta = _header_metadata([",".join(r) for r in rows[: start - (1 if header else 0)]])
    data_rows = []
    for i, r in enumerate(rows[start:], start=start + 1):
        if not any(c.strip() for c in r):
            continue
        try:
            data_rows.append([float(c) if c.strip() != "" else math.nan for c in r])
        except ValueError:
            raise RecordingError(f"{path}: line {i} is not numeric ({','.join(r)[:60]!r}); remove trailing text or fix the cell") from None
    ncol = max(len(r) for r in data_rows)
    data = np.full((len(data_rows), ncol), np.nan)
    for i, r in enumerate(data_rows):
        data[i, : len(r)] = r
    names = header if header is not None else [f"column {k}" for k in range(ncol)]
    units = dict(units or {})

    def find(role: str) -> int | None:
        if columns and role in columns:
            c = columns[role]
            if isinstance(c, int):
                if not 0 <= c < ncol:
                    raise RecordingError(f"{path}: column index {c} for {role} is outside 0..{ncol - 1}")
                return c
            if c not in names:
                raise RecordingError(f"{path}: no column named {c!r} for {role}; the columns are {names}")
            return names.index(c)
        if header is None:
            return None
        for k, nm in enumerate(names):
            if _COLUMN_PATTERNS[role].search(_UNIT_IN_NAME.sub("", nm)):
                return k
        return None

    idx = {role: find(role) for role in ("time", "displacement", "force")}
    if idx["displacement"] is None or idx["force"] is None:
        if header is None and ncol == 2:
            idx = {"time": None, "displacement": 0, "force": 1}
        elif header is None and ncol >= 3:
            idx = {"time": 0, "displacement": 1, "force": 2}
        else:
            missing = [r for r in ("displacement", "force") if idx[r] is None]
            raise RecordingError(
                f"{path}: missing column(s) {missing}; the columns are {names}; name them or pass columns={{'displacement': ..., 'force': ...}} (CLI: --columns displacement=NAME,force=NAME)"
            )
    vals, found_units = {}, {}
    for role, k in idx.items():
        if k is None:
            continue
        unit = units.get(role)
        if unit is None and header is not None:
            m = _UNIT_IN_NAME.search(names[k])
            unit = m.group(1) if m else None
        if unit is None:
            raise RecordingError(
                f"{path}: the unit of the {role} column ({names[k]!r}) is not given; put it in the header, e.g. 'Load (N)', or pass units={{'{role}': ...}} (CLI: --units {role}=UNIT)"
            )
        col = data[:, k]
        bad = ~np.isfinite(col)
        if np.any(bad):
            raise RecordingError(f"{path}: column {names[k]!r} ({role}) has a missing or NaN value at data row {int(np.nonzero(bad)[0][0]) + 1}; fill or remove the row")
        vals[role] = to_si(col, unit, _QUANTITY[role], f"{path}: column {names[k]!r}")
        found_units[role] = unit
    disp, force = vals["displacement"], vals["force"]
    time_note = None
    if "time" in vals:
        t = vals["time"]
    else:
        sp = speed
        if sp is None and "speed" in meta and isinstance(meta["speed"], tuple):
            v, u = meta["speed"]
            u = u or "mm/min"
            num, _, den = u.partition("/")
            sp = float(to_si(v, num or "mm", "length", "header speed") / to_si(1.0, den or "s", "time", "header speed"))
        if sp is not None and sp > 0:
            if np.any(np.diff(disp) <= 0):
                raise RecordingError(f"{path}: without a time column, time is displacement / speed, which needs a strictly increasing displacement; add a time column")
            t = (disp - disp[0]) / sp
            time_note = f"time = displacement / {sp:.4g} m/s"
        else:
            t = np.arange(disp.size, dtype=float)
            time_note = "no time column: time is the sample index (rate effects cannot be fitted)"
    if max_displacement is not None:
        keep = np.arange(disp.size) <= (np.nonzero(disp <= max_displacement)[0].max() if np.any(disp <= max_displacement) else 0)
        t, disp, force = t[keep], disp[keep], force[keep]
    # geometry
    prov = {"source_file": path.name, "imported_from": "csv", "units": json.dumps(found_units)}
    if time_note:
        prov["time_note"] = time_note
    lines = " ".join(meta.get("_lines", [])).lower()
    if specimen is None and "diameter" in " ".join(k for k in meta if isinstance(meta[k], tuple)):
        dkey = next(k for k in meta if "diameter" in k and isinstance(meta[k], tuple))
        hkey = next((k for k in meta if "height" in k and isinstance(meta[k], tuple)), None)
        if hkey is None:
            raise RecordingError(f"{path}: the header gives a diameter but no height; pass the specimen geometry (--specimen cylinder:radius=...,height=...)")
        R = 0.5 * _length_si(meta[dkey], f"header {dkey!r}")
        H = _length_si(meta[hkey], f"header {hkey!r}")
        specimen = Specimen(generator="cylinder", args={"radius": R, "height": H})
        if protocol is None and ("compression" in lines or "compression" in " ".join(names).lower()):
            protocol = "platen_compression"
    for k, v in meta.items():
        if k != "_lines":
            prov[f"header_{k}"] = f"{v[0]} {v[1]}".strip() if isinstance(v, tuple) else str(v)
    if meta.get("_lines"):
        prov["header_text"] = " | ".join(meta["_lines"])
    prov.update(dict(provenance or {}))
    if protocol is None:
        raise RecordingError(f"{path}: the protocol is not known from the file; pass protocol='indentation' or 'platen_compression' (CLI: --protocol, or a geometry TOML)")
    if specimen is None:
        raise RecordingError(f"{path}: the specimen geometry is not known from the file; pass it (CLI: --specimen GENERATOR:key=value,... or --geometry FILE.toml)")
    if probe is None:
        if protocol == "platen_compression":
            probe = Probe("platen")
        else:
            raise RecordingError(f"{path}: the probe geometry is not known; pass it (CLI: --probe sphere:radius=0.005, or a geometry TOML)")
    if protocol == "platen_compression" and contact_point is None:
        if specimen.generator == "cylinder":
            a = dict(specimen.args)
            o = np.asarray(a.get("origin", (0.0, 0.0, 0.0)), float)
            contact_point = o + np.array([0.0, 0.0, float(a["height"])])
            direction = direction or (0.0, 0.0, -1.0)
    if contact_point is None or direction is None:
        raise RecordingError(f"{path}: the probe pose (contact_point, direction) is not given; pass them (geometry TOML [site] contact_point, direction)")
    d = _unit_vector(direction, "site.direction")
    ax = axis if axis is not None else np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    trial = Trial("trial0", t, disp, force, label="csv", speed=speed)
    return Recording(
        protocol=protocol,
        probe=probe,
        specimen=specimen,
        sites=(Site("site0", np.asarray(contact_point, float), d, _unit_vector(ax, "site.axis"), (trial,)),),
        description=description if description is not None else f"imported from {path.name}" + (f" ({meta['_lines'][0]})" if meta.get("_lines") else ""),
        synthetic=False,
        force_std=force_std,
        provenance=prov,
        base_dir=str(path.parent),
    )


class ProbeGeometry(_s.Table):
    """The probe [m]: kind, radius (sphere, flat punch), width and length (echographic)."""

    kind: _s.Choice(PROBE_KINDS)
    radius: _s.Real("(0, inf)") | None = None
    width: _s.Real("(0, inf)") | None = None
    length: _s.Real("(0, inf)") | None = None


class SiteTable(_s.Table):
    """Where the probe touches [m]: the contact point, the pressing direction, the probe axis."""

    contact_point: _s.Vector(3) | None = None
    direction: _s.Direction | None = None
    axis: _s.Direction | None = None


def _column(v: Any, path: str) -> str | int:
    if isinstance(v, int) and not isinstance(v, bool):
        return _s.keys.integer(0)(v, path)
    return _s.keys.string(v, path)


Column = _s.field(_column, {"anyOf": [{"type": "string"}, {"type": "integer", "minimum": 0}]}, Union[str, int])


class Columns(_s.Table):
    """CSV columns by name or 0-based index."""

    time: Column | None = None
    displacement: Column | None = None
    force: Column | None = None


class Units(_s.Table):
    """Units of the CSV columns (e.g. "mm", "N", "s")."""

    time: _s.Choice(tuple(UNITS["time"])) | None = None
    displacement: _s.Choice(tuple(UNITS["length"])) | None = None
    force: _s.Choice(tuple(UNITS["force"])) | None = None


class GeometryFile(_s.Table):
    """A recording's geometry file: the protocol, the probe, the specimen mesh, the contact
    site, the CSV columns and units, the indentation speed [m/s] and the force noise [N]."""

    protocol: _s.Choice(PROTOCOLS) | None = None
    description: _s.Str | None = None
    probe: ProbeGeometry | None = None
    specimen: _s.MeshTable | None = None
    site: SiteTable | None = None
    columns: Columns | None = None
    units: Units | None = None
    speed: _s.Real("(0, inf)") | None = None
    force_std: _s.Real("(0, inf)") | None = None


def geometry_from_toml(path: str | Path) -> dict[str, Any]:
    """Keyword arguments for :func:`read_csv` from a small TOML file (its tables:
    :class:`GeometryFile`; ``tissuejax schema geometry``)::

        protocol = "indentation"            # or "platen_compression"
        description = "..."
        [probe]     kind = "sphere", radius = 0.005       (m; echographic: width, length)
        [specimen]  generator = "box", nx = 8, ...  |  file = "mesh.vtu"
        [site]      contact_point = [x, y, z], direction = [dx, dy, dz], axis = [...]
        [columns]   time = "Time (s)", displacement = "...", force = "..."
        [units]     displacement = "mm", force = "N", time = "s"
        speed = 1e-4        # m/s, when there is no time column

    Every key is checked: an unknown key is an error naming the valid ones and the closest."""
    import tomllib

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as err:
        raise RecordingError(f"{path}: invalid TOML: {err}") from None
    try:
        m = _s.validate(raw, GeometryFile)
    except SceneError as err:
        raise RecordingError(f"{path}: {err}") from None
    out: dict[str, Any] = {k: getattr(m, k) for k in ("protocol", "description", "speed", "force_std") if getattr(m, k) is not None}
    if m.probe is not None:
        out["probe"] = Probe(m.probe.kind, **{k: getattr(m.probe, k) for k in ("radius", "width", "length") if getattr(m.probe, k) is not None})
    if m.specimen is not None:
        sp = m.specimen
        if isinstance(sp, _s.MeshFile):
            f = Path(sp.file)
            out["specimen"] = Specimen(file=str(f if f.is_absolute() else (path.parent / f)), region_names=None if sp.region_names is None else tuple(sp.region_names))
        else:
            args = {k: getattr(sp, k) for k in sp.model_fields_set if k not in ("generator", "node_sets")}
            if "layers" in args:
                args["layers"] = tuple((x.name, x.thickness, x.cells) for x in args["layers"])
            out["specimen"] = Specimen(generator=sp.generator, args=args)
    if m.site is not None:
        out.update({k: getattr(m.site, k) for k in ("contact_point", "direction", "axis") if getattr(m.site, k) is not None})
    if m.columns is not None:
        out["columns"] = {k: v for k, v in m.columns.model_dump().items() if v is not None}
    if m.units is not None:
        out["units"] = {k: v for k, v in m.units.model_dump().items() if v is not None}
    return out
