r"""Analytic rigid tools, a smooth frictionless penalty contact energy, trajectories and the
reaction force a tool feels (SPEC §6.3 specialised to a rigid analytic tool; §7.3 local models).

Tools
-----
Each tool is a small frozen dataclass registered as a PyTree: its pose and size are array
leaves (differentiable, vmappable), the kind of tool is the class.  ``signed_distance(x)``
returns the exact signed distance g [m] of points ``x`` (..., 3) to the tool surface,
**g > 0 outside the tool, g < 0 inside** (penetration depth −g):

* :class:`Plane` ``(point, normal)``: g = n·(x − q); the half-space behind the plane
  (n·(x − q) < 0) is solid.
* :class:`Sphere` ``(center, radius)``: g = ‖x − c‖ − r.
* :class:`Capsule` ``(a, b, radius)``: g = ‖x − a − t*(b − a)‖ − r,
  t* = clip((x − a)·(b − a)/‖b − a‖², 0, 1) (swept sphere of a segment; a = b is a sphere).
* :class:`FlatPunch` ``(center, axis, radius, height)``: solid finite cylinder whose flat face
  is centred at ``center`` with outward normal ``axis`` (the pressing direction); the solid
  occupies −height ≤ (x − center)·axis ≤ 0.  Sharp edge.  Exact cylinder SDF with
  d = (ρ − R, |ζ| − H/2) in cylinder coordinates about the mid-point:
  g = min(max(d₁, d₂), 0) + ‖max(d, 0)‖.
* :class:`BoxPunch` ``(center, axes, half_extents, axis=None)``: oriented box, axes (3,3)
  orthonormal rows; exact box SDF with q = |A(x − c)| − h: g = ‖max(q, 0)‖ + min(max_k q_k, 0);
  ``axis`` the optional pressing direction (a box axis).

``contact_gap(x)`` is the gap g_c the penalty contact below uses: the exact SDF, except for the
sharp-edged punches (:class:`FlatPunch`, :class:`BoxPunch` with an ``axis``), which measure a
point whose projection onto the face plane lies on the face (rim included) by its depth along
the axis, so the nodes under the rim, which carry a flat punch's singular edge pressure, are
not lost to the side wall (see their docstrings).

Norms are "safe" (value and all derivatives 0 at the zero vector), so the gradient and
Hessian of g are finite everywhere, including on medial axes (sphere centre, capsule and
punch axes); there the (non-unique) gradient is returned as 0 or a one-sided choice.

``position`` is the reference point that trajectories move (sphere/punch/box centre, plane
point, capsule segment mid-point); ``translate(δ)`` and ``with_position(p)`` move the tool
rigidly.

Penalty contact
---------------
Contact energy over candidate nodes i ∈ C (e.g. the body's surface nodes) with weights w_i:

    E(x) = Σ_{i∈C} w_i ψ(g_i),     g_i = g_c(x_i)  (the contact gap, ``contact_gap``) [J]

with stiffness k and smoothing width ε > 0, the contact pressure p(g) = −ψ'(g) is

    p(g) = 0                    g ≥ 0
    p(g) = k g² / (2ε)          −ε < g < 0       (smooth onset)
    p(g) = k (−g − ε/2)         g ≤ −ε           (linear penalty, offset by ε/2)

(SPEC §6.3's linear penalty k δ with δ = −g, smoothed over the first ε of penetration; the
ε/2 offset vanishes as ε → 0.  Frictionless and undamped.)

and integrating ψ(g) = ∫_g^0 p(s) ds (ψ = 0 for g ≥ 0):

    ψ(g) = −k g³ / (6ε)                        −ε < g < 0
    ψ(g) = k (g²/2 + εg/2 + ε²/6)              g ≤ −ε   ( = k/2 (g + ε/2)² + k ε²/24 )
    ψ''(g) = −k g/ε  (−ε < g < 0),   k  (g ≤ −ε),   0  (g ≥ 0)

ψ, ψ' and ψ'' are continuous at g = 0 and g = −ε (ψ ∈ C², ψ''' jumps), so Newton solvers see
a continuous tangent stiffness.  Units: with unit weights (default) p is a force, k [N/m],
ψ [J]; with ``weights = surface_node_areas(mesh)`` [m²] p is a pressure, k [Pa/m], ψ [J/m²],
E [J] either way.

Sign conventions
----------------
* ``contact_forces`` f_i = −∂E/∂x_i = w_i p(g_i) ∇g_c(x_i) [N]: the force the tool exerts ON
  tissue node i; it pushes the node out of the tool along the gap gradient (frictionless:
  f_i ∥ ∇g_c; the SDF gradient, or the punch axis for a node under a punch face).
* ``reaction_force`` R = Σ_i ∂E/∂x_i = −Σ_i f_i = −∂E/∂δ [N] (δ a rigid translation of the
  tool): the force exerted BY the tissue ON the tool (Newton's third law).  A tool pushed
  along −z into tissue below it feels R_z > 0; the indentation force along a unit direction d
  is −R·d.

Everything is pure JAX and works under ``jit`` / ``grad`` / ``vmap`` in float32 and float64:
tool parameters are cast to the dtype of the node positions ``x``.  Construction checks
(shapes, non-positive sizes, zero normals, NaN, non-monotonic keyframe times) run eagerly
on concrete values and raise :class:`ToolError` naming the fix; on traced values (inside
``jit``/``vmap``) only shapes are checked.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .errors import ToolError
from .mesh import Mesh, SurfaceMesh
from .math import eigh3

__all__ = [
    "ToolError",
    "Tool",
    "Plane",
    "Sphere",
    "Capsule",
    "FlatPunch",
    "BoxPunch",
    "Trajectory",
    "tool_at",
    "contact_params",
    "penalty_potential",
    "penalty_pressure",
    "penalty_stiffness",
    "contact_energy",
    "contact_forces",
    "reaction_force",
    "contact_hessian_blocks",
    "contact_conn",
    "surface_node_areas",
]


# ----------------------------------------------------------------------------------------
# helpers
def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _concrete(x) -> np.ndarray | None:
    """NumPy value of ``x`` when it is concrete (not a tracer), else None."""
    if _is_traced(x):
        return None
    try:
        return np.asarray(x)
    except Exception:  # pragma: no cover - exotic leaf types
        return None


def _float_array(x, what: str) -> jax.Array:
    """``x`` as a JAX floating array (keeps float32/float64; ints become the default float)."""
    if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.complexfloating):
        raise ToolError(f"{what} is complex; give real coordinates in metres")
    arr = x if _is_traced(x) else jnp.asarray(x)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if not _is_traced(arr) and getattr(arr, "weak_type", False):
        arr = jnp.asarray(arr, dtype=arr.dtype)  # Python scalars: strong dtype (stable jit caches)
    return arr


def _check_finite(x, what: str) -> None:
    v = _concrete(x)
    if v is not None and not np.all(np.isfinite(v)):
        raise ToolError(f"{what} has non-finite entries {v.tolist()}; give finite values (check for NaN upstream)")


def _vec3(x, what: str) -> jax.Array:
    arr = _float_array(x, what)
    if arr.shape != (3,):
        raise ToolError(f"{what} has shape {arr.shape}; expected (3,) coordinates in metres")
    _check_finite(arr, what)
    return arr


def _positive_scalar(x, what: str, *, allow_zero: bool = False) -> jax.Array:
    arr = _float_array(x, what)
    if arr.shape != ():
        raise ToolError(f"{what} has shape {arr.shape}; expected a scalar (one length in metres)")
    _check_finite(arr, what)
    v = _concrete(arr)
    if v is not None and (v < 0 if allow_zero else v <= 0):
        need = "≥ 0" if allow_zero else "> 0"
        raise ToolError(f"{what} must be {need}, got {float(v)}; give a finite value {need} (SI units)")
    return arr


def _host(*arrays):
    """(numpy, host copies) when every array is concrete, else (jax.numpy, arrays): eager
    constructors then do their arithmetic in NumPy (no XLA compilation per small op)."""
    if any(_is_traced(a) for a in arrays):
        return jnp, arrays
    return np, tuple(np.asarray(a) for a in arrays)


def _dot3(a: jax.Array, b: jax.Array) -> jax.Array:
    """a·b over the last axis (length 3)."""
    return jnp.sum(a * b, axis=-1)


def _safe_norm(v: jax.Array) -> jax.Array:
    """‖v‖ over the last axis (length 3) whose value and derivatives are 0 (not NaN) at v = 0."""
    s = _dot3(v, v)
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _safe_hypot(a: jax.Array, b: jax.Array) -> jax.Array:
    """√(a² + b²) with value and derivatives 0 (not NaN) at a = b = 0."""
    s = a * a + b * b
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _unit(v: jax.Array) -> jax.Array:
    n = _safe_norm(v)
    return v / jnp.where(n > 0, n, 1.0)[..., None]


def _unit_vec3(x, what: str, cls: str) -> jax.Array:
    arr = _vec3(x, f"{cls}: {what}")
    v = _concrete(arr)
    if v is None:
        return _unit(arr)
    nrm = np.linalg.norm(v)
    if not nrm > 0:
        raise ToolError(f"{cls}: {what} is the zero vector; give a non-zero direction (it is normalised)")
    return jnp.asarray(v / nrm, dtype=arr.dtype)


def _points(points, what: str = "points") -> jax.Array:
    x = _float_array(points, what)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ToolError(f"{what} have shape {x.shape}; expected (..., 3) coordinates in metres")
    return x


def _register(cls):
    """Register a frozen dataclass as a PyTree whose fields are all children.  Unflattening
    bypasses ``__init__`` (no validation of the placeholder leaves JAX passes around)."""
    names = tuple(f.name for f in dataclasses.fields(cls))

    def flatten_with_keys(obj):
        return tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in names), None

    def flatten(obj):
        return tuple(getattr(obj, n) for n in names), None

    def unflatten(_, children):
        new = object.__new__(cls)
        for n, c in zip(names, children):
            object.__setattr__(new, n, c)
        return new

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls


# ----------------------------------------------------------------------------------------
# tools
@jax.jit
def _sdf_jit(tool, x):
    return tool._sdf(x)


@jax.jit
def _normals_jit(tool, x):
    return jax.vmap(jax.grad(tool._sdf))(x)


@jax.jit
def _gap_jit(tool, x):
    return tool._gap(x)


@jax.jit
def _gap_normals_jit(tool, x):
    return jax.vmap(jax.grad(tool._gap))(x)


class Tool:
    """Base class of the analytic rigid tools (see the module docstring)."""

    _positional: tuple[str, ...] = ()

    def _sdf(self, x: jax.Array) -> jax.Array:  # pragma: no cover - abstract
        raise NotImplementedError

    def _gap(self, x: jax.Array) -> jax.Array:
        """The contact gap the penalty energy uses: the exact SDF unless a tool overrides it
        (the punches measure nodes under their face along the axis, see their docstrings)."""
        return self._sdf(x)

    def signed_distance(self, points: ArrayLike) -> jax.Array:
        """Signed distance g (...,) [m] of ``points`` (..., 3) [m]: > 0 outside the tool,
        < 0 inside (exact SDF; computed in the dtype of ``points``)."""
        return _sdf_jit(self, _points(points))

    def contact_gap(self, points: ArrayLike) -> jax.Array:
        """Contact gap g_c (...,) [m] of ``points`` (..., 3) [m], the g of the penalty energy
        (:func:`contact_energy`): the exact signed distance for the plane, sphere and capsule;
        for :class:`FlatPunch` and an ``axis``-ed :class:`BoxPunch` the gap along the pressing
        axis for points whose projection onto the face plane lies on the face (its rim
        included), the exact SDF elsewhere."""
        return _gap_jit(self, _points(points))

    @property
    def position(self) -> jax.Array:  # pragma: no cover - abstract
        """Reference point (3,) [m] moved by trajectories."""
        raise NotImplementedError

    def _replace(self, **changes):
        new = object.__new__(type(self))
        for f in dataclasses.fields(self):
            object.__setattr__(new, f.name, changes.get(f.name, getattr(self, f.name)))
        return new

    def translate(self, delta: ArrayLike):
        """The tool moved rigidly by ``delta`` (3,) [m] (leaf dtypes are kept)."""
        d = _vec3(delta, f"{type(self).__name__}.translate: delta")
        return self._replace(**{n: getattr(self, n) + d.astype(getattr(self, n).dtype) for n in self._positional})

    def with_position(self, p: ArrayLike):
        """The tool translated so that :attr:`position` equals ``p`` (3,) [m]."""
        p = _vec3(p, f"{type(self).__name__}.with_position: p")
        return self.translate(p - self.position.astype(p.dtype))

    def normals(self, points: ArrayLike) -> jax.Array:
        """SDF gradient ∇g (N,3) at ``points`` (N,3): the outward unit normal of the closest
        tool surface point (finite on medial axes, where it is not unique: 0 or a one-sided
        choice)."""
        x = _points(points)
        return _normals_jit(self, x.reshape(-1, 3)).reshape(x.shape)

    def contact_normals(self, points: ArrayLike) -> jax.Array:
        """Gradient ∇g_c (N,3) of :meth:`contact_gap` at ``points`` (N,3): the direction the
        penalty pushes a node (:meth:`normals` except under a punch face, where it is the axis)."""
        x = _points(points)
        return _gap_normals_jit(self, x.reshape(-1, 3)).reshape(x.shape)

    def astype(self, dtype):
        """The same tool with every leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree.map(lambda a: jnp.asarray(a).astype(dtype), self)


