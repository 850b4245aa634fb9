r"""Static resolution (seed eq. (20), SPEC §5.3): x* = argmin E(x; θ) with prescribed DOFs.

* :func:`equilibrium` — one Newton solve at load factor s; pure, jittable, vmappable, and
  differentiable by the implicit function theorem (``jax.grad`` of any scalar of x* with respect
  to θ, the targets or the rest geometry costs one extra linear solve, never unrolled).
* :func:`equilibrium_path` — a fixed number of load steps s = 1/n, 2/n, …, 1 in ``lax.scan``
  (jittable and differentiable; the prescribed displacements ramp with s as well).
* :func:`solve_static` — the driver for users and scenes: load stepping with automatic halving of
  the load increment when Newton fails, the AMG/SOR set-up the options ask for, and a clear
  :class:`SolverError` (carrying, and optionally saving, the last good state) when even the
  smallest increment fails.  It runs Python control flow on the results, so it is not itself
  ``jit``-able — use :func:`equilibrium` / :func:`equilibrium_path` inside transformations.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import SolverError
from ..linalg import linear
from . import newton
from . import system as sysm
from .newton import Newton
from .options import SOR

__all__ = ["SolverError", "equilibrium", "equilibrium_path", "solve_static", "StaticResult", "prepare"]


def _ramp_targets(system, x_rest, x_fixed, s):
    if x_fixed is None:
        return None
    return jnp.where(system.fixed, x_rest + s * (x_fixed - x_rest), x_rest)


def equilibrium(system, params, x_start, x_fixed=None, *, options: Newton = Newton(), load=1.0, amg=None, plan=None, f_ref=None):
    """Static equilibrium at load factor ``load`` from ``x_start`` (N,3) [m], with the prescribed
    DOFs at ``x_fixed`` (N,3) (default: where they are in ``x_start``).  ``f_ref`` [N]: the force
    scale of the relative tolerance (default ‖R(x_start)‖; see :func:`newton.minimize`).
    Returns (x*, NewtonInfo)."""
    return newton.minimize(options, system, params, x_fixed, x_start, load=load, amg=amg, plan=plan, f_ref=f_ref)


def equilibrium_path(system, params, x_rest, x_fixed=None, *, n_steps: int = 4, options: Newton = Newton(), amg=None, plan=None):
    """Load stepping with ``n_steps`` equal increments of the load factor (and of the prescribed
    displacements x_fixed − x_rest); each step starts from the previous equilibrium.  Returns
    (x*, NewtonInfo stacked over steps).  Jittable (``n_steps`` static), differentiable."""
    fracs = jnp.arange(1, n_steps + 1, dtype=x_rest.dtype) / n_steps

    def step(x, s):
        xf = _ramp_targets(system, x_rest, x_fixed, s)
        x_new, info = newton.minimize(options, system, params, xf, x, load=s, amg=amg, plan=plan)
        return x_new, info

    return jax.lax.scan(step, x_rest, fracs)


@functools.lru_cache(maxsize=64)
def _jitted(options: Newton):
    return jax.jit(functools.partial(_eq_positional, options))


def _eq_positional(options, system, params, x_start, x_fixed, load, amg, plan, factor):
    return newton.minimize(options, system, params, x_fixed, x_start, load=load, amg=amg, plan=plan, factor=factor)


def prepare(system, params, x, options: Newton):
    """Host-side solver data the options need: an SOR colouring plan (``linear='sor'``) and an
    AMG hierarchy of the tangent at ``x`` (``precond='amg'``).  Returns (amg, plan)."""
    return options.linear.prepare(system, params, x)


class StaticResult(NamedTuple):
    """x (N,3) equilibrium [m]; loads: the load factors solved; infos: one NewtonInfo per load step
    (host NumPy); newton_iterations / inner_iterations: totals."""

    x: Any
    loads: list
    infos: list
    newton_iterations: int
    inner_iterations: int


def _describe(info) -> str:
    st = int(info.status)
    res = np.asarray(info.residuals)
    last = res[np.isfinite(res)][-1] if np.any(np.isfinite(res)) else float("nan")
    return f"{newton.STATUS.get(st, st)} after {int(info.iterations)} Newton iterations (residual {last:.3e} N, force scale {float(info.f_ref):.3e} N)"


def solve_static(
    system,
    params,
    x0=None,
    x_fixed=None,
    *,
    options: Newton = Newton(),
    load_steps: int = 1,
    max_halvings: int = 6,
    amg=None,
) -> StaticResult:
    """Solve the static equilibrium with adaptive load stepping (module docstring).

    ``x0`` rest/start positions (default the first body's rest positions must be given — pass
    them); ``x_fixed`` prescribed targets (N,3) at full load; ``load_steps`` initial number of
    equal increments; an increment whose Newton solve fails is halved up to ``max_halvings``
    times.  On final failure raises :class:`SolverError` with the last good state
    (``err.state``; the caller saves it, e.g. :func:`tissuejax.output.save_failure`)."""
    if x0 is None:
        raise ValueError("solve_static needs the start positions x0 (N,3), e.g. jnp.asarray(mesh.nodes)")
    x0 = jnp.asarray(x0)
    if x0.shape != (system.n_nodes, 3):
        raise ValueError(f"x0 has shape {tuple(x0.shape)}; the system has {system.n_nodes} nodes: pass ({system.n_nodes}, 3)")
    if not bool(jnp.all(jnp.isfinite(x0))):
        raise ValueError("x0 contains NaN or inf; pass finite start positions")
    if load_steps < 1:
        raise ValueError("load_steps must be >= 1")
    sysm._check_params(system, params)
    if amg is None:
        amg, plan = prepare(system, params, x0, options)
    else:
        plan = linear.sor_plan(system.pattern) if isinstance(options.linear, SOR) else None
    fn = _jitted(options)
    x_rest = x0
    x = x0
    s, ds = 0.0, 1.0 / load_steps
    loads, infos = [], []
    halvings = 0
    factor = jnp.asarray(-1, jnp.int32)
    while s < 1.0 - 1e-12:
        s_try = min(1.0, s + ds)
        xf = _ramp_targets(system, x_rest, None if x_fixed is None else jnp.asarray(x_fixed), s_try)
        x_new, info = fn(system, params, x, xf, jnp.asarray(s_try, x.dtype), amg, plan, factor)
        info = jax.tree_util.tree_map(np.asarray, info)
        factor = info.factor
        if bool(info.converged):
            x, s = x_new, s_try
            loads.append(s)
            infos.append(info)
            continue
        halvings += 1
        if halvings > max_halvings or not np.isfinite(ds):
            msg = f"static solve failed at load factor {s_try:.4g} (last converged load {s:.4g}): {_describe(info)}. "
            msg += "Try more load steps, a smaller omega_min, linear='direct', or check the material parameters and constraints (a body with no fixed DOFs and no contact is singular)."
            raise SolverError(msg, state={"t": s, "x": np.asarray(x), "step": len(loads)}, info=info)
        ds = ds / 2.0
    return StaticResult(
        x=x,
        loads=loads,
        infos=infos,
        newton_iterations=int(sum(int(i.iterations) for i in infos)),
        inner_iterations=int(sum(int(np.sum(i.inner_iterations)) for i in infos)),
    )
