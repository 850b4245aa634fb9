r"""Static LEM solve (SPEC §4.2–4.3, 4.5): Pascal's principle, volume conservation, surface
tension, gravity, tool contact — one saddle-point system solved by the Schur complement with
the stiffness factor reused while only loads and tools change.

Equations (force form, symmetric).  Unknowns ΔL (n) [m] and one pressure ΔP [Pa]:

    K_s ΔL − a ΔP − E_C λ = b ,          K_s = diag(A_i E_i / L_i) + L_T(k)          [N]
    aᵀ ΔL = |D| ΔV ,                      a_i = A_i                                    [m³]
    ΔL_i = δ_i  (i ∈ C, the contacted LEs; δ_i = s_lo,i the tool entry point)          [m]

with L_T the graph Laplacian of the tension springs k_ij [N/m], b_i = A_i ρ g h_i the
hydrostatic load (h_i the depth of the free end below the highest surface point along g, so
b = ρ A ⊙ (P⁰ g − min_v g·x_v)), |D| the number of direction families (each tiles the volume, so
the constraint is on their mean, SPEC §4.4) and λ_i = −F_c,i the multipliers of the contacts:
F_c,i = b_i − (K_s ΔL)_i + A_i ΔP ≥ 0 is the inward force the tool applies to LE i, and the
force ON the tool is F_tool = Σ_{i∈C} F_c,i u_i (same convention as
:func:`tissuejax.tools.reaction_force`).

Schur complement.  K_s is block diagonal over the (family, side) groups and SPD; :func:`factorize`
inverts the blocks once (Cholesky, dense per block) and caches z = K_s⁻¹a, aᵀz and
Q = K_s⁻¹(A ⊙ P⁰) (n, 3), so the free part of the gravity solution is y = K_s⁻¹b =
ρ (Q g) − ρ (min_v g·x_v) z in O(n).  With the contact candidates c_1..c_M (static M) and the
active mask m, μ = (ΔP, λ) solves the (M+1) SPD system

    [ aᵀz        (m z_C)ᵀ                      ] [ΔP]   [ |D|ΔV − aᵀy ]
    [ m z_C   (m mᵀ)⊙K⁻¹_CC + diag((1−m)⊙diag K⁻¹_CC) ] [ λ ] = [ m (δ − y_C) ]

and ΔL = y + z ΔP + Σ_k m_k λ_k K_s⁻¹ e_{c_k} (rows of the block inverse: O(M·n)).  Without
contact this is SPEC §4.3's y = K⁻¹b, z = K⁻¹a, ΔP = (ΔV − aᵀy)/(aᵀz), ΔL = y + ΔP z.

Active set (SPEC §4.3).  Candidates: the M elements whose tool interval the free solution enters
deepest (``lax.top_k`` of ΔL_free − s_lo).  Start with the penetrating ones, solve, drop contacts
with F_c < 0, add free candidates that penetrate; repeat (``lax.while_loop``, at most
``max_iter`` times) on the M-dimensional restriction.  The final solve is differentiable with the
converged active set held fixed (``stop_gradient``).

Gradients.  The fixed-set solve carries a ``custom_jvp``: with x = (ΔL, ΔP, λ) it solves the same
saddle system for the tangent, K ẋ − a Ṗ − E_C λ̇ = ḃ − K̇ ΔL, aᵀẋ = |D|ΔV̇, ẋ_C = δ̇ (one block
back-substitution plus one small solve), so derivatives w.r.t. E, tension, density, gravity,
ΔV and the tool pose are exact whether or not the factor was computed inside the differentiated
function (the factor only provides K⁻¹; it must belong to the same E and tension).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .build import LEMBody
from .contact import ray_interval
from .geometry import LEMError

__all__ = [
    "LEMFactor",
    "LEMSolution",
    "stiffness",
    "stiffness_matrix",
    "factorize",
    "solve",
    "solve_imposed",
    "contact_stiffness",
    "gravity_load",
    "surface_displacement",
    "DEFAULT_GRAVITY",
]

DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


class LEMFactor(NamedTuple):
    """The reusable factorisation of K_s: ``Kinv`` (G, nmax, nmax) inverse blocks (zero padded),
    ``z`` = K_s⁻¹a (n,), ``aTz`` = aᵀz (), ``Q`` = K_s⁻¹(A ⊙ P⁰) (n, 3)."""

    Kinv: jax.Array
    z: jax.Array
    aTz: jax.Array
    Q: jax.Array


class LEMSolution(NamedTuple):
    """A static LEM solution.

    ``dL`` (n,) elongations ΔL [m] (> 0 outward); ``pressure`` ΔP [Pa]; ``surface_displacement``
    (Nv,3) [m] and ``surface_positions`` (Nv,3) [m] of the rendered surface vertices;
    ``end_positions`` (n,3) free ends p⁰ + ΔL u [m]; ``contact`` (n,) bool active contacts;
    ``element_forces`` (n,) F_c,i [N] the inward force of the tool on each element (0 off
    contact); ``tool_force`` (3,) [N] the force ON the tool; ``n_contacts``; ``iterations`` of
    the active set; ``converged`` (the active set stopped changing); ``max_penetration`` [m] the
    deepest end inside the tool among the non-contact elements (0 when the candidate set was
    large enough; raise ``max_contacts`` otherwise)."""

    dL: jax.Array
    pressure: jax.Array
    surface_displacement: jax.Array
    surface_positions: jax.Array
    end_positions: jax.Array
    contact: jax.Array
    element_forces: jax.Array
    tool_force: jax.Array
    n_contacts: jax.Array
    iterations: jax.Array
    converged: jax.Array
    max_penetration: jax.Array


# ----------------------------------------------------------------------------------------
# stiffness
def stiffness(body: LEMBody, params) -> tuple[jax.Array, jax.Array]:
    """(K_i = A_i E_i / L_i (n,) [N/m], k_ij = tension_ij · w_ij (P,) [N/m])."""
    E = jnp.asarray(params["E"], body.area.dtype)
    k = jnp.asarray(params["tension"], body.area.dtype)
    return body.area * E / body.length, k * body.pair_weight


def _tension_apply(body: LEMBody, kpair, x):
    """L_T(k) x: Σ_j k_ij (x_i − x_j) per element."""
    if body.n_pairs == 0:
        return jnp.zeros_like(x)
    i, j = body.pairs[:, 0], body.pairs[:, 1]
    f = kpair * (x[i] - x[j])
    return jnp.zeros_like(x).at[i].add(f).at[j].add(-f)


def stiffness_apply(body: LEMBody, kdiag, kpair, x):
    """K_s x [N] (sparse: diagonal plus the tension Laplacian)."""
    return kdiag * x + _tension_apply(body, kpair, x)


def stiffness_matrix(body: LEMBody, params) -> jax.Array:
    """The dense K_s (n, n) [N/m] (for tests and small bodies)."""
    kd, kp = stiffness(body, params)
    n = body.n
    K = jnp.diag(kd)
    if body.n_pairs:
        i, j = body.pairs[:, 0], body.pairs[:, 1]
        K = K.at[i, i].add(kp).at[j, j].add(kp).at[i, j].add(-kp).at[j, i].add(-kp)
    return K.reshape(n, n)


def _blocks(body: LEMBody, kdiag, kpair):
    """K_s as padded dense blocks (G, nmax, nmax) (identity on the padding)."""
    G, m = body.n_groups, body.nmax
    g, l = body.group, body.local
    Kb = jnp.zeros((G, m, m), kdiag.dtype).at[g, l, l].add(kdiag)
    if body.n_pairs:
        i, j = body.pairs[:, 0], body.pairs[:, 1]
        gi, li, lj = g[i], l[i], l[j]
        Kb = Kb.at[gi, li, li].add(kpair).at[gi, lj, lj].add(kpair).at[gi, li, lj].add(-kpair).at[gi, lj, li].add(-kpair)
    valid = body.group_index >= 0
    eye = jnp.eye(m, dtype=kdiag.dtype)
    return Kb + (~valid)[:, :, None] * eye[None]


def _to_blocks(body: LEMBody, r):
    """(n, ...) → (G, nmax, ...) padded with zeros."""
    idx = jnp.maximum(body.group_index, 0)
    valid = (body.group_index >= 0).reshape(body.group_index.shape + (1,) * (r.ndim - 1))
    return jnp.where(valid, r[idx], 0.0)


def _from_blocks(body: LEMBody, rb):
    return rb[body.group, body.local]


def kinv_apply(body: LEMBody, factor: LEMFactor, r):
    """K_s⁻¹ r for r (n,) or (n, k), by the cached inverse blocks."""
    rb = _to_blocks(body, r)
    if r.ndim == 1:
        out = jnp.einsum("gij,gj->gi", factor.Kinv, rb)
    else:
        out = jnp.einsum("gij,gjk->gik", factor.Kinv, rb)
    return _from_blocks(body, out)


def factorize(body: LEMBody, params) -> LEMFactor:
    """Factor K_s once (Cholesky of each (family, side) block, then its inverse) and cache
    z = K_s⁻¹a, aᵀz and Q = K_s⁻¹(A ⊙ P⁰).  Reusable while only loads, ΔV, gravity, density and
    tools change; factor again after changing E or tension.  Jittable; O(Σ_g n_g³)."""
    if body.n == 0:
        raise LEMError("the body has no long elements")
    kd, kp = stiffness(body, params)
    Kb = _blocks(body, kd, kp)
    Lc = jnp.linalg.cholesky(Kb)
    eye = jnp.broadcast_to(jnp.eye(body.nmax, dtype=kd.dtype), Kb.shape)
    Y = jax.scipy.linalg.solve_triangular(Lc, eye, lower=True)
    Kinv = jnp.einsum("gki,gkj->gij", Y, Y)  # (L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹
    valid = (body.group_index >= 0).astype(kd.dtype)
    Kinv = Kinv * valid[:, :, None] * valid[:, None, :]
    f = LEMFactor(Kinv, jnp.zeros(body.n, kd.dtype), jnp.zeros((), kd.dtype), jnp.zeros((body.n, 3), kd.dtype))
    z = kinv_apply(body, f, body.area)
    Q = kinv_apply(body, f, body.area[:, None] * body.end)
    return LEMFactor(Kinv, z, jnp.dot(body.area, z), Q)


factorize = functools.wraps(factorize)(jax.jit(factorize))


# ----------------------------------------------------------------------------------------
# loads
def _gravity_vec(gravity, dtype):
    if gravity is None:
        return jnp.zeros(3, dtype)
    g = jnp.asarray(gravity, dtype)
    if g.shape != (3,):
        raise LEMError(f"gravity must be a vector (3,) [m/s²] or None, got shape {g.shape}")
    return g


def gravity_load(body: LEMBody, density, gravity) -> jax.Array:
    """b_i = A_i ρ g h_i [N]: the hydrostatic load, h_i the depth of the free end below the highest
    surface point along the gravity vector g [m/s²] (b = ρ A ⊙ (P⁰g − min_v g·x_v))."""
    g = _gravity_vec(gravity, body.area.dtype)
    top = jnp.min(body.surface_nodes @ g)
    return density * body.area * (body.end @ g - top)


def _gravity_y(body: LEMBody, factor: LEMFactor, density, g):
    """K_s⁻¹ b in O(n) from the cached Q and z."""
    top = jnp.min(body.surface_nodes @ g)
    return density * (factor.Q @ g - top * factor.z)


# ----------------------------------------------------------------------------------------
# the fixed-active-set saddle solve
def _kinv_rows(body: LEMBody, factor: LEMFactor, cand):
    """Rows of K_s⁻¹ (M, n) at the candidate elements (zero outside their group)."""
    gc, lc = body.group[cand], body.local[cand]
    rows = factor.Kinv[gc[:, None], lc[:, None], body.local[None, :]]
    return jnp.where(body.group[None, :] == gc[:, None], rows, 0.0)


def _schur_matrix(factor: LEMFactor, rows, cand, mask):
    dt = factor.z.dtype
    m = mask.astype(dt)
    kcc = rows[:, cand]
    zc = factor.z[cand] * m
    M = cand.shape[0]
    S = jnp.zeros((M + 1, M + 1), dt)
    S = S.at[0, 0].set(factor.aTz)
    S = S.at[0, 1:].set(zc).at[1:, 0].set(zc)
    dk = jnp.diagonal(kcc) if M else jnp.zeros((0,), dt)
    S = S.at[1:, 1:].set(m[:, None] * m[None, :] * kcc + jnp.diag((1.0 - m) * dk))
    return S, m


def _spd_solve(S, r):
    """S⁻¹ r for the SPD Schur matrix (Cholesky; linear and transposable in r)."""
    Lc = jnp.linalg.cholesky(jax.lax.stop_gradient(S))
    w = jax.scipy.linalg.solve_triangular(Lc, r, lower=True)
    return jax.scipy.linalg.solve_triangular(Lc, w, lower=True, trans=1)


def _schur_solve(body: LEMBody, factor: LEMFactor, rows, cand, mask, y, rV, delta):
    """(x, ΔP, λ) of the saddle system given y = K⁻¹(rhs), the volume rhs rV and the imposed
    values δ (linear in (y, rV, δ) for a fixed factor and active set)."""
    S, m = _schur_matrix(factor, rows, cand, mask)
    r = jnp.concatenate([jnp.reshape(rV - jnp.dot(body.area, y), (1,)), m * (delta - y[cand])])
    mu = _spd_solve(S, r)
    dP, lam = mu[0], mu[1:] * m
    x = y + factor.z * dP + lam @ rows
    return x, dP, lam


@jax.custom_jvp
def _kkt(body, kdiag, kpair, b, rV, delta, y, factor, cand, mask):
    rows = _kinv_rows(body, factor, cand)
    return _schur_solve(body, factor, rows, cand, mask, y, rV, delta)


@_kkt.defjvp
def _kkt_jvp(primals, tangents):
    body, kdiag, kpair, b, rV, delta, y, factor, cand, mask = primals
    _, dkdiag, dkpair, db, drV, ddelta, _, _, _, _ = tangents
    rows = _kinv_rows(body, factor, cand)
    x, dP, lam = _schur_solve(body, factor, rows, cand, mask, y, rV, delta)
    rL = db - stiffness_apply(body, dkdiag, dkpair, x)
    dy = kinv_apply(body, factor, rL)
    dx, ddP, dlam = _schur_solve(body, factor, rows, cand, mask, dy, drV, ddelta)
    return (x, dP, lam), (dx, ddP, dlam)


# ----------------------------------------------------------------------------------------
def _active_set(body, factor, rows, cand, y, rV, s_lo_c, s_hi_c, score_c, max_iter, xtol, ftol):
    """Iterate the contact set on the candidate restriction (primal only)."""
    kcc = rows[:, cand]
    zc, yc = factor.z[cand], y[cand]

    def restricted(mask):
        S, m = _schur_matrix(factor, rows, cand, mask)
        r = jnp.concatenate([jnp.reshape(rV - jnp.dot(body.area, y), (1,)), m * (s_lo_c - yc)])
        mu = _spd_solve(S, r)
        lam = mu[1:] * m
        return yc + zc * mu[0] + kcc @ lam, -lam

    def cond(st):
        _, it, changed = st
        return changed & (it < max_iter)

    def step(st):
        mask, it, _ = st
        xc, F = restricted(mask)
        new = (mask & (F >= -ftol)) | (~mask & (xc > s_lo_c + xtol) & (xc < s_hi_c))
        return new, it + 1, jnp.any(new != mask)

    mask0 = score_c > 0
    mask, it, changed = jax.lax.while_loop(cond, step, (mask0, jnp.zeros((), jnp.int32), jnp.ones((), bool)))
    return mask, it, ~changed


def surface_displacement(body: LEMBody, dL) -> jax.Array:
    """Displacement (Nv,3) [m] of the surface vertices from element elongations ``dL`` (n,) [m]:
    d_v = Σ_e w_ve ΔL_e u_e, the barycentric / family blend of :mod:`tissuejax.lem.build`."""
    dL = jnp.asarray(dL)
    if body.map_rows.shape[0] == 0:
        return jnp.zeros_like(body.surface_nodes)
    u = body.direction
    return jax.ops.segment_sum((body.map_w * dL[body.map_cols])[:, None] * u[body.map_cols], body.map_rows, num_segments=body.surface_nodes.shape[0])


def _outputs(body, x, dP, lam, cand, mask, it, conv, s_lo, s_hi, hit, extra_pressure):
    dt = x.dtype
    n = body.n
    F = jnp.zeros(n, dt).at[cand].add(-lam * mask.astype(dt))
    contact = jnp.zeros(n, bool).at[cand].set(mask)
    u = body.direction
    tool_force = jnp.sum(F[:, None] * u, axis=0)
    ends = body.end + x[:, None] * u
    disp = surface_displacement(body, x)
    pen = jnp.where(hit & ~contact & (x > s_lo) & (x < s_hi), jnp.minimum(x - s_lo, s_hi - x), 0.0)
    return LEMSolution(
        dL=x,
        pressure=dP + extra_pressure,
        surface_displacement=disp,
        surface_positions=body.surface_nodes + disp,
        end_positions=ends,
        contact=contact,
        element_forces=F,
        tool_force=tool_force,
        n_contacts=jnp.sum(contact),
        iterations=it,
        converged=conv,
        max_penetration=jnp.max(pen, initial=0.0),
    )


def _solve(
    body: LEMBody,
    params,
    tool=None,
    *,
    factor: LEMFactor | None = None,
    gravity=DEFAULT_GRAVITY,
    baseline: bool = False,
    dV=0.0,
    max_contacts: int = 64,
    max_iter: int = 16,
    min_alignment: float = 0.5,
    forces=None,
) -> LEMSolution:
    """Static LEM equilibrium under gravity and an optional rigid ``tool`` (module docstring).

    ``params`` from :func:`~tissuejax.lem.make_params`; ``tool`` a Sphere, Plane, FlatPunch or
    BoxPunch (None: no contact); ``factor`` from :func:`factorize` for the same E and tension
    (None: factored here); ``gravity`` g [m/s²] (None: no gravity); ``baseline=True`` treats the
    input surface as the rest shape under gravity (SPEC §4.3 gravity baseline): displacements and
    forces are relative to the gravity-only solution, the pressure includes its ΔP_g;
    ``dV`` [m³] imposed volume change; ``forces`` (n,) [N] optional external forces on the
    element ends, inward positive (like F_c; b ← b − forces); ``max_contacts`` (static) the candidate count M;
    ``max_iter`` active-set iterations; ``min_alignment``: only elements whose free end lies on
    a facet with n·u ≥ this value can touch the tool (grazing elements of the other families,
    whose end would have to travel ~1/(n·u) times the surface motion, are left to those families;
    0.5 keeps at least one family at every surface point, since max_d |n_d| ≥ 1/√3).  Pure JAX: jit (``max_contacts``, ``max_iter``,
    ``baseline`` static), grad w.r.t. params, gravity, dV and the tool, vmap over any of them."""
    dt = body.area.dtype
    factor = jax.tree_util.tree_map(jax.lax.stop_gradient, factor)
    kd, kp = stiffness(body, params)
    g = gravity
    rho = jnp.asarray(params["density"], dt)
    rV = body.n_families * jnp.asarray(dV, dt)
    extra = jnp.zeros((), dt)
    if baseline:
        yg = _gravity_y(body, factor, rho, g)
        extra = -jnp.dot(body.area, yg) / factor.aTz  # ΔP_g of the gravity-only solution (ΔV = 0)
        b = jnp.zeros(body.n, dt)
        y = jnp.zeros(body.n, dt)
    else:
        b = gravity_load(body, rho, g)
        y = _gravity_y(body, factor, rho, g)
    if forces is not None:
        fext = jnp.asarray(forces, dt)
        if fext.shape != (body.n,):
            raise LEMError(f"forces has shape {fext.shape}; expected ({body.n},) [N], one per long element")
        b = b - fext
        y = y - kinv_apply(body, factor, fext)
    if tool is None:
        cand = jnp.zeros((0,), jnp.int32)
        mask = jnp.zeros((0,), bool)
        x, dP, lam = _kkt(body, kd, kp, b, rV, jnp.zeros((0,), dt), y, factor, cand, mask)
        return _outputs(body, x, dP, lam, cand, mask, jnp.zeros((), jnp.int32), jnp.ones((), bool), jnp.full(body.n, 1e30, dt), jnp.full(body.n, -1e30, dt), jnp.zeros(body.n, bool), extra)
    s_lo, s_hi, hit = ray_interval(tool, body.end, body.direction, body.length)
    hit = hit & (body.alignment >= min_alignment)
    M = int(min(max_contacts, body.n))
    if M < 1:
        raise LEMError(f"max_contacts must be ≥ 1, got {max_contacts}")
    ys = jax.lax.stop_gradient(y)
    free = ys + factor.z * (rV - jnp.dot(body.area, ys)) / factor.aTz
    s_lo_s, s_hi_s = jax.lax.stop_gradient(s_lo), jax.lax.stop_gradient(s_hi)
    score = jnp.where(hit & (free < s_hi_s), free - s_lo_s, -jnp.inf)
    _, cand = jax.lax.top_k(score, M)
    cand = cand.astype(jnp.int32)
    rows = _kinv_rows(body, factor, cand)
    xtol = 1e-9 * body.spacing
    ftol = 1e-9 * jax.lax.stop_gradient(jnp.max(kd)) * body.spacing
    mask, it, conv = _active_set(body, factor, rows, cand, ys, jax.lax.stop_gradient(rV), s_lo_s[cand], s_hi_s[cand], score[cand], max_iter, xtol, ftol)
    mask = jax.lax.stop_gradient(mask)
    x, dP, lam = _kkt(body, kd, kp, b, rV, s_lo[cand], y, factor, cand, mask)
    return _outputs(body, x, dP, lam, cand, mask, it, conv, s_lo, s_hi, hit, extra)


def _solve_imposed(body: LEMBody, params, elements, values, factor, gravity, dV) -> LEMSolution:
    """Equilibrium with the elongations of ``elements`` (k,) held at ``values`` (k,) [m]
    (bilateral imposed displacements, SPEC §4.3); ``element_forces`` are the forces F_c that hold
    them (inward positive).  Differentiable like :func:`solve`."""
    dt = body.area.dtype
    factor = jax.tree_util.tree_map(jax.lax.stop_gradient, factor)
    kd, kp = stiffness(body, params)
    g = gravity
    rho = jnp.asarray(params["density"], dt)
    cand = jnp.asarray(elements, jnp.int32).reshape(-1)
    vals = jnp.asarray(values, dt).reshape(-1)
    if cand.shape != vals.shape:
        raise LEMError(f"elements {cand.shape} and values {vals.shape} must have the same length")
    mask = jnp.ones(cand.shape, bool)
    b = gravity_load(body, rho, g)
    y = _gravity_y(body, factor, rho, g)
    x, dP, lam = _kkt(body, kd, kp, b, body.n_families * jnp.asarray(dV, dt), vals, y, factor, cand, mask)
    return _outputs(body, x, dP, lam, cand, mask, jnp.zeros((), jnp.int32), jnp.ones((), bool), jnp.full(body.n, 1e30, dt), jnp.full(body.n, -1e30, dt), jnp.zeros(body.n, bool), jnp.zeros((), dt))


_solve_jit = jax.jit(_solve, static_argnames=("baseline", "max_contacts", "max_iter", "min_alignment"))
_solve_imposed_jit = jax.jit(_solve_imposed)


def _prep(body, params, factor, gravity, dV):
    if not isinstance(body, LEMBody):
        raise LEMError(f"body must be an LEMBody from lem.build, got {type(body).__name__}")
    for key in ("E", "tension", "density"):
        if key not in params:
            raise LEMError(f"params lacks {key!r}; build them with lem.make_params(body)")
    if factor is None:
        factor = factorize(body, params)
    return factor, _gravity_vec(gravity, body.area.dtype), jnp.asarray(dV, body.area.dtype)


def solve(
    body: LEMBody,
    params,
    tool=None,
    *,
    factor: LEMFactor | None = None,
    gravity=DEFAULT_GRAVITY,
    baseline: bool = False,
    dV=0.0,
    max_contacts: int = 64,
    max_iter: int = 16,
    min_alignment: float = 0.5,
    forces=None,
) -> LEMSolution:
    factor, g, dV = _prep(body, params, factor, gravity, dV)
    return _solve_jit(
        body, params, tool, factor=factor, gravity=g, baseline=bool(baseline), dV=dV, max_contacts=int(max_contacts), max_iter=int(max_iter), min_alignment=float(min_alignment), forces=forces
    )


solve.__doc__ = _solve.__doc__


def solve_imposed(body: LEMBody, params, elements, values, *, factor: LEMFactor | None = None, gravity=None, dV=0.0) -> LEMSolution:
    """Equilibrium with the elongations of ``elements`` (k,) held at ``values`` (k,) [m]
    (bilateral imposed displacements, SPEC §4.3); ``element_forces`` are the forces F_c that hold
    them (inward positive).  Differentiable like :func:`solve`; gravity off by default."""
    factor, g, dV = _prep(body, params, factor, gravity, dV)
    return _solve_imposed_jit(body, params, jnp.asarray(elements, jnp.int32), jnp.asarray(values, body.area.dtype), factor, g, dV)


def _contact_stiffness(body: LEMBody, params, tool, *, factor, gravity, direction=None, max_contacts: int = 64, min_alignment: float = 0.5) -> jax.Array:
    """Effective normal stiffness at the tool contact k = d|F|/d(depth) [N/m] for the current
    active set: the derivative of the tool force along the push direction d (default −F̂, the
    direction that deepens the contact) when the tool moves along d, projected on F̂.  0 without
    contact.  One forward-mode derivative of :func:`solve` (exact, no finite differences)."""
    kw = dict(factor=factor, gravity=gravity, max_contacts=max_contacts, min_alignment=min_alignment)
    sol = _solve(body, params, tool, **kw)
    F = sol.tool_force
    nF = jnp.linalg.norm(F)
    Fh = F / jnp.where(nF > 0, nF, 1.0)
    d = -Fh if direction is None else jnp.asarray(direction, F.dtype) / jnp.linalg.norm(jnp.asarray(direction, F.dtype))

    def force(s):
        return _solve(body, params, tool.translate(s * d), **kw).tool_force

    _, dF = jax.jvp(force, (jnp.zeros((), F.dtype),), (jnp.ones((), F.dtype),))
    return jnp.where(nF > 0, jnp.dot(Fh, dF), 0.0)


_contact_stiffness_jit = jax.jit(_contact_stiffness, static_argnames=("max_contacts", "min_alignment"))


def contact_stiffness(body: LEMBody, params, tool, *, factor: LEMFactor | None = None, gravity=DEFAULT_GRAVITY, direction=None, max_contacts: int = 64, min_alignment: float = 0.5) -> jax.Array:
    factor, g, _ = _prep(body, params, factor, gravity, 0.0)
    d = None if direction is None else jnp.asarray(direction, body.area.dtype)
    return _contact_stiffness_jit(body, params, tool, factor=factor, gravity=g, direction=d, max_contacts=int(max_contacts), min_alignment=float(min_alignment))


contact_stiffness.__doc__ = _contact_stiffness.__doc__