@_register
@dataclasses.dataclass(frozen=True, eq=False)
class Plane(Tool):
    """Half-space tool: g(x) = n·(x − q) [m]; solid behind the plane (g < 0).

    point q (3,) [m] on the plane; normal n (3,) outward (normalised at construction)."""

    point: jax.Array
    normal: jax.Array
    _positional = ("point",)

    def __post_init__(self):
        object.__setattr__(self, "point", _vec3(self.point, "Plane: point"))
        object.__setattr__(self, "normal", _unit_vec3(self.normal, "normal", "Plane"))

    @property
    def position(self) -> jax.Array:
        return self.point

    def _sdf(self, x: jax.Array) -> jax.Array:
        n = _unit(self.normal.astype(x.dtype))
        return _dot3(x - self.point.astype(x.dtype), n)


@_register
@dataclasses.dataclass(frozen=True, eq=False)
class Sphere(Tool):
    """Rigid ball: g(x) = ‖x − c‖ − r [m]; center c (3,) [m], radius r > 0 [m]."""

    center: jax.Array
    radius: jax.Array
    _positional = ("center",)

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "Sphere: center"))
        object.__setattr__(self, "radius", _positive_scalar(self.radius, "Sphere: radius"))

    @property
    def position(self) -> jax.Array:
        return self.center

    def _sdf(self, x: jax.Array) -> jax.Array:
        return _safe_norm(x - self.center.astype(x.dtype)) - self.radius.astype(x.dtype)


