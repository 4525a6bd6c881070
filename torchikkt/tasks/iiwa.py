"""A task-space reach with a plane contact on the shipped iiwa7 (forward kinematics)."""

from __future__ import annotations

import torch

from ..costs.squared import SquaredFeatureCost
from ..problem.problem import Problem
from ..problem.terms import Acceleration, Term
from ..robot.constraints import JointLimits, PointOnPlane
from ..robot.features import Position
from ..robot.objects import SceneFrame, SceneSlice, Slide, StateLayout
from ..robot.urdf import Robot, shipped_urdf

__all__ = ["iiwa_task"]

_IIWA_START = (0.0, 0.5, 0.0, -1.6, 0.0, 0.9, 0.0)
_TOOL = (0.0, 0.0, 0.1)


def iiwa_task(
    horizon: int = 30, batch: int = 8, *, seed: int = 0
) -> tuple[SquaredFeatureCost, Problem, torch.Tensor, torch.Tensor]:
    """A task-space reach with a plane contact on the shipped iiwa7 (forward kinematics).

    Cost: squared joint accelerations (weight 1) and the tool point (0.1 m along the flange
    z axis) relative to a target ``y[:3]`` on the last 5 steps (weight 100). Equality: the
    tool point lies on the horizontal plane ``z = y[3]`` on 3 middle steps. Inequalities: the
    URDF joint limits at every step.

    Args:
        horizon: ``T`` (≥ 10).
        batch: number of scenes (targets and plane heights drawn around nominal ones).
        seed: seed of the scene draws.

    Returns:
        ``cost, problem, x0 (B, 7), y (B, 4)``.
    """
    robot = Robot(shipped_urdf("iiwa7"))
    layout = StateLayout(robot)
    ee = layout.frame("ee")
    plane = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    mid = horizon // 2
    features: list[Term] = [
        Acceleration("acc", from_rest=True),
        Position(
            "reach",
            ee,
            point=_TOOL,
            target=SceneSlice(0, 3),
            times=range(horizon - 4, horizon + 1),
        ),
    ]
    equalities: list[Term] = [
        PointOnPlane("contact", ee, plane, point=_TOOL, times=[mid - 1, mid, mid + 1])
    ]
    inequalities: list[Term] = [JointLimits("limits", robot)]
    problem = Problem(horizon, layout.dim, features, equalities, inequalities, scene_dim=4)
    cost = SquaredFeatureCost(features, horizon, weights={"reach": {"type": "shared", "init": 1e2}})
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(batch, 4, generator=gen, dtype=torch.float64)
    y = torch.stack(
        (0.45 + 0.15 * u[:, 0], -0.35 + 0.7 * u[:, 1], 0.3 + 0.15 * u[:, 2], 0.15 + 0.1 * u[:, 3]),
        dim=1,
    )
    x0 = torch.tensor(_IIWA_START, dtype=torch.float64).repeat(batch, 1)
    x0 = x0 + 0.1 * torch.randn(batch, 7, generator=gen, dtype=torch.float64)
    return cost, problem, x0, y
