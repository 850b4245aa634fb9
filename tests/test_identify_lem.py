"""Identification with the Long Element Method (tissuejax.identify.lem_model.LEMModel).

Default run (fast, one compiled residual/Jacobian shared by the tests): LEM elasticities at two
thigh sites and the surface-tension coefficient recovered from noise-free data made by the same
LEM model (< 0.5 % error), the loss gradient (Jᵀr from forward-mode products through the LEM
solves) against central finite differences, the probe as the LEM tools (box face of the
echographic probe), per-region E by point location, and the clear ModelErrors for bad options.

Slow (``-m slow``): reverse-mode gradient = Jᵀr; homogeneous E and tension of a block indented
by a sphere (a generic specimen, "mesh" mode) from noise-free (< 0.5 %) and 2 %-noise data
(within two reported standard errors); the contact candidate bound (no end left inside the
tool, active set converged); platen compression of a cylinder; ``tissuejax fit --model lem`` on
a user CSV.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from tissuejax.identify import recording as R
from tissuejax import identify as I
from tissuejax.identify import lem_model as LM
from tissuejax.identify import models as M
from tissuejax.identify import synthetic as SY


def thigh_skeleton(n_sites=2, probe=None, depth=0.005):
    """A 2-site thigh recording (zero forces), one loading speed (static LEM, no Prony terms)."""
    return SY.thigh_recording(n_sites, depth=depth, speeds=(("slow", 0.005),), hold=0.2, rate_hz=10, probe=probe or R.Probe("sphere", radius=0.010))


def same_model_data(model, rec, truth):
    """Forces of ``model`` at ``truth`` through the compiled residual (σ = 1, zero data: r = F̂)."""
    prob = I.Problem(model, I.pack(rec, sigma=1.0))
    r = prob.residual_and_jacobian(M.to_unconstrained(model.params, truth))[0]
    F = r.reshape(len(rec.sites), -1)
    return SY.with_forces(rec, [[F[k]] for k in range(len(rec.sites))], ground_truth={"params": truth}, force_std=0.01), prob


@pytest.fixture(scope="module")
def thigh():
    rec = thigh_skeleton()
    model = I.make_model("lem", rec, E_mode="sites", spacing=0.0025, n_depths=8, E_init=10e3, tension=20.0, sector={"half_angle_deg": 20.0, "half_length": 0.02})
    truth = {"E_tissue[site00]": 18e3, "E_tissue[site01]": 11e3, "tension": 25.0}
    data, prob = same_model_data(model, rec, truth)
    return model, data, truth, prob


def test_recovers_lem_elasticities_and_tension_from_same_model_data(thigh):
    """Noise-free data from the same LEM (sphere probe at two thigh sites; E per site
    interpolated in angle, uniform k_T): LM from a start 30–60 % off lands within 0.5 %."""
    model, data, truth, _ = thigh
    assert model.settings()["mode"] == "sector" and model.viscosity == "none"
    F = data.sites[0].trials[0].force
    assert F.max() > 0.05 and F[0] == 0.0  # load, hold, unload
    start = {"E_tissue[site00]": 9e3, "E_tissue[site01]": 16e3, "tension": 40.0}
    res = I.fit(data, model, init=start, progress=False, max_iter=60)
    for k, v in truth.items():
        assert res.values[k] == pytest.approx(v, rel=5e-3), k
    assert res.info["cost"] < 1e-10


def test_loss_gradient_matches_central_differences(thigh):
    """∇(½‖r‖²) = Jᵀr with J = ∂r/∂z by forward-mode products through the LEM solves (the
    solve's implicit-function custom_jvp), against central differences of the loss."""
    model, data, truth, _ = thigh
    prob = I.Problem(model, I.pack(data, sigma=0.01))
    z = M.to_unconstrained(model.params, {"E_tissue[site00]": 14e3, "E_tissue[site01]": 13e3, "tension": 31.0})
    r, J = prob.residual_and_jacobian(z)
    g = J.T @ r
    assert np.all(np.abs(g) > 0)
    for i in range(len(z)):
        h = 1e-4
        e = np.zeros_like(z)
        e[i] = h
        fp = 0.5 * np.sum(prob.residual_and_jacobian(z + e)[0] ** 2)
        fm = 0.5 * np.sum(prob.residual_and_jacobian(z - e)[0] ** 2)
        assert g[i] == pytest.approx((fp - fm) / (2 * h), rel=1e-5), model.params[i].name


def test_lem_tools_and_settings():
    """The echographic probe is a box punch with the probe face (W across, L along the axis);
    its edges fall between rays, so every rotated site gets the same contact set."""
    probe = R.Probe("echographic", width=0.012, length=0.040)
    tl = LM.lem_tool(probe, jnp.array([0.075, 0.0, 0.0]), jnp.array([-1.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0]), jnp.asarray(0.002), 0.02)
    np.testing.assert_allclose(np.asarray(tl.half_extents), [0.01, 0.020, 0.006])
    np.testing.assert_allclose(np.asarray(tl.center), [0.075 - 0.002 + 0.01, 0.0, 0.0])
    # the face plane is at x = 0.073 (2 mm into the skin): inside just behind it, outside in front
    sd = np.asarray(tl.signed_distance(jnp.array([[0.0731, 0.0, 0.0], [0.0729, 0.0, 0.0], [0.0731, 0.0059, 0.0199]])))
    assert sd[0] < 0 < sd[1] and sd[2] < 0
    rec = thigh_skeleton(4, probe=probe, depth=0.004)
    m = I.make_model("lem", rec, spacing=0.004, n_depths=3, E_init=1e4)
    st = m.settings()
    assert "box punch" in st["probe_tool"] and st["max_contacts"] == 3 * 10  # 12/4 columns across × 40/4 along
    assert st["spacing"] == pytest.approx(0.004) and st["families"] == "x" and st["support"] == "-x"
    assert [q.name for q in m.params] == ["E_tissue", "tension"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"E_mode": "bogus"}, "E_mode must be one of"),
        ({"E_mode": "regions"}, "one region"),
        ({"families": "xyz"}, "one family of elements"),
        ({"spacing": -1.0}, "spacing must be a positive length"),
        ({"prony": -1}, "prony must be an integer"),
        ({"n_depths": 1}, "n_depths must be an integer"),
        ({"sector": {"half_angle": 30}}, r"unknown sector option\(s\) \['half_angle'\]"),
        ({"max_elements": 10}, "max_elements = 10"),
        ({"tension": 0.0}, "tension must be a positive"),
        ({"min_alignment": 1.5}, "min_alignment must lie in"),
    ],
)
def test_bad_options_raise_model_error(kwargs, match):
    rec = thigh_skeleton()
    with pytest.raises(M.ModelError, match=match):
        I.make_model("lem", rec, **{"spacing": 0.006, "E_init": 1e4, **kwargs})


