"""Robot constraints (Sec. 3.4): contacts, object DoFs, movement direction, limits, collisions.

Each class is a :class:`~torchikkt.problem.Term`; put it into a
:class:`~torchikkt.problem.Problem`'s ``equalities`` (``h = 0``) or
``inequalities`` (``g ≤ 0``) as its docstring says.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from ..problem.reuse import made_in_transform
from ..problem.terms import Term, Times, Velocity
from .derivatives import Unsupported, frame_kinematics
from .features import FrameTerm, as_vec3, coord_subset, express_in, point_in_world, spread_coords
from .objects import Frame, LinkFrame, SceneSlice, frame_poses
from .urdf import Robot, RobotModelError


class PointContact(FrameTerm):
    """Point-to-point contact (equality): ``T_a p_a - T_b p_b`` (three entries).

    Args:
        name: term name.
        body_a: first :class:`Frame` (e.g. a fingertip).
        body_b: second :class:`Frame` (e.g. the box).
        point_a: ``(3,)`` contact point in ``body_a``'s frame.
        point_b: ``(3,)`` contact point in ``body_b``'s frame.
        coords: which world coordinates to keep (all by default).
        times: steps in contact.
    """

    batched_values = True
    analytic = True

    def __init__(
        self,
        name: str,
        body_a: Frame,
        body_b: Frame,
        point_a: Sequence[float] = (0.0, 0.0, 0.0),
        point_b: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        coords: Sequence[int] | None = None,
        times: Times = "all",
    ) -> None:
        self.coords = coord_subset(coords, name)
        super().__init__(
            name, [body_a, body_b], 3 if self.coords is None else len(self.coords), times
        )
        self.point_a = as_vec3(point_a, f"{name}: point_a")
        self.point_b = as_vec3(point_b, f"{name}: point_b")

    def window(self, xw, y, t):
        x = xw[0]
        pa, pb = self._poses(x, y)
        d = point_in_world(pa, self.point_a.to(x)) - point_in_world(pb, self.point_b.to(x))
        return d if self.coords is None else d[self.coords]

    def _value(self, kins, y):
        pa, pb = self._points(kins)
        return self._pick(pa - pb)

    def _pick(self, v: torch.Tensor) -> torch.Tensor:
        """The chosen coordinates (rows) of ``v (N, 3, ...)``."""
        return v if self.coords is None else v[:, self.coords]

    def _points(self, kins):
        ka, kb = kins
        return ka.point(self.point_a), kb.point(self.point_b)

    def _kin_jacobian(self, kins, y):
        pa, pb = self._points(kins)
        jac = kins[0].point_jac(pa) - kins[1].point_jac(pb)
        return self._pick(pa - pb), self._pick(jac)

    def _kin_hessian(self, kins, y, weights):
        (ka, kb), (pa, pb) = kins, self._points(kins)
        g = spread_coords(weights, self.coords)
        return ka.hess(ka.dpoint(pa), g) - kb.hess(kb.dpoint(pb), g)


class PointOnPlane(FrameTerm):
    """Signed distance of a point on a body to a plane fixed in another frame (one entry).

    .. math::

        h = s\\,(n_w \\cdot (T_{body} p - T_{plane} c) - \\text{offset})

    with ``n_w`` the plane normal in the world and ``c`` a point of the plane.
    As an equality it keeps the point on the plane (a face of the box); as an
    inequality ``g ≤ 0`` with ``sign=-1`` it keeps the point on the normal's side.
    ``offset`` may be read from the scene: ``offset=SceneSlice(k, k + 1)`` puts the plane
    at height ``y[k]`` along its normal (a table whose height changes from scene to scene),
    with no :class:`~torchikkt.robot.SceneFrame` needed.

    Args:
        name: term name.
        body: :class:`Frame` carrying the point.
        plane: :class:`Frame` carrying the plane (an object or the table).
        point: ``(3,)`` point in ``body``'s frame.
        normal: ``(3,)`` plane normal in ``plane``'s frame (normalized here).
        plane_point: ``(3,)`` a point of the plane in ``plane``'s frame.
        offset: distance subtracted (e.g. a fingertip radius or a table height), or a
            :class:`~torchikkt.robot.SceneSlice` of one entry of ``y``.
        sign: ``1`` or ``-1``.
        times: active steps.
    """

    batched_values = True
    analytic = True

    def __init__(
        self,
        name: str,
        body: Frame,
        plane: Frame,
        point: Sequence[float] = (0.0, 0.0, 0.0),
        normal: Sequence[float] = (0.0, 0.0, 1.0),
        plane_point: Sequence[float] = (0.0, 0.0, 0.0),
        *,
        offset: float | SceneSlice = 0.0,
        sign: float = 1.0,
        times: Times = "all",
    ) -> None:
        super().__init__(name, [body, plane], 1, times)
        if isinstance(offset, SceneSlice) and offset.size != 1:
            raise RobotModelError(f"{name}: offset read from y must be one entry, got {offset}")
        self.point = as_vec3(point, f"{name}: point")
        n = as_vec3(normal, f"{name}: normal")
        self.normal = n / n.norm()
        self.plane_point = as_vec3(plane_point, f"{name}: plane_point")
        self.offset = offset if isinstance(offset, SceneSlice) else float(offset)
        self.sign = float(sign)

    def window(self, xw, y, t):
        x = xw[0]
        tb, tp = self._poses(x, y)
        p = express_in(tp, point_in_world(tb, self.point.to(x)))
        off = self.offset.take(y)[0] if isinstance(self.offset, SceneSlice) else self.offset
        dist = self.normal.to(x) @ (p - self.plane_point.to(x)) - off
        return (self.sign * dist).reshape(1)

    def _parts(self, kins, y):
        """``h (N, 1)``, the body point ``p (N, 3)`` and the world normal ``n_w (N, 3)``."""
        kb, kp = kins
        p = kb.point(self.point)
        nw = self._world_normal(kp)
        # h = s (n_w · (p - o_plane) - n · c - offset)
        val = (nw * (p - kp.origin)).sum(1) - self._normal_dot(p)
        off = self.offset.take(y)[..., 0] if isinstance(self.offset, SceneSlice) else self.offset
        return self._signed(val - off)[:, None], p, nw

    def _signed(self, v: torch.Tensor) -> torch.Tensor:
        """``s v`` (``v`` itself for ``s = 1``: the same numbers, one operation fewer)."""
        return v if self.sign == 1.0 else self.sign * v

    def _normal_dot(self, like: torch.Tensor) -> torch.Tensor:
        """``n · c`` in ``like``'s dtype and device, kept while ``normal`` and
        ``plane_point`` stay the same tensors, unwritten."""
        n, c = self.normal, self.plane_point
        key = (like.dtype, like.device, id(n), n._version, id(c), c._version)
        last = self.__dict__.get("_normal_dot_memo")
        if last is not None and last[0] == key and last[1] is n and last[2] is c:
            return last[3]
        got = n.to(like) @ c.to(like)
        if not got.requires_grad and not made_in_transform(got):
            self._normal_dot_memo = (key, n, c, got)
        return got

    def _world_normal(self, kp) -> torch.Tensor:
        """``n_w (N, 3)``; kept for the last plane kinematics seen (a scene frame's is one
        object for a whole planning call, see ``derivatives._scene_kin``)."""
        last = self.__dict__.get("_normal_memo")
        if last is not None and last[0] is kp:
            return last[1]
        nw = kp.rot @ self.normal.to(kp.rot)
        if not nw.requires_grad:
            self._normal_memo = (kp, nw)
        return nw

    def _value(self, kins, y):
        return self._parts(kins, y)[0]

    def _kin_jacobian(self, kins, y):
        val, p, nw = self._parts(kins, y)
        # a moving plane frame sees p move by -(v + ω × p), as in Position(relative_to=...)
        dp = kins[0].point_jac(p)
        if kins[1].moving:
            dp = dp - kins[1].point_jac(p)
        return val, self._signed(torch.bmm(nw[:, None, :], dp))

    def _kin_hessian(self, kins, y, weights):
        if kins[1].moving:
            return None
        kb, kp = kins
        g = self._signed(weights[:, :1]) * self._world_normal(kp)
        return kb.hess(kb.dpoint(kb.point(self.point)), g)


class FixedDoF(Velocity):
    """Object DoFs held still while not manipulated (equality, order 1).

    ``h_t = x_t[indices] - x_{t-1}[indices]`` on the chosen steps, e.g. the door
    angle before the gripper reaches the handle.

    Args:
        name: term name.
        indices: state coordinates of the object DoFs
            (``StateLayout.indices("door")``).
        times: steps on which the object does not move.
    """

    def __init__(self, name: str, indices: Sequence[int], times: Times = "all") -> None:
        if not list(indices):
            raise RobotModelError(f"{name}: give the state indices of the object DoFs")
        super().__init__(name, indices=indices, times=times)


class MovementDirection(Term):
    """The object moves only along the contact normal (inequality, order 1).

    With ``Δo = x_t[indices] - x_{t-1}[indices]`` the object's displacement and
    ``n`` the contact normal in the world (its first ``len(indices)`` entries):

    .. math::

        g_1 = -(n \\cdot Δo) \\le 0

    For planar displacements (two indices) ``lateral=μ`` adds the cone
    ``±(n_\\perp \\cdot Δo) - μ (n \\cdot Δo) \\le 0`` against sliding sideways.

    Args:
        name: term name.
        indices: state coordinates of the object's position (2 or 3).
        normal: ``(3,)`` normal in ``frame``'s coordinates (world when ``frame`` is None).
        frame: :class:`Frame` carrying the normal (e.g. the pushing fingertip or
            the box face), evaluated at ``x_{t-1}``.
        lateral: cone slope ``μ`` (planar only), or None.
        times: steps in contact.
    """

    def __init__(
        self,
        name: str,
        indices: Sequence[int],
        normal: Sequence[float] = (1.0, 0.0, 0.0),
        *,
        frame: Frame | None = None,
        lateral: float | None = None,
        times: Times = "all",
    ) -> None:
        self.indices = [int(i) for i in indices]
        if len(self.indices) not in (2, 3):
            raise RobotModelError(f"{name}: indices must name 2 or 3 position DoFs")
        if lateral is not None and len(self.indices) != 2:
            raise RobotModelError(f"{name}: lateral applies to planar (2-index) motion only")
        super().__init__(name, order=1, dim=1 if lateral is None else 3, times=times)
        self.normal = as_vec3(normal, f"{name}: normal")
        self.frame = frame
        self.lateral = None if lateral is None else float(lateral)

    def output_dim(self, n: int) -> int:
        if self.frame is not None:
            self.frame.check(n)
        if max(self.indices) >= n:
            raise RobotModelError(f"{self.name}: indices {self.indices} out of range for n={n}")
        return super().output_dim(n)

    def window(self, xw, y, t):
        nrm = self.normal.to(xw)
        if self.frame is not None:
            nrm = self.frame.pose(xw[0], y)[:3, :3] @ nrm
        k = len(self.indices)
        n = nrm[:k]
        move = xw[1][self.indices] - xw[0][self.indices]
        push = n @ move
        if self.lateral is None:
            return (-push).reshape(1)
        side = torch.stack((-n[1], n[0])) @ move
        return torch.stack((-push, side - self.lateral * push, -side - self.lateral * push))


class JointLimits(Term):
    """Joint position limits (inequality): ``g = [q - (upper - m), (lower + m) - q]``.

    Joints without finite limits are left out, so ``dim = 2 × (number of
    finitely limited joints)`` (first all upper rows, then all lower rows).

    Args:
        name: term name.
        limits: a :class:`~torchikkt.robot.Robot` (limits from its URDF) or
            ``(lower (n,), upper (n,))``.
        indices: state coordinates of the joints (default ``0..n-1``).
        margin: safety margin ``m`` inside the limits.
        times: active steps.
    """

    affine = True  # g is affine in q: the planner may treat it as a linear inequality

    def __init__(
        self,
        name: str,
        limits: Robot | tuple,
        indices: Sequence[int] | None = None,
        *,
        margin: float = 0.0,
        times: Times = "all",
    ) -> None:
        if isinstance(limits, Robot):
            lower, upper = limits.joint_limits()
        else:
            lower, upper = (torch.as_tensor(v, dtype=torch.float64) for v in limits)
        if lower.shape != upper.shape or lower.ndim != 1:
            raise RobotModelError(f"{name}: lower and upper must be 1-D of equal length")
        idx = list(range(lower.shape[0])) if indices is None else [int(i) for i in indices]
        if len(idx) != lower.shape[0]:
            raise RobotModelError(
                f"{name}: {len(idx)} state indices for {lower.shape[0]} joint limits"
            )
        keep = [
            i for i in range(len(idx)) if bool(torch.isfinite(lower[i]) & torch.isfinite(upper[i]))
        ]
        self.indices = [idx[i] for i in keep]
        self.lower = lower[keep] + margin
        self.upper = upper[keep] - margin
        super().__init__(name, order=0, dim=2 * len(keep), times=times)

    def output_dim(self, n: int) -> int:
        if self.indices and max(self.indices) >= n:
            raise RobotModelError(f"{self.name}: indices {self.indices} out of range for n={n}")
        return super().output_dim(n)

    def window(self, xw, y, t):
        q = xw[0][self.indices]
        return torch.cat((q - self.upper.to(q), self.lower.to(q) - q))

    def value_and_jacobian(self, xw, y, t):
        q = xw[:, 0, self.indices]
        val = torch.cat((q - self.upper.to(q), self.lower.to(q) - q), dim=1)
        m, n = len(self.indices), xw.shape[2]
        sel = xw.new_zeros(m, n)
        sel[torch.arange(m), self.indices] = 1.0
        jac = torch.cat((sel, -sel)).expand(xw.shape[0], 2 * m, n)
        return val, jac[:, :, None, :]

    def window_hessian(self, xw, y, t, weights):
        size = xw.shape[1] * xw.shape[2]
        return xw.new_zeros(xw.shape[0], size, size)


@dataclass
class Sphere:
    """A sphere for collision checks.

    Attributes:
        frame: the :class:`Frame` it moves with (None: fixed in the world).
        center: ``(3,)`` centre in that frame.
        radius: radius.
        scene: when set, centre and radius are read from ``y[scene : scene + 4]``
            (``cx, cy, cz, r`` in the world) instead; ``frame`` must be None.
    """

    frame: Frame | None = None
    center: Sequence[float] = (0.0, 0.0, 0.0)
    radius: float = 0.05
    scene: int | None = None
    _c: torch.Tensor = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._c = as_vec3(self.center, "sphere center")
        if self.scene is not None and self.frame is not None:
            raise RobotModelError("a sphere read from y (scene=...) cannot also move with a frame")


class SphereCollision(Term):
    """Collision avoidance between two sets of spheres (inequality).

    For every pair ``(i, j)`` of ``spheres × obstacles``:

    .. math::

        g_{ij} = r_i + r_j + \\text{margin} - \\sqrt{\\lVert c_i - c_j \\rVert^2 + ε^2} \\le 0

    (``ε`` keeps the derivative finite when two centres meet). Entries are
    ordered ``i``-major: ``g[i * len(obstacles) + j]``.

    Args:
        name: term name.
        spheres: usually spheres on robot links (see :func:`link_spheres`).
        obstacles: spheres of the environment, fixed, on objects, or from ``y``.
        margin: extra clearance.
        eps: smoothing of the distance.
        times: active steps.
    """

    def __init__(
        self,
        name: str,
        spheres: Sequence[Sphere],
        obstacles: Sequence[Sphere],
        *,
        margin: float = 0.0,
        eps: float = 1e-9,
        times: Times = "all",
    ) -> None:
        self.spheres, self.obstacles = list(spheres), list(obstacles)
        if not self.spheres or not self.obstacles:
            raise RobotModelError(f"{name}: needs at least one sphere and one obstacle")
        super().__init__(name, order=0, dim=len(self.spheres) * len(self.obstacles), times=times)
        self.margin, self.eps = float(margin), float(eps)
        allsp = self.spheres + self.obstacles
        self._frames = [s.frame for s in allsp if s.frame is not None]
        self._local = torch.stack([s._c for s in allsp])
        self._radii = torch.tensor([s.radius for s in allsp], dtype=torch.float64)

    def output_dim(self, n: int) -> int:
        for f in self._frames:
            f.check(n)
        return super().output_dim(n)

    def _centers_radii(self, x, y):
        poses = iter(frame_poses(self._frames, x, y))
        centers, radii = [], []
        local, rad = self._local.to(x), self._radii.to(x)
        for i, s in enumerate(self.spheres + self.obstacles):
            if s.scene is not None:
                centers.append(y[s.scene : s.scene + 3])
                radii.append(y[s.scene + 3])
            elif s.frame is not None:
                centers.append(point_in_world(next(poses), local[i]))
                radii.append(rad[i])
            else:
                centers.append(local[i])
                radii.append(rad[i])
        return torch.stack(centers), torch.stack(radii)

    def window(self, xw, y, t):
        c, r = self._centers_radii(xw[0], y)
        k = len(self.spheres)
        diff = c[:k, None, :] - c[None, k:, :]
        dist = torch.sqrt((diff * diff).sum(-1) + self.eps**2)
        return (r[:k, None] + r[None, k:] + self.margin - dist).reshape(-1)

    def _batched(self, xw, y):
        """Centres ``(N, S, 3)``, their Jacobians ``(N, S, 3, n)``, radii ``(N, S)``, kins."""
        x = xw[:, 0]
        kins = iter(frame_kinematics(self._frames, x, y))
        local, rad = self._local.to(x), self._radii.to(x)
        centers, jacs, radii, attached = [], [], [], []
        zero = x.new_zeros(x.shape[0], 3, x.shape[1])
        for i, s in enumerate(self.spheres + self.obstacles):
            if s.scene is not None:
                centers.append(y[:, s.scene : s.scene + 3])
                radii.append(y[:, s.scene + 3])
                jacs.append(zero)
                attached.append(None)
            elif s.frame is not None:
                kin = next(kins)
                c = kin.point(local[i])
                centers.append(c)
                radii.append(rad[i].expand(x.shape[0]))
                jacs.append(kin.point_jac(c))
                attached.append(kin)
            else:
                centers.append(local[i].expand(x.shape[0], 3))
                radii.append(rad[i].expand(x.shape[0]))
                jacs.append(zero)
                attached.append(None)
        return (
            torch.stack(centers, 1),
            torch.stack(jacs, 1),
            torch.stack(radii, 1),
            attached,
        )

    def _pairs(self, c, jc):
        k = len(self.spheres)
        diff = c[:, :k, None, :] - c[:, None, k:, :]  # (N, k, o, 3)
        dist = torch.sqrt((diff * diff).sum(-1) + self.eps**2)  # (N, k, o)
        dj = jc[:, :k, None] - jc[:, None, k:]  # (N, k, o, 3, n)
        return diff, dist, dj

    def value_and_jacobian(self, xw, y, t):
        try:
            c, jc, r, _ = self._batched(xw, y)
        except Unsupported:
            return None
        k, n = len(self.spheres), xw.shape[0]
        diff, dist, dj = self._pairs(c, jc)
        val = r[:, :k, None] + r[:, None, k:] + self.margin - dist
        jac = -torch.einsum("nkoc,nkocx->nkox", diff / dist[..., None], dj)
        return val.reshape(n, -1), jac.reshape(n, -1, 1, xw.shape[2])

    def window_hessian(self, xw, y, t, weights):
        try:
            c, jc, r, attached = self._batched(xw, y)
        except Unsupported:
            return super().window_hessian(xw, y, t, weights)
        diff, dist, dj = self._pairs(c, jc)
        w = weights.reshape(dist.shape)
        unit = diff / dist[..., None]
        # ∇²(-d) with d = sqrt(|δ|² + ε²): -(Dᵀ (I - u uᵀ) D / d + Σ_k u_k ∇²δ_k)
        proj = torch.einsum("nkocx,nkocz->nkoxz", dj, dj)
        along = torch.einsum("nkoc,nkocx->nkox", unit, dj)
        proj = proj - along[..., :, None] * along[..., None, :]
        h = -torch.einsum("nko,nkoxz->nxz", w / dist, proj)
        # Σ_k u_k ∇²δ_k: δ = c_i - c_j, so sphere i gets +w u and obstacle j gets -w u
        g = torch.cat(
            ((w[..., None] * unit).sum(2), -(w[..., None] * unit).sum(1)), dim=1
        )  # (N, S, 3)
        for s, kin in enumerate(attached):
            if kin is not None:
                h = h - kin.hess(kin.dpoint(c[:, s]), g[:, s])
        return h


def link_spheres(
    robot: Robot,
    links: Sequence[str] | None = None,
    *,
    indices: Sequence[int] | None = None,
    per_cylinder: int = 3,
) -> list[Sphere]:
    """Spheres covering the collision geometry of robot links.

    A ``<cylinder>`` of radius ``r`` and length ``l`` becomes ``per_cylinder``
    spheres of radius ``r`` spaced along its axis (the end spheres centred ``r``
    inside the caps when ``l > 2r``); a ``<sphere>`` stays itself; a ``<box>``
    becomes one sphere through its corners. Meshes are skipped.

    Args:
        robot: the robot.
        links: links to cover (all with collision geometry when None).
        indices: state coordinates of the joints (see :class:`LinkFrame`).
        per_cylinder: spheres per cylinder.

    Returns:
        The spheres, link by link.
    """
    names = robot.link_names if links is None else [robot.check_link(n) for n in links]
    out: list[Sphere] = []
    for name in names:
        link = robot.urdf.link_map[name]
        for col in link.collisions:
            origin = np.eye(4) if col.origin is None else np.asarray(col.origin, float)
            g = col.geometry
            frame = LinkFrame(robot, name, indices)
            if g.cylinder is not None:
                r, half = float(g.cylinder.radius), float(g.cylinder.length) / 2
                reach = max(half - r, 0.0)
                zs = np.linspace(-reach, reach, per_cylinder) if per_cylinder > 1 else [0.0]
                for z in zs:
                    c = origin @ np.array([0.0, 0.0, z, 1.0])
                    out.append(Sphere(frame, c[:3].tolist(), r))
            elif g.sphere is not None:
                out.append(Sphere(frame, origin[:3, 3].tolist(), float(g.sphere.radius)))
            elif g.box is not None:
                corner = np.asarray(g.box.size, float) / 2
                out.append(Sphere(frame, origin[:3, 3].tolist(), float(np.linalg.norm(corner))))
    return out
