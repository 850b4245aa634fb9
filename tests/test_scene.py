"""Declarative scenes (tissuejax.scene) and the ``tissuejax run / scenes / demo`` commands:
every built-in parses and builds; unknown keys, wrong types and out-of-range values are
errors naming the key path; the builder composes only what a scene names; runs write the
XDMF / HDF5 / PNG outputs; a diverging run stops with its last good state saved."""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import meshio
import numpy as np
import pytest

from tissuejax import mesh as tm
from tissuejax.mesh import io as tio
from tissuejax import output
from tissuejax import scene as sc
from tissuejax.cli import DEMO_SMALL, main
from tissuejax.models import fem
from tissuejax.linalg import sparse
from tissuejax.solvers import dynamic
from tissuejax.solvers import system as sysm

HAS_MPL = importlib.util.find_spec("matplotlib") is not None

# tiny versions of the built-in scenes (the shipped resolutions are for real runs)
SMALL = {
    "beam_sag": ["body.0.mesh.res=[4, 2, 2]"],
    "beam_dynamics": ["body.0.mesh.res=[4, 2, 2]", "solver.duration=0.05"],
    "slab_indentation": ["body.0.mesh.n_xy=[4, 4]", "body.0.mesh.layers.0.cells=2", "solver.n_steps=4"],
    "thigh_probe": ["body.0.mesh.n_core=1", "body.0.mesh.n_tissue=2", "body.0.mesh.n_z=2", "solver.n_steps=2"],
}

BEAM = """
[scene]
name = "tiny_beam"
kind = "static"

[[body]]
name = "beam"
mesh = { generator = "beam", res = [4, 2, 2] }
material = { E = 50e3, nu = 0.45, rho = 1000.0 }

[[constraint]]
type = "fixed"
nodes = "clamp"

[gravity]
g = [0.0, 0.0, -9.81]

[solver]  # the solver settings of the built-in beam_sag (so the tests share one compiled solve)
linear = "direct"
project = false
rtol = 1e-8
max_iter = 30

[output]
probes = [{ name = "tip_deflection", type = "mean_displacement", nodes = "tip", component = "z" }]
"""
DIVERGE = ["gravity.g=[0, 0, -1e5]", "solver.max_iter=1", "solver.halvings=0"]

INDENT = """
[scene]
name = "tiny_indent"
kind = "quasistatic"

[[body]]
name = "slab"
mesh = { generator = "box", nx = 4, ny = 4, nz = 2, size = [0.02, 0.02, 0.01] }
material = { E = 10e3, nu = 0.4, rho = 1000.0 }

[[constraint]]
type = "fixed"
nodes = "zmin"

[[tool]]
name = "ball"
shape = "sphere"
radius = 0.005
contact = { stiffness = 1e8, eps = 5e-5 }
trajectory = { type = "indent", start = [0.01, 0.01, 0.015], direction = [0, 0, -1], depth = 0.001, t_load = 1.0, t_unload = 0.0 }

[solver]
n_steps = 4
linear = "direct"

[output]
probes = [{ name = "centre_sink", type = "point_displacement", point = [0.01, 0.01, 0.01], component = "z" }]
"""


def _err(text: str, *overrides: str) -> str:
    with pytest.raises(sc.SceneError) as info:
        sc.build(sc.load_scene(text, list(overrides)))
    return str(info.value)


# ----------------------------------------------------------------------------------------
# built-in scenes
def test_builtin_list_and_unknown_name():
    assert set(sc.list_builtin()) >= {"beam_sag", "beam_dynamics", "slab_indentation", "thigh_probe"}
    with pytest.raises(sc.SceneError, match=r"unknown built-in scene 'beam_sog' \(did you mean 'beam_sag'\?\).*slab_indentation"):
        sc.builtin("beam_sog")


@pytest.mark.parametrize("name", sorted(SMALL))
def test_every_builtin_parses_and_builds(name):
    full = sc.builtin(name)  # the shipped resolution parses
    assert full.info.description
    built = sc.build(sc.builtin(name, SMALL[name]))
    dynamic_scene = full.kind == "dynamic"
    assert isinstance(built.state0, dynamic.State) == dynamic_scene
    assert (built.step is not None) == dynamic_scene and (built.solve is not None) != dynamic_scene
    assert built.term_names == full.term_names
    if full.tools:
        assert built.tools[0].direction is not None and built.tools[0].nodes.size > 0


