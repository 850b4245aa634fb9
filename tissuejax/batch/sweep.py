"""The sweep: :class:`Parameter`, :class:`Sweep`, the sweep file's pydantic tables
(:class:`SweepFile`: ``tissuejax schema sweep``) and their parsing into the scenario table
(:func:`load_sweep`, :func:`parse_sweep`).  The sweep-file reference is the docstring of
:mod:`tissuejax.batch`."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Mapping, Sequence, Union

import numpy as np
from pydantic import BeforeValidator, model_validator

from ..errors import SweepError
from .. import scene as sc
from ..scene import keys, schema
from ..scene import SceneError


MODES = ("grid", "random")
SPACINGS = ("linear", "log")
DISTRIBUTIONS = ("uniform", "log_uniform")
#: overrides added to every scenario: the batch writes its own results file
_QUIET = ("output.xdmf=false", "output.hdf5=false", "output.plot=false")


# ========================================================================================
# Sweep description
@dataclasses.dataclass(frozen=True)
class Parameter:
    """One swept scene key.  ``values``: the grid values (grid mode) or the choices (random
    mode with a list); ``distribution`` "uniform" | "log_uniform" with ``low``/``high`` (random
    mode, else None); ``integer``: round numeric values."""

    key: str
    name: str
    values: tuple | None
    distribution: str | None
    low: float | None
    high: float | None
    integer: bool
    path: str


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A validated sweep: the scene (``scene_text`` and where it came from), the overrides for
    every scenario (``common``), the parameters and the scenario table (``values``, one tuple
    per scenario in parameter order)."""

    name: str
    description: str
    scene_source: str
    scene_text: str
    scene_base: str
    scene_name: str
    common: tuple[str, ...]
    mode: str
    samples: int | None
    seed: int
    chunk: int | None
    parameters: tuple[Parameter, ...]
    values: tuple[tuple, ...]
    text: str = ""

    @property
    def n_scenarios(self) -> int:
        return len(self.values)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def overrides(self, i: int) -> tuple[str, ...]:
        """The ``--set`` lines of scenario ``i`` (parameters only, without ``common``)."""
        return tuple(f"{p.key}={toml_literal(v)}" for p, v in zip(self.parameters, self.values[i]))

    def scenario(self, i: int) -> dict[str, Any]:
        """{parameter name: value} of scenario ``i``."""
        return dict(zip(self.names, self.values[i]))

    def scene(self, i: int) -> sc.Scene:
        """The validated scene of scenario ``i`` (raises :class:`~tissuejax.scene.SceneError`)."""
        return parse_scenario(self.scene_text, self.scene_base, self.scene_name, self.common + self.overrides(i))

    def fingerprint(self) -> str:
        """Hash of the scene text, the common overrides and every scenario's overrides."""
        h = hashlib.sha256()
        h.update(self.scene_text.encode())
        h.update(json.dumps([list(self.common)] + [list(self.overrides(i)) for i in range(self.n_scenarios)]).encode())
        return h.hexdigest()[:32]


def toml_literal(v: Any) -> str:
    """A TOML literal for an override value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_literal(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_literal(x)}" for k, x in v.items()) + "}"
    raise SweepError(f"cannot write {v!r} as a TOML value")


@functools.lru_cache(maxsize=8)
def _raw(text: str) -> dict:
    return tomllib.loads(text)


def parse_scenario(text: str, base: str, name: str, overrides: Sequence[str]) -> sc.Scene:
    """The validated scene of one scenario: the scene ``text`` with ``overrides`` (``--set``
    lines) and the batch's quiet output applied."""
    raw = sc.apply_overrides(_raw(text), list(overrides) + list(_QUIET))
    note = text.rstrip("\n") + "\n\n# overrides applied (tissuejax batch):\n" + "".join(f"#   {o}\n" for o in overrides)
    return sc.parse_scene(raw, text=note, base_dir=base, default_name=name)


