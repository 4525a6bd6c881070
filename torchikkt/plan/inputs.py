"""The inputs of a planner's solve, checked and shaped: the initial trajectories, the start
multipliers and the cost's parameters (finite)."""

from __future__ import annotations

from collections.abc import Mapping

import torch

from .._checks import require_finite
from ..errors import ConfigError, ShapeError
from ..problem.problem import Problem
from ..problem.terms import Term

__all__ = ["check_cost_finite", "initial_trajectory", "start_multipliers"]


def initial_trajectory(problem: Problem, x0: torch.Tensor) -> torch.Tensor:
    x0 = torch.as_tensor(x0)
    if not torch.is_floating_point(x0):
        x0 = x0.to(torch.float64)
    if x0.ndim == 2:
        if x0.shape[1] != problem.state_dim:
            raise ShapeError(
                f"x0 must have shape (B, n={problem.state_dim}) or (B, T+1, n), got "
                f"{tuple(x0.shape)}"
            )
        return x0[:, None, :].expand(-1, problem.horizon + 1, -1).clone()
    if x0.ndim == 3:
        want = (problem.horizon + 1, problem.state_dim)
        if tuple(x0.shape[1:]) != want:
            raise ShapeError(
                f"an initial trajectory must have shape (B, {want[0]}, {want[1]}) for "
                f"T={problem.horizon}, n={problem.state_dim}; got {tuple(x0.shape)}"
            )
        return x0.detach().clone()
    raise ShapeError(
        f"x0 must be start states (B, n) or initial trajectories (B, T+1, n), got {tuple(x0.shape)}"
    )


def start_multipliers(
    problem: Problem, x: torch.Tensor, given: Mapping[str, torch.Tensor] | None
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Per equality and inequality term, the start multipliers ``(B, R, m)``: ``given`` ones
    (inequalities' clamped at 0), zeros for the others."""
    b, horizon, n = x.shape[0], problem.horizon, problem.state_dim

    def zeros(term: Term) -> torch.Tensor:  # (the steps of its cached window data)
        steps = term.window_data(horizon, x.device, x.dtype)[0]
        return x.new_zeros(b, steps.numel(), term.output_dim(n))

    lam_h = [zeros(t) for t in problem.equalities]
    lam_g = [zeros(t) for t in problem.inequalities]
    if given is None:
        return lam_h, lam_g
    terms = problem.equalities + problem.inequalities
    unknown = sorted(set(given) - {t.name for t in terms})
    if unknown:
        raise ConfigError(f"multipliers given for unknown constraints {unknown}")
    for lst, group in ((lam_h, problem.equalities), (lam_g, problem.inequalities)):
        for i, term in enumerate(group):
            if term.name in given:
                lam = torch.as_tensor(given[term.name]).to(x)
                if lam.shape != lst[i].shape:
                    raise ShapeError(
                        f"multipliers[{term.name!r}] must have shape "
                        f"{tuple(lst[i].shape)}, got {tuple(lam.shape)}"
                    )
                lst[i] = lam.clone() if lst is lam_h else lam.clamp(min=0)
    return lam_h, lam_g


def check_cost_finite(cost) -> None:
    """NaN / inf parameters would give NaN plans after a full run: refuse them up front."""
    if not isinstance(cost, torch.nn.Module):
        return
    tensors = [t.detach().reshape(-1) for t in cost.parameters()] + [
        t.detach().reshape(-1) for t in cost.buffers() if t.is_floating_point()
    ]
    try:  # one check for all of them; the loop below names the first bad one
        if not tensors or bool(torch.isfinite(torch.cat(tensors)).all()):
            return
    except RuntimeError:  # tensors on several devices
        pass
    for name, t in list(cost.named_parameters()) + list(cost.named_buffers()):
        require_finite(
            t,
            f"cost parameter {name!r}",
            "the cost's parameters must be finite to plan; refit or reload the cost",
        )
