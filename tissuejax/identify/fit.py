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
  the re-parametrisation); stop on a relative step < ``xtol`` or relative decrease < ``ftol``.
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

from ..recording import Recording
from .models import Model, make_model, to_physical, to_unconstrained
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

        (r, Xn), (Jc, dX), (frn, ok) = jax.vmap(lambda sd: jax.jvp(f, (z,), (sd,), has_aux=True), in_axes=1,
                                               out_axes=((None, None), (1, -1), (None, None)))(jnp.asarray(seeds, z.dtype))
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
    return {"site": jnp.asarray(data.site), "disp": jnp.asarray(data.disp), "dt": jnp.asarray(data.dt), "rate": jnp.asarray(data.rate),
            "force": jnp.asarray(data.force), "mask": jnp.asarray(data.mask), "sigma": jnp.asarray(data.sigma)}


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
        return np.concatenate([r[: self._n_rows][self._mask_idx], r[self._n_rows:]])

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
        return self._rows(np.asarray(r)), np.concatenate([J[: self._n_rows][self._mask_idx], J[self._n_rows:]]), out

    def residual_and_jacobian(self, z) -> tuple[np.ndarray, np.ndarray]:
        """(r(z), ∂r/∂z) from one forward-mode pass (``jax.jacfwd`` through the solves)."""
        self.calls["jacobian"] += 1
        J, r = self._fns["jac"](jnp.asarray(z), self._D)
        J = np.asarray(J)
        return self._rows(np.asarray(r)), np.concatenate([J[: self._n_rows][self._mask_idx], J[self._n_rows:]])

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
#: gain ratio (actual / Gauss–Newton-predicted decrease) above which an accepted first trial lowers μ
RHO_DECREASE = 0.75
#: μ factor after a rejected trial (μ falls by 10 after a good first trial)
MU_UP = 3.0
#: a rejected uncapped trial whose predicted decrease is below PRED_STOP · ftol · cost ends the fit
#: (status "ftol": the Gauss–Newton model itself promises less than the tolerance)
PRED_STOP = 0.1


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


