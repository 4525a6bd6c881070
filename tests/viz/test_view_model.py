"""torchikkt.viz: what a view holds (links, poses, markers, active steps, multipliers),
checked against independent references: pytorch-kinematics' FK, the scene vector itself,
closed-form poses of planes and hinges."""

from __future__ import annotations

import base64
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchikkt.config import load_recipe
from torchikkt.errors import ShapeError
from torchikkt.pipeline import build_problem, load_demos, robot_context
from torchikkt.problem import Problem, Velocity
from torchikkt.robot import (
    FixedFrame,
    Hinge,
    JointLimits,
    LinkFrame,
    PointOnPlane,
    Robot,
    RobotScene,
    SceneSlice,
    StateLayout,
    shipped_urdf,
)
from torchikkt.viz import Track, build_view, robot_shapes, scene_markers

ROOT = Path(__file__).resolve().parents[2]
DT = torch.float64


def decode(s: str, shape) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s), dtype="<f4").reshape(shape)


@pytest.fixture(scope="module")
def touch():
    recipe = load_recipe(ROOT / "recipes" / "reach_touch.yaml")
    demos = load_demos(recipe)
    context = robot_context(recipe)
    problem = build_problem(recipe, demos.T, demos.n, demos.p, context)
    return recipe, demos, context, problem


def test_shipped_robots_have_their_primitive_shapes():
    iiwa = robot_shapes(Robot(shipped_urdf("iiwa7")))
    assert len(iiwa) == 8 and {s.kind for s in iiwa} == {"cylinder"}
    assert iiwa[0].size == (0.10, 0.1575) and iiwa[0].origin[2, 3] == pytest.approx(0.07875)
    assert iiwa[0].color == (0.6, 0.6, 0.6, 1.0) and iiwa[1].color == (1.0, 0.42, 0.04, 1.0)
    hand = robot_shapes(Robot(shipped_urdf("hand2f")))
    assert len(hand) == 7 and all(s.vertices is None for s in hand)


def test_link_poses_are_the_chains_forward_kinematics(touch):
    _, demos, context, problem = touch
    tracks = [Track(n, "demo", x, y) for n, x, y in zip(demos.names, demos.x, demos.y)]
    view = build_view(tracks, context=context, problem=problem, title="t", dt=demos.dt)
    data = view.to_dict()
    assert data["T"] == 16 and len(data["tracks"]) == 4 and data["dt"] == demos.dt
    assert data["links"] == [f"link_{i}" for i in range(8)]
    assert {s["link"] for s in data["shapes"]} == set(data["links"])
    # pytorch-kinematics (an independent FK) at every step of demo 2
    chain = context.robot.chain
    q = demos.x[2]
    ref = chain.forward_kinematics(q)
    poses = decode(data["tracks"][2]["poses"], (17, 8, 4, 4))  # column-major blocks
    for li, link in enumerate(data["links"]):
        want = ref[link].get_matrix().numpy()  # (17, 4, 4)
        got = np.swapaxes(poses[:, li], -1, -2)
        np.testing.assert_allclose(got, want, atol=2e-6)
    # the end-effector trace is the tool point 10 cm beyond the ee flange
    ee = ref["ee"].get_matrix().numpy()
    tip = ee[:, :3, :3] @ np.array([0, 0, 0.1]) + ee[:, :3, 3]
    np.testing.assert_allclose(np.asarray(data["tracks"][2]["ee"]), tip, atol=1e-12)


def test_markers_come_from_the_scene_vector(touch):
    _, demos, context, problem = touch
    y = demos.y[1]
    markers = {
        m.name: m for m in scene_markers(problem, context.layout, context.frames, demos.x[1], y)
    }
    assert set(markers) == {"hover: target", "touch: target", "touch"}
    hover, target, frame = markers["hover: target"], markers["touch: target"], markers["touch"]
    # hover: 8 cm above the touch point (relative to the frame read from y[0:3])
    np.testing.assert_allclose(
        hover.poses[:, :3, 3], np.tile(y + torch.tensor([0, 0, 0.08], dtype=DT), (17, 1))
    )
    assert hover.steps == (12,) and hover.role == "feature" and hover.term == "hover"
    np.testing.assert_allclose(target.poses[-1, :3, 3], y.numpy())
    assert target.steps == (16,) and target.role == "equality"
    assert frame.role == "scene" and frame.term is None
    np.testing.assert_allclose(frame.poses[0, :3, 3], y.numpy())


