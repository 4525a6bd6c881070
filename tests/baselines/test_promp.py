"""The ProMP baseline (torchikkt.baselines.ProMP) against closed forms: the weights'
conditional equals the trajectory-space Gaussian conditional (computed independently, in
numpy), conditioning on the demos' own mean start and goal gives their mean."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchikkt.baselines import ProMP
from torchikkt.errors import ConfigError, NonFiniteError, ShapeError

DT = torch.float64


def demos(count=6, T=20, n=3, seed=0):
    gen = torch.Generator().manual_seed(seed)
    s = torch.linspace(0, 1, T + 1, dtype=DT)[None, :, None]
    a = torch.randn(count, 1, n, generator=gen, dtype=DT)
    b = torch.randn(count, 1, n, generator=gen, dtype=DT)
    return a + (b - a) * s + 0.3 * torch.sin(torch.pi * s) * (a + b)


def test_conditioning_on_the_mean_start_and_goal_gives_the_mean_fit():
    x = demos()
    model = ProMP(n_basis=21).fit(x)  # K = T + 1: the basis fits every demo exactly
    mean = model.trajectory(model.mean[None])[0]
    torch.testing.assert_close(mean, x.mean(dim=0), rtol=0, atol=1e-6)
    got = model.rollout(mean[0], mean[-1])[0]
    torch.testing.assert_close(got, mean, rtol=0, atol=1e-9)


def test_the_weights_conditional_is_the_trajectory_gaussian_conditional():
    x = demos(count=5, T=16, n=2, seed=1)
    model = ProMP(n_basis=8, noise=1e-6).fit(x)
    gen = torch.Generator().manual_seed(7)
    start = torch.randn(3, 2, generator=gen, dtype=DT)
    goal = torch.randn(3, 2, generator=gen, dtype=DT)
    got = model.rollout(start, goal).numpy()
    # trajectory space, independently: x = A w with A the block basis, x ~ N(A μ, A Σ Aᵀ)
    phi = model.basis(16).numpy()
    A = np.kron(phi, np.eye(2))  # state (t, j) from coordinate-major weights (j, k)
    perm = [j * 8 + k for k in range(8) for j in range(2)]
    A = A[:, np.argsort(perm)]
    mu, sigma = A @ model.mean.numpy(), A @ model.cov.numpy() @ A.T
    obs = list(range(2)) + list(range(16 * 2, 17 * 2))
    for b in range(3):
        o = np.concatenate([start[b].numpy(), goal[b].numpy()])
        s_oo = sigma[np.ix_(obs, obs)] + 1e-6 * np.eye(4)
        want = mu + sigma[:, obs] @ np.linalg.solve(s_oo, o - mu[obs])
        np.testing.assert_allclose(got[b].reshape(-1), want, rtol=0, atol=1e-9)
    # hard conditioning: the motion passes through the start and the goal
    torch.testing.assert_close(torch.as_tensor(got[:, 0]), start, rtol=0, atol=1e-4)
    torch.testing.assert_close(torch.as_tensor(got[:, -1]), goal, rtol=0, atol=1e-4)


def test_a_goal_of_one_coordinate_informs_the_others():
    # two coordinates that move together in every demo: conditioning on one's goal moves both
    s = torch.linspace(0, 1, 11, dtype=DT)[None, :, None]
    scale = torch.linspace(0.5, 1.5, 6, dtype=DT)[:, None, None]
    x = torch.cat([scale * s, 2 * scale * s], dim=2)
    model = ProMP(n_basis=6, prior=1e-8).fit(x)
    mean, _ = model.condition(torch.zeros(2))
    free = model.trajectory(mean)[0, -1]
    torch.testing.assert_close(free[1] / free[0], torch.tensor(2.0, dtype=DT), rtol=1e-6, atol=0)


def test_the_start_alone_and_bad_inputs():
    x = demos()
    model = ProMP().fit(x)
    got = model.rollout(x[:, 0])
    torch.testing.assert_close(got[:, 0], x[:, 0], rtol=0, atol=1e-4)
    mean, cov = model.condition(x[0, 0], x[0, -1])
    assert mean.shape == (1, 45) and cov.shape == (45, 45)
    assert float(torch.linalg.eigvalsh(cov).min()) > -1e-9
    with pytest.raises(ConfigError, match="before"):
        ProMP().rollout(x[0, 0])
    with pytest.raises(ConfigError, match="n_basis"):
        ProMP(n_basis=1)
    with pytest.raises(ConfigError, match="noise"):
        ProMP(noise=0.0)
    with pytest.raises(ShapeError):
        model.rollout(torch.zeros(4))
    with pytest.raises(ShapeError, match="rows"):
        model.rollout(x[:3, 0], x[:2, -1])
    with pytest.raises(NonFiniteError):
        ProMP().fit(torch.full((2, 5, 2), float("nan"), dtype=DT))
