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

import scipy.sparse as sp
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

    The triplets are sorted by row and column (stably: not at all where they already are),
    the values at a repeated position summed in their order, and the CSR arrays built
    directly: the matrix that coalescing gives, without its work.

    torch warns once per process that its sparse CSR support is in beta (a ``UserWarning``
    from the first CSR tensor); the library lets that notice through rather than silence it.
    CSR is kept (not COO) because its products are what the planner's results are pinned to:
    a COO product sums in another order and moves the plans in the last bits.
    """
    n_rows, n_cols = int(shape[0]), int(shape[1])
    if rows.numel():
        lo = torch.stack([rows.min(), cols.min()]).tolist()
        hi = torch.stack([rows.max(), cols.max()]).tolist()
        if min(lo) < 0 or hi[0] >= n_rows or hi[1] >= n_cols:
            raise ShapeError(f"sparse entries outside the shape {tuple(shape)}")
    key = rows * n_cols + cols
    if key.numel() > 1:
        if not bool((key[1:] >= key[:-1]).all()):
            key, order = torch.sort(key, stable=True)
            rows, cols, vals = rows[order], cols[order], vals[order]
        if bool((key[1:] == key[:-1]).any()):  # repeated positions: summed in their order
            key, inverse = torch.unique_consecutive(key, return_inverse=True)
            vals = vals.new_zeros(key.numel()).index_add_(0, inverse, vals)
            rows = torch.div(key, n_cols, rounding_mode="floor")
            cols = key - rows * n_cols
    crow = torch.zeros(n_rows + 1, dtype=torch.int64, device=rows.device)
    crow[1:] = torch.cumsum(torch.bincount(rows, minlength=n_rows), 0)
    # (the invariants hold by construction: sorted distinct positions inside the shape)
    return torch.sparse_csr_tensor(crow, cols, vals, (n_rows, n_cols), check_invariants=False)


def _scipy_csr(mat: torch.Tensor) -> sp.csr_matrix:
    """A torch CSR matrix (on the CPU) as scipy's, on the same arrays."""
    return sp.csr_matrix(
        (mat.values().numpy(), mat.col_indices().numpy(), mat.crow_indices().numpy()),
        shape=tuple(mat.shape),
    )


