r"""Glue between the models and the model-agnostic solvers: each function wraps one model as a
:class:`tissuejax.solvers.system.Term` (energy, body, Hessian hook, connectivity, flags).

Parameters of each term (what ``params[name]`` holds):

* :func:`fem_term` — a :class:`~tissuejax.models.fem.FEMParams` (μ, λ, ρ per element).
* :func:`spring_term` — the spring parameter dict of :func:`~tissuejax.models.springs.make_params`.
* :func:`gravity_term` — ``{"g": (3,) m/s²}``; body = nodal masses (N,) [kg].  A load term.
* :func:`force_term` — ``{"forces": (N,3) N}`` constant nodal forces.  A load term.
* :func:`tool_term` — ``{"tool": Tool, "stiffness": k, "eps": ε}``: a rigid tool (its pose is a
  parameter, so trajectories just update it and ``jax.grad`` with respect to it is the
  reaction force); body = candidate nodes and nodal area weights.  With linear contact
  kinematics (``tool_term(..., reference=X)``) also ``"axis"``: the tool's approach direction.
* :func:`contact_term` — contact between two bodies' surfaces or a body and itself
  (:mod:`tissuejax.collision.contact`): barrier ``{"kappa": Pa, "dhat": m}``, penalty
  ``{"stiffness": Pa/m, "depth": m}``; body = a :class:`~tissuejax.collision.contact.ContactBody`.
  A *dynamic* term (its pairs are found at each configuration); the barrier bounds every
  line-search step by continuous collision detection.
"""

from __future__ import annotations

import numpy as np

from .collision import contact as _contact
from .models import external, fem, springs
from .solvers.system import Term
from . import tools

__all__ = ["fem_term", "spring_term", "gravity_term", "force_term", "tool_term", "contact_term", "contact_positions", "pressure_forces"]


def fem_term(name: str, body: fem.TetBody) -> Term:
    """The elastic energy of a tetrahedral body (any law), with element Hessian blocks."""
    return Term(name, fem.energy, body, hessian=fem.element_hessians, conn=np.asarray(body.tets))


def spring_term(name: str, body: springs.SpringBody) -> Term:
    """The elastic energy of a spring network (anchors are fixed points, not DOFs)."""
    return Term(name, springs.energy, body, hessian=springs.element_hessians, conn=springs.hessian_conn(body))


def _gravity(x, mass, p):
    return external.gravity_energy(x, mass, p["g"])


def gravity_term(name: str, mass) -> Term:
    """Gravity on nodal masses (N,) [kg]: E = −Σ m_i g·x_i; params ``{"g": g}``."""
    return Term(name, _gravity, np.asarray(mass), linear=True, load=True)


def _forces(x, body, p):
    return external.nodal_force_energy(x, p["forces"])


def force_term(name: str) -> Term:
    """Constant (dead) nodal forces; params ``{"forces": (N,3) N}``."""
    return Term(name, _forces, None, linear=True, load=True)


def contact_positions(x, body, p):
    """The positions the tool's gap is evaluated at: x itself (finite kinematics), or, for a
    term built with ``reference`` (linear kinematics), X + ((x − X)·n) n with n = ``p["axis"]``:
    each node at its reference position moved only by its displacement along the tool axis."""
    if "reference" not in body:
        return x
    import jax.numpy as jnp

    if "axis" not in p:
        raise ValueError("a tool term with linear contact kinematics needs its axis in the parameters: params[name] = {'tool': ..., 'stiffness': k, 'eps': ε, 'axis': (3,) unit vector}")
    n = jnp.asarray(p["axis"], x.dtype)
    n = n / jnp.linalg.norm(n)
    X = body["reference"].astype(x.dtype)
    return X + ((x - X) @ n)[:, None] * n


def _tool_energy(x, body, p):
    return tools.contact_energy(contact_positions(x, body, p), p["tool"], p, nodes=body["nodes"], weights=body["weights"])


