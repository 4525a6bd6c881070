"""Bad inputs, one table: each case asserts the error kind and that the message names the
offending key, term, file or step. CLI cases also assert exit status 2, one line on stderr
and no traceback. Everything here fails before any long work, so the table runs in seconds.
"""

from __future__ import annotations

import copy
import io
import json
import os
import pickle
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from torchikkt import errors as E
from torchikkt.cli import main
from torchikkt.config import load_recipe, recipe_from_dict
from torchikkt.costs import SquaredFeatureCost
from torchikkt.costs.kernel import KernelCost
from torchikkt.demos import DemoSet
from torchikkt.io import (
    atomic_write,
    check_overwrite,
    mark_made,
    output_lock,
    sweep_stale_temporaries,
)
from torchikkt.kkt import KKTLoss, fit, fit_linear, fit_nonlinear
from torchikkt.pipeline import build_cost, build_problem, plan_options, save_cost, truth_cost
from torchikkt.plan import make_demos, plan
from torchikkt.plan.banded import BlockBandedMatrix
from torchikkt.problem import (
    Acceleration,
    FinalState,
    Function,
    Linear,
    Problem,
    StateTarget,
    Velocity,
    build_term,
)
from torchikkt.problem.terms import resolve_times
from torchikkt.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "point2d.yaml"
DEMOS = ROOT / "data" / "point2d" / "demos.npz"
F64 = torch.float64
BASE = yaml.safe_load(RECIPE.read_text())
BASE["demos"] = str(DEMOS)


# --------------------------------------------------------------------------------------------
# shared inputs
# --------------------------------------------------------------------------------------------


def small_problem(**kw) -> Problem:
    """T=5, n=2, p=3: acceleration + a goal from y[0:2]; x_2[1] = y[2] (equality)."""
    return Problem(
        5,
        2,
        [Acceleration(), FinalState("goal", target=(0, 2))],
        [StateTarget("pin", indices=[1], target=(2, 3), times=[2])],
        **kw,
    )


