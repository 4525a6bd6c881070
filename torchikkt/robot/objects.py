"""Objects in the configuration state, named slices of ``x``, and frames of bodies.

The state ``x_t (n,)`` may hold object degrees of freedom beside the robot's
joints (Sec. 6.4-6.6 of the paper: a box's planar pose, a door angle, a drawer
opening). :class:`StateLayout` names the slices of ``x``; an
:class:`ObjectModel` turns its DoFs into a pose; a :class:`Frame` says how to
compute the world pose of a body (a robot link, an object, a fixed frame, or a
pose read from the scene parameters ``y``) from one state ``x (n,)`` and
``y (p,)``. All pose functions are written for ``torch.func``: no in-place
writes and no Python control flow on tensor values.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .urdf import Robot, RobotModelError


def _vec(v, n: int, what: str) -> torch.Tensor:
    t = torch.as_tensor(v, dtype=torch.float64)
    if t.shape != (n,):
        raise RobotModelError(f"{what} must have {n} entries, got shape {tuple(t.shape)}")
    return t


def _matrix(frame) -> torch.Tensor:
    if frame is None:
        return torch.eye(4, dtype=torch.float64)
    t = torch.as_tensor(frame, dtype=torch.float64)
    if t.shape != (4, 4):
        raise RobotModelError(f"a frame must be a (4, 4) homogeneous matrix, got {tuple(t.shape)}")
    return t


def rotation_about(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrix about a unit axis (Rodrigues), torch.func-compatible.

    Args:
        axis: ``(3,)`` unit vector.
        angle: ``(...)`` angles.

    Returns:
        ``(..., 3, 3)``.
    """
    a = axis.to(angle)
    zero = torch.zeros((), dtype=a.dtype, device=a.device)
    k = torch.stack(
        (
            torch.stack((zero, -a[2], a[1])),
            torch.stack((a[2], zero, -a[0])),
            torch.stack((-a[1], a[0], zero)),
        )
    )
    s = torch.sin(angle)[..., None, None]
    c = (1.0 - torch.cos(angle))[..., None, None]
    return torch.eye(3, dtype=a.dtype, device=a.device) + s * k + c * (k @ k)


