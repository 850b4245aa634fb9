r"""Ray–tool intersection for long-element contact (SPEC §4.5).

The free end of LE i moves on the line p(s) = p⁰ + s u (s = ΔL, u outward).  A rigid tool
occupies the parameter interval (s_lo, s_hi) of that line; the end penetrates when
s_lo < ΔL < s_hi (it lies inside the tool), and contact imposes ΔL = s_lo, the point where the
end would enter the tool moving outward (SPEC: "the smaller root s₁").  An element whose column
the tool crosses away from its free end (s_hi ≤ ΔL, e.g. a lateral element under an indenter, or
the far side of the body) is not in contact: only free ends touch the tool.  (An end that would
pass right through a thin tool in one solve, ΔL ≥ s_hi, is therefore missed; move tools in steps
smaller than their thickness.)

* :class:`~tissuejax.tools.Sphere` (centre o, radius r): ‖p⁰ + s u − o‖ = r, β = u·(p⁰ − o),
  γ = ‖p⁰ − o‖² − r², s = −β ∓ √(β² − γ) (no hit when β² < γ).
* :class:`~tissuejax.tools.Plane` (point q, normal n, solid where n·(x − q) < 0): g(s) = g₀ + s n·u;
  when n·u < 0 the solid is s > −g₀/(n·u) (s_hi = ∞); when n·u ≥ 0 the end moves out of the
  solid and never enters it (no hit).
* :class:`~tissuejax.tools.FlatPunch` (face centre c, axis a, radius R, height H; solid −H ≤
  (x − c)·a ≤ 0, radial distance ≤ R): intersection of the axial slab interval and the radial
  quadratic interval.
* :class:`~tissuejax.tools.BoxPunch`: the slab method over its three axes.

All functions are pure JAX (jit/grad/vmap; derivatives of s_lo w.r.t. the tool pose and size are
those of the active branch).  :class:`~tissuejax.tools.Capsule` is not supported (error).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import tools as ttools
from .geometry import LEMError

__all__ = ["ray_interval", "SUPPORTED_TOOLS"]

SUPPORTED_TOOLS = (ttools.Sphere, ttools.Plane, ttools.FlatPunch, ttools.BoxPunch)
_BIG = 1e30


def _sqrt_pos(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _slab(p, u, lo, hi):
    """Interval of s with lo ≤ p + s u ≤ hi (p, u (...,)); (+BIG, −BIG) when empty."""
    small = jnp.abs(u) < 1e-14
    us = jnp.where(small, 1.0, u)
    t1, t2 = (lo - p) / us, (hi - p) / us
    a, b = jnp.minimum(t1, t2), jnp.maximum(t1, t2)
    inside = (p >= lo) & (p <= hi)
    a = jnp.where(small, jnp.where(inside, -_BIG, _BIG), a)
    b = jnp.where(small, jnp.where(inside, _BIG, -_BIG), b)
    return a, b


def _sphere(tool, p, u):
    o = tool.center.astype(p.dtype)
    r = tool.radius.astype(p.dtype)
    d = p - o
    beta = jnp.sum(u * d, -1)
    gamma = jnp.sum(d * d, -1) - r * r
    disc = beta * beta - gamma
    q = _sqrt_pos(disc)
    return -beta - q, -beta + q, disc > 0


def _plane(tool, p, u):
    n = tool.normal.astype(p.dtype)
    n = n / jnp.linalg.norm(n)
    g0 = jnp.sum((p - tool.point.astype(p.dtype)) * n, -1)
    nu = jnp.sum(u * n, -1)
    hit = nu < -1e-14
    s = -g0 / jnp.where(hit, nu, -1.0)
    return s, jnp.full_like(s, _BIG), hit


def _punch(tool, p, u):
    a = tool.axis.astype(p.dtype)
    a = a / jnp.linalg.norm(a)
    c = tool.center.astype(p.dtype)
    R = tool.radius.astype(p.dtype)
    H = tool.height.astype(p.dtype)
    rel = p - c
    za, ua = jnp.sum(rel * a, -1), jnp.sum(u * a, -1)
    s1, s2 = _slab(za, ua, -H, jnp.zeros_like(H))
    rr = rel - za[..., None] * a  # radial parts
    ur = u - ua[..., None] * a
    A2 = jnp.sum(ur * ur, -1)
    B = jnp.sum(rr * ur, -1)
    C = jnp.sum(rr * rr, -1) - R * R
    par = A2 < 1e-14
    A2s = jnp.where(par, 1.0, A2)
    disc = B * B - A2 * C
    q = _sqrt_pos(disc)
    r1 = jnp.where(par, jnp.where(C <= 0, -_BIG, _BIG), (-B - q) / A2s)
    r2 = jnp.where(par, jnp.where(C <= 0, _BIG, -_BIG), (-B + q) / A2s)
    r_ok = jnp.where(par, C <= 0, disc > 0)
    lo, hi = jnp.maximum(s1, r1), jnp.minimum(s2, r2)
    return lo, hi, r_ok & (lo < hi)


def _box(tool, p, u):
    Ax = tool.axes.astype(p.dtype)
    h = tool.half_extents.astype(p.dtype)
    rel = jnp.einsum("...j,kj->...k", p - tool.center.astype(p.dtype), Ax)
    ul = jnp.einsum("...j,kj->...k", u, Ax)
    lo, hi = _slab(rel, ul, -h, h)
    lo, hi = jnp.max(lo, -1), jnp.min(hi, -1)
    return lo, hi, lo < hi


def ray_interval(tool, p, u, length):
    """Tool interval along each element's end path: (s_lo, s_hi, hit) for p⁰ = ``p`` (n,3) [m],
    u (n,3) and rest length L = ``length`` (n,) [m].  ``hit`` is False where the line misses the
    tool or the tool lies behind the fixed end (s_hi ≤ −L); s_lo is then +BIG."""
    if isinstance(tool, ttools.Sphere):
        lo, hi, hit = _sphere(tool, p, u)
    elif isinstance(tool, ttools.Plane):
        lo, hi, hit = _plane(tool, p, u)
    elif isinstance(tool, ttools.FlatPunch):
        lo, hi, hit = _punch(tool, p, u)
    elif isinstance(tool, ttools.BoxPunch):
        lo, hi, hit = _box(tool, p, u)
    else:
        raise LEMError(f"LEM contact supports the tools {', '.join(t.__name__ for t in SUPPORTED_TOOLS)}, got {type(tool).__name__}; approximate a capsule tip by a Sphere")
    hit = hit & (hi > -length)
    lo = jnp.where(hit, lo, _BIG)
    return lo, hi, hit


ray_interval_jit = jax.jit(ray_interval)
