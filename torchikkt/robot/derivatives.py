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

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ..errors import RobotModelError
from ..errors import UnsupportedAnalyticForm as Unsupported
from ..problem.reuse import (
    BoundedCache,
    LastInputMemo,
    PerObjectCache,
    made_in_transform,
    module_cache,
)
from ..problem.shared import SharedSource
from .objects import (
    FixedFrame,
    Frame,
    LinkFrame,
    ObjectFrame,
    ObjectModel,
    SceneFrame,
)
from .urdf import Robot


def cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dim 1 with broadcasting: ``(N, 3, …) × (N, 3, …)``."""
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
        identity: ``emap`` is the identity (the slots are the state coordinates in order):
            slot derivatives are state derivatives as they are.

    The world points of local points (:meth:`point`) and their derivatives (:meth:`dpoint`)
    are kept on the object: the terms that read one point of a frame (a reach and a
    contact of the same tool point, a term's Jacobian and Hessian) compute it once.
    """

    rot: torch.Tensor
    origin: torch.Tensor
    w: torch.Tensor
    v: torch.Tensor
    emap: torch.Tensor
    identity: bool = False
    derived: dict = field(default_factory=dict, repr=False, compare=False)

    def take(self, index: torch.Tensor) -> FrameKin:
        """The windows ``index (M,)`` of this one."""
        return FrameKin(
            self.rot[index],
            self.origin[index],
            self.w[index],
            self.v[index],
            self.emap,
            self.identity,
        )

    @property
    def moving(self) -> bool:
        return self.w.shape[-1] > 0

    def point(self, local: torch.Tensor) -> torch.Tensor:
        """World position ``(N, 3)`` of a local point ``(3,)`` or ``(N, 3)``."""
        key = None
        if local.ndim == 1 and not made_in_transform(local):  # kept by the point's values
            key = ("point", *local.tolist())
            got = self.derived.get(key)
            if got is not None:
                return got
        local = local.to(self.rot)
        if local.ndim == 1:  # R p + o in one batched product (the same sums as R @ p + o)
            column = local[:, None].expand(self.rot.shape[0], 3, 1)
            out = torch.baddbmm(self.origin[:, :, None], self.rot, column)[:, :, 0]
        else:
            out = torch.baddbmm(self.origin[:, :, None], self.rot, local[..., None])[:, :, 0]
        if key is not None:
            self.derived[key] = out
        return out

    def dpoint(self, p: torch.Tensor) -> torch.Tensor:
        """``∂p/∂θ (N, 3, S)`` of a world point ``p (N, 3)`` attached to the frame."""
        got = self.derived.get(("dpoint", id(p)))
        if got is not None and got[0] is p:  # (the same tensor object)
            return got[1]
        out = self.v + cross(self.w, p[:, :, None])
        self.derived[("dpoint", id(p))] = (p, out)
        return out

    def dvec(self, u: torch.Tensor) -> torch.Tensor:
        """``∂u/∂θ (N, 3, S)`` of a world vector ``u (N, 3)`` attached to the frame."""
        return cross(self.w, u[:, :, None])

    def to_x(self, d: torch.Tensor) -> torch.Tensor:
        """Slot derivatives ``(N, r, S)`` → state derivatives ``(N, r, n)``."""
        return d if self.identity else d @ self.emap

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
        a = torch.bmm(cross(g[:, :, None], self.w).transpose(1, 2), d)  # (N, S, S)
        # its upper triangle mirrored: A ∘ M + (A ∘ M)ᵀ with M 1 above the diagonal, ½ on it
        # and 0 below (exact: ½ a + ½ a = a, a + 0 = a)
        upper = a * _half_upper(a.shape[-1], a)
        h = upper + upper.transpose(1, 2)
        return h if self.identity else self.emap.T @ h @ self.emap


_HALF_UPPER = BoundedCache(16)
"""The masks of :func:`_half_upper` per ``(S, dtype, device)`` (module-level, bounded;
:func:`~torchikkt.problem.reuse.clear_caches` empties it)."""
module_cache(_HALF_UPPER)


