"""The Python API's contracts: fit and plan give multipliers in one layout and one scale,
``fit`` has explicit keywords, features are given once."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from helpers import F64, assert_close

import torchikkt as ik
from torchikkt.config import load_recipe
from torchikkt.errors import ConfigError
from torchikkt.kkt import fit_linear, multipliers_by_constraint
from torchikkt.pipeline import build_problem, truth_cost, truth_weights
from torchikkt.plan import PlanOptions, plan

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def point2d():
    recipe = load_recipe(ROOT / "recipes/point2d.yaml")
    demos = ik.DemoSet.load(ROOT / "data/point2d/demos.npz").to(F64)
    problem = build_problem(recipe, demos.T, demos.n, demos.p)
    cost = ik.SquaredFeatureCost.from_problem(problem, "direct")
    result = ik.fit(cost, problem, demos.x, demos.y, nonneg=True, tol=1e-7)
    return recipe, demos, problem, cost, result


def test_fit_and_plan_multipliers_share_layout_and_scale(point2d):
    """Planning the demo scenes with the fitted cost (Σw = 1) gives the fit's multipliers
    back; the hidden cost the demos were made with gives them times its Σw."""
    recipe, demos, problem, cost, result = point2d
    assert_close(result.weights.sum(), 1.0)
    opts = PlanOptions(tol_stationarity=1e-11)
    again = plan(cost, problem, demos.x, demos.y, opts)
    truth = truth_cost(recipe, problem)
    scale = float(torch.cat(list(truth_weights(recipe, problem).values())).sum())
    hidden = plan(truth, problem, demos.x, demos.y, opts)
    assert set(result.multipliers) == set(again.multipliers) == {"contact", "above_line"}
    for name, lam in result.multipliers.items():
        assert lam.shape == again.multipliers[name].shape
        assert_close(lam, again.multipliers[name], rtol=1e-6, atol=1e-8, msg=name)
        assert_close(scale * lam, hidden.multipliers[name], rtol=1e-6, atol=1e-7, msg=name)
    assert (result.multipliers["contact"] != 0).all()
    assert (result.multipliers["above_line"] >= -1e-12).all()


def test_multipliers_by_constraint_places_the_active_rows(point2d):
    _, demos, problem, _, result = point2d
    again = multipliers_by_constraint(problem, result.labels, result.active_multipliers)
    for name, lam in result.multipliers.items():
        assert_close(again[name], lam, rtol=0, atol=0)
    # inactive inequality rows are exactly 0, active ones carry their value
    active = {(d, lab) for d, labels in enumerate(result.labels) for lab in labels}
    steps = problem.inequalities[0].steps(problem.horizon).tolist()
    for d in range(demos.D):
        for r, step in enumerate(steps):
            if (d, ("above_line", step, 0)) not in active:
                assert result.multipliers["above_line"][d, r, 0] == 0.0


def test_fit_keywords_are_explicit_and_checked(point2d):
    _, demos, problem, _, _ = point2d
    cost = ik.SquaredFeatureCost.from_problem(problem, "direct")
    with pytest.raises(ConfigError, match=r"\['restarts'\] apply to the nonlinear"):
        ik.fit(cost, problem, demos.x, demos.y, restarts=3)
    with pytest.raises(TypeError, match="unexpected keyword"):
        ik.fit(cost, problem, demos.x, demos.y, tolerance=1e-7)
    gauss = ik.SquaredFeatureCost.from_problem(problem, {"via": "gaussian"}, default="shared")
    with pytest.raises(ConfigError, match=r"\['method'\] apply to the linear"):
        ik.fit(gauss, problem, demos.x, demos.y, method="projected")
    # the explicit keywords reach fit_linear
    a = ik.fit(cost, problem, demos.x, demos.y, tol=1e-7, method="projected")
    b = fit_linear(
        ik.SquaredFeatureCost.from_problem(problem, "direct"),
        problem,
        demos.x,
        demos.y,
        tol=1e-7,
        method="projected",
    )
    assert a.method == b.method == "projected"
    assert_close(a.weights, b.weights, rtol=0, atol=1e-12)