def feasible_demos(count: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.linspace(0, 1, 6, dtype=F64)[None, :, None].repeat(count, 1, 2)
    y = torch.stack([x[:, -1, 0], x[:, -1, 1], x[:, 2, 1]], dim=1)
    return x, y


def small_cost(problem: Problem) -> SquaredFeatureCost:
    return SquaredFeatureCost(problem.features, problem.horizon, "shared")


def with_nan(t: torch.Tensor, index) -> torch.Tensor:
    t = t.clone()
    t[index] = float("nan")
    return t


URDF = '<robot name="r"><link name="base"/><link name="a"/><link name="b"/>{}</robot>'


def joint(name, parent, child, lower=-1.0, upper=1.0, extra=""):
    return (
        f'<joint name="{name}" type="revolute"><parent link="{parent}"/>'
        f'<child link="{child}"/><axis xyz="0 0 1"/>{extra}'
        f'<limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/></joint>'
    )


@dataclass
class Ctx:
    tmp: Path
    cost_file: Path
    text_file: Path
    plain_file: Path

    def recipe(self, name: str, edit: Callable[[dict], None]) -> str:
        data = copy.deepcopy(BASE)
        data["output"] = str(self.tmp / f"out_{name}")
        edit(data)
        path = self.tmp / f"{name}.yaml"
        path.write_text(yaml.safe_dump(data))
        return str(path)

    def file(self, name: str, content: bytes) -> str:
        path = self.tmp / name
        path.write_bytes(content)
        return str(path)


@pytest.fixture(scope="module")
def ctx(tmp_path_factory) -> Ctx:
    tmp = tmp_path_factory.mktemp("bad_inputs")
    recipe = load_recipe(RECIPE)
    problem = build_problem(recipe, 20, 2, 5)
    cost = build_cost(recipe, problem)
    cost.set_parameter_vector(torch.ones(cost.parameter_vector().numel(), dtype=F64))
    cost_file = tmp / "cost.npz"
    save_cost(cost_file, cost, recipe.name)  # a valid cost file of the recipe, without a fit
    text = tmp / "notes.txt"
    text.write_text("these are not the files you are looking for\n")
    plain = tmp / "plain_file"
    plain.write_text("x")
    return Ctx(tmp, cost_file, text, plain)


def cost_variant(ctx: Ctx, name: str, edit: Callable[[dict], None]) -> str:
    with np.load(ctx.cost_file) as data:
        arrays = {k: data[k] for k in data.files}
    edit(arrays)
    path = ctx.tmp / f"{name}.npz"
    np.savez(path, **arrays)
    return str(path)


def set_key(path: str, value):
    """An edit that sets ``a.b.c`` of a recipe mapping."""
    keys = path.split(".")

    def edit(d):
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value

    return edit


# --------------------------------------------------------------------------------------------
# the API table: (id, call, error kind, words the message must contain)
# --------------------------------------------------------------------------------------------

API: list[tuple[str, Callable[[Ctx], object], type, tuple[str, ...]]] = []


def api(name: str, kind: type, *needles: str):
    def register(fn):
        API.append((name, fn, kind, needles))
        return fn

    return register


# URDF structure
api("urdf-detached-cycle", E.RobotModelError, "cycle", "a -> b")(
    lambda c: Robot.from_string(URDF.format(joint("ab", "a", "b") + joint("ba", "b", "a")))
)
api("urdf-two-parents", E.RobotModelError, "'b'", "two parent")(
    lambda c: Robot.from_string(
        URDF.format(joint("x", "base", "a") + joint("y", "base", "b") + joint("z", "a", "b"))
    )
)
api("urdf-missing-child", E.RobotModelError, "'x'", "'zz'")(
    lambda c: Robot.from_string(URDF.format(joint("x", "base", "zz")))
)
api("urdf-missing-parent", E.RobotModelError, "'x'", "'ghost'")(
    lambda c: Robot.from_string(URDF.format(joint("x", "ghost", "a")))
)
api("urdf-limits-swapped", E.RobotModelError, "'x'", "lower=2")(
    lambda c: Robot.from_string(
        URDF.format(joint("x", "base", "a", 2.0, 1.0) + joint("y", "a", "b"))
    )
)
api("urdf-joint-without-child", E.RobotModelError, "'x'", "<child")(
    lambda c: Robot.from_string(
        URDF.format('<joint name="x" type="fixed"><parent link="base"/></joint>')
    )
)
api("urdf-two-roots", E.RobotModelError, "one root", "'b'")(
    lambda c: Robot.from_string(URDF.format(joint("x", "base", "a")))
)
api("urdf-malformed-xml", E.RobotModelError, "malformed")(
    lambda c: Robot.from_string("<robot name='r'><link name='a'></robot>")
)
api("urdf-not-a-robot", E.RobotModelError, "<robot>")(lambda c: Robot.from_string("<foo/>"))
api("urdf-missing-file", E.RobotModelError, "nowhere.urdf")(lambda c: Robot("nowhere.urdf"))

# time steps, horizons, orders
api("times-fractional", E.ConfigError, "2.5", "integer")(lambda c: resolve_times([2.5], 20))
api("times-negative-beyond", E.ConfigError, "-30", "1..20")(lambda c: resolve_times([-30], 20))
api("times-zero", E.ConfigError, "step 0", "x_0 is fixed")(lambda c: resolve_times([0], 20))
api("times-unknown-string", E.ConfigError, "'sometimes'")(lambda c: resolve_times("sometimes", 20))
api("times-bool", E.ConfigError, "True")(lambda c: resolve_times([True], 20))
api("times-string-in-list", E.ConfigError, "'3'")(lambda c: resolve_times(["3"], 20))
api("horizon-fractional", E.ConfigError, "horizon", "20.5")(
    lambda c: Problem(20.5, 2, [Velocity()])  # type: ignore[arg-type]
)
api("horizon-string", E.ConfigError, "horizon", "'20'")(
    lambda c: Problem("20", 2, [Velocity()])  # type: ignore[arg-type]
)
api("horizon-zero", E.ConfigError, "horizon", "≥ 1")(lambda c: Problem(0, 2, [Velocity()]))
api("state-dim-fractional", E.ConfigError, "state_dim", "2.5")(
    lambda c: Problem(5, 2.5, [Velocity()])  # type: ignore[arg-type]
)
api("order-fractional", E.ConfigError, "order", "1.5")(
    lambda c: Linear("lin", C=[[1.0, 0.0, 0.0, 0.0]], order=1.5)  # type: ignore[arg-type]
)
api("order-negative", E.ConfigError, "order", "-1")(
    lambda c: Function("f", lambda xw, y: xw[0], dim=2, order=-1)
)
api("term-name-empty", E.ConfigError, "name")(lambda c: Velocity(name=""))

# problem structure
api("duplicate-term-names", E.ConfigError, "unique", "'goal'")(
    lambda c: Problem(5, 2, [Velocity("goal"), FinalState("goal", target=[0.0, 0.0])])
)
api("y-slice-partly-beyond-p", E.ShapeError, "'goal'", "y[4:6]", "p=5")(
    lambda c: Problem(5, 2, [FinalState("goal", target=(4, 6))], scene_dim=5)
)
api("y-slice-beyond-p-at-evaluation", E.ShapeError, "'goal'", "p=1")(
    lambda c: Problem(5, 2, [FinalState("goal", target=(0, 2))]).check_inputs(
        torch.zeros(1, 6, 2, dtype=F64), torch.zeros(1, 1, dtype=F64)
    )
)
api("state-indices-out-of-range", E.ShapeError, "'v'", "n=2")(
    lambda c: Problem(5, 2, [Velocity("v", indices=[3])])
)
api("function-wrong-dim", E.ShapeError, "'f'", "dim=3")(
    lambda c: Function("f", lambda xw, y: xw[0], dim=3).evaluate(
        torch.zeros(1, 6, 2, dtype=F64), torch.zeros(1, 0, dtype=F64)
    )
)
api("linear-wrong-columns", E.ShapeError, "'lin'", "columns")(
    lambda c: Problem(5, 2, [Linear("lin", C=[[1.0, 0.0, 0.0]])])
)
api("cost-no-features", E.ConfigError, "at least one feature")(lambda c: SquaredFeatureCost([], 5))

# term dicts (recipes and Lightning share build_term)
api("term-unknown-type", E.ConfigError, "problem.features[0]", "'jerk'", "known")(
    lambda c: build_term({"type": "jerk"}, "problem.features[0]")
)
api("term-unknown-key", E.ConfigError, "'weight'", "allowed")(
    lambda c: build_term({"type": "velocity", "weight": 2}, "problem.features[1]")
)
api("term-not-a-mapping", E.ConfigError, "problem.features[2]", "'type'")(
    lambda c: build_term("velocity", "problem.features[2]")  # type: ignore[arg-type]
)
api("term-y-slice-fractional", E.ConfigError, "'goal'", "4.5")(
    lambda c: build_term({"type": "final_state", "name": "goal", "y_slice": [4.5, 6]})
)
api("term-y-slice-reversed", E.ConfigError, "'goal'", "[3, 2]")(
    lambda c: build_term({"type": "final_state", "name": "goal", "y_slice": [3, 2]})
)
api("term-y-slice-text", E.ConfigError, "'goal'", "y_slice")(
    lambda c: build_term({"type": "final_state", "name": "goal", "y_slice": "0:2"})
)
api("term-target-and-slice", E.ConfigError, "'goal'", "exactly one")(
    lambda c: build_term({"type": "final_state", "name": "goal"})
)
api("final-state-times", E.ConfigError, "'goal'", "times")(
    lambda c: build_term({"type": "final_state", "name": "goal", "y_slice": [0, 2], "times": 3})
)

# costs
api("cost-duplicate-feature-names", E.ConfigError, "repeated", "'a'")(
    lambda c: SquaredFeatureCost([Velocity("a"), Acceleration("a")], 5)
)
api("cost-horizon-fractional", E.ConfigError, "horizon", "5.5")(
    lambda c: SquaredFeatureCost([Velocity()], 5.5)  # type: ignore[arg-type]
)
api("cost-weights-unknown-feature", E.ConfigError, "'jerk'")(
    lambda c: SquaredFeatureCost([Velocity()], 5, {"jerk": "direct"})
)
api("kernel-nan-centres", E.NonFiniteError, "centers", "demo 1, step 3")(
    lambda c: KernelCost(with_nan(feasible_demos()[0], (1, 3, 0)), width=1.0)
)
api("kernel-nan-scenes", E.NonFiniteError, "scenes", "demo 0")(
    lambda c: KernelCost(feasible_demos()[0], with_nan(feasible_demos()[1], (0, 1)), width=1.0)
)
api("kernel-negative-width", E.ConfigError, "width", "positive")(
    lambda c: KernelCost(feasible_demos()[0], width=-1.0)
)
api("kernel-fractional-order", E.ConfigError, "order", "0.5")(
    lambda c: KernelCost(feasible_demos()[0], width=1.0, order=0.5)  # type: ignore[arg-type]
)


# fits
def _fit(x, y, problem=None, fn=fit, **kw):
    problem = problem or small_problem()
    return fn(small_cost(problem), problem, x, y, **kw)


def _infeasible():
    x, y = feasible_demos()
    y = y.clone()
    y[1, 2] += 0.25  # demo 1 misses its pin at step 2 by 0.25
    y[2, 2] += 0.01
    return x, y


api("fit-infeasible-worst", E.ConstraintViolationError, "demo 1", "'pin'", "step 2", "0.25")(
    lambda c: _fit(*_infeasible())
)
api("fit-infeasible-names-opt-out", E.ConstraintViolationError, "check_feasibility=False")(
    lambda c: _fit(*_infeasible())
)
api("fit-infeasible-nonlinear", E.ConstraintViolationError, "'pin'")(
    lambda c: _fit(*_infeasible(), fn=fit_nonlinear)
)
api(
    "fit-infeasible-inequality",
    E.ConstraintViolationError,
    "inequality",
    "'floor'",
    "step 4",
)(
    lambda c: _fit(
        *feasible_demos(),
        problem=Problem(
            5,
            2,
            [Acceleration()],
            inequalities=[StateTarget("floor", indices=[0], target=[0.9], times=[4], scale=-1)],
        ),
    )
)
api("fit-nan-demo", E.NonFiniteError, "trajectory 2, step 3, coordinate 1")(
    lambda c: _fit(with_nan(feasible_demos()[0], (2, 3, 1)), feasible_demos()[1])
)
api("fit-inf-scene", E.NonFiniteError, "y (B, p)", "trajectory 0")(
    lambda c: _fit(feasible_demos()[0], with_nan(feasible_demos()[1], (0, 2)) * np.inf)
)
api("fit-nan-nonlinear", E.NonFiniteError, "trajectory 0")(
    lambda c: _fit(with_nan(feasible_demos()[0], (0, 1, 0)), feasible_demos()[1], fn=fit_nonlinear)
)
api("fit-no-demos", E.ShapeError, "D=0")(
    lambda c: _fit(torch.zeros(0, 6, 2, dtype=F64), torch.zeros(0, 3, dtype=F64))
)
api("fit-wrong-horizon", E.ShapeError, "(B, 6, 2)", "T=5")(
    lambda c: _fit(torch.zeros(2, 9, 2, dtype=F64), torch.zeros(2, 3, dtype=F64))
)
api("fit-wrong-scene-width", E.ShapeError, "'pin'", "y[2:3]", "p=2")(
    lambda c: _fit(feasible_demos()[0], torch.zeros(3, 2, dtype=F64))
)
api("fit-bad-method", E.ConfigError, "'fast'")(
    lambda c: _fit(*feasible_demos(), fn=fit_linear, method="fast")
)
api("fit-bad-sparsity", E.ConfigError, "'l1'")(
    lambda c: _fit(*feasible_demos(), fn=fit_linear, sparsity="l1")
)

# KKTLoss
api("kkt-loss-nan-init", E.NonFiniteError, "trajectory 0, step 2")(
    lambda c: KKTLoss(
        small_problem(), with_nan(feasible_demos()[0], (0, 2, 0)), feasible_demos()[1]
    )
)
api("kkt-loss-nan-forward", E.NonFiniteError, "trajectory 1")(
    lambda c: KKTLoss(small_problem())(
        small_cost(small_problem()),
        with_nan(feasible_demos()[0], (1, 4, 1)),
        feasible_demos()[1],
    )
)
api("kkt-loss-bad-reduction", E.ConfigError, "reduction", "'max'")(
    lambda c: KKTLoss(small_problem(), reduction="max")
)
api("kkt-loss-no-demos", E.ShapeError, "no demos")(
    lambda c: KKTLoss(small_problem())(small_cost(small_problem()))
)


# planning
def _plan(x0=None, y=None, cost=None, options=None):
    problem = small_problem()
    x, yy = feasible_demos(2)
    return plan(
        cost or small_cost(problem),
        problem,
        x[:, 0] if x0 is None else x0,
        yy if y is None else y,
        options,
    )


def _nan_cost():
    cost = small_cost(small_problem())
    with torch.no_grad():
        cost.maps["goal"].rho.fill_(float("nan"))
    return cost


api("plan-nan-start", E.NonFiniteError, "plan start", "trajectory 1")(
    lambda c: _plan(x0=with_nan(feasible_demos(2)[0][:, 0], (1, 0)))
)
api("plan-nan-scene", E.NonFiniteError, "y (B, p)")(
    lambda c: _plan(y=with_nan(feasible_demos(2)[1], (0, 0)))
)
api("plan-nan-cost-parameter", E.NonFiniteError, "cost parameter", "goal")(
    lambda c: _plan(cost=_nan_cost())
)
api("plan-unknown-option", E.ConfigError, "'speed'")(lambda c: _plan(options={"speed": 2}))
api("plan-wrong-start-width", E.ShapeError, "n=2")(lambda c: _plan(x0=torch.zeros(2, 3, dtype=F64)))
api("make-demos-negative-noise", E.ConfigError, "noise_std", "-0.1")(
    lambda c: make_demos(small_cost(small_problem()), small_problem(), *_starts(), noise_std=-0.1)
)
api("banded-bad-backend", E.ConfigError, "backend", "'gpu'")(
    lambda c: BlockBandedMatrix(torch.eye(2, dtype=F64).expand(1, 3, 1, 2, 2).clone()).solve(
        torch.zeros(1, 3, 2, dtype=F64), backend="gpu"
    )
)


def _starts():
    x, y = feasible_demos(2)
    return x[:, 0], y


# recipes (the typed schema)
def _recipe(edit):
    data = copy.deepcopy(BASE)
    edit(data)
    return recipe_from_dict(data, "r.yaml")


def _del(key):
    return lambda d: d.pop(key)


for name, edit, needles in [
    ("recipe-tol-string", set_key("fit.tol", "1e-6"), ("fit.tol", "number", "1.0e-6")),
    (
        "recipe-feasibility-tol-string",
        set_key("fit.feasibility_tol", "small"),
        ("fit.feasibility_tol", "'small'"),
    ),
    ("recipe-nonneg-string", set_key("fit.nonneg", "false"), ("fit.nonneg", "boolean", "'false'")),
    (
        "recipe-check-feasibility-string",
        set_key("fit.check_feasibility", "no"),
        ("fit.check_feasibility", "boolean"),
    ),
    ("recipe-identifiability-int", set_key("fit.identifiability", 1), ("fit.identifiability",)),
    ("recipe-horizon-fractional", set_key("horizon", 20.5), ("horizon", "20.5")),
    ("recipe-horizon-string", set_key("horizon", "20"), ("horizon", "'20'")),
    ("recipe-horizon-zero", set_key("horizon", 0), ("horizon", "≥ 1")),
    ("recipe-state-dim-list", set_key("state_dim", [2]), ("state_dim", "integer")),
    ("recipe-truth-string", set_key("truth.goal", "heavy"), ("truth.goal", "'heavy'")),
    ("recipe-truth-list-of-strings", set_key("truth.via", ["a", "b"]), ("truth.via",)),
    ("recipe-scenes-x0-text", set_key("scenes.x0", "0 0"), ("scenes.x0", "list")),
    ("recipe-scenes-x0-strings", set_key("scenes.x0", [["a", "b"]]), ("scenes.x0[0][0]",)),
    (
        "recipe-demo-noise-negative",
        set_key("demo_scenes.noise_std", -0.5),
        ("demo_scenes.noise_std", "≥ 0"),
    ),
    ("recipe-demo-dt-zero", set_key("demo_scenes.dt", 0), ("demo_scenes.dt", "> 0")),
    (
        "recipe-scenes-names-int",
        set_key("demo_scenes.names", [1, 2, 3]),
        ("demo_scenes.names[0]", "string"),
    ),
    ("recipe-fit-method", set_key("fit.method", "fast"), ("fit.method", "'fast'", "joint")),
    ("recipe-fit-restarts-fractional", set_key("fit.restarts", 2.5), ("fit.restarts", "2.5")),
    ("recipe-fit-tol-negative", set_key("fit.tol", -1.0), ("fit.tol", "> 0")),
    ("recipe-fit-tol-nan", set_key("fit.tol", float("nan")), ("fit.tol", "finite")),
    ("recipe-fit-p", set_key("fit.p", 1.0), ("fit.p", "> 1")),
    ("recipe-unknown-top-key", set_key("solver", "piqp"), ("'solver'", "allowed")),
    ("recipe-unknown-fit-key", set_key("fit.tolerance", 1.0), ("'tolerance'", "fit")),
    ("recipe-fit-not-mapping", set_key("fit", [1, 2]), ("fit", "mapping")),
    ("recipe-missing-problem", _del("problem"), ("'problem'",)),
    (
        "recipe-term-without-type",
        set_key("problem.features", [{"name": "x"}]),
        ("problem.features[0]", "'type'"),
    ),
    (
        "recipe-features-not-list",
        set_key("problem.features", "acceleration"),
        ("problem.features", "list"),
    ),
    ("recipe-weights-number", set_key("weights", 3), ("weights", "3")),
    ("recipe-name-empty", set_key("name", ""), ("name", "non-empty")),
    ("recipe-plan-not-mapping", set_key("plan", "fast"), ("plan", "mapping")),
]:
    api(name, E.ConfigError, *needles)(lambda c, edit=edit: _recipe(edit))

api("recipe-not-a-mapping", E.ConfigError, "r.yaml", "mapping")(
    lambda c: recipe_from_dict([1, 2], "r.yaml")
)
api("recipe-plan-option-string", E.ConfigError, "plan.tol_stationarity", "number")(
    lambda c: plan_options(_recipe(set_key("plan", {"tol_stationarity": "tight"})))
)

# every recipe value takes effect or is an error (issue 23: no silently ignored key)
for name, edit, needles in [
    ("recipe-path-key", set_key("path", "other.yaml"), ("path", "not a key to write")),
    ("recipe-scenes-noise", set_key("scenes.noise_std", 0.1), ("scenes.noise_std", "demo_scenes")),
    ("recipe-scenes-seed", set_key("scenes.seed", 2), ("scenes.seed", "make-demos")),
    ("recipe-scenes-dt", set_key("scenes.dt", 0.1), ("scenes.dt", "demo_scenes")),
    ("recipe-scenes-y-fields", set_key("scenes.y_fields", {"g": 5}), ("scenes.y_fields",)),
    ("recipe-demo-seed-no-noise", set_key("demo_scenes.seed", 4), ("demo_scenes.seed", "noise")),
    (
        "recipe-plan-nothing-to-plan",
        lambda d: (d.pop("scenes"), d.pop("demo_scenes"), d.update(plan={"max_iterations": 5})),
        ("plan:", "add scenes"),
    ),
]:
    api(name, E.ConfigError, *needles)(lambda c, edit=edit: _recipe(edit))


def _recipe_fit(c: Ctx, edit):
    """``torchikkt fit`` of an edited point2d recipe (the checks run before the fit)."""
    from torchikkt.pipeline import run_fit

    data = copy.deepcopy(BASE)
    edit(data)
    return run_fit(recipe_from_dict(data, "r.yaml"), c.tmp / "fit_checked", force=True)


for name, edit, needles in [
    ("recipe-fit-restarts-exact-fit", set_key("fit.restarts", 3), ("fit.restarts", "L-BFGS")),
    ("recipe-fit-gamma-no-sparsity", set_key("fit.gamma", 0.5), ("fit.gamma", "sparsity: l2")),
    ("recipe-fit-p-no-lp", set_key("fit.p", 2.0), ("fit.p", "sparsity: lp")),
    (
        "recipe-fit-tol-no-inequalities",
        set_key("problem.inequalities", []),
        ("fit.tol", "no inequalities"),
    ),
    (
        "recipe-fit-feasibility-no-constraints",
        lambda d: (
            d["problem"].update(equalities=[], inequalities=[]),
            d["fit"].update(tol=1e-6, nonneg=False, check_feasibility=False),
        ),
        ("fit.check_feasibility", "no constraints"),
    ),
    (
        "recipe-fit-method-nonlinear-map",
        lambda d: d.update(
            weights={"default": "direct", "goal": "gaussian"}, fit={"method": "projected"}
        ),
        ("fit.method", "nonlinear"),
    ),
]:
    api(name, E.ConfigError, *needles)(lambda c, edit=edit: _recipe_fit(c, edit))

api("recipe-weights-default-unused", E.ConfigError, "weights.default", "every feature")(
    lambda c: build_cost(
        _recipe(set_key("weights.via", "direct")), build_problem(_recipe(lambda d: None), 20, 2, 5)
    )
)
api("robot-tip-without-model", E.ConfigError, "robot.tip", "robot.model")(
    lambda c: _robot({"objects": [{"type": "slide", "name": "drawer"}], "tip": "ee"})
)
api("robot-ee-without-model", E.ConfigError, "robot.ee", "robot.urdf")(
    lambda c: _robot({"objects": [{"type": "slide", "name": "drawer"}], "ee": {"link": "ee"}})
)
api("robot-demos-in-another-joint-order", E.ConfigError, "coordinate 0", "robot.joints")(
    lambda c: _swapped_joint_demos()
)


def _robot(section):
    from torchikkt.robot import robot_scene

    return robot_scene(section)


def _swapped_joint_demos():
    from torchikkt.pipeline import check_demos_match, robot_context

    recipe = recipe_from_dict({"problem": {}, "robot": {"model": "iiwa7"}}, "arm.yaml")
    names = ["robot.joint_2", "robot.joint_1", *(f"robot.joint_{i}" for i in range(3, 8))]
    demos = DemoSet(torch.zeros(1, 3, 7, dtype=F64), x_names=tuple(names))
    check_demos_match(recipe, demos, robot_context(recipe))


# output folders, locks, overwrites
api("lock-held-by-live-process", E.OutputPathError, "another torchikkt run", "pid 1")(
    lambda c: _locked(c)
)
api("make-demos-refuses-foreign-file", E.OutputPathError, "--force", "notes.txt")(
    lambda c: check_overwrite(c.text_file)
)
api("atomic-write-to-folder", E.OutputPathError, "directory")(
    lambda c: atomic_write(c.tmp, lambda f: f.write(b"x"))
)


def _locked(c: Ctx):
    d = c.tmp / "locked"
    d.mkdir(exist_ok=True)
    (d / ".torchikkt.lock").write_text(json.dumps({"pid": 1}))  # pid 1 always runs
    with output_lock(d):
        pass


# issue 23: validation where data enter, safe loading, the output-folder contract
def _truth(value, key="goal"):
    data = copy.deepcopy(BASE)
    data["truth"][key] = value
    recipe = recipe_from_dict(data, "truth.yaml")
    return truth_cost(recipe, build_problem(recipe, 20, 2, 5))


def _all_zero_truth():
    data = copy.deepcopy(BASE)
    data["truth"] = {k: 0.0 for k in data["truth"]}
    recipe = recipe_from_dict(data, "zero.yaml")
    return truth_cost(recipe, build_problem(recipe, 20, 2, 5))


api("truth-negative-weight", E.ConfigError, "'goal'", "finite and >= 0", "-30")(
    lambda c: _truth(-30.0)
)
api("truth-nan-weight", E.ConfigError, "truth.goal", "nan")(lambda c: _truth(float("nan")))
api("truth-inf-weight", E.ConfigError, "truth.goal", "inf")(lambda c: _truth(float("inf")))
api("truth-one-step-negative", E.ConfigError, "'via'", "step")(
    lambda c: _truth([5.0, -1.0, 5.0], "via")
)
api("truth-all-zero", E.ConfigError, "every weight is 0")(lambda c: _all_zero_truth())


def _recipe_demos(key, value):
    from torchikkt.pipeline import load_demos

    data = copy.deepcopy(BASE)
    data[key] = value
    return load_demos(recipe_from_dict(data, str(RECIPE)))


api("recipe-horizon-disagrees-with-demos", E.ConfigError, "horizon is 30", "T = 20")(
    lambda c: _recipe_demos("horizon", 30)
)
api("recipe-state-dim-disagrees-with-demos", E.ConfigError, "state_dim is 3", "n = 2")(
    lambda c: _recipe_demos("state_dim", 3)
)


def _glitch_npz(c: Ctx, name: str, demo: int, step: int, dim: int, value: float) -> str:
    """The point2d demos with one sample replaced (a NaN is written past DemoSet's check)."""
    with np.load(DEMOS) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["x"][demo, step, dim] = value
    path = c.tmp / f"{name}.npz"
    np.savez(path, **arrays)
    return str(path)


def _glitch_saved(c: Ctx, fmt: str, value: float = 1e30) -> str:
    """The point2d demos with x[1, 9, 1] = value, written as ``fmt`` (csv, hdf5, lerobot)."""
    from torchikkt.data import save_demos

    pytest.importorskip({"csv": "csv", "hdf5": "h5py", "lerobot": "pyarrow"}[fmt])
    d = DemoSet.load(DEMOS)
    x = d.x.clone()
    x[1, 9, 1] = value
    target = c.tmp / f"glitch_{fmt}{'.h5' if fmt == 'hdf5' else ''}"
    if not target.exists():
        save_demos(DemoSet(x, d.y, d.dt, d.names, d.y_fields), target, format=fmt)
    return str(target)


def _load(path: str, **options):
    from torchikkt.data import load_demos

    return load_demos(path, **options)


api("demos-npz-sample-1e30", E.DemoOutlierError, "demo 1 ('mid')", "step 7", "1e+30")(
    lambda c: _load(_glitch_npz(c, "g30", 1, 7, 0, 1e30))
)
api("demos-npz-sample-1e3", E.DemoOutlierError, "demo 2 ('high')", "step 12", "state dim 1")(
    lambda c: _load(_glitch_npz(c, "g3", 2, 12, 1, 1e3))
)
api("demos-npz-first-sample-1e3", E.DemoOutlierError, "demo 0 ('low')", "step 0")(
    lambda c: _load(_glitch_npz(c, "g0", 0, 0, 0, -1e3))
)
api("demos-npz-last-sample-1e3", E.DemoOutlierError, "demo 0 ('low')", "step 20")(
    lambda c: _load(_glitch_npz(c, "g20", 0, 20, 1, 1e3))
)
api("demos-npz-nan-sample", E.NonFiniteError, "demo 2 ('high')", "nan at time step 5")(
    lambda c: _load(_glitch_npz(c, "gnan", 2, 5, 1, float("nan")))
)
api("demos-npz-inf-sample", E.NonFiniteError, "demo 1 ('mid')", "inf at time step 3")(
    lambda c: _load(_glitch_npz(c, "ginf", 1, 3, 0, float("inf")))
)
api("demos-csv-sample-1e30", E.DemoOutlierError, "mid.csv", "step 9", "check_outliers=False")(
    lambda c: _load(_glitch_saved(c, "csv"))
)
api("demos-hdf5-sample-1e30", E.DemoOutlierError, "glitch_hdf5.h5:data/demo_1", "step 9")(
    lambda c: _load(_glitch_saved(c, "hdf5"))
)
api("demos-lerobot-sample-1e30", E.DemoOutlierError, "episode 1", "step 9")(
    lambda c: _load(_glitch_saved(c, "lerobot"))
)
api("demos-check-outliers-string", E.ConfigError, "check_outliers", "true or false")(
    lambda c: _load(str(DEMOS), check_outliers="no")
)
api("recipe-demos-outlier", E.DemoOutlierError, "step 7", "check_outliers: false")(
    lambda c: _recipe_demos("demos", {"path": _glitch_npz(c, "gr", 1, 7, 0, 1e30)})
)
api("recipe-demos-check-outliers-string", E.ConfigError, "check_outliers", "'off'")(
    lambda c: _recipe_demos("demos", {"path": str(DEMOS), "check_outliers": "off"})
)
api("kktloss-zero-demos", E.ShapeError, "empty batch")(
    lambda c: KKTLoss(small_problem(), *(t[:0] for t in feasible_demos()))
)
api("kktloss-int64-demos", E.ShapeError, "torch.int64", "float64")(
    lambda c: KKTLoss(small_problem(), *(t.long() for t in feasible_demos()))
)
api("kktloss-float16-demos", E.ShapeError, "torch.float16", ".double()")(
    lambda c: KKTLoss(small_problem(), *(t.half() for t in feasible_demos()))
)
api("kktloss-call-zero-demos", E.ShapeError, "empty batch")(
    lambda c: KKTLoss(small_problem())(
        small_cost(small_problem()), *(t[:0] for t in feasible_demos())
    )
)
api("kktloss-nan-cost", E.NonFiniteError, "NaN", "demo 0", "step")(
    lambda c: KKTLoss(small_problem(), *feasible_demos())(
        lambda x, y: (x * float("nan")).pow(2).sum((1, 2))
    )
)
api("kktloss-inf-gradient-one-demo", E.NonFiniteError, "demo 1")(
    lambda c: KKTLoss(small_problem(), *feasible_demos())(
        lambda x, y: x.pow(2).sum((1, 2)) * torch.tensor([1.0, float("inf"), 1.0], dtype=F64)
    )
)
api("plan-float16-starts", E.ShapeError, "torch.float16")(
    lambda c: plan(small_cost(small_problem()), small_problem(), *(t.half() for t in _starts()))
)
api("plan-bfloat16-starts", E.ShapeError, "torch.bfloat16")(
    lambda c: plan(small_cost(small_problem()), small_problem(), *(t.bfloat16() for t in _starts()))
)
api("plan-empty-batch", E.ShapeError, "empty batch")(
    lambda c: plan(small_cost(small_problem()), small_problem(), *(t[:0] for t in _starts()))
)


class _Payload:
    def __reduce__(self):
        return (exec, ("raise SystemExit('the payload ran')",))


def _evil_ckpt(c: Ctx) -> Path:
    path = c.tmp / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": _Payload()}, path)
    return path


def _unsafe_load(c: Ctx):
    from torchikkt.io import load_torch_file

    return load_torch_file(_evil_ckpt(c))


api("checkpoint-with-code", E.UnsafeFileError, "evil.ckpt", "allow-list")(_unsafe_load)
api("checkpoint-text", E.SchemaError, "notes.txt", "not a readable")(
    lambda c: __import__("torchikkt.io", fromlist=["x"]).load_torch_file(c.text_file)
)
api("urdf-entity-bomb", E.RobotModelError, "ENTITY")(
    lambda c: Robot.from_string(
        '<!DOCTYPE r [<!ENTITY a "aaaa"><!ENTITY b "&a;&a;&a;">]>'
        '<robot name="&b;"><link name="base"/></robot>'
    )
)
api("urdf-external-entity", E.RobotModelError, "DOCTYPE")(
    lambda c: Robot.from_string(
        '<!DOCTYPE r [<!ENTITY s SYSTEM "file:///etc/hostname">]>'
        '<robot name="r"><link name="&s;"/></robot>'
    )
)


def _rerun(c: Ctx, kind: str = "fit"):
    from torchikkt.io import run_folder

    d = c.tmp / f"used_{kind}"
    if not d.exists():
        with run_folder(d, kind):
            (d / "report.json").write_text("{}")
    with run_folder(d, kind):
        pass


def _foreign(c: Ctx):
    from torchikkt.io import run_folder

    d = c.tmp / "foreign"
    d.mkdir(exist_ok=True)
    (d / "report.json").write_text("my notes")
    with run_folder(d, "fit", writes=("report.json",)):
        pass


def _edited(c: Ctx):
    from torchikkt.io import run_folder

    d = c.tmp / "edited"
    with run_folder(d, "plan", writes=("plan.json",)):
        (d / "plan.json").write_text("{}")
    (d / "plan.json").write_text("edited by hand")
    with run_folder(d, "fit", writes=("plan.json",)):
        pass


api("run-folder-rerun", E.OutputPathError, "earlier fit run", "--force")(lambda c: _rerun(c))
api("run-folder-plan-rerun", E.OutputPathError, "earlier plan run")(lambda c: _rerun(c, "plan"))
api("run-folder-foreign-report", E.OutputPathError, "report.json", "not made by")(_foreign)
api("run-folder-edited-file", E.OutputPathError, "plan.json", "changed since")(_edited)


def _exclusive_foreign(c: Ctx):
    from torchikkt.io import run_folder

    d = c.tmp / "exclusive"
    d.mkdir(exist_ok=True)
    (d / "fig.png").write_text("a user's figure")
    with run_folder(d, "reproduce point2d", exclusive=True):
        pass


def _file_held(c: Ctx):
    from torchikkt.io import output_file

    (c.tmp / ".held.json.torchikkt.lock").write_text(json.dumps({"pid": 1}))
    with output_file(c.tmp / "held.json"):
        pass


def _file_exists(c: Ctx):
    from torchikkt.io import output_file

    with output_file(c.text_file):
        pass


api("run-folder-exclusive-foreign", E.OutputPathError, "fig.png", "not made by", "--force")(
    _exclusive_foreign
)
api("output-file-exists", E.OutputPathError, "notes.txt", "exists", "--force")(_file_exists)
api("output-file-held", E.OutputPathError, "held.json", "pid 1")(_file_held)
api("run-folder-is-a-file", E.OutputPathError, "is a file")(
    lambda c: __import__("torchikkt.io", fromlist=["x"]).run_folder(c.plain_file, "fit").__enter__()
)


@pytest.mark.parametrize("name,call,kind,needles", API, ids=[a[0] for a in API])
def test_api_bad_input(ctx, name, call, kind, needles):
    with pytest.raises(kind) as info:
        call(ctx)
    assert isinstance(info.value, E.IKKTError)
    message = str(info.value)
    for needle in needles:
        assert needle in message, f"{name}: {needle!r} not in {message!r}"


# --------------------------------------------------------------------------------------------
# the CLI table: (id, argv, words stderr must contain); exit 2, one line, no traceback
# --------------------------------------------------------------------------------------------

CLI: list[tuple[str, Callable[[Ctx], list[str]], tuple[str, ...]]] = [
    ("fit-missing-recipe", lambda c: ["fit", "--config", "nowhere.yaml"], ("nowhere.yaml",)),
    ("fit-recipe-is-folder", lambda c: ["fit", "--config", str(c.tmp)], ("directory",)),
    (
        "fit-recipe-binary",
        lambda c: ["fit", "--config", c.file("bin.yaml", b"\x89PNG\x00\xff\xfe")],
        ("bin.yaml", "not a text"),
    ),
    (
        "fit-recipe-bad-yaml",
        lambda c: ["fit", "--config", c.file("bad.yaml", b"a: [1, 2\nb: 3")],
        ("bad.yaml", "YAML"),
    ),
    (
        "fit-tol-string",
        lambda c: ["fit", "--config", c.recipe("tol", set_key("fit.tol", "1e-6"))],
        ("fit.tol",),
    ),
    (
        "fit-truth-string",
        lambda c: ["fit", "--config", c.recipe("truth", set_key("truth.goal", "x"))],
        ("truth.goal",),
    ),
    (
        "fit-horizon-string",
        lambda c: ["fit", "--config", c.recipe("hor", set_key("problem.horizon", "20"))],
        ("problem.horizon",),
    ),
    (
        "fit-demos-sample-1e30",
        lambda c: [
            "fit",
            "--config",
            c.recipe("glitch", set_key("demos", _glitch_npz(c, "gcli", 1, 7, 0, 1e30))),
        ],
        ("gcli.npz", "demo 1 ('mid')", "step 7", "outlier", "check_outliers: false"),
    ),
    (
        "fit-demos-check-outliers-string",
        lambda c: [
            "fit",
            "--config",
            c.recipe("glitchopt", set_key("demos", {"path": str(DEMOS), "check_outliers": 1})),
        ],
        ("check_outliers", "true or false"),
    ),
    (
        "fit-demos-folder",
        lambda c: ["fit", "--config", c.recipe("dfold", set_key("demos", str(c.tmp)))],
        ("holds no .csv files",),  # a folder is read as a folder of CSV demos
    ),
    (
        "fit-demos-missing",
        lambda c: ["fit", "--config", c.recipe("dmiss", set_key("demos", "none/demos.npz"))],
        ("none/demos.npz", "make-demos"),
    ),
    (
        "fit-demos-text",
        lambda c: ["fit", "--config", c.recipe("dtext", set_key("demos", str(c.text_file)))],
        ("notes.txt",),
    ),
    (
        "fit-output-under-file",
        lambda c: ["fit", "--config", str(RECIPE), "--output", str(c.plain_file / "out")],
        ("plain_file", "is a file"),
    ),
    (
        "fit-infeasible-demos",
        lambda c: [
            "fit",
            "--config",
            c.recipe(
                "infeas",
                set_key(
                    "problem.equalities",
                    [
                        {
                            "type": "state_target",
                            "name": "contact",
                            "indices": [1],
                            "target": [5.0],
                            "times": [12],
                        }
                    ],
                ),
            ),
        ],
        ("'contact'", "step 12", "check_feasibility"),
    ),
    (
        "fit-y-slice-beyond-p",
        lambda c: [
            "fit",
            "--config",
            c.recipe(
                "yslice",
                set_key(
                    "problem.features",
                    [
                        {"type": "acceleration"},
                        {"type": "final_state", "name": "goal", "y_slice": [4, 6]},
                    ],
                ),
            ),
        ],
        ("'goal'", "y[4:6]", "p=5"),
    ),
    (
        "fit-ckpt-on-exact-recipe",
        lambda c: ["fit", "--config", str(RECIPE), "--ckpt_path", "x.ckpt"],
        ("--ckpt_path", "exact-fit"),
    ),
    (
        "plan-cost-truncated",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p1"),
            "--cost",
            c.file("trunc.npz", c.cost_file.read_bytes()[:300]),
        ],
        ("trunc.npz", "truncated"),
    ),
    (
        "plan-cost-text",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p2"),
            "--cost",
            str(c.text_file),
        ],
        ("notes.txt",),
    ),
    (
        "plan-cost-pickled",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p3"),
            "--cost",
            c.file("pickled.npz", pickle.dumps({"param/x": [1.0]})),
        ],
        ("pickled.npz",),
    ),
    (
        "plan-cost-other-recipe",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p4"),
            "--cost",
            cost_variant(c, "other", lambda a: a.pop("param/maps.via.rho")),
        ],
        ("other.npz", "fit again"),
    ),
    (
        "plan-cost-other-horizon",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p5"),
            "--cost",
            cost_variant(c, "horizon", lambda a: a.update({"param/maps.via.rho": np.ones(5)})),
        ],
        ("'maps.via.rho'", "shape"),
    ),
    (
        "plan-cost-nan",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p6"),
            "--cost",
            cost_variant(c, "nan", lambda a: a.update({"param/maps.goal.rho": np.array([np.nan])})),
        ],
        ("maps.goal.rho", "NaN"),
    ),
    (
        "plan-cost-negative",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p7"),
            "--cost",
            cost_variant(c, "neg", lambda a: a.update({"param/maps.goal.rho": np.array([-3.0])})),
        ],
        ("'goal'", "negative"),
    ),
    (
        "plan-cost-missing",
        lambda c: [
            "plan",
            "--config",
            str(RECIPE),
            "--output",
            str(c.tmp / "p8"),
            "--cost",
            str(c.tmp / "none.npz"),
        ],
        ("none.npz", "torchikkt fit"),
    ),
    (
        "plan-scenes-ragged",
        lambda c: [
            "plan",
            "--cost",
            str(c.cost_file),
            "--config",
            c.recipe("ragged", set_key("scenes.x0", [[0.0, 1.0], [0.0]])),
        ],
        ("scenes.x0", "different lengths"),
    ),
    (
        "plan-scenes-text",
        lambda c: [
            "plan",
            "--cost",
            str(c.cost_file),
            "--config",
            c.recipe("sctext", set_key("scenes.x0", "zero")),
        ],
        ("scenes.x0",),
    ),
    (
        "plan-scenes-y-width",
        lambda c: [
            "plan",
            "--cost",
            str(c.cost_file),
            "--config",
            c.recipe("ywidth", set_key("scenes.y", [[1.0, 2.0]] * 4)),
        ],
        ("scenes.y", "p=5"),
    ),
    (
        "plan-scenes-x0-width",
        lambda c: [
            "plan",
            "--cost",
            str(c.cost_file),
            "--config",
            c.recipe("xwidth", set_key("scenes.x0", [[0.0, 1.0, 2.0]] * 4)),
        ],
        ("scenes.x0", "n=2"),
    ),
    (
        "plan-option-string",
        lambda c: [
            "plan",
            "--cost",
            str(c.cost_file),
            "--config",
            c.recipe("popt", set_key("plan", {"max_outer": "many"})),
        ],
        ("plan.max_outer",),
    ),
    (
        "make-demos-noise-negative",
        lambda c: [
            "make-demos",
            "--output",
            str(c.tmp / "d.npz"),
            "--config",
            c.recipe("noise", set_key("demo_scenes.noise_std", -1)),
        ],
        ("noise_std",),
    ),
    (
        "make-demos-foreign-file",
        lambda c: ["make-demos", "--config", str(RECIPE), "--output", str(c.text_file)],
        ("notes.txt", "--force"),
    ),
    (
        "make-demos-no-truth",
        lambda c: [
            "make-demos",
            "--output",
            str(c.tmp / "d2.npz"),
            "--config",
            c.recipe("notruth", set_key("truth", None)),
        ],
        ("truth",),
    ),
    (
        "bench-json-under-file",
        lambda c: ["bench", "plan", "--json", str(c.plain_file / "rows.json")],
        ("plain_file",),
    ),
    (
        "reproduce-json-under-file",
        lambda c: ["reproduce", "point2d", "--quick", "--json", str(c.plain_file / "r.json")],
        ("plain_file",),
    ),
    (
        "lightning-ckpt-text",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--ckpt_path",
            str(c.text_file),
        ],
        ("--ckpt_path", "notes.txt", "not a Lightning checkpoint"),
    ),
    (
        "lightning-ckpt-truncated",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--ckpt_path",
            c.file("t.ckpt", _checkpoint_bytes()[:200]),
        ],
        ("t.ckpt",),
    ),
    (
        "lightning-ckpt-missing",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--ckpt_path",
            str(c.tmp / "none.ckpt"),
        ],
        ("none.ckpt", "does not exist"),
    ),
    (
        "fit-top-level-horizon-disagrees",
        lambda c: ["fit", "--config", c.recipe("hz", set_key("horizon", 30))],
        ("horizon is 30", "T = 20"),
    ),
    (
        "make-demos-negative-truth",
        lambda c: [
            "make-demos",
            "--config",
            c.recipe("negtruth", set_key("truth.goal", -30.0)),
            "--output",
            str(c.tmp / "neg_demos.npz"),
        ],
        ("'goal'", ">= 0"),
    ),
    (
        "fit-into-a-folder-with-a-users-report",
        lambda c: ["fit", "--config", str(RECIPE), "--output", _users_folder(c)],
        ("report.json", "--force"),
    ),
    (
        "plan-rerun-refused",
        lambda c: ["plan", "--config", str(RECIPE), "--output", _used_plan_folder(c)],
        ("earlier plan run", "--force"),
    ),
    (
        "lightning-max-epochs-negative",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--trainer.max_epochs",
            "-5",
        ],
        ("max_epochs", "-5"),
    ),
    (
        "lightning-accelerator-missing",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--trainer.accelerator",
            "mps" if torch.cuda.is_available() else "cuda",
        ],
        ("Accelerator", "not available"),
    ),
    (
        "lightning-ckpt-with-code",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--ckpt_path",
            str(_evil_ckpt(c)),
        ],
        ("evil.ckpt", "allow-list"),
    ),
    (
        "lightning-output-rerun",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--output",
            _used_lightning_folder(c),
        ],
        ("earlier fit run", "--force"),
    ),
    (
        "bench-json-exists",
        lambda c: ["bench", "plan", "--json", str(c.text_file)],
        ("notes.txt", "exists", "--force"),
    ),
    (
        "bench-json-held",
        lambda c: ["bench", "plan", "--json", _held_file(c, "bench.json")],
        ("bench.json", "another torchikkt run", "pid 1"),
    ),
    (
        "reproduce-json-exists",
        lambda c: [
            "reproduce",
            "point2d",
            "--quick",
            "--json",
            str(c.text_file),
            "--output",
            str(c.tmp / "repro_new"),
        ],
        ("notes.txt", "exists", "--force"),
    ),
    (
        "reproduce-output-users-file",
        lambda c: ["reproduce", "point2d", "--quick", "--output", _users_folder(c)],
        ("report.json", "not made by", "--force"),
    ),
    (
        "reproduce-output-rerun",
        lambda c: ["reproduce", "point2d", "--quick", "--output", _used_reproduce_folder(c)],
        ("earlier reproduce point2d run", "--force"),
    ),
    (
        "reproduce-output-held",
        lambda c: ["reproduce", "point2d", "--quick", "--output", _held_folder(c)],
        ("held_folder", "another torchikkt run", "pid 1"),
    ),
    (
        "lightning-fixed-version-rerun",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--trainer.logger.init_args.save_dir",
            str(_used_lightning_folder(c, "lightning_versions/neural_reach2d/version_0")),
            "--trainer.logger.init_args.name",
            "",
            "--trainer.logger.init_args.version",
            "",
        ],
        ("earlier fit run", "--force"),
    ),
    (
        "fit-yaml-python-tag",
        lambda c: [
            "fit",
            "--config",
            c.file("tag.yaml", b"name: x\nhorizon: !!python/object/apply:os.getcwd []\n"),
        ],
        ("tag.yaml", "python/object"),
    ),
    (
        "lightning-lr-negative",
        lambda c: [
            "fit",
            "--config",
            str(ROOT / "recipes" / "neural_reach2d.yaml"),
            "--model.init_args.lr",
            "-1",
        ],
        ("lr", "> 0"),
    ),
]


