"""The demo-shifting baselines, the reference-tracking feature, the closed-form tracking fit
and plan (against the general exact fit and planner), and leave-one-demo-out selection."""

from __future__ import annotations

import io
import math
from contextlib import redirect_stdout

import numpy as np
import pytest
import torch

from torchikkt import ConfigError, ShapeError
from torchikkt.baselines import DemoBlend, MeanDemo
from torchikkt.costs import SquaredFeatureCost
from torchikkt.kkt import (
    acceleration_operator,
    fit,
    fit_tracking,
    leave_one_demo_out,
    plan_tracking,
)
from torchikkt.plan import PlanOptions, plan
from torchikkt.problem import Acceleration, FinalState, Problem, ReferenceTracking

DT = torch.float64


def _demos(D=4, T=12, n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T + 1, dtype=DT)[:, None]
    base = torch.stack([-30 * (1 - s[:, 0]), 10 * torch.sin(math.pi * s[:, 0])], dim=1)[:, :n]
    return base[None] + torch.randn(D, T + 1, n, generator=g, dtype=DT)


# --------------------------------------------------------------------------------------------
# baselines
# --------------------------------------------------------------------------------------------


def test_mean_demo_is_the_closed_form():
    x = _demos().numpy()
    start = np.array([[-25.0, 3.0], [-33.0, -2.0]])
    goal = np.array([[1.0, -1.0], [0.0, 0.0]])
    out = MeanDemo().fit(x).rollout(start, goal).numpy()
    m = x.mean(axis=0)
    T = x.shape[1] - 1
    for b in range(2):
        for t in range(T + 1):
            s = t / T
            want = m[t] + (1 - s) * (start[b] - m[0]) + s * (goal[b] - m[T])
            np.testing.assert_allclose(out[b, t], want, rtol=0, atol=1e-12)
    assert np.array_equal(out[:, 0], start) and np.allclose(out[:, -1], goal, atol=1e-12)
    # goal defaults to the demos' mean goal; one goal row serves every start
    same = MeanDemo().fit(x).rollout(start, goal[1]).numpy()
    assert np.allclose(same[1], out[1])
    default = MeanDemo().fit(x).rollout(start[0])
    assert np.allclose(default[0, -1].numpy(), m[-1])


def test_demo_blend_limits_and_weights():
    x = _demos(D=5)
    start = torch.tensor([[-31.0, 0.5]], dtype=DT)
    goal = torch.zeros(1, 2, dtype=DT)
    assert torch.allclose(
        DemoBlend(None).fit(x).rollout(start, goal), MeanDemo().fit(x).rollout(start, goal)
    )
    w = DemoBlend(2.0).fit(x).weights(start)
    assert w.shape == (1, 5) and torch.allclose(w.sum(dim=1), torch.ones(1, dtype=DT))
    nearest = int(torch.argmin(((x[:, 0] - start) ** 2).sum(dim=1)))
    assert int(w.argmax()) == nearest
    tiny = DemoBlend(1e-6).fit(x).rollout(start, goal)
    alone = MeanDemo().fit(x[nearest]).rollout(start, goal)
    assert torch.allclose(tiny, alone, atol=1e-12)
    assert torch.equal(tiny[:, 0], start)


def test_demo_blend_gradient_in_the_start():
    x = _demos(D=3, T=6)
    blend = DemoBlend(3.0).fit(x)
    start = torch.tensor([[-29.0, 1.0]], dtype=DT, requires_grad=True)
    goal = torch.tensor([[0.5, -0.5]], dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s, g: blend.rollout(s, g), (start, goal))


def test_arc_alignment_keeps_a_path_and_averages_along_it():
    T = 40
    t = torch.linspace(0, 1, T + 1, dtype=DT)
    # a straight path at an uneven speed comes back exactly (linear in its path length)
    p = t**2 * (3 - 2 * t)
    line = (torch.tensor([-20.0, 5.0], dtype=DT) * (1 - p)[:, None])[None]
    back = DemoBlend(None, align="arc").fit(line).rollout(line[:, 0], line[:, -1])
    assert torch.allclose(back, line, atol=1e-12)
    # two demos on one quarter circle at different speeds: the arc blend stays on it, the
    # time blend cuts inside
    slow, fast = t**2, 1 - (1 - t) ** 2

    def circle(u):
        quarter = torch.stack([-torch.cos(u * math.pi / 2), torch.sin(u * math.pi / 2)], 1)
        return 10.0 * quarter + torch.tensor([0.0, -10.0], dtype=DT)

    x = torch.stack([circle(slow), circle(fast)])
    centre = torch.tensor([0.0, -10.0], dtype=DT)
    ends = (x[:1, 0], x[:1, -1])
    by_arc = DemoBlend(None, align="arc").fit(x).rollout(*ends)[0]
    by_time = DemoBlend(None, align="time").fit(x).rollout(*ends)[0]
    arc_err = ((by_arc - centre).norm(dim=1) - 10.0).abs().max()
    time_err = ((by_time - centre).norm(dim=1) - 10.0).abs().max()
    assert arc_err < 0.05 < 0.5 < time_err  # mm on a 10 mm radius
    assert torch.equal(by_arc[0], ends[0][0]) and torch.equal(by_arc[-1], ends[1][0])


