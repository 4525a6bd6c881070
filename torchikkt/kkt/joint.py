r"""The joint fit of cost weights and constraint parameters by variable projection.

With learnable constraint parameters ``θ`` (a :class:`~torchikkt.problem.DiscreteDynamics`
model, any term with :meth:`~torchikkt.problem.Term.learnable_parameters`) the full KKT
conditions of the demos are the stationarity of the Lagrangian *and* primal feasibility:

.. math::

    r(\theta, w, \lambda) = \begin{bmatrix} G_d A \rho + J_d(\theta)^\top \lambda_d \\
        \sqrt\beta\, c_d(\theta) \end{bmatrix}_{d=1…D},
    \qquad c_d = (h(\hat x_d; \theta), \max(g(\hat x_d; \theta), 0)).

(Without the feasibility rows any ``θ`` that lets the constraints absorb the cost gradient
would look optimal, however badly the demos then violate them.) For fixed ``θ`` the
weights and multipliers are the exact fit's convex QP (:mod:`torchikkt.kkt.exact`): the
problem is *separable*, and :func:`fit_joint` minimizes the reduced residual
``‖r(θ, w*(θ), λ*(θ))‖²`` over ``θ`` alone (variable projection), with the QP solved inside.

The reduced residual's Jacobian comes from the active set of the inner problem held fixed
(weights at zero stay at zero): with ``B(θ) = [G A, blockdiag J_dᵀ]``, ``v = (ρ, λ)`` and
``N`` a basis of the directions ``v`` may move in (normalization ``1ᵀAρ = 1`` and the
weights at their bound fixed), differentiating the inner optimality conditions gives
(Golub & Pereyra)

.. math::

    \partial_k r = (I - P_{BN})\, \partial_k B\, v^* - (BN)(N^\top B^\top B N)^{+}
        N^\top \partial_k B^\top r ,

whose first term alone is Kaufman's approximation (the second vanishes at a zero residual).
Here it is evaluated per demo: ``range(BN) = range(blockdiag J_dᵀ) ⊕ range(K)`` with
``K = P^⊥ G A N_ρ`` and ``P^⊥`` the demos' projections that eliminate the multipliers, so
nothing larger than one demo's ``J_d`` and the small ``K`` is factorized. ``∂_k J_d`` (and
``∂_k c_d``) are forward derivatives of the constraint windows with respect to ``θ``.
The outer loop is Levenberg-Marquardt on that Jacobian, in relative parameter units, with
a truncated SVD so that directions the demos do not determine are not moved; several
starts may be given and the best fit is kept.

Which parameters the demos determine is read off the reduced Jacobian at the solution
(:class:`ParameterIdentifiability`): its singular values in relative units
(``∂r/∂ log θ``), the null directions, and, for models whose null directions are rational
in ``log θ`` (scalings, such as a two-link arm's lengths and masses), an integer basis of the
monomials ``∏ θ_i^{e_i}`` that the demos do determine.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from .._clock import own_seconds
from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError, UnidentifiableParametersError, UnidentifiableParametersWarning
from ..fit_options import FitOptions
from ..problem.problem import Problem
from .exact import FitResult, fit_linear
from .identifiability import Identifiability, identifiability
from .joint_linalg import constrained_lsq, forward_derivatives, null_space, svd_projector
from .joint_search import run_starts, start_points
from .parameter_identifiability import (  # ParameterIdentifiability: re-exported (old place)
    ParameterIdentifiability,
    parameter_identifiability,
)

__all__ = [
    "JointFitResult",
    "ParameterIdentifiability",
    "UnidentifiableParametersError",
    "UnidentifiableParametersWarning",
    "fit_joint",
    "reduced_residual",
]


@dataclass
class JointFitResult:
    """Result of :func:`fit_joint`.

    Attributes:
        theta: ``(p,)`` the fitted constraint parameters (written into the terms).
        names: a name per entry of ``theta``.
        weights: the exact weight fit at ``theta`` (:class:`~torchikkt.kkt.FitResult`).
        objective: ``‖r‖²`` at the solution (stationarity plus weighted feasibility).
        stationarity: ``Σ_d ‖P_d^⊥ G_d w‖²`` part of it.
        feasibility: ``Σ_d ‖c_d(θ)‖²`` (unweighted) part of it.
        identifiability: which combinations of ``theta`` the demos determine.
        weight_identifiability: :func:`~torchikkt.kkt.identifiability` of the weights at
            ``theta``.
        iterations: Levenberg-Marquardt iterations of the kept start.
        starts: per start, ``(initial θ, final objective, iterations)``.
        status: ``"converged"`` or ``"max_iterations"`` (of the kept start).
        seconds: wall time.
        history: objective per iteration of the kept start.
    """

    theta: torch.Tensor
    names: list[str]
    weights: FitResult
    objective: float
    stationarity: float
    feasibility: float
    identifiability: ParameterIdentifiability
    weight_identifiability: Identifiability | None
    iterations: int
    starts: list[tuple[list[float], float, int]]
    status: str
    seconds: float
    history: list[float] = field(default_factory=list)

    def parameters(self) -> dict[str, float]:
        """``theta`` by name."""
        return dict(zip(self.names, self.theta.tolist()))

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "theta": self.parameters(),
            "objective": self.objective,
            "stationarity": self.stationarity,
            "feasibility": self.feasibility,
            "iterations": self.iterations,
            "status": self.status,
            "seconds": self.seconds,
            "starts": [{"theta": s[0], "objective": s[1], "iterations": s[2]} for s in self.starts],
            "identifiability": self.identifiability.to_dict(),
            "weights": self.weights.to_dict(),
        }


# --- the inner problem ---------------------------------------------------------------------


class _Model:
    """The demos, the cost's fixed gradient matrices, and the learnable parameters."""

    def __init__(self, cost, problem, x, y, params, tol, feasibility_weight, rtol):
        self.cost, self.problem, self.x, self.y = cost, problem, x, y
        self.params = params
        self.sizes = [p.numel() for p in params]
        self.p = sum(self.sizes)
        self.tol, self.beta, self.rtol = tol, float(feasibility_weight), rtol
        self.A = cost.weight_matrix().toarray()  # (E, Q)
        gs = cost.gradient_matrices(x, y)  # θ-free: the cost reads no constraint parameter
        self.GA = [np.asarray(sp.csc_matrix(g) @ self.A) for g in gs]  # (Tn, Q) per demo
        self.active_w = np.zeros(0, dtype=int)  # weights held at 0 (the inner active set)

    # θ as one vector
    def get(self) -> np.ndarray:
        return torch.cat([p.detach().reshape(-1) for p in self.params]).cpu().numpy().copy()

    def set(self, theta: np.ndarray) -> None:
        with torch.no_grad():
            k = 0
            for prm, size in zip(self.params, self.sizes):
                prm.copy_(torch.as_tensor(theta[k : k + size]).reshape(prm.shape).to(prm))
                k += size

    def constraints(self, derivatives: bool):
        """Per demo: active Jacobian ``(C_d, Tn)``, feasibility ``(F,)`` and, with
        ``derivatives``, their derivatives per parameter ``(p, C_d, Tn)``, ``(p, F)``."""
        x, y = self.x, self.y
        with torch.enable_grad():
            cons = self.problem.evaluate_constraints(x, y)
            parts = [(False, v) for v in cons.equalities] + [(True, v) for v in cons.inequalities]
            parts = [(k, v) for k, v in parts if v.values.shape[1] * v.values.shape[2] > 0]
            outs = []
            for _, v in parts:
                outs += [v.values, v.required_jacobian().values]
            tangents = forward_derivatives(outs, self.params, self.p) if derivatives else None
        d_count = x.shape[0]
        jac_rows, feas_rows, ineq_rows, dj_rows, df_rows = [], [], [], [], []
        for i, (is_ineq, v) in enumerate(parts):
            jac = v.required_jacobian()
            dense = jac.to_dense().detach()  # (D, R m, Tn)
            vals = v.values.detach().reshape(d_count, -1)
            jac_rows.append(dense)
            feas_rows.append(vals.clamp(min=0) if is_ineq else vals)
            ineq_rows.append(torch.full((vals.shape[1],), is_ineq))
            if tangents is not None:
                tv, tj = tangents[2 * i], tangents[2 * i + 1]  # (p, D, R, m), (p, D, R, m, K, n)
                dj_rows.append(
                    torch.stack(
                        [type(jac)(tj[k], jac.index, jac.horizon).to_dense() for k in range(self.p)]
                    )
                )
                dv = tv.reshape(self.p, d_count, -1)
                if is_ineq:
                    dv = dv * (vals > 0).to(dv)
                df_rows.append(dv)
        if not jac_rows:
            raise ConfigError("fit_joint needs constraints: the problem has none")
        J = torch.cat(jac_rows, dim=1).numpy()
        F = torch.cat(feas_rows, dim=1).numpy()
        ineq = torch.cat(ineq_rows).numpy()
        vals_all = np.concatenate(
            [v.values.detach().reshape(d_count, -1).numpy() for _, v in parts], axis=1
        )
        active = [~ineq | (np.abs(vals_all[d]) <= self.tol) for d in range(d_count)]
        dJ = torch.cat(dj_rows, dim=2).numpy() if dj_rows else None
        dF = torch.cat(df_rows, dim=2).numpy() if df_rows else None
        return J, F, dJ, dF, active

    def evaluate(self, theta: np.ndarray, jacobian: bool):
        """The reduced residual at ``θ`` and, with ``jacobian``, its Jacobian ``(·, p)``."""
        self.set(theta)
        J, F, dJ, dF, active = self.constraints(jacobian)
        d_count = J.shape[0]
        projs = []
        for d in range(d_count):
            jd = J[d][active[d]]
            projs.append(svd_projector(jd, self.rtol))
        M = [ga - b @ (b.T @ ga) for ga, (b, _, _) in zip(self.GA, projs)]
        rho, n_rho = self._weights(M, theta)
        w = self.A @ rho
        r_stat = [m @ rho for m in M]
        lams = [
            -(u @ ((b.T @ (ga @ rho)) / s)) if s.size else np.zeros(0)
            for ga, (b, s, u) in zip(self.GA, projs)
        ]
        sb = np.sqrt(self.beta)
        r = np.concatenate([np.concatenate(r_stat), sb * F.reshape(-1)])
        out = {
            "r": r,
            "rho": rho,
            "w": w,
            "stationarity": float(sum(v @ v for v in r_stat)),
            "feasibility": float((F**2).sum()),
        }
        if not jacobian or dJ is None or dF is None:  # constraints(True) gives both
            return out
        # K = P^⊥ G A N_ρ stacked over demos, and its thin SVD
        K = np.vstack([m @ n_rho for m in M])
        GAN = np.vstack([ga @ n_rho for ga in self.GA])
        if K.size:
            wk, sk, zkt = np.linalg.svd(K, full_matrices=False)
            keep = sk > self.rtol * max(float(sk.max()) if sk.size else 0.0, 1e-300)
            wk, sk, zk = wk[:, keep], sk[keep], zkt[keep].T
        else:
            wk, sk, zk = np.zeros((K.shape[0], 0)), np.zeros(0), np.zeros((K.shape[1], 0))
        cols = np.empty((r.size, self.p))
        tn = self.GA[0].shape[0]
        for k in range(self.p):
            a_parts, jt_alpha = [], []
            for d in range(d_count):
                b, s, u = projs[d]
                djd = dJ[k, d][active[d]]  # (C_d, Tn)
                ak = djd.T @ lams[d]  # ∂_k (J_dᵀ λ_d)
                ck = djd @ r_stat[d]  # ∂_k (J_d r_d)
                a_parts.append(ak - b @ (b.T @ ak))  # P_d^⊥ a_k
                jt_alpha.append(b @ ((u.T @ ck) / s) if s.size else np.zeros(tn))
            pa = np.concatenate(a_parts)
            ja = np.concatenate(jt_alpha)
            first = pa - wk @ (wk.T @ pa)
            # q = Jᵀα − K (KᵀK)⁺ (G A N_ρ)ᵀ Jᵀα, with K (KᵀK)⁺ = W Σ⁻¹ Zᵀ
            second = ja - wk @ ((zk.T @ (GAN.T @ ja)) / sk) if sk.size else ja
            cols[: pa.size, k] = first - second
            cols[pa.size :, k] = sb * dF[k].reshape(-1)
        out["jacobian"] = cols
        return out

    def _weights(self, M, theta):
        """The inner QP's ``ρ`` at the current θ, and ``N_ρ`` of its active set."""
        Q = self.A.shape[1]
        ones = self.A.sum(axis=0)
        for attempt in range(2):
            C = np.vstack([ones[None, :], self.A[self.active_w]])
            e = np.zeros(C.shape[0])
            e[0] = 1.0
            rho, n_rho, nu = constrained_lsq(M, C, e)
            w = self.A @ rho
            scale = max(float(np.abs(w).max()), 1e-300)
            free = np.setdiff1d(np.arange(self.A.shape[0]), self.active_w)
            # KKT of the inner QP: w ≥ 0 off the active set, and the bounds' multipliers
            # (−ν of the rows w_i = 0) ≥ 0 on it
            feasible = not free.size or w[free].min() >= -1e-10 * scale
            mult_ok = nu.size <= 1 or (-nu[1:]).min() >= -1e-8 * max(1.0, float(np.abs(nu).max()))
            if feasible and mult_ok:
                return rho, n_rho
            if attempt:
                break
            # the active set changed: the exact QP finds the new one
            # the demos violate the constraints at a θ away from the truth: by design
            fit = fit_linear(
                self.cost,
                self.problem,
                self.x,
                self.y,
                tol=self.tol,
                check_minima=False,
                check_feasibility=False,
            )
            self.cost.set_parameter_vector(torch.as_tensor(fit.rho))
            w_fit = self.A @ fit.rho.numpy()
            self.active_w = np.nonzero(w_fit <= 1e-12 * max(float(np.abs(w_fit).max()), 1e-300))[0]
        # fall back on the QP's own solution (its active set did not certify exactly)
        rho = fit.rho.numpy().astype(float)
        C = np.vstack([ones[None, :], self.A[self.active_w]])
        return rho, null_space(C, Q)


