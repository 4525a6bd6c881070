"""The generic feature library of a robot tool (torchikkt.robot.feature_library)."""

from __future__ import annotations

import pytest
import torch
from helpers import fd_window_jacobian

from torchikkt.errors import ConfigError
from torchikkt.robot import (
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    feature_library,
    shipped_urdf,
)
from torchikkt.robot.library import FAMILIES, jerk

DT = torch.float64


def iiwa():
    layout = StateLayout(Robot(shipped_urdf("iiwa7")))
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    return layout, table


def test_the_library_lists_every_family_with_its_weight_map():
    layout, table = iiwa()
    lib = feature_library(
        layout.dim, layout.frame("ee"), point=(0, 0, 0.1), target=SceneSlice(0, 3),
        planes={"table": table}, clearances=(0.05, 0.3), links={"link_4": layout.frame("link_4")},
        families=[f for f in FAMILIES if f not in ("link_height", "object_orientation")],
    )  # fmt: skip
    names = [c.name for c in lib]
    assert names == [
        "velocity", "acceleration", "jerk", "axis_down", "axis_up", "axis_forward",
        "axis_side", "clear_table_5cm", "clear_table_30cm", "clear_table_link_4_5cm",
        "clear_table_link_4_30cm", "reach",
    ]  # fmt: skip
    assert {c.family for c in lib} == set(FAMILIES) - {"link_height", "object_orientation"}
    assert {c.name for c in lib if c.weights == "direct"} == {
        "clear_table_5cm", "clear_table_30cm", "clear_table_link_4_5cm", "clear_table_link_4_30cm"
    }  # fmt: skip
    no_reach = feature_library(layout.dim, layout.frame("ee"), families=("smoothness",))
    assert [c.name for c in no_reach] == ["velocity", "acceleration", "jerk"]


def test_clearance_is_the_tool_height_above_the_plane_minus_the_offset():
    layout, table = iiwa()
    lib = feature_library(
        layout.dim, layout.frame("ee"), planes={"table": table}, clearances=(0.3,)
    )
    clear = next(c.term for c in lib if c.family == "clearance")
    q = torch.zeros(1, 7, dtype=DT) + 0.2
    y = torch.tensor([[0.0, 0.0, 0.0, 0.25]], dtype=DT)
    ee = layout.robot.fk(q, ["ee"])["ee"][0, 2, 3]
    got = clear.window(q, y[0], torch.tensor(1.0, dtype=DT))
    want = ee - 0.25 - 0.3
    torch.testing.assert_close(got.reshape(()), want, rtol=0, atol=1e-12)


def test_link_clearance_is_the_link_origin_height_above_the_plane_minus_the_offset():
    layout, table = iiwa()
    links = {"link_4": layout.frame("link_4")}
    lib = feature_library(
        layout.dim, layout.frame("ee"), planes={"table": table}, links=links, clearances=(0.3,)
    )
    clear = next(c.term for c in lib if c.family == "link_clearance")
    q = torch.zeros(1, 7, dtype=DT) + 0.2
    y = torch.tensor([[0.0, 0.0, 0.0, 0.25]], dtype=DT)
    elbow = layout.robot.fk(q, ["link_4"])["link_4"][0, 2, 3]
    got = clear.window(q, y[0], torch.tensor(1.0, dtype=DT))
    torch.testing.assert_close(got.reshape(()), elbow - 0.25 - 0.3, rtol=0, atol=1e-12)
    no_plane = feature_library(layout.dim, layout.frame("ee"), links=links)
    assert not [c for c in no_plane if c.family == "link_clearance"]  # a clearance needs a plane


def test_jerk_is_the_third_difference():
    n = 3
    term = jerk(n)
    x = torch.randn(4, n, dtype=DT, generator=torch.Generator().manual_seed(0))
    got = term.window(x, torch.zeros(0, dtype=DT), torch.tensor(3.0, dtype=DT))
    torch.testing.assert_close(got, x[3] - 3 * x[2] + 3 * x[1] - x[0], rtol=0, atol=1e-14)


def test_bad_families_and_sizes_are_config_errors():
    layout, _ = iiwa()
    with pytest.raises(ConfigError, match="families"):
        feature_library(layout.dim, layout.frame("ee"), families=("colour",))
    with pytest.raises(ConfigError, match="families"):
        feature_library(layout.dim, layout.frame("ee"), families=())
    with pytest.raises(ConfigError, match="state_dim"):
        feature_library(0, layout.frame("ee"))


