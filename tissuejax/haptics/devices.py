r"""Haptic devices behind one small protocol (:class:`Device`).

A device has ``limits`` (:class:`DeviceLimits`), ``start()``, ``read_position(t) -> (3,)``
[m] (scene coordinates), ``write_force(f (3,) [N], t)`` (the force ON the user's hand/tool)
and ``stop()`` (which must leave the device with zero force).  ``t`` is the loop's clock
[s] since start (``time.perf_counter`` based); simulated devices integrate to it.

* :class:`SimulatedDevice` — a scripted probe path p(t) (keyframes, piecewise linear,
  optionally repeated) and, optionally, a **simulated hand**: a point mass m pulled toward
  the script by a spring–damper and pushed by the rendered force F,

      m ẍ = k_h (p(t) − x) + c_h (ṗ(t) − ẋ) + F          (semi-implicit Euler per tick)

  so rendered forces feed back into the motion and an unstable rendering would show.
  Without a hand the position is the script itself.
* :class:`RecordedDevice` — replays an HDF5 trajectory (``/times`` (T,) [s], ``/positions``
  (T,3) [m]; or a ``tissuejax haptic`` series file, whose ``/outputs/device_position`` it
  reads), linearly interpolated, optionally looped; rows with non-finite positions are
  refused unless asked otherwise (``gaps``: interpolate a short interior gap, or replay it
  as invalid reads).
* :class:`OpenHapticsDevice` (PHANTOM-class, through ``pyOpenHaptics``) and
  :class:`ForceDimensionDevice` (through ``forcedimension_core``) — optional, imported only
  when selected; a missing driver is a clear :class:`DeviceError`.  Both map device
  coordinates to the scene with ``x = origin + scale · R x_dev`` and forces back with Rᵀ.
  (Untested here: no hardware on the development machine.)
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import threading
import time
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from ..errors import DeviceError

__all__ = [
    "DeviceError",
    "DeviceLimits",
    "Device",
    "Script",
    "Hand",
    "SimulatedDevice",
    "RecordedDevice",
    "OpenHapticsDevice",
    "ForceDimensionDevice",
    "write_trajectory",
    "DEVICE_TYPES",
    "RECORDED_GAPS",
]

DEVICE_TYPES = ("simulated", "recorded", "openhaptics", "forcedimension")


@dataclasses.dataclass(frozen=True)
class DeviceLimits:
    """max_force [N] (peak force the device renders), max_stiffness [N/m] (largest stable
    rendered stiffness, PHANTOM-class ≈ 1–3 N/mm), max_force_step [N] (largest force change
    between two ticks).

    Fail-safe limits (:mod:`tissuejax.haptics.loop` faults the session, with zero force in
    the same tick, when a read breaks them): max_speed [m/s] — a position that moved faster
    than this since the last read is a jump (a glitch or a lost encoder count; a hand moves
    at ≲ 2–3 m/s); stale_after [s] — a device that reports the age of its position sample
    (``position_age``) is stale when the sample is older than this."""

    max_force: float = 7.0
    max_stiffness: float = 1000.0
    max_force_step: float = 0.5
    max_speed: float = 5.0
    stale_after: float = 0.02

    def __post_init__(self):
        for k in ("max_force", "max_stiffness", "max_force_step", "max_speed", "stale_after"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"DeviceLimits.{k} must be a positive finite number, got {v!r}")


class Device(Protocol):
    """The device protocol (module docstring).  A device may also define
    ``position_age(t) -> float`` [s], the age of the position sample ``read_position`` returns
    (how long ago the hardware produced it); the loop then faults on a stale device
    (:attr:`DeviceLimits.stale_after`)."""

    limits: DeviceLimits

    def start(self) -> None: ...

    def read_position(self, t: float) -> np.ndarray: ...

    def write_force(self, force: np.ndarray, t: float) -> None: ...

    def stop(self) -> None: ...


# ------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Script:
    """A probe path: keyframe ``times`` (K,) [s] (increasing) and ``positions`` (K,3) [m],
    piecewise linear; ``repeat``: wrap time modulo the last keyframe time."""

    times: np.ndarray
    positions: np.ndarray
    repeat: bool = False

    def __post_init__(self):
        t = np.asarray(self.times, float)
        p = np.asarray(self.positions, float)
        if t.ndim != 1 or t.size < 1 or p.shape != (t.size, 3):
            raise ValueError(f"Script needs times (K,) and positions (K, 3); got {t.shape} and {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("Script times/positions must be finite")
        if t.size > 1 and np.any(np.diff(t) <= 0):
            raise ValueError("Script times must be strictly increasing")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "positions", p)
        # plain-float copies for the 1 kHz path (NumPy calls on 3 numbers cost ~10x more)
        object.__setattr__(self, "_tl", t.tolist())
        object.__setattr__(self, "_pl", [tuple(r) for r in p.tolist()])

    @classmethod
    def from_segments(cls, start: Sequence[float], moves: Sequence[tuple[float, Sequence[float]]], repeat: bool = False) -> "Script":
        """Start at ``start`` (3,) and apply moves (duration [s], displacement (3,) [m])."""
        t, p = [0.0], [np.asarray(start, float)]
        for dur, dx in moves:
            t.append(t[-1] + float(dur))
            p.append(p[-1] + np.asarray(dx, float))
        return cls(np.array(t), np.array(p), repeat)

    def _wrap(self, t: float) -> float:
        if self.repeat and self.times[-1] > 0:
            return float(t) % float(self.times[-1])
        return float(t)

    def position(self, t: float) -> np.ndarray:
        return np.array(self.position3(t))

    def velocity(self, t: float) -> np.ndarray:
        return np.array(self.velocity3(t))

    def position3(self, t: float) -> tuple[float, float, float]:
        """p(t) as three floats: ``np.interp`` per coordinate (clamped at both ends), in
        plain Python (the same IEEE operations)."""
        tt = self._wrap(t)
        T, P = self._tl, self._pl
        j = bisect.bisect_right(T, tt) - 1
        if j < 0:
            return P[0]
        if j >= len(T) - 1:
            return P[-1]
        if tt == T[j]:
            return P[j]
        p0, p1 = P[j], P[j + 1]
        h = T[j + 1] - T[j]
        dt0 = tt - T[j]
        return ((p1[0] - p0[0]) / h * dt0 + p0[0], (p1[1] - p0[1]) / h * dt0 + p0[1], (p1[2] - p0[2]) / h * dt0 + p0[2])

    def velocity3(self, t: float) -> tuple[float, float, float]:
        """ṗ(t) as three floats (zero outside the keyframes; the right-hand segment's slope at a keyframe)."""
        tt = self._wrap(t)
        T, P = self._tl, self._pl
        n = len(T)
        if n < 2 or tt < T[0] or tt > T[-1]:
            return (0.0, 0.0, 0.0)
        i = min(max(bisect.bisect_right(T, tt) - 1, 0), n - 2)
        h = T[i + 1] - T[i]
        p0, p1 = P[i], P[i + 1]
        return ((p1[0] - p0[0]) / h, (p1[1] - p0[1]) / h, (p1[2] - p0[2]) / h)


@dataclasses.dataclass(frozen=True)
class Hand:
    """Simulated hand impedance: mass [kg], stiffness [N/m], damping [N·s/m] toward the script."""

    mass: float = 0.1
    stiffness: float = 300.0
    damping: float = 6.0

    def __post_init__(self):
        if not (self.mass > 0 and self.stiffness >= 0 and self.damping >= 0):
            raise ValueError(f"Hand needs mass > 0, stiffness >= 0, damping >= 0; got {self}")


class SimulatedDevice:
    """Scripted probe (+ optional simulated hand); see the module docstring.  ``substep``
    [s]: largest integration step of the hand (long gaps between ticks are subdivided)."""

    def __init__(self, script: Script, hand: Hand | None = Hand(), limits: DeviceLimits = DeviceLimits(), substep: float = 5e-4):
        self.script, self.hand, self.limits = script, hand, limits
        self.substep = float(substep)
        self._lock = threading.Lock()
        self.reset()

    # state as plain floats (x, v, force are NumPy copies for callers)
    @property
    def x(self) -> np.ndarray:
        return np.array(self._x)

    @property
    def v(self) -> np.ndarray:
        return np.array(self._v)

    @property
    def force(self) -> np.ndarray:
        return np.array(self._f)

    def reset(self) -> None:
        self._x = self.script.position3(0.0)
        self._v = self.script.velocity3(0.0)
        self.t = 0.0
        self._f = (0.0, 0.0, 0.0)
        self.work = 0.0  # ∫ F·ẋ dt [J]: energy the rendered force put into the hand
        self.rejected_forces = 0

    def start(self) -> None:
        self.reset()

    def _advance(self, t: float) -> None:
        f0, f1, f2 = self._f
        if self.hand is None:
            x_new = self.script.position3(t)
            x = self._x
            self.work += f0 * (x_new[0] - x[0]) + f1 * (x_new[1] - x[1]) + f2 * (x_new[2] - x[2])
            self._x, self.t = x_new, t
            return
        h = self.hand
        m, kh, ch = h.mass, h.stiffness, h.damping
        pos, vel = self.script.position3, self.script.velocity3
        x0, x1, x2 = self._x
        v0, v1, v2 = self._v
        tc, work, sub = self.t, self.work, self.substep
        while tc < t - 1e-12:
            dt = min(sub, t - tc)
            tn = tc + dt
            p, pv = pos(tn), vel(tn)
            v0 = v0 + dt * ((kh * (p[0] - x0) + ch * (pv[0] - v0) + f0) / m)
            v1 = v1 + dt * ((kh * (p[1] - x1) + ch * (pv[1] - v1) + f1) / m)
            v2 = v2 + dt * ((kh * (p[2] - x2) + ch * (pv[2] - v2) + f2) / m)
            d0, d1, d2 = dt * v0, dt * v1, dt * v2
            work += f0 * d0 + f1 * d1 + f2 * d2
            x0, x1, x2 = x0 + d0, x1 + d1, x2 + d2
            tc = tn
        self._x, self._v, self.t, self.work = (x0, x1, x2), (v0, v1, v2), tc, work

    def read_position(self, t: float) -> np.ndarray:
        with self._lock:
            self._advance(float(t))
            return np.array(self._x)

    def write_force(self, force: np.ndarray, t: float) -> None:
        """Apply ``force`` (3,) [N] to the hand; a non-finite or wrongly shaped force is
        refused (the hand gets zero force) and counted in ``rejected_forces``."""
        f = np.asarray(force, float).ravel().tolist()
        ok = len(f) == 3 and all(math.isfinite(c) for c in f)
        with self._lock:
            if ok:
                self._f = (f[0], f[1], f[2])
            else:
                self._f = (0.0, 0.0, 0.0)
                self.rejected_forces += 1

    def stop(self) -> None:
        with self._lock:
            self._f = (0.0, 0.0, 0.0)


# ------------------------------------------------------------------------------------------
TRAJECTORY_FORMAT = "tissuejax-haptic-trajectory"


def write_trajectory(path: str | Path, times: np.ndarray, positions: np.ndarray) -> Path:
    """Write a device trajectory for :class:`RecordedDevice` (atomically): attrs ``format =
    "tissuejax-haptic-trajectory"``, ``/times`` (T,) [s], ``/positions`` (T,3) [m]."""
    import h5py

    from ..atomic import atomic_path

    t = np.asarray(times, float)
    p = np.asarray(positions, float)
    if t.ndim != 1 or p.shape != (t.size, 3):
        raise ValueError(f"trajectory needs times (T,) and positions (T, 3), got {t.shape}, {p.shape}")
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = TRAJECTORY_FORMAT
            f.create_dataset("times", data=t)
            f.create_dataset("positions", data=p)
    return path


RECORDED_GAPS = ("refuse", "interpolate", "keep")


def _nan_runs(ok: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [i, j) of the runs of False in ``ok``."""
    runs, i, n = [], 0, ok.size
    while i < n:
        if ok[i]:
            i += 1
            continue
        j = i
        while j < n and not ok[j]:
            j += 1
        runs.append((i, j))
        i = j
    return runs


class RecordedDevice:
    """Replays a recorded trajectory (module docstring); forces written are kept in
    ``forces`` (a list of (t, F)) when ``keep_forces``.

    Rows with a non-finite position (a dropped sample) are handled by ``gaps``:
    ``"refuse"`` (default) — a :class:`DeviceError` naming the rows and their times;
    ``"interpolate"`` — linear interpolation between the finite samples on either side,
    only across gaps up to ``max_gap`` [s] long (from the last finite sample before to the
    first after; a longer gap, or one at the start or end, is refused); ``"keep"`` — replay
    them: ``read_position`` returns NaN inside a gap, which the haptic loop treats as an
    invalid read (zero force, the session stops).  A gap is never filled with another
    sample's position.  ``gaps`` reports the gaps found as (t_from, t_to) [s] pairs."""

    def __init__(self, path: str | Path, limits: DeviceLimits = DeviceLimits(), repeat: bool = False, keep_forces: bool = False, gaps: str = "refuse", max_gap: float = 0.05):
        import h5py

        path = Path(path)
        if gaps not in RECORDED_GAPS:
            raise ValueError(f"RecordedDevice gaps must be one of {RECORDED_GAPS}, got {gaps!r}")
        if not (isinstance(max_gap, (int, float)) and math.isfinite(max_gap) and max_gap > 0):
            raise ValueError(f"RecordedDevice max_gap must be a positive number of seconds, got {max_gap!r}")
        if not path.is_file():
            raise DeviceError(f"recorded trajectory not found: {path}")
        try:
            with h5py.File(path, "r") as f:
                if "positions" in f and "times" in f:
                    t, p = f["times"][()], f["positions"][()]
                elif "outputs" in f and "device_position" in f["outputs"]:
                    t, p = f["times"][()], f["outputs/device_position"][()]
                else:
                    raise DeviceError(f"{path}: no /times + /positions (or /outputs/device_position) datasets; write one with tissuejax.haptics.devices.write_trajectory")
        except OSError as err:
            raise DeviceError(f"{path} is not a readable HDF5 file: {err}") from None
        t = np.asarray(t, float)
        p = np.asarray(p, float)
        if t.ndim != 1 or p.shape != (t.size, 3) or t.size < 2:
            raise DeviceError(f"{path}: trajectory needs times (T,) and positions (T, 3) with T >= 2, got {t.shape}, {p.shape}")
        if not np.all(np.isfinite(t)):
            raise DeviceError(f"{path}: trajectory times must be finite ({int(np.sum(~np.isfinite(t)))} are not)")
        if np.any(np.diff(t) <= 0):
            raise DeviceError(f"{path}: trajectory times must be strictly increasing")
        ok = np.all(np.isfinite(p), axis=1)
        t = t - t[0]
        runs = _nan_runs(ok)
        if not ok.any():
            raise DeviceError(f"{path}: every position in the trajectory is non-finite (NaN or inf); nothing to replay")
        self.gaps = [(float(t[i - 1]) if i > 0 else float(t[i]), float(t[j]) if j < t.size else float(t[j - 1])) for i, j in runs]
        if runs and gaps != "keep":

            def describe(i, j):
                return f"rows {i}-{j - 1} (t = {t[i]:.4g}-{t[j - 1]:.4g} s)" if j - i > 1 else f"row {i} (t = {t[i]:.4g} s)"

            listed = ", ".join(describe(i, j) for i, j in runs[:5]) + (f" and {len(runs) - 5} more" if len(runs) > 5 else "")
            bad = [(i, j) for i, j in runs if i == 0 or j == t.size or t[j] - t[i - 1] > max_gap] if gaps == "interpolate" else runs
            if bad:
                why = (
                    f'; gaps = "interpolate" fills only interior gaps up to max_gap = {max_gap:g} s, and {", ".join(describe(i, j) for i, j in bad[:5])} is not one'
                    if gaps == "interpolate"
                    else '; set gaps = "interpolate" (with max_gap) to bridge short interior gaps linearly, or gaps = "keep" to replay '
                    "them as invalid reads (the loop then stops at the gap with zero force)"
                )
                raise DeviceError(f"{path}: the trajectory has non-finite positions at {listed}{why}")
        # the script interpolates between finite rows only: linear across an interior gap
        self.script = Script(t[ok], p[ok], repeat)
        self._bad = [(float(t[i - 1]) if i > 0 else -math.inf, float(t[j]) if j < t.size else math.inf) for i, j in runs] if gaps == "keep" else []
        self._period = float(t[-1])
        self.gap_mode = gaps
        self.limits = limits
        self.keep_forces = keep_forces
        self.forces: list[tuple[float, np.ndarray]] = []
        self.force = np.zeros(3)

    @property
    def duration(self) -> float:
        return float(self._period)

    def start(self) -> None:
        self.forces.clear()

    def read_position(self, t: float) -> np.ndarray:
        if self._bad:
            tt = float(t) % self._period if self.script.repeat and self._period > 0 else float(t)
            for a, b in self._bad:
                if a < tt < b:
                    return np.full(3, np.nan)
        return self.script.position(t)

    def write_force(self, force: np.ndarray, t: float) -> None:
        self.force = np.asarray(force, float).copy()
        if self.keep_forces:
            self.forces.append((float(t), self.force))

    def stop(self) -> None:
        self.force = np.zeros(3)


# ------------------------------------------------------------------------------------------
class _Mapped:
    """Device ↔ scene coordinates: x = origin + scale · R x_dev; f_dev = Rᵀ f."""

    def __init__(self, origin=(0.0, 0.0, 0.0), scale: float = 1.0, rotation=None):
        self.origin = np.asarray(origin, float)
        self.scale = float(scale)
        self.R = np.eye(3) if rotation is None else np.asarray(rotation, float)

    def to_scene(self, x_dev) -> np.ndarray:
        return self.origin + self.scale * (self.R @ np.asarray(x_dev, float))

    def to_device(self, f) -> np.ndarray:
        return self.R.T @ np.asarray(f, float)


class OpenHapticsDevice(_Mapped):
    """PHANTOM-class devices through OpenHaptics' Python wrapper ``pyOpenHaptics``
    (``pip install pyOpenHaptics`` plus the OpenHaptics SDK and device drivers).  The
    wrapper runs its own servo callback: it copies the latest position out and the latest
    force in.  Positions from the driver are in mm (converted to m)."""

    def __init__(self, device_name: str = "Default Device", limits: DeviceLimits = DeviceLimits(max_force=3.3, max_stiffness=800.0), **mapping):
        super().__init__(**mapping)
        try:
            import pyOpenHaptics.hd as hd
            from pyOpenHaptics.hd_callback import hd_callback
            from pyOpenHaptics.hd_device import HapticDevice
        except ImportError as err:
            raise DeviceError("device 'openhaptics' needs the pyOpenHaptics package and the OpenHaptics SDK/drivers: pip install pyOpenHaptics (see its README for the SDK)") from err
        self.limits = limits
        self._hd = hd
        self._pos = np.zeros(3)
        self._force = np.zeros(3)
        lock = threading.Lock()
        self._lock = lock
        owner = self

        self._t_sample = time.perf_counter()

        @hd_callback
        def servo():
            tr = hd.get_transform()
            with lock:
                owner._pos = np.array([tr[3][0], tr[3][1], tr[3][2]], float) * 1e-3
                owner._t_sample = time.perf_counter()
                f = owner._force.tolist()
            hd.set_force(f)

        self._device = HapticDevice(device_name=device_name, callback=servo)

    def start(self) -> None:
        pass

    def read_position(self, t: float) -> np.ndarray:
        with self._lock:
            return self.to_scene(self._pos)

    def position_age(self, t: float) -> float:
        """Seconds since the driver's servo callback last delivered a position (a stopped
        servo loop makes the device stale: the haptic loop then faults with zero force)."""
        with self._lock:
            return time.perf_counter() - self._t_sample

    def write_force(self, force: np.ndarray, t: float) -> None:
        with self._lock:
            self._force = self.to_device(force)

    def stop(self) -> None:
        with self._lock:
            self._force = np.zeros(3)
        close = getattr(self._device, "close", None)
        if close is not None:
            close()


class ForceDimensionDevice(_Mapped):
    """Force Dimension devices (omega, delta, sigma, Novint Falcon) through
    ``forcedimension_core`` (``pip install forcedimension_core`` plus the Force Dimension SDK):
    ``dhd.open``, ``dhd.getPosition``, ``dhd.setForce``, ``dhd.close``."""

    def __init__(self, limits: DeviceLimits = DeviceLimits(max_force=12.0, max_stiffness=2000.0), **mapping):
        super().__init__(**mapping)
        try:
            from forcedimension_core import dhd
        except ImportError as err:
            raise DeviceError("device 'forcedimension' needs the forcedimension_core package and the Force Dimension SDK: pip install forcedimension_core") from err
        self._dhd = dhd
        self.limits = limits
        self._buf = [0.0, 0.0, 0.0]
        self._open = False

    def start(self) -> None:
        if self._dhd.open() == -1:
            raise DeviceError(f"Force Dimension device did not open: {self._dhd.errorGetLastStr()}")
        self._open = True

    def read_position(self, t: float) -> np.ndarray:
        if self._dhd.getPosition(out=self._buf) == -1:
            return np.full(3, np.nan)  # an invalid read: the loop faults (zero force, the session stops)
        return self.to_scene(self._buf)

    def write_force(self, force: np.ndarray, t: float) -> None:
        f = self.to_device(force)
        self._dhd.setForce(float(f[0]), float(f[1]), float(f[2]))

    def stop(self) -> None:
        if self._open:
            self._dhd.setForce(0.0, 0.0, 0.0)
            self._dhd.close()
            self._open = False
