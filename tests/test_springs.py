"""Mass–spring networks (SPEC §2, seed eqs. (1)–(3)): signs, units, frequencies, nonlinear
laws, autodiff vs finite differences, invariances, the two-layer thigh network, errors and
jit/vmap."""

import re

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.integrate  # noqa: E402
import scipy.linalg  # noqa: E402

from tissuejax import mesh as tmesh  # noqa: E402
from tissuejax.models import springs  # noqa: E402

# law -> extra parameters used throughout (units: k [N] for relative, [N/m] otherwise)
LAW_PARAMS = {
    "relative": {},
    "linear": {},
    "hyperbolic": {"dmax": 0.3},
    "exponential": {"beta": 4.0},
    "polynomial": {"k3": 300.0},
}
LAWS = list(LAW_PARAMS)


# jitted entry points (the body is a PyTree argument; law and sizes are static)
_energy = jax.jit(springs.energy)
_grad = jax.jit(jax.grad(springs.energy))
_hess = jax.jit(jax.hessian(springs.energy))
_tensions = jax.jit(springs.tensions)
_grad_params = jax.jit(jax.grad(springs.energy, argnums=2))
_hvp = jax.jit(lambda x, v, body, params: jax.jvp(lambda y: jax.grad(springs.energy)(y, body, params), (x,), (v,))[1])
_grad_v_diss = jax.jit(jax.grad(springs.dissipation, argnums=1))


def _force(x, body, params):
    return -_grad(jnp.asarray(x), body, params)


def _rotation(axis, angle):
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _parallel_springs(law, l0, dls, **law_params):
    """M independent springs along x (rest length l0), spring s stretched by dls[s].
    Returns (x, body, params)."""
    dls = np.asarray(dls, float)
    M = dls.size
    X = np.zeros((2 * M, 3))
    X[0::2, 1] = np.arange(M)
    X[1::2, 1] = np.arange(M)
    X[1::2, 0] = l0
    pairs = np.stack([2 * np.arange(M), 2 * np.arange(M) + 1], axis=1)
    body = springs.make_body(X, pairs, law=law)
    x = X.copy()
    x[1::2, 0] += dls
    return jnp.asarray(x), body, law_params


