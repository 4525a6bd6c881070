"""The tasks of ``torchikkt reproduce transfer``: scenes, constraints, teachers, features.

The plane task: the tool of an arm (iiwa7, Panda) reaches a target ``y[0:3]`` on the last 5
steps and touches a table at height ``y[3]`` on 3 middle steps (a plane-contact equality);
it stays above the table on all other steps (an inequality); URDF joint limits. Its teachers
(``"span"``, ``"outside"``), training range and splits are described in
:mod:`torchikkt.experiments.transfer`. The via task: the same reach, the tool inside a box
around a scene point on 3 middle steps (:func:`via_box`). The hinge task: the tool holds a
door's handle from a third of the way on while the door, its angle a state entry, opens
about a hinge the scene places (see ``_hinge``). A task is a :class:`Setup`
(:func:`make_setup`, :data:`TASKS`, :data:`TEACHERS`), its seeded scenes
(:func:`draw_scenes`), its measures (:func:`violation`, :func:`tool_points`, :func:`trace`)
and the goal the copying baselines get from a scene (:func:`goal_target`,
:func:`task_goal`). Every constraint and teacher term is a public library term, so the
CasADi reference (:mod:`torchikkt.bench.casadi_terms`) translates them all.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..baselines import TaskGoal
from ..costs import SquaredFeatureCost
from ..errors import ConfigError
from ..problem import Acceleration, Problem, StateTarget, Term, Velocity
from ..robot import (
    AxisAlignment,
    FixedDoF,
    FixedFrame,
    Hinge,
    JointLimits,
    PointContact,
    PointOnPlane,
    Position,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    Translation,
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
PLANE_LINK_FAMILIES = ("smoothness", "orientation", "clearance", "link_clearance", "reach")
"""The families of the plane task's ``ikkt-links`` library (its rows were made before the
``"link_height"`` and ``"object_orientation"`` families; the via and hinge tasks' libraries
take every family of :func:`~torchikkt.robot.feature_library`)."""


@dataclass
class Setup:
    """One arm's problem: frames, the constraints, the teacher and the learners' features.

    Attributes:
        task: ``"plane"``, ``"via"`` or ``"hinge"`` (:data:`TASKS`).
        base: the features every selection starts from (:func:`~torchikkt.kkt.select_features`).
        train: the training range(s) of the moved quantity (see :func:`draw_scenes`).
        splits: split name -> the ranges of its test scenes.
        objects: object DoFs after the arm's joints in the state (the hinge task's door).
        steps: the steps of the moved constraint (the contact, the via box, the grasp), for
            the figures.
        normalize: the ``ikkt-links`` selection's fits normalize the weights of these
            features to one (:attr:`~torchikkt.kkt.FitOptions.normalize`; None: ``Σ w = 1``
            as everywhere else): the via and hinge tasks' base, since the
            ``"object_orientation"`` family holds flat combinations.
    """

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
    task: str = "plane"
    base: tuple[str, ...] = ("acceleration", "reach")
    train: tuple[tuple[float, float], ...] = (TRAIN_TABLE,)
    splits: dict[str, tuple[tuple[float, float], ...]] = field(default_factory=lambda: SPLITS)
    objects: int = 0
    steps: tuple[int, ...] = ()
    normalize: tuple[str, ...] | None = None


def make_setup(arm: str, horizon: int, teacher: str, task: str = "plane") -> Setup:
    """The ``task`` (:data:`TASKS`) on ``arm`` with one of its teachers (:data:`TEACHERS`).

    Raises:
        ConfigError: an unknown arm, task or teacher (the message lists the known ones).
    """
    if arm not in ARMS or arm not in ELBOW:
        raise ConfigError(f"unknown arm {arm!r}; known: {', '.join(ELBOW)}")
    if task not in TASKS:
        raise ConfigError(f"unknown transfer task {task!r}; known: {', '.join(TASKS)}")
    if teacher not in TEACHERS[task]:
        raise ConfigError(
            f"unknown teacher {teacher!r} of the {task} task; known: {', '.join(TEACHERS[task])}"
        )
    spec = ARMS[arm]
    return TASKS[task](arm, spec, Robot(shipped_urdf(spec.urdf)), horizon, teacher)


def _reach(tool, spec: ArmSpec, steps) -> Position:
    """The reach term: the tool point at the scene's target ``y[0:3]`` on ``steps``."""
    return Position("reach", tool, point=spec.tool, target=SceneSlice(0, 3), times=steps)


