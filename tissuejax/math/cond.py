r"""Conditional evaluation that stays lazy under ``jax.vmap``.

:func:`lazy_cond` runs an expensive branch only when some member of a batch asks for it: the
polar rotation's fallback (:mod:`tissuejax.math.polar`), the solvers' refresh, factorisation
and line-search branches (:mod:`tissuejax.solvers`).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["lazy_cond"]


def lazy_cond(pred: Any, fn: Callable[[], Any], default: Any, *, batched: str = "cond") -> Any:
    r"""``fn()`` if ``pred`` else ``default`` (same PyTree), evaluated lazily even under ``vmap``.

    ``lax.cond`` with a batched predicate becomes a ``select`` under ``jax.vmap``: both branches
    run for every member.  Here the batching rule is our own (``jax.custom_batching``): under
    ``vmap`` it is one unbatched ``lax.cond`` on *any* member's predicate, whose taken branch
    runs the vmapped ``fn`` and keeps ``default`` for the members that did not ask.  Unbatched it
    is ``lax.cond``.

    ``batched="select"`` keeps ``lax.cond``'s vmap behaviour instead (the vmapped branch for
    every member, then a select), for a cheap branch that nearly every member takes (CG's skip
    of its last preconditioner application, where a conditional in every batched iteration
    costs more than it saves).

    Not differentiable through the branch: for code whose derivatives are attached elsewhere
    (the solvers' implicit derivatives; the primal of the polar rotation's ``custom_jvp``).
    Raises ``ValueError`` for another ``batched`` and ``TypeError`` when ``fn()`` and
    ``default`` differ in structure."""
    # Not a while_loop of zero or one trip: XLA's loop-invariant code motion hoists such a
    # closure (all its operands are loop invariant) out of an enclosing batched loop, so it ran
    # unconditionally (tests/test_solvers.py::test_lazy_cond_branch_is_not_hoisted_out_of_its_loop).
    if batched not in ("cond", "select"):
        raise ValueError(f"lazy_cond: batched must be 'cond' or 'select', got {batched!r}")
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)()
    out_tree = jax.tree.structure(out_shape)
    default_flat, default_tree = jax.tree.flatten(default)
    if default_tree != out_tree:
        raise TypeError(f"lazy_cond: fn() returns {out_tree}, the default is {default_tree}")

    def run(consts):
        return jax.core.eval_jaxpr(closed.jaxpr, consts)

    @jax.custom_batching.custom_vmap
    def cond(p, d, consts):
        return jax.lax.cond(p, lambda: run(consts), lambda: list(d))

    @cond.def_vmap
    def _rule(axis_size, in_batched, p, d, consts):
        p_b, d_b, c_b = in_batched

        def full(a, batched):
            return a if batched else jnp.broadcast_to(a, (axis_size,) + jnp.shape(a))

        d_full = [full(a, b) for a, b in zip(d, d_b)]
        axes = ([0 if b else None for b in c_b],)
        if not p_b:  # one predicate for every member: a plain cond of the vmapped branch
            taken = lambda: jax.vmap(run, in_axes=axes, axis_size=axis_size)(consts)  # noqa: E731
            return jax.lax.cond(p, taken, lambda: d_full), [True] * len(d)

        def taken():
            out = jax.vmap(run, in_axes=axes, axis_size=axis_size)(consts)
            return [jnp.where(p.reshape((axis_size,) + (1,) * (o.ndim - 1)), o, a) for o, a in zip(out, d_full)]

        if batched == "select":
            return taken(), [True] * len(d)
        return jax.lax.cond(jnp.any(p), taken, lambda: d_full), [True] * len(d)

    out = cond(jnp.asarray(pred, bool), default_flat, list(closed.consts))
    return jax.tree.unflatten(out_tree, out)
