"""Linear algebra below the solvers: 3×3 block-sparse matrices and the inner linear solves.

It sees matrices and vectors only — never a model, a :class:`~tissuejax.solvers.system.System`
or a solver option — and imports nothing of the package but :mod:`tissuejax.math`.

* :mod:`.sparse` — the 3×3 block pattern (:class:`~tissuejax.linalg.sparse.BlockPattern`) and
  the assembly of element Hessian blocks into it, block matvec, Dirichlet rows, SciPy export,
  node colouring, and :func:`~tissuejax.linalg.sparse.operator` (the tangent in a ``BlockOp``
  product format).
* :mod:`.linear` — preconditioned CG with negative-curvature truncation, multicolour block SOR,
  Jacobi / block-Jacobi preconditioners, host factorisations (banded Cholesky, SuperLU: direct
  solves and the lagged, corotated ``"lu"`` preconditioner).
* :mod:`.amg` — smoothed-aggregation algebraic multigrid for elasticity (host set-up, jittable
  V-cycle) and the ``BlockOp`` product formats (block-DIA, sliced block-ELL).

The submodules are imported on use (``from tissuejax.linalg import sparse``); this file imports
none of them.
"""
