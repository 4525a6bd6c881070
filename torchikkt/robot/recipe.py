"""Robots in recipes: the ``robot:`` section and the robot term types.

A recipe's ``robot:`` section says which robot the state drives, which of its joints are
in the state, which objects follow them, and which named frames the terms may refer to::

    robot:
      model: iiwa7                  # a shipped model, or
      # urdf: robots/panda.urdf     # a URDF file (relative to the recipe), or
      # package: example_robot_data # a file inside an installed pip package
      # urdf: panda_description/urdf/panda.urdf
      tip: ee                       # keep the joints on the path to this link, and/or
      # joints: [joint_1, ...]      # name the joints to keep
      fixed: {}                     # values of the other joints (default 0, clamped)
      objects:                      # DoFs after the joints, in this order
        - {type: slide, name: drawer, axis: [-1, 0, 0], base_offset: [0, 3]}
      extra: {}                     # further named state blocks {name: size}
      frames:                       # named frames for the terms
        goal: {scene: translation, y_slice: [0, 3]}
      ee: {link: ee, point: [0, 0, 0.1]}   # what `torchikkt plan` draws

The state is ``[joints, object DoFs..., extra blocks...]``. :func:`robot_scene` turns the
section into a :class:`RobotScene`; the term types below (``position``, ``point_contact``,
``joint_limits``, ...) are registered with :func:`torchikkt.problem.register_term` when this
module is imported (``import torchikkt.robot`` does), and read frames and state blocks from
the scene that :func:`torchikkt.problem.build_term` passes them as ``context``.

Frames, wherever a term takes one, are written as a name (a robot link, an object, a frame
of ``frames:`` or ``world``) or a mapping: ``{link: NAME}``, ``{object: NAME}``,
``{position: [x, y, z], rpy: [r, p, y]}`` (fixed; or ``matrix: 4x4``), ``{scene: OBJECT,
y_slice: [a, b]}`` (an object pose read from ``y``, :class:`~torchikkt.robot.SceneFrame`),
``{hinge_on: FRAME, mount: POSE, index: BLOCK_OR_INT, axis: [...]}``
(:class:`~torchikkt.robot.AttachedHinge`). State indices are a list of ints or a block
name (``robot``, an object, an extra block).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError
from ..problem.registry import register_term
from ..problem.terms import Scaled, Term
from .constraints import (
    FixedDoF,
    JointLimits,
    MovementDirection,
    PointContact,
    PointOnPlane,
    Sphere,
    SphereCollision,
    link_spheres,
)
from .features import AxisAlignment, AxisDots, Position, RelativeOrientation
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
from .urdf import Robot, RobotModelError, shipped_models, shipped_urdf

ROBOT_KEYS = (
    *("model", "urdf", "package", "tip", "joints", "fixed"),
    *("objects", "extra", "frames", "ee"),
)

PIP_NAMES = {
    "example_robot_data": "example-robot-data",
    "pybullet_data": "pybullet",
    "robot_descriptions": "robot_descriptions",
}
"""Pip package of a Python module holding robot models (others: the module name)."""

_DATA_DIRS: dict[str, tuple[str, str]] = {
    # module -> (module to import, attribute): where the package keeps its model files
    "example_robot_data": ("example_robot_data.path", "EXAMPLE_ROBOT_DATA_MODEL_DIR"),
    "pybullet_data": ("pybullet_data", "getDataPath"),
}


def _keys(spec: Mapping, allowed: Sequence[str], where: str) -> None:
    unknown = sorted(set(spec) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}; allowed: {sorted(allowed)}")


_DISTRIBUTION_DIRS: dict[str, str] = {
    # module -> folder inside the pip distribution, for wheels that install data but no module
    # (PyPI's example-robot-data is a cmeel wheel: its URDFs live under cmeel.prefix/share)
    "example_robot_data": "cmeel.prefix/share/example-robot-data/robots",
}


def _distribution_data_dir(package: str, pip: str) -> Path | None:
    """The model folder of an installed distribution that carries no importable module."""
    if package not in _DISTRIBUTION_DIRS:
        return None
    try:
        dist = importlib.metadata.distribution(pip)
    except importlib.metadata.PackageNotFoundError:
        return None
    folder = Path(str(dist.locate_file(_DISTRIBUTION_DIRS[package])))
    return folder if folder.is_dir() else None


def package_dir(package: str) -> Path:
    """The folder where an installed Python package keeps its robot model files.

    Args:
        package: the importable module name (``example_robot_data``, ``pybullet_data``, or
            any package with URDF files inside it).

    Raises:
        RobotModelError: the package is not installed (the message names the pip package).
    """
    pip = PIP_NAMES.get(package, package.replace("_", "-"))
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        shared = _distribution_data_dir(package, pip)
        if shared is not None:
            return shared
        raise RobotModelError(
            f"robot.package {package!r} is not installed; install it with `pip install {pip}`, "
            f"or point robot.urdf at a URDF file"
        )
    if package in _DATA_DIRS:
        mod_name, attr = _DATA_DIRS[package]
        try:
            value = getattr(importlib.import_module(mod_name), attr)
        except (ImportError, AttributeError) as err:
            raise RobotModelError(
                f"robot.package {package!r} is installed but its model folder "
                f"({mod_name}.{attr}) cannot be read: {err}; reinstall it with "
                f"`pip install {pip}`"
            ) from None
        return Path(value() if callable(value) else value)
    if spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    if spec.origin is None:
        raise RobotModelError(
            f"robot.package {package!r} has no folder on disk to read a model from; point "
            f"robot.urdf at a URDF file instead"
        )
    return Path(spec.origin).parent


def find_urdf(path: str | Path, package: str | None = None) -> Path:
    """A URDF file, inside an installed Python package or on disk — what a recipe's
    ``robot: {package: ..., urdf: ...}`` reads, for Python code::

        from torchikkt.robot import Robot, find_urdf

        urdf = find_urdf(package="example_robot_data", path="ur_description/urdf/ur5_robot.urdf")
        robot = Robot(urdf).reduced(tip="tool0")

    Args:
        path: the URDF's path inside ``package``'s model folder (:func:`package_dir`: for
            ``example_robot_data`` the folder of its ``robots``), or without ``package`` a
            file path (relative to the current folder).
        package: the importable module name of an installed package with URDF files
            (``example_robot_data``, ``pybullet_data``, any package that ships them).

    Returns:
        The file's path.

    Raises:
        RobotModelError: the package is not installed (the message names the pip package),
            or no file at ``path`` (the message names where it looked).
    """
    if package is None:
        file = Path(path).expanduser()
        if not file.is_file():
            raise RobotModelError(
                f"no URDF file at {file}"
                + (f" (from {Path.cwd()})" if not file.is_absolute() else "")
                + "; give a path to a .urdf file, or package=... for one inside a package"
            )
        return file
    file = package_dir(str(package)) / str(path)
    if not file.is_file():
        raise RobotModelError(
            f"robot.urdf {str(path)!r} is not in package {package!r} (looked for {file})"
        )
    return file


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


def _matrix(spec: Any, where: str) -> torch.Tensor:
    """A ``(4, 4)`` pose from a 4x4 list or ``{position, rpy | rotation | matrix}``."""
    if spec is None:
        return torch.eye(4, dtype=torch.float64)
    if not isinstance(spec, Mapping):
        m = torch.as_tensor(spec, dtype=torch.float64)
        if m.shape != (4, 4):
            raise ConfigError(f"{where}: a pose is a 4x4 matrix or {{position, rpy}}, got {spec}")
        return m
    _keys(spec, ("position", "rpy", "rotation", "matrix"), where)
    if "matrix" in spec:
        if len(spec) > 1:
            raise ConfigError(f"{where}: 'matrix' excludes position / rpy / rotation")
        return _matrix(spec["matrix"], where)
    if "rpy" in spec and "rotation" in spec:
        raise ConfigError(f"{where}: give 'rpy' or 'rotation', not both")
    mat = np.eye(4)
    if "rpy" in spec:
        r, p, yw = (float(v) for v in _floats(spec["rpy"], 3, f"{where}.rpy"))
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
        mat[:3, 3] = _floats(spec["position"], 3, f"{where}.position")
    return torch.as_tensor(mat, dtype=torch.float64)


def _floats(v: Any, n: int, where: str) -> list[float]:
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: expected {n} numbers, got {v!r}") from None
    if len(out) != n:
        raise ConfigError(f"{where}: expected {n} numbers, got {len(out)}")
    return out


def _slice(v: Any, where: str, size: int | None = None) -> SceneSlice:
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
    _keys(spec, ("type", "name", "frame", "base_offset", *extra.get(kind, ())), where)
    obj_name = spec.get("name", name)
    if obj_name is None:
        raise ConfigError(f"{where}: an object of the state needs a 'name'")
    kwargs: dict[str, Any] = {"frame": _matrix(spec.get("frame"), f"{where}.frame")}
    if spec.get("base_offset") is not None:
        kwargs["base_offset"] = _slice(spec["base_offset"], f"{where}.base_offset", 3)
    for k in extra.get(kind, ()):
        if k in spec:
            kwargs[k] = _floats(spec[k], 3, f"{where}.{k}") if k == "axis" else float(spec[k])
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
    """

    robot: Robot | None
    layout: StateLayout
    frames: dict[str, Frame]
    ee: tuple[Frame, torch.Tensor] | None = None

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
            _keys(spec, ("link",), where)
            if self.robot is None:
                raise ConfigError(f"{where}: a link frame needs robot.model or robot.urdf")
            try:
                return LinkFrame(self.robot, str(spec["link"]), self.layout.indices("robot"))
            except RobotModelError as err:
                raise ConfigError(f"{where}: {err}") from None
        if "object" in spec:
            _keys(spec, ("object",), where)
            name = str(spec["object"])
            if name not in self.layout.objects:
                raise ConfigError(
                    f"{where}: unknown object {name!r}; objects are {list(self.layout.objects)}"
                )
            return self.layout.frame(name)
        if "scene" in spec:
            _keys(spec, ("scene", "y_slice", "name"), where)
            obj = build_object(spec["scene"], f"{where}.scene", str(spec.get("name", "scene")))
            if "y_slice" not in spec:
                raise ConfigError(f"{where}: a scene frame reads its DoFs from y: add y_slice")
            dofs = _slice(spec["y_slice"], f"{where}.y_slice", obj.dof)
            return SceneFrame(obj, dofs)
        if "hinge_on" in spec:
            _keys(spec, ("hinge_on", "mount", "index", "axis", "name"), where)
            idx = self.indices(
                [spec["index"]] if isinstance(spec.get("index"), int) else spec.get("index", ""),
                f"{where}.index",
            )
            if len(idx) != 1:
                raise ConfigError(f"{where}.index: one state coordinate (the joint angle)")
            parent = self.frame(spec["hinge_on"], f"{where}.hinge_on")
            axis = _floats(spec.get("axis", (1.0, 0.0, 0.0)), 3, f"{where}.axis")
            mount = _matrix(spec.get("mount"), f"{where}.mount")
            return AttachedHinge(str(spec.get("name", "hinge")), parent, mount, idx[0], axis)
        if set(spec) & {"position", "rpy", "rotation", "matrix"}:
            return FixedFrame(_matrix(spec, where), "fixed")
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
    _keys(section, ROBOT_KEYS, where)
    has_model = section.get("model") is not None or section.get("urdf") is not None
    robot = load_robot(section, base_dir) if has_model or section.get("package") else None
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
        _keys(ee, ("link", "point"), f"{where}.ee")
        link = ee.get("link") or section.get("tip") or robot.link_names[-1]
        point = torch.tensor(_floats(ee.get("point", (0, 0, 0)), 3, f"{where}.ee.point"))
        scene.ee = (scene.frame({"link": link}, f"{where}.ee"), point.double())
    return scene


