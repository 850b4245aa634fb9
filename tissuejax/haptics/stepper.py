r"""The physics side of the haptic loop, shared by both backends (the thread of
:mod:`.loop` and the process of :mod:`.process`): :class:`PhysicsStepper` advances the
adapter with the latest tool position and builds the next local-model snapshot.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from .local import build_snapshot, model_force
from .options import LoopOptions

if TYPE_CHECKING:  # the adapter module imports JAX; the haptic process never needs it
    from .physics import PhysicsAdapter

__all__ = ["PhysicsStepper", "LOG_KEYS"]

LOG_KEYS = ("t_wall", "t_sim", "x_tool", "force", "force_local", "stiffness", "iterations", "converged", "step_time")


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
