"""The kinematic tree of a robot and its torch.func-compatible forward kinematics.

:class:`KinematicTree` holds the joints of a tree of links (what :class:`~torchikkt.robot.Robot`
reads from a URDF) and evaluates the poses of its links. It is our own pure-torch code, not
pytorch-kinematics' FK, because the chain's FK writes in place into a preallocated tensor,
which ``torch.func.vmap`` rejects, and its default backward is a custom autograd function
that ``torch.func.jacrev`` cannot trace.

How FK is computed. The pose of a link is a product along its path from the
root, ``T = G_1 G_2 … G_k F`` with one factor per moving joint and a constant
tail ``F`` (the fixed joints below the last moving one). A moving joint's factor
folds in the fixed joints above it, ``G_j = L_j M_j(q_j)`` with ``L_j`` the
product of those fixed origins and the joint origin. Rodrigues' formula makes
``M_j`` affine in ``(sin q, 1 - cos q, q)``:

.. math::

    M_j = I + \\sin q\\, K + (1 - \\cos q) K^2 + q\\, P,

with ``K`` the skew matrix of a revolute axis (zero for a prismatic joint) and
``P`` the translation generator of a prismatic axis (zero for a revolute one).
So all factors of all requested links come from one small tensor expression,
and each path product is a pairwise (tree) reduction of ``log2(k)`` batched
matmuls. That keeps the number of torch ops — what dominates under
``vmap``/``jacrev`` — small: it grows only with the logarithm of the path length.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import RobotModelError
from ..problem.reuse import made_in_transform


@dataclass(frozen=True)
class URDFJoint:
    """A joint of a :class:`KinematicTree` (what :class:`~torchikkt.robot.Robot` reads from a URDF).

    Attributes:
        name: the joint's name.
        kind: ``"revolute"`` (a continuous joint too), ``"prismatic"`` or ``"fixed"``.
        parent: the parent link.
        child: the child link.
        origin: ``(4, 4)`` the joint frame in the parent link's frame.
        axis: ``(3,)`` unit axis in the joint frame.
        mimic: ``(leader joint, multiplier, offset)`` for a mimic joint, else None.
    """

    name: str
    kind: str  # "revolute" | "prismatic" | "fixed"
    parent: str
    child: str
    origin: np.ndarray  # (4, 4)
    axis: np.ndarray  # (3,) unit
    mimic: tuple[str, float, float] | None  # (joint, multiplier, offset)


@dataclass(frozen=True)
class _Plan:
    """Constants of the FK of one tuple of ``L`` links, one slot per path factor.

    Slot ``(l, k)`` holds factor ``k`` of link ``l``'s path (padded with identity
    factors to a power of two ``P``), flattened to ``S = L·P`` slots. A factor is
    ``static + sin q · basis[0] + cos q · basis[1] (+ q · basis[2])``: with
    ``1 - cos q`` folded into ``static``.
    """

    src: np.ndarray  # (S,) joint index read by each slot
    mult: np.ndarray | None  # (S,) mimic multipliers (None: no mimic joints)
    offset: np.ndarray | None  # (S,) mimic offsets
    static: np.ndarray  # (S, 4, 4)
    basis: np.ndarray  # (S, K, 4, 4), K = 2 (revolute only) or 3 (with prismatic)
    width: int  # P


@dataclass(frozen=True)
class ChainFactor:
    """One factor of a link's FK product (see :meth:`Robot.path_factors`).

    Attributes:
        joint: index in ``q`` of the joint that drives it (None: constant, or a mimic of a
            non-actuated joint).
        mult: ``θ = mult · q[joint] + offset`` (1 and 0 except for mimic joints).
        offset: see ``mult``.
        static: ``(4, 4)`` constant part (with ``1 - cos θ`` folded in).
        basis: ``(3, 4, 4)`` coefficients of ``sin θ``, ``cos θ`` and ``θ``.
        kind: ``"revolute"``, ``"prismatic"`` or ``"fixed"``.
        axis: ``(3,)`` unit joint axis in the joint's frame (zeros for ``"fixed"``).
    """

    joint: int | None
    mult: float
    offset: float
    static: np.ndarray
    basis: np.ndarray
    kind: str
    axis: np.ndarray


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def joint_motion(joint: URDFJoint, q: float) -> np.ndarray:
    """``(4, 4)`` motion of a revolute or prismatic joint at position ``q``."""
    m = np.eye(4)
    if joint.kind == "revolute":
        k = _skew(joint.axis)
        m[:3, :3] += np.sin(q) * k + (1.0 - np.cos(q)) * (k @ k)
    else:
        m[:3, 3] = q * joint.axis
    return m


class KinematicTree:
    """A tree of links joined by revolute, prismatic and fixed joints, and its forward
    kinematics (the base of :class:`~torchikkt.robot.Robot`, which fills it from a URDF).

    The joint vector ``q (n,)`` holds the actuated joints in :attr:`joint_names` order;
    :meth:`link_poses` and :meth:`fk` evaluate link poses batched over any leading
    dimensions and work under ``torch.func`` transforms (see the module docstring).
    """

    name: str
    root_link: str
    _joints: dict[str, URDFJoint]
    _parent_joint: dict[str, URDFJoint]
    _link_names: list[str]
    _joint_names: list[str]
    _plans: dict[tuple[str, ...], _Plan]
    _tensors: dict[tuple, tuple]

    # ------------------------------------------------------------------ names
    @property
    def joint_names(self) -> list[str]:
        """Actuated joints in the order of ``q``."""
        return list(self._joint_names)

    @property
    def link_names(self) -> list[str]:
        """All links (fixed frames included), in URDF order."""
        return list(self._link_names)

    @property
    def n_joints(self) -> int:
        """Size ``n`` of the joint vector."""
        return len(self._joint_names)

    def joint_index(self, name: str) -> int:
        """Position of an actuated joint in ``q``.

        Raises:
            RobotModelError: unknown joint (the message lists the valid names).
        """
        try:
            return self._joint_names.index(name)
        except ValueError:
            raise RobotModelError(
                f"{self.name}: unknown joint {name!r}; actuated joints are {self._joint_names}"
            ) from None

    def check_link(self, link: str) -> str:
        """Return ``link`` if the robot has it.

        Raises:
            RobotModelError: unknown link (the message lists the valid names).
        """
        if link not in self._parent_joint and link != self.root_link:
            raise RobotModelError(
                f"{self.name}: unknown link {link!r}; links are {self._link_names}"
            )
        return link

    def chain_joints(self, tip: str) -> list[str]:
        """Actuated joints on the path from the root to ``tip``, root first.

        Raises:
            RobotModelError: unknown link.
        """
        self.check_link(tip)
        names: list[str] = []
        cur = tip
        while cur in self._parent_joint:
            j = self._parent_joint[cur]
            if j.name in self._joint_names:
                names.append(j.name)
            cur = j.parent
        return names[::-1]

    # --------------------------------------------------------------------- FK
    def _factor(self, prefix: np.ndarray, joint: URDFJoint | None) -> tuple:
        """(src, mult, offset, static, basis (3, 4, 4)) of one path factor."""
        basis = np.zeros((3, 4, 4))
        if joint is None:
            return 0, 0.0, 0.0, prefix, basis
        src, mult, offset = 0, 1.0, 0.0
        if joint.mimic is None:
            src = self._joint_names.index(joint.name)
        else:
            leader, mult, offset = joint.mimic
            if leader in self._joint_names:
                src = self._joint_names.index(leader)
            else:  # like yourdfpy: a mimic of a non-actuated joint sits at its offset
                mult = 0.0
        if joint.kind == "revolute":
            k4 = np.zeros((4, 4))
            k4[:3, :3] = _skew(joint.axis)
            k2 = prefix @ k4 @ k4
            # M = I + sin q K + (1 - cos q) K²  →  static L(I + K²), basis L K, -L K²
            return src, mult, offset, prefix + k2, np.stack((prefix @ k4, -k2, basis[2]))
        p4 = np.zeros((4, 4))
        p4[:3, 3] = joint.axis
        basis[2] = prefix @ p4
        return src, mult, offset, prefix, basis

    def _path(self, link: str) -> list[tuple]:
        """Factors ``(src, mult, offset, static, basis, axis)`` of a link's path, root first."""
        chain: list[URDFJoint] = []
        cur = self.check_link(link)
        while cur in self._parent_joint:
            j = self._parent_joint[cur]
            chain.append(j)
            cur = j.parent
        chain.reverse()
        prefix = np.eye(4)
        factors = []
        for j in chain:
            prefix = prefix @ j.origin
            if j.kind != "fixed":
                factors.append((*self._factor(prefix, j), j.axis))
                prefix = np.eye(4)
        if not np.array_equal(prefix, np.eye(4)) or not factors:
            factors.append((*self._factor(prefix, None), np.zeros(3)))  # constant tail
        return factors

    def path_factors(self, link: str) -> list[ChainFactor]:
        """The product that gives a link's pose, one factor per moving joint (root first).

        ``link_pose(q) = Π_k (static_k + sin θ_k B_k0 + cos θ_k B_k1 + θ_k B_k2)`` with
        ``θ_k = mult_k q[joint_k] + offset_k``; a last factor with ``joint = None`` is the
        constant tail (fixed joints below the last moving one). This is the chain data
        :meth:`link_poses` evaluates, exposed for analytic derivatives and for building
        the same kinematics in other tools (the CasADi reference of ``bench plan``).

        Args:
            link: link name.

        Returns:
            The factors, root first.

        Raises:
            RobotModelError: unknown link.
        """
        out = []
        for src, mult, offset, static, basis, axis in self._path(link):
            moving = bool(np.any(basis != 0))
            kind = "fixed" if not moving else ("prismatic" if np.any(basis[2]) else "revolute")
            out.append(
                ChainFactor(
                    int(src) if moving and mult != 0.0 else None,
                    float(mult) if moving else 0.0,
                    float(offset),
                    static.copy(),
                    basis.copy(),
                    kind,
                    np.array(axis, dtype=float),
                )
            )
        return out

    def _plan(self, links: tuple[str, ...]) -> _Plan:
        plan = self._plans.get(links)
        if plan is not None:
            return plan
        paths = [[f[:5] for f in self._path(link)] for link in links]
        width = 1
        while width < max(len(f) for f in paths):
            width *= 2
        pad = self._factor(np.eye(4), None)
        slots = [f for fs in paths for f in fs + [pad] * (width - len(fs))]
        src, mult, offset, static, basis = (np.array(v) for v in zip(*slots))
        has_pri = bool(np.any(basis[:, 2]))
        moving = np.any(basis != 0, axis=(1, 2, 3))
        mimic = bool(np.any((mult[moving] != 1.0) | (offset[moving] != 0.0)))
        plan = _Plan(
            src.astype(np.int64),
            mult if mimic else None,
            offset if mimic else None,
            static,
            basis if has_pri else basis[:, :2],
            width,
        )
        self._plans[links] = plan
        return plan

    def _constants(self, links: tuple[str, ...], dtype, device) -> tuple:
        key = (links, dtype, device)
        got: tuple | None = self._tensors.get(key)
        if got is None:
            p = self._plan(links)

            def tensor(a):
                return None if a is None else torch.as_tensor(a, dtype=dtype, device=device)

            got = (
                torch.as_tensor(p.src, device=device),
                tensor(p.mult),
                tensor(p.offset),
                tensor(p.static),
                tensor(p.basis),
                p.width,
            )
            if not made_in_transform(*got[:5]):  # made inside a torch.func transform: not kept
                self._tensors[key] = got
        return got

    def _as_q(self, q) -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            q = torch.as_tensor(np.asarray(q, dtype=np.float64))
        elif not q.is_floating_point():
            q = q.to(torch.float64)
        if q.ndim == 0 or q.shape[-1] != self.n_joints:
            raise RobotModelError(
                f"{self.name}: joint vectors must have {self.n_joints} entries in their last "
                f"dimension ({', '.join(self._joint_names)}); got shape {tuple(q.shape)}"
            )
        return q

    def link_poses(self, q: torch.Tensor, links: Sequence[str]) -> torch.Tensor:
        """World poses of several links (torch.func-compatible).

        Args:
            q: ``(..., n)`` joint vectors; dtype and device of the result follow ``q``.
            links: link names.

        Returns:
            ``(..., L, 4, 4)`` homogeneous transforms (link frame → world/root frame).

        Raises:
            RobotModelError: wrong joint vector length or unknown link.
        """
        q = self._as_q(q)
        links = tuple(links)
        src, mult, offset, static, basis, width = self._constants(links, q.dtype, q.device)
        qj = q.index_select(-1, src)  # (..., S)
        if mult is not None:
            qj = qj * mult + offset
        parts = (torch.sin(qj), torch.cos(qj)) + ((qj,) if basis.shape[1] == 3 else ())
        coef = torch.stack(parts, dim=-1)  # (..., S, K)
        x = static + torch.einsum("...sk,skij->...sij", coef, basis)  # (..., S, 4, 4)
        x = x.reshape(*x.shape[:-3], len(links), width, 4, 4)
        while width > 1:  # pairwise product keeps the order: (G1 G2)(G3 G4)…
            x = x[..., 0::2, :, :] @ x[..., 1::2, :, :]
            width //= 2
        return x[..., 0, :, :]

    def link_pose(self, q: torch.Tensor, link: str) -> torch.Tensor:
        """World pose of one link (torch.func-compatible).

        Args:
            q: ``(n,)`` joint vector (any leading batch dims also work).
            link: link name.

        Returns:
            ``(4, 4)`` (or ``(..., 4, 4)``) homogeneous transform.
        """
        return self.link_poses(q, (link,))[..., 0, :, :]

    def fk(self, q: torch.Tensor, links: Sequence[str] | None = None) -> dict[str, torch.Tensor]:
        """Forward kinematics batched over any leading dimensions.

        Args:
            q: ``(..., n)`` joint vectors, e.g. ``(B, T+1, n)``.
            links: link names (all links when None).

        Returns:
            ``{link: (..., 4, 4)}`` world poses.
        """
        if isinstance(links, str):
            links = [links]
        links = self.link_names if links is None else list(links)
        poses = self.link_poses(q, links)
        return {name: poses[..., i, :, :] for i, name in enumerate(links)}
