"""Robot tasks of the paper (Sec. 6.4-6.6): a hand sliding a box, a 7-DoF arm opening a
door and closing drawers.

Each builder returns a :class:`RobotTask`: the :class:`~torchikkt.problem.Problem` (candidate
features, contact equalities, inequalities), hidden ground-truth weights to plan synthetic
demonstrations with, and the weight maps of the cost that inverse KKT learns. The paper
recorded its box demos in simulation and its door and drawer demos on a real PR2 by
kinesthetic teaching; here every demonstration is *planned* with the hidden weights
(:meth:`RobotTask.demos`), so a learned cost can be checked against the cost that made them.
The feature design of Sec. 3.4 on a task is :meth:`RobotTask.design`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import torch

from ..costs import SquaredFeatureCost
from ..kkt.design import Design, design_cost, slot_weights, weight_errors
from ..plan import PlanOptions, PlanResult, make_demos, plan
from ..problem import Linear, Problem, Scaled, StateTarget, Term
from ..problem.terms import Times
from ..robot import (
    AttachedHinge,
    AxisAlignment,
    AxisDots,
    FixedDoF,
    Hinge,
    JointLimits,
    LinkFrame,
    MovementDirection,
    PlanarBody,
    PointContact,
    Position,
    RelativeOrientation,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    shipped_urdf,
)
from ..robot.objects import homogeneous

DT = torch.float64

__all__ = [
    "ARM_HOME",
    "BOX_HALF",
    "DRAWER_HEIGHTS",
    "FEATURE_SCALE",
    "PLAN_OPTIONS",
    "RobotTask",
    "arm_start_states",
    "box_slide_task",
    "box_start_states",
    "door_task",
    "drawer_scenes",
    "drawer_task",
]


FEATURE_SCALE: float = 100.0
"""Common factor of all features (lengths in cm; see :class:`Scaled`)."""


def _difference(name: str, n: int, order: int, indices=None, times: Times = "all") -> Linear:
    """Scaled velocity (``order=1``) or acceleration (``order=2``) as a :class:`Linear` term."""
    idx = list(range(n)) if indices is None else list(indices)
    coef = {1: (-1.0, 1.0), 2: (1.0, -2.0, 1.0)}[order]
    sel = torch.zeros(len(idx), n, dtype=DT)
    sel[torch.arange(len(idx)), torch.tensor(idx)] = 1.0
    C = FEATURE_SCALE * torch.cat([c * sel for c in coef], dim=1)
    return Linear(name, C, order=order, times=times)


def _target(name: str, indices, target, times: Times = "all") -> StateTarget:
    """Scaled :class:`~torchikkt.problem.StateTarget`."""
    return StateTarget(name, indices=indices, target=target, times=times, scale=FEATURE_SCALE)


def _scaled(term: Term) -> Scaled:
    return Scaled(term, FEATURE_SCALE)


# ------------------------------------------------------------------------------ the task type
@dataclass
class RobotTask:
    """A robot skill: problem, hidden weights, learned-cost maps, scenes.

    Attributes:
        name: task name.
        problem: horizon, state size, candidate features and constraints.
        layout: the :class:`~torchikkt.robot.StateLayout` of the state.
        truth: feature name -> ``(R_i,)`` hidden ground-truth weights (zero where a
            candidate feature is not part of the true cost).
        weights: feature name -> ``"direct"`` (one weight per step) or ``"shared"`` (one
            weight for all steps): the learned cost's weight maps (:func:`design_cost`
            drops the steps the demos cannot inform).
        contacts: names of the contact equalities (for :func:`contact_violation`).
        steps: named time steps of the task (contact start, unlock, ...).
        info: task constants for reporting (tolerances, geometry).
    """

    name: str
    problem: Problem
    layout: StateLayout
    truth: dict[str, torch.Tensor]
    weights: dict[str, str]
    contacts: tuple[str, ...]
    steps: dict[str, int] = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    @property
    def features(self) -> list[Term]:
        return self.problem.features

    def truth_cost(self) -> SquaredFeatureCost:
        """The hidden cost the demos are planned with (direct weights per active step)."""
        cost = SquaredFeatureCost(self.features, self.problem.horizon, "direct")
        for f in self.features:
            cost.weight_map(f.name).set_params(self.truth[f.name])
        return cost

    def truth_weights(self) -> torch.Tensor:
        """All hidden slot weights normalized to ``Σ w = 1``, ``(E,)``."""
        w = torch.cat([self.truth[f.name] for f in self.features])
        return w / w.sum()

    def demos(self, x0: torch.Tensor, y: torch.Tensor, names: Sequence[str] | None = None):
        """Plan demonstrations with the hidden weights (raises if one does not converge)."""
        return make_demos(
            self.truth_cost(),
            self.problem,
            x0,
            y,
            names=names,
            x_names=tuple(self.layout.coordinate_names),
            options=PLAN_OPTIONS,
        )

    def plan(self, cost, x0: torch.Tensor, y: torch.Tensor) -> PlanResult:
        """Plan scenes with ``cost`` from start states ``x0 (B, n)`` (no warning)."""
        return plan(cost, self.problem, x0, y, PLAN_OPTIONS)

    def design(self, x: torch.Tensor, y: torch.Tensor, tol: float = 1e-8) -> Design:
        """:func:`torchikkt.kkt.design_cost` on the task's candidates with its weight maps.

        Args:
            x: ``(D, T+1, n)`` demonstrations.
            y: ``(D, p)`` their scenes.
            tol: the design's rank tolerance.
        """
        return design_cost(self.problem, x, y, self.weights, tol)

    def full_weights(self, cost: SquaredFeatureCost) -> torch.Tensor:
        """Slot weights of ``cost`` over all candidate slots, ``Σ w = 1``, ``(E,)``."""
        return slot_weights(self.features, self.problem.horizon, cost)

    def weight_errors(self, cost: SquaredFeatureCost) -> dict[str, float]:
        """:func:`torchikkt.kkt.weight_errors` of a learned cost against the hidden weights."""
        return weight_errors(self.features, self.problem.horizon, self.truth, cost)

    def contact_violation(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Largest ``|h|`` of the task's contact equalities per scene, ``(B,)``."""
        with torch.no_grad():
            cons = self.problem.evaluate_constraints(x, y, jacobian=False)
        parts = [v.values.abs().flatten(1) for v in cons.equalities if v.term.name in self.contacts]
        return torch.cat(parts, dim=1).amax(dim=1)


