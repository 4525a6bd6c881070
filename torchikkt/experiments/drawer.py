"""``drawer``: closing drawers at four heights with a 7-DoF arm (paper Sec. 6.6, Fig. 13).

The shipped iiwa7 arm pushes an open drawer (a Slide in the state) closed. The drawer's closed
position is the scene ``y``, so one learned cost serves all four drawers of the shelf. Nine
candidate features and two constraints (the drawer stands still until contact; the tool
stays on the drawer front from then on), as in the paper. Inverse KKT learns from 2
demonstrations (two of the drawers) and plans all four.

The paper recorded its 2 demonstrations on a real PR2 by kinesthetic teaching, with the
drawer positions tracked by AR markers; here both are planned with hidden ground-truth
weights (:func:`torchikkt.tasks.robot.drawer_task`), on a simulated arm and shelf.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError
from ..tasks.robot import DRAWER_HEIGHTS, TOOL, RobotTask, drawer_scenes, drawer_task
from .common import ensure_dir, new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment
from .robot_common import learn_and_plan, write_viewer

DT = torch.float64
NAME = "drawer"
TRAIN = (1, 3)
"""Indices of the demonstrated drawers in :data:`~torchikkt.tasks.robot.DRAWER_HEIGHTS`."""
CLOSED_TOL = 0.005
"""A drawer counts as closed within 5 mm; success also needs a converged plan and the contact
held (violation ≤ 1e-6 m)."""
CONTACT_TOL = 1e-6
NOTE = (
    "The paper used a real PR2 and 2 kinesthetic demonstrations; ours are 2 demonstrations "
    "planned with hidden ground-truth weights on a simulated iiwa7 and shelf."
)


def _figure(out: Path, task: RobotTask, learned, names) -> str:
    t = torch.arange(task.problem.horizon + 1)
    arm = task.layout.indices("robot")
    di = task.layout.slice("drawer").start
    tool_point = torch.tensor(TOOL, dtype=DT)
    fig, axes = new_figure(1, 2, figsize=(11, 4))
    for name, x in zip(names, learned.plans.x[learned.test]):
        line = axes[0].plot(t, x[:, di], label=name)[0]
        robot = task.layout.robot
        if robot is None:
            raise ConfigError("the drawer task's state layout has no robot arm")
        pose = robot.link_pose(x[:, arm], "ee")
        tool = pose[:, :3, :3] @ tool_point + pose[:, :3, 3]
        axes[1].plot(tool[:, 0], tool[:, 2], color=line.get_color())
    for demo in learned.demos.x:
        axes[0].plot(t, demo[:, di], color="0.6", lw=4, alpha=0.5)
    axes[0].axvline(task.steps["contact"], color="k", lw=0.5, ls="--")
    axes[0].set_xlabel("time step t  (dashed: contact)")
    axes[0].set_ylabel("drawer opening [m]")
    axes[0].set_title("drawers closed by the learned cost (grey: demos)", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].set_xlabel("tool x [m]")
    axes[1].set_ylabel("tool z [m]")
    axes[1].set_title("tool paths (side view)", fontsize=9)
    axes[1].axis("equal")
    return str(save_figure(fig, out / "drawer_paths.png"))


@register_experiment("drawer", "Sec. 6.6: a 7-DoF arm closes drawers at four heights")
def run(
    json_path: str | None = None, out_dir: str = "runs/reproduce/drawer", quick: bool = False
) -> list[dict]:
    """Run the drawer experiment; print its table, write JSON rows and a PNG figure.

    Args:
        json_path: where to write the rows (default ``out_dir/drawer.json``).
        out_dir: folder of the figure and the details file.
        quick: a small version for the test suite (``T = 15``).

    Returns:
        One row per drawer (all four): ``scene``, ``success``, ``final_door_angle_error``
        (the door table's key: here the remaining opening, m; also as
        ``final_drawer_error``), ``contact_violation`` (m), and ``height``, ``train``
        (whether it was demonstrated), ``status``.
    """
    with one_thread():
        return _run(json_path, Path(out_dir), quick)


def _run(json_path, out: Path, quick: bool) -> list[dict]:
    horizon = 15 if quick else 30
    task = drawer_task(horizon)
    x0, y = drawer_scenes([DRAWER_HEIGHTS[i] for i in TRAIN])
    xt, yt = drawer_scenes(DRAWER_HEIGHTS)
    learned = learn_and_plan(task, x0, y, xt, yt, replan_demos=False)
    x = learned.plans.x[learned.test]
    di = task.layout.slice("drawer").start
    err = x[:, -1, di].abs()
    viol = task.contact_violation(x, yt)
    converged = learned.plans.converged[learned.test]
    status = learned.plans.status[learned.test]
    rows: list[dict[str, Any]] = []
    for k, h in enumerate(DRAWER_HEIGHTS):
        ok = bool(converged[k]) and float(viol[k]) <= CONTACT_TOL and float(err[k]) <= CLOSED_TOL
        rows.append(
            {
                "scene": f"drawer {k + 1}",
                "success": ok,
                # The door experiment's key, so both tables share one JSON shape; for a
                # drawer it is the final error of its DoF (remaining opening, m).
                "final_door_angle_error": float(err[k]),
                "final_drawer_error": float(err[k]),
                "contact_violation": float(viol[k]),
                "height": h,
                "train": k in TRAIN,
                "status": status[k],
            }
        )
    demo_err = (x[list(TRAIN)] - learned.demos.x).pow(2).sum((1, 2))
    out = ensure_dir(out)
    figure = _figure(out, task, learned, [f"{r['scene']} (z={r['height']} m)" for r in rows])
    viewer = write_viewer(
        out,
        task,
        learned.demos,
        learned.plans,
        yt,
        0,
        [r["scene"] for r in rows],
        learned.fit.multipliers,
    )
    details = {
        "experiment": NAME,
        "quick": quick,
        "note": NOTE,
        "horizon": horizon,
        "state_dim": task.problem.state_dim,
        "steps": task.steps,
        "demos": len(y),
        "features": [f.name for f in task.features],
        "constraints": [c.name for c in task.problem.equalities],
        "design": learned.design.to_dict(),
        "relevant_features": learned.fit.relevant_features,
        "fit": {k: learned.fit.to_dict()[k] for k in ("status", "loss", "seconds")},
        "weight_error": task.weight_errors(learned.design.cost),
        "demo_scene_traj_error": demo_err.tolist(),
        "seconds": learned.seconds,
        "figures": [figure],
        "viewer": viewer,
        "rows": rows,
    }
    path = write_rows(json_path or out / f"{NAME}.json", rows)
    write_rows(out / f"{NAME}-details.json", [details])
    d = learned.design
    print(
        f"drawer (Sec. 6.6): iiwa7 (7 DoF) + drawer, T={horizon}, {len(task.features)} features, "
        f"{len(task.problem.equalities)} constraints, demos on drawers "
        f"{', '.join(str(i + 1) for i in TRAIN)}; {d.candidates} candidate weights -> "
        f"{d.parameters} after feature design, fit {learned.seconds['fit']:.2f} s, planning "
        f"{len(rows)} drawers {learned.seconds['plans']:.1f} s"
    )
    print_table(
        rows,
        [
            "scene",
            "height",
            "train",
            "success",
            "final_drawer_error",
            "contact_violation",
            "status",
        ],
    )
    print(
        f"success on {sum(r['success'] for r in rows)}/{len(rows)} drawers; relevant "
        f"features: {', '.join(learned.fit.relevant_features)}"
    )
    print(NOTE)
    print(f"wrote {path}", flush=True)
    return rows


__all__ = ["run"]
