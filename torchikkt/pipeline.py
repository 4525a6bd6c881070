"""What the CLI runs: recipe → demos → problem → cost → fit / plan, with files written.

Kept apart from :mod:`torchikkt.cli` so the same steps can be called from Python.

The stages are here; what they read from a recipe (its problem, cost, demos, scenes, planner
options) is :mod:`torchikkt.recipe_inputs`, the cost file between fit and plan
:mod:`torchikkt.cost_file`; this module names all of them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from . import config
from .config import Recipe
from .cost_file import WEIGHTS_SCHEMA, WEIGHTS_VERSION, load_cost, save_cost
from .demos import DemoSet
from .errors import ConfigError, SchemaError
from .io import (
    atomic_write,
    atomic_write_text,
    check_output_dir,
    check_output_file,
    check_overwrite,
    mark_made,
    run_folder,
)
from .kkt import FitResult, fit, fit_joint, identifiability
from .plots import (
    drawing,
    plot_ee_paths,
    plot_joint_trajectories,
    plot_trajectories,
    plot_weight_profiles,
)
from .problem import Problem
from .recipe_inputs import (
    build_cost,
    build_problem,
    check_demos_match,
    check_scene_width,
    demos_path,
    load_demos,
    plan_options,
    recipe_sizes,
    robot_context,
    scene_tensors,
    truth_cost,
    truth_weights,
)
from .recipe_usage import check_fit, check_plan
from .report import new_report, read_report
from .robot import RobotScene  # importing torchikkt.robot registers its terms

__all__ = [
    "FIT_FILES",
    "PLAN_FILES",
    "PLAN_VIEWER_NAME",
    "VIEWER_NAME",
    "WEIGHTS_SCHEMA",
    "WEIGHTS_VERSION",
    "FitRun",
    "build_cost",
    "build_problem",
    "check_demos_match",
    "check_scene_width",
    "demos_path",
    "ee_paths",
    "load_cost",
    "load_demos",
    "plan_options",
    "recipe_sizes",
    "robot_context",
    "robot_plots",
    "run_fit",
    "run_make_demos",
    "run_plan",
    "save_cost",
    "scene_tensors",
    "truth_cost",
    "truth_weights",
]


@dataclass
class FitRun:
    """A finished ``torchikkt fit``: the result, its report and the files written."""

    result: FitResult
    report: dict
    files: dict[str, Path]


FIT_FILES = ("cost.npz", "report.json", "weights.png", "viewer.html")
"""The files ``torchikkt fit`` writes into its output folder (exact-fit recipes)."""

PLAN_FILES = ("plan.npz", "plan.json", "plan.png", "plan_viewer.html")
"""The files ``torchikkt plan`` writes into its output folder."""


def run_fit(
    recipe: Recipe, output: Path | None = None, force: bool = False, plots: bool | None = None
) -> FitRun:
    """Load demos, build problem and cost, fit, write ``cost.npz``, ``report.json`` and a PNG.

    The output folder is held under the output-folder contract
    (:func:`~torchikkt.io.run_folder`) before the work starts: locked against a second run,
    a rerun or a file the user made refused without ``force``, the earlier results back
    where they were when the run fails.

    ``plots`` (default: the recipe's ``plots`` key, true unless set) draws ``weights.png``;
    False leaves it out (and out of the report's ``files``).

    Raises:
        OutputPathError: the output folder cannot be written, another run holds it, or it
            holds earlier results or user files and ``force`` is False.
    """
    out = check_output_dir(output or recipe.output_dir)
    with run_folder(out, "fit", force=force, writes=FIT_FILES):
        return _run_fit(recipe, out, recipe.plots if plots is None else plots)


def _run_fit(recipe: Recipe, out: Path, plots: bool = True) -> FitRun:
    demos = load_demos(recipe)
    context = robot_context(recipe)
    check_demos_match(recipe, demos, context)
    problem = build_problem(recipe, demos.T, demos.n, demos.p, context)
    opts = recipe.fit
    learnable = bool(problem.constraint_parameters())
    cost = build_cost(recipe, problem)
    check_fit(  # every fit option set takes effect, or it is an error
        opts,
        linear=cost.linear,
        learned=learnable,
        inequalities=bool(problem.inequalities),
        constraints=problem.has_constraints,
        where=recipe.name,
    )
    problem.check_demos(
        demos.x,
        demos.y,
        # learned constraints hold at the demos only once they are fitted
        check_feasibility=opts.check_feasibility and not learnable,
        feasibility_tol=opts.feasibility_tol,
        names=demos.names,
    )
    joint = None
    if learnable:
        # constraint parameters with learn: true: weights and parameters together
        joint = fit_joint(cost, problem, demos.x, demos.y, tol=opts.tol, unidentifiable="warn")
        result = joint.weights
    else:
        # the demos' feasibility was checked above, with their names
        options = opts.to_options(check_feasibility=False)
        result = fit(cost, problem, demos.x, demos.y, options=options)
    report = new_report(
        "exact",
        recipe.name,
        type(cost).__name__,
        {"D": demos.D, "T": demos.T, "n": demos.n, "p": demos.p},
        params=int(result.rho.numel()),
        fit=result.to_dict(),
        feature_weights={k: v.tolist() for k, v in result.feature_weights.items()},
    )
    report["kkt_loss"]["train"] = float(result.residuals.mean())
    if joint is not None:
        report["constraint_parameters"] = {
            k: v for k, v in joint.to_dict().items() if k != "weights"
        }
    if opts.identifiability:
        if not cost.linear:
            raise ConfigError(
                f"{recipe.name}: fit.identifiability needs linear weight maps (the check is "
                f"about the weights of w = A ρ); remove it or use a linear map"
            )
        report["identifiability"] = identifiability(
            build_cost(recipe, problem), problem, demos.x, demos.y, tol=opts.tol
        ).to_dict()
    report["truth_rel_error"] = config.truth_rel_error(
        result.weights, recipe.truth, problem, f"{recipe.name}: truth"
    )
    truth = truth_weights(recipe, problem)
    if truth is not None:
        truth = {k: v / float(torch.cat(list(truth.values())).sum()) for k, v in truth.items()}
    files = {"cost": out / "cost.npz", "report": out / "report.json"}
    if plots:
        files["plot"] = out / "weights.png"
    save_cost(files["cost"], cost, recipe.name, problem)
    viewer = _write_viewer(recipe, out / VIEWER_NAME, problem, demos, None, result.multipliers)
    if viewer is not None:
        files["viewer"] = viewer
    report["files"] = {k: str(v) for k, v in files.items()}
    atomic_write_text(files["report"], json.dumps(report, indent=2) + "\n")
    if plots:  # after the report: the results are on disk before the slowest part
        plot_weight_profiles(
            result.feature_weights,
            result.steps,
            files["plot"],
            truth=truth,
            title=f"{recipe.name}: learned weights",
        )
    return FitRun(result, report, files)


def run_make_demos(recipe: Recipe, output: Path | None = None, force: bool = False) -> DemoSet:
    """Plan the recipe's scenes with its hidden ``truth`` weights and save them as demos.

    An existing file is replaced only when ``make-demos`` made it and it is unchanged since
    (a hidden ``.NAME.torchikkt.json`` records its SHA-256), or with ``force``.

    Raises:
        OutputPathError: the destination cannot be written, or holds a file torchikkt did
            not make and ``force`` is False.
    """
    from .plan import make_demos

    path = demos_path(recipe, output)
    check_output_file(path)
    check_overwrite(path, force)
    context = robot_context(recipe)
    horizon, n = recipe_sizes(recipe, context)
    x0, y = scene_tensors(recipe, n, "demo_scenes")
    problem = build_problem(recipe, horizon, n, y.shape[1], context)
    check_plan(recipe.plan, problem, recipe.name)  # options of a path it never takes
    cost = truth_cost(recipe, problem)
    sc = recipe.demo_scenes
    if sc is None:  # scene_tensors raised already
        raise ConfigError(f"{recipe.name}: make-demos needs a demo_scenes section")
    demos = make_demos(
        cost,
        problem,
        x0,
        y,
        noise_std=sc.noise_std,
        seed=sc.seed,
        dt=sc.dt,
        names=tuple(sc.names) if sc.names else None,
        y_fields=dict(sc.y_fields or {}),
        x_names=tuple(context.layout.coordinate_names) if context is not None else None,
        options=plan_options(recipe),
        return_result=False,
    )
    demos = cast(DemoSet, demos)  # return_result=False: the demos alone
    path.parent.mkdir(parents=True, exist_ok=True)
    demos.save(path)
    mark_made(path, f"torchikkt make-demos (recipe {recipe.name})")
    return demos


def run_plan(
    recipe: Recipe,
    cost_path: Path | None = None,
    output: Path | None = None,
    force: bool = False,
    plots: bool | None = None,
) -> dict:
    """Plan the recipe's scenes with the fitted cost; write trajectories, report, plots.

    The output folder is held as by :func:`run_fit` (kind ``plan``: the fit's files in it
    are read, not replaced). ``plots`` (default: the recipe's ``plots`` key, true unless
    set) draws ``plan.png`` (and a robot recipe's ``ee_paths.png`` and ``joints.png``);
    False leaves them out (and out of ``plan.json``'s ``files``): matplotlib's import and
    drawing are most of what the command costs beyond the plan itself (issue 22).

    Raises:
        OutputPathError: the output folder cannot be written, another run holds it, or it
            holds an earlier plan or user files and ``force`` is False.
    """
    out = check_output_dir(output or recipe.output_dir)
    opts = plan_options(recipe)
    with run_folder(out, "plan", force=force, writes=PLAN_FILES):
        return _run_plan(recipe, cost_path, out, opts, recipe.plots if plots is None else plots)


def _run_plan(recipe: Recipe, cost_path: Path | None, out: Path, opts, plots: bool = True) -> dict:
    from .plan import plan

    demos = load_demos(recipe) if recipe.demos else None
    context = robot_context(recipe)
    if demos is not None:
        check_demos_match(recipe, demos, context)
    horizon, n = (demos.T, demos.n) if demos is not None else recipe_sizes(recipe, context)
    x0, y = scene_tensors(recipe, n)
    if demos is not None:
        check_scene_width(recipe, y, demos.p, "scenes")
    problem = build_problem(recipe, horizon, n, y.shape[1], context)
    check_plan(recipe.plan, problem, recipe.name)  # options of a path it never takes
    cost = load_cost(cost_path or out / "cost.npz", build_cost(recipe, problem), problem)
    init = x0[:, None, :].expand(-1, horizon + 1, -1).clone()
    res = plan(cost, problem, init, y, opts)
    files = {"trajectories": out / "plan.npz", "report": out / "plan.json"}
    arrays: dict[str, Any] = {"x": res.x.detach().numpy(), "y": y.numpy()}
    arrays.update({f"lambda/{k}": v.detach().numpy() for k, v in res.multipliers.items()})
    atomic_write(files["trajectories"], lambda f: np.savez(f, **arrays))
    with torch.no_grad():
        viol = (
            problem.evaluate_constraints(res.x, y, jacobian=False).max_violation()
            if (problem.has_constraints)
            else torch.zeros(len(y))
        )
    report: dict[str, Any] = {
        "recipe": recipe.name,
        "scenes": [
            {
                "scene": i,
                "status": res.status[i],
                "iterations": int(res.iterations[i]),
                "objective": float(res.objective[i]),
                "violation": float(viol[i]),
                "stationarity": float(res.stationarity[i]),
                # why it stopped, where the status alone does not say (e.g. the
                # constraints of an infeasible scene); "" otherwise
                "message": res.messages[i] if i < len(res.messages) else "",
            }
            for i in range(len(y))
        ],
    }
    if plots:
        with drawing():  # matplotlib's import included (plots.drawing: no GC over the heap)
            files["plot"] = plot_trajectories(
                res.x,
                out / "plan.png",
                reference=demos.x if demos is not None else None,
                dims=(0, 1) if n >= 2 else None,
                title=f"{recipe.name}: planned (demos grey)",
            )
            if context is not None:
                files.update(robot_plots(context, res.x, y, demos, out, recipe.name))
    plans = (res.x.detach(), y, {k: v.detach() for k, v in res.multipliers.items()})
    viewer = _write_viewer(recipe, out / PLAN_VIEWER_NAME, problem, demos, plans, None, context)
    if viewer is not None:
        files["viewer"] = viewer
    report["files"] = {k: str(v) for k, v in files.items()}
    # last: plan.json lists every file of the plan (itself included), as report.json does
    atomic_write_text(files["report"], json.dumps(report, indent=2) + "\n")
    if cost_path is None:
        _record_plans(out / "report.json", recipe, report)
    return report


def _record_plans(path: Path, recipe: Recipe, plan_report: dict) -> None:
    """Fill the ``plans`` key of the fit's ``report.json`` beside the cost that was planned
    with (``null`` until then; see :mod:`torchikkt.report`), and list the plan's files."""
    if not path.is_file():
        return
    try:
        rep = read_report(path)
    except (SchemaError, ValueError, OSError):
        return  # not a fit's report: leave it alone
    if rep.get("recipe") != recipe.name or rep.get("front_end") != "exact":
        return
    rep["plans"] = {
        "on": "scenes",  # the recipe's scenes section (plan.json has every figure)
        "rmse": None,  # new scenes: no demos to compare with
        "status": [s["status"] for s in plan_report["scenes"]],
        "initial_guess_rmse": None,
        "baseline_rmse": None,
        # per scene, why it stopped where the status alone does not say ("" elsewhere)
        "messages": [s.get("message", "") for s in plan_report["scenes"]],
    }
    rep["files"] = {
        **(rep.get("files") or {}),
        **{f"plan_{k}": v for k, v in plan_report["files"].items()},
    }
    atomic_write_text(path, json.dumps(rep, indent=2) + "\n")


VIEWER_NAME = "viewer.html"
"""The page ``torchikkt fit`` writes beside ``report.json``: the demos and the fitted
multipliers (the 3-D viewer of a robot recipe, the 2-D plot of a 2-D state)."""

PLAN_VIEWER_NAME = "plan_viewer.html"
"""The page ``torchikkt plan`` writes beside ``plan.json``: the plans, the demos ghosted."""


def _write_viewer(
    recipe: Recipe,
    path: Path,
    problem: Problem,
    demos: DemoSet | None,
    plans: tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]] | None,
    demo_multipliers: dict[str, torch.Tensor] | None,
    context: RobotScene | None = None,
) -> Path | None:
    """The run's viewer page (:mod:`torchikkt.viz`) when the recipe has a robot or a 2-D
    state; None otherwise (or when the 3-D page's meshcat is not installed)."""
    if context is None:
        context = robot_context(recipe)
    if context is None and problem.state_dim != 2:
        return None
    from .viz.runs import recipe_view, write_run_view

    view = recipe_view(recipe, demos, plans, demo_multipliers, context=context, problem=problem)
    return write_run_view(view, path)


def ee_paths(context: RobotScene, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """World positions ``(B, T+1, 3)`` of the robot section's end-effector point."""
    if context.ee is None:
        raise ConfigError(
            "the robot section names no end-effector point; give robot.ee (a link and a point)"
        )
    frame, point = context.ee
    with torch.no_grad():
        flat_x = x.reshape(-1, x.shape[-1])
        flat_y = y[:, None, :].expand(-1, x.shape[1], -1).reshape(-1, y.shape[-1])
        # one batched FK over every step of every scene (frames are torch.func-compatible)
        poses = torch.func.vmap(frame.pose)(flat_x, flat_y)
        p = poses[:, :3, :3] @ point.to(x) + poses[:, :3, 3]
    return p.reshape(x.shape[0], x.shape[1], 3)


def robot_plots(
    context: RobotScene,
    x: torch.Tensor,
    y: torch.Tensor,
    demos: DemoSet | None,
    out: Path,
    name: str,
) -> dict[str, Path]:
    """``ee_paths.png`` (end-effector paths, demos grey) and ``joints.png`` (every state
    coordinate against time) of planned robot trajectories ``x (B, T+1, n)``, ``y (B, p)``."""
    files: dict[str, Path] = {}
    if context.ee is not None:
        ref = None if demos is None else ee_paths(context, demos.x, demos.y)
        files["ee_paths"] = plot_ee_paths(
            ee_paths(context, x, y),
            out / "ee_paths.png",
            reference=ref,
            title=f"{name}: end-effector paths (demos grey)",
        )
    files["joints"] = plot_joint_trajectories(
        x,
        out / "joints.png",
        names=context.layout.coordinate_names,
        reference=None if demos is None else demos.x,
        title=f"{name}: planned state trajectories (demos grey)",
    )
    return files
