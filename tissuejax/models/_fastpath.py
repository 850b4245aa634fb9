"""Shared helper: an energy whose x-derivative takes a hand-written gradient path."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def with_fast_gradient(reference: Callable, gradient: Callable) -> jax.custom_jvp:
    """Wrap ``reference(x, body, params) -> J`` in a ``jax.custom_jvp`` whose tangent is
    ⟨gradient(x, body, params), dx⟩ plus the exact autodiff tangent in (body, params).
    ``jax.grad`` w.r.t. x then uses ``gradient``; ``jax.jvp`` of it gives exact HVPs."""
    energy = jax.custom_jvp(reference)

    @energy.defjvp
    def _jvp(primals, tangents):
        x, body, params = primals
        dx, dbody, dparams = tangents
        e = reference(x, body, params)
        t = jnp.sum(gradient(x, body, params) * dx)
        _, t_rest = jax.jvp(lambda b, p: reference(x, b, p), (body, params), (dbody, dparams))
        return e, t + t_rest

    return energy
