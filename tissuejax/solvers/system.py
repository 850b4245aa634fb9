r"""A *system* is what every solver sees: a total energy made of named terms, a lumped mass and
Dirichlet constraints — and nothing about which model produced each term.

Total potential energy with load factor s ∈ [0, 1] (load stepping):

    E(x; θ, s) = Σ_{internal terms k} E_k(x; body_k, θ_k) + s Σ_{load terms k} E_k(x; body_k, θ_k)   [J]

where θ = ``params`` is a dict ``{term name: PyTree}`` (what users differentiate) and x (N,3) the
node positions [m].  Each term may declare a Hessian hook returning element blocks
``(E, 3k, 3k)`` over a connectivity ``conn (E, k)``; when every non-linear term has one the system
carries a 3×3 block-sparse pattern (:mod:`.sparse`) so Newton can assemble the tangent stiffness,
precondition it, relax it by SOR or factor it.  Terms declared ``linear`` (gravity, nodal forces)
have zero Hessian.  Without hooks the solvers fall back to matrix-free Hessian–vector products
(``jax.jvp`` of the gradient).

Terms whose pairs of nodes change with x (contact: the candidate pairs found at each
configuration) are ``dynamic``: their Hessian hook returns ``(blocks (C, 3k, 3k), conn (C, k))``
computed at x, outside the static pattern.  Their node-diagonal blocks join the assembled values
(every preconditioner sees them) and the rest joins every product
(:class:`~tissuejax.linalg.sparse.ElementBlocks`).  A term may also bound the step of a line
search (``max_step(x, dx, body, params) -> α ∈ [0, 1]``): no point of [x, x + α dx] leaves
the term's domain (the barrier's: no surface crosses another, by continuous collision
detection).

Dirichlet constraints: ``fixed`` (N,3) bool marks prescribed DOFs; their values come per solve
(``x_fixed``), so time-varying targets need no recompilation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..linalg import sparse

__all__ = [
    "Term",
    "TermSpec",
    "System",
    "make_system",
    "energy",
    "gradient",
    "hvp",
    "hessian_values",
    "element_blocks",
    "step_bound",
    "has_dynamic",
    "has_step_bound",
    "prepare",
    "with_prepared",
    "prepared_valid",
    "has_prepare",
    "term_gradient",
    "apply_fixed",
    "free_mask",
]


@dataclasses.dataclass(frozen=True)
class TermSpec:
    """Static description of one energy term (hashable: it is jit metadata).

    energy(x, body, params) -> J; hessian(x, body, params, project) -> (E, 3k, 3k) element
    blocks (PSD when ``project``); linear: the energy is affine in x (zero Hessian); load: the
    term is an external load, scaled by the load factor during load stepping; dynamic: the
    hook returns (blocks (C, 3k, 3k), conn (C, k)) found at x (module docstring); max_step:
    the step bound hook (module docstring) or None; prepare(x, x_end, body, params) -> body:
    the body with what every evaluation on the segment x → x_end can share (a dynamic term's
    candidate pairs, one broad-phase query per Newton iteration) or None."""

    name: str
    energy: Callable
    hessian: Callable | None = None
    linear: bool = False
    load: bool = False
    dynamic: bool = False
    max_step: Callable | None = None
    prepare: Callable | None = None


@dataclasses.dataclass(frozen=True)
class Term:
    """User-facing term: a :class:`TermSpec` plus its body (any PyTree of arrays passed to the
    energy as its second argument) and, with a Hessian hook, the connectivity ``conn (E, k)``
    of the element blocks (node indices; −1 = a point that is not a node, e.g. an anchor).
    ``dynamic``, ``max_step`` and ``prepare``: as :class:`TermSpec` (a dynamic term has no
    ``conn``)."""

    name: str
    energy: Callable
    body: Any = None
    hessian: Callable | None = None
    conn: np.ndarray | None = None
    linear: bool = False
    load: bool = False
    dynamic: bool = False
    max_step: Callable | None = None
    prepare: Callable | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True, eq=False)
class System:
    """Composed energy terms + lumped mass (N,) [kg] + Dirichlet mask (N,3).

    PyTree: bodies, mass, fixed, pattern and slots are leaves (a system of the same sizes reuses
    compiled solvers); ``specs`` is static."""

    bodies: tuple
    mass: jax.Array
    fixed: jax.Array
    pattern: Any
    slots: tuple
    specs: tuple = dataclasses.field(metadata=dict(static=True))

    @property
    def n_nodes(self) -> int:
        return int(self.mass.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    @property
    def assembled(self) -> bool:
        """True when the tangent stiffness can be assembled (every non-linear term has a hook)."""
        return self.pattern is not None


def make_system(terms: Sequence[Term], mass, fixed=None) -> System:
    """Compose ``terms`` with the lumped ``mass`` (N,) [kg] and Dirichlet mask ``fixed``
    ((N,) or (N,3) bool; default nothing fixed).  Checks names, shapes and masses eagerly."""
    mass_np = np.asarray(mass, dtype=float)
    if mass_np.ndim != 1 or mass_np.size == 0:
        raise ValueError(f"mass must be a non-empty (N,) array of nodal masses in kg, got shape {mass_np.shape}")
    if not np.all(np.isfinite(mass_np)) or np.any(mass_np < 0):
        raise ValueError("nodal masses must be finite and >= 0 kg")
    N = mass_np.size
    if fixed is None:
        fixed_np = np.zeros((N, 3), bool)
    else:
        fixed_np = np.asarray(fixed, dtype=bool)
        if fixed_np.shape == (N,):
            fixed_np = np.repeat(fixed_np[:, None], 3, axis=1)
        if fixed_np.shape != (N, 3):
            raise ValueError(f"fixed must have shape ({N},) or ({N}, 3), got {fixed_np.shape}")
    names = [t.name for t in terms]
    if len(set(names)) != len(names):
        raise ValueError(f"energy term names must be unique, got {names}")
    if not terms:
        raise ValueError("a system needs at least one energy term")
    hooked = [t for t in terms if not t.linear and not t.dynamic]
    can_assemble = all(t.hessian is not None and t.conn is not None for t in hooked) and all(t.hessian is not None for t in terms if t.dynamic)
    pattern, slots = None, tuple(None for _ in terms)
    if can_assemble and hooked:
        conns = [np.asarray(t.conn) for t in hooked]
        for t, c in zip(hooked, conns):
            if c.ndim != 2 or (c.size and (c.max() >= N or c.min() < -1)):
                raise ValueError(f"term {t.name!r}: conn must be (E, k) node indices in -1..{N - 1}")
        pattern, hslots = sparse.make_pattern(N, conns)
        it = iter(hslots)
        slots = tuple(None if (t.linear or t.dynamic) else next(it) for t in terms)
    specs = tuple(TermSpec(t.name, t.energy, t.hessian, t.linear, t.load, t.dynamic, t.max_step, t.prepare) for t in terms)
    return System(
        bodies=tuple(t.body for t in terms),
        mass=jnp.asarray(mass_np),
        fixed=jnp.asarray(fixed_np),
        pattern=pattern,
        slots=slots,
        specs=specs,
    )


def _check_params(system: System, params: Mapping) -> None:
    missing = [n for n in system.names if n not in params]
    extra = [k for k in params if k not in system.names]
    if missing or extra:
        raise KeyError(f"params must have one entry per energy term {list(system.names)}; missing {missing}, unknown {extra}")


def energy(system: System, params: Mapping, x, load=1.0) -> jax.Array:
    """Total energy E(x; θ, s) [J] (module docstring); ``load`` = s scales the load terms."""
    _check_params(system, params)
    total = 0.0
    for spec, body in zip(system.specs, system.bodies):
        e = spec.energy(x, body, params[spec.name])
        total = total + (load * e if spec.load else e)
    return total


def term_energy(system: System, params: Mapping, x, name: str) -> jax.Array:
    """Energy of the single term ``name`` [J]."""
    i = system.names.index(name)
    return system.specs[i].energy(x, system.bodies[i], params[name])


def term_gradient(system: System, params: Mapping, x, name: str) -> jax.Array:
    """∂E_name/∂x (N,3) [N] — minus the nodal forces of one term (e.g. a tool's contact forces)."""
    return jax.grad(lambda y: term_energy(system, params, y, name))(x)


def gradient(system: System, params: Mapping, x, load=1.0) -> jax.Array:
    """∂E/∂x (N,3) [N] (minus the total nodal force), all DOFs (unprojected)."""
    return jax.grad(lambda y: energy(system, params, y, load))(x)


def hvp(system: System, params: Mapping, x, v, load=1.0) -> jax.Array:
    """Matrix-free Hessian–vector product (∂²E/∂x²) v [N], by ``jax.jvp`` of the gradient."""
    return jax.jvp(lambda y: gradient(system, params, y, load), (x,), (v,))[1]


def hessian_values(
    system: System, params: Mapping, x, project: bool = True, diag=None, dynamic_project: bool | None = None, include_dynamic: bool = True, dynamic_blocks: tuple | None = None
) -> jax.Array:
    """Assembled tangent stiffness ∂²E/∂x² as 3×3 blocks (B,3,3) [N/m] on ``system.pattern``
    (element Hessians PSD-projected when ``project``), plus ``diag`` ((N,) or (N,3,3)) on the
    diagonal blocks.  Load terms are linear and contribute nothing.  The node-diagonal blocks of
    the dynamic terms (contact) are included, projected when ``dynamic_project`` (default:
    ``project``) unless ``include_dynamic`` is False; ``dynamic_blocks``: those of :func:`element_blocks`
    at x when the caller has them already."""
    if not system.assembled:
        raise ValueError("this system cannot assemble its Hessian: a non-linear term has no Hessian hook; use a matrix-free solver (linear='cg', operator='matrix_free')")
    slots, blocks = [], []
    for spec, body, sl in zip(system.specs, system.bodies, system.slots):
        if spec.linear or spec.dynamic:
            continue
        slots.append(sl)
        blocks.append(spec.hessian(x, body, params[spec.name], project))
    if diag is not None and jnp.ndim(diag) == 1:
        diag = diag[:, None, None] * jnp.eye(3, dtype=x.dtype)
    if include_dynamic and has_dynamic(system) and dynamic_blocks is None:
        dynamic_blocks = element_blocks(system, params, x, project if dynamic_project is None else dynamic_project)
    for eb in dynamic_blocks if include_dynamic and has_dynamic(system) else ():
        d = sparse.element_block_diagonal(system.n_nodes, eb)
        diag = d if diag is None else diag + d
    return sparse.assemble(system.pattern, slots, blocks, diag=diag)


def has_dynamic(system: System) -> bool:
    """True when a term's pairs are found at each configuration (contact)."""
    return any(s.dynamic for s in system.specs)


def element_blocks(system: System, params: Mapping, x, project: bool = True) -> tuple:
    """The dynamic terms' element blocks at x, one :class:`~tissuejax.linalg.sparse.ElementBlocks`
    per term (Dirichlet mask included): their diagonal is part of :func:`hessian_values`, their
    off-diagonal part is added to the tangent's products (``Operator.with_extra``)."""
    out = []
    free = free_mask(system, x.dtype)
    for spec, body in zip(system.specs, system.bodies):
        if spec.dynamic:
            blocks, conn = spec.hessian(x, body, params[spec.name], project)
            out.append(sparse.ElementBlocks(jnp.asarray(conn, jnp.int32), blocks, free))
    return tuple(out)


def step_bound(system: System, params: Mapping, x, dx) -> jax.Array:
    """The largest α ∈ [0, 1] such that every term with a step bound stays in its domain on
    [x, x + α dx] (1 when no term has one)."""
    a = jnp.ones((), x.dtype)
    for spec, body in zip(system.specs, system.bodies):
        if spec.max_step is not None:
            a = jnp.minimum(a, spec.max_step(x, dx, body, params[spec.name]))
    return a


def prepare(system: System, params: Mapping, x, x_end) -> tuple:
    """The bodies of the terms with a ``prepare`` hook, prepared for every evaluation on the
    segment x → x_end (None for the others): pass them to :func:`with_prepared`.  Not
    differentiated (the candidate pairs are piecewise constant in x)."""
    sg = jax.lax.stop_gradient
    return tuple(None if spec.prepare is None else spec.prepare(sg(x), sg(x_end), body, params[spec.name]) for spec, body in zip(system.specs, system.bodies))


def prepared_valid(prepared: tuple) -> jax.Array:
    """False when a prepared body says its shared data is incomplete (``cache_valid()``: a
    contact's candidate buffer overflowed over the segment): evaluate a shorter segment."""
    ok = jnp.asarray(True)
    for p in prepared:
        if p is not None and hasattr(p, "cache_valid"):
            ok = ok & p.cache_valid()
    return ok


def with_prepared(system: System, prepared: tuple) -> System:
    """``system`` with the prepared bodies of :func:`prepare` in place of its own."""
    bodies = tuple(b if p is None else p for b, p in zip(system.bodies, prepared))
    return dataclasses.replace(system, bodies=bodies)


def has_prepare(system: System) -> bool:
    """True when a term shares work along a segment (a contact's broad phase)."""
    return any(s.prepare is not None for s in system.specs)


def has_step_bound(system: System) -> bool:
    """True when a term bounds line-search steps (a barrier)."""
    return any(s.max_step is not None for s in system.specs)


def free_mask(system: System, dtype=None) -> jax.Array:
    """1.0 on free DOFs, 0.0 on prescribed ones, shape (N,3)."""
    return (~system.fixed).astype(dtype or system.mass.dtype)


def apply_fixed(system: System, x, x_fixed) -> jax.Array:
    """x with the prescribed DOFs replaced by their targets ``x_fixed`` (N,3) [m]."""
    if x_fixed is None:
        return x
    return jnp.where(system.fixed, x_fixed, x)
