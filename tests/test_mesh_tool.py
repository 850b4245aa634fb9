"""Rigid tools given as triangle meshes (``[[tool]]`` with ``shape = "mesh"``; issue 24 item 4).

References: the analytic box punch of :mod:`tissuejax.tools` on the same block (same size, same
trajectory, same penalty law k A δ on the body's surface nodes), the rigid-body identity
T = Σ (x_i − c) × f_i against the recorded force and the contact forces' centroid, and the
sign of the torque of a press hanging over the block's edge.
"""

from __future__ import annotations

import tomllib
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax import output, scene
from tissuejax.errors import SceneError

assert jnp.asarray(1.0).dtype == jnp.float64, "tests/conftest.py must enable jax_enable_x64"

# a cube as 8 vertices and 12 outward triangles (vertex i has x = hi if i & 1, y if i & 2, z if i & 4)
CUBE_FACES = [(0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4), (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5)]


def write_obj(path, lo, hi, faces=CUBE_FACES):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = [[hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]] for i in range(8)]
    with open(path, "w") as f:
        f.writelines("v %.17g %.17g %.17g\n" % tuple(v) for v in V)
        f.writelines("f %d %d %d\n" % tuple(i + 1 for i in t) for t in faces)
    return path


BLOCK = """
[scene]
kind = "static"
[[body]]
name = "block"
mesh = { generator = "box", nx = 4, ny = 4, nz = 1, size = [0.02, 0.02, 0.01], origin = [-0.01, -0.01, -0.01] }
material = { E = 1e4, nu = 0.3, rho = 1000.0 }
law = "linear"
[[constraint]]
type = "fixed"
nodes = { max = [inf, inf, -0.01] }
[[tool]]
name = "punch"
%s
trajectory = { type = "indent", start = [%s, 0.0, %s], direction = [0, 0, -1], depth = 0.001, t_load = 1.0, t_unload = 0 }
[solver]
type = "static"
linear = "direct"
rtol = 1e-10
max_iter = 40
[output]
xdmf = false
plot = false
"""
K = 1e8  # penalty stiffness [Pa/m]
MESH = 'shape = "mesh"\nfile = "cube.obj"\ncontact = { method = "penalty", stiffness = 1e8, capacity = 512, depth = 0.003 }'
BOX = 'shape = "box_punch"\nhalf_extents = [0.0065, 0.0065, 0.0025]\ncontact = { stiffness = 1e8, eps = 1e-9 }'


def _scene(tmp_path, tool=MESH, x0=0.0, z0=0.0, text=BLOCK):
    return scene.parse_scene(tomllib.loads(text % (tool, x0, z0)), base_dir=tmp_path)


@pytest.mark.slow
def test_mesh_box_presses_like_the_analytic_box_punch_and_records_force_and_torque(tmp_path):
    """A 13 × 13 × 5 mm box (12-triangle OBJ, penalty) pressed 1 mm into a 4 × 4 × 1-cell block
    gives the analytic box punch's force (same size, same stiffness) — measured 5.0e-7 relative —,
    with its vertices as kinematic nodes on the trajectory; results.h5 holds the force and the
    torque (about the reference point: zero for the centred press) next to the other tools'."""
    write_obj(tmp_path / "cube.obj", (-0.0065, -0.0065, 0.0), (0.0065, 0.0065, 0.005))
    forces = {}
    for label, tool, z0 in (("mesh", MESH, 0.0), ("box", BOX, 0.0025)):
        res = scene.run_scene(_scene(tmp_path, tool, 0.0, z0), tmp_path / label, progress=False)
        assert res["status"] == "completed", res["message"]
        r = output.read_results(tmp_path / label / "results.h5")
        assert r["tool_names"] == ["punch"] and r["tool_torques"].shape == r["tool_forces"].shape == (2, 1, 3)
        forces[label] = r["tool_forces"][-1, 0]
        if label == "mesh":
            T, P = r["tool_torques"][-1, 0], r["tool_positions"][-1, 0]
            np.testing.assert_allclose(P, [0, 0, -0.001], atol=1e-15)  # the reference point on the trajectory
            # centred press: no torque but for the Kuhn split's asymmetry (measured 3e-3 of |F| × half-width)
            assert np.abs(T).max() < 1e-2 * np.linalg.norm(forces[label]) * 0.006
            x = r["positions"][-1]
            tool_nodes = np.arange(x.shape[0] - 8, x.shape[0])
            np.testing.assert_allclose(x[tool_nodes], np.asarray([[0.0065 if i & 1 else -0.0065, 0.0065 if i & 2 else -0.0065, 0.004 if i & 4 else -0.001] for i in range(8)]), atol=1e-15)
            assert r["tool_contact_facets"][-1, 0] > 0 and r["tool_contact_area"][-1, 0] > 0 and r["tool_contact_zones"][-1, 0] == 1
    F_mesh, F_box = forces["mesh"], forces["box"]
    assert F_box[2] > 0.2  # the block pushes the tool up (0.2242 N)
    np.testing.assert_allclose(F_mesh, F_box, rtol=2e-6, atol=1e-12)  # measured 5.0e-7 (the analytic onset eps = 1e-9 m)


