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
* ``"link_height"``: the height of every link origin in ``links`` along a world axis
  (:data:`HEIGHT_AXES`, default ``z``) minus an offset ``c``, for each ``c`` of
  ``heights``, no plane needed (one shared weight each), named
  ``height_<axis>_<link>_<cm>cm``: a demonstrator who keeps a part of the arm at a height
  in the world (the elbow up). As for the clearances, ``w_1 (z - c_1)² + w_2 (z - c_2)² =
  (w_1 + w_2) (z - c)² + const`` with ``c = (w_1 c_1 + w_2 c_2) / (w_1 + w_2)``, so two
  offsets span every height between them with nonnegative weights.
* ``"object_orientation"``: a tool axis (each of ``object_axes``, default the tool's x, y
  and z) aligned with a direction fixed in a moving object's frame (each of ``objects``,
  e.g. a door whose angle is a state entry): ``a·(R_o g) - 1`` for ``±g`` along the six
  axes of the icosahedron (:data:`ICOSAHEDRON`; 12 candidates per axis and object, shared
  weights), named ``align_<object>_<axis>_<k><+|->``. Those six directions form an
  equiangular tight frame (``Σ_k g_k g_kᵀ = 2 I``, the ``g_k g_kᵀ`` a basis of the
  symmetric 3×3 matrices), so for *every* unit direction ``d`` in the object's frame the
  teacher term ``(a·R_o d - 1)²`` is, up to a constant (``|a| = 1``), a nonnegative
  combination of the 12: an orientation kept relative to the object, in any direction,
  lies in the family's span (:func:`frame_weights` gives one such combination).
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
from .objects import FixedFrame, Frame, SceneSlice

__all__ = [
    "FAMILIES",
    "HEIGHTS",
    "HEIGHT_AXES",
    "ICOSAHEDRON",
    "OBJECT_AXES",
    "Candidate",
    "feature_library",
    "frame_weights",
    "jerk",
]

FAMILIES = (
    "smoothness",
    "orientation",
    "clearance",
    "link_clearance",
    "link_height",
    "object_orientation",
    "reach",
)
"""The candidate families of :func:`feature_library`, in the order it lists them."""

HEIGHT_AXES: dict[str, tuple[float, float, float]] = {"z": (0.0, 0.0, 1.0)}
"""Default world axes of the ``"link_height"`` candidates."""
HEIGHTS = (0.0, 1.5)
"""Default offsets (m) of the ``"link_height"`` candidates: every height from the world's
origin to 1.5 m above it is a nonnegative combination of the two."""
OBJECT_AXES: dict[str, tuple[float, float, float]] = {
    "x": (1.0, 0.0, 0.0),
    "y": (0.0, 1.0, 0.0),
    "z": (0.0, 0.0, 1.0),
}
"""Default tool axes of the ``"object_orientation"`` candidates."""
_PHI = (1.0 + 5.0**0.5) / 2.0
_RAW = ((0, 1, _PHI), (0, -1, _PHI), (1, _PHI, 0), (-1, _PHI, 0), (_PHI, 0, 1), (-_PHI, 0, 1))
ICOSAHEDRON: tuple[tuple[float, float, float], ...] = tuple(
    tuple(float(v) / (1.0 + _PHI**2) ** 0.5 for v in g)  # type: ignore[misc]
    for g in _RAW
)
"""The six axes of the icosahedron (unit vectors, pairwise ``|g_i·g_j| = 1/√5``): the
directions of the ``"object_orientation"`` family (each with both signs)."""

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


def frame_weights(direction: Sequence[float]) -> torch.Tensor:
    """Nonnegative weights of the 12 ``"object_orientation"`` candidates of one tool axis
    (in their order: ``g_0 +``, ``g_0 -``, ``g_1 +``, ...) whose weighted sum of squares
    equals ``(a·d - 1)²`` up to a constant, for every unit tool axis ``a``, ``(12,)``.

    With ``c_k = g_k·d`` (``d`` normalized): ``w_k^± = (s_k ± c_k / 2) / 2``,
    ``s_k = 5 c_k² / 4 + 1 / 20``. Their quadratic parts sum to ``d dᵀ + 0.6 I`` (the
    frame's ``Σ g_k g_kᵀ = 2 I`` and ``|g_i·g_j|² = 1/5``), their linear parts to ``d``,
    and ``s_k ≥ |c_k| / 2`` for every ``c_k``, so every weight is ≥ 0.

    Raises:
        ConfigError: ``direction`` is not 3 finite numbers of nonzero length.
    """
    d = torch.as_tensor(direction, dtype=torch.float64).reshape(-1)
    if d.numel() != 3 or not bool(torch.isfinite(d).all()) or float(d.norm()) == 0.0:
        raise ConfigError(f"frame_weights: direction must be a nonzero 3-vector, got {direction}")
    c = torch.tensor(ICOSAHEDRON, dtype=torch.float64) @ (d / d.norm())
    s = 1.25 * c**2 + 0.05
    return torch.stack([(s + 0.5 * c) / 2, (s - 0.5 * c) / 2], dim=1).reshape(12)


