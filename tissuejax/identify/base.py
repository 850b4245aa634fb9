r"""The forward-model interface of parameter identification, shared by every model
(:mod:`.models`: mass-spring thigh and FEM; :mod:`.lem_model`: the LEM) and by :mod:`.fit`.

Every model turns a :class:`~tissuejax.identify.recording.Recording` into

* ``params``: a tuple of :class:`Param` (name, SI unit, start value, bounds, re-parametrisation);
* ``grid`` (S, n_d): for each site a depth grid 0 = δ_0 < … < δ_{n_d−1} = the deepest recorded
  displacement at that site [m] (:func:`depth_grids`);
* ``curves(p) -> (F_e (S, n_d) [N], C (S, n_d) [N·s/m] or None)``: the static force–depth curve
  of every site from equilibrium solves at the grid depths (pure JAX; ``jax.jvp``/``jax.grad``
  go through the solves by implicit differentiation) and, for the mass-spring model, the
  probe-level damping coefficient;
* ``viscosity``: ``"none"``, ``"damping"`` (F = F_e + C δ̇) or ``"qlv"`` (Prony QLV, parameters
  ``g1, tau1, …`` from :func:`prony_params`).

:func:`tissuejax.identify.fit.predict` interpolates F_e in δ to every sample and applies the rate
model; the force is clipped at 0 (a probe cannot pull on the tissue: contact is lost).
The models are looked up by name in :mod:`.registry`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import ModelError
from .recording import Recording, RecordingError

__all__ = ["Param", "Model", "ModelError", "to_physical", "to_unconstrained", "prony_params", "depth_grids", "thigh_args", "max_time_span", "site_moduli_dependence"]


@dataclasses.dataclass(frozen=True)
class Param:
    """One fitted parameter.  ``transform``: ``"log"`` p = p₀ e^z (positive, unbounded above);
    ``"bounded"`` p = lo + (hi − lo) σ(z); ``"logbounded"`` ln p = ln lo + (ln hi − ln lo) σ(z).
    ``group``: parameters of one group form a periodic chain around the sites (smoothness
    prior γ Σ (z_{s+1} − z_s)²).  ``scale``: the model's force is (nearly) homogeneous of degree
    one in the parameters so marked, jointly — F(λ p_S) = λ F(p_S) for elastic moduli, spring
    stiffnesses and damping coefficients under a prescribed displacement — so LM's first trial
    can rescale them together (:func:`tissuejax.identify.fit._scale_step`)."""

    name: str
    unit: str
    init: float
    lower: float = 0.0
    upper: float = math.inf
    transform: str = "log"
    group: str | None = None
    doc: str = ""
    scale: bool = False

    def __post_init__(self):
        if self.transform not in ("log", "bounded", "logbounded"):
            raise ModelError(f"parameter {self.name}: unknown transform {self.transform!r}")
        if self.transform != "log" and not (self.lower < self.init < self.upper):
            raise ModelError(f"parameter {self.name}: start value {self.init} must lie strictly inside ({self.lower}, {self.upper}) {self.unit}")
        if self.transform in ("log", "logbounded") and self.init <= 0:
            raise ModelError(f"parameter {self.name}: start value must be > 0, got {self.init}")


def to_physical(params: tuple[Param, ...], z):
    """Physical values (dict name → scalar) from the unconstrained vector z (P,)."""
    out = {}
    for i, p in enumerate(params):
        zi = z[i]
        if p.transform == "log":
            out[p.name] = p.init * jnp.exp(zi)
        elif p.transform == "bounded":
            out[p.name] = p.lower + (p.upper - p.lower) * jax.nn.sigmoid(zi)
        else:
            lo, hi = math.log(p.lower), math.log(p.upper)
            out[p.name] = jnp.exp(lo + (hi - lo) * jax.nn.sigmoid(zi))
    return out


def to_unconstrained(params: tuple[Param, ...], values: Mapping[str, float]) -> np.ndarray:
    """Inverse of :func:`to_physical` (host NumPy); values outside the bounds are an error."""
    z = np.zeros(len(params))
    for i, p in enumerate(params):
        v = float(values[p.name])
        if p.transform == "log":
            if v <= 0:
                raise ModelError(f"parameter {p.name} must be > 0 {p.unit}, got {v}")
            z[i] = math.log(v / p.init)
        else:
            if not (p.lower < v < p.upper):
                raise ModelError(f"parameter {p.name} = {v} {p.unit} is outside its bounds ({p.lower}, {p.upper})")
            if p.transform == "bounded":
                u = (v - p.lower) / (p.upper - p.lower)
            else:
                u = (math.log(v) - math.log(p.lower)) / (math.log(p.upper) - math.log(p.lower))
            z[i] = math.log(u / (1.0 - u))
    return z


class Model:
    """Base class (module docstring).  Subclasses set ``name``, ``params``, ``grid``,
    ``viscosity`` and implement ``curves``."""

    name = "model"
    viscosity = "none"
    params: tuple[Param, ...] = ()
    grid: np.ndarray
    n_solves_per_call: int = 0

    def curves(self, p: Mapping[str, jax.Array]):  # pragma: no cover - abstract
        raise NotImplementedError

    #: whether :meth:`curves_state` exists (the identifier then warm-starts its equilibria)
    warm_start = False

    def curves_state(self, p: Mapping[str, jax.Array], start=None):  # pragma: no cover - optional
        """(curves(p), state): state = (X (S, n, N, 3) the equilibria [m], f_ref (S, n) [N] their
        force scales, ok (S, n) converged); ``start`` = (X₀, f_ref, cold) with cold a (traced)
        bool: false warm-starts every equilibrium from X₀ (e.g. the last state plus its
        first-order change), true (or ``start`` None) runs the depth continuation from rest.
        The curves do not depend on the start beyond the solver tolerance."""
        raise NotImplementedError

    def site_dependence(self) -> np.ndarray | None:
        """(S, P) bool: which parameters the curves of each site depend on, or None (every site
        on every parameter).  Declared structure lets the Jacobian group parameters that no site
        shares into one forward-mode direction (:func:`tissuejax.identify.fit.column_groups`)."""
        return None

    def prony(self, p):
        """(g (n,), τ (n,)) of the QLV relaxation from the parameter dict."""
        n = sum(1 for q in self.params if q.name.startswith("g") and q.name[1:].isdigit())
        return jnp.stack([p[f"g{i + 1}"] for i in range(n)]), jnp.stack([p[f"tau{i + 1}"] for i in range(n)])

    def settings(self) -> dict:
        return {"model": self.name, "viscosity": self.viscosity}


# ------------------------------------------------------------------------------------------
# helpers shared by the models
def prony_params(n: int, t_span: float) -> list[Param]:
    """The 2n QLV parameters ``g1, tau1, …, gn, taun``: Prony weights g_i ∈ (0, 0.9/n)
    (so Σ g_i < 0.9) and relaxation times τ_i [s] in disjoint log-spaced windows
    [e_i, e_{i+1}] with e = geomspace(0.02 s, max(10 t_span, 1 s), n + 1), t_span [s] the
    longest trial."""
    out = []
    edges = np.geomspace(0.02, max(10.0 * t_span, 1.0), n + 1)
    for i in range(n):
        lo, hi = edges[i], edges[i + 1]
        out.append(Param(f"g{i + 1}", "1", 0.2 / n if n else 0.2, 0.0, 0.9 / n, "bounded", doc=f"QLV Prony weight {i + 1}"))
        out.append(Param(f"tau{i + 1}", "s", float(np.sqrt(lo * hi)), float(lo), float(hi), "logbounded", doc=f"QLV relaxation time {i + 1}"))
    return out


def depth_grids(rec: Recording, n_depths: int) -> np.ndarray:
    """(S, n_depths) depth grids [m]: per site ``linspace(0, δ_max, n_depths)`` with δ_max the
    deepest recorded displacement of the site's trials (``RecordingError`` when δ_max ≤ 0)."""
    grids = []
    for s in rec.sites:
        dmax = max(float(np.max(t.displacement)) for t in s.trials)
        if dmax <= 0:
            raise RecordingError(f"sites/{s.name}: the displacement never goes into the specimen (max {dmax} m); check the sign (+ = into the specimen) and the units")
        grids.append(np.linspace(0.0, dmax, n_depths))
    return np.asarray(grids)


