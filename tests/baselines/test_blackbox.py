"""The black-box IOC baseline (CMA-ES around the planner, paper Sec. 5.2 / Fig. 11)."""

from __future__ import annotations

import importlib.util
import math
import sys

import pytest
import torch

from torchikkt.baselines.blackbox import BlackBoxResult, MissingDependencyError, fit_blackbox
from torchikkt.costs import Gaussian, LinearMap, SquaredFeatureCost
from torchikkt.errors import ConfigError, ShapeError
from torchikkt.plan import make_demos
from torchikkt.problem import Acceleration, FinalState, Problem, StateTarget

DT = torch.float64
T = 8
needs_cma = pytest.mark.skipif(
    importlib.util.find_spec("cma") is None,
    reason="needs the optional 'cma' (torchikkt[baselines])",
)


@pytest.fixture(scope="module")
def point():
    """A 2-D point: acceleration, goal from y, a via point; 2 demos with hidden weights."""
    features = [
        Acceleration("acc", from_rest=True),
        FinalState("goal", target=(0, 2)),
        StateTarget("via", target=[0.5, 1.5], times=[4]),
    ]
    problem = Problem(T, 2, features, scene_dim=2)
    hidden = SquaredFeatureCost(features, T, "shared")
    for name, w in {"acc": 1.0, "goal": 30.0, "via": 5.0}.items():
        hidden.maps[name].set_params(torch.tensor([w], dtype=DT))
    x0 = torch.tensor([[0.0, 0.0], [0.2, -0.1]], dtype=DT)
    y = torch.tensor([[1.0, 1.0], [1.2, 0.6]], dtype=DT)
    demos = make_demos(hidden, problem, x0, y)
    return features, problem, demos


def _fit(point, **kw) -> tuple[SquaredFeatureCost, BlackBoxResult]:
    features, problem, demos = point
    cost = SquaredFeatureCost(features, T, "shared")
    kw.setdefault("budget_seconds", 60.0)
    return cost, fit_blackbox(cost, problem, demos.x, demos.y, **kw)


def _fitness(cost, point) -> float:
    from torchikkt.plan import plan

    _, problem, demos = point
    res = plan(cost, problem, demos.x[:, 0], demos.y, {"warn": False})
    return float((res.x - demos.x).pow(2).sum())


@needs_cma
def test_cma_improves_on_the_initial_weights(point):
    features, problem, demos = point
    start = SquaredFeatureCost(features, T, "shared")
    initial = _fitness(start, point)
    cost, res = _fit(point, max_evaluations=60, popsize=6, seed=3)
    assert res.evaluations == 60 and res.stop_reason == "max_evaluations"
    assert res.iterations == 10  # 60 evaluations of a population of 6
    assert len(res.fitness_history) == res.iterations
    assert all(b <= a for a, b in zip(res.fitness_history, res.fitness_history[1:]))
    assert res.fitness < 0.5 * initial
    # the cost holds the best candidate, normalized to Σ w = 1, and it reproduces the fitness
    with torch.no_grad():
        w = cost.slot_weights()
    assert float(w.sum()) == pytest.approx(1.0, abs=1e-12) and bool((w >= 0).all())
    torch.testing.assert_close(w, res.weights)
    assert _fitness(cost, point) == pytest.approx(res.fitness, rel=1e-9)
    assert res.x.shape == demos.x.shape
    assert [t["evaluation"] for t in res.trace] == list(range(1, 61))
    assert min(t["fitness"] for t in res.trace) == pytest.approx(res.fitness)
    assert set(res.to_dict()) >= {"fitness", "evaluations", "iterations", "seconds", "stop_reason"}


@needs_cma
def test_budget_stops_after_at_least_one_evaluation(point):
    _, res = _fit(point, budget_seconds=1e-6)
    assert res.stop_reason == "budget_seconds"
    assert res.evaluations == 1 and res.iterations == 0 and res.fitness_history == []
    assert math.isfinite(res.fitness)


@needs_cma
def test_progress_reports_every_evaluation(point):
    seen: list[dict] = []
    _, res = _fit(point, max_evaluations=6, popsize=3, progress=seen.append)
    assert [e["evaluation"] for e in seen] == list(range(1, res.evaluations + 1))
    assert seen == res.trace and seen[-1]["best"] == res.fitness
    assert all(a["seconds"] <= b["seconds"] for a, b in zip(seen, seen[1:]))


@needs_cma
def test_same_seed_same_run(point):
    _, a = _fit(point, max_evaluations=12, popsize=4, seed=7)
    _, b = _fit(point, max_evaluations=12, popsize=4, seed=7)
    assert a.fitness_history == b.fitness_history
    torch.testing.assert_close(a.rho, b.rho)


def test_bad_inputs(point):
    features, problem, demos = point
    gaussian = SquaredFeatureCost(features, T, {"via": Gaussian()}, default="shared")
    with pytest.raises(ConfigError, match="linear"):
        fit_blackbox(gaussian, problem, demos.x, demos.y, max_evaluations=1)
    signed = SquaredFeatureCost(
        features, T, {"acc": LinearMap([[1.0, -1.0]] * T)}, default="shared"
    )
    with pytest.raises(ConfigError, match="non-negative"):
        fit_blackbox(signed, problem, demos.x, demos.y, max_evaluations=1)
    cost = SquaredFeatureCost(features, T, "shared")
    with pytest.raises(ShapeError, match="positive"):
        fit_blackbox(cost, problem, demos.x, demos.y, initial=torch.tensor([1.0, 0.0, 1.0]))
    with pytest.raises(ConfigError, match="budget"):
        fit_blackbox(cost, problem, demos.x, demos.y, budget_seconds=0)
    with pytest.raises(ShapeError):
        fit_blackbox(cost, problem, demos.x[:, :-1], demos.y, max_evaluations=1)


def test_missing_cma_names_the_extra(point, monkeypatch):
    features, problem, demos = point
    monkeypatch.setitem(sys.modules, "cma", None)  # makes `import cma` raise ImportError
    cost = SquaredFeatureCost(features, T, "shared")
    with pytest.raises(MissingDependencyError, match=r"torchikkt\[baselines\]"):
        fit_blackbox(cost, problem, demos.x, demos.y, max_evaluations=1)
    assert issubclass(MissingDependencyError, ImportError)
