"""Robots in recipes: the ``robot:`` section and the robot term types.

A recipe's ``robot:`` section says which robot the state drives, which of its joints are
in the state, which objects follow them, and which named frames the terms may refer to::

    robot:
      model: iiwa7                  # a shipped model, or
      # urdf: robots/panda.urdf     # a URDF file (relative to the recipe), or
      # package: example_robot_data # a file inside an installed pip package
      # urdf: panda_description/urdf/panda.urdf
      tip: ee                       # keep the joints on the path to this link, and/or
      # joints: [joint_1, ...]      # name the joints to keep
      fixed: {}                     # values of the other joints (default 0, clamped)
      objects:                      # DoFs after the joints, in this order
        - {type: slide, name: drawer, axis: [-1, 0, 0], base_offset: [0, 3]}
      extra: {}                     # further named state blocks {name: size}
      frames:                       # named frames for the terms
        goal: {scene: translation, y_slice: [0, 3]}
      ee: {link: ee, point: [0, 0, 0.1]}   # what `torchikkt plan` draws

The state is ``[joints, object DoFs..., extra blocks...]``. :func:`robot_scene` turns the
section into a :class:`RobotScene`; the term types below (``position``, ``point_contact``,
``joint_limits``, ...) are registered with :func:`torchikkt.problem.register_term` when this
module is imported (``import torchikkt.robot`` does), and read frames and state blocks from
the scene that :func:`torchikkt.problem.build_term` passes them as ``context``.

Frames, wherever a term takes one, are written as a name (a robot link, an object, a frame
of ``frames:`` or ``world``) or a mapping: ``{link: NAME}``, ``{object: NAME}``,
``{position: [x, y, z], rpy: [r, p, y]}`` (fixed; or ``matrix: 4x4``), ``{scene: OBJECT,
y_slice: [a, b]}`` (an object pose read from ``y``, :class:`~torchikkt.robot.SceneFrame`),
``{hinge_on: FRAME, mount: POSE, index: BLOCK_OR_INT, axis: [...]}``
(:class:`~torchikkt.robot.AttachedHinge`). State indices are a list of ints or a block
name (``robot``, an object, an extra block).
"""

from __future__ import annotations

from .model_files import PIP_NAMES, find_urdf, package_dir
from .recipe_scene import (
    OBJECT_TYPES,
    ROBOT_KEYS,
    RobotScene,
    build_object,
    load_robot,
    robot_scene,
)
from .recipe_terms import (  # importing it registers the robot term types
    ROBOT_TERM_TYPES,
    axis_alignment_term,
    axis_dots_term,
    fixed_dof_term,
    joint_limits_term,
    movement_direction_term,
    point_contact_term,
    point_on_plane_term,
    position_term,
    relative_orientation_term,
    sphere_collision_term,
)

__all__ = [
    "OBJECT_TYPES",
    "PIP_NAMES",
    "ROBOT_KEYS",
    "ROBOT_TERM_TYPES",
    "RobotScene",
    "axis_alignment_term",
    "axis_dots_term",
    "build_object",
    "find_urdf",
    "fixed_dof_term",
    "joint_limits_term",
    "load_robot",
    "movement_direction_term",
    "package_dir",
    "point_contact_term",
    "point_on_plane_term",
    "position_term",
    "relative_orientation_term",
    "robot_scene",
    "sphere_collision_term",
]
