"""Analytic rigid tools (tissuejax.tools): exact SDFs against closed forms and brute-force
sampling, the C² penalty law, energy/force/reaction consistency, Hessian blocks, lumped surface
areas, trajectories, autodiff/vmap through the tool pose, and the construction errors.

Compilation dominates the run time on CPU, so the contact quantities of each tool are computed
in one jitted report (``_report``) that several tests read."""

import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tissuejax import mesh as tmesh  # noqa: E402
from tissuejax import tools as T  # noqa: E402

RNG = np.random.default_rng(42)
PARAMS = {"stiffness": 2.0e3, "eps": 2.0e-4}
TOOL_NAMES = ["plane", "sphere", "capsule", "punch", "box", "pressed_box"]


def _rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@functools.lru_cache(maxsize=None)
def _tools():
    return {
        "plane": T.Plane([0.0, 0.0, 0.001], [0.1, -0.2, 1.0]),
        "sphere": T.Sphere([0.001, -0.002, 0.004], 0.005),
        "capsule": T.Capsule([-0.004, 0.0, 0.003], [0.005, 0.002, 0.004], 0.003),
        "punch": T.FlatPunch([0.0005, 0.0, 0.0], [0.2, 0.1, -1.0], 0.004, 0.006),
        "box": T.BoxPunch([0.0, 0.001, 0.003], _rotation(3), [0.004, 0.003, 0.0025]),
        # pressing along its third axis: the contact gap is axial over that face (not the SDF)
        "pressed_box": T.BoxPunch([0.0, 0.001, 0.003], _rotation(3), [0.004, 0.003, 0.0025], axis=-_rotation(3)[2]),
    }


def _min_dist(points, samples, chunk=64):
    out = []
    for k in range(0, points.shape[0], chunk):
        d = np.linalg.norm(points[k : k + chunk, None, :] - samples[None, :, :], axis=-1)
        out.append(d.min(axis=1))
    return np.concatenate(out)


# ----------------------------------------------------------------------------------------
# signed distances against closed forms and brute force
def test_sphere_and_plane_closed_forms():
    x = RNG.standard_normal((200, 3)) * 0.01
    s = T.Sphere([0.001, 0.002, -0.003], 0.004)
    np.testing.assert_allclose(s.signed_distance(x), np.linalg.norm(x - [0.001, 0.002, -0.003], axis=1) - 0.004, atol=1e-15)
    p = T.Plane([0.0, 0.0, 0.002], [0.0, 3.0, 4.0])
    np.testing.assert_allclose(p.normal, [0.0, 0.6, 0.8], atol=1e-15)
    np.testing.assert_allclose(p.signed_distance(x), (x - [0, 0, 0.002]) @ np.array([0, 0.6, 0.8]), atol=1e-15)
    assert float(p.signed_distance(np.zeros(3))) < 0  # solid behind the plane


def test_capsule_vs_segment_sampling():
    a, b, r = np.array([-0.004, 0.001, 0.0]), np.array([0.006, -0.002, 0.003]), 0.002
    c = T.Capsule(a, b, r)
    x = RNG.standard_normal((300, 3)) * 0.006
    seg = a + np.linspace(0.0, 1.0, 5001)[:, None] * (b - a)
    ref = _min_dist(x, seg) - r
    g = np.asarray(c.signed_distance(x))
    step = np.linalg.norm(b - a) / 5000
    assert np.all(g <= ref + 1e-15) and np.all(ref - g <= step)
    assert np.any(g < 0) and np.any(g > 0)
    c0 = T.Capsule(a, a, r)  # a degenerate segment is a sphere
    np.testing.assert_allclose(c0.signed_distance(x), np.linalg.norm(x - a, axis=1) - r, atol=1e-15)
    np.testing.assert_allclose(c.position, 0.5 * (a + b))


