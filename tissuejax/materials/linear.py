r"""Small-strain (linear) elasticity: Ψ = μ ε:ε + λ/2 (tr ε)², ε = sym(F) − I.

Stress P = 2μ ε + λ tr(ε) I [Pa]; moduli A = μ(δ_ik δ_jl + δ_il δ_jk) + λ δ_ij δ_kl (constant).
Not rotation invariant (a rigid rotation strains it), so it is not ``isotropic`` in the sense
of :class:`~tissuejax.materials.registry.MaterialLaw`; its PSD part is closed form:
A = 2μ P_dev + (2μ + 3λ) P_vol (and 0 on skew dF), so A⁺ = max(2μ, 0) P_dev + max(2μ + 3λ, 0) P_vol.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..math.small import IJKL, IKJL, ILJK, P_DEV, P_VOL, Array, CompList, eye_like, sq_l, trace, transpose
from .registry import MaterialLaw

__all__ = ["psi", "psi_l", "first_piola", "tangent_moduli", "projected_tangent", "LAW"]


def psi(F: Array, mu: Array, lam: Array) -> Array:
    """Ψ = μ ε:ε + λ/2 (tr ε)² [J/m³], ε = ½(F + Fᵀ) − I."""
    eps = 0.5 * (F + transpose(F)) - eye_like(F)
    tre = trace(eps)
    return mu * jnp.sum(eps * eps, axis=(-1, -2)) + 0.5 * lam * tre**2


def psi_l(f: CompList, mu: Array, lam: Array) -> Array:
    """:func:`psi` on a component-list F."""
    eps = [[0.5 * (f[i][j] + f[j][i]) - (1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
    tre = eps[0][0] + eps[1][1] + eps[2][2]
    return mu * sq_l(eps) + 0.5 * lam * tre**2


def first_piola(F: Array, mu: Array, lam: Array) -> Array:
    """P = 2μ ε + λ tr(ε) I [Pa]."""
    m = mu[..., None, None]
    l = lam[..., None, None]
    eps = 0.5 * (F + transpose(F)) - eye_like(F)
    return 2.0 * m * eps + l * trace(eps)[..., None, None] * eye_like(F)


def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
    """A = μ(δ_ik δ_jl + δ_il δ_jk) + λ δ_ij δ_kl [Pa], broadcast to (…,9,9)."""
    m2 = mu[..., None, None]
    l2 = lam[..., None, None]
    A = m2 * jnp.asarray(IKJL + ILJK, F.dtype) + l2 * jnp.asarray(IJKL, F.dtype)
    return jnp.broadcast_to(A, F.shape[:-2] + (9, 9))


def projected_tangent(F: Array, mu: Array, lam: Array) -> Array:
    """A⁺ = max(2μ, 0) P_dev + max(2μ + 3λ, 0) P_vol [Pa], (…,9,9)."""
    dtype = F.dtype
    mu = jnp.asarray(mu, dtype)[..., None, None]
    lam = jnp.asarray(lam, dtype)[..., None, None]
    A = jnp.maximum(2.0 * mu, 0.0) * jnp.asarray(P_DEV, dtype) + jnp.maximum(2.0 * mu + 3.0 * lam, 0.0) * jnp.asarray(P_VOL, dtype)
    return jnp.broadcast_to(A, F.shape[:-2] + (9, 9))


LAW = MaterialLaw(
    psi=psi,
    psi_l=psi_l,
    first_piola=first_piola,
    tangent_moduli=tangent_moduli,
    projected_tangent=projected_tangent,
    isotropic=False,
    description="small-strain linear elasticity (not rotation invariant)",
)