@_register
@dataclasses.dataclass(frozen=True, eq=False)
class Capsule(Tool):
    """Swept sphere of the segment a–b (a cylinder of radius r with hemispherical ends):
    g(x) = ‖x − a − t*(b − a)‖ − r, t* = clip((x − a)·(b − a)/‖b − a‖², 0, 1) [m].

    a, b (3,) [m] segment ends (a = b gives a sphere); radius r > 0 [m].  ``position`` is the
    mid-point (a + b)/2."""

    a: jax.Array
    b: jax.Array
    radius: jax.Array
    _positional = ("a", "b")

    def __post_init__(self):
        object.__setattr__(self, "a", _vec3(self.a, "Capsule: a"))
        object.__setattr__(self, "b", _vec3(self.b, "Capsule: b"))
        object.__setattr__(self, "radius", _positive_scalar(self.radius, "Capsule: radius"))

    @property
    def position(self) -> jax.Array:
        return 0.5 * (self.a + self.b)

    def _sdf(self, x: jax.Array) -> jax.Array:
        a, b = self.a.astype(x.dtype), self.b.astype(x.dtype)
        ba = b - a
        pa = x - a
        den = _dot3(ba, ba)
        t = jnp.clip(_dot3(pa, ba) / jnp.where(den > 0, den, 1.0), 0.0, 1.0)
        return _safe_norm(pa - t[..., None] * ba) - self.radius.astype(x.dtype)


