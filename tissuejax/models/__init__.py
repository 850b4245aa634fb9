"""Energy models: each is a pure function ``energy(x, body, params) -> scalar`` [J].

* :mod:`.springs` — mass–spring networks (seed eqs. (1)–(3)), linear and nonlinear laws.
* :mod:`.fem` — P1 tetrahedral FEM: linear, StVK, corotational, neo-Hookean variants.
* :mod:`.external` — gravity and nodal forces as energy terms.
"""

from . import external, fem, springs

__all__ = ["external", "fem", "springs"]
