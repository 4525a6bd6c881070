"""Robot models from URDF: joint names, limits and torch.func-compatible forward kinematics.

:class:`Robot` parses a URDF once with yourdfpy (meshes are never required) and
keeps a pytorch-kinematics chain built from the same text for users who want its
tools (Jacobians, IK). Forward kinematics itself is our own pure-torch code,
because the chain's FK writes in place into a preallocated tensor, which
``torch.func.vmap`` rejects, and its default backward is a custom autograd
function that ``torch.func.jacrev`` cannot trace.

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

import io
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from ..errors import RobotModelError
from ..problem.reuse import made_in_transform

_MODELS = Path(__file__).resolve().parent / "models"


def shipped_urdf(name: str) -> Path:
    """Path of a URDF shipped with torchikkt.

    Args:
        name: model name with or without ``.urdf``: ``"iiwa7"`` (7-DoF arm with
            KUKA LBR iiwa 14 kinematics) or ``"hand2f"`` (10-DoF two-finger planar
            hand for the box task).

    Returns:
        Path to the file inside the installed package.

    Raises:
        RobotModelError: for an unknown name (the message lists the shipped ones).
    """
    stem = name[:-5] if name.endswith(".urdf") else name
    path = _MODELS / f"{stem}.urdf"
    if not path.is_file():
        raise RobotModelError(
            f"no shipped robot model named {name!r}; available: {shipped_models()}"
        )
    return path


def shipped_models() -> list[str]:
    """Names of the shipped URDF models (for :func:`shipped_urdf`)."""
    return sorted(p.stem for p in _MODELS.glob("*.urdf"))


def resolve_filename(
    fname: str,
    base_dir: str | os.PathLike | None,
    packages: Mapping[str, str | os.PathLike] | None = None,
) -> str:
    """Map a file name written in a URDF to a file on disk.

    ``package://pkg/rest`` is looked up in ``packages``, then in a folder named
    ``pkg`` among the URDF folder and its parents, then in ``ROS_PACKAGE_PATH``;
    ``file://`` is stripped; relative names are taken relative to the URDF folder.

    Args:
        fname: the ``filename`` attribute of a ``<mesh>``.
        base_dir: folder of the URDF file (None: the working directory).
        packages: package name → folder.

    Returns:
        The resolved path when a file exists there, else ``fname`` unchanged.
    """
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    candidates: list[Path] = []
    if fname.startswith("package://"):
        pkg, _, rest = fname[len("package://") :].partition("/")
        if packages and pkg in packages:
            candidates.append(Path(packages[pkg]) / rest)
        for folder in (base, *base.resolve().parents):
            if folder.name == pkg:
                candidates.append(folder / rest)
            candidates.append(folder / pkg / rest)
        for root in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
            if root:
                candidates.append(Path(root) / pkg / rest)
        candidates.append(base / rest)
    elif fname.startswith("file://"):
        candidates.append(Path(fname[len("file://") :]))
    else:
        p = Path(fname)
        candidates.append(p if p.is_absolute() else base / p)
    for c in candidates:
        if c.is_file():
            return str(c)
    return fname


@dataclass(frozen=True)
class _Joint:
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


def _check_tree(root: ET.Element, where: str) -> None:
    """Check that the URDF's joints form one tree over its links.

    Raises:
        RobotModelError: a joint names a missing link, a link has two parents, the
            links do not have exactly one root, a cycle (attached or detached), or a
            joint limit with ``lower > upper``.
    """
    links = [str(el.get("name")) for el in root.findall("link")]
    known = set(links)
    parent: dict[str, str] = {}
    for j in root.findall("joint"):
        name = j.get("name")
        ends = {}
        for tag in ("parent", "child"):
            el = j.find(tag)
            link = None if el is None else el.get("link")
            if link is None:
                raise RobotModelError(
                    f"{where}: joint {name!r} has no <{tag} link=...>; every joint needs a "
                    f"parent and a child link"
                )
            if link not in known:
                raise RobotModelError(
                    f"{where}: joint {name!r} names {tag} link {link!r}, which is not a "
                    f"<link> of the file (links: {', '.join(str(n) for n in links)}); add the "
                    f"link or fix the joint"
                )
            ends[tag] = link
        if ends["child"] in parent:
            raise RobotModelError(
                f"{where}: link {ends['child']!r} has two parent joints; a URDF is a tree"
            )
        parent[ends["child"]] = ends["parent"]
        lim = j.find("limit")
        if lim is not None and j.get("type") != "continuous":
            try:
                lo, hi = float(lim.get("lower", "0")), float(lim.get("upper", "0"))
            except ValueError as e:
                raise RobotModelError(f"{where}: joint {name!r}: bad limit ({e})") from e
            if lo > hi:
                raise RobotModelError(
                    f"{where}: joint {name!r} has limit lower={lo:g} > upper={hi:g}; swap them"
                )
    for start in links:  # walk up from every link: a revisit is a cycle
        seen = [start]
        link = start
        while link in parent:
            link = parent[link]
            if link in seen:
                cycle = seen[seen.index(link) :] + [link]
                raise RobotModelError(
                    f"{where}: the joints form a cycle {' -> '.join(reversed(cycle))}; a URDF "
                    f"is a tree: remove one joint of the cycle"
                )
            seen.append(link)
    roots = [n for n in links if n not in parent]
    if len(roots) != 1:
        raise RobotModelError(
            f"{where}: a URDF needs exactly one root link (a link no joint has as child), "
            f"found {roots or 'none'}; connect the extra roots with joints"
        )


def _motion(joint: _Joint, q: float) -> np.ndarray:
    """``(4, 4)`` motion of a revolute or prismatic joint at position ``q``."""
    m = np.eye(4)
    if joint.kind == "revolute":
        k = _skew(joint.axis)
        m[:3, :3] += np.sin(q) * k + (1.0 - np.cos(q)) * (k @ k)
    else:
        m[:3, 3] = q * joint.axis
    return m


class Robot:
    """A kinematic tree loaded from a URDF.

    The joint vector ``q (n,)`` holds the actuated joints (revolute, continuous,
    prismatic; mimic joints follow their leader) in the order of the URDF file,
    the same order yourdfpy uses.

    Args:
        urdf: path of a ``.urdf`` file.
        packages: package name → folder, to resolve ``package://`` mesh paths.
        load_meshes: let yourdfpy load the visual meshes (for display only; a
            mesh that cannot be loaded never fails the model).

    Raises:
        RobotModelError: missing file, malformed URDF, not a tree (several root links,
            a cycle, a joint to a missing link), a joint limit with lower > upper, or an
            unsupported joint type (floating, planar).

    Example:
        >>> arm = Robot(shipped_urdf("iiwa7"))
        >>> arm.fk(torch.zeros(3, 51, 7, dtype=torch.float64), ["ee"])["ee"].shape
        torch.Size([3, 51, 4, 4])
    """

    def __init__(
        self,
        urdf: str | os.PathLike,
        *,
        packages: Mapping[str, str | os.PathLike] | None = None,
        load_meshes: bool = False,
    ) -> None:
        path = Path(urdf)
        if not path.is_file():
            raise RobotModelError(
                f"URDF file not found: {str(path)!r}; pass the path of a .urdf file, or use "
                f"shipped_urdf(name) for a shipped model ({', '.join(shipped_models())})"
            )
        self._init(path.read_text(), path.resolve().parent, packages or {}, load_meshes, path)

    @classmethod
    def from_string(
        cls,
        text: str,
        *,
        base_dir: str | os.PathLike | None = None,
        packages: Mapping[str, str | os.PathLike] | None = None,
        load_meshes: bool = False,
    ) -> Robot:
        """Build a robot from URDF text.

        Args:
            text: the URDF XML.
            base_dir: folder that relative mesh paths refer to.
            packages: package name → folder for ``package://`` paths.
            load_meshes: see :class:`Robot`.

        Returns:
            The :class:`Robot`.
        """
        self = cls.__new__(cls)
        base = Path(base_dir) if base_dir is not None else Path.cwd()
        self._init(text, base, packages or {}, load_meshes, None)
        return self

    def _init(self, text, base_dir, packages, load_meshes, path) -> None:
        import yourdfpy

        self.path: Path | None = path
        self.urdf_text: str = text
        self.base_dir: Path = base_dir
        self.packages = dict(packages)

        def handler(fname: str) -> str:
            return resolve_filename(fname, base_dir, self.packages)

        where = str(path) if path is not None else "<string>"
        # A URDF needs no document type: entity declarations are refused before any parser
        # sees them (an entity-expansion bomb, "billion laughs", or external entities that
        # read local files; yourdfpy's lxml would resolve them)
        if re.search(r"<!\s*(DOCTYPE|ENTITY)", text, flags=re.IGNORECASE):
            raise RobotModelError(
                f"cannot load URDF {where}: it declares a document type or entities "
                f"(<!DOCTYPE / <!ENTITY); a URDF needs none, and they are refused for safety "
                f"(entity-expansion bombs, external entities): remove the declarations"
            )
        try:  # yourdfpy silently "recovers" broken XML; reject it here instead
            root = ET.fromstring(text)
        except ET.ParseError as e:
            raise RobotModelError(f"cannot parse URDF {where}: malformed XML ({e})") from e
        if root.tag != "robot" or root.find("link") is None:
            raise RobotModelError(
                f"{where} is not a URDF: expected a <robot> element with at least one <link>, "
                f"got <{root.tag}>"
            )
        _check_tree(root, where)  # before yourdfpy, which fails obscurely or hangs otherwise
        kwargs = dict(build_scene_graph=True, filename_handler=handler, mesh_dir=str(base_dir))
        try:
            try:
                model = yourdfpy.URDF.load(
                    io.BytesIO(text.encode()), load_meshes=load_meshes, **kwargs
                )
            except Exception:
                if not load_meshes:
                    raise
                model = yourdfpy.URDF.load(io.BytesIO(text.encode()), load_meshes=False, **kwargs)
        except Exception as e:  # yourdfpy raises many types; report one
            raise RobotModelError(f"cannot parse URDF {where}: {type(e).__name__}: {e}") from e
        self.urdf = model
        self.name: str = model.robot.name
        self._build_tree(model, where)
        self._plans: dict[tuple[str, ...], _Plan] = {}
        self._tensors: dict[tuple, tuple] = {}
        self.held: dict[str, float] = {}  # joints held fixed by reduced(): name -> value

    def _build_tree(self, model, where: str) -> None:
        links = [link.name for link in model.robot.links]
        joints: dict[str, _Joint] = {}
        parent_joint: dict[str, _Joint] = {}
        for j in model.robot.joints:
            kind = {"continuous": "revolute"}.get(j.type, j.type)
            if kind not in ("revolute", "prismatic", "fixed"):
                raise RobotModelError(
                    f"{where}: joint {j.name!r} has type {j.type!r}; supported types are "
                    f"revolute, continuous, prismatic and fixed"
                )
            for end in (j.parent, j.child):
                if end not in links:
                    raise RobotModelError(
                        f"{where}: joint {j.name!r} refers to unknown link {end!r}"
                    )
            if j.child in parent_joint:
                raise RobotModelError(f"{where}: link {j.child!r} has two parent joints")
            axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, float)
            norm = float(np.linalg.norm(axis))
            if kind != "fixed" and norm == 0.0:
                raise RobotModelError(f"{where}: joint {j.name!r} has a zero axis")
            origin = np.eye(4) if j.origin is None else np.asarray(j.origin, float)
            mimic = None
            if j.mimic is not None:
                mimic = (
                    j.mimic.joint,
                    float(j.mimic.multiplier or 1.0),
                    float(j.mimic.offset or 0.0),
                )
            joint = _Joint(j.name, kind, j.parent, j.child, origin, axis / max(norm, 1e-300), mimic)
            joints[j.name] = joint
            parent_joint[j.child] = joint
        roots = [name for name in links if name not in parent_joint]
        if len(roots) != 1:
            raise RobotModelError(
                f"{where}: a URDF needs exactly one root link, found {roots or 'none (a cycle)'}"
            )
        self.root_link: str = roots[0]
        self._joints = joints
        self._parent_joint = parent_joint
        self._link_names = links
        self._joint_names = [
            j.name for j in model.robot.joints if j.type != "fixed" and j.mimic is None
        ]
        self._limits = []
        for j in model.robot.joints:
            if j.name in self._joint_names:
                lim = j.limit
                lo = (
                    -np.inf
                    if lim is None or lim.lower is None or j.type == "continuous"
                    else lim.lower
                )
                hi = (
                    np.inf
                    if lim is None or lim.upper is None or j.type == "continuous"
                    else lim.upper
                )
                vel = np.inf if lim is None or lim.velocity is None else lim.velocity
                self._limits.append((float(lo), float(hi), float(vel)))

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

    def joint_limits(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Position limits from the URDF (``±inf`` for continuous or unlimited joints).

        Returns:
            ``lower (n,)``, ``upper (n,)``.
        """
        lim = torch.tensor([(lo, hi) for lo, hi, _ in self._limits], dtype=dtype, device=device)
        lim = lim.reshape(self.n_joints, 2)
        return lim[:, 0].clone(), lim[:, 1].clone()

    def velocity_limits(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """Velocity limits ``(n,)`` from the URDF (``inf`` where none is given)."""
        return torch.tensor([v for _, _, v in self._limits], dtype=dtype, device=device)

    @cached_property
    def chain(self):
        """The pytorch-kinematics chain (float64) built from the same URDF text.

        Its joint order is ``chain.get_joint_parameter_names()``; it is not used by
        :meth:`fk` (see the module docstring) and is built on first access.
        """
        import pytorch_kinematics as pk

        return pk.build_chain_from_urdf(self.urdf_text).to(dtype=torch.float64)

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

    def reduced(
        self,
        joints: Sequence[str] | None = None,
        *,
        tip: str | None = None,
        fixed: Mapping[str, float] | None = None,
    ) -> Robot:
        """The same robot with only some joints actuated; the others held at fixed values.

        The reduced robot's joint vector ``q (n',)`` holds the chosen joints in the order
        given (``joints``) or root to tip (``tip``). Every other actuated joint becomes a
        fixed joint at its value in ``fixed`` (default 0, clamped into its URDF limits), and
        mimic joints of a held joint are held too. So the Franka Panda URDF (7 arm joints
        and 2 finger joints, one of them a mimic) becomes a 7-DoF arm with
        ``reduced(tip="panda_link8")`` or ``reduced(joints=[...], fixed={"panda_finger_joint1":
        0.04})``. Links, collision geometry and names stay those of the full model.

        Args:
            joints: names of the joints to keep actuated.
            tip: keep the actuated joints on the path from the root to this link (with
                ``joints`` too: every named joint must lie on that path).
            fixed: values of held joints (joint name → position); naming a kept joint is an
                error.

        Returns:
            A new :class:`Robot` (this one is unchanged).

        Raises:
            RobotModelError: unknown names, a joint named twice, a named joint off the
                tip's path, a fixed value for a kept joint, or nothing chosen.
        """
        if joints is None and tip is None:
            raise RobotModelError(
                f"{self.name}: reduced() needs the joints to keep (joints=[...]) or a tip link "
                f"(tip=...); actuated joints are {self._joint_names}"
            )
        path = self.chain_joints(tip) if tip is not None else None
        if joints is None:
            keep = list(path or ())  # tip is given here (checked above)
        else:
            keep = [str(j) for j in joints]
            for j in keep:
                self.joint_index(j)
            dup = sorted({j for j in keep if keep.count(j) > 1})
            if dup:
                raise RobotModelError(f"{self.name}: joints named more than once: {dup}")
            if path is not None:
                off = [j for j in keep if j not in path]
                if off:
                    raise RobotModelError(
                        f"{self.name}: joints {off} are not on the path to {tip!r} ({path})"
                    )
        if not keep:
            raise RobotModelError(f"{self.name}: no actuated joint on the path to {tip!r}")
        values = {str(k): float(v) for k, v in (fixed or {}).items()}
        for j in values:
            self.joint_index(j)
        clash = sorted(set(values) & set(keep))
        if clash:
            raise RobotModelError(
                f"{self.name}: joints {clash} are kept actuated and cannot also be fixed"
            )
        held: dict[str, float] = {}
        for name, (lo, hi, _) in zip(self._joint_names, self._limits):
            if name not in keep:
                held[name] = float(np.clip(values.get(name, 0.0), lo, hi))
        new = type(self).__new__(type(self))
        new.__dict__.update(
            {k: v for k, v in self.__dict__.items() if k not in ("chain", "_plans", "_tensors")}
        )
        joints_map: dict[str, _Joint] = {}
        for jn, jt in self._joints.items():
            value = None
            mimic = jt.mimic
            if jt.kind != "fixed" and jn in held:
                value = held[jn]
            elif jt.kind != "fixed" and mimic is not None and mimic[0] in held:
                value = mimic[1] * held[mimic[0]] + mimic[2]
            elif jt.kind != "fixed" and mimic is not None and mimic[0] not in self._joint_names:
                value = mimic[2]  # a mimic of a non-actuated joint sits at its offset
            if value is not None:
                motion = jt.origin @ _motion(jt, value)
                jt = _Joint(jn, "fixed", jt.parent, jt.child, motion, jt.axis, None)
            joints_map[jn] = jt
        new._joints = joints_map
        new._parent_joint = {j.child: j for j in joints_map.values()}
        new._joint_names = keep
        new._limits = [self._limits[self._joint_names.index(j)] for j in keep]
        new._plans, new._tensors = {}, {}
        new.held = dict(getattr(self, "held", {}), **held)
        return new

    # --------------------------------------------------------------------- FK
    def _factor(self, prefix: np.ndarray, joint: _Joint | None) -> tuple:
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
        chain: list[_Joint] = []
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

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n_joints={self.n_joints}, links={len(self._link_names)}, "
            f"root={self.root_link!r}" + (f", held={sorted(self.held)})" if self.held else ")")
        )
