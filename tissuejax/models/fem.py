r"""Tetrahedral finite elements (P1, one quadrature point): hyperelastic energy functions.

Kinematics (SPEC §3.1, seed eqs. (4)–(5)).  For a tetrahedron with rest nodes X₀..X₃ and
current nodes x₀..x₃, ``D_m = [X₁−X₀, X₂−X₀, X₃−X₀]``, ``D_s = [x₁−x₀, x₂−x₀, x₃−x₀]``,
the deformation gradient is ``F = D_s D_m⁻¹`` and the Green–Lagrange strain is
``E = ½(FᵀF − I)``.  The element energy is ``V_e Ψ(F)`` (``V_e = |det D_m|/6`` [m³],
Ψ [J/m³]) and the body energy is the sum over elements [J].

Constitutive laws Ψ(F; μ, λ), Lamé parameters μ, λ [Pa] per element, live in
:mod:`tissuejax.materials`, one module per law with its stress P = ∂Ψ/∂F and moduli
A = ∂P/∂F; the body's ``law`` names one of the registered laws (:data:`LAWS`):
``linear``, ``stvk``, ``corotational``, ``stable_neohookean``, ``neohookean`` built in, more
through :func:`tissuejax.materials.register_material`.  This module only dispatches by name.

The law's stress gives the fast gradient: element gradient ``g_a = V_e P ∇N_a`` with ∇N_a the
rest shape-function gradients, assembled by scatter-add (measured faster than a gather over
the node→corner incidence table).  :func:`energy` carries a ``jax.custom_jvp`` so that
``jax.grad`` of it uses this path, ``jax.jvp(jax.grad(energy))`` gives exact Hessian–vector
products, and gradients with respect to the parameters are exact too.  Autodiff of the plain
energy is kept as :func:`energy_reference` and the tests check one against the other.

Layout: the energy value, and the gradient of laws with a component-list stress (the
corotational law), run component-major (one (T,) array per entry of F, see
:mod:`tissuejax.math.small`); the 3×3 kernels, the polar rotation and ``materialize`` come
from :mod:`tissuejax.math`.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..materials import PROJECTIONS, get_material, names
from ..materials import projection as _projection
from ..math.polar import polar_rotation
from ..math.small import keep_l, materialize
from ..mesh import Mesh
from ._fastpath import with_fast_gradient

__all__ = [
    "LAWS",  # noqa: F822  (module __getattr__: the registered names at access)
    "TetBody",
    "FEMParams",
    "make_body",
    "make_params",
    "lame",
    "young_poisson",
    "lumped_mass",
    "deformation_gradient",
    "energy",
    "energy_reference",
    "gradient",
    "element_energies",
    "psi",
    "first_piola",
    "polar_rotation",
    "tangent_moduli",
    "projected_tangent_moduli",
    "element_hessians",
    "PROJECTIONS",
]


def __getattr__(name: str):
    # LAWS: the registered law names at the time of access (a law registered later is included)
    if name == "LAWS":
        return names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------------------
# Parameters and body
class FEMParams(NamedTuple):
    """Per-element material parameters (a PyTree of arrays; what users differentiate).

    mu, lam: Lamé parameters [Pa], shape (T,);  rho: density [kg/m³], shape (T,).
    """

    mu: jax.Array
    lam: jax.Array
    rho: jax.Array


def lame(E, nu):
    """Lamé parameters from Young's modulus E [Pa] and Poisson's ratio ν:
    μ = E / (2(1+ν)),  λ = E ν / ((1+ν)(1−2ν)).  Works on arrays and under jit/grad."""
    E = jnp.asarray(E)
    nu = jnp.asarray(nu)
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def young_poisson(mu, lam):
    """Inverse of :func:`lame`: E = μ(3λ+2μ)/(λ+μ), ν = λ/(2(λ+μ))."""
    mu = jnp.asarray(mu)
    lam = jnp.asarray(lam)
    return mu * (3 * lam + 2 * mu) / (lam + mu), lam / (2 * (lam + mu))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class TetBody:
    """Static topology and rest geometry of a tetrahedral body.

    Array fields are PyTree leaves (so a body can be passed into jitted functions without
    recompiling for a new mesh of the same size); ``law`` is static metadata.

    tets (T,4) int32; grad_n (T,4,3) rest shape-function gradients ∇N_a [1/m];
    vol (T,) rest volumes [m³]; rest (N,3) rest positions [m]; incidence (N,K) int32 indices
    into the flattened (T·4) element-corner list, padded with T·4 (a zero row) — the node →
    corner table used for lumped masses and by node-block solvers.

    grad_n_t (4,3,T) is ``grad_n`` stored component-major (``grad_n_t[a, j, e] =
    grad_n[e, a, j]``), the layout of the fast gradient (:func:`gradient`; strided reads of
    ``grad_n`` cost it ~0.4 ms at r2).  It is a derived copy: :func:`make_body` fills it; a
    body built with ``grad_n_t=None`` (or after replacing ``grad_n``) transposes ``grad_n`` on
    the fly instead.  The energy and its autodiff reference read only ``grad_n``.
    """

    tets: jax.Array
    grad_n: jax.Array
    vol: jax.Array
    rest: jax.Array
    incidence: jax.Array
    law: str = dataclasses.field(default="stable_neohookean", metadata=dict(static=True))
    grad_n_t: jax.Array | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.rest.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.tets.shape[0])


def _incidence(tets: np.ndarray, n_nodes: int) -> np.ndarray:
    flat = tets.reshape(-1)
    order = np.argsort(flat, kind="stable")
    counts = np.bincount(flat, minlength=n_nodes)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    k = int(counts.max())
    inc = np.full((n_nodes, k), flat.size, dtype=np.int32)
    col = np.arange(flat.size) - np.repeat(start, counts)
    inc[flat[order], col] = order
    return inc


def make_body(mesh: Mesh, law: str = "stable_neohookean", dtype=None) -> TetBody:
    """Precompute the rest geometry of ``mesh`` for the constitutive ``law`` (a name registered in
    :data:`tissuejax.materials.MATERIALS`, see :data:`LAWS`; ``ValueError`` naming them
    otherwise).  ``dtype`` defaults to JAX's default float (float64 with x64 enabled)."""
    get_material(law)
    X = mesh.nodes
    tets = mesh.tets
    Dm = np.transpose(X[tets[:, 1:]] - X[tets[:, [0]]], (0, 2, 1))  # columns = edges
    det = np.linalg.det(Dm)
    if np.any(det <= 0):
        bad = int(np.nonzero(det <= 0)[0][0])
        raise ValueError(f"tetrahedron {bad} is inverted or degenerate in the rest mesh; validate it with Mesh.from_tets")
    Bm = np.linalg.inv(Dm)  # rows k: gradient of N_{k+1}
    grad_n = np.concatenate([-Bm.sum(axis=1, keepdims=True), Bm], axis=1)  # (T,4,3)
    dtype = dtype or jnp.asarray(0.0).dtype
    return TetBody(
        tets=jnp.asarray(tets, dtype=jnp.int32),
        grad_n=jnp.asarray(grad_n, dtype=dtype),
        vol=jnp.asarray(det / 6.0, dtype=dtype),
        rest=jnp.asarray(X, dtype=dtype),
        incidence=jnp.asarray(_incidence(tets, X.shape[0])),
        law=law,
        grad_n_t=jnp.asarray(np.ascontiguousarray(np.transpose(grad_n, (1, 2, 0))), dtype=dtype),
    )


