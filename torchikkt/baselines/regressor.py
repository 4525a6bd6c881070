"""A learned regressor from scene to trajectory: the copying baseline that generalizes by fit.

:class:`SceneRegressor` maps the start state and the scene ``(x_0, y)`` to the whole motion
with a small MLP trained on the demos, as a user without a cost model would: it predicts the
offset of each step from the straight line between the start and the demo's end, so a scene
like the training ones gets a motion like theirs. It knows nothing of the constraints: in a
scene whose constraints moved beyond the training range it extrapolates the network.

Training is deterministic for a given ``seed`` (full-batch Adam in float64 on the CPU).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from ..errors import ConfigError, NonFiniteError, ShapeError

__all__ = ["SceneRegressor"]

DT = torch.float64


@dataclass
class SceneRegressor:
    """An MLP from ``(x_0, y)`` to the steps ``x_{1:T}`` of a motion.

    Args:
        hidden: width of the two hidden layers.
        steps: full-batch Adam steps.
        lr: Adam's learning rate.
        weight_decay: L2 penalty of the network weights (the demos are few).
        seed: seed of the initial weights.

    Attributes:
        net: the trained network (after :meth:`fit`).
    """

    hidden: int = 64
    steps: int = 3000
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    net: nn.Module | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.steps < 1 or not self.lr > 0 or self.weight_decay < 0:
            raise ConfigError(
                "SceneRegressor: hidden and steps must be ≥ 1, lr > 0 and weight_decay ≥ 0, "
                f"got {self.hidden}, {self.steps}, {self.lr}, {self.weight_decay}"
            )

    @staticmethod
    def _inputs(x0: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        return x0 if y is None else torch.cat([x0, y], dim=1)

    def fit(self, demos: torch.Tensor, y: torch.Tensor | None = None) -> SceneRegressor:
        """Train on demos ``(D, T+1, n)`` with scenes ``(D, p)`` (or none).

        Raises:
            ShapeError: demos not 3-D, or scenes not ``(D, p)``.
            NonFiniteError: NaN or inf in the data.
        """
        x = torch.as_tensor(demos, dtype=DT)
        if x.ndim != 3 or x.shape[1] < 2:
            raise ShapeError(f"SceneRegressor.fit: demos must be (D, T+1, n), got {tuple(x.shape)}")
        yy = None if y is None else torch.as_tensor(y, dtype=DT)
        if yy is not None and (yy.ndim != 2 or yy.shape[0] != x.shape[0]):
            raise ShapeError(
                f"SceneRegressor.fit: scenes must be ({x.shape[0]}, p), got {tuple(yy.shape)}"
            )
        inputs = self._inputs(x[:, 0], yy)
        if not (torch.isfinite(x).all() and torch.isfinite(inputs).all()):
            raise NonFiniteError("SceneRegressor.fit: demos and scenes must be finite")
        self.horizon, self.n = x.shape[1] - 1, x.shape[2]
        target = (x - self._line(x[:, 0], x[:, -1])).flatten(1)
        self.in_mean, self.in_std = inputs.mean(0), inputs.std(0, unbiased=False).clamp(min=1e-8)
        self.out_mean = target.mean(0)
        self.out_std = target.std(0, unbiased=False).clamp(min=1e-8)
        # the end point too is predicted (as an offset from the start), then the line to it
        end = x[:, -1] - x[:, 0]
        self.end_mean, self.end_std = end.mean(0), end.std(0, unbiased=False).clamp(min=1e-8)
        gen = torch.Generator().manual_seed(self.seed)
        width = inputs.shape[1]
        layers = [nn.Linear(width, self.hidden), nn.Tanh(), nn.Linear(self.hidden, self.hidden)]
        layers += [nn.Tanh(), nn.Linear(self.hidden, target.shape[1] + self.n)]
        net = nn.Sequential(*layers).to(DT)
        with torch.no_grad():
            for p in net.parameters():
                p.copy_(torch.randn(p.shape, generator=gen, dtype=DT) * (1.0 / p.shape[-1]) ** 0.5)
        opt = torch.optim.Adam(net.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        z_in = (inputs - self.in_mean) / self.in_std
        z_out = torch.cat(
            [(target - self.out_mean) / self.out_std, (end - self.end_mean) / self.end_std], 1
        )
        for _ in range(self.steps):
            opt.zero_grad()
            loss = (net(z_in) - z_out).pow(2).mean()
            loss.backward()
            opt.step()
        self.net = net.eval()
        self.train_loss = float(loss.detach())
        return self

    def _line(self, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
        s = torch.linspace(0.0, 1.0, self.horizon + 1, dtype=DT)[None, :, None]
        return start[:, None] + s * (end - start)[:, None]

    def rollout(self, x0: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted motions ``(B, T+1, n)`` from starts ``(B, n)`` in scenes ``(B, p)``.

        Raises:
            ConfigError: not fitted.
        """
        if self.net is None:
            raise ConfigError("SceneRegressor.rollout before fit: call fit(demos, y) first")
        x0 = torch.as_tensor(x0, dtype=DT).reshape(-1, self.n)
        yy = None if y is None else torch.as_tensor(y, dtype=DT).reshape(len(x0), -1)
        z = (self._inputs(x0, yy) - self.in_mean) / self.in_std
        with torch.no_grad():
            out = self.net(z)
        split = (self.horizon + 1) * self.n
        offsets = (out[:, :split] * self.out_std + self.out_mean).reshape(len(x0), -1, self.n)
        end = x0 + out[:, split:] * self.end_std + self.end_mean
        x = self._line(x0, end) + offsets
        x[:, 0] = x0  # the start is given
        return x
