"""Task-space reaches with a plane contact on several arms, scenes drawn from wide or
narrow seeded distributions.

:func:`reach_touch_task` builds, for a shipped arm (``"iiwa7"``, ``"panda"``, ``"ur5e"``),
the problem a robot user writes first: squared joint accelerations (from rest) and the
tool point relative to a target on the last 5 steps (weight 100), the tool point on a
horizontal plane on 3 middle steps (equality), and the URDF joint limits at every step.

Scenes (``y = (target (3), plane height)``) are drawn, not chosen: the target is the tool
position of a configuration drawn uniformly within ``±spread`` rad of the arm's bent
pose (clipped 0.05 rad inside the limits; ``"wide"`` is ±1 rad, ``"narrow"`` ±0.3 rad),
the start is the bent pose moved by up to ±0.1 rad, and the plane lies 5–20 cm below the
lower of the start's and the target's tool heights. Every draw comes from one seeded
generator, so a seed names the same scenes on every machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import Acceleration, Term
from ..robot.constraints import JointLimits, PointOnPlane
from ..robot.features import Position
from ..robot.objects import SceneFrame, SceneSlice, Slide, StateLayout
from ..robot.urdf import Robot, shipped_urdf

__all__ = ["ARMS", "SPREADS", "ArmSpec", "reach_touch_task"]


@dataclass(frozen=True)
class ArmSpec:
    """A shipped arm for :func:`reach_touch_task`: its model, bent pose and tool point."""

    urdf: str
    bent: tuple[float, ...]
    tool: tuple[float, float, float] = (0.0, 0.0, 0.1)


ARMS: dict[str, ArmSpec] = {
    "iiwa7": ArmSpec("iiwa7", (0.0, 0.5, 0.0, -1.6, 0.0, 0.9, 0.0)),
    "panda": ArmSpec("panda", (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)),
    "ur5e": ArmSpec("ur5e", (0.0, -1.571, 1.571, -1.571, -1.571, 0.0)),
}
"""The arms :func:`reach_touch_task` knows (bent poses: elbow bent, tool in front)."""

SPREADS: dict[str, float] = {"wide": 1.0, "narrow": 0.3}
"""Half-widths (rad) of the target configurations' distribution around the bent pose."""


def reach_touch_task(
    arm: str = "iiwa7",
    horizon: int = 30,
    batch: int = 8,
    *,
    spread: str | float = "wide",
    seed: int = 0,
) -> tuple[SquaredFeatureCost, Problem, torch.Tensor, torch.Tensor]:
    """A reach with a plane contact on a shipped arm, ``batch`` scenes drawn at ``seed``.

    Args:
        arm: a name of :data:`ARMS`.
        horizon: ``T`` (≥ 10).
        batch: number of scenes.
        spread: ``"wide"``, ``"narrow"`` (:data:`SPREADS`) or a half-width in rad.
        seed: seed of the draws.

    Returns:
        ``cost, problem, x0 (B, n), y (B, 4)``.

    Raises:
        ConfigError: an unknown arm or spread, a horizon below 10 or a batch below 1.
    """
    if arm not in ARMS:
        raise ConfigError(f"unknown arm {arm!r}; known: {', '.join(ARMS)}")
    if isinstance(spread, str):
        if spread not in SPREADS:
            raise ConfigError(f"unknown spread {spread!r}; known: {', '.join(SPREADS)}")
        half = SPREADS[spread]
    else:
        half = float(spread)
        if not half > 0:
            raise ConfigError(f"spread must be positive, got {spread}")
    if horizon < 10 or batch < 1:
        raise ConfigError(f"reach_touch_task needs T ≥ 10 and B ≥ 1, got T={horizon}, B={batch}")
    spec = ARMS[arm]
    robot = Robot(shipped_urdf(spec.urdf))
    layout = StateLayout(robot)
    ee = layout.frame("ee")
    plane = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    mid = horizon // 2
    features: list[Term] = [
        Acceleration("acc", from_rest=True),
        Position(
            "reach", ee, point=spec.tool, target=SceneSlice(0, 3),
            times=range(horizon - 4, horizon + 1),
        ),
    ]  # fmt: skip
    equalities: list[Term] = [
        PointOnPlane("contact", ee, plane, point=spec.tool, times=[mid - 1, mid, mid + 1])
    ]
    inequalities: list[Term] = [JointLimits("limits", robot)]
    problem = Problem(horizon, layout.dim, features, equalities, inequalities, scene_dim=4)
    cost = SquaredFeatureCost(features, horizon, weights={"reach": {"type": "shared", "init": 1e2}})

    lower, upper = robot.joint_limits()
    lo, hi = lower + 0.05, upper - 0.05
    bent = torch.tensor(spec.bent, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    n = bent.numel()
    u_goal = torch.rand(batch, n, generator=gen, dtype=torch.float64)
    u_start = torch.rand(batch, n, generator=gen, dtype=torch.float64)
    u_plane = torch.rand(batch, generator=gen, dtype=torch.float64)
    q_goal = torch.minimum(torch.maximum(bent + half * (2 * u_goal - 1), lo), hi)
    x0 = torch.minimum(torch.maximum(bent + 0.1 * (2 * u_start - 1), lo), hi)
    tool = torch.tensor(spec.tool, dtype=torch.float64)

    def tool_point(q: torch.Tensor) -> torch.Tensor:
        pose = robot.fk(q, ["ee"])["ee"]
        return pose[:, :3, :3] @ tool + pose[:, :3, 3]

    with torch.no_grad():
        target = tool_point(q_goal)
        z_low = torch.minimum(target[:, 2], tool_point(x0)[:, 2])
    y = torch.cat([target, (z_low - 0.05 - 0.15 * u_plane)[:, None]], dim=1)
    return cost, problem, x0, y
