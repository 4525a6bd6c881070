"""k-order windows of a trajectory and their block-sparse Jacobians.

A term active at time step ``t`` (1 ≤ t ≤ T) reads the window
``x̃_t = (x_{t-k}, …, x_t)`` of ``k + 1`` consecutive states. Indices below 0
are clamped to ``x_0`` (so a velocity at ``t = 1`` reads ``(x_0, x_1)`` and an
acceleration at ``t = 1`` reads ``(x_0, x_0, x_1)``).

The decision variables are ``x_{1:T}``; ``x_0`` is given and never differentiated.
The Jacobian of a term stacked over its ``R`` active steps is stored per window,
``values[b, r, i, j, :] = ∂φ_{r,i} / ∂x_{index[r, j]}`` of shape ``(B, R, m, k+1, n)``,
never as a dense matrix of the whole trajectory. It is computed with
``torch.func`` (``vmap`` over demos and windows of ``jacfwd`` of one window: windows
have few inputs, and forward mode avoids the import of ``torch._dynamo`` that reverse
mode triggers on first use, seconds on a cold start).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from torch.func import jacfwd, vmap

from .._clock import load_transforms
from ..errors import ShapeError
from .reuse import BoundedCache, made_in_transform, module_cache

WindowFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
ValuesFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], "torch.Tensor | None"]
AnalyticFn = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor], "tuple[torch.Tensor, torch.Tensor] | None"
]


def window_index(steps: torch.Tensor, order: int) -> torch.Tensor:
    """State indices of the windows of the given steps.

    Args:
        steps: Active time steps, shape ``(R,)``, values in ``1..T``.
        order: Window order ``k`` (``k + 1`` states per window).

    Returns:
        Long tensor ``(R, k+1)``; row ``r`` is ``(t-k, …, t)`` clamped at 0.
    """
    offsets = torch.arange(-order, 1, device=steps.device)
    return (steps[:, None] + offsets[None, :]).clamp(min=0)


ROW_INDICES = BoundedCache(64)
"""Gather indices of :func:`repeat_rows` per ``(tile, rows, repeats, device)``
(module-level, bounded; :func:`~torchikkt.problem.reuse.clear_caches` empties it)."""
module_cache(ROW_INDICES)


def _gather_index(tile: bool, n: int, r: int, device: torch.device) -> torch.Tensor:
    key = (tile, n, r, device)
    index = ROW_INDICES.get(key)
    if index is None:
        base = torch.arange(n, device=device)
        index = base.repeat(r) if tile else base.repeat_interleave(r)
        if not made_in_transform(index):  # one made inside a torch.func transform is not kept
            ROW_INDICES.put(key, index)
    return index  # type: ignore[return-value]


def gather_windows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[:, index]``: the windows ``(B, R, k+1, n)`` of ``x (B, T+1, n)`` for a window
    index ``(R, k+1)``, by one ``index_select`` (the same entries; a third of advanced
    indexing's fixed cost) where no gradient flows through ``x`` (there advanced indexing,
    whose backward sums the repeated states as before)."""
    if x.requires_grad and torch.is_grad_enabled():
        return x[:, index]
    return x.index_select(1, index.reshape(-1)).reshape(x.shape[0], *index.shape, x.shape[2])


def repeat_rows(y: torch.Tensor, r: int) -> torch.Tensor:
    """Each row of ``y (B, p)`` ``r`` times in a row: ``(B r, p)``, the scene of each of the
    ``B r`` windows (one gather with a cached index)."""
    return y.index_select(0, _gather_index(False, y.shape[0], r, y.device))


def tile_rows(t: torch.Tensor, b: int) -> torch.Tensor:
    """``t (R, …)`` ``b`` times over: ``(b R, …)`` (``t.repeat(b)`` for a vector, by one
    gather with a cached index), the step of each of the ``b R`` windows."""
    return t.index_select(0, _gather_index(True, t.shape[0], b, t.device))


