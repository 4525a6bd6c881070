"""Analytic first and second derivatives of frame poses, batched over windows.

The robot terms (:mod:`~torchikkt.robot.features`, :mod:`~torchikkt.robot.constraints`)
implement :meth:`~torchikkt.problem.Term.value_and_jacobian` and
:meth:`~torchikkt.problem.Term.window_hessian` with the quantities computed here instead
of ``torch.func`` through forward kinematics.

A frame whose pose depends on the state is a chain of *slots* (the moving joints on a
robot link's path, root first; the DoFs of an object). For slot ``s`` with angle (or
offset) ``θ_s``, the pose's derivative is the spatial twist ``(ω_s, v_s)`` in world
coordinates: a revolute slot with world axis ``z_s`` through the point ``o_s`` has
``ω_s = z_s``, ``v_s = o_s × z_s``; a prismatic one ``ω_s = 0``, ``v_s = z_s``. A world
point ``p`` and a world vector ``u`` attached to the frame then move as

.. math::

    \\partial p / \\partial θ_s = v_s + ω_s × p, \\qquad \\partial u / \\partial θ_s = ω_s × u,

(the geometric Jacobian), and, for slots ``a`` before (or equal to) ``b`` on the chain,

.. math::

    \\partial^2 p / \\partial θ_a \\partial θ_b = ω_a × \\partial p / \\partial θ_b

(moving ``θ_a`` rotates both ``ω_b`` and ``p - o_b``; Jacobi's identity turns the sum into
this one cross product), and the same for ``u``. So a weighted sum ``Σ_k g_k ∇² p_k`` is
``(g × ω_a) · ∂p/∂θ_b`` on ``a ≤ b``, mirrored. Slots map to state coordinates through a
constant matrix ``E`` (``θ_s = mult_s x[i_s] + offset_s``; several slots may read one
coordinate, e.g. mimic joints): ``J_x = J_θ E`` and ``H_x = Eᵀ H_θ E``.

All of it runs on ``N`` windows at once; the chain's prefix products are computed once per
link and window (one batched matmul per depth level), and shared by every point, vector
and derivative of the term.
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .objects import (
    FixedFrame,
    Frame,
    LinkFrame,
    ObjectFrame,
    ObjectModel,
    SceneFrame,
)
from .urdf import Robot


class Unsupported(Exception):
    """A frame (or term configuration) without an analytic form; callers fall back."""


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dim 1 with broadcasting: ``(N, 3, …) × (N, 3, …)``."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=1)


@dataclass
class FrameKin:
    """Pose and slot twists of one frame on ``N`` windows.

    Attributes:
        rot: ``(N, 3, 3)`` world rotation.
        origin: ``(N, 3)`` world position.
        w: ``(N, 3, S)`` angular part of each slot's twist (``S = 0``: constant frame).
        v: ``(N, 3, S)`` linear part (velocity of the point at the world origin).
        emap: ``(S, n)`` slots → state coordinates (``∂θ_s/∂x_i``).
    """

    rot: torch.Tensor
    origin: torch.Tensor
    w: torch.Tensor
    v: torch.Tensor
    emap: torch.Tensor

    def take(self, index: torch.Tensor) -> FrameKin:
        """The windows ``index (M,)`` of this one."""
        return FrameKin(
            self.rot[index], self.origin[index], self.w[index], self.v[index], self.emap
        )

    @property
    def moving(self) -> bool:
        return self.w.shape[-1] > 0

    def point(self, local: torch.Tensor) -> torch.Tensor:
        """World position ``(N, 3)`` of a local point ``(3,)`` or ``(N, 3)``."""
        local = local.to(self.rot)
        if local.ndim == 1:
            return self.rot @ local + self.origin
        return (self.rot @ local[..., None])[..., 0] + self.origin

    def dpoint(self, p: torch.Tensor) -> torch.Tensor:
        """``∂p/∂θ (N, 3, S)`` of a world point ``p (N, 3)`` attached to the frame."""
        return self.v + cross(self.w, p[:, :, None])

    def dvec(self, u: torch.Tensor) -> torch.Tensor:
        """``∂u/∂θ (N, 3, S)`` of a world vector ``u (N, 3)`` attached to the frame."""
        return cross(self.w, u[:, :, None])

    def to_x(self, d: torch.Tensor) -> torch.Tensor:
        """Slot derivatives ``(N, r, S)`` → state derivatives ``(N, r, n)``."""
        return d @ self.emap

    def point_jac(self, p: torch.Tensor) -> torch.Tensor:
        """``∂p/∂x (N, 3, n)`` of an attached world point ``p``."""
        return self.to_x(self.dpoint(p))

    def hess(self, d: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``Σ_k g_k ∇²_x u_k (N, n, n)`` of an attached point or vector ``u``.

        Args:
            d: ``∂u/∂θ (N, 3, S)`` (from :meth:`dpoint` or :meth:`dvec`).
            g: ``(N, 3)`` weights.
        """
        # A[a, b] = (g × ω_a) · ∂u/∂θ_b, the Hessian on a ≤ b (slots are in chain order)
        a = cross(g[:, :, None], self.w).transpose(1, 2) @ d  # (N, S, S)
        upper = torch.triu(a)
        h = upper + torch.triu(a, 1).transpose(1, 2)
        return self.emap.T @ h @ self.emap


