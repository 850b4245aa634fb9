"""Haptics: proxy geometry, local models against the full model, stiffness ramp, passivity
with the simulated hand, robustness to device faults, the two-thread loop, echo images,
haptic scene files and devices."""

import time

import numpy as np
import pytest

from tissuejax.haptics import config, devices, echo, local, loop
from tissuejax.haptics.local import ContactReport, god_object, kkt_proxy

from helpers import SCRIPT, HalfSpace

# ------------------------------------------------------------------------------------------
# proxy geometry (SPEC §7.4)
AXES = np.eye(3)


def test_one_plane_gives_projection():
    n = np.array([0.3, -0.2, 0.9])
    n /= np.linalg.norm(n)
    N, d = n[None], np.array([0.05])
    x_h = np.array([0.1, 0.2, -0.3])
    xp, act, mu = god_object(N, d, x_h, x_h + 1.0 * n)
    assert act == [0] and mu[0] >= 0
    np.testing.assert_allclose(xp, x_h - (n @ x_h - d[0]) * n, atol=1e-14)  # orthogonal projection


def test_two_planes_give_the_edge_and_three_the_corner():
    x_h = np.array([-0.1, -0.2, 0.3])
    xp, act, mu = god_object(AXES[:2], np.zeros(2), x_h, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(xp, [0.0, 0.0, 0.3], atol=1e-14)  # on the edge x = y = 0
    np.testing.assert_allclose(np.sort(mu), [0.1, 0.2], atol=1e-14)
    x_h = np.array([-0.1, -0.2, -0.3])
    xp, act, mu = god_object(AXES, np.zeros(3), x_h, np.array([1.0, 1.0, 1.0]))
    np.testing.assert_allclose(xp, 0.0, atol=1e-14)  # the corner (SPEC's numerical check)
    assert sorted(act) == [0, 1, 2]
    np.testing.assert_allclose(mu[np.argsort(act)], [0.1, 0.2, 0.3], atol=1e-14)


def test_proxy_matches_a_general_qp_and_multipliers_are_nonnegative():
    scipy_opt = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(3)
    for _ in range(6):
        # a concave corner: three normals within 50 degrees of +z, planes through the origin + offsets
        N = np.array([[np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)] for a, b in zip(rng.uniform(0.2, 0.9, 3), [0, 2.1, 4.2])])
        d = rng.uniform(-0.01, 0.01, 3)
        x_h = np.array([0.0, 0.0, -0.05]) + rng.normal(0, 0.01, 3)
        xp, act, mu = god_object(N, d, x_h, np.array([0.0, 0.0, 1.0]))
        assert np.all(mu >= 0) and np.all(N @ xp - d >= -1e-12)
        res = scipy_opt.minimize(
            lambda x: 0.5 * np.sum((x - x_h) ** 2),
            np.array([0.0, 0.0, 0.5]),
            jac=lambda x: x - x_h,
            constraints=[{"type": "ineq", "fun": lambda x, i=i: N[i] @ x - d[i], "jac": lambda x, i=i: N[i]} for i in range(3)],
            method="SLSQP",
            options={"ftol": 1e-14, "maxiter": 200},
        )
        np.testing.assert_allclose(xp, res.x, atol=1e-7)


def test_pulling_plane_is_dropped():
    # convex edge: planes x >= 0 and y >= 0 seen from the outside corner; the point below x = 0
    # only (y > 0) must project on x = 0 alone, even if both planes are forced active
    x_h = np.array([-0.1, 0.4, 0.0])
    xp, act, mu = local._active_solve(AXES[:2], np.zeros(2), x_h, [0, 1])
    assert act == [0] and mu[0] > 0
    np.testing.assert_allclose(xp, [0.0, 0.4, 0.0], atol=1e-14)
    # the KKT solve with both would give a negative multiplier for y
    _, mu2 = kkt_proxy(AXES[:2], np.zeros(2), x_h)
    assert mu2[1] < 0


