"""A generic library of candidate features for a robot tool: what a cost may be made of.

When the demonstrator's cost is unknown, the features to learn weights for are too. This
module proposes a broad, documented set of candidates for one tool point of a robot; a
selection procedure (:func:`torchikkt.kkt.select_features`) then keeps the few that fit the
training demos. Every candidate is a built-in :class:`~torchikkt.problem.Term`, so the
planner, the exact fit and the CasADi reference all know it.

The families (:attr:`Candidate.family`):

* ``"smoothness"``: joint velocity, acceleration and jerk (finite differences of order 1,
  2, 3; one shared weight each).
* ``"orientation"``: the tool axis aligned with a world direction, ``a·d - 1``, for each
  of ``directions`` (one shared weight each).
* ``"clearance"``: the tool point's height above each scene plane minus an offset ``c``,
  for each ``c`` of ``clearances``, with one weight per step (``"direct"``). A sum of two
  of them with offsets ``c_1 < c < c_2`` equals a clearance of ``c`` up to a constant, so a
  few offsets span every hover height between them; per-step weights let the selection
  put a clearance on the steps where the demos keep it.
* ``"link_clearance"``: the same clearances for the origin of every other link frame given
  in ``links`` (e.g. the elbow's), named ``clear_<plane>_<link>_<cm>cm``: a demonstrator
  who keeps a part of the arm, not only the tool, away from a plane.
* ``"reach"``: the tool point at the scene's target on the target steps (shared).

Shapes follow the library: a candidate reads the state ``x_t (n,)`` of its window and the
scene ``y (p,)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch

from ..errors import ConfigError
from ..problem import Acceleration, Linear, Term, Velocity
from ..problem.terms import Times
from .constraints import PointOnPlane
from .features import AxisAlignment, Position
from .objects import Frame, SceneSlice

__all__ = ["FAMILIES", "Candidate", "feature_library", "jerk"]

FAMILIES = ("smoothness", "orientation", "clearance", "link_clearance", "reach")
"""The candidate families of :func:`feature_library`, in the order it lists them."""

DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "down": (0.0, 0.0, -1.0),
    "up": (0.0, 0.0, 1.0),
    "forward": (1.0, 0.0, 0.0),
    "side": (0.0, 1.0, 0.0),
}
"""Default world directions of the orientation candidates."""


@dataclass(frozen=True)
class Candidate:
    """One candidate feature.

    Attributes:
        term: the feature.
        weights: its weight map, ``"shared"`` (one weight) or ``"direct"`` (one per step).
        family: one of :data:`FAMILIES`.
    """

    term: Term
    weights: str
    family: str

    @property
    def name(self) -> str:
        return self.term.name


def jerk(n: int, name: str = "jerk", times: Times = "all") -> Linear:
    """Joint jerk ``x_t - 3 x_{t-1} + 3 x_{t-2} - x_{t-3}`` as a :class:`Linear` term."""
    eye = torch.eye(n, dtype=torch.float64)
    coefficients = (-1.0, 3.0, -3.0, 1.0)  # oldest state first
    return Linear(name, torch.cat([c * eye for c in coefficients], dim=1), order=3, times=times)


def feature_library(
    state_dim: int,
    tool: Frame,
    *,
    point: Sequence[float] = (0.0, 0.0, 0.0),
    axis: Sequence[float] = (0.0, 0.0, 1.0),
    target: SceneSlice | None = None,
    target_times: Times = "final",
    planes: Mapping[str, Frame] | None = None,
    links: Mapping[str, Frame] | None = None,
    clearances: Sequence[float] = (0.05, 0.15, 0.3),
    directions: Mapping[str, Sequence[float]] | None = None,
    families: Sequence[str] = FAMILIES,
) -> list[Candidate]:
    """Candidate features of one tool point (see the module docstring for the families).

    Args:
        state_dim: ``n``, the size of the state (robot joints, then object DoFs).
        tool: the frame that carries the tool (e.g. ``layout.frame("ee")``).
        point: ``(3,)`` tool point in that frame.
        axis: ``(3,)`` tool axis in that frame (for the orientation candidates).
        target: the scene entries ``y[a:a+3]`` of the reach target (None: no reach).
        target_times: steps of the reach candidate.
        planes: name -> frame of a scene plane (its z axis is the normal, e.g. a
            :class:`~torchikkt.robot.SceneFrame` sliding with the table height).
        links: name -> frame of the links whose origins get clearance candidates (the
            ``"link_clearance"`` family; e.g. ``{k: layout.frame(k) for k in ("link_3",
            "link_4")}``). None: no such candidates.
        clearances: offsets of the clearance candidates (m).
        directions: name -> world direction of the orientation candidates (default
            :data:`DIRECTIONS`).
        families: which families to include.

    Returns:
        the candidates, named ``velocity``, ``acceleration``, ``jerk``, ``axis_<dir>``,
        ``clear_<plane>_<cm>cm``, ``clear_<plane>_<link>_<cm>cm`` and ``reach``.

    Raises:
        ConfigError: an unknown family, a negative ``state_dim``, or an empty family list.
    """
    unknown = sorted(set(families) - set(FAMILIES))
    if unknown or not families:
        raise ConfigError(
            f"feature_library: families must be a non-empty subset of {FAMILIES}, got "
            f"{list(families)}"
        )
    if state_dim < 1:
        raise ConfigError(f"feature_library: state_dim must be ≥ 1, got {state_dim}")
    out: list[Candidate] = []
    if "smoothness" in families:
        out += [
            Candidate(Velocity("velocity"), "shared", "smoothness"),
            Candidate(Acceleration("acceleration", from_rest=True), "shared", "smoothness"),
            Candidate(jerk(state_dim), "shared", "smoothness"),
        ]
    if "orientation" in families:
        for name, d in (directions or DIRECTIONS).items():
            axis_term = AxisAlignment(f"axis_{name}", tool, axis=axis, direction=tuple(d))
            out.append(Candidate(axis_term, "shared", "orientation"))
    if "clearance" in families:
        for plane_name, plane in (planes or {}).items():
            for c in clearances:
                clear = PointOnPlane(
                    f"clear_{plane_name}_{round(100 * c):g}cm",
                    tool,
                    plane,
                    point=point,
                    plane_point=(0.0, 0.0, float(c)),
                )
                out.append(Candidate(clear, "direct", "clearance"))
    if "link_clearance" in families:
        for plane_name, plane in (planes or {}).items():
            for link, frame in (links or {}).items():
                for c in clearances:
                    clear = PointOnPlane(
                        f"clear_{plane_name}_{link}_{round(100 * c):g}cm",
                        frame,
                        plane,
                        plane_point=(0.0, 0.0, float(c)),
                    )
                    out.append(Candidate(clear, "direct", "link_clearance"))
    if "reach" in families and target is not None:
        reach = Position("reach", tool, point=point, target=target, times=target_times)
        out.append(Candidate(reach, "shared", "reach"))
    return out
