"""The forward problem: constrained trajectory optimization by augmented Lagrangian.

.. math::

    \\min_{x_{1:T}} f(x, y) \\quad \\text{s.t.}\\quad h(x, y) = 0,\\; g(x, y) \\le 0

:func:`plan` minimizes, per scene, the augmented Lagrangian (Nocedal & Wright 2006, Sec. 17.4;
Toussaint 2017)

.. math::

    L_A(x) = f + \\sum (λ_h h + \\tfrac{μ}{2} h^2)
             + \\sum \\tfrac{1}{2μ}(\\max(0, λ_g + μ g)^2 - λ_g^2)

with a Gauss-Newton inner loop (``H = 2 Jᵀ diag(w) J + μ J_cᵀ J_c`` over the equality rows and
the inequality rows with ``λ_g + μ g > 0``, assembled and factorized in block-banded form, see
:mod:`torchikkt.plan.banded`; by default plus the second derivatives of nonlinear terms, see
``PlanOptions.second_order``), Levenberg-Marquardt damping and an Armijo backtracking line
search. After each inner solve ``λ_h ← λ_h + μ h`` and ``λ_g ← max(0, λ_g + μ g)``; ``μ`` grows
when the violation did not drop enough. Costs without :meth:`~torchikkt.costs.Cost.residuals`
use autograd: the gradient and the exact Hessian from Hessian-vector products (dense for small
problems, column-compressed to a band otherwise).

After each outer iteration a *KKT polish* may run (once the violation is small or the active
set stopped changing): Newton's method on the KKT conditions of the equalities plus a working
set of inequality rows (those with ``λ_g > 0``). Each step solves the KKT system through the
banded Cholesky factor of ``H + ρ A_Wᵀ A_W`` and the small dense Schur complement, keeping
``λ_g ≥ 0`` by a bound-constrained dual QP, so rows that should leave the working set leave in
one step (a larger ``ρ`` or, where ``H`` stays indefinite on the rows' null space, the step
of ``Ĥ + δ s I``, an inertia correction; a sparse LU of the whole KKT matrix is the fallback
for many rows); inactive rows that become violated join it
(primal-dual active set). The polish is accepted only if all KKT conditions hold: stationarity
and violation within tolerance, ``λ_g ≥ 0`` on the working set and ``g ≤ tol`` elsewhere (whose
multipliers are then exactly 0). It gives machine-precision ``x`` and multipliers; otherwise
the AL iterations continue.

All scenes of a batch are solved together; each keeps its own ``μ``, damping and multipliers
and is frozen once it has converged (or stalled).

Where the problem is a convex QP with scene-independent matrices (every term affine, a
squared-feature cost with scene-independent weights; ``PlanOptions.qp = "auto"``), the
augmented Lagrangian is skipped: :mod:`torchikkt.plan.convex` solves each scene by active-set
steps on one banded Cholesky factor prepared per planner, and only the scenes it cannot solve
(checked by the same KKT conditions) go to the augmented Lagrangian.
"""

from __future__ import annotations

import dataclasses
import threading
import warnings
from collections.abc import Hashable, Mapping
from typing import Any

import torch

from ..costs.base import Cost
from ..errors import ShapeError
from ..problem.problem import Problem
from ..problem.reuse import evaluation_scope
from ..progress import report, watched
from .augmented import ALSolver, ALState
from .backends import LinearSolver, get_backend
from .caches import BoundedCache
from .convex import QPStructure, qp_applies
from .evaluation import term_jacobian
from .inputs import check_cost_finite, initial_trajectory, start_multipliers
from .interior import InteriorSolver, InteriorState
from .model import Model, Preparation
from .options import (
    STATUSES,
    PlanNotConvergedError,
    PlanNotConvergedWarning,
    PlanOptions,
    PlanResult,
    precision_statuses,
)
from .stalls import statuses
from .structure_key import StructureKey, structure_key

__all__ = [
    "PlanNotConvergedError",
    "Planner",
    "PlanNotConvergedWarning",
    "PlanOptions",
    "PlanResult",
    "STATUSES",
    "kkt_residuals",
    "plan",
]


# ------------------------------------------------------------------------------------------
# public API
# ------------------------------------------------------------------------------------------