def _tension_curve(law, l0, dls, k, **law_params):
    """Tensions [N] of springs stretched by ``dls`` (padded to a fixed size: one compile per law)."""
    dls = np.asarray(dls, float)
    n = dls.size
    pad = np.zeros(-(-n // 64) * 64)
    pad[:n] = dls
    x, body, lp = _parallel_springs(law, l0, pad, **law_params)
    params = springs.make_params(body, k, **lp)
    return np.asarray(_tensions(x, body, params))[:n]


def _perturbed_box(seed=0, amp=0.06):
    m = tmesh.box(2, 2, 2)
    rng = np.random.default_rng(seed)
    x = m.nodes + amp * rng.standard_normal(m.nodes.shape)
    return m, jnp.asarray(x), rng


# ---------------------------------------------------------------------------------------
# 1. seed eq. (2): signs and units
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("stretch", [0.01, -0.01])
def test_relative_law_force_sign_and_units(stretch):
    l0, k = 0.1, 2.0  # k in newtons: force at 100 % strain
    X = np.array([[0.0, 0.0, 0.0], [l0, 0.0, 0.0]])
    body = springs.make_body(X, [[0, 1]], law="relative")
    params = springs.make_params(body, k)
    x = X.copy()
    x[1, 0] += stretch
    F = np.asarray(_force(x, body, params))
    eps = stretch / l0
    # node 0 is i, node 1 is j; u_ij = (x_i − x_j)/l = −e_x; F_i = −k ε u = +k ε e_x
    np.testing.assert_allclose(F[0], [k * eps, 0, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(F[1], -F[0], rtol=1e-12, atol=1e-15)
    if stretch > 0:
        assert F[0, 0] > 0 and F[1, 0] < 0  # pulled toward each other
    else:
        assert F[0, 0] < 0 and F[1, 0] > 0  # pushed apart
    assert abs(F[0, 0]) == pytest.approx(k * abs(eps), rel=1e-12)  # 2 N × 10 % = 0.2 N
    np.testing.assert_allclose(_tensions(jnp.asarray(x), body, params), [k * eps], rtol=1e-12)
    assert float(_energy(jnp.asarray(x), body, params)) == pytest.approx(0.5 * k * l0 * eps**2, rel=1e-12)


@pytest.mark.parametrize("stretch", [0.01, -0.01])
def test_linear_law_force_sign_and_units(stretch):
    l0, k = 0.1, 2.0  # k in N/m
    X = np.array([[0.0, 0.0, 0.0], [l0, 0.0, 0.0]])
    body = springs.make_body(X, [[0, 1]], law="linear")
    params = springs.make_params(body, k)
    x = X.copy()
    x[1, 0] += stretch
    F = np.asarray(_force(x, body, params))
    np.testing.assert_allclose(F[0], [k * stretch, 0, 0], rtol=1e-12, atol=1e-15)  # 0.02 N, not 0.2 N
    np.testing.assert_allclose(F[1], -F[0], rtol=1e-12, atol=1e-15)
    assert np.sign(F[0, 0]) == np.sign(stretch)


def test_force_points_toward_other_node_in_generic_direction():
    rng = np.random.default_rng(3)
    xi, xj = rng.standard_normal(3), rng.standard_normal(3)
    l0 = 0.8 * np.linalg.norm(xi - xj)  # stretched
    for law in LAWS:
        body = springs.make_body(np.stack([xi, xj]), [[0, 1]], law=law, rest_lengths=[l0])
        params = springs.make_params(body, 5.0, **LAW_PARAMS[law])
        F = np.asarray(_force(np.stack([xi, xj]), body, params))
        u = (xi - xj) / np.linalg.norm(xi - xj)
        t = float(_tensions(jnp.asarray(np.stack([xi, xj])), body, params)[0])
        assert t > 0
        np.testing.assert_allclose(F[0], -t * u, rtol=1e-12)  # F_i = −t u_ij: toward j
        np.testing.assert_allclose(F[1], t * u, rtol=1e-12)


def _damping_setup(direction, normalised):
    l0, c = 0.1, 0.7
    u = np.asarray(direction, float)
    u = u / np.linalg.norm(u)
    # stretched 20 % so that l ≠ l⁰ distinguishes the normalisation by l⁰ from one by l
    X = np.stack([np.zeros(3), l0 * u])
    body = springs.make_body(X, [[0, 1]], law="relative", damping_normalised=normalised)
    params = springs.make_params(body, 1.0, c=c)
    x = np.stack([np.zeros(3), 1.2 * l0 * u])
    rng = np.random.default_rng(7)
    v = rng.standard_normal((2, 3))
    Fd = -np.asarray(_grad_v_diss(jnp.asarray(x), jnp.asarray(v), body, params))
    uij = (x[0] - x[1]) / np.linalg.norm(x[0] - x[1])
    return l0, c, uij, v, Fd


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.3, -1.0, 0.5)])
def test_relative_damping_force(direction):
    l0, c, u, v, Fd = _damping_setup(direction, normalised=True)
    epsdot = np.dot(v[0] - v[1], u) / l0  # relative elongation rate [1/s]
    np.testing.assert_allclose(Fd[0], -c * epsdot * u, rtol=1e-12, atol=1e-15)  # c in N·s
    np.testing.assert_allclose(Fd[1], c * epsdot * u, rtol=1e-12, atol=1e-15)
    # damping only acts along the spring: velocity perpendicular to u is not damped
    perp = np.cross(u, [0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.cross(u, [1.0, 0.0, 0.0])
    assert abs(np.dot(Fd[0], perp)) < 1e-14


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (0.3, -1.0, 0.5)])
def test_unnormalised_damping_force(direction):
    _, c, u, v, Fd = _damping_setup(direction, normalised=False)
    rate = np.dot(v[0] - v[1], u)  # m/s
    np.testing.assert_allclose(Fd[0], -c * rate * u, rtol=1e-12, atol=1e-15)  # c in N·s/m
    np.testing.assert_allclose(Fd[1], c * rate * u, rtol=1e-12, atol=1e-15)


def test_damping_dissipation_is_nonnegative_and_zero_for_rigid_velocity():
    m, x, rng = _perturbed_box(1)
    body = springs.edge_body(m, law="relative")
    params = springs.make_params(body, 1.0, c=0.3)
    v = jnp.asarray(rng.standard_normal(x.shape))
    assert float(springs.dissipation(x, v, body, params)) > 0
    # rigid velocity field v = ω × x + t gives zero strain rate
    omega, tr = np.array([0.3, -1.2, 0.7]), np.array([1.0, 2.0, -0.5])
    v_rigid = jnp.asarray(np.cross(omega, np.asarray(x)) + tr)
    assert abs(float(springs.dissipation(x, v_rigid, body, params))) < 1e-25


def test_node_drag_force():
    rng = np.random.default_rng(2)
    v = jnp.asarray(rng.standard_normal((4, 3)))
    F = -jax.grad(springs.drag_dissipation)(v, 0.25)
    np.testing.assert_allclose(F, -0.25 * np.asarray(v), rtol=1e-14)
    d = jnp.array([0.1, 0.2, 0.3, 0.4])
    F = -jax.grad(springs.drag_dissipation)(v, d)
    np.testing.assert_allclose(F, -np.asarray(d)[:, None] * np.asarray(v), rtol=1e-14)


# ---------------------------------------------------------------------------------------
# 2. two-mass frequency
# ---------------------------------------------------------------------------------------
def _two_mass(m1=0.002, m2=0.005, l0=0.02, k=1.5, direction=(1.0, 0.0, 0.0)):
    u = np.asarray(direction, float)
    u = u / np.linalg.norm(u)
    X = np.stack([np.array([0.01, -0.02, 0.03]), np.array([0.01, -0.02, 0.03]) + l0 * u])
    body = springs.make_body(X, [[0, 1]], law="relative")
    params = springs.make_params(body, k)
    omega = np.sqrt((k / l0) * (1 / m1 + 1 / m2))
    return X, body, params, np.array([m1, m2]), omega


@pytest.mark.parametrize("direction", [(1.0, 0.0, 0.0), (1.0, 2.0, -0.5)])
def test_two_mass_eigenfrequency(direction):
    X, body, params, m, omega = _two_mass(direction=direction)
    H = np.asarray(_hess(jnp.asarray(X), body, params)).reshape(6, 6)
    np.testing.assert_allclose(H, H.T, atol=1e-9)
    M = np.diag(np.repeat(m, 3))
    lam, modes = scipy.linalg.eigh(H, M)
    assert np.sqrt(lam[-1]) == pytest.approx(omega, rel=1e-10)
    np.testing.assert_allclose(lam[:-1], 0.0, atol=1e-10 * lam[-1])  # 5 rigid modes at rest
    # the one vibrating mode moves the masses in opposition along the spring axis
    mode = modes[:, -1].reshape(2, 3)
    u = (X[1] - X[0]) / np.linalg.norm(X[1] - X[0])
    np.testing.assert_allclose(np.cross(mode[0], u), 0.0, atol=1e-9 * np.linalg.norm(mode))
    np.testing.assert_allclose(m[0] * mode[0] + m[1] * mode[1], 0.0, atol=1e-9 * np.linalg.norm(mode))


def test_two_mass_oscillation_period():
    X, body, params, m, omega = _two_mass()
    force = jax.jit(lambda q: -jax.grad(springs.energy)(q, body, params))
    minv = np.repeat(1.0 / m, 3)
    l0 = X[1, 0] - X[0, 0]

    def rhs(t, y):
        q, v = y[:6], y[6:]
        return np.concatenate([v, minv * np.asarray(force(jnp.asarray(q.reshape(2, 3)))).ravel()])

    x0 = X.copy()
    amp = 1e-3 * l0
    x0[0, 0] -= amp * m[1] / m.sum()  # keep the centre of mass at rest
    x0[1, 0] += amp * m[0] / m.sum()

    def crossing(t, y):  # elongation changes sign (upward)
        return (y[3] - y[0]) - l0

    crossing.direction = 1.0
    T = 2 * np.pi / omega
    sol = scipy.integrate.solve_ivp(
        rhs,
        (0.0, 3.6 * T),
        np.concatenate([x0.ravel(), np.zeros(6)]),
        method="DOP853",
        rtol=1e-10,
        atol=1e-14,
        events=crossing,
    )
    assert sol.success
    te = sol.t_events[0]
    assert te.size >= 3
    periods = np.diff(te)
    np.testing.assert_allclose(periods, T, rtol=1e-4)
    # amplitude conserved (no damping), centre of mass fixed
    y = sol.y
    assert np.max(np.abs(y[3] - y[0] - l0)) == pytest.approx(amp, rel=1e-6)
    com = (m[0] * y[0:3] + m[1] * y[3:6]) / m.sum()
    np.testing.assert_allclose(com, com[:, :1] * np.ones_like(com), atol=1e-12)


# ---------------------------------------------------------------------------------------
# 3. nonlinear laws (SPEC §2.4)
# ---------------------------------------------------------------------------------------
K_V, DMAX, L0 = 120.0, 0.02, 0.1


def test_hyperbolic_closed_form():
    dls = np.linspace(-0.99, 0.99, 41) * DMAX
    t = _tension_curve("hyperbolic", L0, dls, K_V, dmax=DMAX)
    g = K_V * dls / (1 - np.abs(dls) / DMAX)
    np.testing.assert_allclose(t, g, rtol=1e-10, atol=1e-12)
    # also just below the clamp point (1 − 1e-3) Δmax
    dls = np.array([-1, 1]) * (1 - 1.0001e-3) * DMAX
    np.testing.assert_allclose(_tension_curve("hyperbolic", L0, dls, K_V, dmax=DMAX), K_V * dls / (1 - np.abs(dls) / DMAX), rtol=1e-8)


def test_exponential_closed_form():
    beta = 50.0
    dls = np.linspace(-0.05, 0.05, 41)
    t = _tension_curve("exponential", L0, dls, K_V, beta=beta)
    g = np.sign(dls) * (K_V / beta) * np.expm1(beta * np.abs(dls))
    np.testing.assert_allclose(t, g, rtol=1e-10, atol=1e-12)
    # symmetric law
    np.testing.assert_allclose(t, -t[::-1], rtol=1e-12, atol=1e-12)


def test_polynomial_closed_form():
    k3 = 4e5
    dls = np.linspace(-0.05, 0.05, 41)
    t = _tension_curve("polynomial", L0, dls, K_V, k3=k3)
    np.testing.assert_allclose(t, K_V * dls + k3 * dls**3, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    "law,lp,slope",
    [
        ("linear", {}, K_V),
        ("relative", {}, K_V / L0),
        ("hyperbolic", {"dmax": DMAX}, K_V),
        ("hyperbolic", {"dmax": DMAX, "compression_only": 1.0}, K_V),
        ("exponential", {"beta": 50.0}, K_V),
        ("polynomial", {"k3": 4e5}, K_V),
    ],
)
def test_small_strain_slope(law, lp, slope):
    h = 1e-9  # the hyperbolic secant slope is k/(1 − h/Δmax): first order in h
    t = _tension_curve(law, L0, [-h, 0.0, h], K_V, **lp)
    assert abs(t[1]) < 1e-13 * K_V * L0  # zero at rest up to rounding (jit reassociates)
    assert (t[2] - t[0]) / (2 * h) == pytest.approx(slope, rel=1e-6)
    # the linearised stiffness at rest (autodiff Hessian of the energy) is the same slope
    X = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    body = springs.make_body(X, [[0, 1]], law=law)
    params = springs.make_params(body, K_V, **lp)
    H = _hess(jnp.asarray(X), body, params)
    assert float(H[1, 0, 1, 0]) == pytest.approx(slope, rel=1e-12)


def test_hyperbolic_stiffens_monotonically():
    dls = np.linspace(0.0, 0.995, 200)[1:] * DMAX
    t = _tension_curve("hyperbolic", L0, dls, K_V, dmax=DMAX)
    assert np.all(np.diff(t) > 0)
    assert np.all(np.diff(t / dls) > 0)  # secant stiffness grows
    assert np.all(np.diff(np.diff(t)) > 0)  # convex: tangent stiffness grows
    assert t[-1] > 50 * K_V * dls[-1]  # stiffens sharply near Δmax (incompressibility)
    tc = _tension_curve("hyperbolic", L0, -dls, K_V, dmax=DMAX)
    np.testing.assert_allclose(tc, -t, rtol=1e-12)  # symmetric


def test_hyperbolic_past_clamp_finite_continuous_linear():
    ac = (1 - 1e-3) * DMAX
    s_c = K_V / (1 - ac / DMAX) ** 2
    # values on both sides of the clamp
    h = 1e-8 * DMAX
    for sgn in (1.0, -1.0):
        d = sgn * np.array([ac - 2 * h, ac - h, ac, ac + h, ac + 2 * h])
        t = _tension_curve("hyperbolic", L0, d, K_V, dmax=DMAX)
        assert np.all(np.isfinite(t))
        np.testing.assert_allclose(t[2], sgn * K_V * ac / (1 - ac / DMAX), rtol=1e-9)
        left = (t[2] - t[0]) / (d[2] - d[0])
        right = (t[4] - t[2]) / (d[4] - d[2])
        assert left == pytest.approx(s_c, rel=1e-4)
        assert right == pytest.approx(s_c, rel=1e-6)  # positions round ΔL to ~1e-17 m
    # linear beyond the clamp: equally spaced points are collinear, slope s_c
    d = np.array([1.2, 1.6, 2.0]) * DMAX
    t = _tension_curve("hyperbolic", L0, np.concatenate([d, -d]), K_V, dmax=DMAX)
    np.testing.assert_allclose(t[1], 0.5 * (t[0] + t[2]), rtol=1e-12)
    np.testing.assert_allclose((t[2] - t[0]) / (d[2] - d[0]), s_c, rtol=1e-10)
    np.testing.assert_allclose(t[3:], -t[:3], rtol=1e-12)
    # energies, forces, Hessians and parameter gradients finite at ΔL = ±2 Δmax
    x, body, lp = _parallel_springs("hyperbolic", L0, [2 * DMAX, -2 * DMAX, 0.5 * DMAX], dmax=DMAX)
    params = springs.make_params(body, K_V, **lp)
    H = np.asarray(_hess(x, body, params))
    for arr in (
        _energy(x, body, params),
        _grad(x, body, params),
        H,
        *jax.tree_util.tree_leaves(_grad_params(x, body, params)),
    ):
        assert np.all(np.isfinite(np.asarray(arr)))
    assert H[1, 0, 1, 0] == pytest.approx(s_c, rel=1e-9)  # tangent stiffness past the clamp


def test_hyperbolic_compression_only():
    dls = np.linspace(-0.99, 0.99, 41) * DMAX
    t = _tension_curve("hyperbolic", L0, dls, K_V, dmax=DMAX, compression_only=1.0)
    g = np.where(dls > 0, K_V * dls, K_V * dls / (1 - np.abs(dls) / DMAX))
    np.testing.assert_allclose(t, g, rtol=1e-10, atol=1e-12)
    # well past Δmax in tension it stays linear (no clamp involved)
    t = _tension_curve("hyperbolic", L0, [3 * DMAX], K_V, dmax=DMAX, compression_only=1.0)
    np.testing.assert_allclose(t, [3 * K_V * DMAX], rtol=1e-12)
    # per-spring flag: only flagged springs are compression-only
    x, body, lp = _parallel_springs("hyperbolic", L0, [0.5 * DMAX, 0.5 * DMAX], dmax=DMAX)
    params = springs.make_params(body, K_V, dmax=DMAX, compression_only=jnp.array([1.0, 0.0]))
    t = np.asarray(_tensions(x, body, params))
    np.testing.assert_allclose(t, [K_V * 0.5 * DMAX, K_V * 0.5 * DMAX / 0.5], rtol=1e-12)


@pytest.mark.parametrize("beta", [1e-2, 1e-4, 1e-6])
def test_exponential_small_beta_is_linear(beta):
    dls = np.linspace(-0.05, 0.05, 11)
    t = _tension_curve("exponential", L0, dls, K_V, beta=beta)
    # (k/β)(e^{β|Δ|} − 1) = kΔ(1 + β|Δ|/2 + …)
    np.testing.assert_allclose(t, K_V * dls, rtol=0.6 * beta * 0.05 + 1e-9, atol=1e-7 * K_V * 0.05)
    x, body, lp = _parallel_springs("exponential", L0, dls, beta=beta)
    e = float(_energy(x, body, springs.make_params(body, K_V, **lp)))
    assert e == pytest.approx(0.5 * K_V * np.sum(dls**2), rel=0.4 * beta * 0.05 + 1e-6)


@pytest.mark.parametrize("beta", [1e-10, 0.0])
def test_exponential_vanishing_beta_is_linear(beta):
    dls = np.linspace(-0.05, 0.05, 11)
    t = _tension_curve("exponential", L0, dls, K_V, beta=beta)
    np.testing.assert_allclose(t, K_V * dls, rtol=1e-8, atol=1e-12 * K_V * 0.05)
    x, body, lp = _parallel_springs("exponential", L0, dls, beta=beta)
    e = float(_energy(x, body, springs.make_params(body, K_V, **lp)))
    assert e == pytest.approx(0.5 * K_V * np.sum(dls**2), rel=1e-8)
    x, body, lp = _parallel_springs("exponential", L0, [1e-3], beta=beta)
    t = float(_tensions(x, body, springs.make_params(body, K_V, **lp))[0])
    dl = float(springs.spring_lengths(x, body)[0] - body.rest[0])
    assert t == pytest.approx(K_V * dl, rel=1e-8)


def test_register_custom_law():
    name = "test_quadratic_plus_cubic"

    def custom(dl, p):
        return 0.5 * p["k"] * dl**2 + p["a"] * dl**3 / 3.0

    springs.register_law(name, custom, ("k", "a"))
    try:
        assert name in springs.SPRING_LAWS
        X = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0], [L0, L0, 0.0]])
        body = springs.make_body(X, [[0, 1], [1, 2]], law=name)
        assert body.law == name
        with pytest.raises(ValueError, match="'a'"):
            springs.make_params(body, K_V)
        params = springs.make_params(body, K_V, a=1e3)
        x = jnp.asarray(X).at[1, 0].add(0.01)
        t = np.asarray(_tensions(x, body, params))
        dl = np.asarray(springs.spring_lengths(x, body) - body.rest)
        np.testing.assert_allclose(t, K_V * dl + 1e3 * dl**2, rtol=1e-12)
        F = np.asarray(_force(x, body, params))
        np.testing.assert_allclose(F.sum(0), 0.0, atol=1e-12)  # internal forces balance
        assert np.all(np.isfinite(F))
    finally:
        springs.SPRING_LAWS.pop(name, None)
    with pytest.raises(ValueError, match="unknown spring law"):
        springs.make_body(np.zeros((2, 3)) + [[0, 0, 0], [1, 0, 0]], [[0, 1]], law=name)


