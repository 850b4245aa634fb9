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
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_BAD_SCENE, EXIT_DIVERGED, EXIT_INTERRUPTED = 0, 2, 3, 130
EXIT_HAPTIC_LOOP = 4  #: tissuejax haptic: a loop thread or the physics process failed
EXIT_FILESYSTEM = 5  #: an output that cannot be written (module docstring)

#: overrides that make the demo scene small (slab_indentation, ~500 nodes, 10 steps)
DEMO_SMALL = (
    "body.0.mesh.n_xy=[8, 8]",
    "body.0.mesh.layers.0.cells=3",
    "solver.n_steps=10",
)


def _energies(args: argparse.Namespace) -> int:
    """Build the benchmark beam, evaluate every energy model and print a summary."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import tissuejax as tj
    from tissuejax.models import external, fem, springs

    mesh = tj.mesh.beam(args.res or "base")
    print(mesh.summary())
    E, nu, rho = 50e3, 0.45, 1000.0
    params = fem.make_params(mesh, E, nu, rho)
    # a test deformation: 5 % stretch along x plus a bend z -> z - a x^2
    a = 2.0
    X = mesh.nodes
    x = jnp.asarray(X + np.stack([0.05 * X[:, 0], np.zeros(len(X)), -a * X[:, 0] ** 2], axis=1))
    mass = fem.lumped_mass(fem.make_body(mesh, "linear"), params.rho)
    eg = float(external.gravity_energy(x, mass) - external.gravity_energy(jnp.asarray(X), mass))
    rows = []
    for law in fem.LAWS:
        body = fem.make_body(mesh, law)
        e_fn = jax.jit(fem.energy)
        g_fn = jax.jit(jax.grad(fem.energy))
        t0 = time.perf_counter()
        e = float(e_fn(x, body, params))
        g = g_fn(x, body, params).block_until_ready()
        t1 = time.perf_counter()
        rows.append({"model": f"fem/{law}", "energy_J": e, "max_force_N": float(jnp.max(jnp.linalg.norm(g, axis=1))), "first_call_s": round(t1 - t0, 3)})
    sb = springs.edge_body(mesh, law="relative")
    sp = springs.make_params(sb, k=springs.rigidity_from_modulus(sb, E), c=0.0)
    rows.append({"model": "springs/relative", "energy_J": float(springs.energy(x, sb, sp)), "max_force_N": float(jnp.max(jnp.linalg.norm(jax.grad(springs.energy)(x, sb, sp), axis=1))), "first_call_s": None})
    print(f"total mass {float(mass.sum()):.6g} kg; gravity work of the bend {eg:.6g} J (x64={tj.x64_enabled()})")
    print(f"{'model':26s} {'energy [J]':>14s} {'max |f| [N]':>14s}")
    for r in rows:
        print(f"{r['model']:26s} {r['energy_J']:14.6e} {r['max_force_N']:14.6e}")
    if args.json:
        print(json.dumps(rows))
    return EXIT_OK


def _resolve(name_or_path: str, overrides: list[str]):
    """A scene from a .toml path or a built-in name."""
    from tissuejax import scene as sc

    p = Path(name_or_path)
    if name_or_path.endswith(".toml") or p.is_file():
        return sc.load_scene(p, overrides)
    return sc.builtin(name_or_path, overrides)


def _print_summary(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, default=str))
        return
    line = f"{summary['scene']}: {summary['status']}, {summary['frames']} frames in {summary['wall_s']:.1f} s"
    if summary.get("peak_tool_force_N") is not None:
        line += f"; peak tool force {summary['peak_tool_force_N']:.4g} N"
    print(line)
    for name, value in summary.get("probes", {}).items():
        print(f"  {name} (last frame): {value}")
    for note in summary.get("notes", []):
        print(f"  note: {note}")
    if summary["status"] != "completed":
        print(f"  {summary['message']}")
    print("files written:")
    for kind, path in summary["files"].items():
        print(f"  {kind:10s} {path}")


def _exit_code(summary: dict[str, Any]) -> int:
    status = summary["status"]
    if status == "diverged":
        print(f"tissuejax: the solve diverged: {summary['message']}", file=sys.stderr)
        return EXIT_DIVERGED
    if status == "interrupted":
        return EXIT_INTERRUPTED
    if status == "failed":  # outputs that could not be written (run_scene raises OutputError first)
        return EXIT_FILESYSTEM
    return EXIT_OK


def _run(args: argparse.Namespace) -> int:
    from tissuejax import scene as sc

    scene = _resolve(args.scene, args.set or [])
    out = Path(args.out) if args.out else Path("tissuejax-out") / scene.name
    summary = sc.run_scene(scene, out, progress=not args.no_progress)
    _print_summary(summary, args.json)
    return _exit_code(summary)


def _file_kind(source: str) -> tuple[str, str]:
    """("scene" | "haptic" | "sweep", the path or built-in name) of a configuration file: a
    ``.toml`` path is told by its top-level tables ([haptic], [sweep], else a scene); a name
    is looked up among the built-in scenes, haptic scenes and sweeps, in that order."""
    import tomllib

    from tissuejax import batch
    from tissuejax import scene as sc
    from tissuejax.haptics import config as hcfg

    p = Path(source)
    if source.endswith(".toml") or p.is_file():
        if not p.is_file():
            raise FileNotFoundError(2, f"file not found: {p}", str(p))
        try:
            raw = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as err:
            raise sc.SceneError(f"{p}: invalid TOML: {err}") from None
        return ("haptic" if "haptic" in raw else "sweep" if "sweep" in raw else "scene"), str(p)
    for kind, names in (("scene", sc.list_builtin()), ("haptic", hcfg.list_builtin()), ("sweep", batch.builtin_sweeps())):
        if source in names:
            return kind, source
    every = sc.list_builtin() + hcfg.list_builtin() + batch.builtin_sweeps()
    close = sc.keys.closest(source, every)
    raise sc.SceneError(f"{source!r} is neither a .toml file nor a built-in scene, haptic scene or sweep"
                        f"{f' (did you mean {close!r}?)' if close else ''}; built-in: {', '.join(every)}")


def _check(args: argparse.Namespace) -> int:
    """``tissuejax check FILE``: validate a scene, haptic scene or sweep without running it
    (``--build``: also build it, which checks what needs the meshes: node sets, regions,
    the explicit time-step bound).  Exit 0 and one line when valid, 2 with the error."""
    from tissuejax import batch
    from tissuejax import scene as sc
    from tissuejax.haptics import config as hcfg

    kind, source = _file_kind(args.file)
    sets = list(args.set or [])
    if kind == "scene":
        scene = _resolve(source, sets)
        what = {"kind": "scene", "name": scene.name, "scene_kind": scene.kind, "bodies": len(scene.bodies), "tools": len(scene.tools),
                "solver": scene.solver.type}
        if args.build:
            sc.build(scene)
    elif kind == "haptic":
        hs = hcfg.load_haptic_scene(source, sets)
        what = {"kind": "haptic scene", "name": hs.name, "physics": hs.physics.name, "model": hs.model, "device": hs.device_type}
        if args.build:
            hcfg.make_physics(hs)
    else:
        if sets:
            raise ValueError("--set applies to scenes and haptic scenes; a sweep's scene overrides go in its [sweep] set = [...]")
        sw = batch.load_sweep(source)
        what = {"kind": "sweep", "name": sw.name, "scene": sw.scene_name, "scenarios": sw.n_scenarios, "parameters": list(sw.names)}
        if args.build:
            for i in range(sw.n_scenarios):
                sc.build(sw.scene(i))
    what["built"] = bool(args.build)
    if args.json:
        print(json.dumps(what))
    else:
        rest = ", ".join(f"{k} {v}" for k, v in what.items() if k not in ("kind", "name", "built"))
        print(f"ok: {what['kind']} {what['name']!r} ({rest}){'; built' if args.build else ''}")
    return EXIT_OK


def _schema(args: argparse.Namespace) -> int:
    """``tissuejax schema [KIND]``: the JSON Schema of a scene (default), haptic, sweep or geometry
    file (for editors: e.g. the Even Better TOML extension's ``#:schema`` directive), to stdout
    or written atomically to ``--out``."""
    from tissuejax.atomic import atomic_path
    from tissuejax.scene import schema

    text = json.dumps(schema.json_schema(args.kind), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text)
        return EXIT_OK
    from tissuejax.output import check_output_file

    out = check_output_file(Path(args.out), "schema file (--out)")
    with atomic_path(out) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    print(f"wrote {out}")
    return EXIT_OK


def _scenes(args: argparse.Namespace) -> int:
    from tissuejax import scene as sc

    for name in sc.list_builtin():
        s = sc.builtin(name)
        print(f"{name:18s} {s.kind:12s} {s.info.description}")
    return EXIT_OK


def _demo(args: argparse.Namespace) -> int:
    if args.energies:
        return _energies(args)
    from tissuejax import scene as sc

    res = args.res or "small"
    if res not in ("small", "full"):
        raise ValueError(f"demo --res must be 'small' or 'full' (the beam resolutions base/r2/r4 go with --energies), got {res!r}")
    scene = sc.builtin("slab_indentation", list(DEMO_SMALL) if res == "small" else [])
    summary = sc.run_scene(scene, Path(args.out), progress=not args.no_progress)
    _print_summary(summary, args.json)
    return _exit_code(summary)


def _batch(args: argparse.Namespace) -> int:
    """``tissuejax batch``: run a parameter sweep into one HDF5 file (tissuejax.batch).  A kill
    (SIGTERM, see :func:`main`) stops it like Ctrl-C: the committed chunks stay."""
    from tissuejax import batch, output

    sweep = batch.load_sweep(args.sweep, chunk=args.chunk)
    out = Path(args.out) if args.out else Path("tissuejax-batch") / f"{sweep.name}.h5"
    output.check_output_file(out, "sweep results file (--out)")  # before any scenario runs
    try:
        summary = batch.run_sweep(sweep, out, resume=args.resume, overwrite=args.overwrite, loop=args.loop,
                                  dask=args.dask, workers=args.workers, threads=args.threads, progress=not args.no_progress)
    except ImportError as err:  # --dask without the distributed package
        print(f"tissuejax: error: {err}", file=sys.stderr)
        return EXIT_BAD_SCENE
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(f"{summary['sweep']}: {summary['status']}, {summary['done']}/{summary['n_scenarios']} scenarios done "
              f"({summary['completed']} completed, {summary['failed']} failed, {summary['invalid']} invalid; ran {summary['ran']}, "
              f"skipped {summary['skipped']} finished before) in {summary['wall_s']:.1f} s; chunk {summary['chunk']}, {summary['chunks']} chunks")
        print(f"results: {summary['file']}")
    return EXIT_INTERRUPTED if summary["status"] == "interrupted" else EXIT_OK


def _safety_line(sf: dict) -> str:
    """One console line of a haptic session's fail-safe figures (HapticRun.safety())."""
    f = sf.get("fault")
    line = f"safety  {sf['invalid_reads']} invalid device reads, {sf['limited_ticks']} ticks limited, {sf['zeroed_ticks']} ticks zeroed"
    if f:
        zero = f"zero force at t = {f['zero_force_t_s']:.4f} s" if f.get("zero_force_t_s") is not None else f"zero-force write FAILED ({f.get('zero_force_error')})"
        line += f"; fault {f['kind']} at t = {f['t_s']:.4f} s ({f['message']}); {zero}"
    return line


def _haptic(args: argparse.Namespace) -> int:
    """``tissuejax haptic SCENE``: run the 1 kHz haptic loop over a physics scene (tissuejax.haptics).
    Exit 4 when a loop thread failed (the device was left at zero force)."""
    from tissuejax.haptics import config as hcfg
    from tissuejax.haptics.devices import DeviceError
    from tissuejax.haptics.loop import HapticLoopError

    if args.list:
        for name in hcfg.list_builtin():
            print(f"{name:18s} {hcfg.load_haptic_scene(name).description}")
        return EXIT_OK
    if not args.scene:
        raise ValueError("tissuejax haptic needs a SCENE (a haptic .toml or a built-in name; see tissuejax haptic --list)")
    sets = list(args.set or []) + ([f"loop.physics_backend={args.physics_backend}"] if getattr(args, "physics_backend", None) else [])
    hs = hcfg.load_haptic_scene(args.scene, sets, args.physics_set or [])
    out = Path(args.out) if args.out else Path("tissuejax-out") / f"haptic-{hs.name}"
    from tissuejax.output import check_output_dir

    check_output_dir(out)  # before the physics is built and the device started (exit 5)
    try:
        summary = hcfg.run_haptic(hs, out, device=args.device, duration=args.duration, trajectory=args.trajectory)
    except DeviceError as err:
        print(f"tissuejax: error: {err}", file=sys.stderr)
        return EXIT_BAD_SCENE
    except HapticLoopError as err:
        print(f"tissuejax: haptic loop stopped: {str(err).splitlines()[0]}", file=sys.stderr)
        files = getattr(err, "files", {}) or {}
        if err.run is not None:
            print(f"  {_safety_line(err.run.safety())}", file=sys.stderr)
        if files:
            print("  recorded up to the fault, written:", file=sys.stderr)
            for kind, path in files.items():
                print(f"    {kind:12s} {path}", file=sys.stderr)
        return 4
    except hcfg.SessionInterrupted as err:
        print("tissuejax: haptic session interrupted; the device was set to zero force", file=sys.stderr)
        for kind, path in err.files.items():
            print(f"    {kind:12s} {path}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.json:
        print(json.dumps(summary, default=float))
        return EXIT_OK
    st = summary["statistics"]
    h, ph, lm = st["haptic"], st["physics"], st["local_model"]
    print(f"{summary['scene']}: {summary['duration_s']:.1f} s with device {summary['device']}")
    print(f"  haptic  {h['achieved_rate_hz']:.1f} Hz (target {h['target_rate_hz']:.0f}), tick latency p50/p99/p99.9/max "
          f"{h['latency_ms']['p50']:.3f}/{h['latency_ms']['p99']:.3f}/{h['latency_ms']['p99.9']:.3f}/{h['latency_ms']['max']:.3f} ms, "
          f"deadlines met {100 * h['deadlines_met_fraction']:.2f} %, largest force step {h['max_force_step_N']:.3f} N, thread priority {h['thread_priority']}")
    print(f"  physics {ph['achieved_rate_hz']:.1f} Hz (target {ph['target_rate_hz']:.0f}), step p50 {ph['step_ms']['p50']:.1f} ms; "
          f"model age p50/max {h['model_age_ms']['p50']:.1f}/{h['model_age_ms']['max']:.1f} ms")
    print(f"  local model RMS force error {lm['rms_error_percent_of_peak']:.2f} % of the peak {lm['peak_force_N']:.3f} N")
    print(f"  {_safety_line(st['safety'])}")
    print("files written:")
    for kind, path in summary["files"].items():
        print(f"  {kind:14s} {path}")
    return EXIT_OK


def _fit(args: argparse.Namespace) -> int:
    """``tissuejax fit``: identify model parameters from a recording (tissuejax.identify)."""
    from tissuejax import fit_cli

    return fit_cli.run(args)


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
    p.add_argument("--loop", action="store_true", help="run scenarios one by one through the same jitted solve instead of vmapped chunks (the faster path on a CPU: 73-114 against 89-154 ms per scenario on 2 threads in three bench_batch.py runs)")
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
    p.add_argument("--physics-backend", choices=["process", "thread"], default=None,
                   help="run the physics in its own process (default; shared-memory snapshots) or in a thread (= --set loop.physics_backend=...)")
    p.add_argument("--list", action="store_true", help="list the built-in haptic scenes")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_haptic)

    p = sub.add_parser("fit", help="fit a model (mass-spring, fem, lem) to a recording (.h5 or .csv); no arguments: the shipped thigh data")
    from tissuejax import fit_cli

    fit_cli.add_arguments(p)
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


if __name__ == "__main__":
    entry()
