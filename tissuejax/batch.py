r"""Batch scenarios: a grid or random sweep over parameters of one scene, run with ``jax.vmap``
in chunks, one HDF5 row per scenario, resumable, optionally on a Dask ``distributed`` cluster.

Python API: :func:`load_sweep` (a sweep file or its text → a validated :class:`Sweep`),
:func:`run_sweep` (run it into one HDF5 file), :func:`read_batch` (read that file back).
Command line: ``tissuejax batch SWEEP.toml [--out FILE] [--resume | --overwrite] [--chunk N]
[--loop] [--dask ADDRESS|local] [--workers N] [--no-progress] [--json]``.

Sweep file (strict keys like scene files; SI units as in the scene)
------------------------------------------------------------------

``[sweep]``
    ``name`` (default: the file stem), ``description``, ``scene`` (required: a built-in scene
    name, see ``tissuejax scenes``, or a ``.toml`` path relative to the sweep file), ``set`` =
    ["key=value", ...] (overrides applied to every scenario, exactly like ``tissuejax run
    --set``, e.g. a smaller mesh), ``mode`` = ``"grid"`` (default: the Cartesian product of
    the parameter values, first parameter slowest) | ``"random"`` (``samples`` independent
    draws, numpy ``default_rng(seed)``, one parameter after the other), ``samples`` (random:
    required, >= 1), ``seed`` (random: default 0), ``chunk`` = ``"auto"`` (default: from the
    memory estimate below) or an integer >= 1 (scenarios per vmapped call).

``[[parameter]]`` (one or more)
    ``key`` (required: a dotted scene key as for ``--set``, e.g.
    ``"body.0.material.regions.skin.E"``, ``"tool.0.contact.stiffness"``,
    ``"tool.0.trajectory.depth"``, ``"solver.n_steps"``), ``name`` (the column name in the
    results file, default the key).  Values, grid mode: ``values = [...]`` (any TOML values)
    or ``start``, ``stop``, ``num`` (>= 1), ``spacing`` = ``"linear"`` (default) |
    ``"log"`` (geometric, start and stop > 0); random mode: ``distribution`` = ``"uniform"``
    | ``"log_uniform"`` with ``low`` < ``high`` (log: > 0), or ``values = [...]`` (a uniform
    choice); ``integer = true`` rounds numeric draws and grid points to integers.

Every key is checked (an unknown key names the closest valid one), and every parameter key is
checked against the scene by parsing the scene with that parameter's extreme or listed values,
so a misspelt scene key (``body.0.material.regions.skin.EE``) or an out-of-range value fails
before anything runs, with the scene's own message.

How scenarios run
-----------------

Each scenario is the base scene with the ``set`` overrides and its parameter values applied
(``tissuejax run --set`` semantics), built by :func:`tissuejax.scene.build`.  Two paths:

* **vmapped** (scenes whose solver is ``"static"``: kinds static and quasistatic).  The
  scenario's (system, drive, params, amg, plan) PyTree is flattened; parameters that only
  change *leaf values* (material E/ν/ρ, contact stiffness, load magnitudes, tool depth and
  trajectory, gravity, prescribed displacements, solve duration) are stacked along a batch
  axis and the same Newton solve the scene runner uses (``static.equilibrium`` from the
  contact predictor's warm start, one call per load/time point) runs under ``jax.vmap`` for a
  whole chunk at once.  Which leaves vary is found by building the group's first scenario
  and, per swept parameter, one scenario that differs only in that parameter; every other
  scenario of a chunk is checked leaf by leaf against the first (a scenario that differs
  anywhere else runs on the per-scenario path).  The last chunk of a group is padded by
  repeating its last scenario (results discarded) so every call reuses one compiled function.
  Note that under ``vmap`` Newton (and CG inside it) iterates until every member of the chunk
  has converged, converged members are frozen, so their results equal the unbatched solve;
  the per-member iteration counts are kept.  A finished member's inner loops (CG, line
  search) exit at once and the solver's rarely taken branches (PSD re-solve, gradient
  fallback) run only when some member takes them (:func:`tissuejax.linalg.linear.lazy_cond`,
  whose own batching rule makes it one unbatched ``lax.cond``: 256 slab scenarios 0.63 →
  0.23 s each once it stopped being hoisted out of its loop); even so every batched
  iteration computes every member, so on a CPU — where a single solve's array operations are
  already vectorised — the vmapped chunk is slower than the loop (vmap/loop 0.53 since the
  CG products run in the block-DIA layout, :func:`tissuejax.linalg.sparse.operator`: 0.21
  against 0.11 s per scenario; it was 1.01 before, ``experiments/bench_batch.py``); it pays
  off where one member's arrays are too small to fill the machine (GPU).  On a CPU use
  ``loop=True`` / ``--loop``.  Without any waiting (a chunk of 8 copies of one scenario) a
  chunk costs 177 ms per member against 154 ms alone, and one block-Jacobi CG iteration 12.9
  against 14.7 µs per member: one member's solve already fills the vector units, so on a
  CPU batching can only save dispatch overhead.  Since the block-DIA product and the tangent
  assembly carry their own batching rules (:func:`tissuejax.linalg.sparse.assemble`,
  :func:`tissuejax.linalg.amg.block_matvec`) such a chunk costs 1.03–1.15× a member alone
  (1.21–1.25× before); a chunk's arrays no longer fit the L2 cache that one member's do.
  The profile below predates these fixes.  Measured on the small slab sweep (chunk of 8, 8 load points): a
  member alone needs 4–6 Newton iterations per point and 70–230 CG iterations per Newton
  iteration; the chunk runs 5–9 Newton iterations per point (its slowest member's) with
  130–390 CG iterations each, ≈ 6× one member's CG work, while one batched CG iteration
  costs 56 µs per member against 100 µs alone (the batch-first block matvec: 54 µs per member
  against 65 µs; a batch-last layout measured 19–23 µs).  A lock-step prototype (every member
  its own Newton/CG iterations, Newton updates for a few members per tick, batch-last CG
  state) removed the waiting but its per-member Newton updates (scatter of the tangent
  blocks into the batch-last state) ran the chunk in 5.6 s against 1.64 s for the loop (0.29×),
  so it was not kept.  A member that does not converge at some point is
  re-run alone on the per-scenario path (which halves failed steps).
* **per-scenario** (everything else).  Parameters that change *topology or shapes* (mesh
  resolution, the number of load/time steps, the law, solver options such as ``max_iter`` or
  ``linear``, the tool shape) make the scenarios differ in PyTree structure, so they are
  grouped by that structure: each group is vmapped on its own (one compile per group).
  Dynamic scenes (implicit/explicit/ode solvers) run scenario by scenario through the scene
  runner itself (:mod:`tissuejax.scene`), with its step halving.

``linear = "direct"`` and ``precond = "lu"`` solve on the host (SciPy, ``pure_callback``): under
``vmap`` they run one member after the other, so use ``linear = "cg"`` (the example sweep
does) for throughput.

Chunk size (``chunk = "auto"``): the working set of one scenario is estimated as
8 bytes × (2 · Σ_terms E·(3k)² element-Hessian entries + 3 · 9 B tangent-block entries + 40 · 3N
vector entries) plus its varying leaves; the chunk is the largest size within the memory
budget (a quarter of the available memory, at most 2 GiB, see :func:`choose_chunk`), capped at
64 scenarios (8 on the CPU backend, where larger chunks wait longer for their slowest member:
on the small slab sweep chunks of 2 / 4 / 8 took 1.03 / 1.22 / 1.37 s per scenario in one run,
a chunk of 64 2.44 s in another; the loop is faster still, 0.36 s against 1.50 s for chunks
of 16 in a third, so on a CPU use ``loop=True`` / ``--loop``) and at the group size (with several threads or Dask workers: at least one chunk
per thread or worker).  XLA's own estimate of a compiled chunk's buffers (``Compiled.memory_analysis``) is
reported as ``xla_bytes`` in the summary for comparison (it is not used to resize chunks).

Chunks of similar scenarios: a chunk iterates until its slowest member has converged, so
the members of a vmapped group are ordered by :func:`similar_order` (a k-d split of the
swept parameters' ranks) before they are cut into chunks; the chunks are cut from the whole
group, so a resumed sweep re-forms the same ones (64 random slab materials, chunks of 8:
212 ms per scenario in index order, 188 ms in k-d chunks, 177 ms for 8 copies of one
scenario, i.e. no waiting at all).

Parallelism: ``threads`` (default :func:`default_threads`: the CPU cores on the CPU backend)
runs chunks side by side on worker threads of this process — a compiled XLA call releases
the GIL — and commits each as it finishes (256 slab scenarios on 2 cores: loop 151 → 96 ms,
vmapped chunks 269 → 154 ms per scenario).  One hazard of XLA's CPU runtime is handled:
LAPACK's batched kernels (``eigh``, ``inv``, ``det``, ``cholesky`` …) split their batch over
XLA's intra-op pool and block a pool thread until it is done, so two at once on a 2-core
machine deadlocked (both pool threads waiting, the CPU idle).  The built-in solves call no
LAPACK kernel (3×3 closed forms and Jacobi instead), and any compiled step whose HLO has a
LAPACK call, and every scene-runner scenario, runs under one process-wide lock.
``dask = "local"`` instead runs chunks as tasks on a ``distributed.LocalCluster`` (one
single-threaded process per core, process-level parallelism); ``experiments/bench_batch.py``
measures both.

Results file (HDF5, ``format = "tissuejax-batch"``, one row per scenario)
-------------------------------------------------------------------------

``parameters/<name>`` (S,) the parameter values; ``overrides`` (S,) the ``--set`` lines of each
scenario; ``done`` (S,) bool completed-mask; ``status`` (S,) "pending" | "completed" |
"failed" (SolverError, non-finite values) | "invalid" (the scene rejects the values);
``message`` (S,); ``path`` (S,) "vmap" | "loop" | "single" (how it ran; "single" also for a
vmapped member re-run alone); ``chunk`` (S,) the chunk it ran in; ``wall_s`` (S,) its wall time
[s] (a vmapped chunk's time divided by its members); ``newton_iterations`` (S,); ``n_frames``
(S,); ``frames/t``, ``frames/load`` (S, F) the time [s] and load factor of each frame
(NaN-padded to the longest scenario); ``frames/iterations`` (S, F); ``tools/<tool>/force``
(S, F, 3) the reaction force ON the tool [N]; ``tools/<tool>/position`` (S, F, 3) [m];
``tools/<tool>/peak_force`` (S,) the largest indentation force −R·d [N] (largest ‖R‖ for a
tool without a direction), as in ``tissuejax run``'s summary; ``probes/<probe>`` (S, F) or
(S, F, 3) the scene's probes per frame.  Attributes: ``sweep``, ``scene``, ``fingerprint``
(of the scene text and every scenario's overrides), ``n_scenarios``, software versions.

Interruption and resumption: every finished chunk is committed atomically (the file is copied
to a temporary name, the rows and their ``done`` flags written, flushed, fsynced and renamed
over the original with ``os.replace``), so Ctrl-C or a kill at any moment leaves the last
committed file intact.  ``resume=True`` (``--resume``) reopens it, checks the fingerprint (the
same scenarios) and runs only the rows whose ``done`` flag is false; nothing finished is lost
or repeated.  Failed and invalid scenarios are finished rows (recorded with their message).

Dask (``dask="local"`` or a scheduler address ``"tcp://host:8786"``, or a
``distributed.Client``): each chunk becomes one task ``_run_chunk(payload)`` whose payload holds
the scene text and the scenarios' overrides (no arrays, no compiled functions); workers build,
compile once per process and return plain NumPy rows, which the client commits to the same
HDF5 file as they complete.  Workers need tissuejax (and its dependencies) installed, and
scene files that reference mesh files need those files at the same paths on the workers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import queue
import shutil
import threading
import time
import tomllib
from pathlib import Path
from typing import Annotated, Any, Callable, Mapping, Sequence, Union

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from pydantic import BeforeValidator, model_validator

from .errors import SweepError
from . import output, tools
from . import interrupts
from . import scene as sc
from .scene import keys, schema
from .precision import enable_x64, x64_enabled
from .atomic import atomic_path
from .scene import SceneError, SolverError
from .solvers import static

__all__ = [
    "SweepError",
    "Parameter",
    "Sweep",
    "load_sweep",
    "builtin_sweeps",
    "run_sweep",
    "read_batch",
    "choose_chunk",
    "scenario_bytes",
    "similar_order",
    "default_threads",
    "FORMAT",
]

FORMAT = "tissuejax-batch"
FORMAT_VERSION = 1

MODES = ("grid", "random")
SPACINGS = ("linear", "log")
DISTRIBUTIONS = ("uniform", "log_uniform")
#: overrides added to every scenario: the batch writes its own results file
_QUIET = ("output.xdmf=false", "output.hdf5=false", "output.plot=false")
#: chunk size limits of the automatic choice: on accelerators, and on the CPU backend where a
#: larger chunk only waits longer for its slowest member (small slab sweep, seconds per
#: scenario, each run on a differently loaded machine: chunks 2 / 4 / 8 1.03 / 1.22 / 1.37;
#: chunk 16 1.50 with the loop at 0.36; chunk 64 2.44)
MAX_CHUNK = 64
MAX_CHUNK_CPU = 8


def _max_chunk() -> int:
    """The automatic chunk cap for the default JAX backend."""
    return MAX_CHUNK_CPU if jax.default_backend() == "cpu" else MAX_CHUNK
#: default memory budget cap [bytes]
MAX_BUDGET = 2 * 1024**3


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
        return tuple(f"{p.key}={_toml(v)}" for p, v in zip(self.parameters, self.values[i]))

    def scenario(self, i: int) -> dict[str, Any]:
        """{parameter name: value} of scenario ``i``."""
        return dict(zip(self.names, self.values[i]))

    def scene(self, i: int) -> sc.Scene:
        """The validated scene of scenario ``i`` (raises :class:`~tissuejax.scene.SceneError`)."""
        return _scene(self.scene_text, self.scene_base, self.scene_name, self.common + self.overrides(i))

    def fingerprint(self) -> str:
        """Hash of the scene text, the common overrides and every scenario's overrides."""
        h = hashlib.sha256()
        h.update(self.scene_text.encode())
        h.update(json.dumps([list(self.common)] + [list(self.overrides(i)) for i in range(self.n_scenarios)]).encode())
        return h.hexdigest()[:32]


