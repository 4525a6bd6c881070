"""The planner's convex-QP path: one KKT solve per working set instead of the augmented Lagrangian.

Where every term of a planning problem is affine (:attr:`~torchikkt.problem.Term.affine`) and
the cost is a :class:`~torchikkt.costs.SquaredFeatureCost` with scene-independent weights, the
problem is the convex quadratic program

.. math::

    \\min_z \\tfrac12 zᵀ H z + q(y)ᵀ z \\quad\\text{s.t.}\\quad A z + a(y) = 0,\\;
    G z + g(y) \\le 0

over ``z = vec(x_{1:T})``, with ``H``, ``A`` and ``G`` the same for every scene. Then
:class:`QPStructure` (built once per :class:`~torchikkt.plan.Planner` preparation) factorizes
``Ĥ = H + ρ AᵀA`` once by a banded Cholesky (LAPACK ``?pbtrf``; the shift leaves the solution
unchanged and conditions ``Ĥ`` where only the equalities pin the trajectory) and keeps
``Y_E = Ĥ⁻¹Aᵀ``, ``A Y_E`` and, filled as rows are first used, the columns ``Ĥ⁻¹ g_r`` of the
inequality rows (shared by all scenes and solves).

Per scene it solves the QP by constraint generation: the working set ``K`` of inequality rows
starts empty (or at the rows with positive warm-start multipliers); each step solves the QP
restricted to the equalities and the rows of ``K`` exactly through its dual, the small
bound-constrained QP ``min ½νᵀSν - rᵀν`` over ``ν_K ≥ 0`` with the Schur complement
``S = C Ĥ⁻¹ Cᵀ`` (the polish's dual QP: a Cholesky solve, and bounded least squares where a
multiplier would turn negative), then ``z = -Ĥ⁻¹(q̂ + Cᵀν)``; rows outside ``K`` with
``g > ½ tol_violation`` join ``K``. Since ``K`` only grows this stops after finitely many steps,
in practice 1 to 4. The result is accepted only if the planner's own KKT check passes
(stationarity and violation within the tolerances, evaluated by the model in the plan's dtype);
otherwise, and where ``Ĥ`` is not positive definite, the planner falls back to the augmented
Lagrangian (:class:`~torchikkt.plan.augmented.ALSolver`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from .affine import AffineRows, csr_arrays
from .backends import BandFactor, LinearSolver
from .backends.dual_qp import active_set_dual, dual_qp, schur_factor
from .backends.host_band import host_band, to_host
from .banded import BlockBandedMatrix
from .convex_result import host_kkt_check, host_per_term, per_term, qp_history
from .model import Model
from .options import PlanOptions

__all__ = ["QPOutcome", "QPStructure", "qp_applies"]


def qp_applies(model: Model) -> bool:
    """Whether the planning problem of ``model`` is a QP with scene-independent matrices.

    Every feature, equality and inequality affine, the cost a squared-feature cost whose
    features all have scene-independent weights (so all of them are in the prepared constant
    Gauss-Newton matrix, which is then the exact Hessian).
    """
    prep = model.prepared
    return bool(
        model.squared
        and model.affine
        and prep.const_hess is not None
        and prep.feature_rows is not None
        and len(prep.const_features) == len(prep.feature_terms)
    )


WORKING_SETS = 8
"""How many working sets' ``Y_K`` and Schur complements a :class:`QPStructure` keeps."""

Csr = tuple[np.ndarray, np.ndarray, np.ndarray]
"""CSR arrays ``(indptr, indices, data)`` (scipy's order)."""


def _host_split(rows: AffineRows | None, n: int) -> tuple[Csr, Csr]:
    """The CSR arrays of the columns of ``x_{1:T}`` and of ``x_0`` of stacked rows (split
    from the rows' CSR arrays: the same entries in the same order; none for no rows)."""
    if rows is None:
        empty = (np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0))
        return empty, empty
    indptr, cols, vals = rows.csr
    vals = vals.astype(np.float64, copy=False)
    m = indptr.size - 1
    row_of = np.repeat(np.arange(m), np.diff(indptr))
    inner = cols >= n

    def part(keep: np.ndarray, shift: int) -> Csr:
        ptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(np.bincount(row_of[keep], minlength=m), out=ptr[1:])
        return ptr, cols[keep] - shift, vals[keep]

    return part(inner, n), part(~inner, 0)