def block_recording(probe=None, direction=(0.0, 0.0, -1.0), depth=0.003, n=9, protocol="indentation", specimen=None, site_point=None):
    t = np.linspace(0.0, 1.0, n)
    tr = R.Trial("ramp", t, depth * t, np.zeros_like(t), label="ramp")
    cp = np.array(site_point if site_point is not None else [0.02, 0.02, 0.02])
    site = R.Site("s0", cp, np.asarray(direction, float), np.array([1.0, 0.0, 0.0]), (tr,))
    sp = specimen or R.Specimen(generator="box", args={"nx": 2, "ny": 2, "nz": 2, "size": [0.04, 0.04, 0.02]})
    return R.Recording(protocol, probe or R.Probe("sphere", radius=0.008), sp, (site,), synthetic=True, force_std=0.01)


def test_bad_recordings_for_the_lem_raise_model_error():
    with pytest.raises(M.ModelError, match="must be ±x, ±y or ±z"):
        I.make_model("lem", block_recording(direction=(0.0, 0.6, -0.8)), E_init=1e4)
    with pytest.raises(M.ModelError, match="E_mode='sites' interpolates E in angle"):
        I.make_model("lem", block_recording(), E_mode="sites", E_init=1e4)
    with pytest.raises(M.ModelError, match="must include the pressing axis"):
        I.make_model("lem", block_recording(), families="x", E_init=1e4)
    with pytest.raises(M.ModelError, match="reaches no long element"):  # the probe hovers 3 cm above the block
        I.make_model("lem", block_recording(site_point=[0.02, 0.02, 0.05]), spacing=0.004, E_init=1e4)
    cyl = R.Specimen(generator="cylinder", args={"radius": 0.02, "height": 0.02, "n_xy": 4, "n_z": 2})
    rec = block_recording(R.Probe("platen"), protocol="platen_compression", specimen=cyl, site_point=[0.0, 0.0, 0.02])
    with pytest.raises(M.ModelError, match="needs at least two element families"):
        I.make_model("lem", rec, families="z", E_init=1e4)


