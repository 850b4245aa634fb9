"""External loads as energy terms (gravity, constant nodal forces) and their composition with
the spring energy; static equilibrium of a mass hanging from a spring."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tissuejax import mesh as tmesh  # noqa: E402
from tissuejax.models import external, springs  # noqa: E402


def test_default_gravity():
    assert tuple(external.GRAVITY) == (0.0, 0.0, -9.81)


def test_gravity_force_is_m_g():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((5, 3)))
    m = jnp.asarray(0.001 * (1 + rng.random(5)))
    F = -jax.grad(external.gravity_energy)(x, m)
    np.testing.assert_allclose(F, np.asarray(m)[:, None] * np.array([0.0, 0.0, -9.81])[None, :], rtol=1e-14)
    # any field direction; energy −Σ m g·x (higher is more energy for g along −z)
    g = jnp.array([1.0, -2.0, 0.5])
    F = -jax.grad(external.gravity_energy)(x, m, g)
    np.testing.assert_allclose(F, np.outer(np.asarray(m), np.asarray(g)), rtol=1e-14)
    e0 = float(external.gravity_energy(x, m))
    e1 = float(external.gravity_energy(x.at[:, 2].add(0.1), m))
    assert e1 - e0 == pytest.approx(float(jnp.sum(m)) * 9.81 * 0.1, rel=1e-12)


def test_nodal_force_energy_gradient_and_zero_at_rest():
    rng = np.random.default_rng(1)
    X = jnp.asarray(rng.standard_normal((4, 3)))
    f = jnp.asarray(rng.standard_normal((4, 3)))
    x = X + 0.1 * jnp.asarray(rng.standard_normal((4, 3)))
    np.testing.assert_allclose(jax.grad(external.nodal_force_energy)(x, f), -np.asarray(f), rtol=1e-14)
    np.testing.assert_allclose(jax.grad(external.nodal_force_energy)(x, f, X), -np.asarray(f), rtol=1e-14)
    assert float(external.nodal_force_energy(X, f, X)) == 0.0
    # work of the force: E(x) − E(X) = −f·(x − X)
    dE = float(external.nodal_force_energy(x, f, X))
    assert dE == pytest.approx(-float(jnp.sum(f * (x - X))), rel=1e-13)
    assert float(external.nodal_force_energy(x, f)) - float(external.nodal_force_energy(X, f)) == pytest.approx(dE, rel=1e-12)


def test_nodal_force_shape_errors():
    x = jnp.zeros((4, 3))
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        external.nodal_force_energy(x, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="newtons"):
        external.nodal_force_energy(x, jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        external.nodal_force_energy(x, jnp.zeros(3))  # one force for all nodes is not broadcast


def test_total_energy_sums_terms():
    m = tmesh.box(2, 2, 2, size=(0.02, 0.02, 0.02))
    rng = np.random.default_rng(2)
    x = jnp.asarray(m.nodes + 1e-3 * rng.standard_normal(m.nodes.shape))
    body = springs.edge_body(m, law="hyperbolic")
    params = springs.make_params(body, 100.0, dmax=0.008)
    mass = jnp.full((m.n_nodes,), 1e-3)
    f = jnp.asarray(rng.standard_normal(m.nodes.shape))
    X = jnp.asarray(m.nodes)
    E = external.total_energy(
        [
            (springs.energy, body, params),
            (lambda q, b, p: external.gravity_energy(q, b), mass, None),
            (lambda q, b, p: external.nodal_force_energy(q, b, p), f, X),
        ]
    )
    g_springs = jax.jit(jax.grad(springs.energy))(x, body, params)
    e_parts = [
        float(jax.jit(springs.energy)(x, body, params)),
        float(external.gravity_energy(x, mass)),
        float(external.nodal_force_energy(x, f, X)),
    ]
    assert float(jax.jit(E)(x)) == pytest.approx(sum(e_parts), rel=1e-13)
    g_sum = g_springs + jax.grad(external.gravity_energy)(x, mass) + jax.grad(external.nodal_force_energy)(x, f, X)
    np.testing.assert_allclose(jax.jit(jax.grad(E))(x), g_sum, rtol=1e-12, atol=1e-14)
    # gravity only contributes −m g, independent of the configuration
    E2 = external.total_energy([(springs.energy, body, params), (lambda q, b, p: external.gravity_energy(q, b), mass, None)])
    diff = jax.jit(jax.grad(E2))(x) - g_springs
    np.testing.assert_allclose(diff, -np.outer(np.asarray(mass), [0.0, 0.0, -9.81]), rtol=1e-12, atol=1e-15)


def _newton(E, x0, iters=30, tol=1e-13):
    g = jax.jit(jax.grad(E))
    H = jax.jit(jax.hessian(E))
    x = x0
    n = x0.size
    for _ in range(iters):
        gx = g(x)
        dx = jnp.linalg.solve(H(x).reshape(n, n), -gx.ravel()).reshape(x.shape)
        x = x + dx
        if float(jnp.max(jnp.abs(dx))) < tol:
            break
    return x, g(x)


@pytest.mark.parametrize("law", ["linear", "relative"])
def test_hanging_mass_static_equilibrium(law):
    l0, k, m = 0.05, 20.0, 0.3  # k [N/m] (linear) or [N] (relative)
    anchor = np.array([[0.01, -0.02, 0.5]])
    X = anchor + np.array([[0.0, 0.0, -l0]])
    body = springs.make_body(X, [[0, 1]], anchors=anchor, law=law)
    params = springs.make_params(body, k)
    mass = jnp.array([m])

    def E(x):
        return springs.energy(x, body, params) + external.gravity_energy(x, mass)

    # start stretched and slightly off-axis (the transverse stiffness is zero at rest)
    x0 = jnp.asarray(X + np.array([[1e-3, -5e-4, -1e-3]]))
    x, gx = _newton(E, x0)
    assert float(jnp.max(jnp.abs(gx))) < 1e-10
    k_s = k if law == "linear" else k / l0
    stretch = m * 9.81 / k_s
    np.testing.assert_allclose(np.asarray(x)[0, :2], anchor[0, :2], atol=1e-12)  # hangs plumb
    assert float(anchor[0, 2] - x[0, 2]) - l0 == pytest.approx(stretch, rel=1e-10)
    # the spring tension balances the weight
    assert float(springs.tensions(x, body, params)[0]) == pytest.approx(m * 9.81, rel=1e-10)


def test_hanging_mass_equilibrium_scipy():
    scipy_opt = pytest.importorskip("scipy.optimize")
    l0, k, m = 0.1, 50.0, 0.2
    anchor = np.array([[0.0, 0.0, 0.0]])
    body = springs.make_body(anchor + [[0.0, 0.0, -l0]], [[0, 1]], anchors=anchor, law="linear")
    params = springs.make_params(body, k)
    mass = jnp.array([m])
    E = jax.jit(lambda q: springs.energy(q.reshape(1, 3), body, params) + external.gravity_energy(q.reshape(1, 3), mass))
    G = jax.jit(jax.grad(E))
    res = scipy_opt.minimize(
        lambda q: float(E(jnp.asarray(q))),
        np.array([0.0, 0.0, -l0]),
        jac=lambda q: np.asarray(G(jnp.asarray(q))),
        method="BFGS",
        options={"gtol": 1e-12},
    )
    assert -res.x[2] - l0 == pytest.approx(m * 9.81 / k, rel=1e-6)
