r"""Echographic exam (seed §V, SPEC §10): images stored at known probe pressures, interpolated by
the current probe pressure, per acquisition site, and blended over sites.

Atlas file (HDF5, :func:`write_atlas` / :func:`read_atlas`), ``format = "tissuejax-echo-atlas"``:
root attrs ``synthetic`` (bool), ``description``; one group per site ``/sites/<name>`` with
``pressures`` (K,) [Pa] increasing, ``images`` (K, H, W) uint8 (all sites the same H, W) and
attrs ``position`` (3,) [m] (probe contact point of the acquisition).

Interpolation (SPEC §10):

    k = index with p_k ≤ p < p_{k+1} (clamped at the ends),   α = (p − p_k)/(p_{k+1} − p_k)
    I_s(p) = (1 − α) I_{s,k} + α I_{s,k+1}                     (float32, pixel-wise)
    I(x, p) = Σ_s w_s I_s(p) / Σ_s w_s,   w_s = 1/‖x − x_s‖²    (an exact hit takes that site)

then rounded to uint8.  :func:`synthetic_atlas` makes the labelled synthetic stack shipped in
``data/echo_synthetic.h5`` (by ``experiments/make_echo_images.py``): a B-mode-like speckle
image of skin, subcutaneous fat, a fascia line, muscle and the bright femur arc, whose layers
are compressed as the probe pressure grows (depth × 1/(1 + p/E_layer)).  It is NOT real
ultrasound.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = ["EchoAtlas", "EchoSite", "interpolate_site", "synthetic_atlas", "write_atlas", "read_atlas", "resolve_atlas", "write_exam_frames", "ATLAS_FORMAT"]

ATLAS_FORMAT = "tissuejax-echo-atlas"


@dataclasses.dataclass(frozen=True, eq=False)
class EchoSite:
    """One acquisition site: pressures (K,) [Pa] increasing, images (K,H,W) uint8, position (3,) [m]."""

    name: str
    pressures: np.ndarray
    images: np.ndarray
    position: np.ndarray

    def __post_init__(self):
        p = np.asarray(self.pressures, float)
        im = np.asarray(self.images)
        if p.ndim != 1 or p.size < 1 or im.ndim != 3 or im.shape[0] != p.size:
            raise ValueError(f"site {self.name!r}: need pressures (K,) and images (K, H, W), got {p.shape} and {im.shape}")
        if p.size > 1 and np.any(np.diff(p) <= 0):
            raise ValueError(f"site {self.name!r}: pressures must be strictly increasing, got {p.tolist()}")
        if im.dtype != np.uint8:
            raise ValueError(f"site {self.name!r}: images must be uint8, got {im.dtype}")
        object.__setattr__(self, "pressures", p)
        object.__setattr__(self, "position", np.asarray(self.position, float).reshape(3))


def interpolate_site(site: EchoSite, p: float) -> np.ndarray:
    """I_s(p) (H, W) float32: linear blend of the two images bracketing pressure p [Pa]
    (clamped outside the acquired range)."""
    P = site.pressures
    if not np.isfinite(p):
        raise ValueError(f"probe pressure must be finite, got {p}")
    if P.size == 1 or p <= P[0]:
        return site.images[0].astype(np.float32)
    if p >= P[-1]:
        return site.images[-1].astype(np.float32)
    k = int(np.searchsorted(P, p, side="right") - 1)
    a = np.float32((p - P[k]) / (P[k + 1] - P[k]))
    return (1 - a) * site.images[k].astype(np.float32) + a * site.images[k + 1].astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class EchoAtlas:
    """Sites (name → :class:`EchoSite`), ``synthetic`` flag and description."""

    sites: Mapping[str, EchoSite]
    synthetic: bool = True
    description: str = ""

    def __post_init__(self):
        if not self.sites:
            raise ValueError("an echo atlas needs at least one site")
        shapes = {s.images.shape[1:] for s in self.sites.values()}
        if len(shapes) != 1:
            raise ValueError(f"all sites need the same image size, got {sorted(shapes)}")

    def render(self, x_probe: np.ndarray, pressure: float) -> np.ndarray:
        """I(x, p) (H, W) uint8 (module docstring)."""
        x = np.asarray(x_probe, float).reshape(3)
        acc, wsum = None, 0.0
        for s in self.sites.values():
            r2 = float(np.sum((x - s.position) ** 2))
            if r2 < 1e-18:
                return np.clip(np.rint(interpolate_site(s, pressure)), 0, 255).astype(np.uint8)
            w = 1.0 / r2
            img = interpolate_site(s, pressure)
            acc = w * img if acc is None else acc + w * img
            wsum += w
        return np.clip(np.rint(acc / wsum), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------
def _synthetic_image(rng: np.random.Generator, H: int, W: int, pressure: float, femur_depth: float, fat: float) -> np.ndarray:
    """One synthetic B-mode-like frame (uint8); depths in pixels at zero pressure."""
    z = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    xcol = np.arange(W, dtype=np.float64)[None, :] * np.ones((H, 1))
    c_fat = 1.0 / (1.0 + pressure / 4e3)  # soft layers compress more (E ~ 4 kPa fat, 20 kPa muscle)
    c_mus = 1.0 / (1.0 + pressure / 20e3)
    skin = 3.0
    fat_end = skin + fat * c_fat
    femur = fat_end + (femur_depth - skin - fat) * c_mus
    echo = np.full((H, W), 0.25)
    echo[z < skin] = 0.9  # skin: bright
    echo[(z >= skin) & (z < fat_end)] = 0.15  # fat: dark
    fascia = np.exp(-0.5 * ((z - fat_end) / 0.8) ** 2)
    echo += 0.6 * fascia
    muscle = (z >= fat_end) & (z < femur)
    echo[muscle] += 0.12 * np.sin(xcol[muscle] * 0.35 + z[muscle] * 0.9)  # fibre texture
    arc = femur + 0.004 * (xcol - W / 2) ** 2
    echo += 0.9 * np.exp(-0.5 * ((z - arc) / 1.0) ** 2)
    echo[z > arc + 2] *= 0.15  # acoustic shadow behind bone
    speckle = rng.rayleigh(0.6, size=(H, W))
    img = np.clip(echo * speckle * 255.0 / 1.2, 0, 255)
    return img.astype(np.uint8)


def synthetic_atlas(H: int = 64, W: int = 64, pressures=(0.0, 2e3, 5e3, 10e3), seed: int = 6) -> EchoAtlas:
    """The labelled synthetic image stack: three sites along the thigh section of the
    ``thigh_exam`` scene (probe on the skin at x = 0.075 m, z = 0.015/0.030/0.045 m), each
    imaged at ``pressures`` [Pa].  Deterministic for a given seed."""
    rng = np.random.default_rng(seed)
    sites = {}
    for j, (zc, fat, fem) in enumerate(((0.015, 14.0, 50.0), (0.030, 16.0, 52.0), (0.045, 12.0, 48.0))):
        imgs = np.stack([_synthetic_image(np.random.default_rng(seed * 100 + j * 10 + k), H, W, p, fem, fat) for k, p in enumerate(pressures)])
        sites[f"site{j}"] = EchoSite(f"site{j}", np.asarray(pressures, float), imgs, np.array([0.075, 0.0, zc]))
    del rng
    return EchoAtlas(sites, synthetic=True, description="SYNTHETIC echographic stack (tissuejax experiments/make_echo_images.py): procedural speckle images, not ultrasound data")


def write_atlas(path: str | Path, atlas: EchoAtlas) -> Path:
    """Write an atlas (module docstring) atomically, gzip-compressed."""
    import h5py

    from ..atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = ATLAS_FORMAT
            f.attrs["synthetic"] = bool(atlas.synthetic)
            f.attrs["description"] = atlas.description
            g = f.create_group("sites")
            for name, s in atlas.sites.items():
                sg = g.create_group(name)
                sg.create_dataset("pressures", data=s.pressures)
                sg.create_dataset("images", data=s.images, compression="gzip", compression_opts=6)
                sg.attrs["position"] = s.position
    return path


def read_atlas(path: str | Path) -> EchoAtlas:
    """Read and validate an atlas file."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"echo atlas not found: {path} (make it with: python experiments/make_echo_images.py)")
    with h5py.File(path, "r") as f:
        if f.attrs.get("format") != ATLAS_FORMAT:
            raise ValueError(f"{path} is not a tissuejax echo atlas (attribute format = {f.attrs.get('format')!r}, expected {ATLAS_FORMAT!r})")
        sites = {}
        for name, sg in f["sites"].items():
            sites[name] = EchoSite(name, sg["pressures"][()], sg["images"][()], sg.attrs["position"])
        return EchoAtlas(sites, bool(f.attrs.get("synthetic", False)), str(f.attrs.get("description", "")))


