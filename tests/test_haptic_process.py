"""The process physics backend of the haptic loop: a real child process (spawn), shared-memory
seqlock channels, error propagation (exception in the child, failed build, killed child),
snapshot serialisation, and the fast per-tick paths against the reference implementations."""

import dataclasses
import os
import signal
import threading
import time
from multiprocessing import shared_memory

import numpy as np
import pytest

from tissuejax.haptics import config, devices, local, loop, shm
from tissuejax.haptics.process import PhysicsRecipe

from helpers import SCRIPT, HalfSpace  # noqa: F401 - HalfSpace: the physics the recipes build


OPTS = loop.LoopOptions(physics_rate=60.0, physics_backend="process", startup_timeout=120.0)


def _recipe(**kw):
    return PhysicsRecipe("helpers:half_space", kwargs=kw)


def _shm_gone(name):
    try:
        m = shared_memory.SharedMemory(name=name)
    except FileNotFoundError:
        return True
    m.close()
    return False


# ------------------------------------------------------------------------------------------
def test_process_backend_runs_and_publishes_snapshots():
    dev = devices.SimulatedDevice(SCRIPT)
    lp = loop.HapticLoop(_recipe(), dev, OPTS)
    run = lp.run(1.0)
    st = run.statistics()
    h, ph = st["haptic"], st["physics"]
    assert run.backend == "process" and ph["backend"] == "process"
    assert ph["pid"] == lp.physics_pid and ph["pid"] != os.getpid()  # the physics really ran elsewhere
    assert h["achieved_rate_hz"] > 800.0  # generous: shared 2-core machine
    # a sanity bound, not a speed target (bench_haptic.py measures those): 0.78 was seen once
    # on a loaded 2-core VM during the full suite, so half the deadlines is the floor here
    assert h["latency_ms"]["p50"] < 1.0 and h["deadlines_met_fraction"] > 0.5
    assert 20 <= ph["steps"] <= 70 and ph["compile_s"] >= 0.0
    assert np.all(np.diff(run.seq) >= 0) and run.seq[-1] > 10  # snapshots arrive through shared memory, only forward
    assert np.all(np.isfinite(run.force))
    assert np.max(np.linalg.norm(run.force, axis=1)) <= dev.limits.max_force + 1e-12
    assert h["max_force_N"] > 0.5 and h["max_force_step_N"] <= dev.limits.max_force_step + 1e-12
    assert np.all(run.age >= 0) and np.median(run.age) < 0.1
    # the child's log came back: the plane model over a linear half-space is exact up to the lag
    assert len(run.physics["force"]) == ph["steps"] and st["local_model"]["contact_steps"] > 5
    assert st["local_model"]["rms_error_percent_of_peak"] < 25.0
    # the child steps with the positions the haptic thread published (the tool went in)
    assert np.min(run.physics["x_tool"][:, 2]) < -0.002
    haptic_cpus, physics_cpus = loop.cpu_plan(True)
    if haptic_cpus is not None:
        assert run.haptic_cpus == sorted(haptic_cpus) and ph["cpus"] == sorted(physics_cpus)
    assert np.linalg.norm(dev.force) == 0.0
    assert _shm_gone(lp.physics_shm)


def test_process_backend_needs_a_recipe_and_thread_backend_accepts_one():
    dev = devices.SimulatedDevice(SCRIPT)
    with pytest.raises(ValueError, match="needs a PhysicsRecipe.*physics_backend='thread'"):
        loop.HapticLoop(HalfSpace(), dev, OPTS).run(0.1)
    run = loop.HapticLoop(_recipe(), dev, loop.LoopOptions(physics_backend="thread")).run(0.3)
    assert run.backend == "thread" and run.seq[-1] >= 3


_HAMMER = """
import importlib.util, sys, time
import numpy as np
from multiprocessing import shared_memory
spec = importlib.util.spec_from_file_location("tj_shm", sys.argv[1])  # the library's seqlock, without importing JAX
shm = importlib.util.module_from_spec(spec)
spec.loader.exec_module(shm)
from multiprocessing import resource_tracker
m = shared_memory.SharedMemory(name=sys.argv[2])
resource_tracker.unregister(m._name, "shared_memory")  # not ours to unlink at exit (a plain subprocess has its own tracker)
words, duration = int(sys.argv[3]), float(sys.argv[4])
lock = shm.SeqLock(m.buf, 0, words)
buf = np.zeros(words)
print("ready", flush=True)
t_end = time.perf_counter() + duration
k = 0
while time.perf_counter() < t_end:  # every word of write k equals k
    k += 1
    buf[:] = k
    lock.write(buf)
lock.release()
m.close()
"""


