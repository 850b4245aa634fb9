"""The forward models of parameter identification by name: ``MODELS`` (name → factory
``factory(recording, **options) -> Model``), :func:`register_model` to plug in another,
:func:`make_model` to build one (the way :func:`tissuejax.models.springs.register_law` keeps
spring laws).

Built in: ``"mass-spring"`` (:class:`~tissuejax.identify.models.MassSpringThigh`) and ``"fem"``
(:class:`~tissuejax.identify.models.FEMModel`).  ``"lem"``
(:class:`~tissuejax.identify.lem_model.LEMModel`) is registered on first use, so that
:mod:`tissuejax.lem` is imported only when an LEM fit asks for it.  Import graph: this module →
:mod:`.models`, :mod:`.lem_model` → :mod:`.base` (no cycle).
"""

from __future__ import annotations

from typing import Callable

from .recording import Recording
from .base import Model, ModelError
from .models import FEMModel, MassSpringThigh

__all__ = ["MODELS", "register_model", "make_model", "lem_available"]

MODELS: dict[str, Callable[..., Model]] = {"mass-spring": MassSpringThigh, "fem": FEMModel}


def register_model(name: str, factory: Callable[..., Model]) -> None:
    """Add a model: ``factory(recording, **options) -> Model``."""
    MODELS[name] = factory


def lem_available() -> tuple[bool, str]:
    """(True, "") when :mod:`tissuejax.lem` imports and provides the contracted API."""
    try:
        from .. import lem  # noqa: F401
    except Exception as err:  # pragma: no cover - depends on the LEM package
        return False, f"tissuejax.lem is not importable ({type(err).__name__}: {err})"
    missing = [n for n in ("build", "make_params", "solve") if not hasattr(lem, n)]
    if missing:
        return False, f"tissuejax.lem lacks {missing}"
    return True, ""


def make_model(name: str, rec: Recording, **options) -> Model:
    """The registered model ``name`` for ``rec`` (``ModelError`` naming the choices)."""
    if name == "lem" and "lem" not in MODELS:
        ok, why = lem_available()
        if not ok:
            raise ModelError(f"the LEM model is not available: {why}")
        from .lem_model import LEMModel  # the adapter (tissuejax.lem → Model), imported only when asked for

        register_model("lem", LEMModel)
    if name not in MODELS:
        raise ModelError(f"unknown model {name!r}; choose one of {sorted(set(MODELS) | {'lem'})}")
    return MODELS[name](rec, **options)
