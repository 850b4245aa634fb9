r"""Fitting a model to a recording: weighted least squares with exact derivatives through the
equilibrium solves.

    r(θ) = (F̂(t_k; θ) − F(t_k)) / σ   over every sample of every trial,   J(θ) = ½‖r‖² (+ prior)

θ = to_physical(z) with z unconstrained (log / scaled-sigmoid re-parametrisations, so positivity
and bounds hold by construction).  Optional smoothness prior on spatially varying parameters:
extra residuals √γ (z_{s+1} − z_s) around the sites (periodic, in the order of the site angles).

Methods:

* ``"lm"`` — Levenberg–Marquardt (the seed's nonlinear least squares, SPEC §2.5):
  (JᵀJ + μ diag(JᵀJ)) Δz = −Jᵀr with the Jacobian from forward-mode products
  (``jax.jacfwd`` through the solves: one tangent solve per parameter and equilibrium, all
  tangents sharing one factorisation); μ ÷10 on a good success, ×3 on failure; near a bound
  of its transform a component steps linearly in the bounded coordinate and is pinned at the
  bound when a step reaches it, released when the gradient turns away (an active set on top of
  the re-parametrisation); a component creeping toward a bound is probed there (the reduced
  problem solved by a nested LM, adopted when it lowers the cost); the first trial rescales
  the moduli jointly when the start's overall stiffness is far off; stop on a relative step
  < ``xtol``, a relative decrease < ``ftol``, a model decrease below the tolerance, or at the
  cost's noise floor (:func:`levenberg_marquardt`).
* ``"adam-lbfgs"`` — optax Adam for ``adam_steps`` steps, then optax L-BFGS (zoom line search),
  gradients by reverse mode through the solves (one adjoint solve per equilibrium).

Both count simulator calls (forward evaluations of every site's force–depth path and
Jacobian/gradient evaluations) and report progress.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ..precision import require_x64
from .recording import Recording
from .base import Model, to_physical, to_unconstrained
from .registry import make_model
from .viscous import qlv

__all__ = ["TrialData", "pack", "column_groups", "predict", "Problem", "FitResult", "fit", "levenberg_marquardt", "adam_lbfgs"]


@dataclasses.dataclass(frozen=True)
class TrialData:
    """All trials padded to a common length K: site (T,), disp/time/dt/rate/force/mask (T,K),
    sigma (T,) force weights [N]."""

    site: np.ndarray
    disp: np.ndarray
    time: np.ndarray
    dt: np.ndarray
    rate: np.ndarray
    force: np.ndarray
    mask: np.ndarray
    sigma: np.ndarray
    names: tuple[tuple[str, str], ...]


def pack(rec: Recording, sigma: float | None = None) -> TrialData:
    """Pad every trial to the longest (padding repeats the last displacement with dt = 0)."""
    rows = [(i, s, t) for i, s in enumerate(rec.sites) for t in s.trials]
    K = max(len(t.time) for _, _, t in rows)
    T = len(rows)
    out = {k: np.zeros((T, K)) for k in ("disp", "time", "dt", "rate", "force", "mask")}
    site = np.zeros(T, int)
    sig = float(sigma if sigma is not None else (rec.force_std or 1.0))
    if not sig > 0:
        sig = 1.0
    for j, (i, s, t) in enumerate(rows):
        k = len(t.time)
        site[j] = i
        d = np.asarray(t.displacement, float)
        tt = np.asarray(t.time, float)
        out["disp"][j, :k], out["disp"][j, k:] = d, d[-1]
        out["time"][j, :k], out["time"][j, k:] = tt, tt[-1]
        out["dt"][j, 1:k] = np.diff(tt)
        out["rate"][j, :k] = np.gradient(d, tt)
        out["force"][j, :k] = t.normal_force(s.direction)
        out["mask"][j, :k] = 1.0
    return TrialData(site=site, sigma=np.full(T, sig), names=tuple((s.name, t.name) for _, s, t in rows), **out)


def _predict_arrays(model: Model, D: Mapping[str, jax.Array], p: Mapping[str, jax.Array]) -> jax.Array:
    Fe, C = model.curves(p)
    return _forces(model, D, p, Fe, C)


def _forces(model: Model, D, p, Fe, C) -> jax.Array:
    grid = jnp.asarray(model.grid)
    fe = jax.vmap(lambda s, d: jnp.interp(d, grid[s], Fe[s]))(D["site"], D["disp"])
    if model.viscosity == "damping":
        c = jax.vmap(lambda s, d: jnp.interp(d, grid[s], C[s]))(D["site"], D["disp"])
        F = fe + c * D["rate"]
    elif model.viscosity == "qlv":
        g, tau = model.prony(p)
        F = jax.vmap(lambda f, dt: qlv(f, dt, g, tau))(fe, D["dt"])
    else:
        F = fe
    return jnp.maximum(F, 0.0)


def predict(model: Model, data: TrialData, p: Mapping[str, jax.Array]) -> jax.Array:
    """Predicted normal force (T, K) [N] of every trial: F_e interpolated in δ from the model's
    grid, then the model's rate effect (damping or QLV), clipped at 0 (contact lost)."""
    return _predict_arrays(model, _device_data(data), p)


def _compiled(model: Model, params, pairs: np.ndarray, smooth: float) -> dict:
    """The jitted residual / Jacobian / gradient functions of ``model``, cached on the model so
    every :class:`Problem` of the same model (and data shapes) reuses the compiled code.  The
    data enter as arguments: r(z, D) = mask ⊙ (F̂(z) − F)/σ (padding rows 0) ++ prior rows."""
    key = (tuple(map(tuple, pairs)), float(smooth))
    cache = model.__dict__.setdefault("_identify_cache", {})
    if key in cache:
        return cache[key]
    pr = jnp.asarray(pairs)
    sq = math.sqrt(smooth)

    def data_residual(z, D):
        p = to_physical(params, z)
        F = _predict_arrays(model, D, p)
        return ((F - D["force"]) / D["sigma"][:, None] * D["mask"]).ravel()

    def residual(z, D):
        r = data_residual(z, D)
        if pairs.size:
            r = jnp.concatenate([r, sq * (z[pr[:, 0]] - z[pr[:, 1]])])
        return r

    dep = model.site_dependence()
    P = len(params)
    color = column_groups(dep) if dep is not None else np.arange(P)
    seeds = np.eye(int(color.max()) + 1)[color]  # (P, C): direction c moves every parameter of group c
    J_prior = np.zeros((pairs.shape[0], P))
    J_prior[np.arange(pairs.shape[0]), pairs[:, 0]] += sq
    J_prior[np.arange(pairs.shape[0]), pairs[:, 1]] -= sq

    def jac(z, D):
        # one forward-mode pass per parameter group (Curtis–Powell–Reid): the primal is traced
        # once and shared by every direction (two traced copies doubled the primal work, and
        # their independent LEM active-set while loops could wedge XLA CPU's thread pool)
        r, Jc = jax.vmap(lambda sd: jax.jvp(lambda y: data_residual(y, D), (z,), (sd,)), in_axes=1, out_axes=(None, 1))(jnp.asarray(seeds, z.dtype))
        J = Jc[:, color]
        if dep is not None:  # a row of site s keeps only the parameters site s depends on
            J = J * jnp.asarray(dep, J.dtype)[jnp.repeat(D["site"], D["disp"].shape[1])]
        if pairs.size:
            r = jnp.concatenate([r, sq * (z[pr[:, 0]] - z[pr[:, 1]])])
            J = jnp.concatenate([J, jnp.asarray(J_prior, J.dtype)])
        return J, r

    fns = {
        "residual": jax.jit(residual),
        "jac": jax.jit(jac),
        "warm": None,
        "groups": int(seeds.shape[1]),
        "vg": jax.jit(jax.value_and_grad(lambda z, D: 0.5 * jnp.sum(residual(z, D) ** 2))),
        "pred": jax.jit(lambda z, D: _predict_arrays(model, D, to_physical(params, z))),
        "loss": lambda z, D: 0.5 * jnp.sum(residual(z, D) ** 2),
    }
    if model.warm_start:
        fns["warm"] = _warm_functions(model, params, pairs, sq, color, seeds, dep, J_prior)
    cache[key] = fns
    return fns


