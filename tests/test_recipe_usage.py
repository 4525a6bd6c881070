"""Every recipe field is read: changing it changes what a command does, or is an error.

The walk covers every field of the recipe dataclasses (:class:`~torchikkt.config.Recipe`,
:class:`~torchikkt.config.ProblemSection`, :class:`~torchikkt.config.FitSection`,
:class:`~torchikkt.config.ScenesSection` under both ``scenes`` and ``demo_scenes``) and every
key of the ``robot:`` section (:data:`~torchikkt.robot.recipe.ROBOT_KEYS`). A field added to
the schema without a probe here fails :func:`test_every_field_has_a_probe`, so no key slips
in that nothing reads. Each probe edits a small recipe (point2d, one scene) and compares what
the pipeline makes of it with the unedited recipe: a different observable, or the library's
error naming the key (the combinations where a value would have no effect).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from torchikkt import errors as E
from torchikkt.config import FitSection, ProblemSection, Recipe, ScenesSection, recipe_from_dict
from torchikkt.demos import DemoSet
from torchikkt.pipeline import (
    build_cost,
    build_problem,
    check_demos_match,
    load_demos,
    plan_options,
    recipe_sizes,
    robot_context,
    run_fit,
    run_make_demos,
    scene_tensors,
    truth_weights,
)
from torchikkt.recipe_usage import check_demo_coordinates, check_fit, check_plan
from torchikkt.robot import shipped_urdf
from torchikkt.robot.recipe import ROBOT_KEYS

ROOT = Path(__file__).resolve().parents[1]
DEMOS = ROOT / "data" / "point2d" / "demos.npz"


def base_recipe(tmp: Path) -> dict:
    """point2d with one demo scene and one planning scene, writing into ``tmp``."""
    data = yaml.safe_load((ROOT / "recipes" / "point2d.yaml").read_text())
    data["demos"] = str(DEMOS)
    data["output"] = str(tmp.parent / "out")  # the same for the base and the edited recipe
    for key in ("demo_scenes", "scenes"):
        data[key]["x0"], data[key]["y"] = data[key]["x0"][:1], data[key]["y"][:1]
    data["demo_scenes"]["names"] = data["demo_scenes"]["names"][:1]
    return data


def setter(path: str, value: Any) -> Callable[[dict], None]:
    """An edit that sets ``a.b.c``; ``value`` may be a function of the recipe's folder."""

    def edit(data: dict, tmp: Path) -> None:
        *parents, leaf = path.split(".")
        node = data
        for k in parents:
            node = node.setdefault(k, {})
        node[leaf] = value(tmp) if callable(value) else copy.deepcopy(value)

    return edit


def both(*edits):
    def edit(data: dict, tmp: Path) -> None:
        for e in edits:
            e(data, tmp)

    return edit


def drop(path: str):
    def edit(data: dict, tmp: Path) -> None:
        *parents, leaf = path.split(".")
        node = data
        for k in parents:
            node = node[k]
        node.pop(leaf, None)

    return edit


# ------------------------------------------------------------------------------ observables
def problem_terms(recipe: Recipe, tmp: Path):
    p = build_problem(recipe, 20, 2, 5)
    return [[t.name for t in terms] for terms in (p.features, p.equalities, p.inequalities)]


def output_place(recipe: Recipe, tmp: Path):
    return recipe.output_dir


def demos_seen(recipe: Recipe, tmp: Path):
    d = load_demos(recipe)
    return d.D, d.T, d.n, float(d.x.sum())


def cost_params(recipe: Recipe, tmp: Path):
    cost = build_cost(recipe, build_problem(recipe, 20, 2, 5))
    return [(k, tuple(v.shape)) for k, v in cost.state_dict().items()]


def truth_seen(recipe: Recipe, tmp: Path):
    t = truth_weights(recipe, build_problem(recipe, 20, 2, 5))
    return {k: v.tolist() for k, v in (t or {}).items()}


def fit_report(recipe: Recipe, tmp: Path):
    run = run_fit(recipe, tmp / f"fit_{len(list(tmp.iterdir()))}")
    fit = {k: v for k, v in run.report["fit"].items() if k != "seconds"}
    return fit, sorted(k for k, v in run.report.items() if v is not None)


