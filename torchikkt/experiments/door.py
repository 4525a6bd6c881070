"""``door``: unlocking and opening a door with a 7-DoF arm (paper Sec. 6.5, Fig. 1 and 12).

The shipped iiwa7 arm grasps a lever handle on a door, turns it down to unlock the door, then
pulls the door open to a target angle given in ``y``. Door angle and handle angle are part of
the state; the grasp is an equality (tool point on the lever, gripper axis along the lever),
door and handle are held by FixedDoF equalities while locked or released, joint limits are
inequalities. Inverse KKT learns the cost from 2 demonstrations and plans new initial arm
configurations and new target door angles.

The paper recorded its 2 demonstrations on a real PR2 by kinesthetic teaching, with the door
angle tracked by AR markers; here both are planned with hidden ground-truth weights
(:func:`torchikkt.tasks.robot.door_task`), on a simulated arm and door.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..tasks.robot import RobotTask, arm_start_states, door_task
from .common import ensure_dir, new_figure, one_thread, print_table, save_figure, write_rows
from .registry import register_experiment
from .robot_common import learn_and_plan, write_viewer

DT = torch.float64
NAME = "door"

TRAIN = [((0.0,) * 7, 0.4), ((0.3, -0.1, 0.2, 0.2, 0.0, 0.2, 0.3), 0.6)]
"""Demo scenes: arm start offsets from :data:`~torchikkt.tasks.robot.ARM_HOME`, target."""
TEST = [
    ("start A", (0.2, 0.1, -0.2, 0.1, 0.1, -0.1, -0.2), 0.5),
    ("start B", (-0.2, 0.0, 0.0, -0.1, 0.0, 0.1, 0.0), 0.5),
    ("start C", (0.0, -0.1, 0.3, 0.0, -0.2, 0.0, 0.2), 0.5),
    ("angle 0.3", (0.0,) * 7, 0.3),
    ("angle 0.7", (0.0,) * 7, 0.7),
    ("start A, angle 0.75", (0.2, 0.1, -0.2, 0.1, 0.1, -0.1, -0.2), 0.75),
]
"""New scenes: three new initial arm configurations and new target angles (rad)."""
QUICK_TEST = (0, 3)
ANGLE_TOL = 0.02
"""A scene succeeds when the door ends within 0.02 rad of its target, the handle reached the
unlock angle within 0.02 rad, the plan converged (all constraints to 1e-10) and the grasp
holds (contact violation ≤ 1e-6)."""
CONTACT_TOL = 1e-6
NOTE = (
    "The paper used a real PR2 and 2 kinesthetic demonstrations; ours are 2 demonstrations "
    "planned with hidden ground-truth weights on a simulated iiwa7 and door."
)


def _figure(out: Path, task: RobotTask, learned, names, y_test) -> str:
    t = torch.arange(task.problem.horizon + 1)
    di, hi = task.layout.slice("door").start, task.layout.slice("handle").start
    fig, axes = new_figure(1, 2, figsize=(11, 4))
    for demo in learned.demos.x:
        axes[0].plot(t, demo[:, di], color="0.6", lw=4, alpha=0.6)
        axes[1].plot(t, demo[:, hi], color="0.6", lw=4, alpha=0.6)
    for k, (name, x) in enumerate(zip(names, learned.plans.x[learned.test])):
        line = axes[0].plot(t, x[:, di], label=name)[0]
        axes[0].axhline(float(y_test[k, 0]), color=line.get_color(), ls=":", lw=0.8)
        axes[1].plot(t, x[:, hi], color=line.get_color())
    for ax, what in zip(axes, ("door angle [rad]", "handle angle [rad]")):
        ax.axvline(task.steps["grasp"], color="k", lw=0.5, ls="--")
        ax.axvline(task.steps["unlock"], color="k", lw=0.5, ls="--")
        ax.set_xlabel("time step t  (dashed: grasp, unlock)")
        ax.set_ylabel(what)
    axes[0].set_title("door: new scenes (grey: demos, dotted: targets)", fontsize=9)
    axes[0].legend(fontsize=7)
    return str(save_figure(fig, out / "door_angles.png"))


@register_experiment("door", "Sec. 6.5: a 7-DoF arm unlocks and opens a door")
def run(
    json_path: str | None = None, out_dir: str = "runs/reproduce/door", quick: bool = False
) -> list[dict]:
    """Run the door experiment; print its table, write JSON rows and a PNG figure.

    Args:
        json_path: where to write the rows (default ``out_dir/door.json``).
        out_dir: folder of the figure and the details file.
        quick: a small version for the test suite (``T = 15``, 2 new scenes, the demo
            scenes not replanned).

    Returns:
        One row per new scene: ``scene``, ``success``, ``final_door_angle_error`` (rad),
        ``contact_violation`` (m / dot product), and ``target``, ``handle_error`` (rad),
        ``status``.
    """
    with one_thread():
        return _run(json_path, Path(out_dir), quick)


def _run(json_path, out: Path, quick: bool) -> list[dict]:
    horizon = 15 if quick else 30
    task = door_task(horizon)
    tests = [TEST[i] for i in QUICK_TEST] if quick else TEST
    x0 = arm_start_states([o for o, _ in TRAIN], [0.0, 0.0])
    y = torch.tensor([[a] for _, a in TRAIN], dtype=DT)
    xt = arm_start_states([o for _, o, _ in tests], [0.0, 0.0])
    yt = torch.tensor([[a] for _, _, a in tests], dtype=DT)
    learned = learn_and_plan(task, x0, y, xt, yt, replan_demos=not quick)
    x = learned.plans.x[learned.test]
    di, hi = task.layout.slice("door").start, task.layout.slice("handle").start
    door_err = (x[:, -1, di] - yt[:, 0]).abs()
    handle_err = (x[:, task.steps["unlock"], hi] - task.info["unlock_angle"]).abs()
    viol = task.contact_violation(x, yt)
    converged = learned.plans.converged[learned.test]
    status = learned.plans.status[learned.test]
    rows: list[dict[str, Any]] = []
    for k, (name, _, angle) in enumerate(tests):
        ok = bool(converged[k]) and float(viol[k]) <= CONTACT_TOL
        ok = ok and float(door_err[k]) <= ANGLE_TOL and float(handle_err[k]) <= ANGLE_TOL
        rows.append(
            {
                "scene": name,
                "success": ok,
                "final_door_angle_error": float(door_err[k]),
                "contact_violation": float(viol[k]),
                "target": angle,
                "handle_error": float(handle_err[k]),
                "status": status[k],
            }
        )
    demo_err = None
    if not quick:  # the learned cost on the demo scenes (may find another local optimum)
        demo_err = (learned.plans.x[learned.train] - learned.demos.x).pow(2).sum((1, 2)).tolist()
    out = ensure_dir(out)
    figure = _figure(out, task, learned, [r["scene"] for r in rows], yt)
    y_all = torch.cat([y, yt]) if learned.replanned else yt
    viewer = write_viewer(
        out,
        task,
        learned.demos,
        learned.plans,
        y_all,
        learned.replanned,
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
        "design": learned.design.to_dict(),
        "relevant_features": learned.fit.relevant_features,
        "fit": {k: learned.fit.to_dict()[k] for k in ("status", "loss", "seconds")},
        "weight_error": task.weight_errors(learned.design.cost),
        "demo_scene_traj_error": demo_err,
        "seconds": learned.seconds,
        "figures": [figure],
        "viewer": viewer,
        "rows": rows,
    }
    path = write_rows(json_path or out / f"{NAME}.json", rows)
    write_rows(out / f"{NAME}-details.json", [details])
    d = learned.design
    print(
        f"door (Sec. 6.5): iiwa7 (7 DoF) + door + handle, T={horizon}, {len(y)} demos, "
        f"{d.candidates} candidate weights -> {d.parameters} after feature design, fit "
        f"{learned.seconds['fit']:.2f} s, planning {len(rows) + len(y)} scenes "
        f"{learned.seconds['plans']:.1f} s"
    )
    print_table(
        rows,
        [
            "scene",
            "target",
            "success",
            "final_door_angle_error",
            "handle_error",
            "contact_violation",
            "status",
        ],
    )
    print(
        f"success on {sum(r['success'] for r in rows)}/{len(rows)} new scenes; relevant "
        f"features: {', '.join(learned.fit.relevant_features)}"
    )
    print(NOTE)
    print(f"wrote {path}", flush=True)
    return rows


__all__ = ["run"]
