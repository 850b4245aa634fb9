"""Shared helper: an energy whose x-derivative takes a hand-written gradient path."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def with_fast_gradient(reference: Callable, gradient: Callable, value: Callable | None = None) -> jax.custom_jvp:
    """Wrap ``reference(x, body, params) -> J`` in a ``jax.custom_jvp`` whose tangent is
    ⟨gradient(x, body, params), dx⟩ plus the exact autodiff tangent in (body, params).
    ``jax.grad`` w.r.t. x then uses ``gradient``; ``jax.jvp`` of it gives exact HVPs.
    ``value`` (default ``reference``): a faster function of the same value for the primal; the
    (body, params) tangents always differentiate ``reference``.

    The rule takes symbolic zeros: a tangent part that is structurally zero (e.g. the
    parameters under ``jax.grad`` w.r.t. x) is never computed.  Under ``jit`` XLA removed that
    work anyway; in eager mode it cut ``jax.grad`` of the r2 stable neo-Hookean energy from
    4.8 s to 0.11 s."""
    primal = value or reference
    energy = jax.custom_jvp(primal)

    def _jvp(primals, tangents):
        x, body, params = primals
        dx, dbody, dparams = tangents
        e = primal(x, body, params)
        t = jnp.zeros_like(e) if _is_zero(dx) else jnp.sum(gradient(x, body, params) * dx)
        leaves, treedef = jax.tree.flatten((dbody, dparams), is_leaf=_is_zero)
        if not all(_is_zero(leaf) for leaf in leaves):
            dense = [jnp.zeros(leaf.shape, leaf.dtype) if _is_zero(leaf) else leaf for leaf in leaves]
            db, dp = jax.tree.unflatten(treedef, dense)
            _, t_rest = jax.jvp(lambda b, p: reference(x, b, p), (body, params), (db, dp))
            t = t + t_rest
        return e, t

    energy.defjvp(_jvp, symbolic_zeros=True)
    return energy
