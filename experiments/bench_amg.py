"""Benchmark: SA-AMG preconditioned CG on the benchmark beam's stiffness, against block-Jacobi
PCG and SciPy's sparse LU.

Usage: python experiments/bench_amg.py [--res base,r2,r4] [--repeats 20] [--no-splu r4] [--pin-core 0]

Matrix: the small-strain P1 stiffness K of the cantilever beam of shared/BENCHMARKS.md
(E = 50 kPa, ν = 0.45, clamped at x = 0, Dirichlet applied), right-hand side the gravity load
ρ g m_lumped (ρ = 1000 kg/m³) — the first Newton system of S1.  Prints one JSON object per
(resolution, solver):

* ``amg``: setup_s (amg_setup), refresh_s (amg_refresh for a perturbed matrix of the same
  pattern: E varying ±30 % along the beam), refresh_coords_s (refresh with new rigid-body modes),
  refresh_fine_s (mode="fine": finest-level smoother only) and the PCG iterations for the
  perturbed matrix with the full / fine / no refresh, vcycle_s (one jitted V-cycle),
  matvec_s (the jitted K·v used by the PCG) and scipy_matvec_s, compile_s (first PCG call),
  pcg_iterations / pcg_s to ‖r‖ ≤ 1e-6‖b‖ (and iterations to 1e-8), levels, operator complexity;
* ``block_jacobi``: iterations / seconds of the same PCG with the 3×3 block-Jacobi preconditioner;
* ``splu``: SciPy SuperLU factorisation and solve seconds;
* ``amg_nu0.49``: iterations for ν = 0.49 (nearly incompressible).

Times are medians over ``--repeats`` steady-state runs (``time.perf_counter`` around
``block_until_ready``), with the minimum alongside; the 1-minute load average is printed because
the shared machines are often busy and timings then drift upward.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

import tissuejax as tj  # noqa: E402
from tissuejax.models import fem  # noqa: E402
from tissuejax.linalg import amg, linear  # noqa: E402

E, NU, RHO, G = 50e3, 0.45, 1000.0, 9.81


def problem(res: str, nu: float = NU, E_field=None):
    mesh = tj.mesh.beam(res)
    body = fem.make_body(mesh, "linear")
    mu, lam = fem.lame(E if E_field is None else E_field, nu)
    Ke = amg._linear_elastic_element_stiffness(body.grad_n, body.vol, np.asarray(mu), np.asarray(lam))
    fixed = np.zeros((mesh.n_nodes, 3), bool)
    fixed[mesh.node_sets["clamp"]] = True
    A = amg.assemble_block_csr(mesh.tets, Ke, mesh.n_nodes, fixed)
    m = np.asarray(fem.lumped_mass(body, RHO))
    f = np.zeros((mesh.n_nodes, 3))
    f[:, 2] = -G * m
    f[fixed] = 0.0
    return mesh, body, A, fixed, f.reshape(-1)


def timed(f, *args, repeats: int):
    """(first-call seconds, median seconds, min seconds, last result)."""
    t = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    first = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return first, float(np.median(ts)), float(np.min(ts)), out


def host_timed(f, repeats: int):
    ts, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), float(np.min(ts)), out


def make_pcg(tol: float, maxiter: int):
    """Jitted (AMG, block-Jacobi) PCG solves with :func:`tissuejax.linalg.linear.cg` from a zero
    start to ‖r‖ ≤ tol ‖b‖; each returns (x, iterations, ‖r‖/‖b‖)."""

    def pcg(matvec, b, precond):
        x, info = linear.cg(matvec, b, precond=precond, rtol=tol, maxiter=maxiter)
        return x, info.iterations, info.residual

    @jax.jit
    def pcg_amg(h, A0, b):
        return pcg(lambda x: amg.block_matvec(A0, x), b, lambda r: amg.vcycle(h, r))

    @jax.jit
    def pcg_bj(A0, dinv, b):
        return pcg(lambda x: amg.block_matvec(A0, x), b, lambda r: amg._from_soa(amg._dinv_apply(dinv, amg._to_soa(r, 3))))

    return pcg_amg, pcg_bj


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", default="base,r2,r4")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-splu", default="", help="comma-separated resolutions to skip SuperLU at (r4: ~30 s)")
    ap.add_argument("--pin-core", type=int, default=None, help="pin the process to one CPU core")
    args = ap.parse_args()
    if args.pin_core is not None:
        os.sched_setaffinity(0, {args.pin_core})
    common = {
        "scene": "S1 beam, linear-elastic stiffness K (E=50kPa, nu=0.45, clamp x=0), b = gravity load",
        "model": "fem/linear P1 stiffness (SciPy assembly), Dirichlet applied",
        "jax_version": jax.__version__,
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "backend": jax.default_backend(),
        "dtype": "float64",
        "pinned_core": args.pin_core,
    }
    skip_splu = set(filter(None, args.no_splu.split(",")))
    pcg6, bj6 = make_pcg(1e-6, 5000)
    pcg8, _ = make_pcg(1e-8, 5000)
    for res in args.res.split(","):
        mesh, body, A, fixed, f = problem(res)
        b = jnp.asarray(f)
        reps = args.repeats if mesh.n_nodes < 10_000 else max(3, args.repeats // 4)
        row = dict(common, res=res, nodes=mesh.n_nodes, dofs=int(A.shape[0]), nnz=int(A.nnz), loadavg_1min=os.getloadavg()[0])

        # setup / refresh (host), interleaved so that load drift hits all of them alike
        amg.amg_setup(A, mesh.nodes, fixed)  # warm caches / imports
        h = amg.amg_setup(A, mesh.nodes, fixed)
        xc = np.asarray(mesh.nodes)[mesh.tets].mean(axis=1)[:, 0]
        _, _, A2, _, _ = problem(res, E_field=E * (1.0 + 0.3 * np.sin(100.0 * xc)))
        X1 = np.asarray(mesh.nodes) + 1e-3 * np.random.default_rng(0).standard_normal(mesh.nodes.shape)
        kinds = {
            "setup": lambda: amg.amg_setup(A, mesh.nodes, fixed),
            "refresh": lambda: amg.amg_refresh(h, A2),
            "refresh_coords": lambda: amg.amg_refresh(h, A2, coords=X1),
            "refresh_fine": lambda: amg.amg_refresh(h, A2, mode="fine"),
        }
        host = {k: [] for k in kinds}
        for _ in range(max(5, reps // 2)):
            for k, fn in kinds.items():
                t = time.perf_counter()
                fn()
                host[k].append(time.perf_counter() - t)
        (setup_med, setup_min), (ref_med, ref_min), (refc_med, _), (reff_med, reff_min) = ((float(np.median(host[k])), float(np.min(host[k]))) for k in kinds)
        h2, h2f = amg.amg_refresh(h, A2), amg.amg_refresh(h, A2, mode="fine")

        # device kernels
        A0 = h.levels[0].A
        v = jnp.asarray(np.random.default_rng(1).standard_normal(A.shape[0]))
        _, mv_med, mv_min, _ = timed(jax.jit(amg.block_matvec), A0, v, repeats=reps * 10)
        vn = np.asarray(v)
        sc_med, sc_min, _ = host_timed(lambda: A @ vn, reps * 10)
        vc_first, vc_med, vc_min, _ = timed(jax.jit(amg.vcycle), h, v, repeats=reps * 5)
        compile_s, pcg_med, pcg_min, (x, k, rr) = timed(pcg6, h, A0, b, repeats=reps)
        rel = float(np.linalg.norm(f - A @ np.asarray(x)) / np.linalg.norm(f))
        _, _, _, (_, k8, _) = timed(pcg8, h, A0, b, repeats=1)
        _, pcg2_med, _, (_, k2, _) = timed(pcg6, h2, h2.levels[0].A, b, repeats=max(3, reps // 2))
        _, _, _, (_, k2f, _) = timed(pcg6, h2f, h2.levels[0].A, b, repeats=1)
        _, _, _, (_, k2s, _) = timed(pcg6, h, h2.levels[0].A, b, repeats=1)
        tip = np.asarray(x).reshape(-1, 3)[mesh.node_sets["tip"], 2].mean()
        print(
            json.dumps(
                dict(
                    row,
                    solver="amg-pcg (V(2,2) Chebyshev, block-Jacobi inner; linear.cg)",
                    tol=1e-6,
                    levels=h.sizes(),
                    level_formats=[lv.A.fmt for lv in h.levels],
                    operator_complexity=round(h.operator_complexity(), 3),
                    setup_s=round(setup_med, 4),
                    setup_min_s=round(setup_min, 4),
                    refresh_s=round(ref_med, 4),
                    refresh_min_s=round(ref_min, 4),
                    refresh_coords_s=round(refc_med, 4),
                    refresh_fine_s=round(reff_med, 4),
                    refresh_fine_min_s=round(reff_min, 4),
                    vcycle_s=round(vc_med, 6),
                    vcycle_min_s=round(vc_min, 6),
                    vcycle_compile_s=round(vc_first, 3),
                    matvec_s=round(mv_med, 6),
                    matvec_min_s=round(mv_min, 6),
                    scipy_matvec_s=round(sc_med, 6),
                    scipy_matvec_min_s=round(sc_min, 6),
                    compile_s=round(compile_s, 3),
                    pcg_iterations=int(k),
                    pcg_s=round(pcg_med, 4),
                    pcg_min_s=round(pcg_min, 4),
                    true_rel_residual=rel,
                    pcg_iterations_1e8=int(k8),
                    refreshed_pcg_iterations=int(k2),
                    refreshed_pcg_s=round(pcg2_med, 4),
                    fine_refreshed_pcg_iterations=int(k2f),
                    stale_hierarchy_pcg_iterations=int(k2s),
                    setup_plus_pcg_s=round(setup_med + pcg_med, 4),
                    linear_tip_deflection_m=float(tip),
                )
            ),
            flush=True,
        )

        # block-Jacobi PCG
        dinv = h.levels[0].dinv
        bj_first, bj_med, bj_min, (xb, kb, rb) = timed(bj6, A0, dinv, b, repeats=max(2, reps // 4))
        print(
            json.dumps(
                dict(
                    row,
                    solver="block-jacobi-pcg (3x3)",
                    tol=1e-6,
                    pcg_iterations=int(kb),
                    pcg_s=round(bj_med, 4),
                    pcg_min_s=round(bj_min, 4),
                    compile_s=round(bj_first, 3),
                    ratio_to_amg_pcg=round(bj_med / pcg_med, 2),
                )
            ),
            flush=True,
        )

        # SciPy SuperLU
        if res not in skip_splu:
            Acsc = A.tocsc()
            t = time.perf_counter()
            lu = spla.splu(Acsc)
            fact = time.perf_counter() - t
            solve_med, _, xs = host_timed(lambda: lu.solve(f), 3)
            print(
                json.dumps(
                    dict(
                        row,
                        solver="scipy.sparse.linalg.splu (SuperLU, COLAMD)",
                        factor_s=round(fact, 4),
                        solve_s=round(solve_med, 4),
                        total_s=round(fact + solve_med, 4),
                        ratio_to_amg_setup_plus_pcg=round((fact + solve_med) / (setup_med + pcg_med), 2),
                        amg_vs_direct_rel_diff=float(np.linalg.norm(np.asarray(x) - xs) / np.linalg.norm(xs)),
                    )
                ),
                flush=True,
            )
            del lu

        # nearly incompressible
        if res != "r4":
            mesh, body, A49, fixed, f49 = problem(res, nu=0.49)
            h49 = amg.amg_setup(A49, mesh.nodes, fixed)
            _, t49, _, (_, k49, _) = timed(pcg6, h49, h49.levels[0].A, jnp.asarray(f49), repeats=max(3, reps // 4))
            _, _, _, (_, k49_8, _) = timed(pcg8, h49, h49.levels[0].A, jnp.asarray(f49), repeats=1)
            print(json.dumps(dict(row, solver="amg-pcg, nu=0.49", tol=1e-6, pcg_iterations=int(k49), pcg_s=round(t49, 4), pcg_iterations_1e8=int(k49_8), levels=h49.sizes())), flush=True)


if __name__ == "__main__":
    main()