# ------------------------------------------------------------------------------ term types
def _need(context: Any, kind: str) -> RobotScene:
    if not isinstance(context, RobotScene):
        raise ConfigError(
            f"term type {kind!r} reads robot or object frames: the recipe needs a 'robot:' "
            f"section (robot.model / robot.urdf, objects)"
        )
    return context


def _frame_or_none(scene: RobotScene, spec: Any, where: str) -> Frame | None:
    return None if spec is None else scene.frame(spec, where)


def _scaled(term: Term, scale: float) -> Term:
    return term if float(scale) == 1.0 else Scaled(term, float(scale))


def _target_or_slice(target: Any, y_slice: Any, where: str) -> Any:
    if target is not None and y_slice is not None:
        raise ConfigError(f"{where}: give 'target' (fixed) or 'y_slice' (from y), not both")
    return _slice(y_slice, f"{where}.y_slice") if y_slice is not None else target


def _robot_error(kind: str, name: str, build: Callable[[], Term]) -> Term:
    try:
        return build()
    except RobotModelError as err:
        raise ConfigError(f"{kind} {name!r}: {err}") from None


def position_term(
    context,
    name,
    body,
    point=(0.0, 0.0, 0.0),
    relative_to=None,
    target=None,
    y_slice=None,
    coords=None,
    times="all",
    scale=1.0,
):
    """``{type: position}``: :class:`~torchikkt.robot.Position` (target fixed or from y)."""
    s, w = _need(context, "position"), f"position {name!r}"
    tgt = _target_or_slice(target, y_slice, w)
    return _robot_error(
        "position",
        name,
        lambda: _scaled(
            Position(
                name,
                s.frame(body, f"{w}.body"),
                point,
                relative_to=_frame_or_none(s, relative_to, f"{w}.relative_to"),
                target=tgt,
                coords=coords,
                times=times,
            ),
            scale,
        ),
    )


