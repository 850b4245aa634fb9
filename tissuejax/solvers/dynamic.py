r"""Time integration of M ẍ + D ẋ + ∇E(x) = 0 (seed eq. (16)) with Rayleigh damping D = αM + βK.

**Implicit Euler** (seed eqs. (18)–(19)) as minimisation of the incremental potential

    x₁ = argmin_x  ½ h⁻² ‖x − x̃‖²_M + E(x) + (1/2h) (x − x₀)ᵀ(αM + βK₀)(x − x₀),   x̃ = x₀ + h v₀
    v₁ = (x₁ − x₀)/h

(external loads are energy terms of E; K₀ is the PSD-projected tangent at x₀).  Its stationarity
condition is exactly M(v₁ − v₀)/h = f(x₁) − (αM + βK₀) v₁.  ``iterations=1`` with the Newton step
taken from x₀ and no line search is the Baraff–Witkin linearised step
(M/h² + K)(x₁ − x₀) = f₀ + M v₀/h (SPEC §5.2); more iterations converge the non-linear step.
Unconditionally stable for linear problems (Y₁ = Y₀/(1 + hλ)).

**Explicit**: symplectic Euler v₁ = v₀ + h M⁻¹ f(x₀, v₀), x₁ = x₀ + h v₁ (stable for
h < 2/ω_max), and the seed's forward Euler x₁ = x₀ + h v₀ (unconditionally unstable for an
undamped oscillator; kept for comparison).  :func:`stable_time_step` estimates ω_max² = λ_max(M⁻¹K)
by power iteration (or bounds it by Gershgorin row sums, SPEC §5.1).

Prescribed DOFs follow ``x_fixed`` targets given per step (time-varying Dirichlet); their
velocity is the finite difference of the targets.  All steps are pure and jittable with the time
step h a traced argument (halving it does not recompile); :func:`rollout` scans steps with optional
``jax.checkpoint`` so gradients through long rollouts keep bounded memory.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ..errors import TimeStepError
from ..linalg import sparse
from . import newton
from . import system as sysm
from .newton import Newton

__all__ = [
    "State",
    "initial_state",
    "ImplicitOptions",
    "implicit_step",
    "explicit_step",
    "stable_time_step",
    "check_time_step",
    "rollout",
    "TimeStepError",
]


class State(NamedTuple):
    """Dynamic state: x (N,3) positions [m], v (N,3) velocities [m/s], t time [s]."""

    x: jax.Array
    v: jax.Array
    t: jax.Array


def initial_state(x0, v0=None, t0=0.0) -> State:
    """A :class:`State` with strongly typed arrays (x0's dtype), so a jitted step is traced once
    (a weakly typed Python-float time would retrace on the second call)."""
    x0 = jnp.asarray(x0)
    v0 = jnp.zeros_like(x0) if v0 is None else jnp.asarray(v0, x0.dtype)
    return State(x0, v0, jnp.asarray(t0, dtype=x0.dtype))


@dataclasses.dataclass(frozen=True)
class ImplicitOptions:
    """Implicit Euler settings (static).  alpha [1/s] mass-proportional and beta [s]
    stiffness-proportional Rayleigh damping; ``iterations=1`` (with ``baraff_witkin=True``) is the
    linearised Baraff–Witkin step; otherwise Newton runs up to ``newton.max_iter`` iterations from
    the inertial guess x̃ = x₀ + h v₀."""

    alpha: float = 0.0
    beta: float = 0.0
    baraff_witkin: bool = False
    newton: Newton = Newton(max_iter=10, rtol=1e-6)

    def __post_init__(self):
        if self.alpha < 0 or self.beta < 0:
            raise ValueError(f"Rayleigh damping needs alpha >= 0 (1/s) and beta >= 0 (s), got {self.alpha}, {self.beta}")

    @property
    def newton_options(self) -> Newton:
        if self.baraff_witkin:
            return dataclasses.replace(self.newton, max_iter=1, line_search=False, method="newton")
        return self.newton


def implicit_step(opts: ImplicitOptions, system, params, state: State, h, x_fixed=None, amg=None, plan=None, factor=None):
    """One implicit Euler step of size ``h`` [s] (module docstring).  ``x_fixed`` (N,3): targets of
    the prescribed DOFs at t + h (default: held where they are).  Returns (State, NewtonInfo).
    Differentiable (implicitly) with respect to params, state, h and x_fixed.  ``factor``: the
    LU handle of the previous step (``info.factor``) for ``precond="lu"``."""
    x0, v0, t0 = state
    dt = x0.dtype
    h = jnp.asarray(h, dt)
    t0 = jnp.asarray(t0, dt)
    m = system.mass
    c = 1.0 / h**2 + opts.alpha / h
    x_tilde = x0 + h * v0
    y = (x_tilde / h**2 + (opts.alpha / h) * x0) / c
    k0 = None
    kappa = None
    if opts.beta > 0:
        if not system.assembled:
            raise ValueError("stiffness-proportional damping (beta > 0) needs Hessian hooks on every non-linear term")
        k0 = sysm.hessian_values(system, params, x0, project=True, include_dynamic=False)  # contact is not damped
        kappa = opts.beta / h
    quad = newton.Quadratic(cm=c * m, y=y, x0=x0, kappa=kappa, k0=k0)
    xf = x_fixed if x_fixed is not None else x0
    x_start = x0 if opts.baraff_witkin else x_tilde
    if sysm.has_step_bound(system) and not opts.baraff_witkin:
        # a barrier needs an intersection-free start: the predictor pulled back along x0 → x̃
        # to the continuous-collision bound (x0 itself is intersection-free)
        x_start = x0 + sysm.step_bound(system, params, x0, x_tilde - x0) * (x_tilde - x0)
    x1, info = newton.minimize(opts.newton_options, system, params, xf, x_start, quad=quad, amg=amg, plan=plan, factor=factor)
    v1 = (x1 - x0) / h
    return State(x1, v1, t0 + h), info


def _forces(system, params, x, v, alpha, beta):
    f = -sysm.gradient(system, params, x)
    if alpha:
        f = f - alpha * system.mass[:, None] * v
    if beta:
        f = f - beta * sysm.hvp(system, params, x, v)
    return f


def explicit_step(system, params, state: State, h, x_fixed=None, *, alpha=0.0, beta=0.0, scheme: str = "symplectic"):
    """One explicit step (``scheme`` = ``"symplectic"`` or ``"forward"``, module docstring).
    Free nodes need positive mass.  Returns State."""
    if scheme not in ("symplectic", "forward"):
        raise ValueError(f"scheme must be 'symplectic' or 'forward', got {scheme!r}")
    x0, v0, t0 = state
    h = jnp.asarray(h, x0.dtype)
    free = sysm.free_mask(system, x0.dtype)
    minv = jnp.where(system.mass > 0, 1.0 / jnp.where(system.mass > 0, system.mass, 1.0), 0.0)[:, None]
    # a free node without mass has no explicit update (it would be frozen silently): raise instead
    minv = eqx.error_if(
        minv,
        jnp.any((free > 0) & ~(system.mass[:, None] > 0)),
        "explicit integration needs a positive mass at every free node (a free node has mass <= 0); fix the density / lumped masses, hold the node (fixed), or use implicit Euler",
    )
    a = free * minv * _forces(system, params, x0, v0, alpha, beta)
    v1 = v0 + h * a
    x1 = x0 + h * (v1 if scheme == "symplectic" else v0)
    if x_fixed is not None:
        v1 = jnp.where(system.fixed, (x_fixed - x0) / h, v1)
        x1 = jnp.where(system.fixed, x_fixed, x1)
    else:
        v1 = free * v1
        x1 = jnp.where(system.fixed, x0, x1)
    return State(x1, v1, t0 + h)


@functools.partial(jax.jit, static_argnames=("method", "iterations", "seed"))
def stable_time_step(system, params, x, *, method: str = "power", iterations: int = 100, seed: int = 0) -> jax.Array:
    """Largest stable symplectic-Euler step 2/ω_max [s] at configuration x, with
    ω_max² = λ_max(M⁻¹K) on the free DOFs: ``"power"`` iteration (an estimate from below of ω, so
    of the order of the true limit), or the ``"gershgorin"`` bound ω² ≤ max_i Σ_j ‖K_ij‖₁/m_i
    (safe, usually 1.5–3× smaller).  Free nodes need positive mass."""
    m = system.mass
    free = sysm.free_mask(system, x.dtype)
    if method == "gershgorin":
        if not system.assembled:
            raise ValueError("the Gershgorin bound needs the assembled stiffness; use method='power'")
        vals = sysm.hessian_values(system, params, x, project=True)
        rowsum = jnp.sum(jnp.abs(vals), axis=2)  # (B,3): Σ over block columns
        rs = jax.ops.segment_sum(rowsum, system.pattern.row, num_segments=system.n_nodes)
        w2 = jnp.max(jnp.where(free > 0, rs / jnp.maximum(m, 1e-300)[:, None], 0.0))
        return 2.0 / jnp.sqrt(w2)
    if method != "power":
        raise ValueError(f"method must be 'power' or 'gershgorin', got {method!r}")
    minv_sqrt = jnp.where(m > 0, 1.0 / jnp.sqrt(jnp.where(m > 0, m, 1.0)), 0.0)[:, None] * free
    if system.assembled:
        vals = sysm.hessian_values(system, params, x, project=True)
        K = sparse.operator(system.pattern, vals)
    else:
        K = lambda v: sysm.hvp(system, params, x, v)
    op = lambda u: minv_sqrt * K(minv_sqrt * u)  # symmetric M^{-1/2} K M^{-1/2}
    u = jax.random.normal(jax.random.PRNGKey(seed), x.shape, x.dtype) * free

    def body(_, u):
        w = op(u)
        return w / jnp.linalg.norm(w)

    u = jax.lax.fori_loop(0, iterations, body, u / jnp.linalg.norm(u))
    lam = jnp.sum(u * op(u))
    return 2.0 / jnp.sqrt(lam)


def check_time_step(h: float, h_stable: float, *, scheme: str = "symplectic", action: str = "raise") -> None:
    """Refuse (``action="raise"``) or warn about an explicit step above the stability bound."""
    h, h_stable = float(h), float(h_stable)
    if scheme == "forward":
        msg = "forward Euler is unconditionally unstable for undamped oscillations; use scheme='symplectic' or implicit Euler"
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    if h > h_stable:
        msg = f"explicit time step {h:.3g} s exceeds the stability bound 2/omega_max = {h_stable:.3g} s; use dt <= {0.9 * h_stable:.3g} s or implicit Euler (unconditionally stable)"
        if action == "raise":
            raise TimeStepError(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)


def rollout(step: Callable, state: State, n_steps: int, dt=None, *, x_fixed_fn: Callable | None = None, output_fn: Callable | None = None, checkpoint: bool = True):
    """Scan ``step(state, x_fixed) -> (State, aux)`` for ``n_steps`` (static).  ``x_fixed_fn(t)`` gives
    the Dirichlet targets at time t, evaluated at the end time t + dt of each step (pass ``dt``); ``output_fn(state)``
    what to record per step (default the positions).  With ``checkpoint`` each step is wrapped in
    ``jax.checkpoint`` so reverse-mode memory grows with the stored outputs only, not with each
    step's Newton internals.  Returns (final State, stacked outputs, stacked aux)."""
    output_fn = output_fn or (lambda s: s.x)

    def one(s, _):
        xf = None
        if x_fixed_fn is not None:
            if dt is None:
                raise ValueError("rollout with x_fixed_fn needs dt (targets are evaluated at t + dt)")
            xf = x_fixed_fn(s.t + dt)
        new, aux = step(s, xf)
        return new, (output_fn(new), aux)

    body = jax.checkpoint(one) if checkpoint else one
    final, (outs, aux) = jax.lax.scan(body, state, None, length=n_steps)
    return final, outs, aux