def _warm_functions(model: Model, params, pairs, sq, color, seeds, dep, J_prior) -> dict:
    """The warm-started residual and Jacobian of a model with ``curves_state`` (see
    :class:`Problem`): state = (X, f_ref, ok) of every equilibrium, plus dX (…, C) its change per
    parameter group after a Jacobian call."""
    pr = jnp.asarray(pairs)

    def data_residual(z, D, start):
        p = to_physical(params, z)
        (Fe, C), state = model.curves_state(p, start)
        F = _forces(model, D, p, Fe, C)
        return ((F - D["force"]) / D["sigma"][:, None] * D["mask"]).ravel(), state

    def with_prior(z, r):
        return jnp.concatenate([r, sq * (z[pr[:, 0]] - z[pr[:, 1]])]) if pairs.size else r

    def trial(z, D, X, fr, dX, a, cold):
        # first-order predictor of every equilibrium: X + Σ_c dX[..., c] a[s, c], a the step
        # summed over the parameters of group c that site s depends on; ``cold`` (traced, so
        # the cold residual is the same compiled function) ignores X and solves from rest
        X0 = X + jnp.einsum("snkdc,sc->snkd", dX, a)
        r, state = data_residual(z, D, (X0, fr, cold))
        return with_prior(z, r), state

    def jac(z, D, X, fr):
        def f(y):
            r, (Xn, frn, ok) = data_residual(y, D, (X, fr, jnp.asarray(False)))
            return (r, Xn), (frn, ok)

        (r, Xn), (Jc, dX), (frn, ok) = jax.vmap(lambda sd: jax.jvp(f, (z,), (sd,), has_aux=True), in_axes=1, out_axes=((None, None), (1, -1), (None, None)))(jnp.asarray(seeds, z.dtype))
        J = Jc[:, color]
        if dep is not None:
            J = J * jnp.asarray(dep, J.dtype)[jnp.repeat(D["site"], D["disp"].shape[1])]
        if pairs.size:
            J = jnp.concatenate([J, jnp.asarray(J_prior, J.dtype)])
        return with_prior(z, r), J, (Xn, frn, ok), dX

    n_groups = int(seeds.shape[1])

    def state_shapes(z, D):
        return jax.eval_shape(lambda y: data_residual(y, D, None)[1], z)

    return {"trial": jax.jit(trial), "jac": jax.jit(jac), "color": color, "dep": dep, "groups": n_groups, "shapes": state_shapes}


def column_groups(dep: np.ndarray) -> np.ndarray:
    """Group the columns of a Jacobian whose rows of site s are non-zero only where ``dep[s]``
    (S, P) is true: parameters that no site shares get one group, so one forward-mode direction
    (their sum) gives all their columns at once (Curtis, Powell & Reid 1974).  Greedy colouring
    of the column-conflict graph in the natural order, largest degree first and 64 seeded random
    orders, keeping the fewest groups.  Returns the group (P,) of each column."""
    dep = np.asarray(dep, bool)
    P = dep.shape[1]
    conflict = (dep.T.astype(np.int64) @ dep.astype(np.int64)) > 0
    rng = np.random.default_rng(0)
    orders = [np.arange(P), np.argsort(-conflict.sum(axis=1), kind="stable")] + [rng.permutation(P) for _ in range(64)]
    best = None
    for order in orders:
        color = np.full(P, -1)
        for j in order:
            used = set(color[conflict[j] & (color >= 0)].tolist())
            color[j] = next(c for c in range(P) if c not in used)
        if best is None or color.max() < best.max():
            best = color
    return best


def _device_data(data: TrialData) -> dict:
    return {
        "site": jnp.asarray(data.site),
        "disp": jnp.asarray(data.disp),
        "dt": jnp.asarray(data.dt),
        "rate": jnp.asarray(data.rate),
        "force": jnp.asarray(data.force),
        "mask": jnp.asarray(data.mask),
        "sigma": jnp.asarray(data.sigma),
    }


