"""The tables of a haptic scene file, as :mod:`tissuejax.scene.schema` models: the validator,
the Python builder and the JSON Schema (``tissuejax schema haptic``).  The format is described
in :mod:`tissuejax.haptics.config`."""

from __future__ import annotations

from typing import Any

from pydantic import model_validator

from ..errors import SceneError
from ..scene.schema import HERE, Bool, Choice, Real, Str, Table, Tables, Vector, field, refuse
from .devices import DEVICE_TYPES, RECORDED_GAPS
from .local import MODEL_KINDS
from .loop import PHYSICS_BACKENDS

__all__ = ["HapticTable", "Loop", "Move", "ScriptTable", "HandTable", "Recorded", "MappingTable", "Device", "Echo", "HapticFile"]

_POS = "(0, inf)"


def _integer1(v: Any, path: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise SceneError(f"{path} must be an integer >= 1, got {v!r}")
    return int(v)


Count = field(_integer1, {"type": "integer", "minimum": 1}, int)


class HapticTable(Table):
    """``[haptic]``: the physics scene file (relative to this file), the tool to render, the local
    model kind and the session duration [s]."""

    name: Str | None = None
    description: Str = ""
    physics: Str
    tool: Str | None = None
    model: Choice(tuple(MODEL_KINDS)) = "plane"
    duration: Real(_POS) = 10.0


class Loop(Table):
    """``[loop]``: the haptic rate [Hz] and the physics rate [Hz], the local model's stiffness
    [N/m] (initial, floor, refresh every N physics steps), the scheduling (spin [s], priority,
    backend, CPU affinity) and the fault limits (watchdog ticks, physics timeout [s])."""

    haptic_rate: Real("[100, 10000]") = 1000.0
    physics_rate: Real("[1, 1000]") = 60.0
    k_initial: Real(_POS) = 300.0
    k_min: Real("[0, inf)") = 20.0
    stiffness_every: Count = 1
    spin: Real("[0, 0.01]") | None = None
    priority: Choice(("auto", "fifo", "normal")) = "auto"
    sphere_radius: Real(_POS) | None = None
    physics_backend: Choice(tuple(PHYSICS_BACKENDS)) = "process"
    cpu_affinity: Bool = True
    watchdog_ticks: Count = 10
    physics_timeout: Real("(0, 60]") = 0.5


class Move(Table):
    """One scripted move: ``move`` [m] (relative) over ``duration`` [s]."""

    duration: Real(_POS)
    move: Vector(3) = (0.0, 0.0, 0.0)


class ScriptTable(Table):
    """``device.script``: the simulated hand's path from ``start`` [m]."""

    start: Vector(3)
    moves: Tables(Move) = []
    repeat: Bool = False

    @model_validator(mode="after")
    def _some_moves(self) -> "ScriptTable":
        if not self.moves:
            raise refuse(f"{HERE}.moves needs at least one {{duration, move}} entry")
        return self


class HandTable(Table):
    """``device.hand``: the simulated hand's mass [kg], grip stiffness [N/m] and damping [N·s/m]."""

    mass: Real(_POS) = 0.1
    stiffness: Real("[0, inf)") = 300.0
    damping: Real("[0, inf)") = 6.0
    enabled: Bool = True


class Recorded(Table):
    """``device.recorded``: an HDF5 trajectory to replay; what to do with NaN gaps."""

    file: Str
    repeat: Bool = False
    gaps: Choice(tuple(RECORDED_GAPS)) = "refuse"
    max_gap: Real(_POS) = 0.05


class MappingTable(Table):
    """``device.mapping``: device frame → scene frame (origin [m], scale)."""

    origin: Vector(3) = (0.0, 0.0, 0.0)
    scale: Real(_POS) = 1.0


class Device(Table):
    """``[device]``: the device type and its safety limits (force [N], stiffness [N/m], force
    step per tick [N], speed [m/s], stale sample age [s])."""

    type: Choice(tuple(DEVICE_TYPES)) = "simulated"
    max_force: Real(_POS) = 7.0
    max_stiffness: Real(_POS) = 1000.0
    max_force_step: Real(_POS) = 0.5
    max_speed: Real(_POS) = 5.0
    stale_after: Real(_POS) = 0.02
    script: ScriptTable | None = None
    hand: HandTable | None = None
    recorded: Recorded | None = None
    mapping: MappingTable | None = None


class Echo(Table):
    """``[echo]``: the echographic image atlas, the probe area [m²] and frames per image."""

    atlas: Str
    probe_area: Real(_POS)
    frames: Count = 4


class HapticFile(Table):
    """A haptic scene file."""

    haptic: HapticTable
    loop: Loop = Loop()
    device: Device = Device()
    echo: Echo | None = None
