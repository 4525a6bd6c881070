"""Tests of torchikkt.robot: URDF models, FK, objects, features, constraints, design."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

from torchikkt.problem import Problem, StateTarget, Velocity
from torchikkt.robot import (
    AxisAlignment,
    FixedDoF,
    FixedFrame,
    Hinge,
    JointLimits,
    MovementDirection,
    PlanarBody,
    PointContact,
    PointOnPlane,
    Position,
    RelativeOrientation,
    Robot,
    RobotModelError,
    SceneFrame,
    SceneSlice,
    Slide,
    Sphere,
    SphereCollision,
    StateLayout,
    design_table,
    link_spheres,
    shipped_models,
    shipped_urdf,
)
from torchikkt.robot.objects import rotation_about

DT = torch.float64


@pytest.fixture(scope="module")
def arm() -> Robot:
    return Robot(shipped_urdf("iiwa7"))


@pytest.fixture(scope="module")
def hand() -> Robot:
    return Robot(shipped_urdf("hand2f"))


def random_q(robot: Robot, shape=(), seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = robot.joint_limits()
    lo, hi = lo.clamp(min=-3.0), hi.clamp(max=3.0)
    return lo + torch.rand(*shape, robot.n_joints, generator=gen, dtype=DT) * (hi - lo)


def check_term_jacobian(term, x: torch.Tensor, y: torch.Tensor, eps: float = 1e-6, tol=1e-7):
    """Compare a term's block-sparse Jacobian with central finite differences.

    Perturbs every coordinate of ``x_{1:T}`` (all demos at once: demos are
    independent) and compares with ``term.evaluate(x, y).jacobian.to_dense()``.
    """
    value = term.evaluate(x, y)
    dense = value.jacobian.to_dense()  # (B, R*m, T*n)
    b, t1, n = x.shape
    fd = torch.zeros_like(dense)
    for s in range(1, t1):
        for i in range(n):
            xp, xm = x.clone(), x.clone()
            xp[:, s, i] += eps
            xm[:, s, i] -= eps
            vp = term.evaluate(xp, y, jacobian=False).values.reshape(b, -1)
            vm = term.evaluate(xm, y, jacobian=False).values.reshape(b, -1)
            fd[:, :, (s - 1) * n + i] = (vp - vm) / (2 * eps)
    assert dense.shape == fd.shape
    err = (dense - fd).abs().max().item()
    assert err < tol * max(1.0, fd.abs().max().item()), f"{term.name}: jacobian error {err:.3g}"
    return dense


# ------------------------------------------------------------------ models and FK
def test_shipped_models_found():
    assert {"iiwa7", "hand2f"} <= set(shipped_models())
    assert shipped_urdf("iiwa7.urdf") == shipped_urdf("iiwa7")
    assert shipped_urdf("iiwa7").is_file()
    with pytest.raises(RobotModelError, match="iiwa7"):
        shipped_urdf("no_such_robot")


def test_model_structure(arm, hand):
    assert arm.n_joints == 7 and hand.n_joints == 10
    assert arm.joint_names == [f"joint_{i}" for i in range(1, 8)]
    assert "ee" in arm.link_names and arm.root_link == "link_0"
    assert {"f1_tip", "f2_tip", "palm", "hand"} <= set(hand.link_names)
    # iiwa 14 kinematics: straight up at q = 0, flange 0.36 + 0.42 + 0.40 + 0.126 m high
    ee = arm.link_pose(torch.zeros(7, dtype=DT), "ee")
    assert torch.allclose(
        ee,
        torch.tensor([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.306], [0, 0, 0, 1]], dtype=DT),
        atol=1e-12,
    )


@pytest.mark.parametrize("name", ["iiwa7", "hand2f"])
def test_fk_matches_yourdfpy(name):
    robot = Robot(shipped_urdf(name))
    qs = random_q(robot, (6,), seed=1)
    poses = robot.fk(qs)
    for k in range(qs.shape[0]):
        robot.urdf.update_cfg(qs[k].numpy())
        for link in robot.link_names:
            ref = robot.urdf.get_transform(link, robot.root_link)
            np.testing.assert_allclose(poses[link][k].numpy(), ref, atol=1e-10, rtol=0)


def test_fk_batched_and_single_agree(arm):
    q = random_q(arm, (3, 5), seed=2)
    batched = arm.fk(q, ["ee", "link_4"])
    assert batched["ee"].shape == (3, 5, 4, 4)
    for idx in [(0, 0), (2, 4), (1, 3)]:
        assert torch.allclose(batched["ee"][idx], arm.link_pose(q[idx], "ee"), atol=1e-14)
        assert torch.allclose(batched["link_4"][idx], arm.link_pose(q[idx], "link_4"), atol=1e-14)
    # dtype follows the input
    assert arm.link_pose(q[0, 0].float(), "ee").dtype == torch.float32


def test_fk_matches_pytorch_kinematics_chain(arm):
    q = random_q(arm, (4,), seed=3)
    names = arm.chain.get_joint_parameter_names()
    order = [arm.joint_names.index(n) for n in names]
    ref = arm.chain.forward_kinematics(q[:, order])["ee"].get_matrix()
    assert torch.allclose(arm.fk(q, ["ee"])["ee"], ref.to(DT), atol=1e-6)


def test_link_pose_jacrev_under_vmap(arm):
    q = random_q(arm, (4,), seed=4)
    jac = torch.func.vmap(torch.func.jacrev(lambda v: arm.link_pose(v, "ee")[:3, 3]))(q)
    eps = 1e-6
    for i in range(7):
        dq = torch.zeros(7, dtype=DT)
        dq[i] = eps
        fd = (arm.fk(q + dq, ["ee"])["ee"] - arm.fk(q - dq, ["ee"])["ee"])[:, :3, 3] / (2 * eps)
        assert torch.allclose(jac[:, :, i], fd, atol=1e-8)


def _limits_from_xml(path):
    lows, highs = [], []
    for j in ET.parse(path).getroot().iter("joint"):
        if j.get("type") in ("revolute", "prismatic"):
            lim = j.find("limit")
            lows.append(float(lim.get("lower")))
            highs.append(float(lim.get("upper")))
    return lows, highs


@pytest.mark.parametrize("name", ["iiwa7", "hand2f"])
def test_joint_limits_match_urdf(name):
    robot = Robot(shipped_urdf(name))
    lo, hi = robot.joint_limits()
    want_lo, want_hi = _limits_from_xml(shipped_urdf(name))
    assert lo.tolist() == want_lo and hi.tolist() == want_hi


def test_iiwa_limits_are_published_values(arm):
    _, hi = arm.joint_limits()
    deg = [170, 120, 170, 120, 170, 120, 175]
    assert torch.allclose(hi, torch.tensor([math.radians(d) for d in deg], dtype=DT))


def test_errors(arm, tmp_path):
    with pytest.raises(RobotModelError, match="not found"):
        Robot(tmp_path / "missing.urdf")
    with pytest.raises(RobotModelError) as err:
        arm.link_pose(torch.zeros(7, dtype=DT), "gripper")
    assert "gripper" in str(err.value) and "link_3" in str(err.value) and "ee" in str(err.value)
    with pytest.raises(RobotModelError, match="7 entries"):
        arm.fk(torch.zeros(2, 6, dtype=DT), ["ee"])
    with pytest.raises(RobotModelError, match="joint_1"):
        arm.joint_index("elbow")
    with pytest.raises(RobotModelError, match="unknown frame"):
        StateLayout(arm).frame("nope")
    with pytest.raises(RobotModelError, match="blocks are"):
        StateLayout(arm).slice("door")


def test_unsupported_joint_and_broken_urdf(tmp_path):
    text = """<robot name="r"><link name="a"/><link name="b"/>
      <joint name="j" type="floating"><parent link="a"/><child link="b"/></joint></robot>"""
    with pytest.raises(RobotModelError, match="floating"):
        Robot.from_string(text)
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    with pytest.raises(RobotModelError):
        Robot(bad)


def test_mesh_paths_and_mimic_from_string(tmp_path):
    pkg = tmp_path / "my_pkg" / "meshes"
    pkg.mkdir(parents=True)
    text = """<robot name="m">
      <link name="base"><visual><geometry><mesh filename="package://my_pkg/meshes/none.stl"/>
      </geometry></visual></link>
      <link name="a"><visual><geometry><mesh filename="missing/rel.dae"/></geometry></visual></link>
      <link name="b"/>
      <joint name="j1" type="continuous"><parent link="base"/><child link="a"/>
        <origin xyz="0.1 0 0" rpy="0.3 0 0"/><axis xyz="0 0 1"/></joint>
      <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/>
        <origin xyz="0 0.2 0"/><axis xyz="1 0 0"/><mimic joint="j1" multiplier="2" offset="0.1"/>
        <limit lower="0" upper="1" effort="1" velocity="1"/></joint>
    </robot>"""
    robot = Robot.from_string(text, base_dir=tmp_path, packages={"my_pkg": tmp_path / "my_pkg"})
    assert robot.joint_names == ["j1"]  # the mimic joint follows j1
    with_meshes = Robot.from_string(text, base_dir=tmp_path, load_meshes=True)  # missing: no error
    assert with_meshes.n_joints == 1
    lo, hi = robot.joint_limits()
    assert math.isinf(lo[0]) and math.isinf(hi[0])  # continuous
    q = torch.tensor([0.7], dtype=DT)
    robot.urdf.update_cfg(q.numpy())
    np.testing.assert_allclose(
        robot.link_pose(q, "b").numpy(), robot.urdf.get_transform("b", "base"), atol=1e-12
    )


# ------------------------------------------------------------------ objects
def test_object_poses():
    box = PlanarBody("box", height=0.05)
    pose = box.pose(torch.tensor([0.3, -0.2, 0.5], dtype=DT))
    assert torch.allclose(pose[:3, 3], torch.tensor([0.3, -0.2, 0.05], dtype=DT))
    assert torch.allclose(
        pose[:3, :3], rotation_about(torch.tensor([0.0, 0, 1]), torch.tensor(0.5, dtype=DT))
    )
    frame = torch.eye(4, dtype=DT)
    frame[:3, 3] = torch.tensor([1.0, 0.0, 0.5])
    door = Hinge("door", frame=frame, axis=(0, 0, 2))
    p = door.pose(torch.tensor([math.pi / 2], dtype=DT))
    assert torch.allclose(
        p[:3, :3] @ torch.tensor([1.0, 0, 0], dtype=DT),
        torch.tensor([0.0, 1, 0], dtype=DT),
        atol=1e-15,
    )
    drawer = Slide("drawer", frame=frame, axis=(0, 1, 0), offset=0.1, base_offset=SceneSlice(0, 3))
    y = torch.tensor([0.0, 0.0, 0.2], dtype=DT)
    pd = drawer.pose(torch.tensor([0.3], dtype=DT), y)
    assert torch.allclose(pd[:3, 3], torch.tensor([1.0, 0.4, 0.7], dtype=DT))
    # batched DoFs
    assert box.pose(torch.zeros(4, 5, 3, dtype=DT)).shape == (4, 5, 4, 4)
    with pytest.raises(RobotModelError, match="3 DoFs"):
        box.pose(torch.zeros(2, dtype=DT))


def test_state_layout(arm):
    layout = StateLayout(arm, [PlanarBody("box"), Hinge("door")], extra=[("aux", 2)])
    assert layout.dim == 13
    assert layout.slice("box") == slice(7, 10) and layout.indices("door") == [10]
    assert layout.coordinate_names[7:11] == ["box.x", "box.y", "box.theta", "door.angle"]
    x = torch.arange(13.0)
    assert layout.take(x, "aux").tolist() == [11.0, 12.0]
    assert "box" in layout.describe()
    with pytest.raises(RobotModelError, match="unique"):
        StateLayout(arm, [PlanarBody("robot")])


# ------------------------------------------------------------------ feature / constraint Jacobians
@pytest.fixture(scope="module")
def scene(arm):
    """iiwa7 + box (x, y, θ) + door angle + drawer opening: n = 12; y (10,)."""
    box = PlanarBody("box", height=0.05)
    door_frame = torch.eye(4, dtype=DT)
    door_frame[:3, 3] = torch.tensor([0.6, 0.3, 0.4])
    door = Hinge("door", frame=door_frame)
    drawer = Slide("drawer", axis=(1, 0, 0), base_offset=SceneSlice(7, 10))
    layout = StateLayout(arm, [box, door, drawer])
    gen = torch.Generator().manual_seed(5)
    b, t = 2, 4
    x = torch.randn(b, t + 1, layout.dim, generator=gen, dtype=DT) * 0.5
    y = torch.randn(b, 10, generator=gen, dtype=DT) * 0.3
    y[:, 6] = 0.2  # obstacle radius
    target = SceneFrame(PlanarBody("target", height=0.05), SceneSlice(0, 3))
    return layout, x, y, target


def _terms(layout, target, arm):
    ee, link4, box = layout.frame("ee"), layout.frame("link_4"), layout.frame("box")
    door, drawer = layout.frame("door"), layout.frame("drawer")
    spheres = link_spheres(arm, ["link_3", "link_5", "ee", "link_7"], per_cylinder=2)
    obstacles = [Sphere(None, (0.5, 0.0, 0.6), 0.1), Sphere(scene=3), Sphere(box, (0, 0, 0), 0.05)]
    return [
        Position("pos_ee", ee, point=(0.0, 0.0, 0.1)),
        Position("pos_ee_box", ee, relative_to=box, coords=(0, 1), target=(0.1, 0.0)),
        Position("pos_ee_target", ee, target=SceneSlice(3, 6), times=[2, 4]),
        Position("pos_box_target", box, relative_to=target, times="final"),
        Position("pos_ee_drawer", ee, relative_to=drawer),
        AxisAlignment("dot_ee", ee, (0, 0, 1), (0, 0, -1)),
        AxisAlignment("cross_ee_box", ee, (1, 0, 0), (0, 1, 0), reference=box, mode="cross"),
        AxisAlignment("dot_scene", link4, (0, 1, 0), SceneSlice(7, 10)),
        RelativeOrientation("rel_box_target", box, target),
        RelativeOrientation("rel_ee_door", ee, door, goal=torch.eye(3)),
        PointContact("contact", ee, box, (0, 0, 0.02), (0.1, 0, 0)),
        PointOnPlane("on_door", ee, door, normal=(0, 1, 0), plane_point=(0.2, 0, 0), offset=0.01),
        FixedDoF("door_still", layout.indices("door"), times=[1, 2]),
        MovementDirection("push", layout.indices("box")[:2], (1, 0, 0), frame=ee, lateral=0.3),
        MovementDirection("push3", [7, 8, 11], (0, 1, 0)),
        JointLimits("limits", arm, layout.indices("robot"), margin=0.05),
        SphereCollision("collide", spheres, obstacles, margin=0.01),
    ]


def test_all_term_jacobians_match_finite_differences(scene, arm):
    layout, x, y, target = scene
    terms = _terms(layout, target, arm)
    problem = Problem(4, layout.dim, terms[:10], terms[10:13], terms[13:], scene_dim=10)
    assert problem.has_constraints
    for term in terms:
        dense = check_term_jacobian(term, x, y)
        assert dense.abs().sum() > 0, f"{term.name}: Jacobian is all zero"


def test_hand_fingertip_feature_jacobian(hand):
    box = PlanarBody("box", height=0.03)
    layout = StateLayout(hand, [box])
    tip, palm = layout.frame("f1_tip"), layout.frame("palm")
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(2, 4, layout.dim, generator=gen, dtype=DT) * 0.4
    y = torch.zeros(2, 0, dtype=DT)
    for term in [
        Position("tip_box", tip, relative_to=layout.frame("box")),
        PointContact("tips", tip, layout.frame("f2_tip")),
        RelativeOrientation("palm_box", palm, layout.frame("box")),
    ]:
        check_term_jacobian(term, x, y)


def test_feature_values(arm):
    layout = StateLayout(arm, [PlanarBody("box", height=0.05)])
    x = torch.zeros(1, 2, layout.dim, dtype=DT)
    x[0, 1, 7:10] = torch.tensor([0.5, 0.2, 0.0])
    y = torch.zeros(1, 0, dtype=DT)
    pos = Position("p", layout.frame("ee"), relative_to=layout.frame("box"), times="final")
    assert torch.allclose(
        pos.evaluate(x, y).values[0, 0], torch.tensor([-0.5, -0.2, 1.256], dtype=DT)
    )
    up = AxisAlignment("up", layout.frame("ee"), (0, 0, 1), (0, 0, 1)).evaluate(x, y).values
    assert torch.allclose(up, torch.zeros_like(up), atol=1e-15)
    down = AxisAlignment("down", layout.frame("ee"), (0, 0, 1), (0, 0, -1)).evaluate(x, y).values
    assert torch.allclose(down, torch.full_like(down, -2.0))
    lim = JointLimits("lim", arm, margin=0.0).evaluate(x, y).values
    assert lim.shape == (1, 1, 14) and bool((lim < 0).all())
    with pytest.raises(RobotModelError, match="SceneSlice"):
        Position("bad", layout.frame("ee"), target=(1.0, 2.0))
    with pytest.raises(RobotModelError, match="n=5"):
        Problem(1, 5, [pos])


def test_movement_direction_signs():
    move = MovementDirection("push", [0, 1], (1, 0, 0), lateral=0.5)
    x = torch.tensor([[[0.0, 0.0], [0.1, 0.0], [0.0, 0.0], [0.1, 0.2]]], dtype=DT)
    g = move.evaluate(x, torch.zeros(1, 0, dtype=DT), jacobian=False).values[0]
    assert bool((g[0] <= 0).all())  # forward push: feasible
    assert g[1, 0] > 0  # moved backwards
    assert g[2].max() > 0  # sideways beyond the cone


def test_sphere_collision_value():
    a = Sphere(FixedFrame(), (0.0, 0.0, 0.0), 0.1)
    term = SphereCollision("c", [a], [Sphere(scene=0)], eps=0.0)
    y = torch.tensor([[0.3, 0.4, 0.0, 0.2]], dtype=DT)
    g = term.evaluate(torch.zeros(1, 2, 1, dtype=DT), y, jacobian=False).values
    assert torch.allclose(g, torch.tensor([[[0.1 + 0.2 - 0.5]]], dtype=DT))


# ------------------------------------------------------------------ design table
def test_design_table_separates_constraints_from_features(arm):
    box = PlanarBody("box", height=0.05)
    layout = StateLayout(arm, [box, Hinge("door")])
    d, t = 3, 5
    gen = torch.Generator().manual_seed(7)
    x = torch.randn(d, t + 1, layout.dim, generator=gen, dtype=DT) * 0.5
    x[:, :, 10] = 0.25  # the door never moves in any demo
    # the box sits 0.1 m in front of the end effector on steps 3..5 of every demo
    ee = arm.fk(x[:, :, :7], ["ee"])["ee"]
    x[:, 3:, 7] = ee[:, 3:, 0, 3] - 0.1
    x[:, 3:, 8] = ee[:, 3:, 1, 3]
    x[:, 3:, 9] = 0.0
    y = torch.zeros(d, 0, dtype=DT)
    terms = [
        Position(
            "contact_xy", layout.frame("ee"), relative_to=None, coords=(0, 1), times=[3, 4, 5]
        ),
        PointContact(
            "contact",
            layout.frame("ee"),
            layout.frame("box"),
            (0, 0, 0),
            (0.1, 0, 0),
            coords=(0, 1),
            times="all",
        ),
        FixedDoF("door_still", layout.indices("door")),
        StateTarget("door_final", layout.indices("door"), target=[0.25]),
        Velocity("velocity", indices=layout.indices("robot")),
    ]
    table = design_table(terms, x, y, tol=1e-9)
    roles = {r.name: r.role for r in table.rows}
    assert roles == {
        "contact_xy": "cost",
        "contact": "cost",
        "door_still": "equality",
        "door_final": "equality",
        "velocity": "cost",
    }
    contact = next(r for r in table.rows if r.name == "contact")
    assert contact.equal_steps == (3, 4, 5)  # the contact holds on steps 3..5 only
    text = str(table)
    assert "door_still" in text and "equality" in text and "cost" in text
    features, equalities = table.split(terms)
    assert [t.name for t in equalities] == ["door_still", "door_final"]
    assert len(features) == 3
    import yaml

    loaded = yaml.safe_load(table.to_yaml())
    assert loaded["equalities"] == ["door_still", "door_final"]
    assert loaded["terms"][1]["equal_steps"] == [3, 4, 5]
    # with contact restricted to steps 3..5 it becomes an equality candidate
    contact_35 = PointContact(
        "contact35",
        layout.frame("ee"),
        layout.frame("box"),
        point_b=(0.1, 0, 0),
        coords=(0, 1),
        times=[3, 4, 5],
    )
    assert design_table([contact_35], x, y, tol=1e-9).equalities == ["contact35"]
    from torchikkt.errors import ConfigError

    with pytest.raises(ConfigError, match="at least 2"):
        design_table(terms, x[:1], y[:1])


# ------------------------------------------------------------------ bench
def test_bench_kinematics_rows():
    from torchikkt.bench.kinematics import bench_kinematics

    rows = bench_kinematics(demos=1, horizon=5, repeats=2, warmup=1)
    assert [r["case"] for r in rows] == [
        "fk",
        "position_feature_jacobian",
        "orientation_feature_jacobian",
        "all",
        "fk_all_links",
        "fk_all_links_pytorch_kinematics",
    ]
    assert all(isinstance(r["seconds"], float) and r["seconds"] > 0 for r in rows)
    # our FK is exact against yourdfpy; pytorch-kinematics parses URDF origins in float32
    errors = {r["case"]: r["max_error_vs_yourdfpy"] for r in rows[4:]}
    assert errors["fk_all_links"] < 1e-14
    assert 1e-10 < errors["fk_all_links_pytorch_kinematics"] < 1e-6


def test_resolve_filename(tmp_path):
    from torchikkt.robot.urdf import resolve_filename

    mesh = tmp_path / "my_pkg" / "meshes" / "a.stl"
    mesh.parent.mkdir(parents=True)
    mesh.write_text("solid a\nendsolid a\n")
    urdf_dir = tmp_path / "my_pkg" / "urdf"
    urdf_dir.mkdir()
    assert resolve_filename("package://my_pkg/meshes/a.stl", urdf_dir) == str(mesh)
    assert resolve_filename(
        "package://other/meshes/a.stl", urdf_dir, {"other": tmp_path / "my_pkg"}
    ) == str(mesh)
    assert resolve_filename("../meshes/a.stl", urdf_dir) == str(urdf_dir / "../meshes/a.stl")
    assert resolve_filename("package://none/x.stl", urdf_dir) == "package://none/x.stl"
