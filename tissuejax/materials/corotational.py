r"""Corotational elasticity: Ψ = μ ‖F − R‖² + λ/2 (tr(RᵀF − I))², R the polar rotation of F.

R is the rotation of F = R S maximising tr(RᵀF) over SO(3) (:func:`tissuejax.math.polar_rotation`),
a proper rotation for inverted elements too (det F ≤ 0), so the law is inversion safe.
Stress (with ∂R/∂F : (F − R) = 0 and the symmetry of S = RᵀF):
    P = 2μ(F − R) + λ tr(RᵀF − I) R = 2μF + (λ(tr RᵀF − 3) − 2μ) R      [Pa].
Moduli, with M = tr(S) I − S and Z_{(k,l),q} = (R [e_q]×)_kl (from dR = R [w]×,
w = M⁻¹ axial(RᵀdF − dFᵀR)):
    A = 2μ I + λ vec R ⊗ vec R + (λ(tr S − 3) − 2μ) Z M⁻¹ Zᵀ,
with the same ε = 1e-12(|tr S| + 1) regularisation of M as the rotation's JVP.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..math.polar import polar_rotation, polar_rotation_l
from ..math.small import EPS3, EYE, I9, Array, CompList, bmm, inverse_transpose, keep_l, materialize, outer9, sq_l, trace, transpose
from .registry import MaterialLaw

__all__ = ["psi", "psi_l", "first_piola", "first_piola_l", "tangent_moduli", "LAW"]


def psi(F: Array, mu: Array, lam: Array) -> Array:
    """Ψ = μ ‖F − R‖² + λ/2 (tr(RᵀF) − 3)² [J/m³]."""
    R = polar_rotation(F)
    D = F - R
    t = trace(transpose(R) @ F) - 3.0
    return mu * jnp.sum(D * D, axis=(-1, -2)) + 0.5 * lam * t**2


def psi_l(f: CompList, mu: Array, lam: Array) -> Array:
    """:func:`psi` on a component-list F (R kept as buffers: it is read by both terms)."""
    R = keep_l(polar_rotation_l(f))
    t = sum(R[i][j] * f[i][j] for i in range(3) for j in range(3)) - 3.0
    D = [[f[i][j] - R[i][j] for j in range(3)] for i in range(3)]
    return mu * sq_l(D) + 0.5 * lam * t**2


def first_piola(F: Array, mu: Array, lam: Array) -> Array:
    """P = 2μ(F − R) + λ (tr(RᵀF) − 3) R [Pa]."""
    m = mu[..., None, None]
    l = lam[..., None, None]
    R = polar_rotation(F)
    return 2.0 * m * (F - R) + l * (trace(transpose(R) @ F) - 3.0)[..., None, None] * R


def first_piola_l(f: CompList, mu: Array, lam: Array) -> CompList:
    """P = 2μF + (λ(tr RᵀF − 3) − 2μ) R [Pa] on a component-list F (the form of the fast gradient)."""
    R = keep_l(polar_rotation_l(f))
    t = sum(R[i][j] * f[i][j] for i in range(3) for j in range(3))
    k = materialize(lam * (t - 3.0) - 2.0 * mu)
    return [[2.0 * mu * f[i][j] + k * R[i][j] for j in range(3)] for i in range(3)]


def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
    """A = 2μ I + λ vec R ⊗ vec R + (λ(tr S − 3) − 2μ) Z M⁻¹ Zᵀ [Pa], (…,9,9) (module docstring)."""
    batch = F.shape[:-2]
    m2 = mu[..., None, None]
    l2 = lam[..., None, None]
    e = jnp.asarray(EYE, F.dtype)  # typed constant: a NumPy float64 would promote float32 bodies
    R = polar_rotation(F).astype(F.dtype)
    S = transpose(R) @ F
    S = 0.5 * (S + transpose(S))
    trS = trace(S)
    M = trS[..., None, None] * e - S
    M = M + (1e-12 * (jnp.abs(trS) + 1.0))[..., None, None] * e
    Minv = inverse_transpose(M)  # M symmetric: M⁻ᵀ = M⁻¹ = cof(M)/det(M)
    eps = jnp.asarray(EPS3, F.dtype)
    # Z[..., k, l, q] = Σ_m R_km ε_mql
    Z = sum(R[..., :, m, None, None] * transpose(eps[m])[None, :, :] for m in range(3))
    Z = Z.reshape(batch + (9, 3))
    ZMZ = bmm(bmm(Z, Minv), transpose(Z))
    k = (lam * (trS - 3.0) - 2.0 * mu)[..., None, None]
    return 2.0 * m2 * jnp.asarray(I9, F.dtype) + l2 * outer9(R, R) + k * ZMZ


LAW = MaterialLaw(
    psi=psi,
    psi_l=psi_l,
    first_piola=first_piola,
    tangent_moduli=tangent_moduli,
    first_piola_l=first_piola_l,
    description="corotational (polar rotation variant, inversion safe)",
)
