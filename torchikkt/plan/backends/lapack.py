"""The ``"scipy"`` backend (the default): LAPACK's banded Cholesky, one scene at a time."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch

from .base import LinearSolver, register_backend

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = ["ScipyBackend"]


class ScipyBackend(LinearSolver):
    """Banded Cholesky by LAPACK's ``?pbsv`` (through :mod:`scipy.linalg.lapack`; the routine
    behind :func:`scipy.linalg.cholesky_banded` and :func:`scipy.linalg.cho_solve_banded`), a
    loop over the batch.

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
        # LAPACK's ?pbsv directly (factor and solve in one call; what cholesky_banded and
        # cho_solve_banded do in two, without their Python-side checks: a tenth of a small
        # solve's time)
        (pbsv,) = scipy.linalg.get_lapack_funcs(("pbsv",), (ab,))
        for b in range(matrix.batch):
            _, z, info = pbsv(ab[b], rr[b][:, None], lower=1)
            if info == 0 and np.all(np.isfinite(z)):
                out[b] = z[:, 0]
                ok[b] = True
        z = torch.as_tensor(out, dtype=rhs.dtype, device=rhs.device).reshape(rhs.shape)
        return z, torch.as_tensor(ok, device=rhs.device)


register_backend(ScipyBackend.name, ScipyBackend)
