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
the default 5 ms.  An exception in either side (the haptic thread, the physics thread or the
physics process, including a failed build or compile, or a physics process that dies without
one) stops both; :meth:`HapticLoop.run` then writes a zero force, stops the device and raises
:class:`HapticLoopError` naming the failing side (``thread``: "haptic", "physics" or
"physics process") and the cause (for the process: the child's traceback text).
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

from .devices import Device
from .local import MODEL_KINDS, Renderer, build_snapshot, model_force
from .physics import PhysicsAdapter

__all__ = ["LoopOptions", "HapticLoop", "HapticLoopError", "HapticRun", "PhysicsStepper", "PHYSICS_BACKENDS", "cpu_plan", "wait_until"]

PHYSICS_BACKENDS = ("process", "thread")
LOG_KEYS = ("t_wall", "t_sim", "x_tool", "force", "force_local", "stiffness", "iterations", "converged", "step_time")


class HapticLoopError(RuntimeError):
    """A side of the haptic loop failed; ``thread`` names it ("haptic", "physics" or "physics
    process"), ``__cause__`` is the error when it happened in this process (for the physics
    process the message carries the child's traceback text)."""

    def __init__(self, message: str, thread: str = ""):
        super().__init__(message)
        self.thread = thread


@dataclasses.dataclass(frozen=True)
class LoopOptions:
    """haptic_rate [Hz] (1000), physics_rate [Hz] (20–150), model (one of
    :data:`~tissuejax.haptics.local.MODEL_KINDS`), k_initial [N/m] (local stiffness before
    the first contact), k_min [N/m] (floor of the local stiffness), stiffness_every (compute
    the effective stiffness every n-th physics step; 1 = every step), spin [s] (busy-wait
    window of the scheduler before each tick; None: 0.3 ms with the thread backend, where the
    spin yields the GIL to the physics thread, 0.6 of the period with the process backend,
    where it spins without system calls: on a virtual machine a core that idles or enters
    the kernel comes back with cold caches and the tick's work doubles), sphere_radius [m] (initial radius of a sphere model; None: the
    adapter's estimate), priority of the haptic thread: ``"auto"`` (real-time SCHED_FIFO if
    the OS permits, else a raised nice value, else unchanged), ``"fifo"`` (required),
    ``"normal"`` (unchanged).

    physics_backend: ``"process"`` (physics in a child process, shared-memory snapshots; the
    physics must be given as a :class:`~tissuejax.haptics.process.PhysicsRecipe`) or
    ``"thread"`` (physics thread in this process; an adapter object or a recipe).
    cpu_affinity (process backend, ≥ 2 CPUs): pin the haptic thread to one core (the last
    allowed) and the physics process (and this process's main thread) to the others.
    xla_single_thread (process backend): when the physics process has one core, start it with
    ``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` (and
    one BLAS/OpenMP thread).  startup_timeout [s]: longest build + compile of the physics
    process.  max_planes: capacity of the shared snapshot for the topological model."""

    haptic_rate: float = 1000.0
    physics_rate: float = 60.0
    model: str = "plane"
    k_initial: float = 300.0
    k_min: float = 20.0
    stiffness_every: int = 1
    spin: float | None = None
    sphere_radius: float | None = None
    priority: str = "auto"
    physics_backend: str = "process"
    cpu_affinity: bool = True
    xla_single_thread: bool = True
    startup_timeout: float = 600.0
    max_planes: int = 64

    def __post_init__(self):
        if not (100.0 <= self.haptic_rate <= 10000.0):
            raise ValueError(f"haptic_rate must be in [100, 10000] Hz, got {self.haptic_rate}")
        if not (1.0 <= self.physics_rate <= 1000.0):
            raise ValueError(f"physics_rate must be in [1, 1000] Hz (the seed's range is 20-150 Hz), got {self.physics_rate}")
        if self.model not in MODEL_KINDS:
            raise ValueError(f"model must be one of {MODEL_KINDS}, got {self.model!r}")
        if not (self.k_initial > 0 and self.k_min >= 0):
            raise ValueError(f"need k_initial > 0 and k_min >= 0 (N/m), got {self.k_initial}, {self.k_min}")
        if self.stiffness_every < 1:
            raise ValueError(f"stiffness_every must be >= 1, got {self.stiffness_every}")
        if self.priority not in ("auto", "fifo", "normal"):
            raise ValueError(f"priority must be 'auto', 'fifo' or 'normal', got {self.priority!r}")
        if self.spin is not None and not (0.0 <= self.spin < 1.0 / self.haptic_rate + 1e-12):
            raise ValueError(f"spin must be in [0, 1/haptic_rate] s, got {self.spin}")
        if self.physics_backend not in PHYSICS_BACKENDS:
            raise ValueError(f"physics_backend must be one of {PHYSICS_BACKENDS}, got {self.physics_backend!r}")
        if not (self.startup_timeout > 0):
            raise ValueError(f"startup_timeout must be > 0 s, got {self.startup_timeout}")
        if not (1 <= self.max_planes <= 4096):
            raise ValueError(f"max_planes must be in [1, 4096], got {self.max_planes}")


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
    seqlock read collided with a write three times; ``haptic_cpus`` the haptic thread's cores."""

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

    def statistics(self) -> dict:
        """The run's figures (JSON-ready): achieved rates, tick latency percentiles, missed
        deadlines, largest force change between ticks, model age, local-model error."""
        T = 1.0 / self.options.haptic_rate
        n = int(self.t.size)
        lat = self.latency * 1e3
        missed = int(np.sum(self.latency > T)) + int(self.skipped)
        slots = n + int(self.skipped)
        fstep = np.linalg.norm(np.diff(self.force, axis=0), axis=1) if n > 1 else np.zeros(1)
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
                "step_ms": {"p50": pct(np.asarray(ph["step_time"]) * 1e3, 50), "p99": pct(np.asarray(ph["step_time"]) * 1e3, 99), "max": float(np.max(ph["step_time"]) * 1e3) if n_ph else float("nan")},
                "not_converged_steps": int(np.sum(~np.asarray(ph["converged"], bool))) if n_ph else 0,
                **{k: v for k, v in self.physics_info.items() if k in ("pid", "cpus", "xla_flags", "build_s", "compile_s", "exitcode")},
            },
            "local_model": self.local_model_error(),
        }
        if self.limits is not None:
            out["device_limits"] = dataclasses.asdict(self.limits)
        return out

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


