"""plan() reuses the planner of an earlier call on the same structure, and only then."""

from __future__ import annotations

import threading

import pytest
import torch

from torchikkt.plan import Planner, clear_caches, plan
from torchikkt.plan.solver import PLANNERS
from torchikkt.plan.structure_key import structure_key
from torchikkt.problem import Linear, Problem, Scaled
from torchikkt.tasks import arm_problem


def fresh(cost, problem, x0, y, **kw):
    return Planner(cost, problem, kw.pop("options", None), **kw).solve(x0, y)


def assert_same(a, b):
    assert torch.equal(a.x, b.x) and torch.equal(a.objective, b.objective)
    assert a.multipliers.keys() == b.multipliers.keys()
    for name, lam in a.multipliers.items():
        assert torch.equal(lam, b.multipliers[name]), name
    assert a.history == b.history and a.status == b.status


def cached_planner(cost, problem):
    got = [v for v in PLANNERS._data.values() if v[1].cost is cost and v[1].problem is problem]
    assert len(got) == 1
    return got[0][1]


@pytest.fixture
def arm():
    clear_caches()
    yield arm_problem(12, 3, batch=2)
    clear_caches()


def test_a_second_call_reuses_the_planner_and_plans_the_same(arm):
    cost, problem, x0, y = arm
    first = plan(cost, problem, x0, y)
    planner = cached_planner(cost, problem)
    second = plan(cost, problem, x0, y, {"qp": "auto"})  # equal options: the same entry
    assert cached_planner(cost, problem) is planner and len(PLANNERS) == 1
    assert_same(first, second)
    assert_same(second, fresh(cost, problem, x0, y))
    plan(cost, problem, x0, y, {"qp": "off"})  # other options: another planner
    assert len(PLANNERS) == 2
    clear_caches()
    assert len(PLANNERS) == 0


def test_a_term_changed_in_place_or_replaced_is_prepared_again(arm):
    cost, problem, x0, y = arm
    plan(cost, problem, x0, y)
    limits = problem.inequalities[0]
    before = cached_planner(cost, problem)
    with torch.no_grad():
        limits.c.mul_(0.9)  # tighter joint limits, written in place
    tighter = plan(cost, problem, x0, y)
    assert cached_planner(cost, problem) is not before
    assert_same(tighter, fresh(cost, problem, x0, y))
    limits.C = -limits.C.flip(0)  # a new tensor of the same shape
    assert_same(plan(cost, problem, x0, y), fresh(cost, problem, x0, y))
    limits.times = list(range(1, problem.horizon + 1, 2))  # a plain attribute
    assert_same(plan(cost, problem, x0, y), fresh(cost, problem, x0, y))


def test_a_wrapped_term_changed_in_place_is_prepared_again(arm):
    cost, problem, x0, y = arm
    limits = problem.inequalities[0]
    scaled = Problem(
        problem.horizon,
        problem.state_dim,
        problem.features,
        problem.equalities,
        [Scaled(limits, 1.0)],
        scene_dim=problem.scene_dim,
    )
    before = plan(cost, scaled, x0, y)
    with torch.no_grad():
        limits.C.mul_(2.0)  # limits on 2 q (the wrapped term's Jacobian): tighter
    got = plan(cost, scaled, x0, y)
    assert_same(got, fresh(cost, scaled, x0, y))
    assert not torch.equal(got.x, before.x)


def test_a_term_added_to_the_problem_is_seen(arm):
    cost, problem, x0, y = arm
    plan(cost, problem, x0, y)
    key = structure_key(cost, problem)
    cap = Linear("cap", C=[[1.0, 1.0, 0.0]], c=[-0.4], times="all")
    problem.inequalities.append(cap)
    assert key is not None and not key.same(structure_key(cost, problem))
    res = plan(cost, problem, x0, y)
    assert "cap" in res.multipliers
    assert_same(res, fresh(cost, problem, x0, y))


def test_changed_weights_and_another_problem_object_plan_anew(arm):
    cost, problem, x0, y = arm
    plan(cost, problem, x0, y)
    with torch.no_grad():
        for prm in cost.parameters():
            prm.mul_(1.5)
    assert_same(plan(cost, problem, x0, y), fresh(cost, problem, x0, y))
    twin = Problem(
        problem.horizon,
        problem.state_dim,
        problem.features,
        problem.equalities,
        problem.inequalities,
        scene_dim=problem.scene_dim,
    )
    assert_same(plan(cost, twin, x0, y), fresh(cost, problem, x0, y))
    assert cached_planner(cost, twin) is not cached_planner(cost, problem)


def test_a_planner_in_use_is_not_shared(arm):
    cost, problem, x0, y = arm
    ref = plan(cost, problem, x0, y)
    entry = next(iter(PLANNERS._data.values()))
    lock: threading.Lock = entry[2]
    assert lock.acquire(blocking=False)  # as if another thread were planning with it
    try:
        assert_same(plan(cost, problem, x0, y), ref)  # a planner of its own
    finally:
        lock.release()
    assert next(iter(PLANNERS._data.values())) is entry


def test_the_cache_is_bounded(arm):
    cost, problem, x0, y = arm
    for backend in ("scipy", "torch", "dense", "auto", "scipy"):
        for qp in ("auto", "off"):
            plan(cost, problem, x0, y, {"qp": qp}, backend=backend)
    assert len(PLANNERS) == PLANNERS.maxsize


def test_a_numpy_array_of_a_term_is_keyed_by_its_entries(arm):
    import numpy as np

    cost, problem, x0, y = arm
    limits = problem.inequalities[0]
    limits.note = np.zeros(2)  # no version to go by
    plan(cost, problem, x0, y)
    before = cached_planner(cost, problem)
    plan(cost, problem, x0, y)
    assert cached_planner(cost, problem) is before  # unchanged: reused
    limits.note[1] = 1.0  # written in place
    plan(cost, problem, x0, y)
    assert cached_planner(cost, problem) is not before