def test_box_exact_vs_dense_sampling_bound():
    R, h, c = _rotation(7), np.array([0.004, 0.0025, 0.0015]), np.array([0.001, -0.001, 0.002])
    box = T.BoxPunch(c, R.T, h)  # rows of R.T (columns of R) are the box axes
    n = 70
    u = np.linspace(-1.0, 1.0, n)
    U, V = (a.ravel() for a in np.meshgrid(u, u, indexing="ij"))
    faces = []
    for ax in range(3):
        o1, o2 = [k for k in range(3) if k != ax]
        for sgn in (-1.0, 1.0):
            p = np.zeros((U.size, 3))
            p[:, ax], p[:, o1], p[:, o2] = sgn * h[ax], U * h[o1], V * h[o2]
            faces.append(p)
    samples = c + np.concatenate(faces) @ R.T  # local -> world
    cover = np.sqrt(2) / 2 * 2 * h.max() / (n - 1)  # every surface point is this close to a sample
    x = c + RNG.uniform(-1.0, 1.0, (200, 3)) * 0.006
    g = np.asarray(box.signed_distance(x))
    local = (x - c) @ R
    inside = np.all(np.abs(local) <= h, axis=1)
    dist = _min_dist(x, samples)
    assert inside.sum() > 5 and (~inside).sum() > 5
    np.testing.assert_array_equal(g < 0, inside)
    assert np.all(np.abs(g) <= dist + 1e-12) and np.all(dist - np.abs(g) <= cover + 1e-12)
    np.testing.assert_allclose(-g[inside], np.min(h - np.abs(local[inside]), axis=1), atol=1e-15)


def test_flat_punch_exact_vs_sampling_and_face_convention():
    ax = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    c, R, H = np.array([0.001, 0.0, -0.002]), 0.004, 0.003
    f = T.FlatPunch(c, 2.5 * ax, R, H)
    np.testing.assert_allclose(f.axis, ax, atol=1e-15)
    e1 = np.cross(ax, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ax, e1)
    n = 60
    th = np.linspace(0, 2 * np.pi, 4 * n, endpoint=False)
    ring = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    disk = (np.linspace(0, R, n)[:, None, None] * ring[None]).reshape(-1, 3)
    side = (R * ring[None] + np.linspace(-H, 0.0, n)[:, None, None] * ax).reshape(-1, 3)
    samples = c + np.concatenate([disk, disk - H * ax, side])
    cover = max(2 * np.pi * R / (4 * n), R / (n - 1), H / (n - 1))
    x = c - 0.5 * H * ax + RNG.uniform(-1, 1, (200, 3)) * 0.007
    g = np.asarray(f.signed_distance(x))
    rel = x - c
    z = rel @ ax
    rho = np.linalg.norm(rel - z[:, None] * ax, axis=1)
    inside = (z <= 0) & (z >= -H) & (rho <= R)
    assert inside.sum() > 5
    np.testing.assert_array_equal(g < 0, inside)
    dist = _min_dist(x, samples)
    assert np.all(np.abs(g) <= dist + 1e-12) and np.all(dist - np.abs(g) <= cover)
    # the pressing face is at `center` with outward normal `axis`; the back face H behind it
    assert float(f.signed_distance(c + 0.001 * ax)) == pytest.approx(0.001, abs=1e-15)
    assert float(f.signed_distance(c - (H + 0.002) * ax)) == pytest.approx(0.002, abs=1e-15)
    assert float(f.signed_distance(c + (R + 0.001) * e1)) == pytest.approx(0.001, abs=1e-15)


# ----------------------------------------------------------------------------------------
# penalty law
@jax.jit
def _penalty_report(g, k, eps):
    psi = lambda z: T.penalty_potential(z, k, eps)  # noqa: E731
    return dict(
        psi=psi(g),
        d1=jax.vmap(jax.grad(psi))(g),
        d2=jax.vmap(jax.grad(jax.grad(psi)))(g),
        p=T.penalty_pressure(g, k, eps),
        s=T.penalty_stiffness(g, k, eps),
    )


