"""Timing of forward kinematics and task-space feature Jacobians.

:func:`bench_kinematics` times, on the shipped 7-DoF arm and a batch of 3 demos
× ``T = 50`` steps (float64, CPU by default): batched FK of the end effector,
the Jacobian of a position feature, of an orientation (axis-alignment) feature,
and all three together. Each case reports the median of ``repeats`` runs after
``warmup`` runs.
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
        ``"position_feature_jacobian"``, ``"orientation_feature_jacobian"`` and
        ``"all"`` (the three in one go).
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
    return [{"case": name, "seconds": _median_seconds(fn, repeats, warmup)} for name, fn in cases]
