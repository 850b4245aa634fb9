r"""The inner linear solvers and CG preconditioners of the Newton solver, as small frozen objects.

Each class holds its own settings, checks them on construction and does its own work, so a new
linear solver or preconditioner is one new class (registered with :func:`register_linear_solver`
or :func:`register_preconditioner` under the name the scene files use)::

    Newton(linear=CG(precond=LaggedFactor(corotate=True), rtol=1e-6), rtol=1e-8)

Linear solvers (``K Δ = −R`` on the free DOFs, ``rtol`` relative residual):

* :class:`CG` — preconditioned conjugate gradients (:func:`~tissuejax.linalg.linear.cg`);
  ``matrix_free``: exact Hessian–vector products instead of the assembled tangent;
  ``forcing``: the Eisenstat–Walker inner tolerance η_k = clip(0.9 (‖R_k‖/‖R_{k−1}‖)², rtol, 0.1).
* :class:`SOR` — multicolour block successive over-relaxation with factor ``omega``.
* :class:`Direct` — a sparse LU of the assembled tangent (host factorisation).

Preconditioners of CG (P⁻¹ r):

* :class:`Identity` (``"none"``), :class:`Jacobi` (the diagonal), :class:`BlockJacobi` (the 3×3
  node blocks, default), :class:`AMG` (a smoothed-aggregation V-cycle; its hierarchy is built on
  the host before the solve);
* :class:`LaggedFactor` (``"lu"``) — a host LU of the tangent kept across Newton iterations (and
  steps), refactored when the previous CG solve needed more than ``refresh_iters`` iterations,
  applied corotated (``corotate``: P⁻¹ = R (LU)⁻¹ Rᵀ with the node rotations since the factor
  was built).  Its state (the factor handle) lives in the Newton loop.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, ClassVar

import jax.numpy as jnp

from ..linalg import linear, sparse

__all__ = [
    "LinearSolver",
    "CG",
    "SOR",
    "Direct",
    "Preconditioner",
    "Identity",
    "Jacobi",
    "BlockJacobi",
    "AMG",
    "LaggedFactor",
    "LINEAR_SOLVERS",
    "PRECONDITIONERS",
    "register_linear_solver",
    "register_preconditioner",
]


def _check(ok: bool, owner: str, message: str) -> None:
    if not ok:
        raise ValueError(f"{owner}: {message}")


# ----------------------------------------------------------------------------------------
# preconditioners
@dataclasses.dataclass(frozen=True)
class Preconditioner:
    """A CG preconditioner: ``make`` returns P⁻¹ as a function of the residual."""

    name: ClassVar[str] = ""
    #: True when the Newton driver must build an AMG hierarchy on the host first
    needs_amg: ClassVar[bool] = False
    #: True when the Newton loop manages a lagged factor for it (:class:`LaggedFactor`)
    lagged: ClassVar[bool] = False

    def make(self, pattern, values, amg=None, *, components: bool = False) -> Callable:
        """P⁻¹ from the assembled ``values`` on ``pattern`` ((N,3) vectors, or component-major
        (3,N) ones with ``components``)."""
        return linear.make_preconditioner(self.name, pattern, values, amg, components=components)

    def flat(self) -> dict[str, Any]:
        """The flat solver keys (``precond = ...``) of this preconditioner."""
        return {"precond": self.name}


@dataclasses.dataclass(frozen=True)
class Identity(Preconditioner):
    """No preconditioning."""

    name: ClassVar[str] = "none"


@dataclasses.dataclass(frozen=True)
class Jacobi(Preconditioner):
    """The inverse diagonal of the tangent."""

    name: ClassVar[str] = "jacobi"


@dataclasses.dataclass(frozen=True)
class BlockJacobi(Preconditioner):
    """The inverse 3×3 node blocks of the tangent (the default)."""

    name: ClassVar[str] = "block_jacobi"


@dataclasses.dataclass(frozen=True)
class AMG(Preconditioner):
    """A smoothed-aggregation algebraic multigrid V-cycle (:mod:`tissuejax.linalg.amg`); the
    hierarchy is set up on the host from the tangent at the start positions."""

    name: ClassVar[str] = "amg"
    needs_amg: ClassVar[bool] = True


@dataclasses.dataclass(frozen=True)
class LaggedFactor(Preconditioner):
    """A lagged host LU factor of the tangent: refactored when the previous CG solve needed more
    than ``refresh_iters`` iterations; ``corotate`` applies it rotated with the nodes."""

    name: ClassVar[str] = "lu"
    lagged: ClassVar[bool] = True
    refresh_iters: int = 20
    corotate: bool = True

    def __post_init__(self):
        _check(isinstance(self.refresh_iters, int) and self.refresh_iters >= 0, "LaggedFactor", f"refresh_iters must be >= 0 (refactor after a CG solve longer than this), got {self.refresh_iters!r}")
        _check(isinstance(self.corotate, bool), "LaggedFactor", f"corotate must be True or False, got {self.corotate!r}")

    def make(self, pattern, values, amg=None, *, components: bool = False) -> Callable:
        raise ValueError("the lagged LU preconditioner is managed by the Newton solver (linear.lu_factor / lu_preconditioner)")

    def flat(self) -> dict[str, Any]:
        return {"precond": "lu", "lu_refresh_iters": self.refresh_iters, "lu_corotate": self.corotate}


PRECONDITIONERS: dict[str, type[Preconditioner]] = {}


def register_preconditioner(cls: type[Preconditioner]) -> type[Preconditioner]:
    """Add a preconditioner class under ``cls.name`` (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, Preconditioner) and cls.name):
        raise TypeError("register_preconditioner takes a Preconditioner subclass with a name")
    PRECONDITIONERS[cls.name] = cls
    return cls


