"""`tissuejax check FILE`: validates scenes, haptic scenes and sweeps without running them."""

import json

from tissuejax import cli

BOX = """[scene]
name = "tiny"
[[body]]
name = "b"
mesh = { generator = "box", nx = 2, ny = 2, nz = 2 }
material = { E = 1e3, nu = 0.3, rho = 1000.0 }
[[constraint]]
type = "fixed"
nodes = "NODES"
"""


def _check(capsys, *argv):
    code = cli.main(["check", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_builtin_files_of_every_kind_are_valid(capsys):
    for name, kind in (("beam_sag", "scene"), ("thigh_exam", "haptic scene"), ("slab_materials", "sweep")):
        code, out, _ = _check(capsys, name, "--json")
        assert code == 0
        assert json.loads(out)["kind"] == kind and json.loads(out)["name"] == name


def test_errors_are_exit_2_with_the_key_path(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(BOX.replace("NODES", "zmin").replace("rho = 1000.0", "rho = 1000.0, Young = 3"))
    code, _, err = _check(capsys, str(f))
    assert code == 2 and "body[0].material" in err and "Young" in err
    code, _, err = _check(capsys, str(tmp_path / "missing.toml"))
    assert code == 2 and "not found" in err
    code, _, err = _check(capsys, "beam_sa")
    assert code == 2 and "did you mean 'beam_sag'" in err


def test_build_checks_what_needs_the_mesh(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text(BOX.replace("NODES", "top_side"))
    assert _check(capsys, str(f))[0] == 0  # the file is well-formed ...
    code, _, err = _check(capsys, str(f), "--build")  # ... but the mesh has no such node set
    assert code == 2 and "unknown node set 'top_side'" in err and "zmin" in err
    f.write_text(BOX.replace("NODES", "zmin"))
    code, out, _ = _check(capsys, str(f), "--build", "--set", "body.0.material.E=2e3")
    assert code == 0 and "built" in out
