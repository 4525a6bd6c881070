"""Views of what the command line makes: a recipe's demos and plans, a run folder, a demo file.

:func:`recipe_view` is what ``torchikkt fit`` and ``torchikkt plan`` write beside their
reports; :func:`view_path` is ``torchikkt view PATH``: a run folder (its ``report.json`` or
``plan.json`` names the recipe; ``plan.npz`` holds the plans) or a demo file (with a recipe,
a robot, or none for a 2-D state). :func:`write_view` writes the right page for a view: the
3-D viewer for a robot, the 2-D plot for a planar point, else nothing.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import Recipe, load_recipe
from ..demos import DemoSet
from ..errors import ConfigError, InputFileError, MissingDependencyError, SchemaError
from ..problem import Problem
from ..robot.objects import LinkFrame, StateLayout
from ..robot.recipe import RobotScene
from ..robot.urdf import Robot, shipped_urdf
from .html import write_html
from .plot2d import write_plot2d
from .view import Track, View, build_view

__all__ = [
    "RUN_VIEW_NAME",
    "ViewSource",
    "find_run_recipe",
    "recipe_view",
    "robot_only_scene",
    "view_path",
    "viewable",
    "write_run_view",
    "write_view",
]

RUN_VIEW_NAME = "view.html"
"""What ``torchikkt view RUN_DIR`` writes into the run folder by default."""


def viewable(view: View) -> str | None:
    """``"3d"`` for a view with a robot, ``"2d"`` for a 2-D state without one, else None."""
    if view.shapes:
        return "3d"
    if view.tracks[0].x.shape[1] == 2:
        return "2d"
    return None


def write_view(view: View, path: str | Path) -> Path | None:
    """Write the page of ``view`` (3-D viewer or 2-D plot); None when it has neither a robot
    nor a 2-D state (nothing is written)."""
    kind = viewable(view)
    if kind == "3d":
        return write_html(view, path)
    if kind == "2d":
        return write_plot2d(view, path)
    return None


def write_run_view(view: View, path: Path) -> Path | None:
    """:func:`write_view` for the runs of ``fit`` / ``plan``: a missing meshcat (the
    ``viz`` extra) skips the 3-D page with a :class:`~torchikkt.viz.ViewerWarning` instead
    of failing the run."""
    from .geometry import ViewerWarning

    try:
        return write_view(view, path)
    except MissingDependencyError as err:
        warnings.warn(f"{path.name} not written: {err}", ViewerWarning, stacklevel=2)
        return None


def _tracks(
    kind: str,
    x: torch.Tensor,
    y: torch.Tensor,
    names: Sequence[str] | None,
    multipliers: Mapping[str, torch.Tensor] | None,
) -> list[Track]:
    names = list(names) if names else [str(i) for i in range(x.shape[0])]
    return [
        Track(
            str(names[i]),
            kind,
            x[i],
            y[i],
            {k: v[i] for k, v in (multipliers or {}).items()},
        )
        for i in range(x.shape[0])
    ]


def recipe_view(
    recipe: Recipe,
    demos: DemoSet | None = None,
    plans: tuple[torch.Tensor, torch.Tensor, Mapping[str, torch.Tensor]] | None = None,
    demo_multipliers: Mapping[str, torch.Tensor] | None = None,
    title: str | None = None,
    *,
    context: RobotScene | None = None,
    problem: Problem | None = None,
) -> View:
    """The view of a recipe's demos and plans.

    Args:
        recipe: the recipe (its ``robot:`` section and problem).
        demos: the demos, drawn ghosted.
        plans: ``(x (B, T+1, n), y (B, p), multipliers name -> (B, R, m))`` of planned scenes.
        demo_multipliers: name -> ``(D, R, m)`` multipliers of the demos (a fit's).
        title: the page title (default: the recipe's name).
        context: the recipe's robot scene, when already built (else built here).
        problem: the recipe's problem for these sizes, when already built (else built here).

    Raises:
        ConfigError: neither demos nor plans.
    """
    from ..pipeline import build_problem, robot_context

    tracks: list[Track] = []
    if demos is not None:
        tracks += _tracks("demo", demos.x, demos.y, demos.names, demo_multipliers)
    if plans is not None:
        names = recipe.scenes.names if recipe.scenes is not None else None
        if names is not None and len(names) != plans[0].shape[0]:
            names = None
        tracks += _tracks("plan", plans[0], plans[1], names, plans[2])
    if not tracks:
        raise ConfigError(f"{recipe.name}: nothing to view: no demos and no plans")
    if context is None:
        context = robot_context(recipe)
    x = tracks[0].x
    if problem is None:
        problem = build_problem(recipe, x.shape[0] - 1, x.shape[1], tracks[0].y.numel(), context)
    dt = demos.dt if demos is not None else None
    return build_view(
        tracks,
        context=context,
        problem=problem,
        title=title or recipe.name,
        dt=dt,
        state_names=demos.x_names if demos is not None else None,
    )


def robot_only_scene(robot: Robot, n: int) -> RobotScene:
    """A scene of a robot alone (no objects, no terms), its last link the end effector.

    Raises:
        ConfigError: the robot has another number of joints than the state ``n``.
    """
    if robot.n_joints != n:
        raise ConfigError(
            f"the robot {robot.name} has {robot.n_joints} joints ({', '.join(robot.joint_names)}) "
            f"but the demos have n={n} coordinates; pass the recipe with --config (its robot "
            f"section says which joints and objects make up the state)"
        )
    layout = StateLayout(robot)
    link = "ee" if "ee" in robot.link_names else robot.link_names[-1]
    ee = (LinkFrame(robot, link), torch.zeros(3, dtype=torch.float64))
    return RobotScene(robot, layout, {}, ee)


@dataclass
class ViewSource:
    """What :func:`view_path` read.

    Attributes:
        view: the view.
        recipe: the recipe it used (None: none).
        default_output: where ``torchikkt view`` writes the page unless told.
    """

    view: View
    recipe: Recipe | None
    default_output: Path


def find_run_recipe(run: Path, name: str) -> Path:
    """The recipe of a run folder whose report names recipe ``name``: ``NAME.yaml`` or
    ``recipes/NAME.yaml`` in the current directory, else the shipped recipe.

    Raises:
        InputFileError: none of them exists (the message lists the places tried).
    """
    tried = [Path(f"{name}.yaml"), Path("recipes") / f"{name}.yaml"]
    for p in tried:
        if p.is_file():
            return p
    from ..resources import recipe_dir

    shipped = recipe_dir() / f"{name}.yaml"
    if shipped.is_file():
        return shipped
    places = ", ".join(str(p) for p in [*tried, shipped])
    raise InputFileError(
        f"{run}: its report names recipe {name!r}, found at none of {places}; pass the "
        f"recipe with --config RECIPE.yaml"
    )


def _run_recipe_name(run: Path) -> str:
    for report in ("report.json", "plan.json"):
        path = run / report
        if path.is_file():
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError) as err:
                raise SchemaError(f"{path}: not a readable report ({err})") from None
            if isinstance(data, dict) and data.get("front_end") == "lightning":
                raise ConfigError(
                    f"{run}: a Lightning run: its fit wrote {run / 'viewer.html'} (2-D states); "
                    f"draw its demos with `torchikkt view DEMOS.npz`"
                )
            if isinstance(data, dict) and isinstance(data.get("recipe"), str):
                return data["recipe"]
    raise InputFileError(
        f"{run}: not a torchikkt run folder (no report.json or plan.json naming its recipe); "
        f"give a folder written by `torchikkt fit` / `torchikkt plan`, or a demo file"
    )


def _read_plans(path: Path) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    try:
        with np.load(path, allow_pickle=False) as data:
            x = torch.as_tensor(data["x"], dtype=torch.float64)
            y = torch.as_tensor(data["y"], dtype=torch.float64)
            lam = {
                k[len("lambda/") :]: torch.as_tensor(data[k], dtype=torch.float64)
                for k in data.files
                if k.startswith("lambda/")
            }
    except (OSError, ValueError, KeyError) as err:
        raise SchemaError(
            f"{path}: not a plan file of `torchikkt plan` ({type(err).__name__}: {err}); plan "
            f"again to rewrite it"
        ) from None
    return x, y, lam


def view_path(
    path: str | Path,
    *,
    config: str | Path | None = None,
    robot: str | None = None,
    urdf: str | Path | None = None,
) -> ViewSource:
    """The view of a run folder or a demo file (``torchikkt view PATH``).

    Args:
        path: a run folder of ``torchikkt fit`` / ``plan`` (the recipe's demos, and the
            plans of ``plan.npz`` when there), or a demo file (``.npz``, ``.csv``, ``.h5``).
        config: the recipe (default for a run folder: the one its report names, see
            :func:`find_run_recipe`).
        robot: a shipped robot model for a demo file without a recipe.
        urdf: a URDF file for a demo file without a recipe.

    Raises:
        InputFileError: no such path, a folder that is not a run, a run whose recipe is
            not found.
        ConfigError: a demo file of a robot without a recipe or robot, or both given.
    """
    from ..data import load_demos
    from ..pipeline import load_demos as recipe_demos

    p = Path(path)
    if not p.exists():
        raise InputFileError(f"{p}: no such file or folder; give a run folder or a demo file")
    if robot is not None and urdf is not None:
        raise ConfigError("give --robot (a shipped model) or --urdf (a file), not both")
    if p.is_dir() and not any(p.glob("*.csv")):
        recipe = load_recipe(config or find_run_recipe(p, _run_recipe_name(p)))
        demos = recipe_demos(recipe) if recipe.demos else None
        plans = _read_plans(p / "plan.npz") if (p / "plan.npz").is_file() else None
        view = recipe_view(recipe, demos, plans)
        return ViewSource(view, recipe, p / RUN_VIEW_NAME)
    demos = load_demos(p).to(torch.float64)
    out = Path.cwd() / f"{p.stem if p.is_file() else p.name}.html"
    if config is not None:
        recipe = load_recipe(config)
        return ViewSource(recipe_view(recipe, demos, title=f"{recipe.name}: {p.name}"), recipe, out)
    tracks = _tracks("demo", demos.x, demos.y, demos.names, None)
    if robot is not None or urdf is not None:
        model = Robot(shipped_urdf(robot) if robot is not None else Path(str(urdf)))
        scene = robot_only_scene(model, demos.n)
        view = build_view(tracks, context=scene, title=p.name, dt=demos.dt)
        return ViewSource(view, None, out)
    if demos.n != 2:
        raise ConfigError(
            f"{p}: demos of n={demos.n} coordinates: say what they move with --config "
            f"RECIPE.yaml (its robot section), --robot MODEL or --urdf FILE; only 2-D states "
            f"(n=2) are drawn without one"
        )
    view = build_view(tracks, title=p.name, dt=demos.dt, state_names=demos.x_names)
    return ViewSource(view, None, out)
