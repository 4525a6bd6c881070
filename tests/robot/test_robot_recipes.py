"""Robots in recipes: joint subsets, the robot: section, robot term types, the shipped
reach_touch recipe end to end (from CSV recordings to a plan), and the robot traps."""

from __future__ import annotations

import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchikkt import (
    Acceleration,
    FinalState,
    Problem,
    Scaled,
    SquaredFeatureCost,
    StartFromRestWarning,
    StateTarget,
    Term,
    Velocity,
    fit,
)
from torchikkt.cli import main
from torchikkt.config import load_recipe, recipe_from_dict
from torchikkt.data import save_demos
from torchikkt.demos import DemoSet
from torchikkt.errors import ConfigError
from torchikkt.pipeline import build_problem, robot_context, run_fit
from torchikkt.problem import build_term
from torchikkt.robot import (
    AxisAlignment,
    AxisDots,
    FixedDoF,
    FixedFrame,
    JointLimits,
    LinkFrame,
    MovementDirection,
    PointContact,
    PointOnPlane,
    Position,
    RelativeOrientation,
    Robot,
    RobotModelError,
    SceneFrame,
    SceneSlice,
    SphereCollision,
    Translation,
    link_spheres,
    robot_scene,
    shipped_urdf,
)
from torchikkt.robot.recipe import ROBOT_TERM_TYPES

ROOT = Path(__file__).resolve().parents[2]
RECIPE = ROOT / "recipes" / "reach_touch.yaml"
DT = torch.float64

FINGERS = """
  <joint name="finger_joint1" type="prismatic">
    <parent link="ee"/><child link="finger1"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <link name="finger1"/>
  <joint name="finger_joint2" type="prismatic">
    <parent link="ee"/><child link="finger2"/>
    <origin xyz="0 0 0.05" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="finger_joint1"/>
  </joint>
  <link name="finger2"/>
</robot>
"""


def panda_like_urdf(folder: Path) -> Path:
    """The shipped arm with two finger joints (one a mimic): 8 actuated joints, like the
    Franka Panda URDF's 7 arm joints and finger."""
    text = shipped_urdf("iiwa7").read_text().replace("</robot>", FINGERS)
    path = folder / "panda_like.urdf"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def gripper_arm(tmp_path_factory) -> Robot:
    return Robot(panda_like_urdf(tmp_path_factory.mktemp("urdf")))


# ------------------------------------------------------------------------------ joint subsets
def test_reduced_robot_matches_the_full_one_with_held_joints(gripper_arm):
    full = gripper_arm
    assert full.n_joints == 8
    arm = full.reduced(tip="ee")
    assert arm.n_joints == 7 and arm.joint_names == full.joint_names[:7]
    gen = torch.Generator().manual_seed(0)
    q = torch.rand(5, 7, generator=gen, dtype=DT) - 0.5
    for width in (0.0, 0.03):
        held = full.reduced(tip="ee", fixed={"finger_joint1": width})
        qf = torch.cat([q, torch.full((5, 1), width, dtype=DT)], dim=1)
        for link in ("ee", "finger1", "finger2", "link_4"):
            got = held.link_pose(q, link)
            want = full.link_pose(qf, link)
            assert torch.allclose(got, want, atol=1e-14), link
    # a subset in any order, the others held at given values
    sub = full.reduced(joints=["joint_2", "joint_4"], fixed={"joint_1": 0.3})
    qs = torch.tensor([0.2, -1.0], dtype=DT)
    qfull = torch.tensor([0.3, 0.2, 0, -1.0, 0, 0, 0, 0], dtype=DT)
    assert torch.allclose(sub.link_pose(qs, "ee"), full.link_pose(qfull, "ee"), atol=1e-14)
    lo, hi = sub.joint_limits()
    flo, fhi = full.joint_limits()
    assert torch.equal(lo, flo[[1, 3]]) and torch.equal(hi, fhi[[1, 3]])
    assert sub.held["joint_1"] == 0.3 and sub.held["finger_joint1"] == 0.0


def test_reduced_default_is_clamped_into_the_limits(gripper_arm):
    # finger limits are [0, 0.04]; a requested -1 is clamped to 0
    held = gripper_arm.reduced(tip="ee", fixed={"finger_joint1": 1.0})
    assert held.held["finger_joint1"] == pytest.approx(0.04)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({}, "needs the joints to keep"),
        ({"joints": ["nope"]}, "unknown joint 'nope'"),
        ({"joints": ["joint_1", "joint_1"]}, "more than once"),
        ({"tip": "link_3", "joints": ["joint_5"]}, "not on the path"),
        ({"tip": "ee", "fixed": {"joint_1": 0.0}}, "cannot also be fixed"),
        ({"tip": "nolink"}, "unknown link 'nolink'"),
    ],
)
def test_reduced_errors(gripper_arm, kwargs, match):
    with pytest.raises(RobotModelError, match=match):
        gripper_arm.reduced(**kwargs)