# ---------------------------------------------------------------------------------------
# 4. autodiff vs central finite differences
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("law", LAWS)
def test_gradient_and_hvp_match_finite_differences(law):
    m, x, rng = _perturbed_box(11)
    body = springs.edge_body(m, law=law)
    S = body.n_springs
    k = 50.0 * (1 + 0.5 * rng.random(S))
    params = springs.make_params(body, k, **LAW_PARAMS[law])
    dl = np.asarray(springs.spring_lengths(x, body) - body.rest)
    assert np.max(np.abs(dl)) > 0.02  # genuinely deformed
    if law == "hyperbolic":
        assert np.max(np.abs(dl)) < 0.99 * LAW_PARAMS[law]["dmax"]  # inside the hyperbolic branch

    def E(q):
        return _energy(q, body, params)

    def G(q):
        return _grad(q, body, params)

    g = np.asarray(G(x))
    h = 1e-6
    # full central-difference gradient
    g_fd = np.zeros(x.size)
    xf = np.asarray(x).ravel()
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        g_fd[i] = (float(E(jnp.asarray((xf + e).reshape(x.shape)))) - float(E(jnp.asarray((xf - e).reshape(x.shape))))) / (2 * h)
    np.testing.assert_allclose(g.ravel(), g_fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(g)))
    # Hessian-vector products (forward-over-reverse) vs differences of the gradient
    for _ in range(3):
        v = jnp.asarray(rng.standard_normal(x.shape))
        hv = _hvp(x, v, body, params)
        hv_fd = (np.asarray(G(x + h * v)) - np.asarray(G(x - h * v))) / (2 * h)
        np.testing.assert_allclose(np.asarray(hv), hv_fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(hv_fd)))
        # symmetric Hessian: w·(H v) = v·(H w)
        w = jnp.asarray(rng.standard_normal(x.shape))
        hw = _hvp(x, w, body, params)
        assert float(jnp.vdot(w, hv)) == pytest.approx(float(jnp.vdot(v, hw)), rel=1e-10)


