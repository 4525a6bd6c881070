"""Tests of the neural squared-feature cost, torchikkt.costs.neural.

The demos are planned with torchikkt.plan under a known squared-feature cost (unit
acceleration plus a goal attraction ``10 ‖x_T - y[0:2]‖²``, and an equality pinning
``x_5[1] = y[2]``); the neural cost has the unit acceleration as its fixed known term and
must learn the goal attraction.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from helpers import F64

from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.neural import NeuralCost
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.kkt import KKTLoss
from torchikkt.plan import plan
from torchikkt.problem import Acceleration, FinalState, Problem, StateTarget, Velocity

T = 10
PLAN = {"warn": False, "tol_stationarity": 1e-7}


def goal_problem() -> Problem:
    feats = [Acceleration(from_rest=True), FinalState("goal", target=(0, 2))]
    pin = StateTarget("pin", indices=[1], target=(2, 3), times=[5])
    return Problem(T, 2, feats, [pin], scene_dim=3)


@pytest.fixture(scope="module")
def goal_demos():
    """10 optimal demos of the known cost (8 to train, 2 held out), planned."""
    problem = goal_problem()
    truth = SquaredFeatureCost(problem.features, T, "shared")
    truth.set_parameter_vector(torch.tensor([1.0, 10.0], dtype=F64))
    gen = torch.Generator().manual_seed(1)
    x0 = torch.rand(10, 2, generator=gen, dtype=F64) - 0.5
    goal = torch.rand(10, 2, generator=gen, dtype=F64) * 2.0 + 1.0
    pin = torch.rand(10, 1, generator=gen, dtype=F64)
    y = torch.cat([goal, pin], dim=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = plan(truth, problem, x0, y)
    assert res.all_converged
    return problem, res.x.detach(), y


@pytest.mark.parametrize("structure", ["mlp", "affine"])
@pytest.mark.parametrize("order", [0, 1, 2])
def test_residual_gradient_matches_autograd_and_is_differentiable(structure, order):
    cost = NeuralCost(
        T, 2, 3, hidden=[8, 8], features=3, order=order, structure=structure, init_scale=1.0, seed=2
    )
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, T + 1, 2, generator=gen, dtype=F64)
    y = torch.randn(4, 3, generator=gen, dtype=F64)
    cost.standardize(x, y)
    free = x[:, 1:].clone().requires_grad_(True)
    value = cost(torch.cat([x[:, :1], free], 1), y)
    (ref,) = torch.autograd.grad(value.sum(), free, create_graph=True)
    g = cost.gradient(x, y, create_graph=True)
    torch.testing.assert_close(g, ref, rtol=1e-12, atol=1e-12)
    # the parameter gradient of a loss on ∇ₓf (what the KKT loss needs) through the
    # per-window Jacobians equals the one through plain double backprop
    params = list(cost.parameters())
    p1 = torch.autograd.grad(g.pow(2).sum(), params)
    p2 = torch.autograd.grad(ref.pow(2).sum(), params)
    for a, b in zip(p1, p2):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    # residuals are the cost: Σ w ‖φ‖²
    blocks = cost.residuals(x, y)
    total = sum((blk.weights * blk.values.pow(2).sum(-1)).sum(-1) for blk in blocks)
    torch.testing.assert_close(total, value.detach(), rtol=1e-12, atol=1e-12)
    assert len(blocks) == 2 and blocks[0].jacobian.values.shape == (4, T, 3, order + 1, 2)


def test_affine_structure_is_affine_in_the_window():
    cost = NeuralCost(
        T, 2, 3, hidden=[8], features=2, order=1, structure="affine", init_scale=1.0, seed=0
    )
    y = torch.randn(3, dtype=F64)
    t = torch.tensor(4.0, dtype=F64)
    a, b = torch.randn(2, 2, dtype=F64), torch.randn(2, 2, dtype=F64)
    f0 = cost.window(torch.zeros(2, 2, dtype=F64), y, t)
    lhs = cost.window(0.3 * a + 0.7 * b, y, t)
    rhs = 0.3 * cost.window(a, y, t) + 0.7 * cost.window(b, y, t)
    torch.testing.assert_close(lhs, rhs, rtol=1e-12, atol=1e-12)
    assert float(f0.detach().abs().max()) > 0


def test_zero_mlp_leaves_the_fixed_term_so_zero_is_not_a_solution(goal_demos):
    """With the MLP's output zeroed the cost is exactly the fixed unit acceleration term,
    whose KKT loss on the demos is far from 0; without fixed terms the zero cost wins."""
    problem, x, y = goal_demos
    cost = NeuralCost(T, 2, 3, hidden=[8], features=2, order=0, seed=0)
    with torch.no_grad():
        cost.mlp[-1].weight.zero_()
        cost.mlp[-1].bias.zero_()
    acc = SquaredFeatureCost([Acceleration(from_rest=True)], T, "shared")
    torch.testing.assert_close(cost(x, y).detach(), acc(x, y).detach(), rtol=1e-14, atol=1e-14)
    loss = KKTLoss(problem, x, y)
    assert float(loss(cost).loss) > 1e-3
    free = NeuralCost(T, 2, 3, hidden=[8], features=2, order=0, fixed=[], seed=0)
    with torch.no_grad():
        free.mlp[-1].weight.zero_()
        free.mlp[-1].bias.zero_()
    assert float(loss(free).loss) == 0.0


def test_training_reduces_the_kkt_residual_100x_and_plans_closer(goal_demos):
    """Adam on the KKT loss (the convex "affine" structure); then the held-out scenes are
    planned with the learned and with the initial cost from the same start."""
    problem, x, y = goal_demos
    tr, te = slice(0, 8), slice(8, 10)

    def make():
        c = NeuralCost(
            T,
            2,
            3,
            hidden=[16, 16],
            features=2,
            order=0,
            structure="affine",
            init_scale=1.0,
            seed=0,
        )
        c.standardize(x[tr], y[tr])
        return c

    cost, initial = make(), make()
    loss_fn = KKTLoss(problem, x[tr], y[tr], reduction="mean")
    start = float(loss_fn(cost).loss)
    opt = torch.optim.Adam(cost.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        out = loss_fn(cost)
        out.loss.backward()
        opt.step()
    end = float(loss_fn(cost).loss)
    print(f"KKT loss {start:.3e} -> {end:.3e} ({start / end:.0f}x)")
    assert end <= start / 100.0, (start, end)
    errors = {}
    for name, c in (("learned", cost), ("initial", initial)):
        with torch.no_grad():
            res = plan(c, problem, x[te, 0], y[te], PLAN)
        errors[name] = (res.x - x[te]).pow(2).sum(-1).mean(1).sqrt()
    print("plan RMSE", {k: v.tolist() for k, v in errors.items()})
    assert bool((errors["learned"] < errors["initial"]).all()), errors
    assert float(errors["learned"].max()) < 0.5 * float(errors["initial"].min()), errors


def test_general_mlp_plans_with_the_forward_planner(goal_demos):
    """The general structure plans (Gauss-Newton on its residual blocks) and the plans meet
    the constraints."""
    problem, x, y = goal_demos
    cost = NeuralCost(T, 2, 3, hidden=[8, 8], features=2, order=1, init_scale=1.0, seed=3)
    cost.standardize(x, y)
    with torch.no_grad():
        res = plan(cost, problem, x[:3, 0], y[:3], PLAN)
    assert all(s == "converged" for s in res.status)
    assert float(res.violation.max()) <= 1e-9
    torch.testing.assert_close(res.x[:, 5, 1], y[:3, 2], rtol=0, atol=1e-9)


def test_bad_options_are_errors():
    with pytest.raises(ConfigError):
        NeuralCost(T, 2, 0, activation="relu6")
    with pytest.raises(ConfigError):
        NeuralCost(T, 2, 0, structure="deep")
    with pytest.raises(ConfigError):
        NeuralCost(
            T, 2, 0, fixed=[Acceleration(from_rest=True), Velocity()], fixed_weights=[1.0, 2.0, 3.0]
        )
    cost = NeuralCost(T, 2, 1, hidden=[4], features=1)
    with pytest.raises(ShapeError):
        cost(torch.zeros(1, T + 1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64))
    empty = cost(torch.zeros(0, T + 1, 2, dtype=F64), torch.zeros(0, 1, dtype=F64))
    assert empty.shape == (0,)
