"""The scene schema (tissuejax.scene.schema): pydantic models that validate scene files, build
scenes in Python and emit a JSON Schema.  The emitted schema is checked with an independent
validator (the ``jsonschema`` package) against the shipped scenes and against broken ones."""

import dataclasses
import json
import math
import tomllib

import jsonschema
import pytest

from tissuejax import cli
from tissuejax import scene as sc
from tissuejax.scene import schema as s

FEM_BUILTINS = [n for n in sc.list_builtin() if 'model = "lem"' not in sc.builtin_path(n).read_text()]


@pytest.fixture(scope="module")
def validator():
    js = s.json_schema()
    jsonschema.Draft202012Validator.check_schema(js)
    return jsonschema.Draft202012Validator(js)


def _raw(name):
    return tomllib.loads(sc.builtin_path(name).read_text())


def _same(a, b):
    return dataclasses.replace(a, text="", base_dir=".") == dataclasses.replace(b, text="", base_dir=".")


@pytest.mark.parametrize("name", FEM_BUILTINS)
def test_every_shipped_scene_meets_the_json_schema(validator, name):
    errors = sorted(validator.iter_errors(_raw(name)), key=str)
    assert not errors, [e.message for e in errors]


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("body.0.material.nu=0.7", "body[0].material.nu must be in (-1, 0.5), got 0.7"),
        ("body.0.material.Young=1", "unknown key 'body[0].material.Young'"),
        ("body.0.law=hooke", "body[0].law must be one of"),
        ("solver.max_iter=0", "solver.max_iter must be >= 1"),
        ("gravity.g=[0, -9.81]", "gravity.g must be a list of 3 numbers"),
        ("constraint.0.type=fix", "constraint[0].type must be one of 'fixed', 'displacement'"),
        ("output.probes.0.component=w", "output.probes[0].component must be one of"),
        ("body.0.mesh.res=r3", "body[0].mesh.res must be one of 'base', 'r2', 'r4'"),
    ],
)
def test_the_json_schema_and_the_validator_refuse_the_same_files(validator, override, fragment):
    raw = sc.apply_overrides(_raw("beam_sag"), [override])
    assert list(validator.iter_errors(raw)), f"the JSON Schema accepts {override}"
    with pytest.raises(sc.SceneError) as info:
        s.validate(raw)
    assert fragment in str(info.value)


def test_one_error_lists_every_problem_each_with_its_path():
    raw = sc.apply_overrides(_raw("beam_sag"), ["body.0.material.nu=0.7", "solver.max_iter=0", "output.every=0"])
    with pytest.raises(sc.SceneError) as info:
        s.validate(raw)
    lines = str(info.value).splitlines()
    assert lines[0] == "body[0].material.nu must be in (-1, 0.5), got 0.7" and lines[1] == "(2 more problems:)"
    assert "  solver.max_iter must be >= 1, got 0" in lines and "  output.every must be >= 1, got 0" in lines


def test_python_builder_gives_the_shipped_beam_scene():
    built = s.SceneFile(
        scene=s.SceneTable(name="beam_sag", description=sc.builtin("beam_sag").info.description),
        body=[s.FEMBody(name="beam", mesh=s.BeamMesh(res="r2"), material=s.Material(E=50e3, nu=0.45, rho=1000.0))],
        constraint=[s.Fixed(nodes="clamp")],
        gravity=s.Gravity(g=(0.0, 0.0, -9.81)),
        solver=s.Static(linear="direct", project=False, rtol=1e-8, max_iter=30),
        output=s.Output(probes=[
            s.MeanDisplacement(name="tip_deflection", nodes="tip", component="z"),
            s.Reaction(name="clamp_reaction", nodes="clamp", component="z"),
        ]),
    )
    assert _same(sc.load_scene(built), sc.builtin("beam_sag"))
    again = sc.load_scene(built.to_toml())  # the TOML it writes reads back to the same scene
    assert _same(again, sc.builtin("beam_sag"))
    assert sc.load_scene(built, ["body.0.mesh.res=base"]).bodies[0].mesh.kwargs == {"res": "base"}


@pytest.mark.parametrize("name", FEM_BUILTINS)
def test_every_shipped_scene_survives_the_round_trip_through_to_toml(name):
    scene = sc.builtin(name)
    m = s.validate(_raw(name))
    assert _same(sc.load_scene(m.to_toml()), scene)
    assert s.validate(tomllib.loads(m.to_toml())) == m


def test_python_builder_refuses_bad_values_naming_the_class_and_key():
    with pytest.raises(sc.SceneError, match=r"Material.nu must be in \(-1, 0.5\), got 0.7"):
        s.Material(E=1e3, nu=0.7, rho=1.0)
    with pytest.raises(sc.SceneError, match=r"unknown key 'Sphere.radis'; did you mean 'radius'\?"):
        s.Sphere(radis=0.01, contact=s.Contact(stiffness=1.0), trajectory=s.Constant(position=(0, 0, 0)))
    with pytest.raises(sc.SceneError, match="SpringBody.springs.dmax is required"):
        s.SpringBody(law="hyperbolic", mesh=s.BoxMesh(nx=1, ny=1, nz=1), material=s.Material(rho=1.0), springs=s.Springs(k=1.0))
    with pytest.raises(sc.SceneError, match="min .* must be <= max"):
        s.Box(min=(0, 0, 1), max=(1, 1, 0))
    box = s.Box(max=(1.0, 1.0, 0.0))
    assert box.min == (-math.inf,) * 3  # open sides stay open (TOML writes them as -inf)


def test_solver_keys_follow_the_scene_kind():
    base = _raw("beam_sag")
    with pytest.raises(sc.SceneError, match="unknown key 'solver.n_steps'"):
        s.validate(sc.apply_overrides(base, ["solver.n_steps=3"]))
    with pytest.raises(sc.SceneError, match="does not fit scene.kind = 'static'"):
        s.validate(sc.apply_overrides(base, ["solver.type=implicit"]))
    quasi = s.validate(sc.apply_overrides(base, ["scene.kind=quasistatic", "solver.n_steps=3"]))
    assert isinstance(quasi.solver, s.Static) and quasi.solver.n_steps == 3
    dyn = s.validate(sc.apply_overrides({k: v for k, v in base.items() if k != "solver"}, ["scene.kind=dynamic"]))
    assert isinstance(dyn.solver, s.Implicit)  # the kind's default solver


def test_cli_schema_prints_and_writes_the_schema(tmp_path, capsys):
    assert cli.main(["schema"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["title"] == "tissuejax scene" and "body" in printed["required"]
    out = tmp_path / "scene.schema.json"
    assert cli.main(["schema", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == printed
    assert [p.name for p in tmp_path.iterdir()] == ["scene.schema.json"]  # no temporary left