@_register
@dataclasses.dataclass(frozen=True, eq=False)
class FlatPunch(Tool):
    r"""Flat cylindrical punch (a solid finite cylinder with a sharp edge).

    center c (3,) [m]: centre of the pressing face; axis a (3,): outward normal of that face,
    the pressing direction (normalised); radius R > 0 [m]; height H > 0 [m].  The solid is
    {x : −H ≤ (x − c)·a ≤ 0, ‖radial part‖ ≤ R}.  With m = c − (H/2) a, ζ = (x − m)·a,
    ρ = ‖(x − m) − ζ a‖ and d = (ρ − R, |ζ| − H/2) [m]:

    * ``signed_distance``, the exact SDF:  g = min(max(d₁, d₂), 0) + ‖max(d, 0)‖.
    * ``contact_gap``, the g of the penalty energy (and of its forces and Hessian blocks):

          g_c = d₂ = |ζ| − H/2      where ρ ≤ R (1 + √ε_mach)   (the face disc, rim included)
          g_c = g                   elsewhere

      A node whose projection onto the face plane falls on the face disc is measured by its
      depth below the face along the axis (behind the mid-plane, ζ < 0, by its distance to the
      back face, as the exact SDF there), so it is pushed along a, never sideways.
      Why: near the rim the exact SDF measures the way out through the side wall, R − ρ, not
      the depth −d₂ below the face, and a node exactly on the rim (ρ = R) has g = 0 at any
      depth.  A flat punch carries its largest, singular pressure at that rim, so those nodes
      matter: on a bonded layer (h = a, ν = 0.45, linear contact kinematics, graded quarter
      cylinder, 4 / 8 / 16 cells across a) the exact SDF carried 0.59 / 0.77 / 0.88 of the force
      of the same mesh with the punch displacement prescribed on the nodes r ≤ a; with g_c the
      ratio is 1 to the penalty compliance (tests/test_punch_edge.py).  The relative rim
      tolerance √ε_mach (1.5e-8 in float64, 3.5e-4 in float32) only absorbs the round-off of ρ
      for nodes placed on the rim.

      Smoothness: inside the face column g_c = d₂ is smooth (∇g_c = ±a, ∇²g_c = 0) away from
      the mid-plane ζ = 0, and outside it g_c is the exact SDF, so the energy Σ w ψ(g_c) is C²
      wherever it was, except across the side wall behind the face plane (ρ = R with d₂ < 0),
      where g_c jumps from d₂ (inside) to 0 (outside): a node entering the side wall from
      outside meets a wall, not a growing penalty.  Side-wall contact (tissue pressed against
      the side wall behind the face, e.g. wrapping a deeply sunk punch) is therefore not
      modelled; in indentation the surface beside the punch stays ahead of its face (Sneddon:
      u_z(r > a) < δ), so it does not arise."""

    center: jax.Array
    axis: jax.Array
    radius: jax.Array
    height: jax.Array
    _positional = ("center",)

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "FlatPunch: center"))
        object.__setattr__(self, "axis", _unit_vec3(self.axis, "axis", "FlatPunch"))
        object.__setattr__(self, "radius", _positive_scalar(self.radius, "FlatPunch: radius"))
        object.__setattr__(self, "height", _positive_scalar(self.height, "FlatPunch: height"))

    @property
    def position(self) -> jax.Array:
        return self.center

    def _cylinder(self, x: jax.Array):
        """(ρ, d₁, d₂, R) of the docstring, in the dtype of x."""
        ax = _unit(self.axis.astype(x.dtype))
        half = 0.5 * self.height.astype(x.dtype)
        rel = x - (self.center.astype(x.dtype) - half * ax)
        zeta = _dot3(rel, ax)
        rho = _safe_norm(rel - zeta[..., None] * ax)
        R = self.radius.astype(x.dtype)
        return rho, rho - R, jnp.abs(zeta) - half, R

    def _sdf(self, x: jax.Array) -> jax.Array:
        _, d1, d2, _ = self._cylinder(x)
        inside = jnp.minimum(jnp.maximum(d1, d2), 0.0)
        return inside + _safe_hypot(jnp.maximum(d1, 0.0), jnp.maximum(d2, 0.0))

    def _gap(self, x: jax.Array) -> jax.Array:
        rho, d1, d2, R = self._cylinder(x)
        exact = jnp.minimum(jnp.maximum(d1, d2), 0.0) + _safe_hypot(jnp.maximum(d1, 0.0), jnp.maximum(d2, 0.0))
        on_face = rho <= R * (1.0 + _rim_tolerance(x.dtype))
        return jnp.where(on_face, d2, exact)


def _rim_tolerance(dtype) -> float:
    """Relative tolerance √ε_mach of the punches' "projection on the face" test (rim included)."""
    return float(np.sqrt(jnp.finfo(dtype).eps))


@_register
@dataclasses.dataclass(frozen=True, eq=False)
class BoxPunch(Tool):
    r"""Oriented rigid box.  center c (3,) [m]; axes A (3,3) whose orthonormal ROWS are the box
    axes (default identity); half_extents h (3,) > 0 [m] along those axes; ``axis`` (3,)
    optional: the pressing direction, the outward normal of the pressing face (normalised; it
    must be ± one of the rows of A).  With ℓ = A(x − c) and q = |ℓ| − h [m]:

    * ``signed_distance``, the exact SDF:  g = ‖max(q, 0)‖ + min(max_k q_k, 0).
    * ``contact_gap``, the g of the penalty energy (and of its forces and Hessian blocks): with
      ``axis`` given and k the box axis it lies along,

          g_c = q_k = |ℓ_k| − h_k      where q_j ≤ √ε_mach h_j for both j ≠ k
                                       (the projection onto the face plane lies on the face)
          g_c = g                      elsewhere;

      without ``axis`` (the default) g_c = g.  As for :class:`FlatPunch` (see there for the
      measurement and the smoothness): near a face edge the exact SDF measures the way out
      through the side face (h_j − |ℓ_j|) instead of the depth −q_k below the pressing face, and
      a node on a face edge has g = 0 at any depth, so the edge nodes, which carry the largest
      pressure of a flat probe, are lost.  g_c measures every node over the face along the
      axis (∇g_c = ±A_k, ∇²g_c = 0 there); it jumps across the four side faces behind the face
      plane (side contact is not modelled).  ``axis`` is a leaf like the pose (rotate it with
      the axes)."""

    center: jax.Array
    axes: jax.Array
    half_extents: jax.Array
    axis: jax.Array | None = None
    _positional = ("center",)

    def __init__(self, center: ArrayLike, axes: ArrayLike | None = None, half_extents: ArrayLike | None = None, axis: ArrayLike | None = None):
        if half_extents is None:
            raise ToolError("BoxPunch needs half_extents (3,) [m] (half the box side lengths)")
        if axes is None:
            axes = np.eye(3)
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "half_extents", half_extents)
        object.__setattr__(self, "axis", axis)
        self.__post_init__()

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3(self.center, "BoxPunch: center"))
        A = _float_array(self.axes, "BoxPunch: axes")
        if A.shape != (3, 3):
            raise ToolError(f"BoxPunch: axes has shape {A.shape}; expected (3, 3) orthonormal rows (jnp.eye(3) for axis-aligned)")
        _check_finite(A, "BoxPunch: axes")
        v = _concrete(A)
        if v is not None:
            tol = 1e-4 if A.dtype == jnp.float32 else 1e-6
            err = float(np.max(np.abs(v @ v.T - np.eye(3))))
            if err > tol:
                raise ToolError(
                    f"BoxPunch: axes rows are not orthonormal (max |A Aᵀ − I| = {err:.3g}); pass a rotation "
                    "matrix's rows, e.g. re-orthonormalise with numpy.linalg.qr, or jnp.eye(3) for an axis-aligned box"
                )
        object.__setattr__(self, "axes", A)
        h = _float_array(self.half_extents, "BoxPunch: half_extents")
        if h.shape != (3,):
            raise ToolError(f"BoxPunch: half_extents has shape {h.shape}; expected (3,) half side lengths in metres")
        _check_finite(h, "BoxPunch: half_extents")
        hv = _concrete(h)
        if hv is not None and np.any(hv <= 0):
            raise ToolError(f"BoxPunch: half_extents must all be > 0, got {hv.tolist()}; give positive half side lengths in metres")
        object.__setattr__(self, "half_extents", h)
        if self.axis is not None:
            ax = _unit_vec3(self.axis, "axis", "BoxPunch")
            av, Av = _concrete(ax), _concrete(A)
            if av is not None and Av is not None:
                tol = 1e-4 if ax.dtype == jnp.float32 else 1e-6
                c = np.abs(Av @ av)
                if abs(float(c.max()) - 1.0) > tol:
                    raise ToolError(f"BoxPunch: axis {av.tolist()} is not along a box axis (|A·axis| = {c.round(6).tolist()}); give the outward normal of the pressing face, ± one row of axes")
            object.__setattr__(self, "axis", ax)

    @property
    def position(self) -> jax.Array:
        return self.center

    def _sdf(self, x: jax.Array) -> jax.Array:
        local = jnp.einsum("...j,kj->...k", x - self.center.astype(x.dtype), self.axes.astype(x.dtype))
        q = jnp.abs(local) - self.half_extents.astype(x.dtype)
        qmax = jnp.max(q, axis=-1)
        return _safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(qmax, 0.0)

    def _gap(self, x: jax.Array) -> jax.Array:
        exact = self._sdf(x)
        if self.axis is None:
            return exact
        A = self.axes.astype(x.dtype)
        h = self.half_extents.astype(x.dtype)
        q = jnp.abs(jnp.einsum("...j,kj->...k", x - self.center.astype(x.dtype), A)) - h
        press = jnp.arange(3) == jnp.argmax(jnp.abs(A @ self.axis.astype(x.dtype)))  # one-hot k
        qk = jnp.sum(jnp.where(press, q, 0.0), axis=-1)
        lateral = jnp.max(jnp.where(press, -jnp.inf, q - _rim_tolerance(x.dtype) * h), axis=-1)
        return jnp.where(lateral <= 0.0, qk, exact)


