"""Robots, objects, task-space features and constraints, and feature design.

A :class:`Robot` loads a URDF (yourdfpy + pytorch-kinematics) and gives
torch.func-compatible forward kinematics; :class:`StateLayout` names the slices
of the state (robot joints, then object DoFs); features and constraints are
:class:`~torchikkt.problem.Term` subclasses; :func:`design_table` proposes which
candidate features become equality constraints (Sec. 3.4 of the paper).
"""

from .constraints import (
    FixedDoF,
    JointLimits,
    MovementDirection,
    PointContact,
    PointOnPlane,
    Sphere,
    SphereCollision,
    link_spheres,
)
from .design import DesignRow, DesignTable, design_table
from .features import AxisAlignment, AxisDots, Position, RelativeOrientation
from .forward_kinematics import KinematicTree
from .library import Candidate, feature_library, frame_weights
from .objects import (
    AttachedHinge,
    FixedFrame,
    Frame,
    Hinge,
    LinkFrame,
    ObjectFrame,
    ObjectModel,
    PlanarBody,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    Translation,
    frame_poses,
)
from .recipe import (  # importing it registers the robot term types
    RobotScene,
    find_urdf,
    package_dir,
    robot_scene,
)
from .urdf import Robot, RobotModelError, shipped_models, shipped_urdf

__all__ = [
    "Candidate",
    "feature_library",
    "frame_weights",
    "AttachedHinge",
    "AxisAlignment",
    "AxisDots",
    "DesignRow",
    "DesignTable",
    "FixedDoF",
    "FixedFrame",
    "Frame",
    "Hinge",
    "JointLimits",
    "KinematicTree",
    "LinkFrame",
    "MovementDirection",
    "ObjectFrame",
    "ObjectModel",
    "PlanarBody",
    "PointContact",
    "PointOnPlane",
    "Position",
    "RelativeOrientation",
    "Robot",
    "RobotModelError",
    "RobotScene",
    "SceneFrame",
    "SceneSlice",
    "Slide",
    "Sphere",
    "SphereCollision",
    "StateLayout",
    "Translation",
    "design_table",
    "find_urdf",
    "frame_poses",
    "link_spheres",
    "package_dir",
    "robot_scene",
    "shipped_models",
    "shipped_urdf",
]