@pytest.mark.parametrize("law", LAWS)
def test_parameter_gradient_matches_finite_differences(law):
    m, x, rng = _perturbed_box(5)
    body = springs.edge_body(m, law=law)
    S = body.n_springs
    params = springs.make_params(body, 50.0 * (1 + 0.5 * rng.random(S)), **LAW_PARAMS[law])
    gp = _grad_params(x, body, params)
    assert np.all(np.asarray(gp["c"]) == 0.0)  # damping does not enter the elastic energy
    h = 1e-6
    for name in ["k", *LAW_PARAMS[law]]:
        dp = rng.standard_normal(S)
        scale = float(np.mean(np.abs(np.asarray(params[name]))))
        hp = h * scale
        plus = dict(params, **{name: params[name] + hp * dp})
        minus = dict(params, **{name: params[name] - hp * dp})
        fd = (float(_energy(x, body, plus)) - float(_energy(x, body, minus))) / (2 * hp)
        ad = float(np.dot(np.asarray(gp[name]), dp))
        assert ad == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(float(_energy(x, body, params))) / scale)
    # the energy is linear in k for the linear and relative laws: E = Σ k_s ∂E/∂k_s
    if law in ("linear", "relative"):
        assert float(jnp.dot(gp["k"], params["k"])) == pytest.approx(float(_energy(x, body, params)), rel=1e-12)