# ----------------------------------------------------------------------------------------
# trajectories
@_register
@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """Piecewise-linear path of a tool reference point through keyframes.

    times (K,) [s] strictly increasing; positions (K,3) [m].  Before ``times[0]`` the path
    holds ``positions[0]``, after ``times[-1]`` it holds ``positions[-1]``.  Both arrays are
    leaves, so ``position_at`` is differentiable in t and in the keyframes.  Derivatives in t
    are right-sided at keyframes (consistent with :meth:`velocity_at`)."""

    times: jax.Array
    positions: jax.Array

    def __post_init__(self):
        t = _float_array(self.times, "Trajectory: times")
        p = _float_array(self.positions, "Trajectory: positions")
        if t.ndim != 1 or t.shape[0] < 1:
            raise ToolError(f"Trajectory: times has shape {t.shape}; expected (K,) keyframe times in seconds, K ≥ 1")
        if p.shape != (t.shape[0], 3):
            raise ToolError(f"Trajectory: positions has shape {p.shape}; expected ({t.shape[0]}, 3), one point [m] per keyframe time")
        _check_finite(t, "Trajectory: times")
        _check_finite(p, "Trajectory: positions")
        tv = _concrete(t)
        if tv is not None and tv.size > 1 and np.any(np.diff(tv) <= 0):
            k = int(np.nonzero(np.diff(tv) <= 0)[0][0])
            raise ToolError(f"Trajectory: keyframe times must be strictly increasing, but times[{k}] = {tv[k]} ≥ times[{k + 1}] = {tv[k + 1]}; sort the keyframes and merge duplicates")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "positions", p)

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def constant(cls, p: ArrayLike) -> "Trajectory":
        """A tool held at ``p`` (3,) [m] for all t."""
        p = _vec3(p, "Trajectory.constant: p")
        xp, (p,) = _host(p)
        return cls(xp.zeros((1,), p.dtype), p[None, :])

    @classmethod
    def linear(cls, p0: ArrayLike, velocity: ArrayLike, t_end: float) -> "Trajectory":
        """Constant ``velocity`` (3,) [m/s] from ``p0`` (3,) [m] at t = 0 to t = ``t_end`` > 0 [s],
        then held."""
        p0 = _vec3(p0, "Trajectory.linear: p0")
        v = _vec3(velocity, "Trajectory.linear: velocity")
        te = _positive_scalar(t_end, "Trajectory.linear: t_end")
        xp, (p0, v, te) = _host(p0, v, te)
        v, te = v.astype(p0.dtype), te.astype(p0.dtype)
        return cls(xp.stack([xp.zeros((), p0.dtype), te]), xp.stack([p0, p0 + te * v]))

    @classmethod
    def indent(
        cls,
        start: ArrayLike,
        direction: ArrayLike,
        depth: ArrayLike,
        t_load: float,
        t_hold: float = 0.0,
        t_unload: float | None = None,
    ) -> "Trajectory":
        """Load–hold–unload indentation ramp.

        From ``start`` (3,) [m] at t = 0 the point moves along the unit ``direction`` (normalised)
        by ``depth`` ≥ 0 [m] in ``t_load`` > 0 [s], holds for ``t_hold`` ≥ 0 [s], and returns to
        ``start`` in ``t_unload`` [s] (None: the same as ``t_load``; 0: no unloading, the depth
        is held).  Keyframes: (0, start), (t_load, start + depth·d), (t_load + t_hold, same),
        (t_load + t_hold + t_unload, start), empty phases dropped.  ``depth`` may be traced
        (differentiate the response w.r.t. it); traced phase durations keep all keyframes."""
        s = _vec3(start, "Trajectory.indent: start")
        d = _unit_vec3(direction, "direction", "Trajectory.indent")
        depth = _float_array(depth, "Trajectory.indent: depth")
        if depth.shape != ():
            raise ToolError(f"Trajectory.indent: depth has shape {depth.shape}; expected a scalar in metres")
        _check_finite(depth, "Trajectory.indent: depth")
        dv = _concrete(depth)
        if dv is not None and dv < 0:
            raise ToolError(f"Trajectory.indent: depth must be ≥ 0, got {float(dv)}; flip the direction instead")
        t_load = _positive_scalar(t_load, "Trajectory.indent: t_load")
        t_hold = _positive_scalar(t_hold, "Trajectory.indent: t_hold", allow_zero=True)
        t_unload = t_load if t_unload is None else _positive_scalar(t_unload, "Trajectory.indent: t_unload", allow_zero=True)
        hv, uv = _concrete(t_hold), _concrete(t_unload)
        xp, (s, d, depth, t_load, t_hold, t_unload) = _host(s, d, depth, t_load, t_hold, t_unload)
        dt = s.dtype
        deep = s + depth.astype(dt) * d.astype(dt)
        times, pts = [xp.zeros((), dt), t_load.astype(dt)], [s, deep]
        t = times[-1]
        if hv is None or hv > 0:
            t = t + t_hold.astype(dt)
            times.append(t)
            pts.append(deep)
        if uv is None or uv > 0:
            times.append(t + t_unload.astype(dt))
            pts.append(s)
        return cls(xp.stack(times), xp.stack(pts))

    # -- evaluation -----------------------------------------------------------------------
    @property
    def duration(self) -> jax.Array:
        """times[-1] − times[0] [s]."""
        return self.times[-1] - self.times[0]

    def position_at(self, t: ArrayLike) -> jax.Array:
        """Position (..., 3) [m] at time(s) ``t`` (...) [s]: piecewise linear, held outside."""
        return _position_at(self, t)

    def velocity_at(self, t: ArrayLike) -> jax.Array:
        """Velocity (..., 3) [m/s] at time(s) ``t``: the right derivative of
        :meth:`position_at` (the segment slope on [t_k, t_{k+1}), zero before the first and
        from the last keyframe on)."""
        return _velocity_at(self, t)