def _users_folder(c: Ctx) -> str:
    d = c.tmp / "users"
    d.mkdir(exist_ok=True)
    (d / "report.json").write_text("my own notes")
    return str(d)


def _used_plan_folder(c: Ctx) -> str:
    from torchikkt.io import run_folder

    d = c.tmp / "planned"
    if not d.exists():
        with run_folder(d, "plan"):
            (d / "plan.json").write_text("{}")
    return str(d)


def _used_lightning_folder(c: Ctx, name: str = "lightning_used") -> str:
    from torchikkt.io import run_folder

    d = c.tmp / name
    if not d.exists():
        with run_folder(d, "fit"):
            (d / "metrics.csv").write_text("epoch\n")
    return str(d)


def _used_reproduce_folder(c: Ctx) -> str:
    from torchikkt.io import run_folder

    d = c.tmp / "reproduced"
    if not d.exists():
        with run_folder(d, "reproduce point2d", exclusive=True):
            (d / "point2d_in-span.png").write_text("png")
    return str(d)


def _held_folder(c: Ctx) -> str:
    d = c.tmp / "held_folder"
    d.mkdir(exist_ok=True)
    (d / ".torchikkt.lock").write_text(json.dumps({"pid": 1}))  # pid 1 always runs
    return str(d)


def _held_file(c: Ctx, name: str) -> str:
    (c.tmp / f".{name}.torchikkt.lock").write_text(json.dumps({"pid": 1}))
    return str(c.tmp / name)


