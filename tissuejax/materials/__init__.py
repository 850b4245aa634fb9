r"""FEM constitutive laws: one module per hyperelastic law and a registry of them by name.

Each law module holds the strain-energy density Ψ(F; μ, λ) [J/m³] (array form and the
component-list form of the fast energy path), the first Piola–Kirchhoff stress P = ∂Ψ/∂F [Pa],
the tangent moduli A = ∂P/∂F [Pa] and any closed-form PSD projection, bundled as a
:class:`MaterialLaw` and registered here:

``linear``             small strain, not rotation invariant (:mod:`.linear`)
``stvk``               St Venant–Kirchhoff (:mod:`.stvk`)
``corotational``       polar-rotation corotational, inversion safe (:mod:`.corotational`)
``stable_neohookean``  Smith–de Goes–Kim stable neo-Hookean, inversion safe (:mod:`.stable_neohookean`)
``neohookean``         classic compressible neo-Hookean, undefined for J ≤ 0 (:mod:`.neohookean`)

Adding a law: a module defining ``LAW = MaterialLaw(psi=...)`` (P and A default to autodiff of
Ψ) and one :func:`register_material` call, here for a built-in law or in user code.  The FEM
body selects its law by name (``tissuejax.models.fem.make_body(mesh, law)``); an unknown name
raises ``ValueError`` listing the registered ones.  :mod:`.projection` holds the generic PSD
projections.
"""

from __future__ import annotations

from . import corotational, linear, neohookean, projection, stable_neohookean, stvk
from .projection import PROJECTIONS, projected_tangent_moduli
from .registry import MATERIALS, MaterialLaw, get_material, moduli_from_piola, names, piola_from_psi, register_material

__all__ = [
    "MaterialLaw",
    "MATERIALS",
    "register_material",
    "get_material",
    "names",
    "piola_from_psi",
    "moduli_from_piola",
    "PROJECTIONS",
    "projected_tangent_moduli",
    "projection",
    "linear",
    "stvk",
    "corotational",
    "stable_neohookean",
    "neohookean",
]

# the built-in laws, in this order (the order of tissuejax.models.fem.LAWS)
register_material("linear", linear.LAW)
register_material("stvk", stvk.LAW)
register_material("corotational", corotational.LAW)
register_material("stable_neohookean", stable_neohookean.LAW)
register_material("neohookean", neohookean.LAW)
