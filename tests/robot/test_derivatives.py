"""Analytic FK derivatives of the robot terms against torch.func and finite differences."""

from __future__ import annotations

import pytest
import torch
from helpers import fd_window_jacobian
from torch.func import hessian, jacfwd, vmap

from torchikkt.problem import Problem
from torchikkt.problem.windows import window_index
from torchikkt.robot import (
    AxisAlignment,
    FixedFrame,
    Hinge,
    JointLimits,
    ObjectFrame,
    PlanarBody,
    PointContact,
    PointOnPlane,
    Position,
    RelativeOrientation,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    Sphere,
    SphereCollision,
    StateLayout,
    shipped_urdf,
)
from torchikkt.robot.derivatives import link_kinematics

DT = torch.float64

# rotated origins, an oblique axis, a prismatic joint, a continuous joint, a branch and a
# mimic joint: what the iiwa (axes along z/y, pure translations) does not exercise
TOY_URDF = """<robot name="toy">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="tip"/>
  <link name="l4"/><link name="l5"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 -0.2 0.5"/><axis xyz="0 1 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0.3 0.1" rpy="-0.4 0.1 0.2"/><axis xyz="1 0 0.5"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/></joint>
  <joint name="j3" type="continuous"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.2 0 0" rpy="0 0.7 0"/><axis xyz="0 0 1"/></joint>
  <joint name="jt" type="fixed"><parent link="l3"/><child link="tip"/>
    <origin xyz="0 0.1 0.15" rpy="0.2 0 -0.3"/></joint>
  <joint name="j4" type="revolute"><parent link="l1"/><child link="l4"/>
    <origin xyz="0 0 0.25" rpy="0 0 0.4"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0.1 0.1 0" rpy="0.5 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
    <mimic joint="j1" multiplier="0.5" offset="0.2"/></joint>
</robot>"""


def _terms():
    arm = Robot(shipped_urdf("iiwa7"))
    toy = Robot.from_string(TOY_URDF)
    box = PlanarBody(
        "box", height=0.05, frame=Hinge("r", axis=(1, 1, 0)).pose(torch.tensor([0.4], dtype=DT))
    )
    box.base_offset = SceneSlice(4, 7)
    door = Hinge("door", axis=(0.0, 1.0, 1.0), base_offset=SceneSlice(1, 4))
    drawer = Slide("drawer", axis=(1.0, 0.0, 1.0), offset=0.1)
    # state: iiwa (0..6), toy (7..10), box (11..13), door (14), drawer (15)
    layout = StateLayout(arm, [box, door, drawer], extra=[("toy", 4)])
    toy_idx = layout.indices("toy")
    from torchikkt.robot import LinkFrame

    ee, l4 = layout.frame("ee"), layout.frame("link_4")
    tip, t5, t4 = (LinkFrame(toy, name, toy_idx) for name in ("tip", "l5", "l4"))
    boxf, doorf = layout.frame("box"), layout.frame("door")
    drawerf = ObjectFrame(drawer, layout.slice("drawer").start)
    scene = SceneFrame(PlanarBody("goal", height=0.1), SceneSlice(0, 3))
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    fixed = FixedFrame(Hinge("f", axis=(0, 1, 0)).pose(torch.tensor([0.3], dtype=DT)))
    terms = [
        Position("pos", ee, point=(0.0, 0.0, 0.1), target=SceneSlice(0, 3)),
        Position("pos_toy", tip, point=(0.1, -0.2, 0.05), coords=(0, 2)),
        Position("pos_mimic", t5, point=(0.1, 0.0, 0.2)),
        Position("pos_rel_box", ee, relative_to=boxf, target=(0.1, 0.2, 0.3)),
        Position("pos_rel_link", tip, relative_to=t4, coords=(1,)),
        Position("pos_rel_fixed", l4, point=(0.0, 0.1, 0.0), relative_to=fixed),
        Position("pos_door", doorf, point=(0.3, 0.1, 0.0)),
        Position("pos_drawer", drawerf, point=(0.0, 0.2, 0.1), relative_to=scene),
        AxisAlignment("dot", ee, direction=SceneSlice(4, 7)),
        AxisAlignment("dot_ref", tip, (0.0, 1.0, 0.0), reference=doorf),
        AxisAlignment("cross", ee, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), mode="cross"),
        AxisAlignment("cross_fixed", t5, (1.0, 0.0, 0.0), reference=fixed, mode="cross"),
        RelativeOrientation("rot", ee, goal=torch.eye(3, dtype=DT)[[1, 2, 0]]),
        RelativeOrientation("rot_scene", tip, scene),
        RelativeOrientation("rot_box", ee, boxf),
        PointContact("contact", ee, boxf, (0.0, 0.0, 0.1), (0.1, 0.0, 0.0), coords=(0, 1)),
        PointContact("contact_links", tip, t5, (0.0, 0.1, 0.0), (0.1, 0.0, 0.0)),
        PointOnPlane("plane", ee, table, point=(0.0, 0.0, 0.1), normal=(0.0, 1.0, 1.0)),
        PointOnPlane("plane_box", tip, boxf, normal=(1.0, 0.0, 0.2), offset=0.01, sign=-1.0),
        JointLimits("limits", arm, margin=0.05),
        SphereCollision(
            "spheres",
            [Sphere(ee, (0.0, 0.0, 0.05), 0.05), Sphere(tip, radius=0.08)],
            [Sphere(None, (0.5, 0.0, 0.3), 0.1), Sphere(scene=3), Sphere(boxf, radius=0.1)],
            margin=0.01,
        ),
    ]
    return layout.dim + 0, terms


