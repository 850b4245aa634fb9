"""Haptic loop benchmark (issue 6): the thigh exam (plane local model) and the liver-like
palpation (topological local model) with implicit FEM physics at 60 Hz and at 150 Hz, the
simulated hand as device, real threads.  One JSON line per (scene, physics rate): haptic
rate, tick latency p50/p99/p99.9/max (target p99 <= 1 ms), deadlines met (target >= 99.9 %),
largest force step vs the device limit, physics rate achieved, model age, and the local
model's RMS force error against the full model at the same probe positions (% of peak force;
aim <= 5 %).  Compile time (the physics adapter's prepare) is reported separately.

    python experiments/bench_haptic.py [--duration 30] [--scenes thigh_exam liver_palpation] [--rates 60 150]
                                       [--backend process|thread] [--no-affinity] [--spin SECONDS]

``--backend process`` (default) runs the physics in its own process (shared-memory snapshots,
haptic thread pinned to its own core); ``thread`` is the single-process two-thread loop.

Timings depend on the machine's load: on a shared machine they are pessimistic.  A zero-work
scheduler probe (``--probe``, default 10 s, printed first and stored under machine) measures
the floor the OS/hypervisor leaves: deadlines it misses no haptic code can meet.  It runs twice:
idle, and while a process keeps the physics cores busy (``--no-loaded-probe`` skips that one),
since the runs themselves load the other core.  Each line also gives the hypervisor's steal time
and the interrupt time per CPU during the loop (/proc/stat, in 10 ms clock ticks).
"""

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

import tissuejax  # noqa: E402
from tissuejax.haptics import config  # noqa: E402
from tissuejax.haptics.loop import HapticLoop  # noqa: E402

tissuejax.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)


_BURN = """
import time, numpy as np
a = np.random.default_rng(0).random((256, 256))
t_end = time.perf_counter() + {seconds}
while time.perf_counter() < t_end:  # dense products, as the physics process's XLA kernels
    a = a @ a
    a /= np.abs(a).max()
"""


def cpu_times() -> dict[int, tuple[int, int]]:
    """Per CPU (steal, irq + softirq) from /proc/stat, in clock ticks (USER_HZ); {} where
    unavailable.  Steal is time the hypervisor ran something else on this vCPU: a haptic tick
    due then starts late whatever the loop does."""
    out = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith("cpu") and line[3].isdigit():
                    v = line.split()
                    out[int(v[0][3:])] = (int(v[8]), int(v[6]) + int(v[7]))
    except (OSError, IndexError, ValueError):
        return {}
    return out


def cpu_time_delta(before: dict, after: dict) -> dict:
    """{"cpuN": {"steal_ms": …, "irq_ms": …}} between two :func:`cpu_times` readings."""
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    return {f"cpu{c}": {"steal_ms": round(1e3 * (after[c][0] - b[0]) / hz, 1), "irq_ms": round(1e3 * (after[c][1] - b[1]) / hz, 1)} for c, b in before.items() if c in after}