# --- the outer loop -------------------------------------------------------------------------


def reduced_residual(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    tol: float = 1e-6,
    feasibility_weight: float = 1.0,
    jacobian: bool = False,
    rtol: float = 1e-10,
) -> dict:
    """The reduced KKT residual at the constraints' current parameters (see the module).

    Args:
        cost: a :class:`SquaredFeatureCost` with linear maps.
        problem: the constraints, some with learnable parameters.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        tol: activity tolerance of inequalities.
        feasibility_weight: ``β`` of the feasibility rows.
        jacobian: also return ``"jacobian"`` ``(rows, p)``.
        rtol: rank cutoff of the multiplier elimination.

    Returns:
        A dict with ``"r"`` (the residual vector: per demo ``Tn`` stationarity rows, then
        ``√β`` times the feasibility rows), ``"rho"``, ``"w"``, ``"stationarity"``,
        ``"feasibility"`` and optionally ``"jacobian"``.
    """
    model = _make_model(cost, problem, x, y, tol, feasibility_weight, rtol)
    return model.evaluate(model.get(), jacobian)


def _make_model(cost, problem, x, y, tol, feasibility_weight, rtol) -> _Model:
    if not isinstance(cost, SquaredFeatureCost) or not cost.linear:
        raise ConfigError(
            "fit_joint needs a SquaredFeatureCost with linear weight maps (the exact QP inside)"
        )
    params = problem.constraint_parameters()
    if not params:
        raise ConfigError(
            "fit_joint: no constraint has learnable parameters (tensors that require grad); "
            "give a DiscreteDynamics params=... with learn=True, or use fit_linear for the "
            "weights alone"
        )
    if not feasibility_weight > 0:
        raise ConfigError(f"feasibility_weight must be > 0, got {feasibility_weight}")
    y = x.new_zeros(x.shape[0], 0) if y is None else y
    x, y = x.detach().to(torch.float64), y.detach().to(torch.float64)
    problem.check_inputs(x, y)
    return _Model(cost, problem, x, y, params, tol, feasibility_weight, rtol)