# ========================================================================================
# The sweep file's tables (tissuejax.scene.schema models; tissuejax schema sweep)
def _number(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SweepError(f"{path} must be a number, got {keys.show(v)}")
    if not math.isfinite(float(v)):
        raise SweepError(f"{path} must be finite, got {v}")
    return float(v)


def _chunk(v: Any, path: str) -> int | str:
    return v if v == "auto" else keys.integer(1)(v, path)


def _override(v: Any, path: str) -> str:
    s = keys.string(v, path)
    if "=" not in s:
        raise SweepError(f'{path} = {s!r}: expected "key=value", e.g. "body.0.mesh.n_xy=[8, 8]"')
    return s


def _values(v: Any, path: str) -> tuple:
    vals = keys.sequence(v, path, what="values")
    if not vals:
        raise SweepError(f"{path} must not be empty")
    return tuple(vals)


Number = schema.field(_number, {"type": "number"}, float)


class SweepTable(schema.Table):
    """``[sweep]``: the scene (a .toml path relative to this file, or a built-in name), overrides
    for every scenario (``set``), the mode (grid: every combination; random: ``samples`` draws
    with ``seed``) and the scenarios per vmapped call (``chunk``)."""

    name: schema.Name | None = None
    description: schema.Str = ""
    scene: schema.Str
    set: Annotated[list[schema.field(_override, {"type": "string", "pattern": "="}, str)], BeforeValidator(lambda v: list(v) if isinstance(v, tuple) else v)] = []
    mode: schema.Choice(MODES) = "grid"
    samples: schema.Integer(1) | None = None
    seed: schema.Integer(0) | None = None
    chunk: schema.field(_chunk, {"anyOf": [{"type": "integer", "minimum": 1}, {"const": "auto"}]}, Union[int, str]) = "auto"

    @model_validator(mode="after")
    def _mode_keys(self) -> "SweepTable":
        if self.mode == "random" and self.samples is None:
            raise schema.refuse(f"{schema.HERE}.samples is required")
        if self.mode == "grid":
            for k in ("samples", "seed"):
                if k in self.model_fields_set:
                    raise schema.refuse(f'{schema.HERE}.{k} applies to mode = "random" only; a grid runs every combination')
        return self


class ParameterTable(schema.Table):
    """``[[parameter]]``: a dotted scene ``key`` and its values: a list (``values``), a range
    (``start``, ``stop``, ``num``, ``spacing``; grid mode) or a distribution (``distribution``,
    ``low``, ``high``; random mode); ``integer`` rounds them."""

    key: schema.Str
    name: schema.Name | None = None
    values: schema.field(_values, {"type": "array", "minItems": 1}, tuple) | None = None
    start: Number | None = None
    stop: Number | None = None
    num: schema.Integer(1) | None = None
    spacing: schema.Choice(SPACINGS) | None = None
    distribution: schema.Choice(DISTRIBUTIONS) | None = None
    low: Number | None = None
    high: Number | None = None
    integer: schema.Bool = False

    @model_validator(mode="after")
    def _dotted_key(self) -> "ParameterTable":
        k = self.key
        if not k or any(not p for p in k.split(".")) or "=" in k:
            raise schema.refuse(f"{schema.HERE}.key must be a dotted scene key such as body.0.material.E, got {k!r}")
        return self


class SweepFile(schema.Table):
    """A sweep file."""

    sweep: SweepTable
    parameter: schema.Tables(ParameterTable) = []


TOP_KEYS = schema.keys_of(SweepFile)
SWEEP_KEYS = schema.keys_of(SweepTable)
PARAMETER_KEYS = schema.keys_of(ParameterTable)


def _parse_parameter(pm: ParameterTable, i: int, mode: str, seen: set) -> Parameter:
    path = f"parameter[{i}]"
    key = pm.key
    name = pm.name or key
    if key in seen or name in seen:
        raise SweepError(f"{path}: the key or name {key if key in seen else name!r} is swept twice; sweep each scene key once")
    seen.update({key, name})
    integer = pm.integer
    given = pm.model_fields_set
    forms = {"values": "values" in given, "range": bool(given & {"start", "stop", "num", "spacing"}), "distribution": bool(given & {"distribution", "low", "high"})}
    used = [k for k, on in forms.items() if on]
    allowed = ("values", "range") if mode == "grid" else ("values", "distribution")
    for u in used:
        if u not in allowed:
            what = {"range": "start/stop/num/spacing", "distribution": "distribution/low/high", "values": "values"}[u]
            other = "grid" if u == "range" else "random"
            raise SweepError(
                f"{path}: {what} belong to sweep.mode = {other!r}; in {mode!r} mode give "
                + (" or ".join({"values": "values = [...]", "range": "start, stop, num", "distribution": "distribution, low, high"}[a] for a in allowed))
            )
    if len(used) != 1:
        raise SweepError(
            f"{path} ({key}): give exactly one of "
            + " or ".join({"values": "values = [...]", "range": "start, stop, num (and spacing)", "distribution": "distribution, low, high"}[a] for a in allowed)
            + (f"; got {' and '.join(used)}" if used else "")
        )

    def need(k: str) -> Any:
        if getattr(pm, k) is None:
            raise SweepError(f"{path}.{k} is required")
        return getattr(pm, k)

    rnd = lambda x: int(round(x)) if integer else x  # noqa: E731
    if used[0] == "values":
        vals = pm.values
        if any(isinstance(x, (dict, list, tuple)) for x in vals) and integer:
            raise SweepError(f"{path}.integer applies to numeric values only")
        vals = tuple(rnd(float(x)) if integer and isinstance(x, (int, float)) and not isinstance(x, bool) else x for x in vals)
        return Parameter(key, name, vals, None, None, None, integer, path)
    if used[0] == "range":
        start, stop, num = need("start"), need("stop"), need("num")
        spacing = pm.spacing or "linear"
        if spacing == "log":
            if start <= 0 or stop <= 0:
                raise SweepError(f'{path}: spacing = "log" needs start > 0 and stop > 0, got {start:g}, {stop:g}')
            pts = np.geomspace(start, stop, num)
        else:
            pts = np.linspace(start, stop, num)
        vals = tuple(rnd(float(x)) for x in pts)
        if integer and len(set(vals)) < len(vals):
            raise SweepError(f"{path}: integer = true rounds {num} points between {start:g} and {stop:g} to repeated values {list(vals)}; use fewer points or values = [...]")
        return Parameter(key, name, vals, None, None, None, integer, path)
    dist, low, high = need("distribution"), need("low"), need("high")
    if not low < high:
        raise SweepError(f"{path}: need low < high, got low = {low:g}, high = {high:g}")
    if dist == "log_uniform" and low <= 0:
        raise SweepError(f'{path}: distribution = "log_uniform" needs low > 0, got {low:g}')
    return Parameter(key, name, None, dist, low, high, integer, path)


def _draw(params: Sequence[Parameter], samples: int, seed: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    cols = []
    for p in params:
        if p.values is not None:
            col = [p.values[k] for k in rng.integers(0, len(p.values), size=samples)]
        elif p.distribution == "uniform":
            col = rng.uniform(p.low, p.high, size=samples).tolist()
        else:
            col = np.exp(rng.uniform(math.log(p.low), math.log(p.high), size=samples)).tolist()
        if p.integer:
            col = [int(round(x)) if isinstance(x, float) else x for x in col]
        cols.append(col)
    return [tuple(c[k] for c in cols) for k in range(samples)]


def _resolve_scene(value: str, base: Path, path: str) -> tuple[str, str, str, str]:
    """(source, text, base_dir, default name) of the sweep's scene."""
    p = Path(value)
    p = p if p.is_absolute() else base / p
    if value.endswith(".toml") or p.is_file():
        if not p.is_file():
            raise SweepError(f"{path}: scene file not found: {p}")
        return str(p), p.read_text(encoding="utf-8"), str(p.resolve().parent), p.stem
    try:
        bp = sc.builtin_path(value)
    except SceneError as err:
        raise SweepError(f"{path}: {err} (or give a .toml path relative to the sweep file)") from None
    return value, bp.read_text(encoding="utf-8"), str(bp.resolve().parent), value


def builtin_sweeps() -> list[str]:
    """Names of the example sweeps shipped in ``tissuejax/scenes/sweeps``."""
    from importlib import resources

    root = resources.files("tissuejax") / "scenes" / "sweeps"
    try:
        return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))
    except FileNotFoundError:
        return []