def axis_alignment_term(
    context,
    name,
    body,
    axis=(0.0, 0.0, 1.0),
    direction=None,
    y_slice=None,
    reference=None,
    mode="dot",
    times="all",
    scale=1.0,
):
    """``{type: axis_alignment}``: :class:`~torchikkt.robot.AxisAlignment`."""
    s, w = _need(context, "axis_alignment"), f"axis_alignment {name!r}"
    d = _target_or_slice(direction, y_slice, w)
    return _robot_error(
        "axis_alignment",
        name,
        lambda: _scaled(
            AxisAlignment(
                name,
                s.frame(body, f"{w}.body"),
                axis,
                (0.0, 0.0, 1.0) if d is None else d,
                reference=_frame_or_none(s, reference, f"{w}.reference"),
                mode=mode,
                times=times,
            ),
            scale,
        ),
    )


def relative_orientation_term(
    context, name, body, reference=None, goal=None, goal_rpy=None, times="all", scale=1.0
):
    """``{type: relative_orientation}``: :class:`~torchikkt.robot.RelativeOrientation`."""
    s, w = _need(context, "relative_orientation"), f"relative_orientation {name!r}"
    if goal is not None and goal_rpy is not None:
        raise ConfigError(f"{w}: give 'goal' (3x3) or 'goal_rpy', not both")
    if goal_rpy is not None:
        goal = _matrix({"rpy": goal_rpy}, f"{w}.goal_rpy")[:3, :3]
    return _robot_error(
        "relative_orientation",
        name,
        lambda: _scaled(
            RelativeOrientation(
                name,
                s.frame(body, f"{w}.body"),
                _frame_or_none(s, reference, f"{w}.reference"),
                goal=goal,
                times=times,
            ),
            scale,
        ),
    )


