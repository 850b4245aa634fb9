"""Trial-point evaluation: energies that are undefined on part of configuration space.

The classic neo-Hookean energy is undefined where an element is inverted or flat (J ≤ 0); on a
state the solver *accepts* that is an error (raised from compiled code, never a NaN).  A
line search, however, evaluates trial points that it may reject: there an undefined energy must
read as +∞ (so the search backtracks), not abort the solve.  Solvers wrap those evaluations in
:func:`trial_points`; energies ask :func:`at_trial_point` while they are traced.

The flag is read at trace time (it selects which code is traced), so it works inside ``jit``,
``while_loop`` and ``vmap``: only the expressions traced inside the ``with`` block are unchecked.
"""

from __future__ import annotations

import contextlib
import threading

_state = threading.local()


@contextlib.contextmanager
def trial_points():
    """Within this block, traced energies return +∞ (and stresses NaN) where they are undefined,
    instead of raising: for line-search trial points that the solver may reject."""
    depth = getattr(_state, "depth", 0)
    _state.depth = depth + 1
    try:
        yield
    finally:
        _state.depth = depth


def at_trial_point() -> bool:
    """True while tracing inside :func:`trial_points`."""
    return getattr(_state, "depth", 0) > 0
