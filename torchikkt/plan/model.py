"""The evaluation model of the planner: cost and constraints of a batch of scenes.

:class:`Model` evaluates, for trajectories ``x`` of some of the scenes ``y`` of a planning
call, the cost ``f`` with its gradient and Gauss-Newton (or exact) Hessian in block-banded form,
and the constraint values with their window Jacobians. Affine terms keep their constant
Jacobian and per-scene offset (:class:`TermCache`) and are stacked into constant sparse
matrices (:class:`AffineRows`: the affine equalities, the affine inequalities and the affine
features with constant weights, each evaluated by one sparse product); the other terms of a
squared-feature cost are evaluated term by term (skipping zero weights); other costs by
autograd.
"""

from __future__ import annotations

import torch

from ..costs.base import Cost, Residual
from ..costs.squared import SquaredFeatureCost
from ..errors import ShapeError
from ..problem.problem import Problem
from ..problem.terms import Term, TermValue
from ..problem.windows import WindowJacobian
from .affine import AffineJacobian, AffineRows, StackedConstraints
from .banded import BlockBandedMatrix
from .evaluation import Evaluation, is_affine, term_jacobian, window_hessian
from .options import PlanOptions
from .shared_terms import SharedValues, evaluate_groups, shared_groups
from .term_cache import SceneFreeOffsets, TermCache

__all__ = ["Model", "Preparation", "TermCache"]


