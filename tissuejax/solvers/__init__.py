"""Solvers: they see only a total energy (a :class:`~tissuejax.solvers.system.System`), a lumped
mass and constraints — never which model produced the energy.  The linear algebra they use
(block-sparse tangents, CG, SOR, preconditioners, host factorisations, AMG) is
:mod:`tissuejax.linalg`.

* :mod:`.options` — the inner solvers and preconditioners as small frozen objects (``CG``,
  ``SOR``, ``Direct``; ``BlockJacobi``, ``LaggedFactor``, ...), each a class of its own; composed
  into :class:`~tissuejax.solvers.newton.Newton`.
* :mod:`.system` — composition of energy terms, Dirichlet constraints, mass.
* :mod:`.static` — full and modified Newton–Raphson with line search and load stepping.
* :mod:`.dynamic` — implicit Euler (incremental potential; Baraff–Witkin one-iteration mode),
  explicit symplectic / forward Euler, stable time-step estimate, rollouts.
* :mod:`.ode` — diffrax integration of the same ODE.
"""