class PhysicsStepper:
    """The physics side of the loop, shared by both backends (module docstring): built from
    an adapter whose ``prepare()`` report is ``report``; ``snap`` is the latest snapshot
    (seq 0: the prepare report, local stiffness k0 [N/m]); :meth:`step` advances the adapter
    with the tool at x (3,) [m] and returns the new snapshot; ``log`` the per-step lists
    (:data:`LOG_KEYS`; ``t_wall`` relative to the loop start t0)."""

    def __init__(self, adapter: PhysicsAdapter, options: LoopOptions, k0: float, report):
        self.adapter = adapter
        self.options = options
        self.k_last = float(k0)
        self.normal = np.asarray(report.normal, float)
        self.rate_est = options.physics_rate
        self.steps = 0
        self._t_prev: float | None = None
        self.log: dict[str, list] = {k: [] for k in LOG_KEYS}
        self.snap = self._build(report, 0, time.perf_counter(), options.physics_rate, self.k_last, None)

    def _build(self, report, seq: int, t_sample: float, rate: float, k: float, prev):
        o = self.options
        radius = o.sphere_radius if o.sphere_radius is not None else self.adapter.sphere_radius
        return build_snapshot(o.model, report, seq=seq, t_wall=t_sample, rate=rate, k=k, prev=prev, topology=self.adapter.topology, sphere_radius=radius)

    def _choose_k(self, report) -> float:
        k = report.stiffness
        if report.in_contact and k is not None and math.isfinite(k) and k > self.options.k_min:
            return float(k)
        return self.k_last

    def step(self, x: np.ndarray, t0: float):
        o = self.options
        log = self.log
        snap = self.snap
        t_sample = time.perf_counter()
        want = self.steps % o.stiffness_every == 0
        rep = self.adapter.step(x, self.normal, want)
        t_done = time.perf_counter()
        f_local, _, _ = model_force(snap, x, snap.k)
        if rep.in_contact:
            self.normal = rep.force / np.linalg.norm(rep.force)
        self.k_last = self._choose_k(rep)
        if self._t_prev is not None:
            self.rate_est = 0.8 * self.rate_est + 0.2 / max(t_done - self._t_prev, 1e-6)
        self._t_prev = t_done
        snap = self._build(rep, snap.seq + 1, t_sample, min(self.rate_est, o.physics_rate), self.k_last, snap)
        self.snap = snap
        log["t_wall"].append(t_done - t0)
        log["t_sim"].append(rep.t)
        log["x_tool"].append(np.asarray(rep.x_tool, float))
        log["force"].append(np.asarray(rep.force, float))
        log["force_local"].append(np.asarray(f_local, float))
        log["stiffness"].append(float("nan") if rep.stiffness is None else rep.stiffness)
        log["iterations"].append(rep.iterations)
        log["converged"].append(rep.converged)
        log["step_time"].append(t_done - t_sample)
        self.steps += 1
        return snap

    def arrays(self) -> dict:
        """The log as NumPy arrays (``x_tool``, ``force``, ``force_local`` as (n,3))."""
        out = {}
        for k, v in self.log.items():
            a = np.asarray(v)
            if k in ("x_tool", "force", "force_local"):
                a = a.reshape(-1, 3)
            out[k] = a
        return out


