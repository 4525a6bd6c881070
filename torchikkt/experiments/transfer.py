"""Transfer: learned costs where copying the demos cannot follow — moved constraints.

What IKKT is for: the demonstrator solved a constrained problem, the learner recovers a
cost, and a planner with the *new* scene's constraints turns that cost into a motion there.
Here the demonstrator (the teacher) is a cost built from terms the learner's hand-picked
features lack, planned by an independent solver (CasADi + IPOPT,
:mod:`torchikkt.bench.ipopt`):

* task: the tool of an arm (iiwa7, Panda) reaches a target ``y[0:3]`` on the last 5 steps
  and touches a table at height ``y[3]`` on 3 middle steps (a plane-contact equality); it
  stays above the table on all other steps (an inequality); URDF joint limits;
* teacher ``"span"``: joint acceleration and jerk, the tool pointing down, a soft hover
  8 cm above the table on the 4 steps before and after the contact, and the reach;
* teacher ``"outside"``: the same plus a term no candidate of the library has: the elbow
  kept 30 cm above the table on every step.

Two more tasks (``--task via``, ``--task hinge``, ``--task all``; the plane task is the
default), built in :mod:`torchikkt.experiments.transfer_tasks`: ``via``, the tool inside a
6 cm box around a scene point on the 3 middle steps on its way to the reach target (the box
6–12 cm above the midpoint of the start's and the target's tool points in training, 0–2 or
18–22 cm in the extrapolation split); ``hinge``, the tool holds a door's handle from a third
of the way on while the door (its angle a state entry) opens to the scene's angle about a
hinge placed by the scene (the closed handle 0–4 cm from the arm's bent tool point in
training, 8–12 cm in the extrapolation split). Their teachers: ``"span"`` (acceleration,
jerk, the tool pointing down, and the via task's reach) and ``"outside"`` (plus the elbow
kept 10 cm above its bent height, or the tool turning with the door).

Training scenes put the table 10–20 cm below the lower of the start's and the target's tool
heights; test scenes inside that range (``interpolation``) and outside it, 2–6 cm and
26–32 cm below (``extrapolation``). Learners:

* ``ikkt-fixed``: the exact fit of acceleration, velocity and reach (the features a user
  writes first: the teacher is outside them);
* ``ikkt-library``: feature selection over the generic feature library
  (:func:`torchikkt.robot.feature_library`, :func:`torchikkt.kkt.select_features`: the
  greedy forward search and the search ranked by the whole library's fit) on the training
  demos only, then the exact fit of the selected set.

* ``ikkt-links`` (teacher ``"outside"``, not in ``quick``): the same selection over the
  library with the ``"link_clearance"`` family added, the clearance of every moving link's
  origin above the table (the generic family that a term on a part of the arm, the elbow,
  needs; the via and hinge tasks: every family, with the ``"link_height"`` and
  ``"object_orientation"`` ones, the weights normalized by the base), the two searches'
  sets compared by their held-out planned error (:class:`torchikkt.kkt.PlannedValidation`);
* ``cioc-fixed``, ``cioc-library``: CIOC (:func:`torchikkt.baselines.fit_cioc`, the Laplace
  likelihood with the Gauss-Newton Hessian; it has no constraints) on the same two feature
  sets, planned like the IKKT costs with the test scene's constraints;
* ``ikkt-rich``, ``ikkt-kernel``, ``ikkt-neural`` (only ``ikkt-rich`` in ``quick``): the
  whole library at once with per-step weights fit exactly, the RBF-kernel cost of Sec. 4
  with its width chosen by leave-one-demo-out, and a neural cost trained on the KKT loss
  over the hand-picked features, all on the training demos only
  (:mod:`torchikkt.experiments.transfer_learners`); the neural cost is planned with its
  exact Hessian.

Every learner above plans a test scene with the augmented Lagrangian; a scene it leaves
unconverged is planned once more from the same start by the interior-point method, the
same rule for every learner
(:func:`~torchikkt.experiments.transfer_learners.plan_learner`).

Copying baselines, each given the teacher's own final joint state of the test scene as its
goal (an oracle goal, in their favour): the mean demo and ``DemoBlend`` (its width chosen by
leave-one-demo-out on the training demos), a DMP of the mean demo, a ProMP conditioned on
the start and the goal (:class:`torchikkt.baselines.ProMP`), and an MLP regressor from
``(x_0, y)`` to the motion (:class:`torchikkt.baselines.SceneRegressor`). ``demo-blend-ik``
and ``promp-ik`` are ``DemoBlend`` and the ProMP given the scene's own goal instead: the joint
state that inverse kinematics finds for the reach target ``y[0:3]``
(:class:`torchikkt.baselines.TaskGoal`, seeded with the baseline's own goal). Metrics per
method and split (rows): the largest constraint violation of the test scene and the share of
scenes within ``1e-6``; joint RMSE and DTW (rad) to the teacher's test motion; the teacher's
own cost of the motion relative to the teacher's optimum (median and worst); and the tool
path's RMSE (m) to the teacher's, which does not count how a redundant arm's null space
(its elbow) moves.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ..baselines import DMP, DemoBlend, MeanDemo, ProMP, SceneRegressor, fit_cioc
from ..costs import SquaredFeatureCost
from ..data.metrics import dtw_distance
from ..errors import ConfigError
from ..kkt import PlannedValidation, fit_linear, leave_one_demo_out, select_features
from ..plan import PlanOptions
from ..problem import Problem
from .common import ensure_dir, new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment
from .transfer_learners import new_learners, plan_learner
from .transfer_targets import targets
from .transfer_tasks import (
    DT,
    ELBOW,
    SPLITS,
    TASKS,
    TEACHER_WEIGHTS,
    TEACHERS,
    Setup,
    draw_scenes,
    goal_target,
    make_setup,
    task_goal,
    tool_points,
    trace,
    violation,
)

NAME = "transfer"
FEASIBLE = 1e-6
"""A motion satisfies the test scene's constraints when its largest violation is below."""
PLAN_OPTIONS = PlanOptions(warn=False, max_iterations=400)
FULL_SIZES = (24, 6, 8)
"""The horizon, training scenes and test scenes per split of a full run."""
QUICK_SIZES = (16, 4, 2)
"""The same of ``--quick``."""