def test_torque_of_an_off_centre_press_is_r_cross_f(tmp_path):
    """A box hanging 4 mm over the block's edge: the recorded torque about the reference point is
    Σ (x_i − c) × f_i of the contact forces on the tool's vertices, equal to (x̄ − c) × F with
    x̄ the contact centroid on the body side, so T_y > 0 (F up, contact behind the centre in −x)."""
    from tissuejax.scene import mesh_tool

    write_obj(tmp_path / "cube.obj", (-0.0065, -0.0065, 0.0), (0.0065, 0.0065, 0.005))
    built = scene.build(_scene(tmp_path, MESH, 0.008, 0.0))
    x, info = built.solve(built.params, built.state0, 1.0, 1.0)
    assert bool(info.converged)
    rows, f = mesh_tool.record(built, built.params_at(1.0), x, 1.0)
    F, c, T = rows[0]
    mt = built.mesh_tools[0]
    assert F[2] > 0 and abs(F[0]) < 1e-9 * F[2] + 1e-12
    body = np.asarray(mt.body_nodes)
    fb = -f[body]  # the reactions on the tool, at the body nodes' lines of action
    xb = np.asarray(x)[body]
    np.testing.assert_allclose(T, np.cross(xb - c, fb).sum(axis=0), rtol=1e-8, atol=1e-14)
    centroid = (xb * fb[:, 2:3]).sum(axis=0) / fb[:, 2].sum()
    assert centroid[0] < c[0] - 1e-3  # the block is on the −x side of the tool's centre
    np.testing.assert_allclose(T[1], ((centroid - c)[2] * F[0] - (centroid - c)[0] * F[2]), rtol=1e-6)
    assert T[1] > 0 and abs(T[0]) < 0.1 * T[1]  # T_x: the Kuhn split is not mirror-symmetric in y (measured 0.045 T_y)


def _faces_with(change):
    faces = [list(t) for t in CUBE_FACES]
    change(faces)
    return faces


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda f: f.pop(3), r"surface is open: 3 edge\(s\) belong to one triangle only \(vertex pairs \(4, 6\), \(4, 7\), \(6, 7\); the first joins \[-0.0065, -0.0065, 0.005\] and"),
        (lambda f: f.append([0, 2, 3]), r"surface is not manifold: 3 edge\(s\) are shared by more than two triangles \(vertex pairs \(0, 2\), \(0, 3\), \(2, 3\)"),
        (lambda f: f.__setitem__(0, [0, 3, 2]), r"triangles are not consistently oriented: 3 edge\(s\) .*\(vertex pairs \(0, 2\), \(0, 3\), \(2, 3\)"),
    ],
    ids=["open", "non-manifold", "inconsistent"],
)
def test_bad_tool_surfaces_name_the_offending_edges(tmp_path, change, match):
    """An open, a non-manifold and an inconsistently wound surface: a SceneError naming the key,
    the file, what is wrong, the count and the first vertex pairs (0-based) of the bad edges."""
    write_obj(tmp_path / "cube.obj", (-0.0065, -0.0065, 0.0), (0.0065, 0.0065, 0.005), _faces_with(change))
    with pytest.raises(SceneError, match=r"tool\[0\]\.file 'cube\.obj': the " + match):
        scene.build(_scene(tmp_path))