def _lightning_logs_to_current_stderr() -> None:
    """Lightning's log handlers keep the stderr of the test that imported Lightning; point
    them at this test's captured stderr."""
    import logging

    names = [n for n in logging.Logger.manager.loggerDict if n.startswith("lightning")]
    for name in names:
        for handler in logging.getLogger(name).handlers:
            if isinstance(handler, logging.StreamHandler):
                handler.stream = sys.stderr  # not setStream: it flushes the closed one


def _checkpoint_bytes() -> bytes:
    buf = io.BytesIO()
    torch.save({"state_dict": {"w": torch.zeros(100)}}, buf)
    return buf.getvalue()


@pytest.mark.parametrize("name,argv,needles", CLI, ids=[c[0] for c in CLI])
def test_cli_bad_input(ctx, capsys, name, argv, needles):
    args = argv(ctx)
    _lightning_logs_to_current_stderr()
    capsys.readouterr()
    rc = main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 2, f"{name}: exit {rc}, stderr {err!r}"
    # Lightning's own INFO lines (the seed) may come first; the error is one line
    lines = [line for line in err.splitlines() if not line.startswith(("Seed set", "INFO:"))]
    assert len(lines) == 1 and "error:" in lines[0], f"{name}: {err!r}"
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, f"{name}: {needle!r} not in {err!r}"