def test_static_scene_builds_only_what_it_names():
    built = sc.build(sc.load_scene(BEAM))
    assert built.system.names == ("beam", "gravity")  # no contact term without a tool
    assert not isinstance(built.state0, dynamic.State) and built.state0.shape == (built.mesh.n_nodes, 3)  # no velocity state
    assert built.step is None and built.h_stable is None
    assert np.asarray(built.system.fixed)[built.mesh.node_sets["clamp"]].all()
    no_grav = sc.build(sc.load_scene(BEAM.replace("[gravity]\ng = [0.0, 0.0, -9.81]", "")))
    assert no_grav.system.names == ("beam",)


def test_implicit_scene_has_velocities_and_no_stability_check():
    built = sc.build(sc.builtin("beam_dynamics", SMALL["beam_dynamics"]))
    assert isinstance(built.state0, dynamic.State) and built.h_stable is None
    assert built.n_steps == 3 and built.dt == pytest.approx(1 / 60)


def test_explicit_refuses_a_step_above_the_bound():
    solver = BEAM[BEAM.index("[solver]") : BEAM.index("[output]")]
    text = BEAM.replace('kind = "static"', 'kind = "dynamic"').replace(solver, '[solver]\ntype = "explicit"\ndt = 0.01\nduration = 0.02\n\n')
    assert "unknown key 'solver.rtol'" in _err(text.replace("dt = 0.01", "rtol = 1e-6"))  # no Newton settings for explicit
    msg = _err(text)
    assert "solver.dt = 0.01 s" in msg and "stability bound" in msg
    built = sc.build(sc.load_scene(text, ["solver.dt=auto"]))
    assert 0 < built.dt < built.h_stable < 0.01


# ----------------------------------------------------------------------------------------
# validation errors
@pytest.mark.parametrize(
    "override, fragment",
    [
        ("bodyy=1", "unknown key 'bodyy'; did you mean 'body'? Valid keys at the top level: scene, body, constraint"),
        ("scene.knd=static", "unknown key 'scene.knd'; did you mean 'kind'? Valid keys in scene: name, description, kind"),
        ("body.0.material.Young=1", "Valid keys in body[0].material: E, nu, rho, regions"),
        ("body.0.mesh.rez=base", "unknown key 'body[0].mesh.rez'; did you mean 'res'? Valid keys in body[0].mesh: generator, res, size, node_sets"),
        ("solver.max_iters=3", "did you mean 'max_iter'?"),
        ("solver.n_steps=3", "unknown key 'solver.n_steps'"),  # a quasistatic key in a static scene
        ("constraint.0.component=x", "did you mean 'components'?"),
        ("output.probes.0.node=tip", "unknown key 'output.probes[0].node'; did you mean 'nodes'?"),
    ],
)
def test_unknown_keys_list_the_valid_ones(override, fragment):
    assert fragment in _err(BEAM, override)


def test_unknown_nested_tool_keys():
    assert "unknown key 'tool[0].trajectory.t_lod'; did you mean 't_load'?" in _err(INDENT.replace("t_load", "t_lod"))
    assert "unknown key 'tool[0].contact.stifness'; did you mean 'stiffness'?" in _err(INDENT.replace("stiffness", "stifness"))
    assert "tool[0].shape must be one of" in _err(INDENT.replace('shape = "sphere"', 'shape = "sphear"'))


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("body.0.material.nu=0.7", "body[0].material.nu must be in (-1, 0.5), got 0.7"),
        ("body.0.material.E='soft'", "body[0].material.E must be a number, got 'soft'"),
        ("body.0.material.rho=-1", "body[0].material.rho must be > 0"),
        ("body.0.law=hooke", "body[0].law must be one of 'linear', 'stvk'"),
        ("body.0.mesh.res=r3", "body[0].mesh.res must be one of 'base', 'r2', 'r4'"),
        ("gravity.g=[0, -9.81]", "gravity.g must be a list of 3 numbers"),
        ("solver.max_iter=0", "solver.max_iter must be >= 1"),
        ("solver.linear=lu", "solver.linear must be one of 'cg', 'sor', 'direct'"),
        ("solver.type=implicit", "does not fit scene.kind = 'static'"),
        ("constraint.0.components=xw", 'constraint[0].components must be a non-empty subset of "xyz"'),
        ("output.every=0", "output.every must be >= 1"),
        ("output.xdmf=1", "output.xdmf must be true or false"),
    ],
)
def test_type_and_range_errors_name_the_key_path(override, fragment):
    assert fragment in _err(BEAM, override)


