"""The ``robot:`` section of a recipe: the robot, the objects of the state, named frames.

:func:`robot_scene` turns the section (described in :mod:`torchikkt.robot.recipe`) into a
:class:`RobotScene`, which the robot term types (:mod:`torchikkt.robot.recipe_terms`) read
frames and state blocks from. The small parsers of recipe values (:func:`check_keys`,
:func:`pose_matrix`, :func:`float_list`, :func:`scene_slice`) are shared with them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError
from .model_files import find_urdf, shipped_models, shipped_urdf
from .objects import (
    AttachedHinge,
    FixedFrame,
    Frame,
    Hinge,
    LinkFrame,
    ObjectModel,
    PlanarBody,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    Translation,
)
from .urdf import Robot, RobotModelError

ROBOT_KEYS = (
    *("model", "urdf", "package", "tip", "joints", "fixed"),
    *("objects", "extra", "frames", "ee"),
)


def check_keys(spec: Mapping, allowed: Sequence[str], where: str) -> None:
    """Raise :class:`ConfigError` naming the keys of ``spec`` not in ``allowed``."""
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; allowed: {sorted(allowed)}")


def load_robot(section: Mapping[str, Any], base_dir: Path | None = None) -> Robot:
    """The (reduced) :class:`Robot` of a ``robot:`` section.

    Args:
        section: the section (keys ``model`` | ``urdf`` [+ ``package``], ``tip``,
            ``joints``, ``fixed``).
        base_dir: folder that a relative ``urdf`` path is taken from (the recipe's).

    Raises:
        ConfigError, RobotModelError: a bad section, a missing file or package, unknown
            joints or links.
    """
    model, urdf, package = section.get("model"), section.get("urdf"), section.get("package")
    if (model is None) == (urdf is None):
        raise ConfigError(
            f"robot: give exactly one of 'model' (a shipped robot: {shipped_models()}) or "
            f"'urdf' (a URDF path, relative to the recipe, or inside 'package')"
        )
    if model is not None:
        if package is not None:
            raise ConfigError("robot: 'package' goes with 'urdf' (a path inside the package)")
        path = shipped_urdf(str(model))
    elif package is not None:
        path = find_urdf(str(urdf), package=str(package))
    else:
        path = Path(str(urdf))
        if not path.is_absolute() and not path.is_file() and base_dir is not None:
            path = Path(base_dir) / path
    robot = Robot(path)
    tip, joints, fixed = section.get("tip"), section.get("joints"), section.get("fixed")
    if fixed is not None and not isinstance(fixed, Mapping):
        raise ConfigError(f"robot.fixed must map joint names to values, got {fixed!r}")
    if tip is None and joints is None:
        if fixed:
            raise ConfigError("robot.fixed needs robot.tip or robot.joints (the joints kept)")
        return robot
    return robot.reduced(
        None if joints is None else [str(j) for j in joints],
        tip=None if tip is None else str(tip),
        fixed=fixed,
    )


def pose_matrix(spec: Any, where: str) -> torch.Tensor:
    """A ``(4, 4)`` pose from a 4x4 list or ``{position, rpy | rotation | matrix}``."""
    if spec is None:
        return torch.eye(4, dtype=torch.float64)
    if not isinstance(spec, Mapping):
        m = torch.as_tensor(spec, dtype=torch.float64)
        if m.shape != (4, 4):
            raise ConfigError(f"{where}: a pose is a 4x4 matrix or {{position, rpy}}, got {spec}")
        return m
    check_keys(spec, ("position", "rpy", "rotation", "matrix"), where)
    if "matrix" in spec:
        if len(spec) > 1:
            raise ConfigError(f"{where}: 'matrix' excludes position / rpy / rotation")
        return pose_matrix(spec["matrix"], where)
    if "rpy" in spec and "rotation" in spec:
        raise ConfigError(f"{where}: give 'rpy' or 'rotation', not both")
    mat = np.eye(4)
    if "rpy" in spec:
        r, p, yw = (float(v) for v in float_list(spec["rpy"], 3, f"{where}.rpy"))
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(yw), np.sin(yw)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        mat[:3, :3] = rz @ ry @ rx  # URDF convention: fixed axes x, then y, then z
    if "rotation" in spec:
        rot = np.asarray(spec["rotation"], dtype=float)
        if rot.shape != (3, 3):
            raise ConfigError(f"{where}.rotation must be 3x3")
        mat[:3, :3] = rot
    if "position" in spec:
        mat[:3, 3] = float_list(spec["position"], 3, f"{where}.position")
    return torch.as_tensor(mat, dtype=torch.float64)


def float_list(v: Any, n: int, where: str) -> list[float]:
    """``n`` numbers from a list (:class:`ConfigError` naming ``where`` otherwise)."""
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise ConfigError(f"{where}: expected {n} numbers, got {len(out)}")
    return out


def scene_slice(v: Any, where: str, size: int | None = None) -> SceneSlice:
    """A :class:`SceneSlice` from ``[start, stop]``."""
    if not isinstance(v, Sequence) or isinstance(v, str) or len(v) != 2:
        raise ConfigError(f"{where}: a slice of y is [start, stop], got {v!r}")
    try:
        s = SceneSlice(int(v[0]), int(v[1]))
    except RobotModelError as err:
        raise ConfigError(f"{where}: {err}") from None
    if size is not None and s.size != size:
        raise ConfigError(f"{where}: expected {size} entries of y, got [{s.start}, {s.stop}]")
    return s


OBJECT_TYPES: dict[str, type[ObjectModel]] = {
    "planar": PlanarBody,
    "hinge": Hinge,
    "slide": Slide,
    "translation": Translation,
}


def build_object(spec: Any, where: str, name: str | None = None) -> ObjectModel:
    """An :class:`ObjectModel` from ``{type: planar | hinge | slide | translation, ...}``.

    Keys: ``name``, ``frame`` (base pose), ``base_offset`` (``[a, b]``: 3 entries of ``y``
    added to the base position), and per type ``height`` (planar), ``axis`` (hinge, slide),
    ``offset`` (slide). A bare type string is that type with defaults.
    """
    if isinstance(spec, str):
        spec = {"type": spec}
    if not isinstance(spec, Mapping) or "type" not in spec:
        raise ConfigError(f"{where}: an object is {{type: {'|'.join(OBJECT_TYPES)}, ...}}")
    kind = spec["type"]
    if kind not in OBJECT_TYPES:
        raise ConfigError(f"{where}: unknown object type {kind!r}; known: {sorted(OBJECT_TYPES)}")
    extra = {"planar": ("height",), "hinge": ("axis",), "slide": ("axis", "offset")}
    check_keys(spec, ("type", "name", "frame", "base_offset", *extra.get(kind, ())), where)
    obj_name = spec.get("name", name)
    if obj_name is None:
        raise ConfigError(f"{where}: an object of the state needs a 'name'")
    kwargs: dict[str, Any] = {"frame": pose_matrix(spec.get("frame"), f"{where}.frame")}
    if spec.get("base_offset") is not None:
        kwargs["base_offset"] = scene_slice(spec["base_offset"], f"{where}.base_offset", 3)
    for k in extra.get(kind, ()):
        if k in spec:
            kwargs[k] = float_list(spec[k], 3, f"{where}.{k}") if k == "axis" else float(spec[k])
    try:
        return OBJECT_TYPES[kind](str(obj_name), **kwargs)
    except RobotModelError as err:
        raise ConfigError(f"{where}: {err}") from None


@dataclass
class RobotScene:
    """What a recipe's terms refer to: the robot, the state layout and named frames.

    Attributes:
        robot: the (reduced) robot, or None for a state of objects only.
        layout: the :class:`~torchikkt.robot.StateLayout` (joints, objects, extra blocks).
        frames: the named frames of the section's ``frames:``.
        ee: the frame and point ``(3,)`` that plots draw (the ``ee`` key; by default the
            tip link, else the robot's last link; None without a robot).
        frames_used: the names of ``frames`` looked up so far (by terms or other frames).
    """

    robot: Robot | None
    layout: StateLayout
    frames: dict[str, Frame]
    ee: tuple[Frame, torch.Tensor] | None = None
    frames_used: set[str] = field(default_factory=set, repr=False, compare=False)

    @property
    def state_dim(self) -> int:
        """Size ``n`` of the state."""
        return self.layout.dim

    def indices(self, spec: Any, where: str) -> list[int]:
        """State coordinates from a block name or a list of ints."""
        if isinstance(spec, str):
            try:
                return self.layout.indices(spec)
            except RobotModelError as err:
                raise ConfigError(f"{where}: {err}") from None
        try:
            return [int(i) for i in spec]
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: indices are a block name or a list of ints") from None

    def frame(self, spec: Any, where: str) -> Frame:
        """A :class:`~torchikkt.robot.Frame` from its recipe form (see the module docstring)."""
        if isinstance(spec, str):
            if spec in self.frames:
                self.frames_used.add(spec)
                return self.frames[spec]
            if spec == "world":
                return FixedFrame()
            try:
                return self.layout.frame(spec)
            except RobotModelError as err:
                raise ConfigError(
                    f"{where}: {err}; named frames are {sorted(self.frames)}"
                ) from None
        if not isinstance(spec, Mapping):
            raise ConfigError(f"{where}: a frame is a name or a mapping, got {spec!r}")
        if "link" in spec:
            check_keys(spec, ("link",), where)
            if self.robot is None:
                raise ConfigError(f"{where}: a link frame needs robot.model or robot.urdf")
            try:
                return LinkFrame(self.robot, str(spec["link"]), self.layout.indices("robot"))
            except RobotModelError as err:
                raise ConfigError(f"{where}: {err}") from None
        if "object" in spec:
            check_keys(spec, ("object",), where)
            name = str(spec["object"])
            if name not in self.layout.objects:
                raise ConfigError(
                    f"{where}: unknown object {name!r}; objects are {list(self.layout.objects)}"
                )
            return self.layout.frame(name)
        if "scene" in spec:
            check_keys(spec, ("scene", "y_slice", "name"), where)
            obj = build_object(spec["scene"], f"{where}.scene", str(spec.get("name", "scene")))
            if "y_slice" not in spec:
                raise ConfigError(f"{where}: a scene frame reads its DoFs from y: add y_slice")
            dofs = scene_slice(spec["y_slice"], f"{where}.y_slice", obj.dof)
            return SceneFrame(obj, dofs)
        if "hinge_on" in spec:
            check_keys(spec, ("hinge_on", "mount", "index", "axis", "name"), where)
            idx = self.indices(
                [spec["index"]] if isinstance(spec.get("index"), int) else spec.get("index", ""),
                f"{where}.index",
            )
            if len(idx) != 1:
                raise ConfigError(f"{where}.index: one state coordinate (the joint angle)")
            parent = self.frame(spec["hinge_on"], f"{where}.hinge_on")
            axis = float_list(spec.get("axis", (1.0, 0.0, 0.0)), 3, f"{where}.axis")
            mount = pose_matrix(spec.get("mount"), f"{where}.mount")
            return AttachedHinge(str(spec.get("name", "hinge")), parent, mount, idx[0], axis)
        if set(spec) & {"position", "rpy", "rotation", "matrix"}:
            return FixedFrame(pose_matrix(spec, where), "fixed")
        raise ConfigError(
            f"{where}: a frame mapping has one of link, object, scene, hinge_on, or a fixed "
            f"pose (position / rpy / rotation / matrix); got keys {sorted(spec)}"
        )

    def expand(self, spec: Mapping[str, Any], where: str) -> dict[str, Any]:
        """A term spec with a block name under ``indices`` replaced by its coordinates."""
        out = dict(spec)
        if isinstance(out.get("indices"), str):
            out["indices"] = self.indices(out["indices"], f"{where}.indices")
        return out


def robot_scene(
    section: Mapping[str, Any], base_dir: Path | None = None, where: str = "robot"
) -> RobotScene:
    """The :class:`RobotScene` of a recipe's ``robot:`` section (see the module docstring).

    Raises:
        ConfigError, RobotModelError: a bad section.
    """
    if not isinstance(section, Mapping):
        raise ConfigError(f"{where}: expected a mapping, got {type(section).__name__}")
    check_keys(section, ROBOT_KEYS, where)
    has_model = section.get("model") is not None or section.get("urdf") is not None
    robot = load_robot(section, base_dir) if has_model or section.get("package") else None
    if robot is None:  # the keys about the robot's joints and end effector need one
        loose = [k for k in ("tip", "joints", "fixed", "ee") if section.get(k) not in (None, {})]
        if loose:
            raise ConfigError(
                f"{where}.{loose[0]} is about a robot, and the section has none (a state of "
                f"objects only): add robot.model or robot.urdf, or remove {loose[0]}"
            )
    objects = [
        build_object(o, f"{where}.objects[{i}]") for i, o in enumerate(section.get("objects") or [])
    ]
    extra = section.get("extra") or {}
    if not isinstance(extra, Mapping):
        raise ConfigError(f"{where}.extra maps block names to sizes, e.g. {{handle: 1}}")
    try:
        layout = StateLayout(robot, objects, [(str(k), int(v)) for k, v in extra.items()])
    except RobotModelError as err:
        raise ConfigError(f"{where}: {err}") from None
    scene = RobotScene(robot, layout, {})
    frames = section.get("frames") or {}
    if not isinstance(frames, Mapping):
        raise ConfigError(f"{where}.frames maps names to frames")
    for name, fspec in frames.items():
        scene.frames[str(name)] = scene.frame(fspec, f"{where}.frames.{name}")
    if robot is not None:
        ee = section.get("ee") or {}
        if isinstance(ee, str):
            ee = {"link": ee}
        check_keys(ee, ("link", "point"), f"{where}.ee")
        link = ee.get("link") or section.get("tip") or robot.link_names[-1]
        point = torch.tensor(float_list(ee.get("point", (0, 0, 0)), 3, f"{where}.ee.point"))
        scene.ee = (scene.frame({"link": link}, f"{where}.ee"), point.double())
    return scene