def fit_files(recipe: Recipe, tmp: Path):
    """The files the fit lists in its report (``plots: false`` leaves weights.png out)."""
    run = run_fit(recipe, tmp / f"fit_{len(list(tmp.iterdir()))}")
    return sorted(run.report["files"]), sorted(p.name for p in run.files["cost"].parent.iterdir())


def fit_or_error(recipe: Recipe, tmp: Path):
    """The fit's report, or the name of the library error it ended with."""
    try:
        return fit_report(recipe, tmp)
    except E.IKKTError as err:
        return type(err).__name__


def scenes_seen(key: str):
    def observe(recipe: Recipe, tmp: Path):
        x0, y = scene_tensors(recipe, 2, key)
        return x0.tolist(), y.tolist()

    return observe


def plan_track_names(recipe: Recipe, tmp: Path):
    from torchikkt.viz.runs import recipe_view

    x = torch.zeros(1, 21, 2, dtype=torch.float64)
    y = torch.tensor(recipe.scenes.y, dtype=torch.float64)
    return [t.name for t in recipe_view(recipe, None, (x, y, {})).tracks]


def made_demos(recipe: Recipe, tmp: Path):
    d = run_make_demos(recipe, tmp / f"demos_{len(list(tmp.iterdir()))}.npz")
    return float(d.x.sum()), d.names, d.dt, d.y_fields


def planner_options(recipe: Recipe, tmp: Path):
    return plan_options(recipe).to_dict()


def sizes(recipe: Recipe, tmp: Path):
    try:
        return recipe_sizes(recipe, robot_context(recipe))
    except E.ConfigError as err:
        return str(err)


def robot_seen(recipe: Recipe, tmp: Path):
    s = robot_context(recipe)
    ee = None if s.ee is None else (s.ee[0].name, s.ee[1].tolist())
    held = s.robot.held if s.robot is not None else None
    return s.layout.coordinate_names, sorted(s.frames), ee, held


# ------------------------------------------------------------------------------ the probes
@dataclass
class Probe:
    """``field`` is read: ``edit`` changes ``observe``'s answer, or raises ``error``
    (naming ``needle``). ``start`` edits the base recipe of this probe first."""

    field: str
    edit: Callable[[dict, Path], None]
    observe: Callable[[Recipe, Path], Any]
    error: type | None = None
    needle: str = ""
    start: Callable[[dict, Path], None] | None = None

    @property
    def id(self) -> str:
        return f"{self.field}:{'error' if self.error else 'effect'}"


ROBOT = setter("robot", {"model": "iiwa7"})
NO_ROBOT_MODEL = setter("robot", {"objects": [{"type": "slide", "name": "drawer"}]})
NOISY = setter("demo_scenes.noise_std", 0.01)