def test_n_mismatch_errors_suggest_reducing_the_robot(gripper_arm):
    with pytest.raises(RobotModelError, match=r"robot.reduced\(tip='ee'\)"):
        LinkFrame(gripper_arm, "ee", indices=range(7))
    frame = LinkFrame(gripper_arm, "ee")
    with pytest.raises(RobotModelError, match="reduce the robot"):
        frame.check(7)


# ------------------------------------------------------------------------------ robot: section
def test_robot_section_sources(tmp_path, gripper_arm, monkeypatch):
    urdf = panda_like_urdf(tmp_path)
    # a URDF path relative to the recipe's folder
    scene = robot_scene({"urdf": urdf.name, "tip": "ee"}, tmp_path)
    assert scene.state_dim == 7 and scene.robot is not None
    assert scene.robot.held == {"finger_joint1": 0.0}
    # a file inside an installed package
    pkg = tmp_path / "site" / "fake_robot_models"
    (pkg / "arms").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "arms" / "arm.urdf").write_text(urdf.read_text())
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    scene = robot_scene({"package": "fake_robot_models", "urdf": "arms/arm.urdf", "tip": "ee"})
    assert scene.state_dim == 7
    # PyPI's example-robot-data installs no module: its URDFs are found in the distribution
    import importlib.metadata

    from torchikkt.robot import model_files

    share = tmp_path / "dist" / "cmeel.prefix/share/example-robot-data/robots"
    (share / "arms").mkdir(parents=True)
    (share / "arms" / "arm.urdf").write_text(urdf.read_text())

    class _Dist:
        def locate_file(self, rel):
            return tmp_path / "dist" / rel

    def fake_distribution(name):
        if name != "example-robot-data":
            raise importlib.metadata.PackageNotFoundError(name)
        return _Dist()

    monkeypatch.setattr(importlib.metadata, "distribution", fake_distribution)
    scene = robot_scene({"package": "example_robot_data", "urdf": "arms/arm.urdf", "tip": "ee"})
    assert scene.state_dim == 7
    monkeypatch.setattr(model_files, "_distribution_data_dir", lambda package, pip: None)
    with pytest.raises(RobotModelError, match="pip install example-robot-data"):
        robot_scene({"package": "example_robot_data", "urdf": "panda.urdf"})
    with pytest.raises(RobotModelError, match="not in package"):
        robot_scene({"package": "fake_robot_models", "urdf": "arms/none.urdf"})
    # a shipped model, with objects and extra blocks after the joints
    scene = robot_scene(
        {
            "model": "iiwa7",
            "objects": [{"type": "slide", "name": "drawer", "axis": [-1, 0, 0]}],
            "extra": {"handle": 1},
        }
    )
    assert scene.layout.names == ["robot", "drawer", "handle"] and scene.state_dim == 9


@pytest.mark.parametrize(
    "section, match",
    [
        ({"model": "iiwa7", "urdf": "x.urdf"}, "exactly one of 'model'"),
        ({"model": "nope"}, "no shipped robot model named 'nope'"),
        ({"model": "iiwa7", "colour": 1}, r"unknown keys \['colour'\]"),
        ({"model": "iiwa7", "fixed": {"joint_1": 0}}, "needs robot.tip or robot.joints"),
        ({"model": "iiwa7", "objects": [{"type": "box", "name": "b"}]}, "unknown object type"),
        ({"model": "iiwa7", "frames": {"f": {"colour": 1}}}, "a frame mapping has one of"),
        ({"model": "iiwa7", "frames": {"f": "nolink"}}, "unknown frame 'nolink'"),
    ],
)
def test_robot_section_errors(section, match):
    with pytest.raises((ConfigError, RobotModelError), match=match):
        robot_scene(section)


def test_robot_term_without_robot_section_is_a_config_error():
    with pytest.raises(ConfigError, match="needs a 'robot:' section"):
        build_term({"type": "position", "name": "p", "body": "ee"})
    with pytest.raises(ConfigError, match="'context' is not a key"):
        build_term({"type": "position", "name": "p", "body": "ee", "context": 1})