def _per_element(value, mesh: Mesh, name: str) -> np.ndarray:
    """Scalar, (T,) array, or {region name: value} mapping → (T,) float array."""
    T = mesh.n_tets
    if isinstance(value, Mapping):
        out = np.full(T, np.nan)
        for reg, v in value.items():
            out[mesh.regions == mesh.region_id(reg)] = float(v)
        missing = [mesh.region_names[k] for k in np.unique(mesh.regions[np.isnan(out)])]
        if missing:
            raise ValueError(f"{name}: no value given for region(s) {missing}; give one for every region {list(mesh.region_names)}")
        return out
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        return np.full(T, float(arr))
    if arr.shape != (T,):
        raise ValueError(f"{name}: expected a scalar, a region mapping or shape ({T},), got shape {arr.shape}")
    return arr


def make_params(mesh: Mesh, E=10e3, nu=0.45, rho=1000.0) -> FEMParams:
    """Per-element parameters from Young's modulus E [Pa], Poisson ratio ν and density ρ
    [kg/m³]; each may be a scalar, a (T,) array or a {region name: value} mapping
    (heterogeneous tissue).  Raises on ν ∉ (−1, 0.5), E ≤ 0 or ρ ≤ 0."""
    E = _per_element(E, mesh, "E")
    nu = _per_element(nu, mesh, "nu")
    rho = _per_element(rho, mesh, "rho")
    if np.any(~np.isfinite(E)) or np.any(E <= 0):
        raise ValueError("Young's modulus E must be finite and > 0 Pa")
    if np.any(nu <= -1) or np.any(nu >= 0.5):
        raise ValueError("Poisson's ratio must lie in (-1, 0.5); use 0.49-0.499 for nearly incompressible tissue")
    if np.any(rho <= 0):
        raise ValueError("density rho must be > 0 kg/m^3")
    mu, lam = lame(E, nu)
    return FEMParams(mu=jnp.asarray(mu), lam=jnp.asarray(lam), rho=jnp.asarray(rho))


