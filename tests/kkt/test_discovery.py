"""Feature discovery: forward selection over a candidate library on the training demos."""

from __future__ import annotations

import pytest
import torch

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError
from torchikkt.kkt import PlannedValidation, fit_linear, planned_error, select_features
from torchikkt.kkt.planned import fold_indices
from torchikkt.plan import PlanOptions, make_demos
from torchikkt.problem import Acceleration, Linear, Problem, StateTarget, Velocity
from torchikkt.robot.library import Candidate

DT = torch.float64
T, N = 12, 2


def candidates():
    """A point mass: velocity, acceleration, a goal, and two decoys."""
    return [
        Candidate(Velocity("velocity"), "shared", "smoothness"),
        Candidate(Acceleration("acceleration", from_rest=True), "shared", "smoothness"),
        Candidate(StateTarget("goal", target=(0, 2), times="final"), "shared", "reach"),
        Candidate(Linear("x0_only", torch.tensor([[1.0, 0.0]], dtype=DT)), "shared", "decoy"),
        Candidate(StateTarget("middle", target=(2, 4), times=[T // 2]), "shared", "reach"),
    ]


def demos(teacher: list[str], weights: dict[str, float], count: int = 4):
    cands = {c.name: c.term for c in candidates()}
    feats = [cands[n] for n in teacher]
    problem = Problem(T, N, feats, scene_dim=4)
    cost = SquaredFeatureCost(
        feats, T, weights={n: {"type": "shared", "init": weights[n]} for n in teacher}
    )
    gen = torch.Generator().manual_seed(1)
    y = torch.randn(count, 4, generator=gen, dtype=DT)
    x0 = 0.3 * torch.randn(count, N, generator=gen, dtype=DT)
    out = make_demos(cost, problem, x0, y, options=PlanOptions(warn=False))
    return out.x, y, Problem(T, N, [], scene_dim=4)


def test_selection_finds_the_teachers_features_and_fits_exactly():
    x, y, problem = demos(
        ["acceleration", "goal", "middle"], {"acceleration": 1.0, "goal": 50.0, "middle": 10.0}
    )
    got = select_features(candidates(), problem, x, y, base=("goal",))
    assert set(got.chosen) == {"goal", "acceleration", "middle"}
    assert got.fit.loss < 1e-20
    # the base alone leaves a residual; the library's loss is the floor
    assert got.path[0].loss > 1e-7 and got.library.loss <= 1e-20
    # greedy picked velocity first (a stand-in for acceleration); the backward pass drops it
    assert "velocity" in got.path[1].features
    # the weights come back: acceleration : goal : middle = 1 : 50 : 10
    w = {k: float(v.mean()) for k, v in got.fit.feature_weights.items()}  # shared: one per step
    torch.testing.assert_close(
        torch.tensor([w["goal"] / w["acceleration"], w["middle"] / w["acceleration"]], dtype=DT),
        torch.tensor([50.0, 10.0], dtype=DT),
        rtol=1e-6,
        atol=0,
    )
    assert "loss" in got.table() and got.to_dict()["chosen"] == list(got.chosen)


def test_a_teacher_outside_the_base_leaves_a_residual_the_selection_removes():
    x, y, problem = demos(["velocity", "goal"], {"velocity": 1.0, "goal": 20.0})
    base_only = select_features(candidates(), problem, x, y, base=("goal",), max_features=1)
    assert base_only.chosen == ("goal",) and base_only.fit.loss > 1e-6
    full = select_features(candidates(), problem, x, y, base=("goal",))
    assert "velocity" in full.chosen and full.fit.loss < 1e-20
    assert "x0_only" not in full.chosen  # a decoy that explains nothing is not taken


def test_bad_calls_are_library_errors():
    x, y, problem = demos(["acceleration", "goal"], {"acceleration": 1.0, "goal": 5.0}, count=2)
    with pytest.raises(ConfigError, match="at least one candidate"):
        select_features([], problem, x, y)
    with pytest.raises(ConfigError, match="not candidates"):
        select_features(candidates(), problem, x, y, base=("nope",))
    twice = candidates() + [candidates()[0]]
    with pytest.raises(ConfigError, match="unique"):
        select_features(twice, problem, x, y)
    odd = [Candidate(Velocity("v"), "rbf", "smoothness")]
    with pytest.raises(ConfigError, match="'shared' or 'direct'"):
        select_features(odd, problem, x, y)


def test_the_ranked_search_follows_the_library_fit_to_the_teachers_features():
    x, y, problem = demos(
        ["acceleration", "goal", "middle"], {"acceleration": 1.0, "goal": 50.0, "middle": 10.0}
    )
    got = select_features(candidates(), problem, x, y, base=("goal",), strategy="ranked")
    assert got.strategy == "ranked" and set(got.chosen) == {"goal", "acceleration", "middle"}
    assert got.fit.loss < 1e-20
    # no detour through velocity: the library's fit gives it no weight
    assert all("velocity" not in step.features for step in got.path)
    assert list(got.finalists) == ["ranked"]
    both = select_features(candidates(), problem, x, y, base=("goal",))
    assert set(both.finalists) == {"forward", "ranked"}
    # both searches fit exactly with the same set: the tie goes to the forward search
    assert both.strategy == "forward" and set(both.chosen) == set(got.chosen)
    assert "ranked search" in both.table() and both.to_dict()["strategy"] == "forward"


def test_planned_error_is_zero_for_the_teachers_set_and_not_for_a_wrong_one():
    x, y, problem = demos(["velocity", "goal"], {"velocity": 1.0, "goal": 20.0})
    spec = PlannedValidation(folds=2)
    got = select_features(candidates(), problem, x, y, base=("goal",), validation=spec)
    assert set(got.chosen) == {"goal", "velocity"}
    for step in got.finalists.values():  # held-out demos planned with the fitted set
        assert step.planned is not None and step.planned < 1e-6
        assert len(step.planned_errors) == len(x)

    def fit_on(names, rest):
        cost = SquaredFeatureCost(
            [c.term for c in candidates() if c.name in names], T, weights="shared"
        )
        sub = Problem(T, N, [], scene_dim=4)
        fit_linear(cost, sub, x[rest], y[rest], nonneg=True, check_minima=False, warn=False)
        return cost, sub

    wrong = planned_error(["goal", "acceleration"], fit_on, x, y, spec)
    assert wrong.median > 1e-3 and wrong.mean >= wrong.median * 0.5
    assert fold_indices(5, 2) == [[0, 2, 4], [1, 3]] and fold_indices(3, 9) == [[0], [1], [2]]


def test_bad_strategies_and_validations_are_config_errors():
    x, y, problem = demos(["acceleration", "goal"], {"acceleration": 1.0, "goal": 5.0}, count=2)
    with pytest.raises(ConfigError, match="strategy must be one of"):
        select_features(candidates(), problem, x, y, strategy="beam")
    with pytest.raises(ConfigError, match="at least 2 training demos"):
        select_features(candidates(), problem, x[:1], y[:1], validation=PlannedValidation())
    for bad in ({"folds": 1}, {"folds": True}, {"atol": -1.0}, {"options": {"tol": 1}}):
        with pytest.raises(ConfigError, match="PlannedValidation"):
            PlannedValidation(**bad)
    with pytest.raises(ConfigError, match="at least 2 training demos"):
        fold_indices(1, 3)


def test_a_tried_set_whose_qp_fails_scores_inf_and_the_search_goes_on(monkeypatch):
    """PIQP may not solve a badly conditioned tried set (e.g. members of a family with flat
    combinations): that set scores inf with status "qp_failed"; the search keeps going."""
    from torchikkt.errors import QPSolveError
    from torchikkt.kkt import discovery

    x, y, problem = demos(["velocity", "goal"], {"velocity": 1.0, "goal": 20.0})
    real = discovery.fit_linear

    def flaky(cost, *args, **kwargs):
        names = {f.name for f in cost.features}
        if names == {"goal", "x0_only"}:
            raise QPSolveError("PIQP did not solve the inverse KKT QP (a test)")
        return real(cost, *args, **kwargs)

    monkeypatch.setattr(discovery, "fit_linear", flaky)
    got = select_features(candidates(), problem, x, y, base=("goal",), strategy="forward")
    failed = [s for s in got.tried if s.status == "qp_failed"]
    assert [set(s.features) for s in failed] == [{"goal", "x0_only"}]
    assert failed[0].loss == float("inf")
    assert "velocity" in got.chosen and got.fit.loss < 1e-20


def test_normalized_by_the_base_a_flat_pair_does_not_soak_up_the_weight():
    """sin²(x₁) + cos²(x₁) = 1: with equal weights the two candidates are a flat cost. With
    Σ w = 1 a set of the goal and the pair (no velocity) then fits "exactly" by scaling the
    goal's weight away; normalized by the base (the goal's weight is 1) it cannot, and the
    selection takes the teacher's velocity."""
    from torchikkt.problem import Function

    x, y, problem = demos(["velocity", "goal"], {"velocity": 1.0, "goal": 20.0})
    pair = [
        Candidate(Function("sin", lambda xw, yy: torch.sin(xw[-1, :1]), 1, 0), "shared", "pair"),
        Candidate(Function("cos", lambda xw, yy: torch.cos(xw[-1, :1]), 1, 0), "shared", "pair"),
    ]
    goal = candidates()[2].term
    feats = [goal, *(c.term for c in pair)]
    opts = {"nonneg": True, "check_minima": False, "warn": False}
    plain = fit_linear(SquaredFeatureCost(feats, T, "shared"), problem, x, y, **opts)
    cost = SquaredFeatureCost(feats, T, "shared")
    kept = fit_linear(cost, problem, x, y, normalize=["goal"], **opts)
    assert float(kept.feature_weights["goal"].sum()) == pytest.approx(1.0, abs=1e-9)
    assert plain.loss < 1e-6 * kept.loss  # the flat pair took the weight
    got = select_features(
        [*candidates(), *pair], problem, x, y, base=("goal",),
        options={"nonneg": True, "normalize": ["goal"]},
    )  # fmt: skip
    assert "velocity" in got.chosen and got.fit.loss < 1e-20
