"""What a recipe gives the pipeline's stages: its robot scene, problem, cost, hidden
weights, demos, scenes, sizes and planner options, each checked against the others.

:mod:`torchikkt.pipeline` runs the stages (fit, make-demos, plan) from these; the names are
also served by :mod:`torchikkt.pipeline`.
"""

from __future__ import annotations

from pathlib import Path

import torch

from . import config
from ._checks import check_value
from .config import Recipe
from .costs.squared import SquaredFeatureCost
from .demos import DemoSet
from .errors import ConfigError
from .problem import Problem
from .recipe_usage import check_demo_coordinates, check_frames
from .robot import RobotScene  # importing torchikkt.robot registers its terms


def robot_context(recipe: Recipe) -> RobotScene | None:
    """The robot, state layout and named frames of the recipe's ``robot:`` section."""
    if recipe.robot is None:
        return None
    return config.robot_context(recipe.robot, recipe.path or "", f"{recipe.name}: robot")


def build_problem(
    recipe: Recipe,
    horizon: int,
    state_dim: int,
    scene_dim: int | None,
    context: RobotScene | None = None,
) -> Problem:
    """The :class:`Problem` of a recipe for the given sizes (see
    :func:`torchikkt.config.problem_from_section`).

    Args:
        recipe: the recipe.
        horizon, state_dim, scene_dim: ``T``, ``n``, ``p``.
        context: the recipe's robot scene (built from ``recipe.robot`` when None).
    """
    if context is None:
        context = robot_context(recipe)
    if context is not None and context.state_dim != state_dim:
        raise ConfigError(
            f"{recipe.name}: the robot section gives a state of n={context.state_dim} "
            f"({', '.join(context.layout.coordinate_names)}) but the demos have n={state_dim}; "
            f"choose the joints with robot.tip / robot.joints (others held by robot.fixed) "
            f"and list the objects of the state under robot.objects"
        )
    problem = config.problem_from_section(
        recipe.problem, horizon, state_dim, scene_dim, f"{recipe.name}: problem", context
    )
    if context is not None:  # a named frame no term reads is an error, not ignored
        check_frames(context, f"{recipe.name}: robot")
    return problem


def check_demos_match(recipe: Recipe, demos: DemoSet, context: RobotScene | None) -> None:
    """Raise :class:`ConfigError` where the demos name their coordinates in another order
    than the recipe's ``robot`` section lays out the state
    (:func:`torchikkt.recipe_usage.check_demo_coordinates`)."""
    if context is not None:
        check_demo_coordinates(
            demos.x_names, context.layout.coordinate_names, f"{recipe.name}: robot"
        )


def build_cost(recipe: Recipe, problem: Problem) -> SquaredFeatureCost:
    """The squared-feature cost with the recipe's weight maps."""
    return config.build_weighted_cost(recipe.weights, problem)


def truth_weights(recipe: Recipe, problem: Problem) -> dict[str, torch.Tensor] | None:
    """The recipe's hidden weights per feature and active step (not normalized)."""
    return config.truth_weights(recipe.truth, problem, f"{recipe.name}: truth")


def truth_cost(recipe: Recipe, problem: Problem) -> SquaredFeatureCost:
    """A cost with the recipe's hidden weights (direct maps), for making demos."""
    truth = truth_weights(recipe, problem)
    if truth is None:
        raise ConfigError(f"{recipe.name}: making demos needs a 'truth' section of weights")
    cost = SquaredFeatureCost(problem.features, problem.horizon, "direct")
    cost.set_parameter_vector(torch.cat([truth[f.name] for f in problem.features]))
    return cost


def load_demos(recipe: Recipe) -> DemoSet:
    """The recipe's demos in float64: an npz file, an HDF5 file, CSV files (a directory of
    them) or a LeRobot dataset folder, read by :func:`torchikkt.data.load_demos` (with the
    loader options of a ``demos: {path: ..., ...}`` mapping).

    Raises:
        ConfigError: the recipe names no demos file, or its top-level ``horizon`` /
            ``state_dim`` disagree with the demos.
        FileNotFoundError: there is no file at the path; the message says how to make one.
    """
    from .data import load_demos as read_demos

    if recipe.demos is None:
        raise ConfigError(f"{recipe.name}: the recipe names no demos file ('demos: PATH')")
    config_path = recipe.path or f"{recipe.name}.yaml"
    # a folder is a folder of CSV files; make-demos writes where this looks first
    path = recipe.find(
        str(recipe.demos_path),
        "demos",
        hint=f"make them with `torchikkt make-demos --config {config_path}` (needs the "
        f"recipe's 'truth' and 'demo_scenes'; it writes {demos_path(recipe)}), or "
        f"for a shipped recipe get its demos with `torchikkt recipes copy {recipe.name}`",
    )
    demos = read_demos(path, **recipe.demos_options).to(torch.float64)
    # the top-level sizes (used to make demos) must describe the demos when both are given:
    # a value that would be silently ignored is an error
    for key, have in (("horizon", demos.T), ("state_dim", demos.n)):
        want = getattr(recipe, key)
        if want is not None and int(want) != have:
            raise ConfigError(
                f"{recipe.name}: {key} is {want} but the demos at {path} have "
                f"{'T' if key == 'horizon' else 'n'} = {have}; fix {key} (or drop it: the "
                f"demos give it)"
            )
    return demos


