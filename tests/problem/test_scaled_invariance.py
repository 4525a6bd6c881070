"""What ``Scaled`` changes in a fit and a plan (issue 24: the docs claimed it changes nothing).

A factor common to all features leaves the normalized weights and the plans as they are, also
when the features do not fit the demos; a factor on *some* features changes their normalized
weights (by ``1/s²`` when the fit is exact, and then the plans stay), and where the features do
not fit the demos, the trade-off and so the plans."""

from __future__ import annotations

import torch
from helpers import HORIZON, point_demos, point_features, set_hidden_weights

from torchikkt.costs import SquaredFeatureCost
from torchikkt.kkt import fit_linear
from torchikkt.plan import plan
from torchikkt.problem import Problem, Scaled


def demos():
    """Exact demos of all point features (shared weights), with equalities and the wall."""
    cost = SquaredFeatureCost(point_features(), HORIZON, weights="shared")
    set_hidden_weights(cost, seed=1)
    problem, d = point_demos("ineq", cost, count=4)
    return problem, d.x, d.y


def learn(problem, x, y, factors: dict[str, float], drop: tuple[str, ...] = ()):
    """Fit (shared weights) the point features minus ``drop``, each scaled by its factor."""
    feats = [Scaled(f, factors.get(f.name, 1.0)) for f in point_features() if f.name not in drop]
    prob = Problem(
        HORIZON, problem.state_dim, feats, problem.equalities, problem.inequalities, scene_dim=4
    )
    cost = SquaredFeatureCost(feats, HORIZON, weights="shared")
    fit = fit_linear(cost, prob, x, y, check_minima=False, warn=False)
    w = torch.stack([v.detach()[0] for v in cost.feature_weights()])
    return w, float(fit.loss), plan(cost, prob, x[:, 0], y).x


def test_a_common_factor_changes_no_weight_and_no_plan_even_when_the_fit_is_inexact():
    problem, x, y = demos()
    w1, loss1, x1 = learn(problem, x, y, {}, drop=("via",))  # the learner lacks the via term
    every = {f.name: 100.0 for f in point_features()}
    w2, loss2, x2 = learn(problem, x, y, every, drop=("via",))
    assert loss1 > 1e-6  # the features do not fit the demos
    torch.testing.assert_close(w2, w1, rtol=1e-7, atol=1e-10)
    assert abs(loss2 / (loss1 * 100.0**4) - 1.0) < 1e-6  # the residual scales by s²
    torch.testing.assert_close(x2, x1, rtol=0, atol=1e-7)


def test_a_factor_on_one_feature_divides_its_weight_when_the_fit_is_exact():
    problem, x, y = demos()
    w1, loss1, x1 = learn(problem, x, y, {})
    w2, _, x2 = learn(problem, x, y, {"goal": 10.0})
    assert loss1 < 1e-16
    effective = w2 * torch.tensor([100.0 if f.name == "goal" else 1.0 for f in point_features()])
    # w_e s_e² is the old weight up to the normalization (Σ w = 1 over all steps' slots)
    torch.testing.assert_close(effective / effective[0], w1 / w1[0], rtol=1e-6, atol=0)
    assert float((w2 / w1).max() / (w2 / w1).min()) > 50  # the normalized weights change
    torch.testing.assert_close(x2, x1, rtol=0, atol=1e-7)


def test_a_factor_on_one_feature_changes_the_plans_when_the_fit_is_inexact():
    problem, x, y = demos()
    w1, _, x1 = learn(problem, x, y, {}, drop=("via",))
    w2, _, x2 = learn(problem, x, y, {"goal": 10.0}, drop=("via",))
    effective = w2 * torch.tensor(
        [100.0 if n == "goal" else 1.0 for n in ("acc", "vel", "goal", "lin")]
    )
    assert float((effective / effective[0] - w1 / w1[0]).abs().max()) > 1e-3
    assert float((x2 - x1).abs().max()) > 1e-3