def _parameter_names(problem: Problem, params) -> list[str]:
    """A name per scalar parameter: a dynamics term's ``param_names``, else ``term[i]``."""
    owner: dict[int, tuple[str, list[str]]] = {}
    for term in problem.equalities + problem.inequalities:
        for prm in term.learnable_parameters():
            if id(prm) in owner:
                continue
            theta = getattr(term, "theta", None)
            names = list(getattr(term, "param_names", [])) if prm is theta else []
            owner[id(prm)] = (term.name, names)
    out: list[str] = []
    for prm in params:
        term_name, names = owner[id(prm)]
        if len(names) == prm.numel():
            out += names
        else:
            out += [f"{term_name}[{j}]" for j in range(len(out), len(out) + prm.numel())]
    return out


def _unidentified(ident, result: JointFitResult, unidentifiable: str) -> None:
    """Raise or warn that the demos leave a parameter combination free."""
    message = (
        f"fit_joint: {ident.describe()}\nThe fit returned one point of the solution set; "
        f"fix a parameter (learn=False, or fewer learnable tensors), reparametrize in the "
        f"determined combinations, add demos that excite the free ones, or pass "
        f"unidentifiable='warn'/'ignore' and read result.identifiability"
    )
    if unidentifiable == "raise":
        raise UnidentifiableParametersError(message, result)
    warnings.warn(message, UnidentifiableParametersWarning, stacklevel=3)


