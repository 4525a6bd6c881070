"""What the scene vector puts into the world: targets, contact points, planes, spheres, objects.

The robot problem's terms know which scene slices they read (a
:class:`~torchikkt.robot.Position` target ``y[a:b]`` relative to a frame, a
:class:`~torchikkt.robot.PointOnPlane` offset ``y[k]``, a
:class:`~torchikkt.robot.Sphere` read from ``y``) and the state layout knows its objects
(hinges, slides, planar bodies, free points). :func:`scene_markers` evaluates them on one
trajectory and scene into :class:`Marker` objects: a kind, a pose per step and the steps
where the term acts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch

from ..problem import Problem
from ..problem.terms import Scaled, StateTarget, Term
from ..robot.constraints import PointContact, PointOnPlane, SphereCollision
from ..robot.features import Position
from ..robot.objects import (
    AttachedHinge,
    Frame,
    Hinge,
    ObjectFrame,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
)

__all__ = ["MARKER_KINDS", "Marker", "scene_markers"]

MARKER_KINDS = ("point", "plane", "sphere", "axis", "frame", "hline", "vline")
"""``point``: a small ball; ``plane``: a square in the pose's xy plane; ``sphere``: a ball of
radius ``size``; ``axis``: a segment along the pose's z axis; ``frame``: a coordinate triad.
On a 2-D state (no robot): ``point`` at the pose's (x, y); ``hline`` / ``vline``: the line
``x1 = c`` / ``x0 = c`` with ``c`` the pose's y / x translation."""

_COLORS = {
    "feature": (0.15, 0.55, 0.95, 0.9),
    "equality": (0.9, 0.1, 0.1, 0.9),
    "inequality": (0.95, 0.65, 0.1, 0.6),
    "object": (0.35, 0.35, 0.4, 1.0),
    "scene": (0.1, 0.7, 0.3, 0.9),
}


@dataclass(frozen=True)
class Marker:
    """A thing of the scene to draw.

    Attributes:
        name: what it is (``"touch: contact point"``, ``"door: hinge axis"``).
        kind: one of :data:`MARKER_KINDS`.
        poses: ``(T+1, 4, 4)`` world pose per step (constant for fixed things).
        size: radius (point, sphere), half side (plane), length (axis, frame).
        color: RGBA.
        term: the term it belongs to (None for objects of the state and named frames).
        role: ``"feature"``, ``"equality"``, ``"inequality"``, ``"object"`` or ``"scene"``.
        steps: the steps where its term acts (all steps for objects).
    """

    name: str
    kind: str
    poses: np.ndarray
    size: float
    color: tuple[float, float, float, float]
    term: str | None
    role: str
    steps: tuple[int, ...]


def _marker(name, kind, poses: torch.Tensor, size, color, term, role, steps) -> Marker:
    poses = poses.detach().to(torch.float64).expand(-1, 4, 4)
    return Marker(name, kind, poses.numpy().copy(), float(size), color, term, role, steps)


def _unwrap(term: Term) -> Term:
    while isinstance(term, Scaled):
        term = term.term
    return term


