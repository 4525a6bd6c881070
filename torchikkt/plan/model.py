"""The evaluation model of the planner: cost and constraints of a batch of scenes.

:class:`Model` evaluates, for trajectories ``x`` of some of the scenes ``y`` of a planning
call, the cost ``f`` with its gradient and Gauss-Newton (or exact) Hessian in block-banded form,
and the constraint values with their window Jacobians. Affine terms keep their constant
Jacobian and per-scene offset (:class:`_TermCache`) and are stacked into constant sparse
matrices (:class:`_AffineRows`: the affine equalities, the affine inequalities and the affine
features with constant weights, each evaluated by one sparse product); the other terms of a
squared-feature cost are evaluated term by term (skipping zero weights); other costs by
autograd.
"""

from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import torch

from ..costs.base import Cost, Residual
from ..costs.squared import SquaredFeatureCost
from ..errors import ShapeError
from ..problem.problem import Problem
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian, repeat_rows, tile_rows
from .banded import BlockBandedMatrix
from .options import PlanOptions


@dataclass
class _Eval:
    f: torch.Tensor  # (B,)
    eq: list[TermValue]
    ineq: list[TermValue]
    grad_f: torch.Tensor | None = None  # (B, T, n)
    hess_f: BlockBandedMatrix | None = None
    fused: _Fused | None = None  # the stacked affine constraints (same for every evaluation)
    # the cost's second-order part ``Σ 2 w φ ∇²φ`` when asked for apart from ``hess_f``
    # (``evaluate(split_curvature=True)``; then ``hess_f`` is the Gauss-Newton matrix)
    curv_f: BlockBandedMatrix | None = None


def _jac(tv: TermValue) -> WindowJacobian:
    """``tv.jacobian`` of an evaluation with derivatives (which always has one)."""
    assert tv.jacobian is not None
    return tv.jacobian


def _is_linear_term(term: Term) -> bool:
    """Whether ``term`` declares itself affine (:attr:`~torchikkt.problem.Term.affine`)."""
    return bool(term.affine)


def _window_hessian(
    term: Term,
    x: torch.Tensor,
    y: torch.Tensor,
    weights: torch.Tensor,
    keep: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ_i ω_{r,i} ∇² term_i`` per window: ``(B, R, K, n, K, n)`` and the index ``(R, K)``.

    ``keep (R,)`` (bool) restricts it to some of the term's steps (``weights`` are given for
    all of them); the returned blocks and index are those of the kept steps.
    """
    steps, index, tt = term.window_data(x.shape[1] - 1, x.device, x.dtype)
    if keep is not None:
        index, tt, weights = index[keep], tt[keep], weights[:, keep]
    b, r, k1, n = x.shape[0], index.shape[0], index.shape[1], x.shape[2]
    windows = x[:, index].reshape(b * r, k1, n)
    t = tile_rows(tt, b)
    yy = repeat_rows(y, r)
    flat = term.window_hessian(windows, yy, t, weights.reshape(b * r, -1))
    hess = flat.reshape(b, r, k1, n, k1, n)
    return hess, index


_CURVATURE_RTOL = 1e-12
"""Windows whose weight is below this fraction of the cost's largest weight skip their
second-order Hessian terms (``Σ w φ ∇²φ``; a Hessian approximation of relative size below
1e-12, while the objective and its gradient stay exact, so the solution does not move)."""


class _AffineJacobian:
    """The constant Jacobian of an affine term (:attr:`~torchikkt.problem.Term.affine`).

    An affine term is ``A(t) x̃ + b(y, t)``: its Jacobian does not depend on the scene, so it
    is computed once per planner; the offset ``b`` is evaluated per call.
    """

    def __init__(self, term: Term, zero: torch.Tensor, y1: torch.Tensor) -> None:
        tv = term.evaluate(zero, y1)
        assert tv.jacobian is not None  # evaluate(jacobian=True) always returns one
        self.steps = tv.steps
        self.jac = tv.jacobian.values[:1].to(zero).clone()  # (1, R, m, K, n)
        self.index = tv.jacobian.index
        self.horizon = tv.jacobian.horizon


def _csr(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, shape) -> torch.Tensor:
    """A sparse CSR matrix from COO triplets (duplicates summed)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # torch: "sparse CSR support is in beta"
        coo = torch.sparse_coo_tensor(
            torch.stack([rows, cols]), vals, shape, check_invariants=True
        ).coalesce()
        return coo.to_sparse_csr()