def resolve_atlas(spec: str, base_dir: Path) -> EchoAtlas:
    """``"synthetic"`` → :func:`synthetic_atlas`; else a path, tried relative to ``base_dir``,
    then to the project root (the directory above the ``tissuejax`` package)."""
    if spec == "synthetic":
        return synthetic_atlas()
    p = Path(spec)
    tried = [p] if p.is_absolute() else [base_dir / p, Path(__file__).resolve().parents[2] / p]
    for c in tried:
        if c.is_file():
            return read_atlas(c)
    raise FileNotFoundError(f'echo.atlas {spec!r} not found (tried {", ".join(str(c) for c in tried)}); make it with `python experiments/make_echo_images.py` or set echo.atlas = "synthetic"')


def write_exam_frames(hs: Any, run: Any, out: Path) -> dict[str, str]:
    """After a haptic run: render ``hs.echo['frames']`` interpolated frames at evenly spaced
    in-contact ticks (pressure = |F|/probe_area) — PNG with matplotlib, else .npy."""
    atlas = resolve_atlas(hs.echo["atlas"], hs.base_dir)
    area = float(hs.echo["probe_area"])
    fm = np.linalg.norm(run.force, axis=1)
    idx = np.nonzero(fm > 1e-3)[0]
    if idx.size == 0:
        idx = np.arange(run.t.size)
    picks = idx[np.linspace(0, idx.size - 1, int(hs.echo["frames"])).round().astype(int)] if idx.size else []
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from ..atomic import atomic_path

    files: dict[str, str] = {}
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        Figure = None
    for j, i in enumerate(picks):
        p = float(fm[i] / area)
        img = atlas.render(run.x[i], p)
        if Figure is not None:
            fig = Figure(figsize=(3.2, 3.4), layout="tight")
            FigureCanvasAgg(fig)
            ax = fig.add_subplot()
            ax.imshow(img, cmap="gray", vmin=0, vmax=255)
            ax.set_title(f"t = {run.t[i]:.2f} s, p = {p / 1e3:.2f} kPa" + (" (synthetic)" if atlas.synthetic else ""), fontsize=8)
            ax.axis("off")
            path = out / f"frame_{j}.png"
            with atomic_path(path) as tmp:
                fig.savefig(tmp, format="png", dpi=100)
        else:
            path = out / f"frame_{j}.npy"
            with atomic_path(path) as tmp:
                with open(tmp, "wb") as fh:
                    np.save(fh, img)
        files[f"echo_frame_{j}"] = str(path)
    return files