def test_the_table_is_large_enough():
    assert len(API) + len(CLI) >= 150


# --------------------------------------------------------------------------------------------
# what must *not* be an error, and the opt-outs
# --------------------------------------------------------------------------------------------


def test_feasibility_tolerance_is_relative_to_the_data_magnitude():
    # demos scaled by 1e30: round-off of 1e13 in the pin is 1e-17 of the data (accepted; it
    # was "violates by 1e13" with an absolute tolerance); a 25 % miss still fails, named
    problem = small_problem()
    x, y = feasible_demos()
    x, y = x * 1e30, y * 1e30
    y[1, 2] += 1e13
    problem.check_demos(x, y)
    y[1, 2] += 0.25e30
    with pytest.raises(E.ConstraintViolationError, match="demo 1 .* of its magnitude"):
        problem.check_demos(x, y)
    # small data keep the absolute tolerance
    x, y = feasible_demos()
    y[0, 2] += 1e-5
    with pytest.raises(E.ConstraintViolationError, match="demo 0"):
        problem.check_demos(x, y)


def test_numpy_and_integral_steps_are_accepted():
    steps = resolve_times(np.array([1, 3], dtype=np.int64), 5)
    assert steps.tolist() == [1, 3]
    assert resolve_times([np.int32(2), 4.0], 5).tolist() == [2, 4]
    assert resolve_times(torch.tensor([5]), 5).tolist() == [5]
    assert Problem(np.int64(5), np.int32(2), [Velocity()]).horizon == 5


