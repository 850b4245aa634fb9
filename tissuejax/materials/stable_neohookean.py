r"""Stable neo-Hookean (Smith, de Goes & Kim 2018, log-free form as in warp.fem):

    Ψ = μ/2 (I_C − 3) + λ̂/2 (J − 1 − μ/λ̂)² − μ²/(2λ̂),   λ̂ = λ + μ,  I_C = tr FᵀF,  J = det F.

Ψ(I) = 0, P(I) = 0, it linearises to Hooke's law with (μ, λ), and it stays finite for J ≤ 0
(inversion safe).  Stress P = μF + (λ̂(J − 1) − μ) cof F [Pa]; moduli
A = μ I + λ̂ cof F ⊗ cof F + (λ̂(J − 1) − μ) ∂²J/∂F², (∂²J/∂F²)_{(i,a),(j,b)} = Σ_kc ε_ijk ε_abc F_kc.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..math.small import HJ_IDX, HJ_SGN, I9, Array, CompList, cof, det, det_l, outer9, sq_l
from .registry import MaterialLaw

__all__ = ["psi", "psi_l", "first_piola", "tangent_moduli", "LAW"]


def _psi(J: Array, Ic: Array, mu: Array, lam: Array) -> Array:
    lh = lam + mu
    return 0.5 * mu * (Ic - 3.0) + 0.5 * lh * (J - 1.0 - mu / lh) ** 2 - 0.5 * mu**2 / lh


def psi(F: Array, mu: Array, lam: Array) -> Array:
    """Ψ [J/m³] (module docstring)."""
    return _psi(det(F), jnp.sum(F * F, axis=(-1, -2)), mu, lam)


def psi_l(f: CompList, mu: Array, lam: Array) -> Array:
    """:func:`psi` on a component-list F."""
    return _psi(det_l(f), sq_l(f), mu, lam)


def first_piola(F: Array, mu: Array, lam: Array) -> Array:
    """P = μF + (λ̂(J − 1) − μ) cof F [Pa]."""
    m = mu[..., None, None]
    lh = lam + mu
    J = det(F)
    return m * F + (lh * (J - 1.0) - mu)[..., None, None] * cof(F)


def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
    """A = μ I + λ̂ cof F ⊗ cof F + (λ̂(J − 1) − μ) ∂²J/∂F² [Pa], (…,9,9)."""
    batch = F.shape[:-2]
    m2 = mu[..., None, None]
    lh = lam + mu
    J = det(F)
    Ff = F.reshape(batch + (9,))
    HJ = jnp.asarray(HJ_SGN, F.dtype) * Ff[..., HJ_IDX]
    g = cof(F)
    return m2 * jnp.asarray(I9, F.dtype) + lh[..., None, None] * outer9(g, g) + (lh * (J - 1.0) - mu)[..., None, None] * HJ


LAW = MaterialLaw(
    psi=psi,
    psi_l=psi_l,
    first_piola=first_piola,
    tangent_moduli=tangent_moduli,
    description="stable neo-Hookean (Smith, de Goes & Kim 2018; inversion safe)",
)
