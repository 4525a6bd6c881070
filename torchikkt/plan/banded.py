"""Block-banded symmetric matrices of trajectory problems, assembled from window Jacobians.

Every term of a trajectory problem reads a window of ``k + 1`` consecutive states, so the
Gauss-Newton normal matrix ``H = 2 Σ Jᵀ diag(w) J + μ J_cᵀ J_c`` over ``x_{1:T}`` is block
banded: block ``(s, s')`` (``n × n``) vanishes unless ``|s - s'| ≤ k``. We store only its lower
block band,

.. code-block:: text

    data[b, s - 1, d] = H_b[block s, block s - d]      (s = 1..T, d = 0..k, (B, T, k+1, n, n))

(blocks with ``s - d < 1`` are zero padding), which is ``O(T k n²)`` memory, never the dense
``(T n × T n)`` matrix. The scalar lower bandwidth is ``(k + 1) n - 1``.

Linear systems are solved by a banded Cholesky factorization in ``O(T k² n³)``, with either
LAPACK (``?pbsv``, the routine behind :func:`scipy.linalg.cholesky_banded`, a loop over the
batch) or a batched block
Cholesky written in torch (a loop over time, runs on any device). On CPU the LAPACK path is
10-100x faster for the batch sizes of planning (see ``bench_banded_solve`` in
:mod:`torchikkt.plan.bench`; the torch loop only approaches it at ``B`` in the hundreds), so
it is the default, also for tensors on a GPU (the band is copied to the host; the torch path
has not been timed on a GPU). :meth:`BlockBandedMatrix.to_dense` and ``backend="dense"`` are
reference paths for tests only.
"""

from __future__ import annotations

import scipy.sparse as sp
import torch

from ..errors import ShapeError
from ..problem.windows import WindowJacobian
from .backends.base import LinearSolver, get_backend
from .backends.torch_banded import block_cholesky
from .band_layout import lapack_band_to_scipy, lapack_gather, scalar_bandwidth
from .caches import BoundedCache

__all__ = ["BlockBandedMatrix", "scalar_bandwidth", "window_gram"]


def window_gram(jac: WindowJacobian, diag: torch.Tensor) -> torch.Tensor:
    """Per-window Gram blocks ``J_rᵀ diag(d_r) J_r``.

    Args:
        jac: window Jacobian with values ``(B, R, m, K, n)`` (``K = k + 1``).
        diag: row weights ``(B, R, m)``, ``(B, R)`` (shared over ``m``) or ``(R,)``.

    Returns:
        ``(B, R, K, n, K, n)``: entry ``[b, r, a, p, c, q] = Σ_i J[b,r,i,a,p] d[b,r,i]
        J[b,r,i,c,q]``.
    """
    vals = jac.values
    b, r, m, k1, n = vals.shape
    if diag.ndim == 1:
        diag = diag[None, :, None]
    elif diag.ndim == 2:
        diag = diag[:, :, None]
    if diag.dtype != vals.dtype or diag.device != vals.device:
        diag = diag.to(vals)
    diag = diag.expand(b, r, m)
    if b > 1 and vals.stride(0) == 0:  # one Jacobian shared by the batch (affine terms)
        rows = vals[0].reshape(r, m, k1 * n)  # broadcast over the batch below
    else:
        rows = vals.reshape(b, r, m, k1 * n)
    # a batched (K n × m) @ (m × K n) product per window (much faster than a 3-operand einsum)
    out = (diag[..., None] * rows).transpose(-1, -2) @ rows
    return out.reshape(b, r, k1, n, k1, n)


_SCATTER_PLANS: BoundedCache[tuple[torch.Tensor | None, torch.Tensor]] = BoundedCache(256)
"""Where the window blocks of an index go in the flat band (:meth:`BlockBandedMatrix._scatter_plan`;
cleared by :func:`torchikkt.plan.clear_caches`)."""

_SCATTER_BY_TENSOR: BoundedCache[tuple[torch.Tensor, tuple[torch.Tensor | None, torch.Tensor]]] = (
    BoundedCache(256)
)
""":data:`_SCATTER_PLANS`' entries by the index tensor itself (the terms keep their window
indices, so a planner meets the same few objects on every step): the entry holds the tensor,
so its ``id`` is not reused while it is kept, and the key has its version (an index written
in place is looked up by its contents again). Spares each step's copy of the index to the
host for the content key."""


