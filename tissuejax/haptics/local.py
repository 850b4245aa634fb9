r"""Local models for 1 kHz haptic rendering (seed eqs. (21)–(26), SPEC §7.1–7.4).

Everything in this module is **plain NumPy** on small arrays (and, on the per-tick path of
:class:`Renderer`, plain Python floats: the same operations as the NumPy reference functions
:func:`model_force` / :func:`god_object`, without the ~1 µs overhead of each NumPy call on a
3-vector): it runs in the haptic thread, where no JAX dispatch is allowed.  The physics thread builds an immutable snapshot
(:class:`PlaneModel`, :class:`SphereModel`, :class:`TopologicalModel`) from the full model's
contact report (:class:`ContactReport`) at 20–150 Hz; the haptic thread renders it with a
:class:`Renderer` at 1 kHz.

Configuration space
-------------------
The haptic point x_h [m] is the tool's reference point (sphere centre, capsule mid-point).
A local model describes the tissue *as the tool's reference point sees it*: the deformed
surface dilated by the tool's size and placed so that the model reproduces the full model's
force at the update point x₀ (the tool position the physics step used) to first order:

    F_local(x₀) = F_full(x₀),     ∂F_local/∂x · n = ∂F_full/∂x · n   (n the contact normal)

Both hold when the local stiffness is the body's **effective contact stiffness**
k = −nᵀ (∂F_full/∂x₀) n  [N/m] (from ``jax.jvp`` through the implicit/static solve, see
:mod:`tissuejax.haptics.physics`) and the model surface lies at the *force-equivalent
penetration* D = −‖F_full‖/k behind x₀ (out of contact: D = the gap g > 0 between tool and
tissue, so contact starts between two physics updates at the right place).

Analytic models (SPEC §7.3, seed eqs. (22)–(24))
    plane  c = (n, a):   d(c, x) = n·x − a,            ∂d/∂n = x, ∂d/∂a = −1
    sphere c = (o, r):   d(c, x) = ‖x − o‖ − r,         ∂d/∂o = −(x − o)/‖x − o‖, ∂d/∂r = −1
    Rows matched: the distance d(c, x₀) = D and the outward normal n(c, x₀) = n_obj (the unit
    contact force direction, or the surface normal out of contact) — SPEC's recommended
    extension.  Update Δc = J⁺ r with the damped pseudo-inverse J⁺ = (JᵀJ + μI)⁻¹Jᵀ (μ = 1e-9
    relative), 1–3 Gauss–Newton iterations from the previous c (:func:`pinv_update`); the
    plane normal is renormalised after each iteration.  Force (21): F = −k d n for d < 0.

Topological model (SPEC §7.4, seed eqs. (25)–(26))
    planes i = the colliding facet and its one-ring on the current deformed surface:
    nᵢ = outward unit normal, dᵢ = nᵢ·bᵢ (bᵢ the barycentre), all translated rigidly by λ n_ref
    (dᵢ ← dᵢ + λ nᵢ·n_ref) with λ chosen (secant iterations) so that the proxy of x₀ sits at the
    force-equivalent distance ‖F_full‖/k.  The god-object proxy x_p = argmin ½‖x − x_h‖²
    s.t. nᵢ·x − dᵢ ≥ 0 over the active set (≤ 3 planes) has the closed form (26)

        μ = (NᵀN)⁻¹ (d − Nᵀ x_h),     x_p = x_h + N μ,      F = k (x_p − x_h)

    with the active-set rules of SPEC §7.4 (:func:`god_object`).

Gradual update (SPEC §7.2)
    at each physics update  k_target = clip(k, k_min, k_max);  Δk_max = |k_target − k|/N,
    N = round(f_H/f_S);  each tick  k ← k + clip(k_target − k, −Δk_max, Δk_max)
    (:class:`StiffnessRamp`).  The geometry switches at once, but the force jump it would
    cause, ΔF = F_old(x_h) − F_new(x_h) at the switching tick, is blended out linearly over
    the same N ticks (so the force is continuous across updates).  Finally |F| ≤ F_max and
    |F − F_prev| ≤ ΔF_max per tick (device limits).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

from ..collision import bvh, zone

__all__ = [
    "ContactReport",
    "PlaneModel",
    "SphereModel",
    "TopologicalModel",
    "MODEL_KINDS",
    "pinv_update",
    "plane_update",
    "sphere_update",
    "kkt_proxy",
    "god_object",
    "project_feasible",
    "StiffnessRamp",
    "Renderer",
    "SurfaceTopology",
    "build_snapshot",
    "model_force",
]

MODEL_KINDS = ("plane", "sphere", "topological")
_TOL = 1e-12  # [m] feasibility tolerance of the proxy constraints


def _frozen(a: Any, shape: tuple | None = None) -> np.ndarray:
    """A read-only float64 copy (snapshots are immutable)."""
    out = np.array(a, dtype=np.float64, copy=True)
    if shape is not None and out.shape != shape:
        raise ValueError(f"expected shape {shape}, got {out.shape}")
    out.setflags(write=False)
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


# ------------------------------------------------------------------------------------------
# what the physics thread reports
@dataclasses.dataclass(frozen=True, eq=False)
class ContactReport:
    """One physics update, host NumPy (built by a physics adapter).

    t: simulated time [s]; x_tool (3,): tool reference point used by the step [m]; force (3,):
    force ON the tool by the tissue [N]; stiffness: effective contact stiffness
    −nᵀ(∂F/∂x)n [N/m] (None when not computed this step); gap: smallest tool signed distance
    over the contact candidates [m] (< 0 in contact); normal (3,): outward tissue normal at
    the contact (force direction in contact, else the surface normal near the tool);
    surface_x (V,3): deformed positions of the surface mesh vertices [m] (None if the adapter
    has no surface); converged: the solve converged; iterations: Newton iterations."""

    t: float
    x_tool: np.ndarray
    force: np.ndarray
    stiffness: float | None
    gap: float
    normal: np.ndarray
    surface_x: np.ndarray | None = None
    converged: bool = True
    iterations: int = 0

    @property
    def in_contact(self) -> bool:
        return bool(np.linalg.norm(self.force) > 1e-9)


# ------------------------------------------------------------------------------------------
# snapshots (immutable)
@dataclasses.dataclass(frozen=True, eq=False)
class _Snapshot:
    seq: int
    t_phys: float  # simulated time of the update [s]
    t_wall: float  # perf_counter() when published [s]
    k: float  # target stiffness [N/m]
    x_ref: np.ndarray  # update point [m]
    f_ref: np.ndarray  # full model's force at x_ref [N]
    rate: float  # physics rate [Hz] (for the ramp length)


@dataclasses.dataclass(frozen=True, eq=False)
class PlaneModel(_Snapshot):
    """Half-space n·x − a < 0 (solid side).  n (3,) unit outward normal, a [m]."""

    n: np.ndarray = None
    a: float = 0.0
    kind = "plane"


@dataclasses.dataclass(frozen=True, eq=False)
class SphereModel(_Snapshot):
    """Solid sphere ‖x − o‖ < r.  o (3,) centre [m], r radius [m]."""

    o: np.ndarray = None
    r: float = 0.0
    kind = "sphere"


@dataclasses.dataclass(frozen=True, eq=False)
class TopologicalModel(_Snapshot):
    """Planes nᵢ·x − dᵢ ≥ 0 (allowed side): normals (m,3), d (m,), facet ids (m,) (the first is
    the colliding facet)."""

    normals: np.ndarray = None
    d: np.ndarray = None
    facets: np.ndarray = None
    kind = "topological"


# ------------------------------------------------------------------------------------------
# SPEC §7.3: Jacobian pseudo-inverse update
def pinv_update(c: np.ndarray, residual, jacobian, iterations: int = 3, mu: float = 1e-9, normalize=None) -> np.ndarray:
    """Gauss–Newton with the damped pseudo-inverse (seed eq. (24)): c ← c + J⁺ r,
    J⁺ = (JᵀJ + μ‖J‖²I)⁻¹Jᵀ, r = target − value (``residual(c)`` (k,)), J = ∂value/∂c
    (``jacobian(c)`` (k, m)).  ``normalize(c)`` re-projects (e.g. a unit plane normal)."""
    c = np.array(c, dtype=np.float64)
    for _ in range(iterations):
        r = residual(c)
        if not np.all(np.isfinite(r)):
            raise FloatingPointError("local-model update: non-finite residual")
        if float(np.max(np.abs(r))) < 1e-15:
            break
        J = jacobian(c)
        JtJ = J.T @ J
        lam = mu * max(float(np.trace(JtJ)), 1e-30)
        c = c + np.linalg.solve(JtJ + lam * np.eye(JtJ.shape[0]), J.T @ r)
        if normalize is not None:
            c = normalize(c)
    return c


def plane_update(n_prev: np.ndarray, a_prev: float, x: np.ndarray, D: float, n_obj: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, float]:
    """Plane c = (n, a) with d(c, x) = n·x − a = D and n = n_obj (SPEC §7.3), by
    :func:`pinv_update` from (n_prev, a_prev).  Returns (n unit (3,), a [m])."""
    x = np.asarray(x, float)
    n_obj = _unit(np.asarray(n_obj, float))

    def residual(c):
        return np.concatenate([[D - (c[:3] @ x - c[3])], n_obj - c[:3]])

    def jacobian(c):
        J = np.zeros((4, 4))
        J[0, :3], J[0, 3] = x, -1.0
        J[1:, :3] = np.eye(3)
        return J

    def normalize(c):
        c = c.copy()
        nn = np.linalg.norm(c[:3])
        if nn > 0:
            c[:3] /= nn
        return c

    c = pinv_update(np.concatenate([_unit(np.asarray(n_prev, float)), [a_prev]]), residual, jacobian, iterations, normalize=normalize)
    # the normalisation after the last step moves d slightly: a final exact distance match
    n = c[:3]
    return n, float(n @ x - D)


def sphere_update(o_prev: np.ndarray, r_prev: float, x: np.ndarray, D: float, n_obj: np.ndarray, iterations: int = 3) -> tuple[np.ndarray, float]:
    """Sphere c = (o, r) with d(c, x) = ‖x − o‖ − r = D and (x − o)/‖x − o‖ = n_obj (4 rows,
    rank 3: the minimum-norm update keeps r close to r_prev).  Returns (o (3,), r [m])."""
    x = np.asarray(x, float)
    n_obj = _unit(np.asarray(n_obj, float))

    def value(c):
        v = x - c[:3]
        L = np.linalg.norm(v)
        return np.concatenate([[L - c[3]], v / L])

    def residual(c):
        return np.concatenate([[D], n_obj]) - value(c)

    def jacobian(c):
        v = x - c[:3]
        L = np.linalg.norm(v)
        u = v / L
        J = np.zeros((4, 4))
        J[0, :3], J[0, 3] = -u, -1.0
        J[1:, :3] = -(np.eye(3) - np.outer(u, u)) / L  # ∂u/∂o
        return J

    c = pinv_update(np.concatenate([np.asarray(o_prev, float), [r_prev]]), residual, jacobian, iterations)
    o, r = c[:3], float(c[3])
    if r <= 0 or not np.isfinite(r):
        raise FloatingPointError(f'sphere local model degenerated (r = {r:.3g} m); use model = "plane" or "topological"')
    return o, r


# ------------------------------------------------------------------------------------------
# SPEC §7.4: god-object proxy
def kkt_proxy(N: np.ndarray, d: np.ndarray, x_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed form (26) with k ≤ 3 active planes: N (k,3) rows nᵢ, d (k,).
    μ = (N Nᵀ)⁻¹ (d − N x_h), x_p = x_h + Nᵀ μ.  Returns (x_p (3,), μ (k,))."""
    G = N @ N.T
    mu = np.linalg.solve(G, d - N @ x_h)
    return x_h + N.T @ mu, mu


