"""The live viewer: a view sent to MeshCat's server (``torchikkt view PATH --serve``).

MeshCat's :class:`meshcat.Visualizer` starts its ZMQ + websocket server and serves the same
three.js client the exported page inlines. The robot's links, the end-effector traces and
the markers are sent as MeshCat objects; the motion becomes a MeshCat animation, played and
scrubbed with the time slider of its "Animations" panel (the multiplier plot is the
exported page's: ``torchikkt view PATH`` without ``--serve``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import MissingDependencyError
from .view import View

__all__ = ["LiveObject", "live_objects", "serve"]

_X90 = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
"""MeshCat cylinders stand on y, URDF's on z: rotate by +90° about x."""


@dataclass(frozen=True)
class LiveObject:
    """One MeshCat object of a view.

    Attributes:
        path: its scene path (``torchikkt/plans/0/robot/link_1/0``).
        geometry: ``"box"``, ``"cylinder"``, ``"sphere"``, ``"mesh"``, ``"line"`` or
            ``"triad"``.
        params: the geometry's numbers (sizes, vertices, faces, points).
        color: RGBA.
        local: ``(4, 4)`` fixed pose under its parent path.
        moving: the parent path whose pose changes per step (None: fixed).
        poses: ``(T+1, 4, 4)`` poses of ``moving`` (None: fixed).
    """

    path: str
    geometry: str
    params: dict[str, Any]
    color: tuple[float, ...]
    local: np.ndarray
    moving: str | None = None
    poses: np.ndarray | None = None


def _safe(name: str) -> str:
    return name.replace("/", "_")


def live_objects(view: View) -> Iterator[LiveObject]:
    """The MeshCat objects of ``view``, tracks first (links, then trace), then markers."""
    eye = np.eye(4)
    for k, tr in enumerate(view.tracks):
        ghost = tr.kind == "demo"
        base = f"torchikkt/{'demos' if ghost else 'plans'}/{_safe(tr.name)}"
        for li, link in enumerate(view.links):
            parent = f"{base}/robot/{link}"
            for j, s in enumerate(x for x in view.shapes if x.link == link):
                color = (*s.color[:3], s.color[3] * (0.25 if ghost else 1.0))
                local = np.asarray(s.origin, float)
                if s.kind == "cylinder":
                    local = local @ _X90
                params: dict[str, Any] = {"size": s.size}
                if s.kind == "mesh":
                    params = {"vertices": s.vertices, "faces": s.faces}
                yield LiveObject(
                    f"{parent}/{j}", s.kind, params, color, local, parent, view.link_poses[k][:, li]
                )
        if view.ee is not None:
            color = (0.4, 0.4, 0.45, 1.0) if ghost else (0.1, 0.3, 0.9, 1.0)
            yield LiveObject(f"{base}/ee trace", "line", {"points": view.ee[k]}, color, eye)
        for m in view.markers[k]:
            path = f"{base}/scene/{_safe(m.name)}"
            moving = None if np.allclose(m.poses, m.poses[:1]) else path
            local = eye if moving else m.poses[0]
            if m.kind in ("point", "sphere"):
                geo, params = "sphere", {"size": (m.size,)}
            elif m.kind == "plane":
                geo, params = "box", {"size": (2 * m.size, 2 * m.size, 0.002)}
            elif m.kind == "axis":
                pts = np.array([[0, 0, -m.size / 2], [0, 0, m.size / 2]])
                geo, params = "line", {"points": pts}
            else:
                geo, params = "triad", {"size": (m.size,)}
            poses = m.poses if moving else None
            yield LiveObject(f"{path}/0", geo, params, m.color, local, moving, poses)


def _meshcat_object(obj: LiveObject):
    import meshcat.geometry as g

    r, gr, b, a = obj.color
    color = (int(255 * r) << 16) | (int(255 * gr) << 8) | int(255 * b)
    if obj.geometry == "line":
        pts = np.asarray(obj.params["points"], dtype=np.float32).T
        return g.Line(g.PointsGeometry(pts), g.LineBasicMaterial(color=color))
    if obj.geometry == "triad":
        return g.triad(float(obj.params["size"][0]))
    material = g.MeshLambertMaterial(color=color, opacity=float(a), transparent=a < 1)
    size = obj.params.get("size", ())
    if obj.geometry == "box":
        geometry = g.Box(list(size))
    elif obj.geometry == "cylinder":
        geometry = g.Cylinder(float(size[1]), float(size[0]))
    elif obj.geometry == "sphere":
        geometry = g.Sphere(float(size[0]))
    else:
        geometry = g.TriangularMeshGeometry(obj.params["vertices"], obj.params["faces"])
    return g.Mesh(geometry, material)


def serve(view: View, *, open_browser: bool = False):
    """Show ``view`` in MeshCat's live viewer (its server lives as long as this process).

    Args:
        view: the view.
        open_browser: open the viewer's URL in the default browser.

    Returns:
        The :class:`meshcat.Visualizer` (its ``url()`` is the page).

    Raises:
        MissingDependencyError: meshcat is not installed.
    """
    try:
        import meshcat
        from meshcat.animation import Animation
    except ImportError as err:
        raise MissingDependencyError(
            f"the live viewer needs meshcat ({err}): `pip install 'torchikkt[viz]'`"
        ) from None
    vis = meshcat.Visualizer()
    vis["torchikkt"].delete()
    moving: dict[str, np.ndarray] = {}
    for obj in live_objects(view):
        vis[obj.path].set_object(_meshcat_object(obj))
        vis[obj.path].set_transform(obj.local)
        if obj.moving is not None and obj.poses is not None:
            moving[obj.moving] = obj.poses
    anim = Animation(default_framerate=1.0 / view.dt if view.dt else 10)
    for t in range(view.horizon + 1):
        with anim.at_frame(vis, t) as frame:
            for path, poses in moving.items():
                frame[path].set_transform(poses[t])
    vis.set_animation(anim, play=False)
    for path, poses in moving.items():  # the first step until the animation plays
        vis[path].set_transform(poses[0])
    if open_browser:
        vis.open()
    return vis
