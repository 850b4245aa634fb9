"""External loads as energy terms, so a total energy is a plain sum of terms.

* gravity:       E_g(x) = −Σ_i m_i g·x_i            [J]   (force m_i g on node i)
* nodal forces:  E_f(x) = −Σ_i f_i·(x_i − X_i)       [J]   (constant force f_i [N] on node i)
* total:         :func:`total_energy` sums (energy_fn, body, params) terms and loads.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp

__all__ = ["GRAVITY", "gravity_energy", "nodal_force_energy", "total_energy"]

GRAVITY = (0.0, 0.0, -9.81)
"""Standard gravity along −z [m/s²] (SPEC §0.4)."""


def gravity_energy(x, mass, g=GRAVITY) -> jax.Array:
    """Potential energy of nodal masses ``mass`` (N,) or scalar [kg] in a uniform field ``g`` (3,)
    [m/s²]: E = −Σ m_i g·x_i [J]; −∂E/∂x_i = m_i g."""
    g = jnp.asarray(g, x.dtype)
    m = jnp.broadcast_to(jnp.asarray(mass, x.dtype), x.shape[:1])
    return -jnp.sum(m[:, None] * g[None, :] * x)


def nodal_force_energy(x, forces, rest=None) -> jax.Array:
    """Work potential of constant nodal forces ``forces`` (N,3) [N]: E = −Σ f_i·(x_i − X_i);
    −∂E/∂x = f.  ``rest`` (N,3) only shifts the constant (E = 0 at rest)."""
    f = jnp.asarray(forces, x.dtype)
    if f.shape != x.shape:
        raise ValueError(f"nodal forces have shape {f.shape}; expected {x.shape} (one 3-vector in newtons per node)")
    u = x if rest is None else x - rest
    return -jnp.sum(f * u)


def total_energy(terms: Sequence[tuple[Callable, object, object]]) -> Callable:
    """Compose ``[(energy_fn, body, params), ...]`` into ``E(x) = Σ energy_fn(x, body, params)``.

    Bodies and params are closed over; for gradients with respect to parameters build the
    sum inside your own function instead."""

    def E(x):
        return sum(fn(x, b, p) for fn, b, p in terms)

    return E