# ---------------------------------------------------------------------------------------
# 5. rigid motions
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("law", LAWS)
def test_rigid_motion_is_free(law):
    m = tmesh.box(2, 2, 2)
    body = springs.edge_body(m, law=law)
    params = springs.make_params(body, 80.0, **LAW_PARAMS[law])
    R = _rotation([0.3, -0.7, 0.5], 1.1)
    x = jnp.asarray(m.nodes @ R.T + np.array([0.4, -1.3, 2.0]))
    assert abs(float(_energy(x, body, params))) < 1e-20
    np.testing.assert_allclose(_force(x, body, params), 0.0, atol=1e-10)
    np.testing.assert_allclose(_tensions(x, body, params), 0.0, atol=1e-10)
    # a deformation is not free
    y = x.at[0, 0].add(0.05)
    assert float(_energy(y, body, params)) > 1e-6


@pytest.mark.parametrize("law", LAWS)
def test_rigid_motion_with_anchors_is_not_free(law):
    m = tmesh.box(2, 2, 2)
    N = m.n_nodes
    bottom = m.node_sets["zmin"]
    anchors = m.nodes[bottom] - np.array([0.0, 0.0, 0.2])
    pairs = np.concatenate([m.edges, np.stack([bottom, N + np.arange(bottom.size)], axis=1)])
    body = springs.make_body(m.nodes, pairs, anchors=anchors, law=law)
    params = springs.make_params(body, 80.0, **LAW_PARAMS[law])
    X = jnp.asarray(m.nodes)
    assert abs(float(_energy(X, body, params))) < 1e-20
    np.testing.assert_allclose(_force(X, body, params), 0.0, atol=1e-10)
    R = _rotation([0.0, 0.0, 1.0], 0.1)
    for x in (X + jnp.array([0.05, 0.0, 0.0]), jnp.asarray(m.nodes @ R.T)):
        assert float(_energy(x, body, params)) > 1e-4
        F = np.asarray(_force(x, body, params))
        assert np.max(np.abs(F[bottom])) > 1e-3
        # the anchors carry the net reaction: nodal forces no longer sum to zero
        assert np.linalg.norm(F.sum(0)) > 1e-3


