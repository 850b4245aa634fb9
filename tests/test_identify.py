"""Parameter identification (tissuejax.identify, its recording module).

Default run (fast): the recording schema round trip and every validation error, CSV import of
a real Instron table (Dawood et al. 2026, CC-BY-4.0, data/phantom-compression), the QLV
recursion against a direct quadrature of the convolution integral, the angular interpolation,
and the loss gradient through the static solves against central finite differences (a small
FEM cylinder between platens).

Slow (``-m slow``): recovering known parameters from same-model data — noise-free (< 0.5 %
error) and with 2 % noise (within two reported standard errors) — for the platen FEM model and
the mass-spring thigh model, and E from the analytic Sneddon/Hertz sphere-indentation curve
on a large graded block within 3 %.
"""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import jax.numpy as jnp
import numpy as np
import pytest

import tissuejax as tj
from tissuejax.identify import recording as R
from tissuejax import identify as I
from tissuejax.identify import geometry as G
from tissuejax.identify import models as M
from tissuejax.identify import synthetic as SY
from tissuejax.identify import viscous

ROOT = Path(__file__).resolve().parents[1]
PHANTOM = ROOT / "data" / "phantom-compression" / "EF30_25T_A1.csv"  # copied from the shared data set (CC BY 4.0)


def small_recording() -> R.Recording:
    t = np.linspace(0.0, 1.0, 11)
    tr = R.Trial("trial0", t, 1e-3 * t, 2.0 * t, label="slow", speed=1e-3)
    site = R.Site("s0", np.array([0.0, 0.0, 0.01]), np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), (tr,))
    return R.Recording(
        "indentation", R.Probe("sphere", radius=0.005), R.Specimen(generator="box", args={"nx": 2, "ny": 2, "nz": 2}), (site,), description="test", force_std=0.01, provenance={"source": "unit test"}
    )


# ------------------------------------------------------------------------------------------
# recording schema
def test_recording_round_trip(tmp_path):
    rec = small_recording()
    p = R.save(rec, tmp_path / "r.h5")
    back = R.load(p)
    assert back.protocol == "indentation" and back.probe == rec.probe and back.force_std == 0.01
    np.testing.assert_allclose(back.sites[0].trials[0].force, rec.sites[0].trials[0].force)
    assert back.provenance["source"] == "unit test"


def _edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda f: f["sites/s0/trial0/displacement"].attrs.__setitem__("units", "furlong"), "unknown unit 'furlong'"),
        (lambda f: f["sites/s0/trial0/time"].__setitem__(3, 0.0), "not strictly increasing at sample"),
        (lambda f: f["sites/s0/trial0/force"].__setitem__(5, np.nan), "sample 5 is NaN"),
        (lambda f: f["sites/s0/trial0"].__delitem__("force"), "force: missing dataset"),
        (lambda f: f["sites/s0"].attrs.__setitem__("direction", [0.0, 0.0, 0.0]), "zero vector"),
        (lambda f: f.attrs.__setitem__("protocol", "poking"), "unknown protocol 'poking'"),
        (lambda f: f["probe"].attrs.__setitem__("kind", "spoon"), "unknown probe 'spoon'"),
        (lambda f: f["probe"].attrs.__delitem__("radius"), "probe.radius"),
        (lambda f: f.attrs.__setitem__("format", "something-else"), "expected 'tissuejax-recording'"),
    ],
)
def test_bad_recordings_raise_clear_errors(tmp_path, edit, match):
    p = R.save(small_recording(), tmp_path / "r.h5")
    _edit(p, edit)
    with pytest.raises(R.RecordingError, match=match):
        R.load(p)


def test_units_are_converted(tmp_path):
    p = R.save(small_recording(), tmp_path / "r.h5")

    def to_mm(f):
        d = f["sites/s0/trial0/displacement"]
        d[...] = d[()] * 1e3
        d.attrs["units"] = "mm"
        g = f["sites/s0/trial0/force"]
        g[...] = g[()] * 1e3
        g.attrs["units"] = "mN"

    _edit(p, to_mm)
    back = R.load(p)
    np.testing.assert_allclose(back.sites[0].trials[0].displacement, 1e-3 * np.linspace(0, 1, 11))
    np.testing.assert_allclose(back.sites[0].trials[0].force, 2.0 * np.linspace(0, 1, 11))


def test_csv_import_of_instron_phantom_file():
    rec = R.read_csv(PHANTOM)
    assert rec.protocol == "platen_compression" and rec.probe.kind == "platen"
    assert rec.specimen.generator == "cylinder"
    assert rec.specimen.args["radius"] == pytest.approx(0.025) and rec.specimen.args["height"] == pytest.approx(0.030)
    tr = rec.sites[0].trials[0]
    assert tr.time.size == 1202
    # last row: 120.021 s, 20.00002 mm, 374.5658 N (converted to SI)
    assert tr.time[-1] == pytest.approx(120.021)
    assert tr.displacement[-1] == pytest.approx(0.02000002)
    assert tr.force[-1] == pytest.approx(374.5658)
    # the file's own engineering-stress column equals −load / initial area: the load column was picked
    rows = np.loadtxt(PHANTOM, delimiter=",", skiprows=8)
    np.testing.assert_allclose(-1e3 * rows[:, 4] * math.pi * 0.025**2, tr.force, rtol=1e-4, atol=2e-4)
    assert rec.provenance["header_speed"] == "10.0 mm/min"
    np.testing.assert_allclose(rec.sites[0].contact_point, [0.0, 0.0, 0.03])


