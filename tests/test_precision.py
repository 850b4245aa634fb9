"""The precision choice is explicit: importing tissuejax changes no JAX setting,
``tissuejax.enable_x64()`` (or JAX_ENABLE_X64=1) switches float64 on, the ``tissuejax`` command
does so unless TISSUEJAX_X64=0, float64-only code says so when it is off, and a float32 body
stays float32."""

import os
import subprocess
import sys

import numpy as np
import pytest

_REPORT = "import jax, jax.numpy as jnp; print(jax.config.jax_enable_x64, jnp.asarray(1.0).dtype)"


def _python(code: str, **env_values: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("TISSUEJAX_X64", "JAX_ENABLE_X64")}
    env.update(env_values)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)


def test_import_changes_no_jax_setting():
    out = _python("import tissuejax; " + _REPORT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "float32"]


def test_enable_x64_and_the_environment_switch_float64_on():
    assert _python("import tissuejax; tissuejax.enable_x64(); " + _REPORT).stdout.split() == ["True", "float64"]
    assert _python("import tissuejax; " + _REPORT, JAX_ENABLE_X64="1").stdout.split() == ["True", "float64"]


def test_float64_code_says_so_when_float64_is_off():
    code = (
        "import tissuejax as tj\n"
        "try:\n    tj.build(tj.builtin('beam_sag', ['body.0.mesh.res=base']))\nexcept tj.SceneError as e:\n    print('SCENE', e)\n"
        "from tissuejax.studies import stability\n"
        "try:\n    stability.run_stability('quick', '/nonexistent')\nexcept tj.PrecisionError as e:\n    print('STUDY', e)\n"
        "from tissuejax import identify\n"
        "try:\n    identify.fit(None)\nexcept tj.PrecisionError as e:\n    print('FIT', e)\n"
    )
    out = _python(code)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].startswith("SCENE") and "tissuejax.enable_x64()" in lines[0] and 'dtype = "float32"' in lines[0]
    assert lines[1].startswith("STUDY") and "needs float64" in lines[1] and "tissuejax.enable_x64()" in lines[1]
    assert lines[2].startswith("FIT") and "parameter identification needs float64" in lines[2]


@pytest.mark.parametrize("value,expected", [(None, "True"), ("0", "False")])
def test_the_command_computes_in_float64_unless_told_not_to(value, expected):
    code = "from tissuejax import cli; import jax; cli.main(['scenes']); print(jax.config.jax_enable_x64)"
    out = _python(code, **({"TISSUEJAX_X64": value} if value is not None else {}))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == expected


def test_float32_body_computes_in_float32():
    import jax
    import jax.numpy as jnp

    import tissuejax as tj
    from tissuejax.models import fem

    mesh = tj.mesh.box(1, 1, 1)
    body = fem.make_body(mesh, "stable_neohookean", dtype=jnp.float32)
    p = fem.make_params(mesh, 10e3, 0.45, 1000.0)
    p = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), p)
    x = jnp.asarray(mesh.nodes * 1.01, jnp.float32)
    g = jax.grad(fem.energy)(x, body, p)
    assert g.dtype == jnp.float32
    g64 = jax.grad(fem.energy)(jnp.asarray(mesh.nodes * 1.01), fem.make_body(mesh, "stable_neohookean"), fem.make_params(mesh, 10e3, 0.45, 1000.0))
    np.testing.assert_allclose(np.asarray(g), np.asarray(g64), rtol=2e-4, atol=1e-6 * float(np.abs(g64).max()))


@pytest.mark.slow  # 7 s; a float32 body computing in float32 stays in test_float32_body_computes_in_float32
def test_every_law_stays_float32_with_a_float32_body():
    """Regression: a float64 NumPy identity inside the laws (corotational polar rotation,
    linear, StVK) used to promote float32 bodies to float64."""
    import jax
    import jax.numpy as jnp

    import tissuejax as tj
    from tissuejax.models import fem

    mesh = tj.mesh.box(1, 1, 1)
    p = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), fem.make_params(mesh, 10e3, 0.45, 1000.0))
    x = jnp.asarray(mesh.nodes * 1.01, jnp.float32)
    for law in fem.LAWS:
        body = fem.make_body(mesh, law, dtype=jnp.float32)
        assert fem.energy(x, body, p).dtype == jnp.float32, law
        assert jax.grad(fem.energy)(x, body, p).dtype == jnp.float32, law
    assert fem.polar_rotation(jnp.eye(3, dtype=jnp.float32)[None] * 1.1).dtype == jnp.float32
