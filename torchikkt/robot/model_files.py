"""Where robot model files come from: the shipped models, files inside installed pip
packages, and the mesh names a URDF writes (``package://``, ``file://``, relative).

:func:`shipped_urdf` and :func:`find_urdf` give a URDF path for :class:`~torchikkt.robot.Robot`;
:func:`resolve_filename` maps the mesh names inside one to files on disk.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
from collections.abc import Mapping
from pathlib import Path

from ..errors import RobotModelError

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
