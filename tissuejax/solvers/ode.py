r"""diffrax integration of the same ODE as :mod:`.dynamic` — for reference solutions with adaptive
error control and for users who want diffrax's solvers and adjoints.

State y = (x, v); on free DOFs

    ẋ = v,     v̇ = M⁻¹ ( −∇E(x; θ) − α M v − β K(x) v )

and prescribed DOFs follow ``x_fixed_fn(t)`` (velocity by ``jax.jvp`` of it), or stay where
they start.  Default solver Tsit5 (explicit, 5th order) with a PID step-size controller: accurate
and cheap while the problem is not stiff; stiff problems (fine meshes, stiff materials) need an
implicit diffrax solver such as ``diffrax.Kvaerno5()`` (dense Jacobians: small systems only) —
or :func:`tissuejax.solvers.dynamic.implicit_step`.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from . import system as sysm

__all__ = ["vector_field", "simulate_ode"]


def vector_field(system, params, *, alpha: float = 0.0, beta: float = 0.0, x_fixed_fn: Callable | None = None) -> Callable:
    """The diffrax vector field ``f(t, (x, v), args) -> (ẋ, v̇)`` (module docstring)."""
    free = None

    def f(t, y, args):
        x, v = y
        fr = sysm.free_mask(system, x.dtype)
        m = system.mass
        minv = jnp.where(m > 0, 1.0 / jnp.where(m > 0, m, 1.0), 0.0)[:, None]
        force = -sysm.gradient(system, params, x) - alpha * m[:, None] * v
        if beta:
            force = force - beta * sysm.hvp(system, params, x, v)
        a = fr * minv * force
        if x_fixed_fn is not None:
            _, vf = jax.jvp(x_fixed_fn, (t,), (jnp.ones_like(t),))
            dx = fr * v + (1.0 - fr) * vf
        else:
            dx = fr * v
        return dx, a

    del free
    return f


def simulate_ode(
    system,
    params,
    x0,
    v0=None,
    *,
    t0: float = 0.0,
    t1: float = 1.0,
    alpha: float = 0.0,
    beta: float = 0.0,
    x_fixed_fn: Callable | None = None,
    solver=None,
    rtol: float = 1e-6,
    atol: float = 1e-9,
    dt0: float | None = None,
    ts=None,
    max_steps: int = 100_000,
    adjoint=None,
):
    """Integrate from (x0, v0) over [t0, t1] with diffrax (adaptive step).  ``ts`` the save times
    (default only t1).  Returns the ``diffrax.Solution`` (``sol.ys == (xs, vs)``, ``sol.stats``).
    Differentiable through diffrax's adjoint (default ``RecursiveCheckpointAdjoint``)."""
    import diffrax

    x0 = jnp.asarray(x0)
    v0 = jnp.zeros_like(x0) if v0 is None else jnp.asarray(v0)
    if x0.shape != (system.n_nodes, 3) or v0.shape != x0.shape:
        raise ValueError(f"x0 and v0 must have shape ({system.n_nodes}, 3), got {x0.shape} and {v0.shape}")
    term = diffrax.ODETerm(vector_field(system, params, alpha=alpha, beta=beta, x_fixed_fn=x_fixed_fn))
    solver = solver if solver is not None else diffrax.Tsit5()
    saveat = diffrax.SaveAt(ts=jnp.asarray(ts)) if ts is not None else diffrax.SaveAt(t1=True)
    kw = {} if adjoint is None else {"adjoint": adjoint}
    return diffrax.diffeqsolve(
        term,
        solver,
        t0=t0,
        t1=t1,
        dt0=dt0,
        y0=(x0, v0),
        saveat=saveat,
        stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
        max_steps=max_steps,
        **kw,
    )
