"""Tests of the inner loop's matrix choice, ``PlanOptions(second_order="auto")``: the Newton
matrix where it is positive definite, else the Gauss-Newton one (a damped Newton first step,
Gauss-Newton steps no longer than a multiple of the last accepted one, the Newton matrix at a
remembered damping where Gauss-Newton progress is slow)."""

from __future__ import annotations

import math

import pytest
import torch

from torchikkt.costs import SquaredFeatureCost
from torchikkt.errors import ConfigError
from torchikkt.plan import Planner, PlanOptions, plan
from torchikkt.plan.backends import get_backend
from torchikkt.plan.banded import BlockBandedMatrix
from torchikkt.plan.model import Model
from torchikkt.plan.steps import StepSolver
from torchikkt.problem import Function, Problem, Velocity
from torchikkt.tasks import iiwa_task

DT = torch.float64


def periodic_reach(starts: list[float]):
    """n = 1, T = 4: velocities and ``50 (sin(x_T) - 0.3)²``, from starts near ``π/2``.

    Near ``π/2`` the Newton matrix of ``(sin x - 0.3)²`` is indefinite and the Gauss-Newton
    step ``-(sin x - 0.3) / cos x`` is long: it jumps a period away, to a root whose path
    costs far more velocity (a worse local minimum).
    """
    horizon = 4
    features = [
        Velocity(),
        Function("reach", lambda xw, y: torch.sin(xw[0]) - y[:1], dim=1, times="final"),
    ]
    problem = Problem(horizon, 1, features, [], [], scene_dim=1)
    cost = SquaredFeatureCost(
        features, horizon, weights={"reach": {"type": "shared", "init": 50.0}}
    )
    x0 = torch.tensor(starts, dtype=DT)[:, None]
    y = torch.full((len(starts), 1), 0.3, dtype=DT)
    return cost, problem, x0, y


STARTS = [1.40 + 0.02 * i for i in range(9)]


def test_second_order_option_values():
    assert PlanOptions().second_order is True
    assert PlanOptions.from_dict({"second_order": "auto"}).second_order == "auto"
    assert PlanOptions.from_dict({"second_order": False}).second_order is False
    for bad in ("newton", 1, None):
        with pytest.raises(ConfigError, match="second_order"):
            PlanOptions(second_order=bad)


def test_auto_keeps_the_newton_minima_where_gauss_newton_jumps():
    cost, problem, x0, y = periodic_reach(STARTS)
    opts = {"warn": False}
    newton = plan(cost, problem, x0, y, {**opts, "second_order": True})
    gn = plan(cost, problem, x0, y, {**opts, "second_order": False})
    auto = plan(cost, problem, x0, y, {**opts, "second_order": "auto"})
    for r in (newton, gn, auto):
        assert r.all_converged
        assert float(r.stationarity.max()) <= 1e-9
    # the problem exercises the jump: Gauss-Newton ends a period away on some starts
    worse = gn.objective > newton.objective * (1 + 1e-6)
    assert int(worse.sum()) >= 3
    assert bool((gn.x[worse, -1, 0] < -3.0).all())
    torch.testing.assert_close(auto.objective, newton.objective, rtol=1e-9, atol=0)
    torch.testing.assert_close(auto.x, newton.x, rtol=0, atol=1e-6)
    assert int(auto.iterations.sum()) < int(newton.iterations.sum())


def _dense(m: BlockBandedMatrix) -> torch.Tensor:
    return m.to_dense()


def _spd(g: torch.Generator, b: int, t: int, n: int) -> BlockBandedMatrix:
    """``B`` positive definite block-tridiagonal matrices (``J J^T`` of a random band)."""
    dense = torch.zeros(b, t * n, t * n, dtype=DT)
    for s in range(t):
        lo, hi = max(0, s - 1) * n, (s + 1) * n
        a = torch.randn(b, hi - lo, n + 1, generator=g, dtype=DT)
        dense[:, lo:hi, lo:hi] += a @ a.transpose(1, 2)
    return BlockBandedMatrix.from_dense(dense + 0.1 * torch.eye(t * n, dtype=DT), n, 1)


