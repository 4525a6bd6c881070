"""Where the entries of a block band go in LAPACK's band storage (index maps, no matrices).

The lower block band ``data[b, s - 1, d] = H_b[block s, block s - d]`` of
:class:`~torchikkt.plan.banded.BlockBandedMatrix` and LAPACK's lower band storage
``ab[i - j, j] = H[i, j]`` hold the same entries in another order; the maps here say where
each goes. They depend only on ``(T, k, n)`` and are cached (bounded; cleared by
:func:`torchikkt.plan.clear_caches`). Both the matrix type and the linear-algebra backends
build on this module (it imports only :mod:`~torchikkt.plan.caches` of the planner).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import scipy.sparse as sp
import torch

from .caches import register_cache

__all__ = [
    "host_lapack_gather",
    "lapack_band_to_scipy",
    "lapack_gather",
    "lapack_map",
    "scalar_bandwidth",
]


def scalar_bandwidth(order: int, n: int) -> int:
    """Scalar lower bandwidth ``(k + 1) n - 1`` of a block band of order ``k``."""
    return (order + 1) * n - 1


@lru_cache(maxsize=64)
def lapack_map(horizon: int, order: int, n: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the lower block band goes in LAPACK lower band storage ``ab[i - j, j]``.

    Returns:
        ``keep`` flat positions into ``data`` (``T (k+1) n n`` entries) and ``target`` flat
        positions into ``ab`` of shape ``(L + 1, T n)``.
    """
    big_n = horizon * n
    s = torch.arange(horizon)[:, None, None, None]
    d = torch.arange(order + 1)[None, :, None, None]
    p = torch.arange(n)[None, None, :, None]
    q = torch.arange(n)[None, None, None, :]
    row = s * n + p
    col = (s - d) * n + q
    offset = row - col
    valid = (s - d >= 0) & (offset >= 0)
    valid = valid.expand(horizon, order + 1, n, n).reshape(-1)
    keep = torch.nonzero(valid).flatten()
    target = (offset * big_n + col).expand(horizon, order + 1, n, n).reshape(-1)[keep]
    return keep.to(device), target.to(device)


@lru_cache(maxsize=64)
def lapack_gather(horizon: int, order: int, n: int, bandwidth: int, device: str) -> torch.Tensor:
    """For each entry of LAPACK band storage ``(bandwidth + 1, T n)``, its flat position in
    ``data`` (``T (k+1) n n`` entries), or ``T (k+1) n n`` (a zero appended) where empty."""
    keep, target = lapack_map(horizon, order, n, "cpu")
    size = horizon * (order + 1) * n * n
    full = scalar_bandwidth(order, n)
    idx = torch.full(((full + 1) * horizon * n,), size, dtype=torch.long)
    idx[target] = keep
    return idx[: (bandwidth + 1) * horizon * n].to(device)


@lru_cache(maxsize=64)
def host_lapack_gather(horizon: int, order: int, n: int, bandwidth: int) -> np.ndarray:
    """:func:`lapack_gather` as a numpy array (for the host-side solvers)."""
    return lapack_gather(horizon, order, n, bandwidth, "cpu").numpy()


def lapack_band_to_scipy(ab: np.ndarray) -> sp.csr_matrix:
    """The symmetric matrix of LAPACK lower band storage ``ab (bandwidth+1, N)`` as scipy CSR."""
    big_n = ab.shape[1]
    lower = sp.diags(
        [ab[d, : big_n - d] for d in range(ab.shape[0])],
        [-d for d in range(ab.shape[0])],
        shape=(big_n, big_n),
        format="csr",
    )
    return (lower + sp.tril(lower, k=-1).T).tocsr()


for _cached in (lapack_map, lapack_gather, host_lapack_gather):
    register_cache(_cached.cache_clear)  # each holds at most 64 entries
