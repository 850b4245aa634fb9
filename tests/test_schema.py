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


def _validator(kind):
    js = s.json_schema(kind)
    jsonschema.Draft202012Validator.check_schema(js)
    return jsonschema.Draft202012Validator(js)


@pytest.fixture(scope="module")
def validator():
    return _validator("scene")


def _raw(name):
    return tomllib.loads(sc.builtin_path(name).read_text())


def _same(a, b):
    return dataclasses.replace(a, text="", base_dir=".") == dataclasses.replace(b, text="", base_dir=".")


@pytest.mark.parametrize("name", sc.list_builtin())
def test_every_shipped_scene_meets_the_json_schema(validator, name):
    errors = sorted(validator.iter_errors(_raw(name)), key=str)
    assert not errors, [e.message for e in errors]


def test_haptic_sweep_and_geometry_files_meet_their_json_schemas(tmp_path):
    from tissuejax import batch, recording
    from tissuejax.haptics import config as hcfg

    haptic, sweep, geometry = _validator("haptic"), _validator("sweep"), _validator("geometry")
    for name in hcfg.list_builtin():
        raw = tomllib.loads(hcfg.builtin_path(name).read_text())
        assert not list(haptic.iter_errors(raw)), name
        bad = sc.apply_overrides(raw, ["loop.haptic_rate=50"])  # below the 100 Hz floor
        assert list(haptic.iter_errors(bad))
        with pytest.raises(sc.SceneError, match=r"loop.haptic_rate must be in \[100, 10000\], got 50"):
            s.validate(bad, hcfg.schema.HapticFile)
    for name in batch.builtin_sweeps():
        raw = tomllib.loads(batch.builtin_sweep_path(name).read_text())
        assert not list(sweep.iter_errors(raw)), name
        assert list(sweep.iter_errors(sc.apply_overrides(raw, ["sweep.mode=grdi"])))
    geom = {
        "protocol": "indentation",
        "probe": {"kind": "sphere", "radius": 0.005},
        "specimen": {"generator": "box", "nx": 2, "ny": 2, "nz": 2},
        "site": {"contact_point": [0.5, 0.5, 1.0], "direction": [0, 0, -1]},
        "units": {"displacement": "mm", "force": "mN"},
    }
    assert not list(geometry.iter_errors(geom))
    assert list(geometry.iter_errors(geom | {"units": {"force": "Newton"}}))
    (tmp_path / "g.toml").write_text(s.to_toml(geom | {"units": {"force": "Newton"}}))
    with pytest.raises(recording.RecordingError, match=r"units.force must be one of .*'N'"):
        recording.geometry_from_toml(tmp_path / "g.toml")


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
        output=s.Output(
            probes=[
                s.MeanDisplacement(name="tip_deflection", nodes="tip", component="z"),
                s.Reaction(name="clamp_reaction", nodes="clamp", component="z"),
            ]
        ),
    )
    assert _same(sc.load_scene(built), sc.builtin("beam_sag"))
    again = sc.load_scene(built.to_toml())  # the TOML it writes reads back to the same scene
    assert _same(again, sc.builtin("beam_sag"))
    assert sc.load_scene(built, ["body.0.mesh.res=base"]).bodies[0].mesh.kwargs == {"res": "base"}


@pytest.mark.parametrize("name", sc.list_builtin())
def test_every_shipped_scene_survives_the_round_trip_through_to_toml(name):
    from tissuejax.lem import schema as lem_schema

    model = s.SceneFile if name in FEM_BUILTINS else lem_schema.LEMSceneFile
    scene = sc.builtin(name)
    m = s.validate(_raw(name), model)
    assert _same(sc.load_scene(m.to_toml()), scene)
    assert s.validate(tomllib.loads(m.to_toml()), model) == m


def test_long_element_tables_keep_their_own_rules():
    from tissuejax.lem import schema as lem_schema

    raw = _raw("lem_liver")
    with pytest.raises(sc.SceneError, match=r"tool\[0\].contact: a long-element body imposes the contact displacements"):
        s.validate(sc.apply_overrides(raw, ["tool.0.contact={stiffness = 1.0}"]), lem_schema.LEMSceneFile)
    with pytest.raises(sc.SceneError, match=r"body\[0\].lem.support is only used with mode = \"anchored\""):
        sc.load_scene(sc.builtin_path("lem_liver"), ["body.0.lem.mode=two_ended", "body.0.lem.support=-z"])
    with pytest.raises(sc.SceneError, match=r"unknown key 'body\[0\].lem.spcing'; did you mean 'spacing'\?"):
        sc.load_scene(sc.builtin_path("lem_liver"), ["body.0.lem.spcing=0.01"])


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
    assert printed["title"] == "tissuejax scene file" and {"SceneFile", "LEMSceneFile"} <= set(printed["$defs"])
    out = tmp_path / "scene.schema.json"
    assert cli.main(["schema", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {out}"
    assert json.loads(out.read_text()) == printed
    assert [p.name for p in tmp_path.iterdir()] == ["scene.schema.json"]  # no temporary left
    assert cli.main(["schema", "sweep"]) == 0 and json.loads(capsys.readouterr().out)["title"] == "tissuejax sweep file"
    assert cli.main(["schema", "swep"]) == 2 and "did you mean 'sweep'?" in capsys.readouterr().err


def test_solver_tables_map_one_to_one_onto_the_option_classes():
    import dataclasses as dc

    from tissuejax.solvers import options as so

    for name, table in s.LINEAR_TABLES.items():
        fields = {f.name for f in dc.fields(so.LINEAR_SOLVERS[name])}
        assert set(s.keys_of(table)) - {"type"} == fields - ({"rtol", "forcing"} if name == "direct" else set()), name
    assert set(s.keys_of(s.LaggedFactorTable)) - {"type"} == {f.name for f in dc.fields(so.LaggedFactor)}
    nested = sc.builtin("beam_sag", ['solver.linear={type = "cg", rtol = 1e-5, maxiter = 200, precond = {type = "lu", refresh_iters = 12, corotate = false}}'])
    flat = sc.builtin("beam_sag", ['solver.linear="cg"', "solver.lin_rtol=1e-5", "solver.lin_maxiter=200", 'solver.precond="lu"', "solver.lu_refresh_iters=12", "solver.lu_corotate=false"])
    assert nested.solver.newton == flat.solver.newton
    assert nested.solver.newton.linear == so.CG(precond=so.LaggedFactor(refresh_iters=12, corotate=False), rtol=1e-5, maxiter=200)
    with pytest.raises(sc.SceneError, match=r"solver.lin_rtol: with a linear = \{type = ...\} table"):
        sc.builtin("beam_sag", ['solver.linear={type = "sor"}', "solver.lin_rtol=1e-3"])
    with pytest.raises(sc.SceneError, match=r"solver.linear.omega must be in \(0, 2\), got 2.5"):
        sc.builtin("beam_sag", ['solver.linear={type = "sor", omega = 2.5}'])