def test_regions_mode_assigns_each_element_the_region_of_its_midpoint():
    """E_mode='regions' on a two-layer slab (three families: the x/y elements lie in one layer
    each): an element takes the region of the tetrahedron containing its midpoint."""
    sp = R.Specimen(generator="layered_slab", args={"size_xy": [0.04, 0.04], "layers": [["deep", 0.012, 3], ["top", 0.008, 2]], "n_xy": [4, 4]})
    m = I.make_model("lem", block_recording(specimen=sp), E_mode="regions", families="xyz", spacing=0.004, E_init=1e4)
    assert [q.name for q in m.params] == ["E_deep", "E_top", "tension"] and m.settings()["families"] == "xyz"
    E = np.asarray(m.element_E({"E_deep": 1.0, "E_top": 2.0}))
    z = np.asarray(m.body.midpoint)[:, 2]
    assert np.all(E[z < 0.012 - 1e-9] == 1.0) and np.all(E[z > 0.012 + 1e-9] == 2.0)
    assert np.sum(E == 1.0) > 0 and np.sum(E == 2.0) > 0


# ------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_reverse_mode_gradient_equals_forward_mode(thigh):
    """The adjoint gradient (Adam / L-BFGS path: transpose of the LEM solve's tangent map) = Jᵀr."""
    model, data, _, _ = thigh
    prob = I.Problem(model, I.pack(data, sigma=0.01))
    z = M.to_unconstrained(model.params, {"E_tissue[site00]": 14e3, "E_tissue[site01]": 13e3, "tension": 31.0})
    f0, g = prob.value_and_grad(z)
    r, J = prob.residual_and_jacobian(z)
    assert f0 == pytest.approx(0.5 * float(r @ r), rel=1e-10)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-8)


@pytest.mark.slow
def test_block_indented_by_a_sphere_noise_free_and_noisy():
    """A generic specimen (box mesh, anchored columns on its base, sphere from above):
    homogeneous E and k_T from noise-free data (< 0.5 %) and data with white noise of 2 % of the
    peak force (within 2 reported SE);
    the contact candidate bound holds (no end inside the tool outside the contact set)."""
    rec = block_recording(n=41)
    model = I.make_model("lem", rec, spacing=0.002, n_depths=10)
    st = model.settings()
    assert st["mode"] == "mesh" and st["support"] == "-z" and [q.name for q in model.params] == ["E", "tension"]
    truth = {"E": 12e3, "tension": 8.0}
    data, prob = same_model_data(model, rec, truth)
    dg = model.diagnostics(truth)
    assert np.all(dg["converged"]) and np.all(dg["max_penetration"] == 0.0) and dg["n_contacts"][0, -1] > dg["n_contacts"][0, 0] > 0
    res = I.fit(data, model, init={"E": 6e3, "tension": 20.0}, progress=False, max_iter=60)
    for k, v in truth.items():
        assert res.values[k] == pytest.approx(v, rel=5e-3), k
    F = np.asarray(data.sites[0].trials[0].force)
    rng = np.random.default_rng(5)
    sig = 0.02 * float(F.max())  # white noise of 2 % of the peak force
    noisy = SY.with_forces(data, [[F + sig * rng.standard_normal(F.shape)]], force_std=sig)
    res2 = I.fit(noisy, model, init={"E": 6e3, "tension": 20.0}, progress=False, max_iter=60)
    from tissuejax.identify import report

    s = report.summarize(res2)
    for p in s["parameters"]:
        assert p["se"] is not None and abs(p["value"] - p["truth"]) <= 2 * p["se"], p  # (None: left at a bound)


