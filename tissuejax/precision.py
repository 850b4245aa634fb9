"""Floating-point precision: tissuejax's float64 switch and the checks of code that needs it.

JAX computes in float32 unless ``jax_enable_x64`` is on.  Verification, parameter
identification and the studies need float64; the real-time paths can run in float32 (build
the bodies with ``dtype=jnp.float32``).  :func:`enable_x64` switches float64 on for the
process (as ``JAX_ENABLE_X64=1`` in the environment does); the ``tissuejax`` command calls it
unless ``TISSUEJAX_X64=0``.  :func:`require_x64` is what float64-only code calls: with
float64 off it raises :class:`~tissuejax.errors.PrecisionError` naming the fix, instead of
silently computing in float32.
"""

from __future__ import annotations

import os

import jax

from .errors import PrecisionError

__all__ = ["enable_x64", "x64_enabled", "require_x64", "cli_wants_x64"]


def enable_x64(enable: bool = True) -> None:
    """Switch JAX's float64 mode on (or off) for this process.  Call it before creating the
    arrays it should apply to (arrays made earlier keep their dtype)."""
    jax.config.update("jax_enable_x64", bool(enable))


def x64_enabled() -> bool:
    """True when JAX computes in float64 by default (``jax_enable_x64``)."""
    return bool(jax.config.jax_enable_x64)


def require_x64(what: str) -> None:
    """Raise :class:`~tissuejax.errors.PrecisionError` when float64 is off; ``what`` names the
    computation that needs it (e.g. ``"parameter identification"``)."""
    if not x64_enabled():
        raise PrecisionError(f"{what} needs float64, but JAX runs in float32: call tissuejax.enable_x64() before building it (or set JAX_ENABLE_X64=1 in the environment)")


def cli_wants_x64() -> bool:
    """The ``tissuejax`` command's choice: float64 unless the environment sets ``TISSUEJAX_X64=0``."""
    return os.environ.get("TISSUEJAX_X64", "1").strip().lower() not in ("0", "false", "no", "off")
