"""Shared pytest configuration: float64 everywhere (enabled at import, before any test module
builds arrays) and the working tree first on sys.path."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
