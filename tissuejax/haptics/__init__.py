"""Force feedback: a 1 kHz haptic loop over a cached local model fed by the physics at
20–150 Hz (seed §IV-B, SPEC §7), devices, and the echographic exam (SPEC §10).

* :mod:`.local` — local models (plane, sphere, topological god-object proxy), stiffness ramp,
  the haptic-side :class:`~.local.Renderer` (plain NumPy: no JAX in the 1 kHz path);
* :mod:`.physics` — physics adapters (scenes with FEM / mass-spring bodies, LEM bodies) and
  the effective contact stiffness by ``jax.jvp`` through the solve;
* :mod:`.loop` — the haptic thread, the physics stepper (thread backend), scheduler, statistics;
* :mod:`.process` — the physics in its own process (default backend): picklable recipes,
  the spawned child, error propagation;
* :mod:`.shm` — the shared-memory layout and the seqlock the two processes exchange
  snapshots and device positions through;
* :mod:`.devices` — the device protocol, simulated / recorded devices, hardware adapters;
* :mod:`.config` — haptic scene files (``tissuejax/scenes/haptic/*.toml``) and ``tissuejax haptic``;
* :mod:`.echo` — echographic images interpolated by probe pressure.

Nothing here is imported by ``import tissuejax``: a batch run starts no haptic machinery.
"""

from . import devices, local, loop, physics, process, shm  # noqa: F401

__all__ = ["devices", "local", "loop", "physics", "process", "shm"]