class BlockBandedMatrix:
    """A batch of symmetric block-banded matrices over ``x_{1:T}``.

    Args:
        data: ``(B, T, k+1, n, n)`` lower block band, ``data[b, s-1, d] = H_b[s, s-d]``
            (1-based blocks; entries with ``s - d < 1`` must be zero).

    Raises:
        ShapeError: if ``data`` is not 5-D with square trailing blocks.
    """

    def __init__(self, data: torch.Tensor) -> None:
        if data.ndim != 5 or data.shape[3] != data.shape[4]:
            raise ShapeError(
                f"block band data must have shape (B, T, k+1, n, n), got {tuple(data.shape)}"
            )
        self.data = data

    # --- construction -----------------------------------------------------------------

    @classmethod
    def zeros(
        cls,
        batch: int,
        horizon: int,
        n: int,
        order: int,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> BlockBandedMatrix:
        """An all-zero batch of ``B`` matrices of ``T`` blocks of size ``n``, block order ``k``."""
        return cls(torch.zeros(batch, horizon, order + 1, n, n, dtype=dtype, device=device))

    @classmethod
    def from_dense(cls, dense: torch.Tensor, n: int, order: int) -> BlockBandedMatrix:
        """The lower block band of dense ``(B, T n, T n)`` matrices (entries outside are dropped).

        For tests and small problems.
        """
        b, big_n, _ = dense.shape
        horizon = big_n // n
        blocks = dense.reshape(b, horizon, n, horizon, n).permute(0, 1, 3, 2, 4)
        out = cls.zeros(b, horizon, n, order, dtype=dense.dtype, device=dense.device)
        for d in range(min(order, horizon - 1) + 1):
            s = torch.arange(d, horizon, device=dense.device)
            out.data[:, s, d] = blocks[:, s, s - d]
        return out

    # --- properties ---------------------------------------------------------------------

    @property
    def batch(self) -> int:
        """``B``."""
        return self.data.shape[0]

    @property
    def horizon(self) -> int:
        """``T`` (number of blocks)."""
        return self.data.shape[1]

    @property
    def order(self) -> int:
        """Block bandwidth ``k``."""
        return self.data.shape[2] - 1

    @property
    def n(self) -> int:
        """Block size ``n``."""
        return self.data.shape[3]

    @property
    def bandwidth(self) -> int:
        """Scalar lower bandwidth ``(k + 1) n - 1`` (capped at ``T n - 1``)."""
        return min(scalar_bandwidth(self.order, self.n), self.horizon * self.n - 1)

    def clone(self) -> BlockBandedMatrix:
        """A copy."""
        return BlockBandedMatrix(self.data.clone())

    def select(self, scenes: torch.Tensor) -> BlockBandedMatrix:
        """The matrices of the given scenes (an index or bool mask over ``B``)."""
        return BlockBandedMatrix(self.data[scenes])

    # --- accumulation -------------------------------------------------------------------

    def _scatter_plan(self, index: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """Where the window blocks of ``index`` go in the flat band: ``(sel, pos)`` (``sel``
        None: every block, as for the windows of one step off ``x_0``).

        Cached by the index's contents (small integer tensors, and the same few per problem),
        and by the tensor (:data:`_SCATTER_BY_TENSOR`).
        """
        try:
            version = index._version
        except RuntimeError:  # an inference tensor: no version counter, no identity entry
            version = None
        fast = (id(index), version, self.horizon, self.order, self.data.device)
        seen = _SCATTER_BY_TENSOR.get(fast) if version is not None else None
        if seen is not None and seen[0] is index:
            return seen[1]
        got = self._scatter_plan_by_contents(index)
        if version is not None:
            _SCATTER_BY_TENSOR.put(fast, (index, got))
        return got

    def _scatter_plan_by_contents(
        self, index: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor]:
        key = (
            index.shape,
            index.cpu().numpy().tobytes(),
            self.horizon,
            self.order,
            str(self.data.device),
        )
        got = _SCATTER_PLANS.get(key)
        if got is not None:
            return got
        index = index.to(self.data.device)
        r, k1 = index.shape
        ia = index[:, :, None].expand(r, k1, k1)
        ic = index[:, None, :].expand(r, k1, k1)
        dist = ia - ic
        keep = (ic >= 1) & (dist >= 0)
        if bool((dist[keep] > self.order).any()):
            raise ShapeError(
                f"a window spans {int(dist[keep].max())} blocks but the band has order "
                f"{self.order}; build the matrix with order ≥ the largest window order"
            )
        pos = (ia - 1) * (self.order + 1) + dist  # (R, K, K)
        sel = torch.nonzero(keep.reshape(-1)).flatten()
        got = (None if sel.numel() == keep.numel() else sel, pos.reshape(-1)[sel])
        _SCATTER_PLANS.put(key, got)
        return got

    def add_window_blocks(self, blocks: torch.Tensor, index: torch.Tensor) -> BlockBandedMatrix:
        """Add per-window symmetric blocks in place.

        Args:
            blocks: ``(B, R, K, n, K, n)``; ``blocks[b, r, a, :, c, :]`` is added to block
                ``(index[r, a], index[r, c])``.
            index: ``(R, K)`` state indices (0 = the fixed ``x_0``, ignored).

        Returns:
            ``self``.
        """
        b, r, k1, n = blocks.shape[:4]
        if r == 0:
            return self
        if n != self.n:
            raise ShapeError(f"window blocks have n={n}, the matrix has n={self.n}")
        sel, pos = self._scatter_plan(index)
        vals = blocks.permute(0, 1, 2, 4, 3, 5).reshape(b, r * k1 * k1, n, n)
        if sel is not None:
            vals = vals[:, sel]
        flat = self.data.view(b, self.horizon * (self.order + 1), n, n)
        flat.index_add_(1, pos, vals if vals.dtype == flat.dtype else vals.to(flat.dtype))
        return self

    def add_gram(self, jac: WindowJacobian, diag: torch.Tensor) -> BlockBandedMatrix:
        """Add ``Jᵀ diag(d) J`` in place (see :func:`window_gram` for ``diag``)."""
        if jac.values.shape[1] == 0:
            return self
        return self.add_window_blocks(window_gram(jac, diag), jac.index)

    def add_diagonal(self, value: torch.Tensor | float) -> BlockBandedMatrix:
        """Add ``value · I`` in place; ``value`` is a float or ``(B,)`` per matrix."""
        value = torch.as_tensor(value, dtype=self.data.dtype, device=self.data.device)
        eye = torch.eye(self.n, dtype=self.data.dtype, device=self.data.device)
        self.data[:, :, 0] += value.reshape(-1, 1, 1, 1) * eye
        return self

    # --- views --------------------------------------------------------------------------

    def diagonal(self) -> torch.Tensor:
        """Scalar diagonals ``(B, T n)``."""
        return torch.diagonal(self.data[:, :, 0], dim1=-2, dim2=-1).reshape(self.batch, -1)

    def to_lapack(self) -> torch.Tensor:
        """LAPACK lower band storage ``ab[b, i - j, j] = H_b[i, j]``, ``(B, L + 1, T n)``."""
        gather = lapack_gather(
            self.horizon, self.order, self.n, self.bandwidth, str(self.data.device)
        )
        flat = self.data.reshape(self.batch, -1)
        padded = torch.cat([flat, flat.new_zeros(self.batch, 1)], 1)  # the last entry: 0
        return padded.index_select(1, gather).reshape(self.batch, self.bandwidth + 1, -1)

    def to_dense(self) -> torch.Tensor:
        """Dense ``(B, T n, T n)`` matrices, for tests and small problems only."""
        b, t, n = self.batch, self.horizon, self.n
        out = self.data.new_zeros(b, t, t, n, n)
        for d in range(min(self.order, t - 1) + 1):
            s = torch.arange(d, t, device=self.data.device)
            out[:, s, s - d] = self.data[:, s, d]
            if d > 0:
                out[:, s - d, s] = self.data[:, s, d].transpose(-1, -2)
        return out.permute(0, 1, 3, 2, 4).reshape(b, t * n, t * n)

    def to_scipy(self, b: int) -> sp.csr_matrix:
        """Sparse ``(T n, T n)`` matrix of scene ``b`` (both triangles)."""
        return lapack_band_to_scipy(self.to_lapack()[b].detach().cpu().numpy())

    def matvec(self, v: torch.Tensor) -> torch.Tensor:
        """``H v`` for ``v`` of shape ``(B, T, n)``; returns ``(B, T, n)``."""
        out = torch.einsum("bspq,bsq->bsp", self.data[:, :, 0], v)
        for d in range(1, min(self.order, self.horizon - 1) + 1):
            blk = self.data[:, d:, d]  # H[s, s-d] for s = d..T-1 (0-based)
            out[:, d:] += torch.einsum("bspq,bsq->bsp", blk, v[:, :-d])
            out[:, :-d] += torch.einsum("bsqp,bsq->bsp", blk, v[:, d:])
        return out

    # --- solves -------------------------------------------------------------------------

    def solve(
        self, rhs: torch.Tensor, backend: str | LinearSolver = "auto"
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve ``H z = rhs`` by Cholesky factorization, per matrix.

        Args:
            rhs: ``(B, T, n)``.
            backend: a registered backend name (see :mod:`torchikkt.plan.backends`):
                ``"scipy"`` (LAPACK banded Cholesky, a loop over ``B``), ``"torch"`` (batched
                block Cholesky in torch, a loop over ``T``), ``"dense"`` (dense Cholesky; tests
                only) or ``"auto"`` (scipy: on CPU it is 10-100x faster than the torch loop
                for the batch sizes of single plans, see ``bench_banded_solve``), or a
                :class:`~torchikkt.plan.backends.LinearSolver` instance.

        Returns:
            ``z (B, T, n)`` and ``ok (B,)`` bool: ``False`` where the matrix is not
            (numerically) positive definite; ``z`` is zero there.

        Raises:
            ConfigError: for an unknown backend name.
            ShapeError: for a right-hand side of the wrong shape.
        """
        solver = get_backend(backend)
        if rhs.shape != (self.batch, self.horizon, self.n):
            raise ShapeError(
                f"rhs must have shape {(self.batch, self.horizon, self.n)}, got {tuple(rhs.shape)}"
            )
        return solver.solve(self, rhs)

    def cholesky_torch(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Batched block Cholesky factor ``H = L Lᵀ`` in the same block band layout.

        See :func:`torchikkt.plan.backends.torch_banded.block_cholesky`.
        """
        return block_cholesky(self)
