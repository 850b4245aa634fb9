"""Stability on stiff and extreme cases (issue 7 part 2): Young's modulus 1e2..1e8 Pa, Poisson's
ratio 0.3..0.499, time steps 1e-4..1/20 s, compression to 70 %, one element pushed through
inversion, a near-degenerate element, springs 1e6x stiffer than their neighbours, zero / tiny
masses, huge tool velocities — for every model and solver, classified as converged / bounded /
energy decays / locking / clear error / divergence detected (or, a bug: SILENT NaN / silently wrong).

    python experiments/stability.py [--quick] [--out DIR]

Writes DIR/stability/stability.{csv,md,png}; prints one JSON object per case.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from tissuejax.studies import stability  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a handful of cases (~1 min)")
    ap.add_argument("--out", default="tissuejax-studies", help="output directory (default ./tissuejax-studies/)")
    a = ap.parse_args(argv)
    cfg = "quick" if a.quick else "full"
    res = stability.run_stability(cfg, os.path.join(a.out, "stability" if cfg == "full" else "stability_quick"), log=lambda s: print(s, file=sys.stderr, flush=True))
    for r in res["records"]:
        print(json.dumps(dataclasses.asdict(r), default=str))
    bugs = [r for r in res["records"] if r.outcome in ("SILENT NaN", "silently wrong")]
    print(
        json.dumps(
            {
                "study": "stability",
                "config": cfg,
                "machine": platform.platform(),
                "cpu_count": os.cpu_count(),
                "jax_version": jax.__version__,
                "cases": len(res["records"]),
                "bugs": len(bugs),
                "total_s": res["total_s"],
                "outputs": {k: str(v) for k, v in res["paths"].items()},
            }
        )
    )
    return 1 if bugs else 0


if __name__ == "__main__":
    raise SystemExit(main())