def _tool_hessian(x, body, p, project):
    if "reference" not in body:
        return tools.contact_hessian_blocks(x, p["tool"], p, nodes=body["nodes"], weights=body["weights"], project=project)
    import jax.numpy as jnp

    # E(x) = Σ w ψ(g(X + ((x−X)·n) n)): each block is (nᵀ H_i n) n nᵀ, H_i the exact block at
    # the mapped position; the projection clamps that one eigenvalue at 0
    H = tools.contact_hessian_blocks(contact_positions(x, body, p), p["tool"], p, nodes=body["nodes"], weights=body["weights"], project=False)
    n = jnp.asarray(p["axis"], x.dtype)
    n = n / jnp.linalg.norm(n)
    h = jnp.einsum("i,cij,j->c", n, H, n)
    if project:
        h = jnp.maximum(h, 0.0)
    return h[:, None, None] * (n[:, None] * n[None, :])


def tool_term(name: str, nodes, n_nodes: int, weights=None, *, reference=None) -> Term:
    """Frictionless penalty contact of a rigid tool with candidate ``nodes`` (n_c,) (e.g. the
    surface nodes) weighted by ``weights`` (n_c,) (nodal areas [m²] → k in Pa/m; default 1 → k in N/m).

    ``reference`` (N,3) [m], the rest positions, selects **linear (small-displacement) contact
    kinematics**: the gap of node i is evaluated at X_i + ((x_i − X_i)·n) n (n = ``params[name]
    ["axis"]``, the tool's approach direction), so only displacements along n change the contact
    and the pressure acts along n — the assumption of the Hertz, Sneddon and Boussinesq
    solutions (contact on the undeformed surface).  The default (finite kinematics, the gap at
    the current positions) is the physical one; the two differ by O((1 − 2ν) √(d/R)) for a
    sphere on a compressible body (measured: +3 % in force at d/R = 0.05, ν = 0.3), because the
    surface under the sphere also moves toward the axis.  Use :func:`contact_positions` for the
    reaction force of such a term."""
    nodes = np.asarray(nodes, dtype=np.int64)
    w = np.ones(nodes.shape[0]) if weights is None else np.asarray(weights, float)
    if w.shape != nodes.shape:
        raise ValueError(f"tool {name!r}: weights must have one entry per candidate node ({nodes.shape[0]}), got {w.shape}")
    import jax.numpy as jnp

    body = {"nodes": jnp.asarray(nodes, jnp.int32), "weights": jnp.asarray(w)}
    if reference is not None:
        ref = np.asarray(reference, float)
        if ref.shape != (int(n_nodes), 3) or not np.all(np.isfinite(ref)):
            raise ValueError(f"tool {name!r}: reference positions must be finite with shape ({int(n_nodes)}, 3), got {ref.shape}")
        body["reference"] = jnp.asarray(ref)
    return Term(name, _tool_energy, body, hessian=_tool_hessian, conn=tools.contact_conn(nodes, n_nodes))


def contact_term(name: str, body: _contact.ContactBody) -> Term:
    """Contact between surfaces (penalty or barrier, :mod:`tissuejax.collision.contact`): a
    dynamic term whose 12 × 12 pair Hessians are found at each configuration, with the
    continuous-collision step bound for the barrier."""
    bound = _contact.max_step if body.method == "barrier" else None
    return Term(name, _contact.energy, body, hessian=_contact.hessian_blocks, dynamic=True, max_step=bound, prepare=_prepare_contact)


def _prepare_contact(x, x_end, body, params):
    return _contact.with_cache(body, _contact.prepare(x, x_end, body, params))


def pressure_forces(nodes: np.ndarray, faces: np.ndarray, pressure: float) -> np.ndarray:
    """Nodal forces (N,3) [N] of a uniform dead pressure ``pressure`` [Pa] (> 0 pushes inward,
    against the outward normal) on the triangles ``faces`` (F,3) of the reference surface:
    f_i = −p Σ_{f∋i} A_f n_f / 3 (exact for P1 on flat faces; a dead load: the direction does
    not follow the deformation — use it with :func:`force_term`)."""
    X = np.asarray(nodes, float)
    F = np.asarray(faces, np.int64)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"pressure faces must be (F,3) triangles, got {F.shape}")
    an = 0.5 * np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]])  # A n per face
    f = np.zeros_like(X)
    for k in range(3):
        np.add.at(f, F[:, k], -pressure * an / 3.0)
    return f
