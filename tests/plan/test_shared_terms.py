"""The robot terms' shared kinematics pass in the planner (plan/shared_terms.py).

Every evaluation with the shared pass must give the numbers of the term-by-term evaluation
(the robot terms opted out), on scenes, subsets of scenes, with and without derivatives and
second-order parts; the gradient must be that of the objective (finite differences); and the
pass must run once per evaluation.
"""

from __future__ import annotations

import pytest
import torch

import torchikkt.robot.derivatives as derivatives_module
import torchikkt.robot.features as features_module
from torchikkt.costs import SquaredFeatureCost
from torchikkt.plan import Planner, PlanOptions
from torchikkt.plan.model import Model
from torchikkt.problem import Acceleration, Problem
from torchikkt.problem.reuse import evaluation_scope
from torchikkt.robot import (
    AxisAlignment,
    FixedFrame,
    Hinge,
    JointLimits,
    PlanarBody,
    PointContact,
    PointOnPlane,
    Position,
    RelativeOrientation,
    Robot,
    SceneFrame,
    SceneSlice,
    Slide,
    StateLayout,
    shipped_urdf,
)
from torchikkt.robot.features import FrameTerm
from torchikkt.tasks import reach_touch_task

DT = torch.float64
T = 7


def _problem():
    """Features on different steps (a moving reference frame among them, which has no shared
    Hessian), contacts and a plane on others, a box in the state; scenes of 7 entries."""
    arm = Robot(shipped_urdf("iiwa7"))
    box = PlanarBody("box", height=0.05)
    layout = StateLayout(arm, [box])
    ee, l4, boxf = layout.frame("ee"), layout.frame("link_4"), layout.frame("box")
    goal = SceneFrame(PlanarBody("goal", height=0.1), SceneSlice(0, 3))
    table = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    fixed = FixedFrame(Hinge("f", axis=(0, 1, 0)).pose(torch.tensor([0.3], dtype=DT)))
    features = [
        Acceleration("acc", from_rest=True),
        Position("reach", ee, point=(0.0, 0.0, 0.1), target=SceneSlice(0, 3), times=[5, 6, 7]),
        Position("rel", ee, relative_to=l4, coords=(0, 2), times=[2, 3]),  # moving reference
        Position("fixed", l4, relative_to=fixed, times="all"),
        AxisAlignment("dot", ee, direction=SceneSlice(4, 7), times=[6, 7]),
        AxisAlignment("cross", ee, (1.0, 0.0, 0.0), reference=goal, mode="cross", times=[7]),
        RelativeOrientation("rot", ee, goal, times=[4, 7]),
    ]
    equalities = [
        PointOnPlane("plane", ee, table, point=(0.0, 0.0, 0.1), times=[3, 4]),
        PointContact("touch", ee, boxf, (0.0, 0.0, 0.1), coords=(0, 1), times=[4]),
    ]
    inequalities = [
        JointLimits("limits", arm),
        PointOnPlane("above", l4, table, sign=-1.0, times="all"),
    ]
    problem = Problem(T, layout.dim, features, equalities, inequalities, scene_dim=7)
    weights = {f.name: {"type": "direct", "init": 1.0 + i} for i, f in enumerate(features)}
    cost = SquaredFeatureCost(features, T, weights=weights)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():  # weights that differ from step to step
        for f in features:
            rho = cost.weight_map(f.name).rho
            rho.mul_(0.5 + torch.rand(rho.shape, generator=gen, dtype=DT))
    return cost, problem, layout.dim


def _data(n, b=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x = 0.4 * torch.randn(b, T + 1, n, generator=gen, dtype=DT)
    y = torch.rand(b, 7, generator=gen, dtype=DT) + 0.2
    return x, y


def _evaluations(x, y, scenes, kw, shared: bool, monkeypatch):
    cost, problem, _ = _problem()
    with monkeypatch.context() as m:
        if not shared:
            m.setattr(FrameTerm, "shared_pass", lambda self: None)
        model = Model(cost, problem, PlanOptions(warn=False), x, y)
        with evaluation_scope():
            ev = model.evaluate(x[scenes], scenes, **kw)
            obj = model.objective(x[scenes], scenes)
    return model, ev, obj


def _close(a, b):
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "kw",
    [
        {"derivatives": False},
        {"derivatives": True},
        {"derivatives": True, "curvature": True},
        {"derivatives": True, "curvature": True, "split_curvature": True},
    ],
)
@pytest.mark.parametrize("scenes", [[0, 1, 2], [2, 0]])
def test_shared_pass_gives_the_term_by_term_numbers(kw, scenes, monkeypatch):
    n = _problem()[2]
    x, y = _data(n)
    idx = torch.tensor(scenes)
    model, ev, obj = _evaluations(x, y, idx, kw, True, monkeypatch)
    members = {m.term.name for g in model.prepared.shared for m in g.members}
    # every nonlinear robot term but the feature with a moving reference (no shared Hessian)
    assert members == {"reach", "fixed", "dot", "cross", "rot", "plane", "touch", "above"}
    _, want, want_obj = _evaluations(x, y, idx, kw, False, monkeypatch)
    _close(ev.f, want.f)
    _close(obj, want_obj)
    _close(obj, ev.f)
    for got_v, want_v in zip(ev.eq + ev.ineq, want.eq + want.ineq):
        assert got_v.term is not None and got_v.term.name == want_v.term.name
        _close(got_v.values, want_v.values)
        torch.testing.assert_close(got_v.steps, want_v.steps)
        if kw["derivatives"]:
            assert got_v.jacobian is not None and want_v.jacobian is not None
            _close(got_v.jacobian.values, want_v.jacobian.values)
            torch.testing.assert_close(got_v.jacobian.index, want_v.jacobian.index)
    if kw["derivatives"]:
        _close(ev.gradient(), want.gradient())
        _close(ev.derivatives()[1].data, want.derivatives()[1].data)
        if kw.get("split_curvature"):
            assert ev.curv_f is not None and want.curv_f is not None
            _close(ev.curv_f.data, want.curv_f.data)