def _stacked(parts: list[Csr], width: int) -> sp.csr_matrix:
    """One scipy CSR matrix of the rows of ``parts`` in turn: the arrays ``sp.vstack``
    gives, concatenated directly (one matrix built instead of one per part and the stack)."""
    offsets = np.cumsum([0] + [p[0][-1] for p in parts])
    indptr = np.concatenate([parts[0][0][:1]] + [p[0][1:] + o for p, o in zip(parts, offsets)])
    indices = np.concatenate([p[1] for p in parts])
    data = np.concatenate([p[2] for p in parts])
    return sp.csr_matrix((data, indices, indptr), shape=(indptr.size - 1, width))


def _band_csr(ab: np.ndarray) -> Csr:
    """The CSR arrays of the symmetric matrix of LAPACK lower band storage ``ab (L+1, N)``,
    from the band's nonzero entries (both triangles; rows' entries in column order, as
    scipy's COO to CSR conversion orders them)."""
    d, j = np.nonzero(ab)
    vals = ab[d, j]
    off = d > 0
    rows = np.concatenate([j + d, j[off]])
    cols = np.concatenate([j, (j + d)[off]])
    big_n = ab.shape[1]
    return csr_arrays(rows, cols, np.concatenate([vals, vals[off]]), (big_n, big_n))


def _host(t: torch.Tensor | None, b: int) -> np.ndarray:
    """``t`` as a float64 ``(b, -1)`` host array (a view of a CPU tensor without grad)."""
    if t is None:
        return np.zeros((b, 0))
    return to_host(t).astype(np.float64, copy=False).reshape(b, -1)


@dataclass
class QPOutcome:
    """The QP path's plans of a batch (all scenes solved and checked), or its reason to give up.

    Attributes:
        x: ``(B, T+1, n)`` the plans.
        lam_h: per equality term, ``(B, R, m)`` multipliers.
        lam_g: per inequality term, ``(B, R, m)`` multipliers, ``≥ 0``, exactly 0 off the
            final working set.
        iterations: ``(B,)`` active-set steps (KKT solves) per scene.
        history: one dict per active-set step (see :class:`~torchikkt.plan.PlanResult`).
        objective: ``(B,)``.
        stationarity: ``(B,)``.
        violation: ``(B,)``.
        solved: ``(B,)`` bool: the scenes whose plan passed the KKT check (the others'
            entries are meaningless; the planner gives them to the augmented Lagrangian).
    """

    x: torch.Tensor
    lam_h: list[torch.Tensor]
    lam_g: list[torch.Tensor]
    iterations: torch.Tensor
    history: list[dict[str, Any]]
    objective: torch.Tensor
    stationarity: torch.Tensor
    violation: torch.Tensor
    solved: torch.Tensor


