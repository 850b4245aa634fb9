"""Command line.

* ``tissuejax run SCENE [--out DIR] [--set key=value ...] [--no-progress] [--json]`` — run a
  scene (a ``.toml`` path or a built-in name, see ``tissuejax scenes``) and write its outputs
  (XDMF series, HDF5 results, PNG plot) into ``DIR`` (default ``./tissuejax-out/<name>``).
* ``tissuejax scenes`` — list the built-in scenes.
* ``tissuejax batch SWEEP [--out FILE] [--resume | --overwrite] [--chunk N] [--loop] [--dask
  ADDRESS|local] [--workers N] [--threads N] [--no-progress] [--json]`` — run a grid or random sweep over
  parameters of one scene (:mod:`tissuejax.batch`) into one HDF5 file, one row per scenario.
* ``tissuejax demo [--out DIR] [--res small|full] [--no-progress] [--json]`` — run the
  built-in ``slab_indentation`` scene (at a small resolution by default, well under 30 s on
  two cores) into ``./tissuejax-demo/`` and print a summary.  ``tissuejax demo --energies
  [--res base|r2|r4]`` keeps the original model check: build the benchmark beam, evaluate
  every energy model and print a table.

Exit codes (every command; the message is one line on stderr):

* 0 — completed.
* 2 — bad scene, sweep, recording or arguments, or a missing input file.
* 3 — the solve diverged (its last good state saved in ``state.h5``).
* 4 — ``tissuejax haptic``: a side of the haptic loop failed (the device was left at zero force).
* 5 — a file-system failure: an output folder that cannot be created or written, ``--out``
  naming an existing file (a folder for ``batch``), a full disk, a file-size limit (``ulimit
  -f``), a read-only file system, ...  The output path is checked before any costly work; a
  failure midway stops the run after saving what still fits (``state.h5``, ``results.h5``
  with status "failed", without positions if need be) and says what was saved.
* 130 — interrupted by Ctrl-C (SIGINT) or ``kill`` (SIGTERM), which every command treats
  alike: a run writes its frames so far, ``state.h5`` and ``results.h5`` with status
  "interrupted"; a sweep keeps its committed chunks.

Modules: :mod:`.codes` (the exit codes), :mod:`.commands` (run, check, schema, scenes, demo,
batch), :mod:`.haptic` (haptic), :mod:`.fit` (fit); this module holds the parser, :func:`main`
and the console entry point :func:`entry`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys

from .codes import EXIT_BAD_SCENE, EXIT_DIVERGED, EXIT_FILESYSTEM, EXIT_HAPTIC_LOOP, EXIT_INTERRUPTED, EXIT_OK
from .commands import DEMO_SMALL, _batch, _check, _demo, _print_summary, _run, _scenes, _schema
from .haptic import _haptic

__all__ = ["main", "entry", "DEMO_SMALL", "EXIT_OK", "EXIT_BAD_SCENE", "EXIT_DIVERGED", "EXIT_INTERRUPTED", "EXIT_HAPTIC_LOOP", "EXIT_FILESYSTEM"]


def _fit(args: argparse.Namespace) -> int:
    """``tissuejax fit``: identify model parameters from a recording (tissuejax.identify)."""
    from . import fit

    return fit.run(args)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tissuejax", description="Differentiable soft-tissue simulation in JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a scene (.toml file or built-in name) and write its outputs")
    p.add_argument("scene", help="a scene .toml file or a built-in scene name (see `tissuejax scenes`)")
    p.add_argument("--out", default=None, help="output directory (default ./tissuejax-out/<scene name>)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene value, e.g. --set body.0.mesh.res=base (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run)

    p = sub.add_parser("check", help="validate a scene, haptic scene or sweep file without running it (exit 2 with the error)")
    p.add_argument("file", help="a .toml file (scene, haptic scene or sweep, told by its tables) or a built-in name")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a value first, as for run / haptic (repeatable)")
    p.add_argument("--build", action="store_true", help="also build it (meshes, node sets, regions, time-step bound); a sweep builds every scenario")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_check)

    p = sub.add_parser("schema", help="print the JSON Schema of a scene, haptic, sweep or geometry file (for editor completion and checks)")
    p.add_argument("kind", nargs="?", default="scene", help="scene (default), haptic, sweep or geometry")
    p.add_argument("--out", default=None, help="write it to this file instead of stdout")
    p.set_defaults(func=_schema)

    p = sub.add_parser("scenes", help="list the built-in scenes")
    p.set_defaults(func=_scenes)

    p = sub.add_parser("demo", help="run the built-in slab indentation scene (small) and print a summary")
    p.add_argument("--out", default="tissuejax-demo", help="output directory (default ./tissuejax-demo)")
    p.add_argument("--res", default=None, help="scene resolution: small (default) or full; with --energies the beam resolution base, r2 or r4")
    p.add_argument("--energies", action="store_true", help="instead: evaluate every energy model on the benchmark beam and print a table")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="also print the summary (or the energy rows) as JSON")
    p.set_defaults(func=_demo)

    p = sub.add_parser("batch", help="run a grid or random parameter sweep of one scene (vmapped chunks, one HDF5 row per scenario)")
    p.add_argument("sweep", help="a sweep .toml file or a built-in sweep name (e.g. slab_materials)")
    p.add_argument("--out", default=None, help="results HDF5 file (default ./tissuejax-batch/<sweep name>.h5)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out (only unfinished scenarios run)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--chunk", type=int, default=None, help="scenarios per vmapped call (default: the sweep's chunk, else from a memory estimate)")
    p.add_argument(
        "--loop",
        action="store_true",
        help="run scenarios one by one through the same jitted solve instead of vmapped chunks (the faster path on a CPU: 73-114 against 89-154 ms per scenario on 2 threads in three bench_batch.py runs)",
    )
    p.add_argument("--dask", default=None, metavar="ADDRESS|local", help="run the chunks on a Dask distributed cluster: a scheduler address (tcp://host:8786) or 'local'")
    p.add_argument("--workers", type=int, default=None, help="with --dask local: worker processes (default: the CPU count)")
    p.add_argument("--threads", type=int, default=None, help="without --dask: chunks run on this many threads of this process (default: the CPU cores on a CPU, 1 on an accelerator)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_batch)

    p = sub.add_parser("haptic", help="run the 1 kHz haptic loop (local model over 20-150 Hz physics) and write statistics, series and a plot")
    p.add_argument("scene", nargs="?", default=None, help="a haptic scene .toml or a built-in name (thigh_exam, liver_palpation)")
    p.add_argument("--device", default=None, help="simulated (default), recorded, openhaptics or forcedimension")
    p.add_argument("--duration", type=float, default=None, help="seconds of wall time (default: the scene's haptic.duration)")
    p.add_argument("--trajectory", default=None, help="with --device recorded: the HDF5 trajectory to replay")
    p.add_argument("--out", default=None, help="output directory (default ./tissuejax-out/haptic-<scene name>)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a haptic-scene value, e.g. --set loop.physics_rate=150")
    p.add_argument("--physics-set", action="append", metavar="KEY=VALUE", help="override a value of the physics scene")
    p.add_argument(
        "--physics-backend", choices=["process", "thread"], default=None, help="run the physics in its own process (default; shared-memory snapshots) or in a thread (= --set loop.physics_backend=...)"
    )
    p.add_argument("--list", action="store_true", help="list the built-in haptic scenes")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_haptic)

    p = sub.add_parser("fit", help="fit a model (mass-spring, fem, lem) to a recording (.h5 or .csv); no arguments: the shipped thigh data")
    from . import fit

    fit.add_arguments(p)
    p.set_defaults(func=_fit)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The ``tissuejax`` command; returns the exit code (module docstring)."""
    args = _parser().parse_args(argv)
    from tissuejax.precision import cli_wants_x64, enable_x64

    if cli_wants_x64():  # the command computes in float64 unless TISSUEJAX_X64=0 (tissuejax.precision)
        enable_x64()
    from tissuejax.atomic import describe_os_error, os_error_text
    from tissuejax.mesh import MeshError
    from tissuejax.output import OutputError

    from tissuejax import interrupts

    with interrupts.handle_signals():  # SIGTERM as Ctrl-C; an interrupt swallowed by a gc callback is raised again
        try:
            return int(args.func(args) or 0)
        except (ValueError, KeyError, FileNotFoundError, MeshError) as exc:  # bad scene / user errors: one clear line
            msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else os_error_text(exc) if isinstance(exc, OSError) else exc
            print(f"tissuejax: error: {msg}", file=sys.stderr)
            return EXIT_BAD_SCENE
        except OSError as exc:  # file-system failures: permissions, an existing file, disk full, a file-size limit, ...
            if isinstance(exc, OutputError) and exc.summary:  # a run that failed midway: what it computed and saved
                with contextlib.suppress(Exception):
                    _print_summary(exc.summary, getattr(args, "json", False))
            msg = str(exc) if isinstance(exc, OutputError) else describe_os_error(exc)
            print(f"tissuejax: error: {msg}", file=sys.stderr)
            return EXIT_FILESYSTEM
        except KeyboardInterrupt:
            interrupts.clear()
            print("tissuejax: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED


def entry() -> None:
    """The ``tissuejax`` console command: :func:`main`, then exit with its code.  After an
    interrupt the process leaves without interpreter finalisation (``os._exit``, streams
    flushed first): Ctrl-C or SIGTERM can land while XLA compiles or runs on its own threads,
    and tearing the interpreter down under them may then crash in native code (SIGSEGV, seen
    when ``tissuejax run`` was killed during its first compile), after every output has been
    written and published (the run folder's files are fsync-ed and renamed before this)."""
    code = main()
    if code == EXIT_INTERRUPTED:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
