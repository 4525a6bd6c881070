"""Statuses that mean what they say: float32 plans that hold only the float32 tolerances
(``precision_limited``), and the bench rows of the statuses (torchikkt.bench.plan_status)."""

from __future__ import annotations

import warnings

import pytest
import torch

from torchikkt.bench.plan_status import bench_infeasible, bench_precision, infeasible_problem
from torchikkt.errors import ConfigError, PlanNotConvergedWarning
from torchikkt.plan import Planner, PlanOptions, plan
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


def test_plans_of_a_flat_cost_stop_early_and_say_why():
    """Issue 24: a learned cost with its weight piled on the reach term (acceleration 1e-9 of
    it) leaves the trajectory nearly free; its plans ran to max_iterations (1031 steps on
    this scene). Now they stop once 100 steps (max_inner) brought no progress, with the advice."""
    from torchikkt.costs import SquaredFeatureCost

    _, problem, x0, y = iiwa_task(20, 4)
    x0, y = x0[:1], y[:1]  # the first scene: the one that ran 1031 steps
    weights = {
        "acc": {"type": "shared", "init": 1e-7},
        "reach": {"type": "shared", "init": 100.0},
    }
    flat = SquaredFeatureCost(problem.features, 20, weights=weights)
    with pytest.warns(PlanNotConvergedWarning, match="nearly flat"):
        res = plan(flat, problem, x0, y)
    # issue 22: 585 steps with a 300-step window and polishes run to their step budget
    assert res.status == ("stalled",) and int(res.iterations[0]) < 300
    assert "give the transition features" in res.messages[0]


def test_a_penalty_that_ran_away_no_longer_stops_a_plan():
    """Issue 22: scene 30 of the wide iiwa7 reach-touch scenes (T = 30) ran to max_iterations
    (1034 steps) while its penalty grew 1.8e2 -> 1.8e10 after inner loops that stopped far from
    stationary; the interior method converges there. Now μ grows only after solved subproblems
    (or three outer iterations without progress) and the plan converges (~650 steps: the one
    scene of the issue, ~2 s)."""
    from torchikkt.tasks.scenes import reach_touch_task

    cost, problem, x0, y = reach_touch_task("iiwa7", 30, 64, spread="wide", seed=0)[:4]
    res = Planner(cost, problem, PlanOptions(warn=False)).solve(x0[30:31], y[30:31])
    assert res.status == ("converged",) and int(res.iterations[0]) < 900
    assert max(h["mu"][0] for h in res.history) < 1e8  # 1.8e10 before