class Problem:
    """A model, packed data and the residual/Jacobian functions in the unconstrained z."""

    def __init__(self, model: Model, data: TrialData, smooth: float = 0.0):
        self.model, self.data = model, data
        self.params = model.params
        self.smooth = float(smooth)
        self.calls = {"residual": 0, "jacobian": 0, "gradient": 0}
        self._mask_idx = np.nonzero(np.asarray(data.mask).ravel() > 0)[0]
        # smoothness pairs (periodic chains in site-angle order)
        pairs = []
        if self.smooth > 0:
            groups: dict[str, list[int]] = {}
            for i, q in enumerate(self.params):
                if q.group:
                    groups.setdefault(q.group, []).append(i)
            ang = getattr(model, "site_angles", None)
            for ids in groups.values():
                if len(ids) < 2:
                    continue
                order = np.argsort(ang[: len(ids)]) if ang is not None and len(ang) == len(ids) else np.arange(len(ids))
                chain = [ids[k] for k in order]
                pairs += [(chain[k], chain[(k + 1) % len(chain)]) for k in range(len(chain) if len(chain) > 2 else 1)]
        self.pairs = np.asarray(pairs, int).reshape(-1, 2)
        self._fns = _compiled(model, self.params, self.pairs, self.smooth)
        self._D = _device_data(data)
        self.loss_fn = lambda z: self._fns["loss"](z, self._D)
        self._n_rows = data.mask.size
        self._zero_state = None

    def _rows(self, r: np.ndarray) -> np.ndarray:
        """Data rows without padding, then the prior rows."""
        return np.concatenate([r[: self._n_rows][self._mask_idx], r[self._n_rows :]])

    @property
    def n_data(self) -> int:
        return int(self._mask_idx.size)

    def z0(self) -> np.ndarray:
        return to_unconstrained(self.params, {q.name: q.init for q in self.params})

    def residual(self, z) -> np.ndarray:
        """r(z) (data rows, then prior rows), every equilibrium solved from rest (cold)."""
        self.calls["residual"] += 1
        if self.warm_capable:  # the trial function with cold = True: one compiled forward for both uses
            self.calls["residual"] -= 1
            return self.cold_state(z)[0]
        return self._rows(np.asarray(self._fns["residual"](jnp.asarray(z), self._D)))

    # -- warm starts -------------------------------------------------------------------------
    # A model with ``curves_state`` (``model.warm_start``) returns its equilibria with the
    # curves.  Levenberg–Marquardt then starts every equilibrium at a trial point z + Δz from the
    # accepted point's equilibria moved by their first-order change dX/dz Δz (the Jacobian call's
    # tangents, which it computes anyway), and the Jacobian at an accepted trial point from the
    # trial's own converged equilibria (no Newton iteration left).  Each solve keeps its cold
    # force scale f_ref, so the curves agree with cold solves to the solver tolerance.  If a
    # warm-started equilibrium does not converge the call is redone cold.
    @property
    def jacobian_directions(self) -> int:
        """Forward-mode directions per Jacobian call (parameter groups, :func:`column_groups`)."""
        return self._fns["groups"]

    @property
    def warm_capable(self) -> bool:
        return self._fns["warm"] is not None

    def cold_state(self, z) -> tuple[np.ndarray, dict]:
        """(r(z), state) from cold solves."""
        w = self._fns["warm"]
        z = np.asarray(z, float)
        if self._zero_state is None:  # placeholders of the state's shapes (ignored when cold)
            Xs, fs, _ = w["shapes"](jnp.asarray(z), self._D)
            X0 = jnp.zeros(Xs.shape, Xs.dtype)
            self._zero_state = (X0, jnp.zeros(fs.shape, fs.dtype), jnp.zeros(Xs.shape + (w["groups"],), Xs.dtype), jnp.zeros((Xs.shape[0], w["groups"]), Xs.dtype))
        X0, f0, dX0, a0 = self._zero_state
        self.calls["residual"] += 1
        r, (X, fr, ok) = w["trial"](jnp.asarray(z), self._D, X0, f0, dX0, a0, jnp.asarray(True))
        return self._rows(np.asarray(r)), {"X": X, "f_ref": fr, "ok": ok, "z": z}

    def residual_warm(self, z, state: dict, dz: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
        """(r(z), state at z) starting every equilibrium from ``state`` (a Jacobian call's state:
        its equilibria plus dX/dz Δz).  Δz = z − state's z, or ``dz``: the step in the
        coordinates the step was linear in (LM's steps in a bounded coordinate near a bound,
        :func:`bounded_step`), where the first-order predictor is consistent."""
        w = self._fns["warm"]
        z = np.asarray(z, float)
        if "dX" in state:
            dz = z - state["z"] if dz is None else np.asarray(dz, float)
            dep = w["dep"] if w["dep"] is not None else np.ones((state["X"].shape[0], dz.size), bool)
            a = (dep * dz[None, :]) @ np.eye(state["dX"].shape[-1])[w["color"]]  # (S, C)
            dX = state["dX"]
        else:
            C = w["groups"]  # (the compiled shape of a Jacobian state's dX)
            a = np.zeros((state["X"].shape[0], C))
            dX = jnp.zeros(state["X"].shape + (C,), state["X"].dtype)
        self.calls["residual"] += 1
        r, (X, fr, ok) = w["trial"](jnp.asarray(z), self._D, state["X"], state["f_ref"], dX, jnp.asarray(a), jnp.asarray(False))
        if not bool(np.all(np.asarray(ok))):
            return self.cold_state(z)
        return self._rows(np.asarray(r)), {"X": X, "f_ref": fr, "ok": ok, "z": z}

    def residual_and_jacobian_warm(self, z, state: dict | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
        """(r(z), ∂r/∂z, state with dX) starting the equilibria from ``state`` (cold if None or
        if ``state`` is not at z)."""
        z = np.asarray(z, float)
        if state is None or not np.array_equal(state["z"], z):
            _, state = self.cold_state(z)
            self.calls["residual"] -= 1  # part of this Jacobian call
        self.calls["jacobian"] += 1
        r, J, (X, fr, ok), dX = self._fns["warm"]["jac"](jnp.asarray(z), self._D, state["X"], state["f_ref"])
        J = np.asarray(J)
        out = {"X": X, "f_ref": fr, "ok": ok, "z": z, "dX": dX}
        return self._rows(np.asarray(r)), np.concatenate([J[: self._n_rows][self._mask_idx], J[self._n_rows :]]), out

    def residual_and_jacobian(self, z) -> tuple[np.ndarray, np.ndarray]:
        """(r(z), ∂r/∂z) from one forward-mode pass (``jax.jacfwd`` through the solves)."""
        self.calls["jacobian"] += 1
        J, r = self._fns["jac"](jnp.asarray(z), self._D)
        J = np.asarray(J)
        return self._rows(np.asarray(r)), np.concatenate([J[: self._n_rows][self._mask_idx], J[self._n_rows :]])

    def jacobian(self, z) -> np.ndarray:
        return self.residual_and_jacobian(z)[1]

    def value_and_grad(self, z):
        """(½‖r‖², ∇) by reverse mode through the solves (one adjoint solve per equilibrium)."""
        self.calls["gradient"] += 1
        v, g = self._fns["vg"](jnp.asarray(z), self._D)
        return float(v), np.asarray(g)

    def physical(self, z) -> dict[str, float]:
        return {k: float(v) for k, v in to_physical(self.params, jnp.asarray(z)).items()}

    def forces(self, z) -> np.ndarray:
        """Predicted forces (T, K) [N] (padded like the data)."""
        return np.asarray(self._fns["pred"](jnp.asarray(z), self._D))


def _progress(msg: str, show: bool) -> None:
    if show:
        print(msg, file=sys.stderr, flush=True)


#: z of a parameter pinned at a bound of its transform: p₀e^(−30) ≈ 1e-13 p₀ ("log"), σ(±30) within
#: 1e-13 of 0 / 1 (the sigmoid transforms)
Z_BOUND = 30.0
#: |z| beyond which a step toward that bound is applied in the transform's bounded coordinate
Z_NEAR = 2.0
#: a pinned component is released when the Newton step of the bounded coordinate away from its
#: bound, (du/dz)(−gᵢ/Aᵢᵢ), exceeds this (u = p/p₀ or σ(z)): below it the sign of gᵢ is round-off
RELEASE_DU = 1e-6
#: ... and the model's decrease of that step (:func:`_release_test`) exceeds PRED_NOISE · cost, and the last
#: accepted step lowered the cost by less than this fraction (the reduced problem has nearly
#: converged: a constraint is dropped only then, not on the way, the active-set rule)
RELEASE_REL_DECREASE = 1e-3
#: gain ratio (actual / Gauss–Newton-predicted decrease) above which an accepted first trial lowers μ
RHO_DECREASE = 0.75
#: μ factor after a rejected trial (μ falls by 10 after a good first trial)
MU_UP = 3.0
#: an uncapped LM step whose predicted decrease is below PRED_STOP · ftol · cost ends the fit
#: before its trial is evaluated (status "ftol": the Gauss–Newton model promises less than the
#: tolerance)
PRED_STOP = 0.1
#: NOISE_REJECTS rejected trials in one iteration whose predicted decrease is below PRED_NOISE ·
#: cost end the fit (status "noise"): the cost is not smooth at that scale (solver tolerances,
#: contact active sets), so the tolerance cannot be reached
PRED_NOISE = 1e-6
NOISE_REJECTS = 3
#: a free component that moved toward one bound in this many consecutive accepted steps, with a
#: relative decrease of the cost below PROBE_REL_DECREASE in the last, is probed at that bound
#: (:func:`levenberg_marquardt`, ``probe``)
PROBE_AFTER = 3
PROBE_REL_DECREASE = 0.1
#: ... and whose last two steps in the bounded coordinate were each at least this fraction of
#: the one before (a component converging to an interior point takes shrinking steps)
PROBE_STEADY = 0.8
#: ... and has covered at least this fraction of its distance to the bound in this run of steps
PROBE_TRAVEL = 0.1
#: iterations of LM on the reduced problem of a probe; it is abandoned while above the cost it
#: started from after PROBE_ITERS_MAX iterations, or when its gap to that cost exceeds PROBE_RATE ×
#: its last decrease (at its pace it would need more iterations than that)
PROBE_ITERS = 15
PROBE_ITERS_MAX = 6
PROBE_RATE = 1.0


def bound_sides(params) -> tuple[np.ndarray, np.ndarray]:
    """Which ends of z are bounds of each parameter's transform: (z → −∞, z → +∞) as bool (P,)
    arrays.  ``"log"``: the lower bound 0 only; ``"bounded"`` / ``"logbounded"``: both."""
    lo = np.ones(len(params), bool)
    hi = np.array([q.transform != "log" for q in params], bool)
    return lo, hi


def _dudz(z: np.ndarray, logistic: np.ndarray) -> np.ndarray:
    """du/dz of the bounded coordinate: e^z ("log"), σ(z)(1 − σ(z)) (the sigmoid transforms)."""
    sig = 1.0 / (1.0 + np.exp(-np.clip(z, -700.0, 700.0)))
    return np.where(logistic, sig * (1.0 - sig), np.exp(np.minimum(z, 700.0)))


def _u(z: np.ndarray, logistic: np.ndarray) -> np.ndarray:
    """The bounded coordinate: u = e^z = p/p₀ ("log"), u = σ(z) (the sigmoid transforms)."""
    return np.where(logistic, 1.0 / (1.0 + np.exp(-np.clip(z, -700.0, 700.0))), np.exp(np.minimum(z, 700.0)))


def _release_test(A: np.ndarray, g: np.ndarray, pinned: np.ndarray, du_dz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""For each pinned component i, the Gauss–Newton step of its bounded coordinate u with the
    free components F re-optimised, and that step's model decrease.

    In u-scaled coordinates (column i × 1/(du/dz)ᵢ: at z = ±Z_BOUND the column is ~1e-13):
    Sᵢ = Aᵢᵢ − A_iF A_FF⁻¹ A_Fi (the Schur complement), g̃ᵢ = gᵢ − A_iF A_FF⁻¹ g_F,
    Δuᵢ = −g̃ᵢ / Sᵢ, gain ½ g̃ᵢ² / Sᵢ.  The diagonal alone (Aᵢᵢ) underestimates both when the
    column is nearly collinear with the free ones (a modulus and a tension that trade off).
    Returns (Δu (P,), gain (P,)), zero where not pinned."""
    P = g.size
    du, gain = np.zeros(P), np.zeros(P)
    free = ~pinned
    s = np.where(pinned, 1.0 / np.maximum(du_dz, 1e-300), 1.0)
    As, gs = A * np.outer(s, s), g * s
    AFF = As[np.ix_(free, free)]
    reg = 1e-12 * max(float(np.max(np.diag(AFF))), 1e-300) if free.any() else 0.0
    for i in np.nonzero(pinned)[0]:
        if free.any():
            a = As[free, i]
            x = np.linalg.solve(AFF + reg * np.eye(AFF.shape[0]), np.stack([a, gs[free]], 1))
            Si = As[i, i] - a @ x[:, 0]
            gi = gs[i] - a @ x[:, 1]
        else:
            Si, gi = As[i, i], gs[i]
        Si = max(Si, 1e-12 * max(As[i, i], 1e-300))
        du[i], gain[i] = -gi / Si, 0.5 * gi * gi / Si
    return du, gain


def _scale_step(J: np.ndarray, r: np.ndarray, S: np.ndarray, min_log: float) -> np.ndarray | None:
    r"""The Gauss–Newton step along the joint scaling of the parameters ``S`` (p_S → λ p_S).

    With j = Σ_{i∈S} ∂r/∂z_i = dr/dλ at λ = 1 (z = ln(p/p₀)), the one-dimensional model
    r(λ) ≈ r + (λ − 1) j gives λ = 1 − jᵀr / jᵀj, exact when the force is homogeneous of degree
    one in p_S (elastic moduli, spring stiffnesses and damping coefficients under a prescribed
    displacement).  Returns Δz (P,) = ln λ on S, or None when S is empty, λ ∉ [1e-3, 1e3] or
    |ln λ| ≤ ``min_log`` (LM's cap on a step, ``max_step``: a scale error LM corrects in one step)."""
    if not S.any():
        return None
    j = J[:, S].sum(axis=1)
    jj = float(j @ j)
    if not (jj > 0.0 and np.isfinite(jj)):
        return None
    lam = 1.0 - float(j @ r) / jj
    if not (1e-3 <= lam <= 1e3) or abs(math.log(lam)) <= min_log:
        return None
    return np.where(S, math.log(lam), 0.0)


def bounded_step(z: np.ndarray, dz: np.ndarray, near: np.ndarray, logistic: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Apply the step Δz to the components ``near`` a bound in the transform's bounded
    coordinate u, to first order: u' = u + (du/dz) Δz, clipped at the bound.

    ``"log"`` (``logistic`` False): u = e^z = p/p₀, u' = u (1 + Δz), bound u = 0.
    Sigmoid transforms: u = σ(z) ∈ (0, 1) (for ``"logbounded"`` the fraction of ln p),
    u' = u + u (1 − u) Δz, bounds 0 and 1.  A u' at or past a bound (within e^(−Z_BOUND)) gives
    z' = ∓Z_BOUND and is flagged.  Returns (z' (P,), at_bound (P,) bool, Δz_lin (P,)): Δz_lin
    is the step the linear model took, (u'_clipped − u)/(du/dz) — Δz where not ``near`` — for
    the predicted decrease and the warm-start predictor; components not ``near`` are z + Δz."""
    z_new = z + dz
    dz_lin = np.array(dz, float)
    at = np.zeros(z.shape, bool)
    tiny = math.exp(-Z_BOUND)
    for i in np.nonzero(near)[0]:
        if logistic[i]:
            u = 1.0 / (1.0 + math.exp(-z[i]))
            un = u + u * (1.0 - u) * dz[i]
            if un <= tiny or un >= 1.0 - tiny:
                z_new[i], at[i] = (-Z_BOUND if un <= tiny else Z_BOUND), True
                dz_lin[i] = ((0.0 if un <= tiny else 1.0) - u) / (u * (1.0 - u))
            else:
                z_new[i] = math.log(un / (1.0 - un))
        else:
            un = math.exp(z[i]) * (1.0 + dz[i])
            if un <= tiny:
                z_new[i], at[i] = -Z_BOUND, True
                dz_lin[i] = -1.0
            else:
                z_new[i] = math.log(un)
    return z_new, at, dz_lin


def levenberg_marquardt(
    prob: Problem,
    z0,
    *,
    max_iter: int = 40,
    mu0: float = 1e-3,
    xtol: float = 1e-6,
    ftol: float = 1e-6,
    max_step: float = 1.0,
    progress: bool = True,
    tag: str = "",
    warm: bool = True,
    joint: bool | str = "auto",
    joint_ratio: float = 2.0,
    pin_bounds: bool = True,
    pinned0=None,
    probe: bool = True,
    scale_step: bool = True,
    abort_above: float | None = None,
    _probed: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    r"""Levenberg–Marquardt with the diag(JᵀJ) (Marquardt) scaling (module docstring).

    Step: (JᵀJ + μ D) Δz = −Jᵀr, D = diag(JᵀJ); each component capped at ``max_step`` (e-folds
    of the unconstrained parameters).  A trial that lowers the cost is accepted, else μ ← 3 μ
    (:data:`MU_UP`; ×10 made the homogeneous LEM fit alternate between a rejected μ and one
    ten times larger, 83 iterations and 126 calls, against 42 and 72 calls — and a lower final
    cost — with ×3) and the step is retried.  On acceptance
    μ ← μ/10 only if the first trial of this iteration was accepted and the gain ratio ρ = (actual decrease) / (the Gauss–Newton model's
    decrease −gᵀΔ − ½ΔᵀJᵀJΔ) exceeds :data:`RHO_DECREASE`; after a rejection, or on a poor
    model, μ stays at the value that worked (LEM per site with bound pinning and ×10 on a
    rejection: 43 → 40 calls, 14 → 7 rejected trials; mass-spring thigh unchanged).  (The plain ×10/÷10 rule
    oscillates, one rejected trial per iteration: mass-spring thigh 106 calls, 33 rejected,
    against 79 and 16 with this rule, at the same final cost; LEM per site 234 against 214.
    Tried and not kept: Nielsen's gain-ratio rule (crept on the thigh fit), ÷3/×2 ("delayed
    gratification"), geodesic acceleration, a trust-region growth of the cap after good capped
    steps (homogeneous LEM 35 → 100 calls), steps linear in p/p₀ for every ``"log"``
    parameter (homogeneous LEM 35 → 181 calls).)  A trial costs one forward
    evaluation (``prob.residual``); the forward-mode Jacobian (``prob.residual_and_jacobian``,
    ≈ 5–8 forward evaluations for 19 parameters) is computed only at accepted points.

    A capped step that is no descent of the model (predicted decrease ≤ 0: the clipping of
    single components broke the coupled LM step) is not evaluated; μ rises.

    Stops: ``xtol`` / ``ftol`` on an accepted step (relative step, relative decrease), unless a
    pinned component is due for release at the new point (then LM goes on); before a
    trial is evaluated, when the uncapped step's model decrease is below :data:`PRED_STOP` ·
    ``ftol`` · cost (a first-order test, as scipy's ``gtol``: the parameters are then exact to
    about √ftol); "noise" after :data:`NOISE_REJECTS` rejected trials in one iteration whose
    model decrease was below :data:`PRED_NOISE` · cost (the cost is not smooth at that scale:
    the LEM's contact active sets and solver tolerances give a ripple of ~3e-6 of the cost,
    and the fit used to spend twelve calls raising μ there); an exact fit (cost 0).

    ``scale_step``: parameters marked ``scale`` (:class:`~tissuejax.identify.base.Param`:
    moduli, stiffnesses, damping coefficients, in which the force is homogeneous of degree one)
    are first rescaled jointly by the Gauss–Newton factor λ (:func:`_scale_step`), when
    |ln λ| > ``max_step`` — a start whose overall stiffness is off by more than LM's cap, which
    capped steps would correct one e-fold at a time.  It is the first trial, uncapped,
    evaluated with its Jacobian (where not ``warm``); a rejected one costs that call and LM
    goes on at the same μ.  The FEM platen fit (one modulus, start 4.4× too stiff): 8 → 2
    calls.  ``info["scale_step"]``: λ and whether it was accepted.

    ``warm`` (models with ``curves_state``): trial points start their equilibria from the
    accepted point's, moved by their first-order change, and the Jacobian at an accepted point
    from the trial's converged equilibria (:class:`Problem`, warm starts).

    ``joint`` (models without warm starts): where a Jacobian call costs about as much as a
    forward call (≤ ``joint_ratio`` × the fastest forward call seen, both timed during the fit:
    the tangent solves reuse the forward's factorisation or active set, e.g. the LEM), each
    trial point is evaluated with its Jacobian in one call, so an accepted trial needs no
    second call; a rejected one wastes the Jacobian part.  Joint trials win when
    t_J (1 − P_accept) < t_F; ``joint_ratio`` = 2 assumes half the trials are accepted (at 1.5
    the LEM, whose ratio is 1.45, flipped between the two with the timing noise: 70 or 110
    calls for the same path).  ``"auto"`` (default) decides from the timings after the first
    iteration; True / False force it.

    ``pin_bounds``: a parameter that runs to a bound of its transform (z → −∞ for ``"log"``,
    z → ±∞ for the sigmoid transforms) creeps there: near the bound p(z) saturates, so each
    step in z moves p less than the Gauss–Newton model predicted (the LEM per-site fit took 85
    iterations, 60 of them for one elasticity walking to 0 and a Prony weight to its upper
    bound).  So a step toward a bound of a component already near it (|z| > :data:`Z_NEAR`)
    is applied in the transform's bounded coordinate (:func:`bounded_step`: p/p₀ or σ(z),
    linearly, clipped at the bound), uncapped, and its step system is solved in u-scaled
    columns; a rejected trial raises μ as any other (a
    retry of the plain step at the same μ was tried: in the LEM fit it was always rejected
    too, 12 wasted calls).  A component an accepted trial put at its bound is pinned there:
    z = ±:data:`Z_BOUND`, it leaves the step (the reduced system is solved) and the ``xtol``
    norms.  It is released, and moves freely again, when the gradient turns away from the
    bound (:func:`_release_test`, the Schur complement over the free components): its Newton
    step in u away from the bound must exceed :data:`RELEASE_DU` (below it the sign is
    round-off), promise more than :data:`PRED_NOISE` · cost, and the last accepted step must
    have lowered the cost by less than :data:`RELEASE_REL_DECREASE` (the active-set rule: a
    bound is dropped once the reduced problem has nearly converged, not on the way — at the
    start of a probe every pinned component looked releasable).  ``info["pinned"]`` lists the
    parameters pinned at the end with their side (−1 lower, +1 upper).

    ``probe`` (with ``pin_bounds``): a parameter whose optimum is at a bound it approaches
    along a curved valley (the homogeneous LEM: the elasticity goes to 0 while the tension
    takes over the load, 25 iterations of ~0.05 in z each) creeps there for tens of
    iterations before |z| > :data:`Z_NEAR`.  A free component that moved toward one bound in
    :data:`PROBE_AFTER` consecutive accepted steps, with steps of its bounded coordinate that
    do not shrink (≥ :data:`PROBE_STEADY` × the one before, twice), after covering
    :data:`PROBE_TRAVEL` of its distance to the bound, while the fit's relative decrease is
    below :data:`PROBE_REL_DECREASE`, is probed once: LM (recursively, without the scale
    step) solves the reduced problem with it pinned at that bound, from the current point.  The
    probe is abandoned when its cost, still above the one it started from, falls by less than
    its gap to it over :data:`PROBE_RATE` (or after :data:`PROBE_ITERS_MAX` iterations);
    otherwise, once below, it runs to convergence (≤ :data:`PROBE_ITERS` iterations; probes
    nested in it allowed, each component probed once) and is adopted.  An adopted probe that
    converged ends the fit (its release tests ran at that point); one stopped by its budget
    hands its point back to the main iteration.  Homogeneous LEM: 70 → 32 calls, per-site
    LEM 43 → 15, both ending below scipy's cost; the mass-spring and FEM thigh fits do not
    probe (:data:`PROBE_STEADY` 0.95 instead of 0.8 gave the homogeneous LEM a false probe of
    a Prony weight and 44–48 calls).  ``info["probes"]``:
    each probe's parameters, iterations, cost, status and whether it was adopted.

    ``pinned0``: (P,) sides (−1, 0, +1) of components that start pinned at a bound of their
    transform (the probes use it; a ``ValueError`` names a side the transform does not have)."""
    if joint not in (True, False, "auto"):
        raise ValueError(f"joint must be True, False or 'auto', got {joint!r}")
    z = np.array(z0, float)  # a copy: pinned0 sets components in place
    warm = warm and prob.warm_capable
    state = None
    t_fwd, t_jac = [], []  # wall times of forward-only and Jacobian calls [s]

    def jac_call(zz):
        t = time.perf_counter()
        out = prob.residual_and_jacobian(zz)
        t_jac.append(time.perf_counter() - t)
        return out

    def fwd_call(zz):
        t = time.perf_counter()
        out = prob.residual(zz)
        t_fwd.append(time.perf_counter() - t)
        return out

    def use_joint() -> bool:
        if warm or joint is False:
            return False
        if joint is True:
            return True
        # the first call of each kind may include compilation: decide on the fastest seen
        return len(t_fwd) >= 1 and len(t_jac) >= 2 and min(t_jac) <= joint_ratio * min(t_fwd)

    P = z.size
    lo_side, hi_side = bound_sides(prob.params) if pin_bounds else (np.zeros(P, bool), np.zeros(P, bool))
    logistic = np.array([q.transform != "log" for q in prob.params], bool)
    side = np.zeros(P) if pinned0 is None else np.sign(np.asarray(pinned0, float))  # pinned components: the bound they sit at (−1: z → −∞, +1: z → +∞)
    if side.shape != (P,) or not np.all(np.isfinite(side)) or np.any((side > 0) & ~hi_side) or np.any((side < 0) & ~lo_side):
        raise ValueError(f"pinned0 must be {P} sides in {{−1, 0, +1}} (a bound each parameter's transform has; 'log' has only −1), with pin_bounds=True; got {pinned0!r}")
    pinned = side != 0
    z[pinned] = side[pinned] * Z_BOUND
    bound_trials = releases = 0
    probe = probe and pin_bounds
    scale_mask = np.array([bool(getattr(q, "scale", False)) for q in prob.params], bool)
    scale_info: dict = {}
    creep = np.zeros(P, int)  # consecutive accepted steps of each component toward one bound side
    creep_dir = np.zeros(P)  # the side of those steps (−1 / +1)
    du_prev = np.zeros(P)  # the last accepted step of each component's bounded coordinate u
    dist0 = np.ones(P)  # distance of u to the bound crept toward where the current run began
    steady = np.zeros(P, int)  # consecutive accepted steps of u at least PROBE_STEADY × the one before
    probed = np.zeros(P, bool) if _probed is None else _probed.copy()  # components already probed at their bound (once per fit, probes included)
    probes = []
    if warm:
        r, J, state = prob.residual_and_jacobian_warm(z)
    else:
        r, J = jac_call(z)
    f = 0.5 * float(r @ r)
    if not np.isfinite(f):
        raise FloatingPointError("the residual at the start point is not finite; check the start values and the recording")
    mu = mu0
    hist = [f]
    t_start = time.perf_counter()
    elapsed = [0.0]  # wall time [s] at which each cost in ``hist`` was reached (after the start point)
    status = "max_iter"
    rejected = 0
    joint_used = False
    rel_dec = math.inf  # the last accepted step's relative decrease
    _progress(f"  {tag}LM   0: cost {f:.6e}", progress)
    for it in range(max_iter):
        if f == 0.0:  # an exact fit: nothing can lower the cost
            status = "ftol"
            break
        A = J.T @ J
        g = J.T @ r
        # release a pinned parameter whose descent direction points away from its bound
        # (:func:`_release_test`: its Newton step in u with the free ones re-optimised must
        # exceed RELEASE_DU — at z = ±30 the column is ~1e-13 and the sign of gᵢ alone is
        # round-off — and promise more than the cost's noise), once the reduced problem has
        # nearly converged
        du_dz = _dudz(z, logistic)
        du_newton, gain = _release_test(A, g, pinned, du_dz)
        release = pinned & (du_newton * side < -RELEASE_DU) & (gain > PRED_NOISE * f) & (rel_dec < RELEASE_REL_DECREASE)
        releases += int(release.sum())
        pinned &= ~release
        side[~pinned] = 0.0
        free = ~pinned
        if not free.any():
            status = "all_at_bounds"
            break
        near = free & ((lo_side & (z < -Z_NEAR)) | (hi_side & (z > Z_NEAR)))
        # the step system of a component near its bound in its bounded coordinate u (columns
        # scaled by 1/(du/dz)): the same LM step in exact arithmetic, but a column of ~1e-13 (a
        # component just released at z = ±Z_BOUND) is not damped to nothing by the floor on D
        sc = np.where(near, 1.0 / np.maximum(du_dz, 1e-300), 1.0)[free]
        Af, gf = A[np.ix_(free, free)] * np.outer(sc, sc), g[free] * sc
        D = np.diag(np.maximum(np.diag(Af), 1e-12 * max(np.max(np.diag(Af)), 1e-300)))
        accepted = False
        rejected_here = noisy = evals = 0
        scale_trial = _scale_step(J, r, free & scale_mask, max_step) if (it == 0 and scale_step) else None
        if scale_trial is not None:
            scale_info["lambda"] = float(np.exp(scale_trial[np.argmax(np.abs(scale_trial))]))  # ln λ on the scale parameters, 0 elsewhere
        for _ in range(40):
            if evals >= 13:
                break
            if scale_trial is not None:
                # the first trial of a fit: all scale parameters × λ (docstring), uncapped
                raw = step = scale_trial
            else:
                try:
                    raw = np.zeros(P)
                    raw[free] = -sc * np.linalg.solve(Af + mu * D, gf)
                except np.linalg.LinAlgError:
                    mu *= 10
                    continue
                # cap each component in the unconstrained space (|Δz_i| ≤ max_step e-folds): a
                # parameter running off to a bound (a vanishing damping) must not freeze the others
                step = np.clip(raw, -max_step, max_step)
            if scale_trial is not None:
                z_try, at, dz_lin = z + step, np.zeros(P, bool), step
            elif near.any():
                z_try, at, dz_lin = bounded_step(z, np.where(near, raw, step), near, logistic)
                bound_trials += 1
            else:
                z_try, at, dz_lin = z + step, np.zeros(P, bool), step
            pred = -(g @ dz_lin + 0.5 * dz_lin @ (A @ dz_lin))  # the Gauss–Newton model's decrease
            # converged when the uncapped LM step's model decrease is below the tolerance
            # (a component clipped at its bound is constrained, not capped: it does not count):
            # checked before the trial is evaluated (a rejected trial would end the fit the same way)
            tiny_pred = bool(scale_trial is None and np.all((step == raw) | near) and 0.0 <= pred < PRED_STOP * ftol * f)
            if tiny_pred:
                break
            if pred <= 0.0 and scale_trial is None:
                # the capped step is no descent of the model (the clipping broke the coupled LM
                # step): not worth a call, raise μ
                mu *= MU_UP
                continue
            evals += 1
            J_try = None
            if warm:
                r_try, st_try = prob.residual_warm(z_try, state, dz=dz_lin)
            elif use_joint() or (scale_trial is not None and joint is not False):
                # (the scale trial is exact for a homogeneous model, so it is evaluated with its
                # Jacobian before the timings have decided)
                r_try, J_try = jac_call(z_try)
                joint_used = True
            else:
                r_try = fwd_call(z_try)
            f_try = 0.5 * float(r_try @ r_try)
            if np.isfinite(f_try) and f_try < f:
                if warm:
                    r_try, J_try, st_try = prob.residual_and_jacobian_warm(z_try, st_try)
                elif J_try is None:
                    r_try, J_try = jac_call(z_try)
                if np.all(np.isfinite(J_try)) and np.all(np.isfinite(r_try)):
                    rho = (f - f_try) / pred if pred > 0 else 0.0
                    if scale_trial is not None:
                        scale_info["accepted"] = True
                    elif rejected_here == 0 and rho > RHO_DECREASE:  # no decrease of μ right after an increase, nor on a poor model (docstring)
                        mu = max(mu / 10, 1e-12)
                    accepted = True
                    break
            rejected += 1
            if scale_trial is not None:  # the scale trial failed: the LM step, at the same μ
                scale_trial = None
                scale_info["accepted"] = False
                continue
            noisy += int(0.0 <= pred < PRED_NOISE * f)
            rejected_here += 1
            if tiny_pred or noisy >= NOISE_REJECTS:  # the model promises less than the tolerance, or than the cost's noise: converged
                break
            mu *= MU_UP
        if not accepted:
            status = "ftol" if tiny_pred else ("noise" if noisy >= NOISE_REJECTS else "no_decrease")
            break
        pinned |= at
        side[at] = np.sign(z_try[at])
        step = z_try - z
        # creeping toward a bound: count consecutive accepted moves of each free component
        # toward one of its bound sides
        d = np.sign(step) * (((step < 0) & lo_side) | ((step > 0) & hi_side))
        creep = np.where((d != 0) & (d == creep_dir), creep + 1, (d != 0).astype(int))
        creep_dir = d
        du = _u(z_try, logistic) - _u(z, logistic)
        # steps of u that do not shrink (a component converging to an interior point takes
        # geometrically shrinking steps): the count of consecutive ones
        steady = np.where((np.abs(du) >= PROBE_STEADY * np.abs(du_prev)) & (du_prev != 0), steady + 1, 0)
        du_prev = du
        u_new = _u(z_try, logistic)
        dist = np.where(creep_dir > 0, 1.0 - u_new, u_new)  # to the bound crept toward, in u
        dist0 = np.where(creep == 1, dist + np.abs(du), dist0)  # the distance where this run of steps began
        rel_dec = (f - f_try) / max(f, 1e-300)
        rel_step = np.linalg.norm(step[~pinned]) / max(np.linalg.norm(z_try[~pinned]), 1.0)
        z, r, f, J = z_try, r_try, f_try, J_try
        state = st_try if warm else None
        hist.append(f)
        elapsed.append(time.perf_counter() - t_start)
        _progress(f"  {tag}LM {it + 1:3d}: cost {f:.6e}  rel. decrease {rel_dec:.2e}  step {rel_step:.2e}  mu {mu:.1e}", progress)
        if rel_step < xtol or rel_dec < ftol:
            # converged, unless a pinned component is now due for release (checked here: the
            # next iteration's test would not run)
            pend = pinned.copy()
            if pend.any():
                du_n, gn = _release_test(J.T @ J, J.T @ r, pinned, _dudz(z, logistic))
                pend &= (du_n * side < -RELEASE_DU) & (gn > PRED_NOISE * f)
            if not pend.any():
                status = "xtol" if rel_step < xtol else "ftol"
                break
        if abort_above is not None and f >= abort_above and (it + 1 >= PROBE_ITERS_MAX or (it >= 1 and f - abort_above > PROBE_RATE * (hist[-2] - f))):
            status = "aborted"  # a probe that, at its pace, will not get below the cost it started from
            break
        cand = ~pinned & ~probed & (creep >= PROBE_AFTER) & (steady >= PROBE_AFTER - 1) & (dist <= (1.0 - PROBE_TRAVEL) * dist0) & (rel_dec < PROBE_REL_DECREASE)
        if probe and cand.any():
            # probe the bound (docstring): the reduced problem with the creeping components
            # pinned at the side they creep toward, solved from here by LM without probes
            p0 = side.copy()
            p0[cand] = creep_dir[cand]
            probed |= cand
            names = [prob.params[i].name for i in np.nonzero(cand)[0]]
            _progress(f"  {tag}LM probe: {', '.join(names)} at the bound", progress)
            t_p = time.perf_counter() - t_start
            zp, ip = levenberg_marquardt(
                prob,
                z,
                max_iter=PROBE_ITERS,
                mu0=mu0,
                xtol=xtol,
                ftol=ftol,
                max_step=max_step,
                progress=progress,
                tag=tag + "probe ",
                warm=warm,
                joint=use_joint() if joint == "auto" else joint,
                joint_ratio=joint_ratio,
                pin_bounds=True,
                pinned0=p0,
                probe=True,
                scale_step=False,
                abort_above=f,
                _probed=probed,
            )
            rejected += ip["rejected_trials"]
            bound_trials += ip["bound_trials"]
            releases += ip["releases"]
            joint_used |= ip["joint_trials"]
            adopted = ip["cost"] < f
            probes.append({"params": names, "iterations": ip["iterations"], "cost": ip["cost"], "status": ip["status"], "adopted": adopted})
            if adopted:
                for c, t in zip(ip["history"], ip["elapsed"]):
                    if c < hist[-1]:
                        hist.append(c)
                        elapsed.append(t_p + t)
                z, r, J, f, mu = zp, ip["r"], ip["J"], ip["cost"], ip["mu"]
                side = ip["side"].copy()
                pinned = side != 0
                state = ip["state"]
                if ip["status"] in ("ftol", "xtol", "noise"):
                    # converged, its releases (and further probes) checked at that point: the
                    # main iteration would repeat its last iteration
                    status = ip["status"]
                    break
                # otherwise the main iteration goes on from the probe's point
    return z, {
        "method": "lm",
        "iterations": len(hist) - 1,
        "cost": f,
        "status": status,
        "history": hist,
        "elapsed": elapsed,
        "J": J,
        "r": r,
        "rejected_trials": rejected,
        "joint_trials": joint_used,
        "pinned": [(prob.params[i].name, int(side[i])) for i in np.nonzero(pinned)[0]],
        "bound_trials": bound_trials,
        "releases": releases,
        "probes": probes,
        "scale_step": scale_info,
        "side": side,
        "mu": mu,
        "state": state,
    }


def adam_lbfgs(prob: Problem, z0, *, adam_steps: int = 30, lbfgs_steps: int = 40, lr: float = 0.05, gtol: float = 1e-8, progress: bool = True, tag: str = "") -> tuple[np.ndarray, dict]:
    """optax Adam (``adam_steps``) then optax L-BFGS with a zoom line search (module docstring)."""
    import optax

    z = jnp.asarray(z0, float)
    hist = []
    adam = optax.adam(lr)
    st = adam.init(z)
    for k in range(adam_steps):
        v, g = prob.value_and_grad(z)
        hist.append(v)
        upd, st = adam.update(jnp.asarray(g), st, z)
        z = optax.apply_updates(z, upd)
        if k % 5 == 0:
            _progress(f"  {tag}Adam {k:3d}: cost {v:.6e}", progress)
    lb = optax.lbfgs()
    st = lb.init(z)
    vg = optax.value_and_grad_from_state(prob.loss_fn)

    @jax.jit
    def lstep(z, st):
        v, g = vg(z, state=st)
        upd, st = lb.update(g, st, z, value=v, grad=g, value_fn=prob.loss_fn)
        return optax.apply_updates(z, upd), st, v, g

    status = "max_iter"
    for k in range(lbfgs_steps):
        z_new, st, v, g = lstep(z, st)
        prob.calls["gradient"] += 1
        hist.append(float(v))
        gn = float(jnp.linalg.norm(g))
        if k % 5 == 0:
            _progress(f"  {tag}L-BFGS {k:3d}: cost {float(v):.6e}  |grad| {gn:.2e}", progress)
        if not np.all(np.isfinite(np.asarray(z_new))):
            status = "non_finite"
            break
        if gn < gtol * max(1.0, abs(float(v))) or (len(hist) > 3 and abs(hist[-2] - hist[-1]) <= 1e-12 * abs(hist[-1])):
            z = z_new
            status = "converged"
            break
        z = z_new
    r = prob.residual(z)
    return np.asarray(z), {"method": "adam-lbfgs", "iterations": len(hist), "cost": 0.5 * float(r @ r), "status": status, "history": hist, "r": r}


@dataclasses.dataclass
class FitResult:
    """Everything a fit produced (see :mod:`tissuejax.identify.report`)."""

    model: Model
    problem: Problem
    z: np.ndarray
    values: dict
    info: dict
    wall_s: float
    compile_s: float
    starts: list
    recording: Recording


def fit(
    rec: Recording,
    model: str | Model = "mass-spring",
    *,
    method: str = "lm",
    starts: int = 1,
    spread: float = 0.5,
    smooth: float = 0.0,
    max_iter: int = 40,
    seed: int = 0,
    progress: bool = True,
    sigma: float | None = None,
    init: Mapping[str, float] | None = None,
    model_options: Mapping[str, Any] | None = None,
    adam_steps: int = 30,
    lbfgs_steps: int = 40,
) -> FitResult:
    """Fit ``model`` (a registered name or a :class:`Model`) to ``rec``.

    ``starts`` > 1 adds random starts z₀ + N(0, spread²) in the unconstrained space and keeps
    the best; ``smooth`` is γ of the smoothness prior; ``init`` overrides start values
    (physical units).  Returns a :class:`FitResult`."""
    require_x64("parameter identification")
    t_all = time.perf_counter()
    m = make_model(model, rec, **dict(model_options or {})) if isinstance(model, str) else model
    data = pack(rec, sigma)
    prob = Problem(m, data, smooth=smooth)
    z0 = prob.z0()
    if init:
        vals = {q.name: q.init for q in m.params}
        unknown = set(init) - set(vals)
        if unknown:
            raise KeyError(f"unknown start value(s) {sorted(unknown)}; the parameters are {list(vals)}")
        vals.update(init)
        z0 = to_unconstrained(m.params, vals)
    _progress(f"fitting {m.name} ({len(m.params)} parameters, {prob.n_data} samples, {len(rec.sites)} sites) with {method}; compiling...", progress)
    t0 = time.perf_counter()
    if method == "lm" and prob.warm_capable:
        prob.residual_warm(z0, prob.residual_and_jacobian_warm(z0)[2])
    elif method == "lm":
        prob.residual_and_jacobian(z0)
    else:
        prob.value_and_grad(z0)
    compile_s = time.perf_counter() - t0  # first call: compilation + one evaluation (the LM start reuses nothing of it)
    rng = np.random.default_rng(seed)
    best = None
    runs = []
    for k in range(max(1, starts)):
        zs = z0 if k == 0 else z0 + spread * rng.standard_normal(z0.shape)
        tag = f"[start {k + 1}/{starts}] " if starts > 1 else ""
        try:
            if method == "lm":
                z, info = levenberg_marquardt(prob, zs, max_iter=max_iter, progress=progress, tag=tag)
            elif method == "adam-lbfgs":
                z, info = adam_lbfgs(prob, zs, adam_steps=adam_steps, lbfgs_steps=lbfgs_steps, progress=progress, tag=tag)
            else:
                raise ValueError(f"unknown method {method!r}; use 'lm' or 'adam-lbfgs'")
        except FloatingPointError as err:
            _progress(f"  {tag}start failed: {err}", progress)
            runs.append({"start": k, "cost": None, "status": "failed"})
            continue
        runs.append({"start": k, "cost": info["cost"], "status": info["status"], "iterations": info["iterations"]})
        if best is None or info["cost"] < best[1]["cost"]:
            best = (z, info)
    if best is None:
        raise FloatingPointError("every start failed; give better start values (--init) or check the recording")
    z, info = best
    if "J" not in info:
        info["J"] = prob.jacobian(z)
    wall = time.perf_counter() - t_all
    return FitResult(model=m, problem=prob, z=z, values=prob.physical(z), info=info, wall_s=wall, compile_s=compile_s, starts=runs, recording=rec)
