"""Small demonstration sets for the training recipes, planned with a known cost.

``python -m torchikkt.train.datasets reach2d`` writes ``data/reach2d/demos.npz``: a 2-D point
moves from a start near the origin to a goal given by the scene ``y = (goal_x, goal_y)``
(an equality at ``T``) and stays above a floor (an inequality), under a hidden cost of unit
acceleration plus an attraction to a fixed via point ``(1.5, 1.0)`` during steps 8..12 with
the weights ``1, 3, 5, 3, 1``. The via point is not part of the scene: it is the preference
the learned costs have to discover. The demos are the planner's optima (KKT residual at the
planner's tolerance ``1e-9``), so the generation is deterministic for a seed.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch

from ..costs.squared import SquaredFeatureCost
from ..demos import DemoSet
from ..errors import PlanNotConvergedError
from ..problem import Problem, build_term

__all__ = ["REACH2D", "make_reach2d", "reach2d_problem"]

REACH2D: dict[str, Any] = {
    "horizon": 20,
    "state_dim": 2,
    "features": [
        {"type": "acceleration", "from_rest": True},
        {
            "type": "state_target",
            "name": "via",
            "target": [1.5, 1.0],
            "times": [8, 9, 10, 11, 12],
        },
    ],
    "equalities": [{"type": "final_state", "name": "goal", "y_slice": [0, 2]}],
    "inequalities": [
        {
            "type": "state_target",
            "name": "floor",
            "indices": [1],
            "target": [-0.3],
            "scale": -1.0,
            "times": "all",
        }
    ],
    "truth": {"acceleration": 1.0, "via": [1.0, 3.0, 5.0, 3.0, 1.0]},
}
"""The reach2d skill: term dicts (the recipes' ``problem`` sections) and hidden weights."""


def reach2d_problem(features: bool = True) -> Problem:
    """The reach2d :class:`Problem` (with the hidden cost's features, or acceleration only)."""
    spec = REACH2D
    feats = spec["features"] if features else spec["features"][:1]
    return Problem(
        spec["horizon"],
        spec["state_dim"],
        [build_term(dict(s)) for s in feats],
        [build_term(dict(s)) for s in spec["equalities"]],
        [build_term(dict(s)) for s in spec["inequalities"]],
        scene_dim=2,
    )


def _truth_cost(problem: Problem) -> SquaredFeatureCost:
    cost = SquaredFeatureCost(problem.features, problem.horizon, "direct")
    w = []
    for f in problem.features:
        v = torch.as_tensor(REACH2D["truth"][f.name], dtype=torch.float64).reshape(-1)
        w.append(v.expand(len(f.steps(problem.horizon))).clone())
    cost.set_parameter_vector(torch.cat(w))
    return cost


def reach2d_scenes(count: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random start states ``(count, 2)`` and goals ``(count, 2)``.

    Scene ``i`` depends only on ``seed`` and ``i`` (one draw of four numbers per scene), so
    the first scenes of a larger set are those of a smaller one.
    """
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    u = torch.rand(count, 4, generator=gen, dtype=f64)
    x0 = u[:, :2] * torch.tensor([1.0, 0.5], dtype=f64) - torch.tensor([0.5, 0.2], dtype=f64)
    goal = u[:, 2:] + torch.tensor([2.5, -0.2], dtype=f64)
    return x0, goal


def make_reach2d(count: int = 12, seed: int = 0, path: str | Path | None = None) -> DemoSet:
    """Plan ``count`` reach2d demos with the hidden cost (and save them when ``path`` is given).

    Args:
        count: number of demos ``D``.
        seed: seed of the random scenes.
        path: ``.npz`` file to write (its directory is created).

    Returns:
        The :class:`DemoSet` (``x (D, 21, 2)``, ``y (D, 2)``, field ``goal``).

    Raises:
        PlanNotConvergedError: when the planner did not converge on some scene.
    """
    from ..plan import plan

    problem = reach2d_problem()
    cost = _truth_cost(problem)
    x0, y = reach2d_scenes(count, seed)
    res = plan(cost, problem, x0, y, {"warn": False})  # non-convergence raises below
    if not res.all_converged:
        raise PlanNotConvergedError(f"planning the reach2d demos did not converge: {res.status}")
    demos = DemoSet(
        res.x.detach(),
        y,
        names=tuple(f"reach{i:02d}" for i in range(count)),
        y_fields=(("goal", 2),),
        x_names=("px", "py"),
    )
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        demos.save(path)
    return demos


def main(argv: list[str] | None = None) -> None:
    """``python -m torchikkt.train.datasets reach2d [--count 12] [--seed 0] [--out PATH]``."""
    parser = argparse.ArgumentParser(description="write the demo sets of the training recipes")
    parser.add_argument("name", choices=["reach2d"])
    parser.add_argument("--count", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="default: data/NAME/demos.npz")
    args = parser.parse_args(argv)
    out = Path(args.out or f"data/{args.name}/demos.npz")
    demos = make_reach2d(args.count, args.seed, out)
    print(f"wrote {out}: {demos!r}")


if __name__ == "__main__":  # pragma: no cover
    main()