def test_chosen_step_takes_newton_where_definite_else_gauss_newton():
    g = torch.Generator().manual_seed(0)
    b, t, n = 7, 5, 2
    gn = _spd(g, b, t, n)
    curv_dense = torch.zeros(b, t * n, t * n, dtype=DT)
    curv_dense[0] = 0.05 * torch.eye(t * n, dtype=DT)  # scene 0: Newton definite
    big = _dense(gn).diagonal(dim1=1, dim2=2).abs().max() * 10
    for i in range(1, b):  # scenes 1-6: a strongly negative direction
        curv_dense[i, 3, 3] = -big
    curv = BlockBandedMatrix.from_dense(curv_dense, n, 1)
    grad = torch.randn(b, t, n, generator=g, dtype=DT)
    damping = torch.full((b,), 1e-9, dtype=DT)
    first = torch.tensor([False, False, True, False, False, False, False])
    radius = torch.tensor([math.inf] * 3 + [0.01] + [math.inf] * 3, dtype=DT)
    # scenes 4 and 6: slow Gauss-Newton progress, remembered Newton damping definite (4) or not
    ndamp = torch.tensor([0.0, 0.0, 0.0, 0.0, 1e3, 0.0, 1e-6], dtype=DT)
    slow = torch.tensor([False, False, False, False, True, False, True])
    try_newton = torch.tensor([True, True, True, True, True, False, False])
    solver = StepSolver(PlanOptions(), get_backend("scipy"))
    step, solved, new_damping, new_ndamp, used_gn, failed_n = solver.chosen_step(
        gn, curv, grad, damping, first, radius, ndamp.clone(), slow, try_newton
    )
    assert bool(solved.all())
    newton = _dense(gn) + curv_dense
    rhs = -grad.reshape(b, -1, 1)

    def solve(mat, i, delta):
        scale = mat[i].diagonal().abs().mean()
        return torch.linalg.solve(mat[i] + delta * scale * torch.eye(t * n, dtype=DT), rhs[i])

    flat = step.reshape(b, -1, 1)
    # scene 0: the Newton step at the current damping
    torch.testing.assert_close(flat[0], solve(newton, 0, 1e-9), rtol=1e-9, atol=1e-12)
    # scenes 1 and 5: indefinite Newton matrix (tried or not), a later step: Gauss-Newton
    for i in (1, 5):
        torch.testing.assert_close(flat[i], solve(_dense(gn), i, 1e-9), rtol=1e-9, atol=1e-12)
    # scene 2: its first step: the Newton matrix damped until it is definite ...
    scale = newton[2].diagonal().abs().mean()
    delta = 1e-9
    while bool(
        torch.linalg.eigvalsh(newton[2] + delta * scale * torch.eye(t * n, dtype=DT))[0] <= 0
    ):
        delta *= PlanOptions().damping_increase
    torch.testing.assert_close(flat[2], solve(newton, 2, delta), rtol=1e-8, atol=1e-12)
    # ... and that damping is remembered
    assert float(new_ndamp[2]) == pytest.approx(delta, rel=1e-12)
    # scene 3: the Gauss-Newton step shortened to the radius, same direction
    full = solve(_dense(gn), 3, 1e-9)
    assert float(flat[3].norm()) == pytest.approx(0.01, rel=1e-12)
    torch.testing.assert_close(flat[3] / flat[3].norm(), full / full.norm(), rtol=0, atol=1e-12)
    # scene 4: slow, the Newton matrix at its remembered damping
    torch.testing.assert_close(flat[4], solve(newton, 4, 1e3), rtol=1e-9, atol=1e-12)
    # scene 6: slow, but indefinite at its remembered damping too: Gauss-Newton, the
    # remembered damping raised
    torch.testing.assert_close(flat[6], solve(_dense(gn), 6, 1e-9), rtol=1e-9, atol=1e-12)
    assert float(new_ndamp[6]) == pytest.approx(1e-6 * PlanOptions().damping_increase)
    assert float(new_ndamp[4]) == 1e3
    assert used_gn.tolist() == [False, True, False, True, False, True, True]
    # failed attempts at the current damping: only the scenes that tried
    assert failed_n.tolist() == [False, True, True, True, True, False, False]
    # every step is a descent direction; the raised damping of scene 2 is not carried on
    assert bool(((grad * step).flatten(1).sum(1) < 0).all())
    torch.testing.assert_close(new_damping, damping, rtol=0, atol=0)


def test_split_curvature_sums_to_the_newton_matrix():
    cost, problem, x0, y = iiwa_task(10, 2)
    opts = PlanOptions()
    x = x0[:, None, :].repeat(1, 11, 1) + 0.05 * torch.arange(11, dtype=DT)[None, :, None]
    model = Model(cost, problem, opts, x, y)
    scenes = model.all_scenes()
    joint = model.evaluate(x, scenes, derivatives=True, curvature=True)
    split = model.evaluate(x, scenes, derivatives=True, curvature=True, split_curvature=True)
    plain = model.evaluate(x, scenes, derivatives=True, curvature=False)
    assert split.curv_f is not None and joint.hess_f is not None and split.hess_f is not None
    assert plain.hess_f is not None and joint.curv_f is None
    torch.testing.assert_close(split.hess_f.data, plain.hess_f.data, rtol=0, atol=0)
    torch.testing.assert_close(
        split.hess_f.data + split.curv_f.data, joint.hess_f.data, rtol=1e-12, atol=1e-12
    )
    assert float(split.curv_f.data.abs().max()) > 1e-3  # the reach feature is curved


def test_auto_on_the_fk_task_meets_the_tolerances_and_batched_equals_one_at_a_time():
    cost, problem, x0, y = iiwa_task(16, 2)
    auto = Planner(cost, problem, PlanOptions(second_order="auto"))
    together = auto.solve(x0, y)
    assert together.all_converged
    assert float(together.stationarity.max()) <= 1e-9
    assert float(together.violation.max()) <= 1e-10
    for i in range(2):
        alone = auto.solve(x0[i : i + 1], y[i : i + 1])
        torch.testing.assert_close(alone.x[0], together.x[i], atol=1e-10, rtol=0)
        assert int(alone.iterations[0]) == int(together.iterations[i])
