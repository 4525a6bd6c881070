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

from .._threads import torch_threads
from ..problem.terms import Term
from ..problem.windows import evaluate_windows
from ..robot.constraints import (
    JointLimits,
    PointContact,
    PointOnPlane,
    SphereCollision,
    link_spheres,
)
from ..robot.constraints import Sphere as _Sphere
from ..robot.features import AxisAlignment, Position, RelativeOrientation
from ..robot.objects import SceneFrame, SceneSlice, Slide, StateLayout
from ..robot.urdf import Robot, shipped_urdf
from ..tables import print_header, print_row, print_rows
from .registry import register_benchmark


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
    with torch_threads(threads):
        return _run(demos, horizon, repeats, warmup, device, seed)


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


def _fk_terms(robot: Robot) -> list[Term]:
    layout = StateLayout(robot)
    ee, l4 = layout.frame("ee"), layout.frame("link_4")
    plane = SceneFrame(Slide("table", axis=(0.0, 0.0, 1.0)), SceneSlice(3, 4))
    tool = (0.0, 0.0, 0.1)
    spheres = link_spheres(robot, ["link_5", "link_6", "link_7"], per_cylinder=2)
    return [
        Position("position", ee, point=tool, target=SceneSlice(0, 3)),
        PointOnPlane("point_on_plane", ee, plane, point=tool),
        AxisAlignment("axis_alignment", ee, (0.0, 0.0, 1.0), (0.0, 0.0, -1.0), mode="cross"),
        RelativeOrientation("relative_orientation", ee),
        PointContact("point_contact", ee, l4, tool),
        SphereCollision("sphere_collision", spheres, [_Sphere(None, (0.5, 0.0, 0.3), 0.1)]),
        JointLimits("joint_limits", robot),
    ]


def bench_fk_terms(
    scenes: int = 8,
    horizon: int = 30,
    repeats: int = 20,
    warmup: int = 3,
    *,
    compile: bool = False,
    threads: int | None = 1,
    seed: int = 0,
    progress=None,
) -> list[dict]:
    """Per-term timing of robot terms: analytic derivatives against ``torch.func``.

    On the shipped iiwa7, every term is evaluated on ``N = scenes × horizon`` windows
    (random joint vectors within the URDF limits), as the planner does once per
    iteration: value + Jacobian (``Term.evaluate``: analytic through
    :meth:`~torchikkt.problem.Term.value_and_jacobian`, or ``torch.func`` ``vmap(jacfwd)``
    of the window) and the weighted window Hessian (the term's
    :meth:`~torchikkt.problem.Term.window_hessian` override, or the base class's
    ``torch.func`` ``vmap(hessian)``).

    Args:
        scenes: ``B``.
        horizon: ``T`` (every term is active on all ``T`` steps here).
        repeats: timed runs (median reported) after ``warmup`` runs.
        compile: also time ``torch.compile`` of the analytic value + Jacobian (one compile
            per term; its first call is reported as ``compile_warmup_s``).
        threads: torch intra-op threads during the run (restored afterwards).
        seed: seed of the random states.
        progress: called with each row once measured.

    Returns:
        Rows ``{"term", "what", "N", "torch_func_s", "analytic_s", "speedup",
        "max_abs_diff"}`` (``what``: ``"value_jacobian"`` or ``"window_hessian"``; seconds
        per evaluation of all ``N`` windows; ``max_abs_diff`` between the two results),
        with ``"compiled_s"``, ``"compile_warmup_s"`` on value_jacobian rows when
        ``compile`` is set, and a first row ``"fk"`` (the end-effector pose alone).
    """
    with torch_threads(threads):
        return _run_terms(scenes, horizon, repeats, warmup, compile, seed, progress)