def test_fit_feasibility_opt_out_fits_infeasible_demos():
    x, y = _infeasible()
    res = _fit(x, y, check_feasibility=False)
    assert torch.isfinite(res.weights).all()
    res = _fit(x, y, feasibility_tol=0.3)  # a looser tolerance also lets them through
    assert torch.isfinite(res.weights).all()


def test_recipe_check_feasibility_false_is_read():
    r = _recipe(set_key("fit.check_feasibility", False))
    assert r.fit.check_feasibility is False
    r = _recipe(set_key("fit.tol", 1))  # an int for a float is fine
    assert r.fit.tol == 1.0 and isinstance(r.fit.tol, float)


def test_fit_failure_leaves_no_output_folder(tmp_path):
    out = tmp_path / "run"
    rc = main(["fit", "--config", str(RECIPE), "--output", str(out), "--bogus"])
    assert rc == 2 and not out.exists()
    ctx = Ctx(tmp_path, tmp_path, tmp_path, tmp_path)
    bad = ctx.recipe("b", set_key("demos", str(tmp_path / "none.npz")))
    assert main(["fit", "--config", bad, "--output", str(out)]) == 2
    assert not out.exists()  # the lock's folder is removed again when nothing was written


# --------------------------------------------------------------------------------------------
# faults: signals, stale temporaries, locks, make-demos --force
# --------------------------------------------------------------------------------------------


