"""``tissuejax haptic``: the 1 kHz haptic loop over a physics scene (:mod:`tissuejax.haptics`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .codes import EXIT_BAD_SCENE, EXIT_HAPTIC_LOOP, EXIT_INTERRUPTED, EXIT_OK


def _safety_line(sf: dict) -> str:
    """One console line of a haptic session's fail-safe figures (HapticRun.safety())."""
    f = sf.get("fault")
    line = f"safety  {sf['invalid_reads']} invalid device reads, {sf['limited_ticks']} ticks limited, {sf['zeroed_ticks']} ticks zeroed"
    if f:
        zero = f"zero force at t = {f['zero_force_t_s']:.4f} s" if f.get("zero_force_t_s") is not None else f"zero-force write FAILED ({f.get('zero_force_error')})"
        line += f"; fault {f['kind']} at t = {f['t_s']:.4f} s ({f['message']}); {zero}"
    return line


def _haptic(args: argparse.Namespace) -> int:
    """``tissuejax haptic SCENE``: run the 1 kHz haptic loop over a physics scene (tissuejax.haptics).
    Exit 4 when a loop thread failed (the device was left at zero force)."""
    from tissuejax.haptics import config as hcfg
    from tissuejax.haptics.devices import DeviceError
    from tissuejax.haptics.loop import HapticLoopError

    if args.list:
        for name in hcfg.list_builtin():
            print(f"{name:18s} {hcfg.load_haptic_scene(name).description}")
        return EXIT_OK
    if not args.scene:
        raise ValueError("tissuejax haptic needs a SCENE (a haptic .toml or a built-in name; see tissuejax haptic --list)")
    sets = list(args.set or []) + ([f"loop.physics_backend={args.physics_backend}"] if getattr(args, "physics_backend", None) else [])
    hs = hcfg.load_haptic_scene(args.scene, sets, args.physics_set or [])
    out = Path(args.out) if args.out else Path("tissuejax-out") / f"haptic-{hs.name}"
    from tissuejax.output import check_output_dir

    check_output_dir(out)  # before the physics is built and the device started (exit 5)
    try:
        summary = hcfg.run_haptic(hs, out, device=args.device, duration=args.duration, trajectory=args.trajectory)
    except DeviceError as err:
        print(f"tissuejax: error: {err}", file=sys.stderr)
        return EXIT_BAD_SCENE
    except HapticLoopError as err:
        print(f"tissuejax: haptic loop stopped: {str(err).splitlines()[0]}", file=sys.stderr)
        files = getattr(err, "files", {}) or {}
        if err.run is not None:
            print(f"  {_safety_line(err.run.safety())}", file=sys.stderr)
        if files:
            print("  recorded up to the fault, written:", file=sys.stderr)
            for kind, path in files.items():
                print(f"    {kind:12s} {path}", file=sys.stderr)
        return EXIT_HAPTIC_LOOP
    except hcfg.SessionInterrupted as err:
        print("tissuejax: haptic session interrupted; the device was set to zero force", file=sys.stderr)
        for kind, path in err.files.items():
            print(f"    {kind:12s} {path}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if args.json:
        print(json.dumps(summary, default=float))
        return EXIT_OK
    st = summary["statistics"]
    h, ph, lm = st["haptic"], st["physics"], st["local_model"]
    print(f"{summary['scene']}: {summary['duration_s']:.1f} s with device {summary['device']}")
    print(
        f"  haptic  {h['achieved_rate_hz']:.1f} Hz (target {h['target_rate_hz']:.0f}), tick latency p50/p99/p99.9/max "
        f"{h['latency_ms']['p50']:.3f}/{h['latency_ms']['p99']:.3f}/{h['latency_ms']['p99.9']:.3f}/{h['latency_ms']['max']:.3f} ms, "
        f"deadlines met {100 * h['deadlines_met_fraction']:.2f} %, largest force step {h['max_force_step_N']:.3f} N, thread priority {h['thread_priority']}"
    )
    print(
        f"  physics {ph['achieved_rate_hz']:.1f} Hz (target {ph['target_rate_hz']:.0f}), step p50 {ph['step_ms']['p50']:.1f} ms; "
        f"model age p50/max {h['model_age_ms']['p50']:.1f}/{h['model_age_ms']['max']:.1f} ms"
    )
    print(f"  local model RMS force error {lm['rms_error_percent_of_peak']:.2f} % of the peak {lm['peak_force_N']:.3f} N")
    print(f"  {_safety_line(st['safety'])}")
    print("files written:")
    for kind, path in summary["files"].items():
        print(f"  {kind:14s} {path}")
    return EXIT_OK
