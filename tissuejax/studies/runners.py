r"""Solver configurations of the studies and the runners that time them.

Every runner takes a :class:`~tissuejax.studies.problems.Problem` and returns a
:class:`RunResult` with the final positions, the convergence status, the steady-state wall time
and, separately, the compile time (ahead-of-time ``jit(...).lower(...).compile()``).

Solvers (:data:`SOLVERS`):

* ``static_*`` — static resolution (seed eq. 20) along a load path of ``n_inc`` equal
  increments (gravity × s, the tool at s × depth), one :func:`tissuejax.solvers.newton.minimize`
  per increment inside one ``lax.scan``: full (``newton``) or modified (tangent every 5
  iterations) Newton, inner CG (block-Jacobi preconditioned) or multicolour block SOR
  (ω = 1.5), Eisenstat–Walker forcing, Armijo line search; ``static_newton_direct`` (sparse LU)
  is the reference solver.  The tolerance is Newton's relative residual tolerance
  ‖R‖ ≤ rtol · f_ref.
* ``implicit_bw`` / ``implicit_newton`` — implicit Euler (seed eqs. 18–19) with step h and
  mass-proportional damping α, one Baraff–Witkin linearised step or Newton (rtol 1e-6) per
  step, run until the steady state (below).  The tool (or gravity, applied at once) reaches
  full depth over ``ramp`` seconds.
* ``explicit_symplectic`` — symplectic Euler at 0.5 × the stable step 2/ω_max (ω_max by
  Lanczos at the loaded configuration, :func:`frequencies`), same damping, run to the steady
  state.

Steady state (dynamic runners): ‖R(x)‖ ≤ tol · f_ext and α‖M v‖ ≤ tol · f_ext, with R the free
residual force of the final static problem and f_ext the norm of the external (gravity or
tool contact) nodal forces at x.  α = 2 ω₁ (ω₁ the lowest eigenfrequency of the free
structure, so every mode decays at least at the rate ω₁).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import linear, sparse
from ..solvers import dynamic, newton
from ..solvers import system as sysm
from ..solvers.newton import NewtonOptions

__all__ = ["SolverSpec", "SOLVERS", "RunResult", "run", "frequencies", "lowest_frequency", "residual_norms"]


@dataclasses.dataclass(frozen=True)
class SolverSpec:
    """A solver configuration.  kind: ``static`` | ``implicit`` | ``explicit``."""

    name: str
    kind: str
    method: str = "newton"
    linear: str = "cg"
    baraff_witkin: bool = False

    def newton_options(self, rtol: float) -> NewtonOptions:
        """Newton settings of this configuration at relative tolerance ``rtol``."""
        if self.kind != "static":
            rtol = 1e-6 if not self.baraff_witkin else rtol
        common = dict(method=self.method, linear=self.linear, rtol=rtol, atol=0.0, project="auto")
        if self.linear == "direct":
            return NewtonOptions(max_iter=30, **common)
        it = 40 if self.method == "newton" else 150
        if self.kind != "static":
            it = 10
        if self.linear == "sor":  # SOR is a weak inner solver: a loose inner floor and a sweep cap
            return NewtonOptions(max_iter=it, refresh=5, lin_rtol=1e-2, forcing=True, lin_maxiter=300, sor_omega=1.5, **common)
        return NewtonOptions(max_iter=it, refresh=5, precond="block_jacobi", lin_rtol=1e-4, forcing=True, lin_maxiter=3000, **common)


SOLVERS: dict[str, SolverSpec] = {
    s.name: s
    for s in (
        SolverSpec("static_newton_direct", "static", "newton", "direct"),
        SolverSpec("static_newton_cg", "static", "newton", "cg"),
        SolverSpec("static_newton_sor", "static", "newton", "sor"),
        SolverSpec("static_modified_cg", "static", "modified", "cg"),
        SolverSpec("static_modified_sor", "static", "modified", "sor"),
        SolverSpec("implicit_bw", "implicit", "newton", "cg", baraff_witkin=True),
        SolverSpec("implicit_newton", "implicit", "newton", "cg"),
        SolverSpec("explicit_symplectic", "explicit"),
    )
}


class RunResult(NamedTuple):
    """x (N,3) final positions (None after an error); converged; status (``converged`` |
    ``not converged`` | ``diverged`` | ``error``); wall_s steady-state seconds (compile
    excluded); compile_s; iterations (Newton iterations or time steps); inner (CG iterations /
    SOR sweeps); steps (load increments or time steps); message; extra (dict)."""

    x: Any
    converged: bool
    status: str
    wall_s: float
    compile_s: float
    iterations: int
    inner: int
    steps: int
    message: str
    extra: dict


def _block(tree):
    return jax.tree.map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, tree)


def _timed(fn, *args):
    """(result, compile_s, wall_s): AOT compile, then one timed call."""
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    t1 = time.perf_counter()
    out = _block(compiled(*args))
    return out, t1 - t0, time.perf_counter() - t1


# ------------------------------------------------------------------------------------ static
@functools.lru_cache(maxsize=64)
def _static_fn(opts: NewtonOptions, n_inc: int):
    def run(system, drive, plan, params, x_rest):
        fr = jnp.arange(1, n_inc + 1, dtype=x_rest.dtype) / n_inc

        def step(x, s):
            x1, info = newton.minimize(opts, system, drive.params_at(params, s, s), drive.targets_at(s, s), x, load=1.0, plan=plan)
            r = info.residuals
            last = jnp.max(jnp.where(jnp.isfinite(r), jnp.arange(r.shape[0]), -1))
            rel = r[jnp.maximum(last, 0)] / jnp.maximum(info.f_ref, 1e-300)
            return x1, (info.converged, info.status, info.iterations, jnp.sum(info.inner_iterations), rel)

        return jax.lax.scan(step, x_rest, fr)

    return jax.jit(run)


def _run_static(problem, spec: SolverSpec, tol: float, n_inc: int) -> RunResult:
    b = problem.built
    opts = spec.newton_options(tol)
    plan = linear.sor_plan(b.system.pattern) if opts.linear.name == "sor" else None
    fn = _static_fn(opts, n_inc)
    (x, (conv, status, its, inner, rel)), c_s, w_s = _timed(fn, b.system, b.drive, plan, b.params, b.x_rest)
    conv, status = np.asarray(conv), np.asarray(status)
    ok = bool(np.all(conv))
    finite = bool(np.all(np.isfinite(np.asarray(x))))
    if ok:
        st, msg = "converged", ""
    elif np.any(status == 2) or not finite:
        st, msg = "diverged", f"non-finite residual in increment {int(np.argmax(status == 2)) + 1}/{n_inc} (Newton kept the last finite state)"
    else:
        k = int(np.argmax(~conv))
        st, msg = "not converged", f"increment {k + 1}/{n_inc}: {newton.STATUS[int(status[k])]}"
    return RunResult(np.asarray(x), ok, st, w_s, c_s, int(np.sum(its)), int(np.sum(inner)), n_inc, msg, {"tol": tol, "rel_residual": float(np.max(np.asarray(rel)))})


# ------------------------------------------------------------------------------------ dynamics
@jax.jit
def residual_norms(system, params, x, v, alpha):
    """(‖free·∇E(x)‖, α‖free·M v‖, ‖free·f_ext(x)‖) [N] — the steady-state measures (module docstring).
    f_ext sums the gradients of the load terms and of the tool terms (names of tool terms:
    the non-load terms whose body carries candidate ``nodes``)."""
    free = sysm.free_mask(system, x.dtype)
    g = free * sysm.gradient(system, params, x)
    ext = jnp.zeros_like(x)
    for spec, body in zip(system.specs, system.bodies):
        if spec.load or (isinstance(body, dict) and "nodes" in body):
            ext = ext + jax.grad(lambda y, spec=spec, body=body: spec.energy(y, body, params[spec.name]))(x)
    return jnp.linalg.norm(g), alpha * jnp.linalg.norm(free * system.mass[:, None] * v), jnp.linalg.norm(free * ext)


_hessian_jit = jax.jit(sysm.hessian_values, static_argnames=("project",))


def frequencies(problem) -> tuple[float, float]:
    """(ω₁, ω_max) [rad/s]: the lowest and highest eigenfrequencies of K φ = ω² M φ on the free
    DOFs at rest (the exact tangent there, with the tool at full depth, so touching contact
    springs count; SciPy Lanczos: shift-invert for ω₁, largest for ω_max).  2/ω_max is the
    exact symplectic-Euler stability bound at that configuration."""
    import scipy.sparse as sps
    import scipy.sparse.linalg as spla

    b = problem.built
    p = problem.final_params()
    vals = _hessian_jit(b.system, p, b.x_rest, project=False)
    K = sparse.to_scipy(b.system.pattern, vals).tocsr()
    free = ~np.asarray(b.system.fixed).reshape(-1)
    m = np.repeat(np.asarray(b.system.mass), 3)[free]
    Kf = K[free][:, free]
    lo = spla.eigsh(Kf, k=1, M=sps.diags(m), sigma=0.0, which="LM", return_eigenvectors=False)
    s = sps.diags(1.0 / np.sqrt(m))
    hi = spla.eigsh(s @ Kf @ s, k=1, which="LA", return_eigenvectors=False, tol=1e-6)
    return float(np.sqrt(max(float(lo[0]), 0.0))), float(np.sqrt(max(float(hi[0]), 0.0)))


def lowest_frequency(problem) -> float:
    """ω₁ [rad/s] of :func:`frequencies`."""
    return frequencies(problem)[0]


def _frac(t, ramp):
    return jnp.clip(t / ramp, 0.0, 1.0)


@functools.lru_cache(maxsize=64)
def _implicit_chunk(opts: dynamic.ImplicitOptions, n: int, ramp: float):
    def run(system, drive, params, state, h):
        def body(carry, _):
            st, bad, its, inner = carry
            f = _frac(st.t + h, ramp)
            new, info = dynamic.implicit_step(opts, system, drive.params_at(params, f, jnp.ones((), h.dtype)), st, h, drive.targets_at(f, 1.0))
            return (new, bad + (~info.converged).astype(jnp.int32), its + info.iterations.astype(jnp.int32), inner + jnp.sum(info.inner_iterations).astype(jnp.int32)), None

        z = jnp.zeros((), jnp.int32)
        (st, bad, its, inner), _ = jax.lax.scan(body, (state, z, z, z), None, length=n)
        return st, bad, its, inner

    return jax.jit(run)


@functools.lru_cache(maxsize=64)
def _explicit_chunk(alpha: float, n: int, ramp: float):
    def run(system, drive, params, state, h):
        def body(_, st):
            f = _frac(st.t + h, ramp)
            return dynamic.explicit_step(system, drive.params_at(params, f, jnp.ones((), h.dtype)), st, h, drive.targets_at(f, 1.0), alpha=alpha)

        return jax.lax.fori_loop(0, n, body, state)

    return jax.jit(run)


def _run_dynamic(problem, spec: SolverSpec, tols, *, omega1: float, dt_implicit: float, ramp_steps: int, max_time: float, max_steps: int) -> list:
    """One damped run to the steady state; the first time each tolerance of ``tols`` is met the
    state and the wall time so far are recorded (one :class:`RunResult` per tolerance)."""
    b = problem.built
    alpha = 2.0 * omega1
    dtype = b.x_rest.dtype
    p_final = problem.final_params()
    state = dynamic.initial_state(b.x_rest)
    extra: dict = {"alpha": alpha}
    tight = min(tols)
    if spec.kind == "implicit":
        h = float(dt_implicit)
        chunk = 5
        ramp_t = ramp_steps * h
        opts = dynamic.ImplicitOptions(alpha=alpha, baraff_witkin=spec.baraff_witkin, newton=spec.newton_options(tight))
        fn = _implicit_chunk(opts, chunk, ramp_t)
        extra["dt"] = h
    else:
        # stable step at the loaded configuration (tool at full depth touching the rest surface)
        h_stable = 2.0 / frequencies(problem)[1]
        h = 0.5 * h_stable
        ramp_t = max(ramp_steps * dt_implicit, 20 * h)
        chunk = max(20, min(500, int(0.01 / h)))
        fn = _explicit_chunk(alpha, chunk, ramp_t)
        extra.update(dt=h, h_stable=h_stable)
    hh = jnp.asarray(h, dtype)
    t0 = time.perf_counter()
    compiled = fn.lower(b.system, b.drive, b.params, state, hh).compile()
    chk = residual_norms.lower(b.system, p_final, b.x_rest, state.v, alpha).compile()
    c_s = time.perf_counter() - t0
    steps = its = inner = bad = 0
    wall = 0.0
    limit = min(max_steps, int(np.ceil(max_time / h)))
    pending = sorted(tols, reverse=True)
    done: dict = {}
    status, msg = "not converged", ""
    while pending:
        t1 = time.perf_counter()
        out = _block(compiled(b.system, b.drive, b.params, state, hh))
        if spec.kind == "implicit":
            new, nb, ni, nin = out
            bad += int(nb)
            its += int(ni)
            inner += int(nin)
        else:
            new = out
        steps += chunk
        r, damp, fext = (float(a) for a in chk(b.system, p_final, new.x, new.v, alpha))
        wall += time.perf_counter() - t1
        if not (np.isfinite(r) and np.all(np.isfinite(np.asarray(new.x)))):
            status, msg = "diverged", f"non-finite state after {steps} steps of {h:.3g} s (last finite state kept)"
            break
        state = new
        if float(np.max(np.abs(np.asarray(new.x - b.x_rest)))) > 10.0 * float(np.ptp(np.asarray(b.x_rest))):
            status, msg = "diverged", f"displacement exceeded 10x the body size after {steps} steps"
            break
        if float(state.t) > ramp_t:
            for tol in list(pending):
                if r <= tol * fext and damp <= tol * fext:
                    done[tol] = (np.asarray(state.x), wall, steps, its, inner, bad)
                    pending.remove(tol)
        if steps >= limit:
            msg = f"no steady state within {steps} steps ({steps * h:.3g} s): residual {r / max(fext, 1e-300):.2e}, damping {damp / max(fext, 1e-300):.2e} of the external force"
            break
    out = []
    for tol in tols:
        e = dict(extra, tol=tol)
        if tol in done:
            x, w, st_, it_, in_, bd = done[tol]
            m = f"{bd} implicit steps did not converge" if bd and not spec.baraff_witkin else ""
            out.append(RunResult(x, True, "converged", w, c_s, it_ if spec.kind == "implicit" else st_, in_, st_, m, e))
        else:
            out.append(RunResult(np.asarray(state.x), False, status, wall, c_s, its if spec.kind == "implicit" else steps, inner, steps, msg, e))
    return out


def run(problem, solver: str, tols, *, n_inc: int = 4, omega1: float | None = None, dt_implicit: float = 0.05, ramp_steps: int = 4, max_time: float = 5.0, max_steps: int = 200_000) -> list:
    """Run ``solver`` (:data:`SOLVERS`) on ``problem`` at each tolerance of ``tols``; returns one
    :class:`RunResult` per tolerance (static solvers: one compiled solve per tolerance; dynamic
    runners: one run, each tolerance recorded when first met).  Errors raised by the library
    (e.g. the classic neo-Hookean's J <= 0 check) become ``status = "error"`` with the message."""
    spec = SOLVERS[solver]
    tols = tuple(float(t) for t in np.atleast_1d(tols))
    try:
        if spec.kind == "static":
            return [_run_static(problem, spec, tol, n_inc) for tol in tols]
        if omega1 is None:
            omega1 = lowest_frequency(problem)
        return _run_dynamic(problem, spec, tols, omega1=omega1, dt_implicit=dt_implicit, ramp_steps=ramp_steps, max_time=max_time, max_steps=max_steps)
    except Exception as err:  # a clear library error is a result of the study, not a crash
        lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
        first = next((ln for ln in lines if "neo-Hookean" in ln or "rror" in ln), lines[0] if lines else type(err).__name__)
        return [RunResult(None, False, "error", float("nan"), float("nan"), 0, 0, 0, f"{type(err).__name__}: {first[:300]}", {"tol": t}) for t in tols]