def axis_dots_term(context, name, body, reference, pairs, times="all", scale=1.0):
    """``{type: axis_dots}``: :class:`~torchikkt.robot.AxisDots` (pairs of 3-vectors)."""
    s, w = _need(context, "axis_dots"), f"axis_dots {name!r}"
    try:
        prs = [(_floats(a, 3, f"{w}.pairs"), _floats(d, 3, f"{w}.pairs")) for a, d in pairs]
    except (TypeError, ValueError):
        raise ConfigError(f"{w}: pairs are [[body axis], [reference axis]] lists") from None
    return _robot_error(
        "axis_dots",
        name,
        lambda: _scaled(
            AxisDots(
                name,
                s.frame(body, f"{w}.body"),
                s.frame(reference, f"{w}.reference"),
                prs,
                times=times,
            ),
            scale,
        ),
    )


def point_contact_term(
    context,
    name,
    body_a,
    body_b,
    point_a=(0.0, 0.0, 0.0),
    point_b=(0.0, 0.0, 0.0),
    coords=None,
    times="all",
    scale=1.0,
):
    """``{type: point_contact}``: :class:`~torchikkt.robot.PointContact`."""
    s, w = _need(context, "point_contact"), f"point_contact {name!r}"
    return _robot_error(
        "point_contact",
        name,
        lambda: _scaled(
            PointContact(
                name,
                s.frame(body_a, f"{w}.body_a"),
                s.frame(body_b, f"{w}.body_b"),
                point_a,
                point_b,
                coords=coords,
                times=times,
            ),
            scale,
        ),
    )


