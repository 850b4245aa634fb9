r"""The fit report: values with units, errors per site, standard errors and correlations from
the Gauss–Newton Hessian, identifiability flags, cost and timing; JSON and PNG writers.

Standard errors.  With the weighted residuals r (n data rows) and J = ∂r/∂z at the optimum,
the Gauss–Newton covariance of z is Σ_z = s² (JᵀJ)⁺, s² = ‖r‖²/(n − P) (the residual variance,
so the errors do not rely on the recorded σ being right).  In physical units
Σ_θ = D Σ_z D with D = diag(∂θ/∂z); standard error SE_i = √Σ_θ,ii, correlation
C_ij = Σ_θ,ij / (SE_i SE_j).  Parameters the data cannot separate: |C_ij| > 0.95 (pairs), or a
relative standard error SE_i/|θ_i| > 0.5.  (The smoothness-prior rows, when used, are part of
J; they regularise the covariance accordingly.)
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .fit import FitResult
from .base import to_physical

__all__ = ["summarize", "write_json", "json_ready", "plot_fit", "write_report", "truth_value"]

CORR_FLAG = 0.95
REL_SE_FLAG = 0.5


def truth_value(name: str, gt: dict | None):
    """The ground-truth value of fitted parameter ``name`` in a synthetic recording, if known."""
    if not gt:
        return None
    if "params" in gt and name in gt["params"]:
        return gt["params"][name]
    sites = gt.get("sites", {})
    if name.startswith("E_tissue[") and name[9:-1] in sites:
        return sites[name[9:-1]].get("E_tissue_Pa")
    if name == "E_tissue" and sites:
        return float(np.mean([s["E_tissue_Pa"] for s in sites.values()]))
    if name == "E_skin":
        return gt.get("E_skin_Pa")
    if name == "nu":
        return gt.get("nu")
    for k, key in (("g", "prony_g"), ("tau", "prony_tau_s")):
        if name.startswith(k) and name[len(k) :].isdigit() and key in gt:
            i = int(name[len(k) :]) - 1
            return gt[key][i] if i < len(gt[key]) else None
    return None


def _covariance(res: FitResult) -> dict[str, Any]:
    """Gauss–Newton covariance s² (JᵀJ)⁻¹ of the free parameters, mapped to physical units.
    Parameters LM left pinned at a bound (``info["pinned"]``) are held there: they are not in
    the inversion, their SE is NaN and their correlations 0 (at a bound the Jacobian column
    vanishes, and an SE from it would be meaningless)."""
    prob = res.problem
    J = np.asarray(res.info["J"])
    r = np.asarray(res.info["r"])
    n, P = prob.n_data, J.shape[1]
    at_bound = {name for name, _ in res.info.get("pinned", ())}
    free = np.array([q.name not in at_bound for q in prob.params], bool)
    Jf = J[:, free]
    dof = max(n - int(free.sum()), 1)
    s2 = float(r[:n] @ r[:n]) / dof
    A = Jf.T @ Jf
    scale = np.sqrt(np.maximum(np.diag(A), 1e-300))
    As = A / np.outer(scale, scale)
    ev = np.linalg.eigvalsh(As) if As.size else np.ones(1)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    cov_z = np.zeros((P, P))
    cov_z[np.ix_(free, free)] = s2 * np.linalg.pinv(As, rcond=1e-13) / np.outer(scale, scale)
    dpdz = np.asarray(jax.jacfwd(lambda z: jnp.stack(list(to_physical(prob.params, z).values())))(jnp.asarray(res.z))).diagonal()
    cov = cov_z * np.outer(dpdz, dpdz)
    se = np.where(free, np.sqrt(np.maximum(np.diag(cov), 0.0)), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr = np.where(np.isfinite(corr), corr, 0.0)
    return {"s2": s2, "dof": dof, "cond": cond, "cov": cov, "se": se, "corr": corr, "free": free}


def summarize(res: FitResult) -> dict[str, Any]:
    """Everything about the fit as a JSON-ready dict (module docstring)."""
    prob, rec, m = res.problem, res.recording, res.model
    cv = _covariance(res)
    names = [q.name for q in prob.params]
    gt = rec.ground_truth if rec.synthetic else None
    params = []
    for i, q in enumerate(prob.params):
        v = res.values[q.name]
        se_i = float(cv["se"][i]) if cv["free"][i] else None  # None: held at its bound (flagged)
        row = {
            "name": q.name,
            "value": v,
            "unit": q.unit,
            "se": se_i,
            "rel_se": se_i / abs(v) if (v and se_i is not None) else None,
            "start": q.init,
            "bounds": [q.lower, q.upper if math.isfinite(q.upper) else None],
            "transform": q.transform,
            "doc": q.doc,
        }
        t = truth_value(q.name, gt)
        if t is not None:
            row["truth"] = t
            row["error_rel"] = (v - t) / t if t else None
            row["within_2se"] = bool(abs(v - t) <= 2 * se_i) if se_i is not None else None
        params.append(row)
    flags = []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(cv["corr"][i, j]) > CORR_FLAG:
                flags.append({"pair": [names[i], names[j]], "correlation": float(cv["corr"][i, j]), "note": "not separable by these data"})
    for name, side in res.info.get("pinned", ()):
        flags.append({"parameter": name, "at_bound": "lower" if side < 0 else "upper", "note": f"at its {'lower' if side < 0 else 'upper'} bound: the data push it there (its SE is not meaningful)"})
    for row in params:
        if row["rel_se"] is not None and row["rel_se"] > REL_SE_FLAG:
            flags.append({"parameter": row["name"], "rel_se": row["rel_se"], "note": "poorly determined (SE > 50 % of the value)"})
    F = prob.forces(res.z)
    d = prob.data
    sites = {}
    err_all = []
    for j, (sname, tname) in enumerate(d.names):
        k = int(d.mask[j].sum())
        e = F[j, :k] - d.force[j, :k]
        err_all.append(e)
        s = sites.setdefault(sname, {"errors": [], "fmax": 0.0, "trials": {}})
        s["errors"].append(e)
        s["fmax"] = max(s["fmax"], float(np.max(np.abs(d.force[j, :k]))))
        s["trials"][tname] = {"rms_N": float(np.sqrt(np.mean(e**2))), "max_N": float(np.max(np.abs(e)))}
    per_site = {}
    for sname, s in sites.items():
        e = np.concatenate(s["errors"])
        rms = float(np.sqrt(np.mean(e**2)))
        per_site[sname] = {"rms_N": rms, "max_N": float(np.max(np.abs(e))), "rel_rms_percent": 100 * rms / s["fmax"] if s["fmax"] else None, "trials": s["trials"]}
    e = np.concatenate(err_all)
    fmax = float(np.max(np.abs(d.force * d.mask)))
    calls = dict(prob.calls)
    n_eval = calls["residual"] + calls["jacobian"] + calls["gradient"]
    out = {
        "model": m.settings(),
        "method": res.info["method"],
        "status": res.info["status"],
        "iterations": res.info["iterations"],
        "cost": res.info["cost"],
        "probes": [{k: (bool(v) if k == "adopted" else v) for k, v in q.items()} for q in res.info.get("probes", [])],
        "scale_step": dict(res.info.get("scale_step", {})),
        "parameters": params,
        "correlation": {"names": names, "matrix": cv["corr"].tolist()},
        "covariance_condition_number": cv["cond"],
        "residual_variance": cv["s2"],
        "identifiability_flags": flags,
        "errors": {
            "overall": {"rms_N": float(np.sqrt(np.mean(e**2))), "max_N": float(np.max(np.abs(e))), "rel_rms_percent": 100 * float(np.sqrt(np.mean(e**2))) / fmax if fmax else None},
            "per_site": per_site,
        },
        "wall_s": res.wall_s,
        "first_call_s": res.compile_s,
        "simulator_calls": {**calls, "total": n_eval, "equilibrium_solves": n_eval * m.n_solves_per_call},
        "starts": res.starts,
        "recording": {
            "description": rec.description,
            "synthetic": rec.synthetic,
            "protocol": rec.protocol,
            "sites": len(rec.sites),
            "samples": prob.n_data,
            "probe": rec.probe.__dict__,
            "specimen": {"generator": rec.specimen.generator, "args": dict(rec.specimen.args), "file": rec.specimen.file},
            "provenance": dict(rec.provenance),
        },
        "machine": {"platform": platform.platform(), "cpu_count": __import__("os").cpu_count(), "jax": jax.__version__},
    }
    return out


def json_ready(o):
    """A JSON-ready copy of ``o``: dict keys → str, tuples and arrays → lists, NumPy scalars →
    Python numbers, non-finite floats → None, other objects → their ``str``."""
    if isinstance(o, dict):
        return {str(k): json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_ready(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_ready(o.tolist())
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if o is None or isinstance(o, (str, int, float, bool)):
        return o
    return str(o)


def write_json(summary: dict, path: str | Path) -> Path:
    """Write ``summary`` as JSON atomically (temp file, then rename); NaN/inf become null."""
    from ..atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(json_ready(summary), indent=1, allow_nan=False))
    return path


def plot_fit(res: FitResult, path: str | Path) -> Path:
    """PNG: measured (dots) against fitted (lines) force–displacement curves, one panel per site."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover
        raise ImportError("plotting the fit needs matplotlib: pip install 'tissuejax[plot]'") from err
    from ..atomic import atomic_path

    prob = res.problem
    d = prob.data
    F = prob.forces(res.z)
    sites = list(dict.fromkeys(s for s, _ in d.names))
    n = len(sites)
    cols = min(4, n)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.8 * rows), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (sname, tname) in enumerate(d.names):
        ax = axes.flat[sites.index(sname)]
        k = int(d.mask[j].sum())
        c = colors[[t for s, t in d.names if s == sname].index(tname) % len(colors)]
        ax.plot(1e3 * d.disp[j, :k], d.force[j, :k], ".", ms=1.5, color=c, alpha=0.5)
        ax.plot(1e3 * d.disp[j, :k], F[j, :k], "-", lw=1.2, color=c, label=f"{tname}")
        ax.set_title(sname, fontsize=9)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("probe displacement [mm]")
    for ax in axes[:, 0]:
        ax.set_ylabel("force [N]")
    axes.flat[0].legend(fontsize=7, title="dots measured, lines fitted", title_fontsize=6)
    fig.suptitle(f"{res.model.name} fit ({'synthetic' if res.recording.synthetic else 'measured'} data)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def write_report(res: FitResult, out_dir: str | Path, plot: bool = True) -> dict[str, Any]:
    """Write ``fit.json`` (and ``fit.png``) into ``out_dir``; returns the summary with the paths."""
    out_dir = Path(out_dir)
    summary = summarize(res)
    files = {"json": str(out_dir / "fit.json")}
    if plot:
        files["png"] = str(plot_fit(res, out_dir / "fit.png"))
    summary["files"] = files
    write_json(summary, out_dir / "fit.json")
    return summary


def format_summary(s: dict) -> str:
    """A human-readable table of the summary."""
    lines = [
        f"{s['model']['model']} fit: {s['status']} after {s['iterations']} iterations, cost {s['cost']:.6g}, "
        f"{s['wall_s']:.1f} s wall ({s['first_call_s']:.1f} s first call incl. compile), {s['simulator_calls']['total']} simulator calls"
    ]
    lines.append(f"{'parameter':22s} {'value':>12s} {'± SE':>11s} {'unit':6s} {'truth':>11s} {'err':>8s}")
    for p in s["parameters"]:
        t = f"{p['truth']:11.5g}" if "truth" in p else " " * 11
        e = f"{100 * p['error_rel']:7.2f}%" if p.get("error_rel") is not None else ""
        se = f"{p['se']:11.3g}" if p["se"] is not None else f"{'at bound':>11s}"
        lines.append(f"{p['name']:22s} {p['value']:12.6g} {se} {p['unit']:6s} {t} {e}")
    o = s["errors"]["overall"]
    lines.append(f"force error overall: RMS {o['rms_N']:.4g} N, max {o['max_N']:.4g} N ({o['rel_rms_percent']:.2f} % of the peak force)")
    for name, e in s["errors"]["per_site"].items():
        lines.append(f"  {name:10s} RMS {e['rms_N']:.4g} N  max {e['max_N']:.4g} N  ({e['rel_rms_percent']:.2f} %)")
    for f in s["identifiability_flags"]:
        if "pair" in f:
            lines.append(f"  flag: {f['pair'][0]} and {f['pair'][1]} correlated {f['correlation']:+.3f}: {f['note']}")
        elif "at_bound" in f:
            lines.append(f"  flag: {f['parameter']} {f['note']}")
        else:
            lines.append(f"  flag: {f['parameter']} relative SE {f['rel_se']:.2f}: {f['note']}")
    return "\n".join(lines)
