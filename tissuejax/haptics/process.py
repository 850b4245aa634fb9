r"""The physics in its own process (``LoopOptions.physics_backend = "process"``).

Why: in one process the physics thread's JAX dispatch and Python code hold the GIL, and XLA's
intra-op threads compete with the 1 kHz haptic thread for the cores; a tick then waits for
both.  Here the haptic process never touches JAX: a child process (``multiprocessing``
**spawn** context: a fresh interpreter, never a fork of a process with JAX threads) builds
the adapter itself from a picklable :class:`PhysicsRecipe`, compiles, and steps at the
physics rate, and the two processes share one small block of shared memory (:mod:`.shm`):

* the haptic thread writes the device position (position seqlock) every tick and reads the
  snapshot counter every tick (one 8-byte load); only when it changed does it copy the
  payload and rebuild the immutable snapshot object (:func:`.shm.unpack_snapshot`, ≈ 12 µs, at
  the physics rate), so a tick never blocks and never sees a half-written model;
* the child reads the latest position, steps, builds the snapshot
  (:class:`~.stepper.PhysicsStepper`, the same code as the thread backend) and publishes it.

CPU placement (:func:`~.loop.cpu_plan`): with ≥ 2 cores the child is pinned to all cores but
one (set in the child before any JAX computation, so XLA's thread pools inherit it) and the
haptic thread to the remaining one; with a single physics core the child also gets
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1`` and one
BLAS/OpenMP thread (set in the environment it is spawned with, before it imports anything).

Lifecycle and errors (:class:`PhysicsProcess`)
    start → the child sends ``("ready", info)`` after build + compile and has published the
    seq-0 snapshot → the parent starts the device, writes t₀ and sets the control state to
    *running* → … → the parent sets *stop*; the child sends ``("log", arrays, info)`` (every
    physics step: times, forces, local-model prediction, stiffness, solver statistics) and
    exits; join with a timeout, then terminate, then kill.  An exception in the child (build,
    compile or step) is sent as ``("error", stage, type, message, traceback)`` and the child
    exits; the parent's main thread waits on the child's pipe *and* its process sentinel
    (``multiprocessing.connection.wait``), so an error or a death without an exception
    (killed: exit code −9) is seen within milliseconds; the loop stops, the device gets zero
    force and :class:`~.options.HapticLoopError` (``thread = "physics process"``) names it, with
    the child's traceback text.  The shared memory is always unlinked (``finally``); the child
    also exits when its parent disappears (``os.getppid`` changes) and ignores SIGINT (the
    parent stops it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import multiprocessing as mp
import os
import signal
import time
import traceback
from multiprocessing import connection, shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from . import shm as _shm
from .options import HapticLoopError, LoopOptions
from .stepper import PhysicsStepper

__all__ = ["PhysicsRecipe", "PhysicsProcess", "SnapshotReader", "XLA_SINGLE_THREAD"]

XLA_SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
_WHO = "the physics process"


@dataclasses.dataclass(frozen=True)
class PhysicsRecipe:
    """How a process builds a physics adapter: ``factory`` = ``"package.module:callable"``
    (importable in a fresh interpreter), called with ``args``/``kwargs`` (picklable).
    :meth:`haptic_scene` is the recipe of a haptic scene file or built-in name (what
    :func:`tissuejax.haptics.config.make_physics` builds)."""

    factory: str
    args: tuple = ()
    kwargs: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.factory, str) or ":" not in self.factory:
            raise ValueError(f"PhysicsRecipe.factory must be 'package.module:callable', got {self.factory!r}")

    @classmethod
    def haptic_scene(cls, source: str | Path, overrides=(), physics_overrides=()) -> "PhysicsRecipe":
        """The physics of a haptic scene (a ``.toml`` path, made absolute, or a built-in name)
        with its ``key=value`` overrides, as :func:`~tissuejax.haptics.config.load_haptic_scene`
        takes them."""
        src = str(source)
        p = Path(src)
        if src.endswith(".toml") or p.is_file():
            src = str(p.resolve())
        return cls("tissuejax.haptics.config:physics_from_scene", (src, tuple(overrides), tuple(physics_overrides)))

    def build(self):
        """Import the factory and call it (in the calling process)."""
        mod, _, name = self.factory.partition(":")
        try:
            fn = getattr(importlib.import_module(mod), name)
        except (ImportError, AttributeError) as err:
            raise ImportError(f"PhysicsRecipe: cannot import {self.factory!r} ({err})") from err
        return fn(*self.args, **dict(self.kwargs))


class SnapshotReader:
    """Haptic-side view of the snapshot seqlock: :meth:`latest` returns the cached snapshot
    object, rebuilt only when the counter changed; a read that collides with a write
    ``tries`` times keeps the previous snapshot for this tick (counted in ``retries``)."""

    def __init__(self, lock: _shm.SeqLock, planes: int, first):
        self._lock = lock
        self._planes = planes
        self._buf = np.zeros(lock.n)
        self._ver = lock.version()
        self.snap = first
        self.retries = 0
        self.rebuilds = 0

    def latest(self):
        lock = self._lock
        if lock.version() != self._ver:
            c = lock.read(self._buf, tries=3)
            if c >= 0:
                self.snap = _shm.unpack_snapshot(self._buf, self._planes)
                self._ver = c
                self.rebuilds += 1
            else:
                self.retries += 1
        return self.snap


@contextlib.contextmanager
def _environment(values: dict[str, str]):
    """Set environment variables for a child being spawned (restored after)."""
    old = {k: os.environ.get(k) for k in values}
    try:
        os.environ.update(values)
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _x64_enabled() -> bool | None:
    try:
        import jax

        return bool(jax.config.jax_enable_x64)
    except Exception:  # noqa: BLE001 - no jax: the child decides
        return None


class PhysicsProcess:
    """Parent-side handle of the physics process (module docstring): ``start()``,
    ``wait_ready(timeout)`` → seq-0 snapshot, ``go(t0)``, ``publish_position(x, t)`` (haptic
    thread), ``snapshot_reader(first)``, ``check(timeout)`` → None or an error message,
    ``exiting()`` (the fast death test),
    ``finish()`` → the physics log, ``close()`` (always; idempotent).  ``info``: what the
    child reported (pid, cores, XLA_FLAGS, build/compile times, exit code)."""

    def __init__(self, recipe: PhysicsRecipe, options: LoopOptions, k0: float, cpus: set[int] | None):
        self.recipe = recipe
        self.options = options
        self.k0 = float(k0)
        self.cpus = set(cpus) if cpus else None
        self.planes = int(options.max_planes)
        self.info: dict[str, Any] = {}
        self._shm: shared_memory.SharedMemory | None = None
        self._ch: _shm.Channels | None = None
        self._proc = None
        self._conn = None
        self._pos = np.zeros(4)
        self._closed = False
        self.trouble: str | None = None  # the fault kind of the last message check()/finish() saw
        self._stat_fd: int | bool | None = None  # /proc/<pid>/stat, kept open (exiting())

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def shm_name(self) -> str | None:
        return None if self._shm is None else self._shm.name

    def _environment(self) -> dict[str, str]:
        env: dict[str, str] = {}
        if self.options.xla_single_thread and self.cpus is not None and len(self.cpus) == 1:
            flags = os.environ.get("XLA_FLAGS", "")
            env["XLA_FLAGS"] = (flags + " " + XLA_SINGLE_THREAD).strip()
            for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                if k not in os.environ:
                    env[k] = "1"
        return env

    def start(self) -> None:
        ctx = mp.get_context("spawn")
        self._shm = shared_memory.SharedMemory(create=True, size=_shm.block_size(self.planes))
        self._shm.buf[:] = bytes(len(self._shm.buf))
        self._ch = _shm.Channels(self._shm.buf, self.planes)
        parent_conn, child_conn = ctx.Pipe(duplex=False)
        self._conn = parent_conn
        self._proc = ctx.Process(
            target=_child_main, name="tissuejax-physics", args=(self.recipe, self._shm.name, self.planes, self.options, self.k0, child_conn, self.cpus, _x64_enabled()), daemon=True
        )
        with _environment(self._environment()):
            self._proc.start()
        child_conn.close()

    # -- messages --------------------------------------------------------------------------
    def _error_text(self, msg: tuple, during: str) -> str:
        _, stage, etype, text, tb = msg
        return f"{_WHO} failed during {stage} ({etype}: {text}); {during}.\n--- traceback of the physics process (pid {self.pid}) ---\n{tb}"

    def _died_text(self, during: str) -> str:
        self._proc.join(0.5)
        code = self._proc.exitcode
        self.info["exitcode"] = code
        how = f"exit code {code}"
        if code is not None and code < 0:
            try:
                how += f", signal {signal.Signals(-code).name}"
            except ValueError:
                pass
        return f"{_WHO} (pid {self.pid}) died without reporting an exception ({how}); {during}"

    def _wait(self, timeout: float | None, also=()) -> tuple[str, Any] | None:
        """One message, ("died", None), or None on timeout or when one of ``also`` (file
        descriptors) became readable."""
        conn, proc = self._conn, self._proc
        ready = connection.wait([conn, proc.sentinel, *also], timeout)
        if conn in ready or conn.poll():
            try:
                return conn.recv()
            except (EOFError, OSError):
                return ("died", None)
        if proc.sentinel in ready:
            return ("died", None)
        return None

    def wait_ready(self, timeout: float):
        """Block until the child has built and compiled the physics and published the seq-0
        snapshot (returned), or raise :class:`HapticLoopError`."""
        during = "the haptic loop was not started (the device was not touched)"
        t_end = time.perf_counter() + timeout
        while True:
            left = t_end - time.perf_counter()
            if left <= 0:
                raise HapticLoopError(f"{_WHO} (pid {self.pid}) did not finish building and compiling the physics within startup_timeout = {timeout:g} s; {during}", thread="physics process")
            msg = self._wait(min(left, 1.0))
            if msg is None:
                continue
            if msg[0] == "ready":
                self.info.update(msg[1])
                buf = np.zeros(self._ch.snapshot.n)
                if self._ch.snapshot.read(buf, tries=100) < 0:
                    raise HapticLoopError(f"{_WHO}: the seq-0 snapshot could not be read", thread="physics process")
                return _shm.unpack_snapshot(buf, self.planes)
            if msg[0] == "error":
                raise HapticLoopError(self._error_text(msg, during), thread="physics process")
            if msg[0] == "died":
                raise HapticLoopError(self._died_text(during), thread="physics process")
            raise HapticLoopError(f"{_WHO} sent an unexpected message {msg[0]!r} while starting", thread="physics process")

    def exiting(self) -> bool:
        """True once the child is exiting or gone (Linux: the PF_EXITING flag or a Z/X state
        in ``/proc/<pid>/stat``, set within microseconds of a SIGKILL, while the pipe and the
        process sentinel report the death only after the kernel has torn the address space
        down, ~10–25 ms for a JAX process).  Elsewhere (no /proc): False, the sentinel decides."""
        fd = self._stat_fd
        if fd is None:
            if self._stat_fd is False or self.pid is None:
                return False
            try:
                fd = self._stat_fd = os.open(f"/proc/{self.pid}/stat", os.O_RDONLY)
            except OSError:
                self._stat_fd = False
                return False
        try:
            raw = os.pread(fd, 1024, 0)
        except OSError:  # the process is gone
            return True
        if not raw:
            return True
        fields = raw[raw.rfind(b")") + 2 :].split()  # state ppid pgrp session tty tpgid flags ...
        return len(fields) > 6 and (fields[0] in (b"Z", b"X", b"x") or int(fields[6]) & 0x4 != 0)  # PF_EXITING

    def snapshot_reader(self, first) -> SnapshotReader:
        return SnapshotReader(self._ch.snapshot, self.planes, first)

    def go(self, t0: float) -> None:
        self._ch.times[0] = t0
        self._ch.control[0] = _shm.RUNNING

    def publish_position(self, x: np.ndarray, t: float) -> None:
        """Haptic thread: the latest device position x (3,) [m] read at perf_counter time t."""
        pos = self._pos
        pos[:3] = x
        pos[3] = t
        self._ch.position.write(pos)

    def check(self, timeout: float | None, also=()) -> str | None:
        """Main thread while the loop runs: wait up to ``timeout`` s for trouble (or for one of
        the file descriptors ``also`` to become readable); returns the error message when the
        child failed or died, else None."""
        msg = self._wait(timeout, also)
        if msg is None:
            return None
        during = "the haptic loop stopped and the device force was set to zero"
        if msg[0] == "error":
            self.trouble = "physics_error"
            return self._error_text(msg, during)
        if msg[0] == "died":
            self.trouble = "physics_died"
            return self._died_text(during)
        self.trouble = "physics_error"
        return f"{_WHO} sent an unexpected message {msg[0]!r} while running; {during}"

    def finish(self, timeout: float = 30.0) -> dict:
        """Ask the child to stop and return its physics log (arrays); HapticLoopError if it
        failed or died instead."""
        self._ch.control[0] = _shm.STOP
        during = "the haptic loop had stopped and the device force was set to zero"
        t_end = time.perf_counter() + timeout
        while True:
            left = t_end - time.perf_counter()
            if left <= 0:
                raise HapticLoopError(f"{_WHO} (pid {self.pid}) did not send its log within {timeout:g} s of the stop request", thread="physics process")
            msg = self._wait(left)
            if msg is None:
                continue
            if msg[0] == "log":
                self.info.update(msg[2])
                return msg[1]
            if msg[0] == "error":
                self.trouble = "physics_error"
                raise HapticLoopError(self._error_text(msg, during), thread="physics process")
            if msg[0] == "died":
                self.trouble = "physics_died"
                raise HapticLoopError(self._died_text(during), thread="physics process")

    def close(self) -> None:
        """Stop the child (stop flag, join 5 s, terminate, kill) and unlink the shared memory."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc is not None and self._proc.pid is not None:
                if self._ch is not None:
                    self._ch.control[0] = _shm.STOP
                t_end = time.perf_counter() + 5.0
                while self._proc.is_alive() and time.perf_counter() < t_end:
                    try:  # drain what it still sends (a log nobody will read) so it can exit
                        if self._conn is not None and self._conn.poll(0.02):
                            self._conn.recv()
                    except (EOFError, OSError):
                        self._proc.join(0.02)
                if self._proc.is_alive():
                    self._proc.terminate()
                    self._proc.join(2.0)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join(2.0)
                self.info.setdefault("exitcode", self._proc.exitcode)
        finally:
            if isinstance(self._stat_fd, int) and not isinstance(self._stat_fd, bool):
                os.close(self._stat_fd)
            self._stat_fd = False
            if self._conn is not None:
                self._conn.close()
            if self._ch is not None:
                self._ch.release()
                self._ch = None
            if self._shm is not None:
                try:
                    self._shm.close()
                finally:
                    self._shm.unlink()
                self._shm = None


