"""Make the shipped SYNTHETIC recording ``data/thigh_indentation.h5``.

An echographic probe (12 × 40 mm face) is pressed normal to the skin of a thigh-like coaxial
cylinder (rigid femur r = 15 mm, soft tissue to r = 75 mm, 2 mm skin) at 8 sites around the
circumference, loading to 7 mm, holding 2 s and unloading, at 2 mm/s and at 8 mm/s.

Generator (deliberately of *higher fidelity* than the fitted models):

* per site, the static force–depth curve F_e(δ) of a finely meshed graded thigh sector
  (:func:`tissuejax.identify.geometry.thigh_sector`, ±50°, ±60 mm, ~3,500 nodes), the stable
  neo-Hookean law (Smith et al. 2018; the classic log-J law stops with J ≤ 0 in the line search's
  trial states under the probe), a soft-tissue Young's modulus that varies *continuously* with
  the polar angle, E(θ) = E0 (1 + a1 cos(θ − φ1) + a2 cos(2θ − φ2)) (element-wise), a stiffer
  skin, ν = 0.45 — 24 equilibrium solves per site (tissuejax.solvers.static.equilibrium,
  the probe as a rigid tool with penalty contact);
* quasi-linear viscoelasticity (Fung QLV) with a two-term Prony relaxation function applied to
  F_e(δ(t)) (PCHIP interpolation in δ);
* the probe is misaligned: at every site its true axis is tilted by ~2° and offset by ~0.5 mm
  from the nominal pose stored in the file;
* sensor: white force noise (σ = 0.02 N), a slow drift (offset and linear rate per trial),
  displacement encoder noise (σ = 2 µm); the measured force can go slightly negative where the
  probe has lost contact.

The parameters sit in the in-vivo lower-limb ranges of VALIDATION §2.5 (initial modulus
0.2–58 kPa, τ 0.05–9 s).  The ground truth (E at every site, the field, the skin, ν, Prony
terms, the misalignments, noise) and these settings are stored in the file (``/ground_truth``,
``/generator``).  Resumable: each site's curve is cached (``--cache``); a rerun skips the solved
sites.  ``python experiments/make_thigh_data.py [--out data/thigh_indentation.h5] [--quick]``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import tissuejax  # noqa: E402

tissuejax.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)
from tissuejax import terms, tools  # noqa: E402
from tissuejax.identify import recording  # noqa: E402
from tissuejax.identify import geometry as G  # noqa: E402
from tissuejax.identify import synthetic as SY  # noqa: E402
from tissuejax.models import fem  # noqa: E402
from tissuejax.solvers import static  # noqa: E402
from tissuejax.solvers import system as S  # noqa: E402
from tissuejax.solvers.newton import NewtonOptions  # noqa: E402

SETTINGS = {
    "thigh": {"bone_radius": 0.015, "outer_radius": 0.075, "length": 0.16, "skin_thickness": 0.002},
    "probe": {"kind": "echographic", "width": 0.012, "length": 0.040},
    "n_sites": 8,
    "depth": 0.007,
    "speeds": [["slow", 0.002], ["fast", 0.008]],
    "hold": 2.0,
    "rate_hz": 50.0,
    "E_field": {"E0": 20e3, "a1": 0.35, "phi1": 0.5, "a2": 0.10, "phi2": -1.0},
    "E_skin": 60e3,
    "nu": 0.45,
    "law": "stable_neohookean",
    "prony": {"g": [0.25, 0.15], "tau": [0.5, 5.0]},
    "sector": {"half_angle_deg": 50.0, "half_length": 0.06, "n_r": 8, "n_theta": 20, "n_z": 16, "n_skin": 1, "radial_ratio": 1.3, "grading": 1.6},
    "n_levels": 24,
    "contact": {"stiffness": 1e8, "eps": 2e-4},
    "misalignment": {"tilt_deg_std": 2.0, "offset_std": 5e-4},
    "noise": {"force_std": 0.02, "drift_offset_std": 0.01, "drift_rate_std": 0.004, "displacement_std": 2e-6},
    "seed": 20240607,
}


def E_of_theta(theta, f):
    """Soft-tissue Young's modulus [Pa] at polar angle θ [rad]."""
    return f["E0"] * (1.0 + f["a1"] * np.cos(theta - f["phi1"]) + f["a2"] * np.cos(2 * theta - f["phi2"]))


