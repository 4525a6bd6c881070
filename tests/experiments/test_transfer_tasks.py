"""``torchikkt reproduce transfer --task via|hinge``: a via region and a door hinge moved
inside and outside the training range. Every IKKT learner keeps the moved constraints, the
copying baselines do not, and the library learner recovers a teacher in its span."""

from __future__ import annotations

import importlib.util
import json
import math

import pytest
import torch
from helpers import restore_threads  # noqa: F401  (fixture)
from test_transfer import tiny_run

from torchikkt.cli import main
from torchikkt.errors import ConfigError
from torchikkt.experiments import transfer
from torchikkt.experiments import transfer_tasks as tasks

HAS_CASADI = importlib.util.find_spec("casadi") is not None
needs_casadi = pytest.mark.skipif(
    not HAS_CASADI, reason="the teacher is planned by CasADi + IPOPT (torchikkt[bench])"
)
IKKT = ("ikkt-fixed", "ikkt-library", "cioc-fixed", "cioc-library", "ikkt-rich")
COPYING = ("mean-demo", "demo-blend", "dmp", "promp", "regressor", "demo-blend-ik", "promp-ik")


@needs_casadi
@pytest.mark.usefixtures("restore_threads")
@pytest.mark.parametrize("task", ["via", "hinge"])
def test_transfer_quick_task(tmp_path, monkeypatch, task):
    tiny_run(monkeypatch)
    path = tmp_path / "rows.json"
    rows = transfer.run(json_path=str(path), out_dir=str(tmp_path), quick=True, task=task)
    assert json.loads(path.read_text()) == json.loads(json.dumps(rows))
    assert (tmp_path / transfer.FIGURES[task]).stat().st_size > 10_000
    assert {r["task"] for r in rows} == {task} and {r["teacher"] for r in rows} == {"span"}
    by = {(r["split"], r["method"]): r for r in rows}
    assert len(by) == len(rows) == 2 * (len(IKKT) + len(COPYING))
    for split in ("interpolation", "extrapolation"):
        for name in IKKT:  # planned with the moved constraints
            assert by[split, name]["violation_max"] <= 1e-8
            if not name.startswith("cioc"):  # CIOC's fit is cut short here
                assert by[split, name]["feasible"] == 1.0
        for name in COPYING:  # a copy of the demos misses the moved via box / handle
            assert by[split, name]["violation_max"] > transfer.FEASIBLE
        library, fixed = by[split, "ikkt-library"], by[split, "ikkt-fixed"]
        # the span teacher lies in the library: the selected set is the teacher's
        assert library["fit_loss"] < 1e-18 and library["rmse_median"] < 1e-6
        assert library["teacher_cost_max"] == pytest.approx(1.0, abs=1e-6)
        assert {"jerk", "axis_down"} <= set(library["selected"].split(", "))
        assert fixed["fit_loss"] > 1e-8 and fixed["rmse_median"] > 1e-3


def test_via_scenes_lift_the_box_by_the_split_ranges():
    setup = tasks.make_setup("iiwa7", 12, "span", "via")
    ranges = tasks.VIA_SPLITS["extrapolation"]
    x0, y = tasks.draw_scenes(setup, 6, ranges, seed=4)
    again = tasks.draw_scenes(setup, 6, ranges, seed=4)
    torch.testing.assert_close(y, again[1], rtol=0, atol=0)
    assert y.shape == (6, 6) and setup.constraints.scene_dim == 6
    start = tasks.tool_points(setup, x0[:, None])[:, 0]
    middle = 0.5 * (start + y[:, :3])
    torch.testing.assert_close(y[:, 3:5], middle[:, :2], rtol=0, atol=1e-12)
    lift = (y[:, 5] - middle[:, 2]).tolist()
    assert all(any(lo <= v <= hi for lo, hi in ranges) for v in lift)
    # the box's six faces: the centre is inside, a point 1 mm beyond a face is not
    tool = tasks.tool_points(setup, x0[:1, None])[0, 0]
    inside = torch.tensor([[*y[0, :3].tolist(), *tool.tolist()]], dtype=torch.float64)
    assert tasks.violation(setup, torch.stack([x0[:1]] * 13, dim=1), inside) == 0.0
    outside = inside.clone()
    outside[0, 4] += tasks.VIA_HALF + 1e-3
    got = tasks.violation(setup, torch.stack([x0[:1]] * 13, dim=1), outside)
    assert float(got) == pytest.approx(1e-3, abs=1e-12)


