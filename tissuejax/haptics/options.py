r"""The haptic loop's settings, its error and its fault record (shared by both physics
backends: :mod:`.loop` runs the loop, :mod:`.process` the physics process; neither imports
the other's internals through this module).
"""

from __future__ import annotations

import dataclasses

from ..errors import HapticLoopError
from .local import MODEL_KINDS

__all__ = ["LoopOptions", "HapticLoopError", "Fault", "FAULT_KINDS", "PHYSICS_BACKENDS"]

PHYSICS_BACKENDS = ("process", "thread")


#: what can fault a session (:class:`Fault`)
FAULT_KINDS = ("device_error", "invalid_position", "position_jump", "stale_device", "write_error", "haptic_error", "haptic_stall", "physics_error", "physics_died", "physics_stall")


@dataclasses.dataclass(frozen=True)
class Fault:
    """The first fault of a session (module docstring, "Faults"): ``kind`` (one of
    :data:`FAULT_KINDS`), ``side`` ("haptic", "physics" or "physics process"), ``t`` [s] the
    loop-clock time it was detected, ``message``, ``zero_t`` [s] the loop-clock time of the
    zero-force write it triggered (None when that write failed; ``zero_error`` says why),
    ``tick`` the haptic tick index (−1 when detected outside a tick), ``exception`` and
    ``traceback`` when an exception caused it."""

    kind: str
    side: str
    t: float
    message: str
    zero_t: float | None
    zero_error: str = ""
    tick: int = -1
    exception: BaseException | None = dataclasses.field(default=None, compare=False)
    traceback: str = dataclasses.field(default="", compare=False)

    def zero_words(self) -> str:
        if self.zero_t is None:
            return f" — but the zero-force write failed ({self.zero_error})"
        return f" at t = {self.zero_t:.4f} s ({1e3 * max(self.zero_t - self.t, 0.0):.2f} ms after the fault)"

    def as_dict(self) -> dict:
        """JSON-ready (``stats.json``'s ``fault``)."""
        return {
            "kind": self.kind,
            "side": self.side,
            "t_s": self.t,
            "message": self.message.splitlines()[0] if self.message else "",
            "zero_force_t_s": self.zero_t,
            "zero_force_error": self.zero_error or None,
            "tick": self.tick,
            "exception": None if self.exception is None else f"{type(self.exception).__name__}: {self.exception}",
        }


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
    process.  max_planes: capacity of the shared snapshot for the topological model.

    Fail-safe (module docstring, "Faults"): watchdog_ticks — the main thread faults the
    session (zero force) when the haptic thread has started no tick for this many haptic
    periods; physics_timeout [s] — the haptic thread faults it when the physics has published
    no local model for this long (a hung solve or physics process)."""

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
    watchdog_ticks: int = 10
    physics_timeout: float = 0.5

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
        if isinstance(self.watchdog_ticks, bool) or not isinstance(self.watchdog_ticks, int) or not (2 <= self.watchdog_ticks <= 10000):
            raise ValueError(f"watchdog_ticks must be an integer in [2, 10000] (haptic periods), got {self.watchdog_ticks!r}")
        if not (isinstance(self.physics_timeout, (int, float)) and 0.0 < self.physics_timeout <= 60.0):
            raise ValueError(f"physics_timeout must be in (0, 60] s, got {self.physics_timeout!r}")
