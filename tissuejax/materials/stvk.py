r"""St Venant–Kirchhoff: Ψ = μ E:E + λ/2 (tr E)², E = ½(FᵀF − I) the Green–Lagrange strain.

Stress P = F S, S = 2μE + λ tr(E) I [Pa]; moduli
A_ijkl = δ_ik S_lj + μ(F_il F_kj + (FFᵀ)_ik δ_jl) + λ F_ij F_kl.  Collapses in strong
compression (P₁₁ → 0 as the stretch → 0): the model's known failure.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..math.small import EYE, Array, CompList, bmm, eye_like, outer9, sq_l, t4, trace, transpose
from .registry import MaterialLaw

__all__ = ["psi", "psi_l", "first_piola", "tangent_moduli", "LAW"]


def psi(F: Array, mu: Array, lam: Array) -> Array:
    """Ψ = μ E:E + λ/2 (tr E)² [J/m³]."""
    E = 0.5 * (transpose(F) @ F - eye_like(F))
    trE = trace(E)
    return mu * jnp.sum(E * E, axis=(-1, -2)) + 0.5 * lam * trE**2


def psi_l(f: CompList, mu: Array, lam: Array) -> Array:
    """:func:`psi` on a component-list F."""
    E = [[0.5 * (sum(f[k][i] * f[k][j] for k in range(3)) - (1.0 if i == j else 0.0)) for j in range(3)] for i in range(3)]
    trE = E[0][0] + E[1][1] + E[2][2]
    return mu * sq_l(E) + 0.5 * lam * trE**2


def first_piola(F: Array, mu: Array, lam: Array) -> Array:
    """P = F(2μE + λ tr(E) I) [Pa]."""
    m = mu[..., None, None]
    l = lam[..., None, None]
    E = 0.5 * (transpose(F) @ F - eye_like(F))
    return F @ (2.0 * m * E + l * trace(E)[..., None, None] * eye_like(F))


def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
    """A_ijkl = δ_ik S_lj + μ(F_il F_kj + (FFᵀ)_ik δ_jl) + λ F_ij F_kl [Pa], (…,9,9)."""
    m2 = mu[..., None, None]
    l2 = lam[..., None, None]
    e = jnp.asarray(EYE, F.dtype)  # typed constant: a NumPy float64 would promote float32 bodies
    E = 0.5 * (transpose(F) @ F - e)
    S = 2.0 * m2 * E + l2 * trace(E)[..., None, None] * e
    Ft = transpose(F)
    t1 = e[:, None, :, None] * transpose(S)[..., None, :, None, :]  # δ_ik S_lj
    t2 = F[..., :, None, None, :] * Ft[..., None, :, :, None]  # F_il F_kj
    t3 = bmm(F, Ft)[..., :, None, :, None] * e[None, :, None, :]  # (FFᵀ)_ik δ_jl
    return t4(t1 + m2[..., None, None] * (t2 + t3)) + l2 * outer9(F, F)


LAW = MaterialLaw(
    psi=psi,
    psi_l=psi_l,
    first_piola=first_piola,
    tangent_moduli=tangent_moduli,
    description="St Venant-Kirchhoff",
)