def point_on_plane_term(
    context,
    name,
    body,
    plane="world",
    point=(0.0, 0.0, 0.0),
    normal=(0.0, 0.0, 1.0),
    plane_point=(0.0, 0.0, 0.0),
    offset=None,
    y_slice=None,
    sign=1.0,
    times="all",
    scale=1.0,
):
    """``{type: point_on_plane}``: :class:`~torchikkt.robot.PointOnPlane`; ``y_slice: [k,
    k+1]`` reads the offset (the plane's height along its normal) from ``y``."""
    s, w = _need(context, "point_on_plane"), f"point_on_plane {name!r}"
    off = _target_or_slice(offset, y_slice, w)
    if isinstance(off, SceneSlice) and off.size != 1:
        raise ConfigError(f"{w}.y_slice: the plane offset is one entry of y, [k, k+1]")
    return _robot_error(
        "point_on_plane",
        name,
        lambda: _scaled(
            PointOnPlane(
                name,
                s.frame(body, f"{w}.body"),
                s.frame(plane, f"{w}.plane"),
                point,
                normal,
                plane_point,
                offset=0.0 if off is None else off,
                sign=sign,
                times=times,
            ),
            scale,
        ),
    )


def fixed_dof_term(context, name, indices, times="all"):
    """``{type: fixed_dof}``: :class:`~torchikkt.robot.FixedDoF` (indices: a block name)."""
    s = _need(context, "fixed_dof")
    idx = s.indices(indices, f"fixed_dof {name!r}.indices")
    return _robot_error("fixed_dof", name, lambda: FixedDoF(name, idx, times=times))


def movement_direction_term(
    context, name, indices, normal=(1.0, 0.0, 0.0), frame=None, lateral=None, times="all"
):
    """``{type: movement_direction}``: :class:`~torchikkt.robot.MovementDirection`."""
    s, w = _need(context, "movement_direction"), f"movement_direction {name!r}"
    idx = s.indices(indices, f"{w}.indices")
    return _robot_error(
        "movement_direction",
        name,
        lambda: MovementDirection(
            name,
            idx,
            normal,
            frame=_frame_or_none(s, frame, f"{w}.frame"),
            lateral=lateral,
            times=times,
        ),
    )


