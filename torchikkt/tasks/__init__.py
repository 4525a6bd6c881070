"""Ready-made planning tasks: a problem, its cost and scenes to try the library on.

Each builder returns what :func:`torchikkt.plan.plan` and the fits take:

* :func:`arm_problem`: an ``n``-DoF joint-space reach (acceleration cost, goal, via point,
  rest, joint limits partly active), convex, so the planner's convex-QP path solves it.
* :func:`iiwa_task`: the shipped iiwa7 reaching a task-space target with a plane contact
  on middle steps and the URDF joint limits (forward kinematics, nonlinear).
* :func:`reach_touch_task`: a reach with a plane contact on the iiwa7, Panda or UR5e, the
  scenes drawn from wide or narrow seeded distributions (:mod:`torchikkt.tasks.scenes`).
* :mod:`torchikkt.tasks.robot`: the paper's robot skills as :class:`RobotTask` (box slide,
  door, drawer), with hidden weights to plan demos with and the learned cost's weight maps.

The benchmarks (:mod:`torchikkt.bench`) and experiments (:mod:`torchikkt.experiments`)
measure on these tasks; users start from them.
"""

from .arm import arm_problem
from .iiwa import iiwa_task
from .robot import (
    PLAN_OPTIONS,
    RobotTask,
    arm_start_states,
    box_slide_task,
    box_start_states,
    door_task,
    drawer_scenes,
    drawer_task,
)
from .scenes import reach_touch_task

__all__ = [
    "PLAN_OPTIONS",
    "RobotTask",
    "arm_problem",
    "arm_start_states",
    "box_slide_task",
    "box_start_states",
    "door_task",
    "drawer_scenes",
    "drawer_task",
    "iiwa_task",
    "reach_touch_task",
]