class Preparation:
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
        self.offsets = SceneFreeOffsets()  # the offsets of scene-free affine terms
        self.horizon = x1.shape[1] - 1
        self.n = x1.shape[2]
        zero = torch.zeros_like(x1)
        # a cost that states it is a plain sum of squared features (Cost.sums_squared_features):
        # the planner evaluates its features itself (skipping zero weights, stacking affine ones)
        self.squared_cost = (
            cost if cost.sums_squared_features and isinstance(cost, SquaredFeatureCost) else None
        )
        self.squared = self.squared_cost is not None
        orders = [t.order for t in problem.equalities + problem.inequalities]
        with torch.no_grad():
            self.affine: dict[int, AffineJacobian] = {
                id(t): AffineJacobian(t, zero, y1)
                for t in problem.equalities + problem.inequalities
                if is_affine(t)
            }
            if self.squared_cost is not None:
                squared = self.squared_cost
                self.residual = True
                orders += [t.order for t in squared.features]
                self.snapshot = [w.detach().clone() for w in squared.feature_weights()]
                # Features whose weights are all zero add nothing to f, ∇f or ∇²f: skip them
                # (learned costs keep many candidate features at exactly zero weight).
                pairs = [
                    (t, w.to(x1))
                    for t, w in zip(squared.features, self.snapshot)
                    if bool((w != 0).any())
                ]
                self.feature_terms = [t for t, _ in pairs]
                self.weights = [w for _, w in pairs]
                top = max((float(w.abs().max()) for w in self.weights), default=0.0)
                self.curvature_floor = opts.inner.curvature_rtol * top
                for t in self.feature_terms:
                    if is_affine(t):
                        self.affine[id(t)] = AffineJacobian(t, zero, y1)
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
                size = opts.inner.dense_hessian_size
                mode = "dense" if self.horizon * self.n <= size else "banded"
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
            # the nonlinear robot terms: one kinematics pass per evaluation (shared_terms.py)
            feats = list(zip(self.feature_terms, self.weights)) if self.squared else []
            floor = self.curvature_floor if self.squared else 0.0
            self.shared = shared_groups(feats, problem, x1, y1, floor)
        self.grouped = {(m.kind, m.pos) for g in self.shared for m in g.members}
        self.penalty_ratio: torch.Tensor | None = None  # see Model.penalty_scale
        # per feature: (some, every, mask) of its steps above the curvature floor, where its
        # weights do not depend on the scene (see Model._curvature_steps)
        self.curvature_steps: dict[int, tuple[bool, bool, torch.Tensor]] = {}

    def _constant_matrices(self) -> None:
        """The sets of affine features with scene-independent weights (``const_features``) and
        of affine equalities (``const_eq``) whose constant matrices :meth:`_fuse` builds."""
        self.const_features: set[int] = set()
        if self.squared:
            for i, (t, w) in enumerate(zip(self.feature_terms, self.weights)):
                aff = self.affine.get(id(t))
                if aff is not None and w.ndim == 1 and aff.jac.shape[1] > 0:
                    self.const_features.add(i)
        self.const_eq: set[int] = {
            i
            for i, t in enumerate(self.problem.equalities)
            if id(t) in self.affine and self.affine[id(t)].jac.shape[1] > 0
        }

    def _stack(self, terms: list[Term], pos: list[int]) -> AffineRows | None:
        if not pos:
            return None
        parts = [self.affine[id(terms[i])] for i in pos]
        return AffineRows(parts, self.horizon, self.n, self.order)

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
        self.fused = StackedConstraints(
            self._stack(eqs, eq_pos), eq_pos, self._stack(ineqs, ineq_pos), ineq_pos
        )
        # the affine features of the constant Gauss-Newton matrix: f = Σ_ρ w_ρ r_ρ², r = F x + φ
        self.feature_pos: list[int] = sorted(self.const_features)
        self.feature_rows: AffineRows | None = None
        self.feature_row_weights: torch.Tensor | None = None
        if self.feature_pos:
            self.feature_rows = self._stack(self.feature_terms, self.feature_pos)
            m_of = [self.affine[id(self.feature_terms[i])].jac.shape[2] for i in self.feature_pos]
            self.feature_row_weights = torch.cat(
                [self.weights[i].repeat_interleave(m) for i, m in zip(self.feature_pos, m_of)]
            )
        # the constant matrices, by one scatter-add each over the rows' entry pairs:
        # 2 Σ Jᵀ diag(w) J of those features, Σ J_hᵀ J_h of the affine equalities (μ scales it)
        self.const_hess: BlockBandedMatrix | None = None
        if self.feature_rows is not None and self.feature_row_weights is not None:
            gram = self.feature_rows.band_gram(2.0 * self.feature_row_weights)
            self.const_hess = BlockBandedMatrix(gram[None])
        self.eq_gram: BlockBandedMatrix | None = None
        if self.fused.eq is not None:
            ones = torch.ones(self.fused.eq.rows, dtype=self.dtype, device=self.device)
            self.eq_gram = BlockBandedMatrix(self.fused.eq.band_gram(ones)[None])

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
        if self.squared_cost is not None:
            now = self.squared_cost.feature_weights()
            return len(now) == len(self.snapshot) and all(
                torch.equal(a.detach(), b) for a, b in zip(now, self.snapshot)
            )
        return True


