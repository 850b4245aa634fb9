"""The haptic fail-safe: any fault (the device raises, returns NaN, jumps, stalls or goes stale;
the physics process dies or hangs) writes zero force within the tick that saw it (the watchdog:
within its limit), no non-finite force is ever written, and the recording up to the fault is
kept.  Device write timestamps (the loop's clock) measure every delay."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from tissuejax import output
from tissuejax.haptics import config, devices, loop
from tissuejax.haptics.process import PhysicsRecipe

from helpers import SCRIPT, FaultyDevice, HalfSpace

OPTS = loop.LoopOptions(physics_rate=60.0, physics_backend="process", startup_timeout=120.0)
RECIPE = PhysicsRecipe("helpers:half_space")
T_FAULT = 0.35  # s: the probe is ~7 mm into the half-space (a few N) when the device goes wrong
KINDS = {"raise": "device_error", "nan": "invalid_position", "jump": "position_jump", "stale": "stale_device", "stall": "haptic_stall"}


def _zero_after(dev: FaultyDevice, t_from: float) -> tuple[float, np.ndarray]:
    """The first write at or after ``t_from`` and a check that every later one is zero."""
    after = dev.writes_after(t_from)
    assert after, "no force was written after the fault"
    for _, f in after:
        assert np.all(f == 0.0), f
    return after[0]


def _check_session(dev: FaultyDevice, err: loop.HapticLoopError, kind: str, bound: float) -> None:
    assert err.fault is not None and err.fault.kind == kind, err.fault
    forces = dev.all_forces()
    assert np.all(np.isfinite(forces))  # never a non-finite force
    assert np.all(np.linalg.norm(forces, axis=1) <= dev.limits.max_force + 1e-12)
    before = [f for t, f in dev.writes if t < dev.t_first_fault]
    assert max(np.linalg.norm(f) for f in before) > 0.5  # the probe was pushing when the fault came
    t_zero, _ = _zero_after(dev, dev.t_first_fault)
    assert t_zero - dev.t_first_fault <= bound, (t_zero - dev.t_first_fault, bound)
    run = err.run  # the recording up to the fault
    assert run is not None and run.t.size >= int(0.9 * T_FAULT * 1000)
    assert run.t[-1] <= dev.t_first_fault + bound + 0.002
    assert np.all(np.isfinite(run.force))
    st = run.statistics()
    assert st["safety"]["fault"]["kind"] == kind and st["safety"]["zeroed_ticks"] >= 1
    assert st["safety"]["non_finite_forces_written"] == 0
    assert abs(st["safety"]["fault"]["t_s"] - dev.t_first_fault) <= bound


@pytest.mark.parametrize("mode,backend", [("raise", "process"), ("nan", "thread"), ("jump", "thread"), ("stale", "thread")])
def test_device_fault_zeroes_the_force_in_the_same_tick(mode, backend):
    # the haptic tick is the same code in both backends; the thread backend spares a process start
    dev = FaultyDevice(SCRIPT, mode, T_FAULT)
    physics = RECIPE if backend == "process" else HalfSpace()
    with pytest.raises(loop.HapticLoopError) as ei:
        loop.HapticLoop(physics, dev, loop.LoopOptions(physics_rate=60.0, physics_backend=backend, startup_timeout=120.0)).run(3.0)
    assert ei.value.thread == "haptic"
    _check_session(dev, ei.value, KINDS[mode], 0.002)  # the bound: 2 ms; the same tick is ~µs
    assert dev.t < T_FAULT + 0.5  # the session stopped at the fault, not after 3 s


def test_watchdog_zeroes_the_force_while_the_haptic_thread_is_stuck():
    # the first read after T_FAULT blocks 0.3 s (a hung driver call); the main thread's watchdog
    # (limit 4 ticks, poll 2 ms) writes zero while it is still blocked
    dev = FaultyDevice(SCRIPT, "stall", T_FAULT, stall=0.3)
    with pytest.raises(loop.HapticLoopError, match="haptic thread stalled") as ei:
        loop.HapticLoop(RECIPE, dev, loop.LoopOptions(physics_rate=60.0, physics_backend="process", startup_timeout=120.0, watchdog_ticks=4)).run(3.0)
    t_zero, _ = _zero_after(dev, dev.t_first_fault)
    assert t_zero - dev.t_first_fault < 0.3  # before the blocked call returned
    _check_session(dev, ei.value, "haptic_stall", 0.015)


def test_physics_thread_error_zeroes_the_force_at_once():
    dev = FaultyDevice(SCRIPT, "raise", 1e9)
    with pytest.raises(loop.HapticLoopError, match="physics thread failed") as ei:
        loop.HapticLoop(HalfSpace(fail_at=25), dev, loop.LoopOptions(physics_rate=60.0, physics_backend="thread")).run(3.0)
    f = ei.value.fault
    assert f.kind == "physics_error" and f.side == "physics"
    t_zero, _ = _zero_after(dev, f.t)
    assert t_zero - f.t < 0.002 and max(np.linalg.norm(F) for t, F in dev.writes if t < f.t) > 0.5


def test_killed_physics_process_gives_zero_force_within_10_ms():
    dev = FaultyDevice(SCRIPT, "raise", 1e9)  # never faults by itself: only timestamps writes
    lp = loop.HapticLoop(RECIPE, dev, OPTS)
    killed = {}

    def killer():
        while lp.physics_pid is None or not lp.started.is_set():
            time.sleep(0.005)
        time.sleep(0.35)
        killed["t"] = time.perf_counter() - lp._t0
        os.kill(lp.physics_pid, signal.SIGKILL)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    with pytest.raises(loop.HapticLoopError, match=r"died without reporting an exception") as ei:
        lp.run(5.0)
    th.join(1)
    assert ei.value.fault.kind == "physics_died"
    t_zero, _ = _zero_after(dev, ei.value.fault.t)
    delay = t_zero - killed["t"]
    assert delay <= 0.010, delay
    assert ei.value.run is not None and ei.value.run.t[-1] < killed["t"] + 0.05


def test_hung_physics_faults_after_the_physics_timeout():
    dev = FaultyDevice(SCRIPT, "raise", 1e9)
    recipe = PhysicsRecipe("helpers:half_space", kwargs={"hang_at": 20, "hang": 3.0})  # step 20 (~0.33 s) hangs
    with pytest.raises(loop.HapticLoopError, match="published no local model") as ei:
        loop.HapticLoop(recipe, dev, loop.LoopOptions(physics_rate=60.0, physics_backend="process", startup_timeout=120.0, physics_timeout=0.1)).run(5.0)
    f = ei.value.fault
    assert f.kind == "physics_stall" and 0.3 < f.t < 0.6
    t_zero, _ = _zero_after(dev, f.t)
    assert t_zero - f.t < 0.002


def test_loop_options_and_limits_validate_the_fail_safe_settings():
    with pytest.raises(ValueError, match="watchdog_ticks"):
        loop.LoopOptions(watchdog_ticks=1)
    with pytest.raises(ValueError, match="physics_timeout"):
        loop.LoopOptions(physics_timeout=0.0)
    with pytest.raises(ValueError, match="max_speed"):
        devices.DeviceLimits(max_speed=-1.0)


# ------------------------------------------------------------------------------------------
# recorded and simulated devices refuse or flag invalid samples
def _recording(tmp_path, gap=(2.0, 2.2)):
    t = np.arange(0.0, 4.0, 1e-3)
    p = np.stack([0.06 + 0 * t, 0.04 + 0 * t, 0.06 - 0.005 * t], axis=1)
    p[(t > gap[0]) & (t < gap[1])] = np.nan
    return devices.write_trajectory(tmp_path / "rec.h5", t, p), t, p


def test_recorded_device_refuses_gaps_unless_asked(tmp_path):
    path, t, p = _recording(tmp_path)
    with pytest.raises(devices.DeviceError, match=r"non-finite positions at rows 2001-2199 \(t = 2\.001-2\.199 s\).*gaps = \"interpolate\""):
        devices.RecordedDevice(path)
    with pytest.raises(devices.DeviceError, match="max_gap = 0.05 s"):  # a 0.2 s gap is too long to bridge
        devices.RecordedDevice(path, gaps="interpolate")
    dev = devices.RecordedDevice(path, gaps="interpolate", max_gap=0.5)
    x = dev.read_position(2.1)  # linear across the gap, never the first sample
    np.testing.assert_allclose(x, [0.06, 0.04, 0.06 - 0.005 * 2.1], atol=1e-12)
    assert np.linalg.norm(x - p[0]) > 0.01
    keep = devices.RecordedDevice(path, gaps="keep")
    assert np.all(np.isnan(keep.read_position(2.1))) and np.all(np.isfinite(keep.read_position(1.9)))
    assert keep.gaps == [(pytest.approx(2.0), pytest.approx(2.2))]
    q = p.copy()
    q[:] = np.nan
    devices.write_trajectory(tmp_path / "all_nan.h5", t, q)
    with pytest.raises(devices.DeviceError, match="every position"):
        devices.RecordedDevice(tmp_path / "all_nan.h5", gaps="keep")


def test_simulated_device_refuses_and_counts_non_finite_forces():
    dev = devices.SimulatedDevice(SCRIPT)
    dev.write_force(np.array([0.0, np.nan, 1.0]), 0.0)
    dev.write_force(np.array([1.0, 2.0]), 0.0)
    assert dev.rejected_forces == 2 and np.all(dev.force == 0.0)
    dev.write_force(np.array([0.0, 0.0, 1.0]), 0.0)
    assert dev.rejected_forces == 2 and dev.force[2] == 1.0


# ------------------------------------------------------------------------------------------
# real scenes: the session writes what it recorded up to the fault, stats.json names it
def _scene_session(name, mode, tmp_path, t_fault=2.0):
    hs = config.load_haptic_scene(name)
    dev = FaultyDevice(hs.script, mode, t_fault, hand=hs.hand, limits=hs.limits)
    out = tmp_path / name
    with pytest.raises(loop.HapticLoopError) as ei:
        config.run_haptic(hs, out, device=dev, duration=3.0)
    err = ei.value
    return dev, err, out


def _check_outputs(dev, err, out, kind, bound):
    _check_session_real(dev, err, kind, bound)
    assert set(err.files) >= {"stats", "haptic"}
    st = json.loads((out / "stats.json").read_text())
    assert st["safety"]["fault"]["kind"] == kind and st["safety"]["fault"]["zero_force_t_s"] is not None
    assert st["haptic"]["ticks"] == err.run.t.size
    h = output.read_results(out / "haptic.h5")
    assert h["times"].size == err.run.t.size and h["times"][-1] <= dev.t_first_fault + bound + 0.002
    assert np.all(np.isfinite(h["tool_forces"]))


def _check_session_real(dev, err, kind, bound):
    assert err.fault is not None and err.fault.kind == kind, err.fault
    forces = dev.all_forces()
    assert np.all(np.isfinite(forces))
    before = [f for t, f in dev.writes if t < dev.t_first_fault]
    assert max(np.linalg.norm(f) for f in before) > 0.3  # in contact: the device was pushing
    t_zero, _ = _zero_after(dev, dev.t_first_fault)
    assert t_zero - dev.t_first_fault <= bound


@pytest.mark.slow  # ~30 s (the physics process compiles the thigh scene); the matrix below runs every fault in both scenes
def test_thigh_exam_device_error_keeps_the_recording(tmp_path):
    dev, err, out = _scene_session("thigh_exam", "raise", tmp_path)
    _check_outputs(dev, err, out, "device_error", 0.002)


@pytest.mark.slow  # ~30 s, as above
def test_liver_palpation_nan_position_keeps_the_recording(tmp_path):
    dev, err, out = _scene_session("liver_palpation", "nan", tmp_path)
    _check_outputs(dev, err, out, "invalid_position", 0.002)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["thigh_exam", "liver_palpation"])
@pytest.mark.parametrize("mode", ["raise", "nan", "jump", "stall", "stale"])
def test_every_fault_in_both_scenes(name, mode, tmp_path):
    dev, err, out = _scene_session(name, mode, tmp_path)
    _check_outputs(dev, err, out, KINDS[mode], 0.015 if mode == "stall" else 0.002)


# ------------------------------------------------------------------------------------------
# Ctrl-C and SIGTERM on `tissuejax haptic`: zero force first, the recording so far written, exit 130
_CHILD = r"""
import json, sys
sys.path.insert(0, {tests!r})
from helpers import HalfSpace
from tissuejax import cli
from tissuejax.haptics import config

