"""Timing of forward kinematics and task-space feature Jacobians.

:func:`bench_kinematics` times, on the shipped 7-DoF arm and a batch of 3 demos
× ``T = 50`` steps (float64, CPU by default): batched FK of the end effector,
the Jacobian of a position feature, of an orientation (axis-alignment) feature,
and all three together. Each case reports the median of ``repeats`` runs after
``warmup`` runs.

Two more rows compare batched FK of every link outside ``vmap`` — the one place where
pytorch-kinematics could serve — between our FK and pytorch-kinematics' chain, with each
one's largest error against yourdfpy (an independent float64 evaluation of the URDF).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from .features import AxisAlignment, Position
from .objects import SceneSlice, StateLayout
from .urdf import Robot, shipped_urdf


def _median_seconds(fn: Callable[[], object], repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_kinematics(
    demos: int = 3,
    horizon: int = 50,
    repeats: int = 20,
    warmup: int = 3,
    device: str | torch.device = "cpu",
    seed: int = 0,
    threads: int | None = 1,
) -> list[dict]:
    """Time FK and feature Jacobians on the shipped iiwa7 arm.

    Args:
        demos: batch size ``B``.
        horizon: ``T`` (trajectories have ``T + 1`` states).
        repeats: timed runs per case (the median is reported).
        warmup: untimed runs first.
        device: torch device.
        seed: seed of the random joint trajectories.
        threads: torch intra-op threads during the run (restored afterwards); None
            keeps the current setting. The ops are tiny, so one thread (the default)
            is as fast as two on an idle machine, while two threads slow down many
            times over when other processes share the cores.

    Returns:
        Rows ``{"case": str, "seconds": float}`` for ``"fk"``,
        ``"position_feature_jacobian"``, ``"orientation_feature_jacobian"``, ``"all"`` (the
        three in one go), then ``"fk_all_links"`` and ``"fk_all_links_pytorch_kinematics"``
        (every link for all ``B (T+1)`` configurations), which also carry
        ``"max_error_vs_yourdfpy"``.
    """
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    try:
        return _run(demos, horizon, repeats, warmup, device, seed)
    finally:
        torch.set_num_threads(before)


def _run(demos, horizon, repeats, warmup, device, seed) -> list[dict]:
    robot = Robot(shipped_urdf("iiwa7"))
    layout = StateLayout(robot)
    ee = layout.frame("ee")
    gen = torch.Generator().manual_seed(seed)
    lower, upper = robot.joint_limits()
    u = torch.rand(demos, horizon + 1, robot.n_joints, generator=gen, dtype=torch.float64)
    x = (lower + u * (upper - lower)).to(device)
    y = torch.rand(demos, 3, generator=gen, dtype=torch.float64).to(device)
    position = Position("pos_ee", ee, target=SceneSlice(0, 3))
    orientation = AxisAlignment("vec_ee", ee, (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), mode="cross")

    def fk():
        return robot.fk(x, ["ee"])

    def pos():
        return position.evaluate(x, y).jacobian

    def ori():
        return orientation.evaluate(x, y).jacobian

    def everything():
        return fk(), pos(), ori()

    cases = [
        ("fk", fk),
        ("position_feature_jacobian", pos),
        ("orientation_feature_jacobian", ori),
        ("all", everything),
    ]
    rows = [{"case": name, "seconds": _median_seconds(fn, repeats, warmup)} for name, fn in cases]
    return rows + _fk_comparison(robot, x.reshape(-1, robot.n_joints), repeats, warmup)


def _fk_comparison(robot: Robot, q: torch.Tensor, repeats: int, warmup: int) -> list[dict]:
    """All-link FK of ``q (N, n)``: ours and pytorch-kinematics', timed and checked against
    yourdfpy on the first 20 configurations."""
    import numpy as np

    chain = robot.chain
    order = [robot.joint_names.index(n) for n in chain.get_joint_parameter_names()]

    def ours():
        return robot.fk(q)

    def theirs():
        poses = chain.forward_kinematics(q[:, order])
        return {k: v.get_matrix() for k, v in poses.items()}

    ref = robot.urdf  # the yourdfpy model the robot was parsed with
    rows = []
    for name, fn in (("fk_all_links", ours), ("fk_all_links_pytorch_kinematics", theirs)):
        poses = fn()
        err = 0.0
        for b in range(min(20, q.shape[0])):
            ref.update_cfg(dict(zip(robot.joint_names, q[b].detach().cpu().numpy())))
            for link, pose in poses.items():
                want = ref.get_transform(link, ref.base_link)
                err = max(err, float(np.abs(pose[b].detach().cpu().numpy() - want).max()))
        seconds = _median_seconds(fn, repeats, warmup)
        rows.append({"case": name, "seconds": seconds, "max_error_vs_yourdfpy": err})
    return rows