def _independent(N: np.ndarray, idx: list[int], j: int) -> bool:
    """Adding plane j keeps the Gram matrix well conditioned (σ_min(NᵀN) ≥ 1e-8)."""
    M = N[idx + [j]]
    return float(np.linalg.svd(M @ M.T, compute_uv=False)[-1]) >= 1e-8


def _active_solve(N: np.ndarray, d: np.ndarray, target: np.ndarray, active: list[int], max_passes: int = 4) -> tuple[np.ndarray, list[int], np.ndarray]:
    """Steps 2–3 of SPEC §7.4 from an initial active set: solve (26), drop the most negative
    multiplier and re-solve, add the most violated other plane (k ≤ 3), ≤ ``max_passes``."""
    active = list(active)
    x, mu = target.copy(), np.zeros(0)
    for _ in range(max_passes):
        # solve, dropping planes that pull (μ < 0) one at a time
        while active:
            x, mu = kkt_proxy(N[active], d[active], target)
            neg = int(np.argmin(mu))
            if mu[neg] >= 0:
                break
            active.pop(neg)
        if not active:
            x, mu = target.copy(), np.zeros(0)
        s = N @ x - d
        s[active] = 0.0
        j = int(np.argmin(s))
        if s[j] >= -1e-10 or len(active) >= 3:
            break
        if _independent(N, active, j):
            active.append(j)
        else:
            break
    return x, active, mu


