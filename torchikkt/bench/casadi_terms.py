"""Term by term, the CasADi form of a planning problem: shared by every CasADi peer.

Each built-in :class:`~torchikkt.problem.Term` class has a translator here
(:data:`TRANSLATORS`) that writes its rows as CasADi ``SX`` from its definition, not from
torch; robot frames are built from the chain data :class:`~torchikkt.robot.Robot` parses
(:meth:`~torchikkt.robot.Robot.path_factors`), so the references share the URDF, not the
code. :func:`term_rows` lays a term out over the steps, :func:`split_bounds` turns the box
rows into variable bounds, :func:`squared_objective` writes the cost;
:func:`scene_parameters` and :func:`timed_solve` are the parameter vector and the solve
call of every reference (:class:`~torchikkt.bench.ipopt.IpoptReference`,
:class:`~torchikkt.bench.ocp.FatropReference`, :class:`~torchikkt.bench.ocp.HpipmReference`).

A term type without a translator (a user's :class:`~torchikkt.problem.Function`, or a
subclass that overrides ``window``) raises :class:`~torchikkt.errors.ConfigError`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import (
    Acceleration,
    Linear,
    StateTarget,
    Term,
    Velocity,
    resolve_times,
)
from ..robot.constraints import (
    JointLimits,
    MovementDirection,
    PointContact,
    PointOnPlane,
    SphereCollision,
)
from ..robot.features import AxisAlignment, Position, RelativeOrientation
from ..robot.objects import (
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
    Translation,
)

__all__ = [
    "TRANSLATORS",
    "bound_rows",
    "scene_parameters",
    "split_bounds",
    "squared_objective",
    "term_rows",
    "timed_solve",
]


# ------------------------------------------------------------------------------------------
# frames
# ------------------------------------------------------------------------------------------


class _Ctx:
    """Symbols of one window: ``xw`` (list of ``k+1`` states), ``y``, step ``t``."""

    def __init__(self, ca, xw: list, y, t: int) -> None:
        self.ca, self.xw, self.y, self.t = ca, xw, y, t
        self._fk: dict[tuple, Any] = {}

    def dm(self, a) -> Any:
        arr = a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)
        return self.ca.DM(np.asarray(arr, dtype=np.float64))

    def pick(self, v, idx) -> Any:
        return self.ca.vertcat(*[v[int(i)] for i in idx])

    def take(self, s: SceneSlice) -> Any:
        return self.y[s.start : s.stop]

    def link_pose(self, frame: LinkFrame, x) -> Any:
        key = (id(frame.robot), tuple(frame.indices), frame.link, id(x))
        if key not in self._fk:
            q = self.pick(x, frame.indices)
            pose = self.ca.DM.eye(4)
            for fac in frame.robot.path_factors(frame.link):
                theta = fac.offset if fac.joint is None else fac.mult * q[fac.joint] + fac.offset
                g = (
                    self.dm(fac.static)
                    + self.ca.sin(theta) * self.dm(fac.basis[0])
                    + self.ca.cos(theta) * self.dm(fac.basis[1])
                )
                if fac.kind == "prismatic":
                    g = g + theta * self.dm(fac.basis[2])
                pose = self.ca.mtimes(pose, g)
            self._fk[key] = pose
        return self._fk[key]

    def object_pose(self, obj: ObjectModel, dofs) -> Any:
        ca = self.ca
        base = self.dm(obj.frame)
        if obj.base_offset is not None:
            shift = ca.vertcat(self.take(obj.base_offset), 0.0)
            base = base + ca.horzcat(ca.DM.zeros(4, 3), shift)
        if isinstance(obj, PlanarBody):
            c, s = ca.cos(dofs[2]), ca.sin(dofs[2])
            local = ca.vertcat(
                ca.horzcat(c, -s, 0.0, dofs[0]),
                ca.horzcat(s, c, 0.0, dofs[1]),
                ca.horzcat(0.0, 0.0, 1.0, obj.height),
                ca.horzcat(0.0, 0.0, 0.0, 1.0),
            )
        elif isinstance(obj, Hinge):
            a = self.dm(obj.axis)
            k = ca.skew(a)
            rot = ca.DM.eye(3) + ca.sin(dofs[0]) * k + (1.0 - ca.cos(dofs[0])) * ca.mtimes(k, k)
            local = ca.vertcat(ca.horzcat(rot, ca.DM.zeros(3, 1)), ca.DM([[0, 0, 0, 1]]))
        elif isinstance(obj, Slide):
            pos = (dofs[0] + obj.offset) * self.dm(obj.axis)
            local = ca.vertcat(ca.horzcat(ca.DM.eye(3), pos), ca.DM([[0, 0, 0, 1]]))
        elif isinstance(obj, Translation):
            pos = ca.vertcat(dofs[0], dofs[1], dofs[2])
            local = ca.vertcat(ca.horzcat(ca.DM.eye(3), pos), ca.DM([[0, 0, 0, 1]]))
        else:
            raise ConfigError(
                f"the IPOPT reference has no CasADi form of object model "
                f"{type(obj).__name__!r}; supported: PlanarBody, Hinge, Slide, Translation"
            )
        return ca.mtimes(base, local)

    def pose(self, frame: Frame | None, x=None) -> Any:
        """World pose (4×4 SX) of a frame on state ``x`` (the window's newest by default)."""
        x = self.xw[0] if x is None else x
        if frame is None:
            return self.ca.DM.eye(4)
        if isinstance(frame, LinkFrame):
            return self.link_pose(frame, x)
        if isinstance(frame, FixedFrame):
            return self.dm(frame.matrix)
        if isinstance(frame, SceneFrame):
            return self.object_pose(frame.obj, self.take(frame.dofs))
        if isinstance(frame, ObjectFrame):
            return self.object_pose(frame.obj, x[frame.start : frame.start + frame.obj.dof])
        raise ConfigError(
            f"the IPOPT reference has no CasADi form of frame type {type(frame).__name__!r}"
        )

    def target(self, value) -> Any:
        if isinstance(value, SceneSlice):
            return self.take(value)
        return self.dm(value)


def _point(ctx: _Ctx, pose, local) -> Any:
    return ctx.ca.mtimes(pose[:3, :3], ctx.dm(local)) + pose[:3, 3]


def _express(ctx: _Ctx, pose, p) -> Any:
    return ctx.ca.mtimes(pose[:3, :3].T, p - pose[:3, 3])


def _select(ctx: _Ctx, v, indices) -> Any:
    return v if indices is None else ctx.pick(v, indices)


# ------------------------------------------------------------------------------------------
# term translators: f(term, ctx) -> SX column (m,)
# ------------------------------------------------------------------------------------------


def _velocity(term: Velocity, ctx: _Ctx):
    return _select(ctx, ctx.xw[1] - ctx.xw[0], term.indices)


def _acceleration(term: Acceleration, ctx: _Ctx):
    return _select(ctx, ctx.xw[2] - 2.0 * ctx.xw[1] + ctx.xw[0], term.indices)


def _state_target(term: StateTarget, ctx: _Ctx):
    goal = ctx.y[term.y_slice[0] : term.y_slice[1]] if term.y_slice else ctx.dm(term.target)
    return term.scale * (_select(ctx, ctx.xw[0], term.indices) - goal)


def _linear(term: Linear, ctx: _Ctx):
    return ctx.ca.mtimes(ctx.dm(term.C), ctx.ca.vertcat(*ctx.xw)) + ctx.dm(term.c)


def _position(term: Position, ctx: _Ctx):
    p = _point(ctx, ctx.pose(term.body), term.point)
    if term.relative_to is not None:
        p = _express(ctx, ctx.pose(term.relative_to), p)
    if term.coords is not None:
        p = ctx.pick(p, term.coords)
    if term.target is not None:
        p = p - ctx.target(term.target)
    return p


def _axis_alignment(term: AxisAlignment, ctx: _Ctx):
    a = ctx.ca.mtimes(ctx.pose(term.body)[:3, :3], ctx.dm(term.axis))
    d = ctx.target(term.direction)
    if term.reference is not None:
        d = ctx.ca.mtimes(ctx.pose(term.reference)[:3, :3], d)
    if term.mode == "dot":
        return ctx.ca.dot(a, d) - 1.0
    return ctx.ca.cross(a, d)


def _relative_orientation(term: RelativeOrientation, ctx: _Ctx):
    rot = ctx.pose(term.body)[:3, :3]
    if term.reference is not None:
        rot = ctx.ca.mtimes(ctx.pose(term.reference)[:3, :3].T, rot)
    diff = rot - ctx.dm(term.goal)
    return ctx.ca.reshape(diff.T, 9, 1)  # row-major, as torch's reshape(9)


def _point_contact(term: PointContact, ctx: _Ctx):
    fa, fb = term.frames
    d = _point(ctx, ctx.pose(fa), term.point_a) - _point(ctx, ctx.pose(fb), term.point_b)
    return d if term.coords is None else ctx.pick(d, term.coords)


def _point_on_plane(term: PointOnPlane, ctx: _Ctx):
    fb, fp = term.frames
    p = _express(ctx, ctx.pose(fp), _point(ctx, ctx.pose(fb), term.point))
    dist = ctx.ca.dot(ctx.dm(term.normal), p - ctx.dm(term.plane_point)) - term.offset
    return term.sign * dist


def _joint_limits(term: JointLimits, ctx: _Ctx):
    q = ctx.pick(ctx.xw[0], term.indices)
    return ctx.ca.vertcat(q - ctx.dm(term.upper), ctx.dm(term.lower) - q)


def _movement_direction(term: MovementDirection, ctx: _Ctx):
    ca = ctx.ca
    nrm = ctx.dm(term.normal)
    if term.frame is not None:
        nrm = ca.mtimes(ctx.pose(term.frame, ctx.xw[0])[:3, :3], nrm)
    k = len(term.indices)
    n = nrm[:k]
    move = ctx.pick(ctx.xw[1], term.indices) - ctx.pick(ctx.xw[0], term.indices)
    push = ca.dot(n, move)
    if term.lateral is None:
        return -push
    side = ca.dot(ca.vertcat(-n[1], n[0]), move)
    return ca.vertcat(-push, side - term.lateral * push, -side - term.lateral * push)


def _sphere_collision(term: SphereCollision, ctx: _Ctx):
    ca = ctx.ca
    centers, radii = [], []
    for s in term.spheres + term.obstacles:
        if s.scene is not None:
            centers.append(ctx.y[s.scene : s.scene + 3])
            radii.append(ctx.y[s.scene + 3])
        elif s.frame is not None:
            centers.append(_point(ctx, ctx.pose(s.frame), s._c))
            radii.append(s.radius)
        else:
            centers.append(ctx.dm(s._c))
            radii.append(s.radius)
    k = len(term.spheres)
    out = []
    for i in range(k):
        for j in range(k, len(centers)):
            diff = centers[i] - centers[j]
            dist = ca.sqrt(ca.dot(diff, diff) + term.eps**2)
            out.append(radii[i] + radii[j] + term.margin - dist)
    return ca.vertcat(*out)


TRANSLATORS: dict[type, Callable[[Any, _Ctx], Any]] = {
    Velocity: _velocity,
    Acceleration: _acceleration,
    StateTarget: _state_target,
    Linear: _linear,
    Position: _position,
    AxisAlignment: _axis_alignment,
    RelativeOrientation: _relative_orientation,
    PointContact: _point_contact,
    PointOnPlane: _point_on_plane,
    JointLimits: _joint_limits,
    MovementDirection: _movement_direction,
    SphereCollision: _sphere_collision,
}
"""CasADi translation of each built-in term type (subclasses that keep ``window`` use it)."""


def _translator(term: Term) -> Callable[[Any, _Ctx], Any]:
    for cls in type(term).__mro__:
        fn = TRANSLATORS.get(cls)
        if fn is not None:
            if term.window_owner is not getattr(cls, "window_owner", None):
                break  # a subclass with its own window function: its math is unknown here
            return fn
    raise ConfigError(
        f"term {term.name!r} ({type(term).__name__}) has no CasADi translation; the IPOPT "
        f"reference supports {sorted(c.__name__ for c in TRANSLATORS)}"
    )


# ------------------------------------------------------------------------------------------
# the NLP
# ------------------------------------------------------------------------------------------


def term_rows(ca, term: Term, horizon: int, state: Callable[[int, int], Any], y) -> dict:
    """Step ``t`` -> the CasADi rows of ``term`` at ``t``.

    ``state(i, t)`` is the symbol of ``x_i`` as seen from step ``t`` (the window is
    ``(x_{t-k}, …, x_t)``, clamped at ``x_0`` as in torch).
    """
    fn = _translator(term)
    out = {}
    for t in resolve_times(term.times, horizon).tolist():
        idx = [max(t - term.order + j, 0) for j in range(term.order + 1)]
        out[t] = fn(term, _Ctx(ca, [state(i, t) for i in idx], y, t))
    return out


def bound_rows(term: Term, n: int) -> list[tuple[int, float, float] | None] | None:
    """Which rows of an inequality term are a bound on one coordinate of ``x_t``.

    ``None`` where the term is no box (its rows stay general inequalities); else one entry
    per row: ``(coordinate, lower, upper)`` (one of them infinite) or ``None`` for a row
    that stays an inequality. :class:`~torchikkt.robot.JointLimits` rows are all bounds;
    a :class:`~torchikkt.problem.Linear` term of order 0 contributes each row with one
    nonzero entry (``a x_j + c ≤ 0``).
    """
    try:
        fn = _translator(term)
    except ConfigError:
        return None
    if fn is _joint_limits:
        jl: Any = term
        upper = [(j, -np.inf, float(u)) for j, u in zip(jl.indices, jl.upper.tolist())]
        lower = [(j, float(lo), np.inf) for j, lo in zip(jl.indices, jl.lower.tolist())]
        return [*upper, *lower]
    if fn is _linear and term.order == 0:
        lin: Any = term
        c_mat, c_vec = lin.C.detach().cpu().numpy(), lin.c.detach().cpu().numpy()
        out: list[tuple[int, float, float] | None] = []
        for row, c in zip(c_mat, c_vec):
            nz = np.flatnonzero(row)
            if nz.size != 1:
                out.append(None)
                continue
            j, a = int(nz[0]), float(row[nz[0]])
            out.append((j, -np.inf, -c / a) if a > 0 else (j, -c / a, np.inf))
        return out
    return None


def split_bounds(
    ca, problem: Problem, rows_of: Callable[[Term], dict]
) -> tuple[np.ndarray, np.ndarray, dict[int, list]]:
    """Box rows of the inequalities as bounds on ``x_{1:T}``, the other rows by step.

    Returns:
        ``lower (T, n)``, ``upper (T, n)`` and step -> list of the remaining inequality
        rows at that step (CasADi columns, in term order).
    """
    horizon, n = problem.horizon, problem.state_dim
    lower, upper = np.full((horizon, n), -np.inf), np.full((horizon, n), np.inf)
    kept: dict[int, list] = {t: [] for t in range(1, horizon + 1)}
    for term in problem.inequalities:
        boxes = bound_rows(term, n)
        for t, val in rows_of(term).items():
            if boxes is None:
                kept[t].append(val)
                continue
            rest = [r for r, box in enumerate(boxes) if box is None]
            for box in boxes:
                if box is not None:
                    j, lo, hi = box
                    lower[t - 1, j] = max(lower[t - 1, j], lo)
                    upper[t - 1, j] = min(upper[t - 1, j], hi)
            if rest:
                kept[t].append(ca.vertcat(*[val[r] for r in rest]))
    return lower, upper, kept


def squared_objective(ca, cost: SquaredFeatureCost, rows_of: Callable[[Term], dict]) -> Any:
    """``Σ_i Σ_t w_{i,t} ‖φ_i(x̃_t)‖²`` as CasADi (the cost's current weights)."""
    if not isinstance(cost, SquaredFeatureCost):
        raise ConfigError(
            f"the CasADi references need a SquaredFeatureCost, got {type(cost).__name__}"
        )
    with torch.no_grad():
        weights = [w.detach().cpu().numpy() for w in cost.feature_weights()]
    f = ca.SX(0.0)
    for term, w in zip(cost.features, weights):
        if w.ndim != 1:
            raise ConfigError(
                f"{term.name}: the CasADi references need one weight per step, got shape {w.shape}"
            )
        for val, wr in zip(rows_of(term).values(), w):
            f = f + float(wr) * ca.sumsqr(val)
    return f


# ------------------------------------------------------------------------------------------
# the parameters and the solve call of every reference
# ------------------------------------------------------------------------------------------


def scene_parameters(
    n: int, scene_dim: int, x0: torch.Tensor, y: torch.Tensor | None
) -> np.ndarray:
    """The parameter vector ``p = (x_0, y)`` of a scene, checked against the NLP's sizes.

    Raises:
        ConfigError: ``x0`` does not have ``n`` or ``y`` does not have ``scene_dim`` entries.
    """
    x0 = torch.as_tensor(x0, dtype=torch.float64).reshape(-1)
    yv = torch.zeros(0) if y is None else torch.as_tensor(y, dtype=torch.float64).reshape(-1)
    if x0.numel() != n or yv.numel() != scene_dim:
        raise ConfigError(
            f"expected x0 with {n} and y with {scene_dim} entries, got "
            f"{x0.numel()} and {yv.numel()}"
        )
    return np.concatenate([x0.cpu().numpy(), yv.cpu().numpy()])


def timed_solve(solver, **call) -> tuple[Any, dict[str, Any]]:
    """Call a CasADi solver once; its solution and the figures of a reference's ``solve``.

    Args:
        solver: an ``nlpsol``/``qpsol`` function.
        **call: its arguments (``x0``, ``p``, ``lbg``, ``ubg``, ``lbx``, ``ubx``).

    Returns:
        The solution dict and ``{objective, seconds, iterations, success, status}``
        (``seconds``: the wall time of the call).
    """
    start = time.perf_counter()
    sol = solver(**call)
    seconds = time.perf_counter() - start
    stats = solver.stats()
    return sol, {
        "objective": float(sol["f"]),
        "seconds": seconds,
        "iterations": int(stats.get("iter_count", -1)),
        "success": bool(stats.get("success", False)),
        "status": str(stats.get("return_status", "")),
    }
