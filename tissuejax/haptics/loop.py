r"""Two rates (SPEC §7.5, DESIGN "Two rates"): the physics steps the body at 20–150 Hz and
publishes an immutable local-model snapshot; a haptic thread renders it at 1 kHz.

Two physics backends (:attr:`LoopOptions.physics_backend`):

``"process"`` (default)
    the physics runs in a child process (:mod:`.process`, ``multiprocessing`` "spawn"
    context) that builds its adapter from a picklable :class:`~.process.PhysicsRecipe`,
    compiles, then steps at the physics rate; snapshots and the device position cross through
    shared memory with a seqlock (:mod:`.shm`).  The haptic process never touches JAX and its
    haptic thread gets a CPU core of its own (``cpu_affinity``), so neither the physics'
    Python/JAX dispatch (the GIL) nor XLA's intra-op threads can delay a tick.
``"thread"``
    the physics runs in a thread of this process (described below); accepts an adapter
    object or a recipe.

The physics side is the same in both (:class:`PhysicsStepper`):

Physics (JAX, jitted once before the loop starts)
    repeat: x ← the latest device position the haptic thread published; report ← adapter.step(x)
    (the tool's reference point follows the haptic point); k ← the report's effective contact
    stiffness (kept from the last contact when out of contact); snapshot ← build_snapshot(...);
    publish it (thread backend: ``self.snapshot = snapshot``, one reference assignment, atomic
    under the GIL; process backend: the snapshot seqlock) so the haptic thread never sees a
    half-built model; sleep to the next period (a step slower than the
    period starts the next one at once and the schedule catches up, up to one period of lag;
    the achieved rate is reported).  Before building the
    new snapshot, the previous one is evaluated at the new position: that is the local model's
    prediction error against the full model at the same probe position.

Haptic thread (plain Python + NumPy, no JAX)
    tick i is scheduled at t₀ + i/f_H; a hybrid scheduler sleeps until ``spin`` before the
    deadline, then spins on ``perf_counter`` (with ``sleep(0)`` to yield the GIL); read the
    device, :meth:`Renderer.tick` (proxy, stiffness ramp, blend, limits), write the force, log
    latency (force written − scheduled start), work time and the model's age.  A tick that
    completes after the next slot counts as a missed deadline; slots that passed while a tick
    was late are skipped (and counted), so the loop never bursts.

With the thread backend, the interpreter's thread switch interval is lowered to 0.1 ms while
the loop runs (restored after) so the physics thread's Python parts cannot hold the GIL for
the default 5 ms.

Faults (the fail-safe)
    Policy: **the first fault zeroes the force and ends the session** (the loop does not
    resume after an invalid value: after a glitch the device's state is unknown, and a
    resumed force could kick the user's hand).  Every force write holds one device lock; a
    fault writes zero force under it *before* anything is torn down, and later ticks write
    nothing.  What faults a session (:data:`FAULT_KINDS`, recorded as a :class:`Fault`):

    * in the haptic tick itself, zero force in the same tick: ``read_position`` raising
      (``device_error``), a non-finite or wrongly shaped position (``invalid_position``), a
      position that moved faster than :attr:`~.devices.DeviceLimits.max_speed` since the last
      valid read (``position_jump``), a device whose ``position_age`` exceeds
      :attr:`~.devices.DeviceLimits.stale_after` (``stale_device``), the renderer or
      ``write_force`` raising (``haptic_error``, ``write_error``), no new local model for
      :attr:`LoopOptions.physics_timeout` (``physics_stall``: a hung solve or process);
    * the watchdog (the main thread, polling every min(limit/2, 2 ms), which also reads the
      physics process's state): no tick started for
      :attr:`LoopOptions.watchdog_ticks` haptic periods (``haptic_stall``, e.g. a device
      call that blocks); it writes zero force itself (waiting ≤ 2 ms for the device lock);
    * the physics side: an exception in the physics thread or process, or a physics process
      that dies (``physics_error``, ``physics_died``; the process's death is seen through its
      sentinel within milliseconds, and the main thread writes the zero force).

    :meth:`HapticLoop.run` then stops both sides, stops the device and raises
    :class:`HapticLoopError` naming the failing side (``thread``: "haptic", "physics" or
    "physics process") and the cause (for the process: the child's traceback text), with
    ``run`` the :class:`HapticRun` recorded up to the fault (its ``fault`` and
    :meth:`HapticRun.safety` go into ``stats.json``).  Ctrl-C writes zero force first too and
    keeps the recording in :attr:`HapticLoop.last_run`.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import sys
import threading
import time
import traceback
from typing import Any, Callable

import numpy as np

from .. import interrupts
from .devices import Device
from .local import Renderer
from .options import FAULT_KINDS, PHYSICS_BACKENDS, Fault, HapticLoopError, LoopOptions
from .process import PhysicsProcess, PhysicsRecipe
from .stepper import LOG_KEYS, PhysicsStepper

_ZERO3 = np.zeros(3)

__all__ = ["LoopOptions", "HapticLoop", "HapticLoopError", "HapticRun", "Fault", "FAULT_KINDS", "PhysicsStepper", "PHYSICS_BACKENDS", "cpu_plan", "wait_until"]


def raise_priority(mode: str) -> str:
    """Raise the calling thread's scheduling priority (Linux): ``"fifo"`` → SCHED_FIFO
    priority 50 or an error; ``"auto"`` → SCHED_FIFO, else nice −10, else nothing.  Returns
    the policy obtained (``"fifo"``, ``"nice"`` or ``"normal"``)."""
    if mode == "normal":
        return "normal"
    tid = threading.get_native_id()
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(50))
        return "fifo"
    except (AttributeError, PermissionError, OSError) as err:
        if mode == "fifo":
            raise PermissionError(f"priority = 'fifo': the OS refused SCHED_FIFO for the haptic thread ({err}); run with CAP_SYS_NICE / an rtprio limit, or use priority = 'auto'") from err
    try:
        os.setpriority(os.PRIO_PROCESS, tid, -10)
        return "nice"
    except (AttributeError, PermissionError, OSError):
        return "normal"


def _raise_main_priority():
    """Give the calling (monitor) thread SCHED_FIFO priority 10 (below the haptic thread's 50)
    so that, on the physics core, it is not preempted by the physics process in the few µs it
    holds the GIL; returns what to restore, or None when the OS refuses."""
    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        return old
    except (AttributeError, PermissionError, OSError):
        return None


def _restore_main_priority(old) -> None:
    try:
        os.sched_setscheduler(0, old[0], old[1])
    except (AttributeError, PermissionError, OSError):
        pass


def cpu_plan(enabled: bool = True) -> tuple[set[int] | None, set[int] | None]:
    """(haptic cores, physics cores): with ≥ 2 allowed CPUs the haptic thread gets the last
    one and the physics the rest; otherwise (or not ``enabled``, or no affinity API) (None,
    None): nothing is pinned."""
    if not enabled or not hasattr(os, "sched_getaffinity"):
        return None, None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None, None
    return {cpus[-1]}, set(cpus[:-1])


def wait_until(t_target: float, spin: float, yield_gil: bool = True) -> None:
    """Sleep until ``spin`` seconds before ``t_target`` (perf_counter clock), then spin,
    yielding the GIL with ``sleep(0)`` (``yield_gil``), or on ``perf_counter`` alone (no
    system call: the core stays warm; other threads of the process get the GIL only at the
    interpreter's switch interval)."""
    if not yield_gil:
        perf = time.perf_counter
        rem = t_target - perf()
        if rem > spin:
            time.sleep(rem - spin)
        while perf() < t_target:
            pass
        return
    while True:
        rem = t_target - time.perf_counter()
        if rem <= 0:
            return
        if rem > spin:
            time.sleep(rem - spin)
        else:
            time.sleep(0)


@dataclasses.dataclass
class HapticRun:
    """Everything a run recorded (host NumPy).  Haptic ticks: ``t`` scheduled times [s]
    since start, ``latency`` [s] (force written − scheduled), ``work`` [s] (tick compute),
    ``x`` (n,3) device positions [m], ``force`` (n,3) rendered [N], ``d`` signed distance to
    the local model [m] (< 0 penetration), ``k`` [N/m], ``age`` [s] (tick time − the time the
    snapshot's physics step sampled the tool position), ``seq`` snapshot ids; ``skipped``
    slots.  Physics steps: dict of arrays (``t_wall`` [s] since start, ``t_sim`` [s],
    ``x_tool``, ``force`` full model [N], ``force_local`` prediction of the previous snapshot
    at the same position [N], ``stiffness`` [N/m], ``iterations``, ``converged``, ``step_time``
    [s]).  ``elapsed`` [s] wall time of the haptic loop.  ``backend`` the physics backend;
    ``physics_info`` what the physics side reported (process: pid, cores, XLA_FLAGS, build
    and compile times); ``snapshot_retries`` ticks that kept the previous snapshot because the
    seqlock read collided with a write three times; ``haptic_cpus`` the haptic thread's cores.
    ``fault``: the session's fault (:meth:`Fault.as_dict`) or None; ``zeroed``: ticks whose
    force was set to zero by the fail-safe (the fault's tick, non-finite renderer outputs);
    ``interrupted``: the run was stopped by Ctrl-C / SIGTERM."""

    options: LoopOptions
    t: np.ndarray
    latency: np.ndarray
    work: np.ndarray
    x: np.ndarray
    force: np.ndarray
    d: np.ndarray
    k: np.ndarray
    age: np.ndarray
    seq: np.ndarray
    skipped: int
    physics: dict
    elapsed: float
    nan_reads: int = 0
    clamps: int = 0
    limits: Any = None
    priority: str = "normal"
    backend: str = "thread"
    physics_info: dict = dataclasses.field(default_factory=dict)
    snapshot_retries: int = 0
    haptic_cpus: list | None = None
    fault: dict | None = None
    zeroed: int = 0
    interrupted: bool = False

    def statistics(self) -> dict:
        """The run's figures (JSON-ready): achieved rates, tick latency percentiles, missed
        deadlines, largest force change between ticks, model age, local-model error."""
        T = 1.0 / self.options.haptic_rate
        n = int(self.t.size)
        lat = self.latency * 1e3
        missed = int(np.sum(self.latency > T)) + int(self.skipped)
        slots = n + int(self.skipped)
        # the fault's zero-force write bypasses the force-step limit on purpose (safety first): it
        # is reported apart (safety.fault_force_drop_N), not as the largest rendered step
        nf = n - 1 if self.fault is not None and n > 1 else n
        fstep = np.linalg.norm(np.diff(self.force[:nf], axis=0), axis=1) if nf > 1 else np.zeros(1)
        fmag = np.linalg.norm(self.force, axis=1)
        ph = self.physics
        n_ph = int(len(ph["t_wall"]))
        span = float(ph["t_wall"][-1] - ph["t_wall"][0]) if n_ph > 1 else float("nan")

        def pct(a, q):
            return float(np.percentile(a, q)) if a.size else float("nan")

        out = {
            "haptic": {
                "target_rate_hz": self.options.haptic_rate,
                "ticks": n,
                "achieved_rate_hz": n / self.elapsed if self.elapsed > 0 else float("nan"),
                "latency_ms": {"p50": pct(lat, 50), "p99": pct(lat, 99), "p99.9": pct(lat, 99.9), "max": float(lat.max()) if n else float("nan")},
                "work_ms": {"p50": pct(self.work * 1e3, 50), "p99": pct(self.work * 1e3, 99), "max": float(self.work.max() * 1e3) if n else float("nan")},
                "missed_deadlines": missed,
                "deadlines_met_fraction": 1.0 - missed / slots if slots else float("nan"),
                "skipped_slots": int(self.skipped),
                "max_force_step_N": float(fstep.max()),
                "max_force_N": float(fmag.max()) if n else 0.0,
                "nan_position_reads": int(self.nan_reads),
                "limited_ticks": int(self.clamps),
                "thread_priority": self.priority,
                "cpus": self.haptic_cpus,
                "snapshot_retries": int(self.snapshot_retries),
                "model_age_ms": {"p50": pct(self.age * 1e3, 50), "p99": pct(self.age * 1e3, 99), "max": float(self.age.max() * 1e3) if n else float("nan")},
            },
            "physics": {
                "backend": self.backend,
                "target_rate_hz": self.options.physics_rate,
                "steps": n_ph,
                "achieved_rate_hz": (n_ph - 1) / span if n_ph > 1 and span > 0 else float("nan"),
                "step_ms": {
                    "p50": pct(np.asarray(ph["step_time"]) * 1e3, 50),
                    "p99": pct(np.asarray(ph["step_time"]) * 1e3, 99),
                    "max": float(np.max(ph["step_time"]) * 1e3) if n_ph else float("nan"),
                },
                "not_converged_steps": int(np.sum(~np.asarray(ph["converged"], bool))) if n_ph else 0,
                **{k: v for k, v in self.physics_info.items() if k in ("pid", "cpus", "xla_flags", "build_s", "compile_s", "exitcode")},
            },
            "local_model": self.local_model_error(),
            "safety": self.safety(),
        }
        if self.limits is not None:
            out["device_limits"] = dataclasses.asdict(self.limits)
        return out

    def safety(self) -> dict:
        """The fail-safe's figures: ``fault`` (or None), ``invalid_reads`` (device reads that
        were non-finite, jumped or stale, and reads that raised), ``limited_ticks`` (forces
        clamped to the device limits), ``zeroed_ticks``, ``non_finite_forces_written`` (always
        0: checked on the recorded forces), ``interrupted``."""
        f = self.fault
        invalid = int(self.nan_reads) + (1 if f is not None and f["kind"] in ("device_error", "invalid_position", "position_jump", "stale_device") else 0)
        drop = float(np.linalg.norm(self.force[-2])) if f is not None and self.force.shape[0] > 1 else 0.0
        return {
            "fault": f,
            "invalid_reads": invalid,
            "limited_ticks": int(self.clamps),
            "zeroed_ticks": int(self.zeroed),
            "fault_force_drop_N": drop,
            "non_finite_forces_written": int(np.sum(~np.all(np.isfinite(self.force), axis=1))) if self.force.size else 0,
            "interrupted": bool(self.interrupted),
        }

    def local_model_error(self) -> dict:
        """RMS of F_local − F_full over the physics updates (prediction of the previous snapshot
        at the new update point), as % of the peak full-model force; in-contact steps only."""
        F = np.asarray(self.physics["force"], float).reshape(-1, 3)
        Fl = np.asarray(self.physics["force_local"], float).reshape(-1, 3)
        if F.shape[0] < 2:
            return {"rms_error_N": float("nan"), "rms_error_percent_of_peak": float("nan"), "peak_force_N": 0.0, "contact_steps": 0}
        F, Fl = F[1:], Fl[1:]
        mask = (np.linalg.norm(F, axis=1) > 1e-6) | (np.linalg.norm(Fl, axis=1) > 1e-6)
        peak = float(np.linalg.norm(F, axis=1).max())
        if not mask.any() or peak <= 0:
            return {"rms_error_N": 0.0, "rms_error_percent_of_peak": 0.0, "peak_force_N": peak, "contact_steps": 0}
        rms = float(np.sqrt(np.mean(np.sum((Fl[mask] - F[mask]) ** 2, axis=1))))
        return {"rms_error_N": rms, "rms_error_percent_of_peak": 100.0 * rms / peak, "peak_force_N": peak, "contact_steps": int(mask.sum())}


class HapticLoop:
    """The two-rate loop (module docstring): ``HapticLoop(physics, device, options).run(duration)``;
    ``physics`` is an adapter object (thread backend) or a
    :class:`~tissuejax.haptics.process.PhysicsRecipe` (either backend).

    Fail-safe (module docstring, "Faults"): the first fault is kept in ``fault``; after a
    failed or interrupted :meth:`run`, ``last_run`` holds what was recorded up to then (also
    attached to the :class:`HapticLoopError` as ``run``)."""

    def __init__(self, physics, device: Device, options: LoopOptions = LoopOptions()):
        self.physics = physics
        self.device = device
        self.options = options
        self.snapshot = None
        self.physics_pid: int | None = None  # process backend: the physics process's pid
        self.physics_shm: str | None = None  # process backend: the shared-memory block's name
        self.started = threading.Event()  # set when the haptic loop's clock has started
        self.fault: Fault | None = None
        self.last_run: HapticRun | None = None
        self._x_h: np.ndarray | None = None
        self._stop = threading.Event()
        self._dev_lock = threading.RLock()  # every force write (haptic tick, fault, watchdog) holds it
        self._beat = math.inf  # perf_counter time the haptic thread started its latest tick
        self._t0 = 0.0

    # -- faults --------------------------------------------------------------------------
    def _write_zero(self) -> tuple[float | None, str]:
        """Write zero force now (caller holds the device lock or cannot get it); returns (the
        loop-clock time of the write or None when it failed, what failed)."""
        dev = self.device
        try:
            t = time.perf_counter() - self._t0
            dev.write_force(np.zeros(3), t)
            return t, ""
        except BaseException as exc:  # noqa: BLE001 - the device may be gone; stop() is the fallback
            why = f"the zero-force write raised {type(exc).__name__}: {exc}"
            try:
                dev.stop()
                why += "; device.stop() was called instead"
            except BaseException as exc2:  # noqa: BLE001
                why += f"; device.stop() raised {type(exc2).__name__}: {exc2} as well: cut the device's power"
            return None, why

    def _declare_fault(self, kind: str, side: str, message: str, t: float | None = None, exc: BaseException | None = None, tb: str = "", tick: int = -1, wait: float = -1.0) -> Fault:
        """Record the first fault, write zero force at once and stop the loop; later calls
        return the first fault.  ``t`` [s, loop clock]: when the fault was seen (None: now,
        under the device lock, so every write after it is the fail-safe's).  ``wait`` [s]:
        longest wait for the device lock (−1: no limit); past it the zero force is written
        without the lock (the holder is stuck in a device call)."""
        got = self._dev_lock.acquire(timeout=wait) if wait >= 0 else self._dev_lock.acquire()
        try:
            if t is None:
                t = time.perf_counter() - self._t0
            if self.fault is None:
                t_zero, why = self._write_zero()
                self.fault = Fault(kind, side, float(t), message, t_zero, why, int(tick), exc, tb)
            self._stop.set()
            return self.fault
        finally:
            if got:
                self._dev_lock.release()

    def _watchdog(self, limit: float) -> None:
        """Main thread: fault when the haptic thread has not started a tick for ``limit`` s; also
        the main thread's safe point for a pending interrupt (:func:`tissuejax.interrupts.check`)."""
        interrupts.check()
        beat = self._beat
        now = time.perf_counter()
        if self.fault is None and now - beat > limit:
            T = 1.0 / self.options.haptic_rate
            self._declare_fault(
                "haptic_stall",
                "haptic",
                f"the haptic thread stalled: no tick started for {1e3 * (now - beat):.1f} ms (watchdog limit {1e3 * limit:.0f} ms = {self.options.watchdog_ticks} periods of {1e3 * T:.2f} ms)",
                wait=0.002,
            )

    def _monitor_period(self) -> tuple[float, float]:
        """(watchdog limit [s], main-thread poll period [s])."""
        limit = self.options.watchdog_ticks / self.options.haptic_rate
        return limit, min(0.5 * limit, 0.002)

    # -- physics thread (thread backend) -------------------------------------------------
    def _physics_main(self, stepper: PhysicsStepper) -> None:
        period = 1.0 / self.options.physics_rate
        start = np.asarray(stepper.adapter.tool_start, float)
        next_t = time.perf_counter()
        while not self._stop.is_set():
            x = self._x_h
            self.snapshot = stepper.step(start if x is None else x, self._t0)  # the one-reference swap
            next_t += period
            now = time.perf_counter()
            if now < next_t:
                self._stop.wait(next_t - now)
            elif now - next_t > period:  # more than one period behind: drop the debt (no bursts)
                next_t = now
            # else: a step that overran by less than a period starts the next at once and the
            # schedule catches up, so the average rate holds when the mean step fits the period

    # -- haptic thread -------------------------------------------------------------------
    def _haptic_main(self, rec: dict, n_slots: int, renderer: Renderer, latest: Callable[[], Any], publish: Callable[[np.ndarray, float], None], cpus) -> None:
        o = self.options
        T = 1.0 / o.haptic_rate
        dev = self.device
        lim = dev.limits
        t0 = self._t0
        process = o.physics_backend == "process"
        spin = o.spin if o.spin is not None else (0.6 * T if process else 3e-4)
        if cpus:
            os.sched_setaffinity(0, cpus)  # this thread only (Linux affinity is per thread)
            rec["cpus"] = sorted(cpus)
        rec["priority"] = raise_priority(o.priority)
        r_t, r_lat, r_work, r_x, r_f, r_d, r_k, r_age, r_seq = (rec[k] for k in ("t", "latency", "work", "x", "force", "d", "k", "age", "seq"))
        age_fn = getattr(dev, "position_age", None)
        v_max, stale_after, phys_timeout = float(lim.max_speed), float(lim.stale_after), float(o.physics_timeout)
        lock = self._dev_lock
        isfinite = math.isfinite
        perf = time.perf_counter
        stop = self._stop
        i = 0
        n = 0
        skipped = 0
        xp: list | None = None  # the last valid position (3 floats) and its read time
        tp = 0.0
        try:
            while i < n_slots and not stop.is_set():
                t_sched = t0 + i * T
                wait_until(t_sched, spin, not process)
                t_start = perf()
                self._beat = t_start
                bad = None  # (kind, message, exception, traceback)
                x = None
                xa = None
                try:
                    x = dev.read_position(t_start - t0)
                except Exception as exc:  # noqa: BLE001 - a device fault: zero force in this tick
                    bad = ("device_error", f"the device's read_position raised {type(exc).__name__}: {exc}", exc, traceback.format_exc())
                if bad is None:
                    xa = np.asarray(x, dtype=np.float64)
                    xl = xa.tolist() if xa.shape == (3,) else None
                    if xl is None or not (isfinite(xl[0]) and isfinite(xl[1]) and isfinite(xl[2])):
                        bad = (
                            "invalid_position",
                            f"the device returned an invalid position {np.array2string(xa.ravel()[:6], precision=4)} (shape {xa.shape}; a finite (3,) vector [m] is needed)",
                            None,
                            "",
                        )
                    elif xp is not None:
                        d0, d1, d2 = xl[0] - xp[0], xl[1] - xp[1], xl[2] - xp[2]
                        dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                        if dist > v_max * max(t_start - tp, T):
                            bad = ("position_jump", f"the device position jumped {1e3 * dist:.2f} mm in {1e3 * (t_start - tp):.2f} ms (faster than max_speed = {v_max:g} m/s)", None, "")
                    if bad is None and age_fn is not None:
                        a = age_fn(t_start - t0)
                        if not (a <= stale_after):
                            bad = ("stale_device", f"the device's position sample is {1e3 * a:.1f} ms old (stale_after = {1e3 * stale_after:.0f} ms)", None, "")
                snap = latest()
                if bad is None and t_start - snap.t_wall > phys_timeout:
                    bad = (
                        "physics_stall",
                        f"the physics published no local model for {1e3 * (t_start - snap.t_wall):.0f} ms (physics_timeout = {1e3 * phys_timeout:.0f} ms; snapshot {snap.seq})",
                        None,
                        "",
                    )
                if bad is None:
                    try:
                        f, d, k = renderer.tick(xa, snap)
                    except Exception as exc:  # noqa: BLE001
                        bad = ("haptic_error", f"the renderer raised {type(exc).__name__}: {exc}", exc, traceback.format_exc())
                if bad is None:
                    wexc = None
                    with lock:
                        if self.fault is not None:  # declared by another side: zero was written
                            break
                        try:
                            dev.write_force(f, perf() - t0)
                        except Exception as exc:  # noqa: BLE001
                            wexc = exc
                    if wexc is not None:
                        bad = ("write_error", f"the device's write_force raised {type(wexc).__name__}: {wexc}", wexc, traceback.format_exc())
                if bad is not None:
                    kind, msg, exc, tb = bad
                    self._declare_fault(kind, "haptic", msg, t_start - t0, exc, tb, n)  # zero force, in this tick
                    f, d, k = _ZERO3, math.nan, 0.0
                t_done = perf()
                if bad is None:
                    xp, tp = xl, t_start
                    publish(xa, t_start)
                    r_x[n] = xa
                else:
                    r_x[n] = xa if xa is not None and xa.shape == (3,) else np.nan
                r_t[n] = t_sched - t0
                r_lat[n] = t_done - t_sched
                r_work[n] = t_done - t_start
                r_f[n] = f
                r_d[n] = d
                r_k[n] = k
                r_age[n] = t_start - snap.t_wall
                r_seq[n] = snap.seq
                n += 1
                rec["n"] = n
                if bad is not None:
                    break
                nxt = i + 1
                behind = int((t_done - t0) / T)
                if behind > nxt:
                    skipped += behind - nxt
                    nxt = behind
                i = nxt
        finally:
            self._beat = math.inf  # the watchdog stands down: this thread is leaving
            with lock:  # the session's end (or another side's stop): zero force before anything is torn down
                if self.fault is None:
                    self._write_zero()
            rec["n"] = n
            rec["skipped"] = skipped

    # -- running -------------------------------------------------------------------------
    def _guard(self, name: str, fn, *args) -> None:
        try:
            fn(*args)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller of run()
            kind = "physics_error" if name == "physics" else "haptic_error"
            self._declare_fault(kind, name, f"the {name} thread raised {type(exc).__name__}: {exc}", None, exc, traceback.format_exc())
        finally:
            if name == "haptic":
                self._stop.set()

    def _k0(self) -> float:
        o, lim = self.options, self.device.limits
        return min(max(o.k_initial, o.k_min), lim.max_stiffness)

    def _records(self, n_slots: int) -> dict:
        return {
            "t": np.zeros(n_slots),
            "latency": np.zeros(n_slots),
            "work": np.zeros(n_slots),
            "x": np.zeros((n_slots, 3)),
            "force": np.zeros((n_slots, 3)),
            "d": np.zeros(n_slots),
            "k": np.zeros(n_slots),
            "age": np.zeros(n_slots),
            "seq": np.zeros(n_slots, np.int64),
            "n": 0,
            "skipped": 0,
        }

    def _renderer(self) -> Renderer:
        o, lim = self.options, self.device.limits
        return Renderer(o.haptic_rate, lim.max_force, lim.max_stiffness, lim.max_force_step, o.k_min)

    def _zero_and_stop_device(self) -> None:
        with self._dev_lock:
            try:
                self.device.write_force(np.zeros(3), time.perf_counter() - self._t0)
            except Exception:  # noqa: BLE001 - stop() below still runs; a fault already names the device error
                if self.fault is None:
                    raise
            finally:
                self.device.stop()

    def _raise_fault(self, run: HapticRun | None) -> None:
        f = self.fault
        if f is None:
            return
        if f.exception is not None and f.kind in ("physics_error", "haptic_error", "device_error", "write_error"):
            who = {"device_error": "haptic", "write_error": "haptic"}.get(f.kind, f.side)
            msg = f"the {who} thread failed ({type(f.exception).__name__}: {f.exception}); both threads stopped and the device force was set to zero{f.zero_words()}.\n{f.traceback}"
            raise HapticLoopError(msg, thread=f.side, run=run, fault=f) from f.exception
        if f.side == "physics process":  # ``message`` is the whole text (the child's traceback included)
            raise HapticLoopError(f.message, thread=f.side, run=run, fault=f)
        raise HapticLoopError(f"the haptic loop stopped at t = {f.t:.4f} s: {f.message}; both sides stopped and the device force was set to zero{f.zero_words()}", thread=f.side, run=run, fault=f)

    def _result(self, rec: dict, renderer: Renderer, phys: dict, **extra) -> HapticRun:
        n = rec["n"]
        elapsed = (rec["t"][n - 1] + rec["latency"][n - 1]) if n else 0.0
        return HapticRun(
            options=self.options,
            t=rec["t"][:n].copy(),
            latency=rec["latency"][:n].copy(),
            work=rec["work"][:n].copy(),
            x=rec["x"][:n].copy(),
            force=rec["force"][:n].copy(),
            d=rec["d"][:n].copy(),
            k=rec["k"][:n].copy(),
            age=rec["age"][:n].copy(),
            seq=rec["seq"][:n].copy(),
            skipped=rec["skipped"],
            physics=phys,
            elapsed=float(elapsed),
            nan_reads=renderer.nan_reads,
            clamps=renderer.clamped,
            limits=self.device.limits,
            priority=rec.get("priority", "normal"),
            haptic_cpus=rec.get("cpus"),
            fault=None if self.fault is None else self.fault.as_dict(),
            zeroed=renderer.zeroed + (1 if self.fault is not None else 0),
            **extra,
        )

    def run(self, duration: float) -> HapticRun:
        """Prepare (compile) the physics, run the loop for ``duration`` seconds of wall time,
        leave the device at zero force and return the :class:`HapticRun`.  A fault raises
        :class:`HapticLoopError` (with ``run``: the recording up to the fault); Ctrl-C (or
        SIGTERM mapped to it) zeroes the force, keeps the recording in ``last_run`` and
        re-raises."""
        if not (duration > 0 and math.isfinite(duration)):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        self._stop.clear()
        self.fault = None
        self.last_run = None
        self._beat = math.inf
        self.started.clear()
        if self.options.physics_backend == "thread":
            return self._run_thread(duration)
        return self._run_process(duration)

    def _interrupted(self) -> None:
        """Ctrl-C in the main thread: zero force first, then stop both sides."""
        with self._dev_lock:
            self._write_zero()
            self._stop.set()

    def _run_thread(self, duration: float) -> HapticRun:
        o = self.options
        adapter = self.physics.build() if isinstance(self.physics, PhysicsRecipe) else self.physics
        report = adapter.prepare()
        stepper = PhysicsStepper(adapter, o, self._k0(), report)
        renderer = self._renderer()
        n_slots = int(round(duration * o.haptic_rate))
        rec = self._records(n_slots)
        limit, poll = self._monitor_period()
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(1e-4)
        self.device.start()

        def publish(x, t):
            self._x_h = x

        threads = [
            threading.Thread(target=self._guard, args=("physics", self._physics_main, stepper), name="tissuejax-physics", daemon=True),
            threading.Thread(target=self._guard, args=("haptic", self._haptic_main, rec, n_slots, renderer, lambda: self.snapshot, publish, None), name="tissuejax-haptic", daemon=True),
        ]
        self._t0 = time.perf_counter()
        self.snapshot = dataclasses.replace(stepper.snap, t_wall=self._t0)
        interrupted = False
        try:
            self._beat = math.inf  # the watchdog arms at the first tick (the device force is zero until then)
            for th in threads:
                th.start()
            self.started.set()
            while threads[1].is_alive():
                threads[1].join(poll)
                self._watchdog(limit)
            self._stop.set()
            threads[0].join()
        except KeyboardInterrupt:
            interrupted = True
            self._interrupted()
            for th in threads:
                th.join(2.0)
        finally:
            self._stop.set()
            sys.setswitchinterval(old_switch)
            self._zero_and_stop_device()
        run = self._result(rec, renderer, stepper.arrays(), backend="thread", interrupted=interrupted)
        self.last_run = run
        if interrupted:
            raise KeyboardInterrupt
        self._raise_fault(run)
        return run

    def _run_process(self, duration: float) -> HapticRun:
        o = self.options
        if not isinstance(self.physics, PhysicsRecipe):
            raise ValueError(
                f"physics_backend = 'process' needs a PhysicsRecipe (how the physics process builds its adapter, e.g. "
                f"PhysicsRecipe.haptic_scene('liver_palpation')), got a {type(self.physics).__name__} object; pass a recipe, "
                f"or use LoopOptions(physics_backend='thread') to run this adapter in a thread"
            )
        haptic_cpus, physics_cpus = cpu_plan(o.cpu_affinity)
        renderer = self._renderer()
        n_slots = int(round(duration * o.haptic_rate))
        rec = self._records(n_slots)
        limit, poll = self._monitor_period()
        proc = PhysicsProcess(self.physics, o, self._k0(), physics_cpus)
        haptic = None
        reader = None
        done_r = done_w = None
        main_prio = None
        started = False
        frozen = False
        main_aff = None
        interrupted = False
        phys: dict = {k: np.zeros((0, 3)) if k in ("x_tool", "force", "force_local") else np.zeros(0) for k in LOG_KEYS}
        try:
            proc.start()
            self.physics_pid = proc.pid
            self.physics_shm = proc.shm_name
            snap0 = proc.wait_ready(o.startup_timeout)  # HapticLoopError if the build/compile failed
            gc.collect()
            gc.freeze()  # the long-lived heap leaves the collector: no multi-ms gen-2 pauses in a tick
            frozen = True
            self.device.start()
            started = True
            self._t0 = time.perf_counter()
            reader = proc.snapshot_reader(dataclasses.replace(snap0, t_wall=self._t0))
            done_r, done_w = os.pipe()

            def haptic_side(*args):
                try:
                    self._haptic_main(*args)
                finally:
                    os.write(done_w, b"x")

            haptic = threading.Thread(target=self._guard, args=("haptic", haptic_side, rec, n_slots, renderer, reader.latest, proc.publish_position, haptic_cpus), name="tissuejax-haptic", daemon=True)
            proc.go(self._t0)
            self._beat = math.inf  # the watchdog arms at the first tick (the device force is zero until then)
            haptic.start()
            self.started.set()
            if physics_cpus:
                main_aff = os.sched_getaffinity(0)
                os.sched_setaffinity(0, physics_cpus)  # the monitoring main thread stays off the haptic core
            main_prio = _raise_main_priority()
            while haptic.is_alive():
                # sleeps until the child reports an error or exits, the haptic thread ends, or the
                # watchdog's poll period passes: the main thread takes the GIL rarely (were it
                # preempted on the physics core while holding it, the haptic thread would wait)
                msg = proc.check(poll, [done_r])
                if msg is None and proc.exiting():  # killed: zero force now, the exit code comes later
                    self._declare_fault("physics_died", "physics process", f"the physics process (pid {proc.pid}) is exiting", wait=0.002)
                    msg = proc.check(2.0)  # its error message or its death (with the exit code)
                    if msg is not None:
                        self.fault = dataclasses.replace(self.fault, message=msg, kind=proc.trouble or "physics_died")
                    break
                if msg is not None:
                    self._declare_fault(proc.trouble or "physics_error", "physics process", msg, wait=0.002)
                    break
                self._watchdog(limit)
                if self._stop.is_set():
                    break
            haptic.join(1.0)  # a stalled device call may keep it: the recording up to now is used
            try:
                phys = proc.finish(timeout=5.0 if self.fault is not None else 30.0)
            except HapticLoopError as err:
                if self.fault is None:
                    self._declare_fault(proc.trouble or "physics_error", "physics process", str(err))
        except KeyboardInterrupt:
            interrupted = True
            self._interrupted()
        finally:
            self._stop.set()
            if haptic is not None and haptic.ident is not None:
                haptic.join(1.0)  # its last tick is written before the final zero force
            proc.close()  # stops/terminates the child, unlinks the shared memory
            if main_aff is not None:
                os.sched_setaffinity(0, main_aff)
            if main_prio is not None:
                _restore_main_priority(main_prio)
            for fd in (done_r, done_w):
                if fd is not None:
                    os.close(fd)
            if frozen:
                gc.unfreeze()
            if started:
                self._zero_and_stop_device()
        run = self._result(rec, renderer, phys, backend="process", physics_info=proc.info, snapshot_retries=0 if reader is None else reader.retries, interrupted=interrupted)
        self.last_run = run
        if interrupted:
            raise KeyboardInterrupt
        self._raise_fault(run)
        return run