# ---------------------------------------------------------------------------------------
# 6. two-layer thigh network (SPEC §2.4)
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def skin():
    return tmesh.thigh().surface_mesh("skin")


def test_thigh_network_topology(skin):
    surf, vol = springs.thigh_network(skin, thickness=0.03)
    n = skin.nodes.shape[0]
    assert surf.n_nodes == vol.n_nodes == n
    assert surf.law == "linear" and vol.law == "hyperbolic"
    e_surf = {tuple(sorted(p)) for p in np.asarray(surf.pairs).tolist()}
    e_mesh = {tuple(sorted(p)) for p in np.asarray(skin.edges()).tolist()}
    assert e_surf == e_mesh
    assert surf.anchors.shape[0] == 0
    # one volume spring per skin node, to its own anchor
    assert vol.n_springs == n
    pairs = np.asarray(vol.pairs)
    np.testing.assert_array_equal(np.sort(pairs[:, 0]), np.arange(n))
    assert np.all(pairs[:, 1] >= n)
    anchors = np.asarray(vol.anchors)[pairs[:, 1] - n]
    nodes = skin.nodes[pairs[:, 0]]
    r_node = np.hypot(nodes[:, 0], nodes[:, 1])
    r_anchor = np.hypot(anchors[:, 0], anchors[:, 1])
    np.testing.assert_allclose(r_node, 0.075, rtol=1e-12)
    np.testing.assert_allclose(r_anchor, r_node - 0.03, rtol=1e-12)
    np.testing.assert_allclose(anchors[:, 2], nodes[:, 2], atol=1e-15)  # radially inward
    np.testing.assert_allclose(np.arctan2(anchors[:, 1], anchors[:, 0]), np.arctan2(nodes[:, 1], nodes[:, 0]), atol=1e-12)
    np.testing.assert_allclose(vol.rest, 0.03, rtol=1e-12)


