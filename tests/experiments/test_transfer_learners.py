"""The rich, kernel and neural learners of ``torchikkt reproduce transfer`` on a tiny setup.

The demos here are planned by the library's own planner with the in-span teacher (no
IPOPT needed): the iiwa7 task at ``T = 16``, 3 training scenes, test scenes with the table
outside the training range."""

from __future__ import annotations

import pytest
import torch

from torchikkt.costs import KernelCost, NeuralCost, SquaredFeatureCost
from torchikkt.experiments import transfer_learners as tl
from torchikkt.experiments.transfer import PLAN_OPTIONS
from torchikkt.experiments.transfer_tasks import (
    SPLITS,
    TRAIN_TABLE,
    draw_scenes,
    make_setup,
    violation,
)
from torchikkt.kkt import KKTLoss, fit_linear
from torchikkt.plan import PlanOptions, plan
from torchikkt.problem import Problem

T = 16


@pytest.fixture(scope="module")
def tiny():
    setup = make_setup("iiwa7", T, "span")
    x0, y = draw_scenes(setup, 3, (TRAIN_TABLE,), seed=0)
    xt0, yt = draw_scenes(setup, 2, SPLITS["extrapolation"], seed=5)
    teach = plan(setup.teacher, setup.teacher_problem, torch.cat([x0, xt0]), torch.cat([y, yt]))
    assert bool(teach.converged.all())
    return setup, teach.x[:3], y, xt0, yt, teach.x[3:]


def _fixed(setup, x, y) -> SquaredFeatureCost:
    """``ikkt-fixed``'s cost: the hand-picked features fit exactly (as transfer does)."""
    cons = setup.constraints
    problem = Problem(T, 7, setup.fixed, cons.equalities, cons.inequalities, scene_dim=4)
    cost = SquaredFeatureCost(setup.fixed, T, weights="shared")
    fit_linear(cost, problem, x, y, nonneg=True, check_minima=False)
    return cost


def test_rich_learner_recovers_an_in_span_teacher_and_keeps_moved_constraints(tiny):
    setup, x, y, xt0, yt, xt = tiny
    cost, problem, info = tl.fit_rich_learner(setup, x, y)
    # every library candidate with a weight per step: more weights than the library's maps
    assert info["features"] >= 8 and info["parameters"] > 5 * info["features"]
    assert info["fit_loss"] < 1e-16  # the teacher's terms are in the library
    res = plan(cost, problem, xt0, yt, PLAN_OPTIONS)
    assert bool(res.converged.all())
    assert float(violation(setup, res.x, yt).max()) <= 1e-8
    assert float((res.x - xt).abs().max()) < 1e-4  # the teacher's plan, outside the range


def test_kernel_learner_picks_its_width_on_the_training_demos(tiny, monkeypatch):
    setup, x, y, xt0, yt, _ = tiny
    widths = (0.5, 3.0)
    seen = {}
    real = tl.cross_validate_width

    def spy(problem, xs, ys, candidates, **kwargs):
        seen.update(x=xs, widths=list(candidates), **kwargs)
        seen["search"] = real(problem, xs, ys, candidates, **kwargs)
        return seen["search"]

    monkeypatch.setattr(tl, "cross_validate_width", spy)
    cost, problem, info = tl.fit_kernel_learner(setup, x, y, widths)
    assert isinstance(cost, KernelCost) and cost.num_centers == 3
    # the width is the leave-one-demo-out choice on the training demos only
    assert seen["x"] is x and seen["widths"] == list(widths)
    assert seen["criterion"] == tl.KERNEL_CRITERION and seen["alpha_nonneg"]
    assert seen["scene_width"] == tl.kernel_scene_widths(4)
    search = seen["search"]
    assert search.best == widths[min(range(2), key=lambda i: (float(search.scores[i]), -widths[i]))]
    assert info["width"] == search.best and float(cost.width[0]) == search.best
    assert float(cost.alpha.detach().sum()) == pytest.approx(-1.0)  # wells: oriented by curvature
    start = tl.plan_start(cost, xt0, yt)
    torch.testing.assert_close(start, cost.initial_guess(xt0, yt))
    res = plan(cost, problem, start, yt, PLAN_OPTIONS)
    assert float(violation(setup, res.x, yt).max()) <= 1e-8


