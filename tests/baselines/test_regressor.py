"""The scene-to-trajectory regressor baseline (torchikkt.baselines.SceneRegressor)."""

from __future__ import annotations

import pytest
import torch

from torchikkt._threads import torch_threads
from torchikkt.baselines import SceneRegressor
from torchikkt.errors import ConfigError, NonFiniteError, ShapeError

DT = torch.float64


def data(count=6, T=10, n=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    y = torch.rand(count, 2, generator=gen, dtype=DT)
    x0 = torch.rand(count, n, generator=gen, dtype=DT)
    s = torch.linspace(0, 1, T + 1, dtype=DT)[None, :, None]
    goal = y[:, None, :n]
    x = x0[:, None] + s * (goal - x0[:, None]) + 0.1 * torch.sin(torch.pi * s) * y[:, None, 1:2]
    return x, y


def test_it_fits_the_training_demos_and_is_deterministic():
    x, y = data()
    with torch_threads(1):  # a tiny network: more threads only contend
        model = SceneRegressor(steps=800, seed=3).fit(x, y)
        got = model.rollout(x[:, 0], y)
        again = SceneRegressor(steps=800, seed=3).fit(x, y).rollout(x[:, 0], y)
    assert got.shape == x.shape and torch.equal(got[:, 0], x[:, 0])
    assert float((got - x).abs().max()) < 0.03
    torch.testing.assert_close(got, again, rtol=0, atol=0)


def test_bad_inputs_are_library_errors():
    x, y = data()
    with pytest.raises(ConfigError, match="before fit"):
        SceneRegressor().rollout(x[:, 0], y)
    with pytest.raises(ShapeError):
        SceneRegressor(steps=1).fit(x[0], y)
    with pytest.raises(ShapeError):
        SceneRegressor(steps=1).fit(x, y[:2])
    bad = x.clone()
    bad[0, 3, 0] = float("nan")
    with pytest.raises(NonFiniteError):
        SceneRegressor(steps=1).fit(bad, y)
    with pytest.raises(ConfigError):
        SceneRegressor(hidden=0)