PROBES = [
    # the top level
    Probe(
        "name", both(drop("output"), setter("name", "other")), output_place, start=drop("output")
    ),
    Probe("problem", setter("problem.features", [{"type": "velocity"}]), problem_terms),
    Probe("demos", setter("demos", lambda t: {"path": str(DEMOS), "scale": 2.0}), demos_seen),
    Probe("output", setter("output", lambda t: str(t / "elsewhere")), output_place),
    Probe("weights", setter("weights", "direct"), cost_params),
    Probe("weights", setter("weights.via", "shared"), cost_params, E.ConfigError, "default"),
    Probe("fit", setter("fit", {"tol": 1e-7, "nonneg": True}), fit_report),
    Probe("truth", setter("truth.goal", 3.0), truth_seen),
    Probe("scenes", setter("scenes.x0", [[0.5, 0.5]]), scenes_seen("scenes")),
    Probe("demo_scenes", setter("demo_scenes.x0", [[0.5, 0.5]]), scenes_seen("demo_scenes")),
    Probe("plan", setter("plan.max_iterations", 7), planner_options),
    Probe(
        "plan",
        both(drop("scenes"), drop("demo_scenes"), setter("plan.max_iterations", 7)),
        planner_options,
        E.ConfigError,
        "plan",
    ),
    Probe("robot", ROBOT, robot_seen, start=setter("robot", {"model": "hand2f"})),
    Probe("horizon", setter("horizon", 21), demos_seen, E.ConfigError, "horizon"),
    Probe("horizon", setter("horizon", 21), sizes),
    Probe("state_dim", setter("state_dim", 3), demos_seen, E.ConfigError, "state_dim"),
    Probe("path", setter("path", "x.yaml"), output_place, E.ConfigError, "path"),
    Probe("plots", setter("plots", False), fit_files),
    # problem
    Probe("problem.features", setter("problem.features", [{"type": "velocity"}]), problem_terms),
    Probe("problem.equalities", setter("problem.equalities", []), problem_terms),
    Probe("problem.inequalities", setter("problem.inequalities", []), problem_terms),
    Probe(
        "problem.horizon",
        setter("problem.horizon", 21),
        problem_terms,
        E.ConfigError,
        "problem.horizon",
    ),
    Probe(
        "problem.horizon",
        both(drop("horizon"), setter("problem.horizon", 20)),
        sizes,
        start=drop("horizon"),
        error=None,
    ),
    # fit: each option changes the fit, or is an error where the fit would not read it
    Probe("fit.tol", setter("fit.tol", 1e3), fit_report),
    Probe(
        "fit.tol",
        both(setter("problem.inequalities", []), setter("fit.tol", 1e-3)),
        fit_report,
        E.ConfigError,
        "fit.tol",
    ),
    Probe(
        "fit.feasibility_tol",
        setter("fit.feasibility_tol", 1e-300),
        fit_report,
        E.ConstraintViolationError,
        "",
    ),
    Probe(
        "fit.check_feasibility",
        setter("fit.check_feasibility", False),
        fit_or_error,
        start=setter("fit.feasibility_tol", 1e-300),
    ),
    Probe("fit.nonneg", setter("fit.method", "projected"), fit_report, E.ConfigError, "nonneg"),
    Probe("fit.nonneg", setter("fit.nonneg", False), fit_report, start=setter("fit.tol", 1e3)),
    Probe(
        "fit.method",
        both(setter("fit.nonneg", False), setter("fit.method", "projected")),
        fit_report,
        start=setter("fit.nonneg", False),
    ),
    Probe("fit.sparsity", setter("fit.sparsity", "lp"), fit_report),
    Probe("fit.gamma", setter("fit.gamma", 1.0), fit_report, start=setter("fit.sparsity", "l2")),
    Probe("fit.gamma", setter("fit.gamma", 1.0), fit_report, E.ConfigError, "fit.gamma"),
    Probe("fit.p", setter("fit.p", 2.0), fit_report, start=setter("fit.sparsity", "lp")),
    Probe("fit.p", setter("fit.p", 2.0), fit_report, E.ConfigError, "fit.p"),
    Probe("fit.restarts", setter("fit.restarts", 2), fit_report, E.ConfigError, "fit.restarts"),
    Probe("fit.relevance", setter("fit.relevance", 0.9), fit_report),
    Probe("fit.check_minima", setter("fit.check_minima", False), fit_report),
    Probe("fit.identifiability", setter("fit.identifiability", False), fit_report),
    Probe("fit.min_weight", setter("fit.min_weight", {"velocity": 0.01}), fit_report),
    Probe(
        "fit.min_weight",
        setter("fit.min_weight", {"speed": 0.01}),
        fit_report,
        E.ConfigError,
        "min_weight",
    ),
    Probe("fit.fixed_weights", setter("fit.fixed_weights", {"velocity": 0.01}), fit_report),
    Probe("fit.normalize", setter("fit.normalize", ["velocity"]), fit_report),
    Probe("fit.normalize", setter("fit.normalize", ["speed"]), fit_report, E.ConfigError, "speed"),
    # scenes (planned by `plan`)
    Probe("scenes.x0", setter("scenes.x0", [[0.5, 0.5]]), scenes_seen("scenes")),
    Probe("scenes.y", setter("scenes.y", [[1.0, 1.0, 1.0, 1.0, 0.0]]), scenes_seen("scenes")),
    Probe("scenes.names", setter("scenes.names", ["far"]), plan_track_names),
    *(
        Probe(
            f"scenes.{k}",
            setter(f"scenes.{k}", v),
            scenes_seen("scenes"),
            E.ConfigError,
            f"scenes.{k}",
        )
        for k, v in (("noise_std", 0.1), ("seed", 3), ("dt", 0.2), ("y_fields", {"goal": 5}))
    ),
    # demo_scenes (planned by `make-demos`)
    Probe("demo_scenes.x0", setter("demo_scenes.x0", [[0.5, 0.5]]), scenes_seen("demo_scenes")),
    Probe(
        "demo_scenes.y",
        setter("demo_scenes.y", [[1.0, 1.0, 1.0, 1.0, 0.0]]),
        scenes_seen("demo_scenes"),
    ),
    Probe("demo_scenes.names", setter("demo_scenes.names", ["far"]), made_demos),
    Probe("demo_scenes.noise_std", NOISY, made_demos),
    Probe("demo_scenes.seed", setter("demo_scenes.seed", 3), made_demos, start=NOISY),
    Probe(
        "demo_scenes.seed", setter("demo_scenes.seed", 3), made_demos, E.ConfigError, "noise_std"
    ),
    Probe("demo_scenes.dt", setter("demo_scenes.dt", 0.5), made_demos),
    Probe("demo_scenes.y_fields", setter("demo_scenes.y_fields", {"goal": 5}), made_demos),
    # the robot section
    Probe("robot.model", setter("robot.model", "hand2f"), robot_seen, start=ROBOT),
    Probe(
        "robot.urdf",
        both(drop("robot.model"), setter("robot.urdf", lambda t: str(shipped_urdf("hand2f")))),
        robot_seen,
        start=ROBOT,
    ),
    Probe(
        "robot.package",
        both(
            drop("robot.model"),
            setter("robot.package", "torchikkt"),
            setter("robot.urdf", "robot/models/hand2f.urdf"),
        ),
        robot_seen,
        start=ROBOT,
    ),
    Probe("robot.tip", setter("robot.tip", "link_4"), robot_seen, start=ROBOT),
    Probe(
        "robot.tip",
        setter("robot.tip", "link_4"),
        robot_seen,
        E.ConfigError,
        "robot.tip",
        start=NO_ROBOT_MODEL,
    ),
    Probe("robot.joints", setter("robot.joints", ["joint_2", "joint_1"]), robot_seen, start=ROBOT),
    Probe(
        "robot.joints",
        setter("robot.joints", ["a"]),
        robot_seen,
        E.ConfigError,
        "robot.joints",
        start=NO_ROBOT_MODEL,
    ),
    Probe(
        "robot.fixed",
        setter("robot.fixed", {"joint_7": 0.5}),
        robot_seen,
        start=both(ROBOT, setter("robot.tip", "link_6")),
    ),
    Probe(
        "robot.fixed",
        setter("robot.fixed", {"a": 0.5}),
        robot_seen,
        E.ConfigError,
        "robot.fixed",
        start=NO_ROBOT_MODEL,
    ),
    Probe(
        "robot.objects",
        setter("robot.objects", [{"type": "slide", "name": "drawer"}]),
        robot_seen,
        start=ROBOT,
    ),
    Probe("robot.extra", setter("robot.extra", {"handle": 1}), robot_seen, start=ROBOT),
    Probe(
        "robot.frames",
        setter("robot.frames", {"goal": {"position": [1, 0, 0]}}),
        robot_seen,
        start=ROBOT,
    ),
    Probe(
        "robot.ee",
        setter("robot.ee", {"link": "link_3", "point": [0, 0, 0.1]}),
        robot_seen,
        start=ROBOT,
    ),
    Probe(
        "robot.ee",
        setter("robot.ee", {"link": "link_3"}),
        robot_seen,
        E.ConfigError,
        "robot.ee",
        start=NO_ROBOT_MODEL,
    ),
]