class Planner:
    """A planner built once for a (cost, problem, options) and solved for many scenes.

    Like a CasADi solver object: everything that does not depend on the scenes is prepared on
    the first :meth:`solve` for a dtype and device and reused afterwards (the band structure,
    the feature weights, the constant Jacobians of affine terms and the constant parts of the
    Gauss-Newton matrix). :func:`plan` is the one-call form,
    ``Planner(cost, problem, options).solve(x0, y)``.

    The cost's weights are read when a solve prepares; a later solve checks them and prepares
    again if they changed (e.g. after a fit step), so the planner never plans with stale
    weights; so are the affine terms' learnable parameters. A term's other tensors (a
    non-learnable ``C``, ``times`` or ``indices``) are read once: after changing one, build a
    new planner (:func:`plan` compares them and does so itself).

    Args:
        cost: the cost ``f(x, y)``; squared-feature costs (with
            :meth:`~torchikkt.costs.Cost.residuals`) use Gauss-Newton, others autograd.
        problem: horizon, state size and constraints (its features are not used; the cost
            carries its own).
        options: :class:`PlanOptions` or a mapping for :meth:`PlanOptions.from_dict`.
        backend: the linear-algebra backend, a registered name or a
            :class:`~torchikkt.plan.backends.LinearSolver` instance (``None``:
            ``options.backend``).

    Raises:
        ConfigError: for bad options or an unknown backend.
    """

    def __init__(
        self,
        cost: Cost,
        problem: Problem,
        options: PlanOptions | Mapping[str, Any] | None = None,
        *,
        backend: str | LinearSolver | None = None,
    ) -> None:
        self.cost = cost
        self.problem = problem
        self.options = PlanOptions.coerce(options)
        self.backend = get_backend(self.options.backend if backend is None else backend)
        self._prepared: dict[tuple[torch.dtype, str], Preparation] = {}
        self._qp: dict[tuple[torch.dtype, str], tuple[Preparation, QPStructure | None]] = {}

    def _prepare(self, x: torch.Tensor, y: torch.Tensor) -> Preparation:
        key = (x.dtype, str(x.device))
        prep = self._prepared.get(key)
        if prep is None or not prep.matches(x):
            prep = Preparation(self.cost, self.problem, self.options, x[:1], y[:1])
            self._prepared[key] = prep
        return prep

    def solve(
        self,
        x0: torch.Tensor,
        y: torch.Tensor | None = None,
        *,
        init: torch.Tensor | None = None,
        multipliers: Mapping[str, torch.Tensor] | None = None,
    ) -> PlanResult:
        """Plan optimal trajectories for a batch of scenes.

        Args:
            x0: start states ``(B, n)`` or initial trajectories ``(B, T+1, n)`` (a warm
                start; ``x0[:, 0]`` is the fixed start).
            y: scenes ``(B, p)`` (``None``: ``p = 0``).
            init: initial trajectories ``(B, T+1, n)`` for start states ``x0 (B, n)`` (their
                ``x_0`` is replaced by ``x0``); default: ``x0`` repeated.
            multipliers: optional warm start of the multipliers, name -> ``(B, R, m)``.

        Returns:
            A :class:`PlanResult`; ``dtype`` and device follow ``x0``.

        Warns:
            PlanNotConvergedWarning: when some scene did not converge (unless ``warn=False``).

        Raises:
            ShapeError: for inputs that do not fit the problem (or a cost built for another
                horizon).
            NonFiniteError: NaN / inf in ``x0``, ``y`` or the cost's parameters.
            ConfigError: for multipliers of unknown constraints.
        """
        problem, opts = self.problem, self.options
        x = initial_trajectory(problem, x0)
        if init is not None:
            if torch.as_tensor(x0).ndim != 2:
                raise ShapeError("give init only with start states x0 of shape (B, n)")
            guess = initial_trajectory(problem, torch.as_tensor(init).to(x))
            if guess.shape != x.shape:
                raise ShapeError(
                    f"init must have shape {tuple(x.shape)} (one trajectory per start state), "
                    f"got {tuple(guess.shape)}"
                )
            guess[:, 0] = x[:, 0]
            x = guess
        b = x.shape[0]
        if y is None:
            y = x.new_zeros(b, 0)
        y = torch.as_tensor(y).to(device=x.device, dtype=x.dtype).detach()
        problem.check_inputs(x, y)
        problem.check_finite(x, y, what="plan start x0 / scenes")
        check_cost_finite(self.cost)
        problem.check_cost(self.cost)
        lam_h, lam_g = start_multipliers(problem, x, multipliers)
        result = self._solve(x, y, lam_h, lam_g, qp=opts.qp == "auto")
        result = precision_statuses(result, (opts.tol_stationarity, opts.tol_violation))
        if watched("plan.progress"):  # a progress bar (torchikkt.progress): the final figures
            report(
                "plan.progress",
                done=b,
                total=b,
                violation=float(result.violation.max()) if b else 0.0,
                stationarity=float(result.stationarity.max()) if b else 0.0,
            )
        if opts.warn and not bool(result.converged.all()):
            bad = [i for i, c in enumerate(result.converged.tolist()) if not c]
            first = bad[0]
            warnings.warn(
                f"plan did not converge for {len(bad)} of {b} scenes (first: scene {first}, "
                f"status {result.status[first]!r}, stationarity "
                f"{float(result.stationarity[first]):.3g}, violation "
                f"{float(result.violation[first]):.3g}); "
                + (
                    result.messages[first]
                    or "raise max_outer / max_iterations, loosen the "
                    "tolerances or check that the constraints are feasible"
                ),
                PlanNotConvergedWarning,
                stacklevel=2,
            )
        return result

    def _solve(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        lam_h: list[torch.Tensor],
        lam_g: list[torch.Tensor],
        *,
        qp: bool,
        method: str | None = None,
    ) -> PlanResult:
        """Plan checked inputs: the QP path where it applies (``qp``), then ``method`` (``None``:
        the options') for the rest: the interior-point method, whose failed scenes go to the
        augmented Lagrangian, or the augmented Lagrangian."""
        problem = self.problem
        model = Model(self.cost, problem, self.options, x, y, self._prepare(x, y))
        opts = _precision_options(self.options, model, x, y)
        names = [t.name for t in problem.equalities + problem.inequalities]
        tolerances = (opts.tol_stationarity, opts.tol_violation)
        structure = self._qp_structure(model) if qp else None
        if structure is not None:  # a convex QP, solved by active-set steps (plan/qp.py)
            out = structure.solve(model, x, lam_g, opts)
            b = x.shape[0]
            result = PlanResult(
                x=out.x,
                multipliers=dict(zip(names, out.lam_h + out.lam_g)),
                status=("converged",) * b,
                converged=out.solved.clone(),
                iterations=out.iterations,
                history=out.history,
                objective=out.objective,
                stationarity=out.stationarity,
                violation=out.violation,
                tolerances=tolerances,
            )
            if bool(out.solved.all()):
                return result
            # the scenes it did not solve go to the augmented Lagrangian
            bad = torch.nonzero(~out.solved).flatten()
            rest = self._solve(
                x[bad], y[bad], [v[bad] for v in lam_h], [v[bad] for v in lam_g], qp=False
            )
            return _merge(result, rest, bad)
        if (opts.method if method is None else method) == "interior":
            return self._interior(model, x, y, lam_h, lam_g, opts)
        st = ALState(x, lam_h, lam_g, opts)
        if opts.mu_relative and problem.has_constraints:
            scale = model.penalty_scale(x)
            st.mu = st.mu * scale
            st.mu_max = st.mu_max * scale
        with evaluation_scope():  # terms may reuse work on equal inputs (problem/reuse.py)
            history = ALSolver(model, y, opts, self.backend).run(st)

        converged = (st.violation <= opts.tol_violation) & (
            st.stationarity <= opts.tol_stationarity
        )
        status, messages = statuses(st, converged)
        return PlanResult(
            x=st.x,
            multipliers=dict(zip(names, st.lam_h + st.lam_g)),
            status=status,
            converged=converged,
            iterations=st.iterations,
            history=history,
            objective=model.objective(st.x, model.all_scenes()),
            stationarity=st.stationarity,
            violation=st.violation,
            tolerances=tolerances,
            messages=messages,
        )

    def _interior(self, model: Model, x, y, lam_h, lam_g, opts: PlanOptions) -> PlanResult:
        """The interior-point method (:mod:`torchikkt.plan.interior`); its failed scenes are
        planned again from their starts by the augmented Lagrangian."""
        problem = self.problem
        names = [t.name for t in problem.equalities + problem.inequalities]
        st = InteriorState(model, x, lam_h, lam_g, opts)
        with evaluation_scope():  # terms may reuse work on equal inputs (problem/reuse.py)
            history = InteriorSolver(model, opts, self.backend).run(st)
        result = PlanResult(
            x=st.x,
            multipliers=dict(zip(names, st.lam_h + st.lam_g)),
            status=tuple("converged" if c else "max_iterations" for c in st.converged.tolist()),
            converged=st.converged.clone(),
            iterations=st.iterations,
            history=history,
            objective=st.objective,
            stationarity=st.stationarity,
            violation=st.violation,
            tolerances=(opts.tol_stationarity, opts.tol_violation),
        )
        bad = torch.nonzero(st.failed).flatten()
        if bad.numel() == 0:
            return result
        rest = self._solve(
            x[bad],
            y[bad],
            [v[bad] for v in lam_h],
            [v[bad] for v in lam_g],
            qp=False,
            method="augmented",
        )
        return _merge(result, rest, bad)

    def _qp_structure(self, model: Model) -> QPStructure | None:
        """The QP path's prepared structure for ``model``'s preparation, ``None`` where the
        problem is no convex QP with scene-independent matrices (built once per preparation)."""
        prep = model.prepared
        key = (prep.dtype, str(prep.device))
        cached = self._qp.get(key)
        if cached is None or cached[0] is not prep:
            structure = None
            if qp_applies(model):
                structure = QPStructure(model, self.backend)
                structure = structure if structure.ok else None
            cached = (prep, structure)
            self._qp[key] = cached
        return cached[1]