def _poses(frame: Frame | None, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``(T+1, 4, 4)`` poses of ``frame`` (the world when None) along ``x (T+1, n)``."""
    if frame is None:
        return torch.eye(4, dtype=x.dtype).expand(x.shape[0], 4, 4)
    return torch.stack([frame.pose(xt, y) for xt in x])


def _at(poses: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """Poses translated to a local ``point (3,)`` (rotation kept)."""
    out = poses.clone()
    out[:, :3, 3] = poses[:, :3, :3] @ point.to(poses) + poses[:, :3, 3]
    return out


def _z_to(normal: torch.Tensor) -> torch.Tensor:
    """A rotation ``(3, 3)`` whose z axis is the unit ``normal``."""
    n = normal / normal.norm()
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype)
    if float(n[0].abs()) > 0.9:
        helper = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype)
    a = torch.linalg.cross(helper, n)
    a = a / a.norm()
    b = torch.linalg.cross(n, a)
    return torch.stack((a, b, n), dim=1)


def _planar_markers(term: Term, role: str, x, y, steps) -> list[Marker]:
    """A target of a 2-D state: a point (both coordinates) or a line (one of them)."""
    inner = _unwrap(term)
    if not isinstance(inner, StateTarget):
        return []
    goal = inner.target if inner.y_slice is None else y[inner.y_slice[0] : inner.y_slice[1]]
    if goal is None:  # never: StateTarget sets a target or a slice
        return []
    idx = [0, 1] if inner.indices is None else [int(i) % 2 for i in inner.indices]
    pose = torch.eye(4, dtype=x.dtype)
    if sorted(idx) == [0, 1] and len(idx) == 2:
        pose[idx, 3] = goal.to(x)
        kind, what = "point", "target"
    elif len(idx) == 1:
        pose[idx[0], 3] = goal.to(x)[0]
        kind, what = ("hline" if idx[0] == 1 else "vline"), "line"
    else:
        return []
    poses = pose.expand(x.shape[0], 4, 4)
    return [
        _marker(f"{term.name}: {what}", kind, poses, 0.0, _COLORS[role], term.name, role, steps)
    ]


def _term_markers(term: Term, role: str, x, y, horizon: int, planar: bool) -> list[Marker]:
    inner = _unwrap(term)
    steps = tuple(int(s) for s in term.steps(horizon))
    color = _COLORS[role]
    out: list[Marker] = []
    if planar:
        return _planar_markers(term, role, x, y, steps)
    if isinstance(inner, Position) and inner.coords is None:
        if inner.target is None and inner.relative_to is None:
            return out
        if isinstance(inner.target, SceneSlice):
            target = inner.target.take(y)
        elif inner.target is None:
            target = torch.zeros(3, dtype=x.dtype)
        else:
            target = inner.target.to(x)
        poses = _at(_poses(inner.relative_to, x, y), target)
        out.append(
            _marker(f"{term.name}: target", "point", poses, 0.02, color, term.name, role, steps)
        )
    elif isinstance(inner, PointContact):
        poses = _at(_poses(inner.frames[1], x, y), inner.point_b)
        out.append(
            _marker(
                f"{term.name}: contact point", "point", poses, 0.02, color, term.name, role, steps
            )
        )
    elif isinstance(inner, PointOnPlane):
        offset = inner.offset.take(y)[0] if isinstance(inner.offset, SceneSlice) else inner.offset
        local = torch.eye(4, dtype=x.dtype)
        local[:3, :3] = _z_to(inner.normal.to(x))
        local[:3, 3] = inner.plane_point.to(x) + float(offset) * inner.normal.to(x)
        poses = _poses(inner.frames[1], x, y) @ local
        out.append(
            _marker(f"{term.name}: plane", "plane", poses, 0.4, color, term.name, role, steps)
        )
    elif isinstance(inner, SphereCollision):
        for i, sp in enumerate(inner.obstacles):
            if sp.scene is not None:
                c, r = y[sp.scene : sp.scene + 3], float(y[sp.scene + 3])
                poses = _at(_poses(None, x, y), c)
            else:
                poses, r = _at(_poses(sp.frame, x, y), sp._c), float(sp.radius)
            name = f"{term.name}: obstacle {i}"
            out.append(_marker(name, "sphere", poses, r, color, term.name, role, steps))
    return out


def _frame_markers(name: str, frame: Frame, x, y, all_steps) -> list[Marker]:
    poses = _poses(frame, x, y)
    out = [_marker(name, "frame", poses, 0.12, _COLORS["object"], None, "object", all_steps)]
    obj = getattr(frame, "obj", None)
    if isinstance(frame, ObjectFrame) and isinstance(obj, (Hinge, Slide)):
        base = torch.stack([obj.base(y, xt) for xt in x])
        axis = torch.eye(4, dtype=x.dtype).repeat(x.shape[0], 1, 1)
        axis[:, :3, :3] = _z_to(obj.axis.to(x))
        what = "hinge axis" if isinstance(obj, Hinge) else "slide"
        out.append(
            _marker(
                f"{name}: {what}",
                "axis",
                base @ axis,
                0.8,
                _COLORS["object"],
                None,
                "object",
                all_steps,
            )
        )
    elif isinstance(frame, AttachedHinge):
        mount = _poses(frame.parent, x, y) @ frame.mount.to(x)
        axis = torch.eye(4, dtype=x.dtype).repeat(x.shape[0], 1, 1)
        axis[:, :3, :3] = _z_to(frame.axis.to(x))
        out.append(
            _marker(
                f"{name}: hinge axis",
                "axis",
                mount @ axis,
                0.3,
                _COLORS["object"],
                None,
                "object",
                all_steps,
            )
        )
    elif isinstance(frame, SceneFrame):
        # smaller than a term's point: a target read from the same slice of y stays seen
        out = [_marker(name, "point", poses, 0.012, _COLORS["scene"], None, "scene", all_steps)]
    return out


def scene_markers(
    problem: Problem | None,
    layout: StateLayout | None,
    frames: dict[str, Frame] | Iterable[tuple[str, Frame]],
    x: torch.Tensor,
    y: torch.Tensor,
) -> list[Marker]:
    """The markers of one trajectory and scene.

    Args:
        problem: its terms give targets, contact points, planes, obstacle spheres (None:
            none); without a layout and with a 2-D state, its state targets give points
            and lines.
        layout: its objects give a triad each, hinges and slides their axis (None: none).
        frames: named frames (a recipe's ``robot.frames``): a triad each, a point for a
            position read from ``y``; frames that are objects or links already drawn are
            skipped.
        x: ``(T+1, n)`` the trajectory.
        y: ``(p,)`` its scene.

    Returns:
        The markers, terms first (features, equalities, inequalities), then objects, then
        named frames.
    """
    x = torch.as_tensor(x, dtype=torch.float64)
    y = torch.as_tensor(y, dtype=torch.float64)
    horizon = x.shape[0] - 1
    planar = layout is None and x.shape[1] == 2
    all_steps = tuple(range(horizon + 1))
    out: list[Marker] = []
    with torch.no_grad():
        if problem is not None:
            for role, terms in (
                ("feature", problem.features),
                ("equality", problem.equalities),
                ("inequality", problem.inequalities),
            ):
                for term in terms:
                    out += _term_markers(term, role, x, y, horizon, planar)
        if layout is not None:
            for name in layout.objects:
                out += _frame_markers(name, layout.frame(name), x, y, all_steps)
        items = frames.items() if isinstance(frames, dict) else frames
        for name, frame in items:
            if isinstance(frame, (SceneFrame, AttachedHinge)):
                out += _frame_markers(name, frame, x, y, all_steps)
    return out