class QPStructure:
    """What the QP path prepares once per planner preparation (scene-independent).

    Args:
        model: a model for which :func:`qp_applies` holds.
        backend: the linear-algebra backend: it factorizes ``Ĥ`` once
            (:meth:`~torchikkt.plan.backends.LinearSolver.factorize`) and solves with the
            factor; the small dense dual QPs are :mod:`~torchikkt.plan.backends.dual_qp`'s.

    Attributes:
        ok: whether ``Ĥ`` is positive definite (else the QP path is not used).
    """

    def __init__(self, model: Model, backend: LinearSolver) -> None:
        prep = model.prepared
        horizon, n = prep.horizon, prep.n
        self.n_z = n_z = horizon * n
        self.n = n
        fused = prep.fused
        if prep.const_hess is None or prep.feature_row_weights is None:
            raise ValueError("QPStructure needs a model for which qp_applies holds")
        const_hess = prep.const_hess
        # each matrix built once from the rows' CSR arrays (scipy's constructor is most of
        # the cost of this preparation at small T)
        (a_z, a_0), (g_z, g_0) = _host_split(fused.eq, n), _host_split(fused.ineq, n)
        f_z, f_0 = _host_split(prep.feature_rows, n)
        self.a_z, self.g_z = _stacked([a_z], n_z), _stacked([g_z], n_z)
        self.w = prep.feature_row_weights.detach().cpu().numpy().astype(np.float64)
        # Fᵀ and Aᵀ as CSC matrices of the same arrays (their products sum in the same order)
        self.f_zt = _stacked([f_z], n_z).T
        self.a_zt = self.a_z.T
        self.c_z = _stacked([a_z, g_z], n_z)
        # the x_0 columns of the features, equalities and inequalities: one product per call
        self.m_f = f_0[0].size - 1
        self.c_0 = _stacked([f_0, a_0, g_0], n)
        # the check's products of the stacked rows, one host product (see _stacked_values)
        # (the arrays of sp.vstack of the rows' host matrices, without making those)
        stacks = [rows for rows in (prep.feature_rows, fused.eq, fused.ineq) if rows]
        self.stacked_rows = None
        if all(rows.on_host for rows in stacks):
            self.stacked_rows = _stacked([rows.csr for rows in stacks], (horizon + 1) * n)
        # the check's gradient: the stacked rows' transpose over x_{1:T}, one product
        self.rows_zt = None
        if self.stacked_rows is not None:
            self.rows_zt = _stacked([f_z, a_z, g_z], n_z).T.tocsr()
        self.c_zt = self.c_z.T.tocsr()  # (faster than the view for its many columns)
        self.m_e, self.m_i = self.a_z.shape[0], self.g_z.shape[0]
        band = host_band(const_hess)[0].astype(np.float64)
        self.h = h = _band_csr(band)  # (CSR arrays of H)
        # C z and H z by one product (each row's sum as in its own matrix)
        self.m_c = self.m_e + self.m_i
        self.c_zh = _stacked([(self.c_z.indptr, self.c_z.indices, self.c_z.data), h], n_z)
        # ρ: the mean Hessian diagonal over the mean squared equality row norm (the polish's)
        self.rho = 0.0
        # Ĥ in float64 on the host (the shift's product in the plan's dtype, then promoted)
        shifted = const_hess.data.detach().cpu().to(torch.float64)
        if self.m_e > 0 and prep.eq_gram is not None:
            row_sq = float(np.sum(self.a_z.data * self.a_z.data)) / self.m_e  # (Σ a_ij²)
            diag = float(np.abs(band[0]).mean())
            if row_sq > 0 and diag > 0:
                self.rho = diag / row_sq
            shift = self.rho * prep.eq_gram.data.detach().cpu()
            shifted = shifted + shift.to(torch.float64)
        factor = backend.factorize(BlockBandedMatrix(shifted))
        limits = model.opts.convex
        self.max_rows, self.refinements = limits.max_rows, limits.refinements
        self.cache_entries = limits.cache_entries
        self.ok = bool(factor is not None and self.m_e <= self.max_rows)
        if factor is None or not self.ok:
            return
        self.factor: BandFactor = factor
        if self.m_e > 0:
            # (N, m_e): Aᵀ densified without a transposed sparse matrix (the same array)
            self.y_e = self._hsolve(np.ascontiguousarray(self.a_z.toarray().T))
            s_ee = self.a_z @ self.y_e
            self.s_ee = 0.5 * (s_ee + s_ee.T)
        else:
            self.y_e = np.zeros((n_z, 0))
            self.s_ee = np.zeros((0, 0))
        # per working set: Y_K, the Schur complement and its factor (see _working_set)
        self._sets: dict[bytes, tuple[np.ndarray, np.ndarray, tuple[np.ndarray, bool] | None]] = {}
        # per inequality row r: Ĥ⁻¹ g_r (filled as rows are first used)
        self._y_cols: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        # per inequality row, the rows of the same term and component one step before / after
        # (-1: none), for joining only the local maxima of a violated stretch of steps
        prev = np.full(self.m_i, -1, dtype=np.int64)
        nxt = np.full(self.m_i, -1, dtype=np.int64)
        if fused.ineq is not None:
            for start, r, m in fused.ineq.slices:
                rows = start + np.arange(r * m).reshape(r, m)
                prev[rows[1:]] = rows[:-1]
                nxt[rows[:-1]] = rows[1:]
        self.prev, self.next = prev, nxt

    def _hsolve(self, rhs: np.ndarray) -> np.ndarray:
        """``Ĥ⁻¹ rhs`` for ``rhs (N, k)`` by the backend's factor."""
        return self.factor.solve(torch.from_numpy(rhs)).numpy()

    def _schur(self, work: np.ndarray, s_ek: np.ndarray, gy_k: np.ndarray) -> np.ndarray:
        """The Schur complement ``C Ĥ⁻¹ Cᵀ`` of the equalities and the rows ``work``."""
        if not work.size:
            return self.s_ee
        m_e, k = self.m_e, work.size
        s_kk = gy_k[work]
        schur = np.empty((m_e + k, m_e + k))
        schur[:m_e, :m_e] = self.s_ee
        schur[:m_e, m_e:] = s_ek
        schur[m_e:, :m_e] = s_ek.T
        schur[m_e:, m_e:] = 0.5 * (s_kk + s_kk.T)
        return schur

    def _working_set(self, work: np.ndarray):
        """``Y_K``, the Schur complement of the equalities and the rows ``work`` and its
        :func:`~torchikkt.plan.backends.dual_qp.schur_factor` (``None`` where empty), kept
        for the last :data:`WORKING_SETS` working sets (scenes of one problem meet the same
        few: the first step's is the equalities alone) while their ``Y_K`` fit the cache."""
        key = work.tobytes()
        got = self._sets.get(key)
        if got is None:
            y_k, s_ek, gy_k = self._columns(work)
            schur = self._schur(work, s_ek, gy_k)
            got = (y_k, schur, schur_factor(schur) if schur.size else None)
            if y_k.size * WORKING_SETS <= self.cache_entries:
                if len(self._sets) >= WORKING_SETS:
                    self._sets.pop(next(iter(self._sets)))
                self._sets[key] = got
        return got

    def _columns(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``Y_K = Ĥ⁻¹ G_Kᵀ``, ``A Y_K`` and ``G Y_K`` for the inequality rows ``K``.

        Each row's three columns are computed once and cached (while the cache holds at most
        ``convex.cache_entries`` numbers; beyond it they are computed per call).
        """
        if rows.size == 0:
            return np.zeros((self.n_z, 0)), np.zeros((self.m_e, 0)), np.zeros((self.m_i, 0))
        cache = self._y_cols
        missing = [int(r) for r in rows if int(r) not in cache]
        fresh: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        if missing:
            y = self._hsolve(self.g_z[missing].toarray().T)  # (the columns of Gᵀ)
            ay = self.a_z @ y
            gy = self.g_z @ y
            fresh = {r: (y[:, j], ay[:, j], gy[:, j]) for j, r in enumerate(missing)}
            size = self.n_z + self.m_e + self.m_i
            if (len(cache) + len(missing)) * size <= self.cache_entries:
                cache.update(fresh)
        cols = [fresh[int(r)] if int(r) in fresh else cache[int(r)] for r in rows]
        return tuple(np.stack(part, 1) for part in zip(*cols))  # type: ignore[return-value]

    # --- solve ------------------------------------------------------------------------

    def solve(
        self,
        model: Model,
        x: torch.Tensor,
        lam_g: list[torch.Tensor],
        opts: PlanOptions,
    ) -> QPOutcome:
        """Solve the QPs of all scenes of ``model`` (``QPOutcome.solved`` says where it did).

        Args:
            model: the evaluation model (its scenes are the batch).
            x: ``(B, T+1, n)`` initial trajectories (only ``x_0`` is used: the QP's solution
                does not depend on the initial guess).
            lam_g: per inequality term, warm-start multipliers ``(B, R, m)``: rows with
                ``λ > 0`` start in the working set.
            opts: the options (tolerances, ``qp_iterations``, ``max_iterations``).
        """
        data = self._scene_data(model, x, lam_g)
        z_all, nu_all, steps, found, trace = self._solve_scenes(data, opts)
        fused = model.prepared.fused
        m_e = self.m_e
        if self.rows_zt is not None and x.dtype == torch.float64 and x.device.type == "cpu":
            # on the host to the end: the check by the stacked rows, tensors made once
            b = x.shape[0]
            xs_np = np.empty((b, self.n_z // self.n + 1, self.n))
            xs_np[:, 0] = data[0]
            xs_np[:, 1:] = z_all.reshape(b, -1, self.n)
            checked = host_kkt_check(
                self.stacked_rows, self.rows_zt, self.w, data[1], xs_np, nu_all, self.m_f, m_e
            )
            objective, stat, viol = checked
            ok = (stat <= opts.tol_stationarity) & (viol <= opts.tol_violation) & found
            history = qp_history(trace, steps, ok.tolist(), objective, viol, stat)
            return QPOutcome(
                x=torch.from_numpy(xs_np),
                lam_h=host_per_term(nu_all[:, :m_e], fused.eq, fused.eq_pos, model.eq),
                lam_g=host_per_term(nu_all[:, m_e:], fused.ineq, fused.ineq_pos, model.ineq),
                iterations=torch.from_numpy(steps),
                history=history,
                objective=torch.from_numpy(objective),
                stationarity=torch.from_numpy(stat),
                violation=torch.from_numpy(viol),
                solved=torch.from_numpy(ok),
            )
        xs, nu_e, nu_i = self._tensors(x, z_all, nu_all[:, :m_e], nu_all[:, m_e:])
        # the planner's own KKT check, in the plan's dtype
        objective_t, stat_t, viol_t = self._kkt_check(model, xs, nu_e, nu_i)
        ok_t = (stat_t <= opts.tol_stationarity) & (viol_t <= opts.tol_violation)
        solved = ok_t & torch.from_numpy(found).to(ok_t.device)
        return QPOutcome(
            x=xs,
            lam_h=per_term(nu_e, fused.eq, fused.eq_pos, model.eq),
            lam_g=per_term(nu_i, fused.ineq, fused.ineq_pos, model.ineq),
            iterations=torch.from_numpy(steps).to(x.device),
            history=qp_history(trace, steps, solved.tolist(), objective_t, viol_t, stat_t),
            objective=objective_t,
            stationarity=stat_t,
            violation=viol_t,
            solved=solved,
        )

    def _solve_scenes(self, data, opts: PlanOptions):
        """:meth:`_solve_scene` for each scene of the host data of :meth:`_scene_data`:
        ``z (B, N)``, the stacked multipliers ``(B, m_e + m_i)``, the steps and whether
        it settled ``(B,)``, and per step the trace entries ``(scene, objective, violation,
        stationarity, working-set size)``."""
        u, q, f0, c_e, c_i, au, gu, warm = data[2:]
        b = u.shape[0]
        limit = min(opts.qp_iterations, opts.max_iterations)
        z_all = np.zeros((b, self.n_z))
        nu_all = np.zeros((b, self.m_e + self.m_i))
        steps = np.zeros(b, dtype=np.int64)
        found = np.zeros(b, dtype=bool)
        trace: list[list[tuple[int, float, float, float, int]]] = []
        for bi in range(b):
            sol, scene_trace = self._solve_scene(
                u[bi], q[bi], float(f0[bi]), c_e[bi], c_i[bi], au[bi], gu[bi], warm[bi],
                opts.tol_violation, opts.tol_stationarity, limit,
            )  # fmt: skip
            if sol is not None:
                z_all[bi], nu_all[bi, : self.m_e], nu_all[bi, self.m_e :] = sol
                found[bi] = True
            steps[bi] = len(scene_trace)
            for k, (fv, v, sv, size) in enumerate(scene_trace):
                while len(trace) <= k:
                    trace.append([])
                trace[k].append((bi, fv, v, sv, size))
        return z_all, nu_all, steps, found, trace

    def _tensors(self, x: torch.Tensor, z_all, nu_e_all, nu_i_all):
        """The trajectories and the stacked multipliers of the host solutions, in ``x``'s
        dtype."""
        b, n = x.shape[0], self.n
        dt, dev = x.dtype, x.device
        xs = x.detach().clone()
        xs[:, 1:] = torch.as_tensor(z_all, dtype=dt, device=dev).reshape(b, -1, n)
        nu_e = torch.as_tensor(nu_e_all, dtype=dt, device=dev)
        nu_i = torch.as_tensor(nu_i_all, dtype=dt, device=dev)
        return xs, nu_e, nu_i

    def _kkt_check(self, model: Model, xs: torch.Tensor, nu_e: torch.Tensor, nu_i: torch.Tensor):
        """Objective, stationarity and violation ``(B,)`` of plans ``xs`` with the stacked
        multipliers, evaluated by the model's stacked rows in the plan's dtype (on the QP path
        every feature and constraint with active steps is in them)."""
        prep = model.prepared
        fused = prep.fused
        rows, w, offsets = prep.feature_rows, prep.feature_row_weights, model.feature_offset
        if rows is None or w is None or offsets is None:  # (qp_applies holds: never)
            raise ValueError("the QP path's check needs the stacked features")
        blocks = [(rows, offsets), (fused.eq, model.eq_offset), (fused.ineq, model.ineq_offset)]
        r, h, g = self._stacked_values(blocks, xs)
        if r is None:  # (the features are present: never)
            raise ValueError("the QP path's check needs the stacked features")
        wr = w * r
        f, grad = (wr * r).sum(1), rows.rmatvec(2.0 * wr)
        parts = []
        if fused.eq is not None and h is not None:
            parts.append(h.abs())
            grad = grad + fused.eq.rmatvec(nu_e)
        if fused.ineq is not None and g is not None:
            parts.append(g.clamp(min=0))
            grad = grad + fused.ineq.rmatvec(nu_i)
        stat = grad.abs().flatten(1).amax(1)
        parts = [v for v in parts if v.numel() > 0]
        viol = torch.cat(parts, dim=1).amax(dim=1) if parts else f.new_zeros(f.shape[0])
        return f, stat, viol

    def _stacked_values(self, blocks, xs: torch.Tensor) -> list[torch.Tensor | None]:
        """``A vec(x) + a`` of each ``(rows, offsets)`` block (``None`` where it has none), by
        :meth:`~torchikkt.plan.affine.AffineRows.values` (the host path's check is
        :func:`~torchikkt.plan.convex_result.host_kkt_check`)."""
        return [
            rows.values(xs, off) if rows is not None and off is not None else None
            for rows, off in blocks
        ]

    def _scene_data(self, model: Model, x: torch.Tensor, lam_g: list[torch.Tensor]):
        """Per scene on the host: ``x_0``, the stacked rows' offsets (features, equalities,
        inequalities), ``u = Ĥ⁻¹ q̂``, ``∇f`` and ``f`` at ``z = 0``, the constraint values
        there, ``A u``, ``G u`` and the warm-started working set."""
        b, n = x.shape[0], self.n
        fused = model.prepared.fused
        m_f, m_e = self.m_f, self.m_e
        x0 = _host(x, b)[:, :n].copy()
        offsets = [model.feature_offset, model.eq_offset, model.ineq_offset]
        offset = np.concatenate([_host(v, b) for v in offsets], 1)
        # values at z = 0 (x_0 fixed): feature residuals, constraint values (rows of C_0 x_0
        # as the split products gave them: a row's sum does not depend on the others)
        at0 = (self.c_0 @ x0.T).T + offset
        r0, c_e, c_i = at0[:, :m_f], at0[:, m_f : m_f + m_e], at0[:, m_f + m_e :]
        q = 2.0 * (self.f_zt @ (self.w * r0).T).T  # (B, N) ∇f at z = 0
        f0 = (self.w * r0 * r0).sum(1)
        q_hat = q + self.rho * (self.a_zt @ c_e.T).T if m_e else q
        u = self._hsolve(np.ascontiguousarray(q_hat.T)).T  # (B, N)
        cu = (self.c_z @ u.T).T
        au, gu = cu[:, :m_e], cu[:, m_e:]
        warm = np.zeros((b, self.m_i), dtype=bool)
        if self.m_i and fused.ineq is not None:
            warm = _host(fused.flat(list(lam_g), fused.ineq_pos), b) > 0
        return x0, offset, u, q, f0, c_e, c_i, au, gu, warm

    def _solve_scene(
        self,
        u: np.ndarray,
        q: np.ndarray,
        f0: float,
        c_e: np.ndarray,
        c_i: np.ndarray,
        au: np.ndarray,
        gu: np.ndarray,
        warm: np.ndarray,
        tol_v: float,
        tol_s: float,
        limit: int,
    ) -> tuple[
        tuple[np.ndarray, np.ndarray, np.ndarray] | None, list[tuple[float, float, float, int]]
    ]:
        """Constraint generation for one scene.

        Returns:
            ``((z, ν_h, ν_g) or None, trace)``: ``None`` where it did not settle in ``limit``
            steps (or a dual solve failed); ``trace`` one ``(objective, violation,
            stationarity, rows)`` per step taken (host values; ``rows``: working-set rows with
            ``ν > 0``).
        """
        m_e, m_i = self.m_e, self.m_i
        work = np.nonzero(warm)[0]
        nu_old = np.zeros(m_e + work.size)
        add_tol = 0.5 * tol_v
        trace: list[tuple[float, float, float, int]] = []
        refinements = 0
        # the dual's right-hand side: the equality rows', then the working set's of these
        r_e, r_i = c_e - au, c_i - gu
        pad = np.full(m_i + 1, -np.inf)  # g with a -inf for the rows without a neighbour
        nu_all = np.zeros(m_e + m_i)
        while len(trace) < limit:
            if m_e + work.size > self.max_rows:
                return None, trace
            y_k, schur, factor = self._working_set(work)
            r = np.concatenate([r_e, r_i[work]])
            bounded = np.arange(m_e + work.size) >= m_e
            if r.size:
                nu = active_set_dual(schur, r, nu_old, bounded, 0.25 * tol_v, factor)
                if nu is None:  # the polish's dual QP (bounded least squares)
                    nu = dual_qp(schur, r, nu_old, bounded)
                if nu is None or not np.all(np.isfinite(nu)):
                    return None, trace
            else:
                nu = np.zeros(0)
            z = -u - self.y_e @ nu[:m_e]
            if work.size:  # (without rows their term is exactly 0)
                z = z - y_k @ nu[m_e:]
            values = self.c_zh @ z  # the equality rows, the inequality rows, then H z
            h, g, hz = values[:m_e] + c_e, values[m_e : self.m_c] + c_i, values[self.m_c :]
            viol = max(float(np.abs(h).max(initial=0.0)), float(g.max(initial=0.0)))
            nu_all[:m_e] = nu[:m_e]
            nu_all[m_e + work] = nu[m_e:]
            grad_l = hz + q + self.c_zt @ nu_all
            obj = f0 + float(q @ z) + 0.5 * float(z @ hz)
            stat = float(np.abs(grad_l).max(initial=0.0))
            trace.append((obj, viol, stat, int((nu[m_e:] > 0).sum())))
            # violated rows join where their violation is largest among their step neighbours
            # (a violated stretch of steps is usually held by one or two active rows)
            pad[:m_i] = g
            peak = (g > pad[self.prev]) & (g >= pad[self.next])  # a plateau: its first row
            violated = g > add_tol
            violated[work] = False  # (the rows outside the working set)
            join = np.flatnonzero(violated & peak)
            if join.size == 0:
                join = np.flatnonzero(violated)
            if join.size:
                work = np.concatenate([work, join])
                order = np.argsort(work)
                work = work[order]
                nu_old = np.concatenate([nu, np.zeros(join.size)])
                nu_old = np.concatenate([nu_old[:m_e], nu_old[m_e:][order]])
                refinements = 0
                continue
            # the working set is complete: its rows (equalities, ν > 0) must hold as equalities
            tight = np.concatenate([np.abs(h), np.where(nu[m_e:] > 0, np.abs(g[work]), 0.0)])
            # (the shift ρ AᵀA turns an equality residual h into ρ Aᵀh of stationarity)
            leak = self.rho * float(np.abs(self.a_zt @ h).max(initial=0.0)) if m_e else 0.0
            if (
                float(tight.max(initial=0.0)) <= 0.5 * tol_v
                and float(g.max(initial=0.0)) <= tol_v
                and leak <= 0.5 * tol_s
            ):
                nu_i = np.zeros(self.m_i)
                nu_i[work] = nu[m_e:]
                return (z, nu[:m_e], nu_i), trace
            refinements += 1
            if refinements > self.refinements:
                return None, trace
            nu_old = nu
        return None, trace