def _cm(value: float) -> str:
    return f"{round(100 * value):g}cm"


def _link_heights(
    links: Mapping[str, Frame],
    heights: Sequence[float],
    axes: Mapping[str, Sequence[float]],
) -> list[Candidate]:
    """The ``"link_height"`` family: ``n·p_link - c`` against the world (shared weights)."""
    out = []
    for axis_name, normal in axes.items():
        for link, frame in links.items():
            for c in heights:
                term = PointOnPlane(
                    f"height_{axis_name}_{link}_{_cm(c)}",
                    frame,
                    FixedFrame(),
                    normal=tuple(float(v) for v in normal),
                    offset=float(c),
                )
                out.append(Candidate(term, "shared", "link_height"))
    return out


def _object_orientations(
    tool: Frame, objects: Mapping[str, Frame], axes: Mapping[str, Sequence[float]]
) -> list[Candidate]:
    """The ``"object_orientation"`` family: a tool axis along ``±g_k`` in an object's frame."""
    out = []
    for obj, frame in objects.items():
        for axis_name, axis in axes.items():
            for k, g in enumerate(ICOSAHEDRON):
                for sign, mark in ((1.0, "+"), (-1.0, "-")):
                    term = AxisAlignment(
                        f"align_{obj}_{axis_name}_{k}{mark}",
                        tool,
                        axis=tuple(float(v) for v in axis),
                        direction=tuple(sign * v for v in g),
                        reference=frame,
                    )
                    out.append(Candidate(term, "shared", "object_orientation"))
    return out


def _clearances(
    tool: Frame,
    point: Sequence[float],
    planes: Mapping[str, Frame],
    links: Mapping[str, Frame],
    clearances: Sequence[float],
    families: Sequence[str],
) -> list[Candidate]:
    """The ``"clearance"`` and ``"link_clearance"`` families (per-step weights)."""
    out = []
    if "clearance" in families:
        for plane_name, plane in planes.items():
            for c in clearances:
                clear = PointOnPlane(
                    f"clear_{plane_name}_{_cm(c)}",
                    tool,
                    plane,
                    point=point,
                    plane_point=(0.0, 0.0, float(c)),
                )
                out.append(Candidate(clear, "direct", "clearance"))
    if "link_clearance" in families:
        for plane_name, plane in planes.items():
            for link, frame in links.items():
                for c in clearances:
                    clear = PointOnPlane(
                        f"clear_{plane_name}_{link}_{_cm(c)}",
                        frame,
                        plane,
                        plane_point=(0.0, 0.0, float(c)),
                    )
                    out.append(Candidate(clear, "direct", "link_clearance"))
    return out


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
    heights: Sequence[float] = HEIGHTS,
    height_axes: Mapping[str, Sequence[float]] | None = None,
    objects: Mapping[str, Frame] | None = None,
    object_axes: Mapping[str, Sequence[float]] | None = None,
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
        links: name -> frame of the links whose origins get clearance and height candidates
            (the ``"link_clearance"`` and ``"link_height"`` families; e.g. ``{k:
            layout.frame(k) for k in ("link_3", "link_4")}``). None: no such candidates.
        clearances: offsets of the clearance candidates (m).
        directions: name -> world direction of the orientation candidates (default
            :data:`DIRECTIONS`).
        heights: offsets of the link height candidates (m; default :data:`HEIGHTS`).
        height_axes: name -> world axis of the link height candidates (default
            :data:`HEIGHT_AXES`, the world's z).
        objects: name -> frame of a (moving) object whose frame the ``"object_orientation"``
            candidates are relative to (e.g. ``{"door": layout.frame("door")}``). None: no
            such candidates.
        object_axes: name -> tool axis (in the tool's frame) of those candidates (default
            :data:`OBJECT_AXES`, the tool's x, y and z).
        families: which families to include.

    Returns:
        the candidates, named ``velocity``, ``acceleration``, ``jerk``, ``axis_<dir>``,
        ``clear_<plane>_<cm>cm``, ``clear_<plane>_<link>_<cm>cm``,
        ``height_<axis>_<link>_<cm>cm``, ``align_<object>_<axis>_<k><+|->`` and ``reach``.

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
    out += _clearances(tool, point, planes or {}, links or {}, clearances, families)
    if "link_height" in families:
        out += _link_heights(links or {}, heights, height_axes or HEIGHT_AXES)
    if "object_orientation" in families:
        out += _object_orientations(tool, objects or {}, object_axes or OBJECT_AXES)
    if "reach" in families and target is not None:
        reach = Position("reach", tool, point=point, target=target, times=target_times)
        out.append(Candidate(reach, "shared", "reach"))
    return out
