"""The velocity-tracking cost of LASA's idea (torchikkt.experiments.lasa_velocity): the plan is
the cost's minimizer (checked by scipy), the fit recovers the weights of planned demos, and
γ = 0 is the position-only tracking cost."""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import minimize

from torchikkt.experiments.lasa_velocity import (
    fit_velocity_tracking,
    plan_velocity_tracking,
    velocity_operator,
)
from torchikkt.kkt.tracking import acceleration_operator, plan_tracking

DT = torch.float64
T, N = 12, 2


def references(count: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T + 1, dtype=DT)[None, :, None]
    a = torch.randn(count, 1, N, generator=gen, dtype=DT)
    bend = torch.randn(count, 1, N, generator=gen, dtype=DT)
    ref = a * (1 - s) + bend * torch.sin(torch.pi * s)
    start = ref[:, 0] + 0.3 * torch.randn(count, N, generator=gen, dtype=DT)
    return ref, start, ref[:, -1]


def test_the_plan_minimizes_the_cost():
    ref, start, goal = references(1)
    beta = torch.linspace(0.1, 2.0, T - 1, dtype=DT)
    got = plan_velocity_tracking(beta, 3.0, ref, start, goal)[0].numpy()
    D, V = acceleration_operator(T).numpy(), velocity_operator(T).numpy()
    r, b = ref[0].numpy(), beta.numpy()

    def cost(u):
        x = np.concatenate([start.numpy(), u.reshape(T - 1, N), goal.numpy()])
        e = x - r
        return (b[:, None] * e[1:T] ** 2).sum() + 3.0 * ((V @ e) ** 2).sum() + ((D @ x) ** 2).sum()

    best = minimize(cost, r[1:T].reshape(-1), method="BFGS", options={"gtol": 1e-10})
    np.testing.assert_allclose(got[1:T].reshape(-1), best.x, rtol=0, atol=1e-5)
    assert cost(got[1:T].reshape(-1)) <= best.fun + 1e-12


def test_the_fit_recovers_the_weights_of_planned_demos():
    ref, start, goal = references(5, seed=1)
    beta = 0.5 + torch.rand(T - 1, generator=torch.Generator().manual_seed(2), dtype=DT)
    x = plan_velocity_tracking(beta, 2.5, ref, start, goal)
    fit = fit_velocity_tracking(x, ref)
    torch.testing.assert_close(fit.beta, beta, rtol=1e-7, atol=1e-9)
    assert abs(fit.gamma - 2.5) < 1e-7 and float(fit.residual.max()) < 1e-9


def test_without_the_velocity_term_it_is_the_position_tracking_cost():
    ref, start, goal = references(3, seed=3)
    beta = torch.linspace(0.2, 1.0, T - 1, dtype=DT)
    torch.testing.assert_close(
        plan_velocity_tracking(beta, 0.0, ref, start, goal),
        plan_tracking(beta, ref, start, goal),
        rtol=0,
        atol=1e-10,
    )
