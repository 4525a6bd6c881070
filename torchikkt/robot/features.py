"""Task-space features (Sec. 3.4): positions and orientations of bodies.

Every class is a :class:`~torchikkt.problem.Term` of window order 0 active on
chosen ``times``, so it serves as a cost feature ``φ_t`` or, when the demos
agree on it, as an equality constraint (see :mod:`torchikkt.robot.design`).
Bodies are :class:`~torchikkt.robot.objects.Frame` objects: robot links,
objects of the state, fixed frames or poses read from ``y``.

Joint-space transition features are :class:`torchikkt.problem.Velocity` and
:class:`torchikkt.problem.Acceleration`; final object states (box pose, door
angle) are :class:`torchikkt.problem.StateTarget` on the object's slice.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import torch

from ..problem.reuse import LastInputMemo
from ..problem.terms import Term, Times
from .derivatives import FRAME_SOURCE, FrameKin, Unsupported, cross, frame_kinematics
from .objects import Frame, SceneSlice, frame_poses
from .urdf import RobotModelError


def as_vec3(v, what: str) -> torch.Tensor:
    """``v`` as a float64 tensor ``(3,)``.

    Raises:
        RobotModelError: ``v`` does not have 3 entries (the message names ``what``).
    """
    t = torch.as_tensor(v, dtype=torch.float64)
    if t.shape != (3,):
        raise RobotModelError(f"{what} must have 3 entries, got shape {tuple(t.shape)}")
    return t


def coord_subset(coords: Sequence[int] | None, name: str) -> list[int] | None:
    """The world coordinates a term keeps: a non-empty subset of ``0, 1, 2`` (None: all).

    Raises:
        RobotModelError: an entry outside ``0, 1, 2`` or an empty list (names the term).
    """
    if coords is None:
        return None
    out = [int(c) for c in coords]
    if not out or any(c not in (0, 1, 2) for c in out):
        raise RobotModelError(f"{name}: coords must be a non-empty subset of 0, 1, 2; got {out}")
    return out


def _target(target, dim: int, name: str) -> torch.Tensor | SceneSlice | None:
    """A fixed target tensor ``(dim,)``, a :class:`SceneSlice` of size ``dim`` or None."""
    if target is None:
        return None
    if isinstance(target, SceneSlice):
        if target.size != dim:
            raise RobotModelError(f"{name}: the target slice of y must have {dim} entries")
        return target
    t = torch.as_tensor(target, dtype=torch.float64)
    if t.shape != (dim,):
        raise RobotModelError(
            f"{name}: target must have shape ({dim},), got {tuple(t.shape)}; use "
            f"SceneSlice(start, stop) to read it from y"
        )
    return t


def _resolve(value, y: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    if isinstance(value, SceneSlice):
        return value.take(y)
    return value.to(like)


def point_in_world(pose: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
    """``R p + o`` for a pose ``(4, 4)`` and a local point ``(3,)``."""
    return pose[:3, :3] @ point + pose[:3, 3]


def express_in(pose: torch.Tensor, p_world: torch.Tensor) -> torch.Tensor:
    """Coordinates ``Rᵀ (p - o)`` of a world point in the frame ``pose (4, 4)``."""
    return pose[:3, :3].transpose(-1, -2) @ (p_world - pose[:3, 3])


class FrameTerm(Term):
    """Base class of the robot terms: a term reading the poses of some frames on one state
    (order 0), with the frames' analytic kinematics shared within an evaluation.

    Attributes:
        batched_values: whether the class implements :meth:`_value` (its values from the
            frames' poses, batched over windows), a capability stated in the subclass's body
            (default ``False``: :meth:`values` then returns None and the values come from the
            analytic Jacobian path or ``torch.func``).
        analytic: whether the class implements :meth:`_kin_jacobian` and
            :meth:`_kin_hessian` (its Jacobian and weighted Hessian from the frames'
            kinematics: :meth:`value_and_jacobian`, :meth:`window_hessian` and the planner's
            shared pass, :meth:`shared_pass`), a capability stated in the subclass's body
            (default ``False``: ``torch.func`` over :meth:`window`).

    A subclass that overrides :meth:`window` or one of the analytic forms without stating
    both capabilities in its own body gets ``False`` for both (an analytic form written for
    its parent's window never serves another window).
    """

    batched_values: ClassVar[bool] = False
    analytic: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__
        if any(name in own for name in _FORMS):
            if "batched_values" not in own:
                cls.batched_values = False
            if "analytic" not in own:
                cls.analytic = False

    def __init__(self, name, frames: Sequence[Frame | None], dim: int, times: Times):
        super().__init__(name, order=0, dim=dim, times=times)
        self.frames = [f for f in frames if f is not None]

    def output_dim(self, n: int) -> int:
        for f in self.frames:
            f.check(n)
        return super().output_dim(n)

    def _poses(self, x, y) -> list[torch.Tensor]:
        return frame_poses(self.frames, x, y)

    def _kin(
        self, xw: torch.Tensor, y: torch.Tensor, *, twists: bool = True
    ) -> list[FrameKin] | None:
        """Analytic poses (and, with ``twists``, pose derivatives) of ``self.frames`` on ``N``
        windows (None: unsupported)."""
        if xw.shape[0] == 0:
            return None
        x = xw[:, 0]
        # values + Jacobian, then the window Hessian, at one trajectory (or at some of its
        # scenes): one FK pass inside a planner's evaluation scope (torchikkt.problem.reuse)
        memo = self.__dict__.get("_kin_memo")
        if memo is None:
            memo = self._kin_memo = LastInputMemo()
        got = memo.get((x, y))
        if got is not None and (got[0] or not twists):  # type: ignore[index]
            return got[1]  # type: ignore[index]
        if got is None:  # the windows of some of the stored scenes (the ones still iterating)
            sub = memo.rows((x, y))
            if sub is not None and (sub[1][0] or not twists):  # type: ignore[index]
                return [k.take(sub[0]) for k in sub[1][1]]  # type: ignore[index]
        try:
            kins = frame_kinematics(self.frames, x, y, twists=twists)
        except Unsupported:
            return None
        if not any(k.rot.requires_grad or k.w.requires_grad for k in kins if k is not None):
            memo.put((x, y), (twists, kins))
        return kins  # type: ignore[return-value]

    def _value(self, kins: list[FrameKin], y: torch.Tensor) -> torch.Tensor | None:
        """Values ``(N, m)`` from the frames' poses (None: no batched form)."""
        return None

    def _kin_jacobian(
        self, kins: list[FrameKin], y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Values ``(N, m)`` and Jacobian ``(N, m, n)`` from the frames' kinematics."""
        raise NotImplementedError

    def _kin_hessian(
        self, kins: list[FrameKin], y: torch.Tensor, weights: torch.Tensor
    ) -> torch.Tensor | None:
        """``Σ_i w_i ∇² φ_i (N, n, n)`` from the frames' kinematics (None: no analytic form,
        e.g. a moving reference frame)."""
        return None

    def values(self, xw, y, t):
        if not self.batched_values:
            return None
        kins = self._kin(xw, y, twists=False)
        return None if kins is None else self._value(kins, y)

    def value_and_jacobian(self, xw, y, t):
        if not self.analytic:
            return None
        kins = self._kin(xw, y)
        if kins is None:
            return None
        values, jac = self._kin_jacobian(kins, y)
        return values, jac[:, :, None, :]

    def window_hessian(self, xw, y, t, weights):
        if not self.analytic:
            return self._fallback_hessian(xw, y, t, weights)
        kins = self._kin(xw, y)
        hess = None if kins is None else self._kin_hessian(kins, y, weights)
        return self._fallback_hessian(xw, y, t, weights) if hess is None else hess

    def _fallback_hessian(self, xw, y, t, weights) -> torch.Tensor:
        """The generic ``torch.func`` window Hessian (frames without an analytic form)."""
        return super().window_hessian(xw, y, t, weights)

    # --- the pass shared with other robot terms (torchikkt.problem.shared) ----------------

    def shared_pass(self):
        """``(FRAME_SOURCE, frames)`` for a class with both capabilities (``analytic`` and
        ``batched_values``), else None (the term evaluates on its own)."""
        if not (self.analytic and self.batched_values):
            return None
        return FRAME_SOURCE, tuple(self.frames)

    def from_shared(self, parts, x, y, *, jacobian):
        kins: list[FrameKin] = parts  # type: ignore[assignment]
        if jacobian:
            values, jac = self._kin_jacobian(kins, y)
        else:
            values, jac = self._value(kins, y), None
        if values is None:  # never: shared_pass asks for batched_values
            raise Unsupported(type(self).__name__)
        # the window Hessian asked next at these states (a constraint's, by the solver) reuses
        # them, as after value_and_jacobian
        if not any(k.rot.requires_grad or k.w.requires_grad for k in kins):
            memo = self.__dict__.get("_kin_memo")
            if memo is None:
                memo = self._kin_memo = LastInputMemo()
            memo.put((x, y), (jacobian, kins))
        return values, jac

    def hessian_from_shared(self, parts, y, weights):
        return self._kin_hessian(parts, y, weights)  # type: ignore[arg-type]


_FORMS = (
    "window",
    "_kin",
    "_value",
    "_kin_jacobian",
    "_kin_hessian",
    "values",
    "value_and_jacobian",
    "window_hessian",
    "from_shared",
    "hessian_from_shared",
)
"""The methods whose override in a subclass's body resets its capabilities (unless stated)."""


def spread_coords(weights: torch.Tensor, coords: list[int] | None) -> torch.Tensor:
    """Weights ``(N, m)`` on the coordinates ``coords`` (:func:`coord_subset`) → ``(N, 3)``
    (zero on the others; ``weights`` itself when ``coords`` is None)."""
    if coords is None:
        return weights
    g = weights.new_zeros(weights.shape[0], 3)
    return g.index_add(1, torch.tensor(coords, device=weights.device), weights)


class Position(FrameTerm):
    """Position of a point on a body, in the world or a reference frame, minus a target.

    .. math::

        φ = R_{ref}^T (T_{body} p - o_{ref})[coords] - target

    Args:
        name: term name.
        body: the :class:`Frame` of the body.
        point: ``(3,)`` point in the body frame (its origin by default).
        relative_to: reference :class:`Frame` (world when None), e.g. the box
            for "fingertip relative to the box".
        target: ``(len(coords),)`` fixed target in reference coordinates, a
            :class:`SceneSlice` of ``y``, or None (no offset).
        coords: which of x, y, z to keep (all by default).
        times: active steps.
    """

    batched_values = True
    analytic = True

    def __init__(
        self,
        name: str,
        body: Frame,
        point: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        relative_to: Frame | None = None,
        target=None,
        coords: Sequence[int] | None = None,
        times: Times = "all",
    ) -> None:
        self.coords = coord_subset(coords, name)
        dim = 3 if self.coords is None else len(self.coords)
        super().__init__(name, [body, relative_to], dim, times)
        self.body, self.relative_to = body, relative_to
        self.point = as_vec3(point, f"{name}: point")
        self.target = _target(target, dim, name)

    def window(self, xw, y, t):
        x = xw[0]
        poses = self._poses(x, y)
        p = point_in_world(poses[0], self.point.to(x))
        if self.relative_to is not None:
            p = express_in(poses[1], p)
        if self.coords is not None:
            p = p[self.coords]
        if self.target is not None:
            p = p - _resolve(self.target, y, x)
        return p

    def _value(self, kins, y):
        return self._from_world(kins[0].point(self.point), kins, y)

    def _from_world(self, p, kins, y):
        """The value from the body point in the world ``p (N, 3)``: seen from
        ``relative_to``, the chosen coordinates, minus the target."""
        if self.relative_to is not None:
            kr = kins[1]
            p = torch.bmm(kr.rot.transpose(1, 2), (p - kr.origin)[..., None])[..., 0]
        if self.coords is not None:
            p = p[:, self.coords]
        if self.target is not None:
            p = p - _resolve(self.target, y, p)
        return p

    def _kin_jacobian(self, kins, y):
        kb = kins[0]
        p = kb.point(self.point)
        jac = kb.point_jac(p)  # (N, 3, n)
        if self.relative_to is not None:
            # d(R_rᵀ (p - o_r)) = R_rᵀ (dp - (v_r + ω_r × p)): p seen from a moving frame
            kr = kins[1]
            jac = torch.bmm(kr.rot.transpose(1, 2), jac - kr.point_jac(p))
        if self.coords is not None:
            jac = jac[:, self.coords]
        return self._from_world(p, kins, y), jac

    def _kin_hessian(self, kins, y, weights):
        if self.relative_to is not None and kins[1].moving:
            return None
        kb = kins[0]
        g = spread_coords(weights, self.coords)
        if self.relative_to is not None:  # Σ w · R_rᵀ p = (R_r w) · p
            g = torch.bmm(kins[1].rot, g[..., None])[..., 0]
        return kb.hess(kb.dpoint(kb.point(self.point)), g)


class AxisAlignment(FrameTerm):
    """Alignment of a body axis with a direction.

    With ``a`` the body axis and ``d`` the direction, both in the world:
    ``mode="dot"`` gives ``a·d - 1`` (zero when aligned; one entry),
    ``mode="cross"`` gives ``a × d`` (zero when parallel; three entries).

    Args:
        name: term name.
        body: the :class:`Frame` of the body.
        axis: ``(3,)`` axis in the body frame.
        direction: ``(3,)`` unit direction, or a :class:`SceneSlice` of 3 entries of
            ``y``; in the reference frame's coordinates when ``reference`` is given.
        reference: a :class:`Frame` whose rotation maps ``direction`` to the world
            (so "gripper x along the handle's y" is ``axis=(1,0,0)``,
            ``direction=(0,1,0)``, ``reference=handle``).
        mode: ``"dot"`` or ``"cross"``.
        times: active steps.
    """

    batched_values = True
    analytic = True

    def __init__(
        self,
        name: str,
        body: Frame,
        axis: Sequence[float] = (0.0, 0.0, 1.0),
        direction=(0.0, 0.0, 1.0),
        *,
        reference: Frame | None = None,
        mode: str = "dot",
        times: Times = "all",
    ) -> None:
        if mode not in ("dot", "cross"):
            raise RobotModelError(f"{name}: mode must be 'dot' or 'cross', got {mode!r}")
        super().__init__(name, [body, reference], 1 if mode == "dot" else 3, times)
        self.body, self.reference, self.mode = body, reference, mode
        self.axis = as_vec3(axis, f"{name}: axis")
        self.direction = _target(direction, 3, name)

    def window(self, xw, y, t):
        x = xw[0]
        poses = self._poses(x, y)
        a = poses[0][:3, :3] @ self.axis.to(x)
        d = _resolve(self.direction, y, x)
        if self.reference is not None:
            d = poses[1][:3, :3] @ d
        if self.mode == "dot":
            return (a @ d - 1.0).reshape(1)
        return torch.linalg.cross(a, d)

    def _axes(self, kins, y):
        """The body axis ``a`` and the direction ``d`` in the world, ``(N, 3)`` each."""
        a = kins[0].rot @ self.axis.to(kins[0].rot)
        d = _resolve(self.direction, y, a).expand_as(a)
        if self.reference is not None:
            d = torch.bmm(kins[1].rot, d[..., None])[..., 0]
        return a, d

    def _of(self, a, d):
        """The value from the two world vectors."""
        if self.mode == "dot":
            return (a * d).sum(1, keepdim=True) - 1.0
        return torch.linalg.cross(a, d, dim=1)

    def _value(self, kins, y):
        return self._of(*self._axes(kins, y))

    def _parts(self, kins, y):
        a, d = self._axes(kins, y)
        kb = kins[0]
        da = kb.to_x(kb.dvec(a))
        if self.reference is not None:
            kr = kins[1]
            dd = kr.to_x(kr.dvec(d))
        else:
            dd = torch.zeros_like(da)
        return a, da, d, dd

    def _kin_jacobian(self, kins, y):
        a, da, d, dd = self._parts(kins, y)
        if self.mode == "dot":
            jac = (d[:, :, None] * da).sum(1, keepdim=True) + (a[:, :, None] * dd).sum(
                1, keepdim=True
            )
        else:
            jac = cross(da, d[:, :, None]) + cross(a[:, :, None], dd)
        return self._of(a, d), jac

    def _kin_hessian(self, kins, y, weights):
        if self.reference is not None and kins[1].moving:
            return self._moving_reference_hessian(kins, y, weights)
        kb = kins[0]
        a, d = self._axes(kins, y)
        # dot: Σ w (a·d) = a · (w d); cross: w · (a × d) = a · (d × w)
        g = weights[:, :1] * d if self.mode == "dot" else torch.linalg.cross(d, weights, dim=1)
        return kb.hess(kb.dvec(a), g)

    def _moving_reference_hessian(self, kins, y, weights):
        """``w ∇²(a·d)`` with both vectors moving (``mode="dot"``; None for ``"cross"``): the
        product rule, ``(∇²a)·(w d) + (∇²d)·(w a) + w (∇aᵀ ∇d + ∇dᵀ ∇a)`` (a tool axis
        against a door whose angle is in the state)."""
        if self.mode != "dot":
            return None
        kb, kr = kins[0], kins[1]
        a, d = self._axes(kins, y)
        w = weights[:, :1]
        da, dd = kb.dvec(a), kr.dvec(d)
        h = kb.hess(da, w * d) + kr.hess(dd, w * a)
        mixed = kb.to_x(da).transpose(1, 2) @ kr.to_x(dd)
        return h + w[:, :, None] * (mixed + mixed.transpose(1, 2))


class RelativeOrientation(FrameTerm):
    """Orientation of a body relative to a reference, compared to a goal rotation.

    .. math::

        φ = \\operatorname{vec}(R_{ref}^T R_{body} - R_{goal})

    nine entries, smooth everywhere (unlike angle-axis errors).

    Args:
        name: term name.
        body: the :class:`Frame` of the body.
        reference: the reference :class:`Frame` (world when None), e.g. a
            :class:`~torchikkt.robot.objects.SceneFrame` holding the target box pose.
        goal: ``(3, 3)`` goal rotation (identity when None).
        times: active steps.
    """

    batched_values = True
    analytic = True

    def __init__(
        self,
        name: str,
        body: Frame,
        reference: Frame | None = None,
        *,
        goal=None,
        times: Times = "all",
    ) -> None:
        super().__init__(name, [body, reference], 9, times)
        self.body, self.reference = body, reference
        g = torch.eye(3, dtype=torch.float64) if goal is None else torch.as_tensor(goal).double()
        if g.shape != (3, 3):
            raise RobotModelError(f"{name}: goal must be a (3, 3) rotation, got {tuple(g.shape)}")
        self.goal = g

    def window(self, xw, y, t):
        x = xw[0]
        poses = self._poses(x, y)
        rot = poses[0][:3, :3]
        if self.reference is not None:
            rot = poses[1][:3, :3].transpose(-1, -2) @ rot
        return (rot - self.goal.to(x)).reshape(9)

    def _value(self, kins, y):
        rot = kins[0].rot
        if self.reference is not None:
            rot = torch.bmm(kins[1].rot.transpose(1, 2), rot)
        return self._of(rot)

    def _of(self, rot):
        """The value ``(N, 9)`` from the (relative) rotation ``(N, 3, 3)``."""
        return (rot - self.goal.to(rot)).reshape(rot.shape[0], 9)

    def _kin_jacobian(self, kins, y):
        kb = kins[0]
        omega = kb.to_x(kb.w)  # (N, 3, n): ∂R_b/∂x_i = [ω_i]× R_b
        ref = None
        if self.reference is not None:
            kr = kins[1]
            ref = kr.rot
            omega = omega - kr.to_x(kr.w)  # ∂(R_rᵀ R_b) = R_rᵀ [ω_b - ω_r]× R_b
        # [row, col, i] = (ω_i × R_b[:, col])_row
        drot = cross(omega[:, :, None, :], kb.rot[:, :, :, None])
        rot = kb.rot
        if ref is not None:
            drot = torch.einsum("nji,njcx->nicx", ref, drot)
            rot = torch.bmm(ref.transpose(1, 2), rot)
        return self._of(rot), drot.reshape(drot.shape[0], 9, -1)

    def _kin_hessian(self, kins, y, weights):
        if self.reference is not None and kins[1].moving:
            return None
        kb = kins[0]
        w = weights.reshape(-1, 3, 3)  # [row, col]
        # Σ_{i,c} w_ic (R_rᵀ R_b)_ic = Σ_c (R_r w[:, c]) · R_b[:, c]: column c is attached
        g = w if self.reference is None else kins[1].rot @ w
        return sum(kb.hess(kb.dvec(kb.rot[:, :, c]), g[:, :, c]) for c in range(3))


class AxisDots(Term):
    """Dot products ``(R_body a_i) · (R_ref d_i)`` of body axes with reference axes.

    Zero when each pair is perpendicular, with a full-rank Jacobian there, so it serves as
    an orientation contact (equality) where :class:`~torchikkt.robot.AxisAlignment`'s
    ``a·d - 1`` would have a vanishing gradient at the solution.

    Args:
        name: term name.
        body: the :class:`~torchikkt.robot.Frame` of the body.
        reference: the reference :class:`~torchikkt.robot.Frame`.
        pairs: ``(body axis (3,), reference axis (3,))`` per output entry.
        times: active steps.
    """

    def __init__(self, name: str, body: Frame, reference: Frame, pairs, *, times: Times = "all"):
        super().__init__(name, order=0, dim=len(pairs), times=times)
        self.frames = [body, reference]
        self.a = torch.tensor([p[0] for p in pairs], dtype=torch.float64)
        self.d = torch.tensor([p[1] for p in pairs], dtype=torch.float64)

    def output_dim(self, n: int) -> int:
        for f in self.frames:
            f.check(n)
        return super().output_dim(n)

    def window(self, xw, y, t):
        pb, pr = frame_poses(self.frames, xw[0], y)
        a = self.a.to(xw) @ pb[:3, :3].transpose(0, 1)  # (k, 3) body axes in the world
        d = self.d.to(xw) @ pr[:3, :3].transpose(0, 1)
        return (a * d).sum(-1)