# ------------------------------------------------------------------------------ term types
SECTION = {
    "model": "iiwa7",
    "objects": [
        {"type": "slide", "name": "drawer", "axis": [-1, 0, 0], "base_offset": [0, 3]},
        {"type": "translation", "name": "ball"},
    ],
    "extra": {"handle": 1},
    "frames": {
        "goal": {"scene": "translation", "y_slice": [3, 6]},
        "table": {"position": [0.5, 0.0, 0.1], "rpy": [0.0, 0.0, 0.3]},
        "lever": {"hinge_on": "drawer", "mount": {"position": [0, 0.1, 0]}, "index": "handle"},
    },
}
N, P = 12, 10  # 7 joints + drawer + ball (3) + handle; y = drawer base, goal, sphere


def python_terms(scene):
    """The same terms built in Python, to compare with the recipe forms."""
    arm = scene.robot
    ee = LinkFrame(arm, "ee")
    drawer = scene.layout.frame("drawer")
    goal = SceneFrame(Translation("goal"), SceneSlice(3, 6))
    rot = torch.tensor(
        [[np.cos(0.3), -np.sin(0.3), 0, 0.5], [np.sin(0.3), np.cos(0.3), 0, 0], [0, 0, 1, 0.1]]
    )
    table = FixedFrame(torch.cat([rot, torch.tensor([[0, 0, 0, 1.0]])]).double())
    lever = scene.frames["lever"]
    tool = (0.0, 0.0, 0.1)
    return {
        "position": Scaled(
            Position("p", ee, tool, relative_to=goal, target=(0, 0, 0.05), times=[2]), 100.0
        ),
        "axis_alignment": AxisAlignment("a", ee, (0, 0, 1), SceneSlice(3, 6), mode="cross"),
        "relative_orientation": RelativeOrientation("r", ee, table),
        "axis_dots": AxisDots("d", ee, lever, [((0, 1, 0), (1, 0, 0))]),
        "point_contact": PointContact("c", ee, drawer, point_a=tool, coords=(0, 2)),
        "point_on_plane": PointOnPlane("pl", ee, table, tool, offset=SceneSlice(9, 10)),
        "fixed_dof": FixedDoF("f", [7], times=[1, 2]),
        "movement_direction": MovementDirection("m", [8, 9], frame=ee, lateral=0.5),
        "joint_limits": JointLimits("l", arm, list(range(7)), margin=0.1),
        "sphere_collision": SphereCollision(
            "s",
            link_spheres(arm, ["link_4", "link_5"]),
            [SphereCollisionObstacle(), SphereFromY()],
            margin=0.01,
        ),
    }


def SphereCollisionObstacle():
    from torchikkt.robot import Sphere

    return Sphere(None, (0.5, 0.0, 0.3), 0.1)


def SphereFromY():
    from torchikkt.robot import Sphere

    return Sphere(scene=6)


RECIPE_TERMS = {
    "position": {
        "name": "p",
        "body": "ee",
        "point": [0, 0, 0.1],
        "relative_to": "goal",
        "target": [0, 0, 0.05],
        "times": [2],
        "scale": 100,
    },
    "axis_alignment": {"name": "a", "body": {"link": "ee"}, "y_slice": [3, 6], "mode": "cross"},
    "relative_orientation": {"name": "r", "body": "ee", "reference": "table"},
    "axis_dots": {
        "name": "d",
        "body": "ee",
        "reference": "lever",
        "pairs": [[[0, 1, 0], [1, 0, 0]]],
    },
    "point_contact": {
        "name": "c",
        "body_a": "ee",
        "body_b": {"object": "drawer"},
        "point_a": [0, 0, 0.1],
        "coords": [0, 2],
    },
    "point_on_plane": {
        "name": "pl",
        "body": "ee",
        "plane": "table",
        "point": [0, 0, 0.1],
        "y_slice": [9, 10],
    },
    "fixed_dof": {"name": "f", "indices": "drawer", "times": [1, 2]},
    "movement_direction": {
        "name": "m",
        "indices": [8, 9],
        "frame": "ee",
        "lateral": 0.5,
    },
    "joint_limits": {"name": "l", "margin": 0.1},
    "sphere_collision": {
        "name": "s",
        "spheres": {"links": ["link_4", "link_5"]},
        "obstacles": [{"center": [0.5, 0, 0.3], "radius": 0.1}, {"y_slice": [6, 10]}],
        "margin": 0.01,
    },
}


