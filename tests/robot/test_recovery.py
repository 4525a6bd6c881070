"""Issue 4: a 7-DoF reach with contact, planned with hidden weights, is recovered exactly.

The iiwa7 arm reaches a target given in ``y`` while its tool touches a table (a plane at a
height given in ``y``) on two steps of the motion, and keeps its tool pointing down. Demos are
planned with hidden weights; the exact inverse KKT fit must give those weights back (up to the
``Σ w = 1`` scale), and feature design on the demos must propose the contact as an equality.
"""

from __future__ import annotations

import pytest
import torch

from torchikkt.costs import SquaredFeatureCost
from torchikkt.kkt import fit_linear
from torchikkt.plan import PlanOptions, make_demos
from torchikkt.problem import Acceleration, Problem
from torchikkt.robot import (
    AxisAlignment,
    PointOnPlane,
    Position,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    design_table,
    shipped_urdf,
)

DT = torch.float64
T = 10
CONTACT = [5, 6]
TOOL = (0.0, 0.0, 0.1)
START = (0.0, 0.5, 0.0, -1.6, 0.0, 0.9, 0.0)
HIDDEN = {"acc": 1.0, "goal": 40.0, "down": 0.5, "posture": 0.01}


@pytest.fixture(scope="module")
def reach():
    """Problem, hidden cost and 3 demos of the reach-with-contact task."""
    arm = Robot(shipped_urdf("iiwa7"))
    layout = StateLayout(arm)
    ee = layout.frame("ee")
    # the table top is the plane z = y[3]: a frame lifted by y[3] along z
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    features = [
        Acceleration("acc", from_rest=True),
        Position("goal", ee, point=TOOL, target=SceneSlice(0, 3), times="final"),
        AxisAlignment("down", ee, (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),
        Position("posture", layout.frame("link_4"), target=(0.0, 0.0, 0.75)),
    ]
    contact = PointOnPlane("contact", ee, table, point=TOOL, normal=(0.0, 0.0, 1.0), times=CONTACT)
    problem = Problem(T, layout.dim, features, [contact], scene_dim=4)
    hidden = SquaredFeatureCost(features, T, "shared")
    for f in features:
        hidden.maps[f.name].set_params(torch.tensor([HIDDEN[f.name]], dtype=DT))
    y = torch.tensor(
        [[0.55, 0.25, 0.35, 0.20], [0.50, -0.25, 0.45, 0.25], [0.60, 0.05, 0.30, 0.15]],
        dtype=DT,
    )
    x0 = torch.tensor(START, dtype=DT).expand(3, -1).clone()
    x0[1, 0] = 0.3
    x0[2, 0] = -0.3
    # a small initial penalty: the default (1e3) needs 5x more Gauss-Newton steps here
    options = PlanOptions(mu_init=1.0)
    demos, result = make_demos(hidden, problem, x0, y, options=options, return_result=True)
    assert result.all_converged
    return layout, features, problem, hidden, demos


def test_hidden_weights_are_recovered(reach):
    layout, features, problem, hidden, demos = reach
    cost = SquaredFeatureCost(features, T, "shared")
    result = fit_linear(cost, problem, demos.x, demos.y)
    with torch.no_grad():
        truth = hidden.slot_weights() / hidden.slot_weights().sum()  # Σ w = 1 over all slots
    got = result.weights
    assert float(got.sum()) == pytest.approx(1.0, abs=1e-12)
    rel = float((got - truth).norm() / truth.norm())
    assert rel <= 1e-6, f"relative weight error {rel:.3g}: {got.tolist()} vs {truth.tolist()}"
    assert set(result.relevant_features) == set(HIDDEN)
    # the contact is really used: its multipliers are non-zero on the demos
    assert all(float(lam.abs().max()) > 0 for lam in result.active_multipliers)


def test_design_flags_the_contact_as_equality(reach):
    layout, features, problem, hidden, demos = reach
    ee = layout.frame("ee")
    contact = problem.equalities[0]
    candidates = [
        *features,
        contact,
        # where the tool is on the contact steps differs between demos: a cost candidate
        Position("tool_xy", ee, point=TOOL, coords=(0, 1), times=CONTACT),
    ]
    table = design_table(candidates, demos.x, demos.y, tol=1e-8)
    assert table.equalities == ["contact"]
    assert set(table.features) == {"acc", "goal", "down", "posture", "tool_xy"}
    row = next(r for r in table.rows if r.name == "contact")
    assert row.equal_steps == tuple(CONTACT) and row.spread <= 1e-8
