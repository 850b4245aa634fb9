"""``tissuejax fit``: arguments and the command (its own module of :mod:`tissuejax.cli` so that the
shared CLI module only registers it; nothing heavy is imported until the command runs).

    tissuejax fit                                  # the shipped thigh recording, mass-spring model
    tissuejax fit --model fem [--set E_mode=sites] # FEM (E per region or per site, QLV viscosity)
    tissuejax fit --model lem [--set E_mode=sites] # LEM elasticities + surface tension (QLV Prony layer)
    tissuejax fit --data my.h5 | my.csv [geometry options] [--out DIR]

Writes ``DIR/fit.json`` (all results) and ``DIR/fit.png`` (measured vs fitted per site), prints
a table (or the JSON with ``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

__all__ = ["add_arguments", "run", "default_data"]


def default_data() -> Path:
    """The shipped recording: ``data/thigh_indentation.h5`` next to the package (a clone)."""
    return Path(__file__).resolve().parents[2] / "data" / "thigh_indentation.h5"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="recording: .h5 (tissuejax recording) or .csv (lab table); default: the shipped data/thigh_indentation.h5")
    p.add_argument("--model", default="mass-spring", choices=["mass-spring", "fem", "lem"], help="forward model (default mass-spring)")
    p.add_argument("--method", default="lm", choices=["lm", "adam-lbfgs"], help="optimiser: Levenberg-Marquardt (forward-mode Jacobians) or optax Adam then L-BFGS (reverse-mode gradients)")
    p.add_argument("--out", default=None, help="output directory (default ./tissuejax-fit/<model>)")
    p.add_argument("--starts", type=int, default=1, help="number of starts (random perturbations of the start values)")
    p.add_argument("--smooth", type=float, default=0.0, help="smoothness prior weight gamma for parameters varying around the sites")
    p.add_argument("--max-iter", type=int, default=40, help="maximum optimiser iterations (LM) / L-BFGS steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--set",
        action="append",
        metavar="OPTION=VALUE",
        help="model option, e.g. E_mode=sites, prony=1, nu=0.49, law=neohookean, friction=bonded; LEM: spacing=0.004, fit_tension=false, families=xyz (repeatable)",
    )
    p.add_argument("--init", action="append", metavar="PARAM=VALUE", help="start value of a parameter in SI units (repeatable)")
    g = p.add_argument_group("CSV import (geometry and columns)")
    g.add_argument("--geometry", default=None, help="a small TOML file with protocol, [probe], [specimen], [site], [columns], [units]")
    g.add_argument("--protocol", default=None, choices=["indentation", "platen_compression"])
    g.add_argument("--probe", default=None, help="KIND[:key=value,...], e.g. sphere:radius=0.005, echographic:width=0.012,length=0.04, platen")
    g.add_argument("--specimen", default=None, help="GENERATOR:key=value,... (e.g. cylinder:radius=0.025,height=0.03) or a mesh file path")
    g.add_argument("--contact-point", default=None, help="x,y,z [m] where the probe touches at zero displacement")
    g.add_argument("--direction", default=None, help="dx,dy,dz pressing direction (into the specimen)")
    g.add_argument("--columns", default=None, help="role=NAME,... for time, displacement, force (name or 0-based index)")
    g.add_argument("--units", default=None, help="role=UNIT,... e.g. displacement=mm,force=N")
    g.add_argument("--speed", type=float, default=None, help="probe speed [m/s] when the table has no time column")
    g.add_argument("--max-displacement", type=float, default=None, help="keep rows up to this displacement [m] (e.g. the small-strain part)")
    g.add_argument("--force-std", type=float, default=None, help="force noise standard deviation [N] (weights)")
    p.add_argument("--no-plot", action="store_true", help="do not write fit.png")
    p.add_argument("--no-progress", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def _value(text: str):
    t = text.strip()
    for conv in (int, float):
        try:
            return conv(t)
        except ValueError:
            pass
    if t.lower() in ("true", "false"):
        return t.lower() == "true"
    if t.startswith("[") or t.startswith("{"):
        return json.loads(t)
    return t


def _pairs(items, what: str) -> dict:
    out = {}
    for it in items or []:
        for part in it.split(",") if what != "option" else [it]:
            if "=" not in part:
                raise ValueError(f"--{what}: expected KEY=VALUE, got {part!r}")
            k, v = part.split("=", 1)
            out[k.strip()] = _value(v)
    return out


def _vec(text):
    if text is None:
        return None
    v = [float(x) for x in text.split(",")]
    if len(v) != 3:
        raise ValueError(f"expected three comma-separated numbers, got {text!r}")
    return v


def load_any(args: argparse.Namespace):
    """The recording from ``--data`` (HDF5 or CSV with the geometry options)."""
    from ..identify import recording as R

    path = Path(args.data) if args.data else default_data()
    if not path.is_file():
        if args.data is None:
            raise FileNotFoundError(f"the shipped recording {path} is missing; make it with `python experiments/make_thigh_data.py` or pass --data FILE")
        raise FileNotFoundError(f"recording {str(path)!r} not found")
    if path.suffix.lower() in (".h5", ".hdf5"):
        return R.load(path)
    kw = R.geometry_from_toml(args.geometry) if args.geometry else {}
    if args.protocol:
        kw["protocol"] = args.protocol
    if args.probe:
        kind, _, rest = args.probe.partition(":")
        kw["probe"] = R.Probe(kind, **_pairs([rest] if rest else [], "probe"))
    if args.specimen:
        gen, _, rest = args.specimen.partition(":")
        if Path(gen).suffix:
            kw["specimen"] = R.Specimen(file=gen)
        else:
            kw["specimen"] = R.Specimen(generator=gen, args=_pairs([rest] if rest else [], "specimen"))
    for k, v in (("contact_point", _vec(args.contact_point)), ("direction", _vec(args.direction))):
        if v is not None:
            kw[k] = v
    if args.columns:
        kw["columns"] = _pairs([args.columns], "columns")
    if args.units:
        kw["units"] = {k: str(v) for k, v in _pairs([args.units], "units").items()}
    for k in ("speed", "max_displacement", "force_std"):
        if getattr(args, k) is not None:
            kw[k] = getattr(args, k)
    return R.read_csv(path, **kw)


def _enable_cache() -> None:
    """JAX's persistent compilation cache (a second fit of the same model skips compilation)."""
    if os.environ.get("TISSUEJAX_NO_JAX_CACHE"):
        return
    import jax

    d = os.environ.get("TISSUEJAX_JAX_CACHE", os.path.expanduser("~/.cache/tissuejax/jax"))
    try:
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    except Exception:  # pragma: no cover - older JAX
        pass


def run(args: argparse.Namespace) -> int:
    from ..output import check_output_dir

    out = Path(args.out) if args.out else Path("tissuejax-fit") / args.model
    check_output_dir(out)  # before the (long) fit: an unwritable --out or a file there is exit 5
    _enable_cache()
    from .. import identify
    from ..identify import report

    rec = load_any(args)
    progress = not args.no_progress
    if progress:
        print(rec.summary(), file=sys.stderr)
    opts = _pairs(args.set, "option")
    init = _pairs(args.init, "option") if args.init else None
    res = identify.fit(rec, args.model, method=args.method, starts=args.starts, smooth=args.smooth, max_iter=args.max_iter, seed=args.seed, progress=progress, init=init, model_options=opts)
    summary = report.write_report(res, out, plot=not args.no_plot)
    if args.json:
        print(json.dumps(report.json_ready(summary)))
    else:
        print(report.format_summary(summary))
        print("files written:")
        for k, v in summary["files"].items():
            print(f"  {k:5s} {v}")
    return 0