def test_sigterm_during_a_save_removes_the_temporary_file(tmp_path):
    target = tmp_path / "big.bin"
    target.write_bytes(b"old")
    script = (
        "import sys, time\n"
        "from torchikkt.io import atomic_write\n"
        "def slow(f):\n"
        "    f.write(b'x' * 1000)\n"
        "    f.flush()\n"
        "    print('writing', flush=True)\n"
        "    time.sleep(30)\n"
        f"atomic_write({str(target)!r}, slow)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, env=env, text=True
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "writing"
    assert len(list(tmp_path.glob(".big.bin.*.tmp"))) == 1
    proc.terminate()
    assert proc.wait(timeout=20) == -15  # died of SIGTERM, as without the handler
    assert list(tmp_path.glob(".big.bin.*.tmp")) == []
    assert target.read_bytes() == b"old"


def test_interrupt_during_a_save_removes_the_temporary_file(tmp_path):
    target = tmp_path / "f.bin"

    def interrupted(f):
        f.write(b"partial")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, interrupted)
    assert list(tmp_path.iterdir()) == []


def test_stale_temporaries_of_dead_processes_are_swept(tmp_path):
    target = tmp_path / "demos.npz"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".demos.npz.{dead.pid}.0123456789ab.tmp"
    stale.write_bytes(b"x" * 100)
    old_style = tmp_path / ".demos.npz.0123456789ab.tmp"
    old_style.write_bytes(b"x")
    hour_ago = time.time() - 7200
    os.utime(old_style, (hour_ago, hour_ago))
    alive = tmp_path / f".demos.npz.{os.getpid()}.ba9876543210.tmp"
    alive.write_bytes(b"x")
    other = tmp_path / f".other.npz.{dead.pid}.0123456789ab.tmp"
    other.write_bytes(b"x")
    atomic_write(target, lambda f: f.write(b"new"))
    assert not stale.exists() and not old_style.exists()
    assert alive.exists() and other.exists()  # a live writer's file, another file's
    assert target.read_bytes() == b"new"
    assert sweep_stale_temporaries(target) == []