def builtin_sweep_path(name: str) -> Path:
    from importlib import resources

    return Path(str(resources.files("tissuejax") / "scenes" / "sweeps" / f"{name}.toml"))


def load_sweep(source: str | os.PathLike, *, chunk: int | None = None) -> Sweep:
    """Parse and validate a sweep: ``source`` is a ``.toml`` path, the name of a built-in sweep
    (:func:`builtin_sweeps`) or the TOML text itself.  ``chunk`` overrides ``sweep.chunk``.
    Raises :class:`SweepError` naming the key path of the first problem."""
    src = str(source)
    if isinstance(source, os.PathLike) or (("\n" not in src) and (src.endswith(".toml") or Path(src).is_file())):
        path = Path(source)
        if not path.is_file():
            raise SweepError(f"sweep file not found: {path}")
        text, base, stem = path.read_text(encoding="utf-8"), path.resolve().parent, path.stem
    elif "\n" not in src and "=" not in src and src in builtin_sweeps():
        path = builtin_sweep_path(src)
        text, base, stem = path.read_text(encoding="utf-8"), path.resolve().parent, src
    elif "\n" not in src and "=" not in src:
        names = builtin_sweeps()
        close = keys.closest(src, names)
        raise SweepError(f"sweep file not found: {src!r}{f' (did you mean the built-in sweep {close!r}?)' if close else ''}; built-in sweeps: {', '.join(names) or 'none'}")
    else:
        text, base, stem = src, Path.cwd(), "sweep"
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SweepError(f"invalid TOML in the sweep: {err}") from None
    return parse_sweep(raw, text=text, base_dir=base, default_name=stem, chunk=chunk)