def test_build_time_errors_name_the_key_path():
    assert "constraint[0].nodes: unknown node set 'clmp' (did you mean 'clamp'?)" in _err(BEAM, "constraint.0.nodes=clmp")
    assert "selects no node" in _err(BEAM, "constraint.0.nodes={min = [1, 1, 1], max = [2, 2, 2]}")
    assert "the mesh has no region 'skin'" in _err(BEAM, "body.0.material.regions.skin.E=1e5")
    assert "unknown energy term 'beem' (did you mean 'beam'?)" in _err(BEAM, "output.probes.0={name='e', type='energy', term='beem'}")
    assert "tool[0].name = 'slab' is already used" in _err(INDENT.replace('name = "ball"', 'name = "slab"'))


def test_overrides():
    raw = sc.apply_overrides({"body": [{"mesh": {"res": "r2"}}]}, ["body.0.mesh.res=base", "solver.dt=0.5", "output.xdmf=false", "a.b=[1, 2]"])
    assert raw == {"body": [{"mesh": {"res": "base"}}], "solver": {"dt": 0.5}, "output": {"xdmf": False}, "a": {"b": [1, 2]}}
    with pytest.raises(sc.SceneError, match="array of 1 tables; index it with 0..0"):
        sc.apply_overrides({"body": [{}]}, ["body.1.name=x"])
    with pytest.raises(sc.SceneError, match="expected KEY=VALUE"):
        sc.apply_overrides({}, ["solver.dt"])
    scene = sc.load_scene(BEAM, ["body.0.mesh.res=[2, 1, 1]"])
    assert "#   body.0.mesh.res=[2, 1, 1]" in scene.text


# ----------------------------------------------------------------------------------------
# building blocks: loads, displacements, several bodies, mesh files
def test_loads_and_displacement_ramps():
    text = (
        BEAM
        + """
[[load]]
name = "push"
type = "force"
nodes = "tip"
force = [0.0, 0.0, -0.5]

[[load]]
name = "suction"
type = "pressure"
nodes = "tip"
pressure = 100.0
ramp = "time"
ramp_time = 0.5

[[constraint]]
type = "displacement"
nodes = "tip"
components = "x"
value = [0.002, 0.0, 0.0]
"""
    )
    built = sc.build(sc.load_scene(text))
    assert built.system.names == ("beam", "gravity", "push", "suction")
    f = np.asarray(built.params["push"]["forces"])
    assert np.allclose(f.sum(axis=0), [0.0, 0.0, -0.5])
    p = np.asarray(built.params["suction"]["forces"])
    assert np.allclose(p.sum(axis=0), [-100.0 * 0.02 * 0.02, 0, 0])  # inward on the x = L face
    half = built.params_at(0.25, 0.5)
    assert np.allclose(np.asarray(half["push"]["forces"]), 0.5 * f)  # load ramp: s
    assert np.allclose(np.asarray(half["suction"]["forces"]), 0.5 * p)  # time ramp: t / 0.5
    tip = built.mesh.node_sets["tip"]
    xf = np.asarray(built.drive.targets_at(0.5, 0.5))
    assert np.allclose(xf[tip, 0] - built.mesh.nodes[tip, 0], 0.001)
    assert np.asarray(built.system.fixed)[tip, 0].all() and not np.asarray(built.system.fixed)[tip, 1].any()


