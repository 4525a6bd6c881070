"""See what was learned: the robot, its demos and plans, the scene, the multipliers.

:func:`build_view` gathers a :class:`View` (tracks of demos and plans, the robot's shapes
from its URDF, the scene's markers, active constraints, multipliers); :func:`write_html`
exports it as one self-contained HTML page (MeshCat's three.js viewer inlined, opens
offline); :func:`serve` shows it live in MeshCat's server; :func:`write_plot2d` draws
2-D tasks as an interactive SVG page. :func:`recipe_view` and :func:`view_path` build views
of a recipe's demos and plans and of a run folder or demo file (``torchikkt view``).
"""

from .geometry import Shape, ViewerWarning, robot_shapes
from .html import HTML_NAME, render_html, write_html
from .live import serve
from .markers import MARKER_KINDS, Marker, scene_markers
from .plot2d import render_plot2d, write_plot2d
from .runs import recipe_view, robot_only_scene, view_path, write_view
from .view import Track, View, build_view

__all__ = [
    "HTML_NAME",
    "MARKER_KINDS",
    "Marker",
    "Shape",
    "Track",
    "View",
    "ViewerWarning",
    "build_view",
    "recipe_view",
    "render_html",
    "render_plot2d",
    "robot_only_scene",
    "robot_shapes",
    "scene_markers",
    "serve",
    "view_path",
    "write_html",
    "write_plot2d",
    "write_view",
]
