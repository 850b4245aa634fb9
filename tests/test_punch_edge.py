"""Sharp-edged tools (issue 24, item 7): node-based penalty contact of a flat punch must carry
the force of the same mesh with the punch displacement prescribed on the nodes under it.

The case: a flat punch of radius a pressed δ = 1e-3 h into a linear-elastic layer of thickness
h = a (ν = 0.45, bonded to a rigid base, lateral extent 6 a, free outer surface), linear
contact kinematics (``tool_term(..., reference=X)``), the graded quarter cylinder
(:func:`tissuejax.mesh.quarter_cylinder`, ``fine`` equal cells across a, growth 1.25 beyond,
``fine // 2`` cells over the top half of the layer; symmetry rollers on x = 0 and y = 0).
The reference is the same mesh with u_z = −δ prescribed on the top nodes r ≤ a (lateral motion
free: frictionless), its force −Σ ∂E/∂x_z over those nodes.

With the exact cylinder SDF as the contact gap the nodes near the rim measured the way out
through the side wall and the rim nodes (r = a) had g = 0 at any depth, so the edge, where a
flat punch carries its singular pressure, carried nothing.  Measured contact / prescribed force
(float64, penalty k = E*/(1e-4 a) [Pa/m] on nodal areas, ε = 1e-3 δ):

    fine (cells across a)      4        8        16
    exact SDF (before)       0.585    0.767    0.876     (→ 1 only like the rim ring's share)
    axial gap (now)          0.9993   0.9993   0.9993    (the penalty compliance)

The prescribed force itself still converges with the mesh (0.01052, 0.00902, 0.00836 N here);
the two discretisations now agree at every resolution, which is what node-based contact can
promise.  The remaining 7e-4 is the penalty: penetration p/k ≈ (F/πa²)/k ≈ 7e-4 δ on average.
"""

from __future__ import annotations

import dataclasses
import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import tissuejax as tj  # noqa: E402
from tissuejax import terms, tools  # noqa: E402
from tissuejax.models import fem  # noqa: E402
from tissuejax.solvers import static  # noqa: E402
from tissuejax.solvers import system as S  # noqa: E402
from tissuejax.solvers.newton import NewtonOptions  # noqa: E402

A = 1.0e-2  # punch radius [m]
H = A  # layer thickness [m]
E, NU = 10e3, 0.45
D = 1e-3 * H  # indentation depth [m]
ESTAR = E / (1 - NU**2)
AXIS = jnp.array([0.0, 0.0, -1.0])
OPTS = NewtonOptions(linear="direct", rtol=1e-10, max_iter=30)
# one compiled solve per (mesh, tool class): the prescribed case shares the contact case's
_solve = jax.jit(lambda system, params, x0, xf: static.equilibrium(system, params, x0, xf, options=OPTS))


@dataclasses.dataclass(frozen=True, eq=False)
class _ExactSDFPunch(tools.FlatPunch):
    """The punch as it was before: its exact SDF is the contact gap (for the measurement)."""

    def _gap(self, x):
        return self._sdf(x)


def _new(cls, children):
    obj = object.__new__(cls)
    for f, c in zip(dataclasses.fields(cls), children):
        object.__setattr__(obj, f.name, c)
    return obj


jax.tree_util.register_pytree_node(_ExactSDFPunch, lambda t: (tuple(getattr(t, f.name) for f in dataclasses.fields(t)), None), lambda _, c: _new(_ExactSDFPunch, c))


