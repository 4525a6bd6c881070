"""torchikkt.viz: the exported pages (3-D viewer and 2-D plot) hold what they draw and need
nothing from the network; URDF meshes become triangles; the live server's objects."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from torchikkt.config import load_recipe
from torchikkt.errors import MissingDependencyError, ShapeError
from torchikkt.pipeline import load_demos
from torchikkt.robot import Robot
from torchikkt.viz import Track, ViewerWarning, build_view, render_html, robot_shapes
from torchikkt.viz.live import live_objects
from torchikkt.viz.plot2d import render_plot2d
from torchikkt.viz.runs import recipe_view, robot_only_scene

ROOT = Path(__file__).resolve().parents[2]
DT = torch.float64


def page_data(page: str) -> dict:
    m = re.search(r'<script type="application/json" id="torchikkt-data">(.*?)</script>', page, re.S)
    assert m is not None
    return json.loads(m.group(1))


def assert_offline(page: str) -> None:
    """No script, style or image comes from elsewhere; no fetch of a URL."""
    assert not re.search(r"<(script|link|img)[^>]+(src|href)=", page)
    assert "http://" not in page.replace("http://www.w3.org/", "")
    assert "https://" not in page
    assert "</script" not in page.split("<script", 1)[1].split("</script>", 1)[0]


@pytest.fixture(scope="module")
def touch_view():
    recipe = load_recipe(ROOT / "recipes" / "reach_touch.yaml")
    demos = load_demos(recipe)
    lam = {"touch": torch.tensor([[[0.5, -0.25, 2.0]]], dtype=DT).expand(2, 1, 3)}
    plans = (demos.x[:2] + 0.01, demos.y[:2], lam)
    return recipe_view(recipe, demos, plans)


def test_robot_page_holds_links_steps_scene_and_multipliers(touch_view):
    page = render_html(touch_view)
    assert_offline(page)
    assert "<title>reach_touch</title>" in page and "MeshCat" in page
    data = page_data(page)
    assert data == json.loads(json.dumps(touch_view.to_dict()))
    assert data["links"] == [f"link_{i}" for i in range(8)] and data["T"] == 16
    assert [t["kind"] for t in data["tracks"]] == ["demo"] * 4 + ["plan"] * 2
    assert [t["name"] for t in data["tracks"]][:4] == ["left", "center", "right", "far"]
    plan = data["tracks"][4]
    assert len(plan["x"]) == 17 and len(plan["ee"]) == 17
    assert len(base64.b64decode(plan["poses"])) == 17 * 8 * 16 * 4
    assert {m["name"] for m in plan["markers"]} == {"hover: target", "touch: target", "touch"}
    assert plan["multipliers"]["touch"] == {"steps": [16], "values": [[0.5, -0.25, 2.0]]}
    assert plan["active"]["touch"] == [16]
    for marker in ("torchikkt-time", "torchikkt-play", "torchikkt-multipliers", "torchikkt-track"):
        assert f'id="{marker}"' in page


def test_2d_page_of_point2d():
    recipe = load_recipe(ROOT / "recipes" / "point2d.yaml")
    demos = load_demos(recipe)
    view = recipe_view(recipe, demos, (demos.x, demos.y, {}))
    page = render_plot2d(view)
    assert_offline(page)
    assert "MeshCat" not in page and 'id="torchikkt-plane"' in page
    data = page_data(page)
    assert data["T"] == 20 and data["state_names"] == list(demos.x_names or ["x0", "x1"])
    assert {m["kind"] for m in data["tracks"][0]["markers"]} == {"point", "hline"}
    with pytest.raises(ShapeError, match="n=2"):
        render_plot2d({"title": "x", "tracks": [{"x": [[0.0, 0.0, 0.0]]}]})


def test_missing_meshcat_names_the_extra(touch_view, monkeypatch):
    import torchikkt.viz.html as html

    monkeypatch.setattr(html.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(MissingDependencyError, match=r"torchikkt\[viz\]"):
        render_html(touch_view)


def write_stl_box(path: Path, half: float) -> None:
    import trimesh

    trimesh.creation.box(extents=(2 * half,) * 3).export(path)


URDF = """<robot name="meshy">
  <link name="base"><visual><geometry><mesh filename="{mesh}" scale="2 2 2"/></geometry>
    <material name="m"><color rgba="0.2 0.4 0.6 1"/></material></visual></link>
  <link name="arm"><visual><origin xyz="0 0 0.5"/><geometry><box size="0.1 0.1 1"/></geometry>
    </visual><visual><geometry><mesh filename="missing.stl"/></geometry></visual></link>
  <joint name="j" type="revolute"><parent link="base"/><child link="arm"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
</robot>"""


def test_urdf_meshes_become_triangles(tmp_path):
    write_stl_box(tmp_path / "base.stl", 0.05)
    (tmp_path / "meshy.urdf").write_text(URDF.format(mesh="base.stl"))
    robot = Robot(tmp_path / "meshy.urdf")
    with pytest.warns(ViewerWarning, match="missing.stl"):
        shapes = robot_shapes(robot)
    assert [s.kind for s in shapes] == ["mesh", "box"]
    mesh = shapes[0]
    assert mesh.source == "base.stl" and mesh.faces.shape == (12, 3)
    np.testing.assert_allclose(np.abs(mesh.vertices), 0.1, rtol=1e-6)  # scale 2 applied
    assert mesh.color == (0.2, 0.4, 0.6, 1.0)
    x = torch.linspace(0, 1, 5, dtype=DT)[:, None]
    with pytest.warns(ViewerWarning):
        view = build_view(
            [Track("0", "plan", x, torch.zeros(0))], context=robot_only_scene(robot, 1)
        )
    data = view.to_dict()
    got = data["shapes"][0]
    verts = np.frombuffer(base64.b64decode(got["vertices"]), dtype="<f4").reshape(-1, 3)
    faces = np.frombuffer(base64.b64decode(got["faces"]), dtype="<u4").reshape(-1, 3)
    np.testing.assert_array_equal(verts, mesh.vertices)
    np.testing.assert_array_equal(faces, mesh.faces)
    assert data["links"] == ["base", "arm"]
    # the arm turns about z: its pose at the last step is a rotation by 1 rad
    poses = np.frombuffer(base64.b64decode(data["tracks"][0]["poses"]), "<f4").reshape(5, 2, 4, 4)
    np.testing.assert_allclose(
        poses[-1, 1].T[:2, :2], [[np.cos(1), -np.sin(1)], [np.sin(1), np.cos(1)]], atol=1e-6
    )
    assert_offline(render_html(view))


def test_live_objects_lower_to_meshcat(touch_view):
    pytest.importorskip("meshcat")
    from torchikkt.viz.live import _meshcat_object

    objects = list(live_objects(touch_view))
    links = [o for o in objects if "/robot/" in o.path]
    assert len(links) == 6 * 8  # 6 tracks, one cylinder per link
    assert all(o.poses is not None and o.poses.shape == (17, 4, 4) for o in links)
    ghost = next(o for o in links if o.path.startswith("torchikkt/demos/left/"))
    assert ghost.color[3] == pytest.approx(0.25)
    for o in objects:
        lowered = _meshcat_object(o).lower()
        assert lowered["object"]["type"] in ("Mesh", "Line", "LineSegments")