def _moving_links(robot: Robot, layout: StateLayout) -> dict:
    """The frames of every moving link but the tool (the base and ``ee`` excluded): the
    links of the library's link families."""
    names = [k for k in robot.link_names if k not in (robot.link_names[0], "ee")]
    return {k: layout.frame(k) for k in names}


def _tool_library(layout: StateLayout, spec: ArmSpec, horizon: int, **extra: Any) -> list:
    """The generic feature library of the arm's tool point with the reach on the last 5
    steps (:func:`~torchikkt.robot.feature_library`; ``extra``: its other keywords)."""
    T = horizon
    return feature_library(
        layout.dim, layout.frame("ee"), point=spec.tool, target=SceneSlice(0, 3),
        target_times=range(T - 4, T + 1), **extra,
    )  # fmt: skip


def _reach_teacher(
    layout: StateLayout,
    spec: ArmSpec,
    horizon: int,
    weights: dict[str, float],
    middle: Sequence[Term] = (),
    outside: Term | None = None,
) -> tuple[list[Term], SquaredFeatureCost, list[Term]]:
    """The plane and via tasks' teacher terms (joint acceleration and jerk, the tool
    pointing down, the task's ``middle`` terms, the reach on the last 5 steps, then the
    ``"outside"`` teacher's own term), its cost (``weights``, shared over each term's steps)
    and the hand-picked features (acceleration, velocity, the reach)."""
    T, tool = horizon, layout.frame("ee")
    reach_steps = range(T - 4, T + 1)
    terms: list[Term] = [
        Acceleration("acceleration", from_rest=True),
        jerk(layout.dim),
        AxisAlignment("down", tool, axis=(0.0, 0.0, 1.0), direction=(0.0, 0.0, -1.0)),
        *middle,
        _reach(tool, spec, reach_steps),
    ]
    if outside is not None:
        terms.append(outside)
    cost = SquaredFeatureCost(
        terms, T, weights={t.name: {"type": "shared", "init": weights[t.name]} for t in terms}
    )
    fixed = [
        Acceleration("acceleration", from_rest=True),
        Velocity("velocity"),
        _reach(tool, spec, reach_steps),
    ]
    return terms, cost, fixed


def _plane(arm: str, spec: ArmSpec, robot: Robot, horizon: int, teacher: str) -> Setup:
    """The plane task (module docstring)."""
    layout = StateLayout(robot)
    n, T = layout.dim, horizon
    tool, elbow = layout.frame("ee"), layout.frame(ELBOW[arm])
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    mid = T // 2
    contact = [mid - 1, mid, mid + 1]
    free = [t for t in range(1, T + 1) if t not in contact]
    hover = [t for t in range(mid - 5, mid + 6) if t not in contact and 1 <= t <= T]
    eqs: list[Term] = [PointOnPlane("contact", tool, table, point=spec.tool, times=contact)]
    ineqs: list[Term] = [
        PointOnPlane("above", tool, table, point=spec.tool, sign=-1.0, times=free),
        JointLimits("limits", robot),
    ]
    hovering = PointOnPlane(
        "hover", tool, table, point=spec.tool, plane_point=(0, 0, 0.08), times=hover
    )
    weights = {**TEACHER_WEIGHTS, "elbow": 5.0}
    elbow_term = PointOnPlane("elbow", elbow, table, plane_point=(0.0, 0.0, 0.3))
    terms, cost, fixed = _reach_teacher(
        layout, spec, T, weights, [hovering], elbow_term if teacher == "outside" else None
    )
    constraints = Problem(T, n, [], eqs, ineqs, scene_dim=4)
    library = _tool_library(layout, spec, T, planes={"table": table})
    # the library with the clearances of every moving link's origin as well (not the base,
    # not the tool, which the library has): the generic family a part-of-the-arm term needs;
    # the plane's published rows predate the link height and object orientation families
    links = _tool_library(
        layout, spec, T, planes={"table": table}, links=_moving_links(robot, layout),
        families=PLANE_LINK_FAMILIES,
    )  # fmt: skip
    teacher_problem = Problem(T, n, terms, eqs, ineqs, scene_dim=4)
    return Setup(
        arm,
        T,
        layout,
        constraints,
        cost,
        teacher_problem,
        fixed,
        library,
        links,
        spec,
        robot,
        steps=tuple(contact),
    )


