r"""Newton–Raphson minimisation of Φ(x) = E(x; θ, s) + Q(x) under Dirichlet constraints — the one
non-linear solver behind static resolution (seed eq. (20)) and implicit Euler (seed eqs. (18)–(19)).

Q is an optional quadratic added by implicit Euler (the incremental potential):

    Q(x) = ½ Σ_i c_i m_i ‖x_i − y_i‖² + ½ κ (x − x₀)ᵀ K₀ (x − x₀)

(c = 1/h² + α/h, y the inertial target, κ = β/h with K₀ the tangent at the step start: Rayleigh
damping αM + βK).  Iteration k (seed eq. (20), SPEC §5.3):

    R_k = free ⊙ ∇Φ(x_k)                      residual force [N] on the free DOFs
    stop if ‖R_k‖ ≤ atol + rtol · f_ref        (f_ref: the larger of ‖R₀‖ and the external load norm)
    K   = ∇²Φ(x_k)            full Newton,  or  K refreshed every m iterations (modified Newton)
    solve K Δ = −R_k           CG (Jacobi / block-Jacobi / AMG), multicolour SOR or direct LU
    x_{k+1} = x_k + ω Δ        ω from a backtracking (Armijo) line search on Φ, halving from
                               ``omega`` down to ``omega_min`` (the seed's relaxation weight)

Indefinite tangents: with ``project="auto"`` (default) Newton assembles the exact tangent and,
only in an iteration where it proves indefinite (CG meets pᵀAp ≤ 0, or the step is not a descent
direction), re-assembles it with every element Hessian projected to positive semi-definite
(measured: the base beam sag converges in 12 exact-Newton iterations, but in 42 with the
projection always on, because compressed elements keep it active at the solution).
``project=True`` always projects; ``project=False`` never does.  Projection makes every element Hessian positive
semi-definite before assembly (clamped eigenvalues of ∂P/∂F for FEM, max(t,0) and
max(t′,0) for springs, curvature term dropped for contact), so the assembled K is PSD on the free
DOFs and CG, SOR and the Cholesky-like LU stay well defined; Newton then converges linearly rather
than quadratically while elements are compressed past their stability limit.  Matrix-free CG
(exact Hessian–vector products, no projection possible) relies on CG's negative-curvature
truncation (:func:`~tissuejax.linalg.linear.cg`).  If the step is not a descent direction the
solver falls back to the preconditioned gradient.

Gradients: :func:`minimize` attaches an implicit-function-theorem derivative to the solution —
for any tangent of (system, θ, targets, Q), ẋ solves ∇²Φ ẋ = −∂(∇Φ)/∂(·) on the free DOFs
(ẋ = target tangent on prescribed DOFs), through ``lax.custom_linear_solve`` so both ``jax.jvp``
and ``jax.grad`` work and no Newton or CG iteration is ever unrolled.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .. import trial
from ..linalg import linear, sparse
from . import options
from . import system as sysm

__all__ = ["Newton", "NewtonOptions", "FLAT_DEFAULTS", "NewtonInfo", "Quadratic", "minimize", "STATUS"]

STATUS = {
    0: "converged",
    1: "maximum iterations reached",
    2: "non-finite residual (NaN/inf): the state diverged",
    3: "line search failed: no decrease of the energy along the Newton direction",
    4: "not solved: the predicted start would cross a contact barrier (a mesh tool moves too far in one step)",
}


@dataclasses.dataclass(frozen=True)
class Newton:
    """Newton solver settings (static: part of the compiled function's identity), composed of
    small objects (:mod:`tissuejax.solvers.options`)::

        Newton(linear=CG(precond=LaggedFactor(corotate=True)), rtol=1e-8)

    ``linear``: the inner solver, :class:`~tissuejax.solvers.options.CG` (default, block-Jacobi
    preconditioned), :class:`~tissuejax.solvers.options.SOR` or
    :class:`~tissuejax.solvers.options.Direct`.  ``method``: ``"newton"`` (tangent every
    iteration) or ``"modified"`` (tangent every ``refresh`` iterations; SPEC default m = 5).
    Converge when ‖R‖ ≤ atol + rtol·f_ref [N], in at most ``max_iter`` iterations.  ``omega``:
    first trial step (the seed's relaxation weight); ``omega_min``: smallest step of the
    halving (Armijo ``armijo``) line search (SPEC: 1/16).  ``project``: PSD projection of the
    element tangents (True, False, or "auto": only where the tangent proves indefinite).
    ``tangent_rtol``: CG tolerance of the implicit-function-theorem tangent solves.

    With ``CG(precond=LaggedFactor(), matrix_free=True)`` CG uses exact Hessian–vector products
    and the tangent is assembled only when the factor is refreshed (measured at the r2 beam: S1
    2.3 → 0.9 s, S2 10 → 3.4 s).  :func:`NewtonOptions` builds the same object from the flat
    keywords of a scene's ``[solver]`` table; :meth:`flat` gives them back."""

    linear: options.LinearSolver = options.CG()
    method: str = "newton"
    refresh: int = 5
    max_iter: int = 20
    rtol: float = 1e-6
    atol: float = 1e-10
    omega: float = 1.0
    omega_min: float = 1.0 / 16.0
    line_search: bool = True
    project: bool | str = "auto"
    armijo: float = 1e-4
    tangent_rtol: float = 1e-10

    def __post_init__(self):
        checks = [
            (isinstance(self.linear, options.LinearSolver), f"linear must be a LinearSolver (CG(), SOR(), Direct()), got {self.linear!r}"),
            (self.method in ("newton", "modified"), f"method must be 'newton' or 'modified', got {self.method!r}"),
            (self.max_iter >= 1 and self.refresh >= 1, "max_iter and refresh must be >= 1"),
            (0 < self.omega_min <= self.omega <= 1, f"need 0 < omega_min <= omega <= 1, got omega={self.omega}, omega_min={self.omega_min}"),
            (self.rtol >= 0 and self.atol >= 0, "tolerances must be non-negative"),
            (self.project in (True, False, "auto"), f"project must be True, False or 'auto', got {self.project!r}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"Newton: {msg}")

    # the flat view the solver kernels read (one name per [solver] key)
    @property
    def precond(self) -> str:
        """Name of CG's preconditioner ("none" for SOR and direct)."""
        return self.linear.precond.name if isinstance(self.linear, options.CG) else "none"

    @property
    def operator(self) -> str:
        """ "assembled", or "matrix_free" (CG with Hessian–vector products)."""
        return "assembled" if self.linear.assembled else "matrix_free"

    @property
    def lin_rtol(self) -> float:
        return self.linear.rtol

    @property
    def lin_maxiter(self) -> int:
        return self.linear.maxiter

    @property
    def forcing(self) -> bool:
        return self.linear.forcing

    @property
    def lagged(self) -> options.LaggedFactor | None:
        """The lagged-factor preconditioner, when CG uses one."""
        p = getattr(self.linear, "precond", None)
        return p if isinstance(p, options.Preconditioner) and p.lagged else None

    def flat(self) -> dict[str, Any]:
        """The flat keywords of :func:`NewtonOptions` (the scene's ``[solver]`` keys)."""
        own = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "linear"}
        return FLAT_DEFAULTS | own | self.linear.flat()


FLAT_DEFAULTS: dict[str, Any] = {
    "method": "newton",
    "refresh": 5,
    "linear": "cg",
    "precond": "block_jacobi",
    "operator": "assembled",
    "max_iter": 20,
    "rtol": 1e-6,
    "atol": 1e-10,
    "lin_rtol": 1e-6,
    "lin_maxiter": 1000,
    "forcing": False,
    "sor_omega": 1.5,
    "omega": 1.0,
    "omega_min": 1.0 / 16.0,
    "line_search": True,
    "project": "auto",
    "armijo": 1e-4,
    "tangent_rtol": 1e-10,
    "lu_refresh_iters": 20,
    "lu_corotate": True,
}
"""The flat keywords of :func:`NewtonOptions` and their defaults."""


def NewtonOptions(**flat: Any) -> Newton:
    """A :class:`Newton` from flat keywords, one per key of a scene's ``[solver]`` table
    (:data:`FLAT_DEFAULTS`): ``linear`` = "cg" | "sor" | "direct" with ``precond`` ("none",
    "jacobi", "block_jacobi", "amg", "lu" or a registered name), ``operator`` ("assembled" |
    "matrix_free"), ``lin_rtol``, ``lin_maxiter``, ``forcing``, ``sor_omega``,
    ``lu_refresh_iters``, ``lu_corotate``, and the :class:`Newton` fields.  Raises ValueError
    ("NewtonOptions: ...") naming a bad value."""
    unknown = [k for k in flat if k not in FLAT_DEFAULTS]
    if unknown:
        raise TypeError(f"NewtonOptions got unknown keyword(s) {unknown}; valid: {list(FLAT_DEFAULTS)}")
    kw = FLAT_DEFAULTS | flat
    checks = [
        (kw["linear"] in options.LINEAR_SOLVERS, f"linear must be one of {', '.join(repr(n) for n in options.LINEAR_SOLVERS)}, got {kw['linear']!r}"),
        (kw["precond"] in options.PRECONDITIONERS, f"precond must be one of {list(options.PRECONDITIONERS)}, got {kw['precond']!r}"),
        (kw["operator"] in ("assembled", "matrix_free"), f"operator must be 'assembled' or 'matrix_free', got {kw['operator']!r}"),
        (not (kw["operator"] == "matrix_free" and kw["linear"] != "cg"), "operator='matrix_free' works only with linear='cg' (SOR and direct need the assembled matrix)"),
        (0 < kw["sor_omega"] < 2, f"SOR needs 0 < sor_omega < 2, got {kw['sor_omega']}"),
        (kw["lin_rtol"] > 0, "tolerances must be non-negative (lin_rtol > 0)"),
        (kw["lu_refresh_iters"] >= 0, f"lu_refresh_iters must be >= 0 (refactor after a CG solve longer than this), got {kw['lu_refresh_iters']}"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(f"NewtonOptions: {msg}")
    if kw["linear"] == "cg":
        pc_cls = options.PRECONDITIONERS[kw["precond"]]
        pc = pc_cls(refresh_iters=kw["lu_refresh_iters"], corotate=kw["lu_corotate"]) if pc_cls is options.LaggedFactor else pc_cls()
        lin: options.LinearSolver = options.CG(precond=pc, rtol=kw["lin_rtol"], maxiter=kw["lin_maxiter"], forcing=kw["forcing"], matrix_free=kw["operator"] == "matrix_free")
    elif kw["linear"] == "sor":
        lin = options.SOR(omega=kw["sor_omega"], rtol=kw["lin_rtol"], max_sweeps=kw["lin_maxiter"], forcing=kw["forcing"])
    elif kw["linear"] == "direct":
        lin = options.Direct(rtol=kw["lin_rtol"], forcing=kw["forcing"])
    else:  # a registered solver class without flat keys of its own
        lin = options.LINEAR_SOLVERS[kw["linear"]](rtol=kw["lin_rtol"], forcing=kw["forcing"])
    own = {k: kw[k] for k in ("method", "refresh", "max_iter", "rtol", "atol", "omega", "omega_min", "line_search", "project", "armijo", "tangent_rtol")}
    try:
        return Newton(linear=lin, **own)
    except ValueError as err:
        raise ValueError(f"NewtonOptions: {str(err).removeprefix('Newton: ')}") from None


class NewtonInfo(NamedTuple):
    """Diagnostics returned with every solve.

    iterations; converged (bool); status (int, see :data:`STATUS`); residuals (max_iter+1,) the
    residual norms ‖R_k‖ [N] (NaN after exit); inner_iterations (max_iter,) CG iterations / SOR
    sweeps per Newton iteration; step_sizes (max_iter,) the accepted ω; negative_curvature (int)
    the number of inner solves that hit pᵀAp ≤ 0; f_ref [N] the force scale of the relative
    tolerance."""

    iterations: jax.Array
    converged: jax.Array
    status: jax.Array
    residuals: jax.Array
    inner_iterations: jax.Array
    step_sizes: jax.Array
    negative_curvature: jax.Array
    f_ref: jax.Array
    factor: Any = None


class Quadratic(NamedTuple):
    """The implicit-Euler quadratic Q (module docstring): cm (N,) = c·m [kg/s²], y (N,3) [m],
    x0 (N,3) [m], kappa = β/h [1/s... dimensionless×K], k0 (B,3,3) tangent blocks at x0 or None."""

    cm: jax.Array
    y: jax.Array
    x0: jax.Array
    kappa: Any = None
    k0: Any = None


# ------------------------------------------------------------------------------------------
def _phi(system, params, load, quad, x):
    e = sysm.energy(system, params, x, load)
    if quad is not None:
        d = x - quad.y
        e = e + 0.5 * jnp.sum(quad.cm[:, None] * d * d)
        if quad.k0 is not None:
            dx = x - quad.x0
            e = e + 0.5 * quad.kappa * jnp.sum(dx * sparse.matvec(system.pattern, quad.k0, dx))
    return e


def _grad(system, params, load, quad, x):
    return jax.grad(lambda y: _phi(system, params, load, quad, y))(x)


def _values(system, params, quad, x, project, exact=False, blocks=None):
    """Assembled, Dirichlet-applied tangent values of Φ at x, with the node-diagonal blocks of
    the contact (dynamic) terms' Gauss–Newton Hessians — without them when ``exact`` (the
    implicit-function-theorem tangent adds their exact product, :func:`_assembled_operator`)."""
    diag = None if quad is None else quad.cm
    v = sysm.hessian_values(system, params, x, project=project, diag=diag, include_dynamic=not exact, dynamic_blocks=blocks)
    if quad is not None and quad.k0 is not None:
        v = v + quad.kappa * quad.k0
    return sparse.apply_dirichlet(system.pattern, v, system.fixed)


def _assembled_operator(system, params, x, values, exact=False, blocks=None):
    """The product of the assembled ``values`` plus the contact (dynamic) terms at x: their
    off-diagonal Gauss–Newton blocks (``blocks``, or found here), or with ``exact`` their exact
    Hessian–vector product."""
    op = sparse.operator(system.pattern, values)
    if not sysm.has_dynamic(system):
        return op
    if not exact:
        return op.with_extra(sysm.element_blocks(system, params, x) if blocks is None else blocks)
    free = sysm.free_mask(system, x.dtype)
    dyn = [(spec, body) for spec, body in zip(system.specs, system.bodies) if spec.dynamic]

    def hv(v):
        g = lambda y: sum(jax.grad(lambda z, spec=spec, body=body: spec.energy(z, body, params[spec.name]))(y) for spec, body in dyn)  # noqa: E731
        return free * jax.jvp(g, (x,), (free * v,))[1]

    return op.with_extra([hv])


def _operator(opts, system, params, load, quad, x, values, blocks=None):
    free = sysm.free_mask(system, x.dtype)
    if opts.operator == "assembled":
        return _assembled_operator(system, params, x, values, blocks=blocks)

    def mv(v):
        hv = jax.jvp(lambda y: _grad(system, params, load, quad, y), (x,), (free * v,))[1]
        return free * hv + (1.0 - free) * v

    return mv


_lazy_cond = linear.lazy_cond  # (defined with the inner solvers; see its docstring)


def _inner_solve(opts, system, values, matvec, b, amg, plan, rtol, P=None):
    return opts.linear.solve(system, values, matvec, b, amg, plan, rtol, P)


class _State(NamedTuple):
    x: jax.Array
    k: jax.Array
    values: Any
    res: jax.Array
    res_prev: jax.Array
    hist: jax.Array
    inner: jax.Array
    steps: jax.Array
    neg: jax.Array
    status: jax.Array
    done: jax.Array
    factor: jax.Array
    last_inner: jax.Array
    g: jax.Array
    phi: jax.Array
    x_ref: Any  # positions the lagged LU factor was assembled at (corotated LU), else None
    prepared: Any = None  # the prepared bodies of the terms sharing a broad phase, else None


def _newton(opts: NewtonOptions, system, params, x_fixed, x_start, load, quad, amg, plan, factor=None, f_ref=None):
    """The Newton loop (jittable).  Returns (x, NewtonInfo)."""
    dt = x_start.dtype
    free = sysm.free_mask(system, dt)
    x = sysm.apply_fixed(system, x_start, x_fixed)
    assembled = opts.operator == "assembled"
    # terms that share a broad phase along a segment (contact): prepared at x0 here, then once
    # per iteration over the swept step x → x + ω d, which covers every line-search trial point
    # and the next iteration's x (one candidate query per iteration, not one per evaluation)
    shared = sysm.has_prepare(system)
    prepared0 = sysm.prepare(system, params, x, x) if shared else None
    system_full = system
    system = sysm.with_prepared(system_full, prepared0) if shared else system_full
    g0 = free * _grad(system, params, load, quad, x)
    # force scale: the larger of the initial residual and the external (load-term) forces
    gl = jnp.zeros_like(x)
    for spec, body in zip(system.specs, system.bodies):
        if spec.load:
            gl = gl + jax.grad(lambda y, spec=spec, body=body: spec.energy(y, body, params[spec.name]))(x)
    # (a given f_ref replaces ‖R₀‖: a warm start close to x* keeps the tolerance of the cold solve)
    n0 = jnp.linalg.norm(g0)
    f_ref = jnp.maximum(n0 if f_ref is None else jnp.where(f_ref > 0, f_ref, n0), load * jnp.linalg.norm(free * gl))
    tol = opts.atol + opts.rtol * f_ref
    r0 = jnp.linalg.norm(g0)
    if assembled:  # placeholder of the right shape; iteration 0 always assembles
        shape = jax.eval_shape(lambda: _values(system, params, quad, x, opts.project is True))
        values0 = jnp.zeros(shape.shape, shape.dtype)
    else:
        values0 = jnp.zeros((), dt)
    n = opts.max_iter
    nan_vec = jnp.full((n + 1,), jnp.nan, dt)
    st = _State(
        x=x,
        k=jnp.asarray(0, jnp.int32),
        values=values0,
        res=r0,
        res_prev=r0,
        hist=nan_vec.at[0].set(r0),
        inner=jnp.zeros((n,), jnp.int32),
        steps=jnp.zeros((n,), dt),
        neg=jnp.asarray(0, jnp.int32),
        status=jnp.where(jnp.isfinite(r0), jnp.where(r0 <= tol, 0, 1), 2).astype(jnp.int32),
        done=(r0 <= tol) | ~jnp.isfinite(r0),
        factor=jnp.asarray(-1 if factor is None else factor, jnp.int32),
        last_inner=jnp.asarray(0, jnp.int32),
        g=g0,
        phi=_phi(system, params, load, quad, x),
        x_ref=None,
        prepared=prepared0,
    )
    lagged = opts.lagged
    use_lu = lagged is not None
    # matrix-free CG with a lagged LU: the tangent is assembled only when the factor is refreshed
    lu_mf = use_lu and not assembled
    if use_lu and lagged.corotate:  # one host look-up per solve; refreshed factors update it
        st = st._replace(x_ref=x if factor is None else linear.lu_reference(st.factor, x))

    def cond(s: _State):
        return (s.k < n) & ~s.done

    def body(s: _State):
        x = s.x
        system = sysm.with_prepared(system_full, s.prepared) if shared else system_full
        g = s.g  # projected gradient and Φ at x are carried from the previous iteration
        # ``idle``: this member already stopped.  Unbatched the body never runs then; under
        # ``vmap`` it runs for every member while any is active (and its result is discarded),
        # so an idle member must not keep the batched inner loops (CG, line search) iterating.
        idle = s.done
        # the contact (dynamic) terms' Gauss–Newton blocks at x, once per iteration (PSD: every
        # use below, projected or not, shares them)
        blocks = sysm.element_blocks(system, params, x) if assembled and sysm.has_dynamic(system) else None
        if assembled:
            refresh = ((opts.method == "newton") | (s.k % opts.refresh == 0)) & ~idle
            values = (
                _lazy_cond(refresh, lambda: _values(system, params, quad, x, opts.project is True, blocks=blocks), s.values)
                if opts.method == "modified"
                else _values(system, params, quad, x, opts.project is True, blocks=blocks)
            )
        else:
            values = s.values
        matvec = _operator(opts, system, params, load, quad, x, values, blocks)
        if opts.forcing:
            eta = jnp.clip(0.9 * (s.res / s.res_prev) ** 2, opts.lin_rtol, 0.1)
            eta = jnp.where(s.k == 0, 0.1, eta)
        else:
            eta = jnp.asarray(opts.lin_rtol, dt)
        eta = jnp.where(idle, jnp.finfo(dt).max, eta)  # idle: the inner solve exits at once
        handle = s.factor
        P = None
        if use_lu:  # (re)factor only when there is none or the lagged one needed too many CG iterations
            need = ((s.factor < 0) | (s.last_inner > lagged.refresh_iters)) & ~idle
            if lu_mf:
                factor_fn = lambda: linear.lu_factor(system.pattern, _values(system, params, quad, x, opts.project is True), x)
            else:
                factor_fn = lambda: linear.lu_factor(system.pattern, values, x)
            handle = _lazy_cond(need, factor_fn, s.factor)
            x_ref = jnp.where(need, x, s.x_ref) if lagged.corotate else None
            rot = linear.node_rotations(system.pattern, x, x_ref) if lagged.corotate else None
            P = linear.lu_preconditioner(handle, rot)
        else:
            x_ref = s.x_ref
        d, info = _inner_solve(opts, system, values, matvec, -g, amg, plan, eta, P)
        d = free * d
        slope = jnp.sum(g * d)
        bad_dir = ~(slope < 0) | ~jnp.all(jnp.isfinite(d))
        if (assembled or lu_mf) and opts.project == "auto":
            # the exact tangent was indefinite (CG met negative curvature, or the step is not a
            # descent direction): redo this iteration with PSD-projected element Hessians
            def projected():
                vp = _values(system, params, quad, x, True, blocks=blocks)
                dp, ip = _inner_solve(opts, system, vp, _assembled_operator(system, params, x, vp, blocks=blocks), -g, amg, plan, eta, P)
                return free * dp, ip

            redo = (info.negative_curvature | bad_dir) & ~idle
            d, info = _lazy_cond(redo, projected, (d, info))
            info = info._replace(negative_curvature=redo)
            slope = jnp.sum(g * d)
            bad_dir = ~(slope < 0) | ~jnp.all(jnp.isfinite(d))
        # not a descent direction (failed inner solve): fall back to the scaled gradient
        gg = jnp.sum(g * g)
        d = _lazy_cond(bad_dir & ~idle, lambda: -g * (gg / jnp.maximum(jnp.sum(g * matvec(g)), 1e-30 * gg)), d)
        slope = jnp.sum(g * d)
        phi0 = s.phi
        tolE = 64 * jnp.finfo(dt).eps * jnp.abs(phi0)

        # backtracking from a0: the first pass evaluates a0 itself, so Φ is traced once
        def ls_cond(c):  # (the floor ω_min is relative to a step bound: a CCD-cut a0 still backtracks)
            a, phi_a, _, k = c
            ok = phi_a <= phi0 + opts.armijo * a * slope + tolE
            return ((k == 0) | (~ok & (a > opts.omega_min * bound * 1.0000001))) & ~idle

        def ls_body(c):
            a, _, pa0, k = c
            a = jnp.where(k == 0, a, a * 0.5)
            with trial.trial_points():  # undefined energies read +inf here (rejected), not an error
                pa = _phi(system, params, load, quad, x + a * d)
            pa = jnp.where(jnp.isfinite(pa), pa, jnp.inf)
            return a, pa, jnp.where(k == 0, pa, pa0), k + 1

        a0 = jnp.asarray(opts.omega, dt)
        if shared:  # the candidates of every point of the swept step [x, x + ω d]; a step whose
            # swept candidates overflow their buffers is cut by 4 until they fit (at most 8 times)
            def sweep(a):
                return sysm.prepare(system_full, params, x, x + a * d)

            def too_long(c):
                a, prep, k = c
                return ~sysm.prepared_valid(prep) & (k < 8) & ~idle

            def shorten(c):
                a, _, k = c
                return a * 0.25, sweep(a * 0.25), k + 1

            a0, prepared, _ = jax.lax.while_loop(too_long, shorten, (a0, sweep(a0), jnp.asarray(0, jnp.int32)))
            system = sysm.with_prepared(system_full, prepared)
        else:
            prepared = s.prepared
        bound = jnp.ones((), dt)
        if sysm.has_step_bound(system):  # a barrier: no trial point may cross (CCD step bound)
            bound = _lazy_cond(~idle, lambda: sysm.step_bound(system, params, x, d).astype(dt), jnp.ones((), dt))
            a0 = a0 * bound
        if opts.line_search:
            inf = jnp.asarray(jnp.inf, dt)
            a, phi_a, pa0, _ = jax.lax.while_loop(ls_cond, ls_body, (a0, inf, inf, jnp.asarray(0, jnp.int32)))
            ls_ok = jnp.isfinite(phi_a) & (phi_a <= phi0 + opts.armijo * a * slope + tolE)
        else:
            a, ls_ok = a0, jnp.asarray(True)
            phi_a = pa0 = _phi(system, params, load, quad, x + a0 * d)
        # the gradient at the accepted point — or, when the line search failed, at the full step:
        # near convergence the energy decrease drowns in round-off (Φ sums terms much larger than
        # their difference), so the full step is taken if it reduces the residual force (one
        # gradient traced for both cases)
        x_try = jnp.where(ls_ok, x + a * d, x + a0 * d)
        with trial.trial_points():
            g_try = free * _grad(system, params, load, quad, x_try)
        r_try = jnp.linalg.norm(g_try)
        rescue = ~ls_ok & jnp.isfinite(r_try) & (r_try < s.res) if opts.line_search else jnp.asarray(False)
        accepted = ls_ok | rescue
        x_new = jnp.where(accepted, x_try, x)
        phi_new = jnp.where(ls_ok, phi_a, jnp.where(rescue, pa0, phi0))
        g_new = jnp.where(accepted, g_try, g)
        a = jnp.where(rescue, a0, a)
        ls_ok = accepted
        r_new = jnp.linalg.norm(g_new)
        finite = jnp.isfinite(r_new) & jnp.all(jnp.isfinite(x_new))
        conv = finite & (r_new <= tol)
        status = jnp.where(~finite, 2, jnp.where(conv, 0, jnp.where(ls_ok, 1, 3))).astype(jnp.int32)
        # keep the last good state when the step produced non-finite values
        x_keep = jnp.where(finite, x_new, x)
        g_keep = jnp.where(finite, g_new, g)
        phi_keep = jnp.where(finite, phi_new, phi0)
        return _State(
            x=x_keep,
            k=s.k + 1,
            values=values,
            res=jnp.where(finite, r_new, s.res),
            res_prev=s.res,
            hist=s.hist.at[s.k + 1].set(r_new),
            inner=s.inner.at[s.k].set(info.iterations),
            steps=s.steps.at[s.k].set(a),
            neg=s.neg + info.negative_curvature.astype(jnp.int32) + bad_dir.astype(jnp.int32),
            status=status,
            done=conv | ~finite | (~ls_ok & opts.line_search),
            factor=handle,
            last_inner=info.iterations,
            g=g_keep,
            phi=phi_keep,
            x_ref=x_ref,
            prepared=prepared,
        )

    s = jax.lax.while_loop(cond, body, st)
    info = NewtonInfo(s.k, s.status == 0, s.status, s.hist, s.inner, s.steps, s.neg, f_ref, s.factor)
    return s.x, info


# ------------------------------------------------------------------------------------------
# implicit differentiation of the minimiser
def _residual(system, params, x_fixed, load, quad, x):
    free = sysm.free_mask(system, x.dtype)
    r = free * _grad(system, params, load, quad, x)
    if x_fixed is None:
        return r
    return r + (1.0 - free) * (x - x_fixed)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _attach(opts, x_star, system, params, x_fixed, load, quad, factor):
    return x_star


@_attach.defjvp
def _attach_jvp(opts, primals, tangents):
    x_star, system, params, x_fixed, load, quad, factor = primals
    _, d_sys, d_params, d_xf, d_load, d_quad, _ = tangents
    # re-attach the implicit derivative to x* inside the rule, so a derivative of this tangent
    # (second order: e.g. d/dθ of a contact stiffness dF/dδ) sees x*'s own dependence on θ
    x = _attach(opts, x_star, system, params, x_fixed, load, quad, factor)
    free = sysm.free_mask(system, x.dtype)
    if sysm.has_prepare(system):  # one broad-phase query at x* for every product below
        prepared = sysm.prepare(system, params, x, x)
        share = lambda s: sysm.with_prepared(s, prepared)  # noqa: E731
    else:
        share = lambda s: s  # noqa: E731
    _, rhs = jax.jvp(lambda s, p, xf, l, q: _residual(share(s), p, xf, l, q, x), (system, params, x_fixed, load, quad), (d_sys, d_params, d_xf, d_load, d_quad))
    system = share(system)
    # with x_fixed None the prescribed DOFs stay where they are (_residual is 0 there): no
    # target tangent, and no Hessian–vector product of it per direction
    dx_fixed = None if x_fixed is None else -(1.0 - free) * rhs

    def hv(v):  # exact (unprojected) Hessian–vector product of Φ at the solution
        return jax.jvp(lambda y: _grad(system, params, load, quad, y), (x,), (v,))[1]

    b = -free * rhs if dx_fixed is None else -free * rhs - free * hv(dx_fixed)

    if opts.operator == "assembled":
        # not stop-gradient: custom_linear_solve differentiates the matvec (the tangent's own
        # dependence on x* and θ) for higher-order derivatives; the solve itself is never unrolled
        values = _values(system, params, quad, x, project=False, exact=True)
        matvec = _assembled_operator(system, params, x, values, exact=True)
    else:
        values = None

        def matvec(v):
            return free * hv(free * v) + (1.0 - free) * v

    def solve(mv, rhs_):
        if isinstance(opts.linear, options.Direct) and values is not None:
            # one host factorisation of the exact tangent shared by every right-hand side (under
            # jacfwd the tangents arrive batched in one callback)
            return linear.direct(system.pattern, values, rhs_)[0]
        if opts.lagged is not None:
            # the solve's own lagged factor (corotated to x*) preconditions CG: a few host
            # triangular solves instead of a fresh factorisation per derivative
            sg = jax.lax.stop_gradient
            xs = sg(x)
            # no factor yet (the solve converged before building one): factor the PSD tangent once
            handle = _lazy_cond(factor < 0, lambda: linear.lu_factor(system.pattern, sg(_values(system, params, quad, xs, True)), xs), factor)
            rot = linear.node_rotations(system.pattern, xs, linear.lu_reference(handle, xs)) if opts.lagged.corotate else None
            P = linear.lu_preconditioner(handle, rot)
            return linear.cg(mv, rhs_, None, P, rtol=opts.tangent_rtol, maxiter=max(10 * opts.lin_maxiter, 2000))[0]
        if values is not None:  # (matvec is this Operator: CG on component-major vectors, as in the solve)
            P = linear.make_preconditioner("block_jacobi", system.pattern, values, components=True)
            return linear.cg(matvec.components, rhs_.T, None, P, rtol=opts.tangent_rtol, maxiter=max(10 * opts.lin_maxiter, 2000))[0].T
        return linear.cg(mv, rhs_, None, None, rtol=opts.tangent_rtol, maxiter=max(10 * opts.lin_maxiter, 2000))[0]

    dx_free = jax.lax.custom_linear_solve(matvec, b, solve, symmetric=True)
    # the primal output is the re-attached x as well (an outer derivative of a jvp's primal)
    return x, free * dx_free if dx_fixed is None else free * dx_free + dx_fixed


def minimize(opts: NewtonOptions, system, params, x_fixed, x_start, load=1.0, quad: Quadratic | None = None, amg=None, plan=None, factor=None, f_ref=None):
    """Minimise Φ = E(·; θ, load) + Q from ``x_start`` with the prescribed DOFs at ``x_fixed``.

    Returns (x*, :class:`NewtonInfo`).  Pure and jittable (``opts`` static); x* carries the
    implicit-function-theorem derivative with respect to system, params, x_fixed, load and quad.
    ``amg`` (a lagged AMG hierarchy), ``plan`` (an SOR plan) and ``factor`` (the handle of a
    lagged LU factorisation, ``info.factor`` of a previous solve, for ``precond="lu"``) are
    solver data, not differentiated.  ``f_ref`` [N] (default, or where ≤ 0: ‖R(x_start)‖) sets the force
    scale of the relative tolerance: pass ``info.f_ref`` of a cold solve when warm-starting near
    x*, so the warm solve stops at the same residual instead of a tighter one."""
    if (opts.operator == "assembled" or opts.lagged is not None) and not system.assembled:
        raise ValueError("NewtonOptions(operator='assembled') and precond='lu' need Hessian hooks on every non-linear term; use operator='matrix_free' with another preconditioner")
    if isinstance(opts.linear, options.SOR) and plan is None:
        raise ValueError("linear='sor' needs an SOR plan: linear.sor_plan(system.pattern)")
    sg = jax.lax.stop_gradient
    load = jnp.asarray(load, x_start.dtype)
    x_sol, info = _newton(opts, sg(system), sg(params), sg(x_fixed), sg(x_start), sg(load), sg(quad), sg(amg), plan, factor, None if f_ref is None else sg(jnp.asarray(f_ref, x_start.dtype)))
    handle = info.factor if info.factor is not None else jnp.asarray(-1, jnp.int32)
    x = _attach(opts, x_sol, system, params, x_fixed, load, quad, handle)
    return x, info