@functools.lru_cache(maxsize=None)
def _layer(fine: int):
    lr = tj.mesh.graded_levels(fine, A, 1.25, 6.0 * A)
    lz = tj.mesh.graded_levels(max(fine // 2, 2), 0.5 * H, 1.25, H)
    mesh = tj.mesh.quarter_cylinder(lr, lz * (H / lz[-1]), 4)
    X = mesh.nodes
    body = fem.make_body(mesh, "linear")
    prm = fem.make_params(mesh, E=E, nu=NU, rho=1000.0)
    mass = np.asarray(fem.lumped_mass(body, prm.rho))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["x0"], 0] = True
    fixed[mesh.node_sets["y0"], 1] = True
    fixed[mesh.node_sets["bottom"]] = True
    top = mesh.surface[np.all(np.abs(X[mesh.surface, 2]) < 1e-12, axis=1)]  # the z = 0 faces only
    ar = 0.5 * np.linalg.norm(np.cross(X[top[:, 1]] - X[top[:, 0]], X[top[:, 2]] - X[top[:, 0]]), axis=1)
    w = np.zeros(mesh.n_nodes)
    for k in range(3):
        np.add.at(w, top[:, k], ar / 3.0)
    cand = np.unique(top)
    under = cand[np.hypot(X[cand, 0], X[cand, 1]) <= A * (1 + 1e-9)]  # the rim nodes included
    tt = terms.tool_term("punch", cand, mesh.n_nodes, w[cand], reference=X)
    system = S.make_system([terms.fem_term("layer", body), tt], mass, fixed)
    return mesh, system, prm, tt, cand, w[cand], under


def _params(tool, k):
    return {"tool": tool, "stiffness": jnp.asarray(k), "eps": jnp.asarray(1e-3 * D), "axis": AXIS}


@jax.jit
def _layer_force_z(system, params, x, under):
    return -4.0 * jnp.sum(S.term_gradient(system, params, x, "layer")[under, 2])


@jax.jit
def _tool_force_z(body, tp, x, cand, w, under):
    xc = terms.contact_positions(x, body, tp)
    F = 4.0 * tools.reaction_force(xc, tp["tool"], tp, nodes=cand, weights=w)[2]
    t = tp["tool"]
    axial = tools.FlatPunch(t.center, t.axis, t.radius, t.height)  # the axial gap, whatever the class
    return F, -jnp.min(axial.contact_gap(xc[under]))


def _prescribed_force(fine: int) -> float:
    """u_z = −δ on the top nodes r ≤ a (the same system, its contact term with k = 0, so the
    solve compiles once for both cases)."""
    mesh, system, prm, tt, cand, w, under = _layer(fine)
    fx = np.array(system.fixed)
    fx[under, 2] = True
    system = dataclasses.replace(system, fixed=jnp.asarray(fx))
    params = {"layer": prm, "punch": _params(tools.FlatPunch([0.0, 0.0, -D], AXIS, A, H), 0.0)}
    xf = np.array(mesh.nodes)
    xf[under, 2] -= D
    x, info = _solve(system, params, jnp.asarray(xf), jnp.asarray(xf))
    assert bool(info.converged)
    return float(_layer_force_z(system, params, x, jnp.asarray(under)))


def _contact_force(fine: int, cls=tools.FlatPunch) -> tuple[float, float]:
    """(indentation force [N], largest penetration / δ) of the penalty punch."""
    mesh, system, prm, tt, cand, w, under = _layer(fine)
    punch = cls(jnp.array([0.0, 0.0, -D]), AXIS, jnp.asarray(A), jnp.asarray(H))
    tp = _params(punch, ESTAR / (1e-4 * A))
    X = jnp.asarray(mesh.nodes)
    x, info = _solve(system, {"layer": prm, "punch": tp}, X, X)
    assert bool(info.converged)
    F, pen = _tool_force_z(tt.body, tp, x, jnp.asarray(cand), jnp.asarray(w), jnp.asarray(under))
    return float(F), float(pen) / D


def test_punch_contact_gap_is_axial_under_the_face_and_the_sdf_elsewhere():
    """Points at depth δ under the face: on the rim (ρ = R) and δ/2 inside it the exact SDF is
    0 and −δ/2 (the side wall), the contact gap −δ (along the axis, gradient ±a); beside the
    punch and ahead of its face the two agree.  The same for a box pressed along one axis."""
    ax = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    e1 = np.cross(ax, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    c, R, Hp, d = np.array([0.001, 0.0, -0.002]), 0.004, 0.003, 2e-4
    f = tools.FlatPunch(c, ax, R, Hp)
    pts = c + np.array([R * e1 - d * ax, (R - d / 2) * e1 - d * ax, 0.3 * R * e1 - d * ax, (R + d) * e1 - d * ax, (R - d) * e1 + d * ax, (R + d) * e1 + d * ax])
    np.testing.assert_allclose(f.signed_distance(pts), [0.0, -d / 2, -d, d, d, np.sqrt(2) * d], atol=1e-15)
    np.testing.assert_allclose(f.contact_gap(pts), [-d, -d, -d, d, d, np.sqrt(2) * d], atol=1e-15)
    n = jax.vmap(jax.grad(f.contact_gap))(jnp.asarray(pts[:3]))
    np.testing.assert_allclose(n, np.broadcast_to(ax, (3, 3)), atol=1e-14)  # out of the face, along a
    # behind the mid-plane the nearer face is the back face, as for the exact SDF
    back = c + 0.2 * R * e1 - (Hp - d) * ax
    assert float(f.contact_gap(back)) == pytest.approx(float(f.signed_distance(back)), abs=1e-15)
    assert float(f.contact_gap(back)) == pytest.approx(-d, abs=1e-15)

    rot = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))[0]
    h = np.array([0.004, 0.003, 0.0025])
    box = tools.BoxPunch(c, rot, h, axis=-2.0 * rot[2])  # pressing face: local z = −h_z
    loc = np.array([[h[0], 0.0, -h[2] + d], [h[0] - d / 2, h[1] - d / 3, -h[2] + d], [h[0] + d, 0.0, -h[2] + d], [0.0, 0.0, -h[2] - d]])
    pb = c + loc @ rot
    np.testing.assert_allclose(box.signed_distance(pb), [0.0, -d / 3, d, d], atol=1e-15)
    np.testing.assert_allclose(box.contact_gap(pb), [-d, -d, d, d], atol=1e-15)
    np.testing.assert_allclose(box.axis, -rot[2], atol=1e-15)
    plain = tools.BoxPunch(c, rot, h)  # no pressing axis: the exact SDF, as before
    np.testing.assert_array_equal(plain.contact_gap(pb), plain.signed_distance(pb))
    with pytest.raises(tools.ToolError, match="not along a box axis"):
        tools.BoxPunch(c, rot, h, axis=rot[0] + rot[1])