PLAN_OPTIONS = PlanOptions(warn=False, mu_init=0.1, max_iterations=400, polish_damped=False)
"""Planner options of all robot experiments: a small initial penalty, at most 400
Gauss-Newton steps per scene, no damped second polish and no warning (the status is
reported). The damped polish ends in the same minima on the door and drawer but is slower on
the door, whose polish steps cost about 3.5 inner steps each (the learned cost's window
Hessians): 8 scenes in 83 s against 60 s without it, one run each at load average 6 (the
failed damped attempts took up to 18 steps). ``mu_init=0.1`` was
chosen on these tasks before the library's default became 10, and the measured runs keep
it: with ``mu_init=1e3`` the first inner loops crawl along the constraints (door: 80-290
steps per scene instead of 27-60; ``mu_init=1`` stalls on one door scene); 0.1 and 10 are
within 10-50% of each other on the door, box and drawer tasks."""


def _weights(
    features: Sequence[Term], horizon: int, spec: Mapping[str, tuple[Sequence[int] | str, float]]
) -> dict[str, torch.Tensor]:
    """Hidden weights per feature from ``{name: (steps | "all", value)}`` (others zero)."""
    out = {}
    for f in features:
        active = f.steps(horizon).tolist()
        w = torch.zeros(len(active), dtype=DT)
        if f.name in spec:
            steps, value = spec[f.name]
            chosen = active if steps == "all" else list(cast(Sequence[int], steps))
            for s in chosen:
                w[active.index(int(s))] = float(value)
        out[f.name] = w
    return out