def fit_joint(
    cost: SquaredFeatureCost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor | None = None,
    *,
    options: FitOptions | Mapping[str, Any] | None = None,
    starts: int | torch.Tensor | np.ndarray | None = None,
    spread: float = 0.5,
    seed: int = 0,
    feasibility_weight: float = 1.0,
    tol: float | None = None,
    max_iterations: int = 100,
    xtol: float = 1e-14,
    ftol: float = 1e-30,
    rank_rtol: float = 1e-8,
    unidentifiable: str = "raise",
    check_weights: bool = True,
) -> JointFitResult:
    """Fit the cost weights and the constraints' learnable parameters to demos together.

    Variable projection (see the module): Levenberg-Marquardt over the constraint parameters
    ``θ`` on the reduced KKT residual, the weights being the exact QP at each ``θ``. The
    parameters are read from and written to the terms (their ``nn.Parameter`` s); the cost
    gets the weights of the solution.

    Args:
        cost: a :class:`SquaredFeatureCost` with linear maps.
        problem: the constraints; those with learnable tensors
            (:meth:`~torchikkt.problem.Term.learnable_parameters`) are fitted.
        x: ``(D, T+1, n)`` demos.
        y: ``(D, p)`` scenes.
        options: :class:`~torchikkt.kkt.FitOptions` (or a mapping of its keys) of the exact
            fit of the weights at the solution (without its feasibility and minimum checks:
            the fitted constraints leave a residual violation); its ``tol`` is the activity
            tolerance of the whole fit.
        starts: ``None`` (one start at the current parameters), an int ``S`` (the current
            parameters and ``S − 1`` random starts ``θ·exp(spread·ε)``, ``ε ~ N(0, 1)``), or
            explicit starts ``(S, p)``. The start with the smallest final residual is kept.
        spread: relative spread of the random starts.
        seed: seed of the random starts.
        feasibility_weight: ``β`` of the feasibility rows relative to the stationarity rows.
        tol: activity tolerance of inequalities (None: ``options.tol``, default 1e-6).
        max_iterations: Levenberg-Marquardt iterations per start.
        xtol: stop when a step changes no parameter by more than ``xtol`` (relative).
        ftol: stop when the objective falls below ``ftol`` times its start value.
        rank_rtol: relative singular-value cutoff of the steps and of the identifiability
            report.
        unidentifiable: what to do when the demos leave a parameter combination free:
            ``"raise"`` (:class:`UnidentifiableParametersError`, carrying the result),
            ``"warn"`` or ``"ignore"`` (return one point of the solution set; read
            :attr:`JointFitResult.identifiability` for what is determined).
        check_weights: also report the weights' identifiability at the solution.

    Returns:
        :class:`JointFitResult`.

    Raises:
        ConfigError: no learnable constraint parameter, a nonlinear weight map, bad options.
        UnidentifiableParametersError: see ``unidentifiable``.
        QPSolveError: the inner QP failed.
    """
    start_time = time.perf_counter()
    tol = (opts := FitOptions.resolve(options, {"tol": tol}, where="fit_joint")).tol
    opts.check_unbounded("fit_joint (its inner QP bounds the weights at 0)")
    if unidentifiable not in ("raise", "warn", "ignore"):
        raise ConfigError(f"unidentifiable must be 'raise', 'warn' or 'ignore': {unidentifiable!r}")
    model = _make_model(cost, problem, x, y, tol, feasibility_weight, 1e-10)
    names = _parameter_names(problem, model.params)
    start_list = start_points(starts, model.get(), spread, seed, names)
    best, tried = run_starts(model, start_list, max_iterations, xtol, ftol, rank_rtol)
    theta, ev, f, iters, status, history = best
    model.active_w = np.zeros(0, dtype=int)
    ev = model.evaluate(theta, True)  # sets θ in the terms, and the kept start's weights
    ident = parameter_identifiability(ev["jacobian"], theta, names, rank_rtol)
    # the exact weights at θ, as the exact fit reports them; the fitted θ leaves a residual
    # violation, weighed in the objective
    no_checks = opts.replace(check_minima=False, check_feasibility=False)
    weights = fit_linear(cost, problem, model.x, model.y, options=no_checks)
    w_ident = identifiability(cost, problem, model.x, model.y, tol=tol) if check_weights else None
    result = JointFitResult(
        theta=torch.as_tensor(theta),
        names=names,
        weights=weights,
        objective=float(ev["r"] @ ev["r"]),
        stationarity=ev["stationarity"],
        feasibility=ev["feasibility"],
        identifiability=ident,
        weight_identifiability=w_ident,
        iterations=iters,
        starts=tried,
        status=status,
        seconds=own_seconds(start_time),
        history=history,
    )
    if not ident.identifiable and unidentifiable != "ignore":
        _unidentified(ident, result, unidentifiable)
    return result