def lumped_mass(body: TetBody, rho) -> jax.Array:
    """Row-sum lumped nodal masses m_a = Σ_e ρ_e V_e / 4 [kg], shape (N,).  Differentiable in ρ."""
    rho = jnp.broadcast_to(jnp.asarray(rho, body.vol.dtype), body.vol.shape)
    per_corner = jnp.repeat((rho * body.vol / 4.0), 4)
    per_corner = jnp.concatenate([per_corner, jnp.zeros((1,), per_corner.dtype)])
    return jnp.sum(per_corner[body.incidence], axis=1)


# ----------------------------------------------------------------------------------------
# Constitutive law by name (tissuejax.materials): Ψ [J/m³], P [Pa], A and A⁺ [Pa]
def psi(law: str, F, mu, lam):
    """Strain-energy density Ψ(F; μ, λ) [J/m³] of the registered ``law``, batched over the
    leading axes of F (…,3,3)."""
    return get_material(law).psi(F, mu, lam)


def first_piola(law: str, F, mu, lam):
    """First Piola–Kirchhoff stress P = ∂Ψ/∂F [Pa] of ``law``, (…,3,3); μ, λ arrays (…)."""
    return get_material(law).first_piola(F, mu, lam)


def tangent_moduli(law: str, F, mu, lam):
    """Tangent moduli A = ∂P/∂F = ∂²Ψ/∂F² [Pa] of ``law``, shape (…,9,9), index 3i+j for F_ij
    (A[..., 3i+j, 3k+l] = ∂P_ij/∂F_kl); batched over the leading axes of F (…,3,3), μ and λ (…),
    which are cast to F's dtype."""
    mu = jnp.asarray(mu, F.dtype)
    lam = jnp.asarray(lam, F.dtype)
    return get_material(law).tangent_moduli(F, mu, lam)


def projected_tangent_moduli(law: str, F, mu, lam, projection: str = "analytic"):
    """Positive semi-definite part A⁺ of :func:`tangent_moduli` (…,9,9) [Pa]: the negative
    eigenvalues of the symmetric 9×9 A clamped to zero, so every element Hessian V Gᵀ A⁺ G is
    PSD.  ``projection="analytic"`` (default): the law's closed form or the invariant-subspace
    projection of isotropic laws; ``"eigh"``: batched ``jnp.linalg.eigh`` (reference).  Both give
    the same matrix to rounding (tested); see :mod:`tissuejax.materials.projection`."""
    if projection not in PROJECTIONS:
        raise ValueError(f"unknown projection {projection!r}; valid: {list(PROJECTIONS)}")
    return _projection.projected_tangent_moduli(get_material(law), F, mu, lam, projection)


# ----------------------------------------------------------------------------------------
def _check_x(x, body: TetBody):
    if x.shape != body.rest.shape:
        raise ValueError(f"positions have shape {tuple(x.shape)} but the body has {body.rest.shape[0]} nodes; pass x with shape {tuple(body.rest.shape)} (metres)")


def deformation_gradient(x, body: TetBody):
    """F_e = Σ_a x_a ⊗ ∇N_a for every element, shape (T,3,3)."""
    _check_x(x, body)
    xe = x[body.tets]  # (T,4,3)
    return jnp.einsum("tac,taj->tcj", xe, body.grad_n)


def element_energies(x, body: TetBody, params: FEMParams):
    """V_e Ψ(F_e) for every element [J], shape (T,)."""
    F = deformation_gradient(x, body)
    return body.vol * psi(body.law, F, params.mu, params.lam)


def energy_reference(x, body: TetBody, params: FEMParams):
    """Plain autodiff-able elastic energy Σ_e V_e Ψ(F_e) [J] (the reference for tests)."""
    return jnp.sum(element_energies(x, body, params))


def _assemble(elem, body: TetBody):
    """Sum per-corner vectors (T,4,3) into nodes (N,3) by scatter-add (measured faster on CPU
    than the gather over ``body.incidence``: 0.31 vs 0.56 ms at r2 on one core)."""
    return jnp.zeros(body.rest.shape, elem.dtype).at[body.tets.reshape(-1)].add(elem.reshape(-1, 3))


