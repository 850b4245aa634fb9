"""The scene commands of ``tissuejax``: ``run``, ``check``, ``schema``, ``scenes``, ``demo``
(and ``demo --energies``) and ``batch``; each takes the parsed arguments and returns an exit
code (:mod:`tissuejax.cli.codes`).  Nothing heavy is imported until a command runs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from .codes import EXIT_BAD_SCENE, EXIT_DIVERGED, EXIT_FILESYSTEM, EXIT_INTERRUPTED, EXIT_OK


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
    rows.append(
        {"model": "springs/relative", "energy_J": float(springs.energy(x, sb, sp)), "max_force_N": float(jnp.max(jnp.linalg.norm(jax.grad(springs.energy)(x, sb, sp), axis=1))), "first_call_s": None}
    )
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
    raise sc.SceneError(f"{source!r} is neither a .toml file nor a built-in scene, haptic scene or sweep{f' (did you mean {close!r}?)' if close else ''}; built-in: {', '.join(every)}")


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
        what = {"kind": "scene", "name": scene.name, "scene_kind": scene.kind, "bodies": len(scene.bodies), "tools": len(scene.tools), "solver": scene.solver.type}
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
        summary = batch.run_sweep(sweep, out, resume=args.resume, overwrite=args.overwrite, loop=args.loop, dask=args.dask, workers=args.workers, threads=args.threads, progress=not args.no_progress)
    except ImportError as err:  # --dask without the distributed package
        print(f"tissuejax: error: {err}", file=sys.stderr)
        return EXIT_BAD_SCENE
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(
            f"{summary['sweep']}: {summary['status']}, {summary['done']}/{summary['n_scenarios']} scenarios done "
            f"({summary['completed']} completed, {summary['failed']} failed, {summary['invalid']} invalid; ran {summary['ran']}, "
            f"skipped {summary['skipped']} finished before) in {summary['wall_s']:.1f} s; chunk {summary['chunk']}, {summary['chunks']} chunks"
        )
        print(f"results: {summary['file']}")
    return EXIT_INTERRUPTED if summary["status"] == "interrupted" else EXIT_OK