# ------------------------------------------------------------------------------------------
# robot links
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _LinkPlan:
    src: torch.Tensor  # (L, P) joint index of each slot (0 where none)
    mult: torch.Tensor  # (L, P) ∂θ/∂q (0 for constant slots and padding)
    offset: torch.Tensor  # (L, P)
    static: torch.Tensor  # (L, P, 4, 4)
    basis: torch.Tensor  # (L, P, 3, 4, 4)
    axis: torch.Tensor  # (L, P, 3)
    revolute: torch.Tensor  # (L, P) 1.0 / 0.0
    prismatic: torch.Tensor  # (L, P)
    emap: torch.Tensor  # (L, P, n_joints)


_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _link_plan(robot: Robot, links: tuple[str, ...], dtype, device) -> _LinkPlan:
    cache = _PLANS.setdefault(robot, {})
    key = (links, dtype, device)
    got = cache.get(key)
    if got is not None:
        return got
    paths = [robot.path_factors(link) for link in links]
    width = max(len(p) for p in paths)
    count, nq = len(links), robot.n_joints
    src = np.zeros((count, width), dtype=np.int64)
    mult, offset = np.zeros((count, width)), np.zeros((count, width))
    static = np.tile(np.eye(4), (count, width, 1, 1))
    basis = np.zeros((count, width, 3, 4, 4))
    axis = np.zeros((count, width, 3))
    rev, pri = np.zeros((count, width)), np.zeros((count, width))
    emap = np.zeros((count, width, nq))
    for i, path in enumerate(paths):
        for k, f in enumerate(path):
            static[i, k], basis[i, k], axis[i, k] = f.static, f.basis, f.axis
            offset[i, k] = f.offset
            if f.joint is not None:
                src[i, k], mult[i, k] = f.joint, f.mult
                emap[i, k, f.joint] = f.mult
            rev[i, k] = f.kind == "revolute"
            pri[i, k] = f.kind == "prismatic"

    def t(a):
        return torch.as_tensor(a, dtype=dtype, device=device)

    plan = _LinkPlan(
        torch.as_tensor(src, device=device),
        t(mult),
        t(offset),
        t(static),
        t(basis),
        t(axis),
        t(rev),
        t(pri),
        t(emap),
    )
    cache[key] = plan
    return plan


def _link_factors(plan: _LinkPlan, q: torch.Tensor) -> torch.Tensor:
    """The chain's factor transforms ``(N, L, P, 4, 4)`` at joint vectors ``q (N, n_joints)``."""
    theta = q[:, plan.src] * plan.mult + plan.offset  # (N, L, P)
    sin, cos = torch.sin(theta), torch.cos(theta)
    return (
        plan.static
        + sin[..., None, None] * plan.basis[:, :, 0]
        + cos[..., None, None] * plan.basis[:, :, 1]
        + theta[..., None, None] * plan.basis[:, :, 2]
    )


def link_poses(robot: Robot, q: torch.Tensor, links: Sequence[str]) -> torch.Tensor:
    """World poses ``(N, L, 4, 4)`` of several links at joint vectors ``q (N, n_joints)``.

    The pose part of :func:`link_kinematics` alone (no twists): for value-only evaluations.
    """
    plan = _link_plan(robot, tuple(links), q.dtype, q.device)
    g = _link_factors(plan, q)
    pose = g[:, :, 0]
    for k in range(1, g.shape[2]):
        pose = pose @ g[:, :, k]
    return pose