N_STATE, TERMS = _terms()
IDS = [t.name for t in TERMS]


def _windows(seed=0, count=5):
    gen = torch.Generator().manual_seed(seed)
    xw = 0.7 * torch.randn(count, 1, N_STATE, generator=gen, dtype=DT)
    y = torch.rand(count, 7, generator=gen, dtype=DT) + 0.2
    t = torch.arange(1, count + 1, dtype=DT)
    return xw, y, t


def _torchfunc(term, xw, y, t):
    jac = vmap(jacfwd(term.window))(xw, y, t)
    vals = vmap(term.window)(xw, y, t)
    return vals, jac


@pytest.mark.parametrize("term", TERMS, ids=IDS)
def test_value_and_jacobian_match_torch_func(term):
    xw, y, t = _windows()
    term.output_dim(N_STATE)
    got = term.value_and_jacobian(xw, y, t)
    assert got is not None, f"{term.name} has no analytic derivatives"
    vals, jac = got
    want_v, want_j = _torchfunc(term, xw, y, t)
    assert jac.shape == (xw.shape[0], term.output_dim(N_STATE), 1, N_STATE)
    torch.testing.assert_close(vals, want_v, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jac, want_j, rtol=1e-10, atol=1e-11)


@pytest.mark.parametrize("term", TERMS, ids=IDS)
def test_jacobian_matches_finite_differences(term):
    xw, y, t = _windows(seed=1, count=2)
    _, jac = term.value_and_jacobian(xw, y, t)
    fd = fd_window_jacobian(term, xw, y, t)  # (order-0 windows: the last state is x_t)
    torch.testing.assert_close(fd, jac[:, :, 0], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("term", TERMS, ids=IDS)
def test_window_hessian_matches_torch_func(term):
    xw, y, t = _windows(seed=2, count=4)
    m = term.output_dim(N_STATE)
    gen = torch.Generator().manual_seed(3)
    weights = torch.randn(xw.shape[0], m, generator=gen, dtype=DT)

    def scalar(a, yy, tt, ww):
        return (term.window(a, yy, tt).reshape(-1) * ww).sum()

    want = vmap(hessian(scalar))(xw, y, t, weights).reshape(xw.shape[0], N_STATE, N_STATE)
    got = term.window_hessian(xw, y, t, weights)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)


def test_an_axis_against_a_moving_reference_has_an_analytic_hessian():
    """The ``dot`` alignment against a frame that moves with the state (a door) takes the
    product rule, not the torch.func fallback (the window Hessian test checks its values)."""
    term = next(t for t in TERMS if t.name == "dot_ref")
    xw, y, _ = _windows(seed=2, count=4)
    kins = term._kin(xw, y)
    assert kins is not None and kins[1].moving
    weights = torch.ones(4, 1, dtype=DT)
    assert term._kin_hessian(kins, y, weights) is not None