def thigh_args(rec: Recording, model: str) -> dict:
    """The thigh geometry [m] (``bone_radius``, ``outer_radius``, ``length``,
    ``skin_thickness``) of a recording whose specimen generator is ``thigh``, defaults
    overridden by the specimen's arguments; ``ModelError`` naming ``model`` otherwise."""
    sp = rec.specimen
    if sp.generator != "thigh":
        raise ModelError(f"the {model} model of a thigh needs specimen generator 'thigh' (got {sp.generator or sp.file!r}); use --model fem for other specimens")
    a = {"bone_radius": 0.015, "outer_radius": 0.075, "length": 0.20, "skin_thickness": 0.002}
    a.update({k: v for k, v in dict(sp.args).items() if k in a})
    return a


def site_moduli_dependence(W_el, params: Sequence[Param], rec: Recording) -> np.ndarray:
    """(S, P) site dependence of a model whose element moduli at site s are W_el[s] @ E_sites
    (W_el (S, n_elements, S) angular weights; parameters ``E_tissue[<site>]``): site s depends
    on the site moduli whose weights reach one of its elements, and on every other parameter."""
    reach = np.asarray(W_el).max(axis=1) > 0  # (S, S)
    names = [f"E_tissue[{q.name}]" for q in rec.sites]
    dep = np.ones((reach.shape[0], len(params)), bool)
    for k, q in enumerate(params):
        if q.name in names:
            dep[:, k] = reach[:, names.index(q.name)]
    return dep


def max_time_span(rec: Recording) -> float:
    """The longest trial duration t_end − t_0 [s] of the recording."""
    return max(float(t.time[-1] - t.time[0]) for s in rec.sites for t in s.trials)
