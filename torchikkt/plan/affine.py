"""Affine terms of the planner: constant Jacobians, stacked into constant sparse matrices.

An affine term (:attr:`~torchikkt.problem.Term.affine`) is ``A(t) x̃ + b(y, t)``: its Jacobian
does not depend on the scene, so the planner computes it once per preparation
(:class:`AffineJacobian`) and stacks the rows of several such terms into one constant sparse
matrix (:class:`AffineRows`), so that the values of all of them are one sparse product.
:class:`StackedConstraints` holds the stacked affine equalities and inequalities of a problem.

These are internal building blocks of :class:`~torchikkt.plan.model.Model` (and of the convex
path, :mod:`torchikkt.plan.convex`); users never construct them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import ShapeError
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian

__all__ = ["AffineJacobian", "AffineRows", "StackedConstraints", "sparse_csr", "term_jacobian"]


def term_jacobian(tv: TermValue) -> WindowJacobian:
    """``tv.jacobian`` of a term evaluated with its Jacobian.

    Raises:
        ShapeError: where there is none (a :class:`~torchikkt.problem.Term` subclass whose
            ``evaluate(jacobian=True)`` returned no Jacobian).
    """
    if tv.jacobian is None:
        raise ShapeError(
            f"term {tv.term.name!r} returned no Jacobian from evaluate(jacobian=True); a Term "
            "must return a WindowJacobian there"
        )
    return tv.jacobian


class AffineJacobian:
    """The constant Jacobian of an affine term (:attr:`~torchikkt.problem.Term.affine`).

    An affine term is ``A(t) x̃ + b(y, t)``: its Jacobian does not depend on the scene, so it
    is computed once per planner; the offset ``b`` is evaluated per call.
    """

    def __init__(self, term: Term, zero: torch.Tensor, y1: torch.Tensor) -> None:
        tv = term.evaluate(zero, y1)
        jac = term_jacobian(tv)
        self.steps = tv.steps
        self.jac = jac.values[:1].to(zero).clone()  # (1, R, m, K, n)
        self.index = jac.index
        self.horizon = jac.horizon


def sparse_csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape) -> torch.Tensor:
    """A sparse CSR matrix from COO triplets (duplicates summed).

    torch warns once per process that its sparse CSR support is in beta (a ``UserWarning``
    from the first CSR tensor); the library lets that notice through rather than silence it.
    CSR is kept (not COO) because its products are what the planner's results are pinned to:
    a COO product sums in another order and moves the plans in the last bits.
    """
    coo = torch.sparse_coo_tensor(
        torch.stack([rows, cols]), vals, shape, check_invariants=True
    ).coalesce()
    return coo.to_sparse_csr()


class AffineRows:
    """Affine terms stacked row by row into constant sparse matrices.

    The rows of the terms (``R m`` each, in order) form one matrix ``A`` over the flat
    trajectory ``vec(x_{0:T})``, so that the values of all of them are one sparse product
    ``A vec(x) + a(y)``, ``Aᵀ v`` (over ``x_{1:T}``) is another, and so is the weighted Gram
    ``Σ_ρ d_ρ a_ρ a_ρᵀ`` of the rows, straight into the lower block band of order ``order``
    (:class:`~torchikkt.plan.banded.BlockBandedMatrix` layout). This replaces a handful of
    small tensor operations per term and evaluation by one product for all terms.

    Args:
        parts: the constant Jacobians of the terms (each with at least one active step).
        horizon: ``T``.
        n: state size.
        order: block order of the band.
    """

    _CHUNK = 4096  # rows per chunk when building the Gram map (bounds the dense outer products)

    def __init__(self, parts: list[AffineJacobian], horizon: int, n: int, order: int) -> None:
        like = parts[0].jac
        dev, dt = like.device, like.dtype
        self.horizon, self.n, self.order = horizon, n, order
        self.slices: list[tuple[int, int, int]] = []  # (start, R, m) per term
        rows_l, cols_l, vals_l = [], [], []
        g_pos, g_row, g_val = [], [], []
        start = 0
        k1 = order + 1
        for aff in parts:
            jac = aff.jac[0]  # (R, m, K, n)
            r, m, kw = jac.shape[:3]
            index = aff.index.to(dev)  # (R, K)
            row = (torch.arange(r * m, device=dev) + start).reshape(r, m)
            col = index[:, None, :, None] * n + torch.arange(n, device=dev)  # (R, 1, K, n)
            shape = (r, m, kw, n)
            rr = row[:, :, None, None].expand(shape).reshape(-1)
            cc = col.expand(shape).reshape(-1)
            vv = jac.reshape(-1)
            nz = vv != 0
            rows_l.append(rr[nz])
            cols_l.append(cc[nz])
            vals_l.append(vv[nz])
            # Gram map: entry (a, p) x (c, q) of row ρ goes to block (s_a, s_c), s_a ≥ s_c ≥ 1
            flat = jac.reshape(r * m, kw * n)
            state = index[:, None, :].expand(r, m, kw).reshape(r * m, kw)
            state = state[:, :, None].expand(r * m, kw, n).reshape(r * m, kw * n)
            p_idx = torch.arange(n, device=dev).repeat(kw)  # (K n,)
            for lo in range(0, r * m, self._CHUNK):
                hi = min(lo + self._CHUNK, r * m)
                a = flat[lo:hi]
                outer = a[:, :, None] * a[:, None, :]  # (C, K n, K n)
                sa = state[lo:hi, :, None]
                sc = state[lo:hi, None, :]
                valid = (sc >= 1) & (sa >= sc) & (outer != 0)
                if bool((valid & (sa - sc > order)).any()):
                    raise ShapeError(
                        f"an affine term spans more than the band order {order}; build the "
                        "band with order ≥ the largest window order"
                    )
                pos = ((sa - 1) * k1 + (sa - sc)) * (n * n) + p_idx[:, None] * n + p_idx
                rho = torch.arange(lo, hi, device=dev)[:, None, None] + start
                g_pos.append(pos[valid])
                g_row.append(rho.expand_as(outer)[valid])
                g_val.append(outer[valid])
            self.slices.append((start, r, m))
            start += r * m
        self.rows = start
        rows_t, cols_t, vals_t = torch.cat(rows_l), torch.cat(cols_l), torch.cat(vals_l)
        self.mat = sparse_csr(rows_t, cols_t, vals_t, (start, (horizon + 1) * n))
        inner = cols_t >= n  # the columns of x_{1:T}: Jᵀ v leaves x_0 out
        self.mat_t = sparse_csr(
            cols_t[inner] - n, rows_t[inner], vals_t[inner], (horizon * n, start)
        )
        self.band_size = horizon * k1 * n * n
        self.gram_t = sparse_csr(
            torch.cat(g_pos), torch.cat(g_row), torch.cat(g_val).to(dt), (self.band_size, start)
        )

    def values(self, x: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """``A vec(x) + a``: ``(B, rows)`` for ``x (B, T+1, n)`` and offsets ``(B, rows)``."""
        return torch.sparse.mm(self.mat, x.reshape(x.shape[0], -1).T).T + offset

    def rmatvec(self, v: torch.Tensor) -> torch.Tensor:
        """``Aᵀ v`` over ``x_{1:T}``: ``(B, T, n)`` for ``v (B, rows)``."""
        out = torch.sparse.mm(self.mat_t, v.T).T
        return out.reshape(v.shape[0], self.horizon, self.n)

    def gram(self, d: torch.Tensor) -> torch.Tensor:
        """``Σ_ρ d_ρ a_ρ a_ρᵀ`` as flat lower block band data ``(B, T (k+1) n n)``."""
        return torch.sparse.mm(self.gram_t, d.T).T

    def split(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """The per-term ``(B, R, m)`` views of ``flat (B, rows)``."""
        b = flat.shape[0]
        return [flat[:, s : s + r * m].reshape(b, r, m) for s, r, m in self.slices]


@dataclass
class StackedConstraints:
    """The stacked affine equality and inequality terms of a problem.

    ``eq_pos`` / ``ineq_pos``: the positions of the stacked terms in the problem's lists.
    """

    eq: AffineRows | None
    eq_pos: list[int]
    ineq: AffineRows | None
    ineq_pos: list[int]

    def flat(self, lists: list[torch.Tensor], pos: list[int]) -> torch.Tensor:
        b = lists[pos[0]].shape[0]
        parts = [lists[i].reshape(b, -1) for i in pos]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 1)