# ------------------------------------------------------------------------------------------
# the link height and object orientation families (issue 24: the via and hinge teachers)
# ------------------------------------------------------------------------------------------


def door_layout():
    from torchikkt.robot import Hinge

    door = Hinge("door", axis=(0.0, 0.0, 1.0), base_offset=SceneSlice(0, 3))
    return StateLayout(Robot(shipped_urdf("iiwa7")), [door])


def _windows(n, seed, count=3):
    gen = torch.Generator().manual_seed(seed)
    xw = 0.7 * torch.randn(count, 1, n, generator=gen, dtype=DT)
    y = torch.rand(count, 4, generator=gen, dtype=DT)
    return xw, y, torch.arange(1, count + 1, dtype=DT)


def _check_derivatives(term, n):
    """The analytic value and Jacobian against torch.func and central differences."""
    from torch.func import jacfwd, vmap

    xw, y, t = _windows(n, seed=11)
    vals, jac = term.value_and_jacobian(xw, y, t)
    torch.testing.assert_close(vals, vmap(term.window)(xw, y, t), rtol=1e-12, atol=1e-12)
    want = vmap(jacfwd(term.window))(xw, y, t)
    torch.testing.assert_close(jac, want, rtol=1e-10, atol=1e-11)
    fd = fd_window_jacobian(term, xw, y, t)  # (order-0 windows: the last state is x_t)
    torch.testing.assert_close(fd, jac[:, :, 0], rtol=1e-6, atol=1e-8)


def test_link_height_is_the_link_origin_along_a_world_axis_minus_the_offset():
    layout, _ = iiwa()
    links = {"link_4": layout.frame("link_4")}
    lib = feature_library(layout.dim, layout.frame("ee"), links=links, heights=(0.0, 0.6))
    heights = [c for c in lib if c.family == "link_height"]
    assert [c.name for c in heights] == ["height_z_link_4_0cm", "height_z_link_4_60cm"]
    assert {c.weights for c in heights} == {"shared"}  # no plane: one weight over all steps
    q = torch.zeros(1, 7, dtype=DT) + 0.2
    elbow = layout.robot.fk(q, ["link_4"])["link_4"][0, :3, 3]
    y = torch.zeros(4, dtype=DT)
    got = heights[1].term.window(q, y, torch.tensor(1.0, dtype=DT))
    torch.testing.assert_close(got.reshape(()), elbow[2] - 0.6, rtol=0, atol=1e-12)
    side = feature_library(
        layout.dim, layout.frame("ee"), links=links, heights=(0.1,), height_axes={"y": (0, 1, 0)},
        families=("link_height",),
    )  # fmt: skip
    assert [c.name for c in side] == ["height_y_link_4_10cm"]
    got = side[0].term.window(q, y, torch.tensor(1.0, dtype=DT))
    torch.testing.assert_close(got.reshape(()), elbow[1] - 0.1, rtol=0, atol=1e-12)
    for c in heights + side:
        _check_derivatives(c.term, layout.dim)


def test_two_height_offsets_span_every_height_between_them():
    """w_0 (z - 0)² + w_1 (z - 1.5)² has the gradient of (w_0 + w_1)(z - c)²,
    c = 1.5 w_1 / (w_0 + w_1): the teacher's elbow height is in the nonnegative span."""
    layout, _ = iiwa()
    frame = layout.frame("link_4")
    lo, hi = (
        c.term
        for c in feature_library(layout.dim, layout.frame("ee"), links={"link_4": frame})
        if c.family == "link_height"
    )
    from torchikkt.robot import FixedFrame, PointOnPlane

    c = 0.83
    teacher = PointOnPlane("elbow", frame, FixedFrame(), plane_point=(0.0, 0.0, c))
    w1 = c / 1.5
    q = (0.3 * torch.randn(5, 7, dtype=DT, generator=torch.Generator().manual_seed(2)))[:, None]
    y, t = torch.zeros(5, 4, dtype=DT), torch.ones(5, dtype=DT)

    def grad(terms, weights):
        out = torch.zeros(5, 7, dtype=DT)
        for term, w in zip(terms, weights):
            v, j = term.value_and_jacobian(q, y, t)
            out += 2 * w * (v[:, :, None, None] * j).sum(dim=1)[:, 0]
        return out

    torch.testing.assert_close(grad([lo, hi], [1 - w1, w1]), grad([teacher], [1.0]))


