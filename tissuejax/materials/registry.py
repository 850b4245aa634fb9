r"""The FEM material registry: a name → :class:`MaterialLaw`, looked up by the FEM body's ``law``.

A law is its strain-energy density Ψ(F; μ, λ) [J/m³] of the deformation gradient F and the
Lamé parameters μ, λ [Pa], with its first Piola–Kirchhoff stress P = ∂Ψ/∂F [Pa] and tangent
moduli A = ∂P/∂F [Pa].  Only Ψ is required: P defaults to ``jax.grad`` of Ψ and A to
``jax.jacfwd`` of P (exact, slower than written-out forms).

Calling convention of every law function: F (…,3,3) batched over leading axes; μ, λ arrays
broadcastable to the batch shape (…) (the FEM passes (T,) arrays; the moduli get them in F's
dtype).  Matrices are indexed vec F = 3i + j for F_ij, so A[…, 3i+j, 3k+l] = ∂P_ij/∂F_kl.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from ..math.small import Array, CompList, stack33

__all__ = ["MaterialLaw", "MATERIALS", "register_material", "get_material", "names", "piola_from_psi", "moduli_from_piola"]

Density = Callable[[Array, Array, Array], Array]
"""Ψ(F, μ, λ) → (…) [J/m³]."""
Stress = Callable[[Array, Array, Array], Array]
"""P(F, μ, λ) → (…,3,3) [Pa]."""
Moduli = Callable[[Array, Array, Array], Array]
"""A(F, μ, λ) → (…,9,9) [Pa]."""


def piola_from_psi(psi: Density) -> Stress:
    """P = ∂Ψ/∂F by reverse-mode autodiff (Ψ acts elementwise over the batch, so the gradient of
    ΣΨ is the per-element stress)."""

    def first_piola(F: Array, mu: Array, lam: Array) -> Array:
        return jax.grad(lambda G: jnp.sum(psi(G, mu, lam)))(F)

    return first_piola


def moduli_from_piola(first_piola: Stress) -> Moduli:
    """A = ∂P/∂F (…,9,9) by forward-mode autodiff of one element's P, vmapped over the batch."""

    def one(G: Array, m: Array, l: Array) -> Array:
        return first_piola(G[None], m[None], l[None])[0]

    def tangent_moduli(F: Array, mu: Array, lam: Array) -> Array:
        batch = F.shape[:-2]
        m = jnp.broadcast_to(jnp.asarray(mu, F.dtype), batch).reshape(-1)
        l = jnp.broadcast_to(jnp.asarray(lam, F.dtype), batch).reshape(-1)
        A = jax.vmap(jax.jacfwd(one))(F.reshape(-1, 3, 3), m, l)  # (n,3,3,3,3): ∂P_ij/∂F_kl
        return A.reshape(batch + (9, 9))

    return tangent_moduli


@dataclasses.dataclass(frozen=True)
class MaterialLaw:
    """One hyperelastic law (see the module docstring for the calling convention).

    psi: Ψ(F, μ, λ) [J/m³], the primitive (required).
    first_piola: P(F, μ, λ) = ∂Ψ/∂F [Pa]; default :func:`piola_from_psi`.
    tangent_moduli: A(F, μ, λ) = ∂P/∂F (…,9,9) [Pa]; default :func:`moduli_from_piola`.
    psi_l: Ψ on the component-list F (``f[i][j]`` of (T,) arrays, :mod:`tissuejax.math.small`),
        the layout of the FEM energy value; default Ψ of the stacked F.
    first_piola_l: P on the component-list F, returning a component list.  When given, the FEM
        gradient runs component-major (worth it where P is heavy per element, as the polar
        rotation of the corotational law; the batched path compiles faster otherwise).
    projected_tangent: A⁺(F, μ, λ), the PSD part of A in closed form, used by
        ``projection="analytic"``; F (n,3,3), μ, λ (n,).  Default: the generic projection of
        :mod:`tissuejax.materials.projection`.
    isotropic: Ψ(Q₁ F Q₂) = Ψ(F) for all rotations Q₁, Q₂ (objective and isotropic), which the
        generic analytic projection relies on; a law without it and without
        ``projected_tangent`` is projected by eigen-decomposition.
    description: one line for listings.
    """

    psi: Density
    first_piola: Stress | None = None
    tangent_moduli: Moduli | None = None
    psi_l: Callable[[CompList, Array, Array], Array] | None = None
    first_piola_l: Callable[[CompList, Array, Array], CompList] | None = None
    projected_tangent: Moduli | None = None
    isotropic: bool = True
    description: str = ""

    def __post_init__(self) -> None:
        if not callable(self.psi):
            raise TypeError(f"MaterialLaw: psi must be a function psi(F, mu, lam), got {self.psi!r}")
        if self.first_piola is None:
            object.__setattr__(self, "first_piola", piola_from_psi(self.psi))
        if self.tangent_moduli is None:
            object.__setattr__(self, "tangent_moduli", moduli_from_piola(self.first_piola))
        if self.psi_l is None:
            psi = self.psi
            object.__setattr__(self, "psi_l", lambda f, mu, lam: psi(stack33(f), mu, lam))


MATERIALS: dict[str, MaterialLaw] = {}
"""Registered laws by name, in registration order (``tissuejax.models.fem.LAWS`` lists them)."""


def register_material(name: str, law: MaterialLaw, *, replace: bool = False) -> MaterialLaw:
    """Register ``law`` under ``name`` (the ``law`` of :func:`tissuejax.models.fem.make_body` and of
    scene files).  An existing name is an error unless ``replace=True``.  Returns ``law``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a material name must be a non-empty string, got {name!r}")
    if not isinstance(law, MaterialLaw):
        raise TypeError(f"register_material({name!r}, ...): expected a MaterialLaw, got {type(law).__name__}")
    if name in MATERIALS and not replace:
        raise ValueError(f"FEM law {name!r} is already registered; pass replace=True to replace it")
    MATERIALS[name] = law
    return law


def get_material(name: str) -> MaterialLaw:
    """The law registered as ``name``; ``ValueError`` naming the registered laws otherwise."""
    law = MATERIALS.get(name) if isinstance(name, str) else None
    if law is None:
        raise ValueError(f"unknown FEM law {name!r}; registered laws: {list(MATERIALS)} (add one with tissuejax.materials.register_material)")
    return law


def names() -> tuple[str, ...]:
    """The registered law names, in registration order."""
    return tuple(MATERIALS)