@dataclass(frozen=True)
class WindowJacobian:
    """Block-sparse Jacobian of a term with respect to ``x_{1:T}``.

    Attributes:
        values: ``(B, R, m, k+1, n)`` per-window derivatives.
        index: ``(R, k+1)`` state index (0..T) of each window slot; slots with
            index 0 refer to the fixed ``x_0`` and are ignored.
        horizon: ``T``.
    """

    values: torch.Tensor
    index: torch.Tensor
    horizon: int

    @property
    def batch(self) -> int:
        return self.values.shape[0]

    @property
    def rows(self) -> int:
        """Number of scalar rows ``R * m``."""
        return self.values.shape[1] * self.values.shape[2]

    @property
    def n(self) -> int:
        return self.values.shape[-1]

    def rmatvec(self, v: torch.Tensor) -> torch.Tensor:
        """``Jᵀ v``.

        Args:
            v: ``(B, R, m)``.

        Returns:
            ``(B, T, n)`` gradient with respect to ``x_{1:T}``.
        """
        vals = self.values
        b, r, m, k, n = vals.shape
        # the contractions as batched products over the windows (what einsum does, with
        # fewer reshapes around it)
        if b > 1 and vals.stride(0) == 0:
            # one Jacobian shared by the batch (an expanded constant, e.g. an affine term):
            # contract with it once instead of over B copies
            contrib = torch.bmm(v.transpose(0, 1), vals[0].reshape(r, m, k * n)).transpose(0, 1)
        else:
            contrib = torch.bmm(v.reshape(b * r, 1, m), vals.reshape(b * r, m, k * n))
        out = contrib.new_zeros(b, self.horizon + 1, n)
        out = out.index_add(1, self.index.reshape(-1), contrib.reshape(b, r * k, n))
        return out[:, 1:]

    def matvec(self, u: torch.Tensor) -> torch.Tensor:
        """``J u``.

        Args:
            u: ``(B, T, n)`` direction in ``x_{1:T}``.

        Returns:
            ``(B, R, m)``.
        """
        padded = torch.cat([u.new_zeros(u.shape[0], 1, u.shape[2]), u], dim=1)
        gathered = padded[:, self.index]  # (B, R, k+1, n)
        vals = self.values
        b, r, m, k, n = vals.shape
        if b > 1 and vals.stride(0) == 0:  # shared by the batch, see rmatvec
            flat = gathered.reshape(b, r, k * n).transpose(0, 1)  # (R, B, K n)
            return torch.bmm(flat, vals[0].reshape(r, m, k * n).transpose(1, 2)).transpose(0, 1)
        out = torch.bmm(vals.reshape(b * r, m, k * n), gathered.reshape(b * r, k * n, 1))
        return out.view(b, r, m)

    def to_dense(self) -> torch.Tensor:
        """Dense ``(B, R*m, T*n)`` matrix (for tests and small problems only)."""
        b, r, m, _, n = self.values.shape
        onehot = torch.nn.functional.one_hot(self.index, self.horizon + 1).to(self.values.dtype)
        dense = torch.einsum("brmkn,rks->brmsn", self.values, onehot)
        return dense[:, :, :, 1:, :].reshape(b, r * m, self.horizon * n)

    def to_scipy(self, b: int) -> sp.csr_matrix:
        """Sparse ``(R*m, T*n)`` matrix of demo ``b`` (duplicates summed)."""
        _, r, m, k, n = self.values.shape
        vals = self.values[b].detach().cpu().numpy()  # (R, m, K, n)
        idx = self.index.cpu().numpy()
        row = np.broadcast_to(
            (np.arange(r)[:, None, None, None] * m + np.arange(m)[None, :, None, None]),
            (r, m, k, n),
        )
        col = np.broadcast_to(
            (idx[:, None, :, None] - 1) * n + np.arange(n)[None, None, None, :], (r, m, k, n)
        )
        keep = np.broadcast_to(idx[:, None, :, None] > 0, (r, m, k, n))
        return sp.csr_matrix((vals[keep], (row[keep], col[keep])), shape=(r * m, self.horizon * n))


