"""The interface of the planner's linear-algebra backends, and their registry.

A backend owns the factorizations and solves of :func:`~torchikkt.plan.plan`:

* :meth:`LinearSolver.solve`: batched symmetric positive definite block-banded systems
  ``H z = r`` (the damped Gauss-Newton / Newton steps of the augmented-Lagrangian inner loop),
* :meth:`LinearSolver.kkt_step`: the equality-constrained KKT systems of the polish,
  ``[H Aᵀ; A 0] (dx, ν) = -(∇f, c)``, with ``ν ≥ 0`` kept on inequality rows,
* :meth:`LinearSolver.factorize`: one Cholesky factor of a block-banded matrix, reused for
  many right-hand sides (:class:`BandFactor`; the convex-QP path, :mod:`torchikkt.plan.convex`,
  factorizes its ``Ĥ`` once per planner),
* :meth:`LinearSolver.shifted`: the matrices of a batch made ready for several solves of
  ``(H_b + δ_b I) z = r`` on any subset of the scenes (:class:`ShiftedBands`; the damping
  searches of the inner loop, :mod:`torchikkt.plan.steps`, try several ``δ`` on one matrix).

A new backend (a GPU or a sparse one) is one subclass in one file, registered with
:func:`register_backend`; :func:`get_backend` turns a name (``PlanOptions.backend``) or an
instance into a backend, so a test passes an instance instead of patching module constants.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, ClassVar, Protocol

import torch

from ...errors import ConfigError
from .host_band import HostBandFactor
from .kkt_host import host_kkt_step
from .kkt_system import KKTStep, KKTSystem

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = [
    "BandFactor",
    "KKTStep",
    "KKTSystem",
    "LinearSolver",
    "ShiftedBands",
    "backend_names",
    "get_backend",
    "register_backend",
]


class BandFactor(Protocol):
    """A Cholesky factorization of one symmetric positive definite block-banded matrix."""

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``H⁻¹ rhs`` for ``rhs (T n, k)`` (float64 on the host; the result likewise)."""
        ...