def test_two_bodies_share_one_system(tmp_path):
    text = """
[[body]]
name = "left"
mesh = { generator = "box", nx = 2, ny = 1, nz = 1, size = [0.02, 0.01, 0.01] }
material = { E = 20e3, nu = 0.3, rho = 1000.0 }

[[body]]
name = "right"
mesh = { file = "block.vtu" }
law = "stvk"
material = { E = 40e3, nu = 0.3, rho = 1000.0 }

[[constraint]]
type = "fixed"
nodes = "xmin"
body = "left"

[[constraint]]
type = "fixed"
nodes = { min = [0.05, -1, -1] }

[gravity]

[solver]
linear = "direct"

[output]
xdmf = false
probes = [{ name = "sag", type = "max_displacement", nodes = "all", body = "right", component = "z" }]
"""
    tio.write_mesh(tmp_path / "block.vtu", tm.box(2, 1, 1, size=(0.02, 0.01, 0.01), origin=(0.04, 0.0, 0.0)))
    (tmp_path / "two.toml").write_text(text)
    built = sc.build(sc.load_scene(tmp_path / "two.toml"))
    assert built.system.names == ("left", "right", "gravity")
    assert [b.offset for b in built.bodies] == [0, 12] and built.mesh.n_nodes == 24
    assert built.mesh.region_names == ("left/default", "right/region0")
    # the offset terms act on their own node ranges: energy, gradient and assembled tangent
    x = jnp.asarray(built.mesh.nodes + 1e-3 * np.random.default_rng(0).standard_normal((24, 3)))
    left, right = (fem.make_body(b.mesh, b.law) for b in built.bodies)
    p = {**built.params, "gravity": {"g": jnp.zeros(3)}}

    def e_ref(y):
        return fem.energy_reference(y[:12], left, p["left"]) + fem.energy_reference(y[12:], right, p["right"])

    e, g, H = jax.jit(lambda y: (sysm.energy(built.system, p, y), sysm.gradient(built.system, p, y), sysm.hessian_values(built.system, p, y, project=False)))(x)
    assert float(e) == pytest.approx(float(jax.jit(e_ref)(x)), rel=1e-12)
    assert np.allclose(g, jax.jit(jax.grad(e_ref))(x), rtol=1e-10, atol=1e-14)
    K = sparse.to_scipy(built.system.pattern, H).toarray()
    assert np.allclose(K, jax.jit(jax.hessian(e_ref))(x).reshape(72, 72), rtol=1e-8, atol=1e-8 * np.abs(K).max())


# ----------------------------------------------------------------------------------------
# runs
def test_quasistatic_indentation_end_to_end(tmp_path):
    # the demo scene (sphere into a two-layer slab, load to 2 mm and unload); `demo` reuses its compiled solve
    out = tmp_path / "run"
    summary = sc.run_scene(sc.builtin("slab_indentation", list(DEMO_SMALL)), out, progress=False)
    assert summary["status"] == "completed" and summary["frames"] == 11
    with meshio.xdmf.TimeSeriesReader(out / "frames.xdmf") as r:
        points, cells = r.read_points_cells()
        frames = [r.read_data(k) for k in range(r.num_steps)]
    assert r.num_steps == 11 and points.shape == (9 * 9 * 5, 3) and cells[0].type == "tetra"
    assert {"u", "contact_force"} <= set(frames[-1][1]) and np.abs(frames[5][1]["u"]).max() > 1e-3
    res = output.read_results(out / "results.h5")
    assert res["status"] == "completed" and res["tool_names"] == ["sphere"]
    assert np.allclose(res["times"], np.linspace(0.0, 2.0, 11)) and res["positions"].shape == (11, 405, 3)
    depth, force = res["outputs"]["sphere_depth"], res["outputs"]["sphere_force"]
    assert np.allclose(depth[:6], np.linspace(0.0, 0.002, 6)) and np.allclose(depth[5:], depth[5::-1])
    assert force[0] == pytest.approx(0.0, abs=1e-12) and np.all(np.diff(force[:6]) > 0)  # stiffer with depth
    assert np.allclose(force[5:], force[5::-1], rtol=1e-5, atol=1e-9)  # elastic: unloading retraces loading
    assert np.allclose(res["tool_forces"][:, 0, 2], force)  # the tissue pushes the tool up (+z)
    assert np.allclose(res["tool_positions"][:, 0, 2], 0.025 - depth)
    # the contact zone per frame (facets with a penetrating vertex, their area, connected zones)
    nf, area, nz = res["tool_contact_facets"][:, 0], res["tool_contact_area"][:, 0], res["tool_contact_zones"][:, 0]
    assert res["tool_contact_facets"].shape == res["tool_contact_area"].shape == (11, 1)
    assert nf[0] == 0 and area[0] == 0.0 and nz[0] == 0 and np.all(nf[1:10] > 0) and np.all(nz[1:10] == 1)
    # this coarse slab: the node under the sphere penetrates from the first step, so the zone is its
    # star of 6 facets throughout (about 42 mm²), the same on unloading (at depth 0 again, frame 10,
    # g ≤ 0 may hold by round-off: not asserted)
    assert np.all(nf[1:10] >= 6) and np.all(np.diff(nf[:6]) >= 0) and np.array_equal(nf[5:10], nf[5:0:-1])
    assert np.all((area[1:10] > 3e-5) & (area[1:10] < 0.05**2)) and np.allclose(area[5:10], area[5:0:-1], rtol=1e-4)
    stats = res["solver_stats"]
    assert stats["converged"].all() and stats["iterations"][1:].min() >= 1 and set(stats) >= {"residual", "inner_iterations", "substeps"}
    assert res["outputs"]["surface_sink"][5] < -1e-3
    assert "slab_indentation" in res["scene_text"] and res["params"]["sphere"]["tool"]["kind"] == "Sphere"
    assert np.allclose(res["params"]["slab"]["mu"].max() / res["params"]["slab"]["mu"].min(), 10.0)  # skin 10x stiffer
    assert summary["peak_tool_force_N"] == pytest.approx(force.max())
    assert (out / "plot.png").exists() == HAS_MPL
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]