def _toml(v: Any) -> str:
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
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    raise SweepError(f"cannot write {v!r} as a TOML value")


@functools.lru_cache(maxsize=8)
def _raw(text: str) -> dict:
    return tomllib.loads(text)


def _scene(text: str, base: str, name: str, overrides: Sequence[str]) -> sc.Scene:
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
        raise SweepError(f"{path} = {s!r}: expected \"key=value\", e.g. \"body.0.mesh.n_xy=[8, 8]\"")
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
                    raise schema.refuse(f"{schema.HERE}.{k} applies to mode = \"random\" only; a grid runs every combination")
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
            raise SweepError(f"{path}: {what} belong to sweep.mode = {other!r}; in {mode!r} mode give " + (" or ".join({"values": "values = [...]", "range": "start, stop, num", "distribution": "distribution, low, high"}[a] for a in allowed)))
    if len(used) != 1:
        raise SweepError(f"{path} ({key}): give exactly one of " + " or ".join({"values": "values = [...]", "range": "start, stop, num (and spacing)", "distribution": "distribution, low, high"}[a] for a in allowed) + (f"; got {' and '.join(used)}" if used else ""))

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
                raise SweepError(f"{path}: spacing = \"log\" needs start > 0 and stop > 0, got {start:g}, {stop:g}")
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
        raise SweepError(f"{path}: distribution = \"log_uniform\" needs low > 0, got {low:g}")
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
    """Validate a parsed sweep document (see the module docstring), or a Python-built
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
        _scene(scene_text, scene_base, scene_name, common)
    except SceneError as err:
        raise SweepError(f"sweep.set (on scene {src!r}): {err}") from None
    for p in params:
        probe = list(p.values) if p.values is not None else [int(round(p.low)) if p.integer else p.low, int(round(p.high)) if p.integer else p.high]
        for v in dict.fromkeys(map(_toml, probe)):
            try:
                _scene(scene_text, scene_base, scene_name, common + (f"{p.key}={v}",))
            except SceneError as err:
                raise SweepError(f"{p.path} ({p.key} = {v}): the scene rejects it: {err}") from None
    if mode == "grid":
        values = tuple(itertools.product(*(p.values for p in params)))
    else:
        values = tuple(_draw(params, samples, seed))
    return Sweep(name, desc, src, scene_text, scene_base, scene_name, common, mode, samples, seed, ch, params, values, text)


# ========================================================================================
# Scenario structure: which PyTree leaves vary, which scenarios share a compiled function
def _solver_data(built: sc.Built) -> tuple:
    return (built.system, built.drive, built.params, built.amg, built.plan)


def _leaves(built: sc.Built) -> tuple[list, Any]:
    return jax.tree_util.tree_flatten(_solver_data(built))


def _points(scene: sc.Scene) -> tuple[tuple[tuple[float, float], ...], tuple[float, float], tuple[bool, ...], bool]:
    """The (t, s) points a static/quasistatic run solves, its start point, which points are
    frames, and whether the rest state is a frame (as :func:`tissuejax.scene.run_scene`)."""
    s = scene.solver
    if scene.kind == "static":
        pts = tuple((k / s.load_steps, k / s.load_steps) for k in range(1, s.load_steps + 1))
        return pts, (0.0, 0.0), (True,) * len(pts), True
    times = list(s.times) if s.times else list(np.linspace(0.0, s.duration, s.n_steps + 1))
    first = [(float(times[0]), k / s.load_steps) for k in range(1, s.load_steps + 1)]
    pts = tuple(first + [(float(t), 1.0) for t in times[1:]])
    return pts, (float(times[0]), 0.0), (False,) * (len(first) - 1) + (True,) * len(times), False


def _signature(built: sc.Built) -> tuple:
    """What must agree for two scenarios to share one vmapped call: the PyTree structure and
    leaf shapes, the solver options, the number of points, frames, tools and probes."""
    leaves, treedef = _leaves(built)
    scene = built.scene
    pts, _, rec, rest = _points(scene)
    return (
        treedef,
        tuple((np.shape(l), _dtype(l)) for l in leaves),
        scene.solver.newton,
        scene.kind,
        len(pts),
        rec,
        rest,
        scene.output.every,
        tuple((t.name, t.nodes.tobytes(), np.asarray(t.weights).tobytes(), None if t.direction is None else t.direction.tobytes(), t.start.tobytes()) for t in built.tools),
        tuple((p.name, p.type, None if p.nodes is None else p.nodes.tobytes(), p.component, p.term) for p in built.probes),
        built.mesh.nodes.tobytes(),
    )


def _dtype(a: Any) -> str:
    d = getattr(a, "dtype", None)
    return np.dtype(d if d is not None else np.asarray(a).dtype).str


def _same_leaf(a: Any, b: Any) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))


def _vmappable(scene: sc.Scene) -> bool:
    return scene.solver.type == "static"


# ========================================================================================
# The vmapped static path
@functools.lru_cache(maxsize=32)
def _step_fn(options, treedef, varying: tuple[int, ...], n_leaves: int, tool_names: tuple[str, ...], batched: bool) -> Callable:
    """One load/time point for one scenario (or, ``batched``, a chunk under ``jax.vmap``):
    (varying leaves, fixed leaves, tool nodes, tool weights, x, a, b) → (x*, stats, tool
    forces (T,3), tool positions (T,3)); a, b the (t, s) of the previous and this point."""
    fixed = tuple(i for i in range(n_leaves) if i not in set(varying))

    def step(vary, rest, tnodes, tweights, x, a, b):
        leaves = [None] * n_leaves
        for i, v in zip(varying, vary):
            leaves[i] = v
        for i, v in zip(fixed, rest):
            leaves[i] = v
        system, drive, params, amg, plan = jax.tree_util.tree_unflatten(treedef, leaves)
        dt = x.dtype
        pa = drive.params_at(params, a[0], a[1])
        pb = drive.params_at(params, b[0], b[1])
        x0 = sc.contact_predictor(pa, pb, x, tool_names, tnodes)
        x1, info = static.equilibrium(system, pb, x0, drive.targets_at(b[0], b[1]), options=options, amg=amg, plan=plan)
        res = info.residuals
        last = jnp.take(res, info.iterations)
        forces = [tools.reaction_force(x1, pb[n]["tool"], pb[n], nodes=tnodes[k], weights=tweights[k]) for k, n in enumerate(tool_names)]
        pos = [pb[n]["tool"].position.astype(dt) for n in tool_names]
        F = jnp.stack(forces) if forces else jnp.zeros((0, 3), dt)
        P = jnp.stack(pos) if pos else jnp.zeros((0, 3), dt)
        stats = {"iterations": info.iterations, "converged": info.converged, "status": info.status, "residual": last, "inner": jnp.sum(info.inner_iterations)}
        return x1, stats, F, P

    if batched:
        step = jax.vmap(step, in_axes=(0, None, None, None, 0, 0, 0))
    return jax.jit(step)


_COMPILED: dict = {}
_COMPILE_LOCK = threading.Lock()  # chunk threads share compiled calls: compile each key once
#: held while a computation that may call a LAPACK kernel runs (and around every scene-runner
#: scenario): LAPACK's batched kernels split their batch over XLA's intra-op pool and block a
#: pool thread until it is done, so two of them at once on as many pool threads as cores
#: deadlock (seen on 2 cores: both pool threads waiting, the CPU idle).  The built-in static
#: solves call none (tests/test_batch.py::test_static_step_calls_no_lapack_kernel).
_EXCLUSIVE = threading.Lock()
_LAPACK: dict = {}


def scenario_bytes(built: sc.Built, varying: Sequence[int] = ()) -> int:
    """Estimated working set of one scenario's Newton solve [bytes] (module docstring):
    8 · (2 Σ E (3k)² + 27 B + 120 N) plus the varying leaves."""
    system = built.system
    N = system.n_nodes
    elem = 0
    for b, spec in zip(system.bodies, system.specs):
        if spec.hessian is not None:
            conn = getattr(b, "tets", None)
            if conn is None and isinstance(b, Mapping) and "nodes" in b:
                elem += int(np.shape(b["nodes"])[0]) * 9
            elif conn is not None:
                k = int(np.shape(conn)[1])
                elem += int(np.shape(conn)[0]) * (3 * k) ** 2
    B = 0
    if system.pattern is not None:
        B = int(np.shape(system.pattern.row)[0]) if hasattr(system.pattern, "row") else 0
    leaves, _ = _leaves(built)
    vary = sum(np.asarray(leaves[i]).nbytes for i in varying)
    return int(8 * (2 * elem + 27 * B + 120 * N) + vary)


def _available_memory() -> int:
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:
        try:
            return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            return 4 * 1024**3


def choose_chunk(per_scenario: int, n: int, budget: int | None = None, max_chunk: int | None = None) -> int:
    """Scenarios per vmapped call: the most that fit ``budget`` bytes (default a quarter of
    the available memory, at most 2 GiB) at ``per_scenario`` bytes each, at most ``max_chunk``
    (default :data:`MAX_CHUNK_CPU` on the CPU backend, :data:`MAX_CHUNK` otherwise) and at
    most ``n`` (the scenarios to run)."""
    max_chunk = _max_chunk() if max_chunk is None else max_chunk
    if budget is None:
        budget = min(_available_memory() // 4, MAX_BUDGET)
    fit = max(1, int(budget // max(per_scenario, 1)))
    return int(max(1, min(fit, max_chunk, n)))


def _compiled(fn: Callable, key: tuple, args: tuple) -> Any:
    shapes = tuple((np.shape(a), _dtype(a)) for a in jax.tree_util.tree_leaves(args))
    k = (key, shapes)
    with _COMPILE_LOCK:
        if k not in _COMPILED:
            _COMPILED[k] = fn.lower(*args).compile()
        return _COMPILED[k]


def _exclusive(compiled: Any) -> Any:
    """The context a call of ``compiled`` runs in: :data:`_EXCLUSIVE` if its HLO has a LAPACK
    custom call, else none."""
    k = id(compiled)
    if k not in _LAPACK:
        try:
            _LAPACK[k] = "lapack" in compiled.as_text().lower()
        except Exception:  # noqa: BLE001 - no HLO text: assume the worst
            _LAPACK[k] = True
    return _EXCLUSIVE if _LAPACK[k] else contextlib.nullcontext()


def _memory_of(compiled: Any) -> int | None:
    """XLA's estimate of the temporary + output buffers of a compiled call [bytes] (None if
    the backend does not report it)."""
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.output_size_in_bytes + m.argument_size_in_bytes)
    except Exception:  # noqa: BLE001 - optional diagnostics
        return None


def _frames_of(scene: sc.Scene, pts, rec, rest, x_rest_host, per_point: dict) -> dict:
    """Pick the frames of one scenario from its per-point results (as the scene runner)."""
    every = scene.output.every
    n_rec = sum(rec)
    t, s, xs, F, P, its = [], [], [], [], [], []
    if rest:
        t.append(0.0), s.append(0.0), xs.append(x_rest_host), its.append(0)
        F.append(None), P.append(None)
    acc, j = 0, 0
    for k, (pt, r) in enumerate(zip(pts, rec)):
        acc += int(per_point["iterations"][k])
        if r:
            if j % every == 0 or j == n_rec - 1:
                t.append(pt[0]), s.append(pt[1]), xs.append(per_point["x"][k]), its.append(acc)
                F.append(per_point["F"][k]), P.append(per_point["P"][k])
                acc = 0
            j += 1
    return {"t": t, "s": s, "x": xs, "F": F, "P": P, "iterations": its}


def _row_from_frames(built: sc.Built, fr: dict, rest_forces: tuple | None) -> dict:
    """A results row (frames, tool forces/positions, probes, peak forces) of one scenario."""
    X = np.asarray(built.mesh.nodes)
    nt = len(built.tools)
    F = [f if f is not None else rest_forces[0] for f in fr["F"]]
    P = [p if p is not None else rest_forces[1] for p in fr["P"]]
    F = np.asarray(F, np.float64).reshape(len(fr["t"]), nt, 3)
    P = np.asarray(P, np.float64).reshape(len(fr["t"]), nt, 3)
    need_ctx = any(p.type in ("reaction", "energy") for p in built.probes)
    probes: dict[str, list] = {p.name: [] for p in built.probes}
    for k, x in enumerate(fr["x"]):
        xn = np.asarray(x, np.float64)
        ctx = sc.FrameContext(built, built.params_at(fr["t"][k], fr["s"][k]), jnp.asarray(x)) if need_ctx else None
        for p in built.probes:
            probes[p.name].append(p.evaluate(xn, X, ctx))
    return _row(built, fr["t"], fr["s"], F, P, probes, fr["iterations"])


def _row(built: sc.Built, t, s, F, P, probes, iterations) -> dict:
    nt = len(built.tools)
    n = len(t)
    F = np.asarray(F, np.float64).reshape(n, nt, 3)
    P = np.asarray(P, np.float64).reshape(n, nt, 3)
    peak = np.full(nt, np.nan)
    for i, bt in enumerate(built.tools):
        if n == 0:
            continue
        if bt.direction is not None:
            peak[i] = float(np.max(-(F[:, i] @ bt.direction)))
        else:
            peak[i] = float(np.max(np.linalg.norm(F[:, i], axis=1)))
    out = {
        "t": np.asarray(t, np.float64), "load": np.asarray(s, np.float64), "iterations": np.asarray(iterations, np.int64),
        "tools": {bt.name: {"force": F[:, i], "position": P[:, i], "peak_force": peak[i]} for i, bt in enumerate(built.tools)},
        "probes": {k: np.asarray(v, np.float64) for k, v in probes.items()},
    }
    return out


def _finite_row(row: dict) -> bool:
    arrs = [row["t"]] + [v for tl in row["tools"].values() for v in (tl["force"], tl["position"])] + list(row["probes"].values())
    return all(np.all(np.isfinite(a)) for a in arrs)


def _rest_outputs(built: sc.Built) -> tuple:
    """Tool forces and positions of the rest frame (static scenes record it)."""
    p = built.params_at(0.0, 0.0)
    x = built.x_rest
    F = [np.asarray(tools.reaction_force(x, p[bt.name]["tool"], p[bt.name], nodes=bt.nodes, weights=bt.weights)) for bt in built.tools]
    P = [np.asarray(p[bt.name]["tool"].position) for bt in built.tools]
    return (np.asarray(F).reshape(-1, 3), np.asarray(P).reshape(-1, 3))


def _run_static_group(builts: Sequence[sc.Built], varying: tuple[int, ...], chunk: int, batched: bool) -> tuple[list[dict], dict]:
    """Run statically-solved scenarios sharing one signature: vmapped over ``varying`` leaves
    in one call per point (``batched``), or one scenario at a time through the same jitted,
    unbatched step.  Returns (per-scenario dicts with "row", "converged", "message"), info."""
    ref = builts[0]
    leaves0, treedef = _leaves(ref)
    n_leaves = len(leaves0)
    fixed = [i for i in range(n_leaves) if i not in set(varying)]
    scene = ref.scene
    names = tuple(bt.name for bt in ref.tools)
    tnodes = tuple(jnp.asarray(bt.nodes, jnp.int32) for bt in ref.tools)
    tweights = tuple(jnp.asarray(bt.weights, ref.x_rest.dtype) for bt in ref.tools)
    dt = ref.x_rest.dtype
    fn = _step_fn(scene.solver.newton, treedef, varying, n_leaves, names, batched)
    key = (scene.solver.newton, treedef, varying, names, batched)
    rest_fixed = [leaves0[i] for i in fixed]
    pts_all = [_points(b.scene) for b in builts]
    n_pts = len(pts_all[0][0])
    x_rest_host = np.asarray(ref.x_rest)
    info = {"chunk": chunk if batched else 1, "xla_bytes": None}
    m = len(builts)
    if batched:
        pad = list(builts) + [builts[-1]] * (chunk - m)
        vary = [jnp.asarray(np.stack([np.asarray(_leaves(b)[0][i]) for b in pad])) for i in varying]
        ab = np.asarray([[p[1]] + list(p[0]) for p in (pts_all + [pts_all[-1]] * (chunk - m))], np.float64)  # (C, P+1, 2)
        x = jnp.broadcast_to(ref.x_rest, (chunk,) + ref.x_rest.shape)
        args = (vary, rest_fixed, tnodes, tweights, x, jnp.asarray(ab[:, 0], dt), jnp.asarray(ab[:, 1], dt))
        comp = _compiled(fn, key, args)
        info["xla_bytes"] = _memory_of(comp)
        per = [{"x": [], "F": [], "P": [], "iterations": [], "converged": []} for _ in range(m)]
        for k in range(n_pts):
            with _exclusive(comp):
                x, st, F, P = comp(vary, rest_fixed, tnodes, tweights, x, jnp.asarray(ab[:, k], dt), jnp.asarray(ab[:, k + 1], dt))
                xh, Fh, Ph = np.asarray(x), np.asarray(F), np.asarray(P)
                its, conv = np.asarray(st["iterations"]), np.asarray(st["converged"])
            for j in range(m):
                per[j]["x"].append(xh[j]), per[j]["F"].append(Fh[j]), per[j]["P"].append(Ph[j])
                per[j]["iterations"].append(its[j]), per[j]["converged"].append(bool(conv[j]))
    else:
        per = []
        for b in builts:
            lv = _leaves(b)[0]
            vary = [lv[i] for i in varying]
            restb = [lv[i] for i in fixed]
            pts, start, _, _ = _points(b.scene)
            ab = [start] + list(pts)
            x = b.x_rest
            d = {"x": [], "F": [], "P": [], "iterations": [], "converged": []}
            for k in range(n_pts):
                args = (vary, restb, tnodes, tweights, x, jnp.asarray(ab[k], dt), jnp.asarray(ab[k + 1], dt))
                comp = _compiled(fn, key, args)
                with _exclusive(comp):
                    x, st, F, P = comp(*args)
                    d["x"].append(np.asarray(x)), d["F"].append(np.asarray(F)), d["P"].append(np.asarray(P))
                    d["iterations"].append(int(st["iterations"])), d["converged"].append(bool(st["converged"]))
            per.append(d)
    out = []
    for b, d, (pts, _, rec, rest) in zip(builts, per, pts_all):
        fr = _frames_of(b.scene, pts, rec, rest, x_rest_host, d)
        row = _row_from_frames(b, fr, _rest_outputs(b) if rest else None)
        ok = all(d["converged"])
        msg = "" if ok else f"Newton did not converge at point {d['converged'].index(False) + 1} of {n_pts}"
        out.append({"row": row, "converged": ok and _finite_row(row), "message": msg, "iterations": int(sum(d["iterations"]))})
    return out, info


# ========================================================================================
# The per-scenario path: the scene runner itself
def _run_single(built: sc.Built) -> dict:
    """Run one built scenario through the scene runner (halving, all solver types)."""
    rec = sc.Recorder(built, None)
    status, message = "completed", ""
    try:
        with output.Progress(None, enabled=False) as bar:
            sc.RUNNERS[built.scene.solver.type](built, rec, bar)
    except SolverError as err:
        status, message = "failed", str(err)
    row = _row(built, rec.times, rec.loads, rec.tool_forces, rec.tool_positions, rec.probes, rec.stats.get("iterations", [0] * rec.n_frames))
    if status == "completed" and not _finite_row(row):
        status, message = "failed", "non-finite values in the outputs (NaN/inf)"
    return {"status": status, "message": message, "row": row, "iterations": int(sum(rec.stats.get("iterations", [])))}


# ========================================================================================
# One chunk: the unit of work, of commits and of Dask tasks
def _chunk_payload(sweep: Sweep, indices: Sequence[int], mode: str, chunk: int, varying: tuple[int, ...] | None, number: int) -> dict:
    return {
        "scene_text": sweep.scene_text, "scene_base": sweep.scene_base, "scene_name": sweep.scene_name,
        "common": list(sweep.common), "indices": [int(i) for i in indices],
        "overrides": [list(sweep.overrides(i)) for i in indices], "mode": mode, "chunk": int(chunk),
        "varying": None if varying is None else [int(v) for v in varying], "number": int(number),
        "x64": x64_enabled(),  # a Dask worker process computes in the precision of the caller
    }


def _error_row(status: str, message: str) -> dict:
    return {"status": status, "message": message, "row": None, "iterations": 0, "path": "single", "wall_s": 0.0}


def _run_chunk(payload: Mapping[str, Any]) -> dict:
    """Run one chunk (locally or as a Dask task): build its scenarios, run them vmapped
    ("vmap"), through the same jitted step one by one ("loop") or through the scene runner
    ("single").  Returns {"rows": {index: row}, "info": {...}} with plain NumPy values."""
    if payload.get("x64") and not x64_enabled():  # a fresh worker process: tissuejax changes no JAX setting on import
        enable_x64()
    t0 = time.perf_counter()
    idx = list(payload["indices"])
    rows: dict[int, dict] = {}
    builts: dict[int, sc.Built] = {}
    for i, ov in zip(idx, payload["overrides"]):
        try:
            scene = _scene(payload["scene_text"], payload["scene_base"], payload["scene_name"], list(payload["common"]) + list(ov))
            builts[i] = sc.build(scene)
        except SceneError as err:
            rows[i] = _error_row("invalid", str(err))
        except SolverError as err:
            rows[i] = _error_row("failed", str(err))
    info: dict[str, Any] = {"number": payload["number"], "mode": payload["mode"], "chunk": payload["chunk"], "xla_bytes": None}
    t_build = time.perf_counter() - t0
    single: list[int] = []
    mode = payload["mode"]
    if mode in ("vmap", "loop") and builts:
        ok = [i for i in idx if i in builts and _vmappable(builts[i].scene)]
        single += [i for i in idx if i in builts and i not in ok]
        if ok:
            ref = builts[ok[0]]
            sig = _signature(ref)
            varying = tuple(payload["varying"] or ())
            l0 = _leaves(ref)[0]
            fixed = [k for k in range(len(l0)) if k not in set(varying)]
            members = []
            for i in ok:
                b = builts[i]
                if _signature(b) == sig and all(_same_leaf(l0[k], lv) for k, lv in zip(fixed, (_leaves(b)[0][k] for k in fixed))):
                    members.append(i)
                else:
                    single.append(i)
            if members:
                t1 = time.perf_counter()
                outs, ginfo = _run_static_group([builts[i] for i in members], varying, max(payload["chunk"], len(members)) if mode == "vmap" else 1, mode == "vmap")
                info.update(ginfo)
                wall = (time.perf_counter() - t1 + t_build) / len(members)
                for i, o in zip(members, outs):
                    if o["converged"]:
                        rows[i] = {"status": "completed", "message": "", "row": o["row"], "iterations": o["iterations"], "path": mode, "wall_s": wall}
                    else:
                        single.append(i)
    else:
        single += [i for i in idx if i in builts]
    for i in sorted(single):
        t1 = time.perf_counter()
        try:
            with _EXCLUSIVE:  # the scene runner's own compiled steps are not inspected
                r = _run_single(builts[i])
        except Exception as err:  # noqa: BLE001 - e.g. equinox runtime errors raised from compiled code
            if interrupts.requested():  # an error the interrupt caused where it landed (a JAX host callback): not the scenario's
                raise KeyboardInterrupt from None
            if isinstance(err, (SceneError, ValueError)):
                r = {"status": "failed", "message": f"{type(err).__name__}: {err}", "row": None, "iterations": 0}
            elif isinstance(err, FloatingPointError):
                r = {"status": "failed", "message": f"non-finite values: {err}", "row": None, "iterations": 0}
            else:
                r = {"status": "failed", "message": f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}", "row": None, "iterations": 0}
            r = {"status": "failed", "message": f"{type(err).__name__}: {str(err).strip().splitlines()[0] if str(err).strip() else ''}", "row": None, "iterations": 0}
        r["path"] = "single"
        r["wall_s"] = time.perf_counter() - t1
        rows[i] = r
    info["wall_s"] = time.perf_counter() - t0
    return {"rows": rows, "info": info}


# ========================================================================================
# The results file
def _strings(n: int, value: str = "") -> np.ndarray:
    return np.array([value] * n, dtype=object)


def _create_file(path: Path, sweep: Sweep) -> None:
    n = sweep.n_scenarios
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "sweep": sweep.name, "scene": sweep.scene_source,
                            "fingerprint": sweep.fingerprint(), "n_scenarios": n, "mode": sweep.mode, **output.provenance_attrs()})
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
                    ds = g.create_dataset(p.name, data=np.array([_toml(v) for v in col], dtype=object), dtype=s)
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
            raise SweepError(f"{path} was written by a different sweep (other scene text, overrides or scenarios: fingerprint "
                             f"{f.attrs.get('fingerprint')} != {sweep.fingerprint()}); resume only with the same sweep, or use another --out / --overwrite")
        return np.asarray(f["done"][()], bool)


def read_batch(path: str | os.PathLike) -> dict[str, Any]:
    """Read a batch results file into nested dicts of NumPy arrays (schema: module docstring);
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