class ShiftedBands:
    """Solves of ``(H_b + δ_b I) z = r`` for some of the matrices ``H_b`` of one batch.

    The generic form (:meth:`LinearSolver.shifted`'s default): each :meth:`solve` copies the
    rows' bands, adds the shifts and calls the backend's :meth:`LinearSolver.solve`. A backend
    may return its own (the ``"scipy"`` one moves the band to the host once, see
    :class:`~torchikkt.plan.backends.host_band.HostShiftedBands`); the results must be those
    of this one.

    Args:
        backend: solves the shifted matrices.
        matrix: the ``B`` matrices (not modified).
    """

    def __init__(self, backend: LinearSolver, matrix: BlockBandedMatrix) -> None:
        self.backend = backend
        self.matrix = matrix

    def solve(
        self, rows: torch.Tensor | None, shift: torch.Tensor | None, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve ``(H_b + δ_b I) z = r`` for the scenes ``rows``.

        Args:
            rows: ``(C,)`` indices into the batch (``None``: all ``B``).
            shift: ``(C,)`` the ``δ_b`` (``None``: no shift).
            rhs: ``(C, T, n)``.

        Returns:
            ``z (C, T, n)`` and ``ok (C,)``, as :meth:`LinearSolver.solve`.
        """
        trial = self.matrix.clone() if rows is None else self.matrix.select(rows)
        if shift is not None:
            trial.add_diagonal(shift)
        return self.backend.solve(trial, rhs)

    def factor(self, row: int, shift: float = 0.0) -> BandFactor | None:
        """The backend's :meth:`LinearSolver.factorize` of ``H_row + shift I``.

        For the inertia searches that factorize one scene at several shifts (the interior
        method's), the matrix prepared once.

        Returns:
            The factor, or ``None`` where the shifted matrix is not positive definite.
        """
        one = self.matrix.select(torch.tensor([row], device=self.matrix.data.device))
        if shift != 0.0:
            one.add_diagonal(shift)
        return self.backend.factorize(one)


class LinearSolver:
    """Base class of the planner's linear-algebra backends.

    Subclasses implement :meth:`solve`; :meth:`kkt_step` defaults to a per-scene host
    implementation (banded Cholesky with a dense Schur complement, damped where the
    Hessian stays indefinite, sparse LU as fallback; see
    :mod:`torchikkt.plan.backends.kkt_host`) and :meth:`factorize` to LAPACK's banded
    Cholesky on the host, which every backend may override.

    Attributes:
        name: the registry name.
        schur_max_rows: most working-set rows for which the default :meth:`kkt_step` uses the
            dense Schur complement (beyond it, and where that fails, a sparse LU of the whole
            KKT matrix).
    """

    name: ClassVar[str] = ""

    def __init__(self, *, schur_max_rows: int = 400) -> None:
        self.schur_max_rows = int(schur_max_rows)

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve ``H z = rhs`` per matrix by a Cholesky factorization.

        Args:
            matrix: ``B`` symmetric block-banded matrices.
            rhs: ``(B, T, n)``.

        Returns:
            ``z (B, T, n)`` and ``ok (B,)`` bool: ``False`` where the matrix is not
            (numerically) positive definite; ``z`` is zero there.
        """
        raise NotImplementedError

    def kkt_step(self, system: KKTSystem) -> KKTStep:
        """Solve the polish's KKT systems ``H dx + Aᵀ ν = -∇f``, ``A dx = -c``.

        ``A`` stacks the equality rows and the active inequality rows; ``ν ≥ 0`` is kept on
        the inequality rows (rows whose multiplier would turn negative are released from the
        working set with ``ν = 0``).
        """
        return host_kkt_step(system, self.schur_max_rows)

    def shifted(self, matrix: BlockBandedMatrix) -> ShiftedBands:
        """``matrix`` made ready for solves with diagonal shifts on any of its scenes.

        The default copies the scenes' bands per solve and calls :meth:`solve`
        (:class:`ShiftedBands`); a backend overrides it where the matrix can be prepared once
        (moved to the host, say) for the several tries of a damping search.
        """
        return ShiftedBands(self, matrix)

    def factorize(self, matrix: BlockBandedMatrix) -> BandFactor | None:
        """A Cholesky factor of ``matrix`` (batch 1, float64 on the host) for many solves.

        The default is LAPACK's banded Cholesky (``?pbtrf``, solved by ``?pbtrs``; see
        :class:`~torchikkt.plan.backends.host_band.HostBandFactor`).

        Returns:
            The factor, or ``None`` where the matrix is not (numerically) positive definite.
        """
        return HostBandFactor.create(matrix)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


_REGISTRY: dict[str, Callable[[], LinearSolver]] = {}
_ALIASES = {"auto": "scipy"}
"""``"auto"`` is LAPACK's banded Cholesky: on CPU 10-100x faster than the torch loop for the
batch sizes of single plans (see ``bench_banded_solve``)."""


def register_backend(name: str, factory: Callable[[], LinearSolver]) -> None:
    """Register a backend under ``name`` (a :class:`LinearSolver` subclass or a factory)."""
    if not name or name in _ALIASES:
        raise ConfigError(f"cannot register a planner backend named {name!r}")
    _REGISTRY[name] = factory


def backend_names() -> tuple[str, ...]:
    """The accepted values of ``PlanOptions.backend``: ``"auto"`` and the registered names."""
    return ("auto", *_REGISTRY)


def get_backend(spec: str | LinearSolver) -> LinearSolver:
    """A backend from a registered name (or ``"auto"``), or ``spec`` itself if an instance.

    Raises:
        ConfigError: for an unknown name (the message lists the known ones).
    """
    if isinstance(spec, LinearSolver):
        return spec
    name = _ALIASES.get(spec, spec) if isinstance(spec, str) else spec
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ConfigError(
            f"unknown planner backend {spec!r}; known backends: {list(backend_names())} "
            "(or pass a LinearSolver instance)"
        )
    return _REGISTRY[name]()