def test_thigh_network_forces(skin):
    surf, vol = springs.thigh_network(skin, thickness=0.03)
    n = skin.nodes.shape[0]
    ks, kv, dmax = 40.0, 150.0, 0.02
    ps = springs.make_params(surf, ks, c=0.1)
    pv = springs.make_params(vol, kv * (1 + 0.3 * np.cos(np.arange(n))), dmax=dmax, c=0.2)

    def E(x):
        return springs.energy(x, surf, ps) + springs.energy(x, vol, pv)

    X = jnp.asarray(skin.nodes)
    gE = jax.jit(jax.grad(E))
    assert abs(float(jax.jit(E)(X))) < 1e-20
    np.testing.assert_allclose(gE(X), 0.0, atol=1e-10)
    i = int(np.argmin(np.abs(skin.nodes[:, 2] - 0.1)))  # a node mid-length
    er = np.array([skin.nodes[i, 0], skin.nodes[i, 1], 0.0])
    er /= np.linalg.norm(er)
    kvi = float(pv["k"][i])
    deltas = np.array([0.002, 0.005, 0.01, 0.015, 0.019])
    f_out, f_vol = [], []
    for d in deltas:
        x = X.at[i].add(-d * jnp.asarray(er))
        f_out.append(float(jnp.dot(-gE(x)[i], er)))
        f_vol.append(float(jnp.dot(-_grad(x, vol, pv)[i], er)))
    f_out, f_vol = np.array(f_out), np.array(f_vol)
    # the volume spring is radial: its force is exactly the hyperbolic law of the indentation
    np.testing.assert_allclose(f_vol, kvi * deltas / (1 - deltas / dmax), rtol=1e-10)
    assert np.all(f_out > 0)  # pushes back out
    assert np.all(f_out > f_vol)  # the skin membrane adds to it
    assert np.all(np.diff(f_out / deltas) > 0)  # super-linear
    assert f_out[-1] / deltas[-1] > 5 * f_out[0] / deltas[0]


def test_thigh_network_errors(skin):
    with pytest.raises(ValueError, match="thickness"):
        springs.thigh_network(skin, thickness=0.075)
    with pytest.raises(ValueError, match="thickness"):
        springs.thigh_network(skin, thickness=0.2)
    with pytest.raises(ValueError, match="thickness"):
        springs.thigh_network(skin, thickness=0.0)
    # other laws for the volume layer
    _, vol = springs.thigh_network(skin, thickness=0.01, volume_law="exponential")
    assert vol.law == "exponential"
    np.testing.assert_allclose(vol.rest, 0.01, rtol=1e-12)


# ---------------------------------------------------------------------------------------
# 7. errors
# ---------------------------------------------------------------------------------------
X2 = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])


def test_error_unknown_law():
    with pytest.raises(ValueError) as ei:
        springs.make_body(X2, [[0, 1]], law="hookean")
    msg = str(ei.value)
    assert "hookean" in msg
    for law in LAWS:
        assert law in msg


