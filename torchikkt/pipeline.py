"""What the CLI runs: recipe → demos → problem → cost → fit / plan, with files written.

Kept apart from :mod:`torchikkt.cli` so the same steps can be called from Python.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch

from . import config
from ._checks import check_value
from .config import Recipe
from .costs.squared import SquaredFeatureCost
from .costs.weights import WeightMap
from .demos import DemoSet
from .errors import ConfigError, InputFileError, SchemaError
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
    plot_ee_paths,
    plot_joint_trajectories,
    plot_trajectories,
    plot_weight_profiles,
)
from .problem import Problem
from .report import new_report, read_report
from .robot import RobotScene  # importing torchikkt.robot registers its terms

WEIGHTS_SCHEMA = "torchikkt.cost"
WEIGHTS_VERSION = 1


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
    return config.problem_from_section(
        recipe.problem, horizon, state_dim, scene_dim, f"{recipe.name}: problem", context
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


def run_fit(recipe: Recipe, output: Path | None = None, force: bool = False) -> FitRun:
    """Load demos, build problem and cost, fit, write ``cost.npz``, ``report.json`` and a PNG.

    The output folder is held under the output-folder contract
    (:func:`~torchikkt.io.run_folder`) before the work starts: locked against a second run,
    a rerun or a file the user made refused without ``force``, the earlier results back
    where they were when the run fails.

    Raises:
        OutputPathError: the output folder cannot be written, another run holds it, or it
            holds earlier results or user files and ``force`` is False.
    """
    out = check_output_dir(output or recipe.output_dir)
    with run_folder(out, "fit", force=force, writes=FIT_FILES):
        return _run_fit(recipe, out)


def _run_fit(recipe: Recipe, out: Path) -> FitRun:
    demos = load_demos(recipe)
    problem = build_problem(recipe, demos.T, demos.n, demos.p)
    opts = recipe.fit
    learnable = bool(problem.constraint_parameters())
    problem.check_demos(
        demos.x,
        demos.y,
        # learned constraints hold at the demos only once they are fitted
        check_feasibility=opts.check_feasibility and not learnable,
        feasibility_tol=opts.feasibility_tol,
        names=demos.names,
    )
    cost = build_cost(recipe, problem)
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
    files = {
        "cost": out / "cost.npz",
        "report": out / "report.json",
        "plot": out / "weights.png",
    }
    save_cost(files["cost"], cost, recipe.name, problem)
    viewer = _write_viewer(recipe, out / VIEWER_NAME, problem, demos, None, result.multipliers)
    if viewer is not None:
        files["viewer"] = viewer
    report["files"] = {k: str(v) for k, v in files.items()}
    atomic_write_text(files["report"], json.dumps(report, indent=2) + "\n")
    plot_weight_profiles(
        result.feature_weights,
        result.steps,
        files["plot"],
        truth=truth,
        title=f"{recipe.name}: learned weights",
    )
    return FitRun(result, report, files)


def save_cost(
    path: Path, cost: SquaredFeatureCost, recipe: str, problem: Problem | None = None
) -> None:
    """Write the cost's parameters (state dict) as a versioned ``.npz``; with ``problem``,
    also its learned constraint parameters (``constraint/<i>``, in
    :meth:`~torchikkt.problem.Problem.constraint_parameters` order)."""
    arrays = {
        "schema": np.array(WEIGHTS_SCHEMA),
        "version": np.array(WEIGHTS_VERSION),
        "recipe": np.array(recipe),
    }
    for i, prm in enumerate(problem.constraint_parameters() if problem is not None else []):
        arrays[f"constraint/{i}"] = prm.detach().cpu().numpy()
    for k, v in cost.state_dict().items():
        arrays["param/" + k] = v.detach().cpu().numpy()
    for f, w in zip(cost.features, cost.feature_weights()):
        arrays["weights/" + f.name] = w.detach().cpu().numpy()
        arrays["steps/" + f.name] = cast(WeightMap, cost.maps[f.name]).steps.cpu().numpy()

    def write(fh):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        fh.write(buf.getvalue())

    atomic_write(path, write)


def load_cost(
    path: Path, cost: SquaredFeatureCost, problem: Problem | None = None
) -> SquaredFeatureCost:
    """Load parameters written by :func:`save_cost` into a cost built from the same recipe
    (and, with ``problem``, the learned constraint parameters into its terms).

    Raises:
        InputFileError: no file at ``path`` (or a folder).
        SchemaError: not a cost file (truncated, text, pickled, another schema or version),
            or parameters that do not match the recipe's cost (names, shapes, active steps),
            or that are not finite, or negative weights.
    """
    import zipfile

    p = Path(path)
    if not p.is_file():
        what = "is a folder" if p.is_dir() else "does not exist"
        raise InputFileError(f"{p}: {what}; run `torchikkt fit` first, or pass --cost FILE")
    try:
        data = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise SchemaError(
            f"{p}: not a readable torchikkt cost file ({type(err).__name__}: {err}); it is "
            f"truncated or of another kind: fit again to rewrite it (`torchikkt fit`)"
        ) from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise SchemaError(f"{p}: holds a single array, not a torchikkt cost file (.npz)")
    try:
        with data:
            if "schema" not in data.files or str(data["schema"]) != WEIGHTS_SCHEMA:
                raise SchemaError(f"{p}: not a torchikkt cost file (schema {WEIGHTS_SCHEMA!r})")
            if int(data["version"]) > WEIGHTS_VERSION:
                raise SchemaError(
                    f"{p}: cost file version {int(data['version'])} is newer than "
                    f"this torchikkt ({WEIGHTS_VERSION}); upgrade torchikkt"
                )
            made_for = str(data["recipe"]) if "recipe" in data.files else "?"
            state = {k[6:]: torch.as_tensor(data[k]) for k in data.files if k.startswith("param/")}
            steps = {k[6:]: data[k] for k in data.files if k.startswith("steps/")}
            learned = [
                torch.as_tensor(data[k]) for k in sorted(data.files) if k.startswith("constraint/")
            ]
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError) as err:
        raise SchemaError(
            f"{p}: a damaged cost file ({type(err).__name__}: {err}); fit again to rewrite it"
        ) from None
    if problem is not None and learned:
        params = problem.constraint_parameters()
        if [tuple(q.shape) for q in params] != [tuple(v.shape) for v in learned]:
            raise SchemaError(
                f"{p}: its learned constraint parameters do not match the recipe's "
                f"constraints; fit again with this recipe"
            )
        with torch.no_grad():
            for prm, value in zip(params, learned):
                prm.copy_(value.to(prm))
    want = cost.state_dict()
    if set(state) != set(want):
        raise SchemaError(
            f"{p}: its parameters {sorted(state)} (fitted for recipe {made_for!r}) do not match "
            f"the recipe's cost {sorted(want)}; fit again with this recipe"
        )
    for k, v in state.items():
        if tuple(v.shape) != tuple(want[k].shape):
            raise SchemaError(
                f"{p}: parameter {k!r} has shape {tuple(v.shape)}, the recipe's cost needs "
                f"{tuple(want[k].shape)} (fitted for recipe {made_for!r} with another horizon "
                f"or other active steps?); fit again with this recipe"
            )
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise SchemaError(f"{p}: parameter {k!r} holds NaN/inf; the file is damaged: fit again")
    for f in cost.features:
        have = steps.get(f.name)
        need = cast(WeightMap, cost.maps[f.name]).steps.cpu().numpy()
        if have is not None and (have.shape != need.shape or not np.array_equal(have, need)):
            raise SchemaError(
                f"{p}: feature {f.name!r} was fitted on steps {have.tolist()}, the recipe's "
                f"problem has it on steps {need.tolist()} (another horizon or times); fit "
                f"again with this recipe"
            )
    cost.load_state_dict(state)
    with torch.no_grad():
        for f, w in zip(cost.features, cost.feature_weights()):
            if bool((w < 0).any()):
                raise SchemaError(
                    f"{p}: feature {f.name!r} has negative weights (min {float(w.min()):.3g}); "
                    f"a squared-feature cost with a negative weight is unbounded below, so "
                    f"planning would diverge; the fit gives weights >= 0: fit again"
                )
    return cost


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


def _check_scene_width(recipe: Recipe, y: torch.Tensor, p: int, key: str) -> None:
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
    if recipe.horizon is None or n is None:
        raise ConfigError(f"{recipe.name}: making demos needs 'horizon' and 'state_dim'")
    return recipe.horizon, n


def demos_path(recipe: Recipe, output: Path | None = None) -> Path:
    """Where ``make-demos`` writes: ``output``, else the recipe's ``demos`` (default
    ``data/NAME/demos.npz``) by the path rule — an existing file where it is (current
    folder first, else beside the recipe), a new one in the current folder."""
    return Path(output or recipe.resolve(recipe.demos_path or f"data/{recipe.name}/demos.npz"))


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


def run_plan(
    recipe: Recipe,
    cost_path: Path | None = None,
    output: Path | None = None,
    force: bool = False,
) -> dict:
    """Plan the recipe's scenes with the fitted cost; write trajectories, report, plot.

    The output folder is held as by :func:`run_fit` (kind ``plan``: the fit's files in it
    are read, not replaced).

    Raises:
        OutputPathError: the output folder cannot be written, another run holds it, or it
            holds an earlier plan or user files and ``force`` is False.
    """
    out = check_output_dir(output or recipe.output_dir)
    opts = plan_options(recipe)
    with run_folder(out, "plan", force=force, writes=PLAN_FILES):
        return _run_plan(recipe, cost_path, out, opts)


def _run_plan(recipe: Recipe, cost_path: Path | None, out: Path, opts) -> dict:
    from .plan import plan

    demos = load_demos(recipe) if recipe.demos else None
    context = robot_context(recipe)
    horizon, n = (demos.T, demos.n) if demos is not None else recipe_sizes(recipe, context)
    x0, y = scene_tensors(recipe, n)
    if demos is not None:
        _check_scene_width(recipe, y, demos.p, "scenes")
    problem = build_problem(recipe, horizon, n, y.shape[1], context)
    cost = load_cost(cost_path or out / "cost.npz", build_cost(recipe, problem), problem)
    init = x0[:, None, :].expand(-1, horizon + 1, -1).clone()
    res = plan(cost, problem, init, y, opts)
    files = {
        "trajectories": out / "plan.npz",
        "report": out / "plan.json",
        "plot": out / "plan.png",
    }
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
            }
            for i in range(len(y))
        ],
    }
    atomic_write_text(files["report"], json.dumps(report, indent=2) + "\n")
    dims = (0, 1) if n >= 2 else None
    plot_trajectories(
        res.x,
        files["plot"],
        reference=demos.x if demos is not None else None,
        dims=dims,
        title=f"{recipe.name}: planned (demos grey)",
    )
    if context is not None:
        files.update(robot_plots(context, res.x, y, demos, out, recipe.name))
    plans = (res.x.detach(), y, {k: v.detach() for k, v in res.multipliers.items()})
    viewer = _write_viewer(recipe, out / PLAN_VIEWER_NAME, problem, demos, plans, None, context)
    if viewer is not None:
        files["viewer"] = viewer
    report["files"] = {k: str(v) for k, v in files.items()}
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
        poses = torch.stack([frame.pose(xi, yi) for xi, yi in zip(flat_x, flat_y)])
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