def test_link_kinematics_matches_fk_and_shares_one_pass():
    toy = Robot.from_string(TOY_URDF)
    q = torch.randn(6, toy.n_joints, dtype=DT)
    links = ["tip", "l5", "l4", "base"]
    poses, w, v, emap = link_kinematics(toy, q, links)
    torch.testing.assert_close(poses, toy.link_poses(q, links), rtol=1e-13, atol=1e-13)
    # the mimic joint j5 reads q[j1] with multiplier 0.5: two slots of l5's path use q[0]
    assert float(emap[1, :, 0].sum()) == pytest.approx(1.5)
    assert w.shape[:3] == (6, 4, 3) and v.shape == w.shape


def test_problem_evaluation_uses_the_analytic_path(monkeypatch):
    """Term.evaluate goes through value_and_jacobian and agrees with the torch.func path."""
    term = TERMS[0]
    problem = Problem(4, N_STATE, [term], scene_dim=7)
    gen = torch.Generator().manual_seed(4)
    x = 0.5 * torch.randn(2, 5, N_STATE, generator=gen, dtype=DT)
    y = torch.rand(2, 7, generator=gen, dtype=DT)
    calls = []
    original = type(term).value_and_jacobian

    def spy(self, xw, yy, tt):
        calls.append(xw.shape)
        return original(self, xw, yy, tt)

    monkeypatch.setattr(type(term), "value_and_jacobian", spy)
    (tv,) = problem.evaluate_features(x, y)
    assert calls == [(2 * 4, 1, N_STATE)]  # all B × R windows in one call
    monkeypatch.setattr(type(term), "value_and_jacobian", lambda self, xw, yy, tt: None)
    (ref,) = problem.evaluate_features(x, y)
    torch.testing.assert_close(tv.values, ref.values, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(tv.jacobian.values, ref.jacobian.values, rtol=1e-10, atol=1e-11)
    index = window_index(torch.arange(1, 5), 0)
    assert torch.equal(tv.jacobian.index, index)


def test_bench_fk_terms_rows():
    from torchikkt.bench.kinematics import bench_fk_terms

    rows = bench_fk_terms(scenes=1, horizon=2, repeats=1, warmup=0)
    assert rows[0]["term"] == "fk"
    body = rows[1:]
    assert {r["what"] for r in body} == {"value_jacobian", "window_hessian"}
    assert {"position", "point_on_plane", "sphere_collision"} <= {r["term"] for r in body}
    for r in body:
        assert r["N"] == 2 and r["analytic_s"] > 0 and r["torch_func_s"] > 0
        assert r["max_abs_diff"] < 1e-10  # the analytic and torch.func results agree


# the frame terms with a batched value-only form (the rest answer None and fall back)
VALUE_TERMS = [t for t in TERMS if not isinstance(t, (JointLimits, SphereCollision))]


@pytest.mark.parametrize("term", VALUE_TERMS, ids=[t.name for t in VALUE_TERMS])
def test_values_match_torch_func(term):
    xw, y, t = _windows(seed=5)
    got = term.values(xw, y, t)
    assert got is not None, f"{term.name} has no batched values"
    torch.testing.assert_close(got, vmap(term.window)(xw, y, t), rtol=1e-12, atol=1e-12)
    # and evaluate(jacobian=False) takes them: equal to the values of the derivative path
    x = 0.5 * torch.randn(2, 5, N_STATE, generator=torch.Generator().manual_seed(6), dtype=DT)
    yy = torch.rand(2, 7, generator=torch.Generator().manual_seed(7), dtype=DT)
    cheap = term.evaluate(x, yy, jacobian=False)
    full = term.evaluate(x, yy)
    assert cheap.jacobian is None
    torch.testing.assert_close(cheap.values, full.values, rtol=1e-13, atol=1e-13)


def test_kinematics_reused_only_inside_an_evaluation_scope(monkeypatch):
    """Values + Jacobian then the Hessian on the same windows (or some of them): one FK pass
    in a scope; a new scope, changed windows or inputs under autograd compute afresh."""
    import torchikkt.robot.features as features
    from torchikkt.problem.reuse import evaluation_scope

    term = TERMS[0]
    calls = []
    original = features.frame_kinematics

    def spy(*args, **kwargs):
        calls.append(kwargs.get("twists", True))
        return original(*args, **kwargs)

    monkeypatch.setattr(features, "frame_kinematics", spy)
    xw, y, t = _windows(seed=8)
    w = torch.ones(xw.shape[0], 3, dtype=DT)
    want = term.window_hessian(xw, y, t, w)
    calls.clear()
    with torch.no_grad(), evaluation_scope():
        term.value_and_jacobian(xw, y, t)
        got = term.window_hessian(xw, y, t, w)
        term.values(xw, y, t)  # the poses of the stored pass serve the values too
        assert calls == [True]
        term.value_and_jacobian(xw + 1e-3, y, t)  # other windows: a new pass
        term.values(xw + 1e-3, y + 0.5, t)  # another scene: a new pass, poses only
        assert calls == [True, True, False]
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with torch.no_grad(), evaluation_scope():  # some of the stored windows: gathered
        term.value_and_jacobian(xw, y, t)
        rows = torch.tensor([3, 1])
        sub = term.window_hessian(xw[rows], y[rows], t[rows], w[rows])
        assert calls == [True, True, False, True]
        torch.testing.assert_close(sub, want[rows], rtol=0, atol=0)
        other = xw[rows].clone()
        other[0, 0, 0] += 1e-3  # a row not among them: a new pass
        term.value_and_jacobian(other, y[rows], t[rows])
        assert calls == [True, True, False, True, True]
    calls.clear()
    calls.extend([True, True, False])
    with torch.no_grad(), evaluation_scope():  # a new scope starts empty
        term.value_and_jacobian(xw + 1e-3, y, t)
    tracked = xw.clone().requires_grad_(True)
    with evaluation_scope():  # inputs under autograd: no reuse
        term.value_and_jacobian(tracked, y, t)
        term.value_and_jacobian(tracked, y, t)
    with torch.no_grad():  # no scope: no reuse
        term.value_and_jacobian(xw, y, t)
        term.value_and_jacobian(xw, y, t)
    assert calls == [True, True, False] + [True] * 5


# the state is the iiwa's joints alone: its slots are the state coordinates in order, so the
# analytic forms skip the slot → state map (FrameKin.identity)
_ARM = Robot(shipped_urdf("iiwa7"))
_ARM_EE = StateLayout(_ARM).frame("ee")
_TABLE = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
JOINT_TERMS = [
    Position("j_pos", _ARM_EE, point=(0.0, 0.0, 0.1), target=SceneSlice(0, 3)),
    PointOnPlane("j_plane", _ARM_EE, _TABLE, point=(0.0, 0.0, 0.1), normal=(0.0, 1.0, 1.0)),
    AxisAlignment("j_cross", _ARM_EE, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), mode="cross"),
    RelativeOrientation("j_rot", _ARM_EE),
]