def test_inside_out_tool_is_flipped_with_a_warning_and_tables_are_checked(tmp_path):
    """An OBJ with every triangle wound inward is flipped (documented fallback) with a warning;
    the built tool surface encloses a positive volume.  Table checks: the body is required with
    several bodies, a barrier mesh tool is refused in a dynamic scene, dhat is a barrier key."""
    write_obj(tmp_path / "cube.obj", (-0.0065, -0.0065, 0.0), (0.0065, 0.0065, 0.005), [t[::-1] for t in CUBE_FACES])
    with pytest.warns(UserWarning, match="inside-out.*flipped 12 triangle"):
        built = scene.build(_scene(tmp_path))
    mt = built.mesh_tools[0]
    p = np.asarray(built.mesh.nodes)[mt.faces]
    vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    np.testing.assert_allclose(vol, 0.013 * 0.013 * 0.005, rtol=1e-12)
    assert built.system.fixed[mt.nodes].all() and float(np.asarray(built.system.mass)[mt.nodes].max()) == 0.0
    # "all" and "surface" selections span the bodies only
    assert built.mesh.n_nodes == built.bodies[0].n_nodes + 8 and not np.isin(mt.nodes, built.mesh.surface).any()

    raw = tomllib.loads(BLOCK % (MESH, 0.0, 0.0))
    two = dict(raw, body=raw["body"] + [dict(raw["body"][0], name="other", mesh={"generator": "box", "nx": 1, "ny": 1, "nz": 1, "origin": [0.1, 0, 0]})])
    with pytest.raises(SceneError, match=r"tool\[0\]\.contact\.body is required: the scene has 2 bodies"):
        scene.parse_scene(two, base_dir=tmp_path)
    dyn = dict(raw, scene={"kind": "dynamic"}, solver={"type": "implicit"})
    dyn["tool"] = [dict(raw["tool"][0], contact={"method": "barrier"})]
    with pytest.raises(SceneError, match="dynamic scene"):
        scene.parse_scene(dyn, base_dir=tmp_path)
    bad = dict(raw, tool=[dict(raw["tool"][0], contact={"method": "penalty", "dhat": 1e-4})])
    with pytest.raises(SceneError, match="dhat is a barrier setting"):
        scene.parse_scene(bad, base_dir=tmp_path)


def test_results_without_torques_still_read(tmp_path):
    output.write_results(tmp_path / "r.h5", times=np.zeros(1), tool_forces=np.zeros((1, 1, 3)), tool_names=["a"])
    assert output.read_results(tmp_path / "r.h5", check_run=False)["tool_torques"] is None


@pytest.mark.slow
def test_barrier_mesh_tool_quasistatic_indent_stays_intersection_free(tmp_path):
    """The barrier (IPC) mesh tool on a quasistatic indentation: every frame intersection-free
    (the runner's predictor carries the contact zone along and checks it by CCD), the force grows
    with depth."""
    from tissuejax.collision import contact

    write_obj(tmp_path / "cube.obj", (-0.005, -0.005, 0.0), (0.005, 0.005, 0.005))
    text = BLOCK.replace('kind = "static"', 'kind = "quasistatic"').replace("nz = 1", "nz = 2").replace("max_iter = 40", "max_iter = 60\nn_steps = 4")
    tool = 'shape = "mesh"\nfile = "cube.obj"\ncontact = { method = "barrier", stiffness = 1e4, dhat = 1e-4 }'
    sc = scene.parse_scene(tomllib.loads(text % (tool, 0.0, 2e-4)), base_dir=tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        built = scene.build(sc)
        res = scene.run_scene(built, tmp_path / "run", progress=False)
    assert res["status"] == "completed", res["message"]
    r = output.read_results(tmp_path / "run" / "results.h5")
    Fz = r["tool_forces"][:, 0, 2]
    assert np.all(np.diff(Fz) > 0) and Fz[0] == 0
    mt = built.mesh_tools[0]
    b = built.bodies[0]
    surfs = [contact.surface_of("block", b.mesh.surface + b.offset, built.mesh.nodes), contact.surface_of("punch", mt.faces, built.mesh.nodes)]
    for x in r["positions"]:
        assert len(contact.intersections(x, surfs)) == 0