def link_kinematics(
    robot: Robot, q: torch.Tensor, links: Sequence[str]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses and slot twists of several links of one robot, batched.

    Args:
        robot: the robot.
        q: ``(N, n_joints)`` joint vectors.
        links: link names.

    Returns:
        ``poses (N, L, 4, 4)``, ``w (N, L, 3, P)``, ``v (N, L, 3, P)`` and
        ``emap (L, P, n_joints)`` (``P``: the longest path's factor count).
    """
    plan = _link_plan(robot, tuple(links), q.dtype, q.device)
    g = _link_factors(plan, q)  # (N, L, P, 4, 4)
    prefix = [g[:, :, 0]]
    for k in range(1, g.shape[2]):
        prefix.append(prefix[-1] @ g[:, :, k])
    pre = torch.stack(prefix, dim=2)  # (N, L, P, 4, 4): pose after each factor
    # the joint axis is invariant under its own rotation, so R(after) a is the world axis
    z = (pre[..., :3, :3] @ plan.axis[..., None])[..., 0]  # (N, L, P, 3)
    o = pre[..., :3, 3]
    w = z * plan.revolute[..., None]
    v = torch.linalg.cross(o, w, dim=-1) + z * plan.prismatic[..., None]
    return pre[:, :, -1], w.transpose(-1, -2), v.transpose(-1, -2), plan.emap


# ------------------------------------------------------------------------------------------
# frames of a term
# ------------------------------------------------------------------------------------------


def _const(pose: torch.Tensor, n: int) -> FrameKin:
    b = pose.shape[0]
    empty = pose.new_zeros(b, 3, 0)
    return FrameKin(pose[:, :3, :3], pose[:, :3, 3], empty, empty, pose.new_zeros(0, n))


def _object_pose(obj: ObjectModel, dofs: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """World pose ``(N, 4, 4)`` of an object on ``N`` windows (``ObjectModel.local`` is batched)."""
    base = obj.frame.to(dofs).expand(dofs.shape[0], 4, 4)
    if obj.base_offset is not None:
        shift = torch.cat((obj.base_offset.take(y), torch.zeros_like(y[:, :1])), dim=1)
        base = base + torch.cat((base.new_zeros(dofs.shape[0], 4, 3), shift[:, :, None]), dim=2)
    return base @ obj.local(dofs)


def _object_kin(frame: ObjectFrame, x: torch.Tensor, y: torch.Tensor) -> FrameKin:
    obj, n = frame.obj, x.shape[1]
    axes = obj.dof_axes()
    if axes is None:
        raise Unsupported(type(obj).__name__)
    pose = _object_pose(obj, x[:, frame.start : frame.start + obj.dof], y)  # (N, 4, 4)
    rot_base = obj.frame[:3, :3].to(x)  # base_offset only shifts the base
    o = pose[:, :3, 3]
    idx = list(range(frame.start, frame.start + obj.dof))
    emap = x.new_zeros(obj.dof, n)
    emap[torch.arange(obj.dof), idx] = 1.0
    ws, vs = [], []
    for kind, axis in axes:
        z = (rot_base @ axis.to(x)).expand_as(o)
        if kind == "revolute":  # about an axis through the object's origin
            ws.append(z)
            vs.append(torch.cross(o, z, dim=1))
        else:
            ws.append(torch.zeros_like(o))
            vs.append(z)
    w, v = torch.stack(ws, dim=2), torch.stack(vs, dim=2)
    return FrameKin(pose[:, :3, :3], o, w, v, emap)


def frame_kinematics(
    frames: Sequence[Frame | None], x: torch.Tensor, y: torch.Tensor, *, twists: bool = True
) -> list[FrameKin | None]:
    """:class:`FrameKin` of several frames on ``N`` windows (one FK pass per robot).

    Args:
        frames: frames (None entries give None).
        x: ``(N, n)`` states.
        y: ``(N, p)`` scenes.
        twists: also the slot twists; False gives poses only (``w``, ``v`` with no slots,
            ``S = 0``, as for a constant frame: for values, not derivatives).

    Returns:
        One :class:`FrameKin` per frame.

    Raises:
        Unsupported: a frame type without an analytic form (the caller falls back to
            ``torch.func``).
    """
    n = x.shape[1]
    out: list[FrameKin | None] = [None] * len(frames)
    groups: dict[tuple, list[tuple[int, LinkFrame]]] = {}
    for i, f in enumerate(frames):
        if f is None:
            continue
        if isinstance(f, LinkFrame):
            groups.setdefault((id(f.robot), tuple(f.indices)), []).append((i, f))
        elif isinstance(f, FixedFrame):
            out[i] = _const(f.matrix.to(x).expand(x.shape[0], 4, 4), n)
        elif isinstance(f, SceneFrame):
            out[i] = _const(_object_pose(f.obj, f.dofs.take(y), y), n)
        elif isinstance(f, ObjectFrame) and not twists:
            pose = _object_pose(f.obj, x[:, f.start : f.start + f.obj.dof], y)
            out[i] = _const(pose, n)
        elif isinstance(f, ObjectFrame):
            out[i] = _object_kin(f, x, y)
        else:
            raise Unsupported(type(f).__name__)
    for members in groups.values():
        first = members[0][1]
        links = tuple(dict.fromkeys(f.link for _, f in members))
        if not twists:
            only = link_poses(first.robot, first.joints(x), links)
            for i, f in members:
                out[i] = _const(only[:, links.index(f.link)], n)
            continue
        poses, w, v, emap = link_kinematics(first.robot, first.joints(x), links)
        # joint columns → state columns
        to_state = x.new_zeros(first.robot.n_joints, n)
        to_state[torch.arange(first.robot.n_joints), first.indices] = 1.0
        for i, f in members:
            j = links.index(f.link)
            pose = poses[:, j]
            out[i] = FrameKin(pose[:, :3, :3], pose[:, :3, 3], w[:, j], v[:, j], emap[j] @ to_state)
    return out


def skew(u: torch.Tensor) -> torch.Tensor:
    """``(N, 3)`` → ``(N, 3, 3)`` cross-product matrices ``[u]×``."""
    z = torch.zeros_like(u[:, 0])
    return torch.stack(
        (
            torch.stack((z, -u[:, 2], u[:, 1]), -1),
            torch.stack((u[:, 2], z, -u[:, 0]), -1),
            torch.stack((-u[:, 1], u[:, 0], z), -1),
        ),
        dim=1,
    )