# ------------------------------------------------------------------------------------------
# the child
def _child_main(recipe: PhysicsRecipe, shm_name: str, planes: int, options: LoopOptions, k0: float, conn, cpus, x64) -> None:
    """Entry point of the physics process (module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stage = "start-up"
    mem = ch = None
    ppid = os.getppid()
    try:
        if cpus:
            os.sched_setaffinity(0, cpus)  # before any JAX computation: XLA's threads inherit it
        if x64 is not None:
            import jax

            jax.config.update("jax_enable_x64", bool(x64))
        mem = shared_memory.SharedMemory(name=shm_name)
        ch = _shm.Channels(mem.buf, planes)
        ch.control[1] = os.getpid()
        stage = "build"
        t = time.perf_counter()
        adapter = recipe.build()
        build_s = time.perf_counter() - t
        stage = "prepare (compile)"
        t = time.perf_counter()
        report = adapter.prepare()
        compile_s = time.perf_counter() - t
        stage = "the first snapshot"
        stepper = PhysicsStepper(adapter, options, k0, report)
        buf = np.zeros(_shm.snapshot_words(planes))
        _shm.pack_snapshot(stepper.snap, buf, planes)
        ch.snapshot.write(buf)
        info = {
            "pid": os.getpid(),
            "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "build_s": build_s,
            "compile_s": compile_s,
        }
        conn.send(("ready", info))
        stage = "waiting for the start"
        while int(ch.control[0]) == _shm.STARTING:
            if os.getppid() != ppid:
                return
            time.sleep(0.001)
        stage = "step"
        t0 = float(ch.times[0])
        period = 1.0 / options.physics_rate
        x = np.asarray(adapter.tool_start, float)
        xbuf = np.zeros(4)
        next_t = time.perf_counter()
        ctrl = ch.control
        while int(ctrl[0]) == _shm.RUNNING:
            if ch.position.read(xbuf, tries=8) > 0:
                x = xbuf[:3].copy()
            snap = stepper.step(x, t0)
            _shm.pack_snapshot(snap, buf, planes)
            ch.snapshot.write(buf)
            ctrl[2] = stepper.steps
            next_t += period
            while True:
                rem = next_t - time.perf_counter()
                if rem <= 0 or int(ctrl[0]) != _shm.RUNNING:
                    break
                time.sleep(min(rem, 0.002))
            if rem < -period:  # more than one period behind: drop the debt (no bursts)
                next_t = time.perf_counter()
            # a step that overran by less than a period: the schedule catches up (average rate holds)
            if os.getppid() != ppid:
                return  # orphaned: nobody to report to
        stage = "sending the log"
        conn.send(("log", stepper.arrays(), {"steps": stepper.steps}))
    except BaseException as exc:  # noqa: BLE001 - everything is reported to the parent
        try:
            conn.send(("error", stage, type(exc).__name__, str(exc), traceback.format_exc()))
        except Exception:  # noqa: BLE001 - the parent is gone
            pass
        raise SystemExit(1) from None
    finally:
        if ch is not None:
            ch.release()
        if mem is not None:
            mem.close()
        conn.close()
