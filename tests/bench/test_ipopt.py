"""The CasADi + IPOPT reference of ``bench plan`` builds the same problem as ours."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch

from torchikkt.bench.ipopt import IpoptReference, require_casadi
from torchikkt.bench.plan_ipopt import (
    BENCH_KEYS,
    MINIMA_KEYS,
    bench_plan_ipopt,
    compare_minima,
)
from torchikkt.cli import main
from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError, MissingDependencyError
from torchikkt.plan import plan
from torchikkt.problem import Function, Problem, Velocity
from torchikkt.robot import (
    AxisAlignment,
    FixedFrame,
    Hinge,
    JointLimits,
    MovementDirection,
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
from torchikkt.tasks import arm_problem, iiwa_task

DT = torch.float64


def _same_problem(cost, problem, x, y):
    """Objective and every constraint row of the CasADi build equal ours at ``x``."""
    ref = IpoptReference(cost, problem, scene_dim=y.shape[1])
    with torch.no_grad():
        ours = cost(x, y).detach()
        cons = problem.evaluate_constraints(x, y, jacobian=False)
    for b in range(x.shape[0]):
        theirs = ref.objective(x[b], y[b])
        assert theirs == pytest.approx(float(ours[b]), rel=1e-12, abs=1e-12)
        h, g = ref.constraints(x[b], y[b])
        h_ours = [v.values[b].reshape(-1) for v in cons.equalities]
        g_ours = [v.values[b].reshape(-1) for v in cons.inequalities]
        for mine, want in ((h, h_ours), (g, g_ours)):
            want_np = torch.cat(want).numpy() if want else np.zeros(0)
            np.testing.assert_allclose(mine, want_np, rtol=1e-12, atol=1e-12)
    return ref


def test_arm_reference_is_the_same_problem():
    cost, problem, x0, y = arm_problem(8, 7, batch=2)
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(2, 9, 7, generator=gen, dtype=DT)
    x[:, 0] = x0
    _same_problem(cost, problem, x, y)


def test_iiwa_reference_is_the_same_problem():
    cost, problem, x0, y = iiwa_task(10, 2)
    gen = torch.Generator().manual_seed(2)
    x = x0[:, None] + 0.3 * torch.randn(2, 11, 7, generator=gen, dtype=DT)
    x[:, 0] = x0
    _same_problem(cost, problem, x, y)


def test_every_translator_matches_its_torch_term():
    """One problem using every robot term and frame type the reference translates."""
    arm = Robot(shipped_urdf("iiwa7"))
    box = PlanarBody("box", height=0.05, base_offset=SceneSlice(4, 7))
    door = Hinge("door", axis=(0.0, 1.0, 1.0))
    layout = StateLayout(arm, [box, door])
    ee, l4 = layout.frame("ee"), layout.frame("link_4")
    boxf = layout.frame("box")
    target_box = SceneFrame(PlanarBody("goal", height=0.1), SceneSlice(0, 3))
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0), offset=0.1), SceneSlice(3, 4))
    doorf = ObjectFrame(door, layout.slice("door").start)
    world = FixedFrame(torch.eye(4, dtype=DT).index_fill(1, torch.tensor([3]), 0.2))
    features = [
        Velocity("vel"),
        Position("pos", ee, point=(0.0, 0.0, 0.1), relative_to=boxf, target=(0.1, 0.2, 0.3)),
        Position("pos_y", l4, coords=(0, 2), target=SceneSlice(1, 3)),
        AxisAlignment("dot", ee, direction=SceneSlice(4, 7), reference=doorf),
        AxisAlignment("cross", ee, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), mode="cross"),
        RelativeOrientation("rot", ee, target_box, goal=torch.eye(3, dtype=DT)[[1, 0, 2]]),
    ]
    equalities = [
        PointContact("contact", ee, boxf, (0.0, 0.0, 0.1), (0.1, 0.0, 0.0), coords=(0, 1)),
        PointOnPlane("plane", ee, table, normal=(0.0, 1.0, 1.0), offset=0.01, times=[2, 3]),
        PointOnPlane("wall", l4, world, sign=-1.0, times="final"),
        RelativeOrientation("rot_eq", l4, boxf, goal=torch.eye(3, dtype=DT)[[1, 2, 0]], times=[1]),
    ]
    spheres = [Sphere(ee, (0.0, 0.0, 0.05), 0.05), Sphere(l4, radius=0.08)]
    obstacles = [Sphere(None, (0.5, 0.0, 0.3), 0.1), Sphere(scene=3), Sphere(boxf, radius=0.1)]
    inequalities = [
        JointLimits("limits", arm, margin=0.05),
        MovementDirection("push", [7, 8], (1.0, 0.0, 0.0), frame=ee, lateral=0.3),
        MovementDirection("push3", [7, 8, 9], (0.0, 1.0, 0.0), frame=doorf, times=[4]),
        SphereCollision("collide", spheres, obstacles, margin=0.01),
    ]
    horizon = 4
    problem = Problem(horizon, layout.dim, features, equalities, inequalities, scene_dim=7)
    cost = SquaredFeatureCost(features, horizon, "direct")
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for m in cost.weight_maps():
            m.set_params(torch.rand(m.rho.numel(), generator=gen, dtype=DT) + 0.5)
    x = 0.5 * torch.randn(2, horizon + 1, layout.dim, generator=gen, dtype=DT)
    y = torch.rand(2, 7, generator=gen, dtype=DT)
    _same_problem(cost, problem, x, y)


def test_reference_finds_our_optimum():
    cost, problem, x0, y = arm_problem(12, 7)
    ours = plan(cost, problem, x0, y)
    ref = IpoptReference(cost, problem)
    sol = ref.solve(x0[0], y[0])
    assert sol["success"] and sol["iterations"] > 0
    f_ipopt = float(cost(sol["x"][None], y).detach()[0])
    assert float(ours.objective[0]) == pytest.approx(f_ipopt, rel=1e-6)


def test_unsupported_terms_are_named():
    features = [Function("mine", lambda xw, y: xw[0, :1] ** 2, dim=1)]
    problem = Problem(3, 2, features)
    with pytest.raises(ConfigError, match="'mine'.*no CasADi translation"):
        IpoptReference(SquaredFeatureCost(features, 3), problem)

    class Custom(Velocity):
        def window(self, xw, y, t):
            return 2.0 * (xw[1] - xw[0])

    features = [Custom("custom")]
    with pytest.raises(ConfigError, match="'custom'"):
        IpoptReference(SquaredFeatureCost(features, 3), Problem(3, 2, features))


def test_bench_rows_have_the_contract_keys():
    rows = bench_plan_ipopt([("arm7", 10, 2)], repeats=1)
    (row,) = rows
    assert set(BENCH_KEYS) <= set(row)
    assert row["B"] == 2 and row["T"] == 10
    assert row["ratio"] == pytest.approx(row["ipopt_total_s"] / row["ours_total_s"])
    assert row["ipopt_s"] == pytest.approx(row["ipopt_total_s"] / 2)
    assert row["ours_converged"] == 2 and row["ipopt_succeeded"] == 2
    assert abs(row["objective_rel_diff"]) < 1e-6
    assert row["ipopt_build_s"] > 0 and row["ipopt_iterations"] > 0


def test_fk_task_minimum_is_no_worse_than_ipopt():
    """From the same start, our plan of the FK task ends no higher than IPOPT's (1e-6 rel)."""
    (row,) = compare_minima([12], [0], batch=2)
    assert set(MINIMA_KEYS) <= set(row)
    assert row["ours_converged"] == 2 and row["ipopt_succeeded"] == 2
    assert row["worse"] == 0 and row["worse"] + row["better"] + row["same"] == 2
    assert row["worst_rel_diff"] <= 1e-6
    assert len(row["rel_diff"]) == 2


def test_missing_casadi_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi raises ImportError
    with pytest.raises(MissingDependencyError, match=r"pip install 'torchikkt\[bench\]'"):
        require_casadi()
    assert main(["bench", "plan"]) == 2
    err = capsys.readouterr().err
    assert "torchikkt[bench]" in err and "Traceback" not in err


def test_bench_plan_seeds_must_be_positive(capsys):
    assert main(["bench", "plan", "--seeds", "0"]) == 2
    assert "--seeds must be at least 1" in capsys.readouterr().err