def test_every_robot_term_type_has_a_recipe_form():
    assert set(RECIPE_TERMS) == set(ROBOT_TERM_TYPES)


@pytest.mark.parametrize("kind", sorted(RECIPE_TERMS))
def test_recipe_terms_equal_their_python_forms(kind):
    scene = robot_scene(SECTION)
    assert scene.state_dim == N
    got = build_term({"type": kind, **scene.expand(RECIPE_TERMS[kind], kind)}, kind, scene)
    want = python_terms(scene)[kind]
    gen = torch.Generator().manual_seed(1)
    x = 0.3 * torch.randn(2, 5, N, generator=gen, dtype=DT)
    y = torch.rand(2, P, generator=gen, dtype=DT)
    a, b = got.evaluate(x, y), want.evaluate(x, y)
    assert torch.equal(a.steps, b.steps)
    assert torch.allclose(a.values, b.values, atol=1e-14, rtol=0)
    assert a.jacobian is not None and b.jacobian is not None
    assert torch.allclose(a.jacobian.values, b.jacobian.values, atol=1e-12, rtol=0)


def test_recipe_term_errors_name_the_term():
    scene = robot_scene(SECTION)
    with pytest.raises(ConfigError, match=r"unknown keys \['bogus'\]"):
        build_term({"type": "position", "name": "p", "body": "ee", "bogus": 1}, "t", scene)
    with pytest.raises(ConfigError, match="position 'p'.*not both"):
        build_term(
            {"type": "position", "name": "p", "body": "ee", "target": [0, 0, 0], "y_slice": [0, 3]},
            "t",
            scene,
        )
    with pytest.raises(ConfigError, match="unknown state block 'door'"):
        build_term({"type": "fixed_dof", "name": "f", "indices": "door"}, "t", scene)
    with pytest.raises(ConfigError, match="position 'p'.*target must have shape"):
        build_term({"type": "position", "name": "p", "body": "ee", "target": [1, 2]}, "t", scene)


# ------------------------------------------------------------------------------ the traps
def test_joint_limits_declare_themselves_affine():
    arm = Robot(shipped_urdf("iiwa7"))
    assert JointLimits("l", arm).affine is True
    assert Term.affine is False
    assert Position("p", LinkFrame(arm, "ee")).affine is False
    assert Scaled(JointLimits("l", arm), 2.0).affine is True


def test_point_on_plane_reads_its_height_from_y():
    arm = Robot(shipped_urdf("iiwa7"))
    ee = LinkFrame(arm, "ee")
    term = PointOnPlane("table", ee, FixedFrame(), (0, 0, 0.1), offset=SceneSlice(1, 2))
    q = torch.tensor([[0.0, 0.5, 0, -1.5, 0, 1.1, 0]], dtype=DT)
    x, y = q[:, None].expand(1, 2, 7), torch.tensor([[9.0, 0.2]], dtype=DT)
    pose = arm.link_pose(q[0], "ee")
    tip_z = (pose[:3, :3] @ torch.tensor([0, 0, 0.1], dtype=DT) + pose[:3, 3])[2]
    assert torch.allclose(term.evaluate(x, y).values[0, :, 0], tip_z - 0.2, atol=1e-15)
    with pytest.raises(RobotModelError, match="one entry"):
        PointOnPlane("t", ee, FixedFrame(), offset=SceneSlice(0, 2))


def independent_demos(T: int, y: np.ndarray, w: tuple[float, float, float], via: int) -> np.ndarray:
    """Demos of a 2-D point planned by a plain numpy KKT solve (no torchikkt): minimize
    ``w_acc Σ_{t=2..T} |x_t - 2x_{t-1} + x_{t-2}|² + w_vel Σ_{t=1..T} |x_t - x_{t-1}|²
    + w_via |x_via - y[2:4]|²`` from ``x_0 = 0`` subject to ``x_T = y[0:2]`` (true
    accelerations only: no t = 1 term)."""
    w_acc, w_vel, w_via = w
    acc = np.zeros((T - 1, T + 1))
    for r, t in enumerate(range(2, T + 1)):
        acc[r, [t - 2, t - 1, t]] = (1.0, -2.0, 1.0)
    vel = np.zeros((T, T + 1))
    for r, t in enumerate(range(1, T + 1)):
        vel[r, [t - 1, t]] = (-1.0, 1.0)
    H = w_acc * acc[:, 1:].T @ acc[:, 1:] + w_vel * vel[:, 1:].T @ vel[:, 1:]
    H[via - 1, via - 1] += w_via
    a = np.zeros((1, T))
    a[0, -1] = 1.0
    kkt = np.block([[2 * H, a.T], [a, np.zeros((1, 1))]])
    out = np.zeros((len(y), T + 1, 2))
    for d, row in enumerate(y):
        for c in range(2):
            rhs = np.zeros(T + 1)
            rhs[via - 1] = 2 * w_via * row[2 + c]
            rhs[T] = row[c]
            out[d, 1:, c] = np.linalg.solve(kkt, rhs)[:T]
    return out