def _teach(reference, x0: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    xs, fs = [], []
    for b in range(len(y)):
        out = reference.solve(x0[b], y[b])
        if not out["success"]:
            raise RuntimeError(f"the teacher (IPOPT) failed on scene {b}: {out['status']}")
        xs.append(out["x"])
        fs.append(out["objective"])
    return torch.stack(xs), torch.tensor(fs, dtype=DT)


def _blend_width(demos: torch.Tensor) -> float | None:
    """DemoBlend's width by leave-one-demo-out on the training demos (joint RMSE)."""
    widths: list[float | None] = [None, 1.0, 0.3, 0.1]

    def score(width, fit, k) -> float:
        model = DemoBlend(width=width).fit(demos[fit])
        got = model.rollout(demos[k, 0], demos[k, -1])
        return float((got - demos[k]).pow(2).mean().sqrt())

    return leave_one_demo_out(widths, len(demos), score).best


def _metrics(setup, reference, x, x_teacher, f_teacher, y, converged=None) -> dict[str, Any]:
    viol = violation(setup, x, y)
    rmse = (x - x_teacher).pow(2).mean(dim=(1, 2)).sqrt()
    tool = (tool_points(setup, x) - tool_points(setup, x_teacher)).norm(dim=2)
    tool_rmse = tool.pow(2).mean(dim=1).sqrt()
    dtw = torch.tensor(
        [dtw_distance(x[b].numpy(), x_teacher[b].numpy()) for b in range(len(y))], dtype=DT
    )
    cost = torch.tensor([reference.objective(x[b], y[b]) for b in range(len(y))], dtype=DT)
    ratio = cost / f_teacher
    ok = viol <= FEASIBLE
    if converged is not None:
        ok = ok & torch.as_tensor(converged)
    return {
        "feasible": float(ok.to(DT).mean()),
        "violation_max": float(viol.max()),
        "rmse_median": float(rmse.median()),
        "rmse_max": float(rmse.max()),
        "dtw_mean": float(dtw.mean()),
        "tool_rmse_median": float(tool_rmse.median()),
        "teacher_cost_median": float(ratio.median()),
        "teacher_cost_max": float(ratio.max()),
    }


def _select(setup: Setup, library: list, x: torch.Tensor, y: torch.Tensor, planned: bool = False):
    """Feature selection over ``library`` on the training demos, and what it reports
    (``planned``: the searches' sets compared by their held-out planned error)."""
    validation = PlannedValidation(options=PLAN_OPTIONS) if planned else None
    options = None
    if planned and setup.normalize is not None:
        options = {"nonneg": True, "normalize": list(setup.normalize)}
    chosen = select_features(
        library, setup.constraints, x, y, base=setup.base, validation=validation, options=options
    )
    info = {
        "fit_loss": float(chosen.fit.loss),
        "features": len(chosen.chosen),
        "selected": ", ".join(chosen.chosen),
        "library_loss": chosen.library.loss,
        "search": chosen.strategy,
        "finalists": chosen.to_dict()["finalists"],
    }
    print(chosen.table(), flush=True)
    return chosen, info


def _learners(
    setup: Setup, x: torch.Tensor, y: torch.Tensor, links: bool = False, quick: bool = False
) -> dict[str, Any]:
    """The fitted IKKT costs and their problems, with what the fit reports (``links``: also
    ``ikkt-links``, the selection over the library with every link's clearances; the rich,
    kernel and neural learners of :mod:`~torchikkt.experiments.transfer_learners`, in
    ``quick`` only its :data:`~torchikkt.experiments.transfer_learners.QUICK`)."""
    out: dict[str, Any] = {}
    cons = setup.constraints
    problem = Problem(
        setup.horizon,
        cons.state_dim,
        setup.fixed,
        cons.equalities,
        cons.inequalities,
        scene_dim=cons.scene_dim,
    )
    cost = SquaredFeatureCost(setup.fixed, setup.horizon, weights="shared")
    fit = fit_linear(cost, problem, x, y, nonneg=True, check_minima=False)
    info = {"fit_loss": float(fit.loss), "features": len(setup.fixed)}
    out["ikkt-fixed"] = (cost, problem, info)
    chosen, info = _select(setup, setup.library, x, y)
    out["ikkt-library"] = (chosen.design.cost, chosen.problem, info)
    if links:
        with_links, links_info = _select(setup, setup.links, x, y, planned=True)
        out["ikkt-links"] = (with_links.design.cost, with_links.problem, links_info)
    # CIOC (no constraints in its likelihood) on the same two feature sets, planned with the
    # test scene's constraints like the IKKT costs
    for name, fresh, prob in (
        ("cioc-fixed", SquaredFeatureCost(setup.fixed, setup.horizon, weights="shared"), problem),
        ("cioc-library", chosen.design.new_cost(), chosen.problem),
    ):
        res = fit_cioc(fresh, x, y, hessian="gauss_newton")
        cioc_info = {"features": len(fresh.features), "cioc_converged": res.converged}
        out[name] = (fresh, prob, cioc_info)
    out.update(new_learners(setup, x, y, cost, quick))
    return out


def _copying(setup: Setup, x: torch.Tensor, y: torch.Tensor) -> dict[str, Callable]:
    """The copying baselines, fitted: ``rollout(x0, y, goal) -> (B, T+1, n)``."""
    ik = task_goal(setup)
    mean = MeanDemo().fit(x)
    blend = DemoBlend(width=_blend_width(x), ik=ik).fit(x)
    dmp = DMP(n_basis=20).fit(x)
    promp = ProMP(ik=ik).fit(x)
    regressor = SceneRegressor().fit(x, y)
    return {
        "mean-demo": lambda x0, yy, goal: mean.rollout(x0, goal),
        "demo-blend": lambda x0, yy, goal: blend.rollout(x0, goal),
        "dmp": lambda x0, yy, goal: dmp.rollout(x0, goal, horizon=x.shape[1] - 1),
        "promp": lambda x0, yy, goal: promp.rollout(x0, goal),
        "regressor": lambda x0, yy, goal: regressor.rollout(x0, yy),
        # the scene's own goal: the IK goal of the reach target (no oracle)
        "demo-blend-ik": lambda x0, yy, goal: blend.rollout(x0, target=goal_target(setup, yy)),
        "promp-ik": lambda x0, yy, goal: promp.rollout(x0, target=goal_target(setup, yy)),
    }


def run_arm(
    arm: str,
    teacher: str,
    horizon: int,
    train: int,
    test: int,
    seed: int,
    links: bool = False,
    task: str = "plane",
    quick: bool = False,
):
    """Rows (one per method and split) of one task, arm and teacher, and the motions for
    figures (``links``: with the ``ikkt-links`` learner; ``quick``: of the rich, kernel and
    neural learners only the cheapest)."""
    from ..bench.ipopt import IpoptReference

    setup = make_setup(arm, horizon, teacher, task)
    reference = IpoptReference(setup.teacher, setup.teacher_problem)
    x0, y = draw_scenes(setup, train, setup.train, seed)
    start = time.perf_counter()
    x, _ = _teach(reference, x0, y)
    where = arm if task == "plane" else f"{task}/{arm}"
    print(f"{where}/{teacher}: {train} teacher demos in {time.perf_counter() - start:.1f} s")
    learners = _learners(setup, x, y, links, quick)
    copying = _copying(setup, x, y)
    rows, motions = [], {}
    for k, (split, tables) in enumerate(setup.splits.items()):
        xt0, yt = draw_scenes(setup, test, tables, seed + 1000 * (k + 1))
        xt, ft = _teach(reference, xt0, yt)
        motions[split] = {"teacher": xt, "y": yt}
        for name, (cost, problem, info) in learners.items():
            res = plan_learner(name, cost, problem, xt0, yt, PLAN_OPTIONS)
            metrics = _metrics(setup, reference, res.x, xt, ft, yt, res.converged)
            motions[split][name] = res.x
            rows.append(
                {
                    "task": task,
                    "arm": arm,
                    "teacher": teacher,
                    "split": split,
                    "method": name,
                    **metrics,
                    **info,
                    "iterations": int(res.iterations.max()),
                    "retried": int(res.retried.sum()),
                }
            )
        for name, rollout in copying.items():
            xb = rollout(xt0, yt, xt[:, -1])
            motions[split][name] = xb
            rows.append(
                {
                    "task": task,
                    "arm": arm,
                    "teacher": teacher,
                    "split": split,
                    "method": name,
                    **_metrics(setup, reference, xb, xt, ft, yt),
                }
            )
    return rows, motions, setup


FIGURES = {
    "plane": "transfer_heights.png",
    "via": "transfer_via.png",
    "hinge": "transfer_hinge.png",
}
"""The figure of each task (:func:`~torchikkt.experiments.transfer_tasks.trace`)."""


def _figure(out: Path, motions: dict, setup: Setup) -> Path:
    """What the task constrains (the tool's height, its distance to the via centre or to
    the handle) over time on the first test scene of each split, per method (planners
    solid, copies dashed), the constraint's level and its steps (shaded)."""
    fig, axes = new_figure(1, 2, figsize=(12, 4))
    for ax, split in zip(axes, motions):
        data = motions[split]
        for name, xs in data.items():
            if name == "y":
                continue
            values, level, label, what, unit = trace(setup, xs[:1], data["y"][:1])
            style: dict[str, Any] = {"color": "k", "linewidth": 3} if name == "teacher" else {}
            if name != "teacher" and not name.startswith(("ikkt", "cioc")):
                style["linestyle"] = "--"
            ax.plot(values[0].numpy(), label=name, **style)
        ax.axhline(float(level[0]), color="0.5", linestyle=":", label=label)
        if setup.steps:
            ax.axvspan(min(setup.steps), max(setup.steps), color="0.9", zorder=0)
        ax.set_title(f"{setup.task}, {setup.arm}, {split}: test scene 0", fontsize=9)
        ax.set_xlabel("step (shaded: the moved constraint's steps)")
        ax.set_ylabel(f"{what} [{unit}]")
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return save_figure(fig, out / FIGURES[setup.task])


def tasks_of(task: str | None) -> list[str]:
    """The tasks a ``--task`` value runs: one of :data:`TASKS`, ``"all"`` (every task), or
    ``None`` (the plane task, the experiment's first).

    Raises:
        ConfigError: any other value (the message lists the valid ones).
    """
    if task is None:
        return ["plane"]
    if task == "all":
        return list(TASKS)
    if task not in TASKS:
        raise ConfigError(f"--task must be one of {', '.join([*TASKS, 'all'])}; got {task!r}")
    return [task]


TARGET_KEYS = (
    "task",
    "arm",
    "teacher",
    "constraints",
    "ikkt_short",
    "copies_feasible",
    "dtw",
    "best",
    "best_dtw",
    "baseline",
    "baseline_dtw",
    "interpolation",
    "cost",
    "teacher_cost_worst",
)
"""The columns of the targets table :func:`run` prints after the rows
(:func:`~torchikkt.experiments.transfer_targets.targets`)."""


@register_experiment(
    NAME, "teachers outside the features, scenes outside the demos (24)", options=("task",)
)
def run(
    json_path: str | None = None,
    out_dir: str = "runs/reproduce/transfer",
    quick: bool = False,
    task: str | None = None,
) -> list[dict]:
    """Run the transfer experiment; print its rows and which of issue 24's targets they meet
    (:func:`~torchikkt.experiments.transfer_targets.targets`), write JSON rows and a figure
    per task.

    Args:
        json_path: where to write the rows (default ``out_dir/transfer.json``).
        out_dir: folder of the figures (:data:`FIGURES`).
        quick: a small version for the test suite (iiwa7, the task's first teacher,
            :data:`QUICK_SIZES`: ``T = 16``, 4 training and 2 test scenes per split, no
            ``ikkt-links``, of the rich, kernel and neural learners only ``ikkt-rich``).
        task: ``"plane"`` (the default), ``"via"``, ``"hinge"`` or ``"all"``
            (:data:`~torchikkt.experiments.transfer_tasks.TASKS`).

    Returns:
        One row per task, arm, teacher, split and method: ``task``, ``feasible`` (share of
        test scenes within ``1e-6`` of every constraint, and converged for the planners),
        ``violation_max``, ``rmse_median``, ``rmse_max``, ``dtw_mean`` (rad),
        ``tool_rmse_median`` (m), ``teacher_cost_median``, ``teacher_cost_max`` (the
        teacher's cost of the motion over its optimum); the IKKT rows add ``fit_loss``,
        ``features`` (and ``selected``, ``library_loss`` for the library learner),
        ``iterations``, ``retried`` (the scenes planned again by the interior-point
        method,
        :func:`~torchikkt.experiments.transfer_learners.plan_learner`).

    Raises:
        ConfigError: an unknown ``task``.
    """
    tasks = tasks_of(task)
    out = ensure_dir(out_dir)
    with one_thread():
        arms = ["iiwa7"] if quick else ["iiwa7", "panda"]
        horizon, train, test = QUICK_SIZES if quick else FULL_SIZES
        rows: list[dict] = []
        for name in tasks:
            teachers = TEACHERS[name][:1] if quick else TEACHERS[name]
            figure = None
            for arm in arms:
                for teacher in teachers:
                    # the span teacher lies in the tool's library already: the link and
                    # object families are for the teachers with the elbow / door terms
                    links = not quick and teacher == "outside"
                    got, motions, setup = run_arm(
                        arm, teacher, horizon, train, test, 0, links, name, quick
                    )
                    rows += got
                    if figure is None:
                        figure = _figure(out, motions, setup)
    keys = [
        "arm",
        "teacher",
        "split",
        "method",
        "feasible",
        "violation_max",
        "rmse_median",
        "tool_rmse_median",
        "dtw_mean",
        "teacher_cost_median",
        "teacher_cost_max",
    ]
    print_table(rows, keys if tasks == ["plane"] else ["task", *keys])
    print_table(targets(rows), TARGET_KEYS, title="issue 24's targets")
    write_rows(json_path or out / f"{NAME}.json", rows)
    return rows


__all__ = [
    "ELBOW",
    "FIGURES",
    "SPLITS",
    "TEACHER_WEIGHTS",
    "draw_scenes",
    "make_setup",
    "run",
    "tasks_of",
    "violation",
]