def test_arc_blend_gradient_in_the_start():
    x = _demos(D=3, T=6)
    blend = DemoBlend(3.0, align="arc").fit(x)
    start = torch.tensor([[-29.0, 1.0]], dtype=DT, requires_grad=True)
    goal = torch.tensor([[0.5, -0.5]], dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s, g: blend.rollout(s, g), (start, goal))


def test_baseline_errors():
    with pytest.raises(ConfigError, match="align"):
        DemoBlend(align="space")
    with pytest.raises(ConfigError, match="equal times"):
        MeanDemo(align="arc")
    with pytest.raises(ConfigError, match="no width"):
        MeanDemo(width=2.0)
    with pytest.raises(ConfigError, match="positive"):
        DemoBlend(width=0.0)
    with pytest.raises(ConfigError, match="fit"):
        MeanDemo().rollout([0.0, 0.0])
    blend = DemoBlend(1.0).fit(_demos())
    with pytest.raises(ShapeError, match="n = 2"):
        blend.rollout([0.0, 0.0, 0.0])
    with pytest.raises(ShapeError, match="rows"):
        blend.rollout(torch.zeros(3, 2), torch.zeros(2, 2))
    with pytest.raises(ShapeError):
        MeanDemo().fit(torch.zeros(5))


# --------------------------------------------------------------------------------------------
# the reference-tracking feature
# --------------------------------------------------------------------------------------------


def test_reference_tracking_value_and_gradient():
    term = ReferenceTracking("track", n=2, offset=4)
    T = 3
    ref = torch.arange(2.0 * (T + 1), dtype=DT).reshape(T + 1, 2)
    y = torch.cat([torch.tensor([9.0, 9.0, 0.0, 0.0], dtype=DT), ref.reshape(-1)])
    assert term.scene_size(T) == y.numel()
    xw = torch.tensor([[1.0, 1.0]], dtype=DT)
    assert torch.equal(term.window(xw, y, torch.tensor(2.0, dtype=DT)), xw[0] - ref[2])
    xw = xw.clone().requires_grad_(True)
    yg = y.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda a, b: term.window(a, b, torch.tensor(1.0, dtype=DT)), (xw, yg)
    )
    with pytest.raises(ShapeError, match="n = 2"):
        term.output_dim(3)
    with pytest.raises(ConfigError):
        ReferenceTracking("bad", n=0)


# --------------------------------------------------------------------------------------------
# closed-form tracking fit and plan
# --------------------------------------------------------------------------------------------


def _tracking_problem(T):
    features = [
        Acceleration(from_rest=True),
        ReferenceTracking("track", n=2, offset=4, times=range(1, T)),
    ]
    problem = Problem(
        T, 2, features, equalities=[FinalState("goal", target=(2, 4))], scene_dim=4 + 2 * (T + 1)
    )
    cost = SquaredFeatureCost(features, T, {"acceleration": "shared"}, default="direct")
    return problem, cost


def test_acceleration_operator():
    D = acceleration_operator(4)
    x = torch.tensor([0.0, 1.0, 4.0, 9.0, 16.0], dtype=DT)
    assert torch.equal(D @ x, torch.tensor([1.0, 2.0, 2.0, 2.0], dtype=DT))
    with pytest.raises(ConfigError):
        acceleration_operator(1)