def test_seqlock_reader_never_returns_a_torn_snapshot():
    import subprocess
    import sys

    words = 20000  # 160 kB per write: a write takes long enough that unprotected reads tear
    m = shared_memory.SharedMemory(create=True, size=8 * (words + 1))
    try:
        m.buf[:] = bytes(len(m.buf))
        lock = shm.SeqLock(m.buf, 0, words)
        writer = subprocess.Popen([sys.executable, "-c", _HAMMER, shm.__file__, m.name, str(words), "1.0"], stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline().strip() == "ready"
        out = np.zeros(words)
        raw = np.zeros(words)
        good = torn_raw = failed = 0
        seen = set()
        t_end = time.perf_counter() + 30.0
        while writer.poll() is None and time.perf_counter() < t_end:
            c = lock.read(out, tries=3)
            if c < 0:
                failed += 1
                continue
            if c == 0:
                continue  # nothing written yet
            assert out[0] == out[-1] and np.all(out == out[0]), "torn read accepted"
            assert c == 2 * int(out[0])  # the counter names the write the payload came from
            good += 1
            seen.add(int(out[0]))
            raw[:] = lock._data  # the same copy without the protocol: counted, not asserted
            torn_raw += int(raw[0] != raw[-1])
        assert writer.wait(10) == 0
        # liveness, not the property under test: enough reads of enough different writes that a
        # torn read had its chance (a fresh-clone run on 2 cores saw 867 good reads of 20 writes)
        assert good > 50 and len(seen) >= 10, (good, len(seen), failed, torn_raw)
        c = lock.read(out)
        assert c > 0 and np.all(out == c // 2)  # the last write, complete
        lock.release()
    finally:
        m.close()
        m.unlink()


def test_child_exception_stops_the_loop_with_its_traceback_and_zero_force():
    # a failed build (checked below) runs alongside, to share the child start-up time
    dev_b = devices.SimulatedDevice(SCRIPT)
    build = {}

    def broken():
        try:
            loop.HapticLoop(_recipe(broken_build=True), dev_b, dataclasses.replace(OPTS, cpu_affinity=False)).run(5.0)
        except Exception as err:  # noqa: BLE001
            build["err"] = err

    th = threading.Thread(target=broken)
    th.start()
    dev = devices.SimulatedDevice(SCRIPT)
    lp = loop.HapticLoop(_recipe(fail_at=8), dev, OPTS)
    with pytest.raises(loop.HapticLoopError, match=r"physics process failed during step \(RuntimeError: solver exploded at step 8") as ei:
        lp.run(20.0)
    assert ei.value.thread == "physics process"
    msg = str(ei.value)
    assert "Traceback" in msg and "in step" in msg and "helpers.py" in msg  # the child's traceback text
    assert np.linalg.norm(dev.force) == 0.0
    assert dev.t < 2.0  # stopped right after the 8th physics step (~0.13 s), not after 20 s
    assert _shm_gone(lp.physics_shm)
    # a failed build never starts the device
    th.join(60)
    err = build["err"]
    assert isinstance(err, loop.HapticLoopError) and err.thread == "physics process"
    assert "failed during build (ValueError: mesh file missing" in str(err) and "not started" in str(err)
    assert np.linalg.norm(dev_b.force) == 0.0 and dev_b.t == 0.0


def test_killed_physics_process_is_detected_within_milliseconds():
    dev = devices.SimulatedDevice(SCRIPT)
    lp = loop.HapticLoop(_recipe(), dev, OPTS)
    killed = {}

    def killer():
        while lp.physics_pid is None or not lp.started.is_set():
            time.sleep(0.005)
        time.sleep(0.3)
        killed["t"] = time.perf_counter()
        os.kill(lp.physics_pid, signal.SIGKILL)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    with pytest.raises(loop.HapticLoopError, match=r"died without reporting an exception \(exit code -9, signal SIGKILL\)") as ei:
        lp.run(20.0)
    th.join(1)
    assert ei.value.thread == "physics process"
    assert np.linalg.norm(dev.force) == 0.0
    # the last rendered tick (before the final zero force) came within milliseconds of the kill:
    # measured 14-18 ms under load 2-6, of which ~9 ms is the kernel tearing down the killed
    # process (its exit is what the sentinel reports); the bound leaves room for a loaded machine
    ticks_after_kill = dev.t - (killed["t"] - lp._t0)
    assert ticks_after_kill < 0.1, ticks_after_kill
    assert _shm_gone(lp.physics_shm)


# ------------------------------------------------------------------------------------------
def _snaps():
    n = np.array([0.1, 0.2, 0.97]) / np.linalg.norm([0.1, 0.2, 0.97])
    base = dict(seq=7, t_phys=0.25, t_wall=123.5, k=432.1, x_ref=np.array([0.01, 0.02, 0.03]), f_ref=np.array([0.1, 0.2, 1.5]), rate=60.0)
    N = np.random.default_rng(1).normal(size=(5, 3))
    return [
        local.PlaneModel(**base, n=n, a=-0.004),
        local.SphereModel(**base, o=np.array([0.0, 0.1, -0.2]), r=0.11),
        local.TopologicalModel(**base, normals=N, d=np.arange(5.0) * 1e-3, facets=np.array([4, 9, 11, 2, 300])),
    ]


def test_snapshot_layout_round_trip():
    planes = 8
    buf = np.zeros(shm.snapshot_words(planes))
    for s in _snaps():
        shm.pack_snapshot(s, buf, planes)
        r = shm.unpack_snapshot(buf.copy(), planes)
        assert type(r) is type(s) and r.kind == s.kind
        for f in ("seq", "t_phys", "t_wall", "k", "rate", "x_ref", "f_ref") + {"plane": ("n", "a"), "sphere": ("o", "r"), "topological": ("normals", "d", "facets")}[s.kind]:
            np.testing.assert_array_equal(getattr(r, f), getattr(s, f), err_msg=f)
        x = np.array([0.01, 0.015, 0.02])
        np.testing.assert_array_equal(local.model_force(r, x, 300.0)[0], local.model_force(s, x, 300.0)[0])
    with pytest.raises(ValueError, match="more than the shared-memory capacity 4"):
        shm.pack_snapshot(_snaps()[2], np.zeros(shm.snapshot_words(4)), 4)


def test_backend_option_in_scene_files():
    assert config.load_haptic_scene("thigh_exam").loop.physics_backend == "process"
    hs = config.load_haptic_scene("liver_palpation", ["loop.physics_backend=thread", "loop.physics_rate=150"])
    assert hs.loop.physics_backend == "thread"
    r = config.physics_recipe(hs)
    assert r.args[0].endswith("liver_palpation.toml") and "loop.physics_rate=150" in r.args[1]
    with pytest.raises(config.SceneError, match="physics_backend must be one of"):
        config.load_haptic_scene("thigh_exam", ["loop.physics_backend=fork"])


# ------------------------------------------------------------------------------------------
# the per-tick path on plain floats computes what the NumPy reference functions compute
def _random_patch(rng, m):
    tilt = rng.uniform(0.0, 0.9, m)
    az = rng.uniform(0, 2 * np.pi, m)
    N = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=1)
    return N, rng.uniform(-0.005, 0.005, m)


def test_fast_god_object_matches_the_reference():
    rng = np.random.default_rng(7)
    counts = {0: 0, 1: 0, 2: 0, 3: 0}
    for _ in range(3000):
        N, d = _random_patch(rng, int(rng.integers(1, 14)))
        x_h = rng.normal(0, 0.01, 3)
        x_prev = rng.normal(0, 0.01, 3) + [0, 0, 0.01 * rng.integers(0, 2)]
        xp, act, mu = local.god_object(N, d, x_h, x_prev)
        xq, act2, mu2, _ = local._god_object_small(N.tolist(), d.tolist(), x_h.tolist(), x_prev.tolist())
        assert sorted(act2) == sorted(act)  # (the order may differ where two crossings tie to rounding)
        np.testing.assert_allclose(xq, xp, rtol=0, atol=1e-12)
        assert len(mu2) == len(mu)
        if len(mu) == len(act):  # (after the last allowed pass adds a plane, μ is the previous solve's, in both)
            np.testing.assert_allclose([dict(zip(act2, mu2))[i] for i in act], mu, rtol=1e-9, atol=1e-12)
        counts[len(act)] += 1
    assert min(counts.values()) > 50, counts  # free, face, edge and corner cases all exercised


class _ReferenceRenderer:
    """The renderer written with the NumPy reference functions (model_force, project_feasible),
    as SPEC §7.2 states it: ramp, blend of the switching jump, force and step limits."""

    def __init__(self, f_h, F, kmax, dF, kmin):
        self.f_h, self.F, self.kmax, self.dF, self.kmin = f_h, F, kmax, dF, kmin
        self.snap = self.proxy = None
        self.f_prev = np.zeros(3)

    def tick(self, x, snap):
        if self.snap is None or snap.seq != self.snap.seq:
            n = max(1, int(round(self.f_h / snap.rate)))
            kt = min(max(snap.k, self.kmin), self.kmax)
            if self.snap is None:
                self.ramp, self.blend, self.left, self.n = local.StiffnessRamp(kt), np.zeros(3), 0, 1
            else:
                f_old = local.model_force(self.snap, x, self.ramp.k, self.proxy)[0]
                if snap.kind == "topological" and self.proxy is not None:
                    self.proxy = local.project_feasible(snap.normals, snap.d, self.proxy)
                self.blend = f_old - local.model_force(snap, x, self.ramp.k, self.proxy)[0]
                self.left = self.n = n
                self.ramp.retarget(kt, n)
            self.snap = snap
        k = self.ramp.tick()
        f, d, self.proxy = local.model_force(self.snap, x, k, self.proxy)
        if self.left > 0:
            f = f + self.blend * (self.left / self.n)
            self.left -= 1
        mag = np.linalg.norm(f)
        if mag > self.F:
            f = f * (self.F / mag)
        df = f - self.f_prev
        if np.linalg.norm(df) > self.dF:
            f = self.f_prev + df * (self.dF / np.linalg.norm(df))
        self.f_prev = f
        return f, d, k


@pytest.mark.parametrize("kind", local.MODEL_KINDS)
def test_renderer_fast_path_matches_the_reference(kind):
    rng = np.random.default_rng(11)
    fast, ref = local.Renderer(1000.0, 3.0, 900.0, 0.2, 10.0), _ReferenceRenderer(1000.0, 3.0, 900.0, 0.2, 10.0)
    snaps = []
    for i in range(30):  # a drifting surface under a probe pressing in and sliding (20 ticks per update)
        n = np.array([0.2 * np.sin(i / 5), 0.1, 1.0])
        n /= np.linalg.norm(n)
        base = dict(seq=i, t_phys=i / 50, t_wall=0.0, k=float(rng.uniform(100, 1500)), x_ref=np.zeros(3), f_ref=n * (0 if i < 3 else 1.0), rate=50.0)
        if kind == "plane":
            snaps.append(local.PlaneModel(**base, n=n, a=-0.001 * i / 30))
        elif kind == "sphere":
            snaps.append(local.SphereModel(**base, o=-0.05 * n, r=0.05 - 0.0001 * i))
        else:
            N, d = _random_patch(rng, 7)
            N[0] = n
            snaps.append(local.TopologicalModel(**base, normals=N, d=d * 0.2 - 0.0003 * i, facets=np.arange(7)))
    fmax = 0.0
    for t in range(600):
        x = np.array([0.004 * np.sin(t / 90), 0.002 * np.cos(t / 70), 0.006 - 0.012 * min(t, 400) / 400])
        f1, d1, k1 = fast.tick(x, snaps[t // 20])
        f2, d2, k2 = ref.tick(x, snaps[t // 20])
        np.testing.assert_allclose(f1, f2, rtol=0, atol=1e-11)
        assert d1 == pytest.approx(d2, abs=1e-13) and k1 == k2
        fmax = max(fmax, float(np.linalg.norm(f2)))
    assert fmax > 0.5  # the probe really pressed in


def test_fast_device_matches_numpy_interpolation():
    sc = devices.Script.from_segments([0.01, 0.0, 0.02], [(0.5, [0, 0, -0.01]), (0.25, [0.003, 0, 0]), (1.0, [0, 0, 0.01])], repeat=True)
    for t in np.r_[np.linspace(-0.5, 4.0, 997), sc.times]:
        tt = float(t) % float(sc.times[-1])
        np.testing.assert_array_equal(sc.position(t), [np.interp(tt, sc.times, sc.positions[:, j]) for j in range(3)])
    dev = devices.SimulatedDevice(sc, devices.Hand(0.1, 300.0, 6.0))
    x, v, f, work = sc.position(0.0), sc.velocity(0.0), np.zeros(3), 0.0  # m ẍ = k (p − x) + c (ṗ − ẋ) + F, semi-implicit Euler
    for i in range(1, 400):
        t = i * 1e-3
        for tn in (t - 5e-4, t):
            v = v + 5e-4 * (300.0 * (sc.position(tn) - x) + 6.0 * (sc.velocity(tn) - v) + f) / 0.1
            work += f @ (5e-4 * v)
            x = x + 5e-4 * v
        np.testing.assert_allclose(dev.read_position(t), x, rtol=0, atol=1e-15)
        f = np.array([0.0, 0.0, 2.0 * np.sin(i / 30)])
        dev.write_force(f, t)
    assert dev.work == pytest.approx(work, rel=1e-12)