def _run_terms(scenes, horizon, repeats, warmup, compile, seed, progress) -> list[dict]:
    robot = Robot(shipped_urdf("iiwa7"))
    gen = torch.Generator().manual_seed(seed)
    lower, upper = robot.joint_limits()
    u = torch.rand(scenes, horizon + 1, robot.n_joints, generator=gen, dtype=torch.float64)
    x = lower + u * (upper - lower)
    y = torch.rand(scenes, 4, generator=gen, dtype=torch.float64)
    n_win = scenes * horizon
    rows: list[dict] = []

    def emit(row):
        rows.append(row)
        if progress is not None:
            progress(row)

    fk_s = _median_seconds(lambda: robot.link_poses(x[:, 1:], ["ee"]), repeats, warmup)
    emit({"term": "fk", "what": "pose", "N": n_win, "torch_func_s": None, "analytic_s": fk_s})
    steps = torch.arange(1, horizon + 1)
    xw = x[:, 1:].reshape(n_win, 1, robot.n_joints)
    yw = y[:, None].expand(scenes, horizon, 4).reshape(n_win, 4)
    tw = steps.to(torch.float64).repeat(scenes)
    for term in _fk_terms(robot):
        m = term.output_dim(robot.n_joints)

        def analytic(term=term, m=m):
            return evaluate_windows(
                term.window, x, y, steps, 0, m, analytic=term.value_and_jacobian
            )

        def generic(term=term, m=m):
            return evaluate_windows(term.window, x, y, steps, 0, m)

        a_s = _median_seconds(analytic, repeats, warmup)
        g_s = _median_seconds(generic, max(3, repeats // 4), 1)
        (va, ja), (vg, jg) = analytic(), generic()
        if ja is None or jg is None:
            raise RuntimeError(f"{term.name}: an evaluation with jacobian=True gave no Jacobian")
        diff = max(float((va - vg).abs().max()), float((ja.values - jg.values).abs().max()))
        row = {
            "term": term.name,
            "what": "value_jacobian",
            "N": n_win,
            "torch_func_s": g_s,
            "analytic_s": a_s,
            "speedup": g_s / a_s,
            "max_abs_diff": diff,
        }
        if compile:
            fn = torch.compile(term.value_and_jacobian, dynamic=False)
            start = time.perf_counter()
            fn(xw, yw, tw)
            row["compile_warmup_s"] = time.perf_counter() - start

            def compiled(fn=fn):
                return fn(xw, yw, tw)

            row["compiled_s"] = _median_seconds(compiled, repeats, warmup)
        emit(row)
        weights = torch.randn(n_win, m, generator=gen, dtype=torch.float64)

        def hess_analytic(term=term, weights=weights):
            return term.window_hessian(xw, yw, tw, weights)

        def hess_generic(term=term, weights=weights):
            return Term.window_hessian(term, xw, yw, tw, weights)

        h_a = _median_seconds(hess_analytic, repeats, warmup)
        h_g = _median_seconds(hess_generic, max(3, repeats // 4), 1)
        diff = float((hess_analytic() - hess_generic()).abs().max())
        emit(
            {
                "term": term.name,
                "what": "window_hessian",
                "N": n_win,
                "torch_func_s": h_g,
                "analytic_s": h_a,
                "speedup": h_g / h_a,
                "max_abs_diff": diff,
            }
        )
    return rows


@register_benchmark(
    "fk", "robot terms on the iiwa7: analytic derivatives vs torch.func", options=("compile",)
)
def run_fk_cli(compile: bool = False) -> list[dict]:
    """``torchikkt bench fk [--compile]``: the table of :func:`bench_fk_terms`, row by row."""
    keys = ["term", "what", "N", "torch_func_s", "analytic_s", "speedup", "max_abs_diff"]
    if compile:
        keys += ["compiled_s", "compile_warmup_s"]
    print("robot terms on the iiwa7, 8 scenes x T = 30 windows: analytic vs torch.func")
    print_header(keys)
    return bench_fk_terms(compile=compile, progress=lambda r: print_row(r, keys))


@register_benchmark("kinematics", "FK and feature Jacobians of the shipped arm")
def run_kinematics_cli() -> list[dict]:
    """``torchikkt bench kinematics``: the table of :func:`bench_kinematics`."""
    rows = bench_kinematics()
    print_rows(rows, ["case", "seconds", "max_error_vs_yourdfpy"])
    return rows
