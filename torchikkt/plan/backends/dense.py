"""The ``"dense"`` backend: dense Cholesky of the whole matrix (a reference for tests)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from .base import LinearSolver, register_backend

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = ["DenseBackend", "DenseBandFactor"]


class DenseBackend(LinearSolver):
    """:func:`torch.linalg.cholesky_ex` of the dense ``(T n, T n)`` matrices; tests only."""

    name = "dense"

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        chol, info = torch.linalg.cholesky_ex(matrix.to_dense())
        ok = info == 0
        safe = torch.where(ok[:, None, None], chol, torch.eye(chol.shape[-1]).to(chol))
        z = torch.cholesky_solve(rhs.reshape(matrix.batch, -1, 1), safe).reshape(rhs.shape)
        z = torch.where(ok[:, None, None], z, torch.zeros_like(z))
        return z, ok & torch.isfinite(z).flatten(1).all(1)

    def factorize(self, matrix: BlockBandedMatrix) -> DenseBandFactor | None:
        """The dense Cholesky factor of the one matrix (``None`` where it fails)."""
        chol, info = torch.linalg.cholesky_ex(matrix.to_dense()[0])
        if int(info) != 0 or not bool(torch.isfinite(chol).all()):
            return None
        return DenseBandFactor(chol)


class DenseBandFactor:
    """A dense Cholesky factor (a :class:`~torchikkt.plan.backends.BandFactor`)."""

    def __init__(self, chol: torch.Tensor) -> None:
        self.chol = chol

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``H⁻¹ rhs`` for ``rhs (T n, k)``."""
        return torch.cholesky_solve(rhs.to(self.chol), self.chol).to(rhs)


register_backend(DenseBackend.name, DenseBackend)