def test_neural_learner_is_seeded_and_lowers_the_kkt_loss(tiny):
    setup, x, y, xt0, yt, _ = tiny
    fixed = _fixed(setup, x, y)
    hyper = {"max_iter": 8, "hidden": (8,)}
    cost, problem, info = tl.fit_neural_learner(setup, x, y, fixed, hyper)
    again, _, _ = tl.fit_neural_learner(setup, x, y, fixed, hyper)
    other, _, _ = tl.fit_neural_learner(setup, x, y, fixed, {**hyper, "seed": 1})
    assert isinstance(cost, NeuralCost) and problem.features == []
    for a, b in zip(cost.parameters(), again.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert any(not torch.equal(a, b) for a, b in zip(cost.parameters(), other.parameters()))
    # the fixed terms are the hand-picked features at their exactly fitted shared weights
    want = [float(w.detach()[0]) for w in fixed.feature_weights()]
    assert cost.fixed_weights.tolist() == pytest.approx(want, rel=1e-12)
    assert info["fit_loss"] < 0.9 * info["initial_loss"]
    recomputed = float(KKTLoss(setup.constraints, x, y)(cost).loss.detach())
    assert info["fit_loss"] == pytest.approx(recomputed, rel=1e-10)
    assert tl.plan_start(cost, xt0, yt) is xt0
    res = plan(cost, problem, xt0, yt, PLAN_OPTIONS)
    assert float(violation(setup, res.x, yt).max()) <= 1e-8


def test_neural_learner_plans_with_its_exact_hessian(tiny):
    setup, x, y, xt0, yt, _ = tiny
    cost, problem, _ = tl.fit_neural_learner(setup, x, y, _fixed(setup, x, y), {"max_iter": 8})
    planned = tl.planned_cost(tl.NEURAL_NAME, cost)
    other = _fixed(setup, x, y)
    assert tl.planned_cost(tl.RICH, other) is other  # the other learners plan as they are
    res = plan(planned, problem, xt0, yt, PLAN_OPTIONS)
    assert res.status == ("converged", "converged"), res.status
    assert float(violation(setup, res.x, yt).max()) <= 1e-8
    assert isinstance(planned, tl.ExactHessian) and planned.residuals(res.x, yt) is None
    assert cost.residuals(res.x, yt) is not None  # the Gauss-Newton blocks it hides
    torch.testing.assert_close(planned(res.x, yt), cost(res.x, yt), rtol=0, atol=0)


def test_plan_learner_retries_every_learners_unconverged_scenes_by_the_interior_method(tiny):
    setup, x, y, xt0, yt, _ = tiny
    cost, problem, _ = tl.fit_rich_learner(setup, x, y)
    short = PlanOptions(warn=False, max_iterations=1)  # stops the scenes at the limit
    first = plan(cost, problem, xt0, yt, short)
    stopped = ~first.converged
    assert bool(stopped.any())
    got = tl.plan_learner(tl.RICH, cost, problem, xt0, yt, short)
    assert torch.equal(got.retried, stopped) and bool(got.converged.all())
    assert got.status == ("converged", "converged")
    again = plan(cost, problem, xt0[stopped], yt[stopped], tl.RETRY)
    torch.testing.assert_close(got.x[stopped], again.x, rtol=0, atol=0)  # from the start
    torch.testing.assert_close(got.x[~stopped], first.x[~stopped], rtol=0, atol=0)
    want = first.iterations.clone()
    want[stopped] += again.iterations
    torch.testing.assert_close(got.iterations, want)
    assert float(violation(setup, got.x, yt).max()) <= 1e-8
    # the rule reads the planner's status only: every learner's scenes are retried alike
    other = tl.plan_learner("ikkt-fixed", cost, problem, xt0, yt, short)
    assert torch.equal(other.retried, stopped)
    torch.testing.assert_close(other.x, got.x, rtol=0, atol=0)