def levenberg_marquardt(prob: Problem, z0, *, max_iter: int = 40, mu0: float = 1e-3, xtol: float = 1e-6, ftol: float = 1e-6,
                        max_step: float = 1.0, progress: bool = True, tag: str = "", warm: bool = True,
                        joint: bool | str = "auto", joint_ratio: float = 1.5, pin_bounds: bool = True) -> tuple[np.ndarray, dict]:
    r"""Levenberg–Marquardt with the diag(JᵀJ) (Marquardt) scaling (module docstring).

    Step: (JᵀJ + μ D) Δz = −Jᵀr, D = diag(JᵀJ); each component capped at ``max_step`` (e-folds
    of the unconstrained parameters).  A trial that lowers the cost is accepted, else μ ← 3 μ
    (:data:`MU_UP`; ×10 made the homogeneous LEM fit alternate between a rejected μ and one
    ten times larger, 83 iterations and 126 calls, against 42 and 72 calls — and a lower final
    cost — with ×3) and the step is retried; a rejected trial whose (uncapped) model decrease
    is below :data:`PRED_STOP` · ``ftol`` · cost ends the fit as converged.  On acceptance
    μ ← μ/10 only if the first trial of this iteration was accepted and the gain ratio ρ = (actual decrease) / (the Gauss–Newton model's
    decrease −gᵀΔ − ½ΔᵀJᵀJΔ) exceeds :data:`RHO_DECREASE`; after a rejection, or on a poor
    model, μ stays at the value that worked (LEM per site with bound pinning and ×10 on a
    rejection: 43 → 40 calls, 14 → 7 rejected trials; mass-spring thigh unchanged).  (The plain ×10/÷10 rule
    oscillates, one rejected trial per iteration: mass-spring thigh 106 calls, 33 rejected,
    against 79 and 16 with this rule, at the same final cost; LEM per site 234 against 214.
    Tried and not kept: Nielsen's gain-ratio rule (crept on the thigh fit), ÷3/×2 ("delayed
    gratification"), geodesic acceleration.)  A trial costs one forward
    evaluation (``prob.residual``); the forward-mode Jacobian (``prob.residual_and_jacobian``,
    ≈ 5–8 forward evaluations for 19 parameters) is computed only at accepted points.

    ``warm`` (models with ``curves_state``): trial points start their equilibria from the
    accepted point's, moved by their first-order change, and the Jacobian at an accepted point
    from the trial's converged equilibria (:class:`Problem`, warm starts).

    ``joint`` (models without warm starts): where a Jacobian call costs about as much as a
    forward call (≤ ``joint_ratio`` × the fastest forward call seen, both timed during the fit:
    the tangent solves reuse the forward's factorisation or active set, e.g. the LEM), each
    trial point is evaluated with its Jacobian in one call, so an accepted trial needs no
    second call; a rejected one wastes the Jacobian part.  ``"auto"`` (default) decides from
    the timings after the first iteration; True / False force it.

    ``pin_bounds``: a parameter that runs to a bound of its transform (z → −∞ for ``"log"``,
    z → ±∞ for the sigmoid transforms) creeps there: near the bound p(z) saturates, so each
    step in z moves p less than the Gauss–Newton model predicted (the LEM per-site fit took 85
    iterations, 60 of them for one elasticity walking to 0 and a Prony weight to its upper
    bound).  So a step toward a bound of a component already near it (|z| > :data:`Z_NEAR`)
    is applied in the transform's bounded coordinate (:func:`bounded_step`: p/p₀ or σ(z),
    linearly, clipped at the bound), uncapped; a rejected trial raises μ as any other (a
    retry of the plain step at the same μ was tried: in the LEM fit it was always rejected
    too, 12 wasted calls).  A component an accepted trial put at its bound is pinned there:
    z = ±:data:`Z_BOUND`, it leaves the step (the reduced system is solved) and the ``xtol``
    norms.  It is released, and moves freely again, when the gradient turns away from the
    bound: the KKT sign of (Jᵀr)ᵢ, once the bounded coordinate's Newton step away from the
    bound exceeds :data:`RELEASE_DU` (below it the sign is round-off).  ``info["pinned"]`` lists the parameters pinned at
    the end with their side (−1 lower, +1 upper)."""
    if joint not in (True, False, "auto"):
        raise ValueError(f"joint must be True, False or 'auto', got {joint!r}")
    z = np.asarray(z0, float)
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
    pinned = np.zeros(P, bool)
    side = np.zeros(P)  # pinned components: the bound they sit at (−1: z → −∞, +1: z → +∞)
    bound_trials = releases = 0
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
    _progress(f"  {tag}LM   0: cost {f:.6e}", progress)
    for it in range(max_iter):
        A = J.T @ J
        g = J.T @ r
        # release a pinned parameter whose descent direction −gᵢ points away from its bound
        # (the Newton step of the bounded coordinate u away from the bound, (du/dz)(−gᵢ/Aᵢᵢ), must
        # exceed RELEASE_DU: at z = ±30 the column is ~1e-13 and the sign of gᵢ alone is round-off)
        du_dz = _dudz(z, logistic)
        du_newton = -du_dz * g / np.maximum(np.diag(A), 1e-300)
        release = pinned & (du_newton * side < -RELEASE_DU)
        releases += int(release.sum())
        pinned &= ~release
        side[~pinned] = 0.0
        free = ~pinned
        if not free.any():
            status = "all_at_bounds"
            break
        Af, gf = A[np.ix_(free, free)], g[free]
        D = np.diag(np.maximum(np.diag(Af), 1e-12 * max(np.max(np.diag(Af)), 1e-300)))
        accepted = False
        rejected_here = 0
        for _ in range(12):
            try:
                raw = np.zeros(P)
                raw[free] = -np.linalg.solve(Af + mu * D, gf)
            except np.linalg.LinAlgError:
                mu *= 10
                continue
            # cap each component in the unconstrained space (|Δz_i| ≤ max_step e-folds): a
            # parameter running off to a bound (a vanishing damping) must not freeze the others
            step = np.clip(raw, -max_step, max_step)
            near = free & ((lo_side & (z < -Z_NEAR)) | (hi_side & (z > Z_NEAR)))
            if near.any():
                z_try, at, dz_lin = bounded_step(z, np.where(near, raw, step), near, logistic)
                bound_trials += 1
            else:
                z_try, at, dz_lin = z + step, np.zeros(P, bool), step
            J_try = None
            if warm:
                r_try, st_try = prob.residual_warm(z_try, state, dz=dz_lin)
            elif use_joint():
                r_try, J_try = jac_call(z_try)
                joint_used = True
            else:
                r_try = fwd_call(z_try)
            f_try = 0.5 * float(r_try @ r_try)
            pred = -(g @ dz_lin + 0.5 * dz_lin @ (A @ dz_lin))  # the Gauss–Newton model's decrease
            # converged when the uncapped LM step's model decrease is below the tolerance
            tiny_pred = bool(np.all(dz_lin == raw) and 0.0 <= pred < PRED_STOP * ftol * f)
            if np.isfinite(f_try) and f_try < f:
                if warm:
                    r_try, J_try, st_try = prob.residual_and_jacobian_warm(z_try, st_try)
                elif J_try is None:
                    r_try, J_try = jac_call(z_try)
                if np.all(np.isfinite(J_try)) and np.all(np.isfinite(r_try)):
                    rho = (f - f_try) / pred if pred > 0 else 0.0
                    if rejected_here == 0 and rho > RHO_DECREASE:  # no decrease of μ right after an increase, nor on a poor model (docstring)
                        mu = max(mu / 10, 1e-12)
                    accepted = True
                    break
            rejected += 1
            rejected_here += 1
            if tiny_pred:  # the model itself promises less than the tolerance: converged
                break
            mu *= MU_UP
        if not accepted:
            status = "ftol" if tiny_pred else "no_decrease"
            break
        pinned |= at
        side[at] = np.sign(z_try[at])
        step = z_try - z
        rel_dec = (f - f_try) / max(f, 1e-300)
        rel_step = np.linalg.norm(step[~pinned]) / max(np.linalg.norm(z_try[~pinned]), 1.0)
        z, r, f, J = z_try, r_try, f_try, J_try
        state = st_try if warm else None
        hist.append(f)
        elapsed.append(time.perf_counter() - t_start)
        _progress(f"  {tag}LM {it + 1:3d}: cost {f:.6e}  rel. decrease {rel_dec:.2e}  step {rel_step:.2e}  mu {mu:.1e}", progress)
        if rel_step < xtol:
            status = "xtol"
            break
        if rel_dec < ftol:
            status = "ftol"
            break
    return z, {"method": "lm", "iterations": len(hist) - 1, "cost": f, "status": status, "history": hist, "elapsed": elapsed, "J": J, "r": r, "rejected_trials": rejected,
                "joint_trials": joint_used, "pinned": [(prob.params[i].name, int(side[i])) for i in np.nonzero(pinned)[0]], "bound_trials": bound_trials, "releases": releases}


def adam_lbfgs(prob: Problem, z0, *, adam_steps: int = 30, lbfgs_steps: int = 40, lr: float = 0.05, gtol: float = 1e-8,
               progress: bool = True, tag: str = "") -> tuple[np.ndarray, dict]:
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


def fit(rec: Recording, model: str | Model = "mass-spring", *, method: str = "lm", starts: int = 1, spread: float = 0.5,
        smooth: float = 0.0, max_iter: int = 40, seed: int = 0, progress: bool = True, sigma: float | None = None,
        init: Mapping[str, float] | None = None, model_options: Mapping[str, Any] | None = None,
        adam_steps: int = 30, lbfgs_steps: int = 40) -> FitResult:
    """Fit ``model`` (a registered name or a :class:`Model`) to ``rec``.

    ``starts`` > 1 adds random starts z₀ + N(0, spread²) in the unconstrained space and keeps
    the best; ``smooth`` is γ of the smoothness prior; ``init`` overrides start values
    (physical units).  Returns a :class:`FitResult`."""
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