@pytest.mark.parametrize("term", JOINT_TERMS, ids=[t.name for t in JOINT_TERMS])
def test_joint_state_terms_match_torch_func(term):
    from torchikkt.robot.derivatives import frame_kinematics

    gen = torch.Generator().manual_seed(11)
    xw = 0.7 * torch.randn(6, 1, 7, generator=gen, dtype=DT)
    y = torch.rand(6, 4, generator=gen, dtype=DT) + 0.2
    t = torch.arange(1, 7, dtype=DT)
    assert frame_kinematics([_ARM_EE], xw[:, 0], y)[0].identity
    vals, jac = term.value_and_jacobian(xw, y, t)
    want_v, want_j = _torchfunc(term, xw, y, t)
    torch.testing.assert_close(vals, want_v, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jac, want_j, rtol=1e-10, atol=1e-11)
    w = torch.randn(6, term.output_dim(7), generator=gen, dtype=DT)

    def scalar(a, yy, tt, ww):
        return (term.window(a, yy, tt).reshape(-1) * ww).sum()

    want_h = vmap(hessian(scalar))(xw, y, t, w).reshape(6, 7, 7)
    got_h = term.window_hessian(xw, y, t, w)
    torch.testing.assert_close(got_h, want_h, rtol=1e-10, atol=1e-10)