def _half_upper(s: int, like: torch.Tensor) -> torch.Tensor:
    """``(S, S)``: 1 above the diagonal, ½ on it, 0 below (kept per size, dtype, device)."""
    key = (s, like.dtype, like.device)
    got = _HALF_UPPER.get(key)
    if isinstance(got, torch.Tensor):
        return got
    mask = torch.triu(torch.ones(s, s, dtype=like.dtype, device=like.device), 1)
    mask = mask + 0.5 * torch.eye(s, dtype=like.dtype, device=like.device)
    if not made_in_transform(mask):
        _HALF_UPPER.put(key, mask)
    return mask


# ------------------------------------------------------------------------------------------
# robot links
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _LinkPlan:
    """The constant data of one FK pass over ``L`` links (paths padded to ``P`` factors).

    Laid out factor-major (``(P, L, …)``) so that the prefix product is one ``bmm`` per depth
    level on contiguous ``(L N, 4, 4)`` batches. Only the first ``S`` slots can move (a
    path's constant tail and its padding come last); the twists are computed on those.
    """

    src: torch.Tensor  # (P L,) joint index of each slot (0 where none), factor-major
    mult: torch.Tensor | None  # (P, L, 1) ∂θ/∂q; None: θ = q[src] (no mimic joints)
    offset: torch.Tensor | None  # (P, L, 1)
    static: torch.Tensor  # (P, L, 1, 4, 4)
    sin: torch.Tensor  # (P, L, 1, 4, 4) the coefficient of sin θ
    cos: torch.Tensor  # (P, L, 1, 4, 4) the coefficient of cos θ
    lin: torch.Tensor | None  # (P, L, 1, 4, 4) the coefficient of θ; None: no prismatic slot
    slots: int  # S
    axis: torch.Tensor  # (S, L, 1, 1, 3) joint axes in the joint frames
    unit_axes: bool  # every moving axis is ±e_c: R a is exact in any summation order
    revolute: torch.Tensor | None  # (S, L, 1, 1) 1.0 / 0.0; None: every slot revolute
    prismatic: torch.Tensor | None  # (S, L, 1, 1); None: no prismatic slot
    emap: torch.Tensor  # (L, S, n_joints)
    to_state: dict = field(default_factory=dict, compare=False)  # see _state_map


LINK_PLANS = PerObjectCache(64)
"""The :class:`_LinkPlan` of a robot per ``(links, dtype, device)`` (module-level, at most 64
per robot, dropped with the robot; :func:`~torchikkt.problem.reuse.clear_caches` empties it)."""
module_cache(LINK_PLANS)


def _link_plan(robot: Robot, links: tuple[str, ...], dtype, device) -> _LinkPlan:
    cache = LINK_PLANS.of(robot)
    key = (links, dtype, device)
    got = cache.get(key)
    if got is not None:
        return got  # type: ignore[return-value]
    paths = [robot.path_factors(link) for link in links]
    width = max(len(p) for p in paths)
    slots = max(sum(f.kind != "fixed" for f in p) for p in paths)  # the moving ones lead
    count, nq = len(links), robot.n_joints
    src = np.zeros((width, count), dtype=np.int64)
    mult, offset = np.zeros((width, count)), np.zeros((width, count))
    static = np.tile(np.eye(4), (width, count, 1, 1))
    basis = np.zeros((width, count, 3, 4, 4))
    axis = np.zeros((width, count, 3))
    rev, pri = np.zeros((width, count)), np.zeros((width, count))
    emap = np.zeros((count, width, nq))
    for i, path in enumerate(paths):
        for k, f in enumerate(path):
            static[k, i], basis[k, i], axis[k, i] = f.static, f.basis, f.axis
            offset[k, i] = f.offset
            if f.joint is not None:
                src[k, i], mult[k, i] = f.joint, f.mult
                emap[i, k, f.joint] = f.mult
            rev[k, i] = f.kind == "revolute"
            pri[k, i] = f.kind == "prismatic"
    moving = np.any(basis != 0, axis=(2, 3, 4))  # (P, L)
    # the slots past S are constant for every link: their twists are zero
    if moving[slots:].any() or emap[:, slots:].any():  # never: the moving factors lead
        raise RobotModelError(f"{robot.name}: a moving joint factor after the fixed ones")
    plain = bool(np.all(mult[moving] == 1.0) and np.all(offset[moving] == 0.0))
    axes = np.abs(axis[:slots][moving[:slots]])
    unit = bool(np.all(np.sort(axes, -1) == np.array([0.0, 0.0, 1.0])))

    def t(a):
        return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype, device=device)

    any_pri = bool(pri.any())
    plan = _LinkPlan(
        torch.as_tensor(src.reshape(-1), device=device),
        None if plain else t(mult[..., None]),
        None if plain else t(offset[..., None]),
        t(static[:, :, None]),
        t(basis[:, :, None, 0]),
        t(basis[:, :, None, 1]),
        t(basis[:, :, None, 2]) if any_pri else None,
        slots,
        t(axis[:slots, :, None, None]),
        unit,
        None if bool(rev[:slots].all()) else t(rev[:slots, :, None, None]),
        t(pri[:slots, :, None, None]) if any_pri else None,
        t(emap[:, :slots]),
    )
    if not made_in_transform(plan.src, plan.static):  # one made in a torch.func transform
        cache.put(key, plan)  # is not kept
    return plan