def test_hinge_scenes_move_the_handle_by_the_split_ranges():
    setup = tasks.make_setup("panda", 12, "span", "hinge")
    ranges = tasks.HINGE_SPLITS["extrapolation"]
    x0, y = tasks.draw_scenes(setup, 6, ranges, seed=5)
    assert x0.shape == (6, 8) and (x0[:, 7] == 0).all() and y.shape == (6, 4)
    bent = torch.tensor(setup.spec.bent, dtype=torch.float64)
    tool = tasks.tool_points(setup, bent[None, None])[0, 0]
    closed = tasks.handle_points(y, torch.zeros(6, 1, dtype=torch.float64))[:, 0]
    shift = (closed - tool).norm(dim=1).tolist()
    assert all(any(lo - 1e-12 <= v <= hi + 1e-12 for lo, hi in ranges) for v in shift)
    assert ((y[:, 3] >= tasks.OPENING[0]) & (y[:, 3] <= tasks.OPENING[1])).all()
    # the handle stays on its circle about the hinge axis
    opened = tasks.handle_points(y, y[:, 3:4])[:, 0]
    radius = (opened - y[:, :3])[:, :2].norm(dim=1)
    torch.testing.assert_close(radius, torch.full_like(radius, tasks.RADIUS))
    angle = torch.atan2(opened[:, 1] - y[:, 1], opened[:, 0] - y[:, 0])
    torch.testing.assert_close(angle, y[:, 3])


def test_hinge_goal_solves_the_arm_and_keeps_the_door_angle():
    setup = tasks.make_setup("iiwa7", 12, "span", "hinge")
    x0, y = tasks.draw_scenes(setup, 2, tasks.HINGE_TRAIN, seed=6)
    target = tasks.goal_target(setup, y)
    assert target.shape == (2, 4)
    goal = tasks.task_goal(setup).solve(target, x0)
    assert goal.shape == (2, 8)
    torch.testing.assert_close(goal[:, 7], y[:, 3], rtol=0, atol=0)
    reached = tasks.tool_points(setup, goal[:, None])[:, 0]
    torch.testing.assert_close(reached, target[:, :3], rtol=0, atol=1e-8)
    plain = tasks.make_setup("iiwa7", 12, "span", "via")
    assert type(tasks.task_goal(plain)) is not tasks.ArmObjectGoal


def test_the_task_option_is_checked():
    assert transfer.tasks_of(None) == ["plane"]
    assert transfer.tasks_of("all") == ["plane", "via", "hinge"]
    with pytest.raises(ConfigError, match="--task must be one of plane, via, hinge, all"):
        transfer.tasks_of("door")
    with pytest.raises(ConfigError, match="unknown transfer task 'door'; known: plane"):
        tasks.make_setup("iiwa7", 12, "span", "door")
    with pytest.raises(ConfigError, match="unknown teacher 'jerk' of the via task"):
        tasks.make_setup("iiwa7", 12, "jerk", "via")


def test_only_transfer_takes_the_task_option(capsys):
    assert main(["reproduce", "door", "--task", "via"]) == 2
    assert "--task applies to experiments that take task (transfer)" in capsys.readouterr().err