def schema_fields() -> set[str]:
    """Every field of the recipe schema, dotted (``fit.tol``, ``robot.tip``)."""
    out = {f.name for f in dataclasses.fields(Recipe)}
    sections: list[tuple[str, type]] = [
        ("problem", ProblemSection),
        ("fit", FitSection),
        ("scenes", ScenesSection),
        ("demo_scenes", ScenesSection),
    ]
    for prefix, cls in sections:
        out |= {f"{prefix}.{f.name}" for f in dataclasses.fields(cls)}
    return out | {f"robot.{k}" for k in ROBOT_KEYS}


def test_every_field_has_a_probe():
    probed = {p.field for p in PROBES}
    assert schema_fields() - probed == set(), "a recipe field that no probe shows is read"
    assert probed - schema_fields() == set(), "a probe of a field the schema does not have"


def _observe(probe: Probe, tmp: Path, edit) -> Any:
    data = base_recipe(tmp)
    if probe.start is not None:
        probe.start(data, tmp)
    if edit is not None:
        edit(data, tmp)
    return probe.observe(recipe_from_dict(data, str(tmp / "r.yaml")), tmp)


_BASES: dict[tuple, Any] = {}
SLOW = (fit_report, fit_or_error, fit_files, made_demos)
"""Observables that run a fit or make demos, and name no path: one base run per start."""