class AffineRows:
    """Affine terms stacked row by row into constant sparse matrices.

    The rows of the terms (``R m`` each, in order) form one matrix ``A`` over the flat
    trajectory ``vec(x_{0:T})``, so that the values of all of them are one sparse product
    ``A vec(x) + a(y)``, ``Aᵀ v`` (over ``x_{1:T}``) is another, and so is the weighted Gram
    ``Σ_ρ d_ρ a_ρ a_ρᵀ`` of the rows, straight into the lower block band of order ``order``
    (:class:`~torchikkt.plan.banded.BlockBandedMatrix` layout). This replaces a handful of
    small tensor operations per term and evaluation by one product for all terms.

    The map of the Gram (row weights to band entries) is built from the pairs of nonzero
    entries within each row (a row of a window term touches one window: ``O(T)`` pairs in
    all, no dense per-row products), on the first :meth:`gram` (the convex path never needs
    it).

    Args:
        parts: the constant Jacobians of the terms (each with at least one active step).
        horizon: ``T``.
        n: state size.
        order: block order of the band.

    Raises:
        ShapeError: a row whose nonzero entries span more than ``order`` steps of
            ``x_{1:T}``.
    """

    def __init__(self, parts: list[AffineJacobian], horizon: int, n: int, order: int) -> None:
        like = parts[0].jac
        dev = like.device
        self.dtype = like.dtype
        self.horizon, self.n, self.order = horizon, n, order
        self.slices: list[tuple[int, int, int]] = []  # (start, R, m) per term
        rows_l, cols_l, vals_l = [], [], []
        start = 0
        take = torch.index_select  # (much faster than advanced indexing on the CPU)
        for aff in parts:
            jac = aff.jac[0]  # (R, m, K, n)
            r, m, kw = jac.shape[:3]
            vv = jac.reshape(-1)
            nz = torch.nonzero(vv).flatten()  # in row order, then window slot, then state
            row = torch.div(nz, kw * n, rounding_mode="floor")  # (the term's row r m + i)
            slot = torch.div(nz, n, rounding_mode="floor") - row * kw
            window = torch.div(row, m, rounding_mode="floor")
            state = take(aff.index.to(dev).reshape(-1), 0, window * kw + slot)
            rows_l.append(row + start)
            cols_l.append(state * n + (nz - torch.div(nz, n, rounding_mode="floor") * n))
            vals_l.append(take(vv, 0, nz))
            self.slices.append((start, r, m))
            start += r * m
        self.rows = start
        rows_t, cols_t, vals_t = torch.cat(rows_l), torch.cat(cols_l), torch.cat(vals_l)
        self._entries = (rows_t, cols_t, vals_t)
        self._check_span(rows_t, cols_t)
        self.mat = sparse_csr(rows_t, cols_t, vals_t, (start, (horizon + 1) * n))
        inner = cols_t >= n  # the columns of x_{1:T}: Jᵀ v leaves x_0 out
        self.mat_t = sparse_csr(
            cols_t[inner] - n, rows_t[inner], vals_t[inner], (horizon * n, start)
        )
        self.band_size = horizon * (order + 1) * n * n
        self._gram_t: torch.Tensor | None = None
        # float64 on the CPU: the same CSR arrays as scipy matrices (see values)
        self._host: tuple[sp.csr_matrix, sp.csr_matrix] | None = None
        if self.dtype == torch.float64 and dev.type == "cpu":
            self._host = (_scipy_csr(self.mat), _scipy_csr(self.mat_t))

    def _check_span(self, rows: torch.Tensor, cols: torch.Tensor) -> None:
        """Raise where a row's entries on ``x_{1:T}`` span more steps than the band order."""
        state = torch.div(cols, self.n, rounding_mode="floor")
        inner = state >= 1
        hi = torch.full((self.rows,), -1, dtype=state.dtype, device=state.device)
        lo = torch.full((self.rows,), self.horizon + 1, dtype=state.dtype, device=state.device)
        hi.scatter_reduce_(0, rows, torch.where(inner, state, -1), "amax")
        lo.scatter_reduce_(0, rows, torch.where(inner, state, self.horizon + 1), "amin")
        if bool(((hi - lo) > self.order).any()):
            raise ShapeError(
                f"an affine term spans more than the band order {self.order}; build the "
                "band with order ≥ the largest window order"
            )

    @property
    def gram_t(self) -> torch.Tensor:
        """The sparse ``(T (k+1) n n, rows)`` map of row weights to lower band entries."""
        if self._gram_t is None:
            pos, row, outer = self._pairs()
            self._gram_t = sparse_csr(pos, row, outer, (self.band_size, self.rows))
        return self._gram_t

    def _pairs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(pos, ρ, a_ρi a_ρj)`` for the pairs of nonzero entries of each row ρ that land in
        the lower band of ``x_{1:T}``: entry ``(a, p) × (c, q)`` of row ρ goes to block
        ``(s_a, s_c)``, ``s_a ≥ s_c ≥ 1`` (flat position ``pos`` of the band data).

        Generated row by row in the row's entry order, so that a sum over them, in their order,
        is the sum of the dense per-row outer products (masked) in theirs.
        """
        rows, cols, vals = self._entries
        n, k1 = self.n, self.order + 1
        take = torch.index_select  # (much faster than advanced indexing on the CPU)
        counts = torch.bincount(rows, minlength=self.rows)  # nonzeros per row
        first_of_row = torch.cumsum(counts, 0) - counts
        per_entry = take(counts, 0, rows)  # each entry pairs with every entry of its row
        a = torch.repeat_interleave(per_entry)  # entry a, repeated per_entry[a] times
        group = torch.cumsum(per_entry, 0) - per_entry
        within = torch.arange(a.numel(), device=rows.device) - take(group, 0, a)
        c = take(first_of_row, 0, take(rows, 0, a)) + within
        state = torch.div(cols, n, rounding_mode="floor")
        sa, sc = take(state, 0, a), take(state, 0, c)
        keep = torch.nonzero((sc >= 1) & (sa >= sc)).flatten()
        a, c, sa, sc = take(a, 0, keep), take(c, 0, keep), take(sa, 0, keep), take(sc, 0, keep)
        outer = take(vals, 0, a) * take(vals, 0, c)
        p = cols - state * n
        pos = ((sa - 1) * k1 + (sa - sc)) * (n * n) + take(p, 0, a) * n + take(p, 0, c)
        return pos, take(rows, 0, a), outer.to(self.dtype)

    def band_gram(self, d: torch.Tensor) -> torch.Tensor:
        """``Σ_ρ d_ρ a_ρ a_ρᵀ`` for row weights ``d (rows,)`` by one scatter-add over the
        rows' entry pairs, as ``(T, k+1, n, n)`` band data (for a matrix built once: no map
        is stored; :meth:`gram` is the repeated form)."""
        pos, row, outer = self._pairs()
        flat = outer.new_zeros(self.band_size)
        flat.index_add_(0, pos, torch.index_select(d.to(outer), 0, row) * outer)
        return flat.reshape(self.horizon, self.order + 1, self.n, self.n)

    @property
    def host(self) -> tuple[sp.csr_matrix, sp.csr_matrix] | None:
        """The matrix and its transpose over ``x_{1:T}`` as scipy CSR on the same arrays
        (float64 on the CPU; ``None`` otherwise)."""
        return self._host

    def _product(self, which: int, dense: torch.Tensor) -> torch.Tensor:
        """``M dense`` for ``M`` the matrix (0) or its transpose over ``x_{1:T}`` (1), and
        ``dense (cols, B)``.

        On the CPU in float64 by scipy's CSR product on the same arrays: each entry is its
        row's sum in the row's order, as torch's product gives it (the same bits; tested), at
        a tenth of torch's fixed cost per product on small matrices.
        """
        host = self._host
        if host is not None and dense.device.type == "cpu" and dense.dtype == torch.float64:
            if not dense.requires_grad:
                return torch.from_numpy(host[which] @ dense.numpy())
        return torch.sparse.mm(self.mat_t if which else self.mat, dense)

    def values(self, x: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """``A vec(x) + a``: ``(B, rows)`` for ``x (B, T+1, n)`` and offsets ``(B, rows)``."""
        return self._product(0, x.reshape(x.shape[0], -1).T).T + offset

    def rmatvec(self, v: torch.Tensor) -> torch.Tensor:
        """``Aᵀ v`` over ``x_{1:T}``: ``(B, T, n)`` for ``v (B, rows)``."""
        out = self._product(1, v.T).T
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
