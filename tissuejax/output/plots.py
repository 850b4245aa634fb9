"""PNG plots of a run's main output (matplotlib, from ``tissuejax[plot]``, is imported only when
a plot is drawn)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..atomic import atomic_path

PathLike = str | os.PathLike


# ----------------------------------------------------------------------------------------
# plot
def plot_series(
    path: PathLike,
    x: Any,
    ys: Mapping[str, Any],
    xlabel: str,
    ylabel: str,
    title: str = "",
    *,
    dpi: int = 120,
) -> Path:
    """Plot one or more curves ``ys`` (label -> (M,) values) against ``x`` (M,) to a PNG
    file, atomically; returns the path.  Labels should carry units, e.g.
    ``xlabel="time [s]"``.  Uses matplotlib's Agg canvas directly (pyplot and the global
    backend are left alone).  Raises ``ImportError`` naming ``pip install
    'tissuejax[plot]'`` when matplotlib is missing."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError("plot_series needs matplotlib, which is not installed: pip install 'tissuejax[plot]'") from err
    xa = np.asarray(x, dtype=np.float64)
    if xa.ndim != 1:
        raise ValueError(f"x must be (M,), got shape {xa.shape}")
    if not ys:
        raise ValueError("ys is empty: give at least one curve {label: values}")
    curves = {}
    for label, y in ys.items():
        ya = np.asarray(y, dtype=np.float64)
        if ya.shape != xa.shape:
            raise ValueError(f"curve {label!r} has shape {ya.shape}; expected the shape of x {xa.shape}")
        curves[str(label)] = ya
    fig = Figure(figsize=(6.4, 4.0), layout="tight")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for label, ya in curves.items():
        ax.plot(xa, ya, label=label, marker="." if xa.size <= 50 else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(curves) > 1 or any(curves):
        ax.legend()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path