def evaluate_windows(
    fn: WindowFn,
    x: torch.Tensor,
    y: torch.Tensor,
    steps: torch.Tensor,
    order: int,
    dim: int,
    *,
    jacobian: bool = True,
    analytic: AnalyticFn | None = None,
    analytic_values: ValuesFn | None = None,
    index: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
) -> tuple[torch.Tensor, WindowJacobian | None]:
    """Evaluate a window function on all active windows of a batch of trajectories.

    Args:
        fn: ``fn(xw (k+1, n), y (p,), t ()) -> (m,)`` for one window.
        x: ``(B, T+1, n)`` trajectories.
        y: ``(B, p)`` scene parameters.
        steps: ``(R,)`` active steps in ``1..T``.
        order: window order ``k``.
        dim: output dimension ``m`` (checked).
        jacobian: also return the :class:`WindowJacobian`.
        analytic: optional ``analytic(xw (N, k+1, n), y (N, p), t (N,))`` returning
            ``values (N, m)`` and ``jacobian (N, m, k+1, n)`` for all ``N = B R`` windows
            at once, or None; when it answers it replaces ``torch.func`` (see
            :meth:`~torchikkt.problem.Term.value_and_jacobian`).
        analytic_values: optional ``analytic_values(xw (N, k+1, n), y (N, p), t (N,))``
            returning ``values (N, m)`` or None, tried first when ``jacobian`` is False (see
            :meth:`~torchikkt.problem.Term.values`).
        index: ``window_index(steps, order)`` on ``x``'s device, when the caller has it.
        t: ``steps`` as floats of ``x``'s dtype on its device, when the caller has them.

    Returns:
        ``values (B, R, m)`` and the Jacobian (or ``None``).
    """
    if x.ndim != 3:
        raise ShapeError(f"expected trajectories of shape (B, T+1, n), got {tuple(x.shape)}")
    horizon = x.shape[1] - 1
    if index is None:
        index = window_index(steps.to(x.device), order)
    windows = gather_windows(x, index)  # (B, R, k+1, n)
    if t is None:
        t = steps.to(device=x.device, dtype=x.dtype)
    if windows.shape[1] == 0 or x.shape[0] == 0:  # no active step, or an empty batch
        b, r = x.shape[0], windows.shape[1]
        empty = x.new_zeros(b, r, dim)
        jac = WindowJacobian(x.new_zeros(b, r, dim, order + 1, x.shape[2]), index, horizon)
        return empty, (jac if jacobian else None)
    b, r, k1, n = windows.shape
    # the analytic forms take all B R windows flat: (N, k+1, n), (N, p), (N,)
    flat = (
        windows.reshape(b * r, k1, n),
        repeat_rows(y, r),
        tile_rows(t, b),
    )
    if not jacobian and analytic_values is not None:
        got_values = analytic_values(*flat)
        if got_values is not None:
            values = got_values.reshape(b, r, -1)
            _check_dim(values, dim)
            return values, None
    if analytic is not None:
        got = analytic(*flat)
        if got is not None:
            values = got[0].reshape(b, r, -1)
            _check_dim(values, dim)
            if not jacobian:
                return values, None
            jvals = got[1].reshape(b, r, dim, k1, n)
            return values, WindowJacobian(jvals, index, horizon)
    load_transforms()  # torch.func's one-time start-up, kept out of the callers' timings
    if not jacobian:
        values = vmap(vmap(fn, in_dims=(0, None, 0)), in_dims=(0, 0, None))(windows, y, t)
        _check_dim(values, dim)
        return values, None

    def value_and_aux(xw: torch.Tensor, yy: torch.Tensor, tt: torch.Tensor):
        out = fn(xw, yy, tt)
        return out, out

    jac_fn = jacfwd(value_and_aux, argnums=0, has_aux=True)
    jvals, values = vmap(vmap(jac_fn, in_dims=(0, None, 0)), in_dims=(0, 0, None))(windows, y, t)
    _check_dim(values, dim)
    return values, WindowJacobian(jvals, index, horizon)


def _check_dim(values: torch.Tensor, dim: int) -> None:
    if values.ndim != 3 or values.shape[2] != dim:
        raise ShapeError(
            f"a window function declared dim={dim} but returned shape "
            f"{tuple(values.shape[2:])} per window; return a 1-D tensor of length {dim}"
        )
