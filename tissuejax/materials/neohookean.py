r"""Classic compressible neo-Hookean (FEniCS demo, FElupe ``NeoHookeCompressible``):

    Ψ = μ/2 (I_C − 3) − μ ln J + λ/2 (ln J)²,   I_C = tr FᵀF,  J = det F.

Stress P = μ(F − F⁻ᵀ) + λ ln J F⁻ᵀ [Pa]; moduli (G = F⁻ᵀ)
A = μ I + (μ − λ ln J) G_il G_kj + λ G_ij G_kl.

Undefined for J ≤ 0: on a state the solver accepts that is a run-time error raised from
compiled code (``equinox.error_if``, never a NaN); at a line-search trial point
(:func:`tissuejax.trial.trial_points`) Ψ reads +∞ and P, A NaN there, so the search
backtracks.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .. import trial  # a leaf module (no imports)
from ..math.small import I9, Array, CompList, cof, det, det_l, outer9, sq_l, t4, transpose
from .registry import MaterialLaw

__all__ = ["psi", "psi_l", "first_piola", "tangent_moduli", "LAW"]


def _check_positive_J(J: Array, what: str) -> Array:
    """J unchanged where all J > 0; else a run-time error (NaN at a line-search trial point)."""
    if trial.at_trial_point():  # a line-search trial point: NaN there, the search backtracks
        return jnp.where(J > 0, J, jnp.nan)
    return eqx.error_if(
        J,
        jnp.any(J <= 0),
        f"classic neo-Hookean: an element is inverted or flat (J = det F <= 0), where {what} is undefined; use law='stable_neohookean', smaller load steps or a smaller time step",
    )


def _positive_det(F: Array, what: str) -> Array:
    """det F, raising from compiled code where an element is inverted or flat (J ≤ 0)."""
    return _check_positive_J(det(F), what)


def _psi(J: Array, Ic: Array, mu: Array, lam: Array) -> Array:
    """Ψ from J and I_C, with its guard: +inf at a line-search trial point where J ≤ 0
    (rejected), a clear error at an accepted state."""
    if trial.at_trial_point():
        ok = J > 0
        lnJ = jnp.log(jnp.where(ok, J, 1.0))
        return jnp.where(ok, 0.5 * mu * (Ic - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2, jnp.inf)
    J = eqx.error_if(
        J,
        jnp.any(J <= 0),
        "classic neo-Hookean: an element is inverted or flat (J = det F <= 0), where "
        "mu/2(I1-3) - mu ln J + lam/2 (ln J)^2 is undefined; use law='stable_neohookean', "
        "smaller load steps or a smaller time step",
    )
    lnJ = jnp.log(J)
    return 0.5 * mu * (Ic - 3.0) - mu * lnJ + 0.5 * lam * lnJ**2


def psi(F: Array, mu: Array, lam: Array) -> Array:
    """Ψ [J/m³] (module docstring)."""
    return _psi(det(F), jnp.sum(F * F, axis=(-1, -2)), mu, lam)


def psi_l(f: CompList, mu: Array, lam: Array) -> Array:
    """:func:`psi` on a component-list F."""
    return _psi(det_l(f), sq_l(f), mu, lam)


def first_piola(F: Array, mu: Array, lam: Array) -> Array:
    """P = μ(F − F⁻ᵀ) + λ ln J F⁻ᵀ [Pa]."""
    m = mu[..., None, None]
    J = _positive_det(F, "the stress")
    FinvT = cof(F) / J[..., None, None]
    return m * (F - FinvT) + (lam * jnp.log(J))[..., None, None] * FinvT


def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
    """A = μ I + (μ − λ ln J) G_il G_kj + λ G_ij G_kl [Pa], G = F⁻ᵀ, (…,9,9)."""
    m2 = mu[..., None, None]
    l2 = lam[..., None, None]
    J = _positive_det(F, "the tangent")
    G = cof(F) / J[..., None, None]
    t = G[..., :, None, None, :] * transpose(G)[..., None, :, :, None]  # G_il G_kj
    return m2 * jnp.asarray(I9, F.dtype) + (mu - lam * jnp.log(J))[..., None, None] * t4(t) + l2 * outer9(G, G)


LAW = MaterialLaw(
    psi=psi,
    psi_l=psi_l,
    first_piola=first_piola,
    tangent_moduli=tangent_moduli,
    description="classic compressible neo-Hookean (undefined for J <= 0)",
)