def test_static_frames_per_load_step(tmp_path):
    summary = sc.run_scene(sc.load_scene(BEAM, ["solver.load_steps=2", "output.xdmf=false"]), tmp_path, progress=False)
    res = output.read_results(tmp_path / "results.h5")
    assert summary["status"] == "completed" and np.allclose(res["times"], [0.0, 0.5, 1.0])
    tip = res["outputs"]["tip_deflection"]
    assert tip[0] == 0.0 and tip[2] < tip[1] < 0.0


def test_diverging_scene_stops_with_its_last_good_state(tmp_path):
    scene = sc.load_scene(BEAM, DIVERGE + ["solver.load_steps=2"])
    summary = sc.run_scene(scene, tmp_path, progress=False)
    assert summary["status"] == "diverged" and "diverged" in summary["message"]
    state = output.load_state(tmp_path / "state.h5")
    assert state["step"] == 0 and np.allclose(state["x"], tm.beam((4, 2, 2)).nodes)  # the rest state: nothing converged
    res = output.read_results(tmp_path / "results.h5")
    assert res["status"] == "diverged" and res["message"] == summary["message"] and res["times"].tolist() == [0.0]
    assert (tmp_path / "frames.xdmf").exists()  # the frames so far


def test_ctrl_c_stops_with_the_frames_so_far(tmp_path, monkeypatch):
    def interrupt(self, n=1, **postfix):
        raise KeyboardInterrupt

    monkeypatch.setattr(output.Progress, "update", interrupt)  # Ctrl-C right after the first load step
    summary = sc.run_scene(sc.load_scene(BEAM, ["solver.load_steps=2"]), tmp_path, progress=False)
    assert summary["status"] == "interrupted" and summary["frames"] == 2
    res = output.read_results(tmp_path / "results.h5")
    assert res["status"] == "interrupted" and np.allclose(res["times"], [0.0, 0.5])
    state = output.load_state(tmp_path / "state.h5")
    assert state["step"] == 1 and np.allclose(state["x"], res["positions"][-1])


def test_implicit_dynamics_runs(tmp_path):
    summary = sc.run_scene(sc.builtin("beam_dynamics", SMALL["beam_dynamics"] + ["output.xdmf=false", "output.plot=false"]), tmp_path, progress=False)
    res = output.read_results(tmp_path / "results.h5")
    assert summary["status"] == "completed" and res["times"].shape == (4,)
    tip = res["outputs"]["tip_deflection"]
    assert tip[0] == 0.0 and np.all(np.diff(tip) < 0)  # falling from rest


# ----------------------------------------------------------------------------------------
# command line
def test_cli_run_scenes_and_errors(tmp_path, capsys):
    assert main(["run", "beam_sag", "--out", str(tmp_path / "a"), "--no-progress"] + sum((["--set", s] for s in SMALL["beam_sag"]), [])) == 0
    out = capsys.readouterr().out
    assert "beam_sag: completed" in out and "tip_deflection" in out and (tmp_path / "a" / "results.h5").exists()
    assert main(["scenes"]) == 0 and "slab_indentation" in capsys.readouterr().out
    assert main(["run", "no_such_scene"]) == 2 and "unknown built-in scene" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text(BEAM.replace("nu = 0.45", "nu = 0.5"))
    assert main(["run", str(bad), "--out", str(tmp_path / "b")]) == 2
    assert "body[0].material.nu must be in (-1, 0.5)" in capsys.readouterr().err
    div = sum((["--set", o] for o in DIVERGE), [])
    bad.write_text(BEAM)
    assert main(["run", str(bad), "--out", str(tmp_path / "c"), "--no-progress"] + div) == 3
    assert "diverged" in capsys.readouterr().err


def test_cli_demo(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "slab_indentation: completed" in out and "peak tool force" in out and "results.h5" in out
    assert (tmp_path / "frames.xdmf").exists() and (tmp_path / "results.h5").exists()
