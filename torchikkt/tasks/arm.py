"""A joint-space reaching problem of an ``n``-DoF arm (convex: every term is affine)."""

from __future__ import annotations

import torch

from ..costs.squared import SquaredFeatureCost
from ..errors import ConfigError
from ..problem.problem import Problem
from ..problem.terms import Acceleration, Linear, StateTarget, Term, Velocity

__all__ = ["arm_problem"]


def arm_problem(
    horizon: int = 50, n: int = 7, *, batch: int = 1, seed: int = 0
) -> tuple[SquaredFeatureCost, Problem, torch.Tensor, torch.Tensor]:
    """A constrained ``n``-DoF reaching problem.

    Cost: squared accelerations (weight 1) and the final state relative to a goal ``y[:n]``
    (weight 100). Equalities: three joints pass a via point ``y[n:n+3]`` at ``T // 2``, and the
    final velocity is zero. Inequalities: joint limits ``|x_t| ≤ u`` at every step; the goal
    of joint 0 lies beyond its limit, so the limit is active at the last steps.

    Args:
        horizon: ``T``.
        n: state size (≥ 3).
        batch: number of scenes ``B`` (random goals and via points around the nominal ones).
        seed: seed of the scene perturbations.

    Returns:
        ``cost, problem, x0 (B, n), y (B, n + 3)``.
    """
    if n < 3:
        raise ConfigError(f"arm_problem needs n ≥ 3, got n={n}")
    gen = torch.Generator().manual_seed(seed)
    features: list[Term] = [
        Acceleration(from_rest=True),
        StateTarget("goal", target=(0, n), times="final"),
    ]
    equalities: list[Term] = [
        StateTarget("via", indices=[0, 1, 2], target=(n, n + 3), times=[horizon // 2]),
        Velocity("rest", times="final"),
    ]
    upper = 1.0 + 0.1 * (torch.arange(n, dtype=torch.float64) % 5)
    c_mat = torch.cat([torch.eye(n), -torch.eye(n)]).to(torch.float64)
    inequalities: list[Term] = [
        Linear("limits", C=c_mat, c=torch.cat([-upper, -upper]), times="all")
    ]
    problem = Problem(horizon, n, features, equalities, inequalities, scene_dim=n + 3)
    cost = SquaredFeatureCost(features, horizon, weights={"goal": {"type": "shared", "init": 1e2}})
    goal = 0.6 * torch.sin(torch.arange(n, dtype=torch.float64) + 1.0)
    goal[0] = 1.3 * upper[0]
    via = torch.tensor([-0.5, 0.8, 0.3], dtype=torch.float64)
    y = torch.cat([goal, via]).repeat(batch, 1)
    if batch > 1:
        y[1:, 1:] += 0.1 * torch.randn(batch - 1, n + 2, generator=gen, dtype=torch.float64)
    x0 = 0.05 * torch.randn(batch, n, generator=gen, dtype=torch.float64)
    return cost, problem, x0, y
