"""Solvers: Newton convergence orders, inner solvers against a dense solve, an independent P1 code
(scikit-fem) on the same mesh, implicit vs explicit vs diffrax, stability at dt = 1/20 s, the
stable-step estimate against the exact generalized eigenvalue, implicit-differentiation Taylor
tests, vmap over parameters, and failure reporting."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import tissuejax as tj
from tissuejax import terms
from tissuejax.models import fem
from tissuejax.linalg import linear, sparse
from tissuejax.solvers import dynamic, ode, static
from tissuejax.solvers import system as S
from tissuejax.solvers.newton import NewtonOptions

G = jnp.array([0.0, 0.0, -9.81])


def beam_system(res=(6, 2, 2), law="stable_neohookean", E=50e3, nu=0.45, rho=1000.0):
    mesh = tj.mesh.beam(res)
    body = fem.make_body(mesh, law)
    p = fem.make_params(mesh, E=E, nu=nu, rho=rho)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    fixed = np.zeros(mesh.n_nodes, bool)
    fixed[mesh.node_sets["clamp"]] = True
    system = S.make_system([terms.fem_term("beam", body), terms.gravity_term("gravity", m)], m, fixed)
    params = {"beam": p, "gravity": {"g": G}}
    return mesh, system, params


@functools.lru_cache(maxsize=None)
def _beam(res=(6, 2, 2), law="stable_neohookean", E=50e3):
    return beam_system(res, law, E)


def tip(mesh, x):
    t = mesh.node_sets["tip"]
    return jnp.mean(x[t, 2] - jnp.asarray(mesh.nodes)[t, 2])


DIRECT = NewtonOptions(linear="direct", project=False, rtol=1e-11, atol=0.0, max_iter=30)


# ------------------------------------------------------------------------------ Newton orders
def _orders(res_hist):
    r = np.asarray(res_hist)
    r = r[np.isfinite(r)]
    return r


def test_full_newton_converges_quadratically():
    mesh, system, params = _beam()
    x0 = jnp.asarray(mesh.nodes)
    out = static.solve_static(system, params, x0, options=DIRECT, load_steps=2)
    r = _orders(out.infos[-1].residuals) / float(out.infos[-1].f_ref)
    assert r[-1] < 1e-11
    # in the asymptotic range the exponent log r_{k+1} / log r_k approaches 2
    tail = [(a, b) for a, b in zip(r[:-1], r[1:]) if a < 1e-2 and b > 1e-15]
    assert tail, r
    for a, b in tail:
        assert np.log(b) / np.log(a) > 1.7, r


def test_modified_newton_converges_linearly_and_to_the_same_answer():
    mesh, system, params = _beam()
    x0 = jnp.asarray(mesh.nodes)
    full = static.solve_static(system, params, x0, options=DIRECT, load_steps=2)
    mod_opts = dataclasses.replace(DIRECT, method="modified", refresh=1000, max_iter=200, rtol=1e-9)
    mod = static.solve_static(system, params, full.x * 0 + x0, options=mod_opts, load_steps=2)
    np.testing.assert_allclose(np.asarray(mod.x), np.asarray(full.x), atol=1e-8)
    r = _orders(mod.infos[-1].residuals)
    ratios = (r[1:] / r[:-1])[len(r) // 2 :]
    # linear: asymptotically a constant contraction factor below 1 that does not collapse to 0
    assert np.all(ratios < 0.95), ratios
    assert ratios.min() > 1e-2 and np.median(ratios) < 0.8, ratios
    assert mod.newton_iterations > full.newton_iterations


# ------------------------------------------------------------------------------ inner solvers
@pytest.mark.slow  # 22 s; SOR, CG and direct stay covered by the Newton-level agreement tests below
def test_sor_cg_direct_equal_dense_solve():
    mesh, system, params = _beam((4, 2, 2))
    x = jnp.asarray(mesh.nodes) + 1e-3 * jnp.asarray(np.random.default_rng(0).standard_normal((mesh.n_nodes, 3)))
    vals = sparse.apply_dirichlet(system.pattern, S.hessian_values(system, params, x, project=True), system.fixed)
    A = sparse.to_scipy(system.pattern, vals).toarray()
    b = jnp.asarray(np.random.default_rng(1).standard_normal((mesh.n_nodes, 3))) * S.free_mask(system)
    ref = np.linalg.solve(A, np.asarray(b).reshape(-1)).reshape(-1, 3)
    P = linear.make_preconditioner("block_jacobi", system.pattern, vals)
    u_cg, info = linear.cg(lambda v: sparse.matvec(system.pattern, vals, v), b, None, P, rtol=1e-13, maxiter=5000)
    plan = linear.sor_plan(system.pattern)
    u_sor, sinfo = linear.sor(system.pattern, vals, plan, b, omega=1.7, rtol=1e-10, max_sweeps=20000)
    u_dir, _ = linear.direct(system.pattern, vals, b)
    scale = np.abs(ref).max()
    for u, tol in ((u_cg, 1e-9), (u_sor, 1e-6), (u_dir, 1e-10)):
        np.testing.assert_allclose(np.asarray(u), ref, atol=tol * scale)
    assert int(info.iterations) < 5000 and int(sinfo.iterations) < 20000


def test_host_factor_is_banded_cholesky_when_spd_and_narrow_else_superlu(monkeypatch):
    """The host factor behind ``direct`` and the ``lu`` preconditioner: a banded Cholesky after
    reverse Cuthill–McKee for a positive definite matrix with a narrow band, SuperLU for an
    indefinite one or a band wider than BAND_MAX_FLOPS allows; every kind solves A u = b like a
    dense LAPACK solve, for one right-hand side and for several."""
    mesh, system, _ = _beam((4, 2, 2))
    pat = system.pattern
    row, col, mirror, diag = (np.asarray(a) for a in (pat.row, pat.col, pat.mirror, pat.diag))
    # a symmetric, strictly diagonally dominant (hence SPD) block matrix on the beam's pattern
    W = np.random.default_rng(0).uniform(-1.0, 1.0, (row.size, 3, 3))
    W = 0.5 * (W + np.transpose(W[mirror], (0, 2, 1)))
    W[diag] = 0.0
    dominance = np.zeros(mesh.n_nodes)
    np.add.at(dominance, row, np.abs(W).sum(axis=(1, 2)))
    W[diag] = (dominance + 1.0)[:, None, None] * np.eye(3)
    spd = jnp.asarray(W)
    # shift the spectrum through zero: indefinite but (generically) non-singular
    lam = np.linalg.eigvalsh(sparse.to_scipy(pat, spd).toarray())
    sigma = 0.5 * (lam[lam.size // 2] + lam[lam.size // 2 + 1])
    indef = spd.at[pat.diag].add(-sigma * jnp.eye(3))
    row, col = np.asarray(system.pattern.row), np.asarray(system.pattern.col)
    b = np.random.default_rng(1).standard_normal((3 * mesh.n_nodes, 2))

    def check(vals, kind):
        A = sparse.to_scipy(system.pattern, vals).toarray()
        f = linear._host_lu(row, col, np.asarray(vals), mesh.n_nodes)
        assert (type(f).__name__ == "_BandedCholesky") == (kind == "banded"), type(f)
        for rhs in (b[:, 0], b):
            np.testing.assert_allclose(f.solve(rhs), np.linalg.solve(A, rhs), rtol=1e-9, atol=1e-12 * np.abs(np.linalg.solve(A, rhs)).max())

    check(spd, "banded")
    check(indef, "superlu")
    monkeypatch.setattr(linear, "BAND_MAX_FLOPS", 1.0)  # every band is "too wide"
    check(spd, "superlu")


def test_cg_survives_indefinite_operator():
    A = jnp.diag(jnp.array([2.0, 1.0, -1.0]))
    b = jnp.array([1.0, 1.0, 1.0])
    u, info = linear.cg(lambda v: A @ v, b, rtol=1e-12, maxiter=10)
    assert bool(info.negative_curvature)
    assert np.all(np.isfinite(np.asarray(u)))
    assert float(jnp.dot(b, u)) > 0  # a descent direction for the quadratic 0.5 u'Au - b'u


# ------------------------------------------------------------------------------ scikit-fem
def test_linear_static_beam_equals_scikit_fem():
    skfem = pytest.importorskip("skfem")
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    res = (10, 2, 2)
    mesh, system, params = beam_system(res, law="linear")
    x0 = jnp.asarray(mesh.nodes)
    out = static.solve_static(system, params, x0, options=DIRECT)
    u = np.asarray(out.x - x0)

    m = skfem.MeshTet(mesh.nodes.T.copy(), mesh.tets.T.copy())
    ib = skfem.Basis(m, skfem.ElementVector(skfem.ElementTetP1()))
    K = skfem.asm(linear_elasticity(*lame_parameters(50e3, 0.45)), ib)

    @skfem.LinearForm
    def gravity(v, w):
        return -1000.0 * 9.81 * v[2]

    f = skfem.asm(gravity, ib)
    D = ib.get_dofs(lambda X: np.isclose(X[0], 0.0)).all()
    u_sk = skfem.solve(*skfem.condense(K, f, D=D))[ib.nodal_dofs].T
    assert np.abs(u - u_sk).max() <= 1e-6 * np.abs(u_sk).max()


# ------------------------------------------------------------------------------ dynamics
def _simulate(step, state, n):
    for _ in range(n):
        state = step(state)
    return state


def test_implicit_explicit_and_diffrax_agree_at_small_dt():
    mesh, system, params = _beam((4, 2, 2), E=20e3)
    x0 = jnp.asarray(mesh.nodes)
    s0 = dynamic.initial_state(x0)
    h_stable = float(dynamic.stable_time_step(system, params, x0))
    h = 0.25 * h_stable
    T = 0.04
    n = int(np.ceil(T / h))
    h = T / n
    ex = jax.jit(lambda s: dynamic.explicit_step(system, params, s, h))
    im_opts = dynamic.ImplicitOptions(newton=NewtonOptions(linear="direct", rtol=1e-10, max_iter=10))
    im = jax.jit(lambda s: dynamic.implicit_step(im_opts, system, params, s, h)[0])
    se = _simulate(ex, s0, n)
    si = _simulate(im, s0, n)
    sol = ode.simulate_ode(system, params, x0, t1=T, rtol=1e-8, atol=1e-11)
    z_ex, z_im, z_ode = float(tip(mesh, se.x)), float(tip(mesh, si.x)), float(tip(mesh, sol.ys[0][-1]))
    assert abs(z_ex - z_ode) < 0.01 * abs(z_ode)
    assert abs(z_im - z_ode) < 0.03 * abs(z_ode)  # first order: O(h ω) numerical damping


def _oscillator():
    """A soft cantilever released from a deformed shape (no damping)."""
    mesh, system, params = _beam((4, 2, 2), E=20e3)
    x0 = jnp.asarray(mesh.nodes)
    return mesh, system, params, x0


def test_implicit_bounded_where_symplectic_diverges_at_20hz():
    mesh, system, params, x0 = _oscillator()
    h = 1.0 / 20.0
    h_stable = float(dynamic.stable_time_step(system, params, x0))
    assert h > 2 * h_stable  # the case the seed moved to implicit integration for
    s0 = dynamic.initial_state(x0)
    ex = jax.jit(lambda s: dynamic.explicit_step(system, params, s, h))
    se = s0
    for _ in range(20):
        se = ex(se)
    amp_ex = float(jnp.max(jnp.abs(se.x - x0)))
    assert not np.isfinite(amp_ex) or amp_ex > 1.0  # metres: blown up
    im_opts = dynamic.ImplicitOptions(newton=NewtonOptions(linear="direct", max_iter=20))
    im = jax.jit(lambda s: dynamic.implicit_step(im_opts, system, params, s, h))
    si = s0
    amps = []
    for _ in range(40):
        si, info = im(si)
        assert bool(info.converged)
        amps.append(float(jnp.max(jnp.abs(si.x - x0))))
    assert max(amps) < 0.1  # bounded: centimetres of sag on a 10 cm beam
    assert amps[-1] < 0.95 * max(amps)  # and numerically damped toward equilibrium


@pytest.mark.slow  # 15 s; run with -m slow
def test_stable_time_step_within_factor_two():
    mesh, system, params, x0 = _oscillator()
    vals = sparse.apply_dirichlet(system.pattern, S.hessian_values(system, params, x0, project=True), system.fixed)
    K = sparse.to_scipy(system.pattern, vals).toarray()
    free = np.asarray(~system.fixed).reshape(-1)
    m = np.repeat(np.asarray(system.mass), 3)
    w2 = scipy.linalg.eigh(K[np.ix_(free, free)], np.diag(m[free]), eigvals_only=True)[-1]
    h_exact = 2.0 / np.sqrt(w2)
    h_pow = float(dynamic.stable_time_step(system, params, x0))
    h_ger = float(dynamic.stable_time_step(system, params, x0, method="gershgorin"))
    assert 0.5 < h_pow / h_exact < 2.0
    assert 0.5 < h_ger / h_exact <= 1.0 + 1e-9  # a bound: never above the true limit here
    # and the estimate separates stable from unstable runs of symplectic Euler (undamped)
    xpert = x0 + 1e-4 * jnp.asarray(np.random.default_rng(0).standard_normal(x0.shape)) * S.free_mask(system)
    for factor, stable in ((0.5, True), (2.0, False)):
        h = factor * h_pow
        step = jax.jit(lambda s: dynamic.explicit_step(system, params, s, h))
        s = dynamic.State(xpert, jnp.zeros_like(x0), jnp.asarray(0.0))
        for _ in range(400):
            s = step(s)
        amp = float(jnp.max(jnp.abs(s.x - x0)))
        assert (np.isfinite(amp) and amp < 0.5) == stable, (factor, amp)  # bounded swing vs blow-up


def test_check_time_step_names_the_bound():
    with pytest.raises(dynamic.TimeStepError, match="stability bound"):
        dynamic.check_time_step(1e-2, 1e-3)


# ------------------------------------------------------------------------------ gradients
def _taylor(f, g, theta, direction, eps=(1e-2, 5e-3, 2.5e-3)):
    f0 = f(theta)
    slope = float(jnp.vdot(g, direction))
    errs = [abs(f(theta + e * direction) - f0 - e * slope) for e in eps]
    return errs, slope


def test_second_derivative_through_equilibrium_matches_central_difference():
    """Nested implicit differentiation: d/ds of the compliance d(tip)/d(gravity scale) at
    stiffness scale s, by jvp-of-jvp through the solve, equals the central difference of the
    first-order jvp (the rule re-attaches x* to itself, primal and tangent)."""
    mesh, system, params = beam_system((4, 2, 2), E=200e3)
    x0 = jnp.asarray(mesh.nodes)

    def tip_of(s, gs):
        p = dict(params, beam=params["beam"]._replace(mu=params["beam"].mu * s, lam=params["beam"].lam * s), gravity={"g": params["gravity"]["g"] * gs})
        x, _ = static.equilibrium(system, p, x0, options=DIRECT)
        return tip(mesh, x)

    def compliance(s):
        return jax.jvp(lambda g: tip_of(s, g), (1.0,), (1.0,))[1]

    f = jax.jit(lambda s: jax.jvp(compliance, (s,), (1.0,)))
    c1, dc = f(1.0)
    cp, _ = f(1.0 + 1e-4)
    cm, _ = f(1.0 - 1e-4)
    assert float(c1) < 0 and float(dc) > 0  # stiffer beam: smaller sag per unit gravity
    assert float(dc) == pytest.approx(float(cp - cm) / 2e-4, rel=1e-6)


def test_classic_neohookean_line_search_backtracks_past_an_inverting_trial_step():
    """Regression (stability study): the classic neo-Hookean raised its J <= 0 error at a line-
    search *trial* point, so Newton could not backtrack past an inverting full step.  A single
    tet whose apex is pushed down hard: the first Newton step from rest (the linear response)
    crosses the base plane; the search must reject it (+inf there) and converge with J > 0."""
    nodes = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) * 0.01
    mesh = tj.mesh.Mesh.from_tets(nodes, np.array([[0, 1, 2, 3]]))
    body = fem.make_body(mesh, "neohookean")
    p = fem.make_params(mesh, E=10e3, nu=0.3, rho=1000.0)
    fixed = np.zeros((4, 3), bool)
    fixed[:3] = True
    system = S.make_system([terms.fem_term("tet", body), terms.force_term("push")], np.full(4, 1e-3), fixed)
    forces = np.zeros((4, 3))
    forces[3, 2] = -3.0  # N: the linear response moves the apex ~2.6x its height down
    params = {"tet": p, "push": {"forces": jnp.asarray(forces)}}
    x0 = jnp.asarray(nodes)
    opts = dataclasses.replace(DIRECT, max_iter=60)
    x, info = jax.jit(lambda xx: static.equilibrium(system, params, xx, options=opts))(x0)
    assert bool(info.converged)
    assert float(np.asarray(info.step_sizes)[0]) < 1.0  # the first full step was rejected
    J = float(np.linalg.det(np.asarray(fem.deformation_gradient(x, body))[0]))
    assert 0.0 < J < 1.0  # compressed, not inverted
    # the equilibrium balances the push: residual force on the apex vanishes
    g = jax.grad(fem.energy)(x, body, p)
    np.testing.assert_allclose(np.asarray(g)[3], forces[3], atol=1e-8)  # ∇E_int = f at equilibrium


@pytest.mark.slow  # 15 s; implicit derivatives of static solves stay in the default run through tests/test_identify.py (loss gradient vs finite differences)
def test_static_solution_gradient_taylor():
    mesh, system, params = _beam()
    x0 = jnp.asarray(mesh.nodes)
    opts = NewtonOptions(linear="direct", rtol=1e-12, atol=0.0, max_iter=40)

    def tip_of(scale):
        p = dict(params)
        p["beam"] = params["beam"]._replace(mu=params["beam"].mu * scale[0], lam=params["beam"].lam * scale[1])
        x, _ = static.equilibrium_path(system, p, x0, n_steps=2, options=opts)
        return tip(mesh, x)

    tip_of = jax.jit(tip_of)
    theta = jnp.array([1.0, 1.0])
    g = jax.jit(jax.grad(tip_of))(theta)
    d = jnp.array([0.7, -0.4])
    errs, slope = _taylor(lambda t: float(tip_of(t)), g, theta, d)
    assert abs(slope) > 1e-4  # the tip moves with the stiffness
    # second-order remainder: halving eps divides the error by ~4
    assert errs[1] < errs[0] / 3 and errs[2] < errs[1] / 3, errs
    # forward mode agrees with reverse mode
    jf = jax.jvp(tip_of, (theta,), (d,))[1]
    np.testing.assert_allclose(float(jf), slope, rtol=1e-6)


@pytest.mark.slow  # 19 s (compile-bound); out of the default run to keep it under 10 min on 2 cores
def test_implicit_rollout_gradient_taylor_with_checkpoint():
    mesh, system, params = _beam((4, 2, 2), E=20e3)
    x0 = jnp.asarray(mesh.nodes)
    opts = dynamic.ImplicitOptions(alpha=2.0, newton=NewtonOptions(linear="direct", rtol=1e-12, atol=0.0, max_iter=20))
    h = 0.02

    def final_tip(theta):
        p = dict(params)
        p["beam"] = params["beam"]._replace(mu=params["beam"].mu * theta[0])
        v0 = jnp.zeros_like(x0).at[:, 2].set(theta[1]) * S.free_mask(system)
        s0 = dynamic.initial_state(x0, v0)
        step = lambda s, xf: dynamic.implicit_step(opts, system, p, s, h, xf)
        final, outs, _ = dynamic.rollout(step, s0, 5, checkpoint=True)
        return tip(mesh, final.x)

    final_tip = jax.jit(final_tip)
    theta = jnp.array([1.0, 0.05])
    g = jax.jit(jax.grad(final_tip))(theta)
    d = jnp.array([0.5, 0.3])
    errs, slope = _taylor(lambda t: float(final_tip(t)), g, theta, d)
    assert abs(slope) > 1e-5
    assert errs[1] < errs[0] / 3 and errs[2] < errs[1] / 3, errs


@pytest.mark.slow  # 13 s; vmapped static solves are also checked in tests/test_batch.py
def test_vmap_static_solve_over_parameter_batch():
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    opts = NewtonOptions(linear="cg", rtol=1e-10, max_iter=40)
    scales = jnp.array([0.8, 1.0, 1.5])

    def solve(s):
        p = dict(params)
        p["beam"] = params["beam"]._replace(mu=params["beam"].mu * s, lam=params["beam"].lam * s)
        x, info = static.equilibrium_path(system, p, x0, n_steps=2, options=opts)
        return tip(mesh, x), info.converged[-1]

    tips, conv = jax.jit(jax.vmap(solve))(scales)
    assert bool(jnp.all(conv))
    solve1 = jax.jit(solve)
    for s, t in zip(scales, tips):
        ref, _ = solve1(s)
        np.testing.assert_allclose(float(t), float(ref), rtol=1e-7)
    assert float(tips[0]) < float(tips[1]) < float(tips[2]) < 0  # stiffer beams sag less


# ------------------------------------------------------------------------------ failures
def test_diverging_static_solve_raises_and_saves_last_good_state(tmp_path):
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    p = dict(params)
    p["gravity"] = {"g": jnp.array([0.0, 0.0, -9.81e5])}  # absurd load
    opts = NewtonOptions(linear="cg", max_iter=2, line_search=True)
    path = tmp_path / "last_good.h5"
    with pytest.raises(static.SolverError, match="static solve failed at load factor") as e:
        static.solve_static(system, p, x0, options=opts, load_steps=1, max_halvings=2)
    good = e.value.state  # the solver writes no file: the caller saves the state it carries
    assert np.all(np.isfinite(good["x"])) and 0.0 <= good["t"] < 1.0 and good["step"] == 0
    from tissuejax import output

    assert output.save_failure(path, e.value) == path and e.value.path == path
    st = output.load_state(path)
    np.testing.assert_allclose(st["x"], good["x"])
    assert st["t"] == good["t"] and "static solve failed at load factor" in st["reason"]


def test_bad_inputs_are_clear_errors():
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    with pytest.raises(ValueError, match="NaN"):
        static.solve_static(system, params, x0.at[0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match="nodes"):
        static.solve_static(system, params, x0[:-1])
    with pytest.raises(KeyError, match="missing"):
        static.solve_static(system, {"beam": params["beam"]}, x0)
    with pytest.raises(ValueError, match="method"):
        NewtonOptions(method="quasi")
    with pytest.raises(ValueError, match="lu_refresh_iters"):
        NewtonOptions(precond="lu", lu_refresh_iters=-1)
    with pytest.raises(ValueError, match="matrix_free"):
        NewtonOptions(operator="matrix_free", linear="sor")


def _reaches_the_direct_answer(*options):
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    ref = static.solve_static(system, params, x0, options=DIRECT).x
    for opts in options:
        out = static.solve_static(system, params, x0, options=opts)
        np.testing.assert_allclose(np.asarray(out.x), np.asarray(ref), atol=1e-7)


def test_matrix_free_newton_reaches_the_direct_answer():
    _reaches_the_direct_answer(NewtonOptions(operator="matrix_free", precond="none", rtol=1e-9, max_iter=40))


@pytest.mark.slow  # 20–40 s on 2 cores; the SOR inner solve itself is checked by test_sor_cg_direct_equal_dense_solve
def test_sor_newton_reaches_the_direct_answer():
    _reaches_the_direct_answer(NewtonOptions(linear="sor", sor_omega=1.7, lin_rtol=1e-3, lin_maxiter=3000, rtol=1e-9, max_iter=60))


@pytest.mark.slow
def test_forcing_and_assembled_lu_newton_reach_the_direct_answer():
    """Eisenstat–Walker forcing with Jacobi CG, and CG with the (assembled) lagged LU; the
    matrix-free lagged LU is in test_matrix_free_lu_newton_assembles_only_to_refactor."""
    _reaches_the_direct_answer(
        NewtonOptions(linear="cg", precond="jacobi", rtol=1e-9, forcing=True, max_iter=40),
        NewtonOptions(linear="cg", precond="lu", lin_rtol=1e-3, rtol=1e-9, max_iter=40),
    )


def test_lazy_cond_is_lazy_under_vmap():
    """newton._lazy_cond gives fn() where pred holds and the default elsewhere, batched or not,
    and under vmap its branch is skipped when no member needs it (lax.cond would run it for all)."""
    from tissuejax.solvers.newton import _lazy_cond

    calls = []

    def f(p, v):
        def branch():
            jax.debug.callback(lambda: calls.append(1))
            return v * 10.0

        return _lazy_cond(p, branch, v)

    v = jnp.arange(4.0)
    out = jax.jit(jax.vmap(f))(jnp.array([True, False, True, False]), v)
    np.testing.assert_array_equal(np.asarray(out), [0.0, 1.0, 20.0, 3.0])
    assert calls, "the branch must run when some member needs it"
    calls.clear()
    out = jax.jit(jax.vmap(f))(jnp.zeros(4, bool), v)
    jax.block_until_ready(out)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(v))
    assert not calls, "no member needs the branch: it must not run under vmap"
    assert float(jax.jit(f)(True, 2.0)) == 20.0 and float(jax.jit(f)(False, 2.0)) == 2.0


def _hlo_ops_run_unconditionally(hlo: str, op: str) -> int:
    """Count ``op`` instructions of compiled HLO text in computations that are not reachable
    from a ``conditional`` branch or a ``while`` body (i.e. executed on every call)."""
    import re

    comps, name = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) ", line)
        if m and line.rstrip().endswith("{"):
            name = m.group(1)
            comps[name] = []
        elif name is not None:
            comps[name].append(line)
    ref = r"%?([\w.\-]+)"
    calls = {
        c: set(re.findall(r"(?:calls|to_apply|body|condition)=" + ref, "\n".join(b))) | {x.strip(" %") for g in re.findall(r"branch_computations=\{([^}]*)\}", "\n".join(b)) for x in g.split(",")}
        for c, b in comps.items()
    }
    text = "\n".join(line for b in comps.values() for line in b)
    guarded = set(re.findall(r"body=" + ref, text)) | {x.strip(" %") for g in re.findall(r"branch_computations=\{([^}]*)\}", text) for x in g.split(",")}
    inside, todo = set(), list(guarded)
    while todo:
        c = todo.pop()
        if c in inside:
            continue
        inside.add(c)
        todo.extend(calls.get(c, ()))
    return sum(len(re.findall(rf"\b{op}\(", "\n".join(b))) for c, b in comps.items() if c not in inside)


def test_lazy_cond_branch_is_not_hoisted_out_of_its_loop():
    """Regression: a pure ``fn`` (no side effect, unlike the callback above) closed over outer
    values was hoisted by XLA's while-loop invariant code motion out of the earlier 0/1-trip
    loop form and so computed unconditionally under vmap.  In the compiled vmapped function no
    ``sine`` of the branch may run unconditionally (outside a conditional branch or loop body);
    the values stay right."""
    from tissuejax.linalg.linear import lazy_cond

    def f(x):
        y = 2.0 * x
        return lazy_cond(jnp.any(x < 0.0), lambda: jnp.sin(jnp.sin(y)), y)

    X = jnp.stack([jnp.ones(64), -jnp.ones(64)])
    g = jax.jit(jax.vmap(f))
    hlo = g.lower(X).compile().as_text()
    assert "sine(" in hlo and _hlo_ops_run_unconditionally(hlo, "sine") == 0
    expect = np.stack([2.0 * np.ones(64), np.sin(np.sin(-2.0 * np.ones(64)))])
    np.testing.assert_allclose(np.asarray(g(X)), expect, rtol=1e-15)
    sel = jax.jit(jax.vmap(lambda x: lazy_cond(jnp.any(x < 0.0), lambda: jnp.sin(jnp.sin(2.0 * x)), 2.0 * x, batched="select")))
    np.testing.assert_allclose(np.asarray(sel(X)), expect, rtol=1e-15)
    with pytest.raises(ValueError, match="batched must be"):
        lazy_cond(True, lambda: 1.0, 0.0, batched="lazy")
    with pytest.raises(TypeError, match="the default is"):
        lazy_cond(True, lambda: (1.0, 2.0), 0.0)


# ------------------------------------------------------------------------------ corotated LU
def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_node_rotations_recover_a_rigid_rotation():
    """Shape matching over the pattern's one-rings: x = Q X + t gives R_i = Q at every node and
    x = X gives I."""
    mesh, system, params = _beam((4, 2, 2))
    X = jnp.asarray(mesh.nodes)
    Q = _rotation([1.0, 2.0, 0.5], 0.9)
    R = np.asarray(linear.node_rotations(system.pattern, X @ Q.T + 0.3, X))
    np.testing.assert_allclose(R, np.broadcast_to(Q, R.shape), atol=1e-6)
    R0 = np.asarray(linear.node_rotations(system.pattern, X, X))
    np.testing.assert_allclose(R0, np.broadcast_to(np.eye(3), R0.shape), atol=1e-6)


@pytest.mark.slow  # 10 s (compile-bound); out of the default run to keep it under 10 min on 2 cores
def test_corotated_lu_is_exact_for_a_rigidly_rotated_body():
    """A factor of K(X) applied as R (LU)⁻¹ Rᵀ inverts K(Q X) = Q K(X) Qᵀ (isotropic elastic
    body, no Dirichlet rows): P⁻¹ K(QX) v = v to the float32 accuracy of the factor, while the
    plain lagged factor is off by O(1)."""
    mesh = tj.mesh.beam((4, 2, 2))
    body = fem.make_body(mesh, "stable_neohookean")
    p = fem.make_params(mesh, E=50e3, nu=0.45, rho=1000.0)
    m = np.asarray(fem.lumped_mass(body, p.rho))
    system = S.make_system([terms.fem_term("beam", body)], m, np.zeros(mesh.n_nodes, bool))
    params = {"beam": p}
    X = jnp.asarray(mesh.nodes)
    c = 3600.0 * system.mass  # M/h² keeps the free body's matrix non-singular
    Q = jnp.asarray(_rotation([0.3, 1.0, -0.2], 1.1))
    xq = X @ Q.T

    def tangent(x):
        return S.hessian_values(system, params, x, project=False, diag=c)

    handle = linear.lu_factor(system.pattern, tangent(X), X)
    np.testing.assert_allclose(np.asarray(linear.lu_reference(handle, xq)), np.asarray(X))
    v = jax.random.normal(jax.random.PRNGKey(3), X.shape)
    Av = sparse.matvec(system.pattern, tangent(xq), v)
    R = linear.node_rotations(system.pattern, xq, X)
    warped = linear.lu_preconditioner(handle, R)(Av)
    plain = linear.lu_preconditioner(handle)(Av)
    err = lambda u: float(jnp.linalg.norm(u - v) / jnp.linalg.norm(v))  # noqa: E731
    assert err(warped) < 1e-3, err(warped)
    assert err(plain) > 0.1, err(plain)


@pytest.mark.slow  # 8.5 s (a cost property, not physics); the LU-preconditioned solves stay in the default run
def test_cg_applies_the_preconditioner_once_per_iteration():
    """The last CG iteration does not apply the preconditioner it would not use: k iterations
    cost k applications (one for the start residual, k − 1 inside the loop)."""
    mesh, system, params = _beam((4, 2, 2))
    x = jnp.asarray(mesh.nodes)
    vals = sparse.apply_dirichlet(system.pattern, S.hessian_values(system, params, x, project=True, diag=10.0 * system.mass), system.fixed)
    Pj = linear.make_preconditioner("jacobi", system.pattern, vals)
    b = S.free_mask(system) * jax.random.normal(jax.random.PRNGKey(0), x.shape)
    calls = []

    def P(r):
        jax.debug.callback(lambda: calls.append(1))
        return Pj(r)

    u, info = jax.jit(lambda b: linear.cg(lambda v: sparse.matvec(system.pattern, vals, v), b, None, P, rtol=1e-8, maxiter=500))(b)
    jax.block_until_ready(u)
    k = int(info.iterations)
    assert k > 3 and float(info.residual) <= 1e-8
    assert len(calls) == k, (len(calls), k)


@pytest.mark.slow  # 15 s (compile-bound); moved out of the default run to keep it under 10 min on 2 cores
def test_matrix_free_lu_newton_assembles_only_to_refactor():
    """operator='matrix_free' with precond='lu': the implicit beam steps keep one lagged factor
    (corotated), every Newton iteration converges and the answer equals the direct solve."""
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    direct = dynamic.ImplicitOptions(alpha=6.0, newton=NewtonOptions(linear="direct", rtol=1e-10, atol=0.0, max_iter=30))
    lu = dynamic.ImplicitOptions(alpha=6.0, newton=NewtonOptions(linear="cg", precond="lu", operator="matrix_free", lin_rtol=1e-6, rtol=1e-10, atol=0.0, max_iter=30))
    step_d = jax.jit(lambda s: dynamic.implicit_step(direct, system, params, s, 1 / 60))
    step_l = jax.jit(lambda s, f: dynamic.implicit_step(lu, system, params, s, 1 / 60, factor=f))
    sd = sl = dynamic.initial_state(x0)
    f = jnp.asarray(-1, jnp.int32)
    handles = set()
    for _ in range(5):
        sd, _ = step_d(sd)
        sl, info = step_l(sl, f)
        f = info.factor
        handles.add(int(f))
        assert bool(info.converged)
    np.testing.assert_allclose(np.asarray(sl.x), np.asarray(sd.x), atol=1e-9)
    assert len(handles) <= 2, handles  # the corotated factor is reused across steps


@pytest.mark.slow  # 16 s; run with -m slow
def test_lu_solve_derivative_reuses_its_factor_and_matches_direct():
    """The implicit derivative of a solve with precond='lu' runs CG preconditioned by the
    solve's own (corotated) factor: the forward derivative of the tip with respect to (μ, λ)
    equals that of the direct solve (itself Taylor-tested above)."""
    mesh, system, params = _beam((4, 2, 2))
    x0 = jnp.asarray(mesh.nodes)
    lu = NewtonOptions(linear="cg", precond="lu", operator="matrix_free", lin_rtol=1e-6, rtol=1e-11, atol=0.0, max_iter=40, tangent_rtol=1e-11)

    def tip_of(scale, opts):
        p = dict(params)
        p["beam"] = params["beam"]._replace(mu=params["beam"].mu * scale[0], lam=params["beam"].lam * scale[1])
        x, _ = static.equilibrium(system, p, x0, options=opts)
        return tip(mesh, x)

    theta = jnp.array([1.0, 1.0])
    d = jnp.array([0.7, -0.4])
    lu_tip = lambda t: tip_of(t, lu)  # noqa: E731
    jf = jax.jit(lambda t: jax.jvp(lu_tip, (t,), (d,))[1])(theta)  # reverse mode transposes this rule
    g_direct = jax.jit(jax.grad(lambda t: tip_of(t, DIRECT)))(theta)
    assert float(jnp.linalg.norm(g_direct)) > 1e-4  # the tip moves with the stiffness
    np.testing.assert_allclose(float(jf), float(g_direct @ d), rtol=1e-7)


def test_block_inverse_closed_form_matches_lapack_and_stays_finite():
    """The block-Jacobi 3x3 inverse (cofactors, no LAPACK call: see linear._safe_inv3) equals
    numpy's LU inverse on SPD blocks of any scale; a zero block gives a finite fallback."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 3, 3))
    D = A @ np.swapaxes(A, 1, 2) + 0.05 * np.eye(3)
    D[5] *= 1e-200
    D[6] *= 1e200
    D[7] = 0.0
    inv = np.asarray(linear._safe_inv3(jnp.asarray(D)))
    ok = np.arange(40) != 7
    ref = np.linalg.inv(D[ok])
    err = np.abs(inv[ok] - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    assert err.max() < 1e-10
    assert np.all(np.isfinite(inv[7])) and np.allclose(inv[7], np.diag(np.diag(inv[7])))
    assert "lapack" not in jax.jit(linear._safe_inv3).lower(jnp.asarray(D)).as_text().lower()


# ----------------------------------------------------------------------------------------
# solver options as composable objects (tissuejax.solvers.options)
def test_composed_options_equal_the_flat_keywords_and_map_back():
    from tissuejax.solvers import options as so
    from tissuejax.solvers.newton import FLAT_DEFAULTS, Newton

    composed = Newton(linear=so.CG(precond=so.LaggedFactor(refresh_iters=12, corotate=False), rtol=1e-5, matrix_free=True), rtol=1e-8)
    flat = NewtonOptions(linear="cg", precond="lu", lu_refresh_iters=12, lu_corotate=False, lin_rtol=1e-5, operator="matrix_free", rtol=1e-8)
    assert composed == flat and hash(composed) == hash(flat)  # the same compiled-function identity
    assert NewtonOptions(**composed.flat()) == composed and set(composed.flat()) == set(FLAT_DEFAULTS)
    assert NewtonOptions(linear="sor", sor_omega=1.2, lin_maxiter=50) == Newton(linear=so.SOR(omega=1.2, max_sweeps=50))
    assert NewtonOptions() == Newton() and Newton().linear == so.CG(precond=so.BlockJacobi())
    with pytest.raises(ValueError, match=r"SOR: SOR needs 0 < omega < 2, got 2.5"):
        so.SOR(omega=2.5)
    with pytest.raises(ValueError, match="LaggedFactor: refresh_iters must be >= 0"):
        so.LaggedFactor(refresh_iters=-1)
    with pytest.raises(ValueError, match="CG: precond must be a Preconditioner"):
        so.CG(precond="lu")
    with pytest.raises(ValueError, match="NewtonOptions: operator='matrix_free' works only with linear='cg'"):
        NewtonOptions(linear="direct", operator="matrix_free")


@pytest.mark.slow  # 9 s (two compiled solves); the option objects and their TOML mapping are checked in the default run
def test_a_new_preconditioner_is_one_registered_class():
    """A preconditioner class registered under a new name drives CG through the solver and
    the scene keys, with nothing else changed; the answer equals the built-in one's."""
    import dataclasses as dc
    from typing import ClassVar

    import jax.numpy as jnp

    from tissuejax.linalg import linear as lin
    from tissuejax.solvers import options as so

    @so.register_preconditioner
    @dc.dataclass(frozen=True)
    class ScaledJacobi(so.Preconditioner):
        """The block-Jacobi inverse scaled by ``scale`` (CG's answer does not depend on it)."""

        name: ClassVar[str] = "test_scaled_jacobi"
        scale: float = 2.0

        def make(self, pattern, values, amg=None, *, components=False):
            base = lin.make_preconditioner("block_jacobi", pattern, values, components=components)
            return lambda r: self.scale * base(r)

    try:
        mesh, system, params = _beam()
        x0 = jnp.asarray(mesh.nodes)
        ref = static.solve_static(system, params, x0, options=NewtonOptions(linear="cg", precond="block_jacobi", rtol=1e-9, lin_rtol=1e-10))
        new = static.solve_static(system, params, x0, options=so_newton(so.CG(precond=ScaledJacobi(), rtol=1e-10)))
        np.testing.assert_allclose(np.asarray(new.x), np.asarray(ref.x), rtol=0, atol=1e-6 * float(jnp.abs(ref.x - x0).max()))
        assert NewtonOptions(precond="test_scaled_jacobi").linear.precond == ScaledJacobi()
        from tissuejax import scene as sc

        scene = sc.builtin("beam_sag", ["body.0.mesh.res=base", "solver.linear=cg", "solver.precond=test_scaled_jacobi"])
        assert scene.solver.newton.linear.precond == ScaledJacobi()  # the scene key reaches it too
    finally:
        so.PRECONDITIONERS.pop("test_scaled_jacobi", None)


def so_newton(linear_solver):
    from tissuejax.solvers.newton import Newton

    return Newton(linear=linear_solver, rtol=1e-9)