for _cls in (Identity, Jacobi, BlockJacobi, AMG, LaggedFactor):
    register_preconditioner(_cls)


# ----------------------------------------------------------------------------------------
# linear solvers
@dataclasses.dataclass(frozen=True)
class LinearSolver:
    """An inner linear solver of Newton: ``solve`` returns (Δ, CGInfo-like info)."""

    name: ClassVar[str] = ""
    #: needs the assembled tangent (False only for matrix-free CG)
    assembled: ClassVar[bool] = True
    rtol: float = 1e-6
    forcing: bool = False

    @property
    def maxiter(self) -> int:  # pragma: no cover - overridden
        return 1000

    def prepare(self, system, params, x, precond_amg: Callable | None = None) -> tuple[Any, Any]:
        """Host-side data the solve needs: (AMG hierarchy or None, SOR plan or None)."""
        return None, None

    def solve(self, system, values, matvec, b, amg, plan, rtol, P=None):
        """Δ with K Δ = b on the free DOFs to relative residual ``rtol``; every registered
        solver (:class:`CG`, :class:`SOR`, :class:`Direct`) defines it — this base is abstract."""
        raise NotImplementedError(f"{type(self).__name__} is a LinearSolver without a solve method; define solve() (see CG, SOR, Direct)")

    def flat(self) -> dict[str, Any]:
        """The flat solver keys (``linear = ...``, ``lin_rtol``, ...) of this solver."""
        return {"linear": self.name, "lin_rtol": self.rtol, "lin_maxiter": self.maxiter, "forcing": self.forcing}


