"""The exported viewer: one self-contained HTML file that opens offline.

The page inlines MeshCat's three.js viewer (``meshcat/viewer/dist/main.min.js``, shipped in
the ``meshcat`` wheel: three.js, orbit controls and a scene tree whose checkboxes hide
tracks), the view's JSON and :file:`viewer.js` (ours: tracks, markers, the time slider and
the multiplier plot). Nothing is fetched when it opens: no CDN, no fonts, no websocket.
The meshcat package is only read, not imported (importing it pulls in ZMQ and IPython).
"""

from __future__ import annotations

import html
import importlib.util
import json
import re
from pathlib import Path
from typing import Any

from ..errors import MissingDependencyError
from ..io import atomic_write_text
from .view import View

__all__ = ["HTML_NAME", "inline_script", "meshcat_js", "render_html", "write_html"]

HTML_NAME = "viewer.html"
"""File name of the viewer a robot run writes beside its report."""

_JS = Path(__file__).resolve().parent / "viewer.js"
_CONTROLS = Path(__file__).resolve().parent / "multipliers.js"

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
  body {{ margin: 0; font-family: sans-serif; }}
  #meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
  #torchikkt-panel {{ position: absolute; left: 8px; bottom: 8px; width: 470px;
    background: rgba(255, 255, 255, 0.92); border: 1px solid #bbb; border-radius: 4px;
    padding: 6px; font-size: 12px; }}
  #torchikkt-panel .row {{ display: flex; gap: 6px; align-items: center; margin-bottom: 4px; }}
  #torchikkt-time {{ flex: 1; }}
  #torchikkt-title {{ font-weight: bold; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
<div id="torchikkt-panel">
  <div class="row"><span id="torchikkt-title">{title}</span></div>
  <div class="row">
    <button id="torchikkt-play" type="button">play</button>
    <input id="torchikkt-time" type="range" min="0" max="1" step="1" value="0"
      aria-label="time step">
    <span id="torchikkt-step"></span>
  </div>
  <div class="row">multipliers of <select id="torchikkt-track"></select></div>
  <svg id="torchikkt-multipliers" width="460" height="170" viewBox="0 0 460 170"
    role="img" aria-label="multipliers over time"></svg>
  <div class="row" id="torchikkt-active"></div>
</div>
<script>{meshcat}</script>
<script type="application/json" id="torchikkt-data">{data}</script>
<script>{controls}</script>
<script>{app}</script>
</body>
</html>
"""


def meshcat_js() -> str:
    """The text of MeshCat's viewer bundle from the installed ``meshcat`` package.

    Raises:
        MissingDependencyError: meshcat is not installed (``pip install torchikkt[viz]``).
    """
    spec = importlib.util.find_spec("meshcat")
    folders = list(spec.submodule_search_locations or []) if spec is not None else []
    for folder in folders:
        path = Path(folder) / "viewer" / "dist" / "main.min.js"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise MissingDependencyError(
        "the viewer inlines MeshCat's three.js bundle (meshcat/viewer/dist/main.min.js), "
        "which was not found: install it with `pip install 'torchikkt[viz]'` (or `pip "
        "install meshcat`)"
    )


def inline_script(text: str) -> str:
    """Text safe inside ``<script>``: no ``</script`` or ``<!--`` can end it early."""
    text = re.sub(r"</(script)", r"<\\/\1", text, flags=re.IGNORECASE)
    return text.replace("<!--", "<\\!--")


def render_html(view: View | dict[str, Any]) -> str:
    """The page of a view (a :class:`View` or its :meth:`View.to_dict`)."""
    data = view.to_dict() if isinstance(view, View) else view
    return _PAGE.format(
        title=html.escape(str(data["title"])),
        meshcat=inline_script(meshcat_js()),
        data=inline_script(json.dumps(data, separators=(",", ":"), allow_nan=False)),
        controls=inline_script(_CONTROLS.read_text(encoding="utf-8")),
        app=inline_script(_JS.read_text(encoding="utf-8")),
    )


def write_html(view: View | dict[str, Any], path: str | Path) -> Path:
    """Write the self-contained viewer page of ``view`` to ``path`` (atomically).

    Returns:
        ``path``.
    """
    path = Path(path)
    atomic_write_text(path, render_html(view))
    return path
