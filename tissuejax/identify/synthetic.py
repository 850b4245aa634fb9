"""Building blocks for synthetic recordings: load–hold–unload displacement protocols, probe
sites around a thigh, and a recording whose forces come from a model (for tests, benchmarks and
the shipped data generator)."""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import numpy as np

from .recording import Probe, Recording, Site, Specimen, Trial

__all__ = ["load_hold_unload", "thigh_sites", "thigh_recording", "with_forces"]


def load_hold_unload(depth: float, speed: float, hold: float, rate_hz: float = 50.0, rest: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], δ [m]): rest, ramp to ``depth`` at ``speed`` [m/s], hold ``hold`` s, ramp back, rest."""
    t_ramp = depth / speed
    T = 2 * rest + 2 * t_ramp + hold
    t = np.arange(0.0, T + 0.5 / rate_hz, 1.0 / rate_hz)
    knots_t = np.array([0.0, rest, rest + t_ramp, rest + t_ramp + hold, rest + 2 * t_ramp + hold, T])
    knots_d = np.array([0.0, 0.0, depth, depth, 0.0, 0.0])
    return t, np.interp(t, knots_t, knots_d)


def thigh_sites(n: int, outer_radius: float, z: float, phase: float = 0.0) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, float]]:
    """``n`` sites equally spaced around the thigh (axis z) at height ``z``: (name, contact
    point, inward normal, probe axis (along the thigh), angle)."""
    out = []
    for k in range(n):
        a = phase + 2 * math.pi * k / n
        e = np.array([math.cos(a), math.sin(a), 0.0])
        out.append((f"site{k:02d}", outer_radius * e + np.array([0.0, 0.0, z]), -e, np.array([0.0, 0.0, 1.0]), a))
    return out


def thigh_recording(
    n_sites: int = 8,
    *,
    depth: float = 0.008,
    speeds: Sequence[tuple[str, float]] = (("slow", 0.002), ("fast", 0.008)),
    hold: float = 2.0,
    rate_hz: float = 50.0,
    thigh: Mapping | None = None,
    probe: Probe | None = None,
    description: str = "",
    synthetic: bool = True,
) -> Recording:
    """A thigh indentation recording skeleton (forces zero) with ``n_sites`` sites and one
    trial per speed; fill the forces with :func:`with_forces`."""
    a = dict(bone_radius=0.015, outer_radius=0.075, length=0.16, skin_thickness=0.002)
    a.update(dict(thigh or {}))
    probe = probe or Probe("echographic", width=0.012, length=0.040)
    sites = []
    for name, cp, d, ax, _ in thigh_sites(n_sites, a["outer_radius"], 0.5 * a["length"]):
        trials = []
        for label, v in speeds:
            t, dd = load_hold_unload(depth, v, hold, rate_hz)
            trials.append(Trial(label, t, dd, np.zeros_like(t), label=label, speed=v))
        sites.append(Site(name, cp, d, ax, tuple(trials)))
    return Recording("indentation", probe, Specimen(generator="thigh", args=a), tuple(sites), description=description, synthetic=synthetic)


def with_forces(rec: Recording, forces: Sequence[Sequence[np.ndarray]], **changes) -> Recording:
    """``rec`` with trial forces replaced (forces[site][trial] arrays [N]) and other fields changed."""
    sites = []
    for s, fs in zip(rec.sites, forces):
        trials = tuple(dataclasses.replace(t, force=np.asarray(f, float)) for t, f in zip(s.trials, fs))
        sites.append(dataclasses.replace(s, trials=trials))
    return dataclasses.replace(rec, sites=tuple(sites), **changes)


def forces_from_table(rec: Recording, F: np.ndarray, mask: np.ndarray) -> list[list[np.ndarray]]:
    """Unpack a (T, K) table of predicted forces (trial order of :func:`~tissuejax.identify.fit.pack`)."""
    out, j = [], 0
    for s in rec.sites:
        row = []
        for t in s.trials:
            row.append(np.asarray(F[j, : len(t.time)]))
            j += 1
        out.append(row)
    return out
