"""The rich, kernel and neural learners of ``torchikkt reproduce transfer`` (issue 24).

Each is fit to the training demos of :mod:`torchikkt.experiments.transfer` only and plans
the test scenes with the test scene's constraints, like the other IKKT rows:

* ``ikkt-rich``: every candidate of the generic feature library
  (:func:`torchikkt.robot.feature_library`) at once, each with a weight per step
  (``"direct"``, also the smoothness, orientation and reach terms the library itself
  weights once), after the feature design of Sec. 3.4 on the training demos
  (:func:`torchikkt.kkt.design_cost`), fit exactly (:func:`torchikkt.kkt.fit_linear`; the
  weights the demos leave unidentified get the fit's canonical solution);
* ``ikkt-kernel``: the RBF-kernel cost of Sec. 4 (:class:`torchikkt.costs.KernelCost`) on
  windows of two states, augmented with the reach target of the scene, its width chosen by
  leave-one-demo-out on the training demos (:func:`torchikkt.kkt.cross_validate_width`,
  criterion :data:`KERNEL_CRITERION`), ``α ≥ 0`` fit exactly
  (:func:`torchikkt.kkt.fit_kernel`; oriented by the curvature, a sum of wells around the
  demonstrated windows), planned from :meth:`~torchikkt.costs.KernelCost.initial_guess`;
* ``ikkt-neural``: a neural squared-feature cost (:class:`torchikkt.costs.NeuralCost`):
  the hand-picked features of ``ikkt-fixed`` at their exactly fitted weights as the fixed
  known terms (they set the scale and keep the trivial zero cost out) plus the squares of
  an MLP's features of ``(x_{t-1}, x_t, y, t)``, trained by L-BFGS on the KKT residual loss
  (:class:`torchikkt.kkt.KKTLoss`) of the training demos; the hyper-parameters
  (:data:`NEURAL`) are fixed a priori, the initialization seeded. It is planned with its
  exact Hessian (:func:`planned_cost`): its residuals give the planner only the
  Gauss-Newton matrix of the MLP's features, which converges linearly at a minimum where
  they are not zero.

Every learner of the experiment that plans (these three, the other IKKT learners and CIOC)
plans each test scene with the augmented Lagrangian (``transfer.PLAN_OPTIONS``, 400
iterations); a scene it leaves unconverged is planned once more from the same start by the
interior-point method (:data:`RETRY`, 400 steps): a rule fixed before any test scene, the
same for every learner, which uses the planner's own status only (:func:`plan_learner`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..costs import Cost, KernelCost, NeuralCost, SquaredFeatureCost
from ..kkt import KKTLoss, cross_validate_width, design_cost, fit_kernel, fit_linear
from ..plan import PlanOptions, plan
from ..problem import Problem, Term
from .transfer_tasks import Setup

__all__ = [
    "KERNEL_CRITERION",
    "KERNEL_WIDTHS",
    "NEURAL",
    "NEW",
    "QUICK",
    "RETRY",
    "RICH",
    "ExactHessian",
    "LearnerPlan",
    "fit_kernel_learner",
    "fit_neural_learner",
    "fit_rich_learner",
    "kernel_scene_widths",
    "new_learners",
    "plan_learner",
    "plan_start",
    "planned_cost",
]

RICH, KERNEL, NEURAL_NAME = "ikkt-rich", "ikkt-kernel", "ikkt-neural"
NEW = (RICH, KERNEL, NEURAL_NAME)
"""The learners of this module."""
RETRY = PlanOptions(warn=False, max_iterations=400, method="interior")
"""How :func:`plan_learner` plans a scene again that the first plan left unconverged."""
QUICK = (RICH,)
"""The new learners in ``--quick`` (the cheapest: one exact fit)."""
KERNEL_WIDTHS = (0.3, 1.0, 3.0, 10.0)
"""Candidate kernel widths (rad, every joint) for leave-one-demo-out."""
KERNEL_SCENE_WIDTH = 0.1
"""The kernel's scene width (m) on ``y[0:3]``, the reach target (the hinge task: the door's
position); the rest of the scene (the plane's height, the via box, the door angle) is left
to the constraints: width 1e3, which the kernel ignores (:func:`kernel_scene_widths`)."""
KERNEL_CRITERION = "trajectory"
"""How :func:`~torchikkt.kkt.cross_validate_width` scores a held-out training demo: the
RMS distance of its plan to it (the held-out relative KKT residual stays near 1 for every
width here and prefers the widest)."""
NEURAL: dict[str, Any] = {
    "hidden": (32, 32),
    "features": 4,
    "order": 1,
    "init_scale": 0.01,
    "max_iter": 200,
    "seed": 0,
}
"""The neural cost's hyper-parameters, fixed before any demo is seen."""


def _problem(setup: Setup, features: list[Term]) -> Problem:
    cons = setup.constraints
    return Problem(
        setup.horizon,
        cons.state_dim,
        features,
        cons.equalities,
        cons.inequalities,
        scene_dim=cons.scene_dim,
    )


def kernel_scene_widths(scene_dim: int) -> list[float]:
    """:data:`KERNEL_SCENE_WIDTH` on ``y[0:3]``, 1e3 (ignored) on the rest of the scene."""
    return [KERNEL_SCENE_WIDTH] * 3 + [1e3] * (scene_dim - 3)


def fit_rich_learner(
    setup: Setup, x: torch.Tensor, y: torch.Tensor
) -> tuple[SquaredFeatureCost, Problem, dict[str, Any]]:
    """``ikkt-rich``: the whole library with per-step weights, designed and fit exactly."""
    problem = _problem(setup, [c.term for c in setup.library])
    design = design_cost(problem, x, y, "direct")
    fit = fit_linear(design.cost, problem, x, y, nonneg=True, check_minima=False, warn=False)
    planned = _problem(setup, list(design.cost.features))
    info = {
        "fit_loss": float(fit.loss),
        "features": len(design.cost.features),
        "parameters": design.parameters,
    }
    return design.cost, planned, info


def fit_kernel_learner(
    setup: Setup,
    x: torch.Tensor,
    y: torch.Tensor,
    widths: tuple[float, ...] = KERNEL_WIDTHS,
    criterion: str = KERNEL_CRITERION,
) -> tuple[KernelCost, Problem, dict[str, Any]]:
    """``ikkt-kernel``: the width by leave-one-demo-out on ``x`` (the training demos), then
    the exact ``α`` on all of them."""
    problem = setup.constraints
    widths_y = kernel_scene_widths(problem.scene_dim or 0)
    search = cross_validate_width(
        problem,
        x,
        y,
        list(widths),
        criterion=criterion,
        order=1,
        scene_width=widths_y,
        alpha_nonneg=True,
        plan_options={"warn": False, "max_iterations": 400},
    )
    print(search.table(), flush=True)
    cost = KernelCost(x, y, search.best, order=1, scene_width=widths_y)
    fit = fit_kernel(cost, problem, alpha_nonneg=True)
    info = {"fit_loss": fit.loss, "features": cost.num_centers, "width": search.best}
    return cost, problem, info


def fit_neural_learner(
    setup: Setup,
    x: torch.Tensor,
    y: torch.Tensor,
    fixed: SquaredFeatureCost,
    hyper: dict[str, Any] | None = None,
) -> tuple[NeuralCost, Problem, dict[str, Any]]:
    """``ikkt-neural``: the MLP features on top of ``fixed`` (``ikkt-fixed``'s fitted cost,
    its shared weights kept), trained by L-BFGS on the KKT loss of the training demos."""
    opts = {**NEURAL, **(hyper or {})}
    with torch.no_grad():
        weights = [float(w[0]) for w in fixed.feature_weights()]
    cost = NeuralCost(
        setup.horizon,
        setup.constraints.state_dim,
        setup.constraints.scene_dim or 0,
        hidden=opts["hidden"],
        features=opts["features"],
        order=opts["order"],
        fixed=list(fixed.features),
        fixed_weights=weights,
        init_scale=opts["init_scale"],
        seed=opts["seed"],
    )
    cost.standardize(x, y)
    loss = KKTLoss(setup.constraints, x, y)
    with torch.no_grad():
        start = float(loss(cost).loss)
    opt = torch.optim.LBFGS(
        list(cost.parameters()),
        lr=1.0,
        max_iter=opts["max_iter"],
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-12,
        tolerance_change=1e-14,
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        value = loss(cost).loss / start  # scale free: the fixed terms' residual is 1
        value.backward()
        return value

    opt.step(closure)
    with torch.no_grad():
        final = float(loss(cost).loss)
    info = {"fit_loss": final, "features": opts["features"], "initial_loss": start}
    return cost, _problem(setup, []), info


def new_learners(
    setup: Setup, x: torch.Tensor, y: torch.Tensor, fixed: SquaredFeatureCost, quick: bool
) -> dict[str, tuple[Any, Problem, dict[str, Any]]]:
    """The new rows' learners, fitted on the training demos (``quick``: :data:`QUICK`)."""
    out: dict[str, tuple[Any, Problem, dict[str, Any]]] = {RICH: fit_rich_learner(setup, x, y)}
    if not quick:
        out[KERNEL] = fit_kernel_learner(setup, x, y)
        out[NEURAL_NAME] = fit_neural_learner(setup, x, y, fixed)
    return out


def plan_start(cost: Any, x0: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Where the planner starts: the cost's own guess where it has one (a capability: the
    kernel cost's weighted mean of its centers, far from which an RBF cost is flat), else
    the start states."""
    guess = getattr(cost, "initial_guess", None)
    return x0 if guess is None else guess(x0, y)


class ExactHessian(Cost):
    """``cost`` as a general cost (no :meth:`~torchikkt.costs.Cost.residuals`), so that the
    planner takes its exact Hessian from Hessian-vector products
    (``PlanOptions.inner.general_hessian``) instead of the Gauss-Newton matrix of its
    residuals.

    A :class:`~torchikkt.costs.NeuralCost`'s residuals carry the MLP's Jacobians but not its
    second derivatives (``2 φ ∇²φ``, which the planner adds only for the features of a
    :class:`~torchikkt.costs.SquaredFeatureCost`); where the learned features are not zero
    at the minimum, Gauss-Newton converges linearly and the plan stops at the iteration
    limit, feasible but not stationary (issue 24: every ``ikkt-neural`` plan of the via and
    hinge tasks' quick run did, violation ≤ 7e-10, stationarity ≈ 5e-9; with the exact
    Hessian each converged in 49–65 steps).
    """

    def __init__(self, cost: Cost) -> None:
        super().__init__()
        self.cost = cost

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The wrapped cost's value."""
        return self.cost(x, y)


def planned_cost(name: str, cost: Any) -> Any:
    """The cost learner ``name`` plans with: ``ikkt-neural``'s as :class:`ExactHessian` (a
    protocol of the learner, chosen before any plan: its cost's Gauss-Newton matrix is not
    its Hessian), every other learner's as it is."""
    if name == NEURAL_NAME:
        return ExactHessian(cost)
    return cost


@dataclass(frozen=True)
class LearnerPlan:
    """A learner's plans of the test scenes.

    Attributes:
        x: ``(B, T+1, n)`` the plans.
        converged: ``(B,)`` bool, the plan's status ``"converged"``.
        iterations: ``(B,)`` steps, both attempts' together for a retried scene.
        retried: ``(B,)`` bool, planned again by :data:`RETRY`.
        status: each scene's final status.
    """

    x: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor
    retried: torch.Tensor
    status: tuple[str, ...]


def plan_learner(
    name: str, cost: Any, problem: Problem, x0: torch.Tensor, y: torch.Tensor, options: Any
) -> LearnerPlan:
    """Plan the scenes ``y`` from ``x0`` with ``cost`` (:func:`planned_cost`, from
    :func:`plan_start`) by ``options``; the scenes left unconverged are planned once more
    from the same start by :data:`RETRY` (every learner: the rule reads only the planner's
    status, not the learner's name)."""
    planned, start = planned_cost(name, cost), plan_start(cost, x0, y)
    res = plan(planned, problem, start, y, options)
    x, status = res.x.clone(), list(res.status)
    iterations = res.iterations.clone()
    retried = ~res.converged
    if bool(retried.any()):
        again = retried.nonzero().flatten()
        res2 = plan(planned, problem, start[again], y[again], RETRY)
        x[again] = res2.x
        iterations[again] += res2.iterations
        for k, b in enumerate(again.tolist()):
            status[b] = res2.status[k]
    converged = torch.tensor([s == "converged" for s in status])
    return LearnerPlan(x, converged, iterations, retried, tuple(status))
