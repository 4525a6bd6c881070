"""The ``"scipy"`` backend (the default): LAPACK's banded Cholesky, one scene at a time."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

from ..banded import BlockBandedMatrix
from .base import LinearSolver, register_backend

__all__ = ["ScipyBackend"]


class ScipyBackend(LinearSolver):
    """Banded Cholesky by :func:`scipy.linalg.cholesky_banded`, a loop over the batch.

    On CPU 10-100x faster than the torch block loop for the batch sizes of single plans
    (``bench_banded_solve``); tensors on a GPU are copied to the host.
    """

    name = "scipy"

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        ab = matrix.to_lapack().detach().cpu().numpy()
        rr = rhs.detach().cpu().numpy().reshape(matrix.batch, -1)
        out = np.zeros_like(rr)
        ok = np.zeros(matrix.batch, dtype=bool)
        for b in range(matrix.batch):
            try:
                cb = scipy.linalg.cholesky_banded(ab[b], lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                continue
            z = scipy.linalg.cho_solve_banded((cb, True), rr[b], check_finite=False)
            if np.all(np.isfinite(z)):
                out[b] = z
                ok[b] = True
        z = torch.as_tensor(out, dtype=rhs.dtype, device=rhs.device).reshape(rhs.shape)
        return z, torch.as_tensor(ok, device=rhs.device)


register_backend(ScipyBackend.name, ScipyBackend)
