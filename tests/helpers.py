"""Test-only code shared by several test modules (never imported by the package).

* :class:`HalfSpace` / :func:`half_space`: a cheap NumPy stand-in for the full physics of the
  haptic loop (a linear elastic half-space), usable in the thread backend directly and in the
  process backend through ``PhysicsRecipe("helpers:half_space", ...)`` (this directory is on
  ``sys.path`` under pytest, and spawned children inherit it).
* :class:`FaultyDevice`: a simulated device that injects one fault from a given time on
  (raises, returns NaN, jumps, stalls, goes stale) and timestamps every force write, so a test
  can measure when the zero force came.
* :func:`xdmf_layout`: the grid layout of an XDMF time series (which grids the Domain holds,
  which frame carries the mesh inline, where the others point), to compare the files of two
  writers (FEM and LEM runs).
"""

from __future__ import annotations

import threading
import time
from xml.etree import ElementTree as ET

import numpy as np

from tissuejax.haptics import devices
from tissuejax.haptics.local import ContactReport


class HalfSpace:
    """Full-model stand-in: a linear elastic half-space z < 0 with contact stiffness k [N/m]
    (F = k·depth along +z), stepping in NumPy with ``work`` seconds of busy CPU per step
    (holding the GIL, as Python code would); ``fail_at`` raises on that step; ``hang_at``
    sleeps ``hang`` seconds in that step (a hung solve)."""

    topology = None
    sphere_radius = 0.1

    def __init__(self, k=400.0, fail_at=None, work=0.002, rate=60.0, hang_at=None, hang=5.0):
        self.k, self.fail_at, self.work, self.rate = k, fail_at, work, rate
        self.hang_at, self.hang = hang_at, hang
        self.tool_start = np.array([0.0, 0.0, 0.01])
        self.steps = 0

    def prepare(self):
        return ContactReport(0.0, self.tool_start, np.zeros(3), None, 0.01, np.array([0.0, 0.0, 1.0]))

    def step(self, x, normal, want=True):
        self.steps += 1
        if self.fail_at is not None and self.steps >= self.fail_at:
            raise RuntimeError(f"solver exploded at step {self.steps} (test)")
        if self.hang_at is not None and self.steps == self.hang_at:
            time.sleep(self.hang)
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < self.work:
            pass
        depth = max(-x[2], 0.0)
        return ContactReport(self.steps / self.rate, np.array(x), np.array([0.0, 0.0, self.k * depth]), self.k, float(x[2]), np.array([0.0, 0.0, 1.0]))


def half_space(broken_build=False, **kw):
    """Recipe factory (imported by the physics process)."""
    if broken_build:
        raise ValueError("mesh file missing (test build failure)")
    return HalfSpace(**kw)


#: a probe path into the half-space and back (0.6 s, repeated): ~8 N peak at k = 400 N/m
SCRIPT = devices.Script.from_segments([0.0, 0.0, 0.01], [(0.3, [0, 0, -0.02]), (0.3, [0, 0, 0.02])], repeat=True)

FAULT_MODES = ("raise", "nan", "jump", "stall", "stale")


class FaultyDevice(devices.SimulatedDevice):
    """A :class:`~tissuejax.haptics.devices.SimulatedDevice` that goes wrong from loop time
    ``t_fault`` [s] on: ``"raise"`` (read_position raises OSError, a lost USB link), ``"nan"``
    (NaN positions), ``"jump"`` (the position jumps by ``jump`` [m] along −z), ``"stall"``
    (the first read after t_fault blocks ``stall`` [s], releasing the GIL like a blocking
    driver call, then reads go on normally), ``"stale"`` (``position_age`` reports a sample
    older than the limits allow).  ``writes``: every force write as (t [s], F (3,) [N]) in
    call order (thread-safe); ``t_first_fault``: the loop time of the first faulty read."""

    def __init__(self, script, mode, t_fault, jump=0.013, stall=0.3, **kw):
        if mode not in FAULT_MODES:
            raise ValueError(mode)
        super().__init__(script, **kw)
        self.mode, self.t_fault, self.jump, self.stall = mode, float(t_fault), float(jump), float(stall)
        self.writes: list[tuple[float, np.ndarray]] = []
        self.t_first_fault: float | None = None
        self._wl = threading.Lock()
        self._stalled = False

    def _faulty(self, t: float) -> bool:
        if t < self.t_fault:
            return False
        if self.t_first_fault is None:
            self.t_first_fault = float(t)
        return True

    def read_position(self, t):
        x = super().read_position(t)
        if self.mode in ("stale",) or not self._faulty(t):
            return x
        if self.mode == "raise":
            raise OSError("USB link lost (fault injection)")
        if self.mode == "nan":
            return np.full(3, np.nan)
        if self.mode == "jump":
            return x + np.array([0.0, 0.0, -self.jump])
        if not self._stalled:  # stall
            self._stalled = True
            time.sleep(self.stall)
        return x

    def position_age(self, t):
        if self.mode == "stale" and self._faulty(t):
            return 0.05 + (t - self.t_fault)
        return 2e-4

    def write_force(self, force, t):
        with self._wl:
            self.writes.append((float(t), np.array(force, float)))
        super().write_force(force, t)

    def writes_after(self, t: float) -> list[tuple[float, np.ndarray]]:
        with self._wl:
            return [(tw, f) for tw, f in self.writes if tw >= t]

    def all_forces(self) -> np.ndarray:
        with self._wl:
            return np.array([f for _, f in self.writes]).reshape(-1, 3)


_XI_INCLUDE = "{http://www.w3.org/2003/XInclude}include"


def xdmf_layout(path) -> dict:
    """The grid layout of the XDMF time series ``path``: ``domain`` the Domain's children as
    (tag, GridType, CollectionType) — the temporal collection and one Information (the run
    id), no static mesh grid beside them —; ``names`` the frame grid names; ``first`` / ``later``
    (GridType, inline mesh element tags, XInclude xpointers) of the first frame and the set of
    those of the later frames; ``topology`` the TopologyType (Tetrahedron / Triangle)."""
    dom = ET.parse(path).getroot().find("Domain")
    colls = [e for e in dom if e.tag == "Grid" and e.get("GridType") == "Collection"]
    frames = colls[0].findall("Grid") if colls else []

    def shape(g):
        inline = tuple(c.tag for c in g if c.tag in ("Topology", "Geometry"))
        return g.get("GridType"), inline, tuple(i.get("xpointer") for i in g.iter(_XI_INCLUDE))

    return {
        "domain": [(e.tag, e.get("GridType"), e.get("CollectionType")) for e in dom],
        "names": [g.get("Name") for g in frames],
        "first": shape(frames[0]) if frames else None,
        "later": {shape(g) for g in frames[1:]},
        "topology": {t.get("TopologyType") for t in dom.iter("Topology")},
    }
