"""LAPACK's banded factorizations on the host, and in-place updates of a band (numpy).

The host-side building blocks of the linear-algebra backends: the banded Cholesky factor and
its solve (``?pbtrf`` / ``?pbtrs``), the banded LU of a symmetric indefinite band
(``?gbsv``), a Gram update of a band in LAPACK storage, the band of a
:class:`~torchikkt.plan.banded.BlockBandedMatrix` on the host, and :class:`HostBandFactor`,
the default :meth:`~torchikkt.plan.backends.LinearSolver.factorize`. Arrays are float64 in
LAPACK lower band storage ``ab[i - j, j] = H[i, j]``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
import torch

from ..band_layout import host_lapack_gather
from ..caches import BoundedCache

if TYPE_CHECKING:
    from ..banded import BlockBandedMatrix

__all__ = [
    "GBSV",
    "PBTRF",
    "PBTRS",
    "POTRF",
    "POTRS",
    "HostBandFactor",
    "band_add_gram",
    "band_gram_layout",
    "band_lu_solve",
    "cho_solve_banded",
    "cholesky_banded",
    "host_band",
]


def band_add_gram(ab: np.ndarray, rows: np.ndarray, scale: float) -> None:
    """``ab += scale · rowsᵀ rows`` in LAPACK lower band storage, in place.

    Only the columns some row touches enter (the rows are sparse in fact: one window each), so
    the product is ``|S| × |S|`` for the union ``S`` of their supports; pairs of columns farther
    apart than the band are exactly zero there (no row, being one window, spans them).
    """
    if rows.shape[0] == 0:
        return
    cols = np.nonzero(np.any(rows != 0, axis=0))[0]
    if cols.size == 0:
        return
    sub = rows[:, cols]
    gram = scale * (sub.T @ sub)
    diag, col, flat = band_gram_layout(cols, ab.shape[0])
    ab[diag, col] += gram.ravel()[flat]


_BAND_LAYOUTS: BoundedCache[tuple[np.ndarray, np.ndarray, np.ndarray]] = BoundedCache(256)
"""The layouts of :func:`band_gram_layout` (cleared by :func:`torchikkt.plan.clear_caches`)."""


def band_gram_layout(cols: np.ndarray, nb: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the lower band entries of a Gram over columns ``cols`` go in band storage.

    Returns ``(diag, col, flat)``: entry ``flat`` of the raveled ``|S| × |S|`` Gram is
    ``ab[diag, col]`` (pairs ``p ≥ q`` at most ``nb - 1`` apart, in row-major order of the
    Gram). Cached by ``(nb, cols)``: the polish meets the same few supports (all columns, or
    those of the same released rows) sweep after sweep.
    """
    key = (nb, cols.tobytes())
    got = _BAND_LAYOUTS.get(key)
    if got is None:
        p, q = np.meshgrid(cols, cols, indexing="ij")
        dist = p - q
        keep = (dist >= 0) & (dist < nb)
        got = (dist[keep], q[keep], np.flatnonzero(keep))
        _BAND_LAYOUTS.put(key, got)
    return got


def to_host(t: torch.Tensor) -> np.ndarray:
    """``t`` as a numpy array (a view where ``t`` is on the CPU outside autograd, as the
    planner's tensors are: no detach and no device copy dispatched per call)."""
    if t.is_cpu and not t.requires_grad:
        return t.numpy()
    return t.detach().cpu().numpy()


def from_host(a: np.ndarray, like: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """The array ``a`` as a tensor on ``like``'s device in ``dtype`` (default ``like``'s), sharing
    ``a``'s memory where that is the CPU and the dtypes agree (as ``torch.as_tensor`` does)."""
    out = torch.from_numpy(a)
    dtype = like.dtype if dtype is None else dtype
    if out.dtype == dtype and like.is_cpu:
        return out
    return out.to(device=like.device, dtype=dtype)


PBTRF, PBTRS, GBSV, POTRF, POTRS = scipy.linalg.lapack.get_lapack_funcs(
    ("pbtrf", "pbtrs", "gbsv", "potrf", "potrs"), dtype=np.float64
)
"""LAPACK routines called directly (the scipy wrappers' checks cost more than these small
factorizations on the polish's systems)."""


def cholesky_banded(ab: np.ndarray) -> np.ndarray | None:
    """Lower banded Cholesky factor of ``ab`` (LAPACK ``?pbtrf``), ``None`` if not definite."""
    chol, info = PBTRF(ab, lower=1)
    return chol if info == 0 else None


def cho_solve_banded(chol: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``Ĥ⁻¹ rhs`` from the lower banded Cholesky factor (LAPACK ``?pbtrs``)."""
    sol, info = PBTRS(chol, rhs, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"pbtrs failed (info {info})")
    return sol


def band_lu_solve(ab: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``Ĥ⁻¹ rhs`` for a symmetric (possibly indefinite) band given in LAPACK lower storage.

    A banded LU with partial pivoting (LAPACK ``?gbsv``) of the full band, which is built from
    the lower one (``ab[d, j] = Ĥ[j + d, j]``) in ``?gbsv``'s storage (``low`` extra rows on top
    for the fill-in of the pivoting).

    Raises:
        numpy.linalg.LinAlgError: ``Ĥ`` is singular.
    """
    nb, big_n = ab.shape
    low = nb - 1
    full = np.zeros((3 * low + 1, big_n))
    full[2 * low :] = ab
    for d in range(1, nb):
        full[2 * low - d, d:] = ab[d, : big_n - d]
    _, _, sol, info = GBSV(low, low, full, rhs, overwrite_ab=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"gbsv failed (info {info})")
    return sol


def host_band(hess: BlockBandedMatrix) -> np.ndarray:
    """:meth:`BlockBandedMatrix.to_lapack` of ``hess`` on the host, ``(B, L + 1, T n)``: the
    same gather by numpy's ``take`` (several times faster than torch's on the polish's
    small bands)."""
    gather = host_lapack_gather(hess.horizon, hess.order, hess.n, hess.bandwidth)
    b = hess.batch
    flat = to_host(hess.data).reshape(b, -1)
    padded = np.concatenate([flat, np.zeros((b, 1), dtype=flat.dtype)], axis=1)
    return np.take(padded, gather, axis=1).reshape(b, hess.bandwidth + 1, -1)


class HostBandFactor:
    """The banded Cholesky factor of one matrix (LAPACK ``?pbtrf``), solved by ``?pbtrs``.

    The default :meth:`~torchikkt.plan.backends.LinearSolver.factorize` (the ``"scipy"``
    backend's): built by :meth:`create`, which returns ``None`` where the matrix is not
    (numerically) positive definite.
    """

    def __init__(self, chol: np.ndarray) -> None:
        self.chol = chol

    @classmethod
    def create(cls, matrix: BlockBandedMatrix) -> HostBandFactor | None:
        """The factor of ``matrix`` (batch 1), or ``None`` where it is not positive definite."""
        band = host_band(matrix)[0].astype(np.float64)
        chol = cholesky_banded(band)
        if chol is None or not np.all(np.isfinite(chol)):
            return None
        return cls(chol)

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``H⁻¹ rhs`` for ``rhs (T n, k)`` (float64 on the host; the result likewise)."""
        return torch.from_numpy(cho_solve_banded(self.chol, rhs.numpy()))