def site_curve(st, mesh, body, system, cand, w, angle, cp, d, ax, depths, opts):
    """F_e at ``depths`` for a probe at pose (cp, d, ax) in the sector frame of a site at ``angle``."""
    cent = mesh.nodes[mesh.tets].mean(axis=1)
    el_angle = np.arctan2(cent[:, 1], cent[:, 0]) + angle
    E = np.where(mesh.regions == 1, st["E_skin"], E_of_theta(el_angle, st["E_field"]))
    params = fem.make_params(mesh, E=E, nu=st["nu"], rho=1050.0)
    probe = recording.Probe(**st["probe"])
    contact = {k: jnp.asarray(v) for k, v in st["contact"].items()}

    @jax.jit
    def solve(x, xp, dep):
        tool = G.probe_tool(probe, cp, d, ax, dep)
        prm = {"body": params, "probe": {"tool": tool, **contact}}
        xn, info = static.equilibrium(system, prm, 2.0 * x - xp, options=opts)
        F = -tools.reaction_force(xn, tool, prm["probe"], nodes=cand, weights=w) @ d
        return xn, F, info.converged, info.iterations

    x = xp = jnp.asarray(mesh.nodes)
    F = [0.0]
    for dep in depths[1:]:
        t0 = time.perf_counter()
        xn, f, ok, it = solve(x, xp, jnp.asarray(dep))
        print(f"    depth {dep * 1e3:5.2f} mm: F_e = {float(f):.4f} N, {int(it)} Newton iterations, {time.perf_counter() - t0:.1f} s", flush=True)
        if not bool(ok):
            raise RuntimeError(f"site solve did not converge at depth {dep * 1e3:.2f} mm ({int(it)} iterations)")
        xp, x = x, xn
        F.append(float(f))
    return np.asarray(F)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "data" / "thigh_indentation.h5"))
    ap.add_argument("--cache", default=os.path.expanduser("~/.cache/tissuejax/make_thigh_data"))
    ap.add_argument("--quick", action="store_true", help="coarse sector and fewer levels (a smoke test, not the shipped file)")
    args = ap.parse_args(argv)
    st = json.loads(json.dumps(SETTINGS))
    if args.quick:
        st["sector"].update(n_r=5, n_theta=10, n_z=8)
        st["n_levels"] = 10
    key = hashlib.sha1(json.dumps(st, sort_keys=True).encode()).hexdigest()[:12]
    cache = Path(args.cache) / key
    cache.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(st["seed"])
    sec = dict(st["sector"])
    sec["half_angle"] = math.radians(sec.pop("half_angle_deg"))
    th = st["thigh"]
    mesh = G.thigh_sector(bone_radius=th["bone_radius"], outer_radius=th["outer_radius"], skin_thickness=th["skin_thickness"], **sec)
    body = fem.make_body(mesh, st["law"])
    fixed = np.zeros(mesh.n_nodes, bool)
    fixed[mesh.node_sets["fixed"]] = True
    cand, w = G.outer_surface_areas(mesh)
    system = S.make_system([terms.fem_term("body", body), terms.tool_term("probe", cand, mesh.n_nodes, w)], np.ones(mesh.n_nodes), fixed)
    # CG preconditioned by a lagged sparse LU (refactored only when CG needs > 20 iterations):
    # about one factorisation per depth instead of one per Newton iteration
    opts = NewtonOptions(linear="cg", precond="lu", rtol=1e-8, atol=1e-12, max_iter=40, lin_rtol=1e-8, lin_maxiter=400, project="auto")
    print(f"generator mesh: {mesh.summary()}", flush=True)
    skeleton = SY.thigh_recording(st["n_sites"], depth=st["depth"], speeds=[tuple(s) for s in st["speeds"]], hold=st["hold"], rate_hz=st["rate_hz"], thigh=th, probe=recording.Probe(**st["probe"]))
    mis = st["misalignment"]
    truth_sites = {}
    forces = []
    t_start = time.perf_counter()
    for k, site in enumerate(skeleton.sites):
        angle = G.site_angle(site.contact_point)
        # misaligned true pose (sector frame: the site at angle 0, z = 0, pressing along −x)
        tilt = math.radians(mis["tilt_deg_std"]) * rng.standard_normal(2)
        off = mis["offset_std"] * rng.standard_normal(2)
        d_true = np.array([-1.0, tilt[0], tilt[1]])
        d_true /= np.linalg.norm(d_true)
        ax_true = np.array([0.0, 0.0, 1.0]) - d_true[2] * d_true
        ax_true /= np.linalg.norm(ax_true)
        R = th["outer_radius"]
        cp_true = np.array([R * math.cos(off[0] / R), R * math.sin(off[0] / R), off[1]])
        dmax = 1.03 * st["depth"]
        depths = np.linspace(0.0, dmax, st["n_levels"] + 1)
        f_cache = cache / f"site{k:02d}.npz"
        if f_cache.is_file():
            Fe = np.load(f_cache)["Fe"]
            print(f"site {k}: cached", flush=True)
        else:
            t0 = time.perf_counter()
            Fe = site_curve(st, mesh, body, system, jnp.asarray(cand), jnp.asarray(w), angle, jnp.asarray(cp_true), jnp.asarray(d_true), jnp.asarray(ax_true), depths, opts)
            np.savez(f_cache, Fe=Fe, depths=depths)
            print(f"site {k}: F_e({dmax * 1e3:.2f} mm) = {Fe[-1]:.3f} N in {time.perf_counter() - t0:.1f} s", flush=True)
        from scipy.interpolate import PchipInterpolator

        fe_of = PchipInterpolator(depths, Fe, extrapolate=True)
        row = []
        for tr in site.trials:
            fe = fe_of(np.clip(tr.displacement, 0.0, dmax))
            F = np.asarray(
                jax.jit(lambda f, dt: tissuejax.identify.viscous.qlv(f, dt, jnp.asarray(st["prony"]["g"]), jnp.asarray(st["prony"]["tau"])))(
                    jnp.asarray(fe), jnp.asarray(np.concatenate([[0.0], np.diff(tr.time)]))
                )
            )
            F = np.maximum(F, 0.0)
            nz = st["noise"]
            drift = nz["drift_offset_std"] * rng.standard_normal() + nz["drift_rate_std"] * rng.standard_normal() * (tr.time - tr.time[0])
            row.append(F + drift + nz["force_std"] * rng.standard_normal(F.shape))
        forces.append(row)
        truth_sites[site.name] = {
            "angle_rad": angle,
            "E_tissue_Pa": float(E_of_theta(angle, st["E_field"])),
            "tilt_rad": tilt.tolist(),
            "offset_m": off.tolist(),
            "Fe_depths_m": depths.tolist(),
            "Fe_N": Fe.tolist(),
        }
    # recorded displacement: the commanded one plus encoder noise
    nz = st["noise"]
    sites = []
    for site, row in zip(skeleton.sites, forces):
        trials = []
        for tr, F in zip(site.trials, row):
            trials.append(recording.Trial(tr.name, tr.time, tr.displacement + nz["displacement_std"] * rng.standard_normal(tr.time.shape), F, label=tr.label, speed=tr.speed))
        sites.append(recording.Site(site.name, site.contact_point, site.direction, site.axis, tuple(trials)))
    truth = {"E_skin_Pa": st["E_skin"], "nu": st["nu"], "law": st["law"], "prony_g": st["prony"]["g"], "prony_tau_s": st["prony"]["tau"], "E_field": st["E_field"], "sites": truth_sites}
    rec = recording.Recording(
        protocol="indentation",
        probe=recording.Probe(**st["probe"]),
        specimen=recording.Specimen(generator="thigh", args=th),
        sites=tuple(sites),
        description=(
            "SYNTHETIC DATA (not measured): echographic probe pressed normal to the skin of a thigh-like coaxial cylinder "
            "(rigid femur, soft tissue whose E varies around the circumference, 2 mm stiffer skin) at 8 sites, load-hold-unload "
            "at 2 and 8 mm/s; generated by experiments/make_thigh_data.py with a fine neo-Hookean FEM sector + Prony QLV, "
            "probe misalignment, sensor noise and drift. Ground truth in /ground_truth."
        ),
        synthetic=True,
        force_std=nz["force_std"],
        displacement_std=nz["displacement_std"],
        provenance={"source": "synthetic", "generator": "experiments/make_thigh_data.py", "generator_mesh": mesh.summary(), "licence": "BSD-3-Clause (tissuejax)", "settings_hash": key},
        ground_truth=truth,
        generator_settings=st,
    )
    out = recording.save(rec, args.out)
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB) in {time.perf_counter() - t_start:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