def _link_factors(plan: _LinkPlan, q: torch.Tensor) -> torch.Tensor:
    """The chain's factor transforms ``(P, L N, 4, 4)`` at joint vectors ``q (N, n_joints)``."""
    width, count = plan.static.shape[:2]
    n = q.shape[0]
    theta = q.T.index_select(0, plan.src).view(width, count, n)  # (P, L, N)
    if plan.mult is not None and plan.offset is not None:  # both or neither (_link_plan)
        theta = theta * plan.mult + plan.offset
    coef = theta[..., None, None]
    g = plan.static + torch.sin(coef) * plan.sin + torch.cos(coef) * plan.cos
    if plan.lin is not None:
        g = g + coef * plan.lin
    return g.view(width, count * n, 4, 4)


def _chain(plan: _LinkPlan, q: torch.Tensor, twists: bool):
    """The prefix products ``(P, L N, 4, 4)`` (or the last one only, without ``twists``)."""
    factors = _link_factors(plan, q).unbind(0)
    pose = factors[0]
    prefix = [pose]
    for g in factors[1:]:
        pose = torch.bmm(pose, g)
        prefix.append(pose)
    return torch.stack(prefix[: plan.slots] + [pose]) if twists else pose


def _link_pass(plan: _LinkPlan, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses ``(L, N, 4, 4)`` and the slot twists ``w, v (S, L, N, 3)`` of one FK pass."""
    count, n, s = plan.static.shape[1], q.shape[0], plan.slots
    pre = _chain(plan, q, True).view(s + 1, count, n, 4, 4)
    rot = pre[:s, :, :, :3, :3]
    # the joint axis is invariant under its own rotation, so R(after) a is the world axis
    if plan.unit_axes:  # R a picks (±) one column: the product and sum are exact
        z = (rot * plan.axis).sum(-1)
    else:
        z = (rot @ plan.axis.transpose(-1, -2))[..., 0]
    o = pre[:s, :, :, :3, 3]
    w = z if plan.revolute is None else z * plan.revolute
    v = torch.linalg.cross(o, w, dim=-1)
    if plan.prismatic is not None:
        v = v + z * plan.prismatic
    return pre[s], w, v


def link_poses(robot: Robot, q: torch.Tensor, links: Sequence[str]) -> torch.Tensor:
    """World poses ``(N, L, 4, 4)`` of several links at joint vectors ``q (N, n_joints)``.

    The pose part of :func:`link_kinematics` alone (no twists): for value-only evaluations.
    """
    plan = _link_plan(robot, tuple(links), q.dtype, q.device)
    pose = _chain(plan, q, False).view(len(links), q.shape[0], 4, 4)
    return pose.transpose(0, 1)


def link_kinematics(
    robot: Robot, q: torch.Tensor, links: Sequence[str]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Poses and slot twists of several links of one robot, batched.

    Args:
        robot: the robot.
        q: ``(N, n_joints)`` joint vectors.
        links: link names.

    Returns:
        ``poses (N, L, 4, 4)``, ``w (N, L, 3, S)``, ``v (N, L, 3, S)`` and
        ``emap (L, S, n_joints)`` (``S``: the most moving joints on one of the paths).
    """
    plan = _link_plan(robot, tuple(links), q.dtype, q.device)
    poses, w, v = _link_pass(plan, q)
    return poses.transpose(0, 1), w.permute(2, 1, 3, 0), v.permute(2, 1, 3, 0), plan.emap


def _state_map(plan: _LinkPlan, indices: tuple[int, ...], n: int, like: torch.Tensor):
    """``emap`` of each link in state coordinates ``(L, S, n)`` and whether it is the identity
    (the slots are the state coordinates in order), cached on the plan."""
    key = (indices, n)
    got = plan.to_state.get(key)
    if got is None:
        to_state = torch.zeros(plan.emap.shape[2], n, dtype=like.dtype, device=like.device)
        to_state[torch.arange(len(indices)), list(indices)] = 1.0
        emap = plan.emap @ to_state
        eye = torch.eye(n, dtype=emap.dtype, device=emap.device)
        ident = [emap.shape[1] == n and bool(torch.equal(e, eye)) for e in emap]
        got = (emap, ident)
        if not made_in_transform(emap):  # one made inside a torch.func transform is not kept
            plan.to_state[key] = got
    return got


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


_SCENE_MEMOS = 4
"""The most row counts :func:`_scene_kin` keeps a scene frame's kinematics for."""


def _scene_kin(frame: SceneFrame, y: torch.Tensor, n: int) -> FrameKin:
    """The constant :class:`FrameKin` of a pose read from the scenes ``y (N, p)``.

    It depends on ``y`` alone, which a planner keeps for a whole call: inside an evaluation
    scope (:mod:`torchikkt.problem.reuse`) the last one is reused for equal ``y`` (the same
    object, so terms may key what they derive from it on its identity). One is kept per
    number of rows (at most :data:`_SCENE_MEMOS`): a planner's line search evaluates several
    step sizes at once between evaluations of one.
    """
    memos = frame.__dict__.setdefault("_kin_memos", {})
    memo = memos.get(y.shape[0])
    if memo is None:
        if len(memos) >= _SCENE_MEMOS:
            memos.pop(next(iter(memos)))
        memo = memos[y.shape[0]] = LastInputMemo()
    got = memo.get((y,))
    if isinstance(got, FrameKin) and got.origin.shape[1] == 3 and got.emap.shape[1] == n:
        return got
    kin = _const(_object_pose(frame.obj, frame.dofs.take(y), y), n)
    if not kin.rot.requires_grad:
        memo.put((y,), kin)
    return kin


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
            out[i] = _scene_kin(f, y, n)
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
        q = first.joints(x)
        plan = _link_plan(first.robot, links, q.dtype, q.device)
        if not twists:
            only = _chain(plan, q, False).view(len(links), q.shape[0], 4, 4)
            for i, f in members:
                out[i] = _const(only[links.index(f.link)], n)
            continue
        poses, w, v = _link_pass(plan, q)
        emap, ident = _state_map(plan, tuple(first.indices), n, x)
        for i, f in members:
            j = links.index(f.link)
            pose = poses[j]
            out[i] = FrameKin(
                pose[:, :3, :3],
                pose[:, :3, 3],
                w[:, j].permute(1, 2, 0),
                v[:, j].permute(1, 2, 0),
                emap[j],
                ident[j],
            )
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


class FrameSource(SharedSource):
    """The kinematics of frames as a pass shared by the robot terms
    (:mod:`torchikkt.problem.shared`): :func:`frame_kinematics` of the united frames of all
    terms on the union of their steps (one FK pass per robot), rows by :meth:`FrameKin.take`.
    """

    def compute(self, items, x, y, *, derivatives):
        return frame_kinematics(list(items), x, y, twists=derivatives)  # type: ignore[arg-type]

    def take(self, result, index):
        return result.take(index)  # type: ignore[attr-defined]


FRAME_SOURCE = FrameSource()
"""The one :class:`FrameSource`: terms share a pass when their sources are one object."""
