"""Synthetic demonstrations: plan with known ("hidden") cost weights, optionally add noise."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, cast

import torch

from ..costs.base import Cost
from ..demos import DemoSet
from ..errors import ConfigError
from ..problem.problem import Problem
from ..progress import planning
from .solver import PlanNotConvergedError, PlanOptions, PlanResult, plan

__all__ = ["make_demos"]


def make_demos(
    cost: Cost,
    problem: Problem,
    x0: torch.Tensor,
    y: torch.Tensor | None = None,
    noise_std: float = 0.0,
    seed: int = 0,
    dt: float | None = None,
    names: Sequence[str] | None = None,
    *,
    y_fields: Sequence[tuple[str, int]] | Mapping[str, int] = (),
    x_names: Sequence[str] | None = None,
    options: PlanOptions | Mapping[str, Any] | None = None,
    allow_unconverged: bool = False,
    return_result: bool = False,
) -> DemoSet | tuple[DemoSet, PlanResult]:
    """Plan one demonstration per scene with the given cost and return them as a DemoSet.

    Args:
        cost: the cost with the weights to hide in the demonstrations.
        problem: horizon, state size and constraints.
        x0: start states ``(D, n)`` or initial trajectories ``(D, T+1, n)``.
        y: scenes ``(D, p)`` (``None``: ``p = 0``).
        noise_std: standard deviation of i.i.d. Gaussian noise added to ``x_{1:T}`` after
            planning (``x_0`` stays exact). Noisy demos no longer satisfy the constraints
            exactly.
        seed: seed of the noise.
        dt: time step stored in the DemoSet.
        names: one name per demo.
        y_fields: named column slices of ``y`` stored in the DemoSet.
        x_names: names of the state dimensions stored in the DemoSet.
        options: :class:`~torchikkt.plan.PlanOptions` (or a mapping) for the planner.
        allow_unconverged: return demos even where planning did not converge.
        return_result: also return the :class:`~torchikkt.plan.PlanResult` (multipliers).

    Returns:
        The :class:`~torchikkt.demos.DemoSet` (and the plan result if asked).

    Raises:
        PlanNotConvergedError: a scene did not converge and ``allow_unconverged`` is False.
        ConfigError: for a negative ``noise_std`` (a ``ValueError``).
    """
    if not noise_std >= 0:  # also rejects NaN
        raise ConfigError(
            f"noise_std must be a number ≥ 0 (the standard deviation of the demo noise), got "
            f"{noise_std}"
        )
    opts = PlanOptions.coerce(options)
    if not allow_unconverged:
        # the error below replaces the warning
        opts = PlanOptions.from_dict({**opts.to_dict(), "warn": False})
    with planning("make_demos"):  # a bar on a terminal (torchikkt.progress)
        result = plan(cost, problem, x0, y, opts)
    if not allow_unconverged and not result.all_converged:
        bad = [i for i, c in enumerate(result.converged.tolist()) if not c]
        who = bad[0] if names is None else f"{bad[0]} ({list(names)[bad[0]]!r})"
        raise PlanNotConvergedError(
            f"planning did not converge for {len(bad)} of {len(result.status)} demos (first: "
            f"demo {who}, status {result.status[bad[0]]!r}, stationarity "
            f"{float(result.stationarity[bad[0]]):.3g}, violation "
            f"{float(result.violation[bad[0]]):.3g}); pass options with a larger "
            "max_outer/max_iterations, check the constraints, or allow_unconverged=True"
        )
    x = result.x.detach().clone()
    if noise_std > 0:
        gen = torch.Generator(device="cpu").manual_seed(int(seed))
        noise = torch.randn(x[:, 1:].shape, generator=gen, dtype=torch.float64)
        x[:, 1:] += noise_std * noise.to(x)
    y_out = None if y is None else torch.as_tensor(y).to(x)
    demos = DemoSet(
        x=x,
        y=cast(torch.Tensor, y_out),  # DemoSet takes None for no scene parameters
        dt=dt,
        names=None if names is None else tuple(names),
        y_fields=tuple(y_fields.items()) if isinstance(y_fields, Mapping) else tuple(y_fields),
        x_names=None if x_names is None else tuple(x_names),
    )
    return (demos, result) if return_result else demos