def _frame(rot: torch.Tensor | None = None, pos=(0.0, 0.0, 0.0)) -> torch.Tensor:
    rot = torch.eye(3, dtype=DT) if rot is None else rot
    return homogeneous(rot, torch.as_tensor(pos, dtype=DT))


# ------------------------------------------------------------------------------ box sliding
BOX_HALF = (0.05, 0.05, 0.03)
"""Half extents of the box (m); its centre is ``BOX_HALF[2]`` above the table."""


def box_slide_task(
    horizon: int = 40, contact_step: int | None = None, extra_candidates: bool = True
) -> RobotTask:
    """The box-sliding skill of Sec. 6.4 with the shipped 10-DoF two-finger hand.

    State ``x (13,)``: the hand's joints (base x, y, z, yaw, three joints per finger), then
    the box's planar pose ``(x, y, θ)``. Scene ``y (3,)``: the target box pose.
    Until the contact step the box stands still (:class:`~torchikkt.robot.FixedDoF`); from
    then on both fingertips touch fixed points on the box's back face
    (:class:`~torchikkt.robot.PointContact`, 5 independent rows: the fingertips share the
    palm's height) and the box may move only forward within a friction-like cone
    (:class:`~torchikkt.robot.MovementDirection`, an inequality).

    The 13 candidate features carry one weight per time step each (``13 T`` parameters,
    520 for ``T = 40``). The hidden cost uses 7 of them, the relevant features the paper
    names: ``acc`` (transition), ``posBox``/``vecBox`` (box pose relative to the target at
    the end), ``posFinger1/2`` (fingertips behind the box before contact), ``posHand`` and
    ``vecHand`` (palm relative to the box while sliding). The other six (``vel``, palm and
    fingertips relative to the target, palm height, finger posture) have weight 0.

    Args:
        horizon: ``T``.
        contact_step: first step in contact (``3 T / 8`` by default).
        extra_candidates: include the five zero-weight task-space candidates (palm and
            fingertips relative to the target, palm height, finger posture); without them
            8 features remain (faster, for tests).
    """
    hand = Robot(shipped_urdf("hand2f"))
    ax, _, az = BOX_HALF
    box = PlanarBody("box", height=az)
    layout = StateLayout(hand, [box])
    n, T = layout.dim, int(horizon)
    tc = int(contact_step) if contact_step is not None else max(4, (3 * T) // 8)
    bi = layout.indices("box")
    f1, f2 = layout.frame("f1_tip"), layout.frame("f2_tip")
    palm, bf = layout.frame("hand"), layout.frame("box")
    target = SceneFrame(PlanarBody("target", height=az), SceneSlice(0, 3))
    contact = list(range(tc, T + 1))
    slide = list(range(tc + 1, T + 1))
    tip = 0.035
    equalities = [
        PointContact("contact1", f1, bf, point_b=(-ax, tip, 0.0), times=contact),
        PointContact("contact2", f2, bf, point_b=(-ax, -tip, 0.0), coords=(0, 1), times=contact),
        FixedDoF("box_still", bi, times=list(range(1, tc + 1))),
    ]
    inequalities = [
        MovementDirection("push", bi[:2], (1.0, 0.0, 0.0), frame=bf, lateral=0.5, times=slide)
    ]
    robot = layout.indices("robot")
    fingers = robot[4:]
    nominal = torch.tensor([0.2, -0.2, 0.0, -0.2, 0.2, 0.0], dtype=DT)
    features: list[Term] = [
        _difference("acc", n, 2),
        _difference("vel", n, 1, robot),
        _scaled(Position("posFinger1", f1, relative_to=bf, target=(-ax - 0.04, tip, 0.0))),
        _scaled(Position("posFinger2", f2, relative_to=bf, target=(-ax - 0.04, -tip, 0.0))),
        _scaled(Position("posHand", palm, relative_to=bf, target=(-0.2, 0.0, 0.0))),
        _scaled(RelativeOrientation("vecHand", palm, bf)),
        _scaled(Position("posBox", bf, relative_to=target)),
        _scaled(RelativeOrientation("vecBox", bf, target)),
        _scaled(Position("posHandTarget", palm, relative_to=target, target=(-0.2, 0.0, 0.0))),
        _scaled(Position("posFinger1Target", f1, relative_to=target, target=(-ax, tip, 0.0))),
        _scaled(Position("posFinger2Target", f2, relative_to=target, target=(-ax, -tip, 0.0))),
        _scaled(Position("handHeight", palm, coords=(2,), target=(az,))),
        _target("fingerPosture", fingers, nominal),
    ]
    if not extra_candidates:
        features = features[:8]
    problem = Problem(T, n, features, equalities, inequalities, scene_dim=3)
    truth = _weights(
        features,
        T,
        {
            "acc": ("all", 1.0),
            "posFinger1": ([tc - 3], 30.0),
            "posFinger2": ([tc - 3], 30.0),
            "posHand": (slide, 0.3),
            "vecHand": (slide, 0.03),
            "posBox": ([T], 300.0),
            "vecBox": ([T], 30.0),
        },
    )
    return RobotTask(
        name="box-slide",
        problem=problem,
        layout=layout,
        truth=truth,
        weights={f.name: "direct" for f in features},
        contacts=("contact1", "contact2"),
        steps={"contact": tc, "pre_contact": tc - 3},
        info={"box_half": BOX_HALF},
    )


BOX_HAND_START = (-0.32, 0.0, BOX_HALF[2], 0.0, 0.2, -0.2, 0.0, -0.2, 0.2, 0.0)
"""Start of the hand's joints in every box scene (palm at the box's mid height)."""


def box_start_states(box_poses: Sequence[Sequence[float]]) -> torch.Tensor:
    """Start states ``(B, 13)``: the hand at :data:`BOX_HAND_START`, the box at each pose."""
    hand = torch.tensor(BOX_HAND_START, dtype=DT)
    poses = torch.as_tensor(box_poses, dtype=DT).reshape(-1, 3)
    return torch.cat([hand.expand(poses.shape[0], -1), poses], dim=1)


# ------------------------------------------------------------------------------ door
DOOR_HINGE = (0.80, -0.35, 0.0)
"""World position of the door's hinge axis (vertical)."""
HANDLE_PIVOT = (-0.05, 0.38, 0.55)
"""Handle pivot in the door frame: 5 cm in front of the panel, near the free edge."""
GRASP = (0.0, -0.07, 0.0)
"""Grasp point on the lever, in the handle frame (the lever points towards the hinge)."""
TOOL = (0.0, 0.0, 0.10)
"""Tool point of the gripper in the ``ee`` frame (10 cm beyond the flange)."""
UNLOCK = 0.5
"""Handle angle (rad) that unlocks the door."""
ARM_HOME = (0.0, 0.1, 0.0, -1.9, 0.0, -0.3, 0.0)
"""Arm configuration the door and drawer scenes start near (gripper forward, elbow bent)."""


def door_task(horizon: int = 30, grasp_step: int | None = None, unlock_step: int | None = None):
    """The door-opening skill of Sec. 6.5 with the shipped 7-DoF arm (iiwa7).

    State ``x (9,)``: seven arm joints, the door angle (a :class:`~torchikkt.robot.Hinge`
    about the vertical axis at :data:`DOOR_HINGE`; positive opens towards the robot), the
    handle angle (a lever on the door, :class:`AttachedHinge`, turning about the door's
    normal). Scene ``y (1,)``: the target door angle. Phases: approach; grasp at
    ``grasp_step``; turn the handle down to :data:`UNLOCK` by ``unlock_step`` while the
    door is locked (FixedDoF); pull the door open while the handle is held (FixedDoF). The
    grasp holds from ``grasp_step`` to ``T``: the tool point on the lever's grasp point
    (3 rows) and the gripper's y axis along the lever (2 rows of :class:`AxisDots`), so the
    gripper may still roll about the lever. Joint limits are inequalities.

    Candidate features (time-localized ones with one weight per step, the others shared):
    ``acc``, ``vel``, ``posture``, ``preGraspPos``/``preGraspOri`` (gripper 8 cm in front of
    the lever, aligned with it), ``handleTurn`` (handle at the unlock angle), ``eeOri``
    (gripper x axis pointing down), ``doorTarget`` (door at the target angle),
    ``eeHeight`` (tool at the handle's height).

    Args:
        horizon: ``T``.
        grasp_step: first step of the grasp (``T / 3`` by default).
        unlock_step: step at which the handle is unlocked (``grasp_step + T / 5``).
    """
    arm = Robot(shipped_urdf("iiwa7"))
    door = Hinge("door", frame=_frame(None, DOOR_HINGE))
    layout = StateLayout(arm, [door], extra=[("handle", 1)])
    n, T = layout.dim, int(horizon)
    t1 = int(grasp_step) if grasp_step is not None else max(3, T // 3)
    t2 = int(unlock_step) if unlock_step is not None else t1 + max(2, T // 5)
    di, hi, robot = layout.indices("door"), layout.indices("handle"), layout.indices("robot")
    ee = LinkFrame(arm, "ee", robot)
    handle = AttachedHinge("handle", layout.frame("door"), _frame(None, HANDLE_PIVOT), hi[0])
    grasp = list(range(t1, T + 1))
    lever = [((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)), ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0))]
    equalities = [
        PointContact("grasp", ee, handle, point_a=TOOL, point_b=GRASP, times=grasp),
        AxisDots("graspAxis", ee, handle, lever, times=grasp),
        FixedDoF("doorLocked", di, times=list(range(1, t2 + 1))),
        FixedDoF("handleStill", hi, times=list(range(1, t1 + 1)) + list(range(t2 + 1, T + 1))),
    ]
    inequalities = [JointLimits("limits", arm, robot, margin=0.02)]
    pre = (GRASP[0] - 0.08, GRASP[1], GRASP[2])
    approach = lever + [((0.0, 0.0, 1.0), (0.0, 1.0, 0.0))]
    features: list[Term] = [
        _difference("acc", n, 2),
        _difference("vel", n, 1),
        _target("posture", robot, ARM_HOME),
        _scaled(Position("preGraspPos", ee, point=TOOL, relative_to=handle, target=pre)),
        _scaled(AxisDots("preGraspOri", ee, handle, approach)),
        _target("handleTurn", hi, [UNLOCK]),
        _scaled(AxisAlignment("eeOri", ee, (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))),
        _target("doorTarget", di, (0, 1)),
        _scaled(Position("eeHeight", ee, point=TOOL, coords=(2,), target=(HANDLE_PIVOT[2],))),
    ]
    problem = Problem(T, n, features, equalities, inequalities, scene_dim=1)
    opening = list(range(t2 + 1, T + 1))
    truth = _weights(
        features,
        T,
        {
            "acc": ("all", 1.0),
            "preGraspPos": ([t1 - 3], 20.0),
            "preGraspOri": ([t1 - 3], 2.0),
            "handleTurn": ([t2], 100.0),
            "eeOri": (opening, 0.05),
            "doorTarget": ([T], 100.0),
        },
    )
    direct = ("preGraspPos", "preGraspOri", "handleTurn", "eeOri", "doorTarget", "eeHeight")
    weights = {f.name: ("direct" if f.name in direct else "shared") for f in features}
    return RobotTask(
        name="door",
        problem=problem,
        layout=layout,
        truth=truth,
        weights=weights,
        contacts=("grasp", "graspAxis"),
        steps={"grasp": t1, "unlock": t2},
        info={"unlock_angle": UNLOCK},
    )


def arm_start_states(
    arm_offsets: torch.Tensor | Sequence[Sequence[float]], extra: Sequence[float] = ()
) -> torch.Tensor:
    """Start states ``(B, 7 + len(extra))``: :data:`ARM_HOME` plus each offset, then ``extra``."""
    off = torch.as_tensor(arm_offsets, dtype=DT).reshape(-1, 7)
    arm = torch.tensor(ARM_HOME, dtype=DT) + off
    tail = torch.tensor(list(extra), dtype=DT).expand(arm.shape[0], -1)
    return torch.cat([arm, tail], dim=1)


# ------------------------------------------------------------------------------ drawer
DRAWER_X = 0.80
"""x of the closed drawer fronts (m)."""
DRAWER_HEIGHTS = (0.30, 0.45, 0.60, 0.75)
"""Heights of the four drawers of the shelf (m)."""
DRAWER_OPEN = 0.15
"""How far every drawer is open at the start (m)."""


def drawer_task(horizon: int = 30, contact_step: int | None = None) -> RobotTask:
    """The drawer-closing skill of Sec. 6.6 with the shipped 7-DoF arm (iiwa7).

    State ``x (8,)``: seven arm joints and the drawer opening (a
    :class:`~torchikkt.robot.Slide` along ``-x`` whose closed front sits at ``y[0:3]``).
    Scene ``y (3,)``: the drawer front's closed position, so one cost serves every drawer.
    Two constraints: the drawer stands still until the contact step (FixedDoF), then the tool
    point stays on the drawer front (PointContact). Nine candidate features (one weight per
    step each): ``acc``, ``vel``, ``prePush`` (tool 6 cm in front of the drawer before
    contact), ``pushDir`` (gripper axis along the push), ``closed`` (drawer opening 0),
    ``posture``, ``eeHeight`` (tool at the drawer's height), ``drawerVel``, ``eeRetreat``
    (tool 10 cm in front of the drawer).

    Args:
        horizon: ``T``.
        contact_step: first step in contact (``T / 3`` by default).
    """
    arm = Robot(shipped_urdf("iiwa7"))
    drawer = Slide("drawer", axis=(-1.0, 0.0, 0.0), base_offset=SceneSlice(0, 3))
    layout = StateLayout(arm, [drawer])
    n, T = layout.dim, int(horizon)
    tc = int(contact_step) if contact_step is not None else max(3, T // 3)
    di, robot = layout.indices("drawer"), layout.indices("robot")
    ee, front = LinkFrame(arm, "ee", robot), layout.frame("drawer")
    equalities = [
        FixedDoF("drawerStill", di, times=list(range(1, tc + 1))),
        PointContact("contact", ee, front, point_a=TOOL, times=list(range(tc, T + 1))),
    ]
    tool: dict[str, Any] = {"point": TOOL, "relative_to": front}
    features: list[Term] = [
        _difference("acc", n, 2),
        _difference("vel", n, 1),
        _scaled(Position("prePush", ee, **tool, target=(-0.06, 0.0, 0.0))),
        _scaled(AxisAlignment("pushDir", ee, (0.0, 0.0, 1.0), (1.0, 0.0, 0.0))),
        _target("closed", di, [0.0]),
        _target("posture", robot, ARM_HOME),
        _scaled(Position("eeHeight", ee, **tool, coords=(2,), target=(0.0,))),
        _difference("drawerVel", n, 1, di),
        _scaled(Position("eeRetreat", ee, **tool, target=(-0.1, 0.0, 0.0))),
    ]
    problem = Problem(T, n, features, equalities, scene_dim=3)
    truth = _weights(
        features,
        T,
        {
            "acc": ("all", 1.0),
            "prePush": ([tc - 3], 20.0),
            "pushDir": (list(range(tc - 3, T + 1)), 0.5),
            "closed": ([T], 100.0),
        },
    )
    return RobotTask(
        name="drawer",
        problem=problem,
        layout=layout,
        truth=truth,
        weights={f.name: "direct" for f in features},
        contacts=("contact",),
        steps={"contact": tc},
        info={"heights": DRAWER_HEIGHTS, "open": DRAWER_OPEN},
    )


def drawer_scenes(heights: Sequence[float], arm_offsets=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Start states ``(B, 8)`` (drawer open by :data:`DRAWER_OPEN`) and scenes ``y (B, 3)``."""
    offsets = torch.zeros(len(heights), 7) if arm_offsets is None else arm_offsets
    x0 = arm_start_states(offsets, [DRAWER_OPEN])
    y = torch.tensor([[DRAWER_X, 0.0, float(h)] for h in heights], dtype=DT)
    return x0, y