def test_error_pairs_out_of_range():
    with pytest.raises(ValueError, match=r"outside 0\.\.1"):
        springs.make_body(X2, [[0, 2]])
    with pytest.raises(ValueError, match="outside"):
        springs.make_body(X2, [[-1, 1]])
    with pytest.raises(ValueError, match=r"outside 0\.\.2"):
        springs.make_body(X2, [[0, 3]], anchors=[[0.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match=r"\(S,2\)"):
        springs.make_body(X2, [0, 1])
    with pytest.raises(ValueError, match="non-empty"):
        springs.make_body(X2, np.zeros((0, 2), int))


def test_error_spring_between_anchors():
    with pytest.raises(ValueError, match="two anchors"):
        springs.make_body(X2, [[0, 1], [2, 3]], anchors=[[0.0, 1.0, 0.0], [0.0, 2.0, 0.0]])


def test_error_zero_rest_length():
    with pytest.raises(ValueError, match="zero rest length"):
        springs.make_body(np.zeros((2, 3)), [[0, 1]])
    with pytest.raises(ValueError, match="spring 1 has zero rest length"):
        springs.make_body(np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]]), [[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="zero rest length"):
        springs.make_body(X2, [[0, 1]], rest_lengths=[0.0])


def test_error_wrong_positions_shape():
    body = springs.make_body(X2, [[0, 1]])
    params = springs.make_params(body, 1.0)
    with pytest.raises(ValueError, match=re.escape("(3, 3)")) as ei:
        springs.energy(jnp.zeros((3, 3)), body, params)
    assert "(2, 3)" in str(ei.value)
    with pytest.raises(ValueError, match=re.escape("(6,)")):
        springs.energy(jnp.zeros(6), body, params)
    with pytest.raises(ValueError, match="shape"):
        springs.make_body(np.zeros((2, 2)), [[0, 1]])


def test_error_missing_law_parameter():
    for law, needed in [("hyperbolic", "dmax"), ("exponential", "beta"), ("polynomial", "k3")]:
        body = springs.make_body(X2, [[0, 1]], law=law)
        with pytest.raises(ValueError, match=needed):
            springs.make_params(body, 1.0)


def test_error_bad_parameter_values():
    body = springs.make_body(X2, [[0, 1]])
    with pytest.raises(ValueError, match="k must be >= 0"):
        springs.make_params(body, -1.0)
    with pytest.raises(ValueError, match=re.escape("(1,)")):
        springs.make_params(body, np.ones(3))
    hb = springs.make_body(X2, [[0, 1]], law="hyperbolic")
    with pytest.raises(ValueError, match="dmax"):
        springs.make_params(hb, 1.0, dmax=0.0)


# ---------------------------------------------------------------------------------------
# 8. jit / vmap
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("law", ["relative", "hyperbolic"])
def test_jit_with_body_argument(law):
    m, x, _ = _perturbed_box(4, amp=0.03)
    body = springs.edge_body(m, law=law)
    params = springs.make_params(body, 60.0, **LAW_PARAMS[law])
    e_eager = float(springs.energy(x, body, params))
    assert float(jax.jit(springs.energy)(x, body, params)) == pytest.approx(e_eager, rel=1e-13)
    # a different body of the same structure (other rest lengths) goes through the same trace
    body2 = springs.make_body(m.nodes * 1.1, m.edges, law=law)
    assert float(_energy(x, body2, params)) == pytest.approx(float(springs.energy(x, body2, params)), rel=1e-13)
    assert float(_energy(x, body2, params)) != pytest.approx(e_eager, rel=1e-3)
    v = 0.1 * x
    d_jit = jax.jit(springs.dissipation)(x, v, body, params)
    assert float(d_jit) == pytest.approx(float(springs.dissipation(x, v, body, params)), rel=1e-13)


def test_vmap_over_stiffness():
    m, x, _ = _perturbed_box(6, amp=0.03)
    body = springs.edge_body(m, law="hyperbolic")
    params = springs.make_params(body, 1.0, dmax=0.3)
    ks = jnp.array([1.0, 10.0, 55.0, 300.0])

    @jax.jit
    def E(k):
        return springs.energy(x, body, dict(params, k=jnp.full((body.n_springs,), k)))

    batched = jax.jit(jax.vmap(E))(ks)
    loop = np.array([float(E(k)) for k in ks])
    np.testing.assert_allclose(batched, loop, rtol=1e-13)
    np.testing.assert_allclose(loop, loop[0] * np.asarray(ks), rtol=1e-12)  # E ∝ k
    # batched forces over a batch of configurations too
    xs = jnp.stack([x, 1.01 * x, 0.99 * x])
    Fb = jax.jit(jax.vmap(lambda q: -jax.grad(springs.energy)(q, body, params)))(xs)
    for b in range(3):
        np.testing.assert_allclose(Fb[b], _force(xs[b], body, params), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    "law,kw",
    [("relative", {}), ("linear", {}), ("hyperbolic", {"dmax": 0.5}), ("exponential", {"beta": 3.0}), ("polynomial", {"k3": 10.0})],
)
def test_fast_gradient_path_equals_autodiff_reference(law, kw):
    """jax.grad(springs.energy) takes the hand-written (3, S) path; it must equal autodiff of
    the plain energy, and so must its Hessian-vector product and the parameter gradient."""
    m = tmesh.box(2, 2, 2)
    rng = np.random.default_rng(7)
    x = jnp.asarray(m.nodes + 0.05 * rng.standard_normal(m.nodes.shape))
    v = jnp.asarray(rng.standard_normal(m.nodes.shape))
    b = springs.edge_body(m, law=law)
    p = springs.make_params(b, 2.0, **kw)
    # jitted (eager op-by-op autodiff of these laws costs seconds of per-primitive compiles)
    g1 = jax.jit(jax.grad(springs.energy))(x, b, p)
    g2 = jax.jit(jax.grad(springs.energy_reference))(x, b, p)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-12, atol=1e-14 * float(jnp.abs(g2).max()))
    hvp = jax.jit(lambda e, y, w: jax.jvp(lambda z: jax.grad(e)(z, b, p), (y,), (w,))[1], static_argnums=0)
    h1 = hvp(springs.energy, x, v)
    h2 = hvp(springs.energy_reference, x, v)
    np.testing.assert_allclose(np.asarray(h1), np.asarray(h2), rtol=1e-11, atol=1e-13 * float(jnp.abs(h2).max()))
    k1 = jax.jit(jax.grad(springs.energy, argnums=2))(x, b, p)["k"]
    k2 = jax.jit(jax.grad(springs.energy_reference, argnums=2))(x, b, p)["k"]
    np.testing.assert_allclose(np.asarray(k1), np.asarray(k2), rtol=1e-12)