def test_penalty_law_formulas_and_c2_continuity():
    k, eps = 3.0e3, 1.0e-3
    h = 1e-9
    breaks = np.array([-h, h, -eps - h, -eps + h])
    g = np.concatenate([np.linspace(-5 * eps, 2 * eps, 701), breaks, [-2 * eps, -eps / 2]])
    r = {key: np.asarray(v) for key, v in _penalty_report(g, k, eps).items()}
    # autodiff of ψ equals the stated pressure p = −ψ' and stiffness ψ''
    np.testing.assert_allclose(-r["d1"], r["p"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r["d2"], r["s"], rtol=1e-12, atol=1e-12)
    expect = np.where(g >= 0, 0.0, np.where(g > -eps, k * g**2 / (2 * eps), k * (-g - eps / 2)))
    np.testing.assert_allclose(r["p"], expect, rtol=1e-13, atol=1e-13)
    assert np.all(r["psi"][g >= 0] == 0.0)
    # continuity of ψ, ψ', ψ'' across g = 0 and g = −ε
    b = slice(701, 705)
    for key, scale in (("psi", k * eps**2), ("d1", k * eps), ("d2", k)):
        v = r[key][b]
        assert abs(v[0] - v[1]) <= 1e-5 * scale and abs(v[2] - v[3]) <= 1e-5 * scale, key
    assert r["s"][-1] == pytest.approx(k / 2)  # ψ'' = k|g|/ε in the band
    assert r["psi"][-2] == pytest.approx(k * (2 * eps**2 - eps**2 + eps**2 / 6))  # linear branch


# ----------------------------------------------------------------------------------------
# energy, forces, reaction, Hessian blocks (one compiled report per tool)
def _medial_points(name, tool):
    """Points where the SDF gradient is not unique (centres, axes)."""
    pick = {
        "sphere": lambda: [tool.center],
        "capsule": lambda: [tool.a, tool.position, tool.b],
        "punch": lambda: [tool.center - 0.5 * tool.height * tool.axis],
        "box": lambda: [tool.center],
        "pressed_box": lambda: [tool.center],
        "plane": lambda: [tool.point],
    }
    return pick[name]()


@jax.jit
def _gap_and_normal(tool, x):
    return tool.signed_distance(x), tool.normals(x)


def _body_points(tool, n=40, seed=0):
    """Points around the tool surface at chosen gaps: outside, in the smooth band
    (−ε < g < 0) and deep inside (g ≤ −ε)."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((4 * n, 3)) * 0.006
    g, n_hat = (np.asarray(a) for a in _gap_and_normal(tool, x))
    target = PARAMS["eps"] * np.resize([-4.0, -0.6, 0.8, -1.7, -0.3, 2.0, -6.0, -0.85], 4 * n)
    target = target * rng.uniform(0.9, 1.1, 4 * n)
    y = x - (g - target)[:, None] * n_hat  # move along the normal to the wanted gap
    gy = np.asarray(_gap_and_normal(tool, y)[0])
    keep = np.nonzero(np.abs(gy - target) < 1e-9)[0][:n]
    assert keep.size == n
    return y[keep]


@jax.jit
def _everything(tool, x, nodes, w, V):
    E = lambda y: T.contact_energy(y, tool, PARAMS, nodes, w)  # noqa: E731
    h = 1e-8
    return dict(
        g=tool.signed_distance(x),
        n=tool.normals(x),
        # the gap the penalty uses (the SDF except under a punch face) and its gradient
        gc=tool.contact_gap(x),
        nc=jax.vmap(jax.grad(tool.contact_gap))(x),
        E=E(x),
        dE=jax.grad(E)(x),
        f=T.contact_forces(x, tool, PARAMS, nodes, w),
        R=T.reaction_force(x, tool, PARAMS, nodes, w),
        dE_dd=jax.grad(lambda d: T.contact_energy(x, tool.translate(d), PARAMS, nodes, w))(jnp.zeros(3)),
        fd=jax.vmap(lambda v: (E(x + h * v) - E(x - h * v)) / (2 * h))(V),
        # jax.hessian of the energy of each candidate node alone, and one Hessian-vector product
        Hn=jax.vmap(lambda p, wi: jax.hessian(lambda q: T.contact_energy(q[None], tool, PARAMS, weights=wi[None]))(p))(x[nodes], w[nodes]),
        HV=jax.jvp(jax.grad(E), (x,), (V[0],))[1],
        Hb=T.contact_hessian_blocks(x, tool, PARAMS, nodes, w, project=False),
        Hp=T.contact_hessian_blocks(x, tool, PARAMS, nodes, w),
    )


@functools.lru_cache(maxsize=None)
def _report(name):
    tool = _tools()[name]
    body = _body_points(tool)
    medial = np.asarray(_medial_points(name, tool), dtype=float).reshape(-1, 3)
    x = np.concatenate([body, medial])
    N, nb = x.shape[0], body.shape[0]
    nodes = np.concatenate([np.arange(0, nb, 2), np.arange(nb, N)])  # every other body node + medial
    w = np.random.default_rng(1).uniform(0.5, 2.0, N)  # per node of x, read at the candidates
    V = np.random.default_rng(2).standard_normal((3, N, 3))
    V[:, nb:] = 0.0  # no finite differences across the SDF kinks at medial points
    out = {key: np.asarray(v) for key, v in _everything(tool, x, nodes, w, V).items()}
    return dict(tool=tool, x=x, nb=nb, nodes=nodes, w=w, V=V, **out)


@pytest.mark.parametrize("name", TOOL_NAMES)
def test_sdf_is_eikonal_and_medial_derivatives_finite(name):
    r = _report(name)
    nb = r["nb"]
    np.testing.assert_allclose(np.linalg.norm(r["n"][:nb], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(r["nc"][:nb], axis=1), 1.0, atol=1e-12)
    for key in ("g", "n", "gc", "nc", "E", "dE", "f", "R", "Hn", "HV", "Hb", "Hp"):
        assert np.all(np.isfinite(r[key])), key
    if name in ("plane", "sphere", "capsule", "box"):  # smooth tools and the axis-less box: the SDF
        np.testing.assert_array_equal(r["gc"], r["g"])
        np.testing.assert_array_equal(r["nc"], r["n"])
    else:  # punches: deeper (axial) wherever the SDF measured the way out through a side wall
        assert np.all(r["gc"] <= r["g"]) and np.any(r["gc"] < r["g"] - 0.1 * PARAMS["eps"])


@pytest.mark.parametrize("name", TOOL_NAMES)
def test_energy_gradient_vs_central_differences(name):
    r = _report(name)
    g = r["gc"][r["nodes"]]
    eps = PARAMS["eps"]
    assert np.any(g < -eps) and np.any((g < 0) & (g > -eps)) and np.any(g > 0)
    np.testing.assert_allclose(r["f"], -r["dE"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.einsum("kij,ij->k", r["V"], r["dE"]), r["fd"], rtol=1e-6, atol=1e-12)
    if name in ("sphere", "plane"):  # the eager (non-jit) API gives the same numbers
        np.testing.assert_allclose(T.contact_forces(r["x"], r["tool"], PARAMS, r["nodes"], r["w"]), r["f"], rtol=1e-13, atol=1e-16)
        assert float(T.contact_energy(r["x"], r["tool"], PARAMS, r["nodes"], r["w"])) == pytest.approx(float(r["E"]), rel=1e-13)


@pytest.mark.parametrize("name", TOOL_NAMES)
def test_reaction_force_identities_and_frictionless(name):
    r = _report(name)
    R, f, n, nodes = r["R"], r["f"], r["nc"], r["nodes"]
    np.testing.assert_allclose(R, r["dE"].sum(axis=0), rtol=1e-12, atol=1e-14)  # Σ ∂E/∂x_i
    np.testing.assert_allclose(R, -r["dE_dd"], rtol=1e-10, atol=1e-14)  # −∂E/∂(translation)
    np.testing.assert_allclose(R, -f.sum(axis=0), rtol=1e-12, atol=1e-14)  # Newton's third law
    assert np.linalg.norm(R) > 0
    other = np.setdiff1d(np.arange(r["x"].shape[0]), nodes)
    assert other.size > 0 and np.all(f[other] == 0.0)
    mag = np.linalg.norm(f, axis=1)
    assert np.all(np.linalg.norm(np.cross(f, n), axis=1) <= 1e-12 * np.maximum(mag, 1e-30))  # frictionless
    assert np.all(np.einsum("ij,ij->i", f, n) >= 0)  # pushes out of the tool
    assert np.all(mag[r["gc"] >= 0] == 0.0)  # nodes outside the tool feel nothing


@pytest.mark.parametrize("name", TOOL_NAMES)
def test_hessian_blocks_match_autodiff(name):
    r = _report(name)
    Hn, Hb, nodes, nb = r["Hn"], r["Hb"], r["nodes"], r["nb"]
    N = r["x"].shape[0]
    k, eps = PARAMS["stiffness"], PARAMS["eps"]
    assert Hb.shape == (nodes.size, 3, 3)
    body = nodes < nb  # the medial points have non-unique derivatives: only finiteness there
    np.testing.assert_allclose(Hb[body], Hn[body], rtol=1e-9, atol=1e-9 * k)
    # the energy Hessian is block diagonal with these blocks: H·v == Σ_c H_c v_c (no coupling)
    hv = np.zeros((N, 3))
    np.add.at(hv, nodes, np.einsum("cij,cj->ci", Hb, r["V"][0][nodes]))
    np.testing.assert_allclose(r["HV"], hv, rtol=1e-9, atol=1e-9 * k * np.abs(r["V"][0]).max())
    if name == "sphere":  # closed form H_i = w_i [ψ'' n nᵀ + ψ' (I − n nᵀ)/‖x − c‖], ψ' = −p
        g, n, w = r["g"][nodes], r["n"][nodes], r["w"][nodes]
        a = w * np.where(g >= 0, 0.0, np.where(g > -eps, -k * g / eps, k))
        b = -w * np.where(g >= 0, 0.0, np.where(g > -eps, k * g**2 / (2 * eps), k * (-g - eps / 2)))
        rho = np.linalg.norm(r["x"][nodes] - np.asarray(r["tool"].center), axis=1)
        nn = n[:, :, None] * n[:, None, :]
        ref = a[:, None, None] * nn + (b / np.where(rho > 0, rho, 1.0))[:, None, None] * (np.eye(3) - nn)
        np.testing.assert_allclose(Hb[body], ref[body], rtol=1e-9, atol=1e-9 * k)
    conn = T.contact_conn(nodes, N)
    assert conn.shape == (nodes.size, 1) and np.all(conn[:, 0] == nodes)


@pytest.mark.parametrize("name", TOOL_NAMES)
def test_projected_hessian_blocks_are_psd(name):
    r = _report(name)
    Hp, H = r["Hp"], r["Hb"]
    k = PARAMS["stiffness"]
    assert np.all(np.linalg.eigvalsh(Hp) >= -1e-9 * k)
    np.testing.assert_allclose(Hp, np.swapaxes(Hp, 1, 2), atol=1e-12)
    psd = np.all(np.linalg.eigvalsh(H) >= 0, axis=1)
    np.testing.assert_allclose(Hp[psd], H[psd], atol=1e-9 * k)  # already-PSD blocks are unchanged
    lam, V = np.linalg.eigh(H)  # LAPACK reference of the clamp (the library uses 3x3 Jacobi)
    np.testing.assert_allclose(Hp, np.einsum("cij,cj,ckj->cik", V, np.maximum(lam, 0.0), V), atol=1e-9 * k)
    if name in ("sphere", "capsule"):
        assert not np.all(psd)  # convex curved tool: the curvature term is indefinite
    body = r["nodes"] < r["nb"]
    n = r["nc"][r["nodes"]][body]
    nHn = lambda A: np.einsum("ci,cij,cj->c", n, A[body], n)  # noqa: E731
    np.testing.assert_allclose(nHn(Hp), nHn(H), atol=1e-9 * k)  # the normal stiffness is kept


def test_contact_conn_default_and_errors():
    np.testing.assert_array_equal(T.contact_conn(None, 4), [[0], [1], [2], [3]])
    with pytest.raises(T.ToolError, match="0..3"):
        T.contact_conn(np.array([0, 4]), 4)


def test_area_weighted_flat_punch_pressure_and_sign():
    """A flat punch whose face sits at z = −d inside a node layer at z = 0, pressing along −z:
    each node under the face carries w k (d − ε/2) and the tissue pushes the tool back (+z)."""
    m = tmesh.box(8, 8, 2, size=(0.02, 0.02, 0.005), origin=(-0.01, -0.01, -0.005))
    top = m.node_sets["zmax"]
    w = T.surface_node_areas(m)
    d, radius = 4e-4, 0.0061  # every node under the face is farther than d from the rim
    punch = T.FlatPunch([0.0, 0.0, -d], [0.0, 0.0, -1.0], radius, 0.01)
    R = T.reaction_force(m.nodes, punch, PARAMS, nodes=top, weights=w)
    under = top[np.hypot(m.nodes[top, 0], m.nodes[top, 1]) <= radius]
    expect = PARAMS["stiffness"] * (d - PARAMS["eps"] / 2) * w[under].sum()
    np.testing.assert_allclose(R, [0.0, 0.0, expect], rtol=1e-12, atol=1e-15)


# ----------------------------------------------------------------------------------------
def test_surface_node_areas_box():
    m = tmesh.box(3, 4, 2, size=(0.03, 0.02, 0.01))
    a = T.surface_node_areas(m)
    assert a.shape == (m.n_nodes,)
    assert a.sum() == pytest.approx(2 * (0.03 * 0.02 + 0.03 * 0.01 + 0.02 * 0.01), rel=1e-13)
    interior = np.setdiff1d(np.arange(m.n_nodes), m.surface_nodes())
    assert interior.size > 0 and np.all(a[interior] == 0.0)
    assert np.all(a[m.surface_nodes()] > 0)
    assert T.surface_node_areas(m.surface_mesh()).sum() == pytest.approx(a.sum(), rel=1e-13)


# ----------------------------------------------------------------------------------------
# trajectories
@jax.jit
def _trajectory_report(times, positions, ts):
    tr = T.Trajectory(times, positions)
    return dict(
        p=tr.position_at(ts),
        v=tr.velocity_at(ts),
        dp=jax.vmap(jax.jacfwd(tr.position_at))(ts),
        dP=jax.jacfwd(lambda P: T.Trajectory(times, P).position_at(2.0))(positions),
        dT=jax.grad(lambda t: T.Trajectory(t, positions).position_at(2.0)[1])(times),
    )


def test_trajectory_interpolation_hold_and_velocity():
    times = np.array([0.0, 1.0, 3.0])
    P = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 2.0, 0]])
    ts = np.array([-1.0, 0.0, 0.5, 1.0, 2.0, 3.0, 4.0])
    r = {key: np.asarray(v) for key, v in _trajectory_report(times, P, ts).items()}
    np.testing.assert_allclose(r["p"], [[0, 0, 0], [0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 0], [1, 2, 0]], atol=1e-15)
    np.testing.assert_allclose(r["v"], [[0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(r["dp"], r["v"], atol=1e-14)  # d/dt position = velocity (right derivative)
    np.testing.assert_allclose(r["dP"][:, 1, :], 0.5 * np.eye(3))  # differentiable in the keyframes
    np.testing.assert_allclose(r["dP"][:, 2, :], 0.5 * np.eye(3))
    assert np.all(np.isfinite(r["dT"])) and r["dT"][1] == pytest.approx(-0.5)  # and in the times
    c = T.Trajectory.constant([1.0, 2.0, 3.0])
    np.testing.assert_allclose(c.position_at(np.array([-5.0, 7.0])), [[1, 2, 3], [1, 2, 3]])
    np.testing.assert_allclose(c.velocity_at(2.0), 0.0)
    lin = T.Trajectory.linear([0.0, 0, 0.01], [0.0, 0, -0.002], 2.0)
    np.testing.assert_allclose(lin.position_at(np.array([1.0, 5.0])), [[0, 0, 0.008], [0, 0, 0.006]])
    np.testing.assert_allclose(lin.velocity_at(1.0), [0, 0, -0.002])


def test_indent_ramp():
    tr = T.Trajectory.indent([0.0, 0.0, 0.01], [0.0, 0.0, -2.0], 0.002, t_load=1.0, t_hold=0.5)
    np.testing.assert_allclose(tr.times, [0.0, 1.0, 1.5, 2.5])
    z = np.asarray(tr.position_at(np.array([0.0, 0.5, 1.0, 1.25, 2.0, 9.0])))[:, 2]
    np.testing.assert_allclose(z, [0.01, 0.009, 0.008, 0.008, 0.009, 0.01], atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.velocity_at(np.array([0.5, 1.25, 2.0])))[:, 2], [-0.002, 0.0, 0.002], atol=1e-15)
    t2 = T.Trajectory.indent([0.0, 0, 0], [1.0, 0, 0], 0.001, t_load=2.0, t_unload=0.0)  # no unloading
    np.testing.assert_allclose(t2.times, [0.0, 2.0])
    assert float(t2.position_at(10.0)[0]) == pytest.approx(0.001)
    t3 = T.Trajectory.indent([0.0, 0, 0], [1.0, 0, 0], 0.001, t_load=2.0, t_unload=1.0)  # no hold
    np.testing.assert_allclose(t3.times, [0.0, 2.0, 3.0])


def test_translate_with_position_and_tool_at():
    tools = _tools()
    d = np.array([0.001, -0.002, 0.003])
    for tool in tools.values():
        moved = tool.translate(d)
        np.testing.assert_allclose(moved.position, np.asarray(tool.position) + d, atol=1e-15)
        x = RNG.standard_normal((200, 3)) * 0.005
        np.testing.assert_allclose(moved.signed_distance(x + d), tool.signed_distance(x), atol=1e-15)  # rigid
        p = np.array([0.01, 0.02, -0.03])
        np.testing.assert_allclose(tool.with_position(p).position, p, atol=1e-15)
    cap = tools["capsule"].translate(d)
    np.testing.assert_allclose(cap.a, np.asarray(tools["capsule"].a) + d)
    np.testing.assert_allclose(cap.b, np.asarray(tools["capsule"].b) + d)
    tr = T.Trajectory.linear([0.0, 0.0, 0.01], [0.0, 0.0, -0.002], 2.0)
    np.testing.assert_allclose(T.tool_at(tools["sphere"], tr, 1.0).center, [0.0, 0.0, 0.008], atol=1e-15)
    assert float(T.tool_at(tools["sphere"], tr, 1.0).radius) == float(tools["sphere"].radius)


# ----------------------------------------------------------------------------------------
# autodiff / vmap / jit / precision through the tool pose
def _layer():
    m = tmesh.box(10, 10, 1, size=(0.02, 0.02, 0.002), origin=(-0.01, -0.01, -0.002))
    return m, jnp.asarray(m.nodes), m.node_sets["zmax"]


def test_grad_of_reaction_wrt_indent_depth():
    m, x, top = _layer()
    w = T.surface_node_areas(m)
    radius = 0.0051  # nodes under the face lie ≥ 0.63 mm inside the rim
    punch = T.FlatPunch([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], radius, 0.01)

    def force(depth):
        tr = T.Trajectory.indent(punch.position, [0.0, 0.0, -1.0], depth, t_load=1.0, t_hold=1.0)
        tool = T.tool_at(punch, tr, 1.5)  # in the hold phase
        return T.reaction_force(x, tool, PARAMS, nodes=top, weights=w)[2]  # indentation force −R·d = R_z

    F, dF = jax.jit(jax.vmap(jax.value_and_grad(force)))(jnp.array([4e-4, 0.5 * PARAMS["eps"]]))
    under = top[np.hypot(m.nodes[top, 0], m.nodes[top, 1]) <= radius]
    k, eps, W = PARAMS["stiffness"], PARAMS["eps"], w[under].sum()
    assert float(F[0]) == pytest.approx(k * (4e-4 - eps / 2) * W, rel=1e-12)
    assert float(dF[0]) == pytest.approx(k * W, rel=1e-10)  # linear branch: slope k per unit weight
    assert float(dF[1]) == pytest.approx(k * 0.5 * W, rel=1e-10)  # smooth band: slope k|g|/ε


def test_vmap_over_tool_positions_and_batched_tools():
    m, x, top = _layer()
    sphere = T.Sphere([0.0, 0.0, 0.005], 0.005)
    centers = np.stack([np.zeros(6), 0.001 * np.ones(6), np.linspace(0.0052, 0.0040, 6)], axis=1)

    @jax.jit
    def batched(cs):
        Rv = jax.vmap(lambda c: T.reaction_force(x, sphere.with_position(c), PARAMS, nodes=top))(cs)
        tools = jax.vmap(lambda c: T.Sphere(c, 0.005))(cs)  # a batched tool PyTree built under vmap
        Rt = jax.vmap(lambda tl: T.reaction_force(x, tl, PARAMS, nodes=top))(tools)
        return Rv, Rt, tools

    Rv, Rt, tools = batched(centers)
    assert isinstance(tools, T.Sphere) and tools.center.shape == (6, 3)
    np.testing.assert_allclose(Rt, Rv, rtol=1e-12, atol=1e-15)
    R3 = T.reaction_force(x, sphere.with_position(centers[3]), PARAMS, nodes=top)  # eager, one position
    np.testing.assert_allclose(Rv[3], R3, rtol=1e-12, atol=1e-15)
    Rz = np.asarray(Rv[:, 2])
    assert Rz[0] == 0.0 and np.all(np.diff(Rz) >= 0) and Rz[-1] > Rz[-2] > 0  # deeper: pushed back harder
    leaves, tdef = jax.tree_util.tree_flatten(sphere)
    assert len(leaves) == 2 and isinstance(jax.tree_util.tree_unflatten(tdef, leaves), T.Sphere)


def test_float32_path():
    r = _report("box")
    x32 = r["x"].astype(np.float32)
    tool32 = r["tool"].astype(jnp.float32)
    assert tool32.center.dtype == jnp.float32
    F32 = T.contact_forces(x32, r["tool"], PARAMS, r["nodes"], r["w"])  # float64 tool, float32 nodes
    assert F32.dtype == jnp.float32
    np.testing.assert_allclose(F32, r["f"], rtol=2e-2, atol=2e-3 * np.abs(r["f"]).max())
    E32 = jax.jit(T.contact_energy)(x32, tool32, PARAMS)
    assert E32.dtype == jnp.float32
    assert T.Sphere(np.zeros(3, np.float32), np.float32(0.01)).radius.dtype == jnp.float32


# ----------------------------------------------------------------------------------------
# errors
_S = T.Sphere([0, 0, 0], 1.0)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: T.Sphere([0, 0, 0], 0.0), "radius must be > 0"),
        (lambda: T.Sphere([0, 0, 0], -1.0), "radius must be > 0"),
        (lambda: T.Sphere([0, 0], 1.0), r"shape \(2,\)"),
        (lambda: T.Sphere([0, 0, np.nan], 1.0), "non-finite"),
        (lambda: T.Sphere([0, 0, 0], [1.0, 2.0]), "expected a scalar"),
        (lambda: T.Plane([0, 0, 0], [0, 0, 0]), "zero vector"),
        (lambda: T.Capsule([0, 0, 0], [1, 0, 0], 0.0), "radius must be > 0"),
        (lambda: T.FlatPunch([0, 0, 0], [0, 0, 0], 1.0, 1.0), "zero vector"),
        (lambda: T.FlatPunch([0, 0, 0], [0, 0, 1], 1.0, 0.0), "height must be > 0"),
        (lambda: T.FlatPunch([0, 0, 0], [0, 0, 1], np.nan, 1.0), "non-finite"),
        (lambda: T.BoxPunch([0, 0, 0], np.eye(3), [1.0, 0.0, 1.0]), "half_extents must all be > 0"),
        (lambda: T.BoxPunch([0, 0, 0], 2 * np.eye(3), [1.0, 1.0, 1.0]), "not orthonormal"),
        (lambda: T.BoxPunch([0, 0, 0], np.eye(2), [1.0, 1.0, 1.0]), r"\(3, 3\)"),
        (lambda: T.BoxPunch([0, 0, 0]), "needs half_extents"),
        (lambda: _S.translate([0.0, 1.0]), r"shape \(2,\)"),
        (lambda: T.Trajectory([0.0, 2.0, 1.0], np.zeros((3, 3))), "strictly increasing"),
        (lambda: T.Trajectory([0.0, 0.0], np.zeros((2, 3))), "strictly increasing"),
        (lambda: T.Trajectory([0.0, 1.0], np.zeros((3, 3))), r"expected \(2, 3\)"),
        (lambda: T.Trajectory([0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]]), "non-finite"),
        (lambda: T.Trajectory.linear([0, 0, 0], [0, 0, 1], 0.0), "t_end must be > 0"),
        (lambda: T.Trajectory.indent([0, 0, 0], [0, 0, 0], 0.001, 1.0), "zero vector"),
        (lambda: T.Trajectory.indent([0, 0, 0], [0, 0, 1], -0.001, 1.0), "flip the direction"),
        (lambda: T.Trajectory.indent([0, 0, 0], [0, 0, 1], 0.001, 0.0), "t_load must be > 0"),
        (lambda: T.contact_params(-1.0, 1e-4), "stiffness"),
        (lambda: T.contact_params(1.0, 0.0), "eps"),
        (lambda: T.contact_energy(np.zeros((4, 3)), _S, {"k": 1.0}), "contact_params"),
        (lambda: T.contact_energy(np.zeros((4, 2)), _S, PARAMS), r"\(\.\.\., 3\)"),
        (lambda: T.contact_energy(np.zeros((4, 3)), _S, PARAMS, nodes=np.array([5])), "0..3"),
        (lambda: T.contact_energy(np.zeros((4, 3)), _S, PARAMS, nodes=np.array([0.5])), "integer"),
        (lambda: T.contact_energy(np.zeros((4, 3)), _S, PARAMS, weights=np.ones(3)), "weights"),
        (lambda: T.contact_energy(np.zeros((4, 3)), _S, PARAMS, weights=-np.ones(4)), "≥ 0"),
        (lambda: T.contact_energy(np.zeros((4, 3)), "sphere", PARAMS), "tool must be"),
        (lambda: T.surface_node_areas(np.zeros((3, 3))), "Mesh or SurfaceMesh"),
    ],
)
def test_clear_errors(make, match):
    with pytest.raises(T.ToolError, match=match):
        make()


def test_traced_construction_checks_shapes_only():
    # inside jit, sizes are traced: construction works (shape checks still apply)
    r = jax.jit(lambda rad: T.Sphere(jnp.zeros(3), rad).signed_distance(jnp.array([[1.0, 0.0, 0.0]])))(0.25)
    assert float(r[0]) == pytest.approx(0.75)
    with pytest.raises(T.ToolError, match="expected"):
        jax.jit(lambda c: T.Sphere(c, 1.0).radius)(jnp.zeros(2))