@pytest.mark.parametrize("probe", PROBES, ids=[p.id for p in PROBES])
def test_the_field_is_read(probe, tmp_path):
    if probe.error is not None:
        with pytest.raises(probe.error, match=probe.needle.replace(".", r"\.")):
            _observe(probe, tmp_path, probe.edit)
        return
    for sub in ("base", "edited"):
        (tmp_path / sub).mkdir()
    key = (probe.observe, probe.start)
    if key not in _BASES or probe.observe not in SLOW:
        _BASES[key] = _observe(probe, tmp_path / "base", None)
    base = _BASES[key]
    edited = _observe(probe, tmp_path / "edited", probe.edit)
    assert edited != base, f"changing {probe.field} changed nothing"


# ------------------------------------------------------------------------------ direct checks
def test_a_fit_option_of_the_other_fit_is_named():
    kinds = dict(inequalities=True, constraints=True, where="r")
    with pytest.raises(E.ConfigError, match=r"fit\.restarts.*L-BFGS"):
        check_fit(FitSection(restarts=3), linear=True, learned=False, **kinds)
    with pytest.raises(E.ConfigError, match=r"fit\.method.*exact fit"):
        check_fit(FitSection(method="projected"), linear=False, learned=False, **kinds)
    with pytest.raises(E.ConfigError, match=r"fit\.nonneg.*joint fit"):
        check_fit(FitSection(nonneg=True), linear=True, learned=True, **kinds)
    # what each fit reads passes
    check_fit(FitSection(restarts=3, nonneg=True), linear=False, learned=False, **kinds)
    check_fit(FitSection(tol=1e-3, identifiability=True), linear=True, learned=True, **kinds)
    check_fit(
        FitSection(sparsity="lp", p=2.0, check_minima=False), linear=True, learned=False, **kinds
    )


def test_demos_in_another_joint_order_are_refused(tmp_path):
    names = ("joint_2", "joint_1", "joint_3", "joint_4", "joint_5", "joint_6", "joint_7")
    demos = DemoSet(torch.zeros(1, 3, 7, dtype=torch.float64), x_names=names)
    recipe = recipe_from_dict({"problem": {}, "robot": {"model": "iiwa7"}}, "arm.yaml")
    with pytest.raises(E.ConfigError, match="coordinate 0 is 'joint_2'.*robot.joints"):
        check_demos_match(recipe, demos, robot_context(recipe))
    made = DemoSet(demos.x, x_names=tuple(f"robot.{n}" for n in names))  # as make-demos names
    with pytest.raises(E.ConfigError, match="coordinate 0 is 'robot.joint_2'"):
        check_demos_match(recipe, made, robot_context(recipe))
    # the names the robot section gives, and names it does not know, pass
    check_demo_coordinates([names[1], names[0], *names[2:]], [names[1], names[0], *names[2:]], "r")
    check_demo_coordinates(["observation.state_0"], ["joint_1"], "r")


def test_the_walk_can_fail(tmp_path):
    # a probe whose edit changes nothing the observable sees must fail the walk
    probe = Probe("output", setter("fit.tol", 1e-7), output_place)
    with pytest.raises(AssertionError, match="changed nothing"):
        test_the_field_is_read(probe, tmp_path)