def joint_limits_term(
    context, name="joint_limits", indices="robot", margin=0.0, lower=None, upper=None, times="all"
):
    """``{type: joint_limits}``: :class:`~torchikkt.robot.JointLimits` from the URDF (or
    ``lower`` / ``upper``) on the robot's joints (``indices``, default the ``robot`` block)."""
    s, w = _need(context, "joint_limits"), f"joint_limits {name!r}"
    idx = s.indices(indices, f"{w}.indices")
    if (lower is None) != (upper is None):
        raise ConfigError(f"{w}: give both 'lower' and 'upper', or neither (URDF limits)")
    if lower is None:
        if s.robot is None:
            raise ConfigError(f"{w}: no robot to read limits from; give lower and upper")
        limits: Robot | tuple = s.robot
    else:
        limits = (lower, upper)
    return _robot_error(
        "joint_limits", name, lambda: JointLimits(name, limits, idx, margin=margin, times=times)
    )


def _spheres(scene: RobotScene, spec: Any, where: str) -> list[Sphere]:
    """Spheres from ``{links: [...] | all, per_cylinder}`` or a list of sphere mappings."""
    if isinstance(spec, Mapping) and "links" in spec:
        _keys(spec, ("links", "per_cylinder"), where)
        if scene.robot is None:
            raise ConfigError(f"{where}: link spheres need a robot")
        links = None if spec["links"] == "all" else [str(v) for v in spec["links"]]
        out = link_spheres(
            scene.robot,
            links,
            indices=scene.layout.indices("robot"),
            per_cylinder=int(spec.get("per_cylinder", 3)),
        )
        if not out:
            raise ConfigError(f"{where}: the links {links} have no collision primitives")
        return out
    if not isinstance(spec, Sequence) or isinstance(spec, str):
        raise ConfigError(f"{where}: a list of spheres or {{links: [...]}}")
    out = []
    for i, sp in enumerate(spec):
        w = f"{where}[{i}]"
        if not isinstance(sp, Mapping):
            raise ConfigError(f"{w}: a sphere is {{center, radius, frame}} or {{y_slice}}")
        _keys(sp, ("frame", "center", "radius", "y_slice"), w)
        if "y_slice" in sp:
            if set(sp) - {"y_slice"}:
                raise ConfigError(f"{w}: a sphere read from y has only y_slice (cx, cy, cz, r)")
            out.append(Sphere(scene=_slice(sp["y_slice"], f"{w}.y_slice", 4).start))
            continue
        frame = None if sp.get("frame") is None else scene.frame(sp["frame"], f"{w}.frame")
        center = _floats(sp.get("center", (0.0, 0.0, 0.0)), 3, f"{w}.center")
        out.append(Sphere(frame, center, float(sp.get("radius", 0.05))))
    return out


def sphere_collision_term(context, name, spheres, obstacles, margin=0.0, eps=1e-9, times="all"):
    """``{type: sphere_collision}``: :class:`~torchikkt.robot.SphereCollision`."""
    s, w = _need(context, "sphere_collision"), f"sphere_collision {name!r}"
    a = _spheres(s, spheres, f"{w}.spheres")
    b = _spheres(s, obstacles, f"{w}.obstacles")
    return _robot_error(
        "sphere_collision",
        name,
        lambda: SphereCollision(name, a, b, margin=margin, eps=eps, times=times),
    )


ROBOT_TERM_TYPES: dict[str, Callable[..., Term]] = {
    "position": position_term,
    "axis_alignment": axis_alignment_term,
    "relative_orientation": relative_orientation_term,
    "axis_dots": axis_dots_term,
    "point_contact": point_contact_term,
    "point_on_plane": point_on_plane_term,
    "fixed_dof": fixed_dof_term,
    "movement_direction": movement_direction_term,
    "joint_limits": joint_limits_term,
    "sphere_collision": sphere_collision_term,
}
"""The robot term types of recipes (``{type: NAME, ...}``), registered on import."""

for _kind, _factory in ROBOT_TERM_TYPES.items():
    register_term(_kind, _factory)