def test_tracking_plan_and_fit_recover_hidden_weights():
    T, B = 10, 3
    g = torch.Generator().manual_seed(1)
    beta = torch.rand(T - 1, generator=g, dtype=DT) * 2 + 0.1
    ref = torch.randn(B, T + 1, 2, generator=g, dtype=DT) * 5
    start = torch.randn(B, 2, generator=g, dtype=DT)
    goal = torch.randn(B, 2, generator=g, dtype=DT)
    x = plan_tracking(beta, ref, start, goal)
    assert torch.equal(x[:, 0], start) and torch.equal(x[:, -1], goal)
    # the plan is stationary on the free steps
    D = acceleration_operator(T)
    grad = beta[None, :, None] * (x - ref)[:, 1:T] + torch.einsum("ij,bjn->bin", D.T @ D, x)[:, 1:T]
    assert grad.abs().max() < 1e-10
    fitted = fit_tracking(x, ref)
    assert torch.allclose(fitted.beta, beta, rtol=1e-9, atol=1e-12)
    assert fitted.residual.max() < 1e-10 and fitted.horizon == T
    shared = fit_tracking(x, ref, weights="shared")
    assert torch.unique(shared.beta).numel() == 1 and shared.weights == "shared"


def test_tracking_fit_and_plan_agree_with_the_general_solvers():
    T, B = 8, 3
    g = torch.Generator().manual_seed(2)
    beta = torch.rand(T - 1, generator=g, dtype=DT) + 0.2
    ref = torch.randn(B, T + 1, 2, generator=g, dtype=DT) * 3
    start = torch.randn(B, 2, generator=g, dtype=DT)
    goal = torch.zeros(B, 2, dtype=DT)
    y = torch.cat([start, goal, ref.reshape(B, -1)], dim=1)
    problem, cost = _tracking_problem(T)
    # the closed-form plan is the general planner's minimizer of the same cost
    cost.set_parameter_vector(torch.cat([torch.ones(1, dtype=DT), beta]))
    with redirect_stdout(io.StringIO()):
        general = plan(cost, problem, start, y, PlanOptions(warn=False)).x.detach()
    x = plan_tracking(beta, ref, start, goal)
    assert torch.allclose(general, x, atol=1e-7)
    # the general exact fit (normalized to sum 1) finds the same weights up to scale
    problem, cost = _tracking_problem(T)
    fit(cost, problem, x, y)
    accel, track = (w.detach() for w in cost.feature_weights())
    assert torch.allclose(accel, accel[0].expand_as(accel)) and float(accel[0]) > 0
    accel = accel[0]
    assert torch.allclose(track / accel, fit_tracking(x, ref).beta, rtol=1e-6, atol=1e-8)
    assert torch.allclose(track / accel, beta, rtol=1e-6, atol=1e-8)


def test_tracking_errors():
    x = _demos(T=6)
    with pytest.raises(ShapeError, match="shape"):
        fit_tracking(x, x[:, :-1])
    with pytest.raises(ConfigError, match="direct"):
        fit_tracking(x, x, weights="free")
    with pytest.raises(ConfigError, match="non-negative"):
        plan_tracking(-torch.ones(5, dtype=DT), x[:1], x[:1, 0], x[:1, -1])
    with pytest.raises(ShapeError, match="expected"):
        plan_tracking(torch.ones(4, dtype=DT), x[:1], x[:1, 0], x[:1, -1])


# --------------------------------------------------------------------------------------------
# leave-one-demo-out selection
# --------------------------------------------------------------------------------------------


def test_leave_one_demo_out_picks_the_lowest_mean_and_sees_training_indices_only():
    seen = []

    def score(c, fit_idx, k):
        seen.append((tuple(fit_idx), k))
        assert k not in fit_idx and all(0 <= i < 4 for i in fit_idx)
        return {"a": 3.0, "b": 1.0 + k, "c": float("nan") if k == 2 else 0.0}[c]

    sel = leave_one_demo_out(["a", "b", "c"], 4, score)
    assert sel.best == "b" and sel.index == 1  # b: 1, 2, 3, 4 -> 2.5 < 3 (a); c has a NaN
    assert sel.scores[:2] == [3.0, 2.5] and sel.folds[1] == [1.0, 2.0, 3.0, 4.0]
    assert sel.folds[2][2] == math.inf and sel.scores[2] == math.inf
    assert len(seen) == 12 and {k for _, k in seen} == {0, 1, 2, 3}
    tie = leave_one_demo_out(["x", "y"], 2, lambda c, f, k: 1.0)
    assert tie.best == "x"
    with pytest.raises(ConfigError):
        leave_one_demo_out([], 3, score)
    with pytest.raises(ConfigError, match="2 training demos"):
        leave_one_demo_out(["a"], 1, score)