# ========================================================================================
# Planning: groups of scenarios that share a compiled call, and their chunks
def _plan(sweep: Sweep, pending: Sequence[int], chunk: int | None, loop: bool, budget: int | None, parts: int = 1) -> tuple[list[dict], dict]:
    """Split the pending scenarios into chunk payloads.  Structural parameters (those whose
    change alters the PyTree signature) define groups; within a group the leaves that vary
    are found by building one scenario per parameter that differs from the group's first."""
    plan_info: dict[str, Any] = {"groups": 0, "chunk": None, "per_scenario_bytes": None, "structural": []}
    if not pending:
        return [], plan_info
    pending = list(pending)
    cache: dict[tuple, Any] = {}

    def build(values: tuple) -> sc.Built | None:
        ov = tuple(f"{p.key}={_toml(v)}" for p, v in zip(sweep.parameters, values))
        if ov not in cache:
            try:
                cache[ov] = sc.build(_scene(sweep.scene_text, sweep.scene_base, sweep.scene_name, sweep.common + ov))
            except (SceneError, SolverError):
                cache[ov] = None
        return cache[ov]

    # which parameters are structural: compare the signature after changing one parameter.
    # The comparisons use every scenario of the sweep (not only the pending ones), so a
    # resumed sweep finds the same groups and varying leaves (and reuses compiled calls).
    everyone = list(range(sweep.n_scenarios))
    base_v = sweep.values[pending[0]]
    base = None
    for i in [pending[0]] + everyone:
        base = build(sweep.values[i])
        if base is not None:
            base_v = sweep.values[i]
            break
    structural: list[int] = []
    if base is None or not _vmappable(base.scene):
        groups: dict[tuple, list[int]] = {(): everyone}
        vmappable = False
    else:
        vmappable = True
        sig0 = _signature(base)
        for k in range(len(sweep.parameters)):
            other = next((sweep.values[i] for i in everyone if _toml(sweep.values[i][k]) != _toml(base_v[k])), None)
            if other is None:
                continue
            b = build(base_v[:k] + (other[k],) + base_v[k + 1:])
            if b is None or _signature(b) != sig0:
                structural.append(k)
        groups = {}
        for i in everyone:
            groups.setdefault(tuple(_toml(sweep.values[i][k]) for k in structural), []).append(i)
    todo = set(pending)
    plan_info["structural"] = [sweep.parameters[k].name for k in structural]
    plan_info["groups"] = len(groups)
    payloads: list[dict] = []
    number = 0
    for group in groups.values():
        members = [i for i in group if i in todo]
        if not members:
            continue
        varying: tuple[int, ...] | None = None
        size = 1
        if vmappable:
            ref_v = sweep.values[group[0]]
            ref = build(ref_v)
            if ref is not None and _vmappable(ref.scene):
                l0 = _leaves(ref)[0]
                vset: set[int] = set()
                for k in range(len(sweep.parameters)):
                    if k in structural:
                        continue
                    other = next((sweep.values[i] for i in group if _toml(sweep.values[i][k]) != _toml(ref_v[k])), None)
                    if other is None:
                        continue
                    b = build(ref_v[:k] + (other[k],) + ref_v[k + 1:])
                    if b is None or _signature(b) != _signature(ref):
                        continue
                    lb = _leaves(b)[0]
                    vset.update(j for j in range(len(l0)) if not _same_leaf(l0[j], lb[j]))
                varying = tuple(sorted(vset))
                per = scenario_bytes(ref, varying)
                # sized on the whole group (not the pending part) so a resumed sweep reuses
                # the compiled call; with several workers, at least one chunk per worker
                size = chunk if chunk is not None else choose_chunk(per, -(-len(group) // max(parts, 1)), budget)
                plan_info["per_scenario_bytes"] = per
                plan_info["chunk"] = size if plan_info["chunk"] is None else max(plan_info["chunk"], size)
        mode = "loop" if (loop and varying is not None) else ("vmap" if varying is not None else "single")
        if mode == "single":
            size = max(1, min(chunk or 8, -(-len(members) // max(parts, 1))))
            parts_of = [members[s:s + size] for s in range(0, len(members), size)]
        else:
            # chunks of similar scenarios (a chunk iterates until its slowest member has
            # converged), cut from the whole group so a resumed sweep re-forms the same chunks
            order = [group[j] for j in similar_order([sweep.values[i] for i in group], [k for k in range(len(sweep.parameters)) if k not in structural], size)]
            parts_of = [[i for i in order[s:s + size] if i in todo] for s in range(0, len(order), size)]
        for part in parts_of:
            if part:
                payloads.append(_chunk_payload(sweep, part, mode, size, varying, number))
                number += 1
    cache.clear()
    return payloads, plan_info


def _ranks(column: Sequence[Any]) -> np.ndarray:
    """Each value's rank among the distinct values of ``column``, scaled to [0, 1] (numbers
    by value, anything else by its TOML text)."""
    try:
        keys = np.asarray([float(v) for v in column])
    except (TypeError, ValueError):
        keys = np.asarray([_toml(v) for v in column])
    distinct, inverse = np.unique(keys, return_inverse=True)
    return inverse.reshape(-1) / max(distinct.size - 1, 1)


def similar_order(values: Sequence[tuple], dims: Sequence[int], size: int) -> list[int]:
    """An order of the scenarios ``values`` (one tuple of parameter values each) whose
    consecutive runs of ``size`` are chunks of similar scenarios: a k-d split of the
    parameters' ranks (over ``dims``), each time along the parameter whose ranks spread most,
    at a multiple of ``size`` near the middle, down to groups of ``size``.

    Under ``vmap`` a chunk runs until its slowest member has converged (Newton, CG, line
    search), so mixing easy and hard scenarios makes the easy ones wait; on the example slab
    sweep (64 random materials, chunks of 8) chunks in index order took 212 ms per scenario,
    k-d chunks 188 ms, and 8 copies of one scenario (no waiting at all) 177 ms."""
    n = len(values)
    if size <= 1 or n <= size or not dims:
        return list(range(n))
    R = np.column_stack([_ranks([v[k] for v in values]) for k in dims])

    def split(idx: np.ndarray) -> list[int]:
        if idx.size <= size:
            return idx.tolist()
        spread = np.ptp(R[idx], axis=0)
        if not np.any(spread > 0):
            return idx.tolist()
        d = int(np.argmax(spread))
        o = idx[np.argsort(R[idx, d], kind="stable")]
        h = size * max(1, int(round(idx.size / (2 * size))))  # < idx.size since idx.size > size
        return split(o[:h]) + split(o[h:])

    return split(np.arange(n))


# ========================================================================================
# Running a sweep
def default_threads() -> int:
    """Chunk threads of an in-process sweep: the usable CPU cores on the CPU backend, one on
    an accelerator (one device: its chunks queue anyway)."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _run_threads(payloads: Sequence[dict], n: int, commit: Callable[[dict], None]) -> None:
    """Run the chunk payloads on ``n`` worker threads (a compiled XLA call releases the GIL,
    so the chunks' solves run on separate cores) and ``commit`` each result in this thread as
    it arrives.  An exception in a worker, in ``commit`` or a KeyboardInterrupt stops the
    workers from starting new chunks and propagates; chunks still running then finish in the
    background (daemon threads) and are discarded: only committed chunks count."""
    todo: queue.Queue = queue.Queue()
    for p in payloads:
        todo.put(p)
    done: queue.Queue = queue.Queue()
    stop = threading.Event()

    def work() -> None:
        while not stop.is_set():
            try:
                p = todo.get_nowait()
            except queue.Empty:
                return
            try:
                done.put(("ok", _run_chunk(p)))
            except BaseException as err:  # noqa: BLE001 - handed to the committing thread
                done.put(("error", err))
                return

    workers = [threading.Thread(target=work, name=f"tissuejax-batch-{k}", daemon=True) for k in range(max(1, min(n, len(payloads))))]
    for w in workers:
        w.start()
    try:
        for _ in range(len(payloads)):
            while True:
                try:
                    kind, res = done.get(timeout=0.25)  # a timeout keeps Ctrl-C responsive
                    break
                except queue.Empty:
                    if not any(w.is_alive() for w in workers) and done.empty():
                        raise RuntimeError("batch: the chunk threads stopped before every chunk was run") from None
            if kind == "error":
                raise res
            commit(res)
    finally:
        stop.set()


def _executor(dask: Any, workers: int | None):
    """(submit(payload) -> future-like, as_completed(futures), close()) for a Dask client."""
    try:
        import distributed
    except ImportError:
        raise ImportError("running a sweep on Dask needs the 'distributed' package: pip install 'tissuejax[dask]' (or pip install \"dask[distributed]\")") from None
    own = []
    if isinstance(dask, distributed.Client):
        client = dask
    elif dask == "local":
        n = workers or os.cpu_count() or 1
        cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                           env={"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"})
        client = distributed.Client(cluster)
        own = [client, cluster]
    elif dask == "local-threads":  # in-process workers (tests: no process start-up, shared compile cache)
        cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=workers or 1, processes=False, dashboard_address=None)
        client = distributed.Client(cluster)
        own = [client, cluster]
    else:
        client = distributed.Client(str(dask))

    def close():
        for o in own:
            with contextlib.suppress(Exception):
                o.close()

    return client, distributed.as_completed, close


def run_sweep(
    sweep: Sweep | str | os.PathLike,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    overwrite: bool = False,
    chunk: int | None = None,
    loop: bool = False,
    dask: Any = None,
    workers: int | None = None,
    threads: int | None = None,
    progress: bool = True,
    memory_budget: int | None = None,
    on_chunk: Callable[[int, Mapping[int, dict]], None] | None = None,
) -> dict[str, Any]:
    """Run ``sweep`` (a :class:`Sweep` or a sweep file / built-in name) into the HDF5 file
    ``out`` (schema: module docstring) and return a summary dict: ``status`` ("completed" |
    "interrupted"), ``n_scenarios``, ``ran`` (scenarios run now), ``skipped`` (finished
    before, with ``resume``), ``completed`` / ``failed`` / ``invalid`` counts over the file,
    ``chunks``, ``chunk`` (the size), ``groups``, ``structural`` (parameters that change
    shapes), ``wall_s``, ``file``.

    ``resume``: continue an existing file of the same sweep (only unfinished rows run);
    ``overwrite``: start afresh; without either an existing file is an error.  ``chunk``:
    scenarios per vmapped call (default the sweep's, else from the memory estimate, see
    :func:`choose_chunk`, with ``memory_budget`` bytes).  ``loop``: run vmappable scenarios one
    by one through the same jitted step (the reference the vmapped path is tested against).
    ``dask``: ``"local"`` (a ``LocalCluster`` of ``workers`` single-threaded processes), a
    scheduler address, or a ``distributed.Client``.  ``threads``: without ``dask``, chunks run
    on this many threads of this process (default :func:`default_threads`: the CPU cores on
    the CPU backend, else 1), committed as they finish.  ``on_chunk(number, rows)`` is called after
    each chunk is committed (an exception it raises stops the sweep like Ctrl-C: what is
    committed stays)."""
    t0 = time.perf_counter()
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep, chunk=chunk)
    chunk = chunk if chunk is not None else sweep.chunk
    if chunk is not None and chunk < 1:
        raise SweepError(f"chunk must be >= 1, got {chunk}")
    path = Path(out)
    if path.exists() and not (resume or overwrite):
        raise SweepError(f"{path} exists; pass --resume to continue it (the same sweep) or --overwrite to start again")
    if resume and path.exists() and not overwrite:
        done = _check_file(path, sweep)
    else:
        if path.exists():
            path.unlink()
        _create_file(path, sweep)
        done = np.zeros(sweep.n_scenarios, bool)
    pending = [i for i in range(sweep.n_scenarios) if not done[i]]
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise SweepError(f"threads must be an integer >= 1, got {threads!r}")
    if dask is not None and threads not in (None, 1):
        raise SweepError("threads runs chunks in this process; on a Dask cluster set the worker processes instead (workers=N, --workers N)")
    n_threads = 1 if dask is not None else (threads or default_threads())
    parts = n_threads
    if dask is not None:
        parts = workers or (os.cpu_count() or 1) if isinstance(dask, str) and dask.startswith("local") else max(1, workers or 1)
    payloads, plan_info = _plan(sweep, pending, chunk, loop, memory_budget, parts)
    status = "completed"
    ran = 0
    chunk_infos: list[dict] = []
    counts = {"failed": 0}

    def commit(res: dict) -> None:
        nonlocal ran
        _commit(path, res["rows"], res["info"]["number"])
        ran += len(res["rows"])
        counts["failed"] += sum(r["status"] != "completed" for r in res["rows"].values())
        chunk_infos.append(res["info"])
        bar.update(len(res["rows"]), failed=counts["failed"])
        if on_chunk is not None:
            on_chunk(res["info"]["number"], res["rows"])

    with output.Progress(len(pending), f"batch {sweep.name}", enabled=progress, unit="scenario") as bar:
        try:
            if dask is None and (n_threads == 1 or len(payloads) <= 1):
                for p in payloads:
                    commit(_run_chunk(p))
            elif dask is None:
                _run_threads(payloads, n_threads, commit)
            else:
                client, as_completed, close = _executor(dask, workers)
                futures = []
                try:
                    futures = [client.submit(_run_chunk, p, pure=False) for p in payloads]
                    for fut in as_completed(futures):
                        commit(fut.result())
                finally:
                    with contextlib.suppress(Exception):
                        client.cancel(futures)
                    close()
        except KeyboardInterrupt:
            interrupts.clear()  # handled here: the committed chunks stay
            status = "interrupted"
    summary = _file_summary(path)
    xla = [c.get("xla_bytes") for c in chunk_infos if c.get("xla_bytes")]
    summary.update({
        "status": status, "ran": ran, "skipped": int(done.sum()), "chunks": len(payloads), "chunk": plan_info["chunk"],
        "groups": plan_info["groups"], "structural": plan_info["structural"], "per_scenario_bytes": plan_info["per_scenario_bytes"],
        "xla_bytes": max(xla) if xla else None, "wall_s": round(time.perf_counter() - t0, 3), "file": str(path), "sweep": sweep.name,
        "dask": None if dask is None else str(dask), "threads": n_threads,
    })
    return summary


def _file_summary(path: Path) -> dict[str, Any]:
    with h5py.File(path, "r") as f:
        st = f["status"].asstr()[()]
        done = np.asarray(f["done"][()], bool)
        n = int(f.attrs["n_scenarios"])
    vals, cnt = np.unique(np.asarray(st, dtype=str), return_counts=True)
    c = dict(zip(vals.tolist(), cnt.tolist()))
    return {"n_scenarios": n, "done": int(done.sum()), "completed": c.get("completed", 0), "failed": c.get("failed", 0), "invalid": c.get("invalid", 0), "pending": c.get("pending", 0)}