def _merge(qp: PlanResult, rest: PlanResult, bad: torch.Tensor) -> PlanResult:
    """The QP path's plans with those of the scenes ``bad`` replaced by ``rest`` (the AL's).

    ``iterations`` counts both paths' steps; the history is the QP path's entries, then the
    AL's, each over all scenes (the QP scenes keep their final values, with ``mu`` 0).
    """
    x = qp.x.clone()
    x[bad] = rest.x
    multipliers = {}
    for name, lam in qp.multipliers.items():
        lam = lam.clone()
        lam[bad] = rest.multipliers[name]
        multipliers[name] = lam
    status, messages = list(qp.status), list(qp.messages)
    for i, s, m in zip(bad.tolist(), rest.status, rest.messages):
        status[i], messages[i] = s, m

    def put(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        a = a.clone()
        a[bad] = b.to(a.dtype)
        return a

    converged = put(qp.converged, rest.converged)
    iterations = qp.iterations.clone()
    iterations[bad] += rest.iterations.to(iterations)
    objective = put(qp.objective, rest.objective)
    stationarity = put(qp.stationarity, rest.stationarity)
    violation = put(qp.violation, rest.violation)
    history = list(qp.history)
    idx = bad.tolist()
    base = {
        "objective": objective.tolist(),
        "violation": violation.tolist(),
        "stationarity": stationarity.tolist(),
        "mu": [0.0] * x.shape[0],
    }
    for h in rest.history:
        entry: dict[str, Any] = {"outer": len(history)}
        for key, full in base.items():
            values = list(full)
            for i, v in zip(idx, h[key]):
                values[i] = v
            entry[key] = values
        entry["polished"] = [idx[i] for i in h["polished"]]
        history.append(entry)
    return PlanResult(
        x=x,
        multipliers=multipliers,
        status=tuple(status),
        converged=converged,
        iterations=iterations,
        history=history,
        objective=objective,
        stationarity=stationarity,
        violation=violation,
        tolerances=qp.tolerances,
        messages=tuple(messages),
    )


def _precision_options(
    opts: PlanOptions, model: Model, x: torch.Tensor, y: torch.Tensor
) -> PlanOptions:
    """``opts`` with the tolerances raised to what the dtype of ``x`` can reach.

    float64 plans keep the options as given; for lower precision the tolerances are at least
    ``tolerances.stationarity_floor`` ``ε G`` and ``tolerances.violation_floor`` ``ε X`` (see
    :class:`~torchikkt.plan.option_groups.Tolerances`), with
    ``G = max(1, ‖∇f‖∞, mean |diag ∇²f| · X)`` at the initial trajectories of the batch and
    ``X = max(1, ‖x‖∞, ‖y‖∞)``.
    """
    eps = torch.finfo(x.dtype).eps
    if eps <= torch.finfo(torch.float64).eps:
        return opts
    ev = model.evaluate(x, model.all_scenes(), derivatives=True)
    grad_f, hess_f = ev.derivatives()
    size = max(1.0, float(x.abs().max()), float(y.abs().max()) if y.numel() else 0.0)
    curvature = float(hess_f.diagonal().abs().mean()) * size
    grad = max(1.0, float(grad_f.abs().max()), curvature)
    floors = opts.tolerances
    raised = dataclasses.replace(
        floors,
        stationarity=max(opts.tol_stationarity, floors.stationarity_floor * eps * grad),
        violation=max(opts.tol_violation, floors.violation_floor * eps * size),
    )
    return dataclasses.replace(opts, tolerances=raised)


def plan(
    cost: Cost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor | None = None,
    options: PlanOptions | Mapping[str, Any] | None = None,
    *,
    multipliers: Mapping[str, torch.Tensor] | None = None,
    backend: str | LinearSolver | None = None,
) -> PlanResult:
    """Plan optimal trajectories for a batch of scenes (one call of a :class:`Planner`).

    Args:
        cost: the cost ``f(x, y)``; squared-feature costs (with
            :meth:`~torchikkt.costs.Cost.residuals`) use Gauss-Newton, others autograd.
        problem: horizon, state size and constraints (its features are not used; the cost
            carries its own).
        x0: start states ``(B, n)`` (the initial guess repeats them) or initial trajectories
            ``(B, T+1, n)`` (a warm start; ``x0[:, 0]`` is the fixed start).
        y: scenes ``(B, p)`` (``None``: ``p = 0``).
        options: :class:`PlanOptions` or a mapping for :meth:`PlanOptions.from_dict`.
        multipliers: optional warm start of the multipliers, name -> ``(B, R, m)``.
        backend: the linear-algebra backend, a registered name or a
            :class:`~torchikkt.plan.backends.LinearSolver` instance (``None``:
            ``options.backend``).

    Returns:
        A :class:`PlanResult`; ``dtype`` and device follow ``x0``.

    Warns:
        PlanNotConvergedWarning: when some scene did not converge (unless ``warn=False``).

    Raises:
        ShapeError: for inputs that do not fit the problem.
        ConfigError: for bad options.
    """
    opts = PlanOptions.coerce(options)
    key, found = _cached_planner(cost, problem, opts, backend)
    if found is not None:
        planner, lock = found
        try:
            return planner.solve(x0, y, multipliers=multipliers)
        finally:
            lock.release()
    planner = Planner(cost, problem, opts, backend=backend)
    result = planner.solve(x0, y, multipliers=multipliers)
    if key is not None:  # (its structure after the call: a term may note that it warned)
        PLANNERS.put(key, (structure_key(cost, problem).keep(), planner, threading.Lock()))
    return result


PLANNERS: BoundedCache[tuple[StructureKey, Planner, threading.Lock]] = BoundedCache(4)
"""The planners of the last :func:`plan` calls, per (cost, problem, options, backend) with
the :class:`~torchikkt.plan.structure_key.StructureKey` they were prepared for (they hold
their cost and problem; :func:`~torchikkt.plan.clear_caches` drops them)."""


def _cached_planner(
    cost: Cost, problem: Problem, opts: PlanOptions, backend: str | LinearSolver | None
) -> tuple[Hashable | None, tuple[Planner, threading.Lock] | None]:
    """The cache key of a :func:`plan` call (``None``: options that cannot be a key) and the
    planner of an earlier call on the same structure, locked for this call (``None`` where
    there is none, or it is in use by another thread)."""
    spec = opts.backend if backend is None else backend
    try:
        key = (id(cost), id(problem), opts, spec if isinstance(spec, str) else id(spec))
        hash(key)
    except TypeError:  # options holding unhashable values: no reuse
        return None, None
    got = PLANNERS.get(key)
    if got is None or got[1].cost is not cost or got[1].problem is not problem:
        return key, None
    if not got[0].same(structure_key(cost, problem)):
        return key, None  # changed since: a new planner takes its place
    if not got[2].acquire(blocking=False):
        return None, None  # in use by another thread: plan with a new one, keep that one
    return key, (got[1], got[2])


def kkt_residuals(
    cost: Cost,
    problem: Problem,
    x: torch.Tensor,
    y: torch.Tensor,
    multipliers: Mapping[str, torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stationarity ``‖∇f + J_hᵀλ_h + J_gᵀλ_g‖∞`` and violation per scene.

    Args:
        cost: the cost.
        problem: the constraints.
        x: ``(B, T+1, n)``.
        y: ``(B, p)``.
        multipliers: name -> ``(B, R, m)`` for every constraint.

    Returns:
        ``(B,)`` stationarity and ``(B,)`` violation.
    """
    with torch.no_grad():
        grad = cost.gradient(x, y).detach()
        cons = problem.evaluate_constraints(x, y)
        for v in cons.equalities + cons.inequalities:
            if v.values.shape[1] > 0:
                grad = grad + term_jacobian(v).rmatvec(multipliers[v.term.name].to(v.values))
        viol = cons.max_violation().to(x)
    return grad.abs().flatten(1).amax(1), viol