def test_punch_rim_nodes_hessian_hook_and_pose_derivatives():
    """On the quarter-cylinder top nodes (rim nodes on r = a): the linear-kinematics Hessian hook
    equals autodiff's Hessian, and jit / vmap / grad through the punch pose and size work."""
    mesh, _, _, _, cand, w, _ = _layer(4)
    X = mesh.nodes[cand]  # the top nodes alone: the energy's only nodes
    nc = cand.size
    tt = terms.tool_term("punch", np.arange(nc), nc, w, reference=X)
    x = X + 1e-3 * D * np.random.default_rng(0).standard_normal(X.shape)  # lateral motion too
    x[:, 2] -= 0.5 * D * np.exp(-(X[:, 0] ** 2 + X[:, 1] ** 2) / A**2)
    x = jnp.asarray(x)
    tp = _params(tools.FlatPunch([0.0, 0.0, -D], AXIS, A, H), ESTAR / (1e-4 * A))
    en = lambda y, p: tt.energy(y, tt.body, p)  # noqa: E731
    Hfull = np.asarray(jax.jit(jax.hessian(en))(x, tp)).reshape(X.size, X.size)
    blocks = np.asarray(jax.jit(lambda y, p: tt.hessian(y, tt.body, p, False))(x, tp))
    ref = np.stack([Hfull[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(nc)])
    np.testing.assert_allclose(blocks, ref, atol=1e-12 * np.abs(Hfull).max())
    rim = np.isclose(np.hypot(X[:, 0], X[:, 1]), A)
    assert rim.sum() == 5 and np.all(blocks[rim, 2, 2] > 0)  # the rim nodes are in contact
    # the reaction is −∂E/∂(tool translation); its depth derivative by grad, batched by vmap

    def force(depth):
        p = dict(tp, tool=tools.FlatPunch(depth * AXIS, AXIS, jnp.asarray(A), jnp.asarray(H)))
        return -jax.grad(lambda dl: en(x, dict(p, tool=p["tool"].translate(dl))))(jnp.zeros(3))[2]

    h = 1e-9

    @jax.jit
    def report(depths):
        F, dF = jax.vmap(jax.value_and_grad(force))(depths)
        return F, dF, (jax.vmap(force)(depths + h) - jax.vmap(force)(depths - h)) / (2 * h)

    F, dF, fd = report(jnp.array([D, 1.2 * D]))
    np.testing.assert_allclose(np.asarray(dF), np.asarray(fd), rtol=1e-6)
    assert float(F[1]) > float(F[0]) > 0


def test_punch_contact_matches_the_prescribed_punch_displacement():
    """fine = 4 cells across a (305 nodes): the exact-SDF contact carried 0.585 of the prescribed
    force (table in the module docstring), the axial gap 0.9993.  Bound 1 % (the penalty
    compliance is 7e-4 and force-reducing; the old code misses by 41 % here, 12 % at fine = 16)."""
    Fp = _prescribed_force(4)
    Fc, pen = _contact_force(4)
    ratio = Fc / Fp
    print(f"fine = 4: prescribed {Fp:.6g} N, contact {Fc:.6g} N, ratio {ratio:.4f}, max penetration {pen:.2e} δ")
    assert 0.99 <= ratio <= 1.0, ratio
    assert pen < 1e-2


@pytest.mark.slow  # ~2 min on the shared 2-core machine: three meshes, three solves each
def test_punch_edge_refinement_study():
    """Contact / prescribed force at fine = 4, 8, 16: the axial gap agrees to the penalty
    compliance at every resolution; the exact SDF (the old contact gap) falls short by the rim
    ring's share, which shrinks under refinement (0.585, 0.767, 0.876 measured)."""
    old, new = [], []
    for fine in (4, 8, 16):
        Fp = _prescribed_force(fine)
        Fc, _ = _contact_force(fine)
        Fo, _ = _contact_force(fine, _ExactSDFPunch)
        old.append(Fo / Fp)
        new.append(Fc / Fp)
        print(f"fine = {fine:2d} ({_layer(fine)[0].n_nodes} nodes): prescribed {Fp:.6g} N; contact/prescribed: exact SDF {Fo / Fp:.4f}, axial gap {Fc / Fp:.4f}")
    assert all(0.998 <= r <= 1.0 for r in new), new
    assert old[0] < old[1] < old[2] < 0.9, old  # the reproduced deficit: 10–12 % at fine = 16
    assert abs(old[2] - 0.876) < 0.01, old
