"""Quick versions of the robot experiments (Sec. 6.4-6.6) run and meet their thresholds."""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import pytest
import torch
from helpers import load_json, restore_threads  # noqa: F401  (fixture)

from torchikkt.experiments import box_slide, door, drawer
from torchikkt.problem import Scaled
from torchikkt.tasks.robot import (
    FEATURE_SCALE,
    box_slide_task,
    box_start_states,
    drawer_scenes,
    drawer_task,
)

pytestmark = pytest.mark.usefixtures("restore_threads")


@pytest.mark.skipif(
    importlib.util.find_spec("cma") is None,
    reason="needs the optional 'cma' (torchikkt[baselines])",
)
def test_box_slide_quick(tmp_path):
    rows = box_slide.run(json_path=str(tmp_path / "rows.json"), out_dir=str(tmp_path), quick=True)
    by = {r["method"]: r for r in rows}
    assert set(by) == {"inverse KKT", "black-box CMA-ES"}
    ikkt, bb = by["inverse KKT"], by["black-box CMA-ES"]
    # inverse KKT reproduces the demos (planned with hidden weights) essentially exactly ...
    assert ikkt["traj_error"] < 1e-8
    assert ikkt["traj_error"] < bb["traj_error"]
    assert ikkt["outer_iterations"] == 1 and ikkt["evaluations"] == 0
    # ... and generalizes to new box starts and targets
    assert ikkt["test_success"] == "2/2"
    assert ikkt["test_contact_violation"] <= 1e-6
    assert bb["stop_reason"] == "budget_seconds" and bb["evaluations"] >= 1
    assert ikkt["seconds"] < bb["seconds"]
    saved = load_json(tmp_path / "rows.json")
    assert [r["method"] for r in saved] == ["inverse KKT", "black-box CMA-ES"]
    for key in ("method", "traj_error", "seconds", "outer_iterations"):
        assert all(key in r for r in saved)
    details = load_json(tmp_path / "box-slide-details.json")[0]
    assert details["design"]["parameters"] < details["design"]["candidates"]
    for name in ("box_paths.png", "box_weights.png", "box_fitness.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert_viewer(details, ["demo"] * 3 + ["plan"] * 2)


def assert_viewer(details: dict, kinds: list[str]) -> None:
    """The experiment's viewer page (torchikkt.viz) holds its demos and new plans."""
    pytest.importorskip("meshcat")
    page = Path(details["viewer"]).read_text()
    data = re.search(r'id="torchikkt-data">(.*?)</script>', page, re.S)
    assert data is not None
    assert [t["kind"] for t in json.loads(data.group(1))["tracks"]] == kinds


def test_door_quick(tmp_path):
    rows = door.run(json_path=str(tmp_path / "rows.json"), out_dir=str(tmp_path), quick=True)
    assert len(rows) == 2
    for r in rows:
        assert r["success"], r
        assert r["final_door_angle_error"] <= door.ANGLE_TOL
        assert r["contact_violation"] <= 1e-6
    saved = load_json(tmp_path / "rows.json")
    for key in ("scene", "success", "final_door_angle_error", "contact_violation"):
        assert all(key in r for r in saved)
    details = load_json(tmp_path / "door-details.json")[0]
    # while the door is locked its angle feature is inert (the FixedDoF rows span it)
    locked = list(range(1, details["steps"]["unlock"] + 1))
    assert details["design"]["inert"]["doorTarget"] == locked
    assert (tmp_path / "door_angles.png").stat().st_size > 0
    assert_viewer(details, ["demo"] * len(door.TRAIN) + ["plan"] * 2)


def test_drawer_quick(tmp_path):
    rows = drawer.run(json_path=str(tmp_path / "rows.json"), out_dir=str(tmp_path), quick=True)
    assert [r["scene"] for r in rows] == ["drawer 1", "drawer 2", "drawer 3", "drawer 4"]
    assert [r["train"] for r in rows] == [False, True, False, True]
    for r in rows:
        assert r["success"], r
        assert r["final_drawer_error"] <= drawer.CLOSED_TOL
        assert r["final_door_angle_error"] == r["final_drawer_error"]
        assert r["contact_violation"] <= 1e-6
    details = load_json(tmp_path / "drawer-details.json")[0]
    assert len(details["features"]) == 9 and len(details["constraints"]) == 2
    # on the demonstrated drawers the learned cost gives back the demos
    assert max(details["demo_scene_traj_error"]) < 1e-8
    assert (tmp_path / "drawer_paths.png").stat().st_size > 0
    assert_viewer(details, ["demo"] * 2 + ["plan"] * 4)


def test_scaled_term_scales_values_and_jacobian():
    task = box_slide_task(6, contact_step=4, extra_candidates=False)
    x = box_start_states([(0.0, 0.0, 0.0), (0.01, 0.0, 0.1)])
    x = x[:, None].expand(-1, 7, -1).clone()
    x[:, 1:, 0] += torch.linspace(0.01, 0.05, 6, dtype=torch.float64)
    y = torch.tensor([[0.2, 0.0, 0.1], [0.25, 0.02, -0.1]], dtype=torch.float64)
    term = task.features[2]  # posFinger1, a scaled Position
    assert isinstance(term, Scaled)
    got, raw = term.evaluate(x, y), term.term.evaluate(x, y)
    torch.testing.assert_close(got.values, FEATURE_SCALE * raw.values)
    torch.testing.assert_close(got.jacobian.values, FEATURE_SCALE * raw.jacobian.values)


def test_design_drops_steps_fixed_by_the_constraints():
    task = drawer_task(9, contact_step=4)
    x0, y = drawer_scenes([0.45, 0.75])
    demos = task.demos(x0, y)
    design = task.design(demos.x, demos.y)
    # before contact the drawer stands still: "closed" is equal on all demos there
    assert design.equal["closed"] == [1, 2, 3, 4]
    # in contact the tool sits on the drawer front: prePush is the same on every demo
    assert design.equal["prePush"] == list(range(4, 10))
    assert design.parameters == sum(len(v) for v in design.kept.values())
    assert design.parameters < design.candidates
