"""Error against run time (issue 7 part 1): every model x solver x resolution x tolerance on the
beam sag (BENCHMARKS S1), a sphere indenting a layered slab and a probe indenting the thigh-like
cylinder, error against a fine-mesh classic neo-Hookean reference.

    python experiments/error_vs_runtime.py [--quick] [--out DIR]

Writes DIR/error_vs_runtime.{csv,md}, pareto.png, summary.md, meta.json and the cached references
(reference_*.npz; delete them to recompute).  Prints one JSON object per run (machine, jax
version, compile time separately from steady-state time in meta.json / the rows).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from tissuejax.studies import error_runtime  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small configuration (beam only, 3 models, 2 solvers; ~1 min)")
    ap.add_argument("--out", default="tissuejax-studies", help="output directory (default ./tissuejax-studies/)")
    a = ap.parse_args(argv)
    cfg = error_runtime.QUICK if a.quick else error_runtime.FULL
    out = os.path.join(a.out, "error_vs_runtime") if not a.quick else os.path.join(a.out, "error_vs_runtime_quick")
    res = error_runtime.run_study(cfg, out)
    print(
        json.dumps(
            {
                "study": "error_vs_runtime",
                "config": cfg.name,
                "machine": platform.platform(),
                "cpu_count": os.cpu_count(),
                "jax_version": jax.__version__,
                "rows": len(res["rows"]),
                "total_s": res["meta"]["total_s"],
                "outputs": {k: str(v) for k, v in res["paths"].items()},
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