def test_acceleration_start_from_rest_is_explicit():
    """Demos from an outside solver (accelerations on steps 2..T only): the fit recovers
    their weights with from_rest=False; with the clamped t=1 window (the old default) they
    come out far off; the default warns."""
    T, via, w = 12, 5, (1.0, 0.5, 2.0)
    y = np.array([[1.0, 2.0, 1.0, -0.5], [2.0, -1.0, 0.0, 1.0], [-1.5, 0.5, 0.5, 1.5]])
    x = torch.as_tensor(independent_demos(T, y, w, via))
    truth = torch.tensor(w, dtype=DT) / sum(w)

    def fitted(acc):
        feats = [acc, Velocity(), StateTarget("via", target=(2, 4), times=[via])]
        problem = Problem(T, 2, feats, [FinalState("goal", target=(0, 2))], scene_dim=4)
        cost = SquaredFeatureCost(feats, T, "shared")
        res = fit(cost, problem, x, torch.as_tensor(y), nonneg=True, check_minima=False)
        got = torch.stack([res.feature_weights[f.name][0] for f in feats])  # per-step weights
        return float((got / got.sum() - truth).norm() / truth.norm()), res

    err, res = fitted(Acceleration(from_rest=False))
    assert err < 1e-8
    assert res.feature_weights["acceleration"].numel() == T - 1  # steps 2..T
    err_rest, _ = fitted(Acceleration(from_rest=True))
    assert err_rest > 0.2  # the hidden start-from-rest term: measured 0.33 (loss 1e-3)
    with pytest.warns(StartFromRestWarning, match="from_rest=False"):
        Problem(T, 2, [Acceleration()], scene_dim=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Problem(T, 2, [Acceleration(from_rest=True)], scene_dim=0)
    with pytest.raises(ConfigError, match="start-from-rest"):
        Acceleration(times=[1, 2], from_rest=False).steps(T)


# ------------------------------------------------------------------------------ end to end
def small_recipe(tmp_path: Path, demos: str, **changes) -> Path:
    data = yaml.safe_load(RECIPE.read_text())
    data["demos"] = demos
    data["output"] = str(tmp_path / "run")
    data["scenes"] = {"x0": data["demo_scenes"]["x0"][:1], "y": data["demo_scenes"]["y"][:1]}
    data.update(changes)
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_recorded_csv_joint_trajectories_to_a_plan(tmp_path, capsys):
    """Joint trajectories recorded as CSV files (one per demo) go through the shipped robot
    recipe to a learned cost (the hidden weights back to ~1e-10) and a plan that reproduces
    the recorded motion of that scene."""
    demos = DemoSet.load(ROOT / "data" / "reach_touch" / "demos.npz")
    save_demos(demos, tmp_path / "recorded")
    assert len(list((tmp_path / "recorded").glob("*.csv"))) == demos.D
    recipe = small_recipe(tmp_path, str(tmp_path / "recorded"))
    assert main(["fit", "--config", str(recipe)]) == 0
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["truth_rel_error"] < 1e-8
    assert report["demos"] == {"D": 4, "T": 16, "n": 7, "p": 3}
    assert main(["plan", "--config", str(recipe)]) == 0
    plan = json.loads((tmp_path / "run" / "plan.json").read_text())
    assert plan["scenes"][0]["status"] == "converged"
    assert plan["scenes"][0]["violation"] < 1e-9
    x = torch.as_tensor(np.load(tmp_path / "run" / "plan.npz")["x"])
    assert (x[0] - demos.x[0]).abs().max() < 1e-5
    for name in ("ee_paths.png", "joints.png"):
        assert (tmp_path / "run" / name).stat().st_size > 5000
    # plan.json lists the plan's files, itself included, as report.json does
    listed = {k: Path(v) for k, v in plan["files"].items()}
    assert listed["report"] == tmp_path / "run" / "plan.json"
    assert {"trajectories", "plot", "ee_paths", "joints", "viewer"} <= set(listed)
    assert all(p.is_file() for p in listed.values())
    # the 3-D viewer pages (torchikkt.viz): the fit's demos, the plan's plans beside them
    assert report["files"]["viewer"] == str(tmp_path / "run" / "viewer.html")
    page = (tmp_path / "run" / "plan_viewer.html").read_text()
    assert '"kind":"plan"' in page and '"kind":"demo"' in page and '"lambda' not in page
    out = capsys.readouterr().out
    assert "relative error to the hidden weights" in out and "ee_paths" in out


def test_make_demos_with_a_robot_recipe(tmp_path):
    """make-demos --config plans demos of a robot recipe (a Panda-like URDF beside the
    recipe, 7 of its 8 joints) that satisfy the touch equality and fit back exactly."""
    panda_like_urdf(tmp_path)
    data = yaml.safe_load(RECIPE.read_text())
    data["robot"] = {
        "urdf": "panda_like.urdf",
        "tip": "ee",
        "fixed": {"finger_joint1": 0.02},
        "ee": {"point": [0, 0, 0.1]},
        "frames": data["robot"]["frames"],
    }
    data["horizon"] = 8
    data["problem"]["features"][2]["times"] = [6]
    data["demo_scenes"] = {k: v[:2] for k, v in data["demo_scenes"].items() if k != "y_fields"}
    data["demos"] = str(tmp_path / "demos.npz")
    data["output"] = str(tmp_path / "run")
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["make-demos", "--config", str(path)]) == 0
    demos = DemoSet.load(tmp_path / "demos.npz")
    assert demos.x.shape == (2, 9, 7)
    assert demos.x_names is not None and demos.x_names[0] == "robot.joint_1"
    recipe = load_recipe(path)
    scene = robot_context(recipe)
    assert scene is not None and scene.robot is not None
    problem = build_problem(recipe, 8, 7, 3, scene)  # T=8, n=7, p=3
    cons = problem.evaluate_constraints(demos.x, demos.y, jacobian=False)
    assert float(cons.equalities[0].values.abs().max()) < 1e-9
    run = run_fit(recipe)
    assert run.report["truth_rel_error"] < 1e-8