def parse_sweep(raw: Mapping[str, Any] | SweepFile, *, text: str = "", base_dir: str | os.PathLike = ".", default_name: str = "sweep", chunk: int | None = None) -> Sweep:
    """Validate a parsed sweep document (see the :mod:`tissuejax.batch` docstring), or a Python-built
    :class:`SweepFile`, into a :class:`Sweep`."""
    try:
        m = schema.validate(raw, SweepFile)
        st = m.sweep
        name, desc, mode, common = st.name or default_name, st.description, st.mode, tuple(st.set)
        samples, seed = (st.samples, 0 if st.seed is None else st.seed) if mode == "random" else (None, 0)
        ch = chunk if chunk is not None else (None if st.chunk == "auto" else st.chunk)
        if ch is not None and ch < 1:
            raise SweepError(f"chunk must be >= 1, got {ch}")
        src, scene_text, scene_base, scene_name = _resolve_scene(st.scene, Path(base_dir), "sweep.scene")
        seen: set = set()
        params = tuple(_parse_parameter(p, i, mode, seen) for i, p in enumerate(m.parameter))
    except SweepError:
        raise
    except SceneError as err:
        raise SweepError(str(err)) from None
    text = text or m.to_toml()
    if not params:
        raise SweepError("the sweep needs at least one [[parameter]]")
    try:
        parse_scenario(scene_text, scene_base, scene_name, common)
    except SceneError as err:
        raise SweepError(f"sweep.set (on scene {src!r}): {err}") from None
    for p in params:
        probe = list(p.values) if p.values is not None else [int(round(p.low)) if p.integer else p.low, int(round(p.high)) if p.integer else p.high]
        for v in dict.fromkeys(map(toml_literal, probe)):
            try:
                parse_scenario(scene_text, scene_base, scene_name, common + (f"{p.key}={v}",))
            except SceneError as err:
                raise SweepError(f"{p.path} ({p.key} = {v}): the scene rejects it: {err}") from None
    if mode == "grid":
        values = tuple(itertools.product(*(p.values for p in params)))
    else:
        values = tuple(_draw(params, samples, seed))
    return Sweep(name, desc, src, scene_text, scene_base, scene_name, common, mode, samples, seed, ch, params, values, text)
