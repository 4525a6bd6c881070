"""The robot's visual geometry, read from its URDF: one :class:`Shape` per ``<visual>``.

Primitive shapes (box, cylinder, sphere) keep their sizes; a ``<mesh>`` is loaded with
trimesh (STL, OBJ, DAE, ... — what trimesh reads), its ``scale`` applied, and becomes
vertices and triangles. File names resolve like the kinematics' (``package://``, relative
to the URDF, ``file://``; :func:`torchikkt.robot.urdf.resolve_filename`). A mesh that cannot
be found or read is left out with a :class:`ViewerWarning` naming it: a viewer without one
link's mesh is still worth having, a failed fit because of a picture is not.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import ViewerWarning
from ..robot.urdf import Robot, resolve_filename

__all__ = ["DEFAULT_COLOR", "Shape", "ViewerWarning", "robot_shapes"]

DEFAULT_COLOR = (0.7, 0.7, 0.72, 1.0)
"""RGBA of a visual without a material colour."""


@dataclass(frozen=True)
class Shape:
    """One visual of a link.

    Attributes:
        link: the link it moves with.
        kind: ``"box"``, ``"cylinder"`` (along the local z axis, as in URDF), ``"sphere"``
            or ``"mesh"``.
        origin: ``(4, 4)`` pose of the shape in the link frame.
        size: box ``(x, y, z)``; cylinder ``(radius, length)``; sphere ``(radius,)``; mesh
            ``()`` (its scale is applied to the vertices).
        color: RGBA in ``[0, 1]``.
        vertices: ``(V, 3)`` float32 vertices of a mesh (None otherwise).
        faces: ``(F, 3)`` int32 triangles of a mesh (None otherwise).
        source: the mesh file name as the URDF writes it (None otherwise).
    """

    link: str
    kind: str
    origin: np.ndarray
    size: tuple[float, ...]
    color: tuple[float, float, float, float]
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    source: str | None = None


def _color(visual, materials: dict) -> tuple[float, float, float, float]:
    mat = visual.material
    if mat is None:
        return DEFAULT_COLOR
    color = mat.color if mat.color is not None else None
    if color is None and mat.name in materials and materials[mat.name].color is not None:
        color = materials[mat.name].color
    if color is None or getattr(color, "rgba", None) is None:
        return DEFAULT_COLOR
    r, g, b, a = (float(v) for v in np.asarray(color.rgba, dtype=float).reshape(4))
    return (r, g, b, a)


def _load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` and triangles ``(F, 3)`` of a mesh file (all its parts merged)."""
    import trimesh

    loaded = trimesh.load(path, force="mesh")
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError("no triangles in the file")
    return np.asarray(loaded.vertices, dtype=np.float32), np.asarray(loaded.faces, dtype=np.int32)


def robot_shapes(robot: Robot) -> list[Shape]:
    """The visual shapes of every link of ``robot`` (a reduced robot has the full model's).

    Args:
        robot: the :class:`~torchikkt.robot.Robot`.

    Returns:
        The shapes, in the URDF's link order.

    Warns:
        ViewerWarning: a mesh file that cannot be found or read (that visual is left out).
    """
    model = robot.urdf.robot
    materials = {m.name: m for m in (model.materials or [])}
    shapes: list[Shape] = []
    for link in model.links:
        for visual in link.visuals or []:
            origin = np.eye(4) if visual.origin is None else np.asarray(visual.origin, float)
            geo = visual.geometry
            color = _color(visual, materials)
            if geo is None:
                continue
            if geo.box is not None:
                size = tuple(float(v) for v in np.asarray(geo.box.size, float).reshape(3))
                shapes.append(Shape(link.name, "box", origin, size, color))
            elif geo.cylinder is not None:
                cyl = geo.cylinder
                shapes.append(
                    Shape(
                        link.name, "cylinder", origin, (float(cyl.radius), float(cyl.length)), color
                    )
                )
            elif geo.sphere is not None:
                shapes.append(
                    Shape(link.name, "sphere", origin, (float(geo.sphere.radius),), color)
                )
            elif geo.mesh is not None:
                name = str(geo.mesh.filename)
                path = resolve_filename(name, robot.base_dir, robot.packages)
                try:
                    vertices, faces = _load_mesh(path)
                except Exception as err:  # trimesh raises many types; say which file
                    warnings.warn(
                        f"{robot.name}: link {link.name!r}: mesh {name!r} left out of the "
                        f"viewer ({type(err).__name__}: {err}); pass the folder of its package "
                        f"with Robot(..., packages={{'pkg': folder}}) or fix the path",
                        ViewerWarning,
                        stacklevel=2,
                    )
                    continue
                if geo.mesh.scale is not None:
                    vertices = vertices * np.asarray(geo.mesh.scale, np.float32).reshape(-1)
                shapes.append(
                    Shape(link.name, "mesh", origin, (), color, vertices, faces, source=name)
                )
    return shapes
