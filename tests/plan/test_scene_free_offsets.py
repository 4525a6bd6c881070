"""The offsets of scene-free affine terms, kept per preparation (plan/term_cache.py): the
capability, the plans against a preparation that keeps none, and staleness (a term's
tensors changed between plans, in place, by assignment and by an optimizer step)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchikkt.plan import Planner
from torchikkt.plan.term_cache import SceneFreeOffsets
from torchikkt.problem import (
    Acceleration,
    Function,
    Linear,
    Problem,
    Scaled,
    StateTarget,
    TermValue,
    Velocity,
)
from torchikkt.tasks import arm_problem

HORIZON = 12


def scene_free(term) -> bool:
    return bool(getattr(term, "scene_free", False))


def test_which_terms_read_no_scene():
    assert scene_free(Acceleration(from_rest=True)) and scene_free(Velocity("v"))
    assert scene_free(Linear("lin", C=torch.eye(2)))
    assert scene_free(StateTarget("fixed", target=[0.0, 1.0]))
    assert not scene_free(StateTarget("goal", target=(0, 2)))  # reads y[0:2]
    assert scene_free(Scaled(Velocity("v"), 2.0))
    assert not scene_free(Scaled(StateTarget("goal", target=(0, 2)), 2.0))
    assert not scene_free(Function("f", lambda xw, y: xw[0] - y[:2], dim=2))

    class Shifted(Linear):  # a window of its own: may read the scene
        def window(self, xw, y, t):
            return super().window(xw, y, t) + y[0]

    class Fast(Linear):
        def values(self, xw, y, t):
            return super().values(xw, y, t) + y[:, :1]

    class Said(Linear):
        scene_free = True

        def window(self, xw, y, t):
            return 2.0 * super().window(xw, y, t)

    class Evaluated(Linear):  # its own evaluate: may read the scene
        def evaluate(self, x, y, *, jacobian=True):
            return super().evaluate(x, y, jacobian=jacobian)

    c = torch.eye(2)
    assert not scene_free(Shifted("s", C=c)) and not scene_free(Fast("f", C=c))
    assert not scene_free(Evaluated("e", C=c))
    assert scene_free(Said("said", C=c))


def test_a_kept_offset_is_made_once_while_nothing_changes(monkeypatch):
    calls = []
    evaluate = Linear.evaluate

    def counted(self, *args, **kwargs):
        calls.append(self.name)
        return evaluate(self, *args, **kwargs)

    monkeypatch.setattr(Linear, "evaluate", counted)
    term = Linear("lin", C=torch.eye(2, dtype=torch.float64), c=torch.ones(2))
    kept = SceneFreeOffsets()
    zero, y = torch.zeros(3, HORIZON + 1, 2, dtype=torch.float64), torch.zeros(3, 1)
    first = kept.offset(term, zero, y)
    assert first.shape == (3, HORIZON, 2) and bool((first == 1).all())
    kept.offset(term, zero[:2], y[:2])
    assert calls == ["lin"]
    term.c[0] = 5.0  # in place
    assert float(kept.offset(term, zero, y)[2, 0, 0]) == 5.0
    term.c = torch.full((2,), 7.0)  # assigned
    assert float(kept.offset(term, zero, y)[1, 3, 1]) == 7.0
    term.name = "renamed"  # a plain attribute
    kept.offset(term, zero, y)
    term.extra = np.zeros(2)  # a numpy array, compared by its values
    kept.offset(term, zero, y)
    kept.offset(term, zero, y)
    term.extra[1] = 1.0
    kept.offset(term, zero, y)
    assert calls == ["lin", "lin", "lin", "renamed", "renamed", "renamed"]


def arm():
    cost, problem, x0, y = arm_problem(HORIZON, 3, batch=3)
    limits = problem.inequalities[0]
    return cost, problem, x0, y, limits


def solve_both(cost, problem, planner, x0, y):
    """The kept planner's plan and a fresh planner's, of scenes 1..2."""
    return planner.solve(x0[1:], y[1:]), Planner(cost, problem).solve(x0[1:], y[1:])


def check_same_plan(got, fresh):
    assert torch.equal(got.x, fresh.x)
    assert got.multipliers.keys() == fresh.multipliers.keys()
    for name, lam in got.multipliers.items():
        assert torch.equal(lam, fresh.multipliers[name]), name
    assert list(got.status) == list(fresh.status) == ["converged"] * 2


@pytest.mark.parametrize("change", ["in_place", "assigned", "optimizer"])
def test_changed_limits_give_the_new_plan(change):
    cost, problem, x0, y, limits = arm()
    planner = Planner(cost, problem)
    before = planner.solve(x0[1:], y[1:])
    if change == "in_place":
        limits.c.mul_(0.8)  # tighter limits
    elif change == "assigned":
        limits.c = 0.8 * limits.c
    else:
        limits.c = limits.c.clone().requires_grad_(True)
        planner.solve(x0[1:], y[1:])  # kept with the new tensor, then stepped in place
        limits.c.grad = limits.c.detach().clone()
        with torch.no_grad():  # an SGD step as torch.optim makes it: c ← 0.8 c, tighter
            limits.c.add_(limits.c.grad, alpha=-0.2)
    got, fresh = solve_both(cost, problem, planner, x0, y)
    check_same_plan(got, fresh)
    assert not torch.equal(got.x, before.x)  # the limits moved the plan


def test_the_arm_plans_are_those_without_kept_offsets():
    cost, problem, x0, y, _ = arm()
    ref_cost, ref_problem, _, _, _ = arm()
    for t in ref_problem.terms:
        t.scene_free = False  # (an instance attribute: every offset evaluated per call)
    kept, ref = Planner(cost, problem), Planner(ref_cost, ref_problem)
    for planner in (kept, ref):
        planner.solve(x0[:1], y[:1])
    for scenes in (slice(1, 3), slice(0, 3)):
        a, b = kept.solve(x0[scenes], y[scenes]), ref.solve(x0[scenes], y[scenes])
        rel = ((a.objective - b.objective).abs() / b.objective.abs()).max()
        assert float(rel) <= 1e-12
        lam_a, lam_b = a.multipliers["limits"], b.multipliers["limits"]
        assert torch.equal(lam_a > 0, lam_b > 0) and bool((lam_a > 0).any())  # active sets
        assert torch.equal(a.x, b.x)


class ModuleLinear(Linear, torch.nn.Module):
    """A Linear that is also a module (its C and c plain tensor attributes)."""

    def __init__(self, *args, **kwargs) -> None:
        torch.nn.Module.__init__(self)
        Linear.__init__(self, *args, **kwargs)


def test_a_term_module_s_plain_tensors_are_its_state():
    term = ModuleLinear("lin", C=torch.eye(2, dtype=torch.float64), c=torch.ones(2))
    kept = SceneFreeOffsets()
    zero, y = torch.zeros(2, HORIZON + 1, 2, dtype=torch.float64), torch.zeros(2, 1)
    kept.offset(term, zero, y)
    term.c.mul_(3.0)
    assert bool((kept.offset(term, zero, y) == 3.0).all())


def test_a_term_nested_deeper_than_followed_is_evaluated_every_time():
    inner = Linear("lin", C=torch.eye(2, dtype=torch.float64), c=torch.ones(2))
    term = inner
    for _ in range(4):  # Scaled(Scaled(Scaled(Scaled(Linear)))): the Linear's c not followed
        term = Scaled(term, 1.0)
    kept = SceneFreeOffsets()
    zero, y = torch.zeros(2, HORIZON + 1, 2, dtype=torch.float64), torch.zeros(2, 1)
    kept.offset(term, zero, y)
    inner.c.mul_(3.0)
    assert bool((kept.offset(term, zero, y) == 3.0).all())


class SceneLimits(Linear):
    """The arm's joint limits moved by the scene's first entry (in its own evaluate)."""

    def evaluate(self, x, y, *, jacobian=True):
        tv = super().evaluate(x, y, jacobian=jacobian)
        return TermValue(tv.term, tv.steps, tv.values + 0.3 * y[:, :1, None], tv.jacobian)


def test_a_term_with_its_own_evaluate_gives_each_scene_its_offset():
    cost, problem, x0, y, limits = arm()
    y[:, 0] = torch.tensor([0.0, -1.0, 1.0], dtype=y.dtype)

    def with_limits(free: bool) -> Problem:
        term = SceneLimits("limits", C=limits.C, c=limits.c, times="all")
        if not free:
            term.scene_free = False  # (the reference: its offset evaluated per call)
        return Problem(
            HORIZON,
            problem.state_dim,
            problem.features,
            problem.equalities,
            [term],
            scene_dim=problem.scene_dim,
        )

    got = Planner(cost, with_limits(True)).solve(x0, y)
    check = Planner(cost, with_limits(False)).solve(x0, y)
    assert torch.equal(got.x, check.x)


@pytest.mark.parametrize("write", ["data", "fused_adam"])
def test_a_write_that_bumps_no_version_gives_the_new_plan(write):
    cost, problem, x0, y, limits = arm()
    planner = Planner(cost, problem)
    limits.c = torch.nn.Parameter(limits.c.clone())
    before = planner.solve(x0[1:], y[1:])
    version = limits.c._version
    if write == "data":
        limits.c.data.sub_(0.05)  # tighter limits
    else:
        try:
            step = torch.optim.Adam([limits.c], lr=0.05, fused=True)
        except (RuntimeError, TypeError):  # (a torch without the fused CPU kernel)
            pytest.skip("no fused Adam on the CPU")
        limits.c.grad = torch.ones_like(limits.c)  # c ← c - 0.05: tighter limits
        step.step()
    assert limits.c._version == version  # (what the kept offset must not rely on)
    got, fresh = solve_both(cost, problem, planner, x0, y)
    check_same_plan(got, fresh)
    assert not torch.equal(got.x, before.x)  # the limits moved the plan


def test_a_target_turned_into_a_scene_slice_reads_each_scene():
    cost, problem, x0, y, _ = arm()
    via = problem.equalities[0]  # StateTarget("via", target=(n, n + 3)): reads the scene
    fixed = StateTarget("via", indices=via.indices, target=[0.1, 0.2, 0.3], times=via.times)
    equalities = [fixed, *problem.equalities[1:]]
    edited = Problem(
        HORIZON, problem.state_dim, problem.features, equalities, problem.inequalities,
        scene_dim=problem.scene_dim,
    )  # fmt: skip
    planner = Planner(cost, edited)
    planner.solve(x0, y)
    fixed.y_slice, fixed.target = via.y_slice, None  # now the scene's via point
    assert torch.equal(planner.solve(x0, y).x, Planner(cost, problem).solve(x0, y).x)