def tool_points(setup: Setup, x: torch.Tensor) -> torch.Tensor:
    """The tool point in the world along motions ``x (B, T+1, n)``: ``(B, T+1, 3)``."""
    point = torch.tensor(setup.spec.tool, dtype=DT)
    with torch.no_grad():
        q = x[..., : setup.robot.n_joints]
        pose = setup.robot.fk(q.reshape(-1, q.shape[-1]), ["ee"])["ee"]
    return (pose[:, :3, :3] @ point + pose[:, :3, 3]).reshape(*x.shape[:2], 3)


def starts_and_targets(setup: Setup, count: int, gen: torch.Generator):
    """Starts ``(count, n)`` within ±0.1 rad of the bent pose, and the tool points of the
    start and of a target configuration within ±:data:`SPREAD` rad of it (in the limits)."""
    lower, upper = setup.robot.joint_limits()
    lo, hi = lower + 0.05, upper - 0.05
    bent = torch.tensor(setup.spec.bent, dtype=DT)
    n = bent.numel()
    q_goal = bent + SPREAD * (2 * torch.rand(count, n, generator=gen, dtype=DT) - 1)
    x0 = bent + 0.1 * (2 * torch.rand(count, n, generator=gen, dtype=DT) - 1)
    q_goal = torch.minimum(torch.maximum(q_goal, lo), hi)
    x0 = torch.minimum(torch.maximum(x0, lo), hi)
    target = tool_points(setup, q_goal[:, None])[:, 0]
    start = tool_points(setup, x0[:, None])[:, 0]
    return x0, start, target


def draw_from(
    ranges: Sequence[tuple[float, float]], count: int, gen: torch.Generator
) -> torch.Tensor:
    """``count`` values, seeded, uniform on the union of ``ranges`` (one range drawn first,
    uniformly), ``(count,)``."""
    which = torch.randint(len(ranges), (count,), generator=gen)
    u = torch.rand(count, generator=gen, dtype=DT)
    r = torch.tensor(ranges, dtype=DT)[which]
    return r[:, 0] + (r[:, 1] - r[:, 0]) * u


def _plane_scenes(setup: Setup, count: int, drops, gen: torch.Generator):
    x0, start, target = starts_and_targets(setup, count, gen)
    drop = draw_from(drops, count, gen)
    low = torch.minimum(target[:, 2], start[:, 2])
    return x0, torch.cat([target, (low - drop)[:, None]], dim=1)


