"""The tasks of ``torchikkt reproduce transfer``: scenes, constraints, teachers, features.

The plane task: the tool of an arm (iiwa7, Panda) reaches a target ``y[0:3]`` on the last 5
steps and touches a table at height ``y[3]`` on 3 middle steps (a plane-contact equality);
it stays above the table on all other steps (an inequality); URDF joint limits. Its teachers
(``"span"``, ``"outside"``), training range and splits are described in
:mod:`torchikkt.experiments.transfer`. A task is a :class:`Setup` (:func:`make_setup`), its
seeded scenes (:func:`draw_scenes`) and its measures (:func:`violation`,
:func:`tool_points`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..costs import SquaredFeatureCost
from ..errors import ConfigError
from ..problem import Acceleration, Problem, Term, Velocity
from ..robot import (
    AxisAlignment,
    JointLimits,
    PointOnPlane,
    Position,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    feature_library,
    shipped_urdf,
)
from ..robot.library import jerk
from ..tasks.scenes import ARMS, ArmSpec

DT = torch.float64

ELBOW = {"iiwa7": "link_4", "panda": "link_4", "ur5e": "link_3"}
"""The link whose height the ``"outside"`` teacher keeps (one the library has no feature of)."""
SPREAD = 0.5
"""Half-width (rad) of the target configurations around the arm's bent pose."""

TRAIN_TABLE = (0.10, 0.20)
"""How far the table lies below the lower of the start's and the target's tool heights in
the training scenes (m)."""
SPLITS: dict[str, tuple[tuple[float, float], ...]] = {
    "interpolation": ((0.10, 0.20),),
    "extrapolation": ((0.02, 0.06), (0.26, 0.32)),
}
"""The table's drop below the tool per split (m): inside and outside the training range."""
TEACHER_WEIGHTS = {"acceleration": 1.0, "jerk": 3.0, "down": 0.5, "hover": 20.0, "reach": 100.0}
"""The teacher's weights (shared over each term's steps); ``elbow`` adds 5.0."""


@dataclass
class Setup:
    """One arm's problem: frames, the constraints, the teacher and the learners' features."""

    arm: str
    horizon: int
    layout: StateLayout
    constraints: Problem
    teacher: SquaredFeatureCost
    teacher_problem: Problem
    fixed: list[Term]
    library: list
    links: list
    spec: ArmSpec
    robot: Robot


def make_setup(arm: str, horizon: int, teacher: str) -> Setup:
    """The task of the module docstring on ``arm``, with the teacher ``"span"``/``"outside"``."""
    if arm not in ARMS or arm not in ELBOW:
        raise ConfigError(f"unknown arm {arm!r}; known: {', '.join(ELBOW)}")
    spec = ARMS[arm]
    robot = Robot(shipped_urdf(spec.urdf))
    layout = StateLayout(robot)
    n, T = layout.dim, horizon
    tool, elbow = layout.frame("ee"), layout.frame(ELBOW[arm])
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    mid = T // 2
    contact = [mid - 1, mid, mid + 1]
    free = [t for t in range(1, T + 1) if t not in contact]
    hover = [t for t in range(mid - 5, mid + 6) if t not in contact and 1 <= t <= T]
    reach_steps = range(T - 4, T + 1)
    eqs: list[Term] = [PointOnPlane("contact", tool, table, point=spec.tool, times=contact)]
    ineqs: list[Term] = [
        PointOnPlane("above", tool, table, point=spec.tool, sign=-1.0, times=free),
        JointLimits("limits", robot),
    ]

    def reach() -> Position:
        return Position("reach", tool, point=spec.tool, target=SceneSlice(0, 3), times=reach_steps)

    terms: list[Term] = [
        Acceleration("acceleration", from_rest=True),
        jerk(n),
        AxisAlignment("down", tool, axis=(0.0, 0.0, 1.0), direction=(0.0, 0.0, -1.0)),
        PointOnPlane("hover", tool, table, point=spec.tool, plane_point=(0, 0, 0.08), times=hover),
        reach(),
    ]
    weights = dict(TEACHER_WEIGHTS)
    if teacher == "outside":
        terms.append(PointOnPlane("elbow", elbow, table, plane_point=(0.0, 0.0, 0.3)))
        weights["elbow"] = 5.0
    cost = SquaredFeatureCost(
        terms, T, weights={t.name: {"type": "shared", "init": weights[t.name]} for t in terms}
    )
    constraints = Problem(T, n, [], eqs, ineqs, scene_dim=4)
    fixed = [Acceleration("acceleration", from_rest=True), Velocity("velocity"), reach()]
    library = feature_library(
        n,
        tool,
        point=spec.tool,
        target=SceneSlice(0, 3),
        target_times=reach_steps,
        planes={"table": table},
    )
    # the library with the clearances of every moving link's origin as well (not the base,
    # not the tool, which the library has): the generic family a part-of-the-arm term needs
    moving = [k for k in robot.link_names if k not in (robot.link_names[0], "ee")]
    links = feature_library(
        n,
        tool,
        point=spec.tool,
        target=SceneSlice(0, 3),
        target_times=reach_steps,
        planes={"table": table},
        links={k: layout.frame(k) for k in moving},
    )
    teacher_problem = Problem(T, n, terms, eqs, ineqs, scene_dim=4)
    return Setup(
        arm, T, layout, constraints, cost, teacher_problem, fixed, library, links, spec, robot
    )