def test_sliding_along_a_plane_keeps_the_force_normal():
    n = np.array([0.0, 0.6, 0.8])
    snap = local.TopologicalModel(seq=1, t_phys=0.0, t_wall=0.0, k=400.0, x_ref=np.zeros(3), f_ref=n.copy(), rate=60.0, normals=n[None], d=np.array([0.0]), facets=np.array([0]))
    t1 = np.cross(n, [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1)
    proxy = np.array([0.0, 0.0, 0.1])
    for s in np.linspace(0.0, 0.05, 40):
        x_h = -0.004 * n + s * t1 + 0.3 * s * np.array([1.0, 0.0, 0.0])
        f, dist, proxy = local.model_force(snap, x_h, 400.0, proxy)
        np.testing.assert_allclose(np.cross(f, n), 0.0, atol=1e-12)  # frictionless: F ∥ n
        assert f @ n == pytest.approx(400.0 * 0.004, rel=1e-12)


# ------------------------------------------------------------------------------------------
# analytic models (SPEC §7.3)
def test_plane_and_sphere_updates_match_distance_and_normal():
    x = np.array([0.01, -0.02, 0.03])
    n_obj = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    n, a = local.plane_update(np.array([0.0, 0.0, 1.0]), 0.0, x, -0.004, n_obj)
    assert n @ x - a == pytest.approx(-0.004, abs=1e-12)
    np.testing.assert_allclose(n, n_obj, atol=1e-9)
    o, r = local.sphere_update(x - 0.1 * n_obj, 0.1, x, -0.004, n_obj)
    assert np.linalg.norm(x - o) - r == pytest.approx(-0.004, abs=1e-9)
    np.testing.assert_allclose((x - o) / np.linalg.norm(x - o), n_obj, atol=1e-7)
    assert r == pytest.approx(0.1, rel=0.05)  # minimum-norm update keeps the radius


def test_stiffness_ramp_stays_within_bounds_and_reaches_target():
    ramp = local.StiffnessRamp(200.0)
    for target, N in ((500.0, 20), (150.0, 7), (150.0, 5), (900.0, 1)):
        k0 = ramp.k
        ramp.retarget(target, N)
        ks = [ramp.tick() for _ in range(N)]
        lo, hi = min(k0, target), max(k0, target)
        assert all(lo - 1e-9 <= k <= hi + 1e-9 for k in ks)
        assert np.all(np.diff([k0] + ks) * np.sign(target - k0) >= -1e-12)  # monotone
        assert ks[-1] == pytest.approx(target, abs=1e-9)
        steps = np.abs(np.diff([k0] + ks))
        assert steps.max() <= abs(target - k0) / N + 1e-9  # no step above Δk_max


def _plane_snap(seq=1, k=400.0, a=0.0, n=(0.0, 0.0, 1.0), rate=50.0):
    n = np.asarray(n, float)
    return local.PlaneModel(seq=seq, t_phys=0.0, t_wall=time.perf_counter(), k=k, x_ref=np.zeros(3), f_ref=np.zeros(3), rate=rate, n=n, a=a)


def test_device_jumps_and_nan_positions_never_give_nan_or_over_limit_force():
    lim = devices.DeviceLimits(max_force=5.0, max_stiffness=800.0, max_force_step=0.3)
    r = local.Renderer(1000.0, lim.max_force, lim.max_stiffness, lim.max_force_step)
    snap = _plane_snap(k=5000.0)  # above the device's stiffness limit: clamped
    rng = np.random.default_rng(0)
    xs = [np.array([0.0, 0.0, 0.01]), np.full(3, np.nan), np.array([0.0, 0.0, -0.5]), np.array([np.inf, 0, 0]), np.array([0.0, 0.0, 0.2])]
    xs += [rng.normal(0, 0.05, 3) for _ in range(300)] + [np.array([np.nan, 1.0, 2.0])]
    f_prev = np.zeros(3)
    for i, x in enumerate(xs):
        f, d, k = r.tick(x, snap if i < 150 else _plane_snap(seq=2, k=50.0, a=0.02))
        assert np.all(np.isfinite(f)) and np.isfinite(k)
        assert np.linalg.norm(f) <= lim.max_force + 1e-12
        assert np.linalg.norm(f - f_prev) <= lim.max_force_step + 1e-12
        assert k <= lim.max_stiffness + 1e-9
        f_prev = f
    assert r.nan_reads == 3


def test_passivity_contact_release_cycle_with_simulated_hand():
    """The simulated hand presses into a conservative nonlinear "full model" (a stiffening
    half-space, F = k1 d + k2 d², contact stiffness k1 + 2 k2 d) sampled at 50 Hz: at every
    update a plane local model is built from the sampled force and stiffness (J⁺ update, ramp,
    blend) and rendered at 1 kHz.  Over the closed contact-release cycle the net work of the
    rendered force on the hand, ∮F·dx (0 for an ideal spring, > 0 = energy injected by the
    rendering), must stay below 2 % of the peak stored energy."""
    k1, k2 = 400.0, 2e4
    script = devices.Script.from_segments([0.0, 0.0, 0.01], [(0.3, [0, 0, 0]), (0.6, [0, 0, -0.03]), (0.4, [0, 0, 0]), (0.6, [0, 0, 0.03]), (0.3, [0, 0, 0])])
    dev = devices.SimulatedDevice(script, devices.Hand(0.1, 300.0, 6.0))
    r = local.Renderer(1000.0, 7.0, 1000.0, 0.5)
    snap, e_peak, f_peak, k = None, 0.0, 0.0, k1
    for i in range(2200):
        t = i * 1e-3
        x = dev.read_position(t)
        if i % 20 == 0:  # physics update at 50 Hz from the sampled position
            dpt = max(-x[2], 0.0)
            rep = ContactReport(t, x, np.array([0.0, 0.0, k1 * dpt + k2 * dpt**2]), k1 + 2 * k2 * dpt, float(x[2]), np.array([0.0, 0.0, 1.0]))
            k = k1 + 2 * k2 * dpt if dpt > 0 else k
            snap = local.build_snapshot("plane", rep, seq=i // 20 + 1, t_wall=t, rate=50.0, k=k, prev=snap)
        f, d, _ = r.tick(x, snap)
        dev.write_force(f, t)
        dpt = max(-x[2], 0.0)
        e_peak = max(e_peak, k1 * dpt**2 / 2 + k2 * dpt**3 / 3)
        f_peak = max(f_peak, np.linalg.norm(f))
    dev.read_position(2.2)
    assert f_peak > 1.0 and e_peak > 1e-3  # the cycle really pressed in
    assert np.linalg.norm(dev.force) == 0.0 and dev.x[2] > 0  # released
    assert abs(dev.work) <= 0.02 * e_peak, (dev.work, e_peak)


# ------------------------------------------------------------------------------------------
# the two-thread loop (real threads; a cheap NumPy physics so the test measures the loop)


def test_loop_runs_one_second_at_1khz():  # the thread backend (the process backend: test_haptic_process.py)
    dev = devices.SimulatedDevice(SCRIPT)
    run = loop.HapticLoop(HalfSpace(), dev, loop.LoopOptions(physics_rate=60.0, physics_backend="thread")).run(1.0)
    st = run.statistics()
    h, ph = st["haptic"], st["physics"]
    assert h["achieved_rate_hz"] > 800.0  # generous: shared 2-core machine
    assert h["latency_ms"]["p50"] < 1.0
    assert h["deadlines_met_fraction"] > 0.5  # a sanity bound; bench_haptic.py measures the target
    assert 20 <= ph["steps"] <= 70
    assert h["max_force_N"] > 0.5 and h["max_force_step_N"] <= dev.limits.max_force_step + 1e-12
    assert np.all(np.diff(run.seq) >= 0) and run.seq[-1] > 10  # snapshots arrive and only move forward
    assert np.all(run.age >= 0) and np.median(run.age) < 0.1
    # plane model over a linear half-space: exact up to the 1-step lag of the physics
    assert st["local_model"]["rms_error_percent_of_peak"] < 25.0
    assert np.linalg.norm(dev.force) == 0.0  # left at zero force


def test_thread_errors_stop_both_and_zero_the_force():
    dev = devices.SimulatedDevice(SCRIPT)
    lp = loop.HapticLoop(HalfSpace(fail_at=8), dev, loop.LoopOptions(physics_rate=60.0, physics_backend="thread"))
    t0 = time.perf_counter()
    with pytest.raises(loop.HapticLoopError, match="physics thread failed.*solver exploded") as ei:
        lp.run(5.0)
    assert ei.value.thread == "physics"
    assert time.perf_counter() - t0 < 2.0  # the haptic thread stopped too
    assert np.linalg.norm(dev.force) == 0.0

    class BrokenDevice(devices.SimulatedDevice):
        def read_position(self, t):
            if t > 0.2:
                raise OSError("USB unplugged (test)")
            return super().read_position(t)

    dev = BrokenDevice(SCRIPT)
    with pytest.raises(loop.HapticLoopError, match="haptic thread failed.*USB unplugged"):
        loop.HapticLoop(HalfSpace(), dev, loop.LoopOptions(physics_backend="thread")).run(5.0)
    assert np.linalg.norm(dev.force) == 0.0


# ------------------------------------------------------------------------------------------
# local models against the full (JAX) model: first-order agreement near the update point
SLAB = """
[scene]
name = "tiny_slab"
kind = "static"
[[body]]
name = "slab"
mesh = { generator = "box", nx = 5, ny = 5, nz = 2, size = [0.04, 0.04, 0.01] }
material = { E = 10e3, nu = 0.4, rho = 1000.0 }
[[constraint]]
type = "fixed"
nodes = "zmin"
[[tool]]
name = "ball"
shape = "sphere"
radius = 0.012
contact = { stiffness = 2e7, eps = 1e-4 }
trajectory = { type = "constant", position = [0.024, 0.024, 0.021] }
[solver]
type = "static"
linear = "direct"
rtol = 1e-10
atol = 1e-12
max_iter = 30
project = false
"""


@pytest.fixture(scope="module")
def slab_adapter():
    from tissuejax import scene as sc
    from tissuejax.haptics import physics

    built = sc.build(sc.load_scene(SLAB))
    return physics.SceneAdapter(built, rate=50.0, tangent_rtol=1e-10)


def test_local_models_match_full_model_to_first_order(slab_adapter):
    ad = slab_adapter
    x0 = np.array([0.024, 0.024, 0.0205])  # ball (R = 12 mm) 1.5 mm into the top face z = 0.01, over a node
    rep = ad.step(x0, np.array([0.0, 0.0, 1.0]), True)
    rep = ad.step(x0, rep.force / np.linalg.norm(rep.force), True)  # static: same state; stiffness along the force
    assert rep.in_contact and rep.stiffness > 0
    n = rep.force / np.linalg.norm(rep.force)
    k = rep.stiffness
    topo = ad.topology
    snaps = {kind: local.build_snapshot(kind, rep, seq=1, t_wall=0.0, rate=50.0, k=k, topology=topo, sphere_radius=ad.sphere_radius) for kind in local.MODEL_KINDS}
    e0 = {}
    for kind, s in snaps.items():
        f0, _, _ = local.model_force(s, x0, k)
        assert np.linalg.norm(f0) == pytest.approx(np.linalg.norm(rep.force), rel=1e-6), kind  # |F| exact at the update point
        e0[kind] = f0 - rep.force
    np.testing.assert_allclose(e0["plane"], 0.0, atol=1e-9)  # plane and sphere: the full vector
    np.testing.assert_allclose(e0["sphere"], 0.0, atol=1e-9)
    errs = {kind: [] for kind in snaps}
    for delta in (2e-4, 4e-4):
        x = x0 - delta * n
        f_full = ad.full_force(x, want_stiffness=True)
        for kind, s in snaps.items():
            f_loc, _, _ = local.model_force(s, x, k)
            errs[kind].append(abs(n @ (f_loc - f_full - e0[kind])))  # along the contact normal
            assert np.linalg.norm(f_loc - f_full - e0[kind]) < 0.1 * k * delta  # laterally: mesh asymmetry of the full model, facet tilt of the topological one
        assert np.linalg.norm(f_full - rep.force) > 0.5 * k * delta  # the force really changes (first-order term)
    for kind, es in errs.items():
        # first-order agreement: along the normal the mismatch is a tiny fraction of the
        # first-order change k·δ (a force-only, zeroth-order model would miss by 100 %, a 1 %
        # wrong stiffness by 1 %)
        for e, delta in zip(es, (2e-4, 4e-4)):
            assert e < 0.005 * k * delta, (kind, e, k * delta)


@pytest.mark.slow
def test_contact_stiffness_is_differentiable_wrt_young_modulus(slab_adapter):
    import jax
    import jax.numpy as jnp

    from tissuejax.haptics import physics
    from tissuejax.solvers import newton

    ad = slab_adapter
    b = ad.built
    opts = newton.NewtonOptions(linear="direct", rtol=1e-11, atol=1e-13, max_iter=30, tangent_rtol=1e-12)
    p = jnp.asarray([0.024, 0.024, 0.0205])
    n = jnp.asarray([0.0, 0.0, 1.0])
    x_fixed = b.drive.targets_at(0.0, 1.0)

    def k_of(scale):
        prm = dict(b.params)
        prm["slab"] = prm["slab"]._replace(mu=prm["slab"].mu * scale, lam=prm["slab"].lam * scale)
        return physics.contact_stiffness(b.system, prm, "ball", ad._nodes, ad._weights, b.x_rest, x_fixed, p, n, opts)[0]

    fn = jax.jit(lambda s: jax.jvp(k_of, (s,), (jnp.ones(()),)))
    k1, dk = fn(jnp.asarray(1.0))
    kp, _ = fn(jnp.asarray(1.0 + 1e-4))
    km, _ = fn(jnp.asarray(1.0 - 1e-4))
    assert float(k1) > 0
    assert float(dk) == pytest.approx(float(kp - km) / 2e-4, rel=1e-3)  # implicit 2nd-order derivative vs central difference
    assert 0 < float(dk) < float(k1)  # stiffer tissue, stiffer contact; sub-linear (penalty in series)


# ------------------------------------------------------------------------------------------
# echo, devices, scene files
def test_echo_interpolation_and_site_blending(tmp_path):
    imgs = np.stack([np.full((4, 5), 10, np.uint8), np.full((4, 5), 110, np.uint8), np.full((4, 5), 210, np.uint8)])
    s0 = echo.EchoSite("a", np.array([0.0, 1e3, 3e3]), imgs, np.zeros(3))
    assert np.all(echo.interpolate_site(s0, 1e3) == 110)  # exact at the knots
    assert np.allclose(echo.interpolate_site(s0, 2e3), 160.0)  # linear between
    assert np.all(echo.interpolate_site(s0, -5.0) == 10) and np.all(echo.interpolate_site(s0, 9e3) == 210)  # clamped
    s1 = echo.EchoSite("b", np.array([0.0, 1e3, 3e3]), 255 - imgs, np.array([0.02, 0.0, 0.0]))
    atlas = echo.EchoAtlas({"a": s0, "b": s1})
    img = atlas.render(np.array([0.01, 0.0, 0.0]), 1e3)  # halfway: equal weights
    assert np.all(img == round((110 + 145) / 2))
    atlas2 = echo.read_atlas(echo.write_atlas(tmp_path / "a.h5", atlas))
    assert np.array_equal(atlas2.sites["b"].images, s1.images)
    with pytest.raises(ValueError, match="strictly increasing"):
        echo.EchoSite("c", np.array([1.0, 0.0]), imgs[:2], np.zeros(3))


def test_shipped_synthetic_stack_is_labelled_and_small():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "data" / "echo_synthetic.h5"
    atlas = echo.read_atlas(path)
    assert atlas.synthetic and "SYNTHETIC" in atlas.description
    assert path.stat().st_size < 300_000
    s = atlas.sites["site1"]
    np.testing.assert_array_equal(s.images, echo.synthetic_atlas().sites["site1"].images)  # reproducible from the script
    assert not np.array_equal(s.images[0], s.images[-1])  # pressure changes the image


def test_recorded_device_and_missing_drivers(tmp_path):
    t = np.linspace(0, 1, 11)
    p = np.stack([t, 2 * t, np.zeros_like(t)], axis=1)
    dev = devices.RecordedDevice(devices.write_trajectory(tmp_path / "traj.h5", t, p))
    np.testing.assert_allclose(dev.read_position(0.55), [0.55, 1.1, 0.0])
    with pytest.raises(devices.DeviceError, match="not found"):
        devices.RecordedDevice(tmp_path / "nope.h5")
    for cls, pkg in ((devices.OpenHapticsDevice, "pyOpenHaptics"), (devices.ForceDimensionDevice, "forcedimension_core")):
        try:
            __import__(pkg)
        except ImportError:
            with pytest.raises(devices.DeviceError, match=f"needs the {pkg}"):
                cls()


def test_haptic_scene_files_are_strict():
    names = config.list_builtin()
    assert {"thigh_exam", "liver_palpation"} <= set(names)
    hs = config.load_haptic_scene("thigh_exam", ["loop.physics_rate=150"])
    assert hs.loop.physics_rate == 150.0 and hs.model == "plane" and hs.echo["frames"] == 4
    assert config.load_haptic_scene("liver_palpation").model == "topological"
    with pytest.raises(config.SceneError, match="unknown key 'loop.physics_rat'.*physics_rate"):
        config.load_haptic_scene("thigh_exam", ["loop.physics_rat=150"])
    with pytest.raises(config.SceneError, match="haptic.model must be one of"):
        config.load_haptic_scene("thigh_exam", ['haptic.model="cube"'])
    with pytest.raises(config.SceneError, match="device.max_force must be > 0"):
        config.load_haptic_scene("thigh_exam", ["device.max_force=-1"])


def test_lem_adapter_drives_the_loop_pipeline():
    from tissuejax import tools
    from tissuejax.haptics import physics

    assert physics.lem_available()  # tissuejax.lem ships with the package: never skip this
    from tissuejax import lem

    surf = lem.box_surface(size=(0.06, 0.06, 0.03), n=(4, 4, 2))
    body = lem.build(surf, spacing=0.01, E=5e3, density=1050.0)
    params = lem.make_params(body)
    x0 = np.array([0.025, 0.025, 0.035])  # sphere R = 8 mm, 3 mm into the top face z = 0.03, on an element axis
    ad = physics.LEMAdapter(body, params, tools.Sphere(x0 + [0, 0, 0.01], 0.008), rate=60.0)
    rep0 = ad.prepare()
    assert not rep0.in_contact and rep0.gap > 0
    rep = ad.step(x0, np.array([0.0, 0.0, 1.0]), True)
    assert rep.in_contact and rep.force[2] > 0 and rep.stiffness > 0
    snap = local.build_snapshot("topological", rep, seq=1, t_wall=0.0, rate=60.0, k=rep.stiffness, topology=ad.topology)
    f0, _, _ = local.model_force(snap, x0, rep.stiffness)
    assert np.linalg.norm(f0) == pytest.approx(np.linalg.norm(rep.force), rel=1e-6)


def test_a_long_element_scene_drives_tissuejax_haptic(tmp_path):
    # a haptic scene whose physics is the built-in LEM liver (model = "lem"): make_physics gives
    # the LEM adapter, the session runs, and the force held at the deepest point equals a
    # direct lem.solve with the sphere there (the local model only interpolates between steps)
    import jax.numpy as jnp

    from tissuejax import lem
    from tissuejax import scene as sc

    start, depth = np.array([-0.02, 0.0, 0.0400]), 0.008
    (tmp_path / "h.toml").write_text(f'''[haptic]
name = "lem_press"
physics = "{sc.builtin_path("lem_liver").as_posix()}"
tool = "sphere"
model = "sphere"
duration = 1.5
[loop]
physics_backend = "thread"
physics_rate = 30.0
[device.script]
start = {start.tolist()}
moves = [{{ duration = 1.0, move = [0.0, 0.0, {-depth}] }}, {{ duration = 0.5, move = [0.0, 0.0, 0.0] }}]
[device.hand]
enabled = false
''')
    hs = config.load_haptic_scene(str(tmp_path / "h.toml"))
    summary = config.run_haptic(hs, tmp_path / "out")
    st = summary["statistics"]
    assert st["safety"]["fault"] is None and st["physics"]["not_converged_steps"] == 0
    built = sc.build(hs.physics)
    ref = lem.solve(built.body, built.params, built.tool.with_position(jnp.asarray(start - [0.0, 0.0, depth])), factor=built.factor)
    f_ref = float(np.linalg.norm(np.asarray(ref.tool_force)))
    assert 0.1 < f_ref < 5.0  # a soft organ under an 8 mm press: a fraction of a newton
    assert st["local_model"]["peak_force_N"] == pytest.approx(f_ref, rel=0.02)
    with pytest.raises(config.SceneError, match="tool"):  # a haptic tool the LEM scene does not have
        config.make_physics(config.load_haptic_scene(str(tmp_path / "h.toml"), ['haptic.tool="probe"']))