@pytest.mark.slow
def test_platen_compression_of_a_cylinder():
    """Platens normal to z: all top columns in contact, x/y families bulge; E recovered with the
    tension held (a fixed contact set gives F = δ K(E, k_T): one combination only)."""
    cyl = R.Specimen(generator="cylinder", args={"radius": 0.02, "height": 0.02, "n_xy": 4, "n_z": 2})
    rec = block_recording(R.Probe("platen"), protocol="platen_compression", specimen=cyl, site_point=[0.0, 0.0, 0.02], depth=0.001, n=6)
    model = I.make_model("lem", rec, fit_tension=False, tension=20.0, n_depths=4)
    st = model.settings()
    assert st["mode"] == "platen" and st["families"] == "xyz" and st["max_contacts"] > 50
    data, _ = same_model_data(model, rec, {"E": 30e3})
    F = np.asarray(data.sites[0].trials[0].force)
    np.testing.assert_allclose(np.diff(F[1:]) / np.diff(rec.sites[0].trials[0].displacement[1:]), F[-1] / 0.001, rtol=1e-8)  # linear
    res = I.fit(data, model, init={"E": 10e3}, progress=False)
    assert res.values["E"] == pytest.approx(30e3, rel=5e-3)


@pytest.mark.slow
def test_cli_fit_lem_on_a_csv(tmp_path):
    """`tissuejax fit --model lem --data FILE.csv --geometry geom.toml` writes
    the report; the recovered E matches the LEM that made the table."""
    rec = block_recording(n=11)
    model = I.make_model("lem", rec, spacing=0.002, n_depths=8)
    data, _ = same_model_data(model, rec, {"E": 15e3, "tension": 10.0})
    tr = data.sites[0].trials[0]
    csv = tmp_path / "indent.csv"
    rows = "\n".join(f"{t:.6f},{1e3 * d:.9f},{f:.9f}" for t, d, f in zip(tr.time, tr.displacement, tr.force))
    csv.write_text("Time (s),Depth (mm),Load (N)\n" + rows + "\n")
    from tissuejax import cli

    out = tmp_path / "out"
    geom = tmp_path / "geom.toml"
    geom.write_text(
        'protocol = "indentation"\n[probe]\nkind = "sphere"\nradius = 0.008\n[specimen]\ngenerator = "box"\nnx = 2\nny = 2\nnz = 2\n'
        "size = [0.04, 0.04, 0.02]\n[site]\ncontact_point = [0.02, 0.02, 0.02]\ndirection = [0, 0, -1]\n"
    )
    rc = cli.main(
        [
            "fit",
            "--model",
            "lem",
            "--data",
            str(csv),
            "--geometry",
            str(geom),
            "--set",
            "spacing=0.002",
            "--set",
            "n_depths=8",
            "--init",
            "E=8000",
            "--init",
            "tension=20",
            "--out",
            str(out),
            "--no-progress",
            "--no-plot",
        ]
    )
    assert rc == 0
    rep = json.loads((out / "fit.json").read_text())
    vals = {p["name"]: p["value"] for p in rep["parameters"]}
    assert vals["E"] == pytest.approx(15e3, rel=5e-3) and vals["tension"] == pytest.approx(10.0, rel=5e-3)
    assert rep["model"]["model"] == "lem" and rep["model"]["mode"] == "mesh"