def _grad_n_t(body: TetBody):
    """(4,3,T) component-major shape-function gradients (stored, or transposed on the fly)."""
    return body.grad_n_t if body.grad_n_t is not None else jnp.moveaxis(body.grad_n, 0, -1)


def gradient(x, body: TetBody, params: FEMParams):
    """∂E/∂x [N] (the negative of the elastic nodal forces), shape (N,3): g_a = Σ_e V_e P_e ∇N_a.

    Laws with a component-list stress (``MaterialLaw.first_piola_l``: the corotational law):
    component-major evaluation (one (T,) array per component): corner positions gathered per
    component, F_cj = Σ_{a≥1} (x_a − x_0)_c ∇N_aj, P, per-corner forces V P ∇N_a summed into the
    nodes by one-dimensional scatter-adds per corner and component.  Other laws: the batched
    stress and ``einsum``.  Same values to rounding (tested)."""
    _check_x(x, body)
    law = get_material(body.law)
    if law.first_piola_l is None:
        # the batched (T,3,3) path: as fast for the polynomial laws (measured at r2: stable
        # neo-Hookean 1.15 vs 1.15–1.5 ms) and it compiles 3× faster
        F = deformation_gradient(x, body)
        P = law.first_piola(F, params.mu, params.lam)
        return _assemble(body.vol[:, None, None] * jnp.einsum("tcj,taj->tac", P, body.grad_n), body)
    # component-major: ~2.5× faster than the batched path at r2 for the corotational law
    B = _grad_n_t(body)
    Bl = [[B[a, j] for j in range(3)] for a in range(4)]
    tets = body.tets
    xc = [x[:, c] for c in range(3)]
    x0 = [xc[c][tets[:, 0]] for c in range(3)]
    d = [[xc[c][tets[:, a]] - x0[c] for c in range(3)] for a in range(1, 4)]
    f = keep_l([[d[0][c] * Bl[1][j] + d[1][c] * Bl[2][j] + d[2][c] * Bl[3][j] for j in range(3)] for c in range(3)])
    P = law.first_piola_l(f, params.mu, params.lam)
    VP = keep_l([[P[c][j] * body.vol for j in range(3)] for c in range(3)])
    # per-corner forces stay component-major: 12 one-dimensional scatter-adds (T,) → (N,)
    # instead of stacking them into (T,4,3) for one (T·4,3) scatter (the stack along the minor
    # axis alone cost ~0.6 ms at r2; gradient 3.4 → 2.7 ms on one core)
    cols = []
    for c in range(3):
        acc = jnp.zeros(body.rest.shape[0], VP[0][0].dtype)
        for a in range(4):
            acc = acc.at[tets[:, a]].add(VP[c][0] * Bl[a][0] + VP[c][1] * Bl[a][1] + VP[c][2] * Bl[a][2])
        cols.append(acc)
    return jnp.stack(cols, axis=-1)


def _deformation_gradient_l(x, body: TetBody):
    """F_cj = Σ_{a≥1} (x_a − x_0)_c ∇N_aj as nested lists of (T,) arrays (component-major)."""
    B = _grad_n_t(body)
    tets = body.tets
    xc = [x[:, c] for c in range(3)]
    x0 = [xc[c][tets[:, 0]] for c in range(3)]
    d = [[xc[c][tets[:, a]] - x0[c] for c in range(3)] for a in range(1, 4)]
    return [[d[0][c] * B[1, j] + d[1][c] * B[2, j] + d[2][c] * B[3, j] for j in range(3)] for c in range(3)]


def _energy(x, body: TetBody, params: FEMParams):
    """Elastic energy E(x) = Σ_e V_e Ψ(F_e) [J] of the body's ``law``.

    ``-jax.grad(energy)`` gives the nodal forces [N] through the hand-written stress path
    (:func:`gradient`); ``jax.jvp`` of that gradient gives exact Hessian–vector products;
    derivatives with respect to ``params`` (and the rest geometry) are exact.  The value is
    computed component-major (one (T,) array per entry of F: 1.5 → 0.5 ms for the stable
    neo-Hookean at r2, one core) and equals :func:`energy_reference` to rounding (tested).
    """
    _check_x(x, body)
    f = keep_l(_deformation_gradient_l(x, body))  # buffers: each entry is read by several sums
    return jnp.sum(body.vol * get_material(body.law).psi_l(f, params.mu, params.lam))


# the value from the component-major _energy, x-derivatives from ``gradient``, and derivatives
# with respect to params and the rest geometry (grad_n, vol) from energy_reference
energy = with_fast_gradient(energy_reference, gradient, value=_energy)
energy.__doc__ = _energy.__doc__


