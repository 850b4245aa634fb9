"""Generate the SYNTHETIC echographic image stack data/echo_synthetic.h5 used by the haptic
thigh exam (tissuejax haptic thigh_exam): three probe sites along the thigh section, four
probe pressures each (0, 2, 5, 10 kPa), 64 x 64 uint8 procedural B-mode-like images (speckle,
skin, fat, fascia, muscle texture, femur arc with acoustic shadow; soft layers compress with
pressure).  Not ultrasound data.  Prints one JSON line (file, size, sites, pressures).

    python experiments/make_echo_images.py [--out data/echo_synthetic.h5] [--size 64] [--seed 6]
"""

import argparse
import json
import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import tissuejax  # noqa: E402
from tissuejax.haptics import echo  # noqa: E402


tissuejax.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "echo_synthetic.h5"))
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--seed", type=int, default=6)
    a = ap.parse_args()
    atlas = echo.synthetic_atlas(a.size, a.size, seed=a.seed)
    path = echo.write_atlas(a.out, atlas)
    site = next(iter(atlas.sites.values()))
    print(
        json.dumps(
            {
                "file": str(path),
                "bytes": os.path.getsize(path),
                "synthetic": True,
                "sites": list(atlas.sites),
                "pressures_Pa": site.pressures.tolist(),
                "image_shape": list(site.images.shape[1:]),
                "seed": a.seed,
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
            }
        )
    )


if __name__ == "__main__":
    main()
