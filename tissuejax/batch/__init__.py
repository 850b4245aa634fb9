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

The package, one module per concept: :mod:`~tissuejax.batch.sweep` (the sweep file's tables,
:class:`Parameter`, :class:`Sweep`, parsing), :mod:`~tissuejax.batch.plan` (signatures,
vmappable leaves, chunk sizes, chunks of similar scenarios, the chunk payloads),
:mod:`~tissuejax.batch.execute` (the vmapped / looped / single paths, one chunk, threads,
Dask, :func:`run_sweep`) and :mod:`~tissuejax.batch.store` (the resumable HDF5 results file,
:func:`read_batch`).  Their public names are importable from ``tissuejax.batch``.
"""

from __future__ import annotations

from ..errors import SweepError  # noqa: F401
from . import execute, plan, store, sweep  # noqa: F401
from .sweep import (  # noqa: F401
    DISTRIBUTIONS,
    MODES,
    PARAMETER_KEYS,
    SPACINGS,
    SWEEP_KEYS,
    TOP_KEYS,
    Number,
    Parameter,
    ParameterTable,
    Sweep,
    SweepFile,
    SweepTable,
    builtin_sweep_path,
    builtin_sweeps,
    load_sweep,
    parse_sweep,
)
from .plan import MAX_BUDGET, MAX_CHUNK, MAX_CHUNK_CPU, choose_chunk, scenario_bytes, similar_order  # noqa: F401
from .execute import default_threads, run_sweep  # noqa: F401
from .store import FORMAT, FORMAT_VERSION, read_batch  # noqa: F401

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
