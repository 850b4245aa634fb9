"""The scene file's schema: pydantic v2 models of every TOML table, one class per table kind.

These models are three things at once:

* **the validator** of a scene file: :func:`validate` turns a TOML dict into a :class:`SceneFile`
  or raises one :class:`~tissuejax.errors.SceneError` that lists every problem, each with its key
  path, what is allowed and, for a misspelt key or choice, the closest valid one ("did you
  mean");
* **a typed Python scene builder**: ``SceneFile(body=[FEMBody(mesh=BeamMesh(res="r2"), material=
  Material(E=1e5, nu=0.45, rho=1000.0))], constraint=[Fixed(nodes="clamp")])`` validates on
  construction, and :func:`tissuejax.scene.load_scene` accepts it as well as a file;
  :meth:`SceneFile.to_toml` writes it back as a scene file;
* **the JSON Schema** for editors (:func:`json_schema`, ``tissuejax schema``).

Every field's type is a :mod:`tissuejax.scene.keys` converter wrapped for pydantic
(:func:`_field`), so a value is checked by the same code, with the same message, whichever way the
scene arrives.  Discriminated unions select the table kind from its ``type`` / ``shape`` /
``generator`` / ``model`` key.  Cross-key checks that need several tables (unique names, body
references, what a solver can drive) stay in :mod:`tissuejax.scene.spec`, which turns the models
into the frozen spec dataclasses the builder consumes.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Annotated, Any, Callable, Literal, Mapping, Union

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, TypeAdapter, ValidationError, WithJsonSchema, model_validator
from pydantic_core import PydanticCustomError

from ..errors import SceneError
from .. import mesh as tmesh
from ..models import fem as _fem, springs as _springs
from ..solvers import newton as _newton, options as _options
from . import keys

__all__ = [
    "SceneFile",
    "SceneTable",
    "FEMBody",
    "SpringBody",
    "BeamMesh",
    "BoxMesh",
    "LayeredSlabMesh",
    "Layer",
    "ThighMesh",
    "CylinderMesh",
    "MeshFile",
    "Box",
    "Material",
    "Region",
    "Springs",
    "Fixed",
    "Displacement",
    "Gravity",
    "Force",
    "Pressure",
    "Contact",
    "Indent",
    "LinearMove",
    "Constant",
    "Keyframes",
    "Sphere",
    "Plane",
    "Capsule",
    "FlatPunch",
    "BoxPunch",
    "MeshTool",
    "MeshToolContact",
    "Static",
    "Implicit",
    "Explicit",
    "ODE",
    "MeanDisplacement",
    "MaxDisplacement",
    "PointDisplacement",
    "Reaction",
    "EnergyProbe",
    "Output",
    "validate",
    "validate_table",
    "json_schema",
    "keys_of",
    "to_toml",
]

HERE = "\x00"
"""Placeholder for the key path in a message (filled in from the error's location)."""
_PATH = HERE
_TAG = "\x01"  # prefix of a discriminated-union tag (dropped from the key path)
_POS = "(0, inf)"
_NONNEG = "[0, inf)"


# ========================================================================================
# Field types: a keys converter as a pydantic type, with its JSON Schema
def _plain(v: Any) -> Any:
    """Python-builder input in the TOML shape: tuples and arrays become lists."""
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        return _plain(v.tolist())
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def refuse(message: str) -> PydanticCustomError:
    """The error a table validator raises: ``message`` with :data:`HERE` for the table's key path."""
    return PydanticCustomError("tissuejax", "{message}", {"message": message})


def _checked(conv: Callable[[Any, str], Any]) -> Callable[[Any], Any]:
    def run(v: Any) -> Any:
        try:
            return conv(_plain(v), _PATH)
        except SceneError as err:
            raise refuse(str(err)) from None

    return run


def field(conv: Callable[[Any, str], Any], schema: dict, py: Any = Any) -> Any:
    """The pydantic type of a value checked by ``conv(value, path)`` (a keys converter)."""
    return Annotated[py, BeforeValidator(_checked(conv)), WithJsonSchema(schema)]


def _number_schema(spec: str) -> dict:
    lo, hi, lo_in, hi_in = keys.interval(spec)
    out: dict[str, Any] = {"type": "number"}
    if not math.isinf(lo):
        out["minimum" if lo_in else "exclusiveMinimum"] = lo
    if not math.isinf(hi):
        out["maximum" if hi_in else "exclusiveMaximum"] = hi
    return out


def Real(spec: str = "(-inf, inf)") -> Any:
    """A finite number in the interval ``spec`` (e.g. ``"(0, inf)"``)."""
    return field(keys.real(spec), _number_schema(spec), float)


def Integer(minimum: int | None = None) -> Any:
    return field(keys.integer(minimum), {"type": "integer"} | ({} if minimum is None else {"minimum": minimum}), int)


def Choice(options: tuple[str, ...]) -> Any:
    return field(keys.choice(options), {"type": "string", "enum": list(options)}, str)


def Vector(n: int = 3, spec: str = "(-inf, inf)", *, allow_inf: bool = False) -> Any:
    item = _number_schema(spec)
    return field(keys.vector(n, spec, allow_inf=allow_inf), {"type": "array", "items": item, "minItems": n, "maxItems": n}, tuple[float, ...])


def _vec_schema(n: int = 3) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}


Bool = field(keys.boolean, {"type": "boolean"}, bool)
Str = field(keys.string, {"type": "string"}, str)
Name = field(keys.identifier, {"type": "string", "minLength": 1, "pattern": "^[^/\\s]([^/]*[^/\\s])?$"}, str)
Direction = field(keys.direction, _vec_schema() | {"description": "a non-zero direction"}, tuple[float, ...])
Times = field(keys.reals(_NONNEG), {"type": "array", "items": {"type": "number", "minimum": 0}, "minItems": 1}, tuple[float, ...])


def _components(v: Any, path: str) -> str:
    s = keys.string(v, path)
    if not s or any(c not in "xyz" for c in s) or len(set(s)) != len(s):
        raise SceneError(f'{path} must be a non-empty subset of "xyz" (e.g. "xyz", "z", "xy"), got {s!r}')
    return "".join(c for c in "xyz" if c in s)


Components = field(_components, {"type": "string", "pattern": "^(?!.*(.).*\\1)[xyz]{1,3}$"}, str)


def projection(v: Any, path: str) -> bool | str:
    return keys.projection(v, path)


Projection = field(projection, {"anyOf": [{"type": "boolean"}, {"const": "auto"}]}, Union[bool, str])


def _beam_res(v: Any, path: str) -> str | tuple[int, ...]:
    if isinstance(v, str):
        return keys.choice(tuple(tmesh.BEAM_RESOLUTIONS))(v, path)
    return keys.int_vector(3)(v, path)


BeamRes = field(
    _beam_res, {"anyOf": [{"enum": list(tmesh.BEAM_RESOLUTIONS)}, {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 3, "maxItems": 3}]}, Union[str, tuple[int, ...]]
)