@needs_casadi
@pytest.mark.parametrize("task", ["via", "hinge"])
@pytest.mark.parametrize("teacher", ["span", "outside"])
def test_the_teachers_casadi_problem_is_ours(task, teacher):
    """The IPOPT teacher's objective and every constraint row equal the torch terms'
    (the via box reads a Translation scene frame, the hinge a Hinge object of the state)."""
    from torchikkt.bench.ipopt import IpoptReference

    setup = tasks.make_setup("iiwa7", 8, teacher, task)
    x0, y = tasks.draw_scenes(setup, 2, setup.train, seed=7)
    gen = torch.Generator().manual_seed(8)
    x = x0[:, None] + 0.3 * torch.randn(2, 9, x0.shape[1], generator=gen, dtype=torch.float64)
    x[:, 0] = x0
    ref = IpoptReference(setup.teacher, setup.teacher_problem)
    with torch.no_grad():
        ours = setup.teacher(x, y)
        cons = setup.teacher_problem.evaluate_constraints(x, y, jacobian=False)
    for b in range(2):
        assert ref.objective(x[b], y[b]) == pytest.approx(float(ours[b]), rel=1e-10, abs=1e-10)
        h, g = ref.constraints(x[b], y[b])
        for mine, parts in ((h, cons.equalities), (g, cons.inequalities)):
            want = torch.cat([v.values[b].reshape(-1) for v in parts]) if parts else None
            got = torch.as_tensor(mine)
            if want is None:
                assert got.numel() == 0
            else:
                torch.testing.assert_close(got, want, rtol=0, atol=1e-10)
    assert math.isfinite(float(ours.sum()))


@pytest.mark.parametrize(("task", "family"), [("via", "height_z_"), ("hinge", "align_door_")])
def test_the_outside_teachers_lie_in_the_link_and_object_families(task, family):
    """The via teacher's elbow height and the hinge teacher's door-relative orientation are
    in the span of the library's "link_height" and "object_orientation" families: the
    ranked selection (weights normalized by the base) fits 3 training demos to rounding
    level with them, the tool's library alone cannot, and the fitted cost plans the
    teacher's motion on an extrapolation scene (demos planned by the library's own planner,
    T = 12; for speed the families of one link, the elbow, and of the tool's x axis)."""
    from torchikkt.kkt import select_features
    from torchikkt.plan import plan
    from torchikkt.robot import feature_library

    setup = tasks.make_setup("iiwa7", 12, "outside", task)
    assert any(c.name.startswith(family) for c in setup.links)  # the ikkt-links library's
    layout, tool = setup.layout, setup.layout.frame("ee")
    if task == "via":
        lib = [
            *setup.library,
            *feature_library(
                layout.dim, tool, links={"link_4": layout.frame("link_4")},
                families=("link_height",),
            ),
        ]  # fmt: skip
    else:
        lib = [
            *setup.library,
            *feature_library(
                layout.dim, tool, objects={"door": layout.frame("door")},
                object_axes={"x": (1.0, 0.0, 0.0)}, families=("object_orientation",),
            ),
        ]  # fmt: skip
    x0, y = tasks.draw_scenes(setup, 3, setup.train, seed=0)
    xt0, yt = tasks.draw_scenes(setup, 1, setup.splits["extrapolation"], seed=1)
    teach = plan(setup.teacher, setup.teacher_problem, torch.cat([x0, xt0]), torch.cat([y, yt]))
    assert bool(teach.converged.all())
    x, xt = teach.x[:3], teach.x[3:]
    opts = {"nonneg": True, "normalize": list(setup.normalize)}
    got = select_features(
        lib, setup.constraints, x, y, base=setup.base, strategy="ranked", options=opts
    )
    assert got.fit.loss < 1e-18 and any(n.startswith(family) for n in got.chosen)
    tool_only = select_features(
        setup.library, setup.constraints, x, y, base=setup.base, strategy="ranked"
    )
    assert tool_only.library.loss > 1e-12  # the tool's families leave a residual
    res = plan(got.design.cost, got.problem, xt0, yt, transfer.PLAN_OPTIONS)
    assert bool(res.converged.all()) and float(tasks.violation(setup, res.x, yt).max()) < 1e-8
    assert float((res.x - xt).abs().max()) < 1e-5