@dataclasses.dataclass(frozen=True)
class CG(LinearSolver):
    """Preconditioned conjugate gradients: ``precond``, relative tolerance ``rtol``, at most
    ``maxiter`` iterations, Eisenstat–Walker ``forcing``, ``matrix_free`` products."""

    name: ClassVar[str] = "cg"
    precond: Preconditioner = BlockJacobi()
    maxiter: int = 1000
    matrix_free: bool = False

    def __post_init__(self):
        _check(isinstance(self.precond, Preconditioner), "CG", f"precond must be a Preconditioner (e.g. BlockJacobi(), LaggedFactor()), got {self.precond!r}")
        _check(0 < self.rtol, "CG", f"rtol must be > 0, got {self.rtol}")
        _check(isinstance(self.maxiter, int) and self.maxiter >= 1, "CG", f"maxiter must be >= 1, got {self.maxiter!r}")

    @property
    def assembled(self) -> bool:  # type: ignore[override]
        return not self.matrix_free

    def prepare(self, system, params, x, precond_amg=None):
        if not self.precond.needs_amg:
            return None, None
        import numpy as np

        from ..linalg import amg as amg_mod
        from . import system as sysm

        values = sparse.apply_dirichlet(system.pattern, sysm.hessian_values(system, params, x, project=True), system.fixed)
        return amg_mod.amg_setup(sparse.to_scipy(system.pattern, values), np.asarray(x), np.asarray(system.fixed)), None

    def solve(self, system, values, matvec, b, amg, plan, rtol, P=None):
        if P is None and isinstance(matvec, sparse.Operator):
            # assembled CG runs on component-major (3, N) vectors, where the block-DIA product
            # reads contiguous rows (slab, 405 nodes: 12.6 against 16.3 µs per CG iteration)
            Pc = self.precond.make(system.pattern, values, amg, components=True)
            u, info = linear.cg(matvec.components, b.T, None, Pc, rtol=rtol, maxiter=self.maxiter)
            return u.T, info
        # matrix-free CG has no assembled diagonal: it runs unpreconditioned
        if P is None and not self.matrix_free:
            P = self.precond.make(system.pattern, values, amg)
        return linear.cg(matvec, b, None, P, rtol=rtol, maxiter=self.maxiter)

    def flat(self) -> dict[str, Any]:
        return super().flat() | self.precond.flat() | {"operator": "matrix_free" if self.matrix_free else "assembled"}


@dataclasses.dataclass(frozen=True)
class SOR(LinearSolver):
    """Multicolour block SOR with relaxation ``omega`` ∈ (0, 2), at most ``max_sweeps`` sweeps."""

    name: ClassVar[str] = "sor"
    omega: float = 1.5
    max_sweeps: int = 1000

    def __post_init__(self):
        _check(0 < self.omega < 2, "SOR", f"SOR needs 0 < omega < 2, got {self.omega}")
        _check(0 < self.rtol, "SOR", f"rtol must be > 0, got {self.rtol}")
        _check(isinstance(self.max_sweeps, int) and self.max_sweeps >= 1, "SOR", f"max_sweeps must be >= 1, got {self.max_sweeps!r}")

    @property
    def maxiter(self) -> int:  # type: ignore[override]
        return self.max_sweeps

    def prepare(self, system, params, x, precond_amg=None):
        return None, linear.sor_plan(system.pattern)

    def solve(self, system, values, matvec, b, amg, plan, rtol, P=None):
        return linear.sor(system.pattern, values, plan, b, omega=self.omega, rtol=rtol, max_sweeps=self.max_sweeps)

    def flat(self) -> dict[str, Any]:
        return super().flat() | {"sor_omega": self.omega}


@dataclasses.dataclass(frozen=True)
class Direct(LinearSolver):
    """A sparse LU solve of the assembled tangent (host factorisation)."""

    name: ClassVar[str] = "direct"

    @property
    def maxiter(self) -> int:  # type: ignore[override]
        return 1000

    def solve(self, system, values, matvec, b, amg, plan, rtol, P=None):
        if isinstance(matvec, sparse.Operator) and matvec.extra:
            # contact adds couplings outside the assembled pattern (pairs found at each x): the
            # factorisation of the assembled part preconditions CG on the whole tangent, which
            # then converges in a few iterations (a direct solve of the pattern alone would drop
            # the coupling between the bodies and stall Newton)
            handle = linear.lu_factor(system.pattern, values)
            return linear.cg(matvec, b, None, linear.lu_preconditioner(handle), rtol=jnp.minimum(rtol, 1e-10), maxiter=self.maxiter)
        return linear.direct(system.pattern, values, b)

    def flat(self) -> dict[str, Any]:
        return {"linear": "direct"}


LINEAR_SOLVERS: dict[str, type[LinearSolver]] = {}


def register_linear_solver(cls: type[LinearSolver]) -> type[LinearSolver]:
    """Add a linear solver class under ``cls.name`` (usable as a decorator)."""
    if not (isinstance(cls, type) and issubclass(cls, LinearSolver) and cls.name):
        raise TypeError("register_linear_solver takes a LinearSolver subclass with a name")
    LINEAR_SOLVERS[cls.name] = cls
    return cls


for _cls in (CG, SOR, Direct):
    register_linear_solver(_cls)
del _cls
