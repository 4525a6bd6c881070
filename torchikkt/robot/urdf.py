"""Robot models from URDF: joint names, limits and torch.func-compatible forward kinematics.

:class:`Robot` parses a URDF once with yourdfpy (meshes are never required) and
keeps a pytorch-kinematics chain built from the same text for users who want its
tools (Jacobians, IK). Forward kinematics itself is our own pure-torch code, in
:class:`~torchikkt.robot.forward_kinematics.KinematicTree`, the base class of
:class:`Robot` (its module docstring says why and how). Where the files come from (the
shipped models, ``package://`` mesh names) is :mod:`torchikkt.robot.model_files`.
"""

from __future__ import annotations

import io
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from ..errors import RobotModelError
from .forward_kinematics import ChainFactor, KinematicTree, URDFJoint, joint_motion
from .model_files import resolve_filename, shipped_models, shipped_urdf

__all__ = [
    "ChainFactor",
    "KinematicTree",
    "Robot",
    "RobotModelError",
    "resolve_filename",
    "shipped_models",
    "shipped_urdf",
]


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


class Robot(KinematicTree):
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
        self._plans = {}
        self._tensors = {}
        self.held: dict[str, float] = {}  # joints held fixed by reduced(): name -> value

    def _build_tree(self, model, where: str) -> None:
        links = [link.name for link in model.robot.links]
        joints: dict[str, URDFJoint] = {}
        parent_joint: dict[str, URDFJoint] = {}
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
            joint = URDFJoint(
                j.name, kind, j.parent, j.child, origin, axis / max(norm, 1e-300), mimic
            )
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
        joints_map: dict[str, URDFJoint] = {}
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
                motion = jt.origin @ joint_motion(jt, value)
                jt = URDFJoint(jn, "fixed", jt.parent, jt.child, motion, jt.axis, None)
            joints_map[jn] = jt
        new._joints = joints_map
        new._parent_joint = {j.child: j for j in joints_map.values()}
        new._joint_names = keep
        new._limits = [self._limits[self._joint_names.index(j)] for j in keep]
        new._plans, new._tensors = {}, {}
        new.held = dict(getattr(self, "held", {}), **held)
        return new

    def __repr__(self) -> str:
        return (
            f"Robot(name={self.name!r}, n_joints={self.n_joints}, links={len(self._link_names)}, "
            f"root={self.root_link!r}" + (f", held={sorted(self.held)})" if self.held else ")")
        )
