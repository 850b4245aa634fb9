r"""Tables, plots and generated summaries of the studies (all files written atomically).

Error-against-run-time outputs (``write_error_runtime``): ``error_vs_runtime.csv`` (one row
per run), ``error_vs_runtime.md`` (the same as a Markdown table), ``pareto.png`` (error against
steady-state wall time per scene, Pareto front drawn), ``summary.md`` (generated: references and
closed forms, the Pareto fronts, the model error floors, the fastest configuration under error
thresholds, the comparison with the seed's qualitative table, failures), ``meta.json``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..atomic import atomic_path
from . import metrics

__all__ = ["write_text", "write_csv", "markdown_table", "write_error_runtime", "write_stability", "read_rows", "regenerate", "pareto_rows", "primary_error", "seed_comparison", "SEED_TABLE"]

CSV_COLUMNS = [
    "scene",
    "model",
    "solver",
    "res",
    "n_nodes",
    "tol",
    "status",
    "converged",
    "wall_s",
    "compile_s",
    "iterations",
    "inner",
    "steps",
    "dt",
    "alpha",
    "obs",
    "obs_ref",
    "err_obs",
    "err_l2",
    "err_max",
    "message",
]

# SPEC §9 numeric version (good = 3, fair = 2, poor = 1)
SEED_TABLE = {
    "Rapidity": {"MS": 3, "FEM": 1, "LEM": 3},
    "Realism": {"MS": 1.5, "FEM": 3, "LEM": 2.5},
    "Implementation": {"MS": 3, "FEM": 1, "LEM": 3},
    "Soft tissue model": {"MS": 2, "FEM": 2, "LEM": 3},
    "Updating topology": {"MS": 3, "FEM": 1, "LEM": 2},
}


def write_text(path: Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return Path(path)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            return ""
        return f"{v:.3g}"
    return str(v)


def write_csv(path: Path, rows: Sequence[dict], columns: Sequence[str]) -> Path:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(r.get(k), float) and not math.isfinite(r.get(k)) else r.get(k)) for k in columns})
    return write_text(path, buf.getvalue())


def markdown_table(rows: Sequence[dict], columns: Sequence[str], headers: Sequence[str] | None = None) -> str:
    headers = list(headers or columns)
    out = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        out.append("| " + " | ".join(_fmt(r.get(c)).replace("|", "/") for c in columns) + " |")
    return "\n".join(out) + "\n"


def primary_error(row: dict) -> float:
    """The error the Pareto front uses: tool-force error on the indentation scenes, tip-deflection
    error on the beam (both relative); the displacement L2 error is plotted beside it."""
    return float(row["err_obs"]) if row.get("converged") else float("nan")


def pareto_rows(rows: Sequence[dict], key: str = "err_obs") -> list[dict]:
    """The converged rows on the Pareto front of (wall_s, key), by increasing time."""
    ok = [r for r in rows if r.get("converged") and math.isfinite(float(r.get(key, np.nan))) and math.isfinite(float(r.get("wall_s", np.nan)))]
    idx = metrics.pareto_front([r["wall_s"] for r in ok], [r[key] for r in ok])
    return [ok[i] for i in idx]


def _tol(r: dict) -> str:
    return f"{r['tol']:.0e}" if r.get("tol") is not None else "-"


def _label(r: dict) -> str:
    return f"{r['model']} / {r['solver']} / {r['res']} / tol {_tol(r)}"


def _plot(rows: Sequence[dict], scenes: Sequence[str], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # optional extra
        raise ImportError("the Pareto plot needs matplotlib: pip install 'tissuejax[plot]'") from err
    models = sorted({r["model"] for r in rows})
    solvers = sorted({r["solver"] for r in rows})
    colors = {m: plt.cm.tab10(i % 10) for i, m in enumerate(models)}
    marks = dict(zip(solvers, "os^vD<>Pp*hX"))
    fig, axes = plt.subplots(2, len(scenes), figsize=(5.2 * len(scenes), 8.5), squeeze=False)
    for j, sc in enumerate(scenes):
        sr = [r for r in rows if r["scene"] == sc and r.get("converged")]
        for i, (key, name) in enumerate((("err_obs", "tip deflection" if sc == "beam_sag" else "tool force"), ("err_l2", "displacement L2"))):
            ax = axes[i][j]
            for r in sr:
                if math.isfinite(r[key]) and r[key] > 0:
                    ax.scatter(r["wall_s"], r[key], color=colors[r["model"]], marker=marks[r["solver"]], s=28, alpha=0.8)
            front = pareto_rows(sr, key)
            if front:
                ax.step([r["wall_s"] for r in front], [max(r[key], 1e-16) for r in front], where="post", color="k", lw=1.2, label="Pareto front")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("wall time (s, compile excluded)")
            ax.set_ylabel(f"relative {name} error")
            ax.set_title(f"{sc}: {name}")
            ax.grid(True, which="both", alpha=0.3)
    handles = [plt.Line2D([], [], ls="", marker="o", color=colors[m], label=m) for m in models]
    handles += [plt.Line2D([], [], ls="", marker=marks[s], color="gray", label=s) for s in solvers]
    handles += [plt.Line2D([], [], color="k", label="Pareto front")]
    fig.legend(handles=handles, loc="lower center", ncol=min(7, len(handles)), fontsize=8)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)


def _family(model: str) -> str:
    return "MS" if model.startswith("ms_") else "LEM" if model.startswith("lem") else "FEM"


def seed_comparison(rows: Sequence[dict]) -> tuple[list[dict], str]:
    """Measured counterparts of the seed's Rapidity and Realism rows (SPEC §9) per model family,
    per scene: the fastest converged run at the ``base`` resolution (compile excluded) and the
    smallest observable error any run of the family reaches at ``base``.  Returns (table rows,
    verdict text).  The other three criteria are not measurable by this study."""
    out = []
    scenes = sorted({r["scene"] for r in rows})
    for sc in scenes:
        base = [r for r in rows if r["scene"] == sc and r["res"] == "base" and r.get("converged")]
        if not base:
            base = [r for r in rows if r["scene"] == sc and r.get("converged")]
        for fam in ("MS", "FEM", "LEM"):
            fr = [r for r in base if _family(r["model"]) == fam]
            if not fr:
                continue
            fast = min(fr, key=lambda r: r["wall_s"])
            acc = min(fr, key=lambda r: r["err_obs"] if math.isfinite(r["err_obs"]) else np.inf)
            nl = [r for r in fr if r["model"] not in ("fem_neohookean",)]
            acc_nonref = min(nl, key=lambda r: r["err_obs"] if math.isfinite(r["err_obs"]) else np.inf) if nl else None
            out.append(
                {
                    "scene": sc,
                    "family": fam,
                    "fastest_s": fast["wall_s"],
                    "fastest": f"{fast['model']} / {fast['solver']}",
                    "best_err": acc["err_obs"],
                    "best": f"{acc['model']} / {acc['solver']}",
                    "best_err_not_ref_law": acc_nonref["err_obs"] if acc_nonref else np.nan,
                    "best_not_ref_law": f"{acc_nonref['model']}" if acc_nonref else "",
                }
            )
    lines = []
    for sc in scenes:
        d = {r["family"]: r for r in out if r["scene"] == sc}
        if "MS" in d and "FEM" in d:
            ratio = d["FEM"]["fastest_s"] / d["MS"]["fastest_s"]
            lines.append(
                f"- {sc}: fastest FEM run / fastest MS run = {ratio:.2g} "
                f"({'MS faster: agrees with MS ++ / FEM −' if ratio > 1.5 else 'no clear speed advantage of MS: disagrees with MS ++ / FEM −'}); "
                f"MS best error {d['MS']['best_err']:.2g} vs FEM (other than the reference law) {d['FEM']['best_err_not_ref_law']:.2g} "
                f"({'FEM more realistic: agrees with MS − / FEM ++' if d['FEM']['best_err_not_ref_law'] < d['MS']['best_err'] else 'MS as accurate: disagrees'})."
            )
    return out, "\n".join(lines)


def write_error_runtime(rows: Sequence[dict], meta: dict, out: Path) -> dict:
    out = Path(out)
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    paths = {"csv": write_csv(out / "error_vs_runtime.csv", rows, CSV_COLUMNS)}
    cols = ["scene", "model", "solver", "res", "n_nodes", "tol", "status", "wall_s", "compile_s", "iterations", "steps", "obs", "err_obs", "err_l2", "err_max"]
    heads = ["scene", "model", "solver", "res", "nodes", "tol", "status", "wall s", "compile s", "iters", "steps", "observable", "err obs", "err L2", "err max"]
    paths["md"] = write_text(out / "error_vs_runtime.md", markdown_table(rows, cols, heads))
    try:
        paths["png"] = _plot(rows, scenes, out / "pareto.png")
    except ImportError as err:
        paths["png"] = None
        meta = dict(meta, plot=str(err))
    paths["summary"] = write_text(out / "summary.md", summary(rows, meta))
    paths["meta"] = write_text(out / "meta.json", json.dumps(meta, indent=2, default=str))
    return paths


def summary(rows: Sequence[dict], meta: dict) -> str:
    """The generated summary (Markdown)."""
    L = [f"# Error against run time — generated summary ({meta.get('config')})", ""]
    L.append(
        f"Machine: {meta.get('platform')}, {meta.get('cpu_count')} CPUs, jax {meta.get('jax_version')}; {meta.get('load_note', '')}. "
        f"Study wall time {meta.get('total_s', float('nan')):.0f} s. Wall times exclude compilation (reported separately in the table)."
    )
    L.append("")
    lem = meta.get("lem", {})
    if not lem.get("available"):
        L.append(f"LEM rows: missing — {lem.get('note')}.")
        L.append("")
    L.append("## References")
    for sc, ref in meta.get("references", {}).items():
        cf = ref.get("closed_form")
        law = "classic neo-Hookean" if ref.get("law", "fem_neohookean") == "fem_neohookean" else "stable neo-Hookean (the classic law failed: " + str(ref.get("fallback"))[:160] + ")"
        txt = f"- **{sc}**: {law} FEM at `{ref['res']}` ({ref['n_nodes']} nodes), observable {ref['obs']:.5g}"
        if sc == "beam_sag":
            txt += f"; vs {cf} {ref['value']}: {100 * ref['ref_rel_dev']:.2f} % apart"
        elif cf:
            txt += f"; {cf}: [{ref['value'][0]:.4g}, {ref['value'][1]:.4g}] N, reference {'inside' if ref.get('inside') else 'OUTSIDE'} the bracket"
        txt += f". {ref.get('note', '')}"
        L.append(txt)
    L.append("")
    for sc in dict.fromkeys(r["scene"] for r in rows):
        sr = [r for r in rows if r["scene"] == sc]
        ok = [r for r in sr if r.get("converged")]
        what = "tip deflection" if sc == "beam_sag" else "tool force"
        L.append(f"## {sc} (error = relative {what} error)")
        L.append("")
        front = pareto_rows(sr, "err_obs")
        L.append("Pareto front (fastest first): " + "; ".join(f"{_label(r)}: {r['wall_s']:.3g} s, {r['err_obs']:.2g}" for r in front))
        L.append("")
        disc = {r["res"]: r["err_obs"] for r in ok if r["model"] == "fem_neohookean" and r["solver"] == "static_newton_direct"}
        disc_obs = {r["res"]: r["obs"] for r in ok if r["model"] == "fem_neohookean" and r["solver"] == "static_newton_direct"}
        if disc:
            L.append(
                "Discretisation error of the reference law itself (classic NH, direct): "
                + ", ".join(f"{k} {v:.2g}" for k, v in disc.items())
                + ". On a mesh, an error well below this value is a cancellation of model and discretisation errors, not accuracy; "
                "the reference mesh is itself a discretisation (its own error is not known)."
            )
            L.append("")
        for thr in (0.2, 0.05, 0.01):
            c = [r for r in ok if r["err_obs"] <= thr]
            if c:
                best = min(c, key=lambda r: r["wall_s"])
                L.append(f"- error ≤ {thr:g}: fastest is {_label(best)} ({best['wall_s']:.3g} s, error {best['err_obs']:.2g}).")
            else:
                L.append(f"- error ≤ {thr:g}: no run reaches it.")
        L.append("")
        L.append("Model error floor (smallest error of any converged run of the model, finest study mesh; it is the model + discretisation error against the reference):")
        L.append("")
        for m in dict.fromkeys(r["model"] for r in sr):
            mr = [r for r in ok if r["model"] == m]
            if not mr:
                L.append(f"- {m}: no converged run")
                continue
            res_order = list(dict.fromkeys(r["res"] for r in sr))
            fin = [r for r in mr if r["res"] == res_order[-1]] or mr
            b = min(fin, key=lambda r: r["err_obs"])
            f = min(fin, key=lambda r: r["wall_s"])
            nh = disc_obs.get(b["res"])
            same = f"; against classic NH on the same mesh {abs(b['obs'] - nh) / abs(nh):.2g} (model error alone)" if nh else ""
            L.append(f"- {m}: error {b['err_obs']:.2g} (L2 {b['err_l2']:.2g}) at {b['res']}{same}; fastest solver there {f['solver']} tol {_tol(f)} ({f['wall_s']:.3g} s)")
        bad = [r for r in sr if not r.get("converged")]
        if bad:
            L.append("")
            L.append("Runs that did not converge or failed:")
            for r in bad:
                L.append(f"- {_label(r)}: {r['status']} — {r['message']}")
        L.append("")
    comp, verdict = seed_comparison(rows)
    L.append("## Against the seed's qualitative table (SPEC §9)")
    L.append("")
    L.append(
        markdown_table(
            comp,
            ["scene", "family", "fastest_s", "fastest", "best_err", "best", "best_err_not_ref_law", "best_not_ref_law"],
            ["scene", "family", "fastest (s)", "fastest run", "best error", "best run", "best error (not the reference law)", "which"],
        )
    )
    L.append(verdict)
    L.append("")
    return "\n".join(L)


# ------------------------------------------------------------------------------------------ stability
STAB_COLUMNS = ["case", "value", "model", "solver", "outcome", "metric", "wall_s", "detail"]
_OUTCOME_COLORS = {
    "converged": "#2ca02c",
    "bounded": "#98df8a",
    "energy decays": "#1f77b4",
    "locking": "#ff7f0e",
    "clear error": "#bcbd22",
    "clear warning": "#dbdb8d",
    "divergence detected": "#9467bd",
    "SILENT NaN": "#d62728",
    "silently wrong": "#8c564b",
}


def write_stability(rows: Sequence[dict], out: Path) -> dict:
    """``stability.csv``, ``stability.md`` (the table plus outcome counts) and ``stability.png``
    (a grid of cases × model/solver coloured by outcome)."""
    out = Path(out)
    paths = {"csv": write_csv(out / "stability.csv", rows, STAB_COLUMNS)}
    counts: dict = {}
    for r in rows:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    md = "# Stability study — generated table\n\n"
    md += "Outcome counts: " + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())) + "\n\n"
    bugs = [r for r in rows if r["outcome"] in ("SILENT NaN", "silently wrong")]
    md += f"**{len(bugs)} case(s) end silently wrong or as a silent NaN.**\n\n" if bugs else "No case ends as a silent NaN or silently wrong.\n\n"
    md += markdown_table(rows, STAB_COLUMNS)
    paths["md"] = write_text(out / "stability.md", md)
    try:
        paths["png"] = _stability_plot(rows, out / "stability.png")
    except ImportError:
        paths["png"] = None
    return paths


def _stability_plot(rows: Sequence[dict], path: Path) -> Path:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Patch
    except ImportError as err:
        raise ImportError("the stability plot needs matplotlib: pip install 'tissuejax[plot]'") from err
    cols = list(dict.fromkeys(f"{r['model']}\n{r['solver']}" for r in rows))
    lines = list(dict.fromkeys(f"{r['case']}: {r['value']}" for r in rows))
    fig, ax = plt.subplots(figsize=(max(6, 0.42 * len(cols) + 3), max(4, 0.28 * len(lines) + 2)))
    for r in rows:
        i, j = lines.index(f"{r['case']}: {r['value']}"), cols.index(f"{r['model']}\n{r['solver']}")
        ax.add_patch(plt.Rectangle((j, i), 1, 1, color=_OUTCOME_COLORS.get(r["outcome"], "gray")))
    ax.set_xlim(0, len(cols))
    ax.set_ylim(len(lines), 0)
    ax.set_xticks(np.arange(len(cols)) + 0.5, cols, rotation=90, fontsize=6)
    ax.set_yticks(np.arange(len(lines)) + 0.5, lines, fontsize=6)
    ax.legend(handles=[Patch(color=c, label=k) for k, c in _OUTCOME_COLORS.items()], loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=7)
    ax.set_title("stability: outcome per case (rows) and model / solver (columns)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return Path(path)


def read_rows(path: Path) -> list[dict]:
    """Rows of an ``error_vs_runtime.csv`` with numbers and booleans restored."""
    num = {"n_nodes", "tol", "wall_s", "compile_s", "iterations", "inner", "steps", "dt", "alpha", "obs", "obs_ref", "err_obs", "err_l2", "err_max"}
    out = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            d = dict(r)
            for k in num:
                v = d.get(k, "")
                d[k] = None if v == "" and k in ("tol", "dt", "alpha") else (float("nan") if v == "" else float(v))
            d["converged"] = d.get("converged") in ("True", "true", "1", "yes")
            out.append(d)
    return out


def regenerate(out_dir: Path) -> dict:
    """Rewrite the Markdown table, plot and summary of a finished (or interrupted) study from its
    ``error_vs_runtime.csv`` and ``meta.json``."""
    out = Path(out_dir)
    rows = read_rows(out / "error_vs_runtime.csv")
    meta = json.loads((out / "meta.json").read_text())
    return write_error_runtime(rows, meta, out)
