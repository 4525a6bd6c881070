"""Baseline IOC / imitation methods to compare inverse KKT against.

* :mod:`~torchikkt.baselines.cioc`: continuous inverse optimal control (Levine & Koltun 2012),
  the Laplace-approximated likelihood of the demos under a squared-feature cost.
* :mod:`~torchikkt.baselines.blackbox`: black-box IOC, CMA-ES over the weights with the
  forward planner inside (fitness: squared distance of plans to the demos; needs ``cma``).
* :mod:`~torchikkt.baselines.dmp`: a discrete dynamic movement primitive.
* :mod:`~torchikkt.baselines.promp`: a probabilistic movement primitive conditioned on a new
  start and goal.
* :mod:`~torchikkt.baselines.demo_blend`: the mean training demo (or a start-weighted blend of
  the demos) moved to a new start and goal.
* :mod:`~torchikkt.baselines.regressor`: an MLP from the start and scene to the motion.
* :mod:`~torchikkt.baselines.task_goal`: inverse kinematics of a task-space target, the
  joint-space goal of the copying baselines on scenes that give a point.
"""

from .blackbox import BlackBoxResult, fit_blackbox
from .cioc import CIOCObjective, CIOCResult, fit_cioc
from .demo_blend import DemoBlend, MeanDemo, blend_weights, shift_demos
from .dmp import DMP
from .promp import ProMP
from .regressor import SceneRegressor
from .task_goal import TaskGoal

__all__ = [
    "DMP",
    "DemoBlend",
    "MeanDemo",
    "ProMP",
    "SceneRegressor",
    "TaskGoal",
    "BlackBoxResult",
    "CIOCObjective",
    "CIOCResult",
    "blend_weights",
    "shift_demos",
    "fit_blackbox",
    "fit_cioc",
]
