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
from .markers import Marker, scene_markers
from .view import Track, View, build_view

__all__ = [
    "HTML_NAME",
    "Marker",
    "Shape",
    "Track",
    "View",
    "ViewerWarning",
    "build_view",
    "render_html",
    "robot_shapes",
    "scene_markers",
    "write_html",
]