def _segment(traj: Trajectory, t):
    dtype = traj.positions.dtype
    t = jnp.asarray(t)
    t = t.astype(jnp.promote_types(dtype, t.dtype) if jnp.issubdtype(t.dtype, jnp.floating) else dtype)
    times = traj.times.astype(t.dtype)
    K = times.shape[0]
    i = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, K - 2)
    return t, times, i


@jax.jit
def _position_at(traj: Trajectory, t):
    if traj.times.shape[0] == 1:
        t = jnp.asarray(t)
        return jnp.broadcast_to(traj.positions[0], t.shape + (3,)).astype(jnp.result_type(traj.positions, t))
    t, times, i = _segment(traj, t)
    t0, t1 = times[i], times[i + 1]
    s = (t - t0) / (t1 - t0)
    s = jnp.where(t < times[0], 0.0, jnp.where(t >= times[-1], 1.0, s))
    P = traj.positions.astype(t.dtype)
    return P[i] + s[..., None] * (P[i + 1] - P[i])


@jax.jit
def _velocity_at(traj: Trajectory, t):
    if traj.times.shape[0] == 1:
        t = jnp.asarray(t)
        return jnp.zeros(t.shape + (3,), jnp.result_type(traj.positions, t))
    t, times, i = _segment(traj, t)
    P = traj.positions.astype(t.dtype)
    v = (P[i + 1] - P[i]) / (times[i + 1] - times[i])[..., None]
    inside = (t >= times[0]) & (t < times[-1])
    return jnp.where(inside[..., None], v, 0.0)


def tool_at(tool: Tool, trajectory: Trajectory, t: ArrayLike) -> Tool:
    """``tool`` moved rigidly so that its ``position`` is ``trajectory.position_at(t)`` (scalar t [s])."""
    return tool.with_position(trajectory.position_at(t))


# ----------------------------------------------------------------------------------------
# penalty law
def contact_params(stiffness: ArrayLike, eps: ArrayLike = 1e-4) -> dict:
    """Validated penalty parameters ``{"stiffness": k, "eps": ε}``.

    k ≥ 0: [N/m] with unit nodal weights, [Pa/m] with area weights; ε > 0 [m]: width of the
    smooth onset (default 0.1 mm; a fraction of the element size)."""
    p = {"stiffness": stiffness, "eps": eps}
    _check_params(p)
    return {"stiffness": jnp.asarray(stiffness), "eps": jnp.asarray(eps)}


def _check_params(params) -> tuple[Any, Any]:
    if not isinstance(params, Mapping) or "stiffness" not in params or "eps" not in params:
        raise ToolError(f"contact params must be a mapping with keys 'stiffness' (k) and 'eps' (ε [m]), got {params!r}; build one with tools.contact_params(k, eps)")
    k, eps = params["stiffness"], params["eps"]
    kv, ev = _concrete(k), _concrete(eps)
    if kv is not None and (kv.shape != () or not np.isfinite(kv) or kv < 0):
        raise ToolError(f"contact stiffness must be a finite scalar ≥ 0, got {kv.tolist()}")
    if ev is not None and (ev.shape != () or not np.isfinite(ev) or ev <= 0):
        raise ToolError(f"contact eps must be a finite scalar > 0 [m] (the smooth-onset width), got {ev.tolist()}")
    return k, eps


def penalty_potential(g: ArrayLike, stiffness: ArrayLike, eps: ArrayLike) -> jax.Array:
    """ψ(g): 0 (g ≥ 0); −k g³/(6ε) (−ε < g < 0); k (g²/2 + εg/2 + ε²/6) (g ≤ −ε).  C²."""
    g = jnp.asarray(g)
    k, e = jnp.asarray(stiffness, g.dtype), jnp.asarray(eps, g.dtype)
    quad = -k * g**3 / (6.0 * e)
    lin = k * (0.5 * g * g + 0.5 * e * g + e * e / 6.0)
    return jnp.where(g >= 0, 0.0, jnp.where(g > -e, quad, lin))


