"""Statuses that mean what they say: float32 plans that hold only the float32 tolerances
(``precision_limited``), and the bench rows of the statuses (torchikkt.bench.plan_status)."""

from __future__ import annotations

import warnings

import pytest
import torch

from torchikkt.bench.plan_status import bench_infeasible, bench_precision, infeasible_problem
from torchikkt.errors import ConfigError, PlanNotConvergedWarning
from torchikkt.plan import Planner, plan, stalls
from torchikkt.tasks import iiwa_task


@pytest.fixture(scope="module")
def iiwa_plans():
    """The issue's case: bench plan's iiwa_task (T = 20, 4 scenes) in float64 and float32."""
    cost, problem, x0, y = iiwa_task(20, 4)
    planner = Planner(cost, problem)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlanNotConvergedWarning)
        return cost, y, planner.solve(x0, y), planner.solve(x0.float(), y.float())


def test_float32_iiwa_plans_are_not_called_converged(iiwa_plans):
    cost, y, r64, r32 = iiwa_plans
    assert r64.status == ("converged",) * 4
    # float32 holds only its raised tolerances; some of these plans end far from float64's
    assert r32.status == ("precision_limited",) * 4 and not r32.converged.any()
    assert r32.tolerances[0] > 1e-9 and r32.tolerances[1] > 1e-10
    assert all("plan in float64" in m for m in r32.messages)
    f64, f32 = cost(r64.x, y).detach(), cost(r32.x.double(), y).detach()
    assert float(((f32 - f64) / f64).max()) > 1e-3  # why "converged" would overstate


def test_float32_plans_that_hold_the_requested_tolerances_converge(iiwa_plans):
    cost, y, _, r32 = iiwa_plans
    problem = iiwa_task(20, 4)[1]
    x0 = r32.x[:, 0]
    tol_s, tol_v = r32.tolerances
    with warnings.catch_warnings():
        warnings.simplefilter("error", PlanNotConvergedWarning)
        held = plan(
            cost, problem, x0, y.float(), {"tol_stationarity": tol_s, "tol_violation": tol_v}
        )
    assert held.status == ("converged",) * 4 and held.messages == ("",) * 4


def test_the_precision_rows_compare_float32_with_float64():
    rows = bench_precision([("arm7", 20, 2)], repeats=1)
    (row,) = rows
    assert row["f64_status"] == "2 converged" and row["f32_status"] == "2 precision_limited"
    assert 0.0 <= row["max_dx"] < 1e-3 and abs(row["rel_objective"]) < 1e-4


def test_the_infeasible_rows_report_infeasible():
    pytest.importorskip("casadi")
    (row,) = bench_infeasible([("arm7_via_beyond_limit", 20, 2)], repeats=1, unchecked=False)
    assert row["ours_status"] == "2 infeasible"
    assert row["ipopt_status"] == "2 Infeasible_Problem_Detected"
    assert "via (step 10)" in row["message"] and "limits (step 10)" in row["message"]
    with pytest.raises(ConfigError, match="unknown infeasible bench problem"):
        infeasible_problem("nope", 20, 1)
    assert bool((infeasible_problem("iiwa7_plane_out_of_reach", 20, 1)[3][:, 3] == 1.5).all())
    assert torch.is_floating_point(infeasible_problem("arm7_via_beyond_limit", 20, 1)[3])


def _flat_iiwa_plan():
    """Issue 24: a learned cost with its weight piled on the reach term (acceleration 1e-9 of
    it) leaves the trajectory nearly free; its plans ran to max_iterations (1031 steps on
    this scene)."""
    from torchikkt.costs import SquaredFeatureCost

    _, problem, x0, y = iiwa_task(20, 4)
    x0, y = x0[:1], y[:1]  # the first scene: the one that ran 1031 steps
    weights = {
        "acc": {"type": "shared", "init": 1e-7},
        "reach": {"type": "shared", "init": 100.0},
    }
    flat = SquaredFeatureCost(problem.features, 20, weights=weights)
    with pytest.warns(PlanNotConvergedWarning, match="nearly flat"):
        return plan(flat, problem, x0, y)


def test_plans_of_a_flat_cost_fail_fast_and_say_why():
    """The early check: after the first outer iteration (35 steps) the cost's Hessian is
    singular on the directions the constraints leave free, so the plan stops there."""
    res = _flat_iiwa_plan()
    assert res.status == ("stalled",) and int(res.iterations[0]) < 60
    assert "leave free" in res.messages[0] and "give the transition features" in res.messages[0]


def test_the_late_stall_rule_still_stops_what_the_early_check_lets_through(monkeypatch):
    """Without the early check (EARLY_STEPS out of reach) the plan stops once 300 steps
    brought no progress, with the advice (585 steps on this scene)."""
    monkeypatch.setattr(stalls, "EARLY_STEPS", 10**9)
    res = _flat_iiwa_plan()
    assert res.status == ("stalled",) and 300 <= int(res.iterations[0]) < 1000
    assert "give the transition features" in res.messages[0] and "steps without" in res.messages[0]


def test_free_curvature_sees_the_directions_the_constraints_leave_free():
    """A cost flat on the first T-1 steps (velocity 1e-12 of the final goal) is flat there
    (1e-13) unless equalities pin those steps (then 1: only the goal's curvature is left)."""
    from torchikkt.costs import SquaredFeatureCost
    from torchikkt.plan import PlanOptions
    from torchikkt.plan.model import Model
    from torchikkt.problem import Problem, StateTarget, Velocity

    T, n = 8, 2
    feats = [Velocity("v"), StateTarget("goal", target=(0, 2), times="final")]
    weights = {"v": {"type": "shared", "init": 1e-12}, "goal": {"type": "shared", "init": 1.0}}
    cost = SquaredFeatureCost(feats, T, weights=weights)
    pin = StateTarget("pin", target=(0, 2), times=list(range(1, T)))
    x = torch.randn(1, T + 1, n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    y = torch.zeros(1, 2, dtype=torch.float64)
    got = []
    for eqs in ([], [pin]):
        model = Model(cost, Problem(T, n, feats, eqs, scene_dim=2), PlanOptions(), x, y)
        ev = model.evaluate(x, torch.tensor([0]), derivatives=True)
        got.append(float(stalls.free_curvature(ev, [])[0]))
    assert got[0] < stalls.FLAT_CURVATURE < 0.5 < got[1] <= 1.0 + 1e-9