def test_scene_frame_kinematics_reused_for_equal_scenes_in_a_scope():
    """A pose read from y is computed once per scope for equal y (one object, which the
    plane's world normal is keyed on); other scenes, no scope or autograd compute afresh."""
    from torchikkt.problem.reuse import evaluation_scope
    from torchikkt.robot.derivatives import frame_kinematics

    gen = torch.Generator().manual_seed(12)
    x = torch.randn(5, 7, generator=gen, dtype=DT)
    y = torch.rand(5, 4, generator=gen, dtype=DT)
    frames = [_ARM_EE, _TABLE]
    with torch.no_grad(), evaluation_scope():
        first = frame_kinematics(frames, x, y)[1]
        again = frame_kinematics(frames, x + 1.0, y.clone())[1]
        assert again is first
        other = frame_kinematics(frames, x, y + 0.1)[1]
        assert other is not first
        torch.testing.assert_close(other.origin[:, 2], first.origin[:, 2] + 0.1)
    with torch.no_grad():
        assert frame_kinematics(frames, x, y)[1] is not frame_kinematics(frames, x, y)[1]
    term = JOINT_TERMS[1]
    xw = x[:, None]
    want = term.value_and_jacobian(xw, y, torch.ones(5, dtype=DT))
    with torch.no_grad(), evaluation_scope():
        for shift in (0.0, 0.3, 0.0):  # the normal kept for the scene frame serves all three
            got = term.value_and_jacobian(xw + shift, y, torch.ones(5, dtype=DT))
            ref = _torchfunc(term, xw + shift, y, torch.ones(5, dtype=DT))
            torch.testing.assert_close(got[0], ref[0], rtol=1e-12, atol=1e-12)
            torch.testing.assert_close(got[1], ref[1], rtol=1e-10, atol=1e-11)
    torch.testing.assert_close(got[1], want[1], rtol=0, atol=0)


def test_link_kinematics_twists_match_the_pose_derivatives():
    """w and v of every slot against torch.func derivatives of the toy robot's poses (an
    oblique axis, a prismatic and a mimic joint)."""
    toy = Robot.from_string(TOY_URDF)
    q = torch.randn(3, toy.n_joints, generator=torch.Generator().manual_seed(13), dtype=DT)
    links = ["tip", "l5"]
    poses, w, v, emap = link_kinematics(toy, q, links)
    for j, link in enumerate(links):
        dpose = vmap(jacfwd(lambda qq, name=link: toy.link_pose(qq, name)))(q)  # (N,4,4,nq)
        rot, org = poses[:, j, :3, :3], poses[:, j, :3, 3]
        # ∂o/∂q = (v + ω × o) E and ∂R/∂q = [ω]× R E, E = emap[j] (S, nq)
        do = v[:, j] + torch.linalg.cross(w[:, j], org[:, :, None].expand_as(w[:, j]), dim=1)
        torch.testing.assert_close(do @ emap[j], dpose[:, :3, 3], rtol=1e-10, atol=1e-11)
        om = w[:, j] @ emap[j]  # (N, 3, nq)
        for i in range(toy.n_joints):
            want = torch.linalg.cross(om[:, :, i, None].expand_as(rot), rot, dim=1)
            torch.testing.assert_close(want, dpose[:, :3, :3, i], rtol=1e-10, atol=1e-11)


def test_torch_func_fallback_twice_with_other_window_counts():
    """The torch.func window Hessian (a moving reference frame) caches the robot's FK
    constants on first use inside the transform; they must stay usable by the next call."""
    term = next(t for t in TERMS if t.name == "plane_box")
    toy = term.frames[0].robot
    toy._tensors.clear()
    for count in (6, 3):
        xw, y, t = _windows(seed=14, count=count)
        w = torch.ones(count, 1, dtype=DT)

        def scalar(a, yy, tt, ww):
            return (term.window(a, yy, tt).reshape(-1) * ww).sum()

        want = vmap(hessian(scalar))(xw, y, t, w).reshape(count, N_STATE, N_STATE)
        torch.testing.assert_close(term.window_hessian(xw, y, t, w), want, rtol=0, atol=0)


def test_point_on_plane_follows_a_changed_plane():
    """n · c is kept between calls; a new normal or a plane point written in place is seen."""
    term = PointOnPlane("p", _ARM_EE, _TABLE, point=(0.0, 0.0, 0.1), plane_point=(0.0, 0.0, 0.2))
    gen = torch.Generator().manual_seed(15)
    xw = 0.7 * torch.randn(4, 1, 7, generator=gen, dtype=DT)
    y = torch.rand(4, 4, generator=gen, dtype=DT)
    t = torch.ones(4, dtype=DT)
    for change in (None, "normal", "point"):
        if change == "normal":
            term.normal = torch.tensor([0.0, 0.6, 0.8], dtype=DT)
        elif change == "point":
            term.plane_point[2] = -0.3
        got = term.value_and_jacobian(xw, y, t)[0]
        torch.testing.assert_close(got, vmap(term.window)(xw, y, t), rtol=1e-12, atol=1e-12)