def penalty_pressure(g: ArrayLike, stiffness: ArrayLike, eps: ArrayLike) -> jax.Array:
    """p(g) = −ψ'(g) ≥ 0: 0 (g ≥ 0); k g²/(2ε) (−ε < g < 0); k(−g − ε/2) (g ≤ −ε)."""
    g = jnp.asarray(g)
    k, e = jnp.asarray(stiffness, g.dtype), jnp.asarray(eps, g.dtype)
    return jnp.where(g >= 0, 0.0, jnp.where(g > -e, k * g * g / (2.0 * e), k * (-g - 0.5 * e)))


def penalty_stiffness(g: ArrayLike, stiffness: ArrayLike, eps: ArrayLike) -> jax.Array:
    """ψ''(g) = −p'(g) ≥ 0: 0 (g ≥ 0); −k g/ε (−ε < g < 0); k (g ≤ −ε)."""
    g = jnp.asarray(g)
    k, e = jnp.asarray(stiffness, g.dtype), jnp.asarray(eps, g.dtype)
    return jnp.where(g >= 0, 0.0, jnp.where(g > -e, -k * g / e, k))


# ----------------------------------------------------------------------------------------
# contact energy, forces, Hessian blocks
def _candidates(x, nodes):
    x = _points(x, "node positions x")
    if x.ndim != 2:
        raise ToolError(f"node positions x have shape {x.shape}; expected (N, 3)")
    if nodes is None:
        return x, None, x.shape[0]
    v = _concrete(nodes)
    if v is None:  # traced indices: shape checks only
        if jnp.ndim(nodes) != 1:
            raise ToolError(f"candidate nodes must be a 1-D integer index array, got shape {jnp.shape(nodes)}")
        return x, nodes, jnp.shape(nodes)[0]
    if v.ndim != 1 or not (np.issubdtype(v.dtype, np.integer) or v.size == 0):
        raise ToolError(f"candidate nodes must be a 1-D integer index array, got shape {v.shape} dtype {v.dtype}")
    if v.size and (v.min() < 0 or v.max() >= x.shape[0]):
        raise ToolError(f"candidate node indices must lie in 0..{x.shape[0] - 1}, got range {v.min()}..{v.max()}")
    return x, v.astype(np.int32), v.size


def _check_weights(weights, n_nodes, n_c):
    if weights is None:
        return None, False
    shape = jnp.shape(weights)
    if len(shape) != 1 or shape[0] not in (n_nodes, n_c):
        raise ToolError(f"contact weights have shape {shape}; expected ({n_nodes},) per node of x (e.g. surface_node_areas) or ({n_c},) per candidate node")
    v = _concrete(weights)
    if v is not None and (not np.issubdtype(v.dtype, np.number) or not np.all(np.isfinite(v)) or np.any(v < 0)):
        raise ToolError("contact weights must be finite and ≥ 0 (nodal areas [m²] or 1)")
    return weights, shape[0] == n_nodes


def _setup(x, tool, params, nodes, weights):
    """Eager validation; returns the arguments of the jitted cores (no array work here)."""
    if not isinstance(tool, Tool):
        raise ToolError(f"tool must be a tissuejax.tools tool (Plane, Sphere, Capsule, FlatPunch, BoxPunch), got {type(tool).__name__}")
    k, eps = _check_params(params)
    x, idx, n_c = _candidates(x, nodes)
    w, per_node = _check_weights(weights, x.shape[0], n_c)
    return (x, idx, w, k, eps), per_node


def _gather(x, idx, w, k, eps, per_node):
    """Candidate positions, weights and penalty constants in the dtype of x (inside jit)."""
    xc = x if idx is None else x[idx]
    if w is None:
        w = jnp.ones(xc.shape[:1], x.dtype)
    else:
        w = jnp.asarray(w).astype(x.dtype)
        if per_node and idx is not None:
            w = w[idx]
    return xc, w, jnp.asarray(k).astype(x.dtype), jnp.asarray(eps).astype(x.dtype)


def contact_energy(x: ArrayLike, tool: Tool, params: Mapping, nodes: ArrayLike | None = None, weights: ArrayLike | None = None) -> jax.Array:
    """Penalty contact energy E = Σ_{i∈nodes} w_i ψ(g(x_i)) [J] (module docstring for ψ).

    x (N,3) [m] node positions; tool a :class:`Tool`; params ``{"stiffness": k, "eps": ε}``;
    nodes (n_c,) candidate node indices (default all nodes; typically
    ``mesh.surface_nodes()``); weights (N,) per node of x or (n_c,) per candidate (default 1;
    ``surface_node_areas(mesh)`` [m²] makes ψ a pressure potential).  When n_c = N a
    length-N weight vector is read per node of x."""
    args, per_node = _setup(x, tool, params, nodes, weights)
    return _energy_core(tool, *args, per_node)


@functools.partial(jax.jit, static_argnums=6)
def _energy_core(tool, x, idx, w, k, eps, per_node):
    xc, w, k, eps = _gather(x, idx, w, k, eps, per_node)
    return jnp.sum(w * penalty_potential(tool._gap(xc), k, eps))


def _candidate_forces(tool, x, idx, w, k, eps, per_node):
    xc, w, k, eps = _gather(x, idx, w, k, eps, per_node)
    g, n = jax.vmap(jax.value_and_grad(tool._gap))(xc)
    return (w * penalty_pressure(g, k, eps))[:, None] * n


@functools.partial(jax.jit, static_argnums=6)
def _forces_core(tool, x, idx, w, k, eps, per_node):
    fc = _candidate_forces(tool, x, idx, w, k, eps, per_node)
    return fc if idx is None else jnp.zeros_like(x).at[idx].add(fc)


@functools.partial(jax.jit, static_argnums=6)
def _reaction_core(tool, x, idx, w, k, eps, per_node):
    return -jnp.sum(_candidate_forces(tool, x, idx, w, k, eps, per_node), axis=0)


def contact_forces(x: ArrayLike, tool: Tool, params: Mapping, nodes: ArrayLike | None = None, weights: ArrayLike | None = None) -> jax.Array:
    """Nodal contact forces f = −∂E/∂x (N,3) [N]: f_i = w_i p(g_i) ∇g(x_i), the force the tool
    exerts on node i, along the gap gradient ∇g_c (frictionless) and out of the tool; zero at
    non-candidate nodes.  Arguments as :func:`contact_energy`."""
    args, per_node = _setup(x, tool, params, nodes, weights)
    return _forces_core(tool, *args, per_node)


