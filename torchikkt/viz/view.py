"""What the viewer shows, gathered into one JSON-ready :class:`View`.

A view holds :class:`Track` objects (demos and plans: a trajectory, its scene, its
multipliers) and, for a robot, the robot's shapes; :func:`build_view` computes from them
the link poses per step, the end-effector traces, the scene's markers
(:func:`~torchikkt.viz.markers.scene_markers`), the steps where each constraint is active
and the multipliers over time. :meth:`View.to_dict` is what the exported page and the live
server read; arrays of poses are little-endian float32, base64-encoded.
"""

from __future__ import annotations

import base64
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..errors import ShapeError
from ..problem import Problem
from ..robot.recipe import RobotScene
from .geometry import Shape, robot_shapes
from .markers import Marker, scene_markers

__all__ = ["ACTIVE_TOL", "Track", "View", "build_view", "encode_f32"]

ACTIVE_TOL = 1e-6
"""An inequality row counts as active at a step where ``g > -ACTIVE_TOL`` or its multiplier
is above ``ACTIVE_TOL`` (equalities are active on all their steps)."""

TRACK_KINDS = ("demo", "plan")


def encode_f32(a: np.ndarray | torch.Tensor) -> str:
    """Base64 of the array as little-endian float32 (C order)."""
    arr = np.ascontiguousarray(np.asarray(a, dtype="<f4"))
    return base64.b64encode(arr.tobytes()).decode("ascii")


@dataclass
class Track:
    """One trajectory of the view.

    Attributes:
        name: its label (a demo name, ``"plan 0"``).
        kind: ``"demo"`` (drawn ghosted) or ``"plan"`` (drawn solid).
        x: ``(T+1, n)`` states.
        y: ``(p,)`` its scene.
        multipliers: constraint name -> ``(R, m)`` multipliers over that constraint's
            active steps (the layout of one scene of
            :attr:`~torchikkt.plan.PlanResult.multipliers`); may be empty.
    """

    name: str
    kind: str
    x: torch.Tensor
    y: torch.Tensor
    multipliers: Mapping[str, torch.Tensor] = field(default_factory=dict)


@dataclass
class View:
    """Everything the page draws (see :meth:`to_dict`).

    Attributes:
        title: the page title.
        horizon: ``T``.
        dt: seconds per step (None: unknown).
        tracks: the :class:`Track` objects.
        shapes: the robot's visual shapes (empty without a robot).
        links: links that carry shapes, in the order of ``link_poses``.
        link_poses: per track ``(T+1, L, 4, 4)``.
        ee: per track ``(T+1, 3)`` end-effector positions (None without one).
        markers: per track its :class:`Marker` objects.
        constraints: ``(name, "equality" | "inequality", steps)`` of the problem.
        active: per track, constraint name -> steps where it is active.
        state_names: one name per state coordinate.
    """

    title: str
    horizon: int
    dt: float | None
    tracks: list[Track]
    shapes: list[Shape]
    links: list[str]
    link_poses: list[np.ndarray]
    ee: list[np.ndarray] | None
    markers: list[list[Marker]]
    constraints: list[tuple[str, str, list[int]]]
    active: list[dict[str, list[int]]]
    state_names: list[str]

    def to_dict(self) -> dict[str, Any]:
        """The JSON the page reads: matrices column-major (three.js order), float32."""

        def cols(poses: np.ndarray) -> str:  # (..., 4, 4) row-major -> column-major flat
            return encode_f32(np.swapaxes(poses, -1, -2))

        shapes = []
        for s in self.shapes:
            d: dict[str, Any] = {
                "link": s.link,
                "kind": s.kind,
                "origin": np.asarray(s.origin, float).T.reshape(-1).tolist(),
                "size": list(s.size),
                "color": list(s.color),
            }
            if s.kind == "mesh":
                if s.vertices is None or s.faces is None:
                    raise ShapeError(f"link {s.link!r}: a mesh shape without vertices and faces")
                d["vertices"] = encode_f32(s.vertices)
                d["faces"] = base64.b64encode(
                    np.ascontiguousarray(s.faces, dtype="<u4").tobytes()
                ).decode("ascii")
                d["source"] = s.source
            shapes.append(d)
        tracks = []
        for k, tr in enumerate(self.tracks):
            multipliers = {}
            for c_name, lam in tr.multipliers.items():
                steps = next(s for n, _, s in self.constraints if n == c_name)
                multipliers[c_name] = {
                    "steps": steps,
                    "values": np.asarray(lam, dtype=float).reshape(len(steps), -1).tolist(),
                }
            tracks.append(
                {
                    "name": tr.name,
                    "kind": tr.kind,
                    "x": np.asarray(tr.x, dtype=float).tolist(),
                    "y": np.asarray(tr.y, dtype=float).tolist(),
                    "poses": cols(self.link_poses[k]) if self.links else None,
                    "ee": None if self.ee is None else np.asarray(self.ee[k]).tolist(),
                    "active": self.active[k],
                    "multipliers": multipliers,
                    "markers": [
                        {
                            "name": m.name,
                            "kind": m.kind,
                            "poses": cols(m.poses),
                            "size": m.size,
                            "color": list(m.color),
                            "term": m.term,
                            "role": m.role,
                            "steps": list(m.steps),
                        }
                        for m in self.markers[k]
                    ],
                }
            )
        return {
            "schema": "torchikkt.view",
            "version": 1,
            "title": self.title,
            "T": self.horizon,
            "dt": self.dt,
            "state_names": self.state_names,
            "links": self.links,
            "shapes": shapes,
            "constraints": [
                {"name": n, "type": kind, "steps": steps} for n, kind, steps in self.constraints
            ],
            "tracks": tracks,
        }