def tool_points(setup: Setup, x: torch.Tensor) -> torch.Tensor:
    """The tool point in the world along motions ``x (B, T+1, n)``: ``(B, T+1, 3)``."""
    point = torch.tensor(setup.spec.tool, dtype=DT)
    with torch.no_grad():
        pose = setup.robot.fk(x.reshape(-1, x.shape[-1]), ["ee"])["ee"]
    return (pose[:, :3, :3] @ point + pose[:, :3, 3]).reshape(*x.shape[:2], 3)


def draw_scenes(
    setup: Setup, count: int, drops: Sequence[tuple[float, float]], seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` scenes, seeded: starts within ±0.1 rad of the arm's bent pose, targets the
    tool points of configurations within ±:data:`SPREAD` rad of it (inside the joint
    limits), and the table a drop drawn from the union of ``drops`` below the lower of the
    start's and the target's tool heights."""
    gen = torch.Generator().manual_seed(seed)
    lower, upper = setup.robot.joint_limits()
    lo, hi = lower + 0.05, upper - 0.05
    bent = torch.tensor(setup.spec.bent, dtype=DT)
    n = bent.numel()
    q_goal = bent + SPREAD * (2 * torch.rand(count, n, generator=gen, dtype=DT) - 1)
    x0 = bent + 0.1 * (2 * torch.rand(count, n, generator=gen, dtype=DT) - 1)
    q_goal = torch.minimum(torch.maximum(q_goal, lo), hi)
    x0 = torch.minimum(torch.maximum(x0, lo), hi)
    which = torch.randint(len(drops), (count,), generator=gen)
    u = torch.rand(count, generator=gen, dtype=DT)
    ranges = torch.tensor(drops, dtype=DT)[which]
    drop = ranges[:, 0] + (ranges[:, 1] - ranges[:, 0]) * u
    target = tool_points(setup, q_goal[:, None])[:, 0]
    start = tool_points(setup, x0[:, None])[:, 0]
    low = torch.minimum(target[:, 2], start[:, 2])
    return x0, torch.cat([target, (low - drop)[:, None]], dim=1)


def violation(setup: Setup, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Largest constraint violation per motion, ``(B,)``: ``|h|`` and ``max(g, 0)``."""
    with torch.no_grad():
        cons = setup.constraints.evaluate_constraints(x, y, jacobian=False)
    parts = [v.values.abs().flatten(1) for v in cons.equalities]
    parts += [v.values.clamp(min=0).flatten(1) for v in cons.inequalities]
    return torch.cat(parts, dim=1).amax(dim=1)


__all__ = [
    "ELBOW",
    "SPLITS",
    "SPREAD",
    "TEACHER_WEIGHTS",
    "TRAIN_TABLE",
    "Setup",
    "draw_scenes",
    "make_setup",
    "tool_points",
    "violation",
]