def test_shared_gradient_and_hessian_are_the_objectives(monkeypatch):
    """∇f against central differences of the objective; the exact Hessian against
    differences of the gradient (both through the shared pass)."""
    cost, problem, n = _problem()
    x, y = _data(n, b=1, seed=3)
    model = Model(cost, problem, PlanOptions(warn=False), x, y)
    sc = model.all_scenes()
    ev = model.evaluate(x, sc, derivatives=True, curvature=True)
    grad, hess = ev.derivatives()
    dense = hess.to_dense()[0]
    gen = torch.Generator().manual_seed(1)
    h = 1e-6
    for _ in range(4):
        d = torch.zeros_like(x)
        d[:, 1:] = torch.randn(1, T, n, generator=gen, dtype=DT)
        fd = (model.objective(x + h * d, sc) - model.objective(x - h * d, sc)) / (2 * h)
        torch.testing.assert_close(fd, (grad * d[:, 1:]).sum((1, 2)), rtol=1e-7, atol=1e-7)
        gp = model.evaluate(x + h * d, sc, derivatives=True).gradient()
        gm = model.evaluate(x - h * d, sc, derivatives=True).gradient()
        torch.testing.assert_close(
            ((gp - gm) / (2 * h)).reshape(-1), dense @ d[0, 1:].reshape(-1), rtol=1e-6, atol=1e-6
        )


def test_one_kinematics_pass_per_evaluation(monkeypatch):
    cost, problem, n = _problem()
    x, y = _data(n)
    model = Model(cost, problem, PlanOptions(warn=False), x, y)
    calls = []
    inner = derivatives_module.frame_kinematics

    def counted(*args, **kwargs):
        calls.append(kwargs.get("twists", True))
        return inner(*args, **kwargs)

    monkeypatch.setattr(derivatives_module, "frame_kinematics", counted)  # the shared pass
    monkeypatch.setattr(features_module, "frame_kinematics", counted)  # a term's own
    with evaluation_scope():
        model.evaluate(x, model.all_scenes(), derivatives=True, curvature=True)
        # the feature with a moving reference frame evaluates on its own (and its Hessian
        # reuses its pass), the others share one
        assert calls == [True, True]
        calls.clear()
        model.evaluate(x + 0.1, model.all_scenes(), derivatives=False)
        assert calls == [False, False]


def test_a_subclass_that_changes_a_form_evaluates_on_its_own():
    arm = Robot(shipped_urdf("iiwa7"))
    ee = StateLayout(arm).frame("ee")

    class Lifted(Position):
        def window(self, xw, y, t):
            return super().window(xw, y, t) + 1.0

    class Faster(Position):
        def _kin_hessian(self, kins, y, weights):
            return None

    class Plain(FrameTerm):  # a robot term of one's own with no analytic form
        batched_values = True

        def __init__(self, name, body):
            super().__init__(name, [body], 1, "all")

        def window(self, xw, y, t):
            return self._poses(xw[0], y)[0][2:3, 3]

    assert Position("p", ee).shared_pass() is not None
    assert Lifted("p", ee).shared_pass() is None
    assert Faster("p", ee).shared_pass() is None
    # a new window: its parent's analytic forms (values, Jacobian) no longer serve
    assert not Lifted.analytic and not Lifted.batched_values and Position.analytic
    xw = 0.3 * torch.ones(2, 1, 7, dtype=DT)
    yy, tt = torch.zeros(2, 0, dtype=DT), torch.ones(2, dtype=DT)
    lifted = Lifted("p", ee)
    assert lifted.value_and_jacobian(xw, yy, tt) is None and lifted.values(xw, yy, tt) is None
    got = lifted.evaluate(xw.expand(2, 3, 7), yy)
    base = Position("p", ee).evaluate(xw.expand(2, 3, 7), yy)
    assert got.jacobian is not None and base.jacobian is not None
    torch.testing.assert_close(got.values, base.values + 1.0)
    torch.testing.assert_close(got.jacobian.values, base.jacobian.values)
    plain = Plain("z", ee)
    assert plain.shared_pass() is None
    x = torch.zeros(2, 4, 7, dtype=DT)
    assert plain.value_and_jacobian(x[:, :1], torch.zeros(2, 0, dtype=DT), x[:, 0, 0]) is None
    tv = plain.evaluate(x, torch.zeros(2, 0, dtype=DT))  # by torch.func
    want = Position("z", ee, coords=[2]).evaluate(x, torch.zeros(2, 0, dtype=DT))
    assert tv.jacobian is not None and want.jacobian is not None
    torch.testing.assert_close(tv.values, want.values)
    torch.testing.assert_close(tv.jacobian.values, want.jacobian.values)


def test_plans_with_the_shared_pass_are_the_term_by_term_plans(monkeypatch):
    cost, problem, x0, y = reach_touch_task("iiwa7", 12, 2, seed=4)
    got = Planner(cost, problem, PlanOptions(warn=False)).solve(x0, y)
    with monkeypatch.context() as m:
        m.setattr(FrameTerm, "shared_pass", lambda self: None)
        want = Planner(cost, problem, PlanOptions(warn=False)).solve(x0, y)
    assert got.status == want.status
    torch.testing.assert_close(got.x, want.x, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got.iterations, want.iterations)
