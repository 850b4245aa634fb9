"""Contact between bodies as energy terms (issue 24): the IPC barrier and the seed's penalty
between two surfaces, minimised by the existing Newton solver.

References nobody here wrote: the barrier's closed form (Li et al. 2020), central finite
differences, the uniaxial-stress patch test (σ_zz = −p exactly for a linear law under a
uniform pressure on frictionless supports), global equilibrium (the contact force equals the
applied load), an independent segment–triangle intersection test, and the same stack solved
with the rigid analytic plane of :mod:`tissuejax.tools`.
"""

from __future__ import annotations

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax import mesh as tm
from tissuejax import scene
from tissuejax.collision import contact
from tissuejax.errors import SceneError
from tissuejax.models import fem

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"


# -- the barrier and the pair energies -------------------------------------------------------
def test_barrier_closed_form_and_smoothness():
    """b(s) = −(s − 1)² ln s: its values, C² contact with 0 at s = 1, +∞ at s ≤ 0."""
    s = jnp.asarray([0.1, 0.5, 0.9, 1.0, 1.5])
    ref = np.array([-(0.9**2) * np.log(0.1), -(0.25) * np.log(0.5), -(0.01) * np.log(0.9), 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(contact.barrier(s)), ref, rtol=1e-14, atol=0)
    b1 = jax.grad(contact.barrier)
    b2 = jax.grad(b1)
    for f in (b1, b2):
        assert abs(float(f(jnp.asarray(1.0 - 1e-9)))) < 1e-6 and float(f(jnp.asarray(1.0 + 1e-9))) == 0.0
    assert np.isinf(float(contact.barrier(jnp.asarray(0.0)))) and np.isinf(float(contact.barrier(jnp.asarray(-1.0))))


def _two_boxes(gap: float, shift=(0.0031, 0.0017)):
    """Two 1 cm boxes (2 × 2 × 1 cells), the second ``gap`` [m] above the first, shifted
    sideways so no feature is aligned with one below it."""
    A = tm.box(2, 2, 1, size=(0.01, 0.01, 0.005))
    B = tm.box(2, 2, 1, size=(0.01, 0.01, 0.005), origin=(shift[0], shift[1], 0.005 + gap))
    X = np.concatenate([A.nodes, B.nodes])
    sA = contact.surface_of("A", A.surface, X)
    sB = contact.surface_of("B", B.surface + A.n_nodes, X)
    return A, B, X, sA, sB


_value_and_grad = jax.jit(jax.value_and_grad(contact.energy))
_blocks = jax.jit(contact.hessian_blocks)


@pytest.mark.parametrize(
    "method, gap, params",
    [
        ("barrier", 2e-4, {"kappa": 1e4, "dhat": 5e-4}),
        pytest.param("penalty", -3e-4, {"stiffness": 1e8, "depth": 2e-3}, marks=pytest.mark.slow),  # 8 s; the penalty also runs in tests/test_mesh_tool.py
    ],
)
def test_energy_gradient_matches_central_differences_and_gauss_newton_blocks_are_psd(method, gap, params):
    """Barrier and penalty: ∂E/∂x against central differences on a perturbed configuration
    with several active pairs; the Gauss–Newton pair blocks are symmetric PSD; (barrier) a
    cache of the pairs over a segment gives the same energy as a fresh query at every point."""
    rng = np.random.default_rng(0)
    params = {k: jnp.asarray(v) for k, v in params.items()}
    A, B, X, sA, sB = _two_boxes(gap)
    body = contact.make_contact([sA, sB], X, method=method)
    x = jnp.asarray(X + 2e-5 * rng.standard_normal(X.shape))
    e0, g = _value_and_grad(x, body, params)
    assert float(e0) > 0, method
    g = np.asarray(g)
    v = rng.standard_normal(X.shape)
    h = 1e-7
    fd = (float(_value_and_grad(x + h * v, body, params)[0]) - float(_value_and_grad(x - h * v, body, params)[0])) / (2 * h)
    assert abs(fd - np.sum(g * v)) <= 1e-5 * np.abs(g).sum() * np.abs(v).max(), method
    H, conn = _blocks(x, body, params)
    H = np.asarray(H)
    active = np.abs(H).reshape(H.shape[0], -1).max(axis=1) > 0
    assert active.any(), method
    np.testing.assert_allclose(H, np.swapaxes(H, 1, 2), atol=1e-9 * np.abs(H).max())
    assert np.linalg.eigvalsh(H[active]).min() >= -1e-9 * np.abs(H).max()
    if method == "barrier":  # a cache over x → x + dx serves every point of the segment
        dx = jnp.asarray(1e-4 * rng.standard_normal(X.shape))
        cached = contact.with_cache(body, jax.jit(contact.prepare)(x, x + dx, body, params))
        for a in (0.0, 0.5, 1.0):
            np.testing.assert_allclose(float(_value_and_grad(x + a * dx, cached, params)[0]), float(_value_and_grad(x + a * dx, body, params)[0]), rtol=1e-12)


def test_an_overflowing_buffer_gives_nan_energy_and_gradient_never_a_silent_sum():
    A, B, X, sA, sB = _two_boxes(1e-4)
    body = contact.make_contact([sA, sB], X, method="barrier", capacity=2)  # far too small
    params = {"kappa": jnp.asarray(1e4), "dhat": jnp.asarray(5e-4)}
    e, g = _value_and_grad(jnp.asarray(X), body, params)
    assert np.isnan(float(e)) and np.all(np.isnan(np.asarray(g)))
    # an unknown method and a penalty self-contact are refused with the fix named
    with pytest.raises(contact.CollisionError, match="barrier"):
        contact.make_contact([sA], X, method="penalty")
    with pytest.raises(contact.CollisionError, match="method"):
        contact.make_contact([sA, sB], X, method="springy")


@pytest.mark.slow  # 4 more compilations; runs grow buffers through scene.build.grow_contacts
def test_fill_reports_the_true_count_and_grow_makes_room():
    A, B, X, sA, sB = _two_boxes(1e-4)
    body = contact.make_contact([sA, sB], X, method="barrier", capacity=2)
    params = {"kappa": jnp.asarray(1e4), "dhat": jnp.asarray(5e-4)}
    counts, caps = contact.fill(jnp.asarray(X), body, params)
    assert np.any(np.asarray(counts) > np.asarray(caps))
    with pytest.warns(UserWarning, match="grown"):
        grown = contact.grow(body, np.asarray(counts))
    assert all(f.capacity >= 2 * int(n) for f, n in zip(grown.families, np.asarray(counts)))
    assert np.isfinite(float(contact.energy(jnp.asarray(X), grown, params)))


def test_intersections_are_found_and_the_barrier_step_bound_prevents_them():
    """Moving the upper box 1 mm down through the lower one crosses; the barrier's step bound
    cuts the step before any crossing (checked by the independent edge–triangle test)."""
    A, B, X, sA, sB = _two_boxes(2e-4)
    body = contact.make_contact([sA, sB], X, method="barrier")
    params = {"kappa": jnp.asarray(1e4), "dhat": jnp.asarray(5e-4)}
    dx = np.zeros_like(X)
    dx[A.n_nodes :, 2] = -1e-3
    assert len(contact.intersections(X + dx, [sA, sB])) > 0
    assert len(contact.intersections(X, [sA, sB])) == 0
    alpha = float(jax.jit(contact.max_step)(jnp.asarray(X), jnp.asarray(dx), body, params))
    assert 0.0 < alpha < 0.2  # the gap is 0.2 of the step
    assert len(contact.intersections(X + alpha * dx, [sA, sB])) == 0
    d_after = float(jax.jit(contact.min_distance)(jnp.asarray(X + alpha * dx), body, params))
    assert d_after > 0.1 * 2e-4  # additive CCD keeps ≥ (1 − 0.8) of the gap


# -- scenes ------------------------------------------------------------------------------------
PATCH = """
[scene]
name = "patch"
[[body]]
name = "base"
law = "linear"
mesh = { generator = "box", nx = 3, ny = 3, nz = 2, size = [0.02, 0.02, 0.01] }
material = { E = 10e3, nu = 0.3, rho = 1000.0 }
[[body]]
name = "top"
law = "linear"
mesh = { generator = "box", nx = 2, ny = 2, nz = 2, size = [0.02, 0.02, 0.01], origin = [0.0, 0.0, 0.01005] }
material = { E = 10e3, nu = 0.3, rho = 1000.0 }
[[constraint]]
type = "fixed"
nodes = { max = [inf, inf, 1e-9] }
components = "z"
[[constraint]]
type = "fixed"
nodes = { max = [1e-9, inf, inf] }
components = "x"
[[constraint]]
type = "fixed"
nodes = { max = [inf, 1e-9, inf] }
components = "y"
[[load]]
type = "pressure"
name = "p"
body = "top"
nodes = { min = [-inf, -inf, 0.02] }
pressure = 100.0
[[contact]]
name = "c"
bodies = ["base", "top"]
dhat = 1e-4
[solver]
type = "static"
linear = "cg"
precond = "block_jacobi"
rtol = 1e-9
max_iter = 60
load_steps = 1
[output]
xdmf = false
plot = false
"""


def _zz_stress(built, i: int, x: np.ndarray) -> np.ndarray:
    b, name = built.bodies[i], built.scene.bodies[i].name
    F = fem.deformation_gradient(jnp.asarray(x[b.nodes]), built.system.bodies[i])
    return np.asarray(fem.first_piola("linear", F, built.params[name].mu, built.params[name].lam))[:, 2, 2]


@pytest.mark.slow  # 54 s (the first contact solve compiles ~20 s); a contact solve in a scene stays in the default run through tests/test_mesh_tool.py::test_torque_of_an_off_centre_press_is_r_cross_f
def test_block_on_block_patch_test_transmits_a_uniform_pressure():
    """A block on a block (non-matching meshes, 2 × 2 on 3 × 3 cells), frictionless rollers
    below and on the symmetry planes, 100 Pa on the top face, barrier contact: both blocks are
    in uniaxial stress σ_zz = −100 Pa (mean exact by equilibrium; the element scatter is the
    non-matching interface's, measured 1.0 % and 0.4 %), the contact force equals p·A and nothing
    interpenetrates."""
    sc = scene.parse_scene(tomllib.loads(PATCH))
    built = scene.build(sc)
    x, info = built.solve(built.params, built.state0, 1.0, 1.0)
    assert bool(info.converged), info
    x = np.asarray(x)
    bc = built.contacts[0]
    term = built.system.bodies[built.system.names.index("c")]
    assert len(contact.intersections(x, bc.surfaces)) == 0
    F = np.asarray(contact.contact_force(jnp.asarray(x), term, built.params["c"], bc.nodes))
    np.testing.assert_allclose(F[2], 100.0 * 0.02 * 0.02, rtol=1e-6)
    assert np.hypot(F[0], F[1]) < 0.02 * F[2]  # frictionless: no net shear (edge pairs: 0.8 %)
    for i, scatter in ((0, 0.02), (1, 0.01)):
        szz = _zz_stress(built, i, x)
        assert abs(szz.mean() + 100.0) < 1e-6 * 100.0
        assert szz.std() < scatter * 100.0 and np.abs(szz + 100.0).max() < 2.5 * scatter * 100.0


@pytest.mark.slow  # the implicit-function-theorem compile of a contact solve: ~1 min on 2 cores
def test_block_on_block_settlement_derivative_matches_central_differences():
    """d(settlement of the top face)/d(stiffness scale of the base) through the contact
    equilibrium by the implicit-function theorem (the contact's exact Hessian–vector product)
    against central differences."""
    built = scene.build(scene.parse_scene(tomllib.loads(PATCH)))
    top = np.asarray(built.bodies[1].nodes)[np.asarray(built.mesh.nodes)[built.bodies[1].nodes, 2] > 0.02 - 1e-9]

    def settlement(c):
        p = dict(built.params)
        p["base"] = p["base"]._replace(mu=c * p["base"].mu, lam=c * p["base"].lam)
        xs, _ = built.solve(p, built.state0, 1.0, 1.0)
        return jnp.mean(xs[top, 2])

    g = float(jax.grad(settlement)(1.0))
    h = 1e-3
    fd = (float(settlement(1.0 + h)) - float(settlement(1.0 - h))) / (2 * h)
    assert g > 0  # a stiffer base settles less
    np.testing.assert_allclose(g, fd, rtol=2e-4)


def test_contact_tables_are_checked():
    base = tomllib.loads(PATCH)

    def parse(**change):
        raw = {k: (list(v) if isinstance(v, list) else v) for k, v in base.items()}
        raw["contact"] = [dict(base["contact"][0], **change)]
        return scene.parse_scene(raw)

    with pytest.raises(SceneError, match="unknown body 'topp'.*did you mean 'top'"):
        parse(bodies=["base", "topp"])
    with pytest.raises(SceneError, match="self = true"):
        parse(bodies=["base"])
    with pytest.raises(SceneError, match="not implemented"):
        parse(friction=0.3)
    with pytest.raises(SceneError, match="penalty setting"):
        parse(depth=0.01)
    with pytest.raises(SceneError, match="needs method"):
        parse(bodies=["base"], **{"self": True, "method": "penalty"}, dhat=None)
    # bodies that already intersect: the barrier refuses the start and says how to fix it
    raw = tomllib.loads(PATCH.replace("origin = [0.0, 0.0, 0.01005]", "origin = [0.0, 0.0, 0.009]").replace("0.02] }\npressure", "0.019] }\npressure"))
    with pytest.raises(SceneError, match="intersect at the start.*penalty"):
        scene.build(scene.parse_scene(raw))