def draw_scenes(
    setup: Setup, count: int, drops: Sequence[tuple[float, float]], seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` scenes of ``setup``'s task, seeded: starts ``(count, n)`` and scenes
    ``(count, p)``, the moved quantity drawn from the union of the ranges ``drops``.

    Plane task: starts within ±0.1 rad of the arm's bent pose, targets the tool points of
    configurations within ±:data:`SPREAD` rad of it (inside the joint limits), and the table
    a drop drawn from ``drops`` below the lower of the start's and the target's tool heights.
    Via task: the same starts and targets, the via region's centre ``drops`` above the
    midpoint of the start's and the target's tool points. Hinge task: the handle (closed)
    ``drops`` from the bent pose's tool point in a random horizontal direction, the door's
    opening angle uniform in :data:`OPENING`.
    """
    gen = torch.Generator().manual_seed(seed)
    return SCENES[setup.task](setup, count, drops, gen)


def violation(setup: Setup, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Largest constraint violation per motion, ``(B,)``: ``|h|`` and ``max(g, 0)``."""
    with torch.no_grad():
        cons = setup.constraints.evaluate_constraints(x, y, jacobian=False)
    parts = [v.values.abs().flatten(1) for v in cons.equalities]
    parts += [v.values.clamp(min=0).flatten(1) for v in cons.inequalities]
    return torch.cat(parts, dim=1).amax(dim=1)


# ------------------------------------------------------------------------------------------
# the via task: the tool passes through a box around a scene point on the way to the target
# ------------------------------------------------------------------------------------------

VIA_HALF = 0.03
"""Half-width of the via box (m) around the scene's centre ``y[3:6]``."""
VIA_TRAIN = ((0.06, 0.12),)
"""How far the via centre lies above the midpoint of the start's and the target's tool
points in the training scenes (m)."""
VIA_SPLITS: dict[str, tuple[tuple[float, float], ...]] = {
    "interpolation": VIA_TRAIN,
    "extrapolation": ((0.0, 0.02), (0.18, 0.22)),
}
"""The via centre's lift per split (m): inside and outside the training range."""
VIA_WEIGHTS = {k: v for k, v in TEACHER_WEIGHTS.items() if k != "hover"} | {"elbow": 5.0}
"""The via teachers' weights: the plane's without the hover (shared over each term's steps;
``elbow``: ``"outside"`` only)."""
ELBOW_LIFT = 0.1
"""How far above its height in the bent pose the via task's ``"outside"`` teacher keeps the
elbow (m)."""


def via_box(tool, point, times) -> list[Term]:
    """The tool point inside the axis-aligned box of half-width :data:`VIA_HALF` around
    ``y[3:6]`` on ``times``: six one-row inequalities ``±(p - c)_i - h ≤ 0``, the faces of
    the box as :class:`~torchikkt.robot.PointOnPlane` terms of a scene-placed frame."""
    centre = SceneFrame(Translation("via"), SceneSlice(3, 6))
    out: list[Term] = []
    for i, axis in enumerate("xyz"):
        for sign, side in ((1.0, "+"), (-1.0, "-")):
            normal = [0.0, 0.0, 0.0]
            normal[i] = sign
            face = [VIA_HALF * v for v in normal]
            out.append(
                PointOnPlane(f"via{side}{axis}", tool, centre, point, normal, face, times=times)
            )
    return out


def _via(arm: str, spec: ArmSpec, robot: Robot, horizon: int, teacher: str) -> Setup:
    """The via task: reach ``y[0:3]`` on the last 5 steps, inside the via box around
    ``y[3:6]`` on the 3 middle steps, within the joint limits. Teacher ``"span"``: joint
    acceleration and jerk, the tool pointing down, the reach (all in the library);
    ``"outside"`` adds the elbow kept :data:`ELBOW_LIFT` above its height in the bent pose,
    a term that only the ``"link_height"`` family of the ``ikkt-links`` library has."""
    layout = StateLayout(robot)
    n, T = layout.dim, horizon
    tool = layout.frame("ee")
    mid = T // 2
    ineqs = via_box(tool, spec.tool, [mid - 1, mid, mid + 1]) + [JointLimits("limits", robot)]
    elbow = None
    if teacher == "outside":
        bent = torch.tensor(spec.bent, dtype=DT)
        height = float(robot.fk(bent[None], [ELBOW[arm]])[ELBOW[arm]][0, 2, 3]) + ELBOW_LIFT
        frame = layout.frame(ELBOW[arm])
        elbow = PointOnPlane("elbow", frame, FixedFrame(), plane_point=(0, 0, height))
    terms, cost, fixed = _reach_teacher(layout, spec, T, VIA_WEIGHTS, outside=elbow)
    library = _tool_library(layout, spec, T)
    links = _tool_library(layout, spec, T, links=_moving_links(robot, layout))
    return Setup(
        arm,
        T,
        layout,
        Problem(T, n, [], [], ineqs, scene_dim=6),
        cost,
        Problem(T, n, terms, [], ineqs, scene_dim=6),
        fixed,
        library,
        links,
        spec,
        robot,
        task="via",
        train=VIA_TRAIN,
        splits=VIA_SPLITS,
        steps=(mid - 1, mid, mid + 1),
        normalize=("acceleration", "reach"),
    )


def _via_scenes(setup: Setup, count: int, lifts, gen: torch.Generator):
    x0, start, target = starts_and_targets(setup, count, gen)
    centre = 0.5 * (start + target)
    centre[:, 2] += draw_from(lifts, count, gen)
    return x0, torch.cat([target, centre], dim=1)


# ------------------------------------------------------------------------------------------
# the hinge task: the tool holds a door's handle and opens the door about its hinge
# ------------------------------------------------------------------------------------------

RADIUS = 0.2
"""Distance of the handle from the door's hinge axis (m)."""
OPENING = (0.3, 0.7)
"""The door's opening angle ``y[3]`` (rad), drawn uniformly in every split."""
HINGE_TRAIN = ((0.0, 0.04),)
"""How far the closed handle lies from the bent pose's tool point in the training scenes (m,
in a random horizontal direction)."""
HINGE_SPLITS: dict[str, tuple[tuple[float, float], ...]] = {
    "interpolation": HINGE_TRAIN,
    "extrapolation": ((0.08, 0.12),),
}
"""The handle's shift per split (m): inside and outside the training range."""
HINGE_WEIGHTS = {"acceleration": 1.0, "jerk": 3.0, "down": 0.5, "turn": 2.0}
"""The hinge teachers' weights (shared over each term's steps; ``turn``: ``"outside"``
only)."""


def _hinge(arm: str, spec: ArmSpec, robot: Robot, horizon: int, teacher: str) -> Setup:
    """The hinge task: the door's angle is the last state entry; its vertical hinge axis
    stands at ``y[0:3]``, the handle :data:`RADIUS` along the door's x axis. The door stays
    closed until the grasp (step ``T // 3``, a :class:`~torchikkt.robot.FixedDoF`); from the
    grasp on the tool point is on the handle (a :class:`~torchikkt.robot.PointContact`, which
    keeps it on the arc about the hinge); the door ends at the angle ``y[3]``. Teacher
    ``"span"``: acceleration and jerk of every state entry, the tool pointing down;
    ``"outside"`` adds orientation keeping relative to the door: the tool's x axis along the
    door-fixed direction it has in the bent pose (so the tool turns with the door), which
    the library's world-fixed directions cannot express."""
    door = Hinge("door", axis=(0.0, 0.0, 1.0), base_offset=SceneSlice(0, 3))
    layout = StateLayout(robot, [door])
    n, T = layout.dim, horizon
    tool, doorf, d = layout.frame("ee"), layout.frame("door"), layout.slice("door").start
    grasp = T // 3
    eqs: list[Term] = [
        FixedDoF("closed", [d], times=range(1, grasp + 1)),
        PointContact("grasp", tool, doorf, spec.tool, (RADIUS, 0, 0), times=range(grasp, T + 1)),
        StateTarget("open", indices=[d], target=(3, 4), times="final"),
    ]
    ineqs: list[Term] = [JointLimits("limits", robot)]
    terms: list[Term] = [
        Acceleration("acceleration", from_rest=True),
        jerk(n),
        AxisAlignment("down", tool, axis=(0.0, 0.0, 1.0), direction=(0.0, 0.0, -1.0)),
    ]
    if teacher == "outside":
        bent = torch.tensor(spec.bent, dtype=DT)
        side = robot.fk(bent[None], ["ee"])["ee"][0, :3, 0].clone()
        side[2] = 0.0
        turn = AxisAlignment(
            "turn", tool, (1, 0, 0), tuple((side / side.norm()).tolist()), reference=doorf
        )
        terms.append(turn)
    weights = {t.name: {"type": "shared", "init": HINGE_WEIGHTS[t.name]} for t in terms}
    library = feature_library(n, tool, point=spec.tool, families=("smoothness", "orientation"))
    # every family with the arm's links and the door: the door-relative orientation of the
    # "outside" teacher lies in the "object_orientation" family's span
    links = feature_library(
        n, tool, point=spec.tool, links=_moving_links(robot, layout), objects={"door": doorf}
    )
    return Setup(
        arm,
        T,
        layout,
        Problem(T, n, [], eqs, ineqs, scene_dim=4),
        SquaredFeatureCost(terms, T, weights=weights),
        Problem(T, n, terms, eqs, ineqs, scene_dim=4),
        [Acceleration("acceleration", from_rest=True), Velocity("velocity")],
        library,
        links,
        spec,
        robot,
        task="hinge",
        base=("acceleration",),
        train=HINGE_TRAIN,
        splits=HINGE_SPLITS,
        objects=1,
        steps=tuple(range(grasp, T + 1)),
        normalize=("acceleration",),
    )


def _hinge_scenes(setup: Setup, count: int, shifts, gen: torch.Generator):
    shift = draw_from(shifts, count, gen)
    phi = 2 * math.pi * torch.rand(count, generator=gen, dtype=DT)
    lower, upper = setup.robot.joint_limits()
    bent = torch.tensor(setup.spec.bent, dtype=DT)
    x0 = bent + 0.1 * (2 * torch.rand(count, bent.numel(), generator=gen, dtype=DT) - 1)
    x0 = torch.minimum(torch.maximum(x0, lower + 0.05), upper - 0.05)
    angle = OPENING[0] + (OPENING[1] - OPENING[0]) * torch.rand(count, generator=gen, dtype=DT)
    handle = tool_points(setup, bent[None, None])[0, 0].expand(count, 3).clone()
    handle[:, 0] += shift * torch.cos(phi) - RADIUS
    handle[:, 1] += shift * torch.sin(phi)
    x0 = torch.cat([x0, torch.zeros(count, 1, dtype=DT)], dim=1)
    return x0, torch.cat([handle, angle[:, None]], dim=1)


def handle_points(y: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """The hinge task's handle at door angles ``angle (B, K)`` in scenes ``y (B, 4)``:
    ``(B, K, 3)``."""
    ring = torch.stack([torch.cos(angle), torch.sin(angle), torch.zeros_like(angle)], dim=-1)
    return y[:, None, :3] + RADIUS * ring


# ------------------------------------------------------------------------------------------
# what the experiment asks of every task
# ------------------------------------------------------------------------------------------


@dataclass
class ArmObjectGoal(TaskGoal):
    """:class:`~torchikkt.baselines.TaskGoal` of a state that holds object DoFs after the
    arm's joints: inverse kinematics of the arm for ``target[:, :3]``, the objects' DoFs
    ``target[:, 3:]`` as given (the hinge task's door angle)."""

    def solve(self, target, seed) -> torch.Tensor:
        target = torch.as_tensor(target, dtype=DT)
        target = target[None] if target.ndim == 1 else target
        seed = torch.as_tensor(seed, dtype=DT)
        seed = seed[None] if seed.ndim == 1 else seed
        q = super().solve(target[:, :3], seed[:, : self.robot.n_joints])
        return torch.cat([q, target[:, 3:].expand(q.shape[0], -1)], dim=1)


def task_goal(setup: Setup) -> TaskGoal:
    """The inverse kinematics that gives the copying baselines the scene's own goal from
    :func:`goal_target` (the via and hinge tasks' within 1e-8 m in up to 1000 steps: a
    target near a joint limit may need more than TaskGoal's default 200 steps to 1e-9 m;
    the plane task keeps the defaults its published rows were made with)."""
    kind = ArmObjectGoal if setup.objects else TaskGoal
    if setup.task == "plane":
        return kind(setup.robot, "ee", point=setup.spec.tool)
    return kind(setup.robot, "ee", point=setup.spec.tool, tol=1e-8, max_iterations=1000)


def goal_target(setup: Setup, y: torch.Tensor) -> torch.Tensor:
    """What the scenes ``y (B, p)`` ask of the last state, for :func:`task_goal`: the reach
    target ``y[:, 0:3]``, or (hinge) the opened handle and the door angle, ``(B, 4)``."""
    if setup.task != "hinge":
        return y[:, :3]
    return torch.cat([handle_points(y, y[:, 3:4])[:, 0], y[:, 3:4]], dim=1)


def trace(setup: Setup, x: torch.Tensor, y: torch.Tensor):
    """What the figure draws of motions ``x (B, T+1, n)`` in scenes ``y``: values
    ``(B, T+1)``, the level the constraint puts them at ``(B,)``, its label, what the
    values are and their axis label.

    Plane: the tool's height and the table's. Via: the tool's largest coordinate distance
    to the via centre and the box's half-width. Hinge: the tool's distance to the handle
    (at the motion's own door angle), zero from the grasp on.
    """
    tool = tool_points(setup, x)
    if setup.task == "plane":
        return tool[..., 2], y[:, 3], "table", "tool height z", "m"
    if setup.task == "via":
        gap = (tool - y[:, None, 3:6]).abs().amax(dim=-1)
        half = torch.full_like(y[:, 0], VIA_HALF)
        return gap, half, "via box", "tool to via centre (max-norm)", "m"
    gap = (tool - handle_points(y, x[..., -1])).norm(dim=-1)
    return gap, torch.zeros_like(y[:, 0]), "on the handle", "tool to handle", "m"


TASKS = {"plane": _plane, "via": _via, "hinge": _hinge}
"""Task name -> its builder ``(arm, spec, robot, horizon, teacher) -> Setup``."""
TEACHERS: dict[str, tuple[str, ...]] = {
    "plane": ("span", "outside"),
    "via": ("span", "outside"),
    "hinge": ("span", "outside"),
}
"""The teachers of each task (the first is the ``quick`` run's)."""
SCENES = {"plane": _plane_scenes, "via": _via_scenes, "hinge": _hinge_scenes}
"""Task name -> its scene draw ``(setup, count, ranges, generator) -> (x0, y)``."""

__all__ = [
    "ArmObjectGoal",
    "ELBOW",
    "HINGE_SPLITS",
    "HINGE_TRAIN",
    "OPENING",
    "RADIUS",
    "SCENES",
    "TASKS",
    "TEACHERS",
    "VIA_HALF",
    "VIA_SPLITS",
    "VIA_TRAIN",
    "SPLITS",
    "SPREAD",
    "TEACHER_WEIGHTS",
    "TRAIN_TABLE",
    "Setup",
    "draw_from",
    "draw_scenes",
    "goal_target",
    "handle_points",
    "make_setup",
    "starts_and_targets",
    "task_goal",
    "tool_points",
    "trace",
    "via_box",
    "violation",
]
