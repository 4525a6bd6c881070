"""The robot term types of recipes (``{type: position, ...}``), registered on import.

Each factory reads frames and state blocks from the :class:`~torchikkt.robot.RobotScene`
that :func:`torchikkt.problem.build_term` passes as ``context`` (the recipe's ``robot:``
section) and builds a feature or constraint of :mod:`torchikkt.robot.features` /
:mod:`torchikkt.robot.constraints`. :data:`ROBOT_TERM_TYPES` lists them; importing this
module (``import torchikkt.robot`` does) registers them with
:func:`torchikkt.problem.register_term`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from ..errors import ConfigError
from ..problem.registry import register_term
from ..problem.terms import Scaled, Term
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
from .features import AxisAlignment, AxisDots, Position, RelativeOrientation
from .objects import Frame, SceneSlice
from .recipe_scene import RobotScene, check_keys, float_list, pose_matrix, scene_slice
from .urdf import Robot, RobotModelError


def _need(context: Any, kind: str) -> RobotScene:
    if not isinstance(context, RobotScene):
        raise ConfigError(
            f"term type {kind!r} reads robot or object frames: the recipe needs a 'robot:' "
            f"section (robot.model / robot.urdf, objects)"
        )
    return context


def _frame_or_none(scene: RobotScene, spec: Any, where: str) -> Frame | None:
    return None if spec is None else scene.frame(spec, where)


def _scaled(term: Term, scale: float) -> Term:
    return term if float(scale) == 1.0 else Scaled(term, float(scale))


def _target_or_slice(target: Any, y_slice: Any, where: str) -> Any:
    if target is not None and y_slice is not None:
        raise ConfigError(f"{where}: give 'target' (fixed) or 'y_slice' (from y), not both")
    return scene_slice(y_slice, f"{where}.y_slice") if y_slice is not None else target


def _robot_error(kind: str, name: str, build: Callable[[], Term]) -> Term:
    try:
        return build()
    except RobotModelError as err:
        raise ConfigError(f"{kind} {name!r}: {err}") from None


def position_term(
    context,
    name,
    body,
    point=(0.0, 0.0, 0.0),
    relative_to=None,
    target=None,
    y_slice=None,
    coords=None,
    times="all",
    scale=1.0,
):
    """``{type: position}``: :class:`~torchikkt.robot.Position` (target fixed or from y)."""
    s, w = _need(context, "position"), f"position {name!r}"
    tgt = _target_or_slice(target, y_slice, w)
    return _robot_error(
        "position",
        name,
        lambda: _scaled(
            Position(
                name,
                s.frame(body, f"{w}.body"),
                point,
                relative_to=_frame_or_none(s, relative_to, f"{w}.relative_to"),
                target=tgt,
                coords=coords,
                times=times,
            ),
            scale,
        ),
    )


def axis_alignment_term(
    context,
    name,
    body,
    axis=(0.0, 0.0, 1.0),
    direction=None,
    y_slice=None,
    reference=None,
    mode="dot",
    times="all",
    scale=1.0,
):
    """``{type: axis_alignment}``: :class:`~torchikkt.robot.AxisAlignment`."""
    s, w = _need(context, "axis_alignment"), f"axis_alignment {name!r}"
    d = _target_or_slice(direction, y_slice, w)
    return _robot_error(
        "axis_alignment",
        name,
        lambda: _scaled(
            AxisAlignment(
                name,
                s.frame(body, f"{w}.body"),
                axis,
                (0.0, 0.0, 1.0) if d is None else d,
                reference=_frame_or_none(s, reference, f"{w}.reference"),
                mode=mode,
                times=times,
            ),
            scale,
        ),
    )


def relative_orientation_term(
    context, name, body, reference=None, goal=None, goal_rpy=None, times="all", scale=1.0
):
    """``{type: relative_orientation}``: :class:`~torchikkt.robot.RelativeOrientation`."""
    s, w = _need(context, "relative_orientation"), f"relative_orientation {name!r}"
    if goal is not None and goal_rpy is not None:
        raise ConfigError(f"{w}: give 'goal' (3x3) or 'goal_rpy', not both")
    if goal_rpy is not None:
        goal = pose_matrix({"rpy": goal_rpy}, f"{w}.goal_rpy")[:3, :3]
    return _robot_error(
        "relative_orientation",
        name,
        lambda: _scaled(
            RelativeOrientation(
                name,
                s.frame(body, f"{w}.body"),
                _frame_or_none(s, reference, f"{w}.reference"),
                goal=goal,
                times=times,
            ),
            scale,
        ),
    )


def axis_dots_term(context, name, body, reference, pairs, times="all", scale=1.0):
    """``{type: axis_dots}``: :class:`~torchikkt.robot.AxisDots` (pairs of 3-vectors)."""
    s, w = _need(context, "axis_dots"), f"axis_dots {name!r}"
    try:
        prs = [(float_list(a, 3, f"{w}.pairs"), float_list(d, 3, f"{w}.pairs")) for a, d in pairs]
    except (TypeError, ValueError):
        raise ConfigError(f"{w}: pairs are [[body axis], [reference axis]] lists") from None
    return _robot_error(
        "axis_dots",
        name,
        lambda: _scaled(
            AxisDots(
                name,
                s.frame(body, f"{w}.body"),
                s.frame(reference, f"{w}.reference"),
                prs,
                times=times,
            ),
            scale,
        ),
    )


def point_contact_term(
    context,
    name,
    body_a,
    body_b,
    point_a=(0.0, 0.0, 0.0),
    point_b=(0.0, 0.0, 0.0),
    coords=None,
    times="all",
    scale=1.0,
):
    """``{type: point_contact}``: :class:`~torchikkt.robot.PointContact`."""
    s, w = _need(context, "point_contact"), f"point_contact {name!r}"
    return _robot_error(
        "point_contact",
        name,
        lambda: _scaled(
            PointContact(
                name,
                s.frame(body_a, f"{w}.body_a"),
                s.frame(body_b, f"{w}.body_b"),
                point_a,
                point_b,
                coords=coords,
                times=times,
            ),
            scale,
        ),
    )


def point_on_plane_term(
    context,
    name,
    body,
    plane="world",
    point=(0.0, 0.0, 0.0),
    normal=(0.0, 0.0, 1.0),
    plane_point=(0.0, 0.0, 0.0),
    offset=None,
    y_slice=None,
    sign=1.0,
    times="all",
    scale=1.0,
):
    """``{type: point_on_plane}``: :class:`~torchikkt.robot.PointOnPlane`; ``y_slice: [k,
    k+1]`` reads the offset (the plane's height along its normal) from ``y``."""
    s, w = _need(context, "point_on_plane"), f"point_on_plane {name!r}"
    off = _target_or_slice(offset, y_slice, w)
    if isinstance(off, SceneSlice) and off.size != 1:
        raise ConfigError(f"{w}.y_slice: the plane offset is one entry of y, [k, k+1]")
    return _robot_error(
        "point_on_plane",
        name,
        lambda: _scaled(
            PointOnPlane(
                name,
                s.frame(body, f"{w}.body"),
                s.frame(plane, f"{w}.plane"),
                point,
                normal,
                plane_point,
                offset=0.0 if off is None else off,
                sign=sign,
                times=times,
            ),
            scale,
        ),
    )


def fixed_dof_term(context, name, indices, times="all"):
    """``{type: fixed_dof}``: :class:`~torchikkt.robot.FixedDoF` (indices: a block name)."""
    s = _need(context, "fixed_dof")
    idx = s.indices(indices, f"fixed_dof {name!r}.indices")
    return _robot_error("fixed_dof", name, lambda: FixedDoF(name, idx, times=times))


def movement_direction_term(
    context, name, indices, normal=(1.0, 0.0, 0.0), frame=None, lateral=None, times="all"
):
    """``{type: movement_direction}``: :class:`~torchikkt.robot.MovementDirection`."""
    s, w = _need(context, "movement_direction"), f"movement_direction {name!r}"
    idx = s.indices(indices, f"{w}.indices")
    return _robot_error(
        "movement_direction",
        name,
        lambda: MovementDirection(
            name,
            idx,
            normal,
            frame=_frame_or_none(s, frame, f"{w}.frame"),
            lateral=lateral,
            times=times,
        ),
    )


def joint_limits_term(
    context, name="joint_limits", indices="robot", margin=0.0, lower=None, upper=None, times="all"
):
    """``{type: joint_limits}``: :class:`~torchikkt.robot.JointLimits` from the URDF (or
    ``lower`` / ``upper``) on the robot's joints (``indices``, default the ``robot`` block)."""
    s, w = _need(context, "joint_limits"), f"joint_limits {name!r}"
    idx = s.indices(indices, f"{w}.indices")
    if (lower is None) != (upper is None):
        raise ConfigError(f"{w}: give both 'lower' and 'upper', or neither (URDF limits)")
    if lower is None:
        if s.robot is None:
            raise ConfigError(f"{w}: no robot to read limits from; give lower and upper")
        limits: Robot | tuple = s.robot
    else:
        limits = (lower, upper)
    return _robot_error(
        "joint_limits", name, lambda: JointLimits(name, limits, idx, margin=margin, times=times)
    )


def _spheres(scene: RobotScene, spec: Any, where: str) -> list[Sphere]:
    """Spheres from ``{links: [...] | all, per_cylinder}`` or a list of sphere mappings."""
    if isinstance(spec, Mapping) and "links" in spec:
        check_keys(spec, ("links", "per_cylinder"), where)
        if scene.robot is None:
            raise ConfigError(f"{where}: link spheres need a robot")
        links = None if spec["links"] == "all" else [str(v) for v in spec["links"]]
        out = link_spheres(
            scene.robot,
            links,
            indices=scene.layout.indices("robot"),
            per_cylinder=int(spec.get("per_cylinder", 3)),
        )
        if not out:
            raise ConfigError(f"{where}: the links {links} have no collision primitives")
        return out
    if not isinstance(spec, Sequence) or isinstance(spec, str):
        raise ConfigError(f"{where}: a list of spheres or {{links: [...]}}")
    out = []
    for i, sp in enumerate(spec):
        w = f"{where}[{i}]"
        if not isinstance(sp, Mapping):
            raise ConfigError(f"{w}: a sphere is {{center, radius, frame}} or {{y_slice}}")
        check_keys(sp, ("frame", "center", "radius", "y_slice"), w)
        if "y_slice" in sp:
            if set(sp) - {"y_slice"}:
                raise ConfigError(f"{w}: a sphere read from y has only y_slice (cx, cy, cz, r)")
            out.append(Sphere(scene=scene_slice(sp["y_slice"], f"{w}.y_slice", 4).start))
            continue
        frame = None if sp.get("frame") is None else scene.frame(sp["frame"], f"{w}.frame")
        center = float_list(sp.get("center", (0.0, 0.0, 0.0)), 3, f"{w}.center")
        out.append(Sphere(frame, center, float(sp.get("radius", 0.05))))
    return out


def sphere_collision_term(context, name, spheres, obstacles, margin=0.0, eps=1e-9, times="all"):
    """``{type: sphere_collision}``: :class:`~torchikkt.robot.SphereCollision`."""
    s, w = _need(context, "sphere_collision"), f"sphere_collision {name!r}"
    a = _spheres(s, spheres, f"{w}.spheres")
    b = _spheres(s, obstacles, f"{w}.obstacles")
    return _robot_error(
        "sphere_collision",
        name,
        lambda: SphereCollision(name, a, b, margin=margin, eps=eps, times=times),
    )


ROBOT_TERM_TYPES: dict[str, Callable[..., Term]] = {
    "position": position_term,
    "axis_alignment": axis_alignment_term,
    "relative_orientation": relative_orientation_term,
    "axis_dots": axis_dots_term,
    "point_contact": point_contact_term,
    "point_on_plane": point_on_plane_term,
    "fixed_dof": fixed_dof_term,
    "movement_direction": movement_direction_term,
    "joint_limits": joint_limits_term,
    "sphere_collision": sphere_collision_term,
}
"""The robot term types of recipes (``{type: NAME, ...}``), registered on import."""

for _kind, _factory in ROBOT_TERM_TYPES.items():
    register_term(_kind, _factory)