def test_object_orientation_candidates_are_the_icosahedral_frame_in_the_object():
    layout = door_layout()
    doorf = layout.frame("door")
    lib = feature_library(
        layout.dim, layout.frame("ee"), objects={"door": doorf}, object_axes={"x": (1, 0, 0)},
        families=("object_orientation",),
    )  # fmt: skip
    assert len(lib) == 12 and lib[0].name == "align_door_x_0+" and lib[1].name == "align_door_x_0-"
    assert {c.weights for c in lib} == {"shared"}
    from torchikkt.robot.library import ICOSAHEDRON

    g = torch.tensor(ICOSAHEDRON, dtype=DT)
    torch.testing.assert_close(g.T @ g, 2 * torch.eye(3, dtype=DT))  # a tight frame
    gram = (g @ g.T).abs() + torch.eye(6, dtype=DT) * (5**-0.5 - 1)
    torch.testing.assert_close(gram, torch.full((6, 6), 5**-0.5, dtype=DT))  # equiangular
    # the value: the tool's x axis against ±g_k turned with the door (its angle x[7])
    x = torch.zeros(8, dtype=DT) + 0.3
    y = torch.tensor([0.5, 0.1, 0.2, 0.0], dtype=DT)
    a = layout.robot.fk(x[None, :7], ["ee"])["ee"][0, :3, 0]
    c, s = float(torch.cos(x[7])), float(torch.sin(x[7]))
    turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=DT)
    for k in (0, 1, 7):
        sign = 1.0 if k % 2 == 0 else -1.0
        want = a @ (turn @ (sign * g[k // 2])) - 1
        got = lib[k].term.window(x[None], y, torch.tensor(1.0, dtype=DT))
        torch.testing.assert_close(got.reshape(()), want, rtol=0, atol=1e-12)
    for c in lib[:4]:
        _check_derivatives(c.term, layout.dim)  # the door angle moves the reference frame


def test_frame_weights_give_any_object_relative_alignment_up_to_a_constant():
    """Σ w_k (a·(±g_k) - 1)² = (a·d - 1)² + const for every unit a, with w ≥ 0, and the
    cost's gradient in the state (arm joints and the door angle) equals the teacher's."""
    from torchikkt.robot import AxisAlignment, frame_weights
    from torchikkt.robot.library import ICOSAHEDRON

    gen = torch.Generator().manual_seed(3)
    g = torch.tensor(ICOSAHEDRON, dtype=DT)
    dirs = torch.cat([g[:, None], -g[:, None]], dim=1).reshape(12, 3)
    for _ in range(4):
        d = torch.randn(3, generator=gen, dtype=DT)
        w = frame_weights(d)
        assert bool((w >= 0).all()) and w.shape == (12,)
        d = d / d.norm()
        a = torch.randn(50, 3, generator=gen, dtype=DT)
        a = a / a.norm(dim=1, keepdim=True)
        mix = ((a @ dirs.T - 1) ** 2) @ w
        diff = mix - (a @ d - 1) ** 2
        torch.testing.assert_close(diff, diff[:1].expand_as(diff), rtol=0, atol=1e-12)
    layout = door_layout()
    doorf, tool = layout.frame("door"), layout.frame("ee")
    lib = feature_library(
        layout.dim, tool, objects={"door": doorf}, object_axes={"x": (1, 0, 0)},
        families=("object_orientation",),
    )  # fmt: skip
    d = (0.6, -0.8, 0.0)
    teacher = AxisAlignment("turn", tool, (1, 0, 0), d, reference=doorf)
    xw, y, t = _windows(layout.dim, seed=12, count=4)

    def grad(terms, weights):
        out = torch.zeros(4, layout.dim, dtype=DT)
        for term, wk in zip(terms, weights):
            v, j = term.value_and_jacobian(xw, y, t)
            out += 2 * wk * (v[:, :, None, None] * j).sum(dim=1)[:, 0]
        return out

    want = grad([teacher], [1.0])
    got = grad([c.term for c in lib], frame_weights(d).tolist())
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    assert float(want[:, 7].abs().max()) > 1e-3  # the door angle is in the gradient
    with pytest.raises(ConfigError, match="nonzero 3-vector"):
        frame_weights((0.0, 0.0, 0.0))