def test_state_size_mismatch_suggests_the_joint_choice(tmp_path):
    data = yaml.safe_load(RECIPE.read_text())
    data["robot"] = {"model": "iiwa7", "objects": [{"type": "hinge", "name": "door"}]}
    recipe = recipe_from_dict(data, str(tmp_path / "r.yaml"))
    with pytest.raises(ConfigError, match="robot.tip / robot.joints"):
        build_problem(recipe, 16, 7, 3)


def test_shipped_recipe_is_short():
    body = [
        line
        for line in RECIPE.read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    setup = body[: next(i for i, line in enumerate(body) if line.startswith("demo_scenes"))]
    assert len(setup) <= 32  # the robot, problem, weights and fit: a ~30-line recipe
    assert sys.modules["torchikkt.robot.recipe"] is not None


def test_ee_paths_batched_fk_equals_one_pose_per_step():
    """ee_paths (one batched FK over every step and scene) against the frame's pose of each
    state in turn, on the shipped recipe's robot and on a frame that reads the scene."""
    import dataclasses

    from torchikkt.config import load_recipe
    from torchikkt.pipeline import ee_paths, robot_context
    from torchikkt.robot.objects import SceneFrame, SceneSlice, Slide

    context = robot_context(load_recipe(RECIPE))
    gen = torch.Generator().manual_seed(0)
    x = 0.3 * torch.randn(3, 5, 7, generator=gen, dtype=torch.float64)
    y = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    frame, point = context.ee
    poses = [[frame.pose(xt, y[b]) for xt in x[b]] for b in range(3)]
    loop = torch.stack([torch.stack([m[:3, :3] @ point + m[:3, 3] for m in row]) for row in poses])
    assert ee_paths(context, x, y).shape == (3, 5, 3)
    torch.testing.assert_close(ee_paths(context, x, y), loop, rtol=0, atol=1e-14)
    # a frame whose pose is read from y (a slide along x by y[0]): each scene's own
    rail = SceneFrame(Slide("rail", axis=(1.0, 0.0, 0.0)), SceneSlice(0, 1))
    scene = dataclasses.replace(context, ee=(rail, torch.zeros(3, dtype=torch.float64)))
    paths = ee_paths(scene, x, y)
    torch.testing.assert_close(paths[..., 0], y[:, None, 0].expand(3, 5), rtol=0, atol=1e-14)
