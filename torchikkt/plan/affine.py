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

import numpy as np
import scipy.sparse as sp
import torch

from ..errors import ShapeError
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian

__all__ = [
    "AffineJacobian",
    "AffineRows",
    "StackedConstraints",
    "csr_arrays",
    "sparse_csr",
    "term_jacobian",
]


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


def csr_arrays(
    rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, shape
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(indptr, indices, data)`` of the CSR matrix of COO triplets (duplicates summed).

    The triplets are sorted by row and column (stably: not at all where they already are)
    and the values at a repeated position summed in their order (one pass from 0 in
    their order, as torch's ``index_add_`` on the CPU sums them): the matrix that coalescing gives,
    without its work. On the host, in numpy: the planner builds these once per preparation,
    where a few dozen small torch operations cost more than the arrays' sizes.

    Raises:
        ShapeError: an entry outside ``shape``.
    """
    n_rows, n_cols = int(shape[0]), int(shape[1])
    rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
    vals = np.asarray(vals)
    if rows.size and (
        min(rows.min(), cols.min()) < 0 or rows.max() >= n_rows or cols.max() >= n_cols
    ):
        raise ShapeError(f"sparse entries outside the shape {tuple(shape)}")
    key = rows * n_cols + cols
    if key.size > 1:
        if not bool((key[1:] >= key[:-1]).all()):
            order = np.argsort(key, kind="stable")
            key, rows, cols, vals = key[order], rows[order], cols[order], vals[order]
        repeated = key[1:] == key[:-1]
        if bool(repeated.any()):  # repeated positions: summed in their order
            inverse = np.concatenate([[0], np.cumsum(~repeated)])
            key = key[np.concatenate([[True], ~repeated])]
            summed = np.zeros(key.size, dtype=vals.dtype)
            np.add.at(summed, inverse, vals)  # (unbuffered: one pass in index order)
            vals = summed
            rows, cols = key // n_cols, key % n_cols
    indptr = np.zeros(n_rows + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n_rows), out=indptr[1:])
    return indptr, cols, vals


def sparse_csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape) -> torch.Tensor:
    """A torch sparse CSR matrix from COO triplets (duplicates summed, see
    :func:`csr_arrays`), on the device of ``vals``.

    torch warns once per process that its sparse CSR support is in beta (a ``UserWarning``
    from the first CSR tensor). The planner makes one only where it multiplies by torch
    (:meth:`AffineRows.mat`: off the CPU, outside float64 or with gradients); on the CPU in
    float64 its products are scipy's on the same arrays (:attr:`AffineRows.host`).
    """
    indptr, idx, data = csr_arrays(
        rows.detach().cpu().numpy(), cols.detach().cpu().numpy(), vals.detach().cpu().numpy(), shape
    )
    return _torch_csr((indptr, idx, data), shape, vals.device)


def _torch_csr(arrays, shape, device) -> torch.Tensor:
    indptr, idx, data = (torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in arrays)
    # (the invariants hold by construction: sorted distinct positions inside the shape)
    return torch.sparse_csr_tensor(
        indptr, idx, data, (int(shape[0]), int(shape[1])), check_invariants=False
    )


def _scipy_csr(arrays, shape) -> sp.csr_matrix:
    """scipy's CSR matrix on the CSR arrays (float64)."""
    indptr, idx, data = arrays
    return sp.csr_matrix((data, idx, indptr), shape=(int(shape[0]), int(shape[1])))


class AffineRows:
    """Affine terms stacked row by row into constant sparse matrices.

    The rows of the terms (``R m`` each, in order) form one matrix ``A`` over the flat
    trajectory ``vec(x_{0:T})``, so that the values of all of them are one sparse product
    ``A vec(x) + a(y)``, ``Aᵀ v`` (over ``x_{1:T}``) is another, and so is the weighted Gram
    ``Σ_ρ d_ρ a_ρ a_ρᵀ`` of the rows, straight into the lower block band of order ``order``
    (:class:`~torchikkt.plan.banded.BlockBandedMatrix` layout). This replaces a handful of
    small tensor operations per term and evaluation by one product for all terms.

    The matrices are built once, as CSR arrays on the host (:func:`csr_arrays`). On the CPU
    in float64 every product is scipy's on those arrays (:attr:`host`: each entry its row's
    sum in the row's order, as torch's CSR product gives it, at a tenth of its fixed cost);
    torch's CSR tensors (:attr:`mat`, :attr:`mat_t`) are made on first use elsewhere.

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
        self.device = like.device
        self.dtype = like.dtype
        self.horizon, self.n, self.order = horizon, n, order
        self.slices: list[tuple[int, int, int]] = []  # (start, R, m) per term
        rows_l, cols_l, vals_l = [], [], []
        start = 0
        for aff in parts:
            jac = aff.jac[0].detach().cpu().numpy()  # (R, m, K, n)
            r, m, kw = jac.shape[:3]
            vv = jac.reshape(-1)
            nz = np.flatnonzero(vv)  # in row order, then window slot, then state
            row = nz // (kw * n)  # (the term's row r m + i)
            slot = nz // n - row * kw
            state = aff.index.cpu().numpy().reshape(-1)[(row // m) * kw + slot]
            rows_l.append(row + start)
            cols_l.append(state * n + nz % n)
            vals_l.append(vv[nz])
            self.slices.append((start, r, m))
            start += r * m
        self.rows = start
        rows_a, cols_a, vals_a = (
            np.concatenate(rows_l),
            np.concatenate(cols_l),
            np.concatenate(vals_l),
        )
        self._entries = (rows_a, cols_a, vals_a)
        self._check_span(rows_a, cols_a)
        self.shape = (start, (horizon + 1) * n)
        self.shape_t = (horizon * n, start)
        self.csr = csr_arrays(rows_a, cols_a, vals_a, self.shape)
        self._csr_t: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (see csr_t)
        self.band_size = horizon * (order + 1) * n * n
        self._torch: dict[str, torch.Tensor] = {}  # mat, mat_t, gram_t: made on first use
        self._gram_host: sp.csr_matrix | None = None
        # float64 on the CPU: the same CSR arrays as scipy matrices (see values), each made
        # on its first product (scipy's constructor costs more than the product here)
        self.on_host = self.dtype == torch.float64 and self.device.type == "cpu"
        self._host: list[sp.csr_matrix | None] = [None, None]

    @property
    def csr_t(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The CSR arrays of ``Aᵀ`` over ``x_{1:T}`` (``Jᵀ v`` leaves ``x_0`` out), made on
        first use (the convex path's host products never need them)."""
        if self._csr_t is None:
            rows, cols, vals = self._entries
            inner = cols >= self.n
            self._csr_t = csr_arrays(cols[inner] - self.n, rows[inner], vals[inner], self.shape_t)
        return self._csr_t

    def _check_span(self, rows: np.ndarray, cols: np.ndarray) -> None:
        """Raise where a row's entries on ``x_{1:T}`` span more steps than the band order."""
        state = cols // self.n
        inner = state >= 1
        hi = np.full(self.rows, -1, dtype=np.int64)
        lo = np.full(self.rows, self.horizon + 1, dtype=np.int64)
        np.maximum.at(hi, rows[inner], state[inner])
        np.minimum.at(lo, rows[inner], state[inner])
        if bool(((hi - lo) > self.order).any()):
            raise ShapeError(
                f"an affine term spans more than the band order {self.order}; build the "
                "band with order ≥ the largest window order"
            )

    def _tensor(self, name: str) -> torch.Tensor:
        got = self._torch.get(name)
        if got is None:
            if name == "gram_t":
                pos, row, outer = self._pairs()
                arrays, shape = csr_arrays(pos, row, outer, self._gram_shape), self._gram_shape
            else:
                arrays, shape = (
                    (self.csr, self.shape) if name == "mat" else (self.csr_t, self.shape_t)
                )
            got = self._torch[name] = _torch_csr(arrays, shape, self.device)
        return got

    @property
    def mat(self) -> torch.Tensor:
        """``A`` as a torch sparse CSR ``(rows, (T+1) n)`` (made on first use)."""
        return self._tensor("mat")

    @property
    def mat_t(self) -> torch.Tensor:
        """``Aᵀ`` over ``x_{1:T}`` as a torch sparse CSR ``(T n, rows)`` (made on first use)."""
        return self._tensor("mat_t")

    @property
    def _gram_shape(self) -> tuple[int, int]:
        return (self.band_size, self.rows)

    @property
    def gram_t(self) -> torch.Tensor:
        """The sparse ``(T (k+1) n n, rows)`` map of row weights to lower band entries."""
        return self._tensor("gram_t")

    def _pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(pos, ρ, a_ρi a_ρj)`` for the pairs of nonzero entries of each row ρ that land in
        the lower band of ``x_{1:T}``: entry ``(a, p) × (c, q)`` of row ρ goes to block
        ``(s_a, s_c)``, ``s_a ≥ s_c ≥ 1`` (flat position ``pos`` of the band data).

        Generated row by row in the row's entry order, so that a sum over them, in their order,
        is the sum of the dense per-row outer products (masked) in theirs.
        """
        rows, cols, vals = self._entries
        n, k1 = self.n, self.order + 1
        counts = np.bincount(rows, minlength=self.rows)  # nonzeros per row
        first_of_row = np.cumsum(counts) - counts
        per_entry = counts[rows]  # each entry pairs with every entry of its row
        a = np.repeat(np.arange(rows.size), per_entry)  # entry a, per_entry[a] times
        group = np.cumsum(per_entry) - per_entry
        c = first_of_row[rows[a]] + (np.arange(a.size) - group[a])
        state = cols // n
        sa, sc = state[a], state[c]
        keep = np.flatnonzero((sc >= 1) & (sa >= sc))
        a, c, sa, sc = a[keep], c[keep], sa[keep], sc[keep]
        outer = vals[a] * vals[c]
        p = cols - state * n
        pos = ((sa - 1) * k1 + (sa - sc)) * (n * n) + p[a] * n + p[c]
        return pos, rows[a], outer

    def band_gram(self, d: torch.Tensor) -> torch.Tensor:
        """``Σ_ρ d_ρ a_ρ a_ρᵀ`` for row weights ``d (rows,)`` by one sequential sum over the
        rows' entry pairs, as ``(T, k+1, n, n)`` band data (for a matrix built once: no map
        is stored; :meth:`gram` is the repeated form)."""
        pos, row, outer = self._pairs()
        weights = d.detach().cpu().numpy().astype(outer.dtype, copy=False)[row] * outer
        flat = np.zeros(self.band_size, dtype=outer.dtype)
        np.add.at(flat, pos, weights)  # (unbuffered: one pass in the pairs' order)
        band = torch.from_numpy(flat).to(self.device)
        return band.reshape(self.horizon, self.order + 1, self.n, self.n)

    @property
    def host(self) -> tuple[sp.csr_matrix, sp.csr_matrix] | None:
        """The matrix and its transpose over ``x_{1:T}`` as scipy CSR on the same arrays
        (float64 on the CPU; ``None`` otherwise)."""
        if not self.on_host:
            return None
        return self._host_mat(0), self._host_mat(1)

    def _host_mat(self, which: int) -> sp.csr_matrix:
        got = self._host[which]
        if got is None:
            arrays, shape = (self.csr_t, self.shape_t) if which else (self.csr, self.shape)
            got = self._host[which] = _scipy_csr(arrays, shape)
        return got

    def _on_host(self, dense: torch.Tensor) -> bool:
        return (
            self.on_host
            and dense.is_cpu
            and dense.dtype == torch.float64
            and not dense.requires_grad
        )

    def _product(self, which: int, dense: torch.Tensor) -> torch.Tensor:
        """``M dense`` for ``M`` the matrix (0) or its transpose over ``x_{1:T}`` (1), and
        ``dense (cols, B)``: scipy's product on the CPU in float64 (see the class), else
        torch's."""
        if self._on_host(dense):
            return torch.from_numpy(self._host_mat(which) @ dense.numpy())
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
        dt = d.T
        if self._on_host(dt):
            if self._gram_host is None:
                pos, row, outer = self._pairs()
                arrays = csr_arrays(pos, row, outer, self._gram_shape)
                self._gram_host = _scipy_csr(arrays, self._gram_shape)
            return torch.from_numpy(self._gram_host @ dt.numpy()).T
        return torch.sparse.mm(self.gram_t, dt).T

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