class Model:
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
        prepared: Preparation | None = None,
    ) -> None:
        if prepared is None:
            prepared = Preparation(cost, problem, opts, x[:1], y[:1])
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
        self.grouped = prepared.grouped
        aff, kept = prepared.affine, prepared.offsets
        with torch.no_grad():
            zero = torch.zeros_like(x)  # (every affine term's offset is its value here)
            self.eq = [TermCache(t, x, y, aff.get(id(t)), zero, kept) for t in problem.equalities]
            self.ineq = [
                TermCache(t, x, y, aff.get(id(t)), zero, kept) for t in problem.inequalities
            ]
            if self.squared:
                self.feature_terms = prepared.feature_terms
                self.weights = prepared.weights
                self.curvature_floor = prepared.curvature_floor
                self.features = [
                    TermCache(t, x, y, aff.get(id(t)), zero, kept) for t in self.feature_terms
                ]
            fused = prepared.fused
            b_all = y.shape[0]

            def offsets(caches: list[TermCache], pos: list[int]) -> torch.Tensor | None:
                if not pos:
                    return None
                parts = [caches[i].offset.reshape(b_all, -1) for i in pos]
                return parts[0] if len(parts) == 1 else torch.cat(parts, 1)

            self.eq_offset = offsets(self.eq, fused.eq_pos)
            self.ineq_offset = offsets(self.ineq, fused.ineq_pos)
            self.feature_offset = (
                offsets(self.features, prepared.feature_pos) if self.squared else None
            )
        self.curvature_features = self.squared
        # every term affine (a quadratic cost, affine constraints): derivatives are as cheap as
        # values, the Hessian of the cost is constant
        self.affine = self.squared and all(
            is_affine(t)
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
        s_f = ev.derivatives()[1].diagonal().abs().mean(1)
        rows = [
            term_jacobian(v).values.pow(2).sum((3, 4)).flatten(1)
            for v in ev.eq + ev.ineq
            if v.values.shape[1] > 0
        ]
        s_c = torch.cat(rows, 1).mean(1) if rows else torch.ones_like(s_f)
        ratio = s_f / s_c
        return torch.where(torch.isfinite(ratio) & (ratio > 0), ratio, torch.ones_like(ratio))

    # --- values ---------------------------------------------------------------------------

    def shared_values(
        self, x: torch.Tensor, scenes: torch.Tensor, *, derivatives: bool, curvature: bool = False
    ) -> SharedValues:
        """The terms that share a kinematics pass (:mod:`~torchikkt.plan.shared_terms`), all
        groups of them: the constraints' values and the features' part of the cost."""
        with torch.no_grad():
            return evaluate_groups(
                self.prepared.shared,
                x,
                self.y[scenes],
                derivatives=derivatives,
                curvature=curvature and self.curvature_features,
            )

    def objective(
        self, x: torch.Tensor, scenes: torch.Tensor, shared: SharedValues | None = None
    ) -> torch.Tensor:
        """``f(x, y)`` of the given scenes ``(B,)`` (``shared``: the shared pass's values at
        ``x``, when the caller has them)."""
        with torch.no_grad():
            if self.squared:
                f = self.stacked_feature_value(x, scenes)
                if self.prepared.shared:
                    if shared is None:
                        shared = self.shared_values(x, scenes, derivatives=False)
                    if shared.f is not None:
                        f = f + shared.f
                skip = self.prepared.const_features
                for i, (fc, w) in enumerate(zip(self.features, self.weights)):
                    if i not in skip and ("feature", i) not in self.grouped:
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
    ) -> Evaluation:
        """Cost, constraints and (optionally) cost gradient, GN/exact Hessian and Jacobians.

        With ``curvature`` and ``split_curvature`` (residual costs), ``hess_f`` is the
        Gauss-Newton matrix and ``curv_f`` the second-order part (``None`` when it is zero).
        """
        fused = self.prepared.fused
        shared = self.shared_values(x, scenes, derivatives=derivatives, curvature=curvature)
        with torch.no_grad():
            eq = self._constraints(
                x, scenes, derivatives, self.eq, fused.eq, fused.eq_pos, self.eq_offset, shared
            )
            ineq = self._constraints(
                x,
                scenes,
                derivatives,
                self.ineq,
                fused.ineq,
                fused.ineq_pos,
                self.ineq_offset,
                shared,
            )
        if not derivatives:
            return Evaluation(self.objective(x, scenes, shared), eq, ineq, fused=fused)
        curv = None
        if self.residual:
            f, grad, hess, curv = self._residual_parts(
                x, scenes, curvature, split_curvature, shared
            )
        else:
            f, grad, hess = self._general_parts(x, self.y[scenes])
        return Evaluation(f, eq, ineq, grad, hess, fused, curv)

    def _constraints(
        self, x, scenes, jacobian, caches, block, pos, offset, shared: SharedValues
    ) -> list[TermValue]:
        """The terms' values: the stacked affine ones in one product, those of a shared pass
        from ``shared``, the others one by one."""
        kind = "eq" if caches is self.eq else "ineq"
        out: list[TermValue | None] = [shared.terms.get((kind, i)) for i in range(len(caches))]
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

    def _stacked_residuals(
        self, x: torch.Tensor, scenes: torch.Tensor
    ) -> tuple[AffineRows, torch.Tensor, torch.Tensor] | None:
        """The stacked affine features' rows, ``w r`` and ``r`` (``None`` where there are none)."""
        rows, w = self.prepared.feature_rows, self.prepared.feature_row_weights
        if rows is None or w is None or self.feature_offset is None:
            return None
        r = rows.values(x, self.feature_offset[scenes])
        return rows, w * r, r

    def stacked_feature_value(self, x: torch.Tensor, scenes: torch.Tensor) -> torch.Tensor:
        """``f (B,)`` of the stacked affine features with constant weights."""
        got = self._stacked_residuals(x, scenes)
        if got is None:
            return x.new_zeros(x.shape[0])
        _, wr, r = got
        return (wr * r).sum(1)

    def stacked_features(
        self, x: torch.Tensor, scenes: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``f (B,)`` and ``∇f (B, T, n)`` of the stacked affine features with constant
        weights."""
        got = self._stacked_residuals(x, scenes)
        if got is None:
            return x.new_zeros(x.shape[0]), x.new_zeros(x.shape[0], self.horizon, self.n)
        rows, wr, r = got
        return (wr * r).sum(1), rows.rmatvec(2.0 * wr)

    def _residual_blocks(self, x, scenes) -> list[tuple[int, Residual]]:
        """The residual blocks (with their feature index) not in the stacked affine features."""
        if not self.squared:
            given = self.cost.residuals(x, self.y[scenes])
            if given is None:
                raise ShapeError(
                    f"{type(self.cost).__name__}.residuals returned None after it returned "
                    "residual blocks when the planner prepared; a cost has residuals on every "
                    "call or on none"
                )
            return list(enumerate(given))
        out = []
        skip = self.prepared.const_features
        for i, (fc, w) in enumerate(zip(self.features, self.weights)):
            if i not in skip and ("feature", i) not in self.grouped:
                tv = fc.evaluate(x, scenes, jacobian=True)
                out.append((i, Residual(tv.values, term_jacobian(tv), w)))
        return out

    def _zeros_band(self, x: torch.Tensor) -> BlockBandedMatrix:
        return BlockBandedMatrix.zeros(
            x.shape[0], self.horizon, self.n, self.order, dtype=x.dtype, device=x.device
        )

    def _residual_parts(self, x, scenes, curvature, split=False, shared=None):
        with torch.no_grad():
            blocks = self._residual_blocks(x, scenes)
            b = x.shape[0]
            if self.squared:
                f, grad = self.stacked_features(x, scenes)
            else:
                f = x.new_zeros(b)
                grad = x.new_zeros(b, self.horizon, self.n)
            const = self.prepared.const_hess if self.squared else None
            if const is None:
                hess = self._zeros_band(x)
            else:
                hess = BlockBandedMatrix(const.data.expand(b, *const.data.shape[1:]).clone())
            curv: BlockBandedMatrix | None = None
            if shared is not None and shared.f is not None:  # the features of a shared pass
                f = f + shared.f
                shared.add_gradient(grad)
                shared.add_blocks(hess, shared.gauss_newton)
                if shared.second is not None:
                    if split:
                        curv = self._zeros_band(x)
                    shared.add_blocks(curv if split else hess, shared.second)
            for i, blk in blocks:  # the stacked affine features are in the constant matrix
                w = blk.weights.to(x)
                w = w.expand(b, -1) if w.ndim == 1 else w
                f = f + (blk.values.pow(2).sum(-1) * w).sum(-1)
                wv = 2.0 * w[..., None] * blk.values  # the gradient's and curvature's weights
                grad = grad + blk.jacobian.rmatvec(wv)
                hess.add_gram(blk.jacobian, 2.0 * w)
                if curvature and self.curvature_features:
                    term = self.feature_terms[i]
                    if is_affine(term):
                        continue
                    some, every, keep = self._curvature_steps(i, blk.weights, w)
                    if some:
                        h, index = window_hessian(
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