made = {{}}
make_device = config.make_device


def device(hs, kind=None, recorded=None):
    made["d"] = make_device(hs, kind, recorded)
    return made["d"]


class Announced(HalfSpace):
    def prepare(self):
        print("PREPARED", flush=True)
        return super().prepare()


config.make_device = device
config.make_physics = lambda hs: Announced()
rc = cli.main(["haptic", {scene!r}, "--physics-backend", "thread", "--duration", "30", "--out", {out!r}])
print(json.dumps({{"rc": rc, "force": made["d"].force.tolist(), "t": made["d"].t}}), flush=True)
sys.exit(rc)
"""

_HAPTIC_TOML = """
[haptic]
name = "halfspace_session"
physics = "{physics}"
tool = "probe"
[loop]
physics_backend = "thread"
[device.script]
start = [0.0, 0.0, 0.01]
repeat = true
moves = [{{ duration = 0.3, move = [0.0, 0.0, -0.02] }}, {{ duration = 0.3, move = [0.0, 0.0, 0.02] }}]
"""


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupting_a_haptic_session_zeroes_the_force_and_writes_the_recording(sig, tmp_path):
    import subprocess
    import sys
    from importlib import resources

    physics = resources.files("tissuejax") / "scenes" / "haptic" / "thigh_exam_physics.toml"
    scene = tmp_path / "session.toml"
    scene.write_text(_HAPTIC_TOML.format(physics=str(physics)))
    out = tmp_path / "out"
    code = _CHILD.format(tests=os.path.dirname(os.path.abspath(__file__)), scene=str(scene), out=str(out))
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "PREPARED"
    time.sleep(0.8)  # the probe is pressing into the half-space at t ≈ 0.2-0.5 s of each 0.6 s cycle
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, (stdout, stderr)
    res = json.loads(stdout.strip().splitlines()[-1])
    assert res["rc"] == 130 and res["force"] == [0.0, 0.0, 0.0]
    assert "interrupted" in stderr and "stats" in stderr
    st = json.loads((out / "stats.json").read_text())
    assert st["safety"]["interrupted"] is True and st["safety"]["fault"] is None
    h = output.read_results(out / "haptic.h5")
    assert 0.5 < h["times"][-1] < 5.0 and np.max(np.linalg.norm(h["tool_forces"][:, 0], axis=1)) > 0.5