def reaction_force(x: ArrayLike, tool: Tool, params: Mapping, nodes: ArrayLike | None = None, weights: ArrayLike | None = None) -> jax.Array:
    """Force exerted BY the tissue ON the tool (3,) [N]: R = Σ_i ∂E/∂x_i = −Σ_i f_i = −∂E/∂δ
    (δ a rigid translation of the tool).  Pushing a tool into tissue along a unit direction d
    gives R·d < 0; the measured indentation force is −R·d.  Arguments as :func:`contact_energy`."""
    args, per_node = _setup(x, tool, params, nodes, weights)
    return _reaction_core(tool, *args, per_node)


def contact_hessian_blocks(
    x: ArrayLike,
    tool: Tool,
    params: Mapping,
    nodes: ArrayLike | None = None,
    weights: ArrayLike | None = None,
    project: bool = True,
) -> jax.Array:
    """Per-candidate-node Hessian blocks (n_c, 3, 3) [N/m] of E (E is a sum of one-node
    terms, so its Hessian is block diagonal over the candidates):

        H_i = w_i [ ψ''(g_i) n_i n_iᵀ + ψ'(g_i) ∇²g(x_i) ],   n_i = ∇g(x_i),  ψ' = −p ≤ 0,

    g the contact gap g_c (:meth:`Tool.contact_gap`, autodiffed: under a punch face n = ±axis
    and ∇²g = 0, so the block is w ψ'' n nᵀ).

    The first term is PSD; the curvature term is not for convex tools (a sphere: ∇²g =
    (I − n nᵀ)/‖x − c‖ ≥ 0, times ψ' ≤ 0).  ``project=True`` clamps the eigenvalues of each
    symmetric block at 0 (H_i ← V max(Λ, 0) Vᵀ), giving PSD blocks for Newton/CG solvers;
    the normal stiffness w ψ'' along n is kept (n is an eigenvector since ∇²g n = 0 for an
    exact SDF).  ``project=False`` returns the exact blocks.  Pair them with
    :func:`contact_conn`.  Arguments as :func:`contact_energy`."""
    args, per_node = _setup(x, tool, params, nodes, weights)
    return _hessian_core(tool, *args, per_node, bool(project))


@functools.partial(jax.jit, static_argnums=(6, 7))
def _hessian_core(tool, x, idx, w, k, eps, per_node, project):
    xc, w, k, eps = _gather(x, idx, w, k, eps, per_node)

    def grad_aux(p):
        g, n = jax.value_and_grad(tool._gap)(p)
        return n, (g, n)

    hess, (g, n) = jax.vmap(jax.jacfwd(grad_aux, has_aux=True))(xc)
    a = w * penalty_stiffness(g, k, eps)
    b = -w * penalty_pressure(g, k, eps)
    H = a[:, None, None] * n[:, :, None] * n[:, None, :] + b[:, None, None] * hess
    H = 0.5 * (H + jnp.swapaxes(H, 1, 2))
    if project:
        # branch-free 3x3 Jacobi (tissuejax.math.eigh3), not LAPACK's batched syevd:
        # that kernel splits its batch over XLA's intra-op pool and blocks a pool thread until
        # the pieces are done, so two such computations running at once (sweep chunks on two
        # threads of one process, 2 cores) each held a pool thread and waited for the other:
        # a deadlock with the CPU idle (gdb: both tf_XLAEigen threads in ParallelBatchMap)
        lam, V = eigh3(H)
        H = jnp.einsum("cij,cj,ckj->cik", V, jnp.maximum(lam, 0.0), V)
    return H


def contact_conn(nodes: ArrayLike | None, n_nodes: int) -> np.ndarray:
    """Connectivity (n_c, 1) int64 of the contact Hessian blocks: row c holds the node index of
    block c (``arange(n_nodes)`` when ``nodes`` is None).  Static NumPy data."""
    n_nodes = int(n_nodes)
    if nodes is None:
        return np.arange(n_nodes, dtype=np.int64)[:, None]
    v = _concrete(nodes)
    if v is None:
        raise ToolError("contact_conn needs concrete candidate node indices (static topology), not traced values")
    v = np.asarray(v)
    if v.ndim != 1 or not (np.issubdtype(v.dtype, np.integer) or v.size == 0):
        raise ToolError(f"candidate nodes must be a 1-D integer index array, got shape {v.shape} dtype {v.dtype}")
    if v.size and (v.min() < 0 or v.max() >= n_nodes):
        raise ToolError(f"candidate node indices must lie in 0..{n_nodes - 1}, got range {v.min()}..{v.max()}")
    return v.astype(np.int64)[:, None]


# ----------------------------------------------------------------------------------------
def surface_node_areas(mesh_or_surface: Mesh | SurfaceMesh) -> np.ndarray:
    """Lumped boundary area of each node (N,) [m²]: one third of the area of every boundary
    triangle the node belongs to; zero at interior nodes.  The sum is the surface area.
    Accepts a :class:`~tissuejax.mesh.Mesh` (its boundary surface, indexed like ``mesh.nodes``)
    or a :class:`~tissuejax.mesh.SurfaceMesh`."""
    if isinstance(mesh_or_surface, Mesh):
        nodes, tri = mesh_or_surface.nodes, mesh_or_surface.surface
    elif isinstance(mesh_or_surface, SurfaceMesh):
        nodes, tri = mesh_or_surface.nodes, mesh_or_surface.triangles
    else:
        raise ToolError(f"surface_node_areas needs a tissuejax Mesh or SurfaceMesh, got {type(mesh_or_surface).__name__}")
    nodes = np.asarray(nodes, dtype=np.float64)
    tri = np.asarray(tri, dtype=np.int64)
    p = nodes[tri]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    out = np.zeros(nodes.shape[0])
    np.add.at(out, tri.ravel(), np.repeat(area / 3.0, 3))
    return out