def scene_tensors(recipe: Recipe, n: int, key: str = "scenes") -> tuple[torch.Tensor, torch.Tensor]:
    """Start states ``(B, n)`` and scenes ``(B, p)`` from the recipe's ``scenes``
    (or ``demo_scenes``).

    Raises:
        ConfigError: no such section, ragged rows, rows of the wrong length, or NaN / inf.
    """
    sec = getattr(recipe, key)
    if sec is None:
        raise ConfigError(f"{recipe.name}: no '{key}' section (x0 and y of the scenes to plan)")

    def table(rows, what, width):
        lengths = sorted({len(r) for r in rows})
        if len(lengths) > 1:
            raise ConfigError(
                f"{recipe.name}: {key}.{what} has rows of different lengths {lengths}; every "
                f"row needs {width if width is not None else 'the same number of'} entries"
            )
        out = torch.tensor(rows, dtype=torch.float64) if rows else torch.zeros(0, 0)
        if not bool(torch.isfinite(out).all()):
            raise ConfigError(f"{recipe.name}: {key}.{what} holds NaN/inf; give finite numbers")
        return out

    x0 = table(sec.x0, "x0", n)
    if x0.ndim != 2 or x0.shape[0] == 0 or x0.shape[1] != n:
        raise ConfigError(
            f"{recipe.name}: {key}.x0 must be a list of start states of length n={n}, got "
            f"rows of length {x0.shape[1] if x0.ndim == 2 else '?'}"
        )
    y = table(sec.y, "y", None)
    if y.numel() == 0:
        y = torch.zeros(x0.shape[0], 0, dtype=torch.float64)
    if y.ndim != 2 or y.shape[0] != x0.shape[0]:
        raise ConfigError(
            f"{recipe.name}: {key}.y must have one row per scene ({x0.shape[0]} rows, like "
            f"x0), got {y.shape[0]}"
        )
    if sec.names is not None and len(sec.names) != x0.shape[0]:
        raise ConfigError(
            f"{recipe.name}: {key}.names has {len(sec.names)} names for {x0.shape[0]} scenes"
        )
    return x0, y


def check_scene_width(recipe: Recipe, y: torch.Tensor, p: int, key: str) -> None:
    """Raise :class:`ConfigError` unless the scenes' ``y`` rows have the demos' ``p`` entries."""
    if y.shape[1] != p:
        raise ConfigError(
            f"{recipe.name}: {key}.y rows have {y.shape[1]} entries but the demos' scene "
            f"vectors have p={p}; give rows of {p} entries"
        )


def recipe_sizes(recipe: Recipe, context: RobotScene | None = None) -> tuple[int, int]:
    """``(T, n)`` of a recipe that makes its own demos (``n`` from the robot section when
    there is one)."""
    n = recipe.state_dim
    if context is not None:
        if n is not None and n != context.state_dim:
            raise ConfigError(
                f"{recipe.name}: state_dim is {n} but the robot section gives "
                f"n={context.state_dim}; drop state_dim"
            )
        n = context.state_dim
    # the problem section's horizon serves when the top level gives none (never ignored)
    horizon = recipe.horizon if recipe.horizon is not None else recipe.problem.horizon
    if horizon is None or n is None:
        raise ConfigError(f"{recipe.name}: making demos needs 'horizon' and 'state_dim'")
    return horizon, n


def demos_path(recipe: Recipe, output: Path | None = None) -> Path:
    """Where ``make-demos`` writes: ``output``, else the recipe's ``demos`` (default
    ``data/NAME/demos.npz``) by the path rule — an existing file where it is (current
    folder first, else beside the recipe), a new one in the current folder."""
    return Path(output or recipe.resolve(recipe.demos_path or f"data/{recipe.name}/demos.npz"))


def plan_options(recipe: Recipe):
    """The recipe's ``plan`` section as :class:`~torchikkt.plan.PlanOptions`, each value
    checked against the option's type first (a string tolerance names the key)."""
    from .plan import PlanOptions

    hints = PlanOptions.key_types()  # the flat keys (a group's mapping checks itself)
    values = {
        k: check_value(v, hints[k], f"{recipe.name}: plan.{k}") if k in hints else v
        for k, v in recipe.plan.items()
    }
    return PlanOptions.from_dict(values)