def test_csv_errors_name_the_problem(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("depth,force\n0.0,0.0\n0.1,1.0\n")
    with pytest.raises(R.RecordingError, match="unit of the displacement column"):
        R.read_csv(
            p, protocol="indentation", probe=R.Probe("sphere", radius=0.005), specimen=R.Specimen(generator="box", args={"nx": 2, "ny": 2, "nz": 2}), contact_point=(0, 0, 1), direction=(0, 0, -1)
        )
    p.write_text("Time (s),Load (N)\n0.0,0.0\n0.1,1.0\n")
    with pytest.raises(R.RecordingError, match=r"missing column\(s\) \['displacement'\]"):
        R.read_csv(p, protocol="indentation")
    p.write_text("Time (s),Depth (mm),Load (N)\n0.0,0.0,0.0\n0.1,,1.0\n")
    with pytest.raises(R.RecordingError, match="missing or NaN value at data row 2"):
        R.read_csv(p, protocol="indentation")
    p.write_text("Time (s),Depth (mm),Load (N)\n0.0,0.0,0.0\n0.0,0.1,1.0\n")
    with pytest.raises(R.RecordingError, match="time: not strictly increasing"):
        R.read_csv(
            p, protocol="indentation", probe=R.Probe("sphere", radius=0.005), specimen=R.Specimen(generator="box", args={"nx": 2, "ny": 2, "nz": 2}), contact_point=(0, 0, 1), direction=(0, 0, -1)
        )


def test_two_column_csv_with_geometry_toml(tmp_path):
    (tmp_path / "g.toml").write_text(
        'protocol = "indentation"\n[probe]\nkind = "sphere"\nradius = 0.005\n[specimen]\ngenerator = "box"\nnx = 2\nny = 2\nnz = 2\n'
        '[site]\ncontact_point = [0.5, 0.5, 1.0]\ndirection = [0, 0, -1]\n[units]\ndisplacement = "mm"\nforce = "mN"\n'
    )
    (tmp_path / "d.csv").write_text("0.0,0.0\n0.5,10\n1.0,30\n")
    rec = R.read_csv(tmp_path / "d.csv", **R.geometry_from_toml(tmp_path / "g.toml"))
    tr = rec.sites[0].trials[0]
    np.testing.assert_allclose(tr.displacement, [0.0, 5e-4, 1e-3])
    np.testing.assert_allclose(tr.force, [0.0, 0.01, 0.03])
    assert "sample index" in rec.provenance["time_note"]
    (tmp_path / "bad.toml").write_text('protocol = "indentation"\nprobes = 1\n')
    with pytest.raises(R.RecordingError, match=r"unknown key 'probes'; did you mean 'probe'\?"):
        R.geometry_from_toml(tmp_path / "bad.toml")


# ------------------------------------------------------------------------------------------
# building blocks
def test_qlv_recursion_matches_the_convolution_integral():
    """F(t) = ∫ G(t−s) dF_e/ds ds by quadrature on a fine grid vs the recursion on a coarse one."""
    g, tau = np.array([0.3, 0.2]), np.array([0.4, 3.0])
    t = np.linspace(0.0, 6.0, 121)
    fe = np.interp(t, [0, 0.5, 2.5, 3.0, 6.0], [0.0, 2.0, 2.0, 0.5, 0.5])  # piecewise linear in time
    dt = np.concatenate([[0.0], np.diff(t)])
    F = np.asarray(viscous.qlv(jnp.asarray(fe), jnp.asarray(dt), jnp.asarray(g), jnp.asarray(tau)))
    ts = np.linspace(0.0, 6.0, 120001)
    dfe = np.gradient(np.interp(ts, t, fe), ts)
    for k in (10, 40, 60, 80, 120):
        m = ts <= t[k]
        lag = t[k] - ts[m]
        Gk = 1.0 - g.sum() + np.sum(g * np.exp(-lag[:, None] / tau), axis=1)
        ref = np.trapezoid(Gk * dfe[m], ts[m])
        assert F[k] == pytest.approx(ref, abs=2e-4), k
    # fully relaxed hold: F → g_inf F_e
    assert F[-1] < fe[-1] and F[60] < 2.0


def test_angle_interpolation_is_periodic_and_exact_at_sites():
    sa = np.deg2rad([0.0, 90.0, 180.0, 270.0])
    W = G.angle_weights(np.deg2rad([0.0, 45.0, 315.0, 360.0, -90.0]), sa)
    np.testing.assert_allclose(W.sum(1), 1.0)
    np.testing.assert_allclose(W[0], [1, 0, 0, 0])
    np.testing.assert_allclose(W[1], [0.5, 0.5, 0, 0])
    np.testing.assert_allclose(W[2], [0.5, 0, 0, 0.5])
    np.testing.assert_allclose(W[3], [1, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(W[4], [0, 0, 0, 1], atol=1e-12)


def test_reparametrisation_round_trip():
    ps = (M.Param("a", "Pa", 10.0), M.Param("b", "1", 0.3, 0.0, 0.5, "bounded"), M.Param("c", "s", 2.0, 0.1, 10.0, "logbounded"))
    z = M.to_unconstrained(ps, {"a": 25.0, "b": 0.1, "c": 7.0})
    p = M.to_physical(ps, jnp.asarray(z))
    assert float(p["a"]) == pytest.approx(25.0) and float(p["b"]) == pytest.approx(0.1) and float(p["c"]) == pytest.approx(7.0)
    with pytest.raises(M.ModelError, match="outside its bounds"):
        M.to_unconstrained(ps, {"a": 1.0, "b": 0.7, "c": 1.0})


# ------------------------------------------------------------------------------------------
# a small FEM platen model shared by the gradient test and the slow recovery tests
def platen_recording(E=30e3, nu=0.45, n=8, noise=0.0, seed=0, depth=0.006):
    t = np.linspace(0.0, 60.0, 41)
    d = depth * t / t[-1]
    tr = R.Trial("trial0", t, d, np.zeros_like(t), label="ramp")
    site = R.Site("site0", np.array([0.0, 0.0, 0.03]), np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), (tr,))
    rec = R.Recording("platen_compression", R.Probe("platen"), R.Specimen(generator="cylinder", args={"radius": 0.025, "height": 0.03}), (site,), synthetic=True)
    model = M.FEMModel(rec, nu=nu, fit_nu=True, n_depths=n, mesh_args={"n_xy": 2, "n_z": 1})
    prob = I.Problem(model, I.pack(rec, sigma=1.0))
    z = M.to_unconstrained(model.params, {"E_default": E, "nu": nu})
    F = prob.residual_and_jacobian(z)[0]  # zero data, σ = 1: r = F̂ (the compiled function the test reuses)
    rng = np.random.default_rng(seed)
    F = F * (1.0 + noise * rng.standard_normal(F.shape)) if noise else F
    return SY.with_forces(rec, [[F]], ground_truth={"params": {"E_default": E, "nu": nu}}), model


@pytest.fixture(scope="module")
def platen():
    rec, model = platen_recording()
    return rec, model


def test_loss_gradient_matches_finite_differences(platen):
    """∇(½‖r‖²) = Jᵀr with J from forward-mode products through the static solves, against
    central finite differences of the loss (relative step 1e-4 in the unconstrained z)."""
    rec, model = platen
    prob = I.Problem(model, I.pack(rec, sigma=1.0))
    z = M.to_unconstrained(model.params, {"E_default": 24e3, "nu": 0.40})  # away from the optimum
    r, J = prob.residual_and_jacobian(z)
    g = J.T @ r
    assert np.all(np.abs(g) > 0)
    for i in range(len(z)):
        h = 1e-4
        e = np.zeros_like(z)
        e[i] = h
        fp = 0.5 * np.sum(prob.residual_and_jacobian(z + e)[0] ** 2)
        fm = 0.5 * np.sum(prob.residual_and_jacobian(z - e)[0] ** 2)
        assert g[i] == pytest.approx((fp - fm) / (2 * h), rel=2e-5), i


def test_column_groups_never_share_a_site():
    """Curtis–Powell–Reid grouping: two columns in one group have no site in common; a dense
    column (a uniform parameter) is alone; the thigh pattern (3 uniform + k_v, Δ_max at 8 sites
    on a ring, each site seeing its two neighbours) needs at most 11 of 19 directions (9 is the
    lower bound: one site's row holds 9 parameters)."""
    from tissuejax.identify.fit import column_groups

    rng = np.random.default_rng(3)
    for _ in range(20):
        dep = rng.random((6, 10)) < 0.3
        dep[:, 0] = True
        g = column_groups(dep)
        for c in np.unique(g):
            cols = np.nonzero(g == c)[0]
            assert np.all(dep[:, cols].sum(axis=1) <= 1), (dep, g)
        assert not np.any(dep[:, (g == g[0]) & (np.arange(10) > 0)])  # only empty columns join the dense one
    reach = np.zeros((8, 8), bool)
    for s in range(8):
        reach[s, [(s - 1) % 8, s, (s + 1) % 8]] = True
    dep = np.concatenate([np.ones((8, 3), bool), reach, reach], axis=1)
    g = column_groups(dep)
    assert 9 <= g.max() + 1 <= 11


@pytest.fixture(scope="module")
def small_thigh():
    rec = SY.thigh_recording(6, depth=0.005, speeds=(("slow", 0.004),), hold=0.2, rate_hz=20)
    m = I.make_model("mass-spring", rec, n_theta=10, n_z=8, n_depths=4)
    return rec, m, I.Problem(m, I.pack(rec), smooth=0.1)


@pytest.mark.slow  # 18 s; the grouped Jacobian against the dense one is also checked (slow) and loss gradients against FD in the default run
def test_grouped_warm_jacobian_matches_central_differences_and_warm_trials_equal_cold_solves(small_thigh):
    """The LM Jacobian (parameter groups, equilibria warm-started from a cold state) matches
    central differences of the cold residual column by column, prior rows included (a wrong
    unpacking of a group mixes two sites' columns: an O(1) error); a trial point's residual
    from the predicted equilibria equals cold solves to the Newton tolerance; the Jacobian at
    the trial point from its own converged equilibria is the derivative there too.  (The dense
    ``jax.jacfwd`` comparison of FEM and LEM site moduli is in the slow suite.)"""
    rec, m, prob = small_thigh
    assert prob.warm_capable and prob.jacobian_directions < len(m.params)
    z = prob.z0() + 0.1 * np.random.default_rng(0).standard_normal(len(m.params))

    def fd(z0, J):
        h = 1e-5
        for i in range(z0.size):
            e = np.zeros_like(z0)
            e[i] = h
            col = (prob.residual(z0 + e) - prob.residual(z0 - e)) / (2 * h)
            assert np.abs(J[:, i] - col).max() <= 1e-4 * np.abs(J).max() + 1e-6, m.params[i].name

    r, J, st = prob.residual_and_jacobian_warm(z)
    assert np.abs(r - prob.residual(z)).max() <= 1e-6 * np.abs(r).max()
    fd(z, J)
    dz = 0.05 * np.random.default_rng(1).standard_normal(z.size)
    rw, st2 = prob.residual_warm(z + dz, st)
    rc = prob.residual(z + dz)
    assert np.abs(rw - rc).max() <= 1e-6 * np.abs(rc).max()
    r2, J2, _ = prob.residual_and_jacobian_warm(z + dz, st2)
    fd(z + dz, J2)


@pytest.mark.slow
def test_fem_and_lem_site_moduli_grouped_jacobian_equals_dense():
    """FEM (warm-started) and LEM with a modulus per site at 6 sites: the grouped Jacobian
    (sites see their neighbours only, so E at opposite sites share a direction) equals the
    dense ``jax.jacfwd`` of the cold residual."""
    import jax

    rec = SY.thigh_recording(6, depth=0.004, speeds=(("slow", 0.004),), hold=0.2, rate_hz=10)
    fem_m = I.make_model("fem", rec, E_mode="sites", n_depths=3, prony=0, sector={"n_r": 3, "n_theta": 6, "n_z": 4, "half_angle": np.deg2rad(25.0)})
    cases = [fem_m]
    ok, _ = I.lem_available()
    if ok:
        cases.append(I.make_model("lem", rec, E_mode="sites", spacing=0.005, n_depths=3, E_init=10e3, tension=20.0, sector={"half_angle_deg": 20.0, "half_length": 0.02}))
    for m in cases:
        prob = I.Problem(m, I.pack(rec))
        assert prob.jacobian_directions < len(m.params), m.name
        z = prob.z0() + 0.2 * np.random.default_rng(2).standard_normal(len(m.params))
        if prob.warm_capable:
            r, J, _ = prob.residual_and_jacobian_warm(z)
        else:
            r, J = prob.residual_and_jacobian(z)
        Jd = np.asarray(jax.jit(jax.jacfwd(prob._fns["residual"]))(jnp.asarray(z), prob._D))
        Jd = np.concatenate([Jd[: prob._n_rows][prob._mask_idx], Jd[prob._n_rows :]])
        assert np.abs(J - Jd).max() <= 1e-7 * np.abs(Jd).max(), m.name


@pytest.mark.slow
def test_reverse_mode_gradient_matches_forward_mode_jacobian(platen):
    """The adjoint (reverse-mode) gradient used by Adam / L-BFGS equals Jᵀr."""
    rec, model = platen
    prob = I.Problem(model, I.pack(rec, sigma=1.0))
    z = M.to_unconstrained(model.params, {"E_default": 24e3, "nu": 0.40})
    f0, g = prob.value_and_grad(z)
    r, J = prob.residual_and_jacobian(z)
    assert f0 == pytest.approx(0.5 * float(r @ r), rel=1e-10)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-6)


# ------------------------------------------------------------------------------------------
def test_lm_joint_trials_take_the_same_steps_with_fewer_calls(platen):
    """LM evaluating each trial point with its Jacobian (``joint=True``, for models whose
    Jacobian costs about a forward call) takes the same accepted steps as the two-call scheme
    and makes no forward-only call; ``joint="auto"`` only switches on from the timings."""
    from tissuejax.identify.fit import levenberg_marquardt

    rec, model = platen
    z0 = M.to_unconstrained(model.params, {"E_default": 15e3, "nu": 0.3})
    runs = {}
    for joint in (False, True):
        prob = I.Problem(model, I.pack(rec, sigma=1.0))
        z, info = levenberg_marquardt(prob, z0, max_iter=30, progress=False, warm=False, joint=joint, ftol=1e-8, xtol=1e-8)
        runs[joint] = (z, info, dict(prob.calls))
    (z_a, i_a, c_a), (z_b, i_b, c_b) = runs[False], runs[True]
    assert i_b["joint_trials"] and not i_a["joint_trials"]
    # (the Jacobian call's residual equals the forward call's to round-off: compare the costs
    # on the scale of the start cost, the parameters tightly)
    assert len(i_b["history"]) == len(i_a["history"]) and i_a["history"][-1] < 1e-6 * i_a["history"][0]
    np.testing.assert_allclose(i_b["history"], i_a["history"], rtol=1e-9, atol=1e-12 * i_a["history"][0])
    np.testing.assert_allclose(z_b, z_a, rtol=1e-8, atol=1e-10)
    assert c_b["residual"] == 0 and c_a["residual"] > 0
    # one call per trial (accepted or rejected) against a forward per trial plus a Jacobian per acceptance
    assert c_b["jacobian"] == 1 + i_b["iterations"] + i_b["rejected_trials"]
    assert c_a["jacobian"] + c_a["residual"] == 1 + 2 * i_a["iterations"] + i_a["rejected_trials"]
    with pytest.raises(ValueError, match="joint must be"):
        levenberg_marquardt(I.Problem(model, I.pack(rec, sigma=1.0)), z0, joint="yes")


class _DuckProblem:
    """A duck-typed :class:`~tissuejax.identify.Problem` for the LM alone: ``params`` and a
    residual function ``res(z)``; exact Jacobian by forward mode; calls counted."""

    warm_capable = False

    def _setup(self, res):
        import jax

        self.calls = {"residual": 0, "jacobian": 0, "gradient": 0}
        self._r = jax.jit(res)
        self._J = jax.jit(jax.jacfwd(res))

    def z0(self):
        return M.to_unconstrained(self.params, {q.name: q.init for q in self.params})

    def residual(self, z):
        self.calls["residual"] += 1
        return np.asarray(self._r(jnp.asarray(z)))

    def residual_and_jacobian(self, z):
        self.calls["jacobian"] += 1
        return np.asarray(self._r(jnp.asarray(z))), np.asarray(self._J(jnp.asarray(z)))


class _LinearProblem(_DuckProblem):
    """The straight line plus a bounded step, m(t) = a t + b + g h(t) with b ≥ 0 ("log"),
    a > 0 ("log") and g ∈ (0, 0.45) ("bounded"), against data y(t)."""

    def __init__(self, y, t, h, init=(1.0, 1.0, 0.1)):
        self.params = (M.Param("a", "N/m", init[0]), M.Param("b", "N", init[1]), M.Param("g", "1", init[2], lower=0.0, upper=0.45, transform="bounded"))
        self.y, self.t, self.h = y, t, h

        def res(z):
            p = M.to_physical(self.params, z)
            return p["a"] * t + p["b"] + p["g"] * h - y

        self._setup(res)


def test_bounded_step_is_linear_in_the_transforms_bounded_coordinate():
    """u' = u (1 + Δz) for "log" (u = p/p₀), u' = u + u(1 − u) Δz for the sigmoid transforms,
    clipped to ±Z_BOUND at a bound; components not near a bound take z + Δz; the returned
    linear step is the clipped one."""
    from tissuejax.identify.fit import Z_BOUND, bounded_step

    z = np.array([-3.0, -3.0, 3.0, 2.5, 0.3])
    dz = np.array([-0.5, -1.2, 0.4, 40.0, 0.7])
    near = np.array([True, True, True, True, False])
    logistic = np.array([False, False, True, True, True])
    zn, at, dz_lin = bounded_step(z, dz, near, logistic)
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    assert zn[0] == pytest.approx(np.log(np.exp(-3.0) * 0.5), rel=1e-12)
    u = sig(3.0)
    un = u + u * (1 - u) * 0.4
    assert zn[2] == pytest.approx(np.log(un / (1 - un)), rel=1e-12)
    assert (zn[1], zn[3]) == (-Z_BOUND, Z_BOUND) and at.tolist() == [False, True, False, True, False]
    assert zn[4] == pytest.approx(1.0)
    # the linear model's step: Δz itself, or (u_bound − u)/(du/dz) where clipped at a bound
    u3 = sig(2.5)
    np.testing.assert_allclose(dz_lin, [-0.5, -1.0, 0.4, (1.0 - u3) / (u3 * (1 - u3)), 0.7], rtol=1e-12)


def test_lm_pins_parameters_whose_optimum_lies_at_a_bound():
    """The data need b < 0 and g = 0.6 > 0.45: the constrained optimum has b = 0 and g = 0.45
    (then a is the 1-D least-squares slope).  LM with ``pin_bounds`` reaches it, reports both
    pinned on the right side, with fewer calls than the plain re-parametrised LM and a cost no
    higher; the report's covariance leaves both out (closed-form SE of a)."""
    from tissuejax.identify.fit import levenberg_marquardt

    t = np.linspace(0.0, 1.0, 41)
    h = (t > 0.5).astype(float)
    y = 2.0 * t - 0.3 + 0.6 * h
    runs = {}
    for pin in (True, False):
        prob = _LinearProblem(y, t, h)
        z, info = levenberg_marquardt(
            prob, prob.z0(), max_iter=200, progress=False, warm=False, ftol=1e-15, xtol=1e-15, pin_bounds=pin
        )  # (LM stops once its model promises < 0.1 ftol of the cost: parameters exact to ~sqrt(ftol))
        runs[pin] = (z, info, sum(prob.calls.values()), M.to_physical(prob.params, z))
    z, info, calls, p = runs[True]
    assert sorted(info["pinned"]) == [("b", -1), ("g", 1)]
    a_opt = float(t @ (y - 0.45 * h) / (t @ t))
    assert float(p["a"]) == pytest.approx(a_opt, rel=1e-9)
    assert float(p["b"]) < 1e-10 and float(p["g"]) == pytest.approx(0.45, rel=1e-10)
    f_opt = 0.5 * float(np.sum((a_opt * t + 0.45 * h - y) ** 2))
    assert info["cost"] == pytest.approx(f_opt, rel=1e-9)
    z_u, info_u, calls_u, _ = runs[False]
    assert info_u["pinned"] == [] and info["cost"] <= info_u["cost"] * (1 + 1e-12)
    assert calls < calls_u
    # the report's covariance holds the pinned ones at their bound: SE of a alone, in closed
    # form s² (tᵀt)⁻¹ with s² = ‖r‖² / (n − 1) (one free parameter)
    import types

    from tissuejax.identify import report

    prob = _LinearProblem(y, t, h)
    prob.n_data = t.size
    cv = report._covariance(types.SimpleNamespace(problem=prob, info=info, z=z))
    assert cv["free"].tolist() == [True, False, False] and np.isnan(cv["se"][1:]).all()
    s2 = 2.0 * f_opt / (t.size - 1)
    assert cv["se"][0] == pytest.approx(math.sqrt(s2 / float(t @ t)), rel=1e-6)


def test_lm_releases_a_pinned_parameter_when_the_gradient_turns_away_from_its_bound():
    """From a slope 50× too steep the first steps drive b (or g) to its lower bound, where it
    is pinned; once a has come down the data need b = 0.2 and g = 0.3 inside their bounds: the
    KKT sign test releases the pinned one, the step in its bounded coordinate brings it back,
    and LM reaches the interior optimum in no more iterations than without pinning."""
    from tissuejax.identify.fit import levenberg_marquardt

    t = np.linspace(0.0, 1.0, 41)
    h = (t > 0.5).astype(float)
    y = 2.0 * t + 0.2 + 0.3 * h
    its = {}
    for pin in (True, False):
        prob = _LinearProblem(y, t, h, init=(100.0, 1.0, 0.05))
        z, info = levenberg_marquardt(prob, prob.z0(), max_iter=200, progress=False, warm=False, ftol=1e-14, xtol=1e-14, pin_bounds=pin)
        p = M.to_physical(prob.params, z)
        np.testing.assert_allclose([float(p["a"]), float(p["b"]), float(p["g"])], [2.0, 0.2, 0.3], rtol=1e-8)
        assert info["pinned"] == []
        its[pin] = (info["iterations"], info["releases"])
    assert its[True][1] >= 1 and its[False][1] == 0
    assert its[True][0] <= its[False][0]


class _ColumnsProblem(_DuckProblem):
    """r(z) = Σ_i p_i c_i(t) + noise(p) − y with p_i = p₀ e^{z_i} ("log") and optional
    non-smooth noise δ·sign(sin(ω p_0)) (its derivative is 0: the Jacobian does not see it)."""

    def __init__(self, y, cols, names, init, scale=False, noise=0.0):
        import jax

        self.params = tuple(M.Param(n, "1", v, scale=scale) for n, v in zip(names, init))
        C = jnp.asarray(np.stack(cols, 1))

        def res(z):
            p = M.to_physical(self.params, z)
            v = jnp.stack([p[n] for n in names])
            out = C @ v - y
            if noise:
                out = out + noise * jax.lax.stop_gradient(jnp.sign(jnp.sin(1e5 * v[0])))
            return out

        self._setup(res)


def _collinear_columns(b_true):
    """Two nearly collinear columns t and t + 0.05 t² (a, b strongly correlated: LM in
    z = ln p creeps along their curved valley) and data y = 2 t + b_true (t + 0.05 t²) + ripple."""
    t = np.linspace(0.0, 1.0, 41)
    c = t + 0.05 * t**2
    y = 2.0 * t + b_true * c + 0.01 * np.sin(17.0 * t)
    return t, c, y


def test_lm_probes_the_bound_a_creeping_parameter_runs_to():
    """The data need b < 0 (the ripple): in z the pair (a, b) walks its curved valley for ~40 iterations
    while b creeps to 0.  After three steady steps of b toward 0 LM probes the bound (the
    reduced problem with b pinned, solved by LM), adopts it, and ends at the constrained
    optimum b = 0, a = tᵀy / tᵀt (closed form) in under half the calls of LM without probes."""
    from tissuejax.identify.fit import levenberg_marquardt

    t, c, y = _collinear_columns(0.0)
    a_opt = float(t @ y / (t @ t))
    f_opt = 0.5 * float(np.sum((a_opt * t - y) ** 2))
    runs = {}
    for probe in (True, False):
        prob = _ColumnsProblem(y, [t, c], ["a", "b"], [1.0, 1.0])
        z, info = levenberg_marquardt(prob, prob.z0(), max_iter=300, progress=False, ftol=1e-12, xtol=1e-12, probe=probe)
        p = M.to_physical(prob.params, z)
        assert info["pinned"] == [("b", -1)], (probe, info["pinned"])
        assert float(p["a"]) == pytest.approx(a_opt, rel=1e-9) and float(p["b"]) < 1e-10
        assert info["cost"] == pytest.approx(f_opt, rel=1e-12)
        runs[probe] = (sum(prob.calls.values()), info)
    assert [q["params"] for q in runs[True][1]["probes"]] == [["b"]] and runs[True][1]["probes"][0]["adopted"]
    assert runs[False][1]["probes"] == []
    assert runs[True][0] <= 0.5 * runs[False][0], (runs[True][0], runs[False][0])
    with pytest.raises(ValueError, match="pinned0"):  # a "log" parameter has no upper bound
        levenberg_marquardt(prob, prob.z0(), pinned0=[0, 1], progress=False)


def test_lm_releases_a_probed_parameter_whose_optimum_is_inside():
    """The same valley with b* ≈ 0.14 > 0: the probe pins b at 0 and is adopted (it lowers the
    cost on the way), the KKT test then releases b — its step solved in the bounded coordinate,
    so the column of ~1e-13 at z = −30 is not damped away — and LM reaches the unconstrained
    least-squares optimum, still in fewer calls than without probes."""
    from tissuejax.identify.fit import levenberg_marquardt

    t, c, y = _collinear_columns(0.2)
    ab = np.linalg.lstsq(np.stack([t, c], 1), y, rcond=None)[0]
    assert ab[1] > 0.1
    f_opt = 0.5 * float(np.sum((np.stack([t, c], 1) @ ab - y) ** 2))
    calls = {}
    for probe in (True, False):
        prob = _ColumnsProblem(y, [t, c], ["a", "b"], [1.0, 1.0])
        z, info = levenberg_marquardt(prob, prob.z0(), max_iter=300, progress=False, ftol=1e-12, xtol=1e-12, probe=probe)
        p = M.to_physical(prob.params, z)
        assert info["pinned"] == []
        np.testing.assert_allclose([float(p["a"]), float(p["b"])], ab, rtol=1e-6)
        assert info["cost"] == pytest.approx(f_opt, rel=1e-12)
        calls[probe] = (sum(prob.calls.values()), info)
    assert calls[True][1]["releases"] >= 1 and calls[True][1]["probes"][0]["adopted"]
    assert calls[True][0] < calls[False][0]


def test_scale_step_lands_a_homogeneous_model_in_one_trial():
    """A force homogeneous of degree one in the ``scale`` parameters, the start 20× too stiff.
    One parameter, r = k h − y (a modulus under prescribed displacement): the first trial
    rescales k by the Gauss–Newton factor λ, which is the exact least-squares k, and the next
    iteration's model promises nothing: 2 simulator calls, against ≥ 4 with the capped LM
    steps (scale_step=False: 1 e-fold per step).  Two parameters, r = k₁ h₁ + k₂ h₂ − y: the
    scale trial fixes the overall stiffness, LM the split, in fewer calls than without."""
    from tissuejax.identify.fit import levenberg_marquardt

    t = np.linspace(0.0, 1.0, 31)
    h1, h2 = t, t**3
    ripple = 1e-3 * np.sin(9.0 * t)
    y = 0.05 * 3.0 * h1 + ripple
    k_opt = float(h1 @ y / (h1 @ h1))
    out = {}
    for on in (True, False):
        prob = _ColumnsProblem(y, [h1], ["k"], [3.0], scale=True)
        z, info = levenberg_marquardt(prob, prob.z0(), max_iter=50, progress=False, ftol=1e-12, xtol=1e-12, scale_step=on)
        assert float(M.to_physical(prob.params, z)["k"]) == pytest.approx(k_opt, rel=1e-9)
        out[on] = (sum(prob.calls.values()), info)
    assert out[True][1]["scale_step"]["lambda"] == pytest.approx(k_opt / 3.0, rel=1e-10) and out[True][1]["scale_step"]["accepted"]
    assert out[True][0] == 2 and out[True][1]["iterations"] == 1
    assert out[False][0] >= 4 and out[False][1]["scale_step"] == {}
    y2 = 0.05 * (3.0 * h1 + 1.0 * h2) + ripple
    k12 = np.linalg.lstsq(np.stack([h1, h2], 1), y2, rcond=None)[0]
    calls = {}
    for on in (True, False):
        prob = _ColumnsProblem(y2, [h1, h2], ["k1", "k2"], [3.0, 1.0], scale=True)
        z, info = levenberg_marquardt(prob, prob.z0(), max_iter=50, progress=False, ftol=1e-14, xtol=1e-14, scale_step=on)
        p = M.to_physical(prob.params, z)
        np.testing.assert_allclose([float(p["k1"]), float(p["k2"])], k12, rtol=1e-6)
        calls[on] = sum(prob.calls.values())
    assert calls[True] < calls[False], calls


def test_lm_stops_at_the_noise_floor_of_a_non_smooth_cost():
    """A cost with a non-smooth ripple of relative size ~1e-5 that the Jacobian cannot see:
    near the optimum the model promises less than 1e-6 of the cost and the trials fail at
    random.  LM stops after three such rejections ("noise") instead of raising μ twelve
    times, within the ripple of the smooth optimum."""
    from tissuejax.identify.fit import NOISE_REJECTS, levenberg_marquardt

    t = np.linspace(0.0, 1.0, 41)
    y = 2.0 * t + 0.01 * np.sin(17.0 * t)
    a_opt = float(t @ y / (t @ t))
    prob = _ColumnsProblem(y, [t], ["a"], [1.0], noise=1e-4)
    # (ftol = xtol = 0: no tolerance can end the fit, only the noise test)
    z, info = levenberg_marquardt(prob, prob.z0(), max_iter=100, progress=False, ftol=0.0, xtol=0.0)
    assert info["status"] == "noise"
    assert float(M.to_physical(prob.params, z)["a"]) == pytest.approx(a_opt, rel=1e-3)
    f_smooth = 0.5 * float(np.sum((a_opt * t - y) ** 2))
    assert abs(info["cost"] - f_smooth) <= 41 * 2e-4 * 0.05 + 41 * 1e-8
    assert info["rejected_trials"] <= 4 * NOISE_REJECTS


@pytest.mark.slow
def test_recovers_platen_parameters_noise_free_and_noisy():
    rec, _ = platen_recording(E=30e3, nu=0.45)
    res = I.fit(rec, "fem", init={"E_default": 15e3, "nu": 0.3}, model_options={"fit_nu": True, "n_depths": 8, "mesh_args": {"n_xy": 2, "n_z": 1}}, progress=False)
    assert res.values["E_default"] == pytest.approx(30e3, rel=5e-3)
    assert res.values["nu"] == pytest.approx(0.45, rel=5e-3)
    rec2, _ = platen_recording(E=30e3, nu=0.45, noise=0.02, seed=3)
    res2 = I.fit(rec2, "fem", init={"E_default": 15e3, "nu": 0.3}, model_options={"fit_nu": True, "n_depths": 8, "mesh_args": {"n_xy": 2, "n_z": 1}}, progress=False)
    from tissuejax.identify import report

    s = report.summarize(res2)
    for p in s["parameters"]:
        assert p["se"] is not None and abs(p["value"] - p["truth"]) <= 2 * p["se"], p  # (None: left at a bound)


def _mass_spring_truth(model, rng):
    truth = {q.name: q.init for q in model.params}
    truth.update({"k_s": 15.0, "c_s": 0.1, "c_v": 0.2})
    for s in model.rec.sites:
        truth[f"k_v[{s.name}]"] = 10.0 * math.exp(0.3 * rng.standard_normal())
        truth[f"dmax[{s.name}]"] = 0.012 * math.exp(0.2 * rng.standard_normal())
    return truth


@pytest.mark.slow
def test_recovers_mass_spring_thigh_parameters():
    rec = SY.thigh_recording(4, depth=0.006, speeds=(("slow", 0.003), ("fast", 0.012)), hold=1.0, rate_hz=25)
    m = I.make_model("mass-spring", rec)
    truth = _mass_spring_truth(m, np.random.default_rng(1))
    prob = I.Problem(m, I.pack(rec))
    F = prob.forces(M.to_unconstrained(m.params, truth))
    clean = SY.with_forces(rec, SY.forces_from_table(rec, F, None), ground_truth={"params": truth})
    res = I.fit(clean, m, progress=False, max_iter=60)
    for q in m.params:
        assert res.values[q.name] == pytest.approx(truth[q.name], rel=5e-3), q.name
    rng = np.random.default_rng(7)
    Fn = F * (1.0 + 0.02 * rng.standard_normal(F.shape))
    noisy = SY.with_forces(rec, SY.forces_from_table(rec, Fn, None), ground_truth={"params": truth})
    res2 = I.fit(noisy, m, progress=False, max_iter=60)
    from tissuejax.identify import report

    s = report.summarize(res2)
    bad = [p for p in s["parameters"] if p["se"] is None or abs(p["value"] - p["truth"]) > 2 * p["se"]]
    assert len(bad) <= 1, bad  # 2 SE is a 95 % interval: allow one of the 11 to fall outside


@pytest.mark.slow
def test_E_from_the_analytic_sphere_indentation_curve():
    """Sneddon's exact sphere curve (VALIDATION §1.1; Hertz as d/R → 0) for E = 10 kPa, ν = 0.3,
    R = 5 mm to d = 0.25 mm (d/R = 0.05), fitted for E by the FEM model on a large block must
    land within 3 %.  The block: the quarter cylinder of tests/test_hertz.py (12 cells over
    1.3 a, growth 1.2 to 100 a, symmetry rollers, bottom bonded), linear-elastic, with linear
    contact kinematics — the contact problem Sneddon solved (with the default finite kinematics
    the same mesh is ~3 % stiffer at this depth: the surface also moves toward the axis; see
    tests/test_hertz.py).  Expected bias: P1 +1.3 %, the bonded 100 a depth +0.9 %
    (Dimitriadis et al. 2002), so E_fit ≈ 0.978 E."""
    E, nu, Rs = 10e3, 0.3, 5e-3
    dmax = 0.25e-3
    a_max = math.sqrt(Rs * dmax)
    lv = tj.mesh.graded_levels(12, 1.3 * a_max, 1.2, 100 * a_max)
    mesh = tj.mesh.quarter_cylinder(lv, lv, 4)
    X = mesh.nodes
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["x0"], 0] = True
    fixed[mesh.node_sets["y0"], 1] = True
    fixed[mesh.node_sets["bottom"]] = True
    top = mesh.surface[np.all(np.abs(X[mesh.surface, 2]) < 1e-12, axis=1)]
    ar = 0.5 * np.linalg.norm(np.cross(X[top[:, 1]] - X[top[:, 0]], X[top[:, 2]] - X[top[:, 0]]), axis=1)
    w = np.zeros(mesh.n_nodes)
    for k in range(3):
        np.add.at(w, top[:, k], ar / 3.0)
    cand = np.unique(top)
    d = np.linspace(0.0, dmax, 26)[1:]
    Es = E / (1 - nu**2)

    def sneddon(dd):  # exact sphere: solve d = (a/2) ln((R+a)/(R−a)) for a
        a = np.sqrt(Rs * dd)
        for _ in range(50):
            f = 0.5 * a * np.log((Rs + a) / (Rs - a)) - dd
            fp = 0.5 * np.log((Rs + a) / (Rs - a)) + a * Rs / (Rs**2 - a**2)
            a = a - f / fp
        return 0.5 * Es * ((a**2 + Rs**2) * np.log((Rs + a) / (Rs - a)) - 2 * a * Rs)

    t = np.arange(d.size + 1, dtype=float)
    dd = np.concatenate([[0.0], d])
    tr = R.Trial("ramp", t, dd, np.concatenate([[0.0], sneddon(d)]), label="ramp")
    site = R.Site("site0", np.zeros(3), np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]), (tr,))
    rec = R.Recording("indentation", R.Probe("sphere", radius=Rs), R.Specimen(generator="box", args={"nx": 1, "ny": 1, "nz": 1}), (site,), synthetic=True)
    p0 = (2 / np.pi) * Es * np.sqrt(dmax / Rs)
    model = M.FEMModel(
        rec,
        law="linear",
        nu=nu,
        prony=0,
        n_depths=11,
        mesh=mesh,
        fixed_mask=fixed,
        contact_nodes=cand,
        contact_weights=w[cand],
        force_scale=4.0,
        contact_stiffness=p0 / (1e-3 * dmax),
        contact_eps=1e-3 * dmax,
        E_init=5e3,
        contact_kinematics="linear",
    )
    res = I.fit(rec, model, progress=False)
    assert res.values["E_default"] == pytest.approx(E, rel=0.03)  # the requirement (measured 9,794 Pa: −2.1 %)
    assert res.values["E_default"] == pytest.approx(0.978 * E, rel=0.01)  # and the stated biases explain it
    assert res.values["E_default"] == pytest.approx(E, rel=0.03)
