"""Benchmark of the identifier: fit the shipped recording (and the phantom CSV) with each model
and compare, on the same model, data and start point, with scipy.optimize.least_squares using
finite-difference Jacobians (the classic approach).  One JSON object per line: wall time
(compilation separately), simulator calls, final cost and RMS force error.

    python experiments/bench_fit.py [--models mass-spring,fem-platen,fem-thigh,fem-thigh-sites,lem,lem-sites] [--no-scipy]

"Simulator calls" = evaluations of every site's force-depth path (a forward call solves
S x (n_depths - 1) equilibria; an LM Jacobian call additionally solves one tangent system per
parameter group and equilibrium, ``jacobian_directions`` groups of parameters that no site
shares).  Both methods stop on the same tolerances (ftol = xtol = 1e-8); besides, our LM stops when its
model promises < 0.1 ftol of the cost (a first-order test; scipy's is gtol = 1e-10 here) and after
three rejected trials below 1e-6 of the cost ("noise": the LEM cost's ripple).  Our LM warm-starts
the equilibria of a trial point from the accepted point's, moved by their first-order change
(models with ``curves_state``; scipy's black-box residual solves every call cold from rest), so
``final_cost_cold`` re-evaluates its final point with cold solves, as scipy's cost is: the two
agree to the solver tolerance (~1e-8 relative).  Timings on a shared 2-core machine are
pessimistic.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

import tissuejax  # noqa: E402
from tissuejax.identify import recording as R  # noqa: E402
from tissuejax import identify as I  # noqa: E402
from tissuejax.identify.fit import levenberg_marquardt  # noqa: E402

tissuejax.enable_x64()  # float64 (tissuejax changes no JAX setting when imported)


#: two final costs within this relative difference are the same (round-off of the sum of
#: squares: the platen fit's two costs differ by 1.3e-15)
COST_RTOL = 1e-12


def machine():
    return {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__, "load_avg": os.getloadavg()}


def run_case(name, rec, model_name, opts, scipy_too, max_iter, scipy_budget_s=None):
    model = I.make_model(model_name, rec, **opts)
    prob = I.Problem(model, I.pack(rec))
    z0 = prob.z0()
    t0 = time.perf_counter()
    if prob.warm_capable:  # LM's warm-started Jacobian and trial residual
        prob.residual_warm(z0, prob.residual_and_jacobian_warm(z0)[2])
    else:
        prob.residual_and_jacobian(z0)
        prob.residual(z0)  # LM's trial points use the forward-only residual: compile it too
    compile_j = time.perf_counter() - t0
    prob.calls = {"residual": 0, "jacobian": 0, "gradient": 0}
    t0 = time.perf_counter()
    # the same stopping tolerances as scipy's run below (ftol = xtol = 1e-8)
    z, info = levenberg_marquardt(prob, z0, max_iter=max_iter, progress=False, ftol=1e-8, xtol=1e-8)
    wall = time.perf_counter() - t0
    calls = dict(prob.calls)
    r_cold = prob.residual(z)  # the final point re-evaluated by cold solves, as scipy's residual is
    r = info["r"][: prob.n_data] * float(prob.data.sigma[0])
    out = {
        "case": name,
        "model": model_name,
        "method": "tissuejax LM (jacfwd through the solves"
        + (", parameter groups, warm-started equilibria)" if prob.warm_capable else (", trial points with their Jacobian)" if info.get("joint_trials") else ")")),
        "jacobian_directions": prob.jacobian_directions,
        "params": len(z0),
        "samples": prob.n_data,
        "wall_s": round(wall, 3),
        "compile_s": round(compile_j, 3),
        "simulator_calls": calls["jacobian"] + calls["residual"],
        "jacobian_calls": calls["jacobian"],
        "forward_calls": calls["residual"],
        "rejected_trials": info.get("rejected_trials"),
        "joint_trials": info.get("joint_trials"),
        "iterations": info["iterations"],
        "final_cost": info["cost"],
        "final_cost_cold": 0.5 * float(r_cold @ r_cold),
        "rms_N": float(np.sqrt(np.mean(r**2))),
        "status": info["status"],
        "cost_history": info["history"],
        "elapsed_s": [round(t, 3) for t in info["elapsed"]],
        "machine": machine(),
    }
    print(json.dumps(out), flush=True)
    if not scipy_too:
        return
    from scipy.optimize import least_squares

    t0 = time.perf_counter()
    prob.residual(z0)
    compile_r = time.perf_counter() - t0
    prob.calls = {"residual": 0, "jacobian": 0, "gradient": 0}
    # scipy's residual, timed: every evaluation's cost, and an optional wall-time budget after
    # which scipy is stopped (then the speed-up is reported as a lower bound if scipy had not yet
    # reached our final cost)
    trace, t0 = [], time.perf_counter()
    our_cost = info["cost"]

    class _Budget(Exception):
        pass

    def res(z):
        if scipy_budget_s is not None and time.perf_counter() - t0 > scipy_budget_s:
            raise _Budget
        r = prob.residual(z)
        trace.append((time.perf_counter() - t0, 0.5 * float(r @ r)))
        return r

    stopped = False
    try:
        sol = least_squares(res, z0, jac="2-point", method="trf", x_scale="jac", max_nfev=200 * len(z0), ftol=1e-8, xtol=1e-8, gtol=1e-10)
        x_s, cost_s, njev, msg = sol.x, float(sol.cost), int(sol.njev), sol.message
    except _Budget:
        stopped = True
        i_best = int(np.argmin([c for _, c in trace]))
        x_s, cost_s, njev, msg = None, trace[i_best][1], None, f"stopped after the {scipy_budget_s:.0f} s budget"
    wall_s = time.perf_counter() - t0
    rs = (prob.residual(x_s) if x_s is not None else np.full(prob.n_data, np.sqrt(2 * cost_s / prob.n_data)))[: prob.n_data] * float(prob.data.sigma[0])
    ref = {
        "case": name,
        "model": model_name,
        "method": "scipy least_squares trf, 2-point FD Jacobian",
        "params": len(z0),
        "samples": prob.n_data,
        "wall_s": round(wall_s, 3),
        "compile_s": round(compile_r, 3),
        "simulator_calls": len(trace),
        "iterations": njev,
        "final_cost": cost_s,
        "rms_N": float(np.sqrt(np.mean(rs**2))),
        "status": msg,
        "stopped_at_budget": stopped,
        "scipy_s_to_reach_our_final_cost": next((round(t, 3) for t, c in trace if c <= our_cost * (1 + COST_RTOL)), None),
        "machine": machine(),
    }
    print(json.dumps(ref), flush=True)
    # when did our LM first reach scipy's final cost (the "same or lower residual")?
    reach = [t for c, t in zip(info["history"], info["elapsed"]) if c <= cost_s * (1 + COST_RTOL)]
    t_reach = reach[0] if reach else None
    t_sc = ref["scipy_s_to_reach_our_final_cost"]
    print(
        json.dumps(
            {
                "case": name,
                "speedup_vs_scipy_fd": round(wall_s / wall, 2),
                "speedup_is_lower_bound": stopped,
                "cost_ratio_ours_over_scipy": info["cost"] / max(cost_s, 1e-300),
                "same_cost_rtol": COST_RTOL,
                "cost_ratio_both_cold": 0.5 * float(r_cold @ r_cold) / max(cost_s, 1e-300),
                "ours_s_to_reach_scipy_final_cost": None if t_reach is None else round(t_reach, 3),
                "speedup_to_same_cost": None if not t_reach else round(wall_s / t_reach, 2),
                "speedup_to_our_final_cost": None if t_sc is None else round(t_sc / wall, 2),
                "target": 10.0,
            }
        ),
        flush=True,
    )


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="mass-spring,fem-platen")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument(
        "--scipy-budget",
        type=float,
        default=None,
        help="stop scipy after this many seconds (the speed-up is then a lower bound if scipy had not reached our final cost); e.g. the FEM thigh fits, where scipy needs hours",
    )
    args = ap.parse_args(argv)
    thigh = R.load(ROOT / "data" / "thigh_indentation.h5")
    for m in args.models.split(","):
        if m == "mass-spring":
            run_case("thigh_indentation.h5", thigh, "mass-spring", {}, not args.no_scipy, args.max_iter)
        elif m == "fem-platen":
            rec = R.read_csv(ROOT / "data" / "phantom-compression" / "EF30_25T_A1.csv")
            run_case("EF30_25T_A1.csv (platens)", rec, "fem", {"n_depths": 24}, not args.no_scipy, args.max_iter)
        elif m in ("fem-thigh", "fem-thigh-sites"):
            # FEM sector per site (stable neo-Hookean tissue and skin, QLV Prony layer): E
            # homogeneous ("fem-thigh", 6 parameters) or per site ("fem-thigh-sites", 13; scipy's
            # finite differences then need > 1 h on the 2-core machine)
            run_case("thigh_indentation.h5", thigh, "fem", {"E_mode": "sites"} if m.endswith("sites") else {}, not args.no_scipy, args.max_iter, args.scipy_budget)
        elif m in ("lem", "lem-sites"):
            # LEM sector per site (anchored columns on the femur, box punch for the probe face,
            # QLV Prony layer): E homogeneous ("lem") or per site ("lem-sites"), tension k_T
            ok, why = I.lem_available()
            if not ok:
                print(json.dumps({"case": "thigh_indentation.h5", "model": m, "skipped": why}), flush=True)
                continue
            try:
                run_case("thigh_indentation.h5", thigh, "lem", {"E_mode": "sites"} if m == "lem-sites" else {}, not args.no_scipy, args.max_iter)
            except I.ModelError as err:
                print(json.dumps({"case": "thigh_indentation.h5", "model": "lem", "skipped": str(err)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