def scheduler_probe(seconds: float, rate: float = 1000.0, loaded: bool = False) -> dict:
    """The machine's floor: the loop's scheduler (same core, priority and 0.6-period pure spin as
    the process backend's haptic thread) with no work at all.  Deadlines it misses are wake-up
    delays of the OS / hypervisor that no haptic code can avoid.  ``loaded``: meanwhile a
    process on the physics cores runs dense matrix products (a stand-in for the physics
    process's load: the haptic core's floor while the other core is busy)."""
    import subprocess
    import threading

    import numpy as np

    from tissuejax.haptics.loop import cpu_plan, raise_priority, wait_until

    out = {}
    burner = None
    if loaded:
        _, phys_cpus = cpu_plan(True)
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        burner = subprocess.Popen([sys.executable, "-c", _BURN.format(seconds=seconds + 2.0)], env=env)
        if phys_cpus:
            os.sched_setaffinity(burner.pid, phys_cpus)
        time.sleep(1.0)  # numpy imported, the products running
        out["load"] = {"process": "numpy 256x256 products", "cpus": sorted(phys_cpus) if phys_cpus else None}

    def body():
        cpus, _ = cpu_plan(True)
        if cpus:
            os.sched_setaffinity(0, cpus)
        out["priority"] = raise_priority("auto")
        n = int(seconds * rate)
        lat = np.zeros(n)
        T = 1.0 / rate
        t0 = time.perf_counter() + 0.01
        for i in range(n):
            ts = t0 + i * T
            wait_until(ts, 0.6 * T, False)
            lat[i] = time.perf_counter() - ts
        out.update(
            {
                "probe_s": seconds,
                "cpus": sorted(cpus) if cpus else None,
                "late_fraction": float(np.mean(lat > T)),
                "deadlines_met_percent": round(100 * float(np.mean(lat <= T)), 3),
                "wake_latency_ms_p99": round(float(np.percentile(lat, 99)) * 1e3, 4),
                "wake_latency_ms_max": round(float(lat.max()) * 1e3, 3),
                "load_avg_1min": round(os.getloadavg()[0], 2),
            }
        )

    th = threading.Thread(target=body)
    c0 = cpu_times()
    th.start()
    th.join()
    out["cpu_time_during_probe"] = cpu_time_delta(c0, cpu_times())
    if burner is not None:
        burner.kill()
        burner.wait()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of haptic loop per run (default 30)")
    ap.add_argument("--scenes", nargs="+", default=["thigh_exam", "liver_palpation"])
    ap.add_argument("--rates", nargs="+", type=float, default=[60.0, 150.0], help="physics rates [Hz]")
    ap.add_argument("--backend", choices=["process", "thread"], default="process", help="physics backend (default process)")
    ap.add_argument("--no-affinity", action="store_true", help="process backend: do not pin the haptic thread / physics process to cores")
    ap.add_argument("--no-xla-single-thread", action="store_true", help="process backend: leave XLA's intra-op threading as it is")
    ap.add_argument("--spin", type=float, default=None, help="scheduler spin window [s] (default: the loop's)")
    ap.add_argument("--probe", type=float, default=10.0, help="seconds of the zero-work scheduler probe (0: none)")
    ap.add_argument("--no-loaded-probe", action="store_true", help="skip the second probe, run while a process keeps the physics cores busy with dense products")
    a = ap.parse_args()
    machine = {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "load_avg_1min_at_start": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    if a.probe > 0:
        machine["scheduler_probe"] = scheduler_probe(a.probe)
        print(json.dumps({"bench": "haptic_scheduler_probe", **machine["scheduler_probe"]}), flush=True)
        if not a.no_loaded_probe:
            machine["scheduler_probe_loaded"] = scheduler_probe(a.probe, loaded=True)
            print(json.dumps({"bench": "haptic_scheduler_probe_loaded", **machine["scheduler_probe_loaded"]}), flush=True)
    for name in a.scenes:
        for rate in a.rates:
            ov = [f"loop.physics_rate={rate}", f"loop.physics_backend={a.backend}"]
            if a.no_affinity:
                ov.append("loop.cpu_affinity=false")
            hs = config.load_haptic_scene(name, ov)
            opts = dataclasses.replace(hs.loop, xla_single_thread=not a.no_xla_single_thread, spin=a.spin)
            dev = config.make_device(hs)
            load0 = os.getloadavg()[0]
            if a.backend == "process":
                lp = HapticLoop(config.physics_recipe(hs), dev, opts)  # built and compiled in the physics process
            else:
                adapter = config.make_physics(hs)
                lp = HapticLoop(adapter, dev, opts)
                t0 = time.perf_counter()
                adapter.prepare()  # compile (run() calls it again: cached)
                compile_s = time.perf_counter() - t0
            c0 = {}

            def at_start():  # /proc/stat when the haptic clock starts (after the physics compile)
                if lp.started.wait(600):
                    c0.update(cpu_times())

            import threading

            watcher = threading.Thread(target=at_start, daemon=True)
            watcher.start()
            run = lp.run(a.duration)
            cpu_dt = cpu_time_delta(c0, cpu_times())
            st = run.statistics()
            h, ph, lm = st["haptic"], st["physics"], st["local_model"]
            if a.backend == "process":
                compile_s = ph["compile_s"]
            print(
                json.dumps(
                    {
                        "bench": "haptic_loop",
                        "scene": name,
                        "model": hs.model,
                        "physics_rate_target_hz": rate,
                        "duration_s": a.duration,
                        "physics_backend": a.backend,
                        "cpu_affinity": opts.cpu_affinity,
                        "haptic_cpus": h["cpus"],
                        "physics_cpus": ph.get("cpus"),
                        "xla_flags": ph.get("xla_flags"),
                        "spin_ms": None if opts.spin is None else opts.spin * 1e3,
                        "load_avg_1min_before_run": round(load0, 2),
                        "load_avg_1min_after_run": round(os.getloadavg()[0], 2),
                        "compile_s": round(compile_s, 2),
                        "haptic_rate_hz": round(h["achieved_rate_hz"], 2),
                        "tick_latency_ms": {k: round(v, 4) for k, v in h["latency_ms"].items()},
                        "tick_work_ms_p50": round(h["work_ms"]["p50"], 4),
                        "tick_work_ms_p99": round(h["work_ms"]["p99"], 4),
                        "snapshot_retries": h["snapshot_retries"],
                        "deadlines_met_percent": round(100 * h["deadlines_met_fraction"], 3),
                        "missed_deadlines": h["missed_deadlines"],
                        "max_force_step_N": round(h["max_force_step_N"], 4),
                        "device_max_force_step_N": hs.limits.max_force_step,
                        "max_force_N": round(h["max_force_N"], 3),
                        "device_max_force_N": hs.limits.max_force,
                        "thread_priority": h["thread_priority"],
                        "physics_rate_hz": round(ph["achieved_rate_hz"], 2),
                        "physics_step_ms": {k: round(v, 2) for k, v in ph["step_ms"].items()},
                        "model_age_ms": {k: round(v, 2) for k, v in h["model_age_ms"].items()},
                        "local_model_rms_error_percent_of_peak": round(lm["rms_error_percent_of_peak"], 3),
                        "local_model_rms_error_N": round(lm["rms_error_N"], 5),
                        "peak_force_N": round(lm["peak_force_N"], 4),
                        "contact_updates": lm["contact_steps"],
                        "cpu_time_during_run": cpu_dt,
                        "machine": machine,
                    }
                ),
                flush=True,
            )


if __name__ == "__main__":  # required: the physics process is spawned and re-imports this file
    main()
