"""Infeasible plans (torchikkt.plan.feasibility): the certificate, the status and its message,
no false alarms, and scenes that leave the batch."""

from __future__ import annotations

import warnings

import pytest
import torch

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import PlanNotConvergedWarning
from torchikkt.plan import Planner, PlanOptions, plan
from torchikkt.plan.backends import get_backend
from torchikkt.plan.feasibility import minimum_violation
from torchikkt.plan.model import Model, Preparation
from torchikkt.plan.options import STATUSES
from torchikkt.problem import Acceleration, Problem, StateTarget
from torchikkt.tasks import arm_problem, iiwa_task

INFEASIBLE = (839, 967)
"""The scenes of ``arm_problem(50, 7, batch=1024, seed=1)`` whose via point of joint 1 lies
beyond its limit 1.1 (IPOPT: Infeasible_Problem_Detected)."""


@pytest.fixture(scope="module")
def arm1024():
    return arm_problem(50, 7, batch=1024, seed=1)


def _quiet(*args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PlanNotConvergedWarning)
        return plan(*args, **kw)


@pytest.mark.parametrize("qp", ["auto", "off"])
def test_via_beyond_the_joint_limit_is_infeasible(arm1024, qp):
    cost, problem, x0, y = arm1024
    idx = torch.tensor(INFEASIBLE)
    assert bool((y[idx, 8] > 1.1).all())  # the via target of joint 1 beyond its limit
    with pytest.warns(PlanNotConvergedWarning, match="infeasible: the constraints"):
        res = plan(cost, problem, x0[idx], y[idx], {"qp": qp})
    assert res.status == ("infeasible", "infeasible") and not res.converged.any()
    assert "infeasible" in STATUSES
    for msg in res.messages:
        assert "via (step 25)" in msg and "limits (step 25)" in msg
    # the old path stalled after ~700 steps; the certificate comes within a few dozen
    assert int(res.iterations.max()) < 60


def test_minimum_violation_matches_the_closed_form(arm1024):
    """Joint 1 at step 25 must equal the via target and stay below 1.1: the least squared
    violation splits the gap, ``(y - 1.1) / 2`` on each."""
    cost, problem, x0, y = arm1024
    idx = torch.tensor(INFEASIBLE)
    opts = PlanOptions(tolerances={"infeasible_radius": 1e12, "infeasible_steps": 10})
    x = x0[idx, None, :].expand(-1, 51, -1).clone()
    model = Model(cost, problem, opts, x, y[idx], Preparation(cost, problem, opts, x[:1], y[:1]))
    found = minimum_violation(
        model, opts, get_backend("auto"), x, torch.arange(2), y[idx], opts.tol_violation
    )
    gap = (y[idx, 8] - 1.1) / 2
    torch.testing.assert_close(found.violation, gap, atol=1e-12, rtol=0)
    torch.testing.assert_close(found.x[:, 25, 1], 1.1 + gap, atol=1e-12, rtol=0)
    assert bool((found.radius > 1e6).all())  # no feasible trajectory within 1e6 of it


def test_conflicting_targets_name_their_terms_and_steps():
    horizon, n = 5, 1
    features = [Acceleration(from_rest=True)]
    equalities = [
        StateTarget("a", target=[0.0], times="final"),
        StateTarget("b", target=[1.0], times=[5]),
    ]
    bad = Problem(horizon, n, features, equalities)
    cost = SquaredFeatureCost(features, horizon)
    res = _quiet(cost, bad, torch.zeros(1, 1, dtype=torch.float64))
    assert res.status == ("infeasible",)
    assert "a (step 5)" in res.messages[0] and "b (step 5)" in res.messages[0]
    assert "0.5" in res.messages[0]  # the least violation: both miss by 1/2
    # without the check the old statuses stay
    off = _quiet(
        cost,
        bad,
        torch.zeros(1, 1, dtype=torch.float64),
        None,
        PlanOptions(tolerances={"infeasible_steps": 0}),
    )
    assert off.status[0] in ("stalled", "max_iterations") and off.messages == ("",)


def test_unreachable_plane_on_the_iiwa_is_infeasible():
    """Nonlinear constraints: the plane 1.5 m up is out of the iiwa7's reach."""
    cost, problem, x0, y = iiwa_task(20, 2)
    y = y.clone()
    y[:, 3] = 1.5
    res = _quiet(cost, problem, x0, y)
    assert res.status == ("infeasible", "infeasible")
    assert all("contact (steps 9-11)" in m for m in res.messages)
    feasible = _quiet(cost, problem, x0, iiwa_task(20, 2)[3])
    assert feasible.status == ("converged", "converged") and feasible.messages == ("", "")


def test_no_false_alarm_on_the_feasible_scenes(arm1024):
    cost, problem, x0, y = arm1024
    keep = torch.arange(800, 872)  # holds 839
    res = _quiet(cost, problem, x0[keep], y[keep], {"qp": "off"})
    infeasible = [int(keep[i]) for i, s in enumerate(res.status) if s == "infeasible"]
    assert infeasible == [839]
    assert all(s == "converged" for i, s in enumerate(res.status) if int(keep[i]) != 839)


@pytest.mark.numerics
def test_finished_and_infeasible_scenes_leave_the_batch(arm1024):
    """A batch gives each scene what it gets alone: the infeasible one stops early and the
    others neither wait for it nor change."""
    cost, problem, x0, y = arm1024
    idx = torch.tensor([0, 839, 5, 967, 9])
    opts = PlanOptions(qp="off", warn=False)
    planner = Planner(cost, problem, opts)
    together = planner.solve(x0[idx], y[idx])
    assert together.status == ("converged", "infeasible", "converged", "infeasible", "converged")
    for i in range(len(idx)):
        alone = planner.solve(x0[idx[i : i + 1]], y[idx[i : i + 1]])
        assert alone.status[0] == together.status[i]
        assert int(alone.iterations[0]) == int(together.iterations[i])
        torch.testing.assert_close(alone.x[0], together.x[i], atol=1e-12, rtol=0)
        assert alone.messages[0] == together.messages[i]