class _AffineRows:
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

    def __init__(self, parts: list[_AffineJacobian], horizon: int, n: int, order: int) -> None:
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
        self.mat = _csr(rows_t, cols_t, vals_t, (start, (horizon + 1) * n))
        inner = cols_t >= n  # the columns of x_{1:T}: Jᵀ v leaves x_0 out
        self.mat_t = _csr(cols_t[inner] - n, rows_t[inner], vals_t[inner], (horizon * n, start))
        self.band_size = horizon * k1 * n * n
        self.gram_t = _csr(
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
class _Fused:
    """The stacked affine equality and inequality terms of a problem.

    ``eq_pos`` / ``ineq_pos``: the positions of the stacked terms in the problem's lists.
    """

    eq: _AffineRows | None
    eq_pos: list[int]
    ineq: _AffineRows | None
    ineq_pos: list[int]

    def flat(self, lists: list[torch.Tensor], pos: list[int]) -> torch.Tensor:
        b = lists[pos[0]].shape[0]
        parts = [lists[i].reshape(b, -1) for i in pos]
        return parts[0] if len(parts) == 1 else torch.cat(parts, 1)


class _TermCache:
    """Evaluates one term; affine terms reuse their constant Jacobian and per-scene offset."""

    def __init__(
        self, term: Term, x: torch.Tensor, y: torch.Tensor, affine: _AffineJacobian | None = None
    ) -> None:
        self.term = term
        self.linear = _is_linear_term(term)
        self.y = y
        if self.linear:
            if affine is None:
                affine = _AffineJacobian(term, torch.zeros_like(x[:1]), y[:1])
            self.steps = affine.steps
            self.jac = affine.jac
            self.index = affine.index
            self.horizon = affine.horizon
            # the value at x = 0, (B_all, R, m)
            self.offset = term.evaluate(torch.zeros_like(x), y, jacobian=False).values.to(x)

    def evaluate(self, x: torch.Tensor, scenes: torch.Tensor, jacobian: bool) -> TermValue:
        if not self.linear:
            tv = self.term.evaluate(x, self.y[scenes], jacobian=jacobian)
            jac = tv.jacobian
            if tv.values.dtype != x.dtype or (jac is not None and jac.values.dtype != x.dtype):
                # a user function (or an analytic Jacobian) promoted the dtype
                if jac is not None:
                    jac = dataclasses.replace(jac, values=jac.values.to(x.dtype))
                tv = TermValue(tv.term, tv.steps, tv.values.to(x.dtype), jac)
            return tv
        b = x.shape[0]
        if self.jac.shape[1] == 0:
            values = self.offset[scenes]
        else:
            values = torch.einsum("rmkn,brkn->brm", self.jac[0], x[:, self.index])
            values = values + self.offset[scenes]
        jac = None
        if jacobian:
            jac = WindowJacobian(self.jac.expand(b, *self.jac.shape[1:]), self.index, self.horizon)
        return TermValue(self.term, self.steps, values, jac)


def _is_squared(cost: Cost) -> bool:
    """Squared-feature costs whose residuals the planner evaluates itself (the fast path)."""
    return (
        isinstance(cost, SquaredFeatureCost)
        and type(cost).residuals is SquaredFeatureCost.residuals
        and type(cost).forward is SquaredFeatureCost.forward
    )


class _Prepared:
    """What the planner prepares once per (cost, problem, options, dtype, device).

    The band order, the feature weights of a squared-feature cost (zero ones skipped), the
    constant Jacobians of affine terms, the constant Gauss-Newton matrix of the affine weighted
    features and the constant Gram matrix ``Σ J_hᵀ J_h`` of the affine equality constraints.

    Args:
        cost: the cost.
        problem: the constraints.
        opts: the options.
        x1: ``(1, T+1, n)`` a trajectory (dtype and device of the plans; for a general cost
            with residuals, its residual orders).
        y1: ``(1, p)`` a scene.
    """

    def __init__(
        self, cost: Cost, problem: Problem, opts: PlanOptions, x1: torch.Tensor, y1: torch.Tensor
    ) -> None:
        self.cost = cost
        self.problem = problem
        self.opts = opts
        self.dtype, self.device = x1.dtype, x1.device
        self.horizon = x1.shape[1] - 1
        self.n = x1.shape[2]
        zero = torch.zeros_like(x1)
        self.squared = _is_squared(cost)
        orders = [t.order for t in problem.equalities + problem.inequalities]
        with torch.no_grad():
            self.affine: dict[int, _AffineJacobian] = {
                id(t): _AffineJacobian(t, zero, y1)
                for t in problem.equalities + problem.inequalities
                if _is_linear_term(t)
            }
            if self.squared:
                assert isinstance(cost, SquaredFeatureCost)  # _is_squared says so
                self.residual = True
                orders += [t.order for t in cost.features]
                self.snapshot = [w.detach().clone() for w in cost.feature_weights()]
                # Features whose weights are all zero add nothing to f, ∇f or ∇²f: skip them
                # (learned costs keep many candidate features at exactly zero weight).
                pairs = [
                    (t, w.to(x1))
                    for t, w in zip(cost.features, self.snapshot)
                    if bool((w != 0).any())
                ]
                self.feature_terms = [t for t, _ in pairs]
                self.weights = [w for _, w in pairs]
                top = max((float(w.abs().max()) for w in self.weights), default=0.0)
                self.curvature_floor = _CURVATURE_RTOL * top
                for t in self.feature_terms:
                    if _is_linear_term(t):
                        self.affine[id(t)] = _AffineJacobian(t, zero, y1)
            else:
                blocks = cost.residuals(x1, y1)
                self.residual = blocks is not None
                if blocks is not None:
                    orders += [blk.jacobian.values.shape[3] - 1 for blk in blocks]
        # learnable parameters of the affine terms (their Jacobians are cached)
        self.term_params = [
            prm.detach().clone() for t in self._affine_terms() for prm in t.learnable_parameters()
        ]
        if self.residual:
            self.cost_order = max(orders) if orders else 0
        else:
            mode = opts.general_hessian
            if mode == "auto":
                mode = "dense" if self.horizon * self.n <= 1500 else "banded"
            if mode == "dense":
                self.cost_order = self.horizon - 1
            else:
                base = max([t.order for t in problem.terms] + [0])
                self.cost_order = base if opts.cost_order is None else opts.cost_order
            orders.append(self.cost_order)
        self.order = min(max(orders), self.horizon - 1)
        with torch.no_grad():
            self._constant_matrices()
            self._fuse()
        self.penalty_ratio: torch.Tensor | None = None  # see _Model.penalty_scale
        # per feature: (some, every, mask) of its steps above the curvature floor, where its
        # weights do not depend on the scene (see _Model._curvature_steps)
        self.curvature_steps: dict[int, tuple[bool, bool, torch.Tensor]] = {}

    def _zeros(self) -> BlockBandedMatrix:
        return BlockBandedMatrix.zeros(
            1, self.horizon, self.n, self.order, dtype=self.dtype, device=self.device
        )

    def _constant_matrices(self) -> None:
        # 2 Σ Jᵀ diag(w) J of the affine features with scene-independent weights
        self.const_features: set[int] = set()
        self.const_hess: BlockBandedMatrix | None = None
        if self.squared:
            for i, (t, w) in enumerate(zip(self.feature_terms, self.weights)):
                aff = self.affine.get(id(t))
                if aff is None or w.ndim != 1 or aff.jac.shape[1] == 0:
                    continue
                if self.const_hess is None:
                    self.const_hess = self._zeros()
                jac = WindowJacobian(aff.jac, aff.index, aff.horizon)
                self.const_hess.add_gram(jac, 2.0 * w[None])
                self.const_features.add(i)
        # Σ J_hᵀ J_h of the affine equalities (the penalty μ multiplies it)
        self.eq_gram: BlockBandedMatrix | None = None
        self.const_eq: set[int] = set()
        for i, t in enumerate(self.problem.equalities):
            aff = self.affine.get(id(t))
            if aff is None or aff.jac.shape[1] == 0:
                continue
            if self.eq_gram is None:
                self.eq_gram = self._zeros()
            self.eq_gram.add_gram(
                WindowJacobian(aff.jac, aff.index, aff.horizon),
                aff.jac.new_ones(aff.jac.shape[:3]),
            )
            self.const_eq.add(i)

    def _stack(self, terms: list[Term], pos: list[int]) -> _AffineRows | None:
        if not pos:
            return None
        parts = [self.affine[id(terms[i])] for i in pos]
        return _AffineRows(parts, self.horizon, self.n, self.order)

    def _fuse(self) -> None:
        """Stack the affine constraints, and the affine features with constant weights."""

        def stacked(terms: list[Term]) -> list[int]:
            return [
                i
                for i, t in enumerate(terms)
                if id(t) in self.affine and self.affine[id(t)].jac.shape[1] > 0
            ]

        eqs, ineqs = self.problem.equalities, self.problem.inequalities
        eq_pos, ineq_pos = stacked(eqs), stacked(ineqs)
        self.fused = _Fused(
            self._stack(eqs, eq_pos), eq_pos, self._stack(ineqs, ineq_pos), ineq_pos
        )
        # the affine features of the constant Gauss-Newton matrix: f = Σ_ρ w_ρ r_ρ², r = F x + φ
        self.feature_pos: list[int] = sorted(self.const_features)
        self.feature_rows: _AffineRows | None = None
        self.feature_row_weights: torch.Tensor | None = None
        if self.feature_pos:
            self.feature_rows = self._stack(self.feature_terms, self.feature_pos)
            m_of = [self.affine[id(self.feature_terms[i])].jac.shape[2] for i in self.feature_pos]
            self.feature_row_weights = torch.cat(
                [self.weights[i].repeat_interleave(m) for i, m in zip(self.feature_pos, m_of)]
            )

    def _affine_terms(self) -> list[Term]:
        terms = self.problem.equalities + self.problem.inequalities
        if self.squared:
            terms = terms + self.feature_terms
        return [t for t in terms if id(t) in self.affine]

    def matches(self, x: torch.Tensor) -> bool:
        """Whether this preparation still fits trajectories like ``x``, the cost's weights and
        the learnable parameters of the affine terms."""
        if x.dtype != self.dtype or x.device != self.device:
            return False
        now = [prm.detach() for t in self._affine_terms() for prm in t.learnable_parameters()]
        if len(now) != len(self.term_params) or not all(
            torch.equal(a, b) for a, b in zip(now, self.term_params)
        ):
            return False
        if self.squared:
            assert isinstance(self.cost, SquaredFeatureCost)  # _is_squared says so
            now = self.cost.feature_weights()
            return len(now) == len(self.snapshot) and all(
                torch.equal(a.detach(), b) for a, b in zip(now, self.snapshot)
            )
        return True


class _Model:
    """Cost and constraints of one planning call over a batch of scenes ``y``.

    All evaluations take the indices ``scenes`` of the scenes that ``x`` belongs to.
    ``prepared`` holds what does not depend on the scenes (built here when not given).
    """

    def __init__(
        self,
        cost: Cost,
        problem: Problem,
        opts: PlanOptions,
        x: torch.Tensor,
        y: torch.Tensor,
        prepared: _Prepared | None = None,
    ) -> None:
        if prepared is None:
            prepared = _Prepared(cost, problem, opts, x[:1], y[:1])
        self.prepared = prepared
        self.cost = cost
        self.problem = problem
        self.opts = opts
        self.y = y
        self.horizon = prepared.horizon
        self.n = prepared.n
        self.squared = prepared.squared
        self.residual = prepared.residual
        self.cost_order = prepared.cost_order
        self.order = prepared.order
        aff = prepared.affine
        with torch.no_grad():
            self.eq = [_TermCache(t, x, y, aff.get(id(t))) for t in problem.equalities]
            self.ineq = [_TermCache(t, x, y, aff.get(id(t))) for t in problem.inequalities]
            if self.squared:
                self.feature_terms = prepared.feature_terms
                self.weights = prepared.weights
                self.curvature_floor = prepared.curvature_floor
                self.features = [_TermCache(t, x, y, aff.get(id(t))) for t in self.feature_terms]
            fused = prepared.fused
            b_all = y.shape[0]

            def offsets(caches: list[_TermCache], pos: list[int]) -> torch.Tensor | None:
                if not pos:
                    return None
                return torch.cat([caches[i].offset.reshape(b_all, -1) for i in pos], 1)

            self.eq_offset = offsets(self.eq, fused.eq_pos)
            self.ineq_offset = offsets(self.ineq, fused.ineq_pos)
            self.feature_offset = (
                offsets(self.features, prepared.feature_pos) if self.squared else None
            )
        self.curvature_features = self.squared
        # every term affine (a quadratic cost, affine constraints): derivatives are as cheap as
        # values, the Hessian of the cost is constant
        self.affine = self.squared and all(
            _is_linear_term(t)
            for t in list(self.feature_terms) + problem.equalities + problem.inequalities
        )

    def all_scenes(self) -> torch.Tensor:
        return torch.arange(self.y.shape[0], device=self.y.device)

    def penalty_scale(self, x: torch.Tensor) -> torch.Tensor:
        """Mean cost curvature over mean squared constraint-gradient norm, per scene ``(B,)``.

        Where both are constants (every term affine, the cost's Gauss-Newton matrix the
        prepared constant one) the ratio is computed once per preparation.
        """
        prep = self.prepared
        if self.affine and len(prep.const_features) == len(self.feature_terms):
            if prep.penalty_ratio is None:
                prep.penalty_ratio = self._penalty_scale(x[:1])
            return prep.penalty_ratio.expand(x.shape[0]).clone()
        return self._penalty_scale(x)

    def _penalty_scale(self, x: torch.Tensor) -> torch.Tensor:
        ev = self.evaluate(x, torch.arange(x.shape[0], device=x.device), derivatives=True)
        assert ev.hess_f is not None  # derivatives=True
        s_f = ev.hess_f.diagonal().abs().mean(1)
        rows = [
            _jac(v).values.pow(2).sum((3, 4)).flatten(1)
            for v in ev.eq + ev.ineq
            if v.values.shape[1] > 0
        ]
        s_c = torch.cat(rows, 1).mean(1) if rows else torch.ones_like(s_f)
        ratio = s_f / s_c
        return torch.where(torch.isfinite(ratio) & (ratio > 0), ratio, torch.ones_like(ratio))

    # --- values ---------------------------------------------------------------------------

    def objective(self, x: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
        """``f(x, y)`` of the given scenes ``(B,)``."""
        with torch.no_grad():
            if self.squared:
                f = self._fused_features(x, scenes)[0]
                skip = self.prepared.const_features
                for i, (fc, w) in enumerate(zip(self.features, self.weights)):
                    if i not in skip:
                        vals = fc.evaluate(x, scenes, jacobian=False).values
                        f = f + (vals.pow(2).sum(-1) * w).sum(-1)
                return f
            return self.cost(x, self.y[scenes]).detach().to(x.dtype)

    def evaluate(
        self,
        x: torch.Tensor,
        scenes: torch.Tensor,
        *,
        derivatives: bool,
        curvature: bool = False,
        split_curvature: bool = False,
    ) -> _Eval:
        """Cost, constraints and (optionally) cost gradient, GN/exact Hessian and Jacobians.

        With ``curvature`` and ``split_curvature`` (residual costs), ``hess_f`` is the
        Gauss-Newton matrix and ``curv_f`` the second-order part (``None`` when it is zero).
        """
        fused = self.prepared.fused
        with torch.no_grad():
            eq = self._constraints(
                x, scenes, derivatives, self.eq, fused.eq, fused.eq_pos, self.eq_offset
            )
            ineq = self._constraints(
                x, scenes, derivatives, self.ineq, fused.ineq, fused.ineq_pos, self.ineq_offset
            )
        if not derivatives:
            return _Eval(self.objective(x, scenes), eq, ineq, fused=fused)
        curv = None
        if self.residual:
            f, grad, hess, curv = self._residual_parts(x, scenes, curvature, split_curvature)
        else:
            f, grad, hess = self._general_parts(x, self.y[scenes])
        return _Eval(f, eq, ineq, grad, hess, fused, curv)

    @staticmethod
    def _constraints(x, scenes, jacobian, caches, block, pos, offset) -> list[TermValue]:
        """The terms' values: the stacked affine ones in one product, the others one by one."""
        out: list[TermValue | None] = [None] * len(caches)
        if block is not None:
            b = x.shape[0]
            views = block.split(block.values(x, offset[scenes]))
            for i, values in zip(pos, views):
                c = caches[i]
                jac = None
                if jacobian:
                    jac = WindowJacobian(c.jac.expand(b, *c.jac.shape[1:]), c.index, c.horizon)
                out[i] = TermValue(c.term, c.steps, values, jac)
        return [c.evaluate(x, scenes, jacobian) if v is None else v for c, v in zip(caches, out)]

    def _fused_features(
        self, x: torch.Tensor, scenes: torch.Tensor, gradient: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``f`` (and ``∇f``) of the stacked affine features with constant weights."""
        rows, w = self.prepared.feature_rows, self.prepared.feature_row_weights
        if rows is None or w is None or self.feature_offset is None:
            zero = x.new_zeros(x.shape[0])
            return zero, (x.new_zeros(x.shape[0], self.horizon, self.n) if gradient else None)
        r = rows.values(x, self.feature_offset[scenes])
        wr = w * r
        f = (wr * r).sum(1)
        return f, (rows.rmatvec(2.0 * wr) if gradient else None)

    def _residual_blocks(self, x, scenes) -> list[tuple[int, Residual]]:
        """The residual blocks (with their feature index) not in the stacked affine features."""
        if not self.squared:
            given = self.cost.residuals(x, self.y[scenes])
            assert given is not None  # self.residual: the cost has residuals
            return list(enumerate(given))
        out = []
        skip = self.prepared.const_features
        for i, (fc, w) in enumerate(zip(self.features, self.weights)):
            if i not in skip:
                tv = fc.evaluate(x, scenes, jacobian=True)
                out.append((i, Residual(tv.values, _jac(tv), w)))
        return out

    def _zeros_band(self, x: torch.Tensor) -> BlockBandedMatrix:
        return BlockBandedMatrix.zeros(
            x.shape[0], self.horizon, self.n, self.order, dtype=x.dtype, device=x.device
        )

    def _residual_parts(self, x, scenes, curvature, split=False):
        with torch.no_grad():
            blocks = self._residual_blocks(x, scenes)
            b = x.shape[0]
            if self.squared:
                f, grad_fused = self._fused_features(x, scenes, gradient=True)
                assert grad_fused is not None  # gradient=True
                grad = grad_fused
            else:
                f = x.new_zeros(b)
                grad = x.new_zeros(b, self.horizon, self.n)
            const = self.prepared.const_hess if self.squared else None
            if const is None:
                hess = self._zeros_band(x)
            else:
                hess = BlockBandedMatrix(const.data.expand(b, *const.data.shape[1:]).clone())
            curv: BlockBandedMatrix | None = None
            for i, blk in blocks:  # the stacked affine features are in the constant matrix
                w = blk.weights.to(x)
                w = w.expand(b, -1) if w.ndim == 1 else w
                f = f + (blk.values.pow(2).sum(-1) * w).sum(-1)
                wv = 2.0 * w[..., None] * blk.values  # the gradient's and curvature's weights
                grad = grad + blk.jacobian.rmatvec(wv)
                hess.add_gram(blk.jacobian, 2.0 * w)
                if curvature and self.curvature_features:
                    term = self.feature_terms[i]
                    if _is_linear_term(term):
                        continue
                    some, every, keep = self._curvature_steps(i, blk.weights, w)
                    if some:
                        h, index = _window_hessian(
                            term, x, self.y[scenes], wv, None if every else keep
                        )
                        if not split:
                            hess.add_window_blocks(h, index)
                        else:
                            if curv is None:
                                curv = self._zeros_band(x)
                            curv.add_window_blocks(h, index)
        return f, grad, hess, curv

    def _curvature_steps(
        self, i: int, given: torch.Tensor, w: torch.Tensor
    ) -> tuple[bool, bool, torch.Tensor]:
        """Whether some / every step of feature ``i`` has a weight above the curvature floor
        in some scene, and the mask ``(R,)``; computed once per preparation where the
        weights ``given`` do not depend on the scene (``(R,)``)."""
        cache = self.prepared.curvature_steps if given.ndim == 1 else None
        got = None if cache is None else cache.get(i)
        if got is None:
            keep = (w.abs() > self.curvature_floor).any(0)  # (R,)
            got = (bool(keep.any()), bool(keep.all()), keep)
            if cache is not None:
                cache[i] = got
        return got

    def _general_parts(self, x, y):
        b, horizon, n = x.shape[0], self.horizon, self.n
        k = self.cost_order
        colors = min(2 * k + 1, horizon)
        with torch.enable_grad():
            free = x[:, 1:].detach().clone().requires_grad_(True)
            full = torch.cat([x[:, :1].detach(), free], dim=1)
            fval = self.cost(full, y)
            if fval.shape != (b,):
                raise ShapeError(f"the cost must return shape ({b},), got {tuple(fval.shape)}")
            (grad,) = torch.autograd.grad(fval.sum(), free, create_graph=True)
            probes = x.new_zeros(colors, n, b, horizon, n)
            s = torch.arange(horizon, device=x.device)
            for q in range(n):
                probes[s % colors, q, :, s, q] = 1.0
            probes = probes.reshape(colors * n, b, horizon, n)
            try:
                (hv,) = torch.autograd.grad(
                    grad, free, grad_outputs=probes, retain_graph=True, is_grads_batched=True
                )
            except RuntimeError:
                hv = torch.stack(
                    [
                        torch.autograd.grad(grad, free, grad_outputs=v, retain_graph=True)[0]
                        for v in probes
                    ]
                )
        hv = hv.detach().reshape(colors, n, b, horizon, n)
        order = self.order
        ss = torch.arange(horizon, device=x.device)[:, None]
        dd = torch.arange(order + 1, device=x.device)[None, :]
        col = ss - dd
        color = col % colors
        gathered = hv[color, :, :, ss.expand_as(col), :]  # (T, K, n_q, B, n_p)
        data = gathered.permute(3, 0, 1, 4, 2).contiguous()
        valid = (col >= 0) & (dd <= k)
        data = data * valid.to(data)[None, :, :, None, None]
        diag = data[:, :, 0]
        data[:, :, 0] = 0.5 * (diag + diag.transpose(-1, -2))
        dtype = x.dtype
        return fval.detach().to(dtype), grad.detach().to(dtype), BlockBandedMatrix(data.to(dtype))


# --- functions of an evaluation ------------------------------------------------------


def _bmax(values: list[torch.Tensor], b: int, like: torch.Tensor) -> torch.Tensor:
    parts = [v.reshape(b, -1) for v in values if v.numel() > 0]
    if not parts:
        return like.new_zeros(b)
    return torch.cat(parts, dim=1).amax(dim=1)


def _violation(ev: _Eval) -> torch.Tensor:
    b = ev.f.shape[0]
    return _bmax(
        [v.values.abs() for v in ev.eq] + [v.values.clamp(min=0) for v in ev.ineq], b, ev.f
    )


def _al_merit(ev: _Eval, lam_h, lam_g, mu) -> torch.Tensor:
    m = mu[:, None, None]
    out = ev.f.clone()
    for v, lam in zip(ev.eq, lam_h):
        out = out + (lam * v.values + 0.5 * m * v.values.pow(2)).flatten(1).sum(1)
    for v, lam in zip(ev.ineq, lam_g):
        shifted = (lam + m * v.values).clamp(min=0)
        out = out + ((shifted.pow(2) - lam.pow(2)) / (2.0 * m)).flatten(1).sum(1)
    return out


def _al_multipliers(ev: _Eval, lam_h, lam_g, mu):
    """First-order multiplier estimates ``λ_h + μ h`` and ``max(0, λ_g + μ g)``."""
    m = mu[:, None, None]
    new_h = [lam + m * v.values for v, lam in zip(ev.eq, lam_h)]
    new_g = [(lam + m * v.values).clamp(min=0) for v, lam in zip(ev.ineq, lam_g)]
    return new_h, new_g


def _lagrangian_gradient(ev: _Eval, nu_h, nu_g) -> torch.Tensor:
    """``∇f + J_hᵀ ν_h + J_gᵀ ν_g`` (the stacked affine terms in one product each)."""
    assert ev.grad_f is not None  # an evaluation with derivatives
    grad = ev.grad_f
    done: set[int] = set()
    fused = ev.fused
    if fused is not None:
        if fused.eq is not None:
            grad = grad + fused.eq.rmatvec(fused.flat(list(nu_h), fused.eq_pos))
            done.update(fused.eq_pos)
        if fused.ineq is not None:
            grad = grad + fused.ineq.rmatvec(fused.flat(list(nu_g), fused.ineq_pos))
            done.update(len(ev.eq) + i for i in fused.ineq_pos)
    for j, (v, nu) in enumerate(zip(ev.eq + ev.ineq, list(nu_h) + list(nu_g))):
        if j not in done and v.values.shape[1] > 0:
            grad = grad + _jac(v).rmatvec(nu)
    return grad.clone() if grad is ev.grad_f else grad


def _select(items, idx):
    return [t[idx] for t in items]


def _sub_eval(ev: _Eval, idx) -> _Eval:
    def sub_tv(tv: TermValue) -> TermValue:
        jac = tv.jacobian
        if jac is not None:
            vals = jac.values
            if vals.shape[0] > 0 and vals.stride(0) == 0:  # a shared constant: stay shared
                sel = vals[:1].expand(len(idx), *vals.shape[1:])
            else:
                sel = vals[idx]
            jac = dataclasses.replace(jac, values=sel)
        return TermValue(tv.term, tv.steps, tv.values[idx], jac)

    return _Eval(
        ev.f[idx],
        [sub_tv(v) for v in ev.eq],
        [sub_tv(v) for v in ev.ineq],
        None if ev.grad_f is None else ev.grad_f[idx],
        None if ev.hess_f is None else ev.hess_f.select(idx),
        ev.fused,
        None if ev.curv_f is None else ev.curv_f.select(idx),
    )
