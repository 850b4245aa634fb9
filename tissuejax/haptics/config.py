r"""Haptic scene files and the ``tissuejax haptic`` run.

A haptic scene is a small TOML file (built-ins in ``tissuejax/scenes/haptic/``) that names a
physics scene (an ordinary :mod:`tissuejax.scene` file, which ``tissuejax run`` also runs on
its own) and adds the haptic settings.  Every key is checked as in :mod:`tissuejax.scene`:
unknown keys are errors that list the valid ones (and suggest the closest).

``[haptic]``  ``name``, ``description``, ``physics`` (required: a path relative to this file),
              ``tool`` (the physics tool the device drives; default: the only one),
              ``model`` = "plane" | "sphere" | "topological" (default "plane"),
              ``duration`` [s] (default 10, the CLI's ``--duration`` wins)
``[loop]``    ``haptic_rate`` [Hz] = 1000, ``physics_rate`` [Hz] = 60 (20–150 in the seed),
              ``k_initial`` [N/m] = 300, ``k_min`` [N/m] = 20, ``stiffness_every`` = 1,
              ``spin`` [s] (default: 0.3 ms thread / 0.6 period process backend), ``priority`` = "auto" | "fifo" | "normal",
              ``sphere_radius`` [m] (sphere model; default from the body's size),
              ``physics_backend`` = "process" (default: physics in its own process, snapshots
              through shared memory) | "thread", ``cpu_affinity`` = true (process backend:
              haptic thread on one core, physics on the others), fail-safe: ``watchdog_ticks``
              = 10 (haptic periods without a tick before the watchdog zeroes the force),
              ``physics_timeout`` [s] = 0.5 (longest wait for a new local model)
``[device]``  ``type`` = "simulated" (default) | "recorded" | "openhaptics" | "forcedimension",
              ``max_force`` [N] = 7, ``max_stiffness`` [N/m] = 1000, ``max_force_step`` [N] = 0.5,
              ``max_speed`` [m/s] = 5 (a faster position change is a jump: fault),
              ``stale_after`` [s] = 0.02 (devices that report their sample age)
  ``[device.script]``   the simulated probe path: ``start`` [3] m and ``moves`` = [{duration [s],
              move [3] m}, ...] (piecewise linear), ``repeat`` = false
  ``[device.hand]``     simulated hand: ``mass`` [kg] = 0.1, ``stiffness`` [N/m] = 300,
              ``damping`` [N·s/m] = 6, ``enabled`` = true (false: the probe follows the script exactly)
  ``[device.recorded]`` ``file`` (HDF5, relative to this file), ``repeat`` = false,
              ``gaps`` = "refuse" | "interpolate" | "keep" (rows with non-finite positions:
              refuse the file, bridge interior gaps up to ``max_gap`` [s] = 0.05 linearly, or
              replay them as invalid reads, which fault the session)
  ``[device.mapping]``  real devices: ``origin`` [3] m, ``scale`` = 1
``[echo]``    (optional) ``atlas`` (an image stack written by ``experiments/make_echo_images.py``;
              relative paths are looked up next to this file, then in the project root, or
              "synthetic" for the same stack generated in memory), ``probe_area`` [m²] (pressure
              = |F|/area), ``frames`` = 4 (interpolated frames written after the run)

Outputs of :func:`run_haptic` (in the output directory): ``stats.json`` (the
:meth:`~tissuejax.haptics.loop.HapticRun.statistics`), ``haptic.h5`` (the 1 kHz series, a
:func:`tissuejax.output.write_results` file: times, rendered force as ``/tools/forces``
(F,1,3), device position, ``/outputs/penetration`` [m], ``stiffness`` [N/m], ``model_age``
[s], ``latency`` [s], ``work`` [s], ``snapshot``), ``physics.h5`` (per physics step: full-model
force, local-model prediction, stiffness, solver statistics), ``plot.png`` (force, penetration,
tick latency), and with ``[echo]`` ``echo/frame_<i>.png`` (or ``.npy`` without matplotlib).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .. import interrupts
from .. import scene as sc
from ..scene import SceneError, keys
from . import schema
from .devices import DEVICE_TYPES, DeviceLimits, Hand, Script
from .loop import LoopOptions

__all__ = [
    "HapticScene",
    "SessionInterrupted",
    "load_haptic_scene",
    "list_builtin",
    "builtin_path",
    "run_haptic",
    "make_device",
    "make_physics",
    "physics_recipe",
    "physics_from_scene",
    "write_outputs",
]

_k = sc.schema.keys_of
TOP_KEYS = _k(schema.HapticFile)
HAPTIC_KEYS = _k(schema.HapticTable)
LOOP_KEYS = _k(schema.Loop)
DEVICE_KEYS = _k(schema.Device)
SCRIPT_KEYS = _k(schema.ScriptTable)
MOVE_KEYS = _k(schema.Move)
HAND_KEYS = _k(schema.HandTable)
RECORDED_KEYS = _k(schema.Recorded)
MAPPING_KEYS = _k(schema.MappingTable)
ECHO_KEYS = _k(schema.Echo)
del _k
_POS = "(0, inf)"


@dataclasses.dataclass(frozen=True)
class HapticScene:
    """A parsed haptic scene (see the module docstring); ``physics`` the parsed physics
    :class:`tissuejax.scene.Scene`; ``text`` the haptic TOML."""

    name: str
    description: str
    physics: sc.Scene
    physics_path: Path
    tool: str | None
    model: str
    duration: float
    loop: LoopOptions
    device_type: str
    limits: DeviceLimits
    script: Script | None
    hand: Hand | None
    recorded: Path | None
    recorded_repeat: bool
    mapping: dict
    echo: dict | None
    base_dir: Path
    text: str
    source: str | None = None  # what load_haptic_scene was given (the physics process reloads it)
    overrides: tuple = ()
    physics_overrides: tuple = ()
    recorded_gaps: dict = dataclasses.field(default_factory=lambda: {"gaps": "refuse", "max_gap": 0.05})


def parse_haptic(raw: dict, *, text: str, base_dir: Path, default_name: str, physics_overrides: Sequence[str] = ()) -> HapticScene:
    """Validate a haptic scene's TOML table tree (module docstring; the tables are
    :mod:`tissuejax.haptics.schema`)."""
    m = sc.schema.validate(raw, schema.HapticFile)
    h, lt, dt = m.haptic, m.loop, m.device
    ppath = Path(h.physics)
    if not ppath.is_absolute():
        ppath = base_dir / ppath
    if not ppath.is_file():
        raise SceneError(f"haptic.physics: physics scene file not found: {ppath}")
    physics = sc.load_scene(ppath, list(physics_overrides))
    try:
        loop = LoopOptions(
            haptic_rate=lt.haptic_rate,
            physics_rate=lt.physics_rate,
            model=h.model,
            k_initial=lt.k_initial,
            k_min=lt.k_min,
            stiffness_every=lt.stiffness_every,
            spin=lt.spin,
            priority=lt.priority,
            sphere_radius=lt.sphere_radius,
            physics_backend=lt.physics_backend,
            cpu_affinity=lt.cpu_affinity,
            watchdog_ticks=lt.watchdog_ticks,
            physics_timeout=lt.physics_timeout,
        )
    except ValueError as err:
        if isinstance(err, SceneError):
            raise
        raise SceneError(f"loop: {err}") from None
    limits = DeviceLimits(dt.max_force, dt.max_stiffness, dt.max_force_step, dt.max_speed, dt.stale_after)
    script = None
    if dt.script is not None:
        script = Script.from_segments(tuple(dt.script.start), [(mv.duration, tuple(mv.move)) for mv in dt.script.moves], dt.script.repeat)
    hand: Hand | None = Hand()
    if dt.hand is not None:
        hand = Hand(dt.hand.mass, dt.hand.stiffness, dt.hand.damping) if dt.hand.enabled else None
    recorded, rrep, rgaps = None, False, {"gaps": "refuse", "max_gap": 0.05}
    if dt.recorded is not None:
        recorded = Path(dt.recorded.file)
        recorded = recorded if recorded.is_absolute() else base_dir / recorded
        rrep = dt.recorded.repeat
        rgaps = {"gaps": dt.recorded.gaps, "max_gap": dt.recorded.max_gap}
    mapping = {} if dt.mapping is None else {"origin": tuple(dt.mapping.origin), "scale": dt.mapping.scale}
    echo = None if m.echo is None else {"atlas": m.echo.atlas, "probe_area": m.echo.probe_area, "frames": m.echo.frames}
    return HapticScene(
        h.name if h.name is not None else default_name,
        h.description,
        physics,
        ppath,
        h.tool,
        h.model,
        h.duration,
        loop,
        dt.type,
        limits,
        script,
        hand,
        recorded,
        rrep,
        mapping,
        echo,
        base_dir,
        text,
        recorded_gaps=rgaps,
    )


def list_builtin() -> list[str]:
    """Names of the built-in haptic scenes (``tissuejax/scenes/haptic/*.toml`` with a [haptic] table)."""
    root = resources.files("tissuejax") / "scenes" / "haptic"
    out = []
    for p in root.iterdir():
        if p.name.endswith(".toml") and not p.name.endswith("_physics.toml"):
            out.append(p.name[:-5])
    return sorted(out)


def builtin_path(name: str) -> Path:
    names = list_builtin()
    if name not in names:
        close = keys.closest(name, names)
        raise SceneError(f"unknown built-in haptic scene {name!r}{f' (did you mean {close!r}?)' if close else ''}; built-in haptic scenes: {', '.join(names)}")
    return Path(str(resources.files("tissuejax") / "scenes" / "haptic" / f"{name}.toml"))


def load_haptic_scene(source: str | Path, overrides: Sequence[str] = (), physics_overrides: Sequence[str] = ()) -> HapticScene:
    """A haptic scene from a ``.toml`` path or a built-in name, with ``key=value`` overrides of
    the haptic file (e.g. ``loop.physics_rate=150``) and of the physics scene."""
    p = Path(source)
    if not (str(source).endswith(".toml") or p.is_file()):
        p = builtin_path(str(source))
    if not p.is_file():
        raise SceneError(f"haptic scene file not found: {p}")
    text = p.read_text(encoding="utf-8")
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"{p}: invalid TOML: {err}") from None
    raw = sc.apply_overrides(raw, list(overrides))
    hs = parse_haptic(raw, text=text, base_dir=p.resolve().parent, default_name=p.stem, physics_overrides=physics_overrides)
    return dataclasses.replace(hs, source=str(p.resolve()), overrides=tuple(overrides), physics_overrides=tuple(physics_overrides))


# ------------------------------------------------------------------------------------------
def physics_from_scene(source: str, overrides: Sequence[str] = (), physics_overrides: Sequence[str] = ()):
    """The physics adapter of a haptic scene file or built-in name (what a
    :class:`~tissuejax.haptics.process.PhysicsRecipe` from :func:`physics_recipe` builds in
    the physics process)."""
    return make_physics(load_haptic_scene(source, overrides, physics_overrides))


def physics_recipe(hs: HapticScene):
    """The picklable recipe of ``hs``'s physics (for ``physics_backend = "process"``): the
    scene's source file and overrides, reloaded and built in the physics process."""
    from .process import PhysicsRecipe

    if hs.source is None:
        raise SceneError(
            "physics_backend = 'process' rebuilds the physics from the haptic scene file: load the scene with load_haptic_scene (a file or built-in name), or set loop.physics_backend = \"thread\""
        )
    return PhysicsRecipe.haptic_scene(hs.source, hs.overrides, hs.physics_overrides)


def make_physics(hs: HapticScene):
    """Build the physics scene and its adapter: FEM / mass-spring scenes
    (:func:`tissuejax.scene.build`) step implicitly under :class:`~.physics.SceneAdapter`; a
    long-element scene (``model = "lem"``, built by its body kind) is solved statically at
    each physics step under :class:`~.physics.LEMAdapter`, with the scene's tool following
    the device."""
    from .physics import LEMAdapter, SceneAdapter

    built = sc.build(hs.physics)
    try:
        if isinstance(built, sc.Built):
            return SceneAdapter(built, hs.tool, hs.loop.physics_rate, sphere_radius=hs.loop.sphere_radius)
        if getattr(built, "tool", None) is None:
            raise ValueError("a long-element physics scene needs a [[tool]] for the haptic point to drive")
        if hs.tool is not None and hs.tool != built.tool_name:
            raise ValueError(f"haptic.tool = {hs.tool!r} but the long-element scene's tool is {built.tool_name!r}")
        return LEMAdapter(built.body, built.params, built.tool, hs.loop.physics_rate, sphere_radius=hs.loop.sphere_radius)
    except ValueError as err:
        raise SceneError(f"{hs.physics_path.name}: {err}") from None


def make_device(hs: HapticScene, kind: str | None = None, recorded: str | Path | None = None):
    """The device the scene (or ``kind``) names."""
    from . import devices

    kind = kind or hs.device_type
    if kind not in DEVICE_TYPES:
        raise SceneError(f"--device must be one of {', '.join(DEVICE_TYPES)}, got {kind!r}")
    if kind == "simulated":
        if hs.script is None:
            raise SceneError("device 'simulated' needs a [device.script] (start and moves) in the haptic scene")
        return devices.SimulatedDevice(hs.script, hs.hand, hs.limits)
    if kind == "recorded":
        path = Path(recorded) if recorded is not None else hs.recorded
        if path is None:
            raise SceneError("device 'recorded' needs a trajectory file: [device.recorded] file = ... or --trajectory FILE")
        return devices.RecordedDevice(path, hs.limits, repeat=hs.recorded_repeat, **hs.recorded_gaps)
    if kind == "openhaptics":
        return devices.OpenHapticsDevice(limits=hs.limits, **hs.mapping)
    return devices.ForceDimensionDevice(limits=hs.limits, **hs.mapping)


def _plot(run, path: Path) -> Path | None:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return None
    from ..atomic import atomic_path

    fig = Figure(figsize=(7.0, 7.5), layout="tight")
    FigureCanvasAgg(fig)
    ax1, ax2, ax3 = fig.subplots(3, 1, sharex=True)
    fm = np.linalg.norm(run.force, axis=1)
    ax1.plot(run.t, fm, lw=0.8, label="rendered |F| (1 kHz)")
    ph = run.physics
    if len(ph["t_wall"]):
        ax1.plot(ph["t_wall"], np.linalg.norm(ph["force"], axis=1), ".", ms=3, label="full model |F| (physics)")
    ax1.set_ylabel("force [N]")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(True, alpha=0.3)
    ax2.plot(run.t, np.minimum(run.d, 0.0) * -1e3, lw=0.8)
    ax2.set_ylabel("penetration [mm]")
    ax2.grid(True, alpha=0.3)
    ax3.plot(run.t, run.latency * 1e3, lw=0.5)
    ax3.axhline(1e3 / run.options.haptic_rate, color="r", lw=0.8, ls="--", label="deadline")
    ax3.set_ylabel("tick latency [ms]")
    ax3.set_xlabel("time [s]")
    ax3.set_yscale("log")
    ax3.legend(loc="upper right", fontsize=8)
    ax3.grid(True, alpha=0.3)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    return path


def write_outputs(run, out: Path, *, name: str, text: str = "", params: dict | None = None) -> dict[str, str]:
    """Write stats.json, haptic.h5, physics.h5 and plot.png (module docstring) as one unit
    (:class:`tissuejax.output.RunFolder`: all staged, then published with ``haptic.h5``
    last; the files of an earlier session that this one does not write, e.g. its
    physics.h5, are removed; temporaries of killed sessions are cleaned up).  Both HDF5
    files carry the session's ``run_id`` and ``haptic.h5`` names ``physics.h5`` as its
    companion, so :func:`~tissuejax.output.read_results` refuses a mixed pair.  Raises
    :class:`~tissuejax.output.OutputError` for a folder that cannot be written and
    ``OSError`` for a failing write (nothing is published then)."""
    from .. import output

    folder = output.RunFolder(out, ("stats.json", "physics.h5", "plot.png", "haptic.h5"), entry="haptic.h5")
    out = folder.path
    with folder:  # aborts (removes the staged files) when a writer raises
        stats = run.statistics()
        stats["scene"] = name
        with folder.stage("stats.json") as tmp:
            tmp.write_text(json.dumps(stats, indent=2, default=float))
        ph = run.physics
        if len(ph["t_wall"]):
            with folder.stage("physics.h5") as tmp:
                output.write_results(
                    tmp,
                    times=ph["t_wall"],
                    tool_forces=np.asarray(ph["force"])[:, None, :],
                    tool_positions=np.asarray(ph["x_tool"])[:, None, :],
                    tool_names=["tool"],
                    solver_stats={"iterations": ph["iterations"], "converged": ph["converged"], "step_time": ph["step_time"]},
                    outputs={"t_sim": ph["t_sim"], "force_local": np.asarray(ph["force_local"]), "stiffness": ph["stiffness"]},
                    params=params or {},
                    scene_text=text,
                    message="physics steps of the haptic loop",
                    run_id=folder.run_id,
                )
        with folder.stage("haptic.h5") as tmp:
            output.write_results(
                tmp,
                times=run.t,
                tool_forces=run.force[:, None, :],
                tool_positions=run.x[:, None, :],
                tool_names=["device"],
                outputs={
                    "device_position": run.x,
                    "penetration": np.minimum(run.d, 0.0),
                    "distance": run.d,
                    "stiffness": run.k,
                    "model_age": run.age,
                    "latency": run.latency,
                    "work": run.work,
                    "snapshot": run.seq,
                },
                params=params or {},
                scene_text=text,
                message=f"haptic loop, {run.t.size} ticks",
                run_id=folder.run_id,
                run_files={"physics": "physics.h5"} if "physics.h5" in folder.staged else None,
            )
        with folder.stage("plot.png", required=False) as tmp:
            _plot(run, tmp)
        published = folder.commit()
    kinds = {"stats": "stats.json", "haptic": "haptic.h5", "physics": "physics.h5", "plot": "plot.png"}
    return {k: str(out / n) for k, n in kinds.items() if n in published}


class SessionInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) stopped a haptic session; the device was zeroed first and the
    recording up to then was written: ``files`` (kind → path)."""

    def __init__(self, files: dict[str, str]):
        super().__init__("haptic session interrupted")
        self.files = files


def run_haptic(hs: HapticScene, out_dir: str | Path, *, device: Any = None, duration: float | None = None, trajectory: str | Path | None = None) -> dict[str, Any]:
    """Build, run and write a haptic scene; returns a summary (statistics + files).
    ``device``: a device type name (default: the scene's), or a device object (the
    :class:`~tissuejax.haptics.devices.Device` protocol) to use as it is.

    A fault (:class:`~tissuejax.haptics.loop.HapticLoopError`) or an interrupt still writes
    what was recorded up to then (``stats.json`` with ``safety.fault``: its kind, reason and
    time; ``haptic.h5``; ``physics.h5`` when the physics log survived; the plot), then the
    error is re-raised with ``files`` set on it (an interrupt as :class:`SessionInterrupted`).
    Echo frames are written only for a completed session."""
    from .loop import HapticLoop, HapticLoopError

    dev = device if device is not None and not isinstance(device, str) else make_device(hs, device, trajectory)
    physics = physics_recipe(hs) if hs.loop.physics_backend == "process" else make_physics(hs)
    T = float(duration if duration is not None else hs.duration)
    params = {"loop": {k: v for k, v in dataclasses.asdict(hs.loop).items() if v is not None}, "limits": dataclasses.asdict(hs.limits)}
    text = hs.text + "\n# ---- physics scene ----\n" + hs.physics.text
    loop = HapticLoop(physics, dev, hs.loop)
    try:
        run = loop.run(T)
    except HapticLoopError as err:
        err.files = write_outputs(err.run, Path(out_dir), name=hs.name, text=text, params=params) if err.run is not None else {}
        raise
    except KeyboardInterrupt:
        interrupts.clear()  # handled here: zero force was written, the recording is written next
        files = write_outputs(loop.last_run, Path(out_dir), name=hs.name, text=text, params=params) if loop.last_run is not None else {}
        raise SessionInterrupted(files) from None
    files = write_outputs(run, Path(out_dir), name=hs.name, text=text, params=params)
    if hs.echo is not None:
        from . import echo

        files.update(echo.write_exam_frames(hs, run, Path(out_dir) / "echo"))
    stats = run.statistics()
    kind = device if isinstance(device, str) else (type(device).__name__ if device is not None else hs.device_type)
    return {"scene": hs.name, "duration_s": T, "device": kind, "statistics": stats, "files": files}
