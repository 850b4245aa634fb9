r"""Mass–spring networks (SPEC §2, seed eqs. (1)–(3)) as energy and dissipation functions.

A :class:`SpringBody` is a list of springs between *points*: the N movable nodes followed by
A fixed anchor points (``anchors``, e.g. the femur points of the two-layer thigh model).
Spring ``s`` joins points ``pairs[s, 0]`` and ``pairs[s, 1]``; an index ≥ N refers to anchor
``index − N``.  For spring s with current length l, rest length l⁰ and ΔL = l − l⁰:

* ``relative`` — the seed's eq. (2) form: tension t = k ε, ε = ΔL / l⁰, with k [N] the
  force at 100 % strain.  Energy ½ k l⁰ ε².  (Classic constant k_s = k / l⁰ [N/m].)
* ``linear`` — classic Hooke spring: t = k ΔL, k [N/m].  Energy ½ k ΔL².
* ``hyperbolic`` — SPEC §2.4 law A (default thigh volume spring):
  t = g(ΔL) = k ΔL / (1 − |ΔL|/Δ_max), k [N/m], Δ_max [m]; stiffens without bound as
  |ΔL| → Δ_max (incompressibility).  Past |ΔL| = (1 − η) Δ_max the law is continued
  linearly with the slope it has there (finite, NaN-safe).  ``compression_only`` springs
  use k ΔL in tension.
* ``exponential`` — SPEC §2.4 law B, symmetric Fung-like: t = sign(ΔL) (k/β)(e^{β|ΔL|} − 1),
  β [1/m] ≥ 0 (β = 0 is the linear spring; a series keeps small β exact).
* ``polynomial`` — SPEC §2.4 law C: t = k ΔL + k3 ΔL³, k3 [N/m³] ≥ 0.

Pluggable laws: :func:`register_law` adds ``name -> (energy(ΔL, params), tension)``; energy is
the primitive, the tension is its derivative (autodiff).  Forces are ``-jax.grad`` of
:func:`energy`; the force on node i from a stretched spring points toward j (restoring).

Damping is a Rayleigh dissipation function D(x, v) with forces −∂D/∂v (seed eq. (2)):
relative form D = ½ c l⁰ ε̇², ε̇ = (v_i − v_j)·u / l⁰ (c [N·s], seed default), or the
un-normalised form D = ½ c ((v_i − v_j)·u)² (c [N·s/m]) with ``damping_normalised=False``.
Node drag (seed eq. (1) d_i) is :func:`drag_dissipation` D = ½ Σ d_i ‖v_i‖².
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._fastpath import with_fast_gradient
from ..mesh import Mesh, SurfaceMesh

__all__ = [
    "SpringBody",
    "make_body",
    "make_params",
    "energy",
    "energy_reference",
    "gradient",
    "tensions",
    "dissipation",
    "drag_dissipation",
    "register_law",
    "SPRING_LAWS",
    "thigh_network",
    "spring_lengths",
    "rigidity_from_modulus",
]

_ETA = 1e-3  # hyperbolic law: linear continuation past (1 − η) Δ_max


def _hyperbolic_energy(dl, p):
    k, dmax = p["k"], p["dmax"]
    a = jnp.abs(dl)
    ac = (1.0 - _ETA) * dmax

    # ∫₀^a k t/(1 − t/dmax) dt = k(−dmax·a − dmax² ln(1 − a/dmax))
    def prim(t):
        return k * (-dmax * t - dmax**2 * jnp.log1p(-t / dmax))

    ain = jnp.minimum(a, ac)
    e_in = prim(ain)
    g_c = k * ac / (1.0 - ac / dmax)
    s_c = k / (1.0 - ac / dmax) ** 2  # dg/dΔ at ac
    da = jnp.maximum(a - ac, 0.0)
    e_out = g_c * da + 0.5 * s_c * da**2
    e = e_in + e_out
    if p.get("compression_only") is not None:
        co = p["compression_only"]
        e = jnp.where((co > 0) & (dl > 0), 0.5 * k * dl**2, e)
    return e


def _exponential_energy(dl, p):
    k, beta = p["k"], p["beta"]
    a = jnp.abs(dl)
    x = beta * a
    # E = (k/β²)(e^x − 1 − x) = k a² φ(x), φ(x) = Σ x^n/(n+2)!: a series for small x avoids the
    # cancellation of the closed form (exact linear limit as β → 0); the second where keeps the
    # unused branch finite under autodiff
    small = jnp.abs(x) < 1e-2
    xs = jnp.where(small, 1.0, x)
    bs = jnp.where(small, 1.0, beta)
    closed = k * (jnp.expm1(xs) - xs) / bs**2
    phi = 0.5 + x * (1 / 6 + x * (1 / 24 + x * (1 / 120 + x * (1 / 720 + x * (1 / 5040 + x / 40320)))))
    return jnp.where(small, k * a**2 * phi, closed)


def _polynomial_energy(dl, p):
    return 0.5 * p["k"] * dl**2 + 0.25 * p["k3"] * dl**4


SPRING_LAWS: dict[str, tuple[Callable, tuple[str, ...]]] = {
    "linear": (lambda dl, p: 0.5 * p["k"] * dl**2, ("k",)),
    "relative": (lambda dl, p: 0.5 * p["k"] * dl**2 / p["rest"], ("k",)),
    "hyperbolic": (_hyperbolic_energy, ("k", "dmax")),
    "exponential": (_exponential_energy, ("k", "beta")),
    "polynomial": (_polynomial_energy, ("k", "k3")),
}
"""name → (energy(ΔL, params) per spring [J], required parameter names)."""


def register_law(name: str, energy_fn: Callable, required: tuple[str, ...]) -> None:
    """Add a spring law: ``energy_fn(dl, params) -> (S,)`` energy per spring [J] for
    elongations ``dl`` [m]; ``params`` is the dict of per-spring arrays (plus ``rest``)."""
    SPRING_LAWS[name] = (energy_fn, tuple(required))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class SpringBody:
    """Springs between N nodes and A fixed anchors (see module docstring).

    pairs (S,2) int32; rest (S,) rest lengths [m]; anchors (A,3) anchor positions [m]
    (A may be 0); n_nodes static; law static; damping_normalised static.
    """

    pairs: jax.Array
    rest: jax.Array
    anchors: jax.Array
    n_nodes: int = dataclasses.field(metadata=dict(static=True))
    law: str = dataclasses.field(default="relative", metadata=dict(static=True))
    damping_normalised: bool = dataclasses.field(default=True, metadata=dict(static=True))

    @property
    def n_springs(self) -> int:
        return int(self.pairs.shape[0])


def make_body(
    rest_positions: np.ndarray,
    pairs: np.ndarray,
    *,
    anchors: np.ndarray | None = None,
    law: str = "relative",
    damping_normalised: bool = True,
    rest_lengths: np.ndarray | None = None,
) -> SpringBody:
    """Build a spring body.  ``pairs`` index nodes 0..N−1 and anchors N..N+A−1.  Rest
    lengths default to the distances in the rest configuration; zero-length springs are an
    error (their direction is undefined)."""
    if law not in SPRING_LAWS:
        raise ValueError(f"unknown spring law {law!r}; valid laws: {list(SPRING_LAWS)}")
    X = np.asarray(rest_positions, dtype=float)
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise ValueError(f"rest positions must be a finite (N,3) array, got shape {X.shape}")
    A = np.zeros((0, 3)) if anchors is None else np.asarray(anchors, dtype=float).reshape(-1, 3)
    pairs = np.asarray(pairs)
    if pairs.ndim != 2 or pairs.shape[1] != 2 or pairs.shape[0] == 0:
        raise ValueError(f"pairs must be a non-empty (S,2) integer array, got shape {pairs.shape}")
    pts = np.concatenate([X, A])
    if np.any(pairs < 0) or np.any(pairs >= pts.shape[0]):
        s = int(np.nonzero(np.any((pairs < 0) | (pairs >= pts.shape[0]), axis=1))[0][0])
        raise ValueError(f"spring {s} joins points {pairs[s].tolist()} outside 0..{pts.shape[0] - 1} (nodes then anchors)")
    if np.any(np.all(pairs >= X.shape[0], axis=1)):
        raise ValueError("a spring joins two anchors; it would carry no degree of freedom")
    L = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1) if rest_lengths is None else np.asarray(rest_lengths, float)
    if np.any(L <= 0):
        s = int(np.nonzero(L <= 0)[0][0])
        raise ValueError(f"spring {s} has zero rest length; remove it or give a positive rest length")
    return SpringBody(
        pairs=jnp.asarray(pairs, dtype=jnp.int32),
        rest=jnp.asarray(L),
        anchors=jnp.asarray(A),
        n_nodes=int(X.shape[0]),
        law=law,
        damping_normalised=damping_normalised,
    )


def rigidity_from_modulus(body: SpringBody, E) -> np.ndarray:
    """The ``relative``-law rigidities k_s = E l⁰_s² [N] of a network standing in for a continuum
    of Young's modulus ``E`` [Pa] (scalar or per spring): the engineering default of seed eq. (2)
    (SPEC §2.2) — a spring of cross-section ~ l⁰² carries t = E ε l⁰² at strain ε."""
    rest = np.asarray(body.rest)
    return np.asarray(E, dtype=float) * rest**2


def make_params(body: SpringBody, k, c=0.0, **law_params) -> dict:
    """Per-spring parameter dict (a PyTree): ``k``, ``c`` and the law's extra parameters
    (``dmax``, ``beta``, ``k3``, optional ``compression_only``), each scalar or (S,).

    Values are checked eagerly, so call it outside ``jit``; inside ``jit``/``vmap`` build the
    dict of arrays directly."""
    S = body.n_springs
    required = SPRING_LAWS[body.law][1]
    out = {"k": k, "c": c, **law_params}
    missing = [r for r in required if r not in out]
    if missing:
        raise ValueError(f"spring law {body.law!r} needs parameters {list(required)}; missing {missing}")
    res = {}
    for name, v in out.items():
        a = jnp.asarray(v, dtype=body.rest.dtype)
        if a.ndim == 0:
            a = jnp.full((S,), a)
        if a.shape != (S,):
            raise ValueError(f"spring parameter {name!r} must be a scalar or shape ({S},), got {a.shape}")
        res[name] = a
    if np.any(np.asarray(res["k"]) < 0):
        raise ValueError("spring stiffness k must be >= 0")
    if body.law == "hyperbolic" and np.any(np.asarray(res["dmax"]) <= 0):
        raise ValueError("hyperbolic spring: dmax must be > 0 m")
    if body.law == "exponential" and np.any(np.asarray(res["beta"]) < 0):
        raise ValueError("exponential spring: beta must be >= 0 1/m (beta = 0 is the linear spring)")
    return res


def _points(x, body: SpringBody):
    if x.shape != (body.n_nodes, 3):
        raise ValueError(f"positions have shape {tuple(x.shape)}; this spring body has {body.n_nodes} nodes: pass ({body.n_nodes}, 3)")
    return jnp.concatenate([x, body.anchors.astype(x.dtype)]) if body.anchors.shape[0] else x


def spring_lengths(x, body: SpringBody):
    """Current spring lengths l [m] (S,), NaN-safe at l → 0 (l = √(‖d‖² + tiny))."""
    p = _points(x, body)
    d = p[body.pairs[:, 0]] - p[body.pairs[:, 1]]
    return jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-30)


def energy_reference(x, body: SpringBody, params: Mapping) -> jax.Array:
    """Plain autodiff-able elastic energy of the network [J] (the reference for tests)."""
    dl = spring_lengths(x, body) - body.rest
    fn, _ = SPRING_LAWS[body.law]
    p = dict(params)
    p["rest"] = body.rest
    return jnp.sum(fn(dl, p))


def gradient(x, body: SpringBody, params: Mapping) -> jax.Array:
    """∂E/∂x [N] (minus the spring forces), shape (N,3): g_i = Σ_s ± t_s d_s / l_s with the law's
    tension t_s = g(ΔL_s).  Component-major: one (S,) array per coordinate (gathered from the
    point columns) and one 1-D scatter-add per coordinate (measured at the r2 edges, one core,
    float64: 0.31 ms against 0.54 ms for the (3, S) layout and 0.79 ms for plain autodiff)."""
    pts = _points(x, body)
    i0, i1 = body.pairs[:, 0], body.pairs[:, 1]
    pc = [pts[:, c] for c in range(3)]
    d = [pc[c][i0] - pc[c][i1] for c in range(3)]
    l = jnp.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2] + 1e-30)
    fn, _ = SPRING_LAWS[body.law]
    p = dict(params)
    p["rest"] = body.rest
    t = jax.grad(lambda dl: jnp.sum(fn(dl, p)))(l - body.rest)
    a = t / l
    idx = jnp.concatenate([i0, i1])
    zero = jnp.zeros((pts.shape[0],), pts.dtype)
    g = [zero.at[idx].add(jnp.concatenate([a * d[c], -a * d[c]])) for c in range(3)]
    return jnp.stack(g, axis=-1)[: body.n_nodes]


def _energy(x, body: SpringBody, params: Mapping) -> jax.Array:
    """Elastic energy of the network [J] (sum of per-spring law energies of ΔL = l − l⁰).

    ``jax.grad`` with respect to ``x`` takes the fast :func:`gradient` path; ``jax.jvp`` of
    the gradient gives exact Hessian–vector products; parameter derivatives are exact."""
    return energy_reference(x, body, params)


energy = with_fast_gradient(_energy, gradient)
energy.__doc__ = _energy.__doc__


def tensions(x, body: SpringBody, params: Mapping) -> jax.Array:
    """Scalar tension t_s = ∂E/∂l [N] of every spring (positive when stretched)."""
    dl = spring_lengths(x, body) - body.rest
    fn, _ = SPRING_LAWS[body.law]
    p = dict(params)
    p["rest"] = body.rest
    return jax.grad(lambda d: jnp.sum(fn(d, p)))(dl)


def dissipation(x, v, body: SpringBody, params: Mapping) -> jax.Array:
    """Rayleigh dissipation function D(x, v) [W/2·…, J/s] of the spring dampers; the damping
    force is −∂D/∂v.  Relative form (default) D = ½ Σ c l⁰ ε̇², ε̇ = (v_i − v_j)·u/l⁰;
    un-normalised D = ½ Σ c ((v_i − v_j)·u)²."""
    p = _points(x, body)
    vv = jnp.concatenate([v, jnp.zeros_like(body.anchors, dtype=v.dtype)]) if body.anchors.shape[0] else v
    d = p[body.pairs[:, 0]] - p[body.pairs[:, 1]]
    l = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-30)
    u = d / l[:, None]
    rate = jnp.sum((vv[body.pairs[:, 0]] - vv[body.pairs[:, 1]]) * u, axis=-1)
    c = params.get("c", 0.0)
    if body.damping_normalised:
        return 0.5 * jnp.sum(c * rate**2 / body.rest)
    return 0.5 * jnp.sum(c * rate**2)


def drag_dissipation(v, d) -> jax.Array:
    """Node drag (seed eq. (1)): D = ½ Σ d_i ‖v_i‖², d_i [N·s/m] scalar or (N,)."""
    d = jnp.broadcast_to(jnp.asarray(d, v.dtype), v.shape[:1])
    return 0.5 * jnp.sum(d[:, None] * v * v)


def edge_body(mesh: Mesh | SurfaceMesh, law: str = "relative", **kw) -> SpringBody:
    """Springs on the unique edges of a tetrahedral or surface mesh."""
    edges = mesh.edges if isinstance(mesh, Mesh) else mesh.edges()
    return make_body(mesh.nodes, edges, law=law, **kw)


__all__.append("edge_body")


def thigh_network(
    surface: SurfaceMesh,
    axis_point=(0.0, 0.0, 0.0),
    axis_dir=(0.0, 0.0, 1.0),
    thickness: float | np.ndarray = 0.03,
    volume_law: str = "hyperbolic",
) -> tuple[SpringBody, SpringBody]:
    """The seed's two-layer thigh network (SPEC §2.4).

    Layer 1: linear ("linear", N/m) springs on the surface edges (uniform parameters).
    Layer 2: one nonlinear spring per surface node to a fixed anchor moved inward toward the
    thigh axis (through ``axis_point`` along ``axis_dir``) by ``thickness`` [m] (scalar or per
    node).  Returns ``(surface_body, volume_body)``; the total energy is the sum of both
    bodies' :func:`energy` (give each its own parameter dict).
    """
    X = surface.nodes
    a = np.asarray(axis_dir, float)
    a = a / np.linalg.norm(a)
    rel = X - np.asarray(axis_point, float)
    radial = rel - np.outer(rel @ a, a)
    r = np.linalg.norm(radial, axis=1)
    if np.any(r <= 0):
        raise ValueError("a surface node lies on the thigh axis; the inward direction is undefined")
    t = np.broadcast_to(np.asarray(thickness, float), r.shape)
    if np.any(t <= 0) or np.any(t >= r):
        raise ValueError("thickness must be > 0 and smaller than each node's distance to the axis")
    anchors = X - radial / r[:, None] * t[:, None]
    n = X.shape[0]
    surf = make_body(X, surface.edges(), law="linear", damping_normalised=False)
    vol = make_body(X, np.stack([np.arange(n), n + np.arange(n)], axis=1), anchors=anchors, law=volume_law, damping_normalised=False)
    return surf, vol


# ----------------------------------------------------------------------------------------
# Element Hessians (tangent stiffness blocks)
def element_hessians(x, body: SpringBody, params: Mapping, project: bool = False) -> jax.Array:
    """Per-spring Hessians of the elastic energy [N/m], shape (S,6,6).

    With d = p_i − p_j, l = ‖d‖, u = d/l and the law's tension t = ∂E_s/∂l and stiffness
    t' = ∂²E_s/∂l² (autodiff of the law energy, as in :func:`gradient`):
        K_s = t' u uᵀ + (t/l)(I − u uᵀ),     H_s = [[K_s, −K_s], [−K_s, K_s]],
    rows/columns 3a + c for the spring's two points a = 0 (``pairs[s,0]``), 1 and component
    c.  Rows of an anchor point (index ≥ N) are dropped by the assembly (their connectivity
    entry is −1 in :func:`hessian_conn`).  ``project=True`` uses max(t', 0) and max(t/l, 0)
    (SPEC: "use max(s, 0) in the Jacobian"), so every H_s is PSD (a compressed spring's
    negative geometric stiffness t/l < 0 is dropped).  Elastic energy only, not damping.
    """
    pts = _points(x, body)
    d = pts[body.pairs[:, 0]] - pts[body.pairs[:, 1]]
    l = jnp.sqrt(jnp.sum(d * d, axis=-1) + 1e-30)
    fn, _ = SPRING_LAWS[body.law]
    p = dict(params)
    p["rest"] = body.rest
    dl = l - body.rest.astype(l.dtype)
    # the law energy is a sum of per-spring terms, so the jvp with ones is the diagonal t'
    t, tp = jax.jvp(jax.grad(lambda z: jnp.sum(fn(z, p))), (dl,), (jnp.ones_like(dl),))
    t, tp = t.astype(l.dtype), tp.astype(l.dtype)
    a = t / l
    if project:
        a = jnp.maximum(a, 0.0)
        tp = jnp.maximum(tp, 0.0)
    u = d / l[:, None]
    uu = u[:, :, None] * u[:, None, :]
    K = tp[:, None, None] * uu + a[:, None, None] * (jnp.eye(3, dtype=l.dtype) - uu)
    sgn = jnp.asarray([[1.0, -1.0], [-1.0, 1.0]], l.dtype)
    H = sgn[None, :, None, :, None] * K[:, None, :, None, :]  # (S,2,3,2,3)
    return H.reshape(-1, 6, 6)


def hessian_conn(body: SpringBody) -> np.ndarray:
    """Connectivity (S,2) int of the spring Hessian blocks for the sparse assembly:
    ``body.pairs`` with anchor indices (≥ N) replaced by −1 (host NumPy)."""
    pairs = np.asarray(body.pairs).astype(np.int64)
    return np.where(pairs >= body.n_nodes, -1, pairs)


__all__ += ["element_hessians", "hessian_conn"]