# ----------------------------------------------------------------------------------------
# Element Hessians: tangent moduli A = ∂P/∂F, their PSD projection, and the 12×12 blocks
#
# Index conventions.  vec F has entry 3i + j for F_ij (row-major), so A[..., 3i+j, 3k+l] =
# ∂P_ij/∂F_kl = ∂²Ψ/∂F_ij∂F_kl (symmetric, [Pa]).  The element Hessian is
# H_e = V_e Gᵀ A_e G with G the 9×12 map ∂ vec F/∂ x_e, G[(c,j),(a,d)] = δ_cd ∇N_aj, i.e.
#     H_e[3a+c, 3b+d] = V_e Σ_{j,k} ∇N_aj A[(c,j),(d,k)] ∇N_bk      [N/m],
# rows/columns 3a + c for local node a of ``body.tets[e]`` and component c.
#
# (A and A⁺ come from the law, tissuejax.materials; the kernels from tissuejax.math.)
#
# Performance notes (XLA CPU, measured at r2 = 15,360 tets, experiments/bench_hessian.py):
# * small batched contractions are sums of broadcast products over element-major (T, …)
#   arrays, not einsum/matmul: batched 3×3 / 9×9 dot_generals run several times slower
#   (G-contraction 12.9 ms as einsum, ~2.5–4.5 ms as broadcast sums; a batched matmul with a
#   transposed operand 17 ms against 2 ms);
# * XLA fuses a cheap producer into every element of a consumer that reads it many times, so
#   the (T,9,9) moduli and the contraction's intermediate are kept as buffers
#   (:func:`~tissuejax.math.materialize`; without it 40 ms instead of ~6 ms);
#   ``optimization_barrier`` does not prevent this on CPU;
# * ``jnp.stack`` along a minor axis of many pieces is slow (a select chain per element), so
#   per-element scalar code (Jacobi, SVD frame) runs on component-major (T,) arrays and is
#   stacked once.


def _element_blocks(A, grad_n, vol):
    """(T,9,9) moduli → (T,12,12) element Hessians in two passes (the intermediate kept as a
    buffer: fusing it into the 144 outputs recomputes it, measured 6.2 vs 4.5 ms at r2):
        B[t,c,j,b,d] = Σ_k A[(c,j),(d,k)] ∇N_bk,    H[t,(a,c),(b,d)] = V Σ_j ∇N_aj B[t,c,j,b,d]."""
    A = A.reshape(A.shape[:-2] + (3, 3, 3, 3))  # t c j d k
    gn = grad_n.astype(A.dtype)
    Bm = materialize(sum(A[:, :, :, None, :, k] * gn[:, None, None, :, None, k] for k in range(3)))  # t c j b d
    H = sum(gn[:, :, None, None, None, j] * Bm[:, None, :, j, :, :] for j in range(3))  # t a c b d
    return (H * vol.astype(A.dtype)[:, None, None, None, None]).reshape(A.shape[0], 12, 12)


def element_hessians(x, body: TetBody, params: FEMParams, project: bool = False, projection: str = "analytic"):
    """Element Hessians H_e = ∂²(V_e Ψ(F_e))/∂x_e² [N/m], shape (T,12,12).

    H_e = V_e Gᵀ A_e G with A_e = ∂P/∂F (:func:`tangent_moduli`, the derivative of
    :func:`first_piola`) and G[(c,j),(a,d)] = δ_cd ∇N_aj the map from the element's nodal
    positions to F; row/column 3a + c for local node a of ``body.tets[e]`` and component c.
    Summed over elements these give the Hessian of :func:`energy` (tests: ``jax.hessian``
    per element and ``jax.jvp(jax.grad(energy))`` products).

    ``project=True`` replaces A_e by its PSD part A_e⁺ (negative eigenvalues of the
    symmetric 9×9 clamped to zero, :func:`projected_tangent_moduli`), making every H_e PSD
    (it is then not the exact Hessian where elements are strongly compressed or inverted).
    ``projection`` selects how ("analytic" default, "eigh" reference).  The result has the
    dtype of x (μ, λ are cast to it); works under jit/vmap.
    """
    _check_x(x, body)
    F = deformation_gradient(x, body)
    mu = jnp.asarray(params.mu, F.dtype)
    lam = jnp.asarray(params.lam, F.dtype)
    if project:
        A = projected_tangent_moduli(body.law, F, mu, lam, projection)
    else:
        A = tangent_moduli(body.law, F, mu, lam)
    return _element_blocks(materialize(A), body.grad_n, body.vol)