def test_shipped_recipes_pass_the_checks():
    for path in sorted((ROOT / "recipes").glob("*.yaml")):
        data = yaml.safe_load(path.read_text())
        if "problem" in data:  # exact-fit recipes (Lightning ones have model/data/trainer)
            recipe_from_dict(copy.deepcopy(data), str(path))


# ------------------------------------------------------------------------------ plan options
# and named frames that nothing reads (what needs the problem)
REACH_TOUCH = ROOT / "recipes" / "reach_touch.yaml"


def _reach_touch(**changes) -> Recipe:
    data = yaml.safe_load(REACH_TOUCH.read_text())
    data["demos"] = str(ROOT / "data" / "reach_touch" / "demos.npz")
    for path, value in changes.items():
        setter(path.replace("__", "."), value)(data, ROOT)
    return recipe_from_dict(data, str(REACH_TOUCH))


def _problem(recipe: Recipe):
    context = robot_context(recipe)
    return build_problem(recipe, 16, context.state_dim, 3, context)


def test_interior_options_need_the_interior_method(tmp_path):
    problem = build_problem(recipe_from_dict(base_recipe(tmp_path), "r.yaml"), 20, 2, 5)
    for section in ({"interior": {"mu_init": 0.5}}, {"interior": {}}):
        with pytest.raises(E.ConfigError, match=r"plan\.interior has no effect.*method: interior"):
            check_plan(section, problem, "r")
    check_plan({"interior": {"mu_init": 0.5}, "method": "interior"}, problem, "r")
    check_plan({"mu_init": 0.5, "max_iterations": 9}, problem, "r")  # the augmented options


def test_convex_options_need_a_problem_that_can_take_the_qp_path(tmp_path):
    affine = build_problem(recipe_from_dict(base_recipe(tmp_path), "r.yaml"), 20, 2, 5)
    for section in ({"qp": "off"}, {"qp_iterations": 5}, {"convex": {"max_rows": 10}}):
        check_plan(section, affine, "r")  # point2d: every term affine, the QP path
        key = next(iter(section))
        with pytest.raises(E.ConfigError, match=rf"plan\.{key} has no effect.*'hover' is not"):
            check_plan(section, _problem(_reach_touch()), "reach_touch")


def test_plan_refuses_a_plan_option_of_a_path_it_never_takes(tmp_path, capsys):
    from torchikkt.cli import main

    data = yaml.safe_load(REACH_TOUCH.read_text())
    data["demos"] = str(ROOT / "data" / "reach_touch" / "demos.npz")
    data["plan"] = {"qp_iterations": 5}
    recipe = tmp_path / "reach_touch.yaml"
    recipe.write_text(yaml.safe_dump(data))
    for command in ("plan", "make-demos"):
        out = tmp_path / command
        argv = [command, "--config", str(recipe), "--output", str(out / "x.npz")]
        assert main(argv if command == "make-demos" else [*argv[:-1], str(out)]) == 2
        err = capsys.readouterr().err
        assert "plan.qp_iterations has no effect" in err and "remove it" in err


def test_a_named_frame_no_term_refers_to_is_refused():
    frames = {
        "touch": {"scene": "translation", "y_slice": [0, 3]},
        "spare": {"position": [1, 0, 0]},
    }
    with pytest.raises(E.ConfigError, match=r"reach_touch: robot\.frames\.spare .*no term"):
        _problem(_reach_touch(robot__frames=frames))
    # a frame that only another named frame reads counts as read
    chained = {
        "table": {"position": [0.5, 0.0, 0.0]},
        "touch": {"hinge_on": "table", "index": 6},
    }
    problem = _problem(_reach_touch(robot__frames=chained))  # touch -> table: both read
    assert [t.name for t in problem.features][2] == "hover"
    _problem(_reach_touch())  # the shipped recipe reads its one frame


def test_the_loaders_own_path_is_not_listed_as_a_key():
    with pytest.raises(E.ConfigError, match="unknown keys") as info:
        recipe_from_dict({"problem": {}, "pathh": 1}, "r.yaml")
    allowed = str(info.value).split("allowed keys:")[1]
    assert "'path'" not in allowed and "'plots'" in allowed and "'output'" in allowed