def _active(
    problem: Problem, x: torch.Tensor, y: torch.Tensor, multipliers: Mapping[str, torch.Tensor]
) -> dict[str, list[int]]:
    """Constraint name -> steps where it is active on one trajectory."""
    out: dict[str, list[int]] = {}
    if not problem.has_constraints:
        return out
    with torch.no_grad():
        cons = problem.evaluate_constraints(x[None], y[None], jacobian=False)
    for v in cons.equalities:
        out[v.term.name] = [int(s) for s in v.steps]
    for v in cons.inequalities:
        hit = v.values[0].amax(dim=-1) > -ACTIVE_TOL  # (R,)
        lam = multipliers.get(v.term.name)
        if lam is not None and lam.numel():
            hit = hit | (lam.reshape(hit.shape[0], -1).abs().amax(dim=-1) > ACTIVE_TOL)
        out[v.term.name] = [int(s) for s, h in zip(v.steps, hit) if bool(h)]
    return out


def build_view(
    tracks: Sequence[Track],
    *,
    context: RobotScene | None = None,
    problem: Problem | None = None,
    title: str = "torchikkt",
    dt: float | None = None,
    state_names: Sequence[str] | None = None,
) -> View:
    """Gather what the page draws.

    Args:
        tracks: demos and plans, all of one horizon and state size.
        context: the robot, state layout, named frames and end-effector point (a recipe's
            :class:`~torchikkt.robot.RobotScene`); None for a state without a robot.
        problem: the problem whose constraints and scene slices are drawn (None: none).
        title: the page title.
        dt: seconds per step.
        state_names: one name per state coordinate (default: the layout's, else ``x0..``).

    Raises:
        ShapeError: no tracks, tracks of different horizons or state sizes, a kind other
            than demo / plan, or a state that does not fit the robot or problem.
    """
    tracks = [
        Track(
            t.name,
            t.kind,
            torch.as_tensor(t.x, dtype=torch.float64).detach(),
            torch.as_tensor(t.y, dtype=torch.float64).detach().reshape(-1),
            {k: torch.as_tensor(v, dtype=torch.float64).detach() for k, v in t.multipliers.items()},
        )
        for t in tracks
    ]
    if not tracks:
        raise ShapeError("a view needs at least one demo or plan")
    shapes_seen = {tuple(t.x.shape) for t in tracks}
    if len(shapes_seen) != 1 or tracks[0].x.ndim != 2:
        raise ShapeError(f"the tracks of a view need one shape (T+1, n); got {sorted(shapes_seen)}")
    bad = [t.kind for t in tracks if t.kind not in TRACK_KINDS]
    if bad:
        raise ShapeError(f"track kinds are {TRACK_KINDS}, got {bad}")
    horizon, n = tracks[0].x.shape[0] - 1, tracks[0].x.shape[1]
    layout = context.layout if context is not None else None
    if layout is not None and layout.dim != n:
        raise ShapeError(
            f"the robot's state layout has n={layout.dim} ({layout.describe()}) but the "
            f"trajectories have n={n}"
        )
    if problem is not None and (problem.state_dim != n or problem.horizon != horizon):
        raise ShapeError(
            f"the problem is for T={problem.horizon}, n={problem.state_dim}; the "
            f"trajectories have T={horizon}, n={n}"
        )
    robot = context.robot if context is not None else None
    shapes = robot_shapes(robot) if robot is not None else []
    links = list(dict.fromkeys(s.link for s in shapes))
    link_poses: list[np.ndarray] = []
    ee: list[np.ndarray] | None = [] if context is not None and context.ee is not None else None
    markers: list[list[Marker]] = []
    active: list[dict[str, list[int]]] = []
    frames = dict(context.frames) if context is not None else {}
    with torch.no_grad():
        for t in tracks:
            if robot is not None and links and layout is not None:  # robot: from the layout
                q = layout.take(t.x, layout.robot_name)
                link_poses.append(robot.link_poses(q, links).numpy())
            if ee is not None and context is not None and context.ee is not None:
                frame, point = context.ee
                poses = torch.stack([frame.pose(xt, t.y) for xt in t.x])
                ee.append((poses[:, :3, :3] @ point.to(poses) + poses[:, :3, 3]).numpy())
            markers.append(scene_markers(problem, layout, frames, t.x, t.y))
            active.append(_active(problem, t.x, t.y, t.multipliers) if problem else {})
    constraints: list[tuple[str, str, list[int]]] = []
    if problem is not None:
        for kind, terms in (("equality", problem.equalities), ("inequality", problem.inequalities)):
            constraints += [(c.name, kind, [int(s) for s in c.steps(horizon)]) for c in terms]
    if state_names is None:
        state_names = layout.coordinate_names if layout is not None else None
    names = list(state_names) if state_names is not None else [f"x{i}" for i in range(n)]
    return View(
        title,
        horizon,
        dt,
        tracks,
        shapes,
        links,
        link_poses,
        ee,
        markers,
        constraints,
        active,
        names,
    )
