"""The precision choice is explicit: importing tissuejax enables float64 unless TISSUEJAX_X64=0,
and a float32 body stays float32."""

import os
import subprocess
import sys

import numpy as np

_CODE = "import tissuejax, jax, jax.numpy as jnp; print(jax.config.jax_enable_x64, jnp.asarray(1.0).dtype)"


def _run(env_value):
    env = dict(os.environ)
    env.pop("TISSUEJAX_X64", None)
    if env_value is not None:
        env["TISSUEJAX_X64"] = env_value
    out = subprocess.run([sys.executable, "-c", _CODE], env=env, capture_output=True, text=True, check=True)
    return out.stdout.split()


def test_import_enables_float64_by_default():
    assert _run(None) == ["True", "float64"]


def test_env_var_keeps_float32():
    assert _run("0") == ["False", "float32"]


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