def project_feasible(N: np.ndarray, d: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The closest point to x satisfying every plane (≤ 3 active): used to re-seat a proxy
    that a new snapshot's planes leave behind."""
    s = N @ x - d
    if s.size == 0 or float(s.min()) >= -_TOL:
        return x
    xp, _, _ = _active_solve(N, d, x, [int(np.argmin(s))])
    return xp


def god_object(N: np.ndarray, d: np.ndarray, x_h: np.ndarray, x_prev: np.ndarray) -> tuple[np.ndarray, list[int], np.ndarray]:
    """One god-object update (SPEC §7.4).  N (m,3) unit normals, d (m,) offsets (allowed side
    nᵢ·x − dᵢ ≥ 0), x_h the haptic point, x_prev the previous proxy.  Candidate planes are
    those the segment x_prev → x_h crosses (n·x_prev − d ≥ 0 > n·x_h − d), taken in crossing
    order, at most 3, skipping near-parallel duplicates; then (26) with the drop/add rules.
    Returns (x_p, active plane indices, multipliers μ ≥ 0); no active plane: x_p = x_h."""
    if N.shape[0] == 0:
        return x_h.copy(), [], np.zeros(0)
    x_prev = project_feasible(N, d, x_prev)
    s_prev = N @ x_prev - d
    s_h = N @ x_h - d
    cand = np.nonzero((s_prev >= -1e-9) & (s_h < 0))[0]
    if cand.size == 0:
        if float(s_h.min()) >= 0:
            return x_h.copy(), [], np.zeros(0)
        cand = np.array([int(np.argmin(s_h))])  # already behind (numerical): most violated
    tcross = s_prev[cand] / np.maximum(s_prev[cand] - s_h[cand], 1e-300)
    active: list[int] = []
    for j in cand[np.argsort(tcross, kind="stable")]:
        if len(active) == 3:
            break
        if not active or _independent(N, active, int(j)):
            active.append(int(j))
    return _active_solve(N, d, x_h, active)


# ------------------------------------------------------------------------------------------
# SPEC §7.2: gradual stiffness update
class StiffnessRamp:
    """k ← k + clip(k_target − k, −Δk_max, Δk_max), Δk_max = |k_target − k_at_update|/N: a linear
    ramp over N ticks that never leaves [min(k_at_update, k_target), max(...)]."""

    def __init__(self, k0: float):
        self.k = float(k0)
        self.target = float(k0)
        self.step = 0.0

    def retarget(self, k_target: float, n_ticks: int) -> None:
        self.target = float(k_target)
        self.step = abs(self.target - self.k) / max(int(n_ticks), 1)

    def tick(self) -> float:
        self.k += min(max(self.target - self.k, -self.step), self.step)
        return self.k


# ------------------------------------------------------------------------------------------
# evaluation of a snapshot (haptic side)
def model_force(snap: _Snapshot, x_h: np.ndarray, k: float, proxy: np.ndarray | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """Force of a snapshot at x_h with stiffness k [N/m] (no ramp, no limits): returns
    (F (3,) [N], signed distance d [m] (< 0 penetration), proxy (3,)).  For the topological
    model ``proxy`` is the previous proxy (default: a point 0.1 m out along the reference
    normal, i.e. a fresh approach)."""
    if snap.kind == "plane":
        d = float(snap.n @ x_h - snap.a)
        return (-k * d * snap.n if d < 0 else np.zeros(3)), d, x_h - min(d, 0.0) * snap.n
    if snap.kind == "sphere":
        v = x_h - snap.o
        L = float(np.linalg.norm(v))
        n = v / L if L > 0 else np.array([0.0, 0.0, 1.0])
        d = L - snap.r
        return (-k * d * n if d < 0 else np.zeros(3)), d, x_h - min(d, 0.0) * n
    if proxy is None:
        proxy = x_h + 0.1 * _unit(snap.f_ref if np.linalg.norm(snap.f_ref) > 0 else snap.normals[0])
    xp, active, _ = god_object(snap.normals, snap.d, x_h, proxy)
    if active:
        return k * (xp - x_h), -float(np.linalg.norm(xp - x_h)), xp
    return np.zeros(3), float(np.min(snap.normals @ x_h - snap.d)), xp


# ------------------------------------------------------------------------------------------
# the per-tick path in plain Python floats (the same operations as the NumPy reference
# functions above; NumPy calls on 3-vectors cost ~1 µs each, which dominates a tick)
def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _slacks(Nl: list, dl: list, x) -> list:
    """nᵢ·x − dᵢ for every plane."""
    x0, x1, x2 = x
    return [n[0] * x0 + n[1] * x1 + n[2] * x2 - di for n, di in zip(Nl, dl)]


def _argmin(v: list) -> int:
    """First index of the minimum (as ``np.argmin``)."""
    return min(range(len(v)), key=v.__getitem__)


def _kkt_small(Nl: list, dl: list, active: list, x) -> tuple[list, list]:
    """:func:`kkt_proxy` for 1–3 active planes: closed forms for 1 and 2 (Cramer), NumPy for 3."""
    k = len(active)
    if k == 1:
        n = Nl[active[0]]
        mu = (dl[active[0]] - _dot(n, x)) / _dot(n, n)
        return [x[0] + n[0] * mu, x[1] + n[1] * mu, x[2] + n[2] * mu], [mu]
    if k == 2:
        a, b = Nl[active[0]], Nl[active[1]]
        g11, g12, g22 = _dot(a, a), _dot(a, b), _dot(b, b)
        r1, r2 = dl[active[0]] - _dot(a, x), dl[active[1]] - _dot(b, x)
        det = g11 * g22 - g12 * g12
        m1, m2 = (g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det
        return [x[0] + a[0] * m1 + b[0] * m2, x[1] + a[1] * m1 + b[1] * m2, x[2] + a[2] * m1 + b[2] * m2], [m1, m2]
    a, b, c = Nl[active[0]], Nl[active[1]], Nl[active[2]]
    g11, g12, g13, g22, g23, g33 = _dot(a, a), _dot(a, b), _dot(a, c), _dot(b, b), _dot(b, c), _dot(c, c)
    r1, r2, r3 = dl[active[0]] - _dot(a, x), dl[active[1]] - _dot(b, x), dl[active[2]] - _dot(c, x)
    c11, c12, c13 = g22 * g33 - g23 * g23, g13 * g23 - g12 * g33, g12 * g23 - g13 * g22  # cofactors (G symmetric)
    c22, c23, c33 = g11 * g33 - g13 * g13, g12 * g13 - g11 * g23, g11 * g22 - g12 * g12
    det = g11 * c11 + g12 * c12 + g13 * c13
    m1 = (c11 * r1 + c12 * r2 + c13 * r3) / det
    m2 = (c12 * r1 + c22 * r2 + c23 * r3) / det
    m3 = (c13 * r1 + c23 * r2 + c33 * r3) / det
    return ([x[0] + a[0] * m1 + b[0] * m2 + c[0] * m3, x[1] + a[1] * m1 + b[1] * m2 + c[1] * m3, x[2] + a[2] * m1 + b[2] * m2 + c[2] * m3], [m1, m2, m3])


def _eigmin_sym3(g11: float, g12: float, g13: float, g22: float, g23: float, g33: float) -> float:
    """Smallest eigenvalue of a symmetric 3×3 matrix (trigonometric closed form, Smith 1961)."""
    p1 = g12 * g12 + g13 * g13 + g23 * g23
    q = (g11 + g22 + g33) / 3.0
    p2 = (g11 - q) ** 2 + (g22 - q) ** 2 + (g33 - q) ** 2 + 2.0 * p1
    if p2 <= 0.0:
        return q
    p = math.sqrt(p2 / 6.0)
    b11, b22, b33, b12, b13, b23 = (g11 - q) / p, (g22 - q) / p, (g33 - q) / p, g12 / p, g13 / p, g23 / p
    r = 0.5 * (b11 * (b22 * b33 - b23 * b23) - b12 * (b12 * b33 - b23 * b13) + b13 * (b12 * b23 - b22 * b13))
    phi = math.acos(min(1.0, max(-1.0, r))) / 3.0
    return q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)


def _independent_small(Nl: list, idx: list, j: int) -> bool:
    """:func:`_independent`: σ_min of the Gram matrix (the smallest eigenvalue, closed form for 2)."""
    rows = idx + [j]
    if len(rows) == 1:
        return abs(_dot(Nl[j], Nl[j])) >= 1e-8
    if len(rows) == 2:
        a, b = Nl[rows[0]], Nl[rows[1]]
        g11, g12, g22 = _dot(a, a), _dot(a, b), _dot(b, b)
        h = 0.5 * (g11 - g22)
        return 0.5 * (g11 + g22) - math.sqrt(h * h + g12 * g12) >= 1e-8
    a, b, c = Nl[rows[0]], Nl[rows[1]], Nl[rows[2]]
    return _eigmin_sym3(_dot(a, a), _dot(a, b), _dot(a, c), _dot(b, b), _dot(b, c), _dot(c, c)) >= 1e-8


def _active_solve_small(Nl: list, dl: list, target, active: list, max_passes: int = 4) -> tuple[list, list, list]:
    """:func:`_active_solve` on lists."""
    active = list(active)
    x, mu = list(target), []
    for _ in range(max_passes):
        while active:
            x, mu = _kkt_small(Nl, dl, active, target)
            neg = _argmin(mu)
            if mu[neg] >= 0:
                break
            active.pop(neg)
        if not active:
            x, mu = list(target), []
        s = _slacks(Nl, dl, x)
        for a in active:
            s[a] = 0.0
        j = _argmin(s)
        if s[j] >= -1e-10 or len(active) >= 3:
            break
        if _independent_small(Nl, active, j):
            active.append(j)
        else:
            break
    return x, active, mu


def _god_object_small(Nl: list, dl: list, x_h, x_prev) -> tuple[list, list, list, list]:
    """:func:`god_object` (including :func:`project_feasible` of x_prev) on lists; also
    returns the slacks at x_h."""
    if not Nl:
        return list(x_h), [], [], []
    s_prev = _slacks(Nl, dl, x_prev)
    if min(s_prev) < -_TOL:
        x_prev, _, _ = _active_solve_small(Nl, dl, x_prev, [_argmin(s_prev)])
        s_prev = _slacks(Nl, dl, x_prev)
    s_h = _slacks(Nl, dl, x_h)
    cand = [i for i in range(len(Nl)) if s_prev[i] >= -1e-9 and s_h[i] < 0]
    if not cand:
        if min(s_h) >= 0:
            return list(x_h), [], [], s_h
        cand = [_argmin(s_h)]
    tcross = [s_prev[i] / max(s_prev[i] - s_h[i], 1e-300) for i in cand]
    active: list[int] = []
    for o in sorted(range(len(cand)), key=tcross.__getitem__):  # stable, as np.argsort(kind="stable")
        j = cand[o]
        if len(active) == 3:
            break
        if not active or _independent_small(Nl, active, j):
            active.append(j)
    x, active, mu = _active_solve_small(Nl, dl, x_h, active)
    return x, active, mu, s_h


class _Geometry:
    """A snapshot's geometry as plain floats (built once per snapshot on the haptic side)."""

    __slots__ = ("kind", "a", "v", "Nl", "dl", "approach")

    def __init__(self, snap: _Snapshot):
        self.kind = snap.kind
        if snap.kind == "plane":
            self.v, self.a = tuple(snap.n.tolist()), float(snap.a)
        elif snap.kind == "sphere":
            self.v, self.a = tuple(snap.o.tolist()), float(snap.r)
        else:
            self.Nl = snap.normals.tolist()
            self.dl = snap.d.tolist()
            ref = snap.f_ref if float(np.linalg.norm(snap.f_ref)) > 0 else snap.normals[0]
            self.approach = (0.1 * _unit(np.asarray(ref, float))).tolist()  # model_force's default proxy offset

    def force(self, x, k: float, proxy) -> tuple[tuple, float, list | None]:
        """:func:`model_force` on floats: (F (3 floats) [N], d [m], proxy)."""
        if self.kind == "plane":
            n = self.v
            d = n[0] * x[0] + n[1] * x[1] + n[2] * x[2] - self.a
            if d < 0:
                c = -k * d
                return (c * n[0], c * n[1], c * n[2]), d, None
            return (0.0, 0.0, 0.0), d, None
        if self.kind == "sphere":
            o = self.v
            v0, v1, v2 = x[0] - o[0], x[1] - o[1], x[2] - o[2]
            L = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            n = (v0 / L, v1 / L, v2 / L) if L > 0 else (0.0, 0.0, 1.0)
            d = L - self.a
            if d < 0:
                c = -k * d
                return (c * n[0], c * n[1], c * n[2]), d, None
            return (0.0, 0.0, 0.0), d, None
        if proxy is None:
            ap = self.approach
            proxy = [x[0] + ap[0], x[1] + ap[1], x[2] + ap[2]]
        xp, active, _, s_h = _god_object_small(self.Nl, self.dl, x, proxy)
        if active:
            e0, e1, e2 = xp[0] - x[0], xp[1] - x[1], xp[2] - x[2]
            return (k * e0, k * e1, k * e2), -math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), xp
        return (0.0, 0.0, 0.0), (min(s_h) if s_h else float(np.min(np.asarray(self.Nl) @ np.asarray(x) - np.asarray(self.dl)))), xp

    def feasible(self, x: list) -> list:
        """:func:`project_feasible` (topological)."""
        s = _slacks(self.Nl, self.dl, x)
        if not s or min(s) >= -_TOL:
            return x
        return _active_solve_small(self.Nl, self.dl, x, [_argmin(s)])[0]


class Renderer:
    """Haptic-side state machine (one per loop, used by the haptic thread only).

        ``tick(x_h, snap)`` → (F (3,) [N] within the limits, d [m], k [N/m]).  ``snap`` is the
        latest published snapshot; a new one (other ``seq``) retargets the stiffness ramp and
        starts the force blend (module docstring).  Non-finite x_h is replaced by the last finite
        one (counted in ``nan_reads``; :class:`~tissuejax.haptics.loop.HapticLoop` checks every read
    before the renderer and faults on an invalid one instead); the output force is always finite
    (a non-finite one becomes zero, counted in ``zeroed`` and ``clamped``).  The arithmetic runs
        on plain Python floats (the snapshot's geometry is converted once per snapshot): the
        same operations as :func:`model_force` / :func:`god_object`, several times cheaper than
        NumPy calls on 3-vectors."""

    def __init__(self, f_haptic: float, max_force: float, max_stiffness: float, max_force_step: float, k_min: float = 0.0):
        self.f_haptic = float(f_haptic)
        self.max_force = float(max_force)
        self.max_stiffness = float(max_stiffness)
        self.max_force_step = float(max_force_step)
        self.k_min = float(k_min)
        self.snap: _Snapshot | None = None
        self._geo: _Geometry | None = None
        self.ramp: StiffnessRamp | None = None
        self.proxy: list | None = None
        self.blend = (0.0, 0.0, 0.0)
        self.blend_left = 0
        self.blend_n = 1
        self.f_prev = (0.0, 0.0, 0.0)
        self.x_last: np.ndarray | None = None
        self.nan_reads = 0
        self.clamped = 0
        self.zeroed = 0

    def _k_target(self, snap: _Snapshot) -> float:
        return min(max(float(snap.k), self.k_min), self.max_stiffness)

    def _switch(self, snap: _Snapshot, x) -> None:
        n_ticks = max(1, int(round(self.f_haptic / max(snap.rate, 1e-9))))
        if self.snap is None:
            self.ramp = StiffnessRamp(self._k_target(snap))
            self.snap, self._geo = snap, _Geometry(snap)
            self.proxy = None
            return
        k = self.ramp.k
        f_old, _, _ = self._geo.force(x, k, self.proxy)
        self.snap, self._geo = snap, _Geometry(snap)
        if snap.kind == "topological" and self.proxy is not None:
            self.proxy = self._geo.feasible(self.proxy)
        f_new, _, _ = self._geo.force(x, k, self.proxy)
        self.blend = (f_old[0] - f_new[0], f_old[1] - f_new[1], f_old[2] - f_new[2])
        self.blend_left = self.blend_n = n_ticks
        self.ramp.retarget(self._k_target(snap), n_ticks)

    def tick(self, x_h: np.ndarray, snap: _Snapshot) -> tuple[np.ndarray, float, float]:
        xa = np.asarray(x_h, dtype=np.float64)
        x = xa.tolist() if xa.shape == (3,) else None
        if x is None or not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            self.nan_reads += 1
            if self.x_last is None:
                return self._limit((0.0, 0.0, 0.0)), float("inf"), 0.0
            xa = self.x_last
            x = xa.tolist()
        self.x_last = xa
        if self.snap is None or snap.seq != self.snap.seq:
            self._switch(snap, x)
        k = self.ramp.tick()
        f, d, proxy = self._geo.force(x, k, self.proxy)
        self.proxy = proxy
        if self.blend_left > 0:
            c = self.blend_left / self.blend_n
            b = self.blend
            f = (f[0] + b[0] * c, f[1] + b[1] * c, f[2] + b[2] * c)
            self.blend_left -= 1
        return self._limit(f), d, k

    def _limit(self, f) -> np.ndarray:
        f0, f1, f2 = f
        if not (math.isfinite(f0) and math.isfinite(f1) and math.isfinite(f2)):
            f0 = f1 = f2 = 0.0
            self.clamped += 1
            self.zeroed += 1
        mag = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        if mag > self.max_force:
            c = self.max_force / mag
            f0, f1, f2 = f0 * c, f1 * c, f2 * c
            self.clamped += 1
        p0, p1, p2 = self.f_prev
        d0, d1, d2 = f0 - p0, f1 - p1, f2 - p2
        step = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if step > self.max_force_step:
            c = self.max_force_step / step
            f0, f1, f2 = p0 + d0 * c, p1 + d1 * c, p2 + d2 * c
            self.clamped += 1
        self.f_prev = (f0, f1, f2)
        return np.array(self.f_prev)


# ------------------------------------------------------------------------------------------
# snapshot construction (physics side)
@dataclasses.dataclass(frozen=True, eq=False)
class SurfaceTopology:
    """Static surface data for the topological model: triangles (F,3) into the surface vertex
    array of :attr:`ContactReport.surface_x`, the one-ring of every facet (facets sharing
    a vertex), as a padded (F, R) array (−1 = none), and the facets' edge adjacency
    (:func:`tissuejax.collision.zone.adjacency`, for the contact zone).

    The colliding-facet search keeps its state here (physics side only): the AABB trees over
    the facets and the query point (built at the first snapshot's positions, refitted at each
    one's), the buffer sizes that fitted, and the last search radius."""

    triangles: np.ndarray
    ring: np.ndarray
    adjacency: zone.Adjacency | None = None
    search: dict = dataclasses.field(default_factory=dict, repr=False)

    @classmethod
    def from_triangles(cls, triangles: np.ndarray) -> "SurfaceTopology":
        tri = np.asarray(triangles, dtype=np.int64)
        nv = int(tri.max()) + 1
        vf: list[list[int]] = [[] for _ in range(nv)]
        for f, (a, b, c) in enumerate(tri.tolist()):
            vf[a].append(f)
            vf[b].append(f)
            vf[c].append(f)
        rings = []
        for a, b, c in tri.tolist():
            rings.append(sorted(set(vf[a]) | set(vf[b]) | set(vf[c])))
        R = max(len(r) for r in rings)
        ring = -np.ones((tri.shape[0], R), dtype=np.int64)
        for f, r in enumerate(rings):
            r = [f] + [g for g in r if g != f]  # the facet itself first
            ring[f, : len(r)] = r
        return cls(tri, ring, zone.adjacency(tri, nv))


def _point_triangle_distance(p: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distance from p (3,) to every triangle (A, B, C) (F,3) (Ericson's closest point, vectorised)."""
    ab, ac, ap = B - A, C - A, p - A
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    # project to the plane, then clamp barycentrics crudely by testing edges: exact enough to pick
    # the nearest facet (the model uses the facet planes, not this distance)
    aa, bb, cc = np.einsum("ij,ij->i", ab, ab), np.einsum("ij,ij->i", ab, ac), np.einsum("ij,ij->i", ac, ac)
    den = np.maximum(aa * cc - bb * bb, 1e-300)
    v = (cc * d1 - bb * d2) / den
    w = (aa * d2 - bb * d1) / den
    u = 1 - v - w
    inside = (u >= 0) & (v >= 0) & (w >= 0)
    q = A + v[:, None] * ab + w[:, None] * ac
    dist = np.linalg.norm(p - q, axis=1)

    def seg(P, Q):
        pq = Q - P
        t = np.clip(np.einsum("ij,ij->i", p - P, pq) / np.maximum(np.einsum("ij,ij->i", pq, pq), 1e-300), 0, 1)
        return np.linalg.norm(p - (P + t[:, None] * pq), axis=1)

    edge = np.minimum(np.minimum(seg(A, B), seg(B, C)), seg(C, A))
    return np.where(inside, dist, edge)


def _query_near_impl(tri_tree, pt_tree, X, r, *, capacity, frontier):
    return bvh.query(bvh.refit(pt_tree, X), bvh.refit(tri_tree, X), r, capacity=capacity, frontier=frontier, exclude_shared=False)


_query_near = jax.jit(_query_near_impl, static_argnames=("capacity", "frontier"))


def _near_facets(topology: SurfaceTopology, X: np.ndarray, x0: np.ndarray, r: float) -> np.ndarray:
    """Facet ids (sorted) whose boxes are within r [m] of x₀ on every axis (a superset of the
    facets at distance ≤ r): :func:`tissuejax.collision.bvh.query` of a one-point tree
    against the facet tree, both refitted at (X, x₀); buffers kept on the topology, grown
    (doubled past the true counts) until nothing overflows."""
    st = topology.search
    Xe = np.concatenate([X, x0[None, :]])
    if "tri_tree" not in st:
        V = X.shape[0]
        st["tri_tree"] = bvh.build(topology.triangles, Xe)
        st["pt_tree"] = bvh.build(np.array([[V]]), Xe)
        st["capacity"] = 64
        st["frontier"] = (16,) * bvh.traversal_steps(st["pt_tree"], st["tri_tree"])
    while True:
        c = _query_near(st["tri_tree"], st["pt_tree"], Xe, r, capacity=st["capacity"], frontier=st["frontier"])
        pairs, count, fcount, overflow = jax.device_get((c.pairs, c.count, c.frontier_count, c.overflow))
        if not overflow:
            return np.sort(pairs[: int(count), 1].astype(np.int64))
        st["capacity"] = max(st["capacity"], 1 << (2 * int(count)).bit_length())
        st["frontier"] = tuple(max(f, 1 << (2 * int(n)).bit_length()) for f, n in zip(st["frontier"], fcount))


def _colliding_facet(topology: SurfaceTopology, X: np.ndarray, x0: np.ndarray, n_obj: np.ndarray, reach: float) -> tuple[int, np.ndarray, np.ndarray]:
    """The colliding facet (build_snapshot's rule) and the candidate facets within at least
    its distance + ``reach`` [m] of x₀ with their distances: (facet, candidates, distances).

    The pick among the candidates within r is the global one when its distance is ≤ r (any
    facet nearer lies within r on every axis, so it is a candidate; ties go to the lowest
    facet id, as an argmin over the whole surface); otherwise r doubles, until every facet
    is a candidate (then the whole-surface rule applies as it is).  r starts at 1.25 × the last snapshot's d* + reach
    (or the mean facet size), so one query usually suffices."""
    tri = topology.triangles
    st = topology.search
    if "h" not in st:
        st["h"] = float(np.mean(np.linalg.norm(X[tri[:, 1]] - X[tri[:, 0]], axis=1)))
    r = st.get("r", st["h"])
    while True:
        cand = _near_facets(topology, X, x0, r)
        if cand.size:
            t = tri[cand]
            dist = _point_triangle_distance(x0, X[t[:, 0]], X[t[:, 1]], X[t[:, 2]])
            nrm, _ = _facet_planes(X, t)
            facing = nrm @ n_obj > 0.2
            j = int(np.argmin(np.where(facing, dist, np.inf))) if facing.any() else -1
            if cand.size == tri.shape[0]:  # every facet is a candidate: the whole-surface rule
                j = j if j >= 0 else int(np.argmin(dist))
                st["r"] = 1.25 * (float(dist[j]) + reach) + 1e-12
                return int(cand[j]), cand, dist
            if j >= 0 and dist[j] <= r:
                if dist[j] + reach <= r:
                    st["r"] = 1.25 * (float(dist[j]) + reach) + 1e-12
                    return int(cand[j]), cand, dist
                r = float(dist[j]) + reach  # the pick is final; widen the query for the zone
                continue
        r = 2.0 * r


def _neighbourhood(topology: SurfaceTopology, X: np.ndarray, x0: np.ndarray, n_obj: np.ndarray, zone_margin: float, max_planes: int) -> tuple[int, np.ndarray]:
    """(colliding facet, planes' facet ids: the facet, its one-ring, then its contact zone)."""
    tri = topology.triangles
    # the margin is relative to the facet size: take it from the mean facet size before the
    # pick, then check that the query reached d* + margin of the picked facet's own size
    st = topology.search
    if "h" not in st:
        st["h"] = float(np.mean(np.linalg.norm(X[tri[:, 1]] - X[tri[:, 0]], axis=1)))
    reach = float(zone_margin) * st["h"]
    fc, cand, dist = _colliding_facet(topology, X, x0, n_obj, reach)
    ring = topology.ring[fc]
    ring = ring[ring >= 0]
    planes = list(ring.tolist())
    if topology.adjacency is not None and zone_margin > 0:
        inside = cand[dist <= dist[np.searchsorted(cand, fc)] + reach]
        pred = np.zeros(tri.shape[0], bool)
        pred[inside] = True
        z = zone.find_zones(topology.adjacency, pred, np.array([fc]), capacity=max(8, 1 << int(inside.size).bit_length()))
        zf, _, _, _ = z.to_numpy()
        seen = set(planes)
        planes += [int(f) for f in zf.tolist() if f not in seen]
    return fc, np.asarray(planes[: max(1, int(max_planes))], dtype=np.int64)


def _facet_planes(X: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A, B, C = X[tri[:, 0]], X[tri[:, 1]], X[tri[:, 2]]
    n = np.cross(B - A, C - A)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    b = (A + B + C) / 3.0
    return n, np.einsum("ij,ij->i", n, b)


def build_snapshot(
    kind: str,
    report: ContactReport,
    *,
    seq: int,
    t_wall: float,
    rate: float,
    k: float,
    prev: _Snapshot | None = None,
    topology: SurfaceTopology | None = None,
    sphere_radius: float = 0.1,
    zone_margin: float = 0.25,
    max_planes: int = 64,
) -> _Snapshot:
    """The local model of ``kind`` (one of :data:`MODEL_KINDS`) for a physics report, with
    target stiffness k [N/m] (already chosen by the caller: the report's effective stiffness,
    or the previous one out of contact).  ``prev``: the previous snapshot of the same kind
    (warm start of the J⁺ update); ``topology``: needed for ``"topological"``;
    ``sphere_radius``: initial radius of the sphere model [m] (the local radius of curvature
    of the tissue surface plus the tool's).

    Topological model: the colliding facet is the facet nearest to the tool point x₀ among
    those whose outward normal faces the contact normal (nᵢ·n > 0.2; the nearest facet of
    all when none does), found by the broad phase (:func:`_colliding_facet`: facets whose
    boxes are within r of x₀, r doubled until the pick is provably the global one) — the
    same facet as a search over the whole surface.  Its planes are those of the colliding
    facet, its one-ring and its **contact zone**: the edge-connected facets around it at
    distance ≤ d* + ``zone_margin`` · h from x₀ (d* the colliding facet's distance, h its
    size; :func:`tissuejax.collision.zone.contact_zones`), in that order, at most
    ``max_planes`` of them before the concavity filter (the zone's nearest facets in
    breadth-first order are kept)."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"local model kind must be one of {MODEL_KINDS}, got {kind!r}")
    if not (k > 0 and math.isfinite(k)):
        raise ValueError(f"local stiffness must be positive and finite, got {k!r} N/m")
    x0 = np.asarray(report.x_tool, float)
    f0 = np.asarray(report.force, float)
    fmag = float(np.linalg.norm(f0))
    contact = fmag > 1e-9
    n_obj = f0 / fmag if contact else _unit(np.asarray(report.normal, float))
    D = -fmag / k if contact else float(report.gap)
    base = dict(seq=seq, t_phys=float(report.t), t_wall=float(t_wall), k=float(k), x_ref=_frozen(x0, (3,)), f_ref=_frozen(f0, (3,)), rate=float(rate))
    if kind == "plane":
        n_prev, a_prev = (prev.n, prev.a) if isinstance(prev, PlaneModel) else (n_obj, float(n_obj @ x0))
        n, a = plane_update(n_prev, a_prev, x0, D, n_obj)
        return PlaneModel(**base, n=_frozen(n, (3,)), a=float(a))
    if kind == "sphere":
        if isinstance(prev, SphereModel):
            o_prev, r_prev = prev.o, prev.r
        else:
            o_prev, r_prev = x0 - (sphere_radius + D) * n_obj, sphere_radius
        o, r = sphere_update(o_prev, r_prev, x0, D, n_obj)
        return SphereModel(**base, o=_frozen(o, (3,)), r=float(r))
    if topology is None or report.surface_x is None:
        raise ValueError("the topological local model needs the deformed surface (the physics adapter's surface and topology)")
    X = np.asarray(report.surface_x, float)
    tri = topology.triangles
    fc, ring = _neighbourhood(topology, X, x0, n_obj, zone_margin, max_planes)
    N, d = _facet_planes(X, tri[ring])
    # keep the colliding facet and the neighbours that are concave with respect to it (their
    # barycentre on or in front of its plane): those form the edges and corners that bound the
    # proxy.  A convex neighbour's infinite plane would wrongly cut into the free space above the
    # colliding facet (a god-object on a convex patch needs only the facet it touches until the
    # next update re-selects the colliding facet).
    bary = X[tri[ring]].mean(axis=1)
    h = float(np.sqrt(np.linalg.norm(np.cross(X[tri[fc, 1]] - X[tri[fc, 0]], X[tri[fc, 2]] - X[tri[fc, 0]]))))
    keep = (N @ N[0] > 0.0) & (bary @ N[0] - d[0] >= -1e-6 * h)
    keep[0] = True
    ring, N, d = ring[keep], N[keep], d[keep]
    if contact:
        # the colliding plane takes the full model's contact normal (through the facet's
        # barycentre): on a coarse deformed mesh the facet under the tool is tilted (it wraps the
        # tool), and the force must point along the physical contact normal; the neighbours keep
        # their facet normals and shape the edges and corners
        N = N.copy()
        d = d.copy()
        b0 = X[tri[fc]].mean(axis=0)
        N[0] = n_obj
        d[0] = float(n_obj @ b0)
    n_ref = n_obj
    target = -D  # > 0: proxy distance in contact; < 0 (gap) out of contact
    # rigid translation by lam along n_ref: contact plane at signed distance D from x0
    lam = (N[0] @ x0 - d[0] - D) / max(float(N[0] @ n_ref), 1e-6)
    if contact:

        def dist_of(lam_):
            xp, act, _ = god_object(N, d + lam_ * (N @ n_ref), x0, x0 + 0.1 * n_ref)
            return float(np.linalg.norm(xp - x0)) if act else -float(np.min(N @ x0 - d - lam_ * (N @ n_ref)))

        r0 = dist_of(lam) - target
        for _ in range(4):  # secant on the translation (linear while the active set is fixed)
            if abs(r0) <= 1e-9 * max(target, 1e-6):
                break
            h = max(abs(r0), 1e-7)
            r1 = dist_of(lam + h) - target
            slope = (r1 - r0) / h
            if abs(slope) < 1e-6:
                break
            lam -= r0 / slope
            r0 = dist_of(lam) - target
    d_fin = d + lam * (N @ n_ref)
    return TopologicalModel(**base, normals=_frozen(N), d=_frozen(d_fin), facets=np.array(ring, dtype=np.int64))
