"""The generic feature library of a robot tool (torchikkt.robot.feature_library)."""

from __future__ import annotations

import pytest
import torch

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
    )  # fmt: skip
    names = [c.name for c in lib]
    assert names == [
        "velocity", "acceleration", "jerk", "axis_down", "axis_up", "axis_forward",
        "axis_side", "clear_table_5cm", "clear_table_30cm", "clear_table_link_4_5cm",
        "clear_table_link_4_30cm", "reach",
    ]  # fmt: skip
    assert {c.family for c in lib} == set(FAMILIES)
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
