"""The 2-D tasks' overlay: one self-contained interactive HTML page (inline SVG, no library).

The same view as the 3-D viewer (:class:`~torchikkt.viz.View`) drawn in the plane of the two
state coordinates: demos ghosted, plans solid, a point per track moved by the time slider
(ringed red where an equality is active, orange where an inequality is), the chosen track's
targets and lines from the scene vector (bright on the steps where their term acts), and
the same multiplier plot. Nothing is fetched when it opens.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

from ..errors import ShapeError
from ..io import atomic_write_text
from .html import inline_script
from .view import View

__all__ = ["render_plot2d", "write_plot2d"]

_HERE = Path(__file__).resolve().parent

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
  body {{ margin: 8px; font-family: sans-serif; font-size: 12px; }}
  .row {{ display: flex; gap: 6px; align-items: center; margin: 4px 0; }}
  #torchikkt-time {{ width: 420px; }}
</style>
</head>
<body>
<div class="row"><b>{title}</b></div>
<svg id="torchikkt-plane" width="640" height="440" viewBox="0 0 640 440" role="img"
  aria-label="trajectories in the plane"></svg>
<div class="row">
  <button id="torchikkt-play" type="button">play</button>
  <input id="torchikkt-time" type="range" min="0" max="1" step="1" value="0"
    aria-label="time step">
  <span id="torchikkt-step"></span>
</div>
<div class="row">multipliers and targets of <select id="torchikkt-track"></select></div>
<svg id="torchikkt-multipliers" width="640" height="170" viewBox="0 0 640 170" role="img"
  aria-label="multipliers over time"></svg>
<div class="row" id="torchikkt-active"></div>
<script type="application/json" id="torchikkt-data">{data}</script>
<script>{controls}</script>
<script>{app}</script>
</body>
</html>
"""


def render_plot2d(view: View | dict[str, Any]) -> str:
    """The 2-D page of a view whose state has two coordinates.

    Raises:
        ShapeError: the state does not have two coordinates.
    """
    data = view.to_dict() if isinstance(view, View) else view
    n = len(data["tracks"][0]["x"][0])
    if n != 2:
        raise ShapeError(f"the 2-D plot needs a state of n=2 coordinates, got n={n}")
    return _PAGE.format(
        title=html.escape(str(data["title"])),
        data=inline_script(json.dumps(data, separators=(",", ":"), allow_nan=False)),
        controls=inline_script((_HERE / "multipliers.js").read_text(encoding="utf-8")),
        app=inline_script((_HERE / "plot2d.js").read_text(encoding="utf-8")),
    )


def write_plot2d(view: View | dict[str, Any], path: str | Path) -> Path:
    """Write the 2-D page of ``view`` to ``path`` (atomically); returns ``path``."""
    path = Path(path)
    atomic_write_text(path, render_plot2d(view))
    return path