def test_active_steps_and_multipliers(touch):
    _, demos, context, problem = touch
    lam = torch.arange(3, dtype=DT).reshape(1, 3) + 1.0  # (R = 1, m = 3) at step 16
    x = demos.x[0].clone()
    lower, upper = context.robot.joint_limits()
    x[5:8, 3] = upper[3] - 0.05  # joint 4 exactly on its limit with the recipe's margin
    tracks = [
        Track("a", "plan", x, demos.y[0], {"touch": lam}),
        Track("b", "demo", demos.x[1], demos.y[1]),
    ]
    view = build_view(tracks, context=context, problem=problem)
    assert view.active[0] == {"touch": [16], "joint_limits": [5, 6, 7]}
    assert view.active[1] == {"touch": [16], "joint_limits": []}
    data = view.to_dict()
    assert data["tracks"][0]["multipliers"] == {
        "touch": {"steps": [16], "values": [[1.0, 2.0, 3.0]]}
    }
    assert data["tracks"][1]["multipliers"] == {}
    kinds = {c["name"]: (c["type"], len(c["steps"])) for c in data["constraints"]}
    assert kinds == {"touch": ("equality", 1), "joint_limits": ("inequality", 16)}  # steps 1..T


def test_a_plane_height_from_y_and_a_hinge_of_the_state():
    arm = Robot(shipped_urdf("iiwa7"))
    frame = np.eye(4)
    frame[:3, 3] = (1.0, 0.5, 0.0)
    door = Hinge("door", frame=frame)
    layout = StateLayout(arm, [door])
    ee = LinkFrame(arm, "ee")
    table = PointOnPlane("table", ee, FixedFrame(), (0, 0, 0.1), offset=SceneSlice(1, 2))
    limits = JointLimits("limits", arm, list(range(7)))
    problem = Problem(3, 8, [Velocity("vel")], [table], [limits], scene_dim=2)
    x = torch.zeros(4, 8, dtype=DT)
    x[:, 7] = torch.tensor([0.0, 0.3, 0.6, math.pi / 2], dtype=DT)
    y = torch.tensor([0.0, 0.25], dtype=DT)
    markers = {m.name: m for m in scene_markers(problem, layout, {}, x, y)}
    plane = markers["table: plane"]
    assert plane.kind == "plane" and plane.steps == (1, 2, 3)
    np.testing.assert_allclose(plane.poses[0, :3, 3], [0, 0, 0.25])
    np.testing.assert_allclose(plane.poses[0, :3, 2], [0, 0, 1])  # its normal
    hinge, axis = markers["door"], markers["door: hinge axis"]
    c, s = math.cos(0.6), math.sin(0.6)
    np.testing.assert_allclose(
        hinge.poses[2, :3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12
    )
    np.testing.assert_allclose(hinge.poses[:, :3, 3], np.tile([1.0, 0.5, 0.0], (4, 1)))
    np.testing.assert_allclose(axis.poses[0, :3, 2], [0, 0, 1])
    scene = RobotScene(arm, layout, {}, (ee, torch.zeros(3, dtype=DT)))
    view = build_view([Track("0", "plan", x, y)], context=scene, problem=problem)
    assert view.active[0]["table"] == [1, 2, 3]
    assert [m["name"] for m in view.to_dict()["tracks"][0]["markers"]] == [
        "table: plane",
        "door",
        "door: hinge axis",
    ]


def test_planar_targets_and_lines_of_point2d():
    recipe = load_recipe(ROOT / "recipes" / "point2d.yaml")
    demos = load_demos(recipe)
    problem = build_problem(recipe, demos.T, demos.n, demos.p)
    markers = {m.name: m for m in scene_markers(problem, None, {}, demos.x[0], demos.y[0])}
    y = demos.y[0].numpy()
    np.testing.assert_allclose(markers["goal: target"].poses[0, :2, 3], y[0:2])
    assert markers["goal: target"].steps == (20,)
    np.testing.assert_allclose(markers["via: target"].poses[0, :2, 3], y[2:4])
    assert (
        markers["contact: line"].kind == "hline" and markers["contact: line"].poses[0, 1, 3] == y[4]
    )
    assert markers["above_line: line"].role == "inequality"


def test_bad_tracks_are_shape_errors(touch):
    _, demos, context, problem = touch
    with pytest.raises(ShapeError, match="at least one"):
        build_view([])
    with pytest.raises(ShapeError, match="one shape"):
        build_view(
            [
                Track("a", "demo", demos.x[0], demos.y[0]),
                Track("b", "demo", demos.x[0, :5], demos.y[0]),
            ]
        )
    with pytest.raises(ShapeError, match="kinds"):
        build_view([Track("a", "ghost", demos.x[0], demos.y[0])])
    with pytest.raises(ShapeError, match="n=7"):
        build_view([Track("a", "demo", demos.x[0, :, :2], demos.y[0])], context=context)