def _explicit_dt(v: Any, path: str) -> float | str:
    if isinstance(v, str):
        if v != "auto":
            raise SceneError(f'{path} must be a time step in seconds or "auto", got {v!r}')
        return v
    return keys.real(_POS)(v, path)


ExplicitDt = field(_explicit_dt, {"anyOf": [{"type": "number", "exclusiveMinimum": 0}, {"const": "auto"}]}, Union[float, str])


def _array_of_tables(v: Any, path: str) -> list:
    if isinstance(v, dict):
        raise SceneError(f"{path} must be an array of tables: write [[{path}]] (double brackets) or {path} = [{{...}}]")
    if not isinstance(v, list):
        raise SceneError(f"{path} must be a list of tables, got {keys.show(v)}")
    return v


def Tables(item: Any) -> Any:
    """An array of tables (``[[name]]``) of ``item``."""
    return Annotated[list[item], BeforeValidator(_checked_tables)]


def _checked_tables(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return list(v)
    try:
        return _array_of_tables(v, _PATH)
    except SceneError as err:
        raise refuse(str(err)) from None


_UNIONS: list[dict] = []  # the context of every discriminated union (its error message is the index)


def _discriminator(tag: Callable[[Any], str | None], ctx: dict) -> Discriminator:
    """A callable discriminator whose failure is reported with ``ctx`` (kept in :data:`_UNIONS`
    and named by the error message: a Discriminator must stay hashable)."""
    _UNIONS.append(ctx)
    return Discriminator(tag, custom_error_type="tissuejax_union", custom_error_message=f"union {len(_UNIONS) - 1}")


def tagged_union(tag_key: str, members: Mapping[str, type], *, default: str | None = None, what: str | None = None) -> Any:
    """A table whose kind is chosen by its ``tag_key`` (discriminated union of ``members``)."""

    def tag(v: Any) -> str | None:
        if isinstance(v, BaseModel):
            return _TAG + str(getattr(v, tag_key))
        if not isinstance(v, dict):
            return None
        t = v.get(tag_key, default)
        return _TAG + t if isinstance(t, str) else None

    ctx = {"key": tag_key, "choices": list(members), "default": default, "what": what}
    return Annotated[
        Union[tuple(Annotated[m, Tag(_TAG + name)] for name, m in members.items())],
        _discriminator(tag, ctx),
    ]


# ========================================================================================
# Tables
class _TableMeta(type(BaseModel)):
    def __call__(cls, *args: Any, **data: Any) -> Any:
        """Build the table from keyword arguments (the Python scene builder); a bad value raises
        :class:`~tissuejax.errors.SceneError` naming ``<Class>.<key>``.  (Validation of nested
        tables does not pass through here: it keeps the key path of the file.)"""
        try:
            return super().__call__(*args, **data)
        except ValidationError as err:
            _raise(err, cls.__name__)


class Table(BaseModel, metaclass=_TableMeta):
    """A TOML table: unknown keys are refused (with the valid ones and the closest listed);
    fields validate with the :mod:`~tissuejax.scene.keys` converters."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    @model_validator(mode="before")
    @classmethod
    def _known_keys(cls, data: Any) -> Any:
        if isinstance(data, BaseModel):
            return data
        if not isinstance(data, dict):
            raise refuse(f"{_PATH} must be a table, got {keys.show(data)}")
        valid = keys_of(cls)
        for k in data:
            if k not in valid:
                raise PydanticCustomError("tissuejax_unknown", "unknown key {key}", {"key": k, "valid": list(valid)})
        return data

    def to_toml(self) -> str:
        """The table as TOML text (keys left at None and empty tables omitted); validating the
        text again gives an equal model."""
        return to_toml(self.model_dump(exclude_none=True, by_alias=True))


_KIND_KEYS = ("type", "shape", "generator")


def keys_of(cls: type[BaseModel]) -> tuple[str, ...]:
    """The TOML keys of a table model: its kind key (type, shape, generator) first, then the
    others in declaration order."""
    names = tuple(f.alias or name for name, f in cls.model_fields.items())
    return tuple(k for k in names if k in _KIND_KEYS) + tuple(k for k in names if k not in _KIND_KEYS)


class SceneTable(Table):
    """``[scene]``: the name (default: the file's stem), a description, the kind."""

    name: Name | None = None
    description: Str = ""
    kind: Choice(("static", "quasistatic", "dynamic")) = "static"


class Box(Table):
    """An axis-aligned box of nodes [m]: min, max (each component may be ±inf)."""

    min: Vector(3, allow_inf=True) = (-math.inf,) * 3
    max: Vector(3, allow_inf=True) = (math.inf,) * 3

    @model_validator(mode="after")
    def _ordered(self) -> "Box":
        if any(a > b for a, b in zip(self.min, self.max)):
            raise refuse(f"{_PATH}: min {list(self.min)} must be <= max {list(self.max)} in every component")
        return self


def _selector_tag(v: Any) -> str | None:
    if isinstance(v, str):
        return _TAG + "name"
    if isinstance(v, (dict, Box)):
        return _TAG + "box"
    return None


Nodes = Annotated[
    Union[Annotated[Name, Tag(_TAG + "name")], Annotated[Box, Tag(_TAG + "box")]],
    Discriminator(_selector_tag, custom_error_type="tissuejax_selector", custom_error_message="invalid node selection"),
]
"""A node selection: a node-set name (or "all" / "surface") or a :class:`Box`."""

NodeSets = Annotated[dict[Name, Box], Field(description="extra named node sets: NAME = {min = [x, y, z], max = [x, y, z]}")]


class _Mesh(Table):
    """A generated mesh (``generator`` names it); ``node_sets`` adds named boxes."""


class BeamMesh(_Mesh):
    """The cantilever beam (VALIDATION §1): a named resolution or [nx, ny, nz] cells; size [m]."""

    generator: Literal["beam"] = "beam"
    res: BeamRes = "base"
    size: Vector(3, _POS) | None = None
    node_sets: NodeSets = {}


class BoxMesh(_Mesh):
    """A box of nx × ny × nz hexahedra (5 tetrahedra each) of ``size`` [m] at ``origin`` [m]."""

    generator: Literal["box"] = "box"
    nx: Integer(1)
    ny: Integer(1)
    nz: Integer(1)
    size: Vector(3, _POS) | None = None
    origin: Vector(3) | None = None
    node_sets: NodeSets = {}


class Layer(Table):
    """One layer of a layered slab: name (its region), thickness [m], cells through it."""

    name: Name
    thickness: Real(_POS)
    cells: Integer(1)


class LayeredSlabMesh(_Mesh):
    """A slab of stacked layers (regions) over size_xy [m] with n_xy cells."""

    generator: Literal["layered_slab"] = "layered_slab"
    size_xy: Vector(2, _POS)
    layers: Annotated[Tables(Layer), Field(min_length=1)]
    n_xy: field(keys.int_vector(2), {"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 2, "maxItems": 2}, tuple[int, ...]) | None = None
    origin: Vector(3) | None = None
    node_sets: NodeSets = {}


class ThighMesh(_Mesh):
    """The two-layer thigh (bone, muscle, fat/skin) of the seed's echography simulator [m]."""

    generator: Literal["thigh"] = "thigh"
    bone_radius: Real(_POS) | None = None
    outer_radius: Real(_POS) | None = None
    length: Real(_POS) | None = None
    skin_thickness: Real(_NONNEG) | None = None
    n_core: Integer(1) | None = None
    n_tissue: Integer(1) | None = None
    n_z: Integer(1) | None = None
    include_bone: Bool | None = None
    node_sets: NodeSets = {}


class CylinderMesh(_Mesh):
    """A cylinder of ``radius`` and ``height`` [m] along z at ``origin``."""

    generator: Literal["cylinder"] = "cylinder"
    radius: Real(_POS)
    height: Real(_POS)
    n_xy: Integer(1) | None = None
    n_z: Integer(1) | None = None
    origin: Vector(3) | None = None
    node_sets: NodeSets = {}


class SphereCapMesh(_Mesh):
    """A quarter spherical cap of ``radius`` [m] up to ``cap_radius`` [m], its flat far face
    ``height`` [m] from the apex at ``origin``, graded toward the apex (``n_fine`` cells over
    ``fine_extent`` [m], then ``growth``), curved face up or down (``facing``)."""

    generator: Literal["sphere_cap"] = "sphere_cap"
    radius: Real(_POS)
    cap_radius: Real(_POS)
    height: Real(_POS)
    fine_extent: Real(_POS)
    n_fine: Integer(1) | None = None
    growth: Real("(1, inf)") | None = None
    n_theta: Integer(1) | None = None
    origin: Vector(3) | None = None
    facing: Choice(("up", "down")) | None = None
    node_sets: NodeSets = {}


class MeshFile(Table):
    """A mesh file read with meshio (tetrahedra; cell data ``region`` optional)."""

    file: Str
    region_names: Annotated[list[Name], BeforeValidator(lambda v: list(v) if isinstance(v, tuple) else v)] | None = None
    node_sets: NodeSets = {}


GENERATORS: dict[str, type[_Mesh]] = {"beam": BeamMesh, "box": BoxMesh, "layered_slab": LayeredSlabMesh, "thigh": ThighMesh, "cylinder": CylinderMesh, "sphere_cap": SphereCapMesh}
"""generator name → its mesh table."""
GENERATOR_FUNCTIONS: dict[str, Callable[..., tmesh.Mesh]] = {
    "beam": tmesh.beam,
    "box": tmesh.box,
    "layered_slab": tmesh.layered_slab,
    "thigh": tmesh.thigh,
    "cylinder": tmesh.cylinder,
    "sphere_cap": tmesh.sphere_cap,
}


def generator_union(generators: Mapping[str, type[Table]], file_model: type[Table]) -> Any:
    """A table that is either ``{generator = NAME, ...}`` (one of ``generators``) or ``{file =
    "path", ...}`` (``file_model``); giving both, or neither, is refused with the choices."""

    def tag(v: Any) -> str | None:
        if isinstance(v, file_model):
            return _TAG + "file"
        if isinstance(v, BaseModel):
            return _TAG + str(getattr(v, "generator", "?"))
        if not isinstance(v, dict):
            return None
        if "generator" in v:
            if "file" in v:
                return None  # both: refused with "give either generator = ... or file = ..."
            return _TAG + v["generator"] if isinstance(v["generator"], str) else _TAG + "?"
        return _TAG + "file" if "file" in v else None

    members = dict(generators) | {"file": file_model}
    return Annotated[
        Union[tuple(Annotated[m, Tag(_TAG + g)] for g, m in members.items())],
        _discriminator(tag, {"key": "generator", "choices": list(generators), "default": None, "what": "generator_or_file"}),
    ]


MeshTable = generator_union(GENERATORS, MeshFile)


class Region(Table):
    """Per-region overrides of the material (E [Pa], nu, rho [kg/m³])."""

    E: Real(_POS) | None = None
    nu: Real("(-1, 0.5)") | None = None
    rho: Real(_POS) | None = None


class Material(Table):
    """E [Pa], nu (Poisson's ratio), rho [kg/m³], and per-region overrides."""

    E: Real(_POS) | None = None
    nu: Real("(-1, 0.5)") | None = None
    rho: Real(_POS) | None = None
    regions: dict[str, Region] = {}


class Springs(Table):
    """Spring parameters: k [N/m] (relative law default E·l0²), c [N·s/m], and the law's own
    parameter (hyperbolic: dmax [m]; exponential: beta [1/m]; polynomial: k3 [N/m³])."""

    k: Real(_NONNEG) | None = None
    c: Real(_NONNEG) = 0.0
    dmax: Real(_POS) | None = None
    beta: Real(_NONNEG) | None = None
    k3: Real(_NONNEG) | None = None


SPRING_LAW_PARAMS = {"hyperbolic": ("dmax",), "exponential": ("beta",), "polynomial": ("k3",)}


class _Body(Table):
    name: Name | None = None
    mesh: MeshTable
    material: Material
    velocity: Vector(3) = Field((0.0, 0.0, 0.0), description="initial velocity of every node [m/s] (dynamic scenes)")
    dtype: Choice(("float64", "float32")) = "float64"


class FEMBody(_Body):
    """A tetrahedral FEM body with a material law of the registry."""

    model: Literal["fem"] = "fem"
    law: Choice(tuple(_fem.LAWS)) = "stable_neohookean"

    @model_validator(mode="before")
    @classmethod
    def _no_springs(cls, data: Any) -> Any:
        if isinstance(data, dict) and "springs" in data:
            raise refuse(f'{_PATH}.springs is only used with model = "springs"')
        return data

    @model_validator(mode="after")
    def _material_complete(self) -> "FEMBody":
        m = self.material
        for k in ("E", "nu", "rho"):
            if getattr(m, k) is None and not m.regions:
                raise refuse(f"{_PATH}.material.{k} is required for an FEM body (or give it per region in {_PATH}.material.regions)")
        return self


class SpringBody(_Body):
    """A mass-spring network over the mesh edges with a spring law of the registry."""

    model: Literal["springs"] = "springs"
    law: Choice(tuple(_springs.SPRING_LAWS)) = "relative"
    springs: Springs | None = None

    @model_validator(mode="after")
    def _law_parameters(self) -> "SpringBody":
        if self.material.rho is None and not self.material.regions:
            raise refuse(f"{_PATH}.material.rho is required (the lumped nodal masses)")
        s = self.springs or Springs()
        allowed = ("k", "c") + SPRING_LAW_PARAMS.get(self.law, ())
        for key in s.model_fields_set:
            if key not in allowed:
                raise refuse(f"{_PATH}.springs.{key} is not a parameter of spring law {self.law!r} (its parameters: {', '.join(allowed)})")
        if s.k is None and (self.law != "relative" or self.material.E is None):
            raise refuse(f"{_PATH}.springs.k is required (the relative law defaults it to E·l0² when material.E is given)")
        for key in SPRING_LAW_PARAMS.get(self.law, ()):
            if getattr(s, key) is None:
                raise refuse(f"{_PATH}.springs.{key} is required")
        return self


def _body_tag(v: Any) -> str | None:
    if isinstance(v, _Body):
        return _TAG + v.model
    if not isinstance(v, dict):
        return None
    m = v.get("model", "fem")
    return _TAG + m if isinstance(m, str) else _TAG + "?"


Body = Annotated[
    Union[Annotated[FEMBody, Tag(_TAG + "fem")], Annotated[SpringBody, Tag(_TAG + "springs")]],
    _discriminator(_body_tag, {"key": "model", "choices": ["fem", "springs"], "default": "fem", "what": None}),
]


class Ramped(Table):
    """How a prescribed quantity is applied: ``ramp`` load | time | none, over ``ramp_time`` [s]."""

    ramp: Choice(("load", "time", "none")) = "load"
    ramp_time: Real(_POS) | None = None

    @model_validator(mode="after")
    def _ramp_time_needs_time(self):
        if self.ramp_time is not None and self.ramp != "time":
            raise refuse(f'{_PATH}.ramp_time is only used with ramp = "time" (ramp is {self.ramp!r})')
        return self


class Fixed(Table):
    """Fixed components of a node selection."""

    type: Literal["fixed"] = "fixed"
    nodes: Nodes
    body: Name | None = None
    components: Components = "xyz"


class Displacement(Ramped):
    """A prescribed displacement ``value`` [m] of the selected components, ramped."""

    type: Literal["displacement"] = "displacement"
    nodes: Nodes
    body: Name | None = None
    components: Components = "xyz"
    value: Vector(3)


Constraint = tagged_union("type", {"fixed": Fixed, "displacement": Displacement})


class Gravity(Ramped):
    """Gravity g [m/s²], ramped."""

    g: Vector(3) = (0.0, 0.0, -9.81)


class Force(Ramped):
    """A total force [N] over the selected nodes (uniform, or by lumped area)."""

    type: Literal["force"] = "force"
    name: Name | None = None
    nodes: Nodes
    body: Name | None = None
    force: Vector(3)
    distribution: Choice(("uniform", "area")) = "uniform"


class Pressure(Ramped):
    """A follower pressure [Pa] on the surface faces of the selected nodes."""

    type: Literal["pressure"] = "pressure"
    name: Name | None = None
    nodes: Nodes
    body: Name | None = None
    pressure: Real()


Load = tagged_union("type", {"force": Force, "pressure": Pressure})


class Contact(Table):
    """Penalty contact: stiffness ([Pa/m] area-weighted, else [N/m]), smoothing eps [m], the
    candidate nodes (default the surface)."""

    stiffness: Real(_POS)
    eps: Real(_POS) = 1e-4
    area_weighted: Bool = True
    nodes: Nodes = "surface"
    body: Name | None = None


class Indent(Table):
    """Indent along ``direction`` to ``depth`` [m] in t_load [s], hold t_hold, unload in t_unload
    (default t_load)."""

    type: Literal["indent"] = "indent"
    start: Vector(3)
    direction: Direction
    depth: Real(_NONNEG)
    t_load: Real(_POS) = 1.0
    t_hold: Real(_NONNEG) = 0.0
    t_unload: Real(_NONNEG) | None = None


class LinearMove(Table):
    """Move at constant ``velocity`` [m/s] from ``start`` until t_end [s]."""

    type: Literal["linear"] = "linear"
    start: Vector(3)
    velocity: Vector(3)
    t_end: Real(_POS)


class Constant(Table):
    """A tool held at ``position`` [m]."""

    type: Literal["constant"] = "constant"
    position: Vector(3)


class Keyframes(Table):
    """Piecewise-linear positions [m] at strictly increasing times [s]."""

    type: Literal["keyframes"] = "keyframes"
    times: Times
    positions: Annotated[list[Vector(3)], BeforeValidator(_checked(lambda v, p: keys.sequence(v, p, what="points [x, y, z] (one per time)")))]

    @model_validator(mode="after")
    def _consistent(self) -> "Keyframes":
        t = self.times
        if any(b <= a for a, b in zip(t, t[1:])):
            raise refuse(f"{_PATH}.times must increase strictly, got {list(t)}")
        if len(self.positions) != len(t):
            raise refuse(f"{_PATH}.positions must be a list of {len(t)} points [x, y, z] (one per time), got {len(self.positions)} entries")
        return self


Trajectory = tagged_union("type", {"indent": Indent, "linear": LinearMove, "constant": Constant, "keyframes": Keyframes})


class SphereShape(Table):
    """A sphere of ``radius`` [m]."""

    shape: Literal["sphere"] = "sphere"
    radius: Real(_POS)


class PlaneShape(Table):
    """A plane with outward ``normal`` (default: the trajectory's direction)."""

    shape: Literal["plane"] = "plane"
    normal: Direction | None = None


class CapsuleShape(Table):
    """A capsule of ``radius`` and segment ``length`` [m] along ``axis``."""

    shape: Literal["capsule"] = "capsule"
    radius: Real(_POS)
    length: Real(_NONNEG)
    axis: Direction


class FlatPunchShape(Table):
    """A flat-ended cylinder of ``radius`` and ``height`` [m] (default: the radius) along ``axis``
    (default: the trajectory's direction)."""

    shape: Literal["flat_punch"] = "flat_punch"
    radius: Real(_POS)
    height: Real(_POS) | None = None
    axis: Direction | None = None


class BoxPunchShape(Table):
    """A box of ``half_extents`` [m] with rows ``axes`` (default the coordinate axes)."""

    shape: Literal["box_punch"] = "box_punch"
    half_extents: Vector(3, _POS)
    axes: Annotated[list[Vector(3)], BeforeValidator(_checked(lambda v, p: keys.sequence(v, p, 3, "rows [3]"))), Field(min_length=3, max_length=3)] | None = None


class BodyContact(Table):
    """``[[contact]]``: contact between two bodies' surfaces (``bodies = ["a", "b"]``) or of one
    body with itself (``bodies = ["a"]``, ``self = true``), as an energy term
    (:mod:`tissuejax.collision.contact`).  ``method`` barrier (IPC log barrier, intersection-free,
    every Newton step bounded by continuous collision detection) or penalty (the seed's: the
    interpenetration depth of each node, stiffness in Pa/m).  Barrier: ``dhat`` [m] the
    activation distance (default a tenth of the bodies' mean surface edge), ``stiffness`` κ [Pa]
    its pressure scale (default the smallest Young's modulus of the bodies).  Penalty:
    ``stiffness`` [Pa/m] (default 10 E_min / the mean surface edge: a pressure E_min at a tenth
    of an edge of interpenetration), ``depth`` [m] the deepest interpenetration it measures
    (default twice the mean surface edge).  ``capacity``: candidate pairs per buffer (default
    from the surface sizes; grown with a warning when a run needs more).  ``friction``: the
    Coulomb coefficient — only 0 (frictionless) is implemented."""

    name: Name | None = None
    bodies: Annotated[list[Name], Field(min_length=1, max_length=2)]
    self_: Bool = Field(False, alias="self")
    method: Choice(("barrier", "penalty")) = "barrier"
    dhat: Real(_POS) | None = None
    stiffness: Real(_POS) | None = None
    depth: Real(_POS) | None = None
    friction: Real(_NONNEG) = 0.0
    capacity: Integer(1) | None = None

    @model_validator(mode="after")
    def _consistent(self) -> "BodyContact":
        if self.self_ and len(self.bodies) != 1:
            raise refuse(f"{_PATH}: self = true names one body, got bodies = {list(self.bodies)}")
        if not self.self_ and len(self.bodies) != 2:
            raise refuse(f'{_PATH}: a contact names two bodies (bodies = ["a", "b"]) or one with self = true, got bodies = {list(self.bodies)}')
        if len(self.bodies) == 2 and self.bodies[0] == self.bodies[1]:
            raise refuse(f"{_PATH}: bodies names {self.bodies[0]!r} twice; for contact of a body with itself write bodies = [{self.bodies[0]!r}] and self = true")
        if self.method == "penalty" and self.self_:
            raise refuse(f'{_PATH}: self-contact needs method = "barrier" (the penalty measures how deep a node is inside the other body; a surface node is never inside its own)')
        if self.method == "barrier" and self.depth is not None:
            raise refuse(f"{_PATH}.depth is a penalty setting; the barrier uses dhat")
        if self.method == "penalty" and self.dhat is not None:
            raise refuse(f"{_PATH}.dhat is a barrier setting; the penalty uses depth")
        if self.friction > 0:
            raise refuse(f"{_PATH}.friction = {self.friction}: friction between bodies is not implemented yet (frictionless contact only); set friction = 0 or leave it out")
        return self


class MeshShape(Table):
    """A rigid tool given as a closed triangle surface ``file`` (OBJ, STL, PLY, OFF; path relative
    to the scene file), scaled by ``scale``; ``origin`` [file units] is the point of the file that
    follows the trajectory (the tool's reference point: torques are taken about it)."""

    shape: Literal["mesh"] = "mesh"
    file: Str
    scale: Real(_POS) = 1.0
    origin: Vector(3) = (0.0, 0.0, 0.0)


class MeshToolContact(Table):
    """``tool.contact`` of a mesh tool: contact between its surface and one body's surface as an
    energy term (:mod:`tissuejax.collision.contact`, the settings and defaults of ``[[contact]]``):
    ``method`` barrier (``dhat`` [m], ``stiffness`` κ [Pa]) or penalty (``stiffness`` [Pa/m],
    ``depth`` [m]), ``capacity``; ``body`` the body it touches (required with several bodies)."""

    method: Choice(("barrier", "penalty")) = "barrier"
    dhat: Real(_POS) | None = None
    stiffness: Real(_POS) | None = None
    depth: Real(_POS) | None = None
    capacity: Integer(1) | None = None
    body: Name | None = None

    @model_validator(mode="after")
    def _consistent(self) -> "MeshToolContact":
        if self.method == "barrier" and self.depth is not None:
            raise refuse(f"{_PATH}.depth is a penalty setting; the barrier uses dhat")
        if self.method == "penalty" and self.dhat is not None:
            raise refuse(f"{_PATH}.dhat is a barrier setting; the penalty uses depth")
        return self


SHAPE_TABLES: dict[str, type[Table]] = {"sphere": SphereShape, "plane": PlaneShape, "capsule": CapsuleShape, "flat_punch": FlatPunchShape, "box_punch": BoxPunchShape, "mesh": MeshShape}
"""tool shape → the table of its keys (a tool table combines it with name, contact, trajectory)."""


class _Tool(Table):
    name: Name | None = None
    contact: Contact
    trajectory: Trajectory


class Sphere(_Tool, SphereShape):
    """A spherical tool."""


class Plane(_Tool, PlaneShape):
    """A planar tool."""


class Capsule(_Tool, CapsuleShape):
    """A capsule tool (laparoscopic instrument shaft)."""


class FlatPunch(_Tool, FlatPunchShape):
    """A flat cylindrical punch."""


class BoxPunch(_Tool, BoxPunchShape):
    """A box punch."""


class MeshTool(MeshShape):
    """A rigid tool given as a triangle mesh (issue 24 item 4): its vertices are kinematic nodes
    of the system that follow the trajectory rigidly; it touches one body through a contact
    energy term (``contact``: :class:`MeshToolContact`)."""

    name: Name | None = None
    contact: MeshToolContact = MeshToolContact()
    trajectory: Trajectory


SHAPES: dict[str, type[Table]] = {"sphere": Sphere, "plane": Plane, "capsule": Capsule, "flat_punch": FlatPunch, "box_punch": BoxPunch, "mesh": MeshTool}
Tool = tagged_union("shape", SHAPES)


_NEWTON_DEFAULTS = _newton.FLAT_DEFAULTS


def _nd(key: str, what: str) -> Any:
    return Field(None, description=f"{what} (default {_NEWTON_DEFAULTS[key]!r})")


class _PrecondTable(Table):
    """A CG preconditioner without settings of its own."""


def _precond_table(name: str, cls: type) -> type[Table]:
    return type(
        f"Precond_{name}",
        (_PrecondTable,),
        {"__annotations__": {"type": Literal[name]}, "type": name, "__doc__": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else name, "__module__": __name__},
    )


class LaggedFactorTable(Table):
    """``precond = {type = "lu", ...}``: :class:`tissuejax.solvers.options.LaggedFactor`."""

    type: Literal["lu"] = "lu"
    refresh_iters: Integer(0) = 20
    corotate: Bool = True


PRECOND_TABLES: dict[str, type[Table]] = {name: (LaggedFactorTable if cls is _options.LaggedFactor else _precond_table(name, cls)) for name, cls in _options.PRECONDITIONERS.items()}
PrecondTable = tagged_union("type", PRECOND_TABLES)
PrecondName = field(lambda v, p: keys.choice(tuple(_options.PRECONDITIONERS))(v, p), {"type": "string", "enum": list(_options.PRECONDITIONERS)}, str)
"""A preconditioner name: the registry is read when the value is checked, so a class registered
later (:func:`tissuejax.solvers.options.register_preconditioner`) is accepted by name."""


def _name_or_table(names: tuple[str, ...] | Any, table: Any) -> Any:
    """A value that is a name (one of ``names``, or the field type ``names``) or a table (``table``)."""
    name_type = Choice(names) if isinstance(names, tuple) else names

    def tag(v: Any) -> str | None:
        if isinstance(v, str):
            return _TAG + "name"
        return _TAG + "table" if isinstance(v, (dict, BaseModel)) else None

    return Annotated[
        Union[Annotated[name_type, Tag(_TAG + "name")], Annotated[table, Tag(_TAG + "table")]],
        Discriminator(tag, custom_error_type="tissuejax_name_or_table", custom_error_message="name or table"),
    ]


class CGTable(Table):
    """``linear = {type = "cg", ...}``: :class:`tissuejax.solvers.options.CG`."""

    type: Literal["cg"] = "cg"
    precond: _name_or_table(PrecondName, PrecondTable) = "block_jacobi"
    rtol: Real("(0, 1)") = 1e-6
    maxiter: Integer(1) = 1000
    forcing: Bool = False
    matrix_free: Bool = False


class SORTable(Table):
    """``linear = {type = "sor", ...}``: :class:`tissuejax.solvers.options.SOR`."""

    type: Literal["sor"] = "sor"
    omega: Real("(0, 2)") = 1.5
    rtol: Real("(0, 1)") = 1e-6
    max_sweeps: Integer(1) = 1000
    forcing: Bool = False


class DirectTable(Table):
    """``linear = {type = "direct"}``: :class:`tissuejax.solvers.options.Direct`."""

    type: Literal["direct"] = "direct"


LINEAR_TABLES: dict[str, type[Table]] = {"cg": CGTable, "sor": SORTable, "direct": DirectTable}
"""linear solver name → its table; each key of a table is a field of the solver class."""
LinearTable = tagged_union("type", LINEAR_TABLES)

#: the flat [solver] keys that a ``linear = {...}`` table holds instead
_LINEAR_FLAT_KEYS = ("precond", "operator", "lin_rtol", "lin_maxiter", "forcing", "sor_omega", "lu_refresh_iters", "lu_corotate")


def linear_solver(t: Any) -> _options.LinearSolver:
    """The :class:`~tissuejax.solvers.options.LinearSolver` of a ``linear = {...}`` table."""
    if isinstance(t, CGTable):
        p = t.precond
        if isinstance(p, str):
            pc = _options.PRECONDITIONERS[p]()
        elif isinstance(p, LaggedFactorTable):
            pc = _options.LaggedFactor(refresh_iters=p.refresh_iters, corotate=p.corotate)
        else:
            pc = _options.PRECONDITIONERS[p.type]()
        return _options.CG(precond=pc, rtol=t.rtol, maxiter=t.maxiter, forcing=t.forcing, matrix_free=t.matrix_free)
    if isinstance(t, SORTable):
        return _options.SOR(omega=t.omega, rtol=t.rtol, max_sweeps=t.max_sweeps, forcing=t.forcing)
    return _options.Direct()


class _Newton(Table):
    """Newton–Raphson settings (:class:`tissuejax.solvers.newton.Newton`); unset keys keep the
    solver's defaults.  ``linear`` is a name with the flat keys beside it (precond, lin_rtol,
    ...), or a table that holds them: ``linear = {type = "cg", rtol = 1e-6, precond = {type =
    "lu", corotate = true}}``."""

    method: Choice(("newton", "modified")) | None = _nd("method", "full or modified Newton")
    refresh: Integer(1) | None = _nd("refresh", "modified Newton: tangent every N iterations")
    linear: _name_or_table(tuple(LINEAR_TABLES), LinearTable) | None = _nd("linear", "inner linear solver: a name or a table {type = ...}")
    precond: PrecondName | None = _nd("precond", "CG preconditioner")
    operator: Choice(("assembled", "matrix_free")) | None = _nd("operator", "tangent operator")
    rtol: Real(_NONNEG) | None = _nd("rtol", "relative residual tolerance")
    atol: Real(_NONNEG) | None = _nd("atol", "absolute residual tolerance [N]")
    max_iter: Integer(1) | None = _nd("max_iter", "Newton iterations per solve")
    lin_rtol: Real("(0, 1)") | None = _nd("lin_rtol", "CG relative tolerance")
    lin_maxiter: Integer(1) | None = _nd("lin_maxiter", "CG iterations per solve")
    forcing: Bool | None = _nd("forcing", "Eisenstat–Walker inner tolerance")
    omega: Real("(0, 1]") | None = _nd("omega", "first trial step")
    omega_min: Real("(0, 1]") | None = _nd("omega_min", "smallest line-search step")
    line_search: Bool | None = _nd("line_search", "halving line search")
    project: Projection | None = _nd("project", "PSD projection of the element tangents")
    sor_omega: Real("(0, 2)") | None = _nd("sor_omega", "SOR relaxation")
    lu_refresh_iters: Integer(0) | None = _nd("lu_refresh_iters", "precond lu: refactor after a CG solve longer than this")
    lu_corotate: Bool | None = _nd("lu_corotate", "precond lu: corotate the lagged factor")

    def newton_options(self, defaults: Mapping[str, Any] = {}) -> _newton.Newton:
        """The :class:`~tissuejax.solvers.newton.Newton` these keys give (``defaults``: flat
        keywords for the keys left unset)."""
        kw = dict(defaults)
        kw.update({k: getattr(self, k) for k in keys_of(_Newton) if getattr(self, k) is not None})
        if isinstance(self.linear, Table):
            kw.pop("linear")
            opts = _newton.NewtonOptions(**{k: v for k, v in kw.items() if k not in _LINEAR_FLAT_KEYS})
            return dataclasses.replace(opts, linear=linear_solver(self.linear))
        return _newton.NewtonOptions(**kw)

    @model_validator(mode="after")
    def _newton_consistent(self):
        if isinstance(self.linear, Table):
            flat = [k for k in _LINEAR_FLAT_KEYS if getattr(self, k) is not None]
            if flat:
                raise refuse(f'{_PATH}.{flat[0]}: with a linear = {{type = ...}} table, give the inner solver\'s settings inside it (e.g. linear = {{type = "cg", precond = "lu", rtol = 1e-6}})')
        try:
            self.newton_options()
        except ValueError as err:
            raise refuse(f"{_PATH}: {err}") from None
        return self


QUASISTATIC_KEYS = ("n_steps", "times", "duration")


class Static(_Newton):
    """Static equilibrium by Newton with ``load_steps`` increments (``halvings`` on failure).
    In a quasistatic scene also: ``n_steps`` equal steps over ``duration`` [s] (default: the tools'
    trajectory end), or the listed ``times`` [s]."""

    type: Literal["static"] = "static"
    load_steps: Integer(1) = 1
    halvings: Integer(0) | None = Field(None, description="step halvings on failure (default 6; quasistatic 4)")
    n_steps: Integer(1) | None = Field(None, description="quasistatic only (default 20)")
    times: Times | None = Field(None, description="quasistatic only")
    duration: Real(_POS) | None = Field(None, description="quasistatic only [s]")

    @model_validator(mode="after")
    def _times_alone(self) -> "Static":
        if self.times is not None and (self.n_steps is not None or self.duration is not None):
            raise refuse("solver.times lists the quasistatic times; do not combine it with n_steps or duration")
        if self.times is not None and any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise refuse(f"solver.times must increase strictly, got {list(self.times)}")
        return self


class _Dynamic(Table):
    duration: Real(_POS) = 1.0
    alpha: Real(_NONNEG) = 0.0
    beta: Real(_NONNEG) = 0.0


class Implicit(_Dynamic, _Newton):
    """Implicit Euler (Newton per step) with Rayleigh damping alpha [1/s], beta [s]."""

    type: Literal["implicit"] = "implicit"
    dt: Real(_POS) = 1.0 / 60.0
    baraff_witkin: Bool = False
    halvings: Integer(0) = 4


class Explicit(_Dynamic):
    """Explicit (symplectic or forward) Euler; dt [s] or "auto" (safety × the stability bound)."""

    type: Literal["explicit"] = "explicit"
    dt: ExplicitDt = "auto"
    safety: Real("(0, 1]") = 0.9
    scheme: Choice(("symplectic", "forward")) = "symplectic"


class ODE(_Dynamic):
    """An adaptive diffrax ODE solve (tsit5, dopri5, kvaerno5) with output every dt [s]."""

    type: Literal["ode"] = "ode"
    dt: Real(_POS) = 1.0 / 60.0
    method: Choice(("tsit5", "dopri5", "kvaerno5")) = "tsit5"
    rtol: Real(_POS) = 1e-6
    atol: Real(_POS) = 1e-9
    max_steps: Integer(1) = 100_000


SOLVERS: dict[str, type[Table]] = {"static": Static, "implicit": Implicit, "explicit": Explicit, "ode": ODE}
KIND_SOLVERS = {"static": ("static",), "quasistatic": ("static",), "dynamic": ("implicit", "explicit", "ode")}
Solver = tagged_union("type", SOLVERS)


class _Probe(Table):
    name: Name
    component: Choice(("xyz", "x", "y", "z", "norm")) = "xyz"


class MeanDisplacement(_Probe):
    """Mean displacement [m] of the selected nodes."""

    type: Literal["mean_displacement"] = "mean_displacement"
    nodes: Nodes
    body: Name | None = None


class MaxDisplacement(_Probe):
    """Largest displacement [m] over the selected nodes."""

    type: Literal["max_displacement"] = "max_displacement"
    nodes: Nodes
    body: Name | None = None


class PointDisplacement(_Probe):
    """Displacement [m] at a material point (interpolated in its element)."""

    type: Literal["point_displacement"] = "point_displacement"
    point: Vector(3)
    body: Name | None = None


class Reaction(_Probe):
    """Reaction force [N] on the selected (constrained) nodes."""

    type: Literal["reaction"] = "reaction"
    nodes: Nodes
    body: Name | None = None


class EnergyProbe(Table):
    """Energy [J] of one term (default: the total)."""

    name: Name
    type: Literal["energy"] = "energy"
    term: Name | None = None


PROBES: dict[str, type[Table]] = {
    "mean_displacement": MeanDisplacement,
    "max_displacement": MaxDisplacement,
    "point_displacement": PointDisplacement,
    "reaction": Reaction,
    "energy": EnergyProbe,
}
Probe = tagged_union("type", PROBES)


class Output(Table):
    """What a run writes: every N-th frame, ParaView frames, HDF5 results, a plot, positions, probes."""

    every: Integer(1) = 1
    xdmf: Bool = True
    hdf5: Bool = True
    plot: Bool = True
    positions: Bool = True
    probes: Tables(Probe) = []


class SceneFile(Table):
    """A whole scene file (FEM and mass-spring bodies; LEM bodies have their own tables,
    :mod:`tissuejax.lem.scene`)."""

    scene: SceneTable = SceneTable()
    body: Annotated[Tables(Body), Field(min_length=1)]
    constraint: Tables(Constraint) = []
    gravity: Gravity | None = None
    load: Tables(Load) = []
    tool: Tables(Tool) = []
    contact: Tables(BodyContact) = []
    solver: Solver = Field(None, description="the solver (default: from scene.kind)")
    output: Output = Output()

    @model_validator(mode="before")
    @classmethod
    def _solver_fits_kind(cls, data: Any) -> Any:
        """The solver type defaults from the scene kind and must fit it."""
        if not isinstance(data, dict):
            return data
        info = data.get("scene", {})
        kind = info.get("kind", "static") if isinstance(info, dict) else getattr(info, "kind", "static")
        if kind not in KIND_SOLVERS:
            return data
        s = data.get("solver")
        if s is None or isinstance(s, dict):
            s = dict(s or {})
            s.setdefault("type", KIND_SOLVERS[kind][0])
            data = dict(data) | {"solver": s}
            stype = s["type"]
        else:
            stype = getattr(s, "type", None)
        if isinstance(stype, str) and stype in SOLVERS and stype not in KIND_SOLVERS[kind]:
            raise refuse(f"solver.type = {stype!r} does not fit scene.kind = {kind!r}; use {' or '.join(repr(t) for t in KIND_SOLVERS[kind])}")
        return data

    @model_validator(mode="after")
    def _quasistatic_keys(self) -> "SceneFile":
        if isinstance(self.solver, Static) and self.scene.kind != "quasistatic":
            extra = [k for k in QUASISTATIC_KEYS if k in self.solver.model_fields_set]
            if extra:
                valid = [k for k in keys_of(Static) if k not in QUASISTATIC_KEYS]
                raise refuse(keys.unknown_key_message(extra[0], "solver", valid))
        if len({b.dtype for b in self.body}) > 1:
            raise refuse(f"all bodies must use the same dtype (one system), got {sorted({b.dtype for b in self.body})}")
        return self


# ========================================================================================
# Validation with tissuejax's messages
def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif isinstance(part, str) and part.startswith(_TAG):
            continue
        elif part == "[key]":
            continue
        else:
            out += f".{part}" if out else str(part)
    return out


def _fill(message: str, path: str) -> str:
    if not path:
        return message.replace(_PATH + ".", "").replace(_PATH, "the scene")
    return message.replace(_PATH, path)


def _join(base: str, sub: str) -> str:
    if not base or not sub:
        return base or sub
    return base + (sub if sub.startswith("[") else "." + sub)


def _message(err: Mapping[str, Any], base: str = "") -> str:
    """One error in tissuejax's words; ``base`` is the key path of the validated table."""
    path, typ, ctx, value = _join(base, _path(err["loc"])), err["type"], err.get("ctx") or {}, err.get("input")
    if typ == "tissuejax":
        return _fill(ctx["message"], path)
    if typ == "tissuejax_unknown":
        return keys.unknown_key_message(ctx["key"], path, ctx["valid"])
    if typ == "tissuejax_union":
        ctx = _UNIONS[int(err["msg"].split()[-1])]
        key = ctx["key"]
        if isinstance(value, BaseModel):
            return f"{path} is a {type(value).__name__}, which does not belong here"
        if not isinstance(value, dict):
            return f"{path} must be a table, got {keys.show(value)}"
        if ctx.get("what") == "generator_or_file" and key in value and "file" in value:
            return f"{path}: give either generator = ... or file = ..., not both"
        if ctx.get("what") == "generator_or_file" and key not in value:
            return f'{path} needs generator = one of {", ".join(repr(g) for g in ctx["choices"])}, or file = "path"'
        if key not in value:
            return f"{path}.{key} is required: one of {', '.join(repr(c) for c in ctx['choices'])}"
        return keys.choice_message(f"{path}.{key}", value[key], ctx["choices"])
    if typ == "tissuejax_name_or_table":
        return f"{path} must be a name or a table {{type = ...}}, got {keys.show(value)}"
    if typ == "tissuejax_selector":
        return f"{path} must be a node-set name (string) or a box {{min = [...], max = [...]}}, got {keys.show(value)}"
    if typ == "missing":
        hint = ': a node-set name, "all", "surface" or a box {min = [x, y, z], max = [x, y, z]}' if path.endswith("nodes") else ""
        gen = next((p[1:] for p in reversed(err["loc"]) if isinstance(p, str) and p.startswith(_TAG)), None)
        if gen in GENERATORS and path.split(".")[-1] in keys_of(GENERATORS[gen]):
            hint = f" for generator {gen!r}"
        return f"{path} is required{hint}"
    if typ == "too_short" and path.split(".")[-1] == "body" or (typ == "too_short" and not path):
        return "the scene needs at least one [[body]]"
    if typ == "too_short" and path.endswith("layers"):
        return f"{path} must list at least one layer {{name, thickness, cells}}"
    if typ == "too_short":
        n = ctx.get("min_length", 1)
        return f"{path} must have at least {n} entr{'y' if n == 1 else 'ies'}, got {len(value) if hasattr(value, '__len__') else keys.show(value)}"
    if typ == "too_long":
        n = ctx.get("max_length", 0)
        return f"{path} must have at most {n} entr{'y' if n == 1 else 'ies'}, got {len(value) if hasattr(value, '__len__') else keys.show(value)}"
    if typ == "dict_type":
        return f"{path} must be a table, got {keys.show(value)}"
    if typ == "list_type":
        return f"{path} must be a list, got {keys.show(value)}"
    return f"{path or 'the scene'}: {err['msg']}"


def errors_of(err: ValidationError, base: str = "") -> list[str]:
    """tissuejax's messages for a pydantic ValidationError, in order, without repeats (``base``:
    the key path of the validated table)."""
    out: list[str] = []
    for e in err.errors(include_url=False):
        m = _message(e, base)
        if m not in out:
            out.append(m)
    return out


def _raise(err: ValidationError, base: str = "") -> None:
    msgs = errors_of(err, base)
    more = len(msgs) - 1
    text = msgs[0] if not more else msgs[0] + f"\n({more} more problem{'s' if more > 1 else ''}:)\n" + "\n".join(f"  {m}" for m in msgs[1:])
    raise SceneError(text) from None


def validate(raw: Any, model: type[Table] | None = None) -> Any:
    """Validate a TOML dict (or an instance) into ``model`` (default :class:`SceneFile`); raise
    one :class:`SceneError` listing every problem (the first on the first line)."""
    model = SceneFile if model is None else model
    if isinstance(raw, model):
        return raw
    try:
        return model.model_validate(raw)
    except ValidationError as err:
        _raise(err)
    raise AssertionError  # pragma: no cover


def validate_table(model: Any, raw: Any, path: str) -> Any:
    """Validate one table (``model`` a table class or a union such as :data:`Trajectory`) found
    at key path ``path``; messages as :func:`validate`."""
    try:
        return _adapter(model).validate_python(raw)
    except ValidationError as err:
        _raise(err, path)


_ADAPTERS: dict[int, Any] = {}


def _adapter(model: Any) -> Any:
    key = id(model)
    if key not in _ADAPTERS:
        _ADAPTERS[key] = TypeAdapter(model)
    return _ADAPTERS[key]


SCHEMAS: dict[str, str] = {
    "scene": "tissuejax.scene.schema:scene_file_types",
    "haptic": "tissuejax.haptics.schema:HapticFile",
    "sweep": "tissuejax.batch.sweep:SweepFile",
    "geometry": "tissuejax.identify.recording:GeometryFile",
}
"""file kind → ``module:name`` of its top-level table (or of a function returning the type);
imported on use, so this module imports none of them."""


def scene_file_types() -> Any:
    """The type of a scene file: the FEM/springs :class:`SceneFile`, or the top-level table of a
    registered body kind (e.g. the long-element scenes)."""
    from .kinds import body_kinds

    others = tuple(k.schema for k in body_kinds() if k.schema is not None)
    return Union[(SceneFile,) + others] if others else SceneFile


def json_schema(kind: str = "scene") -> dict:
    """The JSON Schema (draft 2020-12) of a tissuejax file: ``kind`` one of :data:`SCHEMAS`."""
    import importlib

    if kind not in SCHEMAS:
        close = keys.closest(kind, list(SCHEMAS))
        raise SceneError(f"unknown file kind {kind!r}{f' (did you mean {close!r}?)' if close else ''}; kinds: {', '.join(SCHEMAS)}")
    module, name = SCHEMAS[kind].split(":")
    target = getattr(importlib.import_module(module), name)
    if callable(target) and not isinstance(target, type):
        target = target()
    out = TypeAdapter(target).json_schema()
    out["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    out["title"] = f"tissuejax {kind} file"
    return out


# ========================================================================================
# TOML text
def _pruned(v: Any) -> Any:
    """``v`` without empty tables and lists below the top level."""
    if isinstance(v, dict):
        return {k: _pruned(x) for k, x in v.items() if not (isinstance(x, (dict, list)) and not x)}
    if isinstance(v, list):
        return [_pruned(x) for x in v]
    return v


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def to_toml(doc: Mapping[str, Any]) -> str:
    """A TOML document: top-level tables as ``[name]``, lists of tables as ``[[name]]``, nested
    tables inline; empty tables and lists below the top level are left out."""
    doc = _pruned(doc)
    lines: list[str] = []
    for key, v in doc.items():
        if isinstance(v, dict):
            lines += [f"[{key}]"] + [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()] + [""]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines += [f"[[{key}]]"] + [f"{_toml_key(k)} = {_toml_value(x)}" for k, x in item.items()] + [""]
        elif isinstance(v, list) and not v:
            continue
        else:
            lines.insert(0, f"{_toml_key(key)} = {_toml_value(v)}")
    return "\n".join(lines)