def homogeneous(rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Assemble ``(..., 4, 4)`` from ``rot (..., 3, 3)`` and ``pos (..., 3)``."""
    top = torch.cat((rot, pos[..., :, None]), dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom = bottom + torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=top.dtype, device=top.device)
    return torch.cat((top, bottom), dim=-2)


@dataclass(frozen=True)
class SceneSlice:
    """The entries ``y[start:stop]`` of the scene parameters (a target read from ``y``)."""

    start: int
    stop: int

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.stop:
            raise RobotModelError(
                f"SceneSlice needs 0 <= start < stop, got ({self.start}, {self.stop})"
            )

    @property
    def size(self) -> int:
        return self.stop - self.start

    def take(self, y: torch.Tensor) -> torch.Tensor:
        """``y[..., start:stop]``."""
        return y[..., self.start : self.stop]


class ObjectModel:
    """An object whose pose is a function of a few DoFs held in the state.

    Args:
        name: object name (a slice name in :class:`StateLayout`).
        dof: number of DoFs.
        frame: ``(4, 4)`` fixed base frame in the world (identity when None).
        base_offset: optional :class:`SceneSlice` of 3 entries of ``y`` added to the
            base frame's position (e.g. the drawer or door position of a scene).
    """

    dof_names: tuple[str, ...] = ()

    def __init__(self, name: str, dof: int, frame=None, base_offset: SceneSlice | None = None):
        self.name = name
        self.dof = int(dof)
        self.frame = _matrix(frame)
        if base_offset is not None and base_offset.size != 3:
            raise RobotModelError(f"{name}: base_offset must select 3 entries of y (x, y, z)")
        self.base_offset = base_offset

    def base(self, y: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        """Base frame ``(4, 4)`` in the dtype/device of ``like``."""
        base = self.frame.to(like)
        if self.base_offset is None or y is None:
            return base
        shift = torch.cat((self.base_offset.take(y), torch.zeros_like(y[..., :1])))
        return base + torch.cat(
            (torch.zeros(4, 3, dtype=base.dtype, device=base.device), shift[:, None]), dim=1
        )

    def local(self, dofs: torch.Tensor) -> torch.Tensor:
        """Pose ``(..., 4, 4)`` relative to the base frame."""
        raise NotImplementedError

    def dof_axes(self) -> list[tuple[str, torch.Tensor]] | None:
        """How each DoF moves the object, for analytic Jacobians (None: no such form).

        Returns:
            Per DoF ``("revolute" | "prismatic", axis (3,))``, the axis in the base frame's
            coordinates; a revolute axis passes through the object's origin.
        """
        return None

    def pose(self, dofs: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """World pose of the object.

        Args:
            dofs: ``(dof,)`` (or ``(..., dof)`` when the base does not read ``y``).
            y: ``(p,)`` scene parameters (needed with ``base_offset``).

        Returns:
            ``(4, 4)`` (or ``(..., 4, 4)``).
        """
        if dofs.shape[-1] != self.dof:
            raise RobotModelError(
                f"{self.name}: expected {self.dof} DoFs {list(self.dof_names)}, "
                f"got shape {tuple(dofs.shape)}"
            )
        return self.base(y, dofs) @ self.local(dofs)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, dof={self.dof})"


class PlanarBody(ObjectModel):
    """A body moving in the base frame's xy plane: DoFs ``(x, y, θ)``.

    Its pose is ``base · [R_z(θ) | (x, y, height)]``, e.g. a box sliding on a table
    with ``height`` its centre's height above the table frame.

    Args:
        name: object name.
        height: constant z of the body frame in the base frame.
        frame: ``(4, 4)`` base frame (the table), identity when None.
        base_offset: see :class:`ObjectModel`.
    """

    dof_names = ("x", "y", "theta")

    def __init__(self, name: str, height: float = 0.0, frame=None, base_offset=None):
        super().__init__(name, 3, frame, base_offset)
        self.height = float(height)

    def dof_axes(self):
        e = torch.eye(3, dtype=self.frame.dtype)
        return [("prismatic", e[0]), ("prismatic", e[1]), ("revolute", e[2])]

    def local(self, dofs):
        c, s = torch.cos(dofs[..., 2]), torch.sin(dofs[..., 2])
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rot = torch.stack(
            (
                torch.stack((c, -s, zero), -1),
                torch.stack((s, c, zero), -1),
                torch.stack((zero, zero, one), -1),
            ),
            dim=-2,
        )
        pos = torch.stack((dofs[..., 0], dofs[..., 1], zero + self.height), dim=-1)
        return homogeneous(rot, pos)


class Hinge(ObjectModel):
    """A body on a revolute hinge (a door): one DoF, the angle.

    Pose: ``base · Rot(axis, angle)``; the base frame sits on the hinge axis.

    Args:
        name: object name.
        frame: ``(4, 4)`` hinge frame in the world.
        axis: hinge axis in the hinge frame (normalized here).
        base_offset: see :class:`ObjectModel`.
    """

    dof_names = ("angle",)

    def __init__(self, name: str, frame=None, axis=(0.0, 0.0, 1.0), base_offset=None):
        super().__init__(name, 1, frame, base_offset)
        a = _vec(axis, 3, f"{name}: axis")
        self.axis = a / a.norm()

    def dof_axes(self):
        return [("revolute", self.axis)]

    def local(self, dofs):
        rot = rotation_about(self.axis, dofs[..., 0])
        return homogeneous(rot, torch.zeros_like(rot[..., 0]))


class Slide(ObjectModel):
    """A body on a prismatic slide (a drawer): one DoF, the opening.

    Pose: ``base · Trans(axis · (d + offset))``.

    Args:
        name: object name.
        frame: ``(4, 4)`` slide frame in the world.
        axis: slide direction in the slide frame (normalized here).
        offset: constant added to the DoF (e.g. the closed position).
        base_offset: see :class:`ObjectModel`.
    """

    dof_names = ("opening",)

    def __init__(self, name: str, frame=None, axis=(1.0, 0.0, 0.0), offset=0.0, base_offset=None):
        super().__init__(name, 1, frame, base_offset)
        a = _vec(axis, 3, f"{name}: axis")
        self.axis = a / a.norm()
        self.offset = float(offset)

    def dof_axes(self):
        return [("prismatic", self.axis)]

    def local(self, dofs):
        pos = (dofs[..., :1] + self.offset) * self.axis.to(dofs)
        eye = torch.eye(3, dtype=dofs.dtype, device=dofs.device).expand(*pos.shape[:-1], 3, 3)
        return homogeneous(eye, pos)


class Translation(ObjectModel):
    """A body translating freely without rotating: DoFs ``(x, y, z)``.

    Pose: ``base · Trans(x, y, z)``. In the state it is a free point (a ball); read from
    ``y`` with :class:`SceneFrame` it is a target point (``SceneFrame(Translation("goal"),
    SceneSlice(0, 3))``), which a :class:`~torchikkt.robot.Position` can be relative to.

    Args:
        name: object name.
        frame: ``(4, 4)`` base frame (identity when None).
        base_offset: see :class:`ObjectModel`.
    """

    dof_names = ("x", "y", "z")

    def __init__(self, name: str, frame=None, base_offset=None):
        super().__init__(name, 3, frame, base_offset)

    def local(self, dofs):
        eye = torch.eye(3, dtype=dofs.dtype, device=dofs.device).expand(*dofs.shape[:-1], 3, 3)
        return homogeneous(eye, dofs)


# ----------------------------------------------------------------------------- frames
class Frame:
    """How to get a body's world pose from one state and scene.

    Subclasses implement :meth:`pose`. ``robot_key`` groups frames whose poses
    come from one FK call (see :func:`frame_poses`).
    """

    name: str = "frame"

    def pose(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """World pose.

        Args:
            x: ``(n,)`` state.
            y: ``(p,)`` scene parameters.

        Returns:
            ``(4, 4)``.
        """
        raise NotImplementedError

    def check(self, n: int) -> None:
        """Raise if the frame does not fit a state of size ``n``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class LinkFrame(Frame):
    """A robot link; the robot's joints are ``x[indices]``.

    Args:
        robot: the :class:`Robot`.
        link: link name.
        indices: state coordinates of the joint vector (default ``0..n_joints-1``).
    """

    def __init__(self, robot: Robot, link: str, indices: Sequence[int] | None = None) -> None:
        self.robot = robot
        self.link = robot.check_link(link)
        self.name = link
        idx = list(range(robot.n_joints)) if indices is None else [int(i) for i in indices]
        if len(idx) != robot.n_joints:
            raise RobotModelError(
                f"{robot.name}: {len(idx)} state indices given for {robot.n_joints} joints "
                f"({', '.join(robot.joint_names)}); to use only some joints, reduce the robot: "
                f"robot.reduced(tip={link!r}) keeps the joints on the path to {link!r}, "
                f"robot.reduced(joints=[...], fixed={{name: value}}) any subset"
            )
        self.indices = idx
        self._start = idx[0] if idx == list(range(idx[0], idx[0] + len(idx))) else None

    def joints(self, x: torch.Tensor) -> torch.Tensor:
        """``x[..., indices]`` (a plain slice when the indices are contiguous)."""
        if self._start is not None:
            return x[..., self._start : self._start + len(self.indices)]
        return x[..., self.indices]

    def check(self, n: int) -> None:
        if max(self.indices) >= n:
            raise RobotModelError(
                f"link frame {self.link!r} reads x[{min(self.indices)}..{max(self.indices)}] "
                f"({self.robot.n_joints} joints of {self.robot.name}) but the state has n={n}; "
                f"if the state holds only some of the joints, reduce the robot: "
                f"robot.reduced(tip={self.link!r}) or robot.reduced(joints=[...], "
                f"fixed={{name: value}}) (in a recipe: robot.tip / robot.joints / robot.fixed)"
            )

    def pose(self, x, y):
        return self.robot.link_pose(self.joints(x), self.link)


class ObjectFrame(Frame):
    """An object of the state: its DoFs are ``x[start:start+dof]``.

    Args:
        obj: the :class:`ObjectModel`.
        start: first state coordinate of its DoFs.
    """

    def __init__(self, obj: ObjectModel, start: int) -> None:
        self.obj, self.start, self.name = obj, int(start), obj.name

    def check(self, n: int) -> None:
        if self.start + self.obj.dof > n:
            raise RobotModelError(
                f"object {self.obj.name!r} reads x[{self.start}:{self.start + self.obj.dof}] "
                f"but the state has n={n}"
            )

    def pose(self, x, y):
        return self.obj.pose(x[..., self.start : self.start + self.obj.dof], y)


class SceneFrame(Frame):
    """An object pose whose DoFs are read from the scene ``y`` (e.g. a target box pose).

    Args:
        obj: the :class:`ObjectModel` giving the pose function.
        dofs: the :class:`SceneSlice` of ``y`` holding its DoFs.
    """

    def __init__(self, obj: ObjectModel, dofs: SceneSlice) -> None:
        if dofs.size != obj.dof:
            raise RobotModelError(f"{obj.name}: needs {obj.dof} entries of y, got {dofs.size}")
        self.obj, self.dofs, self.name = obj, dofs, obj.name

    def pose(self, x, y):
        return self.obj.pose(self.dofs.take(y), y)


class AttachedHinge(Frame):
    """A body on a revolute joint mounted on another frame (a door handle on the door).

    Pose: ``parent(x, y) · mount · Rot(axis, x[index])``.

    Args:
        name: frame name.
        parent: the :class:`~torchikkt.robot.Frame` it is mounted on.
        mount: ``(4, 4)`` pose of the joint in the parent frame.
        index: state coordinate of the joint angle.
        axis: ``(3,)`` joint axis in the mount frame.
    """

    def __init__(self, name: str, parent: Frame, mount, index: int, axis=(1.0, 0.0, 0.0)):
        self.name, self.parent, self.index = name, parent, int(index)
        self.mount = torch.as_tensor(mount, dtype=torch.float64)
        a = torch.as_tensor(axis, dtype=torch.float64)
        self.axis = a / a.norm()

    def check(self, n: int) -> None:
        self.parent.check(n)
        if self.index >= n:
            raise RobotModelError(
                f"{self.name}: joint angle x[{self.index}] is out of range for n={n}"
            )

    def pose(self, x, y):
        rot = rotation_about(self.axis, x[self.index])
        local = homogeneous(rot, torch.zeros_like(rot[..., 0]))
        return self.parent.pose(x, y) @ self.mount.to(x) @ local


class FixedFrame(Frame):
    """A constant frame in the world (the world itself when ``matrix`` is None)."""

    def __init__(self, matrix=None, name: str = "world") -> None:
        self.matrix, self.name = _matrix(matrix), name

    def pose(self, x, y):
        return self.matrix.to(x)


def frame_poses(frames: Sequence[Frame], x: torch.Tensor, y: torch.Tensor) -> list[torch.Tensor]:
    """World poses of several frames, one FK call per robot (torch.func-compatible).

    Args:
        frames: frames.
        x: ``(n,)`` state.
        y: ``(p,)`` scene.

    Returns:
        ``(4, 4)`` per frame.
    """
    out: list[torch.Tensor | None] = [None] * len(frames)
    groups: dict[tuple, list[tuple[int, LinkFrame]]] = {}
    for i, f in enumerate(frames):
        if isinstance(f, LinkFrame):
            groups.setdefault((id(f.robot), tuple(f.indices)), []).append((i, f))
        else:
            out[i] = f.pose(x, y)
    for members in groups.values():
        first = members[0][1]
        links = tuple(dict.fromkeys(f.link for _, f in members))
        poses = first.robot.link_poses(first.joints(x), links)
        for i, f in members:
            out[i] = poses[links.index(f.link)]
    return out  # type: ignore[return-value]


# ----------------------------------------------------------------------------- layout
class StateLayout:
    """Named slices of the state vector ``x``.

    The robot's joints come first (when a robot is given), then each object's
    DoFs in order, then any extra named blocks.

    Args:
        robot: the robot whose joints start the state (None: no robot).
        objects: objects whose DoFs follow.
        extra: further ``(name, size)`` blocks.
        robot_name: slice name of the robot's joints.

    Raises:
        RobotModelError: duplicate names.

    Example:
        >>> layout = StateLayout(arm, [PlanarBody("box", height=0.05), Hinge("door")])
        >>> layout.slice("box"), layout.dim
        (slice(7, 10, None), 11)
    """

    def __init__(
        self,
        robot: Robot | None = None,
        objects: Sequence[ObjectModel] = (),
        extra: Sequence[tuple[str, int]] = (),
        robot_name: str = "robot",
    ) -> None:
        self.robot = robot
        self.robot_name = robot_name
        self.objects = {o.name: o for o in objects}
        blocks: list[tuple[str, int, tuple[str, ...]]] = []
        if robot is not None:
            blocks.append((robot_name, robot.n_joints, tuple(robot.joint_names)))
        for o in objects:
            blocks.append((o.name, o.dof, o.dof_names or tuple(str(i) for i in range(o.dof))))
        for name, size in extra:
            blocks.append((name, int(size), tuple(str(i) for i in range(int(size)))))
        names = [b[0] for b in blocks]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise RobotModelError(f"state layout names must be unique; repeated: {dup}")
        self._slices: dict[str, slice] = {}
        self._coord_names: list[str] = []
        start = 0
        for name, size, parts in blocks:
            self._slices[name] = slice(start, start + size)
            self._coord_names += [f"{name}.{p}" for p in parts]
            start += size
        self.dim: int = start

    @property
    def names(self) -> list[str]:
        """Block names in state order."""
        return list(self._slices)

    @property
    def coordinate_names(self) -> list[str]:
        """One name per state coordinate, ``"block.part"`` (e.g. ``"box.theta"``)."""
        return list(self._coord_names)

    def slice(self, name: str) -> slice:
        """The slice of block ``name``.

        Raises:
            RobotModelError: unknown name (the message lists the blocks).
        """
        try:
            return self._slices[name]
        except KeyError:
            raise RobotModelError(
                f"unknown state block {name!r}; blocks are {self.names}"
            ) from None

    def indices(self, name: str) -> list[int]:
        """State coordinates of block ``name``."""
        s = self.slice(name)
        return list(range(s.start, s.stop))

    def take(self, x: torch.Tensor, name: str) -> torch.Tensor:
        """``x[..., slice(name)]``."""
        return x[..., self.slice(name)]

    def frame(self, name: str) -> Frame:
        """The frame of a robot link or of an object of the state.

        Args:
            name: a link name of the robot or an object name.

        Raises:
            RobotModelError: unknown or ambiguous name (lists the valid ones).
        """
        is_obj = name in self.objects
        robot = self.robot
        is_link = robot is not None and name in robot.link_names
        if is_obj and is_link:
            raise RobotModelError(f"{name!r} is both a robot link and an object; rename one")
        if is_obj:
            return ObjectFrame(self.objects[name], self.slice(name).start)
        if robot is not None and is_link:
            return LinkFrame(robot, name, self.indices(self.robot_name))
        links = self.robot.link_names if self.robot is not None else []
        raise RobotModelError(
            f"unknown frame {name!r}; objects are {list(self.objects)}, robot links are {links}"
        )

    def describe(self) -> str:
        """A short text table of the blocks."""
        rows = [f"{'block':<12} {'coords':<10} parts"]
        for name, s in self._slices.items():
            parts = ", ".join(c.split(".", 1)[1] for c in self._coord_names[s])
            rows.append(f"{name:<12} {f'{s.start}..{s.stop - 1}':<10} {parts}")
        return "\n".join(rows)

    def __repr__(self) -> str:
        body = ", ".join(f"{n}={s.start}:{s.stop}" for n, s in self._slices.items())
        return f"StateLayout({body})"
