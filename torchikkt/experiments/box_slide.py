"""``box-slide``: sliding a box with a two-finger hand (paper Sec. 6.4, Fig. 8-11).

A fixed-base hand with two fingers (10 DoF, the shipped ``hand2f``) pushes a box (its planar
pose is part of the state, 13 DoF in all) to a target pose given in ``y``; the fingertips
keep contact with the box's back face while sliding (equalities) and the box may move only
forward (an inequality). Three demonstrations are planned with hidden ground-truth weights
(the paper used three synthetic demonstrations too, from its own planner). Inverse KKT
learns the weights of 13 candidate features with one weight per time step (520 candidate
weights for ``T = 40``; feature design on the demos keeps 396) by one exact QP. The
black-box baseline (CMA-ES outer loop, the planner inside, fitness = squared distance to
the demos; :func:`torchikkt.baselines.blackbox.fit_blackbox`) gets a wall-time budget. Both
are compared on the demo scenes (trajectory error) and on new box starts and targets.

Paper (Fig. 11): inverse KKT 0.00021 in 49.29 s; black-box 0.00542 in 7116.74 s (~4900
outer iterations).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ..baselines.blackbox import fit_blackbox
from ..kkt import fit_linear, identifiability
from ..plan import PlanOptions
from ..tasks.robot import PLAN_OPTIONS, RobotTask, box_slide_task, box_start_states
from .common import (
    Stopwatch,
    ensure_dir,
    new_figure,
    one_thread,
    print_table,
    save_figure,
    write_rows,
)
from .registry import register_experiment
from .robot_common import trajectory_error, write_viewer

DT = torch.float64
NAME = "box-slide"

TRAIN_STARTS = [(0.0, 0.0, 0.0), (0.02, -0.02, 0.1), (-0.02, 0.02, -0.1)]
TRAIN_TARGETS = [(0.25, 0.05, 0.3), (0.30, -0.06, -0.25), (0.20, 0.0, 0.1)]
TEST_STARTS = [(0.01, 0.01, 0.05), (-0.01, -0.02, -0.05), (0.0, 0.03, 0.15), (0.03, 0.0, -0.15)]
TEST_TARGETS = [(0.28, 0.08, 0.4), (0.18, -0.04, -0.15), (0.32, 0.0, 0.05), (0.22, 0.06, 0.2)]
POSITION_TOL = 0.01
"""A test scene succeeds when the box ends within 1 cm ..."""
ANGLE_TOL = 0.05
"""... and 0.05 rad of its target, the planner converged and the contacts hold (1e-6 m)."""
CONTACT_TOL = 1e-6
BLACKBOX_OPTIONS = PlanOptions.from_dict({**PLAN_OPTIONS.to_dict(), "max_iterations": 50})
"""The black-box's inner planner: the demos' planner with at most 50 Gauss-Newton steps per
scene, so that a poor candidate does not eat the budget (good candidates converge in
10-30)."""
BLACKBOX_POPSIZE = 8
"""CMA-ES population: CMA's default for ~400 parameters (4 + 3 ln Q = 21) would not finish
one generation in the budget."""

BLACKBOX_BUDGET = 300.0
"""The black-box's wall-time budget (s): the whole run stays near 6 minutes on 2 cores. The
black-box never reaches inverse KKT's error within it (the paper's took 7117 s to 5e-3),
so the reported speed-up, budget over fit time, is a lower bound."""

IKKT_REPEATS = 3
"""Inverse KKT fits timed; the row reports the fastest (the black-box runs once, to its
budget)."""

ROW_KEYS = (
    "traj_error",
    "seconds",
    "outer_iterations",
    "evaluations",
    "stop_reason",
    "weight_error",
    "test_traj_error",
    "test_box_position_error",
    "test_box_angle_error",
    "test_contact_violation",
    "test_success",
)
TABLE_COLUMNS = (
    "method",
    "traj_error",
    "seconds",
    "outer_iterations",
    "evaluations",
    "stop_reason",
    "test_traj_error",
    "test_success",
)
PAPER = {
    "inverse KKT": {"traj_error": 0.00021, "seconds": 49.29},
    "black-box": {"traj_error": 0.00542, "seconds": 7116.74, "outer_iterations": 4900},
}
NOTE = (
    "The paper's three box demonstrations were synthetic too (its own planner and hand "
    "model); ours are planned with hidden ground-truth weights on the shipped hand2f model, "
    "so the errors are measured against exact optima. The door and drawer demos of the "
    "paper were recorded on a real PR2."
)


def _box_errors(task: RobotTask, x: torch.Tensor, y: torch.Tensor):
    box = x[:, -1, task.layout.slice("box")]
    pos = (box[:, :2] - y[:, :2]).norm(dim=1)
    ang = (box[:, 2] - y[:, 2]).abs()
    return pos, ang


def _metrics(task, train_x, demos_x, test, y_test, truth_x) -> dict:
    """Errors on the demo scenes and, when ``test`` (a PlanResult) is given, the new scenes."""
    err = math.inf if train_x is None else float(trajectory_error(train_x, demos_x).mean())
    out = {"x_train": train_x, "traj_error": err}
    out.update(
        x_test=None,
        test_traj_error=None,
        test_box_position_error=None,
        test_box_angle_error=None,
        test_contact_violation=None,
        test_success=None,
    )
    if test is None:
        return out
    pos, ang = _box_errors(task, test.x, y_test)
    viol = task.contact_violation(test.x, y_test)
    ok = test.converged & (viol <= CONTACT_TOL) & (pos <= POSITION_TOL) & (ang <= ANGLE_TOL)
    out.update(
        x_test=test.x,
        test_box_position_error=float(pos.max()),
        test_box_angle_error=float(ang.max()),
        test_contact_violation=float(viol.max()),
        test_success=f"{int(ok.sum())}/{len(ok)}",
    )
    if truth_x is not None:
        out["test_traj_error"] = float(trajectory_error(test.x, truth_x).mean())
    return out


class _Tail:
    """The scenes ``n:`` of a :class:`~torchikkt.plan.PlanResult` (``x``, ``converged``)."""

    def __init__(self, res, n: int) -> None:
        self.x, self.converged = res.x[n:], res.converged[n:]


def _figures(out: Path, task, demos_x, truth_x, results, y, n_train, fit, bb) -> list[str]:
    """Box paths (demo and new scenes), learned weight profiles, black-box progress."""
    import matplotlib.pyplot as plt

    from ..plots import plot_weight_profiles

    bi = task.layout.slice("box").start
    fig, axes = new_figure(1, 2, figsize=(11, 4.5))
    panels = (
        ("demo scenes", demos_x, "x_train", y[:n_train], "demos"),
        ("new scenes", truth_x, "x_test", y[n_train:], "hidden cost"),
    )
    styles = {"inverse KKT": ("C0", "--"), "black-box CMA-ES": ("C3", ":")}
    for ax, (title, ref, key, targets, ref_name) in zip(axes, panels):
        for r in ref if ref is not None else []:
            ax.plot(r[:, bi], r[:, bi + 1], color="0.6", lw=4, alpha=0.7)
        for method, res in results.items():
            color, ls = styles[method]
            for r in res[key] if res[key] is not None else []:
                ax.plot(r[:, bi], r[:, bi + 1], color=color, ls=ls, lw=1.5)
        for target in targets:
            ax.plot(float(target[0]), float(target[1]), "g*", ms=12)
        ax.set_title(f"box centre, {title} (grey: {ref_name}, star: target)", fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
    handles = [plt.Line2D([], [], color=c, ls=ls, label=m) for m, (c, ls) in styles.items()]
    axes[0].legend(handles=handles, fontsize=8)
    files = [save_figure(fig, out / "box_paths.png")]

    total = sum(float(v.sum()) for v in task.truth.values())
    truth = {name: task.truth[name] / total for name in fit.feature_weights}
    files.append(
        plot_weight_profiles(
            fit.feature_weights,
            fit.steps,
            out / "box_weights.png",
            truth=truth,
            title="box-slide: inverse KKT weights",
        )
    )
    fig, ax = new_figure(figsize=(6, 4))
    ax.plot(
        [r["seconds"] for r in bb.trace],
        [r["best"] for r in bb.trace],
        "C3-o",
        ms=3,
        label="black-box CMA-ES (best so far)",
    )
    ikkt = results["inverse KKT"]
    ax.plot(
        [ikkt["seconds"]], [max(ikkt["traj_error"] * n_train, 1e-300)], "C0s", label="inverse KKT"
    )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("learning time [s]")
    ax.set_ylabel("fitness  Σ_d Σ_t ‖x_t − x̂_t‖²")
    ax.legend(fontsize=8)
    files.append(save_figure(fig, out / "box_fitness.png"))
    return [str(f) for f in files]


def _say(text: str) -> None:
    """A progress line (flushed: the run takes minutes)."""
    print(text, flush=True)


@register_experiment(
    "box-slide", "Sec. 6.4: a two-finger hand slides a box; IKKT against black-box CMA-ES"
)
def run(
    json_path: str | None = None,
    out_dir: str = "runs/reproduce/box-slide",
    quick: bool = False,
    budget_seconds: float | None = None,
) -> list[dict]:
    """Run the box-sliding experiment; print its table, write JSON rows and PNG figures.

    Args:
        json_path: where to write the rows (default ``out_dir/box-slide.json``).
        out_dir: folder of the figures.
        quick: a small version for the test suite: ``T = 16``, the 8 candidate features
            without the zero-weight extras, 2 new scenes (inverse KKT only, no reference
            plans), 6 s of black-box budget.
        budget_seconds: black-box wall-time budget (default :data:`BLACKBOX_BUDGET`, quick
            6 s).

    Returns:
        One row per method: ``method``, ``traj_error`` (mean over the demos of
        ``Σ_t ‖x_t - x̂_t‖²`` when planning the demo scenes with the learned cost),
        ``seconds`` (learning time; inverse KKT: the best of :data:`IKKT_REPEATS` fits),
        ``outer_iterations`` (black-box: CMA generations; inverse KKT: 1, one QP), and
        details (evaluations, stop reason, results on new scenes).
    """
    with one_thread():
        return _run(json_path, Path(out_dir), quick, budget_seconds)


def _run(json_path, out: Path, quick: bool, budget_seconds) -> list[dict]:
    horizon = 16 if quick else 40
    budget = budget_seconds if budget_seconds is not None else (6.0 if quick else BLACKBOX_BUDGET)
    n_test = 2 if quick else len(TEST_STARTS)
    task = box_slide_task(horizon, extra_candidates=not quick)
    x0, y = box_start_states(TRAIN_STARTS), torch.tensor(TRAIN_TARGETS, dtype=DT)
    xt = box_start_states(TEST_STARTS[:n_test])
    yt = torch.tensor(TEST_TARGETS[:n_test], dtype=DT)
    n = len(y)
    sw = Stopwatch()
    with sw("demos"):
        demos = task.demos(x0, y, names=[f"demo{i}" for i in range(n)])
    _say(f"planned {n} demos with the hidden weights ({sw.seconds['demos']:.1f} s)")
    truth_x = None
    if not quick:  # the hidden cost's plans of the new scenes (a reference, full run only)
        with sw("truth_test_plans"):
            truth_x = task.plan(task.truth_cost(), xt, yt).x
    design = task.design(demos.x, demos.y)
    cost = design.cost
    fit, fit_times = _fit_ikkt(task, design, demos, sw)
    _say(
        f"inverse KKT: {design.parameters} weights by one exact QP in {min(fit_times):.3f} s "
        f"(best of {IKKT_REPEATS}); the black-box now runs for up to {budget:g} s"
    )
    ident = identifiability(design.new_cost(), task.problem, demos.x, demos.y)
    bb_cost = design.new_cost()
    bb = _fit_blackbox(task, bb_cost, demos, budget)
    both_x0, both_y = torch.cat([x0, xt]), torch.cat([y, yt])
    with sw("ikkt_plans"):  # demo scenes and new scenes in one batch, the demos' planner
        res = task.plan(cost, both_x0, both_y)
    results = {"inverse KKT": _metrics(task, res.x[:n], demos.x, _Tail(res, n), yt, truth_x)}
    if quick:  # the black-box's own plans of the demo scenes (its inner planner)
        results["black-box CMA-ES"] = _metrics(task, bb.x, demos.x, None, yt, truth_x)
    else:
        with sw("blackbox_plans"):
            res_bb = task.plan(bb_cost, both_x0, both_y)
        results["black-box CMA-ES"] = _metrics(
            task, res_bb.x[:n], demos.x, _Tail(res_bb, n), yt, truth_x
        )
    results["inverse KKT"].update(
        seconds=min(fit_times),
        outer_iterations=1,
        evaluations=0,
        stop_reason=f"exact QP ({fit.status})",
        weight_error=task.weight_errors(cost),
    )
    results["black-box CMA-ES"].update(
        seconds=bb.seconds,
        outer_iterations=bb.iterations,
        evaluations=bb.evaluations,
        stop_reason=bb.stop_reason,
        weight_error=task.weight_errors(bb_cost),
    )
    rows = [{"method": m, **{k: r[k] for k in ROW_KEYS}} for m, r in results.items()]
    for row in rows:
        row["parameters"] = design.parameters
    ikkt, black = rows
    speedup = black["seconds"] / max(ikkt["seconds"], 1e-12)
    out = ensure_dir(out)
    figures = _figures(out, task, demos.x, truth_x, results, torch.cat([y, yt]), n, fit, bb)
    # the inverse KKT plans of the new scenes beside the demos
    viewer = write_viewer(out, task, demos, res, both_y, n, None, fit.multipliers)
    details = {
        "experiment": NAME,
        "quick": quick,
        "note": NOTE,
        "horizon": horizon,
        "state_dim": task.problem.state_dim,
        "demos": n,
        "test_scenes": n_test,
        "design": design.to_dict(),
        "identifiability": ident.to_dict(),
        "relevant_features": fit.relevant_features,
        "ikkt_fit": {k: fit.to_dict()[k] for k in ("status", "loss", "seconds")},
        "ikkt_fit_seconds_each": fit_times,
        "blackbox": bb.to_dict(),
        "blackbox_budget_seconds": budget,
        "speedup": speedup,
        "speedup_is_lower_bound": black["traj_error"] > ikkt["traj_error"],
        "seconds": {**sw.seconds, "design": design.seconds},
        "paper": PAPER,
        "figures": figures,
        "viewer": viewer,
        "rows": rows,
    }
    path = write_rows(json_path or out / f"{NAME}.json", rows)
    write_rows(out / f"{NAME}-details.json", [details])
    _print_report(horizon, n, design, rows, details, budget, fit, ident)
    print(NOTE)
    print(f"wrote {path}", flush=True)
    return rows


def _fit_ikkt(task, design, demos, sw: Stopwatch):
    """The exact fit of the designed cost; the fit and the times of :data:`IKKT_REPEATS` fits."""
    with sw("ikkt_fit"):
        fit = fit_linear(design.cost, task.problem, demos.x, demos.y, nonneg=True)
    # The learning time is the best of IKKT_REPEATS fits (each from a fresh cost; they give
    # the same weights): one 0.2 s fit timed once is at the mercy of the machine's load.
    fit_times = [sw.seconds["ikkt_fit"]]
    for _ in range(IKKT_REPEATS - 1):
        with sw("ikkt_fit_repeat"):
            fit_linear(design.new_cost(), task.problem, demos.x, demos.y, nonneg=True)
        fit_times.append(sw.seconds["ikkt_fit_repeat"])
    return fit, fit_times


def _fit_blackbox(task, bb_cost, demos, budget: float):
    """CMA-ES on the same weights within ``budget`` seconds (its progress printed)."""
    return fit_blackbox(
        bb_cost,
        task.problem,
        demos.x,
        demos.y,
        budget_seconds=budget,
        seed=0,
        popsize=BLACKBOX_POPSIZE,
        plan_options=BLACKBOX_OPTIONS,
        progress=lambda e: _say(
            f"  black-box evaluation {int(e['evaluation'])}: {e['seconds']:.0f} s of "
            f"{budget:g} s, best fitness (summed over the demos) {e['best']:.4g}"
        ),
    )


def _print_report(horizon, n, design, rows, details, budget, fit, ident) -> None:
    black = rows[1]
    speedup = details["speedup"]
    print(
        f"box-slide (Sec. 6.4): hand2f (10 DoF) + box (3 DoF), T={horizon}, {n} demos, "
        f"{design.candidates} candidate weights -> {design.parameters} after feature design"
    )
    print_table(rows, TABLE_COLUMNS)
    bound = "at least " if details["speedup_is_lower_bound"] else ""
    print(
        f"inverse KKT learns {bound}{speedup:.0f}x faster (the black-box stopped on "
        f"{black['stop_reason']} after {black['evaluations']} plans of the {n} demo scenes, "
        f"{black['outer_iterations']} CMA generations, budget {budget:g} s). Paper: IKKT "
        "0.00021 in 49.29 s, black-box 0.00542 in 7116.74 s (~4900 outer iterations)."
    )
    print(f"relevant features: {', '.join(fit.relevant_features)}")
    free = ", ".join(f"{k} ({v} slots)" for k, v in ident.free_features.items()) or "none"
    print(
        f"identifiability: the demos leave {ident.nullity} weight direction(s) free, moving "
        f"{free}; along them every weighting makes the demos exact KKT points, so the demos "
        "do not determine the fitted weights there"
    )


__all__ = ["run"]