class HapticLoop:
    """The two-rate loop (module docstring): ``HapticLoop(physics, device, options).run(duration)``;
    ``physics`` is an adapter object (thread backend) or a
    :class:`~tissuejax.haptics.process.PhysicsRecipe` (either backend)."""

    def __init__(self, physics, device: Device, options: LoopOptions = LoopOptions()):
        self.physics = physics
        self.device = device
        self.options = options
        self.snapshot = None
        self.physics_pid: int | None = None  # process backend: the physics process's pid
        self.physics_shm: str | None = None  # process backend: the shared-memory block's name
        self.started = threading.Event()  # set when the haptic loop's clock has started
        self._x_h: np.ndarray | None = None
        self._stop = threading.Event()
        self._errors: list[tuple[str, BaseException | None, str]] = []
        self._t0 = 0.0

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
        t0 = self._t0
        process = o.physics_backend == "process"
        spin = o.spin if o.spin is not None else (0.6 * T if process else 3e-4)
        if cpus:
            os.sched_setaffinity(0, cpus)  # this thread only (Linux affinity is per thread)
            rec["cpus"] = sorted(cpus)
        rec["priority"] = raise_priority(o.priority)
        r_t, r_lat, r_work, r_x, r_f, r_d, r_k, r_age, r_seq = (rec[k] for k in ("t", "latency", "work", "x", "force", "d", "k", "age", "seq"))
        perf = time.perf_counter
        stop = self._stop
        i = 0
        n = 0
        skipped = 0
        while i < n_slots and not stop.is_set():
            t_sched = t0 + i * T
            wait_until(t_sched, spin, not process)
            t_start = perf()
            x = dev.read_position(t_start - t0)
            snap = latest()
            f, d, k = renderer.tick(x, snap)
            dev.write_force(f, perf() - t0)
            t_done = perf()
            xl = renderer.x_last
            if xl is not None:
                publish(xl, t_start)
                r_x[n] = xl
            else:
                r_x[n] = np.nan
            r_t[n] = t_sched - t0
            r_lat[n] = t_done - t_sched
            r_work[n] = t_done - t_start
            r_f[n] = f
            r_d[n] = d
            r_k[n] = k
            r_age[n] = t_start - snap.t_wall
            r_seq[n] = snap.seq
            n += 1
            nxt = i + 1
            behind = int((t_done - t0) / T)
            if behind > nxt:
                skipped += behind - nxt
                nxt = behind
            i = nxt
        rec["n"] = n
        rec["skipped"] = skipped

    # -- running -------------------------------------------------------------------------
    def _guard(self, name: str, fn, *args) -> None:
        try:
            fn(*args)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller of run()
            self._errors.append((name, exc, traceback.format_exc()))
        finally:
            if self._errors or name == "haptic":
                self._stop.set()

    def _k0(self) -> float:
        o, lim = self.options, self.device.limits
        return min(max(o.k_initial, o.k_min), lim.max_stiffness)

    def _records(self, n_slots: int) -> dict:
        return {"t": np.zeros(n_slots), "latency": np.zeros(n_slots), "work": np.zeros(n_slots), "x": np.zeros((n_slots, 3)),
                "force": np.zeros((n_slots, 3)), "d": np.zeros(n_slots), "k": np.zeros(n_slots), "age": np.zeros(n_slots), "seq": np.zeros(n_slots, np.int64), "n": 0, "skipped": 0}

    def _renderer(self) -> Renderer:
        o, lim = self.options, self.device.limits
        return Renderer(o.haptic_rate, lim.max_force, lim.max_stiffness, lim.max_force_step, o.k_min)

    def _zero_and_stop_device(self) -> None:
        try:
            self.device.write_force(np.zeros(3), time.perf_counter() - self._t0)
        finally:
            self.device.stop()

    def _raise_errors(self) -> None:
        if not self._errors:
            return
        name, exc, text = self._errors[0]
        if exc is None:  # the physics process: ``text`` is the whole message
            raise HapticLoopError(text, thread=name)
        raise HapticLoopError(f"the {name} thread failed ({type(exc).__name__}: {exc}); both threads stopped and the device force was set to zero.\n{text}", thread=name) from exc

    def _result(self, rec: dict, renderer: Renderer, phys: dict, **extra) -> HapticRun:
        n = rec["n"]
        elapsed = (rec["t"][n - 1] + rec["latency"][n - 1]) if n else 0.0
        return HapticRun(
            options=self.options, t=rec["t"][:n], latency=rec["latency"][:n], work=rec["work"][:n], x=rec["x"][:n], force=rec["force"][:n], d=rec["d"][:n],
            k=rec["k"][:n], age=rec["age"][:n], seq=rec["seq"][:n], skipped=rec["skipped"], physics=phys, elapsed=float(elapsed),
            nan_reads=renderer.nan_reads, clamps=renderer.clamped, limits=self.device.limits, priority=rec.get("priority", "normal"),
            haptic_cpus=rec.get("cpus"), **extra,
        )

    def run(self, duration: float) -> HapticRun:
        """Prepare (compile) the physics, run the loop for ``duration`` seconds of wall time,
        leave the device at zero force and return the :class:`HapticRun`."""
        if not (duration > 0 and math.isfinite(duration)):
            raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")
        self._stop.clear()
        self._errors.clear()
        self.started.clear()
        if self.options.physics_backend == "thread":
            return self._run_thread(duration)
        return self._run_process(duration)

    def _run_thread(self, duration: float) -> HapticRun:
        from .process import PhysicsRecipe

        o = self.options
        adapter = self.physics.build() if isinstance(self.physics, PhysicsRecipe) else self.physics
        report = adapter.prepare()
        stepper = PhysicsStepper(adapter, o, self._k0(), report)
        renderer = self._renderer()
        n_slots = int(round(duration * o.haptic_rate))
        rec = self._records(n_slots)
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
        try:
            for th in threads:
                th.start()
            self.started.set()
            while threads[1].is_alive():
                threads[1].join(0.05)
            self._stop.set()
            threads[0].join()
        except KeyboardInterrupt:
            self._stop.set()
            for th in threads:
                th.join()
            raise
        finally:
            self._stop.set()
            sys.setswitchinterval(old_switch)
            self._zero_and_stop_device()
        self._raise_errors()
        return self._result(rec, renderer, stepper.arrays(), backend="thread")

    def _run_process(self, duration: float) -> HapticRun:
        from .process import PhysicsProcess, PhysicsRecipe

        o = self.options
        if not isinstance(self.physics, PhysicsRecipe):
            raise ValueError(f"physics_backend = 'process' needs a PhysicsRecipe (how the physics process builds its adapter, e.g. "
                             f"PhysicsRecipe.haptic_scene('liver_palpation')), got a {type(self.physics).__name__} object; pass a recipe, "
                             f"or use LoopOptions(physics_backend='thread') to run this adapter in a thread")
        haptic_cpus, physics_cpus = cpu_plan(o.cpu_affinity)
        renderer = self._renderer()
        n_slots = int(round(duration * o.haptic_rate))
        rec = self._records(n_slots)
        proc = PhysicsProcess(self.physics, o, self._k0(), physics_cpus)
        haptic = None
        done_r = done_w = None
        main_prio = None
        started = False
        frozen = False
        main_aff = None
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

            haptic = threading.Thread(target=self._guard, args=("haptic", haptic_side, rec, n_slots, renderer, reader.latest, proc.publish_position, haptic_cpus),
                                      name="tissuejax-haptic", daemon=True)
            proc.go(self._t0)
            haptic.start()
            self.started.set()
            if physics_cpus:
                main_aff = os.sched_getaffinity(0)
                os.sched_setaffinity(0, physics_cpus)  # the monitoring main thread stays off the haptic core
            main_prio = _raise_main_priority()
            while haptic.is_alive():
                # sleeps until the child reports an error or exits, or the haptic thread ends: the
                # main thread takes the GIL almost never (were it preempted on the physics core
                # while holding it, the haptic thread would wait for it)
                msg = proc.check(1.0, [done_r])
                if msg is not None:
                    self._errors.append(("physics process", None, msg))
                    self._stop.set()
                    break
            haptic.join()
            try:
                phys = proc.finish()
            except HapticLoopError as err:
                if not self._errors:
                    self._errors.append(("physics process", None, str(err)))
        except KeyboardInterrupt:
            self._stop.set()
            raise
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
        self._raise_errors()
        return self._result(rec, renderer, phys, backend="process", physics_info=proc.info, snapshot_retries=reader.retries)
