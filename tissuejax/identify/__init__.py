"""Parameter identification from recorded indentation / compression data (SPEC §2.5).

``fit(recording, model="mass-spring" | "fem" | "lem", method="lm" | "adam-lbfgs")`` fits a
forward model registered in :mod:`.registry` (interface and shared helpers in :mod:`.base`) to a
:class:`tissuejax.identify.recording.Recording` with exact derivatives through the equilibrium solves;
:mod:`.report` writes the JSON report and the PNG.
"""

from .fit import FitResult, Problem, fit, pack, predict
from .base import Model, ModelError, Param
from .models import FEMModel, MassSpringThigh
from .registry import MODELS, lem_available, make_model, register_model
from . import geometry, synthetic, viscous

__all__ = [
    "fit",
    "FitResult",
    "Problem",
    "pack",
    "predict",
    "MODELS",
    "Model",
    "ModelError",
    "Param",
    "MassSpringThigh",
    "FEMModel",
    "make_model",
    "register_model",
    "lem_available",
    "geometry",
    "synthetic",
    "viscous",
]
