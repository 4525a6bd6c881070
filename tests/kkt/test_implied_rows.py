"""An inequality on the same steps as an equality (issue 24): the active set leaves out the
rows the equalities imply, the fit is the same as without them and reports them."""

from __future__ import annotations

import warnings

import pytest
import torch
from helpers import HORIZON, point_demos, point_features, set_hidden_weights

from torchikkt.costs import SquaredFeatureCost
from torchikkt.kkt import KKTLoss, fit_linear
from torchikkt.kkt.multipliers import active_sets
from torchikkt.problem import Linear, Problem

# the equalities are x_2[1] = 0.4 ("pin") and x_3[1] - x_2[1] = 0.2 ("slide")
BELOW = Linear("below", C=[[0.0, -1.0]], c=[0.4], order=0, times=[2])  # x_2[1] >= 0.4
ABOVE = Linear("above", C=[[0.0, 1.0]], c=[-0.4], order=0, times=[2])  # x_2[1] <= 0.4
# x_3[1] <= 0.6: its gradient is pin's plus slide's (dependent on the equalities, not a copy)
SUM = Linear("sum", C=[[0.0, 1.0]], c=[-0.6], order=0, times=[3])


@pytest.fixture(scope="module")
def demos():
    cost = SquaredFeatureCost(point_features(), HORIZON, weights="shared")
    set_hidden_weights(cost, seed=1)
    problem, d = point_demos("ineq", cost, count=4)
    return problem, d.x, d.y, cost.slot_weights().detach().clone()


def with_rows(problem, *rows):
    return Problem(
        HORIZON,
        problem.state_dim,
        problem.features,
        problem.equalities,
        list(problem.inequalities) + list(rows),
        scene_dim=4,
    )


def test_the_active_set_leaves_out_the_implied_rows(demos):
    problem, x, y, _ = demos
    plain = active_sets(problem, x, y)
    doubled = active_sets(with_rows(problem, BELOW, ABOVE, SUM), x, y)
    for a, b in zip(plain, doubled):
        assert b.labels == a.labels  # the wall (independent of the equalities) stays
        assert sorted(b.implied) == [("above", 2, 0), ("below", 2, 0), ("sum", 3, 0)]
        assert int(torch.linalg.matrix_rank(b.jacobian)) == b.size
    assert all(s.implied == [] for s in plain)


@pytest.mark.parametrize("nonneg", [False, True])
def test_the_fit_is_the_one_without_the_implied_rows_and_says_so(demos, nonneg):
    problem, x, y, hidden = demos
    cost = SquaredFeatureCost(point_features(), HORIZON, weights="shared")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no rank-deficiency warning, no poor-fit warning
        fit = fit_linear(
            cost, with_rows(problem, BELOW, ABOVE, SUM), x, y, nonneg=nonneg, check_minima=False
        )
    assert fit.loss < 1e-20
    torch.testing.assert_close(cost.slot_weights().detach(), hidden, rtol=1e-8, atol=1e-12)
    assert all(("below", 2, 0) in rows and ("sum", 3, 0) in rows for rows in fit.implied)
    assert "3 active inequality step(s) of above, below, sum left out" in fit.table()
    assert fit.to_dict()["implied"][0] == [list(r) for r in fit.implied[0]]


def test_the_kkt_loss_sees_the_same_active_sets(demos):
    problem, x, y, _ = demos
    cost = SquaredFeatureCost(point_features(), HORIZON, weights="shared")
    set_hidden_weights(cost, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        doubled = KKTLoss(with_rows(problem, BELOW, ABOVE), x, y)(cost)
    plain = KKTLoss(problem, x, y)(cost)
    torch.testing.assert_close(doubled.residuals, plain.residuals, rtol=1e-8, atol=1e-20)
    assert doubled.labels == plain.labels
