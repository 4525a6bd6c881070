"""What the robot reproductions (box slide, door, drawer) share beyond :mod:`.common`.

The tasks themselves are the product's (:mod:`torchikkt.tasks.robot`); here are the
experiment's steps around them: plan demos with the hidden weights, design and fit the
learned cost, plan new scenes, and compare trajectories.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..demos import DemoSet
from ..errors import ConfigError
from ..kkt import FitResult, fit_linear
from ..kkt.design import Design
from ..plan import PlanResult
from ..tasks.robot import RobotTask

__all__ = ["Learned", "learn_and_plan", "trajectory_error", "write_viewer"]


def trajectory_error(x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``Σ_t ‖x_t - x̂_t‖²`` per trajectory, ``(B,)`` (the black-box fitness per demo)."""
    return (x - reference).pow(2).sum(dim=(1, 2))


@dataclass
class Learned:
    """Demos, feature design, exact fit and plans of new scenes for one task (door, drawer).

    Attributes:
        demos: the planned demonstrations (:class:`~torchikkt.demos.DemoSet`).
        design: the :class:`Design` of the learned cost (``design.cost`` holds the fit).
        fit: the :class:`~torchikkt.kkt.FitResult`.
        plans: the learned cost's plans of the demo scenes (when replanned), then of the
            new scenes.
        replanned: the number of demo scenes at the start of :attr:`plans`.
        seconds: wall time per step (``demos``, ``design``, ``fit``, ``plans``).
    """

    demos: DemoSet
    design: Design
    fit: FitResult
    plans: PlanResult
    replanned: int
    seconds: dict[str, float]

    @property
    def train(self) -> slice:
        """Scenes of :attr:`plans` that are demo scenes."""
        return slice(0, self.replanned)

    @property
    def test(self) -> slice:
        """Scenes of :attr:`plans` that are new scenes."""
        return slice(self.replanned, None)


def learn_and_plan(
    task: RobotTask,
    x0: torch.Tensor,
    y: torch.Tensor,
    x_test: torch.Tensor,
    y_test: torch.Tensor,
    replan_demos: bool = True,
) -> Learned:
    """Plan demos with the hidden cost, design and fit the learned cost, plan new scenes.

    The new scenes (and the demo scenes, when ``replan_demos``) are planned with the learned
    cost in one batch, from their start states (the same initial guess the demos were
    planned from).

    Args:
        task: the task.
        x0: ``(D, n)`` start states of the demos.
        y: ``(D, p)`` their scenes.
        x_test: ``(B, n)`` start states of the new scenes.
        y_test: ``(B, p)`` their scenes.
        replan_demos: also plan the demo scenes with the learned cost.
    """
    seconds = {}
    start = time.perf_counter()
    demos = task.demos(x0, y, names=[f"demo{i}" for i in range(len(y))])
    seconds["demos"] = time.perf_counter() - start
    print(f"planned {len(y)} demos with the hidden weights ({seconds['demos']:.1f} s)", flush=True)
    design = task.design(demos.x, demos.y)
    seconds["design"] = design.seconds
    start = time.perf_counter()
    fit = fit_linear(design.cost, task.problem, demos.x, demos.y, nonneg=True)
    seconds["fit"] = time.perf_counter() - start
    start = time.perf_counter()
    if replan_demos:
        x_test, y_test = torch.cat([x0, x_test]), torch.cat([y, y_test])
    print(
        f"fitted {design.parameters} weights in {seconds['fit']:.2f} s; planning "
        f"{len(y_test)} scenes with the learned cost",
        flush=True,
    )
    plans = task.plan(design.cost, x_test, y_test)
    seconds["plans"] = time.perf_counter() - start
    return Learned(demos, design, fit, plans, len(y) if replan_demos else 0, seconds)


def write_viewer(
    out: Path,
    task: RobotTask,
    demos: DemoSet,
    plans: PlanResult,
    y: torch.Tensor,
    first: int = 0,
    names: Sequence[str] | None = None,
    demo_multipliers: Mapping[str, torch.Tensor] | None = None,
) -> str | None:
    """``out/viewer.html``: the demos ghosted, the plans ``plans[first:]`` on the time slider
    (:mod:`torchikkt.viz`); None when meshcat (the ``viz`` extra) is not installed.

    Args:
        out: the experiment's folder.
        task: the task (its robot, layout and problem).
        demos: the demonstrations.
        plans: the learned cost's plans; scenes ``first:`` are drawn.
        y: ``(B, p)`` the scenes of all plans.
        first: the first plan to draw (the new scenes after replanned demo scenes).
        names: one name per drawn plan (default ``0, 1, ...``).
        demo_multipliers: name -> ``(D, R, m)``: the fit's multipliers of the demos.
    """
    from ..robot import LinkFrame, RobotScene
    from ..viz import Track, build_view
    from ..viz.runs import write_run_view

    robot = task.layout.robot
    if robot is None:
        raise ConfigError(f"{type(task).__name__}: the task's state layout has no robot to view")
    link = "ee" if "ee" in robot.link_names else robot.link_names[-1]
    frame = LinkFrame(robot, link, task.layout.indices(task.layout.robot_name))
    context = RobotScene(robot, task.layout, {}, (frame, torch.zeros(3, dtype=torch.float64)))
    dnames = demos.names or [str(i) for i in range(demos.D)]
    tracks = [
        Track(
            dnames[d],
            "demo",
            demos.x[d],
            demos.y[d],
            {k: v[d] for k, v in (demo_multipliers or {}).items()},
        )
        for d in range(demos.D)
    ]
    pnames = list(names) if names is not None else [str(i) for i in range(len(plans.x) - first)]
    tracks += [
        Track(
            pnames[b - first],
            "plan",
            plans.x[b],
            y[b],
            {k: v[b] for k, v in plans.multipliers.items()},
        )
        for b in range(first, len(plans.x))
    ]
    view = build_view(tracks, context=context, problem=task.problem, title=task.name, dt=demos.dt)
    path = write_run_view(view, out / "viewer.html")
    return None if path is None else str(path)
