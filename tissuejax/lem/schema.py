"""The tables of a scene with a long-element body (``model = "lem"``), as
:mod:`tissuejax.scene.schema` models: the validator, the Python builder and the JSON Schema of
these scenes (registered with the body kind, so ``tissuejax schema`` includes them).  The
format is described in :mod:`tissuejax.lem.scene`."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from ..errors import SceneError
from ..scene import keys
from ..scene.schema import (
    HERE,
    Bool,
    Choice,
    Gravity,
    Integer,
    Name,
    Output,
    Real,
    SceneTable,
    Str,
    Table,
    Tables,
    Times,
    Trajectory,
    Vector,
    BoxPunchShape,
    FlatPunchShape,
    PlaneShape,
    SphereShape,
    field,
    generator_union,
    refuse,
    tagged_union,
)

__all__ = [
    "LiverSurface",
    "EllipsoidSurface",
    "BoxSurface",
    "SurfaceFile",
    "LEMMaterial",
    "LEMSettings",
    "LEMBody",
    "LEMSphere",
    "LEMPlane",
    "LEMFlatPunch",
    "LEMBoxPunch",
    "LEMSolver",
    "LEMSceneFile",
    "SURFACES",
]

_P = "(0, inf)"


class LiverSurface(Table):
    """The smooth liver-like surface of :func:`tissuejax.lem.geometry.liver_surface` [m]."""

    generator: Literal["liver"] = "liver"
    subdivisions: Integer(0) | None = None
    semi_axes: Vector(3, _P) | None = None
    center: Vector(3) | None = None
    taper: Real("[0, 1)") | None = None
    arch: Real() | None = None
    bend: Real() | None = None


class EllipsoidSurface(Table):
    """An ellipsoid of ``semi_axes`` [m] about ``center``."""

    generator: Literal["ellipsoid"] = "ellipsoid"
    semi_axes: Vector(3, _P) | None = None
    center: Vector(3) | None = None
    subdivisions: Integer(0) | None = None


class BoxSurface(Table):
    """A closed box surface of ``size`` [m] at ``origin`` with ``n`` cells per edge."""

    generator: Literal["box"] = "box"
    size: Vector(3, _P) | None = None
    origin: Vector(3) | None = None
    n: Integer(1) | None = None


class SurfaceFile(Table):
    """A closed surface file (OBJ/STL/PLY/OFF/VTK/...; a volume mesh gives its boundary)."""

    file: Str


SURFACES: dict[str, type[Table]] = {"liver": LiverSurface, "ellipsoid": EllipsoidSurface, "box": BoxSurface}


class LEMMaterial(Table):
    """Young's modulus E [Pa] of the long elements and the density rho [kg/m³]."""

    E: Real(_P)
    rho: Real("[0, inf)") = 1050.0


def _families(v: Any, path: str) -> tuple:
    items = keys.sequence(v, path, what='axis names "x", "y", "z"')
    out = []
    for k, a in enumerate(items):
        if a not in ("x", "y", "z") or a in out:
            raise SceneError(f'{path}[{k}] must be one of "x", "y", "z" (each at most once), got {keys.show(a)}')
        out.append(a)
    if not out:
        raise SceneError(f"{path} must list 1 to 3 axes")
    return tuple(a for a in "xyz" if a in out)


Families = field(_families, {"type": "array", "items": {"enum": ["x", "y", "z"]}, "minItems": 1, "maxItems": 3, "uniqueItems": True}, tuple[str, ...])


class LEMSettings(Table):
    """The long elements: grid ``spacing`` [m], element ``families`` (axes), ``mode`` (two-ended
    or anchored on a ``support`` side), surface ``tension`` [N/m] (default 0.5·E·spacing), gravity
    ``baseline``, the contact active set (``max_contacts``, ``max_iter``) and ``min_alignment``."""

    spacing: Real(_P)
    families: Families = ("x", "y", "z")
    mode: Choice(("two_ended", "anchored")) = "two_ended"
    support: Choice(("-x", "+x", "-y", "+y", "-z", "+z")) | None = None
    tension: Real("[0, inf)") | None = None
    baseline: Bool = False
    max_contacts: Integer(1) = 64
    max_iter: Integer(1) = 16
    min_alignment: Real("[0, 1]") = 0.5

    @model_validator(mode="after")
    def _support_needs_anchored(self) -> "LEMSettings":
        if self.support is not None and self.mode != "anchored":
            raise refuse(f'{HERE}.support is only used with mode = "anchored"')
        return self


