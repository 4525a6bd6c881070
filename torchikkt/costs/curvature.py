"""Gradients and Hessians of a squared-feature cost at fixed demos, linear in the slot weights.

For ``f = Σ_e w_e ‖φ_e‖²`` (one slot ``e`` per feature and active step, the layout of
:meth:`~torchikkt.costs.SquaredFeatureCost.slot_weights`) the gradient and Hessian with
respect to the free states ``x_{1:T}`` of a demo are

.. math::

    g = 2 \\sum_e w_e J_e^\\top φ_e, \\qquad
    H = 2 \\sum_e w_e (J_e^\\top J_e + \\textstyle\\sum_i φ_{e,i} ∇^2 φ_{e,i}),

the Gauss-Newton part plus the exact second-order terms (``hessian="exact"``, computed with
``torch.func`` per window; zero for linear features) or the Gauss-Newton part only
(``hessian="gauss_newton"``). Both are linear in ``w``: :class:`DemoDerivatives` evaluates
the features once per demo and keeps the gradient columns ``∂g/∂w_e = 2 J_eᵀ φ_e`` and the
per-window Hessian blocks, so that ``g(w)`` is one matrix-vector product and ``H(w)`` one
weighted scatter of the blocks into a dense ``(T n, T n)`` matrix (block banded with the
bandwidth of the largest window order; dense is cheap for ``T n`` of a few hundred).

For large problems :func:`gauss_newton_hessians` assembles the Gauss-Newton part as sparse
matrices from the feature Jacobians a fit has already computed (one weight vector).

Estimators that need these derivatives for many weight vectors build on it: the CIOC
likelihood of the baselines (``CIOCObjective``) and the Newton-step (GLS) residual of the
inverse KKT side (``fit_gls`` in the ``kkt`` package).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from ..errors import ConfigError, ShapeError
from ..problem.terms import Term
from ..problem.windows import WindowJacobian, window_index
from .squared import SquaredFeatureCost

__all__ = ["HESSIAN_MODES", "DemoDerivatives", "check_hessian_mode", "gauss_newton_hessians"]

HESSIAN_MODES = ("exact", "gauss_newton")
"""The accepted ``hessian`` arguments of :class:`DemoDerivatives`."""


def _second_order(term: Term, x: torch.Tensor, y: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """``Σ_i φ_i ∇²φ_i`` per window, ``(B, R, K, n, K, n)`` (:meth:`Term.window_hessian`)."""
    steps = term.steps(x.shape[1] - 1)
    index = window_index(steps, term.order)
    b, r, k1, n = x.shape[0], index.shape[0], index.shape[1], x.shape[2]
    windows = x[:, index].reshape(b * r, k1, n)
    t = steps.to(x.dtype)[None, :].expand(b, r).reshape(-1)
    yy = y[:, None, :].expand(b, r, y.shape[1]).reshape(b * r, -1)
    flat = term.window_hessian(windows, yy, t, phi.reshape(b * r, -1))
    return flat.reshape(b, r, k1, n, k1, n)


def _scatter_columns(contrib: torch.Tensor, index: torch.Tensor, t1: int) -> torch.Tensor:
    """Scatter window gradients ``(B, R, K, n)`` into per-step columns ``(B, R, T+1, n)``."""
    b, r, k, n = contrib.shape
    out = contrib.new_zeros(b, r, t1, n)
    onehot = torch.nn.functional.one_hot(index, t1).to(contrib)  # (R, K, T+1)
    return out + torch.einsum("brkn,rks->brsn", contrib, onehot)


def check_hessian_mode(hessian: str) -> None:
    """Raise :class:`~torchikkt.errors.ConfigError` unless ``hessian`` is in
    :data:`HESSIAN_MODES`."""
    if hessian not in HESSIAN_MODES:
        raise ConfigError(f"hessian must be 'exact' or 'gauss_newton', got {hessian!r}")


class DemoDerivatives:
    """Gradients and dense Hessians of a squared-feature cost at fixed demos, as functions
    of the slot weights.

    Args:
        cost: a :class:`~torchikkt.costs.SquaredFeatureCost` (its features and layout; its
            weights are not used).
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes (``None``: ``p = 0``).
        hessian: ``"exact"`` (Gauss-Newton plus second-order terms of nonlinear features) or
            ``"gauss_newton"``.

    Attributes:
        hessian_mode: the ``hessian`` argument.
        demos: ``D``.
        size: ``T n``, the number of free coordinates per demo.
        num_slots: ``E``, the length of the slot weight vectors ``w``.

    The demos and scenes are detached and converted to float64; :meth:`gradients` and
    :meth:`hessians` are differentiable in ``w``.
    """

    def __init__(
        self,
        cost: SquaredFeatureCost,
        x: torch.Tensor,
        y: torch.Tensor | None = None,
        *,
        hessian: str = "exact",
    ) -> None:
        check_hessian_mode(hessian)
        if x.ndim != 3:
            raise ShapeError(f"expected demos of shape (D, T+1, n), got {tuple(x.shape)}")
        if x.shape[1] - 1 != cost.horizon:
            raise ShapeError(
                f"the cost has horizon T={cost.horizon} but the demos have {x.shape[1]} states"
            )
        x = x.detach().to(torch.float64)
        y = x.new_zeros(x.shape[0], 0) if y is None else y.detach().to(torch.float64)
        if y.ndim != 2 or y.shape[0] != x.shape[0]:
            raise ShapeError(f"expected scenes of shape ({x.shape[0]}, p), got {tuple(y.shape)}")
        self.hessian_mode = hessian
        d_count, t1, n = x.shape
        self.size = (t1 - 1) * n
        full = t1 * n
        grads: list[torch.Tensor] = []
        blocks: list[tuple[torch.Tensor, torch.Tensor]] = []
        with torch.no_grad():
            for f in cost.features:
                tv = f.evaluate(x, y)
                jac = tv.required_jacobian()
                # gradient columns 2 J_rᵀ φ_r, one per active step r: (D, T n, R)
                contrib = 2.0 * torch.einsum("brm,brmkn->brkn", tv.values, jac.values)
                r, k = jac.index.shape
                col = _scatter_columns(contrib, jac.index, t1)  # (D, R, T+1, n)
                grads.append(col[:, :, 1:].reshape(d_count, r, self.size).transpose(1, 2))
                # Hessian blocks 2 (J_rᵀ J_r + Σ φ ∇²φ) per window: (D, R, K, n, K, n)
                blk = 2.0 * torch.einsum("brmap,brmcq->brapcq", jac.values, jac.values)
                if hessian == "exact" and not f.affine and r > 0:
                    blk = blk + 2.0 * _second_order(f, x, y, tv.values)
                idx = jac.index
                rows = idx[:, :, None] * n + torch.arange(n)[None, None, :]  # (R, K, n)
                lin = rows[:, :, :, None, None] * full + rows[:, None, None, :, :]
                blocks.append((blk.reshape(d_count, r, -1), lin.reshape(r, -1)))
        self._grad = torch.cat(grads, dim=2)  # (D, T n, E)
        self._blocks = blocks
        self._full = full
        self._n = n
        self.demos = d_count
        self.num_slots = self._grad.shape[2]
        self._splits = [b[0].shape[1] for b in blocks]

    @property
    def gradient_columns(self) -> torch.Tensor:
        """``(D, T n, E)``: column ``e`` of demo ``d`` is ``∂g_d / ∂w_e = 2 J_eᵀ φ_e``."""
        return self._grad

    def gradients(self, w: torch.Tensor) -> torch.Tensor:
        """``g_d = ∇ₓf(x̂_d; w)``, ``(D, T n)``."""
        return torch.einsum("dae,e->da", self._grad, w.to(self._grad))

    def hessian_columns(self, v: torch.Tensor) -> torch.Tensor:
        """``(D, T n, E)``: column ``e`` of demo ``d`` is ``∂H_d/∂w_e · v_d`` (the Hessian of
        slot ``e`` applied to ``v_d``), so that ``H_d(w) v_d`` is this matrix times ``w``.

        Args:
            v: ``(D, T n)`` one vector per demo.
        """
        v = v.to(self._grad)
        vfull = torch.cat([v.new_zeros(self.demos, self._n), v], dim=1)
        cols = []
        for blk, lin in self._blocks:
            r = lin.shape[0]
            if r == 0:
                continue
            rows, src = lin // self._full, lin % self._full  # (R, K²n²)
            prod = blk.reshape(self.demos, r, -1) * vfull[:, src]
            out = prod.new_zeros(self.demos, r, self._full)
            out = out.scatter_add(2, rows.expand(self.demos, r, -1), prod)
            # the blocks are symmetric, so H v = ½ (H + Hᵀ) v as in :meth:`hessians`
            cols.append(out[:, :, self._n :])
        if not cols:
            return self._grad.new_zeros(self.demos, self.size, 0)
        return torch.cat(cols, dim=1).transpose(1, 2)

    def hessians(self, w: torch.Tensor) -> torch.Tensor:
        """``H_d = ∇²ₓf(x̂_d; w)`` (dense, ``(D, T n, T n)``)."""
        w = w.to(self._grad)
        flat = w.new_zeros(self.demos, self._full * self._full)
        for (blk, lin), wi in zip(self._blocks, torch.split(w, self._splits)):
            if wi.numel() == 0:
                continue
            vals = blk.reshape(self.demos, wi.numel(), -1) * wi[None, :, None]
            flat = flat.index_add(1, lin.reshape(-1), vals.reshape(self.demos, -1))
        h = flat.reshape(self.demos, self._full, self._full)[:, self._n :, self._n :]
        return 0.5 * (h + h.transpose(1, 2))


def gauss_newton_hessians(
    jacobians: list[WindowJacobian], weights: list[torch.Tensor]
) -> list[sp.csc_matrix]:
    """Per demo, ``2 Σ_e w_e J_eᵀ J_e`` as a sparse ``(T n, T n)`` matrix (``x_0`` fixed).

    Args:
        jacobians: per feature, its :class:`WindowJacobian` on the demos ``(B, R, m, K, n)``.
        weights: per feature, its slot weights ``(R,)``.
    """
    if not jacobians:
        return []
    b_count = jacobians[0].values.shape[0]
    horizon = jacobians[0].horizon
    n = jacobians[0].values.shape[4]
    size = horizon * n
    rows: list[list[np.ndarray]] = [[] for _ in range(b_count)]
    cols: list[list[np.ndarray]] = [[] for _ in range(b_count)]
    vals: list[list[np.ndarray]] = [[] for _ in range(b_count)]
    for jac, w in zip(jacobians, weights):
        r, k = jac.index.shape
        if r == 0:
            continue
        j = jac.values.detach().to(torch.float64)
        blk = 2.0 * torch.einsum("r,brmap,brmcq->brapcq", w.detach().to(j), j, j)
        idx = jac.index.cpu().numpy()
        var = (idx[:, :, None] - 1) * n + np.arange(n)[None, None, :]  # (R, K, n)
        keep = np.broadcast_to(idx[:, :, None] > 0, var.shape)
        ri = np.broadcast_to(var[:, :, :, None, None], (r, k, n, k, n))
        ci = np.broadcast_to(var[:, None, None, :, :], (r, k, n, k, n))
        mask = keep[:, :, :, None, None] & keep[:, None, None, :, :]
        b_np = blk.cpu().numpy()
        for b in range(b_count):
            nz = mask & (b_np[b] != 0.0)  # selecting features have mostly-zero blocks
            rows[b].append(ri[nz])
            cols[b].append(ci[nz])
            vals[b].append(b_np[b][nz])
    return [
        sp.csc_matrix(
            (np.concatenate(vals[b]), (np.concatenate(rows[b]), np.concatenate(cols[b]))),
            shape=(size, size),
        )
        for b in range(b_count)
    ]
