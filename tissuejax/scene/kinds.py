"""The body-kind registry: body models whose scenes parse, build and run through functions of
their own (today the long-element bodies, ``model = "lem"``; the FEM and spring bodies are the
built-in kind of :mod:`tissuejax.scene.build` / :mod:`tissuejax.scene.run`).

A kind registers itself when its module is imported (:func:`register_body_kind`); the
modules of the package that provide kinds are listed in :data:`BODY_KIND_MODULES` and
imported on first lookup, so that :mod:`tissuejax.scene` does not import them (no import
cycle: ``tissuejax.lem.scene`` depends on ``tissuejax.scene``, not the other way round) and
a scene without such a body never loads them.  A third-party kind registers the same way.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable, Mapping

__all__ = ["BodyKind", "BODY_KIND_MODULES", "register_body_kind", "body_kinds", "kind_of_raw", "kind_of_scene", "kind_of_built"]

#: body kind -> the module that registers it on import
BODY_KIND_MODULES: dict[str, str] = {"lem": "tissuejax.lem.scene"}

_KINDS: dict[str, "BodyKind"] = {}


@dataclasses.dataclass(frozen=True)
class BodyKind:
    """One body kind.  ``name``: the body's ``model`` value; ``detect(raw)``: True when a raw
    TOML document (dict) is a scene of this kind; ``parse(raw, *, text, base_dir,
    default_name)`` -> :class:`~tissuejax.scene.Scene`; ``build(scene)`` -> the kind's built
    object (of type ``built_type``); ``run(scene_or_built, out_dir, progress, *, phase_hook)``
    -> the summary dict of :func:`tissuejax.scene.run_scene`; ``schema``: the pydantic model of
    the kind's scene file (:mod:`tissuejax.scene.schema`), which joins the JSON Schema of scene
    files (None: not described there)."""

    name: str
    detect: Callable[[Mapping[str, Any]], bool]
    parse: Callable[..., Any]
    build: Callable[[Any], Any]
    run: Callable[..., dict]
    built_type: type
    schema: type | None = None


def register_body_kind(kind: BodyKind) -> None:
    """Add (or replace) a body kind."""
    if not isinstance(kind, BodyKind):
        raise TypeError(f"register_body_kind takes a BodyKind, got {type(kind).__name__}")
    _KINDS[kind.name] = kind


def body_kinds() -> tuple[BodyKind, ...]:
    """Every registered kind, importing the providers of :data:`BODY_KIND_MODULES` first."""
    for name, module in BODY_KIND_MODULES.items():
        if name not in _KINDS:
            importlib.import_module(module)
            if name not in _KINDS:
                raise RuntimeError(f"{module} was imported but did not register the body kind {name!r}")
    return tuple(_KINDS.values())


def kind_of_raw(raw: Mapping[str, Any]) -> BodyKind | None:
    """The kind whose ``detect`` accepts the raw document, or None (the built-in kind)."""
    return next((k for k in body_kinds() if k.detect(raw)), None)


def kind_of_scene(scene: Any) -> BodyKind | None:
    """The kind of a parsed scene (a body whose ``model`` names a registered kind), or None."""
    models = {getattr(b, "model", None) for b in getattr(scene, "bodies", ())}
    return next((k for k in body_kinds() if k.name in models), None)


def kind_of_built(built: Any) -> BodyKind | None:
    """The kind whose ``built_type`` ``built`` is, or None."""
    return next((k for k in body_kinds() if isinstance(built, k.built_type)), None)