class LEMBody(Table):
    """A long-element body: its closed surface, material and LEM settings (float64 only)."""

    name: Name | None = None
    model: Literal["lem"] = "lem"
    surface: generator_union(SURFACES, SurfaceFile)
    material: LEMMaterial
    lem: LEMSettings
    dtype: Choice(("float64",)) = "float64"


class _LEMTool(Table):
    name: Name | None = None
    trajectory: Trajectory

    @model_validator(mode="before")
    @classmethod
    def _no_contact(cls, data: Any) -> Any:
        if isinstance(data, dict) and "contact" in data:
            raise refuse(f"{HERE}.contact: a long-element body imposes the contact displacements (no penalty); remove the contact table")
        return data


class LEMSphere(_LEMTool, SphereShape):
    """A spherical tool pressing on a long-element body."""


class LEMPlane(_LEMTool, PlaneShape):
    """A planar tool."""


class LEMFlatPunch(_LEMTool, FlatPunchShape):
    """A flat cylindrical punch."""


class LEMBoxPunch(_LEMTool, BoxPunchShape):
    """A box punch."""


LEMTool = tagged_union("shape", {"sphere": LEMSphere, "plane": LEMPlane, "flat_punch": LEMFlatPunch, "box_punch": LEMBoxPunch})


class LEMSolver(Table):
    """The static LEM solve: ``load_steps`` frames of a static scene; a quasistatic scene's
    ``n_steps`` over ``duration`` [s] (default the tool's trajectory end) or its ``times`` [s]."""

    type: Literal["static"] = "static"
    load_steps: Integer(1) = 1
    n_steps: Integer(1) | None = Field(None, description="quasistatic only (default 20)")
    times: Times | None = Field(None, description="quasistatic only")
    duration: Real(_P) | None = Field(None, description="quasistatic only [s]")

    @model_validator(mode="after")
    def _times_alone(self) -> "LEMSolver":
        if self.times is not None and (self.n_steps is not None or self.duration is not None):
            raise refuse("solver.times lists the quasistatic times; do not combine it with n_steps or duration")
        if self.times is not None and any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise refuse(f"solver.times must increase strictly, got {list(self.times)}")
        return self


class LEMSceneFile(Table):
    """A scene file whose (single) body is a long-element body."""

    scene: SceneTable = SceneTable()
    body: Annotated[Tables(LEMBody), Field(min_length=1, max_length=1)]
    gravity: Gravity | None = None
    tool: Annotated[Tables(LEMTool), Field(max_length=1)] = []
    solver: LEMSolver = LEMSolver()
    output: Output = Output()

    @model_validator(mode="before")
    @classmethod
    def _lem_scene_shape(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        for key, what in (("constraint", "[[constraint]]"), ("load", "[[load]]")):
            if key in data:
                raise refuse(f'{what} is not available for a long-element body: supports come from lem.mode = "anchored" (support = "-z"), loads from gravity and the tool')
        bodies = data.get("body")
        if isinstance(bodies, list) and len(bodies) != 1:
            raise refuse(f"a scene with a long-element body has exactly one [[body]], got {len(bodies)}")
        tools = data.get("tool")
        if isinstance(tools, list) and len(tools) > 1:
            raise refuse(f"a long-element scene takes at most one [[tool]], got {len(tools)}")
        info = data.get("scene")
        kind = info.get("kind") if isinstance(info, dict) else getattr(info, "kind", None)
        if kind == "dynamic":
            raise refuse('scene.kind = "dynamic" is not available for a long-element body (the LEM solve is static, SPEC §4.1); use "quasistatic"')
        return data

    @model_validator(mode="after")
    def _quasistatic_keys(self) -> "LEMSceneFile":
        if self.scene.kind == "static":
            for k in ("n_steps", "times", "duration"):
                if k in self.solver.model_fields_set:
                    raise refuse(f'solver.{k} is only used with scene.kind = "quasistatic"')
        return self