def test_a_stale_lock_is_taken_over_and_released(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / ".torchikkt.lock").write_text(json.dumps({"pid": dead.pid}))
    with output_lock(tmp_path) as d:
        assert json.loads((d / ".torchikkt.lock").read_text())["pid"] == os.getpid()
        with pytest.raises(E.OutputPathError, match="another torchikkt run"):
            with output_lock(tmp_path):
                pass
    assert not (tmp_path / ".torchikkt.lock").exists()


def test_make_demos_replaces_only_its_own_unchanged_files(tmp_path):
    path = tmp_path / "demos.npz"
    path.write_bytes(DEMOS.read_bytes())
    with pytest.raises(E.OutputPathError, match="--force"):
        check_overwrite(path)
    check_overwrite(path, force=True)
    mark_made(path, "test")
    check_overwrite(path)  # made by torchikkt and unchanged: may be replaced
    path.write_bytes(path.read_bytes() + b"\0")  # edited by hand since
    with pytest.raises(E.OutputPathError, match="changed"):
        check_overwrite(path)
    check_overwrite(tmp_path / "new.npz")  # nothing there yet


def test_shipped_demos_are_marked_as_made_by_make_demos():
    check_overwrite(DEMOS)  # `torchikkt make-demos --config recipes/point2d.yaml` may remake


def test_lightning_failure_leaves_no_empty_version_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    data = yaml.safe_load((ROOT / "recipes" / "linear_lightning_reach2d.yaml").read_text())
    data["data"]["demos"] = str(ROOT / "data" / "reach2d" / "demos.npz")
    data["model"]["init_args"]["problem"]["equalities"] = [
        {"type": "final_state", "name": "goal", "y_slice": [7, 9]}
    ]
    data["trainer"]["logger"]["init_args"]["save_dir"] = str(tmp_path / "runs")
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(yaml.safe_dump(data))
    _lightning_logs_to_current_stderr()
    rc = main(["fit", "--config", str(recipe)])
    err = capsys.readouterr().err
    assert rc == 2 and "'goal'" in err and "y[7:9]" in err, err
    runs = tmp_path / "runs"
    leftovers = [p for p in runs.rglob("version_*")] if runs.exists() else []
    assert leftovers == []


# --------------------------------------------------------------------------------------------
# property-based fuzzing: mutated recipes and demo files raise torchikkt errors or load
# --------------------------------------------------------------------------------------------

hypothesis = pytest.importorskip("hypothesis")
st = hypothesis.strategies

_LEAVES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 50),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
    st.lists(st.integers(-2, 6), max_size=3),
    st.lists(st.lists(st.floats(-3, 3), max_size=3), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _paths(node, prefix=()):
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


_ALL_PATHS = _paths(BASE)


@hypothesis.settings(max_examples=120, deadline=None, derandomize=True)
@hypothesis.given(
    edits=st.lists(st.tuples(st.sampled_from(_ALL_PATHS), _LEAVES), min_size=1, max_size=3)
)
def test_fuzzed_recipes_load_or_raise_config_errors(edits):
    data = copy.deepcopy(BASE)
    for path, value in edits:
        node = data
        try:
            for k in path[:-1]:
                node = node[k]
            node[path[-1]] = value
        except (KeyError, IndexError, TypeError):
            continue  # an earlier edit replaced the parent
    try:
        recipe = recipe_from_dict(data, "fuzz.yaml")
        problem = build_problem(recipe, 20, 2, 5)
        truth_cost(recipe, problem) if recipe.truth is not None else None
        plan_options(recipe)
    except E.IKKTError:
        pass


def _demo_bytes() -> bytes:
    return DEMOS.read_bytes()


@hypothesis.settings(max_examples=80, deadline=None, derandomize=True)
@hypothesis.given(
    cut=st.integers(0, len(_demo_bytes())),
    flips=st.lists(
        st.tuples(st.integers(0, len(_demo_bytes()) - 1), st.integers(0, 255)), max_size=4
    ),
)
def test_fuzzed_demo_files_load_or_raise_torchikkt_errors(tmp_path_factory, cut, flips):
    raw = bytearray(_demo_bytes()[:cut] if cut < len(_demo_bytes()) else _demo_bytes())
    for pos, byte in flips:
        if pos < len(raw):
            raw[pos] = byte
    path = tmp_path_factory.mktemp("fuzz") / "demos.npz"
    path.write_bytes(bytes(raw))
    try:
        demos = DemoSet.load(path)
    except E.IKKTError:
        return
    assert torch.isfinite(demos.x).all()  # what loads is valid


@hypothesis.settings(max_examples=60, deadline=None, derandomize=True)
@hypothesis.given(
    x=st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=12, max_size=12),
    y=st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
)
def test_fuzzed_demo_arrays_fit_or_raise_torchikkt_errors(x, y):
    problem = small_problem()
    xt = torch.tensor(x, dtype=F64).reshape(1, 6, 2)
    yt = torch.tensor(y, dtype=F64).reshape(1, 3)
    try:
        KKTLoss(problem, xt, yt)
    except E.IKKTError:
        return
    assert torch.isfinite(xt).all()


def test_cost_for_another_horizon_is_named():
    problem = small_problem()
    other = SquaredFeatureCost(problem.features, 9, "shared")
    with pytest.raises(E.ShapeError, match="horizon T=9 but the problem has T=5"):
        fit(other, problem, *feasible_demos())
    with pytest.raises(E.ShapeError, match="horizon T=9"):
        plan(other, problem, *_starts())


def test_pure_noise_demos_warn_that_the_fit_is_poor():
    from torchikkt.kkt import PoorFitWarning

    problem = Problem(5, 2, [Acceleration(), Velocity(), FinalState("goal", target=(0, 2))])
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4, 6, 2, generator=gen, dtype=F64)
    y = torch.randn(4, 2, generator=gen, dtype=F64)
    cost = SquaredFeatureCost(problem.features, 5, "shared")
    with pytest.warns(PoorFitWarning, match="far from stationary"):
        fit_linear(cost, problem, x, y, check_minima=False)
