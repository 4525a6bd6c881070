"""The ``"scipy"`` backend (the default): LAPACK's banded Cholesky, one scene at a time."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import scipy.linalg
import torch

from .base import LinearSolver, ShiftedBands, register_backend
from .host_band import HostBandFactor, cholesky_banded, from_host, host_band, to_host

if TYPE_CHECKING:  # the matrix type builds on the backends, not the reverse
    from ..banded import BlockBandedMatrix

__all__ = ["HostShiftedBands", "ScipyBackend"]


class ScipyBackend(LinearSolver):
    """Banded Cholesky by LAPACK's ``?pbsv`` (through :mod:`scipy.linalg.lapack`; the routine
    behind :func:`scipy.linalg.cholesky_banded` and :func:`scipy.linalg.cho_solve_banded`), a
    loop over the batch.

    On CPU 10-100x faster than the torch block loop for the batch sizes of single plans
    (``bench_banded_solve``); tensors on a GPU are copied to the host.
    """

    name = "scipy"

    host_shifts: ClassVar[bool] = True
    """Whether :meth:`shifted` solves and factorizes on the host itself
    (:class:`HostShiftedBands`). A subclass that defines its own ``solve`` or ``factorize``
    gets ``False`` (:meth:`__init_subclass__`): its shifted systems go through its methods
    (the generic :class:`~torchikkt.plan.backends.ShiftedBands`), every try one call."""

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        if "solve" in vars(cls) or "factorize" in vars(cls):
            cls.host_shifts = False

    def solve(
        self, matrix: BlockBandedMatrix, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return HostShiftedBands(self, matrix).solve(None, None, rhs)

    def shifted(self, matrix: BlockBandedMatrix) -> ShiftedBands:
        """The band on the host once (:class:`HostShiftedBands`), for several shifted solves
        and factorizations by ``?pbsv`` / ``?pbtrf`` (see :attr:`host_shifts`)."""
        if self.host_shifts:
            return HostShiftedBands(self, matrix)
        return ShiftedBands(self, matrix)


class HostShiftedBands(ShiftedBands):
    """:class:`~torchikkt.plan.backends.ShiftedBands` on the host: the band in LAPACK storage
    once (numpy), each solve a ``?pbsv`` per scene of a copy with the shift on its diagonal,
    each :meth:`factor` a ``?pbtrf`` of one
    (:class:`~torchikkt.plan.backends.host_band.HostBandFactor`).

    The shifted entries are those of :meth:`~torchikkt.plan.banded.BlockBandedMatrix.
    add_diagonal` (the same sums), so the solves are those of the generic form, without a
    copy and a gather of the band per try of a damping search.
    """

    def __init__(self, backend: LinearSolver, matrix: BlockBandedMatrix) -> None:
        super().__init__(backend, matrix)
        self.ab = host_band(matrix)  # (B, L + 1, T n), the band's dtype
        # LAPACK's ?pbsv directly (factor and solve in one call; what cholesky_banded and
        # cho_solve_banded do in two, without their Python-side checks: a tenth of a small
        # solve's time)
        (self.pbsv,) = scipy.linalg.get_lapack_funcs(("pbsv",), (self.ab,))

    def solve(
        self, rows: torch.Tensor | None, shift: torch.Tensor | None, rhs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        count = rhs.shape[0]
        which = range(count) if rows is None else rows.tolist()
        shifts = None if shift is None else to_host(shift).astype(self.ab.dtype)
        rr = to_host(rhs).reshape(count, -1)
        out = np.zeros_like(rr)
        ok = np.zeros(count, dtype=bool)
        for i, b in enumerate(which):
            ab = self.ab[b]
            if shifts is not None:
                ab = ab.copy()
                ab[0] += shifts[i]
            _, z, info = self.pbsv(ab, rr[i][:, None], lower=1)
            if info == 0 and np.all(np.isfinite(z)):
                out[i] = z[:, 0]
                ok[i] = True
        z_out = from_host(out, rhs).reshape(rhs.shape)
        return z_out, from_host(ok, rhs, torch.bool)

    def factor(self, row: int, shift: float = 0.0) -> HostBandFactor | None:
        ab = self.ab[row]
        if shift != 0.0:  # in the band's dtype, as add_diagonal adds it
            ab = ab.copy()
            ab[0] += np.asarray(shift, dtype=ab.dtype)
        chol = cholesky_banded(ab.astype(np.float64))
        if chol is None or not np.all(np.isfinite(chol)):
            return None
        return HostBandFactor(chol)


register_backend(ScipyBackend.name, ScipyBackend)
